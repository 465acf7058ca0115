"""Exact expectiles: hand tables pin the direction, brute-force roots agree to 1e-12, errors."""

from __future__ import annotations

import itertools

import numpy as np
import pytest
import scipy.optimize
from hypothesis import given, settings
from hypothesis import strategies as st

from exactrl.errors import InvalidInputError
from exactrl.expectile import expectile, expectile_loss, expectile_weights, mixed_expectile

#: Closed form vs a bracketing root finder run to machine precision, values of size <= 10:
#: both are within a few ulps of 10 of the root.
BRUTE_ATOL = 1e-12
#: A bounded scalar minimizer of the (flat-bottomed) loss locates its minimizer to ~sqrt(eps).
MINIMIZE_ATOL = 1e-7

EXAMPLES = settings(max_examples=30, deadline=None)


def foc(m, values, weights, taus):
    """The first-order condition sum_i w_i |tau_i - 1{q_i < m}| (q_i - m), written out."""
    return sum(
        w * abs(t - (1.0 if q < m else 0.0)) * (q - m)
        for q, w, t in zip(values, weights, taus, strict=True)
        if w > 0
    )


def brute_root(values, weights, taus):
    """Oracle: brentq on the FOC over [min, max] of the positive-weight atoms."""
    support = [q for q, w in zip(values, weights, strict=True) if w > 0]
    low, high = min(support), max(support)
    if high - low == 0.0:
        return low
    return scipy.optimize.brentq(
        foc, low, high, args=(values, weights, taus), xtol=1e-15, rtol=4 * np.finfo(float).eps
    )


# Hand-derived table: (values, weights, tau, expectile, derivation).
TABLE = [
    ([0.0, 1.0], [1, 1], 0.9, 0.9, "on (0,1): 0.1(0-m) + 0.9(1-m) = 0"),
    ([0.0, 1.0], [1, 1], 0.5, 0.5, "the mean"),
    ([0.0, 1.0], [1, 1], 0.1, 0.1, "0.9(0-m) + 0.1(1-m) = 0"),
    ([0.0, 1.0, 2.0], [1, 1, 1], 0.9, 1.9 / 1.1, "on (1,2): 0.1(0-m)+0.1(1-m)+0.9(2-m)=0"),
    ([0.0, 1.0, 2.0], [1, 1, 1], 0.1, 2 - 1.9 / 1.1, "mirror image of the row above"),
    ([0.0, 10.0], [0.75, 0.25], 0.5, 2.5, "the mean"),
    ([0.0, 10.0], [0.75, 0.25], 0.8, 2.0 / 0.35, "0.75*0.2(0-m) + 0.25*0.8(10-m) = 0"),
    ([3.0, 3.0, 3.0], [1, 2, 3], 0.7, 3.0, "a point mass"),
    ([-1.0], [5.0], 0.2, -1.0, "one atom"),
]


@pytest.mark.parametrize("values, weights, tau, expected, why", TABLE)
def test_hand_table(values, weights, tau, expected, why):
    """Known answers derived by hand (the last column says how)."""
    assert float(expectile(values, weights, tau)) == pytest.approx(expected, abs=1e-15)


def test_direction_is_pinned():
    """tau -> 1 tends to the maximum, tau -> 0 to the minimum, 0.5 is the mean."""
    values, weights = [0.0, 1.0, 2.0], [1.0, 1.0, 1.0]
    eps = 1e-9
    # On (1, 2): m = (eps*0 + eps*1 + (1-eps)*2) / (2 eps + 1 - eps) = 2 - 3 eps + O(eps^2).
    assert float(expectile(values, weights, 1 - eps)) == pytest.approx(2 - 3 * eps, abs=1e-15)
    assert float(expectile(values, weights, eps)) == pytest.approx(3 * eps, abs=1e-15)
    assert float(expectile(values, weights, 0.5)) == 1.0
    # The loss: a positive residual (atom above the estimate) is weighted by tau.
    np.testing.assert_allclose(expectile_loss([1.0, -1.0, 0.0, -2.0], 0.9), [0.9, 0.1, 0.0, 0.4])


