"""The training loop the three recipes share: collect, store, update, log, evaluate and
checkpoint until ``collector.total_frames`` are spent, resuming from the run's last checkpoint.

A recipe builds an :class:`Agent` (its loss, policies, optimizers and its ``update`` step) and
hands the builder to :func:`train`; what happens inside one update is the recipe's, in its own
script.
"""

from __future__ import annotations

from collections.abc import Callable, Iterator
from dataclasses import dataclass, field
from fractions import Fraction
from functools import partial
from pathlib import Path
from typing import Any

import numpy as np
import torch
from hydra.core.hydra_config import HydraConfig
from hydra.utils import instantiate
from omegaconf import DictConfig, OmegaConf
from tensordict import TensorDictBase
from torch import nn
from torchrl.collectors import Collector, MultiSyncCollector
from torchrl.data import TensorDictPrioritizedReplayBuffer, TensorDictReplayBuffer
from torchrl.envs import EnvBase, ParallelEnv, SerialEnv
from torchrl.objectives import HardUpdate
from tqdm import tqdm

from recipes.checkpointing import Checkpointer, GracefulExit, rng_state, set_rng_state
from recipes.compiling import traced
from recipes.config import budget, check_config, resolve_device, seed_everything
from recipes.environments import make_env
from recipes.evaluation import Throughput, episode_returns, evaluate
from recipes.logs import (
    finished_metrics,
    last_logged_step,
    log_metrics,
    logger_state,
    loss_metrics,
    make_logger,
    truncate_csv_logs,
    write_run_info,
)
from recipes.replay import make_replay_buffer
from torchrl_ahl.objectives import DiagnosticsSwitch
from torchrl_ahl.rewards import RunningRewardScaling


@dataclass
class Agent:
    """What a recipe builds; :func:`train` runs it.

    Attributes:
        loss: the loss module (its ``state_dict`` holds networks, targets and the support).
        collect_policy: the policy with exploration, run by the collector.
        eval_policy: the deterministic policy for evaluation.
        optimizers: name -> optimizer (each saved in the checkpoints).
        update: one gradient update on a sampled batch (on the device) and the update's index;
            returns the loss output, with the batch's ``td_error`` priorities when the buffer is
            prioritized (a compiled or captured step cannot write them into its input). Each
            recipe compiles what it can of it (:func:`recipes.compiling.accelerate`).
        after_batch: called after each collected batch with the frame count (exploration
            schedules).
        stateful: name -> object with ``state_dict()`` / ``load_state_dict()`` whose state the
            checkpoints carry beside the loss's: TorchRL's target updaters (``HardUpdate``
            counts updates to its next copy).
    """

    loss: nn.Module
    collect_policy: nn.Module
    eval_policy: nn.Module
    optimizers: dict[str, torch.optim.Optimizer]
    update: Callable[[TensorDictBase, int], TensorDictBase]
    after_batch: Callable[[int], None] = field(default=lambda frames: None)
    stateful: dict[str, Any] = field(default_factory=dict)


Builder = Callable[[DictConfig, EnvBase, torch.device], Agent]


def _due(frames: int, last: int, every: int) -> bool:
    """Whether a multiple of ``every`` was crossed since ``last``: the same schedule whether a
    run was resumed or not, and for every seed."""
    return frames // int(every) > last // int(every)


def make_train_env(cfg: DictConfig) -> EnvBase:
    """The training environment one collector steps: ``collector.num_envs`` copies of
    :func:`~recipes.environments.make_env` batched by TorchRL's ``ParallelEnv`` (a process each)
    or ``SerialEnv`` (``collector.env_batching=serial``), or the environment itself."""
    envs = int(cfg.collector.get("num_envs", 1))
    env_fn = partial(make_env, cfg, train=True)
    if envs == 1:
        return env_fn()
    if cfg.collector.get("env_batching", "parallel") == "serial":
        return SerialEnv(envs, env_fn)
    return ParallelEnv(envs, env_fn)


