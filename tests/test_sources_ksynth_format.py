"""Kinect Synth take format: round trips of real recordings, incremental writing, damaged takes."""

import json
import re

import numpy as np
import pytest

from kinect_synth_addon.core.errors import KinectSynthError, MotionFileError
from kinect_synth_addon.core.naming import KINECT_V1_JOINTS
from kinect_synth_addon.sources.kinect_v2_csv import load_kinect_v2_csv
from kinect_synth_addon.sources.ksynth_format import (SkeletonWriter, load_ksynth, load_ksynth_csv,
                                                       load_ksynth_json, save_recording)
from kinect_synth_addon.sources.msr_action3d import load_msr_action3d

J = KINECT_V1_JOINTS.index


@pytest.fixture(scope="module")
def v2(data_root):
    # real inferred/untracked joints: a good round-trip subject
    return load_kinect_v2_csv(data_root / "kinect" / "kinect-v2-labanotation" / "joints.csv")


@pytest.fixture(scope="module")
def msr(data_root):
    return load_msr_action3d(data_root / "kinect" / "msr-action3d" / "real_world_coordinates" /
                             "a07_s04_e01_skeleton3D.txt")


def _same(a, b, tol=1e-6):
    assert len(a) == len(b)
    assert np.allclose(a.timestamps, b.timestamps, atol=1e-6)
    assert np.array_equal(np.isnan(a.positions), np.isnan(b.positions))
    assert np.nanmax(np.abs(a.positions - b.positions)) <= tol
    assert np.allclose(a.confidence, b.confidence, atol=1e-4)


@pytest.mark.parametrize("ext", ["csv", "json"])
def test_round_trip_real_recordings(v2, msr, tmp_path, ext):
    for seq in (v2, msr):
        p = save_recording(seq, tmp_path / f"take.{ext}")
        back = load_ksynth(p)
        _same(seq, back)
        assert back.meta["format"] == f"kinect-synth-{ext}" and not back.meta["truncated"]
        assert back.fps == pytest.approx(seq.fps)
    if ext == "json":
        obj = json.loads(p.read_text())  # the writer's layout is valid JSON
        assert obj["format"] == "kinect-synth-skeleton" and obj["version"] == 1
        assert obj["joints"] == list(KINECT_V1_JOINTS) and len(obj["frames"]) == len(msr)
        empty = int(np.flatnonzero(msr.confidence.sum(1) == 0)[0])
        assert obj["frames"][empty]["p"] == [None] * 20


def test_csv_header_and_subset_of_joints(tmp_path):
    p = tmp_path / "hand.csv"
    p.write_text("# kinect-synth-skeleton version=1 fps=60 user=ana\n"
                 "time,HandRight_x,HandRight_y,HandRight_z,HandRight_c,Tail_x,Tail_y,Tail_z,Tail_c\n"
                 "0.0,0.3,2.0,1.2,1,0,2.2,0.8,0.5\n"
                 "0.5,,,,0,0,2.2,0.8,1\n")
    seq = load_ksynth_csv(p)
    assert seq.fps == 60 and seq.meta["header"]["user"] == "ana"
    assert np.allclose(seq.positions[0, J("HandRight")], [0.3, 2.0, 1.2])
    assert seq.confidence[1, J("HandRight")] == 0 and np.isnan(seq.positions[1, J("HandRight")]).all()
    assert (seq.confidence[:, J("Head")] == 0).all()
    assert np.allclose(seq.meta["extra_joints"]["Tail"][1], [0, 2.2, 0.8])


@pytest.mark.parametrize("ext", ["csv", "json"])
def test_incremental_writing_interrupted_and_appended(v2, tmp_path, ext):
    p = tmp_path / f"live.{ext}"
    w = SkeletonWriter(p, fps=v2.fps, meta={"sensor": "test"})
    for i in range(100):
        w.write(v2.frame(i))
        if i == 49:
            # while recording (not closed) the file is already readable
            mid = load_ksynth(p)
            assert len(mid) == 50 and mid.meta["truncated"] == (ext == "json")
    w._fh.close()  # simulate a crash: no close() -> JSON not finished
    crashed = load_ksynth(p)
    assert len(crashed) == 100
    # cut the last frame in half, as a crash mid-write would
    data = p.read_bytes()
    p.write_bytes(data[: len(data) - 300])
    cut = load_ksynth(p)
    assert len(cut) == 99 and cut.meta["truncated"]
    assert any("truncated" in w_ for w_ in cut.meta["warnings"])
    # continue the take
    with SkeletonWriter(p, fps=v2.fps, append=True) as w2:
        assert w2.count == 99
        with pytest.raises(KinectSynthError, match="must be after"):
            w2.write(v2.frame(10))
        for i in range(99, len(v2)):
            w2.write(v2.frame(i))
    full = load_ksynth(p)
    assert not full.meta["truncated"]
    _same(v2, full)


