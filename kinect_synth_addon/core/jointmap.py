"""Joint maps: motion of other skeletons onto the engine's 87-DOF rig.

A :class:`JointMap` is data (a preset file in ``core/presets/source/`` or the
user's own JSON): which source joint drives each engine joint, the source's
axes and units, and the source's T-pose.  :func:`map_bvh` turns a parsed BVH of
that skeleton into an engine :class:`~.motion.Motion`.

The maths, with every rotation a world-space rotation relative to a rest pose:

* ``F_s(t)``: the source joint's global rotation from its BVH channels
  (relative to the BVH rest pose, in the source's world axes).
* ``W_s``: the source joint's global rotation in its *T-pose* relative to its
  BVH rest pose (``rest`` in the preset; identity when the BVH rest pose already
  is a T-pose, as for Daz, Mixamo and Rokoko exports).  Bandai's BVH rest
  pose is every bone along its local X axis, so its preset spells each
  joint's T-pose axes out.
* ``A``: the source world axes -> the engine's (Z up, facing -Y, left +X).
* ``S_j``: the rest alignment of engine joint ``j``: the smallest world
  rotation taking the engine's reference bone direction (CMU rest) onto the
  source's T-pose bone direction.  It keeps rotations meaning the same thing
  in a database that mixes skeletons (a CMU rest pose has its legs apart, a
  Bandai T-pose has them straight down).

The engine global rotation is then ``H_j = A F_s W_s^T A^T S_j`` (so
``Q_j = W_s^T A^T S_j`` in ``G_j = G^s_j Q_j``) and the local rotation
``R_j = H_parent^T H_j``.  The clip's :class:`~.skeleton.Skeleton` is built
from the source's T-pose with ``offsets_j = S_parent^T (p_j - p_parent)``:
engine FK then puts every mapped joint exactly where the source had it.

Engine joints without a source joint:

* between two mapped joints (Bandai has one neck bone for our two): placed
  on the source segment in the reference proportions and rigid with the
  joint above (local identity), which keeps positions exact; or, listed in
  the preset's ``spread``, sharing the rotation of the mapped joint above
  equally (a curved chain; its end is slightly off the source's).
* beyond the source's last joint (no fingers, no thumb): reference bones
  scaled to the subject, identity rotation.

Source joints the map does not name (Bandai's ground ``joint_Root``, Daz's
buttocks and eyes) still move their children: positions and rotations come
from the source's full forward kinematics.
"""

from __future__ import annotations

import codecs
import difflib
import json
import os
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from . import jsontext
from .errors import KinectSynthError, MotionFileError
from .naming import JOINT_INDEX, JOINTS, PARENTS, canonical_bone_name
from .rotations import matrix_to_rotvec, rotvec_to_matrix

PRESET_DIR = Path(__file__).resolve().parent / "presets"

# The child that continues each engine joint's chain (the rest have one child or none).
MAIN_CHILD = {"root": "lowerback", "thorax": "lowerneck", "lwrist": "lhand", "rwrist": "rhand"}
for _j, _p in enumerate(PARENTS):
    if _p >= 0:
        MAIN_CHILD.setdefault(JOINTS[_p], JOINTS[_j])
del _j, _p
CHILDREN = {n: [JOINTS[j] for j, p in enumerate(PARENTS) if p == JOINT_INDEX[n]] for n in JOINTS}

_AXES = {"+X": (1, 0, 0), "-X": (-1, 0, 0), "+Y": (0, 1, 0), "-Y": (0, -1, 0), "+Z": (0, 0, 1), "-Z": (0, 0, -1)}


class JointMapError(KinectSynthError):
    """A joint map or bone map that cannot be used (bad preset, missing joints)."""


_MAP_KINDS = {"source": ("joint map", "for a mocap library"), "target": ("bone map", "for a character")}
# the fields each kind of map file has (anything else is a typo: "bone_mpa" must not be ignored)
MAP_KEYS = {"source": ("name", "kind", "description", "up", "forward", "units", "joints", "rest", "spread"),
            "target": ("name", "kind", "description", "prefixes", "mirror", "root_bone", "root_motion", "bones",
                       "copies")}


class _RepeatedKeys(dict):
    """A JSON object of a map file that gives a key twice (``repeated``); JSON itself keeps the last value."""

    repeated: tuple = ()


def _map_object(pairs):
    """``json.loads``' object_pairs_hook for map files: a dict that remembers the keys given twice."""
    d = dict(pairs)
    if len(d) < len(pairs):
        seen, repeated = set(), []
        for k, _ in pairs:
            if k in seen and k not in repeated:
                repeated.append(k)
            seen.add(k)
        d = _RepeatedKeys(d)
        d.repeated = tuple(repeated)
    return d


