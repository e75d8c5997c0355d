"""Rotation helpers (vectorised over leading axes).

Inside the engine joints are rotations, stored as rotation vectors (axis x
angle, radians).  Euler angles appear only at the edges: parsing BVH/AMC and
the paper's metric, which uses canonical Euler angles with wrapped
differences.
"""

from __future__ import annotations

import math

import numpy as np

from .deps import from_scipy

(Rotation,) = from_scipy("scipy.spatial.transform", "Rotation")  # a scipy that does not load: see core.deps

# Y-up (CMU, BVH, OpenNI) to Blender's Z-up: (x, y, z) -> (x, -z, y).
Y_UP_TO_Z_UP = np.array([[1.0, 0.0, 0.0], [0.0, 0.0, -1.0], [0.0, 1.0, 0.0]])


# skew(v) is linear in v: its 9 entries are v @ _SKEW
_SKEW = np.zeros((3, 9))
_SKEW[2, 1], _SKEW[1, 2], _SKEW[2, 3], _SKEW[0, 5], _SKEW[1, 6], _SKEW[0, 7] = -1, 1, 1, -1, -1, 1


def skew(v: np.ndarray) -> np.ndarray:
    """Cross-product matrices of vectors (..., 3) -> (..., 3, 3)."""
    v = np.asarray(v, dtype=np.float64)
    return (v @ _SKEW).reshape(v.shape[:-1] + (3, 3))


def rotvec_to_matrix(rv: np.ndarray) -> np.ndarray:
    """Rodrigues' formula, (..., 3) -> (..., 3, 3); exact near zero (scipy's, several times faster than
    numpy's small matrix products here)."""
    rv = np.asarray(rv, dtype=np.float64)
    shape = rv.shape[:-1]
    return Rotation.from_rotvec(rv.reshape(-1, 3)).as_matrix().reshape(shape + (3, 3))


def matrix_to_rotvec(R: np.ndarray) -> np.ndarray:
    """(..., 3, 3) -> (..., 3), angle in [0, pi]."""
    R = np.asarray(R, dtype=np.float64)
    shape = R.shape[:-2]
    out = Rotation.from_matrix(np.ascontiguousarray(R.reshape(-1, 3, 3))).as_rotvec()
    return out.reshape(shape + (3,))


def left_jacobian(rv: np.ndarray) -> np.ndarray:
    """SO(3) left Jacobian: d exp(r + dr) = [J(r) dr]^ exp(r), (..., 3) -> (..., 3, 3)."""
    rv = np.asarray(rv, dtype=np.float64)
    theta2 = np.einsum("...i,...i->...", rv, rv)
    theta = np.sqrt(theta2)
    small = theta2 < 1e-10
    safe = np.where(small, 1.0, theta)
    a = np.where(small, 0.5 - theta2 / 24.0, (1.0 - np.cos(safe)) / (safe * safe))
    b = np.where(small, 1.0 / 6.0 - theta2 / 120.0, (safe - np.sin(safe)) / (safe ** 3))
    K = skew(rv)
    eye = np.broadcast_to(np.eye(3), K.shape)
    return eye + a[..., None, None] * K + b[..., None, None] * (K @ K)


def inverse_left_jacobian_z(rv) -> np.ndarray:
    """``left_jacobian(rv)^-1 @ (0, 0, 1)`` for one rotation vector (angle below 2 pi), in closed form:
    J^-1 = I - K/2 + (1/t^2 - cot(t/2)/(2t)) K^2, K = [rv]x, t = |rv|."""
    x, y, z = (float(c) for c in rv)
    t2 = x * x + y * y + z * z
    if t2 < 1e-8:
        c = 1.0 / 12.0 + t2 / 720.0
    else:
        t = math.sqrt(t2)
        c = 1.0 / t2 - 1.0 / (2.0 * t * math.tan(t / 2.0))
    # K e_z = rv x e_z = (y, -x, 0); K^2 e_z = rv z - t^2 e_z
    return np.array([-0.5 * y + c * x * z, 0.5 * x + c * y * z, 1.0 + c * (z * z - t2)])


