"""Kinect Synth's own skeleton recording format (CSV or JSON), reader and writer.

The Live panel records takes in this format; any tool can write it.  Both
variants hold the same thing: a sequence of frames, each a time in seconds
and, per joint, a position and a confidence.  Positions are in Blender's
world frame (metres, right-handed, Z up, sensor at the origin looking along
+Y: a performer facing the sensor faces -Y and has their left at +X).
Confidence: 1 tracked, 0.5 inferred, 0 not tracked (position empty).
Joint names are the Kinect v1 names (``HipCenter, Spine, ShoulderCenter,
Head, ShoulderLeft, ElbowLeft, WristLeft, HandLeft, ShoulderRight, ...,
FootRight``); a file may list any subset in any order: joints it lacks read
as not tracked, names outside that list are kept in ``meta["extra_joints"]``.
Times must increase.

CSV (``.csv``)::

    # kinect-synth-skeleton version=1 fps=30 units=m frame=blender-world
    time,HipCenter_x,HipCenter_y,HipCenter_z,HipCenter_c,Spine_x,...,FootRight_c
    0.000000,0.102300,2.503100,0.951000,1,...
    0.033333,,,,0,...

Lines starting with ``#`` are comments; the first may carry ``key=value``
settings (``fps``; anything else goes to ``meta["header"]``).  The header
row is required.  An untracked joint has empty (or ``nan``) coordinates and
confidence 0.

JSON (``.json``)::

    {"format": "kinect-synth-skeleton", "version": 1, "fps": 30.0,
     "joints": ["HipCenter", ...], "meta": {...}, "frames": [
    {"t": 0.0, "p": [[0.1023, 2.5031, 0.951], null, ...], "c": [1, 0, ...]},
    {"t": 0.033333, "p": [...], "c": [...]}
    ]}

``p`` has one entry per joint: ``[x, y, z]`` or ``null`` (not tracked).
Any JSON layout is read; the writer puts the header on the first line and
one frame per line so that a file can be appended to and a file cut off
mid-way (a crash during a take) stays readable.

Reading a truncated file (CSV: last line incomplete; JSON: no closing
``]}`` or an incomplete last frame) returns the complete frames with
``meta["truncated"] = True`` and a message in ``meta["warnings"]``.  Other
faults raise :class:`~kinect_synth_addon.sources._common.RecordingError`
(``file:line: problem``) with the frames before the fault in ``err.partial``.

Writing: :class:`SkeletonWriter` (incremental, flushed every frame,
``append=True`` continues an existing take) and :func:`save_recording`.
"""

from __future__ import annotations

import codecs
import json
import math
import os
import re
from pathlib import Path
from typing import Optional, Sequence

import numpy as np

from ..core import jsontext
from ..core.errors import KinectSynthError
from ..core.motion import file_end_lines
from ..core.naming import KINECT_V1_JOINTS
from ..core.signal import SkeletonFrame, SkeletonSequence
from ._common import (MAX_ABS_DEFAULT, RecordingError, add_invalid_warning, check_on_error, finish, invalidate,
                      read_text)

FORMAT = "kinect-synth-skeleton"
FORMAT_CSV = "kinect-synth-csv"
FORMAT_JSON = "kinect-synth-json"
VERSION = 1
_AXES = ("x", "y", "z", "c")


# ---------------------------------------------------------------------------
# sniffing

def sniff_csv(path, head: bytes) -> bool:
    text = head.decode("latin-1")
    for ln in text.splitlines():
        s = ln.strip()
        if not s:
            continue
        if s.startswith("#"):
            if FORMAT in s:
                return True
            continue
        return s.lower().startswith("time,") and s.split(",")[1].strip().endswith("_x")
    return False


def sniff_json(path, head: bytes) -> bool:
    text = head.decode("latin-1").lstrip()
    return text.startswith("{") and FORMAT in text[:2000]


# ---------------------------------------------------------------------------
# common

def _fmt(v: float) -> str:
    return "" if not math.isfinite(v) else f"{v:.6f}"


def _fmt_c(v: float) -> str:
    return f"{v:.4g}"


