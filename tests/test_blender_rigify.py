"""Baking onto a real generated Rigify rig (bpy's bundled Rigify add-on): keys on the FK controls, the
IK/FK switches keyed to FK, and the evaluated deformation (DEF-) bones following the take."""

import numpy as np
import pytest

from conftest import require_data
from kinect_synth_addon.core.motion import load_motion
from kinect_synth_addon.core.naming import JOINT_INDEX

BANDAI_KICK = ("mocap", "bandai", "dataset-1", "data", "dataset-1_kick_normal_001.bvh")
DAZ = ("mocap", "cmu-daz", "SheffieldML-GPmat-bvh", "10_01.bvh")
CMU_WALK = ("mocap", "cmu", "asfamc", "35_01.amc")  # 3 s of walking (3.8 m), with finger joints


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


def bone_ends(bpy, obj, frames, prefix="DEF-"):
    """Armature-space heads and tails of every bone named ``prefix``..., per frame: names, (F, B, 3) x 2."""
    names = [b.name for b in obj.pose.bones if b.name.startswith(prefix)]
    rows = [obj.pose.bones.find(n) for n in names]
    n = len(obj.pose.bones)
    heads, tails = np.empty((len(frames), len(names), 3)), np.empty((len(frames), len(names), 3))
    buf = np.empty(n * 3, dtype=np.float32)
    for k, f in enumerate(frames):
        bpy.context.scene.frame_set(int(f))
        obj.pose.bones.foreach_get("head", buf)
        heads[k] = buf.reshape(n, 3)[rows]
        obj.pose.bones.foreach_get("tail", buf)
        tails[k] = buf.reshape(n, 3)[rows]
    return names, heads, tails


def def_retarget(rig, m):
    """What the DEF-bone retarget gives (no controls): every bone's armature-space matrix (T, B, 4, 4) and tail."""
    from kinect_synth_addon.blender.retarget_bake import read_target, resolve_map
    from kinect_synth_addon.core.retarget import retarget, target_fk

    target = read_target(rig)
    bm, mapping = resolve_map(rig, "rigify")
    res = retarget(m, target, mapping, root_motion="none", copies=bm.resolve_copies(target.names))
    M = np.zeros((len(m), len(target.names), 4, 4))
    M[..., :3, :3] = res.world_rotations @ target.rest
    M[..., :3, 3] = target_fk(target, res)
    M[..., 3, 3] = 1.0
    tails = M[..., :3, 3] + np.einsum("tbij,bj->tbi", res.world_rotations, target.tails - target.heads)
    return target.index, M, tails


FINGERS = [f"{f}.{k:02d}.{s}" for s in "LR" for f in ("thumb", "f_index", "f_middle", "f_ring", "f_pinky")
           for k in (1, 2, 3)]


def rotation(M):
    u, _, vt = np.linalg.svd(M[:3, :3])
    return u @ vt