def test_append_refuses_other_format_or_joints(v2, tmp_path):
    p = save_recording(v2, tmp_path / "a.csv")
    with pytest.raises(KinectSynthError, match="joints differ"):
        SkeletonWriter(p, joints=("Head", "HandLeft"), append=True)
    with pytest.raises(KinectSynthError, match="extension"):
        SkeletonWriter(tmp_path / "a.txt")


def test_csv_faults(v2, tmp_path):
    p = save_recording(v2, tmp_path / "t.csv")
    lines = p.read_text().splitlines()
    bad = list(lines)
    bad[10] = bad[10] + ",1"
    p.write_text("\n".join(bad) + "\n")
    with pytest.raises(MotionFileError, match="expected 81 values, found 82") as ei:
        load_ksynth(p)
    assert ei.value.line == 11 and len(ei.value.partial) == 8  # comment, header, 8 frames
    bad = list(lines)
    bad[5] = bad[5].replace(",", ",x", 1)
    p.write_text("\n".join(bad) + "\n")
    with pytest.raises(MotionFileError, match="not a number") as ei:
        load_ksynth(p)
    assert ei.value.line == 6
    bad = list(lines)
    bad[6], bad[7] = bad[7], bad[6]
    p.write_text("\n".join(bad) + "\n")
    with pytest.raises(MotionFileError, match="does not increase") as ei:
        load_ksynth(p)
    assert ei.value.line == 8
    p.write_text("time,Head_x,Head_y,Head_q,Head_c\n0,1,2,3,1\n")
    with pytest.raises(MotionFileError, match="Head_x, _y, _z, _c") as ei:
        load_ksynth_csv(p)
    assert ei.value.line == 1
    p.write_text("\n".join(lines[:2]) + "\n")
    with pytest.raises(MotionFileError, match="no complete frame"):
        load_ksynth(p)
    p.write_text("time,Head_x,Head_y,Head_z,Head_c\n0,1,2,3,1\n0.1,40,2,3,1\n0.2,,2,3,1\n")
    seq = load_ksynth_csv(p)
    assert seq.meta["invalid_joints"] == 2 and seq.confidence[:, J("Head")].tolist() == [1, 0, 0]


def test_json_faults(v2, tmp_path):
    p = save_recording(v2, tmp_path / "t.json")
    lines = p.read_text().splitlines()
    bad = list(lines)
    bad[4] = bad[4].replace('"t"', '"t": "soon", "x"', 1)
    p.write_text("\n".join(bad) + "\n")
    with pytest.raises(MotionFileError, match="frame 4: frame time 't' must be a number") as ei:
        load_ksynth_json(p)
    assert len(ei.value.partial) == 3
    bad = list(lines)
    bad[3] = bad[3][:50] + "@@" + bad[3][52:]
    p.write_text("\n".join(bad) + "\n")
    with pytest.raises(MotionFileError, match="invalid JSON frame") as ei:
        load_ksynth_json(p)
    assert ei.value.line == 4 and len(ei.value.partial) == 2
    kept = load_ksynth_json(p, on_error="keep")
    assert len(kept) == 2 and kept.meta["faulty"]
    p.write_text('{"format": "something-else", "version": 1, "joints": ["Head"], "frames": []}')
    with pytest.raises(MotionFileError, match="not a kinect-synth-skeleton"):
        load_ksynth_json(p)
    p.write_text('{"format": "kinect-synth-skeleton", "version": 2, "joints": ["Head"], "frames": []}')
    with pytest.raises(MotionFileError, match=r"unsupported version 2 \(this reader knows 1\)"):
        load_ksynth_json(p)  # the number as written (the reader reads numbers as floats)
    p.write_text(lines[0][:40])
    with pytest.raises(MotionFileError, match="invalid JSON"):
        load_ksynth_json(p)


@pytest.mark.parametrize("suffix, seeds", [(".csv", (20250104, 4)), (".json", (20250106, 6))])
def test_random_damage_to_a_take_never_escapes_raw_errors(v2, tmp_path, suffix, seeds):
    from fuzz import fuzz_recording, garbage_line_keeps_frames_before

    load = load_ksynth_csv if suffix == ".csv" else load_ksynth_json
    src = save_recording(v2, tmp_path / ("take" + suffix))
    (tmp_path / "fuzz").mkdir()
    outcomes = fuzz_recording(load, src, tmp_path / "fuzz", seed=seeds[0])
    assert outcomes["loaded"] and outcomes["error"]
    garbage_line_keeps_frames_before(load, src, tmp_path / "fuzz", seed=seeds[1])


