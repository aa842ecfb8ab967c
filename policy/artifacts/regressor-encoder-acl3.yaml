provenance:
  trained_utc: '2026-12-25T13:59:54Z'
  git: {commit: 3390d9117e38dd031ecae3fa77c2e90042b127a7, dirty: true}
  scenes: [acl-synthetic-train-00, acl-synthetic-train-01, acl-synthetic-train-02]
  frames: 166
  steps: 6000
  steps_planned: 6000
  wall_s: 3131.0
  threads: 1
  final: {step: 6000, loss: 0.26995, median_error_m: 0.4251, within_10cm: 0.1085,
    tau_m: 0.1, lr: '0.0001', wall_s: 3131.0}
name: acl3
data: {dataset: data/acl-synthetic, split: train, max_scenes: 3}
encoder:
  input_mode: gray
  widths: [16, 32, 64, 128]
  res_blocks: 3
  neck: 256
  feature_dim: 512
  image_height: 240
head:
  hidden: [256, 256]
loss: {kind: soft-clamp, tau_start_m: 1.0, tau_end_m: 0.1}
augment: {scale_min: 0.8, scale_max: 1.25, brightness: 0.2, gamma: 0.3, noise_std: 0.02}
steps: 6000
batch_size: 8
crop_width: 192
crop_height: 144
lr: 0.001
lr_end: 0.0001
checkpoint_every: 100
threads: 1
seed: 0
