"""Data-driven initialisation of the body model, for any sensor mounting (no assumed IMU axes).

Starting point: per-IMU orientations from the fusion front end (good tilt, arbitrary drifting heading
per IMU). Walking down each leg (pelvis→thigh→shank→foot), for every joint:

1. **Relative heading and joint-centre vectors.** The specific force of the joint centre seen from the
   proximal and from the distal IMU must agree in nav:
   ``R_P (f_P + K_P s_P) = Rz(ψ(t)) R_D (f_D + K_D s_D)``, with ``K = [ω]x² + [ω̇]x``. ``ψ(t) = ψ0 + ψ̇ t``
   is the heading error of the distal IMU relative to the proximal one (a linear drift over a window).
   Unknowns (ψ0, ψ̇, s_P, s_D) are found by nonlinear least squares started from a grid of ψ0, with a
   small pull of the vectors toward zero that picks the point nearest the sensors along a hinge
   axis (where the centre is not observable). The distal orientations are then heading-corrected.
2. **Hinge axis** in both frames: the principal direction of the relative angular velocity
   ``m = R_P^T R_D ω_D − ω_P`` (and the same seen from D).
3. **Axis signs from anatomy**: the knee flexes (the shank's long axis tilts anterior relative to the
   thigh's), so the knee axis that points to the subject's right makes
   ``mean((z_thigh × z_shank)·k) < 0``. Every other axis is then made to point the same way as the knee
   axes of that leg (hip axes ≈ knee axes ≈ right; ankle axes ≈ right).
"""

from __future__ import annotations

import logging
from dataclasses import dataclass, field

import numpy as np
from scipy.optimize import least_squares
from scipy.signal import butter, filtfilt

from kinestream.estimator.factors_joint import skew
from kinestream.estimator.noise import NoiseParams

log = logging.getLogger(__name__)

#: Low-pass cut-off applied to gyro and accelerometer for the initialisation only, Hz.
INIT_LOWPASS_HZ = 8.0
#: Rate at which samples enter the initialisation least squares, Hz.
INIT_RATE_HZ = 50.0
#: Pull of the joint-centre vectors toward zero in the initialisation, (m/s²) per m.
VECTOR_PULL = 0.3
#: Heading grid for the start of the relative-heading search, rad.
HEADING_GRID = np.radians(np.arange(0.0, 360.0, 45.0))
#: The long segments: (IMU, proximal joint, distal joint, mean length from the anthropometric priors, m).
_LONG_SEGMENTS = (("thigh", "hip", "knee", NoiseParams().femur_length),
                  ("shank", "knee", "ankle", NoiseParams().tibia_length))


@dataclass
class JointInit:
    """Result of the per-joint initialisation (vectors in the proximal/distal IMU frames, m)."""

    psi0_rad: float
    psi_rate_rad_s: float
    s_prox: np.ndarray
    s_dist: np.ndarray
    rms_m_s2: float
    axis_prox: np.ndarray | None = None
    axis_dist: np.ndarray | None = None
    axis_ratio: float = float("nan")  #: second/first singular value of the relative rate (hinge-ness)


@dataclass
class BodyInit:
    """Initial orientations (heading-aligned), vectors and axes for one window."""

    R: dict[str, np.ndarray]  #: segment -> (N, 3, 3) IMU→nav, heading-aligned
    vectors: dict[str, np.ndarray] = field(default_factory=dict)  #: keys.VECTORS name -> (3,)
    axes: dict[str, np.ndarray] = field(default_factory=dict)  #: keys.AXES name -> (3,) unit
    joints: dict[str, JointInit] = field(default_factory=dict)  #: joint key -> details


#: The shared hip flexion axis of the pelvis IMU (the principal direction of both hips' relative
#: rates) defines the pelvis right axis of a self-calibration only if at least one hip's relative
#: rate has a dominant axis: second/first singular value at most this. Simulated treadmill walking
#: (s01, s02) gives 0.31-0.40; in the qmt full-body warm-up (seated, legs swinging) the hips give
#: 0.63-0.74 and that axis lies 74° from the hip-centre line, which is then used instead.
HIP_AXIS_MAX_RATIO = 0.5


