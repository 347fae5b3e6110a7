"""Reward transforms that put the values on a fixed support instead of moving the support.

The other way to remove the range choice: keep the categorical critic's interval fixed and
divide the rewards by a running scale, so that the values land inside it whatever the task's
reward units.
"""

from __future__ import annotations

import torch
from tensordict import TensorDictBase
from torch import Tensor
from torchrl.envs import Transform

from torchrl_ahl.supports import _check_positive, _check_unit_interval

__all__ = ["SimbaV2RewardScaling"]


class SimbaV2RewardScaling(Transform):
    """SimbaV2's reward scaling (Lee et al. 2025, "Hyperspherical Normalization for Scalable
    Deep Reinforcement Learning", Section 4 and their ``RewardNormalizer``).

    Each environment keeps a running discounted return ``G_t = gamma (1 - d_t) G_{t-1} + r_t``
    (``d_t`` the done flag of the transition that gave ``r_t``, as in SimbaV2's code);
    its variance ``Var[G]`` is tracked with the parallel mean/variance merge of Chan et al.
    (1979) (OpenAI Baselines' ``RunningMeanStd``: mean 0, variance 1, count 1e-4 before any
    data) and ``G_max`` is the largest ``|G|`` seen. A reward sampled for an update is divided by

        ``scale = max(sqrt(Var[G] + 1e-8), G_max / v_max)``,

    so a critic on the fixed support ``[-v_max, v_max]`` (SimbaV2: ``[-5, 5]``) sees returns
    of unit spread whose largest magnitude fits inside the support.

    Collected data is stored unscaled; the statistics move only through :meth:`observe`,
    called with each collected batch (time on the last batch dimension, one leading index per
    environment), and the division happens when the transform is applied to a sampled batch:
    as a replay buffer's ``transform=``, or called on the sample. Evaluation returns are
    unaffected. The statistics are buffers: the transform's ``state_dict`` resumes them.

    Args:
        gamma: the discount of the running return, in [0, 1).
        v_max: the upper end of the critic's fixed support, > 0 (SimbaV2: 5).
        num_envs: environments of the collected batches (their leading batch size), >= 1.
        in_keys: the reward entries divided (default ``("next", "reward")``).

    Examples:
        >>> import torch
        >>> from tensordict import TensorDict
        >>> scaling = SimbaV2RewardScaling(gamma=0.5, v_max=5.0)
        >>> batch = TensorDict({"next": {"reward": torch.full((4, 1), 2.0),
        ...     "done": torch.zeros(4, 1, dtype=torch.bool)}}, [4])
        >>> scaling.observe(batch)          # G = 2, 3, 3.5, 3.75
        >>> round(scaling.scale.item(), 4)  # max(std(G), 3.75 / 5)
        0.75
        >>> scaling(batch)["next", "reward"][0].item()
        2.6666667461395264
    """

    def __init__(
        self,
        gamma: float,
        v_max: float = 5.0,
        *,
        num_envs: int = 1,
        in_keys: list | None = None,
    ) -> None:
        self.gamma = _check_unit_interval("gamma", gamma, low_open=False, high_open=True)
        self.v_max = _check_positive("v_max", v_max)
        if isinstance(num_envs, bool) or not isinstance(num_envs, int) or num_envs < 1:
            raise ValueError(f"num_envs must be an integer >= 1, got {num_envs!r}")
        keys = [("next", "reward")] if in_keys is None else list(in_keys)
        super().__init__(in_keys=keys, out_keys=keys)
        self.num_envs = num_envs
        self.register_buffer("running_return", torch.zeros(num_envs, dtype=torch.float64))
        self.register_buffer("return_mean", torch.zeros((), dtype=torch.float64))
        self.register_buffer("return_var", torch.ones((), dtype=torch.float64))
        self.register_buffer("count", torch.full((), 1e-4, dtype=torch.float64))
        self.register_buffer("return_max", torch.zeros((), dtype=torch.float64))

    @property
    def scale(self) -> Tensor:
        """The current divisor of the rewards, ``max(sqrt(Var[G] + 1e-8), G_max / v_max)``."""
        return torch.maximum((self.return_var + 1e-8).sqrt(), self.return_max / self.v_max)

    @torch.no_grad()
    def observe(self, batch: TensorDictBase) -> None:
        """Advance every environment's running return through a collected batch and merge the
        returns into the statistics.

        ``batch`` has shape ``(T,)`` for one environment or ``(*envs, T)``, time last, with
        ``("next", "reward")`` and ``("next", "done")``; non-finite rewards are skipped.

        Raises:
            KeyError: naming the reward or done entry the batch lacks.
            ValueError: when the batch's environments are not ``num_envs``, or its rewards or
                dones are not one per transition.
        """
        entries = {"reward": self.in_keys[0], "done": ("next", "done")}
        found = {name: batch.get(key, None) for name, key in entries.items()}
        for name, value in found.items():
            if value is None:
                raise KeyError(
                    f"{type(self).__name__}.observe needs the batch's {entries[name]!r} entry "
                    f"(batch keys: {sorted(map(str, batch.keys(True, True)))[:8]})"
                )
            if value.numel() != batch.numel():
                raise ValueError(
                    f"{type(self).__name__}.observe needs one {name} per transition: "
                    f"{entries[name]!r} has shape {tuple(value.shape)} for a batch of size "
                    f"{tuple(batch.batch_size)} (a scalar reward has a trailing 1)"
                )
        reward, done = found["reward"], found["done"]
        steps = batch.batch_size[-1] if batch.batch_dims else 1
        if steps == 0:
            return
        envs = batch.numel() // steps
        if envs != self.num_envs:
            raise ValueError(
                f"the batch holds {envs} environments (batch size {tuple(batch.batch_size)}, time "
                f"last) but the transform was built with num_envs={self.num_envs}"
            )
        # on the statistics' device (collected batches are stored on the CPU)
        device = self.running_return.device
        reward = reward.reshape(envs, steps).to(device, torch.float64)
        done = done.reshape(envs, steps).to(device)
        finite = torch.isfinite(reward)
        reward = torch.where(finite, reward, 0.0)
        g = self.running_return.clone()
        returns = []
        for t in range(steps):
            # SimbaV2's order (and gymnasium's NormalizeReward's): the done of the same
            # transition as r_t clears the return before r_t is added, so a terminal step's
            # return is its reward alone
            g = self.gamma * torch.where(done[:, t], 0.0, g) + reward[:, t]
            returns.append(g)
        self.running_return.copy_(g)
        returns = torch.stack(returns, -1)[finite]
        if returns.numel() == 0:
            return
        self._merge(returns)
        self.return_max.copy_(torch.maximum(self.return_max, returns.abs().max()))

    def _merge(self, x: Tensor) -> None:
        # Chan et al.'s parallel update of a mean and variance with a batch of n values
        n = x.numel()
        mean, var = x.mean(), x.var(unbiased=False)
        total = self.count + n
        delta = mean - self.return_mean
        m2 = self.return_var * self.count + var * n + delta.pow(2) * self.count * n / total
        self.return_mean.add_(delta * n / total)
        self.return_var.copy_(m2 / total)
        self.count.copy_(total)

    def _apply_transform(self, reward: Tensor) -> Tensor:
        return reward / self.scale.to(reward.device, reward.dtype)

    def _inv_apply_transform(self, reward: Tensor) -> Tensor:
        return reward  # stored unscaled

    def forward(self, tensordict: TensorDictBase) -> TensorDictBase:
        """The batch with its rewards divided by :attr:`scale` (a new tensordict)."""
        return self._call(tensordict.copy())

    def extra_repr(self) -> str:
        return f"gamma={self.gamma}, v_max={self.v_max}, num_envs={self.num_envs}"
