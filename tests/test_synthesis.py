import os
import time
from dataclasses import fields

import numpy as np
import pytest

from kinect_synth_addon.core.control import control_signal_from_motion
from kinect_synth_addon.core.errors import KinectSynthError
from kinect_synth_addon.core.graph import NeighbourGraph
from kinect_synth_addon.core.motion import load_motion
from kinect_synth_addon.core.naming import KINECT_V1_JOINTS, PAPER_SIX
from kinect_synth_addon.core.synthesis import (BAKE_QUALITIES, OPTION_RULES, SynthesisParams, Synthesizer,
                                                bake_quality_options, check_smooth_strength, check_synthesis_option,
                                                check_synthesis_options, check_synthesis_params,
                                                parse_synthesis_option)

from engine_data import held_out_clips, small_db


@pytest.fixture(scope="module")
def db(tmp_path_factory):
    return small_db(tmp_path_factory.mktemp("db"))


@pytest.fixture(scope="module")
def graph(db):
    return NeighbourGraph.build(db.rotvecs.reshape(len(db), -1), db.clip_stops)


@pytest.fixture(scope="module")
def clip():
    # a held-out actor (bk is not in the database), resampled to the database rate
    return load_motion(held_out_clips()[0]).resampled(30)


def mpjpe(gt, out):
    Pg = gt.skeleton.fk(gt.root_pos, gt.rotvecs)
    Po = gt.skeleton.fk(out.root_pos, out.rotvecs)
    return np.linalg.norm((Pg - Pg[:, :1]) - (Po - Po[:, :1]), axis=2).mean() * 100


def control_cm(skel, out, gt, joints=PAPER_SIX):
    a = skel.sensor_points(out.root_pos, out.rotvecs, joints)
    b = gt.skeleton.sensor_points(gt.root_pos, gt.rotvecs, joints)
    return np.linalg.norm(a - b, axis=2).mean() * 100


def test_each_method_on_a_held_out_clip(db, graph, clip):
    seq = control_signal_from_motion(clip, fps=None)
    res = {}
    for method in ("nn", "lwr", "local"):
        syn = Synthesizer(db, method=method, performer=clip.skeleton, graph=graph)
        out = syn.run(seq)
        assert len(out) == len(clip) and np.isfinite(out.rotvecs).all()
        res[method] = (mpjpe(clip, out), control_cm(clip.skeleton, out, clip))
    # the local model reaches the control joints; the baselines cannot
    assert res["local"][1] < 3.0
    assert res["local"][1] < 0.5 * res["nn"][1]
    assert res["local"][0] < res["nn"][0] and res["local"][0] < res["lwr"][0]


def test_hard_constraint_mode(db, graph, clip):
    seq = control_signal_from_motion(clip, fps=None)
    nn = Synthesizer(db, method="nn", performer=clip.skeleton, graph=graph).run(seq)
    hard = Synthesizer(db, method="local", solve="hard", performer=clip.skeleton, graph=graph).run(seq)
    assert np.isfinite(hard.rotvecs).all()
    assert control_cm(clip.skeleton, hard, clip) < control_cm(clip.skeleton, nn, clip)


def test_a_database_clip_is_found_exactly(db):
    c = 2
    src = load_motion(db.clip_sources[c]).resampled(30)
    seq = control_signal_from_motion(src, fps=None)
    syn = Synthesizer(db, method="nn", performer=src.skeleton, use_graph=False)
    out = syn.run(seq)
    assert np.nanmax(out.meta["fit_cm"]) < 0.01
    # its own poses, placed on the clip's root trajectory
    assert np.abs(out.root_pos - src.root_pos).max() < 1e-4


def test_streaming_equals_batch(db, graph, clip):
    seq = control_signal_from_motion(clip.slice(0, 60), fps=None, noise_cm=1.0, dropout=0.1, seed=3)
    batch = Synthesizer(db, performer=clip.skeleton, graph=graph).run(seq)
    syn = Synthesizer(db, performer=clip.skeleton, graph=graph)
    poses = [syn.step(f) for f in seq.frames()]
    assert np.array_equal(np.stack([p.rotvecs for p in poses]), batch.rotvecs)
    assert np.array_equal(np.stack([p.root_pos for p in poses]), batch.root_pos)


