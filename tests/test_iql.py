"""IQL's exact fixed point: known answers (umaze), the pattern solve vs plain iteration, the
τ = 1/2 and τ → 1 limits, monotonicity in τ, AWR, errors."""

from __future__ import annotations

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from exactrl import TabularMDP, dp, envs
from exactrl.errors import InvalidInputError, SolverError, UnsupportedDiscountError
from exactrl.expectile import expectile
from exactrl.iql import (
    awr_policy,
    iql,
    iql_operator,
    shifted_fixed_point,
    support_optimal,
    target_residual,
)
from tests.strategies import mdps, policies

#: Two routes certified to 1e-11 each (plus roundoff of values up to 10/(1-0.95) = 200).
AGREEMENT_ATOL = 1e-9
#: Slack for an inequality between two certified solutions (each within 1e-11).
ORDER_ATOL = 1e-9
TOL = 1e-11

EXAMPLES = settings(max_examples=25, deadline=None)


def behaviour(mdp, data, support_only: bool = False):
    """A random behaviour policy; with ``support_only`` some actions are never taken."""
    pi_b = data.draw(policies(mdp.num_states, mdp.num_actions))
    if support_only:
        rng = np.random.default_rng(data.draw(st.integers(0, 2**32 - 1)))
        keep = rng.random(pi_b.shape) < 0.6
        keep[np.arange(mdp.num_states), np.argmax(pi_b, axis=1)] = True
        pi_b = np.where(keep, pi_b, 0.0)
        pi_b /= pi_b.sum(axis=1, keepdims=True)
    return pi_b


def plain_iteration(mdp, pi_b, tau, tol=1e-13, max_iter=100_000):
    """Oracle: V <- E_tau{r + γPV} with the public expectile, until the step is below tol(1-γ)."""
    V = np.zeros(mdp.num_states)
    for _ in range(max_iter):
        TV = expectile(mdp.backup(V), pi_b, tau)
        if np.max(np.abs(TV - V)) <= tol * (1 - mdp.gamma):
            return TV
        V = TV
    raise AssertionError("plain iteration did not converge")


def restricted_optimum(mdp, pi_b, tol=1e-13):
    """Oracle: Bellman iteration with the max over the support of pi_b only."""
    V = np.zeros(mdp.num_states)
    support = pi_b > 0
    for _ in range(200_000):
        TV = np.where(support, mdp.backup(V), -np.inf).max(axis=1)
        if np.max(np.abs(TV - V)) <= tol * (1 - mdp.gamma):
            return TV
        V = TV
    raise AssertionError("restricted value iteration did not converge")


@EXAMPLES
@given(st.data())
def test_pattern_solve_equals_plain_iteration(data):
    """Property: the finite pattern solve = plain fixed-point iteration, to 1e-9; V is the value
    of its pattern policy omega; the certificate is recomputed independently."""
    mdp = data.draw(mdps(max_gamma=0.95))
    pi_b = behaviour(mdp, data, support_only=data.draw(st.booleans()))
    tau = data.draw(st.sampled_from([0.1, 0.3, 0.7, 0.9, 0.99]))
    solution = iql(mdp, pi_b, tau=tau, tol=TOL)
    np.testing.assert_allclose(solution.V, plain_iteration(mdp, pi_b, tau), atol=AGREEMENT_ATOL)
    omega = solution.extras["omega"]
    np.testing.assert_allclose(dp.policy_evaluation(mdp, omega), solution.V, atol=AGREEMENT_ATOL)
    assert np.all(omega[pi_b == 0] == 0.0)
    residual = np.max(np.abs(iql_operator(mdp, pi_b, solution.V, tau=tau) - solution.V))
    scale = 1.0 + np.max(np.abs(solution.V))
    assert residual <= max((1 - mdp.gamma) * TOL, 1e-14 * scale)
    assert solution.certificate["error_bound"] == pytest.approx(
        solution.certificate["residual"] / (1 - mdp.gamma)
    )
    np.testing.assert_array_equal(solution.Q, mdp.backup(solution.V))
    assert solution.objective == pytest.approx(float(mdp.nu0 @ solution.V), abs=0)


@EXAMPLES
@given(st.data())
def test_half_is_behaviour_value(data):
    """Property: tau = 0.5 gives V^{pi_b}; oracle: dp.policy_evaluation."""
    mdp = data.draw(mdps())
    pi_b = behaviour(mdp, data, support_only=data.draw(st.booleans()))
    solution = iql(mdp, pi_b, tau=0.5, tol=TOL)
    np.testing.assert_allclose(solution.V, dp.policy_evaluation(mdp, pi_b), atol=AGREEMENT_ATOL)


