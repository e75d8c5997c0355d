"""UTKinect-Action3D skeleton files (``joints_sXX_eYY.txt``).

Each line: the Kinect frame number, then 20 joints x (x y z) in metres,
Kinect SDK 1.x skeleton space (x to the sensor's left, y up, z away from the
sensor), joints in SDK order (= :data:`KINECT_V1_JOINTS`).

Time base: only frames with a tracked skeleton were kept, so the frame
numbers jump (in the released files by 2 to 8, median 4, a few long gaps:
about 7 skeleton samples per second, irregularly spaced, on a 30 Hz clock).  ``timestamp =
frame_number / 30`` so that the frame ranges of ``actionLabel.txt`` apply
directly; ``meta["frame_numbers"]`` keeps the numbers.

Duplicate frame numbers: every take has some (6 to 89 per take, 337 in the
16 takes).  The two lines always differ, by about as much as two successive
samples: the second line is most likely the sample of a neighbouring frame
that is missing from the file, mis-numbered.
Which neighbour cannot be told, so ``duplicates="first"`` (default) keeps the
first line of each run; ``"average"`` averages the run; ``"last"`` keeps the
last.  The count is in ``meta["duplicates_dropped"]`` and ``meta["warnings"]``.

Confidence: the files carry no tracking state, so every joint is 1.0
(tracked) except joints written as exactly (0, 0, 0) (the SDK's "not
tracked") and invalid values (see ``_common``), which become NaN / 0.

Action labels: :func:`load_action_labels` reads ``actionLabel.txt``;
:func:`load_utkinect` attaches the take's segments as ``meta["actions"]``
(list of dicts: action, start_frame, end_frame, start, end in seconds) from
``actionLabel_modified.txt`` next to the file when present (it corrects an
overlapping 'push' range in s03_e01 and the s01_e02 'walk' end), else
``actionLabel.txt``.  :func:`action_slice` cuts a sequence to one segment.
"""

from __future__ import annotations

import os
import re
from pathlib import Path
from typing import Optional

import numpy as np

from ..core.errors import KinectSynthError
from ..core.motion import file_end_lines
from ..core.naming import KINECT_V1_JOINTS
from ..core.signal import SkeletonSequence
from ._common import (MAX_ABS_DEFAULT, RecordingError, TableFault, add_invalid_warning, check_on_error,
                      finish, handle_fault, invalidate, read_text, split_table)
from .camera_space import camera_to_blender

FORMAT = "utkinect"
CLOCK_FPS = 30.0
NCOLS = 1 + 3 * len(KINECT_V1_JOINTS)
DUPLICATES = ("first", "average", "last")
LABEL_FILES = ("actionLabel_modified.txt", "actionLabel.txt")
_TAKE_RE = re.compile(r"(s\d+_e\d+)")


def take_name(path) -> Optional[str]:
    """``"s01_e01"`` from ``joints_s01_e01.txt`` (None if the name has no take)."""
    m = _TAKE_RE.search(Path(path).name)
    return m.group(1) if m else None


def sniff(path, head: bytes) -> bool:
    """A first line of 61 numbers, the first an integer frame number."""
    lines = [ln for ln in head.decode("latin-1").splitlines() if ln.strip()]
    if not lines:
        return False
    toks = lines[0].split()
    if len(toks) != NCOLS:
        return False
    try:
        vals = [float(t) for t in toks]
    except ValueError:
        return False
    return vals[0].is_integer()


def take_seconds(path) -> Optional[float]:
    """The take's length in seconds from its first and last lines' frame numbers (the file's two ends only)."""
    head, tail = file_end_lines(path)
    full = [s.split() for s in tail if len(s.split()) == NCOLS]  # the last line may be cut short
    return (float(full[-1][0]) - float(head[0].split()[0])) / CLOCK_FPS


def _build(path, values, linenos, duplicates, max_abs, mirror, meta_extra=None) -> SkeletonSequence:
    path = os.fspath(path)
    meta = {"format": FORMAT, "warnings": [], "truncated": False, "duplicates_dropped": 0,
            "duplicates": duplicates, "units": "m", "camera_space": "kinect-sdk (x sensor left, y up, z away)"}
    if meta_extra:
        meta.update(meta_extra)
    n = len(KINECT_V1_JOINTS)
    frames = values[:, 0].astype(np.int64) if len(values) else np.zeros(0, dtype=np.int64)
    cam = values[:, 1:].reshape(-1, n, 3) if len(values) else np.zeros((0, n, 3))
    # collapse runs of equal frame numbers
    if len(frames) > 1:
        starts = np.flatnonzero(np.r_[True, np.diff(frames) != 0])
        dropped = len(frames) - len(starts)
        if dropped:
            if duplicates == "first":
                keep = starts
                cam = cam[keep]
            elif duplicates == "last":
                keep = np.r_[starts[1:] - 1, len(frames) - 1]
                cam = cam[keep]
            else:  # average
                counts = np.diff(np.r_[starts, len(frames)])
                cam = np.add.reduceat(cam, starts, axis=0) / counts[:, None, None]
                keep = starts
            frames = frames[keep]
            linenos = linenos[keep]
            meta["duplicates_dropped"] = int(dropped)
            meta["warnings"].append(
                f"{dropped} lines repeat the previous frame number; duplicates='{duplicates}' applied")
    conf = np.ones(cam.shape[:2])
    conf[(cam == 0).all(-1)] = 0.0
    pos = camera_to_blender(cam, units="m", x_axis="sensor_left", mirror=mirror)
    counts = invalidate(pos, conf, max_abs=max_abs, camera_z=cam[..., 2])
    add_invalid_warning(meta, counts)
    meta["frame_numbers"] = frames
    meta["lines"] = linenos
    if len(frames) > 1:
        meta["effective_fps"] = float(CLOCK_FPS / np.median(np.diff(frames)))
    return SkeletonSequence(frames / CLOCK_FPS, pos, conf, KINECT_V1_JOINTS, path, CLOCK_FPS, meta)


