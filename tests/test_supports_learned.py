"""Learned supports as controllers, on seeded synthetic target streams and on a small MDP.

Each stream test states its requirement (issue 9) in its docstring. ``TwoSidedAdaptiveSupport``
must pass them all; for the paper's ``AdaptiveSupport`` the tests pin down what it does
instead (grow-only, centred at its start), so that nobody is surprised.
"""

from __future__ import annotations

import math

import pytest
import torch
from torch import Tensor

from torchrl_ahl import functional as F
from torchrl_ahl.supports import AdaptiveSupport, DySELSupport, TwoSidedAdaptiveSupport

BATCH = 256


def _uniform(low: float, high: float, seed: int = 0):
    gen = torch.Generator().manual_seed(seed)
    return lambda n=BATCH: (
        torch.rand(n, generator=gen, dtype=torch.float64).float() * (high - low) + low
    )


def _coverage(support, draw) -> float:
    fresh = draw(100_000)
    return ((fresh >= support.v_min) & (fresh <= support.v_max)).float().mean().item()


def _feed(support, draw, n: int) -> None:
    for _ in range(n):
        support.update(draw())


# -- grow ------------------------------------------------------------------------------------------
@pytest.mark.parametrize("scale", [0.01, 1.0, 100.0])
def test_two_sided_first_batch_places_the_ends_margin_bins_beyond_its_extremes(scale):
    """``initial="first_batch"``: whatever ``[v_min, v_max]`` says, the first batch's extremes
    end up exactly ``margin`` bins inside the ends (bins of the new interval: width
    ``(max - min) / (m - 2 margin)``), and that placement is neither a growth nor a shrink."""
    support = TwoSidedAdaptiveSupport(-1.0, 1.0, 51, initial="first_batch").double()
    target = scale * (0.2 + torch.rand(BATCH, generator=torch.Generator().manual_seed(0)))
    support.update(target.double())
    lo, hi = target.min().item(), target.max().item()
    width = (hi - lo) / (51 - 2 * support.margin)
    assert support.v_min.item() == pytest.approx(lo - support.margin * width, rel=1e-9)
    assert support.v_max.item() == pytest.approx(hi + support.margin * width, rel=1e-9)
    assert support.num_grow_steps.tolist() == [0, 0]
    assert support.num_shrink_steps.tolist() == [0, 0]


def test_two_sided_first_batch_placement_leaves_no_controller_state_behind():
    """With ``patience=1`` the given [-100, 100] would start a shrink at the first batch; placed
    instead, nothing of that plan survives: no streak, no shrink in progress, no shrink recorded,
    so a growth right after it is no regret (the patience does not double)."""
    support = TwoSidedAdaptiveSupport(-100.0, 100.0, 51, patience=1, initial="first_batch")
    support.update(torch.linspace(0.0, 1.0, 64))
    assert support.calm_streak.tolist() == [0, 0]
    assert support.shrinking.tolist() == [False, False]
    assert support.shrink_distance.tolist() == [0.0, 0.0]
    support.update(torch.linspace(0.0, 5.0, 64))  # the upper end grows
    assert support.num_grow_steps.tolist() == [0, 1]
    assert support.current_patience.tolist() == [1, 1]


def test_two_sided_first_batch_in_symlog_space():
    """``symlog=True``: the extremes sit margin bins inside in symlog space."""
    support = TwoSidedAdaptiveSupport(-1.0, 1.0, 51, symlog=True, initial="first_batch").double()
    target = torch.linspace(10.0, 1000.0, 64, dtype=torch.float64)
    support.update(target)
    lo, hi = math.log1p(10.0), math.log1p(1000.0)
    width = (hi - lo) / (51 - 2 * support.margin)
    assert support.v_min.item() == pytest.approx(lo - support.margin * width, rel=1e-9)
    assert support.v_max.item() == pytest.approx(hi + support.margin * width, rel=1e-9)


