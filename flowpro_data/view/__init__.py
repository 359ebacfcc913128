"""flowpro-view: a dataset's episodes and preference pairs in Rerun (viewers/README.md).

The package is split so that the logged data can be tested without a viewer:
``source`` reads what is shown from a dataset (frames, pairs tables, interventions, camera videos),
``scene`` turns those arrays into entity paths and Rerun archetypes (pure functions, no I/O),
``blueprint`` lays the views out, and ``cli`` writes the result to an .rrd file or a spawned viewer.
"""