def test_masked_joints_are_ignored(db, graph, clip):
    seq = control_signal_from_motion(clip.slice(0, 40), fps=None, joints=KINECT_V1_JOINTS)
    hand = KINECT_V1_JOINTS.index("HandLeft")
    seq.confidence[10:30, hand] = 0.0
    moved = control_signal_from_motion(clip.slice(0, 40), fps=None, joints=KINECT_V1_JOINTS)
    moved.confidence[10:30, hand] = 0.0
    moved.positions[10:30, hand] += 0.5  # an untracked joint's position means nothing
    a = Synthesizer(db, performer=clip.skeleton, graph=graph).run(seq)
    b = Synthesizer(db, performer=clip.skeleton, graph=graph).run(moved)
    assert np.array_equal(a.rotvecs, b.rotvecs)
    # and a NaN position with confidence kept is treated as missing too
    nan = control_signal_from_motion(clip.slice(0, 40), fps=None, joints=KINECT_V1_JOINTS)
    nan.positions[10:30, hand] = np.nan
    c = Synthesizer(db, performer=clip.skeleton, graph=graph).run(nan)
    assert np.array_equal(a.rotvecs, c.rotvecs)


def test_dropout_and_total_loss_keep_the_take(db, graph, clip):
    seq = control_signal_from_motion(clip, fps=None, noise_cm=2.0, dropout=0.1, seed=1)
    seq.confidence[20:25] = 0.0  # the sensor lost the performer for five frames
    seq.positions[20:25] = np.nan
    out = Synthesizer(db, performer=clip.skeleton, graph=graph).run(seq)
    assert np.isfinite(out.rotvecs).all() and np.isfinite(out.root_pos).all()
    assert np.array_equal(out.rotvecs[20], out.rotvecs[19])  # held, not broken
    clean = Synthesizer(db, method="nn", performer=clip.skeleton, graph=graph).run(seq)
    assert mpjpe(clip, out) < mpjpe(clip, clean)


def test_joint_sets(db, graph, clip):
    seq = control_signal_from_motion(clip.slice(0, 30), fps=None)
    for joints in (KINECT_V1_JOINTS, ("HipCenter", "HandLeft", "HandRight")):
        out = Synthesizer(db, joints=joints, performer=clip.skeleton, graph=graph).run(seq)
        assert np.isfinite(out.rotvecs).all()
    with pytest.raises(KinectSynthError, match="Elbow"):
        Synthesizer(db, joints=("HipCenter", "Elbow"))
    short = control_signal_from_motion(clip.slice(0, 5), fps=None, joints=PAPER_SIX)
    syn = Synthesizer(db, joints=KINECT_V1_JOINTS, performer=clip.skeleton)
    with pytest.raises(KinectSynthError, match="ShoulderLeft"):
        syn.step(short.frame(0))


def test_bad_options(db):
    with pytest.raises(KinectSynthError, match="method"):
        Synthesizer(db, method="magic")
    with pytest.raises(KinectSynthError, match="solve"):
        Synthesizer(db, solve="maybe")
    with pytest.raises(KinectSynthError, match="option"):
        Synthesizer(db, kk=3)
    for bad in (0, -1.0, float("nan"), "strong", 11):
        with pytest.raises(KinectSynthError, match="smoothing strength"):
            Synthesizer(db, smooth_strength=bad)
    # every option is checked, given as a keyword or in a params object, before any work
    with pytest.raises(KinectSynthError, match="option k=0: k must be a whole number"):
        Synthesizer(db, k=0)
    with pytest.raises(KinectSynthError, match="option iterations=0: iterations must be a whole number"):
        Synthesizer(db, params=SynthesisParams(iterations=0))
    with pytest.raises(KinectSynthError, match="synthesis params must be a SynthesisParams"):
        Synthesizer(db, params={"k": 3})
    mine = SynthesisParams()
    syn = Synthesizer(db, params=mine, k=5.0, smooth_pose_accel_fit=[1, 2])
    assert syn.params.k == 5 and isinstance(syn.params.k, int) and syn.params.smooth_pose_accel_fit == (1.0, 2.0)
    assert mine == SynthesisParams()  # the caller's params are not changed