class _Assembler:
    """Collects frames (by file joint order) and maps them onto KINECT_V1_JOINTS."""

    def __init__(self, path, joints: Sequence[str], fps: float, fmt: str, header: Optional[dict] = None):
        self.path = os.fspath(path)
        self.joints = list(joints)
        self.fps = float(fps)
        self.fmt = fmt
        self.header = header or {}
        self.t, self.p, self.c, self.lines = [], [], [], []

    def add(self, t, p, c, line):
        self.t.append(t)
        self.p.append(p)
        self.c.append(c)
        self.lines.append(line)

    def __len__(self):
        return len(self.t)

    def build(self, max_abs: float = MAX_ABS_DEFAULT) -> SkeletonSequence:
        n = len(KINECT_V1_JOINTS)
        T = len(self.t)
        meta = {"format": self.fmt, "warnings": [], "truncated": False, "units": "m",
                "header": self.header, "lines": np.asarray(self.lines, dtype=np.int64)}
        fp = np.asarray(self.p, dtype=np.float64).reshape(T, len(self.joints), 3)
        fc = np.asarray(self.c, dtype=np.float64).reshape(T, len(self.joints))
        # confidence > 0 without a position: untracked
        nopos = (fc > 0) & ~np.isfinite(fp).all(-1)
        counts = {}
        if nopos.any():
            counts["confidence without a position"] = int(nopos.sum())
            fc[nopos] = 0.0
        counts.update(invalidate(fp, fc, max_abs=max_abs))
        add_invalid_warning(meta, counts)
        pos = np.full((T, n, 3), np.nan)
        conf = np.zeros((T, n))
        extra_p, extra_c = {}, {}
        for k, name in enumerate(self.joints):
            if name in KINECT_V1_JOINTS:
                i = KINECT_V1_JOINTS.index(name)
                pos[:, i] = fp[:, k]
                conf[:, i] = fc[:, k]
            else:
                extra_p[name] = fp[:, k].copy()
                extra_c[name] = fc[:, k].copy()
        if extra_p:
            meta["extra_joints"] = extra_p
            meta["extra_confidence"] = extra_c
        return SkeletonSequence(np.asarray(self.t, dtype=np.float64), pos, conf, KINECT_V1_JOINTS,
                                self.path, self.fps, meta)


def _check_joints(path, joints, line):
    if not joints:
        raise RecordingError(path, "no joints listed", line)
    seen = set()
    for j in joints:
        if not isinstance(j, str) or not j:
            raise RecordingError(path, f"joint names must be non-empty strings, got {j!r}", line)
        if j in seen:
            raise RecordingError(path, f"joint {j!r} listed twice", line)
        seen.add(j)


def _fail(asm: _Assembler, problem: str, line, on_error: str, max_abs: float) -> SkeletonSequence:
    seq = asm.build(max_abs)
    if on_error == "keep":
        seq.meta["warnings"].append(f"{asm.path}:{line}: {problem}; kept the {len(seq)} frames before it")
        seq.meta["faulty"] = True
        return seq
    raise RecordingError(asm.path, problem, line, partial=seq)


def _loads(text: str):
    """A take's JSON: its numbers are real numbers, an integer too large for a float is ``inf`` (JSON allows
    any integer; Python's would not convert)."""
    return jsontext.loads(text, parse_int=float)


_JSON_TIME = re.compile(r'"t"\s*:\s*([-+0-9.eE]+)')


def take_seconds(path) -> Optional[float]:
    """A take's length in seconds from its first and last frames' times (the file's two ends only): CSV rows
    (a ``#`` comment and the header row are not frames), or JSON frames' ``"t"``."""
    head, tail = file_end_lines(path)
    if Path(path).suffix.lower() == ".json":
        times = [[float(m) for s in part for m in _JSON_TIME.findall(s)] for part in (head, tail)]
    else:
        times = [[float(s.split(",", 1)[0]) for s in part if not s.startswith("#") and _is_float(s.split(",", 1)[0])]
                 for part in (head, tail)]
    return times[1][-1] - times[0][0]


def _parse_settings(text: str) -> dict:
    out = {}
    for tok in text.replace(";", " ").split():
        k, sep, v = tok.partition("=")
        if sep:
            out[k.strip()] = v.strip()
    return out


# ---------------------------------------------------------------------------
# CSV

