"""Per-scene settings (``Scene.kinect_synth``)."""

from __future__ import annotations

import bpy
from bpy.app.handlers import persistent
from bpy.props import BoolProperty, EnumProperty, FloatProperty, IntProperty, PointerProperty, StringProperty


def _is_armature(self, obj):
    return obj.type == "ARMATURE"


def _end_frame_edited(self, context):
    """End was edited: its toggle is stored with it, as it is (off unless turned on), so a file saved now is
    never read as one from before the toggle (see :func:`upgrade_settings`)."""
    if not self.is_property_set("use_frame_end"):
        self.use_frame_end = self.use_frame_end


class KSYNTH_PG_settings(bpy.types.PropertyGroup):
    # -- Source
    source_kind: EnumProperty(
        name="Source",
        items=(
            ("FILE", "File", "A skeleton recording, or a BVH/ASF-AMC clip as a stand-in performer"),
            ("SENSOR", "Depth Sensor", "An OpenNI2 depth sensor (skeletons need NiTE2, see Preferences)"),
        ),
        default="FILE",
        description="Where the performer comes from: a file (Bake or Live) or a depth sensor (Live only)",
    )
    source_path: StringProperty(
        name="File", subtype="FILE_PATH",
        description="Skeleton recording (UTKinect, MSR Action3D, Kinect v2 CSV, Kinect Synth take, .oni) "
                    "or a mocap clip (.bvh, .amc) played as a stand-in performer",
    )
    clip_mode: EnumProperty(
        name="Mocap Clip",
        items=(
            ("synth", "Stand-in Performer", "Compute the clip's sensor joints by FK and synthesize from them"),
            ("clip", "Poses As Is", "Take the clip's own poses (a plain mocap import onto the rig)"),
        ),
        default="synth",
        description="What a BVH or ASF/AMC clip is used for",
    )
    noise_cm: FloatProperty(name="Noise (cm)", description="Stand-in performer: sensor-like jitter, in centimetres",
                            default=0.0, min=0.0, soft_max=5.0, unit="NONE")
    joint_set: EnumProperty(
        name="Joints",
        items=(("auto", "Auto", "Every joint a sensor or recording gives; the paper's six for a mocap clip"),
               ("six", "Six (paper)", "Head, hip centre, hands and feet"),
               ("all", "All 20", "Every Kinect v1 joint the source gives")),
        default="auto",
        description="The sensor joints the synthesis follows",
    )
    method: EnumProperty(
        name="Method",
        items=(("local", "Local Model", "Local PCA model + solve (best quality)"),
               ("lwr", "Weighted Neighbours", "Kernel-weighted mean of the nearest database poses"),
               ("nn", "Nearest Pose", "The nearest database pose (fastest)")),
        default="local",
        description="How a pose is made from the database poses nearest the sensor joints",
    )
    # -- Database
    db_sources: StringProperty(
        name="Sources", subtype="DIR_PATH",
        description="Folder of .bvh/.amc clips for the database (several separated by ';'). "
                    "Empty: the default from the Preferences, else the data folder's CMU and HDM05 clips",
    )
    # -- Target
    target: PointerProperty(name="Armature", type=bpy.types.Object, poll=_is_armature,
                            description="Armature with the engine's joint names (e.g. the sample rig)")
    bone_map: EnumProperty(
        name="Bone Map",
        items=[("AUTO", "Auto", "The engine's joint names, else a preset detected from the bone names"),
               ("ENGINE", "Kinect Synth Rig", "Bones named as the engine's joints (the sample rig) or as CMU's BVH "
                                               "joints (Blender's BVH importer on a CMU file)"),
               ("rigify", "Rigify", "Rigify DEF-/ORG- bones, .L/.R"),
               ("mixamo", "Mixamo", "mixamorig: names"),
               ("unreal", "Unreal Mannequin", "UE mannequin names"),
               ("FILE", "Bone Map File", "Your own bone map, a JSON file (README: Bring your own character)")],
        default="AUTO", description="How the take's 29 joints land on the armature's bones")
    bone_map_file: StringProperty(name="Bone Map File", subtype="FILE_PATH",
                                  description="Your bone map JSON file (\"bones\": {bone: engine joint}, ...), "
                                              "used when Bone Map is Bone Map File")
    root_motion: EnumProperty(
        name="Root Motion",
        items=[("AUTO", "Auto", "The bone map's default: on for the Unreal mannequin when it has its 'root' bone"),
               ("NONE", "Off", "The pelvis carries all of the motion; a ground-level root bone stays put"),
               ("GROUND", "Ground", "The ground-level root bone carries the ground-plane translation and the "
                                    "heading (yaw); the pelvis its height and tilt relative to it (on a "
                                    "Rigify rig's controls: its 'root' control, the torso the rest)")],
        default="AUTO", description="Game-style root motion on a rig with a ground-level root bone")
    bake_onto: EnumProperty(
        name="Bake Onto",
        items=[("AUTO", "Auto", "A generated Rigify rig's FK controls, else the mapped bones"),
               ("BONES", "Bones", "Keys on the mapped bones themselves (deform-only rigs, Mixamo, Unreal, metarigs)"),
               ("CONTROLS", "Rigify Controls", "A generated Rigify rig's FK controls (torso, chest, neck, head, "
                                              "arm and leg FK), with the IK/FK switches keyed to FK")],
        default="AUTO", description="Where the keys go: a generated Rigify rig's DEF/ORG bones are driven by its "
                                    "controls, so keys on them would be overridden")
    world_space: BoolProperty(name="World Space", default=False,
                              description="Place the take in world space instead of following the armature object "
                                          "(the Kinect Synth rig; a character's path is its Root Motion)")
    # -- Live
    record: BoolProperty(name="Record", default=True,
                         description="Keep every synthesized frame; Stop writes the take as an Action (set before "
                                     "Start: a take records all of it or none)")
    realtime: BoolProperty(name="Real Time", default=True,
                           description="Files: play at their own pace (off: as fast as synthesis goes)")
    live_lag: IntProperty(name="Smoothing Lag", default=3, min=0, max=15,
                          description="Frames each live pose is held back to smooth it (3 = 0.1 s at 30 fps; "
                                      "0: least latency, more jitter). The recorded take keeps every frame's time")
    # -- Bake
    action_name: StringProperty(name="Action", default="KinectSynthTake",
                                description="Name of the new Action ('{name}' becomes the input's name)")
    frame_start: IntProperty(name="Start", default=1, description="Scene frame of the take's first key")
    use_frame_end: BoolProperty(name="End Frame", default=False,
                                description="Bake up to the End frame only (off: the whole take)")
    frame_end: IntProperty(name="End", default=250, update=_end_frame_edited,
                           description="Last scene frame to bake when End Frame is on (it may be before frame 1, "
                                       "as Start may)")
    smooth: BoolProperty(name="Smooth Take", default=True,
                         description="Smooth the whole take without lag before and after synthesis (off: exactly "
                                     "the poses the live view would show)")
    smooth_strength: FloatProperty(name="Strength", default=1.0, min=0.1, max=10.0, soft_min=0.25, soft_max=4.0,
                                   description="How much per-frame wobble the take's smoothing removes (1: the "
                                               "measured default; 2: smoother, 0.5: crisper)")
    bake_quality: EnumProperty(
        name="Quality", default="FINAL",
        items=[("FINAL", "Final", "The engine as measured: a first pass measures the performer's posture, then "
                                  "the take is solved with it forwards and backwards and the two averaged"),
               ("DRAFT", "Draft", "One pass, forwards: a bake in about half the time, less accurate: for previews")],
        description="How the take is solved (Draft for quick previews, Final for the keys you keep)")
    foot_lock: BoolProperty(name="Foot Lock", default=False,
                            description="Also bake a take with planted feet pinned (the raw take is kept beside it)")
    match_scene_fps: BoolProperty(name="Scene Frame Rate", default=True,
                                  description="Resample the take to the scene's frame rate (off: one key per take frame)")


