"""SAC with a categorical critic (AHL-Gaussian by default) or any baseline, on Gymnasium MuJoCo,
DMControl and Pendulum.

    .venv/bin/python recipes/sac.py                              # AHL-Gaussian on Pendulum
    .venv/bin/python recipes/sac.py env=mujoco env.name=Hopper-v5 loss=hl_gauss
    .venv/bin/python recipes/sac.py env=dmc env.domain=fish env.task=swim preset=paper
    .venv/bin/python recipes/sac.py -m seed=0,1,2 loss=mse,hl_gauss,ahl_gauss

Losses (``loss=``): mse (TorchRL's SACLoss, as MSESACLoss), hl_gauss, ahl_gauss, two_hot,
target_scaled, reward_range, reward_norm, running_stats.
"""

from __future__ import annotations

import common
import hydra
import torch
from omegaconf import DictConfig
from tensordict.nn import NormalParamExtractor, TensorDictModule
from torch import nn
from torchrl.envs import EnvBase
from torchrl.modules import MLP, ProbabilisticActor, TanhNormal, ValueOperator
from torchrl.objectives import SoftUpdate

from torchrl_ahl import AHLGaussianSACLoss, CategoricalQValueCritic, MSESACLoss


def make_critic(cfg: DictConfig, env: EnvBase, support) -> nn.Module:
    """A Q(s, a) network: scalar for MSE, ``num_bins`` logits otherwise."""
    obs = env.observation_spec["observation"].shape[-1]
    act = env.action_spec.shape[-1]
    out = 1 if support is None else support.num_bins
    net = MLP(
        in_features=obs + act,
        out_features=out,
        num_cells=list(cfg.network.hidden),
        activation_class=nn.ReLU,
    )
    if support is None:
        return ValueOperator(net, in_keys=["observation", "action"])
    return CategoricalQValueCritic(net, support)


def build(cfg: DictConfig, env: EnvBase, device: torch.device) -> common.Agent:
    spec = env.action_spec
    obs = env.observation_spec["observation"].shape[-1]
    body = MLP(
        in_features=obs,
        out_features=2 * spec.shape[-1],
        num_cells=list(cfg.network.hidden),
        activation_class=nn.ReLU,
    )
    actor = ProbabilisticActor(
        TensorDictModule(
            nn.Sequential(body, NormalParamExtractor()),
            in_keys=["observation"],
            out_keys=["loc", "scale"],
        ),
        in_keys=["loc", "scale"],
        spec=spec,
        distribution_class=TanhNormal,
        distribution_kwargs={"low": spec.space.low, "high": spec.space.high},
        return_log_prob=False,
    ).to(device)
    support = common.make_support(cfg)
    critic = make_critic(cfg, env, support).to(device)
    kwargs = dict(
        num_qvalue_nets=cfg.sac.num_qvalue_nets, alpha_init=cfg.sac.alpha_init, action_spec=spec
    )
    if support is None:
        loss = MSESACLoss(actor, critic, loss_function=cfg.loss.loss_function, **kwargs)
    else:
        loss = AHLGaussianSACLoss(actor, critic, support=support, **kwargs)
    loss.to(device)
    loss.make_value_estimator(gamma=cfg.optim.gamma)
    target_updater = SoftUpdate(loss, tau=cfg.optim.tau)
    optim = torch.optim.Adam(loss.parameters(), lr=cfg.optim.lr, eps=cfg.optim.adam_eps)

    def update(sample, step):
        out = loss(sample)
        total = out["loss_actor"] + out["loss_qvalue"] + out["loss_alpha"]
        optim.zero_grad(set_to_none=True)
        total.backward()
        if cfg.optim.max_grad_norm:
            nn.utils.clip_grad_norm_(loss.parameters(), cfg.optim.max_grad_norm)
        optim.step()
        target_updater.step()
        return out.detach()

    return common.Agent(
        loss=loss, collect_policy=actor, eval_policy=actor, optimizers={"all": optim}, update=update
    )


@hydra.main(config_path="conf", config_name="sac", version_base="1.3")
def main(cfg: DictConfig) -> float:
    metrics = common.train(cfg, "sac", build)
    return metrics.get("eval/return", float("nan"))


if __name__ == "__main__":
    main()
