"""The scene uncertainty component (paper Sec. 3.3.1): where in the scene can the camera localise?

``world_driven``: U_wd, per scene point, from how the forest routes the pixels
that see it; ``stage``: the camera-driven U_cd over the pose lattice, the
test starts (``test_starts``) and the dataset's ``uncertainty`` stage.
"""
