"""REPS: gradients, NChain known answers (incl. gamma = 1), duality, error paths."""

from __future__ import annotations

import numpy as np
import pytest
import scipy.optimize
from hypothesis import given, settings
from hypothesis import strategies as st

from exactrl import TabularMDP, dp, envs
from exactrl._duals import log_occupancy, safe_log
from exactrl.errors import InvalidInputError, SolverError
from exactrl.features import gridmaze_coarse
from exactrl.reps import (
    FLOW_TOL,
    ROUTES,
    InactiveConstraintError,
    _reps_step,
    reps,
    reps_constrained_dual,
    reps_dual,
    reps_step,
)
from tests.strategies import mdps

#: Forward-difference error of check_grad relative to the gradient's size (curvature ~ eta).
GRAD_RTOL = 1e-5
NCHAIN_AVERAGE_REWARD = 3.6768
MIN_GAMMA = 1e-3  # see tests/test_qreps.py


def _log_p0(rng, low):
    log_p0 = rng.uniform(low, 0.0, size=(5, 2))
    log_p0[0, 0] = 0.0
    return log_p0 - np.logaddexp.reduce(log_p0.ravel())


@pytest.mark.parametrize("eta", [0.5, 10.0, 1e3])
@pytest.mark.parametrize("low", [-5.0, -1500.0])
def test_check_grad_reps_dual(eta, low):
    mdp = envs.make("nchain", gamma=0.95)
    rng = np.random.default_rng(0)
    log_p0 = _log_p0(rng, low)

    def f(t):
        return reps_dual(t, mdp, psi=None, log_p0=log_p0, eta=eta)

    for _ in range(3):
        theta = rng.normal(size=5) * 10.0 / eta
        err = scipy.optimize.check_grad(lambda t: f(t)[0], lambda t: f(t)[1], theta)
        assert err <= GRAD_RTOL * (1 + np.linalg.norm(f(theta)[1])) * max(1.0, eta / 10)


@pytest.mark.parametrize("eta", [0.05, 1.0, 1e3])
@pytest.mark.parametrize("low", [-5.0, -1500.0])
def test_check_grad_constrained_dual(eta, low):
    mdp = envs.make("nchain", gamma=1.0)
    rng = np.random.default_rng(1)
    log_p0 = _log_p0(rng, low)

    def f(x):
        return reps_constrained_dual(x, mdp, psi=None, log_p0=log_p0, epsilon=0.3)

    x = np.append(rng.normal(size=5), eta)
    value, grad = f(x)
    err = scipy.optimize.check_grad(lambda t: f(t)[0], lambda t: f(t)[1], x)
    # plus the roundoff of a forward difference, eps |g| / h ~ 1e-7 |g| (g ~ eta * epsilon)
    assert err <= GRAD_RTOL * (1 + np.linalg.norm(grad)) * max(1.0, 1.0 / eta) + 1e-7 * abs(value)


def test_check_grad_coarse_features():
    maze = envs.load_maze("umaze")
    mdp = maze.to_mdp(0.9)
    _, psi = gridmaze_coarse(maze, 2)
    log_p0 = log_occupancy(mdp, np.full((mdp.num_states, 4), 0.25))
    theta = np.random.default_rng(2).normal(size=psi.shape[1])

    def f(t):
        return reps_dual(t, mdp, psi=psi, log_p0=log_p0, eta=2.0)

    err = scipy.optimize.check_grad(lambda t: f(t)[0], lambda t: f(t)[1], theta)
    assert err <= GRAD_RTOL * (1 + np.linalg.norm(f(theta)[1]))


@pytest.mark.parametrize("gamma", [0.9, 0.99, 1.0])
def test_nchain_known_answer(gamma):
    """Exact REPS reaches the optimum, also at gamma = 1 (where the sampled paper version fails)."""
    mdp = envs.make("nchain", gamma=gamma)
    solution = reps(mdp, eta=10.0, iterations=10)
    J = solution.extras["history"][-1]
    expected = envs.nchain_optimal_values(gamma=gamma)[0] if gamma < 1 else NCHAIN_AVERAGE_REWARD
    assert J == pytest.approx(expected, rel=1e-9)
    assert np.all(np.diff(solution.extras["history"]) >= -1e-9 * abs(expected))
    assert solution.certificate["policy_gap"] <= solution.certificate["gap_bound"]


