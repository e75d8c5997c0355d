"""Keyframe baking: engine poses -> a new Action, written in bulk.

Every DOF gets a key on every frame: 29 quaternion rotations (4 curves each)
plus the root location, 119 F-curves.  Keys go in through
``keyframe_points.add`` + ``foreach_set`` (one call per curve), which is tens
of times faster than ``keyframe_insert`` per frame.

Blender changed where F-curves live:
* 4.2-4.3: ``action.fcurves`` (``fcurves.new(path, index=, action_group=)``);
* 4.4+: slotted (layered) Actions: the curves sit in the channelbag of a slot
  on a keyframe strip; 5.0 removed ``action.fcurves``.
:class:`ActionChannels` hides the difference.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

import bpy

from ..core.errors import KinectSynthError
from .convert import RigBinding, channel_array, pose_channels
from .rig import bind_armature, prepare_pose_bones

LAYERED = bpy.app.version >= (4, 4, 0)


class ActionChannels:
    """The place to create F-curves in an Action for one object, on any supported Blender."""

    def __init__(self, action, obj):
        self.action = action
        self.slot = None
        if LAYERED:
            self.slot = action.slots.new(id_type="OBJECT", name=obj.name)
            try:
                from bpy_extras.anim_utils import action_ensure_channelbag_for_slot

                self._bag = action_ensure_channelbag_for_slot(action, self.slot)
            except ImportError:  # pragma: no cover - 4.4 without the helper
                layer = action.layers[0] if action.layers else action.layers.new("Layer")
                strip = layer.strips[0] if layer.strips else layer.strips.new(type="KEYFRAME")
                self._bag = strip.channelbag(self.slot, ensure=True)
            self.fcurves = self._bag.fcurves
        else:  # pragma: no cover - exercised with bpy 4.2/4.3
            action.id_root = "OBJECT"
            self._bag = None
            self.fcurves = action.fcurves

    def new_fcurve(self, data_path: str, index: int, group: str):
        if LAYERED:
            return self.fcurves.new(data_path, index=index, group_name=group)
        return self.fcurves.new(data_path, index=index, action_group=group)  # pragma: no cover

    def assign(self, obj):
        ad = obj.animation_data or obj.animation_data_create()
        ad.action = self.action
        if LAYERED and self.slot is not None and ad.action_slot != self.slot:
            ad.action_slot = self.slot


def action_fcurves(action, obj=None):
    """All F-curves of an Action (its slot for ``obj`` on layered Actions)."""
    if not LAYERED:  # pragma: no cover
        return list(action.fcurves)
    out = []
    slots = [obj.animation_data.action_slot] if obj is not None and obj.animation_data else list(action.slots)
    for layer in action.layers:
        for strip in layer.strips:
            for slot in slots:
                bag = strip.channelbag(slot) if slot is not None else None
                if bag is not None:
                    out.extend(bag.fcurves)
    return out


def write_keys(channels: ActionChannels, curves, frames: np.ndarray):
    """Create one F-curve per (data_path, index, group, values) with a key on each frame."""
    n = len(frames)
    co = np.empty((n, 2), dtype=np.float32)
    co[:, 0] = frames
    for path, index, group, values in curves:
        fc = channels.new_fcurve(path, index, group)
        fc.keyframe_points.add(n)
        co[:, 1] = values
        fc.keyframe_points.foreach_set("co", co.ravel())
        fc.update()


@dataclass
class BakeResult:
    action: object
    frame_start: int
    frame_end: int
    n_curves: int


def bake_poses(obj, root_pos, rotvecs, action_name: str, frame_start: int = 1, *, binding: RigBinding | None = None,
               world_space: bool = False, assign: bool = True, fake_user: bool = True, source: str = "",
               meta: dict | None = None) -> BakeResult:
    """Bake T engine poses onto armature ``obj`` as a new Action (one key per frame, every DOF)."""
    root_pos = np.asarray(root_pos, dtype=np.float64)
    rotvecs = np.asarray(rotvecs, dtype=np.float64)
    if rotvecs.ndim != 3 or rotvecs.shape[1:] != (29, 3) or root_pos.shape != (rotvecs.shape[0], 3):
        raise KinectSynthError(f"poses must be root (T, 3) and rotations (T, 29, 3), got {root_pos.shape} and {rotvecs.shape}")
    if len(rotvecs) == 0:
        raise KinectSynthError("nothing to bake: the take has no frames")
    if not np.all(np.isfinite(rotvecs)) or not np.all(np.isfinite(root_pos)):
        bad = int(np.flatnonzero(~(np.isfinite(rotvecs).all(axis=(1, 2)) & np.isfinite(root_pos).all(axis=1)))[0])
        raise KinectSynthError(f"pose {bad} of the take is not finite (NaN/inf): nothing baked")
    binding = binding or bind_armature(obj)
    prepare_pose_bones(obj, binding)
    world = np.array(obj.matrix_world) if world_space else None
    quats, loc = pose_channels(binding, root_pos, rotvecs, world_matrix=world)
    frames = frame_start + np.arange(len(rotvecs), dtype=np.float64)

    action = bpy.data.actions.new(action_name)
    action.use_fake_user = fake_user
    channels = ActionChannels(action, obj)
    curves = channel_array(binding, quats, loc)
    write_keys(channels, curves, frames)
    action["kinect_synth_source"] = source
    for k, v in (meta or {}).items():
        action[f"kinect_synth_{k}"] = v
    if assign:
        channels.assign(obj)
    return BakeResult(action, int(frames[0]), int(frames[-1]), len(curves))


def bake_motion(obj, motion, action_name: str | None = None, frame_start: int = 1, fps: float | None = None,
                **kw) -> BakeResult:
    """Bake a :class:`core.motion.Motion` (resampled to ``fps`` when given)."""
    if fps and motion.fps and abs(fps - motion.fps) > 1e-6:
        motion = motion.resampled(fps)
    name = action_name or motion.name or "KinectSynthTake"
    meta = {"fps": float(motion.fps), "frames": len(motion)}
    return bake_poses(obj, motion.root_pos, motion.rotvecs, name, frame_start, source=motion.source or motion.name,
                      meta=meta, **kw)


def keyframe_insert_bake(obj, binding: RigBinding, root_pos, rotvecs, action_name: str, frame_start: int = 1):
    """The slow reference path (``keyframe_insert`` per bone per frame), for benchmarks only."""
    quats, loc = pose_channels(binding, root_pos, rotvecs)
    ad = obj.animation_data or obj.animation_data_create()
    action = bpy.data.actions.new(action_name)
    ad.action = action
    pbs = [obj.pose.bones[n] for n in binding.bone_names]
    for pb in pbs:
        pb.rotation_mode = "QUATERNION"
    root = pbs[0]
    for t in range(len(quats)):
        f = frame_start + t
        for j, pb in enumerate(pbs):
            pb.rotation_quaternion = quats[t, j]
            pb.keyframe_insert("rotation_quaternion", frame=f, group=pb.name)
        root.location = loc[t]
        root.keyframe_insert("location", frame=f, group=root.name)
    return action
