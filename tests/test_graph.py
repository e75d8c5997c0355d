import numpy as np
import pytest

from kinect_synth_addon.core.graph import NeighbourGraph

from engine_data import small_db


@pytest.fixture(scope="module")
def setup(tmp_path_factory):
    db = small_db(tmp_path_factory.mktemp("db"))
    X = db.rotvecs.reshape(len(db), -1).astype(np.float32)
    return db, X, NeighbourGraph.build(X, db.clip_stops, eps=5.0, max_degree=24, temporal=3)


def test_edges_are_close_poses_or_successors(setup):
    db, X, g = setup
    clip_of = db.frame_clip(np.arange(len(db)))
    rng = np.random.default_rng(0)
    for i in rng.choice(len(db), 300, replace=False):
        nb = g.neighbours(i)
        assert i not in nb
        succ = (nb > i) & (nb <= i + 3) & (clip_of[nb] == clip_of[i])
        d = np.abs(X[nb] - X[i]).sum(axis=1)
        assert np.all((d < 5.0) | succ)
        # successors in the same clip are always there, and none past the clip's end
        want = np.arange(i + 1, min(i + 4, db.clip_stops[clip_of[i]]))
        assert set(want) <= set(nb)
        assert not np.any((nb > i) & (nb <= i + 3) & (clip_of[nb] != clip_of[i]))


def test_recall_against_brute_force(setup):
    db, X, g = setup
    rng = np.random.default_rng(1)
    found = total = 0
    for i in rng.choice(len(db), 200, replace=False):
        d = np.abs(X - X[i]).sum(axis=1)
        d[i] = np.inf
        true = np.flatnonzero(d < 5.0)
        true = true[np.argsort(d[true])][:24]  # the degree cap keeps the closest
        found += len(set(true) & set(g.neighbours(i)))
        total += len(true)
    assert total > 0 and found / total > 0.8


def test_save_load(setup, tmp_path):
    _, _, g = setup
    g.save(tmp_path / "g.npz")
    h = NeighbourGraph.load(tmp_path / "g.npz")
    assert np.array_equal(h.indptr, g.indptr) and np.array_equal(h.indices, g.indices)
    hood = h.neighbourhood([5, 6])
    assert set(hood) >= {5, 6} | set(h.neighbours(5))