def hip_axis_defined(bi: BodyInit) -> bool:
    """Whether at least one hip of the identification ``bi`` rotated about a dominant axis
    (:data:`HIP_AXIS_MAX_RATIO`), so that the shared hip axis can stand for the pelvis right axis."""
    ratios = [j.axis_ratio for k, j in bi.joints.items() if k.startswith("hip_")]
    return not ratios or min(ratios) <= HIP_AXIS_MAX_RATIO


def lowpass(x: np.ndarray, rate_hz: float, cutoff_hz: float = INIT_LOWPASS_HZ) -> np.ndarray:
    """Zero-phase 2nd-order Butterworth low-pass along axis 0."""
    if len(x) < 20 or cutoff_hz >= 0.5 * rate_hz:
        return np.array(x, dtype=float)
    b, a = butter(2, cutoff_hz / (0.5 * rate_hz))
    return filtfilt(b, a, x, axis=0)


def rot_z(psi: np.ndarray) -> np.ndarray:
    """(N, 3, 3) rotations about nav z by psi (rad)."""
    psi = np.atleast_1d(psi)
    c, s = np.cos(psi), np.sin(psi)
    R = np.zeros((len(psi), 3, 3))
    R[:, 0, 0], R[:, 0, 1], R[:, 1, 0], R[:, 1, 1], R[:, 2, 2] = c, -s, s, c, 1.0
    return R


def _K(w: np.ndarray, wdot: np.ndarray) -> np.ndarray:
    """(N, 3, 3) K = [ω]x² + [ω̇]x mapping a body-fixed lever arm to its extra specific force."""
    W = np.stack([skew(x) for x in w])
    Wd = np.stack([skew(x) for x in wdot])
    return W @ W + Wd


@dataclass
class _Signals:
    t: np.ndarray
    R: np.ndarray
    f: np.ndarray
    w: np.ndarray
    K: np.ndarray


def _signals(t, R, acc, gyr, rate_hz, step) -> _Signals:
    w = lowpass(gyr, rate_hz)
    f = lowpass(acc, rate_hz)
    wdot = np.gradient(w, t, axis=0)
    sl = slice(None, None, step)
    return _Signals(t[sl], R[sl], f[sl], w[sl], _K(w[sl], wdot[sl]))


def init_joint(prox: _Signals, dist: _Signals,
               known: tuple[np.ndarray, np.ndarray] | None = None, drift: bool = True) -> JointInit:
    """Relative heading (ψ0, ψ̇) of the distal IMU and both joint-centre vectors (step 1).

    With ``known`` (s_P, s_D) from a calibration only the heading is estimated. With ``drift``
    false the heading is held constant over the window (ψ̇ = 0).
    """
    t0 = prox.t[0]
    tt = prox.t - t0
    fP = np.einsum("nij,nj->ni", prox.R, prox.f)
    RK_P = prox.R @ prox.K
    fD = np.einsum("nij,nj->ni", dist.R, dist.f)
    RK_D = dist.R @ dist.K

    def residual(x):
        psi0, rate = x[0], x[1]
        sp, sd = (x[2:5], x[5:8]) if known is None else known
        Rz = rot_z(psi0 + rate * tt)
        a_p = fP + RK_P @ sp
        a_d = np.einsum("nij,nj->ni", Rz, fD + RK_D @ sd)
        if known is not None:
            return (a_p - a_d).ravel()
        return np.concatenate([(a_p - a_d).ravel(), VECTOR_PULL * x[2:8]])

    def fit(y):  # y: the unknowns, without ψ̇ when the heading is held
        return residual(y if drift else np.insert(y, 1, 0.0))

    best = None
    for psi0 in HEADING_GRID:
        x0 = np.zeros((8 if known is None else 2) - (0 if drift else 1))
        x0[0] = psi0
        sol = least_squares(fit, x0, method="lm", max_nfev=400)
        if best is None or sol.cost < best.cost:
            best = sol
    x = best.x if drift else np.insert(best.x, 1, 0.0)
    if known is not None:
        x = np.concatenate([x, known[0], known[1]])
    n = len(tt)
    rms = float(np.sqrt(2.0 * best.cost / (3 * n)))
    psi0 = float(np.arctan2(np.sin(x[0]), np.cos(x[0])))
    return JointInit(psi0, float(x[1]), x[2:5].copy(), x[5:8].copy(), rms)


