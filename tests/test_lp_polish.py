"""The LP's polish (exact policy iteration from the LP's policy) and infeasible actions in the LP.

Oracles: exactrl.dp.policy_iteration (a different algorithm: Howard's iteration from the greedy
policy of r, not from the LP's policy), closed forms, dense value iteration and brute force over
the deterministic policies that use feasible actions only, written here.
"""

from __future__ import annotations

import itertools

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from exactrl import TabularMDP, dp, envs
from lp_models import solve_occupancy_lp
from tests.strategies import mdps
from tests.test_lp_multichain import brute_force_gain

#: The brief's target: the LP's V equals the DP solvers' to 1e-9 for γ up to 0.999.
POLISHED_ATOL = 1e-9
#: The conic certificate (Clarabel, gap tolerance 1e-10), relative to the value scale.
CONIC_RTOL = 1e-7
#: Hypothesis examples (each a few small conic solves and at most 3^4 dense solves).
EXAMPLES = 25


# ------------------------------------------------------------------ the polish


@pytest.mark.parametrize("gamma", [0.9, 0.99, 0.999])
@pytest.mark.parametrize(
    "env", ["nchain", "gridmaze:map=fourrooms,slip=0.2", "gridmaze:size=12,slip=0.1"]
)
def test_polished_lp_matches_policy_iteration(env, gamma):
    """V, Q, objective and the policy's value match policy iteration to 1e-9; without the polish
    the conic V is 2e-8 off on NChain at γ = 0.999."""
    mdp = envs.make(env, gamma=gamma)
    lp = solve_occupancy_lp(mdp)
    pi = dp.policy_iteration(mdp)
    assert lp.status == "optimal"
    assert np.max(np.abs(lp.V - pi.V)) <= POLISHED_ATOL
    assert np.max(np.abs(lp.Q - pi.Q)) <= POLISHED_ATOL
    assert lp.extras["polished_objective"] == pytest.approx(
        (1.0 - gamma) * (mdp.nu0 @ pi.V), abs=POLISHED_ATOL
    )
    assert dp.policy_value(mdp, lp.policy) == pytest.approx(mdp.nu0 @ pi.V, abs=POLISHED_ATOL)
    assert np.array_equal(lp.extras["policy_greedy"], dp.greedy_policy(lp.Q))
    # The polished certificate is that of the returned V.
    polished = dp.certify(mdp, lp.V)
    assert lp.certificate["polished_bellman_residual"] == polished["bellman_residual"]
    assert lp.certificate["polished_error_bound"] == polished["error_bound"]
    assert lp.certificate["polished_error_bound"] < 1e-8
    # The conic certificate keeps its meaning: it bounds the conic V's distance to V*.
    V_conic = lp.extras["conic_V"]
    assert dp.certify(mdp, V_conic)["error_bound"] == lp.certificate["error_bound"]
    assert np.max(np.abs(V_conic - pi.V)) <= (
        lp.certificate["error_bound"] + pi.certificate["error_bound"]
    )
    assert lp.certificate["polish_shift"] == np.max(np.abs(lp.V - V_conic))
    scale = max(1.0, float(np.abs(pi.V).max()))
    for key in ("duality_gap", "flow_residual", "primal_infeasibility", "dual_infeasibility"):
        assert lp.certificate[key] < CONIC_RTOL * scale, key
    # objective keeps its meaning, the conic primal's <p*, r>.
    assert lp.objective == lp.extras["conic_objective"]
    assert lp.objective == pytest.approx(np.sum(lp.extras["p"] * mdp.r), abs=1e-12 * scale)
    assert lp.objective == pytest.approx(
        lp.extras["polished_objective"], abs=CONIC_RTOL * (1.0 - gamma) * scale
    )
    assert lp.extras["polish_steps"] >= 1


def test_polish_replaces_the_uniform_rows_of_massless_states():
    """State 1 is never visited from ν0 = state 0: the conic policy is uniform there, the
    polished one greedy, and V(1) is V*(1), not the value of the uniform row."""
    P = np.zeros((2, 2, 2))
    P[0, :, 0] = 1.0  # state 0 absorbing, pays 1
    P[1, 0, 0] = P[1, 1, 1] = 1.0  # state 1: a0 -> 0 paying 0, a1 stays paying 2
    mdp = TabularMDP(P=P, r=[[1.0, 1.0], [0.0, 2.0]], gamma=0.9, nu0=[1.0, 0.0])
    lp = solve_occupancy_lp(mdp)
    assert lp.extras["conic_policy"][1].tolist() == [0.5, 0.5]
    assert lp.policy[1].tolist() == [0.0, 1.0]
    assert lp.V == pytest.approx([10.0, 20.0], abs=1e-12)


