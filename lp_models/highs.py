r"""One sparse LP handed to HiGHS directly (``highspy``), without CVXPY.

The LP, in HiGHS's own form,

.. math::

    \min_x\; \langle c, x\rangle \quad\text{s.t.}\quad
    \ell_\mathrm{row} \le A x \le u_\mathrm{row}, \qquad \ell \le x \le u ,

with the matrix A passed as its compressed-column arrays (no canonicalization: the cost of
building the problem is that of ``A.tocsc()``). HiGHS returns x and the row duals y, with the
sign convention of a minimization: :math:`c - A^\top y \ge 0` on the columns at their lower
bound, so y is the derivative of the optimal value with respect to the row bounds.

:func:`solve_highs_lp` sets the options, runs HiGHS, and raises
:class:`exactrl.errors.SolverError` unless the model status is "Optimal"; an option HiGHS rejects
is an :class:`exactrl.errors.InvalidInputError`. It is the solver behind the direct routes of
:func:`lp_models.solve_occupancy_lp` (``solver="highs-ipm"``, ``"highs-simplex"``).
"""

from __future__ import annotations

import dataclasses
import time
from typing import Any

import numpy as np
import scipy.sparse as sp

from exactrl.errors import InvalidInputError, SolverError

__all__ = ["HighsResult", "solve_highs_lp"]


@dataclasses.dataclass(frozen=True)
class HighsResult:
    """What :func:`solve_highs_lp` returns: the primal x, the row duals y (HiGHS's sign), the
    iterations (simplex + interior point + crossover), whether the solution is a vertex (a valid
    basis: simplex, or interior point with crossover) and the wall time of the solve."""

    x: np.ndarray
    row_dual: np.ndarray
    iterations: int
    vertex: bool
    time_s: float


