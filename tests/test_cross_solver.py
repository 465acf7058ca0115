"""Every exact route to V* agrees: VI = PI = MPI (numpy and numba) = LP primal = LP dual.

Oracle: each solver is an independent route (fixed-point iteration, exact linear solves, an
interior-point LP on the occupancy measure and another on the values), so agreement to 1e-7 on
random MDPs checks all of them at once.
"""

from __future__ import annotations

import numpy as np
from hypothesis import given, settings

from exactrl import dp
from lp_models import solve_occupancy_lp
from tests.strategies import mdps

#: DP solvers are asked for a certified ||V - V*|| <= DP_TOL.
DP_TOL = 1e-10
#: Agreement demanded between routes, relative to the scale max(1, ||V*||_inf) (the LP's
#: interior-point tolerances are relative).
AGREE = 1e-7


@settings(max_examples=40)
@given(mdps())
def test_all_routes_agree(mdp):
    """Property: VI = PI = MPI = LP dual V, and <p*, r> = (1 - gamma) <nu0, V*> = LP dual value."""
    vi = dp.value_iteration(mdp, tol=DP_TOL)
    pi = dp.policy_iteration(mdp, tol=DP_TOL)
    mpi = dp.modified_policy_iteration(mdp, tol=DP_TOL, backend="numpy")
    gs = dp.modified_policy_iteration(mdp, tol=DP_TOL, backend="numba")
    lp = solve_occupancy_lp(mdp)
    scale = max(1.0, float(np.max(np.abs(pi.V))))
    for other in (vi, mpi, gs, lp):
        np.testing.assert_allclose(other.V, pi.V, rtol=0, atol=AGREE * scale)
    for solution in (vi, pi, mpi, gs):
        assert solution.certificate["error_bound"] <= DP_TOL
    primal = float(np.sum(lp.extras["p"] * mdp.r))
    dual = (1 - mdp.gamma) * float(mdp.nu0 @ lp.V)
    assert abs(primal - lp.objective) <= 1e-12 * scale
    assert abs(primal - (1 - mdp.gamma) * float(mdp.nu0 @ pi.V)) <= AGREE * scale
    assert abs(primal - dual) <= AGREE * scale
    assert lp.certificate["duality_gap"] <= AGREE * scale
    assert lp.certificate["flow_residual"] <= AGREE
    # The LP's policy is optimal: its exact value equals V* from the start distribution.
    assert abs(dp.policy_value(mdp, lp.policy) - float(mdp.nu0 @ pi.V)) <= AGREE * scale