# ------------------------------------------------------------------ infeasible actions


def brute_force_values(mdp: TabularMDP) -> np.ndarray:
    """V* = max over deterministic policies using feasible actions of (I - γ P_d)^-1 r_d."""
    S = mdp.num_states
    P = mdp.dense_P()
    best = np.full(S, -np.inf)
    for actions in itertools.product(*(np.flatnonzero(row) for row in mdp.actions)):
        actions = np.array(actions)
        P_d, r_d = P[np.arange(S), actions], mdp.r[np.arange(S), actions]
        best = np.maximum(best, np.linalg.solve(np.eye(S) - mdp.gamma * P_d, r_d))
    return best


def assert_respects_mask(mdp: TabularMDP, lp) -> None:
    infeasible = ~mdp.actions
    assert np.all(lp.policy[infeasible] == 0.0)
    assert np.all(lp.extras["conic_policy"][infeasible] == 0.0)
    assert np.all(lp.extras["p"][infeasible] == 0.0)
    assert np.all(lp.Q[infeasible] == -np.inf) and np.all(np.isfinite(lp.Q[~infeasible]))
    assert np.all(lp.extras["conic_Q"][infeasible] == -np.inf)
    assert np.all(lp.extras["policy_greedy"][infeasible] == 0.0)


def test_quantecon_puterman_example_with_an_infeasible_action():
    """QuantEcon's test_ddp.py (Puterman 2005, §3.1): R = [[5, 10], [-1, -inf]], β = 0.95;
    v* = (-8.57142857, -20) = (-60/7, -20), σ* = (0, 0)."""
    P = np.zeros((2, 2, 2))
    P[0, 0] = [0.5, 0.5]
    P[0, 1] = [0.0, 1.0]
    P[1, :] = [0.0, 1.0]
    mdp = TabularMDP(P=P, r=[[5.0, 10.0], [-1.0, -np.inf]], gamma=0.95)
    lp = solve_occupancy_lp(mdp)
    assert lp.V == pytest.approx([-60.0 / 7.0, -20.0], abs=1e-12)
    assert lp.policy.tolist() == [[1.0, 0.0], [1.0, 0.0]]
    assert_respects_mask(mdp, lp)


def best_action_masked() -> TabularMDP:
    """Three actions; the best reward of each state is an infeasible action (mask False).

    - 0: a0 stays paying 1; a1 stays paying 5 (infeasible); a2 -> 1 paying 0.
    - 1: a0 -> 0 paying 0; a1 stays paying 1.05; a2 stays paying 100 (infeasible).
    γ = 0.9, ν0 = state 0: V*(1) = 1.05 / 0.1 = 10.5 > 0.9 * 10, V*(0) = max(10, 0.9 * 10.5)
    = 10 (stay), so state 1 gets no mass. Without the mask V* = (0.9 * 1000, 1000).
    """
    S, A = 2, 3
    P = np.zeros((S, A, S))
    P[0, 0, 0] = P[0, 1, 0] = P[0, 2, 1] = 1.0
    P[1, 0, 0] = P[1, 1, 1] = P[1, 2, 1] = 1.0
    r = [[1.0, 5.0, 0.0], [0.0, 1.05, 100.0]]
    mask = [[True, False, True], [True, True, False]]
    return TabularMDP(P=P, r=r, gamma=0.9, nu0=[1.0, 0.0], actions=mask)


def test_lp_never_chooses_an_infeasible_action_even_if_it_pays_most():
    mdp = best_action_masked()
    lp = solve_occupancy_lp(mdp)
    assert brute_force_values(mdp) == pytest.approx([10.0, 10.5], abs=1e-12)
    assert lp.V == pytest.approx([10.0, 10.5], abs=1e-12)
    assert lp.extras["conic_V"] == pytest.approx([10.0, 10.5], abs=1e-7)
    assert lp.extras["polished_objective"] == pytest.approx(0.1 * 10.0, abs=1e-12)
    assert lp.policy.tolist() == [[1.0, 0.0, 0.0], [0.0, 1.0, 0.0]]
    # State 1 has no mass: the conic policy is uniform over its feasible actions.
    assert lp.extras["conic_policy"][1].tolist() == [0.5, 0.5, 0.0]
    assert_respects_mask(mdp, lp)
    r = [[1.0, 5.0, 0.0], [0.0, 1.05, 100.0]]
    unmasked = solve_occupancy_lp(TabularMDP(P=mdp.P, r=r, gamma=0.9, nu0=mdp.nu0))
    assert unmasked.V == pytest.approx([900.0, 1000.0], abs=1e-9)  # the mask is what matters


