"""Real 7-IMU data (qmt full-body example, no truth): importer and a whole-pipeline run whose
angles stay within physiological ranges."""

from __future__ import annotations

import numpy as np
import pytest

from kinestream.conventions import ANGLE_COLUMNS, SEGMENTS
from kinestream.errors import RecordingError
from kinestream.qmt_import import load_qmt

#: Per DOF, bounds (deg) on the 1st and 99th percentile of the qmt recording's refined angles:
#: the physiological range (hip flexion -30..130, adduction -45..45, rotation -60..60; knee flexion
#: -15..160, adduction -45..45, rotation -60..60; ankle -60..60), narrowed to what the pipeline
#: achieves on that recording plus a margin of about 10°. Achieved, right / left: hip 0..80 / -4..78,
#: -2..26 / -2..25, -20..18 / 7..50; knee 2..113 / 1..105, -19..31 / -18..42, -32..19 / -34..16;
#: ankle -18..25 / -13..21, -24..11 / -17..8, -17..22 / -15..20.
QMT_BOUNDS_DEG = {
    "hip_flexion": (-15.0, 90.0), "hip_adduction": (-15.0, 35.0), "hip_rotation": (-30.0, 60.0),
    "knee_flexion": (-10.0, 125.0), "knee_adduction": (-30.0, 45.0), "knee_rotation": (-45.0, 30.0),
    "ankle_dorsiflexion": (-30.0, 35.0), "ankle_inversion": (-35.0, 20.0), "ankle_rotation": (-30.0, 30.0),
}


@pytest.fixture(scope="module")
def qmt_path(shared_dir):
    p = shared_dir / "realdata" / "qmt_full_body" / "full_body_example_data.mat"
    if not p.is_file():
        pytest.skip(f"{p} absent")
    return p


def test_qmt_importer_maps_the_seven_segments(qmt_path):
    rec = load_qmt(qmt_path)
    assert set(rec.segments) == set(SEGMENTS)
    for seg, d in rec.segments.items():
        assert len(d) == 10000 and d.rate_hz == pytest.approx(100.0, rel=1e-6)
        assert d.t_s[0] == 0.0
        # near-static stretch (60-80 s of the original clock): specific force ≈ g, rates ≈ 0
        m = (d.t_s > 22) & (d.t_s < 38)
        assert np.linalg.norm(d.acc_m_s2[m], axis=1).mean() == pytest.approx(9.9, abs=0.4), seg
        assert np.abs(d.gyr_rad_s[m]).mean() < 0.05, seg


def test_qmt_importer_rejects_other_files(tmp_path):
    bad = tmp_path / "x.mat"
    bad.write_bytes(b"not a mat file")
    with pytest.raises(RecordingError):
        load_qmt(bad)


@pytest.mark.slow
def test_qmt_whole_pipeline_runs(qmt_path, tmp_path):
    from kinestream.angles_file import read_angle_csv
    from kinestream.estimator.streaming import StreamingEstimator
    from kinestream.listeners import CsvListener
    from kinestream.pipeline import Pipeline
    from kinestream.qmt_import import open_qmt

    csv = CsvListener(tmp_path / "qmt.csv")
    est = StreamingEstimator()
    st = Pipeline(open_qmt(qmt_path), est, [csv]).run()
    t, a = read_angle_csv(csv.path)
    assert st.samples == 70000 and len(t) == 10000
    assert np.all(np.diff(t) > 0) and np.all(np.isfinite(a))
    # its knees fail the hinge test (an orientation-free one too): the data does not fit the body
    # model, and the estimator says so instead of presenting the angles as trustworthy
    assert est.model_fit["unfit"] == ["knee_r", "knee_l"]
    # the pelvis-only smoother this leaves streams without a numerical failure (a re-anchor loses
    # the window; before the isolated pelvis lost its angular-velocity variables: 10 in 100 s)
    assert est.failures == 0 and est.restarts == 0
    # ... and still gives physiological angles (1st-99th percentile inside the bounds)
    p1, p99 = np.percentile(a, [1.0, 99.0], axis=0)
    for i, col in enumerate(ANGLE_COLUMNS):
        lo, hi = QMT_BOUNDS_DEG[col.rsplit("_", 1)[0]]
        assert lo <= p1[i] and p99[i] <= hi, (col, p1[i], p99[i])
