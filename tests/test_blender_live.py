"""Live capture (kinect_synth_addon/blender/live.py): worker thread + main-thread consumer, with the bpy module.

The bpy module runs no event loop, so the test plays the role of Blender's
timer loop: it calls the very function the session registers with
``bpy.app.timers`` (``LiveSession.timer_function``) at the interval it asks for.
"""

import time

import numpy as np
import pytest

from conftest import require_data
from kinect_synth_addon.core.errors import KinectSynthError
from kinect_synth_addon.core.motion import load_motion
from kinect_synth_addon.core.naming import JOINTS
from kinect_synth_addon.core.rotations import quat_to_matrix, rotvec_to_matrix
from kinect_synth_addon.sources.base import Source


class FakeSensor(Source):
    """A sensor stand-in: frames of a real recording at 30 fps (re-stamped), optionally failing mid-take."""

    name = "fake sensor"

    def __init__(self, seq, fps=30.0, fail_at=None, speed=1.0, gap=None):
        super().__init__()
        self.seq, self.fps, self.fail_at, self.speed = seq, fps, fail_at, speed
        self.gap = gap  # (start, seconds): the sensor sends nothing then, and those frames never come
        self.i = 0
        self.closed = False

    def _open(self):
        self.t0 = time.perf_counter()

    @property
    def finished(self):
        return self.i >= len(self.seq)

    def _read_latest(self):
        t = (time.perf_counter() - self.t0) * self.speed
        due = int(t * self.fps)
        if self.gap is not None:
            if self.gap[0] <= t < self.gap[0] + self.gap[1]:
                return None
            if t >= self.gap[0] + self.gap[1]:
                self.i = max(self.i, due)
        if self.i >= len(self.seq) or due < self.i:
            return None
        if self.fail_at is not None and self.i >= self.fail_at:
            raise KinectSynthError(f"fake sensor: device unplugged at frame {self.i}")
        f = self.seq.frame(self.i)
        f.timestamp = self.i / self.fps
        self.i += 1
        return f

    def _close(self):
        self.closed = True


class RecordingStep:
    """Wraps a synthesizer's step and remembers every pose it produced (the engine's output)."""

    def __init__(self, step, delay=0.0):
        self.step, self.delay, self.poses = step, delay, []

    def __call__(self, frame):
        p = self.step(frame)
        self.poses.append((frame.timestamp, p.root_pos.copy(), p.rotvecs.copy()))
        if self.delay:
            time.sleep(self.delay)
        return p


@pytest.fixture(scope="module")
def engine(bpy, tmp_path_factory):
    from kinect_synth_addon.blender import pipeline

    db = pipeline.load_database([require_data("mocap", "cmu", "asfamc")], tmp_path_factory.mktemp("cache"))
    motion = load_motion(require_data("mocap", "hdm05", "HDM_bd_hopBothLegs1hops_001_120.amc"))
    from kinect_synth_addon.sources.recordings import load_recording

    seq = load_recording(require_data("kinect", "utkinect", "joints_s01_e01.txt"))  # a real Kinect v1 take
    seq2 = pipeline.performer_signal(motion)
    return db, seq, seq2


def _drive(session, max_seconds=60.0):
    """Blender's timer loop: call the registered timer function at the interval it returns."""
    t_end = time.perf_counter() + max_seconds
    while time.perf_counter() < t_end:
        nxt = session.timer_function()
        if nxt is None:
            return
        time.sleep(nxt)
    raise AssertionError("live session did not end")


def _new_scene(bpy):
    from kinect_synth_addon.blender.rig import build_rig

    bpy.ops.wm.read_factory_settings(use_empty=True)
    scene = bpy.context.scene
    scene.render.fps, scene.render.fps_base = 30, 1.0
    return build_rig(bpy.context)


def test_live_take_is_shown_recorded_and_baked(bpy, engine):
    from kinect_synth_addon.blender import live, pipeline
    from kinect_synth_addon.blender.bake import action_fcurves

    db, seq, _ = engine
    obj = _new_scene(bpy)
    n = 240  # a few hundred frames at 30 fps, played at 4x to keep the test short
    step = RecordingStep(pipeline.make_synthesizer(db, "six", "local").step)
    src = FakeSensor(seq.__class__(seq.timestamps[:n], seq.positions[:n], seq.confidence[:n], seq.joint_names,
                                   seq.source, seq.fps), fps=30.0, speed=4.0)
    session = live.LiveSession(src, step, obj.name, record=True, action_name="live_take")
    shown = []  # what the armature showed after each applied pose (once written, it shows the take)
    apply = session._apply

    def apply_and_look(item):
        apply(item)
        shown.append(np.array([obj.pose.bones[j].rotation_quaternion for j in JOINTS]))

    session._apply = apply_and_look
    live.begin(session, use_timer=True)
    assert bpy.app.timers.is_registered(session.timer_function)
    assert session.wait_ready(10.0) and not session.preparing  # the worker opened the source
    assert live.current() is session and "fps" in session.status()
    _drive(session)
    assert session.finished and session.error is None and src.closed
    assert not bpy.app.timers.is_registered(session.timer_function) and live.current() is None
    st = session.stats()
    assert st["produced"] == n == len(step.poses) and st["recorded"] == n
    assert 0 < st["applied"] <= n and st["applied"] + st["dropped"] == n
    print(f"\nlive: {st}")

    # the armature shows the last synthesized pose
    from kinect_synth_addon.blender.rig import bind_armature

    b = bind_armature(obj)
    R = np.einsum("jab,jbc,jdc->jad", b.rest, quat_to_matrix(shown[-1]), b.rest)
    np.testing.assert_allclose(R, rotvec_to_matrix(step.poses[-1][2]), atol=1e-5)

    # the take: every synthesized frame, keyed on every scene frame (30 fps = the sensor rate)
    action = bpy.data.actions["live_take"]
    assert action.use_fake_user and obj.animation_data.action == action
    curves = {(fc.data_path, fc.array_index): fc for fc in action_fcurves(action, obj)}
    assert len(curves) == 119
    fc = curves[('pose.bones["lfemur"].rotation_quaternion', 0)]
    assert len(fc.keyframe_points) == n
    ts = np.array([p[0] for p in step.poses])
    np.testing.assert_allclose(ts, np.arange(n) / 30.0)
    bpy.context.scene.frame_set(1 + 100)
    q = np.array([obj.pose.bones[j].rotation_quaternion for j in JOINTS])
    R = np.einsum("jab,jbc,jdc->jad", b.rest, quat_to_matrix(q), b.rest)
    np.testing.assert_allclose(R, rotvec_to_matrix(step.poses[100][2]), atol=1e-5)


def test_stale_frames_are_dropped_when_the_consumer_is_slow(bpy, engine):
    from kinect_synth_addon.blender import live, pipeline

    db, _, seq2 = engine
    obj = _new_scene(bpy)
    step = RecordingStep(pipeline.make_synthesizer(db, "six", "nn").step)
    src = FakeSensor(seq2, fps=30.0, speed=8.0)
    session = live.begin(live.LiveSession(src, step, obj.name, record=True, action_name="fast"), use_timer=False)
    while not session.finished:  # a consumer that only gets to run every 50 ms
        session.tick()
        time.sleep(0.05)
    st = session.stats()
    assert st["produced"] == len(seq2) == st["recorded"]
    assert st["dropped"] > 0 and st["applied"] < st["produced"]


def test_error_mid_take_keeps_recorded_frames(bpy, engine):
    from kinect_synth_addon.blender import live, pipeline

    db, seq, _ = engine
    obj = _new_scene(bpy)
    step = RecordingStep(pipeline.make_synthesizer(db, "six", "lwr").step)
    src = FakeSensor(seq, fps=30.0, fail_at=50, speed=4.0)
    session = live.begin(live.LiveSession(src, step, obj.name, record=True, action_name="cut"), use_timer=True)
    _drive(session)
    assert session.error and "unplugged at frame 50" in session.error
    assert "stopped on error" in session.message and "50 frames recorded" in session.message
    assert src.closed and live.current() is None
    action = bpy.data.actions["cut"]
    from kinect_synth_addon.blender.bake import action_fcurves

    assert len(action_fcurves(action, obj)[0].keyframe_points) == 50


