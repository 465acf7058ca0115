r"""Shared machinery of the REPS and Q-REPS duals: log-space sums, the L-BFGS driver, the gauge.

Both duals are log-partition functions of a reference distribution tilted by a Bellman error,

.. math::

    \frac1\eta \log \sum_{s,a} p_0(s,a)\, e^{\eta\,\Delta(s,a)}
    = \frac1\eta \operatorname{lse}\big(\log p_0 + \eta\Delta\big),

and the tilted distribution :math:`p = \operatorname{softmax}(\log p_0 + \eta\Delta)` is their
gradient with respect to :math:`\eta\Delta`. Reference distributions come in as **logarithms**:
after a few mirror-descent steps :math:`p_k` easily reaches :math:`e^{-1000}`, which float64
cannot hold (it underflows below :math:`10^{-308}`), and pairs outside the support are
:math:`-\infty`. Every exponential here is therefore taken of a quantity shifted by its maximum
(``x - max x <= 0``), so nothing overflows for any :math:`\eta` (:math:`10^3` and beyond) and
nothing that matters underflows.

The gauge
---------
Both duals depend on :math:`\theta` only through :math:`Q = \phi\theta` (or :math:`V = \psi\theta`)
and are flat along :math:`Q + c\mathbf 1`: with :math:`V \mapsto V + c` the Bellman error moves by
:math:`-(1-\gamma)c` and the two terms change by :math:`\mp(1-\gamma)c`. When the features span
the constants (:func:`gauge_direction` finds :math:`w` with :math:`\phi w = \mathbf 1`), the
solvers move the minimizer along :math:`w` so that :math:`\sum p_0 e^{\eta\Delta} = 1` (γ < 1;
then :math:`G^* = (1-\gamma)\langle\nu_0, V^*\rangle`) or :math:`\langle\nu_0, V\rangle = 0`
(γ = 1, where the Bellman error itself is invariant and the lse term is the average reward).
"""

from __future__ import annotations

import dataclasses
import types
from collections.abc import Callable, Mapping
from typing import Any

import numpy as np
import scipy.optimize
import scipy.sparse as sp
import scipy.sparse.linalg as spla

from exactrl import dp
from exactrl.errors import InvalidInputError, SolverError
from exactrl.mdp import TabularMDP, check_policy_support

__all__ = [
    "BLACKWELL_GAMMA",
    "CONVERGED_ATOL",
    "CONVERGED_RTOL",
    "LOG_NORMALIZATION_ATOL",
    "NEWTON_MAX_STEPS",
    "NEWTON_START_TOL",
    "NEWTON_TOL",
    "DualStep",
    "FlowSupport",
    "LogKernel",
    "check_iterations",
    "check_log_distribution",
    "check_log_policy",
    "check_policy0",
    "check_reference_support",
    "convergence",
    "default_log_pi0",
    "demanded_states",
    "gauge_direction",
    "kl_divergence",
    "log_occupancy",
    "logsumexp",
    "minimize_dual",
    "newton_polish",
    "optimal_reference",
    "policy_from_log",
    "row_log_softmax",
    "row_logsumexp",
    "safe_log",
    "segment_logsumexp",
    "softmax_weights",
    "sparse_lu",
]

#: How far ``logsumexp(log_p0)`` (or a row of ``log_pi0``) may be from 0 before it is an error; the
#: input is then renormalized exactly. 1e-6 admits distributions written with a few digits.
LOG_NORMALIZATION_ATOL = 1e-6


# --------------------------------------------------------------------------------------------
# log-space sums
# --------------------------------------------------------------------------------------------


def safe_log(x: np.ndarray) -> np.ndarray:
    """``log x`` with ``log 0 = -inf`` and no warning (``x`` must be nonnegative).

    >>> safe_log(np.array([1.0, 0.0]))
    array([  0., -inf])
    """
    with np.errstate(divide="ignore"):
        return np.log(np.asarray(x, dtype=np.float64))


def logsumexp(x: np.ndarray, axis: int | None = None) -> np.ndarray | float:
    r""":math:`\log\sum_i e^{x_i}`, stable for any finite scale; ``-inf`` entries contribute 0.

    The maximum is subtracted before exponentiating, so ``x`` may hold :math:`\pm 10^{300}`
    spreads; an all ``-inf`` slice gives ``-inf``.

    >>> round(float(logsumexp(np.array([-1000.0, -1000.0]))) + 1000.0, 10)  # log 2
    0.6931471806
    >>> float(logsumexp(np.array([-np.inf, -np.inf])))
    -inf
    """
    x = np.asarray(x, dtype=np.float64)
    m = np.max(x, axis=axis, keepdims=True)
    m = np.where(np.isfinite(m), m, 0.0)
    with np.errstate(divide="ignore"):
        out = np.log(np.sum(np.exp(x - m), axis=axis, keepdims=True)) + m
    if axis is None:
        return float(out.reshape(()))
    return np.squeeze(out, axis=axis)


