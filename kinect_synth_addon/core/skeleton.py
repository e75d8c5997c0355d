"""The engine's 87-DOF skeleton and vectorised forward kinematics.

29 joints (the CMU topology without the two fixed hip joints), each with a
full 3-DOF rotation: 87 rotational DOF, plus the root translation.

Conventions (one for the whole engine):
* World frame: Blender's, metres, z up.  At rest the skeleton faces -Y and
  its left side is +X.
* A pose is ``root_pos`` (3,) and ``rotvecs`` (29, 3): the *local* rotation of
  every joint relative to the rest pose, expressed in the rest (world-aligned)
  frame, as a rotation vector.  ``G_j = G_parent(j) @ R_j`` and the rest pose
  is all identities, so a rotation means the same thing on every skeleton
  whose rest pose is a T-pose-like CMU pose, whatever its bone lengths.
* Each subject keeps its own bone lengths: a :class:`Skeleton` holds the rest
  ``offsets`` of every joint from its parent and the rest ``bone_vectors``
  from every joint to the end of its bone (used for end points such as the
  middle of the head).
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from .naming import JOINT_INDEX, JOINTS, KINECT_ON_SKELETON, PARENTS
from .rotations import rotvec_to_matrix

N_JOINTS = len(JOINTS)
N_DOF = 3 * N_JOINTS  # 87

FORWARD = np.array([0.0, -1.0, 0.0])  # the rest pose faces -Y
UP = np.array([0.0, 0.0, 1.0])

# Bone groups for calibrating a performer's proportions: each joint's offset
# belongs to the group of the bone it spans.
SCALE_GROUPS = {
    "pelvis": ("lfemur", "rfemur", "lowerback"),
    "thigh": ("ltibia", "rtibia"),
    "shin": ("lfoot", "rfoot", "ltoes", "rtoes"),
    "spine": ("upperback", "thorax", "lowerneck", "lclavicle", "rclavicle"),
    "neck": ("upperneck", "head"),
    "shoulder": ("lhumerus", "rhumerus"),
    "upperarm": ("lradius", "rradius"),
    "forearm": ("lwrist", "rwrist", "lhand", "rhand", "lthumb", "rthumb", "lfingers", "rfingers"),
}
# Which group scales a joint's own bone vector (used by end points).
BONE_GROUP = {"head": "neck", "ltoes": "shin", "rtoes": "shin", "lfingers": "forearm", "rfingers": "forearm",
              "lthumb": "forearm", "rthumb": "forearm"}


def _group_of_offset():
    out = {}
    for g, names in SCALE_GROUPS.items():
        for n in names:
            out[n] = g
    return out


OFFSET_GROUP = _group_of_offset()


@dataclass
class Skeleton:
    """Rest pose of one subject on the engine's topology."""

    offsets: np.ndarray  # (29, 3) metres: joint j's rest position minus its parent's
    bone_vectors: np.ndarray  # (29, 3) metres: rest vector from joint j to the end of its bone
    name: str = "skeleton"
    meta: dict = field(default_factory=dict)
    # Virtual-marker offsets (Chai & Hodgins): where a sensor joint sits relative to the engine's
    # point for it, in that joint's rest frame; calibrated per performer, empty by default.
    markers: dict = field(default_factory=dict)

    def __post_init__(self):
        self.offsets = np.asarray(self.offsets, dtype=np.float64).reshape(N_JOINTS, 3)
        self.bone_vectors = np.asarray(self.bone_vectors, dtype=np.float64).reshape(N_JOINTS, 3)

    # -- rest pose -----------------------------------------------------------
    def rest_positions(self) -> np.ndarray:
        """(29, 3) joint positions at rest, root at the origin."""
        p = np.zeros((N_JOINTS, 3))
        for j, par in enumerate(PARENTS):
            if par >= 0:
                p[j] = p[par] + self.offsets[j]
        return p

    def height(self) -> float:
        """Rest height from the lowest toe to the top of the head."""
        p = self.rest_positions()
        top = p[JOINT_INDEX["head"]] + self.bone_vectors[JOINT_INDEX["head"]]
        return float(top[2] - min(p[:, 2].min(), top[2]))

    def leg_length(self) -> float:
        """Rest distance from the root down to the ankles (mean of both legs)."""
        p = self.rest_positions()
        return float(np.mean([p[0, 2] - p[JOINT_INDEX[a], 2] for a in ("lfoot", "rfoot")]))

    def scaled(self, scales: dict | float, name: str | None = None) -> "Skeleton":
        """A copy with bone groups (see :data:`SCALE_GROUPS`) or everything scaled."""
        if not isinstance(scales, dict):
            return Skeleton(self.offsets * float(scales), self.bone_vectors * float(scales), name or self.name,
                            markers=dict(self.markers))
        off = self.offsets.copy()
        bones = self.bone_vectors.copy()
        for j, n in enumerate(JOINTS):
            g = OFFSET_GROUP.get(n)
            if g in scales:
                off[j] *= scales[g]
            bg = BONE_GROUP.get(n)
            if bg in scales:
                bones[j] *= scales[bg]
        # A non-leaf bone vector ends at its child's joint: keep the two consistent.
        for j, par in enumerate(PARENTS):
            if par >= 0 and np.allclose(self.bone_vectors[par], self.offsets[j]) and np.linalg.norm(self.offsets[j]) > 0:
                bones[par] = off[j]
        return Skeleton(off, bones, name or self.name, markers=dict(self.markers))

    # -- kinematics ----------------------------------------------------------
    def fk(self, root_pos: np.ndarray, rotvecs: np.ndarray, return_rotations: bool = False):
        """Joint positions (T, 29, 3) for T poses; optionally the global rotations (T, 29, 3, 3)."""
        root_pos = np.asarray(root_pos, dtype=np.float64)
        rotvecs = np.asarray(rotvecs, dtype=np.float64)
        single = rotvecs.ndim == 2
        if single:
            rotvecs = rotvecs[None]
            root_pos = root_pos[None]
        R = rotvec_to_matrix(rotvecs)
        G, P = fk_from_matrices(R, root_pos, self.offsets)
        if single:
            G, P = G[0], P[0]
        return (P, G) if return_rotations else P

    def points(self, positions: np.ndarray, rotations: np.ndarray, specs, markers=None) -> np.ndarray:
        """Points on bones: ``specs`` is a list of (joint index, t), ``markers`` optional (len(specs), 3)
        offsets in the joints' frames; returns (..., len(specs), 3)."""
        idx = np.array([s[0] for s in specs], dtype=np.int64)
        t = np.array([s[1] for s in specs], dtype=np.float64)
        p = positions[..., idx, :]
        if np.any(t != 0):
            ends = np.einsum("...jab,jb->...ja", rotations[..., idx, :, :], self.bone_vectors[idx])
            p = p + t[:, None] * ends
        if markers is not None and np.any(markers):
            p = p + np.einsum("...jab,jb->...ja", rotations[..., idx, :, :], markers)
        return p

    def marker_offsets(self, joint_names) -> np.ndarray:
        """(J, 3) virtual-marker offsets of named sensor joints (zero where not calibrated)."""
        return np.array([self.markers.get(n, (0.0, 0.0, 0.0)) for n in joint_names], dtype=np.float64).reshape(-1, 3)

    def sensor_points(self, root_pos, rotvecs, joint_names) -> np.ndarray:
        """Positions of named sensor joints (Kinect v1 names) for poses: (T, J, 3)."""
        P, G = self.fk(root_pos, rotvecs, return_rotations=True)
        return self.points(P, G, sensor_specs(joint_names), self.marker_offsets(joint_names))

    def to_dict(self) -> dict:
        return {"name": self.name, "offsets": self.offsets.tolist(), "bone_vectors": self.bone_vectors.tolist(),
                "markers": {k: list(map(float, v)) for k, v in self.markers.items()}}

    @classmethod
    def from_dict(cls, d: dict) -> "Skeleton":
        return cls(np.array(d["offsets"]), np.array(d["bone_vectors"]), d.get("name", "skeleton"),
                   markers={k: np.array(v) for k, v in d.get("markers", {}).items()})


