"""Support strategies: where the bins of a categorical critic lie, and how that changes.

A support owns the interval ``[v_min, v_max]`` of a categorical critic with a fixed number of
bins, and the rule that moves it. Losses only ever call the interface of :class:`Support`
(``encode``, ``decode``, ``projection_error``, ``update``); they never know which strategy they
hold. All state lives in buffers, so ``state_dict`` round-trips it exactly and the user's
optimizer (built over ``loss.parameters()``) never sees it.

Strategies:

- :class:`FixedSupport`: plain HL-Gauss (Farebrother et al. 2024) or two-hot on a fixed interval.
- :class:`AdaptiveSupport`: AHL-Gaussian, the interval learned by gradient descent on the mean
  squared projection error of the Bellman targets ("Adaptive HL-Gaussian: A Value Function
  Learning Method with Dynamic Support Adjustment", ICLR 2025 submission).
- :class:`TargetScaledSupport`, :class:`RewardRangeSupport`,
  :class:`NormalisedRewardSupport`, :class:`RunningStatsSupport`: the non-learning heuristics
  the AHL paper compares against (its methods 1 to 3) and a running-statistics rule.

Non-finite targets (or rewards, where a strategy reads them) never corrupt a support: a batch
containing one is skipped whole, and counted in the ``num_skipped_updates`` buffer. On a GPU
and under ``torch.compile`` the check is done on the device (``torch.where``), without a host
sync; eagerly on the CPU, where a sync is free, such a batch is skipped before any work.
"""

from __future__ import annotations

import functools
import math
import numbers
from statistics import NormalDist
from typing import Literal

import torch
from torch import Tensor, nn

from torchrl_ahl import functional as F

__all__ = [
    "Support",
    "IntervalSupport",
    "FixedSupport",
    "AdaptiveSupport",
    "TargetScaledSupport",
    "RewardRangeSupport",
    "NormalisedRewardSupport",
    "RunningStatsSupport",
    "TwoSidedAdaptiveSupport",
    "DySELSupport",
    "quiet_reach",
]

Encoding = Literal["hl_gauss", "two_hot"]
ENCODINGS = ("hl_gauss", "two_hot")
# Smallest half-width any heuristic may produce, so that v_min < v_max always holds.
_MIN_HALF_WIDTH = 1e-3


def _graphless(x: Tensor) -> Tensor:
    """``x`` detached, without an operator call when it carries no graph (the intervals'
    buffers: every encoding reads them)."""
    return x.detach() if x.requires_grad else x


def _lerp(start: float, end: float, weight: float) -> float:
    """``torch.lerp`` on Python floats, by its formula: exactly ``start`` at weight 0 and
    ``end`` at weight 1."""
    if abs(weight) < 0.5:
        return start + weight * (end - start)
    return end - (end - start) * (1.0 - weight)


def _symlog(x: float) -> float:
    """:func:`torchrl_ahl.functional.symlog` of a Python float."""
    return math.copysign(math.log1p(abs(x)), x)


def _symexp(x: float) -> float:
    """:func:`torchrl_ahl.functional.symexp` of a Python float (infinite where it overflows,
    as the tensor's is, not an ``OverflowError``)."""
    try:
        return math.copysign(math.expm1(abs(x)), x)
    except OverflowError:
        return math.copysign(math.inf, x)


def _store(buffer: Tensor, values: list) -> None:
    """Write the Python ``values`` into the small CPU ``buffer`` (one copy, none if equal)."""
    if buffer.tolist() != values:
        buffer.copy_(torch.tensor(values, dtype=buffer.dtype))


def _on_host(x: Tensor) -> bool:
    """Whether work on ``x`` runs eagerly on the CPU: there reading a scalar back costs no
    device sync, and Python arithmetic on a few scalars is cheaper than the operator calls it
    replaces (each about 4 us on a CPU, whatever the size). Not under ``torch.compile``, whose
    graphs must not branch on data."""
    return x.device.type == "cpu" and not torch.compiler.is_compiling()


def _check_finite(name: str, value: float) -> float:
    # numbers.Real: NumPy's scalars too (np.float32 is no Python float); never a bool
    if not isinstance(value, numbers.Real) or isinstance(value, bool):
        raise TypeError(f"{name} must be a real number, got {type(value).__name__}")
    if not math.isfinite(value):
        raise ValueError(f"{name} must be finite, got {value}")
    return float(value)


def _check_positive(name: str, value: float) -> float:
    value = _check_finite(name, value)
    if value <= 0:
        raise ValueError(f"{name} must be > 0 (a finite positive number), got {value}")
    return value


def _check_non_negative(name: str, value: float) -> float:
    value = _check_finite(name, value)
    if value < 0:
        raise ValueError(f"{name} must be >= 0, got {value}")
    return value


def _check_unit_interval(
    name: str, value: float, *, low_open: bool = True, high_open: bool = False
) -> float:
    """``value`` as a float, checked to lie in the unit interval, by default ``(0, 1]`` (the
    weight of a moving average, a rate)."""
    value = _check_finite(name, value)
    ok_low = value > 0 if low_open else value >= 0
    ok_high = value < 1 if high_open else value <= 1
    if not (ok_low and ok_high):
        interval = f"{'(' if low_open else '['}0, 1{')' if high_open else ']'}"
        raise ValueError(f"{name} must lie in {interval}, got {value}")
    return value


def _check_integer(name: str, value: int, minimum: int) -> int:
    """``value`` as an int (NumPy's integer scalars too, never a bool), at least ``minimum``."""
    if isinstance(value, bool) or not isinstance(value, numbers.Integral) or value < minimum:
        raise ValueError(f"{name} must be an integer >= {minimum}, got {value!r}")
    return int(value)


def _check_choice(name: str, value: str, choices: tuple[str, ...]) -> str:
    if value not in choices:
        raise ValueError(f"{name} must be one of {choices}, got {value!r}")
    return value


def _check_interval(v_min: float, v_max: float) -> tuple[float, float]:
    v_min = _check_finite("v_min", v_min)
    v_max = _check_finite("v_max", v_max)
    if not v_min < v_max:
        raise ValueError(f"v_min must be < v_max, got v_min={v_min} and v_max={v_max}")
    return v_min, v_max


