"""The exact CQL fixed points (exactrl.cql) and the per-state conic model (lp_models.cql).

Oracles: scipy.optimize and CVXPY for the per-state problem; value iteration on the support for
α → 0; policy evaluation for the lower bounds; scalar root finding (brentq) backwards along
Lineworld; closed forms where one action is supported; direct eigenvalues for κ.
"""

from __future__ import annotations

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from scipy.optimize import brentq, minimize, root
from scipy.special import expit, logsumexp, softmax

from exactrl import TabularMDP
from exactrl.cql import (
    ROUNDOFF_RTOL,
    bohn_states,
    bohning_bound,
    bohning_matrix,
    cql,
    cql_bohn,
    cql_hessian_condition,
    cql_im,
    cql_q_lower_bound,
    cql_state_gradient,
    cql_state_hessian,
    cql_state_objective,
    cql_states,
    cql_v_lower_bound,
    cqlh_value_gap,
)
from exactrl.dp import policy_evaluation, policy_iteration
from exactrl.envs import make
from exactrl.errors import InvalidInputError, SolverError, UnsupportedDiscountError
from lp_models import cql_state_cvxpy, cql_states_cvxpy
from tests.strategies import mdps

#: Requested certified error of the fixed points in these tests.
TOL = 1e-11
#: Two certified answers, each within TOL of the fixed point (plus roundoff).
AGREE = 1e-10


def _agree(*solutions) -> float:
    """What two certified answers may differ by: AGREE, or the sum of their error bounds where
    float64 raised the tolerance above TOL (large |Q|, γ near 1: ``ROUNDOFF_RTOL``)."""
    return max(AGREE, sum(s.certificate["error_bound"] for s in solutions) + 1e-13)


#: Newton vs scipy (trust-exact, then MINPACK's hybr on the gradient): both at roundoff.
VS_SCIPY = 1e-9
#: Newton vs an interior-point solution (Clarabel gap tolerance 1e-12, accuracy about 1e-8).
VS_CVXPY = 1e-6

SEEDS = st.integers(0, 2**32 - 1)


# ------------------------------------------------------------------ strategies and helpers


def _behaviour(rng: np.random.Generator, S: int, A: int, keep: float, floor: float = 0.0):
    """A row-stochastic π_b with some zeros (never a whole row), entries ≥ floor on its support."""
    weights = rng.exponential(size=(S, A)) + floor
    mask = rng.random((S, A)) < keep
    mask[np.arange(S), rng.integers(A, size=S)] = True
    weights = np.where(mask, weights, 0.0)
    return weights / weights.sum(axis=1, keepdims=True)


@st.composite
def offline_problems(draw, max_states: int = 6, max_gamma: float = 0.8):
    """(mdp, pi_b, alpha): a random MDP, a behaviour policy with off-support actions, α."""
    mdp = draw(mdps(max_states=max_states, max_actions=4, max_gamma=max_gamma))
    rng = np.random.default_rng(draw(SEEDS))
    keep = draw(st.sampled_from([0.5, 0.8, 1.0]))
    pi_b = _behaviour(rng, mdp.num_states, mdp.num_actions, keep, floor=0.05)
    return mdp, pi_b, draw(st.sampled_from([0.05, 0.5, 2.0]))


@st.composite
def state_problems(draw):
    """(y, pi_b, alpha) of one state: 1..6 actions, some off the support."""
    rng = np.random.default_rng(draw(SEEDS))
    A = draw(st.integers(1, 6))
    pi_b = _behaviour(rng, 1, A, draw(st.sampled_from([0.5, 1.0])), floor=0.05)[0]
    y = rng.normal(size=A) * draw(st.sampled_from([0.1, 1.0, 10.0]))
    return y, pi_b, draw(st.sampled_from([0.0, 0.01, 0.3, 1.0, 10.0]))


def _support_problem(y, pi_b, alpha):
    """f, gradient and Hessian of the reduced problem on the support, written independently."""
    B = pi_b > 0
    yB, pB = y[B], pi_b[B]

    def f(q):
        return alpha * (logsumexp(q) - pB @ q) + 0.5 * pB @ (q - yB) ** 2

    def grad(q):
        return alpha * (softmax(q) - pB) + pB * (q - yB)

    def hess(q):
        s = softmax(q)
        return alpha * (np.diag(s) - np.outer(s, s)) + np.diag(pB)

    return B, f, grad, hess


def _support_values(Q: np.ndarray) -> np.ndarray:
    return np.where(np.isfinite(Q), Q, -np.inf).max(axis=1)


