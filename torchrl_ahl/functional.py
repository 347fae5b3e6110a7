"""Histogram math for categorical value functions: pure functions on tensors.

Everything here is stateless, batched over any leading dimensions, differentiable with respect
to the support (``edges``, ``centres``, ``sigma``), free of host syncs and of Python branches on
tensor values, so it runs under ``torch.compile(fullgraph=True)`` and on any device.

Conventions (Imani & White 2018, "Improving Regression Performance with Distributional Losses";
Farebrother et al. 2024, "Stop Regressing: Training Value Functions via Classification for
Scalable Deep RL"):

- ``edges`` ``l_0 < ... < l_m`` have shape ``(..., m + 1)``; ``centres``
  ``c_i = (l_{i-1} + l_i) / 2`` have shape ``(..., m)``. Leading dimensions broadcast against the
  target's.
- a scalar target ``y`` of shape ``S`` is encoded to probabilities of shape ``S + (m,)``.
"""

from __future__ import annotations

import math
import operator

import torch
from torch import Tensor

__all__ = [
    "bin_centres",
    "gaussian_bin_mass",
    "hl_gauss_probs",
    "hl_gauss_probs_uniform",
    "standard_grid",
    "two_hot_probs",
    "expected_value",
    "projection_error",
    "truncated_mass",
    "outside_mass",
    "symlog",
    "symexp",
]

# A target further than this many sigmas outside the support is encoded as if it were exactly
# this far out. There the edge bin already holds all but about
# exp(-8 / sigma_ratio - 1 / (2 sigma_ratio^2)) of the mass (the exact formula's limit is all of
# it: 8e-6 short at the default ratio 0.75).
_FAR_SIGMAS = 8.0
_SQRT2 = math.sqrt(2.0)
# Standardised edges z = (l - y) / (sqrt(2) sigma) are clipped to +-_Z_MAX = 11.66: 8.5 sigmas
# beyond the nearest edge of a target at most 8 sigmas out (z = 5.66 there). The histogram is
# normalised by Z, itself a tail when the target lies outside (erfc(5.66) / 2 = 1e-15), so what
# matters is a bin's mass relative to that edge's tail: beyond the clip it is below
# erfc(11.66) / erfc(5.66) = 1e-46, under float64 rounding. (A clip at 8.5 sigmas from the
# target, as before, dropped up to 1.5% of the normalised mass of a target 8 sigmas out at
# sigma_ratio 2.) In float32 the tails of the farthest edges underflow to 0 through at most one
# subnormal per row, which the recipes flush.
_Z_MAX = 6.0 + _FAR_SIGMAS / _SQRT2
# In float32 the clip is tighter, at 9: there exp(-z^2) (6.6e-36) and erfc(z) (4.1e-37) are still
# normal floats, while beyond 9.35 and 9.19 they underflow (below 1.2e-38), and PyTorch's CPU
# kernels of both take a path 5 to 15 times slower for every such element (most edges of an
# inside target with 51 bins: an encoding's erfc cost 97 us instead of 20 on 256 targets). The
# result is unchanged to float32 rounding: the clip moves a bin's mass relative to the smallest
# normaliser (erfc(5.66), a target 8 sigmas out) by at most erfc(9) / erfc(5.66) = 3e-22, and
# erfc(11.66) rounds to 0 in float32 anyway.
_Z_MAX_F32 = 9.0


def _z_max(dtype: torch.dtype) -> float:
    """Where standardised edges of a ``dtype`` computation are clipped (see ``_Z_MAX_F32``)."""
    return _Z_MAX if dtype == torch.float64 else _Z_MAX_F32


def bin_centres(edges: Tensor) -> Tensor:
    """Centres ``(l_{i-1} + l_i) / 2`` of the bins delimited by ``edges`` (``(..., m + 1)``)."""
    return 0.5 * (edges[..., 1:] + edges[..., :-1])


def _promoted(*tensors: Tensor) -> torch.dtype:
    dtype = tensors[0].dtype
    for t in tensors[1:]:
        if t.dtype != dtype:  # torch.promote_types is an operator call: only where needed
            dtype = torch.promote_types(dtype, t.dtype)
    return dtype


def _compute_dtype(*tensors: Tensor) -> torch.dtype:
    # half precision has too little range for the Gaussian tails
    dtype = _promoted(*tensors)
    if dtype in (torch.float32, torch.float64):  # the hot path's, without an operator call
        return dtype
    return torch.promote_types(dtype, torch.float32)


