# SAC recipe: base.yaml, then SAC's networks and optimizers (one Adam each for the actor, the
# critics and the temperature, as TorchRL's sota-implementations/sac). Schedules (logging,
# evaluation, checkpoints) come from env.budget[preset].
defaults:
  - base
  - env: pendulum
  - loss: ahl_gauss
  - _self_

algo: sac
network:
  hidden: [256, 256] # actor and critic MLPs
sac:
  alpha_init: 1.0
  # the policy's smallest standard deviation before the tanh (tensordict's NormalParamExtractor,
  # biased softplus): its default 1e-4, near the canonical SAC's log-std floor (Haarnoja et al.
  # 2018 clamp log std at -20, CleanRL at -5); TorchRL's sota-implementations/sac set 0.1
  scale_lb: 1.0e-4
  num_qvalue_nets: 2
collector:
  frames_per_batch: 50
optim:
  lr: 3.0e-4             # actor, critics and temperature
  batch_size: 256
  tau: 0.005
  updates_per_batch: 50  # one update per collected frame
  max_grad_norm: 0.0     # > 0: clip each optimizer's gradients to this norm
logger:
  eval_episodes: 3