def _restricted_mdp(mdp: TabularMDP, pi_b: np.ndarray) -> TabularMDP:
    """Off-support actions replaced by a copy of the first supported one: V* = max over support."""
    P, r = mdp.dense_P().copy(), mdp.r.copy()
    for s in range(mdp.num_states):
        first = int(np.flatnonzero(pi_b[s] > 0)[0])
        for a in np.flatnonzero(pi_b[s] == 0):
            P[s, a], r[s, a] = P[s, first], r[s, first]
    return TabularMDP(P=P, r=r, gamma=mdp.gamma, nu0=mdp.nu0)


def _lineworld_two_action(y0, y1, p0, p1, alpha):
    """Both actions supported: q_a = y_a − α(σ_a/π_a − 1); d = q0 − q1 is a monotone root."""

    def residual(d):
        return d - (y0 - y1) + alpha * (expit(d) / p0 - expit(-d) / p1)

    span = abs(y0 - y1) + alpha * (1 / p0 + 1 / p1) + 1.0
    d = brentq(residual, -span, span, xtol=1e-15, rtol=1e-15, maxiter=500)
    return y0 - alpha * (expit(d) / p0 - 1.0), y1 - alpha * (expit(-d) / p1 - 1.0)


# ------------------------------------------------------------------ the per-state problem


@settings(max_examples=30, deadline=None)
@given(state_problems())
def test_newton_matches_scipy_minimize(problem):
    """Property: Newton's minimizer equals scipy's trust-exact minimizer on the support problem."""
    y, pi_b, alpha = problem
    q = cql_states(y, pi_b, alpha)
    B, f, grad, hess = _support_problem(y, pi_b, alpha)
    start = minimize(f, y[B], jac=grad, hess=hess, method="trust-exact", options={"gtol": 1e-9})
    ref = root(grad, start.x, jac=hess, method="hybr", tol=1e-15)  # polish to roundoff (MINPACK)
    assert np.max(np.abs(grad(ref.x))) <= 1e-13 * max(1.0, np.abs(y).max()) * (1.0 + alpha)
    assert np.max(np.abs(q[B] - ref.x)) <= VS_SCIPY * max(1.0, np.abs(y).max())
    assert np.all(np.isneginf(q[~B]))
    # the behaviour mean of the target is kept (sum of the stationarity equations)
    assert abs(pi_b[B] @ q[B] - pi_b[B] @ y[B]) <= 1e-12 * max(1.0, np.abs(y).max())


@settings(max_examples=30, deadline=None)
@given(state_problems())
def test_newton_is_stationary_to_roundoff(problem):
    """Property: the gradient of the support problem at Newton's answer is below 1e-12 (scaled)."""
    y, pi_b, alpha = problem
    q = cql_states(y, pi_b, alpha)
    B, _, grad, _ = _support_problem(y, pi_b, alpha)
    scale = max(1.0, np.abs(y).max()) * (1.0 + alpha)
    assert np.max(np.abs(grad(q[B]))) < 1e-12 * scale
    assert np.max(np.abs(cql_state_gradient(q, y, pi_b, alpha))) < 1e-12 * scale


@settings(max_examples=10, deadline=None)
@given(state_problems())
def test_newton_matches_cvxpy_per_state(problem):
    """Property: Newton equals the CVXPY/Clarabel solution of the same state (1e-6), or lies
    inside the ball that certifies the conic answer when Clarabel had to settle for its fallback
    gap tolerance (an approximate q with gradient g is within max_a |g_a|/π_b(a) of the exact
    minimizer: exactrl.cql, "The solver")."""
    y, pi_b, alpha = problem
    q, ref = cql_states(y, pi_b, alpha), cql_state_cvxpy(y, pi_b, alpha)
    B, _, grad, _ = _support_problem(y, pi_b, alpha)
    assert np.array_equal(np.isfinite(ref), B)
    radius = np.max(np.abs(grad(ref[B])) / pi_b[B])
    assert radius <= 1e-4
    distance = np.max(np.abs(q[B] - ref[B]))
    assert distance <= max(VS_CVXPY * max(1.0, np.abs(y).max()), radius * (1 + 1e-6) + 1e-12)


