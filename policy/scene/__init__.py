"""What the training side knows of a scene's geometry: the scene model D_scene and the fast renderer.

``model``: the TSDF scene model fused from the basis stream (Open3D), and the
dataset's ``model`` stage; ``renderer``: RGB-D frames of any mesh at any pose
(Mitsuba 3), for observations, the uncertainty lattice and ICP references.
"""
