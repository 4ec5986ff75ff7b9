"""Accuracy and cost of the orientation front end, side by side with VQF (6D) and Madgwick (imufusion).

``python -m kinestream.bench fusion [--quick] [--broad DIR] [--seeds 1 2 3] [--duration S] [--match TEXT]``

Cases: simulator runs with truth (treadmill, home, calibration; several seeds; all seven IMUs of a
run pooled) when :func:`kinestream.sim.simulate` is available, and the BROAD trials (one real IMU with
optical truth, evaluated on the ``movement`` mask). ``start`` cases are the treadmill runs cut to begin
``START_LEAD_S`` before each IMU starts to move, scored over their first ``START_EVAL_S``: a subject who
walks off right away, so the filter never sees rest and learns its bias in motion (the simulator's runs
otherwise begin with a few seconds of standing). Metrics per case and method:

* inclination RMSE, degrees: angle between the true and the estimated gravity direction in the sensor
  frame (heading-free);
* heading drift, °/min: |slope| of a least-squares line through the unwrapped heading error (twist
  about nav z of ``R_est R_trueᵀ``) over time, which removes the initial heading offset;
* cost, µs of CPU per sample (process time of the whole run divided by the number of samples).

VQF and imufusion are benchmark-only dependencies (the ``bench`` extra). The table is printed; nothing is
asserted.
"""

from __future__ import annotations

import argparse
import logging
import math
import time
from collections.abc import Callable, Iterator
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from kinestream.bench import SHARED_DIR
from kinestream.fusion import FusionParams, run_batch

log = logging.getLogger(__name__)

DEFAULT_BROAD = SHARED_DIR / "realdata" / "broad"
SIM_KINDS = ("treadmill", "home", "calibration")
#: in-motion start: lead before the motion onset, s, shorter than the rest detector's minimum
#: (FusionParams.rest_min_s, 1 s) so no rest is detected; the onset is the first sample turning faster
#: than START_ONSET_RAD_S; the start-up is scored over START_EVAL_S
START_LEAD_S = 0.5
START_ONSET_RAD_S = math.radians(10.0)
START_EVAL_S = 10.0


@dataclass
class Case:
    """One IMU stream with truth: t_s (N,), acc (N, 3) m/s², gyr (N, 3) rad/s, q_true (N, 4) sensor → nav
    (w, x, y, z; NaN rows where the truth is missing), mask (N,) bool of samples to evaluate, flags (N,)
    SampleFlag bits or None (only our filter reads them)."""

    group: str
    name: str
    t_s: np.ndarray
    acc: np.ndarray
    gyr: np.ndarray
    q_true: np.ndarray
    mask: np.ndarray
    flags: np.ndarray | None = None


# ---------------------------------------------------------------------------- methods
#: sensor model per data source: the simulator's gyroscope samples the instantaneous rate (midpoint
#: integration, the default); BROAD's myon gyroscope behaves like a mean rate over the sample interval
#: (measured: midpoint integration raises its fast-rotation inclination RMSE from 1.0° to 1.6°, while the
#: end-of-interval rule doubles the simulator's treadmill RMSE, 0.21° -> 0.44°: a property of the sensor,
#: not a tuning choice).
GROUP_PARAMS: dict[str, FusionParams] = {"broad": FusionParams(gyr_midpoint=False)}


def _ours(params: FusionParams | None, smooth: bool) -> Callable[[Case], np.ndarray]:
    def run(c: Case) -> np.ndarray:
        p = params if params is not None else GROUP_PARAMS.get(c.group)
        return run_batch(c.t_s, c.acc, c.gyr, params=p, smooth=smooth, flags=c.flags).q_wxyz

    return run


def _vqf(c: Case) -> np.ndarray:
    from vqf import VQF

    dt = float(np.median(np.diff(c.t_s)))
    out = VQF(dt).updateBatch(np.ascontiguousarray(c.gyr), np.ascontiguousarray(c.acc))
    return out["quat6D"]


