"""Q-REPS: gradients, known answers on NChain, properties on random MDPs, error paths."""

from __future__ import annotations

import numpy as np
import pytest
import scipy.optimize
from hypothesis import given, settings
from hypothesis import strategies as st

from exactrl import TabularMDP, dp, envs
from exactrl import qreps as qreps_module
from exactrl._duals import log_occupancy, safe_log
from exactrl.errors import InvalidInputError, SolverError
from exactrl.features import gridmaze_coarse
from exactrl.qreps import FLOW_TOL, logistic_bellman_error, qreps, qreps_step
from tests.strategies import mdps, policies

#: Discounts below this make the default p0 (an occupancy measure) underflow to 0 on reachable
#: states (gamma = 5e-324 is a valid draw), which the support check rightly rejects.
MIN_GAMMA = 1e-3


def _usable(mdp):
    return mdp.replace(gamma=max(mdp.gamma, MIN_GAMMA))


#: check_grad compares with a forward difference of step ~1.5e-8: its error is about
#: step * curvature, and the curvature of G scales with eta + alpha, so the bound is relative.
GRAD_RTOL = 1e-5
#: Two exact routes (Q-REPS step vs dp.occupancy_measure) agree to solver accuracy.
EXACT_ATOL = 1e-8
#: Known NChain average reward (always forward, slip 0.2): 0.8 * 0.8^4 ... closed form 3.6768.
NCHAIN_AVERAGE_REWARD = 3.6768


def _random_logs(rng, S, A, low):
    """Log-distributions with entries down to ``low`` (far below -1000) and one -inf pair."""
    log_p0 = rng.uniform(low, 0.0, size=(S, A))
    log_p0[0, 0] = 0.0
    log_p0 -= np.logaddexp.reduce(log_p0.ravel())
    log_pi0 = rng.uniform(low, 0.0, size=(S, A))
    log_pi0 -= np.logaddexp.reduce(log_pi0, axis=1, keepdims=True)
    return log_p0, log_pi0


@pytest.mark.parametrize("eta, alpha", [(0.5, 2.0), (10.0, 1.0), (1e3, 1e3)])
@pytest.mark.parametrize("low", [-5.0, -1500.0])
def test_check_grad_logistic_bellman_error(eta, alpha, low):
    mdp = envs.make("nchain", gamma=0.95)
    rng = np.random.default_rng(0)
    log_p0, log_pi0 = _random_logs(rng, 5, 2, low)

    def f(t):
        return logistic_bellman_error(
            t, mdp, phi=None, log_p0=log_p0, log_pi0=log_pi0, eta=eta, alpha=alpha
        )

    for _ in range(3):
        theta = rng.normal(size=10) * (10.0 / eta)
        value, grad = f(theta)
        assert np.isfinite(value) and np.all(np.isfinite(grad))
        err = scipy.optimize.check_grad(lambda t: f(t)[0], lambda t: f(t)[1], theta)
        assert err <= GRAD_RTOL * (1.0 + np.linalg.norm(grad)) * max(1.0, (eta + alpha) / 10)


def test_check_grad_with_coarse_features_and_gamma_one():
    maze = envs.load_maze("umaze")
    mdp = maze.to_mdp(1.0)
    phi, _ = gridmaze_coarse(maze, 3)
    log_p0 = log_occupancy(mdp.replace(gamma=0.9), np.full((mdp.num_states, 4), 0.25))
    log_pi0 = np.full((mdp.num_states, 4), np.log(0.25))
    theta = np.random.default_rng(1).normal(size=phi.shape[1])

    def f(t):
        return logistic_bellman_error(
            t, mdp, phi=phi, log_p0=log_p0, log_pi0=log_pi0, eta=2.0, alpha=3.0
        )

    err = scipy.optimize.check_grad(lambda t: f(t)[0], lambda t: f(t)[1], theta)
    assert err <= GRAD_RTOL * (1.0 + np.linalg.norm(f(theta)[1]))


