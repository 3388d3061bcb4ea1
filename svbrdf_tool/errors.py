"""Errors a user can cause.

Every problem that bad input can cause is raised as :class:`SvbrdfError` (or a
subclass): one line that names the file and the problem.  The CLI prints
``error: <message>`` and exits with status 2; library callers catch the class.
"""

from __future__ import annotations

import os


class SvbrdfError(Exception):
    """A user-facing error: ``path`` (if any) and a one-line ``problem``."""

    def __init__(self, problem: str, path: str | os.PathLike | None = None):
        self.problem = " ".join(str(problem).split())  # keep it on one line
        self.path = None if path is None else os.fspath(path)
        super().__init__(self.problem if self.path is None else f"{_shown(self.path)}: {self.problem}")


def _shown(path) -> str:
    """``path`` for a one-line message: characters that are not printable (a newline in a file name a manifest
    gives, a lone surrogate) escaped as Python writes them."""
    path = os.fsdecode(path) if isinstance(path, bytes) else str(path)
    return "".join(c if c.isprintable() else repr(c)[1:-1] for c in path)


class InputError(SvbrdfError):
    """Malformed, inconsistent or unreadable input files."""


class MismatchError(SvbrdfError):
    """Inputs that are valid alone but do not belong together (device, patterns, model)."""


class OutputError(SvbrdfError):
    """The output location cannot be written."""
