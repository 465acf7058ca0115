r"""Exact dynamic programming on sparse transition kernels.

The Bellman equation
--------------------
For a policy :math:`\pi` let :math:`P_\pi(s' \mid s) = \sum_a \pi(a \mid s) P(s' \mid s, a)` and
:math:`r_\pi(s) = \sum_a \pi(a \mid s) r(s, a)`. Its value is the unique solution of the linear
system

.. math::

    (I - \gamma P_\pi)\, V^\pi = r_\pi, \qquad 0 \le \gamma < 1,

and the optimal value :math:`V^*` is the unique fixed point of the Bellman optimality operator

.. math::

    (TV)(s) = \max_a Q_V(s, a), \qquad Q_V = r + \gamma P V \quad(\texttt{mdp.backup(V)}),

a :math:`\gamma`-contraction in the sup norm (Puterman 1994, §6.2). A policy that is greedy for
:math:`V^*` is optimal.

The certificate
---------------
For any :math:`V` let :math:`\delta = TV - V`. Monotonicity of :math:`T` and
:math:`T(V + c\mathbf 1) = TV + \gamma c\mathbf 1` give, elementwise (MacQueen 1966; Porteus 1971),

.. math::

    V + \frac{\min \delta}{1-\gamma} \;\le\; V^* \;\le\; V + \frac{\max \delta}{1-\gamma},
    \qquad\text{so}\qquad \|V - V^*\|_\infty \le \frac{\|TV - V\|_\infty}{1-\gamma}.

The certificate of every DP solver here is this bound (:func:`certify`), computed from the
*returned* V by one more backup, so it does not trust the solver's own bookkeeping.

Value iteration with the midpoint shift
---------------------------------------
Plain value iteration :math:`V_{k+1} = TV_k` only shrinks :math:`\|\delta_k\|_\infty` by
:math:`\gamma` per sweep, and a stop on the *span* of :math:`\delta` (as in pymdptoolbox) says
nothing about :math:`V_k` itself: the iterate can sit far from :math:`V^*` by a constant. We
instead move every iterate to the midpoint of its MacQueen bounds,

.. math::

    W_k = V_k + c_k \mathbf 1,\qquad c_k = \frac{\max\delta_k + \min\delta_k}{2(1-\gamma)},
    \qquad TW_k - W_k = \delta_k - \frac{\max\delta_k + \min\delta_k}{2}\mathbf 1,

so :math:`\|TW_k - W_k\|_\infty = \operatorname{sp}(\delta_k)/2`, known without another backup
because :math:`TW_k = TV_k + \gamma c_k`. We stop when
:math:`\operatorname{sp}(\delta_k) / (2(1-\gamma)) \le \mathrm{tol}` and return :math:`W_k`; the
stopping quantity *is* the certified bound :math:`\|TW_k - W_k\|_\infty/(1-\gamma)` of the returned
vector, re-checked by :func:`certify`. The next iterate is :math:`V_{k+1} = TW_k`. Since the span
contracts at least by :math:`\gamma` per sweep (faster when the chain mixes), this costs about as
many sweeps as the span stop while certifying :math:`\|W_k - V^*\|_\infty \le \mathrm{tol}`.

Policy iteration with a strict-improvement rule
-----------------------------------------------
Howard's policy iteration evaluates :math:`\pi_k` exactly and switches to a greedy action. In
floating point, tied actions have Q values that differ by roundoff, so a naive argmax can flip
between them forever (QuantEcon's ``DiscreteDP.policy_iteration`` does, until ``max_iter``). Here
the evaluation returns V with a residual :math:`\rho = \|(I - \gamma P_\pi) V - r_\pi\|_\infty`,
which implies :math:`\|V - V^\pi\|_\infty \le \rho/(1-\gamma)`, hence an error of at most
:math:`\gamma\rho/(1-\gamma)` in every Q value. A state switches only when

.. math::

    Q_V(s, a_{\mathrm{new}}) > Q_V(s, \pi_k(s)) + \theta,\qquad
    \theta = \frac{2\gamma\rho}{1-\gamma} + \theta_{\mathrm{fp}},

with :math:`\theta_{\mathrm{fp}}` the roundoff of the backup itself. Every switch is then a
*strict* improvement of the exact Q values, so :math:`V^{\pi_{k+1}} \ge V^{\pi_k}` with
:math:`V^{\pi_{k+1}} \ne V^{\pi_k}` (Puterman 1994, Thm 6.4.2): no policy repeats and the method
stops after finitely many steps. When no state switches, :func:`certify` checks the result; if the
bound is above ``tol`` (possible only through near-ties within :math:`\theta`), the evaluation is
tightened by a factor of 100 and the improvement step repeated.

Policy evaluation is a sparse direct (SuperLU) solve up to :data:`DIRECT_SOLVE_MAX_STATES`
states. Beyond that, BiCGSTAB warm-started with the previous V, which converges fast on chains that
mix well (whose LU factors would fill in); if it has not converged within :data:`KRYLOV_BUDGET`
iterations (slowly mixing chains such as mazes, where a Krylov method needs about one iteration per
step of the longest path), a sparse direct solve takes over: such chains are near-planar and their
factors stay sparse (an 8·10^5-state maze at slip 0.2 factors in about 2 s; ILU-preconditioned
GMRES took 35 s there). Every route ends with the explicit residual check.

Modified policy iteration
-------------------------
Between two greedy steps, MPI applies the fixed policy's operator :math:`T_\pi` ``m`` times
(``m = 1`` is value iteration; Puterman 1994, §6.5). With the same midpoint shift as value
iteration — a constant commutes with :math:`T_\pi` up to the factor :math:`\gamma` — it stops on
the same certified bound. The numba backend (:mod:`exactrl._gauss_seidel`, the default from
:math:`SA \ge 1000`) runs Gauss-Seidel sweeps on deep MDPs and Jacobi sweeps on shallow ones.

Finite horizon
--------------
With T decision stages and a terminal value :math:`V_T` there is no fixed point to approach:
:func:`backward_induction` applies T backups, :math:`V_t = \max_a (r + \gamma P V_{t+1})`, and
returns the time-indexed values and greedy policies, exact up to roundoff for any
:math:`\gamma \in [0, 1]` (γ = 1 is the undiscounted total reward, a finite sum);
:func:`finite_horizon_evaluation` is the same recursion for a given time-indexed policy.

Infeasible actions
------------------
On an MDP with infeasible pairs (:mod:`exactrl.mdp`, "Infeasible actions") the Bellman operator
maximizes over the feasible actions only: ``mdp.backup`` gives :math:`Q = -\infty` on an
infeasible pair, so no row maximum, greedy policy or improvement step picks it, and every
returned ``Q`` is :math:`-\infty` there (JSON ``null``). Policy evaluation forms
:math:`r_\pi` from ``mdp.finite_r`` (a policy's zero weight on an infeasible pair adds 0, never
:math:`0 \cdot (-\infty)`), a given policy with mass on an infeasible pair is rejected, and the
certificate is unchanged: :math:`T` is still a monotone :math:`\gamma`-contraction on the
feasible actions. On MDPs without infeasible pairs nothing changes.

The average-reward case (γ = 1)
-------------------------------
Of the discounted solvers' functions, only :func:`policy_value` and :func:`occupancy_measure`
accept γ = 1 (besides the average-reward routes below and the finite-horizon ones above). They
use the Cesàro limit
:math:`d_\infty = \lim_T \frac1T \sum_{t<T} \nu_0 P_\pi^t`, computed exactly for multichain
policies: the closed strongly connected classes of :math:`P_\pi` are its recurrent classes; each
receives the probability mass that :math:`\nu_0` puts on it directly or sends into it through the
transient states (one solve with :math:`(I - P_{TT})^\top`) and spreads it by its own stationary
distribution. The average reward of :math:`\pi` from :math:`\nu_0` is :math:`\langle d_\infty,
r_\pi\rangle`. The same classes give the gain and the bias of a policy
(:func:`gain_and_bias`), and :func:`multichain_policy_iteration` (Puterman 1994, §9.2) finds the
optimal gain vector :math:`g^*` of any MDP, multichain included; the optimal average reward from
:math:`\nu_0` is :math:`\langle\nu_0, g^*\rangle`.

References
----------
M. L. Puterman, *Markov Decision Processes*, Wiley 1994, §4.5 (backward induction), §6.3 (value
iteration), §6.4 (policy iteration), §6.5 (modified policy iteration), §6.6 (bounds), §8.2 (the
Cesàro limit), §9.2 (multichain policy iteration).
J. MacQueen, "A modified dynamic programming method for Markovian decision problems", J. Math.
Anal. Appl. 14 (1966). E. L. Porteus, "Some bounds for discounted sequential decision processes",
Management Science 18 (1971).
"""

from __future__ import annotations

import dataclasses
import importlib.util
import math
import numbers
import time
import warnings
from collections.abc import Callable

import numpy as np
import scipy.sparse as sp
import scipy.sparse.linalg as spla
from scipy.sparse import csgraph

from exactrl.errors import InvalidInputError, SolverError
from exactrl.mdp import TabularMDP, check_policy_support, require_discounted
from exactrl.solution import Solution

__all__ = [
    "DIRECT_SOLVE_MAX_STATES",
    "KRYLOV_BUDGET",
    "POLICY_ATOL",
    "backward_induction",
    "certify",
    "certify_with_backup",
    "check_stochastic_rows",
    "finish_solution",
    "finite_horizon_evaluation",
    "greedy_policy",
    "modified_policy_iteration",
    "occupancy_measure",
    "policy_evaluation",
    "policy_iteration",
    "policy_value",
    "value_iteration",
]

