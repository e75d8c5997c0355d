"""Baking onto a real generated Rigify rig (bpy's bundled Rigify add-on): keys on the FK controls, the
IK/FK switches keyed to FK, and the evaluated deformation (DEF-) bones following the take."""

import numpy as np
import pytest

from conftest import require_data
from kinect_synth_addon.core.motion import load_motion
from kinect_synth_addon.core.naming import JOINT_INDEX

BANDAI_KICK = ("mocap", "bandai", "dataset-1", "data", "dataset-1_kick_normal_001.bvh")
DAZ = ("mocap", "cmu-daz", "SheffieldML-GPmat-bvh", "10_01.bvh")


@pytest.fixture(scope="module")
def rigify_blend(bpy, tmp_path_factory):
    """A Rigify human metarig generated into a full rig (about 700 bones), saved once for the module."""
    import addon_utils

    bpy.ops.wm.read_factory_settings(use_empty=True)
    addon_utils.enable("rigify", default_set=True)
    if "rigify" not in bpy.context.preferences.addons:
        pytest.skip("bpy's Rigify add-on cannot be enabled here")
    bpy.ops.object.armature_human_metarig_add()
    assert bpy.ops.pose.rigify_generate() == {"FINISHED"}
    rig = bpy.data.objects["rig"]
    assert len(rig.data.bones) > 500
    path = tmp_path_factory.mktemp("rigify") / "rigify_rig.blend"
    bpy.ops.wm.save_as_mainfile(filepath=str(path))
    return path


@pytest.fixture
def rig(bpy, rigify_blend):
    bpy.ops.wm.open_mainfile(filepath=str(rigify_blend))
    return bpy.data.objects["rig"]


def def_points(bpy, obj, names, frames):
    out = np.empty((len(frames), len(names), 3))
    for k, f in enumerate(frames):
        bpy.context.scene.frame_set(int(f))
        for i, n in enumerate(names):
            out[k, i] = tuple(obj.matrix_world @ obj.pose.bones[n].head)
    return out


@pytest.mark.parametrize("clip", [BANDAI_KICK, DAZ])
def test_bake_onto_rigify_controls(bpy, rig, clip):
    from kinect_synth_addon.blender.bake import action_fcurves
    from kinect_synth_addon.blender.retarget_bake import (RIGIFY_SWITCHES, bake_retargeted, bake_rigify_controls,
                                                          is_rigify_rig)

    assert is_rigify_rig(rig)
    m = load_motion(require_data(*clip))
    m = m.slice(1, 61) if clip == DAZ else m.slice(60, 120)  # Daz: skip the T-pose frame; the kick's spin
    report = {}
    counts = (len(bpy.data.objects), len(bpy.data.armatures), len(bpy.data.scenes))
    res = bake_rigify_controls(rig, m, "take", report=report)
    # solved on the stripped copy of the rig, which matched the real rig on the checked frames, and left nothing
    assert report["solved_on"] == "proxy", report
    assert report["proxy_mismatch"] < 1e-5 and report["proxy_bones"] < len(rig.data.bones) / 4, report
    assert (len(bpy.data.objects), len(bpy.data.armatures), len(bpy.data.scenes)) == counts
    # the solve puts every ORG bone (what the DEF bones follow) where the retarget wants it: the pelvis and
    # legs exactly, the upper body within a centimetre (Rigify interpolates the middle of the spine)
    assert report["rotation_error_deg"] < 0.05, report
    assert report["position_error"] < 0.02, report
    for o in ("ORG-spine", "ORG-thigh.L", "ORG-shin.R", "ORG-foot.L", "ORG-toe.R"):
        assert report["position_errors"][o] < 1e-3, (o, report["position_errors"][o])
    print("rigify solve:", {k: round(v * 100, 2) for k, v in report["position_errors"].items()}, "cm")
    paths = {fc.data_path for fc in action_fcurves(res.action, rig)}
    assert 'pose.bones["upper_arm_fk.L"].rotation_quaternion' in paths
    assert 'pose.bones["torso"].location' in paths
    assert not any(p.startswith(('pose.bones["DEF-', 'pose.bones["ORG-')) for p in paths)
    for n in RIGIFY_SWITCHES:
        assert f'pose.bones["{n}"]["IK_FK"]' in paths
    assert rig.animation_data.action == res.action
    assert not rig.pose.bones["torso"].constraints  # nothing added to the controls

    # the evaluated deformation bones follow the take: each end effector relative to its limb's base, in units
    # of the limb's rest length on each rig (the rigs' proportions differ), as for the other retarget targets
    frames = np.arange(0, len(m), 5)
    limbs = {  # DEF base, DEF tip, ORG tip (same rest head), engine base, engine tip
        "left hand": ("DEF-upper_arm.L", "DEF-hand.L", "ORG-hand.L", "lhumerus", "lwrist"),
        "right hand": ("DEF-upper_arm.R", "DEF-hand.R", "ORG-hand.R", "rhumerus", "rwrist"),
        "left foot": ("DEF-thigh.L", "DEF-foot.L", "ORG-foot.L", "lfemur", "lfoot"),
        "right foot": ("DEF-thigh.R", "DEF-foot.R", "ORG-foot.R", "rfemur", "rfoot"),
        "head": ("DEF-spine.001", "DEF-spine.006", "ORG-spine.006", "lowerback", "head"),
    }
    names = sorted({n for v in limbs.values() for n in v[:3]})
    got = def_points(bpy, rig, names, frames + res.frame_start)
    at = {n: i for i, n in enumerate(names)}
    E = m.positions()
    eng_rest = m.skeleton.rest_positions()
    worst = {}
    for what, (base, tip, org_tip, eb, et) in limbs.items():
        # the deformation bone is where the solved ORG bone is (within a millimetre)
        np.testing.assert_allclose(got[:, at[tip]], got[:, at[org_tip]], atol=1e-3)
        lt = np.linalg.norm(np.array(rig.data.bones[tip].head_local) - np.array(rig.data.bones[base].head_local))
        le = np.linalg.norm(eng_rest[JOINT_INDEX[et]] - eng_rest[JOINT_INDEX[eb]])
        pt = (got[:, at[tip]] - got[:, at[base]]) / lt
        pe = (E[frames, JOINT_INDEX[et]] - E[frames, JOINT_INDEX[eb]]) / le
        err = np.linalg.norm(pt - pe, axis=1)
        worst[what] = round(float(err.max()), 3)
        assert err.max() < 0.15, (what, err.max())
        assert np.median(err) < 0.08, (what, np.median(err))  # the metarig's knee sits lower than CMU's
    print("rigify DEF effector error / limb length:", worst)
    # the DEF bones move with the take (keys on them would have been overridden)
    assert np.linalg.norm(got[:, at["DEF-hand.L"]] - got[:1, at["DEF-hand.L"]], axis=1).max() > 0.05
    # no flips: every keyed rotation is continuous frame to frame
    qs = {}
    for fc in action_fcurves(res.action, rig):
        if fc.data_path.endswith("rotation_quaternion"):
            qs.setdefault(fc.data_path, [None] * 4)[fc.array_index] = np.array(
                [fc.evaluate(f) for f in range(res.frame_start, res.frame_end + 1)])
    for path, comps in qs.items():
        q = np.stack(comps, axis=1)
        assert np.einsum("ti,ti->t", q[1:], q[:-1]).min() > 0.9, path
    # the auto path: bake_retargeted picks the controls on a generated Rigify rig
    res2 = bake_retargeted(rig, m.slice(0, 5), "auto_take")
    assert res2.action["kinect_synth_rigify_controls"]
    res3 = bake_retargeted(rig, m.slice(0, 5), "bones_take", onto="bones")
    assert "kinect_synth_rigify_controls" not in res3.action


