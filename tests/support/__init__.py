"""Helpers shared by the tests and the benchmarks (``bench/``): strategies, synthetic inputs, checks."""
