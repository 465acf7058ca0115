"""function_approx.exact: the exact answer of each learner's objective, by two routes.

Route 1 is exactrl's solver (through :func:`function_approx.exact.exact_target`); route 2 is the
learner's *expected loss* written here in plain numpy on the aggregated (s, a, s', r, done) data,
exactly as FA_SPEC.md states it (weights count/N, discount gamma*(1-done), targets held). At the
exact answer the loss's gradient must vanish on the supported entries (for IQL/EIQL/CQL the
fixed-point form: gradient with the target copy held at the answer), and a perturbation must make
it non-zero. Gradients are divided by the data mass of the entry they belong to (the pair's
weight for a Q entry, the state's for a V entry), so that a pair seen once is checked as strictly
as one seen a thousand times: the normalized gradient is a residual in value units.

numpy only: importing this module must not import torch.
"""

from __future__ import annotations

import sys

import numpy as np
import pytest
from scipy.special import logsumexp

from exactrl import TabularMDP, dp, envs
from exactrl.cql import cql
from exactrl.datasets import Dataset, dataset_from_spec, empirical_mdp
from exactrl.errors import InvalidInputError
from exactrl.features import gridmaze_coarse
from exactrl.sampling import Transitions, sample_transitions
from function_approx.exact import ALGORITHMS, empirical_backup, exact_target

ENVS = ("nchain:gamma=0.9", "lineworld:gamma=0.9", "gridmaze:map=umaze,gamma=0.9")
#: Small datasets; the U-maze one is the IQL recipe (one optimal trajectory reaches the goal, so
#: it holds done transitions) with 10 random walks.
SPECS = {
    "nchain:gamma=0.9": "uniform,episodes=10,horizon=30,seed=0",
    "lineworld:gamma=0.9": "uniform,episodes=30,horizon=30,seed=0",
    "gridmaze:map=umaze,gamma=0.9": "umaze-iql,random_episodes=10,seed=0",
}
#: The normalized gradients at the exact answers measured at most 1.1e-11 (EIQL's V and CQL,
#: whose solvers certify 1e-10; the others 2e-13): 1e-8 leaves room for platform roundoff.
STATIONARY = 1e-8
#: A perturbation of 1e-2 on every supported entry moves the normalized gradients by at least
#: 2.4e-3 (measured); 1e-4 says "clearly non-zero".
MOVED = 1e-4
GAMMA = 0.9


def test_no_torch() -> None:
    """exact.py is numpy + exactrl: it is testable where torch is missing."""
    assert "function_approx.exact" in sys.modules
    if "torch" in sys.modules:  # another test module may have imported it; check the source
        import function_approx.exact as module

        source = open(module.__file__, encoding="utf-8").read()
        assert "import torch" not in source and "from torch" not in source
    else:
        assert "torch" not in sys.modules


# --------------------------------------------------------------------------------------------
# the data, aggregated as the learners' expected-loss mode holds them
# --------------------------------------------------------------------------------------------


class Aggregated:
    """The distinct (s, a, s', r, done) of the data with weights count/N."""

    def __init__(self, data, S: int, A: int, gamma: float, *, ignore_done=False, weights=None):
        keys = np.column_stack([data.s, data.a, data.s_next, data.r, data.done.astype(float)])
        unique, inverse = np.unique(keys, axis=0, return_inverse=True)
        counts = np.bincount(inverse.ravel(), weights=weights, minlength=len(unique))
        self.S, self.A = S, A
        self.s = unique[:, 0].astype(int)
        self.a = unique[:, 1].astype(int)
        self.s_next = unique[:, 2].astype(int)
        self.r = unique[:, 3]
        self.done = unique[:, 4] > 0.5
        self.w = counts / counts.sum()
        self.d = np.full(self.w.shape, gamma) if ignore_done else gamma * (1.0 - self.done)
        self.pair = self.s * A + self.a
        self.pair_mass = np.bincount(self.pair, weights=self.w, minlength=S * A).reshape(S, A)
        self.state_mass = self.pair_mass.sum(axis=1)
        self.seen = self.pair_mass > 0
        self.left = self.state_mass > 0

    def per_pair(self, values) -> np.ndarray:
        return np.bincount(self.pair, weights=values, minlength=self.S * self.A).reshape(
            self.S, self.A
        )

    def per_state(self, values) -> np.ndarray:
        return np.bincount(self.s, weights=values, minlength=self.S)

    def normalized_Q(self, grad: np.ndarray) -> float:
        """max |grad Q(s, a)| / w(s, a) over the seen pairs."""
        return float(np.max(np.abs(grad[self.seen]) / self.pair_mass[self.seen]))

    def normalized_V(self, grad: np.ndarray) -> float:
        """max |grad V(s)| / d(s) over the states left."""
        return float(np.max(np.abs(grad[self.left]) / self.state_mass[self.left]))


