"""Skeleton recordings: format registry, sniffing, ``load_recording``, statistics.

``load_recording(path, **opts)`` looks at the file's first bytes (and its
name as a tie-breaker), picks the reader and returns a
:class:`~kinect_synth_addon.core.signal.SkeletonSequence` in Blender's world
frame with the 20 Kinect v1 joints.  Built-in formats:

=====================  ==========================================================
``kinect-synth``       our own takes, CSV or JSON (``ksynth_format``)
``kinect-v2-csv``      Kinect v2 body CSV, LabanotationSuite KinectReader
``utkinect``           UTKinect-Action3D ``joints_sXX_eYY.txt``
``msr-action3d``       MSR Action3D ``aXX_sYY_eZZ_skeleton3D.txt``
``oni``                OpenNI ``.oni`` (depth/colour): inspect only, see below
=====================  ==========================================================

Options common to the sensor readers: ``max_abs`` (metres beyond which a
joint is treated as untracked, default 10), ``on_error`` ("raise" or "keep",
see ``_common``) and ``mirror``; format-specific ones are listed in each
module.  An option a format does not take is a clear error.

Extending: ``register_format(FormatSpec(...))``.  Modules of this package
whose name starts with ``oni`` or ``openni`` and that define
``register_formats(register)`` are imported on first use and called with
:func:`register_format` (so the OpenNI layer can plug in a real ``.oni``
loader, ``inspect`` extras and command-line options such as
``--checksums`` without this module knowing about them).  A spec's
``add_arguments(parser)`` adds options to ``scripts/inspect_recording.py``;
its ``inspect(path, options)`` returns extra facts (dict) for the report;
its ``seconds(path)`` the take's length read cheaply (no frame parsed), which
a batch weighs the takes it has left by (:func:`take_seconds`).
"""

from __future__ import annotations

import importlib
import inspect as _inspect
import os
import pkgutil
import re
from dataclasses import dataclass
from pathlib import Path
from typing import Callable, Optional

import numpy as np

from ..core.errors import KinectSynthError
from ..core.naming import KINECT_V1_JOINTS
from ..core.signal import SkeletonSequence
from . import kinect_v2_csv, ksynth_format, msr_action3d, utkinect
from ._common import RecordingError  # noqa: F401  (re-exported)
from .camera_space import orientation_facts

HEAD_BYTES = 8192
TRACKED_MIN = 0.75  # confidence >= this counts as "tracked" in statistics; (0, this) "inferred"


@dataclass
class FormatSpec:
    """One recording format."""

    name: str
    description: str
    sniff: Callable[[Path, bytes], bool]
    load: Optional[Callable[..., SkeletonSequence]] = None
    extensions: tuple = ()
    name_pattern: Optional[str] = None  # regex on the file name, a tie-breaker and fallback
    inspect: Optional[Callable[[Path, dict], dict]] = None
    add_arguments: Optional[Callable] = None
    priority: int = 0
    seconds: Optional[Callable[[Path], Optional[float]]] = None  # the take's length, read cheaply (no frame parsed)

    def matches_name(self, path: Path) -> bool:
        if self.name_pattern and re.search(self.name_pattern, path.name):
            return True
        return False

    def matches_extension(self, path: Path) -> bool:
        name = path.name.lower()
        return any(name.endswith(e) for e in self.extensions)


_REGISTRY: dict = {}
_PLUGINS_LOADED = False
PLUGIN_ERRORS: dict = {}
PLUGIN_PREFIXES = ("oni", "openni")


def register_format(spec: FormatSpec, replace: bool = False) -> FormatSpec:
    """Add a format (``replace=True`` to override one with the same name)."""
    if spec.name in _REGISTRY and not replace:
        raise KinectSynthError(f"recording format {spec.name!r} is already registered")
    _REGISTRY[spec.name] = spec
    return spec


def _load_plugins() -> None:
    global _PLUGINS_LOADED
    if _PLUGINS_LOADED:
        return
    _PLUGINS_LOADED = True
    pkg = __name__.rsplit(".", 1)[0]
    here = str(Path(__file__).resolve().parent)
    for info in pkgutil.iter_modules([here]):
        if not info.name.startswith(PLUGIN_PREFIXES):
            continue
        try:
            mod = importlib.import_module(f"{pkg}.{info.name}")
        except Exception as e:  # an optional dependency missing must not break the other formats
            PLUGIN_ERRORS[info.name] = f"{type(e).__name__}: {e}"
            continue
        hook = getattr(mod, "register_formats", None)
        if callable(hook):
            try:
                hook(register_format)
            except Exception as e:
                PLUGIN_ERRORS[info.name] = f"{type(e).__name__}: {e}"