#: How far a policy row may be from summing to one.
POLICY_ATOL = 1e-9
#: Linear systems with at most this many unknowns are solved by a sparse direct (SuperLU) solve.
DIRECT_SOLVE_MAX_STATES = 2000
#: BiCGSTAB iterations tried before switching to a sparse direct solve.
KRYLOV_BUDGET = 300
#: Refinement rounds of a Krylov solve (each restarts on the current residual).
_MAX_REFINEMENTS = 8
#: Smallest relative (2-norm) reduction asked of one Krylov round: near machine precision Krylov
#: methods stagnate, and the next refinement round, on a freshly computed residual, gets further.
_KRYLOV_RTOL_FLOOR = 1e-10
#: Relative roundoff of a residual or a backup: a few hundred units in the last place.
_ROUNDOFF = 256 * np.finfo(np.float64).eps
_MPI_BACKENDS = ("auto", "numpy", "numba")
#: S*A from which backend="auto" uses the numba Gauss-Seidel MPI (when it is installed): from
#: S*A = 5000 (random 10^3-state MDPs, 5 actions) it was already about 1.5x faster than numpy.
_NUMBA_MIN_PAIRS = 1_000

Progress = Callable[[int, float], object] | None


# --------------------------------------------------------------------------------------------
# shared helpers
# --------------------------------------------------------------------------------------------


def greedy_policy(Q: np.ndarray) -> np.ndarray:
    """The deterministic greedy policy of ``Q`` (S, A) as one-hot rows; ties go to the lowest one.

    An entry ``-inf`` (an infeasible action: ``mdp.backup`` puts it there) is never chosen in a
    row that has a finite entry, which every state of a valid MDP has, even when the finite
    entries are tied.

    >>> greedy_policy(np.array([[1.0, 2.0], [3.0, 3.0]]))
    array([[0., 1.],
           [1., 0.]])
    >>> greedy_policy(np.array([[-np.inf, 0.0, 0.0]])).tolist()
    [[0.0, 1.0, 0.0]]
    """
    Q = np.asarray(Q, dtype=np.float64)
    policy = np.zeros_like(Q)
    policy[np.arange(Q.shape[0]), np.argmax(Q, axis=1)] = 1.0
    return policy


def certify(mdp: TabularMDP, V: np.ndarray) -> dict[str, float]:
    r"""Bellman residual of ``V`` and the bound on :math:`\|V - V^*\|_\infty` it implies (γ < 1).

    Returns ``{"bellman_residual": ||TV - V||, "error_bound": ||TV - V|| / (1 - γ)}``.

    >>> mdp = TabularMDP(P=np.ones((1, 1, 1)), r=[[1.0]], gamma=0.5)
    >>> certify(mdp, np.array([1.5]))
    {'bellman_residual': 0.25, 'error_bound': 0.5}
    """
    return certify_with_backup(mdp, V)[0]


def certify_with_backup(mdp: TabularMDP, V: np.ndarray) -> tuple[dict[str, float], np.ndarray]:
    """:func:`certify` of ``V`` and the backup ``Q = r + γPV`` it was computed from, which a
    solver returns as its Q (one product with P instead of two)."""
    V = np.asarray(V, dtype=np.float64)
    Q = mdp.backup(V)
    residual = float(np.max(np.abs(_row_max(Q) - V)))
    return {"bellman_residual": residual, "error_bound": residual / (1.0 - mdp.gamma)}, Q


def _row_max(Q: np.ndarray) -> np.ndarray:
    """``Q.max(axis=1)`` of an (S, A) array, by A elementwise maxima over its columns (the same
    values; numpy's reduction along a short contiguous axis is several times slower)."""
    best = Q[:, 0].copy()
    for a in range(1, Q.shape[1]):
        np.maximum(best, Q[:, a], out=best)
    return best


def _check_tol(tol) -> float:
    if isinstance(tol, bool) or not isinstance(tol, numbers.Real) or not (0.0 < tol < math.inf):
        raise InvalidInputError(
            f"tol must be a positive finite number (e.g. 1e-8); got tol = {tol!r}"
        )
    return float(tol)


def _check_count(name: str, value, minimum: int = 1) -> int:
    if isinstance(value, bool) or not isinstance(value, numbers.Integral) or value < minimum:
        raise InvalidInputError(f"{name} must be an integer >= {minimum}; got {name} = {value!r}")
    return int(value)


def _check_progress(progress) -> None:
    if progress is not None and not callable(progress):
        raise InvalidInputError(
            f"progress must be None or a callable(iteration, residual); got {progress!r}"
        )


def _check_policy(mdp: TabularMDP, policy, name: str = "policy") -> np.ndarray:
    """A float64 copy of ``policy`` after checking shape (S, A), nonnegativity, row sums and that
    it puts no mass on an infeasible pair (:func:`exactrl.mdp.check_policy_support`)."""
    S, A = mdp.num_states, mdp.num_actions
    policy = np.array(policy, dtype=np.float64)
    if policy.shape != (S, A):
        raise InvalidInputError(f"{name} must have shape (S, A) = ({S}, {A}); got {policy.shape}")
    check_stochastic_rows(policy, name)
    check_policy_support(mdp, policy, name)
    return policy


def check_stochastic_rows(policy: np.ndarray, name: str = "policy") -> None:
    """Raise InvalidInputError unless every row of the 2-D ``policy`` is a distribution."""
    bad = np.argwhere(~(policy >= 0.0) | ~np.isfinite(policy))
    if bad.size:
        s, a = bad[0]
        raise InvalidInputError(
            f"{name} must be nonnegative and finite: violated for (s, a) = ({s}, {a}), "
            f"value = {policy[s, a]}"
        )
    sums = policy.sum(axis=1)
    off = np.flatnonzero(np.abs(sums - 1.0) > POLICY_ATOL)
    if off.size:
        s = int(off[0])
        raise InvalidInputError(
            f"{name} rows must sum to 1 (within {POLICY_ATOL:g}): violated for s = {s}, "
            f"sum = {float(sums[s])!r}; normalize each row"
        )


def _is_deterministic(policy: np.ndarray) -> bool:
    return bool(np.all((policy == 0.0) | (policy == 1.0)))


def _policy_kernel(mdp: TabularMDP, policy: np.ndarray) -> tuple[sp.csr_matrix, np.ndarray]:
    r""":math:`P_\pi` (S, S) as CSR and :math:`r_\pi` (S,) of a (checked) policy."""
    S, A = mdp.num_states, mdp.num_actions
    if _is_deterministic(policy):
        return _action_kernel(mdp, np.argmax(policy, axis=1))
    # Pi[s, s*A + a] = pi(a|s), so that P_pi = Pi @ P.
    Pi = sp.csr_matrix(
        (policy.ravel(), np.arange(S * A), np.arange(0, S * A + 1, A)), shape=(S, S * A)
    )
    P_pi = (Pi @ mdp.P).tocsr()
    P_pi.eliminate_zeros()
    # finite_r, not r: a zero weight on an infeasible pair (r = -inf) must add 0, not nan.
    return P_pi, np.einsum("sa,sa->s", policy, mdp.finite_r)


def _action_kernel(mdp: TabularMDP, actions: np.ndarray) -> tuple[sp.csr_matrix, np.ndarray]:
    """The kernel and reward of the deterministic policy s -> actions[s] (row selection of P).

    ``actions`` must be feasible (checked policies and greedy choices are): an infeasible one
    would give ``r_pi = -inf``, which the residual check of the solve rejects loudly.
    """
    S, A = mdp.num_states, mdp.num_actions
    states = np.arange(S)
    return mdp.P[states * A + actions], mdp.r[states, actions]


def _roundoff_floor(M: sp.spmatrix, b: np.ndarray, x: np.ndarray) -> float:
    """The residual float64 can certify for ``M x = b``: roundoff of computing ``b - M x``."""
    scale = float(np.max(np.abs(b), initial=0.0)) + float(abs(M).max()) * float(
        np.max(np.abs(x), initial=0.0)
    )
    return _ROUNDOFF * max(scale, np.finfo(np.float64).tiny)


def _residual(M, b, x) -> float:
    return float(np.max(np.abs(b - M @ x), initial=0.0))


def _solve(
    M: sp.csr_matrix, b: np.ndarray, x0: np.ndarray | None, target: float, what: str
) -> tuple[np.ndarray, float]:
    """Solve ``M x = b`` to ``||b - M x||_inf <= max(target, roundoff)``; return (x, residual).

    Direct SuperLU solve for small systems; otherwise BiCGSTAB from ``x0``, then, if it is slow
    (a slowly mixing, near-planar chain), the direct solve. Raises SolverError if the explicit
    residual check fails.
    """
    n = M.shape[0]
    if n <= DIRECT_SOLVE_MAX_STATES:
        x, rho = _direct(M, b, target, what)
    else:
        x = np.zeros(n) if x0 is None else np.array(x0, dtype=np.float64)
        x, rho, slow = _krylov(M, b, x, target)
        if slow and rho > max(target, _roundoff_floor(M, b, x)):
            # A slowly mixing chain (a maze: one Krylov iteration per step of the longest path).
            # Such chains are near-planar, so a sparse direct factorization stays sparse (an
            # 8e5-state maze: 2 s, residual 4e-15), while on well-mixing chains, whose factors
            # fill in, Krylov converged above and we never get here.
            x, rho = _direct(M, b, target, what)
    floor = _roundoff_floor(M, b, x)
    if not np.all(np.isfinite(x)) or rho > max(target, floor):
        raise SolverError(
            f"{what}: the linear solve did not reach the residual {max(target, floor):.3g} "
            f"(||b - M x||_inf = {rho:.3g} for n = {n} unknowns); use value iteration or "
            "modified policy iteration (exactrl solve vi / mpi) for this MDP, or a looser tol "
            "(--tol)"
        )
    return x, rho


def _direct(M: sp.csr_matrix, b: np.ndarray, target: float, what: str) -> tuple[np.ndarray, float]:
    """SuperLU solve of ``M x = b`` with up to two steps of iterative refinement."""
    with warnings.catch_warnings():
        warnings.simplefilter("error", spla.MatrixRankWarning)
        try:
            lu = spla.splu(sp.csc_matrix(M))
        except (RuntimeError, spla.MatrixRankWarning) as error:
            raise SolverError(f"{what}: the linear system is singular ({error})") from error
    x = lu.solve(b)
    rho = _residual(M, b, x)
    for _ in range(2):  # iterative refinement, rarely needed
        if rho <= max(target, _roundoff_floor(M, b, x)):
            break
        x = x + lu.solve(b - M @ x)
        rho = _residual(M, b, x)
    return x, rho