def test_tabular_step_is_an_occupancy_measure_and_gap_is_zero():
    mdp = envs.make("nchain", gamma=0.9)
    step = reps_step(mdp, eta=3.0)
    assert np.allclose(step.p, dp.occupancy_measure(mdp, step.policy), atol=1e-9)
    assert abs(step.certificate["duality_gap"]) <= 1e-8
    assert step.objective == pytest.approx((1 - mdp.gamma) * mdp.nu0 @ step.V, abs=1e-10)


def test_constrained_step_meets_the_kl_bound():
    mdp = envs.make("nchain", gamma=0.99)
    step = reps_step(mdp, epsilon=0.1)
    assert step.certificate["kl"] == pytest.approx(0.1, abs=1e-8)
    assert abs(step.certificate["duality_gap"]) <= 1e-7
    assert step.certificate["flow_residual"] <= FLOW_TOL


def test_constrained_iteration_stops_when_the_ball_holds_the_optimum():
    mdp = envs.make("nchain", gamma=0.9)
    with pytest.raises(InactiveConstraintError, match="KL constraint is inactive"):
        reps_step(mdp, epsilon=50.0)
    solution = reps(mdp, epsilon=0.5, iterations=4)
    assert np.all(np.diff(solution.extras["history"]) >= -1e-9)


def test_coarse_features_step():
    maze = envs.load_maze("umaze", slip=0.1)
    mdp = maze.to_mdp(0.9)
    _, psi = gridmaze_coarse(maze, 2)
    step = reps_step(mdp, eta=2.0, psi=psi)
    assert step.certificate["feature_residual"] <= 1e-7
    assert abs(step.certificate["duality_gap"]) <= 1e-7


@settings(max_examples=25, derandomize=True)
@given(mdps(max_states=6, max_actions=3, max_gamma=0.95))
def test_property_duality_gap_vanishes(mdp):
    """Property: dual value = primal value <p, r> - KL/eta at p* (oracle: strong duality)."""
    mdp = mdp.replace(gamma=max(mdp.gamma, MIN_GAMMA))
    step = reps_step(mdp, eta=2.0)
    assert abs(step.objective - step.primal_value) <= 1e-8 * (1 + abs(step.objective))
    assert np.allclose(step.p, dp.occupancy_measure(mdp, step.policy), atol=1e-8)


def test_errors():
    mdp = envs.make("nchain")
    with pytest.raises(InvalidInputError, match="exactly one of eta"):
        reps_step(mdp)
    with pytest.raises(InvalidInputError, match="exactly one of eta"):
        reps_step(mdp, eta=1.0, epsilon=0.1)
    with pytest.raises(InvalidInputError, match="exactly one of eta or epsilon"):
        reps(mdp, eta=1.0, epsilon=0.1)
    with pytest.raises(InvalidInputError, match="epsilon must be a positive"):
        reps_step(mdp, epsilon=-1.0)
    with pytest.raises(InvalidInputError, match="theta0 must have shape"):
        reps_step(mdp, eta=1.0, theta0=np.zeros(2))
    with pytest.raises(InvalidInputError, match=r"eta .* must be positive"):
        reps_constrained_dual(
            np.zeros(6), mdp, psi=None, log_p0=np.zeros((5, 2)) - np.log(10), epsilon=0.1
        )
    p0 = dp.occupancy_measure(mdp, np.full((5, 2), 0.5))
    p0[0] = 0.0
    with pytest.raises(InvalidInputError, match=r"state s = 0 \(a start state\).*without bound"):
        reps_step(mdp, eta=1.0, log_p0=safe_log(p0 / p0.sum()))


