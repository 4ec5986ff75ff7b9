"""Segment frames and angle conventions: a known rotation of the distal segment changes exactly one
angle by exactly that amount, on both sides; pelvis frame per paper Eq. 1–2."""

from __future__ import annotations

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from kinestream.conventions import ANGLE_COLUMNS
from kinestream.estimator import frames


def _rot(axis, ang):
    return Rotation.from_rotvec(np.asarray(axis, float) / np.linalg.norm(axis) * ang).as_matrix()


def _random_body(rng):
    """IMU orientations (1, 3, 3) and anatomical M per segment with random mountings."""
    R = {s: Rotation.random(random_state=rng).as_matrix()[None] for s in
         ("pelvis", "thigh_r", "thigh_l", "shank_r", "shank_l", "foot_r", "foot_l")}
    M = {s: Rotation.random(random_state=rng).as_matrix() for s in R}
    return R, M


def _col(name):
    return ANGLE_COLUMNS.index(name)


@pytest.mark.parametrize("side", ["r", "l"])
@pytest.mark.parametrize("joint,prox,dist,flex_name,flex_sign", [
    ("hip", "pelvis", "thigh", "hip_flexion", 1.0),
    ("knee", "thigh", "shank", "knee_flexion", -1.0),
    ("ankle", "shank", "foot", "ankle_dorsiflexion", 1.0),
])
def test_known_rotation_changes_one_angle(side, joint, prox, dist, flex_name, flex_sign):
    rng = np.random.default_rng(11)
    R, M = _random_body(rng)
    # start from a pose with moderate angles: distal frame = proximal frame rotated a little
    p = prox if prox == "pelvis" else f"{prox}_{side}"
    d = f"{dist}_{side}"
    A_p = R[p][0] @ M[p]
    A_d = A_p @ Rotation.from_euler("XYZ", [0.3, 0.1, -0.2]).as_matrix()
    R[d] = (A_d @ M[d].T)[None]
    base = frames.joint_angles_deg(R, M)[0]
    delta = np.radians(7.0)
    chain = {"hip": ("thigh", "shank", "foot"), "knee": ("shank", "foot"), "ankle": ("foot",)}[joint]
    chain = [f"{c}_{side}" for c in chain]

    def rotated(rot):
        """The whole chain distal of the joint rotated rigidly: only this joint's angles change."""
        out = dict(R)
        for c in chain:
            out[c] = (rot @ R[c][0])[None]
        return out

    # flexion: rotate the distal chain about the proximal anatomical x axis (nav)
    Rf = rotated(_rot(A_p[:, 0], delta))
    diff = frames.joint_angles_deg(Rf, M)[0] - base
    i = _col(f"{flex_name}_{side}")
    assert diff[i] == pytest.approx(flex_sign * 7.0, abs=1e-9)
    others = np.delete(np.arange(18), i)
    np.testing.assert_allclose(diff[others], 0.0, atol=1e-9)
    # axial rotation: rotate the distal chain about the distal anatomical z axis
    Rr = rotated(_rot(A_d[:, 2], delta))
    diff = frames.joint_angles_deg(Rr, M)[0] - base
    i = _col(f"{joint}_rotation_{side}")
    assert diff[i] == pytest.approx((1.0 if side == "r" else -1.0) * 7.0, abs=1e-9)
    np.testing.assert_allclose(np.delete(diff, i), 0.0, atol=1e-9)


def test_aligned_frames_give_zero_angles():
    rng = np.random.default_rng(2)
    R, M = _random_body(rng)
    A = R["pelvis"][0] @ M["pelvis"]
    for s in R:
        R[s] = (A @ M[s].T)[None]
    np.testing.assert_allclose(frames.joint_angles_deg(R, M), 0.0, atol=1e-9)


def test_pelvis_frame_eq_1_2():
    s_r, s_l = np.array([0.1, 0.05, -0.2]), np.array([0.1, -0.13, -0.18])
    up = np.array([0.2, 0.1, 1.0])
    M = frames.pelvis_frame(s_r, s_l, up)
    np.testing.assert_allclose(M.T @ M, np.eye(3), atol=1e-12)
    assert np.linalg.det(M) == pytest.approx(1.0)
    np.testing.assert_allclose(M[:, 0], (s_r - s_l) / np.linalg.norm(s_r - s_l), atol=1e-12)
    # z is the up direction made orthogonal to x (lies in the x-up plane, positive along up)
    assert M[:, 2] @ up > 0
    assert abs(np.linalg.det(np.column_stack([M[:, 0], M[:, 2], up]))) < 1e-12


