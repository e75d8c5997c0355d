"""Operators: thin translations of UI actions into engine calls; errors reported, never raised at the user."""

from __future__ import annotations

import threading
from pathlib import Path

import bpy
from bpy.props import BoolProperty

from ..core.errors import KinectSynthError
from . import live, pipeline
from .prefs import cache_path, db_sources, get_prefs


def _settings(context):
    return context.scene.kinect_synth


def _target(context, settings):
    obj = settings.target
    if obj is None and context.active_object is not None and context.active_object.type == "ARMATURE":
        obj = context.active_object
    if obj is None:
        raise KinectSynthError("no target armature: pick one in the Target panel or add the sample rig")
    return obj


def _source_file(settings) -> Path:
    if not settings.source_path.strip():
        raise KinectSynthError("no source file: choose a recording or a mocap clip in the Source panel")
    path = Path(bpy.path.abspath(settings.source_path))
    if not path.is_file():
        raise KinectSynthError(f"{path}: no such file")
    return path


def _scene_fps(scene) -> float:
    return scene.render.fps / scene.render.fps_base


# ---------------------------------------------------------------------- rig
class KSYNTH_OT_add_rig(bpy.types.Operator):
    """Add the sample 87-DOF armature (CMU topology, the engine's rest pose) with simple body shapes"""

    bl_idname = "ksynth.add_rig"
    bl_label = "Add Kinect Synth Rig"
    bl_options = {"REGISTER", "UNDO"}

    body: BoolProperty(name="Body Shapes", default=True, description="Add a simple skinned body mesh")

    def execute(self, context):
        from .rig import build_rig

        try:
            obj = build_rig(context, with_body=self.body, collection=context.collection)
        except KinectSynthError as e:
            self.report({"ERROR"}, str(e))
            return {"CANCELLED"}
        obj.location = context.scene.cursor.location
        for o in context.selected_objects:
            o.select_set(False)
        obj.select_set(True)
        context.view_layer.objects.active = obj
        settings = _settings(context)
        if settings.target is None:
            settings.target = obj
        return {"FINISHED"}


# ---------------------------------------------------------------------- database
class DatabaseJob:
    """A database build in a worker thread; the modal operator and the panel read its progress."""

    def __init__(self):
        self.thread = None
        self.cancel = threading.Event()
        self.progress = 0.0
        self.message = ""
        self.error = None
        self.db = None

    @property
    def running(self):
        return self.thread is not None and self.thread.is_alive()

    def start(self, sources, cache, rebuild):
        self.cancel.clear()
        self.progress, self.message, self.error, self.db = 0.0, "starting", None, None

        def cb(frac, msg=""):
            self.progress, self.message = float(frac), str(msg)

        def work():
            try:
                self.db = pipeline.load_database(sources, cache, progress=cb, cancel=self.cancel.is_set,
                                                 rebuild=rebuild)
                self.message = self.db.summary()
                self.progress = 1.0
            except KinectSynthError as e:
                self.error = str(e)
            except Exception as e:
                self.error = f"{type(e).__name__}: {e}"

        self.thread = threading.Thread(target=work, name="kinect-synth-db", daemon=True)
        self.thread.start()


DB_JOB = DatabaseJob()


