"""Rotation helpers (kinect_synth_addon/core/rotations.py): round trips, conventions, Jacobian, slerp."""

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from kinect_synth_addon.core import rotations as r

RNG = np.random.default_rng(11)


def random_rotvecs(n, max_angle=np.pi):
    axis = RNG.normal(size=(n, 3))
    axis /= np.linalg.norm(axis, axis=1, keepdims=True)
    return axis * RNG.uniform(0, max_angle, (n, 1))


def test_rotvec_matrix_round_trip_and_rodrigues():
    rv = np.concatenate([random_rotvecs(500), random_rotvecs(50, 1e-7), np.zeros((1, 3)),
                         random_rotvecs(20, np.pi) * 0 + [[0, 0, np.pi - 1e-9]]])
    R = r.rotvec_to_matrix(rv)
    np.testing.assert_allclose(R, Rotation.from_rotvec(rv).as_matrix(), atol=1e-12)
    np.testing.assert_allclose(R @ np.swapaxes(R, -1, -2), np.broadcast_to(np.eye(3), R.shape), atol=1e-12)
    np.testing.assert_allclose(np.linalg.det(R), 1.0, atol=1e-12)
    back = r.matrix_to_rotvec(R)
    assert np.linalg.norm(back, axis=1).max() <= np.pi + 1e-12
    np.testing.assert_allclose(r.rotvec_to_matrix(back), R, atol=1e-9)
    np.testing.assert_allclose(back[:500], rv[:500], atol=1e-7)  # angles < pi: the same vector
    # leading axes are kept
    assert r.rotvec_to_matrix(np.zeros((2, 4, 3))).shape == (2, 4, 3, 3)
    assert r.matrix_to_rotvec(np.broadcast_to(np.eye(3), (2, 4, 3, 3))).shape == (2, 4, 3)


def test_a_quarter_turn_about_z_takes_x_to_y():
    R = r.rotvec_to_matrix([0, 0, np.pi / 2])
    np.testing.assert_allclose(R @ [1, 0, 0], [0, 1, 0], atol=1e-15)


def test_quaternion_round_trips():
    rv = random_rotvecs(300)
    q = r.rotvec_to_quat(rv)
    np.testing.assert_allclose(np.linalg.norm(q, axis=1), 1.0, atol=1e-12)
    np.testing.assert_allclose(r.quat_to_rotvec(q), rv, atol=1e-9)
    R = r.rotvec_to_matrix(rv)
    qm = r.matrix_to_quat(R)
    assert np.all(qm[:, 0] >= 0)  # w >= 0
    np.testing.assert_allclose(np.abs(np.sum(qm * q, axis=1)), 1.0, atol=1e-9)  # same rotation up to sign
    np.testing.assert_allclose(r.quat_to_matrix(qm), R, atol=1e-12)
    np.testing.assert_allclose(r.quat_to_matrix(-qm), R, atol=1e-12)
    # (w, x, y, z) order: a half turn about x is (0, 1, 0, 0)
    np.testing.assert_allclose(r.rotvec_to_quat([np.pi, 0, 0]), [0, 1, 0, 0], atol=1e-12)


def test_euler_convention_is_the_product_in_written_order():
    a = np.array([30.0, -50.0, 70.0])
    Rz, Ry, Rx = (Rotation.from_euler(ax, d, degrees=True).as_matrix() for ax, d in zip("zyx", a))
    np.testing.assert_allclose(r.euler_to_matrix(a, "ZYX"), Rz @ Ry @ Rx, atol=1e-12)
    np.testing.assert_allclose(r.euler_to_matrix(a[::-1], "XYZ"), Rx @ Ry @ Rz, atol=1e-12)
    np.testing.assert_allclose(r.matrix_to_euler(Rz @ Ry @ Rx, "ZYX"), a, atol=1e-9)
    np.testing.assert_allclose(r.euler_to_matrix(np.zeros((4, 0)), ""), np.broadcast_to(np.eye(3), (4, 3, 3)))


def test_canonical_euler_ranges_and_equivalence():
    e = RNG.uniform(-1000, 1000, (400, 3))
    R = r.euler_to_matrix(e, "ZYX")
    c = r.matrix_to_euler(R, "ZYX")
    assert c[:, [0, 2]].max() <= 180 and c[:, [0, 2]].min() >= -180 and np.abs(c[:, 1]).max() <= 90
    np.testing.assert_allclose(r.euler_to_matrix(c, "ZYX"), R, atol=1e-9)
    # gimbal lock (middle 90) still decomposes to the same rotation, without warnings escaping
    R90 = r.euler_to_matrix(np.array([[20.0, 90.0, 35.0]]), "ZYX")
    np.testing.assert_allclose(r.euler_to_matrix(r.matrix_to_euler(R90, "ZYX"), "ZYX"), R90, atol=1e-9)


