# TD3 recipe. Budgets (frames, buffer, schedules) come from env.budget[preset].
defaults:
  - env: pendulum
  - loss: ahl_gauss
  - _self_

algo: td3
preset: cpu          # cpu: short budgets for 2 cores; paper: the paper's horizons (GPU/cluster)
seed: 0
tag: ""              # appended to the method's name in run directories and reports, e.g. _x100
device: cpu          # cpu, cuda, auto
compile:
  enabled: false     # torch.compile the update (a GPU speed-up; none seen on CPU)
  mode: null         # e.g. reduce-overhead
network:
  hidden: [256, 256] # actor and critic MLPs
  num_bins: 51
td3:
  policy_noise: 0.2
  noise_clip: 0.5
  exploration_noise: 0.1
  policy_delay: 2
  num_qvalue_nets: 2
collector:
  frames_per_batch: 50
  num_workers: 1     # >1: MultiSyncCollector with that many environment processes
optim:
  lr: 3.0e-4
  adam_eps: 1.0e-8
  batch_size: 256
  gamma: 0.99
  tau: 0.005
  updates_per_batch: 50  # one update per collected frame
  max_grad_norm: 0.0
replay_buffer:
  storage: tensor    # tensor (RAM) or memmap (disk, for Atari-size buffers)
  prioritized: false
  alpha: 0.6
  beta: 0.4
  prefetch: null
logger:
  backend: csv       # csv, tensorboard, wandb
  project: torchrl_ahl
  eval_episodes: 3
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
