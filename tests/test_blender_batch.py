"""scripts/batch_bake.py as a subprocess (bpy module): a good real recording and a corrupt one."""

import os
import signal
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from conftest import require_data
from kinect_synth_addon.core.naming import JOINTS
from kinect_synth_addon.core.rotations import quat_to_matrix, rotvec_to_matrix
from kinect_synth_addon.sources.oni import write_oni

ROOT = Path(__file__).resolve().parents[1]


def _keys(fc):
    co = np.empty(2 * len(fc.keyframe_points), dtype=np.float32)
    fc.keyframe_points.foreach_get("co", co)
    return co.reshape(-1, 2)


def test_batch_bake_good_and_corrupt(bpy, tmp_path):
    good = require_data("kinect", "utkinect", "joints_s01_e01.txt")
    db_src = require_data("mocap", "cmu", "asfamc")
    # a corrupt take: a real recording's first lines, then binary junk
    bad = tmp_path / "joints_s99_e01.txt"
    bad.write_bytes(good.read_bytes()[:3000] + np.random.default_rng(0).bytes(2000))
    out = tmp_path / "out" / "takes.blend"
    cache = tmp_path / "cache"
    cache.mkdir()
    env = dict(os.environ, HOME=str(tmp_path))
    r = subprocess.run(
        [sys.executable, str(ROOT / "scripts" / "batch_bake.py"), "--input", str(good), str(bad),
         "--output", str(out), "--db", str(db_src), "--db-cache", str(cache), "--action-name", "take_{name}"],
        capture_output=True, text=True, env=env, timeout=600)
    log = r.stdout + r.stderr
    assert r.returncode == 1, log
    assert f"[2/2] {bad.name}: FAILED" in log and str(bad) in log and "binary data" in log
    assert f"[1/2] {good.name}: Action 'take_joints_s01_e01'" in log
    assert "1 of 2 input(s) failed: joints_s99_e01.txt" in log
    assert out.is_file()

    # the saved file holds the good take's Action, keyed with the engine's synthesized poses
    from kinect_synth_addon.blender import pipeline
    from kinect_synth_addon.blender.bake import action_fcurves

    db = pipeline.load_database([db_src], cache)  # the cache the script wrote
    motion = pipeline.take_from_file(good, db=db, method="local")  # the script's default joints (auto)
    bpy.ops.wm.open_mainfile(filepath=str(out))
    assert [a.name for a in bpy.data.actions] == ["take_joints_s01_e01"]
    action = bpy.data.actions["take_joints_s01_e01"]
    assert action.use_fake_user
    rig = [o for o in bpy.data.objects if o.type == "ARMATURE"][0]
    assert rig.animation_data.action == action
    curves = {(fc.data_path, fc.array_index): fc for fc in action_fcurves(action, rig)}
    assert len(curves) == 119
    T = len(motion)
    q = np.stack([np.stack([_keys(curves[(f'pose.bones["{j}"].rotation_quaternion', i)])[:, 1] for i in range(4)], -1)
                  for j in JOINTS], 1)
    assert q.shape == (T, 29, 4)
    B = np.array([np.array(rig.data.bones[j].matrix_local.to_3x3()) for j in JOINTS])
    R_keyed = np.einsum("jab,tjbc,jdc->tjad", B, quat_to_matrix(q), B)
    np.testing.assert_allclose(R_keyed, rotvec_to_matrix(motion.rotvecs), atol=1e-5)
    loc = np.stack([_keys(curves[('pose.bones["root"].location', i)])[:, 1] for i in range(3)], -1)
    np.testing.assert_allclose(np.array(rig.data.bones["root"].head_local) + loc @ B[0].T, motion.root_pos, atol=1e-5)

    # the bake smooths the take (zero phase); --no-smooth / smooth=False gives the live path's poses
    from kinect_synth_addon.core.metrics import jitter

    # a Kinect take (camera at z = 0) is put on the floor: the pelvis about a metre up, not at camera height
    assert 0.7 < np.median(motion.root_pos[:, 2]) < 1.2
    raw = pipeline.take_from_file(good, db=db, method="local", smooth=False)
    assert motion.meta["smoothed"] and not raw.meta["smoothed"] and len(raw) == T
    fk = motion.skeleton.fk
    assert jitter(fk(motion.root_pos, motion.rotvecs)) < 0.5 * jitter(fk(raw.root_pos, raw.rotvecs))

    # joints "auto": a recording drives the body by every joint its sensor gives, which fits the
    # sensor far better than the paper's six (a mocap stand-in keeps the six)
    from kinect_synth_addon.core.control import level_to_floor
    from kinect_synth_addon.core.evaluation import sensor_fit_metrics
    from kinect_synth_addon.core.naming import KINECT_V1_JOINTS, PAPER_SIX

    assert pipeline.joint_set("auto") == KINECT_V1_JOINTS and pipeline.joint_set("auto", sensor=False) == PAPER_SIX
    seq = level_to_floor(pipeline.load_signal(good), db)
    six = pipeline.take_from_file(good, db=db, joints="six", method="local")
    fit_auto = sensor_fit_metrics(seq, motion, motion.skeleton)["fit_cm"]
    fit_six = sensor_fit_metrics(seq, six, six.skeleton)["fit_cm"]
    assert fit_auto < 0.7 * fit_six  # (the full default database: 3.3 against 7.6 cm on this take)


