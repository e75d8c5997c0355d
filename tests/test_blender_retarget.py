"""Baking retargeted takes onto Rigify- and Mixamo-named armatures with the bpy module, incl. a linked override."""

import os

import numpy as np
import pytest

from conftest import require_data
from kinect_synth_addon.core.errors import KinectSynthError
from kinect_synth_addon.core.motion import load_motion
from kinect_synth_addon.core.naming import JOINT_INDEX
from kinect_synth_addon.core.retarget import detect_bone_map, retarget, target_fk
from test_retarget import MIXAMO_NAMES, RIGIFY_NAMES, mixamo_hand_rig, mixamo_rig, rigify_rig

BANDAI_KICK = ("mocap", "bandai", "dataset-1", "data", "dataset-1_kick_normal_001.bvh")
DAZ = ("mocap", "cmu-daz", "SheffieldML-GPmat-bvh", "11_01.bvh")
CMU_WALK = ("mocap", "cmu", "asfamc", "35_01.amc")  # with finger joints


@pytest.fixture
def scene(bpy):
    bpy.ops.wm.read_factory_settings(use_empty=True)
    return bpy.context.scene


def build_armature(bpy, skel, name):
    """A real armature with the skeleton's bones (heads, tails, and rolls as the skeleton's rest frames)."""
    arm = bpy.data.armatures.new(name)
    obj = bpy.data.objects.new(name, arm)
    bpy.context.scene.collection.objects.link(obj)
    bpy.context.view_layer.objects.active = obj
    bpy.ops.object.mode_set(mode="EDIT")
    ebs = []
    from mathutils import Matrix

    for i, n in enumerate(skel.names):
        eb = arm.edit_bones.new(n)
        eb.head = skel.heads[i].tolist()
        eb.tail = skel.tails[i].tolist()
        m = Matrix([list(r) for r in skel.rest[i]]).to_4x4()
        m.translation = skel.heads[i].tolist()
        eb.matrix = m
        eb.length = float(np.linalg.norm(skel.tails[i] - skel.heads[i]))
        ebs.append(eb)
    for i, p in enumerate(skel.parents):
        if p >= 0:
            ebs[i].parent = ebs[p]
    bpy.ops.object.mode_set(mode="OBJECT")
    return obj


def posed_heads(bpy, obj, names, frames):
    out = np.empty((len(frames), len(names), 3))
    for k, f in enumerate(frames):
        bpy.context.scene.frame_set(int(f))
        for i, n in enumerate(names):
            out[k, i] = tuple(obj.pose.bones[n].head)
    return out


@pytest.mark.parametrize("rig_name", ["rigify", "mixamo", "mixamo_hands"])
def test_bake_onto_named_rigs_matches_the_retarget(scene, bpy, rig_name):
    """The keys put the rig where the retarget does (on a Mixamo rig with four-fingered hands, index, ring and
    pinky copying the middle finger under a CMU take's fingers joint)."""
    from kinect_synth_addon.blender.retarget_bake import bake_retargeted, read_target

    skel = {"rigify": rigify_rig, "mixamo": mixamo_rig, "mixamo_hands": mixamo_hand_rig}[rig_name]()
    names = RIGIFY_NAMES if rig_name == "rigify" else MIXAMO_NAMES
    obj = build_armature(bpy, skel, rig_name.title() + "Rig")
    target = read_target(obj)
    assert set(target.names) == set(skel.names)
    m = load_motion(require_data(*(CMU_WALK if rig_name == "mixamo_hands" else BANDAI_KICK)))
    res = bake_retargeted(obj, m, bone_map="rigify" if rig_name == "rigify" else None)  # auto-detect for Mixamo
    assert res.action["kinect_synth_bone_map"] == rig_name.split("_")[0]
    assert res.frame_end - res.frame_start + 1 == len(m)
    # plain keys, nothing left behind
    assert all(len(pb.constraints) == 0 for pb in obj.pose.bones)
    ref = retarget(m, target, detect_bone_map(target.names)[0])  # the preset itself: its copies too
    expect = target_fk(target, ref)
    frames = np.linspace(0, len(m) - 1, 6).astype(int)
    got = posed_heads(bpy, obj, target.names, frames + res.frame_start)
    np.testing.assert_allclose(got, expect[frames], atol=2e-4)
    if rig_name == "mixamo_hands":  # the copies are in the keys: without them the index would stay with the hand
        rigid = target_fk(target, retarget(m, target, detect_bone_map(target.names)[1]))
        k = target.index["mixamorig:LeftHandIndex3"]
        assert np.linalg.norm(got[:, k] - rigid[frames, k], axis=1).min() > 2e-3
    # end effectors follow the take, scaled by the size ratio
    E = m.positions()
    for bone, joint in (("hand.L", "lwrist"), ("foot.R", "rfoot"), ("head", "head")):
        k = target.index[names[bone]]
        pt = (got[:, k] - got[:, target.index[names["hips"]]]) / ref.scale
        pe = E[frames, JOINT_INDEX[joint]] - E[frames, 0]
        assert np.linalg.norm(pt - pe, axis=1).max() < 0.15 * m.skeleton.height()