def _krylov(M, b, x, target) -> tuple[np.ndarray, float, bool]:
    """Refinement rounds of BiCGSTAB on the current residual, checked in the sup norm.

    Returns (x, sup-norm residual, whether a round ran out of iterations or broke down).
    """
    rho = _residual(M, b, x)
    for _ in range(_MAX_REFINEMENTS):
        goal = max(target, _roundoff_floor(M, b, x))
        if rho <= goal or not np.isfinite(rho):
            break
        residual = b - M @ x
        # Ask for the sup-norm reduction in the 2-norm, with room to spare; the next round, on a
        # freshly computed residual, catches any shortfall.
        rtol = max(0.1 * goal / rho, _KRYLOV_RTOL_FLOOR)
        correction, info = spla.bicgstab(M, residual, rtol=rtol, maxiter=KRYLOV_BUDGET)
        if info != 0:  # out of iterations (> 0) or a breakdown (< 0): keep the better iterate
            new_rho = _residual(M, b, x + correction)
            return (x + correction, new_rho, True) if new_rho < rho else (x, rho, True)
        candidate = x + correction
        new_rho = _residual(M, b, candidate)
        if not new_rho < rho:
            break
        stalled = new_rho > 0.9 * rho  # roundoff: further rounds cannot help
        x, rho = candidate, new_rho
        if stalled:
            break
    return x, rho, False


def _evaluate(
    mdp: TabularMDP, P_pi: sp.csr_matrix, r_pi: np.ndarray, V0, target: float, what: str
) -> tuple[np.ndarray, float]:
    r"""Solve :math:`(I - \gamma P_\pi) V = r_\pi`; return V and the sup-norm residual."""
    M = (sp.identity(mdp.num_states, format="csr") - mdp.gamma * P_pi).tocsr()
    return _solve(M, r_pi, V0, target, what)


def finish_solution(
    algorithm: str,
    mdp: TabularMDP,
    V: np.ndarray,
    *,
    tol: float,
    iterations: int,
    start: float,
    solver: str = "numpy",
    certificate: dict[str, float] | None = None,
    extra_certificate: dict[str, float] | None = None,
    extras: dict | None = None,
    Q: np.ndarray | None = None,
) -> Solution:
    """The :class:`Solution` of a DP solver that returns ``V``: Q, the greedy policy, ⟨ν0, V⟩.

    ``certificate`` is :func:`certify` of ``V``, computed here unless the solver already did it
    (on the very vector it returns); ``extra_certificate`` adds the solver's own entries. ``Q``
    is ``mdp.backup(V)``, computed here unless given (:func:`certify_with_backup` returns it).
    """
    Q = mdp.backup(V) if Q is None else Q
    certificate = dict(certify(mdp, V) if certificate is None else certificate)
    certificate["tol"] = tol
    certificate.update(extra_certificate or {})
    return Solution(
        algorithm=algorithm,
        V=V,
        Q=Q,
        policy=greedy_policy(Q),
        # numpy's pairwise sum, not a BLAS dot: the dot wakes OpenBLAS's threads, which then spin
        # for about 0.1 s on the cores of the next solve's kernels (the next 10^5-state MPI solve
        # took 35% longer, measured), and its summation order may depend on their number.
        objective=float(np.sum(mdp.nu0 * V)),
        certificate=certificate,
        solver=solver,
        status="optimal",
        iterations=iterations,
        time_s=time.perf_counter() - start,
        extras=extras or {},
    )


# --------------------------------------------------------------------------------------------
# value iteration and modified policy iteration
# --------------------------------------------------------------------------------------------


def value_iteration(
    mdp: TabularMDP,
    *,
    tol: float = 1e-8,
    max_iter: int = 100_000,
    V0: np.ndarray | None = None,
    progress: Progress = None,
) -> Solution:
    r"""Value iteration with the MacQueen midpoint shift, certified :math:`\|V - V^*\| \le` ``tol``.

    Iterates :math:`V_{k+1} = T W_k` with :math:`W_k = V_k + \frac{\max\delta_k +
    \min\delta_k}{2(1-\gamma)}`, :math:`\delta_k = TV_k - V_k`, and returns the first :math:`W_k`
    whose certified bound

    .. math::

        \|W_k - V^*\|_\infty \le \frac{\|TW_k - W_k\|_\infty}{1-\gamma}
        = \frac{\max\delta_k - \min\delta_k}{2(1-\gamma)} \le \mathrm{tol}

    (see the module docstring; the final certificate is recomputed from the returned V).

    Parameters
    ----------
    mdp : TabularMDP
        With ``gamma < 1``.
    tol : float
        The guaranteed sup-norm distance of the returned V to :math:`V^*`.
    max_iter : int
        Most Bellman sweeps.
    V0 : ndarray, shape (S,), optional
        Starting values (zeros by default).
    progress : callable(iteration, residual), optional
        Called after every sweep with the Bellman residual :math:`\|TW_k - W_k\|_\infty`.

    Returns
    -------
    Solution
        ``algorithm="vi"``; certificate ``bellman_residual``, ``error_bound``, ``tol`` and
        ``span_residual`` (:math:`\operatorname{sp}(TV - V)` of the returned V).

    Raises
    ------
    UnsupportedDiscountError
        If ``gamma = 1``.
    InvalidInputError
        For a bad ``tol``, ``max_iter``, ``V0`` or ``progress``.
    SolverError
        If ``max_iter`` sweeps do not reach ``tol``.

    Examples
    --------
    >>> mdp = TabularMDP(P=np.ones((1, 1, 1)), r=[[2.0]], gamma=0.9)
    >>> solution = value_iteration(mdp)
    >>> solution.V, solution.certificate["error_bound"] <= 1e-8
    (array([20.]), True)
    """
    start = time.perf_counter()
    require_discounted(mdp.gamma, "vi")
    tol = _check_tol(tol)
    max_iter = _check_count("max_iter", max_iter)
    _check_progress(progress)
    V = _initial_values(mdp, V0)
    V, iterations = _shifted_iteration(mdp, V, tol, max_iter, progress, None, "vi")
    return _finish_shifted("vi", mdp, V, tol, iterations, start)


def modified_policy_iteration(
    mdp: TabularMDP,
    *,
    tol: float = 1e-8,
    m: int = 20,
    max_iter: int = 100_000,
    backend: str = "auto",
    progress: Progress = None,
) -> Solution:
    r"""Modified policy iteration, certified :math:`\|V - V^*\|_\infty \le` ``tol``.

    Each iteration takes the greedy policy :math:`\pi_k` of :math:`W_k` (the midpoint-shifted
    iterate, as in :func:`value_iteration`) and applies its operator
    :math:`T_{\pi_k} V = r_{\pi_k} + \gamma P_{\pi_k} V` ``m`` times,

    .. math::

        V_{k+1} = T_{\pi_k}^{\,m}\, W_k, \qquad T_{\pi_k} W_k = T W_k,

    so ``m = 1`` is value iteration and ``m -> inf`` policy iteration (Puterman 1994, §6.5). It
    stops on the same certified bound as value iteration.

    Parameters
    ----------
    mdp : TabularMDP
        With ``gamma < 1``.
    tol : float
        The guaranteed sup-norm distance of the returned V to :math:`V^*`.
    m : int
        Sweeps of the fixed policy per improvement step (numpy backend), ``>= 1``.
    max_iter : int
        Most improvement steps (numpy) or sweeps (numba).
    backend : {"auto", "numpy", "numba"}
        ``"numba"`` delegates to :func:`exactrl._gauss_seidel.gauss_seidel_mpi` (Gauss-Seidel
        sweeps, or Jacobi sweeps with early-stopped evaluation on shallow, fast-mixing MDPs;
        ``m`` is not used); ``"auto"`` does so when ``S*A >= 1000`` and that module is
        installed, and uses numpy otherwise.
    progress : callable(iteration, residual), optional
        Called after every improvement step with the Bellman residual of the shifted iterate.

    Returns
    -------
    Solution
        ``algorithm="mpi"``; certificate as :func:`value_iteration`; ``extras["sweeps"]`` counts
        all sweeps (backups and fixed-policy sweeps).

    Raises
    ------
    UnsupportedDiscountError
        If ``gamma = 1``.
    InvalidInputError
        For a bad ``tol``, ``m``, ``max_iter``, ``backend`` or ``progress``.
    SolverError
        If ``max_iter`` steps do not reach ``tol``.

    Examples
    --------
    >>> P = np.zeros((2, 2, 2))
    >>> P[0, 0] = P[1, 0] = [1.0, 0.0]
    >>> P[0, 1] = P[1, 1] = [0.0, 1.0]
    >>> mdp = TabularMDP(P=P, r=[[0.0, 1.0], [0.0, 2.0]], gamma=0.5)
    >>> solution = modified_policy_iteration(mdp, backend="numpy")
    >>> bool(np.allclose(solution.V, [3.0, 4.0], rtol=0.0, atol=1e-8))
    True
    >>> solution.policy[:, 1].tolist()
    [1.0, 1.0]
    """
    start = time.perf_counter()
    require_discounted(mdp.gamma, "mpi")
    if not isinstance(backend, str) or backend not in _MPI_BACKENDS:
        raise InvalidInputError(
            f"backend must be one of {', '.join(map(repr, _MPI_BACKENDS))}; got {backend!r}"
        )
    tol = _check_tol(tol)
    m = _check_count("m", m)
    max_iter = _check_count("max_iter", max_iter)
    _check_progress(progress)
    numba_available = importlib.util.find_spec("exactrl._gauss_seidel") is not None
    if backend == "numba" and not numba_available:
        raise InvalidInputError(
            "backend='numba' needs exactrl._gauss_seidel, which is not installed; "
            "use backend='numpy' or 'auto'"
        )
    large = mdp.num_states * mdp.num_actions >= _NUMBA_MIN_PAIRS
    if backend == "numba" or (backend == "auto" and large and numba_available):
        from exactrl._gauss_seidel import gauss_seidel_mpi

        return gauss_seidel_mpi(mdp, tol=tol, max_iter=max_iter, progress=progress)

    V = np.zeros(mdp.num_states)
    V, iterations = _shifted_iteration(mdp, V, tol, max_iter, progress, m, "mpi")
    extras = {"m": m, "sweeps": (iterations - 1) * m + 1}
    return _finish_shifted("mpi", mdp, V, tol, iterations, start, extras)