def _madgwick(c: Case) -> np.ndarray:
    import imufusion

    dt = float(np.median(np.diff(c.t_s)))
    settings = imufusion.AhrsSettings()
    settings.convention = imufusion.CONVENTION_NWU  # z up, like our nav frame
    settings.gain = 0.5
    settings.gyroscope_range = 2000.0
    settings.acceleration_rejection = 10.0
    settings.rejection_timeout = 5.0
    settings.sample_rate = 1.0 / dt
    ahrs = imufusion.Ahrs()
    ahrs.set_settings(settings)
    gyr_deg = np.degrees(c.gyr)
    acc_g = c.acc / 9.81
    q = np.empty((len(c.t_s), 4))
    for i in range(len(c.t_s)):
        ahrs.update_no_magnetometer(gyr_deg[i], acc_g[i])
        q[i] = ahrs.get_quaternion()
    return q


def methods(params: FusionParams | None = None) -> dict[str, Callable[[Case], np.ndarray]]:
    """Name → function(case) returning estimated quaternions (N, 4), sensor → nav, scalar first."""
    return {
        "ekf": _ours(params, smooth=False),
        "ekf-smooth": _ours(params, smooth=True),
        "vqf": _vqf,
        "madgwick": _madgwick,
    }


# ---------------------------------------------------------------------------- metrics
def _up_in_sensor(q: np.ndarray) -> np.ndarray:
    """Third row of R(q): the nav z axis expressed in the sensor frame, (N, 3)."""
    w, x, y, z = q.T
    return np.column_stack([2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y)])


def inclination_error_deg(q_est: np.ndarray, q_true: np.ndarray) -> np.ndarray:
    """Angle between the estimated and the true gravity direction in the sensor frame, (N,) degrees."""
    u, v = _up_in_sensor(q_est), _up_in_sensor(q_true)
    u /= np.linalg.norm(u, axis=1, keepdims=True)
    v /= np.linalg.norm(v, axis=1, keepdims=True)
    cross = np.linalg.norm(np.cross(u, v), axis=1)
    return np.degrees(np.arctan2(cross, np.sum(u * v, axis=1)))


def heading_error_rad(q_est: np.ndarray, q_true: np.ndarray) -> np.ndarray:
    """Twist about nav z of ``R_est R_trueᵀ``, (N,) rad, wrapped to (−π, π]."""
    w1, x1, y1, z1 = q_est.T
    w2, x2, y2, z2 = q_true.T
    # d = q_est ⊗ conj(q_true); only w and z are needed for the twist about z
    dw = w1 * w2 + x1 * x2 + y1 * y2 + z1 * z2
    dz = -w1 * z2 + x1 * y2 - y1 * x2 + z1 * w2
    return 2.0 * np.arctan2(dz, dw)


def heading_drift_deg_min(t_s: np.ndarray, q_est: np.ndarray, q_true: np.ndarray, mask: np.ndarray) -> float:
    """|slope| of the unwrapped heading error over the masked samples, degrees per minute."""
    ok = mask & np.all(np.isfinite(q_est), axis=1) & np.all(np.isfinite(q_true), axis=1)
    if ok.sum() < 10:
        return math.nan
    h = np.unwrap(2.0 * heading_error_rad(q_est[ok], q_true[ok])) / 2.0  # twist is defined modulo π·2
    slope = np.polyfit(t_s[ok] - t_s[ok][0], h, 1)[0]
    return abs(math.degrees(slope) * 60.0)


@dataclass
class Score:
    incl_rmse_deg: float
    drift_deg_min: float
    us_per_sample: float


def score(c: Case, q_est: np.ndarray, cpu_s: float) -> Score:
    ok = c.mask & np.all(np.isfinite(c.q_true), axis=1) & np.all(np.isfinite(q_est), axis=1)
    e = inclination_error_deg(q_est[ok], c.q_true[ok])
    return Score(float(np.sqrt(np.mean(e**2))) if len(e) else math.nan,
                 heading_drift_deg_min(c.t_s, q_est, c.q_true, c.mask), cpu_s / len(c.t_s) * 1e6)


