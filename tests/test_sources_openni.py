"""OpenNI2 through the real native library, in worker processes.

Needs libOpenNI2 (Debian: libopenni2-0) and the ``openni`` package; skipped
when they are missing, failed under CI=1.  Every Dummy device runs in its
own process (one Dummy per process), every wait has a timeout.
"""

import os
import subprocess
import sys
import textwrap
import time
from pathlib import Path

import numpy as np
import pytest

from kinect_synth_addon.sources import openni_device as od
from kinect_synth_addon.sources.nite import NiTE2NotAvailableError, find_nite2, nite_to_kinect_v1
from kinect_synth_addon.sources.oni import OniReader, encode_16z, write_oni
from kinect_synth_addon.sources.openni_device import (OpenNI2NotFoundError, OpenNI2Source, OpenNI2TimeoutError,
                                                      OpenNI2WorkerCrashed, play_oni)
from tests.conftest import require_data

# worker/leak checks read /proc; the native-library paths are those of Linux packages
pytestmark = pytest.mark.skipif(not sys.platform.startswith("linux"), reason="Linux-only checks (/proc, .so)")


def _native():
    try:
        od.check_openni_package()
        return od.find_openni2()
    except od.OpenNI2Error as e:
        if os.environ.get("CI"):
            pytest.fail(f"OpenNI2 missing under CI: {e}")
        pytest.skip(str(e))


@pytest.fixture(scope="module")
def native():
    return _native()


@pytest.fixture(scope="module")
def depth_frames():
    files = sorted(require_data("depth", "skeltrack").glob("depth-data-*"))
    return np.stack([np.fromfile(f, dtype="<u2").reshape(480, 640) for f in files])


TS = (np.arange(12) * 33333 + 1000).astype(np.int64)


@pytest.fixture(scope="module")
def fixtures(tmp_path_factory, depth_frames):
    d = tmp_path_factory.mktemp("oni")
    return {c: write_oni(d / f"take_{c}.oni", depth_frames, TS, depth_codec=c, fov=(1.0145, 0.7898))
            for c in ("NONE", "16zT")}


def _children():
    """Live child processes of this process (Linux /proc)."""
    me = str(os.getpid())
    kids = []
    for p in Path("/proc").iterdir():
        if not p.name.isdigit():
            continue
        try:
            stat = (p / "stat").read_text()
        except OSError:
            continue
        fields = stat.rsplit(")", 1)[1].split()
        if fields[1] == me and fields[0] != "Z":
            kids.append(int(p.name))
    return kids


def _nfds():
    return len(os.listdir("/proc/self/fd"))


# -- (b) our files through the real OpenNI2 ---------------------------------------------


@pytest.mark.parametrize("codec", ["NONE", "16zT"])
def test_our_files_play_exactly_in_openni2(native, fixtures, depth_frames, codec):
    frames, ts, info = play_oni(fixtures[codec])
    assert info["is_file"] and info["frames"] == 12 and (info["width"], info["height"]) == (640, 480)
    assert info["fov"] == pytest.approx((1.0145, 0.7898), abs=1e-6)  # xnFOV read back by OpenNI2
    assert frames.shape == (12, 480, 640)
    assert np.array_equal(frames, depth_frames)
    assert np.array_equal(ts, TS)


def test_stepping_source_frames_and_restart(native, fixtures, depth_frames):
    with OpenNI2Source(file=fixtures["16zT"]) as src:
        assert src.stepping and src.intrinsics.width == 640
        assert src.intrinsics.fov_h == pytest.approx(1.0145, abs=1e-6)
        first = [src.read_next(timeout=10) for _ in range(3)]
        assert [f.frame_index for f in first] == [0, 1, 2]
        assert np.isnan(first[0].positions).all() and not first[0].confidence.any()
        src.restart()  # reopens: OpenNI2's seek is broken
        again = list(src.iter_frames())
        assert len(again) == 12 and np.array_equal(again[0].depth, depth_frames[0])
        assert [round(f.timestamp * 1e6) for f in again] == list(TS)
        assert src.read_next(timeout=5) is None and src.finished
        # read_latest never blocks, and returns None at the end
        t = time.monotonic()
        assert src.read_latest() is None and time.monotonic() - t < 0.5


