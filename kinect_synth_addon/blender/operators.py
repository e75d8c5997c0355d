"""Operators: thin translations of UI actions into engine calls; errors reported, never raised at the user."""

from __future__ import annotations

import threading
import time
import traceback
from pathlib import Path

import bpy
from bpy.props import BoolProperty

from ..core.deps import require_scipy
from ..core.errors import KinectSynthError
from . import live, pipeline
from .prefs import cache_path, db_sources, get_prefs, recordings_path


def _settings(context):
    return context.scene.kinect_synth


def _target(context, settings):
    obj = settings.target
    if obj is None and context.active_object is not None and context.active_object.type == "ARMATURE":
        obj = context.active_object
    if obj is None:
        raise KinectSynthError("no target armature: pick one in the Target panel or add the sample rig")
    _check_in_scene(obj, context.scene)
    from .rig import save_edit_bones

    save_edit_bones(obj)  # in Edit Mode: its checks read the bones as edited, not as they were
    return obj


def _check_in_scene(obj, scene):
    """A deleted armature lives on while the Target field holds it: never key an object the scene lacks."""
    if scene is None or scene not in obj.users_scene:
        where = f" {scene.name!r}" if scene is not None else ""
        raise KinectSynthError(f"the target armature {obj.name!r} is not in this scene{where}: pick one in the "
                               f"Target panel")


def _source_file(settings) -> Path:
    if not settings.source_path.strip():
        raise KinectSynthError("no source file: choose a recording or a mocap clip in the Source panel")
    path = Path(bpy.path.abspath(settings.source_path))
    if not path.is_file():
        raise KinectSynthError(f"{path}: no such file")
    return path


def _scene_fps(scene) -> float:
    return scene.render.fps / scene.render.fps_base


def error_text(e: BaseException) -> str:
    """One line for the UI: a KinectSynthError as it is, anything else (a bug, an OS error) with its type;
    the traceback of the latter goes to the console only, for a bug report."""
    if isinstance(e, KinectSynthError):
        return str(e)
    traceback.print_exc()
    return f"{type(e).__name__}: {e}"


def _fail(op, e: BaseException):
    op.report({"ERROR"}, error_text(e))
    return {"CANCELLED"}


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
        except Exception as e:
            return _fail(self, e)
        obj.location = context.scene.cursor.location
        for o in context.selected_objects:
            o.select_set(False)
        obj.select_set(True)
        context.view_layer.objects.active = obj
        settings = _settings(context)
        if settings.target is None:
            settings.target = obj
        return {"FINISHED"}


# ---------------------------------------------------------------------- worker jobs
class WorkerJob:
    """Long work in a worker thread, so Blender's UI never blocks; modal operators and panels read
    its progress.  The work is pure engine code: everything from bpy is read on the main thread
    before it starts, and its result is applied there after it ends."""

    def __init__(self, name: str):
        self.name = name
        self.thread = None
        self.cancel = threading.Event()
        self.progress = 0.0
        self.message = ""
        self.error = None
        self.result = None
        self.finishing = None  # the MainThreadSteps that end the job on the main thread, while they run

    @property
    def running(self):
        """The worker thread is running."""
        return self.thread is not None and self.thread.is_alive()

    @property
    def busy(self):
        """The worker thread is running, or the main thread is finishing its work (:attr:`finishing`)."""
        return self.running or self.finishing is not None

    def close_finishing(self):
        """End the main-thread steps early (main thread): their cleanup runs, their result is dropped."""
        work, self.finishing = self.finishing, None
        if work is not None:
            work.close()

    def start(self, work, done_message=None):
        """Run ``work(progress, cancelled)`` in a thread; ``progress(fraction, message)`` may be called
        from it, ``cancelled()`` is true once the user cancels."""
        if self.busy:
            raise KinectSynthError(f"the {self.name} is already running")
        self.cancel.clear()
        self.progress, self.message, self.error, self.result = 0.0, "starting", None, None

        def cb(frac, msg=""):
            self.progress, self.message = float(frac), str(msg)

        def run():
            try:
                self.result = work(cb, self.cancel.is_set)
                self.progress = 1.0
                self.message = done_message(self.result) if done_message else "done"
            except Exception as e:  # reported in the UI, never a traceback at the user
                self.error = error_text(e)

        self.thread = threading.Thread(target=run, name=f"kinect-synth-{self.name}", daemon=True)
        self.thread.start()

    def wait(self, timeout=None) -> bool:
        """Block until the work ends (scripts and tests); true if it has."""
        if self.thread is not None:
            self.thread.join(timeout)
        return not self.running


