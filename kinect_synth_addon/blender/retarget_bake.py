"""Bake an engine take onto the user's own armature through a bone map.

Reads the armature's rest pose (``bone.matrix_local``, ``head_local``,
``tail_local``), lets :mod:`core.retarget` do the maths, and writes every
key in bulk through :mod:`.bake` (``ActionChannels`` + ``write_keys``): one
rotation per mapped bone per frame (in the bone's own rotation mode) plus the
root bone's location, as plain keyframes (no constraints are added).

On a generated Rigify rig (DEF-/ORG- bones driven by constraints) the keys go on the FK controls instead
(:func:`bake_rigify_controls`), solved on a stripped copy of the rig that evaluates in a fraction of the
time (about 6 ms per frame instead of 80-250 ms), the finger FK controls in closed form (all four fingers
follow CMU's one fingers joint: index, ring and pinky copy the middle finger through the bone map's
``copies``).  That solve needs bpy, so it runs on the main thread: the panel's Bake drives it a step at a time
(:func:`bake_rigify_controls_steps`, :func:`bake_take_steps`) so that Blender's UI does not block, with the
same keys as the one call.  Ground root motion (the Unreal mannequin's default) puts the body's ground-plane
path and heading on the rig's root bone (on a Rigify rig: its ``root`` control, the torso carrying the rest).

A linked character must have a library override (Object > Library Override >
Make): keys go on the override's own Action; a plain linked object cannot be
animated and is refused with a clear error.
"""

from __future__ import annotations

import re
from dataclasses import dataclass

import numpy as np

from ..core.errors import KinectSynthError
from ..core.retarget import (CORE_JOINTS, ROOT_MOTION_MODES, TargetSkeleton, detect_bone_map, load_bone_map,
                             retarget)
from .bake import (ActionChannels, BakeResult, nla_tweak_mode, offset_curves, rest_curves, rotation_curves,
                   unkeyed_ancestors, write_keys)
from .convert import _escape


def upright(obj) -> np.ndarray:
    """The rotation (3, 3) that turns ``obj``'s armature space so its up is the world's up: the tilt of the
    object (and its parents), such as the 90 degrees about X of a Y-up FBX import (Mixamo, Unreal), its heading
    (a turn about the world's Z) left to follow the object; the identity for an object standing upright."""
    from ..core.jointmap import swing

    up = np.array(obj.matrix_world.to_quaternion().to_matrix()).T @ (0.0, 0.0, 1.0)  # world up, armature axes
    if np.linalg.norm(up - (0.0, 0.0, 1.0)) < 1e-6:
        return np.eye(3)
    return swing(up, (0.0, 0.0, 1.0))


def read_target(obj) -> TargetSkeleton:
    """An armature object's rest pose as a :class:`TargetSkeleton` (bones parents first), turned :func:`upright`
    (the retarget's up is +Z; the pose keys it gives are the bones' own, whatever the turn)."""
    if obj is None or obj.type != "ARMATURE":
        raise KinectSynthError("the retarget target must be an armature object")
    bones = list(obj.data.bones)
    if not bones:
        raise KinectSynthError(f"armature {obj.name!r} has no bones")

    def depth(b):
        d = 0
        while b.parent is not None:
            b, d = b.parent, d + 1
        return d

    bones.sort(key=depth)  # stable: parents before children
    index = {b.name: i for i, b in enumerate(bones)}
    parents = [index[b.parent.name] if b.parent is not None else -1 for b in bones]
    heads = np.array([tuple(b.head_local) for b in bones])
    tails = np.array([tuple(b.tail_local) for b in bones])
    rest = np.array([[list(r) for r in b.matrix_local.to_3x3()] for b in bones])
    return TargetSkeleton([b.name for b in bones], parents, heads, tails, rest, name=obj.name).turned(upright(obj))


def check_animatable(obj):
    """A plain linked object cannot hold keys of this file (they would be lost on save): refuse it.  Nor can an
    object in NLA tweak mode take a new Action (its active one is the strip's being edited): refuse that too,
    before any work, rather than key the strip's Action or leave an unassigned take behind."""
    if obj.library is not None and obj.override_library is None:
        raise KinectSynthError(
            f"{obj.name!r} is linked from {obj.library.filepath!r} and cannot be keyed: make a library override "
            f"first (Object > Library Override > Make)")
    tweaking = nla_tweak_mode(obj)
    if tweaking:
        raise KinectSynthError(f"{tweaking}: exit tweak mode first (Tab in the NLA Editor), so the take gets an "
                               f"Action of its own")


def resolve_map(obj, bone_map=None):
    """(preset, resolved armature bone -> engine joint) for a preset name, JSON file or auto-detection."""
    names = obj.data.bones.keys()
    if bone_map in (None, "", "auto", "AUTO"):
        return detect_bone_map(names)
    bm = load_bone_map(bone_map)
    resolved, missing = bm.resolve(names)
    if "root" not in resolved.values():
        raise KinectSynthError(f"bone map {bm.label} finds no bone for the engine root on {obj.name!r} "
                               f"(missing {', '.join(missing[:6])})")
    lacking = [j for j in CORE_JOINTS if j not in set(resolved.values())]
    if lacking:  # a misspelt bone name: that limb would follow its parent, rigid, without a word
        def looked_for(j):
            wanted = [b for b, bj in bm.bones.items() if bj == j]
            return f"{j} ({', '.join(map(repr, wanted)) if wanted else 'the map names no bone for it'})"

        raise KinectSynthError(f"bone map {bm.label} finds no bone on {obj.name!r} for "
                               f"{'; '.join(looked_for(j) for j in lacking[:6])}; the main joints "
                               f"{', '.join(CORE_JOINTS)} each need a bone")
    return bm, resolved


def root_motion_mode(root_motion) -> str | None:
    """"auto"/None (the bone map's default), "none" or "ground" from a panel enum or CLI value."""
    v = str(root_motion or "auto").lower()
    if v == "auto":
        return None
    if v not in ROOT_MOTION_MODES:
        raise KinectSynthError(f"root motion must be auto, {', '.join(ROOT_MOTION_MODES)}; not {root_motion!r}")
    return v


ONTO = ("auto", "bones", "controls")


@dataclass
class TargetPlan:
    """How a take will land on an armature, checked before any take is solved (:func:`plan_target`)."""
    onto: str  # "bones" (the mapped bones) or "controls" (a generated Rigify rig's FK controls)
    root_motion: str  # "none" or "ground"
    bone_map: object = None  # the BoneMap (bones only)
    mapping: dict | None = None  # armature bone -> engine joint (bones only)
    target: TargetSkeleton | None = None
    root_bone: str | None = None

    def describe(self, obj) -> str:
        if self.onto == "controls":
            return f"{obj.name!r}: a generated Rigify rig, keys on its FK controls, root motion {self.root_motion}"
        return (f"{obj.name!r}: bone map {self.bone_map.name!r}, {len(self.mapping)} bones mapped, "
                f"root motion {self.root_motion}" + (f" on {self.root_bone!r}" if self.root_motion == "ground" else ""))


