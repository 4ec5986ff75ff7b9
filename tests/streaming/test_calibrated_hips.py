"""Streaming with a calibration file: the pelvis right axis and hip axes follow the offline solve's rules."""

import json

import numpy as np
import pytest
from typer.testing import CliRunner

from kinestream.cli import app
from kinestream.estimator.solve import Statics
from kinestream.estimator.streaming import StreamingEstimator

HIP_AXIS = np.array([1.0, 0.0, 0.0])


def _statics(line_deg: float, pelvis_right=None) -> Statics:
    a = np.radians(line_deg)
    half = 0.09 * np.array([np.cos(a), np.sin(a), 0.0])
    vectors = {"pelvis>hip_r": half + [0, 0, -0.1], "pelvis>hip_l": -half + [0, 0, -0.1]}
    return Statics(vectors, {"hip@pelvis": HIP_AXIS}, np.array([0.0, 0.0, 1.0]), {}, {}, pelvis_right)


@pytest.mark.parametrize(("line_deg", "flagged", "expected"), [
    (5.0, False, False),    # hip-centre line located and consistent with the hip axis: use the line
    (153.0, False, True),   # line 27 deg from the axis (either sign): hip centres not located
    (5.0, True, True),      # the calibration itself said the hip centres were not located
])
def test_pelvis_right_rule(line_deg, flagged, expected):
    known = _statics(line_deg, HIP_AXIS if flagged else None)
    est = StreamingEstimator(statics=known)
    assert est._pelvis_right_from_hip_axis(known.vectors, known.axes) is expected


def test_self_calibrated_uses_hip_axis():
    st = _statics(0.0)
    assert StreamingEstimator()._pelvis_right_from_hip_axis(st.vectors, st.axes) is True


def test_self_calibrated_without_a_dominant_hip_axis_uses_the_hip_centre_line():
    """Neither hip's warm-up rate had a dominant axis (the warm-up's singular-value test)."""
    st = _statics(60.0)
    est = StreamingEstimator()
    est._hip_axis_defined = False
    assert est._pelvis_right_from_hip_axis(st.vectors, st.axes) is False


def test_calibrated_run_gives_sane_hips(tmp_path):
    """The demo's path: calibrate on a simulated task, stream a walk with that file, score the hips."""
    res = CliRunner().invoke(app, ["demo", str(tmp_path), "--walk-s", "40"])
    assert res.exit_code == 0, res.output
    out = CliRunner().invoke(app, ["evaluate", str(tmp_path / "treadmill_angles.csv"),
                                   str(tmp_path / "treadmill" / "truth.csv"), "--json"])
    summary = {(r["joint"], r["dof"]): r for r in json.loads(out.output)["summary"]}
    assert summary[("hip", "rotation")]["rel_rmse_mean"] < 3.0
    assert summary[("hip", "flexion")]["rel_rmse_mean"] < 3.0
    assert summary[("knee", "flexion")]["rel_rmse_mean"] < 2.0
