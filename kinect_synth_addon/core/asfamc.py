"""Acclaim ASF (skeleton) and AMC (motion) files: CMU and HDM05.

Parse, then map onto the engine's skeleton.  An ASF bone's motion is
``C @ M @ C^T`` in the world-aligned rest frame, with ``C`` the bone's
``axis`` and ``M`` its dof rotations applied in the listed order (for
``dof rx ry rz``: x first, so ``M = Rz Ry Rx``).  Lengths are in the file's
``:units length`` (CMU: 0.45, i.e. 1 unit = 1/0.45 inch); Y-up becomes Z-up.
"""

from __future__ import annotations

import functools
import math
import re
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from .errors import MotionFileError
from .motion import MAX_ABS_VALUE, Motion, file_end_lines, read_text_file
from .naming import FOLDED_ASF_BONES, JOINTS, PARENT_NAMES
from .rotations import Y_UP_TO_Z_UP, euler_to_matrix, matrix_to_rotvec
from .skeleton import N_JOINTS, Skeleton

INCH = 0.0254


@dataclass
class AsfBone:
    name: str
    direction: np.ndarray
    length: float
    axis: np.ndarray  # degrees
    axis_order: str
    dofs: tuple
    line: int


@dataclass
class Asf:
    path: str
    name: str = ""
    length_unit: float = 1.0  # file value of ``:units length``
    angle_deg: bool = True
    root_order: tuple = ("TX", "TY", "TZ", "RX", "RY", "RZ")
    root_axis_order: str = "XYZ"
    root_position: np.ndarray = field(default_factory=lambda: np.zeros(3))
    root_orientation: np.ndarray = field(default_factory=lambda: np.zeros(3))
    bones: dict = field(default_factory=dict)
    parent: dict = field(default_factory=dict)  # bone -> parent bone ("root" for the root's children)

    @property
    def metres_per_unit(self) -> float:
        # ":units length 0.45" means file lengths times 1/0.45 are inches.
        return INCH / self.length_unit


def _floats(tokens, path, lineno, what, n=None):
    if n is not None and len(tokens) < n:
        raise MotionFileError(path, f"{what} needs {n} number{'s' if n > 1 else ''}, got {len(tokens)}", lineno)
    tokens = tokens[:n] if n is not None else tokens
    try:
        out = np.array([float(t) for t in tokens], dtype=np.float64)
    except ValueError:
        raise MotionFileError(path, f"non-numeric value in {what}: {' '.join(tokens)[:60]!r}", lineno) from None
    if not np.all(np.isfinite(out)):
        raise MotionFileError(path, f"non-finite value in {what}: {' '.join(tokens)[:60]!r}", lineno)
    return out


_BONE_DOFS = ("rx", "ry", "rz", "tx", "ty", "tz", "l")
_ROOT_DOFS = ("TX", "TY", "TZ", "RX", "RY", "RZ")


def _axis_order(tok, path, lineno, what):
    order = tok.upper()
    if sorted(order) != ["X", "Y", "Z"]:
        raise MotionFileError(path, f"{what} order must be a permutation of XYZ, got {tok!r}", lineno)
    return order


def _dof_list(tokens, allowed, path, lineno, what):
    for t in tokens:
        if t not in allowed:
            raise MotionFileError(path, f"unknown {what} {t!r} (expected some of {' '.join(allowed)})", lineno)
    if len(set(tokens)) != len(tokens):
        raise MotionFileError(path, f"{what} listed twice: {' '.join(tokens)}", lineno)
    return tuple(tokens)


