"""MSR Action3D skeleton files (``aXX_sYY_eZZ_skeleton3D.txt``, real-world coordinates).

20 lines per frame, one per joint, each ``x y z c``; 15 frames per second.
Joint numbering (1-based) is :data:`naming.MSR_ACTION3D_TO_KINECT_V1`.

Found in the released data (447 files, 18 575 frames):

* Units are metres (depth z from 1.5 to 3.9 m; x within +-1.1 m; y from
  -1.7 to 1.2 m), axes as the Kinect SDK's skeleton space: y up, z away from
  the sensor, x to the sensor's left (the performer's left shoulder, joint 1,
  has the smaller x; confirmed by the feet pointing at the sensor and by the
  one-arm actions a01-a09, done with the right arm, moving joint 13 most).
* 313 frames in 16 files are all zeros: no skeleton.  They become NaN with
  confidence 0.
* The 4th column is a score in [0, 1], not a tracking state: it is 0 for
  most samples of the neck (3), spine (4), hip centre (7) and feet (18, 19)
  although their positions are plausible (they look derived rather than
  detected).  ``confidence="floor"`` (default) gives every joint that has a
  position at least 0.5 ("inferred"): ``max(score, 0.5)``; ``"raw"`` uses the
  score itself (joints scored 0 are then absent: NaN).  The raw score is always in ``meta["raw_confidence"]``.
"""

from __future__ import annotations

import os
import re
from pathlib import Path

import numpy as np

from ..core.errors import KinectSynthError
from ..core.naming import KINECT_V1_JOINTS, MSR_ACTION3D_TO_KINECT_V1
from ..core.signal import INFERRED, SkeletonSequence
from ._common import (MAX_ABS_DEFAULT, RecordingError, TableFault, add_invalid_warning, check_on_error,
                      handle_fault, invalidate, read_text, split_table)
from .camera_space import camera_to_blender

FORMAT = "msr-action3d"
FPS = 15.0
N_MSR = 20
CONFIDENCE_MODES = ("floor", "raw")

MSR_ACTIONS = (
    "high arm wave", "horizontal arm wave", "hammer", "hand catch", "forward punch", "high throw",
    "draw X", "draw tick", "draw circle", "hand clap", "two hand wave", "side boxing", "bend",
    "forward kick", "side kick", "jogging", "tennis swing", "tennis serve", "golf swing",
    "pickup and throw",
)

# row k of a file frame (0-based) -> index in KINECT_V1_JOINTS
_ORDER = np.array([KINECT_V1_JOINTS.index(MSR_ACTION3D_TO_KINECT_V1[k + 1]) for k in range(N_MSR)])
_NAME_RE = re.compile(r"a(\d+)_s(\d+)_e(\d+)")


def sniff(path, head: bytes) -> bool:
    """At least one full line of exactly 4 numbers (and the file name, if the head is short)."""
    lines = [ln for ln in head.decode("latin-1").splitlines() if ln.strip()]
    full = lines[:-1] if len(lines) > 1 else lines
    if not full:
        return False
    for ln in full[:N_MSR]:
        toks = ln.split()
        if len(toks) != 4:
            return False
        try:
            [float(t) for t in toks]
        except ValueError:
            return False
    return len(full) >= min(N_MSR, 2) or "skeleton" in Path(path).name


def parse_name(path) -> dict:
    m = _NAME_RE.search(Path(path).name)
    if not m:
        return {}
    a, s, e = (int(g) for g in m.groups())
    info = {"action_id": a, "subject": s, "take": e}
    if 1 <= a <= len(MSR_ACTIONS):
        info["action"] = MSR_ACTIONS[a - 1]
    return info


def _build(path, values, linenos, confidence, max_abs, mirror) -> SkeletonSequence:
    meta = {"format": FORMAT, "warnings": [], "truncated": False, "units": "m",
            "camera_space": "kinect-sdk (x sensor left, y up, z away)", "confidence_mode": confidence}
    meta.update(parse_name(path))
    n = len(KINECT_V1_JOINTS)
    T = len(values) // N_MSR
    rows = values[: T * N_MSR].reshape(T, N_MSR, 4)
    cam = np.full((T, n, 3), np.nan)
    raw = np.zeros((T, n))
    cam[:, _ORDER] = rows[..., :3]
    raw[:, _ORDER] = rows[..., 3]
    absent = (cam == 0).all(-1)
    meta["empty_frames"] = int(absent.all(-1).sum())
    with np.errstate(invalid="ignore"):
        bad_score = ~((raw >= 0) & (raw <= 1))
    if bad_score.any():
        meta["warnings"].append(f"{int(bad_score.sum())} confidence values outside [0, 1] clipped")
    raw_c = np.clip(np.nan_to_num(raw, nan=0.0), 0.0, 1.0)
    conf = raw_c.copy() if confidence == "raw" else np.maximum(raw_c, INFERRED)
    conf[absent] = 0.0
    pos = camera_to_blender(cam, units="m", x_axis="sensor_left", mirror=mirror)
    counts = invalidate(pos, conf, max_abs=max_abs, camera_z=cam[..., 2])
    add_invalid_warning(meta, counts)
    if meta["empty_frames"]:
        meta["warnings"].append(f"{meta['empty_frames']} frames have no skeleton (all zeros)")
    meta["raw_confidence"] = raw_c
    meta["lines"] = linenos[: T * N_MSR : N_MSR] if len(linenos) else linenos
    return SkeletonSequence(np.arange(T) / FPS, pos, conf, KINECT_V1_JOINTS, os.fspath(path), FPS, meta)


def load_msr_action3d(path, confidence: str = "floor", max_abs: float = MAX_ABS_DEFAULT,
                      on_error: str = "raise", mirror: bool = False) -> SkeletonSequence:
    """Read an MSR Action3D ``*_skeleton3D.txt`` file (see the module docstring)."""
    check_on_error(on_error)
    if confidence not in CONFIDENCE_MODES:
        raise KinectSynthError(f"confidence must be one of {CONFIDENCE_MODES}, got {confidence!r}")
    text = read_text(path)

    def build(values, linenos):
        return _build(path, values, linenos, confidence, max_abs, mirror)

    try:
        values, linenos, truncated = split_table(text, 4)
    except TableFault as fault:
        return handle_fault(path, fault, build, on_error)
    extra = len(values) % N_MSR
    if len(values) < N_MSR:
        raise RecordingError(path, f"{len(values)} joint lines: not even one frame of {N_MSR}",
                             int(linenos[-1]) if len(linenos) else None, partial=build(values, linenos))
    seq = build(values, linenos)
    if truncated or extra:
        seq.meta["truncated"] = True
        if truncated:
            seq.meta["warnings"].append(truncated)
        if extra:
            seq.meta["warnings"].append(
                f"last frame has {extra} of {N_MSR} joint lines (file truncated?); kept {len(seq)} complete frames")
    return seq
