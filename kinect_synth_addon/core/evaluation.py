"""Measure the engine against held-out mocap (method.md, "How to measure").

The control signal is synthesized from the test clips by FK (optionally
noisy); every method runs on the same frames in one process, one thread.
"""

from __future__ import annotations

import numbers
import time
from pathlib import Path

import numpy as np

from .catalog import actor_of, file_class
from .checks import Number, Whole, shown
from .control import calibrate_performer, control_signal_from_motion
from .database import MotionDatabase, collect_motion_files
from .errors import KinectSynthError
from .metrics import pose_metrics
from .motion import load_motion
from .naming import PAPER_SIX
from .signal import SkeletonSequence
from .synthesis import METHODS, LiveSmoother, Synthesizer, check_synthesis_options

METRIC_KEYS = ("euler_deg", "euler_deg_major", "geodesic_deg", "mpjpe_cm", "jitter", "jitter_gt", "control_cm")

#: What the evaluation's own settings may be (scripts/evaluate.py checks its arguments by them too).
SETTING_RULES = {"noise_cm": Number(0), "dropout": Number(0, 1), "outliers": Number(0, 1), "seed": Whole(0),
                 "fps": Number(0, above=True), "max_frames": Whole(1), "lag": Whole(0)}


def check_settings(**settings) -> None:
    """A KinectSynthError for the first of ``settings`` (:data:`SETTING_RULES`) that is out of its range;
    ``max_frames`` may be None (every frame)."""
    for name, value in settings.items():
        rule = SETTING_RULES[name]
        if not (value is None and name == "max_frames") and rule.accept(value) is None:
            raise KinectSynthError(f"{name} {shown(value)}: must be {rule.wants}")


def evaluation_options(options) -> dict:
    """An evaluation's synthesis options, checked (:func:`~.synthesis.check_synthesis_options`).
    ``use_graph`` is not one of them here: the evaluation's own ``use_graph`` decides it, since only then
    does it build the neighbour graph the option would search."""
    options = dict(options or {})
    if "use_graph" in options:
        raise KinectSynthError("option use_graph: the evaluation sets it itself: use_graph=True "
                               "(scripts/evaluate.py --graph) builds a neighbour graph and searches it")
    return check_synthesis_options(options)


def _concat(seqs) -> SkeletonSequence:
    return SkeletonSequence(np.concatenate([s.timestamps for s in seqs]), np.concatenate([s.positions for s in seqs]),
                            np.concatenate([s.confidence for s in seqs]), seqs[0].joint_names, "calibration")


def split_holdout(sources, actor: str):
    """Leave one actor out: (database files, test files) from the same sources."""
    files = collect_motion_files(sources)
    test = [f for f in files if actor_of(f) == actor]
    if not test:
        raise KinectSynthError(f"no clips of actor {actor!r} in the sources")
    return [f for f in files if actor_of(f) != actor], test