# (option, value, what the message says): each once a deep numpy/scipy/Python error or silently taken
BAD_OPTIONS = [
    ("k", 0, "option k=0: k must be a whole number from 1 to"),
    ("k", -3, "option k=-3: k must be a whole number"),
    ("k", "abc", "option k='abc': k must be a whole number"),
    ("k", 1.5, "option k=1.5: k must be a whole number"),
    ("k", float("nan"), "option k=nan: k must be a whole number"),
    ("k", True, "option k=True: k must be a whole number"),
    ("k_search", 0, "k_search must be a whole number from 1"),
    ("iterations", -1, "option iterations=-1: iterations must be a whole number from 1 to 100"),
    ("iterations", 1e9, "iterations must be a whole number from 1 to 100"),
    ("sigma_control_cm", 0, "option sigma_control_cm=0: sigma_control_cm must be a number > 0"),
    ("kernel_scale", -1, "kernel_scale must be a number > 0"),
    ("kernel_scale", 0, "kernel_scale must be a number > 0"),
    ("pca_energy", 2, "pca_energy must be a number > 0 and <= 1"),
    ("pca_energy", 0, "pca_energy must be a number > 0 and <= 1"),
    ("kd_eps", -1, "kd_eps must be a number >= 0"),
    ("posture_window_s", -1, "posture_window_s must be a number >= 0"),
    ("prior_floor_deg", 0, "prior_floor_deg must be a number > 0"),
    ("prior_scale", 0, "prior_scale must be a number > 0"),
    ("robust_cm", float("inf"), "robust_cm must be a number > 0"),
    ("predict_velocity", 1.5, "predict_velocity must be a number from 0 to 1"),
    ("coverage_max", 0.5, "coverage_max must be a number >= 1"),
    ("smooth_refit_cm", 0, "smooth_refit_cm must be a number > 0"),
    ("smooth_pose_accel_fit", 5, "smooth_pose_accel_fit must be a list of numbers > 0"),
    ("smooth_pose_accel_fit", [0.6, -1], "smooth_pose_accel_fit must be a list of numbers > 0"),
    ("smooth_pose_accel_fit", "0.6", "smooth_pose_accel_fit must be a list of numbers > 0"),
    ("two_sided", 1, "option two_sided=1: two_sided must be true or false"),
    ("two_sided", "false", "two_sided must be true or false"),
    ("use_graph", None, "use_graph must be true or false"),
    ("smooth_strength", 0, "option smooth_strength=0: the smoothing strength must be a number > 0 and <= 10"),
]


@pytest.mark.parametrize("name,value,message", BAD_OPTIONS, ids=[f"{n}={v!r}" for n, v, _ in BAD_OPTIONS])
def test_a_bad_option_value_is_named_with_what_it_must_be(name, value, message):
    with pytest.raises(KinectSynthError) as err:
        check_synthesis_option(name, value)
    assert message in str(err.value)


def test_every_option_has_a_rule_and_every_default_passes_it():
    defaults = SynthesisParams()
    names = [f.name for f in fields(SynthesisParams)]
    assert sorted(OPTION_RULES) == sorted(names)
    for name in names:
        assert check_synthesis_option(name, getattr(defaults, name)) == getattr(defaults, name), name
    assert check_synthesis_params(defaults) == defaults
    for quality in BAKE_QUALITIES:
        check_synthesis_options(bake_quality_options(quality))


def test_option_values_are_taken_as_the_fields_type():
    assert check_synthesis_option("k", 3.0) == 3 and isinstance(check_synthesis_option("k", 3.0), int)
    assert check_synthesis_option("k", np.int64(7)) == 7
    assert check_synthesis_option("kernel_scale", 1) == 1.0 and isinstance(check_synthesis_option("kernel_scale", 1),
                                                                           float)
    assert check_synthesis_option("smooth_pose_accel_fit", [1, 2]) == (1.0, 2.0)
    assert check_synthesis_option("smooth_pose_accel_fit", []) == ()  # empty: the fixed figure
    assert check_synthesis_option("two_sided", np.bool_(False)) is False
    assert check_synthesis_option("smooth_pose_accel_fit", np.array([0.6, 1.2])) == (0.6, 1.2)  # numpy values
    assert check_synthesis_option("k", np.array(5)) == 5
    with pytest.raises(KinectSynthError, match=r"option smooth_pose_accel_fit=\[0.6, -1.0\]: .* list of numbers > 0"):
        check_synthesis_option("smooth_pose_accel_fit", np.array([0.6, -1.0]))
    with pytest.raises(KinectSynthError, match="option k=True: k must be a whole number"):
        check_synthesis_option("k", np.bool_(True))
    assert check_synthesis_option("posture_adapt", 0) == 0.0  # 0: off
    assert check_smooth_strength("2") == 2.0  # batch_bake gives its text
    assert parse_synthesis_option(" k = 12") == ("k", 12)
    assert parse_synthesis_option("smooth_pose_accel_fit=[0.5, 1]") == ("smooth_pose_accel_fit", (0.5, 1.0))
    assert parse_synthesis_option("two_sided=false") == ("two_sided", False)
    with pytest.raises(KinectSynthError, match="unknown synthesis option 'kk' \\(did you mean 'k'\\?\\)"):
        check_synthesis_option("kk", 3)


