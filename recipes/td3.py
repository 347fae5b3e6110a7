"""TD3 with a categorical critic (AHL-Gaussian by default) or any baseline, on Gymnasium MuJoCo,
DMControl and Pendulum.

    .venv/bin/python -m recipes.td3                              # AHL-Gaussian on Pendulum
    .venv/bin/python -m recipes.td3 env=mujoco env.name=Walker2d-v5 loss=mse
    .venv/bin/python -m recipes.td3 -m seed=0,1,2 loss=mse,hl_gauss,ahl_gauss

Losses (``loss=``, the list is ``recipes.config.LOSSES["td3"]``): mse (TorchRL's TD3Loss, as
MSETD3Loss), hl_gauss, ahl_gauss, two_sided, dysel, two_hot, target_scaled, reward_range,
reward_norm, running_stats, simba_v2, brc. As in Fujimoto et al. 2018, the critics
are updated at every step, the actor and then the target networks every ``td3.policy_delay``
steps, and the noises (``td3.policy_noise``, ``td3.noise_clip``, ``td3.exploration_noise``) are
fractions of the largest action.
"""

from __future__ import annotations

import sys
from functools import partial
from pathlib import Path

if not __package__:  # run as a file (python recipes/td3.py): import the package, not its files
    sys.path[0] = str(Path(__file__).resolve().parents[1])

import hydra
import torch
from omegaconf import DictConfig
from tensordict import TensorDictBase
from tensordict.nn import TensorDictSequential
from torch import nn
from torchrl.data import TensorSpec
from torchrl.envs import EnvBase
from torchrl.modules import MLP, Actor, AdditiveGaussianModule
from torchrl.objectives import SoftUpdate

from recipes.compiling import accelerate, capturable, with_priority
from recipes.loop import Agent, train
from recipes.networks import make_critic
from recipes.supports import make_support
from torchrl_ahl import AHLGaussianTD3Loss
from torchrl_ahl.baselines import MSETD3Loss


def max_action(spec: TensorSpec) -> float:
    """The half-width of a symmetric action box, the unit of TD3's noises ("max action").

    Raises:
        ValueError: when the box is not the same symmetric interval in every dimension, where
            one scalar noise cannot be relative to every dimension's range.
    """
    low, high = spec.space.low, spec.space.high
    if not (torch.allclose(low, -high) and torch.allclose(high, high.flatten()[0])):
        raise ValueError(
            f"td3.policy_noise, td3.noise_clip and td3.exploration_noise are fractions of the "
            f"largest action, which needs actions in one symmetric interval [-a, a]; this "
            f"environment's action bounds are low={low.tolist()}, high={high.tolist()}"
        )
    return float(high.flatten()[0])