def _linked_from_library(bpy, lib, name):
    """The scene's object ``name`` saved as a library ``lib``, then linked into an empty scene (no override)."""
    bpy.ops.wm.save_as_mainfile(filepath=str(lib))
    bpy.ops.wm.read_factory_settings(use_empty=True)
    with bpy.data.libraries.load(str(lib), link=True) as (src, dst):
        dst.objects = [name]
    linked = dst.objects[0]
    bpy.context.scene.collection.objects.link(linked)
    return linked


def test_bake_onto_a_linked_character_with_library_override(scene, bpy, tmp_path):
    from kinect_synth_addon.blender.retarget_bake import bake_retargeted

    build_armature(bpy, rigify_rig(), "Hero")
    linked = _linked_from_library(bpy, tmp_path / "hero.blend", "Hero")
    m = load_motion(require_data(*DAZ)).slice(0, 120)
    with pytest.raises(KinectSynthError, match="library override"):
        bake_retargeted(linked, m)
    over = linked.override_create(remap_local_usages=True)
    assert over.override_library is not None and over.library is None
    res = bake_retargeted(over, m, frame_start=10)
    assert over.animation_data.action == res.action
    action_name = res.action.name
    bpy.context.scene.frame_set(70)
    head = np.array(over.pose.bones["DEF-spine.006"].head)
    rest = np.array(over.data.bones["DEF-spine.006"].head_local)
    assert np.linalg.norm(head - rest) > 0.05  # the character moves
    # the override and its keys survive a save and reload
    out = tmp_path / "shot.blend"
    bpy.ops.wm.save_as_mainfile(filepath=str(out))
    bpy.ops.wm.open_mainfile(filepath=str(out))
    o = bpy.data.objects["Hero"]
    assert o.override_library is not None and o.animation_data.action.name == action_name
    bpy.context.scene.frame_set(70)
    np.testing.assert_allclose(np.array(o.pose.bones["DEF-spine.006"].head), head, atol=1e-5)


def test_a_plain_linked_engine_rig_is_refused_by_bake_and_live(addon, tmp_path):
    """The sample rig linked from a library (no override) has the engine's bone names, so the bake would
    take the direct path: it must still be refused (its keys would be lost on save), as Live must."""
    from kinect_synth_addon.blender import live
    from kinect_synth_addon.blender.rig import build_rig

    bpy = addon
    build_rig(bpy.context, name="Puppet")
    linked = _linked_from_library(bpy, tmp_path / "puppet.blend", "Puppet")
    assert linked.library is not None and linked.override_library is None
    s = bpy.context.scene.kinect_synth
    s.target = linked
    s.source_path = str(require_data(*CMU_WALK))
    s.clip_mode, s.frame_end = "clip", 20
    s.use_frame_end = True  # End Frame on: up to End only
    n_actions = len(bpy.data.actions)
    with pytest.raises(RuntimeError, match=r"library override first \(Object > Library Override > Make\)"):
        bpy.ops.ksynth.bake()
    assert len(bpy.data.actions) == n_actions and linked.animation_data is None
    with pytest.raises(KinectSynthError, match="library override"):
        live.LiveSession(None, None, linked.name)


def test_unknown_armature_is_refused(scene, bpy):
    from kinect_synth_addon.blender.retarget_bake import bake_retargeted, plan_target
    from kinect_synth_addon.core.jointmap import JointMapError

    skel = mixamo_rig()
    skel.names = [f"Bone.{i:03d}" for i in range(len(skel.names))]
    obj = build_armature(bpy, skel, "Odd")
    m = load_motion(require_data(*BANDAI_KICK)).slice(0, 5)
    with pytest.raises(JointMapError, match="no bone map preset fits"):
        bake_retargeted(obj, m)
    with pytest.raises(JointMapError, match="no bone map preset fits"):
        plan_target(obj)  # what a batch checks before it solves any take
    named = build_armature(bpy, mixamo_rig(), "Named")
    plan = plan_target(named)
    assert plan.onto == "bones" and plan.bone_map.name == "mixamo" and plan.root_motion == "none"
    assert "bone map 'mixamo'" in plan.describe(named) and plan.mapping["mixamorig:Hips"] == "root"
    with pytest.raises(KinectSynthError, match="ground root motion on 'Named': bone map 'mixamo' names no root"):
        plan_target(named, root_motion="ground")  # a Mixamo skeleton has no ground-level root bone
    with pytest.raises(KinectSynthError, match="bake onto must be one of auto, bones, controls"):
        plan_target(named, onto="everywhere")
    with pytest.raises(KinectSynthError, match="works with the rigify bone map"):
        plan_target(named, "mixamo", onto="controls")


