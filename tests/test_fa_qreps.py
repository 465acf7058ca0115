"""The Q-REPS learner (function_approx.learners.qreps) against exactrl's empirical LBE minimizer.

Route 1: the torch learner, trained by Adam on the transitions' expected loss (or minibatches).
Route 2: :func:`exactrl.sampled.empirical_qreps_step` on the same transitions (L-BFGS + Newton,
gradient ~1e-15). Both minimize the same empirical LBE of N i.i.d. transitions from the
occupancy of the uniform policy.

The gauge: the ELBE is flat along Q -> Q + c (V -> V + c, every Bellman error moves by
-(1-gamma) c, the log term by -(1-gamma) c, the nu0 term by +(1-gamma) c), exactrl fixes its
own gauge (log term = 0) while Adam may drift along the flat direction, so Q tables are compared
by :func:`exactrl.sampled.distance_to_exact`: min over c of max |Q_learned - Q_exact - c| on the
supported pairs (p0 > 0; the tests check every one of them is sampled).

Tolerance: 1e-3 * max(1, max|Q*|) (issue 9), Q* = exactrl's minimizer. The errors measured with
these settings (float32, torch.set_num_threads(1), seed 0) are in the comments of each case.
"""

from __future__ import annotations

import functools

import numpy as np
import pytest
import torch

import function_approx as fa
from exactrl import dp, envs, sampled, sampling
from exactrl.envs import geometry
from exactrl.errors import InvalidInputError
from exactrl.features import gridmaze_coarse
from function_approx.data import TransitionTable, make_source

torch.set_num_threads(1)

ETA = ALPHA = 1.0
#: issue 9's bars: expected loss 1e-3 * max(1, |Q*|), minibatches 1e-2 * |Q*|.
EXPECTED_TOL, MINIBATCH_TOL = 1e-3, 1e-2


@functools.cache
def _case(env: str, n: int, features: str = "onehot"):
    """MDP, p0, N transitions (seed 0) and exactrl's minimizer of their ELBE."""
    mdp = envs.make(env)
    p0 = dp.occupancy_measure(mdp, mdp.uniform_policy())
    batch = sampling.sample_transitions(mdp, p0, n, np.random.default_rng(0))
    phi = None if features == "onehot" else gridmaze_coarse(geometry(env), 2)[0]
    ref = sampled.empirical_qreps_step(batch, mdp, eta=ETA, alpha=ALPHA, phi=phi)
    sampled_pairs = np.zeros(p0.shape, dtype=bool)
    sampled_pairs[batch.s, batch.a] = True
    assert np.all(sampled_pairs[p0 > 0]), "every supported pair must be sampled"
    return mdp, p0, batch, ref


def _train(env: str, n: int, features: str = "onehot", **values):
    _mdp, p0, batch, ref = _case(env, n, features)
    cfg = fa.make_config("qreps", eta=ETA, alpha=ALPHA, features=features, **values)
    run = fa.create(cfg, env, data=batch)
    run.fit()
    return run, p0, ref


def _bar(ref, scale: float) -> float:
    return scale * max(1.0, float(np.abs(ref.Q[np.isfinite(ref.Q)]).max()))


