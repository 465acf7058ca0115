"""EIQL's exact fixed point (both forms, every ``unseen`` rule), Theorem 4.1 checked on
instances, and the §4.3 variance identity against Monte Carlo."""

from __future__ import annotations

import numpy as np
import pytest
import scipy.optimize
from hypothesis import given, settings
from hypothesis import strategies as st

from exactrl import TabularMDP, dp, envs
from exactrl.eiql import _make_map, eiql, theorem_4_1, value_loss_variances
from exactrl.errors import InvalidInputError, UnsupportedDiscountError
from exactrl.expectile import mixed_expectile
from exactrl.iql import iql
from tests.strategies import mdps, policies

#: Two solves certified to 1e-12 each, values up to 10/(1-0.9) = 100 (roundoff ~1e-14 * 100).
P0_ATOL = 1e-10
#: Two certified routes (1e-11 each) or an oracle iteration run to 1e-13.
AGREEMENT_ATOL = 1e-9
#: Slack of an inequality between certified solutions.
ORDER_ATOL = 1e-9
TOL = 1e-11

EXAMPLES = settings(max_examples=20, deadline=None)


def behaviour(mdp, data):
    """A random behaviour policy that never takes about 40% of the actions."""
    pi_b = data.draw(policies(mdp.num_states, mdp.num_actions))
    rng = np.random.default_rng(data.draw(st.integers(0, 2**32 - 1)))
    keep = rng.random(pi_b.shape) < 0.6
    keep[np.arange(mdp.num_states), np.argmax(pi_b, axis=1)] = True
    pi_b = np.where(keep, pi_b, 0.0)
    return pi_b / pi_b.sum(axis=1, keepdims=True)


def restricted_optimum(mdp, pi_b, tol=1e-13):
    """Oracle: Bellman iteration with the max over the support of pi_b only."""
    V = np.zeros(mdp.num_states)
    for _ in range(200_000):
        TV = np.where(pi_b > 0, mdp.backup(V), -np.inf).max(axis=1)
        if np.max(np.abs(TV - V)) <= tol * (1 - mdp.gamma):
            return TV
        V = TV
    raise AssertionError("restricted value iteration did not converge")


def value_loss(v, Q_s, pi_b_s, pi_s, p, tau, tau_out):
    """EIQL's expected value loss at one state, written out from Eq. (1)."""

    def l2(u, t):
        return np.abs(t - (u < 0)) * u**2

    return (1 - p) * np.sum(pi_b_s * l2(Q_s - v, tau)) + p * np.sum(pi_s * l2(Q_s - v, tau_out))


def one_state(r, gamma=0.0):
    """One state whose actions pay r and loop back (γ = 0: Q = r)."""
    r = np.atleast_2d(np.asarray(r, dtype=float))
    return TabularMDP(P=np.ones((1, r.shape[1], 1)), r=r, gamma=gamma)


def ending(r, gamma=0.9):
    """State 0 with actions paying r[a] and moving to an absorbing zero-reward terminal state."""
    A = len(r)
    P = np.zeros((2, A, 2))
    P[:, :, 1] = 1.0
    return TabularMDP(P=P, r=[list(r), [0.0] * A], gamma=gamma, nu0=[1.0, 0.0])


# --------------------------------------------------------------------------------------------
# the fixed point
# --------------------------------------------------------------------------------------------


@EXAMPLES
@given(
    st.data(),
    st.sampled_from(["minimizer", "paper"]),
    st.sampled_from(["model", "support", "initial"]),
    st.sampled_from(["greedy", "softmax"]),
)
def test_p_zero_is_iql(data, form, unseen, policy):
    """Property: p = 0 is IQL exactly (1e-10), whatever the form, pi and unseen rule; oracle:
    iql's pattern solve (an independent route: linear solves, no iteration)."""
    mdp = data.draw(mdps(max_gamma=0.9))
    pi_b = behaviour(mdp, data)
    tau = data.draw(st.sampled_from([0.3, 0.7, 0.9]))
    solution = eiql(mdp, pi_b, p=0.0, tau=tau, form=form, unseen=unseen, policy=policy, tol=1e-12)
    np.testing.assert_allclose(solution.V, iql(mdp, pi_b, tau=tau, tol=1e-12).V, atol=P0_ATOL)


