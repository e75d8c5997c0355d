"""The engine on a library that covers the performer well: the Bandai Namco set holds the same
actors in other styles, so a held-out style has close neighbours (unlike a held-out HDM05 actor).

Real data: Bandai dataset-2 walks and runs (the "normal" style held out) plus a few HDM05 clips
through the CMU map, so the database has two libraries."""

from dataclasses import replace

import numpy as np
import pytest

from kinect_synth_addon.core.control import control_signal_from_motion
from kinect_synth_addon.core.database import MotionDatabase
from kinect_synth_addon.core.metrics import euler_error
from kinect_synth_addon.core.motion import load_motion
from kinect_synth_addon.core.naming import JOINT_INDEX
from kinect_synth_addon.core.rotations import continuous_quats, rotvec_to_quat
from kinect_synth_addon.core.smoothing import fit_accel, smooth_poses
from kinect_synth_addon.core.synthesis import SynthesisParams, Synthesizer

from conftest import require_data
from engine_data import held_out_clips, hdm05_files


def _bandai():
    return sorted(require_data("mocap", "bandai", "dataset-2", "data").glob("*.bvh"))


@pytest.fixture(scope="module")
def db(tmp_path_factory):
    files = [f for f in _bandai() if ("walk_" in f.name or "run_" in f.name) and "normal" not in f.name][::2]
    files += hdm05_files(("bd", "dg"), per_pattern=2)
    return MotionDatabase.load_or_build(files, cache=tmp_path_factory.mktemp("dense"))


@pytest.fixture(scope="module")
def held_out():
    """The held-out style: the first normal walk and run."""
    names = ("dataset-2_walk_normal_001.bvh", "dataset-2_run_normal_001.bvh")
    return [load_motion(f) for f in _bandai() if f.name in names]


def test_a_run_is_smoothed_as_fast_as_it_moves():
    """Bake smoothing fits, per joint, how fast the motion's velocity changes: a run's knees
    change faster than a walk's, and a fixed figure tuned on walks flattens them."""
    run = next(load_motion(f) for f in _bandai() if f.name == "dataset-2_run_normal_001.bvh")
    walk = next(load_motion(f) for f in _bandai() if f.name == "dataset-2_walk_normal_001.bvh")
    knee = JOINT_INDEX["ltibia"]
    GRID = SynthesisParams().smooth_pose_accel_fit  # the bake's

    def knee_accel(m):
        q = continuous_quats(rotvec_to_quat(m.rotvecs[:, knee])[:, None], axis=0)[:, 0]
        return fit_accel(q, np.radians(2.0) / 2, np.radians([0.3, 0.6, 1.2, 2.4, 4.8, 9.6]) / 2, pool=4)[0]

    assert knee_accel(run) > knee_accel(walk)
    rng = np.random.default_rng(0)
    sk = run.skeleton
    P = sk.fk(run.root_pos, run.rotvecs)
    wob = run.rotvecs + rng.normal(0, np.radians(2.0), run.rotvecs.shape)

    def err(**kw):
        r, v = smooth_poses(run.root_pos, wob, noise_deg=2.0, noise_cm=0.7, **kw)
        return np.linalg.norm(sk.fk(r, v) - P, axis=2).mean() * 100

    fixed, fitted = err(accel_deg=0.6), err(accel_grid_deg=GRID)
    assert fitted < 0.8 * fixed, (fitted, fixed)


def _synth(db, m, **kw):
    syn = Synthesizer(db, performer=m.skeleton, **kw)
    return syn.run(control_signal_from_motion(m, fps=None), smooth=True)


def test_a_library_without_a_joint_keeps_it_still(db, held_out):
    """Bandai's skeleton has no lower-back joint (its one spine joint is spread over our three):
    near Bandai poses the prior's floor is Bandai's own spread, so the solve does not invent a
    lower-back rotation that the database-wide spread (CMU's) would allow."""
    lb = JOINT_INDEX["lowerback"]
    m = held_out[0]
    err = {}
    for per in (True, False):
        out = _synth(db, m, floor_per_origin=per)
        err[per] = float(euler_error(m.rotvecs, out.rotvecs)[:, lb].mean())
    assert err[True] < 0.5 * err[False], err
    # the bake's step back onto the targets holds each frame by its own neighbours' floor too
    assert err[True] < 0.02, err


