"""Benchmark the Blender layer (bpy module or ``blender --background --python ... --``).

    python scripts/bench_bake.py [--frames 1000 10000 50000] [--insert-max 10000] [--recording REC] [--db SRC ...]
                                 [--sections 1 2 3 4] [--rigify-frames 150] [--rigify-runs 3]

Prints:
1. seconds to bake N frames (119 curves, every DOF on every frame) into an Action with the
   bulk path (``keyframe_points.add`` + ``foreach_set``) and with ``keyframe_insert`` in the
   same run (up to ``--insert-max`` frames: it is slow), and the speed-up;
2. main-thread milliseconds per applied live frame (``LiveSession.tick``: take the newest
   pose, convert it, set the armature's pose);
3. batch bake of a recording end to end (load, synthesis, bake) against its duration, at
   ``--quality final`` and ``draft``, and final on one core (``parallel`` off: the backward pass
   after the forward one, not beside it in a second process) as the baseline for what the second
   core saves;
4. frames per second baking a take onto a generated Rigify rig's FK controls (bpy's Rigify add-on, the human
   metarig generated), median of ``--rigify-runs`` runs: solved on the stripped copy of the rig (the default)
   and on the real rig (``proxy=False``, the approach before the copy), with the solve's error for each and
   a plain-bones bake of the same take onto the same rig for scale.

Poses are a real clip's (CMU 35_01, tiled to N frames).  Figures only: no pass/fail.
"""

from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent))  # scripts/ (blender -P does not add it)
from _common import script_args  # noqa: E402  (sets the import path)


def main(argv=None) -> int:
    argv = script_args(argv)
    ap = argparse.ArgumentParser(prog="bench_bake.py", description="Benchmark baking and the live consumer")
    ap.add_argument("--frames", type=int, nargs="+", default=[1000, 10000, 50000],
                    help="section 1: take lengths (frames) keyed in bulk")
    ap.add_argument("--insert-max", type=int, default=10000,
                    help="largest N also timed with keyframe_insert (10k takes minutes: it grows quadratically)")
    ap.add_argument("--live-frames", type=int, default=2000, help="section 2: live frames applied on the main thread")
    ap.add_argument("--recording", type=Path, default=None,
                    help="recording for the end-to-end batch figure (default: UTKinect s01_e01 from the data folder)")
    ap.add_argument("--db", type=Path, nargs="+", default=None, help="database sources (default: data folder mocap)")
    ap.add_argument("--method", choices=("local", "lwr", "nn"), default="local", help="section 3: synthesis method")
    ap.add_argument("--sections", type=int, nargs="+", choices=(1, 2, 3, 4), default=[1, 2, 3, 4],
                    help="which figures: 1 bulk keys against keyframe_insert, 2 the live main thread per frame, "
                         "3 a batch bake end to end (Final, Draft, one core), 4 onto a Rigify rig's controls")
    ap.add_argument("--rigify-frames", type=int, default=150, help="frames of the take baked onto the Rigify rig")
    ap.add_argument("--rigify-runs", type=int, default=3, help="runs per Rigify figure (the median is printed)")
    args = ap.parse_args(argv)

    import bpy

    from kinect_synth_addon.blender import bake, live, pipeline
    from kinect_synth_addon.blender.rig import bind_armature, build_rig
    from kinect_synth_addon.core.motion import load_motion
    from kinect_synth_addon.core.paths import data_dir

    data = data_dir(required=True)
    clip = load_motion(data / "mocap" / "cmu" / "asfamc" / "35_01.amc")
    print(f"Blender {bpy.app.version_string}, poses from {clip.source or '35_01.amc'} ({len(clip)} frames, tiled)")

    if 1 in args.sections:
        bench_bulk(args, bpy, bake, bind_armature, build_rig, clip)
    if 2 in args.sections:
        bench_live(args, bpy, live, build_rig, clip)
    if 3 in args.sections:
        bench_batch(args, bpy, bake, pipeline, build_rig, data)
    if 4 in args.sections:
        bench_rigify(args, bpy, clip)
    return 0


def bench_bulk(args, bpy, bake, bind_armature, build_rig, clip):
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



def bench_live(args, bpy, live, build_rig, clip):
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



