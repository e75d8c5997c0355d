"""UTKinect-Action3D reader on all 16 real takes, plus corrupted copies."""

import numpy as np
import pytest

from conftest import require_data
from kinect_synth_addon.core.errors import KinectSynthError, MotionFileError
from kinect_synth_addon.core.naming import KINECT_V1_JOINTS
from kinect_synth_addon.sources.camera_space import orientation_facts
from kinect_synth_addon.sources.utkinect import action_slice, load_action_labels, load_utkinect


def _files():
    folder = require_data("kinect", "utkinect")
    files = sorted(folder.glob("joints_s*_e*.txt"))
    assert len(files) == 16
    return files


def _raw_lines(path):
    return [ln for ln in path.read_text().splitlines() if ln.strip()]


def test_all_takes_load_with_the_documented_frame():
    for path in _files():
        seq = load_utkinect(path)
        raw = _raw_lines(path)
        frames = np.array([int(float(ln.split()[0])) for ln in raw])
        n_unique = len(np.unique(frames))
        assert len(seq) == n_unique and seq.meta["duplicates_dropped"] == len(raw) - n_unique
        assert 500 <= len(seq) <= 1300
        assert seq.positions.shape == (len(seq), 20, 3) and seq.joint_names == KINECT_V1_JOINTS
        assert np.all(np.diff(seq.timestamps) > 0)
        assert np.allclose(seq.timestamps * 30.0, seq.meta["frame_numbers"])
        assert seq.fps == 30.0
        assert not np.isnan(seq.positions[seq.confidence > 0]).any()
        assert np.isnan(seq.positions[seq.confidence == 0]).all()
        facts = orientation_facts(seq)
        assert facts["lateral_frames"] > 0.5 * len(seq)
        assert facts["left_minus_right_x"] > 0.1, path.name  # performer's left at +X
        assert facts["head_above_hips"] > 0.4, path.name  # head above hips (+Z)
        assert facts["depth"] > 1.0, path.name  # in front of the sensor (+Y)
        assert facts["feet_handedness"] > 0, path.name  # not mirrored, labels right
        # a proper rotation keeps limb lengths: forearm length unchanged from camera space
        first = np.array(raw[0].split()[1:], dtype=float).reshape(20, 3)
        j = KINECT_V1_JOINTS.index
        cam = np.linalg.norm(first[j("ElbowLeft")] - first[j("WristLeft")])
        assert np.isclose(np.linalg.norm(seq.positions[0, j("ElbowLeft")] - seq.positions[0, j("WristLeft")]), cam)


def test_duplicate_policies(data_root):
    path = data_root / "kinect" / "utkinect" / "joints_s04_e02.txt"
    raw = np.array([ln.split() for ln in _raw_lines(path)], dtype=float)
    first = load_utkinect(path)
    last = load_utkinect(path, duplicates="last")
    avg = load_utkinect(path, duplicates="average")
    assert len(first) == len(last) == len(avg) == len(np.unique(raw[:, 0]))
    # find a duplicated frame number and check each policy against the raw lines
    fn = raw[:, 0]
    k = int(np.flatnonzero(np.diff(fn) == 0)[0])
    i = int(np.flatnonzero(first.meta["frame_numbers"] == fn[k])[0])
    cam_a, cam_b = raw[k, 1:].reshape(20, 3), raw[k + 1, 1:].reshape(20, 3)
    assert not np.allclose(cam_a, cam_b)  # the duplicates are different samples
    assert np.allclose(first.positions[i, :, 2], cam_a[:, 1])
    assert np.allclose(last.positions[i, :, 2], cam_b[:, 1])
    assert np.allclose(avg.positions[i, :, 2], 0.5 * (cam_a[:, 1] + cam_b[:, 1]))
    with pytest.raises(KinectSynthError, match="duplicates must be one of .* got 'median'"):
        load_utkinect(path, duplicates="median")
    with pytest.raises(KinectSynthError, match="on_error must be one of .* got 'skip'"):
        load_utkinect(path, on_error="skip")


