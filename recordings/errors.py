"""Errors of the recordings room."""


class RecordingError(Exception):
    """A recording cannot be read or written; the message names the file and the problem."""