# env, N, config, measured gauge-free error (max|Q*|). lineworld:n=5: the default n = 10 puts
# p0 = 2e-5 on its far states, so even 1e5 transitions miss pairs there and the ELBE has no
# minimizer (exactrl raises); n = 5 keeps every pair sampled at N = 20000.
CASES = {
    # 1.9e-06 (max|Q*| 64.8; tolerance 6.5e-2)
    "nchain-elbe": ("nchain:gamma=0.9", 5000, dict(steps=1000, lr=0.1)),
    # 4.0e-07 (0.92; 1e-3)
    "lineworld-elbe": ("lineworld:n=5", 20000, dict(steps=1000, lr=0.1)),
    # 1.1e-04 (8.44; 8.4e-3): gamma = 0.99 and p0 down to 2e-4 make it the slowest (3000 steps:
    # 2.4e-3)
    "umaze-elbe": ("gridmaze:map=umaze", 20000, dict(steps=4000, lr=0.3)),
    # EG sampler, beta' = eta / 2, average of the last half: 7.2e-05 (64.8; 6.5e-2)
    "nchain-eg": (
        "nchain:gamma=0.9",
        5000,
        dict(steps=1000, lr=0.1, sampler="eg", beta_prime=0.5),
    ),
    # 6.6e-05 (0.92; 1e-3)
    "lineworld-eg": (
        "lineworld:n=5",
        20000,
        dict(steps=1000, lr=0.1, sampler="eg", beta_prime=0.5),
    ),
    # Algorithm 1's order (theta against z_{tau-1}), as exactrl.minmax_qreps_step: 1.9e-04 (64.8)
    "nchain-eg-simultaneous": (
        "nchain:gamma=0.9",
        5000,
        dict(steps=2000, lr=0.1, sampler="eg", beta_prime=0.5, simultaneous=True),
    ),
}


@pytest.mark.parametrize("case", list(CASES))
def test_expected_loss_reaches_the_empirical_lbe_minimizer(case):
    env, n, values = CASES[case]
    run, p0, ref = _train(env, n, **values)
    tol = _bar(ref, EXPECTED_TOL)
    assert sampled.distance_to_exact(run.q_table(), ref.Q, p0) < tol
    # The policy pi0 exp(alpha (Q - V)) is gauge-free; softmax's Jacobian has inf-norm <= 1/2 and
    # the logits' spread moves by <= 2 alpha * distance, hence the bar alpha * tol.
    states = p0.sum(axis=1) > 0
    assert np.abs(run.policy_table() - ref.policy)[states].max() < ALPHA * tol


def test_eg_on_umaze_within_a_looser_measured_bar():
    """EG with beta' < eta is a lagged best response (log(z/b) moves a fraction beta'/eta of the
    way to eta * Delta per step); on umaze (gamma = 0.99, p0 down to 2e-4) that lag slows
    Adam on the rarely visited pairs. Measured at 4000 steps, average of the last 1000:
    beta' = 0.9: 1.0e-2 (rel 1.2e-3); beta' = eta = 1 (the best response): 1.4e-4; beta' = 0.5,
    average of the last 2000: 8.9e-2 (rel 1.0e-2). The bar 3e-3 * max|Q*| is the beta' = 0.9
    measurement with 2.5x room."""
    env, n = "gridmaze:map=umaze", 20000
    run, p0, ref = _train(env, n, steps=4000, lr=0.3, sampler="eg", beta_prime=0.9, burn_in=3000)
    error = sampled.distance_to_exact(run.q_table(), ref.Q, p0)
    assert error < _bar(ref, 3e-3)


def test_best_response_retraces_the_elbe_gradient_steps():
    """Property (Danskin): with the sampler moving first, the best response's theta step is a
    step on the ELBE's gradient, so "br" and "elbe" follow one trajectory (up to roundoff) in
    the expected-loss mode; the average is off to compare iterates. Measured: 1e-13."""
    values = dict(steps=300, lr=0.1, dtype="float64")
    br, _, _ = _train("nchain:gamma=0.9", 5000, sampler="br", average=False, **values)
    elbe, _, _ = _train("nchain:gamma=0.9", 5000, sampler="elbe", **values)
    assert np.abs(br.q_table() - elbe.q_table()).max() < 1e-9


def test_coarse_features_reach_the_feature_constrained_minimizer():
    """coarse:2 on umaze (80 parameters for 144 pairs) against empirical_qreps_step with the same
    phi (exactrl.features.gridmaze_coarse). Measured 4.8e-05 (max|Q*| 8.59, tolerance 8.6e-3);
    2000 steps: 2.0e-3."""
    env, n = "gridmaze:map=umaze", 20000
    run, p0, ref = _train(env, n, "coarse:2", steps=3000, lr=0.3)
    assert sampled.distance_to_exact(run.q_table(), ref.Q, p0) < _bar(ref, EXPECTED_TOL)