def build(cfg: DictConfig, env: EnvBase, device: torch.device) -> Agent:
    """A deterministic tanh actor scaled to the action bounds, the critic of ``cfg.loss``, its
    loss, one Adam each for the actor and the critics, Gaussian exploration and the update step
    (delayed actor and soft target updates)."""
    spec = env.action_spec
    obs = env.observation_spec["observation"].shape[-1]
    net = MLP(
        in_features=obs,
        out_features=spec.shape[-1],
        num_cells=list(cfg.network.hidden),
        activation_class=nn.ReLU,
    )
    low, high = spec.space.low, spec.space.high
    actor = Actor(
        _Rescale(nn.Sequential(net, nn.Tanh()), low, high), spec=spec, in_keys=["observation"]
    ).to(device)
    support = make_support(cfg)
    critic = make_critic(cfg, env, support).to(device)
    scale = max_action(spec)
    kwargs = dict(
        num_qvalue_nets=cfg.td3.num_qvalue_nets,
        action_spec=spec,
        policy_noise=cfg.td3.policy_noise * scale,
        noise_clip=cfg.td3.noise_clip * scale,
    )
    if support is None:
        loss = MSETD3Loss(actor, critic, loss_function=cfg.loss.loss_function, **kwargs)
    else:
        loss = AHLGaussianTD3Loss(actor, critic, support=support, **kwargs)
    loss.to(device)
    loss.make_value_estimator(gamma=cfg.optim.gamma)
    target_updater = SoftUpdate(loss, tau=cfg.optim.tau)
    actor_params = list(loss.actor_network_params.values(True, True))
    critic_params = list(loss.qvalue_network_params.values(True, True))
    adam = dict(lr=cfg.optim.lr, eps=cfg.optim.adam_eps, capturable=capturable(cfg))
    actor_optim = torch.optim.Adam(actor_params, **adam)
    critic_optim = torch.optim.Adam(critic_params, **adam)
    exploration = AdditiveGaussianModule(
        spec,
        sigma_init=cfg.td3.exploration_noise * scale,
        sigma_end=cfg.td3.exploration_noise * scale,
        annealing_num_steps=int(cfg.collector.total_frames),
    ).to(device)
    collect_policy = TensorDictSequential(actor, exploration)
    delay = int(cfg.td3.policy_delay)
    max_grad_norm = float(cfg.optim.max_grad_norm)

    def gradient_step(sample: TensorDictBase, update_actor: bool) -> TensorDictBase:
        # TD3Loss's forward: the critics' loss (the support's step, the priority, the logged
        # terms; its actor loss, on the critics before their step, is only logged)
        out = loss(sample)
        critic_optim.zero_grad(set_to_none=True)
        out["loss_qvalue"].backward()
        if max_grad_norm > 0:
            nn.utils.clip_grad_norm_(critic_params, max_grad_norm)
        critic_optim.step()
        if update_actor:
            # the actor against the critics just stepped (Fujimoto et al. 2018, TorchRL's
            # sota-implementations/td3); its loss sees their parameters detached
            actor_optim.zero_grad(set_to_none=True)
            loss_actor, _ = loss.actor_loss(sample)
            loss_actor.backward()
            if max_grad_norm > 0:
                nn.utils.clip_grad_norm_(actor_params, max_grad_norm)
            actor_optim.step()
            target_updater.step()  # after both steps: the targets track the updated networks
            out.set("loss_actor", loss_actor)
        return with_priority(out.detach(), sample)

    # one step (one graph, one capture) per branch: a captured graph replays the branch it took
    critic_and_actor_step = accelerate(partial(gradient_step, update_actor=True), cfg)
    critic_step = accelerate(partial(gradient_step, update_actor=False), cfg)

    def update(sample: TensorDictBase, index: int) -> TensorDictBase:
        # the actor every policy_delay-th update, the first after policy_delay critic updates
        # (Fujimoto et al.'s total_it % policy_freq == 0, counted from 1)
        return (critic_and_actor_step if (index + 1) % delay == 0 else critic_step)(sample)

    return Agent(
        loss=loss,
        collect_policy=collect_policy,
        eval_policy=actor,
        optimizers={"actor": actor_optim, "critic": critic_optim},
        update=update,
        stateful={"target_updater": target_updater},
    )


class _Rescale(nn.Module):
    """Maps a tanh output in [-1, 1] to the action bounds."""

    def __init__(self, module: nn.Module, low: torch.Tensor, high: torch.Tensor) -> None:
        super().__init__()
        self.module = module
        self.register_buffer("loc", (high + low) / 2)
        self.register_buffer("scale", (high - low) / 2)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return self.loc + self.scale * self.module(x)


@hydra.main(config_path="conf", config_name="td3", version_base="1.3")
def main(cfg: DictConfig) -> float:
    """Train, resuming from the run directory's last checkpoint; the final evaluation return
    (Hydra's sweepers read it)."""
    metrics = train(cfg, "td3", build)
    return metrics.get("eval/return", float("nan"))


if __name__ == "__main__":
    main()
