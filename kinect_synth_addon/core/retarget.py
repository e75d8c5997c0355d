"""Retargeting: an engine take onto another armature's bones (pure numpy).

The target is described by its rest pose in armature space (what Blender's
``bone.matrix_local`` / ``head_local`` / ``tail_local`` give, or a BVH's rest
pose) and a bone map (target bone -> engine joint; presets in
``core/presets/target/``: Rigify, Mixamo, Unreal mannequin).

Per mapped bone ``b`` driven by engine joint ``j``:

* rest alignment ``C_b`` (a T-pose/rest alignment step): the target's rest
  pose, taken to its T-pose when the map gives one (``tpose``, for BVH-style
  rests that are not T-poses), then swung so each bone points where the
  engine's rest pose points the corresponding segment (an A-pose rig's arms
  come up, a Rigify rig's straight legs open to the CMU stance).  The bone's
  roll never matters: everything is a world-space rotation.
* world rotation relative to the bone's rest ``g_b(t) = G_j(t) C_b`` with
  ``G_j`` the engine joint's global rotation; unmapped bones follow their
  parent (``g_b = g_parent``), and several bones may follow one joint (twist
  bones, extra spine bones).
* copies (a bone map's ``copies``: bone -> the mapped bone it copies): a copy
  follows its source's engine joint, ``g_c = G_j C_c``, with an alignment of
  its own: it aims where its source aims, turned by the rest rotation between
  the first bones of the two chains (the top copy and its source).  CMU's
  single ``fingers`` joint stands for all four fingers: the presets map it
  onto the middle finger and let index, ring and pinky copy the middle's
  phalanges, so each keeps its own rest spread (and roll) and takes the
  middle's curl; a copy's children follow it as unmapped bones do.
* finger joints (``FINGER_JOINTS``): a side whose engine hand, fingers and
  thumb never move in the take (the source had no finger joints) keeps the
  bones mapped to them (and their copies) at the rig's rest relative to the
  hand, instead of straightening them onto the engine's rest fingers.
* Blender's pose basis ``B_b^T (g_parent^T g_b) B_b`` (``B_b`` the bone's rest
  rotation), as quaternions made continuous over time.
* root motion: the engine root's path scaled by the ratio of leg lengths
  (target / engine), written as the location of the bone mapped to the root.
  With ``root_motion="ground"`` (game-style root motion; the Unreal preset's
  default when the rig has its ``root`` bone) a ground-level root bone above
  the pelvis carries the body's ground-plane translation and heading: it
  moves only in the armature's XY plane and turns only about Z (the heading of
  the engine root, as the database measures it), and the pelvis keeps the
  rest (height, tilt) as a location and rotation relative to it, so every
  bone's armature-space pose is the same as without root motion.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from .errors import KinectSynthError
from .jointmap import (MAIN_CHILD, PRESET_DIR, JointMapError, _field, _read_json, _shown, check_map_kind,
                       preset_names, swing)
from .naming import (ENGINE_MIRROR, JOINT_INDEX, JOINTS, canonical_bone_name, mirror_bone_name)
from .rotations import heading_of, matrix_to_quat, yaw_matrix

ROOT_MOTION_MODES = ("none", "ground")

FINGER_JOINTS = ("hand", "fingers", "thumb")  # engine joints l*/r* that carry the fingers (CMU topology)

CORE_JOINTS = ("root", "lowerback", "thorax", "head", "lhumerus", "lradius", "lwrist", "rhumerus", "rradius",
               "rwrist", "lfemur", "ltibia", "lfoot", "rfemur", "rtibia", "rfoot")


@dataclass
class TargetSkeleton:
    """A target armature's rest pose, armature space (metres as the armature has them)."""

    names: list
    parents: np.ndarray  # (B,) index of each bone's parent, -1 for none
    heads: np.ndarray  # (B, 3)
    tails: np.ndarray  # (B, 3)
    rest: np.ndarray  # (B, 3, 3) bone rest rotations (Blender: matrix_local's 3x3)
    tpose: np.ndarray | None = None  # (B, 3, 3) world rotation from the rest pose to the T-pose
    name: str = "target"

    def __post_init__(self):
        self.parents = np.asarray(self.parents, dtype=np.int64)
        self.heads = np.asarray(self.heads, dtype=np.float64).reshape(-1, 3)
        self.tails = np.asarray(self.tails, dtype=np.float64).reshape(-1, 3)
        u, _, vt = np.linalg.svd(np.asarray(self.rest, dtype=np.float64).reshape(-1, 3, 3))
        self.rest = u @ vt
        if self.tpose is None:
            self.tpose = np.broadcast_to(np.eye(3), self.rest.shape).copy()
        for b, p in enumerate(self.parents):
            if p >= b:
                raise KinectSynthError(f"target skeleton {self.name!r}: bones must be listed parents first "
                                       f"({self.names[b]!r} comes before its parent)")

    @property
    def index(self) -> dict:
        return {n: i for i, n in enumerate(self.names)}

    def turned(self, U) -> "TargetSkeleton":
        """The same skeleton with its armature space turned by the rotation ``U`` (itself for the identity)."""
        U = np.asarray(U, dtype=np.float64)
        if np.array_equal(U, np.eye(3)):
            return self
        return TargetSkeleton(self.names, self.parents, self.heads @ U.T, self.tails @ U.T, U @ self.rest,
                              U @ self.tpose @ U.T, self.name)

    def children(self, b: int) -> list[int]:
        return [int(c) for c in np.flatnonzero(self.parents == b)]

    def tpose_points(self):
        """Heads and tails (B, 3) with the skeleton in its T-pose."""
        H = np.empty_like(self.heads)
        for b, p in enumerate(self.parents):
            H[b] = self.heads[b] if p < 0 else H[p] + self.tpose[p] @ (self.heads[b] - self.heads[p])
        T = H + np.einsum("bij,bj->bi", self.tpose, self.tails - self.heads)
        return H, T

    def bones_by_joint(self, bone_map: dict) -> dict:
        """Engine joint -> index of the first bone ``bone_map`` (bone name -> engine joint) maps onto it."""
        idx = self.index
        by_joint = {}
        for b, j in bone_map.items():
            by_joint.setdefault(j, idx[b])
        return by_joint

    def leg_length(self, bone_map: dict) -> float | None:
        H, _ = self.tpose_points()
        by_joint = self.bones_by_joint(bone_map)
        out = []
        for s in "lr":
            chain = [s + "femur", s + "tibia", s + "foot"]
            if all(c in by_joint for c in chain):
                a, k, f = (H[by_joint[c]] for c in chain)
                out.append(np.linalg.norm(k - a) + np.linalg.norm(f - k))
        return float(np.mean(out)) if out else None

    @classmethod
    def from_bvh(cls, bvh, jmap):
        """A BVH skeleton (in engine world axes and metres) as a target, T-pose from its joint map."""
        from .jointmap import load_joint_map, source_rig

        jmap = load_joint_map(jmap)
        rig = source_rig(bvh, jmap)
        A, s = rig.A, rig.scale
        n = len(bvh.joints)
        P = np.zeros((n, 3))
        for i, j in enumerate(bvh.joints):
            P[i] = j.offset + (P[j.parent] if j.parent >= 0 else 0.0)
        heads = P @ A.T * s
        tails = heads.copy()
        for i, j in enumerate(bvh.joints):
            if j.end_site is not None and np.linalg.norm(j.end_site) > 0:
                tails[i] = heads[i] + A @ j.end_site * s
            elif j.children:
                tails[i] = heads[j.children[0]]
        rest = np.broadcast_to(A, (n, 3, 3)).copy()
        tpose = A @ rig.W @ A.T
        return cls([j.name for j in bvh.joints], [j.parent for j in bvh.joints], heads, tails, rest, tpose,
                   Path(bvh.path).stem)