class KSYNTH_OT_build_database(bpy.types.Operator):
    """Load the motion database from its cache, or build it from the sources (Esc cancels)"""

    bl_idname = "ksynth.build_database"
    bl_label = "Build Database"

    rebuild: BoolProperty(name="Rebuild", default=False, description="Ignore the cache and build again")

    _timer = None

    def _args(self, context):
        return db_sources(context, _settings(context)), cache_path(context)

    def execute(self, context):  # synchronous (scripts, background)
        try:
            srcs, cache = self._args(context)
            db = pipeline.load_database(srcs, cache, rebuild=self.rebuild)
        except KinectSynthError as e:
            self.report({"ERROR"}, str(e))
            return {"CANCELLED"}
        DB_JOB.db, DB_JOB.progress, DB_JOB.message = db, 1.0, db.summary()
        self.report({"INFO"}, f"database: {db.summary()}")
        return {"FINISHED"}

    def invoke(self, context, event):
        if DB_JOB.running:
            self.report({"WARNING"}, "the database is already being built")
            return {"CANCELLED"}
        try:
            srcs, cache = self._args(context)
        except KinectSynthError as e:
            self.report({"ERROR"}, str(e))
            return {"CANCELLED"}
        DB_JOB.start(srcs, cache, self.rebuild)
        wm = context.window_manager
        self._timer = wm.event_timer_add(0.1, window=context.window)
        wm.modal_handler_add(self)
        return {"RUNNING_MODAL"}

    def modal(self, context, event):
        if event.type == "ESC":
            DB_JOB.cancel.set()
        if event.type == "TIMER":
            for area in context.screen.areas if context.screen else ():
                if area.type == "VIEW_3D":
                    area.tag_redraw()
            if not DB_JOB.running:
                context.window_manager.event_timer_remove(self._timer)
                if DB_JOB.error:
                    self.report({"WARNING"} if DB_JOB.cancel.is_set() else {"ERROR"}, DB_JOB.error)
                    return {"CANCELLED"}
                self.report({"INFO"}, f"database: {DB_JOB.message}")
                return {"FINISHED"}
        return {"PASS_THROUGH"}


class KSYNTH_OT_cancel_database(bpy.types.Operator):
    """Cancel the database build"""

    bl_idname = "ksynth.cancel_database"
    bl_label = "Cancel"

    @classmethod
    def poll(cls, context):
        return DB_JOB.running

    def execute(self, context):
        DB_JOB.cancel.set()
        return {"FINISHED"}


def _database(context, settings, progress=None):
    return pipeline.load_database(db_sources(context, settings), cache_path(context), progress=progress)


# ---------------------------------------------------------------------- bake
class KSYNTH_OT_bake(bpy.types.Operator):
    """Synthesize the source file (or take a mocap clip's poses) and bake every DOF on every frame into a new Action"""

    bl_idname = "ksynth.bake"
    bl_label = "Bake to Action"
    bl_options = {"REGISTER", "UNDO"}

    def execute(self, context):
        from .retarget_bake import bake_take

        s = _settings(context)
        wm = context.window_manager
        wm.progress_begin(0, 100)
        try:
            obj = _target(context, s)
            path = _source_file(s)
            mode = s.clip_mode if pipeline.is_mocap(path) else "synth"
            db = None
            if mode != "clip":
                db = _database(context, s)

            def progress(frac, msg=""):
                wm.progress_update(int(100 * frac))

            motion = pipeline.take_from_file(path, mode=mode, db=db, joints=s.joint_set, method=s.method,
                                             noise_cm=s.noise_cm, progress=progress, smooth=s.smooth)
            if s.frame_end:
                n = s.frame_end - s.frame_start + 1
                if n < 1:
                    raise KinectSynthError(f"end frame {s.frame_end} is before start frame {s.frame_start}")
                fps = _scene_fps(context.scene) if s.match_scene_fps else motion.fps
                motion = motion.resampled(fps).slice(0, n)
            name = s.action_name.replace("{name}", path.stem) if s.action_name.strip() else path.stem
            results = bake_take(obj, motion, name, s.frame_start,
                                fps=_scene_fps(context.scene) if s.match_scene_fps else None,
                                world_space=s.world_space, bone_map=s.bone_map, foot_lock=s.foot_lock,
                                root_motion=s.root_motion, onto=s.bake_onto)
        except KinectSynthError as e:
            self.report({"ERROR"}, str(e))
            return {"CANCELLED"}
        finally:
            wm.progress_end()
        res = results[-1]
        names = " and ".join(repr(r.action.name) for r in results)
        self.report({"INFO"}, f"baked {names}: frames {res.frame_start}-{res.frame_end}, {res.n_curves} curves")
        return {"FINISHED"}