@pytest.mark.parametrize("alpha", [0.01, 1.0, 30.0])
def test_newton_matches_cvxpy_all_states(alpha):
    rng = np.random.default_rng(7)
    pi_b = _behaviour(rng, 20, 5, 0.6, floor=0.02)
    y = rng.normal(size=(20, 5)) * 5.0
    q, ref = cql_states(y, pi_b, alpha), cql_states_cvxpy(y, pi_b, alpha)
    assert np.array_equal(np.isneginf(q), pi_b == 0) and np.array_equal(np.isneginf(ref), pi_b == 0)
    assert np.max(np.abs(q[pi_b > 0] - ref[pi_b > 0])) <= VS_CVXPY * 5.0


def test_newton_is_robust_where_the_softmax_saturates():
    """Large α and targets ~1e3 (where undamped-by-structure Newton zig-zags) still converge."""
    rng = np.random.default_rng(3)
    pi_b = _behaviour(rng, 500, 4, 0.8)
    pi_b[:, 1] = np.where(pi_b[:, 1] > 0, 1e-6, 0.0)
    pi_b /= pi_b.sum(axis=1, keepdims=True)
    y = rng.normal(size=(500, 4)) * 1e3
    for alpha in (1e-3, 100.0, 1e4):
        q = cql_states(y, pi_b, alpha)
        g = cql_state_gradient(q, y, pi_b, alpha)
        assert np.max(np.abs(g)) <= 1e-12 * 1e3 * (1.0 + alpha) * 10


def test_state_functions_known_values():
    # uniform behaviour, equal targets: q = y is the minimizer (σ = π_b), f = α log 2 there
    q = cql_states([3.0, 3.0], [0.5, 0.5], 2.0)
    assert np.allclose(q, 3.0, atol=1e-14, rtol=0)
    assert cql_state_objective(q, [3.0, 3.0], [0.5, 0.5], 2.0) == pytest.approx(2.0 * np.log(2.0))
    H = cql_state_hessian([0.0, 0.0, 7.0], [0.5, 0.5, 0.0], 1.0)
    assert np.allclose(H, [[0.75, -0.25, 0], [-0.25, 0.75, 0], [0, 0, 0]])
    assert cql_hessian_condition([0.0, 0.0, 7.0], [0.5, 0.5, 0.0], 1.0) == pytest.approx(2.0)
    # α = 0: the target itself
    assert np.array_equal(cql_states([1.0, 2.0], [0.3, 0.7], 0.0), [1.0, 2.0])


# ------------------------------------------------------------------ the CQL(H) fixed point


@settings(max_examples=12, deadline=None)
@given(offline_problems())
def test_fixed_point_certificate_support_and_stationarity(problem):
    """Property: −inf exactly off the support, a certified residual, stationary per-state solves,
    and the returned Q is reproduced by one more application of the map (through cql_states)."""
    mdp, pi_b, alpha = problem
    sol = cql(mdp, pi_b, alpha=alpha, tol=TOL)
    support = pi_b > 0
    assert np.array_equal(sol.extras["support"], support)
    assert np.all(np.isneginf(sol.Q[~support])) and np.all(np.isfinite(sol.Q[support]))
    scale = max(1.0, np.abs(sol.Q[support]).max())
    floor = ROUNDOFF_RTOL * max(1.0, np.abs(sol.Q[support]).max()) / (1.0 - mdp.gamma)
    assert sol.certificate["tol"] == max(TOL, floor)
    assert sol.certificate["error_bound"] <= sol.certificate["tol"]
    assert sol.certificate["stationarity"] < 1e-12 * scale * (1.0 + alpha)
    y = mdp.r + mdp.gamma * (mdp.P @ _support_values(sol.Q)).reshape(pi_b.shape)
    again = cql_states(y, pi_b, alpha)
    residual = np.max(np.abs(again[support] - sol.Q[support]))
    assert residual <= (1.0 - mdp.gamma) * TOL + 1e-13 * scale
    assert np.allclose(sol.V, _support_values(sol.Q), rtol=0, atol=0)
    assert sol.objective == pytest.approx(mdp.nu0 @ sol.V, abs=1e-12)
    greedy = np.argmax(np.where(support, sol.Q, -np.inf), axis=1)
    assert np.array_equal(sol.policy, np.eye(pi_b.shape[1])[greedy])


@settings(max_examples=8, deadline=None)
@given(offline_problems(), SEEDS)
def test_fixed_point_is_unique(problem, seed):
    """Property: two very different starting iterates reach the same fixed point (1e-10)."""
    mdp, pi_b, alpha = problem
    Q0 = np.random.default_rng(seed).normal(size=pi_b.shape) * 100.0
    a = cql(mdp, pi_b, alpha=alpha, tol=TOL)
    b = cql(mdp, pi_b, alpha=alpha, tol=TOL, Q0=Q0)
    support = pi_b > 0
    assert np.max(np.abs(a.Q[support] - b.Q[support])) <= _agree(a, b)