def test_batch_bake_onto_a_linked_rigify_character(scene, bpy, tmp_path):
    import subprocess
    import sys
    from pathlib import Path

    root = Path(__file__).resolve().parents[1]
    build_armature(bpy, rigify_rig(), "Hero")
    lib = tmp_path / "hero.blend"
    bpy.ops.wm.save_as_mainfile(filepath=str(lib))
    clip = require_data(*BANDAI_KICK)
    out = tmp_path / "shot.blend"
    env = dict(os.environ, HOME=str(tmp_path))
    r = subprocess.run([sys.executable, str(root / "scripts" / "batch_bake.py"), "--input", str(clip), "--output",
                        str(out), "--mode", "clip", "--target-rig", str(lib), "--target-object", "Hero",
                        "--bone-map", "rigify"], capture_output=True, text=True, timeout=300, env=env, cwd=root)
    assert r.returncode == 0, r.stdout + r.stderr
    assert "target: 'Hero': bone map 'rigify', " in r.stdout and "root motion none" in r.stdout
    # a bone map that does not fit the character fails before the database is loaded or any take solved
    bad = tmp_path / "bad.blend"
    r2 = subprocess.run([sys.executable, str(root / "scripts" / "batch_bake.py"), "--input", str(clip), "--output",
                         str(bad), "--target-rig", str(lib), "--target-object", "Hero", "--bone-map", "mixamo"],
                        capture_output=True, text=True, timeout=300, env=env, cwd=root)
    assert r2.returncode == 1, r2.stdout + r2.stderr
    assert "batch_bake: error: bone map 'mixamo' finds no bone for the engine root on 'Hero'" in r2.stdout
    assert "database" not in r2.stdout and not bad.exists()
    # nor over the character's own file, which the output links it from (Blender would refuse the save
    # at the end, every take solved for nothing)
    r3 = subprocess.run([sys.executable, str(root / "scripts" / "batch_bake.py"), "--input", str(clip), "--output",
                         str(lib), "--mode", "clip", "--target-rig", str(lib), "--bone-map", "rigify"],
                        capture_output=True, text=True, timeout=300, env=env, cwd=root)
    assert r3.returncode == 1, r3.stdout + r3.stderr
    assert f"batch_bake: error: --output {lib} is the --target-rig file" in r3.stdout and "[1/1]" not in r3.stdout
    bpy.ops.wm.open_mainfile(filepath=str(out))
    o = bpy.data.objects["Hero"]
    assert o.override_library is not None
    act = o.animation_data.action
    assert act["kinect_synth_bone_map"] == "rigify"
    from kinect_synth_addon.blender.bake import action_fcurves

    paths = {fc.data_path for fc in action_fcurves(act, o)}
    assert 'pose.bones["DEF-thigh.L"].rotation_quaternion' in paths
    assert 'pose.bones["DEF-spine"].location' in paths


def test_bake_operator_retargets_and_locks_feet(addon, tmp_path):
    """The Bake panel's path: a mocap clip baked onto a Mixamo-named character through the
    detected bone map, with a foot-locked take beside the raw one."""
    bpy = addon
    obj = build_armature(bpy, mixamo_rig(), "MixamoRig")
    s = bpy.context.scene.kinect_synth
    s.target = obj
    s.source_path = str(require_data("mocap", "cmu", "asfamc", "35_01.amc"))
    s.clip_mode = "clip"
    s.bone_map = "AUTO"
    s.foot_lock = True
    s.action_name = "walk"
    assert bpy.ops.ksynth.bake() == {"FINISHED"}
    raw, locked = bpy.data.actions["walk"], bpy.data.actions["walk_footlock"]
    assert raw["kinect_synth_bone_map"] == "mixamo" and locked.use_fake_user and raw.use_fake_user
    assert obj.animation_data.action == locked  # the cleaned take is the one on the character
    assert all(len(pb.constraints) == 0 for pb in obj.pose.bones)
    # a rig with the engine's joint names bakes directly; asking ENGINE of a Mixamo rig is refused
    s.bone_map = "ENGINE"
    with pytest.raises(RuntimeError, match="engine's joint names"):  # reported as an error, not a traceback
        bpy.ops.ksynth.bake()
    # a bone map that does not fit stops the bake before any work: here the database would fail to load
    # (no such folder), yet the error is the bone map's, and no Action is made
    s.clip_mode, s.bone_map, s.db_sources = "synth", "unreal", str(tmp_path / "no-such-library")
    n_actions = len(bpy.data.actions)
    with pytest.raises(RuntimeError, match="bone map 'unreal' finds no bone for the engine root on 'MixamoRig'"):
        bpy.ops.ksynth.bake()
    assert len(bpy.data.actions) == n_actions