class Support(nn.Module):
    """The interface every support strategy implements.

    A support describes ``num_bins`` equal bins on ``[v_min, v_max]`` and encodes scalar
    targets onto them, either with HL-Gauss (a Gaussian of standard deviation
    ``sigma = sigma_ratio * bin_width`` integrated over each bin; Imani & White 2018,
    Farebrother et al. 2024) or with two-hot (mass on the two nearest centres).

    With ``symlog=True`` the bins live in symlog space (Hafner et al. 2023): targets are
    ``symlog``-ed before encoding and decoded values ``symexp``-ed back.

    The public tensors (``edges``, ``centres``, ``sigma``, ...) are detached: a critic's loss
    never trains the support. Strategies that change the interval do it in :meth:`update`,
    which a loss calls once per update, after computing the batch's Bellman targets (never its
    value estimator: computing a target moves nothing).
    Updates happen only in training mode: ``support.eval()`` freezes the interval.

    Args:
        num_bins: number of bins ``m`` (the critic's output size), at least 2.
        sigma_ratio: HL-Gauss ``sigma / bin_width``, > 0. Default 0.75 (Farebrother et al.).
        encoding: ``"hl_gauss"`` (default) or ``"two_hot"``.
        symlog: encode in symlog space.
    """

    #: whether :meth:`update` reads the critic's logits (DySEL); the others never look at them,
    #: so their updates neither check nor copy the logits
    uses_logits: bool = False
    #: whether :meth:`update` reads the rewards (the reward heuristics); the others ignore them
    #: (a non-finite reward reaches them through a non-finite target anyway)
    uses_rewards: bool = False

    def __init__(
        self,
        num_bins: int,
        sigma_ratio: float = 0.75,
        *,
        encoding: Encoding = "hl_gauss",
        symlog: bool = False,
    ) -> None:
        super().__init__()
        self.num_bins = _check_integer("num_bins", num_bins, 2)
        self.sigma_ratio = _check_positive("sigma_ratio", sigma_ratio)
        self.encoding = _check_choice("encoding", encoding, ENCODINGS)
        self.symlog = bool(symlog)
        # float64 constants (exact under .double()), each with a float32 working copy so that
        # the hot path casts nothing; see _constant
        unit = torch.linspace(0.0, 1.0, num_bins + 1, dtype=torch.float64)
        self._register_constant("_unit_edges", unit)
        self._register_constant("_unit_centres", F.bin_centres(unit))
        # HL-Gauss's standardised edges relative to the midpoint (F.hl_gauss_probs_uniform)
        self._register_constant("_grid", F.standard_grid(num_bins, self.sigma_ratio))
        self.register_buffer("num_skipped_updates", torch.zeros((), dtype=torch.long))

    def _register_constant(self, name: str, value: Tensor) -> None:
        self.register_buffer(name, value, persistent=False)
        self.register_buffer(name + "_f32", value.float(), persistent=False)
        self.__dict__.setdefault("_constant_names", set()).update((name, name + "_f32"))

    def _apply(self, fn, recurse: bool = True):
        # .to(device) / .cuda() move every buffer; a dtype cast (the critic's or the loss's
        # .double(), .to(torch.bfloat16), ...) reaches the interval's state but never casts it
        # below float32 (half precision rounds a 1% step of the interval to 0.8% and has too
        # little range for the Gaussian tails), and never casts the constants, which keep their
        # float64 and float32 copies (see _constant) exact whatever was cast before
        before = dict(self._buffers)
        super()._apply(fn, recurse)
        constants = self.__dict__.get("_constant_names", ())
        for name, old in before.items():
            new = self._buffers.get(name)
            if old is None or new is None or not old.is_floating_point():
                continue
            if name in constants and new.dtype != old.dtype:
                self._buffers[name] = old.to(new.device)
            elif new.dtype in (torch.float16, torch.bfloat16):
                self._buffers[name] = old.to(device=new.device, dtype=torch.float32)
        return self

    def _constant(self, name: str, dtype: torch.dtype) -> Tensor:
        """The constant ``name`` in ``dtype``, without a copy for float32 and float64."""
        exact = getattr(self, name)
        if exact.dtype == dtype:
            return exact
        work = getattr(self, name + "_f32")
        return work if work.dtype == dtype else exact.to(dtype)

    # -- the interval -------------------------------------------------------------------------
    def _bounds(self) -> tuple[Tensor, Tensor]:
        """``(v_min, v_max)`` as tensors, differentiable with respect to the strategy's state."""
        raise NotImplementedError

    # edges and centres as one lerp each (exact at both ends): decoding, encoding and the
    # diagnostics each need them once per update, and on small batches each op's fixed cost is
    # what an update pays
    def _edges(self, lower: Tensor, upper: Tensor) -> Tensor:
        return torch.lerp(lower, upper, self._constant("_unit_edges", lower.dtype))

    def _centres(self, lower: Tensor, upper: Tensor) -> Tensor:
        return torch.lerp(lower, upper, self._constant("_unit_centres", lower.dtype))

    @property
    def v_min(self) -> Tensor:
        """Lower end of the support (in symlog space when ``symlog``): a copy, which keeps its
        value when the support moves on."""
        return self._bounds()[0].detach().clone()

    @property
    def v_max(self) -> Tensor:
        """Upper end of the support (in symlog space when ``symlog``): a copy, which keeps its
        value when the support moves on."""
        return self._bounds()[1].detach().clone()

    @property
    def edges(self) -> Tensor:
        """Bin edges, shape ``(num_bins + 1,)``."""
        lower, upper = self._bounds()
        return self._edges(lower, upper).detach()

    @property
    def centres(self) -> Tensor:
        """Bin centres, shape ``(num_bins,)``."""
        lower, upper = self._bounds()
        # detached even when nothing requires grad: under torch.compile, AOTAutograd's min-cut
        # partitioner may otherwise recompute the centres in the backward pass from the
        # interval's buffers, which the support's update has overwritten by then (TD3 decodes
        # for its actor loss before the update): actor gradients 5% off in torch 2.14
        # (tests/test_compile.py caught it; pytorch/pytorch#197039, open, proposes to pin such
        # reads)
        return self._centres(lower, upper).detach()

    @property
    def bin_width(self) -> Tensor:
        """Width of one bin, ``(v_max - v_min) / num_bins``."""
        lower, upper = self._bounds()
        return ((upper - lower) / self.num_bins).detach()

    @property
    def sigma(self) -> Tensor:
        """HL-Gauss standard deviation, ``sigma_ratio * bin_width``."""
        return self.sigma_ratio * self.bin_width

    # -- encoding and decoding ------------------------------------------------------------------
    def _to_space(self, x: Tensor) -> Tensor:
        return F.symlog(x) if self.symlog else x

    def _from_space(self, x: Tensor) -> Tensor:
        return F.symexp(x) if self.symlog else x

    def _probs(self, y: Tensor, lower: Tensor, upper: Tensor) -> Tensor:
        if self.encoding == "hl_gauss":  # equal bins: F.hl_gauss_probs_uniform
            grid = self._constant("_grid", F._compute_dtype(y, lower))
            return F._uniform_probs(y, lower, upper, grid, self.sigma_ratio)
        return F.two_hot_probs(y, self._centres(lower, upper))

    def _represented(self, probs: Tensor, lower: Tensor, upper: Tensor) -> Tensor:
        """The value the histogram ``probs`` represents, ``sum_i p_i c_i`` (in target space)."""
        return self._from_space(probs @ self._centres(lower, upper).to(probs.dtype))

    def _projection_error(self, target: Tensor, lower: Tensor, upper: Tensor) -> Tensor:
        probs = self._probs(self._to_space(target), lower, upper)
        return self._represented(probs, lower, upper) - target

    def encode(self, target: Tensor) -> Tensor:
        """Target probabilities, shape ``target.shape + (num_bins,)``."""
        lower, upper = self._bounds()
        return self._probs(self._to_space(target), _graphless(lower), _graphless(upper))

    def decode(self, logits: Tensor) -> Tensor:
        """Expected value of ``softmax(logits)`` over the centres, shape ``logits.shape[:-1]``,
        computed (and returned) in at least float32 whatever the logits' dtype."""
        if logits.shape[-1] != self.num_bins:
            raise ValueError(
                f"the critic outputs {logits.shape[-1]} logits per value but the support has "
                f"num_bins={self.num_bins}: make the critic's last layer output num_bins features"
            )
        # in at least float32, as the interval is kept: half-precision centres round a value
        # of 1000.74 to 1000 (bfloat16) and overflow beyond 65504 (float16)
        dtype = F._compute_dtype(logits)  # no operator call for float32 and float64
        return self._from_space(F.expected_value(logits.to(dtype), self.centres.to(dtype)))

    def projection_error(self, target: Tensor) -> Tensor:
        """``E_p[z] - y`` for each target: the error the encoding itself makes."""
        lower, upper = self._bounds()
        return self._projection_error(target, _graphless(lower), _graphless(upper))

    def truncated_mass(self, target: Tensor) -> Tensor:
        """``1 - Z``: the part of each target's Gaussian outside the support.

        For the two-hot encoding, which has no Gaussian, it is 1 for targets outside the
        centres' range (they are clipped) and 0 inside.
        """
        lower, upper = self._bounds()
        return self._truncated_mass(self._to_space(target), _graphless(lower), _graphless(upper))

    def _truncated_mass(self, y: Tensor, lower: Tensor, upper: Tensor) -> Tensor:
        if self.encoding == "hl_gauss":  # 1 / (sqrt(2) sigma) of equal bins
            scale = (self.num_bins / (math.sqrt(2.0) * self.sigma_ratio)) / (upper - lower)
            return F.outside_mass(y, lower, upper, scale)
        centres = self._centres(lower, upper)
        return ((y < centres[0]) | (y > centres[-1])).to(y.dtype)

    def out_of_range(self, target: Tensor) -> Tensor:
        """Boolean mask of the targets outside ``[v_min, v_max]``."""
        y = self._to_space(target)
        lower, upper = self._bounds()
        return (y < lower) | (y > upper)

    def diagnostics(self, target: Tensor, probs: Tensor | None = None) -> dict[str, Tensor]:
        """Detached per-target diagnostics: ``v_min``, ``v_max`` (scalars), and the absolute
        ``projection_error``, the ``truncated_mass`` and the ``out_of_range`` indicator of each
        target. ``probs``, if given, must be ``encode(target)`` (it saves encoding twice).

        Every entry is a new tensor: ``v_min`` and ``v_max`` are copies of the interval, not
        views of the strategy's state, so a loss output kept aside still holds the interval of
        its own update after the support has moved on."""
        with torch.no_grad():  # nothing computed here requires grad: no detach needed
            lower, upper = self._bounds()
            if probs is None:
                error = self._projection_error(target, lower, upper)
            else:
                error = self._represented(probs, lower, upper) - target
            y = self._to_space(target)
            return {
                "v_min": lower.clone(),
                "v_max": upper.clone(),
                "projection_error": error.abs(),
                "truncated_mass": self._truncated_mass(y, lower, upper),
                "out_of_range": ((y < lower) | (y > upper)).to(target.dtype),
            }

    # -- adaptation ------------------------------------------------------------------------------
    def update(
        self,
        target: Tensor,
        reward: Tensor | None = None,
        *,
        logits: Tensor | None = None,
        mask: Tensor | None = None,
    ) -> None:
        """Adapt the interval to a batch of Bellman targets (and the rewards behind them).

        Called once per critic update, before the targets are encoded. ``logits``, the critic's
        predicted logits for the same samples (shape ``target.shape + (num_bins,)``), are used
        only by strategies whose objective involves the critic's cross-entropy
        (:class:`DySELSupport`, ``uses_logits``), and ``reward`` only by the reward heuristics
        (``uses_rewards``); the others ignore them. A batch containing a non-finite value (among
        the rewards and the logits only where they are used) is skipped and counted in
        ``num_skipped_updates``. No-op in eval mode. A strategy that reads the rewards
        (``uses_rewards``) raises ``ValueError`` when given none, before any other check.

        ``mask``, a boolean tensor of ``target``'s shape, keeps only the samples where it is
        ``True`` (the losses pass the validity mask TorchRL's ``_reduce_loss`` applies: padding
        and invalid positions neither train the critic nor move its support); a batch with no
        valid sample changes nothing. Selecting the valid samples syncs with the host, and
        under ``torch.compile`` breaks the graph: only batches that carry a mask pay it.
        """
        if not self.training:
            return
        if self.uses_rewards and reward is None:
            raise ValueError(f"{type(self).__name__}.update needs the rewards (reward=None given)")
        if mask is not None:
            mask = mask.reshape(target.shape)
            target = target[mask]
            reward = None if reward is None or not self.uses_rewards else reward[mask]
            logits = None if logits is None or not self.uses_logits else logits[mask]
            if target.numel() == 0:
                return
        with torch.no_grad():
            target = _graphless(target)
            finite = F._all_finite(target)
            reward = _graphless(reward) if self.uses_rewards and reward is not None else None
            logits = _graphless(logits) if self.uses_logits and logits is not None else None
            for extra in (reward, logits):
                if extra is not None:
                    finite = finite & F._all_finite(extra)
            if _on_host(target):
                # a host sync costs nothing here: a batch holding a non-finite value is skipped
                # outright (the strategies would mask every state change with it)
                if not finite:
                    self.num_skipped_updates.add_(1)
                    return
            else:  # no sync: computed on finite stand-ins, every state change masked
                target = torch.nan_to_num(target, nan=0.0, posinf=0.0, neginf=0.0)
                if reward is not None:
                    reward = torch.nan_to_num(reward, nan=0.0, posinf=0.0, neginf=0.0)
                if logits is not None:
                    logits = torch.nan_to_num(logits, nan=0.0, posinf=0.0, neginf=0.0)
                self.num_skipped_updates.add_(~finite)
            # computed in at least the interval's dtype: a 0-dim interval does not promote the
            # targets (float32 targets would move a float64 support in float32 arithmetic)
            wide = self._bounds()[0].dtype
            if target.dtype != wide:
                target = target.to(torch.promote_types(target.dtype, wide))
            if reward is not None and reward.dtype != wide:
                reward = reward.to(torch.promote_types(reward.dtype, wide))
        self._update(self._to_space(target), reward, finite, logits)

    def _update(
        self, target: Tensor, reward: Tensor | None, accept: Tensor, logits: Tensor | None
    ) -> None:
        """Strategy-specific update; ``target`` is finite and in the support's space, ``reward``
        finite, or ``None`` unless the class sets ``uses_rewards``, ``logits`` finite, or ``None``
        unless it sets ``uses_logits``, and every state change must be masked by the boolean
        scalar ``accept``. On the eager CPU path (``_on_host``) :meth:`update` has already
        skipped a non-finite batch, so ``accept`` is true there and needs no host read."""

    def extra_repr(self) -> str:
        parts = [
            f"num_bins={self.num_bins}",
            f"sigma_ratio={self.sigma_ratio}",
            f"encoding={self.encoding!r}",
        ]
        if self.symlog:
            parts.append("symlog=True")
        return ", ".join(parts)


