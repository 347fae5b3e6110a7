"""Support strategies: behaviour, state, and argument checking."""

from __future__ import annotations

import contextlib
import math
from statistics import NormalDist

import pytest
import torch

from torchrl_ahl import (
    AdaptiveSupport,
    DySELSupport,
    FixedSupport,
    NormalisedRewardSupport,
    RewardRangeSupport,
    RunningStatsSupport,
    TargetScaledSupport,
    TwoSidedAdaptiveSupport,
)
from torchrl_ahl import functional as F
from torchrl_ahl.supports import quiet_reach

STRATEGIES = {
    "fixed": lambda: FixedSupport(-10.0, 10.0, 51),
    "adaptive": lambda: AdaptiveSupport(-1.0, 1.0, 51),
    "adaptive_centred": lambda: AdaptiveSupport(-1.0, 3.0, 51, track_centre=True),
    "adaptive_two_hot": lambda: AdaptiveSupport(-1.0, 1.0, 51, encoding="two_hot"),
    "target_scaled": lambda: TargetScaledSupport(-10.0, 10.0, 51, eta=1.1),
    "reward_range": lambda: RewardRangeSupport(-10.0, 10.0, 51, gamma=0.9),
    "reward_norm": lambda: NormalisedRewardSupport(-10.0, 10.0, 51, gamma=0.9),
    "running_stats": lambda: RunningStatsSupport(-10.0, 10.0, 51, k=3.0, momentum=0.1),
    "two_sided": lambda: TwoSidedAdaptiveSupport(-1.0, 1.0, 51, patience=2),
    "two_sided_first_batch": lambda: TwoSidedAdaptiveSupport(
        -1.0, 1.0, 51, patience=2, initial="first_batch"
    ),
    "dysel": lambda: DySELSupport(-1.0, 1.0, 51),
}


def _feed(support, n: int, seed: int = 0, scale: float = 50.0) -> None:
    gen = torch.Generator().manual_seed(seed)
    for _ in range(n):
        target = torch.randn(64, generator=gen) * scale + 5
        reward = torch.randn(64, generator=gen) * 2
        support.update(target, reward)


@pytest.mark.parametrize("targets", ["outside", "all"])
def test_adaptive_support_expands_to_cover_then_settles(targets):
    """Targets from U[-500, 300], support started at [-1, 1]: covered within 1000 updates
    (the interval grows by exp(lr) = 1% an update while targets lie far outside, so 690
    updates reach 1000), then stable, with either objective."""
    support = AdaptiveSupport(-1.0, 1.0, num_bins=51, lr=0.01, targets=targets)
    gen = torch.Generator().manual_seed(0)

    def batch(n=256):
        return torch.rand(n, generator=gen) * 800 - 500

    for _ in range(1000):
        support.update(batch())
    fresh = batch(100_000)
    covered = ((fresh >= support.v_min) & (fresh <= support.v_max)).float().mean()
    assert covered >= 0.99
    width = support.v_max - support.v_min
    widths = []
    for _ in range(1000):
        support.update(batch())
        widths.append((support.v_max - support.v_min).item())
    assert max(abs(w - width.item()) for w in widths) / width.item() < 0.05


@pytest.mark.parametrize("targets", ["outside", "all"])
def test_adaptive_support_does_not_grow_when_targets_are_covered(targets):
    support = AdaptiveSupport(-1000.0, 1000.0, num_bins=51, targets=targets)
    gen = torch.Generator().manual_seed(0)
    for _ in range(1000):
        support.update(torch.rand(256, generator=gen) * 10 - 5)
    assert support.half_width.item() <= 1000.0 * (1 + 1e-6)
    assert support.num_updates.item() == 1000


@pytest.mark.parametrize("targets", ["outside", "all"])
@pytest.mark.parametrize("encoding", ["hl_gauss", "two_hot"])
@pytest.mark.parametrize(
    "low,high", [(-500, 300), (-100, 100), (-1e6, 1e6), (299, 301), (-290, -280), (0, 0)]
)
def test_closed_form_gradient_matches_autograd(encoding, low, high, targets):
    support = AdaptiveSupport(
        -300.0, 300.0, 101, encoding=encoding, track_centre=True, targets=targets
    ).double()
    support.lower.add_(7.0)  # centre 7
    support.upper.add_(7.0)
    gen = torch.Generator().manual_seed(1)
    target = torch.rand(200, generator=gen, dtype=torch.float64) * (high - low) + low
    log_half_width = support.log_half_width.clone().requires_grad_(True)
    (expected,) = torch.autograd.grad(support.support_loss(target, log_half_width), log_half_width)
    got = support.support_loss_grad(target)
    assert got.item() == pytest.approx(expected.item(), rel=1e-6, abs=1e-12)


def test_outside_objective_ignores_targets_near_the_edge_inside():
    """The saturated-critic fixed point: targets gamma * c_m sit within a sigma of the edge.
    The paper's objective keeps widening the support for them; "outside" does not."""
    for targets, grows in (("all", True), ("outside", False)):
        support = AdaptiveSupport(-10.0, 10.0, 51, targets=targets)
        edge_target = torch.full((64,), 0.99 * support.centres[-1].item())
        for _ in range(100):
            support.update(edge_target)
        assert (support.half_width.item() > 10.5) == grows, targets


@pytest.mark.parametrize("encoding", ["hl_gauss", "two_hot"])
def test_cpu_shortcuts_match_the_dense_computation(encoding, monkeypatch):
    """On the eager CPU path only the targets outside are evaluated, and a batch with none
    outside leaves the interval as it is; the dense path (taken on GPUs and under
    torch.compile) must give the same gradient and the same intervals."""
    gen = torch.Generator().manual_seed(3)
    batches = [torch.randn(128, generator=gen) * scale for scale in (0.5, 40.0, 3.0, 0.1, 80.0)]
    batches += [torch.rand(128, generator=gen) - 0.5 for _ in range(5)]  # none outside

    def run(dense: bool) -> tuple[list[float], list[float]]:
        if dense:
            monkeypatch.setattr(torch.compiler, "is_compiling", lambda: True)
        support = AdaptiveSupport(-1.0, 1.0, 51, encoding=encoding, targets="outside").double()
        grads, uppers = [], []
        for y in batches:
            grads.append(support.support_loss_grad(y.double()).item())
            support.update(y.double())
            uppers.append(support.v_max.item())
        monkeypatch.undo()
        return grads, uppers

    (sparse_grads, sparse_uppers), (dense_grads, dense_uppers) = run(False), run(True)
    assert sparse_grads == pytest.approx(dense_grads, rel=1e-12, abs=1e-300)
    assert sparse_uppers == pytest.approx(dense_uppers, rel=1e-12)
    assert sparse_grads[-1] == 0.0 and min(sparse_grads) < 0.0 and sparse_uppers[-1] > 1.0