def bench_batch(args, bpy, bake, pipeline, build_rig, data):
    print("\n3. batch bake of a recording end to end (load + synthesis + bake)")
    rec = args.recording or (data / "kinect" / "utkinect" / "joints_s01_e01.txt")
    t0 = time.perf_counter()
    db = pipeline.load_database(args.db)
    t_db = time.perf_counter() - t0
    bpy.ops.wm.read_factory_settings(use_empty=True)
    obj = build_rig(bpy.context, with_body=False)
    from kinect_synth_addon.core import synthesis

    totals = {}
    one_core = "final, one core"
    fork_context = synthesis._fork_context
    for quality in ("final", "draft", one_core):  # the batch bake's --quality, in the same process
        # one core: no work beside this process (the passes, halves, calibration frames, refit)
        synthesis._fork_context = (lambda: None) if quality == one_core else fork_context
        t0 = time.perf_counter()
        try:
            motion = pipeline.take_from_file(rec, db=db, method=args.method,
                                             quality="final" if quality == one_core else quality)
        finally:
            synthesis._fork_context = fork_context
        t_syn = time.perf_counter() - t0
        t0 = time.perf_counter()
        bake.bake_motion(obj, motion, f"batch_{quality.replace(', ', '_')}", 1, fps=30.0)
        t_bake = time.perf_counter() - t0
        dur = motion.duration
        total = totals[quality] = t_syn + t_bake
        if quality == "final":
            print(f"   {rec.name}: {len(motion)} frames = {dur:.1f} s of motion at {motion.fps:g} fps; database "
                  f"({db.summary()}) ready in {t_db:.1f} s")
        print(f"   {quality}: load+synthesis ({args.method}) {t_syn:.2f} s + bake {t_bake:.3f} s = {total:.2f} s: "
              f"{dur / total:.1f}x faster than real time")
    print(f"   draft / final time: {totals['draft'] / totals['final']:.2f}; final / final on one core: "
          f"{totals['final'] / totals[one_core]:.2f}")


def bench_rigify(args, bpy, clip):
    import addon_utils

    from kinect_synth_addon.blender.bake import action_fcurves
    from kinect_synth_addon.blender.retarget_bake import bake_retargeted, bake_rigify_controls

    print(f"\n4. bake onto a generated Rigify rig's FK controls ({args.rigify_frames} frames of "
          f"{clip.name or '35_01'}, median of {args.rigify_runs} runs)")
    bpy.ops.wm.read_factory_settings(use_empty=True)
    addon_utils.enable("rigify", default_set=True)
    if "rigify" not in bpy.context.preferences.addons:
        print("   skipped: bpy's Rigify add-on cannot be enabled here")
        return
    bpy.ops.object.armature_human_metarig_add()
    bpy.ops.pose.rigify_generate()
    rig = bpy.data.objects["rig"]
    take = clip.slice(0, min(args.rigify_frames, len(clip)))
    n = len(take)

    def run(bake):
        times, out = [], None
        for k in range(args.rigify_runs):
            t0 = time.perf_counter()
            out = bake(k)
            times.append(time.perf_counter() - t0)
        return float(np.median(times)), out

    def controls(proxy):
        def bake(k):
            report = {}
            res = bake_rigify_controls(rig, take, f"rigify_{proxy}_{k}", report=report, proxy=proxy)
            keys = {(fc.data_path, fc.array_index): np.array([p.co[1] for p in fc.keyframe_points])
                    for fc in action_fcurves(res.action, rig)}
            return report, keys
        return bake

    t_proxy, (rep_proxy, keys_proxy) = run(controls(True))
    t_rig, (rep_rig, keys_rig) = run(controls(False))
    t_bones, _ = run(lambda k: bake_retargeted(rig, take, f"bones_{k}", onto="bones"))
    print(f"   {len(rig.data.bones)} bones; the stripped copy has {rep_proxy['proxy_bones']} "
          f"(proxy vs rig on the checked frames: {rep_proxy['proxy_mismatch']:.1e} m)")
    print(f"{'solve':>24} {'s':>7} {'frames/s':>9} {'ms/frame':>9} {'worst ORG pos mm':>17} {'rot deg':>8}")
    for what, t, rep in (("controls, stripped copy", t_proxy, rep_proxy), ("controls, real rig", t_rig, rep_rig),
                         ("plain bones (no solve)", t_bones, None)):
        err = f"{rep['position_error'] * 1000:17.3f} {rep['rotation_error_deg']:8.4f}" if rep else f"{'-':>17} {'-':>8}"
        print(f"{what:>24} {t:7.2f} {n / t:9.1f} {t / n * 1000:9.2f} {err}")
    diff = max(float(np.abs(keys_proxy[k] - keys_rig[k]).max()) for k in keys_rig)
    print(f"   stripped copy {t_rig / t_proxy:.1f}x faster than solving on the real rig "
          f"({t_proxy / t_bones:.1f}x a plain-bones bake); keys differ by at most {diff:.1e}")


if __name__ == "__main__":
    sys.exit(main())
