"""OpenSim .mot export: names, signs, round trip through the CLI."""

import numpy as np
from typer.testing import CliRunner

from kinestream.angles_file import write_angle_csv
from kinestream.cli import app
from kinestream.conventions import ANGLE_COLUMNS
from kinestream.mot_file import read_mot, write_mot


def test_signs_and_columns(tmp_path):
    t = np.array([0.0, 0.01])
    a = np.tile(np.arange(18, dtype=float) + 1.0, (2, 1))
    names, data = read_mot(write_mot(tmp_path / "a.mot", t, a))
    assert names[0] == "time" and len(names) == 13
    col = dict(zip(names, data[0], strict=True))
    assert col["knee_angle_r"] == -a[0, ANGLE_COLUMNS.index("knee_flexion_r")]
    assert col["knee_angle_l"] == -a[0, ANGLE_COLUMNS.index("knee_flexion_l")]
    assert col["hip_adduction_l"] == a[0, ANGLE_COLUMNS.index("hip_adduction_l")]
    assert col["subtalar_angle_r"] == a[0, ANGLE_COLUMNS.index("ankle_inversion_r")]
    assert "knee_rotation_r" not in col


def test_cli_export(tmp_path):
    t = np.arange(5) * 0.1
    a = np.zeros((5, 18))
    a[:, ANGLE_COLUMNS.index("ankle_dorsiflexion_l")] = 7.5
    csv = write_angle_csv(tmp_path / "a.csv", t, a)
    res = CliRunner().invoke(app, ["export", str(csv), "-o", str(tmp_path / "a.mot")])
    assert res.exit_code == 0, res.output
    names, data = read_mot(tmp_path / "a.mot")
    assert np.allclose(data[:, names.index("ankle_angle_l")], 7.5)
    head = (tmp_path / "a.mot").read_text().splitlines()[:6]
    assert head[2] == "nRows=5" and head[4] == "inDegrees=yes"
    bad = CliRunner().invoke(app, ["export", str(csv), "-o", str(tmp_path / "a.txt")])
    assert bad.exit_code != 0