def make_collector(
    cfg: DictConfig, policy: nn.Module, total_frames: int, init_random: int, device: torch.device
) -> Collector | MultiSyncCollector:
    """TorchRL's collector of training environments: one process, or ``collector.num_workers``
    synchronous ones, each stepping :func:`make_train_env`. A batch holds
    ``collector.frames_per_batch`` frames of all environments together, the same number from
    each (:func:`recipes.config.check_collector`)."""
    common = dict(
        frames_per_batch=cfg.collector.frames_per_batch,
        total_frames=total_frames,
        init_random_frames=init_random,
        device=device,
        storing_device="cpu",
    )
    env_fn = partial(make_train_env, cfg)
    workers = int(cfg.collector.num_workers)
    if workers > 1:
        return MultiSyncCollector([env_fn] * workers, policy, **common)
    return Collector(env_fn, policy, **common)


class UpdateSchedule:
    """The number of updates each collected batch owes: ``optim.updates_per_batch`` per
    ``collector.frames_per_batch`` frames, kept exact (a rational count carried over) when a batch
    holds another number of frames."""

    def __init__(self, updates_per_batch: int, frames_per_batch: int) -> None:
        self.ratio = Fraction(int(updates_per_batch), int(frames_per_batch))
        self.owed = Fraction(0)

    def __call__(self, frames: int) -> int:
        """Updates owed for ``frames`` newly collected frames."""
        self.owed += self.ratio * frames
        n = int(self.owed)
        self.owed -= n
        return n


def switches_diagnostics(cfg: DictConfig, agent: Agent) -> bool:
    """Whether :func:`learn` may turn the loss's diagnostics on and off between updates: the
    loss has the switch (``log_diagnostics``) and the step is eager (a compiled step would
    retrace, a captured one replays what it captured)."""
    return isinstance(agent.loss, DiagnosticsSwitch) and not traced(cfg)


def learn(
    agent: Agent,
    buffer: TensorDictReplayBuffer,
    n: int,
    updates: int,
    device: torch.device,
    reward_scaling: RunningRewardScaling | None = None,
    diagnostics: bool | None = None,
) -> tuple[TensorDictBase | None, int]:
    """``n`` updates on samples of ``buffer`` moved to ``device`` (their rewards divided by
    ``reward_scaling``'s current scale, when given), priorities written back when the buffer is
    prioritized; the last loss output and the new update count.

    ``diagnostics``: ``None`` leaves the loss's ``log_diagnostics`` as it is; ``True`` turns
    them on for the last update only (the one whose output is logged), ``False`` off for all.
    """
    loss_td = None
    prioritized = isinstance(buffer, TensorDictPrioritizedReplayBuffer)
    for i in range(n):
        if diagnostics is not None:
            agent.loss.log_diagnostics = diagnostics and i == n - 1
        sample = buffer.sample().to(device, non_blocking=True)
        if reward_scaling is not None:
            reward_scaling.track(agent.loss)  # BRC's scale reads SAC's temperature
            sample = reward_scaling(sample)
        loss_td = agent.update(sample, updates)
        updates += 1
        if prioritized:
            sample.set("td_error", loss_td["td_error"])
            buffer.update_tensordict_priority(sample)
    return loss_td, updates


def make_reward_scaling(cfg: DictConfig, device: torch.device) -> RunningRewardScaling | None:
    """The reward transform of ``cfg.loss.reward_scaling`` (Hydra's ``instantiate``;
    ``loss=simba_v2`` and ``loss=brc``), for the collector's ``num_envs x num_workers``
    environments, or ``None``."""
    spec = cfg.loss.get("reward_scaling")
    if spec is None:
        return None
    envs = int(cfg.collector.get("num_envs", 1)) * int(cfg.collector.num_workers)
    scaling = instantiate(spec, num_envs=envs)
    if not isinstance(scaling, RunningRewardScaling):
        raise TypeError(
            f"loss.reward_scaling must build a torchrl_ahl.rewards.RunningRewardScaling "
            f"(SimbaV2RewardScaling, BRCReturnNormalization), got {type(scaling).__name__}"
        )
    return scaling.to(device)


