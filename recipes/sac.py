"""SAC with a categorical critic (AHL-Gaussian by default) or any baseline, on Gymnasium MuJoCo,
DMControl and Pendulum.

    .venv/bin/python -m recipes.sac                              # AHL-Gaussian on Pendulum
    .venv/bin/python -m recipes.sac env=mujoco env.name=Hopper-v5 loss=hl_gauss
    .venv/bin/python -m recipes.sac env=dmc env.domain=fish env.task=swim preset=paper
    .venv/bin/python -m recipes.sac -m seed=0,1,2 loss=mse,hl_gauss,ahl_gauss

Losses (``loss=``, the list is ``recipes.config.LOSSES["sac"]``): mse (TorchRL's SACLoss, as
MSESACLoss), hl_gauss, ahl_gauss, two_sided, dysel, two_hot, target_scaled, reward_range,
reward_norm, running_stats, simba_v2, brc. The actor, the critics and the
temperature have an Adam each (as TorchRL's ``sota-implementations/sac``), each with its own
gradient clipping (``optim.max_grad_norm``).
"""

from __future__ import annotations

import sys
from pathlib import Path

if not __package__:  # run as a file (python recipes/sac.py): import the package, not its files
    sys.path[0] = str(Path(__file__).resolve().parents[1])

import hydra
import torch
from omegaconf import DictConfig
from tensordict import TensorDictBase
from tensordict.nn import NormalParamExtractor, TensorDictModule
from torch import nn
from torchrl.envs import EnvBase
from torchrl.modules import MLP, ProbabilisticActor, TanhNormal
from torchrl.objectives import SoftUpdate

from recipes.compiling import accelerate, capturable, with_priority
from recipes.loop import Agent, train
from recipes.networks import make_critic
from recipes.supports import make_support
from torchrl_ahl import AHLGaussianSACLoss
from torchrl_ahl.baselines import MSESACLoss


def build(cfg: DictConfig, env: EnvBase, device: torch.device) -> Agent:
    """A tanh-Gaussian actor, the critic of ``cfg.loss``, its loss, one Adam each for the actor,
    the critics and the temperature, and the update step (soft target update, ``optim.tau``)."""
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
            nn.Sequential(body, NormalParamExtractor(scale_lb=cfg.sac.scale_lb)),
            in_keys=["observation"],
            out_keys=["loc", "scale"],
        ),
        in_keys=["loc", "scale"],
        spec=spec,
        distribution_class=TanhNormal,
        distribution_kwargs={"low": spec.space.low, "high": spec.space.high},
        return_log_prob=False,
    ).to(device)
    support = make_support(cfg)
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
    params = {
        "actor": list(loss.actor_network_params.values(True, True)),
        "critic": list(loss.qvalue_network_params.values(True, True)),
        "alpha": [loss.log_alpha],
    }
    optimizers = {
        name: torch.optim.Adam(
            p, lr=cfg.optim.lr, eps=cfg.optim.adam_eps, capturable=capturable(cfg)
        )
        for name, p in params.items()
    }
    max_grad_norm = float(cfg.optim.max_grad_norm)

    def gradient_step(sample: TensorDictBase) -> TensorDictBase:
        out = loss(sample)
        for optim in optimizers.values():
            optim.zero_grad(set_to_none=True)
        # each loss reaches only its own parameters (the actor's through critics whose
        # parameters it sees detached), so one backward gives each optimizer its gradient
        (out["loss_actor"] + out["loss_qvalue"] + out["loss_alpha"]).backward()
        for name, optim in optimizers.items():
            if max_grad_norm > 0:
                nn.utils.clip_grad_norm_(params[name], max_grad_norm)
            optim.step()
        target_updater.step()
        return with_priority(out.detach(), sample)

    step = accelerate(gradient_step, cfg)

    def update(sample: TensorDictBase, index: int) -> TensorDictBase:
        return step(sample)

    return Agent(
        loss=loss,
        collect_policy=actor,
        eval_policy=actor,
        optimizers=optimizers,
        update=update,
        stateful={"target_updater": target_updater},
    )


@hydra.main(config_path="conf", config_name="sac", version_base="1.3")
def main(cfg: DictConfig) -> float:
    """Train, resuming from the run directory's last checkpoint; the final evaluation return
    (Hydra's sweepers read it)."""
    metrics = train(cfg, "sac", build)
    return metrics.get("eval/return", float("nan"))


if __name__ == "__main__":
    main()
