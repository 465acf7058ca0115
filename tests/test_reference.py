"""The optimal reference J* of the iterated duals near gamma = 1 (exactrl._duals.optimal_reference).

Oracle: NChain's closed-form V* (exactrl.envs.nchain.nchain_optimal_values).
"""

from __future__ import annotations

import pytest

from exactrl import envs
from exactrl._duals import optimal_reference, reference_tol
from exactrl.envs.nchain import nchain_optimal_values
from exactrl.qreps import qreps
from exactrl.reps import reps

GAMMA = 0.9999


def test_reference_near_gamma_one_is_certified_at_what_float64_allows():
    """At γ = 0.9999 policy iteration cannot certify 1e-10 (V ~ 4e4; the bound is the residual
    over 1 - γ); the reference asks for what float64 allows and still matches V* to 1e-9
    relative."""
    mdp = envs.make("nchain", gamma=GAMMA)
    J, policy = optimal_reference(mdp)
    exact = nchain_optimal_values(gamma=GAMMA)[0]
    assert J == pytest.approx(exact, rel=1e-9)
    assert policy[:, 0].tolist() == [1.0] * 5
    assert reference_tol(envs.make("nchain")) == 1e-10  # the default discount is untouched


@pytest.mark.parametrize("algorithm", [reps, qreps])
def test_iterated_duals_run_at_gamma_close_to_one(algorithm):
    mdp = envs.make("nchain", gamma=GAMMA)
    solution = algorithm(mdp)
    assert solution.policy[:, 0].tolist() == pytest.approx([1.0] * 5, abs=1e-6)
    assert solution.objective == pytest.approx(
        (1 - GAMMA) * nchain_optimal_values(gamma=GAMMA)[0], rel=1e-8
    )