def test_rigify_proxy_solve_matches_the_real_rig(bpy, rig, monkeypatch):
    """The stripped copy gives the keys the solve on the real rig gives; a rig it cannot be made for is solved
    on itself."""
    from kinect_synth_addon.blender import retarget_bake
    from kinect_synth_addon.blender.bake import action_fcurves

    m = load_motion(require_data(*BANDAI_KICK)).slice(80, 92)  # mid-spin: the torso turns fast
    reports = {}
    keys = {}
    for proxy in (True, False):
        reports[proxy] = {}
        res = retarget_bake.bake_rigify_controls(rig, m, f"take_{proxy}", report=reports[proxy], proxy=proxy)
        keys[proxy] = {(fc.data_path, fc.array_index): np.array([k.co[1] for k in fc.keyframe_points])
                       for fc in action_fcurves(res.action, rig)}
    assert reports[True]["solved_on"] == "proxy" and reports[False]["solved_on"] == "rig"
    assert keys[True].keys() == keys[False].keys()
    worst = max(float(np.abs(keys[True][k] - keys[False][k]).max()) for k in keys[False])
    assert worst < 1e-5, worst  # float32 round-off of the pose channels
    for o, e in reports[False]["position_errors"].items():
        assert abs(reports[True]["position_errors"][o] - e) < 1e-5, o
    assert abs(reports[True]["rotation_error_deg"] - reports[False]["rotation_error_deg"]) < 0.01

    # a copy that does not compute what the rig computes (a mechanism bone posed on the copy only) is caught
    # by the check on the real rig, and the take is solved on the rig itself
    build = retarget_bake._RigProxy._build

    def skewed(self, obj, needed):
        build(self, obj, needed)
        self.obj.pose.bones["MCH-upper_arm_parent.L"].rotation_quaternion = (0.99, 0.1, 0.0, 0.0)

    monkeypatch.setattr(retarget_bake._RigProxy, "_build", skewed)
    report = {}
    retarget_bake.bake_rigify_controls(rig, m.slice(0, 3), "take_skewed", report=report)
    assert report["solved_on"] == "rig" and report["proxy_mismatch"] > 0.01, report
    assert report["position_errors"]["ORG-hand.L"] < 0.01, report
    assert rig.pose.bones["MCH-upper_arm_parent.L"].rotation_quaternion[0] == 1.0  # the real rig untouched

    def refuse(*a, **k):
        raise RuntimeError("no copy here")

    monkeypatch.setattr(retarget_bake, "_RigProxy", refuse)
    report = {}
    res = retarget_bake.bake_rigify_controls(rig, m.slice(0, 3), "take_fallback", report=report)
    assert report["solved_on"] == "rig" and "no copy here" in report["proxy_error"], report
    assert report["position_errors"]["ORG-foot.L"] < 1e-3
    assert res.frame_end - res.frame_start == 2


def test_rigify_controls_refused_elsewhere(bpy, rig):
    from kinect_synth_addon.blender.retarget_bake import bake_retargeted
    from kinect_synth_addon.core.errors import KinectSynthError

    m = load_motion(require_data(*BANDAI_KICK)).slice(0, 3)
    meta = bpy.data.objects["metarig"]  # the metarig has Rigify names but no controls
    with pytest.raises(KinectSynthError, match="not a generated Rigify rig"):
        bake_retargeted(meta, m, onto="controls")
    with pytest.raises(KinectSynthError, match="root motion"):
        bake_retargeted(rig, m, root_motion="ground")
