# Ablation of cpu-small.yaml: everything the same except that the exploration reward R_e and the camera-driven
# map M_cd are off (the paper's row "Ours (w/o R_e & M_cd)" at this scale; compare with cpu-small-no-re for
# what the map alone buys).
name: cpu-small-no-re-no-cd
description: >-
  The cpu-small run without the exploration reward R_e and the camera-driven map M_cd (the paper's
  ablation "Ours (w/o R_e & M_cd)" at the cpu-small scale): the same scenes, network, PPO settings, seed
  and steps.
scenes:
  - data/acl-synthetic/scenes/acl-synthetic-train-*
  - data/mini/scenes/mini-train-*
eval_scenes:
  - data/mini/scenes/mini-test-*
  - data/acl-synthetic/scenes/acl-synthetic-test-*
skip_incomplete_scenes: true   # train on the scenes whose uncertainty stage has run
total_timesteps: 150000
n_envs: 4
vec_env: dummy                 # 2 cores: the update dominates; worker processes would only add copies
seed: 0
device: cpu
torch_threads: 1               # on a busy 2-core machine two OpenMP threads spin and slow everything
checkpoint_every: 10000
out_dir: runs
env:
  mode: cached
  max_steps: 100
  exploration_reward: 0.0       # the ablated part
  start: mixed
  hard_start_fraction: 0.5
  success_reward: 1.0
  false_stop_penalty: 1.0
  observation:
    map_size: 64
    n_points: 256
    hit_frame_width: 80
    motion_feedback: true        # the last action and whether a wall blocked it (not in the paper)
    use_camera_map: false          # the ablated map
network:
  cnn_channels: [8, 16, 32, 32, 64, 64]
ppo:
  learning_rate: 0.0005
  lr_schedule: linear
  n_steps: 256                 # x 4 environments = 1024 steps per update
  batch_size: 256
  n_epochs: 4
  gamma: 0.99
  gae_lambda: 0.95
  clip_range: 0.2
  ent_coef: 0.01
