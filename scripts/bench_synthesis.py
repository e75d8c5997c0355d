#!/usr/bin/env python3
"""Per-frame cost of the local model against database size, with and without the neighbour graph.

Databases of 10k, 100k and 1M frames: the real database (CMU + HDM05 minus the
held-out actor) cut to size or replicated with small perturbations of its
poses (so the large ones are real motion, jittered).  For each size it prints
the build time of the features + k-d tree and of the neighbour graph, their
memory, and frames per second and latency percentiles (one thread) of
``local`` on the same held-out frames, graph on and off, plus ``nn`` as a
same-process baseline.

    python scripts/bench_synthesis.py                 # 10k, 100k, 1M
    python scripts/bench_synthesis.py --sizes 10000,100000 --json out/bench.json
"""

import argparse
import resource
import sys
import time

from _common import script_args, write_json

import numpy as np

from kinect_synth_addon.core.control import control_signal_from_motion
from kinect_synth_addon.core.database import MotionDatabase
from kinect_synth_addon.core.evaluation import split_holdout
from kinect_synth_addon.core.graph import NeighbourGraph
from kinect_synth_addon.core.motion import load_motion
from kinect_synth_addon.core.paths import data_dir
from kinect_synth_addon.core.synthesis import LiveSmoother, Synthesizer


def sized(db: MotionDatabase, n: int, noise_deg: float = 0.5, seed: int = 0) -> MotionDatabase:
    """The database cut to n frames, or replicated (whole clips) with jittered poses."""
    if n <= len(db):
        c = int(np.searchsorted(db.clip_stops, n, side="left")) + 1
        keep = slice(0, int(db.clip_stops[c - 1]))
        out = MotionDatabase(db.fps, db.rotvecs[keep], db.root_height[keep], db.root_motion[keep],
                             db.features[keep], db.clip_starts[:c], db.clip_stops[:c], db.clip_names[:c],
                             db.clip_sources[:c], db.clip_classes[:c], db.clip_actors[:c], db.clip_skeleton[:c],
                             db.skeletons)
        return out
    rng = np.random.default_rng(seed)
    reps = int(np.ceil(n / len(db)))
    rot = np.concatenate([db.rotvecs] + [db.rotvecs + rng.normal(scale=np.radians(noise_deg), size=db.rotvecs.shape)
                                         .astype(np.float32) for _ in range(reps - 1)])[:n]
    tile = lambda a: np.concatenate([a] * reps)[:n]  # noqa: E731
    L = len(db)
    starts = np.concatenate([db.clip_starts + r * L for r in range(reps)])
    stops = np.concatenate([db.clip_stops + r * L for r in range(reps)])
    c = int(np.searchsorted(stops, n, side="left")) + 1
    stops = np.minimum(stops[:c], n)
    return MotionDatabase(db.fps, rot, tile(db.root_height), tile(db.root_motion), tile(db.features), starts[:c],
                          stops, (db.clip_names * reps)[:c], (db.clip_sources * reps)[:c],
                          (db.clip_classes * reps)[:c], (db.clip_actors * reps)[:c],
                          np.concatenate([db.clip_skeleton] * reps)[:c], db.skeletons)


def rss_mb():
    return resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024.0


def run(syn, seqs, lag=0):
    lat = []
    for s in seqs:
        syn.reset()
        step = LiveSmoother(syn.step, lag, syn.params, syn.limits).step if lag else syn.step
        for i in range(len(s)):
            t0 = time.perf_counter()
            step(s.frame(i))
            lat.append(time.perf_counter() - t0)
    lat = np.array(lat)
    return {"fps": float(len(lat) / lat.sum()), "latency_ms_p50": float(np.percentile(lat, 50) * 1e3),
            "latency_ms_p99": float(np.percentile(lat, 99) * 1e3), "frames": int(len(lat))}


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--sizes", default="10000,100000,1000000")
    ap.add_argument("--holdout-actor", default="bk")
    ap.add_argument("--test-frames", type=int, default=900)
    ap.add_argument("--jitter-deg", type=float, default=0.5, help="perturbation of replicated poses (per DOF)")
    ap.add_argument("--json")
    a = ap.parse_args(script_args(argv))
    mocap = data_dir(required=True) / "mocap"
    db_files, test_files = split_holdout([mocap / "cmu" / "asfamc", mocap / "hdm05"], a.holdout_actor)
    t0 = time.perf_counter()
    base = MotionDatabase.load_or_build(db_files)
    print(f"real database: {base.summary()} ({time.perf_counter() - t0:.1f} s, "
          f"{'from cache' if base.meta.get('from_cache') else 'built'})", flush=True)
    seqs, n = [], 0
    for f in test_files[::5]:
        m = load_motion(f)
        s = control_signal_from_motion(m)
        seqs.append(s)
        n += len(s)
        if n >= a.test_frames:
            break
    performer = load_motion(test_files[0]).skeleton
    results = []
    for size in [int(x) for x in a.sizes.split(",")]:
        db = sized(base, size, a.jitter_deg)
        row = {"frames": len(db)}
        t0 = time.perf_counter()
        syn = Synthesizer(db, method="local", performer=performer, use_graph=False)
        row["features_tree_s"] = time.perf_counter() - t0
        t0 = time.perf_counter()
        graph = NeighbourGraph.build(db.rotvecs.reshape(len(db), -1), db.clip_stops)
        row["graph_s"] = time.perf_counter() - t0
        row["graph_mean_degree"] = graph.mean_degree()
        row["db_mb"] = (db.rotvecs.nbytes + db.features.nbytes + db.root_height.nbytes + db.root_motion.nbytes) / 2**20
        row["features_mb"] = syn._feats.nbytes / 2**20
        row["graph_mb"] = graph.meta["bytes"] / 2**20
        row["rss_peak_mb"] = rss_mb()
        row["local_global"] = run(syn, seqs)
        syn.graph = graph
        syn.params.use_graph = True
        row["local_graph"] = run(syn, seqs)
        row["local_graph_live"] = run(syn, seqs, lag=3)  # as the Live panel runs it: + fixed-lag smoothing
        nn = Synthesizer(db, method="nn", performer=performer, graph=graph)
        row["nn_graph"] = run(nn, seqs)
        results.append(row)
        print(f"{len(db):>8d} frames: features+tree {row['features_tree_s']:.1f} s, graph {row['graph_s']:.1f} s "
              f"({row['graph_mean_degree']:.1f} edges/frame, {row['graph_mb']:.0f} MB), db {row['db_mb']:.0f} MB, "
              f"peak RSS {row['rss_peak_mb']:.0f} MB", flush=True)
        for k in ("local_graph", "local_graph_live", "local_global", "nn_graph"):
            r = row[k]
            print(f"          {k:16s} {r['fps']:7.0f} fps  p50 {r['latency_ms_p50']:.2f} ms  p99 "
                  f"{r['latency_ms_p99']:.2f} ms", flush=True)
    if len(results) > 1:
        first, last = results[0], results[-1]
        for k in ("local_graph", "local_global"):
            ratio = (1 / last[k]["fps"]) / (1 / first[k]["fps"])
            print(f"per-frame cost {k}: {last['frames']} vs {first['frames']} frames = {ratio:.2f}x")
    write_json(a.json, {"sizes": results, "test_frames": n})
    return 0


if __name__ == "__main__":
    sys.exit(main())
