r"""Transitions sampled from a tabular MDP: the data the sampled (stochastic) algorithms see.

A batch of ``N`` transitions :math:`\xi_n = (s_n, a_n, r_n, s'_n)` is drawn i.i.d. from a
state-action distribution :math:`p` (usually an occupancy measure,
:func:`exactrl.dp.occupancy_measure`) and the MDP's kernel,

.. math::

    (s_n, a_n) \sim p, \qquad s'_n \sim P(\cdot \mid s_n, a_n), \qquad
    r_n = \begin{cases} R(s_n, a_n, s'_n) & \text{if the MDP keeps } R, \\
                        r(s_n, a_n) & \text{otherwise,} \end{cases}

and ``done[n]`` says whether :math:`s'_n` is the MDP's terminal state
(:func:`exactrl.envs.terminal_state`). Sampling from the normalized discounted occupancy measure
is the i.i.d. idealization of "run :math:`\pi` and collect transitions" used in the analysis of
Q-REPS (Bas-Serrano et al. 2021, §5): every transition is an independent draw, so sample means
have exactly the :math:`1/\sqrt N` fluctuations the tests check.

Both draws are inverse-CDF lookups, vectorized over the batch: one ``searchsorted`` into the
cumulative sum of ``p``, one into the cumulative sum of the CSR data of ``P`` (each row's
entries are contiguous: the row of :math:`(s, a)` is ``indptr[s*A + a] : indptr[s*A + a + 1]``).
Entries that are stored but zero (``nchain:slip=0`` keeps them) are never drawn.

References
----------
J. Bas-Serrano, S. Curi, A. Krause, G. Neu, "Logistic Q-learning", AISTATS 2021, §5.
"""

from __future__ import annotations

import dataclasses

import numpy as np

from exactrl.envs import terminal_state
from exactrl.errors import InvalidInputError
from exactrl.mdp import PROBABILITY_ATOL, TabularMDP

__all__ = ["Transitions", "check_transitions", "sample_transitions"]


def _readonly(array: np.ndarray) -> np.ndarray:
    array.flags.writeable = False
    return array


@dataclasses.dataclass(frozen=True, eq=False)
class Transitions:
    """A batch of ``N`` transitions, one entry per sample (arrays are read-only).

    Attributes
    ----------
    s : ndarray of int64, shape (N,)
        States :math:`s_n`.
    a : ndarray of int64, shape (N,)
        Actions :math:`a_n`.
    r : ndarray of float64, shape (N,)
        Rewards :math:`r_n`.
    s_next : ndarray of int64, shape (N,)
        Next states :math:`s'_n`.
    done : ndarray of bool, shape (N,)
        Whether :math:`s'_n` is the terminal state. The terminal state of an exactrl MDP is an
        explicit absorbing, zero-reward state, so the Bellman errors of :mod:`exactrl.sampled`
        bootstrap through it like through any other state (its value is a parameter of the
        model, as in the exact objectives); ``done`` is recorded for users and adapters.

    Examples
    --------
    >>> batch = Transitions(s=[0, 1], a=[1, 0], r=[0.5, 1.0], s_next=[1, 1], done=[False, True])
    >>> len(batch), batch.s.dtype, batch.done.tolist()
    (2, dtype('int64'), [False, True])
    >>> Transitions(s=[0], a=[0, 1], r=[0.0], s_next=[0], done=[False])
    Traceback (most recent call last):
    ...
    exactrl.errors.InvalidInputError: Transitions fields must be 1-D arrays of one length N; \
got shapes s (1,), a (2,), r (1,), s_next (1,), done (1,)
    """

    s: np.ndarray
    a: np.ndarray
    r: np.ndarray
    s_next: np.ndarray
    done: np.ndarray

    def __post_init__(self) -> None:
        arrays = {
            "s": np.array(self.s, dtype=np.int64),
            "a": np.array(self.a, dtype=np.int64),
            "r": np.array(self.r, dtype=np.float64),
            "s_next": np.array(self.s_next, dtype=np.int64),
            "done": np.array(self.done, dtype=bool),
        }
        shapes = {name: value.shape for name, value in arrays.items()}
        if any(len(shape) != 1 for shape in shapes.values()) or len(set(shapes.values())) != 1:
            listed = ", ".join(f"{name} {shape}" for name, shape in shapes.items())
            raise InvalidInputError(
                f"Transitions fields must be 1-D arrays of one length N; got shapes {listed}"
            )
        if not np.all(np.isfinite(arrays["r"])):
            n = int(np.flatnonzero(~np.isfinite(arrays["r"]))[0])
            raise InvalidInputError(
                f"Transitions rewards must be finite; r[{n}] = {arrays['r'][n]}"
            )
        for name, value in arrays.items():
            object.__setattr__(self, name, _readonly(value))

    def __len__(self) -> int:
        return int(self.s.shape[0])


