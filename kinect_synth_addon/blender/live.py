"""Live capture: a worker thread reads the source and synthesizes; the main thread shows the newest pose.

``bpy`` is not thread-safe, so the split is strict:

* the worker (a plain thread, no ``bpy``) first prepares the take: a
  session made with ``prepare`` loads the database, builds the synthesizer and
  the source there (the Start operator's case: a cold database takes seconds),
  then it opens the source (a device may take a while to answer); meanwhile
  the session is *preparing* (:attr:`LiveSession.preparing`, its status says
  what it waits for) and Stop or Esc cancels it, leaving nothing behind;
* then the worker polls ``source.read_new()`` (every frame since the last
  poll: one, or the second's worth that came while the worker calibrated the
  performer, caught up on when synthesis is fast enough, else only the newest
  is synthesized), puts them on one increasing clock (a source whose clock
  goes back mid-take, a device reconnected or a recording starting over,
  continues one frame after the last: :meth:`LiveSession._on_one_clock`),
  writes them all to the take file when there is one,
  runs the synthesizer's ``step`` on each new frame, puts the result in a
  one-slot mailbox (a newer pose replaces an older one that was never shown:
  stale frames are dropped, the viewport never lags behind) and, when
  recording, appends it with its timestamp to the take buffer;
* the main-thread consumer :meth:`LiveSession.tick` (a ``bpy.app.timers``
  function, or called from the Start operator's modal timer, which also
  catches Esc) takes the mailbox, converts it to bone channels and sets the
  armature's pose in one ``foreach_set``; it measures its own time per
  applied frame.

Stop (or Esc, or an error in the worker, or the source running out) ends the
session and writes the recorded frames as an Action in bulk; frames recorded
before an error are kept.  With ``raw_path`` the worker also writes every
sensor frame it reads to a Kinect Synth take file (flushed frame by frame), so
the take survives whatever happens to the Action: a failed bake, a file
loaded mid-take, a crash; Bake can solve that file again onto any character.
The session holds its armature by address (a rename mid-take changes nothing)
and no other bpy object, and a ``load_pre`` handler stops it before another
file replaces the scene.
"""

from __future__ import annotations

import copy
import threading
import time
from collections import deque
from dataclasses import dataclass
from pathlib import Path

import numpy as np

import bpy
from bpy.app.handlers import persistent

from ..core.errors import KinectSynthError
from .convert import pose_channels, resample_timed
from .rig import bind_armature, object_at, prepare_pose_bones

TIMER_INTERVAL = 1.0 / 120.0  # how often the consumer looks for a new pose
RATE_WINDOW = 1.0  # the status line's fps: poses applied in the last second
STALL_SECONDS = 1.0  # the worker read no frame for this long: the status line says the source sends nothing
CLOCK_NOTE_SECONDS = 5.0  # the status line says the source's clock went back for this long after it did
USER_NOTE_SECONDS = 5.0  # the status line says another NiTE user took the rig for this long after they did


@dataclass
class LivePose:
    timestamp: float  # source time (s)
    received: float  # time.perf_counter() when the worker read the frame
    root_pos: np.ndarray
    rotvecs: np.ndarray
    tracked: int