def test_unreal_root_motion_in_blender(scene, bpy, tmp_path):
    """Ground root motion on a UE-mannequin rig: same evaluated world poses as without it; the root bone
    only slides in the ground plane and turns about Z; the pelvis is keyed relative to it."""
    from mathutils import Matrix

    from kinect_synth_addon.blender.retarget_bake import bake_retargeted
    from test_retarget import unreal_rig

    skel = unreal_rig(root_roll=0.7)
    obj = build_armature(bpy, skel, "Mannequin")
    obj.matrix_world = Matrix.Translation((1.0, -2.0, 0.0)) @ Matrix.Rotation(0.5, 4, "Z")  # placed in the scene
    m = load_motion(require_data(*BANDAI_KICK))
    on = bake_retargeted(obj, m, "kick_rm")  # auto: the Unreal preset's ground root motion
    assert on.action["kinect_synth_root_motion"] == "ground:root"
    off = bake_retargeted(obj, m, "kick", root_motion="none")
    assert off.action["kinect_synth_root_motion"] == "none"
    from kinect_synth_addon.blender.bake import action_fcurves

    assert 'pose.bones["root"].location' in {fc.data_path for fc in action_fcurves(on.action, obj)}
    # without root motion the root is keyed at rest (it stays put whatever was on it before)
    rest_keys = {fc.data_path: fc for fc in action_fcurves(off.action, obj) if fc.data_path.startswith('pose.bones["root"]')}
    assert set(rest_keys) == {'pose.bones["root"].location', 'pose.bones["root"].rotation_quaternion'}
    effectors = ["hand_l", "hand_r", "foot_l", "foot_r", "head", "pelvis", "ball_l"]
    frames = np.arange(0, len(m), 3)

    def sample(action):
        obj.animation_data.action = action
        out = np.empty((len(frames), len(effectors), 3))
        root = []
        for k, f in enumerate(frames):
            scene.frame_set(int(f) + 1)
            for i, n in enumerate(effectors):
                out[k, i] = tuple(obj.matrix_world @ obj.pose.bones[n].head)
            pb, b = obj.pose.bones["root"], obj.data.bones["root"]
            root.append((np.array(pb.matrix), np.array(b.matrix_local)))
        return out, root

    w_on, root_on = sample(on.action)
    w_off, root_off = sample(off.action)
    np.testing.assert_allclose(w_on, w_off, atol=1e-4)  # world positions unchanged (0.1 mm)
    travel = 0.0
    for (M, R), (M0, R0) in zip(root_on, root_off):
        np.testing.assert_allclose(M0, R0, atol=1e-6)  # without root motion the root stays put
        D = M @ np.linalg.inv(R)  # the root's motion in armature space
        assert abs(D[2, 3]) < 1e-6  # translation in the ground plane
        np.testing.assert_allclose(D[:3, 2], [0, 0, 1], atol=1e-6)  # rotation about Z only
        travel = max(travel, np.linalg.norm(D[:2, 3] - (root_on[0][0] @ np.linalg.inv(root_on[0][1]))[:2, 3]))
    assert travel > 0.05
    # the pelvis sits straight above the root: its location key has no ground-plane part in the root's frame
    scene.frame_set(40)
    obj.animation_data.action = on.action
    scene.frame_set(41)
    pel = obj.pose.bones["pelvis"]
    rootm = np.array(obj.pose.bones["root"].matrix)
    rel = np.linalg.inv(rootm) @ np.array(pel.matrix)
    rest_rel = np.linalg.inv(np.array(obj.data.bones["root"].matrix_local)) @ np.array(
        obj.data.bones["pelvis"].matrix_local)
    moved = rootm[:3, :3] @ (rel[:3, 3] - rest_rel[:3, 3])  # the pelvis' own offset, in armature axes
    np.testing.assert_allclose(moved[:2], 0.0, atol=1e-6)
    assert abs(moved[2]) < 0.5
    # keys are continuous: no quaternion sign flips on the root or the pelvis
    for bone in ("root", "pelvis"):
        fcs = sorted((fc for fc in action_fcurves(on.action, obj)
                      if fc.data_path == f'pose.bones["{bone}"].rotation_quaternion'), key=lambda fc: fc.array_index)
        q = np.array([[fc.evaluate(f + 1) for fc in fcs] for f in range(len(m))])
        assert np.einsum("ti,ti->t", q[1:], q[:-1]).min() > 0.9


