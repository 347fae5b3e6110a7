"""TD3 with a categorical critic (AHL-Gaussian by default) or any baseline, on Gymnasium MuJoCo,
DMControl and Pendulum.

    .venv/bin/python recipes/td3.py                              # AHL-Gaussian on Pendulum
    .venv/bin/python recipes/td3.py env=mujoco env.name=Walker2d-v5 loss=mse
    .venv/bin/python recipes/td3.py -m seed=0,1,2 loss=mse,hl_gauss,ahl_gauss

Losses (``loss=``): mse (TorchRL's TD3Loss, as MSETD3Loss), hl_gauss, ahl_gauss, two_hot,
target_scaled, reward_range, reward_norm, running_stats. The actor and the target networks are
updated every ``td3.policy_delay`` critic updates (Fujimoto et al. 2018).
"""

from __future__ import annotations

import common
import hydra
import torch
from omegaconf import DictConfig
from sac import make_critic
from tensordict.nn import TensorDictSequential
from torch import nn
from torchrl.envs import EnvBase
from torchrl.modules import MLP, Actor, AdditiveGaussianModule
from torchrl.objectives import SoftUpdate

from torchrl_ahl import AHLGaussianTD3Loss, MSETD3Loss


def build(cfg: DictConfig, env: EnvBase, device: torch.device) -> common.Agent:
    spec = env.action_spec
    obs = env.observation_spec["observation"].shape[-1]
    net = MLP(
        in_features=obs,
        out_features=spec.shape[-1],
        num_cells=list(cfg.network.hidden),
        activation_class=nn.ReLU,
    )
    low, high = spec.space.low, spec.space.high
    scale = nn.Sequential(net, nn.Tanh())
    actor = Actor(_Rescale(scale, low, high), spec=spec, in_keys=["observation"]).to(device)
    support = common.make_support(cfg)
    critic = make_critic(cfg, env, support).to(device)
    kwargs = dict(
        num_qvalue_nets=cfg.td3.num_qvalue_nets,
        action_spec=spec,
        policy_noise=cfg.td3.policy_noise,
        noise_clip=cfg.td3.noise_clip,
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
    actor_optim = torch.optim.Adam(actor_params, lr=cfg.optim.lr, eps=cfg.optim.adam_eps)
    critic_optim = torch.optim.Adam(critic_params, lr=cfg.optim.lr, eps=cfg.optim.adam_eps)
    b = common.budget(cfg)
    exploration = AdditiveGaussianModule(
        spec,
        sigma_init=cfg.td3.exploration_noise,
        sigma_end=cfg.td3.exploration_noise,
        annealing_num_steps=int(b.total_frames),
    ).to(device)
    collect_policy = TensorDictSequential(actor, exploration)
    delay = int(cfg.td3.policy_delay)

    def update(sample, step):
        out = loss(sample)
        critic_optim.zero_grad(set_to_none=True)
        if step % delay == 0:
            actor_optim.zero_grad(set_to_none=True)
            (out["loss_qvalue"] + out["loss_actor"]).backward()
            actor_optim.step()
            target_updater.step()
        else:
            out["loss_qvalue"].backward()
        critic_optim.step()
        return out.detach()

    return common.Agent(
        loss=loss,
        collect_policy=collect_policy,
        eval_policy=actor,
        optimizers={"actor": actor_optim, "critic": critic_optim},
        update=update,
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
    metrics = common.train(cfg, "td3", build)
    return metrics.get("eval/return", float("nan"))


if __name__ == "__main__":
    main()
