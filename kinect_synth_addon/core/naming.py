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

# The paper's six control points.
PAPER_SIX = ("Head", "HipCenter", "HandLeft", "HandRight", "FootLeft", "FootRight")

JOINT_INDEX = {name: i for i, name in enumerate(JOINTS)}
PARENTS = tuple(-1 if PARENT_NAMES[n] is None else JOINT_INDEX[PARENT_NAMES[n]] for n in JOINTS)