def parse_asf(path) -> Asf:
    path = Path(path)
    text = read_text_file(path, "ASF")
    asf = Asf(str(path))
    section = None
    bone = None
    in_hier = False
    saw_bonedata = False
    for lineno, raw in enumerate(text.splitlines(), 1):
        line = raw.split("#", 1)[0].strip()
        if not line:
            continue
        tok = line.split()
        key = tok[0].lower()
        if key.startswith(":"):
            if bone is not None:
                raise MotionFileError(path, f"bone block opened at line {bone['line']} has no 'end'", lineno)
            section = key
            if key == ":name" and len(tok) > 1:
                asf.name = tok[1]
            if key == ":bonedata":
                saw_bonedata = True
            continue
        if section == ":units":
            if key == "length":
                asf.length_unit = float(_floats(tok[1:], path, lineno, "units length", 1)[0])
                if asf.length_unit <= 0:
                    raise MotionFileError(path, "units length must be positive", lineno)
            elif key == "angle" and len(tok) > 1:
                asf.angle_deg = tok[1].lower().startswith("deg")
        elif section == ":root":
            if key == "order":
                asf.root_order = _dof_list(tuple(t.upper() for t in tok[1:]), _ROOT_DOFS, path, lineno,
                                           "root order channel")
            elif key == "axis":
                asf.root_axis_order = _axis_order(tok[1], path, lineno, "root axis") if len(tok) > 1 else "XYZ"
            elif key == "position":
                asf.root_position = _floats(tok[1:], path, lineno, "root position", 3)
            elif key == "orientation":
                asf.root_orientation = _floats(tok[1:], path, lineno, "root orientation", 3)
        elif section == ":bonedata":
            if key == "begin":
                if bone is not None:
                    raise MotionFileError(path, f"'begin' inside the bone block opened at line {bone['line']} "
                                          f"(missing 'end'?)", lineno)
                bone = {"line": lineno, "dofs": ()}
            elif key == "end":
                if bone is None:
                    raise MotionFileError(path, "'end' without 'begin'", lineno)
                if "name" not in bone:
                    raise MotionFileError(path, "bone block without a name", bone["line"])
                if bone["name"] in asf.bones or bone["name"] == "root":
                    raise MotionFileError(path, f"bone {bone['name']!r} defined twice", bone["line"])
                for req in ("direction", "length"):
                    if req not in bone:
                        raise MotionFileError(path, f"bone {bone['name']!r} has no {req}", bone["line"])
                asf.bones[bone["name"]] = AsfBone(
                    bone["name"], bone["direction"], bone["length"], bone.get("axis", np.zeros(3)),
                    bone.get("axis_order", "XYZ"), bone["dofs"], bone["line"])
                bone = None
            elif bone is not None:
                if key == "name":
                    if len(tok) < 2:
                        raise MotionFileError(path, "'name' without a bone name", lineno)
                    bone["name"] = tok[1]
                elif key == "direction":
                    d = _floats(tok[1:], path, lineno, "direction", 3)
                    norm = float(np.linalg.norm(d))
                    if not norm > 1e-9:
                        raise MotionFileError(path, f"bone {bone.get('name', '?')!r}: direction 0 0 0 points nowhere",
                                              lineno)
                    # a unit vector by the format (the bone's size is 'length''s): rounding kept as written
                    bone["direction"] = d if abs(norm - 1.0) < 1e-3 else d / norm
                elif key == "length":
                    bone["length"] = float(_floats(tok[1:], path, lineno, "length", 1)[0])
                    if bone["length"] < 0:
                        raise MotionFileError(path, f"negative bone length {bone['length']:g}", lineno)
                    if bone["length"] > 1e4:  # file units: CMU's longest bone is under 20
                        raise MotionFileError(path, f"bone length {bone['length']:g} is not a body's", lineno)
                elif key == "axis":
                    if len(tok) < 4:
                        raise MotionFileError(path, "axis needs 3 angles and an order", lineno)
                    bone["axis"] = _floats(tok[1:], path, lineno, "axis", 3)
                    bone["axis_order"] = _axis_order(tok[4], path, lineno, "axis") if len(tok) > 4 else "XYZ"
                elif key == "dof":
                    bone["dofs"] = _dof_list(tuple(t.lower() for t in tok[1:]), _BONE_DOFS, path, lineno, "dof")
        elif section == ":hierarchy":
            if key == "begin":
                in_hier = True
            elif key == "end":
                in_hier = False
            elif in_hier:
                if tok[0] != "root" and tok[0] not in asf.bones:
                    raise MotionFileError(path, f"hierarchy names unknown parent {tok[0]!r}", lineno)
                for child in tok[1:]:
                    if child not in asf.bones:
                        raise MotionFileError(path, f"hierarchy names unknown bone {child!r}", lineno)
                    if child in asf.parent:
                        raise MotionFileError(path, f"bone {child!r} has two parents in the hierarchy "
                                              f"({asf.parent[child]!r} and {tok[0]!r})", lineno)
                    asf.parent[child] = tok[0]
    if bone is not None:
        raise MotionFileError(path, f"bone block opened at line {bone['line']} has no 'end' (file truncated?)",
                              bone["line"])
    if not saw_bonedata or not asf.bones:
        raise MotionFileError(path, "not an ASF skeleton: no :bonedata section with bones")
    # Every bone must reach the root (no orphans, no cycles).
    for name, b in asf.bones.items():
        seen = [name]
        par = asf.parent.get(name)
        while par is not None and par != "root":
            if par in seen:
                raise MotionFileError(path, f"hierarchy has a cycle: {' -> '.join(seen + [par])}", b.line)
            seen.append(par)
            par = asf.parent.get(par)
        if par is None:
            raise MotionFileError(path, f"bone {seen[-1]!r} is not attached in the :hierarchy section",
                                  asf.bones[seen[-1]].line)
    return asf


