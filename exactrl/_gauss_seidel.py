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

Stopping and the certificate
----------------------------
The iteration starts from :math:`V_0 = \min_{s,a} r(s,a) / (1-\gamma)`, so :math:`T V_0 \ge V_0`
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

References
----------
M. L. Puterman, *Markov Decision Processes*, Wiley 1994, §6.3.3 (Gauss-Seidel value iteration),
§6.5 (modified policy iteration), §6.6.3 (bounds from :math:`TV - V`).
"""

from __future__ import annotations

import math
import time
from collections.abc import Callable

import numba
import numpy as np

from exactrl.dp import certify, greedy_policy
from exactrl.errors import InvalidInputError, SolverError
from exactrl.mdp import TabularMDP, require_discounted
from exactrl.solution import Solution

__all__ = ["gauss_seidel_mpi", "sweep_order"]

#: Gauss-Seidel policy sweeps after each Bellman sweep. A policy sweep reads one row per state, a
#: Bellman sweep A rows; on a 10^6-cell maze 8 was fastest of 0, 2, 4, 8, 16 (bench/bench_dp.py).
POLICY_SWEEPS = 8

#: Jacobi policy applications after each Jacobi Bellman application (shallow MDPs, see
#: :func:`gauss_seidel_mpi`); of 5, 10, 20 on random 10^5-state MDPs 5-10 were fastest.
JACOBI_POLICY_SWEEPS = 8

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


def _order_and_depth(mdp: TabularMDP) -> tuple[np.ndarray, int]:
    """:func:`sweep_order` and the largest finite BFS distance (the depth of the MDP's graph)."""
    S, A = mdp.num_states, mdp.num_actions
    P = mdp.P
    absorbing = _absorbing(P.indptr, P.indices, P.data, A)
    best = mdp.r.max(axis=1)
    sources = np.flatnonzero(absorbing | (best == best.max()))
    # Rows s*A .. s*A+A-1 are contiguous, so indptr[::A] is the state-level graph's row pointer.
    distance = _reverse_bfs(P.indptr[::A], P.indices, P.data, sources)
    reached = distance >= 0
    # Unreached states go last, in natural order (a stable sort).
    order = np.argsort(np.where(reached, distance, S + 1), kind="stable").astype(np.int64)
    depth = int(distance.max()) if reached.any() else 0
    return order, depth


@numba.njit(cache=True)
def _absorbing(indptr, indices, data, A):  # pragma: no cover - compiled
    """States with P(s | s, a) = 1 for every action (up to 1e-12)."""
    S = (indptr.size - 1) // A
    out = np.zeros(S, dtype=np.bool_)
    for s in range(S):
        total = 0.0
        for j in range(indptr[s * A], indptr[(s + 1) * A]):
            if indices[j] == s:
                total += data[j]
        out[s] = total >= A * (1.0 - 1e-12)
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
    inverse = np.empty(S, dtype=np.int64)
    for k in range(S):
        inverse[order[k]] = k
    new_indptr = np.zeros(S * A + 1, dtype=np.int64)
    for k in range(S):
        s = order[k]
        for a in range(A):
            row = s * A + a
            count = 0
            for j in range(indptr[row], indptr[row + 1]):
                if indices[j] != s or not split:
                    count += 1
            new_indptr[k * A + a + 1] = count
    for i in range(S * A):
        new_indptr[i + 1] += new_indptr[i]
    nnz = new_indptr[S * A]
    new_indices = np.empty(nnz, dtype=np.int32)
    new_data = np.empty(nnz, dtype=np.float64)
    new_r = np.empty(S * A, dtype=np.float64)
    for k in range(S):
        s = order[k]
        for a in range(A):
            row = s * A + a
            self_p = 0.0
            for j in range(indptr[row], indptr[row + 1]):
                if indices[j] == s and split:
                    self_p += data[j]
            scale = 1.0 / (1.0 - gamma * self_p)
            new_r[k * A + a] = r_flat[row] * scale
            out = new_indptr[k * A + a]
            for j in range(indptr[row], indptr[row + 1]):
                if indices[j] != s or not split:
                    new_indices[out] = inverse[indices[j]]
                    new_data[out] = gamma * data[j] * scale
                    out += 1
    return new_indptr, new_indices, new_data, new_r


@numba.njit(cache=True)
def _bellman_sweep(indptr, indices, data, r, A, V, policy):  # pragma: no cover - compiled
    """One in-place Gauss-Seidel Bellman sweep; returns max |change| and records the argmax."""
    change = 0.0
    for k in range(V.size):
        best = -np.inf
        best_a = 0
        for a in range(A):
            row = k * A + a
            acc = r[row]
            for j in range(indptr[row], indptr[row + 1]):
                acc += data[j] * V[indices[j]]
            if acc > best:
                best = acc
                best_a = a
        change = max(change, abs(best - V[k]))
        V[k] = best
        policy[k] = best_a
    return change


@numba.njit(cache=True)
def _policy_rows(indptr, indices, data, r, A, policy):  # pragma: no cover - compiled
    """The rows ``k*A + policy[k]`` as a compact CSR (one row per state), so that the policy
    sweeps stream through memory instead of skipping over the other actions' rows."""
    S = policy.size
    ptr = np.zeros(S + 1, dtype=np.int64)
    for k in range(S):
        row = k * A + policy[k]
        ptr[k + 1] = ptr[k] + indptr[row + 1] - indptr[row]
    idx = np.empty(ptr[S], dtype=indices.dtype)
    dat = np.empty(ptr[S], dtype=np.float64)
    rew = np.empty(S, dtype=np.float64)
    for k in range(S):
        row = k * A + policy[k]
        rew[k] = r[row]
        out = ptr[k]
        for j in range(indptr[row], indptr[row + 1]):
            idx[out] = indices[j]
            dat[out] = data[j]
            out += 1
    return ptr, idx, dat, rew


@numba.njit(cache=True)
def _policy_sweeps(ptr, idx, dat, rew, V, sweeps):  # pragma: no cover - compiled
    """``sweeps`` in-place Gauss-Seidel evaluation sweeps of a policy given by its compact rows."""
    for _ in range(sweeps):
        for k in range(V.size):
            acc = rew[k]
            for j in range(ptr[k], ptr[k + 1]):
                acc += dat[j] * V[idx[j]]
            V[k] = acc


@numba.njit(cache=True)
def _bellman_jacobi(indptr, indices, data, r, A, V, out, policy):  # pragma: no cover
    """``out = TV`` (Jacobi) and the argmax; returns min, max of TV - V."""
    lo = np.inf
    hi = -np.inf
    for k in range(V.size):
        best = -np.inf
        best_a = 0
        for a in range(A):
            row = k * A + a
            acc = r[row]
            for j in range(indptr[row], indptr[row + 1]):
                acc += data[j] * V[indices[j]]
            if acc > best:
                best = acc
                best_a = a
        out[k] = best
        policy[k] = best_a
        lo = min(lo, best - V[k])
        hi = max(hi, best - V[k])
    return lo, hi


@numba.njit(cache=True)
def _policy_jacobi(ptr, idx, dat, rew, V, out):  # pragma: no cover - compiled
    """``out = T_pi V`` (Jacobi) for a policy given by its compact rows."""
    for k in range(V.size):
        acc = rew[k]
        for j in range(ptr[k], ptr[k + 1]):
            acc += dat[j] * V[idx[j]]
        out[k] = acc


# --------------------------------------------------------------------------------------------
# The solver
# --------------------------------------------------------------------------------------------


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
    decay like :math:`\gamma^n`. There the same loop runs with Jacobi applications
    (:data:`JACOBI_POLICY_SWEEPS` policy applications per iteration) and stops on the exact
    span test :math:`\operatorname{span}(TV - V) \le 2(1-\gamma)\,\mathrm{tol}`
    (``extras["sweep"]`` says which ran).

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
        ``depth`` (of the BFS order), ``shift`` (the midpoint shift applied) and
        ``certifications`` (Jacobi verifications computed).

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
    >>> np.round(sol.V, 6), sol.policy.argmax(axis=1), sol.certificate["error_bound"] <= 1e-10
    (array([ -8.571429, -20.      ]), array([0, 0]), True)
    """
    require_discounted(mdp.gamma, "mpi")
    tol, max_iter = _check_arguments(tol, max_iter, progress)
    return _solve(mdp, tol, max_iter, progress)


def _verify(mdp: TabularMDP, V: np.ndarray) -> tuple[np.ndarray, dict[str, float], float]:
    """The midpoint-shifted V and its certificate, or V itself where that certifies better."""
    delta = mdp.backup(V).max(axis=1) - V
    lo, hi = float(delta.min()), float(delta.max())
    shift = (lo + hi) / (2.0 * (1.0 - mdp.gamma))
    candidate = V + shift
    bound = certify(mdp, candidate)
    if bound["bellman_residual"] > max(abs(lo), abs(hi)):  # only by rounding; keep the plain V
        candidate, shift = V, 0.0
        bound = certify(mdp, V)
    return candidate, bound, shift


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
                f"tol = {self.tol:g} is likely below float64 rounding for this MDP: loosen tol"
            )


def _limit(tol: float, max_iter: int, estimate: float) -> SolverError:
    return SolverError(
        f"Gauss-Seidel MPI did not reach the certified tolerance {tol:g} in max_iter = "
        f"{max_iter} iterations (last estimate {estimate:.3g}); raise max_iter or loosen tol"
    )


def _solve(mdp, tol, max_iter, progress, method="auto", policy_sweeps=None) -> Solution:
    """The solver; ``method`` "auto" | "gauss-seidel" | "jacobi" (the benchmark explores them)."""
    start = time.perf_counter()
    S, A = mdp.num_states, mdp.num_actions
    gamma = mdp.gamma
    order, depth = _order_and_depth(mdp)
    if method == "auto":
        method = "gauss-seidel" if depth * (1.0 - gamma) >= 1.0 else "jacobi"
    gauss_seidel = method == "gauss-seidel"
    if policy_sweeps is None:
        policy_sweeps = POLICY_SWEEPS if gauss_seidel else JACOBI_POLICY_SWEEPS
    P = mdp.P
    if gauss_seidel:
        indptr, indices, data, r = _relabel(
            P.indptr, P.indices, P.data, mdp.r.ravel(), order, gamma, A, True
        )
    else:  # Jacobi sweeps gain nothing from an order: the kernel as it is, times gamma
        order = np.arange(S, dtype=np.int64)
        indptr, indices, data, r = P.indptr, P.indices, gamma * P.data, mdp.r.ravel()
    # Start below V*: T V0 >= V0, so the iterates increase monotonically (module docstring).
    V = np.full(S, float(mdp.r.min()) / (1.0 - gamma))
    policy = np.zeros(S, dtype=np.int64)
    work = np.empty(S)
    target = 2.0 * (1.0 - gamma) * tol  # span(TV - V) at which the shifted V certifies
    stall = _Stall(tol)
    certifications = sweeps = iteration = 0
    next_check, history = 0, []
    while True:
        if iteration >= max_iter:
            raise _limit(tol, max_iter, history[-1] if history else np.inf)
        iteration += 1
        if gauss_seidel:
            estimate = _bellman_sweep(indptr, indices, data, r, A, V, policy)
            rows = _policy_rows(indptr, indices, data, r, A, policy)
            _policy_sweeps(*rows, V, policy_sweeps)
            ready = estimate <= _FIRST_CHECK_FACTOR * target and iteration >= next_check
        else:
            lo, hi = _bellman_jacobi(indptr, indices, data, r, A, V, work, policy)
            estimate = hi - lo
            ready = estimate <= _SAFETY * target
            if not ready:  # V <- T_pi^m T V, alternating buffers
                V, work = work, V
                rows = _policy_rows(indptr, indices, data, r, A, policy)
                for _ in range(policy_sweeps):
                    _policy_jacobi(*rows, V, work)
                    V, work = work, V
        sweeps += 1 + (0 if ready and not gauss_seidel else policy_sweeps)
        history.append(estimate)
        if progress is not None:
            progress(iteration, estimate)
        stall(iteration, estimate, V)
        if not ready:
            continue
        # Verify: one Jacobi backup of the values in natural order, then the midpoint shift.
        if gauss_seidel:
            V_natural = np.empty(S)
            V_natural[order] = V
        else:
            V_natural = V.copy()
        certifications += 1
        candidate, bound, shift = _verify(mdp, V_natural)
        if bound["error_bound"] <= tol:
            break
        if gauss_seidel:  # schedule the next check from the observed rate of decrease
            back = min(5, len(history) - 1)
            rate = (history[-1] / history[-1 - back]) ** (1.0 / back) if back else 0.5
            rate = min(max(rate, 1e-3), 0.999)
            needed = math.log(bound["error_bound"] / tol) / -math.log(rate)
            next_check = iteration + max(1, math.ceil(needed))
        else:  # a rounding difference between the two residuals: ask for a margin
            target *= 0.5
            V, work = work, V
    Q = mdp.backup(candidate)
    certificate = dict(bound)
    certificate["tol"] = tol
    certificate["sweep_estimate"] = estimate
    return Solution(
        algorithm="mpi",
        V=candidate,
        Q=Q,
        policy=greedy_policy(Q),
        objective=float(mdp.nu0 @ candidate),
        certificate=certificate,
        solver="numba-gauss-seidel",
        status="optimal",
        iterations=iteration,
        time_s=time.perf_counter() - start,
        extras={
            "sweep": method,
            "sweeps": sweeps,
            "policy_sweeps": policy_sweeps,
            "depth": depth,
            "shift": shift,
            "certifications": certifications,
        },
    )
