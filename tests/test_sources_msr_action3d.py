"""MSR Action3D reader on all 447 real skeleton files, plus corrupted copies."""

import numpy as np
import pytest

from conftest import require_data
from kinect_synth_addon.core.errors import KinectSynthError, MotionFileError
from kinect_synth_addon.core.naming import KINECT_V1_JOINTS, MSR_ACTION3D_TO_KINECT_V1
from kinect_synth_addon.sources.camera_space import orientation_facts
from kinect_synth_addon.sources.msr_action3d import load_msr_action3d

J = KINECT_V1_JOINTS.index


@pytest.fixture(scope="module")
def all_files():
    folder = require_data("kinect", "msr-action3d", "real_world_coordinates")
    files = sorted(folder.glob("*_skeleton3D.txt"))
    assert len(files) == 447
    return [(p, load_msr_action3d(p)) for p in files]


def test_all_files_load(all_files):
    total = 0
    for path, seq in all_files:
        n_lines = sum(1 for ln in path.read_text().splitlines() if ln.strip())
        assert len(seq) * 20 == n_lines
        assert 10 <= len(seq) <= 100
        assert seq.fps == 15.0 and np.allclose(np.diff(seq.timestamps), 1 / 15)
        assert seq.positions.shape == (len(seq), 20, 3)
        assert not np.isnan(seq.positions[seq.confidence > 0]).any()
        assert np.isnan(seq.positions[seq.confidence == 0]).all()
        assert seq.meta["action_id"] == int(path.name[1:3])
        assert not any("in step" in w for w in seq.meta["warnings"]), path.name  # none out of step
        total += len(seq)
    assert total == 18575


def test_orientation_facts(all_files):
    feet, lateral = [], 0
    for path, seq in all_files:
        f = orientation_facts(seq)
        if f["lateral_frames"] >= 5:
            lateral += 1
            assert f["left_minus_right_x"] > 0.1, path.name  # performer's left at +X
        assert f["head_above_hips"] > 0.2, path.name  # head above hips, even in 'bend'
        assert f["depth"] > 1.0, path.name  # in front of the sensor
        feet.append(f["feet_handedness"])
    assert lateral > 440  # nearly every take has the performer facing the sensor
    # whichever way they face, the feet say the labels are not mirrored
    assert np.mean(np.array(feet) > 0) > 0.95


def test_left_right_numbering_from_the_actions(all_files):
    """The subjects used their right arm / leg: joint 13 (HandRight) moves most in a01-a09, 17 in kicks."""
    assert MSR_ACTION3D_TO_KINECT_V1[13] == "HandRight" and MSR_ACTION3D_TO_KINECT_V1[17] == "AnkleRight"
    arm, leg = [], []
    for path, seq in all_files:
        a = seq.meta["action_id"]
        rel = seq.positions - seq.positions[:, [J("HipCenter")]]
        spread = np.nanstd(rel, axis=0).sum(-1)
        if a <= 9:
            arm.append(spread[J("HandRight")] > spread[J("HandLeft")])
        elif a in (14, 15):
            leg.append(spread[J("AnkleRight")] > spread[J("AnkleLeft")])
    assert len(arm) == 193 and np.mean(arm) > 0.95
    assert len(leg) == 38 and np.mean(leg) > 0.95


def test_empty_frames_and_confidence(data_root):
    path = data_root / "kinect" / "msr-action3d" / "real_world_coordinates" / "a07_s04_e01_skeleton3D.txt"
    seq = load_msr_action3d(path)
    raw = np.loadtxt(path).reshape(-1, 20, 4)
    empty = (raw[..., :3] == 0).all((1, 2))
    assert seq.meta["empty_frames"] == int(empty.sum()) == 36
    assert (seq.confidence[empty] == 0).all() and np.isnan(seq.positions[empty]).all()
    good = ~empty
    # confidence: max(score, 0.5) for joints with a position; the score is kept
    for k in range(20):
        v1 = J(MSR_ACTION3D_TO_KINECT_V1[k + 1])
        assert np.allclose(seq.confidence[good, v1], np.maximum(raw[good, k, 3], 0.5))
        assert np.allclose(seq.meta["raw_confidence"][:, v1], raw[:, k, 3])
        # x y z (metres, SDK camera space) -> X = -x, Y = z, Z = y
        assert np.allclose(seq.positions[good, v1], raw[good, k][:, [0, 2, 1]] * [-1, 1, 1])
    raw_mode = load_msr_action3d(path, confidence="raw")
    assert np.array_equal(raw_mode.confidence > 0, seq.meta["raw_confidence"] > 0)
    with pytest.raises(KinectSynthError, match="confidence must be one of .* got 'best'"):
        load_msr_action3d(path, confidence="best")


# --- bad input ----------------------------------------------------------------

@pytest.fixture
def lines(data_root):
    path = data_root / "kinect" / "msr-action3d" / "real_world_coordinates" / "a05_s03_e02_skeleton3D.txt"
    return path.read_text().splitlines()


def _write(tmp_path, lines, name="a05_s03_e02_skeleton3D.txt", end="\n"):
    p = tmp_path / name
    p.write_text("\n".join(lines) + end)
    return p