@EXAMPLES
@given(st.data())
def test_monotone_in_tau_and_below_support_optimum(data):
    """Property: V_tau is non-decreasing in tau and never above V*_supp (Kostrikov et al.,
    Lemma 1); oracle: restricted Bellman iteration written here."""
    mdp = data.draw(mdps(max_gamma=0.95))
    pi_b = behaviour(mdp, data, support_only=True)
    V_supp = restricted_optimum(mdp, pi_b)
    previous = -np.inf
    for tau in (0.05, 0.3, 0.5, 0.7, 0.9, 0.999):
        V = iql(mdp, pi_b, tau=tau, tol=TOL).V
        assert np.all(V >= previous - ORDER_ATOL)
        assert np.all(V <= V_supp + ORDER_ATOL)
        previous = V


def limit_gap_bound(mdp, pi_b, tau, Q_supp):
    """How far V_tau can be below V*_supp (derived for this test).

    V_tau >= V^omega for every omega in the pattern polytope; take omega_s putting c = tau on the
    best supported action a* and 1 - tau elsewhere, so 1 - omega(a*) = (1-tau)(1-pi_b(a*)) /
    (tau pi_b(a*) + (1-tau)(1-pi_b(a*))). Then V*_supp - V^omega = (I - γ P_omega)^{-1} (T* V* -
    T_omega V*) <= max_s (1 - omega_s(a*)) span_s(Q*_supp) / (1 - γ).
    """
    support = pi_b > 0
    best = np.argmax(np.where(support, Q_supp, -np.inf), axis=1)
    p_best = pi_b[np.arange(mdp.num_states), best]
    miss = (1 - tau) * (1 - p_best) / (tau * p_best + (1 - tau) * (1 - p_best))
    span = np.where(support, Q_supp, -np.inf).max(1) - np.where(support, Q_supp, np.inf).min(1)
    return float(np.max(miss * span)) / (1 - mdp.gamma)


@EXAMPLES
@given(st.data())
def test_tau_to_one_is_support_optimum(data):
    """Property: tau = 1 - 1e-9 is within the derived bound of V*_supp (about 1e-9 * A * span /
    (1-γ)); oracle: restricted Bellman iteration; support_optimal (policy iteration on the
    restricted MDP) agrees with the oracle too."""
    mdp = data.draw(mdps(max_gamma=0.95))
    pi_b = behaviour(mdp, data, support_only=True)
    V_supp = restricted_optimum(mdp, pi_b)
    Q_supp = mdp.backup(V_supp)
    tau = 1 - 1e-9
    V = iql(mdp, pi_b, tau=tau, tol=TOL).V
    bound = limit_gap_bound(mdp, pi_b, tau, Q_supp)
    assert np.all(V <= V_supp + ORDER_ATOL)
    assert np.all(V >= V_supp - bound - ORDER_ATOL)
    star = support_optimal(mdp, pi_b, tol=TOL)
    np.testing.assert_allclose(star.V, V_supp, atol=AGREEMENT_ATOL)
    assert np.all(star.policy[pi_b == 0] == 0.0)


def test_umaze_known_answers():
    """Known answer (IQL's toy maze, uniform behaviour): tau = 0.5 is V^uniform, tau -> 1 is V*,
    and the values climb with tau in between (the picture of Kostrikov et al., Fig. 2)."""
    mdp = envs.make("gridmaze:map=umaze")
    S, A = mdp.num_states, mdp.num_actions
    pi_b = np.full((S, A), 1 / A)
    V_uniform = dp.policy_evaluation(mdp, pi_b)
    V_star = dp.policy_iteration(mdp, tol=1e-12).V
    np.testing.assert_allclose(iql(mdp, pi_b, tau=0.5).V, V_uniform, atol=1e-10)
    tau = 1 - 1e-9
    V_limit = iql(mdp, pi_b, tau=tau).V
    bound = limit_gap_bound(mdp, pi_b, tau, mdp.backup(V_star))
    assert bound < 1e-5
    assert np.all(V_limit <= V_star + 1e-10) and np.all(V_limit >= V_star - bound)
    start = int(np.argmax(mdp.nu0))
    values = [iql(mdp, pi_b, tau=t).V[start] for t in (0.5, 0.7, 0.9, 0.99)]
    assert values == sorted(values) and values[0] < 0.5 * V_star[start] < values[-1]
    # The pattern solve is finite and short: a handful of linear solves, no sweeps.
    solution = iql(mdp, pi_b, tau=0.9)
    assert solution.extras["sweeps"] == 0 and solution.extras["linear_solves"] <= 10


def test_one_state_closed_form():
    """One state, rewards (0, 1), uniform behaviour: V = tau-expectile{0, 1} / (1 - γ) = tau/(1-γ)
    (Q = r + γV shifts both atoms equally); the AWR policy is softmax(beta r) (uniform pi_b)."""
    mdp = TabularMDP(P=np.ones((1, 2, 1)), r=[[0.0, 1.0]], gamma=0.8)
    pi_b = np.full((1, 2), 0.5)
    for tau in (0.2, 0.5, 0.9):
        solution = iql(mdp, pi_b, tau=tau, beta=2.0)
        assert solution.V[0] == pytest.approx(tau / 0.2, abs=1e-12)
        expected = np.exp([0.0, 2.0]) / np.exp([0.0, 2.0]).sum()
        np.testing.assert_allclose(solution.policy[0], expected, atol=1e-12)


