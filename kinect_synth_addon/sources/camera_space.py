"""Sensor camera space -> Blender world frame.

Depth sensors report joints in their *camera space*: origin at the depth
camera, ``y`` up, ``z`` away from the sensor.  The ``x`` axis differs:

* ``"sensor_left"``: Kinect for Windows SDK 1.x and 2.0 skeleton/camera
  space ("X increases to the sensor's left, from the sensor looking at the
  joint").  Right-handed.  Verified on the real recordings (UTKinect,
  MSR Action3D, Kinect v2): for performers facing the sensor their left
  shoulder has the smaller x.
* ``"sensor_right"``: x to the sensor's right as seen from behind it (for
  example OpenNI world coordinates, where image x grows to the right).  That
  frame is left-handed; its map to Blender is still a physical identity.

Blender's world frame here (``core/signal.py``): metres, right-handed, z up,
sensor at the origin looking along +Y; the sensor's left is -X, so a
performer facing the sensor (facing -Y) has their left at +X.

For the Kinect SDK convention the map is ``X = -x, Y = z, Z = y``, a proper
rotation (det +1).  ``mirror=True`` additionally negates X (det -1), for
sensors that deliver mirror-image data or for a mirror-image result; use
:func:`swap_left_right` as well if the joint labels must follow the mirror.
``tilt`` (radians, positive = sensor pitched down) rotates about the
sensor's x axis so that Blender's Z is the true vertical.
"""

from __future__ import annotations

import numpy as np

from ..core.errors import KinectSynthError
from ..core.naming import swap_left_right_name

UNITS = {"m": 1.0, "mm": 0.001, "cm": 0.01}
X_AXES = ("sensor_left", "sensor_right")


def camera_to_blender_matrix(x_axis: str = "sensor_left", mirror: bool = False, tilt: float = 0.0) -> np.ndarray:
    """3x3 matrix M with ``p_blender = M @ p_camera`` (both in the same unit)."""
    if x_axis not in X_AXES:
        raise KinectSynthError(f"camera x axis must be one of {X_AXES}, got {x_axis!r}")
    sx = -1.0 if x_axis == "sensor_left" else 1.0
    if mirror:
        sx = -sx
    m = np.array([[sx, 0.0, 0.0], [0.0, 0.0, 1.0], [0.0, 1.0, 0.0]])
    if tilt:
        # sensor pitched down by `tilt`: its forward axis points below the
        # horizon; undo by rotating about Blender X (the sensor's side axis)
        c, s = np.cos(tilt), np.sin(tilt)
        rx = np.array([[1.0, 0.0, 0.0], [0.0, c, s], [0.0, -s, c]])
        m = rx @ m
    return m


def camera_to_blender(points, units: str = "m", x_axis: str = "sensor_left", mirror: bool = False,
                      tilt: float = 0.0) -> np.ndarray:
    """Convert camera-space points (..., 3) to Blender world metres (NaN stays NaN)."""
    if units not in UNITS:
        raise KinectSynthError(f"units must be one of {tuple(UNITS)}, got {units!r}")
    p = np.asarray(points, dtype=np.float64)
    if p.shape[-1] != 3:
        raise KinectSynthError(f"points must have 3 coordinates in the last axis, got shape {p.shape}")
    m = camera_to_blender_matrix(x_axis, mirror, tilt) * UNITS[units]
    with np.errstate(invalid="ignore"):  # inf * 0 -> NaN: such joints are invalid anyway
        return p @ m.T


def swap_left_right(positions: np.ndarray, confidence: np.ndarray, joint_names) -> tuple:
    """Relabel Left <-> Right joints (returns new positions, confidence)."""
    names = list(joint_names)
    idx = [names.index(swap_left_right_name(n)) for n in names]
    return positions[..., idx, :].copy(), confidence[..., idx].copy()


def orientation_facts(seq) -> dict:
    """Checks that a sequence sits in the Blender frame as documented.

    For a performer facing the sensor:

    * ``left_minus_right_x``: median over the frames where the shoulder line
      is closer to the X axis than to Y (the performer roughly faces the
      sensor) of (ShoulderLeft - ShoulderRight).X; > 0 expected.
    * ``head_above_hips``: median of Head.Z - HipCenter.Z; > 0 expected.
    * ``depth``: median HipCenter.Y; > 0 (in front of the sensor).
    * ``feet_handedness``: median over frames of (ShoulderLeft - ShoulderRight)
      . (Z x foot direction), where the foot direction (mean Ankle -> Foot)
      gives the performer's forward whichever way they face; > 0 when the
      data is not mirrored and left/right labels are right.
    NaN where the joints are missing.
    """
    names = list(seq.joint_names)
    P = np.asarray(seq.positions)

    def g(n):
        return P[:, names.index(n)]

    d = g("ShoulderLeft") - g("ShoulderRight")
    with np.errstate(invalid="ignore"):
        lateral = np.abs(d[:, 0]) > np.abs(d[:, 1])
    fwd = 0.5 * (g("FootLeft") - g("AnkleLeft") + g("FootRight") - g("AnkleRight"))
    left = np.cross([0.0, 0.0, 1.0], fwd)
    dot = np.einsum("ij,ij->i", d, left)

    def med(x):
        x = x[np.isfinite(x)]
        return float(np.median(x)) if len(x) else float("nan")

    return {
        "lateral_frames": int(lateral.sum()),
        "left_minus_right_x": med(d[lateral, 0]),
        "head_above_hips": med(g("Head")[:, 2] - g("HipCenter")[:, 2]),
        "depth": med(g("HipCenter")[:, 1]),
        "feet_handedness": med(dot),
    }
