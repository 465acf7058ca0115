"""Infeasible actions (``r = -inf`` or ``TabularMDP(actions=mask)``) in every solver outside the LP.

Oracles: closed forms (QuantEcon's ``test_ddp.py`` examples, Puterman's Example 6.2.1), brute force
over the deterministic feasible policies, and the same MDP with the infeasible action removed by
re-indexing, which is a different MDP with the same answer.
"""

from __future__ import annotations

import itertools
import json

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from exactrl import InvalidInputError, InvalidMDPError, TabularMDP, cli, dp, envs
from exactrl._gauss_seidel import _solve as gauss_seidel_solve
from exactrl._gauss_seidel import gauss_seidel_mpi
from exactrl.envs import load_npz, save_npz
from tests.strategies import masked_mdps

#: Every DP solver here certifies ||V - V*|| <= SOLVER_TOL.
SOLVER_TOL = 1e-9
#: Two certified solvers, or one against a dense solve of values up to |r|/(1-γ) ~ 3000.
AGREEMENT_ATOL = 1e-7
EXAMPLES = settings(max_examples=40)


def dense_policy_value(mdp: TabularMDP, actions: np.ndarray) -> np.ndarray:
    """V of the deterministic policy s -> actions[s] by a dense LAPACK solve."""
    S = mdp.num_states
    P_pi = mdp.dense_P()[np.arange(S), actions]
    r_pi = mdp.r[np.arange(S), actions]
    return np.linalg.solve(np.eye(S) - mdp.gamma * P_pi, r_pi)


def brute_force(mdp: TabularMDP) -> tuple[np.ndarray, set[tuple[int, ...]]]:
    """Oracle: V* = the elementwise max of V^π over every deterministic *feasible* π (an optimal
    policy dominates all of them), and the set of those π that attain it (to AGREEMENT_ATOL)."""
    choices = [np.flatnonzero(row) for row in mdp.actions]
    values = {
        policy: dense_policy_value(mdp, np.array(policy)) for policy in itertools.product(*choices)
    }
    V_star = np.max(np.array(list(values.values())), axis=0)
    optimal = {p for p, V in values.items() if np.max(np.abs(V - V_star)) <= AGREEMENT_ATOL}
    return V_star, optimal


def assert_respects_mask(mdp: TabularMDP, solution) -> None:
    """No mass on an infeasible pair; Q = -inf exactly there and finite elsewhere."""
    assert not np.any(solution.policy[~mdp.actions] > 0.0)
    assert np.all(solution.Q[~mdp.actions] == -np.inf)
    assert np.all(np.isfinite(solution.Q[mdp.actions]))


# --------------------------------------------------------------------------------------------
# QuantEcon's test_ddp.py examples (their data and expected values, not their code)
# --------------------------------------------------------------------------------------------


def quantecon_puterman() -> TabularMDP:
    """QuantEcon.py, quantecon/markov/tests/test_ddp.py, ``TestDiscreteDP.setup_method`` (from
    Puterman 2005, §3.1): R = [[5, 10], [-1, -inf]] (state 1 has one feasible action), Q[0, 0] =
    (1/2, 1/2), Q[0, 1] = Q[1, :] = (0, 1), beta = 0.95."""
    P = np.zeros((2, 2, 2))
    P[0, 0] = [0.5, 0.5]
    P[0, 1] = [0.0, 1.0]
    P[1, :] = [0.0, 1.0]
    return TabularMDP(P=P, r=[[5.0, 10.0], [-1.0, -np.inf]], gamma=0.95, name="quantecon-ddp")


#: Their analytical solution for beta > 10/11 (Puterman Example 6.2.1) and sigma_star = [0, 0].
BETA = 0.95
V_STAR_PUTERMAN = np.array([(5 - 5.5 * BETA) / ((1 - 0.5 * BETA) * (1 - BETA)), -1 / (1 - BETA)])
SIGMA_STAR_PUTERMAN = [0, 0]


def quantecon_sa_product(zero_row: bool) -> TabularMDP:
    """QuantEcon.py test_ddp.py, ``test_ddp_to_sa_and_to_product``: R = [[0, 1], [1, 0],
    [-inf, 1]], Q = 1/3 everywhere except Q[0, 0] = (0, 2/3, 1/3), beta = 0.95. Their product form
    (``funky_Q``) has Q[2, 0] = 0, the row of the infeasible pair: ``zero_row=True``."""
    P = np.full((3, 2, 3), 1.0 / 3.0)
    P[0, 0] = [0.0, 2.0 / 3.0, 1.0 / 3.0]
    if zero_row:
        P[2, 0] = 0.0
    return TabularMDP(P=P, r=[[0.0, 1.0], [1.0, 0.0], [-np.inf, 1.0]], gamma=0.95)


