"""Time alignment against synthetic device clocks with known drift, offsets and host read jitter."""

from __future__ import annotations

import math

import numpy as np
import pytest

from kinestream.drivers.timealign import AlignParams, ClockFit, TimeAligner
from kinestream.records import ImuSample, SampleFlag

PERIOD = 0.005
_ZERO = np.zeros(3)


def _device_events(rng, name, duration_s, drift, t_on, jump_at=None):
    """(true time, device time, flags) of every sample of one device; device clock rate = 1 + drift."""
    k = np.arange(int(duration_s / PERIOD))
    t_true = t_on + k * PERIOD / (1.0 + drift)
    tau = k * PERIOD
    flags = np.zeros(len(k), dtype=int)
    if jump_at is not None:
        # Reboot: the device restarts 0.3 s later with a new clock origin; t_device_s continues
        # one period after the last sample (as the decoders do) but the true time leaps.
        j = int(np.searchsorted(t_true, jump_at))
        t_true[j:] += 0.3
        flags[j] = int(SampleFlag.CLOCK_JUMP)
    return name, t_true, tau, flags


def _host_reads(rng, t_true, read_s=0.008, jitter_s=0.002):
    """Host arrival (s) of each sample: first read after sample time + transport latency."""
    lat = 0.0002 + rng.exponential(0.0004, len(t_true))
    avail = t_true + lat
    reads = np.cumsum(read_s + rng.uniform(-jitter_s, jitter_s, int((avail[-1] + 1) / read_s * 1.5)))
    reads += rng.uniform(0, read_s)
    idx = np.searchsorted(reads, avail)
    return reads[idx]


def _run(devices, rng, params=None):
    """Push all samples in host-arrival order; return name -> (t_s aligned array, true pelvis time)."""
    events = []
    for name, t_true, tau, flags in devices:
        host = _host_reads(rng, t_true)
        for i in range(len(tau)):
            events.append((host[i], t_true[i], name, i, tau[i], flags[i]))
    events.sort(key=lambda e: (e[0], e[1]))
    al = TimeAligner(params=params)
    out = {name: {} for name, *_ in devices}
    for host, _t, name, i, tau, fl in events:
        s = ImuSample(name, float(tau), math.nan, _ZERO, _ZERO, i, SampleFlag(int(fl)))
        for a in al.push(s, int(round(host * 1e9)), name):
            out[a.segment][a.seq] = a.t_s
    for a in al.flush():
        out[a.segment][a.seq] = a.t_s
    return out, al


@pytest.mark.parametrize("seed", [1, pytest.param(2, marks=pytest.mark.slow)])
def test_aligned_times_agree_over_ten_minutes(seed):
    rng = np.random.default_rng(seed)
    duration = 600.0
    drifts = {"pelvis": rng.uniform(-30, 30) * 1e-6, "thigh_r": rng.uniform(-30, 30) * 1e-6,
              "foot_l": rng.uniform(-30, 30) * 1e-6}
    drifts["thigh_r"] = math.copysign(30e-6, -drifts["pelvis"]) if abs(drifts["pelvis"]) > 0 else 30e-6
    devices = [_device_events(rng, n, duration, d, rng.uniform(0.0, 0.2)) for n, d in drifts.items()]
    out, al = _run(devices, rng)
    t_p0 = devices[0][1][0]
    for name, t_true, _tau, _fl in devices:
        got = out[name]
        assert len(got) == len(t_true), f"{name}: every sample must come out"
        ts = np.array([got[i] for i in range(len(t_true))])
        truth = (t_true - t_p0) * (1.0 + drifts["pelvis"])
        err = ts - truth
        if name == "pelvis":
            np.testing.assert_allclose(ts, np.arange(len(ts)) * PERIOD, atol=1e-9)
            continue
        assert np.all(np.diff(ts) > 0), f"{name}: aligned time must be strictly increasing"
        assert np.max(np.abs(np.diff(ts) - PERIOD)) < 2e-5, f"{name}: no jumps in the mapping"
        # Within one sample period everywhere, and much better after the first minute.
        assert np.max(np.abs(err)) < PERIOD, f"{name}: max error {np.max(np.abs(err)) * 1e3:.2f} ms"
        late = truth > 60.0
        assert np.max(np.abs(err[late] - np.median(err[late]))) < 5e-4
        assert abs(np.median(err[late])) < 1e-3
    info = al.clock_info()
    for name, d in drifts.items():
        rel = ((1 + d) / (1 + drifts["pelvis"]) - 1) * 1e6
        assert abs(info[name]["drift_ppm"] - rel) < 3.0, (name, info[name]["drift_ppm"], rel)


