"""Command-line helpers shared by the scripts in ``scripts/`` and the extension's own batch bake
(:mod:`..blender.batch`, which an installed extension runs without the scripts): the arguments after
``--``, argparse types from the checks' rules, whether an output can be written, and durations.

Standard library only.
"""

from __future__ import annotations

import argparse
import os
import sys
from pathlib import Path


def script_args(argv=None):
    """A script's arguments: ``argv`` when a caller gives them (a list, as it is), else the command
    line's, those after ``--`` when Blender runs the script (``blender -b -P x.py -- ...``) or after
    the script's name."""
    if argv is not None:
        return list(argv)
    argv = sys.argv
    return argv[argv.index("--") + 1:] if "--" in argv else argv[1:]


def arg_type(rule):
    """An argparse ``type`` for a value checked by ``rule`` (a :mod:`kinect_synth_addon.core.checks` rule):
    a bad one is a usage error naming the argument and what it must be (exit 2, before any work)."""

    def convert(text):
        value = rule.parse(text)
        if value is None:
            raise argparse.ArgumentTypeError(f"{text!r} is not {rule.wants}")
        return value

    return convert


def output_problem(path, folder: bool = False):
    """Why ``path`` (a file to write, or with ``folder`` a folder to write in, made as needed) cannot be
    written, or None: checked before the work whose result it is to hold.  The text follows the path:
    ``--json out/r.json: cannot be made: out is a file, not a folder``."""
    path = Path(path).expanduser()
    if path.is_dir() and not folder:
        return "a folder, not a file"
    if path.exists() and not path.is_dir() and folder:
        return "a file, not a folder"
    if path.exists() and not os.access(path, os.W_OK):
        return "not writable"
    parent = path if folder else path.parent
    while not parent.exists() and parent != parent.parent:  # the nearest folder that is there
        parent = parent.parent
    if not parent.is_dir():
        return f"cannot be made: {parent} is a file, not a folder"
    if not os.access(parent, os.W_OK | os.X_OK) or not _can_create_in(parent):
        return f"cannot be made: {parent} is not writable"
    return None


def _can_create_in(folder: Path) -> bool:
    """Whether a file can be made in ``folder``, tried (and removed at once): ``os.access`` answers yes to root
    for any folder, /proc and other special file systems included, where writing then fails."""
    import tempfile

    try:
        fd, name = tempfile.mkstemp(prefix=".kinect-synth-write-check-", dir=folder)
    except OSError:
        return False
    os.close(fd)
    try:
        os.unlink(name)
    except OSError:
        pass
    return True


def clock_text(seconds: float) -> str:
    """A duration as a clock shows it: ``0:42``, ``12:05``, ``1:02:03``."""
    m, sec = divmod(int(round(max(seconds, 0.0))), 60)
    h, m = divmod(m, 60)
    return f"{h}:{m:02d}:{sec:02d}" if h else f"{m}:{sec:02d}"