def evaluate(db_sources, test_sources, joints=PAPER_SIX, methods=METHODS, noise_cm: float = 0.0,
             dropout: float = 0.0, outliers: float = 0.0, seed: int = 0, fps: float = 30.0, asf=None,
             solve: str = "soft", calibrate: bool = True, use_graph: bool = False, cache=None,
             max_frames: int | None = None, log=print, db: MotionDatabase | None = None, offline: bool = False,
             lag: int = 0, options: dict | None = None) -> dict:
    """Run every method on the same held-out frames; returns the report dict.

    ``options``: synthesis options (:class:`~.synthesis.SynthesisParams` fields) for every method, checked
    before anything is loaded (:func:`evaluation_options`); a dict of their own, so no option can stand
    in for one of this function's arguments.

    ``offline``: every method runs as a bake does (the whole take at once,
    zero-phase smoothing before and after the per-frame solve); latency is
    then the take's time per frame, smoothing included.  Otherwise frames go
    in one at a time as live does; ``lag`` > 0 smooths them as the live path
    does with that many frames of delay (:class:`LiveSmoother`; the latency
    figures include it, the delay itself is ``lag`` / fps)."""
    options = evaluation_options(options)
    check_settings(noise_cm=noise_cm, dropout=dropout, outliers=outliers, seed=seed, fps=fps, max_frames=max_frames,
                   lag=lag)
    test_files = collect_motion_files(test_sources, what="test clip")
    if not test_files:
        raise KinectSynthError("no test clips")
    db_files = collect_motion_files(db_sources) if db is None else []
    tset = {f.resolve() for f in test_files}
    overlap = [f for f in db_files if f.resolve() in tset]
    if overlap:
        log(f"excluding {len(overlap)} test clip(s) from the database")
    db_files = [f for f in db_files if f.resolve() not in tset]
    if db is None:
        if not db_files:
            raise KinectSynthError("the database has no clips once the test clips are excluded")
        db = MotionDatabase.load_or_build(db_files, cache=cache, fps=fps,
                                          progress=None)
    else:
        dbs = {Path(s).resolve() for s in db.clip_sources}
        if dbs & tset:
            raise KinectSynthError("the given database contains test clips: " +
                                   ", ".join(str(f) for f in test_files if f.resolve() in dbs))
    log(f"database: {db.summary()}")
    clips = []
    for i, f in enumerate(test_files):
        m = load_motion(f, asf=asf) if f.suffix.lower() == ".amc" else load_motion(f)  # an AMC at its rate
        gt = m.resampled(fps)
        sig = control_signal_from_motion(gt, fps=None, noise_cm=noise_cm, dropout=dropout, outliers=outliers,
                                         seed=seed + i)
        clips.append((f, gt, sig, file_class(f)))
    if max_frames:
        clips = _limit(clips, max_frames)
    n_frames = sum(len(c[1]) for c in clips)
    log(f"test: {len(clips)} clips, {n_frames} frames, joints {','.join(joints)}, noise {noise_cm} cm, "
        f"dropout {dropout}, outliers {outliers}")
    # performer skeleton per test actor
    performers = {}
    for f, gt, sig, _ in clips:
        a = actor_of(f)
        performers.setdefault(a, []).append((gt, sig))
    perf_skel = {}
    for a, items in performers.items():
        if calibrate:
            perf_skel[a] = calibrate_performer(_concat([s for _, s in items]), db, joints)
        else:
            perf_skel[a] = items[0][0].skeleton
    graph = None
    if use_graph:  # off by default: the product searches the whole tree every frame (see README)
        from .graph import NeighbourGraph

        t0 = time.perf_counter()
        graph = NeighbourGraph.build(db.rotvecs.reshape(len(db), -1), db.clip_stops)
        log(f"neighbour graph: {graph.mean_degree():.1f} edges per frame, {time.perf_counter() - t0:.1f} s")
    report = {"methods": {}, "frames": n_frames, "clips": len(clips), "classes": {},
              "settings": {"joints": list(joints), "noise_cm": noise_cm, "dropout": dropout, "outliers": outliers,
                           "seed": seed, "fps": fps, "solve": solve, "calibrate": calibrate,
                           "use_graph": use_graph, "offline": offline, "lag": lag, "database_frames": len(db), "database_clips": db.n_clips,
                           "test_files": [str(c[0]) for c in clips], **options},
              "performers": {a: {"height_m": float(sk.height()), "template": sk.meta.get("template"),
                                 "template_fit_cm": sk.meta.get("template_fit_cm"),
                                 "scales": sk.meta.get("scales")} for a, sk in perf_skel.items()}}
    for method in methods:
        rows = []
        lat = []
        for a in performers:
            syn = Synthesizer(db, joints=joints, method=method, solve=solve, performer=perf_skel[a],
                              graph=graph, use_graph=use_graph, **options)
            for f, gt, sig, cls in clips:
                if actor_of(f) != a:
                    continue
                T = len(sig)
                if offline:
                    t0 = time.perf_counter()
                    out = syn.run(sig, smooth=True)
                    lat.extend([(time.perf_counter() - t0) / T] * T)
                    root, rv = out.root_pos, out.rotvecs
                else:
                    syn.reset()
                    root = np.zeros((T, 3))
                    rv = np.zeros((T, 29, 3))
                    live = LiveSmoother(syn.step, lag, syn.params, syn.limits) if lag else None
                    step = live.step if live else syn.step
                    out = []
                    for i in range(T):
                        t0 = time.perf_counter()
                        pose = step(sig.frame(i))
                        lat.append(time.perf_counter() - t0)
                        if pose is not None:
                            out.append(pose)
                    out += live.flush() if live else []
                    for i, pose in enumerate(out):
                        root[i], rv[i] = pose.root_pos, pose.rotvecs
                row = pose_metrics(gt.skeleton, gt.root_pos, gt.rotvecs, root, rv)
                row["control_cm"] = _control_cm(perf_skel[a], root, rv, gt, joints)
                row.update(frames=T, cls=cls, clip=str(f))
                rows.append(row)
        lat = np.array(lat)
        summary = _aggregate(rows)
        summary.update(fps=float(len(lat) / lat.sum()), latency_ms_p50=float(np.percentile(lat, 50) * 1e3),
                       latency_ms_p99=float(np.percentile(lat, 99) * 1e3))
        report["methods"][method] = summary
        for cls in sorted({r["cls"] for r in rows}):
            sub = [r for r in rows if r["cls"] == cls]
            c = report["classes"].setdefault(cls, {"frames": sum(r["frames"] for r in sub), "methods": {}})
            c["methods"][method] = _aggregate(sub)
        log(f"{method}: " + ", ".join(f"{k} {summary[k]:.2f}" for k in METRIC_KEYS + ("fps",)))
    report["ratios"] = _ratios(report["methods"])
    return report


