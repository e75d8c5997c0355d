"""Sensor sources and skeleton recordings (no ``bpy``)."""
