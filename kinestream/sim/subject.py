"""Random subjects: anthropometry, static pelvic tilt and the seven IMU mountings.

Segment frames follow ``conventions.md`` (x right, y anterior, z superior / up at neutral; origin
at the proximal joint centre). A :class:`Mount` places an IMU on its segment: ``offset_m`` is the
IMU position in the segment frame, ``R`` maps IMU-frame vectors into the segment frame. The IMU
z axis is the outward skin normal, with an arbitrary rotation of the IMU about it, so no IMU axis
is aligned with the anatomy.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from kinestream.conventions import SEGMENTS


@dataclass(frozen=True)
class Mount:
    """Fixed placement of one IMU on its segment.

    Attributes:
        offset_m: (3,) IMU position in the anatomical segment frame, m.
        R: (3, 3) rotation IMU frame -> segment frame (columns: IMU axes in segment coordinates).
    """

    offset_m: np.ndarray
    R: np.ndarray


@dataclass(frozen=True)
class Subject:
    """Anthropometry and sensor placement of one simulated subject.

    Attributes:
        seed: the subject seed it was drawn from.
        height_m: standing height, m.
        thigh_m: hip centre to knee centre, m.
        shank_m: knee centre to ankle centre, m.
        hip_half_m: half the distance between the hip centres, m.
        ankle_height_m: ankle centre height above the floor in neutral stance, m.
        pelvic_tilt_rad: static anterior pelvic tilt (positive = anterior), rad; the pelvis IMU
            cannot see it, it only shows as hip flexion in the truth.
        mounts: segment name -> :class:`Mount`.
    """

    seed: int
    height_m: float
    thigh_m: float
    shank_m: float
    hip_half_m: float
    ankle_height_m: float
    pelvic_tilt_rad: float
    mounts: dict[str, Mount]

    def joint_offset(self, segment: str) -> np.ndarray:
        """Origin of ``segment`` in its parent's frame, m (pelvis: zeros)."""
        if segment == "pelvis":
            return np.zeros(3)
        side = segment[-1]
        if segment.startswith("thigh"):
            return np.array([self.hip_half_m if side == "r" else -self.hip_half_m, 0.0, 0.0])
        if segment.startswith("shank"):
            return np.array([0.0, 0.0, -self.thigh_m])
        return np.array([0.0, 0.0, -self.shank_m])

    def as_dict(self) -> dict:
        """JSON-ready description (lengths in m, tilt in degrees, mounts as offset + R)."""
        return {
            "subject_seed": self.seed,
            "height": self.height_m,
            "thigh": self.thigh_m,
            "shank": self.shank_m,
            "hip_half": self.hip_half_m,
            "ankle_height": self.ankle_height_m,
            "pelvic_tilt_deg": float(np.degrees(self.pelvic_tilt_rad)),
            "mounts": {
                seg: {"offset": m.offset_m.tolist(), "R": m.R.tolist()} for seg, m in self.mounts.items()
            },
        }


def _unit(v: np.ndarray) -> np.ndarray:
    return v / np.linalg.norm(v)


def _frame_about_normal(normal: np.ndarray, spin_rad: float) -> np.ndarray:
    """IMU->segment rotation whose z axis is ``normal``, spun by ``spin_rad`` about it."""
    z = _unit(normal)
    helper = np.array([0.0, 0.0, 1.0]) if abs(z[2]) < 0.9 else np.array([0.0, 1.0, 0.0])
    x0 = _unit(np.cross(helper, z))
    y0 = np.cross(z, x0)
    x = np.cos(spin_rad) * x0 + np.sin(spin_rad) * y0
    y = np.cross(z, x)
    return np.column_stack([x, y, z])


