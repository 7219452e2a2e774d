"""Benchmarks behind ``wam4d bench``: training-step cost; teacher accuracy."""