def hinge_axes(prox: _Signals, dist: _Signals) -> tuple[np.ndarray, np.ndarray, float]:
    """Principal relative-rotation axis in the proximal and the distal frame, and the hinge ratio."""
    R_pd = np.swapaxes(prox.R, 1, 2) @ dist.R
    m_p = np.einsum("nij,nj->ni", R_pd, dist.w) - prox.w
    m_d = dist.w - np.einsum("nji,nj->ni", R_pd, prox.w)
    _, s, vt = np.linalg.svd(m_p, full_matrices=False)
    k_p = vt[0]
    _, _, vt_d = np.linalg.svd(m_d, full_matrices=False)
    k_d = vt_d[0]
    # same physical axis: the distal axis seen in the proximal frame should agree with k_p
    if np.mean(np.einsum("nij,j->ni", R_pd, k_d) @ k_p) < 0:
        k_d = -k_d
    return k_p, k_d, float(s[1] / s[0]) if s[0] > 0 else float("nan")


def _mean_nav(R: np.ndarray, v: np.ndarray) -> np.ndarray:
    return np.einsum("nij,j->ni", R, v).mean(axis=0)


def initialise(t_s: np.ndarray, acc: dict[str, np.ndarray], gyr: dict[str, np.ndarray],
               R_fused: dict[str, np.ndarray], rate_hz: float,
               vectors_known: dict[str, np.ndarray] | None = None,
               axes_known: dict[str, np.ndarray] | None = None,
               absent: frozenset[str] = frozenset(), drift: bool = True) -> BodyInit:
    """Heading-align all IMUs and identify vectors and axes (steps 1–3 of the module docstring).

    Args:
        t_s: common sample times (N,), s.
        acc, gyr: segment -> (N, 3) specific force (m/s²) and bias-corrected rate (rad/s), IMU frame.
        R_fused: segment -> (N, 3, 3) IMU→nav orientations from fusion (heading arbitrary per IMU).
        rate_hz: sample rate of the grid, Hz.
        vectors_known, axes_known: calibrated values; when given they replace the identified ones
            (the heading alignment still runs).
        absent: segments without data (their arrays are ignored). The joints they belong to are
            not identified; their vectors and axes get the placeholders of :func:`fill_unidentified`
            and the absent IMUs keep their fused orientations (no heading alignment).
        drift: estimate a linear drift of each relative heading over the window (else constant).
    """
    step = max(1, int(round(rate_hz / INIT_RATE_HZ)))
    R = {seg: np.array(R_fused[seg]) for seg in R_fused}
    out = BodyInit(R=R)
    for side in ("r", "l"):
        chain = ("pelvis", f"thigh_{side}", f"shank_{side}", f"foot_{side}")
        names = (("hip", f"pelvis>hip_{side}", f"thigh_{side}>hip_{side}"),
                 ("knee", f"thigh_{side}>knee_{side}", f"shank_{side}>knee_{side}"),
                 ("ankle", f"shank_{side}>ankle_{side}", f"foot_{side}>ankle_{side}"))
        for (joint, vp, vd), p_seg, d_seg in zip(names, chain[:-1], chain[1:], strict=True):
            if p_seg in absent or d_seg in absent:
                continue
            sp = _signals(t_s, R[p_seg], acc[p_seg], gyr[p_seg], rate_hz, step)
            sd = _signals(t_s, R[d_seg], acc[d_seg], gyr[d_seg], rate_hz, step)
            kn = None
            if vectors_known and vp in vectors_known and vd in vectors_known:
                kn = (np.asarray(vectors_known[vp], float), np.asarray(vectors_known[vd], float))
            ji = init_joint(sp, sd, kn, drift)
            R[d_seg] = rot_z(ji.psi0_rad + ji.psi_rate_rad_s * (t_s - t_s[0])) @ R[d_seg]
            sd = _signals(t_s, R[d_seg], acc[d_seg], gyr[d_seg], rate_hz, step)
            ji.axis_prox, ji.axis_dist, ji.axis_ratio = hinge_axes(sp, sd)
            out.joints[f"{joint}_{side}"] = ji
            out.vectors[vp] = ji.s_prox
            out.vectors[vd] = ji.s_dist
            log.debug("init %s_%s: psi0 %.1f deg, drift %.3f deg/s, rms %.2f m/s2, hinge ratio %.2f",
                      joint, side, np.degrees(ji.psi0_rad), np.degrees(ji.psi_rate_rad_s), ji.rms_m_s2,
                      ji.axis_ratio)
    if vectors_known:
        out.vectors.update({k: np.asarray(v, float) for k, v in vectors_known.items()})
    up = {seg: np.mean(acc[seg], axis=0) / np.linalg.norm(np.mean(acc[seg], axis=0))
          for seg in acc if seg not in absent}
    _default_far_centres(out, up)
    _set_axes(out, step)
    fill_unidentified(out)
    if axes_known:
        out.axes.update({k: np.asarray(v, float) / np.linalg.norm(v) for k, v in axes_known.items()})
    return out