def test_two_sided_first_batch_without_spread_keeps_the_given_width():
    """A first batch of equal targets says nothing about the scale, nor does a spread finer than
    the bins can resolve at that magnitude (bins below sqrt(eps) of the values): the interval
    keeps the given width, centred on them."""
    support = TwoSidedAdaptiveSupport(-1.0, 3.0, 51, initial="first_batch")
    support.update(torch.full((16,), 100.0))
    assert (support.v_min.item(), support.v_max.item()) == (98.0, 102.0)
    support = TwoSidedAdaptiveSupport(-1.0, 1.0, 51, initial="first_batch")
    support.update(torch.tensor([1e4, 1e4 + 0.001]))
    assert support.v_min.item() == pytest.approx(1e4 - 1.0, abs=0.01)
    assert support.v_max.item() == pytest.approx(1e4 + 1.0, abs=0.01)


def test_two_sided_first_batch_only_once_and_only_when_accepted():
    """A skipped first batch (a NaN target) places nothing; the first accepted one does; after
    it (and after a state_dict round trip) the usual controller runs: a later target beyond
    the end grows it, a target inside leaves it."""
    support = TwoSidedAdaptiveSupport(-1.0, 1.0, 51, initial="first_batch")
    support.update(torch.tensor([float("nan"), 5.0]))
    assert (support.v_min.item(), support.v_max.item()) == (-1.0, 1.0)
    support.update(torch.linspace(10.0, 20.0, 64))
    placed = (support.v_min.item(), support.v_max.item())
    width = 10.0 / (51 - 2 * support.margin)
    assert placed[0] == pytest.approx(10.0 - support.margin * width, rel=1e-5)
    assert placed[1] == pytest.approx(20.0 + support.margin * width, rel=1e-5)
    restored = TwoSidedAdaptiveSupport(-1.0, 1.0, 51, initial="first_batch")
    restored.load_state_dict(support.state_dict())
    restored.update(torch.linspace(12.0, 18.0, 64))  # inside: no new placement, no move
    assert (restored.v_min.item(), restored.v_max.item()) == placed
    restored.update(torch.linspace(12.0, 40.0, 64))
    assert restored.v_max.item() > 40.0 and restored.num_grow_steps.tolist() == [0, 1]


def test_two_sided_grows_to_cover_within_300_updates():
    """From [-1, 1], targets uniform in [-500, 300]: 99% of fresh targets covered after the
    first update, and still so after 300."""
    support = TwoSidedAdaptiveSupport(-1.0, 1.0, 51)
    draw = _uniform(-500.0, 300.0)
    first = None
    for step in range(1, 301):
        support.update(draw())
        if first is None and _coverage(support, draw) >= 0.99:
            first = step
    # the step is the distance to the extreme (plus the margin): one update suffices here
    assert first == 1
    assert _coverage(support, draw) >= 0.99


def test_two_sided_growth_is_not_rate_limited():
    """Rewards of 1e12 (the case where AHL-Gaussian's clipped log-step needs thousands of
    updates): the end reaches them in one update."""
    support = TwoSidedAdaptiveSupport(-1.0, 1.0, 51)
    support.update(torch.full((BATCH,), 1e12))
    assert support.v_max.item() >= 1e12
    ahl = AdaptiveSupport(-1.0, 1.0, 51, targets="all")
    for _ in range(50):
        ahl.update(torch.full((BATCH,), 1e12))
    # grows by at most exp(lr * max_grad) per update
    assert ahl.v_max.item() <= math.exp(50 * ahl.lr * ahl.max_grad) * (1 + 1e-5)


# -- shrink ----------------------------------------------------------------------------------------
def test_two_sided_shrinks_from_a_wide_start():
    """From [-1000, 1000], targets uniform in [-5, 5]: within 5,000 updates the interval lies
    inside [-8, 8] and still covers 99% of the targets."""
    support = TwoSidedAdaptiveSupport(-1000.0, 1000.0, 51)
    draw = _uniform(-5.0, 5.0)
    _feed(support, draw, 5000)
    assert -8.0 <= support.v_min.item() and support.v_max.item() <= 8.0
    assert _coverage(support, draw) >= 0.99
    assert (support.num_shrink_steps > 0).all() and (support.shrink_distance > 900).all()


def test_two_sided_waits_patience_before_shrinking():
    """Hysteresis: nothing is given back before ``patience`` calm batches."""
    support = TwoSidedAdaptiveSupport(-1000.0, 1000.0, 51, patience=50)
    draw = _uniform(-5.0, 5.0)
    _feed(support, draw, 49)
    assert (support.v_min.item(), support.v_max.item()) == (-1000.0, 1000.0)
    support.update(draw())
    assert support.v_max.item() < 1000.0 and support.v_min.item() > -1000.0


