# The smallest useful scenes: one 12-14 m^2 room each, a coarse map. For
# tests and the scale-out benchmark (which override the scene count), and
# for trying the pipeline in a minute.
name: tiny
description: One-room 12-14 m^2 scenes with a coarse traversable map (tests, scale-out benchmark).
seed: 11
splits: {train: 2, test: 0}
scene:
  rooms_min: 1
  rooms_max: 1
  area_min_m2: 12.0
  area_max_m2: 14.0
  area_mean_train_m2: 13.0
  area_mean_test_m2: 13.0
  texture_spacing_m: 0.05
map:
  resolution_m: 0.05
  min_traversable_m2: 3.0
