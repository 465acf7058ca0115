"""CQL(H) on a box of actions (issue 10, parts 1 and 4): the sampled log-sum-exp against the exact
integral, the update's behaviour (finite losses, the penalty's direction, one batched pass of both
critics), exact resume, and the refusals."""

from __future__ import annotations

import io
import itertools
import math

import numpy as np
import pytest
import torch
from scipy import integrate

from exactrl.errors import InvalidInputError
from function_approx.data import TransitionTable, make_source
from function_approx.diagnostics import critic_diagnostics
from function_approx.learners.cql import (
    CQL,
    CQLIM,
    CQLConfig,
    CQLIMConfig,
    penalty_actions,
    sampled_logsumexp,
)
from function_approx.networks import GaussianHead, Task

torch.set_num_threads(1)

# ------------------------------------------------------------------ the estimator (part 4)

LOW, HIGH = -2.0, 1.0  # an asymmetric box: the uniform's volume and the tanh's centre both matter
STATES = 64


def _estimator_problem():
    r"""64 states, :math:`Q(s, a) = c_s\sin(3a + \phi_s) + b_s a` on [-2, 1], and a fixed
    tanh-Gaussian actor (its outputs at s and s'); the exact :math:`\log\int e^{Q(s,a)}da` by the
    trapezoid rule on 10^5 + 1 points."""
    rng = np.random.default_rng(0)
    c = rng.uniform(0.5, 2.0, STATES)
    phi = rng.uniform(0.0, 2.0 * np.pi, STATES)
    b = rng.uniform(-1.0, 1.0, STATES)

    def q(a):
        return c * np.sin(3.0 * a + phi) + b * a

    def actor():
        return torch.tensor(
            np.stack([rng.uniform(-1, 1, STATES), rng.uniform(-1, 0.5, STATES)], -1)
        )

    out, next_out = actor(), actor()
    grid = np.linspace(LOW, HIGH, 10**5 + 1)
    exact = np.log(np.trapezoid(np.exp(q(grid[:, None])), grid, axis=0))
    task = Task(
        num_actions=None, gamma=0.9, obs_dim=1, action_dim=1, action_low=(LOW,), action_high=(HIGH,)
    )
    return q, (c, phi, b), out, next_out, exact, GaussianHead(task, tanh=True)


def test_the_grid_integral_is_exact():
    """The reference itself, by a second route: adaptive quadrature agrees with the trapezoid rule
    (measured: 5.8e-10 at most)."""
    _, (c, phi, b), _, _, exact, _ = _estimator_problem()
    for s in range(0, STATES, 8):
        value, _ = integrate.quad(
            lambda a, s=s: math.exp(c[s] * math.sin(3.0 * a + phi[s]) + b[s] * a),
            LOW,
            HIGH,
            epsabs=1e-13,
            epsrel=1e-13,
        )
        assert abs(math.log(value) - exact[s]) < 1e-8


def test_sampled_logsumexp_converges_to_the_integral():
    r"""The CQL(H) estimate (N uniform, N from π(·|s), N from π(·|s'), importance weights) against
    the exact :math:`\log\int e^Q`: the mean absolute error over 64 states and 4 seeds falls as N
    grows. Measured: N = 10, 100, 1000, 10^4 -> 0.208, 0.094, 0.044, 0.022 (seeds 4-7: 0.216,
    0.088, 0.047, 0.022), about N^(-1/3), slower than N^(-1/2): the policy draws' weights
    :math:`e^Q/\pi` have infinite variance (module docstring of function_approx.learners.cql); the
    uniform third alone is at 6.7e-4 with N = 10^6, the policy thirds at 5e-3 to 8e-3."""
    q, _, out, next_out, exact, head = _estimator_problem()
    errors = []
    for n in (10, 100, 1000, 10**4):
        per_seed = []
        for seed in range(4):
            actions, log_density = penalty_actions(
                head, out, next_out, n, torch.Generator().manual_seed(seed)
            )
            assert actions.shape == (3 * n, STATES, 1)
            assert bool(((actions >= LOW) & (actions <= HIGH)).all())
            estimate = sampled_logsumexp(torch.tensor(q(actions[..., 0].numpy())), log_density)
            per_seed.append(np.abs(estimate.numpy() - exact))
        errors.append(float(np.mean(per_seed)))
    assert all(later < earlier / 1.5 for earlier, later in itertools.pairwise(errors)), errors
    assert errors[-1] < 0.03, errors  # measured 0.022