def test_clock_jump_restarts_fit_and_keeps_time_line():
    rng = np.random.default_rng(7)
    drifts = {"pelvis": 20e-6, "shank_r": -25e-6}
    devices = [
        _device_events(rng, "pelvis", 120.0, drifts["pelvis"], 0.05),
        _device_events(rng, "shank_r", 120.0, drifts["shank_r"], 0.11, jump_at=60.0),
    ]
    out, al = _run(devices, rng)
    t_p0 = devices[0][1][0]
    name, t_true, _tau, flags = devices[1]
    ts = np.array([out[name][i] for i in range(len(t_true))])
    truth = (t_true - t_p0) * (1.0 + drifts["pelvis"])
    err = ts - truth
    j = int(np.flatnonzero(flags)[0])
    assert np.max(np.abs(err)) < PERIOD
    assert np.max(np.abs(err[j + 400 :])) < 1e-3
    assert ts[j] - ts[j - 1] > 0.25  # the real 0.3 s outage shows up in output time
    assert al.clock_info()["shank_r"]["clock_jumps"] == 1


def test_reference_jump_keeps_output_continuous():
    rng = np.random.default_rng(11)
    devices = [
        _device_events(rng, "pelvis", 60.0, 10e-6, 0.0, jump_at=30.0),
        _device_events(rng, "foot_r", 60.0, -10e-6, 0.02),
    ]
    out, _ = _run(devices, rng)
    t_p0 = devices[0][1][0]
    for name, t_true, _tau, _f in devices:
        ts = np.array([out[name][i] for i in range(len(t_true))])
        err = ts - (t_true - t_p0) * (1.0 + 10e-6)
        assert np.max(np.abs(err)) < PERIOD, name


def test_lower_envelope_ignores_late_blocks():
    fit = ClockFit(AlignParams(block_s=1.0))
    rng = np.random.default_rng(3)
    tau = np.arange(0, 60, PERIOD)
    host = 5.0 + tau * (1 + 40e-6) + rng.exponential(0.002, len(tau))
    host[(tau > 20) & (tau < 23)] += 0.05  # a host stall: every read late for 3 s
    for a, b in zip(tau, host, strict=True):
        fit.add(float(a), float(b))
    assert abs(fit.c - 40e-6) < 2e-6
    assert abs(fit.host_of(30.0) - (5.0 + 30.0 * (1 + 40e-6))) < 3e-4
    assert len(fit.blocks) <= fit.blocks.maxlen


def test_hub_reference_clock_is_identity():
    al = TimeAligner()
    out = []
    for k in range(400):
        for seg in ("thigh_r", "pelvis"):  # pelvis second: the thigh sample waits for the origin
            s = ImuSample(seg, 2.0 + k * PERIOD, math.nan, _ZERO, _ZERO, k)
            out += al.push(s, int((3.0 + k * PERIOD + 0.004) * 1e9), "khub0")
    out += al.flush()
    t = {seg: [a.t_s for a in out if a.segment == seg] for seg in ("thigh_r", "pelvis")}
    np.testing.assert_allclose(t["pelvis"], np.arange(400) * PERIOD, atol=1e-12)
    np.testing.assert_allclose(t["thigh_r"], np.arange(400) * PERIOD, atol=1e-12)