def test_two_sided_backs_off_after_a_regretted_shrink():
    """A growth within ``patience`` updates of a shrink doubles that end's patience (the next
    shrink waits twice as long), a growth later than that does not, and the doubling stops at
    ``2^10`` times the given patience. Hand-built batches: ``narrow`` (+-1) is calm at both ends
    of a +-10 interval, ``wide`` (+-9.5) grows a shrunk interval back."""
    narrow, wide = torch.linspace(-1.0, 1.0, 64), torch.linspace(-9.5, 9.5, 64)

    def calm_batches_until_shrink(support, limit):
        before = support.num_shrink_steps.clone()
        for n in range(1, limit + 1):
            support.update(narrow)
            if (support.num_shrink_steps > before).any():
                assert (support.num_shrink_steps == before + 1).all()  # both ends, at once
                return n
        return None

    support = TwoSidedAdaptiveSupport(-10.0, 10.0, 51, patience=4, shrink_rate=1.0)
    assert calm_batches_until_shrink(support, 10) == 4
    support.update(wide)  # the very next update grows both ends back: a regret
    assert support.current_patience.tolist() == [8, 8]
    assert calm_batches_until_shrink(support, 20) == 8
    for _ in range(8):  # at rest now: narrow is neither calm nor growing, time passes
        support.update(narrow)
    support.update(wide)  # a growth 9 updates after the shrink: patience 8 was kept
    assert support.num_grow_steps.tolist() == [2, 2]
    assert support.current_patience.tolist() == [8, 8]

    capped = TwoSidedAdaptiveSupport(-10.0, 10.0, 51, patience=1, shrink_rate=1.0)
    seen = []
    for _ in range(12):
        assert calm_batches_until_shrink(capped, 2**11) == capped.current_patience[0].item()
        capped.update(wide)
        seen.append(capped.current_patience[1].item())
    assert seen == [2**k for k in range(1, 11)] + [2**10, 2**10]


def test_adaptive_support_cannot_shrink():
    """The paper's method on the same stream: the interval never moves inwards (its objective's
    gradient has no inward component worth a step, see the gradient test below)."""
    support = AdaptiveSupport(-1000.0, 1000.0, 51, targets="all")
    _feed(support, _uniform(-5.0, 5.0), 300)
    assert support.v_max.item() >= 1000.0 * (1 - 1e-4)


def test_adaptive_support_gradient_is_never_inward():
    """The per-target gradient of AHL's objective with respect to log xi, over targets from deep
    inside to far outside: never positive with ``targets="outside"`` (a descent step can only
    widen), and positive with ``targets="all"`` only by a negligible amount (< 1e-6), which is
    why the paper's method is grow-only in practice."""
    for targets in ("outside", "all"):
        support = AdaptiveSupport(-10.0, 10.0, 51, targets=targets)
        grads = torch.stack(
            [support.support_loss_grad(y.reshape(1)) for y in torch.linspace(-40.0, 40.0, 801)]
        )
        if targets == "outside":
            assert grads.max().item() <= 0.0
        else:
            assert grads.max().item() < 1e-6
        assert grads.min().item() < -1.0  # targets outside do push outwards


# -- one-signed ------------------------------------------------------------------------------------
@pytest.mark.parametrize("start", [(-1.0, 1.0), (-1000.0, 1000.0), (0.0, 10.0)])
def test_two_sided_follows_one_signed_values(start):
    """Targets uniform in [-1000, 0]: all but the controller's bound on unused bins (2 shrink
    gaps: 10.8% at 51 bins) of the width lies inside [-1000, 0] and 99% of the targets are
    covered, from a narrow, a wide and a wrong-signed start."""
    support = TwoSidedAdaptiveSupport(*start, 51)
    draw = _uniform(-1000.0, 0.0)
    _feed(support, draw, 3000)
    inside = torch.minimum(support.v_max, torch.tensor(0.0)) - torch.maximum(
        support.v_min, torch.tensor(-1000.0)
    )
    # settled, each end lies at most shrink_gap = margin + 0.02 m bins beyond the extreme target
    bound = 1.0 - 2.0 * support.shrink_gap / support.num_bins  # 0.892 at 51 bins
    assert inside.item() / (support.v_max - support.v_min).item() >= bound
    assert _coverage(support, draw) >= 0.99


