r"""Gauss-Seidel modified policy iteration, compiled with numba, with a certified answer.

Value iteration and Jacobi-style policy evaluation update every state from the *old* values, so
on a maze information moves one cell per sweep. Gauss-Seidel updates states in place, in an order,
so a state processed after its successors sees their new values within the same sweep: ordered
outward from the goal, one sweep carries the goal's value across the whole maze.

The sweeps
----------
Write :math:`q_a(s) = r(s,a) + \gamma \sum_{s'} P(s' \mid s,a) V(s')` and split off the self-loop
:math:`p_a = P(s \mid s, a)`. Solving :math:`x = \max_a\, r(s,a) + \gamma p_a x + \gamma
\sum_{s' \ne s} P(s' \mid s,a) V(s')` for the unknown :math:`x = V(s)` gives

.. math::

    V(s) \leftarrow \max_a \frac{r(s,a) + \gamma \sum_{s' \ne s} P(s' \mid s,a)\, V(s')}
                              {1 - \gamma p_a}

(the fixed point of a maximum of affine maps with slopes below one is the maximum of their fixed
points), Puterman (1994), §6.3.3. One *Bellman sweep* applies this to every state in the sweep
order, in place, and records the greedy action :math:`\pi(s)`; a *policy sweep* applies it with the
single action :math:`\pi(s)` (Gauss-Seidel for :math:`(I - \gamma P_\pi) V = r_\pi`). An outer
iteration is one Bellman sweep followed by ``m`` policy sweeps: modified policy iteration with
Gauss-Seidel evaluation (Puterman §6.5, §6.3.3). Both sweeps are monotone
:math:`\gamma`-contractions in the sup norm with fixed point :math:`V^*` (for the Bellman
sweep) and :math:`V^\pi`.

The order
---------
:func:`sweep_order` sorts states by breadth-first distance, on the *reverse* transition graph
(:math:`s' \to s` whenever :math:`P(s' \mid s, a) > 0` for some a), from the absorbing states and
the states with the largest reward; states that reach none of them keep their natural order at the
end. The kernel is relabelled once into that order so that the sweeps stream through memory.

From :data:`GAUSS_SEIDEL_PARALLEL_MIN_STATES` states on, the sweeps run in :func:`threads`
contiguous blocks of that order at the same time, each Gauss-Seidel within its block. An entry of
P whose column lies in another block reads a *ghost* copy of that value, refreshed before every
sweep (:func:`_ghost_columns`): across blocks the sweep is a Jacobi one, no block reads what
another writes, and the iterates are deterministic for a given number of blocks (they differ
between numbers of blocks, within the certificate). Each state's update still sees values at
least as large as at the start of the sweep, so the monotonicity and the stopping estimate below
hold as they are.

Shallow MDPs and Jacobi sweeps
------------------------------
Where the largest BFS distance (the *depth*) is below :math:`1/(1-\gamma)`, Jacobi sweeps run
instead (see :func:`gauss_seidel_mpi`). A bottom-up BFS probe on the forward graph (level l: the
unvisited states with a successor at level l - 1) finds the depth of such fast-mixing MDPs in a few
streaming passes, without building the reverse graph; it gives up when the frontier grows slowly
(a maze) or after :data:`PROBE_LEVELS` levels, and then the full BFS decides.

A Jacobi iteration is one Bellman step :math:`TV` followed by an evaluation of its greedy policy
by Jacobi applications :math:`V \leftarrow r_\pi + \gamma P_\pi V`, each computing
:math:`\operatorname{span}(T_\pi V - V)` on the way. Three things keep the work small:

- *Action elimination* (Puterman §6.7.2). With :math:`\delta = TV - V`, the bounds
  :math:`V^* \le V + \max\delta/(1-\gamma)` and :math:`V^* \ge TV + \gamma\min\delta/(1-\gamma)`
  give :math:`Q^*(s,a) < V^*(s)` for every pair whose gap :math:`TV(s) - Q_V(s,a)` exceeds
  :math:`\gamma\operatorname{span}\delta/(1-\gamma)`: such a pair is optimal for no V* and is
  skipped by every later Bellman step (the restricted MDP has the same V*, so the argument
  repeats). The certificate is always computed with every action; if it fails where the span
  test passed (only by rounding), every action is brought back. From
  :data:`ELIMINATION_MIN_STATES` states on: on smaller MDPs the kernel's arrays stay in the
  cache, a step over every pair is cheap, and the bookkeeping of the tests cost more than the
  eliminated pairs saved.
- *Adaptive evaluation depth*: while the greedy policy still changes, its evaluation stops once
  :math:`\operatorname{span}(T_\pi V - V) \le` :data:`_EVALUATION_KAPPA` times
  :math:`\operatorname{span}(TV - V)` (evaluating a policy that the next step replaces to the
  final accuracy is wasted); once the policy is unchanged, at the target, which
  :math:`\operatorname{span}(TV - V)` then also meets while π stays greedy. At most
  :data:`JACOBI_POLICY_SWEEPS` applications.
- *Cheap steps*: the greedy policy's rows are kept in per-state slots and copied only where the
  action changed; a state left with one action, its greedy one, reads that row from its slot;
  while nothing is eliminated or kept for a test, a lean all-pairs kernel without the per-pair
  bookkeeping runs; the kernels read indices as unsigned integers; from
  :data:`PARALLEL_MIN_STATES` states on they run in :func:`threads` threads over contiguous
  ranges of states (each state's arithmetic is the same in any split, so the answer does not
  depend on the number of threads).

Stopping and the certificate
----------------------------
The iteration starts from :math:`V_0 = \min_{s,a} r(s,a) / (1-\gamma)` (the minimum over the
feasible pairs), so :math:`T V_0 \ge V_0`
and all iterates increase monotonically to :math:`V^*` (Puterman Thm. 6.5.5). Then the change of
the Gauss-Seidel Bellman sweep bounds the Jacobi residual from above,
:math:`\|T_{\mathrm{GS}} V - V\|_\infty \ge \|T V - V\|_\infty` (each state's update sees values at
least as large), which makes it a cheap stopping estimate. When the estimate says the tolerance is
met, the answer is *verified* with the Jacobi certificate :func:`exactrl.dp.certify` computed from
the returned V by one vectorized backup, independent of the sweeps' bookkeeping; if it is not met
the sweeps continue. With :math:`\delta = TV - V`, monotonicity gives
:math:`V + \min\delta/(1-\gamma) \le V^* \le V + \max\delta/(1-\gamma)`, so the midpoint shift

.. math::

    V \leftarrow V + \frac{\min \delta + \max \delta}{2(1-\gamma)}
    \qquad\text{has}\qquad T V - V = \delta - \tfrac{\min\delta + \max\delta}{2},
    \quad \|TV - V\|_\infty = \tfrac{\operatorname{span}\delta}{2},

which halves the certified bound when :math:`\delta \ge 0`; it is applied and certified again, and
kept only if its certificate is smaller.

Infeasible actions
------------------
An infeasible pair has :math:`r = -\infty` (:mod:`exactrl.mdp`), which the relabelling keeps
(it only multiplies by :math:`1/(1 - \gamma p_a) > 0`): its candidate value in a Bellman sweep
is :math:`-\infty` while V is finite, and the strict comparison of the row maximum keeps a
feasible action, whose value is finite, so the greedy policy, and with it every policy sweep, uses
feasible rows only. The start :math:`V_0` takes the minimum reward over the feasible pairs. The
sweep order and the depth probe read the transitions of every pair, infeasible ones included;
they only choose the order and the kind of sweep, never the answer, which is certified as above.

References
----------
M. L. Puterman, *Markov Decision Processes*, Wiley 1994, §6.3.3 (Gauss-Seidel value iteration),
§6.5 (modified policy iteration), §6.6.3 (bounds from :math:`TV - V`).
"""

