"""Benchmarks of flowpro-data (not shipped in the wheel). Run them from the repository root as modules,
e.g. ``python -m bench.ingest.bench_ingest``: they import the installed flowpro_data package, and their
helper modules relative to their own package (bench.measure, bench.ingest.baselines, ...).
Commands and results: bench/RESULTS.md."""
