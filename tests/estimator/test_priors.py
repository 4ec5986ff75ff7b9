"""Priors of a solve from known statics (calibration): which vectors are held tight."""

import numpy as np
import pytest

from kinestream.estimator import keys as K
from kinestream.estimator.bodymodel import ModelOptions
from kinestream.estimator.solve import HIP_VECTORS, PELVIS_HIP_VECTORS, Statics, priors_from_statics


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
        # hip centres not located in the pelvis frame: the pelvis→hip vectors are only a start
        tight = n in HIP_VECTORS and (located or n not in PELVIS_HIP_VECTORS)
        assert pr.vector_sigma[n] == (nz.vector_prior_sigma_calibrated if tight else nz.vector_prior_sigma), n
