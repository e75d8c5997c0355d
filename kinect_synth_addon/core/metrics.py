"""Evaluation metrics (method.md, "How to measure").

* ``euler_deg``: the paper's metric, mean absolute joint-angle difference per
  DOF per frame over the 87 DOFs, from canonical Euler angles (each joint's
  rotation in its CMU ASF bone axes, decomposed as the AMC dofs rx ry rz) with
  wrapped differences; ``euler_deg_major`` over the major joints only.
* ``geodesic_deg``: the angle of the relative rotation, per joint.
* ``mpjpe_cm``: joint position error after root alignment, both poses on
  the ground truth's skeleton.
* ``jitter``: mean norm of the third finite difference of joint positions
  (cm per frame^3).
"""

from __future__ import annotations

import functools

import numpy as np

from ._reference import REFERENCE_AXES
from .naming import JOINT_INDEX
from .rotations import Y_UP_TO_Z_UP, euler_to_matrix, rotvec_to_euler, rotvec_to_matrix, wrap_deg
from .skeleton import Skeleton

MAJOR_JOINTS = ("root", "lowerback", "upperback", "thorax", "lowerneck", "head",
                "lhumerus", "lradius", "rhumerus", "rradius",
                "lfemur", "ltibia", "lfoot", "rfemur", "rtibia", "rfoot")
MAJOR_INDEX = np.array([JOINT_INDEX[n] for n in MAJOR_JOINTS])



@functools.lru_cache(maxsize=1)
def to_bone() -> np.ndarray:
    """(29, 3, 3): a Z-up world-aligned rotation into the ASF bone frames, C^T A^T (of C^T A^T L A C).  Made on
    first use, not at import: it needs scipy, which the add-on must enable without (core.deps)."""
    axes = euler_to_matrix(np.asarray(REFERENCE_AXES)[:, ::-1], "ZYX")  # (29, 3, 3)
    out = np.einsum("jba,cb->jac", axes, Y_UP_TO_Z_UP)
    out.setflags(write=False)
    return out


def canonical_euler(rotvecs: np.ndarray) -> np.ndarray:
    """(T, 29, 3) rotvecs -> (T, 29, 3) Euler angles (degrees) as AMC (rx, ry, rz).

    The rotation in the bone frame, T L T^T (T a rotation), is the rotation about the axis T r, so
    the rotation vectors are turned into the bone frames and decomposed as they are (no matrices)."""
    rv = np.asarray(rotvecs, dtype=np.float64)
    zyx = rotvec_to_euler(np.einsum("jab,...jb->...ja", to_bone(), rv), "ZYX")  # M = Rz Ry Rx
    return zyx[..., ::-1]


def equivalent_euler(e: np.ndarray) -> np.ndarray:
    """The other Euler triple of the same rotations: for ``M = Rz Ry Rx``,
    (rx, ry, rz) and (rx + 180, 180 - ry, rz + 180) are one rotation."""
    e = np.asarray(e, dtype=np.float64)
    return wrap_deg(np.stack([e[..., 0] + 180.0, 180.0 - e[..., 1], e[..., 2] + 180.0], axis=-1))


def euler_error(gt_rv, out_rv) -> np.ndarray:
    """(T, 29, 3) absolute wrapped Euler differences, degrees.

    Per joint, the output's canonical triple or its equivalent (see
    :func:`equivalent_euler`), whichever is closer to the ground truth's: a
    rotation whose middle angle crosses +-90 degrees (a 1-DOF ``ry`` wrist at
    91 against 89) is a small error, not a 180-degree flip of the other two.
    """
    g = canonical_euler(gt_rv)
    o = canonical_euler(out_rv)
    d1 = np.abs(wrap_deg(o - g))
    d2 = np.abs(wrap_deg(equivalent_euler(o) - g))
    use2 = d2.sum(axis=-1) < d1.sum(axis=-1)
    return np.where(use2[..., None], d2, d1)


def geodesic_error(gt_rv, out_rv) -> np.ndarray:
    """(T, 29) rotation angle between the local rotations, degrees."""
    Rg = rotvec_to_matrix(gt_rv)
    Ro = rotvec_to_matrix(out_rv)
    tr = np.einsum("...ij,...ij->...", Rg, Ro)  # trace(Rg^T Ro)
    return np.degrees(np.arccos(np.clip((tr - 1.0) / 2.0, -1.0, 1.0)))


def root_aligned_error(skeleton: Skeleton, gt_root, gt_rv, out_root, out_rv) -> np.ndarray:
    """(T, 29) joint distances after root alignment, metres."""
    Pg = skeleton.fk(gt_root, gt_rv)
    Po = skeleton.fk(out_root, out_rv)
    return np.linalg.norm((Pg - Pg[:, :1]) - (Po - Po[:, :1]), axis=2)


def jitter(positions: np.ndarray) -> float:
    """Mean norm of the third difference of joint positions (input metres, output cm)."""
    if len(positions) < 4:
        return float("nan")
    d3 = np.diff(positions, n=3, axis=0)
    return float(np.linalg.norm(d3, axis=-1).mean() * 100.0)


def pose_metrics(skeleton: Skeleton, gt_root, gt_rv, out_root, out_rv) -> dict:
    e = euler_error(gt_rv, out_rv)
    return {
        "euler_deg": float(e.mean()),
        "euler_deg_major": float(e[:, MAJOR_INDEX].mean()),
        "geodesic_deg": float(geodesic_error(gt_rv, out_rv).mean()),
        "mpjpe_cm": float(root_aligned_error(skeleton, gt_root, gt_rv, out_root, out_rv).mean() * 100.0),
        "jitter": jitter(skeleton.fk(out_root, out_rv)),
        "jitter_gt": jitter(skeleton.fk(gt_root, gt_rv)),
    }