def _dof_rotation(names, values, angle_deg=True):
    """Rotation of dofs applied in the listed order: (T, n) values -> (T, 3, 3)."""
    rot = [(i, n[1].upper()) for i, n in enumerate(names) if n in ("rx", "ry", "rz")]
    T = values.shape[0]
    if not rot:
        return np.broadcast_to(np.eye(3), (T, 3, 3)).copy()
    idx = [i for i, _ in rot][::-1]
    axes = "".join(a for _, a in rot)[::-1]
    ang = values[:, idx]
    if not angle_deg:
        ang = np.degrees(ang)
    return euler_to_matrix(ang, axes)


def _axis_matrix(angles, order):
    """ASF ``axis ax ay az XYZ``: rotations applied in the listed order (X first)."""
    return euler_to_matrix(np.array([angles["XYZ".index(c)] for c in order[::-1]])[None], order[::-1])[0]


def skeleton_from_asf(asf: Asf) -> Skeleton:
    """Rest offsets and bone vectors of the engine's joints, metres, Z-up."""
    missing = [n for n in JOINTS[1:] if n not in asf.bones]
    if missing:
        raise MotionFileError(asf.path, f"not the CMU skeleton topology: missing bones {', '.join(missing)} "
                              f"(other skeletons need a joint map)")
    s = asf.metres_per_unit
    vec = {n: Y_UP_TO_Z_UP @ (b.direction * b.length * s) for n, b in asf.bones.items()}
    offsets = np.zeros((N_JOINTS, 3))
    bones = np.zeros((N_JOINTS, 3))
    for j, n in enumerate(JOINTS):
        if n == "root":
            continue
        bones[j] = vec[n]
        par = asf.parent.get(n)
        off = np.zeros(3)
        # Walk up through folded (fixed) bones to the engine parent.
        while par is not None and par != PARENT_NAMES[n]:
            if par == "root" or par not in FOLDED_ASF_BONES:
                raise MotionFileError(asf.path, f"bone {n!r} hangs from {par!r}, not from {PARENT_NAMES[n]!r} "
                                      f"as in the CMU topology")
            off += vec[par]
            par = asf.parent.get(par)
        if par != "root":
            off += vec[par]
        offsets[j] = off
    return Skeleton(offsets, bones, asf.name or Path(asf.path).stem, {"source": asf.path})


_FRAME_RE = re.compile(r"^\d+$")