QUIET_CASES = [(11, 0.75), (21, 1.0), (51, 0.75), (51, 2.0), (101, 0.75), (201, 3.0)]


@pytest.mark.parametrize("lr", [0.01, 1.0])
@pytest.mark.parametrize("num_bins,sigma_ratio", QUIET_CASES)
def test_quiet_reach_bounds_the_exact_gradient_of_every_target_inside_it(
    num_bins, sigma_ratio, lr
):
    """quiet_reach's bound (Poisson summation and Gaussian tails) against the exact term each
    target adds to the closed-form gradient (float64; checked against autograd above), on a
    dense grid of targets inside the reach: none moves log xi by more than the bound, an eighth
    of float32's resolution over lr. Targets near an edge move it by far more."""
    step_bound = torch.finfo(torch.float32).eps / 8 / lr
    reach = quiet_reach(num_bins, sigma_ratio, step_bound)
    assert 0.3 < reach < 1.0  # a bound that allows something, inside the interval
    support = AdaptiveSupport(-1.0, 1.0, num_bins, sigma_ratio).double()
    inside = torch.linspace(-reach, reach, 1001, dtype=torch.float64)
    alone = torch.stack([support.support_loss_grad(y.reshape(1)) for y in inside])
    assert alone.abs().max().item() <= step_bound
    near_edge = support.support_loss_grad(torch.tensor([1.0 - 0.5 / num_bins], dtype=torch.float64))
    assert abs(near_edge.item()) > 1e3 * step_bound


def test_the_quiet_reach_needs_a_wide_enough_gaussian_and_never_applies_to_float64():
    # sigma_ratio 0.5: the histogram's own discretisation error moves the interval by more
    # than float32 resolves, wherever the targets are; float64 resolves every step
    assert quiet_reach(51, 0.5, torch.finfo(torch.float32).eps / 8 / 0.01) == -math.inf
    assert AdaptiveSupport(-1.0, 1.0, 51)._quiet_reach(torch.float64) == -math.inf
    for kwargs in ({"targets": "outside"}, {"encoding": "two_hot"}):  # exactly 0 inside
        assert AdaptiveSupport(-1.0, 1.0, 51, **kwargs)._quiet_reach(torch.float64) == 1 - 1 / 51


def test_a_batch_inside_the_quiet_reach_leaves_the_interval_exactly_where_it_was(monkeypatch):
    """On the eager CPU path a batch whose targets all lie within the quiet reach skips the
    step: the exact step (float64) is below the bound, and the interval stays bitwise where it
    was, where the dense update (GPUs, torch.compile), which computes the same negligible step,
    drifts by rounding as it re-centres an interval whose ends are not symmetric. A target
    beyond the reach takes the full step."""
    support = AdaptiveSupport(0.1, 0.7, 51)
    dense = AdaptiveSupport(0.1, 0.7, 51)
    reach = support._quiet_reach(torch.float32)
    assert 0.8 < reach < 1.0
    centre, half = 0.4, 0.3
    gen = torch.Generator().manual_seed(0)
    lower, upper = support.lower.clone(), support.upper.clone()
    for _ in range(300):
        y = centre + half * reach * 0.999 * (2 * torch.rand(256, generator=gen) - 1)
        exact = AdaptiveSupport(0.1, 0.7, 51).double().support_loss_grad(y.double())
        assert abs(support.lr * exact.item()) <= torch.finfo(torch.float32).eps / 8
        support.update(y)
        with monkeypatch.context() as m:
            m.setattr(torch.compiler, "is_compiling", lambda: True)
            dense.update(y)
    assert torch.equal(support.lower, lower) and torch.equal(support.upper, upper)
    assert support.num_updates.item() == dense.num_updates.item() == 300
    assert not (torch.equal(dense.lower, lower) and torch.equal(dense.upper, upper))
    torch.testing.assert_close(dense.lower, lower, rtol=1e-5, atol=0)  # a few ulps
    support.update(torch.empty(0))  # an empty batch: counted, nothing moves
    support.update(torch.tensor(centre))  # one 0-dim target
    assert torch.equal(support.lower, lower) and torch.equal(support.upper, upper)
    assert support.num_updates.item() == 302
    y[0] = centre + 1.2 * half  # outside: the interval grows
    support.update(y)
    assert support.upper.item() > upper.item() and support.num_updates.item() == 303


def test_an_interval_below_the_width_floor_is_widened_by_the_update_on_every_path(monkeypatch):
    """The quiet shortcut skips only a step that would leave the interval as it is: one
    narrower than the floor every update keeps (half-width 1e-3) is widened to it, on the eager
    CPU path as on the dense one, even for targets at its centre."""
    ends = []
    for dense in (False, True):
        support = AdaptiveSupport(-1e-4, 1e-4, 51)
        with monkeypatch.context() as m:
            if dense:
                m.setattr(torch.compiler, "is_compiling", lambda: True)
            support.update(torch.zeros(8))
        ends.append((support.lower.item(), support.upper.item()))
    assert ends[0] == ends[1] == pytest.approx((-1e-3, 1e-3))


def _ends_and_counts(support) -> tuple:
    """``(lower, upper, num_updates, num_skipped_updates)`` as Python numbers."""
    return (
        support.lower.item(),
        support.upper.item(),
        support.num_updates.item(),
        support.num_skipped_updates.item(),
    )


@contextlib.contextmanager
def _dense(monkeypatch):
    """A context in which the supports take their dense (GPU, ``torch.compile``) path."""
    with monkeypatch.context() as m:
        m.setattr(torch.compiler, "is_compiling", lambda: True)
        yield


@pytest.mark.parametrize(
    "kwargs",
    [
        {},
        {"targets": "outside"},
        {"track_centre": True, "centre_momentum": 0.3},
        {"encoding": "two_hot"},
        {"lr": 0.5},  # steps of up to exp(0.5): the clip, not the reach, decides
        {"symlog": True},  # set through _set_centred, which checks the ends decode
    ],
    ids=["all", "outside", "track_centre", "two_hot", "clipped", "symlog"],
)
@pytest.mark.parametrize("dtype", [torch.float32, torch.float64])
def test_the_eager_cpu_step_is_the_dense_step_in_float64_scalars(monkeypatch, kwargs, dtype):
    """AdaptiveSupport's eager CPU update computes the interval's scalars in Python floats
    (float64) and the dense path (GPUs, torch.compile) in tensors of the interval's dtype:
    started from the same interval, each update of a stream that grows, covers and then
    overshoots its targets gives the same interval to the rounding of the dtype (a relative
    2 eps: the dense path rounds the centre, the half-width, the step and each end), and the
    same counts, on skipped (covered) and full steps alike. (Rounding is relative to the
    larger end: ``c - xi`` near 0 carries the rounding of ``c`` and ``xi``.)"""
    host = AdaptiveSupport(-1.0, 1.0, 51, **kwargs).to(dtype)
    dense = AdaptiveSupport(-1.0, 1.0, 51, **kwargs).to(dtype)
    gen = torch.Generator().manual_seed(1)
    eps = torch.finfo(dtype).eps
    for i in range(120):
        # far outside (full steps), then well inside (on the CPU, skipped where provably quiet)
        scale, shift = (40.0, 3.0) if i < 60 else (0.3, 0.0)
        y = (torch.randn(256, generator=gen, dtype=torch.float64) * scale + shift).to(dtype)
        dense.load_state_dict(host.state_dict())
        host.update(y)
        with _dense(monkeypatch):
            dense.update(y)
        ends = [host.lower.item(), host.upper.item(), dense.lower.item(), dense.upper.item()]
        scale = max(map(abs, ends))  # an end near 0 inherits the rounding of the larger one
        assert abs(ends[0] - ends[2]) <= 2 * eps * scale, (i, ends)
        assert abs(ends[1] - ends[3]) <= 2 * eps * scale, (i, ends)
        assert host.num_updates.item() == dense.num_updates.item() == i + 1
        assert host.num_skipped_updates.item() == dense.num_skipped_updates.item() == 0
    assert host.half_width.item() > 1.5  # it did grow