def test_error_bound_is_honest():
    mdp = make("nchain:n=5", gamma=0.9)
    pi_b = np.full((5, 2), 0.5)
    pi_b[2] = [0.9, 0.1]
    loose = cql(mdp, pi_b, alpha=1.0, tol=1e-4)
    tight = cql(mdp, pi_b, alpha=1.0, tol=1e-12)
    distance = np.max(np.abs(loose.Q - tight.Q))
    assert distance <= loose.certificate["error_bound"] + 1e-12
    assert loose.iterations < tight.iterations


@pytest.mark.parametrize("alpha", [1e-4, 1e-5])
def test_small_alpha_approaches_q_learning_on_the_support(alpha):
    """α → 0: the fixed point of value iteration with the max over supported actions only
    (policy iteration on the MDP whose off-support actions copy a supported one).

    Bound: ‖Q_α − Q_0‖ ≤ α max|σ/π_b − 1| / (1 − γ) ≤ α / (min π_b (1 − γ)), and the gap is
    first order in α."""
    rng = np.random.default_rng(11)
    S, A = 8, 3
    P = rng.exponential(size=(S, A, S))
    mdp = TabularMDP(P=P / P.sum(axis=2, keepdims=True), r=rng.normal(size=(S, A)), gamma=0.8)
    pi_b = _behaviour(rng, S, A, 0.6, floor=0.1)
    reference = policy_iteration(_restricted_mdp(mdp, pi_b), tol=1e-12).V
    zero = cql(mdp, pi_b, alpha=0.0, tol=TOL)
    assert np.max(np.abs(zero.V - reference)) <= AGREE
    small = cql(mdp, pi_b, alpha=alpha, tol=TOL)
    gap = np.max(np.abs(small.V - reference))
    assert gap <= alpha / (pi_b[pi_b > 0].min() * (1 - mdp.gamma))
    half = cql(mdp, pi_b, alpha=alpha / 2, tol=TOL)
    assert np.max(np.abs(half.V - reference)) == pytest.approx(gap / 2, rel=1e-2)


@settings(max_examples=8, deadline=None)
@given(offline_problems())
def test_kappa_matches_direct_eigenvalues(problem):
    """Property: κ of the per-state Hessian on the support, by numpy's eigenvalues of the matrix
    built from the returned Q; the last recorded κ is the final one."""
    mdp, pi_b, alpha = problem
    sol = cql(mdp, pi_b, alpha=alpha, tol=1e-8)
    expected = []
    for s in range(mdp.num_states):
        B = pi_b[s] > 0
        sigma = softmax(sol.Q[s, B])
        H = alpha * (np.diag(sigma) - np.outer(sigma, sigma)) + np.diag(pi_b[s, B])
        w = np.linalg.eigvalsh(H)
        expected.append(w[-1] / w[0])
    assert np.allclose(sol.extras["kappa_state"], expected, rtol=1e-9, atol=0)
    assert len(sol.extras["kappa"]) == sol.iterations
    assert sol.extras["kappa"][-1] == pytest.approx(max(expected), rel=1e-9)
    assert sol.certificate["kappa"] == pytest.approx(max(expected), rel=1e-9)


def test_policy_target_evaluates_pi_and_keeps_pi_b_value():
    """Evaluating π_b itself: E_{π_b} q* = E_{π_b} y, so V̂ = V^{π_b} exactly (derived identity)."""
    mdp = make("nchain:n=5", gamma=0.9)
    pi_b = np.array([[0.7, 0.3], [0.5, 0.5], [0.2, 0.8], [0.9, 0.1], [0.6, 0.4]])
    sol = cql(mdp, pi_b, alpha=3.0, target=pi_b, tol=TOL)
    assert np.max(np.abs(sol.V - policy_evaluation(mdp, pi_b, tol=1e-12))) <= AGREE
    assert np.allclose(sol.V, (pi_b * sol.Q).sum(axis=1), rtol=0, atol=1e-12)


# ------------------------------------------------------------------ Lineworld, known answers


