"""Motion clips (kinect_synth_addon/core/motion.py): resampling, slicing, loading dispatch."""

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from kinect_synth_addon.core.errors import MotionFileError
from kinect_synth_addon.core.motion import Motion, load_motion, read_text_file
from tests.conftest import require_data


@pytest.fixture(scope="module")
def clip():
    return load_motion(require_data("mocap", "cmu", "asfamc", "35_01.amc"))


def test_resample_120_to_30_picks_every_4th_frame(clip):
    assert clip.fps == 120.0
    m = clip.resampled(30)
    assert m.fps == 30 and len(m) == (len(clip) - 1) // 4 + 1
    np.testing.assert_array_equal(m.rotvecs, clip.rotvecs[::4])
    np.testing.assert_array_equal(m.root_pos, clip.root_pos[::4])
    assert m.duration == pytest.approx(clip.duration, abs=4 / 120)
    assert clip.resampled(120) is clip


def test_resample_non_integer_ratio_interpolates(clip):
    m = clip.resampled(80)  # every 1.5 frames: odd output frames fall half way between two
    assert len(m) == int((len(clip) - 1) * 80 / 120) + 1
    # even output frames 2k sit on input frames 3k exactly
    even = m.rotvecs[::2]
    np.testing.assert_allclose(even, clip.rotvecs[::3][: len(even)], atol=1e-9)
    # frame 1 of the output is t = 1.5: the midpoint between frames 1 and 2
    for k in (1, 3, 51):
        i = int(k * 1.5)
        np.testing.assert_allclose(m.root_pos[k], (clip.root_pos[i] + clip.root_pos[i + 1]) / 2, atol=1e-12)
        a = Rotation.from_rotvec(clip.rotvecs[i])
        b = Rotation.from_rotvec(clip.rotvecs[i + 1])
        mid = Rotation.from_rotvec(m.rotvecs[k])
        # half way along the geodesic for every joint
        np.testing.assert_allclose((a.inv() * mid).magnitude(), (mid.inv() * b).magnitude(), atol=1e-9)
        np.testing.assert_allclose((a.inv() * mid).magnitude() * 2, (a.inv() * b).magnitude(), atol=1e-9)
    # positions of the midpoint pose lie between (close to the average of) the neighbours' for a smooth walk
    P, Q = clip.positions(), m.positions()
    assert np.abs(Q[1] - (P[1] + P[2]) / 2).max() < 0.005


def test_resample_up(clip):
    m = clip.slice(0, 10).resampled(240)
    assert len(m) == 19
    np.testing.assert_allclose(m.rotvecs[::2], clip.rotvecs[:10], atol=1e-9)


def test_slice_len_duration(clip):
    s = clip.slice(10, 30)
    assert len(s) == 20 and s.duration == pytest.approx(20 / 120)
    np.testing.assert_array_equal(s.rotvecs, clip.rotvecs[10:30])
    s.meta["x"] = 1
    assert "x" not in clip.meta
    one = Motion(clip.skeleton, 30, clip.root_pos[:1], clip.rotvecs[:1])
    assert one.resampled(60) is one and len(one) == 1


def test_load_motion_dispatch(tmp_path):
    bvh = load_motion(require_data("mocap", "cmu", "bvh", "02_01.bvh"))
    assert bvh.meta["units"] == "cmu" and len(bvh) > 0
    with pytest.raises(MotionFileError, match=r"x\.fbx: unsupported motion file type '\.fbx'"):
        load_motion(tmp_path / "x.fbx")
    asf = require_data("mocap", "cmu", "asfamc", "35.asf")
    amc = tmp_path / "walk.amc"
    amc.write_bytes(require_data("mocap", "cmu", "asfamc", "35_01.amc").read_bytes())
    with pytest.raises(MotionFileError, match="cannot tell which skeleton"):
        load_motion(amc)  # no ASF beside it
    assert len(load_motion(amc, asf=asf)) == len(load_motion(require_data("mocap", "cmu", "asfamc", "35_01.amc")))