def test_adaptive_support_stays_centred_on_one_signed_values():
    """The paper's method keeps the centre of its start: half the bins lie above 0, unused."""
    support = AdaptiveSupport(-1.0, 1.0, 51, targets="all")
    _feed(support, _uniform(-1000.0, 0.0), 1000)
    assert support.v_min.item() == pytest.approx(-support.v_max.item())
    assert support.v_max.item() > 900.0


# -- collapse --------------------------------------------------------------------------------------
def test_two_sided_collapses_after_values_fall():
    """Targets in [0, 1e4] for 2,000 updates, then in [0, 10]: width below 20 within 10,000
    updates. The paper's method keeps its 1e4-wide interval (the ratchet)."""
    two_sided = TwoSidedAdaptiveSupport(-1.0, 1.0, 51)
    ahl = AdaptiveSupport(-1.0, 1.0, 51, targets="all")
    high, low = _uniform(0.0, 1e4), _uniform(0.0, 10.0, seed=1)
    for _ in range(2000):
        y = high()
        two_sided.update(y)
        ahl.update(y)
    assert (two_sided.v_max - two_sided.v_min).item() > 1e4
    reached = None
    for step in range(1, 10_001):
        y = low()
        two_sided.update(y)
        if step <= 2000:
            ahl.update(y)
        if (two_sided.v_max - two_sided.v_min).item() < 20.0:
            reached = step
            break
    assert reached is not None
    assert _coverage(two_sided, low) >= 0.99
    assert ahl.v_max.item() >= 1e4


# -- stationary ------------------------------------------------------------------------------------
@pytest.mark.parametrize("seed", [0, 1, 2])
def test_two_sided_holds_still_on_a_fixed_distribution(seed):
    """Settled (3,000 updates) on targets uniform in [-50, 80], the interval does not move at
    all over the next 1,000 updates. From the controller's thresholds: an end grows only when a
    target lies beyond its outer bin centre, which no target of a bounded stream does once the
    end rests ``margin`` (1.75) bins beyond the range; it shrinks only after ``patience``
    (1,000) consecutive batches whose extremes all stay ``margin + 0.02 m`` (2.77) bins inside,
    and a batch of 256 uniform targets falls short of its end of the range by a bin (2.7 of its
    130 units) with probability (1 - 2.7 / 130)^256 = 0.5%. On unbounded (Gaussian) targets each
    new record beyond the outer centre still widens an end; ``benchmarks/support_streams.py``
    reports that case."""
    support = TwoSidedAdaptiveSupport(-1.0, 1.0, 51)
    draw = _uniform(-50.0, 80.0, seed)
    _feed(support, draw, 3000)
    settled = (support.v_min.item(), support.v_max.item())
    for _ in range(1000):
        support.update(draw())
        assert (support.v_min.item(), support.v_max.item()) == settled


# -- drift -----------------------------------------------------------------------------------------
def test_two_sided_follows_a_drifting_range():
    """Targets uniform in [-a, 2a] with ``a`` growing by 1% every 100 updates (x2.7 over 10,000):
    99% covered at every check after a warm-up of 100 updates."""
    support = TwoSidedAdaptiveSupport(-1.0, 1.0, 51)
    gen = torch.Generator().manual_seed(0)
    worst = 1.0
    for step in range(10_000):
        a = 10.0 * 1.01 ** (step / 100)
        support.update(torch.rand(BATCH, generator=gen) * 3 * a - a)
        if step >= 100 and step % 250 == 0:
            fresh = torch.rand(100_000, generator=gen) * 3 * a - a
            covered = ((fresh >= support.v_min) & (fresh <= support.v_max)).float().mean()
            worst = min(worst, covered.item())
    assert worst >= 0.99


# -- bootstrapping in the loop ---------------------------------------------------------------------
CHAIN, GAMMA, REWARD = 30, 0.9, 10.0


def _chain_values() -> torch.Tensor:
    """True values of the chain: reward 10 per step, 0 on the last (terminal) transition."""
    k = torch.arange(CHAIN, dtype=torch.float64)
    return REWARD * (1 - GAMMA ** (CHAIN - 1 - k)) / (1 - GAMMA)


