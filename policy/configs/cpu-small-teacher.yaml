# cpu-small (policy/configs/cpu-small.yaml: every setting below the header is the same) plus imitation of the
# privileged oracle teacher before PPO (policy.agent.imitation, docs/teacher.md): behaviour cloning on teacher
# episodes, DAgger on the student's own states, then PPO from those weights with a value-head warm-up. The
# teacher reads the true pose and the pose lattice during training only; the student sees its observation.
# cpu-small (PPO from scratch, the same reward) stays its own row, so the evaluation's table shows what the
# teacher adds. The imitation's environment steps (about 200 x 35 + 4 x 100 x up to 100) are not in total_timesteps:
# PPO gets the same 150k steps as cpu-small; teacher.csv counts the others.
name: cpu-small-teacher
description: >-
  cpu-small with imitation of the oracle teacher first (behaviour cloning, 4 DAgger iterations), then PPO on
  the training scenes that have their uncertainty stage (acl-synthetic train, mini train) in the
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
teacher:
  bc_episodes: 200             # teacher-driven episodes for behaviour cloning
  dagger_iterations: 4         # student rollouts labelled by the teacher, each followed by a refit on the aggregate
  episodes_per_iteration: 100
  epochs: 10                   # passes over the aggregated dataset per fit
  batch_size: 256
  learning_rate: 0.001
  label_smoothing: 0.05        # the cloned policy keeps a little probability elsewhere: PPO's samples still explore
  beta_start: 0.0              # DAgger rollouts are the student's own (their success is the student's)
  beta_decay: 0.5
  student_sampling: true       # the student samples its actions, as PPO's rollouts do
  value_warmup_steps: 10240    # PPO's first 10 rollouts train the value head only (the imitated actor frozen)
  search_key_m: 0.05
