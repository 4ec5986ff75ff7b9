"""Calibration: batch solve over a calibration task, and the versioned calibration file.

File format ``kinestream-calibration/1`` (JSON, SI units, IMU frames):

```
{"format": "kinestream-calibration/1",
 "created_utc": "...", "source": "path of the recording",
 "vectors_m": {"pelvis>hip_r": [x, y, z], ...},      # 12 IMU→joint-centre vectors
 "axes": {"knee_r@thigh_r": [x, y, z], ...},          # unit hinge axes, pointing right
 "pelvis_up": [x, y, z],                              # mean gravity-up in the pelvis IMU frame
 "pelvis_right": null,                                # or [x, y, z]: hip axis when the hip centres
                                                      # were not observable (1-DOF hip motion)
 "gyr_bias_rad_s": {"pelvis": [..], ...}, "acc_bias_m_s2": {...},
 "fit": {"converged": true, "error_initial": .., "error_final": .., "iterations": .., "runtime_s": ..},
 "excitation": {"hip_r": {"ratio": .., "well_excited": true}, ...},
 "well_excited": {"pelvis>hip_r": true, ...}}         # per variable
```
"""

from __future__ import annotations

import datetime as _dt
import json
import logging
import os
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from kinestream.conventions import SEGMENTS
from kinestream.errors import CalibrationError
from kinestream.estimator import frames
from kinestream.estimator import keys as K
from kinestream.estimator.statics import Statics

log = logging.getLogger(__name__)

FORMAT = "kinestream-calibration/1"
#: A joint counts as multi-DOF excited when the second singular value of its relative angular
#: velocity is at least this fraction of the first (1-DOF hinge motion gives ~0).
EXCITATION_RATIO = 0.35
#: A joint counts as moved when the RMS of its relative angular velocity's dominant component is above
#: this, rad/s (6 deg/s). Gyro noise and soft-tissue motion alone, the off-axis components of a
#: knee swung as a hinge, read 0.007 (s01-calibration) to 0.02 (a simulated task); slow ankle circles
#: in a simulated calibration task read 0.15, those of s01-calibration 0.23.
MOVED_RMS_RATE_RAD_S = 0.1
#: Hip and ankle hinge sigma during a calibration task, rad/s (multi-DOF motion is intended there).
CALIBRATION_HINGE_SIGMA = 2.0


@dataclass
class Calibration:
    """Contents of a calibration file."""

    statics: Statics
    fit: dict = field(default_factory=dict)
    excitation: dict = field(default_factory=dict)
    source: str = ""
    created_utc: str = ""

    @property
    def hips_excited(self) -> bool:
        return all(self.excitation.get(f"hip_{s}", {}).get("well_excited", False) for s in ("r", "l"))

    def well_excited(self) -> dict[str, bool]:
        """Per static variable: was its joint excited in more than one DOF (vectors) / at all (axes)."""
        out = {}
        for name, (_, joint) in K.VECTORS.items():
            ex = self.excitation.get(joint, {})
            out[name] = bool(ex.get("well_excited", False)) if joint.startswith("hip") else bool(
                ex.get("moved", False))
        for name, (_, joint) in K.AXES.items():
            joints = [f"hip_{s}" for s in ("r", "l")] if joint == "hip" else [joint]
            if name in self.statics.axes:
                out[name] = all(self.excitation.get(j, {}).get("moved", False) for j in joints)
        return out


def _vec(x) -> list[float]:
    return [float(v) for v in np.asarray(x, float)]


def save_calibration(path: str | os.PathLike, cal: Calibration) -> Path:
    """Write the calibration file (atomically: a temporary file then rename)."""
    st = cal.statics
    doc = {
        "format": FORMAT,
        "created_utc": cal.created_utc or _dt.datetime.now(_dt.UTC).isoformat(timespec="seconds"),
        "source": cal.source,
        "vectors_m": {n: _vec(v) for n, v in st.vectors.items()},
        "axes": {n: _vec(v) for n, v in st.axes.items()},
        "pelvis_up": _vec(st.pelvis_up),
        "pelvis_right": None if st.pelvis_right is None else _vec(st.pelvis_right),
        "gyr_bias_rad_s": {s: _vec(v) for s, v in st.gyr_bias.items()},
        "acc_bias_m_s2": {s: _vec(v) for s, v in st.acc_bias.items()},
        "fit": cal.fit,
        "excitation": cal.excitation,
        "well_excited": cal.well_excited(),
    }
    path = Path(path)
    tmp = path.with_name(path.name + ".tmp")
    tmp.write_text(json.dumps(doc, indent=1) + "\n", encoding="utf-8")
    os.replace(tmp, path)
    return path


def _read_vec(doc: dict, key: str, name: str, path: Path, unit: bool = False) -> np.ndarray:
    try:
        v = np.asarray(doc[key][name], dtype=float)
    except (KeyError, TypeError, ValueError):
        raise CalibrationError(f"{path}: missing or malformed {key}[{name!r}]; re-run "
                               f"`kinestream calibrate` to write a complete file") from None
    if v.shape != (3,) or not np.all(np.isfinite(v)) or (unit and np.linalg.norm(v) < 1e-9):
        raise CalibrationError(f"{path}: {key}[{name!r}] must be 3 finite numbers; re-run "
                               f"`kinestream calibrate`")
    return v / np.linalg.norm(v) if unit else v