@pytest.mark.parametrize("alpha", [0.1, 1.0, 10.0])
def test_lineworld_always_left_closed_form(alpha):
    """Only "left" is supported and it ends the episode: q* = y = −1 exactly (one supported
    action keeps its target), "right" is −inf, the terminal state stays at 0."""
    mdp = make("lineworld:n=20", gamma=0.95)
    pi_b = np.tile([1.0, 0.0], (21, 1))
    for solve in (cql, cql_im):
        sol = solve(mdp, pi_b, alpha=alpha, tol=TOL)
        assert sol.V.tolist() == [-1.0] * 20 + [0.0]
        assert sol.Q[:, 0].tolist() == [-1.0] * 20 + [0.0]
        assert np.all(np.isneginf(sol.Q[:, 1]))
        assert np.array_equal(sol.policy[:, 0], np.ones(21))
        assert sol.objective == -1.0


@pytest.mark.parametrize("p_left, alpha", [(0.8, 1.0), (0.5, 2.0), (0.3, 0.2)])
def test_lineworld_mixture_by_backward_root_finding(p_left, alpha):
    """Behaviour (p, 1 − p) everywhere: the terminal state first (equal targets γV_T, so
    V_T = −α min_a(σ_a/π_a − 1)/(1 − γ)), then s = n−1, ..., 0 with one scalar root each."""
    n, gamma = 20, 0.95
    mdp = make(f"lineworld:n={n}", gamma=gamma)
    pi_b = np.tile([p_left, 1.0 - p_left], (n + 1, 1))
    sol = cql(mdp, pi_b, alpha=alpha, tol=TOL)
    p0, p1 = pi_b[0]
    q0, q1 = _lineworld_two_action(0.0, 0.0, p0, p1, alpha)  # equal targets: shift-equivariance
    V = np.empty(n + 1)
    V[n] = max(q0, q1) / (1.0 - gamma)  # q = γV_T + (q at zero targets)
    expected_Q = np.empty((n + 1, 2))
    expected_Q[n] = np.array([q0, q1]) + gamma * V[n]
    for s in range(n - 1, -1, -1):
        next_right = V[n] if s == n - 1 else V[s + 1]
        expected_Q[s] = _lineworld_two_action(
            -1 + gamma * V[n], 1 + gamma * next_right, p0, p1, alpha
        )
        V[s] = expected_Q[s].max()
    assert np.max(np.abs(sol.V - V)) <= AGREE
    assert np.max(np.abs(sol.Q - expected_Q)) <= AGREE
    if p_left == 0.5:
        assert abs(V[n]) <= 1e-12  # uniform behaviour at the terminal state: no lift
    else:
        assert V[n] > 0.0  # a non-uniform row lifts the absorbing state (App. F.2)


# ------------------------------------------------------------------ lower bounds


@st.composite
def evaluation_problems(draw):
    """(mdp, pi_b, pi, alpha) with π supported inside the support of π_b."""
    mdp, pi_b, alpha = draw(offline_problems(max_states=6, max_gamma=0.9))
    rng = np.random.default_rng(draw(SEEDS))
    pi = np.where(pi_b > 0, rng.exponential(size=pi_b.shape), 0.0)
    if draw(st.booleans()):
        pi = np.where(pi == pi.max(axis=1, keepdims=True), 1.0, 0.0)
    return mdp, pi_b, pi / pi.sum(axis=1, keepdims=True), alpha


def _P_pi(mdp, pi):
    return np.einsum("sa,sat->st", pi, mdp.dense_P())


@settings(max_examples=20, deadline=None)
@given(evaluation_problems())
def test_theorem_3_2_value_lower_bound(problem):
    """Property (Kumar et al. 2020, Thm 3.2, B̂ = B): V̂^π ≤ V^π, with the gap
    α (I − γP_π)^{-1} (Σ_a π²/π_b − 1) solved densely here."""
    mdp, pi_b, pi, alpha = problem
    bound = cql_v_lower_bound(mdp, pi_b, pi, alpha=alpha)
    assert bound.holds and bound.min_gap >= -1e-9
    support = pi_b > 0
    c = np.where(support, pi**2 / np.where(support, pi_b, 1.0), 0.0).sum(axis=1) - 1.0
    gap = alpha * np.linalg.solve(np.eye(mdp.num_states) - mdp.gamma * _P_pi(mdp, pi), c)
    assert np.allclose(bound.gap, gap, rtol=1e-8, atol=1e-9)
    assert np.allclose(bound.true, policy_evaluation(mdp, pi, tol=1e-12), atol=1e-9)