def _td_on_chain(support, updates: int, seed: int = 0) -> torch.Tensor:
    """A tabular categorical critic trained by TD(0) with cross-entropy, bootstrapping from its
    own decoded values through ``support``, which adapts to every batch's targets."""
    torch.manual_seed(seed)
    k = torch.arange(CHAIN)
    reward = torch.where(k < CHAIN - 1, REWARD, 0.0)
    terminal = k == CHAIN - 1
    logits = torch.zeros(CHAIN, support.num_bins, requires_grad=True)
    optim = torch.optim.Adam([logits], lr=0.05)
    gen = torch.Generator().manual_seed(seed)
    for _ in range(updates):
        s = torch.randint(0, CHAIN, (64,), generator=gen)
        with torch.no_grad():
            bootstrap = support.decode(logits[(s + 1).clamp(max=CHAIN - 1)])
            target = reward[s] + GAMMA * (~terminal[s]) * bootstrap
        support.update(target, reward[s])
        loss = -(support.encode(target) * torch.log_softmax(logits[s], -1)).sum(-1).mean()
        optim.zero_grad()
        loss.backward()
        optim.step()
    return support.decode(logits).detach().double()


@pytest.mark.parametrize("start", [1.0, 1e4])
def test_two_sided_settles_on_the_true_value_range_under_bootstrapping(start):
    """Chain MDP with values in [0, 95.3]; critic and support learn together from [-1, 1] and
    from [-1e4, 1e4]: each end settles within 20% of the value range of the true end, and the
    critic's values within 5% of that range of the truth. A critic saturated in its edge bin
    bootstraps targets beyond that bin only while the end is below r / (1 - gamma), so nothing
    pushes the interval away (it would grow past 1e4 otherwise)."""
    true = _chain_values()
    span = (true.max() - true.min()).item()
    support = TwoSidedAdaptiveSupport(-start, start, 51)
    values = _td_on_chain(support, 3000)
    assert abs(support.v_min.item() - true.min().item()) <= 0.2 * span
    assert abs(support.v_max.item() - true.max().item()) <= 0.2 * span
    assert (values - true).abs().max().item() <= 0.05 * span


def test_adaptive_support_under_bootstrapping_keeps_its_centre_and_width():
    """The paper's method on the same chain: from [-1, 1] it grows symmetrically about 0 (the
    lower end ends further below 0 than the whole value range, half the bins unused); from
    [-1e4, 1e4] it never moves."""
    true = _chain_values()
    span = (true.max() - true.min()).item()
    narrow = AdaptiveSupport(-1.0, 1.0, 51, targets="all")
    _td_on_chain(narrow, 1500)
    assert narrow.v_max.item() >= true.max().item()
    assert narrow.v_min.item() == pytest.approx(-narrow.v_max.item())
    assert narrow.v_min.item() < true.min().item() - 0.2 * span
    wide = AdaptiveSupport(-1e4, 1e4, 51, targets="all")
    _td_on_chain(wide, 500)
    assert (wide.v_min.item(), wide.v_max.item()) == pytest.approx((-1e4, 1e4), rel=1e-4)


def test_a_critic_saturated_in_its_top_bin_cannot_push_the_end_away():
    """The runaway that made ``targets="outside"`` necessary: a critic whose mass sits in the top
    bin decodes to the outer centre ``c_m`` whatever the interval, and bootstraps
    ``r + gamma * c_m`` (rewards in [0, 1], gamma 0.99: no value exceeds 100). The two-sided end
    stops within ``margin`` bins of 100 and stays; the paper's objective runs away (past 1e6 in
    1,500 updates)."""
    two_sided = TwoSidedAdaptiveSupport(-1.0, 1.0, 51)
    ahl = AdaptiveSupport(-1.0, 1.0, 51, targets="all")
    gen = torch.Generator().manual_seed(0)
    uppers = []
    for step in range(3000):
        reward = torch.rand(BATCH, generator=gen)
        two_sided.update(reward + 0.99 * two_sided.centres[-1], reward)
        if step < 1500:
            ahl.update(reward + 0.99 * ahl.centres[-1], reward)
        uppers.append(two_sided.v_max.item())
    # a growth puts the extreme target (< 100 while it triggers) ``margin`` bins of the new width
    # (span from the lower end at -1, over 51 - margin bins) inside the end
    margin = two_sided.margin
    assert max(uppers) <= 100.0 + margin * (100.0 + 1.0) / (51 - margin)
    assert uppers[-1] == uppers[1000]  # and it holds still
    assert ahl.v_max.item() > 1e6