def _out_dtype(*tensors: Tensor) -> torch.dtype:
    """The promoted dtype of ``tensors``, or the default float dtype if that is not a float
    (integer targets and edges give probabilities, not integers)."""
    dtype = _promoted(*tensors)
    return dtype if dtype.is_floating_point else torch.get_default_dtype()


def _same_dtype(a: Tensor, b: Tensor) -> tuple[Tensor, Tensor]:
    """``a`` and ``b`` in their promoted dtype (a matrix product does not promote; the
    elementwise ops it replaces do). No op when they already agree: the hot path's case."""
    if a.dtype == b.dtype:
        return a, b
    dtype = torch.promote_types(a.dtype, b.dtype)
    return a.to(dtype), b.to(dtype)


def _check_positive(name: str, value: object) -> None:
    """A Python number (not a tensor: that would sync with the device) must be finite and > 0."""
    if isinstance(value, (int, float)) and not 0.0 < float(value) < math.inf:
        raise ValueError(f"{name} must be a finite number > 0, got {value}")


def _as_last_dim(x: Tensor | float, like: Tensor) -> Tensor:
    x = torch.as_tensor(x, dtype=like.dtype, device=like.device)
    return x.unsqueeze(-1) if x.ndim > 0 else x


def hl_gauss_probs(target: Tensor, edges: Tensor, sigma: Tensor | float) -> Tensor:
    """HL-Gauss target probabilities of ``target`` on the bins delimited by ``edges``.

    ``p_i = [Phi((l_i - y) / sigma) - Phi((l_{i-1} - y) / sigma)] / Z`` with
    ``Z = Phi((l_m - y) / sigma) - Phi((l_0 - y) / sigma)``: the mass of ``N(y, sigma^2)`` in each
    bin, renormalised over the support (Imani & White 2018, eq. 4; Farebrother et al. 2024,
    section 3.1).

    Each bin's mass is the difference of two Gaussian tails taken on the bin's own side of the
    mean (``erfc`` of the standardised edges, never ``1 - erf``), so masses keep their relative
    precision far into the tails and the result sums to one. A target more than 8 sigmas
    outside the support is encoded as if it were 8 sigmas out, where ``Z`` is still
    representable: the result is finite for every finite target, and the projection error
    (computed against the true target) keeps a gradient that points towards the target.

    Args:
        target: scalar targets, any shape ``S``.
        edges: bin edges, shape ``(..., m + 1)``, increasing, broadcastable against ``S``.
        sigma: Gaussian standard deviation, a float or a tensor broadcastable to ``S``.

    Returns:
        probabilities of shape ``broadcast(S, edges.shape[:-1]) + (m,)``, in the promoted dtype
        of ``target`` and ``edges`` (at least float32 internally).
    """
    _check_positive("sigma", sigma)
    out_dtype = _out_dtype(target, edges)
    dtype = _compute_dtype(target, edges)
    y = target.to(dtype).unsqueeze(-1)
    edges = edges.to(dtype)
    sigma = _as_last_dim(sigma, edges)
    far = _FAR_SIGMAS * sigma
    y = torch.minimum(torch.maximum(y, edges[..., :1] - far), edges[..., -1:] + far)
    z = (edges - y) / (_SQRT2 * sigma)
    # with bins a few ulps wide (float32 at large values) rounding can leave the clipped target
    # beyond the clip of every edge (``_z_max``), where all masses round to 0 and 0 / 0 follows:
    # shift z so that the nearest edge is at most _FAR_SIGMAS away, as the clip intends (a no-op
    # for every target the clip leaves exact)
    z_far = _FAR_SIGMAS / _SQRT2
    z = z - (z[..., :1] - z_far).clamp_min(0.0) + (-z_far - z[..., -1:]).clamp_min(0.0)
    mass = gaussian_bin_mass(z)
    return (mass / mass.sum(-1, keepdim=True)).to(out_dtype)


