import json
import subprocess
import sys

import pytest

from kinect_synth_addon.core.errors import KinectSynthError
from kinect_synth_addon.core.evaluation import METRIC_KEYS, evaluate, pool_reports, split_holdout

from conftest import ROOT, require_data
from engine_data import hdm05_files, held_out_clips, small_db


def test_evaluate_report(tmp_path):
    db = small_db(tmp_path)
    test = held_out_clips()[:2]
    rep = evaluate([], test, db=db, log=lambda s: None, max_frames=150)
    assert set(rep["methods"]) == {"nn", "lwr", "local"}
    for m, r in rep["methods"].items():
        for k in METRIC_KEYS + ("fps", "latency_ms_p50", "latency_ms_p99", "frames"):
            assert k in r, (m, k)
        assert r["frames"] == rep["frames"]
        assert r["latency_ms_p99"] >= r["latency_ms_p50"] > 0
    # every method ran on the same frames; classes add up
    assert sum(c["frames"] for c in rep["classes"].values()) == rep["frames"]
    loc, nn = rep["methods"]["local"], rep["methods"]["nn"]
    assert loc["control_cm"] < nn["control_cm"]
    assert rep["ratios"]["local/nn"]["mpjpe_cm"] == pytest.approx(loc["mpjpe_cm"] / nn["mpjpe_cm"])
    assert rep["methods"]["nn"]["jitter_gt"] == rep["methods"]["local"]["jitter_gt"]


def test_test_clips_never_in_the_database(tmp_path):
    db = small_db(tmp_path)
    with pytest.raises(KinectSynthError, match="contains test clips"):
        evaluate([], [db.clip_sources[0]], db=db, log=lambda s: None)
    logged = []
    files = hdm05_files(("bd",), patterns=("*squat*",), per_pattern=3)
    rep = evaluate(files, files[:1], methods=("nn",), log=logged.append, cache=tmp_path, use_graph=False)
    assert any("excluding 1 test clip" in s for s in logged)
    assert rep["settings"]["database_clips"] == 2


def test_holdout_split():
    root = require_data("mocap", "hdm05")
    db, test = split_holdout([root], "bk")
    assert test and all("_bk_" in t.name for t in test)
    assert not any("_bk_" in d.name for d in db)
    with pytest.raises(KinectSynthError, match="zz"):
        split_holdout([root], "zz")


def test_bandai_clips_are_one_performer_per_dataset():
    """Bandai Namco aligned its actors' proportions to one figure per dataset (every clip of a
    dataset has the same skeleton), so a held-out style is calibrated as one performer."""
    from kinect_synth_addon.core.catalog import actor_of
    from kinect_synth_addon.core.motion import load_motion

    files = sorted(require_data("mocap", "bandai", "dataset-2", "data").glob("*.bvh"))
    assert {actor_of(f) for f in files} == {"bandai-dataset-2"}
    a, b = load_motion(files[0]).skeleton, load_motion(files[-1]).skeleton
    assert abs(a.offsets - b.offsets).max() < 1e-9
    assert actor_of("HDM_bk_01-01_01_120.amc") == "bk" and actor_of("35_01.amc") == "35"
    assert actor_of("my_take.bvh") == "my_take"


def test_evaluate_script(tmp_path):
    files = hdm05_files(("bd", "mm"), patterns=("*squat*", "*jog*"), per_pattern=2)
    test = held_out_clips()[0]
    out = tmp_path / "eval.json"
    r = subprocess.run([sys.executable, str(ROOT / "scripts" / "evaluate.py"), "--db", *map(str, files),
                        "--test", str(test), "--noise-cm", "2", "--dropout", "0.1", "--max-frames", "60",
                        "--option", "k=16", "--cache", str(tmp_path), "--json", str(out)],
                       capture_output=True, text=True, timeout=600)
    assert r.returncode == 0, r.stderr
    rep = json.loads(out.read_text())
    assert rep["settings"]["noise_cm"] == 2 and rep["settings"]["dropout"] == 0.1
    assert rep["settings"]["k"] == 16  # a synthesis option, in every method's synthesizer
    assert "local" in r.stdout and "mpjpe_cm" in r.stdout
    bad = subprocess.run([sys.executable, str(ROOT / "scripts" / "evaluate.py"), "--db", str(tmp_path / "none"),
                          "--test", str(test)], capture_output=True, text=True, timeout=120)
    assert bad.returncode == 1 and "none" in bad.stderr and "Traceback" not in bad.stderr
    missing = tmp_path / "nope.amc"  # a test clip is called one, not a database source
    bad = subprocess.run(EVALUATE + ["--db", *map(str, files), "--test", str(missing)], capture_output=True,
                         text=True, timeout=120)
    assert bad.returncode == 1 and f"error: test clip {missing} does not exist" in bad.stderr
    assert "Traceback" not in bad.stderr


