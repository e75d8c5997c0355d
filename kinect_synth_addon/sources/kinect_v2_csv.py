"""Kinect v2 body CSV (Microsoft LabanotationSuite KinectReader ``joints.csv``).

One line per frame: the sensor timestamp (integer, 100 ns units, arbitrary
origin), then 25 joints in SDK 2.0 order (:data:`naming.KINECT_V2_JOINTS`),
each ``X, Y, Z, state``: metres in Kinect camera space (X to the sensor's
left, Y up, Z away from the sensor), state 0 not tracked, 1 inferred,
2 tracked.  Lines end with a trailing comma (102 fields).

Mapping onto the 20 v1 joints: :data:`naming.KINECT_V2_TO_V1` (SpineBase ->
HipCenter, SpineMid -> Spine, SpineShoulder -> ShoulderCenter, the limbs by
name).  Neck, hand tips and thumbs have no v1 joint; they are kept, converted
to the Blender frame, in ``meta["extra_joints"]`` ({name: (T, 3)}) with
``meta["extra_confidence"]`` ({name: (T,)}).

States: 2 -> confidence 1.0, 1 -> 0.5, 0 -> 0 with NaN position.
Timestamps: seconds from the first frame; ``meta["sensor_timestamps"]`` keeps
the raw values.  Frames whose timestamp does not increase are dropped (with a
warning).  ``fps`` is estimated from the median frame interval (the released
captures: 33.0 ms, i.e. 30 fps, with occasional dropped frames).
"""

from __future__ import annotations

import os
from typing import Optional

import numpy as np

from ..core.motion import file_end_lines
from ..core.naming import KINECT_V1_JOINTS, KINECT_V2_JOINTS, KINECT_V2_TO_V1, KINECT_V2_UNMAPPED
from ..core.signal import INFERRED, NOT_TRACKED, TRACKED, SkeletonSequence
from ._common import (MAX_ABS_DEFAULT, TableFault, add_invalid_warning, check_on_error,
                      estimate_fps, finish, handle_fault, increasing_frames, invalidate, read_text,
                      split_table)
from .camera_space import camera_to_blender

FORMAT = "kinect-v2-csv"
N_V2 = len(KINECT_V2_JOINTS)
NCOLS = 1 + 4 * N_V2
TICKS_PER_SECOND = 10_000_000
STATE_CONFIDENCE = {0: NOT_TRACKED, 1: INFERRED, 2: TRACKED}

_V1_INDEX = np.array([KINECT_V1_JOINTS.index(KINECT_V2_TO_V1[KINECT_V2_JOINTS[k]])
                      if KINECT_V2_JOINTS[k] in KINECT_V2_TO_V1 else -1 for k in range(N_V2)])
_EXTRA = [KINECT_V2_JOINTS.index(n) for n in KINECT_V2_UNMAPPED]


def sniff(path, head: bytes) -> bool:
    """First line: an integer then 100 numbers, comma separated (optional trailing comma)."""
    lines = [ln for ln in head.decode("latin-1").splitlines() if ln.strip()]
    if not lines:
        return False
    toks = [t.strip() for t in lines[0].strip().split(",")]
    if toks and toks[-1] == "":
        toks.pop()
    if len(toks) != NCOLS:
        return False
    try:
        int(toks[0])
        states = [float(t) for t in toks[4::4]]
        [float(t) for t in toks[1:]]
    except ValueError:
        return False
    return all(s in (0.0, 1.0, 2.0) for s in states)


def take_seconds(path) -> Optional[float]:
    """The take's length in seconds from its first and last lines' timestamps (the file's two ends only)."""
    head, tail = file_end_lines(path)
    full = [s.split(",") for s in tail if len(s.rstrip(",").split(",")) == NCOLS]  # the last may be cut short
    return (int(full[-1][0]) - int(head[0].split(",")[0])) / TICKS_PER_SECOND