@pytest.mark.parametrize("text,message", [
    ("k=0", "option k=0: k must be a whole number"),
    ("=3", "option '=3': give NAME=VALUE"),
    ("k", "option 'k': give NAME=VALUE"),
    ("k=abc", "option 'k=abc': the value must be JSON"),
    ("log=1", "unknown synthesis option 'log'"),
    ("fps=1", "unknown synthesis option 'fps'"),
    ("iterations=NaN", "option iterations=nan: iterations must be a whole number"),
])
def test_parse_synthesis_option(text, message):
    with pytest.raises(KinectSynthError) as err:
        parse_synthesis_option(text)
    assert message in str(err.value)


def test_smoothing_strength_trades_jitter_for_detail(db, graph, clip):
    """The bake's Strength: a noisy stand-in take (2 cm) baked at 0.5, 1 and 2 gets steadily less
    jittery for a little more distance from the (clean) control joints; 1 is the default."""
    from kinect_synth_addon.core.metrics import jitter

    seq = control_signal_from_motion(clip, fps=None, noise_cm=2.0, seed=4)
    out = {}
    for st in (0.5, 1.0, 2.0):
        m = Synthesizer(db, performer=clip.skeleton, graph=graph, smooth_strength=st).run(seq, smooth=True)
        out[st] = (jitter(clip.skeleton.fk(m.root_pos, m.rotvecs)), control_cm(clip.skeleton, m, clip), mpjpe(clip, m))
    # measured: jitter 0.32 / 0.28 / 0.25; control 2.7 / 2.9 / 3.5 cm; MPJPE 3.7 / 3.8 / 4.1 cm
    assert out[2.0][0] < 0.95 * out[1.0][0] and out[1.0][0] < 0.95 * out[0.5][0]
    assert max(v[1] for v in out.values()) < 4.0  # the noise is 2 cm a joint
    assert out[2.0][1] < 1.3 * out[1.0][1] and out[2.0][2] < 1.2 * out[1.0][2]
    assert Synthesizer(db).params.smooth_strength == 1.0


def test_live_calibration_switches_to_the_performer(db, clip):
    from kinect_synth_addon.core.synthesis import CalibratingSynthesizer

    seq = control_signal_from_motion(clip, fps=None)
    live = CalibratingSynthesizer(Synthesizer(db, graph=None), frames=40, markers=False)
    ref_height = live.synth.performer.height()
    poses = [live.step(f) for f in seq.frames()]
    assert live.calibrated and live.performer is live.synth.performer
    # the calibrated skeleton is nearer the held-out actor's stature than the database mean
    assert abs(live.performer.height() - clip.skeleton.height()) < abs(ref_height - clip.skeleton.height())
    assert all(np.isfinite(p.rotvecs).all() for p in poses)
    # after the switch, the body reaches the control joints as well as batch synthesis with that skeleton
    after = np.nanmean([p.fit_cm for p in poses[45:]])
    batch = Synthesizer(db, performer=live.performer).run(seq.__class__(
        seq.timestamps[40:], seq.positions[40:], seq.confidence[40:], seq.joint_names))
    assert after < np.nanmean(batch.meta["fit_cm"]) + 1.0


def test_live_puts_a_sensor_take_on_the_floor(db, clip):
    """A sensor sees the performer from a camera at z = 0: the live path levels the take
    onto the database's floor while it calibrates, so the body is not searched crouching."""
    from kinect_synth_addon.core.synthesis import CalibratingSynthesizer

    seq = control_signal_from_motion(clip, fps=None)
    low = seq.__class__(seq.timestamps, seq.positions - np.array([0.0, 0.0, 1.1]), seq.confidence,
                        seq.joint_names)
    fits = {}
    for name, floor in (("levelled", True), ("raw", False)):
        live = CalibratingSynthesizer(Synthesizer(db, graph=None), frames=30, markers=False, floor=floor)
        poses = [live.step(f) for f in low.frames()]
        fits[name] = np.nanmean([p.fit_cm for p in poses[35:]])
        if floor:
            assert abs(live.floor_offset - 1.1) < 0.06
            # the synthesized body stands on the scene's floor (z = 0), as the performer did
            pelvis = np.median([p.root_pos[2] for p in poses[35:]])
            assert abs(pelvis - np.median(clip.root_pos[35:, 2])) < 0.06
    assert fits["levelled"] < 0.5 * fits["raw"]