def _repeated_key(value, keys=()):
    """The keys leading to the first key a map file gives twice in one object (``('bones', 'Head')``), or None."""
    if isinstance(value, dict):
        if getattr(value, "repeated", ()):
            return keys + (value.repeated[0],)
        for k, v in value.items():
            found = _repeated_key(v, keys + (k,))
            if found:
                return found
    return None


def check_map_kind(d: dict, where: str, kind: str) -> None:
    """A map file's ``kind`` is ``kind`` ("source": a mocap library's joint map, the default of one; "target":
    a character's bone map): the other kind, or anything else, is an error naming ``where``; so is a field
    this kind of map does not have (a typo) and a key given twice in one object (JSON keeps the last one)."""
    other = "target" if kind == "source" else "source"
    got = d.get("kind", kind)
    what = _MAP_KINDS[kind][0]
    other_what, other_of = _MAP_KINDS[other]
    if got == other:
        raise JointMapError(f"{where}: this is a {other_what} {other_of} (kind \"{other}\"), not a {what} "
                            f"(kind \"{kind}\")")
    if got != kind:
        raise JointMapError(f"{where}: 'kind' must be \"{kind}\" for a {what}, got {_shown(got)}")
    unknown = [k for k in d if k not in MAP_KEYS[kind]]
    if unknown:
        close = difflib.get_close_matches(str(unknown[0]), MAP_KEYS[kind], n=1)
        raise JointMapError(f"{where}: unknown field {_shown(unknown[0])}"
                            + (f" (did you mean {close[0]!r}?)" if close else "")
                            + f"; a {what} has {', '.join(MAP_KEYS[kind])}")
    repeated = _repeated_key(d)
    if repeated:
        raise JointMapError(f"{where}: {_field(*repeated)} is given twice; give each key once (JSON would keep "
                            f"only the last one)")


def _shown(value) -> str:
    """A value from a map file as the user wrote it (JSON), shortened: for "..., got <value>"."""
    try:
        text = json.dumps(value, ensure_ascii=False)
    except (TypeError, ValueError):
        text = repr(value)
    return text if len(text) <= 60 else text[:57] + "..."


def _field(*keys) -> str:
    """A place in a map file: ``'joints'.'head'``."""
    return ".".join(repr(k) for k in keys)


def axis_vector(label: str, what: str = "an axis label") -> np.ndarray:
    """``"+Y"`` (or ``"y"``, ``"-z"``) as a unit vector; ``what`` names the value in the error."""
    key = label.strip().upper() if isinstance(label, str) else None
    if key in ("X", "Y", "Z"):
        key = "+" + key
    if key not in _AXES:
        raise JointMapError(f"{what} must be an axis ({', '.join(_AXES)}), got {_shown(label)}")
    return np.array(_AXES[key], dtype=np.float64)


def axis_label(v) -> str:
    v = np.asarray(v, dtype=np.float64)
    k = int(np.argmax(np.abs(v)))
    return ("+" if v[k] > 0 else "-") + "XYZ"[k]


def world_to_engine(up: str, forward: str) -> np.ndarray:
    """The rotation taking a source's world axes (its up and facing) to the engine's."""
    u, f = axis_vector(up), axis_vector(forward)
    if abs(u @ f) > 1e-9:
        raise JointMapError(f"up {up!r} and forward {forward!r} must be perpendicular")
    left = np.cross(u, f)  # left = up x forward in a right-handed frame
    src = np.stack([left, f, u], axis=1)  # columns: left, forward, up in source axes
    eng = np.array([[1.0, 0.0, 0.0], [0.0, -1.0, 0.0], [0.0, 0.0, 1.0]]).T  # left +X, forward -Y, up +Z
    return eng @ src.T


def axes_rotation(spec: dict, where: str = "rest axes") -> np.ndarray:
    """A rotation from where two (or three) of its local axes point: {"x": "+Y", "y": "-X"}.

    ``where`` names the spec in errors (``<file>: 'rest'.'Hips'``).
    """
    if not isinstance(spec, dict):
        raise JointMapError(f"{where} must be an object giving where the joint's axes point in the T-pose, "
                            f'such as {{"x": "+Y", "y": "-X"}}, got {_shown(spec)}')
    cols = {}
    for k, v in spec.items():
        if str(k).lower() not in ("x", "y", "z"):
            raise JointMapError(f"{where}: the axes are x, y and z, got {k!r}")
        cols["xyz".index(str(k).lower())] = axis_vector(v, f"{where}.{k!r}")
    if len(cols) < 2:
        raise JointMapError(f"{where}: give at least two axes (x, y, z), got {_shown(spec)}")
    M = np.zeros((3, 3))
    for i, v in cols.items():
        M[:, i] = v
    missing = [i for i in range(3) if i not in cols]
    if missing:
        i = missing[0]
        M[:, i] = np.cross(M[:, (i + 1) % 3], M[:, (i + 2) % 3])
    if not np.allclose(M.T @ M, np.eye(3), atol=1e-9) or np.linalg.det(M) < 0:
        raise JointMapError(f"{where}: rest axes {spec} are not a right-handed frame")
    return M


