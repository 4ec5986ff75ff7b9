"""``kinestream run`` as a process: clean SIGTERM shutdown, resume from persisted state, Zenoh."""

from __future__ import annotations

import json
import os
import re
import shutil
import signal
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np
import pytest

from kinestream.angles_file import read_angle_csv
from kinestream.conventions import ANGLE_COLUMNS
from kinestream.state_store import StateStore

ROOT = Path(__file__).resolve().parents[2]


def _run(*args: str, **kw) -> subprocess.Popen:
    env = dict(os.environ, PYTHONUNBUFFERED="1")
    return subprocess.Popen([sys.executable, "-m", "kinestream", *args], cwd=ROOT, env=env,
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, **kw)


def _rows(path: Path) -> int:
    if not path.is_file():
        return 0
    with open(path, encoding="utf-8") as f:
        return max(0, sum(1 for _ in f) - 1)


def _last_time(path: Path) -> float:
    if not path.is_file():
        return -1.0
    with open(path, "rb") as f:
        lines = f.read().splitlines()
    try:
        return float(lines[-1].split(b",")[0]) if len(lines) > 1 else -1.0
    except ValueError:
        return -1.0


def _calibration_column(path: Path) -> set[str]:
    with open(path, encoding="utf-8") as f:
        header = f.readline().strip().split(",")
        i = header.index("calibration")
        return {line.split(",")[i] for line in f if line.strip()}


@pytest.fixture(scope="module")
def sigterm_run(sim_treadmill, tmp_path_factory):
    """Real-time replay stopped by SIGTERM once refined rows are on disk."""
    out = tmp_path_factory.mktemp("sigterm")
    csv = out / "angles.csv"
    p = _run("run", str(sim_treadmill / "recording.kcap"), "--no-zenoh", "-o", str(csv), "--speed", "1.0",
             "--selfcal-s", "6", "--no-warmup-refine", "--state-dir", str(out / "state"))
    deadline = time.monotonic() + 90
    while _last_time(csv) < 6.5 and time.monotonic() < deadline and p.poll() is None:
        time.sleep(0.2)
    rows_before = _rows(csv)
    t_signal = time.monotonic()
    p.send_signal(signal.SIGTERM)
    try:
        _, err = p.communicate(timeout=60)
    except subprocess.TimeoutExpired:
        p.kill()
        _, err = p.communicate()
        pytest.fail(f"run did not stop within 60 s of SIGTERM; stderr: {err[-2000:]}")
    return p.returncode, rows_before, time.monotonic() - t_signal, csv, out, err


def test_sigterm_exits_zero_and_flushes(sigterm_run):
    rc, rows_before, stop_s, csv, out, err = sigterm_run
    assert rc == 0, err[-2000:]
    assert rows_before >= 100
    assert "stopped on request" in err
    t, a = read_angle_csv(csv)
    # the smoother window was flushed: more rows than at the signal, all complete and monotonic
    assert len(t) > rows_before
    assert np.all(np.diff(t) > 0) and np.all(np.isfinite(a))
    with open(csv, "rb") as f:
        assert f.read().endswith(b"\n")
    assert t[-1] < 13.5  # it stopped before the end of the 14 s recording
    doc = StateStore(out / "state").load()
    assert doc is not None and len(doc["axes"]) >= 7


def test_resume_from_persisted_state(sigterm_run, sim_treadmill, tmp_path):
    _, _, _, csv_first, out, _ = sigterm_run
    saved = json.loads((out / "state" / "streaming_state.json").read_text())
    csv = tmp_path / "resumed.csv"
    p = _run("run", str(sim_treadmill / "recording.kcap"), "--no-zenoh", "-o", str(csv),
             "--state-dir", str(out / "state"), "--init-s", "3")
    _, err = p.communicate(timeout=300)
    assert p.returncode == 0, err[-2000:]
    assert "resuming from" in err
    # warm-up of a resumed run is the short heading alignment, not a self-calibration
    m = re.search(r"warm-up over ([\d.]+) s of data \((\w+)\)", err)
    assert m is not None and m.group(2) == saved["state"]
    assert 3.0 <= float(m.group(1)) < 10.0  # not the 30 s self-calibration of a fresh start
    assert _calibration_column(csv) == {saved["state"]}
    # the resumed run gives the same angles as the first one where both exist
    t1, a1 = read_angle_csv(csv_first)
    t2, a2 = read_angle_csv(csv)
    common, i1, i2 = np.intersect1d(np.round(t1, 4), np.round(t2, 4), return_indices=True)
    common_mask = common > 5.0
    assert common_mask.sum() > 200
    k = ANGLE_COLUMNS.index("knee_flexion_r")
    d = a1[i1[common_mask], k] - a2[i2[common_mask], k]
    assert np.sqrt(np.mean((d - d.mean()) ** 2)) < 3.0


