"""Every exact solver against the closed forms the environments know.

Oracles: NChain's V* by enumeration of all 2^n deterministic policies with dense solves
(:func:`nchain_optimal_values`); Lineworld's :math:`V^*(s) = (1-\\gamma^{n-s})/(1-\\gamma)`; a
deterministic gridmaze's :math:`V^*(\\text{start}) = 10\\gamma^{d-1}` with d the BFS shortest path;
a one-state MDP's r/(1-γ). None of them runs a DP solver.
"""

from __future__ import annotations

import numpy as np
import pytest

from exactrl import TabularMDP, dp, envs
from exactrl.envs import gridmaze, lineworld_optimal_values, nchain_optimal_values
from lp_models import solve_occupancy_lp

#: The DP solvers are asked for a certified 1e-9, so they must meet the issue's 1e-8 with room.
DP_TOL = 1e-9
KNOWN_ATOL = 1e-8
#: The interior-point LP certifies about 1e-8 relative (its duality gap); V* is ~100-1000 here.
LP_ATOL = 1e-6

DP_SOLVERS = {
    "vi": lambda mdp: dp.value_iteration(mdp, tol=DP_TOL),
    "pi": lambda mdp: dp.policy_iteration(mdp, tol=DP_TOL),
    "mpi-numpy": lambda mdp: dp.modified_policy_iteration(mdp, tol=DP_TOL, backend="numpy"),
    "mpi-numba": lambda mdp: dp.modified_policy_iteration(mdp, tol=DP_TOL, backend="numba"),
}


def _solvers() -> list:
    params = [pytest.param(solve, KNOWN_ATOL, id=name) for name, solve in DP_SOLVERS.items()]
    return [*params, pytest.param(solve_occupancy_lp, LP_ATOL, id="lp")]


@pytest.mark.parametrize(("solve", "atol"), _solvers())
@pytest.mark.parametrize("gamma", [0.9, 0.99])
def test_nchain(solve, atol, gamma):
    solution = solve(envs.make("nchain", gamma=gamma))
    np.testing.assert_allclose(solution.V, nchain_optimal_values(gamma=gamma), rtol=0, atol=atol)


@pytest.mark.parametrize(("solve", "atol"), _solvers())
def test_nchain_variant(solve, atol):
    mdp = envs.make("nchain:n=8,slip=0.1,small=1,large=5", gamma=0.95)
    expected = nchain_optimal_values(n=8, slip=0.1, small=1.0, large=5.0, gamma=0.95)
    np.testing.assert_allclose(solve(mdp).V, expected, rtol=0, atol=atol)


@pytest.mark.parametrize(("solve", "atol"), _solvers())
def test_lineworld(solve, atol):
    solution = solve(envs.make("lineworld:n=20", gamma=0.95))
    np.testing.assert_allclose(solution.V, lineworld_optimal_values(20, 0.95), rtol=0, atol=atol)
    assert np.all(solution.policy[:-1, 1] > 1 - 1e-6)  # always right


@pytest.mark.parametrize(("solve", "atol"), _solvers())
@pytest.mark.parametrize("map_name", ["umaze", "fourrooms"])
def test_gridmaze_start_value(solve, atol, map_name):
    maze = gridmaze.GridMaze.from_map(map_name)
    d = gridmaze.shortest_path_length(maze)
    solution = solve(maze.to_mdp(0.9))
    assert solution.V[maze.start_state] == pytest.approx(10 * 0.9 ** (d - 1), abs=atol)


@pytest.mark.parametrize("solve", list(DP_SOLVERS.values()), ids=list(DP_SOLVERS))
def test_generated_maze_start_value(solve):
    maze = gridmaze.generate_maze(60, seed=2)
    d = gridmaze.shortest_path_length(maze)
    solution = solve(maze.to_mdp(0.99))
    assert solution.V[maze.start_state] == pytest.approx(10 * 0.99 ** (d - 1), abs=KNOWN_ATOL)


@pytest.mark.parametrize(("solve", "atol"), _solvers())
def test_one_state(solve, atol):
    solution = solve(TabularMDP(P=np.ones((1, 2, 1)), r=[[2.0, 1.0]], gamma=0.9))
    assert solution.V[0] == pytest.approx(2.0 / (1 - 0.9), abs=atol)
    np.testing.assert_allclose(solution.policy, [[1.0, 0.0]], atol=1e-6)