def test_large_sparse_steps_are_polished(monkeypatch):
    """On the L-BFGS route (the fallback of the Newton route), above POLISH_MAX_VARIABLES the Newton
    polish still runs when the Hessian is sparse (its LU is cheap there), and certifies what L-BFGS
    alone leaves at a flow residual of ~5e-7. The 1034-state maze stands in for the 10^5-state one
    (same 2-hop pattern, ~10 entries per row) by lowering the limit; a dense kernel is not
    polished."""
    from exactrl import reps as reps_module

    base = envs.make("gridmaze:size=38,slip=0.1")
    S = base.num_states
    mdp = base.replace(nu0=np.full(S, 1.0 / S))
    monkeypatch.setattr(reps_module, "POLISH_MAX_VARIABLES", 10)
    assert reps_module._polish_affordable(mdp, None, S)
    step = _reps_step(mdp, eta=1.0, route="lbfgs")
    assert step.status == "optimal" and step.certificate["flow_residual"] <= 1e-11
    assert abs(step.certificate["duality_gap"]) <= 1e-12
    monkeypatch.setattr(reps_module, "POLISH_MAX_SPARSE_VARIABLES", 10)
    assert not reps_module._polish_affordable(mdp, None, S)
    step = _reps_step(mdp, eta=1.0, route="lbfgs")
    assert step.certificate["flow_residual"] > 1e-11  # L-BFGS-B alone, for contrast

    monkeypatch.setattr(reps_module, "POLISH_MAX_SPARSE_VARIABLES", 10**6)
    dense = TabularMDP(P=np.full((40, 2, 40), 1 / 40), r=np.zeros((40, 2)), gamma=0.9)
    assert not reps_module._polish_affordable(dense, None, 40)  # 40 entries per row


#: The Newton and L-BFGS routes agree to this where both certify (flow residuals 1e-10 and below).
ROUTE_ATOL = 1e-9
#: States with at least this mass pin V to ROUTE_ATOL unweighted.
MASS_FLOOR = 1e-3


def _assert_routes_agree(mdp, **kwargs):
    newton = _reps_step(mdp, route="newton", **kwargs)
    lbfgs = _reps_step(mdp, route="lbfgs", **kwargs)
    assert newton.extras["route"] == "newton" and lbfgs.extras["route"] == "lbfgs"
    assert newton.status == "optimal"
    assert newton.certificate["flow_residual"] <= FLOW_TOL
    if lbfgs.status != "optimal":
        return  # only the Newton route certifies (test_newton_route_certifies_a_low_mass_state)
    scale = max(1.0, float(np.max(np.abs(lbfgs.V))))
    assert newton.objective == pytest.approx(lbfgs.objective, abs=ROUTE_ATOL * scale)
    assert newton.p == pytest.approx(lbfgs.p, abs=ROUTE_ATOL)
    # V(s) moves the log flow of s by eta * dV, so a certificate of FLOW_TOL pins V only to
    # FLOW_TOL / eta at a light state (L-BFGS leaves 3e-7 at a state of mass 6e-11, eta = 0.1):
    # compare V weighted by the state's mass, and unweighted where the mass is MASS_FLOOR or more.
    mass = newton.p.sum(axis=1)
    assert np.max(mass * np.abs(newton.V - lbfgs.V)) <= ROUTE_ATOL * scale
    heavy = mass >= MASS_FLOOR
    assert newton.V[heavy] == pytest.approx(lbfgs.V[heavy], abs=ROUTE_ATOL * scale)
    assert newton.eta == pytest.approx(lbfgs.eta, rel=ROUTE_ATOL)


@pytest.mark.parametrize("gamma", [0.5, 0.9, 0.99])
@pytest.mark.parametrize("eta", [0.5, 5.0, 50.0])
def test_newton_route_equals_lbfgs_route_nchain(gamma, eta):
    """Oracle: the L-BFGS-B route (a different algorithm on the same dual)."""
    _assert_routes_agree(envs.make("nchain", gamma=gamma), eta=eta)


def test_newton_route_in_constrained_steps():
    """Constrained REPS calls the regularized step inside its root-finding on eta."""
    mdp = envs.make("nchain", gamma=0.9)
    _assert_routes_agree(mdp, epsilon=0.1)
    step = reps_step(mdp, epsilon=0.1)
    assert step.extras["route"] == "newton"
    assert step.certificate["kl"] == pytest.approx(0.1, abs=1e-8)


@settings(max_examples=30, derandomize=True, deadline=None)
@given(mdps(max_states=6, max_actions=3, max_gamma=0.95), st.sampled_from([0.5, 2.0, 20.0]))
def test_property_newton_route_equals_lbfgs_route(mdp, eta):
    """Property: the Newton route certifies, and equals the L-BFGS-B route where that certifies
    too (oracle: a different algorithm on the same dual)."""
    mdp = mdp.replace(gamma=max(mdp.gamma, MIN_GAMMA))
    _assert_routes_agree(mdp, eta=eta)


