"""Kinect v2 body CSV reader on the real LabanotationSuite captures, plus corrupted copies."""

import numpy as np
import pytest

from conftest import require_data
from kinect_synth_addon.core.errors import MotionFileError
from kinect_synth_addon.core.naming import KINECT_V1_JOINTS, KINECT_V2_JOINTS, KINECT_V2_TO_V1
from kinect_synth_addon.sources.camera_space import orientation_facts
from kinect_synth_addon.sources.kinect_v2_csv import load_kinect_v2_csv

J = KINECT_V1_JOINTS.index


def _files():
    folder = require_data("kinect", "kinect-v2-labanotation")
    files = sorted(folder.glob("*.csv"))
    assert len(files) == 7
    return files


def _raw(path):
    rows = [ln.rstrip().rstrip(",").split(",") for ln in path.read_text().splitlines() if ln.strip()]
    return np.array(rows, dtype=float)


def test_all_captures_load():
    for path in _files():
        seq = load_kinect_v2_csv(path)
        raw = _raw(path)
        assert len(seq) == len(raw) and 150 <= len(seq) <= 400
        assert abs(seq.fps - 30.0) < 1.0  # 33.0 ms median interval
        assert np.allclose(seq.timestamps, (raw[:, 0] - raw[0, 0]) / 1e7)
        assert not np.isnan(seq.positions[seq.confidence > 0]).any()
        assert np.isnan(seq.positions[seq.confidence == 0]).all()
        # states -> confidence, joint by joint through the v2 -> v1 map
        j4 = raw[:, 1:].reshape(len(raw), 25, 4)
        for k, name in enumerate(KINECT_V2_JOINTS):
            state = j4[:, k, 3]
            conf = seq.confidence[:, J(KINECT_V2_TO_V1[name])] if name in KINECT_V2_TO_V1 \
                else seq.meta["extra_confidence"][name]
            valid = j4[:, k, 2] > 0  # joints behind the sensor are dropped
            expect = np.select([state == 2, state == 1], [1.0, 0.5], 0.0)
            assert np.array_equal(conf[valid], expect[valid]), (path.name, name)
            assert (conf[~valid] == 0).all()
        f = orientation_facts(seq)
        assert f["lateral_frames"] > 0.5 * len(seq)
        assert f["left_minus_right_x"] > 0.1, path.name
        assert f["head_above_hips"] > 0.5, path.name
        assert f["depth"] > 0.5, path.name
        assert f["feet_handedness"] > 0, path.name


def test_mapping_of_the_spine(data_root):
    path = data_root / "kinect" / "kinect-v2-labanotation" / "Ges01_wavehand.csv"
    seq = load_kinect_v2_csv(path)
    raw = _raw(path)[:, 1:].reshape(-1, 25, 4)
    v2 = KINECT_V2_JOINTS.index
    # SpineShoulder -> ShoulderCenter (X = -x, Y = z, Z = y); v2 Neck is kept aside, higher up
    assert np.allclose(seq.positions[:, J("ShoulderCenter")], raw[:, v2("SpineShoulder"), :3][:, [0, 2, 1]] * [-1, 1, 1])
    assert np.allclose(seq.positions[:, J("HipCenter")], raw[:, v2("SpineBase"), :3][:, [0, 2, 1]] * [-1, 1, 1])
    neck = seq.meta["extra_joints"]["Neck"]
    assert np.median(neck[:, 2] - seq.positions[:, J("ShoulderCenter"), 2]) > 0.02
    assert set(seq.meta["extra_joints"]) == {"Neck", "HandTipLeft", "ThumbLeft", "HandTipRight", "ThumbRight"}
    # the spine is ordered bottom to top
    z = np.median(seq.positions[:, [J("HipCenter"), J("Spine"), J("ShoulderCenter"), J("Head")], 2], axis=0)
    assert np.all(np.diff(z) > 0)


def test_joints_behind_the_sensor_are_untracked(data_root):
    """joints.csv (a subject close to the sensor) has inferred lower-body joints at z <= 0."""
    path = data_root / "kinect" / "kinect-v2-labanotation" / "joints.csv"
    raw = _raw(path)[:, 1:].reshape(-1, 25, 4)
    n_behind = int(((raw[..., 2] <= 0) & (raw[..., 3] > 0)).sum())
    seq = load_kinect_v2_csv(path)
    assert n_behind > 0 and seq.meta["invalid_joints"] == n_behind
    assert any("behind the sensor" in w for w in seq.meta["warnings"])


