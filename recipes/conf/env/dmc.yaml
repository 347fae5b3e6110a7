# DMControl through TorchRL's DMControlEnv: env.domain=finger env.task=spin, or fish / swim.
kind: dmc
actions: continuous
name: ${.domain}-${.task}
domain: finger
task: spin
reward_scale: 1.0
max_episode_steps: 1000
budget:
  cpu:
    total_frames: 100000
    init_random_frames: 5000
    buffer_size: 1000000
    log_every: 5000
    eval_every: 10000
    checkpoint_every: 10000
  paper:
    total_frames: 5000000
    init_random_frames: 25000
    buffer_size: 1000000
    log_every: 10000
    eval_every: 50000
    checkpoint_every: 100000
