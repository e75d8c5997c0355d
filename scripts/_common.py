"""Shared bits of the command-line scripts: import path, argument handling, reports."""

import argparse
import json
import os
import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
if str(ROOT) not in sys.path:
    sys.path.insert(0, str(ROOT))

# One BLAS thread before numpy loads: the engine's solves are small (see core/blas.py).
for _var in ("OPENBLAS_NUM_THREADS", "OMP_NUM_THREADS", "MKL_NUM_THREADS"):
    os.environ.setdefault(_var, "1")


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


def synthesis_option(text):
    """argparse ``type`` of ``--option NAME=VALUE``: a (name, value) pair checked by the synthesis options'
    rules (``core.synthesis.parse_synthesis_option``), so a bad one stops the script before any work."""
    from kinect_synth_addon.core.errors import KinectSynthError
    from kinect_synth_addon.core.synthesis import parse_synthesis_option

    try:
        return parse_synthesis_option(text)
    except KinectSynthError as e:
        raise argparse.ArgumentTypeError(str(e)) from None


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
    if not os.access(parent, os.W_OK | os.X_OK):
        return f"cannot be made: {parent} is not writable"
    return None


def clock_text(seconds: float) -> str:
    """A duration as a clock shows it: ``0:42``, ``12:05``, ``1:02:03``."""
    m, sec = divmod(int(round(max(seconds, 0.0))), 60)
    h, m = divmod(m, 60)
    return f"{h}:{m:02d}:{sec:02d}" if h else f"{m}:{sec:02d}"


def write_json(path, report) -> None:
    """Write a report as JSON (folders made as needed) and say where."""
    if not path:
        return
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_text(json.dumps(report, indent=1))
    print(f"wrote {path}")
