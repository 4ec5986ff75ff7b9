"""Importer for the qmt full-body example (``full_body_example_data.mat``): seven of its 16 IMUs.

The file holds ``t`` (s) and, per body segment, a struct with ``acc`` (m/s², specific force),
``gyr`` (rad/s) and ``quat``. The quat is another filter's *segment* orientation (z up): the sensor
orientation times a constant sensor-to-segment rotation (89-161° per IMU on the example file), so
it agrees with the gyro only after that rotation. It is ignored (orientations are our fusion's
job). All IMUs share one clock, so the output time base is ``t - t[0]``. Segment names map to ours as
``hip`` → pelvis, ``upper_leg_right`` → thigh_r, ``lower_leg_right`` → shank_r, ``foot_right`` →
foot_r (and left). :func:`open_qmt` gives a :class:`~kinestream.sources.Source`.
"""

from __future__ import annotations

import os
from pathlib import Path

import numpy as np

from kinestream.errors import RecordingError
from kinestream.sources import ArraySource, Recording, SegmentData

#: qmt segment name -> kinestream segment name.
QMT_SEGMENTS = {
    "hip": "pelvis",
    "upper_leg_right": "thigh_r",
    "upper_leg_left": "thigh_l",
    "lower_leg_right": "shank_r",
    "lower_leg_left": "shank_l",
    "foot_right": "foot_r",
    "foot_left": "foot_l",
}


def load_qmt(path: str | os.PathLike) -> Recording:
    """The seven lower-body IMUs of a qmt full-body ``.mat`` file as a :class:`Recording`.

    Raises:
        RecordingError: unreadable file or missing segment/field (names which).
    """
    import scipy.io as sio

    p = Path(path)
    try:
        m = sio.loadmat(p, squeeze_me=True, struct_as_record=False)
    except (OSError, ValueError, NotImplementedError, sio.matlab.MatReadError) as exc:
        raise RecordingError(f"{p}: cannot read as a MATLAB file ({exc})") from None
    if "t" not in m:
        raise RecordingError(f"{p}: no time vector 't'; expected the qmt full-body example layout")
    t = np.asarray(m["t"], float).reshape(-1)
    t = t - t[0]
    segments = {}
    for name, seg in QMT_SEGMENTS.items():
        st = m.get(name)
        try:
            acc = np.asarray(st.acc, float).reshape(-1, 3)
            gyr = np.asarray(st.gyr, float).reshape(-1, 3)
        except AttributeError:
            raise RecordingError(f"{p}: segment {name!r} with 'acc' and 'gyr' is missing") from None
        if len(acc) != len(t) or len(gyr) != len(t):
            raise RecordingError(f"{p}: {name}: {len(acc)} samples for {len(t)} time stamps")
        n = len(t)
        segments[seg] = SegmentData(t_s=t.copy(), acc_m_s2=acc, gyr_rad_s=gyr, flags=np.zeros(n, np.int64),
                                    seq=np.arange(n, dtype=np.int64), t_device_s=t.copy())
    stats = {seg: {"samples": len(t)} for seg in segments}
    return Recording(segments=segments, stats=stats, path=p, meta={"format": "qmt-mat"})


def open_qmt(path: str | os.PathLike) -> ArraySource:
    """A :class:`~kinestream.sources.Source` over :func:`load_qmt`."""
    return ArraySource(load_qmt(path))
