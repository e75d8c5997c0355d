import os

import numpy as np
import pytest

from kinect_synth_addon.core import database as dbmod
from kinect_synth_addon.core.database import BuildCancelled, MotionDatabase, body_heading
from kinect_synth_addon.core.errors import KinectSynthError
from kinect_synth_addon.core.motion import load_motion
from kinect_synth_addon.core.naming import KINECT_V1_JOINTS
from kinect_synth_addon.core.rotations import rotvec_to_matrix

from conftest import require_data
from engine_data import hdm05_files


@pytest.fixture(scope="module")
def files():
    return hdm05_files(("bd", "mm"), patterns=("*squat*", "*jog*"), per_pattern=2) + [
        require_data("mocap", "cmu", "asfamc", "35_01.amc")]


@pytest.fixture(scope="module")
def db(files):
    return MotionDatabase.build(files)


def test_build_arrays_and_clips(db, files):
    assert db.n_clips == len(files)
    assert db.clip_starts[0] == 0 and db.clip_stops[-1] == len(db)
    assert np.all(db.clip_starts[1:] == db.clip_stops[:-1])
    for i, f in enumerate(files):
        m = load_motion(f).resampled(30)
        assert db.clip_stops[i] - db.clip_starts[i] == len(m)
        assert db.clip_sources[i] == str(f)
    assert db.rotvecs.shape == (len(db), 29, 3)
    assert db.features.shape == (len(db), len(KINECT_V1_JOINTS), 3)
    assert set(db.clip_actors) == {"bd", "mm", "35"}
    assert set(db.clip_classes) >= {"run", "walk"}  # jog is run, 35_01 is walk (CMU's description)


def test_heading_normalised_and_features_are_fk(db):
    h = body_heading(rotvec_to_matrix(db.rotvecs[:, 0].astype(np.float64)))
    assert np.abs(h).max() < 1e-3
    # features are FK of the stored poses with each clip's own skeleton, root above the origin
    c = 1
    a, b = db.clip_starts[c], db.clip_stops[c]
    skel = db.skeletons[db.clip_skeleton[c]]
    root = np.zeros((b - a, 3))
    root[:, 2] = db.root_height[a:b]
    P = skel.sensor_points(root, db.rotvecs[a:b].astype(np.float64), KINECT_V1_JOINTS)
    assert np.abs(P - db.features[a:b]).max() < 1e-4
    # the pelvis feature sits above the origin; feet near the ground for a standing clip start
    assert np.abs(db.features[a, 0, :2]).max() < 1e-6


def test_performer_features_rescale(db):
    skel = db.reference_skeleton()
    same = db.features_for(skel.scaled(1.0), ("Head", "FootLeft"))
    big = db.features_for(skel.scaled(1.2), ("Head", "FootLeft"))
    assert np.allclose(big, same * 1.2, atol=1e-4)


def test_performer_features_are_fk_of_every_frame_on_the_kept_rotations(db, monkeypatch):
    """A skeleton is replayed on the database's global rotations, made once and kept: the features
    (markers and points along bones too) are those of FK of every frame on that skeleton, and a
    database too large to keep them gets the same from FK in chunks."""
    from kinect_synth_addon.core import database

    skel = db.reference_skeleton().scaled({"forearm": 1.1, "thigh": 0.9})
    skel.markers = {"HandLeft": np.array([0.01, 0.02, -0.03]), "HipCenter": np.array([0.0, 0.05, 0.0])}
    joints = ("HipCenter", "Head", "HandLeft", "FootRight", "ShoulderLeft")
    got = db.features_for(skel, joints)
    kept = db.cached("global rotations", lambda: None)
    assert kept is not None and kept.shape == (29, 3, 3, len(db))  # made by the first call, kept
    root = np.zeros((len(db), 3))
    root[:, 2] = db.scaled_root_height(skel)
    want = skel.sensor_points(root, db.rotvecs.astype(np.float64), joints)
    assert got.dtype == np.float32 and np.abs(got - want).max() < 1e-6
    monkeypatch.setattr(database, "GLOBAL_ROTATIONS_MAX_BYTES", 0)
    assert db._global_rotations() is None
    assert np.abs(db.features_for(skel, joints, chunk=500) - got).max() < 1e-6