def rotvec_to_matrix_and_jacobian(rv: np.ndarray):
    """Rodrigues' matrices and the left Jacobians of rotation vectors (n, 3).

    J = I + b K + c K^2 with K^2 = r r^T - t^2 I, so J = (1 - c t^2) I + b K + c r r^T."""
    rv = np.asarray(rv, dtype=np.float64)
    theta2 = np.einsum("ji,ji->j", rv, rv)
    small = theta2 < 1e-10
    th = np.sqrt(np.where(small, 1.0, theta2))
    b = np.where(small, 0.5 - theta2 / 24.0, (1.0 - np.cos(th)) / (th * th))
    c = np.where(small, 1.0 / 6.0 - theta2 / 120.0, (th - np.sin(th)) / (th ** 3))
    J = b[:, None] * (rv @ _SKEW) + c[:, None] * (rv[:, :, None] * rv[:, None, :]).reshape(-1, 9)
    J[:, ::4] += (1.0 - c * theta2)[:, None]
    return rotvec_to_matrix(rv), J.reshape(-1, 3, 3)


def euler_to_matrix(angles_deg: np.ndarray, axes: str) -> np.ndarray:
    """Matrix product of elementary rotations in the order written.

    ``axes="ZYX"`` gives ``Rz(a0) @ Ry(a1) @ Rx(a2)``: the BVH convention for
    ``CHANNELS Zrotation Yrotation Xrotation``.  Angles in degrees, (..., n).
    """
    angles = np.asarray(angles_deg, dtype=np.float64)
    shape = angles.shape[:-1]
    if len(axes) == 0:
        return np.broadcast_to(np.eye(3), shape + (3, 3)).copy()
    rot = Rotation.from_euler(axes.upper(), angles.reshape(-1, len(axes)), degrees=True)
    return rot.as_matrix().reshape(shape + (3, 3))


def matrix_to_euler(R: np.ndarray, axes: str) -> np.ndarray:
    """Canonical Euler angles (degrees) of ``R = R_a0 @ R_a1 @ R_a2``.

    Canonical: first and last angle in (-180, 180], the middle in [-90, 90].
    """
    R = np.asarray(R, dtype=np.float64)
    shape = R.shape[:-2]
    import warnings

    with warnings.catch_warnings():
        warnings.simplefilter("ignore")  # gimbal lock warnings: the result is still a valid decomposition
        e = Rotation.from_matrix(np.ascontiguousarray(R.reshape(-1, 3, 3))).as_euler(axes.upper(), degrees=True)
    return e.reshape(shape + (3,))


def rotvec_to_euler(rv: np.ndarray, axes: str) -> np.ndarray:
    """Canonical Euler angles (degrees, as :func:`matrix_to_euler`) of rotation vectors (..., 3)."""
    rv = np.asarray(rv, dtype=np.float64)
    import warnings

    with warnings.catch_warnings():
        warnings.simplefilter("ignore")  # gimbal lock warnings: the result is still a valid decomposition
        e = Rotation.from_rotvec(rv.reshape(-1, 3)).as_euler(axes.upper(), degrees=True)
    return e.reshape(rv.shape)


def wrap_deg(a: np.ndarray) -> np.ndarray:
    """Wrap angles to (-180, 180]."""
    return 180.0 - np.mod(180.0 - np.asarray(a, dtype=np.float64), 360.0)


def matrix_to_quat(R: np.ndarray) -> np.ndarray:
    """(..., 3, 3) -> (..., 4) as (w, x, y, z), w >= 0."""
    R = np.asarray(R, dtype=np.float64)
    shape = R.shape[:-2]
    q = Rotation.from_matrix(np.ascontiguousarray(R.reshape(-1, 3, 3))).as_quat()  # x y z w
    q = np.concatenate([q[:, 3:], q[:, :3]], axis=1)
    q *= np.where(q[:, :1] < 0, -1.0, 1.0)
    return q.reshape(shape + (4,))


