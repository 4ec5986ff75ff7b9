"""Real 7-IMU data (qmt full-body example, no truth): importer and a whole-pipeline smoke run."""

from __future__ import annotations

import numpy as np
import pytest

from kinestream.conventions import SEGMENTS
from kinestream.errors import RecordingError
from kinestream.qmt_import import load_qmt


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
