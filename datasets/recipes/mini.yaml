# The default recipe of `make dataset`: two small scenes, quick to build.
name: mini
description: Two small scenes (one train, one test) for a first run and for CI-sized checks.
seed: 20221023
splits: {train: 1, test: 1}
scene:
  rooms_min: 1
  rooms_max: 2
  area_min_m2: 20.0
  area_max_m2: 30.0
  area_mean_train_m2: 24.0
  area_mean_test_m2: 24.0
  textureless_wall_fraction: 0.7
  repetition: 0.6
  similar_rooms_probability: 0.5
  clutter: 0.4
  texture_spacing_m: 0.03  # coarser colour detail keeps the default build quick
map:
  resolution_m: 0.05
  min_traversable_m2: 5.0
scan:
  keyframe_translation_m: 0.5
  keyframe_rotation_deg: 60.0
  coverage_target: 0.6
render:
  width: 320
  height: 240
  focal_px: 240.0
  samples: 2
