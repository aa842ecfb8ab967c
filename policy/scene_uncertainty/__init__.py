"""The scene uncertainty component (paper Sec. 3.3.1): where in the scene can the camera localise?

``world_driven``: U_wd, per scene point, from how the forest routes the pixels
that see it; ``camera_driven``: U_cd over the pose lattice, its stop-rule
evidence and its agreement with U_wd; ``test_starts``: the test start poses;
``stage``: the dataset's ``uncertainty`` stage, with ``workers`` (its process
pool), ``reuse`` (its settings keys and cache files) and ``pictures`` (its
figures).
"""
