"""DQN with a categorical critic (AHL-Gaussian by default) or any baseline, on CartPole, MinAtar
and Atari.

    .venv/bin/python -m recipes.dqn                          # AHL-Gaussian on CartPole, cpu preset
    .venv/bin/python -m recipes.dqn env=minatar env.name=Breakout loss=hl_gauss
    .venv/bin/python -m recipes.dqn env=atari env.name=Pong preset=paper device=cuda
    .venv/bin/python -m recipes.dqn -m seed=0,1,2 loss=mse,hl_gauss,ahl_gauss,c51

Losses (``loss=``, the list is ``recipes.config.LOSSES["dqn"]``): mse (TorchRL's DQNLoss, as
MSEDQNLoss), hl_gauss, ahl_gauss, two_sided, dysel, two_hot, target_scaled, reward_range,
reward_norm, running_stats, simba_v2, brc, c51 (TorchRL's DistributionalDQNLoss, as C51DQNLoss).
"""

from __future__ import annotations

import sys
from pathlib import Path

if not __package__:  # run as a file (python recipes/dqn.py): import the package, not its files
    sys.path[0] = str(Path(__file__).resolve().parents[1])

import hydra
import torch
from omegaconf import DictConfig
from tensordict import TensorDictBase
from tensordict.nn import TensorDictSequential
from torch import nn
from torchrl.data import OneHot
from torchrl.envs import EndOfLifeTransform, EnvBase
from torchrl.modules import DistributionalQValueActor, EGreedyModule, QValueActor
from torchrl.objectives import HardUpdate

from recipes.compiling import accelerate, capturable, with_priority
from recipes.config import budget
from recipes.loop import Agent, train
from recipes.networks import q_network
from recipes.supports import make_support
from torchrl_ahl import AHLGaussianDQNLoss, CategoricalQValueActor, break_ties
from torchrl_ahl.baselines import C51DQNLoss, MSEDQNLoss


def build(cfg: DictConfig, env: EnvBase, device: torch.device) -> Agent:
    """The Q-network of ``cfg.loss``, its loss, epsilon-greedy exploration, one Adam and the
    update step (hard target update every ``budget.target_update_every`` updates)."""
    spec = env.action_spec
    num_actions = spec.shape[-1]
    obs_key = "observation"
    support = make_support(cfg)
    name = cfg.loss.name
    if name == "mse":
        # tied values pick one action (TorchRL's one-hot marks every tied maximum)
        actor = break_ties(
            QValueActor(q_network(cfg, env, num_actions), spec=spec, in_keys=[obs_key])
        )
        loss = MSEDQNLoss(
            actor,
            action_space=spec,
            loss_function=cfg.loss.loss_function,
            delay_value=True,
            double_dqn=cfg.dqn.double_dqn,
        )
    elif name == "c51":
        atoms = int(cfg.loss.num_atoms)
        net = nn.Sequential(
            q_network(cfg, env, atoms * num_actions), nn.Unflatten(-1, (atoms, num_actions))
        )
        actor = break_ties(
            DistributionalQValueActor(
                net,
                support=torch.linspace(cfg.loss.v_min, cfg.loss.v_max, atoms),
                spec=spec,
                in_keys=[obs_key],
            )
        )
        loss = C51DQNLoss(actor, gamma=cfg.optim.gamma, delay_value=True)
    else:
        actor = CategoricalQValueActor(
            q_network(cfg, env, num_actions * support.num_bins),
            support,
            spec,
            in_keys=[obs_key],
        )
        loss = AHLGaussianDQNLoss(
            actor,
            support=support,
            action_space=spec,
            delay_value=True,
            double_dqn=cfg.dqn.double_dqn,
        )
    actor.to(device)
    loss.to(device)
    loss.make_value_estimator(gamma=cfg.optim.gamma)
    if cfg.env.kind == "atari":
        # a lost life is terminal for the value target (no bootstrapping past it), while the
        # episode goes on: the loss reads "end-of-life" (a lost life or a termination, not a
        # truncation; recipes.environments) as its done and terminated keys
        EndOfLifeTransform().register_keys(loss)
    b = budget(cfg)
    exploration = EGreedyModule(
        spec,
        eps_init=cfg.dqn.eps_start,
        eps_end=cfg.dqn.eps_end,
        annealing_num_steps=int(b.eps_decay_frames),
    )
    collect_policy = TensorDictSequential(actor, exploration)
    optim = torch.optim.Adam(
        loss.parameters(), lr=cfg.optim.lr, eps=cfg.optim.adam_eps, capturable=capturable(cfg)
    )
    target_updater = HardUpdate(loss, value_network_update_interval=int(b.target_update_every))
    frames_per_batch = int(cfg.collector.frames_per_batch)
    max_grad_norm = float(cfg.optim.max_grad_norm or 0.0)

    def gradient_step(sample: TensorDictBase) -> TensorDictBase:
        out = loss(sample)
        optim.zero_grad(set_to_none=True)
        out["loss"].backward()
        if max_grad_norm > 0:
            nn.utils.clip_grad_norm_(loss.parameters(), max_grad_norm)
        optim.step()
        return with_priority(out.detach(), sample)

    step = accelerate(gradient_step, cfg)

    def update(sample: TensorDictBase, index: int) -> TensorDictBase:
        out = step(sample)
        # counts updates and copies the online network every interval: a Python counter, so
        # outside the compiled (and captured) step
        target_updater.step()
        return out

    def after_batch(frames: int) -> None:
        exploration.step(frames_per_batch)

    eval_policy = actor
    eval_eps = float(cfg.dqn.get("eval_eps", 0.0))
    if eval_eps > 0:
        one_hot = isinstance(spec, OneHot)
        eval_policy = TensorDictSequential(
            actor, EvaluationEpsilonGreedy(eval_eps, int(num_actions), one_hot)
        )
    return Agent(
        loss=loss,
        collect_policy=collect_policy,
        eval_policy=eval_policy,
        optimizers={"critic": optim},
        update=update,
        after_batch=after_batch,
        stateful={"target_updater": target_updater},
    )