def test_smoothed_live_step_keeps_every_frame_of_a_cut_take(bpy, engine):
    """The Live panel's step (performer calibration + 2 frames of smoothing lag): a take cut
    by a sensor fault still keeps every frame read, each at its own time."""
    from kinect_synth_addon.blender import live, pipeline
    from kinect_synth_addon.blender.bake import action_fcurves

    db, seq, _ = engine
    obj = _new_scene(bpy)
    step = pipeline.make_live_step(db, "six", "local", calibrate_frames=30, lag=2)
    src = FakeSensor(seq, fps=30.0, fail_at=80, speed=4.0)
    session = live.begin(live.LiveSession(src, step, obj.name, record=True, action_name="lagged"), use_timer=True)
    _drive(session)
    assert "unplugged at frame 80" in session.error and "80 frames recorded" in session.message
    ts = np.array([r.timestamp for r in session.recorded])
    np.testing.assert_allclose(ts, np.arange(80) / 30.0)  # the fake sensor stamps frames at 30 fps
    assert len(action_fcurves(bpy.data.actions["lagged"], obj)[0].keyframe_points) == 80


def test_stop_operator_and_esc_path_leave_the_scene_consistent(bpy, engine):
    """Start through the operator (no window: the timer path), stop through the Stop operator mid-take."""
    import kinect_synth_addon
    from kinect_synth_addon.blender import live

    db, _, _ = engine
    bpy.ops.wm.read_factory_settings(use_empty=True)
    kinect_synth_addon.register()
    try:
        bpy.context.scene.render.fps = 30
        bpy.ops.ksynth.add_rig()
        s = bpy.context.scene.kinect_synth
        s.source_path = str(require_data("mocap", "cmu", "asfamc", "35_01.amc"))
        s.db_sources = str(require_data("mocap", "cmu", "asfamc"))
        s.method = "nn"
        s.action_name = "op_take"
        from kinect_synth_addon.blender import pipeline, prefs

        pipeline.keep_database(db, prefs.db_sources(bpy.context, s), prefs.cache_path(bpy.context))  # the loaded database, as after Build
        assert bpy.ops.ksynth.live_start() == {"FINISHED"}
        session = live.current()
        assert session is not None and bpy.app.timers.is_registered(session.timer_function)
        assert session.wait_ready(30.0) and session.error is None  # scripts: the worker's preparation is over
        t_end = time.perf_counter() + 1.0
        while time.perf_counter() < t_end:
            session.timer_function()
            time.sleep(1 / 120)
        assert session.applied > 0
        assert bpy.ops.ksynth.live_stop() == {"FINISHED"}
        assert session.finished and live.current() is None
        assert not bpy.app.timers.is_registered(session.timer_function)
        assert "op_take" in bpy.data.actions and session.result.frame_end >= session.result.frame_start
        assert bpy.ops.ksynth.live_stop.poll() is False
    finally:
        kinect_synth_addon.unregister()


def test_a_take_whose_bake_fails_keeps_its_sensor_frames_on_disk(bpy, engine, tmp_path):
    """Every sensor frame of a recorded take goes to a take file as it is read; when writing the Action
    fails with an unexpected error the session still ends (the UI can start again), the message gives the
    error and names the file, and the file holds every frame read, readable by Bake."""
    from kinect_synth_addon.blender import live, pipeline
    from kinect_synth_addon.sources.recordings import load_recording

    db, seq, _ = engine
    obj = _new_scene(bpy)
    n = 90
    src = FakeSensor(seq.__class__(seq.timestamps[:n], seq.positions[:n], seq.confidence[:n], seq.joint_names,
                                   seq.source, seq.fps), fps=30.0, speed=4.0)
    raw = tmp_path / "takes" / "hero_take.csv"
    session = live.LiveSession(src, pipeline.make_synthesizer(db, "six", "nn").step, obj.name, record=True,
                               action_name="doomed", raw_path=raw)

    def broken_bake():
        raise TypeError("unsupported operand type(s) for +: 'NoneType' and 'int'")

    session.bake_recorded = broken_bake  # a bug in the Action writer, not a KinectSynthError
    live.begin(session, use_timer=True)
    _drive(session)
    assert session.finished and live.current() is None and live.last_message() == session.message
    assert not bpy.app.timers.is_registered(session.timer_function)
    assert "take not written: TypeError: unsupported operand" in session.message
    assert f"{n} sensor frames saved in {raw}" in session.message
    assert "doomed" not in bpy.data.actions
    kept = load_recording(raw)
    assert len(kept) == n and kept.joint_names == tuple(seq.joint_names)
    np.testing.assert_allclose(kept.positions, np.where(seq.confidence[:n, :, None] > 0, seq.positions[:n], np.nan),
                               atol=1e-6, equal_nan=True)
    assert pipeline.load_signal(raw).positions.shape[1] == len(seq.joint_names)  # what Bake reads

    # a take that bakes names its file too, and its Action says where its frames are
    src = FakeSensor(seq.__class__(seq.timestamps[:30], seq.positions[:30], seq.confidence[:30], seq.joint_names,
                                   seq.source, seq.fps), fps=30.0, speed=4.0)
    raw2 = tmp_path / "takes" / "second.csv"
    session = live.begin(live.LiveSession(src, pipeline.make_synthesizer(db, "six", "nn").step, obj.name,
                                          action_name="kept", raw_path=raw2), use_timer=True)
    _drive(session)
    assert session.error is None and f"30 sensor frames saved in {raw2}" in session.message
    assert bpy.data.actions["kept"]["kinect_synth_recording"] == str(raw2)


def test_a_take_ended_by_blender_keeps_what_was_recorded(bpy, engine, tmp_path):
    """Blender cancels the running Start operator (window closed): the take is written and its timer removed.
    A file loaded mid-take (load_pre) cannot get the Action, but the sensor frames' file is kept and named."""
    from kinect_synth_addon.blender import live, operators, pipeline
    from kinect_synth_addon.sources.recordings import load_recording

    db, seq, _ = engine
    obj = _new_scene(bpy)
    standin = type("Op", (), {})()
    standin._timer = bpy.context.window_manager.event_timer_add(0.1, window=bpy.context.window)
    standin._end_modal = operators.KSYNTH_OT_live_start._end_modal.__get__(standin)
    session = live.begin(live.LiveSession(FakeSensor(seq, fps=30.0, speed=4.0),
                                          pipeline.make_synthesizer(db, "six", "nn").step, obj.name,
                                          action_name="cancelled_take"), use_timer=False)
    while len(session.recorded) < 20:
        session.tick()
        time.sleep(0.01)
    operators.KSYNTH_OT_live_start.cancel(standin, bpy.context)
    assert standin._timer is None and session.finished and live.current() is None
    assert "cancelled_take" in bpy.data.actions and "frames recorded" in session.message

    raw = tmp_path / "mid_take.csv"
    session = live.begin(live.LiveSession(FakeSensor(seq, fps=30.0, speed=4.0),
                                          pipeline.make_synthesizer(db, "six", "nn").step, obj.name,
                                          action_name="lost_take", raw_path=raw), use_timer=False)
    while len(session.recorded) < 20:
        session.tick()
        time.sleep(0.01)
    path = tmp_path / "next_shot.blend"
    bpy.ops.wm.save_as_mainfile(filepath=str(path))
    live.register()  # the add-on's load_pre handler
    try:
        bpy.ops.wm.open_mainfile(filepath=str(path))  # load_pre ends the take
    finally:
        live.unregister()
    assert session.finished and live.current() is None and "lost_take" not in bpy.data.actions
    assert "frames recorded, not written" in live.last_message() and str(raw) in live.last_message()
    assert len(load_recording(raw)) == session.raw_frames >= 20