# -- (c) OpenNI2's own recorder, read by our reader -----------------------------------

RECORD_HELPER = textwrap.dedent("""
    import sys, os, time, numpy as np
    from openni import openni2
    openni2._dll_name = sys.argv[2]
    openni2.initialize(sys.argv[1])
    src, out, nmax = sys.argv[3], sys.argv[4], int(sys.argv[5])
    if src == "Dummy":
        dev = openni2.Device(b"Dummy")
    else:
        dev = openni2.Device.open_file(src.encode())
    stream = dev.create_depth_stream()
    if src != "Dummy":
        pb = openni2.PlaybackSupport(dev)
        pb.set_speed(-1.0)
        pb.set_repeat_enabled(False)
    rec = openni2.Recorder(out.encode())
    rec.attach(stream, False)
    rec.start()
    time.sleep(0.3)  # start() is handled by the recorder's thread; frames before it are not recorded
    stream.start()
    frames = []
    while len(frames) < nmax:
        if openni2.wait_for_any_stream([stream], 5.0) is None:
            break
        f = stream.read_frame()
        frames.append(np.ctypeslib.as_array(f.get_buffer_as_uint16()).reshape(f.height, f.width).copy())
        f.close()
    # the recorder writes from its own thread: let it catch up before stopping
    # (a file size that stops growing)
    size, t0 = -1, time.time()
    while time.time() - t0 < 5:
        time.sleep(0.25)
        new = os.path.getsize(out) if os.path.exists(out) else 0
        if new == size:
            break
        size = new
    rec.stop()
    rec.close()
    np.save(out + ".npy", np.stack(frames))
    stream.stop(); stream.close(); dev.close()
    sys.stdout.flush()
    os._exit(0)  # no oniShutdown: the Dummy driver crashes in it
""")


def _openni_record(native, src, out, n):
    lib_dir, lib_name = native
    for attempt in range(2):  # OpenNI2's recorder thread segfaults now and then under load (seen once in
        # ~20 runs, with the other core busy): a crash by signal gets one more run; any other failure does not
        proc = subprocess.run([sys.executable, "-c", RECORD_HELPER, lib_dir, lib_name, str(src), str(out), str(n)],
                              capture_output=True, text=True, timeout=60)
        if proc.returncode >= 0:
            break
    assert proc.returncode == 0, (proc.returncode, proc.stderr[-2000:])
    return np.load(str(out) + ".npy")


def test_openni2_recorder_from_playback_of_our_file(native, fixtures, depth_frames, tmp_path):
    out = tmp_path / "openni_rec.oni"
    delivered = _openni_record(native, fixtures["NONE"], out, 12)
    assert np.array_equal(delivered, depth_frames)
    with OniReader(out, strict=True) as r:
        d = r.depth
        assert len(d) == 12 == d.header_frames and d.codec_name == "16zT" and (d.width, d.height) == (640, 480)
        assert d.fov == pytest.approx((1.0145, 0.7898), abs=1e-6)
        for i in range(12):
            assert np.array_equal(r.read_depth(i), delivered[i])
            assert r.payload(d, i) == encode_16z(delivered[i])  # our encoder: byte-identical
        # OpenNI2's recorder rebases time to 0 and keeps the intervals
        assert np.array_equal(np.diff(d.timestamps.astype(np.int64)), np.diff(TS)) and d.timestamps[0] == 0


def test_openni2_recorder_from_dummy(native, tmp_path):
    out = tmp_path / "dummy_rec.oni"
    delivered = _openni_record(native, "Dummy", out, 15)
    with OniReader(out, strict=True) as r:
        d = r.depth
        assert (d.width, d.height) == (320, 240) and d.codec_name == "16zT"
        assert d.cropping is None  # why OpenNI2 cannot replay this file (plays zero frames)
        assert len(d) >= 15
        for i in range(15):
            assert np.array_equal(r.read_depth(i), delivered[i])
            assert r.payload(d, i) == encode_16z(delivered[i])


