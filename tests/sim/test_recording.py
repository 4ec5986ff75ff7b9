"""Recording folders written by the simulator: decoding, faults, layout, determinism, CLI."""

from __future__ import annotations

import json

import numpy as np
import pytest
from typer.testing import CliRunner

from kinestream.angles_file import read_angle_csv
from kinestream.capture import CaptureReader
from kinestream.conventions import ANGLE_COLUMNS, SEGMENTS
from kinestream.records import SampleFlag
from kinestream.sim import (
    FaultSpec,
    FaultSpecError,
    SensorSpec,
    SimulationError,
    read_truth,
    simulate,
    to_recording,
    write_recording,
)
from kinestream.sim.recording import FILES
from kinestream.sources import load_recording


def _check_exact(res, rec, float64=False):
    for seg in SEGMENTS:
        s, d = res.segments[seg], rec.segments[seg]
        assert len(d.t_s) == len(s.t_s), seg
        cast = (lambda x: x) if float64 else (lambda x: x.astype(np.float32).astype(float))
        assert np.array_equal(d.acc_m_s2, cast(s.acc_m_s2)), seg
        assert np.array_equal(d.gyr_rad_s, cast(s.gyr_rad_s)), seg
        assert np.array_equal(d.seq, s.seq - s.seq[0])
        # Xbus: each device's own clock from its first sample; khub: the hub clock from the first pelvis frame
        origin = s.t_device_s[0] if res.protocol == "xbus" else 0.0
        np.testing.assert_allclose(d.t_device_s, s.t_device_s - origin, atol=1e-9)
        np.testing.assert_allclose(d.t_s, s.t_s, atol=5e-4)  # host-clock alignment of the drivers
        assert not np.any(d.flags)


@pytest.mark.parametrize("protocol,float64", [("xbus", False), ("xbus", True), ("khub", False)])
def test_drivers_decode_exactly_the_simulated_samples(tmp_path, protocol, float64):
    res = simulate("home", 12.0, seed=6, protocol=protocol)
    write_recording(res, tmp_path / "r", float64=float64)
    _check_exact(res, load_recording(tmp_path / "r" / "recording.kcap"), float64)


def test_reads_hold_several_messages_and_split_them(tmp_path):
    res = simulate("treadmill", 8.0, seed=1)
    write_recording(res, tmp_path)
    reader = CaptureReader(tmp_path / "recording.kcap")
    recs = [r for r in reader if r.port == 0]
    sizes = np.array([len(r.data) for r in recs])
    msg = 54  # MTData2 with counter, time, 2 x float32 vectors and status
    assert sizes.mean() > 1.3 * msg
    split = np.mean([r.data[0] != 0xFA for r in recs[1:]])
    assert 0.01 < split < 0.5
    host = np.array([r.host_ns for r in recs])
    assert np.all(np.diff(host) > 0) and 6e6 < np.median(np.diff(host)) < 11e6


def test_faults_are_injected_and_decoders_recover(tmp_path):
    res = simulate("treadmill", 20.0, seed=3)
    write_recording(res, tmp_path, faults="garbage=3,bitflips=5e-5,drops=0.005,silence=2")
    rec = load_recording(tmp_path / "recording.kcap")
    applied = json.loads((tmp_path / "meta.json").read_text())["applied_faults"]
    silent = [int(k) for k, v in applied.items() if v["silent"]]
    assert len(silent) == 1 and silent[0] != 0
    for i, seg in enumerate(SEGMENTS):
        s, d = res.segments[seg], rec.segments[seg]
        a = applied[str(i)]
        assert a["garbage_bursts"] > 20 and a["bitflips"] > 0 and a["dropped_reads"] > 0
        # what got through is exactly what was simulated (checksums caught every corruption)
        j = d.seq
        assert np.array_equal(d.acc_m_s2, s.acc_m_s2[j].astype(np.float32).astype(float)), seg
        assert np.array_equal(d.gyr_rad_s, s.gyr_rad_s[j].astype(np.float32).astype(float)), seg
        lost = len(s.t_s) - len(d.t_s)
        assert lost == rec.stats[seg]["counter_gaps"] and lost > 0
        if i in silent:
            t0, t1 = a["silent"]
            inside = (d.t_s > t0 + 0.05) & (d.t_s < t1 - 0.05)
            assert not inside.any() and lost > 1.5 * res.rate_hz


def test_fault_option_parsing():
    assert not FaultSpec.parse("none").any
    full = FaultSpec.parse("all")
    assert full.garbage_per_s > 0 and full.bitflip_per_byte > 0
    assert full.drop_read_prob > 0 and full.silent_s > 0
    assert FaultSpec.parse("garbage=2, silence=5") == FaultSpec(garbage_per_s=2.0, silent_s=5.0)
    for bad in ("garbge", "drops=x", "drops=0.9", "silence=-1"):
        with pytest.raises(FaultSpecError):
            FaultSpec.parse(bad)