def solve_all(mdp: TabularMDP):
    """vi, pi, mpi (numpy and the numba kernel, both sweep kinds) at SOLVER_TOL."""
    yield dp.value_iteration(mdp, tol=SOLVER_TOL)
    yield dp.policy_iteration(mdp, tol=SOLVER_TOL)
    yield dp.modified_policy_iteration(mdp, tol=SOLVER_TOL, backend="numpy")
    yield gauss_seidel_mpi(mdp, tol=SOLVER_TOL)
    for method in ("gauss-seidel", "jacobi"):
        yield gauss_seidel_solve(mdp, SOLVER_TOL, 100_000, None, method)


def test_quantecon_puterman_example_gives_their_answer():
    mdp = quantecon_puterman()
    assert mdp.actions.tolist() == [[True, True], [True, False]]
    for solution in solve_all(mdp):
        np.testing.assert_allclose(solution.V, V_STAR_PUTERMAN, atol=AGREEMENT_ATOL, rtol=0)
        assert solution.policy.argmax(axis=1).tolist() == SIGMA_STAR_PUTERMAN
        assert solution.certificate["error_bound"] <= SOLVER_TOL
        assert_respects_mask(mdp, solution)


def test_quantecon_sa_and_product_forms_give_the_closed_form():
    """r <= 1 everywhere and the policy (1, 0, 1) earns 1 in every state: V* = 1/(1-β) = 20,
    sigma* = (1, 0, 1), unique (every other feasible action pays 0). The same from the -inf form,
    the product form with a zero row, and the explicit mask."""
    forms = [
        quantecon_sa_product(zero_row=False),
        quantecon_sa_product(zero_row=True),
        TabularMDP(
            P=np.full((3, 2, 3), 1.0 / 3.0),
            r=[[0.0, 1.0], [1.0, 0.0], [7.0, 1.0]],  # the mask overrides r[2, 0]
            gamma=0.95,
            actions=[[True, True], [True, True], [False, True]],
        ),
    ]
    for mdp in forms:
        for solution in solve_all(mdp):
            np.testing.assert_allclose(solution.V, np.full(3, 20.0), atol=AGREEMENT_ATOL, rtol=0)
            assert solution.policy.argmax(axis=1).tolist() == [1, 0, 1]
            assert_respects_mask(mdp, solution)
    # The zero row became a self-loop: P stays a kernel.
    assert forms[1].dense_P()[2, 0].tolist() == [0.0, 0.0, 1.0]


@pytest.mark.parametrize(
    ("r", "actions", "state"),
    [
        # test_ddp_negative_inf_error: R = [[0, 1], [0, -inf], [-inf, -inf]]
        ([[0.0, 1.0], [0.0, -np.inf], [-np.inf, -np.inf]], None, 2),
        # test_ddp_no_feasible_action_error: s_indices = [0, 0, 2, 2] (state 1 has no pair)
        ([[1.0, 0.0], [0.0, 0.0], [0.0, 1.0]], [[1, 1], [0, 0], [1, 1]], 1),
        # test_ddp_no_feasible_action_error_trailing_state: s_indices = [0, 0, 1, 1]
        ([[1.0, 0.0], [0.0, 1.0], [0.0, 0.0]], [[1, 1], [1, 1], [0, 0]], 2),
    ],
)
def test_quantecon_states_without_a_feasible_action_are_errors(tmp_path, capsys, r, actions, state):
    """Their ValueError, here an InvalidMDPError naming the state: in the core, from an .npz
    (``action_mask``) and on the command line (exit 2, one line)."""
    P = np.full((3, 2, 3), 1.0 / 3.0)
    message = rf"state {state} has none"
    with pytest.raises(InvalidMDPError, match=message):
        TabularMDP(P=P, r=r, gamma=0.95, actions=actions)
    arrays = {"P": P, "r": np.array(r), "gamma": np.array(0.95)}
    if actions is not None:
        arrays["action_mask"] = np.array(actions, dtype=bool)
    path = tmp_path / "no_action.npz"
    np.savez(path, **arrays)
    with pytest.raises(InvalidMDPError, match=message):
        load_npz(path)
    status = cli.main(["solve", "vi", str(path)])
    err = capsys.readouterr().err
    assert status == 2
    assert err.count("\n") == 1 and message in err and "Traceback" not in err


# --------------------------------------------------------------------------------------------
# every DP solver respects the mask
# --------------------------------------------------------------------------------------------