def formats() -> list:
    """The registered formats (plugins included)."""
    _load_plugins()
    return sorted(_REGISTRY.values(), key=lambda s: -s.priority)


def get_format(name: str) -> FormatSpec:
    _load_plugins()
    try:
        return _REGISTRY[name]
    except KeyError:
        raise KinectSynthError(f"unknown recording format {name!r}; known: {', '.join(_REGISTRY)}") from None


def _head(path: Path) -> bytes:
    if not path.exists():
        raise RecordingError(path, "file does not exist")
    if path.is_dir():
        raise RecordingError(path, "is a folder, not a recording file")
    try:
        with open(path, "rb") as fh:
            return fh.read(HEAD_BYTES)
    except OSError as e:
        raise RecordingError(path, f"cannot read: {e.strerror or e}") from None


def detect_format(path) -> FormatSpec:
    """The format of a file, from its content (name and extension break ties).

    When no format recognises the content but the file name is typical of one
    (``joints_s01_e01.txt``, ``*_skeleton3D.txt``), that format's reader is
    used, so that its error names the faulty line.
    """
    path = Path(path)
    head = _head(path)
    if head.startswith(b"\xef\xbb\xbf"):  # a UTF-8 byte order mark (Windows editors): the readers drop it too
        head = head[3:]
    if not head.strip():
        raise RecordingError(path, "file is empty")
    specs = formats()
    hits = []
    for spec in specs:
        try:
            ok = spec.sniff(path, head)
        except Exception:
            ok = False
        if ok:
            hits.append(spec)
    if hits:
        hits.sort(key=lambda s: (not s.matches_name(path), not s.matches_extension(path), -s.priority))
        return hits[0]
    by_name = [s for s in specs if s.matches_name(path) and s.load is not None]
    if len(by_name) == 1:
        return by_name[0]
    first = head.decode("latin-1", "replace").splitlines()[0][:80] if head else ""
    known = "; ".join(f"{s.name} ({s.description})" for s in specs)
    raise RecordingError(path, f"unknown recording format (first line: {first!r}). Known formats: {known}", 1)


def _check_options(spec: FormatSpec, opts: dict) -> None:
    if not opts or spec.load is None:
        return
    params = _inspect.signature(spec.load).parameters
    if any(p.kind == p.VAR_KEYWORD for p in params.values()):
        return
    accepted = [n for n in params if n != "path"]
    bad = [k for k in opts if k not in accepted]
    if bad:
        raise KinectSynthError(f"option(s) {', '.join(bad)} do not apply to {spec.name} recordings "
                               f"(accepted: {', '.join(accepted) or 'none'})")


def load_recording(path, format: Optional[str] = None, **opts) -> SkeletonSequence:
    """Read any supported skeleton recording (see the module docstring)."""
    spec = get_format(format) if format else detect_format(path)
    if spec.load is None:
        raise RecordingError(path, f"{spec.name} files hold no skeletons this reader can load ({spec.description})")
    _check_options(spec, opts)
    return spec.load(path, **opts)


def take_seconds(path) -> Optional[float]:
    """About how long a recording's take is, in seconds, read cheaply: from its first and last frames' times
    or its line count (the format's ``seconds``), the frames between not parsed, so a batch can weigh the
    takes it has left.  None when the format has no such reading or the file does not give one (its clock
    infinite, or ending before it starts: a damaged file)."""
    try:
        spec = detect_format(path)
        seconds = float(spec.seconds(Path(path))) if spec.seconds is not None else None
    except (KinectSynthError, OSError, ValueError, IndexError):
        return None
    return seconds if seconds is not None and 0 <= seconds < float("inf") else None


# ---------------------------------------------------------------------------
# statistics

def tracking_stats(seq: SkeletonSequence) -> dict:
    """Per-joint share of frames tracked / inferred / missing.

    tracked: confidence >= 0.75; inferred: 0 < confidence < 0.75; missing: 0.
    """
    c = np.asarray(seq.confidence)
    T = max(len(seq), 1)
    out = {}
    for k, name in enumerate(seq.joint_names):
        ck = c[:, k] if len(seq) else np.zeros(0)
        tracked = int((ck >= TRACKED_MIN).sum())
        missing = int((ck <= 0).sum())
        inferred = int(len(ck) - tracked - missing)
        out[name] = {"tracked": tracked / T, "inferred": inferred / T, "missing": missing / T}
    allc = c.ravel()
    n = max(allc.size, 1)
    overall = {"tracked": float((allc >= TRACKED_MIN).sum() / n),
               "missing": float((allc <= 0).sum() / n)}
    overall["inferred"] = float(1.0 - overall["tracked"] - overall["missing"]) if allc.size else 0.0
    return {"joints": out, "overall": overall}