# --- bone maps -----------------------------------------------------------------

@dataclass
class BoneMap:
    """Target bone names -> engine joints, as a preset gives them (before resolving on an armature)."""

    name: str
    bones: dict  # preset bone name -> engine joint
    prefixes: tuple = ("",)  # tried in order on the armature (Rigify: DEF-, ORG-, none)
    root_bone: str | None = None  # a ground-level root-motion bone above the pelvis (Unreal "root")
    description: str = ""
    root_motion: str = "none"  # default root motion when the armature has root_bone: "none" or "ground"
    copies: dict = field(default_factory=dict)  # preset bone -> the preset bone (in ``bones``) it copies
    path: str = ""  # the file it was read from ("" for a map built in code)

    @property
    def label(self) -> str:
        """The map in an error about an armature: its name and, for a user's file (not a preset), the file."""
        user_file = self.path and Path(self.path).parent != PRESET_DIR / "target"
        return f"{self.name!r} ({self.path})" if user_file else repr(self.name)

    @classmethod
    def from_dict(cls, d: dict, path: str = "") -> "BoneMap":
        """A bone map from its JSON form (a file's contents; ``path`` the file).

        The one check of a bone map: each error names the file (else the map's name), the field and what is
        wrong (``<file>: 'bones'.'Head' must be an engine joint (a string), got ["head"]``).
        """
        path = str(path)
        if not isinstance(d, dict):
            raise JointMapError(f"{path or 'bone map'}: a bone map is a JSON object "
                                f'({{"name": ..., "bones": {{target bone: engine joint}}, ...}}), got {_shown(d)}')
        where = path or (f"bone map {d['name']!r}" if d.get("name") else "bone map")
        check_map_kind(d, where, "target")
        name = d.get("name") or Path(path).stem
        for key, value in (("name", name), ("description", d.get("description", ""))):
            if not isinstance(value, str):
                raise JointMapError(f"{where}: {key!r} must be a string, got {_shown(value)}")
        bones = d.get("bones")
        if not isinstance(bones, dict) or not bones:
            raise JointMapError(f"{where}: a bone map needs a 'bones' object (target bone -> engine joint), "
                                f"got {_shown(bones)}")
        for b, j in bones.items():
            if not isinstance(j, str):
                raise JointMapError(f"{where}: {_field('bones', b)} must be an engine joint (a string), "
                                    f"got {_shown(j)}")
        mirror = d.get("mirror", False)
        if not isinstance(mirror, bool):
            raise JointMapError(f"{where}: 'mirror' must be true or false, got {_shown(mirror)}")
        bones = dict(bones)
        if mirror:
            for b, j in list(bones.items()):
                mb, mj = mirror_bone_name(b), ENGINE_MIRROR[j] if j in ENGINE_MIRROR else j
                if mb != b:
                    bones.setdefault(mb, mj)
                elif mj != j and mj not in bones.values():  # a side the mirror cannot read: "Bip01 L Thigh"
                    raise JointMapError(f"{where}: 'mirror' cannot name the other side of {b!r} ({j!r}): it reads "
                                        f"the sides .L/.R, _L/_R, _l/_r and Left/Right; give the {mj!r} bone too")
        bad = sorted({j for j in bones.values() if j not in JOINT_INDEX})
        if bad:
            raise JointMapError(f"{where}: 'bones': unknown engine joints {', '.join(map(repr, bad))}; engine joints "
                                f"are {', '.join(JOINTS)}")
        copies = d.get("copies")
        if copies is None:
            copies = {}
        if not isinstance(copies, dict):
            raise JointMapError(f"{where}: 'copies' must be an object (bone -> the mapped bone it copies), "
                                f"got {_shown(copies)}")
        for c, src in copies.items():
            if not isinstance(src, str):
                raise JointMapError(f"{where}: {_field('copies', c)} must be a bone name (a string), got {_shown(src)}")
        copies = dict(copies)
        if mirror:
            for c, src in list(copies.items()):
                mc = mirror_bone_name(c)
                j = bones.get(src)
                mj = ENGINE_MIRROR.get(j, j)
                if mc != c:
                    copies.setdefault(mc, mirror_bone_name(src))
                elif mj != j and not any(bones.get(s) == mj for s in copies.values()):  # "Bip01 L Finger1"
                    raise JointMapError(f"{where}: 'mirror' cannot name the other side of the copy {c!r} (of {src!r}, "
                                        f"{j!r}): it reads the sides .L/.R, _L/_R, _l/_r and Left/Right; give the "
                                        f"other side's copy too")
        for c, src in copies.items():
            if c in bones:
                raise JointMapError(f"{where}: {c!r} is both mapped to {bones[c]!r} and a copy of {src!r}")
            if src not in bones:
                raise JointMapError(f"{where}: {c!r} copies {src!r}, which is not a mapped bone of 'bones'")
        if "root" not in bones.values():
            raise JointMapError(f"{where}: some bone must follow the engine root")
        prefixes = d.get("prefixes", [""])
        if isinstance(prefixes, str):  # one prefix ("mixamorig:"), not its letters
            prefixes = [prefixes]
        if not isinstance(prefixes, list) or not prefixes or not all(isinstance(x, str) for x in prefixes):
            raise JointMapError(f"{where}: 'prefixes' must be a list of bone name prefixes tried in order "
                                f'(such as ["mixamorig:", ""]; "" for the bare names), got {_shown(prefixes)}')
        root_bone = d.get("root_bone")
        if root_bone is not None and not (isinstance(root_bone, str) and root_bone):
            raise JointMapError(f"{where}: 'root_bone' must be a bone name (a string) or null, got {_shown(root_bone)}")
        root_motion = d.get("root_motion")
        root_motion = "none" if root_motion is None else root_motion
        if not (isinstance(root_motion, str) and root_motion.lower() in ROOT_MOTION_MODES):
            raise JointMapError(f"{where}: 'root_motion' must be one of {', '.join(ROOT_MOTION_MODES)}, "
                                f"got {_shown(d.get('root_motion'))}")
        root_motion = root_motion.lower()
        if root_motion != "none" and not root_bone:
            raise JointMapError(f"{where}: 'root_motion' {root_motion!r} needs a 'root_bone' (the ground-level bone)")
        return cls(name, bones, tuple(prefixes), root_bone, d.get("description", ""), root_motion, copies, path)

    def resolve_root_bone(self, bone_names) -> str | None:
        """The armature's bone for :attr:`root_bone` (exact, with a prefix, or by canonical name), or None."""
        if not self.root_bone:
            return None
        names = list(bone_names)
        exact = set(names)
        for p in self.prefixes:
            if p + self.root_bone in exact:
                return p + self.root_bone
        key = canonical_bone_name(self.root_bone)
        return next((n for n in names if canonical_bone_name(n) == key), None)

    def _finder(self, bone_names):
        """A function: preset bone name -> the armature's bone (exact with a prefix, else by canonical name,
        preferring the layer the preset asks for: DEF- before ORG-), or None."""
        names = list(bone_names)
        exact = set(names)
        canon = {}
        for n in names:
            canon.setdefault(canonical_bone_name(n), []).append(n)

        def find(b):
            for p in self.prefixes:
                if p + b in exact:
                    return p + b
            cands = canon.get(canonical_bone_name(b), [])
            for p in self.prefixes:
                hit = next((c for c in cands if c.startswith(p) and (p or ":" in c or c.lower() == b.lower())), None)
                if hit:
                    return hit
            return cands[0] if cands else None

        return find

    def resolve(self, bone_names) -> tuple[dict, list]:
        """(armature bone -> engine joint, preset bones not found) on an armature's bone names."""
        find = self._finder(bone_names)
        out, missing = {}, []
        for b, j in self.bones.items():
            hit = find(b)
            if hit is None:
                missing.append(b)
            else:
                out[hit] = j
        return out, missing

    def resolve_copies(self, bone_names) -> dict:
        """The :attr:`copies` the armature has: armature bone -> the armature bone it copies (both found)."""
        find = self._finder(bone_names)
        out = {}
        for c, src in self.copies.items():
            hc, hs = find(c), find(src)
            if hc is not None and hs is not None and hc != hs:
                out[hc] = hs
        return out