def _default_far_centres(out: BodyInit, up: dict[str, np.ndarray]) -> None:
    """A thigh or shank with one neighbour absent: place its unidentified joint centre.

    The identified centre ``c`` (IMU frame, m) and the segment's axis ``k`` from its identified joint
    are known. The long axis is taken as the mean specific-force direction ``up[seg]`` (IMU frame)
    made perpendicular to ``k``: over a walking window thighs and shanks swing about the vertical,
    so this errs by their mean sagittal tilt (of the order of 10°), whatever the sensor mounting. The
    other centre is one mean segment length ``L`` along it: ``c_knee = c_hip − L·u``,
    ``c_hip = c_knee + L·u`` (and likewise knee/ankle). The angles of the identified joint then
    carry an offset of that order (the caller flags them as not fully observable).
    """
    for side in ("r", "l"):
        other = "l" if side == "r" else "r"
        for seg, pj, dj, L in _LONG_SEGMENTS:
            names = {j: f"{seg}_{side}>{j}_{side}" for j in (pj, dj)}
            known = [j for j in (pj, dj) if names[j] in out.vectors]
            if len(known) != 1 or f"{seg}_{side}" not in up:
                continue
            near = known[0]
            ji = out.joints.get(f"{near}_{side}")
            axis = None if ji is None else (ji.axis_dist if near == pj else ji.axis_prox)
            if axis is None:
                continue
            if all(f"{j}_{other}" in out.joints for j in (pj, dj)):  # the other leg's identified length
                L = float(np.linalg.norm(out.vectors[f"{seg}_{other}>{pj}_{other}"]
                                         - out.vectors[f"{seg}_{other}>{dj}_{other}"]))
            k = axis / np.linalg.norm(axis)
            g = up[f"{seg}_{side}"]
            perp = g - (g @ k) * k
            n = float(np.linalg.norm(perp))
            u = perp / n if n > 1e-6 else _any_perpendicular(k)
            c = out.vectors[names[near]]
            out.vectors[names[dj if near == pj else pj]] = c - L * u if near == pj else c + L * u


def _any_perpendicular(k: np.ndarray) -> np.ndarray:
    e = np.eye(3)[int(np.argmin(np.abs(k)))]
    v = np.cross(k, e)
    return v / np.linalg.norm(v)


