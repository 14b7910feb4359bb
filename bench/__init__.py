"""Benchmarks: ``make bench`` runs every ``bench/bench_*.py`` and writes JSON to ``bench/results/``."""
