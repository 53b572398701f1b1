"""The one exception type for bad input.

Everything a user can get wrong (a calibration file, a model, a setting) raises
`RectonnxError` with a message that names the file, field or node concerned. The CLI turns
it into one line and exit code 2; anything else is a bug and keeps its traceback.
"""


class RectonnxError(ValueError):
    """Bad input: the message says what is wrong, where, and (when known) what to do."""


class CameraIndexError(RectonnxError):
    """A camera index past the cameras a calibration file holds (`--camera all` reads
    cameras until this)."""