def load_calibration(path: str | os.PathLike) -> Calibration:
    """Read and validate a calibration file; raises :class:`CalibrationError` with the fix."""
    path = Path(path)
    try:
        doc = json.loads(path.read_text(encoding="utf-8"))
    except FileNotFoundError:
        raise CalibrationError(f"calibration file {path} does not exist; create it with "
                               f"`kinestream calibrate CAL.kcap -o {path}`") from None
    except (OSError, UnicodeDecodeError, json.JSONDecodeError) as exc:
        raise CalibrationError(f"calibration file {path} is not readable JSON ({exc}); re-run "
                               f"`kinestream calibrate`") from None
    if not isinstance(doc, dict) or doc.get("format") != FORMAT:
        raise CalibrationError(f"{path}: format is {doc.get('format') if isinstance(doc, dict) else None!r}, "
                               f"expected {FORMAT!r}; re-run `kinestream calibrate` with this version")
    vectors = {n: _read_vec(doc, "vectors_m", n, path) for n in K.VECTORS}
    axes = {n: _read_vec(doc, "axes", n, path, unit=True) for n in doc.get("axes", {}) if n in K.AXES}
    for n in ("knee_r@thigh_r", "knee_r@shank_r", "knee_l@thigh_l", "knee_l@shank_l"):
        if n not in axes:
            raise CalibrationError(f"{path}: knee axis {n!r} missing; re-run `kinestream calibrate`")
    up = _read_vec({"pelvis_up": {"v": doc.get("pelvis_up")}}, "pelvis_up", "v", path, unit=True)
    gb = {s: _read_vec(doc, "gyr_bias_rad_s", s, path)
          for s in SEGMENTS if s in (doc.get("gyr_bias_rad_s") or {})}
    ab = {s: _read_vec(doc, "acc_bias_m_s2", s, path)
          for s in SEGMENTS if s in (doc.get("acc_bias_m_s2") or {})}
    right = None
    if doc.get("pelvis_right") is not None:
        right = _read_vec({"r": {"v": doc["pelvis_right"]}}, "r", "v", path, unit=True)
    st = Statics(vectors, axes, up, gb, ab, right)
    return Calibration(st, dict(doc.get("fit") or {}), dict(doc.get("excitation") or {}),
                       str(doc.get("source", "")), str(doc.get("created_utc", "")))


def joint_excitation(R: dict[str, np.ndarray], gyr_c: dict[str, np.ndarray]) -> dict[str, dict]:
    """Per joint: singular-value ratio of the relative angular velocity and whether it moved.

    ``R``: estimated IMU→nav orientations (N, 3, 3); ``gyr_c``: bias-free rates (N, 3), rad/s.
    """
    out = {}
    for side in ("r", "l"):
        chain = ("pelvis", f"thigh_{side}", f"shank_{side}", f"foot_{side}")
        for joint, p, d in zip(("hip", "knee", "ankle"), chain[:-1], chain[1:], strict=True):
            R_pd = np.swapaxes(R[p], 1, 2) @ R[d]
            m = np.einsum("nij,nj->ni", R_pd, gyr_c[d]) - gyr_c[p]
            s = np.linalg.svd(m / np.sqrt(len(m)), compute_uv=False)
            ratio = float(s[1] / s[0]) if s[0] > 0 else 0.0
            out[f"{joint}_{side}"] = {"rms_rate_rad_s": [float(x) for x in s], "ratio": ratio,
                                      "moved": bool(s[0] > MOVED_RMS_RATE_RAD_S),
                                      "well_excited": bool(ratio >= EXCITATION_RATIO)}
    return out


def calibrate_arrays(t_s: np.ndarray, acc: dict[str, np.ndarray], gyr: dict[str, np.ndarray],
                     opts=None, source: str = "") -> Calibration:
    """Batch LM over a whole calibration task (one window) with data-driven priors.

    Args:
        t_s, acc, gyr: recording on the common grid (see :func:`kinestream.estimator.solve.common_grid`).
        opts: :class:`kinestream.estimator.solve.SolveOptions` (window length is ignored: one window).
    """
    from dataclasses import replace

    from kinestream.estimator import solve as S

    # the I/E drift heuristic assumes gait (no systematic hip rotation); a calibration task rotates
    # the hips on purpose, so it is not applied here
    opts = replace(opts or S.SolveOptions(), max_restarts=0)
    # the task moves hips and ankles in all DOFs on purpose: their hinge terms only stay as a weak cue
    nz = replace(opts.model.noise, hinge_sigma_hip=CALIBRATION_HINGE_SIGMA,
                 hinge_sigma_ankle=CALIBRATION_HINGE_SIGMA)
    opts = replace(opts, model=replace(opts.model, noise=nz))
    R_f, bg = S.fuse(t_s, acc, gyr)
    data = S.window_data(t_s, acc, gyr, bg, slice(None))
    res = S.solve_window(data, R_f, None, opts)
    gyr_c = {s: gyr[s] - res.statics.gyr_bias[s] for s in SEGMENTS}
    exc = joint_excitation(res.R, gyr_c)
    if res.statics.pelvis_right is not None:
        res.statics.pelvis_right = frames.knee_axes_right(res.R, res.statics.axes, res.statics.pelvis_up)
    fit = {"converged": bool(res.converged), "error_initial": float(res.error_initial),
           "error_final": float(res.error_final), "iterations": int(res.iterations),
           "runtime_s": float(res.runtime_s), "duration_s": float(t_s[-1] - t_s[0])}
    return Calibration(res.statics, fit, exc, source)
