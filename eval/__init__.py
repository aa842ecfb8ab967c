"""Baselines, evaluation protocol and reports (no bpy)."""