def check_fingers(bpy, rig, m, res, report, frames):
    """The DEF finger bones against the take: relative to their hand, where the DEF-bone retarget puts them
    (a source with finger joints), else at the rig's rest.  Returns the worst errors (mm, degrees)."""
    pb = rig.pose.bones
    index, M_ref, tails_ref = def_retarget(rig, m)
    has = bool(np.abs(m.rotvecs[:, [JOINT_INDEX[s + j] for s in "lr" for j in ("hand", "fingers", "thumb")]]).max()
               > 1e-5)
    assert report["finger_sides"] == ("LR" if has else ""), report["finger_sides"]
    worst_p = worst_aim = worst_rot = 0.0
    for f in frames:
        bpy.context.scene.frame_set(int(f) + res.frame_start)
        for n in FINGERS:
            hand = "DEF-hand." + n[-1]
            H = np.linalg.inv(np.array(pb[hand].matrix))
            got = H @ np.array(pb["DEF-" + n].matrix)
            got_tail = (H @ np.array((*pb["DEF-" + n].tail, 1.0)))[:3]
            if has:  # the DEF-bone retarget, in its own hand's frame
                Hr = np.linalg.inv(M_ref[f, index[hand]])
                want = Hr @ M_ref[f, index["DEF-" + n]]
                want_tail = (Hr @ np.array((*tails_ref[f, index["DEF-" + n]], 1.0)))[:3]
            else:  # the rig's rest, relative to the hand's rest
                b, bh = rig.data.bones["DEF-" + n], rig.data.bones[hand]
                Hr = np.linalg.inv(np.array(bh.matrix_local))
                want = Hr @ np.array(b.matrix_local)
                want_tail = (Hr @ np.array((*b.tail_local, 1.0)))[:3]
            worst_p = max(worst_p, np.linalg.norm(got[:3, 3] - want[:3, 3]), np.linalg.norm(got_tail - want_tail))
            g, w = rotation(got), rotation(want)  # (the hand's matrix may carry a little stretch)
            worst_aim = max(worst_aim, np.degrees(np.arccos(np.clip(g[:, 1] @ w[:, 1], -1, 1))))
            if not n.endswith(("01.L", "01.R")):  # the first phalanx's roll is Rigify's (its MCH stretches)
                c = (np.trace(g.T @ w) - 1) / 2
                worst_rot = max(worst_rot, np.degrees(np.arccos(np.clip(c, -1, 1))))
    return worst_p * 1000, worst_aim, worst_rot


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
    # the fingers: the FK finger controls are keyed (masters, tips and the palm at rest), and the DEF finger
    # bones follow the take relative to their hands: where the DEF-bone retarget puts them when the source has
    # finger joints (Daz), at the rig's rest when it has none (Bandai)
    for n in ("f_index.02.L", "thumb.01.R", "f_pinky.03.L"):
        assert f'pose.bones["{n}"].rotation_quaternion' in paths
    for n in ("f_index.01_master.L", "thumb.01.L.001"):
        assert f'pose.bones["{n}"].rotation_quaternion' in paths and f'pose.bones["{n}"].location' in paths
    assert 'pose.bones["palm.L"].rotation_euler' in paths  # at rest, in its own (Euler) rotation mode
    fp, aim, rot = check_fingers(bpy, rig, m, res, report, frames)
    print(f"rigify DEF fingers vs {'the DEF-bone retarget' if report['finger_sides'] else 'rest'}: "
          f"{fp * 1000:.1f} um, aim {aim:.3f} deg, rotation (2nd/3rd phalanges) {rot:.3f} deg")
    assert fp < 0.05 and aim < 0.1 and rot < 0.1, (fp, aim, rot)  # (float32 matrices: arccos resolves 0.03 deg)
    if report["finger_sides"]:
        assert report["finger_position_error"] < 1e-4, report["finger_errors"]
        # the fingers really move: the thumb's tip is not at its rest relative to the hand
        tip = np.linalg.inv(np.array(rig.pose.bones["DEF-hand.L"].matrix)) @ np.array(
            (*rig.pose.bones["DEF-thumb.03.L"].tail, 1.0))
        rest = np.linalg.inv(np.array(rig.data.bones["DEF-hand.L"].matrix_local)) @ np.array(
            (*rig.data.bones["DEF-thumb.03.L"].tail_local, 1.0))
        assert np.linalg.norm(tip - rest) > 0.01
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
        bake_retargeted(rig, m, root_motion="sideways")


def test_rigify_ground_root_motion(bpy, rig):
    """Root Motion: Ground onto a Rigify rig's controls: the root control carries the ground-plane path and the
    heading (it stays on the ground and turns about Z only), the torso the rest, and every deformation bone
    lands where it does without root motion."""
    from kinect_synth_addon.blender.bake import action_fcurves
    from kinect_synth_addon.blender.retarget_bake import bake_retargeted

    m = load_motion(require_data(*BANDAI_KICK)).slice(40, 130)  # steps in, kicks and spins
    rep_on = {}
    from kinect_synth_addon.blender import retarget_bake

    on = retarget_bake.bake_rigify_controls(rig, m, "kick_rm", root_motion="ground", report=rep_on)
    off = bake_retargeted(rig, m, "kick", root_motion="auto")  # the Rigify map's default: no root motion
    assert on.action["kinect_synth_root_motion"] == "ground:root" and off.action["kinect_synth_root_motion"] == "none"
    assert rep_on["solved_on"] == "proxy", rep_on
    paths = {fc.data_path for fc in action_fcurves(on.action, rig)}
    assert {'pose.bones["root"].location', 'pose.bones["root"].rotation_quaternion'} <= paths
    frames = np.arange(0, len(m), 3)
    rig.animation_data.action = on.action
    names, h_on, t_on = bone_ends(bpy, rig, frames + on.frame_start)
    root = []
    for f in frames:
        bpy.context.scene.frame_set(int(f) + on.frame_start)
        root.append(np.array(rig.pose.bones["root"].matrix) @ np.linalg.inv(np.array(rig.data.bones["root"].matrix_local)))
    rig.animation_data.action = off.action
    _, h_off, t_off = bone_ends(bpy, rig, frames + off.frame_start)
    bpy.context.scene.frame_set(off.frame_start + 10)
    np.testing.assert_allclose(np.array(rig.pose.bones["root"].matrix), np.array(rig.data.bones["root"].matrix_local),
                               atol=1e-6)  # without root motion the root is keyed at rest
    worst = max(np.abs(h_on - h_off).max(), np.abs(t_on - t_off).max())
    print(f"rigify ground root motion: {len(names)} DEF bones within {worst * 1000:.3f} mm of the bake without it")
    assert worst < 1e-3, worst
    root = np.array(root)
    np.testing.assert_allclose(root[:, 2, 3], 0.0, atol=1e-6)  # on the ground
    np.testing.assert_allclose(root[:, :3, 2], np.broadcast_to([0.0, 0.0, 1.0], (len(root), 3)), atol=1e-6)  # yaw
    yaw = np.unwrap(np.arctan2(root[:, 1, 0], root[:, 0, 0]))
    assert np.ptp(yaw) > np.radians(90)  # the spin is on the root
    travel = np.linalg.norm(root[:, :2, 3] - root[:1, :2, 3], axis=1).max()
    assert travel > 0.05, travel
    # the root follows the pelvis on the ground: the pelvis stays above it, within a hip's sway
    pelvis = h_on[:, names.index("DEF-spine")]
    assert np.linalg.norm(pelvis[:, :2] - root[:, :2, 3], axis=1).max() < 0.25


