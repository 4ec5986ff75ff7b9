"""Accuracy metrics of conventions.md (paper Eq. 3) and the tables of the paper's Tables 1–3.

Given an estimate α and a reference β on the reference's time stamps (the estimate linearly
interpolated there, used only where both are finite):

* absolute RMSE = rms(α − β)
* relative RMSE = rms(α − mean(α) + mean(β) − β)  (constant offsets removed)
* peak error = max |α_rel − β|
"""

from __future__ import annotations

from dataclasses import asdict, dataclass

import numpy as np

from kinestream.conventions import ANGLE_COLUMNS, DOF_NAMES, JOINTS, SIDES


@dataclass(frozen=True)
class AngleError:
    """Errors of one angle column, degrees; ``n`` is the number of compared samples."""

    column: str
    n: int
    abs_rmse: float
    rel_rmse: float
    peak: float


def _interp_nan(t_ref: np.ndarray, t: np.ndarray, y: np.ndarray) -> np.ndarray:
    """Linear interpolation of y(t) at t_ref; NaN outside the range or next to NaN samples (all NaN
    when ``t`` is empty)."""
    if not len(t):
        return np.full(len(t_ref), np.nan)
    out = np.interp(t_ref, t, np.where(np.isfinite(y), y, 0.0), left=np.nan, right=np.nan)
    bad = np.interp(t_ref, t, (~np.isfinite(y)).astype(float), left=1.0, right=1.0)
    out[bad > 0] = np.nan
    return out


def angle_errors(t_est: np.ndarray, est_deg: np.ndarray, t_ref: np.ndarray, ref_deg: np.ndarray,
                 t_range: tuple[float, float] | None = None) -> list[AngleError]:
    """Per-column errors of an estimate against a reference (both (N, 18), degrees).

    Args:
        t_range: optional (start, end) in s restricting the compared reference samples.
    """
    order = np.argsort(t_est)
    t_est, est_deg = np.asarray(t_est)[order], np.asarray(est_deg)[order]
    keep = np.ones(len(t_ref), dtype=bool)
    if t_range is not None:
        keep = (t_ref >= t_range[0]) & (t_ref <= t_range[1])
    out = []
    for i, col in enumerate(ANGLE_COLUMNS):
        a = _interp_nan(t_ref[keep], t_est, est_deg[:, i])
        b = ref_deg[keep, i]
        ok = np.isfinite(a) & np.isfinite(b)
        if not ok.any():
            out.append(AngleError(col, 0, np.nan, np.nan, np.nan))
            continue
        a, b = a[ok], b[ok]
        rel = a - a.mean() + b.mean()
        out.append(AngleError(
            col, int(ok.sum()),
            float(np.sqrt(np.mean((a - b) ** 2))),
            float(np.sqrt(np.mean((rel - b) ** 2))),
            float(np.max(np.abs(rel - b))),
        ))
    return out


def summary_table(errors: list[AngleError]) -> list[dict]:
    """One row per joint and DOF: right, left and mean of the two sides, for each metric."""
    by_col = {e.column: e for e in errors}
    rows = []
    for joint in ("hip", "knee", "ankle"):
        for dof in DOF_NAMES[joint]:
            row = {"joint": joint, "dof": dof}
            for metric in ("abs_rmse", "rel_rmse", "peak"):
                vals = [getattr(by_col[f"{joint}_{dof}_{s}"], metric) for s in SIDES]
                row[f"{metric}_r"], row[f"{metric}_l"] = vals
                row[f"{metric}_mean"] = float(np.nanmean(vals)) if np.isfinite(vals).any() else np.nan
            rows.append(row)
    return rows


def errors_as_json(errors: list[AngleError]) -> dict:
    """Machine-readable result: per column and the paper-style summary."""
    def clean(d):
        return {k: (None if isinstance(v, float) and not np.isfinite(v) else v) for k, v in d.items()}
    return {
        "columns": [clean(asdict(e)) for e in errors],
        "summary": [clean(r) for r in summary_table(errors)],
        "joints": [j.key for j in JOINTS],
    }


def format_table(errors: list[AngleError]) -> str:
    """Plain-text table laid out like the paper's Tables 1–3 (degrees)."""
    head = (f"{'joint':<6} {'dof':<13} {'rel R':>7} {'rel L':>7} {'rel mean':>9} "
            f"{'abs R':>7} {'abs L':>7} {'abs mean':>9} {'peak mean':>9}")
    lines = [head, "-" * len(head)]
    for r in summary_table(errors):
        lines.append(
            f"{r['joint']:<6} {r['dof']:<13} {r['rel_rmse_r']:7.2f} {r['rel_rmse_l']:7.2f} "
            f"{r['rel_rmse_mean']:9.2f} {r['abs_rmse_r']:7.2f} {r['abs_rmse_l']:7.2f} "
            f"{r['abs_rmse_mean']:9.2f} {r['peak_mean']:9.2f}"
        )
    return "\n".join(lines)
