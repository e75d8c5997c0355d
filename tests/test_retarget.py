"""Retargeting engine takes onto other armatures: Bandai round trip, Rigify and Mixamo rigs, detection."""

import json
import re

import numpy as np
import pytest

import map_files
from conftest import require_data
from map_files import preset_json, preset_with, set_field
from kinect_synth_addon.core.bvh import parse_bvh
from kinect_synth_addon.core.errors import KinectSynthError
from kinect_synth_addon.core.jointmap import JointMapError, load_joint_map, map_bvh, source_positions
from kinect_synth_addon.core.motion import load_motion
from kinect_synth_addon.core.naming import JOINT_INDEX
from kinect_synth_addon.core.retarget import (BoneMap, TargetSkeleton, detect_bone_map, load_bone_map, retarget,
                                              target_fk)
from kinect_synth_addon.core.rotations import matrix_to_rotvec, quat_to_matrix

BANDAI1 = ("mocap", "bandai", "dataset-1", "data")
BANDAI2 = ("mocap", "bandai", "dataset-2", "data")
DAZ = ("mocap", "cmu-daz", "SheffieldML-GPmat-bvh")
CMU_BVH = ("mocap", "cmu", "bvh")
MAJOR = ("root", "lfemur", "ltibia", "lfoot", "rfemur", "rtibia", "rfoot", "upperback", "thorax", "lowerneck", "head",
         "lhumerus", "lradius", "lwrist", "rhumerus", "rradius", "rwrist")


@pytest.mark.parametrize("parts", [BANDAI1 + ("dataset-1_walk_normal_001.bvh",),
                                   BANDAI1 + ("dataset-1_punch_normal_001.bvh",),
                                   BANDAI2 + ("dataset-2_run_exhausted_001.bvh",)])
def test_bandai_round_trip_within_a_centimetre(parts):
    path = require_data(*parts)
    bvh = parse_bvh(path)
    jm = load_joint_map("bandai")
    motion = map_bvh(bvh, jm)  # into the 87-DOF rig
    target = TargetSkeleton.from_bvh(bvh, jm)  # a Bandai-skeleton armature
    back = {s: j for j, s in jm.joints.items() if s}
    res = retarget(motion, target, back)
    assert abs(res.scale - 1.0) < 1e-9
    P = target_fk(target, res)
    Ps, idx = source_positions(bvh, jm)
    for j in MAJOR:
        if j in idx:
            err = np.linalg.norm(P[:, idx[j]] - Ps[:, idx[j]], axis=-1).max()
            assert err < 0.01, (j, err)
    # the basis rotations are the file's own channel rotations again
    from kinect_synth_addon.core.bvh import joint_rotations

    k = res.bone_names.index("UpperLeg_L")
    R = quat_to_matrix(res.quats[:, k])
    np.testing.assert_allclose(R, joint_rotations(bvh, bvh.joints[bvh.index("UpperLeg_L")]), atol=1e-6)


# --- programmatic target armatures ---------------------------------------------

def bone_frame(head, tail, roll):
    """A Blender-style bone rest rotation: Y along the bone, X/Z turned by ``roll``."""
    y = np.asarray(tail, float) - np.asarray(head, float)
    y /= np.linalg.norm(y)
    ref = np.array([0.0, 0.0, 1.0]) if abs(y[2]) < 0.9 else np.array([0.0, -1.0, 0.0])
    x = np.cross(y, ref)
    x /= np.linalg.norm(x)
    z = np.cross(x, y)
    c, s = np.cos(roll), np.sin(roll)
    x, z = c * x + s * z, -s * x + c * z
    return np.stack([x, y, z], axis=1)


