r"""The exact counterpart of each torch learner's objective, and the distances of ``crosscheck``.

A learner of :mod:`function_approx` minimizes a loss on a tabular task's data (``FA_SPEC.md``, "The
objectives, sample form"); :func:`exact_target` computes, with :mod:`exactrl`, the exact answer
of **the same objective on the same data**, and :meth:`ExactTarget.compare` measures the learned
table against it. This module imports numpy and exactrl only (never torch), so it is tested
without torch.

Notation: the data are the distinct :math:`(s_n, a_n, s'_n, r_n, \mathrm{done}_n)` with weights
:math:`w_n = \mathrm{count}_n/N`; :math:`d_n = \gamma(1-\mathrm{done}_n)`; :math:`\bar Q` is the
target copy of Q, held fixed in a gradient step (the fixed-point form); :math:`\hat P, \hat r,
\hat\pi_b` are the count-based model of :func:`exactrl.datasets.empirical_mdp`.

Offline learners (``iql``, ``eiql``, ``cql``, ``cql-im``, ``bc``): data a
:class:`~exactrl.datasets.Dataset` (or :class:`~exactrl.sampling.Transitions`, read as one-step
episodes). The expected loss at a state :math:`s` is :math:`\hat d(s)` times the per-state loss of
the exact solver on the empirical MDP with :math:`\hat\pi_b`, so the stationary point is that
solver's fixed point (the argument of :mod:`exactrl.sampled_offline`, reused here, not redone):

=========  ==================================================================================
learner    exact answer (on the empirical MDP ``emp`` of the data, discount ``mdp.gamma``)
=========  ==================================================================================
iql        ``iql(emp.mdp, emp.pi_b, tau, beta, weight_clip)``; policy: its AWR policy
eiql       ``eiql(emp.mdp, emp.pi_b, p, tau, tau_out, form="minimizer", unseen="initial",
           q_init=0)`` by default (a table whose unseen entries keep their initial value, the
           out-of-sample max over **all** feasible actions); policy: eiql's out-of-sample π
cql        ``cql(emp.mdp, emp.pi_b, alpha)``: :math:`-\infty` on unseen pairs (never compared)
cql-im     ``cql_im(emp.mdp, emp.pi_b, alpha, temp)`` (reward :math:`r + \mathrm{temp}\log
           \hat\pi_b`, the limit of the jointly trained BC network)
bc         :math:`\hat\pi_b`; its table is :math:`\log\hat\pi_b`, compared per state up to a
           constant (the logits' gauge); :math:`-\infty` on unseen pairs
=========  ==================================================================================

Conventions where the learner's loss and the exact route could differ, and how they are matched:

- **done.** The learner bootstraps :math:`d_n V(s'_n)` with :math:`d_n = 0` on done transitions;
  the empirical MDP bootstraps :math:`\gamma\hat V(s')` with :math:`s'` the terminal state
  :math:`S-1`. When the data never leave :math:`S-1` it is a state *never left*, whose value is 0
  in each of these fixed points (a zero-reward self-loop with a uniform :math:`\hat\pi_b` row;
  for CQL-IM see the next item), so the two agree. When the data do leave it (an episode
  started there, or transitions drawn from an occupancy measure, which puts mass on its
  self-loops), its value need not be 0
  (CQL's penalty, EIQL's ``q_init``), so the target is computed on the dataset with one more
  state :math:`S`, never left, into which every done transition leads instead: exactly
  :math:`d_n = 0`. ``model`` is then that :math:`(S+1)`-state empirical MDP; the tables are cut
  back to :math:`S` states.
- **States never left** (never visited, or only entered at a truncation): value 0 in the exact
  answer. A learner whose tables start at 0 never moves them (no transition starts there), so it
  agrees; a network bootstraps its own guess there, which is *not* the exact answer. For CQL-IM
  the exact solver would give them the bonus of their uniform :math:`\hat\pi_b` row,
  :math:`\mathrm{temp}\log(1/A)/(1-\gamma)`, which the learner never computes (no transition
  starts there): the target passes ``cql_im`` a one-hot row there instead (bonus 0, value 0).
- **Unseen pairs** are not compared (``support`` = the seen pairs). IQL's table there holds the
  empirical MDP's fill :math:`\gamma\hat V(s)`, EIQL's ``q_init``, CQL's and BC's
  :math:`-\infty`.
- **Targets are held.** IQL/EIQL read :math:`V(s')` in the Q loss and :math:`\bar Q` in the value
  loss without differentiating through them; CQL reads :math:`\bar Q(s')`. Differentiating the Q
  loss through :math:`V(s')` moves V away from the expectile on stochastic transitions (a
  different stationary point).
- **CQL's target** is :math:`\max_{a'}\bar Q(s', a')`: over all actions in ``FA_SPEC.md``, over
  the support in :func:`exactrl.cql.cql`. They agree in the limit (an unseen entry at a visited
  state falls without bound; at a state never left every action is in the support), but a finite
  run is closer with the max over the data's actions at :math:`s'`, as
  :func:`exactrl.sampled_offline.sampled_cql` does.

Q-REPS and REPS (``qreps``, ``reps``): data :class:`~exactrl.sampling.Transitions` (or a
Dataset), the exact answer :func:`exactrl.sampled.empirical_qreps_step` /
:func:`exactrl.sampled.sampled_reps_step` on the same transitions with the true MDP's
:math:`\gamma, \nu_0` (the :math:`(1-\gamma)\langle\nu_0, V\rangle` term is exact), the uniform
prior :math:`\pi_0` unless ``pi0`` is given, tabular features unless ``phi``/``psi`` are. These
objectives bootstrap **every** transition with :math:`\gamma`, through the terminal state, whose
value is a parameter like any other (:class:`exactrl.sampling.Transitions`). A learner must do
the same (``discount = gamma`` on every transition, ``done`` ignored): with :math:`d_n =
\gamma(1-\mathrm{done}_n)` there is **no stationary point** whenever a done transition has
weight, because the gradient summed over all entries is

.. math::

    \sum_{s,a}\frac{\partial G}{\partial Q(s,a)} = \gamma\sum_n z_n (1-\mathrm{done}_n)
        + (1-\gamma) - 1 = -\gamma \sum_{n:\,\mathrm{done}_n} z_n < 0

(:math:`z \propto w e^{\eta\Delta}`; the same sum for REPS's V), the flow leaks out at the done
transitions and Q drifts upward forever. With :math:`d = \gamma` the duals are flat along
:math:`Q + c` (:math:`V + c`), so the comparison removes the best constant shift (``gauge``
``"constant"``, whenever the features span the constants). REPS's table is the empirical backup
:math:`\overline{r + \gamma V(s')}(s,a)` (:func:`empirical_backup`, the ``Q`` of
:func:`~exactrl.sampled.sampled_reps_step`); the learner's ``q_table`` must be the same function
of its V (or pass ``learned_V``). Its policy keeps :math:`\pi_0` on states without samples.

The distances (:meth:`ExactTarget.compare`): with :math:`D = Q_{\rm learned} - Q_{\rm exact}`
on the support and :math:`c` the midpoint of its range (over all of it for ``"constant"``, per
state for ``"per-state"``, 0 for ``"none"``),

.. math::

    \text{max\_abs\_error} = \max |D - c|, \quad
    \text{rel\_error} = \frac{\text{max\_abs\_error}}{\max(1, \max|Q_{\rm exact}|)}, \quad
    \text{weighted\_error} = \frac{\sum w\,|D - c|}{\sum w},

(the midpoint is the shift minimizing the sup distance, :func:`exactrl.sampled.distance_to_exact`)
and, in the **true** MDP with exact policy evaluation, ``policy_value_gap`` :math:`=
J(\pi_{\rm exact}) - J(\pi_{\rm learned})` and ``normalized_return`` :math:`= 100\,(J(\pi_{\rm
learned}) - J(\pi_{\rm unif}))/(J^* - J(\pi_{\rm unif}))`, :math:`J = \langle\nu_0,V^\pi\rangle`.
Where :math:`J^* = J(\pi_{\rm unif})` (to roundoff) the uniform policy is optimal, every action
of every state it reaches has zero advantage, and by the performance-difference lemma every
policy is optimal: ``normalized_return`` is then 100.
"""

