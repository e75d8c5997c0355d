"""Optional NiTE2 skeletons for OpenNI2 devices and recordings.

NiTE2 (PrimeSense's user tracker) is proprietary, in no package registry and
never bundled: the user points the add-on preference 'NiTE2 redist folder'
at the folder holding ``libNiTE2.so`` / ``NiTE2.dll`` (and its ``NiTE2/``
data folder).  The tracker then runs inside the OpenNI2 worker process
(:mod:`.openni_device`) and each frame carries the skeleton of every user it
tracks: NiTE's 15 joints mapped onto :data:`~..core.naming.KINECT_V1_JOINTS` with
:data:`~..core.naming.NITE_TO_KINECT_V1` (``HipCenter`` derived as the
midpoint of the hips, inferred), converted from OpenNI world coordinates
(millimetres, x toward the image's right, y up, z away from the sensor) to
Blender's frame with :func:`.camera_space.camera_to_blender` (``x_axis=
"sensor_right"``, mirrored when the depth stream is mirrored).

One of them drives the rig, picked by :class:`UserPicker`: the user followed
is kept for as long as NiTE tracks them (a moment out of sight, up to
:data:`LOST_AFTER` seconds, does not hand the rig to someone else); then the
user nearest the sensor's centre line is picked.

Without NiTE2 everything else still works: depth streaming and recording to
.oni, .oni playback, and skeleton recordings (UTKinect, MSR Action3D,
Kinect v2 CSV); :func:`missing_message` says so in plain words.

Note: NiTE2's left/right labels and the mirror setting have not been checked
against a real sensor here (no hardware); if a live skeleton comes out
mirrored, toggle the source's mirror option.
"""

from __future__ import annotations

import os
import sys
import time
from pathlib import Path
from typing import Optional

import numpy as np

from ..core.naming import KINECT_V1_JOINTS, NITE_DERIVED_MIDPOINTS, NITE_JOINTS, NITE_TO_KINECT_V1
from ..core.signal import INFERRED, NOT_TRACKED, TRACKED
from .base import SourceError

if sys.platform == "win32":
    NITE_LIB = "NiTE2.dll"
elif sys.platform == "darwin":
    NITE_LIB = "libNiTE2.dylib"
else:
    NITE_LIB = "libNiTE2.so"

LOST_AFTER = 0.5  # seconds (the source's clock) without the followed user before another is picked

WHAT_STILL_WORKS = (
    "Without NiTE2 you can still stream and record depth from an OpenNI2 sensor to .oni, play .oni recordings, "
    "and drive the character from skeleton recordings (UTKinect, MSR Action3D, Kinect v2 CSV).")


class NiTE2NotAvailableError(SourceError):
    """NiTE2 is not installed where the settings say (or cannot be loaded)."""


def missing_message(where, detail=None) -> str:
    d = f" ({detail})" if detail else ""
    return (f"NiTE2 skeleton tracking is not available: no usable {NITE_LIB} in {where}{d}. NiTE2 is proprietary "
            f"and not shipped with Kinect Synth: install the NiTE 2.2 redist from your sensor vendor and set the "
            f"add-on preference 'NiTE2 redist folder' to the folder that holds {NITE_LIB} and its NiTE2/ data "
            f"folder. {WHAT_STILL_WORKS}")


def find_nite2(redist) -> str:
    """The NiTE2 redist folder (holding the library), or NiTE2NotAvailableError."""
    if redist in (None, ""):
        env = os.environ.get("NITE2_REDIST64") or os.environ.get("NITE2_REDIST")
        if not env:
            raise NiTE2NotAvailableError(missing_message("the settings", "no NiTE2 redist folder configured"))
        redist = env
    p = Path(os.path.expanduser(str(redist)))
    if p.is_file():
        p = p.parent
    if not (p / NITE_LIB).is_file():
        raise NiTE2NotAvailableError(missing_message(p, "folder does not exist" if not p.is_dir() else None))
    return str(p)


# index of each NiTE joint in KINECT_V1_JOINTS
_V1_INDEX = {n: i for i, n in enumerate(KINECT_V1_JOINTS)}
_NITE_TO_V1_IDX = [(_ni, _V1_INDEX[NITE_TO_KINECT_V1[_n]]) for _ni, _n in enumerate(NITE_JOINTS)
                   if _n in NITE_TO_KINECT_V1]
_MIDPOINTS = [(_V1_INDEX[v1], NITE_JOINTS.index(a), NITE_JOINTS.index(b))
              for v1, (a, b) in NITE_DERIVED_MIDPOINTS.items()]


def nite_to_kinect_v1(joints_mm: np.ndarray, nite_conf: np.ndarray, mirror: bool = False):
    """NiTE joints (15, 3) mm in OpenNI world + confidences (15,) in [0, 1] -> v1 (20, 3) m, (20,).

    Joints NiTE gives with confidence >= 0.5 count as tracked, lower but
    non-zero as inferred, zero as absent (NaN).
    """
    from .camera_space import camera_to_blender

    pts = camera_to_blender(np.asarray(joints_mm, dtype=np.float64), units="mm", x_axis="sensor_right",
                            mirror=mirror)
    c = np.asarray(nite_conf, dtype=np.float64)
    c = np.where(c >= 0.5, TRACKED, np.where(c > 0, INFERRED, NOT_TRACKED))
    j = len(KINECT_V1_JOINTS)
    pos = np.full((j, 3), np.nan)
    conf = np.zeros(j)
    for ni, vi in _NITE_TO_V1_IDX:
        if c[ni] > 0:
            pos[vi] = pts[ni]
            conf[vi] = c[ni]
    for vi, a, b in _MIDPOINTS:
        if c[a] > 0 and c[b] > 0:
            pos[vi] = 0.5 * (pts[a] + pts[b])
            conf[vi] = INFERRED
    return pos, conf


