#!/usr/bin/env python3
"""Where the error of a held-out evaluation comes from: per joint, per neighbour origin, and an oracle.

Runs the same protocol as ``scripts/evaluate.py`` (same database, test clips,
calibration, control signal) and prints, per method, the Euler error per
joint (degrees per DOF), the share of matched database frames from each
library, and the error of two oracles that see the ground truth pose:

* ``oracle_pose``: the database frame nearest the true pose in the Euler
  metric itself (heading removed from both): the best any method that outputs
  one database pose could do;
* ``oracle_ctrl``: the database frame nearest the true *control features*
  (the performer's six points, exact): what NN finds with a perfect search.

Example (the README's held-out Bandai style)::

    python scripts/analyze_heldout.py --db ../shared/data/mocap/cmu/asfamc ../shared/data/mocap/hdm05 \
        $(ls ../shared/data/mocap/bandai/dataset-2/data/*.bvh | grep -v elderly | awk 'NR%3==0') \
        --test ../shared/data/mocap/bandai/dataset-2/data/*elderly*.bvh --max-frames 4000 --cache /tmp/c
"""

import argparse
import json
import pickle
import sys
from pathlib import Path

import numpy as np

from _common import arg_type, script_args, synthesis_option  # (sets the import path)

from kinect_synth_addon.core.catalog import actor_of
from kinect_synth_addon.core.control import calibrate_performer, control_signal_from_motion
from kinect_synth_addon.core.database import MotionDatabase, collect_motion_files, normalise_heading
from kinect_synth_addon.core.evaluation import SETTING_RULES, _concat, _limit
from kinect_synth_addon.core.graph import NeighbourGraph
from kinect_synth_addon.core.metrics import MAJOR_INDEX, canonical_euler, euler_error, pose_metrics
from kinect_synth_addon.core.motion import load_motion
from kinect_synth_addon.core.naming import JOINTS, PAPER_SIX
from kinect_synth_addon.core.synthesis import Synthesizer


