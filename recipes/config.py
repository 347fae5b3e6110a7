"""Which losses and environments each recipe accepts, checked before any environment starts,
and the run-wide settings (device, seeds) every recipe applies first."""

from __future__ import annotations

import math
import random

import numpy as np
import torch
from omegaconf import DictConfig

from recipes.compiling import check_compile

# The valid ``loss=`` choices of each recipe: one ``recipes/conf/loss/<name>.yaml`` per name.
# A new loss group is added to the tuple of the recipes it works with.
ANY_CRITIC_LOSSES = (
    "mse",
    "hl_gauss",
    "ahl_gauss",
    "two_sided",
    "dysel",
    "two_hot",
    "target_scaled",
    "reward_range",
    "reward_norm",
    "running_stats",
    "simba_v2",
    "brc",
)
LOSSES: dict[str, tuple[str, ...]] = {
    "dqn": (*ANY_CRITIC_LOSSES, "c51"),  # C51's atoms need one distribution per discrete action
    "sac": ANY_CRITIC_LOSSES,
    "td3": ANY_CRITIC_LOSSES,
}
ACTIONS = {"dqn": "discrete", "sac": "continuous", "td3": "continuous"}
ENVS = {"discrete": "cartpole, minatar, atari", "continuous": "pendulum, mujoco, dmc"}
PRESETS = ("cpu", "paper")
ENV_BATCHING = ("parallel", "serial")


def check_config(cfg: DictConfig, algo: str) -> None:
    """Reject a combination that makes no sense before any environment starts.

    Raises:
        ValueError: naming the offending argument (``algo``, ``loss``, ``env``, ``preset``, the
            collector's and the schedules' settings) and its accepted values.
    """
    if algo not in LOSSES:
        raise ValueError(f"algo={algo} is unknown; valid choices: {', '.join(LOSSES)}")
    loss = cfg.loss.name
    if loss not in LOSSES[algo]:
        raise ValueError(
            f"loss={loss} is not available in the {algo} recipe; valid choices: "
            f"{', '.join(LOSSES[algo])}"
        )
    actions = cfg.env.actions
    if actions != ACTIONS[algo]:
        raise ValueError(
            f"env {cfg.env.name} has {actions} actions; the {algo} recipe needs "
            f"{ACTIONS[algo]} actions: env={ENVS[ACTIONS[algo]]}"
        )
    if cfg.preset not in PRESETS:
        raise ValueError(f"preset={cfg.preset} is unknown; valid choices: {', '.join(PRESETS)}")
    check_collector(cfg)
    check_schedules(cfg, algo)
    check_compile(cfg, check_device(cfg.device))


#: the choices of the settings built after the environments (checked before them)
STORAGES = ("tensor", "memmap")
BACKENDS = ("csv", "tensorboard", "wandb")