def _finish_shifted(
    algorithm: str, mdp: TabularMDP, V, tol: float, iterations: int, start: float, extras=None
) -> Solution:
    """The Solution of a midpoint-shifted iteration, with the span of its last Bellman residual."""
    delta = mdp.backup(V).max(axis=1) - V
    return finish_solution(
        algorithm,
        mdp,
        V,
        tol=tol,
        iterations=iterations,
        start=start,
        extra_certificate={"span_residual": float(delta.max() - delta.min())},
        extras=extras,
    )


def _initial_values(mdp: TabularMDP, V0) -> np.ndarray:
    S = mdp.num_states
    if V0 is None:
        return np.zeros(S)
    V = np.array(V0, dtype=np.float64)
    if V.shape != (S,):
        raise InvalidInputError(f"V0 must have shape (S,) = ({S},); got {V.shape}")
    if not np.all(np.isfinite(V)):
        s = int(np.flatnonzero(~np.isfinite(V))[0])
        raise InvalidInputError(f"V0 must be finite: violated for s = {s}, value = {V[s]}")
    return V


def _shifted_iteration(
    mdp: TabularMDP,
    V: np.ndarray,
    tol: float,
    max_iter: int,
    progress: Progress,
    m: int | None,
    name: str,
) -> tuple[np.ndarray, int]:
    """Value iteration (``m is None``) or MPI with the midpoint shift; return (W, iterations)."""
    gamma = mdp.gamma
    residual = math.inf
    for iteration in range(1, max_iter + 1):
        Q = mdp.backup(V)
        actions = np.argmax(Q, axis=1)
        TV = Q[np.arange(mdp.num_states), actions]
        delta = TV - V
        high, low = float(delta.max()), float(delta.min())
        # Midpoint of the MacQueen bounds: W = V + c has ||TW - W|| = span(delta) / 2.
        c = (high + low) / (2.0 * (1.0 - gamma))
        V = V + c
        TV = TV + gamma * c
        residual = (high - low) / 2.0
        if progress is not None:
            progress(iteration, residual)
        if residual / (1.0 - gamma) <= tol and certify(mdp, V)["error_bound"] <= tol:
            return V, iteration
        V = TV
        if m is not None and m > 1:
            P_pi, r_pi = _action_kernel(mdp, actions)
            for _ in range(m - 1):
                V = r_pi + gamma * (P_pi @ V)
    raise SolverError(
        f"{name} did not reach tol = {tol:g} within max_iter = {max_iter} iterations: the "
        f"certified error bound is {residual / (1.0 - gamma):.3g} (Bellman residual "
        f"{residual:.3g}); raise max_iter (--max-iter), loosen tol (--tol), or use policy "
        "iteration (exactrl solve pi)"
    )


# --------------------------------------------------------------------------------------------
# policy iteration and policy evaluation
# --------------------------------------------------------------------------------------------


def policy_iteration(
    mdp: TabularMDP,
    *,
    tol: float = 1e-8,
    max_iter: int = 10_000,
    policy0: np.ndarray | None = None,
    progress: Progress = None,
) -> Solution:
    r"""Howard's policy iteration with exact evaluation and strict improvement.

    Each step solves :math:`(I - \gamma P_{\pi_k}) V = r_{\pi_k}` (residual :math:`\rho`) and
    switches state s to :math:`\arg\max_a Q_V(s, a)` only if that beats the current action by more
    than :math:`\theta = 2\gamma\rho/(1-\gamma) + \theta_{\mathrm{fp}}`, the largest error the
    evaluation can put on a Q difference; so every switch strictly improves the policy and tied
    actions never cycle. It stops when no state switches and :func:`certify` gives
    :math:`\|V - V^*\|_\infty \le` ``tol``.

    Parameters
    ----------
    mdp : TabularMDP
        With ``gamma < 1``.
    tol : float
        The guaranteed sup-norm distance of the returned V to :math:`V^*`.
    max_iter : int
        Most evaluations.
    policy0 : ndarray, shape (S, A), optional
        A deterministic (one-hot) starting policy, with no mass on an infeasible pair; by default
        the greedy policy of ``r`` (``r = -inf`` on infeasible pairs, so it picks a feasible
        action in every state).
    progress : callable(iteration, residual), optional
        Called after every evaluation with the Bellman residual :math:`\|TV - V\|_\infty`.

    Returns
    -------
    Solution
        ``algorithm="pi"``, ``policy`` the final deterministic policy (greedy for V up to ties);
        certificate ``bellman_residual``, ``error_bound``, ``tol``, ``evaluation_residual``
        (:math:`\rho` of the last evaluation) and ``improvement_threshold`` (:math:`\theta`).

    Raises
    ------
    UnsupportedDiscountError
        If ``gamma = 1``.
    InvalidInputError
        For a bad ``tol``, ``max_iter``, ``policy0`` or ``progress``.
    SolverError
        If ``max_iter`` is reached, an evaluation fails its residual check, or float64 cannot
        certify ``tol``.

    Examples
    --------
    Puterman's Example 6.2.1 (γ = 0.95): :math:`V^* = (-8.5714..., -20)`.

    >>> P = np.zeros((2, 2, 2))
    >>> P[0, 0] = [0.5, 0.5]
    >>> P[0, 1] = P[1, 0] = P[1, 1] = [0.0, 1.0]
    >>> mdp = TabularMDP(P=P, r=[[5.0, 10.0], [-1.0, -1.0]], gamma=0.95)
    >>> solution = policy_iteration(mdp)
    >>> bool(np.allclose(solution.V, [-60 / 7, -20.0], rtol=0.0, atol=1e-8))
    True
    >>> int(solution.policy[0].argmax()), solution.iterations
    (0, 2)
    """
    start = time.perf_counter()
    require_discounted(mdp.gamma, "pi")
    tol = _check_tol(tol)
    max_iter = _check_count("max_iter", max_iter)
    _check_progress(progress)
    S, gamma = mdp.num_states, mdp.gamma
    if policy0 is None:
        actions = np.argmax(mdp.r, axis=1)
    else:
        policy0 = _check_policy(mdp, policy0, "policy0")
        if not _is_deterministic(policy0):
            s = int(np.flatnonzero(policy0.max(axis=1) < 1.0)[0])
            raise InvalidInputError(
                f"policy0 must be deterministic (one-hot rows); row s = {s} is "
                f"{policy0[s].tolist()}; pass greedy_policy(policy0) or a one-hot policy"
            )
        actions = np.argmax(policy0, axis=1)
    states = np.arange(S)
    r_scale = float(np.max(np.abs(mdp.finite_r), initial=0.0))
    # Evaluation accuracy: rho <= (1-γ)^2 tol / 4 makes θ <= γ tol (1-γ) / 2, so a stop with no
    # switch certifies tol even if every non-switch were a near-tie.
    target = (1.0 - gamma) ** 2 * tol / 4.0
    V = None
    for iteration in range(1, max_iter + 1):
        P_pi, r_pi = _action_kernel(mdp, actions)
        V, rho = _evaluate(mdp, P_pi, r_pi, V, target, f"pi (evaluation {iteration})")
        Q = mdp.backup(V)
        best = np.argmax(Q, axis=1)
        gain = Q[states, best] - Q[states, actions]
        theta = 2.0 * gamma * rho / (1.0 - gamma) + _ROUNDOFF * (
            r_scale + float(np.max(np.abs(V), initial=0.0))
        )
        if progress is not None:
            progress(iteration, float(np.max(np.abs(Q[states, best] - V))))
        switch = gain > theta
        if switch.any():
            actions = np.where(switch, best, actions)
            continue
        certificate = certify(mdp, V)
        if certificate["error_bound"] <= tol:
            extra = {"evaluation_residual": rho, "improvement_threshold": theta}
            solution = finish_solution(
                "pi", mdp, V, tol=tol, iterations=iteration, start=start, extra_certificate=extra
            )
            policy = np.zeros((S, mdp.num_actions))
            policy[states, actions] = 1.0
            return dataclasses.replace(solution, policy=policy)
        floor = _ROUNDOFF * (r_scale + float(np.max(np.abs(V), initial=0.0)))
        if target <= floor:
            raise SolverError(
                f"pi stopped improving but its certified error bound "
                f"{certificate['error_bound']:.3g} exceeds tol = {tol:g}: float64 cannot "
                f"evaluate more accurately (residual {rho:.3g}); loosen tol (--tol)"
            )
        target = max(target / 100.0, floor)
    raise SolverError(
        f"pi did not converge within max_iter = {max_iter} policy evaluations; raise max_iter "
        "(--max-iter) or use modified policy iteration (exactrl solve mpi: fewer, cheaper steps "
        "on large MDPs)"
    )


def policy_evaluation(mdp: TabularMDP, policy: np.ndarray, *, tol: float = 1e-10) -> np.ndarray:
    r"""The value :math:`V^\pi` of a (stochastic) policy, with a certified residual.

    Solves

    .. math::

        (I - \gamma P_\pi)\, V = r_\pi,\qquad
        P_\pi(s'\mid s) = \sum_a \pi(a\mid s) P(s'\mid s,a),\quad
        r_\pi(s) = \sum_a \pi(a\mid s) r(s,a),

    by the solver of :func:`policy_iteration` and checks the residual
    :math:`\rho = \|(I - \gamma P_\pi) V - r_\pi\|_\infty`, which bounds
    :math:`\|V - V^\pi\|_\infty \le \rho / (1-\gamma)`.

    Parameters
    ----------
    mdp : TabularMDP
        With ``gamma < 1``.
    policy : ndarray, shape (S, A)
        Row-stochastic, with no mass on an infeasible pair.
    tol : float
        Required bound :math:`\rho/(1-\gamma)`; float64 roundoff (about
        :math:`10^{-13}\,\|V\|_\infty`) is accepted where it is larger.

    Returns
    -------
    ndarray, shape (S,)

    Raises
    ------
    UnsupportedDiscountError
        If ``gamma = 1`` (use :func:`policy_value` for the average reward).
    InvalidInputError
        For a policy of the wrong shape, with negative entries, rows not summing to 1 or mass on
        an infeasible pair (:class:`~exactrl.errors.InvalidMDPError`).
    SolverError
        If the residual check fails.

    Examples
    --------
    >>> mdp = TabularMDP(P=np.ones((1, 2, 1)), r=[[1.0, 3.0]], gamma=0.5)
    >>> policy_evaluation(mdp, np.array([[0.5, 0.5]]))
    array([4.])
    """
    require_discounted(mdp.gamma, "policy_evaluation")
    policy = _check_policy(mdp, policy)
    tol = _check_tol(tol)
    P_pi, r_pi = _policy_kernel(mdp, policy)
    V, _ = _evaluate(mdp, P_pi, r_pi, None, (1.0 - mdp.gamma) * tol, "policy_evaluation")
    return V


