"""Benchmarks, run as ``python -m kinestream.bench NAME``; they print tables and never assert timings."""
