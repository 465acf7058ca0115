"""Sampled Q-REPS and REPS against the exact duals (exactrl.qreps, exactrl.reps).

Oracles: the exact L-BFGS solvers of the other modules, the closed-form population empirical LBE,
Jensen's inequality, and the central limit theorem for the bands. Every test is seeded; the bands
are stated next to each constant.
"""

from __future__ import annotations

import numpy as np
import pytest
import scipy.optimize

from exactrl import TabularMDP, dp, envs
from exactrl.errors import InvalidInputError
from exactrl.features import tabular_state_action
from exactrl.qreps import logistic_bellman_error, qreps_step
from exactrl.sampled import (
    distance_to_exact,
    empirical_lbe,
    empirical_qreps_step,
    empirical_reps_dual,
    lbe_bias,
    minmax_qreps,
    minmax_qreps_step,
    population_empirical_lbe,
    population_empirical_qreps_step,
    sampled_reps,
    sampled_reps_step,
)
from exactrl.sampling import Transitions, sample_transitions

#: Bands of sample means: 5 standard errors (a two-sided miss has probability < 1e-6 per entry).
Z = 5.0
#: L-BFGS tolerance of the exact references (their certificates are checked in their own tests).
EXACT_TOL = 1e-9
DETERMINISTIC = "nchain:slip=0,gamma=0.9"
STOCHASTIC = "nchain:slip=0.2,gamma=0.9"


def uniform(mdp: TabularMDP) -> np.ndarray:
    return np.full((mdp.num_states, mdp.num_actions), 1.0 / mdp.num_actions)


def log_uniform(mdp: TabularMDP) -> np.ndarray:
    return np.log(uniform(mdp))


def p0_of(mdp: TabularMDP) -> np.ndarray:
    return dp.occupancy_measure(mdp, uniform(mdp))


# --------------------------------------------------------------------------------------------
# sampling
# --------------------------------------------------------------------------------------------


def test_sample_frequencies_match_p_and_P():
    """Property: (s, a) frequencies match p, and s' frequencies match P(.|s, a), within 5 se."""
    mdp = envs.make("nchain:slip=0.2")
    p = p0_of(mdp)
    N = 200_000
    batch = sample_transitions(mdp, p, N, np.random.default_rng(0))
    S, A = mdp.num_states, mdp.num_actions
    freq = np.bincount(batch.s * A + batch.a, minlength=S * A).reshape(S, A) / N
    assert np.all(np.abs(freq - p) <= Z * np.sqrt(p * (1 - p) / N) + 1e-12)
    counts = np.zeros((S, A, S))
    np.add.at(counts, (batch.s, batch.a, batch.s_next), 1.0)
    n_sa = counts.sum(axis=2, keepdims=True)
    P = mdp.dense_P()
    assert np.all(np.abs(counts / n_sa - P) <= Z * np.sqrt(P * (1 - P) / n_sa) + 1e-12)
    R = mdp.R.toarray().reshape(S, A, S)
    np.testing.assert_array_equal(batch.r, R[batch.s, batch.a, batch.s_next])
    assert not batch.done.any()  # NChain has no terminal state


def test_stored_zeros_are_never_drawn_and_done_marks_the_terminal_state():
    """Property: slip = 0 keeps zero entries in P; they never come out. Lineworld's done flags."""
    mdp = envs.make("nchain:slip=0")
    batch = sample_transitions(mdp, p0_of(mdp), 50_000, np.random.default_rng(1))
    forward = batch.a == 0
    np.testing.assert_array_equal(batch.s_next[forward], np.minimum(batch.s[forward] + 1, 4))
    np.testing.assert_array_equal(batch.s_next[~forward], 0)
    line = envs.make("lineworld:n=4")
    batch = sample_transitions(line, p0_of(line), 2_000, np.random.default_rng(2))
    np.testing.assert_array_equal(batch.done, batch.s_next == 4)
    assert batch.done.any() and not batch.done.all()


