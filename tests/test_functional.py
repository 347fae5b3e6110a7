"""The histogram math against independent computations of the same formulas."""

from __future__ import annotations

import math

import numpy as np
import pytest
import torch
from hypothesis import assume, given, settings
from hypothesis import strategies as st
from scipy.stats import norm
from torch import Tensor

from torchrl_ahl import functional as F

SETTINGS = settings(max_examples=150, deadline=None, derandomize=True)  # same cases in CI


def reference_hl_gauss(y: float, edges: np.ndarray, sigma: float) -> np.ndarray:
    """REFERENCE.md section 2, in float64 with scipy's normal CDF; tail differences use the
    survival function above the mean so the reference itself stays exact."""
    cdf = norm.cdf(edges, loc=y, scale=sigma)
    sf = norm.sf(edges, loc=y, scale=sigma)
    mid = 0.5 * (edges[1:] + edges[:-1])
    mass = np.where(mid > y, sf[:-1] - sf[1:], cdf[1:] - cdf[:-1])
    return mass / mass.sum()


@st.composite
def supports_and_targets(draw, min_ratio=0.25, max_ratio=3.0, inside_sigmas=None):
    v_min = draw(st.floats(-1e4, 1e4))
    width = draw(st.floats(1e-2, 1e4))
    num_bins = draw(st.integers(8, 128))
    ratio = draw(st.floats(min_ratio, max_ratio))
    edges = np.linspace(v_min, v_min + width, num_bins + 1)
    sigma = ratio * width / num_bins
    if inside_sigmas is None:
        y = draw(st.floats(v_min - 3 * sigma, v_min + width + 3 * sigma))
    else:
        lo, hi = v_min + inside_sigmas * sigma, v_min + width - inside_sigmas * sigma
        assume(hi > lo)  # the support must be wider than 2 * inside_sigmas sigmas
        y = lo + (hi - lo) * draw(st.floats(0.0, 1.0))
    return y, edges, sigma


@SETTINGS
@given(supports_and_targets())
def test_hl_gauss_probs_are_a_distribution(case):
    y, edges, sigma = case
    p = F.hl_gauss_probs(torch.tensor(y), torch.tensor(edges, dtype=torch.float32), sigma)
    assert p.shape == (len(edges) - 1,)
    assert (p >= 0).all()
    assert abs(p.sum().item() - 1.0) < 1e-5


def test_hl_gauss_stays_a_distribution_when_bins_are_a_few_ulps_wide():
    """Float32 edges 2.3e-4 apart at -4096 (the float32 spacing there is 4.9e-4), target just
    beyond 8 sigmas below: rounding put it past every edge's clip and gave 0 / 0 (a case
    Hypothesis found); the encoding must still be a distribution with its mass at the bottom."""
    edges = torch.tensor(np.linspace(-4096.79361631, -4096.78361631, 45), dtype=torch.float32)
    p = F.hl_gauss_probs(torch.tensor(-4096.793786762534), edges, 5.681818181818182e-05)
    assert torch.isfinite(p).all() and (p >= 0).all()
    assert abs(p.sum().item() - 1.0) < 1e-5
    assert p[:2].sum().item() > 0.99  # the two lowest bins (equal edges in float32 share it)


@SETTINGS
@given(supports_and_targets())
def test_hl_gauss_matches_float64_scipy_reference(case):
    y, edges, sigma = case
    expected = reference_hl_gauss(y, edges, sigma)
    got64 = F.hl_gauss_probs(torch.tensor(y, dtype=torch.float64), torch.tensor(edges), sigma)
    np.testing.assert_allclose(got64.numpy(), expected, atol=1e-10)
    # float32: against the reference on the same (float32-rounded) inputs
    y32, edges32 = np.float32(y), edges.astype(np.float32)
    sigma32 = np.float32(sigma)
    expected32 = reference_hl_gauss(float(y32), edges32.astype(np.float64), float(sigma32))
    got32 = F.hl_gauss_probs(torch.tensor(y32), torch.from_numpy(edges32), torch.tensor(sigma32))
    assert got32.dtype == torch.float32
    np.testing.assert_allclose(got32.double().numpy(), expected32, atol=1e-6)