def test_action_labels(data_root):
    folder = data_root / "kinect" / "utkinect"
    table = load_action_labels(folder / "actionLabel.txt")
    assert len(table) == 20 and all(len(v) <= 10 for v in table.values())
    # the NaN entry (s10_e02 carry) is left out
    assert "carry" not in [s["action"] for s in table["s10_e02"]]
    seq = load_utkinect(folder / "joints_s01_e01.txt")
    assert seq.meta["labels_file"].endswith("actionLabel_modified.txt")
    actions = [s["action"] for s in seq.meta["actions"]]
    assert actions == ["walk", "sitDown", "standUp", "pickUp", "carry", "throw", "push", "pull",
                       "waveHands", "clapHands"]
    walk = action_slice(seq, "walk")
    assert walk.meta["frame_numbers"][0] >= 252 and walk.meta["frame_numbers"][-1] <= 390
    assert 20 < len(walk) < 60
    # walking: the hips move by more than a metre
    assert np.linalg.norm(walk.positions[-1, 0] - walk.positions[0, 0]) > 1.0
    with pytest.raises(KinectSynthError):
        action_slice(seq, "dance")
    # modified labels fix the overlapping s03_e01 push range of the original file
    orig = {s["action"]: s for s in table["s03_e01"]}
    mod = {s["action"]: s for s in load_action_labels(folder / "actionLabel_modified.txt")["s03_e01"]}
    assert orig["push"]["start_frame"] < orig["throw"]["end_frame"] < orig["push"]["end_frame"]
    assert mod["push"]["start_frame"] > mod["throw"]["end_frame"]
    assert "actions" not in load_utkinect(folder / "joints_s01_e01.txt", labels=None).meta


def test_a_bad_label_file_beside_a_take_does_not_stop_it(data_root, tmp_path):
    """The labels are optional: a broken label file found beside the take is a warning, the take loads;
    one named by the caller is still an error."""
    src = data_root / "kinect" / "utkinect" / "joints_s01_e01.txt"
    (tmp_path / src.name).write_bytes(src.read_bytes())
    good = load_utkinect(src, labels=None)
    for content in (b"s01_e01\nwalk: 252 390\npickUp: abc 20\n", b"\x00\x01binary"):
        labels = tmp_path / "actionLabel.txt"
        labels.write_bytes(content)
        seq = load_utkinect(tmp_path / src.name)
        assert len(seq) == len(good) and "actions" not in seq.meta
        assert any(w.startswith("action labels not read: ") and "actionLabel.txt" in w for w in seq.meta["warnings"])
        with pytest.raises(KinectSynthError, match="actionLabel.txt"):
            load_utkinect(tmp_path / src.name, labels=labels)



def test_random_damage_to_the_label_file(data_root, tmp_path):
    """The real actionLabel.txt damaged at random (an infinite frame number too): an error naming the label
    file, and beside a take a warning, the take loaded whole."""
    from fuzz import expect_clear, mutations

    src = data_root / "kinect" / "utkinect" / "joints_s01_e01.txt"
    (tmp_path / src.name).write_bytes(src.read_bytes())
    whole = len(load_utkinect(src, labels=None))
    labels = tmp_path / "actionLabel.txt"
    text = (data_root / "kinect" / "utkinect" / "actionLabel.txt").read_bytes()
    cases = mutations(text, 20250107) + [("infinite end", text.replace(b"walk: 252 390", b"walk: 252 inf", 1)),
                                         ("infinite start", text.replace(b"walk: 252 390", b"walk: -1e400 390", 1))]
    failed = 0
    for kind, content in cases:
        labels.write_bytes(content)
        if expect_clear(lambda: load_action_labels(labels), labels, kind) is None:
            failed += 1
            seq = load_utkinect(tmp_path / src.name)
            assert len(seq) == whole and any(w.startswith("action labels not read: ") for w in seq.meta["warnings"])
    assert failed
    for kind, content in cases[-2:]:
        labels.write_bytes(content)
        with pytest.raises(KinectSynthError, match=f"{labels}:2: frame range must be frame numbers"):
            load_action_labels(labels)


# --- bad input: corrupted copies of a real take -----------------------------

@pytest.fixture
def take(data_root):
    return data_root / "kinect" / "utkinect" / "joints_s02_e01.txt"


def _write(tmp_path, text, name="joints_s02_e01.txt"):
    p = tmp_path / name
    p.write_text(text)
    return p


