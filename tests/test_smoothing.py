"""Zero-phase smoothing for baking (core/smoothing.py) on real clips."""

import numpy as np
import pytest

from kinect_synth_addon.core.control import control_signal_from_motion
from kinect_synth_addon.core.graph import NeighbourGraph
from kinect_synth_addon.core.metrics import jitter
from kinect_synth_addon.core.motion import load_motion
from kinect_synth_addon.core.smoothing import (FixedLagPoseSmoother, noise_level, rts_smooth, smooth_poses,
                                               smooth_signal)
from kinect_synth_addon.core.synthesis import LiveSmoother, Synthesizer

from engine_data import held_out_clips, small_db


@pytest.fixture(scope="module")
def clip():
    return load_motion(held_out_clips()[0]).resampled(30)


def _err_cm(a, b):
    ok = np.isfinite(a).all(axis=-1) & np.isfinite(b).all(axis=-1)
    return float(np.linalg.norm(a - b, axis=-1)[ok].mean() * 100)


def test_noise_level_is_measured_from_the_signal(clip):
    clean = control_signal_from_motion(clip, fps=None)
    noisy = control_signal_from_motion(clip, fps=None, noise_cm=2.0, seed=1)
    T = len(clean)
    assert noise_level(clean.positions.reshape(T, -1)) * 100 < 0.3
    assert 1.6 < noise_level(noisy.positions.reshape(T, -1)) * 100 < 2.4


def test_clean_signal_passes_untouched(clip):
    clean = control_signal_from_motion(clip, fps=None)
    assert smooth_signal(clean) is clean


def test_noisy_signal_is_smoothed_without_lag(clip):
    clean = control_signal_from_motion(clip, fps=None)
    noisy = control_signal_from_motion(clip, fps=None, noise_cm=2.0, seed=1)
    out = smooth_signal(noisy)
    raw_err = _err_cm(noisy.positions, clean.positions)
    err = _err_cm(out.positions, clean.positions)
    assert err < 0.8 * raw_err  # 2 cm noise: about 0.75x with the default (measured best for the solve)
    # zero phase: the residual does not correlate with the velocity (a causal filter's lag would)
    v = np.gradient(clean.positions, axis=0)
    res = out.positions - clean.positions
    lagged = np.roll(clean.positions, 2, axis=0) - clean.positions
    assert abs(np.sum(res[5:-5] * v[5:-5])) < 0.2 * abs(np.sum(lagged[5:-5] * v[5:-5]))


def test_short_dropouts_are_bridged_with_low_confidence(clip):
    clean = control_signal_from_motion(clip, fps=None)
    noisy = control_signal_from_motion(clip, fps=None, noise_cm=2.0, dropout=0.1, seed=3)
    dropped = noisy.confidence == 0
    assert dropped.any()
    out = smooth_signal(noisy, max_gap=15)
    bridged = dropped & (out.confidence > 0)
    # exactly the gaps of at most 15 frames between two sightings are bridged
    for j in range(dropped.shape[1]):
        seen = np.flatnonzero(~dropped[:, j])
        for a, b in zip(seen[:-1], seen[1:]):
            if b - a > 1:
                assert bridged[a + 1:b, j].all() == (b - a - 1 <= 15)
    assert bridged.any() and not bridged.all()
    assert np.all(out.confidence[bridged] < 1.0)
    assert np.isfinite(out.positions[bridged]).all()
    # better than holding the last seen position through the gap
    hold = noisy.positions.copy()
    for t in range(1, len(hold)):
        hold[t, dropped[t]] = hold[t - 1, dropped[t]]
    assert _err_cm(out.positions[bridged], clean.positions[bridged]) < 0.8 * _err_cm(hold[bridged],
                                                                                    clean.positions[bridged])
    # what was measured stays measured
    assert np.array_equal(out.confidence[~dropped], noisy.confidence[~dropped])


def test_rts_handles_missing_samples_and_first_sight():
    t = np.arange(60, dtype=float)
    z = np.stack([0.01 * t, np.sin(t / 9.0)], axis=1)
    ok = np.ones_like(z, dtype=bool)
    ok[:10, 1] = False  # a channel seen late
    ok[30:35, 0] = False  # a gap
    out, std = rts_smooth(z, ok, 1e-4, 0.01)
    assert np.abs(out[:, 0] - z[:, 0]).max() < 1e-3  # a straight line bridged exactly
    assert np.abs(out[10:, 1] - z[10:, 1]).max() < 0.01
    assert np.all(std[30:35, 0] > std[20, 0])  # less certain inside the gap


def test_smooth_poses_keeps_a_clean_motion_and_removes_wobble(clip):
    rng = np.random.default_rng(0)
    root, rv = clip.root_pos, clip.rotvecs
    sk = clip.skeleton
    P = sk.fk(root, rv)
    r2, v2 = smooth_poses(root, rv)
    assert _err_cm(sk.fk(r2, v2), P) < 0.5  # the real motion survives
    wob = rv + rng.normal(0, np.radians(2.0), rv.shape)
    r3, v3 = smooth_poses(root, wob)
    assert _err_cm(sk.fk(r3, v3), P) < 0.6 * _err_cm(sk.fk(root, wob), P)
    assert jitter(sk.fk(r3, v3)) < 0.3 * jitter(sk.fk(root, wob))