@pytest.mark.parametrize("root_motion", ["none", "ground"])
def test_rigify_controls_on_a_tilted_rig_object(bpy, rig, root_motion):
    """A generated rig whose armature data lies along Y, its object turned 90 degrees about X to stand (as a Y-up
    FBX round trip leaves it): the controls bake puts every deformation bone where it is on the upright rig,
    in the world (it lay on its back, 2-3 m off), root motion on the ground too."""
    from mathutils import Matrix

    from kinect_synth_addon.blender.retarget_bake import bake_rigify_controls

    m = load_motion(require_data(*CMU_WALK)).resampled(30.0).slice(0, 40)
    frames = [1, 20, 40]

    def world_ends():
        names, heads, tails = bone_ends(bpy, rig, frames)
        M = np.array(rig.matrix_world)
        return np.concatenate([heads, tails], axis=1) @ M[:3, :3].T + M[:3, 3]

    bake_rigify_controls(rig, m, "upright", root_motion=root_motion)
    upright = world_ends()
    rig.animation_data.action = None
    for pb in rig.pose.bones:
        pb.matrix_basis = Matrix.Identity(4)
    bpy.context.view_layer.objects.active = rig
    for o in bpy.context.selected_objects:
        o.select_set(False)
    rig.select_set(True)
    rig.rotation_euler = (-np.pi / 2, 0.0, 0.0)
    bpy.ops.object.transform_apply(location=False, rotation=True, scale=False)  # the data now lies along Y
    rig.rotation_euler = (np.pi / 2, 0.0, 0.0)  # and the object stands it up
    bpy.context.view_layer.update()
    report = {}
    bake_rigify_controls(rig, m, "tilted", report=report, root_motion=root_motion)
    assert report["solved_on"] == "proxy", report
    np.testing.assert_allclose(world_ends(), upright, atol=1e-4)


def test_batch_bake_controls_onto_a_linked_rigify_character(bpy, rigify_blend, tmp_path):
    """batch_bake.py links the generated rig from its .blend (library override) and bakes onto its controls,
    with ground root motion: keys on the override's controls, and its deformation bones where a bake on the
    local rig without root motion puts them."""
    import os
    import subprocess
    import sys
    from pathlib import Path

    from kinect_synth_addon.blender.bake import action_fcurves
    from kinect_synth_addon.blender.retarget_bake import bake_rigify_controls

    root = Path(__file__).resolve().parents[1]
    clip = require_data(*CMU_WALK)
    out = tmp_path / "shot.blend"
    r = subprocess.run([sys.executable, str(root / "scripts" / "batch_bake.py"), "--input", str(clip), "--output",
                        str(out), "--mode", "clip", "--target-rig", str(rigify_blend), "--target-object", "rig",
                        "--bake-onto", "controls", "--root-motion", "ground", "--action-name", "walk"],
                       capture_output=True, text=True, timeout=300, env=dict(os.environ, HOME=str(tmp_path)), cwd=root)
    assert r.returncode == 0, r.stdout + r.stderr
    bpy.ops.wm.open_mainfile(filepath=str(out))
    o = bpy.data.objects["rig"]
    assert o.override_library is not None and o.library is None
    act = o.animation_data.action
    assert act.name == "walk" and act["kinect_synth_rigify_controls"]
    assert act["kinect_synth_root_motion"] == "ground:root"
    paths = {fc.data_path for fc in action_fcurves(act, o)}
    for n in ("torso", "spine_fk.003", "upper_arm_fk.L", "shin_fk.R", "f_index.02.L", "thumb.01.R", "root"):
        assert f'pose.bones["{n}"].rotation_quaternion' in paths, n
    assert 'pose.bones["root"].location' in paths and 'pose.bones["torso"].location' in paths
    assert not any(p.startswith(('pose.bones["DEF-', 'pose.bones["ORG-')) for p in paths)
    span = tuple(act.frame_range)
    assert span == (1.0, 90.0), span  # 358 frames at 120 fps, resampled to the scene's 30
    frames = np.arange(0, 90, 4)
    names, heads, tails = bone_ends(bpy, o, frames + 1)
    bpy.context.scene.frame_set(80)
    assert np.linalg.norm(np.array(o.pose.bones["root"].matrix)[:2, 3]) > 1.0  # walked off with the root
    # the same take baked onto the local rig without root motion
    bpy.ops.wm.open_mainfile(filepath=str(rigify_blend))
    rig = bpy.data.objects["rig"]
    res = bake_rigify_controls(rig, load_motion(clip), "walk", fps=30.0)
    assert (res.frame_start, res.frame_end) == span
    names2, heads2, tails2 = bone_ends(bpy, rig, frames + res.frame_start)
    assert names == names2
    worst = max(np.abs(heads - heads2).max(), np.abs(tails - tails2).max())
    print(f"batch bake onto a linked Rigify character: {len(names)} DEF bones within {worst * 1000:.3f} mm "
          f"of the local bake")
    assert worst < 1e-3, worst