def test_cache_round_trip_and_rebuild(files, tmp_path):
    msgs = []
    db1 = MotionDatabase.load_or_build(files, cache=tmp_path, progress=lambda f, m: msgs.append((f, m)))
    assert not db1.meta["from_cache"]
    fr = [f for f, _ in msgs]
    assert fr == sorted(fr) and fr[-1] == pytest.approx(1.0)
    db2 = MotionDatabase.load_or_build(files, cache=tmp_path)
    assert db2.meta["from_cache"]
    assert db2.meta["cache_path"] == db1.meta["cache_path"]
    for k in ("rotvecs", "features", "root_height", "clip_starts", "clip_stops"):
        assert np.array_equal(getattr(db1, k), getattr(db2, k))
    assert db2.clip_names == db1.clip_names
    assert [s.offsets.tolist() for s in db2.skeletons] == [s.offsets.tolist() for s in db1.skeletons]
    # a different rate is another cache entry
    db3 = MotionDatabase.load_or_build(files, cache=tmp_path, fps=60)
    assert not db3.meta["from_cache"] and len(db3) > len(db1)
    # a source that changes makes the cache stale
    src = tmp_path / "src"
    src.mkdir()
    local = [src / f.name for f in files[:2]] + [src / "HDM_bd.asf"]
    for f in files[:2]:
        (src / f.name).write_bytes(f.read_bytes())
    (src / "HDM_bd.asf").write_bytes((f.parent / "HDM_bd.asf").read_bytes())
    cache = tmp_path / "one.npz"
    a = MotionDatabase.load_or_build([src], cache=cache)
    assert MotionDatabase.load_or_build([src], cache=cache).meta["from_cache"]
    st = os.stat(local[0])
    os.utime(local[0], ns=(st.st_atime_ns, st.st_mtime_ns + 10**9))
    b = MotionDatabase.load_or_build([src], cache=cache)
    assert not b.meta["from_cache"] and len(b) == len(a)
    # so does the skeleton (.asf) the AMC files are read with (its bone lengths are the clips')
    assert MotionDatabase.load_or_build([src], cache=cache).meta["from_cache"]
    st = os.stat(local[2])
    os.utime(local[2], ns=(st.st_atime_ns, st.st_mtime_ns + 10**9))
    assert not MotionDatabase.load_or_build([src], cache=cache).meta["from_cache"]


def test_stale_version_rejected(db, tmp_path, monkeypatch):
    path = tmp_path / "db.npz"
    db.save(path, key="k")
    assert len(MotionDatabase.load(path, key="k")) == len(db)
    with pytest.raises(KinectSynthError, match="out of date"):
        MotionDatabase.load(path, key="other")
    monkeypatch.setattr(dbmod, "DB_VERSION", dbmod.DB_VERSION + 1)
    with pytest.raises(KinectSynthError, match="version"):
        MotionDatabase.load(path)
    (tmp_path / "junk.npz").write_bytes(b"not a zip")
    with pytest.raises(KinectSynthError, match="junk.npz"):
        MotionDatabase.load(tmp_path / "junk.npz")
    # a cache damaged inside (e.g. another process died writing it): a clear error, then a rebuild
    monkeypatch.setattr(dbmod, "DB_VERSION", dbmod.DB_VERSION - 1)
    raw = bytearray(path.read_bytes())
    i = raw.index(b"header.npy") + 200
    raw[i:i + 8] = b"XXXXXXXX"
    bad = tmp_path / "bad.npz"
    bad.write_bytes(bytes(raw))
    with pytest.raises(KinectSynthError, match="bad.npz"):
        MotionDatabase.load(bad)


def test_bad_file_is_skipped_with_its_name(files, tmp_path):
    good = files[0]
    (tmp_path / good.name).write_bytes(good.read_bytes())
    (tmp_path / "HDM_bd.asf").write_bytes((good.parent / "HDM_bd.asf").read_bytes())
    bad = tmp_path / "HDM_bd_broken_001_120.amc"
    bad.write_text(":FULLY-SPECIFIED\n:DEGREES\n1\nroot 1 2 3 4 5 6\nnosuchbone 1 2 3\n")
    db = MotionDatabase.build([tmp_path])
    assert db.n_clips == 1
    assert len(db.meta["warnings"]) == 1 and "HDM_bd_broken_001_120.amc:5" in db.meta["warnings"][0]
    with pytest.raises(KinectSynthError, match="nosuchbone"):
        MotionDatabase.build([tmp_path], strict=True)


def test_cancel_and_exclude(files):
    with pytest.raises(BuildCancelled):
        MotionDatabase.build(files, cancel=lambda: True)
    db = MotionDatabase.build(files, exclude=[files[0]])
    assert str(files[0]) not in db.clip_sources
    assert db.meta["excluded"] == [str(files[0])]


