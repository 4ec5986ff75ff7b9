"""The joint-angle formula and sign table of conventions.md."""

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from kinestream.conventions import (
    ANGLE_COLUMNS,
    JOINTS,
    TABLE_COLUMNS,
    all_joint_angles_deg,
    conventions_description,
    joint_angles_rad,
    joint_slice,
)

SIGN = {"r": 1.0, "l": -1.0}


def test_column_order_matches_reference_header(recordings_dir):
    header = (recordings_dir / "s01-treadmill" / "truth.csv").open().readline().strip().split(",")
    assert tuple(header) == TABLE_COLUMNS


@pytest.mark.parametrize("joint", JOINTS, ids=lambda j: j.key)
@pytest.mark.parametrize("axis", [0, 1, 2])
def test_single_rotation_changes_exactly_one_angle(joint, axis):
    """Rotating the distal segment about one proximal axis changes only that DOF, by that amount."""
    rng = np.random.default_rng(axis)
    R_prox = Rotation.random(random_state=rng).as_matrix()
    angle = np.radians(23.0)
    rotvec = np.zeros(3)
    rotvec[axis] = angle
    R_dist = R_prox @ Rotation.from_rotvec(rotvec).as_matrix()
    got = joint_angles_rad(R_prox, R_dist, joint)
    expected = np.zeros(3)
    sign = {"hip": (1, SIGN[joint.side], SIGN[joint.side]),
            "knee": (-1, SIGN[joint.side], SIGN[joint.side]),
            "ankle": (1, SIGN[joint.side], SIGN[joint.side])}[joint.name]
    expected[axis] = sign[axis] * angle
    np.testing.assert_allclose(got, expected, atol=1e-12)


def test_knee_flexion_positive_when_shank_swings_back():
    """Flexing the knee rotates the shank about -x (right axis) seen from the thigh: positive flexion."""
    knee_r = next(j for j in JOINTS if j.key == "knee_r")
    R_dist = Rotation.from_rotvec([-np.radians(40), 0, 0]).as_matrix()
    assert np.degrees(joint_angles_rad(np.eye(3), R_dist, knee_r)[0]) == pytest.approx(40.0)


def test_left_right_mirror_gives_same_clinical_angles():
    """The mirror image (x -> -x) of a right-leg posture gives the same clinical angles on the left."""
    rng = np.random.default_rng(3)
    abc = np.radians(rng.uniform(-30, 30, 3))
    R_r = Rotation.from_euler("XYZ", abc).as_matrix()
    M = np.diag([-1.0, 1.0, 1.0])
    R_l = M @ R_r @ M  # the mirror image of the right-leg relative rotation
    for name in ("hip", "knee", "ankle"):
        jr = next(j for j in JOINTS if j.key == f"{name}_r")
        jl = next(j for j in JOINTS if j.key == f"{name}_l")
        np.testing.assert_allclose(joint_angles_rad(np.eye(3), R_r, jr),
                                   joint_angles_rad(np.eye(3), R_l, jl), atol=1e-12)


def test_all_joint_angles_vectorised_and_missing_segment_is_nan():
    rng = np.random.default_rng(0)
    n = 5
    frames = {s: Rotation.random(n, random_state=rng).as_matrix()
              for s in ("pelvis", "thigh_r", "shank_r", "foot_r", "thigh_l", "shank_l")}
    out = all_joint_angles_deg(frames)
    assert out.shape == (n, len(ANGLE_COLUMNS))
    ankle_l = next(j for j in JOINTS if j.key == "ankle_l")
    assert np.isnan(out[:, joint_slice(ankle_l)]).all()
    assert np.isfinite(np.delete(out, np.r_[joint_slice(ankle_l)], axis=1)).all()
    knee_r = next(j for j in JOINTS if j.key == "knee_r")
    for k in range(n):
        np.testing.assert_allclose(
            out[k, joint_slice(knee_r)],
            np.degrees(joint_angles_rad(frames["thigh_r"][k], frames["shank_r"][k], knee_r)))


def test_description_is_consistent():
    d = conventions_description()
    assert d["angle_columns"] == list(TABLE_COLUMNS)
    assert d["signs"]["knee_l"] == {"flexion": -1.0, "adduction": -1.0, "rotation": -1.0}
