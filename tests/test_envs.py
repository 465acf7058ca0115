"""Environments: the registry and ``make``, NChain, Lineworld, Gridmaze.

Known answers (closed forms, exhaustive enumeration, BFS distances) are checked against a value
iteration written here, not against ``exactrl.dp``, so that the two routes share no code.
"""

from __future__ import annotations

import inspect
import time

import numpy as np
import pytest
import scipy.sparse as sp

from exactrl import InvalidInputError, TabularMDP
from exactrl.envs import (
    DEFAULT_GAMMA,
    ENVIRONMENTS,
    GOAL_REWARD,
    MOVES,
    GridMaze,
    builtin_maps,
    generate_maze,
    lineworld_optimal_values,
    load_maze,
    make,
    nchain_optimal_values,
    parse_layout,
    parse_spec,
    shortest_path_length,
    terminal_state,
)
from exactrl.envs._base import Parameter
from exactrl.envs.lineworld import lineworld
from exactrl.envs.nchain import nchain
from exactrl.envs.registry import _convert

#: Two independent routes to V* (closed form / enumeration vs value iteration) must agree this
#: closely; the VI below stops when its a-posteriori bound is 100x tighter, so float64 rounding
#: in the linear solves (~1e-12 relative on values ~ 400) dominates.
VALUE_ATOL = 1e-8

#: VI stops when gamma/(1-gamma) * ||V_{k+1} - V_k|| (its error bound) is below this.
VI_STOP = 1e-10

#: Probabilities built from 1 - slip and slip / 2 are exact to a few ulps.
PROB_ATOL = 1e-12


def value_iteration(mdp: TabularMDP) -> np.ndarray:
    """Plain sparse value iteration, stopped by the standard bound (Puterman 1994, Thm. 6.3.1)."""
    S, A, gamma = mdp.num_states, mdp.num_actions, mdp.gamma
    V = np.zeros(S)
    while True:
        V_next = (mdp.r + gamma * (mdp.P @ V).reshape(S, A)).max(axis=1)
        if gamma / (1.0 - gamma) * np.max(np.abs(V_next - V)) < VI_STOP:
            return V_next
        V = V_next


def expected_reward(mdp: TabularMDP) -> np.ndarray:
    """r = sum_s' P R, densely."""
    S, A = mdp.num_states, mdp.num_actions
    return np.einsum("sat,sat->sa", mdp.dense_P(), mdp.R.toarray().reshape(S, A, S))


# --------------------------------------------------------------------------------------- make


#: Parameters that apply only together with another one: the spec prefix they need.
NEEDS = {("gridmaze", "seed"): "size=20,", ("gridmaze", "walls"): "size=20,"}


def test_registry_is_complete() -> None:
    """Property: every factory keyword is listed, and every listed default is the effective one."""
    assert sorted(ENVIRONMENTS) == ["gridmaze", "lineworld", "nchain"]
    for name, env in ENVIRONMENTS.items():
        signature = inspect.signature(env.factory)
        assert [p.name for p in env.parameters] == list(signature.parameters), name
        assert env.summary and all(p.help for p in env.parameters)
        for parameter in env.parameters:
            assert isinstance(parameter, Parameter)
            if parameter.default is None:
                continue
            prefix = NEEDS.get((name, parameter.name), "")
            default = make(f"{name}:{prefix}".rstrip(",:"))
            explicit = make(f"{name}:{prefix}{parameter.name}={parameter.default}")
            assert (explicit.P != default.P).nnz == 0, (name, parameter.name)
            np.testing.assert_array_equal(explicit.r, default.r)
            assert explicit.gamma == default.gamma
        assert make(name).gamma == DEFAULT_GAMMA == 0.99