# -- DySEL -----------------------------------------------------------------------------------------
def _dysel_objective(support, target, logits, lower, upper, multiplier):
    """The paper's objective, written with autograd through the encoding (the reference for the
    closed-form gradients): alpha * max|v| / w + CE / alpha + lambda * (mean(1 - Z) - eps)."""
    m = support.num_bins
    width = ((upper - lower) / m).detach()
    edges = lower + (upper - lower) * torch.linspace(0, 1, m + 1, dtype=lower.dtype)
    sigma = support.sigma_ratio * (upper - lower) / m
    probs = F.hl_gauss_probs(target, edges, sigma)
    ce = -(probs * torch.log_softmax(logits, -1)).sum(-1).mean()
    trunc = F.truncated_mass(target, edges, sigma).mean()
    return (
        support.alpha * torch.maximum(lower.abs(), upper.abs()) / width
        + ce / support.alpha
        + multiplier * (trunc - support.epsilon)
    )


@pytest.mark.parametrize("interval", [(-3.0, 5.0), (-8.0, 2.0)])
def test_dysel_closed_form_gradient_matches_autograd(interval):
    torch.manual_seed(0)
    support = DySELSupport(*interval, num_bins=32).double()
    # targets inside, near the edges and up to 0.8 sigma outside (exact up to grad_sigmas=1)
    target = torch.linspace(interval[0] - 0.15, interval[1] + 0.15, 64, dtype=torch.float64)
    logits = torch.randn(64, 32, dtype=torch.float64)
    lower = torch.tensor(interval[0], dtype=torch.float64, requires_grad=True)
    upper = torch.tensor(interval[1], dtype=torch.float64, requires_grad=True)
    multiplier = 0.7
    objective = _dysel_objective(support, target, logits, lower, upper, multiplier)
    expected = torch.stack(torch.autograd.grad(objective, [lower, upper]))
    grads, trunc = support.support_grad(target, logits)
    got = grads[0] + grads[1] + multiplier * grads[2]
    torch.testing.assert_close(got, expected, rtol=1e-6, atol=1e-9)
    edges = support.edges
    torch.testing.assert_close(trunc, F.truncated_mass(target, edges, support.sigma).mean())


def test_dysel_cross_entropy_pushes_an_end_away_from_targets_just_outside_it():
    """The mechanism of DySEL's collapse on CartPole (docs/results.md, Q3 part two): with a critic
    that predicts its target histogram, CE is that histogram's entropy, which falls as a target
    just outside the upper end moves further out (its Gaussian piles into the last bin). So the
    CE term pushes the end away from the target, and only the constraint (``lambda`` times a
    pull) brings it back. Checked by finite differences of the encoding, independent of the
    closed form; with ``lambda = 0`` an update lowers ``v_max``."""
    support = DySELSupport(-1.0, 0.99, num_bins=51).double()
    target = torch.full((8,), 1.0, dtype=torch.float64)  # CartPole's terminal target, 1 outside
    log_q = support.encode(target).clamp_min(1e-12).log()  # the critic, held fixed

    def ce(v_max: float) -> float:
        probs = DySELSupport(-1.0, v_max, num_bins=51).double().encode(target)
        return -(probs * log_q).sum(-1).mean().item()

    h = 1e-4  # the ends are stored in float32 before .double(): h well above their rounding
    d_ce = (ce(0.99 + h) - ce(0.99 - h)) / (2 * h)
    assert d_ce > 0  # CE falls as the end moves down, away from the target
    grads, trunc = support.support_grad(target, log_q)
    assert trunc.item() > 0.5
    assert grads[1, 1].item() == pytest.approx(d_ce / support.alpha, rel=1e-3)
    assert grads[2, 1].item() < 0  # the constraint pulls the end towards the target
    before = support.v_max.item()
    support.update(target, logits=log_q)
    # Adam's first step moves symlog(v_max) by lr, i.e. v_max by about lr * (1 + v_max)
    assert before - support.v_max.item() > 0.5 * support.lr * (1.0 + before)


