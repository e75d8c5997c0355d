"""OpenNI2 devices and .oni playback through the native library, in a worker process.

Every native call (``libOpenNI2`` through the PyPI ``openni`` ctypes
bindings, and NiTE2 when configured) runs in a separate Python process.  A
wrong native call often hangs or crashes instead of failing, and the Dummy
driver crashes at shutdown; in a worker none of that can take Blender with
it.  The parent (this module's :class:`OpenNI2Source`) gets frames over the
worker's stdout pipe (length-prefixed pickles: depth arrays, timestamps,
intrinsics, NiTE skeletons), never blocks in :meth:`read_latest`, and turns
a worker that goes silent (no frame or heartbeat for ``timeout`` seconds)
or dies into a clear :class:`OpenNI2Error`; frames that arrived before stay
available (``source.frames`` and ``error.frames``).

Modes:

* live device by URI (``uri=None``: any device; ``"Dummy"``: OpenNI2's fake
  device, handy for tests): ``read_latest()`` gives the newest frame;
  ``record_to="x.oni"`` makes the worker write the depth stream with our own
  :class:`~.oni.OniWriter` (finalised on close, readable if interrupted).
* ``.oni`` playback (``file=...``): by default *stepping* (for baking):
  manual playback speed, repeat off, ``wait_for_any_stream`` before every
  ``read_frame``; every frame exactly once, in order (``read_next()``
  blocks with a timeout, ``read_latest()`` does not).  Rewinding reopens
  the file (``restart()``): ``seek`` is broken in OpenNI2 2.2.

The native library is looked for in: the ``redist`` argument (the add-on
preference: a folder, or the library file itself), ``OPENNI2_REDIST64`` /
``OPENNI2_REDIST``, then the system library folders (on Debian/Ubuntu
``/usr/lib/x86_64-linux-gnu/libOpenNI2.so.0`` from ``libopenni2-0``; the
unversioned ``.so`` exists only with ``libopenni2-dev``).
"""

from __future__ import annotations

import collections
import importlib.util
import os
import pickle
import queue
import signal
import struct
import subprocess
import sys
import tempfile
import threading
import time
from pathlib import Path
from typing import Optional

import numpy as np

from ..core.naming import KINECT_V1_JOINTS
from ..core.signal import Intrinsics, SkeletonFrame
from .base import Source, SourceError
from .oni import DEFAULT_FOV


class OpenNI2Error(SourceError):
    """OpenNI2 missing, failing, hung or crashed.  ``frames``: frames received before."""

    def __init__(self, message: str, frames=None):
        super().__init__(message)
        self.frames = list(frames or [])


class OpenNI2NotFoundError(OpenNI2Error):
    """The native OpenNI2 library (or the ``openni`` Python package) is not installed."""


class OpenNI2TimeoutError(OpenNI2Error):
    """The worker stopped answering (a native call hung)."""


class OpenNI2OpenCancelled(OpenNI2Error):
    """The caller cancelled the opening (``open_cancel``) before the device answered."""


class OpenNI2WorkerCrashed(OpenNI2Error):
    """The worker process died (native crash)."""


# -- finding the native library -------------------------------------------------

if sys.platform == "win32":
    LIB_NAMES = ("OpenNI2.dll",)
    SYSTEM_DIRS: tuple = ()
elif sys.platform == "darwin":
    LIB_NAMES = ("libOpenNI2.dylib",)
    SYSTEM_DIRS = ("/usr/local/lib", "/opt/homebrew/lib", "/usr/lib")
else:
    LIB_NAMES = ("libOpenNI2.so", "libOpenNI2.so.0")
    SYSTEM_DIRS = ("/usr/lib/x86_64-linux-gnu", "/usr/lib/aarch64-linux-gnu", "/usr/lib", "/usr/local/lib",
                   "/lib/x86_64-linux-gnu", "/lib", "/lib64")

