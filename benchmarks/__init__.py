"""Benchmarks: `python -m benchmarks.<name> [--quick]`; each prints one JSON object as its last line."""
