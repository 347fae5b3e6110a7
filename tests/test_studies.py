"""The study scripts: every run they launch composes into a recipe config that passes the
recipes' checks, with every sweep value, so that a renamed or removed setting fails here and
not hours into a rerun of a study (``STUDY_DRY_RUN=1`` prints the commands instead of running
them)."""

from __future__ import annotations

import itertools
import os
import shlex
import subprocess
from pathlib import Path

import pytest
from hydra import compose, initialize_config_dir
from omegaconf import OmegaConf

from recipes.config import check_config

ROOT = Path(__file__).resolve().parents[1]
#: every step of each script that launches runs (export and report only copy and analyse)
STEPS = {
    "study.sh": ["q1", "q2", "q2_long", "q3"],
    "study2.sh": ["q1", "q1_methods", "q1_starts", "q2", "q3", "q3_first"],
}


#: the budget's settings as the studies set them -> where the recipes read them
BUDGET_KEYS = {
    "env.budget.cpu.total_frames": "collector.total_frames",
    "collector.total_frames": "collector.total_frames",
    "env.budget.cpu.init_random_frames": "collector.init_random_frames",
    "collector.init_random_frames": "collector.init_random_frames",
    "env.budget.cpu.buffer_size": "replay_buffer.size",
    "replay_buffer.size": "replay_buffer.size",
    "optim.updates_per_batch": "optim.updates_per_batch",
    "optim.batch_size": "optim.batch_size",
}


def _commands(script: str) -> list[list[str]]:
    result = subprocess.run(
        ["bash", f"scripts/{script}", *STEPS[script]],
        cwd=ROOT,
        env={**os.environ, "STUDY_DRY_RUN": "1"},
        capture_output=True,
        text=True,
        timeout=60,
        check=True,
    )
    return [shlex.split(line) for line in result.stdout.splitlines() if line.strip()]


def _sweep(value: str) -> list[str]:
    """The values of a Hydra sweep ``a,b,c`` (commas inside brackets belong to one value)."""
    values, depth, current = [], 0, ""
    for char in value:
        depth += char in "[("
        depth -= char in "])"
        if char == "," and depth == 0:
            values.append(current)
            current = ""
        else:
            current += char
    return [*values, current]


def _jobs(overrides: list[str]) -> list[list[str]]:
    """The runs of one multirun command: the product of its sweeps (seeds only the first: they
    change no setting), without Hydra's own settings (the launcher, the sweep directory)."""
    options = []
    for item in overrides:
        key, _, value = item.partition("=")
        if key.startswith("hydra") or item == "-m":
            continue
        values = _sweep(value)
        options.append([f"{key}={v}" for v in (values[:1] if key == "seed" else values)])
    return [list(job) for job in itertools.product(*options)]


@pytest.mark.parametrize("script", sorted(STEPS))
def test_every_study_run_composes_and_passes_the_recipe_checks(script, tmp_path):
    commands = _commands(script)
    assert len(commands) >= 10
    jobs = 0
    with initialize_config_dir(config_dir=str(ROOT / "recipes" / "conf"), version_base="1.3"):
        for command in commands:
            assert command[:2] == [".venv/bin/python", "-m"] and command[2].startswith("recipes.")
            algo = command[2].removeprefix("recipes.")
            assert "hydra/launcher=local" in command and "-m" in command[3:]
            for job in _jobs(command[3:]):
                cfg = compose(config_name=algo, overrides=[f"+run_dir={tmp_path}", *job])
                check_config(cfg, algo)
                # the budget a command sets, under either name, is the run's
                for item in job:
                    key, _, value = item.partition("=")
                    if key in BUDGET_KEYS:
                        assert OmegaConf.select(cfg, BUDGET_KEYS[key]) == int(value), item
                jobs += 1
    assert jobs >= len(commands)