def test_a_written_take_is_one_undo_step(bpy, engine):
    """The take's Action is written from a timer, outside any operator's undo step: the session pushes one,
    so Ctrl+Z takes the take back and Ctrl+Shift+Z brings it again."""
    from kinect_synth_addon.blender import live, pipeline

    db, seq, _ = engine
    obj = _new_scene(bpy)
    name = obj.name
    assert bpy.ops.ed.undo_push(message="before the take") == {"FINISHED"}
    src = FakeSensor(seq.__class__(seq.timestamps[:30], seq.positions[:30], seq.confidence[:30], seq.joint_names,
                                   seq.source, seq.fps), fps=30.0, speed=4.0)
    session = live.begin(live.LiveSession(src, pipeline.make_synthesizer(db, "six", "nn").step, name,
                                          action_name="undoable"), use_timer=True)
    _drive(session)
    assert "undoable" in bpy.data.actions and session.error is None
    assert bpy.ops.ed.undo() == {"FINISHED"}
    assert "undoable" not in bpy.data.actions and bpy.data.objects[name].animation_data is None
    assert bpy.ops.ed.redo() == {"FINISHED"}
    assert "undoable" in bpy.data.actions
    assert bpy.data.objects[name].animation_data.action.name == "undoable"


def test_live_on_a_character_rig_says_to_bake_onto_it(bpy):
    """Live poses the engine's bones directly (no Bone Map): on a Rigify-named character its error says
    what to do instead."""
    from kinect_synth_addon.blender import live
    from test_blender_retarget import build_armature
    from test_retarget import rigify_rig

    bpy.ops.wm.read_factory_settings(use_empty=True)
    hero = build_armature(bpy, rigify_rig(), "Hero")
    assert not live.drives(hero)
    with pytest.raises(KinectSynthError, match=r"'Hero' is a Rigify rig: Live drives only the Kinect Synth rig "
                                               r"\(the Bone Map is for Bake\)\. Add Kinect Synth Rig") as err:
        live.LiveSession(None, None, hero.name)
    assert "Bake its recording onto it" in str(err.value)
    assert live.drives(_new_scene(bpy))


# ---------------------------------------------------------------------- Start prepares in the worker
@pytest.fixture
def small_db(tmp_path, monkeypatch):
    """A database that is not loaded yet: three real HDM05 clips (and their .asf) in a folder of their own,
    with a fresh cache folder."""
    import shutil

    from kinect_synth_addon.blender import pipeline

    folder = tmp_path / "hdm05_small"
    folder.mkdir()
    hdm = require_data("mocap", "hdm05")
    clips = sorted(hdm.glob("HDM_bd_*.amc"))[:3]
    for f in [hdm / "HDM_bd.asf", *clips]:
        shutil.copy(f, folder / f.name)
    monkeypatch.setenv("KINECT_SYNTH_CACHE", str(tmp_path / "fresh_cache"))
    pipeline.forget_databases()
    yield folder, clips[0]
    pipeline.forget_databases()


@pytest.fixture
def addon(bpy):
    import kinect_synth_addon

    bpy.ops.wm.read_factory_settings(use_empty=True)
    kinect_synth_addon.register()
    try:
        bpy.context.scene.render.fps = 30
        bpy.ops.ksynth.add_rig()
        yield bpy
    finally:
        kinect_synth_addon.unregister()


class HeldLoader:
    """The real pipeline.load_database, held at 40% until released (a cold database, deterministically)."""

    def __init__(self, real):
        import threading

        self.real, self.entered, self.release = real, threading.Event(), threading.Event()
        self.cancelled = False

    def __call__(self, sources=None, cache=None, progress=None, cancel=None, **kw):
        from kinect_synth_addon.core.database import BuildCancelled

        progress(0.4, "held")
        self.entered.set()
        while not self.release.wait(0.005):
            if cancel():
                self.cancelled = True
                raise BuildCancelled("database build cancelled")
        return self.real(sources, cache, progress=progress, cancel=cancel, **kw)


def _live_settings(bpy, db_folder, clip, action="prep_take"):
    s = bpy.context.scene.kinect_synth
    s.source_path = str(clip)
    s.db_sources = str(db_folder)
    s.method = "nn"
    s.action_name = action
    return s


class _StandIn:
    """The Start operator's modal half without a window's event loop (its timer and reports)."""

    def __init__(self, bpy):
        from kinect_synth_addon.blender import operators

        op = operators.KSYNTH_OT_live_start
        self._timer = bpy.context.window_manager.event_timer_add(0.1, window=bpy.context.window)
        self._end_modal = op._end_modal.__get__(self)
        self.modal = op.modal.__get__(self)
        self.reports = []

    def report(self, level, text):
        self.reports.append((set(level), text))


def test_start_returns_while_the_worker_loads_the_database(addon, small_db, monkeypatch):
    """Start with a database not loaded yet returns at once: the session is preparing (loading the database,
    its progress in the status line) while the main thread keeps ticking; then the worker builds the
    synthesizer and opens the source, frames arrive and a pose is applied; Stop writes the take."""
    from kinect_synth_addon.blender import live, pipeline, prefs

    bpy = addon
    folder, clip = small_db
    s = _live_settings(bpy, folder, clip)
    loader = HeldLoader(pipeline.load_database)
    monkeypatch.setattr(pipeline, "load_database", loader)
    assert bpy.ops.ksynth.live_start() == {"FINISHED"}  # returns with the worker held in the database load
    session = live.current()
    assert session is not None and session.preparing and not session.finished
    assert bpy.app.timers.is_registered(session.timer_function)
    assert loader.entered.wait(10.0)
    assert session.status() == "preparing: loading the database 40% (held) (Stop or Esc cancels)"
    for _ in range(20):  # the main thread runs on: the timer ticks while the worker prepares
        assert session.timer_function() == live.TIMER_INTERVAL
    assert session.preparing and session.applied == 0 and session.source is None
    assert pipeline.loaded_database(prefs.db_sources(bpy.context, s), prefs.cache_path(bpy.context)) is None
    assert not bpy.ops.ksynth.live_start.poll()  # one session at a time, preparing or not
    with pytest.raises(RuntimeError, match="live capture is already running: stop it first"):  # a script's
        bpy.ops.ksynth.live_start()

    loader.release.set()
    t_end = time.perf_counter() + 60.0
    while session.applied == 0 and not session.finished and time.perf_counter() < t_end:
        session.timer_function()
        time.sleep(1 / 120)
    assert session.error is None and session.applied > 0 and not session.preparing
    assert "fps" in session.status()
    db = pipeline.loaded_database(prefs.db_sources(bpy.context, s), prefs.cache_path(bpy.context))
    assert db is not None and not db.meta["from_cache"] and list((folder.parent / "fresh_cache").glob("*.npz"))
    rig = s.target
    assert any(abs(b.rotation_quaternion[0]) < 0.9999 for b in rig.pose.bones)  # a synthesized pose is shown
    assert bpy.ops.ksynth.live_stop() == {"FINISHED"}
    assert session.finished and not session._thread.is_alive() and "prep_take" in bpy.data.actions


def test_stop_during_preparation_leaves_nothing(addon, small_db, monkeypatch):
    """Stop (the operator) and Esc (the modal operator) while the worker loads the database: the load is
    cancelled, the session ends with no Action, no timer and no thread, and says it never started."""
    from kinect_synth_addon.blender import live, pipeline

    bpy = addon
    folder, clip = small_db
    _live_settings(bpy, folder, clip, action="never")
    loader = HeldLoader(pipeline.load_database)
    monkeypatch.setattr(pipeline, "load_database", loader)
    assert bpy.ops.ksynth.live_start() == {"FINISHED"}
    session = live.current()
    assert loader.entered.wait(10.0) and session.preparing
    assert bpy.ops.ksynth.live_stop() == {"FINISHED"}
    assert session.finished and live.current() is None and not session._thread.is_alive()
    assert loader.cancelled and session.error is None and session.source is None
    assert not bpy.app.timers.is_registered(session.timer_function)
    assert session.message == "live capture cancelled before it started (loading the database 40% (held))"
    assert "never" not in bpy.data.actions and s_anim(bpy) is None

    # Esc in the Start operator's modal loop, the same
    loader = HeldLoader(pipeline.load_database)
    monkeypatch.setattr(pipeline, "load_database", loader)
    session = live.begin(bpy.types.KSYNTH_OT_live_start._session(None, bpy.context), use_timer=False)
    op = _StandIn(bpy)
    assert loader.entered.wait(10.0)
    assert op.modal(bpy.context, type("E", (), {"type": "TIMER", "value": "NOTHING"})()) == {"PASS_THROUGH"}
    assert session.preparing
    assert op.modal(bpy.context, type("E", (), {"type": "ESC", "value": "PRESS"})()) == {"FINISHED"}
    assert op._timer is None and session.finished and not session._thread.is_alive() and loader.cancelled
    assert op.reports == [({"INFO"}, session.message)] and "cancelled before it started" in session.message
    assert "never" not in bpy.data.actions and live.current() is None