def test_minimizer_and_paper_differ_by_hand():
    """Known answer: one state, γ = 0, Q = (0, 1), only action 0 seen, greedy pi picks action 1,
    p = 1/2, tau = 0.9, tau' = 0.5. Paper: 0.5*0 + 0.5*1 = 0.5. Minimizer: on (0, 1),
    0.5*0.1*(0 - v) + 0.5*0.5*(1 - v) = 0, v = 5/6; a bounded minimizer of the loss agrees."""
    mdp = one_state([0.0, 1.0])
    pi_b = np.array([[1.0, 0.0]])
    kwargs = {"p": 0.5, "tau": 0.9, "tau_out": 0.5}
    minimizer = eiql(mdp, pi_b, **kwargs)
    paper = eiql(mdp, pi_b, form="paper", **kwargs)
    assert minimizer.V[0] == pytest.approx(5 / 6, abs=1e-14)
    assert paper.V[0] == pytest.approx(0.5, abs=1e-14)
    np.testing.assert_array_equal(minimizer.policy, [[0.0, 1.0]])
    best = scipy.optimize.minimize_scalar(
        value_loss,
        bounds=(0, 1),
        method="bounded",
        options={"xatol": 1e-12},
        args=(np.array([0.0, 1.0]), pi_b[0], np.array([0.0, 1.0]), 0.5, 0.9, 0.5),
    )
    assert best.x == pytest.approx(5 / 6, abs=1e-7)


@EXAMPLES
@given(st.data(), st.sampled_from(["greedy", "softmax"]))
def test_minimizer_minimizes_the_loss(data, policy):
    """Property: at the fixed point, each V(s) is the minimizer of the expected value loss with Q
    and pi held at the solution's (oracle: brentq on the mixed FOC to 1e-12 and a bounded scalar
    minimizer of the loss written from Eq. (1)); the paper form's V is not, where they differ."""
    mdp = data.draw(mdps(max_gamma=0.9))
    pi_b = behaviour(mdp, data)
    p = data.draw(st.sampled_from([0.1, 0.5, 0.9]))
    tau, tau_out = 0.8, data.draw(st.sampled_from([0.5, 0.8, 0.95]))
    kwargs = {"p": p, "tau": tau, "tau_out": tau_out, "policy": policy, "beta": 2.0, "tol": TOL}
    solution = eiql(mdp, pi_b, **kwargs)
    paper = eiql(mdp, pi_b, form="paper", **kwargs)
    Q, pi = solution.Q, solution.policy
    scale = 1.0 + np.max(np.abs(Q))
    for s in range(mdp.num_states):
        args = (Q[s], pi_b[s], pi[s], p, tau, tau_out)
        low, high = Q[s].min(), Q[s].max()
        if high - low < 1e-9 * scale:
            assert solution.V[s] == pytest.approx(low, abs=AGREEMENT_ATOL * scale)
            continue

        best = scipy.optimize.minimize_scalar(
            value_loss, bounds=(low, high), method="bounded", args=args, options={"xatol": 1e-13}
        )
        assert abs(best.x - solution.V[s]) <= 1e-6 * scale
        # The exact root of the FOC (linear in v on each piece) by a bracketing solver.
        values = np.concatenate([Q[s], Q[s]])
        weights = np.concatenate([(1 - p) * pi_b[s], p * pi[s]])
        levels = np.concatenate([np.full(Q.shape[1], tau), np.full(Q.shape[1], tau_out)])

        def exact_foc(v, values=values, weights=weights, levels=levels):
            return np.sum(weights * np.abs(levels - (values < v)) * (values - v))

        root = scipy.optimize.brentq(exact_foc, low, high, xtol=1e-14)
        assert abs(root - solution.V[s]) <= AGREEMENT_ATOL * scale
        if abs(paper.V[s] - solution.V[s]) > 1e-6 * scale:  # then paper's V is not a minimizer
            assert value_loss(paper.V[s], *args) > value_loss(solution.V[s], *args)


