# Gymnasium MuJoCo v5: env.name=HalfCheetah-v5, Hopper-v5, Walker2d-v5, Ant-v5, Humanoid-v5,
# HumanoidStandup-v5. Paper preset: 5M steps, 1M buffer, 25k random steps (the paper's horizon).
kind: gym
actions: continuous
name: HalfCheetah-v5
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