@settings(max_examples=20, deadline=None)
@given(evaluation_problems(), SEEDS)
def test_theorem_3_1_pointwise_q_lower_bound(problem, seed):
    """Property (Kumar et al. 2020, Thm 3.1, B̂ = B): Q̂^π ≤ Q^π on the support, with the gap
    α (I − γP^π)^{-1}[μ/π_b] over state-action pairs solved densely here."""
    mdp, pi_b, pi, alpha = problem
    support = pi_b > 0
    mu = np.where(support, np.random.default_rng(seed).exponential(size=pi_b.shape), 0.0)
    mu /= mu.sum(axis=1, keepdims=True)
    bound = cql_q_lower_bound(mdp, pi_b, pi, alpha=alpha, mu=mu)
    assert bound.holds
    S, A = pi_b.shape
    P_sa = np.einsum("sat,tb->satb", mdp.dense_P(), pi).reshape(S * A, S * A)
    penalty = np.where(support, mu / np.where(support, pi_b, 1.0), 0.0).ravel()
    gap = alpha * np.linalg.solve(np.eye(S * A) - mdp.gamma * P_sa, penalty).reshape(S, A)
    assert np.allclose(bound.gap[support], gap[support], rtol=1e-8, atol=1e-9)
    assert np.all(np.isnan(bound.estimate[~support]))


def test_lower_bounds_with_sampling_error_need_alpha():
    """With an optimistic empirical reward (+0.5) the bound fails at α = 0 and holds for α large."""
    true = TabularMDP(P=np.ones((1, 2, 1)), r=[[1.0, 0.0]], gamma=0.5)
    hat = true.replace(r=[[1.5, 0.5]])
    pi_b, pi = np.array([[0.5, 0.5]]), np.array([[1.0, 0.0]])
    assert not cql_v_lower_bound(hat, pi_b, pi, alpha=0.0, true_mdp=true).holds
    # V^π − V̂ = [α (π²/π_b − 1) − 0.5] / (1 − γ) = 2α − 1: holds from α = 1/2
    weak = cql_v_lower_bound(hat, pi_b, pi, alpha=0.25, true_mdp=true)
    strong = cql_v_lower_bound(hat, pi_b, pi, alpha=1.0, true_mdp=true)
    assert weak.min_gap == pytest.approx(-0.5) and not weak.holds
    assert strong.min_gap == pytest.approx(1.0) and strong.holds
    q = cql_q_lower_bound(hat, pi_b, pi, alpha=0.0, true_mdp=true)
    assert not q.holds and q.min_gap == pytest.approx(-1.0)


def test_cqlh_gap_is_exact_and_can_be_negative():
    """CQL(H) (lse) has no lower-bound theorem: one state, r = 0, π_b = (0.9, 0.1), evaluating the
    greedy π = (1, 0) gives V̂ = α(1 − σ_0/0.9)/(1 − γ) > 0 = V^π (σ from a scalar root)."""
    gamma, alpha = 0.5, 1.0
    mdp = TabularMDP(P=np.ones((1, 2, 1)), r=[[0.0, 0.0]], gamma=gamma)
    pi_b = np.array([[0.9, 0.1]])
    gap = cqlh_value_gap(mdp, pi_b, np.array([[1.0, 0.0]]), alpha=alpha)
    q0, _ = _lineworld_two_action(0.0, 0.0, 0.9, 0.1, alpha)  # the zero-target solution
    assert gap.estimate[0] == pytest.approx(q0 / (1.0 - gamma), abs=1e-10)
    assert gap.estimate[0] > 0 and not gap.holds
    exact = cqlh_value_gap(mdp, pi_b, pi_b, alpha=alpha)
    assert abs(exact.min_gap) <= 1e-10 and exact.holds


@settings(max_examples=8, deadline=None)
@given(evaluation_problems())
def test_cqlh_gap_decomposition(problem):
    """Property: V^π − V̂ = α (I − γP_π)^{-1} (Σ_a π σ/π_b − 1), σ the softmax of the fixed point."""
    mdp, pi_b, pi, alpha = problem
    gap = cqlh_value_gap(mdp, pi_b, pi, alpha=alpha)
    sol = cql(mdp, pi_b, alpha=alpha, target=pi, tol=1e-12)
    support = pi_b > 0
    sigma = np.exp(sol.Q - logsumexp(sol.Q, axis=1, keepdims=True))
    c = np.where(support, pi * sigma / np.where(support, pi_b, 1.0), 0.0).sum(axis=1) - 1.0
    expected = alpha * np.linalg.solve(np.eye(mdp.num_states) - mdp.gamma * _P_pi(mdp, pi), c)
    assert np.allclose(gap.gap, expected, rtol=1e-8, atol=1e-9)


# ------------------------------------------------------------------ Böhning


