"""Cross-solver tests of the conic REPS and Q-REPS models (lp_models.reps, lp_models.qreps).

Oracles: the L-BFGS versions (exactrl.reps.reps_step, exactrl.qreps.qreps_step), which share no
code with the CVXPY problems beyond input validation; the CVXPY primal against the CVXPY dual
(strong duality); exact policy evaluation (exactrl.dp.occupancy_measure) for the claim that the
tabular Q-REPS p* is the occupancy measure of pi*.
"""

from __future__ import annotations

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from exactrl import InvalidInputError, SolverError, TabularMDP
from exactrl.dp import occupancy_measure
from exactrl.qreps import FLOW_TOL, qreps_step
from lp_models import qreps_step_cvxpy, reps_step_cvxpy
from tests.strategies import mdps
from tests.test_lp import nchain

#: The optimal values of the two routes, relative to max(1, |value|) (the brief's target).
VALUE_RTOL = 1e-7
#: p*, and the gauge-fixed Q / V relative to max(1, max |V|) on the support: the interior-point
#: dual is accurate to about (gap tolerance 1e-12) / (curvature), ~1e-8 on these MDPs.
ROUTE_ATOL = 1e-6
#: Non-tabular features: the LBE/REPS dual is worse conditioned (one feature moves many pairs).
FEATURE_ROUTE_ATOL = 1e-5
#: Primal value = dual value of the two CVXPY problems.
GAP_TOL = 1e-8
#: Pairs with less *solution* mass p*(s, a) than this are left out of the Q comparison (their
#: weighted error p* |ΔQ| is still compared). Q there is unique but weakly identified: the
#: Hessian of G in Q(s, a) is about (α + η) p*(s, a) (1 - π*(a|s)), so a gradient (flow)
#: residual ε moves Q(s, a) by ε / that. It is p*, not p0, that matters: on a one-state MDP
#: with r = (-13.0, 9.1), γ = 0.5, p0 = (0.41, 0.59), the optimum has p*(s, 0) = 2.8e-7, a
#: curvature of 8.4e-7, and Clarabel's flow residual 1.5e-10 (its tol_feas) puts its Q(s, 0)
#: 1.8e-4 off the L-BFGS one, whose gradient is 1e-15 and whose G is lower by 1.4e-14.
MASS_FLOOR = 1e-4
#: Discounts drawn for the properties: below about 0.1 the occupancy measure gives the states
#: reached only through the flow a mass of order γ, where the dual pins Q only to tol/γ and both
#: solvers are ill-conditioned (seen: 1e-38), so that regime is left to the NChain tests.
GAMMAS = st.floats(0.1, 0.95)
#: Hypothesis examples per property: each solves four exponential-cone problems (~50 ms).
EXAMPLES = 10


#: How far a conic answer may be from the exact one, in units of its own certificate (below).
CERTIFICATE_FACTOR = 2.0


def certified_atol(conic, atol: float, gamma: float) -> float:
    """The accuracy a conic answer certifies for p: ``max(atol, 2 ε / (1 - γ))``.

    ε = max(dual_flow_residual, p_gap) is how far Clarabel's answer is from satisfying the flow
    constraint. With one action the flow pins p, and a violation ε moves p by at most
    ε / (1 - γ) (the 1-norm of (I - γPᵀ)⁻¹); measured on 518 random draws with any A, the p
    error stayed below 0.86 of that bound. Clarabel's interior-point duals are accurate only to
    about sqrt(gap tolerance / curvature): on about one random MDP in ten (A = 1 MDPs among them)
    it stalls at the 1e-12 gap target and falls back to 1e-10 (``solver_tol``), or meets 1e-12
    with ε ~ 1e-6 — then the routes are compared at the accuracy the certificate states. At
    γ = 1 there is no such bound and ``atol`` applies.
    """
    if gamma >= 1.0:
        return atol
    claimed = max(conic.certificate["dual_flow_residual"], conic.certificate["p_gap"])
    return max(atol, CERTIFICATE_FACTOR * claimed / (1.0 - gamma))


#: Clarabel's own default tolerances: where the ladder of tighter ones stalls ("optimal_inaccurate"
#: or a numerical failure), a certified cross-check reruns the conic route at these, as the
#: library's error advises, and compares at the accuracy that answer's certificate states.
CLARABEL_DEFAULTS = {"tol_gap_abs": 1e-8, "tol_gap_rel": 1e-8, "tol_feas": 1e-8}