from __future__ import annotations

import math
import os
import time
from collections.abc import Callable
from concurrent.futures import ThreadPoolExecutor

import numba
import numpy as np

from exactrl.dp import _row_max, certify_with_backup, finish_solution
from exactrl.errors import InvalidInputError, SolverError
from exactrl.mdp import TabularMDP, require_discounted
from exactrl.solution import Solution

__all__ = ["gauss_seidel_mpi", "sweep_order"]

#: Gauss-Seidel policy sweeps after each Bellman sweep. A policy sweep reads one row per state, a
#: Bellman sweep A rows; on a 10^6-cell maze 8 was fastest of 0, 2, 4, 8, 16 (bench/bench_dp.py).
#: Stopping the sweeps once a sweep's largest change is above 0.3, 0.5 or 0.8 times the one
#: before (adaptive depth) needed more Bellman sweeps and was slower on the mazes at γ 0.99.
POLICY_SWEEPS = 8

#: Most Jacobi policy applications after each Jacobi Bellman step (shallow MDPs, see
#: :func:`gauss_seidel_mpi`); the evaluation usually stops earlier, at its adaptive goal.
JACOBI_POLICY_SWEEPS = 50

#: While the greedy policy still changes, its evaluation stops once span(T_pi V - V) is below
#: this fraction of the Bellman step's span(TV - V): evaluating a policy that the next step
#: replaces to the final accuracy is wasted. Counted by ``python bench/dp_counts.py`` on random
#: MDPs (5 actions, 8 successors; 10^4 and 10^5 states, γ 0.9 to 0.999), in products
#: 5 x Bellman steps + policy steps: 60-76 with 0.1, within 6% of the best of 0.01, 0.03, 0.1
#: and 0.3, against 79-106 for evaluating every policy to the target (at most 10 steps).
_EVALUATION_KAPPA = 0.1

#: The relative rounding allowed in an action-elimination test (a gap must exceed the bound by
#: this much of the values' scale): far above the rounding of one row's product.
_ELIMINATION_ROUNDOFF = 1e-12

#: A Jacobi Bellman step keeps the pairs' values for the next elimination test once the last
#: test's bound is below this many times the largest possible gap (the bounds shrink by about
#: this factor per step on fast-mixing MDPs; earlier steps could not eliminate anything).
_TRACK_FACTOR = 10.0

#: Action elimination runs from this many states on (module docstring). Measured here on
#: random MDPs (5 actions, 8 successors, γ 0.9 / 0.99 / 0.999), best solve times with and
#: without it: 10^4 states 7.1 / 6.7 / 7.7 against 6.1 / 6.6 / 7.1 ms; 10^5 states 81 / 78 / 83
#: against 80 / 84 / 78 ms; 10^6 states 1.57 / 1.69 / 2.15 against 1.72 / 2.01 / 2.14 s.
ELIMINATION_MIN_STATES = 100_000

#: The Jacobi kernels (shallow MDPs) run in :func:`threads` threads from this many states on;
#: below it in the calling thread (handing work to a thread costs tens of microseconds).
PARALLEL_MIN_STATES = 20_000

#: The Gauss-Seidel sweeps (deep MDPs) run in :func:`threads` blocks from this many states on:
#: on the 8·10^5-state maze (γ 0.99) two blocks took 1.55 s against 2.50 s, on 2.9·10^5 states
#: 0.42 against 0.57 s, on 9.7·10^4 states no faster (measured once here, 2 cores).
GAUSS_SEIDEL_PARALLEL_MIN_STATES = 150_000

#: Levels of the bottom-up BFS probe that recognizes shallow MDPs without the full ordering.
PROBE_LEVELS = 12

#: The probe gives up (and the full BFS decides) once a level reaches fewer than this many times
#: the states of the level before while most states are still unreached: a frontier that grows
#: that slowly (a maze's grows linearly) will not cover the graph within a few levels.
_PROBE_GROWTH = 2

#: The span test must pass with this margin before the certificate is computed, so that rounding
#: differences between the compiled sweeps and the vectorized check do not waste a verification.
_SAFETY = 0.9

#: The Gauss-Seidel change overestimates the Jacobi residual (it accumulates along the sweep);
#: verification starts once the change is within this factor of the target, and later
#: verifications are scheduled from the observed rate of decrease.
_FIRST_CHECK_FACTOR = 100.0

#: Outer iterations without a decrease of the estimate after which the sweeps are declared stalled
#: (the tolerance lies below what float64 rounding allows for this MDP).
_STALL_ITERATIONS = 50


# The kernels index with unsigned integers (``_u``): numba compiles a negative-index wraparound
# check into every access through a signed index, which makes these memory-bound loops 1.4-3x
# slower (measured once here on a 10^5-state random MDP, 5 actions, 8 successors: the product
# P V 7.5 against 5.4 ms, copying the rows of a policy 7.3 against 2.4 ms). Unsigned and
# signed integers must not be mixed in arithmetic (numba types the result as float64), so every
# index below is converted with ``_u``.
_u = np.uint64

# The Jacobi kernels may reorder and fuse the floating-point operations of a row's product
# (LLVM's ``reassoc`` and ``contract``): then the sum over a row vectorizes, with gathers. Measured
# once here on a 10^4-state random MDP (5 actions, 8 successors): the all-pairs Bellman step
# 268 -> 229 us, the policy step 65 -> 44 us; at 10^5 4.9 -> 4.5 and 1.12 -> 1.00 ms; at 10^6
# 178 -> 155 and 38 -> 34 ms. A row's sum then differs from scipy's left-to-right one by
# rounding, and still does not depend on how the states are split between threads (each row is
# summed by the same code). The flags assume nothing about infinities or NaN: infeasible pairs
# have r = -inf, and a NaN ``pv`` asks :func:`_bellman_range` for the products. The Gauss-Seidel
# sweeps keep the plain order: on the mazes (1-3 entries a row) the flags gained nothing.
_REORDER = {"reassoc", "contract"}


# --------------------------------------------------------------------------------------------
# The ordering
# --------------------------------------------------------------------------------------------


def sweep_order(mdp: TabularMDP) -> np.ndarray:
    r"""The Gauss-Seidel sweep order: states by BFS distance to the absorbing / best-reward states.

    The distance is measured on the reverse transition graph (edge :math:`s' \to s` whenever
    :math:`P(s' \mid s, a) > 0` for some action), from the sources: the absorbing states
    (:math:`P(s \mid s, a) = 1` for every a) and the states whose best reward
    :math:`\max_a r(s, a)` is the largest. Sweeping in this order updates a state after the states
    it leads to, so values flow backwards from the goal in one sweep. States from which no source is
    reachable come last, in natural order.

    Parameters
    ----------
    mdp : TabularMDP

    Returns
    -------
    order : ndarray of int64, shape (S,)
        A permutation of ``range(S)``; ``order[k]`` is the k-th state swept.

    Examples
    --------
    A chain 0 -> 1 -> 2 paying -1 per step, 2 absorbing: the sweep starts at the goal and walks
    back.

    >>> import numpy as np
    >>> P = np.zeros((3, 1, 3)); P[0, 0, 1] = P[1, 0, 2] = P[2, 0, 2] = 1.0
    >>> sweep_order(TabularMDP(P=P, r=[[-1.0], [-1.0], [0.0]], gamma=0.9))
    array([2, 1, 0])
    """
    return _order_and_depth(mdp)[0]