class IntervalSupport(Support):
    """A support whose interval is stored directly, as ``lower`` and ``upper`` buffers.

    Base class of the fixed and heuristic strategies; subclasses set the buffers in
    :meth:`_update` through :meth:`_set_interval`.
    """

    def __init__(
        self,
        v_min: float,
        v_max: float,
        num_bins: int,
        sigma_ratio: float = 0.75,
        *,
        encoding: Encoding = "hl_gauss",
        symlog: bool = False,
    ) -> None:
        v_min, v_max = _check_interval(v_min, v_max)
        super().__init__(num_bins, sigma_ratio, encoding=encoding, symlog=symlog)
        self.register_buffer("lower", torch.tensor(v_min))
        self.register_buffer("upper", torch.tensor(v_max))
        if not self._decodable(self.lower, self.upper):
            limit = math.log(torch.finfo(self.lower.dtype).max)
            raise ValueError(
                f"v_min={v_min} and v_max={v_max} are in symlog space (symlog=True), where "
                f"ends beyond +-{limit:.4g} decode (symexp) to values that overflow "
                f"{self.lower.dtype}, the default dtype the interval is stored in: give the "
                "ends in symlog units (symlog(1e6) = 13.8)"
            )
        # the resolution every update keeps (_set_centred) holds for the given interval too
        floor = self._resolvable_half_width(torch.lerp(self.lower, self.upper, 0.5))
        if not 0.5 * (self.upper - self.lower) >= floor:
            raise ValueError(
                f"v_min={v_min} and v_max={v_max} are equal in {self.lower.dtype} (the default "
                f"dtype the interval is stored in) or too close for it to resolve {num_bins} "
                f"bins there: the half-width must be at least {floor.item():.3g}"
            )

    def _bounds(self) -> tuple[Tensor, Tensor]:
        return self.lower, self.upper

    @torch.no_grad()
    def _set_interval(self, lower: Tensor, upper: Tensor, accept: Tensor) -> Tensor:
        """:meth:`_set_centred` of ``[lower, upper]``; returns whether it fits the dtype."""
        return self._set_centred(torch.lerp(lower, upper, 0.5), 0.5 * (upper - lower), accept)

    def _decodable(self, lower: Tensor, upper: Tensor) -> Tensor:
        """Whether ``[lower, upper]`` (in the support's space) maps back to finite values: always
        for a linear support; with ``symlog``, ``symexp`` of both ends must not overflow."""
        if not self.symlog:
            return torch.ones((), dtype=torch.bool, device=lower.device)
        return F._all_finite(F.symexp(torch.stack([lower, upper])))

    def _resolvable_half_width(self, centre: Tensor) -> Tensor:
        """The narrowest half-width whose bins the dtype resolves around ``centre`` (at 1e5 in
        float32 a half-width of 1e-3 rounds to ``v_min == v_max``): each bin at least 4 ulps of
        the centre, ``4 num_bins eps |centre|``."""
        return (4.0 * self.num_bins * torch.finfo(centre.dtype).eps) * centre.abs()

    @torch.no_grad()
    def _set_centred(self, centre: Tensor, half: Tensor, accept: Tensor) -> Tensor:
        """The interval ``[centre - half, centre + half]``, where ``accept``; ``half`` at least
        ``_MIN_HALF_WIDTH`` and :meth:`_resolvable_half_width`, so that ``v_min < v_max`` with
        distinct bin edges whatever the strategy produced.

        Returns whether the interval fits the dtype: its width finite and, with ``symlog``, the
        values its ends decode to (``symexp``) too. One that does not is not taken: finite
        targets can still overflow a strategy's arithmetic (a batch mean of 1e20 squared in
        float32, a reward of 1e37 over ``1 - gamma``, a symlog interval grown past 88.7 in
        float32), and an accepted update it stops counts in ``num_skipped_updates``, as a batch
        holding a NaN does. Strategies commit the rest of their state only where ``accept`` and
        the returned value hold."""
        half = torch.maximum(half.clamp_min(_MIN_HALF_WIDTH), self._resolvable_half_width(centre))
        lower, upper = centre - half, centre + half
        fits = F._finite(upper - lower)
        if self.symlog:  # a symlog interval must also decode to finite values
            fits = fits & self._decodable(lower, upper)
        take = accept & fits
        self.num_skipped_updates.add_(accept > fits)  # accept and not fits, in one op
        self.lower.copy_(torch.where(take, lower, self.lower))
        self.upper.copy_(torch.where(take, upper, self.upper))
        return fits

    def _set_centred_on_host(self, centre: float, half: float) -> bool:
        """:meth:`_set_centred` of an accepted update on the eager CPU path (``_on_host``), in
        Python floats: the same floors and the same refusal of an interval that does not fit the
        dtype, in float64 arithmetic rounded once into the interval's dtype (one ``fill_`` per
        end instead of 16 operator calls; re-centring ``lower`` and ``upper`` moves neither, as
        float32 arithmetic can by an ulp). A ``symlog`` interval, whose ends must also decode to
        finite values in the dtype, goes through :meth:`_set_centred` itself. Returns whether
        the interval fits, counting a refused one in ``num_skipped_updates``."""
        dtype = self.lower.dtype
        if self.symlog:
            device = self.lower.device
            return self._set_centred(
                torch.tensor(centre, dtype=dtype, device=device),
                torch.tensor(half, dtype=dtype, device=device),
                torch.ones((), dtype=torch.bool, device=device),
            ).item()
        info = torch.finfo(dtype)
        # max() keeps a NaN half-width in first place: refused below, as _set_centred does
        half = max(half, _MIN_HALF_WIDTH, 4.0 * self.num_bins * info.eps * abs(centre))
        lower, upper = centre - half, centre + half
        # an end beyond the dtype's range rounds to infinity (NaN compares False)
        fits = -info.max <= lower and upper <= info.max and upper - lower <= info.max
        if fits:
            self.lower.fill_(lower)
            self.upper.fill_(upper)
        else:
            self.num_skipped_updates.add_(1)
        return fits

    def _set_interval_on_host(self, lower: float, upper: float) -> bool:
        """:meth:`_set_interval` of Python floats: :meth:`_set_centred_on_host` of
        ``[lower, upper]``."""
        return self._set_centred_on_host(_lerp(lower, upper, 0.5), 0.5 * (upper - lower))

    def extra_repr(self) -> str:
        return (
            f"v_min={self.lower.item():.4g}, v_max={self.upper.item():.4g}, " + super().extra_repr()
        )


class FixedSupport(IntervalSupport):
    """HL-Gauss (or two-hot) on a fixed interval: the plain categorical critic.

    Farebrother et al. 2024, "Stop Regressing": ``[-10, 10]`` is their Atari default.

    Args:
        v_min, v_max: the interval, finite, ``v_min < v_max``.
        num_bins: number of bins, >= 2.
        sigma_ratio: ``sigma / bin_width`` for HL-Gauss, > 0 (default 0.75).
        encoding: ``"hl_gauss"`` or ``"two_hot"``.
        symlog: bins in symlog space (DreamerV3-style two-hot).
    """


@functools.lru_cache(maxsize=256)
def quiet_reach(num_bins: int, sigma_ratio: float, step_bound: float) -> float:
    """How far from the centre, in half-widths, every HL-Gauss target of a batch may lie for
    :class:`AdaptiveSupport`'s gradient of ``log xi`` (paper objective, ``targets="all"``) to
    stay at most ``step_bound`` in size: a ``tau`` with
    ``(m^2 / 2) max_{|t| <= tau} |c(t)| <= step_bound`` that the bound below certifies (a lower
    bound on the largest; pass ``step_bound = eps / (8 lr)`` for a step below an eighth of the
    dtype's resolution). Zero or negative (``-inf`` when even targets at the centre do not
    qualify) where no target does.

    ``c(t) = (G(t) - t) (G(t) - t G'(t))`` is one target's term of
    :meth:`AdaptiveSupport.support_loss_grad` (``t = (y - c) / xi``, ``G`` the value the
    histogram of ``t`` represents, all in half-widths), bounded from first principles for a
    target at least ``D = (1 - tau) / sigma`` standard deviations from both edges, with
    ``w = 2 / m``, ``sigma = sigma_ratio w``, ``q = exp(-2 pi^2 sigma_ratio^2)``:

    - discretisation (Poisson summation of the sawtooth ``Q(x) - x``, the bin centre a value
      falls in minus the value, over the whole grid of bins; Sheppard 1898, Janson 2006):
      ``|E[Q(X)] - t| <= e0 = (w / pi) sum_k q^(k^2) / k`` and its derivative
      ``|d E[Q(X)] / dt - 1| <= e1 = 2 sum_k q^(k^2)``;
    - truncation to the ``m`` bins of the support, each edge ``D`` sigmas away, tail
      ``T = Phi(-D)``, density ``phi(D)``, ``Z >= 1 - 2 T``:
      ``|G - t| <= g0 = (e0 + 2 (sigma phi(D) + (w / 2) T)) / Z`` and
      ``|G' - 1| <= g1 = (e1 + 2 T + 2 (T + (w / sigma) phi(D)) + 4 phi(D) / sigma) / Z``;
    - ``|c(t)| <= g0 (g0 + g1)`` for ``|t| <= 1``.

    ``tests/test_supports.py`` checks the bound against the exact ``c(t)`` in float64.
    The two-hot encoding needs none of this: there ``c(t) = 0`` exactly inside the outer
    centres.
    """
    w = 2.0 / num_bins
    sigma = sigma_ratio * w
    q = math.exp(-2.0 * math.pi**2 * sigma_ratio**2)
    e0 = e1 = 0.0
    for k in range(1, 10_000):
        term = q ** (k * k)
        e0 += term / k
        e1 += term
        if term < 1e-300 or term < 1e-17 * e1:
            break
    e0 *= w / math.pi
    e1 *= 2.0
    scale = 0.5 * num_bins * num_bins

    def bound(d: float) -> float:
        phi = math.exp(-0.5 * d * d) / math.sqrt(2.0 * math.pi)
        tail = 0.5 * math.erfc(d / math.sqrt(2.0))
        z = 1.0 - 2.0 * tail
        if z <= 0.0:
            return math.inf
        g0 = (e0 + 2.0 * (sigma * phi + 0.5 * w * tail)) / z
        g1 = (e1 + 2.0 * tail + 2.0 * (tail + (w / sigma) * phi) + 4.0 * phi / sigma) / z
        return scale * g0 * (g0 + g1)

    far = 40.0  # phi(40) underflows: the discretisation alone
    if not bound(far) <= step_bound:
        return -math.inf
    near = 0.0
    for _ in range(100):  # bisection on D: the bound decreases with the distance
        mid = 0.5 * (near + far)
        near, far = (mid, far) if bound(mid) > step_bound else (near, mid)
    return 1.0 - far * sigma