@pytest.mark.parametrize(
    ("spec", "match"),
    [
        (
            "nchian",
            r"unknown environment 'nchian'; did you mean 'nchain'\? Valid: gridmaze, "
            r"lineworld, nchain, gym:ID, PATH\.npz",
        ),
        ("foo", r"unknown environment 'foo'; Valid: gridmaze"),
        ("gyn", r"did you mean gym:ID\?"),
        (
            "nchain:sllip=0.1",
            r"nchain: unknown parameter 'sllip'; did you mean 'slip'\? Valid: n, "
            r"slip, small, large, gamma",
        ),
        ("nchain:n=-3", r"nchain: n must be an integer >= 2; got n = -3"),
        ("nchain:n=1", r"nchain: n must be an integer >= 2; got n = 1"),
        ("nchain:slip=2", r"nchain: slip must be a number in \[0, 1\]; got slip = 2"),
        ("nchain:n=abc", r"nchain: n must be an integer \(number of states.*>= 2\); got n='abc'"),
        ("nchain:n=2.5", r"n must be an integer .*got n='2.5'"),
        ("nchain:small=big", r"nchain: small must be a number .*got small='big'"),
        ("nchain:large=nan", r"nchain: large must be a number \(finite\); got large = nan"),
        ("nchain:gamma=1.5", r"nchain: gamma must lie in \[0, 1\]; got gamma = 1.5"),
        ("nchain:n", r"nchain: expected key=value pairs .*got 'n'"),
        ("nchain:n=", r"expected key=value pairs .*got 'n='"),
        ("nchain:n=3,n=4", r"nchain: n is given twice"),
        ("", r"an environment spec must be a non-empty string; got ''"),
        ("lineworld:n=0", r"lineworld: n must be an integer >= 1; got n = 0"),
        ("gridmaze:slip=1", r"gridmaze: slip must be a number in \[0, 1\); got slip = 1"),
        ("gridmaze:slip=-0.1", r"gridmaze: slip must be a number in \[0, 1\)"),
        ("gridmaze:size=3", r"gridmaze: size must be an integer >= 4; got size = 3"),
        ("gridmaze:size=10,walls=1", r"gridmaze: walls must be a number in \[0, 1\)"),
        ("gridmaze:size=10,seed=-1", r"gridmaze: seed must be an integer >= 0"),
        ("gridmaze:seed=3", r"gridmaze: seed= applies only to generated mazes; add size=N"),
        ("gridmaze:walls=0.1", r"gridmaze: walls= applies only to generated mazes"),
        ("gridmaze:size=10,map=umaze", r"give either map= .* or size= .*not both"),
        ("gridmaze:map=umze", r"no built-in map 'umze' and no such file; did you mean 'umaze'\?"),
        ("gym:", r"gym: needs a Gymnasium id"),
        ("missing.npz", r"no such file: 'missing.npz'"),
    ],
)
def test_make_rejects_bad_specs(spec: str, match: str) -> None:
    with pytest.raises(InvalidInputError, match=match):
        make(spec)


def test_make_rejects_a_non_string_and_a_bad_gamma_keyword() -> None:
    with pytest.raises(InvalidInputError, match=r"must be a non-empty string; got 3"):
        make(3)  # type: ignore[arg-type]
    with pytest.raises(
        InvalidInputError, match=r"^nchain: gamma must lie in \[0, 1\]; got gamma = -0.5"
    ):
        make("nchain", gamma=-0.5)


def test_make_parses_values_and_gamma() -> None:
    assert parse_spec(" nchain : n=3 , slip=0 ".replace(" : ", ":")) == (
        "nchain",
        {"n": "3", "slip": "0"},
    )
    mdp = make("nchain:n=10,slip=0.1")
    assert (mdp.num_states, mdp.num_actions) == (10, 2)
    assert make("nchain:n=1e1").num_states == 10  # an integral float is an integer
    assert make("lineworld:gamma=0.5").gamma == 0.5
    assert make("lineworld:gamma=0.5", gamma=0.9).gamma == 0.9  # the keyword wins
    assert make("gridmaze:map=fourrooms").name == "fourrooms"
    assert make("gridmaze:size=20,seed=1,slip=0.2").num_actions == 4


def test_convert_handles_every_declared_type() -> None:
    flag = Parameter("flag", bool, False, "a switch")
    assert _convert("env", flag, "True") is True
    assert _convert("env", flag, "off") is False
    with pytest.raises(InvalidInputError, match=r"env: flag must be true or false .*got flag='x'"):
        _convert("env", flag, "x")
    assert _convert("env", Parameter("k", str, "", "text"), "abc") == "abc"


# ------------------------------------------------------------------------------------- NChain


