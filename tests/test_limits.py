import numpy as np
import pytest

from kinect_synth_addon.core.limits import JointLimits
from kinect_synth_addon.core.metrics import to_bone
from kinect_synth_addon.core.metrics import canonical_euler
from kinect_synth_addon.core.naming import JOINT_INDEX
from kinect_synth_addon.core.rotations import euler_to_matrix, matrix_to_rotvec

from engine_data import small_db


@pytest.fixture(scope="module")
def db(tmp_path_factory):
    return small_db(tmp_path_factory.mktemp("db"))


def test_database_poses_are_within_their_limits(db):
    lim = JointLimits(db.rotvecs, sample=10**9)
    for r in db.rotvecs[::7][:200].astype(np.float64):
        out, changed = lim.clamp(r)
        assert not changed.any() and np.array_equal(out, r)


def test_an_impossible_twist_is_clamped(db):
    lim = JointLimits(db.rotvecs)
    r = db.rotvecs[100].astype(np.float64).copy()
    e_before = canonical_euler(r[None])[0]
    # twist the left knee 40 degrees about its own axis: the CMU tibia has one DOF (rx) only
    j = JOINT_INDEX["ltibia"]
    e = e_before[j].copy()
    e[1] += 40.0
    T = to_bone()[j]
    r[j] = matrix_to_rotvec(T.T @ euler_to_matrix(e[::-1][None], "ZYX")[0] @ T)
    out, changed = lim.clamp(r)
    assert changed[j] and changed.sum() == 1
    after = canonical_euler(out[None])[0]
    assert lim.lo[j, 1] - 1e-6 <= after[j, 1] <= lim.hi[j, 1] + 1e-6
    assert abs(after[j, 0] - e_before[j, 0]) < 1e-6  # the knee's bend is kept
    assert not lim.excess(after)[1:].any()