def load_bone_map(name_or_path) -> BoneMap:
    if isinstance(name_or_path, BoneMap):
        return name_or_path
    p = Path(str(name_or_path)).expanduser()
    if not (p.suffix.lower() == ".json" and p.is_file()):
        p = PRESET_DIR / "target" / f"{name_or_path}.json"
        if not p.is_file():
            raise JointMapError(f"no bone map preset or file {name_or_path!r}; presets: "
                                f"{', '.join(preset_names('target'))}")
    return BoneMap.from_dict(_read_json(p), str(p))


def detect_bone_map(bone_names, presets=None) -> tuple[BoneMap, dict]:
    """The target preset that finds the engine's core joints on these bones; (preset, resolved map)."""
    presets = [load_bone_map(n) for n in (presets or preset_names("target"))]
    best = None
    for bm in presets:
        resolved, missing = bm.resolve(bone_names)
        covered = {j for j in resolved.values()}
        core = sum(j in covered for j in CORE_JOINTS) / len(CORE_JOINTS)
        score = (core, len(resolved) / max(len(bm.bones), 1))
        if best is None or score > best[0]:
            best = (score, bm, resolved, missing)
    (core, _), bm, resolved, missing = best
    if core < 1.0:
        lacking = [j for j in CORE_JOINTS if j not in set(resolved.values())]
        raise JointMapError(f"no bone map preset fits this armature: closest {bm.name!r} finds no bone for "
                            f"{', '.join(lacking)}; pass a bone map file (see core/presets/target/)")
    return bm, resolved