def s_anim(bpy):
    return bpy.context.scene.kinect_synth.target.animation_data


def test_a_preparation_error_ends_the_session_and_is_reported(addon, tmp_path):
    """Database sources with no clip: Start returns, the worker's load fails, the session ends with that
    error in one line (the timer path's status line, the modal operator's report) and nothing recorded."""
    from kinect_synth_addon.blender import live

    bpy = addon
    empty = tmp_path / "no_clips"
    empty.mkdir()
    clip = require_data("mocap", "hdm05", "HDM_bd_hopBothLegs1hops_001_120.amc")
    _live_settings(bpy, empty, clip, action="failed")
    assert bpy.ops.ksynth.live_start() == {"FINISHED"}
    session = live.current()
    _drive(session, 30.0)
    assert session.finished and live.current() is None and not session._thread.is_alive()
    assert session.error.startswith("no motion files (.bvh, .amc) in the database sources")
    assert session.message == f"live capture did not start: {session.error}"
    assert live.last_message() == session.message and len(session.message.splitlines()) == 1
    assert not bpy.app.timers.is_registered(session.timer_function)
    assert "failed" not in bpy.data.actions and s_anim(bpy) is None and session.recorded == []

    session = live.begin(bpy.types.KSYNTH_OT_live_start._session(None, bpy.context), use_timer=False)
    op = _StandIn(bpy)
    timer = type("E", (), {"type": "TIMER", "value": "NOTHING"})()
    t_end = time.perf_counter() + 30.0
    while op.modal(bpy.context, timer) == {"PASS_THROUGH"} and time.perf_counter() < t_end:
        time.sleep(0.01)
    assert session.finished and op._timer is None
    assert op.reports == [({"ERROR"}, session.message)] and "did not start: no motion files" in session.message


def test_stop_cancels_a_device_that_is_slow_to_open(bpy, tmp_path):
    """An OpenNI2 device may take up to its open timeout (20 s) to answer: the worker waits for it, not
    Blender, and Stop cancels the wait, stopping the device's process."""
    from kinect_synth_addon.blender import live
    from kinect_synth_addon.sources import openni_device as od

    try:
        od.check_openni_package()
        od.find_openni2()
    except od.OpenNI2Error as e:
        pytest.skip(str(e))
    obj = _new_scene(bpy)
    silent = tmp_path / "silent_python"  # a device worker that never says it is ready
    silent.write_text("#!/bin/sh\nexec sleep 60\n")
    silent.chmod(0o755)
    src = od.OpenNI2Source(python=str(silent), open_timeout=20.0)
    session = live.begin(live.LiveSession(src, None, obj.name, record=True, action_name="no_device"),
                         use_timer=False)
    t_end = time.perf_counter() + 10.0
    while src._proc is None and time.perf_counter() < t_end:
        time.sleep(0.01)
    proc = src._proc
    assert proc is not None and session.preparing and session.status().startswith("preparing: opening OpenNI2")
    assert session.tick() == live.TIMER_INTERVAL
    t0 = time.perf_counter()
    session.stop()
    assert time.perf_counter() - t0 < 4.0  # not the 20 s open timeout
    assert session.finished and not session._thread.is_alive() and session.error is None
    assert proc.poll() is not None and src._proc is None  # the device's process is gone
    assert "cancelled before it started (opening OpenNI2 device)" in session.message
    assert "no_device" not in bpy.data.actions


def test_start_waits_for_a_database_build_in_progress(addon, small_db, monkeypatch):
    """Build Database running in its worker: Start says so and starts nothing (no second build of the same
    clips on the same cores); once the build is done, Start uses its database."""
    from kinect_synth_addon.blender import live, operators, pipeline, prefs

    bpy = addon
    folder, clip = small_db
    s = _live_settings(bpy, folder, clip, action="after_build")
    loader = HeldLoader(pipeline.load_database)
    monkeypatch.setattr(pipeline, "load_database", loader)
    operators.DB_JOB.start(prefs.db_sources(bpy.context, s), prefs.cache_path(bpy.context), False)
    try:
        assert loader.entered.wait(10.0)
        with pytest.raises(RuntimeError, match="the database is still being built: start when it is ready"):
            bpy.ops.ksynth.live_start()
        assert live.current() is None
    finally:
        loader.release.set()
        assert operators.DB_JOB.wait(60.0)
    assert operators.DB_JOB.error is None
    monkeypatch.setattr(pipeline, "load_database", loader.real)
    assert bpy.ops.ksynth.live_start() == {"FINISHED"}
    session = live.current()
    assert session.wait_ready(30.0) and session.error is None
    assert bpy.ops.ksynth.live_stop() == {"FINISHED"} and session.finished
    operators.DB_JOB.result = None


def test_the_rig_renamed_mid_take_keeps_the_take_and_no_other_rig_is_posed(bpy, engine):
    """The session holds its armature by address, not by name: renaming the rig mid-take (the Outliner) goes
    on posing it and the take is written onto it; a second rig that takes the old name is never touched."""
    from kinect_synth_addon.blender import live, pipeline
    from kinect_synth_addon.blender.rig import build_rig

    db, seq, _ = engine
    obj = _new_scene(bpy)
    src = FakeSensor(seq.__class__(seq.timestamps[:90], seq.positions[:90], seq.confidence[:90], seq.joint_names,
                                   seq.source, seq.fps), fps=30.0, speed=4.0)
    session = live.begin(live.LiveSession(src, pipeline.make_synthesizer(db, "six", "nn").step, obj.name,
                                          action_name="renamed_take"), use_timer=False)
    while session.applied < 5 and not session.finished:
        session.tick()
        time.sleep(0.01)
    old = obj.name
    obj.name = "Puppet"
    other = build_rig(bpy.context)  # another rig, under the name the first one had
    assert other.name == old and other != obj
    rest = [tuple(b.rotation_quaternion) for b in other.pose.bones]
    _drive(session)
    assert session.error is None and session.source_done, session.message
    assert "renamed_take" in session.message and len(session.recorded) == 90
    assert obj.animation_data.action.name == "renamed_take"
    assert other.animation_data is None and [tuple(b.rotation_quaternion) for b in other.pose.bones] == rest

    # an armature removed mid-take is still an error that says so, by the name it has now
    src = FakeSensor(seq, fps=30.0, speed=4.0)
    session = live.begin(live.LiveSession(src, pipeline.make_synthesizer(db, "six", "nn").step, obj,
                                          action_name="orphan"), use_timer=False)
    while session.applied < 2 and not session.finished:
        session.tick()
        time.sleep(0.01)
    bpy.data.objects.remove(obj)
    _drive(session)
    assert "target armature 'Puppet' is gone" in session.error and "orphan" not in bpy.data.actions
    assert other.animation_data is None


