"""Kinect Synth: full-body animation from a depth sensor's sparse skeleton.

This file stays importable without Blender so that ``kinect_synth_addon.core``
and ``kinect_synth_addon.sources`` can be used and tested on their own; the
Blender layer is imported only when Blender registers the extension.
"""


def register():
    from . import blender

    blender.register()


def unregister():
    from . import blender

    blender.unregister()