def _tilted(normal: np.ndarray, rng: np.random.Generator, max_tilt_rad: float) -> np.ndarray:
    """``normal`` tilted by a random angle up to ``max_tilt_rad`` in a random direction."""
    n = _unit(normal)
    helper = np.array([1.0, 0.0, 0.0]) if abs(n[0]) < 0.9 else np.array([0.0, 1.0, 0.0])
    u = _unit(np.cross(n, helper))
    w = np.cross(n, u)
    phi = rng.uniform(0, 2 * np.pi)
    tilt = rng.uniform(0, max_tilt_rad)
    return _unit(np.cos(tilt) * n + np.sin(tilt) * (np.cos(phi) * u + np.sin(phi) * w))


def random_subject(subject_seed: int, mounting_seed: int | None = None) -> Subject:
    """Draw a plausible adult and seven IMU mountings, deterministic per ``subject_seed``.

    Thigh and shank IMUs sit anywhere from lateral to anterior on the segment (a random angle
    around the limb), the pelvis IMU on the sacrum, the foot IMU on the dorsum; each is spun by a
    uniform random angle about its skin normal and the normal is tilted by up to 12 degrees.

    ``mounting_seed`` re-draws only the mountings (same anthropometry): the same subject putting
    the sensors on again another day. None keeps the mountings drawn with ``subject_seed``.
    """
    rng = np.random.default_rng(np.random.SeedSequence([int(subject_seed), 0x5B1EC7]))
    height = rng.uniform(1.55, 1.95)
    thigh = 0.245 * height * rng.uniform(0.95, 1.05)
    shank = 0.246 * height * rng.uniform(0.95, 1.05)
    hip_half = rng.uniform(0.075, 0.095) * height / 1.75
    ankle_height = 0.039 * height * rng.uniform(0.95, 1.05)
    tilt = np.radians(rng.uniform(2.0, 14.0))
    if mounting_seed is not None:
        rng = np.random.default_rng(np.random.SeedSequence([int(mounting_seed), 0x5B1EC7, 0xD0]))
    mounts = _draw_mounts(rng, thigh, shank)
    return Subject(int(subject_seed), height, thigh, shank, hip_half, ankle_height, tilt, mounts)


def _draw_mounts(rng: np.random.Generator, thigh: float, shank: float) -> dict[str, Mount]:
    """The seven mountings (see :func:`random_subject`), segment lengths in m."""
    max_tilt = np.radians(12.0)
    mounts: dict[str, Mount] = {}
    # Pelvis: sacrum, behind and a little above the hip-centre line, normal pointing posterior.
    normal = _tilted(np.array([0.0, -1.0, 0.25]), rng, max_tilt)
    offset = np.array([rng.uniform(-0.02, 0.02), -rng.uniform(0.08, 0.11), rng.uniform(0.03, 0.09)])
    mounts["pelvis"] = Mount(offset, _frame_about_normal(normal, rng.uniform(0, 2 * np.pi)))
    for side in ("r", "l"):
        lateral = 1.0 if side == "r" else -1.0
        for seg, length, radius, frac in (
            ("thigh", thigh, (0.06, 0.085), (0.3, 0.6)),
            ("shank", shank, (0.04, 0.055), (0.25, 0.5)),
        ):
            around = rng.uniform(0.0, np.pi / 2)  # 0 = lateral, pi/2 = anterior
            radial = np.array([lateral * np.cos(around), np.sin(around), 0.0])
            normal = _tilted(radial, rng, max_tilt)
            offset = rng.uniform(*radius) * radial + np.array([0.0, 0.0, -rng.uniform(*frac) * length])
            mounts[f"{seg}_{side}"] = Mount(offset, _frame_about_normal(normal, rng.uniform(0, 2 * np.pi)))
        # Foot: dorsum, in front of and below the ankle centre; normal up and tilted toward the toes.
        normal = _tilted(np.array([0.0, rng.uniform(0.25, 0.5), 1.0]), rng, np.radians(6.0))
        offset = np.array([rng.uniform(-0.02, 0.02), rng.uniform(0.04, 0.08), -rng.uniform(0.02, 0.04)])
        mounts[f"foot_{side}"] = Mount(offset, _frame_about_normal(normal, rng.uniform(0, 2 * np.pi)))
    return {seg: mounts[seg] for seg in SEGMENTS}