from __future__ import annotations

import dataclasses
import difflib
import math
from collections.abc import Mapping

import numpy as np

from exactrl import dp
from exactrl._duals import gauge_direction, safe_log
from exactrl.cql import cql, cql_im
from exactrl.datasets import Dataset, empirical_mdp
from exactrl.eiql import eiql
from exactrl.errors import InvalidInputError
from exactrl.features import check_phi, check_psi
from exactrl.iql import iql
from exactrl.mdp import TabularMDP, as_real_array
from exactrl.sampled import (
    empirical_qreps_step,
    population_empirical_qreps_step,
    sampled_reps_step,
)
from exactrl.sampling import Transitions, check_transitions

__all__ = [
    "ALGORITHMS",
    "GAUGES",
    "OFFLINE",
    "PARAMETERS",
    "ExactTarget",
    "empirical_backup",
    "exact_target",
    "identified_states",
]

#: The learners with an exact target, and the parameters each accepts (the exact solvers' names).
PARAMETERS: Mapping[str, tuple[str, ...]] = {
    "iql": ("tau", "beta", "weight_clip"),
    "eiql": ("p", "tau", "tau_out", "form", "policy", "beta", "unseen", "model", "q_init"),
    "cql": ("alpha",),
    "cql-im": ("alpha", "temp"),
    "bc": (),
    "qreps": ("eta", "alpha", "phi", "pi0"),
    "reps": ("eta", "psi", "pi0"),
}
ALGORITHMS: tuple[str, ...] = tuple(PARAMETERS)
#: The learners trained on a fixed dataset, whose target lives on its empirical MDP.
OFFLINE: tuple[str, ...] = ("iql", "eiql", "cql", "cql-im", "bc")
#: How a comparison removes the objective's flat directions.
GAUGES: tuple[str, ...] = ("none", "constant", "per-state")
#: J* - J(uniform) at or below this times max(1, |J*|) counts as zero (the uniform policy optimal).
_DEGENERATE_RTOL = 1e-10