PLACED = 1e37 * 51 / (51 - 2 * 0.75 * NormalDist().inv_cdf(0.99))  # margin 1.745 bins each side
SPREAD = PLACED / 1e37 * 0.05e38  # the same placement, of a spread of 1e37 about 1.85e38


def test_a_covered_batch_leaves_a_symlog_interval_bitwise_where_it_is():
    """The quiet shortcut holds for a symlog support too (its targets are compared in symlog
    space, where the interval lives): 200 covered batches move neither end."""
    support = AdaptiveSupport(-3.0, 7.1, 51, symlog=True, targets="outside")
    lower, upper = support.lower.clone(), support.upper.clone()
    gen = torch.Generator().manual_seed(0)
    for _ in range(200):
        support.update(torch.rand(256, generator=gen) * 2 + 1)
    assert torch.equal(support.lower, lower) and torch.equal(support.upper, upper)
    assert support.num_updates.item() == 200


@pytest.mark.parametrize(
    ("y", "kwargs", "expected"),
    [
        # a float64 target beyond float32's range reads as infinite, as in the tensor path
        ([0.0, 1e39], {"grow_rate": 1e-4}, (-1.0, 1.0, 0, 1)),
        # placed on targets of +-1e37 (m times that overflows float32: divided first)
        ([-1e37, 1e37], {"initial": "first_batch"}, (-PLACED, PLACED, 1, 0)),
        # both extremes above 1.7e38: their sum overflows, their halves do not
        (
            [1.8e38, 1.9e38],
            {"initial": "first_batch"},
            (1.85e38 - SPREAD, 1.85e38 + SPREAD, 1, 0),
        ),
    ],
    ids=["float64_beyond_float32", "near_float32_max", "same_sign_near_float32_max"],
)
def test_the_two_sided_controller_at_the_edge_of_float32_agrees_on_both_paths(
    monkeypatch, y, kwargs, expected
):
    """Near and beyond float32's range both paths take the same decision: (lower, upper,
    num_updates, num_skipped_updates), the ends to float32's rounding (placed: the extremes
    margin = 1.745 bins inside, so the half-width is 1e37 * 51 / (51 - 2 margin))."""
    for dense in (False, True):
        support = TwoSidedAdaptiveSupport(-1.0, 1.0, 51, **kwargs)
        with _dense(monkeypatch) if dense else contextlib.nullcontext():
            support.update(torch.tensor(y, dtype=torch.float64))
        got = _ends_and_counts(support)
        assert got == pytest.approx(expected, rel=1e-6), dense
        assert torch.isfinite(support.calm_extreme).all(), dense


@pytest.mark.parametrize("with_logits", [False, True], ids=["no_logits", "logits"])
@pytest.mark.parametrize("dtype", [torch.float32, torch.float64])
def test_the_eager_cpu_dysel_step_is_the_tensor_step(monkeypatch, with_logits, dtype):
    """DySELSupport's eager CPU update takes its Adam step (ends and dual multiplier) on Python
    floats, the tensor path (GPUs, torch.compile) on 3-element tensors: from the same state,
    over 100 updates on targets in [-40, 60], the same interval (to 8 eps of its size), the
    same moments and multiplier (to 64 eps of their own size: Adam divides by the root of the
    second moment; the multiplier, a difference, to 64 eps of its terms) and the same counts;
    then 300 updates inside the interval, where the
    constraint holds and the multiplier is driven to its floor of 0."""
    # (epsilon 0.5: a constraint violated by the first batches, then held by a margin)
    kwargs = {"lr": 0.05, "dual_lr": 0.05, "epsilon": 0.5}
    host = DySELSupport(-1.0, 1.0, 51, **kwargs).to(dtype)
    dense = DySELSupport(-1.0, 1.0, 51, **kwargs).to(dtype)
    gen = torch.Generator().manual_seed(4)
    eps = torch.finfo(dtype).eps
    active = floored = 0
    for step in range(400):
        low, span = (-40.0, 100.0) if step < 100 else (5.0, 2.0)
        y = (torch.rand(256, generator=gen, dtype=torch.float64) * span + low).to(dtype)
        logits = torch.randn(256, 51, generator=gen).to(dtype) if with_logits else None
        dense.load_state_dict(host.state_dict())
        previous = host.multiplier.item()
        host.update(y, logits=logits)
        with _dense(monkeypatch):
            dense.update(y, logits=logits)
        scale = max(abs(host.lower.item()), abs(host.upper.item()))
        for end in ("lower", "upper"):
            a, b = getattr(host, end).item(), getattr(dense, end).item()
            assert abs(a - b) <= 8 * eps * scale, (step, end, a, b)
        for name in ("multiplier", "exp_avg", "exp_avg_sq", "mean_truncated_mass"):
            a, b = getattr(host, name), getattr(dense, name)
            size = a.abs().max().item()
            if name == "multiplier":  # previous - dual_lr * step, |step| up to about 1
                size = max(size, previous, kwargs["dual_lr"])
            tol = 64 * eps * size
            assert torch.allclose(a, b, rtol=0, atol=tol), (step, name, a.tolist(), b.tolist())
        assert host.num_updates.item() == dense.num_updates.item() == step + 1
        assert host.num_skipped_updates.item() == dense.num_skipped_updates.item() == 0
        active += host.multiplier.item() > 0.0
        floored += step >= 100 and host.multiplier.item() == 0.0
    assert host.upper.item() - host.lower.item() > 10.0  # it moved
    assert active > 0 and floored > 0  # the constraint was active, then held