def load_ksynth_csv(path, max_abs: float = MAX_ABS_DEFAULT, on_error: str = "raise") -> SkeletonSequence:
    check_on_error(on_error)
    text = read_text(path)
    lines = text.splitlines()
    last_nonblank = len(lines) - 1
    while last_nonblank >= 0 and not lines[last_nonblank].strip():
        last_nonblank -= 1
    header = {}
    asm = None
    ncols = 0
    last_t = -math.inf
    truncated = None
    for i, raw in enumerate(lines):
        lineno = i + 1
        s = raw.strip()
        if not s:
            continue
        if s.startswith("#"):
            if asm is None:
                header.update(_parse_settings(s[1:].replace(FORMAT, " ")))
            continue
        cells = [c.strip() for c in s.split(",")]
        if asm is None:
            # the header row
            if cells[0].lower() != "time" or (len(cells) - 1) % 4 or len(cells) < 5:
                raise RecordingError(path, "header must be 'time' then <Joint>_x,<Joint>_y,<Joint>_z,<Joint>_c "
                                     "groups", lineno)
            joints = []
            for k in range(1, len(cells), 4):
                group = cells[k:k + 4]
                name = group[0][:-2] if group[0].endswith("_x") else ""
                if not name or group != [f"{name}_{a}" for a in _AXES]:
                    raise RecordingError(path, f"columns {k + 1}-{k + 4} must be {name or '<Joint>'}_x, _y, _z, _c; "
                                         f"got {', '.join(group)}", lineno)
                joints.append(name)
            _check_joints(path, joints, lineno)
            try:
                fps = float(header.get("fps", 30.0))
                if not (fps > 0 and math.isfinite(fps)):
                    raise ValueError
            except ValueError:
                raise RecordingError(path, f"fps setting must be a positive number, got {header.get('fps')!r}") from None
            asm = _Assembler(path, joints, fps, FORMAT_CSV, header)
            header_line = lineno
            ncols = len(cells)
            continue
        if len(cells) != ncols:
            if i == last_nonblank and len(cells) < ncols:
                truncated = (f"line {lineno}: last line has {len(cells)} of {ncols} values (file truncated?); "
                             f"kept the {len(asm)} complete frames before it")
                break
            return _fail(asm, f"expected {ncols} values, found {len(cells)}", lineno, on_error, max_abs)
        try:
            vals = [float(c) if c else math.nan for c in cells]
        except ValueError:
            bad = next(c for c in cells if c and not _is_float(c))
            if i == last_nonblank and not text.endswith(("\n", "\r")):
                truncated = f"line {lineno}: last line is incomplete (file truncated?)"
                break
            return _fail(asm, f"not a number: {bad[:40]!r}", lineno, on_error, max_abs)
        t = vals[0]
        if not math.isfinite(t):
            return _fail(asm, "time is missing or not finite", lineno, on_error, max_abs)
        if t <= last_t:
            return _fail(asm, f"time {t:g} does not increase (previous {last_t:g})", lineno, on_error, max_abs)
        arr = np.array(vals[1:]).reshape(-1, 4)
        c = arr[:, 3]
        c = np.where(np.isfinite(c), c, 0.0)
        if ((c < 0) | (c > 1)).any():
            return _fail(asm, "confidence must be between 0 and 1", lineno, on_error, max_abs)
        asm.add(t, arr[:, :3], c, lineno)
        last_t = t
    if asm is None:
        raise RecordingError(path, "no header row (time,<Joint>_x,...)", partial=None)
    if not len(asm):
        seq0 = asm.build(max_abs)
        seq0.meta["header_line"] = header_line
        raise RecordingError(path, "no complete frame after the header" + (" (file truncated?)" if truncated else ""),
                             partial=seq0)
    seq = asm.build(max_abs)
    seq.meta["header_line"] = header_line
    if truncated:
        seq.meta["truncated"] = True
        seq.meta["warnings"].append(truncated)
    return seq


def _is_float(s: str) -> bool:
    try:
        float(s)
        return True
    except ValueError:
        return False


# ---------------------------------------------------------------------------
# JSON

def _frame_from_obj(obj, nj: int):
    """(t, p (nj,3), c (nj,)) from a frame object, or raise ValueError(problem)."""
    if not isinstance(obj, dict):
        raise ValueError("a frame must be an object with t, p, c")
    t, p, c = obj.get("t"), obj.get("p"), obj.get("c")
    if not isinstance(t, (int, float)) or isinstance(t, bool) or not math.isfinite(t):
        raise ValueError(f"frame time 't' must be a number, got {t!r}")
    if not isinstance(p, list) or len(p) != nj:
        raise ValueError(f"'p' must list {nj} joints, got {len(p) if isinstance(p, list) else type(p).__name__}")
    if c is None:
        c = [0.0 if q is None else 1.0 for q in p]
    if not isinstance(c, list) or len(c) != nj:
        raise ValueError(f"'c' must list {nj} confidences")
    pos = np.full((nj, 3), np.nan)
    for k, q in enumerate(p):
        if q is None:
            continue
        if not isinstance(q, list) or len(q) != 3:
            raise ValueError(f"joint {k + 1}: position must be [x, y, z] or null")
        for a, v in enumerate(q):
            if v is None:
                continue
            if not isinstance(v, (int, float)) or isinstance(v, bool):
                raise ValueError(f"joint {k + 1}: coordinate is not a number: {v!r}")
            pos[k, a] = v
    conf = np.zeros(nj)
    for k, v in enumerate(c):
        if v is None:
            continue
        if not isinstance(v, (int, float)) or isinstance(v, bool) or not (0 <= v <= 1):
            raise ValueError(f"joint {k + 1}: confidence must be a number in [0, 1], got {v!r}")
        conf[k] = v
    return float(t), pos, conf