def test_batch_bake_usage_error(tmp_path):
    r = subprocess.run([sys.executable, str(ROOT / "scripts" / "batch_bake.py"), "--output", str(tmp_path / "x.blend")],
                       capture_output=True, text=True, env=dict(os.environ, HOME=str(tmp_path)), timeout=120)
    assert r.returncode == 2 and "--input" in r.stderr
    r = subprocess.run([sys.executable, str(ROOT / "scripts" / "batch_bake.py"), "--input", str(tmp_path),
                        "--output", str(tmp_path / "x.blend"), "--smooth-strength", "0"],
                       capture_output=True, text=True, env=dict(os.environ, HOME=str(tmp_path)), timeout=120)
    assert r.returncode == 2 and "--smooth-strength" in r.stderr and "smoothing strength '0'" in r.stderr
    r = subprocess.run([sys.executable, str(ROOT / "scripts" / "batch_bake.py"), "--input", str(tmp_path),
                        "--output", str(tmp_path / "x.blend"), "--quality", "best"],
                       capture_output=True, text=True, env=dict(os.environ, HOME=str(tmp_path)), timeout=120)
    assert r.returncode == 2 and "--quality" in r.stderr and "'best'" in r.stderr and "draft" in r.stderr


def test_rig_options_without_their_rig_are_refused(tmp_path):
    """--bone-map, --root-motion, --bake-onto or --target-object without --target-rig (and --rig-object
    without --rig) would bake onto the sample rig with the option ignored: a usage error instead, also
    when the value given is the default ("--bone-map auto"), as is giving both --rig and --target-rig, or
    --no-smooth and --smooth-strength (one of them would be ignored)."""
    rec = require_data("kinect", "utkinect", "joints_s01_e01.txt")
    base = [sys.executable, str(ROOT / "scripts" / "batch_bake.py"), "--input", str(rec), "--output",
            str(tmp_path / "o.blend")]
    for args, said in ((["--bone-map", "mixamo"], "--bone-map needs --target-rig"),
                       (["--root-motion", "ground"], "--root-motion needs --target-rig"),
                       (["--bake-onto", "controls"], "--bake-onto needs --target-rig"),
                       (["--target-object", "Hero"], "--target-object needs --target-rig"),
                       (["--rig-object", "Armature"], "--rig-object needs --rig"),
                       (["--rig", "a.blend", "--target-rig", "b.blend"], "--rig and --target-rig: give one"),
                       # given as their default values, they still ask for a character that is not there
                       (["--bone-map", "auto"], "--bone-map needs --target-rig"),
                       (["--root-motion", "auto"], "--root-motion needs --target-rig"),
                       (["--bake-onto", "auto"], "--bake-onto needs --target-rig"),
                       (["--no-smooth", "--smooth-strength", "2"], "--no-smooth and --smooth-strength: give one")):
        r = subprocess.run(base + args, capture_output=True, text=True, env=dict(os.environ, HOME=str(tmp_path)),
                           timeout=120)
        assert r.returncode == 2 and said in r.stderr, r.stdout + r.stderr
    assert not (tmp_path / "o.blend").exists()


def test_a_draft_bake_solves_the_take_once(tmp_path):
    """Quality "draft" bakes in one forward pass: no posture pass (its progress never measures the
    posture) and no backward pass (the final bake solves the take three times), keys that differ
    from the final bake's; an unknown quality is refused by name before any work."""
    from kinect_synth_addon.blender import pipeline
    from kinect_synth_addon.core.errors import KinectSynthError
    from kinect_synth_addon.core.synthesis import Synthesizer

    from engine_data import held_out_clips, small_db

    db = small_db(tmp_path / "db")
    src = held_out_clips()[0]  # a real mocap clip as stand-in performer
    steps, current = {}, [None]
    orig = Synthesizer.step

    def counting(self, frame):
        steps[current[0]] = steps.get(current[0], 0) + 1
        return orig(self, frame)

    runs = {}
    from kinect_synth_addon.core import synthesis

    fork = synthesis._fork_context
    synthesis._fork_context = lambda: None  # every step in this process, where they are counted
    Synthesizer.step = counting
    try:
        for q in ("final", "draft"):
            current[0] = q
            msgs = []
            m = pipeline.take_from_file(src, db=db, quality=q, progress=lambda f, msg="": msgs.append(msg))
            runs[q] = (m, msgs)
    finally:
        Synthesizer.step = orig
        synthesis._fork_context = fork
    final, draft = runs["final"][0], runs["draft"][0]
    assert len(final) == len(draft) and np.isfinite(draft.rotvecs).all()
    assert any("posture" in msg for msg in runs["final"][1])
    assert not any("posture" in msg for msg in runs["draft"][1])
    assert any("backwards" in msg for msg in runs["final"][1])
    assert not any("backwards" in msg for msg in runs["draft"][1])
    # calibration steps the same frames for both; the take itself is solved three times, or once
    assert steps["final"] - steps["draft"] == 2 * len(final)
    assert not np.allclose(final.rotvecs, draft.rotvecs, atol=1e-3)
    with pytest.raises(KinectSynthError, match="bake quality 'best': choose from final, draft"):
        pipeline.take_from_file(src, db=db, quality="best")