class AdaptiveSupport(IntervalSupport):
    """AHL-Gaussian: an interval learned by minimising the projection error of the targets.

    The support is ``[c - xi, c + xi]``, stored as the ``lower`` and ``upper`` buffers like every
    other interval (so decoding costs the same as on a fixed support). The half-width ``xi``
    (``log_half_width = log xi`` is the parameter the update descends, positive by
    construction) starts confined and takes one gradient step per critic update on the mean
    squared projection error of the batch's Bellman targets, ``mean_j eps(y_j)^2`` with
    ``eps(y) = E_{p(y)}[z] - y`` ("Adaptive HL-Gaussian", ICLR 2025 submission, section 4).

    What it does in practice (pinned down by ``tests/test_supports_learned.py``):

    - **it only grows.** The per-target gradient of the objective with respect to ``log xi``
      is never positive with ``targets="outside"`` and below 1e-6 with ``targets="all"``: a
      target inside the support has an exponentially small projection error whatever the
      width, so nothing pulls the interval back in. Targets in ``[0, 1e4]`` for 2,000 updates
      and then in ``[0, 10]`` leave it at ``+-1e4``; started at ``[-1000, 1000]`` on targets in
      ``[-5, 5]`` it stays there. ``lr`` is a growth rate, not a step size to tune for
      stability;
    - **growth is rate-limited**: the gradient is clipped to ``max_grad``, so the interval grows
      by at most ``exp(lr * max_grad)`` per update (1% at the defaults) however far the targets
      are: one target in 256 at 1.5 half-widths already saturates the clip, and rewards of
      1e12 take thousands of updates to cover;
    - **it stays centred where it started** (unless ``track_centre``): on one-signed values
      (``[-1000, 0]``) half of the bins lie on the other side of 0, unused;
    - **a covered batch leaves it bitwise where it is**: with every target within
      :func:`quiet_reach` of the centre (at the defaults, in float32: 86% of the half-width
      at 51 bins, 93% at 101) the exact step is provably below an eighth of the dtype's
      resolution, and the eager CPU update skips it (three host syncs, free on a CPU; GPUs and
      ``torch.compile`` take the step, which rounds to the same half-width, and re-centre the
      interval, which can move its ends by an ulp). Not an interval narrower than the floors
      every update keeps (a half-width of 1e-3): the full update widens it. The eager CPU
      update also takes its full step's scalar arithmetic (the clipped step, the floors, the
      re-centring) in Python floats, 21 fewer operator calls than the tensors GPUs and
      ``torch.compile`` use: the same interval to the dtype's rounding.

    :class:`TwoSidedAdaptiveSupport` is this package's answer to the first three.

    Choices the paper leaves open, made here (all configurable):

    - parameterisation: ``log xi``, so steps are relative (the same step size works for values
      of size 10 and of size 10,000);
    - objective scale: ``eps`` is measured in bin widths (``eps / w`` with ``w`` held constant
      in the gradient), which only rescales the gradient by a positive factor;
    - optimiser: plain gradient descent with the gradient clipped to ``[-max_grad, max_grad]``,
      no optimiser state;
    - far-away targets: the encoding keeps its gradient alive where ``Z`` underflows (see
      :func:`torchrl_ahl.functional.hl_gauss_probs_uniform`);
    - which targets drive the interval: ``targets="all"`` (the default) is the paper's
      objective, the mean squared projection error of every target. ``targets="outside"`` is a
      variant that counts only the targets beyond the outer bin centres ``c_1`` and ``c_m``
      (the others add 0). It exists because the full objective runs away under
      bootstrapping: a critic whose mass sits in an edge bin bootstraps targets
      ``r + gamma * c_m`` within about one sigma of that edge, and, since widening the support
      widens the decoded values with it, their truncation error keeps pushing the interval
      outwards at the full step size (seen: SAC on Pendulum, values within [-1600, 0], interval
      grown to +-10^4 in 1,500 updates). With ``"outside"`` the interval grows only while
      targets fall beyond the outer centres: a critic saturated in the top bin bootstraps
      ``r + gamma * c_m > c_m`` exactly while ``c_m < r / (1 - gamma)``, so the interval still
      grows to the values' true range, and stops there;
    - centre: ``c`` is fixed at the initial midpoint, or with ``track_centre=True`` follows an
      exponential moving average of the batch mean of the Bellman targets: this package's
      proxy for the paper's ``v_mean`` (the mean of the current value estimates), which the
      targets are, bootstrapped one step.

    Args:
        v_min, v_max: initial interval (default ``[-1, 1]``: started confined).
        num_bins: number of bins, >= 2.
        sigma_ratio: ``sigma / bin_width``, > 0 (default 0.75).
        lr: step size of ``log xi`` (> 0, default 0.01).
        max_grad: gradient clip (> 0, default 1.0).
        targets: ``"all"`` (default, the paper's objective) or ``"outside"``: the targets whose
            projection error moves the interval (see above).
        track_centre: let the centre follow the targets' mean.
        centre_momentum: weight of the newest batch in the centre's moving average, in (0, 1].
        encoding, symlog: as in :class:`Support`.
    """

    def __init__(
        self,
        v_min: float = -1.0,
        v_max: float = 1.0,
        num_bins: int = 51,
        sigma_ratio: float = 0.75,
        *,
        lr: float = 0.01,
        max_grad: float = 1.0,
        targets: Literal["outside", "all"] = "all",
        track_centre: bool = False,
        centre_momentum: float = 0.01,
        encoding: Encoding = "hl_gauss",
        symlog: bool = False,
    ) -> None:
        super().__init__(v_min, v_max, num_bins, sigma_ratio, encoding=encoding, symlog=symlog)
        self.targets = _check_choice("targets", targets, ("outside", "all"))
        self.lr = _check_positive("lr", lr)
        self.max_grad = _check_positive("max_grad", max_grad)
        self.track_centre = bool(track_centre)
        self.centre_momentum = _check_unit_interval("centre_momentum", centre_momentum)
        # constants of the closed-form gradient, in half-widths from the centre
        u = 2.0 * self._unit_edges - 1.0
        v = F.bin_centres(u)
        k = num_bins / (2.0 * math.sqrt(2.0) * self.sigma_ratio)
        d_v = torch.zeros(num_bins + 1, dtype=torch.float64)  # sum_i v_i dg_i = sum_j g_j d_v[j]
        d_v[1:] += v
        d_v[:-1] -= v
        d_total = torch.zeros(num_bins + 1, dtype=torch.float64)
        d_total[0], d_total[-1] = -1.0, 1.0
        self._register_constant("_scaled_edges", k * u)
        self._register_constant("_half_centres", v)
        # with dM_i / dt's factor -2 k / sqrt(pi) folded in (support_loss_grad)
        d_scale = -2.0 * k / math.sqrt(math.pi)
        self._register_constant("_d_value", d_scale * d_v)
        self._register_constant("_d_total", d_scale * d_total)
        self._register_constant("_zero", torch.zeros((), dtype=torch.float64))
        self.register_buffer("num_updates", torch.zeros((), dtype=torch.long))

    def _bounds_of(self, log_half_width: Tensor) -> tuple[Tensor, Tensor]:
        half = log_half_width.exp()
        return self.centre - half, self.centre + half

    def _load_from_state_dict(self, state_dict, prefix, *args, **kwargs) -> None:
        # checkpoints of torchrl_ahl 0.1.0 stored (log_half_width, centre) instead of the interval
        if prefix + "log_half_width" in state_dict and prefix + "lower" not in state_dict:
            half = state_dict.pop(prefix + "log_half_width").exp()
            centre = state_dict.pop(prefix + "centre")
            state_dict[prefix + "lower"] = centre - half
            state_dict[prefix + "upper"] = centre + half
        super()._load_from_state_dict(state_dict, prefix, *args, **kwargs)

    @property
    def centre(self) -> Tensor:
        """Centre ``c`` of the support."""
        return torch.lerp(self.lower, self.upper, 0.5)

    @property
    def half_width(self) -> Tensor:
        """Half-width ``xi`` of the support."""
        return 0.5 * (self.upper - self.lower)

    @property
    def log_half_width(self) -> Tensor:
        """``log xi``, the parameter :meth:`update` descends."""
        return self.half_width.log()

    def support_loss(self, target: Tensor, log_half_width: Tensor | None = None) -> Tensor:
        """Mean squared projection error of ``target`` in bin widths (with ``targets="outside"``,
        only the targets beyond the outer bin centres contribute), as a function of
        ``log_half_width`` (default: the current one). The objective :meth:`update` descends.
        ``target`` is in target space, as :meth:`update`'s and :meth:`projection_error`'s
        (``symlog``-ed here when the support is)."""
        target = self._to_space(target)
        if log_half_width is None:
            log_half_width = self.log_half_width
        lower, upper = self._bounds_of(log_half_width)
        width = ((upper - lower) / self.num_bins).detach()
        probs = self._probs(target, lower, upper)
        eps = F.projection_error(probs, self._centres(lower, upper), target)
        if self.targets == "outside":
            centres = self._centres(lower, upper).detach()
            outside = (target < centres[..., 0]) | (target > centres[..., -1])
            eps = torch.where(outside, eps, torch.zeros_like(eps))
        return (eps / width).pow(2).mean()

    def support_loss_grad(self, target: Tensor) -> Tensor:
        """``d support_loss / d log_half_width`` in closed form, without autograd.

        Everything is measured in half-widths from the centre: ``t = (y - c) / xi``, the edges
        are ``u_j = -1 + 2 j / m`` and the centres ``v_i``, so that the represented value is
        ``c + xi * G(t)`` with ``G(t) = sum_i p_i(t) v_i``. Then ``eps = xi * (G(t) - t)`` and,
        since ``dt / d log xi = -t``, ``d eps / d log xi = xi * (G - t * G')``. For HL-Gauss
        ``p_i = M_i / Z`` with ``dM_i / dt = -(2 k / sqrt(pi)) (g_i - g_{i-1})``,
        ``g_j = exp(-z_j^2)``, ``z_j = k (u_j - t)``, ``k = m / (2 sqrt(2) sigma_ratio)``; a target
        clipped 8 sigmas outside has ``G' = 0``. The test suite checks this against autograd.

        With ``targets="outside"`` on the CPU (where a host sync costs nothing) and outside
        ``torch.compile``, only the targets outside are evaluated: the same sum, without the
        work on the targets that add 0 (most of them once the interval covers the values).
        ``target`` is in target space, as :meth:`support_loss`'s.
        """
        return self._loss_grad(self._to_space(target), self.centre, self.half_width)

    def _loss_grad(self, target: Tensor, centre: Tensor, half: Tensor) -> Tensor:
        """:meth:`support_loss_grad` on the interval ``[centre - half, centre + half]``."""
        return self._grad_of(((target - centre) / half).reshape(-1))

    def _grad_of(self, t: Tensor) -> Tensor:
        """:meth:`_loss_grad` of the targets ``t = (y - c) / xi``, a flat tensor."""
        m = self.num_bins
        n = t.numel()
        outer = 1.0 - 1.0 / m  # the outer centres, in half-widths
        outside = None
        if self.targets == "outside":
            outside = t.abs() > outer
            if _on_host(t):
                t, outside = t[outside], None
        if self.encoding == "hl_gauss":
            k = m / (2.0 * math.sqrt(2.0) * self.sigma_ratio)
            t_max = 1.0 + 2.0 * F._FAR_SIGMAS * self.sigma_ratio / m
            clipped = t.clamp(-t_max, t_max)
            # z_j = k (u_j - t): one sub with alpha, not a mul and a sub
            z = torch.sub(self._constant("_scaled_edges", t.dtype), clipped.unsqueeze(-1), alpha=k)
            zmax = F._z_max(z.dtype)  # exp(-z^2) below stays a normal float: fast on CPUs
            z = z.clamp(-zmax, zmax)
            # sum_i M_i v_i and Z, then sum_i v_i dM_i/dt and dZ/dt: matrix-vector products
            # (on these sizes cheaper than one matmul by a 2-column matrix and its unbind)
            mass = F._bin_mass_of_clamped(z)
            total = mass.sum(-1)
            value = (mass @ self._constant("_half_centres", t.dtype)) / total
            # exp(-z^2), with -z^2 as one addcmul (bitwise -(z * z))
            g = torch.exp(torch.addcmul(self._constant("_zero", z.dtype), z, z, value=-1.0))
            d_mass_v = g @ self._constant("_d_value", t.dtype)
            d_total = g @ self._constant("_d_total", t.dtype)
            d_value = torch.addcmul(d_mass_v, value, d_total, value=-1.0) / total
            d_value = d_value * (clipped == t)  # a target clipped 8 sigmas out: G' = 0
        else:
            value = t.clamp(-outer, outer)
            d_value = (t.abs() < outer).to(t.dtype)
        # eps / w = (G - t) m / 2 and (d eps / d log xi) / w = (G - t G') m / 2
        per_target = (value - t) * torch.addcmul(value, t, d_value, value=-1.0)
        if outside is not None:
            per_target = torch.where(outside, per_target, torch.zeros_like(per_target))
        return (0.5 * m * m / max(n, 1)) * per_target.sum()

    def _quiet_reach(self, dtype: torch.dtype) -> float:
        """How far from the centre (in half-widths) every target of a batch may lie for the
        update to leave an interval of ``dtype`` where it is: with ``targets="outside"`` or
        two-hot, the outer centres (each such target adds exactly 0 to the gradient); with the
        paper's objective on HL-Gauss, where the step of ``log xi`` (hence the half-width's
        relative change) is provably below ``eps / 8`` of ``dtype`` (:func:`quiet_reach`): the
        exactly computed step moves the half-width, and each end, by less than ``eps / 8`` of
        the half-width. Not positive (never) where the bound allows no target at all (every
        float64 support; in float32 at 51 bins and lr 0.01, ``sigma_ratio`` 0.65 and below)."""
        if self.targets == "outside" or self.encoding == "two_hot":
            return 1.0 - 1.0 / self.num_bins
        step_bound = torch.finfo(dtype).eps / 8.0 / self.lr
        return quiet_reach(self.num_bins, self.sigma_ratio, step_bound)

    def _update_on_host(self, target: Tensor) -> None:
        """:meth:`_update` of an accepted batch on the eager CPU path (``_on_host``): the
        interval's scalars in Python floats (float64), the gradient on the targets as on every
        path.

        A batch leaves the interval bitwise where it is, without computing the gradient, when
        the half-width is above the floors :meth:`_set_centred` would raise it to and the batch
        is empty (a gradient of exactly 0) or, with a fixed centre, every target
        ``t = (y - c) / xi`` lies within :meth:`_quiet_reach` (the exact step is then below an
        eighth of the dtype's resolution, and so rounds to no change at all)."""
        lower, upper = self.lower.item(), self.upper.item()
        # exact in float64 for float32 ends, so that a step of 0 gives the same ends back
        centre, half = 0.5 * (lower + upper), 0.5 * (upper - lower)
        t = ((target - centre) / half).reshape(-1)
        resolvable = 4.0 * self.num_bins * torch.finfo(self.lower.dtype).eps * abs(centre)
        if not self.track_centre and half > max(_MIN_HALF_WIDTH, resolvable):
            if t.numel() == 0:
                self.num_updates.add_(1)
                return
            reach = self._quiet_reach(self.lower.dtype)
            if reach > 0.0:
                low, high = torch.aminmax(t)
                if -reach <= low.item() and high.item() <= reach:
                    self.num_updates.add_(1)
                    return
        grad = self._grad_of(t).item()
        # -lr times the clamped gradient: the step of log xi, a relative step of xi (a NaN
        # gradient stays NaN through min and max, and _set_centred_on_host refuses it)
        step = -self.lr * min(max(grad, -self.max_grad), self.max_grad)
        try:
            half *= math.exp(step)
        except OverflowError:  # lr * max_grad beyond 709.78: refused below, as exp's inf is
            half = math.inf
        if self.track_centre:  # after the step, which is taken about the current centre
            centre += self.centre_momentum * (target.mean().item() - centre)
        if self._set_centred_on_host(centre, half):
            self.num_updates.add_(1)

    def _update(
        self, target: Tensor, reward: Tensor | None, accept: Tensor, logits: Tensor | None
    ) -> None:
        with torch.no_grad():
            if _on_host(target):  # accept is true there (see Support._update)
                self._update_on_host(target)
                return
            centre, half = self.centre, self.half_width
            t = ((target - centre) / half).reshape(-1)
            grad = self._grad_of(t)
            # -lr times the clamped gradient: the step of log xi, a relative step of xi
            # clamped: finite unless NaN, and a NaN half-width is refused (and counted) by
            # _set_centred's check like any interval that does not fit the dtype
            step = grad.clamp(-self.max_grad, self.max_grad) * -self.lr
            half = half * torch.exp(step)
            if self.track_centre:
                # (in the interval's dtype: lerp takes one dtype, and targets may come in another)
                centre = torch.lerp(centre, target.mean().to(centre.dtype), self.centre_momentum)
            accept = accept & self._set_centred(centre, half, accept)
            self.num_updates.add_(accept)

    def extra_repr(self) -> str:
        return (
            super().extra_repr()
            + f", lr={self.lr}, max_grad={self.max_grad}, targets={self.targets!r}, "
            f"track_centre={self.track_centre}"
        )


