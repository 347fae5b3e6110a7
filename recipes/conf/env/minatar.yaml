# MinAtar (Young & Tian 2019): Asterix, Breakout, Freeway, Seaquest, SpaceInvaders on a
# 10x10xC grid, the CPU-scale stand-in for Atari. env.name=<Game>. Paper preset: the MinAtar
# paper's DQN (Young & Tian 2019, examples/dqn.py: 5M frames, 100k buffer, one update of 32
# transitions per frame, target every 1000 updates = 1000 frames, epsilon from 1 over 100k
# frames; the paper ends at 0.1, the recipe at dqn.eps_end=0.05 unless told dqn.eps_end=0.1;
# the paper's optimizer is RMSProp, the recipe's Adam at the same learning rate; the paper
# anneals epsilon after its 5k replay-start frames, the recipe from frame 0, so it reaches its
# end value at 100k frames, not 105k).
kind: minatar
actions: discrete
name: Breakout
reward_scale: 1.0
max_episode_steps: 10000
budget:
  cpu:
    total_frames: 250000
    init_random_frames: 5000
    buffer_size: 100000
    eps_decay_frames: 50000
    target_update_every: 250
    log_every: 5000
    eval_every: 25000
    checkpoint_every: 25000
  paper:
    total_frames: 5000000
    init_random_frames: 5000
    buffer_size: 100000
    batch_size: 32
    updates_per_batch: 4   # one per frame (collector.frames_per_batch=4)
    eps_decay_frames: 100000
    target_update_every: 1000
    log_every: 10000
    eval_every: 100000
    checkpoint_every: 250000
