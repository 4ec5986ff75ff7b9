"""Short simulated recordings for the streaming tests (written once per session)."""

from __future__ import annotations

import pytest

from kinestream.estimator.streaming import StreamingOptions


@pytest.fixture(scope="session")
def sim_treadmill(tmp_path_factory):
    """A 14 s simulated treadmill recording folder (recording.kcap, truth.csv)."""
    from kinestream.sim import simulate, write_recording

    out = tmp_path_factory.mktemp("sim_treadmill")
    write_recording(simulate("treadmill", 14.0, seed=3), out)
    return out


@pytest.fixture
def fast_opts() -> StreamingOptions:
    """Short warm-up so a 14 s recording streams for most of its length."""
    return StreamingOptions(selfcal_s=5.0, init_s=3.0, quality_every_s=3.0)