def l2_weight(u: np.ndarray, tau: float) -> np.ndarray:
    """|tau - 1{u < 0}|: L2^tau(u) = weight * u^2."""
    return np.where(u < 0, 1.0 - tau, tau)


def softmax_rows(Z: np.ndarray) -> np.ndarray:
    return np.exp(Z - logsumexp(Z, axis=1, keepdims=True))


# --------------------------------------------------------------------------------------------
# the learners' expected losses (FA_SPEC.md, "The objectives, sample form"), their gradients
# --------------------------------------------------------------------------------------------


def iql_gradients(agg: Aggregated, Q, V, Q_bar, tau):
    """Value loss sum w L2^tau(Qbar(s,a) - V(s)); Q loss sum w (r + d V(s') - Q(s,a))^2 / 2
    with V(s') held. Returns (grad V, grad Q)."""
    u = Q_bar[agg.s, agg.a] - V[agg.s]
    grad_V = agg.per_state(-2.0 * agg.w * l2_weight(u, tau) * u)
    y = agg.r + agg.d * V[agg.s_next]
    grad_Q = agg.per_pair(-agg.w * (y - Q[agg.s, agg.a]))
    return grad_V, grad_Q


def eiql_gradients(agg: Aggregated, Q, V, Q_bar, p, tau, tau_out):
    """Value loss sum w [(1-p) L2^tau(Qbar(s,a) - V) + p L2^tau_out(max_a' Qbar(s,a') - V)]."""
    u_in = Q_bar[agg.s, agg.a] - V[agg.s]
    u_out = Q_bar.max(axis=1)[agg.s] - V[agg.s]
    g = (1.0 - p) * l2_weight(u_in, tau) * u_in + p * l2_weight(u_out, tau_out) * u_out
    grad_V = agg.per_state(-2.0 * agg.w * g)
    y = agg.r + agg.d * V[agg.s_next]
    grad_Q = agg.per_pair(-agg.w * (y - Q[agg.s, agg.a]))
    return grad_V, grad_Q


def cql_gradient(agg: Aggregated, Q, Q_bar, alpha, bonus=None):
    """sum w [alpha (lse Q(s,.) - Q(s,a)) + (Q(s,a) - y)^2 / 2], y = r (+ bonus(s,a)) +
    d max_a' Qbar(s', a'); -inf entries of Q carry softmax weight 0."""
    reward = agg.r if bonus is None else agg.r + bonus[agg.s, agg.a]
    y = reward + agg.d * Q_bar.max(axis=1)[agg.s_next]
    sigma = softmax_rows(Q)
    grad = alpha * agg.state_mass[:, None] * sigma
    grad += agg.per_pair(agg.w * (-alpha + Q[agg.s, agg.a] - y))
    return grad


def nll_gradient(agg: Aggregated, logits, weights):
    """-sum_n weights_n log softmax(logits(s_n))_{a_n}, gradient in the logits."""
    pi = softmax_rows(logits)
    mass = np.bincount(agg.s, weights=weights, minlength=agg.S)
    return mass[:, None] * pi - agg.per_pair(weights)


def qreps_loss(agg: Aggregated, Q, nu0, eta, alpha, log_pi0):
    """The ELBE G(Q) and dG/dQ (S, A): V(s) = (1/alpha) log sum pi0 exp(alpha Q),
    Delta = r + d V(s') - Q(s,a), G = (1/eta) log sum w exp(eta Delta) + (1-gamma) <nu0, V>."""
    Z = log_pi0 + alpha * Q
    V = logsumexp(Z, axis=1) / alpha
    pi = softmax_rows(Z)
    delta = agg.r + agg.d * V[agg.s_next] - Q[agg.s, agg.a]
    x = eta * delta + np.log(agg.w)
    L = logsumexp(x)
    z = np.exp(x - L)
    G = L / eta + (1.0 - GAMMA) * float(nu0 @ V)
    arriving = np.bincount(agg.s_next, weights=z * agg.d, minlength=agg.S) + (1.0 - GAMMA) * nu0
    grad = arriving[:, None] * pi - agg.per_pair(z)
    return G, grad, z


def reps_loss(agg: Aggregated, V, nu0, eta):
    """The REPS dual g(V) and its gradient; delta = r + d V(s') - V(s); the NLL weights z."""
    delta = agg.r + agg.d * V[agg.s_next] - V[agg.s]
    x = eta * delta + np.log(agg.w)
    L = logsumexp(x)
    z = np.exp(x - L)
    g = L / eta + (1.0 - GAMMA) * float(nu0 @ V)
    grad = np.bincount(agg.s_next, weights=z * agg.d, minlength=agg.S)
    grad -= np.bincount(agg.s, weights=z, minlength=agg.S)
    grad += (1.0 - GAMMA) * nu0
    return g, grad, z