class TargetScaledSupport(IntervalSupport):
    """Method 1 of the AHL paper: ``xi = eta * max |y|`` over the batch's Bellman targets.

    The support ``[-xi, xi]`` is recomputed from every batch, so it follows targets that swing,
    which is why the paper finds it sensitive. The initial interval is used until the first
    update.

    Args:
        v_min, v_max: initial interval.
        num_bins, sigma_ratio, encoding, symlog: as in :class:`Support`.
        eta: scale, > 0 (the paper tries 1.0 and 1.1).
    """

    def __init__(
        self,
        v_min: float = -10.0,
        v_max: float = 10.0,
        num_bins: int = 51,
        sigma_ratio: float = 0.75,
        *,
        eta: float = 1.1,
        encoding: Encoding = "hl_gauss",
        symlog: bool = False,
    ) -> None:
        super().__init__(v_min, v_max, num_bins, sigma_ratio, encoding=encoding, symlog=symlog)
        self.eta = _check_positive("eta", eta)

    def _update(
        self, target: Tensor, reward: Tensor | None, accept: Tensor, logits: Tensor | None
    ) -> None:
        # eta scales max |y| in value units; with symlog the targets arrive in symlog space
        half = self._to_space(self.eta * self._from_space(target).abs().max())
        self._set_interval(-half, half, accept)


def _check_gamma(gamma: float) -> float:
    return _check_unit_interval("gamma", gamma, low_open=False, high_open=True)


class _RewardSupport(IntervalSupport):
    """A heuristic support computed from the rewards seen so far and the discount."""

    uses_rewards = True
    # the running statistics of the rewards a strategy keeps: scalar buffers, 0 at the start
    _reward_statistics: tuple[str, ...] = ()

    def __init__(
        self,
        v_min: float = -10.0,
        v_max: float = 10.0,
        num_bins: int = 51,
        sigma_ratio: float = 0.75,
        *,
        gamma: float = 0.99,
        encoding: Encoding = "hl_gauss",
        symlog: bool = False,
    ) -> None:
        super().__init__(v_min, v_max, num_bins, sigma_ratio, encoding=encoding, symlog=symlog)
        self.gamma = _check_gamma(gamma)
        for name in self._reward_statistics:
            self.register_buffer(name, torch.zeros(()))

    def _update(
        self, target: Tensor, reward: Tensor | None, accept: Tensor, logits: Tensor | None
    ) -> None:
        with torch.no_grad():
            self._update_from_rewards(reward, accept)

    def _update_from_rewards(self, reward: Tensor, accept: Tensor) -> None:
        """Strategy-specific update from the batch's (finite) rewards, masked by ``accept``."""
        raise NotImplementedError


class RewardRangeSupport(_RewardSupport):
    """Method 2 of the AHL paper: ``[r_min / (1 - gamma), r_max / (1 - gamma)]``.

    ``r_min`` and ``r_max`` are the extreme rewards seen so far. Both include 0, the value of a
    terminal state, so that a task with rewards of one sign (CartPole: always +1) still gets an
    interval that contains its values (``[0, 1 / (1 - gamma)]``). The initial interval is used
    until a nonzero reward is seen. Needs the rewards: a loss passes them to :meth:`update`.

    Args:
        v_min, v_max: initial interval.
        num_bins, sigma_ratio, encoding, symlog: as in :class:`Support`.
        gamma: discount, in [0, 1).
    """

    _reward_statistics = ("reward_min", "reward_max")

    def _update_from_rewards(self, reward: Tensor, accept: Tensor) -> None:
        low = torch.minimum(self.reward_min, reward.min())
        high = torch.maximum(self.reward_max, reward.max())
        fits = self._set_interval(
            self._to_space(low / (1 - self.gamma)),
            self._to_space(high / (1 - self.gamma)),
            accept & (high > low),
        )
        # a reward whose interval overflows is not kept: it would block every later update
        accept = accept & fits
        self.reward_min.copy_(torch.where(accept, low, self.reward_min))
        self.reward_max.copy_(torch.where(accept, high, self.reward_max))


class NormalisedRewardSupport(_RewardSupport):
    """Method 3 of the AHL paper: rewards scaled to ``[-1, 1]``, support ``+-1 / (1 - gamma)``.

    The critic here stays in the environment's units, so instead of dividing the rewards by
    their running maximum magnitude ``r_max = max |r|`` we multiply the support by it:
    ``[-r_max / (1 - gamma), r_max / (1 - gamma)]``. Both give the same bins relative to the
    values. The initial interval is used until a nonzero reward is seen.

    Args:
        v_min, v_max: initial interval.
        num_bins, sigma_ratio, encoding, symlog: as in :class:`Support`.
        gamma: discount, in [0, 1).
    """

    _reward_statistics = ("reward_scale",)

    def _update_from_rewards(self, reward: Tensor, accept: Tensor) -> None:
        scale = torch.maximum(self.reward_scale, reward.abs().max())
        half = self._to_space(scale / (1 - self.gamma))
        fits = self._set_interval(-half, half, accept & (scale > 0))
        # a reward whose interval overflows is not kept: it would block every later update
        self.reward_scale.copy_(torch.where(accept & fits, scale, self.reward_scale))


class RunningStatsSupport(IntervalSupport):
    """Support ``mean +- k * std`` of the Bellman targets, tracked by moving averages.

    The mean and the variance of the targets are exponential moving averages of the batch
    moments (the first batch initialises them): the mean ``m <- (1 - w) m + w mu_b`` and the
    variance about it, ``v <- (1 - w) v + w s_b^2 + w (1 - w) (mu_b - m)^2`` with the batch
    mean ``mu_b`` and variance ``s_b^2`` (the same ``EMA(y^2) - EMA(y)^2`` as moving averages
    of the raw moments, without their cancellation: at targets of 1e5 with a spread of 30,
    float32 raw moments give a standard deviation of 0). A simple non-learning baseline for
    the adaptive support.

    Args:
        v_min, v_max: initial interval.
        num_bins, sigma_ratio, encoding, symlog: as in :class:`Support`.
        k: number of standard deviations each side, > 0 (default 3).
        momentum: weight of the newest batch, in (0, 1] (default 0.01).
    """

    def __init__(
        self,
        v_min: float = -10.0,
        v_max: float = 10.0,
        num_bins: int = 51,
        sigma_ratio: float = 0.75,
        *,
        k: float = 3.0,
        momentum: float = 0.01,
        encoding: Encoding = "hl_gauss",
        symlog: bool = False,
    ) -> None:
        super().__init__(v_min, v_max, num_bins, sigma_ratio, encoding=encoding, symlog=symlog)
        self.k = _check_positive("k", k)
        self.momentum = _check_unit_interval("momentum", momentum)
        self.register_buffer("target_mean", torch.zeros(()))
        self.register_buffer("target_var", torch.zeros(()))
        self.register_buffer("initialised", torch.zeros((), dtype=torch.bool))

    def _load_from_state_dict(self, state_dict, prefix, *args, **kwargs) -> None:
        # checkpoints of torchrl_ahl 0.1 stored the moving average of y^2, not the variance
        if prefix + "target_sq_mean" in state_dict and prefix + "target_var" not in state_dict:
            sq_mean = state_dict.pop(prefix + "target_sq_mean")
            mean = state_dict[prefix + "target_mean"]
            state_dict[prefix + "target_var"] = (sq_mean - mean.pow(2)).clamp_min(0.0)
        super()._load_from_state_dict(state_dict, prefix, *args, **kwargs)

    def _update(
        self, target: Tensor, reward: Tensor | None, accept: Tensor, logits: Tensor | None
    ) -> None:
        with torch.no_grad():
            # the moments in the statistics' own dtype (lerp takes one dtype; float64 rewards
            # make float64 targets for a float32 support)
            target = target.to(self.target_mean.dtype)
            # (a where of two Python floats is float32: a float64 support's momentum 0.01 was
            # 0.009999999776)
            one = torch.ones((), dtype=target.dtype, device=target.device)
            weight = torch.where(self.initialised, self.momentum, one)
            batch_mean = target.mean()
            batch_var = (target - batch_mean).pow(2).mean()
            mean = torch.lerp(self.target_mean, batch_mean, weight)
            # the mixture's variance about the new mean: centred terms only
            var = torch.lerp(self.target_var, batch_var, weight) + weight * (1.0 - weight) * (
                batch_mean - self.target_mean
            ).pow(2)
            std = var.sqrt()
            # moments that overflowed (a spread beyond 1.8e19 in float32 squares to inf) give
            # no interval: the batch is skipped, and the statistics keep their last values
            accept = accept & self._set_interval(mean - self.k * std, mean + self.k * std, accept)
            self.target_mean.copy_(torch.where(accept, mean, self.target_mean))
            self.target_var.copy_(torch.where(accept, var, self.target_var))
            self.initialised.logical_or_(accept)


