"""Engine poses -> Blender pose-bone channels (numpy only, no ``bpy``).

The engine stores a pose as the root position (world, metres) and, per joint,
the local rotation R_j relative to rest expressed in the world-aligned rest
frame (``G_j = G_parent @ R_j``).  A Blender pose bone's basis rotation is
relative to the bone's own rest frame B_j (the 3x3 of ``bone.matrix_local``,
armature space), so the basis is ``B_j^T @ R_j @ B_j``: the same rotation
angle about the axis ``B_j^T @ axis``.  In quaternions that is just the vector
part rotated by ``B_j^T``, which keeps the whole conversion a few vectorised
products.  The root's location basis is ``B_root^T @ (root_pos - root head)``.

By default the take lives in the armature object's space (moving the object
moves the performance); :func:`pose_channels` can instead place it in world
space, which only changes the root (see ``world_matrix``).

Kept free of ``bpy`` so it can be checked on its own and reused by scripts.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from ..core.naming import CMU_BVH_TO_ASF, JOINTS
from ..core.rotations import rotvec_to_quat, quat_to_matrix, matrix_to_quat

N_JOINTS = len(JOINTS)
N_CURVES = N_JOINTS * 4 + 3  # 29 quaternion channels x 4 + root location x 3 = 119

ROOT_BONE = JOINTS[0]


@dataclass
class RigBinding:
    """How the engine's joints land on one armature's bones."""

    bone_names: tuple  # (29,) armature bone name for each engine joint
    rest: np.ndarray  # (29, 3, 3) bone rest rotations in armature space (bone.matrix_local 3x3)
    root_head: np.ndarray  # (3,) rest head of the root bone in armature space
    units: float = 1.0  # armature units per metre (1 / 0.0564 for a CMU BVH imported in its own units)

    def __post_init__(self):
        self.rest = np.asarray(self.rest, dtype=np.float64).reshape(N_JOINTS, 3, 3)
        self.root_head = np.asarray(self.root_head, dtype=np.float64).reshape(3)
        # bone.matrix_local may carry a little shear/scale from float32 storage: keep rotations orthonormal
        u, _, vt = np.linalg.svd(self.rest)
        self.rest = u @ vt


def resolve_bone_names(available) -> tuple[tuple, list]:
    """Engine joint -> bone name on an armature with ``available`` bone names.

    Accepts the engine's own names (the sample rig, CMU ASF imports) and the
    CMU BVH names (Blender's BVH importer on CMU files).  Returns the names and
    the list of engine joints that found no bone.
    """
    available = list(available)
    lower = {b.lower(): b for b in available}
    from_bvh = {}
    for bvh, asf in CMU_BVH_TO_ASF.items():
        from_bvh.setdefault(asf, bvh)
    names, missing = [], []
    for j in JOINTS:
        b = lower.get(j.lower())
        if b is None and j in from_bvh:
            b = lower.get(from_bvh[j].lower())
        if b is None:
            missing.append(j)
        names.append(b)
    return tuple(names), missing


def continuous(q: np.ndarray) -> np.ndarray:
    """Sign-continuous quaternions over time (axis 0), vectorised.

    Same result as ``core.rotations.continuous_quats``: frame t is flipped when
    the running product of the signs of dot(q_t, q_t-1) is negative.
    """
    q = np.asarray(q, dtype=np.float64)
    if q.shape[0] < 2:
        return q.copy()
    d = np.einsum("t...i,t...i->t...", q[1:], q[:-1])
    s = np.where(d < 0, -1.0, 1.0)
    flips = np.concatenate([np.ones((1,) + s.shape[1:]), np.cumprod(s, axis=0)], axis=0)
    return q * flips[..., None]


def pose_channels(binding: RigBinding, root_pos: np.ndarray, rotvecs: np.ndarray,
                  world_matrix: np.ndarray | None = None, continuous_over_time: bool = True):
    """Channels for T poses: quaternions (T, 29, 4) as (w, x, y, z) and root location (T, 3).

    ``world_matrix``: the armature object's 4x4 world matrix when the take must
    sit in world space.  Only the root changes: its position is brought into the
    object's space and its rotation is pre-multiplied by the object's inverse
    rotation (every other local rotation is unchanged since the rig's rest pose
    is the engine's rest pose inside the object).
    """
    root_pos = np.asarray(root_pos, dtype=np.float64).reshape(-1, 3) * binding.units  # metres -> the rig's units
    rotvecs = np.asarray(rotvecs, dtype=np.float64).reshape(-1, N_JOINTS, 3)
    q = rotvec_to_quat(rotvecs)  # (T, 29, 4)
    if world_matrix is not None:
        M = np.asarray(world_matrix, dtype=np.float64).reshape(4, 4)
        A = M[:3, :3]
        u, _, vt = np.linalg.svd(A)
        Q = u @ vt
        root_pos = (np.linalg.inv(A) @ (root_pos - M[:3, 3]).T).T
        R0 = quat_to_matrix(q[:, 0])
        q[:, 0] = matrix_to_quat(Q.T @ R0)
    B = binding.rest
    # B^T R B == rotation by the same angle about B^T axis: rotate the vector part
    q_local = np.empty_like(q)
    q_local[..., 0] = q[..., 0]
    q_local[..., 1:] = np.einsum("jba,tjb->tja", B, q[..., 1:])
    # w >= 0 on the first frame, then continuous
    first = np.where(q_local[:1, :, :1] < 0, -1.0, 1.0)
    q_local = q_local * first
    if continuous_over_time:
        q_local = continuous(q_local)
    loc = (root_pos - binding.root_head) @ B[0]  # B^T (p - head) for each row
    return q_local, loc


def channel_array(binding: RigBinding, quats: np.ndarray, loc: np.ndarray, rotation=None):
    """The 119 curves as (data_path, index, group, values (T,)) in a fixed order.  ``rotation(bone, quats (T, 4))``,
    if given, makes a bone's rotation curves instead (in the channel its rotation mode uses: ``bake.rotation_curves``)."""
    out = []
    for j, bone in enumerate(binding.bone_names):
        if rotation is not None:
            out += rotation(bone, quats[:, j])
            continue
        path = f'pose.bones["{_escape(bone)}"].rotation_quaternion'
        for i in range(4):
            out.append((path, i, bone, quats[:, j, i]))
    root = binding.bone_names[0]
    path = f'pose.bones["{_escape(root)}"].location'
    for i in range(3):
        out.append((path, i, root, loc[:, i]))
    return out


def _escape(name: str) -> str:
    return name.replace("\\", "\\\\").replace('"', '\\"')


def resample_timed(timestamps, root_pos, rotvecs, fps: float):
    """Poses stamped at irregular times -> poses on a regular grid at ``fps`` (from the first stamp).

    Live takes arrive at the sensor's pace with frames dropped now and then;
    the Action wants one key per scene frame.  Root positions are lerped and
    rotations slerped between the two recorded frames around each grid time.
    """
    from ..core.rotations import slerp_rotvecs

    ts = np.asarray(timestamps, dtype=np.float64)
    root_pos = np.asarray(root_pos, dtype=np.float64)
    rotvecs = np.asarray(rotvecs, dtype=np.float64)
    if len(ts) < 2:
        return root_pos.copy(), rotvecs.copy()
    order = np.argsort(ts, kind="stable")
    ts, root_pos, rotvecs = ts[order], root_pos[order], rotvecs[order]
    n = int(np.floor((ts[-1] - ts[0]) * fps + 1e-6)) + 1
    grid = ts[0] + np.arange(n) / fps
    i1 = np.clip(np.searchsorted(ts, grid, side="right"), 1, len(ts) - 1)
    i0 = i1 - 1
    span = ts[i1] - ts[i0]
    a = np.clip(np.where(span > 0, (grid - ts[i0]) / np.where(span > 0, span, 1.0), 0.0), 0.0, 1.0)
    root = root_pos[i0] * (1 - a)[:, None] + root_pos[i1] * a[:, None]
    rv = slerp_rotvecs(rotvecs[i0], rotvecs[i1], np.repeat(a[:, None], rotvecs.shape[1], axis=1))
    return root, rv
