"""Bake recordings to Actions in a .blend, without the UI: ``kinect_synth_addon/blender/batch.py`` from a
checkout (its docstring and ``--help`` say how; the installed extension runs it without this file).

    blender --background --factory-startup --python-exit-code 1 --python scripts/batch_bake.py -- \\
        --input REC [REC ...] --output OUT.blend [--db SRC ...] [--rig RIG.blend] [--action-name NAME]
    python scripts/batch_bake.py --input ... --output OUT.blend      # with the bpy module
"""

from __future__ import annotations

import importlib
import sys
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent))  # scripts/ (blender -P does not add it)
importlib.import_module("_common")  # sets the import path (and one BLAS thread)


def run(argv=None) -> int:
    try:
        importlib.import_module("scipy")  # the engine's; Blender itself ships only numpy
    except ImportError:
        print("batch_bake: error: scipy cannot be imported in this Python. In Blender, install the Kinect Synth "
              "extension first (it bundles scipy: README, 'Install in Blender'); or run `python "
              "scripts/batch_bake.py ...` with the bpy module (`bash scripts/setup.sh` makes ./.venv)", flush=True)
        return 1
    from kinect_synth_addon.blender.batch import run as batch_run

    return batch_run(argv)


if __name__ == "__main__":
    sys.exit(run())
