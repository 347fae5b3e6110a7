# Atari 2600 through ale-py (ROMs ship with it): env.name=Pong, Asteroids, Gopher, Seaquest,
# SpaceInvaders, Breakout, ... Standard preprocessing (gymnasium's AtariPreprocessing): frame
# skip 4 with max-pooling of the last two frames, up to 30 no-op starts, grayscale 84x84; then a
# 4-frame stack, end-of-life as terminal for the value target in training, rewards clipped to
# [-1, 1] (env.clip_rewards). Frames below count agent steps (4 emulator frames each).
kind: atari
actions: discrete
name: Pong
frame_skip: 4
sticky_actions: 0.0   # 0.25 for Machado et al. 2018's sticky actions
clip_rewards: true
reward_scale: 1.0
max_episode_steps: 27000
budget:
  cpu:
    total_frames: 20000
    init_random_frames: 2000
    buffer_size: 20000
    eps_decay_frames: 10000
    target_update_every: 500
    log_every: 1000
    eval_every: 10000
    checkpoint_every: 5000
  paper:
    total_frames: 5000000
    init_random_frames: 20000
    buffer_size: 1000000   # two 4x84x84 uint8 stacks each: about 56 GB, so on disk
    storage: memmap
    batch_size: 32   # Mnih et al. 2015 (and Dopamine, TorchRL's dqn/config_atari.yaml)
    eps_decay_frames: 250000
    target_update_every: 2000   # updates (8000 agent steps at one update per 4)
    log_every: 10000
    eval_every: 250000
    checkpoint_every: 250000
