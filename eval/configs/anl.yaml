# ANL (Chaplot et al. 2018) on our Markov belief: the run behind policy/artifacts/anl.zip (docs/anl.md).
# Every field of eval.anl_train.AnlTrainConfig, defaults written out.
name: anl
description: >-
  PPO on the Markov belief (eval.markov's filter, 20 cm x 24 headings) of acl-synthetic train-00..02 (the train
  scenes with their 'model' stage); uniform starts on the traversable map; reward = the belief of the true
  20 cm cell within +-45 deg of the true heading (Chaplot's reward at the paper's 20 cm / 90 deg state).
scenes:
  - data/acl-synthetic/scenes/acl-synthetic-train-00
  - data/acl-synthetic/scenes/acl-synthetic-train-01
  - data/acl-synthetic/scenes/acl-synthetic-train-02
total_timesteps: 120000
max_steps: 100                 # the protocol's step limit: the Markov rows always run to it
n_envs: 4
vec_env: dummy                 # 2 cores: in-process environments
seed: 0
device: cpu
torch_threads: 1
checkpoint_every: 10000
wall_clock_limit_s: 2400       # 40 minutes a segment on the shared 2-core machine; rerunning resumes
out_dir: runs
anl:
  markov:                      # eval.markov.MarkovConfig, Markov localisation's defaults (chosen on val)
    active: false
    cell_m: 0.2
    yaw_bins: 24
    scan_width: 32
    sigma_m: 0.15
    sigma_per_m: 0.05
    outlier: 0.2
    max_range_m: 8.0
    temperature: 0.25
    unknown: free-space
    bump_model: representative
    bump_samples: 24
    inconsistent_weight: 0.05
    samples: 6
    support: 0.0001
  observation:
    grid_cells: 48             # 9.6 m of 20 cm cells; larger scenes are pooled
    yaw_channels: 12           # 24 heading bins in pairs: 30 deg, one turn
    likelihood: true
    scan: true
  network:
    cnn_channels: [16, 32, 32]
    cnn_features: 128
    vector_features: 32
    net_arch: [64]
  reward: truth-cell
motion:                        # policy.agent.motion.MotionConfig, the evaluation environment's default
  forward_m: 0.2
  turn_deg: 30.0
  sigma_position_m: 0.05
  sigma_yaw_deg: 6.0
  clip_sigmas: 2.0
  collision_step_m: null
ppo:
  learning_rate: 0.0003
  lr_schedule: linear
  n_steps: 128                 # x 4 environments = 512 steps per update
  batch_size: 128
  n_epochs: 4
  gamma: 0.99
  gae_lambda: 0.95
  clip_range: 0.2
  ent_coef: 0.01
  vf_coef: 0.5
  max_grad_norm: 0.5