def test_a_bad_frame_keeps_the_take_before_it(tmp_path):
    """A recording with a bad line in the middle bakes the frames before it, and says so (the file and
    line, in the take's warnings and in the batch's log); a take with nothing to keep is still an error."""
    from kinect_synth_addon.blender import pipeline
    from kinect_synth_addon.core.errors import KinectSynthError
    from kinect_synth_addon.sources.recordings import load_recording
    from kinect_synth_addon.sources.ksynth_format import save_recording

    from engine_data import hdm05_files

    good = load_recording(require_data("kinect", "utkinect", "joints_s01_e01.txt"))
    rec = save_recording(good, tmp_path / "take.csv")
    lines = rec.read_text().splitlines(keepends=True)
    first = next(i for i, s in enumerate(lines) if s[:1].isdigit())  # the first frame's line
    bad_line = first + 101  # frame 101 (lines count from 1)
    lines[bad_line - 1] = lines[bad_line - 1].replace(",", ",abc,", 1)
    bad = tmp_path / "take_bad.csv"
    bad.write_text("".join(lines))
    with pytest.raises(KinectSynthError, match=f"take_bad.csv:{bad_line}:"):
        load_recording(bad)  # the reader alone refuses it ...
    seq = pipeline.load_signal(bad)  # ... the bake keeps the 100 frames before it, on the 30 fps timeline
    kept = good.timestamps[99] - good.timestamps[0]
    assert abs(seq.timestamps[-1] - seq.timestamps[0] - kept) < 1 / 30 + 1e-9
    assert any(f"take_bad.csv:{bad_line}:" in w and "kept the 100 frames" in w for w in seq.meta["warnings"])

    untracked = tmp_path / "untracked.csv"
    nan = good.positions.copy()
    nan[:] = np.nan
    from kinect_synth_addon.core.signal import SkeletonSequence

    save_recording(SkeletonSequence(good.timestamps[:20], nan[:20], np.zeros((20, nan.shape[1])), good.joint_names,
                                    "", good.fps, {}), untracked)
    with pytest.raises(KinectSynthError, match="untracked.csv: no joint is tracked in any of its 20 frames"):
        pipeline.load_signal(untracked)

    db_src = hdm05_files(("bd",), per_pattern=1)
    out = tmp_path / "out.blend"
    r = subprocess.run([sys.executable, str(ROOT / "scripts" / "batch_bake.py"), "--input", str(bad), str(untracked),
                        "--output", str(out), "--db", *map(str, db_src), "--db-cache", str(tmp_path / "cache"),
                        "--quality", "draft"],
                       capture_output=True, text=True, env=dict(os.environ, HOME=str(tmp_path)), timeout=600)
    log = r.stdout + r.stderr
    assert r.returncode == 1, log  # the untracked take failed
    assert "[1/2] take_bad.csv: Action 'take_bad', frames 1-" in log
    assert f"[1/2] take_bad.csv: warning: {bad}:{bad_line}:" in log
    assert "1 take(s) baked with warnings (see above): take_bad.csv" in log
    assert "[2/2] untracked.csv: FAILED" in log and "no joint is tracked" in log
    assert out.is_file()


def test_batch_bake_checks_its_arguments_before_any_work(tmp_path):
    """A frame rate out of range, an output that cannot be written, a rig that is not a .blend and a
    recording in clip mode are each said at once: no database is loaded, nothing is written."""
    rec = require_data("kinect", "utkinect", "joints_s01_e01.txt")
    env = dict(os.environ, HOME=str(tmp_path))

    def run(*args):
        r = subprocess.run([sys.executable, str(ROOT / "scripts" / "batch_bake.py"), "--input", str(rec), *args],
                           capture_output=True, text=True, env=env, timeout=300)
        return r.returncode, r.stdout + r.stderr

    out = str(tmp_path / "o.blend")
    for fps in ("0", "nan", "5000"):
        rc, log = run("--output", out, "--fps", fps)
        assert rc == 2 and f"argument --fps: {fps}: a frame rate is between 1 and 1000" in log, log
    (tmp_path / "file").write_text("not a folder")
    rc, log = run("--output", str(tmp_path / "file" / "o.blend"))
    assert rc == 1 and "cannot be made:" in log and "is a file, not a folder" in log and "database" not in log, log
    rc, log = run("--output", str(tmp_path))
    assert rc == 1 and f"--output {tmp_path}: a folder, not a file" in log, log
    junk = tmp_path / "rig.blend"
    junk.write_text("not a blend file")
    for opt, what in (("--rig", "rig"), ("--target-rig", "target rig")):
        rc, log = run("--output", out, opt, str(junk))
        assert rc == 1 and f"{junk}: {what} file is not a .blend Blender can open" in log, log
        assert "Traceback" not in log
    rc, log = run("--output", out, "--mode", "clip")
    assert rc == 1 and "mode 'clip' needs a mocap clip" in log and "database" not in log, log
    db = _small_db_args(tmp_path)
    for opt, value, said in (("--joints", "Head,Elbow", "unknown control joint(s) Elbow"),
                             ("--noise-cm", "nan", "'nan' is not a number >= 0")):
        rc, log = run("--output", out, *db, opt, value)
        assert rc == 2 and f"argument {opt}: {said}" in log and "database" not in log, log
    empty = tmp_path / "no_clips"
    empty.mkdir()
    for src, said in ((tmp_path / "missing", f"database source {tmp_path / 'missing'} does not exist"),
                      (empty, f"--db {empty}: no motion files (.bvh, .amc) there")):
        rc, log = run("--output", out, "--db", str(src))
        assert rc == 1 and said in log and "loading the motion database" not in log, log
    rc, log = run("--output", out, *db[:-1], str(tmp_path / "file" / "cache"))  # a cache under a file
    assert rc == 1 and f"--db-cache {tmp_path / 'file' / 'cache'}: cannot be made: {tmp_path / 'file'} is a file" \
        in log and "loading the motion database" not in log, log
    assert not (tmp_path / "o.blend").exists()