def test_dysel_drives_its_truncated_mass_down_towards_epsilon_on_a_fixed_stream():
    """On targets uniform in [-20, 30] from [-1, 1] (values of the size the paper's TD3/DMC tasks
    have), the dual ascent raises lambda while the mean truncated mass exceeds epsilon, and the
    truncated mass comes down: averaged over each quarter of 8,000 updates (the primal-dual
    iterates oscillate, so single updates say little: sampled every 1,000 updates it read 0.0755,
    0.0085, 0.0167, 0.0074, 0.0026, ...) it falls from one quarter to the next, lambda ends
    positive, and the support covers 99% of the targets."""
    support = DySELSupport(-1.0, 1.0, num_bins=128, lr=1e-2)
    draw = _uniform(-20.0, 30.0)
    masses = []
    for _ in range(8000):
        support.update(draw())
        masses.append(support.mean_truncated_mass.item())
    quarters = [sum(masses[i : i + 2000]) / 2000 for i in range(0, 8000, 2000)]
    assert all(b < a for a, b in zip(quarters, quarters[1:], strict=False)), quarters
    assert quarters[-1] > 0 and support.multiplier.item() > 0
    assert _coverage(support, draw) >= 0.99


def test_dysel_steps_are_relative_and_bounded():
    """Adam on symlog(ends): each end moves by a bounded step in symlog space per update,
    so DySEL cannot cover a far target quickly (from [-1, 1] to targets at 500: still short
    after 300 updates), unlike the two-sided controller."""
    support = DySELSupport(-1.0, 1.0, num_bins=51)
    _feed(support, _uniform(-500.0, 300.0), 300)
    # Adam's step is at most lr * (1 - beta1) / sqrt(1 - beta2) (Kingma & Ba 2015, section 2.1)
    bound = 300 * support.lr * (1 - 0.9) / math.sqrt(1 - 0.999)
    assert F.symlog(support.v_max).item() <= F.symlog(torch.tensor(1.0)).item() + bound
    assert support.v_max.item() < 300.0


# -- the usual -------------------------------------------------------------------------------------
LEARNED = {
    "two_sided": lambda: TwoSidedAdaptiveSupport(-1.0, 1.0, 51, patience=3),
    "two_sided_first_batch": lambda: TwoSidedAdaptiveSupport(
        -1.0, 1.0, 51, patience=3, initial="first_batch"
    ),
    "dysel": lambda: DySELSupport(-1.0, 1.0, 51),
    "adaptive": lambda: AdaptiveSupport(-1.0, 1.0, 51, targets="all"),
}


@pytest.mark.parametrize("name", sorted(LEARNED))
def test_update_compiles_fullgraph_and_matches_eager(name):
    eager, compiled_support = LEARNED[name](), LEARNED[name]()
    torch._dynamo.reset()
    step = torch.compile(lambda s, y, r, q: s.update(y, r, logits=q), fullgraph=True)
    gen = torch.Generator().manual_seed(0)
    for i in range(6):
        y = torch.randn(BATCH, generator=gen) * 10 ** (i % 3) + 5 * i
        r = torch.randn(BATCH, generator=gen)
        q = torch.randn(BATCH, 51, generator=gen)
        eager.update(y, r, logits=q)
        step(compiled_support, y, r, q)
    for key, value in eager.state_dict().items():
        torch.testing.assert_close(compiled_support.state_dict()[key], value, rtol=1e-4, atol=1e-4)


@pytest.mark.parametrize("name", sorted(LEARNED))
def test_float32_and_float64_agree(name):
    single, double = LEARNED[name](), LEARNED[name]().double()
    gen = torch.Generator().manual_seed(0)
    for _ in range(20):
        y = torch.rand(BATCH, generator=gen, dtype=torch.float64) * 300 - 100
        single.update(y.float())
        double.update(y)
    assert double.lower.dtype == torch.float64 and single.lower.dtype == torch.float32
    torch.testing.assert_close(single.edges.double(), double.edges, rtol=1e-4, atol=1e-3)