def run_directory(cfg: DictConfig) -> Path:
    """Hydra's output directory of the run (``runs/...`` or ``multirun/...``), or ``run_dir``
    when the config was composed without Hydra's app (tests)."""
    if HydraConfig.initialized():
        return Path(HydraConfig.get().runtime.output_dir)
    return Path(cfg.get("run_dir", "."))


def train(cfg: DictConfig, algo: str, build: Builder) -> dict[str, float]:
    """Collect, store, update, log, evaluate and checkpoint until the budget is spent.

    Relaunching the same command resumes from the last checkpoint in the run directory.
    Returns the final metrics (``eval/return`` among them) and ``frames``. Denormal floats are
    flushed to zero while it runs (they slow CPU arithmetic by orders of magnitude) and not
    after: the flag is process-wide, and code that calls ``train`` and goes on (tests, notebooks)
    gets IEEE arithmetic back.
    """
    check_config(cfg, algo)
    torch.set_flush_denormal(True)
    try:
        return _train(cfg, algo, build)
    finally:
        torch.set_flush_denormal(False)


def _train(cfg: DictConfig, algo: str, build: Builder) -> dict[str, float]:
    b = budget(cfg)
    run_dir = run_directory(cfg)
    run_dir.mkdir(parents=True, exist_ok=True)
    checkpointer = Checkpointer(run_dir, keep=cfg.checkpoint.keep)
    latest = checkpointer.latest()
    logged = last_logged_step(run_dir)
    if latest is None and (logged or 0) >= cfg.collector.total_frames > 0:
        print(f"run already complete (its logs end at {logged} frames; no checkpoint)")
        return finished_metrics(run_dir, logged)
    state = None
    if latest is not None:
        # read first, before anything is built or written: a run resumed with other settings
        # is refused, and a finished one returns without building its environments
        state = checkpointer.load(latest)
        check_resumable(state.get("config"), cfg, latest)
        if state["frames"] >= int(cfg.collector.total_frames):
            print(f"run already complete ({state['frames']} frames)")
            return finished_metrics(run_dir, state["frames"])
    device = resolve_device(cfg.device)
    seed_everything(cfg.seed)
    write_run_info(run_dir, cfg, algo)

    probe_env = make_env(cfg, train=True)
    agent = build(cfg, probe_env, device)
    probe_env.close()
    eval_env = make_env(cfg, train=False)
    buffer = make_replay_buffer(cfg, run_dir)
    reward_scaling = make_reward_scaling(cfg, device)

    frames, updates = 0, 0
    if state is not None:
        if cfg.checkpoint.save_buffer:
            checkpointer.load_buffer(latest, buffer)
        agent.loss.load_state_dict(state["loss"])
        agent.collect_policy.load_state_dict(state["collect_policy"])
        for name, opt in agent.optimizers.items():
            opt.load_state_dict(state["optimizers"][name])
        if reward_scaling is not None:
            if "reward_scaling" not in state:
                raise ValueError(
                    f"{latest} holds no reward-scaling statistics, but loss={cfg.loss.name} "
                    f"scales rewards: resume it with the loss it was trained with"
                )
            # the collector starts new episodes, and the number of environments may have
            # changed (collector.num_workers)
            reward_scaling.load_statistics(state["reward_scaling"])
        frames, updates = state["frames"], state["updates"]
        saved = state.get("stateful", {})
        for name, obj in agent.stateful.items():
            if name in saved:
                obj.load_state_dict(saved[name])
            elif isinstance(obj, HardUpdate):  # a checkpoint from before updaters were saved
                obj.counter = updates % obj.value_network_update_interval
        set_rng_state(state["rng"])
        truncate_csv_logs(run_dir, frames)
        print(f"resumed from {latest} at {frames} frames, {updates} updates", flush=True)
    else:
        truncate_csv_logs(run_dir, 0)  # rows of a start killed before its first checkpoint
    saved_logger = None if state is None else state.get("logger")
    logger = make_logger(cfg, run_dir, saved_logger)
    total = int(cfg.collector.total_frames)
    init_random_frames = int(cfg.collector.init_random_frames)
    remaining = total - frames
    if remaining <= 0:
        print(f"run already complete ({frames} frames)")
        eval_env.close()
        return finished_metrics(run_dir, frames)
    collector = make_collector(
        cfg, agent.collect_policy, remaining, max(0, init_random_frames - frames), device
    )
    collector.set_seed(int(cfg.seed) + frames)
    exit_flag = GracefulExit()
    try:
        return _loop(
            cfg,
            algo,
            agent,
            collector,
            eval_env,
            buffer,
            reward_scaling,
            checkpointer,
            logger,
            b,
            device,
            saved_logger,
            exit_flag=exit_flag,
            frames=frames,
            updates=updates,
        )
    except (Exception, KeyboardInterrupt):
        # an error (or Ctrl-C) in the loop: the workers and the environment are shut down and
        # the signal handlers put back before it propagates (a caught signal is not handed on:
        # the run failed, there is no checkpoint of this moment to requeue from)
        for close in (collector.shutdown, eval_env.close):
            try:
                close()
            except Exception as error:  # noqa: BLE001 - the loop's error is the one to raise
                print(f"closing after an error: {type(error).__name__}: {error}", flush=True)
        exit_flag.requested = False
        exit_flag.finish()
        raise