def _minibatch_errors(sampler: str, seeds) -> list[float]:
    env, n = "nchain:gamma=0.9", 5000
    _, p0, batch, ref = _case(env, n)
    errors = []
    for seed in seeds:
        cfg = fa.make_config(
            "qreps",
            eta=ETA,
            alpha=ALPHA,
            sampler=sampler,
            beta_prime=0.5,
            batch_size=256,
            steps=1000,
            lr=0.1,
            seed=seed,
        )
        run = fa.create(cfg, env, data=batch)
        run.fit()
        errors.append(sampled.distance_to_exact(run.q_table(), ref.Q, p0) / np.abs(ref.Q).max())
    return errors


def test_minibatch_minmax_with_decaying_lr_over_three_seeds():
    """B = 256 uniform draws from 5000 transitions, EG sampler with its per-row memory of the
    last Bellman error, cosine-decayed lr, average of the last half, 1000 steps. Measured errors
    / max|Q*| (seeds 0, 1, 2): 5.3e-4, 3.2e-4, 5.1e-4 (br: 5.0e-4, 3.6e-4, 4.7e-4; 2000 steps
    of eg: 1.2e-4, 2.6e-4, 8.4e-4). The bar is issue 9's 1e-2."""
    assert max(_minibatch_errors("eg", range(3))) < MINIBATCH_TOL


def test_minibatch_elbe_is_biased():
    """The minibatch ELBE (log of a minibatch mean of exponentials) is a biased estimate of the
    ELBE, so its gradient steps converge near, not to, the minimizer: measured 4.0e-3, 4.4e-3,
    4.4e-3 of max|Q*| for seeds 0-2 (4.1e-3 at 4000 steps: a plateau), 8x the MinMax error on
    the same draws (5.3e-4 for seed 0). The check: more than 3x."""
    assert _minibatch_errors("elbe", [0])[0] > 3 * _minibatch_errors("eg", [0])[0]


def test_next_iteration_freezes_the_policy_and_solves_the_next_step():
    """Iterated Q-REPS: after next_iteration the prior is pi_1 = pi_theta0 (log pi0 = the logits
    before), and training on transitions from p_1 = occupancy(pi_1) reaches
    empirical_qreps_step(batch_1, log_pi0=log pi_1), with a fresh Adam and cosine schedule.
    Measured: iteration 0 1.4e-06, iteration 1 2.5e-06 (max|Q*| 64.8, 75.1); the policy values
    J(pi_0), J(pi_1), J(pi_2) = 12.05, 13.74, 16.46 (exact, dp.policy_value)."""
    env, n = "nchain:gamma=0.9", 5000
    mdp, p0, batch, ref = _case(env, n)
    cfg = fa.make_config("qreps", eta=ETA, alpha=ALPHA, steps=1000, lr=0.1)
    run = fa.create(cfg, env, data=batch)
    run.fit()
    assert sampled.distance_to_exact(run.q_table(), ref.Q, p0) < _bar(ref, EXPECTED_TOL)
    learner = run.learner
    obs = torch.arange(mdp.num_states)
    before = learner.policy_logits(obs).detach()
    learner.next_iteration()
    assert int(learner.iteration) == 1
    assert torch.allclose(learner.log_pi0(obs), before, atol=1e-6)
    # Until its first update the iteration's policy is its reference pi_1 (what it samples).
    assert torch.equal(learner.policy_logits(obs), learner.log_pi0(obs))

    pi1 = np.exp(before.double().numpy())
    pi1 /= pi1.sum(axis=1, keepdims=True)
    p1 = dp.occupancy_measure(mdp, pi1)
    batch1 = sampling.sample_transitions(mdp, p1, n, np.random.default_rng(1))
    log_pi1 = np.log(pi1)
    ref1 = sampled.empirical_qreps_step(batch1, mdp, eta=ETA, alpha=ALPHA, log_pi0=log_pi1)
    table = TransitionTable.from_transitions(batch1, mdp.gamma, mdp.nu0)
    run.source = make_source(table, None, 0, learner.dtype, learner.device)
    run.fit(2000)
    assert sampled.distance_to_exact(run.q_table(), ref1.Q, p1) < _bar(ref1, EXPECTED_TOL)
    states = p1.sum(axis=1) > 0
    assert np.abs(run.policy_table() - ref1.policy)[states].max() < ALPHA * _bar(ref1, 1e-3)
    values = [dp.policy_value(mdp, pi) for pi in (mdp.uniform_policy(), pi1, run.policy_table())]
    assert values[0] < values[1] < values[2]