def test_a_database_that_cannot_be_loaded_is_said_once(tmp_path):
    """Without the data folder the default database cannot be loaded: the batch says so once and stops,
    rather than trying again (and failing the same way) for every take of the folder."""
    msr = require_data("kinect", "msr-action3d", "real_world_coordinates")
    takes = [msr / "a01_s01_e01_skeleton3D.txt", msr / "a02_s01_e01_skeleton3D.txt"]
    r = subprocess.run([sys.executable, str(ROOT / "scripts" / "batch_bake.py"), "--input", *map(str, takes),
                        "--output", str(tmp_path / "o.blend")], capture_output=True, text=True, timeout=300,
                       env=dict(os.environ, HOME=str(tmp_path), KINECT_SYNTH_DATA=str(tmp_path / "no_data")))
    log = r.stdout + r.stderr
    assert r.returncode == 1, log
    assert log.count("loading the motion database") == 1 and log.count("does not exist") == 1, log
    assert (f"batch_bake: error: the motion database could not be loaded: data folder {tmp_path / 'no_data'} "
            "does not exist") in log
    assert f"the 2 input(s) from [1/2] {takes[0].name} on are not baked" in log
    assert "2 of 2 input(s) failed" in log and not (tmp_path / "o.blend").exists()



def test_a_database_cache_that_cannot_be_written_is_said_once(bpy, tmp_path, monkeypatch, capsys):
    """Any error loading the database (here the cache cannot be written after the build) is the same for
    every take: said once, not the database rebuilt and the error repeated as each take's "internal error"."""
    from kinect_synth_addon.blender import pipeline

    sys.path.insert(0, str(ROOT / "scripts"))
    try:
        import batch_bake
    finally:
        sys.path.remove(str(ROOT / "scripts"))
    calls = []

    def unwritable(*args, **kw):
        calls.append(args)
        raise PermissionError(13, "Permission denied", str(tmp_path / "cache" / "motiondb.npz"))

    monkeypatch.setattr(pipeline, "load_database", unwritable)
    msr = require_data("kinect", "msr-action3d", "real_world_coordinates")
    takes = [msr / "a01_s01_e01_skeleton3D.txt", msr / "a02_s01_e01_skeleton3D.txt"]
    rc = batch_bake.run(["--input", *map(str, takes), "--output", str(tmp_path / "o.blend")])
    log = capsys.readouterr().out
    assert rc == 1 and len(calls) == 1, log
    assert ("batch_bake: error: the motion database could not be loaded: PermissionError: [Errno 13] Permission "
            "denied") in log and "internal error" not in log


def _small_db_args(tmp_path):
    from engine_data import hdm05_files

    return ["--db", *map(str, hdm05_files(("bd",), per_pattern=1)), "--db-cache", str(tmp_path / "cache")]


def test_a_folder_of_takes_is_searched_through_its_subfolders(bpy, tmp_path):
    """Takes in a shoot's subfolders (one per day) are baked, each shown by its path in the folder, so two
    takes of one file name are told apart, and the second's Action name (Blender's "X.001") is said; hidden
    folders are left out, a file given twice is baked once."""
    msr = require_data("kinect", "msr-action3d", "real_world_coordinates")
    name = "a01_s01_e01_skeleton3D.txt"
    shoot = tmp_path / "shoot"
    for day, src in (("day1", msr / name), ("day2", msr / "a02_s01_e01_skeleton3D.txt")):
        (shoot / day).mkdir(parents=True)
        (shoot / day / name).write_bytes(src.read_bytes())
    (shoot / "day2" / "sub").mkdir()
    v2 = require_data("kinect", "kinect-v2-labanotation", "Ges01_wavehand.csv")
    (shoot / "day2" / "sub" / v2.name).write_bytes(v2.read_bytes())
    (shoot / ".trash").mkdir()
    (shoot / ".trash" / name).write_bytes((msr / name).read_bytes())
    (shoot / "notes.txt").write_text("shot list\n")
    (shoot / "day1" / "take_07.txt").write_bytes(b"")  # a take the sensor never wrote
    depth = require_data("depth", "skeltrack")  # real depth frames, as an .oni of the shoot
    frames = np.stack([np.fromfile(f, dtype="<u2").reshape(480, 640) for f in sorted(depth.glob("depth-data-*"))[:3]])
    write_oni(shoot / "day1" / "depth.oni", frames, np.arange(3) * 33333)
    out = tmp_path / "takes.blend"
    r = subprocess.run([sys.executable, str(ROOT / "scripts" / "batch_bake.py"), "--input", str(shoot),
                        str(shoot / "day1" / name), "--output", str(out), *_small_db_args(tmp_path),
                        "--quality", "draft"],
                       capture_output=True, text=True, env=dict(os.environ, HOME=str(tmp_path)), timeout=600)
    log = r.stdout + r.stderr
    assert r.returncode == 0, log
    assert f"[1/3] day1/{name}: Action 'a01_s01_e01_skeleton3D'," in log
    assert f"[2/3] day2/{name}: Action 'a01_s01_e01_skeleton3D.001'," in log
    assert (f"[2/3] day2/{name}: warning: another take is named 'a01_s01_e01_skeleton3D' already: this one is "
            "'a01_s01_e01_skeleton3D.001'") in log
    assert "[3/3] day2/sub/Ges01_wavehand.csv: Action 'Ges01_wavehand'," in log
    assert f"skipped {shoot / 'notes.txt'}: not a recognised recording" in log and ".trash" not in log
    assert f"skipped {shoot / 'day1' / 'take_07.txt'}: an empty file" in log  # each for what it is
    assert (f"skipped {shoot / 'day1' / 'depth.oni'}: OpenNI .oni recording (depth/colour streams; skeletons need "
            "the OpenNI2 source") in log and "no skeleton frames to bake" in log
    bpy.ops.wm.open_mainfile(filepath=str(out))
    sources = {a.name: a["kinect_synth_source"] for a in bpy.data.actions}
    assert sources == {"a01_s01_e01_skeleton3D": str(shoot / "day1" / name),
                       "a01_s01_e01_skeleton3D.001": str(shoot / "day2" / name),
                       "Ges01_wavehand": str(shoot / "day2" / "sub" / v2.name)}