def test_missing_sources_are_clear(tmp_path):
    with pytest.raises(KinectSynthError, match="does not exist"):
        MotionDatabase.build([tmp_path / "nope"])
    with pytest.raises(KinectSynthError, match="no motion files"):
        MotionDatabase.build([tmp_path])
    for build in (MotionDatabase.build, lambda s: MotionDatabase.load_or_build(s, cache=tmp_path)):
        with pytest.raises(KinectSynthError, match=r"^no database sources: give folders or files of motion clips"):
            build([])
        # the sources named (load_or_build named the files found in them: none, an empty list)
        with pytest.raises(KinectSynthError, match=f"^no motion files \\(.bvh, .amc\\) in the database sources: {tmp_path}$"):
            build([tmp_path])


def test_default_database_loads(default_db):
    db = default_db
    assert db.n_clips > 200 and len(db) > 10000
    assert not db.meta["warnings"]


def test_no_readable_file_says_why(files, tmp_path):
    (tmp_path / "HDM_bd.asf").write_bytes((files[0].parent / "HDM_bd.asf").read_bytes())
    bad = tmp_path / "HDM_bd_broken_001_120.amc"
    bad.write_text(":FULLY-SPECIFIED\n:DEGREES\n1\nroot 1 2 3 4 5 6\nnosuchbone 1 2 3\n")
    with pytest.raises(KinectSynthError, match=r"none of the 1 motion file\(s\) .* could be read: .*"
                                               r"HDM_bd_broken_001_120.amc:5"):
        MotionDatabase.build([tmp_path])


# numpy's savez leaves its zip writer to the garbage collector when interrupted, which then cannot close it
@pytest.mark.filterwarnings("ignore::pytest.PytestUnraisableExceptionWarning")
def test_a_cache_save_that_fails_or_is_interrupted_leaves_no_temporary_file(db, tmp_path, monkeypatch):
    """A cache is written to a temporary file beside it, then renamed over it. A save that fails (here the
    process's file size limit, as a full disk would) or is interrupted (a real SIGINT mid-write: Ctrl-C, or
    the batch's SIGTERM, which it turns into the same KeyboardInterrupt) removes that file and leaves the
    cache that was there as it was."""
    import signal
    import subprocess
    import sys
    from pathlib import Path

    root = Path(__file__).resolve().parents[1]
    cache = tmp_path / "motiondb.npz"
    db.save(cache, key="old")
    before = cache.read_bytes()
    assert len(before) > 300_000  # larger than the size limit below: the save fails part way
    code = ("import resource, signal, sys\n"
            "from kinect_synth_addon.core.database import MotionDatabase\n"
            "db = MotionDatabase.load(sys.argv[1])\n"
            "signal.signal(signal.SIGXFSZ, signal.SIG_IGN)\n"  # a write past the limit fails with EFBIG
            "resource.setrlimit(resource.RLIMIT_FSIZE, (100_000, resource.RLIM_INFINITY))\n"
            "db.save(sys.argv[1], key='new')\n")
    r = subprocess.run([sys.executable, "-c", code, str(cache)], cwd=root, capture_output=True, text=True,
                       timeout=120)
    assert r.returncode == 1 and "OSError: [Errno 27] File too large" in r.stderr, r.stderr
    assert sorted(p.name for p in tmp_path.iterdir()) == ["motiondb.npz"]
    assert cache.read_bytes() == before

    real_open = open

    class SigintMidWrite:  # the file the save writes, with a real SIGINT sent to this process after 100 kB
        def __init__(self, *args):
            self.f, self.n = real_open(*args), 0

        def write(self, data):
            self.n += len(data)
            if self.n > 100_000:
                os.kill(os.getpid(), signal.SIGINT)
            return self.f.write(data)

        def __getattr__(self, name):
            return getattr(self.f, name)

        def __enter__(self):
            return self

        def __exit__(self, *exc):
            self.f.close()

    monkeypatch.setattr(dbmod, "open", SigintMidWrite, raising=False)
    with pytest.raises(KeyboardInterrupt):
        db.save(cache, key="new")
    assert sorted(p.name for p in tmp_path.iterdir()) == ["motiondb.npz"]
    assert cache.read_bytes() == before
    monkeypatch.undo()
    db.save(cache, key="new")  # uninterrupted, it is replaced
    assert MotionDatabase.load(cache, key="new").clip_names == db.clip_names


