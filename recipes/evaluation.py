"""Evaluation and throughput: deterministic evaluation episodes, the returns of the episodes a
collected batch finished, and frames and updates per second."""

from __future__ import annotations

import time
from collections.abc import Callable

import numpy as np
import torch
from tensordict import TensorDictBase
from torchrl.envs import EnvBase, ExplorationType, set_exploration_type


def evaluate(env: EnvBase, policy: Callable, episodes: int, max_steps: int) -> float:
    """Mean undiscounted return of ``episodes`` deterministic episodes."""
    returns = []
    with torch.no_grad(), set_exploration_type(ExplorationType.DETERMINISTIC):
        for _ in range(episodes):
            # the policy may live on the GPU, the environment on the CPU: each step's data
            # goes to the policy's device and back
            rollout = env.rollout(
                max_steps, policy, break_when_any_done=True, auto_cast_to_device=True
            )
            returns.append(rollout["next", "episode_reward"][-1].sum().item())
    return float(np.mean(returns))


def episode_returns(batch: TensorDictBase) -> list[float]:
    """Returns of the episodes that ended in a collected batch."""
    done = batch["next", "done"]
    if not done.any():
        return []
    return batch["next", "episode_reward"][done].flatten().tolist()


class Throughput:
    """Frames and updates per second since the last call."""

    def __init__(self) -> None:
        self.time, self.frames, self.updates = time.perf_counter(), 0, 0

    def __call__(self, frames: int, updates: int) -> dict[str, float]:
        now = time.perf_counter()
        dt = max(now - self.time, 1e-9)
        out = {
            "time/fps": (frames - self.frames) / dt,
            "time/updates_per_second": (updates - self.updates) / dt,
        }
        self.time, self.frames, self.updates = now, frames, updates
        return out
