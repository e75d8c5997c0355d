import numpy as np
import pytest

from kinect_synth_addon.core.control import (calibrate_performer, control_signal_from_motion, parse_joint_set)
from kinect_synth_addon.core.errors import KinectSynthError
from kinect_synth_addon.core.motion import load_motion
from kinect_synth_addon.core.naming import KINECT_V1_JOINTS, PAPER_SIX
from kinect_synth_addon.core.signal import SkeletonSequence

from engine_data import held_out_clips, small_db


@pytest.fixture(scope="module")
def clip():
    return load_motion(held_out_clips()[0])


def test_clean_signal_is_fk(clip):
    seq = control_signal_from_motion(clip)
    assert seq.fps == 30 and len(seq) == len(clip.resampled(30))
    m = clip.resampled(30)
    assert np.allclose(seq.positions, m.skeleton.sensor_points(m.root_pos, m.rotvecs, KINECT_V1_JOINTS))
    assert (seq.confidence == 1).all()
    assert np.allclose(np.diff(seq.timestamps), 1 / 30)


def test_noise_model(clip):
    clean = control_signal_from_motion(clip)
    noisy = control_signal_from_motion(clip, noise_cm=2.0, dropout=0.1, seed=5)
    ok = noisy.confidence > 0
    d = (noisy.positions - clean.positions)[ok]
    assert np.std(d) == pytest.approx(0.02, rel=0.1)
    share = 1 - ok.mean()
    assert 0.08 < share < 0.2
    assert np.isnan(noisy.positions[~ok]).all()
    # dropped in stretches, not single frames
    runs = []
    for j in range(noisy.confidence.shape[1]):
        z = np.flatnonzero(np.diff(np.r_[1, noisy.confidence[:, j], 1] > 0))
        runs += list(np.diff(z)[::2])
    assert np.median(runs) >= 5
    # the same seed gives the same signal
    again = control_signal_from_motion(clip, noise_cm=2.0, dropout=0.1, seed=5)
    assert np.array_equal(np.nan_to_num(again.positions), np.nan_to_num(noisy.positions))
    out = control_signal_from_motion(clip, outliers=0.05, seed=2)
    far = np.linalg.norm(out.positions - clean.positions, axis=2) > 0.14
    assert 0.03 < far.mean() < 0.07 and (out.confidence == 1).all()


def test_joint_sets():
    assert parse_joint_set("six") == PAPER_SIX
    assert parse_joint_set("all") == KINECT_V1_JOINTS
    assert parse_joint_set("HipCenter, HandLeft") == ("HipCenter", "HandLeft")
    with pytest.raises(KinectSynthError, match="Hnad"):
        parse_joint_set("HipCenter,Hnad")
    with pytest.raises(KinectSynthError, match="once"):
        parse_joint_set("Head,Head")


def test_calibration_recovers_proportions(tmp_path):
    db = small_db(tmp_path)
    clips = [load_motion(f) for f in held_out_clips()]
    seqs = [control_signal_from_motion(m) for m in clips]
    seq = SkeletonSequence(np.concatenate([s.timestamps for s in seqs]), np.concatenate([s.positions for s in seqs]),
                           np.concatenate([s.confidence for s in seqs]))
    truth = clips[0].skeleton
    ref = db.reference_skeleton()
    cal = calibrate_performer(seq, db, frames=40)

    def err(s):
        return np.abs(np.linalg.norm(s.offsets, axis=1) - np.linalg.norm(truth.offsets, axis=1)).mean()

    assert err(cal) < 0.8 * err(ref)
    assert abs(cal.height() - truth.height()) < abs(ref.height() - truth.height())
    assert set(cal.meta["scales"]) >= {"thigh", "shin", "spine", "upperarm"}
    with pytest.raises(KinectSynthError, match="HipCenter"):
        calibrate_performer(seq, db, joints=("Head", "HandLeft"))


def _filtered(seq):
    from kinect_synth_addon.core.control import TargetFilter

    f = TargetFilter()
    out = np.empty_like(seq.positions)
    for i in range(len(seq)):
        ok = seq.confidence[i] > 0
        out[i] = f.update(np.nan_to_num(seq.positions[i]), ok)
    return out, f


