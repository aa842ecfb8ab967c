# Pretraining of the shipped scene-coordinate encoder (policy/artifacts/regressor-encoder-acl3.pt):
# a shared encoder with one head per scene on the acl-synthetic train split's basis streams.
# Every key is a field of policy.regressor.settings.PretrainConfig; what is not set here is its default.
# The shipped encoder saw only the first 3 of the 15 train scenes (max_scenes: 3) on a 2-core CPU;
# `make regressor-encoder REGRESSOR_SCENES=0 REGRESSOR_NAME=acl15` retrains it on every built train scene.
name: acl3
data:
  dataset: data/acl-synthetic
  split: train
  max_scenes: 3
encoder:
  input_mode: gray
  widths: [16, 32, 64, 128]
  res_blocks: 3
  neck: 256
  feature_dim: 512
  image_height: 240
head:
  hidden: [256, 256]
loss:
  kind: soft-clamp
  tau_start_m: 1.0
  tau_end_m: 0.1
augment:
  scale_min: 0.8
  scale_max: 1.25
  brightness: 0.2
  gamma: 0.3
  noise_std: 0.02
steps: 6000
batch_size: 8
crop_width: 192
crop_height: 144
lr: 0.001
lr_end: 0.0001
checkpoint_every: 100
threads: 2
seed: 0