def test_awr_policy():
    """AWR by hand: pi ∝ pi_b exp(beta (Q - V)), clipped weights, zero off the support, beta = 0
    is pi_b, and a huge beta does not overflow (it picks the best supported action)."""
    pi_b = np.array([[0.5, 0.25, 0.25, 0.0]])
    Q = np.array([[0.0, 1.0, 2.0, 50.0]])
    V = np.array([1.0])
    w = np.array([0.5 * np.exp(-1), 0.25, 0.25 * np.exp(1), 0.0])
    np.testing.assert_allclose(awr_policy(pi_b, Q, V, beta=1.0), [w / w.sum()], atol=1e-15)
    w = np.array([0.5 * np.exp(-1), 0.25, 0.25 * 1.5, 0.0])
    np.testing.assert_allclose(
        awr_policy(pi_b, Q, V, beta=1.0, weight_clip=1.5), [w / w.sum()], atol=1e-15
    )
    np.testing.assert_array_equal(awr_policy(pi_b, Q, V, beta=0.0), pi_b)
    np.testing.assert_allclose(awr_policy(pi_b, Q, V, beta=1e6), [[0, 0, 1, 0]], atol=1e-300)
    with pytest.raises(InvalidInputError, match="one shape"):
        awr_policy(pi_b, Q[:, :2], V, beta=1.0)


def test_off_support_q_and_extras():
    """Q is r + γPV on every pair (also unseen ones); extras report the support."""
    mdp = envs.make("nchain", gamma=0.9)
    pi_b = np.array([[1.0, 0.0]] * 5)  # always forward
    solution = iql(mdp, pi_b, tau=0.9)
    np.testing.assert_array_equal(solution.extras["support"], pi_b > 0)
    np.testing.assert_array_equal(solution.Q, mdp.backup(solution.V))
    np.testing.assert_allclose(solution.V, dp.policy_evaluation(mdp, pi_b), atol=1e-10)
    assert np.all(solution.policy == pi_b)


def test_errors():
    mdp = envs.make("nchain", gamma=0.9)
    pi_b = np.full((5, 2), 0.5)
    with pytest.raises(UnsupportedDiscountError, match="iql needs gamma < 1"):
        iql(mdp.replace(gamma=1.0), pi_b)
    with pytest.raises(InvalidInputError, match=r"pi_b must have shape \(S, A\) = \(5, 2\)"):
        iql(mdp, np.full((5, 3), 1 / 3))
    with pytest.raises(InvalidInputError, match="pi_b rows must sum to 1"):
        iql(mdp, np.full((5, 2), 0.6))
    with pytest.raises(InvalidInputError, match="tau must be a number in the open interval"):
        iql(mdp, pi_b, tau=1.0)
    with pytest.raises(InvalidInputError, match="beta must be a finite number >= 0"):
        iql(mdp, pi_b, beta=-1.0)
    with pytest.raises(InvalidInputError, match="weight_clip must be None or a positive"):
        iql(mdp, pi_b, weight_clip=0.0)
    with pytest.raises(InvalidInputError, match="tol must be a positive finite number"):
        iql(mdp, pi_b, tol=0.0)
    with pytest.raises(InvalidInputError, match="max_iter must be an integer >= 1"):
        iql(mdp, pi_b, max_iter=0)
    with pytest.raises(InvalidInputError, match="V0 must have shape"):
        iql_operator(mdp, pi_b, np.zeros(3), tau=0.5)


def test_contraction_route_and_budget():
    """The fallback route (midpoint-shifted contraction iteration of the same map) gives the
    pattern solve's V to 1e-9 on umaze; an exhausted budget raises SolverError."""
    mdp = envs.make("gridmaze:map=umaze")
    S, A = mdp.num_states, mdp.num_actions
    pi_b = np.full((S, A), 1 / A)
    V, residual, sweeps = shifted_fixed_point(
        lambda V: iql_operator(mdp, pi_b, V, tau=0.9), np.zeros(S), mdp, 1e-11, 100_000, "test"
    )
    # (1-γ) tol = 1e-13 is below float64 roundoff of values ~10 here: the floor applies.
    assert sweeps > 10 and residual <= target_residual(mdp, V, 1e-11) < 1e-12
    np.testing.assert_allclose(V, iql(mdp, pi_b, tau=0.9, tol=1e-11).V, atol=AGREEMENT_ATOL)
    with pytest.raises(SolverError, match="iql did not reach tol = 1e-10 within max_iter"):
        iql(mdp, pi_b, tau=0.9, max_iter=1)
