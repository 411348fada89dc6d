"""Benchmarks: scripts that print a table and write JSON under benchmarks/results/; run each
from the repository root as ``python -m benchmarks.<name> ...``."""
