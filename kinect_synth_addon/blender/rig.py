"""The sample armature: the engine's 87-DOF skeleton as Blender bones, with simple body shapes.

One bone per engine joint (29, CMU names), head at the joint's rest position
and tail at the end of its bone (``Skeleton.bone_vectors``); the root, whose
bone vector is zero, points up.  The whole rest pose is lifted so the lowest
toe touches the ground (z = 0); the root head's height is stored on the
armature as ``kinect_synth_root_height``.

The body is one mesh of tapered prisms, one per bone, each skinned rigidly to
its bone through a vertex group and an Armature modifier, so a pose reads at a
glance without any weight painting.
"""

from __future__ import annotations

from contextlib import contextmanager

import numpy as np

import bpy

from ..core.bvh import UNIT_SCALES, guess_unit
from ..core.errors import KinectSynthError
from ..core.naming import JOINTS, PARENTS
from ..core.skeleton import Skeleton, default_skeleton
from .convert import RigBinding, resolve_bone_names

RIG_NAME = "KinectSynthRig"
ROOT_TAIL = np.array([0.0, 0.0, 0.1])  # the root has no bone of its own: point it up

# (half width, half depth) of each bone's body shape in metres, and the taper at its tail.
BODY = {
    "lfemur": (0.075, 0.075, 0.75), "ltibia": (0.055, 0.055, 0.7), "lfoot": (0.045, 0.035, 0.8), "ltoes": (0.04, 0.015, 0.8),
    "rfemur": (0.075, 0.075, 0.75), "rtibia": (0.055, 0.055, 0.7), "rfoot": (0.045, 0.035, 0.8), "rtoes": (0.04, 0.015, 0.8),
    "lowerback": (0.13, 0.09, 1.0), "upperback": (0.14, 0.09, 1.05), "thorax": (0.16, 0.1, 0.85),
    "lowerneck": (0.05, 0.05, 0.9), "upperneck": (0.045, 0.045, 1.0),
    "lclavicle": (0.035, 0.035, 1.0), "lhumerus": (0.05, 0.05, 0.8), "lradius": (0.04, 0.04, 0.75),
    "lwrist": (0.045, 0.015, 1.0), "lhand": (0.04, 0.013, 1.0), "lfingers": (0.035, 0.01, 0.8), "lthumb": (0.012, 0.012, 0.8),
    "rclavicle": (0.035, 0.035, 1.0), "rhumerus": (0.05, 0.05, 0.8), "rradius": (0.04, 0.04, 0.75),
    "rwrist": (0.045, 0.015, 1.0), "rhand": (0.04, 0.013, 1.0), "rfingers": (0.035, 0.01, 0.8), "rthumb": (0.012, 0.012, 0.8),
}
SIDES = 8


def rest_layout(skeleton: Skeleton | None = None):
    """Heads (29, 3), tails (29, 3) in armature space and the root height."""
    skel = skeleton or default_skeleton()
    p = skel.rest_positions()
    ends = p + skel.bone_vectors
    lift = -float(min(p[:, 2].min(), ends[:, 2].min()))
    heads = p + [0.0, 0.0, lift]
    tails = heads + skel.bone_vectors
    tails[0] = heads[0] + ROOT_TAIL
    for j in range(len(JOINTS)):  # any other zero-length bone gets a stub (Blender drops zero-length bones)
        if np.linalg.norm(tails[j] - heads[j]) < 1e-4:
            tails[j] = heads[j] + [0.0, 0.0, 0.02]
    return heads, tails, lift


def _prism(a, b, rx, ry, taper, sides=SIDES):
    """Vertices and faces of a capped prism from a to b (faces index from 0)."""
    d = b - a
    length = np.linalg.norm(d)
    d = d / length
    ref = np.array([1.0, 0.0, 0.0]) if abs(d[0]) < 0.7 else np.array([0.0, 1.0, 0.0])
    u = ref - d * (ref @ d)
    u /= np.linalg.norm(u)
    v = np.cross(d, u)
    ang = np.arange(sides) * (2 * np.pi / sides) + np.pi / sides
    ring = np.cos(ang)[:, None] * rx * u + np.sin(ang)[:, None] * ry * v
    verts = np.concatenate([a + ring, b + ring * taper, [a, b]])
    faces = []
    for i in range(sides):
        k = (i + 1) % sides
        faces.append((i, k, sides + k, sides + i))
        faces.append((2 * sides, k, i))
        faces.append((2 * sides + 1, sides + i, sides + k))
    return verts, faces