def _loop(
    cfg: DictConfig,
    algo: str,
    agent: Any,
    collector: Any,
    eval_env: Any,
    buffer: Any,
    reward_scaling: Any,
    checkpointer: Checkpointer,
    logger: Any,
    b: Any,
    device: Any,
    saved_logger: dict | None,
    *,
    exit_flag: GracefulExit,
    frames: int,
    updates: int,
) -> dict[str, float]:
    """The loop of :func:`train` over the collector's batches, from ``frames`` on."""
    total = int(cfg.collector.total_frames)
    init_random_frames = int(cfg.collector.init_random_frames)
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
                "config": resumable_config(cfg),
                "loss": agent.loss.state_dict(),
                "collect_policy": agent.collect_policy.state_dict(),
                "optimizers": {k: o.state_dict() for k, o in agent.optimizers.items()},
                "rng": rng_state(),
                "logger": logger_state(cfg, logger, saved_logger),
                "stateful": {k: obj.state_dict() for k, obj in agent.stateful.items()},
                **(
                    {"reward_scaling": reward_scaling.state_dict()}
                    if reward_scaling is not None
                    else {}
                ),
            },
            buffer if cfg.checkpoint.save_buffer else None,
        )

    def checkpoint_from_watchdog() -> None:
        save()
        print(f"{exit_flag.name}: checkpoint written at {frames} frames, exiting", flush=True)

    exit_flag.checkpoint = checkpoint_from_watchdog
    schedule = UpdateSchedule(cfg.optim.updates_per_batch, cfg.collector.frames_per_batch)
    # the loss output logged at a log point is that of the batch's last update (every batch
    # holds frames_per_batch frames, check_collector, so each gets optim.updates_per_batch
    # updates once the run learns; with 0 there is no loss output to log), so only that update
    # computes the diagnostics; a compiled or captured step keeps them on (it would retrace, or
    # replay what it captured)
    switch = switches_diagnostics(cfg, agent)
    loss_td = None
    held_back = False  # said that the reward scaling holds the updates back
    for batch in _batches(collector, exit_flag):
        if reward_scaling is not None:
            reward_scaling.observe(batch)
        batch = batch.reshape(-1)
        frames += batch.numel()
        buffer.extend(batch)
        recent_returns += episode_returns(batch)
        # a reward scaling not yet ready (BRC's before any trajectory has ended) has no scale
        # to learn with
        may_learn = frames >= init_random_frames and len(buffer) >= cfg.optim.batch_size
        learned = may_learn and (reward_scaling is None or reward_scaling.ready)
        if may_learn and not learned and not held_back:
            held_back = True
            print(
                f"loss={cfg.loss.name}: no update until an episode has ended (its reward scaling "
                f"has nothing to scale by yet; {frames} frames collected)",
                flush=True,
            )
        done = frames >= total
        log_now = _due(frames, last_log, b.log_every) or done
        if learned:
            out, updates = learn(
                agent,
                buffer,
                schedule(batch.numel()),
                updates,
                device,
                reward_scaling,
                diagnostics=log_now if switch else None,
            )
            loss_td = out if out is not None else loss_td
        agent.after_batch(frames)
        bar.update(batch.numel())

        if log_now:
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
            # seeded from the frame count: the same episodes at a given frame whether or not the
            # run was interrupted and resumed before it
            eval_env.set_seed(int(cfg.seed) + 10_000 + frames)
            for module in agent.eval_policy.modules():  # e.g. DQN's evaluation epsilon
                if callable(getattr(module, "reseed", None)):
                    module.reseed(int(cfg.seed) + 10_000 + frames)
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
            break
        if learned and not done:
            # the workers' weights (and exploration state) for the next batch, last: this waits
            # on the workers, which a signal to the process group kills, so it is not called
            # once one was caught, and is watched while it runs; the batch's logs, evaluation
            # and checkpoint are written by then, so a checkpoint the watchdog writes here
            # resumes with nothing of this batch left undone
            exit_flag.waiting = True
            try:
                collector.update_policy_weights_()
            finally:
                exit_flag.waiting = False
    if exit_flag.requested:
        if last_ckpt < frames:  # the collector stopped while the batch after it was collected
            save()
        print(f"{exit_flag.name}: checkpoint written at {frames} frames, exiting", flush=True)
    bar.close()
    try:
        if exit_flag.requested:
            # the checkpoint is written: should shutting down the workers the signal killed
            # block, the watchdog ends the process (nothing is left to save)
            exit_flag.checkpoint = lambda: None
            exit_flag.waiting = True
        _close(collector.shutdown, exit_flag)
        _close(eval_env.close, exit_flag)
    finally:
        exit_flag.waiting = False
        exit_flag.finish()  # a caught preemption signal goes on to submitit's requeue
    metrics["frames"] = frames
    return metrics


