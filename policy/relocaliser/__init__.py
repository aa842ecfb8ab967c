"""The passive localization module (paper Sec. 3.2): a pretrained regression forest adapted on the fly to a scene.

``features`` (RGB-D pixel-difference features and keypoints), ``forest`` (the
scene-agnostic split functions and their training), ``leaves`` (the per-scene
leaf reservoirs and modes), ``ransac`` (Kabsch and preemptive RANSAC),
``relocaliser`` (the adapted relocaliser) and ``tool`` (``make relocalise`` and
the dataset's ``relocaliser`` stage).
"""
