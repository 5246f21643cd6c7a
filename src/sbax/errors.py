"""Errors that sbax raises for bad input, as opposed to misuse of the API."""

from __future__ import annotations


class SbaxInputError(Exception):
    """A problem with user-supplied data: one line naming the file, the place and what is wrong.

    ``line`` is 1-based; ``offset`` is a byte offset for binary formats. The command line
    prints ``str(error)`` and exits with status 2.

    >>> str(SbaxInputError("scene.txt", "expected 4 numbers", line=12))
    'scene.txt:12: expected 4 numbers'
    """

    def __init__(self, path: str, message: str, *, line: int | None = None, offset: int | None = None):
        self.path = str(path)
        self.message = message
        self.line = line
        self.offset = offset
        if line is not None:
            where = f"{self.path}:{line}"
        elif offset is not None:
            where = f"{self.path}: byte {offset}"
        else:
            where = self.path
        super().__init__(f"{where}: {message}")


class ExecutionError(RuntimeError):
    """The executor could not run the work: Ray workers that did not start or died, a task past
    its time limit, a cluster that cannot be reached. One line that says what happened and which
    option bounds it; the command line prints it and exits with status 1."""
