"""Blender side: the only package (with blender_addon) that imports bpy."""