STEP_SECONDS = 0.04  # main-thread work per timer tick while a bake's keys are solved (Blender gets the rest)
STEP_INTERVAL = 0.01  # the timer's interval meanwhile


class MainThreadSteps:
    """Work that needs bpy (so it runs on the main thread) done a slice at a time between the UI's events: ``steps``
    is a generator yielding ``(fraction, message)`` pairs and returning the result (a function such as
    :func:`.retarget_bake.bake_take_steps`).  :meth:`step` works for about ``seconds``; :meth:`close` ends it
    early, running the generator's cleanup (its ``finally`` blocks)."""

    def __init__(self, steps):
        self._steps = steps
        self.progress, self.message = 0.0, ""
        self.done, self.result = False, None

    def step(self, seconds: float = STEP_SECONDS) -> bool:
        """At least one step, and more until ``seconds`` have passed; true once the work is done (:attr:`result`).
        An error in the work is raised here (the generator has then ended, its cleanup done)."""
        t0 = time.perf_counter()
        try:
            while True:
                self.progress, self.message = next(self._steps)
                if time.perf_counter() - t0 >= seconds:
                    return False
        except StopIteration as stop:
            self.done, self.result = True, stop.value
            return True

    def close(self):
        self._steps.close()


class DatabaseJob(WorkerJob):
    """A database build in a worker thread."""

    def __init__(self):
        super().__init__("database build")

    @property
    def db(self):
        return self.result

    @db.setter
    def db(self, value):
        self.result = value

    def start(self, sources, cache, rebuild):
        super().start(lambda cb, cancelled: pipeline.load_database(sources, cache, progress=cb, cancel=cancelled,
                                                                   rebuild=rebuild),
                      done_message=lambda db: db.summary())


DB_JOB = DatabaseJob()
BAKE_JOB = WorkerJob("bake")


def shutdown(timeout: float = 5.0) -> list[str]:
    """For unregister: cancel the worker jobs and wait for them (no thread outlives the add-on), and drop
    their results.  Returns the names of jobs still running after ``timeout`` seconds each."""
    jobs = (BAKE_JOB, DB_JOB)
    for job in jobs:
        job.cancel.set()
        job.close_finishing()  # a bake solving its keys on the main thread: the armature as it was
    stuck = [job.name for job in jobs if not job.wait(timeout)]
    for job in jobs:
        job.result = None
    return stuck


def _redraw(context):
    for area in context.screen.areas if context.screen else ():
        if area.type == "VIEW_3D":
            area.tag_redraw()


def _status(context, text):
    """The job's progress in the status bar too (the panel may be closed or scrolled away); None clears it."""
    workspace = getattr(context, "workspace", None)
    if workspace is not None:
        workspace.status_text_set(text)