@dataclasses.dataclass(frozen=True, eq=False)
class ExactTarget:
    r"""The exact answer of one learner's objective on one dataset (arrays read-only).

    Attributes
    ----------
    algorithm : str
        One of :data:`ALGORITHMS`.
    Q : ndarray, shape (S, A)
        The table a learner's ``q_table`` is compared with on ``support``; ``-inf`` where the
        exact answer is :math:`-\infty` (CQL's and BC's unseen pairs, REPS's unsampled pairs,
        infeasible pairs). Off the support it is whatever the exact solver holds there (module
        docstring), never compared.
    V : ndarray, shape (S,)
        The exact V (BC: :math:`\log\sum_a\hat\pi_b = 0`, unused).
    support : ndarray of bool, shape (S, A)
        The compared pairs: the seen pairs of the data.
    gauge : str
        ``"none"`` (fixed points), ``"constant"`` (Q-REPS, REPS: one shift removed) or
        ``"per-state"`` (BC: one shift per state, the logits' gauge).
    weights : ndarray, shape (S, A)
        The data distribution :math:`d(s,a)` = count/N (for ``weighted_error``).
    policy : ndarray, shape (S, A)
        The policy the exact objective extracts.
    model : TabularMDP
        The MDP the target was computed on: the empirical MDP of the data (with one more state
        when the data leave the terminal, module docstring) or, for Q-REPS/REPS, the true MDP
        (only its γ, ν0 and sizes are used).
    solution : Solution or SampledStep or None
        The exact solver's result, with its certificate (None for BC, a closed form).
    """

    algorithm: str
    Q: np.ndarray
    V: np.ndarray
    support: np.ndarray
    gauge: str
    weights: np.ndarray
    policy: np.ndarray
    model: TabularMDP
    solution: object

    def __post_init__(self) -> None:
        for name, dtype in (
            ("Q", np.float64),
            ("V", np.float64),
            ("support", bool),
            ("weights", np.float64),
            ("policy", np.float64),
        ):
            array = np.array(getattr(self, name), dtype=dtype)
            array.flags.writeable = False
            object.__setattr__(self, name, array)
        if self.gauge not in GAUGES:
            raise InvalidInputError(f"gauge must be one of {GAUGES}; got {self.gauge!r}")

    @property
    def gauge_free(self) -> bool:
        """Whether the comparison removes a shift (``gauge != "none"``)."""
        return self.gauge != "none"

    @property
    def unsupported_pairs(self) -> int:
        """Feasible pairs outside ``support`` (reported, never compared)."""
        S = self.Q.shape[0]
        return int((self.model.actions[:S] & ~self.support).sum())

    def errors(self, learned_Q: np.ndarray) -> np.ndarray:
        r""":math:`|D - c|` (S, A) on the support, 0 elsewhere (module docstring); ``inf``
        everywhere if a supported entry of either table is not finite."""
        learned_Q = _table("learned_Q", learned_Q, self.Q.shape)
        mask = self.support
        error = np.zeros(self.Q.shape)
        if not mask.any():
            return error
        with np.errstate(invalid="ignore"):
            D = np.where(mask, learned_Q - self.Q, 0.0)
        if not np.all(np.isfinite(D[mask])):
            return np.full(self.Q.shape, math.inf)
        if self.gauge == "constant":
            D = D - 0.5 * (D[mask].max() + D[mask].min())
        elif self.gauge == "per-state":
            rows = mask.any(axis=1, keepdims=True)
            high = np.where(mask, D, -np.inf).max(axis=1, keepdims=True)
            low = np.where(mask, D, np.inf).min(axis=1, keepdims=True)
            D = D - 0.5 * (np.where(rows, high, 0.0) + np.where(rows, low, 0.0))
        return np.where(mask, np.abs(D), 0.0)

    def compare(
        self,
        learned_Q: np.ndarray,
        learned_policy: np.ndarray,
        true_mdp: TabularMDP,
        learned_V: np.ndarray | None = None,
    ) -> dict[str, object]:
        r"""The distances of a learned table and policy to this target (module docstring).

        Parameters
        ----------
        learned_Q : array_like, shape (S, A)
            The learner's ``q_table`` (BC: its logits, or log-probabilities; REPS:
            :func:`empirical_backup` of its V).
        learned_policy : array_like, shape (S, A)
            Row-stochastic, no mass on an infeasible pair.
        true_mdp : TabularMDP
            The MDP the data come from (S, A as the target); the policies are evaluated there.
        learned_V : array_like, shape (S,), optional
            Adds ``max_abs_error_V`` on the states with a supported pair, under the same gauge
            (one constant for ``"constant"``; not for ``"per-state"``).

        Returns
        -------
        dict
            ``max_abs_error``, ``rel_error``, ``weighted_error``, ``policy_value_gap``,
            ``normalized_return``, ``unsupported_pairs`` (int), ``exact_policy_value``,
            ``learned_policy_value``, ``optimal_value``, ``uniform_value`` (floats),
            ``support`` (bool array), ``exact_Q``, ``learned_Q`` (float arrays, ``-inf`` kept:
            turning it into JSON ``null`` is the CLI's job), and ``max_abs_error_V`` when
            ``learned_V`` is given.

        Examples
        --------
        A BC target on a one-state MDP: logits shifted by a constant are exact.

        >>> from exactrl import TabularMDP
        >>> from exactrl.datasets import Dataset
        >>> mdp = TabularMDP(P=np.ones((1, 2, 1)), r=[[0.0, 1.0]], gamma=0.5)
        >>> data = Dataset(s=[0, 0, 0, 0], a=[0, 1, 1, 1], r=[0, 1, 1, 1], s_next=[0] * 4,
        ...                done=[False] * 4, episode=[0] * 4, num_states=1, num_actions=2)
        >>> target = exact_target("bc", {}, mdp, data)
        >>> target.policy.tolist()
        [[0.25, 0.75]]
        >>> out = target.compare(np.log([[0.25, 0.75]]) + 3.0, target.policy, mdp)
        >>> out["max_abs_error"] < 1e-15, abs(out["policy_value_gap"]) < 1e-12
        (True, True)
        """
        S, A = self.Q.shape
        if not isinstance(true_mdp, TabularMDP) or (true_mdp.num_states, true_mdp.num_actions) != (
            S,
            A,
        ):
            raise InvalidInputError(
                f"true_mdp must be the TabularMDP the data come from, (S, A) = ({S}, {A}); got "
                f"{getattr(true_mdp, 'describe', lambda: type(true_mdp).__name__)()}"
            )
        learned_Q = _table("learned_Q", learned_Q, (S, A))
        learned_policy = _table("learned_policy", learned_policy, (S, A))
        error = self.errors(learned_Q)
        mask = self.support
        max_abs = float(error.max(initial=0.0))
        finite = np.where(mask & np.isfinite(self.Q), np.abs(self.Q), 0.0)
        scale = max(1.0, float(finite.max(initial=0.0)))
        mass = float(self.weights[mask].sum())
        if not np.all(np.isfinite(error)):
            weighted = math.inf
        else:
            weighted = float((self.weights * error)[mask].sum() / mass) if mass > 0 else 0.0
        exact_value = dp.policy_value(true_mdp, self.policy)
        learned_value = dp.policy_value(true_mdp, learned_policy)
        uniform_value = dp.policy_value(true_mdp, true_mdp.uniform_policy())
        optimal_value = dp.policy_value(true_mdp, dp.policy_iteration(true_mdp).policy)
        span = optimal_value - uniform_value
        if span <= _DEGENERATE_RTOL * max(1.0, abs(optimal_value)):
            normalized = 100.0  # the uniform policy is optimal, hence every policy (docstring)
        else:
            normalized = 100.0 * (learned_value - uniform_value) / span
        out: dict[str, object] = {
            "max_abs_error": max_abs,
            "rel_error": max_abs / scale,
            "weighted_error": weighted,
            "policy_value_gap": exact_value - learned_value,
            "normalized_return": normalized,
            "unsupported_pairs": self.unsupported_pairs,
            "exact_policy_value": exact_value,
            "learned_policy_value": learned_value,
            "optimal_value": optimal_value,
            "uniform_value": uniform_value,
            "support": mask.copy(),
            "exact_Q": self.Q.copy(),
            "learned_Q": learned_Q,
        }
        if learned_V is not None:
            out["max_abs_error_V"] = self._value_error(_table("learned_V", learned_V, (S,)))
        return out

    def _value_error(self, learned_V: np.ndarray) -> float:
        states = self.support.any(axis=1)
        if not states.any():
            return 0.0
        D = learned_V[states] - self.V[states]
        if not np.all(np.isfinite(D)):
            return math.inf
        if self.gauge == "constant":
            return 0.5 * float(D.max() - D.min())
        return float(np.abs(D).max())


