"""The windows' consensus statics: robust to a minority of departing windows, axis signs aligned."""

import numpy as np
import pytest

from kinestream.estimator.consensus import consensus_statics, departs
from kinestream.estimator.statics import Statics


def _statics(knee_shift_m: float = 0.0, knee_axis_turn_deg: float = 0.0, flip: bool = False,
             rng: np.random.Generator | None = None) -> Statics:
    """Statics with a knee centre slid along the knee axis and the axis turned about the thigh's x."""
    rng = rng or np.random.default_rng(0)

    def noise() -> np.ndarray:  # a window's own scatter, m
        return 0.002 * rng.standard_normal(3)

    c, s = np.cos(np.radians(knee_axis_turn_deg)), np.sin(np.radians(knee_axis_turn_deg))
    axis = np.array([0.0, c, s]) * (-1.0 if flip else 1.0)
    knee = np.array([0.2, 0.0, -0.1]) + knee_shift_m * np.array([0.0, 1.0, 0.0]) + noise()
    return Statics({"thigh_r>knee_r": knee, "thigh_r>hip_r": np.array([-0.2, 0.0, -0.05]) + noise()},
                   {"knee_r@thigh_r": axis, "hip_r@thigh_r": rng.standard_normal(3)},
                   np.array([0.0, 0.0, 1.0]), {"thigh_r": np.zeros(3)}, {"thigh_r": np.full(3, 0.01)})


def test_consensus_ignores_a_departing_minority_and_axis_signs():
    rng = np.random.default_rng(3)
    windows = [_statics(rng=rng) for _ in range(4)] + [_statics(0.036, 5.0, rng=rng) for _ in range(2)]
    windows[1] = _statics(flip=True, rng=rng)  # same axis, other sign
    agreed = consensus_statics(windows)
    assert np.linalg.norm(agreed.vectors["thigh_r>knee_r"] - [0.2, 0.0, -0.1]) < 0.004
    assert abs(agreed.axes["knee_r@thigh_r"] @ [0.0, 1.0, 0.0]) > np.cos(np.radians(0.5))
    assert np.isclose(np.linalg.norm(agreed.axes["knee_r@thigh_r"]), 1.0)
    assert [departs(w, agreed, 0.02, 3.0) for w in windows] == [False] * 4 + [True] * 2


@pytest.mark.parametrize("shift_m, turn_deg, expected", [(0.015, 0.0, False), (0.025, 0.0, True),
                                                         (0.0, 2.5, False), (0.0, 3.5, True)])
def test_departs_thresholds(shift_m, turn_deg, expected):
    ref = _statics(rng=np.random.default_rng(1))
    moved = _statics(shift_m, turn_deg, rng=np.random.default_rng(1))
    assert departs(moved, ref, 0.02, 3.0) is expected


def test_hip_axes_never_depart():
    ref = _statics(rng=np.random.default_rng(2))
    other = _statics(rng=np.random.default_rng(2))
    other.axes["hip_r@thigh_r"] = -ref.axes["hip_r@thigh_r"] + 1.0  # a different gait hip axis
    assert not departs(other, ref, 0.02, 3.0)
