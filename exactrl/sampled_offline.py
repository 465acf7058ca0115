r"""Sampled tabular IQL, EIQL and CQL(H): minibatch SGD on a dataset, checked against the exact
fixed point of the dataset's empirical MDP.

The exact solvers (:func:`exactrl.iql.iql`, :func:`exactrl.eiql.eiql`, :func:`exactrl.cql.cql`)
need the kernel; these versions see only the dataset's transitions
:math:`\xi_n = (s_n, a_n, r_n, s'_n, \mathrm{done}_n)`, :math:`n = 1..N`, and run what a deep
offline-RL implementation runs, with a table in place of the network: minibatches of :math:`B`
transitions drawn uniformly with replacement, one gradient step per batch.

What they converge to
---------------------
A transition drawn uniformly from the dataset has :math:`(s, a)` with frequency
:math:`n(s,a)/N = \hat d(s)\,\hat\pi_b(a\mid s)`, and given :math:`(s,a)` its reward and next
state are distributed as in the count-based model :math:`(\hat P, \hat r)` of
:func:`exactrl.datasets.empirical_mdp`. So the *expected* loss of a batch is the population loss on
the empirical MDP with behaviour :math:`\hat\pi_b`, and the stationary point of SGD is the exact
fixed point **of the empirical MDP** — not that of the true MDP, from which it differs by the
sampling error of the dataset (the tests show both). Write :math:`d_n = \gamma(1-\mathrm{done}_n)`
and :math:`\bar Q` for a Polyak copy of Q, :math:`\bar Q \leftarrow \bar Q + \mathrm{polyak}\,(Q -
\bar Q)` after every step (``polyak=1``: Q itself).

- **IQL** (Kostrikov et al. 2022, Eqs. (5)-(6)): a value step on the expectile loss of the batch
  pairs, then a Q step on the one-step target with the new V (IQL regresses Q on V, so the
  target needs no copy of V; the value loss reads :math:`\bar Q`, as IQL's does),

  .. math::

      \ell_V = \tfrac12 L_2^\tau\big(\bar Q(s_n, a_n) - V(s_n)\big),\qquad
      \ell_Q = \tfrac12\big(r_n + d_n V(s'_n) - Q(s_n, a_n)\big)^2 .

  The expected value loss at s is :math:`\hat d(s)\sum_a\hat\pi_b(a|s)\,\tfrac12 L_2^\tau(Q(s,a) -
  V(s))`, minimized by the expectile; the expected Q loss by :math:`\hat r + \gamma\hat PV`. The
  joint stationary point is ``iql(emp.mdp, emp.pi_b, tau=tau)``. The policy is extracted at the
  end by :func:`exactrl.iql.awr_policy` with :math:`\hat\pi_b`.
- **EIQL** (``eiql-expectile-q-learning.txt``, Eq. (1)): each batch entry draws
  :math:`B_n \sim \mathrm{Bernoulli}(p)`; if :math:`B_n = 1` its value residual uses the
  out-of-sample action :math:`a'_n = \arg\max_{a'}\bar Q(s_n, a')` (greedy, ties to the lowest
  action) at level :math:`\tau'`, else the data action at level :math:`\tau`. The expected value
  loss is the mixed loss :math:`(1-p)\,\mathbb E_{\hat\pi_b} L_2^\tau(Q - V) + p\,L_2^{\tau'}(\max
  Q - V)`, whose minimizer is the mixed expectile: the stationary point is
  ``eiql(emp.mdp, emp.pi_b, form="minimizer", ...)``, **not** the paper's linear mix
  ``form="paper"`` (the tests show SGD ending at the first and away from the second). Q at the
  pairs the data never show follows the exact solver's ``unseen`` rule: ``"initial"`` (the table
  entry, never trained, stays at ``q_init``), ``"support"`` (the greedy action ranges over the
  seen pairs) or ``"model"`` (:math:`r + \gamma PV` of a given model at the current V; without
  one the empirical MDP's fill, a zero-reward self-loop, :math:`\gamma V(s)`).
- **CQL(H)** (Kumar et al. 2020, Eq. (4); ``cql-value-optimization.txt`` Eq. (1)): per transition

  .. math::

      \ell_Q = \alpha\Big[\log\sum_{a}e^{Q(s_n, a)} - Q(s_n, a_n)\Big]
               + \tfrac12\big(Q(s_n, a_n) - y_n\big)^2,\qquad
      y_n = r_n + d_n \max_{a' \in B(s'_n)} \bar Q(s'_n, a'),

  with :math:`B(s)` the actions the data show at s (all actions at a state never left, whose
  entries stay at 0, the value of such a state in the empirical MDP). The expected loss at s is
  :math:`\hat d(s)\,[\alpha(\operatorname{lse}(q) - \hat\pi_b\!\cdot q) + \frac12\sum_a
  \hat\pi_b(a)(q_a - y_a)^2]`, the per-state problem of :mod:`exactrl.cql` times
  :math:`\hat d(s) > 0`: the stationary point on the seen pairs is ``cql(emp.mdp, emp.pi_b,
  alpha=alpha)``. An action the data never show at a visited state has only the gradient
  :math:`\alpha\,\operatorname{softmax}(Q(s,\cdot))_a > 0`: its entry decreases at every visit
  of s, without bound (the exact answer is :math:`-\infty`), so compare on the seen pairs.

The step
--------
Every table entry takes the mean of the gradients of the batch entries that touch it, times its
own Robbins–Monro step size:

.. math::

    \theta_e \leftarrow \theta_e - \frac{\mathrm{lr}}{(1 + c_e/t_0)^{\kappa}}\,
        \frac1{h_e}\sum_{n \in \text{batch touching } e} \nabla_{\theta_e}\ell_n ,

with :math:`h_e` the batch entries touching e (those at state s for :math:`V(s)` and for the CQL
row :math:`Q(s,\cdot)`; those at the pair for an IQL/EIQL :math:`Q(s,a)`), :math:`c_e` the earlier
batches in which e was touched (for a Q entry: in which its *pair* occurred), :math:`t_0` =
``lr_decay`` and :math:`\kappa` = ``lr_power`` :math:`\in (1/2, 1]`, so that every entry's steps
satisfy :math:`\sum \mathrm{lr} = \infty`, :math:`\sum \mathrm{lr}^2 < \infty` (Robbins & Monro
1951). Given that e is touched, the touching batch entries are i.i.d. draws from the transitions
at its state (pair), so the averaged gradient is an unbiased estimate of the per-state (per-pair)
expected gradient and the stationary points are the ones above. Averaging and counting per entry
is the tabular form of a diagonal preconditioner: plain batch-mean SGD moves each entry at a speed
proportional to its frequency, and the U-maze data hold pairs seen once and pairs seen 366 times
in 14087 transitions; here every entry runs the same Robbins–Monro clock in its own visits. An
off-support CQL entry never occurs as a pair, so it keeps the step ``lr``: its gradient has no
noise, and it falls like minus the log of the visits of its state.

The default :math:`t_0 = 5/((1-\gamma)\,\mathrm{lr})` makes :math:`c = \mathrm{lr}\,t_0 =
5/(1-\gamma)`. Steps :math:`c/n` give the :math:`n^{-1/2}` rate of the central limit theorem when
:math:`c\lambda > 1/2` for the slowest rate :math:`\lambda` of the linearized mean field (Chung
1954), and slower rates :math:`n^{-c\lambda}` otherwise; errors carried along the chain contract
at about :math:`(1-\gamma)` times the curvature of the loss (at least :math:`\min(\tau, 1-\tau)`
for the expectile, :math:`\min\hat\pi_b` for the CQL row), so :math:`c = 5/(1-\gamma)` covers
curvatures down to 0.1. A larger c only adds variance (about :math:`c\lambda/2` times the optimal
one). ``tests/test_sampled_offline.py`` measures the rate: the sup error falls by about half per
4x steps.

Infeasible actions
------------------
Given ``actions=mdp.actions`` (the mask of the MDP the data come from, :mod:`exactrl.mdp`), the
data must never take an infeasible action; a state never left gets :math:`\hat\pi_b` uniform over
its feasible actions (as :func:`exactrl.datasets.empirical_mdp` with the same mask), EIQL's
out-of-sample action and CQL's lse range over the feasible actions, and the returned Q is
:math:`-\infty` on the infeasible pairs, whose entries never move. The stationary points are then
those of the exact solvers on ``empirical_mdp(data, ..., actions=mdp.actions)``.

Convergence
-----------
The mean field of each method is the drift above; its unique zero is the exact fixed point. The
drift is *cooperative* (each entry's drift grows with every other entry: V with Q through the
monotone expectile, Q with V through :math:`\gamma\hat P \ge 0`; for CQL the solution map of
:mod:`exactrl.cql` is monotone) and does not increase under a common upward shift of all entries.
These are the conditions under which the ODE method for asynchronous stochastic approximation
with per-component Robbins–Monro steps gives convergence (Tsitsiklis 1994; Borkar 2008, Chs. 2
and 7); we state the structure, not a proof of global stability of every variant (e.g. with
``polyak < 1`` or ``unseen="initial"``), and measure convergence in the tests.

References
----------
I. Kostrikov, A. Nair, S. Levine, "Offline reinforcement learning with implicit Q-learning",
ICLR 2022, Eqs. (5)-(7). "Optimizing Q-learning using expectile regression"
(``eiql-expectile-q-learning.txt``), Eq. (1). A. Kumar, A. Zhou, G. Tucker, S. Levine,
"Conservative Q-learning for offline reinforcement learning", NeurIPS 2020, Eq. (4).
H. Robbins, S. Monro, "A stochastic approximation method", Ann. Math. Statist. 22 (1951).
K. L. Chung, "On a stochastic approximation method", Ann. Math. Statist. 25 (1954).
J. N. Tsitsiklis, "Asynchronous stochastic approximation and Q-learning", Machine Learning 16
(1994). V. S. Borkar, *Stochastic Approximation: A Dynamical Systems Viewpoint*, 2008.
"""