@pytest.mark.parametrize("sig", [signal.SIGINT, signal.SIGTERM])
def test_an_interrupted_batch_saves_the_takes_baked_before_it(bpy, tmp_path, sig):
    """Ctrl-C (SIGINT, to the whole process group as a terminal sends it, the engine's forked workers
    too) or a farm's SIGTERM mid-folder: the takes baked before it are saved, the log says which take was
    interrupted and how many were not baked, the exit code is the shell's for that signal."""
    msr = require_data("kinect", "msr-action3d", "real_world_coordinates")
    first, long_take = msr / "a01_s01_e01_skeleton3D.txt", require_data("kinect", "utkinect", "joints_s01_e01.txt")
    out = tmp_path / "takes.blend"
    proc = subprocess.Popen([sys.executable, str(ROOT / "scripts" / "batch_bake.py"), "--input", str(first),
                             str(long_take), str(msr / "a02_s01_e01_skeleton3D.txt"), "--output", str(out),
                             *_small_db_args(tmp_path), "--quality", "draft"],
                            stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True, start_new_session=True,
                            env=dict(os.environ, HOME=str(tmp_path)))
    lines = []
    try:
        for line in proc.stdout:
            lines.append(line)
            if line.startswith("[1/3] "):  # the long second take is starting
                os.killpg(proc.pid, sig)
                break
        lines += proc.stdout.readlines()
        rc = proc.wait(timeout=120)
    finally:
        if proc.poll() is None:
            proc.kill()
    log = "".join(lines)
    assert rc == 128 + sig, log
    assert f"[1/3] {first.name}: Action 'a01_s01_e01_skeleton3D'" in log
    assert f"batch_bake: interrupted ({sig.name}): 2 of 3 input(s) not baked, from [2/3] {long_take.name} on" in log
    assert f"saved {out} with 1 Action(s)" in log and "Traceback" not in log
    bpy.ops.wm.open_mainfile(filepath=str(out))
    assert [a.name for a in bpy.data.actions] == ["a01_s01_e01_skeleton3D"]


def test_an_output_that_exists_is_said_to_be_replaced_and_kept_as_blend1(bpy, tmp_path):
    """Re-running onto the same .blend replaces it (the takes are not added to it): the log says so before
    any work and when it saves, and the replaced file is there as Blender's backup, takes.blend1."""
    clip = require_data("mocap", "cmu", "bvh", "02_01.bvh")
    out = tmp_path / "takes.blend"

    def run(name):
        r = subprocess.run([sys.executable, str(ROOT / "scripts" / "batch_bake.py"), "--input", str(clip),
                            "--output", str(out), "--mode", "clip", "--action-name", name],
                           capture_output=True, text=True, env=dict(os.environ, HOME=str(tmp_path)), timeout=300)
        assert r.returncode == 0, r.stdout + r.stderr
        return r.stdout + r.stderr

    log = run("first")
    assert "note:" not in log and "kept as" not in log, log
    log = run("second")
    assert (f"batch_bake: note: {out} exists: this batch's takes will replace it (they are not added to it); "
            "the file there now will be kept as takes.blend1") in log
    assert f"saved {out} with 1 Action(s)" in log and "the file it replaced is kept as takes.blend1" in log
    for path, names in ((out, ["second"]), (tmp_path / "takes.blend1", ["first"])):
        bpy.ops.wm.open_mainfile(filepath=str(path))
        assert [a.name for a in bpy.data.actions] == names


def test_progress_lines_say_the_time_elapsed_and_about_how_long_is_left(tmp_path):
    """Each take's line gives the batch's elapsed time and, but for the last, an estimate of the time left
    (by the length of the takes left: a long take costs more than a short one)."""
    import re

    msr = require_data("kinect", "msr-action3d", "real_world_coordinates")
    takes = [msr / f"a0{a}_s01_e01_skeleton3D.txt" for a in (1, 2, 3)]
    missing = tmp_path / "gone.txt"  # a take deleted since the list was made: failed, not a crash
    r = subprocess.run([sys.executable, str(ROOT / "scripts" / "batch_bake.py"), "--input", *map(str, takes),
                        str(missing),
                        "--output", str(tmp_path / "o.blend"), *_small_db_args(tmp_path), "--quality", "draft"],
                       capture_output=True, text=True, env=dict(os.environ, HOME=str(tmp_path)), timeout=600)
    log = r.stdout + r.stderr
    assert r.returncode == 1 and f"[4/4] gone.txt: FAILED: {missing}: no such file" in log, log
    for i, take in enumerate(takes, 1):
        left = r", about \d+:\d\d left" if i < 4 else ""
        assert re.search(rf"^\[{i}/4\] {take.name}: Action .*x real time\); elapsed \d+:\d\d{left}$", log, re.M), log


