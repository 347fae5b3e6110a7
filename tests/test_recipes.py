"""The Hydra recipes end to end: every loss runs, bad combinations fail early, runs resume after
being killed, seeds repeat, sweeps run through submitit, a fresh clone starts from frame 0, and
each algorithm's update step does what its paper and TorchRL's examples do."""

from __future__ import annotations

import json
import math
import os
import re
import shutil
import signal
import subprocess
import sys
import textwrap
import time
from pathlib import Path
from types import SimpleNamespace

import numpy as np
import pytest
import torch
from hydra import compose, initialize_config_dir
from tensordict import TensorDict
from torchrl.data import Bounded, OneHot

from analysis import report
from recipes import dqn, sac, td3
from recipes.config import LOSSES
from recipes.environments import make_env
from recipes.loop import train

ROOT = Path(__file__).resolve().parents[1]
RECIPES = ROOT / "recipes"
BUILDERS = {"dqn": dqn.build, "sac": sac.build, "td3": td3.build}
PYTHON = sys.executable
ENV = {**os.environ, "RL_WARNINGS": "False", "OMP_NUM_THREADS": "1"}


def recipe(algo: str) -> list[str]:
    """The command that launches a recipe: the package's module, from the repository root."""
    return [PYTHON, "-m", f"recipes.{algo}"]


def tiny(algo: str, run_dir: Path, *overrides: str):
    """A composed config with a budget of a few hundred frames."""
    with initialize_config_dir(config_dir=str(RECIPES / "conf"), version_base="1.3"):
        return compose(
            config_name=algo,
            overrides=[
                f"+run_dir={run_dir}",
                f"collector.total_frames={200 if algo == 'dqn' else 150}",
                "collector.init_random_frames=50",
                "env.budget.cpu.log_every=50",
                "env.budget.cpu.eval_every=100",
                "env.budget.cpu.checkpoint_every=100",
                "logger.eval_episodes=1",
                "logger.progress=false",
                "optim.batch_size=16",
                "network.hidden=[16]",
                "network.num_bins=11",
                *(
                    []
                    if algo == "dqn"
                    else ["collector.frames_per_batch=25", "optim.updates_per_batch=5"]
                ),
                *overrides,
            ],
        )


CASES = [(algo, loss) for algo in ("dqn", "sac", "td3") for loss in LOSSES[algo]]


def short_episodes(algo: str, loss: str) -> list[str]:
    """BRC's first update waits for a trajectory to end: Pendulum's 200 steps exceed a tiny
    SAC or TD3 budget, so those runs cut episodes at 50 steps (CartPole's end by themselves)."""
    return ["env.max_episode_steps=50"] if loss == "brc" and algo != "dqn" else []


@pytest.mark.parametrize("algo,loss", CASES)
def test_every_loss_trains_and_logs(algo, loss, tmp_path):
    cfg = tiny(algo, tmp_path, f"loss={loss}", *short_episodes(algo, loss))
    metrics = train(cfg, algo, BUILDERS[algo])
    assert metrics["frames"] == cfg.collector.total_frames
    assert np.isfinite(metrics["eval/return"])
    scalars = tmp_path / "logs" / "scalars"
    logged = {str(p.relative_to(scalars))[:-4] for p in scalars.rglob("*.csv")}
    assert {"eval/return", "time/fps", "time/updates_per_second"} <= logged
    critic_loss = "train/loss" if algo == "dqn" else "train/loss_qvalue"
    assert critic_loss in logged
    # every method logs the range of its Bellman targets; all but MSE (which has no support)
    # log the support diagnostics too
    for key in ("target_min", "target_max"):
        assert f"train/{key}" in logged, key
    if loss != "mse":
        for key in (
            "v_min",
            "v_max",
            "projection_error",
            "truncated_mass",
            "out_of_range_fraction",
        ):
            assert f"train/{key}" in logged, key
    assert (tmp_path / "checkpoints" / "latest").is_file()
    info = json.loads((tmp_path / "run.json").read_text())
    assert (info["algo"], info["loss"]) == (algo, loss)


@pytest.mark.parametrize("algo,env", [
    ("dqn", ["env=minatar", "env.name=Breakout"]),
    ("dqn", ["env=minatar", "env.name=SpaceInvaders", "loss=c51"]),
    ("dqn", ["env=atari", "env.name=Pong", "env.max_episode_steps=200"]),
    ("sac", ["env=mujoco", "env.name=HalfCheetah-v5", "env.max_episode_steps=100"]),
    ("td3", ["env=dmc", "env.domain=finger", "env.task=spin", "env.max_episode_steps=100"]),
])
def test_every_environment_kind_runs(algo, env, tmp_path):
    kind = env[0].split("=")[1]
    cfg = tiny(algo, tmp_path, *env, "replay_buffer.size=1000")
    assert cfg.env.kind == ("gym" if kind == "mujoco" else kind)
    metrics = train(cfg, algo, BUILDERS[algo])
    assert np.isfinite(metrics["eval/return"])


@pytest.mark.parametrize("algo,options", [
    ("dqn", ["replay_buffer.prioritized=true"]),
    ("sac", ["replay_buffer.prioritized=true"]),
    ("td3", ["replay_buffer.prioritized=true"]),
    ("dqn", ["replay_buffer.storage=memmap", "logger.backend=tensorboard"]),
    ("dqn", ["collector.num_workers=2"]),
    ("dqn", ["dqn.double_dqn=true"]),
])
def test_collector_buffer_and_logger_options(algo, options, tmp_path):
    cfg = tiny(algo, tmp_path, *options)
    assert np.isfinite(train(cfg, algo, BUILDERS[algo])["eval/return"])


# every environment name the README lists, built and stepped (the kinds train above)
NAMED_ENVS = [
    *(("minatar", [f"env.name={game}"]) for game in
      ("Asterix", "Breakout", "Freeway", "Seaquest", "SpaceInvaders")),
    *(("mujoco", [f"env.name={name}-v5"]) for name in
      ("HalfCheetah", "Hopper", "Walker2d", "Ant", "Humanoid", "HumanoidStandup")),
    ("dmc", ["env.domain=fish", "env.task=swim"]),
    ("atari", ["env.name=Pong", "env.sticky_actions=0.25"]),
]


@pytest.mark.parametrize("kind,names", NAMED_ENVS, ids=lambda v: v if isinstance(v, str) else
                         "-".join(x.split("=")[1] for x in v))
def test_every_named_environment_builds_and_steps(kind, names, tmp_path):
    algo = "dqn" if kind in ("minatar", "atari") else "sac"
    cfg = tiny(algo, tmp_path, f"env={kind}", *names)
    env = make_env(cfg, train=True)
    try:
        rollout = env.rollout(5, break_when_any_done=False)
        assert rollout.numel() == 5
        assert torch.isfinite(rollout["next", "reward"].float()).all()
        if kind == "atari":  # Machado et al. 2018's sticky actions reach ALE
            assert _find_ale(env).getFloat("repeat_action_probability") == pytest.approx(0.25)
    finally:
        env.close()


def _find_ale(env):
    """The ALE interface under a TorchRL-transformed gymnasium Atari environment."""
    inner = env
    while not hasattr(inner, "_env"):
        inner = inner.base_env
    return inner._env.unwrapped.ale


def test_the_atari_protocol_is_mnih_et_als(tmp_path):
    """README's Atari protocol (Mnih et al. 2015), checked on the emulator: one agent step is 4
    ALE frames; a reset takes up to 30 no-op frames, not always the same number; observations
    are 4 stacked 84x84 uint8 frames; with the same seed and actions, the training rewards are
    the evaluation's raw scores clipped to [-1, 1], step for step (SpaceInvaders scores 5 to
    30 points an alien)."""
    cfg = tiny("dqn", tmp_path, "env=atari", "env.name=SpaceInvaders")
    rewards = {}
    for train_env in (True, False):
        env = make_env(cfg, train=train_env)
        try:
            ale = _find_ale(env)
            env.set_seed(5)
            starts = []
            for _ in range(6):
                env.reset()
                starts.append(ale.getEpisodeFrameNumber())
            assert all(0 <= f <= 30 for f in starts) and len(set(starts)) > 1, starts
            torch.manual_seed(5)
            actions = [env.action_spec.rand() for _ in range(400)]
            env.set_seed(5)
            td = env.reset()
            assert td["observation"].shape == (4, 84, 84)
            assert td["observation"].dtype == torch.uint8
            got = []
            for action in actions:
                td["action"] = action
                before = ale.getEpisodeFrameNumber()
                td = env.step(td)
                assert ale.getEpisodeFrameNumber() - before == 4
                got.append(td["next", "reward"].item())
                if td["next", "done"].item() or td["next", "terminated"].item():
                    break
                td = env.step_mdp(td)
            rewards[train_env] = torch.tensor(got)
        finally:
            env.close()
    raw, clipped = rewards[False], rewards[True]
    n = min(len(raw), len(clipped))
    assert raw[:n].max() > 1  # the game scored above 1 in the window
    torch.testing.assert_close(clipped[:n], raw[:n].clamp(-1.0, 1.0))


def test_a_run_without_its_buffer_in_the_checkpoint_refills_it_and_resumes(tmp_path):
    """``checkpoint.save_buffer=false``: no buffer in any checkpoint; the resumed run refills
    its buffer from the policy (no update until it holds a batch again) and finishes."""
    cfg = tiny("dqn", tmp_path, "checkpoint.save_buffer=false")
    first = train(cfg, "dqn", dqn.build)
    checkpoints = sorted((tmp_path / "checkpoints").glob("frames_*"))
    assert checkpoints and all(not (c / "buffer").exists() for c in checkpoints)
    longer = tiny("dqn", tmp_path, "checkpoint.save_buffer=false", "collector.total_frames=300")
    second = train(longer, "dqn", dqn.build)
    assert second["frames"] == 300
    # 100 new frames at one update per 4 frames (DQN's default), less the 16 frames (4 batches)
    # that refill the buffer to a batch of 16 before updates restart
    assert second["train/updates"] - first["train/updates"] == (100 - 16) // 4 + 1


@pytest.mark.parametrize("save_buffer", ["true", "false"])
def test_a_memmap_buffer_run_resumes_and_restarts(save_buffer, tmp_path):
    """``replay_buffer.storage=memmap`` (Atari's paper default): relaunching a run, to resume
    it or to restart one killed before its first checkpoint, maps its buffer over the scratch
    files the earlier start left (TorchRL refused: "step_count.memmap already exists")."""
    options = ("replay_buffer.storage=memmap", f"checkpoint.save_buffer={save_buffer}")
    first = train(tiny("dqn", tmp_path, *options), "dqn", dqn.build)
    assert first["frames"] == 200 and (tmp_path / "buffer").is_dir()
    longer = tiny("dqn", tmp_path, *options, "collector.total_frames=300")
    assert train(longer, "dqn", dqn.build)["frames"] == 300
    shutil.rmtree(tmp_path / "checkpoints")  # a start killed before its first checkpoint
    for log in tmp_path.rglob("*.csv"):
        log.unlink()
    assert train(longer, "dqn", dqn.build)["frames"] == 300


INVALID = [
    ("sac", "loss=c51", "loss=c51 is not available in the sac recipe; valid choices: mse,"),
    ("td3", "loss=c51", "valid choices: mse, hl_gauss, ahl_gauss"),
    ("dqn", "env=pendulum", "the dqn recipe needs discrete actions: env=cartpole, minatar, atari"),
    ("sac", "env=minatar", "the sac recipe needs continuous actions: env=pendulum, mujoco, dmc"),
    ("sac", "preset=huge", "preset=huge is unknown; valid choices: cpu, paper"),
    ("dqn", "collector.num_envs=3", "collector.frames_per_batch=4 must be a positive multiple of "
     "collector.num_envs x collector.num_workers = 3 x 1 = 3"),
    ("sac", "collector.env_batching=threads",
     "collector.env_batching=threads is unknown; valid choices: parallel, serial"),
    ("dqn", "replay_buffer.size=8", "replay_buffer.size=8 is smaller than optim.batch_size=16"),
    # no GPU here: refused before any environment starts, naming the option and what it needs
    ("td3", "compile.cudagraphs=true",
     "compile.cudagraphs=true needs the update on a CUDA device: set device=cuda"),
    # a period of 0 divided by zero once training ran; no episode logged NaN returns; keep=-1
    # deleted the checkpoint just written, keep=0 kept all of them
    ("dqn", "env.budget.cpu.eval_every=0", "env.budget.cpu.eval_every=0 must be an integer >= 1"),
    ("sac", "env.budget.cpu.checkpoint_every=-5",
     "env.budget.cpu.checkpoint_every=-5 must be an integer >= 1"),
    ("dqn", "env.budget.cpu.target_update_every=0",
     "env.budget.cpu.target_update_every=0 must be an integer >= 1"),
    ("td3", "td3.policy_delay=0", "td3.policy_delay=0 must be an integer >= 1"),
    ("sac", "logger.eval_episodes=0", "logger.eval_episodes=0 must be an integer >= 1"),
    ("dqn", "checkpoint.keep=-1", "checkpoint.keep=-1 must be an integer >= 1"),
    ("dqn", "checkpoint.keep=0", "checkpoint.keep=0 must be an integer >= 1"),
    # TorchRL's collector rounds the total up to whole batches (here 175 frames of 160)
    ("sac", "collector.total_frames=160",
     "collector.total_frames=160 is not a multiple of collector.frames_per_batch=25: TorchRL's "
     "collector would run to 175 frames"),
    ("dqn", "replay_buffer.storage=disk",
     "replay_buffer.storage=disk is unknown; valid choices: tensor, memmap"),
    ("dqn", "logger.backend=mlflow",
     "logger.backend=mlflow is unknown; valid choices: csv, tensorboard, wandb"),
    # whole numbers only (int() truncated 0.5 updates per batch to 0: a run that never
    # updated), a batch of at least one transition, devices and compile modes that exist
    ("dqn", "optim.updates_per_batch=0.5", "optim.updates_per_batch=0.5 must be an integer >= 0"),
    ("sac", "collector.frames_per_batch=50.5",
     "collector.frames_per_batch=50.5 must be a positive integer"),
    ("dqn", "optim.batch_size=0", "optim.batch_size=0 must be a positive integer"),
    ("td3", "collector.init_random_frames=-1",
     "collector.init_random_frames=-1 must be an integer >= 0"),
    ("dqn", "device=gpu",
     "device=gpu is not a device; valid choices: auto, cpu, cuda, cuda:<index>"),
    ("sac", "compile.mode=bogus", "compile.mode=bogus is unknown; valid choices: default,"),
    # a negative clip shifted every target action by it; alpha_init=0 failed in log(); C51 on
    # decreasing atoms projected silently wrong
    ("td3", "td3.noise_clip=-0.5", "td3.noise_clip=-0.5 must be a number >= 0"),
    ("td3", "td3.policy_noise=-0.2", "td3.policy_noise=-0.2 must be a number >= 0"),
    ("sac", "sac.alpha_init=0", "sac.alpha_init=0 must be a number > 0"),
    ("sac", "sac.scale_lb=0", "sac.scale_lb=0 must be a finite number > 0"),
    ("sac", "loss=simba_v2 loss.support.symlog=true",
     "loss.support.symlog=true does not go with loss=simba_v2"),
    ("dqn", "loss=brc loss.support.symlog=true",
     "loss.support.symlog=true does not go with loss=brc"),
    ("sac", "sac.scale_lb=inf", "sac.scale_lb=inf must be a finite number > 0"),

]