def test_mean_rotation_and_foot_frame():
    rng = np.random.default_rng(5)
    R0 = Rotation.random(random_state=rng).as_matrix()
    small = Rotation.from_rotvec(rng.normal(scale=0.05, size=(200, 3))).as_matrix()
    small_mean = frames.mean_rotation(small)
    Rs = R0 @ small
    np.testing.assert_allclose(frames.mean_rotation(Rs), R0 @ small_mean, atol=1e-9)
    # foot frame: equals the shank frame at the mean pose, so mean ankle angles are ~0
    R_sh = Rotation.random(10, random_state=rng).as_matrix()
    rel = Rotation.from_rotvec(rng.normal(scale=0.05, size=(10, 3))).as_matrix()
    C = Rotation.random(random_state=rng).as_matrix()
    R_ft = R_sh @ rel @ C
    M_sh = Rotation.random(random_state=rng).as_matrix()
    M_ft = frames.foot_frame(R_sh, M_sh, R_ft, 0.01)
    mean_rel = frames.mean_rotation(np.swapaxes(R_sh @ M_sh, 1, 2) @ (R_ft @ M_ft))
    np.testing.assert_allclose(mean_rel, np.eye(3), atol=2e-3)


def test_foot_frame_is_the_mean_pose_while_the_foot_moves():
    # a foot that swings (2 rad/s) about a mean pose, then stands still for as long, dorsiflexed by
    # 10 deg: the still part does not move the frame (over all samples its zero would move ~5 deg)
    dt, n = 0.01, 400
    t = np.arange(n) * dt
    swing = 0.2 * np.sin(10.0 * t)  # rad, peak rate 2 rad/s
    ankle = np.where(t < 2.0, swing, np.radians(10.0))
    R_sh = np.broadcast_to(np.eye(3), (n, 3, 3))
    R_ft = Rotation.from_rotvec(np.outer(ankle, [1.0, 0.0, 0.0])).as_matrix()
    M_ft = frames.foot_frame(R_sh, np.eye(3), R_ft, dt)
    assert Rotation.from_matrix(M_ft).magnitude() < np.radians(0.3)
    # a foot that never moves: the mean over all samples
    still = np.broadcast_to(Rotation.from_rotvec([0.1, 0.0, 0.0]).as_matrix(), (n, 3, 3))
    np.testing.assert_allclose(frames.foot_frame(R_sh, np.eye(3), still, dt), still[0].T, atol=1e-9)


def test_mean_up_from_specific_force():
    up = np.array([0.3, -0.2, 0.93])
    up /= np.linalg.norm(up)
    acc = 9.81 * up + np.random.default_rng(0).normal(scale=0.3, size=(500, 3))
    np.testing.assert_allclose(frames.mean_up(acc), up, atol=0.01)


def test_frame_long_axis_master_keeps_z_exactly():
    x_dir, z_axis = np.array([1.0, 0.3, 0.4]), np.array([0.1, -0.2, 1.0])
    M = frames.frame_long_axis_master(x_dir, z_axis)
    np.testing.assert_allclose(M.T @ M, np.eye(3), atol=1e-12)
    assert np.linalg.det(M) == pytest.approx(1.0)
    np.testing.assert_allclose(M[:, 2], z_axis / np.linalg.norm(z_axis), atol=1e-12)
    # x is the given direction made orthogonal to z (in the plane of x_dir and z, along x_dir)
    assert M[:, 0] @ x_dir > 0
    assert abs(np.linalg.det(np.column_stack([M[:, 0], M[:, 2], x_dir]))) < 1e-12
    # with x_dir already orthogonal to z both master rules give the same frame
    x_perp = np.cross(z_axis, [0.0, 1.0, 0.0])
    np.testing.assert_allclose(M_ := frames.frame_long_axis_master(x_perp, z_axis),
                               frames.frame_axis_master(x_perp, z_axis), atol=1e-12)
    assert M_[:, 0] @ x_perp > 0