def test_penalty_actions_densities_are_the_proposals():
    """The log-densities returned are the proposals': -log(vol) for the uniform third, the
    actor's log π at s and at s' for the others (the head's log_prob, a second route)."""
    _, _, out, next_out, _, head = _estimator_problem()
    n = 5
    actions, log_density = penalty_actions(head, out, next_out, n, torch.Generator().manual_seed(0))
    assert torch.allclose(log_density[:n], torch.full((n, STATES), -math.log(HIGH - LOW)).double())
    for third, network_out in ((1, out), (2, next_out)):
        rows = slice(third * n, (third + 1) * n)
        expected = head.log_prob(network_out.expand(n, -1, -1), actions[rows])
        assert torch.allclose(log_density[rows], expected, atol=1e-9)


# ------------------------------------------------------------------ the learner (part 1)

OBS_DIM = 3
ACTION_DIM = 2


def _task(action_dim=ACTION_DIM):
    return Task(
        num_actions=None,
        gamma=0.9,
        obs_dim=OBS_DIM,
        action_dim=action_dim,
        action_low=(-1.0,) * action_dim,
        action_high=(1.0,) * action_dim,
    )


def _table(n=64, action_dim=ACTION_DIM, seed=0, action=None, reward=None, discount=0.9):
    """A tiny random continuous dataset (vector observations, actions in [-1, 1]^d)."""
    rng = np.random.default_rng(seed)
    obs = rng.normal(size=(n, OBS_DIM))
    actions = rng.uniform(-1, 1, (n, action_dim)) if action is None else np.full((n, 1), action)
    return TransitionTable(
        obs=obs,
        action=actions,
        reward=rng.normal(size=n) if reward is None else np.full(n, reward),
        next_obs=rng.normal(size=(n, OBS_DIM)),
        discount=np.full(n, discount),
        init_obs=obs[:1],
        init_weight=np.ones(1),
        tabular=False,
    )


def _learner(seed=0, task=None, **kw):
    torch.manual_seed(seed)
    config = CQLConfig(**{"features": "mlp:16,16", "batch_size": 16, "polyak": 0.005, **kw})
    return CQL(config, task or _task())


def _steps(learner, source, n):
    losses = []
    for step in range(n):
        losses.append(learner.update(source.next(), step))
        learner.end_step()
    return losses


def test_a_few_steps_run_with_finite_losses():
    learner = _learner(num_samples=4)
    source = make_source(_table(), 16, 0, learner.dtype, learner.device)
    losses = _steps(learner, source, 5)
    assert set(losses[-1]) == {"policy_loss", "q_loss"}
    assert all(math.isfinite(float(v)) for row in losses for v in row.values())
    q = learner.q_values(source.next().obs, source.next().action)
    assert q.shape == (16,) and bool(torch.isfinite(q).all())
    action = learner.act(source.next().obs)
    assert action.shape == (16, ACTION_DIM) and bool((action.abs() <= 1).all())