def test_live_and_nla_tweak_mode(bpy, engine):
    """A rig whose NLA strip is being edited (tweak mode) cannot take the take's Action: Live refuses to start
    on it, saying what to do; tweak mode entered mid-take keeps the take, written with its fake user but not
    assigned (the strip's Action stays the one being edited, untouched), and the message says so."""
    from kinect_synth_addon.blender import live, pipeline
    from kinect_synth_addon.blender.bake import action_fcurves
    from test_blender_bake import _tweak_a_strip

    db, seq, _ = engine
    obj = _new_scene(bpy)
    strip_action = _tweak_a_strip(bpy, obj)
    step = pipeline.make_synthesizer(db, "six", "nn").step
    with pytest.raises(KinectSynthError, match=r"'KinectSynthRig' is in NLA tweak mode, editing the strip Action "
                                               r"'Blocking': exit tweak mode first \(Tab in the NLA Editor\)"):
        live.LiveSession(FakeSensor(seq), step, obj.name)
    assert live.current() is None

    ad = obj.animation_data
    ad.use_tweak_mode = False
    src = FakeSensor(seq.__class__(seq.timestamps[:60], seq.positions[:60], seq.confidence[:60], seq.joint_names,
                                   seq.source, seq.fps), fps=30.0, speed=4.0)
    session = live.begin(live.LiveSession(src, step, obj, action_name="tweaked_take"), use_timer=False)
    while session.applied < 3 and not session.finished:
        session.tick()
        time.sleep(0.01)
    ad.use_tweak_mode = True  # the animator tabs into the strip mid-take
    n_keys = len(action_fcurves(strip_action)[0].keyframe_points)
    _drive(session)
    assert session.error is None and "take 'tweaked_take': 60 frames recorded" in session.message
    assert "'KinectSynthRig' is in NLA tweak mode, editing the strip Action 'Blocking': the take is not " \
           "assigned" in session.message
    take = bpy.data.actions["tweaked_take"]
    assert take.use_fake_user and len(action_fcurves(take)[0].keyframe_points) == session.result.frame_end
    assert ad.use_tweak_mode and ad.action == strip_action
    assert len(action_fcurves(strip_action)[0].keyframe_points) == n_keys


def test_take_files_are_never_overwritten(addon, tmp_path, monkeypatch):
    """Start names a recorded Depth Sensor take's file after the Action and the second it starts in; two
    takes started in the same second (a false start, then the real one) each keep their own file (_2), each
    named in its message and on its Action, the first one's frames untouched."""
    from kinect_synth_addon.blender import live, operators, pipeline
    from kinect_synth_addon.sources.recordings import load_recording

    bpy = addon
    from kinect_synth_addon.sources.nite import NITE_LIB

    monkeypatch.setenv("KINECT_SYNTH_RECORDINGS", str(tmp_path / "cache" / "recordings"))
    (tmp_path / "nite").mkdir()
    (tmp_path / "nite" / NITE_LIB).touch()  # a NiTE2 folder for Start's check (the test's sensor is a fake)
    monkeypatch.setenv("NITE2_REDIST64", str(tmp_path / "nite"))
    s = bpy.context.scene.kinect_synth
    s.source_kind, s.record, s.action_name = "SENSOR", True, "shot"
    monkeypatch.setattr(operators.time, "strftime", lambda fmt, *a: "20261218-002400")  # one second
    seq = load_recording(require_data("kinect", "utkinect", "joints_s01_e01.txt"))
    db = pipeline.load_database([require_data("mocap", "cmu", "asfamc")], tmp_path / "db")
    sessions = []
    for n in (40, 25):
        made = operators.KSYNTH_OT_live_start._session(None, bpy.context)
        assert made.raw_path == tmp_path / "cache" / "recordings" / "shot_20261218-002400.csv"
        session = live.LiveSession(FakeSensor(seq.__class__(seq.timestamps[:n], seq.positions[:n],
                                                            seq.confidence[:n], seq.joint_names, seq.source, seq.fps),
                                              fps=30.0, speed=4.0),
                                   pipeline.make_synthesizer(db, "six", "nn").step, made.target_name,
                                   action_name=made.action_name, raw_path=made.raw_path)
        live.begin(session, use_timer=True)
        _drive(session)
        assert session.error is None
        sessions.append(session)
    first, second = sessions
    assert first.raw_path.name == "shot_20261218-002400.csv" and second.raw_path.name == "shot_20261218-002400_2.csv"
    assert f"40 sensor frames saved in {first.raw_path}" in first.message
    assert f"25 sensor frames saved in {second.raw_path}" in second.message
    assert len(load_recording(first.raw_path)) == 40 and len(load_recording(second.raw_path)) == 25
    assert bpy.data.actions[second.result.action.name]["kinect_synth_recording"] == str(second.raw_path)


def test_recorded_takes_default_to_the_users_data_folder_not_a_cache(addon, tmp_path, monkeypatch):
    """With the Recordings Folder preference empty, the takes go in the user's data folder (XDG's on Linux:
    ``$XDG_DATA_HOME``, else ``~/.local/share``), not in ``~/.cache``, which cleaners empty, nor in the
    database cache's folder; ``KINECT_SYNTH_RECORDINGS`` names another."""
    import sys

    from kinect_synth_addon.blender.prefs import recordings_path

    monkeypatch.setattr(sys, "platform", "linux")
    monkeypatch.setenv("HOME", str(tmp_path / "home"))
    monkeypatch.setenv("KINECT_SYNTH_CACHE", str(tmp_path / "cache"))
    for var in ("KINECT_SYNTH_RECORDINGS", "XDG_DATA_HOME"):
        monkeypatch.delenv(var, raising=False)
    assert recordings_path(addon.context) == tmp_path / "home" / ".local" / "share" / "kinect_synth" / "recordings"
    monkeypatch.setenv("XDG_DATA_HOME", str(tmp_path / "xdg"))
    assert recordings_path(addon.context) == tmp_path / "xdg" / "kinect_synth" / "recordings"
    monkeypatch.setenv("KINECT_SYNTH_RECORDINGS", str(tmp_path / "takes"))
    assert recordings_path(addon.context) == tmp_path / "takes"


def test_a_recordings_folder_that_cannot_be_written_is_said_at_start(addon, tmp_path, monkeypatch):
    """The take file's folder unwritable (here a file where the folder should be): Start says so at once, as a
    warning (the take is still kept as its Action), where before the user learnt it only from the message at
    Stop; the take is written and its message says the sensor frames were not saved, and why."""
    from kinect_synth_addon.blender import live, operators, pipeline
    from kinect_synth_addon.sources.recordings import load_recording
    from kinect_synth_addon.sources.nite import NITE_LIB
    from modal_ops import ModalStandIn

    bpy = addon
    monkeypatch.setenv("KINECT_SYNTH_RECORDINGS", str(tmp_path / "cache" / "recordings"))
    (tmp_path / "cache").mkdir()
    (tmp_path / "cache" / "recordings").write_text("not a folder")
    (tmp_path / "nite").mkdir()
    (tmp_path / "nite" / NITE_LIB).touch()
    monkeypatch.setenv("NITE2_REDIST64", str(tmp_path / "nite"))
    s = bpy.context.scene.kinect_synth
    s.source_kind, s.record, s.action_name = "SENSOR", True, "shot"
    made = operators.KSYNTH_OT_live_start._session(None, bpy.context)
    assert made.raw_error == f"the Recordings Folder {tmp_path / 'cache' / 'recordings'}: a file, not a folder"
    op = ModalStandIn(operators.KSYNTH_OT_live_start, bpy)
    op._started(made)
    assert op.reports == [({"WARNING"}, f"sensor frames will not be saved: {made.raw_error}; the take is kept as "
                                        f"its Action only")]
    seq = load_recording(require_data("kinect", "utkinect", "joints_s01_e01.txt"))
    db = pipeline.load_database([require_data("mocap", "cmu", "asfamc")], tmp_path / "db")
    session = live.LiveSession(FakeSensor(seq.__class__(seq.timestamps[:30], seq.positions[:30], seq.confidence[:30],
                                                        seq.joint_names, seq.source, seq.fps), fps=30.0, speed=4.0),
                               pipeline.make_synthesizer(db, "six", "nn").step, made.target_name,
                               action_name="shot", raw_path=made.raw_path)
    live.begin(session, use_timer=True)
    _drive(session)
    assert session.error is None and session.result is not None and session.raw_frames == 0
    assert f"sensor frames not saved: {made.raw_error}" in session.message


