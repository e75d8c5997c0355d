"""Helpers shared by the recording readers: text tables, validation, errors.

Error policy of every reader (see ``recordings.py``):

* A file whose *last* line/frame is incomplete (a take cut off by a crash or
  a copy that stopped early) is read up to the last complete frame; the
  sequence gets ``meta["truncated"] = True`` and a message in
  ``meta["warnings"]``.
* Any other fault (wrong value count in the middle, a non-numeric value, an
  empty file, a file of another format) raises :class:`RecordingError`
  (a ``MotionFileError``: ``file:line: problem``).  The frames read before
  the fault are attached as ``err.partial`` (a ``SkeletonSequence``, possibly
  empty).  With ``on_error="keep"`` the reader returns those frames instead,
  with the problem in ``meta["warnings"]``.
* Joint values that are NaN/inf, beyond ``max_abs`` metres (default 10) or,
  in camera space, not in front of the sensor (z <= 0) make that joint
  untracked in that frame (NaN, confidence 0); counted in
  ``meta["invalid_joints"]`` and summarised in ``meta["warnings"]``.
"""

from __future__ import annotations

import bisect
import os
from pathlib import Path
from typing import Callable, Optional

import numpy as np

from ..core.errors import KinectSynthError, MotionFileError
from ..core.naming import KINECT_V1_JOINTS
from ..core.signal import SkeletonSequence

MAX_ABS_DEFAULT = 10.0
ON_ERROR = ("raise", "keep")


class RecordingError(MotionFileError):
    """A recording file that cannot be read.  ``partial`` holds the frames before the fault."""

    def __init__(self, path, problem: str, line: Optional[int] = None, partial: Optional[SkeletonSequence] = None):
        super().__init__(path, problem, line)
        self.partial = partial


class TableFault(Exception):
    """Internal: a fault at a line, with the parsed rows before it."""

    def __init__(self, line: int, problem: str, values: np.ndarray, linenos: np.ndarray):
        super().__init__(problem)
        self.line = line
        self.problem = problem
        self.values = values
        self.linenos = linenos


def check_on_error(on_error: str) -> None:
    if on_error not in ON_ERROR:
        raise KinectSynthError(f"on_error must be one of {ON_ERROR}, got {on_error!r}")


def read_text(path) -> str:
    """The file's text; clear errors for missing, unreadable, binary or empty files."""
    p = Path(path)
    if not p.exists():
        raise RecordingError(p, "file does not exist")
    if p.is_dir():
        raise RecordingError(p, "is a folder, not a recording file")
    try:
        data = p.read_bytes()
    except OSError as e:
        raise RecordingError(p, f"cannot read: {e.strerror or e}") from None
    if not data.strip():
        raise RecordingError(p, "file is empty", partial=empty_sequence(p))
    if b"\x00" in data[:4096]:
        raise RecordingError(p, "binary data where a text recording was expected")
    try:
        return data.decode("utf-8-sig")
    except UnicodeDecodeError:
        return data.decode("latin-1")


def empty_sequence(path="", fps: float = 30.0, fmt: str = "") -> SkeletonSequence:
    n = len(KINECT_V1_JOINTS)
    return SkeletonSequence(np.zeros(0), np.zeros((0, n, 3)), np.zeros((0, n)), KINECT_V1_JOINTS,
                            os.fspath(path), fps, {"format": fmt, "warnings": []})


def _to_float(rows, linenos, ncols: int) -> np.ndarray:
    if not rows:
        return np.zeros((0, ncols))
    try:
        return np.array(rows, dtype=np.float64)
    except ValueError:
        pass
    for k, toks in enumerate(rows):
        for j, t in enumerate(toks):
            try:
                float(t)
            except ValueError:
                good = np.array(rows[:k], dtype=np.float64).reshape(-1, ncols)
                raise TableFault(int(linenos[k]), f"value {j + 1} is not a number: {t[:40]!r}",
                                 good, np.asarray(linenos[:k], dtype=np.int64)) from None
    raise AssertionError("unreachable")  # pragma: no cover


