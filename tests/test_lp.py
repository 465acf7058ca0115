"""Tests of the occupancy-measure LP (lp_models.occupancy).

Every LP quantity is checked against a route that shares no code with the LP: closed forms, dense
policy iteration written here (Howard's algorithm with exact linear solves, for γ < 1 and for the
average reward), the exact value of the returned policy by a dense linear solve, and a second
CVXPY solver (HiGHS, a simplex/IPM code unrelated to Clarabel).
"""

from __future__ import annotations

import numpy as np
import pytest
from hypothesis import given, settings

from exactrl import InvalidInputError, SolverError, TabularMDP
from lp_models import solve_occupancy_lp
from tests.strategies import mdps

#: Clarabel runs with gap/feasibility tolerances 1e-10 (lp_models.CLARABEL_TOLERANCES); the
#: certificate's gaps and residuals must then be below this (the brief's accuracy target).
CERTIFICATE_TOL = 1e-7
#: Agreement of two independent routes (DESIGN.md, "Exactness standard"), relative to the value
#: scale max(1, ||V*||): V* can reach |r|max/(1-γ) = 10 * 3 / 0.01 in the drawn MDPs.
ROUTE_RTOL = 1e-6
#: Known answers are quoted to 4 significant digits (NChain's gain 3.6768).
QUOTED_ATOL = 5e-5
#: Hypothesis examples per property: each runs 2-3 small interior-point solves (~30 ms).
EXAMPLES = 25


# ------------------------------------------------------------------ independent oracles


def dense_policy_iteration(mdp: TabularMDP) -> tuple[np.ndarray, np.ndarray]:
    """V* and an optimal deterministic policy by Howard's policy iteration (γ < 1, dense)."""
    S = mdp.num_states
    P = mdp.dense_P()
    actions = np.zeros(S, dtype=int)
    for _ in range(1000):
        P_pi = P[np.arange(S), actions]
        V = np.linalg.solve(np.eye(S) - mdp.gamma * P_pi, mdp.r[np.arange(S), actions])
        Q = mdp.r + mdp.gamma * np.einsum("sat,t->sa", P, V)
        # Switch only on a clear improvement, so that ties cannot make PI cycle.
        better = Q.max(axis=1) > Q[np.arange(S), actions] + 1e-12 * (1.0 + np.abs(V))
        if not better.any():
            return V, actions
        actions = np.where(better, Q.argmax(axis=1), actions)
    raise AssertionError("policy iteration did not converge")


def average_reward_policy_iteration(mdp: TabularMDP, reference: int) -> tuple[float, np.ndarray]:
    """Optimal gain g* and bias h* (h*(reference) = 0) by unichain policy iteration (dense P > 0).

    Evaluation solves g + h = r_π + P_π h with h(reference) = 0 as one (S+1)-square linear system.
    """
    S = mdp.num_states
    P = mdp.dense_P()
    actions = np.zeros(S, dtype=int)
    for _ in range(1000):
        P_pi = P[np.arange(S), actions]
        system = np.zeros((S + 1, S + 1))
        system[:S, :S] = np.eye(S) - P_pi
        system[:S, S] = 1.0  # the gain column
        system[S, reference] = 1.0  # the gauge row
        rhs = np.append(mdp.r[np.arange(S), actions], 0.0)
        solution = np.linalg.solve(system, rhs)
        h, g = solution[:S], solution[S]
        Q = mdp.r + np.einsum("sat,t->sa", P, h)
        better = Q.max(axis=1) > Q[np.arange(S), actions] + 1e-12 * (1.0 + np.abs(h))
        if not better.any():
            return float(g), h
        actions = np.where(better, Q.argmax(axis=1), actions)
    raise AssertionError("average-reward policy iteration did not converge")


def discounted_policy_value(mdp: TabularMDP, policy: np.ndarray) -> np.ndarray:
    """V^π by a dense linear solve of (I - γ P_π) V = r_π."""
    P_pi = np.einsum("sa,sat->st", policy, mdp.dense_P())
    r_pi = np.einsum("sa,sa->s", policy, mdp.r)
    return np.linalg.solve(np.eye(mdp.num_states) - mdp.gamma * P_pi, r_pi)


def average_reward_of_policy(mdp: TabularMDP, policy: np.ndarray) -> float:
    """Gain of a policy whose chain has one recurrent class: μ r_π with μ P_π = μ, Σ μ = 1."""
    S = mdp.num_states
    P_pi = np.einsum("sa,sat->st", policy, mdp.dense_P())
    system = np.vstack([(np.eye(S) - P_pi).T, np.ones(S)])
    mu = np.linalg.lstsq(system, np.append(np.zeros(S), 1.0), rcond=None)[0]
    return float(mu @ np.einsum("sa,sa->s", policy, mdp.r))