class _JobOperator:
    """Shared modal loop: poll the job on a timer, Esc cancels it, finish on the main thread."""

    _timer = None
    job = None  # the WorkerJob

    def _begin_modal(self, context):
        wm = context.window_manager
        self._timer = wm.event_timer_add(0.1, window=context.window)
        wm.modal_handler_add(self)
        return {"RUNNING_MODAL"}

    def _end_modal(self, context):
        if self._timer is not None:
            context.window_manager.event_timer_remove(self._timer)
            self._timer = None
        _status(context, None)

    def modal(self, context, event):
        try:
            if self.job.finishing is not None:
                return self._modal_finishing(context, event)
            if event.type == "ESC":
                self.job.cancel.set()
            if event.type == "TIMER":
                _redraw(context)
                job = self.job
                _status(context, f"Kinect Synth {job.name}: {100 * job.progress:.0f}%"
                                 + (f", {job.message}" if job.message else "") + " (Esc cancels)")
                if not self.job.running:
                    if self.job.error:
                        self._end_modal(context)
                        self.report({"WARNING"} if self.job.cancel.is_set() else {"ERROR"}, self.job.error)
                        return {"CANCELLED"}
                    result = self.finish(context)  # may go on with main-thread steps (_begin_finishing)
                    if self.job.finishing is None:
                        self._end_modal(context)
                    return result
            return {"PASS_THROUGH"}
        except Exception as e:  # never leave a timer, a worker or main-thread steps behind
            self.job.cancel.set()
            self.job.close_finishing()
            self._end_modal(context)
            return _fail(self, e)

    def _begin_finishing(self, context, steps):
        """After the worker: go on with ``steps`` (a generator, see :class:`MainThreadSteps`) on the main thread, a
        slice per timer tick; :meth:`finished` gets their result."""
        self.job.finishing = MainThreadSteps(steps)
        self.job.progress, self.job.message = 0.0, ""
        wm = context.window_manager
        if self._timer is not None:
            wm.event_timer_remove(self._timer)
        self._timer = wm.event_timer_add(STEP_INTERVAL, window=context.window)
        return {"RUNNING_MODAL"}

    def _modal_finishing(self, context, event):
        job, work = self.job, self.job.finishing
        if event.type == "ESC" or job.cancel.is_set():  # Esc, the panel's Cancel, a file being loaded
            at = f" ({work.message})" if work.message else ""
            job.close_finishing()
            self._end_modal(context)
            job.error = f"the {job.name} was cancelled{at}: {self.cancelled_text}"
            self.report({"WARNING"}, job.error)
            return {"CANCELLED"}
        if event.type != "TIMER":
            return {"RUNNING_MODAL"}  # the armature is being worked on: no edits meanwhile, as in Blender's bakes
        try:
            done = work.step()
        except Exception as e:  # the work has ended and cleaned up after itself
            job.finishing = None
            self._end_modal(context)
            job.error = error_text(e)
            self.report({"ERROR"}, job.error)
            return {"CANCELLED"}
        if done:
            job.finishing = None
            self._end_modal(context)
            return self.finished(context, work.result)
        job.progress, job.message = work.progress, work.message
        _redraw(context)
        _status(context, f"Kinect Synth {job.name}: {100 * work.progress:.0f}%, {work.message} (Esc cancels)")
        return {"RUNNING_MODAL"}

    cancelled_text = "nothing was changed"

    def finished(self, context, result):
        """The main-thread steps' result (:meth:`_begin_finishing`)."""
        return {"FINISHED"}

    def cancel(self, context):
        """Blender ends the operator (a file is loaded, the window closes): stop its work with it."""
        self.job.cancel.set()
        self.job.close_finishing()
        self._end_modal(context)


class _CancelJob:
    job = None  # the WorkerJob

    @classmethod
    def poll(cls, context):
        return cls.job.busy

    def execute(self, context):
        self.job.cancel.set()
        return {"FINISHED"}


# ---------------------------------------------------------------------- database
class KSYNTH_OT_build_database(_JobOperator, bpy.types.Operator):
    """Load the motion database from its cache, or build it from the sources (Esc cancels)"""

    bl_idname = "ksynth.build_database"
    bl_label = "Build Database"

    rebuild: BoolProperty(name="Rebuild", default=False, description="Ignore the cache and build again")
    job = DB_JOB

    def _args(self, context):
        require_scipy()  # an extension whose scipy does not load says why (core.deps), not a traceback
        return db_sources(context, _settings(context)), cache_path(context)

    def execute(self, context):  # synchronous (scripts, background)
        try:
            srcs, cache = self._args(context)
            db = pipeline.load_database(srcs, cache, rebuild=self.rebuild)
        except Exception as e:
            return _fail(self, e)
        DB_JOB.db, DB_JOB.progress, DB_JOB.message = db, 1.0, db.summary()
        self.report(*_with_warnings(f"database: {db.summary()}", db.meta.get("warnings", [])))
        return {"FINISHED"}

    def invoke(self, context, event):
        if DB_JOB.running:
            self.report({"WARNING"}, "the database is already being built")
            return {"CANCELLED"}
        try:
            srcs, cache = self._args(context)
            DB_JOB.start(srcs, cache, self.rebuild)
        except Exception as e:
            return _fail(self, e)
        return self._begin_modal(context)

    def finish(self, context):
        try:
            warnings = DB_JOB.db.meta.get("warnings", []) if DB_JOB.db is not None else []
            self.report(*_with_warnings(f"database: {DB_JOB.message}", warnings))
        except Exception as e:
            return _fail(self, e)
        return {"FINISHED"}


