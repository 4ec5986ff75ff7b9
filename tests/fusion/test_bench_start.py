"""The fusion benchmark's in-motion start cases: where they are cut and what they score."""

import math

import numpy as np

from kinestream.bench.fusion import START_EVAL_S, START_LEAD_S, Case, in_motion_start


def _case(onset_s: float | None, n: int = 4000, rate_hz: float = 200.0) -> Case:
    t = np.arange(n) / rate_hz
    gyr = np.zeros((n, 3))
    if onset_s is not None:
        gyr[t >= onset_s, 1] = 2.0  # rad/s, well above the onset threshold
    q = np.tile([1.0, 0.0, 0.0, 0.0], (n, 1))
    acc = np.tile([0.0, 0.0, 9.81], (n, 1))
    return Case("sim/treadmill", "treadmill/s1/shank_r", t, acc, gyr, q, np.ones(n, bool),
                np.zeros(n, dtype=int))


def test_cut_before_onset_and_scored_over_the_first_seconds():
    c = in_motion_start(_case(onset_s=3.0))
    assert c is not None
    assert c.group == "sim/treadmill-start"
    assert c.name == "start/s1/shank_r"
    assert math.isclose(c.t_s[0], 3.0 - START_LEAD_S, abs_tol=1e-9)
    # every array is cut alike
    assert len(c.acc) == len(c.gyr) == len(c.q_true) == len(c.flags) == len(c.t_s)
    # the mask covers exactly the first START_EVAL_S
    assert math.isclose(c.t_s[c.mask][-1] - c.t_s[0], START_EVAL_S - 0.005, abs_tol=1e-9)
    assert not c.mask[np.searchsorted(c.t_s, c.t_s[0] + START_EVAL_S)]


def test_no_case_without_motion_or_without_a_lead():
    assert in_motion_start(_case(onset_s=None)) is None
    assert in_motion_start(_case(onset_s=0.2)) is None
