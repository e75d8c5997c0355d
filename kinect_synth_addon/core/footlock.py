"""Foot contact cleanup: plant detection and a foot lock (pure numpy).

Plants: a foot is planted on frames where its toe is near the clip's floor
and both its ankle and toe move slowly; runs shorter than ``min_frames`` are
dropped and gaps shorter than that are closed.

Lock: during a plant the ankle is pinned at its mean planted position
(horizontal; its height too), with the pin faded in and out over
``blend_frames`` around the plant; the leg reaches the pinned ankle with an
analytic two-bone IK on the femur and tibia that keeps the knee in its bend
plane, and the foot keeps its global orientation so the toes stay down.  The
raw take is never changed: :func:`foot_lock` returns a new Motion beside it.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from .errors import KinectSynthError
from .naming import JOINT_INDEX, PARENTS
from .rotations import matrix_to_rotvec, rotvec_to_matrix

LEGS = {"left": ("lfemur", "ltibia", "lfoot", "ltoes"), "right": ("rfemur", "rtibia", "rfoot", "rtoes")}


@dataclass
class FootLockReport:
    plants: dict  # side -> (T,) bool
    sliding_before: float  # mean ankle ground-plane speed during plants, m/s
    sliding_after: float
    max_moved_elsewhere: float  # largest ankle displacement (m) on frames outside plants and their blends
    max_moved: float  # largest ankle displacement anywhere (m)

    @property
    def reduction(self) -> float:
        return self.sliding_before / max(self.sliding_after, 1e-9)


def _runs(mask):
    """(start, stop) of the True runs of a 1-D bool array."""
    m = np.concatenate([[False], mask, [False]])
    d = np.diff(m.astype(np.int8))
    return list(zip(np.flatnonzero(d == 1), np.flatnonzero(d == -1)))


def _clean(mask, min_frames):
    mask = mask.copy()
    for a, b in _runs(~mask):  # close short gaps between plants
        if a > 0 and b < len(mask) and b - a < min_frames:
            mask[a:b] = True
    for a, b in _runs(mask):
        if b - a < min_frames:
            mask[a:b] = False
    return mask


def detect_plants(motion, height_margin: float = 0.05, speed: float = 0.25, min_frames: int | None = None):
    """side -> (T,) bool foot plants: toe within ``height_margin`` m of the clip's lowest toe height,
    ankle and toe slower than ``speed`` m/s."""
    P = motion.positions()
    fps = float(motion.fps)
    if min_frames is None:
        min_frames = max(2, int(round(0.1 * fps)))
    toes = P[:, [JOINT_INDEX[LEGS[s][3]] for s in LEGS]]
    floor = np.percentile(toes[..., 2], 2)
    out = {}
    for side, (_, _, foot, toe) in LEGS.items():
        a, t = P[:, JOINT_INDEX[foot]], P[:, JOINT_INDEX[toe]]
        va = np.linalg.norm(np.gradient(a, axis=0), axis=1) * fps
        vt = np.linalg.norm(np.gradient(t, axis=0), axis=1) * fps
        low = t[:, 2] < floor + height_margin
        out[side] = _clean(low & (va < speed) & (vt < speed), min_frames)
    return out


def _rot(axis, angle):
    n = np.linalg.norm(axis, axis=-1, keepdims=True)
    axis = np.where(n > 1e-12, axis / np.where(n > 1e-12, n, 1.0), 0.0)
    return rotvec_to_matrix(axis * angle[..., None])


def _angle(u, v):
    nu = np.linalg.norm(u, axis=-1)
    nv = np.linalg.norm(v, axis=-1)
    return np.arccos(np.clip(np.einsum("...i,...i", u, v) / np.maximum(nu * nv, 1e-12), -1.0, 1.0))


def two_bone_ik(a, b, c, t, Ga, Gb):
    """New global rotations of the upper and lower bone so the chain a-b-c reaches t (orangeduck's analytic IK)."""
    lab = np.linalg.norm(b - a, axis=-1)
    lcb = np.linalg.norm(b - c, axis=-1)
    eps = 1e-4
    lat = np.clip(np.linalg.norm(t - a, axis=-1), eps + np.abs(lab - lcb), lab + lcb - eps)
    ac_ab_0 = _angle(c - a, b - a)
    ba_bc_0 = _angle(a - b, c - b)
    ac_at_0 = _angle(c - a, t - a)
    ac_ab_1 = np.arccos(np.clip((lcb ** 2 - lab ** 2 - lat ** 2) / (-2 * lab * lat), -1, 1))
    ba_bc_1 = np.arccos(np.clip((lat ** 2 - lab ** 2 - lcb ** 2) / (-2 * lab * lcb), -1, 1))
    axis0 = np.cross(c - a, b - a)
    axis1 = np.cross(c - a, t - a)
    R0 = _rot(axis0, ac_ab_1 - ac_ab_0)
    R1 = _rot(axis0, ba_bc_1 - ba_bc_0)
    R2 = _rot(axis1, ac_at_0)
    Ga2 = R2 @ R0 @ Ga
    Gb2 = R2 @ R0 @ R1 @ Gb
    return Ga2, Gb2


def foot_lock(motion, plants: dict | None = None, blend_frames: int | None = None, name_suffix: str = "_footlock"):
    """A copy of ``motion`` with planted feet pinned (and the report of what changed)."""
    if len(motion) < 3:
        raise KinectSynthError("foot lock needs a take of at least 3 frames")
    plants = plants if plants is not None else detect_plants(motion)
    fps = float(motion.fps)
    if blend_frames is None:
        blend_frames = max(2, int(round(0.15 * fps)))
    skel = motion.skeleton
    P, G = skel.fk(motion.root_pos, motion.rotvecs, return_rotations=True)
    T = len(motion)
    R = rotvec_to_matrix(motion.rotvecs)
    near_by = {}
    targets = {}
    for side, (hip, knee, foot, _) in LEGS.items():
        mask = plants[side]
        a = P[:, JOINT_INDEX[foot]]
        tgt = a.copy()
        w = np.zeros(T)
        off = np.zeros((T, 3))
        near = np.zeros(T, dtype=bool)
        near_by[side] = near
        for s, e in _runs(mask):
            pin = a[s:e].mean(axis=0)
            off[s:e] = pin - a[s:e]
            w[s:e] = 1.0
            # fade the pin in/out: the offset at the plant's ends decays over the blend window
            for k in range(1, blend_frames + 1):
                f = 1.0 - k / (blend_frames + 1)
                f = f * f * (3 - 2 * f)  # smoothstep
                if s - k >= 0 and w[s - k] < f:
                    w[s - k] = f
                    off[s - k] = pin - a[s]
                    near[s - k] = True
                if e - 1 + k < T and w[e - 1 + k] < f:
                    w[e - 1 + k] = f
                    off[e - 1 + k] = pin - a[e - 1]
                    near[e - 1 + k] = True
            near[s:e] = True
        tgt = a + w[:, None] * off
        targets[side] = tgt
        h, kn, ft = JOINT_INDEX[hip], JOINT_INDEX[knee], JOINT_INDEX[foot]
        Ga2, Gb2 = two_bone_ik(P[:, h], P[:, kn], P[:, ft], tgt, G[:, h], G[:, kn])
        moved = w > 0
        Gp = G[:, PARENTS[h]]
        Rh = np.swapaxes(Gp, -1, -2) @ Ga2
        Rk = np.swapaxes(Ga2, -1, -2) @ Gb2
        Rf = np.swapaxes(Gb2, -1, -2) @ G[:, ft]  # the foot keeps its global orientation
        R[moved, h] = Rh[moved]
        R[moved, kn] = Rk[moved]
        R[moved, ft] = Rf[moved]
    from .motion import Motion

    out = Motion(skel, motion.fps, motion.root_pos.copy(), matrix_to_rotvec(R), (motion.name or "take") + name_suffix,
                 motion.source, dict(motion.meta, foot_lock=True))
    P2 = out.positions()
    before, after, elsewhere, anywhere = [], [], 0.0, 0.0
    for side, (_, _, foot, _) in LEGS.items():
        j = JOINT_INDEX[foot]
        mask = plants[side]
        v1 = np.linalg.norm(np.diff(P[:, j, :2], axis=0), axis=1) * fps
        v2 = np.linalg.norm(np.diff(P2[:, j, :2], axis=0), axis=1) * fps
        inner = mask[1:] & mask[:-1]
        if inner.any():
            before.append(v1[inner])
            after.append(v2[inner])
        d = np.linalg.norm(P2[:, j] - P[:, j], axis=1)
        anywhere = max(anywhere, float(d.max()))
        far = ~near_by[side]
        if far.any():
            elsewhere = max(elsewhere, float(d[far].max()))
    sb = float(np.mean(np.concatenate(before))) if before else 0.0
    sa = float(np.mean(np.concatenate(after))) if after else 0.0
    return out, FootLockReport(plants, sb, sa, elsewhere, anywhere)


def sliding_speed(motion, plants: dict) -> float:
    """Mean ankle ground-plane speed (m/s) during plants."""
    P = motion.positions()
    v = []
    for side, (_, _, foot, _) in LEGS.items():
        m = plants[side]
        inner = m[1:] & m[:-1]
        d = np.linalg.norm(np.diff(P[:, JOINT_INDEX[foot], :2], axis=0), axis=1) * motion.fps
        v.append(d[inner])
    v = np.concatenate(v)
    return float(v.mean()) if len(v) else 0.0