def humanoid(names, height=1.8, arm_drop_deg=0.0, legs_apart=0.0, extra=()):
    """Rest heads/tails of a human in armature space (Z up, facing -Y, left +X).

    ``names``: our logical bones -> the rig's bone names; ``arm_drop_deg`` lowers the arms
    (45 = an A-pose), ``extra`` adds (name, parent logical, fraction) twist bones."""
    k = height / 1.8
    pts = {
        "hips": (0, 0.0, 1.0), "spine1": (0, 0.01, 1.1), "spine2": (0, 0.015, 1.22), "chest": (0, 0.01, 1.35),
        "neck": (0, 0.0, 1.52), "neck2": (0, -0.01, 1.58), "head": (0, -0.02, 1.64), "head_top": (0, -0.02, 1.82),
        "thigh.L": (0.1, 0.0, 0.95), "shin.L": (0.1 + legs_apart, -0.01, 0.52), "foot.L": (0.1 + 2 * legs_apart, 0.02, 0.09),
        "toe.L": (0.1 + 2 * legs_apart, -0.11, 0.02), "toe_end.L": (0.1 + 2 * legs_apart, -0.18, 0.02),
        "shoulder.L": (0.03, 0.0, 1.47), "upper_arm.L": (0.19, 0.02, 1.47),
    }
    a = np.radians(arm_drop_deg)
    d = np.array([np.cos(a), 0.0, -np.sin(a)])
    ua = np.array(pts["upper_arm.L"], float)
    pts["forearm.L"] = tuple(ua + 0.29 * d)
    pts["hand.L"] = tuple(ua + 0.55 * d)
    pts["fingers.L"] = tuple(ua + 0.64 * d)
    pts["fingers2.L"] = tuple(ua + 0.68 * d)
    pts["fingers_end.L"] = tuple(ua + 0.72 * d)
    pts["thumb.L"] = tuple(ua + 0.57 * d + np.array([0, -0.03, 0]))
    pts["thumb_end.L"] = tuple(ua + 0.61 * d + np.array([0, -0.05, 0]))
    for n in list(pts):
        if n.endswith(".L"):
            x, y, z = pts[n]
            pts[n[:-2] + ".R"] = (-x, y, z)
    chain = [  # logical bone, parent, head point, tail point
        ("hips", None, "hips", "spine1"), ("spine1", "hips", "spine1", "spine2"), ("spine2", "spine1", "spine2", "chest"),
        ("chest", "spine2", "chest", "neck"), ("neck", "chest", "neck", "neck2"), ("neck2", "neck", "neck2", "head"),
        ("head", "neck2", "head", "head_top"),
    ]
    for s in "LR":
        chain += [
            (f"thigh.{s}", "hips", f"thigh.{s}", f"shin.{s}"), (f"shin.{s}", f"thigh.{s}", f"shin.{s}", f"foot.{s}"),
            (f"foot.{s}", f"shin.{s}", f"foot.{s}", f"toe.{s}"), (f"toe.{s}", f"foot.{s}", f"toe.{s}", f"toe_end.{s}"),
            (f"shoulder.{s}", "chest", f"shoulder.{s}", f"upper_arm.{s}"),
            (f"upper_arm.{s}", f"shoulder.{s}", f"upper_arm.{s}", f"forearm.{s}"),
            (f"forearm.{s}", f"upper_arm.{s}", f"forearm.{s}", f"hand.{s}"),
            (f"hand.{s}", f"forearm.{s}", f"hand.{s}", f"fingers.{s}"),
            (f"fingers.{s}", f"hand.{s}", f"fingers.{s}", f"fingers2.{s}"),
            (f"fingers2.{s}", f"fingers.{s}", f"fingers2.{s}", f"fingers_end.{s}"),
            (f"thumb.{s}", f"hand.{s}", f"thumb.{s}", f"thumb_end.{s}"),
        ]
    out_names, parents, heads, tails = [], [], [], []
    logical_index = {}
    rng = np.random.default_rng(7)
    for logical, parent, h, t in chain:
        if logical not in names:
            continue
        logical_index[logical] = len(out_names)
        out_names.append(names[logical])
        while parent is not None and parent not in logical_index:  # a rig without this bone: its parent's
            parent = next(c[1] for c in chain if c[0] == parent)
        parents.append(logical_index[parent] if parent else -1)
        heads.append(np.array(pts[h]) * k)
        tails.append(np.array(pts[t]) * k)
        for ename, elog, frac in extra:  # a twist bone on the second half of this bone
            if elog == logical:
                mid = heads[-1] + frac * (tails[-1] - heads[-1])
                out_names.append(ename)
                parents.append(logical_index[logical])
                heads.append(mid)
                tails.append(tails[-2])
                tails[-2] = mid.copy()
                logical_index[ename] = len(out_names) - 1
    rest = [bone_frame(h, t, rng.uniform(-np.pi, np.pi)) for h, t in zip(heads, tails)]
    return TargetSkeleton(out_names, parents, heads, tails, rest, name="humanoid")


RIGIFY_NAMES = {"hips": "DEF-spine", "spine1": "DEF-spine.001", "spine2": "DEF-spine.002", "chest": "DEF-spine.003",
                "neck": "DEF-spine.004", "neck2": "DEF-spine.005", "head": "DEF-spine.006"}
MIXAMO_NAMES = {"hips": "mixamorig:Hips", "spine1": "mixamorig:Spine", "spine2": "mixamorig:Spine1",
                "chest": "mixamorig:Spine2", "neck": "mixamorig:Neck", "head": "mixamorig:Head"}
for _s, _side in (("L", "Left"), ("R", "Right")):
    RIGIFY_NAMES.update({f"{b}.{_s}": f"DEF-{b}.{_s}" for b in ("thigh", "shin", "foot", "toe", "shoulder", "upper_arm",
                                                                   "forearm", "hand")})
    RIGIFY_NAMES.update({f"fingers.{_s}": f"DEF-f_middle.01.{_s}", f"fingers2.{_s}": f"DEF-f_middle.02.{_s}",
                         f"thumb.{_s}": f"DEF-thumb.01.{_s}"})
    MIXAMO_NAMES.update({f"thigh.{_s}": f"mixamorig:{_side}UpLeg", f"shin.{_s}": f"mixamorig:{_side}Leg",
                         f"foot.{_s}": f"mixamorig:{_side}Foot", f"toe.{_s}": f"mixamorig:{_side}ToeBase",
                         f"shoulder.{_s}": f"mixamorig:{_side}Shoulder", f"upper_arm.{_s}": f"mixamorig:{_side}Arm",
                         f"forearm.{_s}": f"mixamorig:{_side}ForeArm", f"hand.{_s}": f"mixamorig:{_side}Hand",
                         f"fingers.{_s}": f"mixamorig:{_side}HandMiddle1",
                         f"fingers2.{_s}": f"mixamorig:{_side}HandMiddle2", f"thumb.{_s}": f"mixamorig:{_side}HandThumb1"})
RIGIFY_TWIST = [(f"DEF-{b}.{s}.001", f"{b}.{s}", 0.5) for b in ("thigh", "shin", "upper_arm", "forearm") for s in "LR"]


def rigify_rig():
    return humanoid(RIGIFY_NAMES, height=1.9, arm_drop_deg=40.0, extra=RIGIFY_TWIST)  # A-pose, twist bones


def mixamo_rig():
    return humanoid(MIXAMO_NAMES, height=1.6)  # T-pose, smaller


