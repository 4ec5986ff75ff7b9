"""Static segment factors on the IMU→joint-centre vectors and axes of one or two segments (dim 1).

* length:      e = ||s_p - s_d|| - L                       (m)
* upper limit: e = d tanh²(a d) for d = ||s_p - s_d|| - L_max > 0, else 0  (m, one-sided)
* lower limit: e = d tanh²(a d) for d = ||s_p - s_d|| - L_min < 0, else 0  (m, one-sided)
* equality:    e = ||sR_p - sR_d|| - ||sL_p - sL_d||        (m, left/right length equality)
* axis angle:  e = θ0 - angle(k, s_p - s_d), angle = atan2(||k × d||, k·d) in [0, π]   (rad)

``s_p``/``s_d`` are the proximal/distal joint-centre vectors of one IMU (same frame), so
``s_p - s_d`` is the segment vector from the distal to the proximal joint centre.
"""

from __future__ import annotations

import gtsam
import numpy as np

from kinestream.estimator.factors_joint import skew

#: Steepness of the one-sided limit penalty, 1/m (bioslam's value).
LIMIT_STEEPNESS = 4.0


def _norm_and_grad(d: np.ndarray) -> tuple[float, np.ndarray]:
    n = float(np.linalg.norm(d))
    return n, (d / n if n > 1e-12 else np.zeros(3))


def length_error(s_p, s_d, length_m: float):
    """(e (1,), [J_sp (1×3), J_sd (1×3)])."""
    n, u = _norm_and_grad(s_p - s_d)
    return np.array([n - length_m]), [u[None, :], -u[None, :]]


def limit_error(s_p, s_d, bound_m: float, upper: bool, steepness: float = LIMIT_STEEPNESS):
    """One-sided penalty beyond ``bound_m``: active above it when ``upper``, below it otherwise."""
    n, u = _norm_and_grad(s_p - s_d)
    d = n - bound_m
    if (upper and d <= 0.0) or (not upper and d >= 0.0):
        return np.zeros(1), [np.zeros((1, 3)), np.zeros((1, 3))]
    t = np.tanh(steepness * d)
    e = d * t * t
    de_dn = t * t + 2.0 * d * t * (1.0 - t * t) * steepness
    return np.array([e]), [de_dn * u[None, :], -de_dn * u[None, :]]


def equality_error(sr_p, sr_d, sl_p, sl_d):
    """(e (1,), [J_srp, J_srd, J_slp, J_sld]) for equal right/left segment lengths."""
    nr, ur = _norm_and_grad(sr_p - sr_d)
    nl, ul = _norm_and_grad(sl_p - sl_d)
    return np.array([nr - nl]), [ur[None, :], -ur[None, :], -ul[None, :], ul[None, :]]


def axis_angle_error(k: gtsam.Unit3, s_p, s_d, theta0_rad: float):
    """(e (1,), [J_k (1×2), J_sp (1×3), J_sd (1×3)]) for the axis-to-segment angle."""
    H_k = np.zeros((3, 2), order="F")
    kv = k.point3(H_k)
    d = s_p - s_d
    c_vec = np.cross(kv, d)
    c = float(np.linalg.norm(c_vec))
    s = float(kv @ d)
    theta = np.arctan2(c, s)
    r2 = c * c + s * s
    uc = c_vec / c if c > 1e-12 else np.zeros(3)
    dc_dk = uc @ (-skew(d))
    dc_dd = uc @ skew(kv)
    dth_dk = (s * dc_dk - c * d) / r2
    dth_dd = (s * dc_dd - c * kv) / r2
    return np.array([theta0_rad - theta]), [-(dth_dk @ H_k)[None, :], -dth_dd[None, :], dth_dd[None, :]]


def _factor(keys, noise, fn):
    def error(this: gtsam.CustomFactor, values: gtsam.Values, jacobians) -> np.ndarray:
        e, J = fn(values)
        if jacobians is not None:
            for i, Ji in enumerate(J):
                jacobians[i] = Ji
        return e

    return gtsam.CustomFactor(noise, list(keys), error)


def length_factor(vec_p: int, vec_d: int, length_m: float, noise) -> gtsam.CustomFactor:
    """Segment length prior, m."""
    return _factor((vec_p, vec_d), noise,
                   lambda v: length_error(v.atPoint3(vec_p), v.atPoint3(vec_d), length_m))


def limit_factor(vec_p: int, vec_d: int, bound_m: float, upper: bool, noise) -> gtsam.CustomFactor:
    """One-sided segment length limit, m."""
    return _factor((vec_p, vec_d), noise,
                   lambda v: limit_error(v.atPoint3(vec_p), v.atPoint3(vec_d), bound_m, upper))


def equality_factor(r_p: int, r_d: int, l_p: int, l_d: int, noise) -> gtsam.CustomFactor:
    """Right and left segment of the same kind have the same length."""
    return _factor((r_p, r_d, l_p, l_d), noise,
                   lambda v: equality_error(v.atPoint3(r_p), v.atPoint3(r_d), v.atPoint3(l_p),
                                            v.atPoint3(l_d)))


def axis_angle_factor(axis_key: int, vec_p: int, vec_d: int, theta0_rad: float, noise
                      ) -> gtsam.CustomFactor:
    """Angle between a hinge axis and the segment vector of the same IMU, rad."""
    return _factor((axis_key, vec_p, vec_d), noise,
                   lambda v: axis_angle_error(v.atUnit3(axis_key), v.atPoint3(vec_p), v.atPoint3(vec_d),
                                              theta0_rad))
