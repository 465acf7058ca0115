"""REPS / Q-REPS as a new user runs them (issue 8, items 3-6, and infeasible actions).

- the conic REPS step on occupancies that underflow (log p0 = -inf in float64's linear space);
- the solver's own step policies at alpha up to 1e6 pass the policy check, on every route;
- with features, no proximal-point bound is reported (it does not hold), and ``flow_residual``
  means one thing on every route;
- ``status`` (the exact steps) is kept apart from ``converged`` (whether pi_K is optimal);
- infeasible actions: the iterated algorithms find the best *feasible* policy, checked against
  brute force over the deterministic feasible policies.
"""

from __future__ import annotations

import itertools
import json
import warnings

import numpy as np
import pytest
import scipy.sparse as sp

from exactrl import TabularMDP, cli, envs
from exactrl._duals import CONVERGED_ATOL, CONVERGED_RTOL, optimal_reference
from exactrl.errors import InvalidInputError
from exactrl.features import gridmaze_coarse
from exactrl.qreps import FLOW_TOL, _qreps_step, qreps, qreps_step
from exactrl.reps import reps
from exactrl.sampled import minmax_qreps, sampled_reps
from lp_models.qreps import qreps_step_cvxpy
from lp_models.reps import reps_step_cvxpy

#: NChain's optimal value from state 0 (gamma 0.99), by policy iteration in optimal_reference.
NCHAIN_J_STAR = optimal_reference(envs.make("nchain"))[0]
#: Two exact routes (L-BFGS/Newton vs Clarabel at 1e-12 gap tolerances) give J(pi_k) within this.
ROUTE_ATOL = 1e-6
#: Row sums of a policy computed in log space and normalized: a few float64 roundoffs.
ROW_SUM_ATOL = 1e-12


def _run(capsys, *argv: str) -> tuple[int, str, str]:
    status = cli.main(list(argv))
    captured = capsys.readouterr()
    return status, captured.out, captured.err


# --------------------------------------------------------------------------------- item 3


@pytest.mark.parametrize(
    "gamma, iterations", [(0.99, 6), (0.99, 20), (1.0, 20)], ids=["K=6", "K=20", "gamma=1"]
)
def test_conic_reps_on_underflowing_occupancies_matches_the_exact_route(gamma, iterations):
    """Property: the conic REPS iterates equal the L-BFGS/Newton ones (oracle) although p_k
    underflows to 0 in linear space on some pairs after a few steps (log p0 < -745)."""
    mdp = envs.make("nchain", gamma=gamma)
    exact = reps(mdp, iterations=iterations)
    with warnings.catch_warnings():
        warnings.simplefilter("error")  # the old route leaked "divide by zero in log"
        conic = reps(mdp, iterations=iterations, step=reps_step_cvxpy)
    np.testing.assert_allclose(
        conic.extras["history"], exact.extras["history"], rtol=0, atol=ROUTE_ATOL
    )
    assert abs(conic.certificate["policy_gap"]) <= ROUTE_ATOL


def test_cli_reps_cvxpy_runs_with_the_defaults(capsys):
    status, out, err = _run(capsys, "solve", "reps", "nchain", "--method", "cvxpy", "--json")
    assert status == 0 and err == "", err
    record = json.loads(out)
    assert record["status"] == "optimal" and record["converged"] is True


# --------------------------------------------------------------------------------- item 4


@pytest.mark.parametrize("alpha", [1e5, 1e6])
@pytest.mark.parametrize("route", ["exact", "cvxpy"])
def test_large_alpha_policies_are_distributions(alpha, route):
    """The solver's own step policies pass the policy check (rows sum to 1 within 1e-9) at
    alpha up to 1e6, and the iterates still reach J* (oracle: policy iteration)."""
    mdp = envs.make("nchain")
    step = qreps_step_cvxpy if route == "cvxpy" else qreps_step
    solution = qreps(mdp, alpha=alpha, step=step)
    assert np.all(np.abs(solution.policy.sum(axis=1) - 1.0) <= ROW_SUM_ATOL)
    assert solution.certificate["policy_gap"] <= 1e-6 * NCHAIN_J_STAR


@pytest.mark.parametrize("alpha", [1e5, 1e6])
def test_large_alpha_lbfgs_route_step_is_a_distribution(alpha):
    step = _qreps_step(envs.make("nchain"), eta=10.0, alpha=alpha, route="lbfgs")
    assert np.all(np.abs(step.policy.sum(axis=1) - 1.0) <= ROW_SUM_ATOL)
    assert step.certificate["flow_residual"] <= FLOW_TOL


