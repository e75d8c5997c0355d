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

from kinect_synth_addon.core.cli import arg_type, clock_text, output_problem, script_args  # noqa: E402

# what the scripts take from here: its own helpers, and the argument helpers of core.cli re-exported
__all__ = ["ROOT", "arg_type", "clock_text", "output_problem", "script_args", "synthesis_option", "write_json"]


def synthesis_option(text):
    """argparse ``type`` of ``--option NAME=VALUE``: a (name, value) pair checked by the synthesis options'
    rules (``core.synthesis.parse_synthesis_option``), so a bad one stops the script before any work."""
    from kinect_synth_addon.core.errors import KinectSynthError
    from kinect_synth_addon.core.synthesis import parse_synthesis_option

    try:
        return parse_synthesis_option(text)
    except KinectSynthError as e:
        raise argparse.ArgumentTypeError(str(e)) from None


def write_json(path, report) -> None:
    """Write a report as JSON (folders made as needed) and say where."""
    if not path:
        return
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_text(json.dumps(report, indent=1))
    print(f"wrote {path}")
