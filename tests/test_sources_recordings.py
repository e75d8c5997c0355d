"""load_recording / detection / statistics / inspect script on every real Kinect recording."""

import json
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from conftest import require_data
from kinect_synth_addon.core.errors import KinectSynthError, MotionFileError
from kinect_synth_addon.sources import recordings
from kinect_synth_addon.sources.ksynth_format import save_recording
from kinect_synth_addon.sources.recordings import (FormatSpec, detect_format, inspect_recording, load_recording,
                                                   register_format, tracking_stats)
from kinect_synth_addon.sources.utkinect import load_utkinect

ROOT = Path(__file__).resolve().parents[1]
SCRIPT = ROOT / "scripts" / "inspect_recording.py"


def _real_files():
    k = require_data("kinect")
    return {
        "utkinect": sorted((k / "utkinect").glob("joints_*.txt")),
        "msr-action3d": sorted((k / "msr-action3d" / "real_world_coordinates").glob("*_skeleton3D.txt")),
        "kinect-v2-csv": sorted((k / "kinect-v2-labanotation").glob("*.csv")),
    }


def test_every_real_file_is_detected_and_loaded():
    files = _real_files()
    assert [len(v) for v in files.values()] == [16, 447, 7]
    for fmt, paths in files.items():
        for p in paths:
            assert detect_format(p).name == fmt, p.name
        seq = load_recording(paths[0])
        assert seq.meta["format"] == fmt and len(seq) > 0
        assert seq.positions.shape[1:] == (20, 3)


def test_our_format_is_told_apart_from_kinect_v2_csv(tmp_path, data_root):
    seq = load_recording(data_root / "kinect" / "kinect-v2-labanotation" / "Ges02_balancinghands.csv")
    for name in ("take.csv", "take.json"):
        p = save_recording(seq, tmp_path / name)
        assert detect_format(p).name == "kinect-synth-" + name[-4:].lstrip(".")
        back = load_recording(p)
        assert len(back) == len(seq)
    # content wins over the extension
    p = tmp_path / "take.txt"
    p.write_bytes((tmp_path / "take.csv").read_bytes())
    assert detect_format(p).name == "kinect-synth-csv"


def test_a_byte_order_mark_is_no_other_format(tmp_path, data_root):
    """A file saved by an editor that writes a UTF-8 BOM is detected and read as without it."""
    files = _real_files()
    seq = load_recording(data_root / "kinect" / "kinect-v2-labanotation" / "Ges02_balancinghands.csv")
    ours = save_recording(seq, tmp_path / "take.csv"), save_recording(seq, tmp_path / "take.json")
    for src in (files["utkinect"][0], files["msr-action3d"][0], files["kinect-v2-csv"][0], *ours):
        bom = tmp_path / ("bom_" + src.name.replace("joints_", "j_").replace("_skeleton3D", ""))  # no name hint
        bom.write_bytes(b"\xef\xbb\xbf" + src.read_bytes())
        assert detect_format(bom).name == detect_format(src).name, src.name
        a, b = load_recording(bom), load_recording(src)
        assert len(a) == len(b) and np.array_equal(np.nan_to_num(a.positions), np.nan_to_num(b.positions))


def test_unknown_and_unreadable_files(tmp_path, data_root):
    readme = data_root / "kinect" / "kinect-v2-labanotation" / "KinectReader-README.md"
    with pytest.raises(MotionFileError, match="unknown recording format") as ei:
        load_recording(readme)
    msg = str(ei.value)
    assert str(readme) in msg and "utkinect" in msg and "kinect-v2-csv" in msg and ei.value.line == 1
    for content in (b"", b"   \n"):
        (tmp_path / "e.txt").write_bytes(content)
        with pytest.raises(MotionFileError, match="empty"):
            load_recording(tmp_path / "e.txt")
    (tmp_path / "b.bin").write_bytes(bytes(range(256)) * 4)
    with pytest.raises(MotionFileError, match="unknown recording format"):
        load_recording(tmp_path / "b.bin")
    with pytest.raises(MotionFileError, match="does not exist"):
        load_recording(tmp_path / "nothing.csv")
    with pytest.raises(MotionFileError, match="folder"):
        load_recording(tmp_path)


