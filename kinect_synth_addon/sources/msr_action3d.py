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

import functools
import os
import re
from pathlib import Path

import numpy as np

from ..core.errors import KinectSynthError
from ..core.naming import KINECT_V1_JOINTS, MSR_ACTION3D_TO_KINECT_V1, swap_left_right_name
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


def take_seconds(path) -> float:
    """The take's length in seconds from its line count (:data:`N_MSR` lines a frame at :data:`FPS`), no line
    parsed."""
    with open(path, "rb") as f:
        lines = sum(1 for raw in f if raw.strip())
    return (lines // N_MSR - 1) / FPS


def parse_name(path) -> dict:
    m = _NAME_RE.search(Path(path).name)
    if not m:
        return {}
    a, s, e = (int(g) for g in m.groups())
    info = {"action_id": a, "subject": s, "take": e}
    if 1 <= a <= len(MSR_ACTIONS):
        info["action"] = MSR_ACTIONS[a - 1]
    return info


# A line lost or doubled puts the frames after it out of step: each joint is read as its neighbour
# in the numbering.  Such a frame (with the next) is far from the last frame with a skeleton (median
# joint distance over STEP_JUMP_M), while read with a line missing or extra at one of its lines it
# fits (median under STEP_FIT_M, and less than half the summed distance, each capped at
# STEP_CAP_M).  Left and right joints are neighbours in the numbering, so a tracker's left/right
# swap (real: a02_s08_e03 frame 12) half fits a shift: the shift must also beat a swap's sum.
# On the 447 released files no frame is taken as out of step; of 240 lines removed or doubled at
# random, 226 were found at their line, 2 a line or two on (a frame's last line, found at the next
# frame's first), 12 not (in fast moves; the take then ends in an incomplete frame, warned of).
STEP_JUMP_M = 0.10
STEP_FIT_M = 0.15
STEP_CAP_M = 0.3
_SWAP = np.array([KINECT_V1_JOINTS.index(swap_left_right_name(KINECT_V1_JOINTS[j]))
                  for j in range(len(KINECT_V1_JOINTS))])
_MSR_SWAP = np.array([int(np.flatnonzero(_ORDER == _SWAP[_ORDER[k]])[0]) for k in range(N_MSR)])


def _step_costs(rows, ok_rows, ref, ok_ref, joints):
    """(median, sum) per reading: the distances (m) of joint lines ``rows`` from the frame ``ref``,
    line i read as joint ``joints[h, i]`` (-1: left out), each capped at ``STEP_CAP_M``."""
    dist = np.minimum(np.linalg.norm(rows - ref[joints], axis=-1), STEP_CAP_M)
    use = (joints >= 0) & ok_rows & ok_ref[joints] & ~np.isnan(dist)
    total = np.where(use, dist, 0.0).sum(1)
    dist = np.sort(np.where(use, dist, np.inf), axis=1)  # the lines compared first, in order
    n, h = use.sum(1), np.arange(len(dist))
    median = (dist[h, np.maximum(n - 1, 0) // 2] + dist[h, n // 2]) / 2
    enough = n >= N_MSR // 2
    return np.where(enough, median, np.inf), np.where(enough, total, np.inf)


@functools.lru_cache(maxsize=None)
def _readings(n):
    """How ``n`` joint lines (a frame and the next) may be read, as (kinds, shifts, lines, joints):
    in step; left and right swapped from either frame on; and one line missing (+1) or extra (-1)
    at each line of them (``joints[h, i]``: the joint line i holds, -1 left out)."""
    idx = np.arange(n)
    out = [("step", 0, 0, idx % N_MSR)]  # first
    out += [("swap", 0, at, np.where(idx < at, idx % N_MSR, _MSR_SWAP[idx % N_MSR])) for at in (0, N_MSR)]
    for shift in (1, -1):
        for at in range(n):
            true = np.where(idx < at, idx, idx + shift)
            joint = np.where(true >= 0, true % N_MSR, -1)
            if shift < 0:
                joint[at] = -1  # the extra line itself
            out.append(("shift", shift, at, joint))
    kinds, shifts, ats, joints = zip(*out)
    return np.array(kinds), np.array(shifts), np.array(ats), np.array(joints)


def _realign(values, linenos, notes):
    """Put the frames after a missing or extra joint line back in step: an empty joint where a
    line is missing, an extra line left out, each named in ``notes`` (see ``STEP_JUMP_M``)."""
    values, linenos = np.asarray(values, float), np.asarray(linenos)
    ref = ref_ok = None
    t, fixed = 0, -1
    while (t + 1) * N_MSR <= len(values):
        cur = values[t * N_MSR:(t + 1) * N_MSR, :3]
        ok = ~(cur == 0).all(-1)
        if not ok.any():
            t += 1
            continue
        if ref is not None and fixed != t:
            rows = values[t * N_MSR:(t + 2) * N_MSR, :3]
            ok_rows = ~(rows == 0).all(-1)
            kinds, shifts, ats, joints = _readings(len(rows))  # joints[0]: in step
            step_median, step_total = (c[0] for c in _step_costs(rows, ok_rows, ref, ref_ok, joints[:1]))
            if step_median > STEP_JUMP_M:
                median, total = _step_costs(rows, ok_rows, ref, ref_ok, joints)
                shift = np.flatnonzero(kinds == "shift")
                h = shift[np.argmin(total[shift])]  # the line placed by the capped sum
                out_of_step = median[h] < STEP_FIT_M and total[h] < min(step_total / 2,
                                                                         total[kinds == "swap"].min())
            else:
                out_of_step = False
            if out_of_step:
                at = t * N_MSR + ats[h]
                frame, k = divmod(at, N_MSR)
                line = int(linenos[min(at, len(linenos) - 1)])
                if shifts[h] > 0:
                    values = np.insert(values, at, 0.0, axis=0)
                    linenos = np.insert(linenos, at, line)
                    notes.append(f"line {line}: a joint line is missing before it (frame {frame + 1}, joint "
                                 f"{k + 1} '{KINECT_V1_JOINTS[_ORDER[k]]}'); that joint is left empty and "
                                 f"the lines after it are read back in step")
                else:
                    values, linenos = np.delete(values, at, axis=0), np.delete(linenos, at)
                    notes.append(f"line {line}: one joint line too many in frame {frame + 1} (left out; "
                                 f"the lines after it are read back in step)")
                fixed = t
                continue  # the same frame again, now in step
        ref, ref_ok = cur, ok
        t += 1
    return values, linenos


def _build(path, values, linenos, confidence, max_abs, mirror, tail_note=False) -> SkeletonSequence:
    """The frames of the joint lines read (back in step); ``tail_note``: an incomplete last frame
    marks the take truncated, with a warning."""
    meta = {"format": FORMAT, "warnings": [], "truncated": False, "units": "m",
            "camera_space": "kinect-sdk (x sensor left, y up, z away)", "confidence_mode": confidence}
    meta.update(parse_name(path))
    values, linenos = _realign(values, linenos, meta["warnings"])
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
    extra = len(values) % N_MSR
    if tail_note and extra:
        meta["truncated"] = True
        meta["warnings"].append(
            f"last frame has {extra} of {N_MSR} joint lines (file truncated, or a line lost mid-file?); "
            f"kept {T} complete frames")
    return SkeletonSequence(np.arange(T) / FPS, pos, conf, KINECT_V1_JOINTS, os.fspath(path), FPS, meta)


def load_msr_action3d(path, confidence: str = "floor", max_abs: float = MAX_ABS_DEFAULT,
                      on_error: str = "raise", mirror: bool = False) -> SkeletonSequence:
    """Read an MSR Action3D ``*_skeleton3D.txt`` file (see the module docstring)."""
    check_on_error(on_error)
    if confidence not in CONFIDENCE_MODES:
        raise KinectSynthError(f"confidence must be one of {CONFIDENCE_MODES}, got {confidence!r}")
    text = read_text(path)

    def build(values, linenos, tail_note=False):
        return _build(path, values, linenos, confidence, max_abs, mirror, tail_note)

    try:
        values, linenos, truncated = split_table(text, 4)
    except TableFault as fault:
        return handle_fault(path, fault, build, on_error)
    if len(values) < N_MSR:
        raise RecordingError(path, f"{len(values)} joint lines: not even one frame of {N_MSR}",
                             int(linenos[-1]) if len(linenos) else None, partial=build(values, linenos))
    seq = build(values, linenos, tail_note=True)
    if truncated:
        seq.meta["truncated"] = True
        seq.meta["warnings"].append(truncated)
    return seq