@pytest.mark.parametrize("alpha", ["1e5", "1e6"])
def test_cli_large_alpha_every_command(capsys, alpha):
    for argv in (
        ("solve", "qreps", "nchain", "--alpha", alpha),
        ("solve", "qreps", "nchain", "--alpha", alpha, "--method", "cvxpy"),
        ("sample", "qreps", "nchain", "--alpha", alpha, "--steps", "200"),
    ):
        status, _, err = _run(capsys, *argv)
        assert status == 0, (argv, err)


def test_sampled_qreps_large_alpha_policy_is_a_distribution():
    rng = np.random.default_rng(0)
    solution = minmax_qreps(
        envs.make("nchain"),
        eta=10.0,
        alpha=1e6,
        iterations=2,
        transitions=500,
        steps=100,
        beta=0.5,
        beta_prime=0.1,
        rng=rng,
    )
    assert np.all(np.abs(solution.policy.sum(axis=1) - 1.0) <= ROW_SUM_ATOL)


# --------------------------------------------------------------------------------- item 5


def _feature_runs():
    umaze = envs.load_maze("umaze")
    small = envs.load_maze("umaze", slip=0.1)
    return [("umaze", umaze, 0.99), ("umaze-slip", small, 0.9)]


@pytest.mark.parametrize("block", [1, 2])
@pytest.mark.parametrize("name, maze, gamma", _feature_runs(), ids=["umaze", "umaze-slip"])
def test_qreps_bound_is_reported_only_where_it_holds(name, maze, gamma, block):
    """Property: a printed gap_bound holds against the exact J* - J(pi_K) (oracle: policy
    iteration and exact policy evaluation); coarse:1 is tabular (the bound is reported and
    holds), coarse:2 is not (the bound would fail: umaze gives gap 8.59 > 2.45) and is absent."""
    mdp = maze.to_mdp(gamma)
    phi, _ = gridmaze_coarse(maze, block)
    solution = qreps(mdp, phi=phi)
    certificate = solution.certificate
    scale = 1e-9 * max(1.0, abs(NCHAIN_J_STAR))
    assert certificate["policy_gap"] >= -scale
    if block == 1:
        assert certificate["policy_gap"] <= certificate["gap_bound"] + scale
    else:
        assert "gap_bound" not in certificate
        # features: flow_residual is the residual of phi^T d = phi^T p, the gradient
        assert certificate["flow_residual"] == certificate["feature_residual"] <= 1e-7


@pytest.mark.parametrize("block", [1, 2])
@pytest.mark.parametrize("name, maze, gamma", _feature_runs(), ids=["umaze", "umaze-slip"])
def test_reps_bound_is_reported_only_where_it_holds(name, maze, gamma, block):
    mdp = maze.to_mdp(gamma)
    _, psi = gridmaze_coarse(maze, block)
    solution = reps(mdp, psi=psi)
    certificate = solution.certificate
    assert certificate["policy_gap"] >= -1e-9
    if block == 1:
        assert certificate["policy_gap"] <= certificate["gap_bound"] + 1e-9
    else:
        assert "gap_bound" not in certificate


def test_flow_residual_means_one_thing_on_both_routes():
    """Tabular: max|log d - log p| over the support of the point theta* implies, on the exact
    and the conic route (which resolves light pairs only to tolerance / mass, so its value
    there is larger, but it is the same quantity: both are small on a well-conditioned MDP);
    the conic primal's constraint residual is ``primal_flow_residual``."""
    mdp = envs.make("nchain", gamma=0.9)
    exact = qreps_step(mdp, eta=1.0, alpha=1.0)
    conic = qreps_step_cvxpy(mdp, eta=1.0, alpha=1.0)
    assert exact.certificate["flow_residual"] <= FLOW_TOL
    assert conic.certificate["flow_residual"] <= 1e-5
    assert conic.certificate["primal_flow_residual"] <= 1e-8
    # the same flows, so the same residual to the conic accuracy
    np.testing.assert_allclose(conic.p, exact.p, atol=1e-7)
    reps_exact = reps(mdp, iterations=1).certificate["flow_residual"]
    reps_conic = reps(mdp, iterations=1, step=reps_step_cvxpy).certificate["flow_residual"]
    assert reps_exact <= FLOW_TOL and reps_conic <= 1e-5