def plan_target(obj, bone_map=None, root_motion="auto", onto="auto") -> TargetPlan:
    """Everything about baking onto ``obj`` that the take does not decide: where the keys go, the bone
    map (a preset, a file or auto-detected) and the root motion, each problem a clear
    :class:`KinectSynthError` (a batch checks this once, before it solves any take)."""
    onto = str(onto or "auto").lower()
    if onto not in ONTO:
        raise KinectSynthError(f"bake onto must be one of {', '.join(ONTO)}, not {onto!r}")
    mode = root_motion_mode(root_motion)
    if obj is None or obj.type != "ARMATURE":
        raise KinectSynthError("the retarget target must be an armature object")
    rigify_map = bone_map in (None, "", "auto", "AUTO", "rigify")
    if onto == "controls" or (onto == "auto" and rigify_map and is_rigify_rig(obj)):
        if not rigify_map:
            raise KinectSynthError(f"baking onto controls works with the rigify bone map, not {bone_map!r}")
        return TargetPlan("controls", check_rigify_controls(obj, root_motion))
    check_animatable(obj)
    bm, mapping = resolve_map(obj, bone_map)
    target = read_target(obj)
    root_bone = bm.resolve_root_bone(target.names)
    if mode is None:
        mode = bm.root_motion if root_bone is not None else "none"
    if mode == "ground" and root_bone is None:
        raise KinectSynthError(f"ground root motion on {obj.name!r}: bone map {bm.name!r} names no root bone the "
                               f"armature has" + (f" (looked for {bm.root_bone!r})" if bm.root_bone else
                                                  "; give one as 'root_bone' in a bone map file"))
    return TargetPlan("bones", mode, bm, mapping, target, root_bone)


def bake_retargeted(obj, motion, action_name: str | None = None, bone_map=None, frame_start: int = 1,
                    fps: float | None = None, assign: bool = True, fake_user: bool = True,
                    root_motion="auto", onto="auto") -> BakeResult:
    """Retarget an engine :class:`Motion` onto armature ``obj`` and bake it as a new Action.

    ``root_motion``: "auto" (the bone map's default: ground root motion for the Unreal mannequin
    when it has its ``root`` bone), "none" or "ground" (the bone map's ``root_bone`` carries the
    ground-plane translation and heading, the pelvis the rest).
    ``onto``: "bones" keys the mapped bones; "controls" keys a generated Rigify rig's FK controls
    (:func:`bake_rigify_controls`); "auto" picks controls on a generated Rigify rig, else bones."""
    plan = plan_target(obj, bone_map, root_motion, onto)
    if plan.onto == "controls":
        return bake_rigify_controls(obj, motion, action_name, frame_start, fps, assign, fake_user,
                                    root_motion=plan.root_motion)
    if fps and motion.fps and abs(fps - motion.fps) > 1e-6:
        motion = motion.resampled(fps)
    if len(motion) == 0:
        raise KinectSynthError("nothing to bake: the take has no frames")
    bm, mapping, target, mode, root_bone = plan.bone_map, plan.mapping, plan.target, plan.root_motion, plan.root_bone
    res = retarget(motion, target, mapping, root_motion=mode, root_bone=root_bone,
                   copies=bm.resolve_copies(target.names))
    pb = obj.pose.bones
    curves = []
    for k, name in enumerate(res.bone_names):  # in each bone's own rotation mode
        curves += rotation_curves(pb[name], res.quats[:, k])
    for bone, loc in res.locations.items():
        path = f'pose.bones["{_escape(bone)}"].location'
        for i in range(3):
            curves.append((path, i, bone, loc[:, i]))
    if res.motion_bone is None and root_bone is not None and root_bone not in res.bone_names:
        # no root motion: key the ground-level root at rest, so it stays put whatever was on it before
        curves += rest_curves(pb, [root_bone], len(motion))
    keyed = set(res.bone_names) | set(res.locations) | ({root_bone} if root_bone else set())
    curves += rest_curves(pb, unkeyed_ancestors(obj, keyed), len(motion))
    curves += offset_curves(pb, sorted(keyed), curves, len(motion))
    frames = frame_start + np.arange(len(motion), dtype=np.float64)
    import bpy

    action = bpy.data.actions.new(action_name or (motion.name or "KinectSynthTake") + "_" + bm.name)
    action.use_fake_user = fake_user
    channels = ActionChannels(action, obj)
    write_keys(channels, curves, frames)
    action["kinect_synth_source"] = motion.source or motion.name
    action["kinect_synth_bone_map"] = bm.name
    action["kinect_synth_scale"] = float(res.scale)
    action["kinect_synth_root_motion"] = res.root_motion + (f":{res.motion_bone}" if res.motion_bone else "")
    kept = channels.assign(obj) if assign else None
    return BakeResult(action, int(frames[0]), int(frames[-1]), len(curves), kept)


def has_engine_bones(obj) -> bool:
    """True for an armature with the engine's joint names (the sample rig, or one made like it) or the CMU BVH
    names (Blender's BVH importer on a CMU file): the armatures a take is keyed on directly, as Live poses them."""
    from .convert import resolve_bone_names

    return not resolve_bone_names(obj.data.bones.keys())[1]


def take_target(obj, bone_map="AUTO", root_motion="AUTO", onto="AUTO") -> TargetPlan | None:
    """How :func:`bake_take` will key ``obj``: None straight onto an engine-named rig's bones, else the
    retarget's :class:`TargetPlan`; raises what would stop the bake (the panel checks it before it starts)."""
    if obj is None or obj.type != "ARMATURE":
        raise KinectSynthError("the target must be an armature object")
    check_animatable(obj)  # first: an engine-named linked rig takes the direct path, which checks nothing
    if bone_map == "ENGINE" and not has_engine_bones(obj):
        raise KinectSynthError(f"{obj.name!r} does not have the engine's joint names: pick a bone map")
    if has_engine_bones(obj) and bone_map in ("AUTO", "ENGINE", "", None):
        return None
    return plan_target(obj, None if bone_map == "AUTO" else bone_map, root_motion, onto)


def overridden_keys(obj, plan: TargetPlan | None) -> str | None:
    """What on ``obj`` overrides the keys a bake puts on its bones (:func:`.bake.overriding`'s report: an IK, a
    driver), or None; ``plan``: :func:`take_target`'s or :func:`plan_target`'s, None for an engine-named rig's
    bones.  The panel's Bake and the batch say it before they solve a take.  A Rigify rig's controls are
    solved with its constraints: nothing overrides those keys."""
    from .bake import overriding
    from .rig import bind_armature

    if plan is not None and plan.onto != "bones":
        return None
    bones = list(bind_armature(obj).bone_names if plan is None else plan.mapping)
    if plan is not None and plan.root_bone:
        bones.append(plan.root_bone)
    return overriding(obj, bones)


def foot_locked(obj, motion, plan: TargetPlan | None):
    """The take foot-locked for ``obj`` (``plan``: :func:`take_target`'s): on the legs of the character it goes
    on (:func:`core.retarget.foot_lock_on`), so that character's feet stay planted, not only the engine's."""
    from ..core.footlock import foot_lock
    from ..core.retarget import foot_lock_on

    if plan is None:  # keyed directly: the take's own skeleton
        return foot_lock(motion)[0]
    target, mapping = rigify_org_target(obj)[:2] if plan.onto == "controls" else (plan.target, plan.mapping)
    return foot_lock_on(motion, target, mapping)[0]


def bake_take(obj, motion, action_name: str, frame_start: int = 1, fps: float | None = None,
              world_space: bool = False, bone_map: str = "AUTO", foot_lock: bool = False, root_motion="AUTO",
              onto="AUTO"):
    """Bake a take onto any armature: directly on an engine-named rig, else retargeted through
    ``bone_map`` (a preset name, a JSON file, or AUTO to detect it from the bone names).  With
    ``foot_lock``, a foot-locked take is baked too (``<name>_footlock``, assigned) and the raw
    one kept beside it.  Returns the BakeResults, raw first.  (:func:`bake_take_steps` run to its end.)"""
    return run_steps(bake_take_steps(obj, motion, action_name, frame_start, fps, world_space, bone_map, foot_lock,
                                     root_motion, onto))