def gaussian_bin_mass(z: Tensor) -> Tensor:
    """Twice the Gaussian mass in each bin, from edges ``z = (l - y) / (sqrt(2) sigma)``.

    ``z`` has shape ``(..., m + 1)``; the result ``(..., m)``. Each bin's mass is the difference
    of two Gaussian tails taken on the bin's own side of the mean (``erfc`` of ``|z|``, never
    ``1 - erf``), so it keeps its relative precision far into the tails. Edges further than
    11.66 from the mean (16.5 sigmas) are clipped there: 8.5 sigmas beyond the nearest edge of
    a target at most 8 sigmas outside, where a bin's mass relative to that edge's tail (the
    normaliser ``Z`` of such a target) is below 1e-46. In float32 the clip is at 9 (12.7
    sigmas), where that relative mass is below 3e-22 and the tails are still normal floats
    (underflowing ones make the CPU's ``erfc`` several times slower).
    """
    zmax = _z_max(z.dtype)
    return _bin_mass_of_clamped(z.clamp(-zmax, zmax))


def _bin_mass_of_clamped(z: Tensor) -> Tensor:
    """:func:`gaussian_bin_mass` of edges already clamped to ``+-_z_max(z.dtype)``."""
    # ``side`` is +1 on edges at or above the mean, -1 below; a constant, so that
    # erfc(side * z) = erfc(|z|) has the derivative of the tail on the edge's side, right at
    # z == 0 too (a target on an edge). With it twice the CDF at each edge is
    # 2 Phi(z_j) = (1 + side_j) - side_j * erfc(side_j * z_j), and a bin's mass the difference
    # of two of them: on a bin with both edges on one side of the mean the sides cancel exactly
    # and the mass is the difference of the two tails; on the bin that straddles the mean it is
    # 2 minus both tails. No ``torch.where`` or comparisons (on the CPU 5 to 25 times an
    # arithmetic op on tensors this size), and as few ops as the formula allows: on small
    # batches each op's fixed cost, not its arithmetic, is what an update pays.
    side = torch.copysign(torch.ones((), dtype=z.dtype, device=z.device), z)
    if side.requires_grad:  # only where z carries a graph (support_loss's autograd)
        side = side.detach()
    signed_tail = side * torch.erfc(side * z)
    # diff(side) - diff(tail): the sides' jump (0 or 2) and the tails' difference, bitwise the
    # same as slicing both by hand (the same 7 ATen ops, 3 Python calls instead of 7)
    return torch.diff(side, dim=-1) - torch.diff(signed_tail, dim=-1)


def hl_gauss_probs_uniform(
    target: Tensor,
    v_min: Tensor | float,
    v_max: Tensor | float,
    num_bins: int,
    sigma_ratio: float = 0.75,
) -> Tensor:
    """:func:`hl_gauss_probs` on ``num_bins`` equal bins of ``[v_min, v_max]`` with
    ``sigma = sigma_ratio * (v_max - v_min) / num_bins``, computed in standardised coordinates.

    On equal bins the standardised edges are ``z_j = z_c + (j - m / 2) / (sqrt(2) sigma_ratio)``
    with ``z_c = (c - y) / (sqrt(2) sigma)`` and ``c`` the interval's midpoint: one scalar per
    target plus a constant grid. The clip of far targets (8 sigmas outside the support, as in
    :func:`hl_gauss_probs`) becomes a clamp of ``z_c``, exact whatever the rounding of the
    target; measured from the midpoint, rounding does not grow with the interval's distance
    from 0 (as it does for edges measured from 0). The encoding takes about
    half the tensor operations of the general one (on small batches each operation's fixed
    cost, not its arithmetic, is what an update pays). The same probabilities to float rounding
    (``tests/test_functional.py`` checks them against :func:`hl_gauss_probs` and against the
    normal CDF in float64), differentiable with respect to ``v_min`` and ``v_max``.

    Args:
        target: scalar targets, any shape ``S``.
        v_min, v_max: the interval, floats or tensors broadcastable to ``S``, ``v_min < v_max``.
        num_bins: number of bins ``m``, at least 1.
        sigma_ratio: ``sigma / bin_width``, > 0.

    Returns:
        probabilities of shape ``broadcast(S, v_min.shape) + (m,)``, in the promoted dtype of
        ``target`` and the interval (at least float32 internally).
    """
    if isinstance(v_min, (int, float)) and isinstance(v_max, (int, float)) and not v_min < v_max:
        raise ValueError(f"v_min={v_min} must be below v_max={v_max}")
    # Python numbers are made in the dtype of the tensors given (the target, a tensor end), at
    # least the default float: a float64 target on float ends is computed in float64
    given = [t.dtype for t in (target, v_min, v_max) if isinstance(t, Tensor)]
    dtype = torch.get_default_dtype()
    for d in given:
        dtype = torch.promote_types(dtype, d) if d.is_floating_point else dtype
    lower = torch.as_tensor(
        v_min, dtype=None if isinstance(v_min, Tensor) else dtype, device=target.device
    )
    upper = torch.as_tensor(
        v_max, dtype=None if isinstance(v_max, Tensor) else dtype, device=target.device
    )
    if not lower.is_floating_point():
        lower = lower.to(dtype)
    lower = lower.to(torch.promote_types(lower.dtype, upper.dtype))
    grid = standard_grid(num_bins, sigma_ratio, _compute_dtype(target, lower), target.device)
    return _uniform_probs(target, lower, upper.to(lower.dtype), grid, sigma_ratio)