# -- (d) the Dummy live path --------------------------------------------------------------


def test_dummy_live_frames_reach_consumer(native):
    with OpenNI2Source(uri="Dummy") as src:
        assert not src.stepping and src.info["is_file"] is False
        assert (src.intrinsics.width, src.intrinsics.height) == (320, 240)
        assert src.info["fov_from_device"] is False  # Dummy has no FOV: PS1080 default used
        got, t0 = [], time.monotonic()
        while time.monotonic() - t0 < 1.0:
            t = time.monotonic()
            f = src.read_latest()
            assert time.monotonic() - t < 0.25  # never blocks
            if f is not None:
                got.append(f)
            time.sleep(0.005)
    assert 10 < len(got) <= 40
    assert all(f.depth.shape == (240, 320) and f.depth.dtype == np.uint16 for f in got)
    ts = [f.timestamp for f in got]
    assert all(b > a for a, b in zip(ts, ts[1:]))
    assert src.returncode == 0 and src.worker_stats["frames"] >= len(got)


def test_dummy_live_read_new_catches_up_on_a_busy_second(native):
    """A consumer busy for a second (the live worker calibrating the performer): read_new gives every frame
    the device sent meanwhile, oldest first, where read_latest gives only the newest."""
    with OpenNI2Source(uri="Dummy") as src:
        t0 = time.monotonic()
        while not src.read_new() and time.monotonic() - t0 < 5.0:  # the stream is running
            time.sleep(0.005)
        time.sleep(1.0)
        t = time.monotonic()
        got = src.read_new()
        assert time.monotonic() - t < 0.25  # never blocks
        assert 20 <= len(got) <= 40  # the Dummy's 30 fps, none dropped
        ts = [f.timestamp for f in got]
        assert all(0.02 < b - a < 0.05 for a, b in zip(ts, ts[1:]))
        time.sleep(0.5)
        assert src.read_latest() is not None and src.read_new() == []  # read_latest takes the newest, drops the rest


def test_a_recording_played_in_real_time_ends(native, fixtures):
    """An .oni played at its own pace (live mode, as Live's Real Time plays it) ends after its last frame, as
    stepping does: the source is finished, so a live take of it ends by itself."""
    with OpenNI2Source(file=fixtures["16zT"], stepping=False) as src:
        assert not src.stepping
        got, t0 = 0, time.monotonic()
        while not src.finished and time.monotonic() - t0 < 10.0:
            got += len(src.read_new())
            time.sleep(0.005)
        assert src.finished and 0 < got <= 12
        assert src.read_new() == [] and src.read_latest() is None


def test_start_stop_twenty_times_leaks_nothing(native):
    for k in range(20):
        t = time.monotonic()
        src = OpenNI2Source(uri="Dummy", timeout=3.0, open_timeout=15.0)
        src.open()
        deadline = time.monotonic() + 5
        while src.read_latest() is None:
            assert time.monotonic() < deadline, f"cycle {k}: no frame"
            time.sleep(0.005)
        src.close()
        assert time.monotonic() - t < 20
        assert src.returncode == 0
        if k == 1:
            base_fds = _nfds()
    assert _children() == []
    assert _nfds() <= base_fds + 2


# -- (e) bad input ----------------------------------------------------------------------


def test_missing_native_library(tmp_path, native):
    with pytest.raises(OpenNI2NotFoundError, match="not found in the configured redist folder") as ei:
        OpenNI2Source(uri="Dummy", redist=tmp_path).open()
    assert str(tmp_path) in str(ei.value) and "apt-get install libopenni2-0" in str(ei.value)
    fake = tmp_path / od.LIB_NAMES[0]
    fake.write_bytes(b"this is not a shared library")
    with pytest.raises(OpenNI2NotFoundError, match="could not be initialised") as ei:
        OpenNI2Source(uri="Dummy", redist=tmp_path, open_timeout=30).open()
    assert str(fake) in str(ei.value)
    assert _children() == []


