"""What the DQN, SAC and TD3 recipes share: environments, networks, supports, replay buffers,
loggers, checkpoints, evaluation and the training-loop bookkeeping.

The shape follows TorchRL's ``sota-implementations`` (``make_*`` functions fed by a Hydra
config). Everything here composes TorchRL, gymnasium and ``torchrl_ahl``; a custom pipeline
needs none of it to use the losses.
"""

from __future__ import annotations

import json
import math
import os
import random
import shutil
import signal
import time
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import torch
from hydra.core.hydra_config import HydraConfig
from hydra.utils import instantiate
from omegaconf import DictConfig, OmegaConf
from tensordict import TensorDictBase
from torch import nn
from torchrl.collectors import Collector, MultiSyncCollector
from torchrl.data import (
    LazyMemmapStorage,
    LazyTensorStorage,
    TensorDictPrioritizedReplayBuffer,
    TensorDictReplayBuffer,
)
from torchrl.envs import (
    CatFrames,
    CatTensors,
    Compose,
    DMControlEnv,
    DoubleToFloat,
    DTypeCastTransform,
    EndOfLifeTransform,
    EnvBase,
    ExplorationType,
    GymEnv,
    GymWrapper,
    InitTracker,
    PermuteTransform,
    RewardClipping,
    RewardScaling,
    RewardSum,
    StepCounter,
    TransformedEnv,
    UnsqueezeTransform,
    set_exploration_type,
)
from torchrl.modules import MLP, ConvNet
from torchrl.record.loggers import Logger, get_logger
from tqdm import tqdm

from torchrl_ahl import DIAGNOSTIC_KEYS, TARGET_KEYS, Support

# -- configuration checks ---------------------------------------------------------------------

_CONTINUOUS_LOSSES = ("mse", "hl_gauss", "ahl_gauss", "two_hot", "target_scaled",
                      "reward_range", "reward_norm", "running_stats")
LOSSES = {"dqn": (*_CONTINUOUS_LOSSES, "c51"), "sac": _CONTINUOUS_LOSSES,
          "td3": _CONTINUOUS_LOSSES}
ACTIONS = {"dqn": "discrete", "sac": "continuous", "td3": "continuous"}
ENVS = {"discrete": "cartpole, minatar, atari", "continuous": "pendulum, mujoco, dmc"}
PRESETS = ("cpu", "paper")


def check_config(cfg: DictConfig, algo: str) -> None:
    """Reject a combination that makes no sense before any environment starts."""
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


def budget(cfg: DictConfig) -> DictConfig:
    """The preset's budget of the environment (``env.budget.cpu`` or ``env.budget.paper``)."""
    return cfg.env.budget[cfg.preset]


def resolve_device(name: str) -> torch.device:
    if name == "auto":
        return torch.device("cuda" if torch.cuda.is_available() else "cpu")
    return torch.device(name)


def seed_everything(seed: int) -> None:
    random.seed(seed)
    np.random.seed(seed)
    torch.manual_seed(seed)


# -- environments -----------------------------------------------------------------------------


def _atari_base(cfg_env: DictConfig, train: bool) -> EnvBase:
    import ale_py
    import gymnasium as gym
    from gymnasium.wrappers import AtariPreprocessing

    gym.register_envs(ale_py)
    # ALE does no frame skipping itself; AtariPreprocessing skips 4 frames and max-pools the last
    # two, takes up to 30 no-op starts, converts to 84x84 grayscale (Machado et al. 2018)
    env = gym.make(
        f"ALE/{cfg_env.name}-v5",
        frameskip=1,
        repeat_action_probability=cfg_env.sticky_actions,
        full_action_space=False,
    )
    env = AtariPreprocessing(
        env,
        noop_max=30,
        frame_skip=cfg_env.frame_skip,
        screen_size=84,
        grayscale_obs=True,
        scale_obs=False,
    )
    return GymWrapper(env, categorical_action_encoding=False)