def test_live_calibration_waits_for_the_performer(db, clip):
    """A live sensor sends frames before it tracks anyone (NiTE finds the performer a few seconds after Start):
    frames with no joint tracked teach nothing, so the calibration and the floor wait for frames that do; the
    result is the same as for a take that starts with the performer in view.  (Before, the first 30 frames
    were the empty ones: no performer calibrated and the floor frozen at 0 for the whole take.)"""
    from kinect_synth_addon.core.synthesis import CalibratingSynthesizer

    seq = control_signal_from_motion(clip, fps=None)
    low = seq.__class__(seq.timestamps, seq.positions - np.array([0.0, 0.0, 1.1]), seq.confidence,
                        seq.joint_names)
    lead = 60  # two seconds of nobody in view
    dt = 1.0 / seq.fps
    empty = seq.__class__(seq.timestamps[0] - dt * np.arange(lead, 0, -1), np.full((lead,) + seq.positions.shape[1:],
                          np.nan), np.zeros((lead,) + seq.confidence.shape[1:]), seq.joint_names)
    cals = []
    for frames in (low.frames(), [*empty.frames(), *low.frames()]):
        live = CalibratingSynthesizer(Synthesizer(db, graph=None), frames=30, markers=False)
        poses = [live.step(f) for f in frames]
        assert live.calibrated and live.performer is not None and all(np.isfinite(p.rotvecs).all() for p in poses)
        cals.append(live)
    assert abs(cals[1].floor_offset - 1.1) < 0.06 and cals[1].floor_offset == cals[0].floor_offset
    assert cals[1].performer.height() == pytest.approx(cals[0].performer.height(), abs=1e-9)


def _twist_swings(motion):
    """Mean turn of the forearms' twist (the wrist joints: the sensor sees no roll) per frame, degrees."""
    from kinect_synth_addon.core.naming import JOINT_INDEX
    from kinect_synth_addon.core.rotations import rotvec_to_matrix

    out = []
    for name in ("lwrist", "rwrist"):
        R = rotvec_to_matrix(motion.rotvecs[:, JOINT_INDEX[name]])
        tr = np.einsum("tij,tij->t", R[1:], R[:-1])
        out.append(np.degrees(np.arccos(np.clip((tr - 1.0) / 2.0, -1.0, 1.0))))
    return float(np.mean(out))


def test_what_the_sensor_does_not_hold_does_not_swing(db, graph):
    """A real Kinect take: its wrist and hand joints fix neither forearm's roll, and the database's
    neighbours disagree on it. With the paper's constant-velocity smoothness the roll swung back and
    forth (with the default database: +-60 degrees within a few frames, 10 degrees a frame or more on
    a quarter of the frames of a bake); the damped prediction holds it."""
    from kinect_synth_addon.core.control import calibrate_performer, level_to_floor, resample_signal
    from kinect_synth_addon.sources.recordings import load_recording

    from conftest import require_data

    seq = resample_signal(load_recording(require_data("kinect", "utkinect", "joints_s01_e01.txt")), 30.0)
    seq = level_to_floor(seq, db)
    seq = seq.__class__(seq.timestamps[:450], seq.positions[:450], seq.confidence[:450], seq.joint_names, seq.source)
    perf = calibrate_performer(seq, db, KINECT_V1_JOINTS, frames=40)
    swings = {}
    for b in (1.0, 0.5):
        syn = Synthesizer(db, joints=KINECT_V1_JOINTS, performer=perf, graph=graph, predict_velocity=b)
        out = syn.run(seq, smooth=True)
        swings[b] = _twist_swings(out)
        assert np.nanmean(out.meta["fit_cm"]) < 6.0
    assert swings[0.5] < 1.5  # degrees per frame (measured 0.9 here; 2.6 with constant velocity)
    assert swings[0.5] < 0.5 * swings[1.0]
    assert Synthesizer(db).params.predict_velocity == 0.5


def test_many_joints_are_searched_by_an_exact_scan(db, clip):
    """Twenty sensor joints (60-D) are searched by one pass over the features in place of the
    k-d tree: the neighbours an exhaustive float64 search finds, with joints dropped or half
    trusted, and the same bake as an exact tree search; six points keep the tree."""
    scan = Synthesizer(db, joints=KINECT_V1_JOINTS, performer=clip.skeleton)
    tree = Synthesizer(db, joints=KINECT_V1_JOINTS, performer=clip.skeleton, scan_max_values=0, kd_eps=0.0)
    assert scan._scan and not tree._scan and not Synthesizer(db, performer=clip.skeleton)._scan
    F = scan._feats.reshape(len(db), 20, 3).astype(np.float64)
    rng = np.random.default_rng(0)
    for i in rng.choice(len(db), 12, replace=False):
        target = F[i] + rng.normal(scale=0.03, size=(20, 3))
        mask = rng.choice([0.0, 0.5, 1.0], size=20, p=[0.2, 0.2, 0.6])
        idx, d2 = scan._global_search(target, mask, 24)
        exact = ((F - target) ** 2).sum(axis=2) @ mask
        best = np.argsort(exact)[:24]
        assert np.array_equal(np.sort(idx), np.sort(best))
        assert np.allclose(d2, exact[idx]) and np.all(np.diff(d2) >= 0)
    seq = control_signal_from_motion(clip.slice(0, 90), fps=None, joints=KINECT_V1_JOINTS)
    a, b = scan.run(seq, smooth=True), tree.run(seq, smooth=True)
    assert np.allclose(a.rotvecs, b.rotvecs, atol=1e-9) and np.allclose(a.root_pos, b.root_pos, atol=1e-9)


