"""DQN with a categorical critic (AHL-Gaussian by default) or any baseline, on CartPole, MinAtar
and Atari.

    .venv/bin/python recipes/dqn.py                          # AHL-Gaussian on CartPole, cpu preset
    .venv/bin/python recipes/dqn.py env=minatar env.name=Breakout loss=hl_gauss
    .venv/bin/python recipes/dqn.py env=atari env.name=Pong preset=paper device=cuda
    .venv/bin/python recipes/dqn.py -m seed=0,1,2 loss=mse,hl_gauss,ahl_gauss,c51

Losses (``loss=``): mse (TorchRL's DQNLoss, as MSEDQNLoss), hl_gauss, ahl_gauss, two_hot,
target_scaled, reward_range, reward_norm, running_stats, c51 (TorchRL's DistributionalDQNLoss,
as C51DQNLoss).
"""

from __future__ import annotations

import common
import hydra
import torch
from omegaconf import DictConfig
from tensordict.nn import TensorDictSequential
from torch import nn
from torchrl.envs import EndOfLifeTransform, EnvBase
from torchrl.modules import DistributionalQValueActor, EGreedyModule, QValueActor
from torchrl.objectives import HardUpdate

from torchrl_ahl import AHLGaussianDQNLoss, C51DQNLoss, CategoricalQValueActor, MSEDQNLoss


def build(cfg: DictConfig, env: EnvBase, device: torch.device) -> common.Agent:
    spec = env.action_spec
    num_actions = spec.shape[-1]
    obs_key = "observation"
    support = common.make_support(cfg)
    name = cfg.loss.name
    if name == "mse":
        actor = QValueActor(common.q_network(cfg, env, num_actions), spec=spec, in_keys=[obs_key])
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
            common.q_network(cfg, env, atoms * num_actions), nn.Unflatten(-1, (atoms, num_actions))
        )
        actor = DistributionalQValueActor(
            net,
            support=torch.linspace(cfg.loss.v_min, cfg.loss.v_max, atoms),
            spec=spec,
            in_keys=[obs_key],
        )
        loss = C51DQNLoss(actor, gamma=cfg.optim.gamma, delay_value=True)
    else:
        actor = CategoricalQValueActor(
            common.q_network(cfg, env, num_actions * support.num_bins),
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
        EndOfLifeTransform().register_keys(loss)  # bootstrap through lost lives: not terminal
    b = common.budget(cfg)
    exploration = EGreedyModule(
        spec,
        eps_init=cfg.dqn.eps_start,
        eps_end=cfg.dqn.eps_end,
        annealing_num_steps=int(b.eps_decay_frames),
    )
    collect_policy = TensorDictSequential(actor, exploration)
    optim = torch.optim.Adam(loss.parameters(), lr=cfg.optim.lr, eps=cfg.optim.adam_eps)
    target_updater = HardUpdate(loss, value_network_update_interval=int(b.target_update_every))
    frames_per_batch = int(cfg.collector.frames_per_batch)

    def update(sample, step):
        out = loss(sample)
        critic_loss = out["loss"]
        optim.zero_grad(set_to_none=True)
        critic_loss.backward()
        if cfg.optim.max_grad_norm:
            nn.utils.clip_grad_norm_(loss.parameters(), cfg.optim.max_grad_norm)
        optim.step()
        target_updater.step()
        return out.detach()

    def after_batch(frames):
        exploration.step(frames_per_batch)

    return common.Agent(
        loss=loss,
        collect_policy=collect_policy,
        eval_policy=actor,
        optimizers={"critic": optim},
        update=update,
        after_batch=after_batch,
    )


@hydra.main(config_path="conf", config_name="dqn", version_base="1.3")
def main(cfg: DictConfig) -> float:
    metrics = common.train(cfg, "dqn", build)
    return metrics.get("eval/return", float("nan"))


if __name__ == "__main__":
    main()