# ---------------------------------------------------------------------------- data
def broad_cases(folder: Path, quick: bool) -> Iterator[Case]:
    """The BROAD trials found in ``folder`` (truth opt_quat: IMU frame → optical z-up frame)."""
    import h5py

    files = sorted(folder.glob("*.hdf5"))
    if quick:
        files = files[::3]
    for f in files:
        with h5py.File(f, "r") as g:
            fs = float(g.attrs["sampling_rate"])
            gyr, acc = g["imu_gyr"][()], g["imu_acc"][()]
            q_true, mask = g["opt_quat"][()], g["movement"][()].astype(bool)
        n = len(gyr)
        yield Case("broad", f.stem, np.arange(n) / fs, acc, gyr, q_true, mask.reshape(-1))


def sim_cases(seeds: list[int], duration_s: float) -> Iterator[Case]:
    """Simulator runs (all seven IMUs of a run, one case each), when kinestream.sim provides simulate."""
    try:
        from kinestream.sim import simulate
    except ImportError:
        log.warning("kinestream.sim.simulate is not available: simulator cases skipped")
        return
    from kinestream.conventions import SEGMENTS
    from kinestream.records import SampleFlag

    for kind in SIM_KINDS:
        for seed in seeds:
            res = simulate(kind, duration_s, seed)
            for seg in SEGMENTS:
                s = res.segments[seg]
                flags = np.where(s.clip != 0, int(SampleFlag.SATURATED), 0)
                c = Case(f"sim/{kind}", f"{kind}/s{seed}/{seg}", np.asarray(s.t_s), np.asarray(s.acc_m_s2),
                         np.asarray(s.gyr_rad_s), np.asarray(res.truth.imu_q[seg]),
                         np.ones(len(s.t_s), dtype=bool), flags)
                yield c
                if kind == "treadmill":
                    start = in_motion_start(c)
                    if start is not None:
                        yield start


def in_motion_start(c: Case) -> Case | None:
    """The case cut to begin START_LEAD_S before its first sample turning faster than START_ONSET_RAD_S,
    masked to its first START_EVAL_S (None if it never turns that fast or starts moving too early)."""
    fast = np.flatnonzero(np.linalg.norm(c.gyr, axis=1) > START_ONSET_RAD_S)
    if not len(fast) or c.t_s[fast[0]] - c.t_s[0] < START_LEAD_S:
        return None
    keep = c.t_s >= c.t_s[fast[0]] - START_LEAD_S
    t = c.t_s[keep]
    return Case(f"{c.group}-start", c.name.replace(c.group.split("/")[1], "start", 1), t, c.acc[keep],
                c.gyr[keep], c.q_true[keep], t - t[0] < START_EVAL_S,
                None if c.flags is None else c.flags[keep])


# ---------------------------------------------------------------------------- main
def evaluate(cases: list[Case], meths: dict[str, Callable[[Case], np.ndarray]]
             ) -> dict[str, dict[str, Score]]:
    """case name → method name → :class:`Score`."""
    out: dict[str, dict[str, Score]] = {}
    for c in cases:
        out[c.name] = {}
        for name, fn in meths.items():
            c0 = time.process_time()
            q = fn(c)
            out[c.name][name] = score(c, q, time.process_time() - c0)
    return out


def _pool(cases: list[Case], scores: dict[str, dict[str, Score]], names: list[str]) -> list[tuple]:
    """Rows of (label, method scores): BROAD trials one by one, simulator runs pooled per kind and seed."""
    rows: list[tuple[str, dict[str, Score]]] = []
    groups: dict[str, list[Case]] = {}
    for c in cases:
        key = c.name if c.group == "broad" else c.name.rsplit("/", 1)[0]
        groups.setdefault(key, []).append(c)
    for key, cs in groups.items():
        pooled = {}
        for m in names:
            ss = [scores[c.name][m] for c in cs]
            n = [int(c.mask.sum()) for c in cs]
            rmse = math.sqrt(sum(s.incl_rmse_deg**2 * k for s, k in zip(ss, n, strict=True)) / max(sum(n), 1))
            pooled[m] = Score(rmse, float(np.nanmean([s.drift_deg_min for s in ss])),
                              float(np.mean([s.us_per_sample for s in ss])))
        rows.append((key, pooled))
    return rows


