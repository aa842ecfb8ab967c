# Ablation of paper.yaml without the exploration reward R_e and the world-driven map M_wd: the paper's row
# "Ours (w/o R_e & M_wd)" (its ablations all drop R_e). The paper's scale (for a GPU machine): 256 x 256
# camera-driven map, 16384 world-driven points, 2 million steps over the 15 acl-synthetic training scenes, PPO
# as in the original (Adam 3e-4 with linear decay, gamma 0.99, GAE lambda 1, clip 0.1, 4 epochs). The cached
# mode replays the pose lattice; `env.mode: live` renders, localises and runs ICP every step (about 0.1 s per
# step per worker on a CPU core).
name: paper-no-re-no-wd
description: "Ablation of the paper-scale run: without the exploration reward R_e and the world-driven map M_wd."
scenes:
  - data/acl-synthetic/scenes/acl-synthetic-train-*
eval_scenes:
  - data/acl-synthetic/scenes/acl-synthetic-test-*
total_timesteps: 2000000
n_envs: 8
vec_env: subproc
seed: 0
device: auto
checkpoint_every: 50000
out_dir: runs
env:
  mode: cached
  max_steps: 100
  exploration_reward: 0.0
  start: mixed
  observation:
    map_size: 256
    n_points: 16384
    hit_radius_m: 0.05
    hit_frame_width: 160
    use_world_map: false
ppo:
  learning_rate: 0.0003
  lr_schedule: linear
  n_steps: 512                 # x 8 environments = 4096 steps per update
  batch_size: 256
  n_epochs: 4
  gamma: 0.99
  gae_lambda: 1.0
  clip_range: 0.1
  ent_coef: 0.01