class SameOriginSynthesizer(Synthesizer):
    """The k neighbours restricted to the library (clip origin) of the nearest one, when it leaves at least
    a quarter of them: one library's joint conventions in each local model."""

    def _search(self, target, mask, k):
        idx, dd, used_global = super()._search(target, mask, k)
        if not hasattr(self, "_origin_of"):
            names = sorted(set(self.db.clip_origins))
            per_clip = np.array([names.index(o) for o in self.db.clip_origins])
            self._origin_of = per_clip[self.db.frame_clip(np.arange(len(self.db)))]
        keep = self._origin_of[idx] == self._origin_of[idx[0]]
        if keep.sum() >= max(4, len(idx) // 4):
            idx, dd = idx[keep], dd[keep]
        return idx, dd, used_global


def heading_free(rv):
    out = rv.copy()
    _, out[:, 0] = normalise_heading(np.zeros((len(rv), 3)), rv)
    return out


def oracle_pose(db_euler, gt_rv, chunk=64):
    """Per test frame the database frame with the smallest mean Euler difference (heading removed)."""
    g = canonical_euler(heading_free(gt_rv)).reshape(len(gt_rv), -1).astype(np.float32)
    best = np.empty(len(g), dtype=np.int64)
    for a in range(0, len(g), chunk):
        d = np.abs(db_euler[None] - g[a:a + chunk, None])  # (c, N, 87)
        d = np.minimum(d, 360.0 - d)
        best[a:a + chunk] = d.sum(axis=2).argmin(axis=1)
    return best


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--db", nargs="+", required=True)
    ap.add_argument("--test", nargs="+", required=True)
    ap.add_argument("--methods", default="nn,lwr,local")
    ap.add_argument("--max-frames", type=arg_type(SETTING_RULES["max_frames"]))
    ap.add_argument("--cache")
    ap.add_argument("--no-oracle", action="store_true")
    ap.add_argument("--option", action="append", default=[], metavar="NAME=VALUE", type=synthesis_option,
                    help="a synthesis setting (a SynthesisParams field, value as JSON), repeatable; checked before "
                         "anything is loaded")
    ap.add_argument("--same-origin", action="store_true",
                    help="experiment: keep only the neighbours from the nearest match's library (lwr, local)")
    ap.add_argument("--perf-cache", help="pickle of the calibrated performers (reused when present)")
    ap.add_argument("--save", help="write per-frame outputs (npz)")
    ap.add_argument("--json", help="write the summary here")
    a = ap.parse_args(script_args(argv))
    options = dict(a.option)
    test_files = collect_motion_files(a.test)
    tset = {f.resolve() for f in test_files}
    db_files = [f for f in collect_motion_files(a.db) if f.resolve() not in tset]
    db = MotionDatabase.load_or_build(db_files, cache=a.cache, fps=30.0)
    print("database:", db.summary())
    origin_of_frame = np.repeat(np.array(db.clip_origins), np.diff(np.concatenate([[0], db.clip_stops])))
    clips = []
    for i, f in enumerate(test_files):
        gt = load_motion(f).resampled(30.0)
        clips.append((f, gt, control_signal_from_motion(gt, fps=None, seed=i), ""))
    if a.max_frames:
        clips = _limit(clips, a.max_frames)
    print(f"test: {len(clips)} clips, {sum(len(c[1]) for c in clips)} frames")
    perf = {}
    for f, gt, sig, _ in clips:
        perf.setdefault(actor_of(f), []).append(sig)
    if a.perf_cache and Path(a.perf_cache).is_file():
        perf = pickle.loads(Path(a.perf_cache).read_bytes())
    else:
        perf = {k: calibrate_performer(_concat(v), db, PAPER_SIX) for k, v in perf.items()}
        if a.perf_cache:
            Path(a.perf_cache).write_bytes(pickle.dumps(perf))
    Synth = SameOriginSynthesizer if a.same_origin else Synthesizer
    graph = NeighbourGraph.build(db.rotvecs.reshape(len(db), -1), db.clip_stops)
    gt_rv = np.concatenate([c[1].rotvecs for c in clips])
    summary = {"options": options, "methods": {}}
    saved = {"gt": gt_rv}
    for method in a.methods.split(","):
        outs, matches, rows = [], [], []
        for f, gt, sig, _ in clips:
            syn = Synth(db, joints=PAPER_SIX, method=method, performer=perf[actor_of(f)], graph=graph,
                              **options)
            syn.reset()
            root = np.zeros((len(sig), 3))
            rv = np.zeros((len(sig), 29, 3))
            for i in range(len(sig)):
                p = syn.step(sig.frame(i))
                root[i], rv[i] = p.root_pos, p.rotvecs
                matches.append(p.matches[:24] if len(p.matches) else np.zeros(0, dtype=np.int64))
            rows.append((len(sig), pose_metrics(gt.skeleton, gt.root_pos, gt.rotvecs, root, rv)))
            outs.append(rv)
        out = np.concatenate(outs)
        saved[method] = out
        e = euler_error(gt_rv, out)  # (T, 29, 3)
        w = np.array([n for n, _ in rows], dtype=float)
        agg = {k: float(sum(r[k] * n for n, r in rows) / w.sum()) for k in ("euler_deg", "mpjpe_cm")}
        m0 = np.concatenate([origin_of_frame[m[:1]] for m in matches])
        mk = np.concatenate([origin_of_frame[m] for m in matches])
        share = {o: [float((m0 == o).mean()), float((mk == o).mean())] for o in sorted(set(db.clip_origins))}
        summary["methods"][method] = {**agg, "per_joint": dict(zip(JOINTS, e.mean(axis=(0, 2)).tolist())),
                                      "per_dof": e.mean(axis=0).tolist(), "origin_share_first_all": share}
        print(f"{method}: euler {agg['euler_deg']:.2f} mpjpe {agg['mpjpe_cm']:.2f}; nearest match from "
              + ", ".join(f"{o} {s[0]:.0%} (of k: {s[1]:.0%})" for o, s in share.items()))
    if not a.no_oracle:
        dbe = canonical_euler(db.rotvecs.astype(np.float64)).reshape(len(db), -1).astype(np.float32)
        best = oracle_pose(dbe, gt_rv)
        o = db.rotvecs[best].astype(np.float64)
        e = euler_error(heading_free(gt_rv), o)
        saved["oracle_pose"] = o
        summary["methods"]["oracle_pose"] = {"euler_deg": float(e.mean()),
                                             "per_joint": dict(zip(JOINTS, e.mean(axis=(0, 2)).tolist())),
                                             "origin_share_first_all": {
                                                 k: [float((origin_of_frame[best] == k).mean())] * 2
                                                 for k in sorted(set(db.clip_origins))}}
        print(f"oracle_pose: euler {e.mean():.2f} (root heading removed from both)")
    names = list(summary["methods"])
    print(f"{'joint':10s}" + "".join(f"{n:>12s}" for n in names))
    for j in JOINTS:
        print(f"{j:10s}" + "".join(f"{summary['methods'][n]['per_joint'][j]:12.2f}" for n in names))
    print(f"{'major':10s}" + "".join(
        f"{np.mean([summary['methods'][n]['per_joint'][JOINTS[i]] for i in MAJOR_INDEX]):12.2f}" for n in names))
    if a.save:
        np.savez_compressed(a.save, **saved)
    if a.json:
        with open(a.json, "w") as fh:
            json.dump(summary, fh, indent=1)
    return 0


if __name__ == "__main__":
    sys.exit(main())