class TwoSidedAdaptiveSupport(IntervalSupport):
    """A learned support whose two ends grow, shrink and follow the targets independently.

    A controller on the same signal as :class:`AdaptiveSupport`, the projection error and
    truncated mass of the batch's Bellman targets, read at each end of the support from the
    batch's extreme target. Measured in bins of the current interval (``w = width / m``), the
    distance ``d`` of the extreme target from its end fixes both: a target at ``d`` bins inside
    the edge loses ``Phi(-d / sigma_ratio)`` of its HL-Gauss mass to truncation, and once it is
    beyond the outer bin centre (``d < 1/2``) its projection error is dominated by truncation,
    ``eps(y) -> c_m - y`` far out. Each end, on its own:

    - **grows** as soon as the extreme target on its side lies beyond the outer bin centre
      (``d < 1/2``, truncated mass above ``Phi(-1 / (2 sigma_ratio))``, 25% at the default
      ratio): the end moves ``grow_rate`` of the way to the position where that target sits
      ``margin`` bins inside the edge. The step is the distance itself, not a fixed rate, so
      an end reaches targets 10 or 10^6 away in one update (with the default
      ``grow_rate=1``);
    - **shrinks** only after the extreme targets of ``patience`` consecutive batches have all
      stayed more than ``margin + shrink_slack * m`` bins inside the edge; then each update
      moves the end ``shrink_rate`` of the way to where the largest extreme seen since would sit
      ``margin`` bins inside, until a batch's extreme comes within a quarter bin of that resting
      place (a Schmitt trigger). The gap between the grow trigger (``1/2`` bin), the resting
      place (``margin`` bins) and the shrink trigger (``margin + shrink_slack * m`` bins) is the
      hysteresis that keeps an end still when the targets are: it neither ratchets (it gives
      width back) nor oscillates (it never shrinks to where it would have to grow again). A
      growth within ``patience`` updates of a shrink means the shrink gave back width still
      needed: that end's patience doubles (up to ``2^10`` times), so on targets with unbounded
      tails the shrinks die out;

    The thresholds follow from the encoding, not from tuning:

    - ``margin = max(1, sigma_ratio * Phi^{-1}(coverage))`` bins: the extreme target keeps at
      least ``coverage`` of its Gaussian inside the support (1.75 bins at the defaults
      ``coverage=0.99``, ``sigma_ratio=0.75``; at least one bin, so that it is always inside the
      outer centre with half a bin to spare, and for two-hot);
    - ``shrink_slack = 0.02``: an end gives width back only when more than 2% of the bins lie
      unused beyond its resting place, i.e. when the resolution lost exceeds 2%. An end whose
      gap to the extreme target stays at or under ``shrink_gap = margin + 0.02 m`` bins is never
      calm, so never shrinks: once settled, at most ``2 * (margin + 0.02 m)`` bins of the support
      (10.8% at 51 bins) lie beyond the targets' range (an end just shrunk rests ``margin`` bins
      out);
    - ``patience = 1000`` updates: with ``n`` targets a batch, a region holding a fraction
      ``q`` of the targets' distribution goes unvisited by ``1000 n`` targets with probability
      ``(1 - q)^(1000 n)``: at ``n = 256`` an end gives up a region only when it holds less than
      about ``1.2e-5`` of the targets (95% confidence), so that the region is not needed again
      within the next thousand updates.

    Bootstrapping cannot push an end away: a critic saturated in its top bin decodes to the
    outer centre ``c_m``, and bootstraps targets ``r + gamma * c_m``, beyond ``c_m`` exactly while
    ``c_m < r / (1 - gamma)``. The end therefore grows to the values' true range and stops there
    (it overshoots by at most ``margin`` bins), whatever the margin; the paper's objective over
    all targets instead counts the truncation error of targets *inside* the edge, which grows
    with the interval itself (see :class:`AdaptiveSupport`).

    Every step is a ``torch.where`` on the device: no host sync, no Python branch on a tensor,
    ``torch.compile(fullgraph=True)``-able. Eagerly on the CPU, where a host sync is free, the
    same controller runs on Python floats instead (17 operator calls an update, not 121).
    Counters ``num_grow_steps`` and ``num_shrink_steps`` (``[lower, upper]``) and
    ``shrink_distance`` (the total distance each end moved back) record the dynamics.

    With ``initial="first_batch"`` the first accepted update places both ends where that batch's
    extreme targets sit ``margin`` bins inside, whatever ``[v_min, v_max]`` is (a batch whose
    spread the bins cannot resolve keeps the given width, centred on its targets). The given
    interval still decodes the critic before that update, so in RL it sets the first targets'
    bootstrapped part: keep it small (``[-1, 1]``). An interval started too wide must later
    shrink, and a shrink re-scales what every logit decodes to while the critic is learning (on
    CartPole with rewards x0.01, docs/results.md, the runs stopped learning after it); placed on
    the first targets, the interval only has to follow the values from there (it still shrinks
    if they contract).

    This is this package's own design (no paper); it answers the failure modes of AHL-Gaussian
    measured in ``docs/results.md`` (grow-only, centred at the start, growth rate bounded).

    Args:
        v_min, v_max: initial interval (default ``[-1, 1]``).
        num_bins: number of bins ``m``; must leave room for the margins (``m > 2 * margin``).
        sigma_ratio, encoding, symlog: as in :class:`Support`.
        initial: ``"interval"`` (start at ``[v_min, v_max]``, the default) or ``"first_batch"``
            (start on the first batch's targets, see above).
        coverage: share of the extreme target's Gaussian kept inside, in (0.5, 1) (default 0.99).
        grow_rate: share of the distance to the resting place covered per growing update, in
            (0, 1] (default 1: at once).
        shrink_rate: share of the slack given back per shrinking update, in (0, 1] (default 0.01:
            a time constant of 100 updates).
        shrink_slack: unused share of the bins beyond an end that makes it shrink, in (0, 1)
            (default 0.02).
        patience: consecutive calm batches before an end shrinks, >= 1 (default 1000).

    Examples:
        >>> import torch
        >>> support = TwoSidedAdaptiveSupport(-1.0, 1.0, num_bins=51)
        >>> support.update(torch.linspace(-1000.0, 0.0, 256))  # one-signed values
        >>> bool(support.v_min < -1000.0 < 0.0 < support.v_max < 50.0)
        True
    """

    def __init__(
        self,
        v_min: float = -1.0,
        v_max: float = 1.0,
        num_bins: int = 51,
        sigma_ratio: float = 0.75,
        *,
        coverage: float = 0.99,
        grow_rate: float = 1.0,
        shrink_rate: float = 0.01,
        shrink_slack: float = 0.02,
        patience: int = 1000,
        initial: Literal["interval", "first_batch"] = "interval",
        encoding: Encoding = "hl_gauss",
        symlog: bool = False,
    ) -> None:
        super().__init__(v_min, v_max, num_bins, sigma_ratio, encoding=encoding, symlog=symlog)
        self.initial = _check_choice("initial", initial, ("interval", "first_batch"))
        self.coverage = _check_finite("coverage", coverage)
        if not 0.5 < self.coverage < 1.0:
            raise ValueError(f"coverage must lie in (0.5, 1), got {coverage}")
        self.grow_rate = _check_unit_interval("grow_rate", grow_rate)
        self.shrink_rate = _check_unit_interval("shrink_rate", shrink_rate)
        self.shrink_slack = _check_unit_interval("shrink_slack", shrink_slack, high_open=True)
        self.patience = _check_integer("patience", patience, 1)
        # in bins of the current interval
        self.margin = max(1.0, self.sigma_ratio * NormalDist().inv_cdf(self.coverage))
        if 2.0 * self.margin >= num_bins:
            raise ValueError(
                f"num_bins={num_bins} leaves no room for the margin of {self.margin:.3g} bins at "
                f"each end (coverage={coverage}, sigma_ratio={sigma_ratio}): use more bins "
                f"(num_bins > {math.ceil(2 * self.margin)}) or a lower coverage"
            )
        self.shrink_gap = self.margin + self.shrink_slack * num_bins
        # per end, [lower, upper]
        self.register_buffer("calm_streak", torch.zeros(2, dtype=torch.long))
        self.register_buffer("calm_extreme", torch.zeros(2))
        self.max_backoff = 10
        self.register_buffer("current_patience", torch.full((2,), patience, dtype=torch.long))
        self.register_buffer("since_shrink", torch.full((2,), 2**62, dtype=torch.long))
        self.register_buffer("shrinking", torch.zeros(2, dtype=torch.bool))
        self.register_buffer("num_grow_steps", torch.zeros(2, dtype=torch.long))
        self.register_buffer("num_shrink_steps", torch.zeros(2, dtype=torch.long))
        self.register_buffer("shrink_distance", torch.zeros(2))
        self.register_buffer("num_updates", torch.zeros((), dtype=torch.long))

    def _update(
        self, target: Tensor, reward: Tensor | None, accept: Tensor, logits: Tensor | None
    ) -> None:
        with torch.no_grad():
            if _on_host(target) and not self.symlog:  # accept is true there
                self._update_on_host(target)
                return
            dtype = self.lower.dtype
            m = self.num_bins
            lower, upper = self.lower, self.upper
            width = (upper - lower) / m
            # extremes as distances outwards, so that both ends read the same way:
            # index 0 is the lower end (mirrored), index 1 the upper end
            ends = torch.stack([-lower, upper])
            extreme = torch.stack([-target.min(), target.max()]).to(dtype)
            gap = (ends - extreme) / width  # bins between the extreme target and the edge
            grow = gap < 0.5
            calm = gap > self.shrink_gap
            streak = torch.where(calm, self.calm_streak + 1, torch.zeros_like(self.calm_streak))
            tracking = (calm & (self.calm_streak > 0)) | self.shrinking
            seen = torch.where(tracking, torch.maximum(self.calm_extreme, extreme), extreme)
            # judged on the extreme of the whole calm streak, in today's bins (a growth of the
            # other end may have widened them since)
            gap_seen = (ends - seen) / width
            # a shrink starts after ``patience`` calm batches and goes on (even through batches
            # that are no longer calm) until the extreme is back within a quarter bin of the
            # resting place: a Schmitt trigger between shrink_gap and margin + 1/4
            start = calm & (streak >= self.current_patience) & (gap_seen > self.shrink_gap)
            shrink = (start | self.shrinking) & (gap_seen > self.margin + 0.25)
            # a full calm window whose extreme does not allow a shrink starts a new window, so
            # that an old extreme (measured in bins that have changed since) does not block
            # shrinking forever
            stale = calm & (streak >= self.current_patience) & ~shrink
            streak = torch.where(stale, torch.zeros_like(streak), streak)
            # a growth soon after a shrink means the shrink gave back width still needed:
            # back off (wait twice as long before the next one)
            regret = grow & (self.since_shrink < self.current_patience)
            patience = torch.where(
                regret,
                (2 * self.current_patience).clamp_max(self.patience * 2**self.max_backoff),
                self.current_patience,
            )
            since_shrink = torch.where(shrink, torch.zeros_like(streak), self.since_shrink + 1)
            moving = grow | shrink
            # resting place: the extreme ``margin`` bins inside, both moving ends solved together
            # (the bin width is that of the new interval)
            anchor = torch.where(grow, extreme, torch.where(shrink, seen, ends))
            span = anchor.sum()  # = upper anchor - lower anchor, since index 0 is mirrored
            new_width = span / (m - self.margin * moving.to(dtype).sum())
            rest = anchor + self.margin * new_width
            # in the interval's dtype (a where of two Python floats is float32: a float64
            # support shrank at 0.2000000030 for shrink_rate=0.2)
            still = torch.zeros_like(ends)
            rate = torch.where(grow, self.grow_rate, torch.where(shrink, self.shrink_rate, still))
            new_ends = torch.lerp(ends, rest.to(dtype), rate)
            # an end that grows while the other shrinks rests against where the other end
            # actually goes: it covers only shrink_rate of its way this update, so the joint
            # solve (both at rest) would leave the bins wider than it assumed and the extreme
            # short of its margin. With the other end's new position E fixed, the growing end
            # e = extreme + margin (e + E) / m, i.e. e = (m extreme + margin E) / (m - margin)
            # (the joint solve's own answer, up to rounding, when the other end stays put)
            alone = grow & shrink.flip(0)
            # (divided first: m * anchor overflows float32 for ends beyond max / m)
            solo = anchor * (m / (m - self.margin)) + new_ends.flip(0) * (
                self.margin / (m - self.margin)
            )
            new_ends = torch.where(alone, torch.lerp(ends, solo.to(dtype), rate), new_ends)
            # a growth only moves outwards, a shrink only inwards
            new_ends = torch.where(grow, torch.maximum(new_ends, ends), new_ends)
            new_ends = torch.where(shrink, torch.minimum(new_ends, ends), new_ends)
            if self.initial == "first_batch":
                # the first accepted batch places both ends, its extremes margin bins inside;
                # a spread the bins cannot resolve (each bin narrower than sqrt(eps) of the
                # values, half their significant digits) counts as none: the given width
                first = self.num_updates == 0
                spread = extreme.sum()  # = max - min, since index 0 is mirrored
                resolvable = spread > m * math.sqrt(torch.finfo(dtype).eps) * extreme.abs().max()
                half = 0.5 * torch.where(
                    resolvable, spread * (m / (m - 2.0 * self.margin)), ends.sum()
                )
                middle = 0.5 * extreme[1] - 0.5 * extreme[0]  # halved first: no overflow
                placed = torch.stack([half - middle, middle + half])
                new_ends = torch.where(first, placed, new_ends)
                # the placement is neither a growth nor a shrink: no controller state follows
                # from the given interval
                grow, shrink = grow & ~first, shrink & ~first
                streak = torch.where(first, torch.zeros_like(streak), streak)
                since_shrink = torch.where(first, self.since_shrink + 1, since_shrink)
                patience = torch.where(first, self.current_patience, patience)
            shrunk = torch.where(shrink, ends - new_ends, torch.zeros_like(ends))

            accept = accept & self._set_interval(-new_ends[0], new_ends[1], accept)
            self.calm_streak.copy_(torch.where(accept, streak, self.calm_streak))
            self.current_patience.copy_(torch.where(accept, patience, self.current_patience))
            self.shrinking.copy_(torch.where(accept, shrink, self.shrinking))
            self.since_shrink.copy_(torch.where(accept, since_shrink, self.since_shrink))
            self.calm_extreme.copy_(torch.where(accept, seen, self.calm_extreme))
            self.num_grow_steps.add_(grow & accept)
            self.num_shrink_steps.add_(shrink & accept)
            self.shrink_distance.add_(torch.where(accept, shrunk, torch.zeros_like(shrunk)))
            self.num_updates.add_(accept)

    def _update_on_host(self, target: Tensor) -> None:
        """:meth:`_update` of an accepted batch on the eager CPU path (``_on_host``, not
        ``symlog``): the same controller, step for step, on the interval's and the controller's
        scalars in Python floats (float64; the tensor path's 121 operator calls on 2-element
        tensors become about a dozen). ``tests/test_supports.py`` checks it against the tensor
        path update by update."""
        m, margin = self.num_bins, self.margin
        low, high = self.lower.item(), self.upper.item()
        width = (high - low) / m
        ends = (-low, high)  # distances outwards: index 0 is the lower end, mirrored
        if target.dtype != self.lower.dtype:  # read in the interval's dtype, as the tensor path
            target = target.to(self.lower.dtype)  # does (beyond float32's range: infinite)
        t_min, t_max = torch.aminmax(target)
        extreme = (-t_min.item(), t_max.item())
        old_streak, old_extreme = self.calm_streak.tolist(), self.calm_extreme.tolist()
        old_patience, old_since = self.current_patience.tolist(), self.since_shrink.tolist()
        old_shrinking = self.shrinking.tolist()
        grow, shrink, streak, seen, patience, since, anchor = ([], [], [], [], [], [], [])
        for i in (0, 1):
            gap = (ends[i] - extreme[i]) / width  # bins between the extreme target and the edge
            calm = gap > self.shrink_gap
            grow.append(gap < 0.5)
            run = old_streak[i] + 1 if calm else 0
            tracking = (calm and old_streak[i] > 0) or old_shrinking[i]
            seen.append(max(old_extreme[i], extreme[i]) if tracking else extreme[i])
            gap_seen = (ends[i] - seen[i]) / width
            full = calm and run >= old_patience[i]
            start = full and gap_seen > self.shrink_gap
            shrink.append((start or old_shrinking[i]) and gap_seen > margin + 0.25)
            streak.append(0 if full and not shrink[i] else run)  # a stale window starts anew
            regret = grow[i] and old_since[i] < old_patience[i]
            ceiling = self.patience * 2**self.max_backoff
            patience.append(min(2 * old_patience[i], ceiling) if regret else old_patience[i])
            since.append(0 if shrink[i] else old_since[i] + 1)
            anchor.append(extreme[i] if grow[i] else seen[i] if shrink[i] else ends[i])
        moving = sum(g or s for g, s in zip(grow, shrink, strict=True))
        new_width = (anchor[0] + anchor[1]) / (m - margin * moving)
        rate = [
            self.grow_rate if g else self.shrink_rate if s else 0.0
            for g, s in zip(grow, shrink, strict=True)
        ]
        new_ends = [_lerp(ends[i], anchor[i] + margin * new_width, rate[i]) for i in (0, 1)]
        for i in (0, 1):
            if grow[i] and shrink[1 - i]:  # rests against where the other end actually goes
                solo = anchor[i] * (m / (m - margin)) + new_ends[1 - i] * (margin / (m - margin))
                new_ends[i] = _lerp(ends[i], solo, rate[i])
        for i in (0, 1):  # a growth only moves outwards, a shrink only inwards
            if grow[i]:
                new_ends[i] = max(new_ends[i], ends[i])
            if shrink[i]:
                new_ends[i] = min(new_ends[i], ends[i])
        if self.initial == "first_batch" and self.num_updates.item() == 0:
            spread = extreme[0] + extreme[1]  # max - min
            eps = torch.finfo(self.lower.dtype).eps
            resolvable = spread > m * math.sqrt(eps) * max(abs(extreme[0]), abs(extreme[1]))
            half = 0.5 * (spread * (m / (m - 2.0 * margin)) if resolvable else ends[0] + ends[1])
            middle = 0.5 * extreme[1] - 0.5 * extreme[0]
            new_ends = [half - middle, middle + half]
            grow, shrink, streak = [False, False], [False, False], [0, 0]
            since, patience = [s + 1 for s in old_since], old_patience
        if not self._set_interval_on_host(-new_ends[0], new_ends[1]):
            return
        shrunk = [ends[i] - new_ends[i] if shrink[i] else 0.0 for i in (0, 1)]
        _store(self.calm_streak, streak)
        _store(self.current_patience, patience)
        _store(self.shrinking, shrink)
        _store(self.since_shrink, since)
        _store(self.calm_extreme, seen)
        if any(grow):
            counts = self.num_grow_steps.tolist()
            _store(self.num_grow_steps, [n + g for n, g in zip(counts, grow, strict=True)])
        if any(shrink):
            counts = self.num_shrink_steps.tolist()
            _store(self.num_shrink_steps, [n + s for n, s in zip(counts, shrink, strict=True)])
            distance = self.shrink_distance.tolist()
            _store(self.shrink_distance, [d + x for d, x in zip(distance, shrunk, strict=True)])
        self.num_updates.add_(1)

    def extra_repr(self) -> str:
        return (
            super().extra_repr() + f", coverage={self.coverage}, grow_rate={self.grow_rate}, "
            f"shrink_rate={self.shrink_rate}, shrink_slack={self.shrink_slack}, "
            f"patience={self.patience}, initial={self.initial!r}"
        )