def parse_amc(path, asf: Asf):
    """Raw dof values per bone: dict bone -> (T, ndof) and the frame numbers.

    A :class:`MotionFileError` carries the complete frames read before the
    fault as ``err.partial`` (``(values, frames, angle_deg)`` like the result).
    """
    path = Path(path)
    text = read_text_file(path, "AMC")
    ndof = {n: len(b.dofs) for n, b in asf.bones.items()}
    ndof["root"] = len(asf.root_order)
    values = {n: [] for n in ndof}
    frames = []
    current = None  # bones seen in the current frame
    frame_line = 0
    angle_deg = True
    header_done = False
    lines = text.splitlines()
    last_line = max((k for k, l in enumerate(lines, 1) if l.strip()), default=0)

    def result(n):
        out = {b: np.array(v[:n], dtype=np.float64).reshape(n, ndof[b]) for b, v in values.items() if ndof[b] > 0}
        return out, np.array(frames[:n], dtype=np.int64), angle_deg

    n_complete = 0

    def fault(problem, line):
        err = MotionFileError(path, problem, line)
        err.partial = result(n_complete)  # the frame in progress is dropped
        return err

    def close_frame():
        nonlocal n_complete
        if current is None:
            return
        missing = [n for n in ndof if ndof[n] > 0 and n not in current]
        if missing:
            raise fault(f"frame {frames[-1]} is incomplete (missing {', '.join(missing[:4])}"
                        f"{'...' if len(missing) > 4 else ''}): file truncated?", frame_line)
        n_complete = len(frames)

    for lineno, raw in enumerate(lines, 1):
        line = raw.strip()
        if not line or line.startswith("#"):
            continue
        if line.startswith(":"):
            if line.upper().startswith(":RADIANS"):
                angle_deg = False
            continue
        if _FRAME_RE.match(line):
            close_frame()
            if len(line) > 12:
                raise fault(f"implausible frame number {line[:40]!r}", lineno)
            if frames and int(line) != frames[-1] + 1:  # the frames' times: one after another, none missing
                raise fault(f"frame number {int(line)} follows frame {frames[-1]} (expected {frames[-1] + 1})",
                            lineno)
            frames.append(int(line))
            current = set()
            frame_line = lineno
            header_done = True
            continue
        if not header_done:
            raise fault(f"expected a frame number, got {line[:40]!r}", lineno)
        tok = line.split()
        name = tok[0]
        if name not in ndof:
            raise fault(f"unknown joint {name[:40]!r} in frame {frames[-1]} (not in {Path(asf.path).name})", lineno)
        if len(tok) - 1 != ndof[name]:
            cut = " (file truncated?)" if lineno == last_line and len(tok) - 1 < ndof[name] else ""
            raise fault(f"joint {name!r} has {len(tok) - 1} values in frame {frames[-1]}, the skeleton gives it "
                        f"{ndof[name]} dof{cut}", lineno)
        if name in current:
            raise fault(f"joint {name!r} appears twice in frame {frames[-1]}", lineno)
        try:
            vals = [float(t) for t in tok[1:]]
        except ValueError:
            raise fault(f"non-numeric value for joint {name!r} in frame {frames[-1]}: {' '.join(tok[1:])[:60]!r}",
                        lineno) from None
        if not math.isfinite(sum(vals)):  # a NaN or inf anywhere (or values near 1e308: garbage too)
            raise fault(f"non-finite value for joint {name!r} in frame {frames[-1]}", lineno)
        if max(map(abs, vals)) > MAX_ABS_VALUE:
            raise fault(f"value {max(vals, key=abs):g} for joint {name!r} in frame {frames[-1]} is beyond any "
                        f"body or angle (over {MAX_ABS_VALUE:g})", lineno)
        values[name].append(vals)
        current.add(name)
    close_frame()
    if not frames:
        raise fault("no frames (empty or not an AMC file)", None)
    return result(len(frames))


def amc_seconds(path, fps: float = 120.0) -> float | None:
    """An AMC clip's length in seconds at ``fps``, from its first and last frame numbers (the file's two ends:
    the frames between are not read; they are numbered one after another); None when no frame number is
    found there."""
    head, tail = file_end_lines(path)
    first = next((int(s) for s in head if _FRAME_RE.match(s)), None)
    last = next((int(s) for s in reversed(tail) if _FRAME_RE.match(s)), None)
    if first is None or last is None or last < first:
        return None
    return (last - first + 1) / fps


def load_asf(path) -> Skeleton:
    return skeleton_from_asf(parse_asf(path))