# --- bad input ----------------------------------------------------------------

@pytest.fixture
def lines(data_root):
    return (data_root / "kinect" / "kinect-v2-labanotation" / "Ges04_comehere.csv").read_text().splitlines()


def _write(tmp_path, lines, end="\n"):
    p = tmp_path / "capture.csv"
    p.write_text("\n".join(lines) + end)
    return p


def test_truncated_capture(lines, tmp_path):
    cut = lines[:50] + [lines[50][: len(lines[50]) // 3]]
    seq = load_kinect_v2_csv(_write(tmp_path, cut, end=""))
    assert len(seq) == 50 and seq.meta["truncated"] and "truncated" in seq.meta["warnings"][-1]


def test_bad_state_and_values(lines, tmp_path):
    bad = list(lines)
    cells = bad[30].split(",")
    cells[4 * 8] = "3"  # HandLeft state
    bad[30] = ",".join(cells)
    with pytest.raises(MotionFileError, match="tracking state of HandLeft is 3") as ei:
        load_kinect_v2_csv(_write(tmp_path, bad))
    assert ei.value.line == 31 and len(ei.value.partial) == 30
    bad = list(lines)
    bad[12] = bad[12].replace(",", ",,", 1)
    with pytest.raises(MotionFileError, match="expected 101 values, found 102") as ei:
        load_kinect_v2_csv(_write(tmp_path, bad))
    assert ei.value.line == 13
    bad = list(lines)
    cells = bad[5].split(",")
    cells[0] = "12.5"
    bad[5] = ",".join(cells)
    with pytest.raises(MotionFileError, match="not an integer"):
        load_kinect_v2_csv(_write(tmp_path, bad))
    bad = list(lines)
    cells = bad[7].split(",")
    cells[1], cells[2 + 4 * 3] = "nan", "-45.0"  # SpineBase x NaN, Head y 45 m
    bad[7] = ",".join(cells)
    seq = load_kinect_v2_csv(_write(tmp_path, bad))
    assert seq.confidence[7, J("HipCenter")] == 0 and seq.confidence[7, J("Head")] == 0
    assert seq.meta["invalid_joints"] == 2


def test_repeated_timestamps_dropped(lines, tmp_path):
    bad = lines[:20] + [lines[19]] + lines[20:40]
    seq = load_kinect_v2_csv(_write(tmp_path, bad))
    assert len(seq) == 40 and np.all(np.diff(seq.timestamps) > 0)
    assert any("1 frame(s) whose timestamp breaks the clock's order dropped (line 21)" in w
               for w in seq.meta["warnings"])


def test_one_bad_timestamp_costs_only_its_frame(lines, tmp_path):
    """A timestamp far in the future in the middle (every later frame then looks 'earlier') or far in
    the past: only that frame is dropped, and the warning names its line."""
    good = load_kinect_v2_csv(_write(tmp_path, lines))
    for tick in ("900000000000000000", "1"):
        bad = list(lines)
        cells = bad[30].split(",")
        cells[0] = tick
        bad[30] = ",".join(cells)
        seq = load_kinect_v2_csv(_write(tmp_path, bad))
        assert len(seq) == len(good) - 1, tick
        np.testing.assert_array_equal(np.delete(good.meta["sensor_timestamps"], 30), seq.meta["sensor_timestamps"])
        assert any("dropped (line 31)" in w for w in seq.meta["warnings"]), seq.meta["warnings"]
    cells = lines[30].split(",")
    cells[0] = "1e30"  # beyond an int64 clock: a clear error at its line, not a cast warning
    with pytest.raises(MotionFileError, match="beyond any sensor clock") as ei:
        load_kinect_v2_csv(_write(tmp_path, lines[:30] + [",".join(cells)] + lines[31:]))
    assert ei.value.line == 31 and len(ei.value.partial) == 30


def test_random_damage_never_escapes_raw_errors(data_root, tmp_path):
    from fuzz import fuzz_recording, garbage_line_keeps_frames_before

    src = data_root / "kinect" / "kinect-v2-labanotation" / "Ges03_drawlines.csv"
    outcomes = fuzz_recording(load_kinect_v2_csv, src, tmp_path, seed=20250103)
    assert outcomes["loaded"] and outcomes["error"]
    garbage_line_keeps_frames_before(load_kinect_v2_csv, src, tmp_path, seed=3)