@pytest.mark.parametrize("algo,override,message", INVALID)
def test_invalid_combinations_fail_before_any_environment(algo, override, message, tmp_path):
    cfg = tiny(algo, tmp_path, *override.split())
    with pytest.raises(ValueError) as error:
        train(cfg, algo, BUILDERS[algo])
    assert message in str(error.value)
    assert not (tmp_path / "run.json").exists()  # nothing ran


@pytest.mark.parametrize("scale_lb", [0.1, 0.3])
def test_the_sac_policy_std_stops_at_sac_scale_lb(scale_lb, tmp_path):
    """The tanh-Gaussian's standard deviation is never below ``sac.scale_lb`` and reaches it
    when the network pushes it down (the setting was not passed: the extractor's 1e-4 always;
    TorchRL's sota SAC uses 0.1). The last layer's scale outputs are driven to -1e4."""
    cfg = tiny("sac", tmp_path, f"sac.scale_lb={scale_lb}")
    env = make_env(cfg, train=False)
    try:
        agent = sac.build(cfg, env, torch.device("cpu"))
        td = env.reset()
    finally:
        env.close()
    actor = agent.loss.actor_network
    last = [m for m in actor.modules() if isinstance(m, torch.nn.Linear)][-1]
    half = last.out_features // 2
    with torch.no_grad():
        scale = actor(td.clone())["scale"]
        assert (scale >= scale_lb).all()
        last.weight[half:] = 0.0
        last.bias[half:] = -1e4
        scale = actor(td.clone())["scale"]
    torch.testing.assert_close(scale, torch.full_like(scale, scale_lb))


@pytest.mark.parametrize("algo,env", [("td3", ["env=dmc"]),
                                      ("sac", ["env=mujoco", "env.name=Hopper-v5"])])
def test_mujoco_warnings_become_python_warnings_not_a_log_file_in_the_cwd(algo, env,
                                                                          monkeypatch, tmp_path):
    """Building a DMControl or Gymnasium MuJoCo environment routes MuJoCo's warnings through
    ``warnings``: MuJoCo's default handler appended them to ``MUJOCO_LOG.TXT`` in the working
    directory (the checkout, a SLURM job's submit directory), dm_control's to absl's log. A
    model with a deprecated compiler attribute makes MuJoCo warn."""
    import mujoco

    monkeypatch.chdir(tmp_path)
    make_env(tiny(algo, tmp_path, *env), train=False).close()
    xml = ('<mujoco><compiler settotalmass="1"/><worldbody><body><freejoint/><geom size="1"/>'
           "</body></worldbody></mujoco>")
    with pytest.warns(RuntimeWarning, match="MuJoCo: compiler attribute 'settotalmass'"):
        mujoco.MjModel.from_xml_string(xml)
    assert not (tmp_path / "MUJOCO_LOG.TXT").exists()


@pytest.mark.parametrize("algo,kind", [("sac", "pendulum"), ("dqn", "cartpole")])
def test_reward_scale_multiplies_training_rewards_only(algo, kind, tmp_path):
    """README: ``env.reward_scale=100`` multiplies the training rewards; the evaluation
    environment reports raw returns. The same seed and actions in both: training rewards are
    100 times the evaluation's, step for step."""
    cfg = tiny(algo, tmp_path, f"env={kind}", "env.reward_scale=100")
    rewards = {}
    for train_env in (True, False):
        env = make_env(cfg, train=train_env)
        env.set_seed(3)
        torch.manual_seed(3)
        actions = [env.action_spec.rand() for _ in range(20)]
        td = env.reset()
        got = []
        for action in actions:
            td["action"] = action
            td = env.step(td)
            got.append(td["next", "reward"].clone())
            td = env.step_mdp(td)
            if td.get("done", torch.zeros(1, dtype=torch.bool)).any():
                break
        env.close()
        rewards[train_env] = torch.stack(got).float()
    assert rewards[False].abs().sum() > 0
    torch.testing.assert_close(rewards[True], 100 * rewards[False])


@pytest.mark.parametrize("steps", [80, 500])
def test_max_episode_steps_sets_the_episode_length_both_ways(steps, tmp_path):
    """``env.max_episode_steps`` longer than Gymnasium's registered limit (Pendulum's 200)
    lengthens episodes (it was ignored), and a shorter one shortens them."""
    cfg = tiny("sac", tmp_path, f"env.max_episode_steps={steps}")
    env = make_env(cfg, train=False)
    rollout = env.rollout(700, break_when_any_done=True)
    env.close()
    assert rollout.shape == (steps,) and rollout["next", "truncated"][-1].item()


def test_wandb_gets_the_project_and_the_config(monkeypatch, tmp_path):
    """``logger.backend=wandb`` (wandb is not installed here: TorchRL's WandbLogger is
    replaced by a stub that records what it is given): ``logger.project`` and the resolved
    config reach it through TorchRL's ``get_logger`` (they were dropped: it forwards
    ``wandb_kwargs`` only)."""
    import torchrl.record.loggers.utils as loggers

    from recipes.logs import make_logger

    seen = {}

    class Stub:
        def __init__(self, **kwargs):
            seen.update(kwargs)

    monkeypatch.setattr(loggers, "WandbLogger", Stub)
    cfg = tiny("sac", tmp_path, "logger.backend=wandb", "logger.project=my-project")
    make_logger(cfg, tmp_path)
    assert seen["project"] == "my-project"
    assert seen["config"]["optim"]["batch_size"] == 16 and seen["config"]["loss"]["name"]
    assert seen["log_dir"] == str(tmp_path)


def test_a_resumed_run_continues_its_wandb_run(monkeypatch, tmp_path):
    """A W&B run resumed from its checkpoint (a requeued SLURM job) logs into the W&B run it
    started, through TorchRL's logger state (``get_logger(state_dict=)``: the saved id, with
    ``resume="must"``); a new run directory starts a new one. wandb is not installed here: a
    stub in its place makes an id when given none, as ``wandb.init`` does, and records every
    ``wandb.init`` keyword and logged step."""
    import itertools

    import torchrl.record.loggers.utils as loggers

    made, ids = [], itertools.count()

    class Stub:
        def __init__(self, log_dir, exp_name, **kwargs):
            self.id = kwargs.get("id") or f"run{next(ids)}"
            self.log_dir, self.exp_name, self.steps = log_dir, exp_name, []
            made.append((kwargs, self))

        def log_scalar(self, name, value, step=None):
            self.steps.append(step)

        def state_dict(self):
            return {"exp_name": self.exp_name, "log_dir": self.log_dir,
                    "local": {"id": self.id, "step_registry": {}}}

        def load_state_dict(self, state):
            assert state["local"]["id"] == self.id
            self.loaded = state

    monkeypatch.setattr(loggers, "WandbLogger", Stub)
    first = tmp_path / "a"

    def session(frames, *overrides, run_dir=first):
        cfg = tiny("sac", run_dir, f"collector.total_frames={frames}", *overrides)
        train(cfg, "sac", sac.build)

    session(150, "logger.backend=wandb")
    session(300, "logger.backend=wandb")
    session(450, "logger.backend=csv")  # a session on another backend keeps the W&B state
    session(600, "logger.backend=wandb")
    session(750, "logger.backend=wandb", "logger.project=elsewhere")
    session(150, "logger.backend=wandb", run_dir=tmp_path / "b")
    (kw0, run0), (kw1, run1), (kw3, run3), (kw4, run4), (kw5, run5) = made
    assert "id" not in kw0 and kw1["id"] == kw3["id"] == run0.id == "run0"
    assert kw1["resume"] == kw3["resume"] == "must" and run1.log_dir == str(first)
    assert run1.loaded["log_dir"] == str(first) and "project" not in run1.loaded
    assert min(s for s in run1.steps if s is not None) > max(run0.steps)  # it went on
    assert min(s for s in run3.steps if s is not None) > 450
    # another project: the saved run is not there (resume="must" would fail), a new one
    assert "id" not in kw4 and kw4["project"] == "elsewhere" and run4.id == "run1"
    assert "id" not in kw5 and run5.id == "run2"  # a new run directory, a new W&B run


@pytest.mark.parametrize(
    "overrides,message",
    [
        (["loss.v_min=10"], "loss.v_min=10 must be below loss.v_max=10.0 (C51's atoms)"),
        (["network.num_bins=1"], "loss.num_atoms=1 must be an integer >= 2"),
    ],
)
def test_c51s_atoms_are_checked_before_any_environment(overrides, message, tmp_path):
    cfg = tiny("dqn", tmp_path, "loss=c51", *overrides)
    with pytest.raises(ValueError, match=re.escape(message)):
        train(cfg, "dqn", dqn.build)
    assert not (tmp_path / "run.json").exists()


@pytest.mark.parametrize("loss", ["simba_v2", "brc"])
def test_reward_scaling_resumes_with_another_number_of_workers(loss, tmp_path):
    """SimbaV2's running return has one entry per environment, BRC one trajectory in progress
    per environment; a resume may change collector.num_workers (SimbaV2 crashed loading a
    size-1 running return into a size-2 one)."""
    short = short_episodes("sac", loss)
    first = train(tiny("sac", tmp_path, f"loss={loss}", *short), "sac", sac.build)
    longer = tiny("sac", tmp_path, f"loss={loss}", "collector.num_workers=5",
                  "collector.total_frames=300", *short)
    assert train(longer, "sac", sac.build)["frames"] == 300 > first["frames"]


def test_brc_reads_sacs_temperature_and_target_entropy_through_the_recipe(tmp_path, monkeypatch):
    """``loss=brc`` in the SAC recipe: ``learn`` hands the loss to the normalisation before
    every update, so each update's temperature is exactly the loss's ``exp(log_alpha)`` at that
    moment and the target entropy the loss's (Pendulum: one action, -1); G comes from
    Pendulum's finished 200-step trajectories (rewards in [-16.3, 0], so
    0 < G <= 16.3 / (1 - gamma))."""
    from torchrl_ahl.rewards import BRCReturnNormalization

    seen = []
    track = BRCReturnNormalization.track

    def recorded(self, loss):
        track(self, loss)
        seen.append((loss.log_alpha.item(), self.temperature.item(), loss.target_entropy.item()))

    monkeypatch.setattr(BRCReturnNormalization, "track", recorded)
    cfg = tiny("sac", tmp_path, "loss=brc", "collector.total_frames=400")
    train(cfg, "sac", sac.build)
    latest = (tmp_path / "checkpoints" / "latest").read_text().strip()
    state = torch.load(tmp_path / "checkpoints" / latest / "state.pt", weights_only=False)
    assert len(seen) == state["updates"] > 0
    assert len({log_alpha for log_alpha, _, _ in seen}) > 1  # alpha moved during the run
    for log_alpha, temperature, target_entropy in seen:
        # exp of the float32 parameter, to float32's rounding (2^-23)
        assert temperature == pytest.approx(math.exp(log_alpha), rel=2**-23)
        assert target_entropy == -1.0
    stats = state["reward_scaling"]
    largest = max(stats["return_max"].item(), abs(stats["return_min"].item()))
    assert 0 < largest <= 16.3 / (1 - cfg.optim.gamma)


