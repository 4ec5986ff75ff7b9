"""Simulator: synthetic subjects, motions and IMU streams with ground truth.

In memory: :func:`simulate` returns a :class:`SimResult` (seven IMU streams on the pelvis clock
plus the truth: joint angles, IMU and segment orientations, joint centres, IMU->joint vectors,
hinge axes, biases). On disk: :func:`write_recording` writes the reference-recording layout
(``recording.kcap``, ``truth.csv``, ``meta.json``, ``truth_imu.npz``); :func:`read_truth` reads
the ``.npz`` back; :func:`to_recording` gives the samples as a :class:`kinestream.sources.Recording`.
"""

from kinestream.sim.recording import read_truth, to_recording, write_recording
from kinestream.sim.sensor import SensorSpec
from kinestream.sim.simulator import PROTOCOLS, SegmentData, SimResult, SimulationError, Truth, simulate
from kinestream.sim.subject import Mount, Subject, random_subject
from kinestream.sim.wire import FaultSpec, FaultSpecError

__all__ = [
    "PROTOCOLS", "FaultSpec", "FaultSpecError", "Mount", "SegmentData", "SensorSpec", "SimResult",
    "SimulationError", "Subject", "Truth", "random_subject", "read_truth", "simulate", "to_recording",
    "write_recording",
]
