"""Angle CSV writer/reader: format of conventions.md, NaN as empty, never overwrite."""

import numpy as np
import pytest

from kinestream.angles_file import AngleCsvWriter, AngleFileError, read_angle_csv, write_angle_csv
from kinestream.conventions import TABLE_COLUMNS


def test_roundtrip_with_nan(tmp_path):
    t = np.arange(10) * 0.01
    a = np.random.default_rng(0).normal(size=(10, 18)) * 30
    a[3, 4] = np.nan
    path = write_angle_csv(tmp_path / "a.csv", t, a)
    lines = path.read_text().splitlines()
    assert lines[0] == ",".join(TABLE_COLUMNS)
    assert ",," in lines[4]  # NaN written as an empty cell
    t2, a2 = read_angle_csv(path)
    np.testing.assert_allclose(t2, t, atol=1e-5)
    np.testing.assert_allclose(a2, a, atol=1e-4)
    assert np.isnan(a2[3, 4])


def test_existing_file_is_appended_not_overwritten(tmp_path):
    p = tmp_path / "a.csv"
    write_angle_csv(p, np.array([0.0]), np.zeros((1, 18)))
    write_angle_csv(p, np.array([1.0]), np.ones((1, 18)))
    t, a = read_angle_csv(p)
    np.testing.assert_allclose(t, [0.0, 1.0])


def test_foreign_file_is_left_alone(tmp_path):
    p = tmp_path / "a.csv"
    p.write_text("something else\n1,2\n")
    w = AngleCsvWriter(p)
    w.write(0.0, np.zeros(18))
    w.close()
    assert p.read_text() == "something else\n1,2\n"
    assert w.path != p and w.path.exists()


def test_partial_last_line_tolerated(tmp_path):
    p = write_angle_csv(tmp_path / "a.csv", np.arange(3) * 0.1, np.zeros((3, 18)))
    with open(p, "a") as f:
        f.write("0.30000,1.0,2.")  # a power cut mid-row
    t, _ = read_angle_csv(p)
    assert len(t) >= 3


def test_not_an_angle_table(tmp_path):
    p = tmp_path / "x.csv"
    p.write_text("a,b\n1,2\n")
    with pytest.raises(AngleFileError, match="missing columns"):
        read_angle_csv(p)
    with pytest.raises(AngleFileError, match="no such file"):
        read_angle_csv(tmp_path / "nope.csv")