EFFECTORS = {  # end effector: (engine base joint, engine tip joint, rig base bone, rig tip bone)
    "left hand": ("lhumerus", "lwrist", "upper_arm.L", "hand.L"),
    "right hand": ("rhumerus", "rwrist", "upper_arm.R", "hand.R"),
    "left foot": ("lfemur", "lfoot", "thigh.L", "foot.L"),
    "right foot": ("rfemur", "rfoot", "thigh.R", "foot.R"),
    "head": ("root", "head", "hips", "head"),
}


def take(name):
    if name == "cmu":
        return load_motion(require_data(*CMU_BVH, "02_01.bvh"))
    if name == "bandai":
        return load_motion(require_data(*BANDAI1, "dataset-1_kick_normal_001.bvh"))
    return load_motion(require_data(*DAZ, "10_01.bvh"))


@pytest.mark.parametrize("rig_name", ["rigify", "mixamo"])
@pytest.mark.parametrize("clip", ["cmu", "bandai", "daz"])
def test_end_effectors_follow_the_source(rig_name, clip):
    rig = rigify_rig() if rig_name == "rigify" else mixamo_rig()
    names = RIGIFY_NAMES if rig_name == "rigify" else MIXAMO_NAMES
    bm, mapping = detect_bone_map(rig.names)
    assert bm.name == rig_name
    m = take(clip)
    res = retarget(m, rig, bm)
    P = target_fk(rig, res)
    E = m.positions()
    idx = rig.index
    s = res.scale
    assert 0.5 < s < 1.5
    root_t = P[:, idx[names["hips"]]]
    root_e = E[:, 0]
    # the root follows the take's path, scaled
    np.testing.assert_allclose(root_t, root_e * s, atol=1e-6)
    rest_t = rig.tpose_points()[0]
    rest_e = m.skeleton.rest_positions()
    worst = {}
    for what, (eb, et, tb, tt) in EFFECTORS.items():
        # each effector relative to its limb's base, in units of that limb's rest length on each rig
        lt = np.linalg.norm(rest_t[idx[names[tt]]] - rest_t[idx[names[tb]]])
        le = np.linalg.norm(rest_e[JOINT_INDEX[et]] - rest_e[JOINT_INDEX[eb]])
        pt = (P[:, idx[names[tt]]] - P[:, idx[names[tb]]]) / lt
        pe = (E[:, JOINT_INDEX[et]] - E[:, JOINT_INDEX[eb]]) / le
        err = np.linalg.norm(pt - pe, axis=-1)
        worst[what] = float(err.max())
        # within 15% of the limb (the rigs' elbow/knee proportions differ from the take's)
        assert err.max() < 0.15, (rig_name, clip, what, err.max())
        assert np.median(err) < 0.06, (rig_name, clip, what, np.median(err))
    print(rig_name, clip, "effector error / limb length:", {k: round(v, 3) for k, v in worst.items()})


@pytest.mark.parametrize("rig_name", ["rigify", "mixamo"])
def test_no_bone_flips(rig_name):
    """Every mapped bone points where its engine segment points; knees and elbows bend the same way."""
    rig = rigify_rig() if rig_name == "rigify" else mixamo_rig()
    names = RIGIFY_NAMES if rig_name == "rigify" else MIXAMO_NAMES
    bm, _ = detect_bone_map(rig.names)
    m = take("daz")  # soccer kicks: big knee and hip angles
    res = retarget(m, rig, bm)
    P = target_fk(rig, res)
    E = m.positions()
    idx = rig.index
    for a, b, c, ja, jb, jc in (("thigh.L", "shin.L", "foot.L", "lfemur", "ltibia", "lfoot"),
                                ("thigh.R", "shin.R", "foot.R", "rfemur", "rtibia", "rfoot"),
                                ("upper_arm.L", "forearm.L", "hand.L", "lhumerus", "lradius", "lwrist"),
                                ("upper_arm.R", "forearm.R", "hand.R", "rhumerus", "rradius", "rwrist")):
        ta, tb, tc = (P[:, idx[names[x]]] for x in (a, b, c))
        ea, eb, ec = (E[:, JOINT_INDEX[x]] for x in (ja, jb, jc))
        for (t0, t1), (e0, e1) in (((ta, tb), (ea, eb)), ((tb, tc), (eb, ec))):
            dt, de = t1 - t0, e1 - e0
            cos = np.einsum("ti,ti->t", dt, de) / (np.linalg.norm(dt, axis=1) * np.linalg.norm(de, axis=1))
            assert cos.min() > 0.97, (rig_name, a, cos.min())
        nt = np.cross(tb - ta, tc - tb)
        ne = np.cross(eb - ea, ec - eb)
        bent = np.linalg.norm(ne, axis=1) > 0.3 * np.linalg.norm(eb - ea, axis=1) * np.linalg.norm(ec - eb, axis=1)
        cos = np.einsum("ti,ti->t", nt, ne)[bent] / (np.linalg.norm(nt, axis=1) * np.linalg.norm(ne, axis=1))[bent]
        assert bent.sum() > 10 and cos.min() > 0.9, (rig_name, a, cos.min())
    # keys are continuous: no quaternion sign flips frame to frame
    d = np.einsum("tbi,tbi->tb", res.quats[1:], res.quats[:-1])
    assert d.min() > 0
    # twist bones follow their limb
    if rig_name == "rigify":
        g = res.world_rotations
        np.testing.assert_allclose(g[:, idx["DEF-thigh.L.001"]] @ np.swapaxes(g[:, idx["DEF-thigh.L"]], -1, -2) @
                                   g[:, idx["DEF-thigh.L"]], g[:, idx["DEF-thigh.L.001"]], atol=1e-9)


