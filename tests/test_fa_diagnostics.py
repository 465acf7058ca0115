"""function_approx.diagnostics: Lanczos κ of a critic's Hessian and the features' effective rank.

Oracles: ``torch.linalg.eigvalsh`` of the explicit Hessian (``torch.autograd.functional.hessian``)
on small random problems; on the tabular CQL(H) objective the closed-form per-state Hessian and
condition number of :mod:`exactrl.cql`; matrices built with known singular values for srank.
"""

from __future__ import annotations

import math

import numpy as np
import pytest
import torch

from exactrl import cql
from exactrl.errors import InvalidInputError
from function_approx.data import Minibatches, TransitionTable
from function_approx.diagnostics import (
    critic_diagnostics,
    diagnostics_evaluator,
    effective_rank,
    hessian_spectrum,
    lanczos,
)
from function_approx.learners.iql import IQL, IQLConfig
from function_approx.networks import Task, build_action_net
from function_approx.trainer import Trainer

torch.set_num_threads(1)

#: Full Lanczos (steps = dim) in float64 recovers the extremes to roundoff: measured relative
#: errors <= 2e-14 on these problems; 1e-10 leaves room for BLAS order and stays far below any
#: wrong answer (a dropped Hessian term changes κ by O(1)).
EXACT_RTOL = 1e-10


def _explicit_hessian(loss_of_flat, dim: int) -> torch.Tensor:
    x = torch.zeros(dim, dtype=torch.float64)
    return torch.autograd.functional.hessian(loss_of_flat, x)


def test_quadratic_kappa_matches_eigvalsh():
    """Property: on 0.5 xᵀAx + bᵀx the Lanczos κ is κ(A) (oracle: eigvalsh of the Hessian that
    autograd forms explicitly)."""
    g = torch.Generator().manual_seed(0)
    n = 12
    Q, _ = torch.linalg.qr(torch.randn(n, n, generator=g, dtype=torch.float64))
    A = Q @ torch.diag(torch.logspace(-2, 1, n, dtype=torch.float64)) @ Q.T
    b = torch.randn(n, generator=g, dtype=torch.float64)

    def f(x):
        return 0.5 * x @ A @ x + b @ x

    w = torch.linalg.eigvalsh(_explicit_hessian(f, n))
    x = torch.randn(n, generator=g, dtype=torch.float64).requires_grad_()
    s = hessian_spectrum(lambda: f(x), [x], steps=n)
    assert s.converged and s.dim == n
    assert abs(s.lambda_max / float(w[-1]) - 1) < EXACT_RTOL
    assert abs(s.lambda_min / float(w[0]) - 1) < EXACT_RTOL
    assert abs(s.kappa / float(w[-1] / w[0]) - 1) < EXACT_RTOL
    assert abs(s.kappa - 1e3) < 1e-6 * 1e3  # the spectrum was built as logspace(-2, 1)


def test_logistic_kappa_over_two_parameter_tensors():
    """Property: ridge logistic regression with the parameters split in two tensors (w, b); the
    Lanczos extremes equal eigvalsh of the explicit Hessian of the concatenated vector."""
    g = torch.Generator().manual_seed(1)
    X = torch.randn(40, 6, generator=g, dtype=torch.float64)
    y = torch.randint(0, 2, (40,), generator=g).double() * 2 - 1
    theta0 = torch.randn(7, generator=g, dtype=torch.float64)

    def loss(w, b):
        return torch.nn.functional.softplus(-y * (X @ w + b)).mean() + 1e-3 * w.square().sum()

    H = torch.autograd.functional.hessian(lambda t: loss(t[:6], t[6]), theta0)
    ev = torch.linalg.eigvalsh(H)
    w = theta0[:6].clone().requires_grad_()
    b = theta0[6].clone().requires_grad_()
    s = hessian_spectrum(lambda: loss(w, b), [w, b], steps=7)
    assert abs(s.lambda_max / float(ev[-1]) - 1) < EXACT_RTOL
    assert abs(s.lambda_min / float(ev[0]) - 1) < EXACT_RTOL
    assert w.grad is None and b.grad is None


