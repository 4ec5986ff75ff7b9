"""Each factor family: residual on constructed cases, analytic vs numerical Jacobians."""

from __future__ import annotations

import gtsam
import numpy as np
import pytest
from jacobian_check import assert_jacobians
from scipy.spatial.transform import Rotation

from kinestream.estimator import factors_angvel, factors_hinge, factors_joint, factors_segment
from kinestream.estimator.factors_joint import skew
from kinestream.estimator.hip_rotation import hip_rotation_factor


def unit_noise(dim: int):
    return gtsam.noiseModel.Isotropic.Sigma(dim, 1.0)


def rand_rot(rng) -> np.ndarray:
    return Rotation.random(random_state=rng).as_matrix()


def rand_pose(rng) -> gtsam.Pose3:
    return gtsam.Pose3(gtsam.Rot3(rand_rot(rng)), rng.normal(size=3))


@pytest.mark.parametrize("seed", range(5))
def test_angvel_factor(seed):
    rng = np.random.default_rng(seed)
    w, meas = rng.normal(size=3), rng.normal(size=3)
    b = gtsam.imuBias.ConstantBias(rng.normal(size=3), rng.normal(size=3) * 0.01)
    f = factors_angvel.angvel_factor(1, 2, meas, unit_noise(3))
    v = gtsam.Values()
    v.insert(1, w)
    v.insert(2, b)
    np.testing.assert_allclose(f.unwhitenedError(v), w + b.gyroscope() - meas, atol=1e-12)
    assert_jacobians(f, v, atol=1e-8)


@pytest.mark.parametrize("seed", range(5))
def test_joint_centre_factor(seed):
    rng = np.random.default_rng(seed)
    xa, xb = rand_pose(rng), rand_pose(rng)
    sa, sb = rng.normal(size=3) * 0.2, rng.normal(size=3) * 0.2
    f = factors_joint.joint_centre_factor(1, 2, 3, 4, unit_noise(3))
    v = gtsam.Values()
    v.insert(1, xa)
    v.insert(2, xb)
    v.insert(3, sa)
    v.insert(4, sb)
    expected = xa.transformFrom(sa) - xb.transformFrom(sb)
    np.testing.assert_allclose(f.unwhitenedError(v), expected, atol=1e-12)
    assert_jacobians(f, v, atol=1e-7)


def test_joint_centre_zero_when_centres_coincide():
    rng = np.random.default_rng(7)
    xa, Rb = rand_pose(rng), rand_rot(rng)
    sa, sb = np.array([0.1, -0.2, 0.05]), np.array([-0.3, 0.02, 0.1])
    centre = xa.transformFrom(sa)
    xb = gtsam.Pose3(gtsam.Rot3(Rb), centre - Rb @ sb)
    e, _ = factors_joint.joint_centre_error(xa.rotation().matrix(), xa.translation(), sa, Rb,
                                            xb.translation(), sb)
    np.testing.assert_allclose(e, 0.0, atol=1e-12)


def _hinge_values(rng, axis_err=0.0):
    """Two IMUs on a hinge with axis j (nav) and random mountings; returns values and the axis."""
    j_nav = rng.normal(size=3)
    j_nav /= np.linalg.norm(j_nav)
    Ra, Rb = rand_rot(rng), rand_rot(rng)
    wa = rng.normal(size=3)
    # distal nav angular velocity = proximal + rate about the hinge axis
    wb_nav = Ra @ wa + 2.3 * j_nav
    wb = Rb.T @ wb_nav
    ka, kb = Ra.T @ j_nav, Rb.T @ j_nav
    if axis_err:
        ka = ka + axis_err * rng.normal(size=3)
    v = gtsam.Values()
    v.insert(1, gtsam.Pose3(gtsam.Rot3(Ra), rng.normal(size=3)))
    v.insert(2, wa)
    v.insert(3, gtsam.Pose3(gtsam.Rot3(Rb), rng.normal(size=3)))
    v.insert(4, wb)
    v.insert(5, gtsam.Unit3(ka))
    v.insert(6, gtsam.Unit3(kb))
    return v


@pytest.mark.parametrize("seed", range(5))
def test_hinge_factor_zero_on_true_hinge_and_jacobians(seed):
    rng = np.random.default_rng(seed)
    f = factors_hinge.hinge_factor(1, 2, 3, 4, 5, 6, unit_noise(4))
    v = _hinge_values(rng)
    np.testing.assert_allclose(f.unwhitenedError(v), 0.0, atol=1e-12)
    # Jacobians away from the solution (perturbed axis and rates)
    v2 = _hinge_values(np.random.default_rng(seed + 100), axis_err=0.3)
    v2.update(2, v2.atVector(2) + 0.5)
    assert_jacobians(f, v2, atol=1e-6)