def test_two_takes_of_one_file_name_given_by_path_are_told_apart(tmp_path):
    """``--input day1/take.txt day2/take.txt``: each is shown by its path (its name alone would be the
    same), in its lines and in the summary of the failed."""
    msr = require_data("kinect", "msr-action3d", "real_world_coordinates")
    name = "a01_s01_e01_skeleton3D.txt"
    takes = []
    for day in ("day1", "day2"):
        (tmp_path / day).mkdir()
        takes.append(tmp_path / day / name)
    takes[0].write_bytes((msr / name).read_bytes())
    takes[1].write_bytes(b"\x00junk" * 100)
    r = subprocess.run([sys.executable, str(ROOT / "scripts" / "batch_bake.py"), "--input", *map(str, takes),
                        "--output", str(tmp_path / "o.blend"), *_small_db_args(tmp_path), "--quality", "draft"],
                       capture_output=True, text=True, env=dict(os.environ, HOME=str(tmp_path)), timeout=600)
    log = r.stdout + r.stderr
    assert r.returncode == 1, log
    assert f"[1/2] {takes[0]}: Action 'a01_s01_e01_skeleton3D'," in log and f"[2/2] {takes[1]}: FAILED" in log
    assert f"1 of 2 input(s) failed: {takes[1]}" in log


def test_a_long_take_and_database_build_say_how_far_they_are(bpy, tmp_path, monkeypatch, capsys):
    """Between a take's start and its line, progress lines (at most every PROGRESS_EVERY_S seconds: here
    every report) say how far the database build and the take's solve are."""
    import re

    sys.path.insert(0, str(ROOT / "scripts"))
    try:
        import batch_bake
    finally:
        sys.path.remove(str(ROOT / "scripts"))
    from kinect_synth_addon.blender import batch

    monkeypatch.setattr(batch, "PROGRESS_EVERY_S", 0.0)  # the batch itself, which the script runs
    take = require_data("kinect", "msr-action3d", "real_world_coordinates", "a01_s01_e01_skeleton3D.txt")
    rc = batch_bake.run(["--input", str(take), "--output", str(tmp_path / "o.blend"), *_small_db_args(tmp_path)])
    log = capsys.readouterr().out
    assert rc == 0, log
    assert re.search(r"^loading the motion database: \d+% loaded 1/6: HDM_bd_", log, re.M), log
    assert re.search(rf"^\[1/1\] {take.name}: \d+% measuring the posture \d+/107$", log, re.M), log
    assert re.search(rf"^\[1/1\] {take.name}: 100% synthesized 107/107, solved backwards 107/107$", log, re.M), log


def test_an_action_name_too_long_for_blender_is_said(bpy, tmp_path):
    """Blender cuts a name longer than it keeps (63 bytes before 5.0, 255 since): the log says the Action's
    name and why it is not the one asked for (not that another take had the name)."""
    clip = require_data("mocap", "cmu", "bvh", "02_01.bvh")
    name = "take_" + "x" * (63 if bpy.app.version < (5, 0, 0) else 255)
    r = subprocess.run([sys.executable, str(ROOT / "scripts" / "batch_bake.py"), "--input", str(clip), "--output",
                        str(tmp_path / "o.blend"), "--mode", "clip", "--action-name", name],
                       capture_output=True, text=True, env=dict(os.environ, HOME=str(tmp_path)), timeout=300)
    log = r.stdout + r.stderr
    assert r.returncode == 0, log
    assert f"[1/1] 02_01.bvh: warning: the name {name!r} is longer than Blender keeps: the Action is " in log, log
    assert "another take" not in log


def test_an_output_that_cannot_be_saved_at_the_end_keeps_the_takes_elsewhere(bpy, tmp_path, monkeypatch, capsys):
    """The output could be written when the batch began, not when it ends (here a folder took its place; on
    a farm, a full disk): the takes are saved in the temporary folder instead, the log says where and why,
    and the exit code is 1."""
    import tempfile

    from kinect_synth_addon.blender import pipeline

    sys.path.insert(0, str(ROOT / "scripts"))
    try:
        import batch_bake
    finally:
        sys.path.remove(str(ROOT / "scripts"))
    out = tmp_path / "takes.blend"
    real = pipeline.take_from_file

    def then_a_folder_takes_its_place(*args, **kw):
        out.mkdir(exist_ok=True)
        return real(*args, **kw)

    monkeypatch.setattr(pipeline, "take_from_file", then_a_folder_takes_its_place)
    monkeypatch.setattr(tempfile, "tempdir", str(tmp_path / "tmp"))
    (tmp_path / "tmp").mkdir()
    clip = require_data("mocap", "cmu", "bvh", "02_01.bvh")
    rc = batch_bake.run(["--input", str(clip), "--output", str(out), "--mode", "clip"])
    log = capsys.readouterr().out
    spare = tmp_path / "tmp" / f"takes-unsaved-{os.getpid()}.blend"
    assert rc == 1, log
    assert f"batch_bake: error: {out} could not be saved (Cannot save blend file, path \"{out}\" is a directory); " \
        f"the 1 Action(s) are saved in {spare} instead" in log, log
    bpy.ops.wm.open_mainfile(filepath=str(spare))
    assert [a.name for a in bpy.data.actions] == ["02_01"]