# --- the retarget --------------------------------------------------------------

@dataclass
class RetargetResult:
    bone_names: list  # bones that get keys (mapped bones and those below them)
    quats: np.ndarray  # (T, K, 4) pose basis rotations (w, x, y, z), continuous over time
    root_bone: str  # the bone mapped to the engine root (pelvis): gets location keys
    location: np.ndarray  # (T, 3) its pose basis location
    scale: float  # target / engine leg length
    world_rotations: np.ndarray = field(repr=False, default=None)  # (T, B, 3, 3) g_b for every bone
    root_motion: str = "none"
    motion_bone: str | None = None  # with root motion: the ground-level bone (also in bone_names)
    motion_location: np.ndarray | None = None  # (T, 3) its pose basis location

    @property
    def locations(self) -> dict:
        """Every bone that gets location keys -> (T, 3) pose basis location."""
        out = {self.root_bone: self.location}
        if self.motion_bone is not None:
            out[self.motion_bone] = self.motion_location
        return out


def _alignment(target: TargetSkeleton, mapping: dict, skeleton, copies: dict | None = None) -> np.ndarray:
    """C_b (B, 3, 3) for every bone (identity for unmapped ones).

    A mapped bone is swung so it aims (at the head of its nearest mapped descendant on its joint's chain, else
    along itself) where the engine's rest pose aims the joint.  A copy (``copies``: bone -> mapped bone) aims
    where its source aims, turned by the rest rotation between the first bones of the two chains (the top copy
    and its source: the finger spread), so every copied finger keeps its spread and takes the source's shape
    (straight fingers for CMU's straight rest hand, whatever each finger's own rest curl)."""
    H, Tl = target.tpose_points()
    eng = skeleton.rest_positions()
    idx = target.index
    by_bone = {idx[b]: JOINT_INDEX[j] for b, j in mapping.items()}
    copy_of = {idx[c]: idx[s] for c, s in (copies or {}).items()}
    C = target.tpose.copy()
    aim = {}  # mapped bone -> (its aim in the T-pose, the engine's rest direction, the descendant aimed at)

    def chain(j):
        out, c = [], MAIN_CHILD.get(JOINTS[j])
        while c is not None:
            out.append(JOINT_INDEX[c])
            c = MAIN_CHILD.get(c)
        return out

    for b, j in by_bone.items():
        if JOINTS[j] == "root":
            continue
        below = chain(j)
        # the nearest mapped descendant bone whose joint continues j's chain
        found, stack = None, list(target.children(b))
        best = None
        while stack:
            c = stack.pop(0)
            jc = by_bone.get(c)
            if jc is None:
                stack += target.children(c)
                continue
            if jc in below and (best is None or below.index(jc) < best):
                best, found = below.index(jc), c
        if found is not None:
            t_dir = H[found] - H[b]
            e_dir = eng[by_bone[found]] - eng[j]
        else:
            t_dir = Tl[b] - H[b]
            last = below[-1] if below else j
            e_dir = eng[last] + skeleton.bone_vectors[last] - eng[j]
        C[b] = swing(t_dir, e_dir) @ target.tpose[b]
        aim[b] = (t_dir, e_dir, found)

    t_copy = {}
    for c, s in copy_of.items():  # a copy aims at its counterpart of what its source aims at, else along itself
        t_copy[c] = Tl[c] - H[c]
        found = aim[s][2] if s in aim else None
        if found is not None:
            stack = list(target.children(c))
            while stack:
                k = stack.pop(0)
                if copy_of.get(k) == found:
                    t_copy[c] = H[k] - H[c]
                    break
                stack += target.children(k)
    for c, s in copy_of.items():
        if s not in aim:  # (a copy of the root bone: the same alignment)
            C[c] = C[s]
            continue
        top = c
        while target.parents[top] in copy_of:
            top = target.parents[top]
        s0 = copy_of[top]
        spread = swing(aim[s0][0], t_copy[top]) if s0 in aim else np.eye(3)
        C[c] = swing(t_copy[c], spread @ aim[s][1]) @ target.tpose[c]
    return C