def format_rows(rows: list[tuple[str, dict[str, Score]]], names: list[str]) -> str:
    head = f"{'case':44s}" + "".join(f" | {m:>22s}" for m in names)
    sub = f"{'':44s}" + "".join(f" | {'incl°':>6s} {'°/min':>7s} {'µs':>7s}" for _ in names)
    lines = [head, sub, "-" * len(head)]
    for key, pooled in rows:
        lines.append(f"{key:44s}" + "".join(
            f" | {pooled[m].incl_rmse_deg:6.2f} {pooled[m].drift_deg_min:7.2f} {pooled[m].us_per_sample:7.1f}"
            for m in names))
    return "\n".join(lines)


def main(argv: list[str]) -> int:
    ap = argparse.ArgumentParser(prog="python -m kinestream.bench fusion", description=__doc__.split("\n")[0])
    ap.add_argument("--quick", action="store_true", help="fewer BROAD trials, one seed, short runs")
    ap.add_argument("--broad", type=Path, default=DEFAULT_BROAD, help="folder of BROAD .hdf5 trials")
    ap.add_argument("--seeds", type=int, nargs="+", default=None, help="simulator seeds (default 1 2 3)")
    ap.add_argument("--duration", type=float, default=None, help="simulator run length, s (default 60)")
    ap.add_argument("--no-sim", action="store_true", help="skip the simulator cases")
    ap.add_argument("--no-broad", action="store_true", help="skip the BROAD trials")
    ap.add_argument("--match", nargs="+", default=None, metavar="TEXT",
                    help="only cases whose name contains one of these (e.g. tapping treadmill/s1)")
    args = ap.parse_args(argv)
    logging.basicConfig(level=logging.WARNING, format="%(levelname)s %(name)s: %(message)s")
    seeds = args.seeds or ([1] if args.quick else [1, 2, 3])
    duration = args.duration or (20.0 if args.quick else 60.0)

    cases: list[Case] = []
    if not args.no_sim:
        cases += list(sim_cases(seeds, duration))
    if not args.no_broad:
        if args.broad.is_dir():
            cases += list(broad_cases(args.broad, args.quick))
        else:
            print(f"BROAD folder {args.broad} not found: real-data cases skipped (pass --broad DIR)")
    if args.match:
        cases = [c for c in cases if any(m in c.name for m in args.match)]
    if not cases:
        print("no cases to run")
        return 1
    meths = methods()
    names = list(meths)
    scores = evaluate(cases, meths)
    rows = _pool(cases, scores, names)
    print("inclination RMSE (°), heading drift (°/min), CPU per sample (µs); BROAD on the movement mask")
    print(format_rows(rows, names))

    worse_incl = [k for k, p in rows if p["ekf"].incl_rmse_deg > p["vqf"].incl_rmse_deg]
    worse_drift = [k for k, p in rows if p["ekf"].drift_deg_min > 1.5 * p["vqf"].drift_deg_min]
    print(f"\nekf inclination worse than vqf in {len(worse_incl)}/{len(rows)} cases"
          + (f": {', '.join(worse_incl)}" if worse_incl else ""))
    print(f"ekf heading drift above 1.5x vqf in {len(worse_drift)}/{len(rows)} cases"
          + (f": {', '.join(worse_drift)}" if worse_drift else ""))
    worse_smooth = [k for k, p in rows if p["ekf-smooth"].incl_rmse_deg > p["ekf"].incl_rmse_deg]
    print(f"ekf-smooth inclination worse than ekf in {len(worse_smooth)}/{len(rows)} cases"
          + (f": {', '.join(worse_smooth)}" if worse_smooth else ""))
    us = np.mean([p["ekf"].us_per_sample for _, p in rows])
    print(f"ekf cost {us:.1f} µs/sample -> 7 IMUs x 200 Hz = {us * 1400 / 1e4:.2f} % of one core")
    return 0
