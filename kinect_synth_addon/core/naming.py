"""The single home of joint naming rules.

* The engine's 87-DOF skeleton: the CMU ASF topology without the two fixed
  hip joints (29 joints x 3 rotational DOF).
* The CMU BVH (cgspeed) names of the same joints.
* The Kinect v1 joint list, the vocabulary of sensor joints, and where each
  sits on the engine's skeleton.
"""

from __future__ import annotations

# The 29 joints of the engine's skeleton, parents before children.
JOINTS = (
    "root",
    "lfemur", "ltibia", "lfoot", "ltoes",
    "rfemur", "rtibia", "rfoot", "rtoes",
    "lowerback", "upperback", "thorax", "lowerneck", "upperneck", "head",
    "lclavicle", "lhumerus", "lradius", "lwrist", "lhand", "lfingers", "lthumb",
    "rclavicle", "rhumerus", "rradius", "rwrist", "rhand", "rfingers", "rthumb",
)

PARENT_NAMES = {
    "root": None,
    "lfemur": "root", "ltibia": "lfemur", "lfoot": "ltibia", "ltoes": "lfoot",
    "rfemur": "root", "rtibia": "rfemur", "rfoot": "rtibia", "rtoes": "rfoot",
    "lowerback": "root", "upperback": "lowerback", "thorax": "upperback",
    "lowerneck": "thorax", "upperneck": "lowerneck", "head": "upperneck",
    "lclavicle": "thorax", "lhumerus": "lclavicle", "lradius": "lhumerus",
    "lwrist": "lradius", "lhand": "lwrist", "lfingers": "lhand", "lthumb": "lwrist",
    "rclavicle": "thorax", "rhumerus": "rclavicle", "rradius": "rhumerus",
    "rwrist": "rradius", "rhand": "rwrist", "rfingers": "rhand", "rthumb": "rwrist",
}

# Fixed joints of the CMU ASF that the engine folds into their children.
FOLDED_ASF_BONES = ("lhipjoint", "rhipjoint")

# CMU BVH (cgspeed conversion) name -> engine joint (or a folded joint).
CMU_BVH_TO_ASF = {
    "Hips": "root",
    "LHipJoint": "lhipjoint", "LeftUpLeg": "lfemur", "LeftLeg": "ltibia",
    "LeftFoot": "lfoot", "LeftToeBase": "ltoes",
    "RHipJoint": "rhipjoint", "RightUpLeg": "rfemur", "RightLeg": "rtibia",
    "RightFoot": "rfoot", "RightToeBase": "rtoes",
    "LowerBack": "lowerback", "Spine": "upperback", "Spine1": "thorax",
    "Neck": "lowerneck", "Neck1": "upperneck", "Head": "head",
    "LeftShoulder": "lclavicle", "LeftArm": "lhumerus", "LeftForeArm": "lradius",
    "LeftHand": "lwrist", "LeftFingerBase": "lhand", "LeftHandIndex1": "lfingers",
    "LThumb": "lthumb",
    "RightShoulder": "rclavicle", "RightArm": "rhumerus", "RightForeArm": "rradius",
    "RightHand": "rwrist", "RightFingerBase": "rhand", "RightHandIndex1": "rfingers",
    "RThumb": "rthumb",
}

# Kinect v1 (SDK 1.x) skeleton joints, in the SDK's order: the vocabulary of
# sensor joints throughout the product.
KINECT_V1_JOINTS = (
    "HipCenter", "Spine", "ShoulderCenter", "Head",
    "ShoulderLeft", "ElbowLeft", "WristLeft", "HandLeft",
    "ShoulderRight", "ElbowRight", "WristRight", "HandRight",
    "HipLeft", "KneeLeft", "AnkleLeft", "FootLeft",
    "HipRight", "KneeRight", "AnkleRight", "FootRight",
)

# Where each sensor joint sits on the engine's skeleton: (joint, t) is the
# point a fraction t along that joint's bone (0 = the joint itself).
KINECT_ON_SKELETON = {
    "HipCenter": ("root", 0.0),
    "Spine": ("upperback", 0.0),
    "ShoulderCenter": ("lowerneck", 0.0),
    "Head": ("head", 0.5),
    "ShoulderLeft": ("lhumerus", 0.0),
    "ElbowLeft": ("lradius", 0.0),
    "WristLeft": ("lwrist", 0.0),
    "HandLeft": ("lhand", 0.0),
    "ShoulderRight": ("rhumerus", 0.0),
    "ElbowRight": ("rradius", 0.0),
    "WristRight": ("rwrist", 0.0),
    "HandRight": ("rhand", 0.0),
    "HipLeft": ("lfemur", 0.0),
    "KneeLeft": ("ltibia", 0.0),
    "AnkleLeft": ("lfoot", 0.0),
    "FootLeft": ("ltoes", 0.0),
    "HipRight": ("rfemur", 0.0),
    "KneeRight": ("rtibia", 0.0),
    "AnkleRight": ("rfoot", 0.0),
    "FootRight": ("rtoes", 0.0),
}