def test_partial_lanczos_ritz_values_are_certified():
    """Property (interlacing and the residual bound): after k < n steps the extreme Ritz values
    lie inside [λmin, λmax] and an eigenvalue lies within each one's residual."""
    rng = np.random.default_rng(2)
    n = 60
    Q, _ = np.linalg.qr(rng.standard_normal((n, n)))
    eig = np.sort(rng.uniform(0.1, 10.0, n))
    A = (Q * eig) @ Q.T
    r = lanczos(lambda v: A @ v, n, steps=8, rtol=1e-14)
    assert r.steps == 8 and not r.converged
    assert eig[0] - 1e-12 <= r.ritz[0] and r.ritz[-1] <= eig[-1] + 1e-12
    for theta, res in zip(r.ritz, r.residual, strict=True):
        assert np.min(np.abs(eig - theta)) <= res * (1 + 1e-8) + 1e-12


def _cql_state_loss(q, y, pi, alpha):
    """f_s(q) = α(lse(q) − π_b·q) + ½ Σ_a π_b(a)(q_a − y_a)², DESIGN.md "CQL", in torch."""
    return alpha * (torch.logsumexp(q, -1) - pi @ q) + 0.5 * (pi * (q - y).square()).sum()


@pytest.mark.parametrize("alpha", [0.5, 5.0])
def test_cql_per_state_kappa_matches_exactrl(alpha):
    """Property: the per-state CQL(H) κ by HVP + Lanczos on one-hot parameters (one row of the
    table) equals exactrl.cql.cql_hessian_condition (closed-form Hessian, eigvalsh)."""
    rng = np.random.default_rng(3)
    S, A = 6, 4
    q = rng.normal(scale=3.0, size=(S, A))
    y = rng.normal(scale=3.0, size=(S, A))
    pi = rng.dirichlet(np.full(A, 0.7), size=S)
    exact = cql.cql_hessian_condition(q, pi, alpha)
    blocks = np.linalg.eigvalsh(cql.cql_state_hessian(q, pi, alpha))
    for s in range(S):
        qs = torch.tensor(q[s], requires_grad=True)
        ys, ps = torch.tensor(y[s]), torch.tensor(pi[s])
        spec = hessian_spectrum(
            lambda qs=qs, ys=ys, ps=ps: _cql_state_loss(qs, ys, ps, alpha), [qs]
        )
        assert abs(spec.kappa / exact[s] - 1) < EXACT_RTOL, (s, spec.kappa, exact[s])
        assert abs(spec.lambda_min / blocks[s, 0] - 1) < EXACT_RTOL
        assert abs(spec.lambda_max / blocks[s, -1] - 1) < EXACT_RTOL


class _TabularCQLCritic:
    """A minimal learner exposing what critic_diagnostics needs: a one-hot Q table and the
    CQL(H) sample loss sum_n w_n [α(lse Q(s_n,·) − Q(s_n,a_n)) + ½(Q(s_n,a_n) − y_n)²]."""

    def __init__(self, S, A, q0, alpha):
        self.critic = build_action_net("onehot", Task(num_actions=A, gamma=0.9, num_states=S))
        self.critic.double()
        with torch.no_grad():
            self.critic.net.weight.copy_(torch.as_tensor(q0))
        self.alpha = alpha

    def critic_loss(self, batch):
        q = self.critic(batch.obs)
        taken = q.gather(1, batch.action[:, None]).squeeze(1)
        penalty = torch.logsumexp(q, -1) - taken
        return (batch.weight * (self.alpha * penalty + 0.5 * (taken - batch.reward).square())).sum()


