"""deploy/: systemd unit, udev rules, Zenoh router config, install script (dry run only)."""

from __future__ import annotations

import json
import re
import shutil
import subprocess
import sys
import time
from pathlib import Path

import pytest
import zenoh

from kinestream.conventions import SEGMENTS
from kinestream.zenoh_io import open_client

DEPLOY = Path(__file__).resolve().parents[2] / "deploy"


def _unit() -> dict[str, list[str]]:
    out: dict[str, list[str]] = {}
    for line in (DEPLOY / "kinestream.service").read_text().splitlines():
        if "=" in line and not line.lstrip().startswith(("#", ";")):
            k, v = line.split("=", 1)
            out.setdefault(k.strip(), []).append(v.strip())
    return out


def test_service_unit_directives():
    u = _unit()
    expect = {"Type": "notify", "Restart": "on-failure", "User": "kinestream",
              "SupplementaryGroups": "dialout", "StateDirectory": "kinestream", "LogsDirectory": "kinestream",
              "NoNewPrivileges": "yes", "WantedBy": "multi-user.target"}
    for k, v in expect.items():
        assert u.get(k) == [v], k
    assert 2 <= int(u["WatchdogSec"][0]) <= 60
    assert u["ExecStart"][0].startswith("/opt/kinestream/venv/bin/kinestream run ")
    assert "PrivateDevices" not in u  # it would hide the serial ports
    assert "NO_COLOR=1" in u["Environment"][0]


@pytest.mark.skipif(shutil.which("systemd-analyze") is None, reason="systemd-analyze not installed")
def test_service_unit_verifies():
    r = subprocess.run(["systemd-analyze", "verify", str(DEPLOY / "kinestream.service")], capture_output=True,
                       text=True, timeout=60)
    problems = [ln for ln in (r.stdout + r.stderr).splitlines()
                if ln.strip() and "/opt/kinestream/venv/bin/kinestream" not in ln]
    assert problems == []


def test_udev_rules_name_every_segment_for_dialout():
    rules = [ln for ln in (DEPLOY / "99-kinestream.rules").read_text().splitlines()
             if ln.strip() and not ln.startswith("#")]
    tty = [ln for ln in rules if 'SUBSYSTEM=="tty"' in ln]
    names = [re.search(r'SYMLINK\+="kinestream/imu_(\w+)"', ln).group(1) for ln in tty]
    assert names == list(SEGMENTS)
    serials = [re.search(r'ATTRS\{serial\}=="(\w+)"', ln).group(1) for ln in tty]
    assert len(set(serials)) == 7
    assert all('GROUP="dialout"' in ln and 'MODE="0660"' in ln for ln in tty)
    assert any('ATTR{latency_timer}="1"' in ln for ln in rules)


def test_router_config_loads_and_routes_client_to_client(sock_dir):
    cfg = zenoh.Config.from_file(str(DEPLOY / "zenoh-router.json5"))
    assert json.loads(cfg.get_json("mode")) == "router"
    assert json.loads(cfg.get_json("scouting/multicast/enabled")) is False
    ep = f"unixsock-stream/{sock_dir}/r.sock"
    cfg.insert_json5("listen/endpoints", json.dumps([ep]))  # private endpoint instead of 0.0.0.0:7447
    router = zenoh.open(cfg)
    a = b = None
    try:
        a, b = open_client([ep]), open_client([ep])
        sub = b.declare_subscriber("kinestream/x/angles", zenoh.handlers.FifoChannel(10))
        time.sleep(0.2)
        a.put("kinestream/x/angles", b"{}")
        deadline = time.monotonic() + 3
        got = None
        while got is None and time.monotonic() < deadline:
            got = sub.try_recv()
            time.sleep(0.01)
        assert got is not None and got.timestamp is not None  # routed and stamped by the router
    finally:
        for s in (a, b, router):
            if s is not None:
                s.close()


def test_install_script_dry_run():
    script = DEPLOY / "install.sh"
    assert subprocess.run(["bash", "-n", str(script)], timeout=30).returncode == 0
    r = subprocess.run(["bash", str(script), "--dry-run", "--python", sys.executable], capture_output=True,
                       text=True, timeout=60)
    assert r.returncode == 0, r.stderr
    cmds = [ln[2:] for ln in r.stdout.splitlines() if ln.startswith("+ ")]
    joined = "\n".join(cmds)
    assert "usermod -a -G dialout kinestream" in joined
    if not Path("/opt/kinestream/venv/bin/python").exists():
        assert f"{sys.executable} -m venv /opt/kinestream/venv" in cmds
    assert "/opt/kinestream/venv/bin/pip install --quiet --upgrade " + str(DEPLOY.parent) in joined
    assert f"install -m 0644 {DEPLOY}/kinestream.service /etc/systemd/system/kinestream.service" in joined
    assert f"install -m 0644 {DEPLOY}/99-kinestream.rules /etc/udev/rules.d/99-kinestream.rules" in joined
    assert cmds[-1] == "systemctl enable kinestream.service"
    bad = subprocess.run(["bash", str(script), "--frobnicate"], capture_output=True, text=True, timeout=30)
    assert bad.returncode == 2 and "unknown option --frobnicate" in bad.stderr