@pytest.mark.parametrize("seed", range(3))
def test_one_frame_hinge_is_the_first_half_of_the_two_frame_hinge(seed):
    """Without a distal axis the factor is written in frame A only: the two-frame residual's first
    two rows, zero on a true hinge, with analytic Jacobians."""
    rng = np.random.default_rng(seed)
    one = factors_hinge.hinge_factor(1, 2, 3, 4, 5, None, unit_noise(2))
    two = factors_hinge.hinge_factor(1, 2, 3, 4, 5, 6, unit_noise(4))
    v = _hinge_values(rng)
    np.testing.assert_allclose(one.unwhitenedError(v), 0.0, atol=1e-12)
    v2 = _hinge_values(np.random.default_rng(seed + 100), axis_err=0.3)
    v2.update(2, v2.atVector(2) + 0.5)
    assert one.dim() == 2 and list(one.keys()) == [1, 2, 3, 4, 5]
    np.testing.assert_allclose(one.unwhitenedError(v2), two.unwhitenedError(v2)[:2], atol=1e-12)
    assert np.linalg.norm(one.unwhitenedError(v2)) > 0.1
    assert_jacobians(one, v2, atol=1e-6)


def test_hinge_residual_norm_equals_orthogonal_rate():
    rng = np.random.default_rng(3)
    Ra, Rb = rand_rot(rng), rand_rot(rng)
    wa, wb = rng.normal(size=3), rng.normal(size=3)
    ka, kb = gtsam.Unit3(rng.normal(size=3)), gtsam.Unit3(rng.normal(size=3))
    e, _ = factors_hinge.hinge_error(Ra, wa, Rb, wb, ka, kb)
    m = Ra.T @ Rb @ wb - wa
    k = ka.point3()
    np.testing.assert_allclose(np.linalg.norm(e[:2]), np.linalg.norm(m - (m @ k) * k), rtol=1e-12)


@pytest.mark.parametrize("seed", range(4))
def test_segment_factors(seed):
    rng = np.random.default_rng(seed)
    sp, sd = rng.normal(size=3) * 0.3, rng.normal(size=3) * 0.3
    slp, sld = rng.normal(size=3) * 0.3, rng.normal(size=3) * 0.3
    k = gtsam.Unit3(rng.normal(size=3))
    v = gtsam.Values()
    for key, x in ((1, sp), (2, sd), (3, slp), (4, sld)):
        v.insert(key, x)
    v.insert(5, k)
    n = np.linalg.norm(sp - sd)
    f = factors_segment.length_factor(1, 2, 0.4, unit_noise(1))
    np.testing.assert_allclose(f.unwhitenedError(v), [n - 0.4], atol=1e-12)
    assert_jacobians(f, v, atol=1e-7)
    f = factors_segment.equality_factor(1, 2, 3, 4, unit_noise(1))
    np.testing.assert_allclose(f.unwhitenedError(v), [n - np.linalg.norm(slp - sld)], atol=1e-12)
    assert_jacobians(f, v, atol=1e-7)
    for bound, upper in ((n - 0.05, True), (n + 0.05, False)):
        f = factors_segment.limit_factor(1, 2, bound, upper, unit_noise(1))
        d = n - bound
        np.testing.assert_allclose(f.unwhitenedError(v), [d * np.tanh(4 * d) ** 2], atol=1e-12)
        assert_jacobians(f, v, atol=1e-7)
    # inactive side of the limit: exactly zero
    f = factors_segment.limit_factor(1, 2, n + 0.05, True, unit_noise(1))
    assert f.unwhitenedError(v)[0] == 0.0
    f = factors_segment.axis_angle_factor(5, 1, 2, np.radians(80.0), unit_noise(1))
    d = sp - sd
    ang = np.arccos(k.point3() @ d / n)
    np.testing.assert_allclose(f.unwhitenedError(v), [np.radians(80.0) - ang], atol=1e-10)
    assert_jacobians(f, v, atol=1e-6)


def test_skew():
    a, b = np.array([1.0, 2.0, 3.0]), np.array([-0.5, 0.2, 4.0])
    np.testing.assert_allclose(skew(a) @ b, np.cross(a, b))


def test_hip_rotation_factor_jacobians_are_analytic_and_exact():
    R = Rotation.random(7, random_state=8).as_matrix()
    M = Rotation.random(7, random_state=9).as_matrix()
    kp, kt = gtsam.symbol("x", 0), gtsam.symbol("x", 1)
    v = gtsam.Values()
    v.insert(kp, gtsam.Pose3(gtsam.Rot3(R[0]), np.array([0.1, 0.2, 0.3])))
    v.insert(kt, gtsam.Pose3(gtsam.Rot3(R[1]), np.array([-0.3, 0.0, 0.5])))
    for sign in (1.0, -1.0):
        assert_jacobians(hip_rotation_factor(kp, kt, M[0], M[1], sign, 0.3, 1.0), v, atol=1e-6)