def split_table(text: str, ncols: int, sep: Optional[str] = None, drop_trailing_empty: bool = False,
                first_line: int = 1):
    """Split a text table into rows of ``ncols`` float values.

    Returns ``(values (N, ncols) float64, line_numbers (N,), truncated_message or None)``.
    Blank lines are skipped.  An incomplete last row is dropped with a
    message; any other fault raises :class:`TableFault` carrying the rows
    before it.
    """
    lines = text.splitlines()
    rows, linenos = [], []
    last_nonblank = len(lines) - 1
    while last_nonblank >= 0 and not lines[last_nonblank].strip():
        last_nonblank -= 1
    truncated = None
    for i, raw in enumerate(lines):
        s = raw.strip()
        if not s:
            continue
        if sep:
            toks = [t.strip() for t in s.split(sep)]
            if drop_trailing_empty and toks and toks[-1] == "":
                toks.pop()
        else:
            toks = s.split()
        if len(toks) != ncols:
            if i == last_nonblank and len(toks) < ncols:
                truncated = (f"line {i + first_line}: last line has {len(toks)} of {ncols} values "
                             f"(file truncated?); kept the {len(rows)} complete lines before it")
                break
            values = _to_float(rows, linenos, ncols)
            raise TableFault(i + first_line, f"expected {ncols} values, found {len(toks)}",
                             values, np.asarray(linenos, dtype=np.int64))
        rows.append(toks)
        linenos.append(i + first_line)
    values = _to_float(rows, linenos, ncols)
    return values, np.asarray(linenos, dtype=np.int64), truncated


def invalidate(positions: np.ndarray, confidence: np.ndarray, max_abs: float = MAX_ABS_DEFAULT,
               camera_z: Optional[np.ndarray] = None) -> dict:
    """Mark absurd joints untracked in place.  Returns counts by reason.

    positions (T, J, 3) metres; ``camera_z`` (T, J) the sensor-space depth
    when known (z <= 0 means behind the sensor).
    """
    counts = {}
    present = confidence > 0
    nonfinite = ~np.isfinite(positions).all(-1) & present
    counts["not finite"] = int(nonfinite.sum())
    with np.errstate(invalid="ignore"):
        huge = (np.abs(positions) > max_abs).any(-1) & present & ~nonfinite
    counts[f"beyond {max_abs:g} m"] = int(huge.sum())
    bad = nonfinite | huge
    if camera_z is not None:
        with np.errstate(invalid="ignore"):
            behind = (camera_z <= 0) & present & ~bad
        counts["behind the sensor (z <= 0)"] = int(behind.sum())
        bad |= behind
    positions[bad] = np.nan
    confidence[bad] = 0.0
    # also: absent joints must be NaN
    positions[confidence <= 0] = np.nan
    return {k: v for k, v in counts.items() if v}


def add_invalid_warning(meta: dict, counts: dict) -> None:
    total = sum(counts.values())
    meta["invalid_joints"] = int(total)
    if total:
        parts = ", ".join(f"{v} {k}" for k, v in counts.items())
        meta["warnings"].append(f"{total} joint samples treated as untracked: {parts}")


def handle_fault(path, fault: TableFault, build: Callable[[np.ndarray, np.ndarray], SkeletonSequence],
                 on_error: str) -> SkeletonSequence:
    """Raise a RecordingError with the partial frames, or return them (on_error="keep")."""
    seq = build(fault.values, fault.linenos)
    if on_error == "keep":
        seq.meta.setdefault("warnings", []).append(
            f"{os.fspath(path)}:{fault.line}: {fault.problem}; kept the {len(seq)} frames before it")
        seq.meta["faulty"] = True
        return seq
    raise RecordingError(path, fault.problem, fault.line, partial=seq)


def finish(path, n_frames: int, build: Callable[[], SkeletonSequence], truncated: str = "") -> SkeletonSequence:
    """The recording read: an error when no frame is complete (the empty take attached), and a
    truncated tail noted in the meta (``truncated``, a warning) rather than lost."""
    if not n_frames:
        raise RecordingError(path, "no complete frame in the file", partial=build())
    seq = build()
    if truncated:
        seq.meta["truncated"] = True
        seq.meta["warnings"].append(truncated)
    return seq


def increasing_frames(ticks) -> np.ndarray:
    """(T,) bool: the most frames whose clock increases strictly, in order (a longest increasing
    subsequence), so that one bad timestamp, too late or too early, costs only its own frame; of
    frames with the same tick, the first."""
    ticks = np.asarray(ticks)
    T = len(ticks)
    tails, tail_at = [], []  # tails[k]: the least last tick of an increasing run of k + 1 frames (its frame)
    prev = np.full(T, -1, dtype=np.int64)
    for i, v in enumerate(ticks.tolist()):
        k = bisect.bisect_left(tails, v)
        if k < len(tails) and tails[k] == v:  # a repeated tick: the first frame holding it stays
            continue
        if k == len(tails):
            tails.append(v)
            tail_at.append(i)
        else:
            tails[k], tail_at[k] = v, i
        prev[i] = tail_at[k - 1] if k else -1
    keep = np.zeros(T, dtype=bool)
    i = tail_at[-1] if tail_at else -1
    while i >= 0:
        keep[i] = True
        i = int(prev[i])
    return keep


def estimate_fps(timestamps: np.ndarray, default: float) -> float:
    if len(timestamps) < 2:
        return default
    d = np.diff(timestamps)
    d = d[d > 0]
    if not len(d):
        return default
    return float(1.0 / np.median(d))
