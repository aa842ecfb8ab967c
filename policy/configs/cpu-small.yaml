# The shipped checkpoint's run (policy/artifacts/policy-cpu-small.zip): PPO in the cached (pose-lattice)
# mode; 150k steps at ~35 steps/s took 71 minutes on a 2-core machine with a second run (an ablation) beside it.
#
# Smaller than the paper on purpose, and only here (paper.yaml is the paper's scale):
# - 64 x 64 map (the smallest the six 2x2 poolings allow) and 256 world-driven points;
# - the supplement's layer structure at a quarter of its CNN width (8-16-32-32-64-64): the full width
#   costs ~43 ms per sample per update pass on this machine, this one ~6 ms, so ~7x more samples fit;
# - a terminal reward for a truly correct stop and a penalty for a false one (not in the paper, whose
#   reward only counts steps and so pays as well for stopping on an ICP false positive);
# - a larger PPO step (clip 0.2, lr 5e-4) and GAE lambda 0.95 for the few samples there are.
# - the last action and whether a wall blocked it in the observation (motion_feedback, not in the paper):
#   the checkpoint trained before it, acting on its most likely action, kept stepping into walls (it could
#   not see that the step had failed); with it, that policy's accuracy rose from 38 % to 56 % on test-00..11
#   (artifacts README).
name: cpu-small
description: >-
  PPO on the training scenes that have their uncertainty stage (acl-synthetic train, mini train) in the
  cached mode; 64 x 64 map, 256 points, quarter-width CNN; held out: mini-test and acl-synthetic test.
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
  start: mixed
  hard_start_fraction: 0.5
  success_reward: 1.0
  false_stop_penalty: 1.0
  observation:
    map_size: 64
    n_points: 256
    hit_frame_width: 80
    motion_feedback: true        # the last action and whether a wall blocked it (not in the paper)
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