def bake_take_steps(obj, motion, action_name: str, frame_start: int = 1, fps: float | None = None,
                    world_space: bool = False, bone_map: str = "AUTO", foot_lock: bool = False, root_motion="AUTO",
                    onto="AUTO"):
    """:func:`bake_take` as a generator for the main thread, yielding ``(fraction, message)``: onto a generated
    Rigify rig's controls the solve goes a step at a time (:func:`bake_rigify_controls_steps`); the other bakes
    are written in bulk and take no steps.  Every take is solved before any Action is made, so closing the
    generator early (or an error) leaves no Action and the armature as it was.  Returns the BakeResults."""
    from .bake import bake_motion
    from .rig import out_of_edit_mode

    with out_of_edit_mode(obj):  # an armature in Edit Mode: its edits in its bones, its pose evaluated
        plan = take_target(obj, bone_map, root_motion, onto)
        takes = [(action_name, motion)]
        if foot_lock:
            takes.append((action_name + "_footlock", foot_locked(obj, motion, plan)))
        writes = []
        for k, (name, m) in enumerate(takes):
            if plan is None:
                writes.append(lambda name=name, m=m: bake_motion(obj, m, name, frame_start, fps=fps,
                                                                 world_space=world_space))
            elif plan.onto == "controls":
                label = "the foot-locked take: " if k else ""
                write = yield from _relay(
                    _rigify_solve_steps(obj, m, name, frame_start, fps, None, True, plan.root_motion, True),
                    lambda p, k=k, label=label: ((k + p[0]) / len(takes), label + p[1]))
                writes.append(write)
            else:
                writes.append(lambda name=name, m=m: bake_retargeted(
                    obj, m, name, bone_map=None if bone_map == "AUTO" else bone_map, frame_start=frame_start,
                    fps=fps, root_motion=root_motion, onto=onto))
        return [write() for write in writes]


# --- generated Rigify rigs: bake onto the FK controls ---------------------------------------------------------------

# On a generated Rigify rig the DEF- and ORG- bones are driven by constraints from the controls, so keys on
# them are overridden.  The take is retargeted onto the ORG- bones (the metarig's bones, what the rig deforms
# by) and solved onto the controls that drive them, with the limbs' IK/FK switches keyed to FK.  Each control
# is given the pose that puts its ORG bone where the retarget wants it; levels are solved top-down with the
# rig evaluated in between, so whatever Rigify does between a control and its ORG bone (MCH parents, follow
# switches, tweaks) is taken as the rig computes it.  The rig evaluated is a stripped copy (_RigProxy) holding
# only the bones the controls and ORG bones depend on: a full rig's depsgraph costs 10-25 ms per evaluation
# whatever changes, the copy's about 0.3 ms, and it is checked against the real rig after the solve.  The
# fingers need no evaluation (:func:`_solve_fingers`); with ground root motion the root control is posed first
# on every frame and the levels are solved under it.
RIGIFY_CONTROLS = (  # one level per tuple: (control, the ORG bone it places, keys its location | "aim")
    (("torso", "ORG-spine", True),),  # the whole body from the pelvis (the legs hang from it)
    (("spine_fk.002", "ORG-spine.003", "aim"),),  # swings the chest's base about the torso pivot
    (("spine_fk.003", "ORG-spine.003", False),),  # the chest
    (("neck", "ORG-spine.004", False), ("shoulder.L", "ORG-shoulder.L", False), ("shoulder.R", "ORG-shoulder.R", False),
     ("thigh_fk.L", "ORG-thigh.L", False), ("thigh_fk.R", "ORG-thigh.R", False)),
    (("head", "ORG-spine.006", False), ("upper_arm_fk.L", "ORG-upper_arm.L", False),
     ("upper_arm_fk.R", "ORG-upper_arm.R", False), ("shin_fk.L", "ORG-shin.L", False), ("shin_fk.R", "ORG-shin.R", False)),
    (("forearm_fk.L", "ORG-forearm.L", False), ("forearm_fk.R", "ORG-forearm.R", False),
     ("foot_fk.L", "ORG-foot.L", False), ("foot_fk.R", "ORG-foot.R", False)),
    (("hand_fk.L", "ORG-hand.L", False), ("hand_fk.R", "ORG-hand.R", False),
     ("toe_fk.L", "ORG-toe.L", False), ("toe_fk.R", "ORG-toe.R", False)),
)
# keyed at rest: the torso, the upper FK spine and the chest's FK control carry the spine (Rigify's lower FK
# spine bones would move the pelvis about the torso pivot, so they stay put; the middle of the spine bends as
# Rigify interpolates it)
RIGIFY_AT_REST = ("hips", "chest", "spine_fk", "spine_fk.001")
RIGIFY_SWITCHES = ("upper_arm_parent.L", "upper_arm_parent.R", "thigh_parent.L", "thigh_parent.R")  # IK_FK = 1: FK
# Fingers (Rigify's super_finger): each phalanx has an FK control f_index.01.L ... whose MCH bone copies its
# location and stretches to the next control's head, and the ORG/DEF phalanx copies that MCH bone; solved a
# phalanx level at a time after the hands.  The masters (rotation and curl by scale), the tips and the palm
# control are keyed at rest.  Where each ORG phalanx goes is the DEF-bone retarget's: the middle finger and the
# thumb from the engine's hand, fingers and thumb joints, index, ring and pinky copying the middle (the bone map's
# "copies", core.retarget).  A hand whose take has no finger motion (the source had no finger joints: the
# engine's hand, fingers and thumb at identity all through) keeps its fingers at the rig's rest.
RIGIFY_FINGERS = ("thumb", "f_index", "f_middle", "f_ring", "f_pinky")
RIGIFY_ROOT = "root"  # the rig's ground-level root control: ground root motion goes on it


def is_rigify_rig(obj) -> bool:
    """A generated Rigify human rig (controls, ORG- bones and the limbs' IK/FK switches)."""
    if obj is None or obj.type != "ARMATURE":
        return False
    names = set(obj.data.bones.keys())
    need = {c for level in RIGIFY_CONTROLS for c, o, _ in level} | {o for level in RIGIFY_CONTROLS for c, o, _ in level}
    return need <= names and all(n in obj.pose.bones and "IK_FK" in obj.pose.bones[n] for n in RIGIFY_SWITCHES)


def rigify_fingers(obj, sides="LR"):
    """The finger chains the rig has on ``sides``: [(side, [(control, ORG bone) per phalanx]), ...]."""
    names = set(obj.data.bones.keys())
    out = []
    for side in sides:
        for f in RIGIFY_FINGERS:
            chain = [(f"{f}.{k:02d}.{side}", f"ORG-{f}.{k:02d}.{side}") for k in (1, 2, 3)]
            chain = [(c, o) for c, o in chain if c in names and o in names]
            if chain:
                out.append((side, chain))
    return out


def rigify_finger_rest(obj, sides="LR"):
    """The finger controls keyed at rest: masters, tips and the palm control, those the rig has."""
    names = set(obj.data.bones.keys())
    out = []
    for side in sides:
        for f in RIGIFY_FINGERS:
            out += [n for n in (f"{f}.01_master.{side}", f"{f}.01.{side}.001") if n in names]
        if f"palm.{side}" in names:
            out.append(f"palm.{side}")
    return out