def test_rewards_without_R_are_r_of_the_pair():
    P = np.zeros((2, 2, 2))
    P[:, :, 0] = P[:, :, 1] = 0.5
    mdp = TabularMDP(P=P, r=[[1.0, 2.0], [3.0, 4.0]], gamma=0.5)
    batch = sample_transitions(mdp, np.full((2, 2), 0.25), 100, np.random.default_rng(3))
    np.testing.assert_array_equal(batch.r, mdp.r[batch.s, batch.a])


def test_sampling_errors():
    mdp = envs.make("nchain")
    rng = np.random.default_rng(0)
    with pytest.raises(InvalidInputError, match="p must have shape"):
        sample_transitions(mdp, np.ones(3), 10, rng)
    with pytest.raises(InvalidInputError, match="summing to 1"):
        sample_transitions(mdp, np.ones((5, 2)), 10, rng)
    with pytest.raises(InvalidInputError, match="n must be an integer"):
        sample_transitions(mdp, p0_of(mdp), 0, rng)
    with pytest.raises(InvalidInputError, match=r"numpy\.random\.Generator"):
        sample_transitions(mdp, p0_of(mdp), 10, 0)
    with pytest.raises(InvalidInputError, match="one length N"):
        Transitions(s=[0], a=[0], r=[0.0, 1.0], s_next=[0], done=[False])
    bad = Transitions(s=[7], a=[0], r=[0.0], s_next=[0], done=[False])
    with pytest.raises(InvalidInputError, match=r"batch.s must lie in \[0, S\)"):
        empirical_lbe(np.zeros(10), bad, mdp, phi=None, log_pi0=log_uniform(mdp), eta=1, alpha=1)


# --------------------------------------------------------------------------------------------
# the empirical LBE, its population limit and the exact G
# --------------------------------------------------------------------------------------------


@pytest.mark.parametrize("spec", [DETERMINISTIC, STOCHASTIC])
def test_gradients(spec):
    """Property: the analytic gradients agree with finite differences (scipy check_grad)."""
    mdp = envs.make(spec)
    batch = sample_transitions(mdp, p0_of(mdp), 500, np.random.default_rng(4))
    kwargs = {"phi": None, "log_pi0": log_uniform(mdp), "eta": 0.7, "alpha": 1.3}
    rng = np.random.default_rng(5)
    for fun, theta in (
        (lambda th: empirical_lbe(th, batch, mdp, **kwargs), rng.normal(size=10)),
        (
            lambda th: population_empirical_lbe(th, mdp, log_p0=np.log(p0_of(mdp)), **kwargs),
            rng.normal(size=10),
        ),
        (lambda th: empirical_reps_dual(th, batch, mdp, psi=None, eta=0.7), rng.normal(size=5)),
    ):
        err = scipy.optimize.check_grad(
            lambda th, f=fun: f(th)[0], lambda th, f=fun: f(th)[1], theta
        )
        assert err < 1e-5


def test_population_elbe_is_G_on_deterministic_and_above_it_on_stochastic():
    """Property (Jensen over s'): population ELBE == G for deterministic P, >= G otherwise."""
    rng = np.random.default_rng(6)
    for spec, equal in ((DETERMINISTIC, True), (STOCHASTIC, False)):
        mdp = envs.make(spec)
        kwargs = {
            "phi": tabular_state_action(5, 2),
            "log_p0": np.log(p0_of(mdp)),
            "log_pi0": log_uniform(mdp),
            "eta": 1.0,
            "alpha": 1.0,
        }
        for _ in range(5):
            theta = rng.normal(scale=5.0, size=10)
            G, _ = logistic_bellman_error(theta, mdp, **kwargs)
            G_bar, _ = population_empirical_lbe(theta, mdp, **kwargs)
            if equal:
                assert G_bar == pytest.approx(G, abs=1e-10)
            else:
                assert G_bar > G + 1e-3