def test_target_filter_adapts_to_noise(clip):
    from kinect_synth_addon.core.metrics import jitter

    clean = control_signal_from_motion(clip)
    same, f = _filtered(clean)
    assert f.noise < 0.003 and np.array_equal(same, clean.positions)  # a clean signal passes untouched
    noisy = control_signal_from_motion(clip, noise_cm=2.0, seed=4)
    smooth, f = _filtered(noisy)
    assert f.noise == pytest.approx(0.02, rel=0.25)  # the noise level is found from the signal
    assert jitter(smooth) < 0.7 * jitter(noisy.positions)
    # on a slow motion (a squat) smoothing also brings the joints closer to the truth; on a jog
    # (above) it costs some lag: that trade is measured by scripts/evaluate.py
    slow = load_motion(held_out_clips()[1])
    clean = control_signal_from_motion(slow)
    noisy = control_signal_from_motion(slow, noise_cm=2.0, seed=4)
    smooth, _ = _filtered(noisy)
    err_raw = np.linalg.norm(noisy.positions - clean.positions, axis=2).mean()
    err_f = np.linalg.norm(smooth - clean.positions, axis=2).mean()
    assert err_f < err_raw


def test_resample_signal_keeps_real_timing():
    from kinect_synth_addon.core.control import resample_signal
    from kinect_synth_addon.sources.recordings import load_recording

    from conftest import require_data

    seq = load_recording(require_data("kinect", "utkinect", "joints_s01_e01.txt"))
    out = resample_signal(seq, 30.0)
    assert out.fps == 30 and np.allclose(np.diff(out.timestamps), 1 / 30)
    assert out.timestamps[0] == seq.timestamps[0]
    assert abs(out.timestamps[-1] - seq.timestamps[-1]) < 1 / 30
    # at the original instants the joints are the recorded ones
    k = np.round((seq.timestamps - seq.timestamps[0]) * 30).astype(int)
    hit = np.isclose(out.timestamps[k], seq.timestamps)
    good = hit[:, None] & (seq.confidence > 0)
    assert np.allclose(out.positions[k][good], seq.positions[good])
    # a gap longer than max_gap becomes missing, not invented
    gap = resample_signal(seq, 30.0, max_gap=0.1)
    assert (gap.confidence == 0).any() and (out.confidence == 0).sum() < (gap.confidence == 0).sum()
    bad = SkeletonSequence(np.array([0.0, 0.1, 0.1]), np.zeros((3, 20, 3)), np.ones((3, 20)), source="x.csv")
    with pytest.raises(KinectSynthError, match="x.csv.*frame 2"):
        resample_signal(bad)
    # a clock that jumps by years (a bad timestamp, not a pause) ends the take there: the frames before
    # it are kept, with a warning naming the frame, and no array the size of the jump is made
    ts = seq.timestamps.copy()
    ts[300:] += 1e12
    jump = resample_signal(SkeletonSequence(ts, seq.positions, seq.confidence, seq.joint_names, "y.txt", seq.fps,
                                            {"warnings": []}), 30.0)
    assert abs(jump.timestamps[-1] - seq.timestamps[299]) < 1 / 30 and len(jump) < len(out)
    assert jump.meta["warnings"] == [f"y.txt: frame 300: the clock jumps {ts[300] - ts[299]:.4g} s (more than "
                                     f"3600 s: a bad timestamp); kept the 300 frames before it"]
    np.testing.assert_array_equal(jump.positions, out.positions[:len(jump)])
    # hours between frames, each jump under the limit, add up to more frames than any take holds
    long = SkeletonSequence(np.arange(1000) * 3000.0, np.zeros((1000, 20, 3)), np.ones((1000, 20)), source="z.csv")
    with pytest.raises(KinectSynthError, match="z.csv: 2.997e\\+06 s of recording is more than 10000000 frames"):
        resample_signal(long, 30.0)


