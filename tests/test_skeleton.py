"""The 87-DOF skeleton and its forward kinematics (kinect_synth_addon/core/skeleton.py)."""

import numpy as np
import pytest

from kinect_synth_addon.core.errors import KinectSynthError
from kinect_synth_addon.core.naming import JOINT_INDEX, JOINTS, KINECT_ON_SKELETON, KINECT_V1_JOINTS, PARENTS
from kinect_synth_addon.core.rotations import rotvec_to_matrix
from kinect_synth_addon.core.skeleton import (N_DOF, N_JOINTS, SCALE_GROUPS, Skeleton, default_skeleton,
                                              mean_skeleton)
from tests.conftest import require_data

RNG = np.random.default_rng(2)
J = JOINT_INDEX


def reference_fk(skel, root, rv):
    """A plain recursive FK, one pose: G_j = G_parent R_j, p_j = p_parent + G_parent offset_j."""
    G = [None] * N_JOINTS
    P = np.zeros((N_JOINTS, 3))

    def visit(j):
        R = rotvec_to_matrix(rv[j])
        par = PARENTS[j]
        if par < 0:
            G[j], P[j] = R, root
        else:
            G[j] = G[par] @ R
            P[j] = P[par] + G[par] @ skel.offsets[j]
        for c in range(N_JOINTS):
            if PARENTS[c] == j:
                visit(c)

    visit(0)
    return P, np.array(G)


def test_topology_and_sizes():
    assert N_JOINTS == 29 and N_DOF == 87
    assert all(PARENTS[j] < j for j in range(1, N_JOINTS)) and PARENTS[0] == -1
    assert sorted(n for g in SCALE_GROUPS.values() for n in g) == sorted(JOINTS[1:])


def test_default_skeleton_conventions():
    sk = default_skeleton()
    rest = sk.rest_positions()
    assert 1.5 < sk.height() < 1.8 and 0.8 < sk.leg_length() < 1.0
    assert rest[J["head"], 2] > 0.4 and rest[J["lfoot"], 2] < -0.7  # z up
    assert rest[J["lfemur"], 0] > 0 > rest[J["rfemur"], 0]  # left is +X
    assert rest[J["lhumerus"], 0] > 0.15 > -0.15 > rest[J["rhumerus"], 0]
    assert sk.bone_vectors[J["ltoes"], 1] < -0.05 and sk.bone_vectors[J["rtoes"], 1] < -0.05  # faces -Y
    # the same as loading CMU 35's own ASF
    asf = require_data("mocap", "cmu", "asfamc", "35.asf")
    from kinect_synth_addon.core.asfamc import load_asf

    mine = load_asf(asf)
    np.testing.assert_allclose(sk.offsets, mine.offsets, atol=1e-6)
    np.testing.assert_allclose(sk.bone_vectors, mine.bone_vectors, atol=1e-6)


def test_fk_rest_pose_is_rest_positions_plus_root():
    sk = default_skeleton()
    root = np.array([[1.0, 2.0, 0.9], [0, 0, 0]])
    P = sk.fk(root, np.zeros((2, 29, 3)))
    np.testing.assert_allclose(P - root[:, None], np.broadcast_to(sk.rest_positions(), P.shape), atol=1e-15)


def test_fk_against_a_plain_recursive_implementation():
    sk = default_skeleton()
    T = 20
    root = RNG.normal(size=(T, 3))
    rv = RNG.normal(scale=0.8, size=(T, 29, 3))
    P, G = sk.fk(root, rv, return_rotations=True)
    for t in range(T):
        p, g = reference_fk(sk, root[t], rv[t])
        np.testing.assert_allclose(P[t], p, atol=1e-12)
        np.testing.assert_allclose(G[t], g, atol=1e-12)
    # bones keep their lengths
    for j in range(1, 29):
        d = np.linalg.norm(P[:, j] - P[:, PARENTS[j]], axis=1)
        np.testing.assert_allclose(d, np.linalg.norm(sk.offsets[j]), atol=1e-12)
    # one pose without the time axis
    p1, g1 = sk.fk(root[3], rv[3], return_rotations=True)
    np.testing.assert_allclose(p1, P[3]) and np.testing.assert_allclose(g1, G[3])