def test_typical_name_falls_back_to_its_reader_for_a_precise_error(tmp_path, data_root):
    src = data_root / "kinect" / "utkinect" / "joints_s03_e01.txt"
    lines = src.read_text().splitlines()
    lines[0] = lines[0] + " 0.5"  # first line now has 62 values: no sniffer accepts it
    p = tmp_path / "joints_s03_e01.txt"
    p.write_text("\n".join(lines) + "\n")
    with pytest.raises(MotionFileError, match="expected 61 values, found 62") as ei:
        load_recording(p)
    assert ei.value.line == 1


def test_options_are_checked(data_root):
    p = data_root / "kinect" / "utkinect" / "joints_s01_e02.txt"
    seq = load_recording(p, duplicates="average", max_abs=5.0)
    assert seq.meta["duplicates"] == "average"
    with pytest.raises(KinectSynthError, match="confidence.*do not apply to utkinect"):
        load_recording(p, confidence="raw")
    with pytest.raises(KinectSynthError, match="unknown recording format 'bvh'"):
        load_recording(p, format="bvh")
    # forcing the wrong reader gives that reader's error
    with pytest.raises(MotionFileError, match="expected 4 values"):
        load_recording(p, format="msr-action3d")


def test_tracking_stats_on_real_data(data_root):
    seq = load_recording(data_root / "kinect" / "kinect-v2-labanotation" / "Ges06_chickenwing.csv")
    st = tracking_stats(seq)
    raw = np.array([ln.rstrip().rstrip(",").split(",") for ln in
                    (data_root / "kinect" / "kinect-v2-labanotation" / "Ges06_chickenwing.csv").read_text().splitlines()
                    if ln.strip()], dtype=float)
    states = raw[:, 1:].reshape(len(raw), 25, 4)[..., 3]
    # HandLeft is v2 joint 7: its inferred share is the share of state 1
    assert st["joints"]["HandLeft"]["inferred"] == pytest.approx(np.mean(states[:, 7] == 1))
    assert st["joints"]["HandLeft"]["tracked"] == pytest.approx(np.mean(states[:, 7] == 2))
    for s in st["joints"].values():
        assert s["tracked"] + s["inferred"] + s["missing"] == pytest.approx(1.0)
    o = st["overall"]
    assert o["tracked"] + o["inferred"] + o["missing"] == pytest.approx(1.0)


def test_registry_plugin_hook(tmp_path):
    calls = {}

    def load(path, scale=1.0):
        return load_utkinect(path, labels=None)

    spec = FormatSpec("test-magic", "test format", lambda p, h: h.startswith(b"MAGIC"), None, (".magic",),
                      inspect=lambda p, o: calls.setdefault("facts", {"magic": True, "opts": o}), priority=99)
    register_format(spec)
    try:
        with pytest.raises(KinectSynthError, match="already registered"):
            register_format(spec)
        p = tmp_path / "x.magic"
        p.write_bytes(b"MAGIC\x00\x01")
        assert detect_format(p).name == "test-magic"
        with pytest.raises(MotionFileError, match="hold no skeletons"):
            load_recording(p)
        info = inspect_recording(p, options={"checksums": True})
        assert info["magic"] is True and info["opts"] == {"checksums": True} and "frames" not in info
    finally:
        recordings._REGISTRY.pop("test-magic")
    assert "oni" in [s.name for s in recordings.formats()]


def _run(*args):
    return subprocess.run([sys.executable, str(SCRIPT), *map(str, args)], capture_output=True, text=True,
                          timeout=120, cwd=ROOT)


def test_inspect_script_json_and_text(data_root):
    p = data_root / "kinect" / "msr-action3d" / "real_world_coordinates" / "a13_s06_e01_skeleton3D.txt"
    r = _run(p, "--json")
    assert r.returncode == 0, r.stderr
    info = json.loads(r.stdout)
    seq = load_recording(p)
    assert info["format"] == "msr-action3d" and info["frames"] == len(seq)
    assert info["duration"] == pytest.approx(seq.timestamps[-1] - seq.timestamps[0])
    assert info["measured_rate"] == pytest.approx(15.0)
    assert info["joint_names"] == list(seq.joint_names) and len(info["joints"]) == 20
    assert info["action"] == "bend" and info["empty_frames"] == seq.meta["empty_frames"]
    assert info["overall"]["missing"] == pytest.approx(np.mean(seq.confidence == 0))
    assert info["orientation"]["left_minus_right_x"] > 0.1 and info["orientation"]["depth"] > 1.0
    r = _run(data_root / "kinect" / "utkinect" / "joints_s07_e01.txt")
    assert r.returncode == 0, r.stderr
    assert "format:    utkinect" in r.stdout and "HandLeft" in r.stdout and "duplicates" in r.stdout
    r = _run(data_root / "kinect" / "kinect-v2-labanotation" / "KinectReader-README.md")
    assert r.returncode == 2 and "unknown recording format" in r.stderr and "Traceback" not in r.stderr