def test_brc_resumes_the_statistics_its_checkpoint_holds(tmp_path):
    """A resumed ``loss=brc`` run goes on from the saved G: a checkpoint whose statistics are
    set (by hand) to a G no Pendulum return reaches keeps it through the resumed run, and the
    run is ready at once (learning from its first batch, before any new episode ends)."""
    short = ["env.max_episode_steps=50"]
    train(tiny("sac", tmp_path, "loss=brc", *short), "sac", sac.build)
    latest = (tmp_path / "checkpoints" / "latest").read_text().strip()
    path = tmp_path / "checkpoints" / latest / "state.pt"
    state = torch.load(path, weights_only=False)
    state["reward_scaling"]["return_max"].fill_(1e6)
    torch.save(state, path)
    frames, updates = state["frames"], state["updates"]
    longer = tiny("sac", tmp_path, "loss=brc", "collector.total_frames=200", *short)
    train(longer, "sac", sac.build)
    latest = (tmp_path / "checkpoints" / "latest").read_text().strip()
    resumed = torch.load(tmp_path / "checkpoints" / latest / "state.pt", weights_only=False)
    assert resumed["reward_scaling"]["return_max"].item() == 1e6
    # every batch after the resume learned: 5 updates per 25 frames
    assert resumed["updates"] - updates == 5 * (200 - frames) // 25 > 0


def test_brc_makes_its_first_update_once_a_trajectory_has_ended(tmp_path, capsys):
    """Pendulum's first trajectory ends at frame 200, in the 8th batch of 25 frames: batches 8
    to 12 learn (5 updates each, 25 in all), where HL-Gauss learns from the 2nd batch on (once
    50 random frames are in: 11 batches, 55 updates). The wait is said once, when it starts."""
    updates, said = {}, {}
    for loss in ("brc", "hl_gauss"):
        run = tmp_path / loss
        train(tiny("sac", run, f"loss={loss}", "collector.total_frames=300"), "sac", sac.build)
        said[loss] = capsys.readouterr().out.count("no update until an episode has ended")
        latest = (run / "checkpoints" / "latest").read_text().strip()
        updates[loss] = torch.load(run / "checkpoints" / latest / "state.pt",
                                   weights_only=False)["updates"]
    assert updates == {"brc": 25, "hl_gauss": 55}
    assert said == {"brc": 1, "hl_gauss": 0}


@pytest.mark.skipif(torch.cuda.is_available(), reason="needs a machine without CUDA")
def test_device_cuda_without_cuda_fails_before_any_environment(tmp_path):
    cfg = tiny("dqn", tmp_path, "device=cuda")
    with pytest.raises(ValueError, match="device=cuda needs CUDA, which this machine does not"):
        train(cfg, "dqn", BUILDERS["dqn"])
    assert not (tmp_path / "run.json").exists()


@pytest.mark.parametrize("as_file", [False, True])
def test_an_invalid_command_line_fails_with_the_accepted_values(as_file, tmp_path):
    """From the command line too, as the package's module from the repository root and as a
    file from anywhere else."""
    algo, override, message = INVALID[2] if as_file else INVALID[0]
    command = [PYTHON, str(RECIPES / f"{algo}.py")] if as_file else recipe(algo)
    result = subprocess.run(
        [*command, override, f"hydra.run.dir={tmp_path}"],
        cwd=tmp_path if as_file else ROOT,
        capture_output=True,
        text=True,
        env=ENV,
        timeout=300,
    )
    assert result.returncode != 0
    assert message in result.stderr
    assert not (tmp_path / "run.json").exists()


def test_training_leaves_denormal_floats_representable(tmp_path):
    """``train`` flushes denormals while it runs; the flag is process-wide, so it must be off
    again afterwards (Hypothesis, among others, refuses to run under flush-to-zero)."""
    train(tiny("dqn", tmp_path), "dqn", BUILDERS["dqn"])
    tiny_float = torch.tensor(1e-40) * torch.tensor(1.0)  # a float32 subnormal
    assert tiny_float.item() != 0.0


def test_simba_v2_scaling_sees_every_frame_once_and_resumes(tmp_path):
    """``loss=simba_v2``: the reward statistics are saved with each checkpoint and a resumed run
    goes on from them: one running return per collected frame, none counted twice."""
    def scaling_state():
        latest = (tmp_path / "checkpoints" / "latest").read_text().strip()
        state = torch.load(tmp_path / "checkpoints" / latest / "state.pt", weights_only=False)
        return state["reward_scaling"]

    train(tiny("dqn", tmp_path, "loss=simba_v2"), "dqn", BUILDERS["dqn"])
    first = scaling_state()
    assert first["count"].item() == pytest.approx(200 + 1e-4)
    assert first["return_max"].item() > 1.0  # CartPole: +1 a step, returns beyond one reward
    train(tiny("dqn", tmp_path, "loss=simba_v2", "collector.total_frames=300"), "dqn",
          BUILDERS["dqn"])
    assert scaling_state()["count"].item() == pytest.approx(300 + 1e-4)


def test_two_sided_first_batch_override_places_the_interval_on_the_targets(tmp_path):
    """``loss=two_sided loss.support.initial=first_batch`` through the recipe: with rewards
    x0.01 every CartPole target is ``0.01 + gamma * Q`` with ``Q`` at least the lowest centre
    ``c_1``, hence above ``c_1``: the lower end never grows, and before ``patience`` updates
    never shrinks. So it stays at -1 from ``[-1, 1]``; placed on the first batch it stays where
    it was placed, margin bins (23% of the first targets' spread at 11 bins) below their
    minimum. Those targets bootstrap an untrained critic, whose decoded values lie near 0, well
    inside [-1, 1], so the placed end lies above -1 for the whole run."""
    lows = {}
    for initial in ("interval", "first_batch"):
        run = tmp_path / initial
        cfg = tiny("dqn", run, "loss=two_sided", "env.reward_scale=0.01",
                   f"loss.support.initial={initial}")
        train(cfg, "dqn", BUILDERS["dqn"])
        rows = (run / "logs" / "scalars" / "train" / "v_min.csv").read_text().splitlines()
        lows[initial] = [float(r.split(",")[1]) for r in rows]
    assert lows["interval"] and set(lows["interval"]) == {-1.0}
    assert lows["first_batch"] and all(v > -1.0 for v in lows["first_batch"])


def test_logs_without_checkpoints_mark_a_run_complete_or_are_restarted(tmp_path):
    """A study's committed logs restored into a fresh checkout (no checkpoints): a run whose last
    evaluation is at the budget's end is not rerun; one whose logs stop short starts again from
    frame 0 with its old rows dropped, so no curve holds a step twice."""
    cfg = tiny("dqn", tmp_path)
    final = train(cfg, "dqn", BUILDERS["dqn"])["eval/return"]
    # relaunched with its checkpoint: not rerun, and it still returns its final return (what
    # a Hydra sweeper optimising the return reads), as logged
    assert train(cfg, "dqn", BUILDERS["dqn"]) == {"frames": 200, "eval/return": final}
    shutil.rmtree(tmp_path / "checkpoints")
    curve = (tmp_path / "logs" / "scalars" / "eval" / "return.csv").read_text()
    last = float(curve.splitlines()[-1].split(",")[1])
    assert train(cfg, "dqn", BUILDERS["dqn"]) == {"frames": 200, "eval/return": last}
    assert last == pytest.approx(final)
    assert (tmp_path / "logs" / "scalars" / "eval" / "return.csv").read_text() == curve
    assert not (tmp_path / "checkpoints").exists() or not any((tmp_path / "checkpoints").iterdir())

    longer = tiny("dqn", tmp_path, "collector.total_frames=300")
    assert train(longer, "dqn", BUILDERS["dqn"])["frames"] == 300
    steps = [int(float(r.split(",")[0])) for r in
             (tmp_path / "logs" / "scalars" / "eval" / "return.csv").read_text().splitlines()]
    assert steps == sorted(set(steps)) and steps[-1] == 300


def test_same_seed_repeats(tmp_path):
    """Relaunching a command with the same seed repeats the run up to float rounding: CPU
    reductions are not bitwise repeatable across processes (about 1e-7 relative per op), and
    the difference grows with the updates (measured up to 1.1e-5 relative after 1,500 frames),
    so 1e-3 here; another seed differs by more than 1e-2."""
    curves = {}
    for name, seed in (("a", 3), ("b", 3), ("c", 4)):
        subprocess.run(
            [
                *recipe("dqn"),
                f"hydra.run.dir={tmp_path / name}",
                f"seed={seed}",
                "collector.total_frames=1500",
                "env.budget.cpu.log_every=500",
                "env.budget.cpu.eval_every=1500",
                "logger.progress=false",
                "logger.eval_episodes=2",
            ],
            check=True,
            capture_output=True,
            cwd=ROOT,
            env=ENV,
            timeout=600,
        )
        curves[name] = {
            key: report.read_scalar(tmp_path / name, key)[1]
            for key in ("train/loss", "train/v_max", "train/return", "eval/return")
        }
    for key, values in curves["a"].items():
        np.testing.assert_allclose(values, curves["b"][key], rtol=1e-3, err_msg=key)
    assert not np.allclose(curves["a"]["train/loss"], curves["c"]["train/loss"], rtol=1e-2)


def _wait_for_checkpoint(run_dir: Path, proc: subprocess.Popen, min_frames: int, timeout: float):
    pointer = run_dir / "checkpoints" / "latest"
    deadline = time.time() + timeout
    while time.time() < deadline:
        assert proc.poll() is None, proc.stdout.read()
        if pointer.is_file():
            frames = int(pointer.read_text().strip().split("_")[1])
            if frames >= min_frames:
                return frames
        time.sleep(0.2)
    raise TimeoutError("no checkpoint written")


@pytest.mark.parametrize("sig", [signal.SIGKILL, signal.SIGTERM])
def test_killed_run_resumes_from_its_checkpoint(sig, tmp_path):
    command = [
        *recipe("dqn"),
        f"hydra.run.dir={tmp_path}",
        "collector.total_frames=4000",
        "collector.init_random_frames=200",
        "env.budget.cpu.checkpoint_every=500",
        "env.budget.cpu.log_every=500",
        "env.budget.cpu.eval_every=100000",
        "logger.progress=false",
        "logger.eval_episodes=1",
        "network.hidden=[32]",
    ]
    proc = subprocess.Popen(
        command, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True, env=ENV, cwd=ROOT
    )
    _wait_for_checkpoint(tmp_path, proc, 1000, timeout=600)
    proc.send_signal(sig)
    output = proc.communicate(timeout=300)[0]
    pointer = (tmp_path / "checkpoints" / "latest").read_text().strip()
    saved = int(pointer.split("_")[1])
    if sig == signal.SIGTERM:
        assert f"checkpoint written at {saved} frames" in output
    assert saved < 4000
    resumed = subprocess.run(
        command, capture_output=True, text=True, env=ENV, cwd=ROOT, timeout=900
    )
    assert resumed.returncode == 0, resumed.stderr[-3000:]
    assert f"at {saved} frames" in resumed.stdout
    final = int((tmp_path / "checkpoints" / "latest").read_text().strip().split("_")[1])
    assert final == 4000
    # the curves continue from the saved frame without duplicated or missing steps
    steps = [
        int(line.split(",")[0])
        for line in (tmp_path / "logs" / "scalars" / "train" / "updates.csv")
        .read_text()
        .splitlines()
    ]
    assert steps == list(range(500, 4001, 500))



@pytest.mark.parametrize("workers", ["collector.num_workers=2", "collector.num_envs=2"])
def test_a_signal_to_the_whole_process_group_still_checkpoints_and_exits_cleanly(workers, tmp_path):
    """SLURM's scancel, time limit and preemption warning signal every process of the job: the
    collector's worker processes (MultiSyncCollector's, ParallelEnv's) die at once, and the run
    must still write its checkpoint, exit with 0 (so that a preemption handler can requeue it)
    and resume from there."""
    command = [
        *recipe("dqn"),
        f"hydra.run.dir={tmp_path}",
        workers,
        "collector.frames_per_batch=8",
        "collector.total_frames=1600",
        "collector.init_random_frames=200",
        "env.budget.cpu.checkpoint_every=400",
        "env.budget.cpu.log_every=400",
        "env.budget.cpu.eval_every=100000",
        "logger.progress=false",
        "logger.eval_episodes=1",
        "network.hidden=[32]",
    ]
    # PYTHONFAULTHANDLER: a SIGABRT makes the run dump every thread's traceback from C, even
    # where its Python signal handler never ran
    proc = subprocess.Popen(command, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True,
                            env={**ENV, "PYTHONFAULTHANDLER": "1"}, cwd=ROOT,
                            start_new_session=True)
    _wait_for_checkpoint(tmp_path, proc, 400, timeout=600)
    os.killpg(proc.pid, signal.SIGTERM)
    try:
        output = proc.communicate(timeout=300)[0]
    except subprocess.TimeoutExpired:  # report what it printed and where it hangs
        os.kill(proc.pid, signal.SIGABRT)
        time.sleep(5)
        os.killpg(proc.pid, signal.SIGKILL)
        pytest.fail(f"no exit 300 s after SIGTERM; its output:\n{proc.communicate()[0][-6000:]}")
    assert proc.returncode == 0, output[-3000:]
    saved = int((tmp_path / "checkpoints" / "latest").read_text().strip().split("_")[1])
    assert f"SIGTERM: checkpoint written at {saved} frames" in output
    assert 400 <= saved < 1600
    resumed = subprocess.run(command, capture_output=True, text=True, env=ENV, cwd=ROOT,
                             timeout=900)
    assert resumed.returncode == 0, resumed.stderr[-3000:]
    assert f"at {saved} frames" in resumed.stdout
    assert (tmp_path / "checkpoints" / "latest").read_text().strip() == "frames_000000001600"