def test_empirical_lbe_converges_to_the_population_value():
    """Property (LLN at a fixed θ): |Ĝ - Ḡ| shrinks with N; the band is 5 se of the log-mean."""
    mdp = envs.make(STOCHASTIC)
    theta = np.random.default_rng(7).normal(size=10)
    kwargs = {"phi": None, "log_pi0": log_uniform(mdp), "eta": 1.0, "alpha": 1.0}
    G_bar, _ = population_empirical_lbe(theta, mdp, log_p0=np.log(p0_of(mdp)), **kwargs)
    batch = sample_transitions(mdp, p0_of(mdp), 100_000, np.random.default_rng(8))
    G_hat, _ = empirical_lbe(theta, batch, mdp, **kwargs)
    # delta method: se of (1/eta) log mean(Y) is sd(Y) / (eta mean(Y) sqrt(N)).
    S, A = 5, 2
    V = np.log(np.exp(theta.reshape(S, A)) @ np.full(A, 0.5))
    y = np.exp(batch.r + 0.9 * V[batch.s_next] - theta.reshape(S, A)[batch.s, batch.a])
    se = y.std() / (y.mean() * np.sqrt(len(batch)))
    assert abs(G_hat - G_bar) <= Z * se


def _errors(mdp, reference_Q, Ns, seeds, eta=1.0, alpha=1.0):
    p0 = p0_of(mdp)
    return np.array(
        [
            [
                distance_to_exact(
                    empirical_qreps_step(
                        sample_transitions(mdp, p0, N, np.random.default_rng([11, N, seed])),
                        mdp,
                        eta=eta,
                        alpha=alpha,
                    ).Q,
                    reference_Q,
                    p0,
                )
                for seed in range(seeds)
            ]
            for N in Ns
        ]
    )


#: N and seeds of the rate tests: 12 seeds make the mean error's log stable to about ±0.15.
RATE_NS = (1_000, 10_000, 100_000)
RATE_SEEDS = 12
#: error(N) <= C / sqrt(N) for every seed: C = 60 is about twice the largest seen (NChain, γ = 0.9,
#: where the LBE's Hessian has an eigenvalue of 1e-6 besides the gauge, so the constant is large).
RATE_CONSTANT = 60.0


@pytest.mark.slow
def test_empirical_qreps_converges_to_exact_qreps_at_rate_root_N_on_deterministic_chain():
    """Property: on deterministic NChain the ELBE minimizer -> exact Q-REPS θ* as N^(-1/2).

    Oracle: exactrl.qreps.qreps_step. Checks the fitted log-log slope of the mean error (in
    [-0.8, -0.3] around -1/2) and error * sqrt(N) <= RATE_CONSTANT for every seed.
    """
    mdp = envs.make(DETERMINISTIC)
    exact = qreps_step(mdp, eta=1.0, alpha=1.0, tol=EXACT_TOL)
    errors = _errors(mdp, exact.Q, RATE_NS, RATE_SEEDS)
    slope = np.polyfit(np.log(RATE_NS), np.log(errors.mean(axis=1)), 1)[0]
    assert -0.8 <= slope <= -0.3, slope
    assert np.all(errors * np.sqrt(np.array(RATE_NS))[:, None] <= RATE_CONSTANT)


@pytest.mark.slow
def test_stochastic_chain_bias_elbe_converges_to_population_minimizer_not_theta_star():
    """Property: on NChain with slip 0.2 the ELBE minimizer converges to the population-ELBE
    minimizer θ̄ (error ~ N^(-1/2)), which is a clearly different point from θ*.

    Oracles: exactrl.qreps.qreps_step (θ*), population_empirical_qreps_step (θ̄, closed form).
    """
    mdp = envs.make(STOCHASTIC)
    bias = lbe_bias(mdp, eta=1.0, alpha=1.0, tol=EXACT_TOL)
    # The measured bias (η = α = 1): Q distance 6.65, G(θ̄) - G(θ*) = 0.70, policy 0.33.
    assert bias.Q_distance > 1.0
    assert bias.G_at_population > bias.G_at_exact + 0.1
    assert bias.policy_distance > 0.1
    # Jensen's chain: G(θ*) <= G(θ̄) <= Ḡ(θ̄) <= Ḡ(θ*).
    assert bias.G_at_exact <= bias.G_at_population <= bias.population_min
    assert bias.population_min <= bias.population_at_exact
    population = population_empirical_qreps_step(mdp, eta=1.0, alpha=1.0, tol=EXACT_TOL)
    exact = qreps_step(mdp, eta=1.0, alpha=1.0, tol=EXACT_TOL)
    to_population = _errors(mdp, population.Q, RATE_NS, RATE_SEEDS)
    to_exact = _errors(mdp, exact.Q, RATE_NS[-1:], RATE_SEEDS)
    slope = np.polyfit(np.log(RATE_NS), np.log(to_population.mean(axis=1)), 1)[0]
    assert -0.8 <= slope <= -0.3, slope
    assert np.all(to_population * np.sqrt(np.array(RATE_NS))[:, None] <= RATE_CONSTANT)
    # At N = 1e5 every sampled minimizer is still about the bias away from θ*.
    assert np.all(to_exact >= 0.5 * bias.Q_distance)