def test_the_bake_solves_the_take_both_ways(db):
    """A bake solves the take forwards and then backwards (after the posture pass) and averages
    each frame's two poses; on held-out takes (bk, an actor the database does not hold) that
    is closer to the truth than the forward solve alone. two_sided=False is the one-way bake."""
    from kinect_synth_addon.core.metrics import euler_error

    class Spy(Synthesizer):
        def step(self, frame):
            self.seen.append(frame.frame_index)
            return super().step(frame)

    errs = {True: [], False: []}
    for f in held_out_clips():
        m = load_motion(f).resampled(30)
        seq = control_signal_from_motion(m, fps=None)
        T = len(seq)
        for both in (True, False):
            syn = Spy(db, performer=m.skeleton, two_sided=both, parallel=False)  # every step in this process
            syn.seen = []
            msgs = []
            out = syn.run(seq, smooth=True, progress=lambda f, msg="": msgs.append((f, msg)))
            fwd = list(range(T))
            assert syn.seen == fwd + fwd + (fwd[::-1] if both else [])  # posture, forwards, backwards
            assert any("backwards" in msg for _, msg in msgs) == both
            assert msgs[-1][0] == 1.0 and all(a[0] <= b[0] for a, b in zip(msgs, msgs[1:]))
            assert syn._posture is None and np.isfinite(out.rotvecs).all()
            errs[both].append((mpjpe(m, out), float(euler_error(m.rotvecs, out.rotvecs).mean())))
    two, one = np.mean(errs[True], axis=0), np.mean(errs[False], axis=0)
    # measured: MPJPE 2.76 -> 2.50, 2.71 -> 2.42, 2.21 -> 2.14 cm; Euler 4.59 -> 4.46, 8.24 -> 7.97, 4.74 -> 4.69
    assert all(a[0] < b[0] and a[1] < b[1] for a, b in zip(errs[True], errs[False])), errs
    assert two[0] < 0.96 * one[0], errs
    assert Synthesizer(db).params.two_sided


@pytest.fixture
def fork_children(monkeypatch):
    """The child processes the engine forks during a test (Linux with two cores: CI has both), in
    the order they start."""
    import multiprocessing

    from kinect_synth_addon.core import synthesis

    if synthesis._fork_context() is None:
        pytest.fail("this test needs Linux and two cores (CI has both)")
    children = []

    class Counted(multiprocessing.get_context("fork").Process):
        def start(self):
            super().start()
            children.append(self)

    monkeypatch.setattr(synthesis._fork_context(), "Process", Counted)
    return children


def test_the_backward_pass_runs_beside_the_forward_one(db, monkeypatch, fork_children):
    """On Linux with two cores the backward pass runs in a forked child beside the forward pass:
    the same poses as the passes one after the other, progress that counts both and ends at 1;
    a child that dies without its result is replaced by the pass run in this process, and a
    cancel stops the child and says so."""
    from kinect_synth_addon.core import synthesis

    children = fork_children
    m = load_motion(held_out_clips()[0]).resampled(30)
    seq = control_signal_from_motion(m, fps=None)
    serial = Synthesizer(db, performer=m.skeleton, parallel=False).run(seq, smooth=True)
    assert not children
    msgs = []
    par = Synthesizer(db, performer=m.skeleton).run(seq, smooth=True, progress=lambda f, msg="": msgs.append((f, msg)))
    assert len(children) == 1 and children[0].exitcode == 0
    assert np.allclose(par.rotvecs, serial.rotvecs, atol=1e-9) and np.allclose(par.root_pos, serial.root_pos, atol=1e-9)
    assert msgs[-1][0] == 1.0 and all(a[0] <= b[0] for a, b in zip(msgs, msgs[1:]))
    assert any(f"solved backwards {len(seq)}/{len(seq)}" in msg for _, msg in msgs)

    # a child that dies at once: the parent solves backwards itself, to the same poses
    monkeypatch.setattr(synthesis, "_pass_child", lambda *a: os._exit(3))
    died = Synthesizer(db, performer=m.skeleton).run(seq, smooth=True)
    assert children[-1].exitcode == 3
    assert np.allclose(died.rotvecs, serial.rotvecs, atol=1e-9)

    # a child that hangs (alive, silent): taken for lost after CHILD_SILENCE_S, stopped, its pass here
    monkeypatch.setattr(synthesis, "_pass_child", lambda *a: time.sleep(60))
    monkeypatch.setattr(synthesis, "CHILD_SILENCE_S", 1.0)
    hung = Synthesizer(db, performer=m.skeleton).run(seq, smooth=True)
    assert np.allclose(hung.rotvecs, serial.rotvecs, atol=1e-9)
    children[-1].join(5.0)
    assert not children[-1].is_alive()
    monkeypatch.setattr(synthesis, "CHILD_SILENCE_S", 30.0)

    # cancelled while the child works: an error that says so, and no child left running
    calls = []

    def cancel():
        calls.append(1)
        return len(calls) > 2 * len(seq) + 5  # after the posture and forward passes, while waiting

    with pytest.raises(KinectSynthError, match="cancelled"):
        Synthesizer(db, performer=m.skeleton).run(seq, smooth=True, cancel=cancel)
    assert not children[-1].is_alive()


