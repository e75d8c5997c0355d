"""Where data lives.

Real data is never copied into the repository.  Code finds it through the
``KINECT_SYNTH_DATA`` environment variable, falling back to ``../shared/data``
relative to the project root (the folder that holds ``kinect_synth_addon``).
"""

from __future__ import annotations

import os
from pathlib import Path

from .errors import DataNotFoundError

ENV_DATA = "KINECT_SYNTH_DATA"
ENV_CACHE = "KINECT_SYNTH_CACHE"
ENV_RECORDINGS = "KINECT_SYNTH_RECORDINGS"

PROJECT_ROOT = Path(__file__).resolve().parents[2]


def data_dir(required: bool = False) -> Path:
    """The folder of real data (mocap/, kinect/, depth/, meta/)."""
    env = os.environ.get(ENV_DATA)
    path = Path(env).expanduser() if env else (PROJECT_ROOT / ".." / "shared" / "data").resolve()
    if required and not path.is_dir():
        raise DataNotFoundError(
            f"data folder {path} does not exist: set {ENV_DATA} to the folder holding mocap/ "
            f"(or run scripts/fetch_data.py to download the default set)"
        )
    return path


def cache_dir(create: bool = True) -> Path:
    """Folder for derived files (database caches).  Created on demand (``create=False``: only named, e.g.
    for a panel that shows it)."""
    env = os.environ.get(ENV_CACHE)
    path = Path(env).expanduser() if env else Path.home() / ".cache" / "kinect_synth"
    if create:
        path.mkdir(parents=True, exist_ok=True)
    return path


def user_data_dir() -> Path:
    """The folder of the user's own files that Kinect Synth writes (Live's recorded takes): not a cache folder,
    which may be cleared, nor Blender's extension folder, which an uninstall deletes.  Linux (and other
    Unix): ``$XDG_DATA_HOME/kinect_synth`` (default ``~/.local/share/kinect_synth``); macOS:
    ``~/Library/Application Support/Kinect Synth``; Windows: ``%APPDATA%\\Kinect Synth``.  Not created here."""
    import sys

    if sys.platform == "win32":
        base = os.environ.get("APPDATA")
        return (Path(base) if base else Path.home() / "AppData" / "Roaming") / "Kinect Synth"
    if sys.platform == "darwin":
        return Path.home() / "Library" / "Application Support" / "Kinect Synth"
    base = os.environ.get("XDG_DATA_HOME", "").strip()
    return (Path(base).expanduser() if base else Path.home() / ".local" / "share") / "kinect_synth"


def recordings_dir() -> Path:
    """Where Live saves recorded takes by default: ``KINECT_SYNTH_RECORDINGS``, else ``recordings`` in
    :func:`user_data_dir`.  Made by the take's writer when it has a frame."""
    env = os.environ.get(ENV_RECORDINGS, "").strip()
    return Path(env).expanduser() if env else user_data_dir() / "recordings"