def _order_and_depth(mdp: TabularMDP, is_source=None) -> tuple[np.ndarray, int]:
    """:func:`sweep_order` and the largest finite BFS distance (the depth of the MDP's graph)."""
    S, A = mdp.num_states, mdp.num_actions
    P = mdp.P
    sources = np.flatnonzero(_is_source(mdp) if is_source is None else is_source)
    # Rows s*A .. s*A+A-1 are contiguous, so indptr[::A] is the state-level graph's row pointer.
    distance = _reverse_bfs(P.indptr[::A], P.indices, P.data, sources)
    reached = distance >= 0
    # Unreached states go last, in natural order (a stable sort).
    order = np.argsort(np.where(reached, distance, S + 1), kind="stable").astype(np.int64)
    depth = int(distance.max()) if reached.any() else 0
    return order, depth


def _is_source(mdp: TabularMDP) -> np.ndarray:
    """The BFS sources of :func:`sweep_order`: absorbing states and those of the best reward."""
    P = mdp.P
    best = _row_max(mdp.r)
    return _absorbing(P.indptr, P.indices, P.data, mdp.num_actions) | (best == best.max())


def _shallow_depth(mdp: TabularMDP, is_source: np.ndarray) -> int | None:
    """The depth of :func:`sweep_order` if it is below ``1/(1-gamma)``, found by the cheap
    bottom-up probe; None when the MDP may be deep (then the full BFS decides)."""
    levels = min(PROBE_LEVELS, math.ceil(1.0 / (1.0 - mdp.gamma)))
    P = mdp.P
    state_ptr = np.ascontiguousarray(P.indptr[:: mdp.num_actions])
    n = 1 if mdp.num_states < PARALLEL_MIN_STATES else threads()
    depth = _probe_depth(state_ptr, P.indices, P.data, is_source, levels, n)
    if depth < 0 or depth * (1.0 - mdp.gamma) >= 1.0:
        return None
    return depth


@numba.njit(cache=True)
def _absorbing(indptr, indices, data, A):  # pragma: no cover - compiled
    """States with P(s | s, a) = 1 for every action (up to 1e-12). A state's scan stops at its
    first action that leaves it, so on most MDPs this reads one row per state."""
    S = (indptr.size - 1) // A
    A_ = _u(A)
    out = np.zeros(S, dtype=np.bool_)
    for s in range(_u(S)):
        absorbing = True
        for row in range(s * A_, (s + _u(1)) * A_):
            stay = 0.0
            for j in range(_u(indptr[row]), _u(indptr[row + _u(1)])):
                if _u(indices[j]) == s:
                    stay += data[j]
            if stay < 1.0 - 1e-12:
                absorbing = False
                break
        out[s] = absorbing
    return out


@numba.njit(cache=True)
def _reverse_bfs(state_ptr, indices, data, sources):  # pragma: no cover - compiled
    """BFS distances from ``sources`` along reversed edges s' -> s (P(s'|s,a) > 0); -1 if none."""
    S = state_ptr.size - 1
    # The reverse adjacency by a counting sort of the edges on their head s'.
    count = np.zeros(S + 1, dtype=np.int64)
    for j in range(indices.size):
        if data[j] > 0.0:
            count[indices[j] + 1] += 1
    for t in range(S):
        count[t + 1] += count[t]
    tails = np.empty(count[S], dtype=np.int64)
    fill = count[:S].copy()
    for s in range(S):
        for j in range(state_ptr[s], state_ptr[s + 1]):
            if data[j] > 0.0:
                tails[fill[indices[j]]] = s
                fill[indices[j]] += 1
    distance = np.full(S, -1, dtype=np.int64)
    queue = np.empty(S, dtype=np.int64)
    head = tail = 0
    for s in sources:
        distance[s] = 0
        queue[tail] = s
        tail += 1
    while head < tail:
        t = queue[head]
        head += 1
        for j in range(count[t], count[t + 1]):
            s = tails[j]
            if distance[s] < 0:
                distance[s] = distance[t] + 1
                queue[tail] = s
                tail += 1
    return distance


# --------------------------------------------------------------------------------------------
# The compiled kernels
# --------------------------------------------------------------------------------------------


@numba.njit(cache=True)
def _relabel(indptr, indices, data, r_flat, order, gamma, A, split):  # pragma: no cover
    """Rows and columns of P in sweep order; with ``split``, self-loops divided out.

    With ``split`` returns CSR arrays of the off-diagonal part scaled by ``gamma / (1 - gamma p_a)``
    and the rewards scaled by ``1 / (1 - gamma p_a)`` (the Gauss-Seidel formula above); without,
    ``gamma P`` and ``r`` unchanged (for Jacobi sweeps). States are relabelled ``k = inverse[s]``.
    """
    S = order.size
    A_ = _u(A)
    inverse = np.empty(S, dtype=np.int64)
    for k in range(_u(S)):
        inverse[_u(order[k])] = k
    new_indptr = np.zeros(S * A + 1, dtype=np.int64)
    for k in range(_u(S)):
        s = _u(order[k])
        for a in range(A_):
            row = s * A_ + a
            count = 0
            for j in range(_u(indptr[row]), _u(indptr[row + _u(1)])):
                if _u(indices[j]) != s or not split:
                    count += 1
            new_indptr[k * A_ + a + _u(1)] = count
    for i in range(_u(S * A)):
        new_indptr[i + _u(1)] += new_indptr[i]
    nnz = new_indptr[S * A]
    new_indices = np.empty(nnz, dtype=np.int32)
    new_data = np.empty(nnz, dtype=np.float64)
    new_r = np.empty(S * A, dtype=np.float64)
    for k in range(_u(S)):
        s = _u(order[k])
        for a in range(A_):
            row = s * A_ + a
            j0, j1 = _u(indptr[row]), _u(indptr[row + _u(1)])
            self_p = 0.0
            for j in range(j0, j1):
                if _u(indices[j]) == s and split:
                    self_p += data[j]
            scale = 1.0 / (1.0 - gamma * self_p)
            new_r[k * A_ + a] = r_flat[row] * scale
            out = _u(new_indptr[k * A_ + a])
            for j in range(j0, j1):
                if _u(indices[j]) != s or not split:
                    new_indices[out] = inverse[_u(indices[j])]
                    new_data[out] = gamma * data[j] * scale
                    out += _u(1)
    return new_indptr, new_indices, new_data, new_r