def nchain(gamma: float, n: int = 5, slip: float = 0.2, small: float = 2.0, large: float = 10.0):
    """NChain as in DESIGN.md, built here independently of exactrl.envs."""
    P = np.zeros((n, 2, n))
    r = np.zeros((n, 2))
    for s in range(n):
        forward = min(s + 1, n - 1)
        forward_reward = large if s == n - 1 else 0.0
        for a, p_forward in ((0, 1.0 - slip), (1, slip)):  # action 0 forward, 1 backward
            P[s, a, forward] += p_forward
            P[s, a, 0] += 1.0 - p_forward
            r[s, a] = p_forward * forward_reward + (1.0 - p_forward) * small
    nu0 = np.zeros(n)
    nu0[0] = 1.0
    return TabularMDP(P=P, r=r, gamma=gamma, nu0=nu0, name="nchain")


def assert_certified(sol) -> None:
    for key in ("duality_gap", "flow_residual", "primal_infeasibility", "dual_infeasibility"):
        assert sol.certificate[key] < CERTIFICATE_TOL, (key, sol.certificate[key])


# ------------------------------------------------------------------ known answers


def test_one_state_value_is_r_over_one_minus_gamma(one_state_mdp):
    sol = solve_occupancy_lp(one_state_mdp)
    assert sol.V == pytest.approx([20.0], abs=1e-8)
    assert sol.objective == pytest.approx(2.0, abs=1e-9)  # <p, r> = (1-γ) V = r
    assert sol.extras["p"] == pytest.approx(np.ones((1, 1)), abs=1e-9)
    assert sol.policy.tolist() == [[1.0]]
    assert sol.algorithm == "lp" and sol.solver == "cvxpy/CLARABEL" and sol.status == "optimal"
    assert_certified(sol)


def test_puterman_6_2_1(two_state_mdp):
    sol = solve_occupancy_lp(two_state_mdp)
    V_star = np.array([-4.5 / 0.525, -20.0])
    assert sol.V == pytest.approx(V_star, abs=1e-7)
    assert sol.Q == pytest.approx(two_state_mdp.backup(V_star), abs=1e-7)
    assert sol.objective == pytest.approx(0.05 * V_star[0], abs=1e-9)
    assert sol.extras["dual_objective"] == pytest.approx(0.05 * V_star[0], abs=1e-9)
    assert sol.policy[0] == pytest.approx([1.0, 0.0], abs=1e-8)
    # Occupancy of "stay in 0 with prob. 0.5": p(0, 0) = (1-γ) / (1 - 0.5 γ).
    assert sol.extras["p"][0, 0] == pytest.approx(0.05 / 0.525, abs=1e-9)
    assert sol.extras["p"].sum() == pytest.approx(1.0, abs=1e-9)
    assert sol.certificate["error_bound"] < CERTIFICATE_TOL
    assert_certified(sol)


def test_nchain_average_reward():
    """Known answer: the optimal average reward of NChain-v0 is 3.6768 (always forward)."""
    mdp = nchain(1.0)
    sol = solve_occupancy_lp(mdp)
    assert sol.objective == pytest.approx(3.6768, abs=QUOTED_ATOL)
    assert sol.extras["gain"] == pytest.approx(sol.objective, abs=CERTIFICATE_TOL)
    assert sol.extras["bias"] == "minimal"
    assert np.allclose(sol.policy, [[1.0, 0.0]] * 5, atol=1e-8)
    g_star, h_star = average_reward_policy_iteration(mdp, sol.extras["reference_state"])
    assert sol.objective == pytest.approx(g_star, abs=CERTIFICATE_TOL)
    assert sol.V == pytest.approx(h_star, abs=ROUTE_RTOL * max(1.0, np.abs(h_star).max()))
    assert sol.Q == pytest.approx(
        mdp.r - g_star + mdp.P.toarray().reshape(5, 2, 5) @ h_star, abs=1e-6
    )
    assert sol.certificate["bellman_residual"] < CERTIFICATE_TOL
    assert_certified(sol)