def _table(name: str, value, shape: tuple[int, ...]) -> np.ndarray:
    array = np.array(as_real_array(name, value))  # a copy: the caller's table is never aliased
    if array.shape != shape:
        raise InvalidInputError(f"{name} must have shape {shape}; got {array.shape}")
    if np.isnan(array).any():
        raise InvalidInputError(f"{name} must not hold NaN (a diverged run?)")
    return array


# --------------------------------------------------------------------------------------------
# the data
# --------------------------------------------------------------------------------------------


def _as_dataset(data, mdp: TabularMDP) -> Dataset:
    """A Dataset (Transitions become one-step episodes), checked against the sizes of ``mdp``."""
    S, A = mdp.num_states, mdp.num_actions
    if isinstance(data, Transitions):
        data = check_transitions(data, mdp)
        data = Dataset(
            s=data.s,
            a=data.a,
            r=data.r,
            s_next=data.s_next,
            done=data.done,
            episode=np.arange(len(data)),
            num_states=S,
            num_actions=A,
        )
    elif not isinstance(data, Dataset):
        raise InvalidInputError(
            "data must be an exactrl.datasets.Dataset or exactrl.sampling.Transitions; got "
            f"{type(data).__name__}"
        )
    if (data.num_states, data.num_actions) != (S, A):
        raise InvalidInputError(
            f"the data have S = {data.num_states}, A = {data.num_actions}, but the MDP has "
            f"S = {S}, A = {A}; pass the MDP the data come from"
        )
    if len(data) == 0:
        raise InvalidInputError("the data must hold at least one transition; got N = 0")
    return data