def take_has_fingers(motion, side: str, tol: float = 1e-5) -> bool:
    """True when the take moves the engine's hand, fingers or thumb joints of ``side`` ("L"/"R")."""
    from ..core.retarget import has_finger_motion

    return has_finger_motion(motion, side, tol)


def org_skeleton(obj, names) -> TargetSkeleton:
    """The ORG- bones ``names`` as a skeleton of their own: each bone's parent is its nearest ORG ancestor (a DEF-
    ancestor standing for its ORG- twin: the palms hang from DEF-hand), else the ORG bone whose tail meets its head
    (Rigify parents ORG- bones under MCH and tweak bones)."""
    bones = obj.data.bones
    names = [n for n in names if n in bones]
    keep = set(names)
    parent = {}
    for n in names:
        b, p = bones[n].parent, None
        while b is not None:
            if b.name in keep:
                p = b.name
                break
            if b.name.startswith("DEF-") and "ORG-" + b.name[4:] in keep:  # ORG-palm under DEF-hand: ORG-hand
                p = "ORG-" + b.name[4:]
                break
            b = b.parent
        if p is None:
            head = np.array(bones[n].head_local)
            best = min(((np.linalg.norm(np.array(bones[m].tail_local) - head), m) for m in names if m != n),
                       default=(1.0, None))
            if best[0] < 1e-3 * max(1.0, obj.data.bones[n].length * 10):
                p = best[1]
        parent[n] = p

    def depth(n, seen=()):
        p = parent[n]
        if p is None or p in seen:
            return 0
        return 1 + depth(p, seen + (n,))

    order = sorted(names, key=depth)
    index = {n: i for i, n in enumerate(order)}
    parents = [index[parent[n]] if parent[n] in index and index[parent[n]] < index[n] else -1 for n in order]
    heads = np.array([tuple(bones[n].head_local) for n in order])
    tails = np.array([tuple(bones[n].tail_local) for n in order])
    rest = np.array([[list(r) for r in bones[n].matrix_local.to_3x3()] for n in order])
    return TargetSkeleton(order, parents, heads, tails, rest, name=obj.name)


_BONE_PATH = re.compile(r'pose\.bones\["((?:[^"\\]|\\.)*)"\]')
_CUSTOM_PROP = re.compile(r'\["(?:[^"\\]|\\.)*"\]$')


def _unescape(s: str) -> str:
    return re.sub(r"\\(.)", r"\1", s)


def _constant_driver(d) -> bool:
    """A driver that reads only custom properties (or nothing): constant while the bake poses the controls."""
    for v in d.driver.variables:
        if v.type != "SINGLE_PROP":
            return False
        for tg in v.targets:
            if tg.data_path and not _CUSTOM_PROP.search(tg.data_path):
                return False
    return True


class _RigProxy:
    """A stripped copy of a generated rig for the solve: only the bones the solved controls and ORG bones
    depend on (parents, constraint targets and driver inputs, transitively), in a scene of its own.

    Rigify's depsgraph has thousands of nodes (about 700 bones) and costs 10-25 ms per evaluation however
    little changes; the copy has about 75 bones and evaluates in under half a millisecond, with the same
    constraints and drivers, so it computes the same matrices (checked against the real rig after the
    solve).  Constraints at zero influence whose drivers read only custom properties (the IK halves of the
    IK/FK switches, held at FK during the bake) are dropped first: Blender skips them anyway."""

    def __init__(self, obj, needed):
        self.obj = self.scene = None
        try:
            self._build(obj, needed)
        except BaseException:
            self.remove()
            raise

    def _build(self, obj, needed):
        import bpy

        depsgraph = bpy.context.evaluated_depsgraph_get()
        ev = obj.evaluated_get(depsgraph)
        self.scene = bpy.data.scenes.new("KinectSynth_rigify_solve")
        self.view_layer = self.scene.view_layers[0]
        cp = obj.copy()
        self.obj = cp
        if cp.override_library is not None:  # a linked character's override: the copy is a plain local object
            cp.make_local(clear_liboverride=True)
        cp.data = obj.data.copy()  # (the armature of an override is the linked one: its copy is local)
        self.scene.collection.objects.link(cp)
        ad = cp.animation_data
        if ad is not None:
            ad.action = None
        drivers = {d.data_path: d for d in ad.drivers} if ad is not None else {}
        pb = cp.pose.bones
        for b in pb:
            for c in list(b.constraints):
                path = f'pose.bones["{_escape(b.name)}"].constraints["{_escape(c.name)}"].influence'
                d = drivers.get(path)
                if ev.pose.bones[b.name].constraints[c.name].influence == 0.0 and (d is None or _constant_driver(d)):
                    if d is not None:
                        ad.drivers.remove(d)
                        del drivers[path]
                    b.constraints.remove(c)
        by_bone = {}
        for path, d in drivers.items():
            m = _BONE_PATH.match(path)
            if m:
                by_bone.setdefault(_unescape(m.group(1)), []).append(d)
        keep, todo = set(), list(needed)
        while todo:
            n = todo.pop()
            if n in keep or n not in pb:
                continue
            keep.add(n)
            b = pb[n]
            if b.parent is not None:
                todo.append(b.parent.name)
            for c in b.constraints:
                for t_attr, s_attr in (("target", "subtarget"), ("pole_target", "pole_subtarget")):
                    if getattr(c, t_attr, None) == cp and getattr(c, s_attr, ""):
                        todo.append(getattr(c, s_attr))
                for tg in getattr(c, "targets", ()):
                    if tg.target == cp and tg.subtarget:
                        todo.append(tg.subtarget)
            for d in by_bone.get(n, ()):
                for v in d.driver.variables:
                    for tg in v.targets:
                        if tg.id == cp:
                            if tg.bone_target:
                                todo.append(tg.bone_target)
                            m = _BONE_PATH.search(tg.data_path or "")
                            if m:
                                todo.append(_unescape(m.group(1)))
        if ad is not None:
            for path, d in drivers.items():
                m = _BONE_PATH.match(path)
                if m is None or _unescape(m.group(1)) not in keep:
                    ad.drivers.remove(d)
        if cp.data.animation_data is not None:  # B-bone drivers of the deformation bones
            for d in list(cp.data.animation_data.drivers):
                m = re.match(r'bones\["((?:[^"\\]|\\.)*)"\]', d.data_path)
                if m is None or _unescape(m.group(1)) not in keep:
                    cp.data.animation_data.drivers.remove(d)
        with bpy.context.temp_override(scene=self.scene, view_layer=self.view_layer, active_object=cp, object=cp,
                                       selected_objects=[cp], selected_editable_objects=[cp]):
            self.view_layer.objects.active = cp
            bpy.ops.object.mode_set(mode="EDIT")
            try:
                eb = cp.data.edit_bones
                for b in list(eb):
                    if b.name not in keep:
                        eb.remove(b)
            finally:
                bpy.ops.object.mode_set(mode="OBJECT")
        self.bones = len(cp.data.bones)

    def remove(self):
        import bpy

        if self.obj is not None:
            data = self.obj.data
            if self.obj.mode != "OBJECT" and self.scene is not None:
                with bpy.context.temp_override(scene=self.scene, view_layer=self.scene.view_layers[0],
                                               active_object=self.obj, object=self.obj):
                    bpy.ops.object.mode_set(mode="OBJECT")
            bpy.data.objects.remove(self.obj)
            if data is not None and data.users == 0:
                bpy.data.armatures.remove(data)
            self.obj = None
        if self.scene is not None:
            bpy.data.scenes.remove(self.scene)
            self.scene = None