@pytest.mark.parametrize(
    ("ends", "kwargs", "y"),
    [
        # the multiplier's step overflows float32: refused, not counted
        ((-1.0, 1.0), {"initial_lambda": 3e38, "dual_lr": 1e38}, [-50.0, 0.0, 50.0]),
        # a gradient beyond 1.8e19 squares to inf: refused, not counted, the moments kept
        ((-1e18, 1e18), {"lr": 3.0, "initial_lambda": 1e6}, [3e18, -3e18, 0.0]),
    ],
    ids=["multiplier_overflow", "second_moment_overflow"],
)
def test_a_dysel_step_beyond_float32_is_refused_on_both_paths(monkeypatch, ends, kwargs, y):
    """A DySEL step whose multiplier or second moment does not fit float32 leaves every buffer
    as it was and counts nothing, on the eager CPU path as on the tensor path (the CPU path
    raised on writing the multiplier; an inf second moment froze every later step)."""
    for dense in (False, True):
        support = DySELSupport(*ends, 51, **kwargs)
        before = {k: v.clone() for k, v in support.state_dict().items()}
        with _dense(monkeypatch) if dense else contextlib.nullcontext():
            support.update(torch.tensor(y))
        for name, value in support.state_dict().items():
            assert torch.equal(value, before[name]), (dense, name)


def test_running_stats_in_float64_use_the_exact_momentum():
    """A float64 RunningStatsSupport averages with momentum 0.1 itself, not its float32
    rounding (0.10000000149): the mean after two batches is the hand-computed average to
    float64 rounding."""
    support = RunningStatsSupport(-10.0, 10.0, 51, k=3.0, momentum=0.1).double()
    support.update(torch.full((4,), 1.0, dtype=torch.float64))
    support.update(torch.full((4,), 1001.0, dtype=torch.float64))
    assert support.target_mean.item() == pytest.approx(1.0 + 0.1 * 1000.0, rel=1e-14, abs=0)


def _phases(*phases):
    """Uniform batches of 256: ``(updates, low, high)`` per phase."""
    gen = torch.Generator().manual_seed(2)
    for updates, low, high in phases:
        for _ in range(updates):
            yield low + (high - low) * torch.rand(256, generator=gen, dtype=torch.float64)


@pytest.mark.parametrize("initial", ["interval", "first_batch"])
@pytest.mark.parametrize("dtype", [torch.float32, torch.float64])
def test_the_eager_cpu_two_sided_controller_is_the_tensor_controller(monkeypatch, initial, dtype):
    """TwoSidedAdaptiveSupport's eager CPU update runs its controller on Python floats, the
    dense path (GPUs, torch.compile) on 2-element tensors: from the same state, each update
    takes the same decisions (every integer and boolean buffer equal) and gives the same
    interval and extremes to the dtype's rounding (``_assert_same_state``), through growths,
    calm windows, shrinks, a growth at one end while the other shrinks, and a growth soon after
    a shrink (patience doubled)."""
    kwargs = {"patience": 5, "shrink_rate": 0.2, "initial": initial}
    host = TwoSidedAdaptiveSupport(-1.0, 1.0, 51, **kwargs).to(dtype)
    dense = TwoSidedAdaptiveSupport(-1.0, 1.0, 51, **kwargs).to(dtype)
    stream = _phases((30, -500.0, 300.0), (40, -5.0, 5.0), (20, -400.0, 3.0), (8, -5.0, 5.0),
                     (10, -600.0, 600.0), (40, 2.0, 9.0))
    events = {"alone": 0, "backoff": 0}
    for i, y in enumerate(stream):
        y = y.to(dtype)
        dense.load_state_dict(host.state_dict())
        before = {k: v.clone() for k, v in host.state_dict().items()}
        host.update(y)
        with _dense(monkeypatch):
            dense.update(y)
        _assert_same_state(host, dense, i)
        grew = host.num_grow_steps - before["num_grow_steps"]
        shrank = host.num_shrink_steps - before["num_shrink_steps"]
        events["alone"] += bool((grew & shrank.flip(0)).any())
        events["backoff"] += bool((host.current_patience > before["current_patience"]).any())
    assert host.num_grow_steps.min() > 0 and host.num_shrink_steps.min() > 0
    assert events["alone"] > 0 and events["backoff"] > 0, events


def _assert_same_state(host, dense, step):
    """Every buffer of two supports equal: integers and booleans exactly, floats to the
    rounding of the tensor path (about 14 roundings of eps / 2 from the extremes to an end, at
    most the interval's size: 8 eps; a sum such as shrink_distance at its own size)."""
    eps = torch.finfo(host.lower.dtype).eps
    scale = max(abs(host.lower.item()), abs(host.upper.item()), 1.0)
    for name, a in host.state_dict().items():
        b = dense.state_dict()[name]
        if a.is_floating_point():
            tol = 8 * eps * max(scale, a.abs().max().item())
            assert torch.allclose(a, b, rtol=0, atol=tol), (step, name, a.tolist(), b.tolist())
        else:
            assert torch.equal(a, b), (step, name, a.tolist(), b.tolist())


@pytest.mark.parametrize("initial", ["interval", "first_batch"])
@pytest.mark.parametrize("dtype", [torch.float32, torch.float64])
def test_the_eager_cpu_two_sided_controller_takes_the_tensor_decisions_at_every_threshold(
    monkeypatch, initial, dtype
):
    """The eager CPU controller against the tensor one on batches whose extreme targets are
    placed, at each update, a random number of the current bins from each end: around the
    growth trigger (1/2 bin), the resting place (margin + 1/4) and the shrink trigger
    (shrink_gap), and now and then far outside, in stretches of mixed and of mostly calm
    batches; with a patience of 3, full calm windows end in shrinks or start anew (stale) often,
    and shrinks run on to their end. Same decisions and state from the same state."""
    support = {"patience": 3, "shrink_rate": 0.3, "initial": initial}
    host = TwoSidedAdaptiveSupport(-1.0, 1.0, 51, **support).to(dtype)
    dense = TwoSidedAdaptiveSupport(-1.0, 1.0, 51, **support).to(dtype)
    gen = torch.Generator().manual_seed(3)
    for step in range(600):
        low, high = host.lower.item(), host.upper.item()
        width = (high - low) / 51
        # in stretches of 25 updates: gaps anywhere in [-1, 4] bins (5% far outside), or
        # mostly calm ([2, 5] bins: shrinks run on to their end)
        near = (-1.0, 5.0) if step // 25 % 2 == 0 else (2.0, 3.0)
        far = torch.rand(2, generator=gen) < 0.05
        spread = near[0] + near[1] * torch.rand(2, generator=gen)
        gaps = torch.where(far, -100 * torch.rand(2, generator=gen), spread).tolist()
        t_min, t_max = low + gaps[0] * width, high - gaps[1] * width
        y = t_min + (t_max - t_min) * torch.rand(256, generator=gen, dtype=torch.float64)
        y[0], y[1] = t_min, t_max
        y = y.to(dtype)
        dense.load_state_dict(host.state_dict())
        host.update(y)
        with _dense(monkeypatch):
            dense.update(y)
        _assert_same_state(host, dense, step)
    assert host.num_grow_steps.min() > 0 and host.num_shrink_steps.min() > 0