# --------------------------------------------------------------------------------------------
# value and occupancy of a policy, γ <= 1
# --------------------------------------------------------------------------------------------


def policy_value(mdp: TabularMDP, policy: np.ndarray) -> float:
    r"""The value of a policy from :math:`\nu_0`: discounted, or the average reward for γ = 1.

    .. math::

        \gamma < 1:\ \langle \nu_0, V^\pi \rangle, \qquad
        \gamma = 1:\ g^\pi = \lim_{T\to\infty} \frac1T\, \mathbb E_{\nu_0,\pi}\Big[\sum_{t<T}
        r(s_t, a_t)\Big] = \langle d_\infty, r_\pi \rangle,

    with :math:`d_\infty` the Cesàro limit of :math:`\nu_0 P_\pi^t`, exact also for multichain
    policies (see the module docstring).

    Parameters
    ----------
    mdp : TabularMDP
    policy : ndarray, shape (S, A)
        Row-stochastic, with no mass on an infeasible pair.

    Returns
    -------
    float

    Raises
    ------
    InvalidInputError
        For a bad policy.
    SolverError
        If a linear solve fails its residual check.

    Examples
    --------
    Two absorbing states paying 1 and 3, started half in each: average reward 2.

    >>> P = np.zeros((2, 1, 2))
    >>> P[0, 0, 0] = P[1, 0, 1] = 1.0
    >>> mdp = TabularMDP(P=P, r=[[1.0], [3.0]], gamma=1.0)
    >>> round(policy_value(mdp, np.ones((2, 1))), 12)
    2.0
    """
    policy = _check_policy(mdp, policy)
    P_pi, r_pi = _policy_kernel(mdp, policy)
    if mdp.gamma < 1.0:
        V, _ = _evaluate(mdp, P_pi, r_pi, None, (1.0 - mdp.gamma) * 1e-10, "policy_value")
        return float(mdp.nu0 @ V)
    return float(_cesaro_limit(P_pi, mdp.nu0) @ r_pi)


def occupancy_measure(mdp: TabularMDP, policy: np.ndarray) -> np.ndarray:
    r"""The normalized occupancy measure :math:`p(s, a) = d(s)\,\pi(a \mid s)` of a policy.

    .. math::

        \gamma < 1:\ d = (1-\gamma)\,(I - \gamma P_\pi^\top)^{-1} \nu_0, \qquad
        \gamma = 1:\ d = d_\infty = \lim_{T\to\infty} \frac1T \sum_{t<T} \nu_0 P_\pi^t.

    So :math:`\sum p = 1`, the flow constraint :math:`\sum_a p(s',a) = \gamma \sum_{s,a}
    P(s'\mid s,a) p(s,a) + (1-\gamma)\nu_0(s')` holds, and :math:`\langle p, r\rangle =
    (1-\gamma)\langle\nu_0, V^\pi\rangle` (for γ = 1, the average reward).

    Parameters
    ----------
    mdp : TabularMDP
    policy : ndarray, shape (S, A)
        Row-stochastic, with no mass on an infeasible pair.

    Returns
    -------
    ndarray, shape (S, A)
        Nonnegative, summing to 1 (the flow residual is certified below about 1e-13).

    Raises
    ------
    InvalidInputError
        For a bad policy.
    SolverError
        If a linear solve fails its residual check.

    Examples
    --------
    >>> P = np.zeros((2, 1, 2))
    >>> P[:, 0, 1] = 1.0
    >>> mdp = TabularMDP(P=P, r=[[0.0], [1.0]], gamma=0.5, nu0=[1.0, 0.0])
    >>> occupancy_measure(mdp, np.ones((2, 1))).ravel()
    array([0.5, 0.5])
    """
    policy = _check_policy(mdp, policy)
    P_pi, _ = _policy_kernel(mdp, policy)
    gamma, S = mdp.gamma, mdp.num_states
    if gamma < 1.0:
        M = (sp.identity(S, format="csr") - gamma * P_pi.T).tocsr()
        d, _ = _solve(M, (1.0 - gamma) * mdp.nu0, None, 1e-14, "occupancy_measure")
    else:
        d = _cesaro_limit(P_pi, mdp.nu0)
    # Roundoff can leave entries of order -1e-17 where the mass is zero.
    return np.maximum(d, 0.0)[:, None] * policy


def _cesaro_limit(P_pi: sp.csr_matrix, nu0: np.ndarray) -> np.ndarray:
    r""":math:`d_\infty = \lim_T \frac1T\sum_{t<T} \nu_0 P_\pi^t` for any (multichain) chain."""
    S = P_pi.shape[0]
    classes = _recurrent_classes(P_pi)
    recurrent = classes >= 0
    transient = np.flatnonzero(~recurrent)
    # Mass arriving in each recurrent state: directly from nu0, or from the transient states,
    # whose expected visit counts y solve (I - P_TT)^T y = nu0_T.
    arrival = np.where(recurrent, nu0, 0.0)
    if transient.size:
        P_T = P_pi[transient]
        M = (sp.identity(transient.size, format="csr") - P_T[:, transient].T).tocsr()
        y, _ = _solve(M, nu0[transient], None, 1e-14, "the transient part of the Cesàro limit")
        arrival = arrival + np.where(recurrent, P_T.T @ y, 0.0)
    count = int(classes.max()) + 1
    class_mass = np.bincount(classes[recurrent], weights=arrival[recurrent], minlength=count)
    sizes = np.bincount(classes[recurrent], minlength=count)
    d = np.zeros(S)
    single = np.flatnonzero(recurrent)[sizes[classes[recurrent]] == 1]
    d[single] = class_mass[classes[single]]
    for c in np.flatnonzero((sizes > 1) & (class_mass > 0.0)):
        members = np.flatnonzero(classes == c)
        d[members] = class_mass[c] * _stationary(P_pi[members][:, members])
    return d


#: Recurrent classes up to this size get their stationary distribution by the GTH state
#: reduction (dense, O(k^3), no subtractions: accurate on nearly decoupled chains, whose
#: transition probabilities between parts can be 1e-300); larger ones by a sparse solve.
GTH_MAX_STATES = 300


def _stationary(P_C: sp.csr_matrix) -> np.ndarray:
    r"""The stationary distribution of an irreducible chain: :math:`\mu(I - P) = 0,\ \sum\mu = 1`.

    Small chains: the Grassmann–Taksar–Heyman state reduction (Grassmann, Taksar and Heyman,
    Oper. Res. 33, 1985), which eliminates states ``k = n-1, ..., 1`` with the censored chain
    :math:`P_{ij} \leftarrow P_{ij} + P_{ik} P_{kj} / \sum_{l<k} P_{kl}` and only adds
    nonnegative numbers, so every entry of μ has a small relative error however small it is.
    Large chains: the last balance equation replaced by the normalization, one sparse solve.
    """
    k = P_C.shape[0]
    if k <= GTH_MAX_STATES:
        return _gth(P_C.toarray())
    M = (sp.identity(k, format="csr") - P_C.T).tolil()
    M[k - 1, :] = np.ones(k)
    b = np.zeros(k)
    b[k - 1] = 1.0
    mu, _ = _solve(M.tocsr(), b, np.full(k, 1.0 / k), 1e-14, "the stationary distribution")
    return np.maximum(mu, 0.0)


def _gth(P: np.ndarray) -> np.ndarray:
    """GTH state reduction of a dense irreducible stochastic matrix (see :func:`_stationary`)."""
    A = np.array(P, dtype=np.float64)
    n = A.shape[0]
    for k in range(n - 1, 0, -1):
        A[:k, k] /= A[k, :k].sum()  # > 0: the chain is irreducible
        A[:k, :k] += np.outer(A[:k, k], A[k, :k])
    mu = np.zeros(n)
    mu[0] = 1.0
    for k in range(1, n):
        mu[k] = mu[:k] @ A[:k, k]
    return mu / mu.sum()


# --------------------------------------------------------------------------------------------
# finite horizon: backward induction
# --------------------------------------------------------------------------------------------


def _check_horizon(horizon) -> int:
    if horizon is None:
        raise InvalidInputError(
            "backward induction needs the horizon T, the number of decision stages: pass "
            "horizon=T (on the command line --horizon T), an integer >= 1"
        )
    return _check_count("horizon", horizon)


def _terminal_values(mdp: TabularMDP, terminal) -> np.ndarray:
    """The terminal value V_T (S,): zeros by default, else a checked finite float64 copy."""
    S = mdp.num_states
    if terminal is None:
        return np.zeros(S)
    try:
        V = np.array(terminal, dtype=np.float64)
    except (TypeError, ValueError) as error:
        raise InvalidInputError(
            f"terminal must be an array of S = {S} finite numbers; got {terminal!r} ({error})"
        ) from None
    if V.shape != (S,):
        raise InvalidInputError(
            f"terminal must have shape (S,) = ({S},), one value per state; got {V.shape}"
        )
    if not np.all(np.isfinite(V)):
        s = int(np.flatnonzero(~np.isfinite(V))[0])
        raise InvalidInputError(f"terminal must be finite: violated for s = {s}, value = {V[s]}")
    return V