def test_a_resume_with_other_settings_is_refused_before_any_work(tmp_path):
    """A relaunch into the same run directory with another learning rate or support setting
    is refused, naming each change with both values, before anything is written (it resumed,
    mixing the two, and run.json recorded the new ones); a longer run with other logging
    resumes."""
    train(tiny("dqn", tmp_path), "dqn", dqn.build)
    info = (tmp_path / "run.json").read_text()
    changed = tiny("dqn", tmp_path, "collector.total_frames=300", "optim.lr=0.01",
                   "loss.support.lr=0.003")
    with pytest.raises(ValueError) as error:
        train(changed, "dqn", dqn.build)
    message = str(error.value)
    assert "optim.lr=0.01 (the run has 0.00025)" in message
    assert "loss.support.lr=0.003 (the run has 0.01)" in message
    assert "total_frames" not in message
    assert (tmp_path / "run.json").read_text() == info
    longer = tiny("dqn", tmp_path, "collector.total_frames=300", "env.budget.cpu.log_every=100",
                  "logger.progress=true")
    assert train(longer, "dqn", dqn.build)["frames"] == 300


def test_relaunching_a_finished_run_builds_nothing(monkeypatch, tmp_path):
    """A finished run relaunched returns its final metrics from the checkpoint and its logs,
    without building environments, networks or the replay buffer (for Atari's paper budget:
    56 GB of buffer loaded only to print "already complete")."""
    import recipes.loop as loop

    first = train(tiny("dqn", tmp_path), "dqn", dqn.build)

    def refused(*args, **kwargs):
        raise AssertionError("built for a finished run")

    for name in ("make_env", "make_replay_buffer", "make_logger"):
        monkeypatch.setattr(loop, name, refused)
    again = train(tiny("dqn", tmp_path), "dqn", refused)
    assert again["frames"] == 200 and again["eval/return"] == first["eval/return"]


def test_a_watchdog_checkpoint_leaves_nothing_of_its_batch_undone(tmp_path):
    """The watchdog checkpoints a run blocked handing its weights to the workers after a
    signal: by then that batch's log and evaluation are written (they were not, and the
    resumed run skipped them for good: no evaluation at 16 frames)."""
    script = textwrap.dedent(f"""
        import os, signal, time
        from hydra import compose, initialize_config_dir
        import recipes.loop as loop
        from recipes import dqn
        from recipes.checkpointing import GracefulExit

        GracefulExit.grace_s = 1.0
        real = loop.make_collector

        def patched(*args, **kwargs):
            collector = real(*args, **kwargs)
            calls = []
            def blocked(*a, **k):  # at 16 frames: a signal, then a hand-over that never ends
                calls.append(1)
                if len(calls) == 4:
                    os.kill(os.getpid(), signal.SIGTERM)
                    time.sleep(60)
            collector.update_policy_weights_ = blocked
            return collector

        loop.make_collector = patched
        with initialize_config_dir(config_dir={str(RECIPES / "conf")!r}, version_base="1.3"):
            cfg = compose(config_name="dqn", overrides=[
                "+run_dir={tmp_path}", "collector.total_frames=32",
                "collector.init_random_frames=4", "optim.batch_size=4",
                "env.budget.cpu.log_every=8", "env.budget.cpu.eval_every=16",
                "env.budget.cpu.checkpoint_every=100", "logger.eval_episodes=1",
                "logger.progress=false", "network.hidden=[16]", "network.num_bins=11"])
        loop.train(cfg, "dqn", dqn.build)
        print("not stopped", flush=True)
    """)
    result = subprocess.run([PYTHON, "-c", script], cwd=ROOT, env=ENV, capture_output=True,
                            text=True, timeout=300)
    assert result.returncode == 0, (result.stdout + result.stderr)[-3000:]
    assert "not stopped" not in result.stdout
    assert (tmp_path / "checkpoints" / "latest").read_text().strip() == "frames_000000000016"
    resumed = tiny("dqn", tmp_path, "collector.total_frames=32", "collector.init_random_frames=4",
                   "optim.batch_size=4", "env.budget.cpu.log_every=8",
                   "env.budget.cpu.eval_every=16", "env.budget.cpu.checkpoint_every=100")
    train(resumed, "dqn", dqn.build)
    assert _steps(tmp_path, "eval/return") == [16, 32]
    assert _steps(tmp_path, "train/updates") == [8, 16, 24, 32]


def test_sigterm_stops_a_basic_launcher_sweep_after_its_checkpoint(tmp_path):
    """Hydra's default launcher runs a sweep's jobs one after the other in one process: a
    SIGTERM checkpoints the running job and ends the process with 0; the next job never
    starts (it used to, one signal per job)."""
    command = [
        *recipe("dqn"), "-m", "seed=0,1", f"hydra.sweep.dir={tmp_path}",
        "collector.total_frames=4000", "collector.init_random_frames=200",
        "env.budget.cpu.checkpoint_every=500", "env.budget.cpu.log_every=500",
        "env.budget.cpu.eval_every=100000", "logger.progress=false", "logger.eval_episodes=1",
        "network.hidden=[32]",
    ]
    proc = subprocess.Popen(
        command, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True, env=ENV, cwd=ROOT
    )
    first = tmp_path / "CartPole-v1" / "ahl_gauss" / "seed0"
    _wait_for_checkpoint(first, proc, 500, timeout=600)
    proc.send_signal(signal.SIGTERM)
    output = proc.communicate(timeout=300)[0]
    assert proc.returncode == 0, output[-3000:]
    saved = int((first / "checkpoints" / "latest").read_text().strip().split("_")[1])
    assert f"SIGTERM: checkpoint written at {saved} frames" in output and saved < 4000
    assert not (tmp_path / "CartPole-v1" / "ahl_gauss" / "seed1").exists(), output[-3000:]


def test_an_error_in_the_loop_puts_the_signal_handlers_back(monkeypatch, tmp_path):
    """An exception while training propagates after the collector is shut down and the
    loop's SIGTERM handler removed (it stayed installed: a later SIGTERM to the process that
    called train was swallowed)."""
    import recipes.loop as loop

    before = signal.getsignal(signal.SIGTERM)

    def broken(*args, **kwargs):
        raise RuntimeError("an update that fails")

    monkeypatch.setattr(loop, "learn", broken)
    with pytest.raises(RuntimeError, match="an update that fails"):
        train(tiny("dqn", tmp_path), "dqn", dqn.build)
    assert signal.getsignal(signal.SIGTERM) is before


def composed(algo: str, *overrides: str):
    """The recipe's config as its command line would compose it."""
    with initialize_config_dir(config_dir=str(RECIPES / "conf"), version_base="1.3"):
        return compose(config_name=algo, overrides=list(overrides))


def test_only_the_resumable_settings_may_change_on_a_resume(tmp_path):
    """Each pattern of ``RESUMABLE_CHANGES`` against keys it covers and keys it must not (a
    prefix that is not a section, a budget entry that changes what is trained)."""
    from recipes.loop import check_resumable, resumable_config

    cfg = composed("sac")
    saved = resumable_config(cfg)
    allowed = {
        "collector.total_frames": 1,
        "compile.mode": "max-autotune",
        "logger.backend": "csv",
        "env.budget.cpu.total_frames": 1,
        "env.budget.paper.eval_every": 1,
    }
    check_resumable({**saved, **{k: f"{v}x" for k, v in allowed.items()}}, cfg, tmp_path)
    refused = ["optim.lr", "loss.support.num_bins", "env.budget.cpu.buffer_size",
               "collector.total_frames_per_batch", "compiled", "env.budget.cpu.x.total_frames",
               "env.budget.total_frames"]
    for key in refused:
        with pytest.raises(ValueError, match=re.escape(f"{key}=")):
            check_resumable({**saved, key: "changed"}, cfg, tmp_path)


@pytest.mark.parametrize("loss", sorted(p.stem for p in (RECIPES / "conf" / "loss").glob("*.yaml")))
def test_every_support_field_is_in_its_loss_config(loss, tmp_path):
    """README: "any field of a support is an override". Each constructor argument of the
    loss's support class is in its config, so ``loss.support.<field>=`` works without Hydra's
    ``+`` (``loss.support.centre_momentum=0.05`` failed: not in struct), and a support built
    from the config gets the config's value."""
    import inspect

    from hydra.utils import instantiate

    cfg = composed("dqn" if loss == "c51" else "sac", f"loss={loss}")
    if cfg.loss.support is None:
        return
    target = instantiate({"_target_": "hydra.utils.get_class", "path": cfg.loss.support._target_})
    fields = [name for name, p in inspect.signature(target.__init__).parameters.items()
              if name != "self" and p.kind not in (p.VAR_POSITIONAL, p.VAR_KEYWORD)]
    assert sorted(set(cfg.loss.support) - {"_target_"}) == sorted(fields)
    if "symlog" in fields and not cfg.loss.support.symlog:  # an override reaches the support
        cfg = composed("sac", f"loss={loss}", "loss.support.symlog=true",
                       "loss.support.v_max=2.0")
        assert instantiate(cfg.loss.support).symlog


def test_the_support_fields_added_to_the_configs_are_the_class_defaults():
    """The fields added to the loss configs (SETTINGS_ADDED) hold the class defaults the runs
    before them trained with, in every config that did not set them itself (two_hot's own
    encoding and symlog): otherwise a new run trains differently and an old checkpoint is
    compared with the wrong value."""
    import inspect

    from hydra.utils import get_class

    from recipes.loop import SETTINGS_ADDED

    own = {"two_hot": {"encoding", "symlog"}}
    for path in sorted((RECIPES / "conf" / "loss").glob("*.yaml")):
        cfg = composed("dqn" if path.stem == "c51" else "sac", f"loss={path.stem}")
        if cfg.loss.support is None:
            continue
        signature = inspect.signature(get_class(cfg.loss.support._target_).__init__)
        for key, legacy in SETTINGS_ADDED.items():
            field = key.removeprefix("loss.support.")
            if key == field or field not in signature.parameters or field in own.get(
                    path.stem, ()):
                continue
            default = signature.parameters[field].default
            assert cfg.loss.support[field] == default == legacy, (path.stem, field)


def test_another_presets_budget_does_not_block_a_resume(tmp_path):
    """A key added to one preset's budget later (Atari's env.budget.paper.batch_size) blocked
    every older cpu-preset run, which never reads it; the active preset's budget is still
    compared."""
    from recipes.loop import check_resumable, resumable_config

    cfg = composed("dqn", "env=atari")
    old = resumable_config(cfg)
    del old["env.budget.paper.batch_size"]
    check_resumable(old, cfg, tmp_path)
    with pytest.raises(ValueError, match=re.escape("env.budget.cpu.eps_decay_frames=1")):
        check_resumable(old, composed("dqn", "env=atari", "env.budget.cpu.eps_decay_frames=1"),
                        tmp_path)
    paper = resumable_config(composed("dqn", "env=atari", "preset=paper"))
    del paper["env.budget.paper.batch_size"]
    with pytest.raises(ValueError, match=re.escape("env.budget.paper.batch_size=32")):
        check_resumable(paper, composed("dqn", "env=atari", "preset=paper"), tmp_path)


def test_a_checkpoint_from_before_the_support_fields_were_listed_resumes():
    """Runs saved before the configs listed every support field ran with the class defaults
    (SETTINGS_ADDED): such a checkpoint resumes with today's config, and one with another
    value of a field is still refused."""
    from recipes.loop import check_resumable, resumable_config

    old = {k: v for k, v in resumable_config(composed("sac", "loss=hl_gauss")).items()
           if k not in ("loss.support.encoding", "loss.support.symlog")}
    with pytest.raises(ValueError, match=re.escape("loss.support.encoding=two_hot")):
        check_resumable({**old, "sac.scale_lb": 1e-4},
                        composed("sac", "loss=hl_gauss", "loss.support.encoding=two_hot"),
                        Path("."))

    added = {"ahl_gauss": ["centre_momentum", "encoding", "symlog"],
             "dysel": ["initial_lambda", "grad_sigmas", "encoding", "symlog"],
             "two_hot": ["sigma_ratio"], "two_sided": ["encoding", "symlog"]}
    for loss, fields in added.items():
        cfg = composed("sac", f"loss={loss}")
        old = {k: v for k, v in resumable_config(cfg).items()
               if k.removeprefix("loss.support.") not in fields}
        check_resumable({**old, "sac.scale_lb": 1e-4}, composed("sac", f"loss={loss}",
                                                                "sac.scale_lb=0.0001"), Path("."))


def test_a_checkpoint_from_before_a_setting_existed_resumes_with_its_old_value(tmp_path):
    """A SAC checkpoint saved before ``sac.scale_lb`` existed was trained with tensordict's
    1e-4: it resumes with ``sac.scale_lb=0.0001`` (the default) and is refused with 0.1."""
    from recipes.loop import check_resumable, resumable_config

    old = resumable_config(composed("sac", "sac.scale_lb=0.0001"))
    del old["sac.scale_lb"]
    check_resumable(old, composed("sac", "sac.scale_lb=0.0001"), tmp_path)
    with pytest.raises(ValueError, match=re.escape("sac.scale_lb=0.1 (the run has 0.0001)")):
        check_resumable(old, composed("sac", "sac.scale_lb=0.1"), tmp_path)
    check_resumable(old, composed("sac"), tmp_path)
    dqn = resumable_config(composed("dqn"))
    check_resumable(dqn, composed("dqn"), tmp_path)  # no SAC key is added to another recipe's


