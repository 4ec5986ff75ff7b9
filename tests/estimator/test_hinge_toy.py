"""Two-segment hinge toy problem: recover a known hinge axis and IMU→joint-centre vectors, and the
relative heading, from simulated IMU data with the model's own factors and LM."""

from __future__ import annotations

import gtsam
import numpy as np
from scipy.spatial.transform import Rotation

from kinestream.conventions import GRAVITY
from kinestream.estimator.factors_angvel import angvel_factor
from kinestream.estimator.factors_hinge import hinge_factor
from kinestream.estimator.factors_joint import joint_centre_factor
from kinestream.estimator.keyframes import keyframe_indices, preintegrate
from kinestream.estimator.noise import NoiseParams, iso, preintegration_params

X = gtsam.symbol_shorthand.X
V = gtsam.symbol_shorthand.V
W = gtsam.symbol_shorthand.W
B = gtsam.symbol_shorthand.B
S = gtsam.symbol_shorthand.S
KAX = gtsam.symbol_shorthand.K

RATE = 200.0
J_A = np.array([0.2, -0.3, 0.93]) / np.linalg.norm([0.2, -0.3, 0.93])  # hinge axis, segment A frame
R_CENTRE_A = np.array([0.05, 0.02, -0.35])  # segment A origin -> joint centre, A frame (m)
M_A = Rotation.from_euler("xyz", [40, -70, 20], degrees=True).as_matrix()  # IMU A -> segment A
M_B = Rotation.from_euler("xyz", [-100, 30, 150], degrees=True).as_matrix()  # IMU B -> segment B
OFF_A = np.array([0.04, 0.06, -0.15])  # IMU A position in segment A frame (m)
OFF_B = np.array([0.05, -0.03, -0.12])  # IMU B position relative to the joint centre, B frame (m)


def seg_a(t):
    ang = np.stack([0.4 * np.sin(1.3 * t), 0.3 * np.sin(0.9 * t + 1.0), 0.8 * np.sin(0.5 * t)], -1)
    R = Rotation.from_euler("xyz", ang).as_matrix()
    p = np.stack([0.2 * np.sin(0.7 * t), 0.1 * np.sin(1.1 * t), 1.0 + 0.05 * np.sin(2.0 * t)], -1)
    return R, p


def theta(t):
    return 0.6 + 0.6 * np.sin(2.2 * t)


def imu_poses(t):
    """IMU→nav orientation and position of both IMUs at times t."""
    Ra, pa = seg_a(t)
    Rb = Ra @ Rotation.from_rotvec(theta(t)[:, None] * J_A).as_matrix()
    centre = pa + np.einsum("nij,j->ni", Ra, R_CENTRE_A)
    imu_a = (Ra @ M_A, pa + np.einsum("nij,j->ni", Ra, OFF_A))
    imu_b = (Rb @ M_B, centre + np.einsum("nij,j->ni", Rb, OFF_B))
    return imu_a, imu_b


def imu_signals(t, which, h=1e-4):
    """Gyro (body rate) and specific force at times t by central differences of the exact motion."""
    (Rm, pm), (Rp, pp) = imu_poses(t - h)[which], imu_poses(t + h)[which]
    R0, p0 = imu_poses(t)[which]
    gyr = Rotation.from_matrix(np.swapaxes(Rm, 1, 2) @ Rp).as_rotvec() / (2 * h)
    acc_nav = (pp - 2 * p0 + pm) / h ** 2
    f = np.einsum("nji,nj->ni", R0, acc_nav + np.array([0.0, 0.0, GRAVITY]))
    return gyr, f