def _as_transitions(data, mdp: TabularMDP) -> Transitions:
    if isinstance(data, Dataset):
        data = _as_dataset(data, mdp)
        data = Transitions(s=data.s, a=data.a, r=data.r, s_next=data.s_next, done=data.done)
    elif not isinstance(data, Transitions):
        raise InvalidInputError(
            "data must be exactrl.sampling.Transitions or an exactrl.datasets.Dataset; got "
            f"{type(data).__name__}"
        )
    return check_transitions(data, mdp)


def _leaves_terminal(data: Dataset) -> bool:
    """Done transitions exist and the terminal S - 1 has transitions out of it."""
    return bool(data.done.any() and np.any(data.s == data.num_states - 1))


def _absorbed(data: Dataset) -> Dataset:
    """The dataset with a fresh state S, never left, that every done transition enters."""
    S = data.num_states
    return Dataset(
        s=data.s,
        a=data.a,
        r=data.r,
        s_next=np.where(data.done, S, data.s_next),
        done=data.done,
        episode=data.episode,
        num_states=S + 1,
        num_actions=data.num_actions,
    )


def _pair_weights(s: np.ndarray, a: np.ndarray, S: int, A: int) -> np.ndarray:
    counts = np.bincount(s * A + a, minlength=S * A).reshape(S, A)
    return counts / counts.sum()