def test_read_text_file(tmp_path):
    p = tmp_path / "t.txt"
    p.write_bytes(b"\xef\xbb\xbfHIERARCHY\r\n")
    assert read_text_file(p, "BVH") == "HIERARCHY\r\n"
    p.write_bytes("Björn".encode("latin-1"))  # not UTF-8: Latin-1
    assert read_text_file(p, "BVH") == "Björn"
    p.write_bytes(b"ab\ncd\n\x00\x00")
    with pytest.raises(MotionFileError, match=r"t\.txt:3: binary data"):
        read_text_file(p, "AMC")


def test_inspect_motion_describes_a_clip_as_the_bake_reads_it(tmp_path):
    """``inspect_recording.py`` on a mocap clip: its frames, rate, duration and own joints, the skeleton (an
    AMC's .asf) or joint map (a BVH of another skeleton: the preset its names fit) it is read with, its units,
    and its problems: an AMC whose rate nothing gives, a truncated file (the reader's error)."""
    from kinect_synth_addon.core.motion import inspect_motion

    amc = require_data("mocap", "cmu", "asfamc", "35_01.amc")
    info = inspect_motion(amc)
    clip = load_motion(amc)
    assert (info["format"], info["frames"], info["fps"]) == ("amc", len(clip), 120.0)
    assert info["duration"] == pytest.approx(len(clip) / 120.0)
    assert info["skeleton"] == str(amc.parent / "35.asf") and info["joint_names"][:3] == ["root", "lhipjoint", "lfemur"]
    assert info["units"] == "5.64 cm per ASF length unit" and info["warnings"] == []

    bandai = require_data("mocap", "bandai", "dataset-1", "data", "dataset-1_kick_normal_001.bvh")
    info = inspect_motion(bandai)
    assert info["format"] == "bvh" and info["skeleton"] == "joint map 'bandai', the preset its joint names fit"
    assert info["fps"] == pytest.approx(30.0, abs=1e-3) and info["frames"] == len(load_motion(bandai))
    assert len(info["joint_names"]) == 22 and "UpperArm_L" in info["joint_names"] and info["units"] == "cm"
    cmu = inspect_motion(require_data("mocap", "cmu", "bvh", "02_01.bvh"))
    assert cmu["skeleton"] == "the CMU skeleton's joints, by name (no joint map)" and len(cmu["joint_names"]) == 31

    # CMU's trial table lists 33_01 at 60 fps: the same real clip under that name is read at that rate
    (tmp_path / "33.asf").write_bytes((amc.parent / "35.asf").read_bytes())
    (tmp_path / "33_01.amc").write_bytes(amc.read_bytes())
    info = inspect_motion(tmp_path / "33_01.amc")
    assert (info["fps"], info["frames"], info["warnings"]) == (60.0, len(clip), [])
    assert info["duration"] == pytest.approx(len(clip) / 60.0)
    # a name neither the table nor HDM05's pattern knows: read at 120 fps, and said
    (tmp_path / "own").mkdir()
    (tmp_path / "own" / "walk.amc").write_bytes(amc.read_bytes())
    (tmp_path / "own" / "walk.asf").write_bytes((amc.parent / "35.asf").read_bytes())
    info = inspect_motion(tmp_path / "own" / "walk.amc")
    assert info["fps"] == 120.0 and info["warnings"] == [
        "AMC files carry no frame rate, and neither CMU's trial table nor the file name gives this one's: read at "
        "120 fps"]
    cut = tmp_path / "cut.bvh"
    cut.write_bytes(require_data("mocap", "cmu", "bvh", "02_01.bvh").read_bytes()[:20000])
    with pytest.raises(MotionFileError, match=r"cut.bvh:\d+: file truncated in frame 17"):
        inspect_motion(cut)
