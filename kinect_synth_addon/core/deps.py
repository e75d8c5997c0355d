"""scipy, the engine's one dependency beyond numpy, and what to say when it cannot be imported.

Blender ships numpy but not scipy: the extension brings scipy's wheel for its
platform.  That wheel can fail to load where the extension is installed all
the same: scipy has no build for macOS 11 on Apple Silicon (every release for
CPython 3.11 starts at macOS 12), Blender 4.2 runs there and installs the
wheel anyway (README, "Install in Blender").  The failure is then a loader
error deep inside scipy that says neither why nor what to do.  So the modules
the Blender layer imports at enable time take scipy through a stand-in
(:class:`Unavailable`) when it fails, the add-on enables, its panels show
:func:`scipy_problem` and Bake, Start and Build Database raise it
(:func:`require_scipy`) as one :class:`KinectSynthError`.
"""

from __future__ import annotations

import functools
import importlib
import platform
import sys

from .errors import KinectSynthError

# what the engine imports from scipy (rotations, the k-d tree, the solve's LAPACK, the bake's smoothing)
SCIPY_MODULES = ("scipy.spatial.transform", "scipy.spatial", "scipy.linalg.lapack", "scipy.ndimage")


def _first_line(error) -> str:
    text = str(error).strip().splitlines()
    text = text[0] if text else type(error).__name__
    return text if len(text) <= 200 else text[:197] + "..."


def scipy_problem_text(error, system: str | None = None, machine: str | None = None,
                       mac_version: str | None = None) -> str:
    """The message for scipy failing to import with ``error``: its cause, and what to do.  ``system``,
    ``machine`` and ``mac_version`` default to this machine's (``sys.platform``, ``platform.machine()``,
    ``platform.mac_ver()``)."""
    system = sys.platform if system is None else system
    machine = platform.machine() if machine is None else machine
    if mac_version is None and system == "darwin":
        mac_version = platform.mac_ver()[0]
    why = _first_line(error)
    if system == "darwin" and machine == "arm64" and mac_version:
        try:
            major = int(mac_version.split(".")[0])
        except ValueError:
            major = None
        if major is not None and major < 12:
            return (f"Kinect Synth needs macOS 12 or later on Apple Silicon: this Mac runs macOS {mac_version}, "
                    f"and scipy, which the add-on's engine needs, has no build for macOS 11 (the one the "
                    f"extension bundles cannot be loaded: {why}). Update macOS to 12 or later, then enable the "
                    f"add-on again")
    return (f"scipy cannot be imported ({why}), and the add-on's engine needs it. Blender ships only numpy: the "
            f"extension brings scipy in its zip, one per platform. Install the zip made for this platform again "
            f"(README, 'Install in Blender'), then restart Blender")


@functools.lru_cache(maxsize=1)
def scipy_problem() -> str | None:
    """None when the scipy modules the engine uses import; else what to tell the user (checked once)."""
    for name in SCIPY_MODULES:
        try:
            importlib.import_module(name)
        except Exception as e:  # an ImportError, or an OSError of a library that does not load
            return scipy_problem_text(e)
    return None


def require_scipy() -> None:
    """Raise the :func:`scipy_problem` as a KinectSynthError when there is one (an operator's first step)."""
    problem = scipy_problem()
    if problem is not None:
        raise KinectSynthError(problem)


def from_scipy(module: str, *names) -> tuple:
    """``from <module> import <names>`` for a module of the engine's that imports scipy at its top: the names,
    or, when scipy does not load (macOS 11), an :class:`Unavailable` for each, so that the module still
    imports (the add-on enables, the batch says why) and any use says why and what to do."""
    try:
        mod = importlib.import_module(module)
        return tuple(getattr(mod, n) for n in names)
    except (ImportError, OSError) as e:
        return tuple(Unavailable(e) for _ in names)


class Unavailable:
    """Stands in for a name imported from scipy that failed to import (``error``), so that the module
    importing it still imports: any use raises the KinectSynthError that says why and what to do."""

    def __init__(self, error):
        self._error = error

    def __getattr__(self, name):
        if name.startswith("__"):  # copy, pickle, introspection: no scipy needed to answer
            raise AttributeError(name)
        raise KinectSynthError(scipy_problem_text(self._error))

    def __call__(self, *args, **kwargs):
        raise KinectSynthError(scipy_problem_text(self._error))