def test_truncated_take_keeps_complete_frames(take, tmp_path):
    text = take.read_text()
    cut = text[: len(text) // 2]
    assert not cut.endswith("\n")
    p = _write(tmp_path, cut)
    seq = load_utkinect(p)
    n_complete = cut.count("\n")
    full = load_utkinect(take)
    assert seq.meta["truncated"] is True
    assert any("truncated" in w for w in seq.meta["warnings"])
    assert len(seq) == len(np.unique(seq.meta["frame_numbers"]))
    assert seq.meta["lines"][-1] == n_complete
    assert np.allclose(seq.positions, full.positions[: len(seq)], equal_nan=True)


def test_wrong_column_count_mid_file(take, tmp_path):
    lines = take.read_text().splitlines()
    lines[99] = " ".join(lines[99].split()[:-3])
    p = _write(tmp_path, "\n".join(lines) + "\n")
    with pytest.raises(MotionFileError) as ei:
        load_utkinect(p)
    e = ei.value
    assert e.line == 100 and str(p) in str(e) and "expected 61 values, found 58" in str(e)
    assert e.partial is not None and e.partial.meta["lines"][-1] == 99
    kept = load_utkinect(p, on_error="keep")
    assert len(kept) == len(e.partial) and kept.meta["faulty"]
    assert any(":100:" in w for w in kept.meta["warnings"])


def test_non_numeric_value(take, tmp_path):
    lines = take.read_text().splitlines()
    toks = lines[9].split()
    toks[7] = "0.12x"
    lines[9] = " ".join(toks)
    p = _write(tmp_path, "\n".join(lines) + "\n")
    with pytest.raises(MotionFileError) as ei:
        load_utkinect(p)
    assert ei.value.line == 10 and "'0.12x'" in str(ei.value) and len(ei.value.partial) > 0


def test_nan_and_absurd_values_become_untracked(take, tmp_path):
    lines = take.read_text().splitlines()
    frames = [ln.split()[0] for ln in lines]
    unique = [k for k in range(1, len(lines) - 1) if frames[k] not in (frames[k - 1], frames[k + 1])]
    a, b, c = unique[3:6]
    edits = {a: (1, "nan"), b: (1 + 3 * 7, "123.0"), c: (1 + 3 * 3 + 2, "-2.0")}
    for k, (col, val) in edits.items():
        toks = lines[k].split()
        toks[col] = val  # a: HipCenter x NaN; b: HandLeft x 123 m; c: Head z behind the sensor
        lines[k] = " ".join(toks)
    p = _write(tmp_path, "\n".join(lines) + "\n")
    seq = load_utkinect(p)
    i = {int(seq.meta["lines"][k]): k for k in range(len(seq))}
    j = KINECT_V1_JOINTS.index
    for k, joint in ((a, "HipCenter"), (b, "HandLeft"), (c, "Head")):
        assert seq.confidence[i[k + 1], j(joint)] == 0 and np.isnan(seq.positions[i[k + 1], j(joint)]).all()
    assert seq.meta["invalid_joints"] == 3
    assert any("3 joint samples treated as untracked" in w for w in seq.meta["warnings"])
    assert (seq.confidence > 0).sum() == seq.confidence.size - 3


def test_empty_and_wrong_files(take, tmp_path):
    with pytest.raises(MotionFileError, match="empty"):
        load_utkinect(_write(tmp_path, ""))
    with pytest.raises(MotionFileError, match="empty"):
        load_utkinect(_write(tmp_path, "\n\n  \n"))
    with pytest.raises(MotionFileError, match="does not exist"):
        load_utkinect(tmp_path / "missing.txt")
    # an MSR Action3D file is not a UTKinect take
    msr = next((take.parents[1] / "msr-action3d" / "real_world_coordinates").glob("*_skeleton3D.txt"))
    with pytest.raises(MotionFileError, match="expected 61 values, found 4") as ei:
        load_utkinect(msr)
    assert ei.value.line == 1 and len(ei.value.partial) == 0
    # frame numbers going backwards
    lines = take.read_text().splitlines()
    lines[20], lines[21] = lines[21], lines[20]
    with pytest.raises(MotionFileError, match="smaller than the previous") as ei:
        load_utkinect(_write(tmp_path, "\n".join(lines)))
    assert ei.value.line == 22


def test_random_damage_never_escapes_raw_errors(data_root, tmp_path):
    from fuzz import fuzz_recording, garbage_line_keeps_frames_before

    src = data_root / "kinect" / "utkinect" / "joints_s02_e01.txt"
    outcomes = fuzz_recording(load_utkinect, src, tmp_path, seed=20250101)
    assert outcomes["loaded"] and outcomes["error"]
    garbage_line_keeps_frames_before(load_utkinect, src, tmp_path, seed=1)
