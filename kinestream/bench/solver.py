"""``python -m kinestream.bench solver``: accuracy, runtime per window and peak memory of the offline
solver on the reference recordings (calibrate on sNN-calibration, solve sNN-treadmill / s01-home).

Options: ``--subjects s01 s02`` (default both), ``--home`` (also s01-home), ``--seconds N`` (solve only
the first N s of each recording), ``--no-calibration`` (self-calibrate from the recording itself),
``--recordings DIR`` (default ../shared/recordings next to the repository).
"""

from __future__ import annotations

import argparse
import resource
import sys
import time
from pathlib import Path

import numpy as np

from kinestream.angles_file import read_angle_csv
from kinestream.bench import SHARED_DIR
from kinestream.evaluate import angle_errors, format_table

GOALS = {"knee_flexion": 1.1, "hip_flexion": 1.3, "hip_adduction": 1.2, "hip_rotation": 2.5,
         "ankle_dorsiflexion": 0.5}


def _load(path: Path, seconds: float | None):
    from kinestream.estimator.solve import common_grid
    from kinestream.sources import load_recording

    t, acc, gyr = common_grid(load_recording(path))
    if seconds:
        keep = t <= t[0] + seconds
        t, acc, gyr = t[keep], {s: a[keep] for s, a in acc.items()}, {s: g[keep] for s, g in gyr.items()}
    return t, acc, gyr


def _peak_mb() -> float:
    return resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024.0


def main(argv: list[str]) -> int:
    ap = argparse.ArgumentParser(prog="python -m kinestream.bench solver", description=__doc__)
    ap.add_argument("--subjects", nargs="+", default=["s01", "s02"])
    ap.add_argument("--home", action="store_true")
    ap.add_argument("--seconds", type=float, default=None)
    ap.add_argument("--no-calibration", action="store_true")
    ap.add_argument("--recordings", type=Path,
                    default=SHARED_DIR / "recordings")
    args = ap.parse_args(argv)
    from kinestream.estimator.calibration import calibrate_arrays
    from kinestream.estimator.solve import SolveOptions, solve_recording_arrays

    opts = SolveOptions()
    for subj in args.subjects:
        cal = None
        if not args.no_calibration:
            t, acc, gyr = _load(args.recordings / f"{subj}-calibration" / "recording.kcap", None)
            c0 = time.process_time()
            cal = calibrate_arrays(t, acc, gyr, opts)
            print(f"{subj}-calibration: {t[-1] - t[0]:.0f} s, converged {cal.fit['converged']}, "
                  f"{cal.fit['iterations']} it, {cal.fit['runtime_s']:.1f} s wall, "
                  f"{time.process_time() - c0:.1f} s CPU; hips excited {cal.hips_excited}")
        tasks = [f"{subj}-treadmill"] + (["s01-home"] if args.home and subj == "s01" else [])
        for task in tasks:
            folder = args.recordings / task
            t, acc, gyr = _load(folder / "recording.kcap", args.seconds)
            res = solve_recording_arrays(t, acc, gyr, cal, opts)
            t_ref, ref = read_angle_csv(folder / "truth.csv")
            errs = angle_errors(res.t_s, res.angles_deg, t_ref, ref, (t[0], t[-1]))
            print(f"\n== {task} ({'calibrated' if cal else 'self-calibrated'}), {t[-1] - t[0]:.0f} s")
            print(format_table(errs))
            for dof, goal in GOALS.items():
                v = np.mean([e.rel_rmse for e in errs if e.column.startswith(dof)])
                print(f"  {dof:20s} rel RMSE {v:5.2f} deg (goal <= {goal})")
            knee_abs = np.mean([e.abs_rmse for e in errs if e.column.startswith("knee_flexion")])
            print(f"  {'knee_flexion abs':20s}     RMSE {knee_abs:5.2f} deg (goal <= 2.0)")
            for i, w in enumerate(res.windows):
                print(f"  window {i}: {w.t_s[-1] - w.t_s[0]:.0f} s, {w.iterations} LM it, "
                      f"{w.restarts} restarts, {w.runtime_s:.1f} s wall, {w.cpu_s:.1f} s CPU, hip I/E slopes "
                      f"{w.hip_rotation_slope_deg_s[0]:+.3f}/{w.hip_rotation_slope_deg_s[1]:+.3f} deg/s")
            print(f"  peak RSS {_peak_mb():.0f} MB")
            sys.stdout.flush()
    return 0