class KSYNTH_OT_cancel_database(_CancelJob, bpy.types.Operator):
    """Cancel the database build"""

    bl_idname = "ksynth.cancel_database"
    bl_label = "Cancel"
    job = DB_JOB


def _with_warnings(msg: str, warnings) -> tuple:
    """A report's (level, text): a warning with the first of them and how many more, else info."""
    if not warnings:
        return {"INFO"}, msg
    more = f" (and {len(warnings) - 1} more warning(s))" if len(warnings) > 1 else ""
    return {"WARNING"}, f"{msg}; warning: {warnings[0]}{more}"


# ---------------------------------------------------------------------- bake
SENSOR_BAKE = "Bake works on a file; record a live take with Start/Stop"


def bake_request(context) -> dict:
    """Everything a bake needs from the scene, read on the main thread (the worker never touches bpy)."""
    require_scipy()  # an extension whose scipy does not load says why (core.deps), not a traceback
    s = _settings(context)
    if s.source_kind == "SENSOR":  # the file field is hidden then: never bake what it still holds
        raise KinectSynthError(SENSOR_BAKE)
    obj = _target(context, s)
    path = _source_file(s)
    mode = s.clip_mode if pipeline.is_mocap(path) else "synth"
    frame_end = s.frame_end if s.use_frame_end else None  # None: the whole take
    if frame_end is not None and frame_end < s.frame_start:
        raise KinectSynthError(f"end frame {frame_end} is before start frame {s.frame_start}")
    from .retarget_bake import overridden_keys, take_target

    bone_map = s.bone_map
    if bone_map == "FILE":
        if not s.bone_map_file.strip():
            raise KinectSynthError("Bone Map is Bone Map File: pick your bone map's JSON file in Bone Map File")
        bone_map = bpy.path.abspath(s.bone_map_file)
    plan = take_target(obj, bone_map, s.root_motion, s.bake_onto)  # a map that does not fit stops it here
    notes = []
    note = overridden_keys(obj, plan)  # an IK, a driver: the keys would not be what the rig shows
    if note:
        notes.append(note)
    if s.world_space and plan is not None:  # a character's path is its Root Motion's
        notes.append(f"World Space is for the Kinect Synth rig: on {obj.name!r} the take follows the armature "
                     f"object (Root Motion sets its path)")
    return {"target": obj.as_pointer(), "target_name": obj.name, "scene": context.scene.as_pointer(), "path": path,
            "mode": mode,
            "db_sources": db_sources(context, s) if mode != "clip" else None, "cache": cache_path(context),
            "joints": s.joint_set, "method": s.method, "noise_cm": s.noise_cm, "smooth": s.smooth,
            "smooth_strength": s.smooth_strength, "quality": s.bake_quality.lower(),
            "frame_start": s.frame_start, "frame_end": frame_end,
            "fps": _scene_fps(context.scene) if s.match_scene_fps else None,
            "action_name": s.action_name.replace("{name}", path.stem) if s.action_name.strip() else path.stem,
            "world_space": s.world_space, "bone_map": bone_map, "foot_lock": s.foot_lock,
            "root_motion": s.root_motion, "onto": s.bake_onto, "notes": notes}


