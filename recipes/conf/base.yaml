# What the DQN, SAC and TD3 recipes share (each of dqn.yaml, sac.yaml, td3.yaml lists it first in
# its defaults, then sets its own values). Sizes and schedules default to the environment's
# budget for the preset (env.budget.<preset>); the sizes users change most have TorchRL's names:
#   collector.total_frames=50000 collector.init_random_frames=1000 replay_buffer.size=100000
preset: cpu          # cpu: short budgets for 2 cores; paper: the paper's horizons (GPU/cluster)
seed: 0
tag: ""              # appended to the method's name in run directories and reports, e.g. _x100
device: cpu          # cpu, cuda, auto
compile:
  enabled: false     # torch.compile the update (a GPU speed-up; see README, Recipe throughput)
  mode: null         # null: default on CPU and with cudagraphs, reduce-overhead on CUDA
  cudagraphs: false  # capture the update as a CUDA graph (tensordict's CudaGraphModule); device=cuda
  warmup: 5          # calls before the CUDA graph is captured (compiling needs a few)
network:
  num_bins: 51
collector:
  total_frames: ${env.budget.${preset}.total_frames}
  init_random_frames: ${env.budget.${preset}.init_random_frames}  # uniform random actions first
  num_workers: 1     # >1: MultiSyncCollector with that many environment processes
  num_envs: 1        # >1: each collector steps a batch of that many environments
  env_batching: parallel  # num_envs > 1: parallel (ParallelEnv, a process each) or serial (SerialEnv)
  # collector.frames_per_batch counts the frames of all environments and workers together and
  # must be a multiple of num_envs x num_workers; the update-to-data ratio stays
  # optim.updates_per_batch / collector.frames_per_batch whatever the number of environments
optim:
  adam_eps: 1.0e-8
  gamma: 0.99
replay_buffer:
  size: ${env.budget.${preset}.buffer_size}
  # tensor (RAM) or memmap (disk, for Atari-size buffers; Atari's paper budget sets it)
  storage: ${oc.select:env.budget.${preset}.storage,tensor}
  prioritized: false
  alpha: 0.6   # priority = td_error ** alpha: td_error is |delta| in SAC, delta^2 in DQN and TD3
  beta: 0.4
  prefetch: null
logger:
  backend: csv       # csv, tensorboard, wandb
  project: torchrl_ahl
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
