"""The REPS learner (function_approx.learners.reps) against exactrl.sampled.sampled_reps_step.

Oracle: on the expected loss over N i.i.d. transitions of the uniform policy's occupancy, the
learner's V is the minimizer of the empirical REPS dual, which ``sampled_reps_step`` finds by
L-BFGS + Newton on the same transitions, and its one-hot policy is the weighted-frequency
maximizer of the weighted NLL that ``sampled_reps_step`` writes in closed form. V is compared up
to a constant (``distance_to_exact``: the dual is flat along V + c since every transition
bootstraps with d = gamma), on the states where the empirical dual has a minimizer
(``identified_states``; elsewhere V runs off to +-inf, and L-BFGS and the learner stop at different
places along the ray: on lineworld, V(8) = -188 vs -34). Tolerances: 1e-3 * max(1, max|V*|)
(V* = sampled_reps_step's V on those states, in exactrl's gauge), as measured below.
"""

from __future__ import annotations

import numpy as np
import pytest
import torch

import function_approx as fa
from exactrl import dp, envs, sampling
from exactrl.errors import InvalidInputError
from exactrl.features import gridmaze_coarse
from exactrl.sampled import distance_to_exact, sampled_reps_step
from function_approx.data import TransitionTable, make_source
from function_approx.exact import identified_states

torch.set_num_threads(1)

#: Transitions per data set (as ``exactrl sample``'s default order of magnitude).
N = 10_000
ETA = 1.0
#: The expected-loss bar on V, relative to max(1, max|V*|) (the brief's).
V_REL_TOL = 1e-3
#: The bar on the one-hot policy: max |pi - pi_exact| over the identified states. Measured (float32,
#: Adam, cosine lr): nchain 9e-8, lineworld 1.4e-3, umaze 4.3e-4 (the weighted NLL of states with
#: ~10 samples converges last).
POLICY_TOL = 5e-3


def _transitions(env: str, seed: int = 0, n: int = N):
    mdp = envs.make(env)
    p0 = dp.occupancy_measure(mdp, mdp.uniform_policy())
    return mdp, sampling.sample_transitions(mdp, p0, n, np.random.default_rng(seed))


def _identified(batch, S: int, nu0: np.ndarray) -> np.ndarray:
    identified = identified_states(batch.s, batch.s_next, nu0)
    assert identified.shape == (S,)
    return identified


def _run(env: str, batch, **config):
    config = {"eta": ETA, **config} if "epsilon" not in config else config
    steps = config["steps"]
    cfg = fa.make_config("reps", log_every=steps, eval_every=steps, **config)
    run = fa.create(cfg, env, data=batch)
    run.fit()
    return run


def _v_error(run, step, support) -> tuple[float, float]:
    """(gauge-free distance of V on ``support``, the bar 1e-3 * max(1, max|V*|))."""
    error = distance_to_exact(run.learner.v_table(run.mdp), step.V, support)
    return error, V_REL_TOL * max(1.0, float(np.abs(step.V[support]).max()))


# --------------------------------------------------------------------------------------------
# the expected loss, one-hot
# --------------------------------------------------------------------------------------------


@pytest.mark.parametrize(
    ("env", "lr", "steps", "identified"),
    [
        # measured dV: 1.2e-6 (bar 6.6e-2: max|V*| = 66), policy 1.9e-7
        ("nchain:gamma=0.9", 0.3, 300, 5),
        # measured dV: 3.7e-4 (bar 1.5e-3), policy 1.4e-3; states 5-9 are not identified
        ("lineworld", 1.0, 1000, 6),
        # measured dV: 1.1e-4 (bar 7e-3), policy 4.3e-4 (1500 steps: 3.2e-3 and 1.4e-2)
        ("gridmaze:map=umaze", 1.0, 2000, 36),
    ],
)
def test_expected_loss_matches_sampled_reps_step(env, lr, steps, identified):
    """Property: V (gauge-free) and the policy are sampled_reps_step's on the same transitions."""
    mdp, batch = _transitions(env)
    support = _identified(batch, mdp.num_states, mdp.nu0)
    assert support.sum() == identified
    run = _run(env, batch, steps=steps, lr=lr)
    step = sampled_reps_step(batch, mdp, eta=ETA)
    error, bar = _v_error(run, step, support)
    assert error <= bar, (error, bar)
    policy_error = np.abs(run.policy_table() - step.policy)[support].max()
    assert policy_error <= POLICY_TOL, policy_error
    # q_table is V broadcast over the actions (the cross-check's convention).
    q = run.q_table()
    assert q.shape == (mdp.num_states, mdp.num_actions) and q.dtype == np.float64
    assert np.array_equal(q, np.repeat(run.learner.v_table(mdp)[:, None], mdp.num_actions, 1))