def _inv(M):
    """Inverse of an affine 4x4 matrix (pose matrices: rotation, scale, translation), in plain floats: a tiny
    matrix costs less this way than through LAPACK."""
    (a, b, c, x), (d, e, f, y), (g, h, i, z) = M[:3].tolist()
    A, B, C = e * i - f * h, f * g - d * i, d * h - e * g
    r = 1.0 / (a * A + b * B + c * C)
    m = [[A * r, (c * h - b * i) * r, (b * f - c * e) * r],
         [B * r, (a * i - c * g) * r, (c * d - a * f) * r],
         [C * r, (b * g - a * h) * r, (a * e - b * d) * r]]
    return np.array([row + [-(row[0] * x + row[1] * y + row[2] * z)] for row in m] + [[0.0, 0.0, 0.0, 1.0]])


def _rots(M):
    """The nearest rotations (polar factors) of a stack of (..., 3+, 3+) matrices."""
    u, _, vt = np.linalg.svd(M[..., :3, :3])
    return u @ vt


class _Pose:
    """Bulk access to an armature's pose: every bone's evaluated matrix in one foreach_get, the bases of the
    solved controls set in one foreach_set per channel."""

    def __init__(self, obj):
        self.obj = obj
        self.pb = obj.pose.bones
        n = len(self.pb)
        self.index = {b.name: i for i, b in enumerate(self.pb)}
        self._m = np.empty(n * 16, dtype=np.float32)
        self.quat = np.empty(n * 4, dtype=np.float32)
        self.loc = np.empty(n * 3, dtype=np.float32)
        self.pb.foreach_get("rotation_quaternion", self.quat)
        self.pb.foreach_get("location", self.loc)
        self.quat = self.quat.reshape(n, 4)
        self.loc = self.loc.reshape(n, 3)

    def evaluate(self, view_layer):
        self.pb.foreach_set("rotation_quaternion", self.quat.ravel())
        self.pb.foreach_set("location", self.loc.ravel())
        self.obj.update_tag()
        view_layer.update()
        self.pb.foreach_get("matrix", self._m)
        self.matrices = self._m.reshape(-1, 4, 4).transpose(0, 2, 1).astype(np.float64)  # stored column-major

    def matrix(self, name):
        return self.matrices[self.index[name]]


def run_steps(steps):
    """Run a step generator (:func:`bake_rigify_controls_steps`, ...) to its end; its return value."""
    try:
        while True:
            next(steps)
    except StopIteration as stop:
        return stop.value


def _relay(steps, show):
    """``yield from steps``, each value it yields passed through ``show``; closing this closes ``steps``."""
    try:
        while True:
            try:
                value = next(steps)
            except StopIteration as stop:
                return stop.value
            yield show(value)
    finally:
        steps.close()


def _solve_levels(obj, view_layer, desired, T, levels=RIGIFY_CONTROLS, fixed=None, record=()):
    """Solve the FK controls frame by frame, level by level on the evaluated rig ``obj``: each control gets the
    pose that puts its ORG bone where ``desired(o, t)`` wants it (rotation only, the torso also its location),
    the rig evaluated between levels.  ``fixed`` ({bone: (quats (T, 4), locations (T, 3))}, the root control
    with ground root motion) is posed first on every frame and the levels solved under it.  Returns the
    controls' quaternions and locations per frame (the fixed bones' included), the worst ORG errors and, for
    the frames in ``record``, the solved rig's control and ORG matrices."""
    return run_steps(_solve_levels_steps(obj, view_layer, desired, T, levels, fixed, record))


def _solve_levels_steps(obj, view_layer, desired, T, levels=RIGIFY_CONTROLS, fixed=None, record=()):
    """:func:`_solve_levels` a level of a frame at a time: a generator yielding the number of frames solved so
    far after each evaluation of the rig, returning what :func:`_solve_levels` returns.  Between two steps it
    holds only its own arrays (every step sets the whole pose before it evaluates), so the solve is the same
    however it is sliced."""
    from ..core.jointmap import swing
    from ..core.rotations import matrix_to_quat

    fixed = fixed or {}
    pose = _Pose(obj)
    controls = [c for level in levels for c, _, _ in level]
    orgs = [o for level in levels for _, o, _ in level]
    quats = {c: np.empty((T, 4)) for c in controls}
    locs = {c: np.empty((T, 3)) for level in levels for c, _, loc in level if loc is True}
    for c, (q, v) in fixed.items():
        quats[c], locs[c] = np.asarray(q, dtype=np.float64), np.asarray(v, dtype=np.float64)
    basis = {c: np.eye(4) for c in controls}  # the controls start at rest (the caller resets them)
    for c in controls:
        pose.quat[pose.index[c]] = (1.0, 0.0, 0.0, 0.0)
        pose.loc[pose.index[c]] = 0.0
    fixed_rows = [(pose.index[c], q, v) for c, (q, v) in fixed.items()]
    worst_p = worst_r = 0.0
    err_p, err_r = {}, {}
    recorded = {}
    record = set(record)
    solved = [pose.index[n] for n in _solved_bones(levels)]
    org_rows = [pose.index[o] for o in orgs]
    for t in range(T):
        for i, q, v in fixed_rows:
            pose.quat[i] = q[t]
            pose.loc[i] = v[t]
        for level in levels:
            pose.evaluate(view_layer)
            yield t
            Bs = []
            for c, o, with_loc in level:
                Mc, Mo, D = pose.matrix(c), pose.matrix(o), desired(o, t)
                if with_loc == "aim":  # swing the control about its head so o's head lands on its place
                    S = np.eye(4)
                    S[:3, :3] = swing(Mo[:3, 3] - Mc[:3, 3], D[:3, 3] - Mc[:3, 3])
                    S[:3, 3] = Mc[:3, 3] - S[:3, :3] @ Mc[:3, 3]
                    target = S @ Mc
                else:
                    target = D @ _inv(Mo) @ Mc  # the control where it puts o right
                Bs.append(basis[c] @ _inv(Mc) @ target)
            Bs = np.array(Bs)
            R = _rots(Bs)
            q = matrix_to_quat(R)
            for k, (c, o, with_loc) in enumerate(level):
                new = np.eye(4)
                new[:3, :3] = R[k]
                i = pose.index[c]
                pose.quat[i] = q[k]
                if with_loc is True:
                    new[:3, 3] = Bs[k, :3, 3]
                    pose.loc[i] = Bs[k, :3, 3]
                basis[c] = new
        pose.evaluate(view_layer)
        for c in controls:
            i = pose.index[c]
            quats[c][t] = pose.quat[i]
            if c in locs and c not in fixed:
                locs[c][t] = pose.loc[i]
        D = np.array([desired(o, t) for o in orgs])
        M = pose.matrices[org_rows]
        dp = np.linalg.norm(D[:, :3, 3] - M[:, :3, 3], axis=1)
        cosang = (np.einsum("kij,kij->k", _rots(D), _rots(M)) - 1) / 2
        dr = np.degrees(np.arccos(np.clip(cosang, -1, 1)))
        for o, e, r in zip(orgs, dp, dr):
            err_p[o] = max(err_p.get(o, 0.0), float(e))
            err_r[o] = max(err_r.get(o, 0.0), float(r))
        if t in record:
            recorded[t] = pose.matrices[solved].copy()
        yield t + 1
    body = {o for level in RIGIFY_CONTROLS for _, o, _ in level}
    worst_p = max((e for o, e in err_p.items() if o in body), default=0.0)
    worst_r = max((e for o, e in err_r.items() if o in body), default=0.0)
    return quats, locs, worst_p, worst_r, err_p, recorded, err_r