@EXAMPLES
@given(masked_mdps(max_states=5, max_actions=3))
def test_dp_solvers_equal_brute_force_over_feasible_policies(mdp):
    """Property: vi, pi, mpi (numpy and numba) return V* of the feasible policies, a policy
    among the optimal feasible ones, Q = -inf exactly on the infeasible pairs; oracle: brute force
    over every deterministic feasible policy (dense solves)."""
    V_star, optimal = brute_force(mdp)
    for solution in solve_all(mdp):
        np.testing.assert_allclose(solution.V, V_star, atol=AGREEMENT_ATOL, rtol=0)
        assert tuple(solution.policy.argmax(axis=1).tolist()) in optimal
        assert_respects_mask(mdp, solution)
        assert dp.certify(mdp, solution.V)["error_bound"] <= SOLVER_TOL


@EXAMPLES
@given(st.data())
def test_policy_evaluation_of_feasible_policies_never_meets_zero_times_inf(data):
    """Property: V^π, ⟨ν0, V^π⟩ and the occupancy of a stochastic feasible policy match the dense
    solve with r_π from the feasible pairs only (no nan: RuntimeWarnings are errors in tests)."""
    mdp = data.draw(masked_mdps())
    rng = np.random.default_rng(data.draw(st.integers(0, 2**32 - 1)))
    policy = np.where(mdp.actions, rng.exponential(size=mdp.actions.shape), 0.0)
    policy /= policy.sum(axis=1, keepdims=True)
    P_pi = np.einsum("sa,sat->st", policy, mdp.dense_P())
    r_pi = np.where(mdp.actions, policy * np.where(mdp.actions, mdp.r, 0.0), 0.0).sum(axis=1)
    dense = np.linalg.solve(np.eye(mdp.num_states) - mdp.gamma * P_pi, r_pi)
    np.testing.assert_allclose(dp.policy_evaluation(mdp, policy), dense, atol=1e-8, rtol=0)
    assert abs(dp.policy_value(mdp, policy) - mdp.nu0 @ dense) < 1e-8
    p = dp.occupancy_measure(mdp, policy)
    assert np.all(p[~mdp.actions] == 0.0)
    assert abs(np.sum(p * mdp.finite_r) - (1 - mdp.gamma) * mdp.nu0 @ dense) < 1e-8
    assert np.isfinite(dp.policy_value(mdp.replace(gamma=1.0), policy))


def test_policies_with_mass_on_an_infeasible_pair_are_rejected():
    mdp = quantecon_puterman()
    bad = np.array([[1.0, 0.0], [0.5, 0.5]])
    for call in (
        lambda: dp.policy_evaluation(mdp, bad),
        lambda: dp.policy_value(mdp, bad),
        lambda: dp.occupancy_measure(mdp, bad),
        lambda: dp.policy_iteration(mdp, policy0=np.array([[1.0, 0.0], [0.0, 1.0]])),
    ):
        with pytest.raises(InvalidMDPError, match=r"infeasible.*\(s, a\) = \(1, 1\)"):
            call()


def test_policy_iteration_starts_feasible_and_improves():
    """The default start (greedy for r) is feasible; the improvement threshold is finite (it was
    inf from max|r| = inf, and PI then stopped at its start policy)."""
    mdp = quantecon_puterman()
    solution = dp.policy_iteration(mdp, tol=SOLVER_TOL)
    assert solution.iterations == 2  # start (1, 0), then the switch to (0, 0)
    assert np.isfinite(solution.certificate["improvement_threshold"])


# --------------------------------------------------------------------------------------------
# the numba kernel on a masked maze
# --------------------------------------------------------------------------------------------


def masked_maze(size: int, slip: float) -> tuple[TabularMDP, TabularMDP]:
    """``gridmaze:size=N`` and the same maze with every move into a wall infeasible (the moves
    whose P(s | s, a) = 1, except at the terminal state, whose actions all stay)."""
    maze = envs.make(f"gridmaze:size={size},slip={slip}", gamma=0.99)
    S = maze.num_states
    mask = maze.dense_P()[np.arange(S), :, np.arange(S)] < 1.0
    mask[-1] = True
    assert mask.any(axis=1).all() and not mask.all()
    return maze, maze.replace(actions=mask)