@pytest.mark.parametrize("quarter_turns", [1, 2, 3])
def test_a_rig_built_facing_another_way_gets_the_same_pose_turned(quarter_turns):
    """A character whose rest pose faces +Y (or +-X) in its armature space, not the engine's -Y: every bone gets the
    pose (and the quaternion keys) of the same character built facing -Y, turned with it; its path too. (It was
    retargeted as if it faced -Y: the knees bent forwards, the arms crossed, up to 0.9 m off.)"""
    rig = mixamo_hand_rig()  # with the fingers' copies, under a take with finger joints
    a = np.pi / 2 * quarter_turns
    R = np.array([[np.cos(a), -np.sin(a), 0.0], [np.sin(a), np.cos(a), 0.0], [0.0, 0.0, 1.0]])
    turned = TargetSkeleton(rig.names, rig.parents, rig.heads @ R.T, rig.tails @ R.T, R @ rig.rest, name="turned")
    bm = load_bone_map("mixamo")
    m = take("cmu").slice(0, 240)
    ref, got = retarget(m, rig, bm), retarget(m, turned, bm)
    np.testing.assert_allclose(got.quats, ref.quats, atol=1e-9)
    np.testing.assert_allclose(got.location, ref.location, atol=1e-9)
    np.testing.assert_allclose(target_fk(turned, got), target_fk(rig, ref) @ R.T, atol=1e-9)
    np.testing.assert_allclose(got.world_rotations, R @ ref.world_rotations @ R.T, atol=1e-9)
    ue = unreal_rig(root_roll=0.4)  # ground root motion: the root bone slides and turns as on the -Y rig
    ue_turned = TargetSkeleton(ue.names, ue.parents, ue.heads @ R.T, ue.tails @ R.T, R @ ue.rest, name="ue")
    ref, got = (retarget(m, r, load_bone_map("unreal"), root_motion="ground") for r in (ue, ue_turned))
    np.testing.assert_allclose(got.motion_location, ref.motion_location, atol=1e-9)
    np.testing.assert_allclose(target_fk(ue_turned, got), target_fk(ue, ref) @ R.T, atol=1e-9)


def test_rest_pose_lands_on_the_engine_rest():
    """An A-pose Rigify rig retargeted at the engine's rest pose has its arms raised to the engine's."""
    rig = rigify_rig()
    bm, _ = detect_bone_map(rig.names)
    m = take("cmu").slice(0, 2)
    m.rotvecs[:] = 0.0
    res = retarget(m, rig, bm)
    P = target_fk(rig, res)
    idx = rig.index
    arm = P[0, idx["DEF-hand.L"]] - P[0, idx["DEF-upper_arm.L"]]
    skel = m.skeleton.rest_positions()
    ref = skel[JOINT_INDEX["lwrist"]] - skel[JOINT_INDEX["lhumerus"]]
    cos = arm @ ref / np.linalg.norm(arm) / np.linalg.norm(ref)
    assert cos > 0.999


def test_bone_map_detection_and_resolution():
    rig = rigify_rig()
    bm, mapping = detect_bone_map(rig.names)
    assert bm.name == "rigify"
    assert mapping["DEF-thigh.R"] == "rfemur" and mapping["DEF-upper_arm.R.001"] == "rhumerus"
    # ORG- names are taken when there are no DEF- bones; bare metarig names too
    for prefix in ("ORG-", ""):
        names = [n.replace("DEF-", prefix) for n in rig.names]
        bm2, mapping2 = detect_bone_map(names)
        assert bm2.name == "rigify" and mapping2[prefix + "spine"] == "root"
    # DEF- wins over ORG- when both exist
    both, _ = load_bone_map("rigify").resolve(rig.names + [n.replace("DEF-", "ORG-") for n in rig.names])
    assert "DEF-spine" in both and "ORG-spine" not in both
    m_rig = mixamo_rig()
    bm3, mapping3 = detect_bone_map(m_rig.names)
    assert bm3.name == "mixamo" and mapping3["mixamorig:RightUpLeg"] == "rfemur"
    # another namespace (mixamorig1:) still resolves
    bm4, mapping4 = detect_bone_map([n.replace("mixamorig:", "mixamorig1:") for n in m_rig.names])
    assert bm4.name == "mixamo" and mapping4["mixamorig1:Hips"] == "root"
    ue = ["root", "pelvis", "spine_01", "spine_02", "spine_03", "neck_01", "head"] + [
        f"{b}_{s}" for s in "lr" for b in ("clavicle", "upperarm", "lowerarm", "hand", "thigh", "calf", "foot", "ball")]
    bm5, mapping5 = detect_bone_map(ue)
    assert bm5.name == "unreal" and "root" not in mapping5 and mapping5["pelvis"] == "root"
    with pytest.raises(JointMapError, match="no bone map preset fits"):
        detect_bone_map(["Bone", "Bone.001", "Bone.002"])


UE_NAMES = {"hips": "pelvis", "spine1": "spine_01", "spine2": "spine_02", "chest": "spine_03", "neck": "neck_01",
            "head": "head"}
for _s, _t in (("L", "l"), ("R", "r")):
    UE_NAMES.update({f"thigh.{_s}": f"thigh_{_t}", f"shin.{_s}": f"calf_{_t}", f"foot.{_s}": f"foot_{_t}",
                     f"toe.{_s}": f"ball_{_t}", f"shoulder.{_s}": f"clavicle_{_t}", f"upper_arm.{_s}": f"upperarm_{_t}",
                     f"forearm.{_s}": f"lowerarm_{_t}", f"hand.{_s}": f"hand_{_t}"})