def make_env(cfg: DictConfig, *, train: bool, device: torch.device | str = "cpu") -> EnvBase:
    """The environment of ``cfg.env`` with its preprocessing.

    Kinds: ``gym`` (CartPole, Pendulum, Gymnasium MuJoCo v5), ``atari`` (ALE through ale-py),
    ``minatar`` (MinAtar through its gymnasium registration), ``dmc`` (DMControl). Training
    environments get the reward transforms (``env.reward_scale``; clipping and end-of-life for
    Atari); evaluation environments report raw episode returns.
    """
    e = cfg.env
    transforms: list = []
    if e.kind == "gym":
        base = GymEnv(e.name, device=device)
        transforms += [DoubleToFloat()]
    elif e.kind == "dmc":
        base = DMControlEnv(e.domain, e.task, device=device)
        keys = [k for k in base.observation_spec.keys() if k != "observation"]
        transforms += [CatTensors(in_keys=keys, out_key="observation"), DoubleToFloat()]
    elif e.kind == "minatar":
        import gymnasium as gym
        from minatar import gym as minatar_gym

        if f"MinAtar/{e.name}-v1" not in gym.registry:
            minatar_gym.register_envs()
        base = GymWrapper(
            gym.make(f"MinAtar/{e.name}-v1"), categorical_action_encoding=False, device=device
        )
        transforms += [
            DTypeCastTransform(torch.bool, torch.float32, in_keys=["observation"]),
            PermuteTransform((-1, -3, -2), in_keys=["observation"]),  # HWC -> CHW
        ]
    elif e.kind == "atari":
        base = _atari_base(e, train)
        # frames stay uint8 (a quarter of the replay memory); the network scales them
        transforms += [
            UnsqueezeTransform(-3, in_keys=["observation"]),
            CatFrames(N=4, dim=-3, in_keys=["observation"]),
        ]
        if train:
            transforms.append(EndOfLifeTransform())
            if e.clip_rewards:
                transforms.append(RewardClipping(-1.0, 1.0))
    else:
        raise ValueError(f"env.kind={e.kind} is unknown; valid: gym, dmc, minatar, atari")
    transforms += [InitTracker(), StepCounter(max_steps=e.get("max_episode_steps"))]
    if train and e.reward_scale != 1.0:
        transforms.append(RewardScaling(loc=0.0, scale=float(e.reward_scale)))
    transforms.append(RewardSum())
    return TransformedEnv(base, Compose(*transforms))


# -- networks ---------------------------------------------------------------------------------


class ScaleFrames(nn.Module):
    """uint8 frames to floats in [0, 1]."""

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return x.float() / 255.0


def nature_cnn(out_features: int) -> nn.Module:
    """Mnih et al. 2015: three convolutions (32x8x8/4, 64x4x4/2, 64x3x3/1) and 512 units."""
    return nn.Sequential(
        ScaleFrames(),
        ConvNet(
            in_features=4,
            num_cells=[32, 64, 64],
            kernel_sizes=[8, 4, 3],
            strides=[4, 2, 1],
            activation_class=nn.ReLU,
        ),
        MLP(in_features=3136, out_features=out_features, num_cells=[512], activation_class=nn.ReLU),
    )


def minatar_net(in_channels: int, out_features: int) -> nn.Module:
    """Young & Tian 2019: one 3x3 convolution with 16 filters, then 128 hidden units."""
    return nn.Sequential(
        nn.Conv2d(in_channels, 16, kernel_size=3, stride=1),
        nn.ReLU(),
        nn.Flatten(-3, -1),
        nn.Linear(16 * 8 * 8, 128),
        nn.ReLU(),
        nn.Linear(128, out_features),
    )


def q_network(cfg: DictConfig, env: EnvBase, out_features: int) -> nn.Module:
    """The DQN torso and head for the environment kind."""
    kind = cfg.env.kind
    if kind == "atari":
        return nature_cnn(out_features)
    if kind == "minatar":
        channels = env.observation_spec["observation"].shape[-3]
        return minatar_net(channels, out_features)
    obs = env.observation_spec["observation"].shape[-1]
    return MLP(
        in_features=obs,
        out_features=out_features,
        num_cells=list(cfg.network.hidden),
        activation_class=nn.ReLU,
    )


# -- supports ---------------------------------------------------------------------------------


def make_support(cfg: DictConfig) -> Support | None:
    """The support of ``cfg.loss`` (``None`` for MSE and C51), built by Hydra's ``instantiate``."""
    if cfg.loss.get("support") is None:
        return None
    support = instantiate(cfg.loss.support)
    if not isinstance(support, Support):
        raise TypeError(f"loss.support must build a torchrl_ahl Support, got {type(support)}")
    return support


# -- replay buffer ----------------------------------------------------------------------------