def test_missing_source_is_one_line_error(tmp_path):
    p = _run("run", str(tmp_path / "nothing.kcap"), "--no-zenoh")
    _, err = p.communicate(timeout=60)
    assert p.returncode == 2
    assert "kinestream: error:" in err and "Traceback" not in err


def test_publishes_live_and_health_over_unix_socket(sim_treadmill, tmp_path):
    from kinestream.zenoh_io import BoxKeys, angles_payload_problems, decode_angles, open_client

    sock = Path(tempfile.mkdtemp(prefix="ks", dir="/tmp"))
    ep = f"unixsock-stream/{sock}/z.sock"
    p = _run("run", str(sim_treadmill / "recording.kcap"), "--speed", "1.0", "--selfcal-s", "4",
             "--no-warmup-refine", "--zenoh-listen", ep, "--box-id", "boxtest")
    got: dict[str, list] = {"live": [], "health": []}
    session = None
    try:
        deadline = time.monotonic() + 30
        while session is None and time.monotonic() < deadline:
            try:
                session = open_client([ep])
            except Exception:
                time.sleep(0.3)
        assert session is not None, "no Zenoh session on the unix socket"
        keys = BoxKeys("kinestream", "boxtest")
        s1 = session.declare_subscriber(keys.angles_live, lambda s: got["live"].append(bytes(s.payload)))
        s2 = session.declare_subscriber(keys.health, lambda s: got["health"].append(bytes(s.payload)))
        deadline = time.monotonic() + 40
        while (len(got["live"]) < 20 or not got["health"]) and time.monotonic() < deadline:
            time.sleep(0.2)
        s1.undeclare()
        s2.undeclare()
        config = [json.loads(r.ok.payload.to_bytes()) for r in session.get(keys.state("config"), timeout=3.0)
                  if r.ok is not None]
    finally:
        p.send_signal(signal.SIGTERM)
        _, err = p.communicate(timeout=60)
        if session is not None:
            session.close()
        shutil.rmtree(sock, ignore_errors=True)
    assert p.returncode == 0, err[-2000:]
    assert len(got["live"]) >= 20, err[-2000:]
    doc = decode_angles(got["live"][-1], "boxtest")
    assert angles_payload_problems(doc) == []
    health = json.loads(got["health"][-1])
    assert health["calibration"] in ("none", "provisional", "calibrated")
    assert "smoother" in health["stages"]
    assert config and config[0]["box"] == "boxtest"
    run_cfg = config[0]["config"]
    assert run_cfg["source"].endswith("recording.kcap") and run_cfg["streaming"]["lag_s"] > 0


def test_the_box_configuration_sets_the_smoother_lag_and_keyframe_rate(tmp_path):
    """[estimator] lag_s / keyframe_rate_hz reach the streaming estimator; --lag-s overrides the lag;
    a recording (no configuration) keeps the defaults."""
    from kinestream.cli.run import streaming_options
    from kinestream.config import load_config

    example = Path(__file__).resolve().parents[2] / "deploy" / "example.toml"
    text = example.read_text().replace("lag_s = 4.0", "lag_s = 6.0").replace(
        "keyframe_rate_hz = 5.0", "keyframe_rate_hz = 2.5")
    (tmp_path / "box.toml").write_text(text)
    cfg = load_config(tmp_path / "box.toml")
    opts = streaming_options(cfg, None, selfcal_s=20.0)
    assert (opts.lag_s, opts.keyframe_rate_hz, opts.selfcal_s) == (6.0, 2.5, 20.0)
    assert streaming_options(cfg, 3.0).lag_s == 3.0
    assert streaming_options(None, None).lag_s == 4.0