def _header_from_obj(path, obj, line) -> _Assembler:
    if not isinstance(obj, dict) or obj.get("format") != FORMAT:
        raise RecordingError(path, f"not a {FORMAT} JSON file (\"format\" is {obj.get('format')!r})"
                             if isinstance(obj, dict) else "top level is not an object", line)
    version = obj.get("version")
    if version != VERSION:
        if isinstance(version, float) and version.is_integer():
            version = int(version)  # read as a float (_loads), written as the integer it is
        raise RecordingError(path, f"unsupported version {version!r} (this reader knows {VERSION})", line)
    joints = obj.get("joints")
    if not isinstance(joints, list):
        raise RecordingError(path, "'joints' must be a list of names", line)
    _check_joints(path, joints, line)
    fps = obj.get("fps", 30.0)
    if not isinstance(fps, (int, float)) or isinstance(fps, bool) or not (fps > 0 and math.isfinite(fps)):
        raise RecordingError(path, f"'fps' must be a positive number, got {fps!r}", line)
    header = obj.get("meta") if isinstance(obj.get("meta"), dict) else {}
    return _Assembler(path, joints, fps, FORMAT_JSON, header)


def load_ksynth_json(path, max_abs: float = MAX_ABS_DEFAULT, on_error: str = "raise") -> SkeletonSequence:
    check_on_error(on_error)
    text = read_text(path)
    try:
        obj = _loads(text)
    except json.JSONDecodeError:
        obj = None
    if obj is not None:
        asm = _header_from_obj(path, obj, 1)
        frames = obj.get("frames")
        if not isinstance(frames, list):
            raise RecordingError(path, "'frames' must be a list", 1, partial=asm.build(max_abs))
        last_t = -math.inf
        for k, fr in enumerate(frames):
            try:
                t, p, c = _frame_from_obj(fr, len(asm.joints))
                if t <= last_t:
                    raise ValueError(f"time {t:g} does not increase (previous {last_t:g})")
            except ValueError as e:
                return _fail(asm, f"frame {k + 1}: {e}", None, on_error, max_abs)
            asm.add(t, p, c, k + 1)
            last_t = t
        return finish(path, len(asm), lambda: asm.build(max_abs))
    return _load_json_lines(path, text, max_abs, on_error)


def _load_json_lines(path, text: str, max_abs: float, on_error: str) -> SkeletonSequence:
    """Read a file in the writer's layout that is not valid JSON (cut off, or being written)."""
    lines = text.splitlines()
    first = lines[0].strip() if lines else ""
    key = '"frames"'
    cut = first.rfind(key)
    if cut < 0 or not first.rstrip().endswith("["):
        try:
            _loads(text)
        except json.JSONDecodeError as e:
            raise RecordingError(path, f"invalid JSON: {e.msg}", e.lineno) from None
    try:
        hdr = _loads(first[:cut].rstrip().rstrip(",") + "}")
    except json.JSONDecodeError as e:
        raise RecordingError(path, f"invalid JSON header: {e.msg}", 1) from None
    asm = _header_from_obj(path, hdr, 1)
    last_nonblank = len(lines) - 1
    while last_nonblank > 0 and not lines[last_nonblank].strip():
        last_nonblank -= 1
    last_t = -math.inf
    closed = False
    truncated = None
    for i in range(1, len(lines)):
        lineno = i + 1
        s = lines[i].strip()
        if not s:
            continue
        if closed:
            return _fail(asm, "text after the end of the frames list", lineno, on_error, max_abs)
        if s.startswith("]"):
            closed = True
            continue
        s = s.lstrip(",").rstrip(",").strip()
        try:
            obj = _loads(s)
        except json.JSONDecodeError as e:
            if i == last_nonblank:
                truncated = (f"line {lineno}: last frame is incomplete (file truncated?); "
                             f"kept the {len(asm)} complete frames before it")
                break
            return _fail(asm, f"invalid JSON frame: {e.msg}", lineno, on_error, max_abs)
        try:
            t, p, c = _frame_from_obj(obj, len(asm.joints))
            if t <= last_t:
                raise ValueError(f"time {t:g} does not increase (previous {last_t:g})")
        except ValueError as e:
            return _fail(asm, str(e), lineno, on_error, max_abs)
        asm.add(t, p, c, lineno)
        last_t = t
    if not closed and truncated is None:
        truncated = (f"the frames list is not closed (recording interrupted?); "
                     f"kept the {len(asm)} complete frames")
    return finish(path, len(asm), lambda: asm.build(max_abs), truncated)