def central_difference(f, x: np.ndarray, h: float = 1e-6) -> np.ndarray:
    flat = x.ravel()
    grad = np.zeros(flat.size)
    for i in range(flat.size):
        e = np.zeros(flat.size)
        e[i] = h
        grad[i] = (f((flat + e).reshape(x.shape)) - f((flat - e).reshape(x.shape))) / (2 * h)
    return grad.reshape(x.shape)


# --------------------------------------------------------------------------------------------
# fixtures
# --------------------------------------------------------------------------------------------


@pytest.fixture(scope="module", params=ENVS)
def offline_case(request):
    mdp = envs.make(request.param)
    data = dataset_from_spec(mdp, SPECS[request.param])
    agg = Aggregated(data, mdp.num_states, mdp.num_actions, mdp.gamma)
    return mdp, data, agg


@pytest.fixture(scope="module", params=ENVS)
def transition_case(request):
    """i.i.d. transitions from p0 uniform over all pairs: 20 per pair on average, so every pair
    is sampled (tabular Q-REPS has a minimizer); the terminal's self-loops are in the data."""
    mdp = envs.make(request.param)
    S, A = mdp.num_states, mdp.num_actions
    batch = sample_transitions(mdp, np.full((S, A), 1.0 / (S * A)), 20 * S * A,
                               np.random.default_rng(1))  # fmt: skip
    return mdp, batch


def perturbed(Q: np.ndarray, support: np.ndarray, seed: int = 0) -> np.ndarray:
    noise = np.random.default_rng(seed).uniform(-1e-2, 1e-2, Q.shape)
    return np.where(support, Q + noise, Q)


# --------------------------------------------------------------------------------------------
# offline learners: stationarity of the expected loss at the exact answer
# --------------------------------------------------------------------------------------------


def test_iql_stationary(offline_case) -> None:
    mdp, data, agg = offline_case
    target = exact_target("iql", {"tau": 0.7}, mdp, data)
    Q, V = np.array(target.Q), np.array(target.V)
    assert np.array_equal(target.support, agg.seen)
    grad_V, grad_Q = iql_gradients(agg, Q, V, Q, 0.7)
    assert agg.normalized_V(grad_V) < STATIONARY
    assert agg.normalized_Q(grad_Q) < STATIONARY
    # Perturbed Q (held copy and learned table both): neither gradient vanishes.
    Qp = perturbed(Q, agg.seen)
    grad_V, grad_Q = iql_gradients(agg, Qp, V, Qp, 0.7)
    assert agg.normalized_V(grad_V) > MOVED and agg.normalized_Q(grad_Q) > MOVED
    # V perturbed on the states left: the value gradient moves.
    Vp = np.where(agg.left, V + 1e-2, V)
    assert agg.normalized_V(iql_gradients(agg, Q, Vp, Q, 0.7)[0]) > MOVED


def test_iql_target_must_be_held() -> None:
    """Differentiating the Q loss through V(s') moves V off the expectile on stochastic data:
    the held-target (IQL's) form is the one whose stationary point is exact."""
    mdp = envs.make("nchain:gamma=0.9")
    data = dataset_from_spec(mdp, SPECS["nchain:gamma=0.9"])
    agg = Aggregated(data, mdp.num_states, mdp.num_actions, mdp.gamma)
    target = exact_target("iql", {"tau": 0.7}, mdp, data)
    Q, V = np.array(target.Q), np.array(target.V)
    y = agg.r + agg.d * V[agg.s_next]
    through_V = np.bincount(agg.s_next, weights=agg.w * agg.d * (y - Q[agg.s, agg.a]),
                            minlength=agg.S)  # fmt: skip
    assert np.max(np.abs(through_V[agg.left]) / agg.state_mass[agg.left]) > MOVED


def test_eiql_stationary(offline_case) -> None:
    mdp, data, agg = offline_case
    params = {"p": 0.3, "tau": 0.7, "tau_out": 0.6}
    target = exact_target("eiql", params, mdp, data)
    # The learner's table: the exact answer on the seen pairs, its initial 0 elsewhere (an
    # entry no transition trains never moves); the out-of-sample max reads both.
    Q, V = np.where(agg.seen, target.Q, 0.0), np.array(target.V)
    grad_V, grad_Q = eiql_gradients(agg, Q, V, Q, 0.3, 0.7, 0.6)
    assert agg.normalized_V(grad_V) < STATIONARY
    assert agg.normalized_Q(grad_Q) < STATIONARY
    Qp = perturbed(Q, agg.seen)
    grad_V, grad_Q = eiql_gradients(agg, Qp, V, Qp, 0.3, 0.7, 0.6)
    assert agg.normalized_V(grad_V) > MOVED and agg.normalized_Q(grad_Q) > MOVED


