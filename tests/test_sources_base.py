"""RecordingSource: real recordings played frame by frame and paced on a clock."""

import numpy as np
import pytest

from kinect_synth_addon.core.errors import KinectSynthError
from kinect_synth_addon.sources.base import RecordingSource, Source, SourceError
from kinect_synth_addon.sources.utkinect import load_utkinect


class FakeClock:
    def __init__(self):
        self.t = 100.0

    def __call__(self):
        return self.t


@pytest.fixture(scope="module")
def seq(data_root):
    return load_utkinect(data_root / "kinect" / "utkinect" / "joints_s05_e02.txt")


def test_stepping_delivers_every_frame_once(seq):
    src = RecordingSource(seq, realtime=False)
    with pytest.raises(SourceError):
        src.read_latest()
    got = []
    with src:
        while (f := src.read_latest()) is not None:
            got.append(f)
        assert src.finished
    assert not src.is_open
    assert len(got) == len(seq)
    assert [f.frame_index for f in got] == list(range(len(seq)))
    assert np.allclose([f.timestamp for f in got], seq.timestamps)
    assert np.array_equal(np.stack([f.positions for f in got]), seq.positions, equal_nan=True)


def test_realtime_follows_the_clock_and_skips(seq):
    clock = FakeClock()
    src = RecordingSource(seq, realtime=True, clock=clock)
    with src:
        first = src.read_latest()
        assert first.frame_index == 0 and first.timestamp == seq.timestamps[0]
        assert src.read_latest() is None  # nothing new at the same instant
        # advance to 10 s into the take: the newest frame at that time, older ones skipped
        clock.t += 10.0
        f = src.read_latest()
        rel = seq.timestamps - seq.timestamps[0]
        expect = int(np.searchsorted(rel, 10.0, side="right") - 1)
        assert f.frame_index == expect and expect > 10
        assert src.read_latest() is None
        clock.t += 1e6
        last = src.read_latest()
        assert last.frame_index == len(seq) - 1 and src.finished
        assert src.read_latest() is None
        src.rewind()
        assert src.read_latest().frame_index == 0


def test_realtime_speed_and_loop(seq):
    clock = FakeClock()
    duration = seq.timestamps[-1] - seq.timestamps[0]
    with RecordingSource(seq, clock=clock, speed=2.0, loop=True) as src:
        src.read_latest()
        clock.t += duration / 2 + 1e-6  # at double speed: the end of the take
        assert src.read_latest().frame_index == len(seq) - 1
        clock.t += 1.0 / seq.fps  # one more period: the next lap starts
        f = src.read_latest()
        assert f.frame_index == 0 and f.timestamp > seq.timestamps[-1]
        assert not src.finished
    with pytest.raises(KinectSynthError):
        RecordingSource(seq, speed=0)


def test_stepping_loop(seq):
    with RecordingSource(seq, realtime=False, loop=True) as src:
        idx = [src.read_latest().frame_index for _ in range(len(seq) + 2)]
    assert idx[-2:] == [0, 1]


def test_subclass_contract():
    class Counter(Source):
        name = "counter"

        def __init__(self):
            super().__init__()
            self.opened = self.closed = 0

        def _open(self):
            self.opened += 1

        def _read_latest(self):
            return None

        def _close(self):
            self.closed += 1

    c = Counter()
    with c as s:
        assert s is c and c.is_open and c.read_latest() is None
        c.open()  # idempotent
    c.close()
    assert (c.opened, c.closed) == (1, 1) and not c.finished
