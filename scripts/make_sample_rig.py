"""Write the sample rig: the engine's 87-DOF armature (29 joints, CMU names) with simple body shapes.

    python scripts/make_sample_rig.py [--output sample_rigs/kinect_synth_rig.blend] [--no-body]
    blender --background --factory-startup --python scripts/make_sample_rig.py -- [--output ...]

The same rig the panel's "Add Kinect Synth Rig" adds (``kinect_synth_addon.blender.rig.build_rig``).
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent))  # scripts/ (blender -P does not add it)
from _common import ROOT, script_args  # noqa: E402  (sets the import path)


def main(argv=None) -> int:
    argv = script_args(argv)
    ap = argparse.ArgumentParser(prog="make_sample_rig.py", description="Write the Kinect Synth sample rig .blend")
    ap.add_argument("--output", type=Path, default=ROOT / "sample_rigs" / "kinect_synth_rig.blend")
    ap.add_argument("--no-body", action="store_true", help="armature only, no body mesh")
    args = ap.parse_args(argv)

    import bpy

    from kinect_synth_addon.blender.rig import build_rig

    bpy.ops.wm.read_factory_settings(use_empty=True)
    obj = build_rig(bpy.context, with_body=not args.no_body)
    args.output.parent.mkdir(parents=True, exist_ok=True)
    bpy.ops.wm.save_as_mainfile(filepath=str(args.output.resolve()), compress=True)
    print(f"wrote {args.output} ({args.output.stat().st_size / 1024:.0f} KB): armature {obj.name!r}, "
          f"{len(obj.data.bones)} bones", flush=True)
    return 0


if __name__ == "__main__":
    sys.exit(main())