def test_wrap():
    np.testing.assert_allclose(r.wrap_deg([0, 180, -180, 190, -190, 540, 1267.22, -888.834]),
                               [0, 180, 180, -170, 170, 180, -172.78, 191.166 - 360], atol=1e-9)
    assert r.wrap_rad(np.pi + 0.1) == pytest.approx(-np.pi + 0.1)


def test_left_jacobian_by_finite_differences():
    for rv in np.concatenate([random_rotvecs(20, 3.0), random_rotvecs(3, 1e-6), np.zeros((1, 3))]):
        J = r.left_jacobian(rv)
        R0 = r.rotvec_to_matrix(rv)
        h = 1e-6
        for k in range(3):
            d = np.zeros(3)
            d[k] = h
            # exp(r + dr) exp(r)^T = exp([J dr]^) to first order
            dR = (r.rotvec_to_matrix(rv + d) @ R0.T - r.rotvec_to_matrix(rv - d) @ R0.T) / (2 * h)
            w = np.array([dR[2, 1], dR[0, 2], dR[1, 0]])
            np.testing.assert_allclose(w, J[:, k], atol=1e-6)
    assert r.left_jacobian(np.zeros((5, 2, 3))).shape == (5, 2, 3, 3)


def test_skew():
    a, b = RNG.normal(size=(2, 3))
    np.testing.assert_allclose(r.skew(a) @ b, np.cross(a, b), atol=1e-15)


def test_slerp():
    a, b = random_rotvecs(50, 3.0), random_rotvecs(50, 3.0)
    np.testing.assert_allclose(r.rotvec_to_matrix(r.slerp_rotvecs(a, b, np.zeros(50))), r.rotvec_to_matrix(a),
                               atol=1e-9)
    np.testing.assert_allclose(r.rotvec_to_matrix(r.slerp_rotvecs(a, b, np.ones(50))), r.rotvec_to_matrix(b),
                               atol=1e-9)
    # the midpoint is half way along the geodesic: equal angles to both ends, their sum the whole
    m = r.slerp_rotvecs(a, b, np.full(50, 0.5))
    ang = lambda x, y: Rotation.from_rotvec(x).inv() * Rotation.from_rotvec(y)  # noqa: E731
    d_am, d_mb, d_ab = ang(a, m).magnitude(), ang(m, b).magnitude(), ang(a, b).magnitude()
    np.testing.assert_allclose(d_am, d_mb, atol=1e-9)
    np.testing.assert_allclose(d_am + d_mb, d_ab, atol=1e-9)
    # shortest way round: two rotations 20 degrees apart across the +-pi boundary
    x = np.array([[np.pi - 0.1745, 0, 0]])
    y = np.array([[-(np.pi - 0.1745), 0, 0]])
    mid = r.slerp_rotvecs(x, y, np.array([0.5]))
    np.testing.assert_allclose(Rotation.from_rotvec(mid).magnitude(), np.pi, atol=1e-9)
    # identical ends (no division by ~0)
    np.testing.assert_allclose(r.slerp_rotvecs(a, a, np.full(50, 0.3)), a, atol=1e-9)


def test_continuous_quats():
    rv = np.cumsum(np.full((200, 3), 0.05), axis=0)  # a steady spin past 180 degrees
    q = r.matrix_to_quat(r.rotvec_to_matrix(rv))  # w >= 0: jumps sign
    assert np.min(np.sum(q[1:] * q[:-1], axis=1)) < 0
    c = r.continuous_quats(q)
    assert np.min(np.sum(c[1:] * c[:-1], axis=1)) > 0.99
    np.testing.assert_allclose(np.abs(c), np.abs(q))
    np.testing.assert_allclose(r.quat_to_matrix(c), r.quat_to_matrix(q), atol=1e-12)
    # along another axis: (joints, time, 4)
    c2 = r.continuous_quats(np.stack([q, q]), axis=1)
    np.testing.assert_allclose(c2[1], c)


def test_yaw_and_heading():
    yaw = RNG.uniform(-3, 3, 20)
    Y = r.yaw_matrix(yaw)
    np.testing.assert_allclose(Y, r.rotvec_to_matrix(np.stack([0 * yaw, 0 * yaw, yaw], 1)), atol=1e-12)
    np.testing.assert_allclose(r.heading_of(Y), yaw, atol=1e-12)
    # a pitch does not change the heading
    P = r.rotvec_to_matrix([0.4, 0, 0])
    np.testing.assert_allclose(r.heading_of(Y @ P), yaw, atol=1e-12)