def finite_horizon_evaluation(
    mdp: TabularMDP, policy_t: np.ndarray, terminal: np.ndarray | None = None
) -> np.ndarray:
    r"""The values :math:`V^\pi_t` of a time-indexed policy over a finite horizon, exactly.

    For :math:`\pi = (\pi_0, \dots, \pi_{T-1})`, with :math:`P_{\pi_t}, r_{\pi_t}` as in the
    module docstring,

    .. math::

        V^\pi_T = V_T, \qquad V^\pi_t = r_{\pi_t} + \gamma P_{\pi_t} V^\pi_{t+1}
        \quad (t = T-1, \dots, 0),

    so :math:`V^\pi_t(s) = \mathbb E\big[\sum_{k=t}^{T-1} \gamma^{k-t} r(s_k, a_k) +
    \gamma^{T-t} V_T(s_T) \mid s_t = s\big]`. Any :math:`\gamma \in [0, 1]`; γ = 1 is the
    undiscounted total reward.

    Parameters
    ----------
    mdp : TabularMDP
    policy_t : ndarray, shape (T, S, A)
        ``policy_t[t]`` row-stochastic, the policy at stage t.
    terminal : ndarray, shape (S,), optional
        The terminal value :math:`V_T` (zeros by default).

    Returns
    -------
    ndarray, shape (T + 1, S)
        ``[V^pi_0, ..., V^pi_T]``.

    Raises
    ------
    InvalidInputError
        For a ``policy_t`` of the wrong shape or with a row that is not a distribution, or a bad
        ``terminal``.

    Examples
    --------
    One state paying 1 per step, γ = 1, three stages, terminal value 0.5:
    :math:`V^\pi_t = 3 - t + 0.5`.

    >>> mdp = TabularMDP(P=np.ones((1, 1, 1)), r=[[1.0]], gamma=1.0)
    >>> finite_horizon_evaluation(mdp, np.ones((3, 1, 1)), terminal=[0.5])[:, 0].tolist()
    [3.5, 2.5, 1.5, 0.5]
    """
    S, A = mdp.num_states, mdp.num_actions
    policy_t = np.array(policy_t, dtype=np.float64)
    if policy_t.ndim != 3 or policy_t.shape[1:] != (S, A) or policy_t.shape[0] < 1:
        raise InvalidInputError(
            f"policy_t must have shape (T, S, A) = (T, {S}, {A}) with T >= 1; got {policy_t.shape}"
        )
    horizon = policy_t.shape[0]
    V_t = np.empty((horizon + 1, S))
    V_t[horizon] = _terminal_values(mdp, terminal)
    for t in range(horizon - 1, -1, -1):
        P_pi, r_pi = _policy_kernel(mdp, _check_policy(mdp, policy_t[t], f"policy_t[{t}]"))
        V_t[t] = r_pi + mdp.gamma * (P_pi @ V_t[t + 1])
    return V_t


def backward_induction(
    mdp: TabularMDP, horizon: int, *, terminal: np.ndarray | None = None
) -> Solution:
    r"""The optimal values and policies of a T-stage problem, exactly, by backward induction.

    With the terminal value :math:`V_T` given (zeros by default), for
    :math:`t = T-1, \dots, 0`:

    .. math::

        Q_t = r + \gamma P V_{t+1} \quad(\texttt{mdp.backup}(V_{t+1})), \qquad
        V_t(s) = \max_a Q_t(s, a), \qquad
        \pi_t(s) = \min \arg\max_a Q_t(s, a),

    so :math:`V_t(s) = \max_\pi \mathbb E\big[\sum_{k=t}^{T-1} \gamma^{k-t} r(s_k, a_k) +
    \gamma^{T-t} V_T(s_T) \mid s_t = s\big]` and the deterministic, time-indexed
    :math:`(\pi_0, \dots, \pi_{T-1})` attains it (Puterman 1994, §4.5). Ties go to
    the lowest action (:func:`greedy_policy`). There is no fixed point to approach: T backups
    give the answer up to roundoff, for any :math:`\gamma \in [0, 1]`; γ = 1 is the
    undiscounted total reward over T stages (a finite sum, not an average reward).

    The certificate is recomputed from the returned arrays, not taken from the recursion:
    ``bellman_residual`` :math:`\varepsilon = \max_t \|\max_a (r + \gamma P V_{t+1}) -
    V_t\|_\infty` by one fresh backup of each returned :math:`V_{t+1}`, hence
    ``error_bound`` :math:`\|V_0 - V^*_0\|_\infty \le \varepsilon \sum_{k<T} \gamma^k` (T is
    non-expansive and :math:`V_T` is exact). The fresh backup repeats the recursion's floating-point
    operations, so on the arrays as returned it is 0 exactly: it checks the arrays' consistency
    (a changed or mismatched ``V_t``), and like every certificate here it does not bound the
    roundoff of the backups themselves (about ε_machine · max|V| per stage); ``policy_residual``
    :math:`\max_t \|V^\pi_t - V_t\|_\infty` with :math:`V^\pi` the value of the returned policy
    by its own recursion (:func:`finite_horizon_evaluation`), which is 0 up to roundoff iff
    the policy attains :math:`V_t` at every stage.

    Parameters
    ----------
    mdp : TabularMDP
        Any γ in [0, 1].
    horizon : int
        T, the number of decision stages, ``>= 1``.
    terminal : ndarray, shape (S,), optional
        The terminal value :math:`V_T`, finite (zeros by default).

    Returns
    -------
    Solution
        ``algorithm="bi"``; ``V``, ``Q``, ``policy`` those of stage t = 0; ``objective``
        :math:`\langle\nu_0, V_0\rangle`; ``iterations`` T; certificate ``bellman_residual``,
        ``error_bound``, ``policy_residual``; ``extras``: ``horizon`` (T), ``V_t`` (T + 1, S)
        with ``V_t[T]`` the terminal value, ``Q_t`` (T, S, A) and ``policy_t`` (T, S, A),
        one-hot rows.

    Raises
    ------
    InvalidInputError
        For a ``horizon`` that is not an integer >= 1, or a ``terminal`` of the wrong shape or
        not finite.

    References
    ----------
    M. L. Puterman, *Markov Decision Processes*, Wiley 1994, §4.5 (the backward induction
    algorithm).

    Examples
    --------
    One state paying r = 1 at γ = 0.5 for T = 3 stages: :math:`V_0 = r (1 - \gamma^T) / (1 -
    \gamma) = 1.75`, and with the terminal value 8 it gains :math:`\gamma^T \cdot 8 = 1`.

    >>> mdp = TabularMDP(P=np.ones((1, 1, 1)), r=[[1.0]], gamma=0.5)
    >>> solution = backward_induction(mdp, 3)
    >>> solution.V.tolist(), solution.extras["V_t"][:-1, 0].tolist()  # V_T = 0 left out
    ([1.75], [1.75, 1.5, 1.0])
    >>> backward_induction(mdp, 3, terminal=[8.0]).objective
    2.75
    """
    start = time.perf_counter()
    horizon = _check_horizon(horizon)
    S, A = mdp.num_states, mdp.num_actions
    V_t = np.empty((horizon + 1, S))
    Q_t = np.empty((horizon, S, A))
    policy_t = np.empty((horizon, S, A))
    V_t[horizon] = _terminal_values(mdp, terminal)
    for t in range(horizon - 1, -1, -1):
        Q_t[t] = mdp.backup(V_t[t + 1])
        V_t[t] = _row_max(Q_t[t])
        policy_t[t] = greedy_policy(Q_t[t])
    # The certificate, from the returned arrays only: one fresh backup of each V_{t+1}, and the
    # returned policy evaluated by its own recursion.
    residual = max(
        float(np.max(np.abs(_row_max(mdp.backup(V_t[t + 1])) - V_t[t]))) for t in range(horizon)
    )
    discount_sum = (
        float(horizon) if mdp.gamma == 1.0 else (1.0 - mdp.gamma**horizon) / (1.0 - mdp.gamma)
    )
    V_pi = finite_horizon_evaluation(mdp, policy_t, V_t[horizon])
    certificate = {
        "bellman_residual": residual,
        "error_bound": residual * discount_sum,
        "policy_residual": float(np.max(np.abs(V_pi - V_t))),
    }
    for array in (V_t, Q_t, policy_t):
        array.flags.writeable = False
    return Solution(
        algorithm="bi",
        V=V_t[0],
        Q=Q_t[0],
        policy=policy_t[0],
        objective=float(mdp.nu0 @ V_t[0]),
        certificate=certificate,
        solver="numpy",
        status="optimal",
        iterations=horizon,
        time_s=time.perf_counter() - start,
        extras={"horizon": horizon, "V_t": V_t, "Q_t": Q_t, "policy_t": policy_t},
    )


# --------------------------------------------------------------------------------------------
# the average reward of multichain MDPs (γ = 1): gain, bias and multichain policy iteration
# --------------------------------------------------------------------------------------------

#: Multichain policy iteration switches a state only to an action that beats its current ones by
#: more than twice the evaluation residual plus this much of the scale (max |r| + max |g|, or
#: max |r| + max |h| for the bias step). Gains and biases come from linear solves whose relative
#: error is about the chain's condition number times the machine epsilon: differences below
#: 1e-10 of the scale are roundoff, and treating them as improvements could cycle.
AVERAGE_REWARD_TIE_RTOL = 1e-10

#: :func:`require_stationary_optimum` calls the rewards that can lie in a recurrent class one
#: number (so every gain is that number) when they agree within this much of ``1 + max |r|``.
STATIONARY_OPTIMUM_RTOL = 1e-9


def _recurrent_classes(P_pi: sp.csr_matrix) -> np.ndarray:
    """The recurrent class of every state of the chain ``P_pi``, numbered 0.., -1 if transient.

    The recurrent classes are the closed strongly connected components (no edge leaves them).
    """
    P_pi = sp.csr_matrix(P_pi, copy=True)
    P_pi.eliminate_zeros()
    _, labels = csgraph.connected_components(P_pi, directed=True, connection="strong")
    coo = P_pi.tocoo()
    leaves = labels[coo.row] != labels[coo.col]
    is_open = np.zeros(labels.max() + 1, dtype=bool)
    is_open[labels[coo.row[leaves]]] = True
    closed = np.flatnonzero(~is_open)
    number = np.full(labels.max() + 1, -1)
    number[closed] = np.arange(closed.size)
    return number[labels]