@pytest.mark.parametrize(
    ("y", "ends", "kwargs", "expected"),
    [
        ([1.0, float("nan")], (-1.0, 1.0), {}, (-1.0, 1.0, 0, 1)),  # non-finite: skipped
        ([3e38, -3e38], (-2e38, 2e38), {"lr": 1.0}, (-2e38, 2e38, 0, 1)),  # e * 2e38 overflows
        # a step of exp(1000): beyond every float (math.exp raises where torch.exp gives inf)
        ([-1e3, 1e3], (-1.0, 1.0), {"max_grad": 1e5}, (-1.0, 1.0, 0, 1)),
        ([0.0, 0.0], (-1e-5, 1e-5), {}, (-1e-3, 1e-3, 1, 0)),  # widened to the floor
        # symlog: ends beyond +-88.72 decode (symexp) to infinity in float32
        ([1e38, -1e38], (-80.0, 80.0), {"lr": 1.0, "symlog": True}, (-80.0, 80.0, 0, 1)),
    ],
    ids=["nan", "overflow", "exp_overflow", "floor", "symlog_overflow"],
)
def test_the_eager_cpu_step_refuses_what_the_dense_step_refuses(
    monkeypatch, y, ends, kwargs, expected
):
    """The refusals of the eager CPU update are the dense path's: a batch holding a NaN is
    skipped and counted, an interval that overflows the dtype is refused and counted, and one
    narrower than the floors is widened to them: (lower, upper, num_updates,
    num_skipped_updates) by hand, on both paths."""
    for dense in (False, True):
        support = AdaptiveSupport(*ends, 51, **kwargs)
        with _dense(monkeypatch) if dense else contextlib.nullcontext():
            support.update(torch.tensor(y))
        got = _ends_and_counts(support)
        assert got == pytest.approx(expected, rel=1e-6), dense


def test_adaptive_step_descends_the_projection_error():
    support = AdaptiveSupport(-1.0, 1.0, 51, lr=0.01)
    target = torch.linspace(-20, 20, 101)
    before = support.support_loss(target)
    support.update(target)
    assert support.support_loss(target) < before
    assert support.half_width > 1.0


def test_track_centre_follows_target_mean():
    support = AdaptiveSupport(-1.0, 1.0, 51, track_centre=True, centre_momentum=0.5)
    support.update(torch.full((8,), 10.0))
    assert support.centre.item() == pytest.approx(5.0)


def test_target_scaled_support_hand_worked():
    support = TargetScaledSupport(-10.0, 10.0, 11, eta=1.1)
    support.update(torch.tensor([-3.0, 20.0, 4.0]))
    assert (support.v_min.item(), support.v_max.item()) == pytest.approx((-22.0, 22.0))


def test_target_scaled_support_in_symlog_space_scales_the_values():
    """Method 1 is xi = eta * max |y| in value units; with symlog the bound is that value's
    symlog, not eta times the targets' symlog (which would give (1 + max|y|)^eta - 1)."""
    support = TargetScaledSupport(-10.0, 10.0, 11, eta=1.1, symlog=True)
    support.update(torch.tensor([-3.0, 1000.0, 4.0]))
    assert F.symexp(support.v_max).item() == pytest.approx(1100.0, rel=1e-5)
    assert F.symexp(support.v_min).item() == pytest.approx(-1100.0, rel=1e-5)


def test_reward_range_support_hand_worked():
    support = RewardRangeSupport(-10.0, 10.0, 11, gamma=0.9)
    support.update(torch.zeros(3), torch.tensor([-2.0, 3.0, 0.5]))
    assert (support.v_min.item(), support.v_max.item()) == pytest.approx((-20.0, 30.0))
    # rewards of one sign (CartPole) still give an interval holding the values: [0, 1/(1-g)]
    cartpole = RewardRangeSupport(-10.0, 10.0, 11, gamma=0.99)
    cartpole.update(torch.zeros(3), torch.ones(3))
    assert (cartpole.v_min.item(), cartpole.v_max.item()) == pytest.approx((0.0, 100.0))
    with pytest.raises(ValueError, match="needs the rewards"):
        cartpole.update(torch.zeros(3))
    with pytest.raises(ValueError, match="needs the rewards"):  # before any check of the batch
        cartpole.update(torch.tensor([0.0, float("nan")]))


def test_normalised_reward_support_hand_worked():
    support = NormalisedRewardSupport(-1.0, 1.0, 11, gamma=0.9)
    support.update(torch.zeros(3), torch.zeros(3))
    assert support.v_max.item() == pytest.approx(1.0)  # nothing seen yet: initial interval
    support.update(torch.zeros(3), torch.tensor([-3.0, 1.0, 2.0]))
    assert (support.v_min.item(), support.v_max.item()) == pytest.approx((-30.0, 30.0))


def test_running_stats_support_hand_worked():
    support = RunningStatsSupport(-1.0, 1.0, 11, k=2.0, momentum=0.5)
    first = torch.tensor([1.0, 3.0])  # mean 2, population std 1
    support.update(first)
    assert (support.v_min.item(), support.v_max.item()) == pytest.approx((0.0, 4.0))
    support.update(torch.tensor([5.0, 7.0]))  # E[y] = 4, E[y^2] = (5 + 37) / 2 = 21
    std = math.sqrt(21.0 - 16.0)
    assert (support.v_min.item(), support.v_max.item()) == pytest.approx((4 - 2 * std, 4 + 2 * std))


@pytest.mark.parametrize("name", sorted(STRATEGIES))
def test_state_dict_round_trip_is_exact(name):
    support = STRATEGIES[name]()
    _feed(support, 20)
    state = support.state_dict()
    restored = STRATEGIES[name]()
    restored.load_state_dict(state)
    for key, value in state.items():
        assert torch.equal(restored.state_dict()[key], value), key
    torch.testing.assert_close(restored.edges, support.edges, rtol=0, atol=0)
    # and both continue identically
    _feed(support, 5, seed=3)
    _feed(restored, 5, seed=3)
    torch.testing.assert_close(restored.edges, support.edges, rtol=0, atol=0)


@pytest.mark.parametrize("name", sorted(STRATEGIES))
@pytest.mark.parametrize("bad", [float("nan"), float("inf"), -float("inf")])
def test_non_finite_targets_are_skipped_and_counted(name, bad):
    support = STRATEGIES[name]()
    _feed(support, 3)
    before = {k: v.clone() for k, v in support.state_dict().items()}
    target = torch.randn(64) * 100
    target[7] = bad
    support.update(target, torch.randn(64))
    after = support.state_dict()
    assert after["num_skipped_updates"].item() == before["num_skipped_updates"].item() + 1
    for key, value in before.items():
        if key != "num_skipped_updates":
            assert torch.equal(after[key], value), key
    assert torch.isfinite(support.edges).all()