def summarize(seq: SkeletonSequence) -> dict:
    """Frame count, duration, rates, joint set, tracking statistics, warnings."""
    ts = np.asarray(seq.timestamps)
    T = len(seq)
    duration = float(ts[-1] - ts[0]) if T > 1 else 0.0
    d = np.diff(ts) if T > 1 else np.zeros(0)
    info = {
        "frames": T,
        "duration": duration,
        "fps": float(seq.fps),
        "measured_rate": float(1.0 / np.median(d)) if len(d) and np.median(d) > 0 else None,
        "mean_rate": float((T - 1) / duration) if duration > 0 else None,
        "start_time": float(ts[0]) if T else None,
        "joint_names": list(seq.joint_names),
    }
    info.update(tracking_stats(seq))
    meta = seq.meta or {}
    info["warnings"] = list(meta.get("warnings", []))
    for key in ("truncated", "faulty", "invalid_joints", "duplicates_dropped", "empty_frames", "effective_fps",
                "action", "subject", "take", "confidence_mode"):
        if key in meta:
            v = meta[key]
            info[key] = v.item() if isinstance(v, np.generic) else v
    if "actions" in meta:
        info["actions"] = meta["actions"]
    if "extra_joints" in meta:
        info["extra_joints"] = sorted(meta["extra_joints"])
    if T and tuple(seq.joint_names) == KINECT_V1_JOINTS:
        # medians in metres; all > 0 for a performer facing the sensor (see camera_space.orientation_facts)
        info["orientation"] = orientation_facts(seq)
    return info


def inspect_recording(path, format: Optional[str] = None, options: Optional[dict] = None, **opts) -> dict:
    """Everything ``scripts/inspect_recording.py`` reports, as a dict.

    ``options``: parsed command-line options for the format's ``inspect``
    hook (e.g. ``{"checksums": True}``); ``opts`` go to the loader.
    """
    path = Path(path)
    spec = get_format(format) if format else detect_format(path)
    info = {"path": os.fspath(path), "format": spec.name, "description": spec.description}
    if spec.load is not None:
        _check_options(spec, opts)
        seq = spec.load(path, **opts)
        info.update(summarize(seq))
    if spec.inspect is not None:
        info.update(spec.inspect(path, dict(options or {})))
    return info


# ---------------------------------------------------------------------------
# built-in formats

def _sniff_oni(path, head: bytes) -> bool:
    return head[:4] == b"NI10"


def _inspect_oni(path, options: dict) -> dict:
    try:
        from . import oni
    except Exception as e:  # pragma: no cover - module missing or broken
        return {"note": f".oni reader unavailable: {e}"}
    describe = getattr(oni, "describe", None)
    if describe is None:  # pragma: no cover
        return {"note": ".oni reader has no describe()"}
    try:
        return {"oni": describe(path)}
    except KinectSynthError as e:
        raise RecordingError(path, f"cannot read the .oni file: {e}") from None


register_format(FormatSpec(
    "kinect-synth-json", "Kinect Synth skeleton take, JSON", ksynth_format.sniff_json,
    ksynth_format.load_ksynth_json, (".json",), priority=30, seconds=ksynth_format.take_seconds))
register_format(FormatSpec(
    "kinect-synth-csv", "Kinect Synth skeleton take, CSV", ksynth_format.sniff_csv,
    ksynth_format.load_ksynth_csv, (".csv",), priority=30, seconds=ksynth_format.take_seconds))
register_format(FormatSpec(
    "kinect-v2-csv", "Kinect v2 body CSV (timestamp, 25 x X,Y,Z,state)", kinect_v2_csv.sniff,
    kinect_v2_csv.load_kinect_v2_csv, (".csv",), priority=20, seconds=kinect_v2_csv.take_seconds))
register_format(FormatSpec(
    "utkinect", "UTKinect-Action3D joints_sXX_eYY.txt (frame, 20 x x y z)", utkinect.sniff,
    utkinect.load_utkinect, (".txt",), name_pattern=r"^joints_s\d+_e\d+", priority=10,
    seconds=utkinect.take_seconds))
register_format(FormatSpec(
    "msr-action3d", "MSR Action3D *_skeleton3D.txt (20 lines of x y z c per frame)", msr_action3d.sniff,
    msr_action3d.load_msr_action3d, (".txt",), name_pattern=r"_skeleton3D\.txt$", priority=5,
    seconds=msr_action3d.take_seconds))
register_format(FormatSpec(
    "oni", "OpenNI .oni recording (depth/colour streams; skeletons need the OpenNI source)", _sniff_oni,
    None, (".oni",), inspect=_inspect_oni, priority=40))