# Segments between two sensor joints whose length fixes the rest length of the engine's
# bones: (sensor joint a, sensor joint b) -> the engine offsets (and leaf bone vectors) that
# span it.  Calibration scales those so the body's distance between the two points matches
# the sensor's median distance (each side on its own).
KINECT_SEGMENTS = {
    ("HipCenter", "Spine"): ("lowerback", "upperback"),
    ("Spine", "ShoulderCenter"): ("thorax", "lowerneck"),
    ("ShoulderCenter", "Head"): ("upperneck", "head", "head:bone"),
    ("ShoulderCenter", "ShoulderLeft"): ("lhumerus",),
    ("ShoulderLeft", "ElbowLeft"): ("lradius",),
    ("ElbowLeft", "WristLeft"): ("lwrist",),
    ("WristLeft", "HandLeft"): ("lhand", "lfingers", "lthumb", "lfingers:bone", "lthumb:bone"),
    ("ShoulderCenter", "ShoulderRight"): ("rhumerus",),
    ("ShoulderRight", "ElbowRight"): ("rradius",),
    ("ElbowRight", "WristRight"): ("rwrist",),
    ("WristRight", "HandRight"): ("rhand", "rfingers", "rthumb", "rfingers:bone", "rthumb:bone"),
    ("HipCenter", "HipLeft"): ("lfemur",),
    ("HipLeft", "KneeLeft"): ("ltibia",),
    ("KneeLeft", "AnkleLeft"): ("lfoot",),
    ("AnkleLeft", "FootLeft"): ("ltoes", "ltoes:bone"),
    ("HipCenter", "HipRight"): ("rfemur",),
    ("HipRight", "KneeRight"): ("rtibia",),
    ("KneeRight", "AnkleRight"): ("rfoot",),
    ("AnkleRight", "FootRight"): ("rtoes", "rtoes:bone"),
}

# The paper's six control points.
PAPER_SIX = ("Head", "HipCenter", "HandLeft", "HandRight", "FootLeft", "FootRight")

JOINT_INDEX = {name: i for i, name in enumerate(JOINTS)}
PARENTS = tuple(-1 if PARENT_NAMES[n] is None else JOINT_INDEX[PARENT_NAMES[n]] for n in JOINTS)


# --- Other sensors' joint sets, mapped onto KINECT_V1_JOINTS -----------------

# Kinect v2 (SDK 2.0 JointType order, as in its CSV/recording tools: 25 joints).
KINECT_V2_JOINTS = (
    "SpineBase", "SpineMid", "Neck", "Head",
    "ShoulderLeft", "ElbowLeft", "WristLeft", "HandLeft",
    "ShoulderRight", "ElbowRight", "WristRight", "HandRight",
    "HipLeft", "KneeLeft", "AnkleLeft", "FootLeft",
    "HipRight", "KneeRight", "AnkleRight", "FootRight",
    "SpineShoulder", "HandTipLeft", "ThumbLeft", "HandTipRight", "ThumbRight",
)

# Kinect v2 joint -> Kinect v1 joint.  v2's SpineShoulder (between the
# shoulders, base of the neck) is v1's ShoulderCenter; v2's Neck sits higher
# and, like the hand tips and thumbs, has no v1 counterpart.
KINECT_V2_TO_V1 = {
    "SpineBase": "HipCenter",
    "SpineMid": "Spine",
    "SpineShoulder": "ShoulderCenter",
    "Head": "Head",
    "ShoulderLeft": "ShoulderLeft", "ElbowLeft": "ElbowLeft",
    "WristLeft": "WristLeft", "HandLeft": "HandLeft",
    "ShoulderRight": "ShoulderRight", "ElbowRight": "ElbowRight",
    "WristRight": "WristRight", "HandRight": "HandRight",
    "HipLeft": "HipLeft", "KneeLeft": "KneeLeft",
    "AnkleLeft": "AnkleLeft", "FootLeft": "FootLeft",
    "HipRight": "HipRight", "KneeRight": "KneeRight",
    "AnkleRight": "AnkleRight", "FootRight": "FootRight",
}
KINECT_V2_UNMAPPED = ("Neck", "HandTipLeft", "ThumbLeft", "HandTipRight", "ThumbRight")

# NiTE 2 user tracker joints, in nite2 JointType order (NITE_JOINT_<NAME>).
NITE_JOINTS = (
    "HEAD", "NECK",
    "LEFT_SHOULDER", "RIGHT_SHOULDER",
    "LEFT_ELBOW", "RIGHT_ELBOW",
    "LEFT_HAND", "RIGHT_HAND",
    "TORSO",
    "LEFT_HIP", "RIGHT_HIP",
    "LEFT_KNEE", "RIGHT_KNEE",
    "LEFT_FOOT", "RIGHT_FOOT",
)

