"""The sidebar panels (kinect_synth_addon/blender/panels.py) drawn into a recording layout, with the bpy module.

The bpy module draws no UI, so each panel's ``draw`` is called with a stand-in
``layout`` that records what it was asked to show (labels, properties,
operators, and whether the row was greyed out).
"""


class Layout:
    """A UILayout stand-in: every row, column or split is another Layout; items are recorded on the root."""

    def __init__(self, root=None, enabled=True, parent=None):
        self._root = root or self
        self._parent = parent
        self.items = [] if root is None else None
        self.props_enabled = {} if root is None else None  # property name -> drawn enabled (not greyed out)
        self.props_active = {} if root is None else None  # property name -> drawn active (not greyed, editable)
        self.enabled = enabled
        self.active = True
        self.use_property_split = self.use_property_decorate = False
        self.scale_y = 1.0

    def _sub(self, *args, **kw):
        return Layout(self._root, self.enabled, parent=self)

    def _is_active(self):  # an inactive layout greys out everything in it, as Blender's does
        return self.active and (self._parent is None or self._parent._is_active())

    row = column = split = box = _sub

    def label(self, text="", icon="NONE", **kw):
        self._root.items.append(("label", text, icon))

    def prop(self, data, name, **kw):
        self._root.items.append(("prop", name, kw.get("text")))
        self._root.props_enabled[name] = self.enabled
        self._root.props_active[name] = self._is_active()

    def operator(self, idname, text=None, icon="NONE", **kw):
        self._root.items.append(("operator", idname, self.enabled))
        return type("OperatorProperties", (), {})()

    def progress(self, **kw):
        self._root.items.append(("progress", kw.get("text"), None))

    def labels(self):
        return [text for kind, text, _ in self.items if kind == "label"]

    def operators(self):
        return [idname for kind, idname, _ in self.items if kind == "operator"]


def draw(panel_cls, context):
    layout = Layout()
    panel = type("Panel", (), {"layout": layout, "settings_layout": panel_cls.settings_layout})()
    panel_cls.draw(panel, context)
    return layout


def test_bake_panel_offers_no_bake_for_the_depth_sensor(addon):
    from kinect_synth_addon.blender import panels

    bpy = addon
    s = bpy.context.scene.kinect_synth
    layout = draw(panels.KSYNTH_PT_bake, bpy.context)
    assert "ksynth.bake" in layout.operators()
    assert not any("Bake works on a file" in t for t in layout.labels())
    s.source_kind = "SENSOR"
    layout = draw(panels.KSYNTH_PT_bake, bpy.context)
    assert "Bake works on a file; record a live take with Start/Stop" in layout.labels()
    assert bpy.ops.ksynth.bake.poll() is False  # the button Blender draws is greyed, its tooltip the reason


def test_live_panel_says_live_drives_only_the_kinect_synth_rig(addon):
    from kinect_synth_addon.blender import panels
    from test_blender_retarget import build_armature
    from test_retarget import rigify_rig

    bpy = addon
    hint = "Live drives the Kinect Synth rig; bake onto your character with Bake"
    bpy.ops.ksynth.add_rig()
    assert hint not in draw(panels.KSYNTH_PT_live, bpy.context).labels()
    s = bpy.context.scene.kinect_synth
    s.target = build_armature(bpy, rigify_rig(), "Hero")
    assert hint in draw(panels.KSYNTH_PT_live, bpy.context).labels()


def test_database_panel_draw_makes_no_folder(addon, tmp_path, monkeypatch):
    """A panel is drawn on every redraw: naming the cache folder must not create it."""
    from kinect_synth_addon.blender import panels

    bpy = addon
    cache = tmp_path / "not_yet"
    monkeypatch.setenv("KINECT_SYNTH_CACHE", str(cache))
    layout = draw(panels.KSYNTH_PT_database, bpy.context)
    assert f"Cache: {cache}" in layout.labels()
    assert not cache.exists()


def test_settings_say_what_they_are(addon):
    """Every setting and every choice of every enum has a tooltip; the noise says its unit."""
    from kinect_synth_addon.blender import props

    for p in props.KSYNTH_PG_settings.bl_rna.properties:
        if p.identifier in ("rna_type", "name"):
            continue
        assert p.description, p.identifier
        if p.type == "ENUM":
            assert all(item.description for item in p.enum_items), p.identifier
    assert "cm" in props.KSYNTH_PG_settings.bl_rna.properties["noise_cm"].name
