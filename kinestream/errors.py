"""User-facing errors: each message says what went wrong, where, and what to do.

The CLI turns any :class:`KinestreamError` into one line on stderr and a non-zero exit code,
without a traceback. Library code raises the most specific subclass.
"""


class KinestreamError(Exception):
    """Base class of errors that are reported to the user as one line."""

    exit_code = 2


class ConfigError(KinestreamError):
    """The box configuration is invalid (names the key and the fix)."""


class RecordingError(KinestreamError):
    """A recording or capture file cannot be read (names the file and the problem)."""


class CalibrationError(KinestreamError):
    """A calibration file is unusable, or a calibration did not converge / was not excited."""

    exit_code = 3


class DeviceError(KinestreamError):
    """A serial device did not answer or answered wrongly (names the port)."""