from __future__ import annotations

import dataclasses
import math
import numbers
import time
from collections.abc import Callable

import numpy as np

from exactrl.datasets import Dataset, feasible_actions
from exactrl.eiql import UNSEEN, check_model
from exactrl.errors import InvalidInputError
from exactrl.expectile import check_level
from exactrl.iql import awr_policy, check_beta
from exactrl.mdp import TabularMDP, require_discounted
from exactrl.solution import Solution

__all__ = [
    "SampledOfflineResult",
    "default_lr_decay",
    "fixed_point_distance",
    "sampled_cql",
    "sampled_eiql",
    "sampled_iql",
]

#: Most entries of one chunk of precomputed per-step arrays (batch draws, step sizes).
_CHUNK_ENTRIES = 1 << 18

#: A callback(step, Q, V) sees copies of the tables every ``record_every`` steps.
Callback = Callable[[int, np.ndarray, np.ndarray], None]


# --------------------------------------------------------------------------------------------
# the result and the distance
# --------------------------------------------------------------------------------------------


@dataclasses.dataclass(frozen=True, eq=False)
class SampledOfflineResult:
    r"""The tables a sampled offline method ends with (arrays read-only).

    Attributes
    ----------
    algorithm : str
        ``"sampled-iql"``, ``"sampled-eiql"`` or ``"sampled-cql"``.
    Q : ndarray, shape (S, A)
        The Q table. At pairs the data never show it holds what SGD left there: the initial value
        (IQL: 0; EIQL: ``q_init``), or for CQL a finite value that decreases without bound (the
        exact answer is :math:`-\infty` there).
    V : ndarray, shape (S,)
        IQL/EIQL: the value table. CQL: the maximum of Q over the seen actions (0 at states never
        left).
    policy : ndarray, shape (S, A)
        IQL/EIQL: the AWR policy (:func:`exactrl.iql.awr_policy` with :math:`\hat\pi_b`); CQL:
        greedy over the seen actions, ties to the lowest.
    seen : ndarray of bool, shape (S, A)
        The pairs of the dataset.
    left : ndarray of bool, shape (S,)
        The states the dataset has a transition out of.
    steps : int
        SGD steps taken.
    history_steps : ndarray of int64, shape (k,)
        The steps at which the distance to ``exact`` was recorded (empty without ``exact``).
    history : ndarray, shape (k,)
        :func:`fixed_point_distance` at those steps.
    time_s : float
        Wall-clock seconds.
    """

    algorithm: str
    Q: np.ndarray
    V: np.ndarray
    policy: np.ndarray
    seen: np.ndarray
    left: np.ndarray
    steps: int
    history_steps: np.ndarray
    history: np.ndarray
    time_s: float

    def __post_init__(self) -> None:
        for name, dtype in (
            ("Q", np.float64),
            ("V", np.float64),
            ("policy", np.float64),
            ("seen", bool),
            ("left", bool),
            ("history_steps", np.int64),
            ("history", np.float64),
        ):
            array = np.array(getattr(self, name), dtype=dtype)
            array.flags.writeable = False
            object.__setattr__(self, name, array)