def _solved_bones(levels=RIGIFY_CONTROLS):
    return [n for level in levels for c, o, _ in level for n in (c, o)]


def _solve_fingers(rest, chains, want_rel):
    """The finger FK controls' rotations, in closed form: with the masters, tips and palm control at rest each
    chain below the hand is plain FK (control -> MCH drv bone at rest -> next control), so each control's pose
    basis follows from where its ORG phalanx must be relative to the hand.  ``rest``: armature-space matrices
    of the hands, controls and ORG phalanges evaluated with every control at rest; ``chains``: [(side,
    [(control, ORG), ...]), ...]; ``want_rel(o)``: (T, 4, 4) where ORG bone o must be relative to its side's
    ORG-hand.  A phalanx's ORG bone aims at the next control's head (Rigify's stretch-to), so it takes the
    control's swing exactly; the first phalanx's roll is Rigify's own (the palm's), not the control's."""
    return run_steps(_solve_fingers_steps(rest, chains, want_rel))


def _solve_fingers_steps(rest, chains, want_rel):
    """:func:`_solve_fingers` a phalanx at a time (a generator yielding None after each, a few milliseconds per
    thousand frames), returning what it returns."""
    from ..core.rotations import matrix_to_quat

    out = {}
    for side, chain in chains:
        hand = np.linalg.inv(rest[f"ORG-hand.{side}"])
        prev = None  # the previous control's achieved matrix, relative to the hand (T, 4, 4)
        prev_rest = None
        for c, o in chain:
            C0 = rest[c]
            org_in_c = np.linalg.inv(C0) @ rest[o]  # the ORG bone in its control's frame (rigid at rest)
            parent = (hand @ C0) if prev is None else (np.linalg.inv(prev_rest) @ C0)  # control at rest, in its
            target = want_rel(o) @ np.linalg.inv(org_in_c)  # chain parent's frame; the control wanted (hand frame)
            base = parent[None] if prev is None else prev @ parent
            B = np.linalg.inv(base) @ target
            R = _rots(B)
            out[c] = matrix_to_quat(R)
            M = base.copy() if prev is not None else np.broadcast_to(base, target.shape).copy()
            Rb = np.zeros_like(target)
            Rb[..., :3, :3] = R
            Rb[..., 3, 3] = 1.0
            prev, prev_rest = M @ Rb, C0
            yield
    return out


def _matrices(obj, names):
    pb = obj.pose.bones
    return np.array([np.array(pb[n].matrix) for n in names])


def _pose_controls(obj, quats, locs, t):
    pb = obj.pose.bones
    for c, q in quats.items():
        pb[c].rotation_quaternion = q[t]
    for c, v in locs.items():
        pb[c].location = v[t]


_CHANNELS = ("rotation_quaternion", "rotation_euler", "rotation_axis_angle", "location", "scale")


def _show_for_solve(obj, scene, view_layer):
    """The rig evaluated in ``view_layer``, in its pose, while its controls are solved: disabled in viewports, or
    only in collections disabled or excluded there, it is not (the solve read a pose that did not follow it: toes
    turned about, solved on the real rig at three times the cost), and in Rest Position its pose is not (the keys
    metres off).  It is enabled, in Pose Position and, where its collections keep it out, linked into the scene's
    own collection meanwhile; returns the function that puts it back as it was."""
    hidden, position = obj.hide_viewport, obj.data.pose_position
    if position != "POSE":
        try:
            obj.data.pose_position = "POSE"
        except (AttributeError, RuntimeError, TypeError):  # linked armature data
            raise KinectSynthError(f"{obj.name!r} is in Rest Position: set its armature to Pose Position for the "
                                   f"bake") from None
    if hidden:
        obj.hide_viewport = False
    linked = not obj.visible_get(view_layer=view_layer) and not obj.hide_get(view_layer=view_layer)
    if linked:
        scene.collection.objects.link(obj)

    def unshow():
        if linked:
            scene.collection.objects.unlink(obj)
        if hidden:
            obj.hide_viewport = True
        if position != "POSE":
            obj.data.pose_position = position

    return unshow


def _pose_channels(b):
    """A pose bone's rotation mode and raw channel values (restored exactly by :func:`_set_pose_channels`)."""
    return b.rotation_mode, [tuple(getattr(b, c)) for c in _CHANNELS]


def _set_pose_channels(b, channels):
    mode, values = channels
    b.rotation_mode = mode  # first: changing the mode converts the rotation, which is then set as it was
    for c, v in zip(_CHANNELS, values):
        setattr(b, c, v)


def rigify_root_path(obj, motion, P_pelvis, root=RIGIFY_ROOT):
    """Ground root motion for the rig's root control, as :func:`core.retarget.retarget` does it for a root bone:
    the root slides on its ground level under the pelvis and turns with the body's heading; its pose basis
    (quaternions (T, 4), locations (T, 3)) from the pelvis' path ``P_pelvis`` (T, 3), in armature space turned
    :func:`upright` (as :func:`rigify_org_target`'s skeleton is)."""
    from ..core.naming import JOINT_INDEX
    from ..core.rotations import heading_of, matrix_to_quat, yaw_matrix

    bones = obj.data.bones
    if root not in bones:
        raise KinectSynthError(f"ground root motion on {obj.name!r}: the rig has no {root!r} control")
    _, G = motion.skeleton.fk(motion.root_pos, motion.rotvecs, return_rotations=True)
    yaw = yaw_matrix(np.unwrap(heading_of(G[:, JOINT_INDEX["root"]])))
    U = upright(obj)
    h_root = U @ np.array(bones[root].head_local)
    R_rest = U @ np.array([list(r) for r in bones[root].matrix_local.to_3x3()])
    off = yaw @ (U @ np.array(bones["ORG-spine"].head_local) - h_root)
    P_r = P_pelvis - off
    P_r[:, 2] = h_root[2]  # the root stays on its ground level
    from ..core.retarget import continuous_quats

    q = continuous_quats(matrix_to_quat(R_rest.T[None] @ yaw @ R_rest[None]))
    return q, (P_r - h_root) @ R_rest  # the root control has no parent: basis = B^T g B, B^T (p - head)


def check_rigify_controls(obj, root_motion="none") -> str:
    """That ``obj``'s FK controls can be keyed with ``root_motion``; the root motion mode ("none" for auto)."""
    check_animatable(obj)
    if not is_rigify_rig(obj):
        raise KinectSynthError(f"{obj.name!r} is not a generated Rigify rig (no FK controls and IK/FK switches)")
    mode = root_motion_mode(root_motion) or "none"
    if mode == "ground" and RIGIFY_ROOT not in obj.data.bones:
        raise KinectSynthError(f"ground root motion on {obj.name!r}: the rig has no {RIGIFY_ROOT!r} control")
    return mode