#: the settings a run may change when it is resumed: its length, how it is logged, checkpointed
#: and run (device, compilation, collector processes); every other one changes what it trains
RESUMABLE_CHANGES = (
    "collector.total_frames",
    "collector.num_workers",
    "collector.env_batching",
    "device",
    "compile.*",
    "logger.*",
    "checkpoint.*",
    "replay_buffer.prefetch",
    "run_dir",
    "env.budget.*.total_frames",
    "env.budget.*.log_every",
    "env.budget.*.eval_every",
    "env.budget.*.checkpoint_every",
)


#: settings added after checkpoints began to save their config, with the value the runs of such
#: checkpoints were trained with: a checkpoint without the key is compared with that value
SETTINGS_ADDED: dict[str, object] = {
    "sac.scale_lb": 1e-4,
    # every support field in its loss's config (2026-12-18), at the class defaults it ran with
    "loss.support.encoding": "hl_gauss",
    "loss.support.symlog": False,
    "loss.support.centre_momentum": 0.01,
    "loss.support.initial_lambda": 0.0,
    "loss.support.grad_sigmas": 1.0,
    "loss.support.sigma_ratio": 0.75,
}


def resumable_config(cfg: DictConfig) -> dict[str, object]:
    """The run's resolved settings as dotted keys, saved in each checkpoint."""
    flat: dict[str, object] = {}

    def walk(node: object, prefix: str) -> None:
        if isinstance(node, dict):
            for key, value in node.items():
                walk(value, f"{prefix}{key}.")
        else:
            flat[prefix[:-1]] = node

    walk(OmegaConf.to_container(cfg, resolve=True), "")
    return flat