def conic_step(conic_route, mdp: TabularMDP, *, certified: bool, **kwargs):
    """``conic_route(mdp, **kwargs)``; with ``certified``, a stall of Clarabel at the tight
    tolerances of the ladder is rerun at :data:`CLARABEL_DEFAULTS`, and where that fails too,
    ``None`` (the caller then checks that the L-BFGS route is certified on its own).

    Clarabel stalls on about one random MDP in fifteen at 5 states, 1 action, γ = 0.368
    (:func:`tests.test_defects_input.test_reps_cross_check_survives_a_conic_stall`); the answer it
    reaches is then certified only to its own (looser) flow residual, which is what
    :func:`certified_atol` compares at.
    """
    try:
        return conic_route(mdp, **kwargs)
    except SolverError as error:
        if not certified:
            raise
        assert "optimal_inaccurate" in str(error) or "failed" in str(error), error
    try:
        return conic_route(mdp, **kwargs, **CLARABEL_DEFAULTS)
    except SolverError:
        return None


def reference(mdp: TabularMDP, seed: int) -> tuple[np.ndarray, np.ndarray]:
    """(log p0, log pi0): a random full-support policy and its occupancy measure, whose support
    is every pair of every state reachable from nu0 (so both duals have a minimizer)."""
    rng = np.random.default_rng(seed)
    pi0 = rng.exponential(size=(mdp.num_states, mdp.num_actions)) + 0.1
    pi0 /= pi0.sum(axis=1, keepdims=True)
    with np.errstate(divide="ignore"):
        return np.log(occupancy_measure(mdp, pi0)), np.log(pi0)


def scale_of(*values: np.ndarray) -> float:
    return max(1.0, *(float(np.max(np.abs(v))) for v in values))


def assert_qreps_agree(mdp, log_p0, atol, *, certified=False, **kwargs):
    """The two routes agree to ``atol``; with ``certified``, to what the conic certificate
    states (:func:`certified_atol`), and Q and V weighted by the mass that pins them."""
    exact = qreps_step(mdp, log_p0=log_p0, **kwargs)
    conic = conic_step(qreps_step_cvxpy, mdp, certified=certified, log_p0=log_p0, **kwargs)
    assert exact.status == "optimal"
    if conic is None:  # Clarabel failed at every tolerance: the L-BFGS route stands alone
        assert exact.certificate["flow_residual"] < FLOW_TOL
        return exact, None
    if certified:
        atol = certified_atol(conic, atol, mdp.gamma)
    scale = scale_of(exact.V)
    assert conic.objective == pytest.approx(exact.objective, rel=VALUE_RTOL, abs=VALUE_RTOL)
    assert conic.certificate["duality_gap"] < GAP_TOL * scale
    assert conic.primal_value == pytest.approx(conic.objective, abs=GAP_TOL * scale)
    assert conic.p == pytest.approx(exact.p, abs=atol)
    # Q is compared where p* pins it (MASS_FLOOR); everywhere, its effect on the flow.
    heavy = exact.p >= MASS_FLOOR
    assert np.max(exact.p * np.abs(conic.Q - exact.Q)) < atol * scale
    mass = exact.p.sum(axis=1)
    states = heavy.any(axis=1)
    assert np.max(mass * np.abs(conic.V - exact.V)) < atol * scale
    assert conic.policy[states] == pytest.approx(exact.policy[states], abs=atol / MASS_FLOOR)
    if not certified:
        assert conic.Q[heavy] == pytest.approx(exact.Q[heavy], abs=atol * scale)
        assert conic.V[states] == pytest.approx(exact.V[states], abs=atol * scale)
        assert conic.policy[states] == pytest.approx(exact.policy[states], abs=atol)
    return exact, conic