def bake_motion(req: dict, progress=None, cancel=None):
    """The take of a bake request (pure engine work: runs in the bake's worker thread)."""
    def phase(lo, hi):
        return None if progress is None else (lambda f, msg="": progress(lo + (hi - lo) * f, msg))

    db = None
    if req["mode"] != "clip":
        db = pipeline.load_database(req["db_sources"], req["cache"], progress=phase(0.0, 0.2), cancel=cancel)
    motion = pipeline.take_from_file(req["path"], mode=req["mode"], db=db, joints=req["joints"],
                                     method=req["method"], noise_cm=req["noise_cm"], progress=phase(0.2, 1.0),
                                     cancel=cancel, smooth=req["smooth"], smooth_strength=req["smooth_strength"],
                                     quality=req["quality"])
    if req["frame_end"] is not None:
        n = req["frame_end"] - req["frame_start"] + 1
        motion = motion.resampled(req["fps"] or motion.fps).slice(0, n)
    return motion


def bake_finish(req: dict, motion):
    """Key the take onto the request's armature (main thread); returns the bake results."""
    from .retarget_bake import run_steps

    return run_steps(bake_finish_steps(req, motion))


def bake_finish_steps(req: dict, motion):
    """:func:`bake_finish` as a generator of ``(fraction, message)`` steps for the main thread (a Rigify rig's
    controls are solved a step at a time: :func:`.retarget_bake.bake_take_steps`); returns the bake results."""
    from .retarget_bake import bake_take_steps

    from .rig import object_at

    obj = object_at(req["target"])
    if obj is None:
        raise KinectSynthError(f"the target armature {req['target_name']!r} was removed during the bake")
    _check_in_scene(obj, object_at(req["scene"], bpy.data.scenes))
    return (yield from bake_take_steps(obj, motion, req["action_name"], req["frame_start"], fps=req["fps"],
                                       world_space=req["world_space"], bone_map=req["bone_map"],
                                       foot_lock=req["foot_lock"], root_motion=req["root_motion"], onto=req["onto"]))


class KSYNTH_OT_bake(_JobOperator, bpy.types.Operator):
    """Synthesize the source file (or take a mocap clip's poses) and bake every DOF on every frame into a new
    Action; synthesis runs in the background (Esc cancels)"""

    bl_idname = "ksynth.bake"
    bl_label = "Bake to Action"
    bl_options = {"REGISTER", "UNDO"}
    job = BAKE_JOB
    _req = None

    @classmethod
    def poll(cls, context):
        scene = getattr(context, "scene", None)
        if scene is not None and scene.kinect_synth.source_kind == "SENSOR":
            cls.poll_message_set(SENSOR_BAKE)
            return False
        return not BAKE_JOB.busy

    def _report_done(self, req, results, motion):
        res = results[-1]
        names = " and ".join(repr(r.action.name) for r in results)
        msg = f"baked {names}: frames {res.frame_start}-{res.frame_end}, {res.n_curves} curves"
        msg += "".join(f"; {r.kept}" for r in results if r.kept)
        self.report(*_with_warnings(msg, req["notes"] + motion.meta.get("warnings", [])))
        return {"FINISHED"}

    def execute(self, context):  # synchronous (scripts, background)
        wm = context.window_manager
        wm.progress_begin(0, 100)
        try:
            req = bake_request(context)
            motion = bake_motion(req, progress=lambda f, msg="": wm.progress_update(int(100 * f)))
            results = bake_finish(req, motion)
            return self._report_done(req, results, motion)
        except Exception as e:
            return _fail(self, e)
        finally:
            wm.progress_end()

    def invoke(self, context, event):
        if context.window is None or bpy.app.background:
            return self.execute(context)
        if DB_JOB.running:
            self.report({"WARNING"}, "the database is still being built: bake when it is ready")
            return {"CANCELLED"}
        try:
            self._req = bake_request(context)
            req = self._req
            BAKE_JOB.start(lambda cb, cancelled: bake_motion(req, progress=cb, cancel=cancelled),
                           done_message=lambda m: f"{len(m)} frames synthesized")
        except Exception as e:
            return _fail(self, e)
        return self._begin_modal(context)

    def finish(self, context):
        """The take is synthesized: key it, a slice of the work per timer tick (a Rigify rig's controls are
        solved frame by frame on the evaluated rig, which only the main thread may touch)."""
        return self._begin_finishing(context, bake_finish_steps(self._req, BAKE_JOB.result))

    cancelled_text = "nothing keyed, the armature is as it was"

    def finished(self, context, results):
        return self._report_done(self._req, results, BAKE_JOB.result)


