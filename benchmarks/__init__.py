"""Benchmarks: each writes benchmarks/results/<name>.json."""