class LiveSession:
    """One take: source -> worker thread (synthesis) -> main-thread consumer -> armature (+ recorded take)."""

    def __init__(self, source, step, target, record: bool = True, action_name: str = "KinectSynthLive",
                 frame_start: int = 1, fps: float | None = None, world_space: bool = False, scene=None,
                 raw_path=None, prepare=None):
        self.source = source
        self.step = step  # frame -> object with root_pos, rotvecs (core.synthesis.Pose)
        # prepare(progress, cancelled) -> (source, step), run in the worker before the first frame: pure engine
        # work (no bpy); progress(text) says what it does, cancelled() is true once the take is stopped
        self.prepare = prepare
        # the armature (an Object, or its name in bpy.data.objects), held by address: see _target
        if isinstance(target, str):
            obj = bpy.data.objects.get(target)
            if obj is None or obj.type != "ARMATURE":
                raise KinectSynthError(f"target armature {target!r} is gone")
            target = obj
        self.target_name = target.name
        self.target_pointer = target.as_pointer()
        self.scene_pointer = scene.as_pointer() if scene is not None else None  # its fps, read at Stop
        self.record = record
        self.action_name = action_name
        self.frame_start = frame_start
        self.fps = fps
        self.world_space = world_space
        self.raw_path = Path(raw_path) if raw_path is not None and record else None  # the sensor frames' file
        self.raw_frames = 0
        self.raw_error: str | None = None
        if self.raw_path is not None:  # a folder that cannot be written is said at Start, not only at Stop
            from ..core.cli import output_problem

            problem = output_problem(self.raw_path.parent, folder=True)
            if problem:
                self.raw_error = f"the Recordings Folder {self.raw_path.parent}: {problem}"
        self._raw = None  # its SkeletonWriter, opened on the first frame (the frame's joints), worker thread only

        obj = self._target()
        self.binding = check_target(obj)
        # the take poses quaternions; the bones get their own rotation modes back when it ends (stop)
        self._modes = {n: obj.pose.bones[n].rotation_mode for n in self.binding.bone_names}
        prepare_pose_bones(obj, self.binding)
        names = list(obj.pose.bones.keys())
        self._order = np.array([names.index(n) for n in self.binding.bone_names])
        self._n_bones = len(names)

        self._lock = threading.Lock()
        self._stop = threading.Event()
        self._mailbox: LivePose | None = None
        self._shown: LivePose | None = None  # the pose the rig shows now (main thread)
        self._received: dict = {}  # frame timestamp -> when the worker read it
        self.recorded: list[LivePose] = []
        self.produced = 0
        self.applied = 0
        self.dropped = 0
        self.error: str | None = None
        self.warnings: list[str] = []  # said in the message at Stop (the report is then a warning)
        self.source_done = False
        self.running = False
        self.preparing = False  # the worker is loading / opening, no frame read yet
        self.prep_status = ""  # what the preparation does now ("loading the database 40%", "opening ...")
        self.prep_failed = False  # the error (if any) came before the first frame: nothing was taken
        self.ready = threading.Event()  # set once the worker reads frames, or has ended
        self.finished = False
        self.result = None  # BakeResult of the recorded take
        self.message = ""
        self.main_ms: deque = deque(maxlen=2000)  # main-thread ms per applied frame
        self.synth_ms: deque = deque(maxlen=2000)
        self._latency: deque = deque(maxlen=60)
        self._applied_times: deque = deque(maxlen=120)
        self._last_active: float | None = None  # when the worker last read a frame or ended a step
        self._stepping_since: float | None = None  # when the worker's step now running began
        self._last_tracked = 0
        # the take's one clock (worker thread): source time + offset, increasing; each time the source's own clock
        # went back: (sensor frame number in the take, seconds back, the take time it continued at)
        self._clock_offset = 0.0
        self._last_t: float | None = None
        self._intervals: deque = deque(maxlen=30)
        self.frames_read = 0
        self.clock_jumps: list = []
        self._clock_jump_seen: float | None = None  # perf_counter() of the last one (the status line's note)
        # each time the source's user picker (NiTE: several people in view) gave the rig to another user:
        # (sensor frame number in the take, its take time, the user lost, the user now followed)
        self.user_switches: list = []
        self._user_switch_seen: float | None = None  # perf_counter() of the last one (the status line's note)
        self._key_of = None  # take time -> scene frame, once the take is baked
        self._thread: threading.Thread | None = None
        self._timer_registered = False
        self._last_redraw = 0.0
        # the exact callable registered with bpy.app.timers (a bound method is a new object on every access)
        self.timer_function = self._timer_fn

    # ------------------------------------------------------------------ bpy lookups (never cached)
    def _target(self):
        """The take's armature, found by address: renamed mid-take it is still the one posed and keyed, and an
        object that takes its old name is never touched."""
        obj = bpy.data.objects.get(self.target_name)
        if obj is None or obj.as_pointer() != self.target_pointer:
            obj = object_at(self.target_pointer)
        if obj is None or obj.type != "ARMATURE":
            raise KinectSynthError(f"target armature {self.target_name!r} is gone")
        self.target_name = obj.name
        return obj

    # ------------------------------------------------------------------ worker
    def start(self):
        """Start the worker and return at once: the preparation (database, synthesizer, opening the source) runs
        in it; :meth:`wait_ready` blocks until frames are read (scripts)."""
        if self.running:
            return self
        self.running = True
        self.preparing = True
        self.prep_status = "starting"
        self._thread = threading.Thread(target=self._work, name="kinect-synth-live", daemon=True)
        self._thread.start()
        return self

    def wait_ready(self, timeout=None) -> bool:
        """Block until the preparation is over (frames are being read, or the worker ended); true if it is."""
        return self.ready.wait(timeout)

    def _progress(self, text: str):
        self.prep_status = str(text)

    def _prepare(self):
        """Worker thread: the take's database, synthesizer and source (``prepare``), then the source opened."""
        if self.prepare is not None:
            source, step = self.prepare(self._progress, self._stop.is_set)
            self.source, self.step = source, step
        if self._stop.is_set():
            return False
        if hasattr(self.source, "open_cancel"):  # a device that may take long to answer: Stop cancels the wait
            self.source.open_cancel = self._stop.is_set
        self._progress(f"opening {getattr(self.source, 'name', None) or 'the source'}")
        self.source.open()
        return not self._stop.is_set()

    def _work(self):
        try:
            if not self._prepare():
                return  # stopped while preparing: nothing to read (finally closes what was opened)
            self._last_active = time.perf_counter()
            self.preparing = False
            self.prep_status = ""
            self.ready.set()
            read_new = getattr(self.source, "read_new", None)  # a duck-typed source may have read_latest only
            while not self._stop.is_set():
                if read_new is not None:
                    frames = read_new()
                else:
                    frames = [f for f in (self.source.read_latest(),) if f is not None]
                if not frames:
                    if self.source.finished:
                        self.source_done = True
                        break
                    time.sleep(0.001)
                    continue
                self._last_active = time.perf_counter()
                own_times, first = [float(f.timestamp) for f in frames], self.frames_read + 1
                frames = self._on_one_clock(frames)
                self._note_user_switches(frames, own_times, first)
                for frame in frames:  # every sensor frame goes to the take file, even those not synthesized
                    self._write_raw(frame)
                if len(frames) > 1 and not self._keeps_up(frames):
                    frames = frames[-1:]  # synthesis is slower than the sensor: the newest only, latency stays low
                for frame in frames:  # several: the ones that came while the worker was busy (the calibration)
                    received = self._stepping_since = time.perf_counter()
                    self._received[float(frame.timestamp)] = received
                    pose = self.step(frame)
                    self._stepping_since, self._last_active = None, time.perf_counter()
                    self.synth_ms.append((time.perf_counter() - received) * 1000.0)
                    if pose is not None:  # None: a smoothing step holding the frame back
                        self._post(pose, frame, received)
        except Exception as e:  # the worker must never die silently
            if self.preparing and self._stop.is_set():
                pass  # the preparation's own "cancelled" error: the user stopped it, nothing failed
            else:
                self.prep_failed = self.preparing
                self.error = str(e) if isinstance(e, KinectSynthError) else f"{type(e).__name__}: {e}"
        finally:
            try:  # the take ended (source done, stop, fault): keep the frames a smoother still holds
                for pose in self._held():
                    self._post(pose, None, time.perf_counter())
            except Exception as e:
                self.error = self.error or f"finishing the take: {e}"
            try:
                if self.source is not None:
                    self.source.close()
            except Exception as e:
                self.error = self.error or f"closing the source: {e}"
            self._close_raw()
            self.ready.set()

    def _on_one_clock(self, frames) -> list:
        """The frames on the take's one increasing clock (worker thread).  A source's clock that goes back or
        stands still mid-take (a device that reconnected and counts from zero, a recording that starts over)
        would put its frames among the earlier ones' keys, and the take file keeps only increasing times: such a
        frame starts a new time base one frame period after the last frame (the recent frames' median interval),
        the frames after it follow on from it, and the jump is noted (:attr:`clock_jumps`, said in the status
        line and the message).  A frame whose time changes is a copy: the source's own is left as it is."""
        out = []
        for frame in frames:
            self.frames_read += 1
            own = float(frame.timestamp)
            t = own + self._clock_offset
            if self._last_t is not None and t <= self._last_t:
                period = (float(np.median(self._intervals)) if self._intervals
                          else 1.0 / (getattr(self.source, "fps", None) or 30.0))
                self.clock_jumps.append((self.frames_read, self._last_t - t, self._last_t + period))
                self._clock_jump_seen = time.perf_counter()
                self._clock_offset += self._last_t + period - t
                t = self._last_t + period
            elif self._last_t is not None:
                self._intervals.append(t - self._last_t)
            if t != own:
                frame = copy.copy(frame)
                frame.timestamp = t
            self._last_t = t
            out.append(frame)
        return out

    def _note_user_switches(self, frames, own_times, first) -> None:
        """The source's picker gave the rig to another user in these frames (worker thread): note the sensor
        frame it did at (``first``: the number of ``frames[0]`` in the take) and its time on the take's clock."""
        switches = getattr(getattr(self.source, "user_picker", None), "switches", None) or []
        for t, lost, now in switches[len(self.user_switches):]:
            k = next((i for i, own in enumerate(own_times) if own == t), len(frames) - 1)
            self.user_switches.append((first + k, float(frames[k].timestamp), lost, now))
            self._user_switch_seen = time.perf_counter()

    def _user_note(self, key_of=None) -> str:
        """Who the source's picker followed, for the message (``key_of(t)``: the scene frame of take time ``t``)."""
        picker = getattr(self.source, "user_picker", None)
        if picker is None:
            return ""
        if not self.user_switches:
            return f"followed NiTE user {picker.user}" if picker.user is not None else "NiTE tracked no user"
        then = ", ".join(f"user {now} from sensor frame {n}" + (f" (key {key_of(t)})" if key_of is not None else "")
                         for n, t, _lost, now in self.user_switches)
        return (f"followed NiTE user {self.user_switches[0][2]}, then {then} (the user nearest the centre, once "
                f"the one followed was lost)")

    def _clock_warning(self, key_of=None) -> str:
        """What the source's clock did, for the message (``key_of(t)``: the scene frame of take time ``t``)."""
        if not self.clock_jumps:
            return ""
        n, back, t = self.clock_jumps[0]
        what = "stood still" if back < 1e-9 else f"went back {back:.2f} s"
        at = f"sensor frame {n} of the take" + (f" (key {key_of(t)})" if key_of is not None else "")
        more = f" ({len(self.clock_jumps) - 1} more time(s) after)" if len(self.clock_jumps) > 1 else ""
        return (f"warning: the source's clock {what} at {at}{more} (a device reconnected, or a recording starting "
                f"over): the take goes on from its last frame, no frame lost")

    def _keeps_up(self, frames) -> bool:
        """True when synthesis (its usual frame: the median, not a calibration's pause) takes under half the
        sensor's frame time, so the frames that came meanwhile can be caught up on without falling behind."""
        if len(self.synth_ms) < 5:
            return True
        recent = list(self.synth_ms)[-30:]
        span = float(frames[-1].timestamp) - float(frames[0].timestamp)
        period = span / (len(frames) - 1) if span > 0 else 1.0 / (getattr(self.source, "fps", None) or 30.0)
        return float(np.median(recent)) / 1000.0 < 0.5 * period

    def _write_raw(self, frame):
        """The sensor frame into the take file (worker thread); a failing disk ends the file, not the take."""
        if self.raw_path is None or self.raw_error is not None:
            return
        try:
            if self._raw is None:
                from ..sources.ksynth_format import SkeletonWriter

                self.raw_path.parent.mkdir(parents=True, exist_ok=True)
                base, n = self.raw_path, 1
                while self._raw is None:  # never over an earlier take (one started the same second): _2, _3, ...
                    try:
                        self._raw = SkeletonWriter(self.raw_path, fps=getattr(self.source, "fps", None) or 30.0,
                                                   joints=frame.joint_names, exclusive=True,
                                                   meta={"source": getattr(self.source, "name", "live")})
                    except FileExistsError:
                        n += 1
                        self.raw_path = base.with_name(f"{base.stem}_{n}{base.suffix}")
            if float(frame.timestamp) > self._raw.last_t:  # the format wants increasing times
                self._raw.write(frame)
                self.raw_frames += 1
        except Exception as e:
            self.raw_error = f"{type(e).__name__}: {e}"
            self._close_raw()

    def _close_raw(self):
        raw, self._raw = self._raw, None
        if raw is not None:
            try:
                raw.close()
            except Exception as e:
                self.raw_error = self.raw_error or f"{type(e).__name__}: {e}"

    def _post(self, pose, frame, received):
        ts = getattr(pose, "timestamp", None)
        ts = float(frame.timestamp) if ts is None else float(ts)
        # latency from when this pose's own frame was read (a smoother hands poses out late)
        received = self._received.pop(ts, received)
        while len(self._received) > 64:
            self._received.pop(next(iter(self._received)))
        if frame is not None:
            tracked = int((np.asarray(frame.confidence) > 0).sum())
        else:
            tracked = getattr(pose, "tracked", 0)
        item = LivePose(ts, received, np.array(pose.root_pos, dtype=np.float64),
                        np.array(pose.rotvecs, dtype=np.float64), int(tracked))
        with self._lock:
            if self._mailbox is not None:
                self.dropped += 1
            self._mailbox = item
            self.produced += 1
            if self.record:
                self.recorded.append(item)

    def _held(self):
        flush = getattr(getattr(self.step, "__self__", None), "flush", None)
        return flush() if callable(flush) else []

    # ------------------------------------------------------------------ main-thread consumer
    def tick(self):
        """Apply the newest pose; returns the next timer interval, or None when the session has ended."""
        if self.finished:
            return None
        t0 = time.perf_counter()
        with self._lock:
            item, self._mailbox = self._mailbox, None
        if item is not None:
            try:
                self._apply(item)
            except KinectSynthError as e:
                self.error = self.error or str(e)
            else:
                self._shown = item
                now = time.perf_counter()
                self.main_ms.append((now - t0) * 1000.0)
                self._latency.append((now - item.received) * 1000.0)
                self._applied_times.append(now)
                self._last_tracked = item.tracked
                self.applied += 1
        if self.error or (self.source_done and self._mailbox is None) or not self._thread_alive():
            self.stop()
            return None
        self._redraw()
        return TIMER_INTERVAL

    def reapply(self):
        """A frame change (the timeline playing, a scrub) evaluated the rig's Action (the last take) over the
        live pose: show the live pose again, at once (main thread: the frame_change_post handler)."""
        if self._shown is not None and not self.finished:
            try:
                self._apply(self._shown)
            except KinectSynthError:
                pass  # the rig is gone or changed: the next tick ends the take and says so

    def _thread_alive(self):
        return self._thread is not None and (self._thread.is_alive() or self._mailbox is not None)

    def _apply(self, item: LivePose):
        obj = self._target()
        world = np.array(obj.matrix_world) if self.world_space else None
        q, loc = pose_channels(self.binding, item.root_pos[None], item.rotvecs[None], world_matrix=world,
                               continuous_over_time=False)
        bones = obj.pose.bones
        if len(bones) != self._n_bones:
            raise KinectSynthError(f"armature {obj.name!r} changed its bones during the take")
        buf = np.empty(self._n_bones * 4, dtype=np.float32)
        bones.foreach_get("rotation_quaternion", buf)
        buf = buf.reshape(-1, 4)
        buf[self._order] = q[0]
        bones.foreach_set("rotation_quaternion", buf.ravel())
        bones[self.binding.bone_names[0]].location = loc[0]
        obj.update_tag()

    def _redraw(self, force=False):
        now = time.perf_counter()
        if not force and now - self._last_redraw < 0.25:
            return
        self._last_redraw = now
        wm = bpy.context.window_manager
        for win in getattr(wm, "windows", ()):
            for area in win.screen.areas:
                if area.type == "VIEW_3D":
                    area.tag_redraw()

    # ------------------------------------------------------------------ status
    def status(self) -> str:
        if self.finished:
            return self.message
        if self.preparing:
            return f"preparing: {self.prep_status} (Stop or Esc cancels)"
        rec = f", rec {len(self.recorded)}" if self.record else ", not recording"
        now = time.perf_counter()
        applied = list(self._applied_times)
        quiet = now - (self._last_active or now)  # since the worker last read a frame or finished a step
        busy = self._stepping_since
        if busy is not None and now - busy >= STALL_SECONDS:  # one step that long: the performer's calibration
            return f"calibrating the performer ({now - busy:.0f} s){rec}"
        if quiet >= STALL_SECONDS:  # a sensor that lost the performer or its cable: say so, not the old rate
            return f"no frame from the source for {quiet:.0f} s{rec}"
        recent = [t for t in applied if now - t <= RATE_WINDOW]
        fps = (len(recent) - 1) / (recent[-1] - recent[0]) if len(recent) > 1 and recent[-1] > recent[0] else 0.0
        lat = float(np.mean(self._latency)) if self._latency else 0.0
        note = ""
        picker = getattr(self.source, "user_picker", None)
        if picker is not None:  # several people in view (NiTE): say whom the rig follows
            if self._user_switch_seen is not None and now - self._user_switch_seen < USER_NOTE_SECONDS:
                _n, _t, lost, user = self.user_switches[-1]
                note = f"; switched to NiTE user {user} (nearest the centre; user {lost} lost)"
            elif picker.user is not None:
                note = f"; following NiTE user {picker.user}"
            else:
                note = "; no NiTE user tracked yet"
        if self._clock_jump_seen is not None and now - self._clock_jump_seen < CLOCK_NOTE_SECONDS:
            note += f"; source clock went back at frame {self.clock_jumps[-1][0]}, take continued"
        try:
            obj = self._target()
        except (KinectSynthError, ReferenceError):  # gone: the next tick ends the take and says so
            obj = None
        if obj is not None and obj.mode == "EDIT":  # tabbed in mid-take: the take goes on, unseen
            note += f"; {obj.name!r} is in Edit Mode, which hides the live pose: Tab out to see it"
        return f"{fps:.0f} fps, latency {lat:.0f} ms, {self._last_tracked} joints{rec}{note}"

    def stats(self) -> dict:
        ms = np.array(self.main_ms) if self.main_ms else np.zeros(1)
        return {"produced": self.produced, "applied": self.applied, "dropped": self.dropped,
                "recorded": len(self.recorded), "main_ms_mean": float(ms.mean()),
                "main_ms_p95": float(np.percentile(ms, 95)), "main_ms_max": float(ms.max()),
                "synth_ms_mean": float(np.mean(self.synth_ms)) if self.synth_ms else 0.0}

    # ------------------------------------------------------------------ ending
    def attach_timer(self):
        """Drive :meth:`tick` from ``bpy.app.timers`` (when no modal operator does)."""
        if not self._timer_registered:
            bpy.app.timers.register(self.timer_function, first_interval=0.0)
            self._timer_registered = True

    def _timer_fn(self):
        try:
            return self.tick()
        except Exception as e:  # an exception would silently unregister the timer: end the take cleanly instead
            self.error = self.error or f"{type(e).__name__}: {e}"
            self.stop()
            return None

    def stop(self, bake: bool = True):
        """End the take (idempotent): stop the worker, then write the recorded frames as an Action.

        Never raises: whatever goes wrong is in :attr:`error` and :attr:`message`, the session is ended
        (the UI can start another) and the sensor frames' file, when there is one, is named."""
        if self.finished:
            return self.result
        was_preparing = self.preparing
        self._stop.set()
        if self._thread is not None:
            self._thread.join(timeout=5.0)
        self.running = False
        self.finished = True
        parts = []
        try:
            self._restore_modes()  # before the bake: its keys go in each bone's own rotation mode
            if self._timer_registered and bpy.app.timers.is_registered(self.timer_function):
                bpy.app.timers.unregister(self.timer_function)
            self._timer_registered = False
            if self.error and self.prep_failed:
                parts.append(f"live capture did not start: {self.error}")
            elif self.error:
                parts.append(f"stopped on error: {self.error}")
            elif was_preparing and self.preparing:
                parts.append(f"live capture cancelled before it started ({self.prep_status})")
            if self.preparing:
                pass  # no frame was read: nothing recorded, nothing to say about a take
            elif bake and self.record and self.recorded:
                try:
                    self.result = self.bake_recorded()
                    push_undo(f"Kinect Synth: live take {self.result.action.name!r}")
                    parts.append(f"take {self.result.action.name!r}: {len(self.recorded)} frames recorded, "
                                 f"keys {self.result.frame_start}-{self.result.frame_end}"
                                 + (f"; {self.result.kept}" if self.result.kept else ""))
                except Exception as e:  # a KinectSynthError, or a bug: either way the frames are not lost
                    err = str(e) if isinstance(e, KinectSynthError) else f"{type(e).__name__}: {e}"
                    parts.append(f"take not written: {err}")
                    self.error = self.error or err
            elif self.record and self.recorded:  # another file is being loaded: no scene to key
                parts.append(f"{len(self.recorded)} frames recorded, not written")
            elif self.record:
                parts.append("no frames recorded")
        except Exception as e:
            parts.append(f"{type(e).__name__}: {e}")
            self.error = self.error or parts[-1]
        finally:
            if not self.preparing:
                key_of = self._key_of if self.result is not None else None
                for note, failed, warns in ((self._user_note, "the NiTE user followed is not known", False),
                                            (self._clock_warning, "warning: the source's clock went back", True)):
                    try:
                        text = note(key_of)
                    except Exception as e:  # a message must never fail the stop
                        text = f"{failed} ({type(e).__name__}: {e})"
                    if text:
                        parts.append(text)
                        if warns:
                            self.warnings.append(text)
            parts.extend(self._raw_note())
            self.message = "; ".join(parts) or "stopped"
            global _SESSION
            if _SESSION is self:
                _SESSION = None
                _LAST_MESSAGE[0] = self.message
            try:
                self._redraw(force=True)
            except Exception:  # no window manager (quitting): nothing to redraw
                pass
        return self.result

    def _restore_modes(self):
        """The take ends: the bones get their rotation modes back (Start set quaternions; the take is keyed in
        each bone's own mode), so an Euler rig's own Action (a BVH import's) plays as before, the pose kept."""
        try:
            bones = self._target().pose.bones
            for n, mode in self._modes.items():
                if n in bones and bones[n].rotation_mode != mode:
                    bones[n].rotation_mode = mode
        except (KinectSynthError, ReferenceError):
            pass  # the rig is gone: nothing to give back

    def _raw_note(self):
        if self.raw_path is None or not self.raw_frames:
            return [f"sensor frames not saved: {self.raw_error}"] if self.raw_error else []
        note = f"{self.raw_frames} sensor frames saved in {self.raw_path}"
        return [note + (f" (then: {self.raw_error})" if self.raw_error else "")]

    def bake_recorded(self):
        from .bake import bake_poses

        with self._lock:
            rec = list(self.recorded)
        ts = np.array([r.timestamp for r in rec])
        root = np.stack([r.root_pos for r in rec])
        rv = np.stack([r.rotvecs for r in rec])
        scene = object_at(self.scene_pointer, bpy.data.scenes) if self.scene_pointer is not None else None
        scene = scene or bpy.context.scene  # renamed, it is found; removed, the take still gets the scene shown
        fps = self.fps or (scene.render.fps / scene.render.fps_base)
        self._key_of = lambda t: self.frame_start + int(round((t - ts[0]) * fps))  # the scene frame of take time t
        root, rv = resample_timed(ts, root, rv, fps)
        return bake_poses(self._target(), root, rv, self.action_name, self.frame_start, binding=self.binding,
                          world_space=self.world_space, source=getattr(self.source, "name", "live"),
                          meta={"frames_recorded": len(rec), "fps": float(fps),
                                **({"recording": str(self.raw_path)} if self.raw_path is not None else {})})