def make_replay_buffer(cfg: DictConfig, run_dir: Path, device: torch.device):
    b = budget(cfg)
    rb_cfg = cfg.replay_buffer
    if rb_cfg.storage == "memmap":
        storage = LazyMemmapStorage(
            b.buffer_size, scratch_dir=str(run_dir / "buffer"), device="cpu"
        )
    else:
        storage = LazyTensorStorage(b.buffer_size, device="cpu")
    kwargs = dict(storage=storage, batch_size=cfg.optim.batch_size, prefetch=rb_cfg.prefetch)
    if rb_cfg.prioritized:
        return TensorDictPrioritizedReplayBuffer(
            alpha=rb_cfg.alpha, beta=rb_cfg.beta, priority_key="td_error", **kwargs
        )
    return TensorDictReplayBuffer(**kwargs)


# -- logging ----------------------------------------------------------------------------------


def make_logger(cfg: DictConfig, run_dir: Path) -> Logger:
    kwargs = {}
    if cfg.logger.backend == "wandb":
        kwargs = dict(project=cfg.logger.project, config=OmegaConf.to_container(cfg, resolve=True))
    return get_logger(
        cfg.logger.backend, logger_name=str(run_dir), experiment_name="logs", **kwargs
    )


def truncate_csv_logs(run_dir: Path, frames: int) -> None:
    """Drop rows logged after the checkpoint a run resumes from, so curves have no duplicates."""
    scalars = run_dir / "logs" / "scalars"
    if not scalars.is_dir():
        return
    for path in scalars.glob("*.csv"):
        rows = [
            r for r in path.read_text().splitlines() if r and int(float(r.split(",")[0])) <= frames
        ]
        tmp = path.with_suffix(".tmp")
        tmp.write_text("".join(r + "\n" for r in rows))
        os.replace(tmp, path)


def log_metrics(logger: Logger | None, metrics: dict[str, float], step: int) -> None:
    if logger is None:
        return
    for name, value in metrics.items():
        if value is not None and math.isfinite(float(value)):
            logger.log_scalar(name, float(value), step=step)


def loss_metrics(loss_td: TensorDictBase) -> dict[str, float]:
    """Every loss term and diagnostic of a loss output, as floats, under ``train/``."""
    out = {}
    for key, value in loss_td.items():
        if (
            isinstance(value, torch.Tensor)
            and value.numel() == 1
            and (
                key.startswith("loss")
                or key in (*DIAGNOSTIC_KEYS, *TARGET_KEYS, "alpha", "entropy")
            )
        ):
            out[f"train/{key}"] = value.detach().float().item()
    return out


# -- checkpoints ------------------------------------------------------------------------------


class Checkpointer:
    """Atomic checkpoints of everything a run needs to continue.

    A checkpoint is a directory ``checkpoints/frames_<N>`` holding ``state.pt`` (networks,
    optimizers, supports, counters, RNG states) and, when ``save_buffer``, the replay buffer
    (TorchRL's ``dumps``). It is written under a temporary name and renamed when complete;
    ``checkpoints/latest`` (a one-line file, replaced atomically) names the newest complete
    one. A run killed at any moment, even while writing, resumes from the last complete
    checkpoint.
    """

    def __init__(self, run_dir: Path, keep: int = 2) -> None:
        self.dir = run_dir / "checkpoints"
        self.keep = keep

    def latest(self) -> Path | None:
        pointer = self.dir / "latest"
        if not pointer.is_file():
            return None
        path = self.dir / pointer.read_text().strip()
        return path if (path / "state.pt").is_file() else None

    def save(self, frames: int, state: dict, buffer=None) -> Path:
        self.dir.mkdir(parents=True, exist_ok=True)
        name = f"frames_{frames:012d}"
        final, tmp = self.dir / name, self.dir / f".{name}.tmp"
        shutil.rmtree(tmp, ignore_errors=True)
        tmp.mkdir()
        torch.save(state, tmp / "state.pt")
        if buffer is not None:
            buffer.dumps(tmp / "buffer")
        shutil.rmtree(final, ignore_errors=True)
        os.replace(tmp, final)
        pointer_tmp = self.dir / ".latest.tmp"
        pointer_tmp.write_text(name + "\n")
        os.replace(pointer_tmp, self.dir / "latest")
        for old in sorted(p for p in self.dir.glob("frames_*") if p.is_dir())[: -self.keep]:
            shutil.rmtree(old, ignore_errors=True)
        return final

    def load(self, path: Path, buffer=None) -> dict:
        state = torch.load(path / "state.pt", weights_only=False)
        if buffer is not None and (path / "buffer").exists():
            buffer.loads(path / "buffer")
        return state