def test_the_temporary_file_of_a_killed_save_is_removed_when_the_cache_folder_is_next_written(db, tmp_path, capfd):
    """A save killed mid-write (kill -9; a SIGTERM outside the batch) runs no clean-up: its temporary file
    stayed beside the cache for good.  The next save into the folder removes it, silently, as it does any save
    temporary whose process (the pid in its name) is gone; never one of a live process, which may be saving
    right now, nor a file whose name a save does not write."""
    import signal
    import subprocess
    import sys
    import warnings
    from pathlib import Path

    root = Path(__file__).resolve().parents[1]
    cache = tmp_path / "motiondb-k.npz"
    db.save(cache, key="k")
    code = ("import sys, time\n"
            "from kinect_synth_addon.core import database as dbmod\n"
            "db = dbmod.MotionDatabase.load(sys.argv[1])\n"
            "real_open = open\n"
            "class Stalls:\n"  # the file the save writes, stalled after 100 kB: the parent kills it there
            "    def __init__(self, *a): self.f, self.n = real_open(*a), 0\n"
            "    def write(self, data):\n"
            "        self.n += len(data)\n"
            "        if self.n > 100_000:\n"
            "            self.f.flush(); print('mid-write', flush=True); time.sleep(120)\n"
            "        return self.f.write(data)\n"
            "    def __getattr__(self, name): return getattr(self.f, name)\n"
            "    def __enter__(self): return self\n"
            "    def __exit__(self, *exc): self.f.close()\n"
            "dbmod.open = Stalls\n"
            "db.save(sys.argv[1], key='new')\n")
    killed = subprocess.Popen([sys.executable, "-c", code, str(cache)], cwd=root, stdout=subprocess.PIPE, text=True)
    live = subprocess.Popen([sys.executable, "-c", "import time; time.sleep(120)"])
    try:
        assert killed.stdout.readline().strip() == "mid-write"
        killed.send_signal(signal.SIGKILL)
        killed.wait(timeout=30)
        left = [p.name for p in tmp_path.iterdir() if p.name.endswith(".tmp")]
        assert len(left) == 1 and left[0].startswith(f"motiondb-k.npz.{killed.pid}."), left
        assert (tmp_path / left[0]).stat().st_size > 0  # half a cache
        kept = [f"motiondb-k.npz.{live.pid}.140234.tmp",  # a live process's save, maybe being written now
                f"motiondb-other.npz.{os.getpid()}.1.tmp",  # this process's own
                f"notes.npz.{killed.pid}.1.tmp",  # not a name a save here writes
                f"motiondb-k.npz.{killed.pid}.tmp"]
        for name in kept:
            (tmp_path / name).write_bytes(b"partial")
        with warnings.catch_warnings():
            warnings.simplefilter("error")
            db.save(tmp_path / "motiondb-other.npz", key="other")  # another cache into the same folder
        assert sorted(p.name for p in tmp_path.iterdir()) == sorted(
            ["motiondb-k.npz", "motiondb-other.npz", *kept])
        assert capfd.readouterr() == ("", "")  # nothing said
        assert MotionDatabase.load(cache, key="k").clip_names == db.clip_names  # the killed save's cache as it was
    finally:
        for p in (killed, live):
            p.kill()
            p.wait(timeout=30)


def _cache_with(path, change):
    """The cache file at ``path`` rewritten with ``change(arrays)`` applied (``arrays["header"]`` as a dict,
    or a value to store as it is)."""
    import io
    import json

    with np.load(path) as z:
        arrays = {k: z[k] for k in z.files}
    arrays["header"] = json.loads(str(arrays["header"]))
    change(arrays)
    if isinstance(arrays.get("header"), (dict, list)):
        arrays["header"] = np.array(json.dumps(arrays["header"]))
    buf = io.BytesIO()
    np.savez(buf, **arrays)
    return buf.getvalue()


def _set(name, value):
    return lambda a: a.__setitem__(name, value)


def _header(change):
    return lambda a: change(a["header"])