def test_hl_gauss_hand_worked_example_with_math_erf():
    # edges [-1, 0, 1], sigma 1, target 0.5: masses Phi(-0.5) - Phi(-1.5) and Phi(0.5) - Phi(-0.5)
    def phi(x):
        return 0.5 * (1 + math.erf(x / math.sqrt(2)))

    m1, m2 = phi(-0.5) - phi(-1.5), phi(0.5) - phi(-0.5)
    p = F.hl_gauss_probs(
        torch.tensor(0.5, dtype=torch.float64),
        torch.tensor([-1.0, 0.0, 1.0], dtype=torch.float64),
        1.0,
    )
    assert p.tolist() == pytest.approx([m1 / (m1 + m2), m2 / (m1 + m2)], abs=1e-12)
    # a target in the middle of a symmetric support splits evenly
    p = F.hl_gauss_probs(torch.tensor(0.0), torch.tensor([-1.0, 0.0, 1.0]), 1.0)
    assert p.tolist() == pytest.approx([0.5, 0.5], abs=1e-7)


@SETTINGS
@given(supports_and_targets(min_ratio=0.5, max_ratio=2.0, inside_sigmas=3.0))
def test_decoded_value_inside_support_is_within_one_percent_of_a_bin(case):
    """Bound from the formulas themselves: for sigma_ratio r the discretisation error of the
    centres is at most (w / pi) exp(-2 pi^2 r^2) (Poisson summation; 0.0023 w at r = 0.5) and a
    3-sigma truncation shifts the mean by sigma phi(3) / Phi(3) = 0.0044 r w (0.009 w at r = 2)."""
    y, edges, sigma = case
    width = (edges[-1] - edges[0]) / (len(edges) - 1)
    edges_t = torch.tensor(edges)
    target = torch.tensor(y, dtype=torch.float64)
    probs = F.hl_gauss_probs(target, edges_t, sigma)
    centres = F.bin_centres(edges_t)
    err = F.projection_error(probs, centres, target)
    assert abs(err.item()) < 0.01 * width
    decoded = F.expected_value(probs.log(), centres)
    assert abs(decoded.item() - y) < 0.01 * width


def test_far_targets_are_finite_with_finite_gradients():
    edges = torch.linspace(-1.0, 1.0, 52, requires_grad=True)
    sigma = torch.tensor(0.75 * 2 / 51, requires_grad=True)
    for y in (1e6, -1e6, 1e3, 1.5):
        target = torch.tensor(y)
        p = F.hl_gauss_probs(target, edges, sigma)
        assert torch.isfinite(p).all() and abs(p.sum().item() - 1) < 1e-6
        # all the mass is in the edge bin nearest the target: the exact formula's limit
        edge_bin = p[-1] if y > 0 else p[0]
        assert edge_bin > 0.999
        err = F.projection_error(p, F.bin_centres(edges), target)
        assert torch.isfinite(err)
        grad_edges, grad_sigma = torch.autograd.grad(err.pow(2), (edges, sigma))
        assert torch.isfinite(grad_edges).all() and torch.isfinite(grad_sigma)
        # widening the support reduces |eps|: the gradient pushes the nearer edge outwards
        nearer = grad_edges[-1] if y > 0 else -grad_edges[0]
        assert nearer < 0


def test_gradients_match_finite_differences():
    edges = torch.linspace(-2.0, 3.0, 12, dtype=torch.float64, requires_grad=True)
    sigma = torch.tensor(0.4, dtype=torch.float64, requires_grad=True)
    targets = torch.tensor([-2.5, -1.0, 0.0, 0.4, 2.9, 3.5], dtype=torch.float64)
    assert torch.autograd.gradcheck(lambda e, s: F.hl_gauss_probs(targets, e, s), (edges, sigma))
    # a target exactly on an edge (common: terminal transitions with zero reward)
    on_edge = torch.tensor([0.0], dtype=torch.float64)
    sym = torch.linspace(-1.0, 1.0, 5, dtype=torch.float64, requires_grad=True)
    assert torch.autograd.gradcheck(lambda e, s: F.hl_gauss_probs(on_edge, e, s), (sym, sigma))


