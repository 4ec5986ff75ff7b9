"""The windows' consensus statics (robust to a minority of departing windows, axis signs aligned)
and the survey of windows it is taken over."""

import numpy as np

from kinestream.estimator.consensus import consensus_statics
from kinestream.estimator.solve import survey_windows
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
    np.testing.assert_allclose(agreed.acc_bias["thigh_r"], 0.01)


def test_survey_spreads_over_the_recording():
    assert survey_windows(4, 15) == [0, 1, 2, 3]
    assert survey_windows(20, 5) == [0, 5, 10, 14, 19]
    assert survey_windows(60, 15)[0] == 0 and survey_windows(60, 15)[-1] == 59
    assert len(survey_windows(60, 15)) == 15