def fixed_point_distance(result, exact_solution, support=None) -> float:
    r"""The sup distance of a sampled answer to an exact one on the supported entries.

    .. math::

        \max\Big(\max_{(s,a)\in\text{support}} |Q(s,a) - Q^{\rm exact}(s,a)|,\;
                 \max_{s:\ \text{support}(s,\cdot)\neq\emptyset} |V(s) - V^{\rm exact}(s)|\Big).

    No gauge is removed: these are fixed points, not duals (unlike
    :func:`exactrl.sampled.distance_to_exact`, which is taken up to a constant shift).

    Parameters
    ----------
    result : SampledOfflineResult or Solution
        Anything with ``Q`` (S, A) and ``V`` (S,).
    exact_solution : Solution
        E.g. ``iql(emp.mdp, emp.pi_b, tau=tau)`` for the empirical MDP ``emp`` of the dataset.
    support : array_like of bool, shape (S, A), optional
        The entries compared; by default ``result.seen``, the dataset's pairs (so V is compared on
        the states left).

    Returns
    -------
    float
        ``inf`` if a compared entry of either side is not finite; 0 for an empty support.

    Examples
    --------
    >>> import types
    >>> sampled = types.SimpleNamespace(Q=np.array([[1.0, 5.0]]), V=np.array([1.0]))
    >>> exact = types.SimpleNamespace(Q=np.array([[1.5, -np.inf]]), V=np.array([0.75]))
    >>> fixed_point_distance(sampled, exact, [[True, False]])
    0.5
    """
    Q, V = _tables(result, "result")
    Q_exact, V_exact = _tables(exact_solution, "exact_solution")
    if support is None:
        if not hasattr(result, "seen"):
            raise InvalidInputError(
                "fixed_point_distance needs support= (a bool (S, A) mask) when result has no "
                "`seen` mask"
            )
        support = result.seen
    support = np.asarray(support)
    if support.dtype != bool or not (Q.shape == Q_exact.shape == support.shape) or Q.ndim != 2:
        raise InvalidInputError(
            "result.Q, exact_solution.Q and support must share one shape (S, A), support boolean; "
            f"got {Q.shape}, {Q_exact.shape} and {support.shape} ({support.dtype})"
        )
    if not (V.shape == V_exact.shape == Q.shape[:1]):
        raise InvalidInputError(
            f"result.V and exact_solution.V must have shape (S,) = ({Q.shape[0]},); got "
            f"{V.shape} and {V_exact.shape}"
        )
    return _distance(Q, V, Q_exact, V_exact, support)


def _tables(obj, name: str) -> tuple[np.ndarray, np.ndarray]:
    if not (hasattr(obj, "Q") and hasattr(obj, "V")):
        raise InvalidInputError(
            f"{name} must have Q (S, A) and V (S,) tables (a Solution or SampledOfflineResult); "
            f"got {type(obj).__name__}"
        )
    return np.asarray(obj.Q, dtype=np.float64), np.asarray(obj.V, dtype=np.float64)


def _distance(Q, V, Q_exact, V_exact, support) -> float:
    rows = support.any(axis=1)
    if not rows.any():
        return 0.0
    differences = np.concatenate([Q[support] - Q_exact[support], V[rows] - V_exact[rows]])
    if not np.all(np.isfinite(differences)):
        return math.inf
    return float(np.max(np.abs(differences)))


def default_lr_decay(gamma: float, lr: float = 1.0) -> float:
    r"""The default :math:`t_0 = 5/((1-\gamma)\,\mathrm{lr})` of the step sizes, so that
    :math:`c = \mathrm{lr}\,t_0 = 5/(1-\gamma)` (module docstring, "The step").

    >>> default_lr_decay(0.75), default_lr_decay(0.75, lr=0.5)
    (20.0, 40.0)
    """
    return 5.0 / ((1.0 - _check_gamma(gamma, "default_lr_decay")) * _check_positive("lr", lr))


# --------------------------------------------------------------------------------------------
# the data, the schedule and the loop shared by the three methods
# --------------------------------------------------------------------------------------------