def _coarse_policy(step, phi, S: int, A: int) -> np.ndarray:
    """The maximizer of the weighted NLL over softmax policies linear in ``phi`` (L-BFGS): with the
    pair weights p = step.p, -sum p(s,a) log pi(a|s) is convex in theta."""
    from scipy.optimize import minimize
    from scipy.special import logsumexp

    features = phi.toarray().reshape(S, A, -1)
    p, mass = step.p, step.p.sum(axis=1)

    def nll(theta):
        logits = features @ theta
        log_pi = logits - logsumexp(logits, axis=1, keepdims=True)
        grad = np.einsum("s,sa,sak->k", mass, np.exp(log_pi), features)
        return -float((p * log_pi).sum()), grad - np.einsum("sa,sak->k", p, features)

    theta0 = np.zeros(features.shape[2])
    options = {"gtol": 1e-12, "ftol": 1e-15, "maxiter": 10_000}
    theta = minimize(nll, theta0, jac=True, method="L-BFGS-B", options=options).x
    assert np.abs(nll(theta)[1]).max() < 1e-7
    logits = features @ theta
    return np.exp(logits - logsumexp(logits, axis=1, keepdims=True))


def test_coarse_features_match_the_feature_constrained_step():
    """Property: with V = psi theta (gridmaze coarse:2), V is sampled_reps_step(psi=psi)'s, and
    the policy (softmax linear in the coarse phi) is the weighted-NLL maximizer in that class."""
    env = "gridmaze:map=umaze"
    mdp, batch = _transitions(env)
    phi, psi = gridmaze_coarse(envs.geometry(env), 2)
    run = _run(env, batch, steps=2000, lr=1.0, features="coarse:2")
    step = sampled_reps_step(batch, mdp, eta=ETA, psi=psi)
    support = _identified(batch, mdp.num_states, mdp.nu0)
    error, bar = _v_error(run, step, support)
    assert error <= bar, (error, bar)  # measured 7.8e-6 (bar 6.7e-3); 1000: 4.9e-3
    # V is constant on each square: the learner is in the span of psi.
    V = run.learner.v_table(mdp)
    square = np.asarray(psi.argmax(axis=1)).ravel()
    assert all(np.ptp(V[square == k]) < 1e-6 for k in range(psi.shape[1]))
    # measured 2.8e-4 (1500 steps: 1.1e-2, 3000: 3.9e-6); the tabular policy is 0.28 away
    pi_class = _coarse_policy(step, phi, mdp.num_states, mdp.num_actions)
    assert np.abs(run.policy_table() - pi_class)[support].max() < POLICY_TOL
    assert np.abs(step.policy - pi_class)[support].max() > 0.1


def test_the_dual_is_flat_along_v_plus_c():
    """Property: V + c leaves the dual and the weights unchanged (every d_n = gamma)."""
    env = "nchain:gamma=0.9"
    mdp, batch = _transitions(env, n=500)
    run = fa.create(fa.make_config("reps", eta=2.0, dtype="float64"), env, data=batch)
    learner, data = run.learner, run.source.next()
    with torch.no_grad():
        learner.v.net.weight.copy_(torch.randn(mdp.num_states, 1, dtype=torch.float64))
        x0, g0 = learner.logits(data)
        learner.v.net.weight.add_(3.7)
        x1, g1 = learner.logits(data)
    assert abs(float(g1 - g0)) < 1e-12
    assert torch.allclose(torch.softmax(x0, 0), torch.softmax(x1, 0), atol=1e-14)
    # ... and the dual is the empirical REPS dual of exactrl at the same V.
    from exactrl.sampled import empirical_reps_dual

    theta = learner.v_table(mdp)
    value, _ = empirical_reps_dual(theta, batch, mdp, psi=np.eye(mdp.num_states), eta=2.0)
    assert abs(float(g1) - value) < 1e-10