def assert_reps_agree(mdp, log_p0, atol, *, certified=False, **kwargs):
    """As :func:`assert_qreps_agree`, for REPS (V only)."""
    reps = pytest.importorskip("exactrl.reps")
    exact = reps.reps_step(mdp, log_p0=log_p0, **kwargs)
    conic = conic_step(reps_step_cvxpy, mdp, certified=certified, log_p0=log_p0, **kwargs)
    assert exact.status == "optimal"
    if conic is None:  # Clarabel failed at every tolerance: the L-BFGS route stands alone
        assert exact.certificate["flow_residual"] < FLOW_TOL
        return exact, None
    if certified:
        atol = certified_atol(conic, atol, mdp.gamma)
    scale = scale_of(exact.V)
    assert conic.objective == pytest.approx(exact.objective, rel=VALUE_RTOL, abs=VALUE_RTOL)
    assert conic.certificate["duality_gap"] < GAP_TOL * scale
    assert conic.p == pytest.approx(exact.p, abs=atol)
    mass = exact.p.sum(axis=1)
    assert np.max(mass * np.abs(conic.V - exact.V)) < atol * scale
    if not certified:
        states = (np.exp(log_p0) >= MASS_FLOOR).any(axis=1)
        assert conic.V[states] == pytest.approx(exact.V[states], abs=atol * scale)
    assert conic.eta == pytest.approx(exact.eta, rel=atol)
    return exact, conic


# ------------------------------------------------------------------ NChain


@pytest.mark.parametrize("gamma", [0.9, 0.99])
@pytest.mark.parametrize(("eta", "alpha"), [(1.0, 2.0), (5.0, 0.5)])
def test_qreps_nchain_tabular_matches_lbfgs(gamma, eta, alpha):
    mdp = nchain(gamma)
    log_p0, log_pi0 = reference(mdp, seed=1)
    _, conic = assert_qreps_agree(mdp, log_p0, ROUTE_ATOL, eta=eta, alpha=alpha, log_pi0=log_pi0)
    # Tabular φ: p* is the occupancy measure of π* (DESIGN.md, "Q-REPS").
    assert conic.p == pytest.approx(occupancy_measure(mdp, conic.policy), abs=ROUTE_ATOL)
    # The gauge Σ p0 exp(ηΔ) = 1 makes G* = (1-γ)<ν0, V*>.
    assert conic.objective == pytest.approx((1 - gamma) * mdp.nu0 @ conic.V, abs=1e-9)
    assert conic.certificate["log_flow_residual"] < ROUTE_ATOL
    assert conic.Q.shape == (5, 2) and conic.status == "optimal"


@pytest.mark.parametrize("gamma", [0.9, 0.99])
def test_qreps_nchain_random_features_match_lbfgs(gamma):
    """φ of rank 4 < S·A = 10 (no constant in its span: no gauge, a unique θ)."""
    mdp = nchain(gamma)
    phi = np.random.default_rng(7).normal(size=(10, 4))
    log_p0, log_pi0 = reference(mdp, seed=2)
    exact, conic = assert_qreps_agree(
        mdp, log_p0, FEATURE_ROUTE_ATOL, eta=1.0, alpha=1.0, phi=phi, log_pi0=log_pi0
    )
    assert conic.theta == pytest.approx(exact.theta, abs=FEATURE_ROUTE_ATOL * scale_of(exact.V))
    assert conic.certificate["gauge"] == 0.0


@pytest.mark.parametrize("gamma", [0.9, 0.99])
@pytest.mark.parametrize("form", [{"eta": 1.0}, {"eta": 5.0}, {"epsilon": 0.1}])
def test_reps_nchain_tabular_matches_lbfgs(gamma, form):
    mdp = nchain(gamma)
    log_p0, _ = reference(mdp, seed=3)
    _, conic = assert_reps_agree(mdp, log_p0, ROUTE_ATOL, **form)
    assert conic.Q is None
    assert conic.certificate["p_gap"] < ROUTE_ATOL  # the primal's p* vs p0 exp(ηδ)
    if "epsilon" in form:
        # Active KL bound: KL(p*||p0) = ε, and η* equals the primal's KL multiplier.
        assert conic.certificate["kl"] == pytest.approx(form["epsilon"], abs=1e-9)
        assert conic.certificate["eta_gap"] < ROUTE_ATOL * conic.eta


@pytest.mark.parametrize("gamma", [0.9, 0.99])
def test_reps_nchain_random_state_features(gamma):
    mdp = nchain(gamma)
    psi = np.random.default_rng(11).normal(size=(5, 2))
    log_p0, _ = reference(mdp, seed=4)
    assert_reps_agree(mdp, log_p0, FEATURE_ROUTE_ATOL, eta=1.0, psi=psi)