def test_versioned_library_through_a_symlink(native, fixtures, depth_frames, tmp_path):
    """Only libOpenNI2.so.0 (no -dev package), reached through a link in the redist folder."""
    lib = Path(native[0]) / native[1]
    real = Path(os.path.realpath(lib))
    (tmp_path / "libOpenNI2.so.0").symlink_to(real)
    assert od.find_openni2(tmp_path) == (str(real.parent), real.name)
    frames, _, _ = play_oni(fixtures["16zT"], redist=tmp_path)
    assert np.array_equal(frames, depth_frames)


def test_missing_recording_and_device(native, tmp_path):
    with pytest.raises(od.OpenNI2Error, match="recording not found"):
        OpenNI2Source(file=tmp_path / "nope.oni").open()
    with pytest.raises(od.OpenNI2Error, match="cannot open device 'NoSuchDevice'"):
        OpenNI2Source(uri="NoSuchDevice").open()
    assert _children() == []


def test_hung_worker_times_out_and_keeps_frames(native):
    src = OpenNI2Source(uri="Dummy", timeout=1.0, _test={"hang_after": 5}, keep_frames=None)
    src.open()
    got, err = [], None
    deadline = time.monotonic() + 15
    while time.monotonic() < deadline:
        try:
            f = src.read_latest()
        except OpenNI2TimeoutError as e:
            err = e
            break
        if f is not None:
            got.append(f)
        time.sleep(0.005)
    assert err is not None, "hang not detected"
    assert "sent nothing for" in str(err) and "after 5 frames" in str(err)
    assert len(err.frames) == len(got) >= 1 and got[-1].frame_index <= 4
    assert [f.frame_index for f in src.frames] == [f.frame_index for f in got]
    with pytest.raises(OpenNI2TimeoutError):  # stays failed
        src.read_latest()
    src.close()
    assert _children() == []


def test_crashed_worker_is_reported(native, fixtures):
    with OpenNI2Source(file=fixtures["16zT"], _test={"crash_after": 4}) as src:
        got = [src.read_next(timeout=10) for _ in range(4)]
        with pytest.raises(OpenNI2WorkerCrashed, match="worker died .*SIGKILL.* after 4 frames") as ei:
            src.read_next(timeout=10)
    assert [f.frame_index for f in ei.value.frames] == [0, 1, 2, 3] == [f.frame_index for f in got]
    assert _children() == []


def test_hung_stepping_worker(native, fixtures):
    with OpenNI2Source(file=fixtures["NONE"], timeout=1.0, _test={"hang_after": 2}) as src:
        assert src.read_next().frame_index == 0 and src.read_next().frame_index == 1
        t = time.monotonic()
        with pytest.raises(OpenNI2TimeoutError, match="after 2 frames"):
            src.read_next()
        assert time.monotonic() - t < 10
    assert _children() == []


# -- (f) recording sessions -----------------------------------------------------------


def test_live_session_recorded_to_oni(native, tmp_path):
    out = tmp_path / "session.oni"
    with OpenNI2Source(uri="Dummy", record_to=out, keep_frames=None) as src:
        got, t0 = [], time.monotonic()
        while time.monotonic() - t0 < 1.0:
            f = src.read_latest()
            if f is not None:
                got.append(f)
            time.sleep(0.002)
    assert len(got) > 10
    with OniReader(out, strict=True) as r:
        d = r.depth
        assert len(d) == src.worker_stats["recorded"] >= got[-1].frame_index + 1
        assert (d.width, d.height) == (320, 240) and d.header_frames == len(d)
        t_first = got[0].timestamp - d.timestamps[got[0].frame_index] / 1e6
        for f in got:
            assert np.array_equal(r.read_depth(f.frame_index), f.depth)
            assert d.timestamps[f.frame_index] / 1e6 == pytest.approx(f.timestamp - t_first, abs=1e-6)