classes = (KSYNTH_PG_settings,)


def upgrade_settings(scenes=None) -> int:
    """Scenes saved before End Frame existed: their End meant the whole take at 0 and a last frame above it.
    Such a scene has End stored and no End Frame toggle; it gets the toggle its End meant (on for an End above
    0).  Returns how many scenes were changed."""
    changed = 0
    for scene in (bpy.data.scenes if scenes is None else scenes):
        s = getattr(scene, "kinect_synth", None)
        if s is None or getattr(scene, "library", None) is not None:  # a linked scene is not ours to change
            continue
        if s.is_property_set("frame_end") and not s.is_property_set("use_frame_end"):
            s.use_frame_end = s.frame_end > 0
            changed += 1
    return changed


@persistent
def _on_load_post(*_args):
    upgrade_settings()


def _upgrade_open_file():  # the add-on enabled with a file open (bpy.data is not readable in register())
    try:
        upgrade_settings()
    except (AttributeError, RuntimeError):
        pass
    return None


def register_props():
    bpy.types.Scene.kinect_synth = PointerProperty(type=KSYNTH_PG_settings)
    if _on_load_post not in bpy.app.handlers.load_post:
        bpy.app.handlers.load_post.append(_on_load_post)
    bpy.app.timers.register(_upgrade_open_file, first_interval=0.0)


def unregister_props():
    if bpy.app.timers.is_registered(_upgrade_open_file):
        bpy.app.timers.unregister(_upgrade_open_file)
    if _on_load_post in bpy.app.handlers.load_post:
        bpy.app.handlers.load_post.remove(_on_load_post)
    del bpy.types.Scene.kinect_synth
