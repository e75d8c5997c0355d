"""Kinect Synth's pure engine: numpy/scipy only, never ``bpy``."""