FOUR = ("f_index", "f_middle", "f_ring", "f_pinky")


def finger_pose(bpy, obj, frames, prefix):
    """Per frame, side and finger (index, middle, ring, pinky): the angle (degrees) of the first phalanx from its
    rest relative to the hand, its bend to the second phalanx, its spread from the middle's first phalanx, and the
    two phalanges' directions relative to the hand (as if the hand were at its rest: the same on rigs whose hand
    bones' rolls differ); the thumb's angle from rest too (key "thumb")."""
    pb, bones = obj.pose.bones, obj.data.bones

    def ang(a, b):
        return float(np.degrees(np.arccos(np.clip(a @ b / np.linalg.norm(a) / np.linalg.norm(b), -1, 1))))

    out = {}
    for f in frames:
        bpy.context.scene.frame_set(int(f))
        for s in "LR":
            H = rotation(np.array(pb[f"{prefix}hand.{s}"].matrix))
            Hr = rotation(np.array(bones[f"{prefix}hand.{s}"].matrix_local))
            y = {(n, k): Hr @ H.T @ rotation(np.array(pb[f"{prefix}{n}.0{k}.{s}"].matrix))[:, 1]
                 for n in FOUR for k in (1, 2)}
            for n in FOUR + ("thumb",):
                R = H.T @ rotation(np.array(pb[f"{prefix}{n}.01.{s}"].matrix))
                Rr = Hr.T @ rotation(np.array(bones[f"{prefix}{n}.01.{s}"].matrix_local))
                turn = np.degrees(np.arccos(np.clip((np.trace(R @ Rr.T) - 1) / 2, -1, 1)))
                if n != "thumb":
                    out.setdefault((s, n), []).append((turn, ang(y[n, 1], y[n, 2]), ang(y[n, 1], y["f_middle", 1]),
                                                       y[n, 1], y[n, 2]))
                else:
                    out.setdefault((s, n), []).append((turn,))
    return out


def rest_fingers(obj, prefix):
    """At the rig's rest: each finger's bend (1st to 2nd phalanx) and spread from the middle finger (degrees)."""
    bones = obj.data.bones
    out = {}
    for s in "LR":
        y = {(n, k): np.array(bones[f"{prefix}{n}.0{k}.{s}"].matrix_local)[:3, 1] for n in FOUR for k in (1, 2)}
        for n in FOUR:
            out[s, n] = tuple(float(np.degrees(np.arccos(np.clip(a @ b, -1, 1))))
                              for a, b in ((y[n, 1], y[n, 2]), (y[n, 1], y["f_middle", 1])))
    return out