def test_tabular_cql_table_kappa_is_that_of_the_exact_blocks():
    """Property: on the whole one-hot table the dataset CQL(H) Hessian is block diagonal,
    d(s)·[α(diag σ − σσᵀ) + diag π̂_b] (exactrl.cql.cql_state_hessian at the empirical π̂_b), so
    its κ is max_s d(s)λmax_s / min_s d(s)λmin_s; critic_diagnostics (Lanczos over all S·A
    parameters of the critic network) must find it."""
    rng = np.random.default_rng(4)
    S, A, N, alpha = 5, 3, 400, 2.0
    obs = rng.integers(S, size=N)
    act = np.concatenate([np.tile(np.arange(A), S), rng.integers(A, size=N - S * A)])
    obs[: S * A] = np.repeat(np.arange(S), A)  # every (s, a) seen: π̂_b has full support
    q0 = rng.normal(scale=2.0, size=(S, A))
    weight = np.full(N, 1.0 / N)

    class _Batch:
        pass

    batch = _Batch()
    batch.obs = torch.as_tensor(obs)
    batch.action = torch.as_tensor(act)
    batch.reward = torch.as_tensor(rng.normal(size=N))  # the Bellman target y_n, held fixed
    batch.weight = torch.as_tensor(weight)
    learner = _TabularCQLCritic(S, A, q0, alpha)
    out = critic_diagnostics(learner, batch, steps=S * A)

    counts = np.zeros((S, A))
    np.add.at(counts, (obs, act), weight)
    d = counts.sum(1)
    ev = np.linalg.eigvalsh(cql.cql_state_hessian(q0, counts / d[:, None], alpha)) * d[:, None]
    assert abs(out["lambda_max"] / ev.max() - 1) < EXACT_RTOL
    assert abs(out["lambda_min"] / ev.min() - 1) < EXACT_RTOL
    assert abs(out["kappa"] / (ev.max() / ev.min()) - 1) < EXACT_RTOL
    assert "srank" not in out  # a table has no feature layer
    assert learner.critic.net.weight.grad is None


def test_unvisited_state_gives_infinite_kappa():
    """A state the batch never shows has a zero Hessian block: λmin = 0, κ = inf (not nan, which
    the trainer would read as divergence)."""
    learner = _TabularCQLCritic(3, 2, np.zeros((3, 2)), 1.0)

    class _Batch:
        obs = torch.tensor([0, 0, 1, 1])
        action = torch.tensor([0, 1, 0, 1])
        reward = torch.zeros(4, dtype=torch.float64)
        weight = torch.full((4,), 0.25, dtype=torch.float64)

    out = critic_diagnostics(learner, _Batch(), steps=6)
    assert out["kappa"] == math.inf
    assert abs(out["lambda_min"]) < 1e-12


def test_mlp_hessian_matches_explicit():
    """Property: through a real ReLU MLP critic (function_approx.networks) the Lanczos extremes
    equal eigvalsh of the explicit Hessian over the flattened parameters."""
    torch.manual_seed(5)
    task = Task(num_actions=2, gamma=0.9, obs_dim=3)
    net = build_action_net("mlp:4,4", task).double()
    x = torch.randn(16, 3, dtype=torch.float64)
    target = torch.randn(16, 2, dtype=torch.float64)
    params = dict(net.named_parameters())
    names = list(params)
    sizes = [params[k].numel() for k in names]

    def loss_of_flat(flat):
        pieces = dict(zip(names, flat.split(sizes), strict=True))
        shaped = {k: pieces[k].reshape(params[k].shape) for k in names}
        out = torch.func.functional_call(net, shaped, (x,))
        return 0.5 * (out - target).square().mean()

    flat0 = torch.cat([p.detach().reshape(-1) for p in params.values()])
    ev = torch.linalg.eigvalsh(torch.autograd.functional.hessian(loss_of_flat, flat0))
    s = hessian_spectrum(lambda: 0.5 * (net(x) - target).square().mean(), list(net.parameters()))
    assert s.dim == sum(sizes) and s.converged
    scale = float(ev.abs().max())
    assert abs(s.lambda_max - float(ev[-1])) < 1e-9 * scale
    assert abs(s.lambda_min - float(ev[0])) < 1e-9 * scale


def _orthonormal(rng, n, k):
    return np.linalg.qr(rng.standard_normal((n, k)))[0]