def load_utkinect(path, duplicates: str = "first", max_abs: float = MAX_ABS_DEFAULT, on_error: str = "raise",
                  mirror: bool = False, labels="auto") -> SkeletonSequence:
    """Read a UTKinect ``joints_sXX_eYY.txt`` file (see the module docstring).

    ``labels``: "auto" (look for the label file beside the recording), a path
    to a label file, or None/False.
    """
    check_on_error(on_error)
    if duplicates not in DUPLICATES:
        raise KinectSynthError(f"duplicates must be one of {DUPLICATES}, got {duplicates!r}")
    text = read_text(path)

    def build(values, linenos):
        return _build(path, values, linenos, duplicates, max_abs, mirror)

    try:
        values, linenos, truncated = split_table(text, NCOLS)
        frames = values[:, 0]
        bad = np.flatnonzero((frames < 0) | (frames != np.round(frames)))
        if len(bad):
            k = int(bad[0])
            raise TableFault(int(linenos[k]), f"frame number {frames[k]:g} is not a non-negative integer",
                             values[:k], linenos[:k])
        back = np.flatnonzero(np.diff(frames) < 0)
        if len(back):
            k = int(back[0]) + 1
            raise TableFault(int(linenos[k]), f"frame number {frames[k]:g} is smaller than the previous "
                             f"({frames[k - 1]:g})", values[:k], linenos[:k])
    except TableFault as fault:
        return handle_fault(path, fault, build, on_error)
    seq = finish(path, len(values), lambda: build(values, linenos), truncated)
    if labels:
        label_path = None
        if labels == "auto":
            for name in LABEL_FILES:
                cand = Path(path).with_name(name)
                if cand.is_file():
                    label_path = cand
                    break
        else:
            label_path = Path(labels)
        take = take_name(path)
        if label_path is not None and take:
            try:
                table = load_action_labels(label_path)
            except KinectSynthError as e:
                if labels != "auto":  # asked for by name: its fault is the caller's to see
                    raise
                seq.meta["warnings"].append(f"action labels not read: {e}")  # optional: the take still loads
                return seq
            seq.meta["actions"] = [
                dict(seg, start=seg["start_frame"] / CLOCK_FPS, end=seg["end_frame"] / CLOCK_FPS)
                for seg in table.get(take, [])
            ]
            seq.meta["labels_file"] = os.fspath(label_path)
    return seq


def load_action_labels(path) -> dict:
    """Parse ``actionLabel.txt``: {take: [{"action", "start_frame", "end_frame"}, ...]}.

    Entries given as ``NaN NaN`` (the action was not performed) are left out.
    """
    text = read_text(path)
    table: dict = {}
    take = None
    for i, raw in enumerate(text.splitlines(), 1):
        s = raw.strip()
        if not s:
            continue
        if _TAKE_RE.fullmatch(s):
            take = s
            table[take] = []
            continue
        if take is None:
            raise RecordingError(path, f"action line before any take name (sXX_eYY): {s[:40]!r}", i)
        name, sep, rest = s.partition(":")
        parts = rest.split()
        if not sep or len(parts) != 2:
            raise RecordingError(path, f"expected 'action: start end', got {s[:60]!r}", i)
        try:
            a, b = float(parts[0]), float(parts[1])
        except ValueError:
            raise RecordingError(path, f"frame range is not numeric: {rest.strip()[:40]!r}", i) from None
        if np.isnan(a) or np.isnan(b):
            continue
        if not all(np.isfinite(v) and v >= 0 and v == int(v) for v in (a, b)):
            raise RecordingError(path, f"frame range must be frame numbers (whole, not negative), got "
                                       f"{rest.strip()[:40]!r}", i)
        if b < a:
            raise RecordingError(path, f"action {name.strip()!r} ends ({b:g}) before it starts ({a:g})", i)
        table[take].append({"action": name.strip(), "start_frame": int(a), "end_frame": int(b)})
    return table


def action_slice(seq: SkeletonSequence, action: str, occurrence: int = 0) -> SkeletonSequence:
    """The part of a UTKinect sequence labelled ``action`` (frames start..end inclusive)."""
    segs = [s for s in seq.meta.get("actions", []) if s["action"] == action]
    if len(segs) <= occurrence:
        raise KinectSynthError(f"{seq.source}: no action {action!r} (#{occurrence}) in its labels")
    seg = segs[occurrence]
    fn = seq.meta["frame_numbers"]
    sel = (fn >= seg["start_frame"]) & (fn <= seg["end_frame"])
    meta = {k: v for k, v in seq.meta.items() if k not in ("frame_numbers", "lines", "actions")}
    meta.update(frame_numbers=fn[sel], lines=seq.meta["lines"][sel], action=seg)
    return SkeletonSequence(seq.timestamps[sel], seq.positions[sel], seq.confidence[sel], seq.joint_names,
                            seq.source, seq.fps, meta)