def _normal_pdf(x: Tensor) -> Tensor:
    return torch.exp(-0.5 * x * x) * (1.0 / math.sqrt(2.0 * math.pi))


class DySELSupport(IntervalSupport):
    """DySEL: both ends learned under a width penalty and a mass-coverage constraint.

    Chang, Osa & Harada 2026, "Learning the Supports for Categorical Critic in Reinforcement
    Learning" (arXiv 2607.01880). The ends ``v_min``, ``v_max`` minimise

    ``alpha * max(|v_min|, |v_max|) + CE / alpha + lambda * (mean(1 - Z) - epsilon)``

    where ``CE`` is the critic's cross-entropy against the HL-Gauss targets (it depends on the
    ends through the target histogram), ``1 - Z`` the truncated mass of each target, and the
    multiplier ``lambda >= 0`` is raised by dual ascent (Adam, step 1e-3) while the mean
    truncated mass exceeds ``epsilon = 0.005``. The paper uses 128 bins with TD3.

    Choices the paper's summary leaves open, made here (each an argument):

    - parameters: the ends in symlog space, ``v = symexp(theta)``, stepped by Adam (state in
      buffers, so ``state_dict`` holds it) with step size ``lr`` (default 1e-3, the dual's);
      symlog makes a step relative for large values and lets an end cross 0;
    - units: the width penalty is measured in bins, ``max(|v_min|, |v_max|) / w`` with the bin
      width ``w`` held constant in the gradient. CE and truncated mass are dimensionless, so
      this makes the multiplier that balances the width independent of the task's value scale
      (in raw units it grows with the values, and a dual step of 1e-3 would need about
      ``value scale / 1e-3`` updates to reach it). Without the CE term (no logits) the
      constrained optimum (the narrowest support whose mean truncated mass is ``epsilon``) is
      the paper's; with it, the width's weight against CE differs from the paper's raw-unit
      penalty by the factor ``1 / w``: ``alpha`` (default 0.01) weighs one bin of width
      against the cross-entropy;
    - ``CE`` needs the critic's logits: losses pass them to :meth:`Support.update`
      (``logits=``; SAC's and TD3's the ensemble's mean log-probabilities, which make ``CE``
      the members' mean cross-entropy); called without them (synthetic streams) the objective
      is the width penalty and the constraint alone;
    - far targets: the truncated mass of a target many sigmas outside is 1 with a vanishing
      gradient, so in the constraint's gradient a target further than ``grad_sigmas`` (default
      1) sigmas outside counts as if it were that far; the CE gradient of a target beyond the
      8-sigma clip of the encoding is 0;
    - ``lambda`` starts at ``initial_lambda`` (default 0).

    The gradients are in closed form (the tests check them against autograd): with
    ``A = (m / r) (v_min - y) / (v_max - v_min)`` every standardised edge is ``z_j = A + j / r``
    (``r = sigma_ratio``), so the ends enter the histogram only through ``A``.

    Args:
        v_min, v_max: initial interval (default ``[-1, 1]``).
        num_bins: number of bins (default 128, the paper's).
        sigma_ratio, symlog: as in :class:`Support` (HL-Gauss encoding only: the constraint is
            on the Gaussian's mass).
        alpha: weight of the width penalty, > 0.
        epsilon: allowed mean truncated mass, in (0, 1) (default 0.005).
        lr: Adam step of the ends (in symlog space), > 0.
        dual_lr: Adam step of the multiplier, > 0 (default 1e-3).
        initial_lambda: starting multiplier, >= 0.
        grad_sigmas: distance (in sigmas) beyond which an outside target's constraint gradient
            is that of a target this far out, > 0.

    Examples:
        >>> import torch
        >>> support = DySELSupport(-10.0, 10.0, num_bins=128)
        >>> for _ in range(50):
        ...     support.update(torch.rand(256) * 4 - 2)  # targets well inside: the ends shrink
        >>> bool(support.v_max < 10.0)
        True
    """

    uses_logits = True

    def __init__(
        self,
        v_min: float = -1.0,
        v_max: float = 1.0,
        num_bins: int = 128,
        sigma_ratio: float = 0.75,
        *,
        alpha: float = 0.01,
        epsilon: float = 0.005,
        lr: float = 1e-3,
        dual_lr: float = 1e-3,
        initial_lambda: float = 0.0,
        grad_sigmas: float = 1.0,
        encoding: Encoding = "hl_gauss",
        symlog: bool = False,
    ) -> None:
        if encoding != "hl_gauss":
            raise ValueError(
                f"encoding must be 'hl_gauss' for DySELSupport (its constraint is on the "
                f"Gaussian's mass), got {encoding!r}"
            )
        super().__init__(v_min, v_max, num_bins, sigma_ratio, encoding=encoding, symlog=symlog)
        self.alpha = _check_positive("alpha", alpha)
        self.epsilon = _check_unit_interval("epsilon", epsilon, high_open=True)
        self.lr = _check_positive("lr", lr)
        self.dual_lr = _check_positive("dual_lr", dual_lr)
        initial_lambda = _check_non_negative("initial_lambda", initial_lambda)
        self.grad_sigmas = _check_positive("grad_sigmas", grad_sigmas)
        self.betas = (0.9, 0.999)
        self.adam_eps = 1e-8
        self.register_buffer("multiplier", torch.tensor(initial_lambda))
        # Adam moments: [theta_lower, theta_upper, lambda]
        self.register_buffer("exp_avg", torch.zeros(3))
        self.register_buffer("exp_avg_sq", torch.zeros(3))
        self.register_buffer("num_updates", torch.zeros((), dtype=torch.long))
        self.register_buffer("mean_truncated_mass", torch.zeros(()))

    def support_grad(self, target: Tensor, logits: Tensor | None = None) -> tuple[Tensor, Tensor]:
        """Gradients of the objective's three terms with respect to ``(v_min, v_max)``.

        Returns ``(width, critic, constraint)`` stacked as a ``(3, 2)`` tensor (the critic's row
        is 0 without ``logits``) and the batch's mean truncated mass. Width and critic terms
        carry their weights (``alpha / w``, ``1 / alpha``); the constraint's row is
        ``d mean(1 - Z) / d ends``, before ``lambda``.
        """
        dtype = self.lower.dtype
        y = target.to(dtype).reshape(-1)
        lower, upper = self.lower, self.upper
        m, r = self.num_bins, self.sigma_ratio
        span = upper - lower
        width = span / m
        sigma = r * width
        edges = self._edges(lower, upper)
        trunc = F.truncated_mass(y, edges, sigma).mean()
        # width: alpha * max(|v_min|, |v_max|) / w, w held constant; the larger end takes the
        # whole gradient, and on a tie (a symmetric interval, the defaults' start) each end
        # half of it, as autograd splits torch.maximum's
        share = 0.5 + 0.5 * torch.sign(lower.abs() - upper.abs())  # the lower end's: 1, 1/2, 0
        d_width = torch.stack([share * torch.sign(lower), (1.0 - share) * torch.sign(upper)]) * (
            self.alpha / width
        )
        # constraint: Z = Phi(A + m / r) - Phi(A), A = (m / r) (v_min - y) / span
        near = torch.clamp(y, lower - self.grad_sigmas * sigma, upper + self.grad_sigmas * sigma)
        a = (lower - near) / sigma
        d_z = _normal_pdf(a + m / r) - _normal_pdf(a)
        d_a = torch.stack([upper - near, near - lower]) * ((m / r) / span**2)  # (2, n)
        d_trunc = -(d_z * d_a).mean(-1)
        d_critic = torch.zeros_like(d_trunc)
        if logits is not None:
            log_q = torch.log_softmax(logits.to(dtype), -1).reshape(-1, m)
            far = F._FAR_SIGMAS * sigma
            clipped = (y < lower - far) | (y > upper + far)
            yc = torch.clamp(y, lower - far, upper + far)
            z = (edges - yc.unsqueeze(-1)) / sigma  # (n, m + 1)
            mass = 0.5 * F.gaussian_bin_mass(z / math.sqrt(2.0))
            total = mass.sum(-1, keepdim=True)
            probs = mass / total
            reach = F._z_max(z.dtype) * math.sqrt(2.0)  # pdf stays a normal float: fast
            pdf = _normal_pdf(z.clamp(-reach, reach))
            d_mass = pdf[:, 1:] - pdf[:, :-1]
            d_probs = (d_mass - probs * (pdf[:, -1:] - pdf[:, :1])) / total
            d_ce = -(log_q * d_probs).sum(-1)
            d_ce = torch.where(clipped, torch.zeros_like(d_ce), d_ce)
            d_ay = torch.stack([upper - yc, yc - lower]) * ((m / r) / span**2)
            d_critic = (d_ce * d_ay).mean(-1) / self.alpha
        return torch.stack([d_width, d_critic, d_trunc]), trunc

    def _update(
        self, target: Tensor, reward: Tensor | None, accept: Tensor, logits: Tensor | None
    ) -> None:
        with torch.no_grad():
            grads, trunc = self.support_grad(target, logits)
            if _on_host(target) and not self.symlog:  # accept is true there
                self._step_on_host(grads.tolist(), trunc.item())
                return
            width = (self.upper - self.lower) / self.num_bins
            # measured in bins (times w), and through v = symexp(theta): dv / dtheta = 1 + |v|
            ends = torch.stack([self.lower, self.upper])
            grad_ends = width * (grads[0] + grads[1] + self.multiplier * grads[2])
            grad_theta = grad_ends * (1.0 + ends.abs())
            # dual ascent: the multiplier descends minus the violation
            grad = torch.cat([grad_theta, (self.epsilon - trunc).reshape(1)])
            b1, b2 = self.betas
            exp_avg = torch.lerp(self.exp_avg, grad, 1 - b1)
            exp_avg_sq = torch.lerp(self.exp_avg_sq, grad * grad, 1 - b2)
            # the bias corrections' powers in float64, as torch.optim.Adam takes them in Python
            # floats (0.999 rounded to float32 and raised to the power t was 1.2e-5 off at
            # t = 100); the corrections are then rounded once, into the moments' dtype
            t = (self.num_updates + 1).to(torch.float64)
            step = (exp_avg / (1 - b1**t)) / ((exp_avg_sq / (1 - b2**t)).sqrt() + self.adam_eps)
            new_ends = F.symexp(F.symlog(ends) - self.lr * step[:2])
            multiplier = (self.multiplier - self.dual_lr * step[2]).clamp_min(0.0)
            # non-finite ends are _set_interval's to refuse (and count), as for every strategy
            # moments or a multiplier beyond the dtype (a gradient above 1.8e19 squares to inf
            # in float32) are refused, not counted, and the state kept: an inf second moment
            # would freeze every later step at 0
            accept = accept & F._all_finite(torch.cat([multiplier.reshape(1), exp_avg_sq]))
            accept = accept & self._set_interval(new_ends[0], new_ends[1], accept)
            self.multiplier.copy_(torch.where(accept, multiplier, self.multiplier))
            self.exp_avg.copy_(torch.where(accept, exp_avg, self.exp_avg))
            self.exp_avg_sq.copy_(torch.where(accept, exp_avg_sq, self.exp_avg_sq))
            self.mean_truncated_mass.copy_(torch.where(accept, trunc, self.mean_truncated_mass))
            self.num_updates.add_(accept)

    def _step_on_host(self, grads: list[list[float]], trunc: float) -> None:
        """:meth:`_update`'s Adam step of an accepted batch on the eager CPU path
        (``_on_host``, not ``symlog``), from :meth:`support_grad`'s rows and truncated mass, in
        Python floats (float64): the same step as the tensor path's, without its 45 operator
        calls on 3-element tensors. ``tests/test_supports.py`` checks it against that path."""
        low, high = self.lower.item(), self.upper.item()
        width = (high - low) / self.num_bins
        multiplier = self.multiplier.item()
        ends = (low, high)
        # measured in bins (times w), and through v = symexp(theta): dv / dtheta = 1 + |v|
        grad = [
            width * (grads[0][i] + grads[1][i] + multiplier * grads[2][i]) * (1.0 + abs(ends[i]))
            for i in (0, 1)
        ]
        grad.append(self.epsilon - trunc)  # dual ascent: the multiplier descends the violation
        b1, b2 = self.betas
        exp_avg = [_lerp(a, g, 1 - b1) for a, g in zip(self.exp_avg.tolist(), grad, strict=True)]
        exp_avg_sq = [
            _lerp(a, g * g, 1 - b2) for a, g in zip(self.exp_avg_sq.tolist(), grad, strict=True)
        ]
        t = self.num_updates.item() + 1
        step = [
            (a / (1 - b1**t)) / (math.sqrt(v / (1 - b2**t)) + self.adam_eps)
            for a, v in zip(exp_avg, exp_avg_sq, strict=True)
        ]
        new_ends = [_symexp(_symlog(ends[i]) - self.lr * step[i]) for i in (0, 1)]
        multiplier = max(multiplier - self.dual_lr * step[2], 0.0)
        # refused, and not counted, as on the tensor path: a multiplier, a squared gradient or
        # a second moment beyond the dtype (NaN compares False)
        top = torch.finfo(self.multiplier.dtype).max
        if not all(abs(x) <= top for x in (multiplier, *(g * g for g in grad), *exp_avg_sq)):
            return
        if not self._set_interval_on_host(*new_ends):
            return
        self.multiplier.fill_(multiplier)
        _store(self.exp_avg, exp_avg)
        _store(self.exp_avg_sq, exp_avg_sq)
        self.mean_truncated_mass.fill_(trunc)
        self.num_updates.add_(1)

    def extra_repr(self) -> str:
        return (
            super().extra_repr() + f", alpha={self.alpha}, epsilon={self.epsilon}, lr={self.lr}, "
            f"dual_lr={self.dual_lr}, grad_sigmas={self.grad_sigmas}"
        )