def _shank_statics(rng, torsion_rad):
    """Shank vectors and axes in a random IMU frame: the ankle axis turned about the shank's long
    axis from the knee axis by ``torsion_rad`` (the other segments get arbitrary valid values)."""
    M_true = Rotation.random(random_state=rng).as_matrix()  # shank anatomical axes in IMU coords
    knee, long_axis = M_true[:, 0], M_true[:, 2]
    ankle = _rot(long_axis, torsion_rad) @ knee
    vectors = {"pelvis>hip_r": np.array([0.09, 0.0, 0.0]), "pelvis>hip_l": np.array([-0.09, 0.0, 0.0])}
    axes = {}
    for s in ("r", "l"):
        vectors[f"thigh_{s}>hip_{s}"] = np.array([0.0, 0.0, 0.2])
        vectors[f"thigh_{s}>knee_{s}"] = np.array([0.0, 0.0, -0.25])
        axes[f"knee_{s}@thigh_{s}"] = np.array([1.0, 0.0, 0.0])
        vectors[f"shank_{s}>knee_{s}"] = 0.15 * long_axis
        vectors[f"shank_{s}>ankle_{s}"] = -0.3 * long_axis
        axes[f"knee_{s}@shank_{s}"] = knee
        axes[f"ankle_{s}@shank_{s}"] = -ankle if s == "l" else ankle  # an axis' sign is arbitrary
    return vectors, axes, ankle


def test_ankle_angles_use_the_ankle_axis_and_the_knee_keeps_its_own():
    """Tibial torsion of 20°: a pure dorsiflexion about the ankle axis reads as dorsiflexion only,
    not leaking into inversion and rotation as it would in the knee-axis shank frame; the knee
    angles are measured in the knee-axis shank frame (ISB ankle, Grood–Suntay knee)."""
    rng = np.random.default_rng(8)
    vectors, axes, ankle = _shank_statics(rng, np.radians(20.0))
    M = frames.static_frames(vectors, axes, np.array([0.0, 0.0, 1.0]))
    for s in ("r", "l"):
        np.testing.assert_allclose(frames.ankle_shank(M, s)[:, 0], ankle, atol=1e-12)
        np.testing.assert_allclose(M[f"shank_{s}"][:, 0], axes[f"knee_{s}@shank_{s}"], atol=1e-12)
    R = {s: Rotation.random(random_state=rng).as_matrix()[None] for s in
         ("pelvis", "thigh_r", "thigh_l", "shank_r", "shank_l")}
    for s in ("r", "l"):
        # the foot frame at the mean pose, then the foot dorsiflexed by 12° about the ankle axis (nav)
        M[f"foot_{s}"] = Rotation.random(random_state=rng).as_matrix()
        R[f"foot_{s}"] = (R[f"shank_{s}"][0] @ frames.ankle_shank(M, s) @ M[f"foot_{s}"].T)[None]
    base = frames.joint_angles_deg(R, M)[0]
    np.testing.assert_allclose(base[[_col(f"ankle_{d}_{s}") for s in "rl" for d in
                                     ("dorsiflexion", "inversion", "rotation")]], 0.0, atol=1e-9)
    for s in ("r", "l"):
        R[f"foot_{s}"] = (_rot(R[f"shank_{s}"][0] @ ankle, np.radians(12.0)) @ R[f"foot_{s}"][0])[None]
    diff = frames.joint_angles_deg(R, M)[0] - base
    for s in ("r", "l"):
        assert diff[_col(f"ankle_dorsiflexion_{s}")] == pytest.approx(12.0, abs=1e-9)
        assert diff[_col(f"ankle_inversion_{s}")] == pytest.approx(0.0, abs=1e-9)
        assert diff[_col(f"ankle_rotation_{s}")] == pytest.approx(0.0, abs=1e-9)
    # the knee's angles come from the knee-axis shank frame, untouched by the ankle axis
    M_knee_only = {k: v for k, v in M.items() if k not in frames.ANKLE_SHANK.values()}
    knee_cols = [_col(f"knee_{d}_{s}") for s in "rl" for d in ("flexion", "adduction", "rotation")]
    np.testing.assert_allclose(frames.joint_angles_deg(R, M)[0][knee_cols],
                               frames.joint_angles_deg(R, M_knee_only)[0][knee_cols], atol=1e-12)
    # without ankle axes (ankle hinge off) the ankle falls back to the knee-axis shank frame
    no_ankle = {k: v for k, v in axes.items() if not k.startswith("ankle")}
    M2 = frames.static_frames(vectors, no_ankle, np.array([0.0, 0.0, 1.0]))
    assert not set(frames.ANKLE_SHANK.values()) & set(M2)
    np.testing.assert_allclose(frames.ankle_shank(M2, "r"), M2["shank_r"])