def test_the_penalty_pushes_q_down_off_the_data():
    r"""Data at one action a* = 0.5 per state, reward 0, discount 0 (so y = r = 0): the
    penalty lowers Q at the other actions of the box relative to Q(s, a*); without it (alpha = 0)
    nothing does. The gap Q(s, a*) - mean over a 41-point action grid of Q(s, a), averaged over the
    states, after 100 full-batch steps: measured 25.2 with alpha = 1, -0.013 with alpha = 0."""
    task = _task(action_dim=1)
    table = _table(action=0.5, reward=0.0, discount=0.0)
    gaps = {}
    for alpha in (0.0, 1.0):
        learner = _learner(
            task=task,
            features="mlp:32,32",
            batch_size=None,
            alpha=alpha,
            lr=1e-2,
            lr_schedule="constant",
            steps=100,
        )
        source = make_source(table, None, 0, learner.dtype, learner.device)
        _steps(learner, source, 100)
        batch = source.next()
        with torch.no_grad():
            grid = torch.linspace(-1, 1, 41)[:, None, None].expand(-1, len(batch), 1)
            off = learner.q_values(batch.obs.expand(41, -1, -1), grid).mean(dim=0)
            gaps[alpha] = float((learner.q_values(batch.obs, batch.action) - off).mean())
    assert gaps[1.0] > 10.0, gaps
    assert abs(gaps[0.0]) < 0.1, gaps


def test_both_critics_score_every_action_in_one_pass():
    """The critic loss calls each critic network once, on all 3N + 1 actions per state stacked
    (the data's and the 3N sampled), and the pair once (TwinCritic)."""
    learner = _learner(num_samples=3)
    batch = make_source(_table(), 16, 0, learner.dtype, learner.device).next()
    calls = []
    hooks = [
        module.register_forward_pre_hook(lambda m, args, name=name: calls.append((name, args)))
        for name, module in (("twin", learner.q), *enumerate(learner.q.critics))
    ]
    learner.critic_loss(batch)
    for hook in hooks:
        hook.remove()
    assert [name for name, _ in calls] == ["twin", 0, 1]
    obs, action = calls[0][1]
    assert obs.shape == (3 * 3 + 1, 16, OBS_DIM) and action.shape == (10, 16, ACTION_DIM)
    assert torch.equal(action[0], batch.action)


def test_critic_loss_without_a_generator_is_a_function_of_the_parameters():
    """The diagnostics' Hessian needs the same loss at every call: critic_loss(batch) redraws
    the same actions, and leaves the training draws alone (so do the diagnostics)."""
    learner = _learner()
    batch = make_source(_table(), 16, 0, learner.dtype, learner.device).next()
    state = learner._draws.get_state()
    assert torch.equal(learner.critic_loss(batch), learner.critic_loss(batch))
    assert torch.equal(state, learner._draws.get_state())
    spectrum = critic_diagnostics(learner, batch, steps=10)
    assert math.isfinite(spectrum["lambda_max"]) and spectrum["lambda_max"] > 0
    assert torch.equal(state, learner._draws.get_state())
    # the effective rank of the first critic's last-layer features of the data's (s, a):
    # between 1 and the width (16) and the batch (16)
    first = learner.q.critics[0].net
    with torch.no_grad():
        width = first.features(batch.obs, batch.action).shape[1]
    assert 1 <= spectrum["srank"] <= min(width, len(batch))


def test_resume_is_bit_identical():
    """Training state saved after 3 steps and loaded into a fresh learner (other init) ends 4
    steps later bit-identical to the uninterrupted one: networks, targets, both optimizers and the
    actions' generator (without the generator the draws, hence the weights, differ)."""
    table = _table()
    whole = _learner(seed=0)
    source = make_source(table, 16, 0, whole.dtype, whole.device)
    _steps(whole, source, 3)
    buffer = io.BytesIO()
    torch.save({"learner": whole.training_state(), "source": source.state_dict()}, buffer)
    _steps(whole, source, 4)

    buffer.seek(0)
    saved = torch.load(buffer, weights_only=False)
    resumed = _learner(seed=123)
    again = make_source(table, 16, 99, resumed.dtype, resumed.device)
    resumed.load_training_state(saved["learner"])
    again.load_state_dict(saved["source"])
    _steps(resumed, again, 4)

    a, b = whole.training_state(), resumed.training_state()
    for name, tensor in a["modules"].items():
        assert torch.equal(tensor, b["modules"][name]), name
    for group in ("q", "pi"):
        moments = a["optimizers"][group]["state"][0]["exp_avg"]
        assert torch.equal(moments, b["optimizers"][group]["state"][0]["exp_avg"]), group
    assert torch.equal(a["draws"], b["draws"])