def test_every_finger_follows_cmus_fingers_joint(bpy, rig):
    """CMU's one "fingers" joint drives all four fingers: on the generated rig's deformation bones through the
    finger FK controls, and on the metarig's own bones (Bake Onto: Bones).  Each finger's first phalanx moves
    with the take relative to the hand, each finger curls as the middle does (whatever its own rest curl) and
    keeps its rest spread, the two bakes agree; a source without finger joints (Bandai) leaves every finger and
    the thumb at rest with the hand."""
    from kinect_synth_addon.blender.retarget_bake import bake_retargeted, bake_rigify_controls

    meta = bpy.data.objects["metarig"]
    walk = load_motion(require_data(*CMU_WALK)).resampled(30.0).slice(0, 45)  # the hand joint moves
    report = {}
    on_rig = bake_rigify_controls(rig, walk, "walk", report=report)
    assert report["finger_sides"] == "LR" and report["finger_position_error"] < 1e-4, report["finger_errors"]
    on_meta = bake_retargeted(meta, walk, "walk_meta", bone_map="rigify", onto="bones")
    frames = np.arange(0, len(walk), 4)
    got = {"rig": finger_pose(bpy, rig, frames + on_rig.frame_start, "DEF-"),
           "metarig": finger_pose(bpy, meta, frames + on_meta.frame_start, "")}
    rest = rest_fingers(meta, "")
    figures = {}
    for what, pose in got.items():
        for s in "LR":
            middle = np.array([p[1] for p in pose[s, "f_middle"]])
            assert middle.min() > 3.0, middle  # the take's curl (CMU's fingers joint: 7 degrees), not the rest's
            for n in FOUR:
                turn, bend, spread = (np.array([p[i] for p in pose[s, n]]) for i in range(3))
                assert turn.min() > 2.0 and np.ptp(turn) > 0.5, (what, s, n, turn)  # moves with the take
                assert np.abs(bend - middle).max() < 2.0, (what, s, n, bend, middle)
                assert np.abs(spread - rest[s, n][1]).max() < 1.5, (what, s, n, spread, rest[s, n])
                figures[what, s, n] = (round(float(bend.mean()), 2), round(float(spread.mean() - rest[s, n][1]), 2))
    for s in "LR":  # the controls bake puts the DEF fingers where the bones bake puts the metarig's
        for n in FOUR:
            for a, b in zip(got["rig"][s, n], got["metarig"][s, n]):
                for va, vb in ((a[3], b[3]), (a[4], b[4])):
                    assert np.degrees(np.arccos(np.clip(va @ vb, -1, 1))) < 0.2, (s, n)
    print("four fingers (bend deg, spread change deg):", {f"{w}/{s}/{n}": v for (w, s, n), v in figures.items()
                                                          if s == "L"},
          "rest bends:", {n: round(rest["L", n][0], 1) for n in FOUR})

    kick = load_motion(require_data(*BANDAI_KICK)).slice(60, 80)  # no finger joints
    report = {}
    on_rig = bake_rigify_controls(rig, kick, "kick", report=report)
    assert report["finger_sides"] == ""
    on_meta = bake_retargeted(meta, kick, "kick_meta", bone_map="rigify", onto="bones")
    worst = 0.0
    for obj, res, prefix in ((rig, on_rig, "DEF-"), (meta, on_meta, "")):
        pose = finger_pose(bpy, obj, np.arange(0, len(kick), 5) + res.frame_start, prefix)
        worst = max(worst, max(p[0] for v in pose.values() for p in v))
    print(f"no finger joints: every finger within {worst:.4f} deg of its rest relative to the hand")
    assert worst < 0.05, worst


def _keys(action, obj):
    from kinect_synth_addon.blender.bake import action_fcurves

    out = {}
    for fc in action_fcurves(action, obj):
        co = np.empty(2 * len(fc.keyframe_points), dtype=np.float32)
        fc.keyframe_points.foreach_get("co", co)
        out[fc.data_path, fc.array_index] = co
    return out


def _assert_same_keys(got, want):
    assert got.keys() == want.keys()
    for k in want:
        assert np.array_equal(got[k], want[k]), k  # bit for bit


def rig_state(rig):
    """Everything a bake may touch on the rig: each pose bone's rotation mode and channels and its custom properties
    (the IK/FK switches), the active Action and slot."""
    bones = {}
    for b in rig.pose.bones:
        props = {k: (b[k].to_list() if hasattr(b[k], "to_list") else b[k]) for k in b.keys()
                 if isinstance(b[k], (int, float)) or hasattr(b[k], "to_list")}
        bones[b.name] = (b.rotation_mode, tuple(b.rotation_quaternion), tuple(b.rotation_euler),
                         tuple(b.rotation_axis_angle), tuple(b.location), tuple(b.scale), props)
    ad = rig.animation_data
    return bones, (ad.action, getattr(ad, "action_slot", None)) if ad is not None else None


def data_counts(bpy):
    return {what: len(getattr(bpy.data, what)) for what in ("objects", "armatures", "scenes", "actions")}


def pose_by_hand(rig):
    """A rig someone has worked on: a hand-keyed Action, controls off their rest (one in Euler angles past a
    half turn), an IK/FK switch half-way."""
    pb = rig.pose.bones
    pb["upper_arm_fk.L"].rotation_quaternion = (0.9, 0.2, 0.3, 0.1)
    pb["upper_arm_fk.L"].keyframe_insert("rotation_quaternion", frame=1)
    rig.animation_data.action.name = "Blocking"
    pb["torso"].location = (0.1, 0.0, 0.05)
    pb["hand_fk.R"].rotation_mode = "XYZ"
    pb["hand_fk.R"].rotation_euler = (3.5, -0.2, 7.0)
    pb["f_index.02.L"].rotation_quaternion = (0.8, 0.0, 0.6, 0.0)
    pb["upper_arm_parent.L"]["IK_FK"] = 0.3