@numba.njit(cache=True)
def _ghost_columns(indptr, indices, A, bounds):  # pragma: no cover - compiled
    """Point every entry of P whose column lies in another block of states than its row (the
    blocks ``bounds[b] .. bounds[b + 1] - 1``) at a ghost slot ``S + g``, in place; returns the
    state each ghost copies. Blocks swept at the same time then read their own block's current
    values and the others' values as the ghosts hold them, copied before the sweep: no block
    reads what another writes, so the sweep is deterministic."""
    S = (indptr.size - 1) // A
    A_ = _u(A)
    block = np.empty(S, dtype=np.int64)
    for b in range(bounds.size - 1):
        block[bounds[b] : bounds[b + 1]] = b
    ghost = np.full(S, -1, dtype=np.int64)
    source = np.empty(S, dtype=np.int64)
    G = 0
    for k in range(_u(S)):
        for j in range(_u(indptr[k * A_]), _u(indptr[(k + _u(1)) * A_])):
            c = _u(indices[j])
            if block[c] != block[k]:
                if ghost[c] < 0:
                    ghost[c] = G
                    source[G] = c
                    G += 1
                indices[j] = S + ghost[c]
    return source[:G].copy()


@numba.njit(cache=True, inline="always")
def _row_dot(indptr, indices, data, row, V):  # pragma: no cover - compiled
    """``sum_j data[j] * V[indices[j]]`` over the CSR row ``row`` (unsigned)."""
    acc = 0.0
    for j in range(_u(indptr[row]), _u(indptr[row + _u(1)])):
        acc += data[j] * V[_u(indices[j])]
    return acc


@numba.njit(cache=True, inline="always")
def _slot_value(start, count, idx, dat, rew, V, k):  # pragma: no cover - compiled
    """``rew[k] + sum_j dat[j] * V[idx[j]]`` over state ``k``'s slotted row (:func:`_slotted_rows`):
    its greedy action's value (unsigned)."""
    value = rew[k]
    first = _u(start[k])
    for j in range(first, first + _u(count[k])):
        value += dat[j] * V[_u(idx[j])]
    return value


@numba.njit(cache=True, inline="always")
def _copy_row(indptr, indices, data, row, scale, idx, dat, fill):  # pragma: no cover - compiled
    """Append the CSR row ``row``, probabilities times ``scale``, at ``fill``; the new fill."""
    for j in range(_u(indptr[row]), _u(indptr[row + _u(1)])):
        idx[fill] = indices[j]
        dat[fill] = scale * data[j]
        fill += _u(1)
    return fill


@numba.njit(cache=True)
def _record(indptr, indices, data, r, A_, scale, policy, rows, k, a):  # pragma: no cover
    """Make ``a`` the greedy action of state ``k`` and copy its row (probabilities times
    ``scale``) and reward into the slotted ``rows`` (:func:`_slotted_rows`). Called only where
    the action changed; not inlined (inlined, it made the steps 2-3x slower, measured once here
    on a 10^5-state random MDP)."""
    start, count, idx, dat, rew = rows
    policy[k] = a
    row = k * A_ + _u(a)
    rew[k] = r[row]
    first = _u(start[k])
    count[k] = _copy_row(indptr, indices, data, row, scale, idx, dat, first) - first


@numba.njit(cache=True, nogil=True)
def _bellman_sweep(indptr, indices, data, r, A, V, policy, rows, k0, k1):  # pragma: no cover
    """One in-place Gauss-Seidel Bellman sweep over the states ``k0 .. k1 - 1``; returns max
    |change|. Records the argmax in ``policy`` and, where it changed, copies its row into the
    slotted ``rows`` (see :func:`_slotted_rows`). ``V`` may be longer than the states: its
    ghost entries (:func:`_ghost_columns`) are read, never written."""
    change = 0.0
    A_ = _u(A)
    for k in range(_u(k0), _u(k1)):
        best = -np.inf
        best_a = _u(0)
        for a in range(A_):
            row = k * A_ + a
            acc = r[row] + _row_dot(indptr, indices, data, row, V)
            if acc > best:
                best = acc
                best_a = a
        change = max(change, abs(best - V[k]))
        V[k] = best
        if policy[k] != best_a:
            _record(indptr, indices, data, r, A_, 1.0, policy, rows, k, best_a)
    return change


def _slotted_rows(indptr: np.ndarray, indices: np.ndarray, S: int, A: int) -> tuple:
    """Empty storage ``(start, count, idx, dat, rew)`` for one row per state, the greedy
    action's: state k's slot starts at ``start[k]`` and holds its longest row, so that a
    Bellman step copies only the rows of the states whose action changed (``count[k]`` entries;
    ``rew[k]`` the reward)."""
    slot = _row_max(np.diff(indptr).reshape(S, A))
    start = np.zeros(S + 1, dtype=np.int64)
    np.cumsum(slot, out=start[1:])
    size = int(start[-1])
    return (start, np.zeros(S, dtype=np.int64), np.empty(size, dtype=indices.dtype),
            np.empty(size), np.empty(S))  # fmt: skip


@numba.njit(cache=True, nogil=True)
def _policy_sweeps(start, count, idx, dat, rew, V, sweeps, k0, k1):  # pragma: no cover
    """``sweeps`` in-place Gauss-Seidel evaluation sweeps, over the states ``k0 .. k1 - 1``, of
    a policy given by its slotted rows (:func:`_slotted_rows`)."""
    for _ in range(sweeps):
        for k in range(_u(k0), _u(k1)):
            V[k] = _slot_value(start, count, idx, dat, rew, V, k)


@numba.njit(cache=True, nogil=True, fastmath=_REORDER)
def _policy_range(start, count, idx, dat, rew, V, out, k0, k1):  # pragma: no cover - compiled
    """One Jacobi application ``out = rew + P_pi V`` on the states ``k0 .. k1 - 1`` of a policy
    given by its slotted rows (probabilities already multiplied by gamma, see
    :func:`_bellman_range`); returns min and max of ``out - V`` there."""
    lo = np.inf
    hi = -np.inf
    for k in range(_u(k0), _u(k1)):
        value = _slot_value(start, count, idx, dat, rew, V, k)
        out[k] = value
        lo = min(lo, value - V[k])
        hi = max(hi, value - V[k])
    return lo, hi


@numba.njit(cache=True)
def _evaluation(start, count, idx, dat, rew, V, W, goal, steps):  # pragma: no cover - compiled
    """Up to ``steps`` applications of :func:`_policy_range` to all states, alternately from V
    into W and back, stopped once span(T_pi V - V) <= ``goal``; returns the number done (odd:
    the last values are in W)."""
    S = V.size
    for done in range(1, steps + 1):
        if done % 2:
            lo, hi = _policy_range(start, count, idx, dat, rew, V, W, 0, S)
        else:
            lo, hi = _policy_range(start, count, idx, dat, rew, W, V, 0, S)
        if hi - lo <= goal:
            return done
    return steps