@pytest.mark.parametrize("gamma", [0.9, 0.99, 1.0])
def test_nchain_known_answer(gamma):
    """Iterated Q-REPS reaches the exhaustive-enumeration optimum (gamma < 1) / 3.6768 (gamma 1)."""
    mdp = envs.make("nchain", gamma=gamma)
    solution = qreps(mdp, iterations=10)
    J = solution.extras["history"][-1]
    if gamma < 1:
        expected = envs.nchain_optimal_values(gamma=gamma)[0]
    else:
        expected = NCHAIN_AVERAGE_REWARD
    assert J == pytest.approx(expected, rel=1e-9)
    assert np.array_equal(dp.greedy_policy(solution.policy)[:, 0], np.ones(5))  # always forward
    assert solution.certificate["flow_residual"] <= FLOW_TOL
    assert abs(solution.certificate["duality_gap"]) <= 1e-7


def test_default_reaches_optimum_on_nchain_quickly():
    solution = qreps(envs.make("nchain"))
    assert solution.certificate["policy_gap"] <= 1e-3 * 354.768
    assert solution.time_s < 5.0


def test_gauge_fixed_objective_equals_discounted_value():
    mdp = envs.make("nchain", gamma=0.9)
    step = qreps_step(mdp, eta=3.0, alpha=2.0)
    # gauge: sum p0 exp(eta Delta) = 1, hence G* = (1 - gamma) <nu0, V*>
    assert step.objective == pytest.approx((1 - mdp.gamma) * mdp.nu0 @ step.V, abs=1e-10)
    assert step.primal_value == pytest.approx(step.objective, abs=1e-8)


def test_extreme_temperatures_are_certified():
    """eta = alpha = 1e3: pairs of mass e^-5000 are solved in log space, not lost."""
    mdp = envs.make("nchain", gamma=0.99)
    step = qreps_step(mdp, eta=1e3, alpha=1e3)
    assert step.certificate["flow_residual"] <= FLOW_TOL
    assert np.min(step.log_p) < -1000


def test_coarse_features_on_umaze():
    maze = envs.load_maze("umaze", slip=0.1)
    mdp = maze.to_mdp(0.9)
    phi, _ = gridmaze_coarse(maze, 2)
    step = qreps_step(mdp, eta=2.0, alpha=2.0, phi=phi)
    assert step.certificate["feature_residual"] <= 1e-7
    assert abs(step.certificate["duality_gap"]) <= 1e-7


@settings(max_examples=25, derandomize=True)
@given(mdps(max_states=6, max_actions=3, max_gamma=0.95), st.sampled_from([0.5, 2.0, 20.0]))
def test_property_p_is_occupancy_of_policy(mdp, eta):
    """Property: tabular stationarity => p* = occupancy of pi* (oracle: dp.occupancy_measure)."""
    mdp = _usable(mdp)
    step = qreps_step(mdp, eta=eta, alpha=eta)
    occupancy = dp.occupancy_measure(mdp, step.policy)
    assert np.allclose(step.p, occupancy, atol=EXACT_ATOL)
    assert abs(step.certificate["duality_gap"]) <= 1e-7 * (1 + abs(step.objective))


@settings(max_examples=15, derandomize=True)
@given(mdps(max_states=5, max_actions=3, min_states=2, max_gamma=0.9))
def test_property_iterates_improve_and_bound_holds(mdp):
    """Property: J(pi_k) never decreases, approaches J*, and the mirror-descent bound holds."""
    mdp = _usable(mdp)
    solution = qreps(mdp, eta=2.0, alpha=2.0, iterations=8)
    history = solution.extras["history"]
    scale = 1.0 + np.max(np.abs(mdp.r)) / (1 - mdp.gamma)
    assert np.all(np.diff(history) >= -1e-9 * scale)
    assert solution.certificate["policy_gap"] >= -1e-9 * scale
    assert solution.certificate["policy_gap"] <= solution.certificate["gap_bound"] + 1e-9 * scale


