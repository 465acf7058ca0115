"""REPS: gradients, NChain known answers (incl. gamma = 1), duality, error paths."""

from __future__ import annotations

import numpy as np
import pytest
import scipy.optimize
from hypothesis import given, settings

from exactrl import TabularMDP, dp, envs
from exactrl._duals import log_occupancy, safe_log
from exactrl.errors import InvalidInputError
from exactrl.features import gridmaze_coarse
from exactrl.reps import (
    FLOW_TOL,
    InactiveConstraintError,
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
    """Above POLISH_MAX_VARIABLES the Newton polish still runs when the Hessian is sparse (its LU
    is cheap there), and certifies what L-BFGS alone leaves at a flow residual of ~5e-7. The
    1034-state maze stands in for the 10^5-state one (same 2-hop pattern, ~10 entries per row)
    by lowering the limit; a dense kernel is not polished."""
    from exactrl import reps as reps_module

    base = envs.make("gridmaze:size=38,slip=0.1")
    S = base.num_states
    mdp = base.replace(nu0=np.full(S, 1.0 / S))
    monkeypatch.setattr(reps_module, "POLISH_MAX_VARIABLES", 10)
    assert reps_module._polish_affordable(mdp, None, S)
    step = reps_step(mdp, eta=1.0)
    assert step.status == "optimal" and step.certificate["flow_residual"] <= 1e-11
    assert abs(step.certificate["duality_gap"]) <= 1e-12
    monkeypatch.setattr(reps_module, "POLISH_MAX_SPARSE_VARIABLES", 10)
    assert not reps_module._polish_affordable(mdp, None, S)
    step = reps_step(mdp, eta=1.0)
    assert step.certificate["flow_residual"] > 1e-11  # L-BFGS-B alone, for contrast

    monkeypatch.setattr(reps_module, "POLISH_MAX_SPARSE_VARIABLES", 10**6)
    dense = TabularMDP(P=np.full((40, 2, 40), 1 / 40), r=np.zeros((40, 2)), gamma=0.9)
    assert not reps_module._polish_affordable(dense, None, 40)  # 40 entries per row
