# DQN recipe: base.yaml, then DQN's networks, exploration and optimizer. Schedules (epsilon
# decay, target updates, logging, evaluation, checkpoints) come from env.budget[preset].
defaults:
  - base
  - env: cartpole
  - loss: ahl_gauss
  - _self_

algo: dqn
network:
  hidden: [128, 128] # MLP torso for vector observations (MinAtar and Atari use their own nets)
dqn:
  double_dqn: false  # MSE and categorical losses; c51 (TorchRL's) always takes the online net's action
  eps_start: 1.0
  eps_end: 0.05
collector:
  frames_per_batch: 4
optim:
  lr: 2.5e-4
  batch_size: 64
  updates_per_batch: 1   # one update per 4 frames
  max_grad_norm: 10.0
logger:
  eval_episodes: 5