# ---------------------------------------------------------------------- live
def make_live_source(context, settings):
    """The Source for the Live panel: a device, an .oni, a recording or a stand-in mocap performer."""
    from ..sources.base import RecordingSource

    if settings.source_kind == "SENSOR":
        from ..sources.openni_device import OpenNI2Source

        p = get_prefs(context)
        return OpenNI2Source(redist=(p.openni_redist or None) if p else None, nite=(p.nite_redist or None) if p else None)
    path = _source_file(settings)
    if path.suffix.lower() == ".oni":
        from ..sources.openni_device import OpenNI2Source

        p = get_prefs(context)
        return OpenNI2Source(file=path, redist=(p.openni_redist or None) if p else None,
                             nite=(p.nite_redist or None) if p else None, stepping=not settings.realtime)
    seq = pipeline.load_signal(path, noise_cm=settings.noise_cm)
    return RecordingSource(seq, realtime=settings.realtime)


class KSYNTH_OT_live_start(bpy.types.Operator):
    """Start live capture: the source is read and synthesized in a worker thread, the newest pose shown here (Esc stops)"""

    bl_idname = "ksynth.live_start"
    bl_label = "Start"

    _timer = None

    @classmethod
    def poll(cls, context):
        s = live.current()
        return s is None or s.finished

    def _session(self, context):
        s = _settings(context)
        obj = _target(context, s)
        db = _database(context, s)
        sensor = s.source_kind != "FILE" or not pipeline.is_mocap(s.source_path)
        step = pipeline.make_live_step(db, s.joint_set, s.method, lag=s.live_lag, sensor=sensor)
        source = make_live_source(context, s)
        name = s.action_name.replace("{name}", "live") if s.action_name.strip() else "KinectSynthLive"
        return live.LiveSession(source, step, obj.name, record=s.record, action_name=name,
                                frame_start=s.frame_start, world_space=s.world_space, scene_name=context.scene.name)

    def execute(self, context):  # no window: drive the consumer from bpy.app.timers
        try:
            live.begin(self._session(context), use_timer=True)
        except KinectSynthError as e:
            self.report({"ERROR"}, str(e))
            return {"CANCELLED"}
        return {"FINISHED"}

    def invoke(self, context, event):
        if context.window is None:
            return self.execute(context)
        try:
            live.begin(self._session(context), use_timer=False)
        except KinectSynthError as e:
            self.report({"ERROR"}, str(e))
            return {"CANCELLED"}
        wm = context.window_manager
        self._timer = wm.event_timer_add(live.TIMER_INTERVAL, window=context.window)
        wm.modal_handler_add(self)
        return {"RUNNING_MODAL"}

    def modal(self, context, event):
        session = live.current()
        if event.type == "ESC" and event.value == "PRESS" and session is not None:
            session.stop()
        elif event.type == "TIMER" and session is not None:
            session.tick()
        if session is None or session.finished:
            context.window_manager.event_timer_remove(self._timer)
            msg = (session.message if session is not None else live.last_message()) or "live capture stopped"
            self.report({"ERROR"} if session is not None and session.error else {"INFO"}, msg)
            return {"FINISHED"}
        return {"PASS_THROUGH"}


class KSYNTH_OT_live_stop(bpy.types.Operator):
    """Stop live capture; when recording, write the take as an Action"""

    bl_idname = "ksynth.live_stop"
    bl_label = "Stop"
    bl_options = {"REGISTER", "UNDO"}

    @classmethod
    def poll(cls, context):
        s = live.current()
        return s is not None and not s.finished

    def execute(self, context):
        session = live.current()
        session.stop()
        self.report({"ERROR"} if session.error else {"INFO"}, session.message)
        return {"FINISHED"}


classes = (
    KSYNTH_OT_add_rig,
    KSYNTH_OT_build_database,
    KSYNTH_OT_cancel_database,
    KSYNTH_OT_bake,
    KSYNTH_OT_live_start,
    KSYNTH_OT_live_stop,
)


def menu_add_rig(self, context):
    self.layout.operator(KSYNTH_OT_add_rig.bl_idname, icon="ARMATURE_DATA")