LIVE_HINT = "Live drives the Kinect Synth rig; bake onto your character with Bake"


def drives(obj) -> bool:
    """True for an armature Live can pose: the engine's bone names (the sample rig) or the CMU BVH names.
    Live poses bones directly, 30 times a second: it does not retarget (the Target's Bone Map is Bake's)."""
    from .convert import resolve_bone_names

    return obj is not None and obj.type == "ARMATURE" and not resolve_bone_names(obj.data.bones.keys())[1]


def in_edit_mode(obj) -> str:
    """Why Live does not start on an armature in Edit Mode, and what to do (empty when it is not in it).

    Edit Mode shows the bones at rest, never a pose: the take would record unseen.  Live does not switch the
    mode itself (as Bake does for its one synchronous step): a take runs for minutes while the animator works
    in the viewport, and Stop would put them back in Edit Mode, where the take just recorded does not show
    either.  Refused at Start, it costs one Tab."""
    if obj is None or getattr(obj, "mode", None) != "EDIT":
        return ""
    return (f"{obj.name!r} is in Edit Mode, which shows its bones at rest, never the live pose: Tab to Object "
            f"or Pose Mode, then Start (your bone edits are kept)")


def check_target(obj):
    """The armature's binding for Live, or the error that says what to do (the operator checks this before
    it loads the database)."""
    from .retarget_bake import check_animatable

    problem = in_edit_mode(obj)
    if problem:
        raise KinectSynthError(problem)
    check_animatable(obj)  # a linked rig would show the take and lose its keys on save
    try:
        return bind_armature(obj)
    except KinectSynthError as e:
        raise KinectSynthError(not_a_live_rig(obj, e)) from None