@pytest.mark.parametrize("algo,env", [("dqn", "minatar"), ("sac", "mujoco"), ("td3", "dmc")])
@pytest.mark.parametrize("preset", ["cpu", "paper"])
def test_sizes_default_to_the_preset_budget_and_have_short_overrides(algo, env, preset):
    cfg = composed(algo, f"env={env}", f"preset={preset}")
    budget = cfg.env.budget[preset]
    assert cfg.collector.total_frames == budget.total_frames
    assert cfg.collector.init_random_frames == budget.init_random_frames
    assert cfg.replay_buffer.size == budget.buffer_size
    cfg = composed(algo, f"env={env}", f"preset={preset}", "collector.total_frames=500")
    assert cfg.collector.total_frames == 500
    # the three recipes share one base config: what is not an algorithm's own is the same
    assert composed(algo).checkpoint == composed("dqn").checkpoint


def test_dqn_evaluates_epsilon_greedy_from_its_own_generator(tmp_path):
    """``dqn.eval_eps``: at 1 every evaluation action is uniform over the actions, at 0 the
    greedy one; its draws come from a generator the loop reseeds with the evaluation
    environment, so the training RNG is untouched and an evaluation at a frame repeats."""
    from recipes.dqn import EvaluationEpsilonGreedy

    greedy = TensorDict(action=torch.nn.functional.one_hot(torch.zeros(4000, dtype=torch.long), 3),
                        batch_size=[4000])
    module = EvaluationEpsilonGreedy(1.0, 3, one_hot=True)
    module.reseed(0)
    state = torch.get_rng_state()
    counts = module(greedy.clone())["action"].sum(0)
    assert torch.equal(torch.get_rng_state(), state)  # the training RNG is untouched
    # uniform: each count within 4 standard deviations of 4000 / 3 (sd = sqrt(4000 * 2/9) = 30)
    assert ((counts - 4000 / 3).abs() < 4 * 30).all()
    module.reseed(0)
    assert torch.equal(module(greedy.clone())["action"].sum(0), counts)  # reseeded: repeats
    assert torch.equal(EvaluationEpsilonGreedy(0.0, 3, one_hot=True)(greedy.clone())["action"],
                       greedy["action"])
    categorical = EvaluationEpsilonGreedy(1.0, 3, one_hot=False)
    drawn = categorical(TensorDict(action=torch.zeros(4000, dtype=torch.long),
                                   batch_size=[4000]))["action"]
    assert set(drawn.tolist()) == {0, 1, 2}
    # through the recipe: the evaluation policy carries it, and a run evaluates with it
    cfg = tiny("dqn", tmp_path, "dqn.eval_eps=0.05")
    env = make_env(cfg, train=False)
    agent = dqn.build(cfg, env, torch.device("cpu"))
    env.close()
    (added,) = [m for m in agent.eval_policy.modules() if isinstance(m, EvaluationEpsilonGreedy)]
    assert added.eps == 0.05
    assert not any(isinstance(m, EvaluationEpsilonGreedy)
                   for m in dqn.build(tiny("dqn", tmp_path), make_env(cfg, train=False),
                                      torch.device("cpu")).eval_policy.modules())
    metrics = train(cfg, "dqn", dqn.build)
    assert np.isfinite(metrics["eval/return"])
    with pytest.raises(ValueError, match=r"dqn.eval_eps=1.5 must be a number in \[0, 1\)"):
        train(tiny("dqn", tmp_path / "bad", "dqn.eval_eps=1.5"), "dqn", dqn.build)


def test_paper_budgets_carry_their_papers_update_ratio_and_buffer_storage():
    """MinAtar's paper preset is Young & Tian's DQN: one update of 32 transitions per frame (4
    per collected batch of 4 frames), so that 1000 updates between target copies are 1000
    frames; the other presets keep DQN's one update of 64 per 4 frames. Atari's paper buffer
    (1M transitions, about 56 GB) is on disk. Command-line values still win."""
    paper = composed("dqn", "env=minatar", "preset=paper")
    assert (paper.optim.batch_size, paper.optim.updates_per_batch) == (32, 4)
    assert paper.collector.frames_per_batch == 4
    assert paper.env.budget.paper.target_update_every == 1000
    cpu = composed("dqn", "env=minatar")
    assert (cpu.optim.batch_size, cpu.optim.updates_per_batch) == (64, 1)
    atari = composed("dqn", "env=atari", "preset=paper")
    assert atari.replay_buffer.storage == "memmap"
    assert atari.optim.batch_size == 32  # Mnih et al. 2015's (it fell back to 64)
    assert composed("dqn", "env=atari").replay_buffer.storage == "tensor"
    override = composed("dqn", "env=minatar", "preset=paper", "optim.batch_size=128")
    assert override.optim.batch_size == 128


def _steps(run_dir: Path, name: str) -> list[int]:
    path = run_dir / "logs" / "scalars" / f"{name}.csv"
    return [int(float(line.split(",")[0])) for line in path.read_text().splitlines() if line]


def test_a_fresh_clone_default_dqn_run_starts_at_frame_0_and_stops_at_total_frames(tmp_path):
    """No run is committed (a tracked checkpoint under runs/ would be resumed by a fresh clone's
    first run); the default command in a fresh directory logs from frame 0, every 100 frames,
    up to ``collector.total_frames`` and no further."""
    if shutil.which("git") and (ROOT / ".git").exists():
        tracked = subprocess.run(
            ["git", "ls-files", "runs"], cwd=ROOT, capture_output=True, text=True, check=True
        ).stdout
        assert tracked == "", f"files under runs/ are committed: {tracked.split()[:3]}"
    result = subprocess.run(
        [*recipe("dqn"), "collector.total_frames=500", "env.budget.cpu.log_every=100",
         "logger.eval_episodes=1", "logger.progress=false"],
        cwd=tmp_path,  # a directory with no runs/ in it, as a fresh clone's root
        env={**ENV, "PYTHONPATH": str(ROOT)},
        capture_output=True,
        text=True,
        timeout=300,
    )
    assert result.returncode == 0, result.stderr[-3000:]
    assert "resumed" not in result.stdout
    run_dir = tmp_path / "runs" / "dqn" / "CartPole-v1" / "ahl_gauss" / "seed0"
    assert _steps(run_dir, "time/fps") == [100, 200, 300, 400, 500]
    assert _steps(run_dir, "eval/return") == [500]
    latest = (run_dir / "checkpoints" / "latest").read_text().strip()
    assert latest == "frames_000000000500"


def test_a_recipe_run_as_a_file_and_tag_names_a_new_run(tmp_path):
    """README: ``python recipes/dqn.py`` works as well as ``-m recipes.dqn`` (from another
    directory too), and another ``tag=`` starts a new run beside the first
    (``runs/<algo>/<env>/<loss><tag>/seed<N>``), while the same tag finds the finished run."""
    tiny_args = ["collector.total_frames=200", "collector.init_random_frames=100",
                 "env.budget.cpu.log_every=100", "env.budget.cpu.eval_every=200",
                 "logger.eval_episodes=1", "logger.progress=false", "network.hidden=[16]",
                 "network.num_bins=11", "optim.batch_size=16"]

    def launch(tag: str) -> str:
        result = subprocess.run([PYTHON, str(ROOT / "recipes" / "dqn.py"), f"tag={tag}",
                                 *tiny_args], cwd=tmp_path, env=ENV, capture_output=True,
                                text=True, timeout=300)
        assert result.returncode == 0, result.stderr[-3000:]
        return result.stdout

    launch("_a")
    second = launch("_b")
    runs = tmp_path / "runs" / "dqn" / "CartPole-v1"
    assert sorted(p.name for p in runs.iterdir()) == ["ahl_gauss_a", "ahl_gauss_b"]
    assert "resumed" not in second and "already complete" not in second
    for tag in ("_a", "_b"):
        latest = runs / f"ahl_gauss{tag}" / "seed0" / "checkpoints" / "latest"
        assert latest.read_text().strip() == "frames_000000000200"
    assert "run already complete (200 frames)" in launch("_a")


def _tiny_sweep(launcher: list[str], sweep_dir: Path) -> None:
    """A two-seed sweep of a 200-frame DQN through ``launcher``; both jobs must finish."""
    result = subprocess.run(
        [*recipe("dqn"), "-m", *launcher, "seed=0,1", f"hydra.sweep.dir={sweep_dir}",
         "collector.total_frames=200", "collector.init_random_frames=100",
         "env.budget.cpu.log_every=100", "env.budget.cpu.eval_every=200",
         "logger.eval_episodes=1", "logger.progress=false", "network.hidden=[16]",
         "network.num_bins=11", "optim.batch_size=16"],
        cwd=ROOT,
        env=ENV,
        capture_output=True,
        text=True,
        timeout=300,
    )
    assert result.returncode == 0, (result.stdout + result.stderr)[-3000:]
    for seed in (0, 1):
        run_dir = sweep_dir / "CartPole-v1" / "ahl_gauss" / f"seed{seed}"
        assert json.loads((run_dir / "run.json").read_text())["seed"] == seed
        assert (run_dir / "checkpoints" / "latest").read_text().strip() == "frames_000000000200"
        assert _steps(run_dir, "train/updates")[-1] == 200


def test_a_local_launcher_sweep_runs_its_jobs_in_parallel_to_the_end(tmp_path):
    """``hydra/launcher=local`` (joblib, what scripts/study.sh uses): two jobs at once, each
    in its own directory, each to the end of its budget."""
    _tiny_sweep(["hydra/launcher=local", "hydra.launcher.n_jobs=2"], tmp_path)


def test_the_slurm_launcher_config_is_submitits_with_the_requeue_settings():
    """``hydra/launcher=slurm`` composes onto hydra-submitit's structured SLURM schema (an
    unknown or mistyped key would fail here; the jobs themselves run in the submitit_local
    test below: there is no SLURM on this machine), with the settings the README promises: a
    preemption warning before the time limit, requeues, one GPU per job."""
    from hydra.core.global_hydra import GlobalHydra

    GlobalHydra.instance().clear()
    with initialize_config_dir(config_dir=str(RECIPES / "conf"), version_base="1.3"):
        cfg = compose(config_name="sac", overrides=["hydra/launcher=slurm"],
                      return_hydra_config=True)
    launcher = cfg.hydra.launcher
    assert launcher._target_ == "hydra_plugins.hydra_submitit_launcher.submitit_launcher." \
                                "SlurmLauncher"
    assert launcher.signal_delay_s > 0 and launcher.max_num_timeout > 0
    assert launcher.gpus_per_node == 1 and launcher.timeout_min == 2880
    # the signal submitit sends before the limit is the one the recipes checkpoint on
    from recipes.checkpointing import GracefulExit

    assert signal.SIGUSR2 in GracefulExit.signals()


def test_a_submitit_sweep_runs_every_job_to_the_end(tmp_path):
    """hydra-submitit pickles the task and unpickles it in a new process (SLURM does the
    same): both jobs of the sweep import the recipe and finish their budget."""
    _tiny_sweep(["hydra/launcher=submitit_local", "hydra.launcher.timeout_min=5"], tmp_path)


def _transitions(env, n: int) -> TensorDict:
    """``n`` transitions of random actions from ``env``."""
    return env.rollout(n, break_when_any_done=False).reshape(-1)


def test_sac_has_an_optimizer_per_network_and_clips_each(tmp_path):
    """Actor, critics and temperature have an Adam each over disjoint parameters that cover
    every trained parameter of the loss; with ``optim.max_grad_norm`` smaller than every
    gradient, each optimizer's gradient is clipped to exactly that norm (one joint clip would
    leave every group below it)."""
    torch.manual_seed(0)
    cfg = tiny("sac", tmp_path, "optim.max_grad_norm=1e-4")
    env = make_env(cfg, train=True)
    agent = sac.build(cfg, env, torch.device("cpu"))
    assert set(agent.optimizers) == {"actor", "critic", "alpha"}
    groups = {
        name: [p for g in opt.param_groups for p in g["params"]]
        for name, opt in agent.optimizers.items()
    }
    ids = [id(p) for params in groups.values() for p in params]
    assert len(ids) == len(set(ids))
    trained = {id(p) for p in agent.loss.parameters() if p.requires_grad}
    assert set(ids) == trained
    assert groups["alpha"] == [agent.loss.log_alpha]
    agent.update(_transitions(env, 32), 0)
    for name, params in groups.items():
        norm = torch.linalg.vector_norm(torch.stack([p.grad.norm() for p in params]))
        assert norm.item() == pytest.approx(1e-4, rel=1e-3), name