# NiTE joint -> Kinect v1 joint.  NiTE has no wrists, ankles or hip centre;
# its HAND sits at the palm (v1 HandLeft/Right), its FOOT near the ankle/heel
# but is the lowest point NiTE gives, so it stands for v1's Foot (the paper's
# control point).  TORSO is the mid-spine (v1 Spine).
NITE_TO_KINECT_V1 = {
    "HEAD": "Head",
    "NECK": "ShoulderCenter",
    "TORSO": "Spine",
    "LEFT_SHOULDER": "ShoulderLeft", "RIGHT_SHOULDER": "ShoulderRight",
    "LEFT_ELBOW": "ElbowLeft", "RIGHT_ELBOW": "ElbowRight",
    "LEFT_HAND": "HandLeft", "RIGHT_HAND": "HandRight",
    "LEFT_HIP": "HipLeft", "RIGHT_HIP": "HipRight",
    "LEFT_KNEE": "KneeLeft", "RIGHT_KNEE": "KneeRight",
    "LEFT_FOOT": "FootLeft", "RIGHT_FOOT": "FootRight",
}

# v1 joints a NiTE source can derive as the midpoint of two NiTE joints.
NITE_DERIVED_MIDPOINTS = {"HipCenter": ("LEFT_HIP", "RIGHT_HIP")}

# MSR Action3D skeleton files: 1-based joint number -> Kinect v1 joint.
# Left/right verified on the data: in the one-arm actions (a01-a09) joint 13
# moves most, in the kicks (a14, a15) joint 17 does, and the subjects used
# their right arm/leg; 1/2 etc. are on the performer's left/right.
MSR_ACTION3D_TO_KINECT_V1 = {
    1: "ShoulderLeft", 2: "ShoulderRight", 3: "ShoulderCenter", 4: "Spine",
    5: "HipLeft", 6: "HipRight", 7: "HipCenter",
    8: "ElbowLeft", 9: "ElbowRight", 10: "WristLeft", 11: "WristRight",
    12: "HandLeft", 13: "HandRight", 14: "KneeLeft", 15: "KneeRight",
    16: "AnkleLeft", 17: "AnkleRight", 18: "FootLeft", 19: "FootRight",
    20: "Head",
}


def swap_left_right_name(name: str) -> str:
    """The mirror-image joint name (``HandLeft`` <-> ``HandRight``) of a v1 joint."""
    if name.endswith("Left"):
        return name[:-4] + "Right"
    if name.endswith("Right"):
        return name[:-5] + "Left"
    return name


# --- Other skeletons' bone names (joint maps and retarget bone maps) ----------
# The presets in core/presets/ list names; the rules for reading them live here.

MIXAMO_PREFIX = "mixamorig:"
RIGIFY_PREFIXES = ("DEF-", "ORG-", "MCH-")
# Which Rigify layer a retarget bakes onto when an armature has several: the
# deforming bones, then the originals, then the bare metarig names.
RIGIFY_BAKE_ORDER = ("DEF-", "ORG-", "")


def strip_namespace(name: str) -> str:
    """``mixamorig:LeftArm`` / ``Character1:LeftArm`` -> ``LeftArm`` (FBX/Mixamo namespaces)."""
    return name.rsplit(":", 1)[-1]


def rigify_split(name: str) -> tuple[str, str]:
    """``DEF-thigh.L`` -> (``DEF-``, ``thigh.L``); names without a Rigify prefix -> ("", name)."""
    for p in RIGIFY_PREFIXES:
        if name.startswith(p):
            return p, name[len(p):]
    return "", name


def canonical_bone_name(name: str) -> str:
    """The name a preset is matched on: namespace and Rigify layer prefix dropped, case folded."""
    return rigify_split(strip_namespace(name))[1].lower()


def mirror_bone_name(name: str) -> str:
    """The other side's bone name under the common conventions.

    ``.L``/``.R`` and ``_L``/``_R`` suffixes (Rigify, Bandai), ``_l``/``_r``
    (Unreal), ``Left``/``Right`` anywhere (Mixamo, Rokoko, CMU BVH) and a lower
    ``l``/``r`` prefix before a capital (Daz: ``lThigh``).  Names with no side
    come back unchanged.
    """
    import re

    for a, b in ((".L", ".R"), ("_L", "_R"), ("_l", "_r"), (".l", ".r")):
        if name.endswith(a):
            return name[: -len(a)] + b
        if name.endswith(b):
            return name[: -len(b)] + a
        # Rigify twist/segment bones: thigh.L.001
        m = re.match(rf"^(.*){re.escape(a)}(\.\d+)$", name)
        if m:
            return m.group(1) + b + m.group(2)
        m = re.match(rf"^(.*){re.escape(b)}(\.\d+)$", name)
        if m:
            return m.group(1) + a + m.group(2)
    if "Left" in name:
        return name.replace("Left", "Right")
    if "Right" in name:
        return name.replace("Right", "Left")
    if re.match(r"^[lr][A-Z]", name):
        return ("r" if name[0] == "l" else "l") + name[1:]
    return name


# Engine joints by side: the mirror of an engine joint (``lfemur`` <-> ``rfemur``).
ENGINE_MIRROR = {n: ("r" + n[1:] if n[0] == "l" else "l" + n[1:])
                 if n[0] in "lr" and n not in ("root", "lowerback", "lowerneck") else n for n in JOINTS}