def empirical_backup(V: np.ndarray, data, mdp: TabularMDP) -> np.ndarray:
    r"""The empirical backup of a state-value table: REPS's Q table.

    .. math::

        Q(s, a) = \frac{1}{n(s,a)}\sum_{n:\,(s_n,a_n)=(s,a)} \big(r_n + \gamma V(s'_n)\big)
        \quad (n(s,a) > 0), \qquad -\infty \text{ otherwise},

    every transition bootstrapped with γ (the REPS convention, module docstring). On the exact
    V it is the ``Q`` of :func:`exactrl.sampled.sampled_reps_step`.

    Parameters
    ----------
    V : array_like, shape (S,)
    data : Transitions or Dataset
    mdp : TabularMDP
        Supplies γ and the sizes.

    Returns
    -------
    ndarray, shape (S, A)

    Examples
    --------
    >>> from exactrl import TabularMDP
    >>> mdp = TabularMDP(P=np.full((2, 1, 2), 0.5), r=[[1.0], [0.0]], gamma=0.5)
    >>> batch = Transitions(s=[0, 0], a=[0, 0], r=[1.0, 1.0], s_next=[0, 1], done=[False] * 2)
    >>> empirical_backup([2.0, 4.0], batch, mdp).tolist()
    [[2.5], [-inf]]
    """
    batch = _as_transitions(data, mdp)
    S, A = mdp.num_states, mdp.num_actions
    V = _table("V", V, (S,))
    pair = batch.s * A + batch.a
    counts = np.bincount(pair, minlength=S * A)
    sums = np.bincount(pair, weights=batch.r + mdp.gamma * V[batch.s_next], minlength=S * A)
    mean = np.divide(sums, counts, out=np.full(S * A, -np.inf), where=counts > 0)
    return mean.reshape(S, A)


# --------------------------------------------------------------------------------------------
# the targets
# --------------------------------------------------------------------------------------------


def identified_states(s: np.ndarray, s_next: np.ndarray, nu0: np.ndarray) -> np.ndarray:
    r"""The states whose V the empirical REPS dual of the transitions ``(s, s_next)`` determines
    (up to the gauge).

    The largest set :math:`\mathcal I` of sampled sources in which every state has a sampled
    successor in :math:`\mathcal I` (a sampled cycle ahead), restricted to the states reached
    from :math:`\operatorname{supp}\nu_0` along sampled transitions inside it. Elsewhere V runs
    off to :math:`\pm\infty` (module docstring).

    Parameters
    ----------
    s, s_next : ndarray of int, shape (N,)
        The sampled transitions' states and next states.
    nu0 : ndarray, shape (S,)
        The start distribution.

    Returns
    -------
    ndarray of bool, shape (S,)

    Examples
    --------
    0 -> 1 -> 1 (a cycle), 0 -> 2 (never left: V(2) -> -inf), 3 -> 1 (never reached: V(3) ->
    +inf):

    >>> s, s_next = np.array([0, 1, 0, 3]), np.array([1, 1, 2, 1])
    >>> identified_states(s, s_next, np.eye(4)[0]).tolist()
    [True, True, False, False]
    """
    S = len(nu0)
    s, s_next = np.asarray(s), np.asarray(s_next)
    alive = np.bincount(s, minlength=S) > 0
    while True:  # drop sources with no sampled successor left in the set, to the fixed point
        keep = np.zeros(S, dtype=bool)
        np.logical_or.at(keep, s, alive[s_next] & alive[s])
        if np.array_equal(keep, alive):
            break
        alive = keep
    reached = (np.asarray(nu0) > 0) & alive
    while True:
        grown = reached.copy()
        grown[s_next[reached[s] & alive[s_next]]] = True
        if np.array_equal(grown, reached):
            return reached
        reached = grown