def facing_turn(target: TargetSkeleton, mapping: dict) -> np.ndarray:
    """The turn about Z, a multiple of 90 degrees, that makes a rig built facing another way in its armature
    space (+Y, +X or -X) face the engine's way (-Y, its left at +X): from its hips, else its shoulders (the
    bones ``mapping`` gives them, in its T-pose); the identity when it faces -Y already or shows no sides."""
    H, _ = target.tpose_points()
    by_joint = target.bones_by_joint(mapping)
    for l, r in (("lfemur", "rfemur"), ("lhumerus", "rhumerus"), ("lclavicle", "rclavicle")):
        if l in by_joint and r in by_joint:
            left = H[by_joint[l]] - H[by_joint[r]]
            if np.hypot(left[0], left[1]) > 1e-6 * max(1.0, float(np.abs(H).max())):
                break
    else:
        return np.eye(3)
    k = int(np.round(np.arctan2(left[1], left[0]) / (np.pi / 2))) % 4  # the rig's left is k quarter turns from +X
    c, s = ((1, 0), (0, -1), (-1, 0), (0, 1))[k]  # cos, sin of -k quarter turns: exact
    return np.array([[c, -s, 0], [s, c, 0], [0, 0, 1]], dtype=np.float64)


def has_finger_motion(motion, side: str, tol: float = 1e-5) -> bool:
    """True when the take moves the engine's hand, fingers or thumb joints (``FINGER_JOINTS``) of ``side``
    ("l"/"r", either case); a source without finger joints leaves them at identity all through."""
    rows = [JOINT_INDEX[side.lower() + j] for j in FINGER_JOINTS]
    return bool(len(motion) and np.abs(motion.rotvecs[:, rows]).max() > tol)