def test_td3_target_networks_follow_the_updated_networks(tmp_path):
    """At an actor step (every policy_delay-th update, the first after policy_delay critic
    updates), the critics step first and the actor's loss is computed on them (Fujimoto et al.
    2018; it saw the critics before their step), then every target parameter becomes the soft
    update towards the online parameter after its optimizer stepped: (1 - tau) * target + tau *
    online_after. Between actor steps the actor and the targets stay put and the critics
    move."""
    torch.manual_seed(0)
    tau = 0.25
    cfg = tiny("td3", tmp_path, f"optim.tau={tau}")
    env = make_env(cfg, train=True)
    agent = td3.build(cfg, env, torch.device("cpu"))
    loss = agent.loss
    data = _transitions(env, 32)

    def snapshot():
        return {
            name: getattr(loss, name).detach().clone()
            for name in ("actor_network_params", "qvalue_network_params",
                         "target_actor_network_params", "target_qvalue_network_params")
        }

    first = snapshot()
    agent.update(data, 0)  # update 0: the critics only (policy_delay 2)
    before = snapshot()
    for name in ("actor_network_params", "target_actor_network_params",
                 "target_qvalue_network_params"):
        assert (before[name] == first[name]).all(), name
    assert not (before["qvalue_network_params"] == first["qvalue_network_params"]).all()
    seen = []
    actor_loss = loss.actor_loss

    def spy(td):  # the critics' parameters each actor loss is computed with
        seen.append(loss.qvalue_network_params.detach().clone())
        return actor_loss(td)

    loss.actor_loss = spy
    agent.update(data, 1)  # update 1: critics, then the actor on them, then targets
    after = snapshot()
    # the actor's loss sees the critics after their step (it saw them before it)
    assert (seen[-1] == after["qvalue_network_params"]).all()
    assert not (seen[-1] == before["qvalue_network_params"]).all()
    for net in ("actor", "qvalue"):
        online, target = f"{net}_network_params", f"target_{net}_network_params"
        assert not (after[online] == before[online]).all(), f"{net} did not move"
        expected = before[target] * (1 - tau) + after[online] * tau
        for key, value in expected.items(True, True):
            torch.testing.assert_close(after[target][key], value, msg=f"{net} {key}")
    agent.update(data, 2)  # not an actor step (policy_delay 2)
    third = snapshot()
    for name in ("actor_network_params", "target_actor_network_params",
                 "target_qvalue_network_params"):
        assert (third[name] == after[name]).all(), name
    assert not (third["qvalue_network_params"] == after["qvalue_network_params"]).all()


def test_td3_noises_are_fractions_of_the_largest_action(tmp_path):
    """Fujimoto et al. 2018: target noise 0.2, clipped at 0.5, exploration 0.1, times the max
    action; Pendulum's torque lies in [-2, 2], so 0.4, 1.0 and 0.2 in action units."""
    cfg = tiny("td3", tmp_path)
    assert (cfg.td3.policy_noise, cfg.td3.noise_clip, cfg.td3.exploration_noise) == (
        0.2, 0.5, 0.1)
    env = make_env(cfg, train=True)
    assert env.action_spec.space.high.tolist() == [2.0]
    agent = td3.build(cfg, env, torch.device("cpu"))
    assert agent.loss.policy_noise == pytest.approx(0.4)
    assert agent.loss.noise_clip == pytest.approx(1.0)
    assert agent.collect_policy[-1].sigma.item() == pytest.approx(0.2)
    with pytest.raises(ValueError, match=r"td3.policy_noise.*low=\[-1.0, 0.0\]"):
        td3.max_action(Bounded(torch.tensor([-1.0, 0.0]), torch.tensor([1.0, 1.0]), (2,)))


@pytest.mark.parametrize("loss", ["mse", "ahl_gauss"])
def test_dqn_atari_end_of_life_is_terminal_for_the_value_target(loss, tmp_path):
    """With Atari's end-of-life transform a lost life ends the value target: reward 1 and no
    bootstrap gives targets of exactly 1; the same transitions without a lost life bootstrap
    from the next state (gamma * max Q' != 0)."""
    torch.manual_seed(0)
    cfg = tiny("dqn", tmp_path, "env=atari", f"loss={loss}")
    spec = OneHot(6)
    agent = dqn.build(cfg, SimpleNamespace(action_spec=spec), torch.device("cpu"))
    n = 8
    no = torch.zeros(n, 1, dtype=torch.bool)
    frames = torch.randint(0, 256, (n, 4, 84, 84), dtype=torch.uint8)
    for lost_life in (True, False):
        data = TensorDict(
            {"observation": frames, "action": spec.rand((n,)),
             "next": {"observation": frames.flip(0), "reward": torch.ones(n, 1),
                      "done": no, "terminated": no,
                      "end-of-life": torch.full((n, 1), lost_life)}},
            [n],
        )
        out = agent.loss(data)
        bootstrapped = (out["target_min"] != 1) | (out["target_max"] != 1)
        assert bool(bootstrapped) != lost_life, f"lost_life={lost_life}"


@pytest.mark.parametrize("game", ["Breakout", "Pong"])
def test_atari_end_of_life_is_a_lost_life_or_a_termination_never_a_truncation(
    game, tmp_path, monkeypatch
):
    """The training environment's "end-of-life" (what the loss reads as terminated) is, at
    every step, a drop of the lives counter or a real termination: an episode cut by ALE's
    time limit (shortened here to 800 emulator frames, 200 agent steps) is still bootstrapped.
    Breakout (5 lives) checks the lost lives, Pong (none) the truncation."""
    import gymnasium as gym

    make = gym.make
    monkeypatch.setattr(
        gym, "make", lambda *a, **k: make(*a, max_num_frames_per_episode=800, **k)
    )
    cfg = tiny("dqn", tmp_path, "env=atari", f"env.name={game}")
    env = make_env(cfg, train=True)
    env.set_seed(0)
    td = env.rollout(400, break_when_any_done=True)
    lives = torch.cat([td["lives"][:1], td["next", "lives"]]).reshape(-1)
    lost = (lives[1:] < lives[:-1]).reshape(-1)
    terminated = td["next", "terminated"].reshape(-1)
    eol = td["next", "end-of-life"].reshape(-1)
    assert torch.equal(eol, lost | terminated)
    if game == "Breakout":
        assert bool(lost.any())
    else:
        assert bool(td["next", "truncated"][-1]) and not bool(eol[-1])


# --- vectorised environments ------------------------------------------------------------------

def _updates(run_dir: Path) -> int:
    path = run_dir / "logs" / "scalars" / "train" / "updates.csv"
    return int(float(path.read_text().splitlines()[-1].split(",")[1]))


def _expected_updates(cfg) -> int:
    """The update-to-data ratio times the frames of every batch from the first that ends at or
    past ``init_random_frames`` (the tiny configs' buffers hold a batch by then)."""
    c = cfg.collector
    fpb, total = int(c.frames_per_batch), int(c.total_frames)
    first = -(-int(c.init_random_frames) // fpb) * fpb
    return int(cfg.optim.updates_per_batch) * (total - first + fpb) // fpb


@pytest.mark.parametrize("algo,options", [
    ("dqn", ["collector.env_batching=serial"]),
    ("sac", ["collector.frames_per_batch=50", "optim.updates_per_batch=10"]),  # ParallelEnv
])
def test_vectorised_environments_keep_the_update_to_data_ratio_and_resume(
    algo, options, tmp_path
):
    """Two environments per collector: the same frames and updates as one environment
    (updates = UTD x frames collected since learning began), evaluation still runs, and a run
    stopped halfway resumes from its checkpoint to the same update count."""
    single = tiny(algo, tmp_path / "one", *options)
    metrics = train(single, algo, BUILDERS[algo])
    expected = _expected_updates(single)
    assert _updates(tmp_path / "one") == expected
    total = int(single.collector.total_frames)
    half = total // 2 // int(single.collector.frames_per_batch) * int(
        single.collector.frames_per_batch
    )
    vec = [*options, "collector.num_envs=2"]
    train(tiny(algo, tmp_path / "two", *vec, f"collector.total_frames={half}"), algo,
          BUILDERS[algo])
    cfg = tiny(algo, tmp_path / "two", *vec)
    metrics = train(cfg, algo, BUILDERS[algo])
    assert metrics["frames"] == total
    assert np.isfinite(metrics["eval/return"])
    assert _updates(tmp_path / "two") == expected
    assert _steps(tmp_path / "two", "train/updates") == sorted(
        set(_steps(tmp_path / "two", "train/updates"))
    )


def test_vectorised_collection_logs_each_environments_episode_returns(tmp_path):
    """CartPole pays 1 per step, so an episode's return is its length: walking each
    environment's row of the collected batches, resetting the count at each done, gives the
    returns :func:`episode_returns` reads from the flattened batch, env by env."""
    from recipes.evaluation import episode_returns
    from recipes.loop import make_collector

    cfg = tiny("dqn", tmp_path, "collector.num_envs=2", "collector.env_batching=serial",
               "collector.frames_per_batch=40")
    agent = dqn.build(cfg, make_env(cfg, train=True), torch.device("cpu"))
    collector = make_collector(cfg, agent.collect_policy, 400, 400, torch.device("cpu"))
    collector.set_seed(0)
    running = [0, 0]
    ended = 0
    for batch in collector:
        assert batch.shape == (2, 20)
        expected = []
        for env in range(2):
            for reward, done in zip(batch["next", "reward"][env, :, 0].tolist(),
                                    batch["next", "done"][env, :, 0].tolist(), strict=True):
                running[env] += reward
                if done:
                    expected.append(running[env])
                    running[env] = 0
        assert episode_returns(batch.reshape(-1)) == pytest.approx(expected)
        ended += len(expected)
    collector.shutdown()
    assert ended >= 4  # random CartPole episodes last about 20 steps


# --- compiled and CUDA-graph updates -----------------------------------------------------------

@pytest.mark.slow
@pytest.mark.parametrize("algo,loss", [("dqn", "ahl_gauss"), ("sac", "two_sided"),
                                       ("td3", "dysel")])
def test_compiled_update_runs_end_to_end_without_recompiling(algo, loss, tmp_path):
    """``compile.enabled=true`` on the CPU: a short run with every update compiled, then more
    updates with recompilation made an error, while the support keeps moving; the only graph
    breaks are at ``backward()``, ``optimizer.step`` and ``zero_grad``."""
    import torch._dynamo
    from torch._dynamo.utils import counters

    agents, samples = [], []

    def build(cfg, env, device):
        agent = BUILDERS[algo](cfg, env, device)
        update = agent.update

        def recorded(sample, index):
            samples[:] = [sample.clone()]  # a replay-buffer sample, with all its keys
            return update(sample, index)

        agent.update = recorded
        agents.append(agent)
        return agent

    torch._dynamo.reset()
    counters.clear()
    cfg = tiny(algo, tmp_path, f"loss={loss}", "compile.enabled=true")
    metrics = train(cfg, algo, build)
    assert metrics["frames"] == cfg.collector.total_frames
    assert np.isfinite(metrics["eval/return"])
    assert _updates(tmp_path) == _expected_updates(cfg)
    graphs = counters["stats"]["unique_graphs"]
    assert graphs > 0  # it did compile
    agent, data = agents[0], samples[0]
    before = {k: v.clone() for k, v in agent.loss.support.state_dict().items()}
    with torch._dynamo.config.patch(error_on_recompile=True):
        for step in range(4):  # TD3: both branches (critic and actor steps) twice
            batch = data.clone()
            # rewards far above the interval: every learned support widens, a tensor change
            # that must not recompile
            batch["next", "reward"] = torch.full_like(batch["next", "reward"], 100.0 * (step + 1))
            out = agent.update(batch, _updates(tmp_path) + step)
            assert torch.isfinite(out["loss_qvalue" if algo != "dqn" else "loss"])
    assert counters["stats"]["unique_graphs"] == graphs
    after = agent.loss.support.state_dict()
    assert any(not torch.equal(before[k], after[k]) for k in before), "the support never moved"
    # the training step's own: dynamo does not trace backward(), optimizer.step runs between
    # explicit graph breaks (under no_grad) and zero_grad is on dynamo's skip list; the loss's
    # forward (target, support update, critic regression) is one graph
    optim_breaks = ("Tensor.backward()", "torch._dynamo.graph_break()", "Optimizer.zero_grad")
    others = [r for r in counters["graph_break"] if not any(s in r for s in optim_breaks)]
    assert others == []


def test_cudagraphs_without_cuda_is_refused_before_any_environment(tmp_path):
    """``compile.cudagraphs=true device=cuda`` on a machine without CUDA is refused too, at the
    device: naming ``device=cuda`` and what it needs."""
    cfg = tiny("sac", tmp_path, "compile.cudagraphs=true", "device=cuda")
    if torch.cuda.is_available():
        pytest.skip("CUDA is available: the refusal is for machines without it")
    with pytest.raises(ValueError, match=r"device=cuda needs CUDA, which this machine does not"):
        train(cfg, "sac", sac.build)
    assert not (tmp_path / "run.json").exists()


@pytest.mark.skipif(not torch.cuda.is_available(), reason="CUDA graphs need a CUDA device; "
                    "this machine has none (the CPU refusal is tested above)")
@pytest.mark.parametrize("algo", ["dqn", "sac", "td3"])
def test_cudagraph_update_matches_the_eager_update(algo, tmp_path):
    """The captured update replays new samples: from the same initial networks, eager and
    captured updates on the same batches give the same losses and parameters; a short run
    with ``compile.cudagraphs=true`` completes."""
    device = torch.device("cuda")
    env = make_env(tiny(algo, tmp_path), train=True)
    data = [_transitions(env, 16).to(device) for _ in range(8)]
    agents = {}
    for name, options in (("eager", []), ("graph", ["compile.cudagraphs=true",
                                                    "compile.warmup=2"])):
        torch.manual_seed(0)
        cfg = tiny(algo, tmp_path / name, "device=cuda", *options)
        agents[name] = BUILDERS[algo](cfg, env, device)
    key = "loss" if algo == "dqn" else "loss_qvalue"
    for step, batch in enumerate(data):
        eager = agents["eager"].update(batch.clone(), step)
        graph = agents["graph"].update(batch.clone(), step)
        torch.testing.assert_close(graph[key], eager[key], rtol=1e-4, atol=1e-5)
    for (name, p), q in zip(agents["eager"].loss.named_parameters(),
                            agents["graph"].loss.parameters(), strict=True):
        torch.testing.assert_close(q, p, rtol=1e-4, atol=1e-5, msg=name)
    cfg = tiny(algo, tmp_path / "run", "device=cuda", "compile.cudagraphs=true")
    assert train(cfg, algo, BUILDERS[algo])["frames"] == cfg.collector.total_frames