EVALUATE = [sys.executable, str(ROOT / "scripts" / "evaluate.py")]


def test_evaluate_script_refuses_bad_arguments_before_any_work(tmp_path):
    """Each of these once crashed deep inside numpy or Python (k=0 an IndexError, iterations=-1 an
    UnboundLocalError, --lag -1 an IndexError, --json in a folder that cannot be made a
    FileNotFoundError at the end), passed an option for one of evaluate()'s own arguments
    (log, fps), or was taken silently; now each is a one-line usage error (exit 2) before the
    database is built: nothing on stdout, no cache written."""
    a_file = tmp_path / "a_file"
    a_file.write_text("")
    cases = [
        (["--option", "k=0"], "error: argument --option: option k=0: k must be a whole number from 1 to 1000"),
        (["--option", 'k="abc"'], "option k='abc': k must be a whole number"),
        (["--option", "k=1.5"], "option k=1.5: k must be a whole number"),
        (["--option", "iterations=-1"], "option iterations=-1: iterations must be a whole number from 1 to 100"),
        (["--option", "iterations=1e9"], "iterations must be a whole number from 1 to 100"),
        (["--option", "sigma_control_cm=0"], "sigma_control_cm must be a number > 0"),
        (["--option", "smooth_pose_accel_fit=5"], "smooth_pose_accel_fit must be a list of numbers > 0"),
        (["--option", "pca_energy=2"], "pca_energy must be a number > 0 and <= 1"),
        (["--option", "two_sided=1"], "two_sided must be true or false"),
        (["--option", "k=abc"], "option 'k=abc': the value must be JSON"),
        (["--option", "=3"], "option '=3': give NAME=VALUE"),
        (["--option", "kk=3"], "unknown synthesis option 'kk' (did you mean 'k'?)"),
        (["--option", "log=1"], "unknown synthesis option 'log'"),
        (["--option", "fps=1"], "unknown synthesis option 'fps'"),
        (["--option", "cache=1"], "unknown synthesis option 'cache'"),
        (["--option", "use_graph=false"], "option use_graph: the evaluation sets it itself"),
        (["--max-frames", "-5"], "error: argument --max-frames: '-5' is not a whole number >= 1"),
        (["--max-frames", "0"], "error: argument --max-frames: '0' is not a whole number >= 1"),
        (["--lag", "-1"], "error: argument --lag: '-1' is not a whole number >= 0"),
        (["--noise-cm", "-5"], "error: argument --noise-cm: '-5' is not a number >= 0"),
        (["--dropout", "2"], "error: argument --dropout: '2' is not a number from 0 to 1"),
        (["--outliers", "-1"], "error: argument --outliers: '-1' is not a number from 0 to 1"),
        (["--seed", "-1"], "error: argument --seed: '-1' is not a whole number >= 0"),
        (["--json", str(a_file / "r.json")], f"--json {a_file / 'r.json'}: cannot be made: {a_file} is a file"),
        (["--json", str(tmp_path)], f"--json {tmp_path}: a folder, not a file"),
        (["--cache", str(a_file / "db")], f"--cache {a_file / 'db'}: cannot be made: {a_file} is a file"),
        (["--methods", "nn,magic"], "--methods: unknown 'magic'; choose from nn, lwr, local"),
        (["--joints", "Nose"], "--joints: unknown control joint(s) Nose"),
    ]
    files = hdm05_files(("bd",), patterns=("*hop*",), per_pattern=1)
    cache = tmp_path / "cache"
    for args, message in cases:
        r = subprocess.run(EVALUATE + ["--db", *map(str, files), "--test", str(held_out_clips()[0]),
                                       "--cache", str(cache), *args], capture_output=True, text=True, timeout=120)
        assert r.returncode == 2, (args, r.stderr)
        assert message in r.stderr.splitlines()[-1], (args, r.stderr)
        assert "Traceback" not in r.stderr and r.stdout == "", args
        assert not cache.exists(), args  # no database was built
    # analyze_heldout.py takes --option the same way
    r = subprocess.run([sys.executable, str(ROOT / "scripts" / "analyze_heldout.py"), "--db", *map(str, files),
                        "--test", str(held_out_clips()[0]), "--cache", str(cache), "--option", "k=0"],
                       capture_output=True, text=True, timeout=120)
    assert r.returncode == 2 and "option k=0: k must be a whole number" in r.stderr and r.stdout == ""
    assert not cache.exists()