def test_virtual_markers_bring_the_body_to_a_real_sensor(default_db):
    from kinect_synth_addon.core.control import resample_signal
    from kinect_synth_addon.core.synthesis import Synthesizer
    from kinect_synth_addon.sources.recordings import load_recording

    from conftest import require_data

    db = default_db
    seq = resample_signal(load_recording(require_data("kinect", "utkinect", "joints_s05_e01.txt")), 30.0)
    seq = SkeletonSequence(seq.timestamps[:450], seq.positions[:450], seq.confidence[:450], seq.joint_names)
    fits = []
    for rounds in (0, 1):
        perf = calibrate_performer(seq, db, KINECT_V1_JOINTS, frames=40, marker_rounds=rounds)
        m = Synthesizer(db, joints=KINECT_V1_JOINTS, performer=perf).run(seq)
        P = perf.sensor_points(m.root_pos, m.rotvecs, KINECT_V1_JOINTS)
        ok = seq.confidence > 0.9
        fits.append(np.linalg.norm(P - np.nan_to_num(seq.positions), axis=2)[ok].mean())
    assert perf.markers and all(np.linalg.norm(v) <= 0.08 + 1e-9 for v in perf.markers.values())
    assert fits[1] < 0.85 * fits[0]
    # the calibration frames are solved half in a second process where one can run: the same body
    from kinect_synth_addon.core import synthesis

    if synthesis._fork_context() is not None:
        import unittest.mock

        with unittest.mock.patch.object(synthesis, "_fork_context", lambda: None):
            alone = calibrate_performer(seq, db, KINECT_V1_JOINTS, frames=40, marker_rounds=1)
        assert np.array_equal(alone.offsets, perf.offsets) and np.array_equal(
            alone.marker_offsets(KINECT_V1_JOINTS), perf.marker_offsets(KINECT_V1_JOINTS))
    # markers survive the skeleton's round trip (database caches, presets)
    from kinect_synth_addon.core.skeleton import Skeleton

    again = Skeleton.from_dict(perf.to_dict())
    assert np.allclose(again.marker_offsets(KINECT_V1_JOINTS), perf.marker_offsets(KINECT_V1_JOINTS))


def test_floor_offset_levels_a_real_sensor_take(clip):
    """A Kinect's skeleton space has the camera at z = 0: the floor of a real take sits about a
    camera height below, mocap's feet at z = 0; a rigid shift of the take shifts the offset by as much."""
    from kinect_synth_addon.core.control import floor_offset, level_to_floor, resample_signal
    from kinect_synth_addon.sources.recordings import load_recording

    from conftest import require_data

    seq = resample_signal(load_recording(require_data("kinect", "utkinect", "joints_s02_e01.txt")), 30.0)
    dz = floor_offset(seq)
    assert 0.5 < dz < 1.5  # the sensor stood at roughly hip height
    lifted = level_to_floor(seq)
    assert lifted.meta["floor_offset_m"] == dz
    assert abs(floor_offset(lifted)) < 1e-9
    shifted = SkeletonSequence(seq.timestamps, seq.positions + [0, 0, 0.3], seq.confidence, seq.joint_names)
    assert abs(floor_offset(shifted) - (dz - 0.3)) < 1e-9
    # mocap through FK already stands on z = 0: its feet are where the default reference puts them
    assert abs(floor_offset(control_signal_from_motion(clip))) < 0.05
    # no foot joint tracked: nothing to level by
    blind = SkeletonSequence(seq.timestamps, seq.positions, np.where(
        np.isin(np.arange(20), [14, 15, 18, 19]), 0.0, seq.confidence), seq.joint_names)
    assert floor_offset(blind) == 0.0


def test_sensor_segment_lengths_are_the_bones(clip):
    """On a clean FK signal the sensor's segment lengths are the skeleton's bones; fitting them onto
    another skeleton gives that skeleton those bones."""
    from kinect_synth_addon.core.control import body_segment_lengths, fit_segment_lengths, sensor_segment_lengths
    from kinect_synth_addon.core.skeleton import default_skeleton

    seq = control_signal_from_motion(clip)
    meas = sensor_segment_lengths(seq)
    truth = body_segment_lengths(clip.skeleton, meas)
    assert len(meas) == 19
    for s in meas:  # one bone: exact; the spine and neck chains bend a little (median of the take)
        chain = s in (("HipCenter", "Spine"), ("Spine", "ShoulderCenter"), ("ShoulderCenter", "Head"))
        assert abs(meas[s][0] - truth[s]) < (0.01 if chain else 1e-6), s
    fitted, factors = fit_segment_lengths(default_skeleton(), seq, KINECT_V1_JOINTS)
    got = body_segment_lengths(fitted, meas)
    for s in ("HipLeft", "KneeLeft"), ("KneeLeft", "AnkleLeft"), ("ShoulderRight", "ElbowRight"):
        assert abs(got[s] - truth[s]) < 1e-6
    assert len(factors) == 19