@pytest.mark.parametrize("cuda", [True, False])
def test_compile_mode_defaults_as_torchrls_sota_scripts(cuda, monkeypatch, tmp_path):
    """README: ``compile.enabled=true`` compiles with ``reduce-overhead`` (inductor's CUDA
    graphs) on CUDA, with ``default`` together with ``compile.cudagraphs=true`` (one capture,
    not two) and on the CPU; ``compile.mode`` wins. Whether CUDA exists is patched, so this runs
    on any machine (the compiled CUDA runs themselves are the skipped test above)."""
    from recipes.compiling import compile_mode

    monkeypatch.setattr(torch.cuda, "is_available", lambda: cuda)
    on = ["compile.enabled=true"]
    assert compile_mode(tiny("sac", tmp_path, *on, "device=cuda")) == (
        "reduce-overhead" if cuda else "default")
    assert compile_mode(tiny("sac", tmp_path, *on, "device=cuda",
                             "compile.cudagraphs=true")) == "default"
    assert compile_mode(tiny("sac", tmp_path, *on, "device=cpu")) == "default"
    assert compile_mode(tiny("sac", tmp_path, *on, "device=cuda",
                             "compile.mode=max-autotune")) == "max-autotune"


@pytest.mark.skipif(not torch.cuda.is_available(), reason="compiling and capturing the update "
                    "on CUDA needs a CUDA device; this machine has none")
@pytest.mark.parametrize("algo", ["dqn", "sac", "td3"])
def test_the_readmes_gpu_recipe_compiles_and_captures_and_runs(algo, tmp_path):
    """The README's GPU line, ``compile.enabled=true compile.cudagraphs=true device=cuda``:
    the compiled update inside the captured graph trains a short run to its end."""
    cfg = tiny(algo, tmp_path, "device=cuda", "compile.enabled=true", "compile.cudagraphs=true")
    result = train(cfg, algo, BUILDERS[algo])
    assert result["frames"] == cfg.collector.total_frames and np.isfinite(result["eval/return"])


def test_a_resumed_run_keeps_the_target_copy_schedule_and_the_evaluation_episodes(
    tmp_path, monkeypatch
):
    """Run A goes to 300 frames at once; run B stops at 200 (its final checkpoint) and is
    relaunched to 300. HardUpdate's counter (updates to the next copy) is checkpointed, so both
    end with the same counter, which is their update count modulo the copy interval; each
    evaluation's episodes start from the same state whether or not the run was resumed
    before it (the evaluation environment is seeded from the frame count)."""
    from recipes import loop

    real_evaluate = loop.evaluate
    starts: dict[str, list[torch.Tensor]] = {"A": [], "B": []}
    run = ["A"]

    def spy(env, policy, episodes, max_steps):
        first = []

        def recording(td):
            if not first:
                first.append(td["observation"].clone())
            return policy(td)

        value = real_evaluate(env, recording, episodes, max_steps)
        starts[run[0]].append(first[0])
        return value

    monkeypatch.setattr(loop, "evaluate", spy)
    every = "env.budget.cpu.target_update_every=10"
    train(tiny("dqn", tmp_path / "A", every, "collector.total_frames=300"), "dqn", dqn.build)
    run[0] = "B"
    train(tiny("dqn", tmp_path / "B", every), "dqn", dqn.build)
    train(tiny("dqn", tmp_path / "B", every, "collector.total_frames=300"), "dqn", dqn.build)
    states = [
        torch.load(tmp_path / r / "checkpoints" / "frames_000000000300" / "state.pt",
                   weights_only=False)
        for r in ("A", "B")
    ]
    assert states[0]["updates"] == states[1]["updates"] and states[0]["updates"] % 10 != 0
    for state in states:
        assert state["stateful"]["target_updater"]["counter"] == state["updates"] % 10
    assert len(starts["A"]) == len(starts["B"]) == 3
    for a, b in zip(starts["A"], starts["B"], strict=True):
        torch.testing.assert_close(a, b, rtol=0, atol=0)
    assert not torch.equal(starts["A"][0], starts["A"][2])  # three different episodes


def test_a_preemption_signal_writes_a_checkpoint_then_reaches_submitits_handler(tmp_path):
    """submitit installs its requeue-and-exit handler for SIGUSR2 (SLURM's warning before the
    time limit, sent by submitit's local executor too). The run must first write a checkpoint,
    then hand the signal to that handler; the requeued job resumes from the checkpoint."""
    calls = []

    def submitit_like(signum, frame):
        pointer = tmp_path / "checkpoints" / "latest"
        calls.append((signum, pointer.read_text().strip() if pointer.is_file() else None))
        raise SystemExit(-1)

    def build(cfg, env, device):
        agent = dqn.build(cfg, env, device)
        after_batch = agent.after_batch

        def signalling(frames):
            after_batch(frames)
            if frames >= 100 and not calls:
                os.kill(os.getpid(), signal.SIGUSR2)

        agent.after_batch = signalling
        return agent

    cfg = tiny("dqn", tmp_path, "env.budget.cpu.checkpoint_every=100000")
    previous = signal.signal(signal.SIGUSR2, submitit_like)
    try:
        with pytest.raises(SystemExit):
            train(cfg, "dqn", build)
        assert signal.getsignal(signal.SIGUSR2) is submitit_like  # put back before the call
    finally:
        signal.signal(signal.SIGUSR2, previous)
    assert len(calls) == 1 and calls[0][0] == signal.SIGUSR2
    saved = int(calls[0][1].split("_")[1])
    assert 100 <= saved < 200
    assert train(cfg, "dqn", dqn.build)["frames"] == 200
    steps = _steps(tmp_path, "train/updates")
    assert steps == sorted(set(steps)) and steps[-1] == 200


@pytest.mark.skipif(
    not torch.cuda.is_available(),
    reason="needs CUDA: a policy on the GPU evaluated in an environment on the CPU",
)
@pytest.mark.parametrize("algo", ["dqn", "sac"])
def test_a_gpu_run_evaluates_its_policy_in_a_cpu_environment(algo, tmp_path):
    # the evaluation environment is built on the CPU; its rollout moves each step's data to
    # the policy's device and back
    metrics = train(tiny(algo, tmp_path, "device=cuda"), algo, BUILDERS[algo])
    assert np.isfinite(metrics["eval/return"])


def test_c51_has_as_many_atoms_as_network_num_bins(tmp_path):
    """``network.num_bins`` sizes every categorical loss's output, C51's atoms too, so that a
    sweep over bin counts compares C51 at the same resolution."""
    cfg = tiny("dqn", tmp_path, "loss=c51", "network.num_bins=21")
    env = make_env(cfg, train=True)
    agent = dqn.build(cfg, env, torch.device("cpu"))
    env.close()
    atoms = agent.loss.value_network_params["support"]
    assert atoms.numel() == 21
    assert (atoms.min().item(), atoms.max().item()) == (cfg.loss.v_min, cfg.loss.v_max)



def test_a_loop_stuck_waiting_for_a_batch_after_a_signal_is_checkpointed_by_the_watchdog():
    """A worker killed by the signal halfway through writing a batch can leave the main process
    blocked on the rest of it for good (seen once in three CI runs of the process-group test
    above). Blocked there, the loop's state is whole: ``grace_s`` after the signal the watchdog
    writes the checkpoint and ends the process with 0 (in a child process: it calls _exit)."""
    script = textwrap.dedent("""
        import os, signal, threading, time
        from recipes.checkpointing import GracefulExit
        from recipes.loop import _batches

        def collector():
            yield "first"
            time.sleep(120)  # blocked, as on a pipe whose writer died mid-message
            yield "never"

        flag = GracefulExit()
        flag.grace_s = 1.0
        flag.checkpoint = lambda: print("checkpointed", flush=True)
        for batch in _batches(collector(), flag):
            print("got", batch, flush=True)
            threading.Timer(0.2, os.kill, (os.getpid(), signal.SIGTERM)).start()
        print("the loop went on", flush=True)
    """)
    start = time.monotonic()
    result = subprocess.run([PYTHON, "-c", script], cwd=ROOT, env=ENV, capture_output=True,
                            text=True, timeout=100)
    assert result.returncode == 0, result.stderr[-2000:]
    assert result.stdout.splitlines()[0] == "got first"
    assert "checkpointed" in result.stdout and "the loop went on" not in result.stdout
    assert time.monotonic() - start < 60


def _flag_script(body: str) -> subprocess.CompletedProcess:
    script = "import os, signal, sys, threading, time\nfrom recipes.checkpointing import " \
             "GracefulExit\n" + textwrap.dedent(body)
    return subprocess.run([PYTHON, "-c", script], cwd=ROOT, env=ENV, capture_output=True,
                          text=True, timeout=60)


def test_a_signal_the_kernel_hands_to_another_thread_still_reaches_the_watchdog():
    """The kernel hands a signal sent to the process to any thread that does not block it, and
    Python runs its handler only in the main thread, at its next bytecode: a main thread blocked
    in a read nothing answers (the collector's workers, killed by the same signal, never
    acknowledge its weights) ran no handler and started no watchdog (the process-group test
    hung 300 s so, its handler never run). Here the main thread blocks SIGTERM, so that another
    thread must take it, and then blocks in a pipe read for good: ``grace_s`` later the
    watchdog writes the checkpoint and ends the process with 0. In a child process."""
    start = time.monotonic()
    result = _flag_script("""
        flag = GracefulExit()
        flag.grace_s = 1.0
        flag.checkpoint = lambda: print("checkpointed", flush=True)
        # a thread started before the mask takes signals; the main thread, from here, none
        threading.Thread(target=threading.Event().wait, daemon=True).start()
        signal.pthread_sigmask(signal.SIG_BLOCK, {signal.SIGTERM})
        read, write = os.pipe()
        threading.Timer(0.2, os.kill, (os.getpid(), signal.SIGTERM)).start()
        flag.waiting = True
        os.read(read, 1)  # blocked for good, as on the acknowledgement of dead workers
        print("the read returned", flush=True)
    """)
    assert result.returncode == 0, result.stderr[-2000:]
    assert "checkpointed" in result.stdout and "returned" not in result.stdout
    assert "the collector did not return 1 s after the signal" in result.stdout
    assert time.monotonic() - start < 30


def test_the_signal_watcher_passes_signals_on_and_gives_the_wakeup_descriptor_back():
    """The watcher reads :func:`signal.set_wakeup_fd`'s descriptor, which the process has one
    of: a descriptor set before (an event loop's) still gets every signal's byte while the run
    holds it, and is set again by :meth:`GracefulExit.finish`. In a child process."""
    result = _flag_script("""
        theirs, their_write = os.pipe()
        os.set_blocking(their_write, False)
        signal.set_wakeup_fd(their_write)
        signal.signal(signal.SIGTERM, lambda *_: None)  # so that finish() returns
        flag = GracefulExit()
        os.kill(os.getpid(), signal.SIGTERM)
        time.sleep(0.5)
        print("requested", flag.requested, flush=True)
        print("forwarded", list(os.read(theirs, 64)), flush=True)
        flag.finish()
        print("given back", signal.set_wakeup_fd(-1) == their_write, flush=True)
    """)
    assert result.returncode == 0, result.stderr[-2000:]
    lines = result.stdout.splitlines()
    assert lines[:3] == ["requested True", f"forwarded [{int(signal.SIGTERM)}]", "given back True"]


def test_a_forked_childs_signal_does_not_reach_the_parents_run():
    """A child forked while the run holds the wakeup descriptor (a fork-started worker, a
    forking vector environment) inherits it: its own SIGTERM (a terminate() at shutdown)
    wrote into the parent's pipe, and the parent stopped as if signalled. The child gives the
    descriptor back at fork: the parent's run goes on. In a child process."""
    result = _flag_script("""
        flag = GracefulExit()
        child = os.fork()
        if child == 0:
            os.kill(os.getpid(), signal.SIGTERM)
            time.sleep(0.5)
            os._exit(0)
        _, status = os.waitpid(child, 0)
        time.sleep(0.5)
        print("child ended by", signal.Signals(os.WTERMSIG(status)).name
              if os.WIFSIGNALED(status) else os.WEXITSTATUS(status), flush=True)
        print("parent requested", flag.requested, flush=True)
        flag.finish()
        print("finished", flush=True)
    """)
    assert result.returncode == 0, result.stderr[-2000:]
    # the child has the default handler back: SIGTERM ends it, as terminate() should
    assert result.stdout.splitlines() == [
        "child ended by SIGTERM", "parent requested False", "finished"]


def test_a_second_signal_while_the_first_is_handled_does_not_hang():
    """SLURM can send the preemption signal and SIGTERM close together, and Python runs a
    handler inside another one: the second handler must not wait on the first (a lock held by
    its own thread hung the run). Here the second arrives while the first starts the watchdog.
    In a child process."""
    result = _flag_script("""
        flag = GracefulExit()
        start = threading.Timer.start

        def start_then_signal(self):
            threading.Timer.start = start
            os.kill(os.getpid(), signal.SIGUSR2)  # handled at the next bytecode, right here
            for _ in range(10_000):
                pass
            start(self)

        threading.Timer.start = start_then_signal
        os.kill(os.getpid(), signal.SIGTERM)
        print("handled", flag.requested, signal.Signals(flag.signum).name, flush=True)
        try:
            flag.finish()
        except SystemExit as done:
            print("exit", done.code, flush=True)
    """)
    assert result.returncode == 0, result.stderr[-2000:]
    lines = [line for line in result.stdout.splitlines() if "stopping" not in line]
    assert lines[0] == "handled True SIGUSR2"  # the last one caught is the one handed on
    assert lines[1] == "exit 0"


