"""kinestream: live hip, knee and ankle joint angles from seven body-worn IMUs.

Layers (data flows one way, through the plain records of :mod:`kinestream.records`):

``kinestream.drivers``   serial bytes -> timestamped :class:`~kinestream.records.ImuSample`
``kinestream.fusion``    samples -> per-IMU orientation estimates (filterpy error-state EKF)
``kinestream.estimator`` orientations + samples -> GTSAM body model -> joint angles
``kinestream``           configuration, pipeline, capture files, Zenoh I/O, CLI, evaluation
"""

__version__ = "0.1.0"
