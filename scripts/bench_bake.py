"""Benchmark the Blender layer (bpy module or ``blender --background --python ... --``).

    python scripts/bench_bake.py [--frames 1000 10000 50000] [--insert-max 10000] [--recording REC] [--db SRC ...]

Prints:
1. seconds to bake N frames (119 curves, every DOF on every frame) into an Action with the
   bulk path (``keyframe_points.add`` + ``foreach_set``) and with ``keyframe_insert`` in the
   same run (up to ``--insert-max`` frames: it is slow), and the speed-up;
2. main-thread milliseconds per applied live frame (``LiveSession.tick``: take the newest
   pose, convert it, set the armature's pose);
3. batch bake of a recording end to end (load, synthesis, bake) against its duration.

Poses are a real clip's (CMU 35_01, tiled to N frames).  Figures only: no pass/fail.
"""

from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
if str(ROOT) not in sys.path:
    sys.path.insert(0, str(ROOT))


def main(argv=None) -> int:
    if argv is None:
        argv = sys.argv[sys.argv.index("--") + 1:] if "--" in sys.argv else sys.argv[1:]
    ap = argparse.ArgumentParser(description="Benchmark baking and the live consumer")
    ap.add_argument("--frames", type=int, nargs="+", default=[1000, 10000, 50000])
    ap.add_argument("--insert-max", type=int, default=10000,
                    help="largest N also timed with keyframe_insert (10k takes minutes: it grows quadratically)")
    ap.add_argument("--live-frames", type=int, default=2000)
    ap.add_argument("--recording", type=Path, default=None,
                    help="recording for the end-to-end batch figure (default: UTKinect s01_e01 from the data folder)")
    ap.add_argument("--db", type=Path, nargs="+", default=None, help="database sources (default: data folder mocap)")
    ap.add_argument("--method", default="local")
    args = ap.parse_args(argv)

    import bpy

    from kinect_synth_addon.blender import bake, live, pipeline
    from kinect_synth_addon.blender.rig import bind_armature, build_rig
    from kinect_synth_addon.core.motion import load_motion
    from kinect_synth_addon.core.paths import data_dir

    data = data_dir(required=True)
    clip = load_motion(data / "mocap" / "cmu" / "asfamc" / "35_01.amc")
    print(f"Blender {bpy.app.version_string}, poses from {clip.source or '35_01.amc'} ({len(clip)} frames, tiled)")

    print("\n1. bake N frames x 119 curves into a new Action")
    print(f"{'frames':>8} {'bulk s':>8} {'insert s':>9} {'speed-up':>9}")
    for n in args.frames:
        bpy.ops.wm.read_factory_settings(use_empty=True)
        obj = build_rig(bpy.context, with_body=False)
        binding = bind_armature(obj)
        reps = int(np.ceil(n / len(clip)))
        root = np.tile(clip.root_pos, (reps, 1))[:n]
        rv = np.tile(clip.rotvecs, (reps, 1, 1))[:n]
        t0 = time.perf_counter()
        bake.bake_poses(obj, root, rv, f"bulk_{n}", binding=binding)
        t_bulk = time.perf_counter() - t0
        t_ins = None
        if n <= args.insert_max:
            obj2 = build_rig(bpy.context, name="InsertRig", with_body=False)
            t0 = time.perf_counter()
            bake.keyframe_insert_bake(obj2, binding, root, rv, f"insert_{n}")
            t_ins = time.perf_counter() - t0
        ins = f"{t_ins:9.2f}" if t_ins is not None else f"{'-':>9}"
        sp = f"{t_ins / t_bulk:8.0f}x" if t_ins is not None else f"{'-':>9}"
        print(f"{n:8d} {t_bulk:8.3f} {ins} {sp}", flush=True)

    print("\n2. main-thread time per applied live frame (LiveSession.tick with a new pose waiting)")
    bpy.ops.wm.read_factory_settings(use_empty=True)
    obj = build_rig(bpy.context)

    class _Idle:  # a source that never delivers: the bench feeds the mailbox itself
        name, finished = "bench", False

        def open(self):
            pass

        def read_latest(self):
            return None

        def close(self):
            pass

    session = live.LiveSession(_Idle(), None, obj.name, record=False)
    session.running = True
    session._thread = type("T", (), {"is_alive": staticmethod(lambda: True)})()
    times = []
    for i in range(args.live_frames):
        k = i % len(clip)
        session._mailbox = live.LivePose(i / 30.0, time.perf_counter(), clip.root_pos[k], clip.rotvecs[k], 20)
        t0 = time.perf_counter()
        session.tick()
        times.append((time.perf_counter() - t0) * 1000.0)
    t = np.array(times)
    print(f"   {len(t)} frames: mean {t.mean():.3f} ms, median {np.median(t):.3f} ms, p95 {np.percentile(t, 95):.3f} ms, "
          f"max {t.max():.3f} ms")

    print("\n3. batch bake of a recording end to end (load + synthesis + bake)")
    rec = args.recording or (data / "kinect" / "utkinect" / "joints_s01_e01.txt")
    t0 = time.perf_counter()
    db = pipeline.load_database(args.db)
    t_db = time.perf_counter() - t0
    bpy.ops.wm.read_factory_settings(use_empty=True)
    obj = build_rig(bpy.context, with_body=False)
    t0 = time.perf_counter()
    motion = pipeline.take_from_file(rec, db=db, method=args.method)
    t_syn = time.perf_counter() - t0
    t0 = time.perf_counter()
    bake.bake_motion(obj, motion, "batch", 1, fps=30.0)
    t_bake = time.perf_counter() - t0
    dur = motion.duration
    total = t_syn + t_bake
    print(f"   {rec.name}: {len(motion)} frames = {dur:.1f} s of motion at {motion.fps:g} fps; database "
          f"({db.summary()}) ready in {t_db:.1f} s")
    print(f"   load+synthesis ({args.method}) {t_syn:.2f} s + bake {t_bake:.3f} s = {total:.2f} s: "
          f"{dur / total:.1f}x faster than real time")
    return 0


if __name__ == "__main__":
    sys.exit(main())