def _assert_skipped_or_unaffected(support, reads: bool, before: dict, clean) -> None:
    """``support`` got a batch with one non-finite input: skipped and counted if it ``reads``
    that input, otherwise in exactly the state of ``clean``, which got the batch without it."""
    if reads:
        assert support.num_skipped_updates.item() == before["num_skipped_updates"].item() + 1
        for key, value in before.items():
            if key != "num_skipped_updates":
                assert torch.equal(support.state_dict()[key], value), key
    else:
        for key, value in clean.state_dict().items():
            assert torch.equal(support.state_dict()[key], value), key
    assert torch.isfinite(support.edges).all()


@pytest.mark.parametrize("name", sorted(STRATEGIES))
@pytest.mark.parametrize("bad", [float("nan"), float("inf"), -float("inf")])
def test_non_finite_rewards_skip_only_the_supports_that_read_them(name, bad):
    """A non-finite reward skips the reward heuristics' update (``uses_rewards``); the other
    strategies never read the rewards, so they update exactly as with finite ones."""
    support, clean = STRATEGIES[name](), STRATEGIES[name]()
    _feed(support, 3)
    _feed(clean, 3)
    before = {k: v.clone() for k, v in support.state_dict().items()}
    target, reward = torch.randn(64) * 100, torch.randn(64)
    bad_reward = reward.clone()
    bad_reward[3] = bad
    support.update(target, bad_reward)
    clean.update(target, reward)
    _assert_skipped_or_unaffected(support, support.uses_rewards, before, clean)


def test_only_the_reward_heuristics_read_rewards():
    readers = {name for name, make in STRATEGIES.items() if make().uses_rewards}
    assert readers == {"reward_range", "reward_norm"}


@pytest.mark.parametrize("name", sorted(STRATEGIES))
def test_non_finite_logits_skip_only_the_supports_that_read_them(name):
    """A NaN logit skips DySEL's update (its objective reads the logits); every other strategy
    never looks at the logits, so it updates exactly as without them."""
    with_logits, without = STRATEGIES[name](), STRATEGIES[name]()
    _feed(with_logits, 3)
    _feed(without, 3)
    target, reward = torch.randn(64) * 100, torch.randn(64)
    logits = torch.randn(64, with_logits.num_bins)
    logits[5, 2] = float("nan")
    before = {k: v.clone() for k, v in with_logits.state_dict().items()}
    with_logits.update(target, reward, logits=logits)
    without.update(target, reward)
    _assert_skipped_or_unaffected(with_logits, with_logits.uses_logits, before, without)


@pytest.mark.parametrize("name", sorted(STRATEGIES))
def test_eval_mode_freezes_the_interval(name):
    support = STRATEGIES[name]().eval()
    edges = support.edges.clone()
    _feed(support, 5)
    torch.testing.assert_close(support.edges, edges, rtol=0, atol=0)


@pytest.mark.parametrize("name", sorted(STRATEGIES))
def test_interface_encode_decode(name):
    support = STRATEGIES[name]()
    _feed(support, 10)
    inside = support.v_min + (support.v_max - support.v_min) * torch.linspace(0.3, 0.7, 9)
    probs = support.encode(inside)
    assert probs.shape == (9, support.num_bins)
    torch.testing.assert_close(probs.sum(-1), torch.ones(9))
    decoded = support.decode(probs.log())
    assert (decoded - inside).abs().max() < 0.01 * support.bin_width
    assert support.projection_error(inside).abs().max() < 0.01 * support.bin_width
    assert support.edges.shape == (support.num_bins + 1,)
    torch.testing.assert_close(support.centres, F.bin_centres(support.edges))
    diag = support.diagnostics(torch.cat([inside, support.v_max.reshape(1) * 10 + 100]))
    assert diag["out_of_range"].tolist() == [0.0] * 9 + [1.0]
    assert diag["truncated_mass"][-1] == pytest.approx(1.0)
    # the public tensors carry no graph back to the support's state
    assert not support.edges.requires_grad and not probs.requires_grad


def test_decode_rejects_wrong_number_of_logits():
    support = FixedSupport(-1.0, 1.0, 51)
    with pytest.raises(ValueError, match=r"outputs 50 logits.*num_bins=51"):
        support.decode(torch.zeros(3, 50))


def test_symlog_support_decodes_large_values():
    support = FixedSupport(-10.0, 10.0, 101, encoding="two_hot", symlog=True)
    target = torch.tensor([-5000.0, -1.0, 0.0, 300.0])
    decoded = support.decode(support.encode(target).clamp_min(1e-30).log())
    torch.testing.assert_close(decoded, target, rtol=1e-4, atol=1e-4)


BAD_ARGUMENTS = [
    (FixedSupport, dict(v_min=1.0, v_max=1.0, num_bins=5), "v_min must be < v_max"),
    (FixedSupport, dict(v_min=2.0, v_max=1.0, num_bins=5), "v_min must be < v_max"),
    (FixedSupport, dict(v_min=-math.inf, v_max=1.0, num_bins=5), "v_min must be finite"),
    (FixedSupport, dict(v_min=0.0, v_max=math.nan, num_bins=5), "v_max must be finite"),
    (FixedSupport, dict(v_min=0.0, v_max=1.0, num_bins=1), "num_bins must be an integer >= 2"),
    (FixedSupport, dict(v_min=0.0, v_max=1.0, num_bins=2.5), "num_bins must be an integer"),
    (
        FixedSupport,
        dict(v_min=0.0, v_max=1.0, num_bins=5, sigma_ratio=0.0),
        "sigma_ratio must be > 0",
    ),
    (
        FixedSupport,
        dict(v_min=0.0, v_max=1.0, num_bins=5, sigma_ratio=-1.0),
        "sigma_ratio must be > 0",
    ),
    (
        FixedSupport,
        dict(v_min=0.0, v_max=1.0, num_bins=5, encoding="gauss"),
        "encoding must be one of",
    ),
    (AdaptiveSupport, dict(v_min=1.0, v_max=-1.0), "v_min must be < v_max"),
    (AdaptiveSupport, dict(num_bins=0), "num_bins must be an integer >= 2"),
    (AdaptiveSupport, dict(lr=0.0), "lr must be > 0"),
    (AdaptiveSupport, dict(max_grad=-1.0), "max_grad must be > 0"),
    (AdaptiveSupport, dict(targets="some"), r"targets must be one of \('outside', 'all'\)"),
    (AdaptiveSupport, dict(centre_momentum=0.0), r"centre_momentum must lie in \(0, 1\]"),
    (AdaptiveSupport, dict(sigma_ratio=math.inf), "sigma_ratio must be finite"),
    (TargetScaledSupport, dict(eta=0.0), "eta must be > 0"),
    (RewardRangeSupport, dict(gamma=1.0), r"gamma must lie in \[0, 1\)"),
    (NormalisedRewardSupport, dict(gamma=-0.1), r"gamma must lie in \[0, 1\)"),
    (RunningStatsSupport, dict(k=-2.0), "k must be > 0"),
    (RunningStatsSupport, dict(momentum=1.5), r"momentum must lie in \(0, 1\]"),
    (RunningStatsSupport, dict(v_min=3.0, v_max=3.0), "v_min must be < v_max"),
    # distinct floats that float32, the interval's dtype, stores as one
    (TargetScaledSupport, dict(v_min=1e8, v_max=1e8 + 4), "are equal in torch.float32"),
]


