"""A learned scene-coordinate regressor for the "No-movement (SCR)" baseline (docs/regressor.md).

* ``settings``: every configuration dataclass and its defaults;
* ``network``: the scene-agnostic encoder, the per-scene head, the robust loss, their files;
* ``coordinates``: frame -> encoder input, output cells -> pixels -> scene coordinates;
* ``encoder_training``: pretraining the shared encoder on the train scenes' basis streams;
* ``head_fitting``: fitting one scene's head on its posed RGB-D frames;
* ``localiser``: per-cell coordinates + depth -> preemptive RANSAC -> ranked ``Hypothesis`` list, and the
  per-scene head cache.
"""