def test_no_bias_on_deterministic_chain():
    """Property: with deterministic transitions θ̄ = θ* (both minimize the same function)."""
    bias = lbe_bias(envs.make(DETERMINISTIC), eta=1.0, alpha=1.0, tol=EXACT_TOL)
    assert bias.Q_distance < 1e-6
    assert bias.G_at_population == pytest.approx(bias.G_at_exact, abs=1e-10)
    assert bias.population_min == pytest.approx(bias.G_at_exact, abs=1e-10)


def test_unsampled_pair_has_no_minimizer():
    mdp = envs.make(DETERMINISTIC)
    batch = Transitions(s=[0, 0], a=[0, 1], r=[0.0, 2.0], s_next=[1, 0], done=[False, False])
    with pytest.raises(InvalidInputError, match=r"no minimizer: 2 pair\(s\)"):
        empirical_qreps_step(batch, mdp, eta=1.0, alpha=1.0)


# --------------------------------------------------------------------------------------------
# MinMax-Q-REPS
# --------------------------------------------------------------------------------------------


@pytest.mark.parametrize("sampler", ["eg", "br"])
def test_minmax_qreps_improves_the_policy(sampler):
    """Property: J(π_k) (exact, dp.policy_value) rises from uniform to near J* on NChain.

    Seeded; measured (η = α = 1, β = β' = 0.5, T = 300, B = 16, N = 1000): EG 12.05 -> 25.12,
    BR 12.05 -> 25.21, J* = 25.50.
    """
    mdp = envs.make(STOCHASTIC)
    solution = minmax_qreps(
        mdp,
        eta=1.0,
        alpha=1.0,
        iterations=10,
        transitions=1_000,
        steps=300,
        beta=0.5,
        beta_prime=0.5,
        sampler=sampler,
        batch_size=16,
        rng=np.random.default_rng(0),
    )
    values = np.asarray(solution.extras["policy_values"])
    optimal = float(mdp.nu0 @ dp.value_iteration(mdp).V)
    assert values.shape == (11,)
    assert values[-1] >= values[0] + 0.9 * (optimal - values[0])
    assert values[-1] > values[5] > values[0]
    assert solution.certificate["policy_value"] == values[-1]


def test_minmax_step_approaches_the_elbe_minimum():
    """Property: the averaged SGD/EG iterate's Ĝ is above min Ĝ (L-BFGS) and close to it."""
    mdp = envs.make(STOCHASTIC)
    batch = sample_transitions(mdp, p0_of(mdp), 1_000, np.random.default_rng(9))
    best = empirical_qreps_step(batch, mdp, eta=1.0, alpha=1.0)
    step = minmax_qreps_step(
        batch,
        mdp,
        eta=1.0,
        alpha=1.0,
        steps=2_000,
        beta=0.5,
        beta_prime=0.5,
        rng=np.random.default_rng(10),
        batch_size=32,
    )
    assert best.objective - 1e-9 <= step.objective <= best.objective + 0.5
    assert step.certificate["saddle_gap_z"] >= 0.0
    assert step.weights.shape == (1_000,) and step.weights.sum() == pytest.approx(1.0)