def test_bake_onto_a_tilted_armature_object_stands_upright(scene, bpy):
    """A Mixamo character as Blender's FBX importer leaves it: its armature data Y-up in centimetres, the object
    turned 90 degrees about X and scaled 0.01 (or the data Y-up under a turned parent). The baked take stands
    and walks in the world exactly as on the same character built upright (it lay on its back, walking up)."""
    from mathutils import Matrix

    from kinect_synth_addon.blender.retarget_bake import bake_retargeted
    from kinect_synth_addon.core.retarget import TargetSkeleton

    m = load_motion(require_data(*BANDAI_KICK)).slice(0, 60)
    skel = mixamo_rig()
    Rx = np.array(Matrix.Rotation(np.pi / 2, 3, "X"))

    def y_up(k):  # the same character with its data turned to Y up, k file units per metre
        return TargetSkeleton(skel.names, skel.parents, skel.heads @ Rx * k, skel.tails @ Rx * k, Rx.T @ skel.rest)

    upright = build_armature(bpy, skel, "Upright")
    fbx = build_armature(bpy, y_up(100.0), "FromFBX")
    fbx.matrix_world = Matrix.Rotation(np.pi / 2, 4, "X") @ Matrix.Diagonal((0.01, 0.01, 0.01, 1.0))
    parent = bpy.data.objects.new("Turned", None)
    scene.collection.objects.link(parent)
    parent.matrix_world = Matrix.Rotation(np.pi / 2, 4, "X")
    child = build_armature(bpy, y_up(1.0), "UnderTurned")
    child.parent = parent
    bpy.context.view_layer.update()
    for obj in (upright, fbx, child):
        res = bake_retargeted(obj, m)
        assert res.action["kinect_synth_bone_map"] == "mixamo"
    names = list(MIXAMO_NAMES.values())

    def world(obj, f):
        scene.frame_set(f)
        return np.array([tuple(obj.matrix_world @ obj.pose.bones[n].head) for n in names])

    head = names.index(MIXAMO_NAMES["head"])
    for f in (1, 30, 60):
        ref = world(upright, f)
        assert ref[head, 2] > 1.3  # standing
        for obj in (fbx, child):
            np.testing.assert_allclose(world(obj, f), ref, atol=1e-4, err_msg=f"{obj.name} frame {f}")


CMU_BVH_WALK = ("mocap", "cmu", "bvh", "02_01.bvh")


def import_cmu_bvh(bpy, scale):
    """A CMU BVH through Blender's own importer: an armature with the CMU BVH names and the file's animation."""
    bpy.ops.import_anim.bvh(filepath=str(require_data(*CMU_BVH_WALK)), global_scale=scale)
    return next(o for o in bpy.context.scene.objects if o.type == "ARMATURE")


def world_heads(bpy, obj, names, frames):
    out = []
    for f in frames:
        bpy.context.scene.frame_set(f)
        out.append([tuple(obj.matrix_world @ obj.pose.bones[n].head) for n in names])
    return np.array(out)


def test_bake_onto_a_cmu_bvh_import_keys_its_bones_directly(scene, bpy):
    """An armature from Blender's BVH importer on a CMU file has the CMU BVH names, which Live poses directly:
    Bake (Auto or Kinect Synth Rig) keys its bones directly too (it was refused: "no bone map preset fits this
    armature", "does not have the engine's joint names"), and the take lands where the importer's own
    animation of the same file has it (within the hip joints' fold, 2.5 cm)."""
    from kinect_synth_addon.blender.bake import action_fcurves
    from kinect_synth_addon.blender.retarget_bake import bake_take, take_target
    from kinect_synth_addon.core.bvh import UNIT_SCALES

    obj = import_cmu_bvh(bpy, UNIT_SCALES["cmu"])  # in metres
    names = ["Hips", "Head", "LeftHand", "RightHand", "LeftFoot", "RightToeBase"]
    frames = [1, 100, 300]
    imported = world_heads(bpy, obj, names, frames)
    obj.animation_data.action = None
    for pb in obj.pose.bones:
        pb.matrix_basis.identity()
    m = load_motion(require_data(*CMU_BVH_WALK))
    for bone_map in ("AUTO", "ENGINE"):
        assert take_target(obj, bone_map) is None  # keyed directly, no retarget
        res = bake_take(obj, m, "walk_" + bone_map, bone_map=bone_map, fps=m.fps)[0]
        # the 29 joints' rotations (in the importer's Euler modes) and the root's location; the hip joints
        # (LHipJoint, RHipJoint: bones the engine folds) keyed at rest in their own rotation mode
        assert obj.animation_data.action == res.action and res.n_curves == 29 * 3 + 3 + 2 * 6
        paths = {fc.data_path for fc in action_fcurves(res.action, obj)}
        assert {'pose.bones["LHipJoint"].rotation_euler', 'pose.bones["RHipJoint"].location'} <= paths
        got = world_heads(bpy, obj, names, frames)
        assert np.linalg.norm(got - imported, axis=-1).max() < 0.025