@settings(max_examples=15, derandomize=True)
@given(mdps(max_states=5, max_actions=3, max_gamma=0.9))
def test_property_larger_eta_is_greedier(mdp):
    """Property: larger temperatures give a one-step policy at least as good (oracle: dp)."""
    mdp = _usable(mdp)
    values = [dp.policy_value(mdp, qreps_step(mdp, eta=e, alpha=e).policy) for e in (0.3, 30.0)]
    scale = 1.0 + np.max(np.abs(mdp.r)) / (1 - mdp.gamma)
    assert values[1] >= values[0] - 1e-9 * scale


def test_errors():
    mdp = envs.make("nchain")
    with pytest.raises(InvalidInputError, match="eta must be a positive finite number"):
        qreps_step(mdp, eta=0.0, alpha=1.0)
    with pytest.raises(InvalidInputError, match="alpha must be a positive"):
        qreps_step(mdp, eta=1.0, alpha=np.inf)
    with pytest.raises(InvalidInputError, match="log_p0 must have shape"):
        qreps_step(mdp, eta=1.0, alpha=1.0, log_p0=np.zeros(3))
    with pytest.raises(InvalidInputError, match="logsumexp = 0"):
        qreps_step(mdp, eta=1.0, alpha=1.0, log_p0=np.zeros((5, 2)))
    with pytest.raises(InvalidInputError, match="rows sum to 1"):
        qreps_step(mdp, eta=1.0, alpha=1.0, log_pi0=np.zeros((5, 2)))
    with pytest.raises(InvalidInputError, match="theta0 must have shape"):
        qreps_step(mdp, eta=1.0, alpha=1.0, theta0=np.zeros(3))
    with pytest.raises(InvalidInputError, match="iterations must be a positive integer"):
        qreps(mdp, iterations=0)
    with pytest.raises(InvalidInputError, match=r"pi0 rows must sum to 1.*s = 0"):
        qreps(mdp, pi0=np.full((5, 2), 0.7))


def test_unsupported_pairs_are_reported():
    mdp = envs.make("nchain")
    p0 = dp.occupancy_measure(mdp, np.full((5, 2), 0.5))
    start_missing = p0.copy()
    start_missing[0] = 0.0
    with pytest.raises(
        InvalidInputError,
        match=r"\(s, a\) = \(0, 0\) \(it is a start state\).*"
        "decreases without bound",
    ):
        qreps_step(mdp, eta=1.0, alpha=1.0, log_p0=safe_log(start_missing / start_missing.sum()))
    pair_missing = p0.copy()
    pair_missing[2, 1] = 0.0
    with pytest.raises(InvalidInputError, match=r"\(2, 1\).*Q\(s, a\) -> -inf"):
        qreps_step(mdp, eta=1.0, alpha=1.0, log_p0=safe_log(pair_missing / pair_missing.sum()))


def test_one_state_closed_form():
    """One state, one action: p = 1, V = Q gauge-fixed to r / (1 - gamma) (the flat direction)."""
    mdp = TabularMDP(P=np.ones((1, 1, 1)), r=[[2.0]], gamma=0.9)
    step = qreps_step(mdp, eta=1.0, alpha=1.0)
    assert step.V[0] == pytest.approx(20.0, abs=1e-9)
    assert step.objective == pytest.approx(2.0, abs=1e-12)


# ------------------------------------------------------------ the reduced Newton route

#: The reduced Newton route and the L-BFGS route (+ log-space Newton polish) are two independent
#: solvers of the same stationarity conditions; both reach float64 accuracy, so they agree far
#: below the 1e-6 of DESIGN.md ("Exactness standard"): 1e-9 relative to the size of Q.
ROUTES_RTOL = 1e-9


def _both_routes(mdp, **kwargs):
    newton = qreps_module._qreps_step(mdp, route="newton", **kwargs)
    lbfgs = qreps_module._qreps_step(mdp, route="lbfgs", **kwargs)
    return newton, lbfgs


