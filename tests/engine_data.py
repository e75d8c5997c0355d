"""Small real databases for the engine tests (built once per session, cached in a temp folder)."""

from pathlib import Path

from kinect_synth_addon.core.database import MotionDatabase

from conftest import require_data

# HDM05 classes kept small: a few clips of each other actor, and actor bk held out.
DB_PATTERNS = ("*squat*", "*jog*", "*sneak*", "*grabHigh*", "*kick*", "*hop*")


def hdm05_files(actors, patterns=DB_PATTERNS, per_pattern=3):
    root = require_data("mocap", "hdm05")
    out = []
    for a in actors:
        for pat in patterns:
            fs = sorted(p for p in root.glob(f"HDM_{a}_{pat}") if p.suffix.lower() == ".amc")
            out += fs[:per_pattern]
    return out


def small_db(cache: Path) -> MotionDatabase:
    files = hdm05_files(("bd", "dg", "mm")) + [require_data("mocap", "cmu", "asfamc")]
    return MotionDatabase.load_or_build(files, cache=cache)


def held_out_clips():
    return hdm05_files(("bk",), patterns=("*jog*", "*squat*", "*grabHigh*"), per_pattern=1)
