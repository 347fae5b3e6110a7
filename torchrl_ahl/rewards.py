"""Reward transforms that put the values on a fixed support instead of moving the support.

The other way to remove the range choice: keep the categorical critic's interval fixed and
divide the rewards by a running scale, so that the values land inside it whatever the task's
reward units. Two published schemes, one interface (:class:`RunningRewardScaling`; not
TorchRL's ``RewardScaling``, a fixed affine map of the rewards):

- :class:`SimbaV2RewardScaling` (Lee et al. 2025): the spread of a running discounted return;
- :class:`BRCReturnNormalization` (Nauman et al. 2025): the largest discounted return of the
  finished trajectories.
"""

from __future__ import annotations

import math

import torch
from tensordict import TensorDictBase
from torch import Tensor
from torchrl.envs import Transform

from torchrl_ahl.supports import _check_integer, _check_positive, _check_unit_interval

__all__ = ["BRCReturnNormalization", "RunningRewardScaling", "SimbaV2RewardScaling"]


class RunningRewardScaling(Transform):
    """A running divisor of the rewards sampled for an update, for a critic on a fixed support.

    Collected data is stored unscaled; the statistics move only through :meth:`observe`,
    called with each collected batch (time on the last batch dimension, one leading index per
    environment), and the division by :attr:`scale` happens when the transform is applied to a
    sampled batch: as a replay buffer's ``transform=``, or called on the sample. Evaluation
    returns are unaffected. The statistics are buffers: the transform's ``state_dict`` resumes
    them, and :meth:`load_statistics` resumes them with another number of environments.

    Subclasses define :attr:`scale` and :meth:`_observe`, may read the loss in :meth:`track`,
    and say through :attr:`ready` whether their scale has seen enough to be used (the recipes
    make no update before it has).

    Args:
        gamma: the discount of the returns, in [0, 1).
        v_max: the upper end of the critic's fixed support, > 0.
        num_envs: environments of the collected batches (their leading batch size), >= 1.
        in_keys: the reward entries divided (default ``("next", "reward")``).
    """

    #: the buffers that belong to the environments' current episodes (one entry per
    #: environment): :meth:`load_statistics` starts them afresh
    episode_buffers: tuple[str, ...] = ()
    #: the optional done flags :meth:`_observe` reads, beyond ``("next", "done")``
    reads: tuple[str, ...] = ()

    def __init__(
        self,
        gamma: float,
        v_max: float,
        *,
        num_envs: int = 1,
        in_keys: list | None = None,
    ) -> None:
        if type(self) is RunningRewardScaling:
            raise TypeError(
                "RunningRewardScaling is the interface; build one of its implementations: "
                "SimbaV2RewardScaling or BRCReturnNormalization"
            )
        self.gamma = _check_unit_interval("gamma", gamma, low_open=False, high_open=True)
        self.v_max = _check_positive("v_max", v_max)
        num_envs = _check_integer("num_envs", num_envs, 1)
        keys = [("next", "reward")] if in_keys is None else list(in_keys)
        super().__init__(in_keys=keys, out_keys=keys)
        self.num_envs = num_envs

    @property
    def scale(self) -> Tensor:
        """The current divisor of the rewards (a 0-d tensor)."""
        raise NotImplementedError

    @property
    def ready(self) -> bool:
        """Whether :attr:`scale` has seen what it needs (always, unless a subclass says)."""
        return True

    @torch.no_grad()
    def observe(self, batch: TensorDictBase) -> None:
        """Move the statistics through a collected batch.

        ``batch`` has shape ``(T,)`` for one environment or ``(*envs, T)``, time last, with
        ``("next", "reward")`` and ``("next", "done")`` (and, where a subclass reads them,
        :attr:`reads`: ``("next", "terminated")`` and ``("next", "truncated")``). The batch is
        not modified.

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
        for name in self.reads:
            entries[name] = ("next", name)
        optional = {name: batch.get(entries[name], None) for name in self.reads}
        for name, value in {**found, **optional}.items():
            if value is not None and value.numel() != batch.numel():
                raise ValueError(
                    f"{type(self).__name__}.observe needs one {name} per transition: "
                    f"{entries[name]!r} has shape {tuple(value.shape)} for a batch of size "
                    f"{tuple(batch.batch_size)} (a scalar entry has a trailing 1)"
                )
        steps = batch.batch_size[-1] if batch.batch_dims else 1
        if steps == 0:
            return
        envs = batch.numel() // steps
        if envs != self.num_envs:
            raise ValueError(
                f"the batch holds {envs} environments (batch size {tuple(batch.batch_size)}, time "
                f"last) but the transform was built with num_envs={self.num_envs}"
            )

        def rows(value: Tensor | None) -> Tensor | None:
            return None if value is None else value.reshape(envs, steps)

        self._observe(
            rows(found["reward"]).to(torch.float64),
            rows(found["done"]).bool(),
            rows(optional.get("terminated")),
            rows(optional.get("truncated")),
        )

    def _observe(
        self, reward: Tensor, done: Tensor, terminated: Tensor | None, truncated: Tensor | None
    ) -> None:
        """The statistics' update: every entry of shape ``(num_envs, T)``, on the batch's
        device, views of the batch's (not to be written); ``terminated`` and ``truncated`` are
        ``None`` where the batch lacks them or :attr:`reads` leaves them out."""
        raise NotImplementedError

    def track(self, loss: torch.nn.Module) -> None:
        """Read what :attr:`scale` needs from the loss, before a sampled batch is scaled
        (the recipes call it before every update). Nothing by default."""

    def load_statistics(self, state: dict[str, Tensor]) -> None:
        """Load a ``state_dict`` saved by a run that may have had another number of
        environments: the statistics resume, the episodes in progress start afresh (a resumed
        collector starts new episodes)."""
        state = dict(state)
        for name in self.episode_buffers:
            state[name] = torch.zeros_like(getattr(self, name))
        self.load_state_dict(state)

    def _apply_transform(self, reward: Tensor) -> Tensor:
        return reward / self.scale.to(reward.device, reward.dtype)

    def _inv_apply_transform(self, reward: Tensor) -> Tensor:
        return reward  # stored unscaled

    def forward(self, tensordict: TensorDictBase) -> TensorDictBase:
        """The batch with its rewards divided by :attr:`scale` (a new tensordict)."""
        return self._call(tensordict.copy())

    def extra_repr(self) -> str:
        return f"gamma={self.gamma}, v_max={self.v_max}, num_envs={self.num_envs}"


class SimbaV2RewardScaling(RunningRewardScaling):
    """SimbaV2's reward scaling (Lee et al. 2025, "Hyperspherical Normalization for Scalable
    Deep Reinforcement Learning", Section 4 and their ``RewardNormalizer``).

    Each environment keeps a running discounted return ``G_t = gamma (1 - d_t) G_{t-1} + r_t``
    (``d_t`` the done flag of the transition that gave ``r_t``, as in SimbaV2's code);
    its variance ``Var[G]`` is tracked with the parallel mean/variance merge of Chan et al.
    (1979) (OpenAI Baselines' ``RunningMeanStd``: mean 0, variance 1, count 1e-4 before any
    data) and ``G_max`` is the largest ``|G|`` seen. A reward sampled for an update is divided by

        ``scale = max(sqrt(Var[G] + 1e-8), G_max / v_max)``,

    so a critic on the fixed support ``[-v_max, v_max]`` (SimbaV2: ``[-5, 5]``) sees returns
    of unit spread whose largest magnitude fits inside the support. Non-finite rewards are
    skipped. See :class:`RunningRewardScaling` for how it is fed and applied.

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

    episode_buffers = ("running_return",)

    def __init__(
        self,
        gamma: float,
        v_max: float = 5.0,
        *,
        num_envs: int = 1,
        in_keys: list | None = None,
    ) -> None:
        super().__init__(gamma, v_max, num_envs=num_envs, in_keys=in_keys)
        self.register_buffer("running_return", torch.zeros(num_envs, dtype=torch.float64))
        self.register_buffer("return_mean", torch.zeros((), dtype=torch.float64))
        self.register_buffer("return_var", torch.ones((), dtype=torch.float64))
        self.register_buffer("count", torch.full((), 1e-4, dtype=torch.float64))
        self.register_buffer("return_max", torch.zeros((), dtype=torch.float64))

    @property
    def scale(self) -> Tensor:
        """The current divisor of the rewards, ``max(sqrt(Var[G] + 1e-8), G_max / v_max)``."""
        return torch.maximum((self.return_var + 1e-8).sqrt(), self.return_max / self.v_max)

    def _observe(
        self, reward: Tensor, done: Tensor, terminated: Tensor | None, truncated: Tensor | None
    ) -> None:
        # on the statistics' device (collected batches are stored on the CPU)
        device = self.running_return.device
        reward, done = reward.to(device), done.to(device)
        finite = torch.isfinite(reward)
        reward = torch.where(finite, reward, 0.0)
        g = self.running_return.clone()
        returns = []
        for t in range(reward.shape[-1]):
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


class BRCReturnNormalization(RunningRewardScaling):
    """BRC's return normalisation (Nauman et al. 2025, "Bigger, Regularized, Categorical:
    High-Capacity Value Functions are Efficient Multi-Task Learners", and their
    ``RewardNormalizer``).

    When a trajectory ends, the discounted return from each of its steps is computed backwards,
    ``v_i = r_i + gamma v_{i+1}``, from ``v_n = 0`` where it terminated and from
    ``v_n = mean(r) / (1 - gamma)`` where it was truncated (its mean reward for the rest of an
    effective horizon). ``G`` is the largest ``|v_i|`` of all finished trajectories. A reward
    sampled for an update is divided by

        ``scale = (G - alpha * target_entropy / (2 (1 - gamma))) / v_max``,

    so that the largest return seen, plus half of the entropy bonus a SAC critic adds at
    ``alpha`` (``target_entropy`` is negative for a continuous action), fits inside the
    critic's fixed support ``[-v_max, v_max]`` (BRC: ``[-10, 10]``). ``alpha`` and
    ``target_entropy`` come from the loss (:meth:`track`: a TorchRL ``SACLoss``'s
    ``log_alpha`` and ``target_entropy``); they are 0 for a loss without a temperature (DQN,
    TD3), where the scale is ``G / v_max``.

    One statistic serves every environment (they run the same task; BRC keeps one per task of
    its multi-task runs). Where this differs from the reference, or the reference is undefined:

    - the scale is :attr:`ready` once a trajectory has ended, and the recipes make no update
      before (the reference trains after a fixed warm-up, then divides by infinity if no
      trajectory has ended yet); while it is not a positive finite number (every finished
      return 0) rewards pass unscaled (scale 1), where the reference divides by 0;
    - :meth:`track` refuses a positive target entropy (discrete SAC), whose bonus term would
      shrink the scale towards 0;
    - a step both terminated and truncated counts as terminated, with nothing to bootstrap
      (the reference bootstraps whenever truncated); without a ``("next", "truncated")``
      entry every end is a termination;
    - non-finite returns are left out of ``G``;
    - the episodes in progress are not saved: a resumed run (:meth:`load_statistics`) starts
      new ones, as its collector does.

    Args:
        gamma: the discount of the returns, in [0, 1) (the critic's).
        v_max: the upper end of the critic's fixed support, > 0 (BRC: 10).
        num_envs: environments of the collected batches (their leading batch size), >= 1.
        in_keys: the reward entries divided (default ``("next", "reward")``).

    Examples:
        >>> import torch
        >>> from tensordict import TensorDict
        >>> norm = BRCReturnNormalization(gamma=0.5, v_max=10.0)
        >>> done = torch.tensor([False, False, True]).unsqueeze(-1)
        >>> batch = TensorDict({"next": {"reward": torch.tensor([[4.0], [2.0], [8.0]]),
        ...     "done": done, "terminated": done}}, [3])
        >>> norm.observe(batch)   # v = 8, 2 + 4 = 6, 4 + 3 = 7: G = 8
        >>> norm.scale.item()
        0.8
    """

    reads = ("terminated", "truncated")

    def __init__(
        self,
        gamma: float,
        v_max: float = 10.0,
        *,
        num_envs: int = 1,
        in_keys: list | None = None,
    ) -> None:
        super().__init__(gamma, v_max, num_envs=num_envs, in_keys=in_keys)
        self.register_buffer("return_min", torch.full((), math.inf, dtype=torch.float64))
        self.register_buffer("return_max", torch.full((), -math.inf, dtype=torch.float64))
        self.register_buffer("temperature", torch.zeros((), dtype=torch.float64))
        self.register_buffer("target_entropy", torch.zeros((), dtype=torch.float64))
        # each environment's rewards since its trajectory began (CPU, float64)
        self._pending: list[list[Tensor]] = [[] for _ in range(num_envs)]
        self._ended = False  # whether G exists: ready without reading the buffers (a GPU sync)
        self._entropy_of = None  # the loss's target entropy last read (and checked) by track

    @property
    def scale(self) -> Tensor:
        """The current divisor of the rewards: ``(G - alpha * target_entropy / (2 (1 -
        gamma))) / v_max``, or 1 where that is not a positive finite number."""
        largest = torch.maximum(self.return_max, self.return_min.abs())
        bonus = self.temperature * self.target_entropy / (2 * (1 - self.gamma))
        scale = (largest - bonus) / self.v_max
        return torch.where(torch.isfinite(scale) & (scale > 0), scale, 1.0)

    @property
    def ready(self) -> bool:
        """Whether a trajectory has ended (``G`` exists)."""
        return self._ended

    def _load_from_state_dict(self, state_dict, prefix, *args, **kwargs) -> None:
        super()._load_from_state_dict(state_dict, prefix, *args, **kwargs)
        self._ended = bool(self.return_max >= self.return_min)  # one read, at load

    def track(self, loss: torch.nn.Module) -> None:
        """Take ``alpha`` and ``target_entropy`` from a SAC loss (TorchRL's ``SACLoss`` and its
        subclasses: ``exp(log_alpha)`` within its ``min_alpha``/``max_alpha``, as the loss's
        own ``_alpha`` reads it); a loss without ``log_alpha`` (DQN, TD3) changes neither
        (both 0 unless set before). The target entropy, a constant of the loss, is read and
        checked once per tensor the loss returns for it (TorchRL's: one buffer), so the
        per-update call makes no host sync; ``alpha`` is read at every call.

        Raises:
            ValueError: for a positive target entropy (a discrete SAC's, ``DiscreteSACLoss``):
                the bonus term, meant to widen the scale by the entropy bonus of a continuous
                policy, would shrink it towards 0 as alpha grows and blow the rewards up.
        """
        log_alpha = getattr(loss, "log_alpha", None)
        if log_alpha is None:
            return
        source = loss.target_entropy
        if source is not self._entropy_of:
            target_entropy = torch.as_tensor(source)
            if bool(target_entropy > 0):
                raise ValueError(
                    f"BRCReturnNormalization needs a target entropy <= 0 (a continuous SAC's, "
                    f"-action_dim), got {target_entropy.item():g} from {type(loss).__name__}: "
                    "BRC's entropy term is defined for continuous actions; a discrete SAC is "
                    "not supported"
                )
            with torch.no_grad():
                self.target_entropy.copy_(target_entropy)
            self._entropy_of = source
        with torch.no_grad():
            low = getattr(loss, "min_log_alpha", None)
            high = getattr(loss, "max_log_alpha", None)
            log_alpha = log_alpha.detach()
            if low is not None or high is not None:
                log_alpha = log_alpha.clamp(low, high)
            self.temperature.copy_(log_alpha.exp())

    def _observe(
        self, reward: Tensor, done: Tensor, terminated: Tensor | None, truncated: Tensor | None
    ) -> None:
        reward, done = reward.cpu(), done.cpu()
        # not in place: the flags are views of the caller's batch
        bootstrap = torch.zeros_like(done) if truncated is None else truncated.cpu().bool()
        if terminated is not None:
            bootstrap = bootstrap & ~terminated.cpu().bool()
        low, high = math.inf, -math.inf
        for env, ends in enumerate(done):
            start = 0
            for t in ends.nonzero().flatten().tolist():
                pieces = [*self._pending[env], reward[env, start : t + 1]]
                self._pending[env] = []
                for value in self._returns(torch.cat(pieces), bool(bootstrap[env, t])):
                    low, high = min(low, value), max(high, value)
                start = t + 1
            if start < reward.shape[-1]:  # a copy: the batch may be a collector's, reused
                self._pending[env].append(reward[env, start:].clone())
        if high >= low:  # one copy to the statistics' device per batch
            self.return_min.clamp_(max=low)
            self.return_max.clamp_(min=high)
            self._ended = True

    def _returns(self, rewards: Tensor, truncated: bool) -> list[float]:
        """The finite discounted returns from every step of one finished trajectory."""
        following = rewards.mean().item() / (1 - self.gamma) if truncated else 0.0
        values = []
        for r in reversed(rewards.tolist()):
            following = r + self.gamma * following
            values.append(following)
        return [v for v in values if math.isfinite(v)]

    def load_statistics(self, state: dict[str, Tensor]) -> None:
        """See :meth:`RunningRewardScaling.load_statistics`; the trajectories in progress are
        dropped."""
        super().load_statistics(state)
        self._pending = [[] for _ in range(self.num_envs)]
