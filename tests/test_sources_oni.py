"""Pure-python .oni reader/writer on real Kinect depth frames (data/depth/skeltrack)."""

import signal
import struct
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from kinect_synth_addon.core.errors import MotionFileError
from kinect_synth_addon.sources import oni
from kinect_synth_addon.sources.oni import OniFormatError, OniReader, OniWriter, decode_16z, encode_16z, write_oni
from tests.conftest import require_data

ROOT = Path(__file__).resolve().parents[1]


@pytest.fixture(scope="module")
def depth_frames():
    folder = require_data("depth", "skeltrack")
    files = sorted(folder.glob("depth-data-*"))
    assert len(files) == 12
    return np.stack([np.fromfile(f, dtype="<u2").reshape(480, 640) for f in files])


def colour_from(depth):
    """Real-data-derived RGB frames: depth bytes spread over three channels."""
    d = depth.astype(np.uint32)
    return np.stack([(d >> 3) & 0xFF, (d * 7) & 0xFF, (d >> 8) * 40 & 0xFF], axis=-1).astype(np.uint8)


TS = (np.arange(12) * 33333 + 500).astype(np.int64)


@pytest.mark.parametrize("codec", ["NONE", "16zT"])
def test_round_trip_depth_and_colour(tmp_path, depth_frames, codec):
    path = tmp_path / f"take_{codec}.oni"
    colour = colour_from(depth_frames)
    write_oni(path, depth_frames, TS, fps=30, depth_codec=codec, color_frames=colour, fov=(1.0, 0.75))
    with OniReader(path, strict=True) as r:
        assert r.fault is None and r.ended
        assert [s.kind for s in r.streams] == ["depth", "color"]
        d, c = r.depth, r.color
        assert d.codec_name == codec and c.codec_name == "NONE"
        assert (d.width, d.height, d.fps) == (640, 480, 30)
        assert d.fov == (1.0, 0.75) and d.cropping[0] == 0 and d.mirror is False
        assert len(d) == len(c) == 12 and d.header_frames == 12  # patched at close
        assert d.header_max_timestamp == TS[-1]
        assert np.array_equal(d.timestamps, TS) and np.array_equal(d.frame_ids, np.arange(1, 13))
        for i in [5, 0, 11, 3]:  # random access, any order
            assert np.array_equal(r.read_depth(i), depth_frames[i])
            assert np.array_equal(r.read_color(i), colour[i])
        if codec == "16zT":  # the codec compresses real depth several times over
            assert sum(d._sizes) < depth_frames.nbytes / 4
        sf = r.skeleton_frame(7)
        assert sf.timestamp == TS[7] / 1e6 and np.isnan(sf.positions).all() and not sf.confidence.any()
        assert sf.intrinsics.width == 640 and sf.intrinsics.fov_h == 1.0