def test_the_status_line_says_when_the_sensor_sends_nothing(bpy, engine):
    """The status line's figures are measured now: a sensor that sends nothing for a while (the performer out
    of view, a loose cable) shows as such, not as the frame rate of a second ago; frames back, the rate is
    back.  The take keeps every frame at its own time: the keys span the gap."""
    from kinect_synth_addon.blender import live, pipeline

    db, seq, _ = engine
    obj = _new_scene(bpy)
    n = 90
    src = FakeSensor(seq.__class__(seq.timestamps[:n], seq.positions[:n], seq.confidence[:n], seq.joint_names,
                                   seq.source, seq.fps), fps=30.0, gap=(0.8, 1.6))
    session = live.begin(live.LiveSession(src, pipeline.make_synthesizer(db, "six", "nn").step, obj,
                                          action_name="gappy"), use_timer=False)
    t0, seen = time.perf_counter(), []
    while not session.finished and time.perf_counter() - t0 < 30.0:
        session.tick()
        seen.append((time.perf_counter() - t0, session.status()))
        time.sleep(1 / 120)
    before = [st for t, st in seen if 0.5 < t < 0.75]
    stalled = [st for t, st in seen if 2.0 < t < 2.3]
    after = [st for t, st in seen if t > 2.4 + 0.4 and "fps" in st]
    assert before and all(" fps, latency " in st for st in before), before
    assert stalled and all(st.startswith("no frame from the source for ") for st in stalled), stalled
    assert after, seen[-5:]
    fps = float(after[-1].split(" fps")[0])
    assert 15 <= fps <= 45, after[-1]  # the sensor's 30 fps (this machine is shared: loosely)
    assert session.error is None and session.source_done
    ts = np.array([r.timestamp for r in session.recorded])
    assert np.diff(ts).max() > 1.0 and len(ts) < n  # the gap's frames never came
    res = session.result
    assert res.frame_end - res.frame_start == round((ts[-1] - ts[0]) * 30)  # one key per 1/30 s, gap included

    # the worker busy in one long step (the performer's calibration, a second or so) is not a silent sensor
    step = pipeline.make_synthesizer(db, "six", "nn").step

    def calibrating(frame, n=[0]):
        n[0] += 1
        if n[0] == 10:
            time.sleep(1.6)
        return step(frame)

    src = FakeSensor(seq.__class__(seq.timestamps[:60], seq.positions[:60], seq.confidence[:60], seq.joint_names,
                                   seq.source, seq.fps), fps=30.0)
    session = live.begin(live.LiveSession(src, calibrating, obj, action_name="calibrating"), use_timer=False)
    t0, seen = time.perf_counter(), []
    while not session.finished and time.perf_counter() - t0 < 30.0:
        session.tick()
        seen.append(session.status())
        time.sleep(1 / 120)
    assert any(st.startswith("calibrating the performer (1 s)") for st in seen)
    assert not any(st.startswith("no frame") for st in seen) and session.error is None


def test_live_from_depth_without_nite2_says_so_at_start(addon, tmp_path, monkeypatch):
    """Depth (a sensor, or an .oni played as one) has no skeleton without NiTE2: Start says so and what to
    do, before loading anything, instead of running a take whose frames have no joint tracked."""
    from kinect_synth_addon.blender import live
    from kinect_synth_addon.sources.oni import write_oni

    bpy = addon
    monkeypatch.delenv("NITE2_REDIST64", raising=False)
    monkeypatch.delenv("NITE2_REDIST", raising=False)
    s = bpy.context.scene.kinect_synth
    s.db_sources = str(require_data("mocap", "cmu", "asfamc"))
    s.source_kind = "SENSOR"
    with pytest.raises(RuntimeError, match="NiTE2 skeleton tracking is not available: no usable libNiTE2"):
        bpy.ops.ksynth.live_start()
    assert live.current() is None
    files = sorted(require_data("depth", "skeltrack").glob("depth-data-*"))[:3]
    depth = np.stack([np.fromfile(f, dtype="<u2").reshape(480, 640) for f in files])
    s.source_kind, s.source_path = "FILE", str(write_oni(tmp_path / "take.oni", depth, fov=(1.0145, 0.7898)))
    with pytest.raises(RuntimeError, match="NiTE2 skeleton tracking is not available"):
        bpy.ops.ksynth.live_start()
    assert live.current() is None


def test_an_oni_played_live_keeps_only_its_last_frames(addon, tmp_path, monkeypatch):
    """Live plays an .oni with Real Time off frame by frame (OpenNI2's stepping): the source keeps the last
    frames only, as a live device does, not every depth image of the take (0.6 MB each at 640x480)."""
    from kinect_synth_addon.blender import operators
    from kinect_synth_addon.sources import openni_device as od
    from kinect_synth_addon.sources.nite import NITE_LIB
    from kinect_synth_addon.sources.oni import write_oni

    try:
        od.check_openni_package()
        od.find_openni2()
    except od.OpenNI2Error as e:
        pytest.skip(str(e))
    bpy = addon
    (tmp_path / "nite").mkdir()
    (tmp_path / "nite" / NITE_LIB).touch()  # passes Start's check; not loaded below (no NiTE2 here)
    monkeypatch.setenv("NITE2_REDIST64", str(tmp_path / "nite"))
    files = sorted(require_data("depth", "skeltrack").glob("depth-data-*"))
    depth = np.stack([np.fromfile(f, dtype="<u2").reshape(480, 640) for f in files])
    n = 100
    oni = write_oni(tmp_path / "long.oni", depth[np.arange(n) % len(depth)], fov=(1.0145, 0.7898))
    s = bpy.context.scene.kinect_synth
    s.source_kind, s.source_path, s.realtime = "FILE", str(oni), False
    src = operators.make_live_source(bpy.context, s)
    assert src.stepping
    src.nite = None  # depth only: the frames are what is kept
    read = 0
    with src:
        t_end = time.perf_counter() + 60.0
        while not src.finished and time.perf_counter() < t_end:  # as the live worker polls it
            if src.read_latest() is not None:
                read += 1
            else:
                time.sleep(0.001)
    assert read == n and len(src.frames) <= 64


def test_record_is_set_before_start_and_the_status_line_says_which(addon, engine):
    """Record is read at Start (a take records all of it or none): while a session runs the panel greys the
    toggle out, so nobody turns it on mid-take believing the rest is recorded (Stop would write nothing), and
    the status line says when the session is not recording."""
    from kinect_synth_addon.blender import live, panels, pipeline
    from test_blender_panels import draw

    bpy = addon
    db, seq, _ = engine
    s = bpy.context.scene.kinect_synth
    s.record = False
    assert draw(panels.KSYNTH_PT_live, bpy.context).props_enabled["record"] is True
    session = live.begin(live.LiveSession(FakeSensor(seq, fps=30.0), pipeline.make_synthesizer(db, "six", "nn").step,
                                          s.target, record=s.record, action_name="rehearsal"), use_timer=False)
    while session.applied < 3 and not session.finished:
        session.tick()
        time.sleep(0.01)
    layout = draw(panels.KSYNTH_PT_live, bpy.context)
    read_at_start = ("record", "realtime", "live_lag")  # Real Time and Smoothing Lag are read at Start too
    assert [layout.props_enabled[p] for p in read_at_start] == [False] * 3 and "ksynth.live_stop" in layout.operators()
    assert session.status().endswith(" joints, not recording"), session.status()
    session.stop()
    layout = draw(panels.KSYNTH_PT_live, bpy.context)
    assert [layout.props_enabled[p] for p in read_at_start] == [True] * 3
    assert "rehearsal" not in bpy.data.actions


def test_the_scene_renamed_mid_take_still_times_the_take(addon, engine):
    """Start holds its scene by address as it does the rig: renamed mid-take, its frame rate still times the
    take's keys (before, the take was not written: the scene was looked up by its old name)."""
    from kinect_synth_addon.blender import live, pipeline, prefs

    bpy = addon
    db, _, _ = engine
    scene = bpy.context.scene
    scene.render.fps = 60
    s = _live_settings(bpy, require_data("mocap", "cmu", "asfamc"), require_data("mocap", "cmu", "asfamc", "35_01.amc"),
                       action="scene_take")
    pipeline.keep_database(db, prefs.db_sources(bpy.context, s), prefs.cache_path(bpy.context))
    assert bpy.ops.ksynth.live_start() == {"FINISHED"}
    session = live.current()
    assert session.wait_ready(30.0) and session.error is None
    scene.name = "Shot 010"
    _drive(session)
    assert session.error is None and "take 'scene_take'" in session.message, session.message
    ts = np.array([r.timestamp for r in session.recorded])
    res = session.result
    assert res.frame_end - res.frame_start == int(np.floor((ts[-1] - ts[0]) * 60 + 1e-6))  # 60 keys a second