def test_nchain_tables() -> None:
    """P and R against the table in DESIGN.md, written out for n = 3, slip = 0.2."""
    mdp = nchain(3, slip=0.2, small=2.0, large=10.0, gamma=0.9)
    P = mdp.dense_P()
    # forward (0): 0.8 to the next state (or stay at 2), 0.2 back to 0; backward (1): mirrored.
    expected = np.array(
        [
            [[0.2, 0.8, 0.0], [0.8, 0.2, 0.0]],
            [[0.2, 0.0, 0.8], [0.8, 0.0, 0.2]],
            [[0.2, 0.0, 0.8], [0.8, 0.0, 0.2]],
        ]
    )
    np.testing.assert_allclose(P, expected, atol=PROB_ATOL)
    R = mdp.R.toarray().reshape(3, 2, 3)
    np.testing.assert_array_equal(R[:, :, 0], 2.0)  # backward carried out: small
    assert R[0, 0, 1] == R[1, 1, 2] == 0.0  # forward inside the chain: nothing
    np.testing.assert_array_equal(R[2, :, 2], 10.0)  # forward at the end: large
    np.testing.assert_allclose(mdp.r, expected_reward(mdp), atol=PROB_ATOL)
    np.testing.assert_allclose(mdp.r[2], [0.8 * 10 + 0.2 * 2, 0.2 * 10 + 0.8 * 2])
    np.testing.assert_array_equal(mdp.nu0, [1.0, 0.0, 0.0])
    assert terminal_state(mdp) is None


@pytest.mark.parametrize("gamma", [0.9, 0.99])
@pytest.mark.parametrize(
    ("n", "slip", "small", "large"), [(5, 0.2, 2.0, 10.0), (8, 0.1, 2.0, 10.0), (4, 0.5, 3.0, 1.0)]
)
def test_nchain_optimal_values_match_value_iteration(n, slip, small, large, gamma) -> None:
    """Property: policy enumeration (dense solves) equals VI, the Bellman fixed point."""
    expected = value_iteration(nchain(n, slip, small, large, gamma))
    got = nchain_optimal_values(n, slip, small, large, gamma)
    np.testing.assert_allclose(got, expected, rtol=0.0, atol=VALUE_ATOL)


def test_nchain_optimal_values_pinned() -> None:
    """The default chain's V*, pinned (computed once; both routes above agree with it)."""
    np.testing.assert_allclose(
        nchain_optimal_values(gamma=0.9),
        [25.4990848, 28.4850688, 32.6322688, 38.3922688, 46.3922688],
        atol=VALUE_ATOL,
    )


def test_nchain_optimal_values_rejects_what_it_cannot_enumerate() -> None:
    with pytest.raises(InvalidInputError, match=r"accepts n <= 14; got n = 15"):
        nchain_optimal_values(15)
    with pytest.raises(InvalidInputError, match=r"needs gamma < 1 .*got gamma = 1"):
        nchain_optimal_values(5, gamma=1.0)


# ---------------------------------------------------------------------------------- Lineworld


@pytest.mark.parametrize(("n", "gamma"), [(1, 0.9), (10, 0.9), (10, 0.99), (25, 0.5)])
def test_lineworld_closed_form_matches_value_iteration(n: int, gamma: float) -> None:
    mdp = lineworld(n, gamma)
    np.testing.assert_allclose(
        lineworld_optimal_values(n, gamma), value_iteration(mdp), rtol=0.0, atol=VALUE_ATOL
    )


def test_lineworld_tables_and_terminal() -> None:
    mdp = lineworld(4, gamma=0.9)
    P, S = mdp.dense_P(), 5
    assert terminal_state(mdp) == 4 == S - 1
    for s in range(4):
        assert P[s, 0, 4] == 1.0  # left ends the episode
        assert P[s, 1, s + 1] == 1.0  # right moves on (from 3 into the terminal, the goal)
    np.testing.assert_array_equal(P[4, :, 4], 1.0)
    np.testing.assert_array_equal(mdp.r, [[-1, 1]] * 4 + [[0, 0]])
    np.testing.assert_allclose(mdp.r, expected_reward(mdp))
    np.testing.assert_array_equal(lineworld_optimal_values(4, 1.0), [4, 3, 2, 1, 0])


# ----------------------------------------------------------------------------------- Gridmaze