@dataclasses.dataclass(frozen=True, eq=False)
class _Data:
    """The dataset as flat arrays (pair index s*A + a) with the discount of each bootstrap."""

    S: int
    A: int
    s: np.ndarray
    pair: np.ndarray
    r: np.ndarray
    s_next: np.ndarray
    discount: np.ndarray  # gamma * (1 - done)
    seen: np.ndarray  # (S, A)
    left: np.ndarray  # (S,)
    pi_b: np.ndarray  # count-based; uniform over the feasible actions of a state never left
    feasible: np.ndarray  # (S, A): the actions mask of the MDP the data come from
    has_infeasible: bool

    @classmethod
    def of(cls, dataset: Dataset, gamma: float, actions, name: str) -> _Data:
        S, A = dataset.num_states, dataset.num_actions
        feasible = feasible_actions(dataset, actions, name)
        pair = dataset.s * A + dataset.a
        counts = np.bincount(pair, minlength=S * A).reshape(S, A)
        visits = counts.sum(axis=1)
        left = visits > 0
        pi_b = feasible / feasible.sum(axis=1, keepdims=True)
        pi_b[left] = counts[left] / visits[left, None]
        return cls(
            S=S,
            A=A,
            s=dataset.s,
            pair=pair,
            r=dataset.r,
            s_next=dataset.s_next,
            discount=gamma * (~dataset.done),
            seen=counts > 0,
            left=left,
            pi_b=pi_b,
            feasible=feasible,
            has_infeasible=not feasible.all(),
        )

    @property
    def support(self) -> np.ndarray:
        """:math:`\\hat\\pi_b > 0`: the seen pairs and every feasible action of a state never
        left."""
        return self.seen | (~self.left[:, None] & self.feasible)

    def finish(self, Q: np.ndarray) -> np.ndarray:
        """The returned Q table: ``-inf`` on the infeasible pairs (their entries never move)."""
        return np.where(self.feasible, Q, -np.inf) if self.has_infeasible else Q


