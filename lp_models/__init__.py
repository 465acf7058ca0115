"""CVXPY models of exactrl's objectives (Clarabel by default); the occupancy LP also directly in
HiGHS (:mod:`lp_models.highs`).

This package imports :mod:`exactrl`; :mod:`exactrl` never imports it (nor cvxpy), so the core stays
numpy/scipy only. Each model solves its problem *and* its dual as separate CVXPY problems and
returns an :class:`exactrl.Solution` with the certificate that ties the two together.
"""

from lp_models.cql import cql_state_cvxpy, cql_states_cvxpy
from lp_models.occupancy import (
    CLARABEL_TOLERANCES,
    DEFAULT_MAX_PAIRS,
    HIGHS_MAX_PAIRS,
    HIGHS_ROUTES,
    MULTIPLIER_MASS_TOL,
    SUPPORT_TOL,
    solve_occupancy_lp,
)
from lp_models.qreps import qreps_step_cvxpy
from lp_models.reps import CONIC_TOLERANCES, reps_step_cvxpy

__all__ = [
    "CLARABEL_TOLERANCES",
    "CONIC_TOLERANCES",
    "DEFAULT_MAX_PAIRS",
    "HIGHS_MAX_PAIRS",
    "HIGHS_ROUTES",
    "MULTIPLIER_MASS_TOL",
    "SUPPORT_TOL",
    "cql_state_cvxpy",
    "cql_states_cvxpy",
    "qreps_step_cvxpy",
    "reps_step_cvxpy",
    "solve_occupancy_lp",
]
