"""OpenSim ``.mot`` export of an angle table.

Coordinates and signs are those of OpenSim's gait2392 / gait2354 lower-body models:

| .mot column | from our column | sign |
|---|---|---|
| ``hip_flexion_{r,l}`` | ``hip_flexion`` | + flexion (same) |
| ``hip_adduction_{r,l}`` | ``hip_adduction`` | + adduction (same) |
| ``hip_rotation_{r,l}`` | ``hip_rotation`` | + internal rotation (same) |
| ``knee_angle_{r,l}`` | ``knee_flexion`` | **negated**: the model's knee angle is negative in flexion |
| ``ankle_angle_{r,l}`` | ``ankle_dorsiflexion`` | + dorsiflexion (same) |
| ``subtalar_angle_{r,l}`` | ``ankle_inversion`` | + inversion (same) |

The model has no knee adduction/rotation or ankle axial rotation coordinates; those stay in the CSV.
Values are in degrees (``inDegrees=yes``); a NaN (joint not estimated) is written as ``nan``, which
OpenSim reads as missing.
"""

from __future__ import annotations

import os
from pathlib import Path

import numpy as np

from kinestream.conventions import ANGLE_COLUMNS

#: (OpenSim coordinate without side, our column without side, sign)
MOT_COORDINATES: tuple[tuple[str, str, float], ...] = (
    ("hip_flexion", "hip_flexion", 1.0),
    ("hip_adduction", "hip_adduction", 1.0),
    ("hip_rotation", "hip_rotation", 1.0),
    ("knee_angle", "knee_flexion", -1.0),
    ("ankle_angle", "ankle_dorsiflexion", 1.0),
    ("subtalar_angle", "ankle_inversion", 1.0),
)


def mot_table(angles_deg: np.ndarray) -> tuple[list[str], np.ndarray]:
    """OpenSim column names and values (N, 12), degrees, from our (N, 18) angle table."""
    names, cols = [], []
    for side in ("r", "l"):
        for coord, ours, sign in MOT_COORDINATES:
            names.append(f"{coord}_{side}")
            cols.append(sign * angles_deg[:, ANGLE_COLUMNS.index(f"{ours}_{side}")])
    return names, np.column_stack(cols)


def write_mot(path: str | os.PathLike, t_s: np.ndarray, angles_deg: np.ndarray,
              name: str = "kinestream") -> Path:
    """Write an OpenSim storage file (version 1, tab separated, degrees)."""
    names, values = mot_table(np.asarray(angles_deg, dtype=float))
    p = Path(path)
    header = [name, "version=1", f"nRows={len(t_s)}", f"nColumns={len(names) + 1}",
              "inDegrees=yes", "endheader", "\t".join(["time"] + names)]
    with open(p, "w", encoding="utf-8") as f:
        f.write("\n".join(header) + "\n")
        for t, row in zip(t_s, values, strict=True):
            f.write("\t".join([f"{t:.5f}"] + [f"{v:.4f}" for v in row]) + "\n")
    return p


def read_mot(path: str | os.PathLike) -> tuple[list[str], np.ndarray]:
    """Column names (``time`` first) and values of a ``.mot`` file written by :func:`write_mot`."""
    with open(path, encoding="utf-8") as f:
        for line in f:
            if line.strip() == "endheader":
                break
        names = f.readline().rstrip("\n").split("\t")
        data = np.loadtxt(f, delimiter="\t", ndmin=2)
    return names, data