def row_logsumexp(x: np.ndarray) -> np.ndarray:
    """:func:`logsumexp` of each row of an ``(S, A)`` array, shape ``(S,)``.

    >>> lse = row_logsumexp(safe_log(np.array([[0.25, 0.25], [0.5, 0.0]])))
    >>> bool(np.allclose(lse, np.log(0.5)))  # log 0.5 twice
    True
    """
    return logsumexp(x, axis=1)


def row_log_softmax(z: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    r"""``(L, log_pi)``: each row's log-sum-exp and the log-softmax :math:`z - L`, shape (S, A).

    ``log_pi`` is formed as :math:`(z - m) - \log\sum e^{z - m}` with :math:`m` the row maximum,
    never as ``z - L``: for :math:`z = \alpha Q` with :math:`\alpha = 10^6` and Q of a few
    hundred, L is a float of size 3e8 and carries an absolute rounding error of ~3e-8, which
    ``z - L`` would pass on to every row sum of :math:`e^{\log\pi}` (a "policy" that misses 1 by
    1e-8). Here the error is a few float64 roundoffs of :math:`\log\pi` itself, whatever the scale
    of z. A row of ``-inf`` only gives ``L = -inf`` and a row of ``-inf``.

    >>> z = np.array([[3e8, 3e8 + 1.0, 3e8 - 2.0], [0.0, -np.inf, -np.inf]])
    >>> L, log_pi = row_log_softmax(z)
    >>> bool(np.all(np.abs(np.exp(log_pi).sum(axis=1) - 1.0) < 1e-15))
    True
    >>> np.exp(log_pi[1]).tolist()
    [1.0, 0.0, 0.0]
    """
    z = np.asarray(z, dtype=np.float64)
    m = np.max(z, axis=1, keepdims=True)
    m = np.where(np.isfinite(m), m, 0.0)
    shifted = z - m
    with np.errstate(divide="ignore"):
        log_sum = np.log(np.sum(np.exp(shifted), axis=1, keepdims=True))
    return (log_sum + m)[:, 0], shifted - log_sum


def policy_from_log(log_pi: np.ndarray) -> np.ndarray:
    r""":math:`e^{\log\pi}` with each row divided by its sum: row sums are 1 to float64 roundoff.

    The solvers' policies pass :func:`exactrl.dp.policy_value`'s row check (1e-9) for any
    temperature; the division changes an accurate :math:`\log\pi` (:func:`row_log_softmax`) by
    a few roundoffs only.

    >>> pi = policy_from_log(safe_log(np.array([[0.25, 0.75], [1.0, 0.0]])))
    >>> bool(np.allclose(pi[0], [0.25, 0.75])), bool(pi[1, 0] == 1.0), bool(pi[1, 1] == 0.0)
    (True, True, True)
    """
    policy = np.exp(np.asarray(log_pi, dtype=np.float64))
    return policy / policy.sum(axis=1, keepdims=True)


def softmax_weights(z: np.ndarray) -> tuple[np.ndarray, float]:
    r"""``(p, lse)`` with :math:`p = e^{z - \operatorname{lse}(z)}` (sums to 1) and lse.

    ``z`` is typically ``log p0 + eta * Delta``; ``-inf`` entries get weight 0.

    >>> p, lse = softmax_weights(np.array([0.0, -np.inf, np.log(3.0)]))
    >>> bool(np.allclose(p[[0, 2]], [0.25, 0.75])), bool(p[1] == 0.0), round(lse, 10)
    (True, True, 1.3862943611)
    """
    lse = logsumexp(z)
    if not np.isfinite(lse):
        raise SolverError(
            f"the tilted distribution cannot be normalized: log-partition = {lse}; the reference "
            "p0 has no mass (all -inf) or the Bellman error overflowed"
        )
    return np.exp(z - lse), lse


class LogKernel:
    r"""The transposed transition kernel in log space: :math:`\log (P^\top x)` from :math:`\log x`.

    .. math::

        \log (P^\top x)(s') = \log \sum_{(s,a):\,P(s'\mid s,a)>0}
        \exp\big(\log P(s'\mid s,a) + \log x(s,a)\big),

    a segment log-sum-exp over the incoming transitions of each state, vectorized with
    ``np.maximum.reduceat`` / ``np.add.reduceat``. Exact also where :math:`x` spans
    :math:`e^{-1000}` to 1 (a plain ``P.T @ exp(log x)`` would lose the tiny entries); a state with
    no incoming mass gives ``-inf``.

    Examples
    --------
    >>> P = sp.csr_matrix(np.array([[0.5, 0.5], [0.0, 1.0]]))  # S = 2, A = 1
    >>> LogKernel(P).transpose_logmatvec(np.log([1.0, 2.0]) - 1000.0) + 1000.0
    array([-0.69314718,  0.91629073])
    """

    def __init__(self, P: sp.csr_matrix) -> None:
        PT = sp.csr_matrix(P.T)
        PT.sum_duplicates()
        PT.eliminate_zeros()
        self._rows = PT.indices  # the (s, a) row of P feeding each entry
        self._log_data = np.log(PT.data)
        counts = np.diff(PT.indptr)
        self._nonempty = np.flatnonzero(counts > 0)
        self._starts = PT.indptr[:-1][self._nonempty]
        self._num_states = PT.shape[0]

    def transpose_logmatvec(self, log_x: np.ndarray) -> np.ndarray:
        """``log(P.T @ exp(log_x))`` for ``log_x`` of shape ``(S*A,)``, without underflow."""
        out = np.full(self._num_states, -np.inf)
        if self._rows.size == 0:
            return out
        terms = self._log_data + log_x[self._rows]
        peak = np.maximum.reduceat(terms, self._starts)
        shift = np.where(np.isfinite(peak), peak, 0.0)
        counts = np.diff(np.append(self._starts, terms.size))
        with np.errstate(divide="ignore"):
            sums = np.add.reduceat(np.exp(terms - np.repeat(shift, counts)), self._starts)
            out[self._nonempty] = np.log(sums) + shift
        return out


def kl_divergence(p: np.ndarray, log_p: np.ndarray, log_q: np.ndarray) -> float:
    r""":math:`\mathrm{KL}(p\,\|\,q) = \sum p (\log p - \log q)` with :math:`0 \log 0 = 0`.

    Returns ``inf`` when ``p`` has mass where ``q`` has none.

    >>> p = np.array([0.5, 0.5, 0.0])
    >>> round(kl_divergence(p, safe_log(p), np.log([0.25, 0.25, 0.5])), 12)  # log 2
    0.69314718056
    """
    mask = p > 0.0
    if np.any(np.isneginf(log_q[mask])):
        return float("inf")
    return float(np.sum(p[mask] * (log_p[mask] - log_q[mask])))


# --------------------------------------------------------------------------------------------
# input checks
# --------------------------------------------------------------------------------------------


def check_log_distribution(name: str, log_p, shape: tuple[int, ...]) -> np.ndarray:
    """Validate a log-distribution over ``shape`` (finite or ``-inf``, logsumexp 0); normalize it.

    Raises
    ------
    InvalidInputError
        Wrong shape, NaN or ``+inf`` entries, no mass, or a total mass off 1 by more than
        :data:`LOG_NORMALIZATION_ATOL` (in log space).

    Examples
    --------
    >>> check_log_distribution("log_p0", np.log([0.5, 0.5]), (2,))
    array([-0.69314718, -0.69314718])
    >>> check_log_distribution("log_p0", [0.0, 0.0], (2,))
    Traceback (most recent call last):
    ...
    exactrl.errors.InvalidInputError: log_p0 must be the logarithm of a distribution \
(logsumexp = 0 within 1e-06); got logsumexp = 0.693147. Pass log(p) of a p that sums to 1
    """
    array = np.array(log_p, dtype=np.float64)
    if array.shape != shape:
        raise InvalidInputError(
            f"{name} must have shape {shape}; got {array.shape}. It is the logarithm of a "
            "distribution over state-action pairs, laid out as (S, A) (or flat s*A + a)"
            if len(shape) == 2
            else f"{name} must have shape {shape}; got {array.shape}"
        )
    bad = np.isnan(array) | (array == np.inf)
    if bad.any():
        where = tuple(int(i) for i in np.argwhere(bad)[0])
        raise InvalidInputError(
            f"{name} must be finite or -inf (log of a probability); got {array[where]} at {where}"
        )
    total = logsumexp(array)
    if not np.isfinite(total):
        raise InvalidInputError(f"{name} puts no mass anywhere (every entry is -inf)")
    if abs(total) > LOG_NORMALIZATION_ATOL:
        raise InvalidInputError(
            f"{name} must be the logarithm of a distribution (logsumexp = 0 within "
            f"{LOG_NORMALIZATION_ATOL:g}); got logsumexp = {total:g}. Pass log(p) of a p that "
            "sums to 1"
        )
    return array - total


def check_log_policy(name: str, log_pi, S: int, A: int) -> np.ndarray:
    """Validate ``(S, A)`` log-probabilities whose rows are distributions; normalize each row.

    >>> check_log_policy("log_pi0", [[0.0, -np.inf]], 1, 2)
    array([[  0., -inf]])
    >>> check_log_policy("log_pi0", [[0.0, 0.0]], 1, 2)
    Traceback (most recent call last):
    ...
    exactrl.errors.InvalidInputError: log_pi0 must hold log-probabilities whose rows sum to 1 \
(row logsumexp = 0 within 1e-06); row s = 0 has logsumexp = 0.693147
    """
    array = np.array(log_pi, dtype=np.float64)
    if array.shape != (S, A):
        raise InvalidInputError(f"{name} must have shape (S, A) = ({S}, {A}); got {array.shape}")
    bad = np.isnan(array) | (array == np.inf)
    if bad.any():
        s, a = np.argwhere(bad)[0]
        raise InvalidInputError(
            f"{name} must be finite or -inf (log of a probability); got {array[s, a]} at "
            f"(s, a) = ({s}, {a})"
        )
    rows = row_logsumexp(array)
    off = np.flatnonzero(~(np.abs(rows) <= LOG_NORMALIZATION_ATOL))
    if off.size:
        s = int(off[0])
        raise InvalidInputError(
            f"{name} must hold log-probabilities whose rows sum to 1 (row logsumexp = 0 within "
            f"{LOG_NORMALIZATION_ATOL:g}); row s = {s} has logsumexp = {rows[s]:g}"
        )
    return array - rows[:, None]


def demanded_states(mdp: TabularMDP, supported_pairs: np.ndarray) -> np.ndarray:
    r"""States the flow constraint sends mass to: :math:`(1-\gamma)\nu_0(s) > 0` or a supported
    pair moves there, :math:`\gamma\,(P^\top 1_{p_0 > 0})(s) > 0`. Boolean, shape ``(S,)``.

    A dual whose reference :math:`p_0` gives such a state no mass has no minimizer.

    >>> mdp = TabularMDP(P=np.eye(2)[[1, 1]][:, None, :], r=[[0.0], [0.0]], gamma=0.5,
    ...                  nu0=[1.0, 0.0])
    >>> demanded_states(mdp, np.array([True, False])).tolist()
    [True, True]
    """
    gamma = mdp.gamma
    demand = np.zeros(mdp.num_states, dtype=bool)
    if gamma < 1.0:
        demand |= mdp.nu0 > 0.0
    if gamma > 0.0:
        demand |= (mdp.P.T @ supported_pairs.astype(np.float64)) > 0.0
    return demand


# --------------------------------------------------------------------------------------------
# gauge
# --------------------------------------------------------------------------------------------


def gauge_direction(features: sp.csr_matrix | np.ndarray | None, n: int) -> np.ndarray | None:
    r"""A parameter direction :math:`w` with :math:`\text{features}\, w = \mathbf 1`, or ``None``.

    ``features=None`` stands for the identity (tabular, ``w = 1``). Otherwise ``w`` is the
    least-squares solution of :math:`\phi w = \mathbf 1` (LSQR), accepted when the residual is at
    most 1e-9 (one-hot aggregations give ``w = 1`` exactly). ``n`` is the number of rows.

    >>> gauge_direction(None, 3)
    array([1., 1., 1.])
    >>> w = gauge_direction(np.array([[1.0, 0.0], [1.0, 1.0]]), 2)  # w = (1, 0) up to roundoff
    >>> bool(np.abs(w - [1.0, 0.0]).max() < 1e-12)
    True
    >>> gauge_direction(np.array([[1.0], [2.0]]), 2) is None
    True
    """
    if features is None:
        return np.ones(n)
    ones = np.ones(n)
    if sp.issparse(features):
        row_sums = np.asarray(features.sum(axis=1)).ravel()
        if np.allclose(row_sums, 1.0, rtol=0, atol=1e-12) and features.nnz == n:
            return np.ones(features.shape[1])  # one-hot rows
        w = spla.lsqr(features, ones, atol=1e-14, btol=1e-14)[0]
    else:
        w = np.linalg.lstsq(features, ones, rcond=None)[0]
    if np.max(np.abs(features @ w - ones)) > 1e-9:
        return None
    return np.asarray(w, dtype=np.float64)


# --------------------------------------------------------------------------------------------
# the L-BFGS driver
# --------------------------------------------------------------------------------------------


def minimize_dual(
    fun: Callable[[np.ndarray], tuple[float, np.ndarray]],
    x0: np.ndarray,
    *,
    tol: float,
    max_iter: int,
    bounds: list[tuple[float | None, float | None]] | None = None,
    max_restarts: int = 3,
    what: str = "the dual",
) -> tuple[np.ndarray, scipy.optimize.OptimizeResult]:
    r"""Minimize a smooth convex ``fun`` (returning ``(value, grad)``) with L-BFGS-B.

    Runs until the projected gradient's largest entry is at most ``tol`` (``gtol``) or the
    function values stop resolving progress (float64 roundoff: ``ftol`` 1e-15, or a failed line
    search); then it restarts from the current point with a fresh Hessian memory, at most
    ``max_restarts`` times, as long as a run still moves. Roundoff in :math:`G` limits L-BFGS
    to gradients of about
    :math:`\sqrt{\epsilon_{\text{mach}}\,\lambda}`; the callers certify (and, where affordable,
    polish with :func:`newton_polish`) afterwards.

    Returns
    -------
    x : ndarray
        The last iterate.
    result : scipy.optimize.OptimizeResult
        Of the last run, with ``nit`` and ``nfev`` summed over the restarts.

    Raises
    ------
    SolverError
        When the iteration limit is reached with the gradient above ``tol`` or the objective is
        not finite; the message carries L-BFGS-B's own.

    Examples
    --------
    >>> x, result = minimize_dual(lambda x: (float(x @ x), 2 * x), np.ones(3), tol=1e-10,
    ...                           max_iter=100)
    >>> bool(np.allclose(x, 0.0)), bool(result.success)
    (True, True)
    """
    x = np.asarray(x0, dtype=np.float64)
    nit = nfev = 0
    result = None
    for _ in range(max_restarts + 1):
        result = scipy.optimize.minimize(
            fun,
            x,
            jac=True,
            method="L-BFGS-B",
            bounds=bounds,
            options={
                "maxiter": max(max_iter - nit, 1),
                "gtol": tol,
                "ftol": 1e-15,
                # L-BFGS-B's own work is O(maxcor * n) per iteration; on 10^5+ parameters
                # it dominates the dual's evaluation, so fewer correction pairs there.
                "maxcor": 20 if x.size <= 10_000 else 5,
                "maxls": 40,
            },
        )
        nit += int(result.nit)
        nfev += int(result.nfev)
        x = result.x
        grad_max = float(np.max(np.abs(result.jac), initial=0.0))
        if not np.isfinite(result.fun) or not np.all(np.isfinite(x)):
            raise SolverError(
                f"L-BFGS-B on {what} reached a non-finite point (value {result.fun}); the dual "
                "may be unbounded below: check that p0 covers every pair the flow reaches"
            )
        progressed = result.nit > 1
        if grad_max <= tol or not progressed or nit >= max_iter:
            if nit >= max_iter and grad_max > tol:
                raise SolverError(
                    f"L-BFGS-B did not minimize {what} within max_iter = {max_iter} iterations "
                    f"({result.message}); largest gradient entry {grad_max:.3g}, tol = {tol:g}. "
                    "Raise max_iter (a keyword of the step functions reps_step / qreps_step, "
                    "from Python), or check that the dual has a minimizer (p0 must cover "
                    "every pair the flow reaches)"
                )
            break
    result.nit = nit
    result.nfev = nfev
    return x, result


def newton_polish(
    grad: Callable[[np.ndarray], np.ndarray],
    hessian: Callable[[np.ndarray], tuple[sp.csr_matrix, np.ndarray, np.ndarray]],
    merit: Callable[[np.ndarray], float],
    x: np.ndarray,
    *,
    target: float,
    max_steps: int = 30,
) -> tuple[np.ndarray, int]:
    r"""Newton steps on a gradient equation, from an L-BFGS point, until ``merit(x) <= target``.

    L-BFGS stops where the *values* of the dual no longer resolve progress; Newton's method needs
    only gradients, which float64 resolves to near machine precision, so a few steps take the
    flow residual from about 1e-8 to 1e-13. The Hessian comes as a sparse part plus a low-rank
    correction, :math:`H = B + U\,\mathrm{diag}(c)\,U^\top` (the rank-one term of a softmax, and a
    gauge term :math:`\beta w w^\top` that removes the flat direction), and is solved by the
    Woodbury identity with one sparse LU of :math:`B + \tau I` (:math:`\tau` = 1e-13 of B's largest
    diagonal entry: B is singular on the inactive pairs and, for γ = 1, along the constants).
    A step is halved until the merit decreases; returns ``(x, steps)`` when the target is met,
    when no step helps, or after ``max_steps``.
    """
    import scipy.sparse.linalg as spla_

    value = merit(x)
    steps = 0
    while value > target and steps < max_steps:
        g = grad(x)
        B, U, c = hessian(x)
        n = B.shape[0]
        diag = B.diagonal()
        tau = 1e-13 * max(float(np.max(np.abs(diag), initial=0.0)), 1e-300)
        inactive = np.abs(diag) <= tau
        B = (B + sp.diags(np.where(inactive, 1.0, tau))).tocsc()
        try:
            lu = spla_.splu(B)
        except RuntimeError:
            break
        Binv_g = lu.solve(-g)
        if U.size:
            Binv_U = lu.solve(np.ascontiguousarray(U))
            small = np.diag(1.0 / c) + U.T @ Binv_U
            try:
                correction = Binv_U @ np.linalg.solve(small, U.T @ Binv_g)
            except np.linalg.LinAlgError:
                break
            step = Binv_g - correction
        else:
            step = Binv_g
        step[inactive[:n]] = 0.0
        if not np.all(np.isfinite(step)):
            break
        for _ in range(30):
            candidate = x + step
            new = merit(candidate)
            if new < value:
                break
            step = step / 2
        else:
            break
        x, value = candidate, new
        steps += 1
    return x, steps


# --------------------------------------------------------------------------------------------
# the result of one step
# --------------------------------------------------------------------------------------------


@dataclasses.dataclass(frozen=True, eq=False)
class DualStep:
    r"""One REPS or Q-REPS step: the dual minimizer and the primal solution it implies.

    Attributes
    ----------
    theta : ndarray, shape (m,)
        The gauge-fixed minimizer (for constrained REPS without :math:`\eta`).
    Q : ndarray, shape (S, A), or None
        :math:`\phi\theta` for Q-REPS; ``None`` for REPS, which has no Q.
    V : ndarray, shape (S,)
        :math:`V_\theta` (Q-REPS: the soft maximum of Q under :math:`\pi_0`;
        REPS: :math:`\psi\theta`).
    p : ndarray, shape (S, A)
        :math:`p^* \propto p_0 e^{\eta\Delta}` (REPS: :math:`p_0 e^{\eta\delta}`), summing to 1.
    policy : ndarray, shape (S, A)
        Q-REPS: :math:`\pi^* = \pi_0 e^{\alpha(Q - V)}`; REPS: :math:`p^*/\sum_a p^*`
        (uniform where a state has no mass).
    objective : float
        The dual value at the minimizer (invariant under the gauge).
    primal_value : float
        The primal objective at the implied primal point.
    certificate : Mapping[str, float]
        ``flow_residual`` (one meaning on every route: the step's flow constraint at the
        point θ* implies; tabular features: :math:`\max|\log d_\theta - \log p_\theta|` over the
        support, log space; with features the feature flow :math:`\|\phi^\top(d_\theta -
        p_\theta)\|_\infty`), ``duality_gap``, ``grad_norm``, ``gauge`` and the solver-specific
        entries.
    iterations : int
        L-BFGS-B iterations (over all restarts).
    eta : float
        The temperature used (learned, for constrained REPS).
    log_p, log_policy : ndarray or None
        :math:`\log p^*` and :math:`\log\pi^*`, exact where ``p`` underflows (the iterated
        algorithms feed these to the next step).
    status : str
        ``"optimal"`` when the stopping rule was met (the step is solved and certified; for an
        iterated algorithm this becomes ``steps_status``, see :func:`convergence`).
    """

    theta: np.ndarray
    Q: np.ndarray | None
    V: np.ndarray
    p: np.ndarray
    policy: np.ndarray
    objective: float
    primal_value: float
    certificate: Mapping[str, float]
    iterations: int
    eta: float
    log_p: np.ndarray | None = None
    log_policy: np.ndarray | None = None
    status: str = "optimal"
    extras: Mapping[str, Any] = dataclasses.field(default_factory=dict)

    def __post_init__(self) -> None:
        for name in ("theta", "Q", "V", "p", "policy", "log_p", "log_policy"):
            value = getattr(self, name)
            if value is not None:
                array = np.array(value, dtype=np.float64)
                array.flags.writeable = False
                object.__setattr__(self, name, array)
        object.__setattr__(
            self,
            "certificate",
            types.MappingProxyType({k: float(v) for k, v in self.certificate.items()}),
        )
        object.__setattr__(self, "extras", types.MappingProxyType(dict(self.extras)))
        object.__setattr__(self, "objective", float(self.objective))
        object.__setattr__(self, "primal_value", float(self.primal_value))
        object.__setattr__(self, "eta", float(self.eta))


# --------------------------------------------------------------------------------------------
# the iterated algorithms
# --------------------------------------------------------------------------------------------

#: The discount at which γ = 1 MDPs are solved for their optimal policy (a Blackwell-optimal
#: policy is optimal for every discount above some γ0 < 1, and is average-reward optimal).
BLACKWELL_GAMMA = 1.0 - 1e-6


def reference_tol(mdp: TabularMDP) -> float:
    r"""The certified accuracy asked of the reference :math:`V^*`: 1e-10, or what float64 allows.

    Policy iteration certifies :math:`\|V - V^*\|_\infty \le \|TV - V\|_\infty/(1-\gamma)`, and
    the evaluation residual cannot go below about :math:`10^{-16}\,\|V\|_\infty \approx
    10^{-16} r_{\max}/(1-\gamma)`; so near γ = 1 the bound cannot beat
    :math:`\sim 10^{-16} r_{\max}/(1-\gamma)^2` (γ = 0.9999, r up to 10: 1e-7). The reference asks
    for 10 times that when it exceeds 1e-10 (a relative accuracy of about 1e-11 of V).

    >>> from exactrl import envs
    >>> reference_tol(envs.make("nchain"))
    1e-10
    >>> print(f"{reference_tol(envs.make('nchain', gamma=0.9999)):.3g}")
    8.4e-07
    """
    r_max = max(1.0, float(np.max(np.abs(mdp.finite_r), initial=0.0)))
    return max(1e-10, 1e-15 * r_max / (1.0 - mdp.gamma) ** 2)


def optimal_reference(mdp: TabularMDP) -> tuple[float, np.ndarray]:
    r"""``(J*, pi*)``: the optimal value from :math:`\nu_0` and a deterministic optimal policy.

    γ < 1: policy iteration (:func:`exactrl.dp.policy_iteration`), :math:`J^* = \langle\nu_0,
    V^*\rangle`. γ = 1: multichain policy iteration (:func:`exactrl.dp.multichain_policy_iteration`,
    certified by its gain and bias residuals), :math:`J^* = \langle\nu_0, g^*\rangle`, started
    from the optimal policy at :data:`BLACKWELL_GAMMA` (optimal already whenever that discount
    lies above the MDP's Blackwell threshold, so that the iteration usually stops at once).

    >>> from exactrl import envs
    >>> round(optimal_reference(envs.make("nchain", gamma=1.0))[0], 10)
    3.6768
    """
    if mdp.gamma < 1.0:
        solution = dp.policy_iteration(mdp, tol=reference_tol(mdp))
        return float(mdp.nu0 @ solution.V), np.asarray(solution.policy)
    start = dp.policy_iteration(mdp.replace(gamma=BLACKWELL_GAMMA), tol=1.0).policy
    solution = dp.multichain_policy_iteration(mdp, policy0=start)
    return float(solution.extras["gain"]), np.asarray(solution.policy)


#: The iterates of REPS/Q-REPS count as converged (``converged``) when
#: :math:`J^* - J(\pi_K) \le` ``CONVERGED_RTOL`` :math:`|J^*| +` ``CONVERGED_ATOL``: π_K is
#: optimal to 6 significant digits of J*. The absolute term is the accuracy of the reference
#: J* itself (:func:`reference_tol`'s floor), so that J* = 0 with a gap of 1e-16 converges.
CONVERGED_RTOL = 1e-6
CONVERGED_ATOL = 1e-10


def convergence(
    J_star: float, J_last: float, step_statuses: list[str]
) -> tuple[dict[str, Any], str]:
    r"""Where the iterates of REPS/Q-REPS stand: ``(extras, status)``.

    Two different statements, kept apart:

    - ``steps_status`` (and the Solution's ``status``, which equals it): ``"optimal"`` when each
      of the K exact steps was solved and certified (its own stopping rule met), else the first
      other status of a step (``"inaccurate"``). It says nothing about π_K.
    - ``converged``: whether π_K reached an optimal policy, :math:`J^* - J(\pi_K) \le
      \text{tol} =` :data:`CONVERGED_RTOL` :math:`|J^*| +` :data:`CONVERGED_ATOL`
      (``convergence_tol``); the gap itself is the certificate's ``policy_gap``.

    >>> extras, status = convergence(1.437, 2.5e-17, ["optimal"] * 20)
    >>> status, extras["steps_status"], extras["converged"]
    ('optimal', 'optimal', False)
    >>> convergence(354.768, 354.768, ["optimal", "inaccurate"])[0]["converged"]
    True
    """
    steps_status = next((s for s in step_statuses if s != "optimal"), "optimal")
    tol = CONVERGED_RTOL * abs(J_star) + CONVERGED_ATOL
    extras = {
        "steps_status": steps_status,
        "converged": bool(J_star - J_last <= tol),
        "convergence_tol": float(tol),
    }
    return extras, steps_status


def check_iterations(iterations) -> int:
    """A positive number of mirror-descent steps."""
    if (
        isinstance(iterations, bool)
        or not isinstance(iterations, int | np.integer)
        or (iterations < 1)
    ):
        raise InvalidInputError(
            f"iterations must be a positive integer (the number of steps K); got {iterations!r}"
        )
    return int(iterations)


def check_policy0(mdp: TabularMDP, pi0) -> np.ndarray:
    """The start policy: uniform over the feasible actions by default
    (:meth:`~exactrl.mdp.TabularMDP.uniform_policy`), else a validated ``(S, A)``
    row-stochastic array with no mass on an infeasible action."""
    if pi0 is None:
        return mdp.uniform_policy()
    policy = dp._check_policy(mdp, pi0, "pi0")
    check_policy_support(mdp, policy, "pi0")
    return policy


def default_log_pi0(mdp: TabularMDP) -> np.ndarray:
    r""":math:`\log\pi_0` of the default reference policy: uniform over the feasible actions,
    ``-inf`` on infeasible pairs.

    >>> log_pi0 = default_log_pi0(TabularMDP(P=np.ones((1, 2, 1)), r=[[0.0, -np.inf]], gamma=0.5))
    >>> np.exp(log_pi0).tolist()
    [[1.0, 0.0]]
    """
    count = mdp.actions.sum(axis=1)
    return np.where(mdp.actions, -np.log(count)[:, None], -np.inf)  # -log A: as before masks


def check_reference_support(mdp: TabularMDP, log_x: np.ndarray, name: str) -> None:
    """Raise :class:`~exactrl.errors.InvalidInputError` when the log-distribution (or log-policy)
    ``log_x`` (S, A) is finite on an infeasible pair: a reference must leave those out."""
    if not mdp.has_infeasible:
        return
    bad = np.argwhere(np.isfinite(log_x) & ~mdp.actions)
    if bad.size:
        s, a = (int(i) for i in bad[0])
        raise InvalidInputError(
            f"{name} must be -inf (no mass) on infeasible actions: violated for (s, a) = "
            f"({s}, {a}), {name}[s, a] = {log_x[s, a]:g} ({bad.shape[0]} such pairs); action {a} "
            f"is not available in state {s}"
        )


def log_occupancy(mdp: TabularMDP, policy: np.ndarray) -> np.ndarray:
    """``log`` of the occupancy measure of ``policy`` (``-inf`` where it has no mass), (S, A)."""
    p = dp.occupancy_measure(mdp, policy)
    return safe_log(p) - float(np.log(p.sum()))


# --------------------------------------------------------------------------------------------
# the Newton routes of tabular steps with γ < 1 (exactrl.qreps, exactrl.reps)
# --------------------------------------------------------------------------------------------


#: The Newton routes (tabular, γ < 1) stop when every residual of their log-space equations is
#: at most this, relative to the size of the unknowns (a few float64 roundoffs).
NEWTON_TOL = 1e-13

#: Their start solves the soft Bellman equation for a start state distribution to this relative
#: accuracy only: the joint Newton steps finish it, and each start step costs an LU (measured on
#: a 31k-state maze, Q-REPS, eta = 10: 1e-8 takes 7 start + 7 joint steps, 1e-2 takes 2 + 8,
#: 25% less).
NEWTON_START_TOL = 1e-2

#: At most this many steps in each of the two Newton phases.
NEWTON_MAX_STEPS = 50


def segment_logsumexp(z: np.ndarray, starts: np.ndarray) -> np.ndarray:
    r""":math:`\log\sum e^{z}` over the consecutive segments of ``z`` that begin at ``starts``."""
    peak = np.maximum.reduceat(z, starts)
    shift = np.where(np.isfinite(peak), peak, 0.0)
    counts = np.diff(np.append(starts, z.size))
    with np.errstate(divide="ignore"):
        return np.log(np.add.reduceat(np.exp(z - np.repeat(shift, counts)), starts)) + shift


def sparse_lu(matrix: sp.csc_matrix, *, symmetric: bool):
    r"""Sparse LU (SuperLU) for the Newton routes of :mod:`exactrl.qreps` and :mod:`exactrl.reps`.

    ``symmetric``: the pattern is symmetric (the Schur complement); then minimum degree on
    :math:`A + A^\top` with a preference for diagonal pivots (threshold 0.1) halves the fill
    of COLAMD's column ordering (10^5-state maze: 6.6e6 entries against 1.5e7, 0.8 s against
    1.2 s). :math:`I - \gamma\Pi P` keeps SuperLU's default (COLAMD, faster there).
    """
    import scipy.sparse.linalg as spla

    if not symmetric:
        return spla.splu(matrix)
    return spla.splu(
        matrix,
        permc_spec="MMD_AT_PLUS_A",
        diag_pivot_thresh=0.1,
        options={"SymmetricMode": True},
    )


class FlowSupport:
    r"""The demanded states and supported pairs of a tabular step, restricted and in log space.

    :math:`\mathcal D` (``states``, ``n`` of them) are the states the flow of the supported
    pairs :math:`\mathcal K = \{(s,a): p_0(s,a) > 0\}` (``pairs``, sorted by state) reaches;
    ``at`` is each pair's state in :math:`\mathcal D`, ``starts`` where each state's pairs
    begin. ``r``, ``P`` (pairs x demanded states), its transpose, the pair-to-state matrix ``E``,
    :math:`(1-\gamma)\nu_0` and the logs the flow equations need. ``applicable`` is False when
    p0 puts mass on a state no flow reaches or a demanded state has no p0 mass (then the dual has
    no minimizer, and the L-BFGS routes report it).
    """

    def __init__(self, mdp: TabularMDP, log_p0: np.ndarray) -> None:
        S, A, gamma = mdp.num_states, mdp.num_actions, mdp.gamma
        active = np.isfinite(log_p0)
        demanded = demanded_states(mdp, active.ravel())
        self.applicable = not (active & ~demanded[:, None]).any()
        if not self.applicable:
            return
        self.gamma = gamma
        self.states = np.flatnonzero(demanded)
        n = self.n = self.states.size
        position = np.full(S, -1)
        position[self.states] = np.arange(n)
        self.pairs = np.flatnonzero(active.ravel())
        self.at = position[self.pairs // A]  # the demanded state of each pair, nondecreasing
        self.starts = np.flatnonzero(np.r_[True, self.at[1:] != self.at[:-1]])
        if self.starts.size != n:  # a demanded state without p0 mass (rejected before)
            self.applicable = False
            return
        self.r = mdp.r.ravel()[self.pairs]
        P = mdp.P[self.pairs]
        if n < S:
            P = P[:, self.states]  # supported pairs only lead to demanded states
        self.P = sp.csr_matrix(P)
        PT = sp.csr_matrix(self.P.T)
        self.PT, self.PT_rows = PT, np.repeat(np.arange(n), np.diff(PT.indptr))
        self.kernel = LogKernel(self.P)
        K = self.pairs.size
        self.E = sp.csr_matrix((np.ones(K), (np.arange(K), self.at)), shape=(K, n))
        self.eye = sp.identity(n, format="csr")
        with np.errstate(divide="ignore"):
            self.nu_term = (1.0 - gamma) * mdp.nu0[self.states]
            self.log_nu = np.log(self.nu_term)
            self.log_gamma = np.log(gamma) if gamma > 0.0 else -np.inf
        self.mu0_log = segment_logsumexp(log_p0.ravel()[self.pairs], self.starts)
