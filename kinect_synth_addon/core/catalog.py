"""What a motion file is: its frame rate and motion class, from its name.

CMU AMC files carry no frame rate: CMU's trial table (``meta/CMU data.csv``
in the data folder) gives it (most trials are 120 fps, some 60).  HDM05 names
end in the rate (``..._120.amc``).  The motion class (walk, run, jump, other)
comes from the name or CMU's description.
"""

from __future__ import annotations

import csv
import functools
import re
from pathlib import Path

from .paths import data_dir

CLASSES = ("walk", "run", "jump", "other")

_CLASS_WORDS = (
    ("run", ("run", "jog", "dash", "sprint")),
    ("jump", ("jump", "hop", "leap")),
    ("walk", ("walk", "sneak", "stride", "march")),
)


def motion_class(text: str) -> str:
    t = text.lower()
    for cls, words in _CLASS_WORDS:
        if any(w in t for w in words):
            return cls
    return "other"


@functools.lru_cache(maxsize=1)
def _cmu_table():
    table = {}
    path = data_dir() / "meta" / "CMU data.csv"
    if not path.is_file():
        return table
    with open(path, newline="", encoding="utf-8", errors="replace") as f:
        for row in csv.DictReader(f):
            try:
                key = f"{int(row['Subject']):02d}_{int(row['Trial #']):02d}"
                table[key] = (float(row["framerate"]), row["Motion Description"])
            except (KeyError, ValueError):
                continue
    return table


def cmu_trial(stem: str):
    """(fps, description) of a CMU trial like ``35_01``, or None."""
    m = re.match(r"^(\d+)_(\d+)", stem)
    if not m:
        return None
    return _cmu_table().get(f"{int(m.group(1)):02d}_{int(m.group(2)):02d}")


def file_fps(path, default: float = 120.0) -> float:
    stem = Path(path).stem
    m = re.search(r"_(\d{2,3})$", stem)
    if stem.startswith("HDM_") and m:
        return float(m.group(1))
    info = cmu_trial(stem)
    if info:
        return info[0]
    return default


def file_class(path) -> str:
    stem = Path(path).stem
    info = cmu_trial(stem)
    if info and not stem.startswith("HDM_"):
        return motion_class(info[1])
    return motion_class(stem)


def actor_of(path) -> str:
    """The performer of a clip: HDM05 actor (``bk``), CMU subject (``35``) or Bandai Namco figure
    (``bandai-dataset-2``: its actors' proportions are aligned to one skeleton per dataset)."""
    stem = Path(path).stem
    m = re.match(r"^HDM_([A-Za-z]+)_", stem)
    if m:
        return m.group(1)
    m = re.match(r"^(\d+)_\d+", stem)
    if m:
        return m.group(1)
    m = re.match(r"^(dataset-\d+)_[a-z-]+_[a-z-]+_\d+$", stem)
    if m:  # Bandai Namco: three actors, their proportions aligned to one figure per dataset
        return f"bandai-{m.group(1)}"
    return stem