def _check_params(algorithm, params) -> dict[str, object]:
    if not isinstance(algorithm, str) or algorithm not in PARAMETERS:
        close = difflib.get_close_matches(str(algorithm), ALGORITHMS, n=1)
        hint = f"did you mean {close[0]!r}? " if close else ""
        raise InvalidInputError(
            f"no exact target for algorithm {algorithm!r}; {hint}valid: {', '.join(ALGORITHMS)}"
        )
    if params is None:
        return {}
    if not isinstance(params, Mapping):
        raise InvalidInputError(
            f"params must be a mapping of parameter names to values; got {type(params).__name__}"
        )
    valid = PARAMETERS[algorithm]
    for key in params:
        if key not in valid:
            close = difflib.get_close_matches(str(key), valid, n=1)
            hint = f"did you mean {close[0]!r}? " if close else ""
            listed = ", ".join(valid) or "none"
            raise InvalidInputError(
                f"{algorithm} takes no parameter {key!r}; {hint}valid: {listed}"
            )
    return dict(params)


def exact_target(
    algorithm: str,
    params: Mapping[str, object] | None,
    mdp: TabularMDP,
    data: Dataset | Transitions | None,
) -> ExactTarget:
    r"""The exact answer of a learner's objective on its data (module docstring).

    Parameters
    ----------
    algorithm : str
        One of :data:`ALGORITHMS`: ``iql, eiql, cql, cql-im, bc, qreps, reps``.
    params : mapping
        The objective's parameters under the exact solvers' names (:data:`PARAMETERS`); those
        left out take the exact solver's default, except EIQL's ``unseen`` (``"initial"``,
        what a table trained from 0 does). EIQL's ``form`` may only be ``"minimizer"`` (what
        the loss converges to). ``phi`` (S*A, m) / ``psi`` (S, k): linear features for Q-REPS /
        REPS (e.g. :func:`exactrl.features.gridmaze_coarse`); ``pi0`` (S, A): Q-REPS's prior,
        REPS's policy on states without samples (uniform by default).
    mdp : TabularMDP
        The true MDP the data come from (γ, ν0, sizes, feasible actions).
    data : Dataset or Transitions or None
        The learner's data (episodes, or i.i.d. transitions for Q-REPS/REPS). ``None`` for
        ``qreps`` only: the population limit
        (:func:`exactrl.sampled.population_empirical_qreps_step`), the data being every
        :math:`(s, a, s')` with weight :math:`p_0(s,a)P(s'\mid s,a)`,
        :math:`p_0` the occupancy measure of :math:`\pi_0` (``support`` is :math:`p_0 > 0`).

    Returns
    -------
    ExactTarget

    Raises
    ------
    InvalidInputError
        For an unknown algorithm or parameter, data that do not fit ``mdp``, or a parameter the
        exact solver rejects (e.g. tabular Q-REPS data without every pair of a state they reach:
        no minimizer).
    UnsupportedDiscountError
        If ``mdp.gamma >= 1``.

    Examples
    --------
    >>> from exactrl import envs
    >>> from exactrl.datasets import dataset_from_spec
    >>> mdp = envs.make("nchain:gamma=0.9")
    >>> data = dataset_from_spec(mdp, "uniform,episodes=5,horizon=20,seed=0")
    >>> target = exact_target("iql", {"tau": 0.7}, mdp, data)
    >>> target.gauge, int(target.support.sum()), target.solution.status
    ('none', 8, 'optimal')
    """
    params = _check_params(algorithm, params)
    if not isinstance(mdp, TabularMDP):
        raise InvalidInputError(f"mdp must be a TabularMDP; got {type(mdp).__name__}")
    if data is None and algorithm != "qreps":
        raise InvalidInputError(
            f"{algorithm} needs data (a Dataset or Transitions); only qreps has a population "
            "target (data=None)"
        )
    if algorithm in OFFLINE:
        return _offline(algorithm, params, mdp, _as_dataset(data, mdp))
    S, A = mdp.num_states, mdp.num_actions
    pi0 = params.pop("pi0", None)
    if algorithm == "qreps":
        phi = params.pop("phi", None)
        log_pi0 = None if pi0 is None else safe_log(_table("pi0", pi0, (S, A)))
        if data is None:  # the N -> infinity limit: every (s, a, s') weighted p0(s,a) P(s'|s,a)
            step = population_empirical_qreps_step(mdp, phi=phi, log_pi0=log_pi0, **params)
            weights = dp.occupancy_measure(mdp, mdp.uniform_policy() if pi0 is None else pi0)
        else:
            batch = _as_transitions(data, mdp)
            weights = _pair_weights(batch.s, batch.a, S, A)
            step = empirical_qreps_step(batch, mdp, phi=phi, log_pi0=log_pi0, **params)
        features, rows = (None if phi is None else check_phi(phi, mdp)), S * A
    else:
        batch = _as_transitions(data, mdp)
        weights = _pair_weights(batch.s, batch.a, S, A)
        psi = params.pop("psi", None)
        step = sampled_reps_step(batch, mdp, psi=psi, policy=pi0, **params)
        features, rows = (None if psi is None else check_psi(psi, mdp)), S
        if psi is None:  # tabular: compared where the empirical dual determines V(s) and the
            # backup r + γV(s') of every sampled successor (identified_states)
            identified = identified_states(batch.s, batch.s_next, mdp.nu0)
            determined = identified[:, None] & np.ones((S, A), dtype=bool)
            np.logical_and.at(determined, (batch.s, batch.a), identified[batch.s_next])
            weights = np.where(determined, weights, 0.0)
    gauge = "none" if gauge_direction(features, rows) is None else "constant"
    return ExactTarget(
        algorithm=algorithm,
        Q=step.Q,
        V=step.V,
        support=weights > 0,
        gauge=gauge,
        weights=weights,
        policy=step.policy,
        model=mdp,
        solution=step,
    )


