"""Baking (kinect_synth_addon/blender/bake.py + convert.py) with the bpy module, on real clips."""


import time

import numpy as np
import pytest

from conftest import require_data
from modal_ops import ModalStandIn, StatusContext, event
from kinect_synth_addon.core.motion import load_motion
from kinect_synth_addon.core.naming import JOINTS
from kinect_synth_addon.core.rotations import continuous_quats, quat_to_matrix, rotvec_to_matrix, rotvec_to_quat


def _curves(bpy, obj):
    from kinect_synth_addon.blender.bake import action_fcurves

    fcs = action_fcurves(obj.animation_data.action, obj)
    return {(fc.data_path, fc.array_index): fc for fc in fcs}


def _keys(fc):
    co = np.empty(2 * len(fc.keyframe_points), dtype=np.float32)
    fc.keyframe_points.foreach_get("co", co)
    return co.reshape(-1, 2)


def test_continuous_matches_core():
    from kinect_synth_addon.blender.convert import continuous

    rng = np.random.default_rng(3)
    q = rotvec_to_quat(rng.normal(size=(200, 29, 3)) * 2.0)
    q *= np.where(rng.random((200, 29, 1)) < 0.5, -1.0, 1.0)
    np.testing.assert_allclose(continuous(q), continuous_quats(q), atol=0)