def bake_rigify_controls(obj, motion, action_name: str | None = None, frame_start: int = 1,
                         fps: float | None = None, assign: bool = True, fake_user: bool = True,
                         report: dict | None = None, proxy: bool = True, root_motion: str = "none",
                         fingers: bool = True) -> BakeResult:
    """Retarget an engine take onto a generated Rigify rig's FK controls (IK/FK switches keyed to FK).

    The controls are solved level by level on the evaluated rig.  With ``proxy`` (the default) that rig is a
    stripped copy (:class:`_RigProxy`, the same constraints on the bones the controls and ORG bones depend on,
    about 30 times cheaper to evaluate), checked against the real rig on a few frames after the solve; if it
    differs (or cannot be made) the solve runs on the real rig.  ``proxy=False`` solves on the real rig.

    ``root_motion``: "none" keys the rig's ``root`` control at rest; "ground" puts the body's ground-plane path
    and heading on it (it slides on the ground and turns about Z) and the torso carries the rest, so every
    bone lands where it would without root motion.  ``fingers``: the finger FK controls follow the take's
    hands, fingers and thumbs (where the take has them; else, and with False, they are keyed at rest).

    ``report`` (a dict) gets the solve's worst ORG bone position (m) and rotation (degrees) error over the body,
    per ORG bone ``position_errors`` / ``rotation_errors``, ``finger_position_error`` and the finger sides
    solved, and ``solved_on`` ("proxy" or "rig") with ``proxy_mismatch`` (the worst difference, m, between
    the proxy's and the real rig's matrices on the checked frames).

    This runs :func:`bake_rigify_controls_steps` to its end in one call (scripts, the batch, background)."""
    return run_steps(bake_rigify_controls_steps(obj, motion, action_name, frame_start, fps, assign, fake_user,
                                                report, proxy, root_motion, fingers))


def bake_rigify_controls_steps(obj, motion, action_name: str | None = None, frame_start: int = 1,
                               fps: float | None = None, assign: bool = True, fake_user: bool = True,
                               report: dict | None = None, proxy: bool = True, root_motion: str = "none",
                               fingers: bool = True):
    """:func:`bake_rigify_controls` a step at a time, for the panel's Bake (which must not block Blender's UI): a
    generator to drive on the main thread (it uses bpy), yielding ``(fraction, message)`` after each
    evaluation of the rig (a fraction of a millisecond on the stripped copy, 10-25 ms on the real rig) and
    returning the :class:`BakeResult`; the keys are those of :func:`bake_rigify_controls`, however the steps
    are spread out.  Closed before its end (``close()``: Esc) or failing, it leaves the rig as it was (pose,
    IK/FK switches, Action), removes its copy of the rig and makes no Action: the Action is made after the
    last step, in the same step that returns."""
    write = yield from _rigify_solve_steps(obj, motion, action_name, frame_start, fps, report, proxy, root_motion,
                                           fingers)
    return write(assign, fake_user)


def rigify_org_target(obj):
    """What a generated Rigify rig's take is retargeted onto before its controls are solved: the ORG skeleton
    (mapped bones, every finger bone and palm: unmapped ones follow their parent, as on DEF bones), the
    rigify bone map on it and its copies (index, ring and pinky copy the middle finger); the skeleton turned
    :func:`upright`, as :func:`read_target`'s."""
    org = BoneMap_with_prefix(load_bone_map("rigify"), "ORG-")
    mapping, _ = org.resolve(obj.data.bones.keys())
    finger_orgs = [o for _, ch in rigify_fingers(obj) for _, o in ch]
    palms = [n for n in obj.data.bones.keys() if n.startswith("ORG-palm.")]
    skel = org_skeleton(obj, list(mapping) + [n for n in palms + finger_orgs if n not in mapping]).turned(upright(obj))
    mapping = {b: j for b, j in mapping.items() if b in skel.index}
    copies = {c: src for c, src in org.resolve_copies(obj.data.bones.keys()).items()
              if c in skel.index and src in mapping}
    return skel, mapping, copies