def test_batch_onto_a_cmu_bvh_import_keys_its_bones_directly(scene, bpy, tmp_path):
    """The batch's --target-rig on a Blender BVH import of a CMU file (CMU BVH names, linked as a library
    override) with the default bone map keys its bones directly, as the panel's Bake does: it was refused, "no
    bone map preset fits this armature". The take lands where the importer's own animation has it."""
    import subprocess
    import sys
    from pathlib import Path

    from kinect_synth_addon.blender.bake import action_fcurves
    from kinect_synth_addon.core.bvh import UNIT_SCALES

    root = Path(__file__).resolve().parents[1]
    obj = import_cmu_bvh(bpy, UNIT_SCALES["cmu"])
    name, names, frames = obj.name, ["Hips", "Head", "LeftHand", "RightHand", "LeftFoot", "RightToeBase"], [1, 100]
    imported = world_heads(bpy, obj, names, frames)
    obj.animation_data.action = None
    lib = tmp_path / "walker.blend"
    bpy.ops.wm.save_as_mainfile(filepath=str(lib))
    out = tmp_path / "shot.blend"
    r = subprocess.run([sys.executable, str(root / "scripts" / "batch_bake.py"), "--input",
                        str(require_data(*CMU_BVH_WALK)), "--output", str(out), "--mode", "clip", "--target-rig",
                        str(lib), "--target-object", name, "--fps", "120"],
                       capture_output=True, text=True, timeout=300, env=dict(os.environ, HOME=str(tmp_path)),
                       cwd=root)
    assert r.returncode == 0, r.stdout + r.stderr
    assert f"target: {name!r}: the engine's joint names (or CMU BVH names), keyed directly" in r.stdout
    bpy.ops.wm.open_mainfile(filepath=str(out))
    o = bpy.data.objects[name]
    assert o.override_library is not None
    paths = {fc.data_path for fc in action_fcurves(o.animation_data.action, o)}
    assert 'pose.bones["LeftArm"].rotation_euler' in paths and 'pose.bones["Hips"].location' in paths
    assert np.linalg.norm(world_heads(bpy, o, names, frames) - imported, axis=-1).max() < 0.025


def test_a_bake_keys_each_bone_in_its_own_rotation_mode(scene, bpy):
    """Blender's BVH importer gives each bone an Euler mode (ZYX for CMU): the bake keys the channel the bone uses
    and leaves its mode as it was, so the importer's own Action still plays when put back (the bake set the modes
    to quaternions: the importer's Euler keys were ignored, its pose 62 cm off). Euler, axis-angle and quaternion
    bones give the same pose."""
    from kinect_synth_addon.blender.bake import action_fcurves
    from kinect_synth_addon.blender.retarget_bake import bake_take
    from kinect_synth_addon.core.bvh import UNIT_SCALES

    obj = import_cmu_bvh(bpy, UNIT_SCALES["cmu"])
    names = ["Hips", "Head", "LeftHand", "RightHand", "LeftFoot", "RightToeBase"]
    frames = [1, 100, 300]
    imported_action, imported = obj.animation_data.action, world_heads(bpy, obj, names, frames)
    modes = {pb.name: pb.rotation_mode for pb in obj.pose.bones}
    assert modes["LeftArm"] == "ZYX"
    m = load_motion(require_data(*CMU_BVH_WALK)).slice(0, 301)
    res = bake_take(obj, m, "walk", fps=m.fps)[0]
    assert {pb.name: pb.rotation_mode for pb in obj.pose.bones} == modes
    paths = {fc.data_path for fc in action_fcurves(res.action, obj)}
    assert 'pose.bones["LeftArm"].rotation_euler' in paths and not any("quaternion" in p for p in paths)
    euler = world_heads(bpy, obj, names, frames)

    other = obj.copy()  # the same armature with quaternion bones, one of them axis-angle
    other.animation_data_clear()
    scene.collection.objects.link(other)
    for pb in other.pose.bones:
        pb.rotation_mode = "AXIS_ANGLE" if pb.name == "LeftForeArm" else "QUATERNION"
    bake_take(other, m, "walk_q", fps=m.fps)
    assert other.pose.bones["LeftForeArm"].rotation_mode == "AXIS_ANGLE"
    np.testing.assert_allclose(world_heads(bpy, other, names, frames), euler, atol=1e-4)

    obj.animation_data.action = imported_action  # the importer's Action plays as it did before the bake
    if bpy.app.version >= (4, 4, 0):
        obj.animation_data.action_slot = imported_action.slots[0]
    np.testing.assert_allclose(world_heads(bpy, obj, names, frames), imported, atol=1e-5)


