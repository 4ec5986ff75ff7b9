"""The merged per-keyframe factors equal the stacked single factors (errors and Jacobians)."""

from __future__ import annotations

import gtsam
import numpy as np
from jacobian_check import analytic_jacobians, assert_jacobians
from scipy.spatial.transform import Rotation

from kinestream.estimator import factors_angvel, factors_hinge, factors_joint, factors_keyframe


def unit(dim):
    return gtsam.noiseModel.Isotropic.Sigma(dim, 1.0)


def _values(rng):
    v = gtsam.Values()
    for i in range(4):
        v.insert(gtsam.symbol("x", i), gtsam.Pose3(gtsam.Rot3(Rotation.random(random_state=rng).as_matrix()),
                                                   rng.normal(size=3)))
        v.insert(gtsam.symbol("w", i), rng.normal(size=3))
        v.insert(gtsam.symbol("b", i), gtsam.imuBias.ConstantBias(rng.normal(size=3), rng.normal(size=3)))
    for i in range(6):
        v.insert(gtsam.symbol("s", i), rng.normal(size=3) * 0.2)
    for i in range(5):
        v.insert(gtsam.symbol("k", i), gtsam.Unit3(rng.normal(size=3)))
    return v


X = [gtsam.symbol("x", i) for i in range(4)]
W = [gtsam.symbol("w", i) for i in range(4)]
Bk = [gtsam.symbol("b", i) for i in range(4)]
S = [gtsam.symbol("s", i) for i in range(6)]
KA = [gtsam.symbol("k", i) for i in range(5)]


def _compare(merged, singles, values):
    e_m = merged.unwhitenedError(values)
    e_s = np.concatenate([f.unwhitenedError(values) for f in singles])
    np.testing.assert_allclose(e_m, e_s, atol=1e-12)
    Jm = dict(zip(merged.keys(), analytic_jacobians(merged, values), strict=True))
    row = 0
    for f in singles:
        for key, J in zip(f.keys(), analytic_jacobians(f, values), strict=True):
            np.testing.assert_allclose(Jm[key][row:row + f.dim()], J, atol=1e-12)
        row += f.dim()


def test_joint_centres_factor_matches_singles():
    v = _values(np.random.default_rng(1))
    pairs = [(X[0], X[1], S[0], S[1]), (X[1], X[2], S[2], S[3]), (X[0], X[3], S[4], S[5])]
    merged = factors_keyframe.joint_centres_factor(pairs, 1.0)
    singles = [factors_joint.joint_centre_factor(*p, unit(3)) for p in pairs]
    _compare(merged, singles, v)
    assert_jacobians(merged, v, atol=1e-6)


def test_hinges_factor_matches_singles_with_shared_axis():
    v = _values(np.random.default_rng(2))
    joints = [(X[0], W[0], X[1], W[1], KA[0], KA[1]), (X[0], W[0], X[2], W[2], KA[0], KA[2]),
              (X[2], W[2], X[3], W[3], KA[3], KA[4])]
    merged = factors_keyframe.hinges_factor(joints, [1.0, 1.0, 1.0])
    singles = [factors_hinge.hinge_factor(*j, unit(4)) for j in joints]
    _compare(merged, singles, v)
    assert_jacobians(merged, v, atol=1e-6)


def test_hinges_factor_matches_singles_with_one_frame_joints():
    """The hip's hinge in the pelvis frame only (no distal axis) next to two-frame joints."""
    v = _values(np.random.default_rng(5))
    joints = [(X[0], W[0], X[1], W[1], KA[0], None), (X[0], W[0], X[2], W[2], KA[0], None),
              (X[1], W[1], X[3], W[3], KA[3], KA[4])]
    merged = factors_keyframe.hinges_factor(joints, [1.0, 1.0, 1.0])
    singles = [factors_hinge.hinge_factor(*j, unit(2 if j[5] is None else 4)) for j in joints]
    assert merged.dim() == 8
    _compare(merged, singles, v)
    assert_jacobians(merged, v, atol=1e-6)


def test_hinges_factor_sigmas_per_joint():
    v = _values(np.random.default_rng(3))
    joints = [(X[0], W[0], X[1], W[1], KA[0], KA[1]), (X[2], W[2], X[3], W[3], KA[3], KA[4])]
    merged = factors_keyframe.hinges_factor(joints, [0.5, 2.0])
    e = merged.unwhitenedError(v)
    expected = 0.5 * np.sum((e[:4] / 0.5) ** 2) + 0.5 * np.sum((e[4:] / 2.0) ** 2)
    assert merged.error(v) == np.float64(expected) or abs(merged.error(v) - expected) < 1e-9


def test_angvels_factor_matches_singles():
    rng = np.random.default_rng(4)
    v = _values(rng)
    meas = [rng.normal(size=3) for _ in range(4)]
    items = [(W[i], Bk[i], meas[i]) for i in range(4)]
    merged = factors_keyframe.angvels_factor(items, 1.0)
    singles = [factors_angvel.angvel_factor(W[i], Bk[i], meas[i], unit(3)) for i in range(4)]
    _compare(merged, singles, v)


def test_keyframe_builders_merged_and_single_agree_also_with_a_segment_missing():
    """add_keyframe_factors gives the same total error with and without merging (the hip hinge in
    the pelvis frame only, the default, and in both frames), and a segment left out of ``gyr_k``
    takes its angular-velocity factor and its joints' factors with it."""
    from kinestream.conventions import SEGMENTS
    from kinestream.estimator import keys as K
    from kinestream.estimator.bodymodel import ModelOptions, add_keyframe_factors

    rng = np.random.default_rng(3)
    v = gtsam.Values()
    for seg in SEGMENTS:
        v.insert(K.pose(seg, 0), gtsam.Pose3(gtsam.Rot3(Rotation.random(random_state=rng).as_matrix()),
                                             rng.normal(size=3) * 0.3))
        v.insert(K.angvel(seg, 0), rng.normal(size=3))
        v.insert(K.bias(seg), gtsam.imuBias.ConstantBias(rng.normal(size=3) * 0.1, rng.normal(size=3) * 0.01))
    for name in K.VECTORS:
        v.insert(K.vector(name), rng.normal(size=3) * 0.2)
    for name in K.AXES:
        v.insert(K.axis(name), gtsam.Unit3(rng.normal(size=3)))
    gyr = {seg: rng.normal(size=3) for seg in SEGMENTS}
    errors = {}
    for thigh in (False, True):
        for merged in (True, False):
            for drop in (None, "shank_l"):
                g = gtsam.NonlinearFactorGraph()
                gyr_k = {s: w for s, w in gyr.items() if s != drop}
                add_keyframe_factors(g, 0, gyr_k, ModelOptions(merged=merged, hip_hinge_thigh=thigh))
                errors[thigh, merged, drop] = g.error(v)
                keys = {key for i in range(g.size()) for key in g.at(i).keys()}
                assert (K.axis("hip_r@thigh_r") in keys) == thigh
                if drop:
                    assert K.pose(drop, 0) not in keys and K.angvel(drop, 0) not in keys
        assert np.isclose(errors[thigh, True, None], errors[thigh, False, None], rtol=1e-9)
        assert np.isclose(errors[thigh, True, "shank_l"], errors[thigh, False, "shank_l"], rtol=1e-9)
        assert errors[thigh, True, "shank_l"] < errors[thigh, True, None]  # left knee and ankle gone
    assert errors[True, True, None] > errors[False, True, None]  # the thigh halves add their terms