def rng_state() -> dict:
    return {
        "torch": torch.get_rng_state(),
        "numpy": np.random.get_state(),
        "python": random.getstate(),
    }


def set_rng_state(state: dict) -> None:
    torch.set_rng_state(state["torch"])
    np.random.set_state(state["numpy"])
    random.setstate(state["python"])


class GracefulExit:
    """Turns SIGTERM (what SLURM and ``kill`` send) into a flag the loop checks, so the run
    writes a checkpoint and exits cleanly. SIGKILL cannot be caught: the run then resumes from
    the previous checkpoint."""

    def __init__(self) -> None:
        self.requested = False
        try:
            signal.signal(signal.SIGTERM, self._handle)
        except ValueError:  # not the main thread
            pass

    def _handle(self, signum, frame) -> None:
        self.requested = True


# -- evaluation -------------------------------------------------------------------------------


def evaluate(env: EnvBase, policy: Callable, episodes: int, max_steps: int) -> float:
    """Mean undiscounted return of ``episodes`` deterministic episodes."""
    returns = []
    with torch.no_grad(), set_exploration_type(ExplorationType.DETERMINISTIC):
        for _ in range(episodes):
            rollout = env.rollout(max_steps, policy, break_when_any_done=True)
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


def write_run_info(run_dir: Path, cfg: DictConfig, algo: str) -> None:
    info = {
        "algo": algo,
        "env": cfg.env.name,
        "loss": cfg.loss.name,
        "label": f"{cfg.loss.name}{cfg.get('tag') or ''}",  # the method's name in reports
        "seed": int(cfg.seed),
        "preset": cfg.preset,
        "config": OmegaConf.to_container(cfg, resolve=True),
    }
    (run_dir / "run.json").write_text(json.dumps(info, indent=2, default=str))


# -- the training loop ------------------------------------------------------------------------


@dataclass
class Agent:
    """What a recipe builds; :func:`train` runs it.

    Attributes:
        loss: the loss module (its ``state_dict`` holds networks, targets and the support).
        collect_policy: the policy with exploration, run by the collector.
        eval_policy: the deterministic policy for evaluation.
        optimizers: name -> optimizer.
        update: one gradient update on a sampled batch; returns the loss output.
        after_batch: called after each collected batch with the frame count (exploration
            schedules).
    """

    loss: nn.Module
    collect_policy: nn.Module
    eval_policy: nn.Module
    optimizers: dict[str, torch.optim.Optimizer]
    update: Callable[[TensorDictBase, int], TensorDictBase]
    after_batch: Callable[[int], None] = field(default=lambda frames: None)


def _due(frames: int, last: int, every: int) -> bool:
    """Whether a multiple of ``every`` was crossed since ``last``: the same schedule whether a
    run was resumed or not, and for every seed."""
    return frames // int(every) > last // int(every)


def make_collector(
    cfg: DictConfig, policy: nn.Module, total_frames: int, init_random: int, device: torch.device
):
    def env_fn():
        return make_env(cfg, train=True)

    common = dict(
        frames_per_batch=cfg.collector.frames_per_batch,
        total_frames=total_frames,
        init_random_frames=init_random,
        device=device,
        storing_device="cpu",
    )
    workers = int(cfg.collector.num_workers)
    if workers > 1:
        return MultiSyncCollector([env_fn] * workers, policy, **common)
    return Collector(env_fn, policy, **common)