def test_hinge_toy_recovers_axis_vectors_and_heading():
    n = int(10 * RATE) + 1
    t = np.arange(n) / RATE
    mid = t + 0.5 / RATE  # sample i held over [t_i, t_i+1]: use the midpoint value
    sig = [imu_signals(mid, i) for i in (0, 1)]
    gyr_kf = [imu_signals(t, i)[0] for i in (0, 1)]
    poses = imu_poses(t)
    nz = NoiseParams(acc_noise_density=0.01, gyr_noise_density=1e-3)
    pparams = preintegration_params(nz, GRAVITY)
    kf = keyframe_indices(n, 10)
    graph, values = gtsam.NonlinearFactorGraph(), gtsam.Values()
    zero_bias = gtsam.imuBias.ConstantBias()
    heading_err = Rotation.from_euler("z", 25, degrees=True).as_matrix()
    s_a_true = M_A.T @ (R_CENTRE_A - OFF_A)
    s_b_true = -M_B.T @ OFF_B
    k_a_true, k_b_true = M_A.T @ J_A, M_B.T @ J_A
    for i in (0, 1):
        values.insert(B(i), zero_bias)
        graph.add(gtsam.PriorFactorConstantBias(B(i), zero_bias, iso(6, 1e-4)))
        for k, idx in enumerate(kf):
            R0 = poses[i][0][idx] if i == 0 else heading_err @ poses[i][0][idx]
            values.insert(X(10000 * i + k), gtsam.Pose3(gtsam.Rot3(R0), poses[i][1][idx]))
            values.insert(V(10000 * i + k), np.zeros(3))
            values.insert(W(10000 * i + k), gyr_kf[i][idx])
            graph.add(angvel_factor(W(10000 * i + k), B(i), gyr_kf[i][idx], iso(3, 1e-3)))
            if k + 1 < len(kf):
                pim = preintegrate(pparams, t, sig[i][1], sig[i][0], idx, kf[k + 1], zero_bias)
                graph.add(gtsam.ImuFactor(X(10000 * i + k), V(10000 * i + k), X(10000 * i + k + 1),
                                          V(10000 * i + k + 1), B(i), pim))
    for k in range(len(kf)):
        graph.add(joint_centre_factor(X(k), X(10000 + k), S(0), S(1), iso(3, 0.005)))
        graph.add(hinge_factor(X(k), W(k), X(10000 + k), W(10000 + k), KAX(0), KAX(1), iso(4, 0.05)))
    graph.add(gtsam.PriorFactorPose3(X(0), values.atPose3(X(0)), iso(6, 1e-3)))
    # deliberately wrong starting statics with weak priors
    rot20 = Rotation.from_euler("y", 20, degrees=True).as_matrix()
    for key, start in ((S(0), s_a_true + [0.05, -0.04, 0.03]), (S(1), s_b_true + [-0.04, 0.05, 0.0])):
        values.insert(key, start)
        graph.add(gtsam.PriorFactorPoint3(key, start, iso(3, 0.5)))
    for key, k_true in ((KAX(0), k_a_true), (KAX(1), k_b_true)):
        start = gtsam.Unit3(rot20 @ k_true)
        values.insert(key, start)
        graph.add(gtsam.PriorFactorUnit3(key, start, iso(2, 1.0)))
    p = gtsam.LevenbergMarquardtParams()
    p.setMaxIterations(100)
    p.setRelativeErrorTol(1e-8)
    result = gtsam.LevenbergMarquardtOptimizer(graph, values, p).optimize()
    assert graph.error(result) < 1e-2 * graph.error(values)

    def ang_deg(a, b):
        return np.degrees(np.arccos(np.clip(abs(a @ b) / np.linalg.norm(a) / np.linalg.norm(b), -1, 1)))

    assert ang_deg(result.atUnit3(KAX(0)).point3(), k_a_true) < 0.5
    assert ang_deg(result.atUnit3(KAX(1)).point3(), k_b_true) < 0.5
    # vectors: the component along the hinge axis is not observable for a hinge; the rest is
    for key, s_true, k_true in ((S(0), s_a_true, k_a_true), (S(1), s_b_true, k_b_true)):
        err = result.atPoint3(key) - s_true
        err_perp = err - (err @ k_true) * k_true
        assert np.linalg.norm(err_perp) < 0.005
    # the relative heading error of IMU B is removed
    Rb_est = result.atPose3(X(10000 + 50)).rotation().matrix()
    dR = Rotation.from_matrix(Rb_est @ poses[1][0][kf[50]].T).magnitude()
    assert np.degrees(dR) < 0.5