# --------------------------------------------------------------------------------------------
# the constrained form, minibatches, the iterated algorithm
# --------------------------------------------------------------------------------------------


def test_constrained_form_learns_eta_with_kl_at_epsilon():
    """Property: the learned eta puts KL(z || 1/N) at epsilon, and V, pi are the regularized
    step's at 1/eta (g(theta, eta) = eta epsilon + g_reg(theta; 1/eta))."""
    env, epsilon = "nchain:gamma=0.9", 0.1
    mdp, batch = _transitions(env)
    run = _run(env, batch, steps=300, lr=0.3, epsilon=epsilon)
    eta = run.learner.eta  # measured 5.0701 (the regularized equivalent: 1/eta = 0.197)
    step = sampled_reps_step(batch, mdp, eta=1.0 / eta)
    z = step.weights
    kl = float(np.sum(z * np.log(z * len(batch))))
    assert abs(kl - epsilon) < 1e-5  # measured 8e-9
    assert abs(run.rows[-1]["kl"] - epsilon) < 1e-5  # the learner's own (aggregated): 2.4e-8
    error, bar = _v_error(run, step, np.ones(mdp.num_states, dtype=bool))
    assert error <= bar, (error, bar)  # measured 5.3e-6 (bar 1.9e-2)
    assert np.abs(run.policy_table() - step.policy).max() < 1e-5  # measured 1.4e-7


def test_minibatch_decaying_lr_within_1e_2_over_3_seeds():
    """Minibatches of 256, cosine lr 0.5, 500 steps: within 1e-2 * max(1, max|V*|).

    Measured dV (bar 0.66, max|V*| = 66): 0.15, 0.23, 0.36 for seeds 0, 1, 2, the policy 0.026,
    0.031, 0.032 (lr 0.3, 1000 steps: 0.22, 0.37, 0.26; there B = 64 gives 2.0 and B = 1024 0.014
    on seed 1: the minibatch log-mean-exp's O(1/B) bias and the noise).
    """
    env = "nchain:gamma=0.9"
    for seed in range(3):
        mdp, batch = _transitions(env, seed=seed)
        run = _run(env, batch, steps=500, lr=0.5, batch_size=256, seed=seed)
        step = sampled_reps_step(batch, mdp, eta=ETA)
        error = distance_to_exact(run.learner.v_table(mdp), step.V, np.ones(5, dtype=bool))
        assert error <= 1e-2 * max(1.0, np.abs(step.V).max()), (seed, error)
        assert np.abs(run.policy_table() - step.policy).max() < 0.05, seed


def test_learned_normalizer_removes_the_small_minibatch_bias():
    """B = 64: the batch log-sum-exp's O(1/B) bias puts V outside the 1e-2 bar; the learned
    normalizer (unbiased minibatch gradients), on the same data and draws, is inside it.

    Measured dV (bar 0.66), seeds 0, 1, 2: learned 0.053, 0.43, 0.17; batch 1.48, 1.20, 1.98.
    """
    env = "nchain:gamma=0.9"
    mdp, batch = _transitions(env)
    step = sampled_reps_step(batch, mdp, eta=ETA)
    bar = 1e-2 * max(1.0, np.abs(step.V).max())
    errors = {}
    for normalizer in ("batch", "learned"):
        run = _run(env, batch, steps=500, lr=0.5, batch_size=64, normalizer=normalizer)
        errors[normalizer] = distance_to_exact(run.learner.v_table(mdp), step.V, np.ones(5, bool))
    assert errors["learned"] <= bar < errors["batch"], errors