def unreal_rig(root_roll=0.0):
    """A UE-mannequin-named rig (A-pose) with its ground-level root bone above the pelvis."""
    rig = humanoid(UE_NAMES, arm_drop_deg=45.0)
    r = bone_frame([0, 0, 0], [0, 0.2, 0], root_roll)
    return TargetSkeleton(["root"] + rig.names, [-1] + [p + 1 if p >= 0 else 0 for p in rig.parents],
                          np.vstack([[0, 0, 0], rig.heads]), np.vstack([[0, 0.2, 0], rig.tails]),
                          np.concatenate([r[None], rig.rest]), name="ue")


def test_unreal_root_motion_off_root_stays_and_pelvis_moves():
    rig = unreal_rig()
    bm, mapping = detect_bone_map(rig.names)
    assert bm.name == "unreal" and bm.root_motion == "ground" and bm.resolve_root_bone(rig.names) == "root"
    m = take("bandai")
    res = retarget(m, rig, bm, root_motion="none")
    assert res.root_bone == "pelvis" and "root" not in res.bone_names and res.motion_bone is None
    P = target_fk(rig, res)
    np.testing.assert_allclose(P[:, 0], 0.0)
    np.testing.assert_allclose(P[:, rig.index["pelvis"]], m.root_pos * res.scale, atol=1e-6)


@pytest.mark.parametrize("clip", ["bandai", "daz"])
def test_unreal_ground_root_motion(clip):
    """The root bone carries the ground-plane path and heading, the pelvis the rest: same world poses."""
    rig = unreal_rig(root_roll=0.7)  # a rolled root bone: its keys are in its own rest frame
    bm, _ = detect_bone_map(rig.names)
    m = take(clip)
    on = retarget(m, rig, bm)  # the preset's default: ground root motion
    off = retarget(m, rig, bm, root_motion="none")
    assert on.root_motion == "ground" and on.motion_bone == "root" and "root" in on.bone_names
    P_on, P_off = target_fk(rig, on), target_fk(rig, off)
    # every bone but the root itself has its head and world rotation where it was without root motion
    np.testing.assert_allclose(P_on[:, 1:], P_off[:, 1:], atol=1e-6)
    np.testing.assert_allclose(on.world_rotations[:, 1:], off.world_rotations[:, 1:], atol=1e-9)
    # the root: translation in the ground plane only, rotation about Z only (pose basis in its rest frame)
    r = rig.index["root"]
    Rr = rig.rest[r]
    moved = on.motion_location @ Rr.T  # armature-space displacement
    np.testing.assert_allclose(moved[:, 2], 0.0, atol=1e-9)
    horiz = np.linalg.norm(P_off[:, rig.index["pelvis"], :2] - P_off[:1, rig.index["pelvis"], :2], axis=1).max()
    travel = np.linalg.norm(moved[:, :2] - moved[:1, :2], axis=1).max()
    assert travel > 0.5 * horiz > 0.05  # it really carries the path
    Wr = Rr @ quat_to_matrix(on.quats[:, on.bone_names.index("root")]) @ Rr.T  # world rotation of the root
    np.testing.assert_allclose(Wr[:, 2], [[0, 0, 1]] * len(m), atol=1e-9)
    yaw = np.unwrap(np.arctan2(Wr[:, 1, 0], Wr[:, 0, 0]))
    # the heading follows the pelvis' facing and never turns faster than the pelvis does (no flips)
    gp = off.world_rotations[:, rig.index["pelvis"]]
    step = np.linalg.norm(matrix_to_rotvec(np.swapaxes(gp[1:], -1, -2) @ gp[:-1]), axis=1)
    assert (np.abs(np.diff(yaw)) <= step + np.radians(1.0)).all()
    f = off.world_rotations[:, rig.index["pelvis"]] @ np.array([0.0, -1.0, 0.0])
    body = np.unwrap(np.arctan2(f[:, 1], f[:, 0]) + np.pi / 2)
    np.testing.assert_allclose(yaw - yaw[0], body - body[0], atol=1e-6)
    # the pelvis is keyed relative to the root: straight above it, at its height
    d = P_on[:, rig.index["pelvis"]] - P_on[:, r]
    rest_off = rig.heads[rig.index["pelvis"]] - rig.heads[r]
    np.testing.assert_allclose(d[:, :2], np.einsum("tij,j->ti", Wr, rest_off)[:, :2], atol=1e-6)
    pl = on.location @ rig.rest[rig.index["pelvis"]].T  # the pelvis' location key, in the root's frame
    np.testing.assert_allclose(pl[:, :2], 0.0, atol=1e-9)
    # continuous keys, no flips
    dq = np.einsum("tbi,tbi->tb", on.quats[1:], on.quats[:-1])
    assert dq.min() > 0


def test_root_motion_needs_a_root_bone():
    rig = mixamo_rig()
    with pytest.raises(KinectSynthError, match="ground-level root bone"):
        retarget(take("cmu").slice(0, 3), rig, load_bone_map("mixamo"), root_motion="ground")
    res = retarget(take("cmu").slice(0, 3), rig, load_bone_map("mixamo"))  # no root bone: none by default
    assert res.root_motion == "none"
    ue = unreal_rig()
    with pytest.raises(KinectSynthError, match="not above"):
        retarget(take("cmu").slice(0, 3), ue, load_bone_map("unreal"), root_motion="ground", root_bone="hand_l")
    with pytest.raises(JointMapError, match="root_motion"):
        BoneMap.from_dict({"bones": {"Hips": "root"}, "root_motion": "sideways"})