def test_bake_onto_a_cmu_bvh_imported_in_its_own_units(scene, bpy):
    """Blender's BVH importer keeps a file's units by default (scale 1: CMU units, 5.64 cm): the take's root path
    and height go on in those units, so the character walks and stands where the importer's animation has it
    (it sank into the floor, walking a 17th of the way)."""
    from kinect_synth_addon.blender.retarget_bake import bake_take
    from kinect_synth_addon.core.bvh import UNIT_SCALES

    obj = import_cmu_bvh(bpy, 1.0)
    names = ["Hips", "Head", "LeftHand", "LeftFoot", "RightToeBase"]
    frames = [1, 100, 300]
    imported = world_heads(bpy, obj, names, frames)
    m = load_motion(require_data(*CMU_BVH_WALK))
    bake_take(obj, m, "walk", fps=m.fps)
    got = world_heads(bpy, obj, names, frames)
    assert np.linalg.norm(got - imported, axis=-1).max() < 0.025 / UNIT_SCALES["cmu"]  # 2.5 cm, in CMU units


def test_bones_the_bake_does_not_move_are_keyed_at_rest(scene, bpy):
    """A bone above the ones a bake keys holds whatever pose it was left in unless it is keyed: the CMU BVH's hip
    joints in the importer's animation at the scene's frame (the legs were 6-12 cm off), a bone above a
    Mixamo character's hips that was posed. They are keyed at rest, so the take is the same whatever came
    before."""
    from mathutils import Matrix

    from kinect_synth_addon.blender.retarget_bake import bake_retargeted, bake_take, read_target
    from kinect_synth_addon.core.bvh import UNIT_SCALES
    from kinect_synth_addon.core.retarget import TargetSkeleton

    obj = import_cmu_bvh(bpy, UNIT_SCALES["cmu"])
    names = ["Hips", "LeftUpLeg", "LeftFoot", "RightFoot", "RightToeBase"]
    frames = [1, 100, 300]
    imported = world_heads(bpy, obj, names, frames)
    scene.frame_set(300)  # the importer's Action still on: its pose at frame 300 is what is left on unkeyed bones
    m = load_motion(require_data(*CMU_BVH_WALK))
    bake_take(obj, m, "walk", fps=m.fps)
    assert np.linalg.norm(world_heads(bpy, obj, names, frames) - imported, axis=-1).max() < 0.025

    skel = mixamo_rig()  # under a bone of its own ("Root", not mapped), posed 40 degrees before the bake
    with_root = TargetSkeleton(["Root"] + skel.names, [-1] + [p + 1 for p in skel.parents],
                               np.vstack([[0.0, 0.0, 0.0], skel.heads]), np.vstack([[0.0, 0.0, 0.2], skel.tails]),
                               np.concatenate([np.eye(3)[None], skel.rest]), name="rooted")
    rig = build_armature(bpy, with_root, "Rooted")
    rig.pose.bones["Root"].rotation_mode = "XYZ"
    rig.pose.bones["Root"].matrix_basis = Matrix.Rotation(0.7, 4, "Z") @ Matrix.Translation((0.3, 0.0, 0.1))
    walk = load_motion(require_data(*BANDAI_KICK)).slice(0, 60)
    bake_retargeted(rig, walk)
    target = read_target(rig)
    expect = target_fk(target, retarget(walk, target, detect_bone_map(target.names)[0]))
    got = posed_heads(bpy, rig, target.names, [1, 30, 60])
    np.testing.assert_allclose(got, expect[[0, 29, 59]], atol=2e-4)


def test_a_bone_map_file_that_misses_a_main_joint_is_refused(scene, bpy, tmp_path):
    """A user's bone map (the Mixamo preset copied) with one bone name misspelt: the thighs found no bone and the
    legs followed the hips, rigid, with no word; now the plan names the file, the joints and the names it
    looked for. The same file spelt right bakes."""
    import map_files
    from kinect_synth_addon.blender.retarget_bake import plan_target

    obj = build_armature(bpy, mixamo_rig(), "Hero")
    d = map_files.preset_json("mixamo", "target")
    good = map_files.write_map(tmp_path, d, "hero.json")
    assert plan_target(obj, str(good)).mapping["mixamorig:LeftUpLeg"] == "lfemur"
    d["bones"]["LeftUppLeg"] = d["bones"].pop("LeftUpLeg")
    bad = map_files.write_map(tmp_path, d, "hero_typo.json")
    with pytest.raises(KinectSynthError) as e:
        plan_target(obj, str(bad))
    assert str(e.value).startswith(f"bone map 'mixamo' ({bad}) finds no bone on 'Hero' for lfemur ('LeftUppLeg'); "
                                   f"rfemur ('RightUppLeg'); the main joints root, "), str(e.value)