def test_forms_differ_on_a_random_instance():
    """The two forms give different fixed points (by far more than their certified errors) on a
    random MDP, and the minimizer's per-state gradient of the loss has mean 0 (its FOC) up to
    the certified residual."""
    rng = np.random.default_rng(7)
    S, A = 6, 3
    P = rng.exponential(size=(S, A, S))
    mdp = TabularMDP(P=P / P.sum(2, keepdims=True), r=rng.normal(size=(S, A)), gamma=0.9)
    pi_b = np.array([[0.7, 0.3, 0.0]] * S)
    minimizer = eiql(mdp, pi_b, p=0.3, tau=0.7, tau_out=0.6)
    paper = eiql(mdp, pi_b, p=0.3, tau=0.7, tau_out=0.6, form="paper")
    assert np.max(np.abs(minimizer.V - paper.V)) > 1e-2
    for s in range(S):
        one = np.zeros(S)
        one[s] = 1.0
        grad = value_loss_variances(
            minimizer.Q,
            minimizer.V,
            one,
            pi_b,
            minimizer.policy,
            p=0.3,
            tau=0.7,
            tau_out=0.6,
            quantity="gradient",
        )
        # -2 g(V(s)) with g(TV(s)) = 0 and |g'| <= 1: at most twice the certified residual.
        assert abs(grad.mean) <= 2 * minimizer.certificate["residual"] + 1e-15


@EXAMPLES
@given(st.data(), st.sampled_from(["minimizer", "paper"]))
def test_limits_and_unseen_rules(data, form):
    """Property: p = 1 with greedy pi on the model is Q-learning's V* (oracle: policy iteration);
    unseen='support' stays below V*_supp for every p and reaches it at p = 1 (oracle: restricted
    Bellman iteration); unseen='initial' with a very low q_init is unseen='support'; V grows
    with p and with q_init."""
    mdp = data.draw(mdps(max_gamma=0.9))
    pi_b = behaviour(mdp, data)
    V_star = dp.policy_iteration(mdp, tol=1e-12).V
    np.testing.assert_allclose(eiql(mdp, pi_b, p=1.0, form=form, tol=TOL).V, V_star, atol=1e-9)
    V_supp = restricted_optimum(mdp, pi_b)
    previous = -np.inf
    for p in (0.0, 0.3, 0.7, 1.0):
        support = eiql(mdp, pi_b, p=p, form=form, unseen="support", tol=TOL).V
        assert np.all(support <= V_supp + ORDER_ATOL)
        model = eiql(mdp, pi_b, p=p, form=form, tol=TOL).V
        assert np.all(model >= previous - ORDER_ATOL)
        previous = model
        low = eiql(mdp, pi_b, p=p, form=form, unseen="initial", q_init=-1e6, tol=TOL).V
        np.testing.assert_allclose(low, support, atol=AGREEMENT_ATOL)
        high = eiql(mdp, pi_b, p=p, form=form, unseen="initial", q_init=50.0, tol=TOL).V
        assert np.all(high >= low - ORDER_ATOL)
    np.testing.assert_allclose(support, V_supp, atol=AGREEMENT_ATOL)


def test_model_supplies_only_unseen_pairs():
    """With model=, Q off the support comes from the model and on it from the MDP: an MDP that
    agrees with the model on the support gives the same fixed point as the model itself."""
    rng = np.random.default_rng(3)
    S, A = 5, 3
    P_true = rng.exponential(size=(S, A, S))
    P_true /= P_true.sum(2, keepdims=True)
    r_true = rng.normal(size=(S, A))
    r_true[:, 2] += 2.0  # the unseen action is worth taking in the true MDP
    true = TabularMDP(P=P_true, r=r_true, gamma=0.9)
    pi_b = np.array([[0.5, 0.5, 0.0]] * S)
    # An "empirical" MDP: the unseen action 2 is filled with a zero-reward self-loop.
    P_fill, r_fill = P_true.copy(), r_true.copy()
    P_fill[:, 2, :] = np.eye(S)
    r_fill[:, 2] = 0.0
    filled = TabularMDP(P=P_fill, r=r_fill, gamma=0.9)
    reference = eiql(true, pi_b, p=0.4)
    with_model = eiql(filled, pi_b, p=0.4, model=true)
    np.testing.assert_allclose(with_model.V, reference.V, atol=1e-12)
    np.testing.assert_allclose(with_model.Q, reference.Q, atol=1e-12)
    assert np.max(np.abs(eiql(filled, pi_b, p=0.4).V - reference.V)) > 1e-3


def softmax_oracle(mdp, pi_b, p, tau, tau_out, beta, form):
    """Oracle: plain iteration of the softmax EIQL map written from the public mixed_expectile."""
    V = np.zeros(mdp.num_states)
    S, A = mdp.num_states, mdp.num_actions
    for _ in range(20_000):
        Q = mdp.backup(V)
        z = np.exp(beta * (Q - Q.max(1, keepdims=True)))
        pi = z / z.sum(1, keepdims=True)
        if form == "minimizer":
            TV = mixed_expectile(
                np.hstack([Q, Q]),
                np.hstack([(1 - p) * pi_b, p * pi]),
                np.hstack([np.full((S, A), tau), np.full((S, A), tau_out)]),
            )
        else:
            TV = (1 - p) * mixed_expectile(Q, pi_b, tau) + p * mixed_expectile(Q, pi, tau_out)
        if np.max(np.abs(TV - V)) < 1e-14 * (1 + np.max(np.abs(V))):
            return TV
        V = TV
    raise AssertionError("softmax oracle did not converge")


