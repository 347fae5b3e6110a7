"""What a run writes besides checkpoints: TorchRL's logger (CSV, TensorBoard, W&B), the scalars
of every loss output, and ``run.json`` (what the run is, for :mod:`analysis.report`)."""

from __future__ import annotations

import json
import os
from pathlib import Path

import torch
from omegaconf import DictConfig, OmegaConf
from tensordict import TensorDictBase
from torchrl.record.loggers import Logger, get_logger

from torchrl_ahl import DIAGNOSTIC_KEYS, TARGET_KEYS


def make_logger(cfg: DictConfig, run_dir: Path, state: dict | None = None) -> Logger:
    """TorchRL's logger of ``cfg.logger.backend``, writing under ``run_dir/logs``.

    ``state``, the :func:`logger_state` a resumed run's checkpoint holds, continues that run's
    W&B run (TorchRL's ``get_logger(state_dict=)``: its id, with ``resume="must"``) instead of
    starting a new one at every requeue; its directory is this run's, wherever it was before.
    A run resumed into another ``logger.project`` starts a new W&B run there (the saved one is
    not in that project, and ``resume="must"`` would fail).
    """
    kwargs: dict = {}
    if cfg.logger.backend == "wandb":  # TorchRL's get_logger forwards wandb_kwargs only
        config = OmegaConf.to_container(cfg, resolve=True)
        kwargs = dict(wandb_kwargs=dict(project=cfg.logger.project, config=config))
        if state is not None:
            saved = dict(state)
            project = saved.pop("project", cfg.logger.project)
            if project == cfg.logger.project:
                kwargs["state_dict"] = {**saved, "log_dir": str(run_dir), "exp_name": "logs"}
            else:
                print(
                    f"logger.project={cfg.logger.project}: a new W&B run (the run's W&B run is "
                    f"in project {project})",
                    flush=True,
                )
    return get_logger(
        cfg.logger.backend, logger_name=str(run_dir), experiment_name="logs", **kwargs
    )


def logger_state(cfg: DictConfig, logger: Logger, carried: dict | None = None) -> dict | None:
    """What a checkpoint keeps of the logger for :func:`make_logger`: a W&B logger's
    ``state_dict()`` (its run id and step counters) and project. On CSV or TensorBoard, whose
    logs a resumed run appends to in place (TorchRL's CSV state would hold every scalar), the
    W&B state the run resumed with, ``carried``: a session on another backend in between does
    not lose the W&B run."""
    if cfg.logger.backend != "wandb":
        return carried
    return {**logger.state_dict(), "project": cfg.logger.project}


def truncate_csv_logs(run_dir: Path, frames: int) -> None:
    """Drop rows logged after the checkpoint a run resumes from, so curves have no duplicates."""
    scalars = run_dir / "logs" / "scalars"
    if not scalars.is_dir():
        return
    for path in scalars.rglob("*.csv"):
        rows = [
            r for r in path.read_text().splitlines() if r and int(float(r.split(",")[0])) <= frames
        ]
        tmp = path.with_suffix(".tmp")
        tmp.write_text("".join(r + "\n" for r in rows))
        os.replace(tmp, path)


def last_logged(run_dir: Path, name: str = "eval/return") -> tuple[int, float] | None:
    """The step (frames) and value of the last row of scalar ``name``'s CSV log, or None
    without one."""
    path = run_dir / "logs" / "scalars" / f"{name}.csv"
    if not path.is_file():
        return None
    rows = [r for r in path.read_text().splitlines() if r]
    if not rows:
        return None
    step, value = rows[-1].split(",")[:2]
    return int(float(step)), float(value)


def last_logged_step(run_dir: Path, name: str = "eval/return") -> int | None:
    """The step (frames) of the last row of scalar ``name``'s CSV log, or None without one.

    A run whose checkpoints are gone but whose logs survive (a study's committed logs restored
    into a fresh checkout) is complete when its last evaluation is at the budget's end.
    """
    last = last_logged(run_dir, name)
    return None if last is None else last[0]


def finished_metrics(run_dir: Path, frames: int) -> dict[str, float]:
    """What a relaunch of a finished run returns: its ``frames`` and, from its CSV log, its
    final ``eval/return`` (a Hydra sweeper optimising the return reads it; other backends log
    no CSV, and the return is then missing)."""
    metrics: dict[str, float] = {"frames": frames}
    last = last_logged(run_dir, "eval/return")
    if last is not None:
        metrics["eval/return"] = last[1]
    return metrics


def log_metrics(logger: Logger | None, metrics: dict[str, float], step: int) -> None:
    """Log every metric at ``step`` (frames), NaN and infinities included: a diverged run's
    last evaluation is a row of its log (the reports score it as a failure), not a missing
    one that would make the run look unfinished or its previous evaluation look final."""
    if logger is None:
        return
    for name, value in metrics.items():
        if value is not None:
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


def write_run_info(run_dir: Path, cfg: DictConfig, algo: str) -> None:
    """``run.json``: algorithm, environment, loss, the method's label, seed, preset and the
    resolved config."""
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