def test_bake_panel_takes_a_bone_map_file(addon, tmp_path):
    """A character no preset fits (its bones "hero_Hips", ...): Auto says so, and the panel's Bone Map File bakes
    it through the user's own bone map (the panel had no way to give one: only the batch and Python did)."""
    import map_files
    from kinect_synth_addon.core.retarget import TargetSkeleton

    bpy = addon
    skel = mixamo_rig()
    hero = TargetSkeleton([n.replace("mixamorig:", "hero_") for n in skel.names], skel.parents, skel.heads,
                          skel.tails, skel.rest)
    obj = build_armature(bpy, hero, "Hero")
    s = bpy.context.scene.kinect_synth
    s.target, s.source_path, s.clip_mode, s.frame_end = obj, str(require_data(*BANDAI_KICK)), "clip", 30
    s.use_frame_end = True  # End Frame on: up to End only
    with pytest.raises(RuntimeError, match="no bone map preset fits this armature"):
        bpy.ops.ksynth.bake()
    s.bone_map = "FILE"
    with pytest.raises(RuntimeError, match="pick your bone map's JSON file in Bone Map File"):
        bpy.ops.ksynth.bake()
    d = map_files.preset_json("mixamo", "target")
    d.update(name="hero", prefixes=["hero_"])
    s.bone_map_file = str(map_files.write_map(tmp_path, d, "hero.json"))
    s.action_name = "kick"
    assert bpy.ops.ksynth.bake() == {"FINISHED"}
    act = obj.animation_data.action
    assert act.name == "kick" and act["kinect_synth_bone_map"] == "hero"


def test_world_space_on_a_character_says_it_is_not_used(addon, capfd):
    """World Space places the Kinect Synth rig's take; a character's path is its Root Motion's, so the
    report says the setting was not used there (it was ignored in silence), and the keys are the same."""
    from kinect_synth_addon.blender.bake import action_fcurves

    bpy = addon
    obj = build_armature(bpy, mixamo_rig(), "MixamoRig")
    s = bpy.context.scene.kinect_synth
    s.target, s.source_path, s.clip_mode, s.frame_end = obj, str(require_data(*BANDAI_KICK)), "clip", 10
    s.use_frame_end = True  # End Frame on: up to End only
    keys = {}
    for world in (False, True):
        s.world_space, s.action_name = world, f"kick_{world}"
        capfd.readouterr()
        assert bpy.ops.ksynth.bake() == {"FINISHED"}
        out = capfd.readouterr()
        said = "World Space is for the Kinect Synth rig: on 'MixamoRig' the take follows the armature object"
        assert (said in out.out + out.err) == world
        keys[world] = sorted((fc.data_path, fc.array_index, tuple(k.co[1] for k in fc.keyframe_points))
                             for fc in action_fcurves(obj.animation_data.action, obj))
    assert keys[True] == keys[False]


def test_foot_lock_pins_the_characters_own_feet(scene, bpy):
    """Foot Lock onto a Mixamo character: its baked ankles stay put during the plants (the take was locked on
    the engine's legs, and the character's, of other proportions, slid 3-4 cm/s); the raw take is kept beside
    the locked one."""
    from kinect_synth_addon.blender.retarget_bake import bake_take, read_target
    from kinect_synth_addon.core.retarget import foot_lock_on, load_bone_map

    obj = build_armature(bpy, mixamo_rig(), "MixamoRig")
    m = load_motion(require_data(*CMU_WALK)).resampled(30.0)
    raw, locked = bake_take(obj, m, "walk", foot_lock=True)
    assert raw.action.name == "walk" and raw.action.use_fake_user and obj.animation_data.action == locked.action
    plants = foot_lock_on(m, read_target(obj), load_bone_map("mixamo"))[1].plants
    feet = ["mixamorig:LeftFoot", "mixamorig:RightFoot"]
    frames = np.arange(len(m))
    P = posed_heads(bpy, obj, feet, frames + locked.frame_start)
    for k, side in enumerate(("left", "right")):
        inner = plants[side][1:] & plants[side][:-1]
        speed = np.linalg.norm(np.diff(P[:, k, :2], axis=0), axis=1)[inner] * m.fps
        assert inner.sum() > 10 and speed.mean() < 0.005, (side, speed.mean())
