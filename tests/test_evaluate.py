"""Accuracy metrics (paper Eq. 3) and the evaluate command."""

import json

import numpy as np
import pytest
from typer.testing import CliRunner

from kinestream.angles_file import write_angle_csv
from kinestream.cli import app
from kinestream.evaluate import angle_errors, summary_table


def _signals():
    t = np.arange(0, 10, 0.01)
    ref = 20 * np.sin(2 * np.pi * t)[:, None] * np.ones((1, 18))
    return t, ref


def test_offset_only_changes_absolute_error():
    t, ref = _signals()
    est = ref + 5.0
    errs = angle_errors(t, est, t, ref)
    assert all(e.abs_rmse == pytest.approx(5.0) for e in errs)
    assert all(e.rel_rmse == pytest.approx(0.0, abs=1e-9) for e in errs)


def test_sine_error_and_interpolation():
    t, ref = _signals()
    est = ref + 2.0 * np.sin(2 * np.pi * 0.5 * t)[:, None]
    t_est = t[::2] + 0.0  # coarser estimate: interpolated onto the reference times
    errs = angle_errors(t_est, est[::2], t, ref)
    # rms of a 2-deg-amplitude sine is 2/sqrt(2); interpolation of a 1 Hz sine at 50 Hz adds little
    assert errs[0].rel_rmse == pytest.approx(np.sqrt(2), rel=0.02)
    assert errs[0].peak == pytest.approx(2.0, rel=0.05)


def test_nan_excluded_and_summary_means_sides():
    t, ref = _signals()
    est = ref.copy()
    est[:, 3] += 1.0  # knee_flexion_r offset by 1
    est[:500, 12] = np.nan  # knee_flexion_l half missing
    errs = angle_errors(t, est, t, ref)
    assert errs[12].n < len(t) and errs[12].abs_rmse == pytest.approx(0.0, abs=1e-9)
    knee = next(r for r in summary_table(errs) if r["joint"] == "knee" and r["dof"] == "flexion")
    assert knee["abs_rmse_mean"] == pytest.approx(0.5)


def test_cli_json(tmp_path):
    t, ref = _signals()
    a = write_angle_csv(tmp_path / "a.csv", t, ref + 1.0)
    b = write_angle_csv(tmp_path / "b.csv", t, ref)
    res = CliRunner().invoke(app, ["evaluate", str(a), str(b), "--json"])
    assert res.exit_code == 0, res.output
    doc = json.loads(res.output)
    assert doc["summary"][0]["abs_rmse_mean"] == pytest.approx(1.0, abs=1e-3)


def test_cli_says_so_when_nothing_can_be_compared(tmp_path):
    t, ref = _signals()
    empty = write_angle_csv(tmp_path / "live.csv", t[:0], ref[:0])
    b = write_angle_csv(tmp_path / "b.csv", t, ref)
    assert all(e.n == 0 for e in angle_errors(t[:0], ref[:0], t, ref))
    res = CliRunner().invoke(app, ["evaluate", str(empty), str(b)])
    assert res.exit_code != 0
    assert "0 rows" in str(res.exception) and "nothing to compare" in str(res.exception)
    later = write_angle_csv(tmp_path / "later.csv", t + 100.0, ref)
    res = CliRunner().invoke(app, ["evaluate", str(later), str(b)])
    assert res.exit_code != 0 and "no time in common" in str(res.exception)