def test_batched_shapes_dtype_and_broadcasting():
    targets = torch.randn(4, 3, dtype=torch.float64)
    edges = torch.linspace(-3, 3, 11, dtype=torch.float64)
    p = F.hl_gauss_probs(targets, edges, 0.45)
    assert p.shape == (4, 3, 10) and p.dtype == torch.float64
    # a per-target sigma and per-row edges broadcast like the scalar case
    p_sigma = F.hl_gauss_probs(targets, edges, torch.full((4, 3), 0.45, dtype=torch.float64))
    torch.testing.assert_close(p_sigma, p)
    p_rows = F.hl_gauss_probs(targets, edges.expand(4, 3, 11), 0.45)
    torch.testing.assert_close(p_rows, p)
    half = F.hl_gauss_probs(targets.half(), edges.half(), 0.45)
    assert half.dtype == torch.float16 and torch.isfinite(half).all()
    # each element is encoded independently of the others in the batch
    torch.testing.assert_close(p[2, 1], F.hl_gauss_probs(targets[2, 1], edges, 0.45))


def test_truncated_mass_matches_scipy():
    edges = torch.linspace(-1, 1, 21, dtype=torch.float64)
    for y in (-5.0, -1.02, 0.0, 0.99, 1.0, 3.0):
        expected = norm.cdf(-1, loc=y, scale=0.1) + norm.sf(1, loc=y, scale=0.1)
        got = F.truncated_mass(torch.tensor(y, dtype=torch.float64), edges, 0.1)
        assert got.item() == pytest.approx(expected, rel=1e-9, abs=1e-15)


@SETTINGS
@given(st.lists(st.floats(-50, 50), min_size=2, max_size=40, unique=True), st.floats(-60, 60))
def test_two_hot_interpolates_exactly(centres, y):
    centres = torch.tensor(sorted(centres), dtype=torch.float64)
    assume(not (centres.diff() < 1e-6).any())  # near-duplicate centres: drawn again, not passed
    target = torch.tensor(y, dtype=torch.float64)
    p = F.two_hot_probs(target, centres)
    assert (p >= 0).all() and p.sum().item() == pytest.approx(1.0, abs=1e-12)
    assert (p > 0).sum() <= 2
    clipped = min(max(y, centres[0].item()), centres[-1].item())
    assert (p * centres).sum().item() == pytest.approx(clipped, abs=1e-9)
    err = F.projection_error(p, centres, target)
    assert err.item() == pytest.approx(clipped - y, abs=1e-9)


def test_two_hot_hand_worked():
    p = F.two_hot_probs(torch.tensor([2.0, 0.25, -4.0]), torch.tensor([0.0, 1.0, 3.0]))
    torch.testing.assert_close(
        p, torch.tensor([[0.0, 0.5, 0.5], [0.75, 0.25, 0.0], [1.0, 0.0, 0.0]])
    )


def test_expected_value_and_symlog():
    logits = torch.tensor([[0.0, 0.0], [math.log(3.0), 0.0]])
    centres = torch.tensor([-1.0, 1.0])
    torch.testing.assert_close(F.expected_value(logits, centres), torch.tensor([0.0, -0.5]))
    x = torch.tensor([-1e3, -1.0, 0.0, 0.5, 20.0], dtype=torch.float64)
    torch.testing.assert_close(F.symexp(F.symlog(x)), x)
    assert F.symlog(torch.tensor(math.e - 1)).item() == pytest.approx(1.0)


def test_symlog_and_symexp_have_their_derivatives_at_zero_too():
    """``d symlog / dx = 1 / (1 + |x|)`` and ``d symexp / dx = exp(|x|)``, at 0 and -0.0 too
    (1, where ``sign(x) f(|x|)`` differentiated by autograd gives 0); values keep the sign of
    zero and NaN, and infinities map to themselves."""
    x = torch.tensor([-2.0, -0.0, 0.0, 0.5, 3.0], dtype=torch.float64, requires_grad=True)
    (grad,) = torch.autograd.grad(F.symlog(x).sum(), x)
    torch.testing.assert_close(grad, 1.0 / (1.0 + x.detach().abs()))
    (grad,) = torch.autograd.grad(F.symexp(x).sum(), x)
    torch.testing.assert_close(grad, x.detach().abs().exp())
    special = torch.tensor([-0.0, float("inf"), -float("inf"), float("nan")])
    for f in (F.symlog, F.symexp):
        out = f(special)
        assert math.copysign(1.0, out[0].item()) == -1.0 and out[0].item() == 0.0
        assert out[1].item() == math.inf and out[2].item() == -math.inf and out[3].isnan()