def test_a_frame_change_does_not_replace_the_live_pose_with_the_rigs_action(addon, engine):
    """From the second take on the rig has an Action (the last take): a frame change (the timeline playing or
    scrubbed during the take) evaluates it over the live pose; the session shows its live pose again at once,
    so the rig does not flicker back to the old take between two sensor frames."""
    from kinect_synth_addon.blender import live, pipeline
    from kinect_synth_addon.blender.bake import bake_poses

    bpy = addon
    db, seq, _ = engine
    rig = bpy.context.scene.kinect_synth.target
    bake_poses(rig, np.zeros((20, 3)), np.zeros((20, 29, 3)), "last_take")  # the rest pose, keyed
    session = live.begin(live.LiveSession(FakeSensor(seq, fps=30.0), pipeline.make_synthesizer(db, "six", "nn").step,
                                          rig, action_name="second_take"), use_timer=False)
    while session.applied < 3 and not session.finished:
        session.tick()
        time.sleep(0.01)
    shown = np.array([b.rotation_quaternion for b in rig.pose.bones])
    assert np.abs(shown[:, 0]).min() < 0.999  # a live pose, not the rest pose
    for frame in (5, 6, 7):  # playback, with no new sensor pose in between
        bpy.context.scene.frame_set(frame)
        np.testing.assert_allclose(np.array([b.rotation_quaternion for b in rig.pose.bones]), shown, atol=1e-6)
    session.stop()
    bpy.context.scene.frame_set(3)  # the take over, the rig plays its (new) Action again
    assert rig.animation_data.action.name == "second_take"


def test_frames_that_come_during_the_calibration_are_not_lost(bpy, engine, tmp_path):
    """The performer's calibration pauses the live worker (here about half a second, a second or more on the
    default database) while a real-time source goes on: those frames are caught up on, so the take has no
    hole (its keys slerped across it) and the take file has every sensor frame."""
    from kinect_synth_addon.blender import live, pipeline
    from kinect_synth_addon.sources.base import RecordingSource
    from kinect_synth_addon.sources.recordings import load_recording

    db, _, _ = engine
    obj = _new_scene(bpy)
    sig = pipeline.load_signal(require_data("kinect", "utkinect", "joints_s01_e01.txt"))  # 30 fps, real Kinect
    n = 150
    sig = sig.__class__(sig.timestamps[:n], sig.positions[:n], sig.confidence[:n], sig.joint_names, sig.source,
                        sig.fps)
    raw = tmp_path / "calibrated.csv"
    session = live.begin(live.LiveSession(RecordingSource(sig, realtime=True),
                                          pipeline.make_live_step(db, "auto", "local", calibrate_frames=30, lag=3),
                                          obj, action_name="calibrated", raw_path=raw), use_timer=True)
    _drive(session)
    assert session.error is None and session.source_done
    assert max(session.synth_ms) > 150  # the calibration held the worker for many frames' time
    ts = np.array([r.timestamp for r in session.recorded])
    assert len(ts) == n and np.diff(ts).max() < 1.5 / 30
    kept = load_recording(raw)
    assert len(kept) == n and np.diff(kept.timestamps).max() < 1.5 / 30
    assert session.result.frame_end - session.result.frame_start == n - 1


def test_a_rehearsal_leaves_an_euler_rig_as_it_was(bpy, engine):
    """Live keys quaternions, so Start puts the rig's bones in quaternion mode; a take that writes no Action
    (Record off: a rehearsal) gives the bones their own rotation modes back, so the rig's Euler Action (a CMU
    BVH import's) plays again as before."""
    from kinect_synth_addon.blender import live, pipeline

    db, seq, _ = engine
    obj = _new_scene(bpy)
    for b in obj.pose.bones:
        b.rotation_mode = "ZXY"
    arm = obj.pose.bones["lhumerus"]
    arm.rotation_euler = (0.4, 0.2, -0.3)
    arm.keyframe_insert("rotation_euler", frame=1)
    session = live.begin(live.LiveSession(FakeSensor(seq, fps=30.0), pipeline.make_synthesizer(db, "six", "nn").step,
                                          obj, record=False), use_timer=False)
    while session.applied < 3 and not session.finished:
        session.tick()
        time.sleep(0.01)
    assert arm.rotation_mode == "QUATERNION"  # what the live pose is written in
    session.stop()
    assert session.result is None and {b.rotation_mode for b in obj.pose.bones} == {"ZXY"}
    bpy.context.scene.frame_set(1)
    np.testing.assert_allclose(tuple(arm.rotation_euler), (0.4, 0.2, -0.3), atol=1e-6)
def test_a_live_take_gives_the_bones_their_rotation_modes_back(bpy, engine):
    """Live poses quaternions, so it sets the bones to them for the take; a CMU BVH import's bones are Euler (ZYX),
    and its own Action no longer played on them after a take (0.6 m off). When the take ends the bones have their
    own modes back, the take keyed in them, and the importer's Action plays as it did."""
    from kinect_synth_addon.blender import live, pipeline
    from kinect_synth_addon.blender.bake import action_fcurves
    from kinect_synth_addon.core.bvh import UNIT_SCALES

    db, seq, _ = engine
    bpy.ops.wm.read_factory_settings(use_empty=True)
    scene = bpy.context.scene
    scene.render.fps, scene.render.fps_base = 30, 1.0
    bpy.ops.import_anim.bvh(filepath=str(require_data("mocap", "cmu", "bvh", "02_01.bvh")),
                            global_scale=UNIT_SCALES["cmu"])
    obj = next(o for o in scene.objects if o.type == "ARMATURE")
    imported = obj.animation_data.action
    modes = {pb.name: pb.rotation_mode for pb in obj.pose.bones}
    assert modes["LeftArm"] == "ZYX"

    def heads(frames=(1, 100, 300)):
        out = []
        for f in frames:
            scene.frame_set(f)
            out.append([tuple(obj.matrix_world @ pb.head) for pb in obj.pose.bones])
        return np.array(out)

    before = heads()
    n = 40
    src = FakeSensor(seq.__class__(seq.timestamps[:n], seq.positions[:n], seq.confidence[:n], seq.joint_names,
                                   seq.source, seq.fps), fps=30.0, speed=4.0)
    session = live.begin(live.LiveSession(src, pipeline.make_synthesizer(db, "six", "nn").step, obj.name,
                                          record=True, action_name="euler_take"), use_timer=True)
    assert obj.pose.bones["LeftArm"].rotation_mode == "QUATERNION"  # during the take
    _drive(session)
    assert session.error is None and session.result is not None, session.message
    assert {pb.name: pb.rotation_mode for pb in obj.pose.bones} == modes
    paths = {fc.data_path for fc in action_fcurves(session.result.action, obj)}
    assert 'pose.bones["LeftArm"].rotation_euler' in paths and not any("quaternion" in p for p in paths)
    obj.animation_data.action = imported
    if bpy.app.version >= (4, 4, 0):
        obj.animation_data.action_slot = imported.slots[0]
    np.testing.assert_allclose(heads(), before, atol=1e-5)


class ClockResettingSensor(FakeSensor):
    """A sensor whose clock starts again from zero at frame ``reset_at`` (a device that reconnected mid-take)."""

    def __init__(self, seq, reset_at, **kw):
        super().__init__(seq, **kw)
        self.reset_at = reset_at

    def _read_latest(self):
        f = super()._read_latest()
        if f is not None and self.i > self.reset_at:
            f.timestamp = (self.i - 1 - self.reset_at) / self.fps
        return f