def load_ksynth(path, max_abs: float = MAX_ABS_DEFAULT, on_error: str = "raise") -> SkeletonSequence:
    """Read either variant, chosen by content."""
    with open(path, "rb") as fh:
        head = fh.read(4096)
    if sniff_json(path, head.removeprefix(codecs.BOM_UTF8)):
        return load_ksynth_json(path, max_abs=max_abs, on_error=on_error)
    return load_ksynth_csv(path, max_abs=max_abs, on_error=on_error)


# ---------------------------------------------------------------------------
# writing

def _format_of(path, fmt: Optional[str]) -> str:
    if fmt is None:
        suffix = Path(path).suffix.lower()
        if suffix == ".json":
            return "json"
        if suffix == ".csv":
            return "csv"
        raise KinectSynthError(f"{os.fspath(path)}: cannot tell the format from the extension: use .csv or .json")
    if fmt not in ("csv", "json"):
        raise KinectSynthError(f"format must be 'csv' or 'json', got {fmt!r}")
    return fmt


class SkeletonWriter:
    """Write a take frame by frame (each frame flushed at once).

    ``SkeletonWriter(path, fps=30)``; ``write(frame)`` with a
    :class:`SkeletonFrame` or ``write(t, positions, confidence)``; ``close()``
    (or use it as a context manager).  ``append=True`` continues an existing
    file of the same format and joints (a finished or an interrupted one:
    an incomplete last frame is cut off first).  ``exclusive=True`` never
    replaces a file: one that exists raises ``FileExistsError``.
    """

    def __init__(self, path, fps: float = 30.0, joints: Sequence[str] = KINECT_V1_JOINTS, fmt: Optional[str] = None,
                 meta: Optional[dict] = None, append: bool = False, exclusive: bool = False):
        self.path = Path(path)
        self.fmt = _format_of(path, fmt)
        self.fps = float(fps)
        self.joints = list(joints)
        self.meta = dict(meta or {})
        self.count = 0
        self.last_t = -math.inf
        self._fh = None
        if append and self.path.exists() and self.path.stat().st_size > 0:
            self._open_append()
        else:
            self._open_new("x" if exclusive else "w")

    # -- opening
    def _open_new(self, mode="w"):
        self._fh = open(self.path, mode, encoding="utf-8", newline="\n")
        if self.fmt == "csv":
            settings = {"version": VERSION, "fps": f"{self.fps:g}", "units": "m", "frame": "blender-world"}
            settings.update({k: str(v).replace(" ", "_") for k, v in self.meta.items()})
            self._fh.write(f"# {FORMAT} " + " ".join(f"{k}={v}" for k, v in settings.items()) + "\n")
            cols = ["time"] + [f"{j}_{a}" for j in self.joints for a in _AXES]
            self._fh.write(",".join(cols) + "\n")
        else:
            hdr = {"format": FORMAT, "version": VERSION, "fps": self.fps, "joints": self.joints, "meta": self.meta}
            self._fh.write(json.dumps(hdr, default=str)[:-1] + ', "frames": [')
        self._fh.flush()

    def _open_append(self):
        try:
            old = load_ksynth(self.path)  # truncation is fine, a fault mid-file is not
        except RecordingError as e:
            if e.partial is None or len(e.partial) or "no complete frame" not in e.problem:
                raise KinectSynthError(f"cannot append to {self.path}: {e}") from None
            old = e.partial
        fmt_found = "json" if old.meta["format"] == FORMAT_JSON else "csv"
        if fmt_found != self.fmt:
            raise KinectSynthError(f"cannot append {self.fmt} frames to {self.path}: it is a {fmt_found} take")
        text = read_text(self.path)  # decoded as the readers decode it (a byte order mark dropped, Latin-1 read)
        if list(self._file_joints(text)) != self.joints:
            raise KinectSynthError(f"cannot append to {self.path}: its joints differ from the writer's")
        self.count = len(old)
        self.last_t = float(old.timestamps[-1]) if len(old) else -math.inf
        lines = text.split("\n")
        if self.fmt == "json":
            m = re.search(r"\]\s*\}\s*$", text)
            if m and not old.meta.get("truncated"):
                keep = text[: m.start()].rstrip()
            else:
                last_line = int(old.meta["lines"][-1]) if len(old) else 1
                keep = "\n".join(lines[:last_line]).rstrip().rstrip(",")
            if not keep.endswith(("[", "}")):
                raise KinectSynthError(f"cannot append to {self.path}: not in the writer's layout")
        else:
            last_line = int(old.meta["lines"][-1]) if len(old) else int(old.meta.get("header_line", 2))
            keep = "\n".join(lines[:last_line]) + "\n"
        with open(self.path, "w", encoding="utf-8", newline="\n") as fh:
            fh.write(keep)
        self._fh = open(self.path, "a", encoding="utf-8", newline="\n")

    def _file_joints(self, text: str):
        lines = text.split("\n")
        if self.fmt == "json":
            first = lines[0]
            cut = first.rfind('"frames"')
            try:
                return _loads((first[:cut].rstrip().rstrip(",") + "}") if cut >= 0 else text)["joints"]
            except (json.JSONDecodeError, KeyError, TypeError):
                return []
        for ln in lines:
            if ln.strip() and not ln.startswith("#"):
                cells = ln.strip().split(",")
                return [c[:-2] for c in cells[1::4]]
        return []

    # -- writing
    def write(self, frame_or_t, positions=None, confidence=None) -> None:
        if self._fh is None:
            raise KinectSynthError(f"{self.path}: writer is closed")
        if isinstance(frame_or_t, SkeletonFrame):
            t, positions, confidence = frame_or_t.timestamp, frame_or_t.positions, frame_or_t.confidence
        else:
            t = frame_or_t
        t = float(t)
        p = np.asarray(positions, dtype=np.float64).reshape(len(self.joints), 3)
        c = np.asarray(confidence, dtype=np.float64).reshape(len(self.joints))
        if not math.isfinite(t) or t <= self.last_t:
            raise KinectSynthError(f"{self.path}: frame time {t:g} must be after the previous ({self.last_t:g})")
        c = np.clip(np.nan_to_num(c, nan=0.0), 0.0, 1.0)
        absent = (c <= 0) | ~np.isfinite(p).all(-1)
        c = np.where(absent, 0.0, c)
        if self.fmt == "csv":
            cells = [f"{t:.6f}"]
            for k in range(len(self.joints)):
                if absent[k]:
                    cells += ["", "", "", "0"]
                else:
                    cells += [_fmt(p[k, 0]), _fmt(p[k, 1]), _fmt(p[k, 2]), _fmt_c(c[k])]
            self._fh.write(",".join(cells) + "\n")
        else:
            pj = ["null" if absent[k] else f"[{p[k, 0]:.6f}, {p[k, 1]:.6f}, {p[k, 2]:.6f}]"
                  for k in range(len(self.joints))]
            cj = [_fmt_c(v) for v in c]
            sep = ",\n" if self.count else "\n"
            self._fh.write(f'{sep}{{"t": {t:.6f}, "p": [{", ".join(pj)}], "c": [{", ".join(cj)}]}}')
        self._fh.flush()
        self.count += 1
        self.last_t = t

    def write_sequence(self, seq: SkeletonSequence) -> None:
        idx = [list(seq.joint_names).index(j) for j in self.joints]
        for i in range(len(seq)):
            self.write(seq.timestamps[i], seq.positions[i, idx], seq.confidence[i, idx])

    def close(self) -> None:
        if self._fh is None:
            return
        if self.fmt == "json":
            self._fh.write("\n]}\n")
        self._fh.close()
        self._fh = None

    def __enter__(self):
        return self

    def __exit__(self, *exc):
        self.close()


def save_recording(seq: SkeletonSequence, path, fmt: Optional[str] = None, meta: Optional[dict] = None) -> Path:
    """Write a whole sequence in Kinect Synth's format (CSV or JSON by extension)."""
    with SkeletonWriter(path, fps=seq.fps, joints=seq.joint_names, fmt=fmt, meta=meta) as w:
        w.write_sequence(seq)
    return Path(path)