def standard_grid(
    num_bins: int, sigma_ratio: float, dtype: torch.dtype = torch.float64, device=None
) -> Tensor:
    """The standardised edges ``(j - m / 2) / (sqrt(2) sigma_ratio)``, ``j = 0 .. m``, of ``m``
    equal bins relative to their midpoint (see :func:`hl_gauss_probs_uniform`)."""
    if isinstance(num_bins, bool) or not isinstance(num_bins, int) or num_bins < 1:
        raise ValueError(f"num_bins must be an integer >= 1, got {num_bins}")
    _check_positive("sigma_ratio", sigma_ratio)
    grid = (torch.arange(num_bins + 1, dtype=torch.float64) - num_bins / 2) / (_SQRT2 * sigma_ratio)
    return grid.to(dtype=dtype, device=device)


def _uniform_probs(
    target: Tensor, lower: Tensor, upper: Tensor, grid: Tensor, sigma_ratio: float
) -> Tensor:
    """:func:`hl_gauss_probs_uniform` with its grid (:func:`standard_grid`) given, in the compute
    dtype: a support keeps the grid as a constant."""
    out_dtype = _out_dtype(target, lower)
    dtype = _compute_dtype(target, lower)
    y, lower, upper = target.to(dtype), lower.to(dtype), upper.to(dtype)
    span = (grid.shape[-1] - 1) / (_SQRT2 * sigma_ratio)  # z_m - z_0
    reach = _FAR_SIGMAS / _SQRT2 + 0.5 * span  # the nearest edge at most 8 sigmas away
    zc = ((torch.lerp(lower, upper, 0.5) - y) * (span / (upper - lower))).clamp(-reach, reach)
    mass = gaussian_bin_mass(zc.unsqueeze(-1) + grid.to(dtype))
    return (mass / mass.sum(-1, keepdim=True)).to(out_dtype)


def two_hot_probs(target: Tensor, centres: Tensor) -> Tensor:
    """Two-hot encoding: all mass on the two centres around ``target``, linearly interpolated.

    For ``c_k <= y <= c_{k+1}``: ``p_k = (c_{k+1} - y) / (c_{k+1} - c_k)``, ``p_{k+1} = 1 - p_k``
    (Schrittwieser et al. 2020, MuZero, appendix F; Hafner et al. 2023, DreamerV3). Targets
    outside ``[c_1, c_m]`` are clipped to the nearest end. Centres may be unevenly spaced.

    Args:
        target: scalar targets, any shape ``S``.
        centres: increasing bin centres, shape ``(..., m)``, broadcastable against ``S``.

    Returns:
        probabilities of shape ``broadcast(S, centres.shape[:-1]) + (m,)``.
    """
    y = target.unsqueeze(-1)
    y = torch.minimum(torch.maximum(y, centres[..., :1]), centres[..., -1:])
    # position of y inside each interval [c_i, c_{i+1}]: 0 at c_i, 1 at c_{i+1}
    rise = (y - centres[..., :-1]) / (centres[..., 1:] - centres[..., :-1])
    one = torch.ones_like(rise[..., :1])
    # bin i's weight is a hat: rising on [c_{i-1}, c_i], falling on [c_i, c_{i+1}]
    up = torch.cat([one, rise], dim=-1)
    down = torch.cat([1.0 - rise, one], dim=-1)
    return torch.minimum(up, down).clamp(0.0, 1.0)