def test_a_one_way_bake_is_solved_in_two_halves_side_by_side(db, monkeypatch, fork_children):
    """A one-way bake (Draft) on Linux with two cores is solved in two halves side by side, the
    second from a fresh start ``split_overlap_s`` before the middle, cross-faded over that time: the
    poses stay all but those of the one forward pass, progress counts both halves and ends at 1.
    A take shorter than four overlaps is one forward pass, as is ``parallel`` off."""
    from kinect_synth_addon.core.rotations import rotvec_to_quat
    from conftest import require_data

    children = fork_children
    m = load_motion(require_data("mocap", "cmu", "asfamc", "49_18.amc")).resampled(30)  # 276 frames
    seq = control_signal_from_motion(m, fps=None)
    opts = dict(performer=m.skeleton, two_sided=False, posture_adapt=0.0, split_overlap_s=2.0)
    serial = Synthesizer(db, parallel=False, **opts).run(seq, smooth=True)
    assert not children
    msgs = []
    split = Synthesizer(db, **opts).run(seq, smooth=True, progress=lambda f, msg="": msgs.append((f, msg)))
    # the second half, then the refit's second batch of frames (map_beside)
    assert len(children) == 2 and all(c.exitcode == 0 for c in children)
    qa = rotvec_to_quat(serial.rotvecs.reshape(-1, 3))
    qb = rotvec_to_quat(split.rotvecs.reshape(-1, 3))
    ang = np.degrees(2 * np.arccos(np.clip(np.abs((qa * qb).sum(axis=1)), 0, 1))).reshape(len(seq), -1)
    # measured: mean 0.00002 deg, at most 0.004 (the UTKinect take: 0.0001 and 0.22), about the seam
    assert ang.mean() < 0.05 and ang.max() < 2.0, (ang.mean(), ang.max())
    assert np.abs(split.root_pos - serial.root_pos).max() < 0.01
    assert np.isfinite(split.meta["fit_cm"]).all() and np.allclose(split.meta["fit_cm"], serial.meta["fit_cm"],
                                                                   atol=0.5)
    assert msgs[-1][0] == 1.0 and all(a[0] <= b[0] for a, b in zip(msgs, msgs[1:]))
    assert any("from the middle" in msg for _, msg in msgs)

    short = load_motion(held_out_clips()[0]).resampled(30)  # 61 frames: under four overlaps
    sig = control_signal_from_motion(short, fps=None)
    a = Synthesizer(db, **{**opts, "performer": short.skeleton}).run(sig, smooth=True)
    b = Synthesizer(db, parallel=False, **{**opts, "performer": short.skeleton}).run(sig, smooth=True)
    assert len(children) == 2 and np.array_equal(a.rotvecs, b.rotvecs)


def test_two_poses_average_as_rotations():
    """The two passes' poses are averaged per joint as rotations: a rotation with itself (or its
    other rotation vector) is itself, two turns about one axis give the half-way turn, and the
    roots meet in the middle."""
    from kinect_synth_addon.core.synthesis import _mean_poses

    rng = np.random.default_rng(3)
    rv = rng.normal(scale=0.8, size=(5, 29, 3))
    root = rng.normal(size=(5, 3))
    r, v = _mean_poses(root, rv, root, rv)
    assert np.allclose(r, root) and np.allclose(v, rv)
    ang = np.linalg.norm(rv, axis=2, keepdims=True)
    other = rv - 2 * np.pi * rv / ang  # the same rotations, the long way round
    assert np.allclose(_mean_poses(root, rv, root, other)[1], rv)
    axis = rv / ang
    a, b = 0.3 * axis, 1.1 * axis
    r, v = _mean_poses(root, a, root + 2.0, b)
    assert np.allclose(v, 0.7 * axis) and np.allclose(r, root + 1.0)