def not_a_live_rig(obj, err) -> str:
    """What to do when Live is pointed at a character of its own (a Rigify, Mixamo or Unreal rig)."""
    if obj is None or obj.type != "ARMATURE":
        return str(err)
    from ..core.retarget import detect_bone_map

    try:
        kind = f"a {detect_bone_map(obj.data.bones.keys())[0].name.title()} rig"
    except KinectSynthError:
        kind = "an armature without the engine's bone names"
    return (f"{obj.name!r} is {kind}: Live drives only the Kinect Synth rig (the Bone Map is for Bake). Add "
            f"Kinect Synth Rig and set it as the Target to perform live; to put a take on {obj.name!r}, Bake "
            f"its recording onto it (a Depth Sensor take's frames are saved in the Recordings Folder of the "
            f"add-on's Preferences)")


def push_undo(message: str) -> bool:
    """An undo step for an Action written outside an operator's own step (a take ends from a timer, the Start
    operator's modal loop or Stop): Ctrl+Z takes the whole take back.  Only where Blender has a window to
    push it from: ``blender --background`` has no undo stack.  True if a step was pushed."""
    wm = getattr(bpy.context, "window_manager", None)
    windows = list(getattr(wm, "windows", None) or ())
    if not windows:
        return False
    try:
        if bpy.context.window is None:  # a bpy.app.timers function
            with bpy.context.temp_override(window=windows[0]):
                return bpy.ops.ed.undo_push(message=message) == {"FINISHED"}
        return bpy.ops.ed.undo_push(message=message) == {"FINISHED"}
    except (RuntimeError, TypeError, AttributeError):  # a context that cannot push: no step, no harm
        return False