def test_a_source_clock_that_goes_back_keeps_the_keys_in_order(bpy, engine, tmp_path):
    """A sensor whose clock starts again mid-take (a device that reconnected) used to put its later frames among
    the earlier ones' keys (the take sorted by time: two performances interleaved) and the take file dropped
    them (it keeps increasing times only).  The take now goes on from its last frame, one frame period on: every
    frame is keyed in order, the file has every frame, and the message warns, naming the frame and the key."""
    from kinect_synth_addon.blender import live, pipeline
    from kinect_synth_addon.sources.recordings import load_recording

    db, seq, _ = engine
    obj = _new_scene(bpy)
    n, reset_at = 90, 60  # frames 61-90 come stamped 0, 1/30, ...: the clock went back 2 s
    src = ClockResettingSensor(seq.__class__(seq.timestamps[:n], seq.positions[:n], seq.confidence[:n],
                                             seq.joint_names, seq.source, seq.fps), reset_at, fps=30.0, speed=4.0)
    raw = tmp_path / "reconnected.csv"
    session = live.begin(live.LiveSession(src, pipeline.make_synthesizer(db, "six", "nn").step, obj,
                                          action_name="reconnected", raw_path=raw), use_timer=False)
    seen, t_end = [], time.perf_counter() + 60.0
    while not session.finished and time.perf_counter() < t_end:
        session.tick()
        seen.append(session.status())
        time.sleep(1 / 120)
    assert session.error is None and session.result is not None, session.message
    assert any(st.endswith("; source clock went back at frame 61, take continued") for st in seen), seen[-3:]
    ts = np.array([r.timestamp for r in session.recorded])
    assert len(ts) == n and np.all(np.diff(ts) > 0)
    np.testing.assert_allclose(ts, np.arange(n) / 30.0, atol=1e-9)  # one frame period on, then on its own clock
    assert session.result.frame_end - session.result.frame_start == n - 1
    assert ("warning: the source's clock went back 1.97 s at sensor frame 61 of the take (key 61)"
            in session.message), session.message
    assert live.report_level(session) == {"WARNING"}
    kept = load_recording(raw)
    assert len(kept) == n and np.all(np.diff(kept.timestamps) > 0)


def test_live_refuses_a_rig_in_edit_mode_and_says_what_to_do(addon, engine):
    """Edit Mode shows the bones at rest: a take started there recorded with no pose in the viewport. Start
    now refuses, before loading anything, saying to Tab out (the rig stays in Edit Mode, its edits kept); so
    does a session made by a script.  Tabbed into Edit Mode mid-take, the take goes on and the status line says
    the pose is hidden there, until the rig is out of it again."""
    from kinect_synth_addon.blender import live, pipeline, prefs

    bpy = addon
    db, seq, _ = engine
    s = _live_settings(bpy, require_data("mocap", "cmu", "asfamc"), require_data("mocap", "cmu", "asfamc", "35_01.amc"),
                       action="edit_mode_take")  # a take Start would otherwise begin
    pipeline.keep_database(db, prefs.db_sources(bpy.context, s), prefs.cache_path(bpy.context))
    rig = s.target or bpy.context.active_object
    bpy.context.view_layer.objects.active = rig
    bpy.ops.object.mode_set(mode="EDIT")
    rig.data.edit_bones["lhumerus"].roll = 0.5
    said = f"'{rig.name}' is in Edit Mode, which shows its bones at rest, never the live pose: Tab to Object or " \
           f"Pose Mode, then Start (your bone edits are kept)"
    with pytest.raises(RuntimeError, match="is in Edit Mode") as ei:
        bpy.ops.ksynth.live_start()
    assert said in str(ei.value) and live.current() is None
    with pytest.raises(KinectSynthError) as ei:
        live.LiveSession(FakeSensor(seq), pipeline.make_synthesizer(db, "six", "nn").step, rig)
    assert str(ei.value) == said
    assert rig.mode == "EDIT" and rig.data.edit_bones["lhumerus"].roll == pytest.approx(0.5)

    bpy.ops.object.mode_set(mode="POSE")
    n = 60
    src = FakeSensor(seq.__class__(seq.timestamps[:n], seq.positions[:n], seq.confidence[:n], seq.joint_names,
                                   seq.source, seq.fps), fps=30.0)
    session = live.begin(live.LiveSession(src, pipeline.make_synthesizer(db, "six", "nn").step, rig,
                                          action_name="tabbed"), use_timer=False)
    while session.applied < 3 and not session.finished:
        session.tick()
        time.sleep(0.01)
    hidden = "is in Edit Mode, which hides the live pose: Tab out to see it"
    assert hidden not in session.status()
    bpy.ops.object.mode_set(mode="EDIT")
    session.tick()
    assert session.status().endswith(f"; '{rig.name}' {hidden}"), session.status()
    bpy.ops.object.mode_set(mode="POSE")
    session.tick()
    assert hidden not in session.status()
    _drive(session)
    assert session.error is None and f"take 'tabbed': {n} frames recorded" in session.message, session.message


class FakeNiTESensor:
    """A NiTE sensor stand-in: the worker's frame messages (every user NiTE tracks, as test_sources_openni's fake
    user stream makes them from a real UTKinect performer) paced at ``fps``, through the real OpenNI2Source's
    frame parsing and its user picker.  ``users_at(k)``: the users of frame ``k``."""

    def __new__(cls, seq, users_at, n, fps=30.0, speed=1.0, nite="unused"):
        from kinect_synth_addon.sources.openni_device import OpenNI2Source

        class _Sensor(OpenNI2Source):
            def _open(self):
                self.t0, self.i = time.perf_counter(), 0

            @property
            def finished(self):
                return self.i >= n

            def _read_new(self):
                due = min(n, int((time.perf_counter() - self.t0) * speed * fps) + 1)
                out = []
                while self.i < due:
                    m = {"index": self.i, "timestamp": round(self.i * 1e6 / fps), "frame_id": self.i + 1,
                         "depth": None, "skeletons": users_at(self.i)}
                    out.append(self._make_frame(m))
                    self.i += 1
                return out

            def _read_latest(self):
                new = self._read_new()
                return new[-1] if new else None

            def _close(self):
                pass

        src = _Sensor(uri="Dummy", nite=nite)  # never opened for real: no worker process
        src.name, src.fps = "fake NiTE sensor", fps
        return src


def test_the_status_line_and_the_message_say_which_nite_user_the_rig_follows(bpy, engine, monkeypatch):
    """NiTE tracks several people and its user picker chooses the one who drives the rig; Live did not say
    whom, nor that the rig passed to another.  The status line now names the user followed, says for a few
    seconds that the rig switched (and why: the nearest the centre, the one followed lost), and the message at
    Stop names the users and the sensor frame (and key) of the switch."""
    from kinect_synth_addon.blender import live, pipeline
    from test_sources_openni import _nite_user

    db, seq, _ = engine
    obj = _new_scene(bpy)
    monkeypatch.setattr(live, "USER_NOTE_SECONDS", 0.3)  # the switch's note, short enough to see it end

    def users_at(k):
        fr = seq.frame(k)
        if k < 30:  # the performer, and a bystander far to the side
            return [_nite_user(2, fr, 1.1), _nite_user(1, fr, 0.6)]
        return [_nite_user(2, fr, 1.1), _nite_user(3, fr, -0.2)]  # the performer left; another near the centre

    n = 120
    src = FakeNiTESensor(seq, users_at, n, fps=30.0, speed=2.0)
    session = live.begin(live.LiveSession(src, pipeline.make_synthesizer(db, "six", "nn").step, obj,
                                          action_name="two_people"), use_timer=False)
    seen, t_end = [], time.perf_counter() + 60.0
    while not session.finished and time.perf_counter() < t_end:
        session.tick()
        seen.append((src.i, session.status()))
        time.sleep(1 / 120)
    assert session.error is None and session.result is not None, session.message
    [(t, was, now)] = src.user_picker.switches  # the performer lost about half a second after last seen
    lost = round(t * 30)
    assert (was, now) == (1, 3) and 29 + 15 <= lost <= 29 + 16
    assert session.user_switches == [(lost + 1, pytest.approx(t), 1, 3)]  # sensor frame numbers count from 1
    before = [st for i, st in seen if 5 < i < lost and " fps" in st]
    switched = [st for _i, st in seen if "switched" in st]
    after = [st for i, st in seen if i > lost + 30 and " fps" in st]
    assert before and all(st.endswith("; following NiTE user 1") for st in before), before[-3:]
    assert switched and all(st.endswith("; switched to NiTE user 3 (nearest the centre; user 1 lost)")
                            for st in switched), switched[-3:]
    assert after and after[-1].endswith("; following NiTE user 3"), after[-3:]
    assert (f"followed NiTE user 1, then user 3 from sensor frame {lost + 1} (key {lost + 1}) (the user nearest "
            f"the centre, once the one followed was lost)") in session.message, session.message
    assert live.report_level(session) == {"INFO"}  # who is followed is not a problem