def _rigify_solve_steps(obj, motion, action_name, frame_start, fps, report, proxy, root_motion, fingers):
    """The solve of :func:`bake_rigify_controls_steps`, returning ``write(assign, fake_user)``, which makes the
    Action (a bake of several takes solves them all before it writes any)."""
    import bpy
    from mathutils import Matrix

    from ..core.retarget import target_fk

    root_motion = check_rigify_controls(obj, root_motion)
    if fps and motion.fps and abs(fps - motion.fps) > 1e-6:
        motion = motion.resampled(fps)
    if len(motion) == 0:
        raise KinectSynthError("nothing to bake: the take has no frames")
    finger_sides = "".join(side for side in "LR" if fingers and take_has_fingers(motion, side)
                           and rigify_fingers(obj, side))
    levels = RIGIFY_CONTROLS
    chains = rigify_fingers(obj, finger_sides)
    skel, mapping, copies = rigify_org_target(obj)
    res = retarget(motion, skel, mapping, root_motion="none", copies=copies)
    P = target_fk(skel, res)
    idx = skel.index
    T = len(motion)

    placed = sorted({o for level in levels for _, o, _ in level} | {o for _, ch in chains for _, o in ch},
                    key=idx.get)
    rows = [idx[o] for o in placed]
    want = np.zeros((T, len(placed), 4, 4))  # every solved ORG bone's armature-space matrix per frame
    want[..., :3, :3] = res.world_rotations[:, rows] @ skel.rest[rows]
    want[..., :3, 3] = P[:, rows]
    want[..., 3, 3] = 1.0
    U = upright(obj)
    if not np.array_equal(U, np.eye(3)):  # the skeleton was turned upright: back into the rig's armature space
        want[..., :3, :] = U.T @ want[..., :3, :]
    slot = {o: k for k, o in enumerate(placed)}

    def desired(o, t):
        return want[t, slot[o]]

    def solving(where):
        return lambda t: (0.9 * t / T, f"solving the Rigify controls{where} {t}/{T}")

    fixed = {}
    if root_motion == "ground":
        fixed[RIGIFY_ROOT] = rigify_root_path(obj, motion, P[:, idx["ORG-spine"]])
    yield 0.0, "retargeting the take onto the Rigify rig"  # (nothing changed yet: closing here leaves no trace)
    pb = obj.pose.bones
    controls = [c for level in levels for c, _, _ in level]
    finger_controls = [c for _, ch in chains for c, _ in ch]
    at_rest = list(RIGIFY_AT_REST) + rigify_finger_rest(obj)
    at_rest += [c for side, ch in rigify_fingers(obj) if side not in finger_sides for c, _ in ch]
    if root_motion != "ground" and RIGIFY_ROOT in pb:
        at_rest.append(RIGIFY_ROOT)
    reset = controls + finger_controls + list(fixed) + at_rest
    saved_action = obj.animation_data.action if obj.animation_data else None
    saved_nla = obj.animation_data.use_nla if obj.animation_data else None
    if obj.animation_data:  # the solve poses the rig itself: no Action, and no NLA strip (a take pushed down)
        obj.animation_data.action = None
        obj.animation_data.use_nla = False
    saved_switch = {n: pb[n]["IK_FK"] for n in RIGIFY_SWITCHES}
    saved_channels = {n: _pose_channels(pb[n]) for n in reset}  # restored exactly, rotation modes included
    saved_slot = getattr(obj.animation_data, "action_slot", None) if saved_action is not None else None
    vl = bpy.context.view_layer
    rig_proxy = None
    solved_on, mismatch, proxy_error, proxy_bones = "rig", None, None, None
    unshow = None
    try:
        unshow = _show_for_solve(obj, bpy.context.scene, vl)
        for n in controls + finger_controls + list(fixed) + list(RIGIFY_AT_REST):
            pb[n].rotation_mode = "QUATERNION"
        for n in reset:
            pb[n].matrix_basis = Matrix.Identity(4)
        for n in RIGIFY_SWITCHES:
            pb[n]["IK_FK"] = 1.0
        obj.update_tag()
        vl.update()
        check = sorted({int(round(x)) for x in np.linspace(0, T - 1, min(T, 4))})
        finger_q = {}
        if chains:  # closed form, from the rig at rest (every control reset above)
            rest = {n: np.array(pb[n].matrix) for n in {f"ORG-hand.{s}" for s, _ in chains}
                    | {n for _, ch in chains for co in ch for n in co}}
            hands = {o: f"ORG-hand.{s}" for s, ch in chains for _, o in ch}
            finger_q = yield from _relay(
                _solve_fingers_steps(rest, chains, lambda o: np.linalg.inv(want[:, slot[hands[o]]]) @ want[:, slot[o]]),
                lambda _: (0.0, "solving the Rigify finger controls"))
        yield (0.0, "copying the rig for the Rigify solve") if proxy else solving(" on the rig")(0)
        sol = None
        if proxy:
            try:
                rig_proxy = _RigProxy(obj, set(controls) | set(fixed) | set(RIGIFY_AT_REST) | set(_solved_bones(levels))
                                      | set(RIGIFY_SWITCHES))
            except Exception as e:  # a rig the copy cannot be stripped like this: solve on the rig itself
                proxy_error = f"{type(e).__name__}: {e}"
                if rig_proxy is not None:
                    rig_proxy.remove()
                rig_proxy = None
        if rig_proxy is not None:
            proxy_bones = rig_proxy.bones
            sol = yield from _relay(_solve_levels_steps(rig_proxy.obj, rig_proxy.view_layer, desired, T, levels, fixed,
                                                        record=check), solving(""))
            names = _solved_bones(levels)
            mismatch = 0.0
            for k, t in enumerate(check):  # the real rig, posed by the proxy's solution, is where the proxy was
                _pose_controls(obj, sol[0], sol[1], t)
                obj.update_tag()
                vl.update()
                mismatch = max(mismatch, float(np.abs(_matrices(obj, names) - sol[5][t]).max()))
                yield 0.9 + 0.05 * (k + 1) / len(check), "checking the Rigify solve on the rig"
            for n in controls + list(fixed):
                pb[n].matrix_basis = Matrix.Identity(4)
            size = max(1.0, max(float(np.abs(m[:, :3, 3]).max()) for m in sol[5].values()))
            if mismatch > 1e-5 * size:  # float32 round-off is about 1e-6 of the rig's size
                sol = None
            else:
                solved_on = "proxy"
        if sol is None:
            sol = yield from _relay(_solve_levels_steps(obj, vl, desired, T, levels, fixed), solving(" on the rig"))
        finger_err = {}
        if chains:  # the fingers on the real rig, posed with the body: each ORG phalanx against the take,
            for k, t in enumerate(check):  # relative to the hand the rig reached
                _pose_controls(obj, {**sol[0], **{c: q for c, q in finger_q.items()}}, sol[1], t)
                obj.update_tag()
                vl.update()
                for side, ch in chains:
                    H = np.array(pb[f"ORG-hand.{side}"].matrix)
                    Dh = want[t, slot[f"ORG-hand.{side}"]]
                    for _, o in ch:
                        D = H @ _inv(Dh) @ want[t, slot[o]]
                        M = np.array(pb[o].matrix)
                        ang = np.degrees(np.arccos(np.clip((np.trace(_rots(D) @ _rots(M).T) - 1) / 2, -1, 1)))
                        aim = np.degrees(np.arccos(np.clip(D[:3, 1] @ M[:3, 1] / np.linalg.norm(D[:3, 1])
                                                           / np.linalg.norm(M[:3, 1]), -1, 1)))
                        e = (float(np.linalg.norm(D[:3, 3] - M[:3, 3])), float(ang), float(aim))
                        finger_err[o] = tuple(max(a, b) for a, b in zip(finger_err.get(o, (0, 0, 0)), e))
                yield 0.95 + 0.05 * (k + 1) / len(check), "checking the fingers on the rig"
    finally:
        try:
            if rig_proxy is not None:
                rig_proxy.remove()
            for n, channels in saved_channels.items():  # the keys go in each control's own rotation mode
                _set_pose_channels(pb[n], channels)
            for n, v in saved_switch.items():
                pb[n]["IK_FK"] = v
            if saved_nla is not None:
                obj.animation_data.use_nla = saved_nla
            if saved_action is not None:
                ad = obj.animation_data
                ad.action = saved_action
                if saved_slot is not None and ad.action_slot != saved_slot:
                    ad.action_slot = saved_slot
            if unshow is not None:
                unshow()
            obj.update_tag()
        except ReferenceError:  # another file was loaded under a cancelled panel bake: nothing left to restore
            pass
    quats, locs, worst_p, worst_r, err_p, _, err_r = sol
    if report is not None:
        report.update(position_error=worst_p, rotation_error_deg=worst_r, controls=controls, scale=res.scale,
                      position_errors=err_p, rotation_errors=err_r, solved_on=solved_on, proxy_mismatch=mismatch,
                      proxy_error=proxy_error, proxy_bones=None if proxy_bones is None else proxy_bones,
                      finger_sides=finger_sides, root_motion=root_motion, finger_errors=finger_err,
                      finger_position_error=max((e[0] for e in finger_err.values()), default=None),
                      finger_aim_error_deg=max((e[2] for e in finger_err.values()), default=None))

    def write(assign=True, fake_user=True):
        from ..core.retarget import continuous_quats

        curves = []
        all_quats = {**quats, **finger_q}
        for c in controls + finger_controls + list(fixed):
            curves += rotation_curves(pb[c], continuous_quats(all_quats[c]))
        for c, v in locs.items():
            path = f'pose.bones["{_escape(c)}"].location'
            for i in range(3):
                curves.append((path, i, c, v[:, i]))
        curves += rest_curves(pb, at_rest, T)
        curves += offset_curves(pb, controls + finger_controls + list(fixed), curves, T)
        for n in RIGIFY_SWITCHES:
            curves.append((f'pose.bones["{_escape(n)}"]["IK_FK"]', 0, n, np.ones(T)))
        frames = frame_start + np.arange(T, dtype=np.float64)
        action = bpy.data.actions.new(action_name or (motion.name or "KinectSynthTake") + "_rigify")
        action.use_fake_user = fake_user
        channels = ActionChannels(action, obj)
        write_keys(channels, curves, frames)
        action["kinect_synth_source"] = motion.source or motion.name
        action["kinect_synth_bone_map"] = "rigify"
        action["kinect_synth_scale"] = float(res.scale)
        action["kinect_synth_rigify_controls"] = True
        action["kinect_synth_root_motion"] = root_motion + (f":{RIGIFY_ROOT}" if fixed else "")
        kept = channels.assign(obj) if assign else None
        return BakeResult(action, int(frames[0]), int(frames[-1]), len(curves), kept)

    return write


def BoneMap_with_prefix(bm, prefix):
    """A copy of a bone map that resolves only ``prefix`` + name (Rigify's ORG- layer)."""
    from dataclasses import replace

    return replace(bm, prefixes=(prefix,))
