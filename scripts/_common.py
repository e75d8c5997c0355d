"""Shared bits of the command-line scripts: import path, argument handling, reports."""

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


def write_json(path, report) -> None:
    """Write a report as JSON (folders made as needed) and say where."""
    if not path:
        return
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_text(json.dumps(report, indent=1))
    print(f"wrote {path}")