def test_inspect_script_json_is_strict_for_a_take_with_nothing_tracked(tmp_path, data_root):
    """A figure that has no value (where the body faces, in a take with no joint tracked) is null:
    JSON has no NaN."""
    from kinect_synth_addon.core.signal import SkeletonSequence

    seq = load_recording(data_root / "kinect" / "utkinect" / "joints_s01_e01.txt")
    T, J = 20, len(seq.joint_names)
    empty = save_recording(SkeletonSequence(seq.timestamps[:T], np.full((T, J, 3), np.nan), np.zeros((T, J)),
                                            seq.joint_names, "", seq.fps, {}), tmp_path / "untracked.csv")
    r = _run(empty, "--json")
    assert r.returncode == 0, r.stderr

    def no_nan(c):
        raise AssertionError(f"{c} in the JSON")

    info = json.loads(r.stdout, parse_constant=no_nan)
    assert info["frames"] == T and info["orientation"]["depth"] is None


def test_inspect_script_on_truncated_take(tmp_path, data_root):
    seq = load_recording(data_root / "kinect" / "kinect-v2-labanotation" / "Ges03_drawlines.csv")
    p = save_recording(seq, tmp_path / "take.json")
    data = p.read_bytes()
    p.write_bytes(data[: len(data) // 2])
    r = _run(p, "--json")
    assert r.returncode == 0, r.stderr
    info = json.loads(r.stdout)
    assert info["truncated"] is True and 0 < info["frames"] < len(seq) and info["warnings"]


def test_take_seconds_reads_a_takes_length_from_its_ends(tmp_path):
    """A batch weighs the takes it has left by their length, read without parsing their frames (the first
    and last frames' times, or MSR's line count): on every real recording it is the loaded take's length, and
    on Kinect Synth takes (CSV, JSON) too, one cut off mid-line (a crash) within a frame of its last."""
    for fmt, files in _real_files().items():
        for f in files:
            seq = load_recording(f, on_error="keep")
            got = recordings.take_seconds(f)
            assert got == pytest.approx(seq.timestamps[-1] - seq.timestamps[0], abs=1e-9), (fmt, f)
    seq = load_recording(require_data("kinect", "utkinect", "joints_s01_e01.txt"))
    for suffix in (".csv", ".json"):
        path = save_recording(seq, tmp_path / f"take{suffix}")
        assert recordings.take_seconds(path) == pytest.approx(70.0, abs=1e-6)
        cut = tmp_path / f"cut{suffix}"
        cut.write_bytes(path.read_bytes()[:-300])
        assert 70.0 - 2 / 30 <= recordings.take_seconds(cut) <= 70.0
    assert recordings.take_seconds(tmp_path / "gone.txt") is None  # no file: no length, no error
    assert recordings.take_seconds(require_data("depth", "skeltrack") / "README") is None


def test_take_seconds_of_a_bad_clock_is_none(tmp_path):
    """A last frame's time that is infinite or before the first (a damaged file) gives no length, as an
    unreadable one does: not an infinite or negative weight in the batch's time-left estimate."""
    src = require_data("kinect", "utkinect", "joints_s01_e01.txt")
    lines = src.read_bytes().rstrip(b"\n").split(b"\n")
    for first in (b"1e400", b"99999999"):
        p = tmp_path / src.name
        p.write_bytes(b"\n".join([first + lines[0][lines[0].index(b" "):]] + lines[1:]) + b"\n")
        assert recordings.take_seconds(p) is None
        p.write_bytes(b"\n".join(lines[:-1] + [first + lines[-1][lines[-1].index(b" "):]]) + b"\n")
        assert recordings.take_seconds(p) is None if first == b"1e400" else recordings.take_seconds(p) > 0