def test_evaluate_checks_its_settings_and_options_first(tmp_path):
    """evaluate() itself: synthesis options come as a dict of their own (never mixed with its
    arguments), and options and settings are checked before any clip is read."""
    never = [tmp_path / "never_read.amc"]
    quiet = dict(log=lambda s: None)
    for kw, message in ((dict(options={"k": 0}), "option k=0: k must be a whole number"),
                        (dict(options={"use_graph": False}), "option use_graph: the evaluation sets it itself"),
                        (dict(options={"log": print}), "unknown synthesis option 'log'"),
                        (dict(max_frames=-5), "max_frames -5: must be a whole number >= 1"),
                        (dict(lag=-1), "lag -1: must be a whole number >= 0"),
                        (dict(dropout=2.0), "dropout 2.0: must be a number from 0 to 1"),
                        (dict(noise_cm=float("nan")), "noise_cm nan: must be a number >= 0")):
        with pytest.raises(KinectSynthError) as err:
            evaluate(never, never, **quiet, **kw)
        assert message in str(err.value)
    with pytest.raises(KinectSynthError, match="test clip .*never_read.amc does not exist"):
        evaluate(never, never, **quiet)
    with pytest.raises(TypeError):
        evaluate(never, never, k=3, **quiet)  # options are not keyword arguments of evaluate()


def test_pool_refuses_reports_with_bad_figures(tmp_path):
    """A report whose frames or figures are not numbers is named (once a ValueError from numpy)."""
    good = {k: 1.0 for k in METRIC_KEYS} | {"frames": 10}
    for bad, message in (({"frames": "x"}, "method 'nn': frames is 'x', not a whole number >= 1"),
                         ({"frames": 0}, "method 'nn': frames is 0, not a whole number >= 1"),
                         ({"frames": 2.5}, "method 'nn': frames is 2.5"),
                         ({"mpjpe_cm": "4 cm"}, "method 'nn': mpjpe_cm is '4 cm', not a number"),
                         ({"euler_deg": None}, "method 'nn': euler_deg is None, not a number")):
        with pytest.raises(KinectSynthError) as err:
            pool_reports([{"methods": {"nn": good}}, {"methods": {"nn": good | bad}}], ["a.json", "b.json"])
        assert f"b.json: {message}" in str(err.value)
    with pytest.raises(KinectSynthError, match="b.json: method 'nn' is 3, not a method's figures"):
        pool_reports([{"methods": {"nn": good}}, {"methods": {"nn": 3}}], ["a.json", "b.json"])
    assert pool_reports([{"methods": {"nn": good | {"jitter": float("nan")}}}])["frames"] == 10  # NaN: not computed
    path = tmp_path / "frames_x.json"
    path.write_text(json.dumps({"methods": {"nn": good | {"frames": "x"}}}))
    r = subprocess.run(EVALUATE + ["--pool", str(path)], capture_output=True, text=True, timeout=120)
    assert r.returncode == 1 and f"error: {path}: method 'nn': frames is 'x'" in r.stderr
    assert "Traceback" not in r.stderr


