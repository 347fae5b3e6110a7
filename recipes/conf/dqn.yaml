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
  eval_eps: 0.0      # evaluation's epsilon-greedy: 0 greedy; 0.05 (Mnih et al. 2015), 0.001 (Dopamine)
collector:
  frames_per_batch: 4
optim:
  lr: 2.5e-4
  # an environment's budget may set its own (the MinAtar paper's DQN: 32, one per frame)
  batch_size: ${oc.select:env.budget.${preset}.batch_size,64}
  updates_per_batch: ${oc.select:env.budget.${preset}.updates_per_batch,1}  # per 4 frames
  max_grad_norm: 10.0
logger:
  eval_episodes: 5