def test_truncated_mid_frame(lines, tmp_path):
    n = len(lines) // 20
    p = _write(tmp_path, lines[: 20 * (n // 2) + 7])
    seq = load_msr_action3d(p)
    assert len(seq) == n // 2 and seq.meta["truncated"]
    assert any("7 of 20 joint lines" in w for w in seq.meta["warnings"])
    # cut inside a line as well
    cut = lines[: 20 * 3 + 4] + [lines[20 * 3 + 4][:12]]
    seq = load_msr_action3d(_write(tmp_path, cut, end=""))
    assert len(seq) == 3 and seq.meta["truncated"] and len(seq.meta["warnings"]) == 2


def test_less_than_one_frame(lines, tmp_path):
    with pytest.raises(MotionFileError, match="not even one frame") as ei:
        load_msr_action3d(_write(tmp_path, lines[:11]))
    assert len(ei.value.partial) == 0


def test_faults_mid_file(lines, tmp_path):
    bad = list(lines)
    bad[45] = bad[45] + " 7.0"
    with pytest.raises(MotionFileError, match="expected 4 values, found 5") as ei:
        load_msr_action3d(_write(tmp_path, bad))
    assert ei.value.line == 46 and len(ei.value.partial) == 2  # frames 1-2 (lines 1-40) are complete
    bad = list(lines)
    bad[70] = "0.1 abc 2.5 1.0"
    with pytest.raises(MotionFileError, match="'abc'") as ei:
        load_msr_action3d(_write(tmp_path, bad))
    assert ei.value.line == 71 and len(ei.value.partial) == 3
    kept = load_msr_action3d(_write(tmp_path, bad), on_error="keep")
    assert len(kept) == 3 and kept.meta["faulty"]


@pytest.mark.parametrize("lost", [20 * 5 + 7, 20 * 11 + 0, 20 * 27 + 13])
def test_line_lost_mid_file(lines, tmp_path, lost):
    """A lost joint line would put every later frame out of step (each joint read as the next):
    the reader finds the line, leaves that one joint empty and reads the rest in step."""
    good = load_msr_action3d(_write(tmp_path, lines))
    frame, row = divmod(lost, 20)
    joint = J(MSR_ACTION3D_TO_KINECT_V1[row + 1])
    seq = load_msr_action3d(_write(tmp_path, lines[:lost] + lines[lost + 1:]))
    assert len(seq) == len(good) and not seq.meta["truncated"]
    assert [w for w in seq.meta["warnings"] if "in step" in w] == [
        f"line {lost + 1}: a joint line is missing before it (frame {frame + 1}, joint {row + 1} "
        f"'{KINECT_V1_JOINTS[joint]}'); that joint is left empty and the lines after it are read back in step"]
    assert seq.confidence[frame, joint] == 0 and np.isnan(seq.positions[frame, joint]).all()
    keep = np.ones(seq.confidence.shape, bool)
    keep[frame, joint] = False
    assert np.array_equal(seq.confidence[keep], good.confidence[keep])
    assert np.array_equal(seq.positions[keep], good.positions[keep], equal_nan=True)


def test_line_lost_anywhere(lines, tmp_path):
    """Every 7th line lost in turn: nearly always found at its line; otherwise (a fast move) a
    line or two on, or not found and the take ends in an incomplete frame, warned of."""
    good = load_msr_action3d(_write(tmp_path, lines))
    found = 0
    for lost in range(21, len(lines) - 40, 7):
        seq = load_msr_action3d(_write(tmp_path, lines[:lost] + lines[lost + 1:]))
        if len(seq) < len(good):
            assert seq.meta["truncated"] and any("a line lost mid-file?" in w for w in seq.meta["warnings"])
            continue
        wrong = (np.nan_to_num(seq.positions) != np.nan_to_num(good.positions)).any(-1)
        found += int(wrong.sum() == 1 and wrong[divmod(lost, 20)[0], J(MSR_ACTION3D_TO_KINECT_V1[lost % 20 + 1])])
        assert wrong.sum() <= 4, lost
    assert found >= 0.9 * len(range(21, len(lines) - 40, 7))


def test_line_doubled_mid_file(lines, tmp_path):
    good = load_msr_action3d(_write(tmp_path, lines))
    at = 20 * 8 + 12
    seq = load_msr_action3d(_write(tmp_path, lines[:at + 1] + lines[at:]))
    # the line and its copy are alike: either is the one too many
    assert [w for w in seq.meta["warnings"] if "in step" in w] in [
        [f"line {n}: one joint line too many in frame 9 (left out; the lines after it are read back in step)"]
        for n in (at + 1, at + 2)]
    assert np.array_equal(seq.positions, good.positions, equal_nan=True)
    assert np.array_equal(seq.confidence, good.confidence) and not seq.meta["truncated"]


def test_absurd_values(lines, tmp_path):
    bad = list(lines)
    bad[20 + 19] = "0.1 0.5 4000.0 1.0"  # frame 2 Head: 4 km away (millimetres by mistake)
    bad[40 + 11] = "inf 0.2 2.5 1.0"  # frame 3 HandLeft: not finite
    bad[60 + 3] = "0.1 0.2 2.5 7.0"  # frame 4 Spine: confidence out of range
    seq = load_msr_action3d(_write(tmp_path, bad))
    assert seq.confidence[1, J("Head")] == 0 and np.isnan(seq.positions[1, J("Head")]).all()
    assert seq.confidence[2, J("HandLeft")] == 0
    assert seq.meta["invalid_joints"] == 2
    assert seq.confidence[3, J("Spine")] == 1.0
    assert any("outside [0, 1]" in w for w in seq.meta["warnings"])


def test_random_damage_never_escapes_raw_errors(data_root, tmp_path):
    from fuzz import fuzz_recording, garbage_line_keeps_frames_before

    src = data_root / "kinect" / "msr-action3d" / "real_world_coordinates" / "a05_s03_e02_skeleton3D.txt"
    outcomes = fuzz_recording(load_msr_action3d, src, tmp_path, seed=20250102)
    assert outcomes["loaded"] and outcomes["error"]
    garbage_line_keeps_frames_before(load_msr_action3d, src, tmp_path, seed=2, frame_lines=20)