def test_folder_layout_and_truth_files(tmp_path):
    res = simulate("calibration", 10.0, seed=2, subject_seed=7, rate_hz=100.0)
    out = write_recording(res, tmp_path / "cal")
    assert sorted(p.name for p in out.iterdir()) == sorted(FILES)
    t, ang = read_angle_csv(out / "truth.csv")
    np.testing.assert_allclose(t, np.arange(1000) / 100.0, atol=1e-9)
    np.testing.assert_allclose(ang, res.truth.angles_deg, atol=6e-5)  # 4 decimals in the CSV
    meta = json.loads((out / "meta.json").read_text())
    assert meta["kind"] == "calibration" and meta["seed"] == 2 and meta["subject_seed"] == 7
    assert set(meta["mounts"]) == set(SEGMENTS) and np.shape(meta["mounts"]["foot_l"]["R"]) == (3, 3)
    truth, times = read_truth(out)
    for seg in SEGMENTS:
        assert np.array_equal(times[seg], res.segments[seg].t_s)
        assert np.array_equal(truth.imu_q[seg], res.truth.imu_q[seg])
        assert np.array_equal(truth.gyr_bias_rad_s[seg], res.truth.gyr_bias_rad_s[seg])
    assert truth.imu_to_joint_m.keys() == res.truth.imu_to_joint_m.keys()
    assert len(truth.imu_to_joint_m) == 12 and len(truth.hinge_axis) == 12
    assert np.array_equal(truth.joint_centres_m["knee_l"], res.truth.joint_centres_m["knee_l"])
    with pytest.raises(SimulationError, match="overwrite"):
        write_recording(res, out)
    write_recording(res, out, overwrite=True)
    with pytest.raises(SimulationError, match="protocol"):
        write_recording(res, tmp_path / "other", protocol="khub")


def test_same_seed_gives_byte_identical_output(tmp_path):
    for name, seed in (("a", 9), ("b", 9), ("c", 10)):
        write_recording(simulate("home", 6.0, seed=seed), tmp_path / name, faults="all")
    for f in FILES:
        assert (tmp_path / "a" / f).read_bytes() == (tmp_path / "b" / f).read_bytes(), f
    kcap = "recording.kcap"
    assert (tmp_path / "a" / kcap).read_bytes() != (tmp_path / "c" / kcap).read_bytes()


def test_cli_writes_a_recording(tmp_path):
    from kinestream.cli import app

    runner = CliRunner()
    out = tmp_path / "demo"
    r = runner.invoke(app, ["simulate", "treadmill", str(out), "--duration", "4", "--seed", "1",
                            "--protocol", "khub", "--rate", "60"])
    assert r.exit_code == 0, r.output
    assert "treadmill 4 s at 60 Hz" in r.output
    rec = load_recording(out / "recording.kcap")
    assert set(rec.segments) == set(SEGMENTS) and len(rec.segments["pelvis"].t_s) == 240
    again = runner.invoke(app, ["simulate", "treadmill", str(out), "--duration", "4"])
    assert isinstance(again.exception, SimulationError)
    bad = runner.invoke(app, ["simulate", "treadmill", str(tmp_path / "x"), "--faults", "nonsense"])
    assert isinstance(bad.exception, FaultSpecError)


@pytest.mark.shared
def test_statistics_resemble_the_reference_recordings(tmp_path, recordings_dir):
    ref = recordings_dir / "s01-treadmill"
    ref_meta = json.loads((ref / "meta.json").read_text())
    res = simulate("treadmill", 20.0, seed=1)
    write_recording(res, tmp_path)
    ours = json.loads((tmp_path / "meta.json").read_text())
    assert set(ref_meta) - {"mounts"} <= set(ours)  # same facts (and more)
    # bytes per second of capture within 5 %: same messages, same framing
    rate_ref = (ref / "recording.kcap").stat().st_size / ref_meta["duration"]
    rate_ours = (tmp_path / "recording.kcap").stat().st_size / 20.0
    assert abs(rate_ours / rate_ref - 1) < 0.05
    # gait-shaped truth of a similar size: ranges of the main sagittal angles within 35 %
    _, ref_ang = read_angle_csv(ref / "truth.csv")
    walk = res.truth.t_s > 6.0
    for col in ("hip_flexion_r", "knee_flexion_r", "ankle_dorsiflexion_r"):
        k = ANGLE_COLUMNS.index(col)
        r_ref = np.ptp(ref_ang[:, k])
        r_ours = np.ptp(res.truth.angles_deg[walk, k])
        assert abs(r_ours / r_ref - 1) < 0.35, (col, r_ours, r_ref)


def test_saturation_is_flagged_on_the_wire_at_400_hz(tmp_path):
    res = simulate("treadmill", 5.0, seed=4, rate_hz=400.0, spec=SensorSpec(gyr_range=2.0, acc_range=30.0))
    clipped = {seg: res.segments[seg].clip != 0 for seg in SEGMENTS}
    assert clipped["shank_r"].any() and not clipped["pelvis"].any()
    assert np.abs(res.segments["shank_r"].gyr_rad_s).max() <= 2.0
    for proto, path in (("xbus", tmp_path / "x"), ("khub", tmp_path / "k")):
        r = res if proto == "xbus" else simulate("treadmill", 5.0, seed=4, rate_hz=400.0, protocol="khub",
                                                 spec=SensorSpec(gyr_range=2.0, acc_range=30.0))
        write_recording(r, path)
        rec = load_recording(path / "recording.kcap")
        for seg in SEGMENTS:
            sat = (rec.segments[seg].flags & int(SampleFlag.SATURATED)) != 0
            assert np.array_equal(sat, r.segments[seg].clip != 0), (proto, seg)
            assert rec.stats[seg]["saturated"] == int(sat.sum())
    mem = to_recording(res)
    for seg in SEGMENTS:
        assert np.array_equal(mem.segments[seg].flags != 0, clipped[seg])
        assert np.array_equal(mem.segments[seg].acc_m_s2, res.segments[seg].acc_m_s2)