def _offline(algorithm: str, params: dict, mdp: TabularMDP, data: Dataset) -> ExactTarget:
    S, A = mdp.num_states, mdp.num_actions
    absorbed = _leaves_terminal(data)
    nu0, actions = mdp.nu0, mdp.actions
    if absorbed:
        if params.get("model") is not None:
            raise InvalidInputError(
                "eiql with unseen='model' and a model is not supported on data that leave the "
                "terminal state (the target adds a state for the done transitions); drop "
                "model= or the transitions out of the terminal state"
            )
        data = _absorbed(data)
        nu0 = np.append(nu0, 0.0)
        actions = np.vstack([actions, np.ones((1, A), dtype=bool)])
    emp = empirical_mdp(
        data, gamma=mdp.gamma, nu0=nu0, actions=actions if mdp.has_infeasible else None
    )
    if algorithm == "iql":
        solution = iql(emp.mdp, emp.pi_b, **params)
        Q, V, policy = solution.Q, solution.V, solution.policy
    elif algorithm == "eiql":
        form = params.pop("form", "minimizer")
        if form != "minimizer":
            raise InvalidInputError(
                f"eiql's learner converges to the minimizer of its expected loss; form must be "
                f"'minimizer', got form = {form!r}"
            )
        params.setdefault("unseen", "initial")
        solution = eiql(emp.mdp, emp.pi_b, form="minimizer", **params)
        Q, V, policy = solution.Q, solution.V, solution.policy
    elif algorithm == "cql":
        solution = cql(emp.mdp, emp.pi_b, **params)
        Q, V, policy = solution.Q, solution.V, solution.policy
    elif algorithm == "cql-im":
        # A state never left has a uniform pi_b row, whose bonus temp * log(1/A) would give it
        # the value temp * log(1/A) / (1 - gamma); the learner never computes a bonus there (no
        # transition starts there) and keeps its value at 0. A one-hot row on the first
        # feasible action has bonus 0 and value 0, and the same greedy action (ties go low).
        pi_b = np.array(emp.pi_b)
        never = ~emp.left
        pi_b[never] = 0.0
        pi_b[never, np.argmax(emp.mdp.actions[never], axis=1)] = 1.0
        solution = cql_im(emp.mdp, pi_b, **params)
        Q, V, policy = solution.Q, solution.V, solution.policy
    else:  # bc: the maximum-likelihood policy, a closed form
        solution = None
        policy = np.asarray(emp.pi_b)
        Q, V = safe_log(policy), np.zeros(policy.shape[0])
    return ExactTarget(
        algorithm=algorithm,
        Q=Q[:S],
        V=V[:S],
        support=emp.seen[:S],
        gauge="per-state" if algorithm == "bc" else "none",
        weights=(emp.counts / len(data))[:S],
        policy=policy[:S],
        model=emp.mdp,
        solution=solution,
    )
