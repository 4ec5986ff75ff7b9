"""Benchmarks, run as ``python -m kinestream.bench NAME``; they print tables and never assert timings."""

from pathlib import Path

#: The shared data folder next to the repository (reference recordings, real data).
SHARED_DIR = Path(__file__).resolve().parents[2].parent / "shared"
#: The reference recording the accuracy and latency benchmarks default to.
DEFAULT_RECORDING = SHARED_DIR / "recordings" / "s01-treadmill"