def expected_value(logits: Tensor, centres: Tensor) -> Tensor:
    """Value a categorical critic represents: ``sum_i softmax(logits)_i * c_i``.

    Args:
        logits: shape ``(..., m)``.
        centres: shape ``(..., m)``, broadcastable against ``logits``.
    """
    probs = torch.softmax(logits, dim=-1)
    if centres.ndim == 1:  # one support for all: a matrix-vector product, cheaper both ways
        probs, centres = _same_dtype(probs, centres)
        return probs @ centres
    return (probs * centres).sum(-1)


def projection_error(probs: Tensor, centres: Tensor, target: Tensor) -> Tensor:
    """Projection error ``E_p[z] - y = sum_i p_i c_i - y`` of an encoded target.

    How far the value that the histogram ``probs`` represents is from the target it encodes
    (AHL-Gaussian paper, section 3: the TD error of the decoded critic is bounded by the
    cross-entropy plus ``E[eps^2]``).
    """
    if centres.ndim == 1:  # a matrix-vector product, as in expected_value
        represented = operator.matmul(*_same_dtype(probs, centres))
    else:
        represented = (probs * centres).sum(-1)
    return represented - target


def truncated_mass(target: Tensor, edges: Tensor, sigma: Tensor | float) -> Tensor:
    """Mass ``1 - Z`` of ``N(target, sigma^2)`` that falls outside ``[l_0, l_m]``.

    Computed as ``Phi((l_0 - y) / sigma) + Phi((y - l_m) / sigma)``, which is exact both inside
    the support (two small tails) and far outside it (one tail close to 1).
    """
    _check_positive("sigma", sigma)
    sigma = torch.as_tensor(sigma, dtype=_compute_dtype(target, edges), device=edges.device)
    return outside_mass(target, edges[..., 0], edges[..., -1], 1.0 / (_SQRT2 * sigma))


def outside_mass(target: Tensor, lower: Tensor, upper: Tensor, scale: Tensor | float) -> Tensor:
    """:func:`truncated_mass` from the interval's ends and ``scale = 1 / (sqrt(2) sigma)``:
    ``(erfc((y - l_0) scale) + erfc((l_m - y) scale)) / 2``, i.e.
    ``Phi((l_0 - y) / sigma) + Phi((y - l_m) / sigma)`` (a support passes the scale of its
    equal bins without building the edges)."""
    out_dtype = _out_dtype(target, lower)
    dtype = _compute_dtype(target, lower)
    y, lower, upper = target.to(dtype), lower.to(dtype), upper.to(dtype)
    tails = torch.erfc((y - lower) * scale) + torch.erfc((upper - y) * scale)
    return (0.5 * tails).to(out_dtype)


def _side(x: Tensor) -> Tensor:
    """``+-1`` with the sign bit of ``x`` (``-1`` at ``-0.0``), a constant for autograd: with it
    ``side * f(side * x)`` is ``sign(x) f(|x|)`` with the one-sided derivative ``f'(|x|)`` at 0
    too (``sign`` and ``abs`` both have derivative 0 there)."""
    return torch.copysign(torch.ones((), dtype=x.dtype, device=x.device), x).detach()


def symlog(x: Tensor) -> Tensor:
    """``sign(x) * log(1 + |x|)`` (Hafner et al. 2023, DreamerV3), with its derivative
    ``1 / (1 + |x|)`` everywhere, at 0 too (where ``sign`` and ``abs`` would both give 0)."""
    side = _side(x)
    return side * torch.log1p(side * x)


def symexp(x: Tensor) -> Tensor:
    """Inverse of :func:`symlog`: ``sign(x) * (exp(|x|) - 1)``, with its derivative
    ``exp(|x|)`` everywhere, at 0 too (1: a critic decoding exactly 0 on a symmetric symlog
    support still passes gradients to its logits)."""
    side = _side(x)
    return side * torch.expm1(side * x)


def _finite(x: Tensor) -> Tensor:
    """``torch.isfinite(x)`` in 2 ops instead of 4: ``x - x`` is exactly 0 for every finite
    float and NaN for infinities and NaN."""
    return (x - x) == 0


def _all_finite(x: Tensor) -> Tensor:
    """``torch.isfinite(x).all()`` (a boolean scalar, no host sync) in 3 ops instead of 5: the
    sum of ``x - x`` is 0 exactly when no element is infinite or NaN."""
    return (x - x).sum() == 0