def _is_ancestor(target: TargetSkeleton, a: int, b: int) -> bool:
    p = target.parents[b]
    while p >= 0:
        if p == a:
            return True
        p = target.parents[p]
    return False


def retarget(motion, target: TargetSkeleton, bone_map, scale: float | str = "auto", root_motion: str | None = None,
             root_bone: str | None = None, copies: dict | None = None) -> RetargetResult:
    """Bone rotations (and root location) that put ``target`` in the poses of an engine ``motion``.

    ``bone_map``: a :class:`BoneMap` (resolved on the target's bone names, its copies too) or a resolved
    {armature bone: engine joint}; ``copies``: {armature bone: the mapped armature bone it copies (it follows
    that bone's engine joint, aimed with its own rest spread: see the module notes)} (default: the BoneMap's,
    none for a plain dict).  A side whose take never moves the engine's finger joints keeps its fingers at rest.
    ``root_motion``: "none" (the bone mapped to the engine root carries all of the motion), "ground"
    (``root_bone``, a bone above it, carries the ground-plane translation and heading) or None: the
    bone map's default ("ground" for the Unreal preset when the armature has its root bone)."""
    if isinstance(bone_map, BoneMap):
        mapping, missing = bone_map.resolve(target.names)
        if copies is None:
            copies = bone_map.resolve_copies(target.names)
        if root_bone is None:
            root_bone = bone_map.resolve_root_bone(target.names)
        if root_motion is None:
            root_motion = bone_map.root_motion if root_bone is not None else "none"
    else:
        mapping = dict(bone_map)
    copies = dict(copies or {})
    root_motion = (root_motion or "none").lower()
    if root_motion not in ROOT_MOTION_MODES:
        raise KinectSynthError(f"root motion must be one of {', '.join(ROOT_MOTION_MODES)}, not {root_motion!r}")
    unknown = [b for b in list(mapping) + list(copies) if b not in target.index]
    if unknown:
        raise KinectSynthError(f"bone map names bones the armature lacks: {', '.join(unknown[:6])}")
    bad = [f"{c} -> {s}" for c, s in copies.items() if s not in mapping or c in mapping]
    if bad:
        raise KinectSynthError(f"a copied bone must be a mapped bone and a copy not mapped itself: "
                               f"{', '.join(bad[:6])}")
    roots = [b for b, j in mapping.items() if j == "root"]
    if not roots:
        raise KinectSynthError("the bone map has no bone for the engine root")
    idx = target.index
    root_b = min((idx[b] for b in roots))
    by_bone = {idx[b]: JOINT_INDEX[j] for b, j in mapping.items()}
    copy_of = {idx[c]: idx[s] for c, s in copies.items()}
    motion_b = None
    if root_motion == "ground":
        if not root_bone or root_bone not in idx:
            raise KinectSynthError(f"ground root motion needs a ground-level root bone above "
                                   f"{target.names[root_b]!r}" + (f"; {target.name!r} has no bone {root_bone!r}"
                                                                   if root_bone else " (none given)"))
        motion_b = idx[root_bone]
        if not _is_ancestor(target, motion_b, root_b):
            raise KinectSynthError(f"root motion bone {root_bone!r} is not above {target.names[root_b]!r} "
                                   f"in {target.name!r}: moving it would not move the body")
        if motion_b in by_bone or motion_b in copy_of:
            raise KinectSynthError(f"root motion bone {root_bone!r} is also mapped to engine joint "
                                   f"{JOINTS[by_bone.get(motion_b, by_bone.get(copy_of.get(motion_b)))]!r}")

    U = facing_turn(target, mapping)  # a rig facing +Y (or +-X) is retargeted facing the engine's -Y, then turned back
    armature = target
    target = target.turned(U)
    if scale == "auto":
        lt = target.leg_length(mapping)
        scale = lt / engine_leg_length(motion.skeleton) if lt else 1.0
    scale = float(scale)

    _, G = motion.skeleton.fk(motion.root_pos, motion.rotvecs, return_rotations=True)
    C = _alignment(target, mapping, motion.skeleton, copies)
    # a side whose take has no finger motion keeps its finger bones at rest relative to the hand (not
    # straightened onto the engine's rest fingers): they and their copies follow their parents
    still = {JOINT_INDEX[s + j] for s in "lr" if not has_finger_motion(motion, s) for j in FINGER_JOINTS}
    moving = {b: j for b, j in by_bone.items() if j not in still}
    copy_of = {c: s for c, s in copy_of.items() if s in moving}
    T, B = len(motion), len(target.names)
    yaw = None
    if motion_b is not None:  # the heading of the body, continuous over time (no wrap at +-180 degrees)
        yaw = np.unwrap(heading_of(G[:, JOINT_INDEX["root"]]))
    g = np.empty((T, B, 3, 3))
    active = np.zeros(B, dtype=bool)  # bones at or below a mapped bone
    for b, p in enumerate(target.parents):
        if b in moving:
            g[:, b] = G[:, moving[b]] @ C[b]
            active[b] = True
        elif b in copy_of:  # the source's engine joint, with the copy's own alignment
            g[:, b] = G[:, moving[copy_of[b]]] @ C[b]
            active[b] = True
        elif b == motion_b:
            g[:, b] = yaw_matrix(yaw)
            active[b] = True
        elif p >= 0:
            g[:, b] = g[:, p]
            active[b] = active[p]
        else:
            g[:, b] = np.eye(3)
    gp = np.empty_like(g)
    for b, p in enumerate(target.parents):
        gp[:, b] = g[:, p] if p >= 0 else np.eye(3)
    L = np.swapaxes(gp, -1, -2) @ g
    basis = np.swapaxes(target.rest, -1, -2)[None] @ L @ target.rest[None]
    keep = np.flatnonzero(active)
    q = continuous_quats(matrix_to_quat(basis[:, keep]))
    p = motion.root_pos * scale  # where the pelvis head goes (armature space)
    motion_loc = None
    if motion_b is None:
        loc = (p - target.heads[root_b]) @ target.rest[root_b]  # B^T (p - head) per frame
    else:
        # bones from the root bone down to the pelvis turn with the root: pelvis head = P_r + g_r (h_b - h_r)
        off = np.einsum("tij,j->ti", g[:, motion_b], target.heads[root_b] - target.heads[motion_b])
        P_r = p - off
        P_r[:, 2] = target.heads[motion_b, 2]  # the root stays on its ground level
        motion_loc = (P_r - target.heads[motion_b]) @ target.rest[motion_b]  # its parents stay at rest
        d = p - P_r - off  # what is left for the pelvis: its height above the root, in armature space
        loc = np.einsum("tji,tj->ti", gp[:, root_b], d) @ target.rest[root_b]  # B^T g_parent^T d
    if target is not armature:  # the world rotations in the rig's own armature space (the keys are the bones' own)
        g = U.T @ g @ U
    return RetargetResult([target.names[b] for b in keep], q, target.names[root_b], loc, scale, g, root_motion,
                          target.names[motion_b] if motion_b is not None else None, motion_loc)