def test_constant_lr_minibatch_is_not_within_the_expected_loss_bar():
    """The bar can fail: constant lr 0.5, B = 256 stays at its noise floor (measured dV 0.40
    against the expected-loss bar 0.066; the policy 0.17)."""
    env = "nchain:gamma=0.9"
    mdp, batch = _transitions(env)
    run = _run(env, batch, steps=500, lr=0.5, batch_size=256, lr_schedule="constant")
    step = sampled_reps_step(batch, mdp, eta=ETA)
    error, bar = _v_error(run, step, np.ones(5, dtype=bool))
    assert error > bar, (error, bar)


def test_next_iteration_is_the_second_step_of_sampled_reps():
    """Property: after next_iteration() on fresh transitions of the fitted policy, the learner
    is sampled_reps's second step (warm-started, previous policy kept)."""
    env = "nchain:gamma=0.9"
    mdp, first = _transitions(env)
    run = _run(env, first, steps=300, lr=0.3)
    step1 = sampled_reps_step(first, mdp, eta=ETA)
    p1 = dp.occupancy_measure(mdp, step1.policy)
    second = sampling.sample_transitions(mdp, p1, N, np.random.default_rng(1))
    table = TransitionTable.from_transitions(second, mdp.gamma, mdp.nu0)
    run.source = make_source(table, None, 0, torch.float32, torch.device("cpu"))
    run.learner.next_iteration()
    assert run.learner._schedulers["v"].last_epoch == 0  # the schedule restarts
    run.fit(600)
    step2 = sampled_reps_step(second, mdp, eta=ETA, policy=step1.policy, theta0=step1.theta)
    error, bar = _v_error(run, step2, np.ones(5, dtype=bool))
    assert error <= bar, (error, bar)  # measured 3.2e-6 (bar 8.1e-2)
    assert np.abs(run.policy_table() - step2.policy).max() < POLICY_TOL  # measured 6e-8
    # the second step moved the policy (so the check is not the first step's again)
    assert np.abs(step2.policy - step1.policy).max() > 0.05  # 0.19


def test_resume_is_bit_identical_with_the_learned_scalars(tmp_path):
    """Checkpoints carry log eta and the learned normalizer: interrupted and resumed == straight."""
    env = "nchain:gamma=0.9"
    _, batch = _transitions(env, n=1000)
    cfg = fa.make_config(
        "reps", steps=40, lr=0.1, batch_size=32, epsilon=0.2, normalizer="learned",
        checkpoint_every=10, log_every=10, eval_every=20,
    )  # fmt: skip
    straight = fa.create(cfg, env, data=batch)
    straight.fit()
    first = fa.create(cfg, env, data=batch, out=tmp_path / "run")
    first.prepare()
    first.fit(stop=lambda step: step == 20)
    again = fa.create(cfg, env, data=batch, out=tmp_path / "run")
    again.prepare(resume=True)
    assert again.step == 20
    again.fit()
    a, b = straight.learner.state_dict(), again.learner.state_dict()
    assert {"log_eta", "log_normalizer"} <= set(a)
    assert all(torch.equal(a[k], b[k]) for k in a)


# --------------------------------------------------------------------------------------------
# the config
# --------------------------------------------------------------------------------------------


def test_config_defaults_and_errors():
    assert fa.make_config("reps").eta == 1.0 and not fa.make_config("reps").constrained
    cfg = fa.make_config("reps", epsilon=0.2)
    assert cfg.constrained and cfg.eta is None
    with pytest.raises(InvalidInputError, match=r"exactly one of eta \(regularized\) or epsilon"):
        fa.make_config("reps", eta=1.0, epsilon=0.1)
    with pytest.raises(InvalidInputError, match="eta must be a positive finite number"):
        fa.make_config("reps", eta=-1.0)
    with pytest.raises(InvalidInputError, match="epsilon must be a positive finite number"):
        fa.make_config("reps", epsilon=0.0)
    with pytest.raises(InvalidInputError, match="normalizer must be one of batch, learned"):
        fa.make_config("reps", normalizer="mean")
    with pytest.raises(InvalidInputError, match="REPS/Q-REPS train on Transitions"):
        fa.create(fa.make_config("reps", steps=1), "nchain", data="uniform,episodes=5")