def solve_highs_lp(
    c: np.ndarray,
    A: sp.spmatrix,
    row_lower: np.ndarray,
    row_upper: np.ndarray,
    col_lower: np.ndarray,
    col_upper: np.ndarray,
    options: dict[str, Any],
    what: str,
    fallback: str,
    basis: tuple[np.ndarray, np.ndarray] | None = None,
) -> HighsResult:
    r"""Solve :math:`\min \langle c, x\rangle` s.t. ``row_lower <= A x <= row_upper``,
    ``col_lower <= x <= col_upper`` with HiGHS (``±np.inf`` for a missing bound).

    Parameters
    ----------
    c : ndarray, shape (n,)
        The cost.
    A : scipy.sparse matrix, shape (m, n)
        The constraint matrix.
    row_lower, row_upper : ndarray, shape (m,)
        The row bounds (equal for an equality).
    col_lower, col_upper : ndarray, shape (n,)
        The variable bounds.
    options : dict
        HiGHS options (``Highs.setOptionValue``), e.g. ``{"solver": "ipm", "run_crossover":
        "on"}``; output is off unless ``output_flag=True`` is among them.
    what : str
        The problem's name, for the error messages.
    fallback : str
        What to use instead, named in the error when HiGHS does not reach "Optimal".
    basis : (ndarray of bool, ndarray of bool), optional
        A starting basis for the simplex: which columns (shape (n,)) and which rows (their
        slacks, shape (m,)) are basic, m of them in all and the basis matrix nonsingular; every
        other column and row sits at its lower bound (upper where there is none, zero where
        it is free). The simplex pivots on from there until the basis is optimal, so a wrong
        guess costs pivots, never the answer; HiGHS factorizes the basis when it is set (in
        the time reported).

    Returns
    -------
    HighsResult

    Raises
    ------
    InvalidInputError
        An option HiGHS does not know or a value it rejects.
    SolverError
        A model status other than "Optimal" (infeasible, unbounded, a time or iteration limit).

    Examples
    --------
    :math:`\min -x_0 - 2 x_1` s.t. :math:`x_0 + x_1 \le 1`, x ≥ 0: the vertex (0, 1), the row
    dual -2 (one more unit of the bound lowers the optimum by 2).

    >>> import numpy as np, scipy.sparse as sp
    >>> res = solve_highs_lp(np.array([-1.0, -2.0]), sp.csr_matrix([[1.0, 1.0]]),
    ...                      np.array([-np.inf]), np.array([1.0]), np.zeros(2),
    ...                      np.full(2, np.inf), {"solver": "simplex"}, "example", "nothing")
    >>> res.x.tolist(), res.row_dual.tolist(), res.vertex
    ([0.0, 1.0], [-2.0], True)

    Started from the wrong vertex (x_0 basic), the simplex pivots to the same answer.

    >>> wrong = (np.array([True, False]), np.array([False]))
    >>> res = solve_highs_lp(np.array([-1.0, -2.0]), sp.csr_matrix([[1.0, 1.0]]),
    ...                      np.array([-np.inf]), np.array([1.0]), np.zeros(2),
    ...                      np.full(2, np.inf), {"solver": "simplex"}, "example", "nothing",
    ...                      basis=wrong)
    >>> res.x.tolist(), res.iterations > 0
    ([0.0, 1.0], True)
    """
    import highspy

    m, n = A.shape
    A = sp.csc_matrix(A)
    lp = highspy.HighsLp()
    lp.num_col_, lp.num_row_ = n, m
    lp.col_cost_ = np.asarray(c, dtype=np.float64)
    lp.col_lower_ = np.asarray(col_lower, dtype=np.float64)
    lp.col_upper_ = np.asarray(col_upper, dtype=np.float64)
    lp.row_lower_ = np.asarray(row_lower, dtype=np.float64)
    lp.row_upper_ = np.asarray(row_upper, dtype=np.float64)
    lp.a_matrix_.format_ = highspy.MatrixFormat.kColwise
    lp.a_matrix_.num_col_, lp.a_matrix_.num_row_ = n, m
    lp.a_matrix_.start_ = A.indptr.astype(np.int32)
    lp.a_matrix_.index_ = A.indices.astype(np.int32)
    lp.a_matrix_.value_ = A.data.astype(np.float64)

    highs = highspy.Highs()
    highs.setOptionValue("output_flag", False)
    for name, value in options.items():
        if highs.setOptionValue(name, value) != highspy.HighsStatus.kOk:
            raise InvalidInputError(
                f"{what}: HiGHS rejected the option {name}={value!r} (of {sorted(options)}); "
                "check the option names and values in HiGHS's documentation "
                "(https://ergo-code.github.io/HiGHS/stable/options/definitions/)"
            )
    start = time.perf_counter()
    if highs.passModel(lp) == highspy.HighsStatus.kError:
        raise SolverError(f"{what}: HiGHS refused the model (passModel); use {fallback}")
    if basis is not None:
        start_basis = highspy.HighsBasis()
        start_basis.col_status = _statuses(basis[0], col_lower, col_upper)
        start_basis.row_status = _statuses(basis[1], row_lower, row_upper)
        start_basis.valid = True
        if highs.setBasis(start_basis) == highspy.HighsStatus.kError:
            raise SolverError(
                f"{what}: HiGHS refused the starting basis (setBasis: singular or of the wrong "
                f"size); start without one, or use {fallback}"
            )
    run = highs.run()
    elapsed = time.perf_counter() - start
    status = highs.getModelStatus()
    if status != highspy.HighsModelStatus.kOptimal:
        failed = " (the run itself failed)" if run == highspy.HighsStatus.kError else ""
        raise SolverError(
            f"{what}: HiGHS status {highs.modelStatusToString(status)!r}{failed} after "
            f"{elapsed:.1f} s, expected 'Optimal'; "
            "raise its limits (from Python: time_limit=..., simplex_iteration_limit=...), try "
            f"the other direct route (highs-ipm, highs-simplex) or a CVXPY solver, or use "
            f"{fallback}"
        )
    info = highs.getInfo()
    solution = highs.getSolution()
    iterations = sum(
        max(0, int(count))
        for count in (
            info.simplex_iteration_count,
            info.ipm_iteration_count,
            info.crossover_iteration_count,
        )
    )
    return HighsResult(
        x=np.asarray(solution.col_value, dtype=np.float64),
        row_dual=np.asarray(solution.row_dual, dtype=np.float64),
        iterations=iterations,
        vertex=bool(info.basis_validity == 1),
        time_s=elapsed,
    )


def _statuses(basic: np.ndarray, lower: np.ndarray, upper: np.ndarray) -> list:
    """HiGHS basis statuses: basic where ``basic``, else at the lower bound, the upper where
    there is no lower one, zero for a free variable."""
    import highspy

    status = highspy.HighsBasisStatus
    at_bound = np.where(
        np.isfinite(lower), status.kLower, np.where(np.isfinite(upper), status.kUpper, status.kZero)
    )
    return np.where(np.asarray(basic, dtype=bool), status.kBasic, at_bound).tolist()
