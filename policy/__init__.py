"""Training side (no bpy): renderer, relocaliser, uncertainty maps, environment, PPO."""