class EvaluationEpsilonGreedy(nn.Module):
    """The evaluation protocol's epsilon-greedy: with probability ``eps`` a uniformly random
    action replaces the greedy one (Mnih et al. 2015 evaluate at 0.05; Machado et al. 2018 and
    Dopamine at 0.001), whatever the exploration type (evaluation runs deterministic, which
    turns TorchRL's ``EGreedyModule`` off). It draws from its own generator, which the loop
    reseeds with the evaluation environment (:meth:`reseed`): the training RNG is untouched,
    and an evaluation at a given frame takes the same actions whether or not the run resumed
    before it."""

    def __init__(self, eps: float, num_actions: int, one_hot: bool, action_key="action"):
        super().__init__()
        self.eps, self.num_actions, self.one_hot = float(eps), int(num_actions), one_hot
        self.action_key = action_key
        self.generator = torch.Generator()

    def reseed(self, seed: int) -> None:
        """Restart the draws from ``seed``."""
        self.generator.manual_seed(int(seed))

    def forward(self, tensordict: TensorDictBase) -> TensorDictBase:
        action = tensordict.get(self.action_key)
        batch = action.shape[:-1] if self.one_hot else action.shape
        explore = torch.rand(batch, generator=self.generator) < self.eps
        random = torch.randint(self.num_actions, batch, generator=self.generator)
        explore, random = explore.to(action.device), random.to(action.device)
        if self.one_hot:
            random = nn.functional.one_hot(random, self.num_actions).to(action.dtype)
            explore = explore.unsqueeze(-1)
        tensordict.set(self.action_key, torch.where(explore, random.to(action.dtype), action))
        return tensordict


@hydra.main(config_path="conf", config_name="dqn", version_base="1.3")
def main(cfg: DictConfig) -> float:
    """Train, resuming from the run directory's last checkpoint; the final evaluation return
    (Hydra's sweepers read it)."""
    metrics = train(cfg, "dqn", build)
    return metrics.get("eval/return", float("nan"))


if __name__ == "__main__":
    main()