def check_transitions(batch: Transitions, mdp: TabularMDP) -> Transitions:
    """Check that ``batch`` is a non-empty :class:`Transitions` whose indices fit ``mdp``.

    >>> import numpy as np
    >>> from exactrl import TabularMDP
    >>> mdp = TabularMDP(P=np.ones((1, 1, 1)), r=[[1.0]], gamma=0.5)
    >>> check_transitions(Transitions(s=[0], a=[1], r=[1.0], s_next=[0], done=[False]), mdp)
    Traceback (most recent call last):
    ...
    exactrl.errors.InvalidInputError: batch.a must lie in [0, A) = [0, 1): batch.a[0] = 1
    """
    if not isinstance(batch, Transitions):
        raise InvalidInputError(
            f"batch must be a Transitions (see exactrl.sampling.sample_transitions); got "
            f"{type(batch).__name__}"
        )
    if len(batch) == 0:
        raise InvalidInputError("batch must hold at least one transition; got N = 0")
    S, A = mdp.num_states, mdp.num_actions
    for name, bound, label in (("s", S, "S"), ("a", A, "A"), ("s_next", S, "S")):
        values = getattr(batch, name)
        bad = np.flatnonzero((values < 0) | (values >= bound))
        if bad.size:
            n = int(bad[0])
            raise InvalidInputError(
                f"batch.{name} must lie in [0, {label}) = [0, {bound}): "
                f"batch.{name}[{n}] = {int(values[n])}"
            )
    return batch


def _check_distribution(p, mdp: TabularMDP) -> np.ndarray:
    S, A = mdp.num_states, mdp.num_actions
    p = np.array(p, dtype=np.float64)
    if p.shape != (S, A):
        raise InvalidInputError(f"p must have shape (S, A) = ({S}, {A}); got {p.shape}")
    bad = np.argwhere(~(p >= 0.0) | ~np.isfinite(p))
    if bad.size:
        s, a = bad[0]
        raise InvalidInputError(
            f"p must be a distribution (nonnegative, finite): violated for (s, a) = ({s}, {a}), "
            f"value = {p[s, a]}"
        )
    total = float(p.sum())
    if abs(total - 1.0) > 1e3 * PROBABILITY_ATOL:
        raise InvalidInputError(
            f"p must be a distribution over (s, a) summing to 1; sum = {total!r} "
            "(an occupancy measure from exactrl.dp.occupancy_measure is one)"
        )
    return p


def _inverse_cdf(cumulative: np.ndarray, targets: np.ndarray, last: np.ndarray) -> np.ndarray:
    """The first index ``i`` with ``cumulative[i] > target``, clipped to ``last`` (roundoff)."""
    return np.minimum(np.searchsorted(cumulative, targets, side="right"), last)


