# CartPole-v1 for smoke and regression runs (returns up to 500).
kind: gym
actions: discrete
name: CartPole-v1
reward_scale: 1.0    # multiplies training rewards (reward-scale study); eval returns stay raw
max_episode_steps: 500
budget:
  cpu:
    total_frames: 40000
    init_random_frames: 1000
    buffer_size: 50000
    eps_decay_frames: 10000
    target_update_every: 250   # updates
    log_every: 1000
    eval_every: 5000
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
