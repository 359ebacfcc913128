"""Benchmark: see bench/RESULTS.md."""