def test_pool_reports_weighs_folds_by_frames(tmp_path):
    """Two real evaluations (two held-out clips, cut to different lengths) pooled: each metric is
    the frame-weighted mean, as one evaluation over both clips' frames would give; each fold keeps
    its own ratios and ``worst`` the highest; the script pools saved reports the same way."""
    from kinect_synth_addon.core.evaluation import pool_reports

    db = small_db(tmp_path)
    clips = held_out_clips()[:2]
    reps = [evaluate([], [c], db=db, log=lambda s: None, max_frames=n) for c, n in zip(clips, (60, 150))]
    frames = [r["frames"] for r in reps]
    assert frames[0] != frames[1]
    pooled = pool_reports(reps, ["a", "b"])
    assert pooled["frames"] == sum(frames)
    for m in ("nn", "lwr", "local"):
        for k in ("euler_deg", "mpjpe_cm", "control_cm"):
            want = sum(r["methods"][m][k] * n for r, n in zip(reps, frames)) / sum(frames)
            assert pooled["methods"][m][k] == pytest.approx(want)
        assert pooled["methods"][m]["frames"] == sum(frames)
    assert pooled["ratios"]["local/nn"]["euler_deg"] == pytest.approx(
        pooled["methods"]["local"]["euler_deg"] / pooled["methods"]["nn"]["euler_deg"])
    assert pooled["folds"]["b"]["ratios"] == reps[1]["ratios"]
    assert pooled["worst"]["local/nn"]["mpjpe_cm"] == max(r["ratios"]["local/nn"]["mpjpe_cm"] for r in reps)
    # through the script, from saved reports
    paths = []
    for name, r in zip(("fold_a", "fold_b"), reps):
        paths.append(tmp_path / f"{name}.json")
        paths[-1].write_text(json.dumps(r))
    out = tmp_path / "pooled.json"
    cmd = [sys.executable, str(ROOT / "scripts" / "evaluate.py"), "--pool", *map(str, paths), "--json", str(out)]
    r = subprocess.run(cmd, capture_output=True, text=True, timeout=120)
    assert r.returncode == 0, r.stderr
    assert "fold_a" in r.stdout and "worst fold" in r.stdout
    saved = json.loads(out.read_text())
    assert saved["methods"]["local"]["euler_deg"] == pytest.approx(pooled["methods"]["local"]["euler_deg"])
    # a file that is not a report is named, without a traceback
    (tmp_path / "notes.json").write_text('{"methods": {}}')
    (tmp_path / "broken.json").write_text("{")
    for bad, what in (("notes.json", "not an evaluation report"), ("broken.json", "not JSON")):
        r = subprocess.run(cmd[:3] + [str(paths[0]), str(tmp_path / bad)], capture_output=True, text=True,
                           timeout=120)
        assert r.returncode == 1 and bad in r.stderr and what in r.stderr and "Traceback" not in r.stderr
    with pytest.raises(KinectSynthError, match="no reports"):
        pool_reports([])


def test_evaluation_searches_as_the_product_does(tmp_path):
    """The bake and live build no neighbour graph (a full k-d search every frame), so by
    default neither does the evaluation; ``use_graph=True`` measures the graph search."""
    from kinect_synth_addon.blender.pipeline import make_synthesizer

    db = small_db(tmp_path)
    clip = held_out_clips()[:1]
    assert make_synthesizer(db).graph is None
    full = evaluate([], clip, db=db, methods=("local",), log=lambda s: None, max_frames=90)
    graph = evaluate([], clip, db=db, methods=("local",), log=lambda s: None, max_frames=90, use_graph=True)
    assert full["settings"]["use_graph"] is False and graph["settings"]["use_graph"] is True
    assert full["frames"] == graph["frames"]
    # the two searches are different engines: they do not give the same poses
    assert full["methods"]["local"]["euler_deg"] != graph["methods"]["local"]["euler_deg"]