def fill_unidentified(out: BodyInit) -> None:
    """Valid placeholders for every vector and axis not identified (joints of absent IMUs).

    They only keep the graph well posed (segment lengths at their means, axes perpendicular to the
    long axes, hip centres one hip width apart along the pelvis hip axis); the angles of the joints
    they describe are not published.
    """
    from kinestream.estimator import keys as K
    nz = NoiseParams()
    vec, axes = out.vectors, out.axes
    z, x = np.array([0.0, 0.0, 1.0]), np.array([1.0, 0.0, 0.0])
    for side in ("r", "l"):
        for seg, near, far, L in _LONG_SEGMENTS:
            a, b = f"{seg}_{side}>{near}_{side}", f"{seg}_{side}>{far}_{side}"
            if a not in vec and b not in vec:
                vec[a], vec[b] = 0.5 * L * z, -0.5 * L * z
            elif a not in vec:
                vec[a] = vec[b] + L * z
            elif b not in vec:
                vec[b] = vec[a] - L * z
    if "hip@pelvis" not in axes:
        axes["hip@pelvis"] = x
    for side, sgn in (("r", 1.0), ("l", -1.0)):
        name, other = f"pelvis>hip_{side}", f"pelvis>hip_{'l' if side == 'r' else 'r'}"
        if name not in vec:
            vec[name] = (vec[other] + sgn * nz.hip_width * axes["hip@pelvis"] if other in vec
                         else sgn * 0.5 * nz.hip_width * axes["hip@pelvis"])
    for name in K.VECTORS:
        vec.setdefault(name, 0.05 * z)
    for name, (seg, _) in K.AXES.items():
        if name in axes:
            continue
        # a flexion axis of the same segment where one is known (knee, hip and ankle axes are near
        # parallel); otherwise perpendicular to the placeholder long axis
        same = [axes[n] for n, (s2, _) in K.AXES.items() if s2 == seg and n in axes]
        axes[name] = same[0] if same else x


def _set_axes(out: BodyInit, step: int) -> None:
    """Axis values with anatomical signs (step 3).

    Only the knee sign comes from motion (the knee flexes); every other sign is taken relative to a
    knee axis, where possible inside one IMU frame (no heading needed): the thigh's hip axis agrees
    with the thigh's knee axis, the shank's ankle axis with the shank's knee axis; the pelvis hip
    axis agrees in nav with both thighs' knee axes, the foot ankle axis with the shank ankle axis.
    A leg whose knee was not identified (thigh or shank absent) gets no axes here.
    """
    R, vec = out.R, out.vectors
    right_nav = []
    for side in ("r", "l"):
        th, sh, ft = f"thigh_{side}", f"shank_{side}", f"foot_{side}"
        knee = out.joints.get(f"knee_{side}")
        if knee is None:
            continue
        z_t = np.einsum("nij,j->ni", R[th][::step], vec[f"{th}>hip_{side}"] - vec[f"{th}>knee_{side}"])
        z_s = np.einsum("nij,j->ni", R[sh][::step], vec[f"{sh}>knee_{side}"] - vec[f"{sh}>ankle_{side}"])
        k_nav = np.einsum("nij,j->ni", R[th][::step], knee.axis_prox)
        flex_cue = float(np.mean(np.einsum("ni,ni->n", np.cross(z_t, z_s), k_nav)))
        sign = -1.0 if flex_cue > 0 else 1.0
        k_t, k_s = sign * knee.axis_prox, sign * knee.axis_dist
        out.axes[f"knee_{side}@{th}"] = k_t
        out.axes[f"knee_{side}@{sh}"] = k_s
        right_nav.append(_mean_nav(R[th][::step], k_t))
        hip = out.joints.get(f"hip_{side}")
        if hip is not None:  # (None: the pelvis IMU absent)
            out.axes[f"hip_{side}@{th}"] = hip.axis_dist if hip.axis_dist @ k_t > 0 else -hip.axis_dist
        else:
            out.axes[f"hip_{side}@{th}"] = k_t
        ank = out.joints.get(f"ankle_{side}")
        if ank is None:
            out.axes[f"ankle_{side}@{sh}"] = k_s  # foot absent: the ankle flexion axis ≈ the knee's
            continue
        k_as = ank.axis_prox if ank.axis_prox @ k_s > 0 else -ank.axis_prox
        out.axes[f"ankle_{side}@{sh}"] = k_as
        k_af = ank.axis_dist
        if _mean_nav(R[ft][::step], k_af) @ _mean_nav(R[sh][::step], k_as) < 0:
            k_af = -k_af
        out.axes[f"ankle_{side}@{ft}"] = k_af
        log.debug("knee_%s sign cue %.3f", side, flex_cue)
    axes_p = [out.joints[f"hip_{s}"].axis_prox for s in ("r", "l") if f"hip_{s}" in out.joints]
    if not right_nav or not axes_p:
        return
    right = sum(right_nav)
    axes_p = [a if _mean_nav(R["pelvis"][::step], a) @ right > 0 else -a for a in axes_p]
    k = sum(axes_p)
    out.axes["hip@pelvis"] = k / np.linalg.norm(k)