@pytest.mark.parametrize("form", ["minimizer", "paper"])
def test_softmax_policy(form):
    """softmax(beta Q): the fixed point equals an independent plain iteration; beta = 0 makes pi
    uniform; a large beta approaches the greedy answer; the local Lipschitz constant is reported
    and its Jacobian matches central differences."""
    mdp = envs.make("nchain", gamma=0.8)
    pi_b = np.array([[1.0, 0.0]] * 5)
    kwargs = {"p": 0.3, "tau": 0.8, "tau_out": 0.6, "form": form, "policy": "softmax"}
    solution = eiql(mdp, pi_b, beta=0.5, **kwargs)
    oracle = softmax_oracle(mdp, pi_b, 0.3, 0.8, 0.6, 0.5, form)
    np.testing.assert_allclose(solution.V, oracle, atol=AGREEMENT_ATOL)
    assert 0.0 < solution.certificate["lipschitz"] < 1.0
    np.testing.assert_allclose(eiql(mdp, pi_b, beta=0.0, **kwargs).policy, 0.5)
    restricted = eiql(mdp, pi_b, beta=0.0, unseen="support", **kwargs)
    np.testing.assert_array_equal(restricted.policy, pi_b)  # uniform over the one seen action
    greedy = eiql(mdp, pi_b, p=0.3, tau=0.8, tau_out=0.6, form=form).V
    np.testing.assert_allclose(eiql(mdp, pi_b, beta=200.0, **kwargs).V, greedy, atol=1e-6)
    F = _make_map(mdp, pi_b, 0.3, 0.8, 0.6, form, "softmax", 2.0, "model", None, 0.0, "eiql")
    Q = np.random.default_rng(0).normal(size=(5, 2))
    h, numeric = 1e-6, np.zeros_like(Q)
    for s in range(5):
        for a in range(2):
            E = np.zeros_like(Q)
            E[s, a] = h
            numeric[s, a] = (F.apply_q(Q + E)[0][s] - F.apply_q(Q - E)[0][s]) / (2 * h)
    np.testing.assert_allclose(F.q_jacobian(Q), numeric, atol=1e-8)


# --------------------------------------------------------------------------------------------
# Theorem 4.1
# --------------------------------------------------------------------------------------------


def test_theorem_hand_instance():
    """Known answer: seen actions pay 1 and 0, an unseen one 1.5, all end the episode; tau = 0.7.
    Paper form: 0.7(1-p) + 1.5p <= 1 iff p <= 3/8. Minimizer (tau' = 0.7): at v = 1 the FOC
    is -(1-p)/2 * 0.3 + p * 0.7 * 0.5 = 0, so p = 0.3."""
    mdp = ending([1.0, 0.0, 1.5])
    pi_b = np.array([[0.5, 0.5, 0.0], [1.0, 0.0, 0.0]])
    paper = theorem_4_1(mdp, pi_b, tau=0.7)
    assert paper.holds and paper.p_max == pytest.approx(0.375, abs=1e-8)
    assert paper.p_fail - paper.p_max <= 1e-8 and paper.worst_state == 0
    np.testing.assert_allclose(paper.rhs, [1.0, 0.0], atol=1e-12)
    np.testing.assert_allclose(paper.Q_star_support[0], [1.0, 0.0, 1.5], atol=1e-12)
    assert paper.lhs[0] == pytest.approx(1.0, abs=1e-7) and paper.lhs_fail[0] > 1.0
    minimizer = theorem_4_1(mdp, pi_b, tau=0.7, form="minimizer")
    assert minimizer.p_max == pytest.approx(0.3, abs=1e-8)


def test_theorem_fails_where_iql_is_tight():
    """Counterexample to the claim: one seen action (pays 1, ends), one unseen (pays 2, ends).
    IQL already attains V*_supp = 1 there, and V_p = 1 + p > 1 for every p > 0: p_max = 0."""
    check = theorem_4_1(ending([1.0, 2.0]), np.array([[1.0, 0.0], [1.0, 0.0]]), tau=0.9)
    assert check.p_max == 0.0 and not check.holds
    assert check.p_fail <= 1e-8 and check.worst_state == 0
    # Restricting pi to the support (unseen='support') restores the bound for every p.
    assert theorem_4_1(ending([1.0, 2.0]), np.eye(2)[[0, 0]], unseen="support").p_max == 1.0