def quat_to_matrix(q: np.ndarray) -> np.ndarray:
    """(..., 4) as (w, x, y, z) -> (..., 3, 3)."""
    q = np.asarray(q, dtype=np.float64)
    shape = q.shape[:-1]
    flat = q.reshape(-1, 4)
    return Rotation.from_quat(np.concatenate([flat[:, 1:], flat[:, :1]], axis=1)).as_matrix().reshape(shape + (3, 3))


def rotvec_to_quat(rv: np.ndarray) -> np.ndarray:
    rv = np.asarray(rv, dtype=np.float64)
    shape = rv.shape[:-1]
    q = Rotation.from_rotvec(rv.reshape(-1, 3)).as_quat()
    return np.concatenate([q[:, 3:], q[:, :3]], axis=1).reshape(shape + (4,))


def quat_to_rotvec(q: np.ndarray) -> np.ndarray:
    q = np.asarray(q, dtype=np.float64)
    shape = q.shape[:-1]
    flat = q.reshape(-1, 4)
    return Rotation.from_quat(np.concatenate([flat[:, 1:], flat[:, :1]], axis=1)).as_rotvec().reshape(shape + (3,))


def continuous_quats(q: np.ndarray, axis: int = 0) -> np.ndarray:
    """Flip signs along ``axis`` (time) so consecutive quaternions agree (for F-curves)."""
    q = np.array(q, dtype=np.float64, copy=True)
    q = np.moveaxis(q, axis, 0)
    for t in range(1, q.shape[0]):
        d = np.einsum("...i,...i->...", q[t], q[t - 1])
        q[t] *= np.where(d < 0, -1.0, 1.0)[..., None]
    return np.moveaxis(q, 0, axis)


def yaw_matrix(yaw: np.ndarray) -> np.ndarray:
    """Rotations about +Z by ``yaw`` radians, (...) -> (..., 3, 3)."""
    yaw = np.asarray(yaw, dtype=np.float64)
    c, s = np.cos(yaw), np.sin(yaw)
    out = np.zeros(yaw.shape + (3, 3))
    out[..., 0, 0] = c
    out[..., 0, 1] = -s
    out[..., 1, 0] = s
    out[..., 1, 1] = c
    out[..., 2, 2] = 1.0
    return out


def heading_of(R: np.ndarray, forward=(0.0, -1.0, 0.0)) -> np.ndarray:
    """Heading (yaw about +Z, radians) of rotations (..., 3, 3): the angle of R @ forward
    projected on the ground plane, measured from ``forward``."""
    f = np.asarray(R, dtype=np.float64) @ np.asarray(forward, dtype=np.float64)
    f0 = np.asarray(forward, dtype=np.float64)
    base = np.arctan2(f0[1], f0[0])
    return wrap_rad(np.arctan2(f[..., 1], f[..., 0]) - base)


def wrap_rad(a):
    return np.mod(np.asarray(a, dtype=np.float64) + np.pi, 2 * np.pi) - np.pi


def slerp_rotvecs(rv0: np.ndarray, rv1: np.ndarray, t: np.ndarray) -> np.ndarray:
    """Spherical interpolation between rotation vectors, elementwise over leading axes."""
    q0 = rotvec_to_quat(rv0)
    q1 = rotvec_to_quat(rv1)
    d = np.einsum("...i,...i->...", q0, q1)
    q1 = q1 * np.where(d < 0, -1.0, 1.0)[..., None]
    d = np.abs(d).clip(-1.0, 1.0)
    t = np.asarray(t, dtype=np.float64)[..., None]
    omega = np.arccos(d)[..., None]
    so = np.sin(omega)
    small = so < 1e-6
    w0 = np.where(small, 1.0 - t, np.sin((1.0 - t) * omega) / np.where(small, 1.0, so))
    w1 = np.where(small, t, np.sin(t * omega) / np.where(small, 1.0, so))
    q = w0 * q0 + w1 * q1
    q /= np.linalg.norm(q, axis=-1, keepdims=True)
    return quat_to_rotvec(q)