def test_playback_session_recorded_to_oni(native, fixtures, depth_frames, tmp_path):
    out = tmp_path / "copy.oni"
    with OpenNI2Source(file=fixtures["NONE"], record_to=out, record_codec="16zT") as src:
        frames = list(src.iter_frames())
    assert len(frames) == 12
    with OniReader(out, strict=True) as r:
        assert r.depth.codec_name == "16zT" and len(r) == 12
        assert all(np.array_equal(r.read_depth(i), depth_frames[i]) for i in range(12))
        assert np.array_equal(r.depth.timestamps.astype(np.int64), TS - TS[0])
    # and the copy plays in OpenNI2 again, exactly
    again, ts, _ = play_oni(out)
    assert np.array_equal(again, depth_frames)


# -- NiTE2 (not available here: the missing path, for real) ------------------------------


def test_nite2_missing_gives_plain_message(native, tmp_path, monkeypatch):
    monkeypatch.delenv("NITE2_REDIST64", raising=False)
    monkeypatch.delenv("NITE2_REDIST", raising=False)
    with pytest.raises(NiTE2NotAvailableError, match="no NiTE2 redist folder configured") as ei:
        find_nite2(None)
    assert "you can still stream and record depth" in str(ei.value)
    with pytest.raises(NiTE2NotAvailableError, match="NiTE2 skeleton tracking is not available") as ei:
        OpenNI2Source(uri="Dummy", nite=tmp_path).open()
    assert str(tmp_path) in str(ei.value) and "skeleton recordings" in str(ei.value)
    # a NiTE2 library that does not load: the worker reports it the same way
    (tmp_path / "libNiTE2.so").write_bytes(b"not a library")
    with pytest.raises(NiTE2NotAvailableError, match="not available") as ei:
        OpenNI2Source(uri="Dummy", nite=tmp_path, open_timeout=30).open()
    assert _children() == []


def test_nite_joints_to_kinect_v1():
    # a performer 2 m in front of the sensor, facing it, unmirrored OpenNI world (mm):
    # x toward the image's right = the performer's left
    nite = np.zeros((15, 3))
    nite[:, 2] = 2000.0
    nite[0, 1] = 700  # head up
    nite[2, 0], nite[3, 0] = 200, -200  # LEFT_SHOULDER at +x, RIGHT at -x
    nite[9, 0], nite[10, 0] = 100, -100  # hips
    nite[9, 1] = nite[10, 1] = -100
    conf = np.ones(15)
    conf[14] = 0.0  # right foot lost
    conf[13] = 0.3  # left foot low confidence
    pos, c = nite_to_kinect_v1(nite, conf)
    from kinect_synth_addon.core.naming import KINECT_V1_JOINTS as J

    i = {n: k for k, n in enumerate(J)}
    assert pos[i["Head"]] == pytest.approx([0, 2.0, 0.7])
    assert pos[i["ShoulderLeft"]][0] == pytest.approx(0.2)  # performer's left is +X in Blender
    assert pos[i["HipCenter"]] == pytest.approx([0, 2.0, -0.1]) and c[i["HipCenter"]] == 0.5
    assert np.isnan(pos[i["FootRight"]]).all() and c[i["FootRight"]] == 0
    assert c[i["FootLeft"]] == 0.5 and c[i["Head"]] == 1.0
    assert np.isnan(pos[i["WristLeft"]]).all()  # NiTE has no wrists
    mpos, _ = nite_to_kinect_v1(nite, conf, mirror=True)
    assert mpos[i["ShoulderLeft"]][0] == pytest.approx(-0.2)


def _nite_user(uid, frame, dx, mirror=False):
    """One user as the worker's NiTE tracker sends it: a real Kinect performer's joints (a UTKinect frame, its
    torso put ``dx`` m sideways of the sensor's centre line) as NiTE's 15 joints in OpenNI world millimetres,
    through nite_to_kinect_v1."""
    from kinect_synth_addon.core.naming import KINECT_V1_JOINTS, NITE_JOINTS, NITE_TO_KINECT_V1

    v1 = {n: k for k, n in enumerate(KINECT_V1_JOINTS)}
    p = np.array([frame.positions[v1[NITE_TO_KINECT_V1[n]]] for n in NITE_JOINTS])
    p = p + [dx - p[:, 0].mean(), 0.0, 0.0]
    mm = np.stack([p[:, 0], p[:, 2], p[:, 1]], axis=1) * 1000.0  # Blender (x, depth, up) -> OpenNI (x, up, depth)
    pos, conf = nite_to_kinect_v1(mm, np.ones(len(NITE_JOINTS)), mirror=mirror)
    return uid, pos, conf