def test_the_posture_pass_is_measured_in_two_halves_side_by_side(db, monkeypatch, fork_children):
    """Final's first pass (the posture) is split as a one-way bake is: the second half from a fresh
    start before the middle, in a second process, the pulls cross-faded over the overlap; the offsets
    stay all but those of one pass, as do the poses of the whole bake, and progress ends at 1."""
    from kinect_synth_addon.core import synthesis
    from kinect_synth_addon.core.metrics import geodesic_error
    from conftest import require_data

    children = fork_children
    m = load_motion(require_data("mocap", "cmu", "asfamc", "49_18.amc")).resampled(30)  # 276 frames
    seq = synthesis.smooth_signal(control_signal_from_motion(m, fps=None))
    opts = dict(performer=m.skeleton, split_overlap_s=2.0)
    one = Synthesizer(db, parallel=False, **opts)._measure_posture(seq)
    assert not children
    msgs = []
    halves = Synthesizer(db, **opts)._measure_posture(seq, progress=lambda f, msg="": msgs.append((f, msg)), passes=1)
    assert len(children) == 1 and children[0].exitcode == 0
    assert np.degrees(np.abs(one)).max() > 0.1  # the pass measures a posture (here at most 0.38 deg)
    diff = np.degrees(np.abs(halves - one))
    # measured: mean 0.000005 deg, at most 0.00008 (the UTKinect take's whole bake: 0.0001 and 0.01)
    assert diff.mean() < 0.001 and diff.max() < 0.05 * np.degrees(np.abs(one)).max(), (diff.mean(), diff.max())
    assert msgs[-1][0] == 1.0 and any("measuring the posture" in msg and "from the middle" in msg for _, msg in msgs)
    serial = Synthesizer(db, parallel=False, **opts).run(seq, smooth=True)
    split = Synthesizer(db, **opts).run(seq, smooth=True)
    assert len(children) == 4  # the posture's second half, the backward pass, the refit's second batch
    g = geodesic_error(serial.rotvecs, split.rotvecs)
    assert g.mean() < 0.01 and g.max() < 0.5, (g.mean(), g.max())


def test_map_beside_works_half_the_items_in_a_second_process(monkeypatch, fork_children):
    """map_beside gives what the plain loop gives, the second half from a forked child (which sees
    the parent's state as it was at the fork); a child that dies or fails leaves its half to the
    parent, where an error is raised as the loop would raise it; a short list is not split."""
    from kinect_synth_addon.core import synthesis

    children = fork_children
    pids = []

    def fn(x):
        pids.append(os.getpid())  # only the parent's calls land in this list
        return (x * x, os.getpid())

    out = synthesis.map_beside(fn, range(10))
    assert [v for v, _ in out] == [x * x for x in range(10)]
    assert len(children) == 1 and children[0].exitcode == 0
    assert {p for _, p in out[:5]} == {os.getpid()} and {p for _, p in out[5:]} == {children[0].pid}
    assert len(pids) == 5
    assert synthesis.map_beside(fn, range(3)) == [(x * x, os.getpid()) for x in range(3)] and len(children) == 1

    real_map_child = synthesis._map_child
    monkeypatch.setattr(synthesis, "_map_child", lambda *a: os._exit(3))  # a child that dies at once
    assert [v for v, _ in synthesis.map_beside(fn, range(10))] == [x * x for x in range(10)]
    assert children[-1].exitcode == 3
    monkeypatch.setattr(synthesis, "_map_child", lambda *a: time.sleep(60))  # one that hangs
    monkeypatch.setattr(synthesis, "CHILD_SILENCE_S", 0.5)
    t0 = time.perf_counter()
    assert [v for v, _ in synthesis.map_beside(fn, range(10))] == [x * x for x in range(10)]
    assert time.perf_counter() - t0 < 10.0
    children[-1].join(5.0)
    assert not children[-1].is_alive()
    monkeypatch.setattr(synthesis, "_map_child", real_map_child)

    def bad(x):
        if x == 8:
            raise KinectSynthError(f"item {x} is bad")
        return x

    with pytest.raises(KinectSynthError, match="item 8 is bad"):
        synthesis.map_beside(bad, range(10))
    assert not children[-1].is_alive()
