"""Core of the toolkit: conventions, dataset format, recipes, command line (no bpy)."""
