#!/usr/bin/env python3
"""Describe a recording: format, frames, duration, rate, joints and tracking (or an .oni's streams).

    python scripts/inspect_recording.py PATH [--json] [--format NAME]
    blender --background --factory-startup --python scripts/inspect_recording.py -- PATH [...]

Works on every format ``kinect_synth_addon.sources.recordings`` knows
(Kinect Synth takes, Kinect v2 CSV, UTKinect, MSR Action3D, .oni), and on the
mocap clips (.bvh, .amc) the Bake and the batch take as stand-in performers,
read as they read them (``core.motion.inspect_motion``: the skeleton or joint
map, units and the clip's problems besides frames, rate and joints).  Formats
can add their own options and facts: a registered ``FormatSpec`` with
``add_arguments(parser)`` adds options here (e.g. ``--checksums`` for .oni)
and its ``inspect(path, options)`` receives the parsed options as a dict.
Exit status: 0 ok, 2 unreadable or unknown file.
"""

from __future__ import annotations

import argparse
import json
import os
import sys
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent))  # scripts/ (blender -P does not add it)
from _common import script_args  # noqa: E402  (sets the import path)

import numpy as np  # noqa: E402

from kinect_synth_addon.core.database import MOTION_SUFFIXES  # noqa: E402
from kinect_synth_addon.core.errors import KinectSynthError  # noqa: E402
from kinect_synth_addon.core.motion import inspect_motion  # noqa: E402
from kinect_synth_addon.sources import recordings  # noqa: E402

BASE_OPTIONS = ("path", "json", "format")


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog="inspect_recording.py", description=__doc__.split("\n\n")[0])
    p.add_argument("path", help="recording file, or a mocap clip (.bvh, .amc)")
    p.add_argument("--json", action="store_true", help="print the facts as JSON")
    p.add_argument("--format", help="skip detection; one of: " + ", ".join(s.name for s in recordings.formats()))
    for spec in recordings.formats():
        if spec.add_arguments is not None:
            spec.add_arguments(p)
    return p


def _jsonable(o):
    if isinstance(o, np.ndarray):
        return o.tolist()
    if isinstance(o, np.generic):
        return o.item()
    if isinstance(o, Path):
        return str(o)
    raise TypeError(f"not JSON serialisable: {type(o).__name__}")


def _finite(o):
    """The report with NaN and infinities as null: strict JSON, which has no NaN."""
    if isinstance(o, dict):
        return {k: _finite(v) for k, v in o.items()}
    if isinstance(o, (list, tuple)):
        return [_finite(v) for v in o]
    if isinstance(o, (np.ndarray, np.generic)):
        return _finite(o.tolist())
    if isinstance(o, float) and not np.isfinite(o):
        return None
    return o


def _pct(x: float) -> str:
    return f"{100.0 * x + 0.0:5.1f}%"  # + 0.0: no "-0.0%"


def _generic(key, value, indent="") -> list:
    if isinstance(value, dict):
        out = [f"{indent}{key}:"]
        for k, v in value.items():
            out += _generic(k, v, indent + "  ")
        return out
    if isinstance(value, list) and value and isinstance(value[0], dict):
        out = [f"{indent}{key}:"]
        for i, v in enumerate(value):
            out += _generic(f"[{i}]", v, indent + "  ")
        return out
    return [f"{indent}{key}: {value}"]


def format_text(info: dict) -> str:
    lines = [f"file:      {info['path']}", f"format:    {info['format']} ({info['description']})"]
    shown = {"path", "format", "description"}
    if "frames" in info:
        rate = info.get("measured_rate")
        lines.append(
            f"frames:    {info['frames']}   duration {info['duration']:.3f} s   nominal {info['fps']:g} fps"
            + (f"   measured {rate:.2f} /s (median interval)" if rate else "")
            + (f"   mean {info['mean_rate']:.2f} /s" if info.get("mean_rate") else ""))
        names = info["joint_names"]
        lines.append(f"joints:    {len(names)} ({', '.join(names)})")
        if "overall" in info:  # a recording's tracking (a mocap clip has none)
            o = info["overall"]
            lines.append(f"tracking:  tracked {_pct(o['tracked'])}  inferred {_pct(o['inferred'])}  "
                         f"missing {_pct(o['missing'])}  (tracked: confidence >= {recordings.TRACKED_MIN:g})")
            lines.append(f"  {'joint':<16}{'tracked':>9}{'inferred':>10}{'missing':>9}")
            for name, s in info["joints"].items():
                lines.append(f"  {name:<16}{_pct(s['tracked']):>9}{_pct(s['inferred']):>10}{_pct(s['missing']):>9}")
        shown |= {"frames", "duration", "fps", "measured_rate", "mean_rate", "joint_names", "overall", "joints",
                  "start_time"}
    for key in ("skeleton", "units", "bake"):  # a mocap clip's (inspect_motion)
        if key in info:
            lines.append(f"{key + ':':<11}{info[key]}")
            shown.add(key)
    warnings = info.get("warnings") or []
    shown.add("warnings")
    if warnings:
        lines.append("warnings:")
        lines += [f"  - {w}" for w in warnings]
    for key, value in info.items():
        if key not in shown:
            lines += _generic(key, value)
    return "\n".join(lines)


def main(argv=None) -> int:
    argv = script_args(argv)
    args = build_parser().parse_args(argv)
    options = {k: v for k, v in vars(args).items() if k not in BASE_OPTIONS}
    try:
        if args.format is None and Path(args.path).suffix.lower() in MOTION_SUFFIXES:
            info = inspect_motion(args.path)
        else:
            info = recordings.inspect_recording(args.path, format=args.format, options=options)
    except KinectSynthError as e:
        print(f"error: {e}", file=sys.stderr)
        return 2
    text = json.dumps(_finite(info), indent=2, default=_jsonable, allow_nan=False) if args.json else format_text(info)
    try:
        print(text, flush=True)
    except BrokenPipeError:  # piped into head, which stopped reading: not an error of ours
        os.dup2(os.open(os.devnull, os.O_WRONLY), sys.stdout.fileno())  # no second error at exit
    return 0


if __name__ == "__main__":
    sys.exit(main())