def _may_change(key: str, preset: str) -> bool:
    """Whether ``key`` may differ on a resume: it matches a glob of ``RESUMABLE_CHANGES``
    segment by segment (``*`` is one dotted segment, a final ``*`` the rest of the key), or it
    is another preset's budget, which does not reach the run (the active one's does, through
    the resolved sizes; a key added to another preset later must not block a resume)."""
    parts = key.split(".")
    if parts[:2] == ["env", "budget"] and len(parts) > 3 and parts[2] != preset:
        return True
    for glob in RESUMABLE_CHANGES:
        pattern = glob.split(".")
        if pattern[-1] == "*" and len(parts) >= len(pattern):
            pattern, head = pattern[:-1], parts[: len(pattern) - 1]
        else:
            head = parts
        same_length = len(head) == len(pattern)
        if same_length and all(g in ("*", k) for g, k in zip(pattern, head, strict=True)):
            return True
    return False


def check_resumable(saved: dict | None, cfg: DictConfig, checkpoint: Path) -> None:
    """Refuse to resume ``checkpoint`` with settings other than those it was trained with
    (outside :data:`RESUMABLE_CHANGES`): the run directory names only the algorithm,
    environment, loss, tag and seed, and a relaunch with another learning rate, preset or
    support went on mixing the two (the optimizer's state even kept the old learning rate).
    Checkpoints written before the settings were saved are resumed unchecked.

    Raises:
        ValueError: naming each changed setting with its saved and its new value.
    """
    if saved is None:
        return
    now = resumable_config(cfg)
    saved = {**{k: v for k, v in SETTINGS_ADDED.items() if k in now}, **saved}
    changed = [
        f"{key}={now.get(key, '<unset>')} (the run has {saved.get(key, '<unset>')})"
        for key in sorted(set(saved) | set(now))
        if saved.get(key, "<unset>") != now.get(key, "<unset>")
        and not _may_change(key, str(cfg.preset))
    ]
    if changed:
        raise ValueError(
            f"{checkpoint} was trained with other settings than these: {'; '.join(changed)}. "
            "Resume it with its own settings (only its length, logging, checkpoints, device, "
            "compilation and collector processes may change), or start a new run: another "
            "tag= or hydra.run.dir="
        )


def _batches(collector, exit_flag: GracefulExit) -> Iterator[TensorDictBase]:
    """The collector's batches, until it is done or fails.

    SLURM (``scancel``, the time limit, the preemption warning) signals every process of the
    job, so the collector's worker processes (``collector.num_workers > 1``, a parallel
    ``collector.num_envs > 1``) die of the same signal that the main process turns into a
    checkpoint. Once a signal has been caught, their failure ends the batches instead of the
    run: the loop's state is that of the last whole batch, which is then checkpointed. Should
    the wait never end (a worker killed halfway through writing a batch), GracefulExit's
    watchdog checkpoints that state after ``grace_s`` and ends the process."""
    batches = iter(collector)
    while True:
        exit_flag.waiting = True  # the loop's state is whole: GracefulExit's watchdog may save it
        try:
            batch = next(batches)
        except StopIteration:
            return
        except Exception as error:
            if not exit_flag.requested:
                raise
            print(
                f"{exit_flag.name}: the collector's workers stopped too "
                f"({type(error).__name__}: {error})",
                flush=True,
            )
            return
        finally:
            exit_flag.waiting = False
        yield batch


def _close(close: Callable[[], object], exit_flag: GracefulExit) -> None:
    """``close()``; after a caught signal, a failure of processes the signal killed is
    reported, not raised (the checkpoint is written; what is left is to exit, or requeue)."""
    try:
        close()
    except Exception as error:
        if not exit_flag.requested:
            raise
        print(f"{exit_flag.name}: closing: {type(error).__name__}: {error}", flush=True)