def _assert_routes_agree(newton, lbfgs):
    assert newton.extras["route"] == "newton" and lbfgs.extras["route"] == "lbfgs"
    on = np.isfinite(lbfgs.log_p)  # the support: where p0 has mass
    scale = 1.0 + float(np.max(np.abs(lbfgs.Q[on])))
    # Both are gauge-fixed (sum p0 exp(eta Delta) = 1), so Q itself is comparable.
    assert np.max(np.abs(newton.Q[on] - lbfgs.Q[on])) <= ROUTES_RTOL * scale
    states = on.any(axis=1)  # V elsewhere does not enter G (no flow goes there)
    assert np.max(np.abs(newton.V[states] - lbfgs.V[states])) <= ROUTES_RTOL * scale
    assert np.max(np.abs(newton.p - lbfgs.p)) <= ROUTES_RTOL
    assert newton.objective == pytest.approx(lbfgs.objective, abs=ROUTES_RTOL * scale)
    assert newton.certificate["flow_residual"] <= FLOW_TOL
    assert abs(newton.certificate["duality_gap"]) <= 1e-8 * scale


@pytest.mark.parametrize(
    "gamma, eta, alpha", [(0.9, 0.5, 2.0), (0.99, 5.0, 5.0), (0.99, 1e3, 1e3), (0.0, 1.0, 3.0)]
)
def test_newton_route_equals_lbfgs_route_on_nchain(gamma, eta, alpha):
    """Oracle: the L-BFGS route. eta = alpha = 1e3 puts pairs at e^-5000 (log space)."""
    newton, lbfgs = _both_routes(envs.make("nchain", gamma=gamma), eta=eta, alpha=alpha)
    _assert_routes_agree(newton, lbfgs)


@settings(max_examples=30, derandomize=True, deadline=None)
@given(
    mdps(max_states=8, max_actions=4, max_gamma=0.99),
    st.sampled_from([0.3, 1.0, 10.0]),
    st.sampled_from([0.3, 1.0, 10.0]),
    st.data(),
)
def test_property_newton_route_equals_lbfgs_route(mdp, eta, alpha, data):
    """Property: on random MDPs, with p0 the occupancy of a random full-support pi0, the reduced
    Newton route and the L-BFGS route return the same Q (on the support), V, p and objective
    (oracle: the L-BFGS route, which shares only the LBE's definitions with the Newton route)."""
    mdp = _usable(mdp)
    pi0 = data.draw(policies(mdp.num_states, mdp.num_actions))
    pi0 = 0.9 * pi0 + 0.1 / mdp.num_actions  # full support: every pair keeps p0 mass
    newton, lbfgs = _both_routes(
        mdp, eta=eta, alpha=alpha, log_p0=log_occupancy(mdp, pi0), log_pi0=np.log(pi0)
    )
    _assert_routes_agree(newton, lbfgs)


def _reduced_residual(mdp, step, log_p0, log_pi0, eta, alpha):
    """The reduced equations F(V, ell) evaluated at a step's V and ell = log sum_a p."""
    reduced = qreps_module._Reduced(mdp, log_p0, log_pi0, eta, alpha)
    ell = np.logaddexp.reduce(np.asarray(step.log_p), axis=1)[reduced.states]
    F1, F2, _ = reduced.residual(np.asarray(step.V)[reduced.states], ell)
    return max(float(np.max(np.abs(F1))), float(np.max(np.abs(F2))))


@pytest.mark.parametrize("route", ["newton", "lbfgs"])
def test_reduced_equations_hold_at_the_minimizer(route):
    """The reduced equations (module docstring) hold at the certified minimizer of either route:
    the stationarity of G implies them, whichever solver found it (and the flow residual,
    computed from G's own definitions, certifies that point independently)."""
    mdp = envs.make("nchain", gamma=0.95)
    pi0 = np.array([[0.7, 0.3]] * 5)
    log_p0, log_pi0 = log_occupancy(mdp, pi0), np.log(pi0)
    step = qreps_module._qreps_step(
        mdp, eta=3.0, alpha=2.0, log_p0=log_p0, log_pi0=log_pi0, route=route
    )
    assert step.certificate["flow_residual"] <= 1e-10
    assert _reduced_residual(mdp, step, log_p0, log_pi0, 3.0, 2.0) <= 1e-10
    if route == "newton":
        assert step.extras["reduced_residual"] <= qreps_module.NEWTON_TOL
        assert step.iterations == step.extras["newton_steps"] + step.extras["start_steps"]


