"""The project's errors: bad input or a failed write, never a bug.

Every command catches KpcnError alone (initialize.Command.run) and prints its one-line message, so
a programming error still shows its traceback.
"""

from __future__ import annotations

__all__ = ["KpcnError", "BufferFileError", "OutputError", "RecordsError", "TrainingError", "DivergedError",
           "WeightsError", "NonFiniteInputWarning"]


class KpcnError(Exception):
    """The base class of the project's errors: bad input or a failed write, never a bug.

    The message is one line that names the file or flag and what is wrong.
    """


class BufferFileError(KpcnError, ValueError):
    """A buffer file that cannot be used; the message names the file and what is wrong."""


class OutputError(KpcnError, OSError):
    """An output file could not be written; the message names it. Nothing partial is left."""


class RecordsError(KpcnError, ValueError):
    """TFRecords that cannot be used (missing, corrupted, made with other settings); names the file."""


class TrainingError(KpcnError, RuntimeError):
    """Training cannot go on (non-finite loss, a run folder of another architecture, ...)."""


class DivergedError(TrainingError):
    """The optimised loss or a gradient norm became non-finite at `step`: the run diverged (its last
    good checkpoint stands; nothing after it is saved)."""

    def __init__(self, message: str, step: int):
        super().__init__(message)
        self.step = step


class WeightsError(KpcnError, ValueError):
    """A weights file that cannot be loaded (missing, no config beside it, another architecture)."""


class NonFiniteInputWarning(UserWarning):
    """Non-finite values in a buffer file were replaced by 0."""