class _Schedule:
    """Per-entry steps lr / (1 + c/t0)^kappa, c = the earlier batches that touched the entry."""

    def __init__(self, size: int, lr: float, lr_decay: float, lr_power: float) -> None:
        self.size, self.lr, self.lr_decay, self.lr_power = size, lr, lr_decay, lr_power
        self.count = np.zeros(size)

    def chunk(self, keys: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """For the keys (k, B) of k steps: touches h (k, size) and step sizes (k, size)."""
        k = keys.shape[0]
        flat = (np.arange(k)[:, None] * self.size + keys).ravel()
        h = np.bincount(flat, minlength=k * self.size).reshape(k, self.size)
        touched = h > 0
        before = self.count + np.cumsum(touched, axis=0) - touched
        self.count = before[-1] + touched[-1]
        return h, self.lr * (1.0 + before / self.lr_decay) ** (-self.lr_power)


@dataclasses.dataclass(frozen=True, eq=False)
class _Batches:
    """The transitions of k steps' batches, gathered at once: arrays of shape (k, B)."""

    s: np.ndarray
    pair: np.ndarray
    r: np.ndarray
    s_next: np.ndarray
    discount: np.ndarray

    @classmethod
    def draw(cls, data: _Data, rng: np.random.Generator, k: int, B: int) -> _Batches:
        idx = rng.integers(data.s.size, size=(k, B))
        return cls(
            s=data.s[idx],
            pair=data.pair[idx],
            r=data.r[idx],
            s_next=data.s_next[idx],
            discount=data.discount[idx],
        )


@dataclasses.dataclass(frozen=True, eq=False)
class _Common:
    """The checked options every method shares."""

    data: _Data
    gamma: float
    steps: int
    batch_size: int
    lr: float
    lr_decay: float
    lr_power: float
    polyak: float
    seed: int
    exact: Solution | None
    record_every: int
    callback: Callback | None

    def schedules(self) -> tuple[_Schedule, _Schedule]:
        """Fresh step-size counters for a state table (S,) and a pair table (S*A,)."""
        S, A = self.data.S, self.data.A
        return (
            _Schedule(S, self.lr, self.lr_decay, self.lr_power),
            _Schedule(S * A, self.lr, self.lr_decay, self.lr_power),
        )

    def generators(self) -> tuple[np.random.Generator, np.random.Generator]:
        """Independent streams for the batches and for EIQL's Bernoulli draws."""
        batches, coins = np.random.SeedSequence(self.seed).spawn(2)
        return np.random.default_rng(batches), np.random.default_rng(coins)

    def run(
        self,
        prepare: Callable[[_Batches], object],
        step: Callable[[_Batches, object, int], None],
        tables: Callable[[], tuple[np.ndarray, np.ndarray]],
        rng: np.random.Generator,
    ) -> tuple[list[int], list[float]]:
        """Draw the batches in chunks of steps; ``prepare(batches)`` precomputes a chunk's step
        sizes, ``step(batches, prepared, i)`` runs its step i, ``tables()`` gives (Q (S, A),
        V (S,)) for the records."""
        data, B = self.data, self.batch_size
        chunk_steps = max(1, _CHUNK_ENTRIES // max(B, data.S * data.A))
        history_steps: list[int] = []
        history: list[float] = []
        recording = self.exact is not None or self.callback is not None
        done = 0
        while done < self.steps:
            # Sequential draws: a run of T steps is the prefix of a longer run with the same seed.
            k = min(chunk_steps, self.steps - done)
            batches = _Batches.draw(data, rng, k, B)
            prepared = prepare(batches)
            for i in range(k):
                step(batches, prepared, i)
                t = done + i + 1
                if recording and (t % self.record_every == 0 or t == self.steps):
                    Q, V = tables()
                    if self.exact is not None:
                        history_steps.append(t)
                        history.append(_distance(Q, V, self.exact.Q, self.exact.V, data.seen))
                    if self.callback is not None:
                        self.callback(t, Q.copy(), V.copy())
            done += k
        return history_steps, history

    def result(self, algorithm, Q, V, policy, history, start) -> SampledOfflineResult:
        history_steps, distances = history
        return SampledOfflineResult(
            algorithm=algorithm,
            Q=Q,
            V=V,
            policy=policy,
            seen=self.data.seen,
            left=self.data.left,
            steps=self.steps,
            history_steps=np.array(history_steps, dtype=np.int64),
            history=np.array(distances, dtype=np.float64),
            time_s=time.perf_counter() - start,
        )


# --------------------------------------------------------------------------------------------
# IQL and EIQL
# --------------------------------------------------------------------------------------------


def sampled_iql(
    dataset: Dataset,
    *,
    gamma: float,
    tau: float = 0.7,
    beta: float = 3.0,
    steps: int,
    batch_size: int = 256,
    lr: float = 1.0,
    lr_decay: float | None = None,
    lr_power: float = 1.0,
    polyak: float = 1.0,
    seed: int = 0,
    exact: Solution | None = None,
    record_every: int | None = None,
    callback: Callback | None = None,
    actions: np.ndarray | None = None,
) -> SampledOfflineResult:
    r"""Tabular IQL by minibatch SGD: expectile regression of V, TD regression of Q on V.

    Each step draws ``batch_size`` transitions uniformly from ``dataset`` and moves every touched
    entry (module docstring, "The step"):

    .. math::

        V(s) &\mathrel{+}= \mathrm{lr}_V\operatorname{mean}_{n:\,s_n = s}
            |\tau - 1\{u_n < 0\}|\,u_n,\qquad u_n = \bar Q(s_n, a_n) - V(s), \\
        Q(s,a) &\mathrel{+}= \mathrm{lr}_Q\operatorname{mean}_{n:\,(s_n,a_n) = (s,a)}
            \big(r_n + \gamma(1-\mathrm{done}_n)V(s'_n) - Q(s,a)\big),

    the V step first, the Q step with the new V, then :math:`\bar Q \mathrel{+}=
    \mathrm{polyak}(Q - \bar Q)`. The tables start at 0 (states never left keep the value 0 they
    have in the empirical MDP). At the end, the AWR policy with :math:`\hat\pi_b`.

    Parameters
    ----------
    dataset : Dataset
    gamma : float
        Discount in [0, 1).
    tau : float
        Expectile level in (0, 1).
    beta : float
        AWR inverse temperature, ``>= 0``.
    steps : int
        SGD steps, at least 1.
    batch_size : int
        Transitions per step, drawn with replacement.
    lr : float
        First step size in (0, 1] (the halved losses have slope at most 1 in each entry).
    lr_decay : float, optional
        :math:`t_0 > 0`, the touches of an entry after which its step is halved (for
        ``lr_power=1``); :func:`default_lr_decay`, :math:`5/((1-\gamma)\,\mathrm{lr})`, if
        omitted.
    lr_power : float
        :math:`\kappa \in (1/2, 1]`.
    polyak : float
        Averaging rate of the target copy :math:`\bar Q`, in (0, 1]; 1 reads Q itself.
    seed : int
        Seeds ``numpy.random.SeedSequence``: the same seed gives the same tables, and the first T
        steps of a longer run are the T-step run.
    exact : Solution, optional
        The reference, e.g. ``iql(emp.mdp, emp.pi_b, tau=tau)``; :func:`fixed_point_distance` to it
        (on the seen pairs) is recorded along the run.
    record_every : int, optional
        Steps between records and callbacks (``max(1, steps // 20)``; the last step always).
    callback : callable, optional
        ``callback(step, Q, V)`` with copies of the tables, at the record steps.
    actions : ndarray of bool, shape (S, A), optional
        The feasibility mask of the MDP the data come from (``mdp.actions``), as for
        :func:`exactrl.datasets.empirical_mdp`: a state never left gets a uniform
        :math:`\hat\pi_b` over its feasible actions, no policy puts mass on an infeasible pair
        and the returned Q is ``-inf`` there. All pairs feasible if omitted.

    Returns
    -------
    SampledOfflineResult

    Raises
    ------
    UnsupportedDiscountError
        If ``gamma >= 1``.
    InvalidInputError
        For a bad dataset, level, step option or reference.

    Examples
    --------
    A stochastic chain, uniform behaviour: SGD ends near the exact IQL of the data's empirical
    MDP (values up to about 14; the distance is a sup over all seen pairs and states).

    >>> from exactrl import envs
    >>> from exactrl.datasets import behavior_policy, empirical_mdp, generate_dataset
    >>> from exactrl.iql import iql
    >>> mdp = envs.make("nchain:slip=0.2")
    >>> data = generate_dataset(mdp, behavior_policy(mdp, "uniform"), episodes=10, horizon=20,
    ...                         seed=0)
    >>> emp = empirical_mdp(data, gamma=0.8, nu0=mdp.nu0)
    >>> exact = iql(emp.mdp, emp.pi_b, tau=0.7)
    >>> result = sampled_iql(data, gamma=0.8, tau=0.7, steps=2000, exact=exact)
    >>> bool(result.history[-1] < 0.5), bool(result.history[-1] < result.history[0])
    (True, True)
    """
    start = time.perf_counter()
    common = _common(
        dataset, gamma, steps, batch_size, lr, lr_decay, lr_power, polyak, seed, exact,
        record_every, callback, "sampled_iql", actions=actions,
    )  # fmt: skip
    tau = check_level(tau, "tau")
    beta = check_beta(beta)
    data = common.data
    V, Q, Q_target = _value_tables(data, 0.0, common.polyak)

    def atoms(s, pair, coins):
        return Q_target[pair], tau, 1.0 - tau

    history = _expectile_run(common, V, Q, Q_target, atoms, p=0.0)
    Q = Q.reshape(data.S, data.A)
    policy = awr_policy(data.pi_b, Q, V, beta=beta)
    return common.result("sampled-iql", data.finish(Q), V, policy, history, start)


def sampled_eiql(
    dataset: Dataset,
    *,
    gamma: float,
    p: float = 0.1,
    tau: float = 0.9,
    tau_out: float | None = None,
    beta: float = 3.0,
    unseen: str = "initial",
    model: TabularMDP | None = None,
    q_init: float = 0.0,
    steps: int,
    batch_size: int = 256,
    lr: float = 1.0,
    lr_decay: float | None = None,
    lr_power: float = 1.0,
    polyak: float = 1.0,
    seed: int = 0,
    exact: Solution | None = None,
    record_every: int | None = None,
    callback: Callback | None = None,
    actions: np.ndarray | None = None,
) -> SampledOfflineResult:
    r"""Tabular EIQL by minibatch SGD: the value step with the Bernoulli-mixed expectile loss.

    As :func:`sampled_iql`, except that each batch entry draws :math:`B_n \sim
    \mathrm{Bernoulli}(p)` (from a stream of its own); where :math:`B_n = 1` its value residual is
    :math:`u_n = \bar Q(s_n, a'_n) - V(s_n)` at level :math:`\tau'`, with :math:`a'_n` greedy in
    :math:`\bar Q(s_n, \cdot)` under the ``unseen`` rule (module docstring). The stationary point
    is the exact minimizer form ``eiql(emp.mdp, emp.pi_b, p=p, tau=tau, tau_out=tau_out,
    form="minimizer", unseen=unseen, model=model, q_init=q_init)``.

    Parameters
    ----------
    dataset, gamma, beta, steps, batch_size, lr, lr_decay, lr_power, polyak, seed, exact, \
record_every, callback, actions
        As :func:`sampled_iql`; an infeasible action is never the out-of-sample one.
    p : float
        Probability of the out-of-sample term, in [0, 1].
    tau, tau_out : float
        In-sample and out-of-sample levels in (0, 1); ``tau_out=None`` uses ``tau``.
    unseen : {"initial", "support", "model"}
        Q at the pairs the data never show: the table entry, never trained, at ``q_init``
        (``"initial"``, what SGD on a table does); not queried, the greedy action ranging over the
        seen pairs (``"support"``); :math:`r + \gamma PV` of ``model`` at the current V
        (``"model"``; without ``model``, the empirical MDP's self-loop fill :math:`\gamma V(s)`).
    model : TabularMDP, optional
        For ``unseen="model"`` (e.g. the true MDP of a toy domain), with the dataset's S and A;
        its discount is replaced by ``gamma``.
    q_init : float
        The initial Q at unseen pairs (permanent for ``"initial"``).

    Returns
    -------
    SampledOfflineResult

    Examples
    --------
    >>> from exactrl import envs
    >>> from exactrl.datasets import behavior_policy, empirical_mdp, generate_dataset
    >>> from exactrl.eiql import eiql
    >>> mdp = envs.make("nchain:slip=0.2")
    >>> data = generate_dataset(mdp, behavior_policy(mdp, "uniform"), episodes=10, horizon=20,
    ...                         seed=0)
    >>> emp = empirical_mdp(data, gamma=0.8, nu0=mdp.nu0)
    >>> exact = eiql(emp.mdp, emp.pi_b, p=0.3, tau=0.7, tau_out=0.5, unseen="initial")
    >>> result = sampled_eiql(data, gamma=0.8, p=0.3, tau=0.7, tau_out=0.5, steps=2000,
    ...                       exact=exact)
    >>> bool(result.history[-1] < 0.5)
    True
    """
    start = time.perf_counter()
    common = _common(
        dataset, gamma, steps, batch_size, lr, lr_decay, lr_power, polyak, seed, exact,
        record_every, callback, "sampled_eiql", actions=actions,
    )  # fmt: skip
    p = _check_probability(p)
    tau = check_level(tau, "tau")
    tau_out = tau if tau_out is None else check_level(tau_out, "tau_out")
    beta = check_beta(beta)
    if not isinstance(unseen, str) or unseen not in UNSEEN:
        raise InvalidInputError(
            f"unseen must be one of {', '.join(map(repr, UNSEEN))}; got unseen = {unseen!r}"
        )
    q_init = _check_finite("q_init", q_init)
    data = common.data
    model = _check_model(model, unseen, data, common.gamma)
    V, Q, Q_target = _value_tables(data, q_init, common.polyak)
    S, A = data.S, data.A
    rows = np.arange(S)

    def out_values() -> np.ndarray:
        """Per state, the max of Q-bar(s, .) over the actions the unseen rule allows."""
        Qt = Q_target.reshape(S, A)
        if unseen == "support":
            Qt = np.where(data.support, Qt, -np.inf)
        elif unseen == "model":
            fill = common.gamma * V[:, None] if model is None else model.backup(V)
            Qt = np.where(data.seen, Qt, fill)
        if data.has_infeasible:  # an infeasible action is never the out-of-sample one
            Qt = np.where(data.feasible, Qt, -np.inf)
        return Qt[rows, np.argmax(Qt, axis=1)]

    def atoms(s, pair, coins):
        """Atom, level above and level below per batch entry: out-of-sample where the coin is 1."""
        inside = Q_target[pair]
        if coins is None or not coins.any():
            return inside, tau, 1.0 - tau
        values = np.where(coins, out_values()[s], inside)
        up = np.where(coins, tau_out, tau)
        return values, up, 1.0 - up

    history = _expectile_run(common, V, Q, Q_target, atoms, p=p)
    Q = Q.reshape(S, A)
    policy = awr_policy(data.pi_b, Q, V, beta=beta)
    return common.result("sampled-eiql", data.finish(Q), V, policy, history, start)


def _value_tables(data: _Data, q_unseen: float, polyak: float):
    """V = 0; Q (flat) = 0 on the seen pairs and ``q_unseen`` elsewhere; the target copy."""
    V = np.zeros(data.S)
    Q = np.where(data.seen, 0.0, q_unseen).ravel()
    return V, Q, (Q.copy() if polyak < 1.0 else Q)  # polyak = 1: the target is Q itself


def _expectile_run(common: _Common, V, Q, Q_target, atoms, *, p: float):
    """The IQL/EIQL loop: V on the (mixed) expectile loss, then Q on r + d V(s'), then Q-bar."""
    data, polyak = common.data, common.polyak
    S, SA = data.S, data.S * data.A
    schedule_V, schedule_Q = common.schedules()
    batches, coins_rng = common.generators()

    def prepare(batches):
        h_V, rate_V = schedule_V.chunk(batches.s)
        h_Q, rate_Q = schedule_Q.chunk(batches.pair)
        coins = coins_rng.random(batches.s.shape) < p if p > 0.0 else None
        scale_V = np.where(h_V > 0, rate_V / np.maximum(h_V, 1), 0.0)
        scale_Q = np.where(h_Q > 0, rate_Q / np.maximum(h_Q, 1), 0.0)
        return scale_V, scale_Q, coins

    def step(batches, prepared, i):
        scale_V, scale_Q, coins = prepared
        s, pair = batches.s[i], batches.pair[i]
        values, up, down = atoms(s, pair, None if coins is None else coins[i])
        u = values - V[s]
        # Minus the gradient of (1/2) L2^tau(u) in V(s): |tau - 1{u < 0}| u = up u + (down - up)
        # min(u, 0).
        g = up * u + (down - up) * np.minimum(u, 0.0)
        V[:] += scale_V[i] * np.bincount(s, weights=g, minlength=S)
        y = batches.r[i] + batches.discount[i] * V[batches.s_next[i]]
        Q[:] += scale_Q[i] * np.bincount(pair, weights=y - Q[pair], minlength=SA)
        if polyak < 1.0:
            Q_target[:] += polyak * (Q - Q_target)

    def tables():
        return Q.reshape(S, data.A), V

    return common.run(prepare, step, tables, batches)


# --------------------------------------------------------------------------------------------
# CQL(H)
# --------------------------------------------------------------------------------------------


def sampled_cql(
    dataset: Dataset,
    *,
    gamma: float,
    alpha: float = 1.0,
    steps: int,
    batch_size: int = 256,
    lr: float | None = None,
    lr_decay: float | None = None,
    lr_power: float = 1.0,
    polyak: float = 1.0,
    seed: int = 0,
    exact: Solution | None = None,
    record_every: int | None = None,
    callback: Callback | None = None,
    actions: np.ndarray | None = None,
) -> SampledOfflineResult:
    r"""Tabular CQL(H) by minibatch SGD, bootstrapping from a Polyak target table.

    Each step draws ``batch_size`` transitions and moves the row :math:`Q(s,\cdot)` of every
    state s in the batch by the mean over its batch entries of the gradient of
    :math:`\alpha[\operatorname{lse} Q(s_n,\cdot) - Q(s_n,a_n)] + \frac12(Q(s_n,a_n) - y_n)^2`
    (module docstring, "The step"):

    .. math::

        Q(s, a) \mathrel{-}= \mathrm{lr}_{s,a}\Big[\alpha\operatorname{softmax}(Q(s,\cdot))_a
            + \operatorname{mean}_{n:\,s_n = s} 1\{a_n = a\}\big(Q(s,a) - y_n - \alpha\big)\Big],
        \qquad y_n = r_n + \gamma(1-\mathrm{done}_n)\max_{a'\in B(s'_n)}\bar Q(s'_n, a'),

    then :math:`\bar Q \mathrel{+}= \mathrm{polyak}(Q - \bar Q)`. Q starts at 0. On the seen
    pairs the stationary point is ``cql(emp.mdp, emp.pi_b, alpha=alpha)``; the entries of unseen
    pairs at visited states decrease at every visit (to :math:`-\infty` in the limit).

    Parameters
    ----------
    dataset, gamma, steps, batch_size, lr_decay, lr_power, polyak, seed, exact, record_every, \
callback, actions
        As :func:`sampled_iql`; the lse runs over the feasible actions.
    alpha : float
        Penalty weight :math:`\alpha \ge 0`.
    lr : float, optional
        First step size; :math:`1/(1 + \alpha/2)` by default, the inverse of the bound
        :math:`1 + \alpha/2` on the per-state Hessian :math:`\alpha(\operatorname{diag}\sigma -
        \sigma\sigma^\top) + \operatorname{diag}\hat\pi_b`. It must be below
        :math:`2/(1 + \alpha/2)`.

    Returns
    -------
    SampledOfflineResult
        ``V`` is the max of Q over the seen actions, ``policy`` greedy over them.

    Examples
    --------
    >>> from exactrl import envs
    >>> from exactrl.cql import cql
    >>> from exactrl.datasets import behavior_policy, empirical_mdp, generate_dataset
    >>> mdp = envs.make("nchain:slip=0.2")
    >>> data = generate_dataset(mdp, behavior_policy(mdp, "uniform"), episodes=10, horizon=20,
    ...                         seed=0)
    >>> emp = empirical_mdp(data, gamma=0.8, nu0=mdp.nu0)
    >>> exact = cql(emp.mdp, emp.pi_b, alpha=1.0)
    >>> result = sampled_cql(data, gamma=0.8, alpha=1.0, steps=2000, exact=exact)
    >>> bool(result.history[-1] < 0.5)
    True
    """
    start = time.perf_counter()
    alpha = _check_nonnegative("alpha", alpha)
    curvature = 1.0 + alpha / 2.0
    if lr is None:
        lr = 1.0 / curvature
    common = _common(
        dataset, gamma, steps, batch_size, lr, lr_decay, lr_power, polyak, seed, exact,
        record_every, callback, "sampled_cql", lr_max=2.0 / curvature, strict=True,
        actions=actions,
    )  # fmt: skip
    data, polyak = common.data, common.polyak
    S, A, SA = data.S, data.A, data.S * data.A
    support = data.support
    schedule_state, schedule_Q = common.schedules()
    batches, _ = common.generators()
    Q = np.zeros((S, A))
    Q_target = Q.copy() if polyak < 1.0 else Q

    def values(table):
        return np.where(support, table, -np.inf).max(axis=1)

    def prepare(batches):
        h_state, _ = schedule_state.chunk(batches.s)
        _, rate_Q = schedule_Q.chunk(batches.pair)  # counted per pair: unseen pairs keep lr
        lse_weight = np.where(h_state > 0, alpha, 0.0)
        return lse_weight, 1.0 / np.maximum(h_state, 1), rate_Q.reshape(-1, S, A)

    def step(batches, prepared, i):
        lse_weight, inverse_h, rate = prepared
        pair = batches.pair[i]
        y = batches.r[i] + batches.discount[i] * values(Q_target)[batches.s_next[i]]
        # The lse runs over the feasible actions (an infeasible one is -inf, weight 0).
        Z = np.where(data.feasible, Q, -np.inf) if data.has_infeasible else Q
        sigma = np.exp(Z - Z.max(axis=1, keepdims=True))
        sigma /= sigma.sum(axis=1, keepdims=True)
        data_term = np.bincount(pair, weights=Q.ravel()[pair] - y - alpha, minlength=SA)
        gradient = lse_weight[i][:, None] * sigma + inverse_h[i][:, None] * data_term.reshape(S, A)
        Q[:] -= rate[i] * gradient
        if polyak < 1.0:
            Q_target[:] += polyak * (Q - Q_target)

    def tables():
        return Q, values(Q)

    history = common.run(prepare, step, tables, batches)
    policy = np.zeros((S, A))
    policy[np.arange(S), np.argmax(np.where(support, Q, -np.inf), axis=1)] = 1.0
    return common.result("sampled-cql", data.finish(Q.copy()), values(Q), policy, history, start)


# --------------------------------------------------------------------------------------------
# checks
# --------------------------------------------------------------------------------------------


def _common(
    dataset, gamma, steps, batch_size, lr, lr_decay, lr_power, polyak, seed, exact, record_every,
    callback, name, lr_max: float = 1.0, strict: bool = False, actions=None,
) -> _Common:  # fmt: skip
    if not isinstance(dataset, Dataset):
        raise InvalidInputError(
            f"{name} needs a Dataset (see exactrl.datasets.generate_dataset); got "
            f"{type(dataset).__name__}"
        )
    gamma = _check_gamma(gamma, name)
    steps = _check_count("steps", steps)
    batch_size = _check_count("batch_size", batch_size)
    lr = _check_positive("lr", lr)
    if lr > lr_max or (strict and lr == lr_max):
        bound = f"(0, {lr_max:g})" if strict else f"(0, {lr_max:g}]"
        raise InvalidInputError(
            f"lr must be in {bound}, or the first steps overshoot the loss's minimum; got "
            f"lr = {lr:g}"
        )
    lr_decay = (
        default_lr_decay(gamma, lr) if lr_decay is None else _check_positive("lr_decay", lr_decay)
    )
    if (
        isinstance(lr_power, bool)
        or not isinstance(lr_power, numbers.Real)
        or not (0.5 < lr_power <= 1.0)
    ):
        raise InvalidInputError(
            "lr_power must be in (0.5, 1] (Robbins-Monro: the steps sum to infinity, their "
            f"squares do not); got lr_power = {lr_power!r}"
        )
    if isinstance(polyak, bool) or not isinstance(polyak, numbers.Real) or not (0.0 < polyak <= 1):
        raise InvalidInputError(
            "polyak (the averaging rate of the target table) must be in (0, 1], 1 for none; got "
            f"polyak = {polyak!r}"
        )
    seed = _check_count("seed", seed, 0)
    data = _Data.of(dataset, gamma, actions, name)
    if exact is not None and (
        not isinstance(exact, Solution)
        or np.shape(exact.Q) != (data.S, data.A)
        or np.shape(exact.V) != (data.S,)
    ):
        raise InvalidInputError(
            f"exact must be a Solution with Q of shape (S, A) = ({data.S}, {data.A}) (the exact "
            f"solver on empirical_mdp(dataset, ...)); got {type(exact).__name__}"
        )
    record_every = (
        max(1, steps // 20) if record_every is None else _check_count("record_every", record_every)
    )
    if callback is not None and not callable(callback):
        raise InvalidInputError(f"callback must be None or callable(step, Q, V); got {callback!r}")
    return _Common(
        data=data,
        gamma=gamma,
        steps=steps,
        batch_size=batch_size,
        lr=lr,
        lr_decay=lr_decay,
        lr_power=float(lr_power),
        polyak=float(polyak),
        seed=seed,
        exact=exact,
        record_every=record_every,
        callback=callback,
    )


def _check_gamma(gamma, name: str) -> float:
    if isinstance(gamma, bool) or not isinstance(gamma, numbers.Real) or not (gamma >= 0.0):
        raise InvalidInputError(f"gamma must be a number in [0, 1); got gamma = {gamma!r}")
    require_discounted(float(gamma), name)
    return float(gamma)


def _check_count(name: str, value, minimum: int = 1) -> int:
    if isinstance(value, bool) or not isinstance(value, numbers.Integral) or value < minimum:
        raise InvalidInputError(f"{name} must be an integer >= {minimum}; got {name} = {value!r}")
    return int(value)


def _check_positive(name: str, value) -> float:
    if isinstance(value, bool) or not isinstance(value, numbers.Real) or not 0 < value < math.inf:
        raise InvalidInputError(f"{name} must be a positive finite number; got {name} = {value!r}")
    return float(value)


def _check_nonnegative(name: str, value) -> float:
    if isinstance(value, bool) or not isinstance(value, numbers.Real) or not 0 <= value < math.inf:
        raise InvalidInputError(f"{name} must be a finite number >= 0; got {name} = {value!r}")
    return float(value)


def _check_finite(name: str, value) -> float:
    if isinstance(value, bool) or not isinstance(value, numbers.Real) or not math.isfinite(value):
        raise InvalidInputError(f"{name} must be a finite number; got {name} = {value!r}")
    return float(value)


def _check_probability(p) -> float:
    if isinstance(p, bool) or not isinstance(p, numbers.Real) or not (0.0 <= p <= 1.0):
        raise InvalidInputError(
            f"p (the probability of the out-of-sample term) must be in [0, 1]; got p = {p!r}"
        )
    return float(p)


def _check_model(model, unseen: str, data: _Data, gamma: float) -> TabularMDP | None:
    if model is None:
        return None
    model = check_model(model, unseen, (data.S, data.A), "of the dataset")
    return model if model.gamma == gamma else model.replace(gamma=gamma)