def test_an_output_without_the_blend_suffix_is_saved_with_it(bpy, tmp_path):
    """``--output takes`` was saved as a file named ``takes``, which Blender's file browser does not show as a
    .blend: it is saved as takes.blend, as Save As names it, and the log says so before any work. The check
    that the output is not the --target-rig file is of that name too: ``--output hero --target-rig
    hero.blend`` is refused before any work, the character's file untouched."""
    from kinect_synth_addon.blender import rig

    clip = require_data("mocap", "cmu", "bvh", "02_01.bvh")
    env = dict(os.environ, HOME=str(tmp_path))

    def run(*args):
        r = subprocess.run([sys.executable, str(ROOT / "scripts" / "batch_bake.py"), "--input", str(clip),
                            "--mode", "clip", *args], capture_output=True, text=True, env=env, timeout=300)
        return r.returncode, r.stdout + r.stderr

    rc, log = run("--output", str(tmp_path / "takes"))
    out = tmp_path / "takes.blend"
    assert rc == 0, log
    assert (f"batch_bake: note: --output {tmp_path / 'takes'} has no .blend suffix: the takes are saved as "
            f"{out}") in log, log
    assert f"saved {out} with 1 Action(s)" in log and not (tmp_path / "takes").exists()
    bpy.ops.wm.open_mainfile(filepath=str(out))
    assert [a.name for a in bpy.data.actions] == ["02_01"]

    bpy.ops.wm.read_factory_settings(use_empty=True)
    rig.build_rig(bpy.context, with_body=False)
    hero = tmp_path / "hero.blend"
    bpy.ops.wm.save_as_mainfile(filepath=str(hero))
    saved = hero.read_bytes()
    rc, log = run("--output", str(tmp_path / "hero"), "--target-rig", str(hero))
    assert rc == 1, log
    assert f"batch_bake: error: --output {hero} is the --target-rig file" in log and "[1/1]" not in log, log
    assert hero.read_bytes() == saved and not (tmp_path / "hero").exists()


def test_the_batch_says_which_constraints_and_drivers_override_its_keys(bpy, tmp_path):
    """As the panel's Bake does: an IK and a driver on bones the batch keys are applied after the Action, so
    the takes would not play as baked. The batch names them before any work and again at the end, on the
    Kinect Synth rig (--rig) and on a character (--target-rig, through its bone map); muted, nothing is said."""
    from kinect_synth_addon.blender import rig
    from test_blender_retarget import build_armature
    from test_retarget import mixamo_rig

    clip = require_data("mocap", "cmu", "bvh", "02_01.bvh")
    env = dict(os.environ, HOME=str(tmp_path))

    def rigged(name, build, ik_bone, driven_bone):
        bpy.ops.wm.read_factory_settings(use_empty=True)
        obj = build()
        goal = bpy.data.objects.new("hand_goal", None)
        bpy.context.scene.collection.objects.link(goal)
        ik = obj.pose.bones[ik_bone].constraints.new("IK")
        ik.target, ik.chain_count = goal, 2
        obj.pose.bones[driven_bone].driver_add("rotation_quaternion", 1).driver.expression = "0.3"
        path = tmp_path / f"{name}.blend"
        bpy.ops.wm.save_as_mainfile(filepath=str(path))
        ik.mute = True
        obj.animation_data.drivers[0].mute = True
        muted = tmp_path / f"{name}_muted.blend"
        bpy.ops.wm.save_as_mainfile(filepath=str(muted))
        return obj.name, path, muted

    def run(*args):
        r = subprocess.run([sys.executable, str(ROOT / "scripts" / "batch_bake.py"), "--input", str(clip),
                            "--mode", "clip", "--output", str(tmp_path / "o.blend"), *args],
                           capture_output=True, text=True, env=env, timeout=300)
        return r.returncode, r.stdout + r.stderr

    for opt, (name, path, muted), ik_bone, driven_bone in (
            ("--rig", rigged("rig", lambda: rig.build_rig(bpy.context, with_body=False), "lradius", "rhumerus"),
             "lradius", "rhumerus"),
            ("--target-rig", rigged("hero", lambda: build_armature(bpy, mixamo_rig(), "Hero"),
                                    "mixamorig:LeftForeArm", "mixamorig:RightArm"),
             "mixamorig:LeftForeArm", "mixamorig:RightArm")):
        rc, log = run(opt, str(path))
        assert rc == 0, log
        said = (f"2 constraint(s) or driver(s) override the keys on the bones they are on: {ik_bone} (IK), "
                f"{driven_bone} (a driver on rotation_quaternion); mute them to see the take as baked")
        before, _, after = log.partition("[1/1] 02_01.bvh: Action")
        assert f"batch_bake: warning: on {name!r}, {said}" in before, log
        assert f"batch_bake: warning: the 1 Action(s) on {name!r} do not play as baked: {said}" in after, log
        rc, log = run(opt, str(muted))
        assert rc == 0 and "override the keys" not in log, log