def test_average_reward_qreps_and_reps_agree_with_lbfgs():
    """γ = 1: the (1-γ)ν0 terms drop; both routes use the gauge <ν0, V> = 0."""
    mdp = nchain(1.0)
    log_p0, log_pi0 = reference(mdp, seed=5)
    _, conic = assert_qreps_agree(mdp, log_p0, ROUTE_ATOL, eta=1.0, alpha=2.0, log_pi0=log_pi0)
    assert mdp.nu0 @ conic.V == pytest.approx(0.0, abs=1e-9)
    _, conic = assert_reps_agree(mdp, log_p0, ROUTE_ATOL, eta=1.0)
    assert mdp.nu0 @ conic.V == pytest.approx(0.0, abs=1e-9)


# ------------------------------------------------------------------ closed forms


def test_one_state_qreps_policy_is_the_combined_softmax():
    """γ = 0, one state: d = p forces π* ∝ π0 exp(αη/(α+η) r); with α = η = 2 log 3, π* ∝ 3^r."""
    mdp = TabularMDP(P=np.ones((1, 2, 1)), r=[[0.0, 1.0]], gamma=0.0)
    step = qreps_step_cvxpy(mdp, eta=2 * np.log(3.0), alpha=2 * np.log(3.0))
    assert step.policy == pytest.approx(np.array([[0.25, 0.75]]), abs=1e-8)
    assert step.p == pytest.approx(np.array([[0.25, 0.75]]), abs=1e-8)


def test_one_state_reps_is_the_tilted_reference():
    mdp = TabularMDP(P=np.ones((1, 3, 1)), r=[[0.0, 1.0, 2.0]], gamma=0.9)
    step = reps_step_cvxpy(mdp, eta=np.log(2.0))
    assert step.p == pytest.approx(np.array([[1, 2, 4]]) / 7, abs=1e-8)
    assert step.extras["p_primal"] == pytest.approx(step.p, abs=1e-7)


# ------------------------------------------------------------------ properties


@settings(max_examples=EXAMPLES)
@given(mdps(max_states=6, max_actions=3), GAMMAS, st.integers(0, 2**16))
def test_property_qreps_conic_equals_lbfgs(mdp, gamma, seed):
    """Property: on random MDPs with p0 the occupancy of a random full-support π0, the CVXPY LBE
    dual and the L-BFGS minimizer agree (value, p*, gauge-fixed Q on the support), and the CVXPY
    primal value equals the CVXPY dual value."""
    mdp = mdp.replace(gamma=gamma)
    log_p0, log_pi0 = reference(mdp, seed)
    assert_qreps_agree(mdp, log_p0, ROUTE_ATOL, certified=True, eta=1.0, alpha=2.0, log_pi0=log_pi0)


@settings(max_examples=EXAMPLES)
@given(mdps(max_states=6, max_actions=3), GAMMAS, st.integers(0, 2**16))
def test_property_reps_conic_equals_lbfgs(mdp, gamma, seed):
    """Property: the regularized REPS CVXPY dual and the L-BFGS minimizer agree (value, p*,
    gauge-fixed V on the support); primal = dual."""
    mdp = mdp.replace(gamma=gamma)
    log_p0, _ = reference(mdp, seed)
    assert_reps_agree(mdp, log_p0, ROUTE_ATOL, certified=True, eta=2.0)