def check_schedules(cfg: DictConfig, algo: str) -> None:
    """The schedules, counts and choices read once training runs, checked before it starts: a
    period of 0 divides by zero hours into a run, a negative one turns checkpoints off, no
    evaluation episode logs NaN returns, ``checkpoint.keep < 1`` keeps every checkpoint (0) or
    deletes the one just written (< 0).

    Raises:
        ValueError: naming the setting, its value and what it accepts.
    """
    b = budget(cfg)
    at_least_one = {
        f"env.budget.{cfg.preset}.{key}": b.get(key)
        for key in ("log_every", "eval_every", "checkpoint_every")
    }
    if algo == "dqn":
        for key in ("eps_decay_frames", "target_update_every"):
            at_least_one[f"env.budget.{cfg.preset}.{key}"] = b.get(key)
    if algo == "td3":
        at_least_one["td3.policy_delay"] = cfg.td3.policy_delay
    at_least_one["logger.eval_episodes"] = cfg.logger.eval_episodes
    at_least_one["checkpoint.keep"] = cfg.checkpoint.keep
    at_least_one["collector.total_frames"] = cfg.collector.total_frames
    for key, value in at_least_one.items():
        if value is None:
            continue
        if isinstance(value, bool) or not isinstance(value, int) or value < 1:
            raise ValueError(f"{key}={value} must be an integer >= 1")
    if algo == "td3":  # clamp(clip, -clip) with a negative clip shifts every target action
        for key in ("policy_noise", "noise_clip", "exploration_noise"):
            value = cfg.td3[key]
            if not _is_number(value) or value < 0:
                raise ValueError(f"td3.{key}={value} must be a number >= 0")
    if algo == "sac":
        value = cfg.sac.alpha_init
        if not _is_number(value) or not value > 0:
            raise ValueError(f"sac.alpha_init={value} must be a number > 0")
        value = cfg.sac.scale_lb
        if not _is_number(value) or not 0 < value < math.inf:
            raise ValueError(
                f"sac.scale_lb={value} must be a finite number > 0 (the policy's smallest "
                "standard deviation before the tanh; the default is 1e-4, TorchRL's sota SAC's 0.1)"
            )
    if cfg.loss.get("reward_scaling") is not None and cfg.loss.support.get("symlog", False):
        raise ValueError(
            f"loss.support.symlog=true does not go with loss={cfg.loss.name}: its reward scaling "
            "keeps returns within loss.support.v_max in raw units, which a symlog support reads "
            "in symlog units (v_max=5 would span +-147); use symlog with loss=two_hot or a "
            "learned support"
        )
    if cfg.loss.name == "c51":
        atoms, low, high = cfg.loss.num_atoms, cfg.loss.v_min, cfg.loss.v_max
        if isinstance(atoms, bool) or not isinstance(atoms, int) or atoms < 2:
            raise ValueError(f"loss.num_atoms={atoms} must be an integer >= 2")
        if not low < high:
            raise ValueError(f"loss.v_min={low} must be below loss.v_max={high} (C51's atoms)")
    if algo == "dqn":
        eps = cfg.dqn.get("eval_eps", 0.0)
        if not _is_number(eps) or not 0.0 <= eps < 1.0:
            raise ValueError(f"dqn.eval_eps={eps} must be a number in [0, 1)")
    total, frames = int(cfg.collector.total_frames), int(cfg.collector.frames_per_batch)
    if total % frames:
        below, above = total // frames * frames, -(-total // frames) * frames
        raise ValueError(
            f"collector.total_frames={total} is not a multiple of collector.frames_per_batch="
            f"{frames}: TorchRL's collector would run to {above} frames, so that runs with "
            f"different batch sizes end at different frames; set collector.total_frames="
            f"{below or above}" + (f" or {above}" if below else "")
        )
    for key, value, choices in (
        ("replay_buffer.storage", cfg.replay_buffer.storage, STORAGES),
        ("logger.backend", cfg.logger.backend, BACKENDS),
    ):
        if value not in choices:
            raise ValueError(f"{key}={value} is unknown; valid choices: {', '.join(choices)}")