@pytest.mark.parametrize("cls,kwargs,message", BAD_ARGUMENTS)
def test_bad_arguments_raise_value_error_naming_them(cls, kwargs, message):
    with pytest.raises(ValueError, match=message):
        cls(**kwargs)


def test_adaptive_loads_checkpoints_of_the_log_half_width_layout():
    """torchrl_ahl 0.1.0 stored (log_half_width, centre); such checkpoints still load."""
    state = {
        "log_half_width": torch.tensor(math.log(40.0)),
        "centre": torch.tensor(2.0),
        "num_updates": torch.tensor(7),
        "num_skipped_updates": torch.tensor(0),
    }
    support = AdaptiveSupport(-1.0, 1.0, 51)
    support.load_state_dict(state)
    assert (support.v_min.item(), support.v_max.item()) == (-38.0, 42.0)
    assert support.num_updates.item() == 7


@pytest.mark.parametrize("centre,spread", [(100.0, 0.01), (1e3, 1.0), (1e5, 30.0), (1e6, 100.0)])
def test_running_stats_keeps_its_spread_far_from_zero_in_float32(centre, spread):
    """The half-width is k times the moving standard deviation; its reference here is the
    same moving averages of the raw moments, E[y^2] - E[y]^2, in float64 (exact enough at these
    scales), fed the float32 targets the support sees. float32 raw moments would lose the
    spread to cancellation (at 1e5 +- 30 they give a standard deviation of 0)."""
    gen = torch.Generator().manual_seed(0)
    support = RunningStatsSupport(-1.0, 1.0, 51, k=3.0, momentum=0.05)
    mean = sq_mean = 0.0
    for i in range(200):
        y = (centre + spread * torch.randn(256, generator=gen, dtype=torch.float64)).float()
        support.update(y)
        w = 1.0 if i == 0 else 0.05
        y64 = y.double()
        mean = (1 - w) * mean + w * y64.mean().item()
        sq_mean = (1 - w) * sq_mean + w * y64.pow(2).mean().item()
    expected = 3.0 * math.sqrt(sq_mean - mean**2)
    half = 0.5 * (support.v_max.double() - support.v_min.double()).item()
    assert half == pytest.approx(expected, rel=1e-2)
    assert support.v_min.dtype == torch.float32


def test_running_stats_loads_checkpoints_of_the_raw_moment_layout():
    """torchrl_ahl 0.1 stored the moving average of y^2; such checkpoints still load."""
    support = RunningStatsSupport(-1.0, 1.0, 11)
    state = {**support.state_dict(), "target_mean": torch.tensor(2.0)}
    del state["target_var"]
    state["target_sq_mean"] = torch.tensor(13.0)  # variance 9
    support.load_state_dict(state)
    assert support.target_var.item() == 9.0


def test_a_collapsed_interval_stays_wide_enough_to_resolve_its_bins():
    """Constant targets of 1e5 give RunningStats a spread of 0: the interval keeps a floor
    wide enough that float32 resolves every bin edge there (1e-3 alone would round to
    v_min == v_max), so the encoding stays a probability vector."""
    support = RunningStatsSupport(-1.0, 1.0, 51)
    target = torch.full((64,), 1e5)
    support.update(target)
    edges = support.edges
    assert bool((edges[1:] > edges[:-1]).all())
    probs = support.encode(target)
    assert bool(torch.isfinite(probs).all())
    torch.testing.assert_close(probs.sum(-1), torch.ones(64))


@pytest.mark.parametrize("cast", ["bfloat16", "half"])
@pytest.mark.parametrize("name", sorted(STRATEGIES))
def test_a_half_precision_cast_keeps_the_support_in_float32(name, cast):
    # a network cast to half precision (with its support: the decoder moves it) must not round
    # the interval's state to 8 or 11 bits: the support adapts exactly as one never cast
    plain, cast_one = STRATEGIES[name](), STRATEGIES[name]()
    if cast == "half":
        cast_one.half()
    else:
        cast_one.to(torch.bfloat16)
    assert all(
        b.dtype in (torch.float32, torch.float64)
        for b in cast_one.buffers()
        if b.is_floating_point()
    )
    _feed(plain, 30)
    _feed(cast_one, 30)
    for key, value in plain.state_dict().items():
        assert torch.equal(cast_one.state_dict()[key], value), key


@pytest.mark.parametrize("name", sorted(STRATEGIES))
def test_targets_of_another_dtype_update_the_support_as_cast_ones(name):
    """Float64 targets (float64 rewards make them) for a float32 support, and float32 targets
    for a float64 one: every strategy adapts, its state keeps its dtype, and float32 targets
    move a float64 support exactly as the same targets cast to float64 (the cast is exact)."""
    pairs = ((torch.float32, torch.float64), (torch.float64, torch.float32))
    for support_dtype, target_dtype in pairs:
        support = STRATEGIES[name]().to(support_dtype)
        cast = STRATEGIES[name]().to(support_dtype)
        dtypes = {k: v.dtype for k, v in support.state_dict().items()}
        gen = torch.Generator().manual_seed(0)
        for _ in range(20):
            target = torch.randn(64, generator=gen, dtype=torch.float64) * 50 + 5
            reward = torch.randn(64, generator=gen, dtype=torch.float64) * 2
            target, reward = target.to(target_dtype), reward.to(target_dtype)
            support.update(target, reward)
            cast.update(target.to(support_dtype), reward.to(support_dtype))
        assert {k: v.dtype for k, v in support.state_dict().items()} == dtypes
        assert support.num_skipped_updates.item() == 0
        if support_dtype == torch.float64:
            for key, value in cast.state_dict().items():
                assert torch.equal(support.state_dict()[key], value), key


def test_dtype_casts_leave_the_constants_exact():
    # the float64 constants and their float32 copies keep their dtypes and values through any
    # sequence of casts; the interval follows float32 <-> float64 casts
    fresh, cast = AdaptiveSupport(-1.0, 1.0, 51), AdaptiveSupport(-1.0, 1.0, 51)
    cast.half().float().double()
    assert cast.lower.dtype == torch.float64
    cast.float()
    assert cast.lower.dtype == torch.float32
    for name in ("_unit_edges", "_grid", "_scaled_edges", "_d_value"):
        for suffix in ("", "_f32"):
            assert getattr(cast, name + suffix).dtype == getattr(fresh, name + suffix).dtype
            assert torch.equal(getattr(cast, name + suffix), getattr(fresh, name + suffix))