def test_random_damage_to_the_cache_is_refused_then_rebuilt(tmp_path):
    """A cache truncated, with bytes flipped, or holding the wrong arrays or header (a half-copied file,
    a disk error, another version's layout) is refused with an error naming it, never a raw exception
    nor a database of the wrong shape; load_or_build rebuilds it from the sources."""
    from fuzz import expect_clear

    src = [require_data("mocap", "cmu", "asfamc", "49_18.amc")]
    cache = tmp_path / "motiondb.npz"
    db = MotionDatabase.load_or_build(src, cache=cache)
    key = MotionDatabase.load(cache).meta["cache_key"]
    data = cache.read_bytes()
    N, C = len(db), db.n_clips
    rng = np.random.default_rng(20250401)
    cases = [("truncated", data[:int(n)]) for n in rng.integers(0, len(data), 12)]
    for _ in range(12):
        b = bytearray(data)
        for pos in rng.integers(0, len(b), 3):
            b[pos] ^= 1 << int(rng.integers(0, 8))
        cases.append(("bits flipped", bytes(b)))
    heads = [i for i in range(len(data) - 4) if data[i:i + 4] in (b"PK\x03\x04", b"PK\x01\x02", b"\x93NUM")]
    for _ in range(12):  # the zip's and the arrays' headers
        b = bytearray(data)
        at = heads[int(rng.integers(0, len(heads)))] + int(rng.integers(0, 120))
        b[at:at + 2] = bytes(rng.integers(0, 256, 2).tolist())
        cases.append(("header bytes", bytes(b[:len(data)])))
    wrong = [
        ("empty", b""), ("text", b"not a cache"), ("a pickle", b"\x80\x04K\x01."),
        ("no rotvecs", _cache_with(cache, lambda a: a.pop("rotvecs"))),
        ("no header", _cache_with(cache, lambda a: a.pop("header"))),
        ("rotvecs of 28 joints", _cache_with(cache, _set("rotvecs", np.zeros((N, 28, 3), np.float32)))),
        ("rotvecs short", _cache_with(cache, _set("rotvecs", np.zeros((N - 5, 29, 3), np.float32)))),
        ("rotvecs NaN", _cache_with(cache, _set("rotvecs", np.full((N, 29, 3), np.nan, np.float32)))),
        ("rotvecs as text", _cache_with(cache, _set("rotvecs", np.full((N, 29, 3), "a")))),
        ("features flat", _cache_with(cache, _set("features", np.zeros((N, 3), np.float32)))),
        ("root height 2-D", _cache_with(cache, _set("root_height", np.zeros((N, 2), np.float32)))),
        ("clip starts as text", _cache_with(cache, _set("clip_starts", np.array(["a"] * C)))),
        ("clip past the end", _cache_with(cache, _set("clip_stops", db.clip_stops + 100))),
        ("clip skeleton missing", _cache_with(cache, _set("clip_skeleton", db.clip_skeleton + 5))),
        ("header not JSON", _cache_with(cache, _set("header", np.array("{not json")))),
        ("header a list", _cache_with(cache, _set("header", [1, 2]))),
        ("header numbers", _cache_with(cache, _set("header", np.arange(3)))),
        ("no fps", _cache_with(cache, _header(lambda h: h.pop("fps")))),
        ("fps text", _cache_with(cache, _header(lambda h: h.__setitem__("fps", "x")))),
        ("no skeletons", _cache_with(cache, _header(lambda h: h.pop("skeletons")))),
        ("skeleton short", _cache_with(cache, _header(lambda h: h.__setitem__("skeletons", [{"offsets": [1, 2]}])))),
        ("skeleton null", _cache_with(cache, _header(lambda h: h.__setitem__("skeletons", [None])))),
        ("clip names missing", _cache_with(cache, _header(lambda h: h.__setitem__("clip_names", [])))),
        ("meta a list", _cache_with(cache, _header(lambda h: h.__setitem__("meta", [])))),
    ]
    p = tmp_path / "damaged.npz"
    for kind, content in cases + wrong:
        p.write_bytes(content)
        got = expect_clear(lambda: MotionDatabase.load(p, key=key), p, kind)
        if got is not None:  # bytes the zip does not read (its comment, padding): the same database
            assert (kind, np.array_equal(got.rotvecs, db.rotvecs)) == (kind, True)
            assert (kind, got.clip_names, len(got.skeletons)) == (kind, db.clip_names, len(db.skeletons))
    for kind in ("truncated", "no header", "rotvecs NaN", "skeleton null", "clip skeleton missing"):
        p.write_bytes(dict(cases + wrong)[kind])  # (the last truncation)
        rebuilt = expect_clear(lambda: MotionDatabase.load_or_build(src, cache=p), p, kind)
        assert rebuilt is not None and not rebuilt.meta["from_cache"], kind
        assert np.array_equal(rebuilt.rotvecs, db.rotvecs)
        assert MotionDatabase.load_or_build(src, cache=p).meta["from_cache"]  # the good cache written over it