@numba.njit(cache=True, nogil=True, fastmath=_REORDER)
def _bellman_all_range(
    indptr, indices, data, r, A, gamma, V, out, policy, rows, record, k0, k1
):  # pragma: no cover - compiled  # fmt: skip
    """One Jacobi Bellman step ``out[k] = max_a r + gamma P_a V`` over *every* pair of the states
    ``k0 .. k1 - 1``: the step of :func:`_bellman_range` while no pair is eliminated and no
    value is kept for a test, without its per-pair bookkeeping (which made it twice as slow,
    measured once here: 9.2 against 4.5 ms on a 10^5-state random MDP, 5 actions, 8
    successors). The same values, greedy policy, rows and returns as :func:`_bellman_range`;
    without ``record``, ``policy`` and ``rows`` are not touched (the values only)."""
    A_ = _u(A)
    lo = np.inf
    hi = -np.inf
    changed = 0
    for k in range(_u(k0), _u(k1)):
        top = -np.inf
        top_a = _u(0)
        for a in range(A_):
            row = k * A_ + a
            value = r[row] + gamma * _row_dot(indptr, indices, data, row, V)
            if value > top:
                top = value
                top_a = a
        out[k] = top
        if record and policy[k] != top_a:
            _record(indptr, indices, data, r, A_, gamma, policy, rows, k, top_a)
            changed += 1
        lo = min(lo, top - V[k])
        hi = max(hi, top - V[k])
    return lo, hi, changed, 0


@numba.njit(cache=True, nogil=True, fastmath=_REORDER)
def _bellman_range(
    indptr, indices, data, r, A, gamma, V, pv, out, policy, active, q, best, threshold, track, rows,
    k0, k1,
):  # pragma: no cover - compiled  # fmt: skip
    """One Jacobi Bellman step over the active pairs of the states ``k0 .. k1 - 1``, with the
    previous step's action elimination.

    For each state, first the pairs whose gap ``best[k] - q[row]`` at the previous step exceeds
    ``threshold`` are deactivated (action elimination, see :func:`gauss_seidel_mpi`), then
    ``out[k] = max_a r + gamma P_a V`` over the active pairs, each row's product ``P_a V`` the
    number ``pv`` where that is given (the first step's: V is constant and every row of P sums
    to one, so ``P_a V = V[0]``) and computed here where ``pv`` is NaN; a state whose only active
    pair is its greedy action's reads that row from its slot (contiguous, probabilities already
    times gamma), as a policy step does. ``q`` keeps each active pair's value and ``best`` the
    maximum, for the next step's test (only with ``track``: while the elimination bound exceeds
    every possible gap, the test is skipped). Updates the greedy ``policy`` in place and, where
    it changed, copies its row, probabilities times gamma, into the slotted ``rows``
    (:func:`_slotted_rows`). Returns min and max of ``out - V``, the number of states whose
    action changed and the number of pairs deactivated, over the range. :func:`_in_ranges` runs
    ranges in threads: each state's arithmetic is the same in any split, so the result does not
    depend on it.
    """
    start, count, idx, dat, rew = rows
    pv_given = pv == pv  # not NaN
    A_ = _u(A)
    lo = np.inf
    hi = -np.inf
    changed = 0
    dropped = 0
    for k in range(_u(k0), _u(k1)):
        base = k * A_
        survivors = 0
        last = _u(0)
        for a in range(A_):
            row = base + a
            if not active[row]:
                continue
            if best[k] - q[row] > threshold:  # threshold = inf where the last step did not track
                active[row] = False
                dropped += 1
                continue
            survivors += 1
            last = a
        top = -np.inf
        top_a = _u(0)
        if survivors == 1 and policy[k] == last:  # one action left, its row in the slot
            top = _slot_value(start, count, idx, dat, rew, V, k)
            top_a = last
            if track:
                q[base + last] = top
        elif survivors == A_ and not pv_given:  # every action left: no tests in the loop (27%
            for a in range(A_):  # faster, measured once here); q is scratch unless tracked
                row = base + a
                value = r[row] + gamma * _row_dot(indptr, indices, data, row, V)
                q[row] = value
                if value > top:
                    top = value
                    top_a = a
        else:
            for a in range(A_):
                row = base + a
                if not active[row]:
                    continue
                if pv_given:
                    value = r[row] + gamma * pv
                else:
                    value = r[row] + gamma * _row_dot(indptr, indices, data, row, V)
                if track:
                    q[row] = value
                if value > top:
                    top = value
                    top_a = a
        out[k] = top
        if track:
            best[k] = top
        if policy[k] != top_a:
            _record(indptr, indices, data, r, A_, gamma, policy, rows, k, top_a)
            changed += 1
        lo = min(lo, top - V[k])
        hi = max(hi, top - V[k])
    return lo, hi, changed, dropped


@numba.njit(cache=True, nogil=True)
def _probe_start(is_source, level, pending, sizes, k0, k1):  # pragma: no cover - compiled
    """Level 0 of :func:`_probe_depth` on the states ``k0 .. k1 - 1``: the sources get level 0,
    the others are listed in ``pending[k0:]``, their number in ``sizes[k0]``; returns the
    number of sources."""
    n = 0
    for s in range(_u(k0), _u(k1)):
        if is_source[s]:
            level[s] = 0
        else:
            pending[_u(k0) + _u(n)] = s
            n += 1
    sizes[k0] = n
    return (k1 - k0) - n


@numba.njit(cache=True, nogil=True)
def _probe_level(state_ptr, indices, data, level, pending, sizes, ell, k0, k1):  # pragma: no cover
    """Level ``ell`` of :func:`_probe_depth` for the pending states of the range ``k0 .. k1 - 1``
    (``pending[k0:k0 + sizes[k0]]``): each with a successor (P > 0) at level ``ell - 1`` gets
    level ``ell``, the others stay listed; returns the number of new states.

    Ranges run in threads at the same time: a state read here may be given level ``ell`` by
    another range meanwhile, which leaves the test ``== ell - 1`` as it was, so the levels are
    the same as in one thread."""
    first = _u(k0)
    n = sizes[k0]
    kept = 0
    for i in range(first, first + _u(n)):
        s = _u(pending[i])
        found = False
        for j in range(_u(state_ptr[s]), _u(state_ptr[s + _u(1)])):
            if level[_u(indices[j])] == ell - 1 and data[j] > 0.0:
                found = True
                break
        if found:
            level[s] = ell
        else:
            pending[first + _u(kept)] = s
            kept += 1
    sizes[k0] = kept
    return n - kept


def _probe_depth(state_ptr, indices, data, is_source, max_levels, n=1) -> int:
    """The BFS depth of :func:`sweep_order` where it is below ``max_levels``, else -1.

    A *bottom-up* BFS on the forward graph: level l takes every unvisited state with a successor
    (P > 0) at level l - 1. No reverse adjacency is built, the kernel is streamed in storage order
    and a state's scan stops at its first such successor: on fast-mixing graphs, where every state
    is reached within a few levels, this costs a few passes over the kernel; on deep graphs it
    gives up after ``max_levels`` levels. Each level runs over ``n`` ranges of states in threads
    (:func:`_in_ranges`); the depth is the same for any ``n``.
    """
    S = state_ptr.size - 1
    level = np.full(S, -1, dtype=np.int16)  # max_levels < 2**15; a small array stays in cache
    pending = np.empty(S, dtype=np.int64)
    sizes = np.zeros(S + 1, dtype=np.int64)  # sizes[k0]: the pending states of range k0 ..
    previous = sum(_in_ranges(_probe_start, (is_source, level, pending, sizes), S, n))
    left = S - previous
    for ell in range(1, max_levels + 1):
        if left == 0:
            return ell - 1
        step = (state_ptr, indices, data, level, pending, sizes, ell)
        new = sum(_in_ranges(_probe_level, step, S, n))
        left -= new
        if new == 0:  # nothing new: the states left reach no source
            return ell - 1
        if new < _PROBE_GROWTH * previous and 2 * left > S:
            return -1  # a slowly growing frontier (a maze): the graph is deep, give up early
        previous = new
    return -1