def test_cli_features_run_prints_no_bound(capsys):
    status, out, err = _run(
        capsys, "solve", "qreps", "gridmaze:map=umaze", "--features", "coarse:2", "--json"
    )
    assert status == 0, err
    record = json.loads(out)
    assert "gap_bound" not in record["certificate"]
    assert record["converged"] is False and record["status"] == "optimal"
    assert record["steps_status"] == "optimal"


# --------------------------------------------------------------------------------- item 6


def test_status_is_the_steps_converged_is_the_iterates():
    """One step at small temperatures is solved exactly (status optimal) but pi_1 is far from
    pi* (converged False); the default run converges (gap 0 against J* by policy iteration)."""
    mdp = envs.make("nchain")
    short = qreps(mdp, eta=0.1, alpha=0.1, iterations=1)
    assert short.status == short.extras["steps_status"] == "optimal"
    gap = short.certificate["policy_gap"]
    assert gap > CONVERGED_RTOL * abs(NCHAIN_J_STAR) + CONVERGED_ATOL
    assert short.extras["converged"] is False
    full = qreps(mdp)
    assert full.extras["converged"] is True
    assert full.extras["convergence_tol"] == CONVERGED_RTOL * abs(NCHAIN_J_STAR) + CONVERGED_ATOL
    short_reps = reps(mdp, eta=0.01, iterations=1)
    assert short_reps.status == "optimal" and short_reps.extras["converged"] is False


def test_cli_table_says_whether_pi_k_converged(capsys):
    status, out, _ = _run(capsys, "solve", "qreps", "nchain")
    assert status == 0
    assert "  converged    yes: J* - J(pi_K) = 0 <=" in out
    status, out, _ = _run(
        capsys, "solve", "qreps", "nchain", "--eta", "0.1", "--alpha", "0.1", "--iterations", "1"
    )
    assert status == 0
    assert "  converged    NO: J* - J(pi_K) =" in out
    assert "status 'optimal' is that of the 1 exact steps, not of pi_K" in out


# ---------------------------------------------------------------------- infeasible actions


def _masked_mdp(gamma: float = 0.9) -> tuple[TabularMDP, np.ndarray]:
    """4 states, 3 actions; the infeasible pairs pay 50 (10x any feasible reward) and lead to
    the best state: an algorithm that used them would pick them."""
    rng = np.random.default_rng(3)
    S, A = 4, 3
    P = rng.uniform(size=(S, A, S)) ** 3
    r = rng.uniform(0.0, 5.0, size=(S, A))
    actions = np.ones((S, A), dtype=bool)
    actions[0, 2] = actions[1, 0] = actions[2, 2] = actions[3, 1] = False
    best = int(np.argmax(r.max(axis=1)))
    P[~actions] = np.eye(S)[best]
    r[~actions] = 50.0
    P /= P.sum(axis=2, keepdims=True)
    nu0 = np.full(S, 1.0 / S)
    return TabularMDP(P=P, r=r, gamma=gamma, nu0=nu0, actions=actions), actions


def _policy_value(mdp: TabularMDP, policy: np.ndarray) -> float:
    """<nu0, V^pi> by one linear solve on finite_r (independent of exactrl.dp)."""
    S, A = mdp.num_states, mdp.num_actions
    P = mdp.P.toarray().reshape(S, A, S)
    P_pi = np.einsum("sa,sat->st", policy, P)
    r_pi = np.einsum("sa,sa->s", policy, mdp.finite_r)
    V = np.linalg.solve(np.eye(S) - mdp.gamma * P_pi, r_pi)
    return float(mdp.nu0 @ V)


def _brute_force(mdp: TabularMDP, actions: np.ndarray) -> float:
    """max over the deterministic feasible policies of <nu0, V^pi>."""
    S, A = actions.shape
    choices = [np.flatnonzero(actions[s]) for s in range(S)]
    best = -np.inf
    for pick in itertools.product(*choices):
        policy = np.zeros((S, A))
        policy[np.arange(S), pick] = 1.0
        best = max(best, _policy_value(mdp, policy))
    return best


#: Q-REPS/REPS at eta = alpha = 20, K = 30 (conic REPS: eta = 5, K = 10; at eta = 20 Clarabel
#: stalls at 'optimal_inaccurate' on this MDP's REPS dual) on the 4-state MDP: pi_K within
#: this of J*.
MASK_VALUE_RTOL = 1e-6