def test_json_take_nested_too_deep_or_with_a_huge_number(v2, tmp_path):
    """JSON's own limits (nesting about 1000 deep, integers of 4300 digits) are a bad frame at its line
    and an absurd number, not a RecursionError or ValueError from inside the json module."""
    p = save_recording(v2, tmp_path / "t.json")
    lines = p.read_text().splitlines()
    bad = list(lines)
    bad[5] = "[" * 3000 + "]" * 3000 + ","
    p.write_text("\n".join(bad) + "\n")
    with pytest.raises(MotionFileError, match="nested more than 500 deep") as ei:
        load_ksynth_json(p)
    assert ei.value.line == 6 and len(ei.value.partial) == 4
    kept = load_ksynth_json(p, on_error="keep")
    assert len(kept) == 4 and kept.meta["faulty"]
    bad = list(lines)
    bad[5] = re.sub(r"\[-?\d+\.\d+, ", "[" + "9" * 5000 + ", ", bad[5], count=1)  # one joint's x
    p.write_text("\n".join(bad) + "\n")
    seq = load_ksynth_json(p)  # that joint untracked in that frame
    assert len(seq) == len(v2) and seq.meta["invalid_joints"] == 1


@pytest.mark.parametrize("layout", ["lines", "object"])
def test_json_take_with_integers_beyond_float_range(v2, tmp_path, layout):
    """A take's numbers are real numbers: an integer too large for a float (JSON allows any) is an absurd
    value (that joint untracked; a time that is no time is a bad frame), never an OverflowError."""
    p = save_recording(v2, tmp_path / "t.json")
    lines = p.read_text().splitlines()
    if layout == "lines":
        lines = lines[:-1]  # no closing "]}": the writer's layout read line by line
    huge = "1" + "0" * 400
    bad = list(lines)
    bad[5] = re.sub(r"\[-?\d+\.\d+, ", f"[{huge}, ", bad[5], count=1)
    p.write_text("\n".join(bad) + "\n")
    seq = load_ksynth_json(p)
    assert len(seq) == len(v2) and seq.meta["invalid_joints"] == 1
    bad = list(lines)
    bad[5] = re.sub(r'"t": [\d.]+', f'"t": {huge}', bad[5])
    p.write_text("\n".join(bad) + "\n")
    with pytest.raises(MotionFileError, match="frame time 't' must be a number") as ei:
        load_ksynth_json(p)
    assert len(ei.value.partial) == 4
    assert len(load_ksynth_json(p, on_error="keep")) == 4


@pytest.mark.parametrize("fps", ["1e999", "1" + "0" * 400, "NaN", "Infinity"])
def test_json_take_fps_must_be_finite(v2, tmp_path, fps):
    """As a CSV take's: an infinite rate is no rate."""
    p = save_recording(v2, tmp_path / "t.json")
    text = p.read_text()
    p.write_text(re.sub(r'"fps": [\d.]+', f'"fps": {fps}', text, count=1))
    with pytest.raises(MotionFileError, match="'fps' must be a positive number") as ei:
        load_ksynth_json(p)
    assert ei.value.path == str(p) and ei.value.line == 1


@pytest.mark.parametrize("ext", ["csv", "json"])
def test_load_ksynth_reads_a_take_with_a_byte_order_mark(v2, tmp_path, ext):
    """As load_recording and the readers do (a take saved again by a Windows editor)."""
    p = save_recording(v2, tmp_path / f"t.{ext}")
    p.write_bytes(b"\xef\xbb\xbf" + p.read_bytes())
    _same(v2, load_ksynth(p))


@pytest.mark.parametrize("ext", ["csv", "json"])
@pytest.mark.parametrize("damage", ["Latin-1", "BOM", "CRLF"])
def test_append_to_a_take_an_editor_saved_again(v2, tmp_path, ext, damage):
    """A take re-saved by another tool (a Latin-1 byte in its meta, a byte order mark, CRLF line ends) is read
    as the readers read it, and continued: every frame it had, then the new ones; never a UnicodeDecodeError
    or a take taken for another's joints."""
    p = save_recording(_first(v2, 50), tmp_path / f"t.{ext}")
    data = p.read_bytes()
    if damage == "Latin-1":
        data = (data.replace(b"\n", b"\n# caf\xe9\n", 1) if ext == "csv"
                else data.replace(b'"meta": {}', b'"meta": {"who": "caf\xe9"}', 1))
        assert b"\xe9" in data
    elif damage == "BOM":
        data = b"\xef\xbb\xbf" + data
    else:
        data = data.replace(b"\n", b"\r\n")
    p.write_bytes(data)
    with SkeletonWriter(p, fps=v2.fps, append=True) as w:
        assert w.count == 50
        for i in range(50, 80):
            w.write(v2.frame(i))
    _same(_first(v2, 80), load_ksynth(p))


def _first(seq, n):
    from kinect_synth_addon.core.signal import SkeletonSequence

    return SkeletonSequence(seq.timestamps[:n], seq.positions[:n], seq.confidence[:n], seq.joint_names, seq.source,
                            seq.fps, dict(seq.meta))