class KSYNTH_OT_cancel_bake(_CancelJob, bpy.types.Operator):
    """Cancel the bake (nothing is keyed)"""

    bl_idname = "ksynth.cancel_bake"
    bl_label = "Cancel"
    job = BAKE_JOB


# ---------------------------------------------------------------------- live
def live_source_factory(context, settings):
    """What the Live panel's Source is, read on the main thread: a function (no bpy in it) that makes the
    Source (a device, an .oni, a recording or a stand-in mocap performer) in the live worker."""
    from ..sources.base import RecordingSource

    p = get_prefs(context)
    redist = (p.openni_redist or None) if p else None
    nite = (p.nite_redist or None) if p else None
    sensor = settings.source_kind == "SENSOR"
    path = None if sensor else _source_file(settings)
    realtime = bool(settings.realtime)
    if sensor or path.suffix.lower() == ".oni":
        from ..sources.nite import find_nite2
        from ..sources.openni_device import OpenNI2Source

        # depth has no skeleton without NiTE2: said at Start, not a take of untracked frames (the preference,
        # else NITE2_REDIST64)
        nite = find_nite2(nite)
        if sensor:
            return lambda: OpenNI2Source(redist=redist, nite=nite)
        # the last frames only, as a device keeps them: stepping keeps every depth frame by default (for a
        # bake), 0.6 MB each at 640x480, gigabytes over a long take that Live never looks at again
        return lambda: OpenNI2Source(file=path, redist=redist, nite=nite, stepping=not realtime, keep_frames=64)
    noise_cm = float(settings.noise_cm)
    return lambda: RecordingSource(pipeline.load_signal(path, noise_cm=noise_cm), realtime=realtime)


def make_live_source(context, settings):
    """The Source for the Live panel, made now (scripts; Start makes it in its worker)."""
    return live_source_factory(context, settings)()


def live_prepare(db_srcs, cache, joints, method, lag, sensor, make_source):
    """The live worker's preparation (pure engine work, no bpy): ``prepare(progress, cancelled)`` loads the
    database (from memory, its cache or its sources), builds the synthesizer and the source."""
    def prepare(progress, cancelled):
        def db_progress(frac, msg=""):
            progress(f"loading the database {100 * frac:.0f}%" + (f" ({msg})" if msg else ""))

        progress("loading the database")
        db = pipeline.load_database(db_srcs, cache, progress=db_progress, cancel=cancelled)
        if cancelled():
            return None, None
        progress("building the synthesizer")
        step = pipeline.make_live_step(db, joints, method, lag=lag, sensor=sensor)
        if cancelled():
            return None, None
        progress("reading the source")
        return make_source(), step

    return prepare


