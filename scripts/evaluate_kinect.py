#!/usr/bin/env python3
"""The engine on real Kinect skeleton recordings (no ground truth pose: fit to the sensor).

For every UTKinect-Action3D and MSR Action3D sequence in the data folder (or
the recordings given), synthesizes the take over the default database with
the performer calibrated per subject, and reports how the synthesized body
fits the sensor joints (cm; all scored joints, and the tracked ones only),
its jitter against the raw joints', foot sliding
while planted, the share of frames with joint angles outside the database's
range, and NaN / exploded frames.  Each take is first levelled to the floor
(the sensor's camera sits at z = 0; see control.floor_offset).  Takes are
synthesized as a bake does (zero-phase smoothing), or with --live as the
live path does (frame by frame, poses smoothed with --lag frames of delay).

    python scripts/evaluate_kinect.py --json docs/results/eval_kinect.json
    python scripts/evaluate_kinect.py --live --json docs/results/eval_kinect_live.json
    python scripts/evaluate_kinect.py REC... --joints six
"""

import argparse
import re
import sys
import time
from pathlib import Path

from _common import script_args, write_json

import numpy as np

from kinect_synth_addon.core.control import calibrate_performer, level_to_floor, parse_joint_set, resample_signal
from kinect_synth_addon.core.database import MotionDatabase, default_sources
from kinect_synth_addon.core.errors import KinectSynthError
from kinect_synth_addon.core.evaluation import _concat, database_ranges, sensor_fit_metrics
from kinect_synth_addon.core.paths import data_dir
from kinect_synth_addon.core.synthesis import Synthesizer
from kinect_synth_addon.sources.recordings import load_recording

KEYS = ("fit_cm", "fit_tracked_cm", "jitter", "jitter_raw", "foot_slide_cm_s", "out_of_range", "bad_frames")


def default_recordings():
    k = data_dir(required=True) / "kinect"
    return sorted((k / "utkinect").glob("joints_s*_e*.txt")) + sorted(
        (k / "msr-action3d" / "real_world_coordinates").glob("*_skeleton3D.txt"))


def subject_of(path: Path) -> str:
    m = re.search(r"s(\d+)", path.stem)
    return f"{path.parent.name}:s{m.group(1) if m else '?'}"


def _per_joint(seq, motion, perf):
    """Per sensor joint: sum of distances (cm) over the frames it is scored, and that count."""
    P = perf.sensor_points(motion.root_pos, motion.rotvecs, seq.joint_names)
    ok = (seq.confidence >= 0.5) & np.isfinite(seq.positions).all(axis=2)
    d = np.where(ok, np.linalg.norm(P - np.nan_to_num(seq.positions), axis=2) * 100.0, 0.0)
    return d.sum(axis=0).tolist(), ok.sum(axis=0).tolist()


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("recordings", nargs="*", type=Path)
    ap.add_argument("--db", nargs="+", help="database sources (default: the data folder's CMU + HDM05)")
    ap.add_argument("--joints", default="all", help="control joints: all (default, the sensor's 20), six, or a list")
    ap.add_argument("--limit", type=int, help="at most this many recordings per dataset")
    ap.add_argument("--no-floor", action="store_true",
                    help="keep the sensor's own height (camera at z = 0) instead of levelling each take to the floor")
    ap.add_argument("--live", action="store_true",
                    help="synthesize as the live path does (frame by frame, --lag frames of smoothing delay) "
                         "instead of as a bake does (whole take, zero-phase smoothing)")
    ap.add_argument("--lag", type=int, default=3, help="with --live: smoothing delay in frames (0: none)")
    ap.add_argument("--json")
    a = ap.parse_args(script_args(argv))
    try:
        recs = a.recordings or default_recordings()
        if a.limit:
            by = {}
            for r in recs:
                by.setdefault(r.parent.name, []).append(r)
            recs = [r for v in by.values() for r in v[: a.limit]]
        joints = parse_joint_set(a.joints)
        db = MotionDatabase.load_or_build(a.db or default_sources())
        print(f"database: {db.summary()}", flush=True)
        ranges = database_ranges(db)
        seqs = {}
        for r in recs:
            seqs[r] = resample_signal(load_recording(r), 30.0)
            if not a.no_floor:  # the sensor's floor on the database's (z = 0): a rigid shift of the take
                seqs[r] = level_to_floor(seqs[r], db)
        rows = []
        t0 = time.perf_counter()
        subjects = sorted({subject_of(r) for r in recs})
        for subj in subjects:
            mine = [r for r in recs if subject_of(r) == subj and len(seqs[r]) > 0]
            if not mine:
                continue
            perf = calibrate_performer(_concat([seqs[r] for r in mine]), db, joints, marker_rounds=1)
            syn = Synthesizer(db, joints=joints, performer=perf)
            for r in mine:
                motion = syn.run(seqs[r], smooth=not a.live, lag=a.lag if a.live else 0)
                row = sensor_fit_metrics(seqs[r], motion, perf, ranges)
                row["joint_cm_sum"], row["joint_n"] = _per_joint(seqs[r], motion, perf)
                dataset = "msr-action3d" if "msr" in str(r) else r.parent.name
                row.update(joints=list(seqs[r].joint_names), recording=str(r), dataset=dataset, subject=subj)
                rows.append(row)
            print(f"{subj}: {len(mine)} recordings, height {perf.height():.2f} m", flush=True)
    except KinectSynthError as e:
        print(f"error: {e}", file=sys.stderr)
        return 1
    report = {"joints": list(joints), "floor": not a.no_floor, "mode": f"live, lag {a.lag}" if a.live else "bake",
              "seconds": time.perf_counter() - t0, "datasets": {}, "recordings": rows}
    print(f"{'dataset':16s} {'n':>4s} " + " ".join(f"{k:>16s}" for k in KEYS))
    for ds in sorted({r["dataset"] for r in rows}):
        sub = [r for r in rows if r["dataset"] == ds]
        agg = {k: float(np.nanmean([r[k] for r in sub])) for k in KEYS}
        agg["bad_frames"] = int(sum(r["bad_frames"] for r in sub))
        agg["frames"] = int(sum(r["frames"] for r in sub))
        agg["recordings"] = len(sub)
        agg["worst_fit_cm"] = float(np.nanmax([r["fit_cm"] for r in sub]))
        agg["jitter_below_raw"] = int(sum(r["jitter"] < r["jitter_raw"] for r in sub if np.isfinite(r["jitter"])))
        n = np.sum([r["joint_n"] for r in sub], axis=0)
        agg["fit_by_joint_cm"] = dict(zip(rows[0]["joints"], (np.sum([r["joint_cm_sum"] for r in sub], axis=0)
                                                              / np.maximum(n, 1)).round(2).tolist()))
        report["datasets"][ds] = agg
        print(f"{ds:16s} {len(sub):4d} " + " ".join(f"{agg[k]:16.3f}" for k in KEYS))
    write_json(a.json, report)
    return 0


if __name__ == "__main__":
    sys.exit(main())
