"""The Blender layer: properties, operators, panels, the live consumer, keyframe baking.

The only package importing ``bpy``; it translates between Blender and the
engine in ``core`` (and the sources in ``sources``) and holds no engine logic.
"""

from __future__ import annotations

import bpy

from . import live, operators, panels, pipeline, prefs, props

classes = (
    *props.classes,
    *prefs.classes,
    *operators.classes,
    *panels.classes,
)


def register():
    for cls in classes:
        bpy.utils.register_class(cls)
    props.register_props()
    bpy.types.VIEW3D_MT_armature_add.append(operators.menu_add_rig)
    live.register()
    from ..core.deps import scipy_problem

    problem = scipy_problem()
    if problem is not None:  # enabled all the same: the panels show it, Bake and Start report it
        print(f"Kinect Synth: {problem}")


def unregister():
    live.unregister()  # ends a running take (keeping it) and removes the load_pre handler
    stuck = operators.shutdown()  # a database build or a bake must not go on in a disabled add-on
    if stuck:
        print(f"Kinect Synth: the {' and the '.join(stuck)} did not stop in time; it ends on its own")
    pipeline.forget_databases()
    bpy.types.VIEW3D_MT_armature_add.remove(operators.menu_add_rig)
    props.unregister_props()
    for cls in reversed(classes):
        bpy.utils.unregister_class(cls)