@pytest.mark.parametrize(
    ("extra_infeasible", "nu0", "g_star"),
    [
        (None, [1.0, 0.0], [1.05, 1.05]),  # 0 -> 1 is worth it at γ = 1 (communicating)
        ((0, 2), [0.5, 0.5], [1.0, 1.05]),  # without 0 -> 1: multichain, <ν0, g*> = 1.025
    ],
)
def test_average_reward_lp_respects_the_mask(extra_infeasible, nu0, g_star):
    base = best_action_masked()
    mask = np.array(base.actions)
    if extra_infeasible is not None:
        mask[extra_infeasible] = False
    mdp = TabularMDP(P=base.P, r=base.r, gamma=1.0, nu0=nu0, actions=mask)
    assert brute_force_gain(mdp) == pytest.approx(g_star, abs=1e-12)
    lp = solve_occupancy_lp(mdp)
    pi = dp.multichain_policy_iteration(mdp)
    assert lp.extras["gain_vector"] == pytest.approx(g_star, abs=1e-12)
    assert pi.extras["gain_vector"] == pytest.approx(g_star, abs=1e-12)
    assert lp.objective == pytest.approx(np.dot(nu0, g_star), abs=1e-12)
    assert lp.extras["conic_gain_vector"] == pytest.approx(g_star, abs=1e-7)
    assert_respects_mask(mdp, lp)
    assert np.all(pi.policy[~mdp.actions] == 0.0) and np.all(pi.Q[~mdp.actions] == -np.inf)


def test_quantecon_simple_optimal_growth_with_infeasible_actions():
    """QuantEcon's finite_dp_og_example (B = 10, M = 5, α = 0.5, β = 0.9): R = (s - a)^α for
    a <= s, -inf otherwise; Q(s' | s, a) = 1/(B + 1) for a <= s' <= a + B. Oracle: dense value
    iteration, 600 sweeps (0.9^600 * |V| < 1e-25)."""
    B, M, alpha, beta = 10, 5, 0.5, 0.9
    n, m = B + M + 1, M + 1
    s, a = np.meshgrid(np.arange(n), np.arange(m), indexing="ij")
    R = np.where(a <= s, np.maximum(s - a, 0) ** alpha, -np.inf)
    Q = np.zeros((n, m, n))
    for action in range(m):
        Q[:, action, action : action + B + 1] = 1.0 / (B + 1)
    mdp = TabularMDP(P=Q, r=R, gamma=beta)
    V = np.zeros(n)
    for _ in range(600):
        V = np.max(R + beta * Q @ V, axis=1)
    lp = solve_occupancy_lp(mdp)
    assert np.max(np.abs(lp.V - V)) <= POLISHED_ATOL
    assert_respects_mask(mdp, lp)
    sigma = np.argmax(R + beta * Q @ V, axis=1)
    assert np.array_equal(np.argmax(lp.policy, axis=1), sigma)


@st.composite
def masked_mdps(draw, gamma: float | None = None):
    """A random MDP (up to 4 states, 3 actions) with a random mask, every state keeping at least
    one feasible action."""
    mdp = draw(mdps(max_states=4, max_actions=3))
    rng = np.random.default_rng(draw(st.integers(0, 2**32 - 1)))
    mask = rng.random((mdp.num_states, mdp.num_actions)) < 0.6
    mask[np.arange(mdp.num_states), rng.integers(mdp.num_actions, size=mdp.num_states)] = True
    return TabularMDP(
        P=mdp.P,
        r=mdp.r,
        gamma=mdp.gamma if gamma is None else gamma,
        nu0=mdp.nu0,
        actions=mask,
    )


@settings(max_examples=EXAMPLES)
@given(masked_mdps())
def test_property_lp_with_a_mask_equals_brute_force(mdp):
    """Property: with random infeasible pairs, the LP's V is the brute-force optimum over the
    feasible deterministic policies, and no infeasible pair is ever used."""
    V_star = brute_force_values(mdp)
    lp = solve_occupancy_lp(mdp)
    assert np.max(np.abs(lp.V - V_star)) <= POLISHED_ATOL * max(1.0, float(np.abs(V_star).max()))
    assert_respects_mask(mdp, lp)


@settings(max_examples=EXAMPLES)
@given(masked_mdps(gamma=1.0))
def test_property_average_reward_lp_with_a_mask_equals_brute_force(mdp):
    """Property: the same at γ = 1 (gains; the masked MDPs are often multichain)."""
    g_star = brute_force_gain(mdp)
    lp = solve_occupancy_lp(mdp)
    scale = max(1.0, float(np.abs(mdp.finite_r).max()))
    assert lp.extras["gain_vector"] == pytest.approx(g_star, abs=1e-8 * scale)
    assert lp.objective == pytest.approx(mdp.nu0 @ g_star, abs=1e-8 * scale)
    assert_respects_mask(mdp, lp)
