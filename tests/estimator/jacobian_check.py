"""Helpers shared by the estimator tests: numerical Jacobians through Values.retract."""

from __future__ import annotations

import gtsam
import numpy as np


def analytic_jacobians(factor: gtsam.NonlinearFactor, values: gtsam.Values) -> list[np.ndarray]:
    """Jacobians of the factor's *unwhitened* error per key (the factor must use unit sigmas)."""
    A, _ = factor.linearize(values).jacobian()
    zeros = values.zeroVectors()
    out, col = [], 0
    for key in factor.keys():
        d = len(zeros.at(key))
        out.append(A[:, col:col + d])
        col += d
    return out


def numerical_jacobians(factor: gtsam.NonlinearFactor, values: gtsam.Values,
                        step: float = 1e-6) -> list[np.ndarray]:
    """Central differences of the unwhitened error along each key's tangent space."""
    zeros = values.zeroVectors()
    out = []
    for key in factor.keys():
        dim = len(zeros.at(key))
        J = np.zeros((factor.dim(), dim))
        for i in range(dim):
            cols = []
            for sign in (1.0, -1.0):
                delta = gtsam.VectorValues()
                for k2 in factor.keys():
                    d = np.zeros(len(zeros.at(k2)))
                    if k2 == key:
                        d[i] = sign * step
                    delta.insert(k2, d)
                cols.append(factor.unwhitenedError(values.retract(delta)))
            J[:, i] = (cols[0] - cols[1]) / (2 * step)
        out.append(J)
    return out


def assert_jacobians(factor: gtsam.NonlinearFactor, values: gtsam.Values, atol: float = 1e-6) -> None:
    """Analytic Jacobians match central differences to ``atol``."""
    for key, Ja, Jn in zip(factor.keys(), analytic_jacobians(factor, values),
                           numerical_jacobians(factor, values), strict=True):
        np.testing.assert_allclose(Ja, Jn, atol=atol, err_msg=f"key {gtsam.DefaultKeyFormatter(key)}")
