"""The relative-orientation diagnosis: exact on consistent data, and it names a heading error."""

import numpy as np
from scipy.spatial.transform import Rotation

from kinestream.bench.relorient import relative_error_deg
from kinestream.conventions import JOINTS, joint_angles_rad, joint_rotation

HIP_L = next(j for j in JOINTS if j.key == "hip_l")


def _case(rng, n=200):
    true_deg = np.column_stack([25 * np.sin(np.linspace(0, 6, n)), 5 * rng.standard_normal(n),
                                8 * rng.standard_normal(n)])
    M_p, M_d = Rotation.random(2, random_state=rng).as_matrix()  # anatomical axes in IMU frames
    R_pelvis_anat = Rotation.from_euler("z", np.linspace(0, 2, n)[:, None]).as_matrix()  # upright pelvis
    R_thigh_anat = R_pelvis_anat @ joint_rotation(np.radians(true_deg), HIP_L)
    return true_deg, M_p, M_d, R_pelvis_anat @ M_p.T, R_thigh_anat @ M_d.T


def test_joint_rotation_inverts_joint_angles():
    rng = np.random.default_rng(1)
    for j in JOINTS:
        a = np.radians(rng.uniform(-40, 40, (50, 3)))
        back = joint_angles_rad(np.eye(3)[None].repeat(50, 0), joint_rotation(a, j), j)
        np.testing.assert_allclose(back, a, atol=1e-9)


def test_consistent_orientations_have_no_error():
    true_deg, M_p, M_d, R_p, R_d = _case(np.random.default_rng(2))
    e = relative_error_deg(R_p, R_d, M_p, M_d, true_deg, HIP_L)
    assert np.abs(e).max() < 1e-6


def test_a_thigh_heading_error_shows_as_a_pelvis_z_rotation():
    true_deg, M_p, M_d, R_p, R_d = _case(np.random.default_rng(3))
    turned = Rotation.from_euler("z", 5.0, degrees=True).as_matrix() @ R_d  # about nav up
    e = relative_error_deg(R_p, turned, M_p, M_d, true_deg, HIP_L)
    np.testing.assert_allclose(e.mean(axis=0), [0.0, 0.0, 5.0], atol=1e-6)
    assert e.std(axis=0).max() < 1e-6