def test_mixed_table():
    """Per-atom levels, by hand: the root on (0, 1) of w0 (1 - t0)(0 - m) + w1 t1 (1 - m) = 0."""
    # t = (0.1, 0.9): 0.9(0-m) + 0.9(1-m) = 0, m = 1/2.
    assert float(mixed_expectile([0.0, 1.0], [1, 1], [0.1, 0.9])) == pytest.approx(0.5, abs=1e-15)
    # EIQL's example: in-sample atom 0 at tau 0.9, out-of-sample atom 1 at tau' 0.5, p = 1/2.
    m = float(mixed_expectile([0.0, 1.0], [0.5, 0.5], [0.9, 0.5]))
    assert m == pytest.approx(0.5 / 0.6, abs=1e-15)
    # One common level reduces to expectile.
    assert mixed_expectile([0.0, 1.0, 2.0], [1, 1, 1], 0.9) == expectile([0, 1, 2], [1, 1, 1], 0.9)


def test_zero_weight_atoms_are_excluded():
    """Atoms of zero weight change nothing, whatever their value (-inf, +inf, huge)."""
    base = expectile([[0.0, 1.0]], [[1.0, 1.0]], 0.8)
    for extra in (-np.inf, np.inf, 1e300, -5.0, 0.5):
        out = expectile([[0.0, extra, 1.0]], [[1.0, 0.0, 1.0]], 0.8)
        assert out == base


def test_rows_are_independent():
    """The vectorized (S, n) result equals row-by-row calls."""
    rng = np.random.default_rng(0)
    values = rng.normal(size=(7, 5)) * 3
    weights = rng.exponential(size=(7, 5)) * (rng.random((7, 5)) < 0.7)
    weights[:, 0] += 0.1
    taus = rng.uniform(0.05, 0.95, size=(7, 5))
    rows = mixed_expectile(values, weights, taus)
    assert rows.shape == (7,)
    for s in range(7):
        assert rows[s] == mixed_expectile(values[s], weights[s], taus[s])


@st.composite
def atoms(draw, mixed: bool):
    n = draw(st.integers(1, 8))
    rng = np.random.default_rng(draw(st.integers(0, 2**32 - 1)))
    scale = draw(st.sampled_from([1.0, 10.0]))
    values = rng.uniform(-scale, scale, size=n)
    if draw(st.booleans()):
        values = np.round(values)  # ties
    weights = rng.exponential(size=n) * (rng.random(n) < 0.8)
    weights[rng.integers(n)] += 0.5
    if mixed:
        taus = rng.uniform(1e-6, 1 - 1e-6, size=n)
    else:
        taus = np.full(n, draw(st.sampled_from([1e-6, 0.1, 0.5, 0.7, 0.9, 0.99, 1 - 1e-6])))
    return values, weights, taus, scale


@EXAMPLES
@given(atoms(mixed=False))
def test_expectile_matches_brentq(case):
    """Property: expectile = the FOC's root found by brentq, to 1e-12 (relative to the scale)."""
    values, weights, taus, scale = case
    m = float(expectile(values, weights, taus[0]))
    assert abs(m - brute_root(values, weights, taus)) <= BRUTE_ATOL * scale


@EXAMPLES
@given(atoms(mixed=True))
def test_mixed_expectile_matches_brentq(case):
    """Property: mixed_expectile = the mixed FOC's root by brentq, to 1e-12; and it sits at the
    bottom of the loss (a bounded minimizer of sum w L2^tau agrees to sqrt(eps))."""
    values, weights, taus, scale = case
    m = float(mixed_expectile(values, weights, taus))
    assert abs(m - brute_root(values, weights, taus)) <= BRUTE_ATOL * scale

    def loss(v):
        return sum(
            w * abs(t - (q - v < 0)) * (q - v) ** 2
            for q, w, t in zip(values, weights, taus, strict=True)
        )

    support = values[weights > 0]
    if support.max() > support.min():
        best = scipy.optimize.minimize_scalar(
            loss,
            bounds=(support.min(), support.max()),
            method="bounded",
            options={"xatol": 1e-12},
        )
        assert abs(best.x - m) <= MINIMIZE_ATOL * scale


