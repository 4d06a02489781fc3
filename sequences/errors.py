"""The one error type for bad input data: it always names the file or frame and what was expected."""

from __future__ import annotations

from pathlib import Path


class DataError(ValueError):
    """Input data that cannot be used: a missing, truncated or malformed file, or a request it cannot serve.

    The message names the file (or log and frame) and what was expected, so that a user can find and
    fix the offending input without a debugger.
    """

    def __init__(self, where: str | Path, problem: str) -> None:
        self.where = str(where)
        self.problem = problem
        super().__init__(f"{self.where}: {problem}")

    def __reduce__(self):  # pickled as its two fields (a Ray worker's error reaches the driver whole)
        return type(self), (self.where, self.problem)