@pytest.mark.parametrize("algorithm", ["qreps", "reps", "qreps-cvxpy", "reps-cvxpy"])
def test_masked_mdp_reaches_the_best_feasible_policy(algorithm):
    mdp, actions = _masked_mdp()
    J_feasible = _brute_force(mdp, actions)
    if algorithm.startswith("qreps"):
        step = qreps_step_cvxpy if algorithm.endswith("cvxpy") else qreps_step
        solution = qreps(mdp, eta=20.0, alpha=20.0, iterations=30, step=step)
    else:
        step = reps_step_cvxpy if algorithm.endswith("cvxpy") else None
        kwargs = {} if step is None else {"step": step}
        eta, K = (20.0, 30) if step is None else (5.0, 10)
        solution = reps(mdp, eta=eta, iterations=K, **kwargs)
    assert np.all(solution.policy[~actions] == 0.0)
    assert np.all(np.isneginf(solution.Q[~actions]))
    assert np.all(np.isfinite(solution.Q[actions]))
    J = _policy_value(mdp, solution.policy)
    assert J == pytest.approx(J_feasible, rel=MASK_VALUE_RTOL)
    # the infeasible actions would be better: the unmasked MDP's optimum is higher
    unmasked = TabularMDP(P=mdp.P, r=np.where(actions, mdp.r, 50.0), gamma=mdp.gamma, nu0=mdp.nu0)
    assert optimal_reference(unmasked)[0] > J_feasible + 1.0


def test_masked_sampled_versions_never_use_an_infeasible_action():
    mdp, actions = _masked_mdp()
    rng = np.random.default_rng(0)
    q = minmax_qreps(
        mdp,
        eta=5.0,
        alpha=5.0,
        iterations=2,
        transitions=400,
        steps=200,
        beta=0.5,
        beta_prime=0.1,
        rng=rng,
    )
    assert np.all(q.policy[~actions] == 0.0) and np.all(np.isneginf(q.Q[~actions]))
    r = sampled_reps(mdp, eta=5.0, iterations=2, transitions=400, rng=rng)
    assert np.all(r.policy[~actions] == 0.0)


def test_masked_start_policy_with_infeasible_mass_is_rejected():
    mdp, actions = _masked_mdp()
    uniform = np.full(actions.shape, 1.0 / actions.shape[1])
    for solve in (qreps, reps):
        with pytest.raises(InvalidInputError, match=r"pi0 must put no mass on infeasible"):
            solve(mdp, pi0=uniform, iterations=1)
    log_p0 = np.log(np.full(actions.shape, 1.0 / actions.size))
    with pytest.raises(InvalidInputError, match=r"log_p0 must be -inf .* on infeasible"):
        qreps_step(mdp, eta=1.0, alpha=1.0, log_p0=log_p0)
    with pytest.raises(InvalidInputError, match=r"log_p0 must be -inf .* on infeasible"):
        reps_step_cvxpy(mdp, eta=1.0, log_p0=log_p0)


def test_unmasked_results_unchanged_by_the_mask_code():
    """Without infeasible actions the default start is the old np.full(1/A) exactly."""
    mdp = envs.make("nchain")
    a = qreps(mdp, iterations=2)
    b = qreps(mdp, iterations=2, pi0=np.full((5, 2), 0.5))
    assert np.array_equal(a.policy, b.policy) and np.array_equal(a.V, b.V)
    assert sp.issparse(mdp.P)


@pytest.mark.parametrize("method", ["lbfgs", "cvxpy"])
def test_a_state_without_mass_gets_the_feasible_uniform_policy(method):
    """State 0 is never reached from nu0 = state 1, and its action 1 is infeasible: the steps
    give it the uniform policy over its feasible actions (action 0), which the exact policy
    evaluation accepts (it used to get 1/2 on the infeasible action, and the run failed)."""
    P = np.zeros((2, 2, 2))
    P[0, 0, 1] = P[1, 0, 1] = P[1, 1, 1] = 1.0
    mdp = TabularMDP(P=P, r=[[0.0, -np.inf], [1.0, 0.0]], gamma=0.9, nu0=[0.0, 1.0])
    for solve, conic in ((reps, reps_step_cvxpy), (qreps, qreps_step_cvxpy)):
        kwargs = {"step": conic} if method == "cvxpy" else {}
        solution = solve(mdp, iterations=3, **kwargs)
        assert solution.policy[0].tolist() == [1.0, 0.0]
        assert solution.Q[0, 1] == -np.inf
