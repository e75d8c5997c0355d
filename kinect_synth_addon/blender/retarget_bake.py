"""Bake an engine take onto the user's own armature through a bone map.

Reads the armature's rest pose (``bone.matrix_local``, ``head_local``,
``tail_local``), lets :mod:`core.retarget` do the maths, and writes every
key in bulk through :mod:`.bake` (``ActionChannels`` + ``write_keys``): one
quaternion per mapped bone per frame plus the root bone's location, as plain
keyframes (no constraints are added).

A linked character must have a library override (Object > Library Override >
Make): keys go on the override's own Action; a plain linked object cannot be
animated and is refused with a clear error.
"""

from __future__ import annotations

import numpy as np

from ..core.errors import KinectSynthError
from ..core.retarget import ROOT_MOTION_MODES, TargetSkeleton, detect_bone_map, load_bone_map, retarget
from .bake import ActionChannels, BakeResult, write_keys
from .convert import _escape


def read_target(obj) -> TargetSkeleton:
    """An armature object's rest pose as a :class:`TargetSkeleton` (bones parents first)."""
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
    return TargetSkeleton([b.name for b in bones], parents, heads, tails, rest, name=obj.name)


def check_animatable(obj):
    if obj.library is not None and obj.override_library is None:
        raise KinectSynthError(
            f"{obj.name!r} is linked from {obj.library.filepath!r} and cannot be keyed: make a library override "
            f"first (Object > Library Override > Make)")


def resolve_map(obj, bone_map=None):
    """(preset, resolved armature bone -> engine joint) for a preset name, JSON file or auto-detection."""
    names = obj.data.bones.keys()
    if bone_map in (None, "", "auto", "AUTO"):
        return detect_bone_map(names)
    bm = load_bone_map(bone_map)
    resolved, missing = bm.resolve(names)
    if "root" not in resolved.values():
        raise KinectSynthError(f"bone map {bm.name!r} finds no bone for the engine root on {obj.name!r} "
                               f"(missing {', '.join(missing[:6])})")
    return bm, resolved


def root_motion_mode(root_motion) -> str | None:
    """"auto"/None (the bone map's default), "none" or "ground" from a panel enum or CLI value."""
    v = str(root_motion or "auto").lower()
    if v == "auto":
        return None
    if v not in ROOT_MOTION_MODES:
        raise KinectSynthError(f"root motion must be auto, {', '.join(ROOT_MOTION_MODES)}; not {root_motion!r}")
    return v


def bake_retargeted(obj, motion, action_name: str | None = None, bone_map=None, frame_start: int = 1,
                    fps: float | None = None, assign: bool = True, fake_user: bool = True,
                    root_motion="auto") -> BakeResult:
    """Retarget an engine :class:`Motion` onto armature ``obj`` and bake it as a new Action.

    ``root_motion``: "auto" (the bone map's default: ground root motion for the Unreal mannequin
    when it has its ``root`` bone), "none" or "ground" (the bone map's ``root_bone`` carries the
    ground-plane translation and heading, the pelvis the rest)."""
    check_animatable(obj)
    if fps and motion.fps and abs(fps - motion.fps) > 1e-6:
        motion = motion.resampled(fps)
    if len(motion) == 0:
        raise KinectSynthError("nothing to bake: the take has no frames")
    bm, mapping = resolve_map(obj, bone_map)
    target = read_target(obj)
    mode = root_motion_mode(root_motion)
    root_bone = bm.resolve_root_bone(target.names)
    if mode is None:
        mode = bm.root_motion if root_bone is not None else "none"
    if mode == "ground" and root_bone is None:
        raise KinectSynthError(f"ground root motion on {obj.name!r}: bone map {bm.name!r} names no root bone the "
                               f"armature has" + (f" (looked for {bm.root_bone!r})" if bm.root_bone else
                                                  "; give one as 'root_bone' in a bone map file"))
    res = retarget(motion, target, mapping, root_motion=mode, root_bone=root_bone)
    for name in res.bone_names:
        obj.pose.bones[name].rotation_mode = "QUATERNION"
    curves = []
    for k, name in enumerate(res.bone_names):
        path = f'pose.bones["{_escape(name)}"].rotation_quaternion'
        for i in range(4):
            curves.append((path, i, name, res.quats[:, k, i]))
    for bone, loc in res.locations.items():
        path = f'pose.bones["{_escape(bone)}"].location'
        for i in range(3):
            curves.append((path, i, bone, loc[:, i]))
    if res.motion_bone is None and root_bone is not None and root_bone not in res.bone_names:
        # no root motion: key the ground-level root at rest, so it stays put whatever was on it before
        obj.pose.bones[root_bone].rotation_mode = "QUATERNION"
        rest = np.zeros(len(motion))
        for what, values in (("rotation_quaternion", (1.0, 0.0, 0.0, 0.0)), ("location", (0.0, 0.0, 0.0))):
            path = f'pose.bones["{_escape(root_bone)}"].{what}'
            for i, v in enumerate(values):
                curves.append((path, i, root_bone, rest + v))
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
    if assign:
        channels.assign(obj)
    return BakeResult(action, int(frames[0]), int(frames[-1]), len(curves))


def has_engine_bones(obj) -> bool:
    """True for an armature with the engine's joint names (the sample rig, or one made like it)."""
    from ..core.naming import JOINTS

    return set(JOINTS) <= set(obj.data.bones.keys())


def bake_take(obj, motion, action_name: str, frame_start: int = 1, fps: float | None = None,
              world_space: bool = False, bone_map: str = "AUTO", foot_lock: bool = False, root_motion="AUTO"):
    """Bake a take onto any armature: directly on an engine-named rig, else retargeted through
    ``bone_map`` (a preset name, a JSON file, or AUTO to detect it from the bone names).  With
    ``foot_lock``, a foot-locked take is baked too (``<name>_footlock``, assigned) and the raw
    one kept beside it.  Returns the BakeResults, raw first."""
    from .bake import bake_motion

    takes = [(action_name, motion)]
    if foot_lock:
        from ..core.footlock import foot_lock as lock

        locked, _report = lock(motion)
        takes.append((action_name + "_footlock", locked))
    direct = has_engine_bones(obj) and bone_map in ("AUTO", "ENGINE", "", None)
    if bone_map == "ENGINE" and not has_engine_bones(obj):
        raise KinectSynthError(f"{obj.name!r} does not have the engine's joint names: pick a bone map")
    out = []
    for name, m in takes:
        if direct:
            out.append(bake_motion(obj, m, name, frame_start, fps=fps, world_space=world_space))
        else:
            out.append(bake_retargeted(obj, m, name, bone_map=None if bone_map == "AUTO" else bone_map,
                                       frame_start=frame_start, fps=fps, root_motion=root_motion))
    return out