def train(
    cfg: DictConfig, algo: str, build: Callable[[DictConfig, EnvBase, torch.device], Agent]
) -> dict[str, float]:
    """Collect, store, update, log, evaluate and checkpoint until the budget is spent.

    Relaunching the same command resumes from the last checkpoint in the run directory.
    Returns the final metrics (``eval/return`` among them).
    """
    check_config(cfg, algo)
    b = budget(cfg)
    run_dir = (
        Path(HydraConfig.get().runtime.output_dir)
        if HydraConfig.initialized()
        else Path(cfg.get("run_dir", "."))
    )
    run_dir.mkdir(parents=True, exist_ok=True)
    device = resolve_device(cfg.device)
    torch.set_flush_denormal(True)
    seed_everything(cfg.seed)
    write_run_info(run_dir, cfg, algo)

    probe_env = make_env(cfg, train=True)
    agent = build(cfg, probe_env, device)
    probe_env.close()
    eval_env = make_env(cfg, train=False)
    eval_env.set_seed(cfg.seed + 10_000)
    buffer = make_replay_buffer(cfg, run_dir, device)
    checkpointer = Checkpointer(run_dir, keep=cfg.checkpoint.keep)

    frames, updates = 0, 0
    latest = checkpointer.latest()
    if latest is not None:
        state = checkpointer.load(latest, buffer if cfg.checkpoint.save_buffer else None)
        agent.loss.load_state_dict(state["loss"])
        agent.collect_policy.load_state_dict(state["collect_policy"])
        for name, opt in agent.optimizers.items():
            opt.load_state_dict(state["optimizers"][name])
        frames, updates = state["frames"], state["updates"]
        set_rng_state(state["rng"])
        truncate_csv_logs(run_dir, frames)
        print(f"resumed from {latest} at {frames} frames, {updates} updates", flush=True)

    logger = make_logger(cfg, run_dir)
    total = int(b.total_frames)
    remaining = total - frames
    if remaining <= 0:
        print(f"run already complete ({frames} frames)")
        return {"frames": frames}
    init_random = max(0, int(b.init_random_frames) - frames)
    collector = make_collector(cfg, agent.collect_policy, remaining, init_random, device)
    collector.set_seed(int(cfg.seed) + frames)
    exit_flag = GracefulExit()
    throughput = Throughput()
    throughput(frames, updates)
    support = getattr(agent.loss, "support", None)
    recent_returns: list[float] = []
    last_log = last_eval = last_ckpt = frames
    metrics: dict[str, float] = {}
    bar = tqdm(
        total=total,
        initial=frames,
        desc=f"{algo} {cfg.env.name} {cfg.loss.name}",
        disable=not cfg.logger.progress,
        dynamic_ncols=True,
    )

    def save() -> None:
        checkpointer.save(
            frames,
            {
                "frames": frames,
                "updates": updates,
                "loss": agent.loss.state_dict(),
                "collect_policy": agent.collect_policy.state_dict(),
                "optimizers": {k: o.state_dict() for k, o in agent.optimizers.items()},
                "rng": rng_state(),
            },
            buffer if cfg.checkpoint.save_buffer else None,
        )

    update = agent.update
    if cfg.compile.enabled:
        update = torch.compile(agent.update, mode=cfg.compile.mode)
    loss_td = None
    for batch in collector:
        batch = batch.reshape(-1)
        frames += batch.numel()
        buffer.extend(batch)
        recent_returns += episode_returns(batch)
        if frames >= b.init_random_frames and len(buffer) >= cfg.optim.batch_size:
            for _ in range(int(cfg.optim.updates_per_batch)):
                sample = buffer.sample().to(device)
                loss_td = update(sample, updates)
                updates += 1
                if cfg.replay_buffer.prioritized:
                    buffer.update_tensordict_priority(sample)
            collector.update_policy_weights_()
        agent.after_batch(frames)
        bar.update(batch.numel())

        done = frames >= total
        if _due(frames, last_log, b.log_every) or done:
            metrics = throughput(frames, updates)
            if recent_returns:
                metrics["train/return"] = float(np.mean(recent_returns))
                recent_returns = []
            if loss_td is not None:
                metrics.update(loss_metrics(loss_td))
            metrics["train/updates"] = updates
            log_metrics(logger, metrics, frames)
            postfix = {"ret": f"{metrics.get('train/return', float('nan')):.1f}"}
            if support is not None:
                postfix["interval"] = f"[{support.v_min.item():.3g}, {support.v_max.item():.3g}]"
            bar.set_postfix(postfix)
            last_log = frames
        if _due(frames, last_eval, b.eval_every) or done:
            agent.eval_policy.eval()
            ret = evaluate(
                eval_env,
                agent.eval_policy,
                cfg.logger.eval_episodes,
                int(cfg.env.get("max_episode_steps") or 10_000),
            )
            agent.eval_policy.train()
            metrics["eval/return"] = ret
            log_metrics(logger, {"eval/return": ret}, frames)
            last_eval = frames
        if _due(frames, last_ckpt, b.checkpoint_every) or done or exit_flag.requested:
            save()
            last_ckpt = frames
        if exit_flag.requested:
            print(f"SIGTERM: checkpoint written at {frames} frames, exiting", flush=True)
            break
    bar.close()
    collector.shutdown()
    eval_env.close()
    metrics["frames"] = frames
    return metrics