def test_theorem_against_a_p_grid():
    """Brute force: on a random MDP, the bound V_p <= V*_supp (oracle: restricted Bellman
    iteration) holds on a 41-point p grid exactly up to p_max and fails beyond p_fail."""
    rng = np.random.default_rng(11)
    S, A = 6, 3
    P = rng.exponential(size=(S, A, S))
    r = rng.normal(size=(S, A))
    r[:, 2] += 1.0  # the unseen action is attractive
    mdp = TabularMDP(P=P / P.sum(2, keepdims=True), r=r, gamma=0.8)
    pi_b = np.array([[0.5, 0.5, 0.0]] * S)
    check = theorem_4_1(mdp, pi_b, tau=0.7, p_tol=1e-6)
    assert 0.0 < check.p_max < 1.0
    V_supp = restricted_optimum(mdp, pi_b)
    np.testing.assert_allclose(check.rhs, V_supp, atol=1e-9)
    for p in np.linspace(0.0, 1.0, 41):
        V = eiql(mdp, pi_b, p=float(p), tau=0.7, form="paper", tol=TOL).V
        gap = np.max(V - V_supp)
        if p <= check.p_max:
            assert gap <= 1e-9
        elif p >= check.p_fail:
            assert gap > 0.0


# --------------------------------------------------------------------------------------------
# §4.3 variances
# --------------------------------------------------------------------------------------------


@pytest.mark.parametrize("quantity", ["loss", "gradient"])
def test_variance_closed_form_vs_monte_carlo(quantity):
    """On umaze's EIQL fixed point (uniform pi_b, greedy pi, p = 0.1): the closed-form variances
    match Monte Carlo within 5 standard errors (n = 200000, seed 0; the band is the standard error
    of a sample variance, sqrt((m4 - var^2)/n)); Var(sampled) - Var(weighted) equals
    p(1-p) E[(X1 - X2)^2] > 0."""
    mdp = envs.make("gridmaze:map=umaze")
    S, A = mdp.num_states, mdp.num_actions
    pi_b = np.full((S, A), 1 / A)
    p, tau = 0.1, 0.9
    solution = eiql(mdp, pi_b, p=p, tau=tau)
    d = dp.occupancy_measure(mdp, pi_b).sum(axis=1)
    Q, V, pi = solution.Q, solution.V, solution.policy
    result = value_loss_variances(Q, V, d, pi_b, pi, p=p, tau=tau, quantity=quantity)
    assert result.gap == pytest.approx(
        p * (1 - p) * result.mean_squared_difference, rel=1e-10, abs=1e-18
    )
    # The paper's decomposition of both variances, from the separately computed moments.
    var_sampled = (
        (1 - p) * result.var_in
        + p * result.var_out
        + p * (1 - p) * (result.mean_in - result.mean_out) ** 2
    )
    var_weighted = (
        (1 - p) ** 2 * result.var_in + p**2 * result.var_out + 2 * p * (1 - p) * result.cov
    )
    assert result.var_sampled == pytest.approx(var_sampled, rel=1e-10)
    assert result.var_weighted == pytest.approx(var_weighted, rel=1e-10)
    assert result.gap > 0.0

    rng = np.random.default_rng(0)
    n = 200_000
    s = rng.choice(S, size=n, p=d)
    a = (rng.random(n)[:, None] > np.cumsum(pi_b[s], axis=1)).sum(axis=1)
    a_out = np.argmax(pi[s], axis=1)  # greedy: deterministic
    B = rng.random(n) < p

    def f(u):
        weight = np.where(u < 0, 1 - tau, tau)
        return weight * u**2 if quantity == "loss" else -2 * weight * u

    X1 = f(Q[s, a] - V[s])
    X2 = f(Q[s, a_out] - V[s])
    for Y, exact in (
        ((1 - p) * X1 + p * X2, result.var_weighted),
        (np.where(B, X2, X1), result.var_sampled),
    ):
        centred = Y - Y.mean()
        var = np.mean(centred**2)
        se = np.sqrt((np.mean(centred**4) - var**2) / n)
        assert abs(var - exact) <= 5 * se
    assert result.mean == pytest.approx(
        (1 - p) * result.mean_in + p * result.mean_out, rel=1e-12, abs=1e-18
    )


