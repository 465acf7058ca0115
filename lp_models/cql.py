r"""The per-state CQL(H) problem as a conic program (CVXPY, Clarabel by default).

For each state the CQL(H) update (``DESIGN.md``, "CQL"; ``cql-value-optimization.txt`` Eq. 1)
minimizes, over the actions in the support :math:`B = \{a : \pi_b(a) > 0\}`,

.. math::

    f_B(q) = \alpha\,\big[\operatorname{lse}(q) - \pi_b\!\cdot q\big]
             + \tfrac12 \sum_{a\in B} \pi_b(a)\,(q_a - y_a)^2 ,

the exact reduction of the problem over all actions, whose off-support entries go to
:math:`-\infty` (derived in :mod:`exactrl.cql`). Here ``cp.log_sum_exp`` (exponential cones) and
a weighted sum of squares (a quadratic objective) model it directly, one block of variables per
state in a single problem; off-support entries are returned as ``-inf``.

This is the independent route the tests use against the damped Newton solver of
:func:`exactrl.cql.cql_states` (agreement to about 1e-7, the interior-point tolerance), not a
production solver: it builds one ``log_sum_exp`` atom per state.

References
----------
.. [1] ``cql-value-optimization.txt``, Eq. 1 (CQL(H)) and Eq. 2 (its Hessian).
"""

from __future__ import annotations

from typing import Any

import numpy as np

from exactrl.cql import _state_inputs
from exactrl.errors import InvalidInputError
from lp_models.occupancy import _resolve_solver, solve_ladder
from lp_models.reps import solver_options

__all__ = ["cql_state_cvxpy", "cql_states_cvxpy"]


def cql_states_cvxpy(
    y: Any,
    pi_b: Any,
    alpha: float,
    *,
    solver: str = "CLARABEL",
    max_iter: int | None = None,
    **options: Any,
) -> np.ndarray:
    r"""Minimize the per-state CQL(H) problem of every row of ``y`` with CVXPY.

    Parameters
    ----------
    y : ndarray, shape (S, A) or (A,)
        Bellman targets, finite on the support.
    pi_b : ndarray, same shape
        Row-stochastic behaviour rows; their support is where q is finite.
    alpha : float
        Penalty weight α ≥ 0.
    solver : str
        An installed CVXPY solver; Clarabel gets :data:`lp_models.reps.CONIC_TOLERANCES` (with the
        fallbacks of :func:`lp_models.reps.solver_options`).
    max_iter : int, optional
        Clarabel's iteration limit.
    **options
        Passed to ``Problem.solve``.

    Returns
    -------
    ndarray, same shape as ``y``
        The minimizers, ``-inf`` off the support.

    Raises
    ------
    InvalidInputError
        For bad shapes, pi_b not row-stochastic, y not finite on the support, α < 0, an unknown
        solver.
    SolverError
        If the solver does not report "optimal".

    Examples
    --------
    >>> q = cql_states_cvxpy(np.array([[1.0, 1.0, 0.0]]), np.array([[0.75, 0.25, 0.0]]), 1.0)
    >>> bool(abs(0.75 * q[0, 0] + 0.25 * q[0, 1] - 1.0) < 1e-7), q[0, 2]
    (True, np.float64(-inf))
    """
    import cvxpy as cp

    y, pi, mask, alpha, one = _state_inputs(y, pi_b, alpha)
    name = _resolve_solver(solver)
    rows, cols = np.nonzero(mask)  # C order: row-major, so each state's block is contiguous
    x = cp.Variable(rows.size)
    weights, targets = pi[rows, cols], y[rows, cols]
    bounds = np.concatenate([[0], np.cumsum(mask.sum(axis=1))])
    lse = cp.hstack([cp.log_sum_exp(x[bounds[s] : bounds[s + 1]]) for s in range(y.shape[0])])
    objective = alpha * (cp.sum(lse) - weights @ x) + 0.5 * cp.sum(
        cp.multiply(weights, cp.square(x - targets))
    )
    problem = cp.Problem(cp.Minimize(objective))
    ladder = solver_options(name, options, max_iter)
    solve_ladder(problem, name, ladder, "CQL per-state problem", "exactrl.cql.cql_states")
    q = np.full(y.shape, -np.inf)
    q[rows, cols] = np.asarray(x.value, dtype=np.float64)
    return q[0] if one else q


def cql_state_cvxpy(y: Any, pi_b: Any, alpha: float, **kwargs: Any) -> np.ndarray:
    r"""One state's CQL(H) problem with CVXPY: ``y`` and ``pi_b`` of shape (A,).

    See :func:`cql_states_cvxpy` (same keyword arguments).

    Examples
    --------
    One supported action keeps its target, the other is off the support:

    >>> q = cql_state_cvxpy(np.array([2.0, 5.0]), np.array([1.0, 0.0]), 1.0)
    >>> bool(abs(q[0] - 2.0) < 1e-7), q[1]
    (True, np.float64(-inf))
    """
    y = np.asarray(y, dtype=np.float64)
    if y.ndim != 1:
        raise InvalidInputError(
            f"cql_state_cvxpy takes one state (y of shape (A,)); got shape {y.shape}; "
            "use cql_states_cvxpy for (S, A)"
        )
    return cql_states_cvxpy(y, pi_b, alpha, **kwargs)