def write(tmp_path, text: str):
    path = tmp_path / "map.txt"
    path.write_text(text)
    return str(path)


@pytest.mark.parametrize(
    ("text", "match"),
    [
        ("####\n#SG#\n###\n", r"map\.txt: ragged rows: line 3 has 3 characters, line 1 has 4"),
        ("#####\n#S.G#\n#.X.#\n#####", r"unknown character 'X' at row 2, column 2 \(0-based\)"),
        ("####\n#.G#\n####", r"map\.txt: the map has no start 'S'"),
        ("#####\n#SSG#\n#####", r"the map has 2 starts 'S' at \(row, col\) = \(1, 1\), \(1, 2\)"),
        ("####\n#S.#\n####", r"map\.txt: the map has no goal 'G'"),
        ("\n\n  \n", r"map\.txt: the map is empty"),
    ],
)
def test_map_file_errors(tmp_path, text: str, match: str) -> None:
    with pytest.raises(InvalidInputError, match=match):
        load_maze(write(tmp_path, text))


def test_map_file_loads(tmp_path) -> None:
    path = write(tmp_path, "\n######\n#S..G#   \n######\n\n")  # blank ends, trailing spaces
    mdp = make(f"gridmaze:map={path}")
    assert mdp.num_states == 4  # three open cells and the terminal
    assert shortest_path_length(load_maze(path)) == 3


def test_gridmaze_construction_errors() -> None:
    with pytest.raises(InvalidInputError, match=r"a layout must be a non-empty 2-D array"):
        GridMaze(np.array(["#", "S"]))
    with pytest.raises(InvalidInputError, match=r"map must be a name or a path; got 3"):
        load_maze(3)  # type: ignore[arg-type]
    maze = GridMaze(parse_layout("#####\n#S#G#\n#####"), name="walled")
    with pytest.raises(InvalidInputError, match=r"walled: no goal 'G' can be reached .*\(1, 1\)"):
        shortest_path_length(maze)
    with pytest.raises(InvalidInputError, match=r"values must have shape \(2,\) or \(1,\)"):
        maze.to_grid(np.zeros(5))
    with pytest.raises(InvalidInputError, match=r"no two connected open cells"):
        generate_maze(4, seed=0, walls=0.99)


def test_builtin_maps() -> None:
    assert builtin_maps() == ("corridor", "fourrooms", "umaze")
    for name in builtin_maps():
        maze = load_maze(name)
        assert shortest_path_length(maze) >= 1
        assert maze.layout[maze.start] == "S"


def test_gridmaze_state_order_and_terminal() -> None:
    maze = load_maze("umaze")
    N = maze.terminal_state
    assert maze.num_states == N + 1 == 36
    is_state = (maze.layout != "#") & (maze.layout != "G")
    np.testing.assert_array_equal(maze.cells, np.argwhere(is_state))  # row-major
    np.testing.assert_array_equal(maze.state_grid[maze.layout == "G"], N)
    assert maze.start_state == maze.state_grid[maze.start]
    grid = maze.to_grid(np.arange(N + 1.0))
    assert np.isnan(grid[maze.layout == "#"]).all()
    assert grid[tuple(maze.cells[7])] == 7.0
    mdp = maze.to_mdp(0.9)
    assert terminal_state(mdp) == N
    assert mdp.nu0[maze.start_state] == 1.0


@pytest.mark.parametrize("slip", [0.0, 0.2, 0.5])
def test_gridmaze_transitions(slip: float) -> None:
    """Each row against the rule written out cell by cell (a loop is fine in a test)."""
    maze = load_maze("umaze", slip=slip)
    mdp = maze.to_mdp(0.9)
    P = mdp.dense_P()
    H, W = maze.shape
    N = maze.terminal_state

    def land(cell, move):
        r, c = cell[0] + MOVES[move][0], cell[1] + MOVES[move][1]
        if not (0 <= r < H and 0 <= c < W) or maze.layout[r, c] == "#":
            return maze.state_grid[tuple(cell)]
        return maze.state_grid[r, c]  # N for a goal cell

    for s, cell in enumerate(maze.cells):
        for a in range(4):
            expected = np.zeros(N + 1)
            expected[land(cell, a)] += 1.0 - slip
            expected[land(cell, (a + 1) % 4)] += slip / 2
            expected[land(cell, (a + 3) % 4)] += slip / 2
            np.testing.assert_allclose(P[s, a], expected, atol=PROB_ATOL)
    np.testing.assert_array_equal(P[N, :, N], 1.0)
    R = mdp.R.toarray().reshape(N + 1, 4, N + 1)
    assert set(np.unique(R)) <= {0.0, GOAL_REWARD}
    np.testing.assert_array_equal(R[:N, :, N][P[:N, :, N] > 0], GOAL_REWARD)
    assert not R[:, :, :N].any() and not R[N].any()
    np.testing.assert_allclose(mdp.r, expected_reward(mdp), atol=PROB_ATOL)