def test_eiql_q_init_enters_the_max() -> None:
    """A positive q_init makes the out-of-sample max read the unseen entries: the target moves,
    and the learner's loss (max over all actions, unseen at q_init) is still stationary there."""
    mdp = envs.make("lineworld:gamma=0.9")
    data = dataset_from_spec(mdp, SPECS["lineworld:gamma=0.9"])
    agg = Aggregated(data, mdp.num_states, mdp.num_actions, mdp.gamma)
    params = {"p": 0.3, "tau": 0.7, "q_init": 2.0}
    target = exact_target("eiql", params, mdp, data)
    base = exact_target("eiql", {"p": 0.3, "tau": 0.7}, mdp, data)
    assert np.max(np.abs(target.V - base.V)) > 0.1
    Q, V = np.where(agg.seen, target.Q, 2.0), np.array(target.V)
    grad_V, grad_Q = eiql_gradients(agg, Q, V, Q, 0.3, 0.7, 0.7)
    assert agg.normalized_V(grad_V) < STATIONARY and agg.normalized_Q(grad_Q) < STATIONARY


@pytest.mark.parametrize("algorithm", ["cql", "cql-im"])
def test_cql_stationary(offline_case, algorithm) -> None:
    mdp, data, agg = offline_case
    params = {"alpha": 1.0} if algorithm == "cql" else {"alpha": 1.0, "temp": 0.5}
    target = exact_target(algorithm, params, mdp, data)
    Q = np.array(target.Q)
    assert np.all(np.isneginf(Q[agg.left[:, None] & ~agg.seen]))  # unseen: -inf, not compared
    assert target.unsupported_pairs == int((~agg.seen).sum())
    bonus = None
    if algorithm == "cql-im":  # the BC network's limit: the count-based pi_b
        with np.errstate(divide="ignore"):
            bonus = 0.5 * np.log(agg.pair_mass / np.maximum(agg.state_mass, 1e-300)[:, None])
    grad = cql_gradient(agg, Q, Q, 1.0, bonus)
    assert agg.normalized_Q(grad) < STATIONARY
    # An unseen entry at a visited state is pushed down only through softmax(-inf) = 0.
    assert np.all(grad[~agg.seen] == 0.0)
    Qp = perturbed(Q, agg.seen)
    assert agg.normalized_Q(cql_gradient(agg, Qp, Qp, 1.0, bonus)) > MOVED


def test_bc_stationary(offline_case) -> None:
    mdp, data, agg = offline_case
    target = exact_target("bc", {}, mdp, data)
    assert target.gauge == "per-state" and target.solution is None
    logits = np.array(target.Q)
    assert np.all(np.isneginf(logits[~agg.seen & agg.left[:, None]]))
    grad = nll_gradient(agg, logits, agg.w)
    assert agg.normalized_Q(grad) < STATIONARY
    # A per-state shift of the logits is the same policy: still stationary.
    shift = np.arange(agg.S, dtype=float)[:, None]
    assert agg.normalized_Q(nll_gradient(agg, logits + shift, agg.w)) < STATIONARY
    assert agg.normalized_Q(nll_gradient(agg, perturbed(logits, agg.seen), agg.w)) > MOVED


def test_done_transitions_out_of_the_terminal() -> None:
    """Transitions from an occupancy measure leave the terminal (its zero-reward self-loops,
    done = True). The learner's d = 0 there means those transitions bootstrap nothing, whereas the
    plain empirical MDP bootstraps gamma * max Q(terminal), which CQL's penalty makes non-zero.
    The target adds a state for the done transitions and is stationary for the learner's loss;
    the plain route is not (the bar this convention has to pass)."""
    mdp = envs.make("lineworld:gamma=0.9")
    S, A = mdp.num_states, mdp.num_actions
    batch = sample_transitions(mdp, np.full((S, A), 1.0 / (S * A)), 200,
                               np.random.default_rng(3))  # fmt: skip
    terminal = S - 1
    assert np.any(batch.s == terminal) and batch.done.any()
    agg = Aggregated(batch, S, A, mdp.gamma)
    assert agg.pair_mass[terminal, 0] != agg.pair_mass[terminal, 1]  # a non-uniform pi_b row
    target = exact_target("cql", {"alpha": 1.0}, mdp, batch)
    Q = np.array(target.Q)
    assert agg.normalized_Q(cql_gradient(agg, Q, Q, 1.0)) < STATIONARY
    assert target.model.num_states == S + 1
    emp = empirical_mdp(as_dataset(batch, S, A), gamma=mdp.gamma, nu0=mdp.nu0)  # the plain route
    plain = cql(emp.mdp, emp.pi_b, alpha=1.0).Q
    assert abs(plain[terminal].max()) > 1e-3
    assert agg.normalized_Q(cql_gradient(agg, plain, plain, 1.0)) > MOVED


def as_dataset(batch: Transitions, S: int, A: int) -> Dataset:
    return Dataset(s=batch.s, a=batch.a, r=batch.r, s_next=batch.s_next, done=batch.done,
                   episode=np.arange(len(batch)), num_states=S, num_actions=A)  # fmt: skip


# --------------------------------------------------------------------------------------------
# Q-REPS and REPS
# --------------------------------------------------------------------------------------------