LIVE_BACKLOG = 96  # live frames kept until read: about 3 s at 30 fps (0.6 MB each at 640x480)

INSTALL_HINT = (
    "Install OpenNI2 (Debian/Ubuntu: `sudo apt-get install libopenni2-0`; Windows/macOS: the OpenNI2 SDK or your "
    "sensor vendor's OpenNI2 redist) and point the add-on preference 'OpenNI2 redist folder' at the folder that "
    "holds the library, or set OPENNI2_REDIST64."
)


def find_openni2(redist=None) -> tuple:
    """(folder, library file name) of the native OpenNI2 library, or OpenNI2NotFoundError.

    ``redist``: a folder or the library file (the add-on preference).  When
    given, only it is searched: a wrong preference is reported, not masked.
    """
    looked = []

    def real(p: Path):
        # OpenNI2 looks for its drivers in OpenNI2/Drivers next to the library
        # it was loaded from: load the real file, not a symlink to it
        r = Path(os.path.realpath(p))
        return str(r.parent), r.name

    def in_dir(d: Path):
        for name in LIB_NAMES:
            p = d / name
            looked.append(str(p))
            if p.is_file():
                return real(p)
        return None

    if redist:
        p = Path(os.path.expanduser(str(redist)))
        if p.is_file():
            return real(p)
        if p.is_dir():
            hit = in_dir(p)
            if hit:
                return hit
        else:
            looked.append(str(p))
        raise OpenNI2NotFoundError(
            f"OpenNI2 library not found in the configured redist folder {p} (looked for "
            f"{', '.join(LIB_NAMES)}). {INSTALL_HINT}")
    for env in ("OPENNI2_REDIST64", "OPENNI2_REDIST"):
        v = os.environ.get(env)
        if v:
            hit = in_dir(Path(v))
            if hit:
                return hit
    for d in SYSTEM_DIRS:
        hit = in_dir(Path(d))
        if hit:
            return hit
    raise OpenNI2NotFoundError(f"OpenNI2 library not found (looked at: {', '.join(looked) or 'nothing'}). "
                               f"{INSTALL_HINT}")


def check_openni_package() -> None:
    if importlib.util.find_spec("openni") is None:
        raise OpenNI2NotFoundError(
            "the Python package 'openni' (OpenNI2 bindings) is not installed in Blender's Python: "
            "run `<blender python> -m pip install openni==2.3.0`")


# -- wire protocol (length-prefixed pickles) -------------------------------------------

_LEN = struct.Struct("<I")


def _send(stream, obj) -> None:
    data = pickle.dumps(obj, protocol=pickle.HIGHEST_PROTOCOL)
    stream.write(_LEN.pack(len(data)) + data)
    stream.flush()


def _recv(stream):
    head = stream.read(4)
    if len(head) < 4:
        raise EOFError
    (n,) = _LEN.unpack(head)
    data = stream.read(n)
    if len(data) < n:
        raise EOFError
    return pickle.loads(data)


# -- the parent side ----------------------------------------------------------------


