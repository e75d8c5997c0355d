"""The one error type the core raises for anything a user can fix.

The Blender layer catches :class:`KinectSynthError` and reports it in the UI;
scripts print it and exit non-zero.  Nothing user-facing should surface as a
traceback from deep inside numpy.
"""

from __future__ import annotations

import os


class KinectSynthError(Exception):
    """A problem with input, settings or data that the user can act on."""


class MotionFileError(KinectSynthError):
    """A motion or recording file that cannot be read.

    Carries the file, the 1-based line (when known) and what is wrong, and
    formats them as ``file:line: problem``.
    """

    def __init__(self, path, problem: str, line: int | None = None):
        self.path = os.fspath(path) if path is not None else None
        self.line = line
        self.problem = problem
        where = self.path or "<input>"
        if line is not None:
            where = f"{where}:{line}"
        super().__init__(f"{where}: {problem}")


class DataNotFoundError(KinectSynthError):
    """Required data (mocap, recordings) is not where the settings say."""
