"""Foot plant detection and foot lock on real clips (CMU, Bandai, Daz)."""

import numpy as np
import pytest

from conftest import require_data
from kinect_synth_addon.core.errors import KinectSynthError
from kinect_synth_addon.core.footlock import LEGS, detect_plants, foot_lock, sliding_speed
from kinect_synth_addon.core.motion import load_motion
from kinect_synth_addon.core.naming import JOINT_INDEX

CLIPS = [
    ("mocap", "cmu", "bvh", "02_01.bvh"),
    ("mocap", "cmu", "asfamc", "35_01.amc"),
    ("mocap", "bandai", "dataset-1", "data", "dataset-1_walk_normal_001.bvh"),
    ("mocap", "bandai", "dataset-2", "data", "dataset-2_walk_normal_001.bvh"),
    ("mocap", "bandai", "dataset-1", "data", "dataset-1_walk-back_normal_001.bvh"),
    ("mocap", "cmu-daz", "SheffieldML-GPmat-bvh", "10_01.bvh"),
]


def clip(parts):
    m = load_motion(require_data(*parts))
    return m.resampled(30.0) if m.fps > 60 else m


@pytest.mark.parametrize("parts", CLIPS, ids=lambda p: p[-1])
def test_foot_lock_removes_sliding(parts):
    m = clip(parts)
    raw_rot = m.rotvecs.copy()
    plants = detect_plants(m)
    for side in LEGS:
        assert plants[side].sum() >= 6, side  # walks and kicks: each foot plants
    out, rep = foot_lock(m, plants)
    np.testing.assert_array_equal(m.rotvecs, raw_rot)  # the raw take is kept as it was
    assert out.name.endswith("_footlock") and out is not m
    assert rep.sliding_before > 0
    assert rep.reduction >= 5.0, (parts[-1], rep.sliding_before, rep.sliding_after)
    assert abs(sliding_speed(out, plants) - rep.sliding_after) < 1e-9
    assert rep.max_moved_elsewhere <= 0.02
    assert rep.max_moved < 0.1
    # planted ankles sit still; feet keep their global orientation; the rest of the body is untouched
    P0, G0 = m.skeleton.fk(m.root_pos, m.rotvecs, return_rotations=True)
    P1, G1 = out.skeleton.fk(out.root_pos, out.rotvecs, return_rotations=True)
    for side, (hip, knee, foot, toe) in LEGS.items():
        j = JOINT_INDEX[foot]
        np.testing.assert_allclose(G1[:, j], G0[:, j], atol=1e-9)
    for j in ("root", "thorax", "head", "lwrist", "rwrist"):
        np.testing.assert_allclose(P1[:, JOINT_INDEX[j]], P0[:, JOINT_INDEX[j]], atol=1e-12)
    print(parts[-1], f"sliding {rep.sliding_before * 100:.2f} -> {rep.sliding_after * 100:.3f} cm/s "
          f"(x{min(rep.reduction, 1e4):.0f}), moved elsewhere {rep.max_moved_elsewhere * 100:.2f} cm")


def test_each_plant_is_pinned_in_place():
    m = clip(CLIPS[2])
    plants = detect_plants(m)
    out, _ = foot_lock(m, plants)
    P = out.positions()
    from kinect_synth_addon.core.footlock import _runs

    for side, (_, _, foot, _) in LEGS.items():
        for s, e in _runs(plants[side]):
            a = P[s:e, JOINT_INDEX[foot]]
            # pinned on the ground plane; a fully stretched leg may leave the ankle a few mm low
            assert np.abs(a[:, :2] - a[:, :2].mean(axis=0)).max() < 0.002
            assert np.abs(a[:, 2] - a[:, 2].mean()).max() < 0.01


def test_plants_alternate_in_a_walk():
    m = clip(CLIPS[3])
    p = detect_plants(m)
    # the swing of one foot is carried by the other: rarely both feet in the air in a walk
    both_up = ~(p["left"] | p["right"])
    assert both_up.mean() < 0.35
    # and the feet do not plant together all the time
    assert (p["left"] & p["right"]).mean() < 0.6


def test_no_plants_leaves_the_take_alone():
    m = clip(CLIPS[0])
    none = {s: np.zeros(len(m), dtype=bool) for s in LEGS}
    out, rep = foot_lock(m, none)
    np.testing.assert_allclose(out.positions(), m.positions(), atol=1e-12)
    assert rep.max_moved < 1e-12
    with pytest.raises(KinectSynthError):
        foot_lock(m.slice(0, 2))


def character_ankle_sliding(rig, feet, motion, plants):
    """Mean ground-plane speed (m/s, the take's metres) of a character's ankles during plants, retargeted."""
    from kinect_synth_addon.core.retarget import load_bone_map, retarget, target_fk

    res = retarget(motion, rig, load_bone_map("mixamo"))
    P = target_fk(rig, res) / res.scale
    v = []
    for side, bone in zip(LEGS, feet):
        d = np.linalg.norm(np.diff(P[:, rig.index[bone], :2], axis=0), axis=1) * motion.fps
        v.append(d[plants[side][1:] & plants[side][:-1]])
    return float(np.concatenate(v).mean())


@pytest.mark.parametrize("parts", [CLIPS[1], CLIPS[2]], ids=lambda p: p[-1])
def test_foot_lock_on_the_characters_legs_pins_its_feet(parts):
    """The take locked on the engine's legs still slides on a character of other proportions (the retarget keeps
    the rotations): 2-4 cm/s on this Mixamo rig, a third of the raw take's. Locked on the character's legs,
    its own ankles stay put, as the engine's do."""
    from kinect_synth_addon.core.retarget import foot_lock_on, load_bone_map
    from test_retarget import MIXAMO_NAMES, mixamo_rig

    m = clip(parts)
    rig, feet = mixamo_rig(), (MIXAMO_NAMES["foot.L"], MIXAMO_NAMES["foot.R"])
    locked, rep = foot_lock_on(m, rig, load_bone_map("mixamo"))
    np.testing.assert_allclose(locked.rotvecs[:, JOINT_INDEX["head"]], m.rotvecs[:, JOINT_INDEX["head"]], atol=1e-12)
    assert locked.skeleton is m.skeleton and locked.name.endswith("_footlock")
    raw = character_ankle_sliding(rig, feet, m, rep.plants)
    on_engine = character_ankle_sliding(rig, feet, foot_lock(m, rep.plants)[0], rep.plants)
    on_character = character_ankle_sliding(rig, feet, locked, rep.plants)
    assert on_engine > 0.02 and on_engine > raw / 4, (raw, on_engine)
    assert on_character < 0.005 and on_character < raw / 10, (raw, on_character)
    assert abs(on_character - rep.sliding_after) < 0.002