OVERFLOWS = {
    # finite float32 inputs whose interval overflows the dtype in each strategy's arithmetic
    "running_stats": (lambda: RunningStatsSupport(-10.0, 10.0, 51), [0.0, 0.0, 0.0, 1e20], None),
    "reward_range": (lambda: RewardRangeSupport(-10.0, 10.0, 51), [0.0, 0.0], [1.0, -1e37]),
    "reward_norm": (lambda: NormalisedRewardSupport(-10.0, 10.0, 51), [0.0, 0.0], [1.0, 1e37]),
    "target_scaled": (lambda: TargetScaledSupport(-10.0, 10.0, 51), [3.2e38], None),
    "adaptive_centred": (
        lambda: AdaptiveSupport(-1.0, 1.0, 51, track_centre=True, centre_momentum=1.0),
        [3e38, 3e38],
        None,
    ),
    "two_sided": (lambda: TwoSidedAdaptiveSupport(-1.0, 1.0, 51), [-2e38, 2e38], None),
    # symlog: the interval itself is small (symlog(3e38) = 88.6), but it must stay where its
    # ends still decode, symexp(v) finite: |v| <= log(float32 max) = 88.72
    "two_sided_symlog": (
        lambda: TwoSidedAdaptiveSupport(-1.0, 1.0, 51, symlog=True),
        [-3e38, 3e38],
        None,
    ),
    "adaptive_symlog": (
        lambda: AdaptiveSupport(80.0, 88.0, 51, lr=1.0, targets="all", symlog=True),
        [3e38],
        None,
    ),
}


def test_a_symlog_interval_must_decode_to_finite_values():
    # ends beyond log(float32 max) = 88.72 in symlog space decode to inf: refused at once
    with pytest.raises(ValueError, match=r"v_min=-100.0 and v_max=100.0 .*symlog.*88\.72"):
        FixedSupport(-100.0, 100.0, 51, symlog=True)
    support = FixedSupport(-88.0, 88.0, 51, symlog=True)
    assert torch.isfinite(support.decode(torch.eye(51) * 100.0)).all()


@pytest.mark.parametrize("name", sorted(OVERFLOWS))
def test_an_interval_that_overflows_is_skipped_and_counted_not_taken(name):
    # finite targets (or rewards) can still overflow a strategy's arithmetic; the support must
    # then keep its interval and state, as for a batch holding a NaN, and adapt on as before
    make, target, reward = OVERFLOWS[name]
    support, twin = make(), make()
    before = {k: v.clone() for k, v in support.state_dict().items()}
    reward = None if reward is None else torch.tensor(reward)
    support.update(torch.tensor(target), reward)
    assert support.num_skipped_updates.item() == 1
    for key, value in support.state_dict().items():
        if key != "num_skipped_updates":
            assert torch.equal(value, before[key]), key
    # the skipped batch left nothing behind: the same stream then moves it exactly as a twin
    # that never saw it
    gen = torch.Generator().manual_seed(0)
    for _ in range(20):
        y, r = torch.randn(64, generator=gen) * 30, torch.randn(64, generator=gen)
        support.update(y, r)
        twin.update(y, r)
    assert torch.isfinite(support.v_min) and torch.isfinite(support.v_max)
    assert torch.equal(support.v_min, twin.v_min) and torch.equal(support.v_max, twin.v_max)


def test_track_centre_moves_the_centre_by_its_momentum():
    # one update on targets all 10 from centre 0: the centre moves a tenth of the way (not nine
    # tenths: the lerp's weight is the momentum), whatever the width does
    support = AdaptiveSupport(-1.0, 1.0, 51, track_centre=True, centre_momentum=0.1)
    support.update(torch.full((64,), 10.0))
    torch.testing.assert_close(support.centre, torch.tensor(1.0))


def test_reward_range_keeps_its_interval_until_a_nonzero_reward():
    # rewards of 0 only: r_min = r_max = 0, no range to scale, the given interval stays
    support = RewardRangeSupport(-10.0, 10.0, 11, gamma=0.9)
    support.update(torch.zeros(4), torch.zeros(4))
    assert (support.v_min.item(), support.v_max.item()) == (-10.0, 10.0)
    support.update(torch.zeros(4), torch.tensor([0.0, 1.0, 0.0, 0.0]))
    torch.testing.assert_close(support.v_max, torch.tensor(10.0))  # 1 / (1 - 0.9)
    assert support.v_min.item() == 0.0


def test_two_hot_truncates_what_lies_beyond_the_outer_centres():
    # centres of 4 bins on [-1, 1]: +-0.25 and +-0.75; two-hot clips a target beyond an outer
    # centre onto it, so 0.9 is truncated (mass 1) though inside [v_min, v_max]
    support = FixedSupport(-1.0, 1.0, 4, encoding="two_hot")
    targets = torch.tensor([0.9, 0.5, -0.8, -0.7])
    assert support.truncated_mass(targets).tolist() == [1.0, 0.0, 1.0, 0.0]
    assert support.out_of_range(targets).tolist() == [False, False, False, False]


def test_half_precision_logits_decode_in_float32():
    # the centres used to be cast to the logits' dtype: NaN in float16 beyond +-65504, and in
    # bfloat16 a value of 1000.72 rounded to 1000
    wide = FixedSupport(-1e5, 1e5, 51)
    value = wide.decode(torch.zeros(51, dtype=torch.float16))
    assert value.dtype == torch.float32 and abs(value.item()) < 1e-2
    narrow = FixedSupport(1000.0, 1001.0, 51)
    logits = torch.full((51,), -30.0)
    logits[36] = 30.0  # exactly representable in bfloat16: the same softmax
    assert torch.equal(narrow.decode(logits.bfloat16()), narrow.decode(logits))
    assert narrow.decode(logits).item() == pytest.approx(1000.0 + 36.5 / 51, abs=1e-4)


def test_support_loss_takes_targets_in_target_space_on_a_symlog_support():
    """``support_loss`` and ``support_loss_grad`` read raw targets, as ``update`` and
    ``projection_error`` do: on a symlog support they equal a plain support's on the same
    interval given the symlog-ed targets (they took symlog-space targets, silently)."""
    symlog = AdaptiveSupport(-2.0, 3.0, 21, symlog=True)
    plain = AdaptiveSupport(-2.0, 3.0, 21)
    target = torch.tensor([-30.0, -1.0, 0.5, 5.0, 60.0])
    torch.testing.assert_close(symlog.support_loss(target), plain.support_loss(F.symlog(target)))
    torch.testing.assert_close(
        symlog.support_loss_grad(target), plain.support_loss_grad(F.symlog(target))
    )
    projection = symlog.projection_error(target)  # raw targets there too
    assert projection.shape == target.shape and torch.isfinite(projection).all()
