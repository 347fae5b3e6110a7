"""The replay buffer of a run: uniform or prioritized (TorchRL's tensordict buffers), in RAM or
memory-mapped on disk under the run directory."""

from __future__ import annotations

import shutil
from pathlib import Path

from omegaconf import DictConfig
from torchrl.data import (
    LazyMemmapStorage,
    LazyTensorStorage,
    TensorDictPrioritizedReplayBuffer,
    TensorDictReplayBuffer,
)

STORAGES = ("tensor", "memmap")


def make_replay_buffer(cfg: DictConfig, run_dir: Path) -> TensorDictReplayBuffer:
    """The buffer of ``cfg.replay_buffer`` (``size``, ``storage``, ``prioritized``, ``alpha``,
    ``beta``, ``prefetch``), sampling ``cfg.optim.batch_size`` transitions; its storage stays on
    the CPU, the loop moves each sample to the device.

    Raises:
        ValueError: for a ``replay_buffer.storage`` other than ``tensor`` or ``memmap``.
    """
    rb_cfg = cfg.replay_buffer
    size = int(rb_cfg.size)
    if rb_cfg.storage == "memmap":
        # the scratch files of an earlier start of this run (killed, or resumed: a checkpoint
        # holds its own copy of the buffer) are stale, and TorchRL refuses to map over them
        scratch = run_dir / "buffer"
        shutil.rmtree(scratch, ignore_errors=True)
        storage = LazyMemmapStorage(size, scratch_dir=str(scratch), device="cpu", existsok=True)
    elif rb_cfg.storage == "tensor":
        storage = LazyTensorStorage(size, device="cpu")
    else:
        raise ValueError(
            f"replay_buffer.storage={rb_cfg.storage} is unknown; valid choices: "
            f"{', '.join(STORAGES)}"
        )
    kwargs = dict(storage=storage, batch_size=cfg.optim.batch_size, prefetch=rb_cfg.prefetch)
    if rb_cfg.prioritized:
        return TensorDictPrioritizedReplayBuffer(
            alpha=rb_cfg.alpha, beta=rb_cfg.beta, priority_key="td_error", **kwargs
        )
    return TensorDictReplayBuffer(**kwargs)