def test_qreps_loss_gradient_is_right() -> None:
    """The hand-written gradient of the ELBE against central differences (test of the test)."""
    mdp = envs.make("lineworld:n=3,gamma=0.9")
    S, A = mdp.num_states, mdp.num_actions
    batch = sample_transitions(mdp, np.full((S, A), 1 / (S * A)), 300, np.random.default_rng(0))
    agg = Aggregated(batch, S, A, GAMMA, ignore_done=True)
    log_pi0 = np.full((S, A), -np.log(A))
    Q = np.random.default_rng(1).normal(size=(S, A))
    _, grad, _ = qreps_loss(agg, Q, mdp.nu0, 0.7, 1.3, log_pi0)
    numeric = central_difference(lambda q: qreps_loss(agg, q, mdp.nu0, 0.7, 1.3, log_pi0)[0], Q)
    assert np.max(np.abs(grad - numeric)) < 1e-8
    V = np.random.default_rng(2).normal(size=S)
    _, grad, _ = reps_loss(agg, V, mdp.nu0, 0.7)
    numeric = central_difference(lambda v: reps_loss(agg, v, mdp.nu0, 0.7)[0], V)
    assert np.max(np.abs(grad - numeric)) < 1e-8


def test_qreps_stationary(transition_case) -> None:
    mdp, batch = transition_case
    S, A = mdp.num_states, mdp.num_actions
    agg = Aggregated(batch, S, A, GAMMA, ignore_done=True)  # d = gamma on every transition
    target = exact_target("qreps", {"eta": 0.5, "alpha": 2.0}, mdp, batch)
    assert target.gauge == "constant" and np.array_equal(target.support, agg.seen)
    log_pi0 = np.full((S, A), -np.log(A))
    Q = np.array(target.Q)
    _, grad, _ = qreps_loss(agg, Q, mdp.nu0, 0.5, 2.0, log_pi0)
    assert agg.normalized_Q(grad) < STATIONARY
    _, grad_shift, _ = qreps_loss(agg, Q + 5.0, mdp.nu0, 0.5, 2.0, log_pi0)  # the gauge
    assert agg.normalized_Q(grad_shift) < STATIONARY
    _, grad, _ = qreps_loss(agg, perturbed(Q, agg.seen), mdp.nu0, 0.5, 2.0, log_pi0)
    assert agg.normalized_Q(grad) > MOVED
    # The policy: pi0 exp(alpha (Q - V)).
    assert np.allclose(target.policy, softmax_rows(log_pi0 + 2.0 * Q), rtol=0, atol=1e-12)


def test_reps_stationary(transition_case) -> None:
    mdp, batch = transition_case
    S, A = mdp.num_states, mdp.num_actions
    agg = Aggregated(batch, S, A, GAMMA, ignore_done=True)
    target = exact_target("reps", {"eta": 0.5}, mdp, batch)
    V = np.array(target.V)
    _, grad, z = reps_loss(agg, V, mdp.nu0, 0.5)
    assert agg.normalized_V(grad) < STATIONARY
    assert agg.normalized_V(reps_loss(agg, V + 3.0, mdp.nu0, 0.5)[1]) < STATIONARY  # gauge
    assert agg.normalized_V(reps_loss(agg, np.where(agg.left, V + 1e-2 * np.sin(np.arange(S)), V),
                                      mdp.nu0, 0.5)[1]) > MOVED  # fmt: skip
    # The policy: the weighted NLL with weights softmax(eta delta + log w) is stationary at it.
    with np.errstate(divide="ignore"):
        logits = np.log(np.asarray(target.policy))
    grad_pi = nll_gradient(agg, logits, z)
    assert agg.normalized_Q(grad_pi) < STATIONARY
    # Q: the empirical backup of V, by a second route.
    assert np.allclose(empirical_backup(V, batch, mdp), target.Q, rtol=0, atol=1e-12)
    backup = agg.per_pair(agg.w * (agg.r + GAMMA * V[agg.s_next]))
    backup = backup / np.where(agg.seen, agg.pair_mass, 1.0)
    assert np.allclose(backup[agg.seen], target.Q[agg.seen], rtol=0, atol=1e-12)