def test_a_symlog_critic_decoding_zero_passes_gradients_to_its_logits():
    """Equal logits on a symmetric symlog support decode to exactly 0; the gradient of the
    decoded value is still ``symexp'(0) * p_i (c_i - E) = c_i / m`` (it was 0 everywhere)."""
    from torchrl_ahl import FixedSupport

    support = FixedSupport(-3.0, 3.0, 4, symlog=True)
    logits = torch.zeros(4, requires_grad=True)
    value = support.decode(logits)
    assert value.item() == 0.0
    (grad,) = torch.autograd.grad(value, logits)
    torch.testing.assert_close(grad, support.centres / 4)


def test_matrix_vector_paths_promote_mixed_dtypes_like_the_broadcast_ones():
    """One 1-D support for every row (a matrix-vector product, which does not promote) gives
    what the elementwise form gives for the same inputs in both dtype orders."""
    logits = torch.randn(3, 5)
    for probs, centres in (
        (logits, torch.linspace(-1.0, 1.0, 5, dtype=torch.float64)),
        (logits.double(), torch.linspace(-1.0, 1.0, 5)),
    ):
        expected = (torch.softmax(probs, -1) * centres.expand(3, 5)).sum(-1)
        got = F.expected_value(probs, centres)
        assert got.dtype == torch.float64
        torch.testing.assert_close(got, expected)
        p = torch.softmax(probs, -1)
        target = torch.zeros(3)
        expected = (p * centres.expand(3, 5)).sum(-1) - target
        torch.testing.assert_close(F.projection_error(p, centres, target), expected)


def test_encoding_compiles_fullgraph():
    compiled = torch.compile(F.hl_gauss_probs, fullgraph=True, dynamic=False)
    targets = torch.tensor([-3.0, 0.1, 2.0, 1e6])
    edges = torch.linspace(-2.0, 2.0, 17)
    torch.testing.assert_close(
        compiled(targets, edges, torch.tensor(0.2)),
        F.hl_gauss_probs(targets, edges, torch.tensor(0.2)),
    )
    two_hot = torch.compile(F.two_hot_probs, fullgraph=True, dynamic=False)
    torch.testing.assert_close(
        two_hot(targets, F.bin_centres(edges)), F.two_hot_probs(targets, F.bin_centres(edges))
    )


def _uniform_case(case):
    """A Hypothesis case of equal bins as ``(v_min, v_max, num_bins, sigma_ratio)``."""
    y, edges, sigma = case
    num_bins = len(edges) - 1
    return y, edges[0], edges[-1], num_bins, sigma * num_bins / (edges[-1] - edges[0])


@SETTINGS
@given(supports_and_targets())
def test_hl_gauss_uniform_matches_float64_scipy_reference(case):
    """The equal-bins encoding (standardised edges from the midpoint) gives the general
    formula's probabilities: scipy's normal CDF in float64, to 1e-10 in float64.

    In float32, against exactly equal bins of the float32 ends, the error is bounded from the
    roundings: the midpoint ``c`` is rounded by half an ulp (``eps |c| / (sqrt(2) sigma)`` in
    standardised units), and ``(c - y) k + g_j`` by a few ulps of terms at most ``reach = m /
    (2 sqrt(2) r) + 5.7`` in size (the clamp): ``dz <= eps (|c| / (sqrt(2) sigma) + 4 reach)``.
    The density of ``erf`` is at most ``2 / sqrt(pi)``, so twice a bin's mass moves by at most
    ``(4 / sqrt(pi)) dz`` and, after the normalisation by ``Z``, a probability by at most
    ``(4 / sqrt(pi)) dz / Z``."""
    y, v_min, v_max, m, ratio = _uniform_case(case)
    expected = reference_hl_gauss(y, np.linspace(v_min, v_max, m + 1), ratio * (v_max - v_min) / m)
    y64 = torch.tensor(y, dtype=torch.float64)
    got64 = F.hl_gauss_probs_uniform(y64, torch.tensor(v_min, dtype=torch.float64), v_max, m, ratio)
    np.testing.assert_allclose(got64.numpy(), expected, atol=1e-10)
    lo32, hi32, y32 = np.float32(v_min), np.float32(v_max), np.float32(y)
    lo, hi, yy = float(lo32), float(hi32), float(y32)
    sigma = ratio * (hi - lo) / m
    expected32 = reference_hl_gauss(yy, np.linspace(lo, hi, m + 1), sigma)
    got32 = F.hl_gauss_probs_uniform(torch.tensor(y32), torch.tensor(lo32), hi32, m, ratio)
    assert got32.dtype == torch.float32
    eps = float(np.finfo(np.float32).eps)
    reach = m / (2 * math.sqrt(2) * ratio) + 5.7
    dz = eps * (abs(lo + hi) / 2 / (math.sqrt(2) * sigma) + 4 * reach)
    total = norm.cdf(hi, yy, sigma) - norm.cdf(lo, yy, sigma)
    bound = 1e-6 + 4 / math.sqrt(math.pi) * dz / total
    np.testing.assert_allclose(got32.double().numpy(), expected32, atol=bound)