def swing(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """The smallest rotation taking direction ``a`` onto direction ``b`` (3x3)."""
    a = np.asarray(a, dtype=np.float64)
    b = np.asarray(b, dtype=np.float64)
    na, nb = np.linalg.norm(a), np.linalg.norm(b)
    if na < 1e-9 or nb < 1e-9:
        return np.eye(3)
    a, b = a / na, b / nb
    axis = np.cross(a, b)
    s, c = np.linalg.norm(axis), float(np.clip(a @ b, -1.0, 1.0))
    if s < 1e-12:
        if c > 0:
            return np.eye(3)
        perp = np.cross(a, [1.0, 0.0, 0.0])
        if np.linalg.norm(perp) < 1e-6:
            perp = np.cross(a, [0.0, 1.0, 0.0])
        return rotvec_to_matrix(perp / np.linalg.norm(perp) * np.pi)
    return rotvec_to_matrix(axis / s * np.arctan2(s, c))


# --- the map as data ---------------------------------------------------------

@dataclass
class JointMap:
    """How one source skeleton's joints drive the engine's (see the module docstring)."""

    name: str
    joints: dict  # engine joint -> source joint name, or None
    up: str = "+Y"
    forward: str = "+Z"
    units: str = "auto"
    # source joint -> (3, 3) T-pose rotation relative to the BVH rest; given as axes ({"x": "+Y", "y": "-X"}, as
    # in a file) or as matrices, or "tpose" for none
    rest: dict = field(default_factory=dict)
    spread: tuple = ()  # a list, or one engine joint's name
    description: str = ""
    path: str = ""  # the file it was read from ("" for a map built in code)

    def __post_init__(self):
        self._check()

    @property
    def where(self) -> str:
        """What an error about this map's contents starts with: its file, else its name."""
        return self.path or f"joint map {self.name!r}"

    @property
    def label(self) -> str:
        """The map in an error about a motion file: its name and, when read from one, its file."""
        return f"{self.name!r} ({self.path})" if self.path else repr(self.name)

    def _check(self):
        """Every check of a map's fields (a map file's or one built in code): each error names the map's
        file (else its name), the field and what is wrong, before any motion file is touched."""
        from .bvh import UNIT_SCALES

        w = self.where
        for key in ("name", "description"):
            if not isinstance(getattr(self, key), str):
                raise JointMapError(f"{w}: {key!r} must be a string, got {_shown(getattr(self, key))}")
        if not isinstance(self.joints, dict):
            raise JointMapError(f"{w}: a joint map needs a 'joints' object (engine joint -> source joint), "
                                f"got {_shown(self.joints)}")
        unknown = [j for j in self.joints if j not in JOINT_INDEX]
        if unknown:
            raise JointMapError(f"{w}: 'joints': unknown engine joints {', '.join(map(repr, unknown))}; "
                                f"engine joints are {', '.join(JOINTS)}")
        driven = {}  # source joint -> the engine joint it drives
        for j in JOINTS:
            s = self.joints.get(j)
            if s is None:
                continue
            if not isinstance(s, str) or not s:
                raise JointMapError(f"{w}: {_field('joints', j)} must be a bone name (a string) or null, "
                                    f"got {_shown(s)}")
            if s in driven:  # its two engine joints would sit on one point: the second is null (placed on the bone)
                raise JointMapError(f"{w}: 'joints': {s!r} is given for both {driven[s]!r} and {j!r}; a source joint "
                                    f"drives one engine joint (give the other null)")
            driven[s] = j
        if not self.joints.get("root"):
            raise JointMapError(f"{w}: the engine root must have a source joint ('joints'.'root')")
        self.joints = {j: self.joints.get(j) for j in JOINTS}
        up = axis_vector(self.up, f"{w}: 'up'")
        forward = axis_vector(self.forward, f"{w}: 'forward'")
        if abs(up @ forward) > 1e-9:
            raise JointMapError(f"{w}: 'up' {self.up!r} and 'forward' {self.forward!r} must be perpendicular")
        if not (isinstance(self.units, str) and (self.units == "auto" or self.units in UNIT_SCALES)):
            raise JointMapError(f"{w}: 'units' must be \"auto\" or one of {', '.join(UNIT_SCALES)}, "
                                f"got {_shown(self.units)}")
        spread = (self.spread,) if isinstance(self.spread, str) else self.spread
        if not isinstance(spread, (list, tuple)):
            raise JointMapError(f"{w}: 'spread' must be a list of engine joints, got {_shown(self.spread)}")
        for j in spread:
            if not isinstance(j, str) or j not in JOINT_INDEX:
                raise JointMapError(f"{w}: 'spread' lists {_shown(j)}, which is not an engine joint; engine joints "
                                    f"are {', '.join(JOINTS)}")
            if self.joints[j]:
                raise JointMapError(f"{w}: 'spread' joint {j!r} must be an engine joint without a source joint "
                                    f"(it has {self.joints[j]!r})")
        for j in spread:  # it shares the rotation down a chain from a mapped joint (engine_globals)
            parent = JOINTS[PARENTS[JOINT_INDEX[j]]] if PARENTS[JOINT_INDEX[j]] >= 0 else None
            if parent is None or MAIN_CHILD.get(parent) != j or not (self.joints.get(parent) or parent in spread):
                raise JointMapError(f"{w}: 'spread' joint {j!r} must continue a chain from a mapped joint (its "
                                    f"parent {parent!r} mapped or spread too, and {j!r} that parent's chain child, "
                                    f"not {MAIN_CHILD.get(parent)!r}); it would be left rigid")
        self.spread = tuple(spread)
        rest = {} if isinstance(self.rest, str) and self.rest == "tpose" else self.rest
        if not isinstance(rest, dict):
            raise JointMapError(f"{w}: 'rest' must be \"tpose\" or an object of per-joint axes "
                                f'(source joint -> {{"x": "+Y", "y": "-X"}}), got {_shown(self.rest)}')
        self.rest = {}
        for s, R in rest.items():
            if isinstance(R, np.ndarray):
                if R.shape != (3, 3) or not np.allclose(R.T @ R, np.eye(3), atol=1e-6):
                    raise JointMapError(f"{w}: {_field('rest', s)} must be a (3, 3) rotation matrix")
                self.rest[s] = np.asarray(R, dtype=np.float64)
            else:
                self.rest[s] = axes_rotation(R, f"{w}: {_field('rest', s)}")

    @property
    def source_joints(self) -> list[str]:
        return [s for s in self.joints.values() if s]

    @classmethod
    def from_dict(cls, d: dict, path: str = "") -> "JointMap":
        """A joint map from its JSON form (a file's contents; ``path`` the file, named in every error)."""
        path = str(path)
        if not isinstance(d, dict):
            raise JointMapError(f"{path or 'joint map'}: a joint map is a JSON object "
                                f'({{"name": ..., "joints": {{engine joint: source joint}}, ...}}), got {_shown(d)}')
        check_map_kind(d, path or "joint map", "source")
        joints = d.get("joints")
        return cls(name=d.get("name") or Path(path).stem, joints=dict(joints) if isinstance(joints, dict) else joints,
                   up=d.get("up", "+Y"), forward=d.get("forward", "+Z"), units=d.get("units", "auto"),
                   rest=d.get("rest", "tpose"), spread=d.get("spread", ()), description=d.get("description", ""),
                   path=path)

    def to_dict(self) -> dict:
        out = {"name": self.name, "kind": "source", "description": self.description, "up": self.up,
               "forward": self.forward, "units": self.units,
               "joints": {j: s for j, s in self.joints.items()}}
        if self.spread:
            out["spread"] = list(self.spread)
        if self.rest:
            out["rest"] = {s: {"x": axis_label(R[:, 0]), "y": axis_label(R[:, 1])} for s, R in self.rest.items()}
        return out


def _read_json(path: Path):
    """The JSON value of a map file: UTF-8 text, a leading byte-order mark allowed.

    Only reads (each object remembering the keys it gives twice, which JSON
    would drop silently); :meth:`JointMap.from_dict` / :meth:`BoneMap.from_dict`
    check what the value holds (:func:`check_map_kind` first).
    """
    try:
        raw = path.read_bytes()
    except OSError as e:
        raise JointMapError(f"{path}: cannot read: {e.strerror or e}") from None
    if raw.startswith(codecs.BOM_UTF8):  # what Windows editors write: "utf-8-sig"
        raw = raw[len(codecs.BOM_UTF8):]
    elif raw.startswith((codecs.BOM_UTF16_LE, codecs.BOM_UTF16_BE)):
        raise MotionFileError(path, "UTF-16 text; save the map file as UTF-8", 1)
    try:
        text = raw.decode("utf-8")
    except UnicodeDecodeError as e:
        line = raw[: e.start].count(b"\n") + 1
        raise MotionFileError(path, f"not UTF-8 text: byte 0x{raw[e.start]:02x} cannot be decoded (binary data, or "
                                    f"text in another encoding such as Latin-1; save the map file as UTF-8)",
                              line) from None
    try:
        return jsontext.loads(text, object_pairs_hook=_map_object)
    except json.JSONDecodeError as e:
        raise MotionFileError(path, f"not valid JSON: {e.msg}", e.lineno) from None


def preset_names(kind: str = "source") -> list[str]:
    return sorted(p.stem for p in (PRESET_DIR / kind).glob("*.json"))


def preset_path(name_or_path, kind: str = "source") -> Path:
    p = Path(str(name_or_path)).expanduser()
    if p.suffix.lower() == ".json" and p.is_file():
        return p
    q = PRESET_DIR / kind / f"{name_or_path}.json"
    if q.is_file():
        return q
    raise JointMapError(f"no {kind} preset or file {name_or_path!r}; presets: {', '.join(preset_names(kind))}")


# A library's own joint map: a file of this name in a BVH's folder, or in a folder above it (the nearest
# wins), maps every BVH below it that is loaded without a joint map given (the database's sources too).
LIBRARY_MAP_FILE = "kinect_synth_joint_map.json"


def find_library_map(bvh_path, folders: dict | None = None) -> Path | None:
    """The library joint map (:data:`LIBRARY_MAP_FILE`) that applies to ``bvh_path``, or None
    (``folders``: a dict to remember each folder's answer in, over many files)."""
    folder = Path(os.path.abspath(bvh_path)).parent  # the folders as the path names them
    if folders is not None and folder in folders:
        return folders[folder]
    q = folder / LIBRARY_MAP_FILE
    found = q if q.is_file() else None if folder.parent == folder else find_library_map(folder, folders)
    if folders is not None:
        folders[folder] = found
    return found


def load_joint_map(name_or_path) -> JointMap:
    """A source joint map by preset name (``bandai``) or from a JSON file."""
    if isinstance(name_or_path, JointMap):
        return name_or_path
    p = preset_path(name_or_path, "source")
    return JointMap.from_dict(_read_json(p), str(p))


def source_presets() -> list[JointMap]:
    return [load_joint_map(n) for n in preset_names("source")]


def match_names(wanted, available) -> dict:
    """Wanted name -> available name: exact, then without namespace/prefix and case."""
    available = list(available)
    exact = set(available)
    canon = {}
    for a in available:
        canon.setdefault(canonical_bone_name(a), a)
    out = {}
    for w in wanted:
        if w in exact:
            out[w] = w
        elif canonical_bone_name(w) in canon:
            out[w] = canon[canonical_bone_name(w)]
    return out


def detect_joint_map(names, presets=None) -> tuple[JointMap, float]:
    """The source preset whose joint names best cover ``names``; (map, fraction of its joints found).

    Raises :class:`JointMapError` when no preset finds all of its joints.
    """
    presets = list(presets) if presets is not None else source_presets()
    names = list(names)
    scored = []
    for jm in presets:
        want = jm.source_joints
        found = match_names(want, names)
        # a preset's joints all present, then the one that explains most of the file wins
        cover = len(found) / len(want)
        used = len(set(found.values())) / max(len(names), 1)
        scored.append((cover, used, jm, [w for w in want if w not in found]))
    scored.sort(key=lambda s: (s[0], s[1]), reverse=True)
    cover, _, best, missing = scored[0]
    if cover < 1.0:
        raise JointMapError(
            f"no joint map fits this skeleton ({len(names)} joints: {', '.join(names[:8])}...); closest preset "
            f"{best.name!r} lacks {', '.join(missing[:6])}; write a joint map file (see core/presets/source/)")
    return best, cover


# --- mapping a parsed BVH ------------------------------------------------------

@dataclass
class SourceRig:
    """A source skeleton in its T-pose, resolved against a joint map (engine world, metres)."""

    jmap: JointMap
    index: dict  # engine joint -> source joint index (mapped joints only)
    A: np.ndarray  # source world -> engine world
    scale: float  # metres per file unit
    unit: str
    W: np.ndarray  # (n_src, 3, 3) T-pose rotation of each source joint relative to its BVH rest
    tpose: np.ndarray  # (n_src, 3) source T-pose joint positions, engine world, metres
    tpose_end: np.ndarray  # (n_src, 3) end of each source joint's end site (= its position if none)
    S: np.ndarray  # (29, 3, 3) rest alignment of each engine joint
    skeleton: object  # engine Skeleton of this subject


def _source_index(bvh, jmap: JointMap) -> dict:
    """Engine joint -> index of its source joint in the parsed BVH.

    The one check of a map against a motion file: every joint the map names
    (in ``joints`` and in ``rest``) is in the file, and no file joint is
    matched by two of the map's joints.  Errors name the motion file, the map
    and its file, and the joints.
    """
    names = [j.name for j in bvh.joints]
    found = match_names(jmap.source_joints, names)
    missing = [s for s in jmap.source_joints if s not in found]
    if missing:
        raise MotionFileError(bvh.path, f"joint map {jmap.label} needs joints this file lacks: {', '.join(missing)}")
    rest_missing = [s for s in jmap.rest if s not in match_names(list(jmap.rest), names)]
    if rest_missing:
        raise MotionFileError(bvh.path, f"joint map {jmap.label}: 'rest' gives T-pose axes for "
                                        f"{', '.join(map(repr, rest_missing))}, which this file lacks")
    engine_of = {}  # file joint -> the engine joint it drives (the map's names may differ in case or prefix)
    for j, s in jmap.joints.items():
        if not s:
            continue
        other = engine_of.setdefault(found[s], j)
        if other != j:
            raise MotionFileError(bvh.path, f"joint map {jmap.label}: 'joints' gives {jmap.joints[other]!r} for "
                                            f"{other!r} and {s!r} for {j!r}, both this file's joint {found[s]!r}; a "
                                            f"source joint drives one engine joint")
    by_name = {n: i for i, n in enumerate(names)}
    return {j: by_name[found[s]] for j, s in jmap.joints.items() if s}


def _rest_of(bvh, jmap: JointMap) -> np.ndarray:
    """Each source joint's T-pose rotation (n, 3, 3); the names were checked by :func:`_source_index`."""
    W = np.broadcast_to(np.eye(3), (len(bvh.joints), 3, 3)).copy()
    if jmap.rest:
        found = match_names(list(jmap.rest), [j.name for j in bvh.joints])
        by_name = {j.name: i for i, j in enumerate(bvh.joints)}
        for s, R in jmap.rest.items():
            W[by_name[found[s]]] = R
    return W


def source_rig(bvh, jmap: JointMap, units: str | None = None) -> SourceRig:
    """Resolve a parsed BVH against a joint map: T-pose geometry, alignment, the engine skeleton."""
    from .bvh import UNIT_SCALES, guess_unit
    from .skeleton import Skeleton, default_skeleton

    index = _source_index(bvh, jmap)
    A = world_to_engine(jmap.up, jmap.forward)
    W = _rest_of(bvh, jmap)
    n = len(bvh.joints)
    P = np.zeros((n, 3))
    E = np.zeros((n, 3))
    for i, j in enumerate(bvh.joints):
        if j.parent >= 0:
            P[i] = P[j.parent] + W[j.parent] @ j.offset
        E[i] = P[i] + (W[i] @ j.end_site if j.end_site is not None else 0.0)
    up = axis_vector(jmap.up)
    heights = np.concatenate([P @ up, E @ up])
    unit = units or jmap.units
    if unit == "auto":
        unit = guess_unit(float(heights.max() - heights.min()))
    if unit not in UNIT_SCALES:
        raise MotionFileError(bvh.path, f"unknown units {unit!r}; one of {', '.join(UNIT_SCALES)}")
    s = UNIT_SCALES[unit]
    tp = P @ A.T * s
    te = E @ A.T * s

    ref = default_skeleton()
    ref_pos = ref.rest_positions()
    m = {j: index.get(j) for j in JOINTS}

    def leg(pos, a, b, c):
        return np.linalg.norm(pos(b) - pos(a)) + np.linalg.norm(pos(c) - pos(b))

    ratios = []
    for side in "lr":
        names = (side + "femur", side + "tibia", side + "foot")
        if all(m[x] is not None for x in names):
            ratios.append(leg(lambda x: tp[m[x]], *names) / leg(lambda x: ref_pos[JOINT_INDEX[x]], *names))
    ratio = float(np.mean(ratios)) if ratios else 1.0

    S = np.broadcast_to(np.eye(3), (len(JOINTS), 3, 3)).copy()
    offsets = np.zeros((len(JOINTS), 3))
    bones = np.zeros((len(JOINTS), 3))
    pos = np.zeros((len(JOINTS), 3))  # engine joints at the source's T-pose, engine world
    placed = set()

    def chain_from(name):
        """Unmapped joints after ``name`` on its main chain, and the mapped joint ending it (or None)."""
        mids = []
        c = MAIN_CHILD.get(name)
        while c is not None and m[c] is None:
            mids.append(c)
            c = MAIN_CHILD.get(c)
        return mids, c

    for jn in JOINTS:  # parents first
        j = JOINT_INDEX[jn]
        par = PARENTS[j]
        if jn in placed:
            continue
        if m[jn] is not None:
            pos[j] = tp[m[jn]]
            if par >= 0:
                offsets[j] = S[par].T @ (pos[j] - pos[par])
        else:  # a side branch beyond the source's joints (thumbs): reference bone, scaled
            S[j] = S[par]
            offsets[j] = ref.offsets[j] * ratio
            pos[j] = pos[par] + S[par] @ offsets[j]
            bones[j] = ref.bone_vectors[j] * ratio
            placed.add(jn)
            continue
        placed.add(jn)
        mids, end = chain_from(jn)
        if end is not None:
            src_vec = tp[m[end]] - pos[j]
            ref_vec = ref_pos[JOINT_INDEX[end]] - ref_pos[j]
        else:
            last = mids[-1] if mids else jn
            src_vec = te[m[jn]] - pos[j]
            ref_vec = ref_pos[JOINT_INDEX[last]] + ref.bone_vectors[JOINT_INDEX[last]] - ref_pos[j]
        has_dir = np.linalg.norm(src_vec) > 1e-6 and np.linalg.norm(ref_vec) > 1e-6
        if jn != "root" and has_dir:
            S[j] = swing(ref_vec, src_vec)
        k = np.linalg.norm(src_vec) / np.linalg.norm(ref_vec) if has_dir else ratio
        for c in mids:
            ci = JOINT_INDEX[c]
            S[ci] = S[j]
            offsets[ci] = ref.offsets[ci] * k
            pos[ci] = pos[PARENTS[ci]] + S[j] @ offsets[ci]
            placed.add(c)
        if end is None:  # the chain's last bone ends at the source's end site (or a scaled reference)
            last = JOINT_INDEX[mids[-1] if mids else jn]
            bones[last] = ref.bone_vectors[last] * k
    for jn in JOINTS:
        j = JOINT_INDEX[jn]
        c = MAIN_CHILD.get(jn)
        if c is not None:
            bones[j] = offsets[JOINT_INDEX[c]]
    skel = Skeleton(offsets, bones, Path(bvh.path).stem, {"source": bvh.path, "units": unit, "joint_map": jmap.name})
    return SourceRig(jmap, index, A, s, unit, W, tp, te, S, skel)


def source_globals(bvh):
    """Global rotations (T, n, 3, 3) and positions (T, n, 3) of every source joint, file axes and units."""
    from .bvh import joint_rotations, joint_translation

    T = bvh.values.shape[0]
    n = len(bvh.joints)
    G = np.empty((T, n, 3, 3))
    P = np.empty((T, n, 3))
    for i, j in enumerate(bvh.joints):
        R = joint_rotations(bvh, j)
        t = joint_translation(bvh, j)
        off = t if t is not None else np.broadcast_to(j.offset, (T, 3))
        if j.parent < 0:  # position channels, where present, replace the offset (MotionBuilder exports)
            G[:, i] = R
            P[:, i] = off
        else:
            G[:, i] = G[:, j.parent] @ R
            P[:, i] = P[:, j.parent] + np.einsum("tab,tb->ta", G[:, j.parent], off)
    return G, P


def engine_globals(rig: SourceRig, G_src: np.ndarray) -> np.ndarray:
    """The engine joints' global rotations (T, 29, 3, 3) from the source's (T, n, 3, 3)."""
    T = G_src.shape[0]
    A, W, S = rig.A, rig.W, rig.S
    H = np.empty((T, len(JOINTS), 3, 3))
    spread = set(rig.jmap.spread)
    for jn in JOINTS:
        j = JOINT_INDEX[jn]
        i = rig.index.get(jn)
        if i is not None:
            H[:, j] = A @ G_src[:, i] @ W[i].T @ A.T @ S[j]
        else:
            H[:, j] = H[:, PARENTS[j]]
    # spread: a mapped joint and the unmapped joints listed after it share its local rotation equally
    for jn in JOINTS:
        if rig.index.get(jn) is None:
            continue
        group = [jn]
        c = MAIN_CHILD.get(jn)
        while c is not None and c in spread:
            group.append(c)
            c = MAIN_CHILD.get(c)
        if len(group) == 1:
            continue
        j = JOINT_INDEX[jn]
        Hp = H[:, PARENTS[j]] if PARENTS[j] >= 0 else np.eye(3)
        # local total in the rest frame of the group's first joint, split equally
        L = np.swapaxes(Hp, -1, -2) @ H[:, j]
        part = rotvec_to_matrix(matrix_to_rotvec(L) / len(group))
        acc = Hp
        for g in group:
            acc = acc @ part
            H[:, JOINT_INDEX[g]] = acc
    return H


def map_bvh(bvh, jmap: JointMap | str | None = None, units: str | None = None):
    """A parsed BVH of another skeleton as an engine :class:`~.motion.Motion` (metres, Z-up)."""
    from .motion import Motion

    if jmap is None:
        jmap, _ = detect_joint_map([j.name for j in bvh.joints])
    jmap = load_joint_map(jmap)
    rig = source_rig(bvh, jmap, units)
    G, P = source_globals(bvh)
    H = engine_globals(rig, G)
    Hp = H[:, [max(p, 0) for p in PARENTS]]
    Hp[:, 0] = np.eye(3)
    local = np.swapaxes(Hp, -1, -2) @ H
    root_pos = P[:, rig.index["root"]] @ rig.A.T * rig.scale
    p = Path(bvh.path)
    meta = {"units": rig.unit, "joint_map": jmap.name, "origin": jmap.name}
    return Motion(rig.skeleton, 1.0 / bvh.frame_time, root_pos, matrix_to_rotvec(local), p.stem, str(p), meta)


def load_mapped_bvh(path, joint_map=None, units: str | None = None):
    """Load a BVH of any skeleton through a joint map (auto-detected from its joint names when None)."""
    from .bvh import parse_bvh

    if joint_map is not None:
        joint_map = load_joint_map(joint_map)  # a bad map file is reported before the BVH is read
    bvh = parse_bvh(path)
    if joint_map is None:
        try:
            joint_map, _ = detect_joint_map([j.name for j in bvh.joints])
        except JointMapError as e:
            raise MotionFileError(path, str(e)) from None
    return map_bvh(bvh, joint_map, units)


def source_positions(bvh, jmap: JointMap | str, units: str | None = None) -> tuple[np.ndarray, dict]:
    """The source's own joint positions (T, n, 3) in engine world metres, and engine joint -> source index."""
    jmap = load_joint_map(jmap)
    rig = source_rig(bvh, jmap, units)
    _, P = source_globals(bvh)
    return P @ rig.A.T * rig.scale, rig.index


# --- writing presets for a new library ----------------------------------------

def suggest_rest(bvh, jmap: JointMap | str, frame: int = 0) -> tuple[dict, float]:
    """Estimate a library's T-pose axes from a frame where the performer stands with arms down.

    Each mapped joint's global rotation at ``frame`` is swung so its bone
    points along the engine's reference direction (arms raised sideways, legs
    and spine straight), then rounded to the nearest axis-aligned frame.  For
    libraries whose BVH rest pose is not a T-pose (Bandai's).  Returns
    ``{source joint: {"x": ..., "y": ...}}`` for the preset's ``rest`` and the
    largest angle (degrees) rounding had to absorb: above ~30 the frame was not
    a neutral stance or the library's axes are not axis-aligned.
    """
    from .skeleton import default_skeleton

    jmap = load_joint_map(jmap)  # a map, a preset's name or a map file, as load_motion takes it
    index = _source_index(bvh, jmap)
    A = world_to_engine(jmap.up, jmap.forward)
    G, P = source_globals(bvh)
    G, P = G[frame], P[frame]
    ref = default_skeleton()
    ref_pos = ref.rest_positions()
    out, corr, worst = {}, {}, 0.0
    for jn in JOINTS:  # parents first
        if jn not in index:
            continue
        i = index[jn]
        end = MAIN_CHILD.get(jn)
        while end is not None and index.get(end) is None:
            end = MAIN_CHILD.get(end)
        if jn == "root":
            C = np.eye(3)
        elif end is None:  # a leaf: swung with its mapped parent
            par = PARENTS[JOINT_INDEX[jn]]
            while par >= 0 and JOINTS[par] not in index:
                par = PARENTS[par]
            C = corr[JOINTS[par]]
        else:
            cur = P[index[end]] - P[i]
            want = A.T @ (ref_pos[JOINT_INDEX[end]] - ref_pos[JOINT_INDEX[jn]])
            C = swing(cur, want)
        Wt = C @ G[i]
        R = np.zeros((3, 3))
        for col in range(3):
            R[:, col] = axis_vector(axis_label(Wt[:, col]))
        if not np.allclose(R.T @ R, np.eye(3)) or np.linalg.det(R) < 0:
            R = Wt  # not roundable: leave it for the caller to see
        ang = np.degrees(np.linalg.norm(matrix_to_rotvec(R.T @ Wt)))
        worst = max(worst, float(ang))
        corr[jn] = C
        out[bvh.joints[i].name] = {"x": axis_label(R[:, 0]), "y": axis_label(R[:, 1])}
    return out, worst
