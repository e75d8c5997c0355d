"""Camera space -> Blender frame: the map is a proper rotation and puts real performers where signal.py says."""

import numpy as np
import pytest

from kinect_synth_addon.core.errors import KinectSynthError
from kinect_synth_addon.core.naming import KINECT_V1_JOINTS
from kinect_synth_addon.sources.camera_space import camera_to_blender, camera_to_blender_matrix, swap_left_right
from kinect_synth_addon.sources.utkinect import load_utkinect


def test_kinect_sdk_map_is_a_proper_rotation():
    m = camera_to_blender_matrix("sensor_left")
    assert np.allclose(m @ m.T, np.eye(3))
    assert np.isclose(np.linalg.det(m), 1.0)
    # camera z (away from the sensor) -> +Y, camera y (up) -> +Z, camera x (sensor's left) -> -X
    assert np.allclose(m @ [0, 0, 1], [0, 1, 0])
    assert np.allclose(m @ [0, 1, 0], [0, 0, 1])
    assert np.allclose(m @ [1, 0, 0], [-1, 0, 0])


def test_mirror_is_improper_and_tilt_stays_proper():
    assert np.isclose(np.linalg.det(camera_to_blender_matrix("sensor_left", mirror=True)), -1.0)
    m = camera_to_blender_matrix("sensor_left", tilt=np.radians(15))
    assert np.isclose(np.linalg.det(m), 1.0)
    # a sensor pitched down by 15 degrees looks below the horizon
    fwd = m @ [0, 0, 1]
    assert fwd[2] < 0 and np.isclose(np.degrees(np.arcsin(-fwd[2])), 15)


def test_units_and_nan():
    p = np.array([[1000.0, 2000.0, 3000.0], [np.nan, np.nan, np.nan]])
    out = camera_to_blender(p, units="mm")
    assert np.allclose(out[0], [-1.0, 3.0, 2.0])
    assert np.isnan(out[1]).all()
    with pytest.raises(KinectSynthError):
        camera_to_blender(p, units="feet")
    with pytest.raises(KinectSynthError):
        camera_to_blender_matrix("sensor_up")


def test_mirror_flips_real_performer_and_swap_restores_label_order(data_root):
    path = data_root / "kinect" / "utkinect" / "joints_s01_e01.txt"
    seq = load_utkinect(path)
    mir = load_utkinect(path, mirror=True)
    j = KINECT_V1_JOINTS.index
    d = seq.positions[:, j("ShoulderLeft"), 0] - seq.positions[:, j("ShoulderRight"), 0]
    dm = mir.positions[:, j("ShoulderLeft"), 0] - mir.positions[:, j("ShoulderRight"), 0]
    assert np.median(d) > 0.1 and np.median(dm) < -0.1
    p, c = swap_left_right(mir.positions, mir.confidence, KINECT_V1_JOINTS)
    ds = p[:, j("ShoulderLeft"), 0] - p[:, j("ShoulderRight"), 0]
    assert np.median(ds) > 0.1  # a mirror-image performer, labelled as a mirror would show them
    assert np.allclose(p[:, j("Head")], mir.positions[:, j("Head")])
