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

Non-finite targets (or rewards) never corrupt a support: a batch containing one is skipped
whole, and counted in the ``num_skipped_updates`` buffer. The check is done on the device
(``torch.where``), without a host sync.
"""

from __future__ import annotations

import math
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
]

Encoding = Literal["hl_gauss", "two_hot"]
ENCODINGS = ("hl_gauss", "two_hot")
# Smallest half-width any heuristic may produce, so that v_min < v_max always holds.
_MIN_HALF_WIDTH = 1e-3


def _check_finite(name: str, value: float) -> float:
    if not isinstance(value, (int, float)) or isinstance(value, bool):
        raise TypeError(f"{name} must be a real number, got {type(value).__name__}")
    if not math.isfinite(value):
        raise ValueError(f"{name} must be finite, got {value}")
    return float(value)


def _check_positive(name: str, value: float) -> float:
    value = _check_finite(name, value)
    if value <= 0:
        raise ValueError(f"{name} must be > 0 (a finite positive number), got {value}")
    return value


def _check_unit_interval(name: str, value: float, *, low_open: bool, high_open: bool) -> float:
    value = _check_finite(name, value)
    ok_low = value > 0 if low_open else value >= 0
    ok_high = value < 1 if high_open else value <= 1
    if not (ok_low and ok_high):
        interval = f"{'(' if low_open else '['}0, 1{')' if high_open else ']'}"
        raise ValueError(f"{name} must lie in {interval}, got {value}")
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
    which a loss (through its value estimator) calls with every batch of Bellman targets.
    Updates happen only in training mode: ``support.eval()`` freezes the interval.

    Args:
        num_bins: number of bins ``m`` (the critic's output size), at least 2.
        sigma_ratio: HL-Gauss ``sigma / bin_width``, > 0. Default 0.75 (Farebrother et al.).
        encoding: ``"hl_gauss"`` (default) or ``"two_hot"``.
        symlog: encode in symlog space.
    """

    def __init__(
        self,
        num_bins: int,
        sigma_ratio: float = 0.75,
        *,
        encoding: Encoding = "hl_gauss",
        symlog: bool = False,
    ) -> None:
        super().__init__()
        if isinstance(num_bins, bool) or not isinstance(num_bins, int) or num_bins < 2:
            raise ValueError(f"num_bins must be an integer >= 2, got {num_bins!r}")
        self.sigma_ratio = _check_positive("sigma_ratio", sigma_ratio)
        if encoding not in ENCODINGS:
            raise ValueError(f"encoding must be one of {ENCODINGS}, got {encoding!r}")
        self.num_bins = num_bins
        self.encoding = encoding
        self.symlog = bool(symlog)
        # float64 constants (exact under .double()), each with a float32 working copy so that
        # the hot path casts nothing; see _constant
        unit = torch.linspace(0.0, 1.0, num_bins + 1, dtype=torch.float64)
        self._register_constant("_unit_edges", unit)
        self.register_buffer("num_skipped_updates", torch.zeros((), dtype=torch.long))

    def _register_constant(self, name: str, value: Tensor) -> None:
        self.register_buffer(name, value, persistent=False)
        self.register_buffer(name + "_f32", value.float(), persistent=False)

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

    def _edges(self, lower: Tensor, upper: Tensor) -> Tensor:
        return lower + (upper - lower) * self._constant("_unit_edges", lower.dtype)

    def _sigma(self, lower: Tensor, upper: Tensor) -> Tensor:
        return self.sigma_ratio * (upper - lower) / self.num_bins

    @property
    def v_min(self) -> Tensor:
        """Lower end of the support (in symlog space when ``symlog``)."""
        return self._bounds()[0].detach()

    @property
    def v_max(self) -> Tensor:
        """Upper end of the support (in symlog space when ``symlog``)."""
        return self._bounds()[1].detach()

    @property
    def edges(self) -> Tensor:
        """Bin edges, shape ``(num_bins + 1,)``."""
        lower, upper = self._bounds()
        return self._edges(lower, upper).detach()

    @property
    def centres(self) -> Tensor:
        """Bin centres, shape ``(num_bins,)``."""
        return F.bin_centres(self.edges)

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
        edges = self._edges(lower, upper)
        if self.encoding == "hl_gauss":
            return F.hl_gauss_probs(y, edges, self._sigma(lower, upper))
        return F.two_hot_probs(y, F.bin_centres(edges))

    def _projection_error(self, target: Tensor, lower: Tensor, upper: Tensor) -> Tensor:
        probs = self._probs(self._to_space(target), lower, upper)
        represented = (probs * F.bin_centres(self._edges(lower, upper))).sum(-1)
        return self._from_space(represented) - target

    def encode(self, target: Tensor) -> Tensor:
        """Target probabilities, shape ``target.shape + (num_bins,)``."""
        lower, upper = self._bounds()
        return self._probs(self._to_space(target), lower.detach(), upper.detach())

    def decode(self, logits: Tensor) -> Tensor:
        """Expected value of ``softmax(logits)`` over the centres, shape ``logits.shape[:-1]``."""
        if logits.shape[-1] != self.num_bins:
            raise ValueError(
                f"the critic outputs {logits.shape[-1]} logits per value but the support has "
                f"num_bins={self.num_bins}: make the critic's last layer output num_bins features"
            )
        return self._from_space(F.expected_value(logits, self.centres.to(logits.dtype)))

    def projection_error(self, target: Tensor) -> Tensor:
        """``E_p[z] - y`` for each target: the error the encoding itself makes."""
        lower, upper = self._bounds()
        return self._projection_error(target, lower.detach(), upper.detach())

    def truncated_mass(self, target: Tensor) -> Tensor:
        """``1 - Z``: the part of each target's Gaussian outside the support.

        For the two-hot encoding, which has no Gaussian, it is 1 for targets outside the
        centres' range (they are clipped) and 0 inside.
        """
        lower, upper = self._bounds()
        return self._truncated_mass(self._to_space(target), lower.detach(), upper.detach())

    def _truncated_mass(self, y: Tensor, lower: Tensor, upper: Tensor) -> Tensor:
        edges = self._edges(lower, upper)
        if self.encoding == "hl_gauss":
            return F.truncated_mass(y, edges, self._sigma(lower, upper))
        centres = F.bin_centres(edges)
        return ((y < centres[0]) | (y > centres[-1])).to(y.dtype)

    def out_of_range(self, target: Tensor) -> Tensor:
        """Boolean mask of the targets outside ``[v_min, v_max]``."""
        y = self._to_space(target)
        lower, upper = self._bounds()
        return (y < lower) | (y > upper)

    def diagnostics(self, target: Tensor, probs: Tensor | None = None) -> dict[str, Tensor]:
        """Detached per-target diagnostics: ``v_min``, ``v_max`` (scalars), and the absolute
        ``projection_error``, the ``truncated_mass`` and the ``out_of_range`` indicator of each
        target. ``probs``, if given, must be ``encode(target)`` (it saves encoding twice)."""
        with torch.no_grad():
            target = target.detach()
            lower, upper = (b.detach() for b in self._bounds())
            if probs is None:
                error = self._projection_error(target, lower, upper)
            else:
                centres = F.bin_centres(self._edges(lower, upper)).to(probs.dtype)
                error = self._from_space((probs.detach() * centres).sum(-1)) - target
            y = self._to_space(target)
            return {
                "v_min": lower,
                "v_max": upper,
                "projection_error": error.abs(),
                "truncated_mass": self._truncated_mass(y, lower, upper),
                "out_of_range": ((y < lower) | (y > upper)).to(target.dtype),
            }

    # -- adaptation ------------------------------------------------------------------------------
    def update(self, target: Tensor, reward: Tensor | None = None) -> None:
        """Adapt the interval to a batch of Bellman targets (and the rewards behind them).

        Called once per critic update, before the targets are encoded. A batch containing a
        non-finite value is skipped and counted in ``num_skipped_updates``. No-op in eval mode.
        """
        if not self.training:
            return
        with torch.no_grad():
            target = target.detach()
            finite = torch.isfinite(target).all()
            if reward is not None:
                reward = reward.detach()
                finite = finite & torch.isfinite(reward).all()
                reward = torch.nan_to_num(reward, nan=0.0, posinf=0.0, neginf=0.0)
            target = torch.nan_to_num(target, nan=0.0, posinf=0.0, neginf=0.0)
            self.num_skipped_updates.add_((~finite).long())
        self._update(self._to_space(target), reward, finite)

    def _update(self, target: Tensor, reward: Tensor | None, accept: Tensor) -> None:
        """Strategy-specific update; ``target`` is finite and in the support's space, and every
        state change must be masked by the boolean scalar ``accept``."""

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

    def _bounds(self) -> tuple[Tensor, Tensor]:
        return self.lower, self.upper

    @torch.no_grad()
    def _set_interval(self, lower: Tensor, upper: Tensor, accept: Tensor) -> None:
        # keep v_min < v_max whatever the heuristic produced
        middle = 0.5 * (lower + upper)
        half = (0.5 * (upper - lower)).clamp_min(_MIN_HALF_WIDTH)
        self.lower.copy_(torch.where(accept, middle - half, self.lower))
        self.upper.copy_(torch.where(accept, middle + half, self.upper))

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


