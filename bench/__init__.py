"""Benchmarks: figures and ratios against the reference tools, run with `make bench`."""
