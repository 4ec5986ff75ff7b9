"""``python -m kinestream.bench floor``: the sensor floor of each joint's angles on a reference
recording: how far the relative orientation of a joint's two IMUs, integrated from their gyros alone
over short windows, strays from the truth (diagnosis, no estimator involved).

Over each window (default 1.1 s, about one stride) the two IMUs' orientations are integrated from
their gyros, starting from the true relative orientation at the window's start (the truth's angles
through the recording's ``meta.json`` mountings, as in ``relorient``). What is left of the error
after removing each window's linear trend (which takes up the gyro biases) is the sensors' own
motion on the segments (soft tissue), gyro scale-factor error and noise. No method that tracks the
IMU orientations removes it, so an estimate whose error spread (``relorient``'s ``sd``) is at
this floor is limited by the sensors, not by the estimator. The figures are the standard deviation
of the error rotation vector in the proximal segment's axes, degrees: x is about the flexion (knee,
hip) or dorsiflexion (ankle) axis, y about the adduction / inversion axis, z about the rotation axis.

Options: ``--recording DIR``, ``--window-s S`` (default 1.1), ``--skip-s S`` (start of the recording
left out, default 10: the standing start).
"""

from __future__ import annotations

import argparse

import numpy as np
from scipy.spatial.transform import Rotation

from kinestream.bench.relorient import parse_reference, per_joint, relative_error_deg
from kinestream.conventions import Joint, joint_rotation


def integrate_gyro(gyr: np.ndarray, dt_s: float) -> np.ndarray:
    """(N, 3, 3) IMU -> nav orientations from body rates ``gyr`` (N, 3), rad/s, sampled every ``dt_s``
    seconds, starting at identity; each interval turns by the mean of its two end rates."""
    steps = Rotation.from_rotvec(0.5 * (gyr[:-1] + gyr[1:]) * dt_s).as_matrix()
    R = np.empty((len(gyr), 3, 3))
    R[0] = np.eye(3)
    for i, dR in enumerate(steps):
        R[i + 1] = R[i] @ dR
    return R


def floor_residuals_deg(R_prox: np.ndarray, R_dist: np.ndarray, M_prox: np.ndarray, M_dist: np.ndarray,
                        true_deg: np.ndarray, joint: Joint, window: int) -> np.ndarray:
    """(K, 3) detrended errors, degrees, proximal segment axes, of the gyro-propagated relative
    orientation over consecutive windows of ``window`` samples.

    Args:
        R_prox, R_dist: (N, 3, 3) gyro-integrated orientations of the two IMUs (any nav frames:
            only their changes within a window are used).
        M_prox, M_dist: (3, 3) true anatomical axes of the two segments in their IMU frames.
        true_deg: (N, 3) true clinical angles of the joint, degrees.
    """
    out = []
    x = np.arange(window)
    for s0 in range(0, len(true_deg) - window + 1, window):
        sl = slice(s0, s0 + window)
        # true R_prox^T R_dist at the window's start
        rel0 = M_prox @ joint_rotation(np.radians(true_deg[s0])[None], joint)[0] @ M_dist.T
        P = np.swapaxes(R_prox[s0], 0, 1) @ R_prox[sl]  # proximal IMU, relative to the window start
        D = rel0 @ np.swapaxes(R_dist[s0], 0, 1) @ R_dist[sl]  # distal IMU, seen from the start's proximal
        e = relative_error_deg(P, D, M_prox, M_dist, true_deg[sl], joint)
        coef = np.polynomial.polynomial.polyfit(x, e, 1)
        out.append(e - np.polynomial.polynomial.polyval(x, coef).T)
    return np.concatenate(out) if out else np.empty((0, 3))


def main(argv: list[str]) -> int:
    ap = argparse.ArgumentParser(prog="python -m kinestream.bench floor", description=__doc__.split("\n")[0])
    ap.add_argument("--window-s", type=float, default=1.1)
    ap.add_argument("--skip-s", type=float, default=10.0)
    args, ref = parse_reference(ap, argv)
    keep = ref.t >= ref.t[0] + args.skip_s
    t = ref.t[keep]
    dt = float(np.median(np.diff(t)))
    R = {seg: integrate_gyro(g[keep], dt) for seg, g in ref.gyr.items()}
    true = ref.true_angles_deg(t)
    window = max(2, int(round(args.window_s / dt)))
    print(f"{ref.name}: gyro-only relative orientation over {window * dt:.2f} s windows, "
          f"detrended, against the truth: sd of the error rotation vector in the proximal segment's "
          f"axes (deg)")
    print(f"{'joint':8s} {'x':>5s} {'y':>5s} {'z':>5s}")
    for j, e in per_joint(lambda *a: floor_residuals_deg(*a, window), R, ref.M, true):
        sd = e.std(axis=0)
        print(f"{j.key:8s} {sd[0]:5.2f} {sd[1]:5.2f} {sd[2]:5.2f}")
    return 0