def test_bad_bone_maps(tmp_path):
    with pytest.raises(JointMapError, match="unknown engine joints"):
        BoneMap.from_dict({"bones": {"Hips": "root", "Arm": "elbow"}})
    with pytest.raises(JointMapError, match="engine root"):
        BoneMap.from_dict({"bones": {"Arm": "lhumerus"}})
    with pytest.raises(JointMapError, match="presets"):
        load_bone_map("no_such_rig")
    rig = mixamo_rig()
    with pytest.raises(KinectSynthError, match="lacks"):
        retarget(take("cmu").slice(0, 3), rig, {"NotABone": "root"})


# --- four fingers from CMU's one "fingers" joint ---------------------------------

HAND_FINGERS = {  # finger: (sideways offset of its base on the palm (m), rest spread (deg), rest curl per joint (deg))
    "Index": (-0.025, -9.0, 10.0), "Middle": (-0.008, 0.0, 14.0), "Ring": (0.008, 7.0, 8.0),
    "Pinky": (0.024, 17.0, 4.0)}


def mixamo_hand_rig():
    """The Mixamo test rig with a full hand: four three-phalanx fingers fanned out on the palm, each with its own
    rest curl (the middle's the most, as on real rigs), and a thumb."""
    names = {k: v for k, v in MIXAMO_NAMES.items() if not k.startswith(("fingers", "thumb"))}
    rig = humanoid(names, height=1.6)
    rng = np.random.default_rng(3)
    out = [list(rig.names), list(rig.parents), list(rig.heads), list(rig.tails), list(rig.rest)]
    for side, sx in (("Left", 1.0), ("Right", -1.0)):
        hand = rig.index[f"mixamorig:{side}Hand"]
        base = rig.tails[hand]
        for finger, (dy, spread, curl) in HAND_FINGERS.items():
            head = base + np.array([0.0, dy, 0.0])
            parent = hand
            for k, length in ((1, 0.04), (2, 0.025), (3, 0.02)):
                a, c = np.radians(spread), np.radians(curl * (k - 1))  # the hand lies palm down along +-X
                d = np.array([sx * np.cos(a) * np.cos(c), np.sin(a) * np.cos(c), -np.sin(c)])
                tail = head + length * d
                out[0].append(f"mixamorig:{side}Hand{finger}{k}")
                out[1].append(parent)
                out[2].append(head)
                out[3].append(tail)
                out[4].append(bone_frame(head, tail, rng.uniform(-np.pi, np.pi)))
                parent, head = len(out[0]) - 1, tail
        head = base + np.array([-sx * 0.03, -0.035, -0.01])
        tail = head + np.array([sx * 0.03, -0.03, -0.01])
        out[0].append(f"mixamorig:{side}HandThumb1")
        out[1].append(hand)
        out[2].append(head)
        out[3].append(tail)
        out[4].append(bone_frame(head, tail, 0.3))
    return TargetSkeleton(*out, name="mixamo_hands")


def finger_angles(rig, res, side, finger):
    """Per frame: the bend between the finger's 1st and 2nd phalanges and its 1st phalanx's angle to the middle
    finger's (its spread), posed (degrees), and the same at the rig's rest."""
    idx = rig.index

    def dirs(n):
        b = idx[f"mixamorig:{side}Hand{n}"]
        v = rig.tails[b] - rig.heads[b]
        return np.einsum("tij,j->ti", res.world_rotations[:, b], v), v

    def ang(a, b):
        return np.degrees(np.arccos(np.clip(np.einsum("...i,...i", a, b) / np.linalg.norm(a, axis=-1)
                                            / np.linalg.norm(b, axis=-1), -1, 1)))

    (p1, r1), (p2, r2), (pm, rm) = dirs(finger + "1"), dirs(finger + "2"), dirs("Middle1")
    return ang(p1, p2), ang(p1, pm), ang(r1, r2), ang(r1, rm)


def test_four_fingers_follow_cmus_fingers_joint():
    """On a Mixamo rig with a full hand, index, ring and pinky copy the middle finger (CMU's one "fingers" joint
    stands for all four): each moves, curls as the middle does whatever its own rest curl, and keeps its rest
    spread; a source without finger joints leaves every finger at rest with the hand."""
    rig = mixamo_hand_rig()
    bm, mapping = detect_bone_map(rig.names)
    assert bm.name == "mixamo"
    copies = bm.resolve_copies(rig.names)
    for side in ("Left", "Right"):
        for f in ("Index", "Ring", "Pinky"):
            for k in (1, 2):
                assert copies[f"mixamorig:{side}Hand{f}{k}"] == f"mixamorig:{side}HandMiddle{k}"
            assert f"mixamorig:{side}Hand{f}3" not in copies and f"mixamorig:{side}Hand{f}1" not in mapping
    m = take("cmu")  # CMU 02_01: the hand joint moves, the fingers joint is bent 7 degrees
    res = retarget(m, rig, bm)
    idx = rig.index
    g = res.world_rotations
    for side in ("Left", "Right"):
        hand = idx[f"mixamorig:{side}Hand"]
        bend_m = finger_angles(rig, res, side, "Middle")[0]
        assert bend_m.min() > 3.0, bend_m.min()  # the take's curl, not the rig's rest curl (14 degrees)
        for f in HAND_FINGERS:
            bend, spread, bend_rest, spread_rest = finger_angles(rig, res, side, f)
            np.testing.assert_allclose(bend, bend_m, atol=0.5, err_msg=f"{side} {f}")
            np.testing.assert_allclose(spread, spread_rest, atol=1.5, err_msg=f"{side} {f}")
            for k in (1, 2, 3):  # every phalanx moves relative to the hand, and over the take
                rel = np.swapaxes(g[:, hand], -1, -2) @ g[:, idx[f"mixamorig:{side}Hand{f}{k}"]]
                turn = np.degrees(np.arccos(np.clip((np.trace(rel, axis1=1, axis2=2) - 1) / 2, -1, 1)))
                assert turn.min() > 2.0 and np.ptp(turn) > 1.0, (side, f, k, turn.min(), np.ptp(turn))
    print("four fingers, CMU 02_01: bend", {f: round(float(finger_angles(rig, res, "Left", f)[0].mean()), 2)
                                            for f in HAND_FINGERS}, "deg")
    # Bandai has no finger joints: all fingers (and the thumb) stay at rest relative to the hand
    res = retarget(take("bandai").slice(0, 60), rig, bm)
    g = res.world_rotations
    for side in ("Left", "Right"):
        hand = g[:, idx[f"mixamorig:{side}Hand"]]
        for n in [f"{f}{k}" for f in HAND_FINGERS for k in (1, 2, 3)] + ["Thumb1"]:
            np.testing.assert_allclose(g[:, idx[f"mixamorig:{side}Hand{n}"]], hand, atol=1e-9, err_msg=n)


