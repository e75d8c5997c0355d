"""Memory of the engine and the Blender layer (bpy module or ``blender --background --python ... --``).

    python scripts/bench_memory.py [--sections 1 2 3] [--live-minutes 5] [--bake-minutes 1 4 16]
                                   [--recording REC] [--db SRC ...]

Prints:
1. the default database in memory: the process's resident memory before and after it is loaded
   (from its cache, as Live and Bake load it), what its arrays hold, and the cache file's size;
2. a live take in Blender (``LiveSession``: the worker's calibrating, smoothed synthesis and the
   main-thread consumer on a real rig), recording and rehearsing: Python's traced memory
   (``tracemalloc``, which numpy reports to) sampled as the take goes, the growth per minute of
   take after calibration (a least-squares slope), projected to an hour, and what Stop's bake of
   the recorded take adds;
3. a batch bake (Final, as ``bash scripts/bake.sh`` does it: the recording, the database, synthesis
   and the keys on the sample rig) of takes of each ``--bake-minutes``, each in a fresh process: peak
   resident memory of the process and of the children it forks for the second core, and the peak's
   growth per minute of take.

The takes are a real recording (default: UTKinect s01_e01), played forwards then backwards over
and over to the length wanted (no jump at the seams).  Figures only: no pass/fail.
"""

from __future__ import annotations

import argparse
import json
import resource
import subprocess
import sys
import tempfile
import time
import tracemalloc
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent))  # scripts/ (blender -P does not add it)
from _common import ROOT, script_args  # noqa: E402  (sets the import path)

MB = 1024.0 * 1024.0


def rss_mb() -> float:
    """The process's resident memory now (Linux /proc; elsewhere its peak so far)."""
    try:
        with open("/proc/self/statm") as f:
            return int(f.read().split()[1]) * resource.getpagesize() / MB
    except OSError:
        return peak_mb()


def peak_mb(who=resource.RUSAGE_SELF) -> float:
    kb = resource.getrusage(who).ru_maxrss  # kilobytes on Linux, bytes on macOS
    return kb / (MB if sys.platform == "darwin" else 1024.0)


def array_mb(obj) -> float:
    """Bytes of the numpy arrays an object holds in its attributes (one level, and in lists/dicts of them)."""
    seen, total = set(), 0

    def add(v):
        nonlocal total
        if isinstance(v, np.ndarray):
            base = v if v.base is None else v.base
            if id(base) not in seen and isinstance(base, np.ndarray):
                seen.add(id(base))
                total += base.nbytes
        elif isinstance(v, (list, tuple)):
            for x in v:
                add(x)
        elif isinstance(v, dict):
            for x in v.values():
                add(x)

    for v in vars(obj).values():
        add(v)
    return total / MB


def ping_pong(seq, n: int):
    """A recording played forwards, then backwards, ... to ``n`` frames, on a steady 30 fps clock."""
    from kinect_synth_addon.core.signal import SkeletonSequence

    period = np.concatenate([np.arange(len(seq)), np.arange(len(seq) - 2, 0, -1)])
    idx = np.resize(period, n)
    return SkeletonSequence(np.arange(n) / 30.0, seq.positions[idx], seq.confidence[idx], seq.joint_names,
                            source=f"{seq.source} (ping-pong, {n} frames)", fps=30.0)


def main(argv=None) -> int:
    argv = script_args(argv)
    ap = argparse.ArgumentParser(prog="bench_memory.py", description="Memory of the database, Live and the batch bake")
    ap.add_argument("--sections", type=int, nargs="+", choices=(1, 2, 3), default=[1, 2, 3],
                    help="1 the database, 2 a live take (recording and rehearsing), 3 batch bakes by take length")
    ap.add_argument("--live-minutes", type=float, default=5.0, help="section 2: minutes of take (played at full speed)")
    ap.add_argument("--bake-minutes", type=float, nargs="+", default=[1.0, 4.0, 16.0],
                    help="section 3: take lengths (minutes), each baked in a fresh process")
    ap.add_argument("--recording", type=Path, default=None,
                    help="the take's recording (default: UTKinect s01_e01 from the data folder)")
    ap.add_argument("--db", type=Path, nargs="+", default=None, help="database sources (default: data folder mocap)")
    ap.add_argument("--child-bake", type=Path, default=None, help=argparse.SUPPRESS)  # section 3's worker
    args = ap.parse_args(argv)

    if args.child_bake is not None:
        return child_bake(args)

    from kinect_synth_addon.core.paths import data_dir

    data = data_dir(required=True)
    rec = args.recording or (data / "kinect" / "utkinect" / "joints_s01_e01.txt")
    if 1 in args.sections:
        bench_database(args)
    if 2 in args.sections:
        bench_live(args, rec)
    if 3 in args.sections:
        bench_bakes(args, rec)
    return 0


def bench_database(args):
    from kinect_synth_addon.blender import pipeline

    print("\n1. the default database in memory")
    before = rss_mb()
    t0 = time.perf_counter()
    db = pipeline.load_database(args.db)
    t = time.perf_counter() - t0
    after = rss_mb()
    cache = Path(db.meta.get("cache_path") or "")
    size = f"{cache.stat().st_size / MB:.0f} MB" if cache.is_file() else "none"
    print(f"   {db.summary()}: loaded in {t:.1f} s; resident {before:.0f} -> {after:.0f} MB (+{after - before:.0f}); "
          f"its arrays {array_mb(db):.0f} MB; cache file {size}")