@pytest.mark.parametrize("gamma", [0.9, 0.99])
@pytest.mark.parametrize("source", ["umaze", "fourrooms", "generated"])
def test_gridmaze_optimal_start_value(source: str, gamma: float) -> None:
    """Property: without slip, V*(start) = 10 gamma^(d-1) with d the BFS distance (VI oracle)."""
    maze = generate_maze(30, seed=7) if source == "generated" else load_maze(source)
    d = shortest_path_length(maze)
    V = value_iteration(maze.to_mdp(gamma))
    assert V[maze.start_state] == pytest.approx(GOAL_REWARD * gamma ** (d - 1), abs=VALUE_ATOL)


def test_generator_determinism_and_geometry() -> None:
    first, again = generate_maze(40, seed=5), generate_maze(40, seed=5)
    np.testing.assert_array_equal(first.layout, again.layout)
    other = generate_maze(40, seed=6)
    assert (first.layout != other.layout).any()
    layout = first.layout
    assert (layout[0] == "#").all() and (layout[-1] == "#").all()
    assert (layout[:, 0] == "#").all() and (layout[:, -1] == "#").all()
    open_cells = np.argwhere(layout != "#")
    distance = open_cells.sum(axis=1)
    assert tuple(open_cells[np.argmin(distance)]) == first.start
    assert tuple(first.goals[0]) == tuple(open_cells[np.argmax(distance)])
    # One 4-connected component: every open cell is reachable from S (BFS on the move graph).
    target = first.neighbours()
    N = first.terminal_state
    edges = (np.repeat(np.arange(N), 4), target.ravel())
    graph = sp.csr_matrix((np.ones(target.size), edges), shape=(N + 1, N + 1))
    reached = sp.csgraph.breadth_first_order(graph, first.start_state, return_predecessors=False)
    assert reached.size == N + 1  # all states and the goal
    # The wall fraction of the interior is near walls = 0.2 before pruning (and above it after).
    assert 0.2 <= (layout[1:-1, 1:-1] == "#").mean() <= 0.45


def test_generator_is_vectorized() -> None:
    """size = 300 (~7e4 states) builds fast; a per-cell Python loop would take seconds."""
    start = time.perf_counter()
    mdp = make("gridmaze:size=300,seed=3,slip=0.2")
    elapsed = time.perf_counter() - start
    assert mdp.num_states > 6e4
    assert elapsed < 3.0, elapsed


@pytest.mark.slow
def test_benchmark_maze_builds_in_seconds() -> None:
    """The benchmark's gridmaze:size=1000,slip=0.2 (~8e5 states): about 2.5 s on one core."""
    start = time.perf_counter()
    mdp = make("gridmaze:size=1000,seed=0,slip=0.2")
    elapsed = time.perf_counter() - start
    assert 7.5e5 < mdp.num_states < 8.5e5
    assert elapsed < 15.0, elapsed


def test_geometry_of_a_gridmaze_spec_matches_its_mdp():
    from exactrl.envs import geometry

    maze = geometry("gridmaze:size=12,seed=4,slip=0.1")
    mdp = make("gridmaze:size=12,seed=4,slip=0.1")
    assert maze is not None and maze.num_states == mdp.num_states
    assert (maze.to_mdp(mdp.gamma).P != mdp.P).nnz == 0
    assert geometry("nchain") is None and geometry("x.npz") is None
    with pytest.raises(InvalidInputError, match="unknown parameter 'sise'"):
        geometry("gridmaze:sise=3")