def test_bone_map_copies():
    """A bone map's copies: mirrored, checked, resolved on the armature, and left out when the rig lacks a bone."""
    bm = BoneMap.from_dict({"bones": {"Hips": "root", "Middle.L": "lhand"}, "mirror": True,
                            "copies": {"Index.L": "Middle.L"}})
    assert bm.copies == {"Index.L": "Middle.L", "Index.R": "Middle.R"}
    assert bm.resolve_copies(["Hips", "Middle.L", "Index.L", "Middle.R"]) == {"Index.L": "Middle.L"}
    with pytest.raises(JointMapError, match="not a mapped bone"):
        BoneMap.from_dict({"bones": {"Hips": "root"}, "copies": {"Index.L": "Middle.L"}})
    with pytest.raises(JointMapError, match="both mapped"):
        BoneMap.from_dict({"bones": {"Hips": "root", "Middle.L": "lhand"}, "copies": {"Middle.L": "Middle.L"}})
    with pytest.raises(JointMapError, match="must be an object"):
        BoneMap.from_dict({"bones": {"Hips": "root"}, "copies": ["Index.L"]})
    ue = [f"{f}_0{k}_{s}" for f in ("index", "middle", "ring", "pinky") for k in (1, 2, 3) for s in "lr"]
    assert load_bone_map("unreal").resolve_copies(ue)["pinky_02_r"] == "middle_02_r"
    rig = load_bone_map("rigify").resolve_copies([f"DEF-f_{f}.0{k}.{s}" for f in ("index", "middle", "ring")
                                                  for k in (1, 2) for s in "LR"])
    assert rig == {f"DEF-f_{f}.0{k}.{s}": f"DEF-f_middle.0{k}.{s}" for f in ("index", "ring") for k in (1, 2)
                   for s in "LR"}
    with pytest.raises(KinectSynthError, match="copied bone must be a mapped bone"):
        retarget(take("cmu").slice(0, 3), mixamo_rig(), {"mixamorig:Hips": "root"},
                 copies={"mixamorig:LeftHand": "mixamorig:LeftForeArm"})


# --- a user's bone map file: every mistake named with the file and the field ---------------------------------

def preset_file_dict(name, kind="target"):
    return preset_json(name, kind)


def write_map(tmp_path, content, name="my_rig.json"):
    return map_files.write_map(tmp_path, content, name)


def test_bone_map_file_with_a_byte_order_mark_loads(tmp_path):
    p = write_map(tmp_path, b"\xef\xbb\xbf" + json.dumps(preset_file_dict("mixamo")).encode("utf-8"))
    bm, ref = load_bone_map(p), load_bone_map("mixamo")
    assert (bm.bones, bm.copies, bm.prefixes) == (ref.bones, ref.copies, ref.prefixes)
    assert bm.resolve(mixamo_rig().names) == ref.resolve(mixamo_rig().names)
    p = write_map(tmp_path, json.dumps(preset_file_dict("mixamo")).replace("Mixamo", "Mixam\u00f6").encode("latin-1"))
    with pytest.raises(KinectSynthError, match=re.escape(f"{p}:") + r"\d+: not UTF-8 text: byte 0xf6"):
        load_bone_map(p)


def mixamo_with(change):
    return preset_with("mixamo", "target", change)


_set = set_field