def _build(path, values, linenos, max_abs, mirror) -> SkeletonSequence:
    meta = {"format": FORMAT, "warnings": [], "truncated": False, "units": "m",
            "camera_space": "kinect-sdk (x sensor left, y up, z away)"}
    T = len(values)
    n = len(KINECT_V1_JOINTS)
    ticks = values[:, 0].astype(np.int64) if T else np.zeros(0, dtype=np.int64)
    keep = np.ones(T, dtype=bool)
    if T > 1:
        # drop the fewest frames that leave the clock increasing (one bad timestamp costs one frame)
        keep = increasing_frames(ticks)
        if (~keep).any():
            lines = ", ".join(str(int(n)) for n in linenos[~keep][:5]) + (", ..." if (~keep).sum() > 5 else "")
            meta["warnings"].append(f"{os.fspath(path)}: {int((~keep).sum())} frame(s) whose timestamp breaks the "
                                    f"clock's order dropped (line {lines})")
    values, linenos, ticks = values[keep], linenos[keep], ticks[keep]
    T = len(values)
    j = values[:, 1:].reshape(T, N_V2, 4)
    cam25 = j[..., :3]
    state = j[..., 3]
    conf25 = np.select([state == 2, state == 1], [TRACKED, INFERRED], NOT_TRACKED)
    pos25 = camera_to_blender(cam25, units="m", x_axis="sensor_left", mirror=mirror)
    counts = invalidate(pos25, conf25, max_abs=max_abs, camera_z=cam25[..., 2])
    add_invalid_warning(meta, counts)
    pos = np.full((T, n, 3), np.nan)
    conf = np.zeros((T, n))
    mapped = _V1_INDEX >= 0
    pos[:, _V1_INDEX[mapped]] = pos25[:, mapped]
    conf[:, _V1_INDEX[mapped]] = conf25[:, mapped]
    meta["extra_joints"] = {KINECT_V2_JOINTS[k]: pos25[:, k].copy() for k in _EXTRA}
    meta["extra_confidence"] = {KINECT_V2_JOINTS[k]: conf25[:, k].copy() for k in _EXTRA}
    meta["sensor_timestamps"] = ticks
    meta["lines"] = linenos
    t = (ticks - ticks[0]) / TICKS_PER_SECOND if T else np.zeros(0)
    return SkeletonSequence(t.astype(np.float64), pos, conf, KINECT_V1_JOINTS, os.fspath(path),
                            estimate_fps(t, 30.0), meta)


def load_kinect_v2_csv(path, max_abs: float = MAX_ABS_DEFAULT, on_error: str = "raise",
                       mirror: bool = False) -> SkeletonSequence:
    """Read a Kinect v2 body CSV file (see the module docstring)."""
    check_on_error(on_error)
    text = read_text(path)

    def build(values, linenos):
        return _build(path, values, linenos, max_abs, mirror)

    try:
        values, linenos, truncated = split_table(text, NCOLS, sep=",", drop_trailing_empty=True)
        if len(values):
            ts = values[:, 0]
            bad = np.flatnonzero((ts != np.round(ts)) | (np.abs(ts) > 2.0 ** 62))
            if len(bad):
                k = int(bad[0])
                integer = bool(np.isfinite(ts[k]) and ts[k] == np.round(ts[k]))
                what = "is beyond any sensor clock" if integer else "is not an integer"
                raise TableFault(int(linenos[k]), f"timestamp {ts[k]!r} {what}", values[:k], linenos[:k])
            states = values[:, 4::4]
            bad_rows = np.flatnonzero(~np.isin(states, (0.0, 1.0, 2.0)).all(1))
            if len(bad_rows):
                k = int(bad_rows[0])
                col = int(np.flatnonzero(~np.isin(states[k], (0.0, 1.0, 2.0)))[0])
                raise TableFault(int(linenos[k]), f"tracking state of {KINECT_V2_JOINTS[col]} is "
                                 f"{states[k, col]:g}, expected 0, 1 or 2", values[:k], linenos[:k])
    except TableFault as fault:
        return handle_fault(path, fault, build, on_error)
    seq = finish(path, len(values), lambda: build(values, linenos), truncated)
    return seq