def test_a_wakeup_descriptor_closed_and_reused_meanwhile_gets_no_signal_bytes(tmp_path):
    """The watcher passes signal bytes on to the descriptor set before the run through a copy
    of its own: when the owner closes it during the run and a file opened later reuses its
    number, the file gets nothing. In a child process."""
    result = _flag_script(f"""
        theirs, their_write = os.pipe()
        os.set_blocking(their_write, False)
        signal.set_wakeup_fd(their_write)
        flag = GracefulExit()
        os.close(their_write)
        reused = os.open({str(tmp_path / "file")!r}, os.O_WRONLY | os.O_CREAT)
        print("reused", reused == their_write, flush=True)
        os.kill(os.getpid(), signal.SIGTERM)
        time.sleep(0.5)
        print("forwarded", list(os.read(theirs, 64)), flush=True)
        try:
            flag.finish()
        except SystemExit:
            pass
        os.close(reused)
    """)
    assert result.returncode == 0, result.stderr[-2000:]
    assert result.stdout.splitlines()[:2] == ["reused True", f"forwarded [{int(signal.SIGTERM)}]"]
    assert (tmp_path / "file").read_bytes() == b""


def test_a_wakeup_descriptor_closed_meanwhile_is_not_set_back():
    """The descriptor set before the run may be closed by its owner while the run holds the
    wakeup: :meth:`GracefulExit.finish` then leaves none set, rather than the run's own, closed
    pipe (whose number a later file reuses, and gets every signal's byte). In a child process."""
    result = _flag_script("""
        theirs, their_write = os.pipe()
        os.set_blocking(their_write, False)
        signal.set_wakeup_fd(their_write)
        flag = GracefulExit()
        os.close(their_write)
        flag.finish()
        print("set after finish", signal.set_wakeup_fd(-1), flush=True)
    """)
    assert result.returncode == 0, result.stderr[-2000:]
    assert result.stdout.splitlines() == ["set after finish -1"]


_EXIT_SCRIPT = """
import atexit, os, signal, sys, threading, time
from recipes.checkpointing import GracefulExit

previous, after = {previous!r}, {after!r}
if previous == "requeue":  # submitit's handler requeues, then exits with its own status
    signal.signal(signal.SIGTERM, lambda *_: sys.exit(3))
elif previous == "returns":
    signal.signal(signal.SIGTERM, lambda *_: print("handled", flush=True))
flag = GracefulExit()
flag.grace_s = 1.0
atexit.register(lambda: (print("exiting", flush=True), threading.Event().wait()))
os.kill(os.getpid(), signal.SIGTERM)
assert flag.requested
print("checkpoint written", flush=True)
try:
    flag.finish()
except SystemExit:
    if after == "exit":
        raise
print("went on", flush=True)
time.sleep(3)  # three grace periods: the process lives on
print("still alive", flush=True)
os._exit(7)
"""


def _exit_script(previous: str, after: str = "exit") -> subprocess.CompletedProcess:
    return subprocess.run([PYTHON, "-c", _EXIT_SCRIPT.format(previous=previous, after=after)],
                          cwd=ROOT, env=ENV, capture_output=True, text=True, timeout=100)


@pytest.mark.parametrize("previous,status", [("default", 0), ("requeue", 3)])
def test_an_exit_blocked_after_the_checkpoint_is_ended_by_the_watchdog(previous, status):
    """After a caught signal the loop checkpoints and :meth:`GracefulExit.finish` exits; an
    exit that then blocks for good (here an atexit hook, as multiprocessing's joining a killed
    worker's queue; the process-group test once hung 300 s with the main thread in a pipe read
    after its workers had died) is ended ``grace_s`` later with the status it was exiting with
    (0 after the default handler; a requeueing handler's own). In a child process."""
    start = time.monotonic()
    result = _exit_script(previous)
    assert result.returncode == status, result.stderr[-2000:]
    lines = [line for line in result.stdout.splitlines() if "stopping the process" not in line]
    assert lines[:2] == ["checkpoint written", "exiting"]
    assert "had not exited 1 s after its checkpoint was written" in result.stdout
    assert "went on" not in result.stdout
    assert time.monotonic() - start < 60


@pytest.mark.parametrize("previous,after", [("returns", "exit"), ("default", "caught"),
                                            ("requeue", "caught")])
def test_a_process_that_goes_on_after_finish_is_not_ended_by_the_watchdog(previous, after):
    """A previous handler that returns, or a ``SystemExit`` the caller catches (a test calling
    ``train()`` in-process, a launcher running its next job in the same process): the process
    goes on, and the exit watchdog leaves it alone (it ended such a process 15 s later)."""
    result = _exit_script(previous, after)
    assert result.returncode == 7, result.stdout + result.stderr[-2000:]
    assert "went on" in result.stdout and "still alive" in result.stdout
    assert "had not exited" not in result.stdout


# each environment's paper preset: batch size, storage, updates per collected frame
PAPER_RUNS = [
    ("dqn", ["env=atari", "env.max_episode_steps=200"], (32, "memmap", 1 / 4)),
    ("dqn", ["env=minatar"], (32, "tensor", 1)),
    ("sac", ["env=mujoco", "env.name=Hopper-v5", "env.max_episode_steps=100"],
     (256, "tensor", 1)),
    ("td3", ["env=dmc", "env.max_episode_steps=100"], (256, "tensor", 1)),
]


@pytest.mark.parametrize("algo,overrides,expected", PAPER_RUNS,
                         ids=["atari", "minatar", "mujoco", "dmc"])
def test_the_paper_preset_trains_checkpoints_and_resumes_shortened(algo, overrides, expected,
                                                                   tmp_path, capsys):
    """``preset=paper`` run, not only composed: its own storage (memmap for Atari), batch size
    and update schedule (MinAtar: one update per frame, Young & Tian 2019; Atari: one per 4),
    with the horizon, buffer and schedules cut to a few hundred frames; the run checkpoints,
    and a longer relaunch resumes it."""
    short = [
        f"+run_dir={tmp_path}", "preset=paper", "collector.init_random_frames=64",
        "replay_buffer.size=2000", "env.budget.paper.log_every=100",
        "env.budget.paper.eval_every=300", "env.budget.paper.checkpoint_every=100",
        "logger.eval_episodes=1", "logger.progress=false", "network.hidden=[16]",
        "network.num_bins=11", *overrides,
    ]
    with initialize_config_dir(config_dir=str(RECIPES / "conf"), version_base="1.3"):
        cfg = compose(config_name=algo, overrides=[*short, "collector.total_frames=200"])
        longer = compose(config_name=algo, overrides=[*short, "collector.total_frames=400"])
    batch, storage, per_frame = expected
    assert (cfg.optim.batch_size, cfg.replay_buffer.storage) == (batch, storage)
    assert cfg.optim.updates_per_batch / cfg.collector.frames_per_batch == per_frame
    assert train(cfg, algo, BUILDERS[algo])["frames"] == 200
    assert (tmp_path / "checkpoints" / "latest").read_text().strip() == "frames_000000000200"
    if storage == "memmap":  # the buffer lives on disk, in the run directory
        assert any(tmp_path.rglob("*.memmap"))
    capsys.readouterr()
    result = train(longer, algo, BUILDERS[algo])
    assert "at 200 frames" in capsys.readouterr().out
    assert result["frames"] == 400 and np.isfinite(result["eval/return"])


def test_the_recipe_docstrings_list_every_loss_the_recipe_accepts():
    for algo, module in (("dqn", dqn), ("sac", sac), ("td3", td3)):
        listed = module.__doc__.split("Losses (")[1].split(". ")[0]
        for loss in LOSSES[algo]:
            assert f" {loss}" in listed.replace("\n", " ").replace(",", " "), (algo, loss)


@pytest.mark.parametrize(
    "algo,overrides",
    [
        ("sac", ["collector.num_envs=10"]),
        ("td3", ["collector.num_envs=10"]),
        ("dqn", ["env=atari", "collector.num_envs=8", "collector.frames_per_batch=32",
                 "optim.updates_per_batch=8"]),
        ("sac", ["collector.num_workers=2"]),
        ("dqn", ["collector.num_workers=2"]),
    ],
)
@pytest.mark.parametrize("preset", ["cpu", "paper"])
def test_the_readmes_gpu_and_worker_overrides_pass_the_recipes_checks(algo, overrides, preset):
    """The README's advice for GPUs (parallel environments that divide the batch) and for
    collector workers composes and passes the up-front validation for both presets (its
    `collector.num_envs=8` for every recipe and `num_workers=4` were refused: 50 and 4 frames
    per batch), and keeps the update-to-data ratio of the recipe's default."""
    from recipes.config import check_config

    cfg = composed(algo, f"preset={preset}", *overrides)
    check_config(cfg, algo)
    default = composed(algo, f"preset={preset}", *[o for o in overrides if o.startswith("env=")])
    ratio = cfg.optim.updates_per_batch / cfg.collector.frames_per_batch
    assert ratio == default.optim.updates_per_batch / default.collector.frames_per_batch


def test_an_old_checkpoint_that_cannot_be_deleted_is_reported(monkeypatch, tmp_path):
    """Deleting checkpoints beyond ``checkpoint.keep`` that fails warns (it was silent) and
    the new checkpoint is still written."""
    import shutil as shell

    from recipes.checkpointing import Checkpointer

    checkpointer = Checkpointer(tmp_path, keep=1)
    checkpointer.save(1, {"frames": 1})
    real = shell.rmtree

    def failing(path, *args, **kwargs):
        if Path(path).name == "frames_000000000001" and "onerror" in kwargs:
            kwargs["onerror"](os.unlink, str(path), (PermissionError, PermissionError("no"), None))
            return None
        return real(path, *args, **kwargs)

    monkeypatch.setattr("recipes.checkpointing.shutil.rmtree", failing)
    with pytest.warns(RuntimeWarning, match="could not delete old checkpoint file"):
        checkpointer.save(2, {"frames": 2})
    assert checkpointer.latest().name == "frames_000000000002"


@pytest.mark.parametrize("algo,compiled", [("sac", False), ("dqn", False), ("td3", True)])
def test_only_the_logged_update_computes_the_diagnostics(algo, compiled, tmp_path, monkeypatch):
    """The update whose output a log point logs (the batch's last) computes the diagnostics,
    the others skip them (the loss's ``log_diagnostics``, which changes nothing else: see
    tests/test_diagnostics_switch.py), so every logged row has every diagnostic; a compiled
    step keeps them on for every update (toggling would retrace it)."""
    calls = []

    def build(cfg, env, device):
        agent = BUILDERS[algo](cfg, env, device)
        update = agent.update

        def spy(sample, index):
            out = update(sample, index)
            calls.append((agent.loss.log_diagnostics, "projection_error" in out.keys()))
            return out

        agent.update = spy
        return agent

    if compiled:  # traced as compile.enabled=true, without paying for inductor here
        import recipes.compiling

        monkeypatch.setattr(recipes.compiling, "compile_with_warmup", lambda step, **kw: step)
    cfg = tiny(algo, tmp_path, *(["compile.enabled=true"] if compiled else []))
    train(cfg, algo, build)
    assert calls and all(switch == computed for switch, computed in calls)
    steps, v_max = report.read_scalar(tmp_path, "train/v_max")
    for key in ("projection_error", "truncated_mass", "out_of_range_fraction", "target_min"):
        assert np.array_equal(report.read_scalar(tmp_path, f"train/{key}")[0], steps), key
    _, losses = report.read_scalar(tmp_path, "train/loss" if algo == "dqn" else "train/loss_qvalue")
    assert len(losses) == len(steps) and np.isfinite(v_max).all()
    with_diagnostics = sum(computed for _, computed in calls)
    if compiled:
        assert with_diagnostics == len(calls)
    else:  # one update per logged row (learning starts before the first log point)
        assert with_diagnostics == len(steps) < len(calls) / 3


def test_a_run_hung_after_a_signal_dumps_every_threads_traceback():
    """Should even the watchdog not get to run after a caught signal, every thread's traceback
    goes to stderr four grace periods later (faulthandler, from C), so that a hang says where
    it is; a run that gets to :meth:`GracefulExit.finish` cancels it. In a child process: the
    main thread sleeps past the dump, then finishes; another child finishes at once."""
    script = textwrap.dedent("""
        import os, signal, sys, time
        from recipes.checkpointing import GracefulExit

        flag = GracefulExit()
        flag.grace_s = 0.2
        os.kill(os.getpid(), signal.SIGTERM)
        time.sleep(float(sys.argv[1]))  # hung here, as far as the watchdog can tell
        try:
            flag.finish()
        except SystemExit:
            pass
        time.sleep(1.2)  # past the dump's deadline: a cancelled one stays silent
        print("done", flush=True)
    """)
    hung, quick = (
        subprocess.run([PYTHON, "-c", script, wait], cwd=ROOT, env=ENV, capture_output=True,
                       text=True, timeout=100)
        for wait in ("1.5", "0")
    )
    assert hung.stdout.strip().endswith("done") and quick.stdout.strip().endswith("done")
    assert "Thread" in hung.stderr and "time.sleep" not in quick.stderr
    assert "in <module>" in hung.stderr  # the main thread's frame, where it hung
    assert "Thread" not in quick.stderr
