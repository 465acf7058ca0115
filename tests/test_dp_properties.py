"""Property tests of exactrl.dp on random MDPs (tests/strategies.py), each naming its oracle."""

from __future__ import annotations

import math

import numpy as np
from hypothesis import given, settings
from hypothesis import strategies as st

from exactrl import dp
from tests.strategies import mdps, policies

#: Each solver certifies 1e-9 below; two of them can then differ by at most 2e-9.
SOLVER_TOL = 1e-9
AGREEMENT_ATOL = 1e-7
#: Dense LAPACK vs our sparse solve of the same system, values up to |r|/(1-γ) = 1000.
DENSE_ATOL = 1e-8
#: The flow constraint of the occupancy measure (the solve's residual is certified to 1e-14).
FLOW_ATOL = 1e-10

EXAMPLES = settings(max_examples=40)


def dense_policy_value(mdp, policy):
    """Oracle: V^π by np.linalg.solve of the dense system (I - γ P_π) V = r_π."""
    P_pi = np.einsum("sa,sat->st", policy, mdp.dense_P())
    r_pi = np.einsum("sa,sa->s", policy, mdp.r)
    return np.linalg.solve(np.eye(mdp.num_states) - mdp.gamma * P_pi, r_pi)


@EXAMPLES
@given(mdps())
def test_vi_pi_mpi_agree(mdp):
    """Property: VI, PI and MPI (numpy) return the same V* to 1e-7; oracle: each other."""
    vi = dp.value_iteration(mdp, tol=SOLVER_TOL)
    pi = dp.policy_iteration(mdp, tol=SOLVER_TOL)
    mpi = dp.modified_policy_iteration(mdp, tol=SOLVER_TOL, m=5, backend="numpy")
    np.testing.assert_allclose(vi.V, pi.V, atol=AGREEMENT_ATOL, rtol=0)
    np.testing.assert_allclose(mpi.V, pi.V, atol=AGREEMENT_ATOL, rtol=0)
    for solution in (vi, pi, mpi):
        assert solution.certificate["error_bound"] <= SOLVER_TOL
        assert solution.certificate["tol"] == SOLVER_TOL
        cert = dp.certify(mdp, solution.V)  # recomputed independently of the solver
        assert cert["error_bound"] <= SOLVER_TOL
        np.testing.assert_array_equal(solution.Q, mdp.backup(solution.V))
        assert math.isclose(
            solution.objective, math.fsum(mdp.nu0 * solution.V), rel_tol=1e-13, abs_tol=1e-13
        )


@EXAMPLES
@given(mdps(), st.sampled_from([1e-4, 1e-8]))
def test_value_iteration_guarantee(mdp, tol):
    """Property: ||V_vi - V*|| <= tol; oracle: dense solve of PI's optimal policy."""
    V_star = dense_policy_value(mdp, dp.policy_iteration(mdp, tol=1e-10).policy)
    assert np.max(np.abs(dp.value_iteration(mdp, tol=tol).V - V_star)) <= tol
    mpi = dp.modified_policy_iteration(mdp, tol=tol, backend="numpy")
    assert np.max(np.abs(mpi.V - V_star)) <= tol


@EXAMPLES
@given(st.data())
def test_policy_evaluation_matches_dense_solve(data):
    """Property: policy_evaluation = V^π; oracle: dense np.linalg.solve."""
    mdp = data.draw(mdps())
    policy = data.draw(policies(mdp.num_states, mdp.num_actions))
    V = dp.policy_evaluation(mdp, policy)
    np.testing.assert_allclose(V, dense_policy_value(mdp, policy), atol=DENSE_ATOL, rtol=0)
    assert dp.policy_value(mdp, policy) == np.float64(mdp.nu0 @ V)


@EXAMPLES
@given(st.data())
def test_occupancy_measure_properties(data):
    """Property: sum p = 1, p >= 0, the flow constraint, <p, r> = (1-γ)<ν0, V^π>.

    Oracle: the LP's constraints (DESIGN.md) and the dense policy value.
    """
    mdp = data.draw(mdps())
    policy = data.draw(policies(mdp.num_states, mdp.num_actions))
    p = dp.occupancy_measure(mdp, policy)
    assert p.shape == (mdp.num_states, mdp.num_actions) and np.all(p >= 0.0)
    assert abs(p.sum() - 1.0) < FLOW_ATOL
    inflow = mdp.gamma * (mdp.P.T @ p.ravel()) + (1.0 - mdp.gamma) * mdp.nu0
    assert np.max(np.abs(p.sum(axis=1) - inflow)) < FLOW_ATOL
    np.testing.assert_allclose(p, p.sum(axis=1, keepdims=True) * policy, atol=1e-15)
    value = (1.0 - mdp.gamma) * mdp.nu0 @ dense_policy_value(mdp, policy)
    assert abs(float(np.sum(p * mdp.r)) - value) < DENSE_ATOL


@EXAMPLES
@given(st.data())
def test_optimal_policy_dominates_random_policies(data):
    """Property: V* >= V^π in every state for any π; oracle: dense solve of V^π."""
    mdp = data.draw(mdps())
    policy = data.draw(policies(mdp.num_states, mdp.num_actions))
    solution = dp.policy_iteration(mdp, tol=SOLVER_TOL)
    assert np.all(solution.V >= dense_policy_value(mdp, policy) - DENSE_ATOL)
    assert solution.objective >= dp.policy_value(mdp, policy) - DENSE_ATOL
    # PI's policy is the one it evaluated: its exact value is the returned V.
    np.testing.assert_allclose(
        dense_policy_value(mdp, solution.policy), solution.V, atol=DENSE_ATOL, rtol=0
    )


@EXAMPLES
@given(mdps(max_gamma=0.9))
def test_average_reward_is_the_abelian_limit(mdp):
    """Property: g^π = lim (1-γ)<ν0, V^π_γ>; oracle: the dense value at γ = 1 - 1e-7."""
    policy = np.full((mdp.num_states, mdp.num_actions), 1.0 / mdp.num_actions)
    g = dp.policy_value(mdp.replace(gamma=1.0), policy)
    near = mdp.replace(gamma=1.0 - 1e-7)
    abel = 1e-7 * float(near.nu0 @ dense_policy_value(near, policy))
    # The gap is O(1-γ) times the bias: |r| <= 30 and small chains keep it below 1e-4.
    assert abs(g - abel) < 1e-4
    p = dp.occupancy_measure(mdp.replace(gamma=1.0), policy)
    assert abs(p.sum() - 1.0) < FLOW_ATOL
    assert abs(float(np.sum(p * mdp.r)) - g) < 1e-12