def test_linear_features_gridmaze_coarse() -> None:
    """Q-REPS and REPS with the U-maze's coarse:2 aggregation: the loss's gradient in theta
    (phi^T dG/dQ, psi^T dg/dV) vanishes at the exact feature-constrained answer."""
    mdp = envs.make("gridmaze:map=umaze,gamma=0.9")
    S, A = mdp.num_states, mdp.num_actions
    phi, psi = gridmaze_coarse(envs.load_maze("umaze"), 2)
    batch = sample_transitions(mdp, np.full((S, A), 1 / (S * A)), 20 * S * A,
                               np.random.default_rng(2))  # fmt: skip
    agg = Aggregated(batch, S, A, GAMMA, ignore_done=True)
    log_pi0 = np.full((S, A), -np.log(A))
    mass_phi = phi.T @ agg.pair_mass.ravel()
    target = exact_target("qreps", {"eta": 0.5, "alpha": 2.0, "phi": phi}, mdp, batch)
    assert target.gauge == "constant"
    Q = (phi @ target.solution.theta).reshape(S, A)
    assert np.allclose(Q, target.Q, rtol=0, atol=1e-12)
    _, grad, _ = qreps_loss(agg, Q, mdp.nu0, 0.5, 2.0, log_pi0)
    assert np.max(np.abs(phi.T @ grad.ravel()) / mass_phi) < STATIONARY
    theta = target.solution.theta + np.random.default_rng(0).uniform(-1e-2, 1e-2, phi.shape[1])
    _, grad, _ = qreps_loss(agg, (phi @ theta).reshape(S, A), mdp.nu0, 0.5, 2.0, log_pi0)
    assert np.max(np.abs(phi.T @ grad.ravel()) / mass_phi) > MOVED
    target = exact_target("reps", {"eta": 0.5, "psi": psi}, mdp, batch)
    V = psi @ target.solution.theta
    _, grad, _ = reps_loss(agg, V, mdp.nu0, 0.5)
    assert np.max(np.abs(psi.T @ grad) / (psi.T @ agg.state_mass)) < STATIONARY


def test_qreps_population() -> None:
    """data=None: the population ELBE, every (s, a, s') weighted p0(s, a) P(s'|s, a) with p0
    the occupancy measure of the uniform policy, is stationary at the target."""
    mdp = envs.make("nchain:gamma=0.9")
    S, A = mdp.num_states, mdp.num_actions
    p0 = dp.occupancy_measure(mdp, mdp.uniform_policy())
    P = mdp.dense_P()
    s, a, t = np.nonzero(P > 0)
    reward = np.asarray(mdp.R[s * A + a, t]).ravel()  # NChain's reward depends on s'
    triples = Transitions(s=s, a=a, r=reward, s_next=t, done=np.zeros(s.size, bool))
    agg = Aggregated(triples, S, A, GAMMA, ignore_done=True, weights=p0[s, a] * P[s, a, t])
    target = exact_target("qreps", {"eta": 0.5, "alpha": 2.0}, mdp, None)
    assert np.array_equal(target.support, p0 > 0) and np.allclose(target.weights, p0)
    log_pi0 = np.full((S, A), -np.log(A))
    _, grad, _ = qreps_loss(agg, np.array(target.Q), mdp.nu0, 0.5, 2.0, log_pi0)
    assert agg.normalized_Q(grad) < STATIONARY
    sampled = exact_target("qreps", {"eta": 0.5, "alpha": 2.0}, mdp, as_dataset(
        sample_transitions(mdp, p0, 2000, np.random.default_rng(0)), S, A))  # fmt: skip
    _, grad, _ = qreps_loss(agg, np.array(sampled.Q), mdp.nu0, 0.5, 2.0, log_pi0)
    assert agg.normalized_Q(grad) > MOVED  # a finite sample's answer is another one


def test_infeasible_actions() -> None:
    """An infeasible pair is -inf in every target and never compared; CQL-IM's one-hot row at
    a state never left sits on a feasible action."""
    base = envs.make("lineworld:n=4,gamma=0.9")
    r = np.array(base.r)
    r[2, 0] = -np.inf
    r[4, 0] = -np.inf  # the terminal, never left by these data
    mdp = TabularMDP(P=base.dense_P(), r=r, gamma=0.9, nu0=base.nu0)
    data = dataset_from_spec(mdp, "uniform,episodes=30,horizon=20,seed=0")
    agg = Aggregated(data, mdp.num_states, mdp.num_actions, mdp.gamma)
    for algorithm in ("iql", "eiql", "cql", "cql-im", "bc"):
        target = exact_target(algorithm, {}, mdp, data)
        assert np.isneginf(target.Q[2, 0]) and not target.support[2, 0]
        assert target.unsupported_pairs == int((mdp.actions & ~agg.seen).sum())
        out = target.compare(np.where(target.support, target.Q, 0.0), target.policy, mdp)
        assert out["max_abs_error"] == 0.0 and abs(out["policy_value_gap"]) < 1e-12
    Q = np.array(exact_target("cql-im", {"temp": 0.5}, mdp, data).Q)
    assert Q[4, 1] == 0.0 and np.isneginf(Q[4, 0])
    with np.errstate(divide="ignore"):
        bonus = 0.5 * np.log(agg.pair_mass / np.maximum(agg.state_mass, 1e-300)[:, None])
    assert agg.normalized_Q(cql_gradient(agg, Q, Q, 1.0, bonus)) < STATIONARY