def sensor_specs(joint_names):
    """(joint index, t) for each named sensor joint."""
    out = []
    for n in joint_names:
        if n not in KINECT_ON_SKELETON:
            from .errors import KinectSynthError

            raise KinectSynthError(f"unknown sensor joint {n!r}; known: {', '.join(KINECT_ON_SKELETON)}")
        j, t = KINECT_ON_SKELETON[n]
        out.append((JOINT_INDEX[j], t))
    return out


def _levels():
    depth = []
    for j, par in enumerate(PARENTS):
        depth.append(0 if par < 0 else depth[par] + 1)
    depth = np.array(depth)
    return [np.flatnonzero(depth == d) for d in range(1, depth.max() + 1)]


LEVELS = _levels()
LEVEL_PARENTS = [np.array([PARENTS[j] for j in lv]) for lv in LEVELS]


def fk_from_matrices(R: np.ndarray, root_pos: np.ndarray, offsets: np.ndarray):
    """Global rotations and positions from local rotation matrices (T, 29, 3, 3).

    Vectorised over frames and over the joints of each tree level; many frames are worked with
    frames last (each 3x3 product as nine sums over whole rows of frames: about 1.7x faster than
    stacks of small matrix products)."""
    T = R.shape[0]
    if T < 64:
        G = np.empty_like(R)
        P = np.empty((T, N_JOINTS, 3))
        G[:, 0] = R[:, 0]
        P[:, 0] = root_pos
        for idx, par in zip(LEVELS, LEVEL_PARENTS):
            Gp = G[:, par]
            G[:, idx] = Gp @ R[:, idx]
            P[:, idx] = P[:, par] + np.einsum("tjab,jb->tja", Gp, offsets[idx])
        return G, P
    G = global_rotations_frames_last(np.moveaxis(R, 0, -1))
    P = positions_frames_last(G, root_pos, offsets)
    return np.ascontiguousarray(np.moveaxis(G, -1, 0)), np.ascontiguousarray(np.moveaxis(P, -1, 0))