def test_bake_operator_keys_every_dof_on_every_frame(addon):
    bpy = addon
    path = require_data("mocap", "cmu", "asfamc", "35_01.amc")
    motion = load_motion(path)
    scene = bpy.context.scene
    scene.render.fps, scene.render.fps_base = int(motion.fps), 1.0  # keys at the clip's own rate
    assert bpy.ops.ksynth.add_rig() == {"FINISHED"}
    s = scene.kinect_synth
    s.source_path = str(path)
    s.clip_mode = "clip"
    s.action_name = "walk_{name}"
    s.frame_start = 10
    assert bpy.ops.ksynth.bake() == {"FINISHED"}
    obj = s.target
    action = obj.animation_data.action
    assert action.name == "walk_35_01" and action.use_fake_user
    if bpy.app.version >= (4, 4, 0):
        assert obj.animation_data.action_slot is not None
        assert obj.animation_data.action_slot.target_id_type == "OBJECT"
    curves = _curves(bpy, obj)
    assert len(curves) == 29 * 4 + 3
    T = len(motion)
    frames = 10 + np.arange(T)
    for j in JOINTS:
        for i in range(4):
            fc = curves[(f'pose.bones["{j}"].rotation_quaternion', i)]
            assert fc.group.name == j
            np.testing.assert_array_equal(_keys(fc)[:, 0], frames)
    for i in range(3):
        np.testing.assert_array_equal(_keys(curves[('pose.bones["root"].location', i)])[:, 0], frames)

    # the keyed rotations are the engine's: B q_basis B^T == R_j for every joint and frame
    B = np.array([np.array(obj.data.bones[j].matrix_local.to_3x3()) for j in JOINTS])
    q = np.stack([np.stack([_keys(curves[(f'pose.bones["{j}"].rotation_quaternion', i)])[:, 1] for i in range(4)], -1)
                  for j in JOINTS], 1)  # (T, 29, 4)
    R_keyed = np.einsum("jab,tjbc,jdc->tjad", B, quat_to_matrix(q), B)
    np.testing.assert_allclose(R_keyed, rotvec_to_matrix(motion.rotvecs), atol=2e-6)
    dots = np.einsum("tji,tji->tj", q[1:], q[:-1])
    assert (dots > 0).all()  # sign-continuous for the Graph Editor
    loc = np.stack([_keys(curves[('pose.bones["root"].location', i)])[:, 1] for i in range(3)], -1)
    head = np.array(obj.data.bones["root"].head_local)
    np.testing.assert_allclose(head + loc @ B[0].T, motion.root_pos, atol=2e-6)

    # and the evaluated rig puts every joint where the engine's FK does (the rig has the engine's skeleton)
    P = motion.skeleton.fk(motion.root_pos, motion.rotvecs)
    from kinect_synth_addon.core.skeleton import default_skeleton

    P_ref = default_skeleton().fk(motion.root_pos, motion.rotvecs)
    for t in (0, T // 2, T - 1):
        scene.frame_set(int(frames[t]))
        got = np.array([obj.pose.bones[j].head for j in JOINTS])
        np.testing.assert_allclose(got, P_ref[t], atol=1e-5)
    assert P.shape == P_ref.shape


def test_bake_resamples_to_scene_rate_and_reports_errors(addon):
    bpy = addon
    path = require_data("mocap", "cmu", "bvh", "02_01.bvh")
    motion = load_motion(path).resampled(30.0)
    scene = bpy.context.scene
    scene.render.fps, scene.render.fps_base = 30, 1.0
    bpy.ops.ksynth.add_rig()
    s = scene.kinect_synth
    s.source_path = str(path)
    s.clip_mode = "clip"
    s.frame_start, s.frame_end = 1, 60
    s.use_frame_end = True  # End Frame on: up to End only
    assert bpy.ops.ksynth.bake() == {"FINISHED"}
    curves = _curves(bpy, s.target)
    k = _keys(curves[('pose.bones["lfemur"].rotation_quaternion', 0)])
    np.testing.assert_array_equal(k[:, 0], np.arange(1, 61))
    qw = np.abs(rotvec_to_quat(motion.rotvecs[:60, JOINTS.index("lfemur")])[:, 0])
    np.testing.assert_allclose(np.abs(k[:, 1]), qw, atol=1e-6)  # w is basis-invariant

    # a bad file: an error report (RuntimeError from a script), nothing new baked
    n_actions = len(bpy.data.actions)
    s.source_path = str(path.with_name("does_not_exist.bvh"))
    with pytest.raises(RuntimeError, match="does_not_exist.bvh"):
        bpy.ops.ksynth.bake()
    assert len(bpy.data.actions) == n_actions


def test_world_space_follows_moved_armature(addon):
    bpy = addon
    from kinect_synth_addon.blender.bake import bake_motion
    from kinect_synth_addon.blender.rig import build_rig
    from kinect_synth_addon.core.skeleton import default_skeleton

    motion = load_motion(require_data("mocap", "cmu", "asfamc", "35_01.amc")).slice(0, 60)
    obj = build_rig(bpy.context)
    obj.location = (1.0, -2.0, 0.5)
    obj.rotation_euler = (0.0, 0.0, 0.7)
    bpy.context.view_layer.update()
    bake_motion(obj, motion, "world", 1, world_space=True)
    P = default_skeleton().fk(motion.root_pos, motion.rotvecs)
    for t in (0, 59):
        bpy.context.scene.frame_set(t + 1)
        M = np.array(obj.matrix_world)
        got = np.array([(M @ np.r_[np.array(obj.pose.bones[j].head), 1.0])[:3] for j in JOINTS])
        np.testing.assert_allclose(got, P[t], atol=1e-5)


def test_bad_poses_are_refused(addon):
    bpy = addon
    from kinect_synth_addon.blender.bake import bake_poses
    from kinect_synth_addon.blender.rig import build_rig
    from kinect_synth_addon.core.errors import KinectSynthError

    obj = build_rig(bpy.context)
    rv = np.zeros((5, 29, 3))
    rv[3, 4] = np.nan
    with pytest.raises(KinectSynthError, match="pose 3"):
        bake_poses(obj, np.zeros((5, 3)), rv, "bad")
    with pytest.raises(KinectSynthError, match="no frames"):
        bake_poses(obj, np.zeros((0, 3)), np.zeros((0, 29, 3)), "empty")


def _action_keys(bpy, obj, name):
    from kinect_synth_addon.blender.bake import action_fcurves

    fcs = action_fcurves(bpy.data.actions[name], obj)
    return {(fc.data_path, fc.array_index): _keys(fc) for fc in fcs}


def test_the_panels_bake_synthesizes_in_a_worker_thread(addon, default_db):
    """What Bake does from the panel (a window: invoke): the scene is read on the main thread, the
    synthesis runs in BAKE_JOB's worker thread while the main thread keeps working in Blender, and the
    keys written at the end equal a synchronous bake's. A cancelled job keys nothing; a target removed
    meanwhile is named in the error. The panel's smoothing Strength and Quality reach the bake."""
    import threading
    import time

    from kinect_synth_addon.blender import operators, pipeline, prefs
    from kinect_synth_addon.core.errors import KinectSynthError

    bpy = addon
    scene = bpy.context.scene
    scene.render.fps, scene.render.fps_base = 30, 1.0
    bpy.ops.ksynth.add_rig()
    s = scene.kinect_synth
    s.source_path = str(require_data("mocap", "cmu", "asfamc", "49_18.amc"))  # a mocap stand-in performer
    s.clip_mode = "synth"
    pipeline.keep_database(default_db, prefs.db_sources(bpy.context, s), prefs.cache_path(bpy.context))  # the loaded database, as after Build
    s.action_name = "sync"
    assert bpy.ops.ksynth.bake() == {"FINISHED"}
    obj = s.target
    sync = _action_keys(bpy, obj, "sync")
    # the panel's smoothing Strength reaches the bake: 3x gives steadier keys
    s.action_name, s.smooth_strength = "smoother", 3.0
    assert bpy.ops.ksynth.bake() == {"FINISHED"}
    smoother = _action_keys(bpy, obj, "smoother")
    s.smooth_strength = 1.0

    def wobble(keys):
        return sum(np.abs(np.diff(k[:, 1], n=3)).sum() for (path, _), k in keys.items() if "rotation" in path)

    assert wobble(smoother) < 0.9 * wobble(sync)
    # and its Quality: Draft solves the take once (no posture pass), so its keys differ from Final's
    assert operators.bake_request(bpy.context)["quality"] == "final"
    s.action_name, s.bake_quality = "draft", "DRAFT"
    assert operators.bake_request(bpy.context)["quality"] == "draft"
    assert bpy.ops.ksynth.bake() == {"FINISHED"}
    draft = _action_keys(bpy, obj, "draft")
    s.bake_quality = "FINAL"
    assert draft.keys() == sync.keys()
    assert max(np.abs(draft[c][:, 1] - sync[c][:, 1]).max() for c in sync if "rotation" in c[0]) > 1e-3

    s.action_name = "worker"
    req = operators.bake_request(bpy.context)
    job = operators.BAKE_JOB
    workers = set()

    def work(cb, cancelled):
        def progress(f, msg=""):
            workers.add(threading.get_ident())
            cb(f, msg)

        return operators.bake_motion(req, progress=progress, cancel=cancelled)

    job.start(work, done_message=lambda m: f"{len(m)} frames")
    assert job.running and bpy.ops.ksynth.bake.poll() is False  # one bake at a time
    main_steps, seen = 0, set()
    while job.running:  # the main thread is free: it changes frames and reads the job's progress
        scene.frame_set(main_steps % 40 + 1)
        seen.add(round(job.progress, 1))
        main_steps += 1
        time.sleep(0.002)
    assert job.error is None, job.error
    assert workers and threading.get_ident() not in workers
    assert main_steps > 10 and len(seen) > 2 and job.progress == 1.0
    assert bpy.ops.ksynth.bake.poll() is True
    operators.bake_finish(req, job.result)
    worker = _action_keys(bpy, obj, "worker")
    assert worker.keys() == sync.keys()
    for key, k in sync.items():
        np.testing.assert_array_equal(worker[key], k)

    # cancelled: an error that says so, no result, nothing keyed
    n_actions = len(bpy.data.actions)
    s.action_name = "cancelled"
    req = operators.bake_request(bpy.context)
    job.start(lambda cb, cancelled: operators.bake_motion(req, progress=cb, cancel=cancelled))
    job.cancel.set()
    assert job.wait(120)
    assert job.result is None and "cancelled" in job.error
    assert len(bpy.data.actions) == n_actions

    # the target removed while the worker ran
    motion = operators.bake_motion(req)
    name = obj.name
    bpy.data.objects.remove(obj)
    with pytest.raises(KinectSynthError, match=f"{name}.*removed"):
        operators.bake_finish(req, motion)


def test_the_panels_bake_keeps_a_take_with_a_bad_frame_and_warns(addon, default_db, tmp_path, capfd):
    """A recording with a bad line bakes what came before it; the report is a warning naming the line."""
    from kinect_synth_addon.blender import pipeline, prefs
    from kinect_synth_addon.sources.ksynth_format import save_recording
    from kinect_synth_addon.sources.recordings import load_recording

    bpy = addon
    good = load_recording(require_data("kinect", "utkinect", "joints_s01_e01.txt"))
    lines = save_recording(good, tmp_path / "take.csv").read_text().splitlines(keepends=True)
    first = next(i for i, s in enumerate(lines) if s[:1].isdigit())
    lines[first + 60] = "0.5,oops\n"  # frame 61 of 545
    bad = tmp_path / "take_bad.csv"
    bad.write_text("".join(lines))
    scene = bpy.context.scene
    bpy.ops.ksynth.add_rig()
    s = scene.kinect_synth
    s.source_path, s.bake_quality, s.action_name = str(bad), "DRAFT", "kept"
    pipeline.keep_database(default_db, prefs.db_sources(bpy.context, s), prefs.cache_path(bpy.context))
    capfd.readouterr()
    assert bpy.ops.ksynth.bake() == {"FINISHED"}
    out = capfd.readouterr()
    assert f"take_bad.csv:{first + 61}:" in out.out + out.err and "kept the 60 frames" in out.out + out.err
    action = bpy.data.actions["kept"]
    kept_s = good.timestamps[59] - good.timestamps[0]  # 60 frames of a 7.5 fps recording, at the scene's rate
    fps = scene.render.fps / scene.render.fps_base
    assert abs((action.frame_range[1] - action.frame_range[0]) / fps - kept_s) < 2.0 / fps


def test_bake_keeps_the_hand_keyed_action_it_replaces(addon, tmp_path, capfd):
    """An Action keyed by hand (one user: the rig) is stashed in the NLA as Blender's own stash does
    (muted, so the take shows), the report says so, and it survives a save and reopen; the bake's own
    takes (fake users) are not stashed again."""
    bpy = addon
    bpy.ops.ksynth.add_rig()
    s = bpy.context.scene.kinect_synth
    rig = s.target
    rig.pose.bones["lhumerus"].rotation_mode = "QUATERNION"
    rig.pose.bones["lhumerus"].rotation_quaternion = (0.9, 0.3, 0.2, 0.1)
    rig.pose.bones["lhumerus"].keyframe_insert("rotation_quaternion", frame=1)
    blocking = rig.animation_data.action
    blocking.name = "Blocking"
    assert blocking.users == 1 and not blocking.use_fake_user
    old_slot = rig.animation_data.action_slot if bpy.app.version >= (4, 4, 0) else None
    s.source_path = str(require_data("mocap", "cmu", "asfamc", "35_01.amc"))
    s.clip_mode, s.frame_end, s.action_name = "clip", 20, "take"
    s.use_frame_end = True  # End Frame on: up to End only
    capfd.readouterr()
    assert bpy.ops.ksynth.bake() == {"FINISHED"}
    out = capfd.readouterr()
    assert "the previous Action 'Blocking' is kept in the NLA stash" in out.out + out.err
    ad = rig.animation_data
    assert ad.action.name == "take"
    tracks = list(ad.nla_tracks)
    assert [t.name for t in tracks] == ["[Action Stash]"] and tracks[0].mute
    strip = tracks[0].strips[0]
    assert strip.action == blocking
    if old_slot is not None:
        assert strip.action_slot == old_slot
    s.action_name = "take2"  # a take replacing a take: it has a fake user already, nothing more is stashed
    assert bpy.ops.ksynth.bake() == {"FINISHED"}
    assert len(ad.nla_tracks) == 1 and "take" in bpy.data.actions
    bpy.context.scene.frame_set(1)
    q_take = np.array(rig.pose.bones["lhumerus"].rotation_quaternion)

    name = rig.name
    path = tmp_path / "shot.blend"
    bpy.ops.wm.save_as_mainfile(filepath=str(path))
    bpy.ops.wm.open_mainfile(filepath=str(path))
    from kinect_synth_addon.blender.bake import action_fcurves

    blocking = bpy.data.actions.get("Blocking")
    assert blocking is not None and blocking.users == 1
    rig = bpy.data.objects[name]
    strip = rig.animation_data.nla_tracks["[Action Stash]"].strips[0]
    assert strip.action == blocking and rig.animation_data.action.name == "take2"
    w = {fc.array_index: fc.keyframe_points[0].co[1] for fc in action_fcurves(blocking)}
    assert w[1] == pytest.approx(0.3, abs=1e-6)  # the hand-set key
    bpy.context.scene.frame_set(1)  # the stash is muted: the rig shows the take
    np.testing.assert_allclose(np.array(rig.pose.bones["lhumerus"].rotation_quaternion), q_take, atol=1e-6)


def _tweak_a_strip(bpy, rig, name="Blocking"):
    """An Action of the rig's pushed down to an NLA strip, and the strip entered in tweak mode (Tab in the NLA
    Editor): the rig's active Action is then the strip's."""
    from kinect_synth_addon.blender.bake import bake_poses

    res = bake_poses(rig, np.zeros((5, 3)), np.zeros((5, 29, 3)), name)
    ad = rig.animation_data
    ad.nla_tracks.new().strips.new(name, 1, res.action)
    ad.action = None
    ad.use_tweak_mode = True
    assert ad.use_tweak_mode and ad.action == res.action
    return res.action


def test_bake_in_nla_tweak_mode_is_refused_and_changes_nothing(addon):
    """The rig's strip being edited in the NLA (tweak mode): its Action cannot be replaced, so Bake says so
    and what to do before any work, both when pressed and when a panel bake ends; no Action is made and the
    strip's is untouched.  Out of tweak mode the same bake goes through."""
    from kinect_synth_addon.blender import operators
    from kinect_synth_addon.blender.bake import action_fcurves
    from kinect_synth_addon.core.errors import KinectSynthError

    bpy = addon
    bpy.ops.ksynth.add_rig()
    s = bpy.context.scene.kinect_synth
    rig = s.target
    s.source_path = str(require_data("mocap", "cmu", "asfamc", "35_01.amc"))
    s.clip_mode, s.frame_end, s.action_name = "clip", 10, "take"
    s.use_frame_end = True  # End Frame on: up to End only
    req = operators.bake_request(bpy.context)
    motion = operators.bake_motion(req)
    strip_action = _tweak_a_strip(bpy, rig)
    n_actions, n_keys = len(bpy.data.actions), len(action_fcurves(strip_action)[0].keyframe_points)
    msg = (r"'KinectSynthRig' is in NLA tweak mode, editing the strip Action 'Blocking': exit tweak mode first "
           r"\(Tab in the NLA Editor\)")
    with pytest.raises(RuntimeError, match=msg):
        bpy.ops.ksynth.bake()
    with pytest.raises(KinectSynthError, match=msg):  # tweak mode entered while the panel's bake ran
        operators.bake_finish(req, motion)
    assert len(bpy.data.actions) == n_actions and "take" not in bpy.data.actions
    ad = rig.animation_data
    assert ad.use_tweak_mode and ad.action == strip_action
    assert len(action_fcurves(strip_action)[0].keyframe_points) == n_keys
    ad.use_tweak_mode = False
    assert bpy.ops.ksynth.bake() == {"FINISHED"} and ad.action.name == "take"


def test_a_deleted_target_is_not_baked(addon):
    """Deleting the armature leaves it alive in the Target field (a user): Bake refuses it, and so does the
    end of a panel bake whose armature was deleted meanwhile; nothing is keyed."""
    from kinect_synth_addon.blender import operators
    from kinect_synth_addon.core.errors import KinectSynthError

    bpy = addon
    bpy.ops.ksynth.add_rig()
    s = bpy.context.scene.kinect_synth
    rig = s.target
    s.source_path = str(require_data("mocap", "cmu", "asfamc", "35_01.amc"))
    s.clip_mode, s.frame_end = "clip", 10
    s.use_frame_end = True  # End Frame on: up to End only
    req = operators.bake_request(bpy.context)
    motion = operators.bake_motion(req)
    for o in bpy.context.scene.objects:
        o.select_set(o == rig)
    bpy.context.view_layer.objects.active = rig
    assert bpy.ops.object.delete() == {"FINISHED"}
    assert s.target == rig and rig.users > 0 and not rig.users_scene  # alive, in no scene
    n_actions = len(bpy.data.actions)
    with pytest.raises(RuntimeError, match=f"the target armature '{rig.name}' is not in this scene"):
        bpy.ops.ksynth.bake()
    with pytest.raises(KinectSynthError, match="is not in this scene"):
        operators.bake_finish(req, motion)
    assert len(bpy.data.actions) == n_actions and rig.animation_data is None


def test_bake_refuses_the_depth_sensor_source(addon):
    """With Depth Sensor as the source the file field is hidden: Bake must not bake the file it still holds."""
    from kinect_synth_addon.blender import operators
    from kinect_synth_addon.core.errors import KinectSynthError

    bpy = addon
    bpy.ops.ksynth.add_rig()
    s = bpy.context.scene.kinect_synth
    s.source_path = str(require_data("mocap", "cmu", "asfamc", "35_01.amc"))
    s.clip_mode, s.frame_end = "clip", 10
    s.use_frame_end = True  # End Frame on: up to End only
    s.source_kind = "SENSOR"
    assert bpy.ops.ksynth.bake.poll() is False
    with pytest.raises(RuntimeError, match="Bake works on a file; record a live take with Start/Stop"):
        bpy.ops.ksynth.bake()
    with pytest.raises(KinectSynthError, match="Bake works on a file"):
        operators.bake_request(bpy.context)
    assert s.target.animation_data is None
    s.source_kind = "FILE"
    assert bpy.ops.ksynth.bake.poll() is True and bpy.ops.ksynth.bake() == {"FINISHED"}


def test_an_unexpected_error_is_one_line_in_the_ui_not_a_traceback(addon, tmp_path, monkeypatch):
    """An error that is not a KinectSynthError (here a real one: the cache folder under a plain file) is
    reported as its type and message by Bake, Build and Start, with nothing left running."""
    from kinect_synth_addon.blender import live, operators

    bpy = addon
    blocker = tmp_path / "not_a_folder"
    blocker.write_text("")
    monkeypatch.setenv("KINECT_SYNTH_CACHE", str(blocker / "cache"))
    bpy.ops.ksynth.add_rig()
    s = bpy.context.scene.kinect_synth
    s.source_path = str(require_data("mocap", "cmu", "asfamc", "35_01.amc"))
    s.clip_mode, s.frame_end = "clip", 10
    s.use_frame_end = True  # End Frame on: up to End only
    for op in (bpy.ops.ksynth.bake, bpy.ops.ksynth.build_database, bpy.ops.ksynth.live_start):
        with pytest.raises(RuntimeError) as err:
            op()
        text = str(err.value)
        assert "NotADirectoryError: " in text and "not_a_folder" in text, text
        assert "Traceback" not in text and len(text.strip().splitlines()) == 1, text
    assert not operators.BAKE_JOB.running and not operators.DB_JOB.running and live.current() is None
    assert s.target.animation_data is None


def test_a_cancelled_modal_bake_stops_its_worker_and_timer(addon, default_db, tmp_path):
    """Blender calls cancel() on a running modal operator when a file is loaded or the window closes: the
    bake's worker is cancelled and its timer removed; the load_pre handler cancels a running bake too."""
    from kinect_synth_addon.blender import operators, pipeline, prefs

    bpy = addon
    bpy.ops.ksynth.add_rig()
    s = bpy.context.scene.kinect_synth
    s.source_path = str(require_data("mocap", "cmu", "asfamc", "49_18.amc"))
    s.clip_mode, s.bake_quality = "synth", "FINAL"
    pipeline.keep_database(default_db, prefs.db_sources(bpy.context, s), prefs.cache_path(bpy.context))
    job = operators.BAKE_JOB
    for how in ("cancel", "load"):
        req = operators.bake_request(bpy.context)
        job.start(lambda cb, cancelled: operators.bake_motion(req, progress=cb, cancel=cancelled))
        op = ModalStandIn(operators.KSYNTH_OT_bake, bpy)
        if how == "cancel":
            operators.KSYNTH_OT_bake.cancel(op, bpy.context)
            assert op._timer is None
        else:
            path = tmp_path / "other.blend"
            bpy.ops.wm.save_as_mainfile(filepath=str(path))
            bpy.ops.wm.open_mainfile(filepath=str(path))  # load_pre
        assert job.wait(60), how
        assert job.result is None and "cancelled" in job.error, (how, job.error)


def test_a_modal_operator_that_fails_ends_cleanly(addon):
    """An unexpected error inside the modal loop (here finishing a database build) is reported in one line,
    the timer removed and the job stopped."""
    from kinect_synth_addon.blender import operators

    bpy = addon
    op = ModalStandIn(operators.KSYNTH_OT_build_database, bpy)
    job = operators.DB_JOB
    assert not job.running
    job.error, job.result = None, object()  # a build that "ended" with no database: AttributeError in finish()
    res = operators.KSYNTH_OT_build_database.modal(op, bpy.context, event("TIMER"))
    assert res == {"CANCELLED"} and op._timer is None
    assert op.reports[-1][0] == {"ERROR"} and op.reports[-1][1].startswith("AttributeError: ")
    job.result = None


def test_no_default_data_points_at_the_preferences(addon, tmp_path, monkeypatch):
    """An installed extension has no data folder: the error says where to set the database in Blender
    (not only the environment variable and a script the zip does not hold)."""
    from kinect_synth_addon.blender import prefs

    bpy = addon
    clip = require_data("mocap", "cmu", "asfamc", "49_18.amc")
    bpy.ops.ksynth.add_rig()
    s = bpy.context.scene.kinect_synth
    s.source_path, s.clip_mode = str(clip), "synth"
    for data in (tmp_path / "nowhere", tmp_path):  # no data folder; one without mocap clips
        monkeypatch.setenv("KINECT_SYNTH_DATA", str(data))
        for op in (bpy.ops.ksynth.bake, bpy.ops.ksynth.build_database):
            with pytest.raises(RuntimeError, match=r"set Mocap Folder in the add-on's Preferences .*Sources in "
                                                   r"the Database panel"):
                op()
    s.db_sources = str(clip.parent)  # the Sources field is the way out
    assert prefs.db_sources(bpy.context, s) == [clip.parent]


def test_a_panel_bake_shows_its_progress_in_the_status_bar(addon, default_db):
    """The modal bake writes its progress to the status bar while the worker runs, and clears it at the end."""
    from kinect_synth_addon.blender import operators, pipeline, prefs

    bpy = addon
    bpy.ops.ksynth.add_rig()
    s = bpy.context.scene.kinect_synth
    s.source_path = str(require_data("mocap", "cmu", "asfamc", "49_18.amc"))
    s.clip_mode, s.bake_quality, s.action_name = "synth", "DRAFT", "status"
    pipeline.keep_database(default_db, prefs.db_sources(bpy.context, s), prefs.cache_path(bpy.context))

    ctx = StatusContext(bpy)
    op = ModalStandIn(operators.KSYNTH_OT_bake, bpy)
    op._req = operators.bake_request(bpy.context)
    req = op._req
    operators.BAKE_JOB.start(lambda cb, cancelled: operators.bake_motion(req, progress=cb, cancel=cancelled))
    timer = event("TIMER")
    result = {"PASS_THROUGH"}
    while result in ({"PASS_THROUGH"}, {"RUNNING_MODAL"}):  # the worker, then the keying on the main thread
        result = operators.KSYNTH_OT_bake.modal(op, ctx, timer)
        time.sleep(0.05)
    assert result == {"FINISHED"} and "status" in bpy.data.actions
    shown = [t for t in ctx.status if t]
    assert shown and all(t.startswith("Kinect Synth bake: ") and t.endswith("(Esc cancels)") for t in shown)
    assert ctx.status[-1] is None  # cleared


def test_bake_onto_a_rig_in_edit_mode_keys_its_edited_bones(addon):
    """An armature in Edit Mode holds its edits in edit bones its bones do not have yet: Bake keys the rest pose as
    edited (a bone rolled in Edit Mode, unsaved), not the one Edit Mode was entered with, and the rig is still in
    Edit Mode after, its edits kept; a bone renamed in Edit Mode is a clear error, not a KeyError."""
    bpy = addon
    from kinect_synth_addon.core.skeleton import default_skeleton

    path = require_data("mocap", "cmu", "asfamc", "35_01.amc")
    motion = load_motion(path).resampled(30.0).slice(0, 30)
    scene = bpy.context.scene
    scene.render.fps, scene.render.fps_base = 30, 1.0
    bpy.ops.ksynth.add_rig()
    s = scene.kinect_synth
    rig = s.target
    s.source_path, s.clip_mode, s.frame_end = str(path), "clip", 30
    s.use_frame_end = True  # End Frame on: up to End only
    bpy.ops.object.mode_set(mode="EDIT")
    rig.data.edit_bones["lfemur"].roll = 1.2  # the thigh's rest rotation changes, its joints stay
    assert bpy.ops.ksynth.bake() == {"FINISHED"}
    assert rig.mode == "EDIT" and rig.data.edit_bones["lfemur"].roll == pytest.approx(1.2)
    bpy.ops.object.mode_set(mode="OBJECT")
    P = default_skeleton().fk(motion.root_pos, motion.rotvecs)
    for t in (0, 15, 29):
        scene.frame_set(t + 1)
        got = np.array([rig.pose.bones[j].head for j in JOINTS])
        np.testing.assert_allclose(got, P[t], atol=1e-5)

    bpy.ops.object.mode_set(mode="EDIT")
    rig.data.edit_bones["lhumerus"].name = "upper_arm"
    with pytest.raises(RuntimeError) as err:
        bpy.ops.ksynth.bake()
    assert "KeyError" not in str(err.value) and "lhumerus" in str(err.value), err.value


def _rig_with_a_clip(bpy, frames=20):
    """The sample rig added, the CMU walk 35_01's first ``frames`` frames as its Bake source (clip mode, the scene
    at 30 fps): (the clip's path, the scene, the rig)."""
    path = require_data("mocap", "cmu", "asfamc", "35_01.amc")
    scene = bpy.context.scene
    scene.render.fps, scene.render.fps_base = 30, 1.0
    bpy.ops.ksynth.add_rig()
    s = scene.kinect_synth
    s.source_path, s.clip_mode, s.frame_end = str(path), "clip", frames
    s.use_frame_end = True  # End Frame on: up to End only
    return path, scene, s.target


def test_bake_says_which_constraints_and_drivers_override_its_keys(addon, capfd):
    """Blender applies a bone's constraints (an IK) and drivers after the Action: the baked bones do not follow
    the take (here the left arm 1 m off) and nothing said so. The report names them; muted ones are not named."""
    bpy = addon
    from kinect_synth_addon.core.skeleton import default_skeleton

    path, scene, rig = _rig_with_a_clip(bpy)
    goal = bpy.data.objects.new("hand_goal", None)
    scene.collection.objects.link(goal)
    goal.location = (0.5, -0.5, 1.0)
    ik = rig.pose.bones["lradius"].constraints.new("IK")
    ik.target, ik.chain_count = goal, 2
    rig.pose.bones["rhumerus"].driver_add("rotation_quaternion", 1).driver.expression = "0.3"
    capfd.readouterr()
    assert bpy.ops.ksynth.bake() == {"FINISHED"}
    out = capfd.readouterr()
    text = out.out + out.err
    assert "2 constraint(s) or driver(s) override the keys" in text, text
    assert "lradius (IK)" in text and "rhumerus (a driver on rotation_quaternion)" in text, text
    motion = load_motion(path).resampled(30.0)
    scene.frame_set(10)
    P = default_skeleton().fk(motion.root_pos[9:10], motion.rotvecs[9:10])[0]
    assert np.linalg.norm(np.array(rig.pose.bones["lwrist"].head) - P[JOINTS.index("lwrist")]) > 0.1  # the IK's

    ik.mute = True
    rig.animation_data.drivers[0].mute = True
    capfd.readouterr()
    assert bpy.ops.ksynth.bake() == {"FINISHED"}
    out = capfd.readouterr()
    assert "override the keys" not in out.out + out.err


def test_a_bone_moved_or_scaled_before_the_bake_is_keyed_at_rest(addon):
    """The take keys the bones' rotations (and the root's location): a bone's location or scale left off rest, by
    hand or by the Action the take replaces (here hand-keyed), stayed on every frame of the take (the left arm
    0.3 m off). Those channels are keyed at rest, so the take is the engine's."""
    bpy = addon
    from kinect_synth_addon.core.skeleton import default_skeleton

    path, scene, rig = _rig_with_a_clip(bpy)
    pb = rig.pose.bones
    pb["lclavicle"].location = (0.1, 0.0, 0.0)
    pb["lclavicle"].keyframe_insert("location", frame=1)
    pb["lhumerus"].scale = (1.5, 1.5, 1.5)
    pb["lhumerus"].keyframe_insert("scale", frame=1)
    scene.frame_set(1)
    assert bpy.ops.ksynth.bake() == {"FINISHED"}
    assert len(_curves(bpy, rig)) == 119 + 6  # the two bones' location and scale, at rest
    motion = load_motion(path).resampled(30.0).slice(0, 20)
    P = default_skeleton().fk(motion.root_pos, motion.rotvecs)
    for f in (5, 20):
        scene.frame_set(f)
        np.testing.assert_allclose(np.array([pb[j].head for j in JOINTS]), P[f - 1], atol=1e-5)


def test_the_end_frame_is_its_own_setting_and_may_be_before_frame_1(addon):
    """End Frame says whether End is used, so End is a frame like any other (0 meant the whole take, so a take
    could not end before frame 1): off bakes the whole take, End greyed out; on bakes up to End, also at or
    below 0; an End before Start is refused."""
    from kinect_synth_addon.blender import panels
    from test_blender_panels import draw

    bpy = addon
    bpy.ops.ksynth.add_rig()
    s = bpy.context.scene.kinect_synth
    s.source_path = str(require_data("mocap", "cmu", "asfamc", "35_01.amc"))
    s.clip_mode, s.action_name = "clip", "take"
    assert not s.use_frame_end and draw(panels.KSYNTH_PT_bake, bpy.context).props_active["frame_end"] is False
    s.frame_start, s.frame_end = -9, 0
    assert not s.use_frame_end  # editing End does not turn it on
    assert bpy.ops.ksynth.bake() == {"FINISHED"}
    rig = s.target
    whole = _keys(_curves(bpy, rig)[('pose.bones["root"].location', 0)])[:, 0]
    assert whole[0] == -9 and whole[-1] > 0 and len(whole) > 10  # the whole take, past End
    s.use_frame_end = True
    assert draw(panels.KSYNTH_PT_bake, bpy.context).props_active["frame_end"] is True
    assert bpy.ops.ksynth.bake() == {"FINISHED"}
    np.testing.assert_array_equal(_keys(_curves(bpy, rig)[('pose.bones["root"].location', 0)])[:, 0],
                                  np.arange(-9, 1))
    s.frame_end = -10
    with pytest.raises(RuntimeError, match="end frame -10 is before start frame -9"):
        bpy.ops.ksynth.bake()


def test_a_file_from_before_end_frame_keeps_its_end(addon, tmp_path):
    """A file saved before End Frame existed has End stored and no toggle: opened, its End means what it meant
    (0 the whole take, above 0 the last frame), and the toggle shows it; a file saved since keeps its toggle as
    it was, also when End was edited with it off."""
    from kinect_synth_addon.blender import props

    bpy = addon
    files = {}
    for name, end in (("old_end", 20), ("old_whole", 0), ("new_off", 20)):
        bpy.ops.wm.read_factory_settings(use_empty=True)
        bpy.ops.ksynth.add_rig()
        s = bpy.context.scene.kinect_synth
        s.frame_end = end
        if name.startswith("old"):
            s.property_unset("use_frame_end")  # what the add-on wrote before: End, and no toggle
        files[name] = tmp_path / f"{name}.blend"
        bpy.ops.wm.save_as_mainfile(filepath=str(files[name]))
    seen = {}
    for name, path in files.items():
        bpy.ops.wm.open_mainfile(filepath=str(path))
        s = bpy.context.scene.kinect_synth
        seen[name] = (s.use_frame_end, s.frame_end)
        if name == "old_end":
            s.source_path = str(require_data("mocap", "cmu", "asfamc", "35_01.amc"))
            s.clip_mode = "clip"
            assert bpy.ops.ksynth.bake() == {"FINISHED"}
            assert len(_keys(_curves(bpy, s.target)[('pose.bones["root"].location', 0)])) == 20
    assert seen == {"old_end": (True, 20), "old_whole": (False, 0), "new_off": (False, 20)}
    assert props.upgrade_settings() == 0  # once is enough: the toggle is stored now
