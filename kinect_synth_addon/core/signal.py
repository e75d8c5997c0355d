"""Sensor-side data types shared by the sources and the engine.

A *skeleton frame* is what a sensor or a recording gives at one instant:
positions of named sensor joints in Blender's world frame (metres, right
handed, z up; a performer facing the sensor faces -Y, so the sensor looks
along +Y and the performer's left is +X: in every frame used here
``left = up x forward``), a confidence per joint (0 not tracked, 0.5
inferred, 1 tracked) and a timestamp in seconds.

Joint order is the Kinect v1 list :data:`naming.KINECT_V1_JOINTS`; joints a
sensor does not give are NaN with confidence 0.  Sources convert their own
joint sets (Kinect v2, NiTE, MSR Action3D) onto this list.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Optional

import numpy as np

from .naming import KINECT_V1_JOINTS

TRACKED = 1.0
INFERRED = 0.5
NOT_TRACKED = 0.0


@dataclass
class Intrinsics:
    """Pinhole model of a depth camera."""

    width: int
    height: int
    fov_h: float  # radians
    fov_v: float  # radians

    @property
    def fx(self) -> float:
        return self.width / (2.0 * np.tan(self.fov_h / 2.0))

    @property
    def fy(self) -> float:
        return self.height / (2.0 * np.tan(self.fov_v / 2.0))


@dataclass
class SkeletonFrame:
    """One instant of sensor input."""

    timestamp: float  # seconds
    positions: np.ndarray  # (J, 3) float64, metres, Blender world frame
    confidence: np.ndarray  # (J,) float64 in [0, 1]
    frame_index: int = 0
    user_id: int = 0
    joint_names: tuple = KINECT_V1_JOINTS
    depth: Optional[np.ndarray] = None  # (H, W) uint16 millimetres, when the source has depth
    intrinsics: Optional[Intrinsics] = None


@dataclass
class SkeletonSequence:
    """A whole recording of sensor joints (or a control signal made from mocap)."""

    timestamps: np.ndarray  # (T,) seconds, increasing
    positions: np.ndarray  # (T, J, 3) metres, Blender world frame; NaN where absent
    confidence: np.ndarray  # (T, J) in [0, 1]
    joint_names: tuple = KINECT_V1_JOINTS
    source: str = ""
    fps: float = 30.0
    meta: dict = field(default_factory=dict)

    def __len__(self) -> int:
        return int(self.positions.shape[0])

    def frame(self, i: int) -> SkeletonFrame:
        return SkeletonFrame(
            timestamp=float(self.timestamps[i]),
            positions=self.positions[i],
            confidence=self.confidence[i],
            frame_index=i,
            joint_names=self.joint_names,
        )

    def frames(self):
        for i in range(len(self)):
            yield self.frame(i)

    @classmethod
    def from_frames(cls, frames, source: str = "", fps: float = 30.0) -> "SkeletonSequence":
        frames = list(frames)
        if not frames:
            names = KINECT_V1_JOINTS
            return cls(np.zeros(0), np.zeros((0, len(names), 3)), np.zeros((0, len(names))), names, source, fps)
        return cls(
            timestamps=np.array([f.timestamp for f in frames], dtype=np.float64),
            positions=np.stack([np.asarray(f.positions, dtype=np.float64) for f in frames]),
            confidence=np.stack([np.asarray(f.confidence, dtype=np.float64) for f in frames]),
            joint_names=tuple(frames[0].joint_names),
            source=source,
            fps=fps,
        )