def sample_transitions(
    mdp: TabularMDP, p: np.ndarray, n: int, rng: np.random.Generator
) -> Transitions:
    r"""Draw ``n`` i.i.d. transitions: :math:`(s, a) \sim p`, :math:`s' \sim P(\cdot\mid s, a)`.

    Parameters
    ----------
    mdp : TabularMDP
    p : ndarray, shape (S, A)
        The sampling distribution over state-action pairs (sums to 1), e.g. an occupancy measure.
    n : int
        Number of transitions, at least 1.
    rng : numpy.random.Generator
        The source of randomness (seed it for reproducible batches).

    Returns
    -------
    Transitions
        With ``r = R[s, a, s']`` when ``mdp.R`` is kept, else ``r = mdp.r[s, a]``, and
        ``done = (s' == terminal_state(mdp))``.

    Notes
    -----
    The next state is found by one ``searchsorted`` into the cumulative sum of ``P``'s CSR data,
    at the target ``C[start - 1] + u * (C[end - 1] - C[start - 1])`` of the row ``start:end``
    (``u`` uniform on [0, 1)); the first entry whose cumulative sum exceeds the target lies in
    the row and has positive probability, so stored zeros are never drawn. The resolution of the
    global cumulative sum is about ``nnz(P)`` units in the last place, ~1e-10 for 10^6 entries.

    Examples
    --------
    >>> import numpy as np
    >>> from exactrl import envs
    >>> mdp = envs.make("nchain:slip=0")
    >>> p = np.zeros((5, 2)); p[4, 0] = 1.0  # always forward at the end of the chain
    >>> batch = sample_transitions(mdp, p, 3, np.random.default_rng(0))
    >>> batch.s_next.tolist(), batch.r.tolist()
    ([4, 4, 4], [10.0, 10.0, 10.0])
    """
    if not isinstance(rng, np.random.Generator):
        raise InvalidInputError(
            f"rng must be a numpy.random.Generator (np.random.default_rng(seed)); got {rng!r}"
        )
    if isinstance(n, bool) or not isinstance(n, int | np.integer) or n < 1:
        raise InvalidInputError(f"n must be an integer >= 1; got n = {n!r}")
    p = _check_distribution(p, mdp)
    S, A = mdp.num_states, mdp.num_actions

    # (s, a) ~ p by inverse CDF over the flat index s*A + a.
    weights = p.ravel()
    cumulative = np.cumsum(weights)
    last_pair = int(np.flatnonzero(weights > 0.0)[-1])
    pairs = _inverse_cdf(cumulative, rng.random(n) * cumulative[-1], last_pair)

    # s' ~ P(. | s, a): inverse CDF inside each CSR row, with one global cumulative sum.
    P = mdp.P
    C = np.cumsum(P.data)
    start, end = P.indptr[pairs], P.indptr[pairs + 1]
    before = np.where(start > 0, C[np.maximum(start - 1, 0)], 0.0)
    targets = before + rng.random(n) * (C[end - 1] - before)
    entries = _inverse_cdf(C, targets, _last_positive(P)[pairs])
    s_next = P.indices[entries]

    s, a = np.divmod(pairs, A)
    if mdp.R is None:
        r = mdp.r[s, a]
    else:
        r = _lookup(mdp.R, pairs, s_next, S)
    terminal = terminal_state(mdp)
    done = np.zeros(n, dtype=bool) if terminal is None else s_next == terminal
    return Transitions(s=s, a=a, r=r, s_next=s_next, done=done)


def _last_positive(P) -> np.ndarray:
    """For each CSR row, the index (into ``P.data``) of its last entry with positive value."""
    # Every row sums to one, so it is non-empty and holds a positive entry.
    index = np.where(P.data > 0.0, np.arange(P.data.size), -1)
    return np.maximum.reduceat(index, P.indptr[:-1])


def _lookup(M, rows: np.ndarray, cols: np.ndarray, num_cols: int) -> np.ndarray:
    """``M[rows, cols]`` of a CSR matrix with sorted indices, vectorized (zero where not stored)."""
    keys = np.repeat(np.arange(M.shape[0], dtype=np.int64), np.diff(M.indptr)) * num_cols
    keys += M.indices
    query = rows.astype(np.int64) * num_cols + cols
    where = np.minimum(np.searchsorted(keys, query), max(keys.size - 1, 0))
    if keys.size == 0:
        return np.zeros(query.shape)
    return np.where(keys[where] == query, M.data[where], 0.0)