def check_collector(cfg: DictConfig) -> None:
    """Every collected batch must hold the same number of frames from every environment, so that
    ``optim.updates_per_batch`` updates per ``collector.frames_per_batch`` frames is the same
    update-to-data ratio whatever ``collector.num_envs`` and ``collector.num_workers``.

    Raises:
        ValueError: naming ``collector.num_envs``, ``collector.num_workers``,
            ``collector.env_batching`` or ``collector.frames_per_batch`` and the accepted values.
    """
    c = cfg.collector
    # whole numbers only: int() truncated optim.updates_per_batch=0.5 to 0 (a run that never
    # updates) and 1.5 to 1
    for key, value, minimum in (
        ("collector.num_envs", c.get("num_envs", 1), 1),
        ("collector.num_workers", c.num_workers, 1),
        ("collector.frames_per_batch", c.frames_per_batch, 1),
        ("collector.init_random_frames", c.init_random_frames, 0),
        ("optim.updates_per_batch", cfg.optim.updates_per_batch, 0),
        ("optim.batch_size", cfg.optim.batch_size, 1),
        ("replay_buffer.size", cfg.replay_buffer.size, 1),
    ):
        _check_integer(key, value, minimum)
    envs, workers = int(c.get("num_envs", 1)), int(c.num_workers)
    batching = c.get("env_batching", "parallel")
    if batching not in ENV_BATCHING:
        raise ValueError(
            f"collector.env_batching={batching} is unknown; valid choices: "
            f"{', '.join(ENV_BATCHING)}"
        )
    frames = int(c.frames_per_batch)
    if frames < 1 or frames % (envs * workers):
        raise ValueError(
            f"collector.frames_per_batch={frames} must be a positive multiple of "
            f"collector.num_envs x collector.num_workers = {envs} x {workers} = {envs * workers}, "
            f"so that every environment adds the same number of frames to each batch; e.g. "
            f"collector.frames_per_batch={envs * workers * max(1, -(-frames // (envs * workers)))}"
        )
    size, batch = int(cfg.replay_buffer.size), int(cfg.optim.batch_size)
    if size < batch:
        raise ValueError(
            f"replay_buffer.size={size} is smaller than optim.batch_size={batch}: the buffer "
            f"never holds a batch and the run would never update; set replay_buffer.size>={batch}"
        )


def _is_number(value: object) -> bool:
    """An int or a float from the config (a YAML ``true`` is a bool, not the number 1)."""
    return isinstance(value, (int, float)) and not isinstance(value, bool)


def _check_integer(key: str, value: object, minimum: int) -> None:
    if isinstance(value, bool) or not isinstance(value, int) or value < minimum:
        accepted = "a positive integer" if minimum == 1 else f"an integer >= {minimum}"
        raise ValueError(f"{key}={value} must be {accepted}")


DEVICES = "auto, cpu, cuda, cuda:<index>"


def check_device(name: str) -> torch.device:
    """The device ``device=name`` names, refused (naming ``device`` and the accepted values)
    before any work when it is not a device or not present: ``device=cuda`` on a machine
    without CUDA used to fail only after the run's files were written and its environments
    built.

    Raises:
        ValueError: for a name torch does not parse, a device type other than CPU and CUDA, or
            a CUDA device this machine does not have.
    """
    try:
        device = resolve_device(str(name))
    except RuntimeError:
        raise ValueError(f"device={name} is not a device; valid choices: {DEVICES}") from None
    if device.type not in ("cpu", "cuda"):
        raise ValueError(f"device={name} is not supported; valid choices: {DEVICES}")
    if device.type == "cuda":
        count = torch.cuda.device_count() if torch.cuda.is_available() else 0
        if count == 0:
            raise ValueError(
                f"device={name} needs CUDA, which this machine does not have: use device=cpu "
                "or device=auto (CUDA where there is one)"
            )
        if device.index is not None and device.index >= count:
            raise ValueError(
                f"device={name}: this machine has {count} CUDA device(s), cuda:0 to "
                f"cuda:{count - 1}"
            )
    return device


def budget(cfg: DictConfig) -> DictConfig:
    """The preset's schedules of the environment (``env.budget.cpu`` or ``env.budget.paper``).

    The sizes users override most (``collector.total_frames``,
    ``collector.init_random_frames``, ``replay_buffer.size``) are read from their own sections,
    which default to this budget's values.
    """
    return cfg.env.budget[cfg.preset]


def resolve_device(name: str) -> torch.device:
    """``cpu``, ``cuda``, ``cuda:1``, ... or ``auto`` (CUDA when available)."""
    if name == "auto":
        return torch.device("cuda" if torch.cuda.is_available() else "cpu")
    return torch.device(name)


def seed_everything(seed: int) -> None:
    """Seed Python's, NumPy's and torch's generators."""
    random.seed(seed)
    np.random.seed(seed)
    torch.manual_seed(seed)