def global_rotations_frames_last(Rt: np.ndarray) -> np.ndarray:
    """Global rotations (29, 3, 3, T) from local ones (29, 3, 3, T), frames last.  They do not
    depend on the bones' lengths: a database's, once made, serve every skeleton replayed on it."""
    Rt = np.ascontiguousarray(Rt)
    G = np.empty_like(Rt)
    G[0] = Rt[0]
    for idx, par in zip(LEVELS, LEVEL_PARENTS):
        Gp, Ri = G[par], Rt[idx]
        G[idx] = Gp[:, :, 0, None] * Ri[:, None, 0] + Gp[:, :, 1, None] * Ri[:, None, 1] + Gp[:, :, 2, None] * Ri[:, None, 2]
    return G


def positions_frames_last(G: np.ndarray, root_pos: np.ndarray, offsets: np.ndarray) -> np.ndarray:
    """Joint positions (29, 3, T) from global rotations (29, 3, 3, T), the roots (T, 3) and a
    skeleton's offsets."""
    P = np.empty((N_JOINTS, 3, G.shape[-1]))
    P[0] = np.asarray(root_pos, dtype=np.float64).T
    for idx, par in zip(LEVELS, LEVEL_PARENTS):
        Gp, o = G[par], offsets[idx]
        P[idx] = P[par] + Gp[:, :, 0] * o[:, None, 0, None] + Gp[:, :, 1] * o[:, None, 1, None] + \
            Gp[:, :, 2] * o[:, None, 2, None]
    return P


def mean_skeleton(skeletons, name: str = "mean") -> Skeleton:
    skeletons = list(skeletons)
    return Skeleton(
        np.mean([s.offsets for s in skeletons], axis=0),
        np.mean([s.bone_vectors for s in skeletons], axis=0),
        name,
    )


def default_skeleton() -> Skeleton:
    """The reference skeleton: CMU subject 35's proportions (from its ASF)."""
    from ._reference import REFERENCE_BONE_VECTORS, REFERENCE_OFFSETS

    return Skeleton(np.array(REFERENCE_OFFSETS), np.array(REFERENCE_BONE_VECTORS), "cmu-35")