def test_hl_gauss_uniform_far_targets_and_gradients():
    """Far targets: all the mass in the nearest edge bin (the general encoding's clip at 8
    sigmas), finite for infinite targets; gradients with respect to the interval agree with
    finite differences, and with the general encoding's through linspace edges."""
    lower = torch.tensor(-1.0, dtype=torch.float64, requires_grad=True)
    upper = torch.tensor(2.0, dtype=torch.float64, requires_grad=True)
    far = torch.tensor([1e12, -1e12, float("inf"), -float("inf"), 1e3], dtype=torch.float64)
    p = F.hl_gauss_probs_uniform(far, lower, upper, 30)
    assert torch.isfinite(p).all()
    torch.testing.assert_close(
        p[:, -1], torch.tensor([1.0, 0.0, 1.0, 0.0, 1.0]).double(), atol=1e-4, rtol=0
    )
    targets = torch.tensor([-2.5, -1.0, 0.0, 0.4, 1.9, 3.5], dtype=torch.float64)
    assert torch.autograd.gradcheck(
        lambda lo, hi: F.hl_gauss_probs_uniform(targets, lo, hi, 12, 0.6), (lower, upper)
    )
    unit = torch.linspace(0.0, 1.0, 13, dtype=torch.float64)

    def general(lo, hi):
        return F.hl_gauss_probs(targets, lo + (hi - lo) * unit, 0.6 * (hi - lo) / 12)

    for a, b in zip(
        torch.autograd.grad(
            F.hl_gauss_probs_uniform(targets, lower, upper, 12, 0.6).pow(2).sum(), (lower, upper)
        ),
        torch.autograd.grad(general(lower, upper).pow(2).sum(), (lower, upper)),
        strict=True,
    ):
        torch.testing.assert_close(a, b)


def test_gaussian_bin_mass_against_erf_differences():
    """Twice the mass of each bin is ``erf(z_{i+1}) - erf(z_i)`` (float64, where that difference
    is exact enough), across the mean, on one side of it, and with an edge exactly at it."""
    for z in (
        torch.linspace(-3.0, 2.0, 11),
        torch.linspace(0.5, 4.0, 8),
        torch.linspace(-4.0, -0.5, 8),
        torch.tensor([-1.0, 0.0, 1.0]),
    ):
        z = z.double()
        expected = torch.erf(z[1:]) - torch.erf(z[:-1])
        torch.testing.assert_close(F.gaussian_bin_mass(z), expected, rtol=1e-12, atol=1e-15)


@pytest.mark.parametrize("dtype", [torch.float32, torch.float64])
def test_finite_checks_match_torch_isfinite(dtype):
    info = torch.finfo(dtype)
    x = torch.tensor(
        [0.0, -0.0, 1.5, -info.max, info.max, info.tiny / 4]
        + [float("nan"), float("inf"), -float("inf")],
        dtype=dtype,
    )
    assert torch.equal(F._finite(x), torch.isfinite(x))
    for i in range(len(x)):  # one element at a time among finite ones: the sum must not overflow
        batch = torch.cat([torch.full((7,), info.max, dtype=dtype), x[i : i + 1]])
        assert F._all_finite(batch).item() == torch.isfinite(batch).all().item(), x[i]
    assert F._all_finite(torch.empty(0, dtype=dtype)).item()