def test_baking_a_noisy_take_is_smoother_and_no_less_accurate(tmp_path_factory, clip):
    db = small_db(tmp_path_factory.mktemp("db"))
    graph = NeighbourGraph.build(db.rotvecs.reshape(len(db), -1), db.clip_stops)
    seq = control_signal_from_motion(clip, fps=None, noise_cm=2.0, dropout=0.1, seed=5)
    syn = Synthesizer(db, performer=clip.skeleton, graph=graph)
    live = syn.run(seq)
    bake = syn.run(seq, smooth=True)
    assert bake.meta["smoothed"] and not live.meta["smoothed"]
    sk = clip.skeleton
    gt = sk.fk(clip.root_pos, clip.rotvecs)

    def mpjpe(m):
        P = sk.fk(m.root_pos, m.rotvecs)
        return _err_cm(P - P[:, :1], gt - gt[:, :1])

    j_live, j_bake, j_gt = (jitter(sk.fk(m.root_pos, m.rotvecs)) for m in (live, bake, clip))
    assert j_bake < 0.5 * j_live
    assert j_bake < 2.0 * j_gt
    assert mpjpe(bake) <= mpjpe(live)


def test_fixed_lag_is_the_exact_smoothed_estimate(clip):
    rng = np.random.default_rng(2)
    T = len(clip)
    root = clip.root_pos + rng.normal(0, 0.01, (T, 3))
    rv = clip.rotvecs + rng.normal(0, np.radians(2.0), (T, 29, 3))
    lag = 3
    sm = FixedLagPoseSmoother(29, lag)
    out = []
    for t in range(T):
        r = sm.push(root[t], rv[t], t)
        if t < lag:
            assert r is None
        else:
            assert r[2] == t - lag
            out.append(r)
            if t in (10, 40):  # the smoothed estimate of frame t - lag given frames 0..t
                rr, vv = smooth_poses(root[:t + 1], rv[:t + 1], noise_deg=2.0, noise_cm=0.7)
                assert np.allclose(r[0], rr[t - lag], atol=1e-9)
                assert np.allclose(_quat_dist(r[1], vv[t - lag]), 0, atol=1e-6)
    tail = sm.flush()
    assert [x[2] for x in tail] == list(range(T - lag, T))
    rr, vv = smooth_poses(root, rv, noise_deg=2.0, noise_cm=0.7)
    assert np.allclose(tail[-1][0], rr[-1], atol=1e-9)  # the last frame: the full smoother's
    # a short take is flushed whole
    sm = FixedLagPoseSmoother(29, 5)
    assert sm.push(root[0], rv[0], 0) is None and [x[2] for x in sm.flush()] == [0]


def _quat_dist(a, b):
    from kinect_synth_addon.core.rotations import rotvec_to_matrix

    Ra, Rb = rotvec_to_matrix(a), rotvec_to_matrix(b)
    return np.abs(Ra - Rb).max()


def test_live_smoother_on_a_noisy_take(tmp_path_factory, clip):
    db = small_db(tmp_path_factory.mktemp("db"))
    graph = NeighbourGraph.build(db.rotvecs.reshape(len(db), -1), db.clip_stops)
    seq = control_signal_from_motion(clip, fps=None, noise_cm=2.0, dropout=0.1, seed=5)
    syn = Synthesizer(db, performer=clip.skeleton, graph=graph)
    raw = [syn.step(seq.frame(i)) for i in range(len(seq))]
    syn.reset()
    live = LiveSmoother(syn.step, lag=2)
    out = [p for p in (live.step(seq.frame(i)) for i in range(len(seq))) if p is not None] + live.flush()
    assert [p.timestamp for p in out] == [p.timestamp for p in raw]  # every frame, in order, its own time
    sk = clip.skeleton
    P_raw = sk.fk(np.array([p.root_pos for p in raw]), np.array([p.rotvecs for p in raw]))
    P_live = sk.fk(np.array([p.root_pos for p in out]), np.array([p.rotvecs for p in out]))
    gt = sk.fk(clip.root_pos, clip.rotvecs)
    assert jitter(P_live) < 0.5 * jitter(P_raw)
    assert _err_cm(P_live - P_live[:, :1], gt - gt[:, :1]) <= _err_cm(P_raw - P_raw[:, :1], gt - gt[:, :1])


def test_bake_refit_keeps_the_body_on_the_control_joints(tmp_path_factory, clip):
    from kinect_synth_addon.core.naming import PAPER_SIX

    db = small_db(tmp_path_factory.mktemp("db"))
    graph = NeighbourGraph.build(db.rotvecs.reshape(len(db), -1), db.clip_stops)
    seq = control_signal_from_motion(clip, fps=None)
    sk = clip.skeleton
    gt = sk.sensor_points(clip.root_pos, clip.rotvecs, PAPER_SIX)
    ctrl = {}
    for deg in (0.0, 3.0):
        out = Synthesizer(db, performer=sk, graph=graph, smooth_refit_deg=deg).run(seq, smooth=True)
        ctrl[deg] = _err_cm(sk.sensor_points(out.root_pos, out.rotvecs, PAPER_SIX), gt)
        assert jitter(sk.fk(out.root_pos, out.rotvecs)) < 2.0 * jitter(sk.fk(clip.root_pos, clip.rotvecs))
    assert ctrl[3.0] < 0.85 * ctrl[0.0]
