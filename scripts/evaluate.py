#!/usr/bin/env python3
"""Evaluate NN, LWR and the local model on held-out mocap.

Example (the README's protocol: leave HDM05 actor bk out)::

    python scripts/evaluate.py --holdout-actor bk --json out/eval_bk_clean.json
    python scripts/evaluate.py --holdout-actor bk --noise-cm 2 --dropout 0.1 --json out/eval_bk_noisy.json
    python scripts/evaluate.py --holdout-actor bk --noise-cm 2 --dropout 0.1 --bake --json out/eval_bk_noisy_bake.json
    python scripts/evaluate.py --pool docs/results/eval_bandai_*_bake.json   # folds pooled into one report

Without --bake every frame is synthesized as live does (one frame in, one
pose out, smoothed with --lag frames of delay); with --bake as a bake does
(whole take, zero-phase smoothing before and after the solve).

--option NAME=VALUE sets a synthesis setting (a SynthesisParams field, the
value as JSON: --option k=16 --option two_sided=false).  Arguments and options
are checked before anything is loaded: a bad one exits 2 with a usage error.
"""

import argparse
import json
import sys
from pathlib import Path

from _common import arg_type, output_problem, script_args, synthesis_option, write_json  # (sets the import path)

from kinect_synth_addon.core.control import parse_joint_set
from kinect_synth_addon.core.database import collect_motion_files
from kinect_synth_addon.core.errors import KinectSynthError
from kinect_synth_addon.core.evaluation import (SETTING_RULES, evaluate, evaluation_options, format_table,
                                                pool_reports, split_holdout)
from kinect_synth_addon.core.paths import data_dir
from kinect_synth_addon.core.synthesis import METHODS


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--db", nargs="+", help="database files/folders (default: the data folder's CMU + HDM05)")
    ap.add_argument("--test", nargs="+", help="held-out test files/folders")
    ap.add_argument("--holdout-actor", help="leave this actor out of --db and test on it (e.g. bk)")
    ap.add_argument("--asf", help="skeleton for AMC test files (default: found beside each)")
    ap.add_argument("--joints", default="six", help="six (paper), all, or a comma list of Kinect v1 joints")
    ap.add_argument("--methods", default="nn,lwr,local")
    ap.add_argument("--solve", default="soft", choices=["soft", "hard"])
    ap.add_argument("--noise-cm", type=arg_type(SETTING_RULES["noise_cm"]), default=0.0,
                    help="sensor noise added to the signal (std per coordinate, cm)")
    ap.add_argument("--dropout", type=arg_type(SETTING_RULES["dropout"]), default=0.0,
                    help="share of joint-frames dropped (0-1)")
    ap.add_argument("--outliers", type=arg_type(SETTING_RULES["outliers"]), default=0.0,
                    help="share of joint-frames displaced 15-40 cm (0-1)")
    ap.add_argument("--seed", type=arg_type(SETTING_RULES["seed"]), default=0)
    ap.add_argument("--bake", action="store_true",
                    help="run as a bake does (whole take, zero-phase smoothing); default: as live does")
    ap.add_argument("--lag", type=arg_type(SETTING_RULES["lag"]), default=3,
                    help="live smoothing delay in frames, as the Live panel's default (0: none); ignored with --bake")
    ap.add_argument("--option", action="append", default=[], metavar="NAME=VALUE", type=synthesis_option,
                    help="a synthesis setting (a SynthesisParams field, value as JSON), repeatable")
    ap.add_argument("--graph", action="store_true",
                    help="search the neighbour graph of the last matches, the k-d tree only as fallback "
                         "(default: the whole tree every frame, as the bake and live do)")
    ap.add_argument("--no-graph", action="store_true", help=argparse.SUPPRESS)  # the default; kept for old commands
    ap.add_argument("--oracle-skeleton", action="store_true", help="give the engine the test actor's true skeleton")
    ap.add_argument("--max-frames", type=arg_type(SETTING_RULES["max_frames"]),
                    help="stop after this many test frames")
    ap.add_argument("--cache", help="database cache file or folder")
    ap.add_argument("--json", help="write the report here")
    ap.add_argument("--pool", nargs="+", metavar="REPORT.json",
                    help="evaluate nothing: pool saved reports (cross-validation folds, e.g. each Bandai style "
                         "held out in turn) into one, frame-weighted, with each fold's ratios and the worst")
    a = ap.parse_args(script_args(argv))
    # everything the arguments can be wrong about, before any work (a database can take minutes)
    if a.json and (problem := output_problem(a.json)):
        ap.error(f"--json {a.json}: {problem}")
    if a.cache and (problem := output_problem(a.cache, folder=Path(a.cache).is_dir() or not Path(a.cache).suffix)):
        ap.error(f"--cache {a.cache}: {problem}")
    try:
        options = evaluation_options(dict(a.option))
    except KinectSynthError as e:
        ap.error(str(e))
    if a.pool:
        try:
            report = pool_reports([_read_report(f) for f in a.pool], list(a.pool))
        except KinectSynthError as e:
            print(f"error: {e}", file=sys.stderr)
            return 1
        print(format_table(report))
        write_json(a.json, report)
        return 0
    if not a.test and not a.holdout_actor:
        ap.error("give --test or --holdout-actor")
    methods = [m.strip() for m in a.methods.split(",")]
    if unknown := [m for m in methods if m not in METHODS]:
        ap.error(f"--methods: unknown {', '.join(map(repr, unknown))}; choose from {', '.join(METHODS)}")
    try:
        joints = parse_joint_set(a.joints)
    except KinectSynthError as e:
        ap.error(f"--joints: {e}")
    try:
        mocap = data_dir(required=True) / "mocap"
        db = a.db or [str(mocap / "cmu" / "asfamc"), str(mocap / "hdm05")]
        if a.holdout_actor:
            collect_motion_files(a.test or [], what="test clip")  # a missing one is named as such
            db_files, test = split_holdout(db + (a.test or []), a.holdout_actor)
            db = db_files
        else:
            test = a.test
        report = evaluate(db, test, joints=joints, methods=methods,
                          noise_cm=a.noise_cm, dropout=a.dropout, outliers=a.outliers, seed=a.seed, asf=a.asf,
                          solve=a.solve, calibrate=not a.oracle_skeleton, use_graph=a.graph and not a.no_graph, cache=a.cache,
                          max_frames=a.max_frames, offline=a.bake, lag=0 if a.bake else a.lag,
                          log=lambda s: print(s, flush=True), options=options)
    except KinectSynthError as e:
        print(f"error: {e}", file=sys.stderr)
        return 1
    print(format_table(report))
    write_json(a.json, report)
    return 0


def _read_report(path):
    try:
        return json.loads(Path(path).read_text())
    except OSError as e:
        raise KinectSynthError(f"{path}: cannot read it ({e.strerror or e})") from None
    except ValueError as e:
        raise KinectSynthError(f"{path}: not JSON ({e})") from None


if __name__ == "__main__":
    sys.exit(main())
