# Pendulum-v1 for smoke and regression runs of SAC and TD3 (returns from about -1500 to -150).
kind: gym
actions: continuous
name: Pendulum-v1
reward_scale: 1.0
max_episode_steps: 200
budget:
  cpu:
    total_frames: 12000
    init_random_frames: 1000
    buffer_size: 100000
    log_every: 1000
    eval_every: 3000
    checkpoint_every: 3000
  paper:
    total_frames: 100000
    init_random_frames: 5000
    buffer_size: 1000000
    log_every: 5000
    eval_every: 10000
    checkpoint_every: 25000