@pytest.mark.parametrize("method", ["gauss-seidel", "jacobi"])
def test_gauss_seidel_kernel_on_a_masked_maze(method):
    """The numba kernel (S*A >= 1000: the default mpi backend) on a maze where moving into a wall
    is infeasible. Oracle 1: without slip such a move only wastes a step (it stays, paying 0,
    while rewards are >= 0), so V* equals that of the unmasked maze (policy iteration). Oracle 2:
    policy iteration on the masked maze itself."""
    maze, masked = masked_maze(20, 0.0)
    assert masked.num_states * masked.num_actions >= 1000
    reference = dp.policy_iteration(maze, tol=SOLVER_TOL).V
    solution = gauss_seidel_solve(masked, SOLVER_TOL, 100_000, None, method)
    np.testing.assert_allclose(solution.V, reference, atol=AGREEMENT_ATOL, rtol=0)
    assert_respects_mask(masked, solution)
    default = dp.modified_policy_iteration(masked, tol=SOLVER_TOL)
    assert default.solver == "numba-gauss-seidel"
    np.testing.assert_allclose(default.V, reference, atol=AGREEMENT_ATOL, rtol=0)
    assert_respects_mask(masked, default)


def test_gauss_seidel_kernel_on_a_slippery_masked_maze():
    _, masked = masked_maze(20, 0.2)
    reference = dp.policy_iteration(masked, tol=SOLVER_TOL)
    assert_respects_mask(masked, reference)
    for method in ("gauss-seidel", "jacobi"):
        solution = gauss_seidel_solve(masked, SOLVER_TOL, 100_000, None, method)
        np.testing.assert_allclose(solution.V, reference.V, atol=AGREEMENT_ATOL, rtol=0)
        assert_respects_mask(masked, solution)


# --------------------------------------------------------------------------------------------
# .npz files and the command line
# --------------------------------------------------------------------------------------------


@pytest.mark.parametrize("compress", [False, True])
def test_npz_round_trip_keeps_the_mask(tmp_path, compress):
    mdp = quantecon_sa_product(zero_row=True)
    path = tmp_path / "masked.npz"
    save_npz(mdp, path, compress=compress)
    with np.load(path, allow_pickle=False) as archive:
        assert archive["action_mask"].dtype == bool
        assert archive["action_mask"].tolist() == mdp.actions.tolist()
    loaded = load_npz(path)
    assert loaded.actions.tolist() == mdp.actions.tolist() and loaded.has_infeasible
    assert np.array_equal(loaded.r, mdp.r) and (loaded.P != mdp.P).nnz == 0
    # An MDP without infeasible actions writes no mask (files stay as they were).
    save_npz(envs.make("nchain"), tmp_path / "plain.npz")
    with np.load(tmp_path / "plain.npz", allow_pickle=False) as archive:
        assert "action_mask" not in archive.files


def test_npz_mask_alone_marks_the_pairs_infeasible(tmp_path):
    """A hand-written file with finite r and an action_mask: the mask decides."""
    path = tmp_path / "by_mask.npz"
    P = np.full((3, 2, 3), 1.0 / 3.0)
    r = np.array([[0.0, 1.0], [1.0, 0.0], [5.0, 1.0]])
    np.savez(path, P=P, r=r, action_mask=np.array([[1, 1], [1, 1], [0, 1]], dtype=bool))
    mdp = load_npz(path, gamma=0.95)
    assert mdp.r[2, 0] == -np.inf and mdp.actions[2].tolist() == [False, True]


@pytest.mark.parametrize(
    ("mask", "match"),
    [
        (
            np.ones((3, 3), dtype=bool),
            r"action_mask must be a bool array of shape \(S, A\) = \(3, 2\)",
        ),
        (np.ones((3, 2), dtype=np.int64), r"action_mask must be a bool array.*dtype int64"),
    ],
)
def test_npz_bad_mask_is_an_error_naming_the_key(tmp_path, mask, match):
    path = tmp_path / "bad_mask.npz"
    np.savez(path, P=np.full((3, 2, 3), 1.0 / 3.0), r=np.zeros((3, 2)), action_mask=mask)
    with pytest.raises(InvalidInputError, match=match):
        load_npz(path)


def test_cli_solve_vi_on_a_masked_npz_prints_null_q(tmp_path, capsys):
    path = tmp_path / "masked.npz"
    save_npz(quantecon_puterman(), path)
    status = cli.main(["solve", "vi", str(path), "--json"])
    out, err = capsys.readouterr()
    assert status == 0, err
    record = json.loads(out)
    assert record["Q"][1][1] is None
    assert all(value is not None for value in (*record["Q"][0], record["Q"][1][0]))
    assert record["policy"] == [[1.0, 0.0], [1.0, 0.0]]
    np.testing.assert_allclose(record["V"], V_STAR_PUTERMAN, atol=1e-7, rtol=0)