def test_refusals_are_one_line():
    with pytest.raises(
        InvalidInputError, match="cql on a box of actions needs --actor tanh-gaussian"
    ):
        _learner(actor="gaussian")
    with pytest.raises(InvalidInputError, match="cql-im needs a finite action set"):
        CQLIM(CQLIMConfig(features="mlp:16,16"), _task())
    for field, value in (("num_samples", 0), ("ent", -1.0), ("actor_lr", 0.0)):
        with pytest.raises(InvalidInputError, match=field):
            CQLConfig(**{field: value})


def test_the_actor_default_reaches_the_command_line():
    """CQLConfig overrides the shared actor field's default; the CLI's field-generated options
    show both defaults, and an unset --actor leaves each learner its own."""
    import function_approx as fa
    from exactrl.cli_train import learner_fields

    field = learner_fields(fa)["actor"]
    assert field.defaults["cql"] == "tanh-gaussian" and field.defaults["iql"] == "gaussian"
    assert fa.make_config("cql").actor == "tanh-gaussian"
    assert fa.make_config("iql").actor == "gaussian"


@pytest.mark.parametrize("backup_entropy", [False, True])
def test_the_box_losses_against_a_hand_computed_target(backup_entropy):
    """At alpha = 0 the critic loss is the twin regression on y = r + d (min_i Qbar_i(s', a') -
    [ent log pi(a'|s')]), a' ~ pi(s'), and the actor loss sum w (ent log pi(a~|s) - min_i
    Q_i(s, a~)): both recomputed here from the networks (the same seeded draws), with one
    terminated row (d = 0: no bootstrap) and unequal weights. A max instead of the min, the
    entropy term's sign or presence, or gamma in place of d fails it."""
    torch.manual_seed(0)
    cfg = CQLConfig(features="mlp:8", alpha=0.0, ent=0.3, backup_entropy=backup_entropy)
    learner = CQL(cfg, _task())
    with torch.no_grad():  # the target copy apart from the critics: reading one for the other fails
        for p in learner.q_target.parameters():
            p.add_(0.1 * torch.randn_like(p))
    source = make_source(_table(n=6), None, 0, torch.float32, torch.device("cpu"))
    batch = source.next()
    batch.discount = torch.tensor([0.9, 0.9, 0.0, 0.9, 0.9, 0.9])
    batch.weight = torch.tensor([0.1, 0.3, 0.2, 0.1, 0.2, 0.1])
    got = learner.critic_loss(batch, torch.Generator().manual_seed(7))
    with torch.no_grad():
        next_out = learner.pi(batch.next_obs)
        a2, log_pi2 = learner.head.rsample(next_out, torch.Generator().manual_seed(7))
        first, second = learner.q_target.critics
        bootstrap = torch.minimum(first(batch.next_obs, a2), second(batch.next_obs, a2))
        if backup_entropy:
            bootstrap = bootstrap - 0.3 * log_pi2
        y = batch.reward + batch.discount * bootstrap
        q1, q2 = (c(batch.obs, batch.action) for c in learner.q.critics)
        want = (batch.weight * 0.5 * ((q1 - y) ** 2 + (q2 - y) ** 2)).sum()
    torch.testing.assert_close(got.detach(), want, rtol=1e-5, atol=1e-6)

    got = learner.actor_loss(batch, torch.Generator().manual_seed(3))
    with torch.no_grad():
        a1, log_pi1 = learner.head.rsample(learner.pi(batch.obs), torch.Generator().manual_seed(3))
        q_min = torch.minimum(*(c(batch.obs, a1) for c in learner.q.critics))
        want = (batch.weight * (0.3 * log_pi1 - q_min)).sum()
    torch.testing.assert_close(got.detach(), want, rtol=1e-5, atol=1e-6)