class KSYNTH_OT_live_start(bpy.types.Operator):
    """Start live capture: the source is read and synthesized in a worker thread, the newest pose shown here (Esc stops)"""

    bl_idname = "ksynth.live_start"
    bl_label = "Start"
    bl_options = {"REGISTER"}  # the take's Action gets its own undo step when it is written (live.push_undo)

    _timer = None

    @classmethod
    def poll(cls, context):
        s = live.current()
        if s is None or s.finished:
            return True
        cls.poll_message_set(live.ALREADY_RUNNING)  # a script's second Start: the reason, not "context is incorrect"
        return False

    def _session(self, context):
        """The session, everything from bpy read here (main thread); its worker loads the database, builds the
        synthesizer and opens the source (the operator returns at once)."""
        if DB_JOB.running:
            raise KinectSynthError("the database is still being built: start when it is ready")
        require_scipy()  # an extension whose scipy does not load says why (core.deps), not a traceback
        s = _settings(context)
        obj = _target(context, s)
        live.check_target(obj)  # before anything is loaded: a rig Live cannot drive is said at once
        sensor = s.source_kind != "FILE" or not pipeline.is_mocap(s.source_path)
        prepare = live_prepare(db_sources(context, s), cache_path(context), s.joint_set, s.method, s.live_lag,
                               sensor, live_source_factory(context, s))
        name = s.action_name.replace("{name}", "live") if s.action_name.strip() else "KinectSynthLive"
        raw = None
        if s.record and s.source_kind == "SENSOR":  # a file source is its own recording
            raw = recordings_path(context) / f"{bpy.path.clean_name(name)}_{time.strftime('%Y%m%d-%H%M%S')}.csv"
        return live.LiveSession(None, None, obj, record=s.record, action_name=name,
                                frame_start=s.frame_start, world_space=s.world_space, scene=context.scene,
                                raw_path=raw, prepare=prepare)

    def _started(self, session):
        """Start's report: a take file that cannot be written is said now (the take is kept as its Action)."""
        if session.raw_error:
            self.report({"WARNING"}, f"sensor frames will not be saved: {session.raw_error}; the take is kept "
                                     f"as its Action only")

    def execute(self, context):  # no window: drive the consumer from bpy.app.timers
        try:
            self._started(live.begin(self._session(context), use_timer=True))
        except Exception as e:
            return _fail(self, e)
        return {"FINISHED"}

    def invoke(self, context, event):
        if context.window is None:
            return self.execute(context)
        try:
            self._started(live.begin(self._session(context), use_timer=False))
        except Exception as e:
            return _fail(self, e)
        wm = context.window_manager
        self._timer = wm.event_timer_add(live.TIMER_INTERVAL, window=context.window)
        wm.modal_handler_add(self)
        return {"RUNNING_MODAL"}

    def _end_modal(self, context):
        if self._timer is not None:
            context.window_manager.event_timer_remove(self._timer)
            self._timer = None
        if getattr(self, "_status_shown", False):
            _status(context, None)
            self._status_shown = False

    def modal(self, context, event):
        session = live.current()
        try:
            if event.type == "ESC" and event.value == "PRESS" and session is not None:
                session.stop()
            elif event.type == "TIMER" and session is not None:
                session.tick()
                if session.preparing and not session.finished:  # the panel may be closed: the status bar too
                    _status(context, f"Kinect Synth Live: {session.status()}")
                    self._status_shown = True
                elif getattr(self, "_status_shown", False):
                    _status(context, None)
                    self._status_shown = False
        except Exception as e:  # the take ends cleanly, with what was recorded
            session.error = session.error or error_text(e)
            session.stop()
        if session is None or session.finished:
            self._end_modal(context)
            msg = (session.message if session is not None else live.last_message()) or "live capture stopped"
            self.report(live.report_level(session), msg)
            return {"FINISHED"}
        return {"PASS_THROUGH"}

    def cancel(self, context):
        """Blender ends the operator (the window closes, a file is loaded): end the take, keeping it."""
        self._end_modal(context)
        session = live.current()
        if session is not None:
            session.stop()


class KSYNTH_OT_live_stop(bpy.types.Operator):
    """Stop live capture; when recording, write the take as an Action"""

    bl_idname = "ksynth.live_stop"
    bl_label = "Stop"
    # no UNDO here: however a take ends (Stop, Esc, the source running out, an error), the session pushes
    # one undo step for its Action (live.push_undo); an UNDO flag would add a second, identical step
    bl_options = {"REGISTER"}

    @classmethod
    def poll(cls, context):
        s = live.current()
        return s is not None and not s.finished

    def execute(self, context):
        session = live.current()
        session.stop()  # never raises: problems are in its message
        self.report(live.report_level(session), session.message)
        return {"FINISHED"}


classes = (
    KSYNTH_OT_add_rig,
    KSYNTH_OT_build_database,
    KSYNTH_OT_cancel_database,
    KSYNTH_OT_bake,
    KSYNTH_OT_cancel_bake,
    KSYNTH_OT_live_start,
    KSYNTH_OT_live_stop,
)


def menu_add_rig(self, context):
    self.layout.operator(KSYNTH_OT_add_rig.bl_idname, icon="ARMATURE_DATA")