def body_shapes(heads, tails):
    """Per bone (vertices, faces) of its body shape, in armature space."""
    shapes = {}
    for j, name in enumerate(JOINTS):
        if name == "root":  # pelvis block around the hips
            h = heads[0]
            verts, faces = _prism(h + [0, 0, -0.13], h + [0, 0, 0.05], 0.15, 0.1, 1.0)
        elif name == "head":  # skull: from the jaw to above the head bone's end
            d = tails[j] - heads[j]
            verts, faces = _prism(heads[j] - 0.2 * d, tails[j] + 1.2 * d, 0.085, 0.095, 0.9)
        else:
            rx, ry, taper = BODY[name]
            verts, faces = _prism(heads[j], tails[j], rx, ry, taper)
        shapes[name] = (verts, faces)
    return shapes


def _ensure_object_mode(context):
    obj = context.view_layer.objects.active
    if obj is not None and obj.mode != "OBJECT":
        bpy.ops.object.mode_set(mode="OBJECT")


def build_rig(context=None, name: str = RIG_NAME, skeleton: Skeleton | None = None, with_body: bool = True,
              collection=None):
    """Create the sample armature (and its body mesh) in the scene; returns the armature object."""
    context = context or bpy.context
    collection = collection or context.scene.collection
    heads, tails, lift = rest_layout(skeleton)
    _ensure_object_mode(context)

    arm = bpy.data.armatures.new(name)
    arm.display_type = "OCTAHEDRAL"
    obj = bpy.data.objects.new(name, arm)
    obj.show_in_front = True
    collection.objects.link(obj)
    obj["kinect_synth_root_height"] = lift
    obj["kinect_synth_rig"] = 1

    prev_active = context.view_layer.objects.active
    context.view_layer.objects.active = obj
    bpy.ops.object.mode_set(mode="EDIT")
    try:
        ebones = []
        for j, jn in enumerate(JOINTS):
            eb = arm.edit_bones.new(jn)
            eb.head = heads[j].tolist()
            eb.tail = tails[j].tolist()
            eb.roll = 0.0
            ebones.append(eb)
        for j, par in enumerate(PARENTS):
            if par >= 0:
                ebones[j].parent = ebones[par]
                ebones[j].use_connect = bool(np.allclose(tails[par], heads[j], atol=1e-6)) and par != 0
    finally:
        bpy.ops.object.mode_set(mode="OBJECT")
    for pb in obj.pose.bones:
        pb.rotation_mode = "QUATERNION"

    if with_body:
        _build_body(obj, heads, tails, collection)
    if prev_active is not None and prev_active.name in context.view_layer.objects:
        context.view_layer.objects.active = obj
    return obj


def _build_body(arm_obj, heads, tails, collection):
    shapes = body_shapes(heads, tails)
    verts, faces, groups = [], [], {}
    for name, (v, f) in shapes.items():
        base = len(verts)
        verts.extend(v.tolist())
        faces.extend(tuple(i + base for i in face) for face in f)
        groups[name] = list(range(base, base + len(v)))
    mesh = bpy.data.meshes.new(arm_obj.name + "Body")
    mesh.from_pydata(verts, [], faces)
    mesh.update()
    for poly in mesh.polygons:
        poly.use_smooth = False
    body = bpy.data.objects.new(arm_obj.name + "Body", mesh)
    collection.objects.link(body)
    for name, idx in groups.items():
        body.vertex_groups.new(name=name).add(idx, 1.0, "REPLACE")
    body.parent = arm_obj
    mod = body.modifiers.new("Armature", "ARMATURE")
    mod.object = arm_obj
    body.hide_select = True  # select the armature, not its skin
    return body