@EXAMPLES
@given(atoms(mixed=False), st.floats(-100, 100), st.floats(0.01, 100))
def test_equivariance_monotonicity_bounds(case, shift, scale_factor):
    """Property: E(a q + b) = a E(q) + b (a > 0); min <= E <= max; E is non-decreasing in tau
    and in every atom. Oracle: the definition (each is a property of the FOC's root)."""
    values, weights, taus, scale = case
    tau = taus[0]
    m = float(expectile(values, weights, tau))
    moved = float(expectile(scale_factor * values + shift, weights, tau))
    assert moved == pytest.approx(
        scale_factor * m + shift, abs=1e-11 * (scale * scale_factor + 100)
    )
    support = values[weights > 0]
    assert support.min() - 1e-12 * scale <= m <= support.max() + 1e-12 * scale
    levels = [1e-6, 0.2, 0.5, 0.8, 1 - 1e-6]
    series = [float(expectile(values, weights, t)) for t in levels]
    assert all(b >= a - 1e-12 * scale for a, b in itertools.pairwise(series))
    raised = values.copy()
    raised[0] += 1.0
    assert float(expectile(raised, weights, tau)) >= m - 1e-12 * scale


@EXAMPLES
@given(atoms(mixed=True))
def test_weights_reproduce_the_root(case):
    """Property: the linear piece's distribution omega has sum omega q = the expectile, omega >= 0,
    sums to 1 and vanishes on zero-weight atoms."""
    values, weights, taus, scale = case
    m = float(mixed_expectile(values, weights, taus))
    omega = expectile_weights(values, weights, taus)
    assert np.all(omega >= 0.0) and omega.sum() == pytest.approx(1.0, abs=1e-14)
    assert np.all(omega[weights == 0] == 0.0)
    assert float(omega @ values) == pytest.approx(m, abs=1e-12 * scale)


def test_weights_table():
    """At tau = 0.9 on {0, 1}: the atom above gets 0.9, the one below 0.1."""
    np.testing.assert_allclose(expectile_weights([0.0, 1.0], [1.0, 1.0], 0.9), [0.1, 0.9])
    np.testing.assert_allclose(
        expectile_weights([[0.0, 1.0]], [[1.0, 1.0]], 0.9, m=[-1.0]), [[0.5, 0.5]]
    )


def test_errors():
    with pytest.raises(InvalidInputError, match=r"tau must be a number in the open interval"):
        expectile([0.0, 1.0], [1, 1], 1.0)
    with pytest.raises(InvalidInputError, match=r"tau must be"):
        expectile_loss([1.0], 0.0)
    with pytest.raises(InvalidInputError, match=r"taus must lie in the open interval.*\(0, 1\)"):
        mixed_expectile([0.0, 1.0], [1, 1], [0.5, 1.0])
    with pytest.raises(InvalidInputError, match="taus must be a number or an array"):
        mixed_expectile([0.0, 1.0], [1, 1], [0.5, 0.5, 0.5])
    with pytest.raises(InvalidInputError, match="same shape"):
        expectile([0.0, 1.0], [1.0], 0.5)
    with pytest.raises(InvalidInputError, match="shape \\(n,\\) or \\(S, n\\)"):
        expectile(np.zeros((2, 2, 2)), np.ones((2, 2, 2)), 0.5)
    with pytest.raises(InvalidInputError, match=r"nonnegative and finite: violated at \(0, 1\)"):
        expectile([[0.0, 1.0]], [[1.0, -1.0]], 0.5)
    with pytest.raises(InvalidInputError, match="row 1 sums to 0"):
        expectile([[0.0, 1.0], [0.0, 1.0]], [[1.0, 0.0], [0.0, 0.0]], 0.5)
    with pytest.raises(InvalidInputError, match="finite where the weight is positive"):
        expectile([np.nan, 1.0], [1.0, 1.0], 0.5)
    with pytest.raises(InvalidInputError, match="m must be finite"):
        expectile_weights([0.0, 1.0], [1.0, 1.0], 0.5, m=[np.inf])