@pytest.mark.parametrize(("num_bins", "ratio"), [(11, 5.0), (51, 2.0), (51, 0.75), (101, 3.0)])
@pytest.mark.parametrize("sigmas_out", [6.5, 7.5, 7.99])
@pytest.mark.parametrize("side", [-1.0, 1.0])
@pytest.mark.parametrize("dtype", [torch.float64, torch.float32])
def test_targets_up_to_8_sigmas_outside_keep_their_whole_histogram(
    num_bins, ratio, sigmas_out, side, dtype
):
    """Up to 8 sigmas outside the support the encoding is the exact formula's, the far bins
    included. There Z is itself a tail (1e-15), so a bin's share is a ratio of tails: the
    reference takes each edge's tail on the target's side with math.erfc (exact in float64
    however far out), ``p_j = (T_j - T_{j+1}) / (T_0 - T_m)`` ordered from the nearest edge."""
    lo, hi = -1.0, 1.0
    width = (hi - lo) / num_bins
    y = (hi if side > 0 else lo) + side * sigmas_out * ratio * width
    sigma = ratio * width
    edges = [lo + j * width for j in range(num_bins + 1)]
    # tail of the Gaussian beyond each edge, away from the target (the target lies outside)
    tails = [0.5 * math.erfc(side * (y - e) / (math.sqrt(2) * sigma)) for e in edges]
    masses = [abs(tails[j] - tails[j + 1]) for j in range(num_bins)]
    expected = np.array(masses) / sum(masses)
    if dtype == torch.float64:
        got = F.hl_gauss_probs_uniform(torch.tensor(y, dtype=dtype), lo, hi, num_bins, ratio)
        np.testing.assert_allclose(got.numpy(), expected, rtol=1e-9, atol=1e-15)
        return
    # float32, on the float32 target, every probability to a relative bound from the roundings:
    # the standardised edges z_j = z_c + g_j are off by dz <= 4 eps reach (as in the test of
    # equal bins above; reach = m / (2 sqrt(2) r) + 5.7), a tail erfc(z) moves relatively by
    # at most (2 z + 1) dz <= 19 dz for z <= _z_max(float32) = 9, plus 2 ulps of its own; a
    # bin's mass (two tails) and its share of Z each at most double that. Bins beyond the
    # float32 clip hold less than erfc(9) / erfc(5.66) of Z (the absolute tolerance).
    y = float(np.float32(y))
    tails = [0.5 * math.erfc(side * (y - e) / (math.sqrt(2) * sigma)) for e in edges]
    masses = [abs(tails[j] - tails[j + 1]) for j in range(num_bins)]
    expected = np.array(masses) / sum(masses)
    got = F.hl_gauss_probs_uniform(torch.tensor(y, dtype=dtype), lo, hi, num_bins, ratio)
    eps = float(np.finfo(np.float32).eps)
    reach = num_bins / (2 * math.sqrt(2) * ratio) + 5.7
    rtol = 4 * (19 * 4 * eps * reach + 2 * eps)
    atol = math.erfc(F._z_max(dtype)) / math.erfc(F._FAR_SIGMAS / math.sqrt(2))
    np.testing.assert_allclose(got.double().numpy(), expected, rtol=rtol, atol=atol)


def test_float_ends_of_a_float64_target_are_made_in_float64():
    # the ends given as Python floats used to become float32 tensors: 1000.1 in float32 is
    # 1000.0999755859375, a shift of 2.4e-5 on bins 0.01 wide (an error of 5.9e-4 in p)
    y = 1000.1234567
    edges = np.linspace(1000.1, 1000.2, 11)
    cdf = norm.cdf(edges, y, 0.75 * 0.01)
    expected = np.diff(cdf) / (cdf[-1] - cdf[0])
    target = torch.tensor([y], dtype=torch.float64)
    for v_min in (1000.1, torch.tensor(1000.1, dtype=torch.float64)):
        p = F.hl_gauss_probs_uniform(target, v_min, 1000.2, 10)
        assert p.dtype == torch.float64
        np.testing.assert_allclose(p.numpy()[0], expected, atol=1e-10)


def test_integer_inputs_give_float_probabilities():
    # the output dtype is the inputs' promoted one, but never an integer one
    ints = F.hl_gauss_probs(torch.tensor(0), torch.tensor([-1, 0, 1]), 1.0)
    floats = F.hl_gauss_probs(torch.tensor(0.0), torch.tensor([-1.0, 0.0, 1.0]), 1.0)
    assert ints.dtype == torch.float32 and torch.equal(ints, floats)
    assert torch.allclose(ints, torch.tensor([0.5, 0.5]))
    mass = F.truncated_mass(torch.tensor(3), torch.arange(-2, 3), 1.0)
    assert mass.dtype == torch.float32
    assert mass.item() == pytest.approx(norm.cdf(1.0) + norm.cdf(-5.0), rel=1e-6)
    uniform = F.hl_gauss_probs_uniform(torch.tensor(0), -1, 1, 4)
    assert uniform.dtype == torch.float32 and uniform.sum().item() == pytest.approx(1.0)