def object_at(pointer, ids=None):
    """The object (or, with ``ids``, the data-block of that collection, e.g. ``bpy.data.scenes``) at address
    ``pointer`` (``as_pointer()``), or None once it is removed.  Work that outlives one call (a live take, a
    panel bake) holds its armature and scene this way, never by name: a rename keeps the address (so does an
    undo step), and another one that takes the name, or a linked one of the same name, is never mistaken for
    it."""
    return next((o for o in (bpy.data.objects if ids is None else ids) if o.as_pointer() == pointer), None)
def save_edit_bones(obj) -> bool:
    """An armature in Edit Mode: its edit bones saved into its bones, as saving the file does (it stays in Edit
    Mode).  Until then its bones are as they were when Edit Mode was entered: a renamed bone has no pose bone of its
    old name, and a rest pose read from them is the old one.  True if it is in Edit Mode."""
    return obj is not None and obj.mode == "EDIT" and obj.update_from_editmode()


def _mode_set(obj, mode):
    """``obj`` into ``mode`` (mode_set works on the view layer's active object, which is ``obj`` meanwhile)."""
    view_layer = bpy.context.view_layer
    active = view_layer.objects.active
    view_layer.objects.active = obj
    try:
        with bpy.context.temp_override(active_object=obj, object=obj):
            bpy.ops.object.mode_set(mode=mode)
    finally:
        view_layer.objects.active = active


@contextmanager
def out_of_edit_mode(obj):
    """``obj`` out of Edit Mode while a bake reads its bones and evaluates its pose, back in it after: in Edit Mode
    the bones lag the edit bones (:func:`save_edit_bones`) and the pose is not evaluated at all (a Rigify solve
    would read bones that never move).  The edits are kept, as leaving Edit Mode keeps them."""
    if obj is None or obj.mode != "EDIT":
        yield
        return
    try:
        _mode_set(obj, "OBJECT")
    except RuntimeError as e:  # mode_set cannot run on it (say, hidden): say what to do
        raise KinectSynthError(f"{obj.name!r} is in Edit Mode and cannot leave it for the bake ({e}): leave Edit "
                               f"Mode first") from None
    try:
        yield
    finally:
        try:
            if obj.mode == "OBJECT":
                _mode_set(obj, "EDIT")
        except (ReferenceError, RuntimeError):  # another file was loaded under a cancelled panel bake
            pass


def bind_armature(obj) -> RigBinding:
    """Read an armature's bones for the engine's joints (see :func:`convert.resolve_bone_names`)."""
    if obj is None or obj.type != "ARMATURE":
        raise KinectSynthError("the target must be an armature object (use 'Add Kinect Synth Rig' for the sample rig)")
    bones = obj.data.bones
    names, missing = resolve_bone_names(bones.keys())
    if missing:
        raise KinectSynthError(
            f"armature {obj.name!r} lacks bones for {len(missing)} engine joints "
            f"({', '.join(missing[:8])}{'...' if len(missing) > 8 else ''}); "
            f"bones must use the CMU joint names (as the sample rig does) or the CMU BVH names"
        )
    rest = np.array([[list(r) for r in bones[n].matrix_local.to_3x3()] for n in names])
    root_head = np.array(bones[names[0]].head_local)
    # the rig's length unit from its size, as a BVH's is guessed (Blender's BVH importer keeps a CMU file's units)
    ends = np.array([tuple(bones[n].head_local) for n in names] + [tuple(bones[n].tail_local) for n in names])
    units = 1.0 / UNIT_SCALES[guess_unit(float((ends.max(axis=0) - ends.min(axis=0)).max()))]
    return RigBinding(names, rest, root_head, units)


def prepare_pose_bones(obj, binding: RigBinding):
    """Quaternion rotation mode on the bound bones (what the baked channels drive)."""
    for n in binding.bone_names:
        obj.pose.bones[n].rotation_mode = "QUATERNION"