BAD_BONE_MAPS = [  # (a bone map file's contents, what the error says after "<file>: ")
    ([1, 2, 3], "a bone map is a JSON object ({\"name\": ..., \"bones\": {target bone: engine joint}, ...}), "
                "got [1, 2, 3]"),
    ("mixamo", "a bone map is a JSON object"),
    (mixamo_with(_set("bones", "Head", value=["head"])), "'bones'.'Head' must be an engine joint (a string), "
                                                         "got [\"head\"]"),
    (mixamo_with(_set("bones", "Head", value=5)), "'bones'.'Head' must be an engine joint (a string), got 5"),
    (mixamo_with(_set("bones", value=[["Hips", "root"]])), "a bone map needs a 'bones' object (target bone -> "
                                                           "engine joint), got [[\"Hips\", \"root\"]]"),
    (mixamo_with(_set("prefixes", value=5)), "'prefixes' must be a list of bone name prefixes tried in order "
                                             "(such as [\"mixamorig:\", \"\"]; \"\" for the bare names), got 5"),
    (mixamo_with(_set("prefixes", value=["mixamorig:", None])), "'prefixes' must be a list of bone name prefixes"),
    (mixamo_with(_set("copies", "LeftHandIndex1", value=["LeftHandMiddle1"])),
     "'copies'.'LeftHandIndex1' must be a bone name (a string), got [\"LeftHandMiddle1\"]"),
    (mixamo_with(_set("mirror", value="yes")), "'mirror' must be true or false, got \"yes\""),
    (mixamo_with(_set("root_bone", value=5)), "'root_bone' must be a bone name (a string) or null, got 5"),
    (mixamo_with(_set("root_motion", value=["ground"])), "'root_motion' must be one of none, ground, got [\"ground\"]"),
    (preset_file_dict("bandai", "source"), "this is a joint map for a mocap library (kind \"source\"), not a bone map"),
    # a misspelt field was ignored (the preset's mapping used, or none); a key given twice kept the last one silently
    (mixamo_with(_set("bone_mpa", value={"Hips": "root"})),
     "unknown field \"bone_mpa\" (did you mean 'bones'?); a bone map has name, kind, description, prefixes, mirror, "
     "root_bone, root_motion, bones, copies"),
    (mixamo_with(_set("root_motoin", value="ground")), "unknown field \"root_motoin\" (did you mean 'root_motion'?)"),
    (map_files.with_repeated_key(preset_file_dict("mixamo"), "bones", "Head", value="neck"),
     "'bones'.'Head' is given twice; give each key once (JSON would keep only the last one)"),
    (map_files.with_repeated_key(preset_file_dict("mixamo"), "copies", "LeftHandIndex1", value="LeftHandRing1"),
     "'copies'.'LeftHandIndex1' is given twice"),
    # 3ds Max biped names: the mirror made no right side, and the right leg silently followed the pelvis
    ({"name": "biped", "kind": "target", "mirror": True,
      "bones": {"Bip01 Pelvis": "root", "Bip01 Spine": "lowerback", "Bip01 L Thigh": "lfemur"}},
     "'mirror' cannot name the other side of 'Bip01 L Thigh' ('lfemur'): it reads the sides .L/.R, _L/_R, _l/_r and "
     "Left/Right; give the 'rfemur' bone too"),
    # ... and a copy on a side it cannot read was left out on the other side, silently
    ({"name": "biped", "kind": "target", "mirror": True,
      "bones": {"Bip01 Pelvis": "root", "Bip01 L Finger0": "lthumb", "Bip01 R Finger0": "rthumb"},
      "copies": {"Bip01 L Finger1": "Bip01 L Finger0"}},
     "'mirror' cannot name the other side of the copy 'Bip01 L Finger1' (of 'Bip01 L Finger0', 'lthumb'): it reads "
     "the sides .L/.R, _L/_R, _l/_r and Left/Right; give the other side's copy too"),
]


@pytest.mark.parametrize("content,problem", BAD_BONE_MAPS, ids=range(len(BAD_BONE_MAPS)))
def test_bad_bone_map_file_names_the_file_and_the_field(tmp_path, content, problem):
    """A copied preset with one mistake: a KinectSynthError naming the user's file and the field."""
    p = write_map(tmp_path, content)
    with pytest.raises(JointMapError) as e:
        load_bone_map(p)
    assert str(e.value).startswith(f"{p}: {problem}"), str(e.value)


def test_bone_map_mirror_with_both_sides_of_an_unread_side_given(tmp_path):
    """Names the mirror cannot read are fine when the map gives both sides itself."""
    bm = load_bone_map(write_map(tmp_path, {"kind": "target", "mirror": True, "bones": {
        "Bip01 Pelvis": "root", "Bip01 L Thigh": "lfemur", "Bip01 R Thigh": "rfemur", "Thigh.L": "lfemur"}}))
    assert bm.bones == {"Bip01 Pelvis": "root", "Bip01 L Thigh": "lfemur", "Bip01 R Thigh": "rfemur",
                        "Thigh.L": "lfemur", "Thigh.R": "rfemur"}
    both = {"Bip01 L Finger1": "Bip01 L Finger0", "Bip01 R Finger1": "Bip01 R Finger0"}
    bm = load_bone_map(write_map(tmp_path, {"kind": "target", "mirror": True, "copies": both, "bones": {
        "Bip01 Pelvis": "root", "Bip01 L Finger0": "lthumb", "Bip01 R Finger0": "rthumb"}}))
    assert bm.copies == both


def test_bone_map_prefixes_may_be_one_prefix(tmp_path):
    """"prefixes": "mixamorig:" is that one prefix (it was split into its letters, each tried as a prefix)."""
    one = load_bone_map(write_map(tmp_path, mixamo_with(_set("prefixes", value="mixamorig:"))))
    assert one.prefixes == ("mixamorig:",)
    names = mixamo_rig().names
    assert one.resolve(names) == load_bone_map("mixamo").resolve(names)


def test_random_damage_to_bone_map_files_never_escapes_raw_errors(tmp_path):
    from map_files import fuzz_map_file

    from kinect_synth_addon.core.jointmap import preset_names, preset_path

    loaded = 0
    for k, name in enumerate(preset_names("target")):
        loaded += fuzz_map_file(load_bone_map, preset_path(name, "target"), tmp_path, seed=20250300 + k, rounds=2,
                                then=lambda m: (m.resolve(list(m.bones)), m.resolve_copies(list(m.bones) + list(m.copies))))
    assert loaded
