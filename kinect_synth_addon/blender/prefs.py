"""Add-on preferences: default paths.  Never read at import time."""

from __future__ import annotations

from pathlib import Path

import bpy
from bpy.props import StringProperty

from ..core.errors import KinectSynthError

# The add-on's root package: "bl_ext.<repo>.kinect_synth" when installed as an
# extension, "kinect_synth_addon" from a checkout.
ADDON_ID = __package__.rpartition(".")[0]


class KSYNTH_AP_preferences(bpy.types.AddonPreferences):
    bl_idname = ADDON_ID

    mocap_dir: StringProperty(
        name="Mocap Folder", subtype="DIR_PATH",
        description="Default database sources: a folder of .bvh/.amc clips (several separated by ';')",
    )
    recordings_dir: StringProperty(name="Recordings Folder", subtype="DIR_PATH",
                                   description="Where Live saves the sensor frames of every recorded take "
                                               "(empty: recordings in your user data folder, "
                                               "~/.local/share/kinect_synth on Linux; kept when the "
                                               "extension is uninstalled)")
    cache_dir: StringProperty(name="Cache Folder", subtype="DIR_PATH",
                              description="Database cache (empty: the extension's user folder)")
    openni_redist: StringProperty(name="OpenNI2 Redist", subtype="DIR_PATH",
                                  description="Folder holding the OpenNI2 library (user-provided)")
    nite_redist: StringProperty(name="NiTE2 Redist", subtype="DIR_PATH",
                                description="Folder holding NiTE2 for live skeletons (user-provided, optional)")

    def draw(self, context):
        layout = self.layout
        from ..core.deps import scipy_problem

        problem = scipy_problem()
        if problem is not None:  # shown where the add-on was just enabled (core.deps)
            from .panels import alert_lines

            alert_lines(layout, problem, width=90)
        layout.use_property_split = True
        col = layout.column(heading="Data")
        col.prop(self, "mocap_dir")
        col.prop(self, "recordings_dir")
        col.prop(self, "cache_dir")
        col = layout.column(heading="Sensor")
        col.prop(self, "openni_redist")
        col.prop(self, "nite_redist")


classes = (KSYNTH_AP_preferences,)


def get_prefs(context=None):
    """The preferences, or None when the add-on is not enabled as such (scripts, tests)."""
    context = context or bpy.context
    addon = context.preferences.addons.get(ADDON_ID)
    return addon.preferences if addon is not None else None


def _split(text: str):
    return [Path(bpy.path.abspath(s.strip())) for s in (text or "").split(";") if s.strip()]


DATA_HINT = ("in Blender: set Mocap Folder in the add-on's Preferences (Edit > Preferences > Add-ons > Kinect "
             "Synth), or Sources in the Database panel, to a folder of .bvh/.amc clips")


def db_sources(context, settings):
    """Database sources: the scene's setting, else the preference, else the core's default (the data folder's
    clips, :func:`default_db_sources`)."""
    srcs = _split(settings.db_sources)
    if not srcs:
        p = get_prefs(context)
        srcs = _split(p.mocap_dir) if p is not None else []
    return srcs or default_db_sources()


def default_db_sources(hint: str = DATA_HINT):
    """The core's default database sources, the data folder's clips; its error ends with ``hint`` (what to set
    instead).  An installed extension has no data folder: its error is then only the hint (the core's own
    message, a data folder inside Blender's extensions and a script the zip lacks, speaks to a checkout, where
    it is kept before the hint)."""
    from ..core.database import default_sources

    try:
        return default_sources()
    except KinectSynthError as e:
        if ADDON_ID.startswith("bl_ext."):  # the core's folder and script are a checkout's: not there
            raise type(e)(f"no motion database sources: {hint}") from None
        raise type(e)(f"{e}; {hint}") from None


def cache_path(context=None, create: bool = True) -> Path:
    """Database cache folder: the preference, else the extension's user folder, else the core's cache.
    Made when missing, unless ``create`` is False (a panel's draw names it and touches nothing)."""
    p = get_prefs(context)
    if p is not None and p.cache_dir.strip():
        path = Path(bpy.path.abspath(p.cache_dir.strip()))
        if create:
            path.mkdir(parents=True, exist_ok=True)
        return path
    if ADDON_ID.startswith("bl_ext."):
        return Path(bpy.utils.extension_path_user(ADDON_ID, path="cache", create=create))
    from ..core.paths import cache_dir

    return cache_dir(create=create)


def recordings_path(context=None) -> Path:
    """Where Live saves a recorded take's sensor frames: the preference, else the core's
    :func:`~..core.paths.recordings_dir` (in the user's data folder), never a cache folder (one may be
    cleared) nor the extension's user folder (Blender deletes that when the extension is uninstalled): these
    takes are the user's own.  Made by the take's writer when it has a frame."""
    p = get_prefs(context)
    if p is not None and p.recordings_dir.strip():
        return Path(bpy.path.abspath(p.recordings_dir.strip()))
    from ..core.paths import recordings_dir

    return recordings_dir()