@settings(max_examples=30, deadline=None)
@given(st.integers(1, 6), SEEDS, st.sampled_from([0.1, 1.0, 5.0, 30.0]))
def test_bohning_bound_dominates_lse(n, seed, scale):
    """Property: lse(q) ≤ Bohn_ψ(q) for all q, ψ, with equality and equal gradients at q = ψ;
    and Ĥ ⪰ diag σ − σσᵀ for every softmax vector σ."""
    rng = np.random.default_rng(seed)
    q, psi = rng.normal(size=(2, 50, n)) * scale
    assert np.all(logsumexp(q, axis=1) <= bohning_bound(q, psi) + 1e-12 * (1 + scale**2))
    assert np.allclose(bohning_bound(psi, psi), logsumexp(psi, axis=1), rtol=1e-14, atol=1e-13)
    h = 1e-6
    for i in range(n):  # first-order tightness: ∇Bohn_ψ(ψ) = softmax(ψ)
        e = np.zeros(n)
        e[i] = h
        slope = (bohning_bound(psi[0] + e, psi[0]) - bohning_bound(psi[0] - e, psi[0])) / (2 * h)
        assert slope == pytest.approx(softmax(psi[0])[i], abs=1e-6)
    sigma = softmax(q, axis=1)
    H = sigma[:, :, None] * np.eye(n) - sigma[:, :, None] * sigma[:, None, :]
    assert np.linalg.eigvalsh(bohning_matrix(n) - H).min() >= -1e-12


@settings(max_examples=8, deadline=None)
@given(offline_problems(max_states=5, max_gamma=0.7))
def test_bohn_previous_shares_the_cqlh_fixed_point(problem):
    """Property: with ψ = Q^k the bound is tight to first order at the fixed point, so its
    stationarity equation is CQL(H)'s: the fixed points coincide (1e-10)."""
    mdp, pi_b, alpha = problem
    exact = cql(mdp, pi_b, alpha=alpha, tol=TOL)
    bohn = cql_bohn(mdp, pi_b, alpha=alpha, anchor="previous", tol=TOL)
    support = pi_b > 0
    assert np.all(np.isneginf(bohn.Q[~support]))
    assert np.max(np.abs(bohn.Q[support] - exact.Q[support])) <= _agree(bohn, exact)
    assert bohn.certificate["error_bound"] <= bohn.certificate["tol"]


def _bohn_fixed_point_by_hand(mdp, pi_b, alpha, psi, sweeps=2000):
    """Value iteration with the per-state closed form solved by numpy on each support block."""
    S, A = pi_b.shape
    Q = np.zeros((S, A))
    for _ in range(sweeps):
        V = np.array([Q[s, pi_b[s] > 0].max() for s in range(S)])
        y = mdp.r + mdp.gamma * (mdp.dense_P() @ V)
        for s in range(S):
            B = pi_b[s] > 0
            n, p = int(B.sum()), pi_b[s, B]
            H = bohning_matrix(n)
            g = softmax(psi[s, B])
            Q[s, B] = np.linalg.solve(
                alpha * H + np.diag(p), p * y[s, B] + alpha * (H @ psi[s, B] - g + p)
            )
    return np.where(pi_b > 0, Q, -np.inf)


def test_bohn_fixed_anchor_has_its_own_fixed_point():
    """ψ fixed at ones (the paper's §I.5) moves the fixed point; ψ = the CQL(H) fixed point
    itself reproduces it (first-order tightness at ψ plus uniqueness)."""
    mdp = make("lineworld:n=10", gamma=0.8)
    pi_b = np.tile([0.7, 0.3], (11, 1))
    exact = cql(mdp, pi_b, alpha=1.0, tol=TOL)
    fixed = cql_bohn(mdp, pi_b, alpha=1.0, anchor="fixed", tol=TOL)
    hand = _bohn_fixed_point_by_hand(mdp, pi_b, 1.0, np.ones((11, 2)), sweeps=200)
    assert np.max(np.abs(fixed.Q - hand)) <= AGREE
    assert np.max(np.abs(fixed.Q - exact.Q)) > 0.1
    anchored = cql_bohn(mdp, pi_b, alpha=1.0, anchor="fixed", psi=exact.Q, tol=TOL)
    assert np.max(np.abs(anchored.Q - exact.Q)) <= AGREE
    assert fixed.extras["kappa"][-1] < exact.extras["kappa"][-1]  # the bound is better conditioned