class OpenNI2Source(Source):
    """Frames from an OpenNI2 device or .oni file, via a worker process.

    Parameters
    ----------
    uri: device URI (``None`` = first device, ``"Dummy"`` = the fake device).
    file: an .oni recording to play (instead of a device).
    redist: OpenNI2 redist folder or library file (add-on preference).
    nite: NiTE2 redist folder for skeletons (see :mod:`.nite`); ``None``: depth only.
    stepping: deterministic frame stepping (default: True for files, False for devices).
    record_to: write the depth stream to this .oni file (our writer, in the worker).
    record_codec: ``"16zT"`` (default, what OpenNI2 records) or ``"NONE"``.
    timeout: seconds of worker silence (no frame, no heartbeat) that count as a hang.
    open_timeout: seconds allowed for the worker to start and open the device.
    open_cancel: a function (or None) asked while waiting for the device: true cancels the opening
        (:class:`OpenNI2OpenCancelled`, the worker is stopped); the Live session sets it to its Stop.
    keep_frames: how many received frames to keep in ``self.frames``
        (default: all when stepping, the last 64 live).
    """

    name = "OpenNI2"

    def __init__(self, uri: Optional[str] = None, file=None, redist=None, nite=None, stepping: Optional[bool] = None,
                 record_to=None, record_codec: str = "16zT", timeout: float = 5.0, open_timeout: float = 20.0,
                 keep_frames: Optional[int] = None, python: Optional[str] = None, _test: Optional[dict] = None):
        super().__init__()
        self.uri = uri
        self.file = Path(file) if file is not None else None
        self.redist = redist
        self.nite = nite
        self.stepping = (self.file is not None) if stepping is None else bool(stepping)
        self.record_to = Path(record_to) if record_to is not None else None
        self.record_codec = record_codec
        self.timeout = float(timeout)
        self.open_timeout = float(open_timeout)
        self.open_cancel = None
        self.python = python or sys.executable
        self._test = dict(_test or {})
        if keep_frames is None:
            keep_frames = None if self.stepping else 64
        self.frames: collections.deque = collections.deque(maxlen=keep_frames)
        from .nite import UserPicker

        # which NiTE user drives the rig (nite.UserPicker's rule); depth only (no NiTE): nobody to pick
        self.user_picker = UserPicker() if nite is not None else None
        self.info: dict = {}
        self.intrinsics: Optional[Intrinsics] = None
        self.delivered = 0  # frames returned to the caller
        self.received = 0  # frames received from the worker
        self.worker_stats: dict = {}
        self.name = f"OpenNI2 {self.file.name}" if self.file is not None else f"OpenNI2 {uri or 'device'}"
        self._proc = None
        self._reader = None
        self._stderr = None
        self._lock = threading.Lock()
        self._control: queue.Queue = queue.Queue()
        # live: the frames not read yet, up to about 3 s (read_new catches up on them; read_latest takes the newest)
        self._inbox: collections.deque = collections.deque(maxlen=None if self.stepping else LIVE_BACKLOG)
        self._last_msg = 0.0
        self._pipe_closed = False
        self._failed: Optional[OpenNI2Error] = None
        self._eof = False
        self._pending = 0  # stepping: "next" requests not answered yet

    # -- lifecycle --
    def _open(self) -> None:
        if self.file is not None and not self.file.is_file():
            raise OpenNI2Error(f"{self.file}: recording not found")
        check_openni_package()
        lib_dir, lib_name = find_openni2(self.redist)
        nite_dir = None
        if self.nite is not None:
            from .nite import find_nite2

            nite_dir = find_nite2(self.nite)
        cfg = {
            "lib_dir": lib_dir, "lib_name": lib_name, "uri": self.uri,
            "file": str(self.file) if self.file is not None else None,
            "stepping": self.stepping, "record_to": str(self.record_to) if self.record_to else None,
            "record_codec": self.record_codec, "nite_dir": nite_dir, "sys_path": list(sys.path),
            "heartbeat": min(0.5, self.timeout / 4), "step_timeout": max(1.0, self.timeout / 2),
            "test": self._test,
        }
        pkg_dir = Path(__file__).resolve().parents[1]
        modname = f"{pkg_dir.name}.sources.openni_device"
        boot = ("import sys; sys.path.insert(0, sys.argv[1]); import importlib; "
                "importlib.import_module(sys.argv[2])._worker_entry()")
        self._stderr = tempfile.TemporaryFile()
        kwargs = {}
        if sys.platform == "win32":
            kwargs["creationflags"] = getattr(subprocess, "CREATE_NO_WINDOW", 0)
        else:
            kwargs["start_new_session"] = True  # Ctrl-C in Blender's console does not hit the worker
        self._proc = subprocess.Popen([self.python, "-u", "-c", boot, str(pkg_dir.parent), modname],
                                      stdin=subprocess.PIPE, stdout=subprocess.PIPE, stderr=self._stderr,
                                      close_fds=True, **kwargs)
        self._last_msg = time.monotonic()
        self._reader = threading.Thread(target=self._read_loop, name="openni2-reader", daemon=True)
        self._reader.start()
        try:
            _send(self._proc.stdin, cfg)
            self._await_ready()
        except BaseException:
            self._shutdown(graceful=False)
            raise

    def _await_ready(self) -> None:
        deadline = time.monotonic() + self.open_timeout
        while True:
            left = deadline - time.monotonic()
            if self.open_cancel is not None and self.open_cancel():
                raise OpenNI2OpenCancelled(f"{self.name}: opening cancelled")
            if left <= 0:
                raise OpenNI2TimeoutError(f"{self.name}: the OpenNI2 worker did not open the "
                                          f"{'file' if self.file else 'device'} within {self.open_timeout:.0f} s"
                                          f"{self._stderr_tail()}")
            try:
                msg = self._control.get(timeout=min(left, 0.2))
            except queue.Empty:
                continue
            kind = msg[0]
            if kind == "ready":
                self.info = msg[1]
                fh, fv = self.info.get("fov") or DEFAULT_FOV
                self.intrinsics = Intrinsics(self.info["width"], self.info["height"], fh, fv)
                self.fps = self.info.get("fps")
                return
            if kind == "error":
                cls = OpenNI2NotFoundError if msg[1] == "init" else OpenNI2Error
                if msg[1] == "nite":
                    from .nite import NiTE2NotAvailableError

                    cls = NiTE2NotAvailableError
                raise cls(f"{self.name}: {msg[2]}")
            if kind == "eof_pipe":
                raise OpenNI2WorkerCrashed(f"{self.name}: the OpenNI2 worker exited while opening "
                                           f"({self._exit_text()}){self._stderr_tail()}")

    def _read_loop(self) -> None:
        out = self._proc.stdout
        while True:
            try:
                msg = _recv(out)
            except Exception:
                self._pipe_closed = True
                self._control.put(("eof_pipe",))
                return
            self._last_msg = time.monotonic()
            if msg[0] == "frame":
                self.received += 1
                self._inbox.append(msg[1])
            elif msg[0] != "hb":
                self._control.put(msg)

    def _command(self, *cmd) -> None:
        try:
            _send(self._proc.stdin, cmd)
        except (OSError, ValueError):
            pass  # the worker is gone: the reader reports it

    # -- frames --
    def _make_frame(self, m: dict) -> SkeletonFrame:
        j = len(KINECT_V1_JOINTS)
        pos = np.full((j, 3), np.nan)
        conf = np.zeros(j)
        user = 0
        skels = m.get("skeletons") or []
        chosen = self.user_picker.pick(skels, m["timestamp"] / 1e6) if self.user_picker is not None else None
        if chosen is not None:
            user, pos, conf = chosen
        f = SkeletonFrame(timestamp=m["timestamp"] / 1e6, positions=pos, confidence=conf,
                          frame_index=m["index"], user_id=user, depth=m["depth"], intrinsics=self.intrinsics)
        f.users = skels  # every user NiTE tracks as (id, positions, confidence); user_id: the one picked
        f.device_frame_id = m.get("frame_id")
        return f

    def _take(self) -> Optional[SkeletonFrame]:
        """Next received frame (stepping) or newest (live), or None."""
        if not self._inbox:
            return None
        if self.stepping:
            m = self._inbox.popleft()
            self._pending = max(0, self._pending - 1)
        else:
            m = None
            while self._inbox:
                m = self._inbox.popleft()
                pass  # older ones are dropped: live means latest
            f = self._make_frame(m)
            self.frames.append(f)
            self.delivered += 1
            return f
        f = self._make_frame(m)
        self.frames.append(f)
        self.delivered += 1
        return f

    def _check_worker(self) -> None:
        """Raise if the worker reported an error, died or went silent."""
        if self._failed is not None:
            raise self._failed
        while True:
            try:
                msg = self._control.get_nowait()
            except queue.Empty:
                break
            if msg[0] == "eof":
                self._eof = True
                self._pending = 0
            elif msg[0] == "error":
                self._fail(OpenNI2Error(f"{self.name}: {msg[2]}{self._after()}"))
            elif msg[0] == "closed":
                self.worker_stats = msg[1]
            elif msg[0] == "eof_pipe":
                self._fail(OpenNI2WorkerCrashed(
                    f"{self.name}: the OpenNI2 worker died ({self._exit_text()}){self._after()}"
                    f"{self._stderr_tail()}"))
        if self._failed is not None:
            raise self._failed
        waiting = (not self.stepping) or self._pending > 0
        silent = time.monotonic() - self._last_msg
        if waiting and silent > self.timeout and not self._inbox:
            self._fail(OpenNI2TimeoutError(
                f"{self.name}: the OpenNI2 worker sent nothing for {silent:.1f} s (a native call hung?); "
                f"stopped it{self._after()}"))
            raise self._failed

    def _after(self) -> str:
        return f" after {self.received} frame{'s' if self.received != 1 else ''}"

    def _fail(self, err: OpenNI2Error) -> None:
        if self._failed is None:
            err.frames = list(self.frames)
            self._failed = err
            self._shutdown(graceful=False)

    def _read_new(self) -> list:
        if self.stepping:
            f = self._read_latest()
            return [] if f is None else [f]
        out = []
        while self._inbox:
            f = self._make_frame(self._inbox.popleft())
            self.frames.append(f)
            self.delivered += 1
            out.append(f)
        if not out:
            self._check_worker()
        return out

    def _read_latest(self) -> Optional[SkeletonFrame]:
        if self.stepping:
            if self._inbox:
                return self._take()
            self._check_worker()
            if self._eof:
                return None
            if self._pending == 0:
                self._pending = 1
                self._last_msg = time.monotonic()
                self._command("next")
            return self._take()
        f = self._take()
        if f is not None:
            return f
        self._check_worker()
        return None

    def read_next(self, timeout: Optional[float] = None) -> Optional[SkeletonFrame]:
        """Stepping mode: the next frame, waiting at most ``timeout`` s (default: the hang timeout).

        Returns None at the end of the recording.
        """
        if not self._is_open:
            raise OpenNI2Error(f"{self.name}: read_next() on a source that is not open")
        if not self.stepping:
            raise OpenNI2Error(f"{self.name}: read_next() needs stepping mode (use read_latest())")
        deadline = time.monotonic() + (self.timeout if timeout is None else timeout)
        while True:
            f = self._read_latest()
            if f is not None or self._eof:
                return f
            if time.monotonic() > deadline:
                raise OpenNI2TimeoutError(f"{self.name}: no frame within {timeout} s{self._after()}",
                                          frames=self.frames)
            time.sleep(0.001)

    def iter_frames(self):
        """Stepping mode: every remaining frame, in order."""
        while True:
            f = self.read_next()
            if f is None:
                return
            yield f

    @property
    def finished(self) -> bool:
        """A recording played to its end (stepping or at its own pace); a device never finishes."""
        return self._eof and not self._inbox

    def restart(self) -> None:
        """Start the recording again (reopens the file: OpenNI2's seek is broken)."""
        self.close()
        self._eof = False
        self._failed = None
        self._pending = 0
        self.delivered = self.received = 0
        if self.user_picker is not None:
            self.user_picker.reset()
        self.frames.clear()
        self._inbox.clear()
        self._control = queue.Queue()
        self.open()

    def _close(self) -> None:
        self._shutdown(graceful=True)

    def _shutdown(self, graceful: bool) -> None:
        proc = self._proc
        if proc is None:
            return
        self._proc = None
        try:
            if graceful and proc.poll() is None:
                self._command_to(proc, "stop")
                try:
                    proc.wait(timeout=max(3.0, self.timeout))
                except subprocess.TimeoutExpired:
                    pass
            if proc.poll() is None:
                proc.kill()
                try:
                    proc.wait(timeout=5.0)
                except subprocess.TimeoutExpired:  # pragma: no cover - the kernel always reaps a SIGKILL
                    pass
        finally:
            for s in (proc.stdin, proc.stdout):
                try:
                    s.close()
                except Exception:
                    pass
            if self._reader is not None:
                self._reader.join(timeout=2.0)
                self._reader = None
            # collect the worker's final report (stats) if it sent one
            while True:
                try:
                    msg = self._control.get_nowait()
                except queue.Empty:
                    break
                if msg[0] == "closed":
                    self.worker_stats = msg[1]
            if self._stderr is not None:
                self._stderr_text = self._read_stderr()
                self._stderr.close()
                self._stderr = None
            self.returncode = proc.returncode

    @staticmethod
    def _command_to(proc, *cmd) -> None:
        try:
            _send(proc.stdin, cmd)
        except (OSError, ValueError):
            pass

    def _read_stderr(self) -> str:
        try:
            self._stderr.flush()
            self._stderr.seek(0)
            return self._stderr.read().decode("utf-8", "replace")
        except Exception:
            return getattr(self, "_stderr_text", "")

    def _stderr_tail(self) -> str:
        text = self._read_stderr() if self._stderr is not None else getattr(self, "_stderr_text", "")
        lines = [ln for ln in text.strip().splitlines() if ln.strip()][-5:]
        return ("\nworker output:\n  " + "\n  ".join(lines)) if lines else ""

    def _exit_text(self) -> str:
        proc = self._proc
        rc = None
        if proc is not None:
            try:
                rc = proc.wait(timeout=2.0)
            except subprocess.TimeoutExpired:
                return "pipe closed, process still running"
        if rc is None:
            return "exit status unknown"
        if rc < 0:
            try:
                return f"killed by signal {signal.Signals(-rc).name}"
            except ValueError:
                return f"killed by signal {-rc}"
        return f"exit code {rc}"


