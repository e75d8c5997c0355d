"""Driving a modal operator's own code in the tests, as Blender would (bpy as a module has no event loop)."""


class ModalStandIn:
    """What Blender hands a modal operator's methods: reports, a timer, the job (calls the class's own code)."""

    def __init__(self, cls, bpy):
        self.cls, self.reports = cls, []
        self.job = getattr(cls, "job", None)
        self._timer = bpy.context.window_manager.event_timer_add(0.1, window=bpy.context.window)

    def report(self, level, msg):
        self.reports.append((set(level), msg))

    def __getattr__(self, name):  # the operator's own methods and class attributes, bound to this stand-in
        attr = getattr(self.cls, name)
        return attr.__get__(self) if callable(attr) and hasattr(attr, "__get__") else attr


def event(kind, value="PRESS"):
    """An event of ``kind`` ("TIMER", "ESC", "LEFTMOUSE", ...)."""
    return type("Event", (), {"type": kind, "value": value})()


class StatusContext:
    """The real context, with a status bar that remembers what it was told (None: cleared)."""

    def __init__(self, bpy):
        self._bpy = bpy
        self.status = []
        self.workspace = type("StatusBar", (), {"status_text_set": lambda _, text: self.status.append(text)})()

    def __getattr__(self, name):
        return getattr(self._bpy.context, name)
