"""Keyframe baking: engine poses -> a new Action, written in bulk.

Every DOF gets a key on every frame: 29 rotations (on the sample rig quaternions, 4 curves each; a bone is keyed
in its own rotation mode, :func:`rotation_curves`) plus the root location, 119 F-curves.  Keys go in through
``keyframe_points.add`` + ``foreach_set`` (one call per curve), which is tens
of times faster than ``keyframe_insert`` per frame.

Blender changed where F-curves live:
* 4.2-4.3: ``action.fcurves`` (``fcurves.new(path, index=, action_group=)``);
* 4.4+: slotted (layered) Actions: the curves sit in the channelbag of a slot
  on a keyframe strip; 5.0 removed ``action.fcurves``.  4.4-4.5's
  ``channelbag.fcurves.new(path, index=)`` takes no group (5.0's takes
  ``group_name=``): the group is made in ``channelbag.groups`` and set.
:class:`ActionChannels` hides the difference.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

import bpy

from ..core.errors import KinectSynthError
from .convert import RigBinding, _escape, channel_array, pose_channels
from .rig import bind_armature

LAYERED = bpy.app.version >= (4, 4, 0)
GROUP_NAME_ARG = bpy.app.version >= (5, 0, 0)  # channelbag.fcurves.new(..., group_name=)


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
        if not LAYERED:
            return self.fcurves.new(data_path, index=index, action_group=group)
        if GROUP_NAME_ARG:
            return self.fcurves.new(data_path, index=index, group_name=group)
        fc = self.fcurves.new(data_path, index=index)  # 4.4-4.5
        groups = self._bag.groups
        fc.group = groups.get(group) or groups.new(group)
        return fc

    def assign(self, obj) -> str | None:
        """Make the Action the object's active one; the Action it replaces is kept (:func:`keep_action`).
        Returns what became of that one, for the report (None: there was none to keep).  In NLA tweak mode
        (entered after the bake was checked, say mid-take) the active Action is the strip's, which Blender
        will not let go: the new one is left unassigned, with its fake user, and the text says so."""
        tweaking = nla_tweak_mode(obj)
        if tweaking:
            return f"{tweaking}: the take is not assigned (exit tweak mode, then pick it in the Action Editor)"
        ad = obj.animation_data or obj.animation_data_create()
        kept = keep_action(ad, self.action)
        ad.action = self.action
        if LAYERED and self.slot is not None and ad.action_slot != self.slot:
            ad.action_slot = self.slot
        return kept


def nla_tweak_mode(obj) -> str | None:
    """What an object in NLA tweak mode is editing ("'Rig' is in NLA tweak mode, editing the strip Action
    'Walk'"), or None.  Its active Action is then the strip's and cannot be replaced."""
    ad = getattr(obj, "animation_data", None)
    if ad is None or not ad.use_tweak_mode:
        return None
    what = f", editing the strip Action {ad.action.name!r}" if ad.action is not None else ""
    return f"{obj.name!r} is in NLA tweak mode{what}"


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


STASH_TRACK = "[Action Stash]"  # the name Blender's own stash gives its NLA tracks


def keep_action(ad, new_action) -> str | None:
    """Keep the active Action of ``ad`` before ``new_action`` replaces it, as Blender does when a new Action
    is made in the Action Editor: stashed in the NLA (a muted, locked track named "[Action Stash]" above the
    other stash tracks, its strip on the slot the object used), so a hand-keyed Action whose only user is
    this object is not gone after the next save.  Not needed (None) when there is no Action, it is the new
    one, has a fake user (every Kinect Synth take has one), comes from a library, or is in this NLA
    already.  Where the NLA cannot take it, it gets a fake user instead.  Returns what was done, for the
    report."""
    old = ad.action
    if old is None or old == new_action or old.use_fake_user or old.library is not None:
        return None
    if any(strip.action == old for track in ad.nla_tracks for strip in track.strips):
        return None
    slot = getattr(ad, "action_slot", None)
    track = None
    try:
        prev = None
        for t in ad.nla_tracks:
            if STASH_TRACK in t.name:
                prev = t
        track = ad.nla_tracks.new(prev=prev)
        track.name = STASH_TRACK  # Blender makes it unique (".001") as it does for its own stash
        strip = track.strips.new(old.name, int(old.frame_range[0]), old)
        if slot is not None and getattr(strip, "action_slot", slot) != slot:
            strip.action_slot = slot
        strip.use_sync_length = True
        strip.select = False
        track.mute = True  # it must not change what the new Action shows
        track.lock = True
        return f"the previous Action {old.name!r} is kept in the NLA stash"
    except (RuntimeError, TypeError, AttributeError):
        if track is not None:
            try:
                ad.nla_tracks.remove(track)
            except (RuntimeError, ReferenceError):
                pass
        old.use_fake_user = True
        return f"the previous Action {old.name!r} is kept (with a fake user)"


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
    kept: str | None = None  # what became of the Action this one replaced (see keep_action)


def rotation_curves(pb, quats) -> list:
    """Curves (data_path, index, group, values) keying pose bone ``pb`` with the rotations ``quats`` (T, 4) in the
    channel its rotation mode uses (Blender ignores the others): quaternions, axis-angle, or Euler angles in its
    order, continuous from frame to frame (as Blender's own bake keys them).  The bone's rotation mode is left as
    it is: its other Actions (a BVH import's Euler keys, a stashed Action) still play on it."""
    q = np.asarray(quats, dtype=np.float64).reshape(-1, 4)
    mode = pb.rotation_mode
    if mode == "QUATERNION":
        what, values = "rotation_quaternion", q
    elif mode == "AXIS_ANGLE":
        s = np.linalg.norm(q[:, 1:], axis=1)
        axis = np.where(s[:, None] > 1e-12, q[:, 1:] / np.maximum(s, 1e-12)[:, None], (0.0, 1.0, 0.0))
        what, values = "rotation_axis_angle", np.column_stack([2.0 * np.arctan2(s, q[:, 0]), axis])
    else:
        from mathutils import Quaternion

        values, e = np.empty((len(q), 3)), None
        for t, qt in enumerate(q):
            e = Quaternion(qt).to_euler(mode) if e is None else Quaternion(qt).to_euler(mode, e)
            values[t] = e
        what = "rotation_euler"
    path = f'pose.bones["{_escape(pb.name)}"].{what}'
    return [(path, i, pb.name, values[:, i]) for i in range(values.shape[1])]


def rest_curves(pb, names, T):
    """Curves keying bones at rest (rotation in each bone's own rotation mode, location; scale too for the
    finger masters, whose Y scale curls the finger)."""
    curves = []
    for n in names:
        curves += rotation_curves(pb[n], np.tile((1.0, 0.0, 0.0, 0.0), (T, 1)))
        channels = [("location", (0.0, 0.0, 0.0))]
        if n.endswith(("_master.L", "_master.R")):
            channels.append(("scale", (1.0, 1.0, 1.0)))
        for what, values in channels:
            for i, v in enumerate(values):
                curves.append((f'pose.bones["{_escape(n)}"].{what}', i, n, np.full(T, v)))
    return curves


def offset_curves(pb, names, curves, T):
    """Curves keying at rest the location and scale of the bones ``names`` that ``curves`` do not key, where the
    pose has them off rest (a bone moved or scaled by hand, or by the Action the take replaces): unkeyed, that
    offset would stay on every frame of the take."""
    keyed = {c[0] for c in curves}
    out = []
    for n in names:
        for what, rest in (("location", (0.0, 0.0, 0.0)), ("scale", (1.0, 1.0, 1.0))):
            path = f'pose.bones["{_escape(n)}"].{what}'
            if path not in keyed and not np.allclose(tuple(getattr(pb[n], what)), rest, rtol=0.0, atol=1e-6):
                out += [(path, i, n, np.full(T, v)) for i, v in enumerate(rest)]
    return out


def overriding(obj, bones) -> str | None:
    """What on ``obj`` overrides the keys a bake puts on ``bones``, for the report: their constraints (an IK, a Copy
    Rotation: Blender applies them after the Action, so the bone does not follow its keys) and drivers on their
    rotation or location (a driver replaces the key).  None when nothing does."""
    pb = obj.pose.bones
    found = [f"{n} ({c.name})" for n in bones for c in pb[n].constraints if not c.mute and c.influence > 0.0]
    ad = obj.animation_data
    paths = {f'pose.bones["{_escape(n)}"].{what}': n for n in bones
             for what in ("rotation_quaternion", "rotation_euler", "rotation_axis_angle", "location")}
    found += [f"{paths[d.data_path]} (a driver on {d.data_path.rsplit('.', 1)[1]})"
              for d in (ad.drivers if ad is not None else ()) if not d.mute and d.data_path in paths]
    if not found:
        return None
    return (f"{len(found)} constraint(s) or driver(s) override the keys on the bones they are on: "
            f"{', '.join(found[:4])}{', ...' if len(found) > 4 else ''}; mute them to see the take as baked")


def unkeyed_ancestors(obj, keyed) -> list:
    """The bones above the ``keyed`` ones that a bake does not key (the CMU BVH's hip joints, a bone above the
    pelvis), in the armature's order: they are keyed at rest, so the take does not depend on the pose they
    were left in (an imported animation's, at whatever frame the scene was on)."""
    keyed = set(keyed)
    above = set()
    for n in keyed:
        b = obj.data.bones[n].parent
        while b is not None and b.name not in above:
            if b.name not in keyed:
                above.add(b.name)
            b = b.parent
    return [b.name for b in obj.data.bones if b.name in above]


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
    world = np.array(obj.matrix_world) if world_space else None
    quats, loc = pose_channels(binding, root_pos, rotvecs, world_matrix=world)
    frames = frame_start + np.arange(len(rotvecs), dtype=np.float64)

    action = bpy.data.actions.new(action_name)
    try:
        channels = ActionChannels(action, obj)
        curves = channel_array(binding, quats, loc, rotation=lambda bone, q: rotation_curves(obj.pose.bones[bone], q))
        curves += rest_curves(obj.pose.bones, unkeyed_ancestors(obj, binding.bone_names), len(rotvecs))
        curves += offset_curves(obj.pose.bones, binding.bone_names, curves, len(rotvecs))
        write_keys(channels, curves, frames)
    except BaseException:  # no half-written Action left behind
        bpy.data.actions.remove(action)
        raise
    action.use_fake_user = fake_user
    action["kinect_synth_source"] = source
    for k, v in (meta or {}).items():
        action[f"kinect_synth_{k}"] = v
    kept = channels.assign(obj) if assign else None
    return BakeResult(action, int(frames[0]), int(frames[-1]), len(curves), kept)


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
