"""Errors of the file readers, writers and recordings."""

from __future__ import annotations


class ReaderError(ValueError):
    """A file cannot be read as marker data: missing, empty, truncated or nonsensical.

    The message names the file and the problem so the user can act on it.
    """


class RecordingError(ReaderError):
    """A recording file is malformed or not a bonestream recording."""


class SeveralStagesError(RecordingError):
    """A recording holds markers of more than one stage and no stage was named: the caller
    names one (``replay --stage``, ``convert --stage``)."""
