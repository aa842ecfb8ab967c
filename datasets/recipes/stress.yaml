# Larger scenes with more rooms: the hard end of what the generator makes.
name: stress
description: Large multi-room scenes (60-100 m^2, 3-4 rooms) with heavy repetition.
seed: 77
splits: {train: 2, test: 4}
scene:
  rooms_min: 3
  rooms_max: 4
  area_min_m2: 60.0
  area_max_m2: 100.0
  area_mean_train_m2: 80.0
  area_mean_test_m2: 80.0
  textureless_wall_fraction: 0.85
  repetition: 0.9
  similar_rooms_probability: 0.8
  small_exit_probability: 0.3
  clutter: 0.7
map:
  resolution_m: 0.02
  min_traversable_m2: 20.0
render:
  width: 640
  height: 480
  focal_px: 480.0