def test_the_time_left_is_estimated_by_the_takes_lengths_not_their_file_sizes(tmp_path):
    """A 120 fps BVH is a large file and a quick take (its work is its frames on the engine's 30 fps timeline):
    by file size, the 2.9 s CMU walk after a 3.5 s MSR take (7x its bytes) was estimated at 7x the first take's
    time. The estimate is by the takes' lengths, read without parsing their frames (the BVH's header, the
    recording's ends: each the loaded clip's length here), so it is the first take's time scaled by 2.9/3.5."""
    import re

    from kinect_synth_addon.blender import pipeline
    from kinect_synth_addon.core.motion import load_motion

    msr = require_data("kinect", "msr-action3d", "real_world_coordinates", "a01_s01_e01_skeleton3D.txt")
    bvh = require_data("mocap", "cmu", "bvh", "02_01.bvh")
    amc = require_data("mocap", "cmu", "asfamc", "35_01.amc")
    sixty = tmp_path / "sixty" / "33_01.amc"  # CMU's trial table lists 33_01 at 60 fps: the real clip so named
    sixty.parent.mkdir()
    sixty.write_bytes(amc.read_bytes())
    (sixty.parent / "33.asf").write_bytes((amc.parent / "35.asf").read_bytes())
    for clip in (bvh, amc, sixty,
                 require_data("mocap", "bandai", "dataset-1", "data", "dataset-1_kick_normal_001.bvh")):
        assert pipeline.take_seconds(clip) == pytest.approx(load_motion(clip).duration, abs=1e-9), clip
    assert pipeline.take_seconds(sixty) == pytest.approx(2 * pipeline.take_seconds(amc))
    first, second = pipeline.take_seconds(msr), pipeline.take_seconds(bvh)
    assert first == pytest.approx(3.533, abs=1e-3) and bvh.stat().st_size > 6 * msr.stat().st_size
    r = subprocess.run([sys.executable, str(ROOT / "scripts" / "batch_bake.py"), "--input", str(msr), str(bvh),
                        "--output", str(tmp_path / "o.blend"), *_small_db_args(tmp_path), "--quality", "draft"],
                       capture_output=True, text=True, env=dict(os.environ, HOME=str(tmp_path)), timeout=600)
    log = r.stdout + r.stderr
    assert r.returncode == 0, log
    m = re.search(rf"^\[1/2\] {msr.name}: Action .*, (\d+\.\d\d) s \(.*; elapsed \d+:\d\d, about (\d+):(\d\d) left$",
                  log, re.M)
    assert m, log
    took, left = float(m.group(1)), 60 * int(m.group(2)) + int(m.group(3))
    from kinect_synth_addon.blender.batch import time_left

    # by length: the fixed cost per take and the cost per second of take (one take done: the fit's prior)
    assert abs(left - time_left([(first, took)], [second])) <= 0.5 + 0.02, log  # (the clock shows whole seconds)


def test_the_time_left_counts_a_fixed_cost_per_take_and_a_cost_per_second_of_take(bpy, tmp_path):
    """Each take costs about a second whatever its length (the performer's calibration), so scaled by length
    alone the time left after short takes ran high: after two MSR takes (3.5 and 2.2 s of take, over a second
    each) the 70 s UTKinect take was estimated at 70 / 5.7 times their time (about 30 s; it takes a third of
    that).  The time is now fitted as a fixed cost per take plus a cost per second of take, by least squares
    over the takes done, leaning on a fixed cost of a second (at most half the quickest take's time) as much as
    on one take."""
    import re

    from kinect_synth_addon.blender import batch

    assert batch.time_left([], [10.0]) is None
    # takes that cost exactly 1 s + 0.1 s per second of take: the fit finds it
    assert batch.time_left([(10.0, 2.0), (20.0, 3.0), (30.0, 4.0)], [40.0, 50.0]) == pytest.approx(2 + 9.0)
    # one take: the fixed cost is the prior's (a second, at most half its time), the rest its length's
    assert batch.time_left([(3.5, 1.4)], [70.0]) == pytest.approx(0.7 + 70 * 0.7 / 3.5)
    assert batch.time_left([(3.5, 3.0)], [70.0, 2.0]) == pytest.approx(2 * 1.0 + 72 * 2.0 / 3.5)
    # a longer take that was quicker (noise) gives no negative cost per second: the fixed cost alone
    assert batch.time_left([(2.0, 3.0), (40.0, 1.0)], [100.0]) == pytest.approx((3.0 + 1.0 + 0.5) / 3)

    msr = require_data("kinect", "msr-action3d", "real_world_coordinates")
    takes = [msr / "a01_s01_e01_skeleton3D.txt", msr / "a02_s01_e01_skeleton3D.txt",
             require_data("kinect", "utkinect", "joints_s01_e01.txt")]
    lengths = batch.take_lengths([(f, f.name) for f in takes])
    assert lengths == pytest.approx([3.533, 2.2, 70.0], abs=1e-3)
    r = subprocess.run([sys.executable, str(ROOT / "scripts" / "batch_bake.py"), "--input", *map(str, takes),
                        "--output", str(tmp_path / "o.blend"), *_small_db_args(tmp_path), "--quality", "draft"],
                       capture_output=True, text=True, env=dict(os.environ, HOME=str(tmp_path)), timeout=600)
    log = r.stdout + r.stderr
    assert r.returncode == 0, log
    took = [float(re.search(rf"^\[{i}/3\] {f.name}: Action .*, (\d+\.\d\d) s \(", log, re.M).group(1))
            for i, f in enumerate(takes, 1)]
    m = re.search(rf"^\[2/3\] {takes[1].name}: Action .*; elapsed \d+:\d\d, about (\d+):(\d\d) left$", log, re.M)
    assert m, log
    left = 60 * int(m.group(1)) + int(m.group(2))
    fitted = batch.time_left(list(zip(lengths[:2], took[:2])), lengths[2:])
    assert abs(left - fitted) <= 0.5 + 0.1, log  # (the clock shows whole seconds; the times are logged rounded)
    by_length = sum(took[:2]) / sum(lengths[:2]) * lengths[2]  # the old estimate
    assert left < 0.7 * by_length, log
    assert abs(left - took[2]) < abs(by_length - took[2]), log  # nearer what the long take really took
