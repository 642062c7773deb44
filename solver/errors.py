"""Errors raised by the solver.

Two families: the caller gave us something unusable (:class:`BadInputError` and its
children), or the data is valid but does not determine what was asked
(:class:`NotIdentifiableError`, :class:`TooFewFramesError`). Messages say what was
expected, what came, and what to do, because they end up in front of a stage operator.
"""

from __future__ import annotations


class SolverError(Exception):
    """Base class of every error the solver raises on purpose."""


class BadInputError(SolverError, ValueError):
    """The input arrays or settings are malformed (shape, dtype, NaN/inf, units)."""


class SkeletonFileError(BadInputError):
    """A skeleton document is from another format/version or is internally inconsistent."""


class TooFewFramesError(SolverError):
    """Not enough usable frames (or markers) to estimate what was asked."""


class NotIdentifiableError(SolverError):
    """The motion does not determine the result (for example a subject standing still).

    ``which`` names the joints or bodies concerned so the operator can act on it.
    """

    def __init__(self, message: str, which: tuple[str, ...] = ()) -> None:
        super().__init__(message)
        self.which = which