@pytest.mark.parametrize(
    "kwargs,message",
    [
        (dict(coverage=0.5), r"coverage must lie in \(0.5, 1\)"),
        (dict(coverage=1.0), r"coverage must lie in \(0.5, 1\)"),
        (dict(grow_rate=0.0), r"grow_rate must lie in \(0, 1\]"),
        (dict(shrink_rate=1.5), r"shrink_rate must lie in \(0, 1\]"),
        (dict(shrink_slack=1.0), r"shrink_slack must lie in \(0, 1\)"),
        (dict(patience=0), "patience must be an integer >= 1"),
        (dict(num_bins=3), r"num_bins=3 leaves no room for the margin"),
        (dict(initial="auto"), r"initial must be one of \('interval', 'first_batch'\)"),
    ],
)
def test_two_sided_bad_arguments(kwargs, message):
    with pytest.raises(ValueError, match=message):
        TwoSidedAdaptiveSupport(**kwargs)


@pytest.mark.parametrize(
    "kwargs,message",
    [
        (dict(alpha=0.0), "alpha must be > 0"),
        (dict(epsilon=0.0), r"epsilon must lie in \(0, 1\)"),
        (dict(dual_lr=-1.0), "dual_lr must be > 0"),
        (dict(initial_lambda=-1.0), "initial_lambda must be >= 0"),
        (dict(encoding="two_hot"), "encoding must be 'hl_gauss' for DySELSupport"),
    ],
)
def test_dysel_bad_arguments(kwargs, message):
    with pytest.raises(ValueError, match=message):
        DySELSupport(**kwargs)


def _gap_in_bins(support: TwoSidedAdaptiveSupport, target: Tensor) -> Tensor:
    # bins between each end and the batch's extreme beyond it: [lower side, upper side]
    lo, hi = support.v_min, support.v_max
    width = (hi - lo) / support.num_bins
    return torch.stack([target.min() - lo, hi - target.max()]) / width


@pytest.mark.parametrize("seed", range(3))
def test_an_end_that_grows_alone_leaves_its_extreme_margin_bins_inside(seed):
    """The docstring's promise for a growth (``grow_rate=1``): the extreme target ends
    ``margin`` bins inside the new edge, whether the other end stands still or is shrinking
    (it moves only ``shrink_rate`` of its way: the growth must be solved against where it
    actually goes). A stream of wide batches, then narrow ones that start shrinks, with
    outliers on one side at a time."""
    gen = torch.Generator().manual_seed(seed)
    support = TwoSidedAdaptiveSupport(-1.0, 1.0, 51, patience=2)
    checked = {"still": 0, "shrinking": 0}
    for step in range(800):
        y = torch.rand(64, generator=gen) * 10 - 5
        if step < 5:
            y = y * 1000
        if step > 50 and step % 37 == 0:  # one outlier beyond one end at a time
            sign = (-1) ** (step // 37)
            end = support.v_max if sign > 0 else -support.v_min
            y[0] = sign * 1.2 * end
        grows, shrinking = support.num_grow_steps.clone(), support.shrinking.clone()
        support.update(y)
        grew = support.num_grow_steps > grows
        if grew.sum() != 1:
            continue
        side = int(grew.nonzero())
        other = 1 - side
        gap = _gap_in_bins(support, y)[side]
        torch.testing.assert_close(gap, torch.tensor(support.margin), rtol=1e-3, atol=1e-3)
        checked["shrinking" if shrinking[other] else "still"] += 1
    assert checked["shrinking"] > 0 and checked["still"] > 0  # both cases met


def test_dysel_gradient_on_a_symmetric_interval_splits_the_width_term_as_autograd():
    # |v_min| == |v_max| (the defaults' start): max's subgradient is split evenly, not given
    # to the lower end alone (which moved v_min only on the first update)
    support = DySELSupport(-10.0, 10.0, num_bins=32).double()
    target = torch.linspace(-10.15, 10.15, 64, dtype=torch.float64)
    logits = torch.randn(64, 32, dtype=torch.float64, generator=torch.Generator().manual_seed(0))
    lower = torch.tensor(-10.0, dtype=torch.float64, requires_grad=True)
    upper = torch.tensor(10.0, dtype=torch.float64, requires_grad=True)
    objective = _dysel_objective(support, target, logits, lower, upper, 0.7)
    expected = torch.stack(torch.autograd.grad(objective, [lower, upper]))
    grads, _ = support.support_grad(target, logits)
    torch.testing.assert_close(grads[0] + grads[1] + 0.7 * grads[2], expected, rtol=1e-6,
                               atol=1e-9)