def foot_lock_on(motion, target: TargetSkeleton, bone_map, **kw):
    """:func:`.footlock.foot_lock` for the character the take goes on: the lock's leg IK runs on the take's
    skeleton given the character's hips, thighs, shins and feet (its T-pose, in the take's metres: divided by
    the retarget's scale), so the character's own ankles stay pinned, not only the engine's (the retarget
    keeps the rotations, under which legs of other proportions slide).  ``bone_map`` as :func:`retarget` takes
    it.  Returns the locked take, on the take's own skeleton, and the report (measured on those legs)."""
    from .footlock import LEGS, foot_lock
    from .motion import Motion
    from .skeleton import Skeleton

    mapping = bone_map.resolve(target.names)[0] if isinstance(bone_map, BoneMap) else dict(bone_map)
    target = target.turned(facing_turn(target, mapping))
    sk = motion.skeleton
    lt = target.leg_length(mapping)
    by_joint = target.bones_by_joint(mapping)
    if not lt or "root" not in by_joint:
        return foot_lock(motion, **kw)
    k = lt / engine_leg_length(sk)  # target units per take metre, as the retarget scales the root path
    H, _ = target.tpose_points()
    offsets = sk.offsets.copy()
    for chain in LEGS.values():  # hip, knee, ankle, toe joints
        for parent, joint in zip(("root",) + chain[:-1], chain):
            if joint not in by_joint or parent not in by_joint:
                break
            d = H[by_joint[joint]] - H[by_joint[parent]]
            if parent == "root":  # the hip where the character has it (the pelvis bone turns rigidly with the root)
                offsets[JOINT_INDEX[joint]] = d / k
            else:  # along the take's bone (the retarget aims the character's bone there), the character's length
                e = sk.offsets[JOINT_INDEX[joint]]
                offsets[JOINT_INDEX[joint]] = e / np.linalg.norm(e) * np.linalg.norm(d) / k
    legs = Skeleton(offsets, sk.bone_vectors, sk.name, dict(sk.meta), dict(sk.markers))
    locked, report = foot_lock(Motion(legs, motion.fps, motion.root_pos, motion.rotvecs, motion.name, motion.source,
                                      dict(motion.meta)), **kw)
    return Motion(sk, locked.fps, locked.root_pos, locked.rotvecs, locked.name, locked.source, locked.meta), report