@pytest.mark.parametrize(
    "call,message",
    [
        (lambda: F.hl_gauss_probs(torch.tensor(4.0), torch.tensor([-1.0, 0.0, 1.0]), -0.1),
         "sigma must be a finite number > 0, got -0.1"),
        (lambda: F.hl_gauss_probs(torch.tensor(0.0), torch.tensor([-1.0, 0.0, 1.0]), 0.0),
         "sigma must be a finite number > 0, got 0.0"),
        (lambda: F.truncated_mass(torch.tensor(0.0), torch.tensor([-1.0, 1.0]), float("nan")),
         "sigma must be a finite number > 0, got nan"),
        (lambda: F.hl_gauss_probs_uniform(torch.tensor(0.0), 1.0, -1.0, 5),
         "v_min=1.0 must be below v_max=-1.0"),
        (lambda: F.hl_gauss_probs_uniform(torch.tensor(0.9), 1.0, 1.0, 5),
         "v_min=1.0 must be below v_max=1.0"),
        (lambda: F.hl_gauss_probs_uniform(torch.tensor(0.0), -1.0, 1.0, 0),
         "num_bins must be an integer >= 1, got 0"),
        (lambda: F.hl_gauss_probs_uniform(torch.tensor(0.0), -1.0, 1.0, 5, -0.5),
         "sigma_ratio must be a finite number > 0, got -0.5"),
    ],
)
def test_invalid_scalar_arguments_are_refused(call, message):
    # Python numbers are checked (for free); tensors are not (that would sync with the device)
    with pytest.raises(ValueError, match=message.replace("(", r"\(")):
        call()


def test_float32_edge_clip_keeps_tails_normal_and_moves_nothing_representable():
    """Float32 standardised edges are clipped at ``_z_max(float32)``: there ``erfc(z)`` and
    ``exp(-z^2)`` (the tails and densities of the encoding and of the support's gradients) are
    still normal floats, whose CPU kernels take the fast path, and a clipped edge moves a bin's
    mass relative to the smallest normaliser the encoding meets (a target 8 sigmas out, nearest
    edge at 8 / sqrt(2)) by less than float32's rounding. Float64 keeps the wider clip."""
    zmax = F._z_max(torch.float32)
    z = torch.tensor(zmax, dtype=torch.float32)
    tiny = torch.finfo(torch.float32).tiny
    assert torch.erfc(z).item() >= tiny and torch.exp(-z * z).item() >= tiny
    smallest_normaliser = math.erfc(F._FAR_SIGMAS / math.sqrt(2.0))
    assert math.erfc(zmax) / smallest_normaliser < torch.finfo(torch.float32).eps / 2
    assert F._z_max(torch.float64) == F._Z_MAX > zmax


@pytest.mark.parametrize("sigmas_out", [-7.9, -5.0, 0.0, 3.0, 6.5, 7.9])
@pytest.mark.parametrize("num_bins", [51, 101])
def test_float32_encoding_is_that_of_the_wide_clip(monkeypatch, sigmas_out, num_bins):
    """Targets from inside the support to just under 8 sigmas beyond an end (where the
    normaliser ``Z`` is about 1e-15 and every probability is a ratio of tails): the float32
    encoding with the float32 clip equals the one with float64's wider clip to one float32 ulp
    of the largest probability, from the midpoint formula and from the general one."""
    ratio, lo, hi = 0.75, -10.0, 10.0
    sigma = ratio * (hi - lo) / num_bins
    y = 1.234 if sigmas_out == 0.0 else (hi if sigmas_out > 0 else lo) + sigmas_out * sigma
    target = torch.tensor(y, dtype=torch.float32)
    edges = torch.linspace(lo, hi, num_bins + 1)

    def both() -> list[Tensor]:
        return [
            F.hl_gauss_probs_uniform(target, lo, hi, num_bins, ratio),
            F.hl_gauss_probs(target, edges, sigma),
        ]

    got = both()
    monkeypatch.setattr(F, "_Z_MAX_F32", F._Z_MAX)
    for new, wide in zip(got, both(), strict=True):
        assert new.dtype == torch.float32
        ulp = torch.finfo(torch.float32).eps * wide.max().item()
        torch.testing.assert_close(new, wide, rtol=0.0, atol=ulp)