def test_fk_known_positions_by_hand():
    # a toy skeleton: a hip 0.1 to the left, a 0.4 thigh straight down, a 0.5 shin
    off = np.zeros((29, 3))
    off[J["lfemur"]] = [0.1, 0, 0]
    off[J["ltibia"]] = [0, 0, -0.4]
    off[J["lfoot"]] = [0, 0, -0.5]
    sk = Skeleton(off, np.zeros((29, 3)))
    rv = np.zeros((29, 3))
    rv[0] = [0, 0, np.pi / 2]  # turn to face +X: the left hip goes from +X to +Y
    rv[J["lfemur"]] = [np.pi / 2, 0, 0]  # thigh about +X (rest frame): down -> +Y... within the turned root
    P = sk.fk(np.array([0, 0, 1.0]), rv)
    np.testing.assert_allclose(P[J["lfemur"]], [0, 0.1, 1.0], atol=1e-12)
    # Rx(90) (0, 0, -0.4) = (0, 0.4, 0); then the root's Rz(90): (0, 0.4, 0) -> (-0.4, 0, 0)
    np.testing.assert_allclose(P[J["ltibia"]], [-0.4, 0.1, 1.0], atol=1e-12)
    np.testing.assert_allclose(P[J["lfoot"]], [-0.9, 0.1, 1.0], atol=1e-12)


def test_points_sensor_points_and_errors():
    sk = default_skeleton()
    root = np.zeros((3, 3))
    rv = RNG.normal(scale=0.5, size=(3, 29, 3))
    P, G = sk.fk(root, rv, return_rotations=True)
    pts = sk.sensor_points(root, rv, KINECT_V1_JOINTS)
    assert pts.shape == (3, 20, 3)
    for k, name in enumerate(KINECT_V1_JOINTS):
        j, t = KINECT_ON_SKELETON[name]
        want = P[:, J[j]] + t * np.einsum("tab,b->ta", G[:, J[j]], sk.bone_vectors[J[j]])
        np.testing.assert_allclose(pts[:, k], want, atol=1e-12)
    # the Head point is half way up the head bone, above the neck at rest
    rest_head = sk.sensor_points(np.zeros(3)[None], np.zeros((1, 29, 3)), ["Head"])[0, 0]
    assert rest_head[2] > sk.rest_positions()[J["head"], 2] + 0.03
    with pytest.raises(KinectSynthError, match="unknown sensor joint 'Nose'"):
        sk.sensor_points(root, rv, ["Head", "Nose"])


def test_scaled_and_serialisation():
    sk = default_skeleton()
    big = sk.scaled(1.1)
    np.testing.assert_allclose(big.offsets, sk.offsets * 1.1)
    assert big.height() == pytest.approx(sk.height() * 1.1)
    legs = sk.scaled({"thigh": 1.2, "shin": 0.9})
    np.testing.assert_allclose(legs.offsets[J["ltibia"]], sk.offsets[J["ltibia"]] * 1.2)
    np.testing.assert_allclose(legs.offsets[J["lfoot"]], sk.offsets[J["lfoot"]] * 0.9)
    np.testing.assert_allclose(legs.offsets[J["lradius"]], sk.offsets[J["lradius"]])
    # non-leaf bones still end at their child joint
    np.testing.assert_allclose(legs.bone_vectors[J["lfemur"]], legs.offsets[J["ltibia"]])
    np.testing.assert_allclose(legs.bone_vectors[J["ltibia"]], legs.offsets[J["lfoot"]])
    d = Skeleton.from_dict(sk.to_dict())
    np.testing.assert_array_equal(d.offsets, sk.offsets) and np.testing.assert_array_equal(d.bone_vectors,
                                                                                             sk.bone_vectors)
    assert d.name == sk.name
    m = mean_skeleton([sk, big])
    np.testing.assert_allclose(m.offsets, sk.offsets * 1.05)
