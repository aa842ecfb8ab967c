# The paper's ACL-synthetic statistics: 15 train + 20 test indoor scenes (plus 5 validation scenes of our own,
# drawn like test scenes, for every choice tuned on data),
# 25-75 m^2 (train mean ~38 m^2, test mean ~43 m^2), textureless walls,
# repetitive objects and similar rooms.
name: acl-synthetic
description: Procedural counterpart of the paper's ACL-synthetic set (15 train / 20 test; 5 val of ours).
seed: 5136
splits: {train: 15, val: 5, test: 20}
scene:
  rooms_min: 1
  rooms_max: 4
  area_min_m2: 25.0
  area_max_m2: 75.0
  area_mean_train_m2: 37.89  # the paper's table: train mean, test mean
  area_mean_test_m2: 43.17
  textureless_wall_fraction: 0.7
  repetition: 0.6
  similar_rooms_probability: 0.4
  small_exit_probability: 0.15
  clutter: 0.5
map:
  resolution_m: 0.02
scan:
  keyframe_translation_m: 0.5
  keyframe_rotation_deg: 60.0
  coverage_target: 0.6
  # Frame budget: the paper's scans hold 58.0 keyframes per train and 54.45 per test scene (supplement,
  # Table 6) whatever the scene's size (benchmarks/results/scan_coverage.json).
  min_keyframes: 48
  max_keyframes: 62
render:
  width: 640
  height: 480
  focal_px: 480.0
  samples: 2