def test_resume_is_exact_for_the_minmax_sampler_state(tmp_path):
    """z, the per-row memory, the average and the prior are buffers: a run saved at step 100 and
    resumed by a fresh learner ends bit-identical to an uninterrupted one."""
    env, n = "nchain:gamma=0.9", 5000
    _, _, batch, _ = _case(env, n)
    cfg = fa.make_config(
        "qreps", eta=ETA, alpha=ALPHA, sampler="eg", beta_prime=0.5, batch_size=64, steps=200
    )
    whole = fa.create(cfg, env, data=batch)
    whole.fit()
    first = fa.create(cfg, env, data=batch)
    first.fit(100)
    path = first.save(tmp_path / "ckpt.pt")
    second = fa.create(cfg, env, data=batch)
    second.load(path)
    second.fit()
    assert np.array_equal(whole.q_table(), second.q_table())
    assert torch.equal(whole.learner.log_z, second.learner.log_z)
    assert torch.equal(whole.learner.delta_memory, second.learner.delta_memory)

    # The prior (after next_iteration) travels in the state dict too.
    whole.learner.next_iteration()
    fresh = fa.create(cfg, env, data=batch).learner
    fresh.load_state_dict(whole.learner.state_dict())
    obs = torch.arange(5)
    assert torch.equal(fresh.policy_logits(obs), whole.learner.policy_logits(obs))


@pytest.mark.parametrize(
    ("values", "match"),
    [
        (dict(eta=0.0), "eta must be a positive"),
        (dict(alpha=-1.0), "alpha must be a positive"),
        (dict(sampler="sgd"), "sampler must be one of elbe, eg, br"),
        (dict(sampler="eg", beta_prime=2.5, eta=1.0), "beta_prime must be below 2 \\* eta = 2"),
        (dict(burn_in=-1), "burn_in must be an integer >= 0"),
        (dict(average=1), "average must be True or False"),
    ],
)
def test_bad_config_is_one_clear_line(values, match):
    with pytest.raises(InvalidInputError, match=match):
        fa.make_config("qreps", **values)


def test_next_iteration_refuses_an_mlp_and_z_refuses_a_new_table():
    cfg = fa.make_config("qreps", features="mlp:8", steps=2)
    run = fa.create(cfg, "nchain:gamma=0.9", data=500)
    with pytest.raises(InvalidInputError, match="linear in the trained parameters"):
        run.learner.next_iteration()

    cfg = fa.make_config("qreps", sampler="br", steps=2)
    run = fa.create(cfg, "nchain:gamma=0.9", data=500)
    run.fit(1)
    mdp = run.mdp
    p0 = dp.occupancy_measure(mdp, mdp.uniform_policy())
    other = sampling.sample_transitions(mdp, p0, 50, np.random.default_rng(3))
    table = TransitionTable.from_transitions(other, mdp.gamma, mdp.nu0)
    run.source = make_source(table, 8, 0, run.learner.dtype, run.learner.device)
    with pytest.raises(InvalidInputError, match="call next_iteration"):
        run.fit(2)