class AdaptiveSupport(IntervalSupport):
    """AHL-Gaussian: an interval learned by minimising the projection error of the targets.

    The support is ``[c - xi, c + xi]``, stored as the ``lower`` and ``upper`` buffers like every
    other interval (so decoding costs the same as on a fixed support). The half-width ``xi``
    (``log_half_width = log xi`` is the parameter the update descends, positive by
    construction) starts confined and takes one gradient step per critic update on the mean
    squared projection error of the batch's Bellman targets, ``mean_j eps(y_j)^2`` with
    ``eps(y) = E_{p(y)}[z] - y`` ("Adaptive HL-Gaussian", ICLR 2025 submission, section 4).
    Targets outside the support have a large ``eps`` whose gradient widens the interval; once
    they are covered ``eps`` is exponentially small and the interval stops moving.

    Choices the paper leaves open, made here (all configurable):

    - parameterisation: ``log xi``, so steps are relative (the same step size works for values
      of size 10 and of size 10,000);
    - objective scale: ``eps`` is measured in bin widths (``eps / w`` with ``w`` held constant
      in the gradient), which only rescales the gradient by a positive factor;
    - optimiser: plain gradient descent with the gradient clipped to ``[-max_grad, max_grad]``:
      while targets are far outside, the interval grows by a factor ``exp(lr)`` per update; as
      they come inside, the steps shrink with the error, so there is no overshoot and no
      optimiser state;
    - far-away targets: the encoding keeps its gradient alive where ``Z`` underflows (see
      :func:`torchrl_ahl.functional.hl_gauss_probs`);
    - which targets drive the interval: ``targets="all"`` is the paper's objective, the mean
      squared projection error of every target. The default ``targets="outside"`` keeps the
      same objective but counts only the targets beyond the outer bin centres ``c_1`` and
      ``c_m`` (the others add 0).
      The reason is a runaway of the full objective under bootstrapping: a critic whose mass
      sits in an edge bin bootstraps targets ``r + gamma * c_m`` within about one sigma of that
      edge, and, since widening the support widens the decoded values with it, their
      truncation error keeps pushing the interval outwards at the full step size (seen: SAC on
      Pendulum, values within [-1600, 0], interval grown to +-10^4 in 1,500 updates). With
      ``"outside"`` the interval grows only while targets fall beyond the outer centres: a
      critic saturated in the top bin bootstraps ``r + gamma * c_m > c_m`` exactly while
      ``c_m < r / (1 - gamma)``, so the interval still grows to the values' true range, and
      stops there;
    - centre: ``c`` is fixed at the initial midpoint, or with ``track_centre=True`` follows an
      exponential moving average of the batch mean of the targets (the paper's ``v_mean``,
      the mean of the current value estimates).

    Args:
        v_min, v_max: initial interval (default ``[-1, 1]``: started confined).
        num_bins: number of bins, >= 2.
        sigma_ratio: ``sigma / bin_width``, > 0 (default 0.75).
        lr: step size of ``log xi`` (> 0, default 0.01).
        max_grad: gradient clip (> 0, default 1.0).
        targets: ``"outside"`` (default) or ``"all"``: the targets whose projection error moves
            the interval (see above).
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
        targets: Literal["outside", "all"] = "outside",
        track_centre: bool = False,
        centre_momentum: float = 0.01,
        encoding: Encoding = "hl_gauss",
        symlog: bool = False,
    ) -> None:
        super().__init__(v_min, v_max, num_bins, sigma_ratio, encoding=encoding, symlog=symlog)
        if targets not in ("outside", "all"):
            raise ValueError(f"targets must be one of ('outside', 'all'), got {targets!r}")
        self.targets = targets
        self.lr = _check_positive("lr", lr)
        self.max_grad = _check_positive("max_grad", max_grad)
        self.track_centre = bool(track_centre)
        self.centre_momentum = _check_unit_interval(
            "centre_momentum", centre_momentum, low_open=True, high_open=False
        )
        # constants of the closed-form gradient, in half-widths from the centre
        u = 2.0 * self._unit_edges - 1.0
        v = F.bin_centres(u)
        k = num_bins / (2.0 * math.sqrt(2.0) * self.sigma_ratio)
        d_v = torch.zeros(num_bins + 1, dtype=torch.float64)  # sum_i v_i dg_i = sum_j g_j d_v[j]
        d_v[1:] += v
        d_v[:-1] -= v
        d_total = torch.zeros(num_bins + 1, dtype=torch.float64)
        d_total[0], d_total[-1] = -1.0, 1.0
        self._register_constant("_unit_centres", v)
        self._register_constant("_scaled_edges", k * u)
        self._register_constant("_value_and_total", torch.stack([v, torch.ones_like(v)], -1))
        self._register_constant("_d_value_and_total", torch.stack([d_v, d_total], -1))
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
        return 0.5 * (self.lower + self.upper)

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
        only the targets outside the support contribute), as a function of ``log_half_width``
        (default: the current one). The objective :meth:`update` descends."""
        if log_half_width is None:
            log_half_width = self.log_half_width
        lower, upper = self._bounds_of(log_half_width)
        width = ((upper - lower) / self.num_bins).detach()
        probs = self._probs(target, lower, upper)
        eps = (probs * F.bin_centres(self._edges(lower, upper))).sum(-1) - target
        if self.targets == "outside":
            centres = F.bin_centres(self._edges(lower, upper)).detach()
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
        """
        m = self.num_bins
        n = target.numel()
        t = ((target - self.centre) / self.half_width).reshape(-1)
        outer = 1.0 - 1.0 / m  # the outer centres, in half-widths
        outside = None
        if self.targets == "outside":
            outside = t.abs() > outer
            if t.device.type == "cpu" and not torch.compiler.is_compiling():
                t, outside = t[outside], None
        if self.encoding == "hl_gauss":
            k = m / (2.0 * math.sqrt(2.0) * self.sigma_ratio)
            t_max = 1.0 + 2.0 * F._FAR_SIGMAS * self.sigma_ratio / m
            z = self._constant("_scaled_edges", t.dtype) - (k * t.clamp(-t_max, t_max)).unsqueeze(
                -1
            )
            z = z.clamp(-F._Z_MAX, F._Z_MAX)
            # [sum_i M_i v_i, Z] and [sum_i v_i (g_i - g_{i-1}), g_m - g_0] as two matmuls
            mass_v, total = (
                F.gaussian_bin_mass(z) @ self._constant("_value_and_total", t.dtype)
            ).unbind(-1)
            value = mass_v / total
            g = torch.exp(-z * z)
            d_mass_v, d_total = (g @ self._constant("_d_value_and_total", t.dtype)).unbind(-1)
            d_value = (-2.0 * k / math.sqrt(math.pi)) * (d_mass_v - value * d_total) / total
            d_value = torch.where(t.abs() < t_max, d_value, torch.zeros_like(d_value))
        else:
            value = t.clamp(-outer, outer)
            d_value = (t.abs() < outer).to(t.dtype)
        # eps / w = (G - t) m / 2 and (d eps / d log xi) / w = (G - t G') m / 2
        per_target = (value - t) * (value - t * d_value)
        if outside is not None:
            per_target = torch.where(outside, per_target, torch.zeros_like(per_target))
        return (0.5 * m * m / max(n, 1)) * per_target.sum()

    def _update(self, target: Tensor, reward: Tensor | None, accept: Tensor) -> None:
        with torch.no_grad():
            if (
                self.targets == "outside"
                and not self.track_centre
                and target.device.type == "cpu"
                and not torch.compiler.is_compiling()
            ):
                # eager CPU shortcut (a host sync is free there): with no target beyond the
                # outer centres the gradient is exactly 0 and the interval stays where it is
                outer = (1.0 - 1.0 / self.num_bins) * self.half_width
                if not bool(((target - self.centre).abs() > outer).any()):
                    self.num_updates.add_(accept.long())
                    return
            grad = self.support_loss_grad(target)
            step = self.lr * grad.clamp(-self.max_grad, self.max_grad)
            accept = accept & torch.isfinite(step)
            # a step of log xi is a relative step of xi
            half = self.half_width * torch.exp(-step)
            centre = self.centre
            if self.track_centre:
                centre = torch.lerp(centre, target.mean(), self.centre_momentum)
            self._set_interval(centre - half, centre + half, accept)
            self.num_updates.add_(accept.long())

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

    def _update(self, target: Tensor, reward: Tensor | None, accept: Tensor) -> None:
        half = self.eta * target.abs().max()
        self._set_interval(-half, half, accept)


def _check_gamma(gamma: float) -> float:
    return _check_unit_interval("gamma", gamma, low_open=False, high_open=True)


class _RewardSupport(IntervalSupport):
    """A heuristic support computed from the rewards seen so far and the discount."""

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

    def _rewards(self, reward: Tensor | None) -> Tensor:
        if reward is None:
            raise ValueError(f"{type(self).__name__}.update needs the rewards (reward=None given)")
        return reward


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

    def __init__(self, *args, **kwargs) -> None:
        super().__init__(*args, **kwargs)
        self.register_buffer("reward_min", torch.zeros(()))
        self.register_buffer("reward_max", torch.zeros(()))

    def _update(self, target: Tensor, reward: Tensor | None, accept: Tensor) -> None:
        reward = self._rewards(reward)
        with torch.no_grad():
            low = torch.minimum(self.reward_min, reward.min())
            high = torch.maximum(self.reward_max, reward.max())
            self.reward_min.copy_(torch.where(accept, low, self.reward_min))
            self.reward_max.copy_(torch.where(accept, high, self.reward_max))
            seen = accept & (self.reward_max > self.reward_min)
            self._set_interval(
                self._to_space(self.reward_min / (1 - self.gamma)),
                self._to_space(self.reward_max / (1 - self.gamma)),
                seen,
            )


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

    def __init__(self, *args, **kwargs) -> None:
        super().__init__(*args, **kwargs)
        self.register_buffer("reward_scale", torch.zeros(()))

    def _update(self, target: Tensor, reward: Tensor | None, accept: Tensor) -> None:
        reward = self._rewards(reward)
        with torch.no_grad():
            scale = torch.maximum(self.reward_scale, reward.abs().max())
            self.reward_scale.copy_(torch.where(accept, scale, self.reward_scale))
            half = self._to_space(self.reward_scale / (1 - self.gamma))
            self._set_interval(-half, half, accept & (self.reward_scale > 0))


class RunningStatsSupport(IntervalSupport):
    """Support ``mean +- k * std`` of the Bellman targets, tracked by moving averages.

    The first and second moments of the targets are exponential moving averages of the batch
    moments (the first batch initialises them). A simple non-learning baseline for the
    adaptive support.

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
        self.momentum = _check_unit_interval("momentum", momentum, low_open=True, high_open=False)
        self.register_buffer("target_mean", torch.zeros(()))
        self.register_buffer("target_sq_mean", torch.zeros(()))
        self.register_buffer("initialised", torch.zeros((), dtype=torch.bool))

    def _update(self, target: Tensor, reward: Tensor | None, accept: Tensor) -> None:
        with torch.no_grad():
            weight = torch.where(self.initialised, self.momentum, 1.0).to(target.dtype)
            mean = torch.lerp(self.target_mean, target.mean(), weight)
            sq_mean = torch.lerp(self.target_sq_mean, target.pow(2).mean(), weight)
            self.target_mean.copy_(torch.where(accept, mean, self.target_mean))
            self.target_sq_mean.copy_(torch.where(accept, sq_mean, self.target_sq_mean))
            self.initialised.logical_or_(accept)
            std = (self.target_sq_mean - self.target_mean.pow(2)).clamp_min(0.0).sqrt()
            self._set_interval(
                self.target_mean - self.k * std, self.target_mean + self.k * std, accept
            )
