"""The "Kinect Synth" tab of the 3D viewport sidebar."""

from __future__ import annotations

import textwrap

import bpy

from ..core.deps import scipy_problem
from . import live, pipeline
from .operators import BAKE_JOB, DB_JOB, SENSOR_BAKE


def _job_progress(layout, job, cancel_op):
    """A worker job's progress bar and its cancel button."""
    row = layout.row(align=True)
    if hasattr(row, "progress"):
        row.progress(factor=job.progress, type="BAR", text=job.message or job.name)
    else:  # pragma: no cover - Blender < 4.0
        row.label(text=f"{100 * job.progress:.0f}% {job.message}")
    row.operator(cancel_op, text="", icon="CANCEL")


def alert_lines(layout, text, width: int = 60):
    """A long message as red lines (a label does not wrap)."""
    col = layout.column(align=True)
    col.alert = True
    for i, line in enumerate(textwrap.wrap(text, width)):
        col.label(text=line, icon="ERROR" if i == 0 else "BLANK1")


class _Base:
    bl_space_type = "VIEW_3D"
    bl_region_type = "UI"
    bl_category = "Kinect Synth"

    def settings_layout(self, context):
        """The scene's settings and a property-split layout, as Blender's own panels draw them."""
        layout = self.layout
        layout.use_property_split = True
        layout.use_property_decorate = False
        return context.scene.kinect_synth, layout


class KSYNTH_PT_main(_Base, bpy.types.Panel):
    bl_label = "Kinect Synth"

    def draw(self, context):
        problem = scipy_problem()
        if problem is not None:  # the extension's scipy does not load: nothing below can run (core.deps)
            alert_lines(self.layout, problem)
        self.layout.operator("ksynth.add_rig", icon="ARMATURE_DATA")


class KSYNTH_PT_source(_Base, bpy.types.Panel):
    bl_label = "Source"
    bl_parent_id = "KSYNTH_PT_main"

    def draw(self, context):
        s, layout = self.settings_layout(context)
        layout.prop(s, "source_kind")
        if s.source_kind == "FILE":
            layout.prop(s, "source_path")
            if pipeline.is_mocap(s.source_path):
                layout.prop(s, "clip_mode")
                if s.clip_mode == "synth":
                    layout.prop(s, "noise_cm")
        layout.prop(s, "joint_set")
        layout.prop(s, "method")


class KSYNTH_PT_database(_Base, bpy.types.Panel):
    bl_label = "Database"
    bl_parent_id = "KSYNTH_PT_main"
    bl_options = {"DEFAULT_CLOSED"}

    def draw(self, context):
        s, layout = self.settings_layout(context)
        layout.prop(s, "db_sources")
        from .prefs import cache_path

        try:
            layout.label(text=f"Cache: {cache_path(context, create=False)}", icon="FILE_CACHE")
        except Exception:  # a draw must never fail
            pass
        if DB_JOB.running:
            _job_progress(layout, DB_JOB, "ksynth.cancel_database")
        else:
            row = layout.row(align=True)
            row.operator("ksynth.build_database", text="Build").rebuild = False
            row.operator("ksynth.build_database", text="Rebuild").rebuild = True
            if DB_JOB.error:
                layout.label(text=DB_JOB.error, icon="ERROR")
            elif DB_JOB.db is not None:
                layout.label(text=DB_JOB.db.summary(), icon="CHECKMARK")


class KSYNTH_PT_target(_Base, bpy.types.Panel):
    bl_label = "Target"
    bl_parent_id = "KSYNTH_PT_main"

    def draw(self, context):
        s, layout = self.settings_layout(context)
        layout.prop(s, "target")
        layout.prop(s, "bone_map")
        if s.bone_map == "FILE":
            layout.prop(s, "bone_map_file")
        layout.prop(s, "root_motion")
        layout.prop(s, "bake_onto")
        layout.prop(s, "world_space")


class KSYNTH_PT_live(_Base, bpy.types.Panel):
    bl_label = "Live"
    bl_parent_id = "KSYNTH_PT_main"

    def draw(self, context):
        s = context.scene.kinect_synth
        layout = self.layout
        session = live.current()
        running = session is not None and not session.finished
        row = layout.row(align=True)
        row.scale_y = 1.3
        if running:
            row.operator("ksynth.live_stop", icon="SNAP_FACE")
        else:
            row.operator("ksynth.live_start", icon="PLAY")
        sub = row.row(align=True)
        sub.enabled = not running  # read at Start: a take records all of it or none (the status line says which)
        sub.prop(s, "record", toggle=True, icon="REC")
        col = layout.column()
        col.enabled = not running  # read at Start too
        col.prop(s, "realtime")
        col.prop(s, "live_lag")
        target = s.target
        if target is None and context.active_object is not None and context.active_object.type == "ARMATURE":
            target = context.active_object
        if target is not None and not live.drives(target):  # Live does not use the Bone Map
            layout.label(text=live.LIVE_HINT, icon="INFO")
        text = session.status() if running else live.last_message() or "stopped"
        layout.label(text=text, icon="INFO")


class KSYNTH_PT_bake(_Base, bpy.types.Panel):
    bl_label = "Bake"
    bl_parent_id = "KSYNTH_PT_main"

    def draw(self, context):
        s, layout = self.settings_layout(context)
        layout.prop(s, "action_name")
        col = layout.column(align=True)
        col.prop(s, "frame_start")
        row = col.row(align=True, heading="End")
        row.prop(s, "use_frame_end", text="")
        sub = row.row(align=True)
        sub.active = s.use_frame_end  # greyed out while the whole take is baked (still editable, as Blender's own)
        sub.prop(s, "frame_end", text="")
        layout.prop(s, "match_scene_fps")
        row = layout.row(align=True)
        row.prop(s, "smooth")
        sub = row.row(align=True)
        sub.active = s.smooth
        sub.prop(s, "smooth_strength")
        layout.row().prop(s, "bake_quality", expand=True)
        layout.prop(s, "foot_lock")
        if BAKE_JOB.busy:  # synthesizing in the worker, or keying on the main thread
            _job_progress(layout, BAKE_JOB, "ksynth.cancel_bake")
        else:
            layout.operator("ksynth.bake", icon="ACTION")  # greyed out for a sensor (its poll says why)
            if s.source_kind == "SENSOR":
                layout.label(text=SENSOR_BAKE, icon="INFO")
            elif BAKE_JOB.error:
                layout.label(text=BAKE_JOB.error, icon="ERROR")


classes = (KSYNTH_PT_main, KSYNTH_PT_source, KSYNTH_PT_database, KSYNTH_PT_target, KSYNTH_PT_live, KSYNTH_PT_bake)
