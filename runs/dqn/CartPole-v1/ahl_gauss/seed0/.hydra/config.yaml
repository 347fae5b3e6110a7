env:
  kind: gym
  name: CartPole-v1
  reward_scale: 1.0
  max_episode_steps: 500
  budget:
    cpu:
      total_frames: 3000
      init_random_frames: 1000
      buffer_size: 50000
      eps_decay_frames: 10000
      target_update_every: 250
      log_every: 500
      eval_every: 1000
      checkpoint_every: 5000
    paper:
      total_frames: 500000
      init_random_frames: 5000
      buffer_size: 100000
      eps_decay_frames: 50000
      target_update_every: 1000
      log_every: 5000
      eval_every: 25000
      checkpoint_every: 50000
loss:
  name: ahl_gauss
  support:
    _target_: torchrl_ahl.AdaptiveSupport
    v_min: -1.0
    v_max: 1.0
    num_bins: ${network.num_bins}
    sigma_ratio: 0.75
    lr: 0.01
    max_grad: 1.0
    track_centre: false
algo: dqn
preset: cpu
seed: 0
device: cpu
network:
  hidden:
  - 128
  - 128
  num_bins: 51
dqn:
  double_dqn: false
  eps_start: 1.0
  eps_end: 0.05
collector:
  frames_per_batch: 4
  num_workers: 1
optim:
  lr: 0.001
  adam_eps: 1.0e-08
  batch_size: 64
  gamma: 0.99
  updates_per_batch: 1
  max_grad_norm: 10.0
replay_buffer:
  storage: tensor
  prioritized: false
  alpha: 0.6
  beta: 0.4
  prefetch: null
logger:
  backend: csv
  project: torchrl_ahl
  eval_episodes: 5
  progress: true
checkpoint:
  save_buffer: true
  keep: 2
