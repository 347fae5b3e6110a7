# DQN recipe. Budgets (frames, buffer, schedules) come from env.budget[preset].
defaults:
  - env: cartpole
  - loss: ahl_gauss
  - _self_

algo: dqn
preset: cpu          # cpu: short budgets for 2 cores; paper: the paper's horizons (GPU/cluster)
seed: 0
tag: ""              # appended to the method's name in run directories and reports, e.g. _x100
device: cpu          # cpu, cuda, auto
compile:
  enabled: false     # torch.compile the update (a GPU speed-up; none seen on CPU)
  mode: null         # e.g. reduce-overhead
network:
  hidden: [128, 128] # MLP torso for vector observations (MinAtar and Atari use their own nets)
  num_bins: 51
dqn:
  double_dqn: false
  eps_start: 1.0
  eps_end: 0.05
collector:
  frames_per_batch: 4
  num_workers: 1     # >1: MultiSyncCollector with that many environment processes
optim:
  lr: 2.5e-4
  adam_eps: 1.0e-8
  batch_size: 64
  gamma: 0.99
  updates_per_batch: 1   # one update per 4 frames
  max_grad_norm: 10.0
replay_buffer:
  storage: tensor    # tensor (RAM) or memmap (disk, for Atari-size buffers)
  prioritized: false
  alpha: 0.6
  beta: 0.4
  prefetch: null
logger:
  backend: csv       # csv, tensorboard, wandb
  project: torchrl_ahl
  eval_episodes: 5
  progress: true
checkpoint:
  save_buffer: true  # false: a resumed run refills its buffer from the policy
  keep: 2

hydra:
  run:
    dir: runs/${algo}/${env.name}/${loss.name}${tag}/seed${seed}
  sweep:
    dir: multirun/${algo}
    subdir: ${env.name}/${loss.name}${tag}/seed${seed}
  job:
    chdir: false
