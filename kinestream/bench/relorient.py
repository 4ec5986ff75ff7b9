"""``python -m kinestream.bench relorient``: the offline solve's relative IMU orientations against the
truth, per joint (diagnosis of a reference recording, not an accuracy figure).

The true relative orientation of a joint's two IMUs comes from the true angles and each sensor's
mounting on its segment (the recording's ``meta.json``: mounting rotation ``R``, IMU frame ->
segment frame; the truth's anatomical frames are those segment frames). The error rotation,
est = true · Exp(e), is reported as a rotation vector in the proximal segment's axes (x right,
y anterior, z up / along the segment), degrees, mean and spread over the recording: a constant z
component at the hip is a pelvis–thigh relative heading error (see docs/accuracy.md).

Options: ``--recording DIR`` (reference recording folder), ``--calibration FILE`` (else
self-calibrate), ``--windows N`` (solve only the first N windows; default 1).
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path

import numpy as np
from scipy.spatial.transform import Rotation

from kinestream.angles_file import read_angle_csv
from kinestream.bench import DEFAULT_RECORDING
from kinestream.conventions import JOINTS, Joint, joint_rotation, joint_slice


def mounting_frames(meta: dict) -> dict[str, np.ndarray]:
    """Segment -> (3, 3) anatomical (segment) axes in IMU coordinates, from ``meta.json`` mountings."""
    return {seg: np.asarray(m["R"], float).T for seg, m in meta["mounts"].items()}


def relative_error_deg(R_prox: np.ndarray, R_dist: np.ndarray, M_prox: np.ndarray, M_dist: np.ndarray,
                       true_deg: np.ndarray, joint: Joint) -> np.ndarray:
    """(N, 3) error rotation vectors, degrees, in the proximal segment's axes.

    Args:
        R_prox, R_dist: (N, 3, 3) estimated IMU -> nav orientations of the joint's two IMUs.
        M_prox, M_dist: (3, 3) true anatomical axes of the two segments in their IMU frames.
        true_deg: (N, 3) true clinical angles of the joint, degrees (conventions.md signs).
    """
    rel = joint_rotation(np.radians(true_deg), joint)
    R_true = M_prox @ rel @ M_dist.T  # true R_prox^T R_dist (IMU frames)
    R_est = np.swapaxes(R_prox, 1, 2) @ R_dist
    e_dist_imu = Rotation.from_matrix(np.swapaxes(R_true, 1, 2) @ R_est).as_rotvec()
    # distal IMU frame -> proximal IMU frame (through the true relative orientation) -> proximal axes
    e_prox_imu = np.einsum("nij,nj->ni", R_true, e_dist_imu)
    return np.degrees(e_prox_imu @ M_prox)


class ReferenceRecording:
    """A reference recording read for a diagnosis: the common sample grid, the true anatomical
    axes of each segment in its IMU frame (:func:`mounting_frames`) and the true angles."""

    def __init__(self, folder: Path) -> None:
        """Raises FileNotFoundError when ``folder`` has no ``meta.json`` (the mountings)."""
        from kinestream.estimator.solve import common_grid
        from kinestream.sources import load_recording

        meta_path = folder / "meta.json"
        if not meta_path.is_file():
            raise FileNotFoundError(f"{meta_path} not found: this diagnosis needs a reference recording "
                                    f"with its mountings")
        self.name = folder.name
        #: common grid: (N,) s, and segment -> (N, 3) m/s², rad/s
        self.t, self.acc, self.gyr = common_grid(load_recording(folder / "recording.kcap"))
        self.M = mounting_frames(json.loads(meta_path.read_text()))
        self._truth = read_angle_csv(folder / "truth.csv")

    def true_angles_deg(self, t: np.ndarray) -> np.ndarray:
        """(len(t), 18) true clinical angles at the times ``t``, degrees (linear interpolation)."""
        tt, at = self._truth
        return np.stack([np.interp(t, tt, at[:, i]) for i in range(at.shape[1])], axis=1)


def per_joint(error, R: dict[str, np.ndarray], M: dict[str, np.ndarray], true_deg: np.ndarray):
    """Yield (joint, ``error(R_prox, R_dist, M_prox, M_dist, true_deg_of_joint, joint)``) for every
    joint: R segment -> (N, 3, 3) IMU orientations, M the true mounting frames, ``true_deg`` (N, 18)."""
    for j in JOINTS:
        yield j, error(R[j.proximal], R[j.distal], M[j.proximal], M[j.distal], true_deg[:, joint_slice(j)], j)


def parse_reference(ap: argparse.ArgumentParser, argv: list[str]) -> tuple[argparse.Namespace,
                                                                           ReferenceRecording]:
    """Parse ``argv`` with ``ap`` plus ``--recording DIR`` and read that reference recording (a
    usage error when it has no mountings)."""
    ap.add_argument("--recording", type=Path, default=DEFAULT_RECORDING)
    args = ap.parse_args(argv)
    try:
        return args, ReferenceRecording(args.recording)
    except FileNotFoundError as exc:
        ap.error(str(exc))


def main(argv: list[str]) -> int:
    from kinestream.estimator.calibration import load_calibration
    from kinestream.estimator.solve import SolveOptions, solve_recording_arrays, window_slices

    ap = argparse.ArgumentParser(prog="python -m kinestream.bench relorient",
                                 description=__doc__.split("\n")[0])
    ap.add_argument("--calibration", type=Path, default=None)
    ap.add_argument("--windows", type=int, default=1)
    args, ref = parse_reference(ap, argv)
    opts = SolveOptions()
    t = ref.t
    n = window_slices(len(t), 1.0 / float(np.median(np.diff(t))), opts.window_s)[:args.windows][-1].stop
    cal = load_calibration(args.calibration) if args.calibration is not None else None
    res = solve_recording_arrays(t[:n], {s: a[:n] for s, a in ref.acc.items()},
                                 {s: g[:n] for s, g in ref.gyr.items()}, cal, opts)
    R = {s: np.concatenate([w.R[s] for w in res.windows]) for s in res.windows[0].R}
    true = ref.true_angles_deg(res.t_s)
    print(f"{args.recording.name}, {res.t_s[-1] - res.t_s[0]:.0f} s, calibration "
          f"{args.calibration or 'self'}: estimated vs true relative IMU orientation, rotation vector in "
          f"the proximal segment's axes (deg)")
    print(f"{'joint':8s} {'mean x':>7s} {'y':>6s} {'z':>6s}   {'sd x':>5s} {'y':>5s} {'z':>5s}")
    for j, e in per_joint(relative_error_deg, R, ref.M, true):
        m, sd = e.mean(axis=0), e.std(axis=0)
        print(f"{j.key:8s} {m[0]:7.1f} {m[1]:6.1f} {m[2]:6.1f}   {sd[0]:5.1f} {sd[1]:5.1f} {sd[2]:5.1f}")
    return 0