def test_newton_route_certifies_a_single_start_maze():
    """L-BFGS-B stalls here (10^4 iterations, gradient 4e-8): the flow of the far corners is
    tiny. The Newton route certifies in a few sparse LUs."""
    mdp = envs.make("gridmaze:size=38,slip=0.1")
    step = reps_step(mdp, eta=1.0)
    assert step.status == "optimal" and step.certificate["flow_residual"] <= FLOW_TOL
    assert step.extras["route"] == "newton" and step.extras["factorizations"] <= 20
    assert abs(step.certificate["duality_gap"]) <= 1e-10
    assert np.allclose(step.p, dp.occupancy_measure(mdp, step.policy), atol=1e-10)


def test_newton_route_certifies_a_low_mass_state():
    """A small random MDP (tests/strategies.py, seed 0, sparse) where L-BFGS-B's answer meets
    the flow only in total variation (status "inaccurate", log flow residual 0.2, V off by 0.35
    at the state of least mass); the Newton route certifies it in log space. Oracle: p* is the
    occupancy measure of its own policy, state by state in log space."""
    S, A = 4, 2
    rng = np.random.default_rng(0)
    weights = rng.exponential(size=(S, A, S))
    keep = rng.random((S, A, S)) < 0.3
    keep |= weights == weights.max(axis=2, keepdims=True)
    P = np.where(keep, weights, 0.0)
    P /= P.sum(axis=2, keepdims=True)
    r = rng.normal(size=(S, A)) * 10.0
    mdp = TabularMDP(P=P, r=r, gamma=0.5, nu0=np.eye(S)[3])
    pi0 = np.random.default_rng(0).exponential(size=(S, A)) + 0.1  # tests/test_lp_duals.py
    log_p0 = log_occupancy(mdp, pi0 / pi0.sum(axis=1, keepdims=True))
    step = reps_step(mdp, eta=2.0, log_p0=log_p0)
    assert step.status == "optimal" and step.certificate["flow_residual"] <= FLOW_TOL
    occupancy = dp.occupancy_measure(mdp, step.policy)
    assert np.allclose(np.log(occupancy.sum(axis=1)), np.log(step.p.sum(axis=1)), atol=1e-9)
    assert _reps_step(mdp, eta=2.0, log_p0=log_p0, route="lbfgs").status == "inaccurate"


def test_routes_fall_back_and_fail_as_documented():
    mdp = envs.make("nchain", gamma=1.0)
    step = reps_step(mdp, eta=1.0)
    assert step.extras["route"] == "lbfgs" and "gamma = 1" in step.extras["newton_failure"]
    with pytest.raises(SolverError, match="Newton route failed: gamma = 1"):
        _reps_step(mdp, eta=1.0, route="newton")
    with pytest.raises(InvalidInputError, match="route must be one of"):
        _reps_step(mdp, eta=1.0, route="bfgs")
    assert ROUTES == ("auto", "newton", "lbfgs")


def test_newton_route_continuation_at_large_eta():
    """From the soft-Bellman start at eta = 100 Newton's line search stalls (the Jacobian is
    nearly singular far from the root); the continuation in eta certifies the step, where
    L-BFGS-B ends at a log flow residual of 23 (SolverError). Oracle: p* is the occupancy
    measure of its own policy (state flows compared in log space) and the duality gap is 0."""
    mdp = envs.make("gridmaze:size=9,slip=0.1", gamma=0.9)
    step = reps_step(mdp, eta=100.0)
    assert step.extras["route"] == "newton" and step.extras["continuation"]
    assert step.status == "optimal" and step.certificate["flow_residual"] <= FLOW_TOL
    assert abs(step.certificate["duality_gap"]) <= 1e-10 * max(1.0, abs(step.objective))
    occupancy = dp.occupancy_measure(mdp, step.policy).sum(axis=1)
    mass = step.p.sum(axis=1)
    reached = mass > 0
    assert np.allclose(np.log(occupancy[reached]), np.log(mass[reached]), atol=1e-8)
