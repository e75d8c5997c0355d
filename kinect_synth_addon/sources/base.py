"""The source interface: anything that delivers skeleton frames.

A :class:`Source` is opened, polled with :meth:`Source.read_latest` (never
blocks: it returns the newest frame not yet returned, or ``None`` when there
is nothing new) and closed.  Sources are context managers::

    with RecordingSource(seq, realtime=False) as src:
        while (frame := src.read_latest()) is not None:
            ...

Live sensors (OpenNI2/NiTE, Kinect SDK bridges) and recordings share this
interface so the Live panel and the baking operator do not care where frames
come from.  Frames are :class:`~kinect_synth_addon.core.signal.SkeletonFrame`
in Blender's world frame (see ``core/signal.py``).

:class:`RecordingSource` plays a :class:`SkeletonSequence`:

* ``realtime=True``: paced by the sequence's timestamps on a clock
  (``time.monotonic`` unless another callable is given, e.g. Blender's
  frame clock or a fake clock in tests).  ``read_latest`` returns the newest
  frame whose time has come; frames that went by between two polls are
  skipped, as with a live sensor.
* ``realtime=False``: steps one frame per call (for baking), ``None`` after
  the last frame.
"""

from __future__ import annotations

import time
from typing import Callable, Optional

import numpy as np

from ..core.errors import KinectSynthError
from ..core.signal import SkeletonFrame, SkeletonSequence


class SourceError(KinectSynthError):
    """A source cannot be opened or read (device missing, driver error...)."""


class Source:
    """Base class of every skeleton source.

    Subclasses implement :meth:`_open`, :meth:`_read_latest` and
    :meth:`_close`; the public methods handle the open/closed state.
    """

    #: human-readable name shown in the UI
    name: str = "source"
    #: nominal frame rate, when known
    fps: Optional[float] = None
    #: a source that tracks several people sets a picker here (:class:`.nite.UserPicker`: ``user``, the one
    #: followed, and ``switches``, each time another took over), which Live names in its status line
    user_picker = None

    def __init__(self) -> None:
        self._is_open = False

    # -- public API -------------------------------------------------------
    @property
    def is_open(self) -> bool:
        return self._is_open

    @property
    def finished(self) -> bool:
        """True when the source will never deliver another frame."""
        return False

    def open(self) -> "Source":
        if not self._is_open:
            self._open()
            self._is_open = True
        return self

    def read_latest(self) -> Optional[SkeletonFrame]:
        """The newest frame not returned yet, or ``None``; never blocks."""
        if not self._is_open:
            raise SourceError(f"{self.name}: read_latest() called on a source that is not open")
        return self._read_latest()

    def read_new(self) -> list:
        """Every frame not returned yet, oldest first, as far as the source keeps them (a device: the last
        seconds' worth; by default only the newest); ``[]`` when there is nothing new; never blocks.  For a
        consumer that was busy for a while (the live worker calibrating the performer) and catches up."""
        if not self._is_open:
            raise SourceError(f"{self.name}: read_new() called on a source that is not open")
        return self._read_new()

    def close(self) -> None:
        if self._is_open:
            try:
                self._close()
            finally:
                self._is_open = False

    def __enter__(self) -> "Source":
        return self.open()

    def __exit__(self, *exc) -> None:
        self.close()

    def __del__(self):  # best effort: never leave devices open
        try:
            self.close()
        except Exception:
            pass

    # -- for subclasses ---------------------------------------------------
    def _open(self) -> None:
        pass

    def _read_latest(self) -> Optional[SkeletonFrame]:  # pragma: no cover - abstract
        raise NotImplementedError

    def _read_new(self) -> list:
        f = self._read_latest()
        return [] if f is None else [f]

    def _close(self) -> None:
        pass


class RecordingSource(Source):
    """Play a :class:`SkeletonSequence` as a source.

    Parameters
    ----------
    seq:
        the recording.
    realtime:
        pace frames by their timestamps (True) or step one frame per call.
    clock:
        callable returning seconds; ``time.monotonic`` by default.
    speed:
        playback speed factor for realtime mode.
    loop:
        start again after the last frame (realtime and stepping).
    """

    def __init__(
        self,
        seq: SkeletonSequence,
        realtime: bool = True,
        clock: Callable[[], float] = time.monotonic,
        speed: float = 1.0,
        loop: bool = False,
    ) -> None:
        super().__init__()
        if speed <= 0:
            raise KinectSynthError(f"playback speed must be positive, got {speed}")
        self.seq = seq
        self.realtime = bool(realtime)
        self.clock = clock
        self.speed = float(speed)
        self.loop = bool(loop)
        self.fps = seq.fps
        self.name = f"recording {seq.source}" if seq.source else "recording"
        self._next = 0  # index of the next frame to deliver
        self._t0 = 0.0
        ts = np.asarray(seq.timestamps, dtype=np.float64)
        self._rel = ts - ts[0] if len(ts) else ts
        # a loop lasts one frame period longer than the last timestamp
        period = 1.0 / seq.fps if seq.fps and seq.fps > 0 else 0.0
        self._loop_len = (float(self._rel[-1]) + period) if len(ts) else 0.0

    @property
    def finished(self) -> bool:
        return not self.loop and self._next >= len(self.seq)

    def _open(self) -> None:
        self._next = 0
        self._t0 = float(self.clock())

    def rewind(self) -> None:
        """Start again from the first frame (and restart the clock)."""
        self._open()

    def _make(self, i: int, timestamp: float) -> SkeletonFrame:
        f = self.seq.frame(i)
        f.timestamp = timestamp
        return f

    def _read_new(self) -> list:
        """Realtime (and not looping): every frame whose time has come since the last call, not just the newest."""
        first = self._next
        f = self._read_latest()
        if f is None or not self.realtime or self.loop:
            return [] if f is None else [f]
        return [self._make(i, float(self.seq.timestamps[0]) + float(self._rel[i])) for i in range(first, self._next)]

    def _read_latest(self) -> Optional[SkeletonFrame]:
        n = len(self.seq)
        if n == 0:
            return None
        if not self.realtime:
            if self._next >= n:
                if not self.loop:
                    return None
                self._next = 0
            i = self._next
            self._next += 1
            return self.seq.frame(i)
        elapsed = (float(self.clock()) - self._t0) * self.speed
        if self.loop and self._loop_len > 0:
            laps, t = divmod(elapsed, self._loop_len)
            offset = float(self.seq.timestamps[0]) + laps * self._loop_len
            lap_start = int(laps) * n
        else:
            t, offset, lap_start = elapsed, float(self.seq.timestamps[0]), 0
        # newest frame whose relative time has come
        i = int(np.searchsorted(self._rel, t, side="right")) - 1
        if i < 0:
            return None
        k = lap_start + i  # global index over laps
        if k < self._next:
            return None  # nothing new since last call
        self._next = k + 1
        return self._make(i, offset + float(self._rel[i]))