@settings(max_examples=EXAMPLES)
@given(mdps(max_states=6, max_actions=3), GAMMAS, st.integers(0, 2**16))
def test_property_qreps_random_features_strong_duality(mdp, gamma, seed):
    """Property: with random low-dimensional φ the CVXPY primal (conditional relative entropy in
    its DCP form) and the LBE dual have equal values, and the dual's flow residual (its gradient)
    vanishes."""
    mdp = mdp.replace(gamma=gamma)
    rng = np.random.default_rng(seed)
    S, A = mdp.num_states, mdp.num_actions
    phi = rng.normal(size=(S * A, max(1, S * A // 3)))
    log_p0, log_pi0 = reference(mdp, seed)
    kwargs = {"eta": 1.0, "alpha": 1.0, "phi": phi, "log_p0": log_p0, "log_pi0": log_pi0}
    try:
        step = qreps_step_cvxpy(mdp, **kwargs)
    except SolverError as error:
        # Clarabel stalled at every tolerance of the ladder; the library says so instead of
        # returning an inaccurate answer, and the L-BFGS route still certifies a minimizer.
        assert "'optimal_inaccurate'" in str(error)
        exact = qreps_step(mdp, **kwargs)
        assert exact.status == "optimal" and exact.certificate["feature_residual"] < 1e-8
        return
    scale = scale_of(step.V)
    assert step.certificate["duality_gap"] < GAP_TOL * scale
    assert step.certificate["flow_residual"] < GAP_TOL
    # The interior-point dual's stationarity: ~sqrt(gap tolerance) at worst (1e-10 fallback).
    assert step.certificate["grad_norm"] < 1e-5
    exact = qreps_step(mdp, **kwargs)
    assert step.objective == pytest.approx(exact.objective, rel=VALUE_RTOL, abs=VALUE_RTOL)


# ------------------------------------------------------------------ error paths


def test_reps_needs_exactly_one_of_eta_and_epsilon(two_state_mdp):
    with pytest.raises(InvalidInputError, match=r"exactly one of eta .* got eta = None, epsilon"):
        reps_step_cvxpy(two_state_mdp)
    with pytest.raises(InvalidInputError, match="exactly one of eta"):
        reps_step_cvxpy(two_state_mdp, eta=1.0, epsilon=0.1)


def test_bad_temperatures(two_state_mdp):
    with pytest.raises(InvalidInputError, match="eta must be positive and finite; got eta = -1"):
        reps_step_cvxpy(two_state_mdp, eta=-1.0)
    with pytest.raises(InvalidInputError, match="alpha must be a positive number; got 'x'"):
        qreps_step_cvxpy(two_state_mdp, eta=1.0, alpha="x")


def test_bad_reference_and_features(two_state_mdp):
    with pytest.raises(InvalidInputError, match=r"log_p0 must have shape \(2, 2\)"):
        qreps_step_cvxpy(two_state_mdp, eta=1.0, alpha=1.0, log_p0=np.zeros(3))
    with pytest.raises(InvalidInputError, match="log_pi0 must hold log-probabilities"):
        qreps_step_cvxpy(two_state_mdp, eta=1.0, alpha=1.0, log_pi0=np.zeros((2, 2)))
    with pytest.raises(InvalidInputError, match=r"phi must have shape \(4, m\)"):
        qreps_step_cvxpy(two_state_mdp, eta=1.0, alpha=1.0, phi=np.eye(3))
    with pytest.raises(InvalidInputError, match=r"psi must .*\(2, m\)"):
        reps_step_cvxpy(two_state_mdp, eta=1.0, psi=np.eye(3))


def test_unknown_solver_and_option(two_state_mdp):
    with pytest.raises(InvalidInputError, match="unknown or uninstalled CVXPY solver 'NOPE'"):
        qreps_step_cvxpy(two_state_mdp, eta=1.0, alpha=1.0, solver="NOPE")
    with pytest.raises(InvalidInputError, match=r"rejected an option of \[.*'bogus'"):
        reps_step_cvxpy(two_state_mdp, eta=1.0, bogus=1)


def test_iteration_limit_raises_solver_error_naming_status_and_solver(two_state_mdp):
    with pytest.raises(SolverError, match=r"Q-REPS primal: CVXPY status 'user_limit' .*CLARABEL"):
        qreps_step_cvxpy(two_state_mdp, eta=1.0, alpha=1.0, max_iter=1)
    with pytest.raises(SolverError, match=r"REPS \(regularized\) primal: .*'user_limit'"):
        reps_step_cvxpy(two_state_mdp, eta=1.0, max_iter=1)


def test_inactive_kl_bound_is_reported():
    """One action per state: the flow pins p = p0, KL = 0 < ε, and η* = 0 (no dual minimizer)."""
    mdp = nchain(0.9).replace(P=nchain(0.9).dense_P()[:, :1], r=nchain(0.9).r[:, :1])
    with pytest.raises(SolverError, match=r"KL bound is not active .*epsilon = 0.1"):
        reps_step_cvxpy(mdp, epsilon=0.1)