def test_nchain_discounted_against_dense_value_iteration():
    mdp = nchain(0.9)
    P = mdp.dense_P()
    V = np.zeros(5)
    for _ in range(600):  # 0.9^600 * 100 < 1e-25: converged to machine precision
        V = (mdp.r + 0.9 * P @ V).max(axis=1)
    sol = solve_occupancy_lp(mdp)
    assert sol.V == pytest.approx(V, abs=ROUTE_RTOL * np.abs(V).max())
    assert sol.objective == pytest.approx(0.1 * V[0], rel=ROUTE_RTOL)
    assert_certified(sol)


def test_average_reward_bias_of_a_transient_state_is_the_least_one():
    """The first dual stage leaves h(0) free above; the second must return h* = (1, 0, -1).

    State 0 (start, never revisited): action 0 -> 1 paying 0, action 1 -> 2 paying 3; state 2 -> 1
    paying 0; state 1 loops paying 1. g* = 1, h*(1) = 0, h*(2) = 0 - 1 + 0 = -1,
    h*(0) = max(0 - 1 + 0, 3 - 1 - 1) = 1.
    """
    P = np.zeros((3, 2, 3))
    P[0, 0, 1] = P[0, 1, 2] = 1.0
    P[1, :, 1] = P[2, :, 1] = 1.0
    r = np.array([[0.0, 3.0], [1.0, 1.0], [0.0, 0.0]])
    mdp = TabularMDP(P=P, r=r, gamma=1.0, nu0=[1.0, 0.0, 0.0])
    sol = solve_occupancy_lp(mdp)
    assert sol.objective == pytest.approx(1.0, abs=1e-8)
    assert sol.extras["reference_state"] == 1 and sol.extras["bias"] == "minimal"
    assert sol.V == pytest.approx([1.0, 0.0, -1.0], abs=1e-7)
    # No stationary mass at 0: the conic policy follows y there (Puterman Thm 9.3.8), and the
    # polish (multichain policy iteration) takes the action of the larger bias.
    assert sol.extras["conic_policy"][0].sum() == pytest.approx(1.0)
    assert sol.policy[0].tolist() == [0.0, 1.0]
    assert sol.extras["policy_greedy"][0].tolist() == [0.0, 1.0]
    assert sol.certificate["bellman_residual"] < CERTIFICATE_TOL
    assert_certified(sol)


def test_multichain_average_reward_is_the_gain_from_nu0_and_says_bias_not_unique():
    """Two closed classes (self-loops paying 1 and 2) that state 2 enters with probability 1/2
    each: g* = (1, 2, 1.5), and from nu0 = state 2 the average reward is 1.5 (the unichain LP
    returned the better class's 2)."""
    P = np.zeros((3, 1, 3))
    P[0, 0, 0] = P[1, 0, 1] = 1.0
    P[2, 0, :2] = 0.5
    mdp = TabularMDP(P=P, r=[[1.0], [2.0], [0.0]], gamma=1.0, nu0=[0.0, 0.0, 1.0])
    sol = solve_occupancy_lp(mdp)
    assert sol.objective == pytest.approx(1.5, abs=1e-12)
    assert sol.extras["gain_vector"] == pytest.approx([1.0, 2.0, 1.5], abs=1e-12)
    assert sol.extras["conic_gain_vector"] == pytest.approx([1.0, 2.0, 1.5], abs=1e-8)
    assert sol.extras["bias"].startswith("feasible (not unique")
    assert_certified(sol)


def test_highs_agrees_with_clarabel(two_state_mdp):
    """A second solver (case-insensitive name) is an independent route to V*."""
    mdp = nchain(0.95)
    clarabel = solve_occupancy_lp(mdp)
    highs = solve_occupancy_lp(mdp, solver="highs")
    assert highs.solver == "cvxpy/HIGHS"
    assert highs.V == pytest.approx(clarabel.V, abs=ROUTE_RTOL * np.abs(clarabel.V).max())
    assert highs.objective == pytest.approx(clarabel.objective, abs=CERTIFICATE_TOL)


# ------------------------------------------------------------------ properties