# --------------------------------------------------------------------------------------------
# The solver
# --------------------------------------------------------------------------------------------


def threads() -> int:
    """Threads of the Jacobi kernels: ``EXACTRL_NUM_THREADS`` if set, else the cores this process
    may run on (:func:`os.sched_getaffinity` where the system has it)."""
    value = os.environ.get("EXACTRL_NUM_THREADS", "").strip()
    if value:
        if not value.isdigit() or int(value) < 1:
            raise InvalidInputError(
                f"EXACTRL_NUM_THREADS must be a positive integer; got {value!r} (unset it to use "
                "every core this process may run on)"
            )
        return int(value)
    affinity = getattr(os, "sched_getaffinity", None)
    return len(affinity(0)) if affinity is not None else (os.cpu_count() or 1)


#: The worker threads of :func:`_in_ranges` by (process, count): a forked child has none of its
#: parent's threads, so it starts its own pool.
_POOL: dict[tuple[int, int], ThreadPoolExecutor] = {}


def _range_bounds(S: int, n: int) -> list[int]:
    """The ``n + 1`` bounds of the contiguous ranges of ``range(S)`` that :func:`_in_ranges`
    hands to its threads (the Gauss-Seidel blocks must be the same ranges)."""
    return [S * i // n for i in range(n + 1)]


def _in_ranges(kernel, args: tuple, S: int, n: int) -> list:
    """``kernel(*args, k0, k1)`` on ``n`` contiguous ranges of ``range(S)``, the first in this
    thread and the others in a pool of ``n - 1`` threads (the kernels release the GIL); the
    results in range order. Waiting threads sleep, so a loaded machine slows the step down by
    at most its share of the cores (numba's own OpenMP threads spin, and were 6x slower than
    one thread on this 2-core machine with one core busy)."""
    if n == 1:
        return [kernel(*args, 0, S)]
    key = (os.getpid(), n)
    pool = _POOL.get(key)
    if pool is None:
        pool = _POOL[key] = ThreadPoolExecutor(n - 1, thread_name_prefix="exactrl-dp")
    bounds = _range_bounds(S, n)
    futures = [pool.submit(kernel, *args, bounds[i], bounds[i + 1]) for i in range(1, n)]
    return [kernel(*args, bounds[0], bounds[1])] + [f.result() for f in futures]


def _lowest_reward(mdp: TabularMDP) -> float:
    r""":math:`\min r(s, a)` over the feasible pairs (``r = -inf`` on the others would start the
    sweeps at :math:`-\infty`); the start :math:`V_0` of the monotone iteration is it over 1 - γ."""
    if not mdp.has_infeasible:
        return float(mdp.r.min())
    return float(np.min(mdp.r, where=mdp.actions, initial=np.inf))


def _check_arguments(tol, max_iter, progress) -> tuple[float, int]:
    if isinstance(tol, bool) or not isinstance(tol, int | float | np.floating | np.integer):
        raise InvalidInputError(f"tol must be a positive number; got {tol!r}")
    tol = float(tol)
    if not (math.isfinite(tol) and tol > 0.0):
        raise InvalidInputError(f"tol must be positive and finite (e.g. 1e-8); got tol = {tol!r}")
    if isinstance(max_iter, bool) or not isinstance(max_iter, int | np.integer) or max_iter < 1:
        raise InvalidInputError(f"max_iter must be a positive integer; got {max_iter!r}")
    if progress is not None and not callable(progress):
        raise InvalidInputError(
            f"progress must be a callable progress(iteration, residual) or None; got {progress!r}"
        )
    return tol, int(max_iter)


def gauss_seidel_mpi(
    mdp: TabularMDP,
    *,
    tol: float = 1e-8,
    max_iter: int = 100_000,
    progress: Callable[[int, float], object] | None = None,
) -> Solution:
    r"""Optimal values by Gauss-Seidel modified policy iteration, certified to ``tol``.

    Each outer iteration is one in-place Gauss-Seidel Bellman sweep (max over actions, self-loops
    solved exactly) followed by :data:`POLICY_SWEEPS` in-place sweeps of the greedy policy, states
    in the order of :func:`sweep_order`; see the module docstring for the math. The returned
    values satisfy the certified bound

    .. math::

        \|V - V^*\|_\infty \le \frac{\|TV - V\|_\infty}{1-\gamma} \le \mathrm{tol},

    recomputed from the returned V by :func:`exactrl.dp.certify` (a Jacobi backup).

    Shallow MDPs. Where every state is within fewer than :math:`1/(1-\gamma)` transitions of a
    source of :func:`sweep_order` (fast-mixing MDPs such as random ones), there is no order to
    exploit and the slowest error is the constant vector, which Jacobi sweeps keep constant and
    the midpoint shift removes for free, while Gauss-Seidel sweeps bend it and must wait for it to
    decay like :math:`\gamma^n`. There Jacobi iterations run instead (a Bellman step, then an
    evaluation of its greedy policy by Jacobi applications, with action elimination from
    :data:`ELIMINATION_MIN_STATES` states on and an adaptive evaluation depth, module docstring)
    and stop on the exact span test
    :math:`\operatorname{span}(TV - V) \le 2(1-\gamma)\,\mathrm{tol}`, certifying the shifted
    :math:`V + (\min + \max)(TV - V)/(2(1-\gamma))` (``extras["sweep"]`` says which ran). Such
    MDPs are recognized by a cheap bottom-up BFS probe before the full ordering is built (module
    docstring). From :data:`PARALLEL_MIN_STATES` states on the Jacobi kernels run in
    :func:`threads` threads (``EXACTRL_NUM_THREADS``; the answer is the same for any number);
    from :data:`GAUSS_SEIDEL_PARALLEL_MIN_STATES` states on the Gauss-Seidel sweeps run in as many
    blocks (module docstring; the answer depends on the number, within the certificate).

    Parameters
    ----------
    mdp : TabularMDP
        A discounted MDP (γ < 1).
    tol : float
        The certified bound on :math:`\|V - V^*\|_\infty` to reach, > 0.
    max_iter : int
        The most outer iterations (Bellman sweeps).
    progress : callable, optional
        Called as ``progress(iteration, residual)`` after every outer iteration, with the change of
        that iteration's Gauss-Seidel Bellman sweep (an upper estimate of the Jacobi residual), or
        with :math:`\operatorname{span}(TV - V)` for Jacobi sweeps.

    Returns
    -------
    Solution
        ``algorithm="mpi"``, ``solver="numba-gauss-seidel"``, ``V`` (S,), ``Q = r + γPV`` (S, A),
        the greedy ``policy``, ``objective = ⟨ν0, V⟩``, ``status="optimal"``. The certificate holds
        ``bellman_residual`` and ``error_bound`` from :func:`exactrl.dp.certify`, ``tol``, and
        ``sweep_estimate`` (the last stopping estimate); ``extras`` hold ``sweep``
        (``"gauss-seidel"`` or ``"jacobi"``), ``sweeps`` (Bellman and policy sweeps in all),
        ``depth`` (of the BFS order), ``shift`` (the midpoint shift applied),
        ``certifications`` (Jacobi verifications computed), ``threads`` (threads, or blocks
        of Gauss-Seidel sweeps) and, for Jacobi sweeps, ``eliminated`` (state-action pairs
        dropped by action elimination; 0 below :data:`ELIMINATION_MIN_STATES` states).

    Raises
    ------
    UnsupportedDiscountError
        If γ = 1.
    InvalidInputError
        If ``tol`` is not a positive finite number or ``max_iter`` not a positive integer.
    SolverError
        If the certificate is not reached within ``max_iter`` iterations, or the sweeps stall
        because ``tol`` lies below float64 rounding for this MDP.

    Examples
    --------
    Puterman's two-state example (γ = 0.95): :math:`V^* = (-8.5714..., -20)`.

    >>> import numpy as np
    >>> from exactrl import TabularMDP
    >>> P = np.zeros((2, 2, 2)); P[0, 0] = [0.5, 0.5]; P[0, 1, 1] = P[1, :, 1] = 1.0
    >>> mdp = TabularMDP(P=P, r=[[5.0, 10.0], [-1.0, -1.0]], gamma=0.95, nu0=[1.0, 0.0])
    >>> sol = gauss_seidel_mpi(mdp, tol=1e-10)
    >>> bool(np.allclose(sol.V, [-60 / 7, -20.0], rtol=0.0, atol=1e-8))
    True
    >>> sol.policy.argmax(axis=1).tolist(), sol.certificate["error_bound"] <= 1e-10
    ([0, 0], True)
    """
    require_discounted(mdp.gamma, "mpi")
    tol, max_iter = _check_arguments(tol, max_iter, progress)
    return _solve(mdp, tol, max_iter, progress)


def _verify(
    mdp: TabularMDP, V: np.ndarray
) -> tuple[np.ndarray, dict[str, float], float, np.ndarray]:
    """The midpoint-shifted V, its certificate and its backup Q, or V's where V certifies better.

    The shift comes from the compiled Jacobi step (in threads from :data:`PARALLEL_MIN_STATES`
    states on); the certificate from :func:`exactrl.dp.certify_with_backup`'s own backup."""
    S, A, P = mdp.num_states, mdp.num_actions, mdp.P
    n = 1 if S < PARALLEL_MIN_STATES else threads()
    unused = _slotted_rows(P.indptr[:1], P.indices, 0, A)  # no rows: nothing is recorded
    step = (P.indptr, P.indices, P.data, mdp.r.ravel(), A, mdp.gamma, V, np.empty(S),
            np.empty(0, dtype=np.int64), unused, False)  # fmt: skip
    parts = _in_ranges(_bellman_all_range, step, S, n)
    lo, hi = min(p[0] for p in parts), max(p[1] for p in parts)
    shift = (lo + hi) / (2.0 * (1.0 - mdp.gamma))
    candidate = V + shift
    bound, Q = certify_with_backup(mdp, candidate)
    if bound["bellman_residual"] > max(abs(lo), abs(hi)):  # only by rounding; keep the plain V
        candidate, shift = V, 0.0
        bound, Q = certify_with_backup(mdp, V)
    return candidate, bound, shift, Q


class _Stall:
    """Raises SolverError when the estimate has not decreased for _STALL_ITERATIONS iterations."""

    def __init__(self, tol: float) -> None:
        self.tol, self.best, self.since = tol, np.inf, 0

    def __call__(self, iteration: int, estimate: float, V: np.ndarray) -> None:
        if estimate < self.best:
            self.best, self.since = estimate, iteration
        elif iteration - self.since > _STALL_ITERATIONS:
            raise SolverError(
                f"Gauss-Seidel MPI stalled: its sweep estimate {estimate:.3g} has not decreased "
                f"for {_STALL_ITERATIONS} iterations (values up to {np.max(np.abs(V)):.3g}); "
                f"tol = {self.tol:g} is likely below float64 rounding for this MDP: loosen tol "
                "(--tol)"
            )


def _limit(tol: float, max_iter: int, estimate: float) -> SolverError:
    return SolverError(
        f"Gauss-Seidel MPI did not reach the certified tolerance {tol:g} in max_iter = "
        f"{max_iter} iterations (last estimate {estimate:.3g}); raise max_iter (--max-iter) or "
        "loosen tol (--tol)"
    )


def _solve(
    mdp, tol, max_iter, progress, method="auto", policy_sweeps=None, eliminate=None
) -> Solution:
    """The solver; ``method`` "auto" | "gauss-seidel" | "jacobi" (the benchmark explores them);
    ``eliminate``: action elimination in Jacobi iterations, None for from
    :data:`ELIMINATION_MIN_STATES` states on."""
    start = time.perf_counter()
    order = None
    is_source = _is_source(mdp)
    depth = None if method == "gauss-seidel" else _shallow_depth(mdp, is_source)
    if depth is None:  # possibly deep, or Gauss-Seidel asked for: the full BFS and the order
        order, depth = _order_and_depth(mdp, is_source)
    if method == "auto":
        method = "gauss-seidel" if depth * (1.0 - mdp.gamma) >= 1.0 else "jacobi"
    if method == "gauss-seidel":
        sweeps = POLICY_SWEEPS if policy_sweeps is None else policy_sweeps
        state = _gauss_seidel_loop(mdp, tol, max_iter, progress, order, sweeps)
    else:
        sweeps = JACOBI_POLICY_SWEEPS if policy_sweeps is None else policy_sweeps
        state = _jacobi_loop(mdp, tol, max_iter, progress, sweeps, eliminate)
    candidate, bound, shift, estimate, iteration, total_sweeps, certifications, Q, more = state
    return finish_solution(
        "mpi",
        mdp,
        candidate,
        tol=tol,
        iterations=iteration,
        start=start,
        solver="numba-gauss-seidel",
        certificate=bound,  # certify() of `candidate` itself, done by the verification step
        Q=Q,  # the backup of `candidate` that the certificate was computed from
        extra_certificate={"sweep_estimate": estimate},
        extras={
            "sweep": method,
            "sweeps": total_sweeps,
            "policy_sweeps": sweeps,
            "depth": depth,
            "shift": shift,
            "certifications": certifications,
            **more,
        },
    )


def _gauss_seidel_loop(mdp, tol, max_iter, progress, order, policy_sweeps):
    """Gauss-Seidel MPI in the sweep ``order``; returns the verified state (see :func:`_solve`)."""
    S, A, gamma = mdp.num_states, mdp.num_actions, mdp.gamma
    P = mdp.P
    indptr, indices, data, r = _relabel(
        P.indptr, P.indices, P.data, mdp.r.ravel(), order, gamma, A, True
    )
    # Blocks of states swept at the same time, one per thread, each reading the others through
    # ghosts (_ghost_columns) refreshed before every sweep.
    n = 1 if S < GAUSS_SEIDEL_PARALLEL_MIN_STATES else threads()
    bounds = np.array(_range_bounds(S, n), dtype=np.int64)
    source = _ghost_columns(indptr, indices, A, bounds) if n > 1 else np.empty(0, np.int64)
    # Start below V*: T V0 >= V0, so the iterates increase monotonically (module docstring).
    V_ghosts = np.full(S + source.size, _lowest_reward(mdp) / (1.0 - gamma))
    V = V_ghosts[:S]
    policy = np.full(S, -1, dtype=np.int64)  # no action yet: the first sweep copies every row
    rows = _slotted_rows(indptr, indices, S, A)
    bellman = (indptr, indices, data, r, A, V_ghosts, policy, rows)
    target = 2.0 * (1.0 - gamma) * tol  # span(TV - V) at which the shifted V certifies
    stall = _Stall(tol)
    certifications = sweeps = iteration = 0
    next_check, history = 0, []
    while True:
        if iteration >= max_iter:
            raise _limit(tol, max_iter, history[-1] if history else np.inf)
        iteration += 1
        if n == 1:
            estimate = _bellman_sweep(*bellman, 0, S)
            _policy_sweeps(*rows, V_ghosts, policy_sweeps, 0, S)
        else:
            V_ghosts[S:] = V[source]
            estimate = max(_in_ranges(_bellman_sweep, bellman, S, n))
            for _ in range(policy_sweeps):
                V_ghosts[S:] = V[source]
                _in_ranges(_policy_sweeps, (*rows, V_ghosts, 1), S, n)
        sweeps += 1 + policy_sweeps
        history.append(estimate)
        if progress is not None:
            progress(iteration, estimate)
        stall(iteration, estimate, V)
        if estimate > _FIRST_CHECK_FACTOR * target or iteration < next_check:
            continue
        # Verify: one Jacobi backup of the values in natural order, then the midpoint shift.
        V_natural = np.empty(S)
        V_natural[order] = V
        certifications += 1
        candidate, bound, shift, Q = _verify(mdp, V_natural)
        if bound["error_bound"] <= tol:
            more = {"threads": n}
            return candidate, bound, shift, estimate, iteration, sweeps, certifications, Q, more
        # Schedule the next check from the observed rate of decrease.
        back = min(5, len(history) - 1)
        rate = (history[-1] / history[-1 - back]) ** (1.0 / back) if back else 0.5
        rate = min(max(rate, 1e-3), 0.999)
        needed = math.log(bound["error_bound"] / tol) / -math.log(rate)
        next_check = iteration + max(1, math.ceil(needed))


def _jacobi_loop(mdp, tol, max_iter, progress, policy_sweeps, eliminate):
    """Jacobi MPI with action elimination and adaptive evaluation depth (see
    :func:`gauss_seidel_mpi`)."""
    S, A, gamma = mdp.num_states, mdp.num_actions, mdp.gamma
    P = mdp.P
    r = mdp.r.ravel()
    V = np.full(S, _lowest_reward(mdp) / (1.0 - gamma))
    TV, W = np.empty(S), np.empty(S)
    policy = np.full(S, -1, dtype=np.int64)  # no action yet: the first step counts as a change
    active = np.ones(S * A, dtype=np.bool_)
    q, best = np.empty(S * A), np.empty(S)
    n_active = S * A
    rows = _slotted_rows(P.indptr, P.indices, S, A)  # the greedy rows, times gamma
    n = 1 if S < PARALLEL_MIN_STATES else threads()
    threshold = np.inf  # nothing to eliminate before the first step
    if eliminate is None:
        eliminate = S >= ELIMINATION_MIN_STATES
    tracked = False  # whether the last step kept q and best for the elimination test
    r_span = float(np.max(mdp.finite_r, initial=0.0) - _lowest_reward(mdp))
    # Rounding in q and best: a gap must exceed the elimination bound by this much.
    r_scale = float(np.max(np.abs(mdp.finite_r), initial=0.0))
    target = 2.0 * (1.0 - gamma) * tol  # span(TV - V) at which the shifted V certifies
    stall = _Stall(tol)
    certifications = sweeps = iteration = 0
    estimate = np.inf
    while True:
        if iteration >= max_iter:
            raise _limit(tol, max_iter, estimate)
        iteration += 1
        # Track the values for the next elimination test only once its bound, predicted from
        # the last one, may come near the largest possible gap, span(r) + γ span(V).
        gaps = r_span + gamma * float(V.max() - V.min())
        track = eliminate and threshold < _TRACK_FACTOR * gaps
        if iteration > 1 and not (tracked or track) and n_active == S * A:
            # Nothing to eliminate or keep: the lean all-pairs step.
            step = (P.indptr, P.indices, P.data, r, A, gamma, V, TV, policy, rows, True)
            parts = _in_ranges(_bellman_all_range, step, S, n)
        else:
            # No product at the start, where V is constant and P V = V[0] (rows sum to one);
            # the compiled rows of the active pairs after (faster than scipy's product followed
            # by the step, by 5-15% on 10^4 and 10^5 random states in one thread, measured once).
            pv = V[0] if iteration == 1 else np.nan
            step = (P.indptr, P.indices, P.data, r, A, gamma, V, pv, TV, policy, active, q, best,
                    threshold if tracked else np.inf, track, rows)  # fmt: skip
            parts = _in_ranges(_bellman_range, step, S, n)
        lo, hi = min(p[0] for p in parts), max(p[1] for p in parts)
        changed, dropped = sum(p[2] for p in parts), sum(p[3] for p in parts)
        tracked = track
        n_active -= dropped
        estimate = hi - lo
        sweeps += 1
        if progress is not None:
            progress(iteration, estimate)
        stall(iteration, estimate, V)
        if estimate <= _SAFETY * target:
            # TW - W = (TV - V) - (lo + hi)/2 for the shifted W = V + shift: certify W itself,
            # with the full Bellman operator (all actions, scipy's product).
            shift = (lo + hi) / (2.0 * (1.0 - gamma))
            candidate = V + shift
            certifications += 1
            bound, Q = certify_with_backup(mdp, candidate)
            if bound["error_bound"] <= tol:
                more = {"eliminated": S * A - n_active, "threads": n}
                return candidate, bound, shift, estimate, iteration, sweeps, certifications, Q, more
            # A rounding difference between the two residuals: ask for a margin, and bring
            # back every action in case an elimination was wrong by rounding.
            target *= 0.5
            active[:] = True
            n_active = S * A
            tracked = False  # the values kept are stale for the pairs brought back
        # The next step's elimination: V* <= V + hi/(1-γ) and V* >= TV + γ lo/(1-γ) make
        # an action whose gap exceeds γ (hi - lo)/(1-γ) suboptimal for good.
        scale = r_scale + float(np.max(np.abs(TV)))
        threshold = gamma * estimate / (1.0 - gamma) + _ELIMINATION_ROUNDOFF * scale
        # Policy evaluation from TV = T_pi V. While the greedy policy still changes it stops at
        # span(T_pi V - V) <= _EVALUATION_KAPPA * span(TV - V); once it is unchanged, at the
        # target.
        V, TV = TV, V
        goal = _SAFETY * target
        if changed:
            goal = max(goal, _EVALUATION_KAPPA * estimate)
        if n == 1:  # the whole evaluation in one compiled call
            done = _evaluation(*rows, V, W, goal, policy_sweeps)
            sweeps += done
            if done % 2:
                V, W = W, V
            continue
        for _ in range(policy_sweeps):
            parts = _in_ranges(_policy_range, (*rows, V, W), S, n)
            plo, phi = min(p[0] for p in parts), max(p[1] for p in parts)
            sweeps += 1
            V, W = W, V
            if phi - plo <= goal:
                break