def engine_leg_length(skeleton) -> float:
    """Hip to knee to ankle bone lengths (mean of both legs), as :meth:`TargetSkeleton.leg_length` measures."""
    p = skeleton.rest_positions()
    out = []
    for s in "lr":
        a, k, f = (p[JOINT_INDEX[s + n]] for n in ("femur", "tibia", "foot"))
        out.append(np.linalg.norm(k - a) + np.linalg.norm(f - k))
    return float(np.mean(out))


def continuous_quats(q: np.ndarray) -> np.ndarray:
    """Quaternions (T, ..., 4) with w >= 0 on the first frame and no sign flips over time."""
    q = np.array(q, dtype=np.float64, copy=True)
    q *= np.where(q[:1, ..., :1] < 0, -1.0, 1.0)
    if len(q) > 1:
        d = np.einsum("t...i,t...i->t...", q[1:], q[:-1])
        flips = np.concatenate([np.ones((1,) + d.shape[1:]), np.cumprod(np.where(d < 0, -1.0, 1.0), axis=0)])
        q *= flips[..., None]
    return q


def target_fk(target: TargetSkeleton, result: RetargetResult) -> np.ndarray:
    """Posed bone head positions (T, B, 3) in armature space, from a retarget's world rotations and
    location keys, as Blender poses them: head = P_parent + g_parent (h - h_parent + R_rest loc)."""
    g = result.world_rotations
    T, B = g.shape[:2]
    locs = {target.index[n]: v for n, v in result.locations.items()}
    P = np.empty((T, B, 3))
    for b, p in enumerate(target.parents):
        rel = np.broadcast_to(target.heads[b] - (target.heads[p] if p >= 0 else 0.0), (T, 3))
        if b in locs:
            rel = rel + locs[b] @ target.rest[b].T
        if p < 0:
            P[:, b] = rel
        else:
            P[:, b] = P[:, p] + np.einsum("tij,tj->ti", g[:, p], rel)
    return P


def quats_to_matrices(q):
    from .rotations import quat_to_matrix

    return quat_to_matrix(q)