# ---------------------------------------------------------------------- the one session of the UI
_SESSION: LiveSession | None = None
_LAST_MESSAGE = [""]
ALREADY_RUNNING = "live capture is already running: stop it first"


def report_level(session) -> set:
    """The level of a take's closing report: an error, a warning (the take written, with something to know),
    else info."""
    if session is not None and session.error:
        return {"ERROR"}
    return {"WARNING"} if session is not None and session.warnings else {"INFO"}


def current() -> LiveSession | None:
    return _SESSION


def last_message() -> str:
    return _LAST_MESSAGE[0]


def begin(session: LiveSession, use_timer: bool = True) -> LiveSession:
    global _SESSION
    if _SESSION is not None and not _SESSION.finished:
        raise KinectSynthError(ALREADY_RUNNING)
    session.start()
    _SESSION = session
    _LAST_MESSAGE[0] = ""
    if use_timer:
        session.attach_timer()
    return session


def end(bake: bool = True):
    s = _SESSION
    return s.stop(bake=bake) if s is not None else None


@persistent
def _on_load_pre(*_args):
    # the scene is about to be replaced: the take cannot be written into it any more (its sensor frames'
    # file is kept), and a panel bake's result has nowhere to go (its armature is found by address)
    s = _SESSION
    if s is not None:
        s.stop(bake=False)
    from .operators import BAKE_JOB

    BAKE_JOB.cancel.set()


@persistent
def _on_frame_change(*_args):
    s = _SESSION
    if s is not None and not bpy.app.is_job_running("RENDER"):  # a render's frames may change in its own thread
        s.reapply()


_HANDLERS = (("load_pre", _on_load_pre), ("frame_change_post", _on_frame_change))


def register():
    for kind, fn in _HANDLERS:
        handlers = getattr(bpy.app.handlers, kind)
        if fn not in handlers:
            handlers.append(fn)


def unregister():
    end()  # the add-on is disabled mid-take: the scene is still there, keep the take
    for kind, fn in _HANDLERS:
        handlers = getattr(bpy.app.handlers, kind)
        if fn in handlers:
            handlers.remove(fn)