def play_oni(path, redist=None, timeout: float = 5.0):
    """Every depth frame of an .oni file as OpenNI2 delivers it: (frames (T,H,W), timestamps (T,) us, info)."""
    with OpenNI2Source(file=path, redist=redist, stepping=True, timeout=timeout) as src:
        frames = list(src.iter_frames())
        info = src.info
    if not frames:
        return np.zeros((0, info.get("height", 0), info.get("width", 0)), np.uint16), np.zeros(0, np.int64), info
    ts = np.array([round(f.timestamp * 1e6) for f in frames], dtype=np.int64)
    return np.stack([f.depth for f in frames]), ts, info


# -- the worker side ------------------------------------------------------------------


def _worker_entry() -> None:  # pragma: no cover - runs in the child process (exercised by the tests)
    # Keep the protocol on a private copy of stdout: native code printing to
    # stdout must not corrupt it.
    proto = os.fdopen(os.dup(1), "wb")
    os.dup2(2, 1)
    sys.stdout = sys.stderr
    inp = sys.stdin.buffer
    try:
        cfg = _recv(inp)
    except EOFError:
        os._exit(1)
    for p in cfg.get("sys_path", []):
        if p not in sys.path:
            sys.path.append(p)
    w = _Worker(cfg, proto, inp)
    code = 0
    try:
        w.run()
    except BaseException as e:  # report, never traceback silently
        import traceback

        traceback.print_exc()
        try:
            w.send(("error", "runtime", f"OpenNI2 worker failed: {type(e).__name__}: {e}"))
        except Exception:
            pass
        code = 1
    finally:
        w.finish()
    sys.stderr.flush()
    os._exit(code)  # no oniShutdown: the Dummy driver crashes in it