def _seek_table(path):
    """(frames, entries) of the depth SEEK_TABLE record, parsed independently of OniReader."""
    data = path.read_bytes()
    pos = 24
    while pos < len(data):
        magic, rtype, node, fsize, psize, _ = struct.unpack_from("<IIIIIQ", data, pos)
        assert magic == oni.RECORD_MAGIC
        if rtype == oni.REC_SEEK_TABLE and node == 1:
            entries = [struct.unpack_from("<QIQ", data, pos + fsize + 20 * k) for k in range(psize // 20)]
            return entries, data
        pos += fsize + psize
    raise AssertionError("no seek table")


def test_seek_table_points_at_frames(tmp_path, depth_frames):
    path = write_oni(tmp_path / "s.oni", depth_frames[:5], TS[:5])
    entries, data = _seek_table(path)
    assert entries[0] == (0, 0, 0) and len(entries) == 6
    for k, (ts, _, pos) in enumerate(entries[1:]):
        magic, rtype = struct.unpack_from("<II", data, pos)
        assert (magic, rtype) == (oni.RECORD_MAGIC, oni.REC_NEW_DATA)
        assert struct.unpack_from("<QI", data, pos + 28) == (ts, k + 1) and ts == TS[k]


def test_16z_codec_corner_cases(depth_frames):
    rng = np.random.default_rng(1)
    cases = [
        depth_frames[3],
        np.zeros((480, 640), np.uint16),  # one long run of zero pairs (>15: 0xEF codes)
        np.full((3, 5), 1234, np.uint16),  # odd count, all equal
        np.array([[7]], np.uint16),
        np.array([[0, 5000]], np.uint16),  # absolute value after one element
        np.array([[10, 10, 10, 10, 10, 11]], np.uint16),  # zero run then a lone non-zero half at the end
        np.array([[10, 10, 10, 10, 10, 10]], np.uint16),  # zero run then a lone zero half (OpenNI's order)
        rng.integers(0, 64, (31, 17)).astype(np.uint16),  # diffs within +-63
        rng.integers(0, 30000, (40, 40)).astype(np.uint16),  # mostly absolute values
        np.cumsum(rng.integers(-6, 7, 5001)).astype(np.uint16) + 3000,  # all small diffs
        np.minimum(depth_frames[0], 1990) + rng.integers(0, 3, (480, 640)).astype(np.uint16),  # noisy
    ]
    for a in cases:
        for table in (True, False):
            enc = encode_16z(a, table=table)
            assert np.array_equal(decode_16z(enc, a.size, table=table), a.ravel())
    # a final non-zero half after a zero run must follow the run (decoder order)
    enc = encode_16z(np.array([10, 10, 10, 10, 10, 11], np.uint16), table=False)
    assert enc[2:] == bytes([0xE2, 0x5D])
    enc = encode_16z(np.array([10, 10, 10, 10, 10, 10], np.uint16), table=False)
    assert enc[2:] == bytes([0x6D, 0xE2])  # as OpenNI2's recorder writes it


def test_16z_rejects_corrupt_payloads(depth_frames):
    enc = encode_16z(depth_frames[2])
    with pytest.raises(ValueError, match="decodes to"):
        decode_16z(enc[:-100], 640 * 480)
    with pytest.raises(ValueError, match="decodes to"):
        decode_16z(enc, 640 * 480 + 5)
    bad = bytearray(enc)
    bad[0:2] = struct.pack("<H", 3)  # table too small for the indices
    with pytest.raises(ValueError):
        decode_16z(bytes(bad), 640 * 480)


def test_truncated_file_keeps_complete_frames(tmp_path, depth_frames):
    path = write_oni(tmp_path / "full.oni", depth_frames, TS)
    with OniReader(path) as r:
        offsets = list(r.depth._offsets)
    cut = tmp_path / "cut.oni"
    cut.write_bytes(path.read_bytes()[:offsets[7] + 1000])  # inside frame 7's payload
    with OniReader(cut) as r:
        assert len(r) == 7
        assert r.fault is not None and "truncated" in str(r.fault) and str(cut) in str(r.fault)
        assert r.fault.frame == 7 and r.fault.offset == offsets[7] - 28 - 12
        assert all(np.array_equal(r.read_depth(i), depth_frames[i]) for i in range(7))
    with pytest.raises(OniFormatError) as ei:
        OniReader(cut, strict=True)
    err = ei.value
    assert isinstance(err, MotionFileError) and f"{cut}: byte {err.offset}, frame 7" in str(err)
    assert len(err.reader) == 7 and np.array_equal(err.reader.read_depth(6), depth_frames[6])
    err.reader.close()
    with pytest.raises(OniFormatError, match="out of range"):
        OniReader(cut).read_depth(7)


def test_empty_and_wrong_magic(tmp_path):
    empty = tmp_path / "empty.oni"
    empty.write_bytes(b"")
    with pytest.raises(OniFormatError, match="empty file") as ei:
        OniReader(empty)
    assert str(empty) in str(ei.value)
    wrong = tmp_path / "wrong.oni"
    wrong.write_bytes(b"RIFF" + bytes(100))
    with pytest.raises(OniFormatError, match=r"byte 0: not an \.oni recording"):
        OniReader(wrong)
    with pytest.raises(OniFormatError, match="cannot open"):
        OniReader(tmp_path / "missing.oni")


def test_bad_record_magic_mid_file(tmp_path, depth_frames):
    path = write_oni(tmp_path / "full.oni", depth_frames[:6], TS[:6], depth_codec="NONE")
    with OniReader(path) as r:
        rec4 = r.depth._offsets[4] - 28 - 12
    data = bytearray(path.read_bytes())
    data[rec4:rec4 + 4] = b"XXXX"
    bad = tmp_path / "bad.oni"
    bad.write_bytes(bytes(data))
    with OniReader(bad) as r:
        assert len(r) == 4 and f"byte {rec4}, frame 4: bad record magic" in str(r.fault)
        assert np.array_equal(r.read_depth(3), depth_frames[3])


def test_corrupt_frame_names_frame(tmp_path, depth_frames):
    path = write_oni(tmp_path / "full.oni", depth_frames[:4], TS[:4])
    with OniReader(path) as r:
        off, size = r.depth._offsets[2], r.depth._sizes[2]
    data = bytearray(path.read_bytes())
    data[off + size - 40: off + size] = b"\xff" * 40  # garbage codes at the end of frame 2
    bad = tmp_path / "corrupt.oni"
    bad.write_bytes(bytes(data))
    with OniReader(bad) as r:
        assert r.fault is None  # structure is fine
        assert np.array_equal(r.read_depth(3), depth_frames[3])
        with pytest.raises(OniFormatError, match=rf"byte {off}, frame 2: Depth frame cannot be decoded"):
            r.read_depth(2)


def test_zero_padding_after_end(tmp_path, depth_frames):
    path = write_oni(tmp_path / "p.oni", depth_frames[:3], TS[:3])
    path.write_bytes(path.read_bytes() + bytes(4096))
    with OniReader(path, strict=True) as r:
        assert len(r) == 3 and r.ended and r.fault is None


def test_killed_writer_leaves_readable_file(tmp_path, depth_frames):
    """A writer process killed mid-session: every complete frame is readable."""
    path = tmp_path / "killed.oni"
    src = tmp_path / "frames.npy"
    np.save(src, depth_frames)
    code = (
        "import sys, os, signal, numpy as np\n"
        f"sys.path.insert(0, {str(ROOT)!r})\n"
        "from kinect_synth_addon.sources.oni import OniWriter\n"
        f"fr = np.load({str(src)!r})\n"
        f"w = OniWriter({str(path)!r}, 640, 480, 30)\n"
        "for i in range(9):\n"
        "    w.write_depth(fr[i], i * 33333)\n"
        "os.kill(os.getpid(), signal.SIGKILL)\n"
    )
    proc = subprocess.run([sys.executable, "-c", code], timeout=60)
    assert proc.returncode == -signal.SIGKILL
    with OniReader(path) as r:
        assert len(r) == 9 and not r.ended and r.depth.header_frames is None
        assert "without an END record" in str(r.fault)
        assert all(np.array_equal(r.read_depth(i), depth_frames[i]) for i in range(9))


def _old_record(rtype, node, fields=b"", payload=b""):
    return struct.pack("<IIIIII", oni.RECORD_MAGIC, rtype, node, 24 + len(fields), len(payload), 0) + fields + payload


def _s(text):
    b = text.encode() + b"\0"
    return struct.pack("<I", len(b)) + b


def test_openni1_file_with_24_byte_headers(tmp_path, depth_frames):
    """OpenNI 1 layout (version 1.0.0.5, u32 undo positions, 16zP depth, xnPixelFormat only)."""
    small = depth_frames[:3, 100:160, 200:280]  # real depth, cropped to keep the file small
    h, w = small.shape[1:]
    out = struct.pack("<4sBBHIQI", b"NI10", 1, 0, 0, 5, 0, 2)
    out += _old_record(oni.REC_NODE_ADDED_1_0_0_4, 1, _s("Device1") + struct.pack("<II", 1, 0))
    out += _old_record(oni.REC_NODE_ADDED_1_0_0_5, 2, _s("Depth1") + struct.pack("<IIIQQ", 2, oni.CODEC_16Z, 3, 0,
                                                                                  66666))
    prop = lambda name, data, t=oni.REC_GENERAL_PROPERTY: _old_record(t, 2, _s(name) + struct.pack("<I", len(data))
                                                                       + data)
    out += prop("xnMapOutputMode", struct.pack("<III", w, h, 30))
    out += prop("xnPixelFormat", struct.pack("<q", 4), oni.REC_INT_PROPERTY)
    out += prop("xnDeviceMaxDepth", struct.pack("<q", 10000), oni.REC_INT_PROPERTY)
    out += _old_record(oni.REC_NODE_STATE_READY, 2)
    out += _old_record(oni.REC_NODE_DATA_BEGIN, 2, struct.pack("<IQ", 3, 66666))
    for i in range(3):
        out += _old_record(oni.REC_NEW_DATA, 2, struct.pack("<QI", i * 33333, i + 1),
                           encode_16z(small[i], table=False))
    out += _old_record(oni.REC_END, 0) + bytes(512)
    path = tmp_path / "openni1.oni"
    path.write_bytes(out)
    with OniReader(path, strict=True) as r:
        assert r.old_header and r.version == (1, 0, 0, 5)
        assert [s.kind for s in r.streams] == ["device", "depth"]
        d = r.depth
        assert d.codec_name == "16zP" and (d.width, d.height) == (w, h) and d.header_frames == 3
        assert all(np.array_equal(r.read_depth(i), small[i]) for i in range(3))
        assert np.array_equal(d.timestamps, [0, 33333, 66666])


def test_writer_rejects_bad_input(tmp_path, depth_frames):
    with pytest.raises(MotionFileError, match="depth codec"):
        OniWriter(tmp_path / "x.oni", 640, 480, depth_codec="JPEG")
    with OniWriter(tmp_path / "y.oni", 640, 480) as w:
        with pytest.raises(MotionFileError, match=r"depth frame 0: shape \(480, 320\)"):
            w.write_depth(depth_frames[0][:, :320])
        with pytest.raises(MotionFileError, match="no colour stream"):
            w.write_color(np.zeros((480, 640, 3), np.uint8))


def test_inspect_recording_script(tmp_path, depth_frames):
    path = write_oni(tmp_path / "i.oni", depth_frames[:4], TS[:4], fov=(1.0145, 0.7898))
    out = subprocess.run([sys.executable, str(ROOT / "scripts" / "inspect_recording.py"), str(path), "--checksums"],
                         capture_output=True, text=True, timeout=60)
    assert out.returncode == 0, out.stderr
    text = out.stdout
    assert "format:    oni" in text and "codec: 16zT" in text and "frames: 4" in text
    assert "resolution: 640x480" in text and "58.13 x 45.25 deg" in text and "measured rate: 30.000 fps" in text
    for i in range(4):
        assert f"frame {i} (t={TS[i]} us): {int(depth_frames[i].sum(dtype=np.uint64))}" in text
    bad = tmp_path / "bad.oni"
    bad.write_bytes(path.read_bytes()[:5000])
    out = subprocess.run([sys.executable, str(ROOT / "scripts" / "inspect_recording.py"), str(bad)],
                         capture_output=True, text=True, timeout=60)
    assert out.returncode == 0 and "damaged:" in out.stdout and "frames: 0" in out.stdout


def test_random_damage_never_escapes_raw_errors(tmp_path, depth_frames):
    """Truncations and flipped bytes anywhere (record headers and properties most of all) of real depth
    recorded both ways: the reader, describe/inspect and the bake's load_signal give frames or an error
    naming the file, and the frames before a damaged record are still read."""
    from fuzz import expect_clear

    from kinect_synth_addon.blender.pipeline import load_signal
    from kinect_synth_addon.sources.recordings import inspect_recording, take_seconds

    rng = np.random.default_rng(20250105)
    p = tmp_path / "fuzz.oni"
    for codec in ("16zT", "NONE"):
        path = write_oni(tmp_path / f"{codec}.oni", depth_frames[:3], TS[:3], depth_codec=codec,
                         color_frames=colour_from(depth_frames[:3]) if codec == "NONE" else None)
        data = path.read_bytes()
        records = [i for i in range(len(data) - 4) if data[i:i + 4] == b"NIR\0"]
        for k in range(24):
            b = bytearray(data)
            if k % 3 == 0:
                b = b[:int(rng.integers(0, len(b)))]
            elif k % 3 == 1:
                for pos in rng.integers(0, len(b), 3):
                    b[pos] = int(rng.integers(0, 256))
            else:  # a record's header, fields or first payload bytes
                at = records[int(rng.integers(0, len(records)))] + int(rng.integers(0, 80))
                b[at:at + 4] = bytes(rng.integers(0, 256, 4).tolist())
            p.write_bytes(bytes(b))
            kind = f"{codec} mutation {k}"

            def read_all():
                with OniReader(p) as r:
                    for s in r.streams:
                        for i in range(len(s)):
                            expect_clear(lambda: r.read(s, i), p, kind)
                    return len(r)

            n = expect_clear(read_all, p, kind)
            if n and k % 3 == 0:  # cut short: the frames indexed are the complete ones, as written
                with OniReader(p) as r:
                    assert all(np.array_equal(r.read_depth(i), depth_frames[i]) for i in range(n))
            expect_clear(lambda: oni.describe(p), p, kind)
            expect_clear(lambda: inspect_recording(p, options={"checksums": True}), p, kind)
            expect_clear(lambda: load_signal(p), p, kind)
            expect_clear(lambda: take_seconds(p), p, kind)