def _limit(clips, max_frames):
    out, n = [], 0
    for c in clips:
        if n >= max_frames:
            break
        out.append(c)
        n += len(c[1])
    return out


def _control_cm(skel, root, rv, gt, joints):
    """Mean distance of the synthesized control joints from the (clean) targets, cm."""
    target = gt.skeleton.sensor_points(gt.root_pos, gt.rotvecs, joints)
    synth = skel.sensor_points(root, rv, joints)
    return float(np.linalg.norm(synth - target, axis=2).mean() * 100.0)


def _aggregate(rows):
    w = np.array([r["frames"] for r in rows], dtype=np.float64)
    out = {k: float(np.nansum([r[k] * n for r, n in zip(rows, w)]) / w.sum()) for k in METRIC_KEYS}
    out["frames"] = int(w.sum())
    return out


def _ratios(methods):
    out = {}
    if "local" in methods:
        for base in ("nn", "lwr"):
            if base in methods:
                out[f"local/{base}"] = {k: methods["local"][k] / methods[base][k]
                                        for k in ("euler_deg", "geodesic_deg", "mpjpe_cm", "control_cm")
                                        if methods[base][k]}
    return out


def pool_reports(reports, names=None) -> dict:
    """One report for several evaluations (cross-validation folds: each Bandai style held out in
    turn, say): each method's metrics as the frame-weighted mean over the reports, as if their test
    frames had been one test set, and the ratios of those; ``folds`` keeps each report's frames and
    ratios, and ``worst`` the highest ratio of each over the folds.  Methods missing from a report
    are pooled over the reports that have them."""
    reports = list(reports)
    if not reports:
        raise KinectSynthError("no reports to pool")
    names = list(names) if names is not None else [f"report {i + 1}" for i in range(len(reports))]
    methods = {}
    for name, rep in zip(names, reports):
        if not isinstance(rep, dict) or not isinstance(rep.get("methods"), dict) or not rep["methods"]:
            raise KinectSynthError(f"{name}: not an evaluation report (no methods)")
        for m, r in rep["methods"].items():
            if not isinstance(r, dict):
                raise KinectSynthError(f"{name}: method {m!r} is {shown(r)}, not a method's figures")
            missing = [k for k in METRIC_KEYS + ("frames",) if k not in r]
            if missing:
                raise KinectSynthError(f"{name}: method {m!r} lacks {', '.join(missing)}")
            if Whole(1).accept(r["frames"]) is None:
                raise KinectSynthError(f"{name}: method {m!r}: frames is {shown(r['frames'])}, "
                                       f"not {Whole(1).wants}")
            for k in METRIC_KEYS:  # NaN stands for a figure a report could not compute
                if isinstance(r[k], bool) or not isinstance(r[k], numbers.Real):
                    raise KinectSynthError(f"{name}: method {m!r}: {k} is {shown(r[k])}, not a number")
            methods.setdefault(m, []).append(r)
    pooled = {m: _aggregate(rows) for m, rows in methods.items()}
    folds = {name: {"frames": int(max(r["frames"] for r in rep["methods"].values())),
                    "ratios": _ratios(rep["methods"])} for name, rep in zip(names, reports)}
    worst = {}
    for f in folds.values():
        for pair, ratios in f["ratios"].items():
            for k, v in ratios.items():
                worst.setdefault(pair, {})[k] = max(v, worst.get(pair, {}).get(k, v))
    return {"methods": pooled, "frames": int(sum(f["frames"] for f in folds.values())), "pooled": names,
            "folds": folds, "ratios": _ratios(pooled), "worst": worst}