def test_qreps_with_done_discount_has_no_stationary_point() -> None:
    """With d = gamma (1 - done) the ELBE's gradient sums to -gamma * (z-mass of the done
    transitions) < 0 and G falls along Q + c for ever: there is no answer to compare with, so the
    learners must bootstrap every transition with gamma (module docstring)."""
    mdp = envs.make("lineworld:gamma=0.9")
    S, A = mdp.num_states, mdp.num_actions
    batch = sample_transitions(mdp, np.full((S, A), 1 / (S * A)), 20 * S * A,
                               np.random.default_rng(1))  # fmt: skip
    agg = Aggregated(batch, S, A, GAMMA)  # d = gamma (1 - done)
    log_pi0 = np.full((S, A), -np.log(A))
    Q = np.array(exact_target("qreps", {"eta": 0.5, "alpha": 2.0}, mdp, batch).Q)
    _, grad, z = qreps_loss(agg, Q, mdp.nu0, 0.5, 2.0, log_pi0)
    assert np.isclose(grad.sum(), -GAMMA * z[agg.done].sum(), rtol=1e-10, atol=0)
    assert grad.sum() < -1e-2
    values = [qreps_loss(agg, Q + c, mdp.nu0, 0.5, 2.0, log_pi0)[0] for c in (0, 1, 2, 4, 8)]
    assert np.all(np.diff(values) < 0)


# --------------------------------------------------------------------------------------------
# compare()
# --------------------------------------------------------------------------------------------


@pytest.fixture(scope="module")
def nchain_targets():
    mdp = envs.make("nchain:gamma=0.9")
    data = dataset_from_spec(mdp, SPECS["nchain:gamma=0.9"])
    S, A = mdp.num_states, mdp.num_actions
    batch = sample_transitions(mdp, np.full((S, A), 1 / (S * A)), 400, np.random.default_rng(0))
    return (
        mdp,
        batch,
        {
            "iql": exact_target("iql", {"tau": 0.7}, mdp, data),
            "bc": exact_target("bc", {}, mdp, data),
            "qreps": exact_target("qreps", {"eta": 0.5, "alpha": 2.0}, mdp, batch),
            "reps": exact_target("reps", {"eta": 0.5}, mdp, batch),
        },
    )


def test_compare_gauge(nchain_targets) -> None:
    mdp, batch, targets = nchain_targets
    qreps, iql = targets["qreps"], targets["iql"]
    out = qreps.compare(qreps.Q + 3.7, qreps.policy, mdp, learned_V=qreps.V + 3.7)
    assert out["max_abs_error"] < 1e-12 and out["weighted_error"] < 1e-12
    assert out["max_abs_error_V"] < 1e-12
    assert abs(out["policy_value_gap"]) < 1e-12
    out = iql.compare(iql.Q + 3.7, iql.policy, mdp)  # a fixed point: no gauge
    assert abs(out["max_abs_error"] - 3.7) < 1e-12 and abs(out["weighted_error"] - 3.7) < 1e-12
    scale = max(1.0, float(np.abs(iql.Q).max()))
    assert abs(out["rel_error"] - 3.7 / scale) < 1e-12
    reps = targets["reps"]
    learned = empirical_backup(reps.V + 2.0, batch, mdp)  # the REPS learner's q_table
    out = reps.compare(learned, reps.policy, mdp, learned_V=reps.V + 2.0)
    assert out["max_abs_error"] < 1e-12 and out["max_abs_error_V"] < 1e-12


def test_compare_known_errors(nchain_targets) -> None:
    mdp, _, targets = nchain_targets
    iql, bc = targets["iql"], targets["bc"]
    learned = np.array(iql.Q)
    learned[2, 1] += 0.25
    out = iql.compare(learned, iql.policy, mdp)
    assert abs(out["max_abs_error"] - 0.25) < 1e-12
    assert abs(out["weighted_error"] - 0.25 * iql.weights[2, 1]) < 1e-12
    # BC: a different shift per state is exact; a bump of e at one action of a state with two
    # seen actions is e/2 after that state's best shift, on both of its actions.
    logits = np.array(bc.Q) + np.arange(5.0)[:, None] * 7.0
    assert bc.compare(logits, bc.policy, mdp)["max_abs_error"] < 1e-12
    logits[1, 0] += 0.5
    out = bc.compare(logits, bc.policy, mdp)
    assert abs(out["max_abs_error"] - 0.25) < 1e-12
    assert abs(out["weighted_error"] - 0.25 * bc.weights[1].sum()) < 1e-12
    # A -inf on a compared entry is an infinite error, never a comparison of infinities.
    learned[0, 0] = -np.inf
    out = iql.compare(learned, iql.policy, mdp)
    assert out["max_abs_error"] == np.inf and out["weighted_error"] == np.inf