@pytest.mark.parametrize(
    ("delta", "expected"),
    # σ = 5, 3, 1, .5, .04, .001 (sum 9.541): shares .524, .839, .943, .9958, .99990, 1
    [(0.01, 4), (0.1, 3), (0.5, 1), (0.05, 4), (0.001, 5)],
)
def test_effective_rank_of_known_singular_values(delta, expected):
    """Oracle: Φ = U diag(σ) Vᵀ with the σ above; srank_δ counted by hand."""
    rng = np.random.default_rng(6)
    sigma = np.array([5.0, 3.0, 1.0, 0.5, 0.04, 0.001])
    phi = _orthonormal(rng, 50, 6) @ np.diag(sigma) @ _orthonormal(rng, 8, 6).T
    assert effective_rank(torch.as_tensor(phi), delta) == expected
    assert effective_rank(phi.T, delta) == expected  # srank of Φᵀ is the same


def test_effective_rank_of_rank_deficient_and_zero():
    rng = np.random.default_rng(7)
    phi = _orthonormal(rng, 30, 2) @ _orthonormal(rng, 10, 2).T  # σ = 1, 1, 0, ...
    assert effective_rank(phi) == 2
    assert effective_rank(np.zeros((4, 3))) == 0


def test_bad_inputs_are_one_line_errors():
    with pytest.raises(
        InvalidInputError, match=r"a finite \(batch, width\) matrix; got shape \(5,\)"
    ):
        effective_rank(np.ones(5))
    with pytest.raises(InvalidInputError, match=r"delta must be in \[0, 1\); got 1.5"):
        effective_rank(np.ones((2, 2)), 1.5)
    with pytest.raises(InvalidInputError, match="dim must be a positive integer; got 0"):
        lanczos(lambda v: v, 0)
    with pytest.raises(InvalidInputError, match="learner object has no 'critic'; it needs"):
        critic_diagnostics(object(), None)
    x = torch.zeros(2)
    with pytest.raises(InvalidInputError, match=r"params\[0\] does not require grad"):
        hessian_spectrum(lambda: x.sum(), [x])


class _IQLWithCritic(IQL):
    """IQL exposing its Q regression as the critic objective (what critic_diagnostics needs)."""

    @property
    def critic(self):
        return self.q

    def critic_loss(self, batch):
        with torch.no_grad():
            y = batch.reward + batch.discount * self.v(batch.next_obs)
        q = self.q(batch.obs).gather(1, batch.action[:, None]).squeeze(1)
        return (batch.weight * 0.5 * (y - q).square()).sum()


def _vector_table(rng, N=300, obs_dim=5, A=3):
    obs = rng.standard_normal((N + 1, obs_dim)).astype(np.float32)
    return TransitionTable(
        obs=obs[:-1],
        action=rng.integers(A, size=N),
        reward=rng.standard_normal(N),
        next_obs=obs[1:],
        discount=np.full(N, 0.9),
        init_obs=obs[:1],
        init_weight=np.ones(1),
        tabular=False,
    )


def test_trainer_logs_diagnostics_and_they_leave_the_run_unchanged():
    """Hook-up: diagnostics_evaluator logs kappa/srank per evaluation on an MLP critic, and the
    run's parameters are bit-identical to a run without it (no RNG drawn, no .grad written)."""
    rng = np.random.default_rng(8)
    table = _vector_table(rng)
    task = Task(num_actions=3, gamma=0.9, obs_dim=5)

    def run(with_diagnostics):
        torch.manual_seed(0)
        config = IQLConfig(
            steps=20, batch_size=32, lr=1e-3, features="mlp:16,16", log_every=10, eval_every=10
        )
        learner = _IQLWithCritic(config, task)
        source = Minibatches(table, 32, 0, torch.float32, torch.device("cpu"))
        probe = Minibatches(table, 64, 123, torch.float32, torch.device("cpu")).next()
        evaluate = diagnostics_evaluator(probe, steps=30) if with_diagnostics else None
        trainer = Trainer(learner, source, evaluate=evaluate)
        trainer.fit()
        return trainer, learner

    trainer, learner = run(True)
    _, plain_learner = run(False)
    assert [r["step"] for r in trainer.rows] == [10, 20]
    for row in trainer.rows:
        assert 1 <= row["srank"] <= 16 and row["lanczos_steps"] >= 1
        assert row["lambda_max"] > 0 and row["lambda_max"] >= row["lambda_min"]
    for a, b in zip(
        learner.state_dict().values(), plain_learner.state_dict().values(), strict=True
    ):
        assert torch.equal(a, b)