class _Worker:  # pragma: no cover - child process
    def __init__(self, cfg, proto, inp):
        self.cfg = cfg
        self.proto = proto
        self.cmds: queue.Queue = queue.Queue()
        self.test = cfg.get("test") or {}
        self.writer = None
        self.device = None
        self.stream = None
        self.tracker = None
        self.count = 0
        self.first_ts = None
        self.last_send = time.monotonic()
        self.send_lock = threading.Lock()
        t = threading.Thread(target=self._cmd_loop, args=(inp,), daemon=True)
        t.start()

    def _cmd_loop(self, inp):
        while True:
            try:
                self.cmds.put(_recv(inp))
            except Exception:
                self.cmds.put(("stop",))  # parent gone: stop
                return

    def send(self, obj):
        with self.send_lock:
            _send(self.proto, obj)
            self.last_send = time.monotonic()

    def heartbeat(self):
        if time.monotonic() - self.last_send >= self.cfg["heartbeat"]:
            self.send(("hb",))

    def run(self):
        cfg = self.cfg
        try:
            from openni import openni2
        except ImportError as e:
            self.send(("error", "init", f"the Python package 'openni' is not importable in the worker: {e}"))
            return
        self.openni2 = openni2
        openni2._dll_name = cfg["lib_name"]
        try:
            openni2.initialize(cfg["lib_dir"])
        except Exception as e:
            self.send(("error", "init", f"OpenNI2 could not be initialised from "
                                        f"{os.path.join(cfg['lib_dir'], cfg['lib_name'])}: {e}"))
            return
        try:
            if cfg["file"] is not None:
                self.device = openni2.Device.open_file(cfg["file"].encode())
            elif cfg["uri"]:
                self.device = openni2.Device(cfg["uri"].encode())
            else:
                self.device = openni2.Device.open_any()
        except Exception as e:
            what = f"recording {cfg['file']}" if cfg["file"] else (f"device {cfg['uri']!r}" if cfg["uri"]
                                                                     else "any OpenNI2 device")
            uris = []
            try:
                uris = [u.uri.decode("latin-1", "replace") for u in openni2.Device.enumerate_uris()]
            except Exception:
                pass
            self.send(("error", "open", f"cannot open {what}: {e} (devices found: "
                                        f"{', '.join(uris) if uris else 'none'})"))
            return
        is_file = bool(self.device.is_file())
        if is_file:
            pb = openni2.PlaybackSupport(self.device)
        self.stream = self.device.create_depth_stream()
        if is_file and cfg["stepping"]:
            # float, not int: the bindings would pass int bits that the player reads as a float
            pb.set_speed(-1.0)
            pb.set_repeat_enabled(False)
        elif is_file:
            pb.set_repeat_enabled(False)
        vm = self.stream.get_video_mode()
        fov = None
        try:
            fov = (float(self.stream.get_horizontal_fov()), float(self.stream.get_vertical_fov()))
        except Exception:
            pass
        mirror = None
        try:
            mirror = bool(self.stream.get_mirroring_enabled())
        except Exception:
            pass
        nframes = None
        if is_file:
            try:
                nframes = int(self.stream.get_number_of_frames())
            except Exception:
                nframes = None
        info = {"width": int(vm.resolutionX), "height": int(vm.resolutionY), "fps": int(vm.fps),
                "pixel_format": int(vm.pixelFormat), "fov": fov, "fov_from_device": fov is not None,
                "mirror": mirror, "is_file": is_file, "frames": nframes, "pid": os.getpid()}
        try:
            di = self.device.get_device_info()
            info.update(uri=di.uri.decode("latin-1", "replace"), vendor=di.vendor.decode("latin-1", "replace"),
                        device_name=di.name.decode("latin-1", "replace"))
        except Exception:
            pass
        if cfg.get("nite_dir"):
            from . import nite

            try:
                self.tracker = nite.WorkerTracker(cfg["nite_dir"], self.device, mirror=bool(mirror))
            except Exception as e:
                self.send(("error", "nite", nite.missing_message(cfg["nite_dir"], e)))
                return
        if cfg["record_to"]:
            from .oni import OniWriter

            self.writer = OniWriter(cfg["record_to"], info["width"], info["height"], info["fps"] or 30,
                                    depth_codec=cfg["record_codec"], fov=fov, mirror=bool(mirror),
                                    device_name=info.get("uri", "OpenNI2"))
        if self.tracker is None:
            self.stream.start()
        self.send(("ready", info))
        if is_file and cfg["stepping"]:
            self.loop_stepping(nframes)
        else:
            self.loop_live(nframes)

    def _hooks(self):
        t = self.test
        if "hang_after" in t and self.count >= t["hang_after"]:
            time.sleep(3600)  # simulate a hung native call: no heartbeats
        if "crash_after" in t and self.count >= t["crash_after"]:
            os.kill(os.getpid(), signal.SIGKILL if sys.platform != "win32" else signal.SIGTERM)

    def grab(self, wait: float):
        """One frame as a message dict, or None if none arrived within ``wait`` s."""
        if self.tracker is not None:
            got = self.tracker.read(wait)
            if got is None:
                return None
            depth, ts, fid, skeletons = got
        else:
            ready = self.openni2.wait_for_any_stream([self.stream], wait)
            if ready is None:
                return None
            fr = self.stream.read_frame()
            try:
                depth = np.ctypeslib.as_array(fr.get_buffer_as_uint16()).reshape(fr.height, fr.width).copy()
                ts, fid = int(fr.timestamp), int(fr.frameIndex)
            finally:
                fr.close()
            skeletons = []
        if self.first_ts is None:
            self.first_ts = ts
        if self.writer is not None:
            self.writer.write_depth(depth, ts - self.first_ts)
        msg = {"index": self.count, "timestamp": ts, "frame_id": fid, "depth": depth, "skeletons": skeletons}
        self.count += 1
        return msg

    def loop_live(self, nframes=None):
        """Frames as they come; a recording (``nframes``) says "eof" after its last one (repeat is off)."""
        ended = False
        while True:
            try:
                cmd = self.cmds.get_nowait()
            except queue.Empty:
                cmd = None
            if cmd is not None and cmd[0] == "stop":
                return
            self._hooks()
            msg = self.grab(0.1)
            if msg is not None:
                self.send(("frame", msg))
                if nframes is not None and not ended and max(self.count, msg["frame_id"]) >= nframes:
                    self.send(("eof",))
                    ended = True
            else:
                self.heartbeat()

    def loop_stepping(self, nframes):
        while True:
            try:
                cmd = self.cmds.get(timeout=self.cfg["heartbeat"])
            except queue.Empty:
                self.heartbeat()
                continue
            if cmd[0] == "stop":
                return
            if cmd[0] != "next":
                continue
            if nframes is not None and self.count >= nframes:
                self.send(("eof",))
                continue
            self._hooks()
            msg = self.grab(self.cfg["step_timeout"])
            if msg is None:
                if nframes is None:
                    self.send(("eof",))
                else:
                    self.send(("error", "read", f"frame {self.count} of {nframes} did not arrive within "
                                                f"{self.cfg['step_timeout']:.1f} s"))
                continue
            self.send(("frame", msg))

    def finish(self):
        stats = {"frames": self.count}
        if self.writer is not None:
            try:
                self.writer.close()
                stats["recorded"] = self.writer.frames_written
            except Exception as e:
                stats["record_error"] = str(e)
        for obj in (self.tracker, self.stream, self.device):
            if obj is None:
                continue
            try:
                if hasattr(obj, "stop") and obj is self.stream:
                    obj.stop()
                obj.close()
            except Exception:
                pass
        try:
            self.send(("closed", stats))
        except Exception:
            pass