def test_an_exact_signal_keeps_its_quick_turns(db, held_out):
    """A mocap clip played as the signal is exact, so less is smoothed off its poses
    (smooth_pose_exact_deg): the toes' and feet's quick turns in a run survive. A noisy take
    (smoothed before the solve) and a sensor's take (its noise unknown) keep the stronger smoothing."""
    m = held_out[1]  # the run
    feet = [JOINT_INDEX[n] for n in ("lfoot", "rfoot", "ltoes", "rtoes")]
    light = _synth(db, m)
    strong = _synth(db, m, smooth_pose_exact_deg=SynthesisParams().smooth_pose_deg)
    e_light = float(euler_error(m.rotvecs, light.rotvecs)[:, feet].mean())
    e_strong = float(euler_error(m.rotvecs, strong.rotvecs)[:, feet].mean())
    assert e_light < 0.98 * e_strong, (e_light, e_strong)
    noisy = control_signal_from_motion(m, fps=None, noise_cm=2.0, seed=1)
    a = Synthesizer(db, performer=m.skeleton).run(noisy, smooth=True)
    b = Synthesizer(db, performer=m.skeleton, smooth_pose_exact_deg=0.1).run(noisy, smooth=True)
    np.testing.assert_array_equal(a.rotvecs, b.rotvecs)
    sensor = replace(control_signal_from_motion(m, fps=None), meta={})  # as a recording reads: no noise figure
    c = Synthesizer(db, performer=m.skeleton).run(sensor, smooth=True)
    np.testing.assert_allclose(c.rotvecs, strong.rotvecs, atol=1e-9)


def test_the_prior_is_trusted_where_the_library_covers_the_performer(db, held_out):
    """Where the database's nearest examples explain the signal closely, a one-way solve (live,
    a Draft bake) trusts the local model more (up to coverage_max); a performer the database
    covers thinly keeps weight 1. The two-way bake uses no trust: there it no longer helps."""
    for m in held_out:
        on, off = _synth(db, m, two_sided=False), _synth(db, m, coverage_cm=0.0, two_sided=False)
        assert np.median(on.meta["prior_trust"]) > 1.2
        assert np.all(off.meta["prior_trust"] == 1.0)
        e_on = euler_error(m.rotvecs, on.rotvecs).mean()
        e_off = euler_error(m.rotvecs, off.rotvecs).mean()
        assert e_on < e_off, (m.name, e_on, e_off)  # measured: 2.40 against 2.43, 2.03 against 2.05
        two_way, two_way_off = _synth(db, m), _synth(db, m, coverage_cm=0.0)
        assert np.all(two_way.meta["prior_trust"] == 1.0)
        np.testing.assert_array_equal(two_way.rotvecs, two_way_off.rotvecs)
    bk = load_motion(held_out_clips()[0]).resampled(30)  # an HDM05 actor the database does not hold
    syn = Synthesizer(db, performer=bk.skeleton)
    thin = syn.run(control_signal_from_motion(bk, fps=None))
    assert np.median(thin.meta["prior_trust"]) < 1.2


def test_the_bake_carries_the_performers_posture(tmp_path_factory):
    """A held-out style whose posture the database holds only nearby (Bandai's masculine walks,
    the style left out): the bake's first pass measures how far the solve pulls each DOF from the
    local model's mean, averaged over a 3-second window; the second pass adds that pull to every
    frame's mean, so the posture carries through the DOFs tied to it. The Euler error falls, the
    root gets no offset, and posture_adapt 0 is the one-pass bake."""
    files = [f for f in _bandai() if ("walk_" in f.name or "run_" in f.name) and "masculine" not in f.name][::3]
    db = MotionDatabase.load_or_build(files + hdm05_files(("bd",), per_pattern=1),
                                      cache=tmp_path_factory.mktemp("posture"))
    names = tuple(f"dataset-2_walk_masculine_{i:03d}.bvh" for i in range(1, 5))  # its first four walks
    errs = {}
    for m in [load_motion(f) for f in _bandai() if f.name in names]:
        seq = control_signal_from_motion(m, fps=None)
        syn = Synthesizer(db, performer=m.skeleton)
        offsets = syn._measure_posture(seq)
        assert offsets.shape == (len(seq), 90) and np.all(offsets[:, :6] == 0.0)
        assert np.degrees(np.abs(offsets[:, 6:]).max()) > 1.0  # a posture was found
        for a in (1.0, 0.0):
            out = Synthesizer(db, performer=m.skeleton, posture_adapt=a).run(seq, smooth=True)
            errs.setdefault(a, []).append(float(euler_error(m.rotvecs, out.rotvecs).mean()))
    # measured (the actors' own skeleton): 3.87 -> 3.80 degrees, three of the four clips lower, the
    # fourth +0.6%; over the whole style with a calibrated performer, 3.22 -> 3.04 (README)
    on, off = np.mean(errs[1.0]), np.mean(errs[0.0])
    assert on < 0.99 * off, errs
    assert all(a < 1.01 * b for a, b in zip(errs[1.0], errs[0.0])), errs
    assert sum(a < b for a, b in zip(errs[1.0], errs[0.0])) >= 3, errs
    assert SynthesisParams().posture_adapt == 1.0