def _gain_bias(P_pi: sp.csr_matrix, r_pi: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    r"""Gain :math:`g = P^* r`, bias :math:`h = H r` (:math:`P^* h = 0`) and the class labels.

    On a recurrent class C with stationary distribution μ: :math:`g = \mu r_C`, and h solves
    :math:`(I - P_{CC}) h = r_C - g` with :math:`\mu h = 0`. On the transient states T:
    :math:`(I - P_{TT}) g_T = P_{TR} g_R` and :math:`(I - P_{TT}) h_T = r_T - g_T + P_{TR} h_R`
    (Puterman 1994, §8.2 and Appendix A).
    """
    S = r_pi.size
    labels = _recurrent_classes(P_pi)
    g, h = np.zeros(S), np.zeros(S)
    recurrent = labels >= 0
    order = np.argsort(labels, kind="stable")
    bounds = np.searchsorted(labels[order], np.arange(labels.max() + 2))
    for c in range(labels.max() + 1):
        members = order[bounds[c] : bounds[c + 1]]
        if members.size == 1:
            g[members] = r_pi[members]  # an absorbing state: h = 0
            continue
        P_C = P_pi[members][:, members]
        mu = _stationary(P_C)
        gain = float(mu @ r_pi[members])
        g[members] = gain
        h[members] = _class_bias(P_C, r_pi[members] - gain, mu)
    transient = np.flatnonzero(~recurrent)
    if transient.size:
        rows = P_pi[transient]
        into = rows[:, np.flatnonzero(recurrent)]
        M = (sp.identity(transient.size, format="csr") - rows[:, transient]).tocsr()
        b = into @ g[recurrent]
        g[transient], _ = _solve(M, b, None, _ROUNDOFF * (1.0 + np.abs(b).max()), "gain (T)")
        b = r_pi[transient] - g[transient] + into @ h[recurrent]
        h[transient], _ = _solve(M, b, None, _ROUNDOFF * (1.0 + np.abs(b).max()), "bias (T)")
    return g, h, labels


def _class_bias(P_C: sp.csr_matrix, b: np.ndarray, mu: np.ndarray) -> np.ndarray:
    r"""The h with :math:`(I - P_C) h = b` and :math:`\mu h = 0` on an irreducible chain.

    With the last state's equation and unknown removed (h = 0 there) the system is nonsingular
    (every other state leaves the rest with positive probability); then h is shifted to μ h = 0.
    """
    k = b.size
    M = (sp.identity(k, format="csr") - P_C).tocsr()[: k - 1][:, : k - 1]
    x, _ = _solve(M.tocsr(), b[: k - 1], None, _ROUNDOFF * (1.0 + np.abs(b).max()), "bias (C)")
    h = np.append(x, 0.0)
    return h - float(mu @ h)


def gain_and_bias(mdp: TabularMDP, policy: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    r"""The gain and the bias of a policy, for any chain structure (multichain included).

    .. math::

        g^\pi = P_\pi^*\, r_\pi, \qquad h^\pi = H_\pi r_\pi, \qquad
        P_\pi^* = \lim_{T\to\infty} \frac1T \sum_{t<T} P_\pi^t,

    the unique solution of :math:`(I - P_\pi) g = 0`, :math:`g + (I - P_\pi) h = r_\pi`,
    :math:`P_\pi^* h = 0` (Puterman 1994, Thm 8.2.6). :math:`g^\pi(s)` is the average reward
    from s: constant on each recurrent class of :math:`P_\pi`, the absorption-weighted average
    of the classes' gains on the transient states. γ is not used.

    Parameters
    ----------
    mdp : TabularMDP
    policy : ndarray, shape (S, A)
        Row-stochastic, no mass on infeasible actions.

    Returns
    -------
    g, h : ndarray, shape (S,)

    Raises
    ------
    InvalidInputError
        For a bad policy.
    SolverError
        If a linear solve fails its residual check.

    Examples
    --------
    State 2 moves to the absorbing states 0 (paying 1) and 1 (paying 3) with probability 1/2 each:
    its gain is 2, its bias 0 - 2 + (0 + 0)/2 = -2.

    >>> P = np.zeros((3, 1, 3))
    >>> P[0, 0, 0] = P[1, 0, 1] = 1.0
    >>> P[2, 0, :2] = 0.5
    >>> mdp = TabularMDP(P=P, r=[[1.0], [3.0], [0.0]], gamma=1.0)
    >>> g, h = gain_and_bias(mdp, np.ones((3, 1)))
    >>> g.tolist(), h.tolist()
    ([1.0, 3.0, 2.0], [0.0, 0.0, -2.0])
    """
    policy = _check_policy(mdp, policy)
    g, h, _ = _gain_bias(*_policy_kernel(mdp, policy))
    return g, h


def _lexicographic_improvement(
    mdp: TabularMDP, g: np.ndarray, h: np.ndarray, theta_g: float
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    r"""``(P g, r + P h on the gain-maximizing actions (-inf elsewhere), the greedy actions)``.

    An action is gain-maximizing at s when :math:`(P_a g)(s) \ge \max_{a'} (P_{a'} g)(s) -
    \theta_g`; the greedy action maximizes :math:`r + P_a h` among those (ties: lowest index).
    """
    S, A = mdp.num_states, mdp.num_actions
    Pg = np.where(mdp.actions, (mdp.P @ g).reshape(S, A), -np.inf)
    near = Pg >= Pg.max(axis=1, keepdims=True) - theta_g
    Qh = np.where(near, mdp.r + (mdp.P @ h).reshape(S, A), -np.inf)
    return Pg, Qh, np.argmax(Qh, axis=1)


def average_reward_residuals(
    mdp: TabularMDP, g: np.ndarray, h: np.ndarray, theta_g: float
) -> dict[str, float]:
    r"""Residuals of the multichain optimality equations at (g, h).

    .. math::

        \text{gain\_residual} = \big\|\max_a P_a g - g\big\|_\infty, \qquad
        \text{bias\_residual} = \big\|\max_{a \in A_g} (r_a + P_a h) - g - h\big\|_\infty,

    with :math:`A_g(s)` the actions whose :math:`(P_a g)(s)` is within ``theta_g`` of the best.
    Both vanish exactly when :math:`g = g^*` and h is a bias of an optimal policy.
    """
    Pg, Qh, _ = _lexicographic_improvement(mdp, g, h, theta_g)
    return {
        "gain_residual": float(np.max(np.abs(Pg.max(axis=1) - g))),
        "bias_residual": float(np.max(np.abs(Qh.max(axis=1) - g - h))),
    }


def average_reward_greedy(
    mdp: TabularMDP, g: np.ndarray, h: np.ndarray, theta_g: float
) -> np.ndarray:
    r"""The lexicographically greedy deterministic policy of (g, h), as one-hot rows.

    First :math:`\max_a P_a g` (within ``theta_g``), then :math:`\max r_a + P_a h` among those
    actions; ties go to the lowest action. In a multichain MDP this, not the argmax of
    :math:`r - g + P h`, is the greedy policy (an action into a worse class can have the larger
    :math:`r + P h`).
    """
    _, _, best = _lexicographic_improvement(mdp, g, h, theta_g)
    policy = np.zeros((mdp.num_states, mdp.num_actions))
    policy[np.arange(mdp.num_states), best] = 1.0
    return policy


def multichain_policy_iteration(
    mdp: TabularMDP, *, policy0: np.ndarray | None = None, max_iter: int = 10_000
) -> Solution:
    r"""The optimal average reward of any MDP, multichain included: Puterman's policy iteration.

    Each step evaluates :math:`\pi_k` exactly (:func:`gain_and_bias`: gain g and bias h) and
    improves lexicographically (Puterman 1994, §9.2.1):

    1. switch a state to :math:`\arg\max_a (P_a g)(s)` where that beats its current actions;
    2. if no state switched, switch a state to :math:`\arg\max_{a \in A_g(s)} r(s,a) +
       (P_a h)(s)`, :math:`A_g(s) = \arg\max_a (P_a g)(s)`, where that beats its current actions.

    It stops when neither step switches: then g and h solve the multichain optimality equations

    .. math::

        g(s) = \max_a \sum_{s'} P(s' \mid s,a)\, g(s'), \qquad
        g(s) + h(s) = \max_{a \in A_g(s)} \Big[r(s,a) + \sum_{s'} P(s' \mid s,a)\, h(s')\Big],

    so :math:`g = g^*`, the optimal average reward from every state, and the policy attains it;
    the optimal value from :math:`\nu_0` is :math:`\langle \nu_0, g^*\rangle`. Every switch
    improves (g, h) lexicographically, i.e. the discounted value for all γ close to 1, so no
    policy repeats. "Beats" means by more than twice the evaluation residual plus
    :data:`AVERAGE_REWARD_TIE_RTOL` of the scale, so roundoff never counts as an improvement. A
    stochastic ``policy0`` row is kept while it puts mass only on lexicographically greedy
    actions, and otherwise replaced by the greedy action.

    Parameters
    ----------
    mdp : TabularMDP
        Any γ (γ is not used: this is the average-reward criterion).
    policy0 : ndarray, shape (S, A), optional
        Start policy (stochastic allowed); the greedy policy of r by default.
    max_iter : int
        Most evaluations.

    Returns
    -------
    Solution
        ``algorithm="multichain-pi"``; ``V`` the bias h of the final policy (:math:`P^* h = 0`),
        ``Q`` :math:`r - g(s) + P h` (``-inf`` on infeasible pairs; in a multichain MDP the
        greedy action is lexicographic, not the argmax of Q), ``policy`` the final policy,
        ``objective`` :math:`\langle\nu_0, g\rangle`. ``certificate``: ``gain_residual``
        :math:`\|\max_a P_a g - g\|_\infty`, ``bias_residual``
        :math:`\|\max_{a\in A_g} (r + P_a h) - g - h\|_\infty`, ``evaluation_residual`` (the
        largest residual of the evaluation equations) and ``improvement_threshold`` (the gain
        step's). ``extras``: ``gain_vector`` g (S,), ``gain`` :math:`\langle\nu_0, g\rangle`,
        ``recurrent_class`` (S,) (the final policy's recurrent class of each state, -1 if
        transient).

    Raises
    ------
    InvalidInputError
        For a bad ``policy0`` or ``max_iter``.
    SolverError
        If ``max_iter`` evaluations do not converge or a linear solve fails.

    Examples
    --------
    Two absorbing states paying 1 and 2, started half in each: :math:`g^* = (1, 2)` and the
    optimal average reward from :math:`\nu_0` is 1.5 (not the best class's 2).

    >>> P = np.zeros((2, 1, 2))
    >>> P[0, 0, 0] = P[1, 0, 1] = 1.0
    >>> mdp = TabularMDP(P=P, r=[[1.0], [2.0]], gamma=1.0, nu0=[0.5, 0.5])
    >>> solution = multichain_policy_iteration(mdp)
    >>> solution.objective, solution.extras["gain_vector"].tolist()
    (1.5, [1.0, 2.0])
    """
    start = time.perf_counter()
    max_iter = _check_count("max_iter", max_iter)
    S = mdp.num_states
    if policy0 is None:
        policy = greedy_policy(mdp.r)
    else:
        policy = _check_policy(mdp, policy0, "policy0")
    states = np.arange(S)
    r_scale = float(np.max(np.abs(mdp.finite_r), initial=0.0))
    for iteration in range(1, max_iter + 1):
        P_pi, r_pi = _policy_kernel(mdp, policy)
        g, h, labels = _gain_bias(P_pi, r_pi)
        rho_g = float(np.max(np.abs(P_pi @ g - g)))
        rho_h = float(np.max(np.abs(r_pi + P_pi @ h - g - h)))
        theta_g = 2.0 * rho_g + AVERAGE_REWARD_TIE_RTOL * (r_scale + float(np.abs(g).max()))
        theta_h = 2.0 * rho_h + AVERAGE_REWARD_TIE_RTOL * (r_scale + float(np.abs(h).max()))
        Pg, Qh, best = _lexicographic_improvement(mdp, g, h, theta_g)
        support = policy > 0.0
        # Step 1: mass on an action whose P g is below the best by more than theta_g.
        switch = np.any(support & (Pg < Pg.max(axis=1, keepdims=True) - theta_g), axis=1)
        if not switch.any():  # step 2, within the gain-maximizing actions
            switch = np.any(support & (Qh < Qh.max(axis=1, keepdims=True) - theta_h), axis=1)
        if switch.any():
            policy[switch] = 0.0
            policy[states[switch], best[switch]] = 1.0
            continue
        residuals = average_reward_residuals(mdp, g, h, theta_g)
        Q = mdp.r - g[:, None] + (mdp.P @ h).reshape(S, -1)  # -inf on infeasible pairs
        return Solution(
            algorithm="multichain-pi",
            V=h,
            Q=Q,
            policy=policy,
            objective=float(mdp.nu0 @ g),
            certificate={
                **residuals,
                "evaluation_residual": max(rho_g, rho_h),
                "improvement_threshold": theta_g,
            },
            solver="numpy",
            status="optimal",
            iterations=iteration,
            time_s=time.perf_counter() - start,
            extras={"gain_vector": g, "gain": float(mdp.nu0 @ g), "recurrent_class": labels},
        )
    raise SolverError(
        f"multichain policy iteration did not converge within max_iter = {max_iter} policy "
        "evaluations; raise max_iter (a keyword of exactrl.dp.multichain_policy_iteration)"
    )


def _support_graph(mdp: TabularMDP, support: np.ndarray) -> sp.csr_matrix:
    """The graph s -> s' of the pairs in ``support`` ((S, A) bool): an edge when some supported
    action moves s to s' with positive probability."""
    S, A = mdp.num_states, mdp.num_actions
    pairs = np.flatnonzero(support.ravel())
    select = sp.csr_matrix((np.ones(pairs.size), (pairs // A, pairs)), shape=(S, S * A))
    graph = (select @ mdp.P).tocsr()
    graph.eliminate_zeros()
    return graph


def _feasible_components(mdp: TabularMDP) -> np.ndarray:
    """The strong components of the graph of all feasible transitions (s -> s' when some
    feasible action moves s to s' with positive probability), as labels."""
    graph = _support_graph(mdp, mdp.actions)
    return csgraph.connected_components(graph, directed=True, connection="strong")[1]


def _communication_failure(mdp: TabularMDP, support: np.ndarray) -> str | None:
    r"""Why the MDP restricted to the actions in ``support`` is not communicating on the states
    reachable from :math:`\nu_0` (some reachable state does not reach another), or None.

    Reached with a closed strong component of the graph of the supported transitions and any
    other component: a state of the closed one never reaches the other one.
    """
    graph = _support_graph(mdp, support)
    starts = np.flatnonzero(mdp.nu0 > 0.0)
    reach = np.isfinite(csgraph.dijkstra(graph, indices=starts, min_only=True, unweighted=True))
    _, labels = csgraph.connected_components(graph, directed=True, connection="strong")
    parts = np.unique(labels[reach])
    if parts.size == 1:
        return None
    coo = graph.tocoo()
    is_open = np.zeros(labels.max() + 1, dtype=bool)
    is_open[labels[coo.row[labels[coo.row] != labels[coo.col]]]] = True
    closed = parts[~is_open[parts]][0]
    i = int(np.flatnonzero(labels == closed)[0])
    j = int(np.flatnonzero(reach & (labels != closed))[0])
    return (
        f"the {int(reach.sum())} states reachable from nu0 do not all reach each other (state "
        f"{i} never reaches state {j})"
    )


def _cyclic_reward_range(mdp: TabularMDP) -> tuple[float, float]:
    r"""Bounds :math:`[L, U]` on every gain: the least and largest reward of the feasible pairs
    that can lie in a recurrent class.

    A pair (s, a) of a recurrent class of any policy has all its successors in that class, hence
    in the strong component of s in the graph of all feasible transitions; a gain is an average
    of the rewards of such pairs, so :math:`L \le g^*(s) \le U` for every s.
    """
    labels = _feasible_components(mdp)
    coo = mdp.P.tocoo()
    leaves = (coo.data > 0.0) & (labels[coo.col] != labels[coo.row // mdp.num_actions])
    cyclic = mdp.actions.ravel().copy()
    cyclic[coo.row[leaves]] = False
    rewards = mdp.r.ravel()[cyclic]
    return float(rewards.min()), float(rewards.max())


def require_stationary_optimum(
    mdp: TabularMDP, algorithm: str, policy: np.ndarray | None = None
) -> None:
    r"""Refuse γ = 1 input on which a stationary-distribution method may return a wrong answer.

    REPS and Q-REPS at γ = 1 optimize over stationary state-action distributions
    (:math:`\max \langle p, r\rangle` s.t. :math:`(E - P)^\top p = 0`, :math:`\sum p = 1`),
    started from the Cesàro limit :math:`p_0` of a policy :math:`\pi_0` from :math:`\nu_0`,
    and keep the support of :math:`p_0`; their policy is :math:`p/\sum_a p` where p has mass and
    uniform elsewhere. That is the optimum from :math:`\nu_0` when the MDP restricted to the
    support of :math:`\pi_0` is *communicating* on the states reachable from :math:`\nu_0`:
    then :math:`p_0` charges every reachable pair, the optimal gain is one number there and
    the steps define the policy on every reachable state. Without it they can return the gain
    of the wrong recurrent class (two absorbing states), a class :math:`p_0` never charges
    (one the uniform policy leaks out of), or an undefined policy on the states that are
    transient under every policy. This raises unless the MDP communicates there, or unless
    every gain is provably the same number (the rewards of all pairs that can lie in a
    recurrent class agree within the tolerance, so every policy is gain-optimal: mazes and
    toy-text games, whose only rewards lead into a terminal state). Skipped for γ < 1.

    Parameters
    ----------
    mdp : TabularMDP
    algorithm : str
        The name the message uses.
    policy : ndarray, shape (S, A), optional
        The start policy :math:`\pi_0`, whose support the method keeps; all feasible actions by
        default.

    Raises
    ------
    InvalidInputError
        Naming two reachable states that do not communicate; the message points to the
        multichain LP.

    Examples
    --------
    >>> P = np.zeros((2, 1, 2))
    >>> P[0, 0, 0] = P[1, 0, 1] = 1.0
    >>> mdp = TabularMDP(P=P, r=[[1.0], [2.0]], gamma=1.0, nu0=[0.5, 0.5])
    >>> require_stationary_optimum(mdp, "reps")  # doctest: +ELLIPSIS
    Traceback (most recent call last):
    ...
    exactrl.errors.InvalidInputError: reps at gamma = 1 ... `exactrl solve lp ENV --gamma 1` ...
    >>> require_stationary_optimum(mdp.replace(nu0=[0.0, 1.0]), "reps")  # one class reached
    """
    if mdp.gamma < 1.0:
        return
    tol = STATIONARY_OPTIMUM_RTOL * (1.0 + float(np.max(np.abs(mdp.finite_r), initial=0.0)))
    low, high = _cyclic_reward_range(mdp)
    if high - low <= tol:
        return
    support = mdp.actions if policy is None else mdp.actions & (np.asarray(policy) > 0.0)
    failure = _communication_failure(mdp, support)
    if failure is not None:
        raise InvalidInputError(
            f"{algorithm} at gamma = 1 optimizes over the stationary distributions its start "
            "policy's Cesàro limit charges, which gives the optimal average reward from nu0 "
            f"only where the MDP communicates; here {failure}, so gains can differ between "
            "states or the steps leave the policy undefined on some; solve it with the "
            "multichain LP, `exactrl solve lp ENV --gamma 1` (lp_models.solve_occupancy_lp), "
            "or exactrl.dp.multichain_policy_iteration"
        )


__all__ += [
    "AVERAGE_REWARD_TIE_RTOL",
    "STATIONARY_OPTIMUM_RTOL",
    "average_reward_greedy",
    "average_reward_residuals",
    "gain_and_bias",
    "multichain_policy_iteration",
    "require_stationary_optimum",
]