def test_maze_of_ten_thousand_states_is_certified():
    """gridmaze:size=114 (9,990 states, 39,960 pairs), uniform nu0, eta = alpha = 1: the reduced
    route certifies it to roundoff (the L-BFGS route needs ~460 iterations for the same)."""
    base = envs.make("gridmaze:size=114,slip=0.1")
    S = base.num_states
    mdp = base.replace(nu0=np.full(S, 1.0 / S))
    step = qreps_step(mdp, eta=1.0, alpha=1.0)
    assert S == 9990 and step.extras["route"] == "newton"
    assert step.certificate["flow_residual"] <= 1e-12
    assert abs(step.certificate["duality_gap"]) <= 1e-12
    assert step.objective == pytest.approx((1 - mdp.gamma) * mdp.nu0 @ step.V, abs=1e-15)
    assert np.allclose(step.p, dp.occupancy_measure(mdp, step.policy), atol=1e-12)


def test_pairs_without_p0_mass_keep_theta0():
    """G does not depend on Q where p0 = pi0 = 0; the Newton route leaves theta0 there (plus the
    gauge shift, ~0 here), and gives the same answer as L-BFGS on the support."""
    mdp = envs.make("nchain", gamma=0.9)
    pi0 = np.full((5, 2), 0.5)
    pi0[2] = [1.0, 0.0]  # never backward in state 2: p0(2, 1) = 0
    log_p0, log_pi0 = log_occupancy(mdp, pi0), safe_log(pi0)
    theta0 = np.arange(10.0)
    newton, lbfgs = _both_routes(
        mdp, eta=2.0, alpha=2.0, log_p0=log_p0, log_pi0=log_pi0, theta0=theta0
    )
    _assert_routes_agree(newton, lbfgs)
    assert newton.Q[2, 1] == pytest.approx(theta0[5], abs=1e-12)


def test_routes_where_newton_does_not_apply_or_fails(monkeypatch):
    """gamma = 1 and features go to L-BFGS; a failing Newton run hands over to L-BFGS (auto) or
    raises (forced); an unknown route is an input error."""
    chain = envs.make("nchain", gamma=1.0)
    step = qreps_step(chain, eta=1.0, alpha=1.0)
    assert step.extras["route"] == "lbfgs" and "gamma = 1" in step.extras["newton_failure"]
    step = qreps_step(envs.make("nchain", gamma=0.9), eta=2.0, alpha=2.0, phi=2.0 * np.eye(10))
    assert step.extras["route"] == "lbfgs" and "tabular" in step.extras["newton_failure"]

    monkeypatch.setattr(qreps_module, "_reduced_newton", lambda reduced: None)
    mdp = envs.make("nchain", gamma=0.9)
    step = qreps_step(mdp, eta=1.0, alpha=1.0)
    assert step.extras["route"] == "lbfgs" and "factorization" in step.extras["newton_failure"]
    assert step.certificate["flow_residual"] <= FLOW_TOL
    with pytest.raises(SolverError, match="reduced Newton route failed: a sparse factorization"):
        qreps_module._qreps_step(mdp, eta=1.0, alpha=1.0, route="newton")
    with pytest.raises(InvalidInputError, match="route must be one of"):
        qreps_module._qreps_step(mdp, eta=1.0, alpha=1.0, route="bfgs")


def test_iterated_qreps_reports_its_routes():
    solution = qreps(envs.make("nchain"), iterations=3)
    assert solution.extras["routes"] == ["newton"] and solution.extras["lbfgs_iterations"] == 0
    assert solution.extras["newton_steps"] > 0 and solution.solver.startswith("exactrl/reduced")