def test_the_rigify_bake_in_steps_keys_what_the_one_call_bake_keys(bpy, rig):
    """bake_rigify_controls_steps (the panel's Bake: a step per evaluation of the rig, Blender evaluating the scene
    in between) keys exactly what bake_rigify_controls does, fingers, ground root motion and the solve on the real
    rig included, and says how far the solve is."""
    from kinect_synth_addon.blender import retarget_bake as rb

    walk = load_motion(require_data(*CMU_WALK)).resampled(30.0).slice(0, 24)  # with finger joints
    kick = load_motion(require_data(*BANDAI_KICK)).slice(80, 84)
    for m, kw in ((walk, {}), (walk, {"root_motion": "ground"}), (kick, {"proxy": False})):
        T = len(m)
        rep_one, rep_steps = {}, {}
        one = rb.bake_rigify_controls(rig, m, "one_call", report=rep_one, **kw)
        steps = rb.bake_rigify_controls_steps(rig, m, "steps", report=rep_steps, **kw)
        seen = []
        while True:
            try:
                seen.append(next(steps))
            except StopIteration as stop:
                res = stop.value
                break
            bpy.context.scene.frame_set(1 + len(seen) % 7)  # what Blender may do between two ticks
        assert rep_steps["solved_on"] == ("rig" if kw.get("proxy") is False else "proxy"), rep_steps
        _assert_same_keys(_keys(res.action, rig), _keys(one.action, rig))
        for k in ("position_error", "rotation_error_deg", "proxy_mismatch", "finger_position_error"):
            assert rep_steps[k] == rep_one[k], k
        assert len(seen) > 2 * T  # a step per evaluation: fractions of a millisecond on the copy, not a frame's solve
        fractions = [f for f, _ in seen]
        assert fractions == sorted(fractions) and 0.0 <= fractions[0] and fractions[-1] <= 1.0
        where = " on the rig" if kw.get("proxy") is False else ""
        messages = {msg for _, msg in seen}
        assert {f"solving the Rigify controls{where} {t}/{T}" for t in (1, T // 2, T)} <= messages, sorted(messages)
        assert rig.animation_data.action == res.action
    print(f"rigify bake in steps: {len(seen)} steps for {T} frames on the rig, keys identical")


def test_a_rigify_bake_cancelled_or_failing_mid_solve_leaves_the_rig_as_it_was(bpy, rig, monkeypatch):
    """Closing the steps mid-solve (the panel's Esc) or an error in the solve: the rig's pose, rotation modes,
    IK/FK switches and Action are as before, the copy of the rig is gone and no Action is made."""
    from kinect_synth_addon.blender import retarget_bake as rb

    pose_by_hand(rig)
    bpy.context.view_layer.update()
    before, counts = rig_state(rig), data_counts(bpy)
    m = load_motion(require_data(*CMU_WALK)).resampled(30.0).slice(0, 20)
    for how, at, proxy in (("close", "retargeting the take onto the Rigify rig", True),
                           ("close", "solving the Rigify finger controls", True),
                           ("close", "copying the rig for the Rigify solve", True),
                           ("close", "solving the Rigify controls 10/20", True),
                           ("error", "solving the Rigify controls 10/20", True),
                           ("close", "solving the Rigify controls on the rig 10/20", False)):
        steps = rb.bake_rigify_controls_steps(rig, m, "cancelled", proxy=proxy)
        for _, msg in steps:
            if msg == at:
                break
        else:
            raise AssertionError(f"no step {at!r}")
        if at.startswith("solving the Rigify controls"):
            assert rig_state(rig) != before  # mid-solve: the rig's controls are reset, its switches at FK
            assert ("KinectSynth_rigify_solve" in bpy.data.scenes) == proxy  # solving on the copy
        if how == "error":
            def broken(self, view_layer):
                raise RuntimeError("the rig broke")

            with monkeypatch.context() as mp:
                mp.setattr(rb._Pose, "evaluate", broken)
                with pytest.raises(RuntimeError, match="the rig broke"):
                    next(steps)
        else:
            steps.close()
        assert rig_state(rig) == before, (how, at)
        assert data_counts(bpy) == counts and "cancelled" not in bpy.data.actions, (how, at)
        assert "KinectSynth_rigify_solve" not in bpy.data.scenes
        assert rig.animation_data.action.name == "Blocking"


def test_the_panels_bake_solves_a_rigify_rig_a_slice_per_tick(bpy, rig):
    """The panel's Bake onto a Rigify rig (invoke: a window): after the worker, the controls are solved on the main
    thread a slice per timer tick (about 40 ms each), the status bar saying how far; other events are held off
    meanwhile (no edits to the rig under the solve), the keys are the one-call bake's.  Esc, Blender ending the
    operator, the panel's Cancel button or the add-on disabled mid-solve: nothing keyed, the rig as it was, no copy
    left behind."""
    import time

    import kinect_synth_addon
    from kinect_synth_addon.blender import operators
    from modal_ops import ModalStandIn, StatusContext, event

    kinect_synth_addon.register()
    try:
        s = bpy.context.scene.kinect_synth
        s.target = rig
        s.source_path, s.clip_mode = str(require_data(*CMU_WALK)), "clip"
        s.frame_start, s.frame_end, s.action_name = 1, 48, "panel"
        s.use_frame_end = True  # End Frame on: up to End only
        job = operators.BAKE_JOB
        timer = event("TIMER")

        def start():
            ctx, op = StatusContext(bpy), ModalStandIn(operators.KSYNTH_OT_bake, bpy)
            op._req = operators.bake_request(ctx)
            req = op._req
            job.start(lambda cb, cancelled: operators.bake_motion(req, progress=cb, cancel=cancelled))
            return ctx, op

        def tick(op, ctx, ev=timer):
            result = operators.KSYNTH_OT_bake.modal(op, ctx, ev)
            if job.running:
                time.sleep(0.01)
            return result

        ctx, op = start()
        result, keying, solving = {"PASS_THROUGH"}, 0, set()
        while result in ({"PASS_THROUGH"}, {"RUNNING_MODAL"}):
            if job.finishing is not None:
                keying += 1
                assert job.busy and not bpy.ops.ksynth.bake.poll() and bpy.ops.ksynth.cancel_bake.poll()
                progress = job.progress
                assert tick(op, ctx, event("LEFTMOUSE")) == {"RUNNING_MODAL"}  # held off, nothing done
                assert job.progress == progress
            result = tick(op, ctx)
            if job.finishing is not None and ctx.status[-1] and "solving the Rigify controls" in ctx.status[-1]:
                solving.add(ctx.status[-1])
        assert result == {"FINISHED"}, op.reports
        assert op.reports[-1][0] == {"INFO"} and "baked 'panel'" in op.reports[-1][1]
        print(f"panel bake onto Rigify: {keying} ticks keying, e.g. {sorted(solving)[:2]}")
        assert keying > 2 and len(solving) > 1, (keying, solving)
        assert all(t.startswith("Kinect Synth bake: ") and t.endswith("/48 (Esc cancels)") for t in solving)
        assert ctx.status[-1] is None and op._timer is None and not job.busy
        panel = bpy.data.actions["panel"]
        assert rig.animation_data.action == panel and panel["kinect_synth_rigify_controls"]
        one_call = operators.bake_finish(dict(op._req, action_name="one_call"), job.result)[0].action
        _assert_same_keys(_keys(panel, rig), _keys(one_call, rig))

        pose_by_hand(rig)
        bpy.context.view_layer.update()
        before, counts = rig_state(rig), data_counts(bpy)
        s.action_name = "cancelled"
        for how in ("esc", "blender", "button", "shutdown"):
            ctx, op = start()
            while not (job.finishing is not None and job.message.startswith("solving the Rigify controls")
                       and not job.message.startswith("solving the Rigify controls 0/")):
                assert tick(op, ctx) in ({"PASS_THROUGH"}, {"RUNNING_MODAL"}), op.reports
            assert "KinectSynth_rigify_solve" in bpy.data.scenes and rig_state(rig) != before
            if how == "esc":
                assert tick(op, ctx, event("ESC")) == {"CANCELLED"}
                assert op.reports[-1][0] == {"WARNING"} and "nothing keyed" in op.reports[-1][1], op.reports
            elif how == "blender":  # a file being loaded, the window closing
                operators.KSYNTH_OT_bake.cancel(op, ctx)
            elif how == "button":
                assert bpy.ops.ksynth.cancel_bake() == {"FINISHED"}
                assert tick(op, ctx) == {"CANCELLED"}
            else:  # the add-on disabled mid-solve (Blender drops the operator, whose timer goes with it)
                assert operators.shutdown() == []
                bpy.context.window_manager.event_timer_remove(op._timer)
                op._timer = None
                ctx.status.append(None)
            assert op._timer is None and not job.busy and ctx.status[-1] is None, how
            assert rig_state(rig) == before, how
            assert data_counts(bpy) == counts and "cancelled" not in bpy.data.actions, how
            assert "KinectSynth_rigify_solve" not in bpy.data.scenes, how
            assert bpy.ops.ksynth.bake.poll()
    finally:
        operators.shutdown()
        kinect_synth_addon.unregister()


def test_a_rigify_rig_in_edit_mode_is_baked_as_in_object_mode(bpy, rig):
    """In Edit Mode an armature's pose is not evaluated: the controls' solve must not run on it so (its body
    landed metres off); the bake leaves Edit Mode for the solve and goes back into it, with the same keys as
    in Object Mode."""
    from kinect_synth_addon.blender.retarget_bake import bake_take

    m = load_motion(require_data(*CMU_WALK)).resampled(30.0).slice(0, 12)
    want = bake_take(rig, m, "object_mode")[0]
    bpy.context.view_layer.objects.active = rig
    bpy.ops.object.mode_set(mode="EDIT")
    got = bake_take(rig, m, "edit_mode")[0]
    assert rig.mode == "EDIT"
    _assert_same_keys(_keys(got.action, rig), _keys(want.action, rig))


def test_rigify_controls_are_keyed_in_their_own_rotation_mode(bpy, rig):
    """Rigify's shoulder controls are Euler (YXZ): their keys go on rotation_euler and their mode stays, so the
    rig's other Actions still play on them (the bake left them in quaternions); the deforming bones land where
    they do when the shoulders are quaternion controls."""
    from kinect_synth_addon.blender.bake import action_fcurves
    from kinect_synth_addon.blender.retarget_bake import bake_rigify_controls

    pb = rig.pose.bones
    assert pb["shoulder.L"].rotation_mode == "YXZ"
    m = load_motion(require_data(*CMU_WALK)).resampled(30.0).slice(0, 12)
    res = bake_rigify_controls(rig, m, "euler")
    assert pb["shoulder.L"].rotation_mode == pb["shoulder.R"].rotation_mode == "YXZ"
    paths = {fc.data_path for fc in action_fcurves(res.action, rig)}
    assert 'pose.bones["shoulder.L"].rotation_euler' in paths
    assert 'pose.bones["shoulder.L"].rotation_quaternion' not in paths
    names, heads, _ = bone_ends(bpy, rig, [1, 6, 12])
    for side in "LR":
        pb[f"shoulder.{side}"].rotation_mode = "QUATERNION"
    bake_rigify_controls(rig, m, "quaternion")
    np.testing.assert_allclose(bone_ends(bpy, rig, [1, 6, 12])[1], heads, atol=1e-5)


@pytest.mark.parametrize("how", ["disabled", "collection_disabled", "collection_excluded", "rest_position"])
def test_a_hidden_rigify_rig_is_solved_as_a_visible_one(bpy, rig, how):
    """A rig disabled in viewports, or in a collection disabled or excluded in the view layer, is not evaluated:
    its solve read a pose that did not follow the controls (the toes turned about, solved on the real rig at three
    times the cost); in Rest Position its pose is not evaluated (the keys metres off). It is shown, in its pose, for
    the solve: the same keys as on the visible rig, and hidden (in Rest Position) again after."""
    from kinect_synth_addon.blender.retarget_bake import bake_rigify_controls

    m = load_motion(require_data(*CMU_WALK)).resampled(30.0).slice(0, 12)
    want = bake_rigify_controls(rig, m, "visible")
    col = bpy.data.collections.new("characters")
    bpy.context.scene.collection.children.link(col)
    for c in list(rig.users_collection):
        c.objects.unlink(rig)
    col.objects.link(rig)
    if how == "disabled":
        rig.hide_viewport = True
    elif how == "collection_disabled":
        col.hide_viewport = True
    elif how == "collection_excluded":
        bpy.context.view_layer.layer_collection.children[col.name].exclude = True
    else:
        rig.data.pose_position = "REST"
    report = {}
    got = bake_rigify_controls(rig, m, "hidden", report=report)
    assert report["solved_on"] == "proxy" and report["proxy_mismatch"] < 1e-5, report
    _assert_same_keys(_keys(got.action, rig), _keys(want.action, rig))
    assert list(rig.users_collection) == [col] and rig.hide_viewport == (how == "disabled")
    assert rig.data.pose_position == ("REST" if how == "rest_position" else "POSE")


def test_a_take_pushed_down_to_the_nla_does_not_change_the_next_rigify_bake(bpy, rig):
    """A take pushed down into an NLA track (unmuted, as to sequence takes) animates the controls while the next
    take is solved: the fingers' closed form read the strip's pose as the rig's rest (the fingers 6 cm off). The
    solve turns the NLA off meanwhile: the keys are those of a bake on a rig without it, and the NLA is on after."""
    from kinect_synth_addon.blender.retarget_bake import bake_rigify_controls

    walk = load_motion(require_data(*CMU_WALK)).resampled(30.0).slice(0, 12)
    other = load_motion(require_data(*CMU_WALK)).resampled(30.0).slice(40, 52)
    want = _keys(bake_rigify_controls(rig, walk, "alone").action, rig)
    first = bake_rigify_controls(rig, other, "first")
    ad = rig.animation_data
    ad.nla_tracks.new().strips.new("first", 1, first.action)  # pushed down
    ad.action = None
    got = bake_rigify_controls(rig, walk, "second")
    _assert_same_keys(_keys(got.action, rig), want)
    assert ad.use_nla and ad.action == got.action


def test_a_control_scaled_or_moved_by_hand_is_keyed_at_rest(bpy, rig):
    """The solve takes each control at unit scale and its own location: an FK control scaled (or moved) by hand
    kept that on the take (the arm 16 cm off). It is keyed at rest: the deforming bones are where they are on a
    rig nobody touched."""
    from kinect_synth_addon.blender.retarget_bake import bake_rigify_controls

    m = load_motion(require_data(*CMU_WALK)).resampled(30.0).slice(0, 12)
    bake_rigify_controls(rig, m, "untouched")
    names, want, _ = bone_ends(bpy, rig, [1, 6, 12])
    rig.pose.bones["upper_arm_fk.L"].scale = (1.3, 1.3, 1.3)
    rig.pose.bones["hand_fk.R"].location = (0.05, 0.0, 0.0)
    bake_rigify_controls(rig, m, "touched")
    np.testing.assert_allclose(bone_ends(bpy, rig, [1, 6, 12])[1], want, atol=1e-5)
