"""Benchmark scripts, run as ``python -m bench.<name>``; each writes JSON to bench/results/."""