def test_the_nite_user_followed_keeps_the_rig_until_lost_then_the_one_nearest_the_centre(tmp_path):
    """A fake NiTE user stream (the worker's messages) through the source's frame parsing: the first frame's
    user drives the rig; a second person walking in nearer the centre, and listed first, does not take it (it
    did: the first user listed drove the rig); a moment out of sight (0.17 s) gives frames without a skeleton,
    then the same user again; lost for good (over half a second), the user nearest the sensor's centre line
    takes it, not the one listed first or seen longest, and keeps it when the other walks to the centre."""
    from kinect_synth_addon.sources.recordings import load_recording

    seq = load_recording(require_data("kinect", "utkinect", "joints_s01_e01.txt"))
    src = OpenNI2Source(uri="Dummy", nite=tmp_path)  # never opened: only its frame parsing is used

    def users_at(k):
        fr = seq.frame(k)
        one, two, three = _nite_user(1, fr, 0.6), _nite_user(2, fr, 0.0 if k < 60 else 1.1), _nite_user(3, fr, -0.2)
        if k < 10:
            return [one]
        if k < 40 or 45 <= k < 60:
            return [two, one]  # NiTE lists the newcomer first
        if k < 45:
            return [two]  # the performer behind the newcomer for 5 frames
        if k < 90:
            return [two, three]  # the performer has left; a third person stands near the centre
        return [_nite_user(2, fr, 0.0), three]  # the second walks to the very centre

    followed = []
    for k in range(120):
        m = {"index": k, "timestamp": round(k * 1e6 / 30), "frame_id": k + 1, "depth": None,
             "skeletons": users_at(k)}
        f = src._make_frame(m)
        assert f.users == m["skeletons"]
        followed.append(f.user_id if f.confidence.any() else None)
        if f.user_id:
            chosen = next(u for u in m["skeletons"] if u[0] == f.user_id)
            np.testing.assert_array_equal(f.positions, chosen[1])
    assert followed[:40] == [1] * 40
    assert followed[40:45] == [None] * 5 and followed[45:60] == [1] * 15
    lost = 59 + 15  # half a second after the performer was last seen
    assert followed[60:lost] == [None] * 14 and followed[lost:] == [3] * (120 - lost)
    assert src.user_picker.switches == [(pytest.approx(lost / 30), 1, 3)]


def test_the_nite_user_nearest_the_centre_line_is_picked_sideways_mirrored_or_not():
    """The rule's distance is sideways only (the torso's height is left out) and the same mirrored; between two
    as far sideways, the nearer one; a frame of users with nothing tracked picks nobody."""
    from kinect_synth_addon.sources.nite import UserPicker
    from kinect_synth_addon.sources.recordings import load_recording

    fr = load_recording(require_data("kinect", "utkinect", "joints_s01_e01.txt")).frame(0)
    for mirror in (False, True):
        tall = _nite_user(4, fr, 0.3, mirror)
        low = (5, *[a.copy() for a in _nite_user(5, fr, -0.25, mirror)[1:]])
        low[1][:, 2] -= 1.5  # far below the sensor, yet nearer its centre line sideways
        assert UserPicker().pick([tall, low], 0.0)[0] == 5
        far = (6, tall[1] * [-1, 1, 1] + [0.0, 1.0, 0.0], tall[2])  # as far sideways, on the other side, 1 m on
        near = (7, tall[1], tall[2])
        assert UserPicker().pick([far, near], 0.0)[0] == 7
    empty = (8, np.full((20, 3), np.nan), np.zeros(20))
    assert UserPicker().pick([empty], 0.0) is None