def load_amc(amc_path, asf_path, fps: float = 120.0) -> Motion:
    """An AMC clip on the engine's skeleton (with the ASF subject's bone lengths).

    On a fault in the AMC file the :class:`MotionFileError` carries the
    complete frames read before it as ``err.partial`` (a :class:`Motion`, or None).
    """
    asf = parse_asf(asf_path) if not isinstance(asf_path, Asf) else asf_path
    skel = skeleton_from_asf(asf)
    try:
        parsed = parse_amc(amc_path, asf)
    except MotionFileError as e:
        part = getattr(e, "partial", None)
        e.partial = None
        if part is not None and len(part[1]):
            e.partial = _motion_from_amc(asf, skel, *part, amc_path, fps)
        raise
    return _motion_from_amc(asf, skel, *parsed, amc_path, fps)


def _motion_from_amc(asf: Asf, skel: Skeleton, vals, frames, angle_deg, amc_path, fps) -> Motion:
    deg = asf.angle_deg and angle_deg
    T = len(frames)
    A = Y_UP_TO_Z_UP
    local = np.empty((T, N_JOINTS, 3, 3))
    # Root: translation and rotation from its ``order``.
    order = [o.lower() for o in asf.root_order]
    rv = vals.get("root", np.zeros((T, 0)))
    trans = np.zeros((T, 3))
    for i, o in enumerate(order):
        if o in ("tx", "ty", "tz"):
            trans[:, "xyz".index(o[1])] = rv[:, i]
    C = _axis_matrix(asf.root_orientation, asf.root_axis_order)
    M = _dof_rotation(order, rv, deg)
    local[:, 0] = A @ (C @ M @ C.T) @ A.T
    root_pos = (trans + asf.root_position) * asf.metres_per_unit @ A.T
    folded = {}
    for name, b in asf.bones.items():
        n = name
        v = vals.get(name)
        if v is None:
            L = np.broadcast_to(np.eye(3), (T, 3, 3))
        else:
            C = _axis_matrix(b.axis, b.axis_order)
            L = C @ _dof_rotation(b.dofs, v, deg) @ C.T
        L = A @ L @ A.T
        if n in FOLDED_ASF_BONES:
            folded[n] = L
            continue
        if n not in JOINTS:
            continue
        local[:, JOINTS.index(n)] = L
    # Fold fixed hip joints into the femurs (identity for CMU/HDM05 files).
    for n, L in folded.items():
        child = "lfemur" if n.startswith("l") else "rfemur"
        j = JOINTS.index(child)
        local[:, j] = L @ local[:, j]
    rotvecs = matrix_to_rotvec(local)
    p = Path(amc_path)
    return Motion(skel, fps, root_pos, rotvecs, p.stem, str(p), {"frames": frames, "asf": asf.path})


@functools.lru_cache(maxsize=64)
def _folder_asfs(folder: Path, mtime_ns: int) -> dict:
    """The .asf files of a folder by stem (remembered while the folder is unchanged: a database's
    hundreds of AMC files share a few folders)."""
    return {q.stem: q for q in folder.iterdir() if q.suffix.lower() == ".asf"}


def find_asf(amc_path) -> Path:
    """The skeleton of an AMC file: ``HDM_<actor>.asf`` for ``HDM_<actor>_*.amc``,
    ``<subject>.asf`` for ``<subject>_<trial>.amc``, else the only ASF in its folder."""
    p = Path(amc_path)
    folder = p.parent
    stem = p.stem
    cands = []
    m = re.match(r"^(HDM_[A-Za-z]+)_", stem)
    if m:
        cands.append(m.group(1))
    m = re.match(r"^(\d+)_\d+", stem)
    if m:
        cands += [m.group(1), m.group(1).lstrip("0") or "0", m.group(1).zfill(2)]
    asfs = _folder_asfs(folder, folder.stat().st_mtime_ns) if folder.is_dir() else {}
    for c in cands:
        if c in asfs:
            return asfs[c]
    if len(asfs) == 1:
        return next(iter(asfs.values()))
    raise MotionFileError(p, f"cannot tell which skeleton (.asf) this AMC file belongs to: "
                          f"{len(asfs)} ASF files in {folder}; give one with --asf")