def test_minmax_errors():
    mdp = envs.make(STOCHASTIC)
    batch = sample_transitions(mdp, p0_of(mdp), 10, np.random.default_rng(0))
    common = {"eta": 1.0, "alpha": 1.0, "steps": 5, "beta": 0.1, "rng": np.random.default_rng(0)}
    with pytest.raises(InvalidInputError, match="sampler must be one of"):
        minmax_qreps_step(batch, mdp, sampler="sgd", beta_prime=0.1, **common)
    with pytest.raises(InvalidInputError, match="needs the step size beta_prime"):
        minmax_qreps_step(batch, mdp, sampler="eg", **common)
    with pytest.raises(InvalidInputError, match="steps must be an integer"):
        minmax_qreps_step(batch, mdp, **{**common, "steps": 0}, sampler="br")
    with pytest.raises(InvalidInputError, match="gamma < 1"):
        minmax_qreps(mdp.replace(gamma=1.0), iterations=1, transitions=5, sampler="br", **common)


# --------------------------------------------------------------------------------------------
# sample-based REPS
# --------------------------------------------------------------------------------------------


@pytest.mark.slow
def test_sampled_reps_approaches_exact_reps_on_deterministic_chain():
    """Property: sampled REPS -> exact REPS (V up to the gauge, and the policy) as N^(-1/2).

    Oracle: exactrl.reps.reps_step (regularized, η fixed).
    """
    from exactrl.reps import reps_step

    mdp = envs.make(DETERMINISTIC)
    p0 = p0_of(mdp)
    exact = reps_step(mdp, eta=0.5, log_p0=np.log(p0), tol=EXACT_TOL)
    v_err, pi_err = [], []
    for N in RATE_NS:
        steps = [
            sampled_reps_step(
                sample_transitions(mdp, p0, N, np.random.default_rng([12, N, seed])), mdp, eta=0.5
            )
            for seed in range(RATE_SEEDS)
        ]
        v_err.append([distance_to_exact(s.V, exact.V, p0.sum(axis=1)) for s in steps])
        pi_err.append([np.abs(s.policy - exact.policy).max() for s in steps])
    for errors, constant in ((np.array(v_err), 100.0), (np.array(pi_err), 8.0)):
        slope = np.polyfit(np.log(RATE_NS), np.log(errors.mean(axis=1)), 1)[0]
        assert -0.8 <= slope <= -0.3, slope
        # C about twice the largest seen against a private reference (52 for V, 3.8 for pi).
        assert np.all(errors * np.sqrt(np.array(RATE_NS))[:, None] <= constant)


def test_sampled_reps_policy_is_the_weighted_nll_maximizer():
    """Property: the closed-form policy beats perturbed tabular policies on the weighted NLL."""
    mdp = envs.make(STOCHASTIC)
    batch = sample_transitions(mdp, p0_of(mdp), 2_000, np.random.default_rng(13))
    step = sampled_reps_step(batch, mdp, eta=0.5)
    assert step.weights.sum() == pytest.approx(1.0)

    def nll(policy):
        return -float(step.weights @ np.log(policy[batch.s, batch.a]))

    rng = np.random.default_rng(14)
    for _ in range(20):
        other = step.policy * np.exp(0.1 * rng.normal(size=step.policy.shape))
        assert nll(other / other.sum(axis=1, keepdims=True)) > nll(step.policy)


def test_sampled_reps_improves_the_policy():
    """Property: iterated sampled REPS on NChain (slip 0.2) climbs to near J* (seeded).

    Measured (η = 0.5, N = 2000): 12.05 -> 25.49 in 10 iterations, J* = 25.50.
    """
    mdp = envs.make(STOCHASTIC)
    solution = sampled_reps(
        mdp, eta=0.5, iterations=10, transitions=2_000, rng=np.random.default_rng(0)
    )
    values = np.asarray(solution.extras["policy_values"])
    optimal = float(mdp.nu0 @ dp.value_iteration(mdp).V)
    assert values[-1] >= values[0] + 0.95 * (optimal - values[0])


def test_distance_to_exact_is_gauge_free():
    Q = np.arange(6.0).reshape(3, 2)
    assert distance_to_exact(Q + 3.0, Q, np.ones((3, 2), dtype=bool)) == 0.0
    assert distance_to_exact(Q + np.eye(3, 2), Q, np.full((3, 2), 0.2)) == 0.5
    assert distance_to_exact(np.full((3, 2), -np.inf), Q, np.zeros((3, 2))) == 0.0
    with pytest.raises(InvalidInputError, match="one shape"):
        distance_to_exact(Q, Q.ravel(), Q)