@settings(max_examples=30, deadline=None)
@given(st.integers(0, 2**32 - 1), st.floats(0.0, 1.0), st.sampled_from(["loss", "gradient"]))
def test_property_sampling_never_lowers_variance(seed, p, quantity):
    """Property: for any Q, V, d, pi_b, pi and p, Var(sampled) >= Var(weighted), with the gap
    p(1-p) E[(X1 - X2)^2]; oracle: the algebraic identity (module docstring)."""
    rng = np.random.default_rng(seed)
    S, A = rng.integers(1, 5), rng.integers(1, 4)
    Q, V = rng.normal(size=(S, A)), rng.normal(size=S)
    d = rng.exponential(size=S)
    pi_b, pi = rng.exponential(size=(S, A)), rng.exponential(size=(S, A))
    result = value_loss_variances(
        Q,
        V,
        d / d.sum(),
        pi_b / pi_b.sum(1, keepdims=True),
        pi / pi.sum(1, keepdims=True),
        p=p,
        tau=0.8,
        tau_out=0.6,
        quantity=quantity,
    )
    scale = 1.0 + result.var_sampled
    assert result.gap >= -1e-12 * scale
    assert result.gap == pytest.approx(
        p * (1 - p) * result.mean_squared_difference, abs=1e-12 * scale
    )


# --------------------------------------------------------------------------------------------
# errors
# --------------------------------------------------------------------------------------------


def test_errors():
    mdp = envs.make("nchain", gamma=0.9)
    pi_b = np.full((5, 2), 0.5)
    with pytest.raises(UnsupportedDiscountError, match="eiql needs gamma < 1"):
        eiql(mdp.replace(gamma=1.0), pi_b)
    with pytest.raises(InvalidInputError, match=r"p \(the probability.*\[0, 1\]; got p = 1.5"):
        eiql(mdp, pi_b, p=1.5)
    with pytest.raises(InvalidInputError, match="tau_out must be a number in the open interval"):
        eiql(mdp, pi_b, tau_out=0.0)
    with pytest.raises(InvalidInputError, match="form must be one of 'minimizer', 'paper'"):
        eiql(mdp, pi_b, form="mix")
    with pytest.raises(InvalidInputError, match="policy must be one of"):
        eiql(mdp, pi_b, policy="awr")
    with pytest.raises(InvalidInputError, match="unseen must be one of"):
        eiql(mdp, pi_b, unseen="zero")
    with pytest.raises(InvalidInputError, match="beta must be a finite number >= 0"):
        eiql(mdp, pi_b, policy="softmax", beta=np.inf)
    with pytest.raises(InvalidInputError, match="model= is used only with unseen='model'"):
        eiql(mdp, pi_b, unseen="support", model=mdp)
    with pytest.raises(InvalidInputError, match="model must be a TabularMDP with the sizes"):
        eiql(mdp, pi_b, model=envs.make("nchain:n=4", gamma=0.9))
    with pytest.raises(InvalidInputError, match="model must have the discount of mdp"):
        eiql(mdp, pi_b, model=mdp.replace(gamma=0.5))
    with pytest.raises(InvalidInputError, match="q_init must be a finite number"):
        eiql(mdp, pi_b, unseen="initial", q_init=np.nan)
    with pytest.raises(InvalidInputError, match="pi_b rows must sum to 1"):
        theorem_4_1(mdp, np.full((5, 2), 0.3))
    with pytest.raises(InvalidInputError, match="p_tol must be a number in"):
        theorem_4_1(mdp, pi_b, p_tol=0.0)
    with pytest.raises(InvalidInputError, match="grid must be an integer >= 1"):
        theorem_4_1(mdp, pi_b, grid=0)
    ones = np.ones((1, 1))
    with pytest.raises(InvalidInputError, match="quantity must be one of 'loss', 'gradient'"):
        value_loss_variances(ones, ones[0], ones[0], ones, ones, p=0.5, tau=0.5, quantity="x")
    with pytest.raises(InvalidInputError, match=r"d must have shape \(1,\)"):
        value_loss_variances(ones, ones[0], np.ones(2), ones, ones, p=0.5, tau=0.5)
    with pytest.raises(InvalidInputError, match="pi must be nonnegative with rows summing to 1"):
        value_loss_variances(ones, ones[0], ones[0], ones, 2 * ones, p=0.5, tau=0.5)
