"""Priors of a solve from known statics (calibration): which vectors are held tight, bias priors."""

import numpy as np
import pytest

from kinestream.estimator import keys as K
from kinestream.estimator.bodymodel import ModelOptions
from kinestream.estimator.solve import PELVIS_HIP_VECTORS, Statics, priors_from_statics


def _statics(pelvis_right) -> Statics:
    rng = np.random.default_rng(3)
    vectors = {n: rng.normal(0.0, 0.1, 3) for n in K.VECTORS}
    axes = {n: np.array([1.0, 0.0, 0.0]) for n in K.AXES}
    return Statics(vectors, axes, np.array([0.0, 0.0, 1.0]), pelvis_right=pelvis_right)


@pytest.mark.parametrize("pelvis_right", [None, np.array([1.0, 0.0, 0.0])])
def test_hip_vector_sigmas(pelvis_right):
    opts = ModelOptions()
    nz = opts.noise
    st = _statics(pelvis_right)
    pr = priors_from_statics(st, opts)
    located = pelvis_right is None
    for n in K.VECTORS:
        np.testing.assert_array_equal(pr.vectors[n], st.vectors[n])
        # every calibrated vector is held, except the pelvis→hip ones when the hip centres were not
        # located in the pelvis frame (then only a start)
        tight = located or n not in PELVIS_HIP_VECTORS
        assert pr.vector_sigma[n] == (nz.vector_prior_sigma_calibrated if tight else nz.vector_prior_sigma), n


@pytest.mark.parametrize("acc_bias_sigma", [None, 0.2])
def test_accelerometer_bias_prior_sigma(acc_bias_sigma):
    """A calibrated solve holds the accelerometer biases at bias_acc_sigma_calibrated (a few mg), so
    the bias cannot absorb a tilt of the IMU; the graph's bias priors carry exactly that sigma."""
    import gtsam

    from kinestream.conventions import SEGMENTS
    from kinestream.estimator.bodymodel import WindowData, add_static_factors

    opts = ModelOptions()
    nz = opts.noise
    pr = priors_from_statics(_statics(None), opts, acc_bias_sigma=acc_bias_sigma)
    want = nz.bias_acc_sigma_calibrated if acc_bias_sigma is None else acc_bias_sigma
    assert pr.acc_bias_sigma == want
    assert nz.bias_acc_sigma_calibrated < nz.bias_acc_sigma
    data = WindowData(np.zeros(2), {}, {}, {s: np.zeros(3) for s in SEGMENTS})
    graph = gtsam.NonlinearFactorGraph()
    add_static_factors(graph, pr, data, opts)
    factors = [graph.at(i) for i in range(graph.size())]
    bias = [f for f in factors if isinstance(f, gtsam.PriorFactorConstantBias)]
    assert len(bias) == len(SEGMENTS)
    for f in bias:
        np.testing.assert_allclose(f.noiseModel().sigmas(), [want] * 3 + [nz.bias_gyr_sigma] * 3)


def test_calibrated_axis_sigmas():
    """The calibration's knee and ankle axes are held at axis_prior_sigma_hinge_calibrated (~1°),
    tighter than the sigma of axes a window carries over; an explicit sigma overrides it."""
    opts = ModelOptions()
    nz = opts.noise
    st = _statics(None)
    pr = priors_from_statics(st, opts)
    assert set(pr.axis_sigma) == set(st.axes)
    assert all(s == nz.axis_prior_sigma_hinge_calibrated for s in pr.axis_sigma.values())
    assert nz.axis_prior_sigma_hinge_calibrated < nz.axis_prior_sigma_calibrated
    pr = priors_from_statics(st, opts, axis_sigma=nz.axis_prior_sigma_calibrated)
    assert all(s == nz.axis_prior_sigma_calibrated for s in pr.axis_sigma.values())
