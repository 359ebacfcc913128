"""flowpro-data: intervention-and-rollback robot logs to LeRobot datasets, preference pairs and RPRO.

Stages (one module or subpackage each, files between stages):
``recorder`` (write contract-1 MCAP logs), ``sim`` (the built-in simulator), ``ingest``
(MCAP -> LeRobot v3.0 + contract 2).
"""

__version__ = "0.1.0"