def format_table(report) -> str:
    keys = ("euler_deg", "euler_deg_major", "geodesic_deg", "mpjpe_cm", "control_cm", "jitter", "jitter_gt",
            "fps", "latency_ms_p50", "latency_ms_p99")
    keys = tuple(k for k in keys if any(k in r for r in report["methods"].values()))  # a pooled report has no speed
    head = f"{'method':8s}" + "".join(f"{k:>16s}" for k in keys)
    lines = [head]
    for m, r in report["methods"].items():
        lines.append(f"{m:8s}" + "".join(f"{r.get(k, float('nan')):16.2f}" for k in keys))
    for cls, c in report.get("classes", {}).items():
        lines.append(f"-- {cls} ({c['frames']} frames)")
        for m, r in c["methods"].items():
            lines.append(f"{m:8s}" + "".join(f"{r.get(k, float('nan')):16.2f}" for k in keys[:7]))
    for name, f in report.get("folds", {}).items():
        lines.append(f"-- {name} ({f['frames']} frames): " + "; ".join(
            f"{pair} " + ", ".join(f"{a} {b:.2f}x" for a, b in v.items()) for pair, v in f["ratios"].items()))
    for k, v in report.get("ratios", {}).items():
        lines.append(f"{k}: " + ", ".join(f"{a} {b:.2f}x" for a, b in v.items()))
    for k, v in report.get("worst", {}).items():
        lines.append(f"{k}, worst fold: " + ", ".join(f"{a} {b:.2f}x" for a, b in v.items()))
    return "\n".join(lines)


# ---------------------------------------------------------------------------- real sensor recordings

def database_ranges(db: MotionDatabase, margin_deg: float = 10.0):
    """The database's joint limits (see :mod:`limits`): what "outside the database's range" means."""
    from .limits import JointLimits

    return JointLimits(db.rotvecs, margin_deg=margin_deg)


def sensor_fit_metrics(seq: SkeletonSequence, motion, performer, ranges=None) -> dict:
    """How a synthesized take fits a real sensor recording (no ground truth pose needed).

    ``fit_cm``: mean distance between the tracked sensor joints and the same
    joints of the synthesized body (confidence >= 0.5: tracked or scored/inferred);
    ``fit_tracked_cm`` the same over tracked joints only (confidence >= 0.75); ``jitter`` of the synthesized joints
    against ``jitter_raw`` of the sensor's (frames where all are tracked);
    ``foot_slide_cm_s``: mean ground-plane speed of the planted feet;
    ``out_of_range``: share of frames with a joint angle outside the
    database's range; ``bad_frames``: NaN or exploded (a joint over 3 m from
    the root) frames.
    """
    from .footlock import detect_plants
    from .metrics import jitter

    names = seq.joint_names
    P = performer.sensor_points(motion.root_pos, motion.rotvecs, names)
    ok = (seq.confidence >= 0.5) & np.isfinite(seq.positions).all(axis=2)  # tracked (or scored, MSR)
    d = np.linalg.norm(P - np.nan_to_num(seq.positions), axis=2)
    full = ok.all(axis=1)
    runs = []
    if full.sum() >= 4:
        idx = np.flatnonzero(full)
        # third differences only across consecutive fully tracked frames
        seg = np.split(idx, np.flatnonzero(np.diff(idx) != 1) + 1)
        runs = [s for s in seg if len(s) >= 4]
    jit = float(np.mean([jitter(P[s]) for s in runs])) if runs else float("nan")
    jit_raw = float(np.mean([jitter(seq.positions[s]) for s in runs])) if runs else float("nan")
    J = performer.fk(motion.root_pos, motion.rotvecs)
    bad = ~np.isfinite(J).all(axis=(1, 2)) | (np.linalg.norm(J - J[:, :1], axis=2).max(axis=1) > 3.0)
    plants = detect_plants(motion.__class__(performer, motion.fps, motion.root_pos, motion.rotvecs))
    slide = []
    for side, toe in (("left", "ltoes"), ("right", "rtoes")):
        m = plants[side]
        if m.sum() > 1:
            j = JOINTS_INDEX_TOES[toe]
            v = np.linalg.norm(np.diff(J[:, j, :2], axis=0), axis=1) * motion.fps
            both = m[1:] & m[:-1]
            if both.any():
                slide.append(v[both].mean())
    out = float("nan")
    if ranges is not None:  # beyond the limits by more than a degree (the clamp's own rounding aside)
        out = float(ranges.violations(motion.rotvecs, tolerance_deg=1.0).any(axis=1).mean())
    tracked = ok & (seq.confidence >= 0.75)  # sensor_fit_metrics: tracked only (inferred/scored < 0.75 left out)
    return {"fit_cm": float(d[ok].mean() * 100.0) if ok.any() else float("nan"),
            "fit_tracked_cm": float(d[tracked].mean() * 100.0) if tracked.any() else float("nan"), "jitter": jit,
            "jitter_raw": jit_raw, "foot_slide_cm_s": float(np.mean(slide) * 100.0) if slide else float("nan"),
            "out_of_range": out, "bad_frames": int(bad.sum()), "frames": int(len(seq)),
            "tracked_share": float(ok.mean())}


def _toe_index():
    from .naming import JOINT_INDEX

    return {"ltoes": JOINT_INDEX["ltoes"], "rtoes": JOINT_INDEX["rtoes"]}


JOINTS_INDEX_TOES = _toe_index()