def test_pelvis_calibration_puts_the_hips_where_the_sensor_has_them(default_db):
    """A real Kinect's hips sit beside its hip centre (MSR Action3D: about level with it), not
    10 cm below as a mocap skeleton's hip joints: calibration moves the body's hips there."""
    from kinect_synth_addon.core.control import level_to_floor, resample_signal
    from kinect_synth_addon.core.evaluation import _concat
    from kinect_synth_addon.sources.recordings import load_recording

    from conftest import require_data

    seqs = [level_to_floor(resample_signal(load_recording(require_data(
        "kinect", "msr-action3d", "real_world_coordinates", f"a0{a}_s01_e01_skeleton3D.txt")), 30.0), default_db)
        for a in (1, 2, 3)]
    seq = _concat(seqs)
    ref = default_db.reference_skeleton()
    plain = calibrate_performer(seq, default_db, KINECT_V1_JOINTS, frames=40, pelvis=False)
    cal = calibrate_performer(seq, default_db, KINECT_V1_JOINTS, frames=40)
    names = list(seq.joint_names)
    c, l = names.index("HipCenter"), names.index("HipLeft")
    vz = np.nanmedian(seq.positions[:, l, 2] - seq.positions[:, c, 2])
    from kinect_synth_addon.core.naming import JOINT_INDEX

    j = JOINT_INDEX["lfemur"]
    assert ref.offsets[j, 2] < -0.08 and plain.offsets[j, 2] < -0.05  # mocap: hips well below the root
    # calibrated: near the sensor's height (in the pelvis' frame, which leans a little in the poses)
    assert abs(cal.offsets[j, 2] - vz) < 0.5 * abs(plain.offsets[j, 2] - vz)
    assert np.allclose(cal.offsets[JOINT_INDEX["ltibia"]], plain.offsets[JOINT_INDEX["ltibia"]])  # thigh untouched


def test_calibration_starts_from_the_library_that_explains_the_signal(tmp_path):
    """Six points cannot tell a stoop from a short spine. A database of two libraries (HDM05 and
    Bandai Namco, whose actors share one figure) calibrates from each library's skeleton too and
    keeps the body the local model fits best: for a held-out Bandai style that is Bandai's figure,
    and the elderly walk's stoop no longer comes out as a short spine."""
    from kinect_synth_addon.core.database import MotionDatabase
    from kinect_synth_addon.core.naming import JOINT_INDEX

    from conftest import require_data
    from engine_data import hdm05_files

    bandai = sorted(require_data("mocap", "bandai", "dataset-2", "data").glob("*.bvh"))
    db_files = hdm05_files(("bd", "dg", "mm"), per_pattern=2) + [
        f for f in bandai if "walk_" in f.name and "elderly" not in f.name][::2]
    db = MotionDatabase.load_or_build(db_files, cache=tmp_path)
    assert set(db.clip_origins) == {"bandai", "cmu"}
    test = [load_motion(f) for f in bandai if "walk_elderly" in f.name][:3]
    seqs = [control_signal_from_motion(m) for m in test]
    seq = SkeletonSequence(np.concatenate([s.timestamps for s in seqs]), np.concatenate([s.positions for s in seqs]),
                           np.concatenate([s.confidence for s in seqs]))

    def spine(s):
        return sum(np.linalg.norm(s.offsets[JOINT_INDEX[j]]) for j in ("upperback", "thorax", "lowerneck"))

    truth = spine(test[0].skeleton)
    cal = calibrate_performer(seq, db, frames=40)

    assert cal.meta["template"] == "bandai mean"
    assert set(cal.meta["template_fit_cm"]) == {"database mean", "bandai mean", "cmu mean"}
    assert min(cal.meta["template_fit_cm"].values()) == cal.meta["template_fit_cm"]["bandai mean"]
    plain = calibrate_performer(seq, db, frames=40, templates=False)
    assert "template" not in plain.meta
    assert abs(spine(cal) - truth) < 0.03
    assert abs(spine(cal) - truth) < 0.5 * abs(spine(plain) - truth)