def _torso(pos, conf):
    """The mean of a skeleton's tracked joints (Blender frame), or None when none is tracked."""
    pos, conf = np.asarray(pos, dtype=np.float64), np.asarray(conf, dtype=np.float64)
    seen = (conf > 0) & np.isfinite(pos).all(axis=-1)
    return pos[seen].mean(axis=0) if seen.any() else None


class UserPicker:
    """Which of the users NiTE tracks drives the rig (a second person walking in must not take it over).

    * The user followed is kept for as long as NiTE tracks them.  A frame without them (a moment behind
      someone else) has no skeleton, so the rig holds; only after :data:`LOST_AFTER` seconds without them
      (of the source's clock; at once if that clock went back) are they lost.
    * At the first frame with anyone in it, and once the followed user is lost, the user nearest the
      sensor's centre line is picked: the smallest sideways distance of their torso (the mean of their
      tracked joints) from the line straight out of the sensor, their height left out (a sensor on a shelf
      sees everyone below it); between two as near, the one nearer the sensor, then the lower id.

    ``pick`` is called once per frame, in order; :attr:`switches` lists ``(time, from user, to user)``.
    """

    def __init__(self, lost_after: float = LOST_AFTER):
        self.lost_after = float(lost_after)
        self.user: Optional[int] = None
        self.last_seen: Optional[float] = None
        self.switches: list = []

    def reset(self) -> None:
        self.user, self.last_seen, self.switches = None, None, []

    def pick(self, users, timestamp: float):
        """The entry of ``users`` (``(id, positions (20, 3), confidence (20,))`` each, as the worker sends them)
        that drives the rig at ``timestamp`` (seconds), or None (nobody, or the followed user out of sight)."""
        t = float(timestamp)
        if self.user is not None:
            for u in users:
                if int(u[0]) == self.user:
                    self.last_seen = t
                    return u
            if 0.0 <= t - self.last_seen < self.lost_after:
                return None  # out of sight for a moment: nobody else takes the rig meanwhile
        best, best_key = None, None
        for u in users:
            c = _torso(u[1], u[2])
            if c is None:
                continue
            key = (abs(float(c[0])), float(c[1]), int(u[0]))  # sideways from the centre line, distance, id
            if best_key is None or key < best_key:
                best, best_key = u, key
        if best is not None:
            if self.user is not None and int(best[0]) != self.user:
                self.switches.append((t, self.user, int(best[0])))
            self.user, self.last_seen = int(best[0]), t
        return best


class WorkerTracker:  # pragma: no cover - needs NiTE2 (never available in CI); runs in the worker
    """NiTE2 user tracker on an open OpenNI2 device (used inside the worker process)."""

    def __init__(self, nite_dir: str, device, mirror: bool = False):
        from openni import nite2

        self.nite2 = nite2
        self.mirror = mirror
        prev = os.getcwd()
        try:
            os.chdir(nite_dir)  # NiTE finds NiTE2/*.dat relative to the working directory
            nite2.initialize(nite_dir)
            self.tracker = nite2.UserTracker(device)
        finally:
            os.chdir(prev)
        self.tracking: set = set()

    def read(self, wait: float):
        """(depth (H, W) uint16, timestamp us, frame id, skeletons) or None.

        ``skeletons``: every tracked user's (user id, positions (20, 3), confidence (20,)), in NiTE's order
        (the parent's :class:`UserPicker` chooses who drives the rig).
        """
        nite2 = self.nite2
        deadline = time.monotonic() + wait
        frame = None
        while frame is None:
            try:
                frame = self.tracker.read_frame()
            except Exception:
                if time.monotonic() > deadline:
                    return None
                time.sleep(0.005)
        try:
            df = frame.get_depth_frame()
            depth = np.ctypeslib.as_array(df.get_buffer_as_uint16()).reshape(df.height, df.width).copy()
            ts, fid = int(df.timestamp), int(df.frameIndex)
            skeletons = []
            for user in frame.users:
                uid = int(user.id)
                if user.is_new() and uid not in self.tracking:
                    self.tracker.start_skeleton_tracking(uid)
                    self.tracking.add(uid)
                elif user.is_lost():
                    self.tracking.discard(uid)
                    continue
                sk = user.skeleton
                if sk.state != nite2.SkeletonState.NITE_SKELETON_TRACKED:
                    continue  # every tracked user is sent: the picker must see the one it follows
                pts = np.zeros((len(NITE_JOINTS), 3))
                cf = np.zeros(len(NITE_JOINTS))
                for k in range(len(NITE_JOINTS)):
                    jt = sk.joints[k]
                    pts[k] = (jt.position.x, jt.position.y, jt.position.z)
                    cf[k] = jt.positionConfidence
                pos, conf = nite_to_kinect_v1(pts, cf, mirror=self.mirror)
                skeletons.append((uid, pos, conf))
            return depth, ts, fid, skeletons
        finally:
            frame.close()

    def close(self):
        try:
            self.tracker.close()
        except Exception:
            pass


def nite_available(redist) -> Optional[str]:
    """The NiTE2 folder if usable, else None (for UI state)."""
    try:
        return find_nite2(redist)
    except NiTE2NotAvailableError:
        return None