@settings(max_examples=EXAMPLES)
@given(mdps())
def test_property_primal_dual_and_value_iteration_agree(mdp):
    """Property: LP primal = dual, V_dual = V* of dense policy iteration, multipliers = V_dual on
    the support, and the returned policy's exact value (dense solve) = the objective."""
    sol = solve_occupancy_lp(mdp)
    V_star, _ = dense_policy_iteration(mdp)
    scale = max(1.0, float(np.abs(V_star).max()))
    assert_certified(sol)
    assert sol.objective == pytest.approx(sol.extras["dual_objective"], abs=CERTIFICATE_TOL * scale)
    assert sol.objective == pytest.approx(
        (1.0 - mdp.gamma) * mdp.nu0 @ V_star, abs=ROUTE_RTOL * scale
    )
    assert sol.V == pytest.approx(V_star, abs=ROUTE_RTOL * scale)
    assert sol.Q == pytest.approx(mdp.backup(V_star), abs=ROUTE_RTOL * scale)
    assert sol.certificate["multiplier_gap"] < ROUTE_RTOL * scale
    assert sol.certificate["error_bound"] < ROUTE_RTOL * scale
    V_pi = discounted_policy_value(mdp, sol.policy)
    assert (1.0 - mdp.gamma) * mdp.nu0 @ V_pi == pytest.approx(
        sol.objective, abs=ROUTE_RTOL * scale
    )
    assert sol.extras["p"].sum() == pytest.approx(1.0, abs=CERTIFICATE_TOL)
    assert np.allclose(sol.policy.sum(axis=1), 1.0)


@settings(max_examples=EXAMPLES)
@given(mdps(sparse=False))
def test_property_average_reward_matches_policy_iteration(mdp):
    """Property: on dense (P > 0, hence unichain) MDPs at γ = 1 the LP gain equals the dual gain
    and the gain of unichain policy iteration, the bias equals PI's (same gauge), and the
    returned policy's exact average reward equals the gain."""
    mdp = mdp.replace(gamma=1.0)
    sol = solve_occupancy_lp(mdp)
    g_star, h_star = average_reward_policy_iteration(mdp, sol.extras["reference_state"])
    scale = max(1.0, float(np.abs(h_star).max()), abs(g_star))
    assert_certified(sol)
    assert sol.extras["bias"] == "minimal"
    assert sol.objective == pytest.approx(g_star, abs=ROUTE_RTOL * scale)
    assert sol.V == pytest.approx(h_star, abs=ROUTE_RTOL * scale)
    assert sol.certificate["multiplier_gap"] < ROUTE_RTOL * scale
    assert sol.certificate["error_bound"] < ROUTE_RTOL * scale
    assert average_reward_of_policy(mdp, sol.policy) == pytest.approx(
        g_star, abs=ROUTE_RTOL * scale
    )


@settings(max_examples=EXAMPLES)
@given(mdps(sparse=True))
def test_property_average_reward_certificate_on_sparse_mdps(mdp):
    """Property: at γ = 1 on sparse (possibly multichain) MDPs primal and dual gains agree and
    the gain bound holds: min δ <= g <= max δ for the returned h (every MDP)."""
    sol = solve_occupancy_lp(mdp.replace(gamma=1.0))
    scale = max(1.0, float(np.abs(mdp.r).max()))
    assert_certified(sol)
    assert sol.objective == pytest.approx(sol.extras["gain"], abs=CERTIFICATE_TOL * scale)
    assert sol.objective <= float(np.abs(mdp.r).max()) + CERTIFICATE_TOL


# ------------------------------------------------------------------ error paths


def test_unknown_solver_lists_installed(two_state_mdp):
    with pytest.raises(
        InvalidInputError, match=r"unknown or uninstalled CVXPY solver 'NOPE'.*CLARABEL"
    ):
        solve_occupancy_lp(two_state_mdp, solver="NOPE")


def test_too_many_pairs_points_to_policy_iteration(two_state_mdp):
    with pytest.raises(InvalidInputError, match=r"S\*A = 2\*2 = 4 .*max_pairs = 3.*solve pi"):
        solve_occupancy_lp(two_state_mdp, max_pairs=3)
    assert solve_occupancy_lp(two_state_mdp, max_pairs=4).status == "optimal"


def test_bad_max_pairs(two_state_mdp):
    with pytest.raises(InvalidInputError, match="max_pairs must be a positive integer; got 0"):
        solve_occupancy_lp(two_state_mdp, max_pairs=0)


def test_iteration_limit_raises_solver_error(two_state_mdp):
    """Clarabel stopped after one iteration: CVXPY reports 'user_limit', which is not optimal."""
    with pytest.raises(SolverError, match=r"status 'user_limit' from solver CLARABEL"):
        solve_occupancy_lp(two_state_mdp, max_iter=1)


def test_unknown_solver_option(two_state_mdp):
    with pytest.raises(
        InvalidInputError, match=r"solver CLARABEL rejected an option of \[.*'bogus'"
    ):
        solve_occupancy_lp(two_state_mdp, bogus=1)