def test_bohn_all_actions_is_finite_and_a_contraction():
    rng = np.random.default_rng(5)
    S, A = 6, 3
    P = rng.exponential(size=(S, A, S))
    mdp = TabularMDP(P=P / P.sum(axis=2, keepdims=True), r=rng.normal(size=(S, A)), gamma=0.8)
    pi_b = _behaviour(rng, S, A, 0.5, floor=0.1)
    sol = cql_bohn(mdp, pi_b, alpha=1.0, anchor="fixed", actions="all", tol=TOL)
    assert np.all(np.isfinite(sol.Q)) and sol.certificate["error_bound"] <= TOL
    assert np.array_equal(sol.V, sol.Q.max(axis=1))  # off-support values enter the max
    y = mdp.r + mdp.gamma * (mdp.P @ sol.V).reshape(S, A)
    again = bohn_states(y, pi_b, 1.0, np.ones(A), actions="all")
    assert np.max(np.abs(again - sol.Q)) <= (1 - mdp.gamma) * TOL + 1e-13


# ------------------------------------------------------------------ CQL-IM


@settings(max_examples=8, deadline=None)
@given(offline_problems(), st.sampled_from([0.01, 0.5]))
def test_cql_im_is_cql_with_the_log_behaviour_reward(problem, temp):
    """Property: CQL-IM equals CQL(H) on the MDP whose reward is r + temp log π_b on the support."""
    mdp, pi_b, alpha = problem
    support = pi_b > 0
    bonus = np.where(support, temp * np.log(np.where(support, pi_b, 1.0)), 0.0)
    shifted = TabularMDP(P=mdp.P, r=mdp.r + bonus, gamma=mdp.gamma, nu0=mdp.nu0)
    im = cql_im(mdp, pi_b, alpha=alpha, temp=temp, tol=TOL)
    reference = cql(shifted, pi_b, alpha=alpha, tol=TOL)
    assert np.max(np.abs(im.Q[support] - reference.Q[support])) <= _agree(im, reference)
    assert np.all(np.isneginf(im.extras["bonus"][~support]))
    no_bonus = cql_im(mdp, pi_b, alpha=alpha, temp=0.0, tol=TOL)
    assert np.array_equal(no_bonus.Q, cql(mdp, pi_b, alpha=alpha, tol=TOL).Q)


# ------------------------------------------------------------------ errors


def test_errors():
    mdp = make("lineworld:n=3", gamma=0.9)
    pi_b = np.tile([0.5, 0.5], (4, 1))
    left = np.tile([1.0, 0.0], (4, 1))
    with pytest.raises(UnsupportedDiscountError, match="cql needs gamma < 1"):
        cql(mdp.replace(gamma=1.0), pi_b)
    with pytest.raises(InvalidInputError, match="alpha must be nonnegative"):
        cql(mdp, pi_b, alpha=-1.0)
    with pytest.raises(InvalidInputError, match="target must be 'max'"):
        cql(mdp, pi_b, target="mean")
    with pytest.raises(InvalidInputError, match="outside the support of pi_b"):
        cql(mdp, left, target=pi_b)
    with pytest.raises(InvalidInputError, match="pi_b rows must sum to 1"):
        cql(mdp, pi_b * 2)
    with pytest.raises(InvalidInputError, match="Q0 must have shape"):
        cql(mdp, pi_b, Q0=np.zeros(4))
    with pytest.raises(InvalidInputError, match="temp must be nonnegative"):
        cql_im(mdp, pi_b, temp=-0.1)
    with pytest.raises(InvalidInputError, match="no finite fixed point"):
        cql_bohn(mdp, left, actions="all")
    with pytest.raises(InvalidInputError, match="psi is only used with anchor='fixed'"):
        cql_bohn(mdp, pi_b, psi=np.ones(2))
    with pytest.raises(InvalidInputError, match="anchor must be"):
        cql_bohn(mdp, pi_b, anchor="random")
    with pytest.raises(InvalidInputError, match="actions must be"):
        cql_bohn(mdp, pi_b, anchor="fixed", actions="some")
    with pytest.raises(InvalidInputError, match="y must be finite on the support"):
        cql_states([np.inf, 0.0], [0.5, 0.5], 1.0)
    with pytest.raises(InvalidInputError, match="same shape"):
        cql_states([0.0, 0.0, 0.0], [0.5, 0.5], 1.0)
    with pytest.raises(InvalidInputError, match="evaluate a policy"):
        cql_v_lower_bound(mdp, pi_b, "max", alpha=1.0)
    with pytest.raises(SolverError, match="did not reach tol"):
        cql(mdp, pi_b, alpha=1.0, tol=1e-12, max_iter=3)