def test_compare_policy_values(nchain_targets) -> None:
    mdp, _, targets = nchain_targets
    iql = targets["iql"]
    optimal = dp.policy_iteration(mdp).policy
    uniform = mdp.uniform_policy()
    out = iql.compare(iql.Q, optimal, mdp)
    assert abs(out["normalized_return"] - 100.0) < 1e-9
    assert abs(out["optimal_value"] - float(mdp.nu0 @ dp.policy_iteration(mdp).V)) < 1e-8
    assert abs(iql.compare(iql.Q, uniform, mdp)["normalized_return"]) < 1e-9
    out = iql.compare(iql.Q, uniform, mdp)
    expected = dp.policy_value(mdp, iql.policy) - dp.policy_value(mdp, uniform)
    assert abs(out["policy_value_gap"] - expected) < 1e-12 and expected != 0.0
    assert abs(iql.compare(iql.Q, iql.policy, mdp)["policy_value_gap"]) < 1e-12


def test_normalized_return_degenerate() -> None:
    """One action: the uniform policy is optimal, every policy is; the score is 100."""
    mdp = TabularMDP(P=np.ones((1, 1, 1)), r=[[1.0]], gamma=0.5)
    data = Transitions(s=[0, 0], a=[0, 0], r=[1.0, 1.0], s_next=[0, 0], done=[False] * 2)
    target = exact_target("iql", {"tau": 0.6}, mdp, data)
    out = target.compare(target.Q, target.policy, mdp)
    assert out["normalized_return"] == 100.0 and out["max_abs_error"] < 1e-12
    assert out["unsupported_pairs"] == 0


def test_unsupported_pairs_lineworld() -> None:
    mdp = envs.make("lineworld:gamma=0.9")
    data = dataset_from_spec(mdp, "always:0,episodes=5,horizon=10,seed=0")
    target = exact_target("cql", {"alpha": 1.0}, mdp, data)
    assert target.support.sum() == 1  # (0, left) only
    out = target.compare(np.zeros((11, 2)) - 1.0, mdp.uniform_policy(), mdp)
    assert out["unsupported_pairs"] == 21 and out["max_abs_error"] < 1e-12
    assert np.isneginf(out["exact_Q"][0, 1])


# --------------------------------------------------------------------------------------------
# bad input
# --------------------------------------------------------------------------------------------


def test_bad_input() -> None:
    mdp = envs.make("nchain:gamma=0.9")
    data = dataset_from_spec(mdp, "uniform,episodes=2,horizon=5,seed=0")
    with pytest.raises(InvalidInputError, match="did you mean 'cql-im'"):
        exact_target("cql_im", {}, mdp, data)
    with pytest.raises(InvalidInputError, match="iql takes no parameter 'alpha'"):
        exact_target("iql", {"alpha": 1.0}, mdp, data)
    with pytest.raises(InvalidInputError, match="form must be 'minimizer'"):
        exact_target("eiql", {"form": "paper"}, mdp, data)
    with pytest.raises(InvalidInputError, match=r"Dataset or exactrl\.sampling\.Transitions"):
        exact_target("iql", {}, mdp, [1, 2, 3])
    with pytest.raises(InvalidInputError, match="only qreps has a population target"):
        exact_target("reps", {"eta": 1.0}, mdp, None)
    with pytest.raises(InvalidInputError, match="the data have S = 11"):
        exact_target("iql", {}, mdp, dataset_from_spec(envs.make("lineworld"), "uniform"))
    target = exact_target("iql", {}, mdp, data)
    with pytest.raises(InvalidInputError, match=r"learned_Q must have shape \(5, 2\)"):
        target.compare(np.zeros((2, 5)), target.policy, mdp)
    with pytest.raises(InvalidInputError, match="true_mdp must be the TabularMDP"):
        target.compare(target.Q, target.policy, envs.make("lineworld"))
    assert set(ALGORITHMS) == {"iql", "eiql", "cql", "cql-im", "bc", "qreps", "reps"}


def test_reps_compares_only_what_the_dual_determines() -> None:
    """On Lineworld the uniform occupancy rarely reaches the far states: the empirical REPS dual
    leaves V there unbounded (identified_states), so the target compares neither those states'
    pairs nor a pair whose sampled successor is one of them (its backup r + γV(s') is
    undetermined too). Without the restriction the learner and L-BFGS differ by ~38 there."""
    from function_approx.exact import identified_states

    mdp = envs.make("lineworld")
    p0 = dp.occupancy_measure(mdp, mdp.uniform_policy())
    batch = sample_transitions(mdp, p0, 10_000, np.random.default_rng(0))
    identified = identified_states(batch.s, batch.s_next, mdp.nu0)
    assert 0 < identified.sum() < mdp.num_states
    target = exact_target("reps", {"eta": 1.0}, mdp, batch)
    assert not target.support[~identified].any()
    for s, a, s_next in zip(batch.s, batch.a, batch.s_next, strict=True):
        if not identified[s_next]:
            assert not target.support[s, a]
    sampled = np.zeros_like(target.support)
    sampled[batch.s, batch.a] = True
    assert target.support.sum() < (sampled & identified[:, None]).sum()  # such a pair exists
    assert np.isfinite(target.Q[target.support]).all()