def bench_live(args, rec):
    import bpy

    from kinect_synth_addon.blender import live, pipeline
    from kinect_synth_addon.blender.rig import build_rig
    from kinect_synth_addon.sources.base import RecordingSource

    n = int(round(args.live_minutes * 60 * 30))
    seq = ping_pong(pipeline.load_signal(rec), n)
    db = pipeline.load_database(args.db)
    print(f"\n2. a live take of {n} frames ({args.live_minutes:g} min at 30 fps, played at full speed) of {rec.name}: "
          f"traced Python memory (tracemalloc)")
    print(f"   {'take':>10} {'after ' + (f'{min(1800, n // 2) / 1800:g} min'):>12} {'at the end':>11} {'growth/min':>11} {'per hour':>9} "
          f"{'per frame':>10} {'Stop adds':>10} {'fps':>5}")
    for record in (True, False):
        bpy.ops.wm.read_factory_settings(use_empty=True)
        obj = build_rig(bpy.context, with_body=False)
        step = pipeline.make_live_step(db)
        src = RecordingSource(seq, realtime=False)
        tracemalloc.start()
        base = tracemalloc.get_traced_memory()[0]
        session = live.begin(live.LiveSession(src, step, obj.name, record=record, action_name="bench_live"),
                             use_timer=False)
        samples = []  # (frames produced, traced MB)
        t0 = time.perf_counter()
        while not session.source_done and not session.error:
            session.tick()
            samples.append((session.produced, (tracemalloc.get_traced_memory()[0] - base) / MB))
            time.sleep(0.02)
        secs = time.perf_counter() - t0
        before_stop = (tracemalloc.get_traced_memory()[0] - base) / MB
        tracemalloc.reset_peak()
        session.stop(bake=True)
        stop_peak = (tracemalloc.get_traced_memory()[1] - base) / MB - before_stop
        tracemalloc.stop()
        if session.error:
            print(f"   stopped on error: {session.error}")
            continue
        s = np.array(samples)
        settled = min(1800, n // 2)  # after the first minute (or half a shorter take): the calibration done
        later = s[s[:, 0] >= settled]
        slope = np.polyfit(later[:, 0], later[:, 1], 1)[0] if len(later) > 10 else float("nan")  # MB per frame
        first = later[0, 1] if len(later) else float("nan")
        print(f"   {'recording' if record else 'rehearsal':>10} {first:10.1f}MB {s[-1, 1]:9.1f}MB "
              f"{slope * 1800:9.2f}MB {slope * 108000:7.0f}MB {slope * MB / 1024:8.2f}kB "
              f"{stop_peak:8.1f}MB {session.produced / secs:5.0f}")


def bench_bakes(args, rec):
    print(f"\n3. batch bake (Final) of {rec.name} played to each length, in a fresh process each: peak resident memory")
    print(f"   {'take':>8} {'frames':>7} {'db loaded':>10} {'peak':>8} {'children':>9} {'time':>7}")
    rows = []
    with tempfile.TemporaryDirectory() as tmp:
        for minutes in args.bake_minutes:
            out = Path(tmp) / f"bake_{minutes:g}.json"
            cmd = [sys.executable, str(Path(__file__).resolve()), "--child-bake", str(out),
                   "--live-minutes", str(minutes), "--recording", str(rec)]
            if args.db:
                cmd += ["--db", *map(str, args.db)]
            done = subprocess.run(cmd, cwd=ROOT, capture_output=True, text=True)
            if done.returncode != 0 or not out.is_file():
                print(f"   {minutes:g} min: failed ({done.returncode}): {done.stderr.strip()[-400:]}")
                continue
            r = json.loads(out.read_text())
            rows.append((minutes, r))
            print(f"   {minutes:6g} m {r['frames']:7d} {r['db_mb']:8.0f}MB {r['peak_mb']:6.0f}MB "
                  f"{r['children_mb']:7.0f}MB {r['seconds']:6.1f}s", flush=True)
    if len(rows) >= 2:
        m = np.array([x for x, _ in rows])
        peak = np.array([r["peak_mb"] for _, r in rows])
        slope = np.polyfit(m, peak, 1)[0]
        print(f"   peak growth: {slope:.1f} MB per minute of take ({slope * 60:.0f} MB per hour), "
              f"over the db-loaded process: {peak[-1] - rows[-1][1]['db_mb']:.0f} MB at {m[-1]:g} min")


def child_bake(args) -> int:
    """Section 3's worker: one take of --live-minutes, baked as the batch does, its memory as JSON."""
    import bpy

    from kinect_synth_addon.blender import bake, pipeline
    from kinect_synth_addon.blender.rig import build_rig
    from kinect_synth_addon.sources.ksynth_format import save_recording

    n = int(round(args.live_minutes * 60 * 30))
    db = pipeline.load_database(args.db)
    db_mb = rss_mb()
    with tempfile.TemporaryDirectory() as tmp:
        path = save_recording(ping_pong(pipeline.load_signal(args.recording), n), Path(tmp) / "take.csv")
        bpy.ops.wm.read_factory_settings(use_empty=True)
        obj = build_rig(bpy.context, with_body=False)
        t0 = time.perf_counter()
        motion = pipeline.take_from_file(path, db=db, quality="final")
        bake.bake_motion(obj, motion, "bench_memory", 1, fps=30.0)
        secs = time.perf_counter() - t0
    args.child_bake.write_text(json.dumps({"frames": len(motion), "db_mb": db_mb, "peak_mb": peak_mb(),
                                           "children_mb": peak_mb(resource.RUSAGE_CHILDREN), "seconds": secs}))
    return 0


if __name__ == "__main__":
    sys.exit(main())
