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
    """vi, pi, mpi (numpy and the numba kernel, both sweep kinds, Jacobi with and without action
    elimination) at SOLVER_TOL."""
    yield dp.value_iteration(mdp, tol=SOLVER_TOL)
    yield dp.policy_iteration(mdp, tol=SOLVER_TOL)
    yield dp.modified_policy_iteration(mdp, tol=SOLVER_TOL, backend="numpy")
    yield gauss_seidel_mpi(mdp, tol=SOLVER_TOL)
    for method in ("gauss-seidel", "jacobi"):
        yield gauss_seidel_solve(mdp, SOLVER_TOL, 100_000, None, method)
    yield gauss_seidel_solve(mdp, SOLVER_TOL, 100_000, None, "jacobi", eliminate=True)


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
        with pytest.raises(InvalidInputError, match=r"infeasible.*\(s, a\) = \(1, 1\)"):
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
    S, A = maze.num_states, maze.num_actions
    stay = np.asarray(maze.P[np.arange(S * A), np.repeat(np.arange(S), A)]).reshape(S, A)
    mask = stay < 1.0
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


def test_default_mpi_on_a_large_masked_maze_uses_the_gauss_seidel_kernel():
    """mpi's default backend on a 2661-state maze (deep: Gauss-Seidel sweeps), oracle as above."""
    maze, masked = masked_maze(60, 0.0)
    reference = dp.policy_iteration(maze, tol=SOLVER_TOL).V
    solution = dp.modified_policy_iteration(masked, tol=SOLVER_TOL)
    assert solution.solver == "numba-gauss-seidel" and solution.extras["sweep"] == "gauss-seidel"
    np.testing.assert_allclose(solution.V, reference, atol=AGREEMENT_ATOL, rtol=0)
    assert_respects_mask(masked, solution)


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
    # exactrl export writes it too.
    assert cli.main(["export", str(path), str(tmp_path / "exported.npz")]) == 0
    assert load_npz(tmp_path / "exported.npz").actions.tolist() == mdp.actions.tolist()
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


# --------------------------------------------------------------------------------------------
# offline: behaviour policies, datasets, the empirical MDP
# --------------------------------------------------------------------------------------------


def with_infeasible_column(base: TabularMDP, k: int, rng, zero_row: bool, by_mask: bool):
    """``base`` (A - 1 actions) with a new action inserted at index k, infeasible in every state.

    Its row of P goes to a random state (or is all zero) and, given by mask, its r is large:
    a solver that let it in would notice. Removing column k re-indexes back to ``base``.
    """
    S, A1 = base.num_states, base.num_actions
    P_new = np.zeros((S, 1, S)) if zero_row else np.eye(S)[rng.integers(S, size=S)][:, None, :]
    P = np.concatenate([base.dense_P()[:, :k], P_new, base.dense_P()[:, k:]], axis=1)
    extra = np.full((S, 1), 100.0 if by_mask else -np.inf)
    r = np.concatenate([base.r[:, :k], extra, base.r[:, k:]], axis=1)
    mask = np.ones((S, A1 + 1), dtype=bool)
    mask[:, k] = False
    return TabularMDP(P=P, r=r, gamma=base.gamma, nu0=base.nu0, actions=mask if by_mask else None)


def insert_zero_column(array: np.ndarray, k: int) -> np.ndarray:
    return np.insert(array, k, 0.0, axis=1)


def drop(array: np.ndarray, k: int) -> np.ndarray:
    return np.delete(array, k, axis=1)


def masked_nchain() -> tuple[TabularMDP, TabularMDP]:
    """NChain (A = 2) and the same chain with a third action at index 1, infeasible everywhere."""
    base = envs.make("nchain", gamma=0.9)
    return base, with_infeasible_column(base, 1, np.random.default_rng(0), False, True)


def test_behavior_policies_range_over_feasible_actions():
    """uniform/optimal/epsilon on the masked chain = the unmasked chain's with a zero column."""
    base, mdp = masked_nchain()
    from exactrl.datasets import behavior_policy

    for spec in ("uniform", "optimal", "epsilon:0.3", "always:0", "always:2"):
        expected = insert_zero_column(
            behavior_policy(base, spec.replace("always:2", "always:1")), 1
        )
        np.testing.assert_array_equal(behavior_policy(mdp, spec), expected)
    with pytest.raises(InvalidInputError, match=r"always:1 .* infeasible in state 0 \(5 such"):
        behavior_policy(mdp, "always:1")


def test_generate_dataset_never_takes_an_infeasible_action():
    from exactrl.datasets import behavior_policy, generate_dataset

    mdp = quantecon_sa_product(zero_row=False)
    data = generate_dataset(mdp, behavior_policy(mdp, "uniform"), episodes=50, horizon=40, seed=3)
    assert mdp.actions[data.s, data.a].all()
    assert np.isfinite(data.r).all() and (data.s == 2).any()
    with pytest.raises(InvalidInputError, match=r"pi_b must put no mass on infeasible.*\(2, 0\)"):
        generate_dataset(mdp, np.full((3, 2), 0.5), episodes=1, horizon=1, seed=0)


def test_empirical_mdp_carries_the_mask():
    """Infeasible pairs stay infeasible (r = -inf, never 'unseen'); unseen feasible pairs keep the
    zero-reward self-loop; a state never left gets pi_b uniform over its feasible actions."""
    from exactrl.datasets import Dataset, empirical_mdp

    mask = np.array([[True, True, False], [False, True, True], [True, False, True]])
    # (0, 0) -> 1 -> (1, 2) -> 0; state 2 is never left; (0, 1) and (1, 1) are never seen.
    data = Dataset(
        s=[0, 1], a=[0, 2], r=[1.0, 2.0], s_next=[1, 0], done=[False, False], episode=[0, 0],
        num_states=3, num_actions=3,
    )  # fmt: skip
    model = empirical_mdp(data, gamma=0.9, actions=mask)
    assert model.mdp.actions.tolist() == mask.tolist()
    assert model.mdp.r.tolist() == [[1.0, 0.0, -np.inf], [-np.inf, 0.0, 2.0], [0.0, -np.inf, 0.0]]
    assert model.unseen.tolist() == [
        [False, True, False],
        [False, True, False],
        [True, False, True],
    ]
    assert model.pi_b.tolist() == [[1.0, 0.0, 0.0], [0.0, 0.0, 1.0], [0.5, 0.0, 0.5]]
    assert model.mdp.dense_P()[0, 1].tolist() == [1.0, 0.0, 0.0]  # the unseen self-loop
    plain = empirical_mdp(data, gamma=0.9)  # without the mask: as before
    assert plain.mdp.actions.all() and plain.pi_b[2].tolist() == [1 / 3] * 3
    bad = Dataset(
        s=[0], a=[2], r=[0.0], s_next=[1], done=[False], episode=[0], num_states=3, num_actions=3
    )
    with pytest.raises(InvalidInputError, match=r"transition 0 takes action a = 2 in state s = 0"):
        empirical_mdp(bad, gamma=0.9, actions=mask)


# --------------------------------------------------------------------------------------------
# offline: IQL, EIQL, CQL equal their values on the re-indexed MDP
# --------------------------------------------------------------------------------------------


@st.composite
def reindexed_problems(draw):
    """(masked MDP, pi_b, k, base MDP, base pi_b): action k infeasible in every state of the
    masked MDP; deleting column k gives the base problem (a different MDP, the same answer)."""
    from tests.strategies import mdps

    base = draw(mdps(max_states=6, max_actions=3, max_gamma=0.95))
    seed = draw(st.integers(0, 2**32 - 1))
    rng = np.random.default_rng(seed)
    k = draw(st.integers(0, base.num_actions))
    mdp = with_infeasible_column(base, k, rng, draw(st.booleans()), draw(st.booleans()))
    weights = rng.exponential(size=base.r.shape) * (rng.random(base.r.shape) < 0.7)
    weights[np.arange(base.num_states), rng.integers(base.num_actions, size=base.num_states)] = 1
    pi_b_base = weights / weights.sum(axis=1, keepdims=True)
    return mdp, insert_zero_column(pi_b_base, k), k, base, pi_b_base


def assert_same_offline_answer(masked, plain, k, atol=AGREEMENT_ATOL):
    np.testing.assert_allclose(masked.V, plain.V, atol=atol, rtol=0)
    np.testing.assert_allclose(drop(masked.Q, k), plain.Q, atol=atol, rtol=0)
    assert np.all(masked.Q[:, k] == -np.inf)
    assert np.all(masked.policy[:, k] == 0.0)
    policy, reference = drop(masked.policy, k), plain.policy
    if np.all((reference == 0.0) | (reference == 1.0)):
        # Greedy policies: near-ties may break either way between the two roundoffs; each
        # choice must be as good (to atol) as the other in the other's Q.
        rows, Q = np.arange(len(policy)), drop(masked.Q, k)
        mine, theirs = policy.argmax(axis=1), reference.argmax(axis=1)
        assert np.all(plain.Q[rows, mine] >= plain.Q[rows, theirs] - atol)
        assert np.all(Q[rows, theirs] >= Q[rows, mine] - atol)
    else:
        np.testing.assert_allclose(policy, reference, atol=1e-9, rtol=0)


@EXAMPLES
@given(reindexed_problems())
def test_offline_fixed_points_equal_the_reindexed_mdp(problem):
    """Property: IQL, EIQL (every unseen rule; greedy) and CQL(H), CQL-Bohn (actions="all") on
    the masked MDP put no mass on the infeasible action, have Q = -inf there, and equal their
    answers on the MDP with that action removed by re-indexing; oracle: the re-indexed MDP."""
    from exactrl.cql import cql, cql_bohn
    from exactrl.eiql import eiql
    from exactrl.iql import iql

    mdp, pi_b, k, base, pi_b_base = problem
    assert_same_offline_answer(
        iql(mdp, pi_b, tau=0.8, beta=2.0), iql(base, pi_b_base, tau=0.8, beta=2.0), k
    )
    for unseen, extra in (("model", {}), ("support", {}), ("initial", {"q_init": 1e3})):
        options = {"p": 0.3, "tau": 0.8, "unseen": unseen, **extra}
        assert_same_offline_answer(eiql(mdp, pi_b, **options), eiql(base, pi_b_base, **options), k)
    assert_same_offline_answer(cql(mdp, pi_b, alpha=1.0), cql(base, pi_b_base, alpha=1.0), k)
    bohn = {"alpha": 1.0, "anchor": "fixed", "actions": "all"}
    assert_same_offline_answer(cql_bohn(mdp, pi_b, **bohn), cql_bohn(base, pi_b_base, **bohn), k)


def test_eiql_softmax_ranges_over_feasible_actions():
    """The softmax out-of-sample policy with q_init above every value: on the masked chain it
    equals the unmasked chain's (re-indexed), and gives the infeasible action no weight."""
    from exactrl.eiql import eiql

    base, mdp = masked_nchain()
    pi_b_base = np.tile([1.0, 0.0], (base.num_states, 1))  # action 1 unseen everywhere
    options = {"p": 0.2, "tau": 0.7, "policy": "softmax", "beta": 0.5, "unseen": "initial"}
    options["q_init"] = 50.0
    masked = eiql(mdp, insert_zero_column(pi_b_base, 1), **options)
    plain = eiql(base, pi_b_base, **options)
    assert_same_offline_answer(masked, plain, 1, atol=1e-8)
    assert np.all(masked.policy[:, 2] > 0.0)  # the feasible unseen action does get weight


def test_offline_on_data_from_a_masked_mdp_equals_the_reindexed_data():
    """End to end: data from the masked chain, its empirical MDP with the mask, exact and sampled
    IQL/EIQL/CQL, against the same data with actions re-indexed on the unmasked chain."""
    from exactrl import sampled_offline
    from exactrl.cql import cql
    from exactrl.datasets import Dataset, behavior_policy, empirical_mdp, generate_dataset
    from exactrl.eiql import eiql
    from exactrl.iql import iql

    base, mdp = masked_nchain()
    data = generate_dataset(mdp, behavior_policy(mdp, "uniform"), episodes=20, horizon=15, seed=1)
    assert not np.any(data.a == 1)
    fields = {f: getattr(data, f) for f in ("s", "r", "s_next", "done", "episode")}
    data_base = Dataset(a=np.where(data.a > 1, data.a - 1, data.a), **fields, num_states=5,
                        num_actions=2)  # fmt: skip
    emp = empirical_mdp(data, gamma=0.9, nu0=mdp.nu0, actions=mdp.actions)
    emp_base = empirical_mdp(data_base, gamma=0.9, nu0=base.nu0)
    np.testing.assert_array_equal(emp.pi_b, insert_zero_column(emp_base.pi_b, 1))
    solvers = (
        (iql, sampled_offline.sampled_iql, {"tau": 0.7}),
        (eiql, sampled_offline.sampled_eiql, {"p": 0.3, "tau": 0.7, "unseen": "initial"}),
        (cql, sampled_offline.sampled_cql, {"alpha": 1.0}),
    )
    for exact, sampled, options in solvers:
        assert_same_offline_answer(
            exact(emp.mdp, emp.pi_b, **options), exact(emp_base.mdp, emp_base.pi_b, **options), 1
        )
        run = sampled(data, gamma=0.9, steps=300, seed=0, actions=mdp.actions, **options)
        run_base = sampled(data_base, gamma=0.9, steps=300, seed=0, **options)
        assert_same_offline_answer(run, run_base, 1, atol=1e-10)


def test_sampled_offline_on_a_state_never_left_avoids_the_infeasible_action():
    """A state never left gets pi_b uniform over its feasible actions in the sampled methods too:
    without the mask the AWR policy there would put 1/A on the infeasible action."""
    from exactrl import sampled_offline
    from exactrl.datasets import Dataset

    mask = np.array([[True, True], [False, True]])
    data = Dataset(
        s=[0, 0], a=[0, 1], r=[1.0, 0.0], s_next=[1, 0], done=[False, False], episode=[0, 1],
        num_states=2, num_actions=2,
    )  # fmt: skip
    for run in (sampled_offline.sampled_iql, sampled_offline.sampled_eiql):
        result = run(data, gamma=0.9, steps=50, seed=0, actions=mask)
        assert result.policy[1].tolist() == [0.0, 1.0] and result.Q[1, 0] == -np.inf
    result = sampled_offline.sampled_cql(data, gamma=0.9, steps=50, seed=0, actions=mask)
    assert result.policy[1].tolist() == [0.0, 1.0] and result.Q[1, 0] == -np.inf
    with pytest.raises(InvalidInputError, match="state s = 1, which is infeasible"):
        sampled_offline.sampled_iql(
            Dataset(s=[1], a=[0], r=[0.0], s_next=[0], done=[False], episode=[0], num_states=2,
                    num_actions=2),
            gamma=0.9, steps=1, actions=mask,
        )  # fmt: skip


@pytest.mark.parametrize("source", [("--behavior", "uniform"), ("--dataset", "uniform,episodes=5")])
@pytest.mark.parametrize("algorithm", ["iql", "eiql", "cql"])
def test_cli_offline_on_a_masked_npz(tmp_path, capsys, algorithm, source):
    _, mdp = masked_nchain()
    path = tmp_path / "masked_chain.npz"
    save_npz(mdp, path)
    status = cli.main(["solve", algorithm, str(path), *source, "--json"])
    out, err = capsys.readouterr()
    assert status == 0, err
    record = json.loads(out)
    assert all(row[1] is None for row in record["Q"])
    assert all(row[1] == 0.0 for row in record["policy"])
    assert "RuntimeWarning" not in err


def test_the_gym_env_of_a_masked_mdp_refuses_infeasible_actions_and_shows_the_mask():
    """MDPEnv: info['action_mask'] (gymnasium's convention) from reset and step; an infeasible
    action is one error line, never a -inf reward."""
    from exactrl.envs.gym_adapter import MDPEnv

    P = np.zeros((2, 2, 2))
    P[0, 0, 1] = P[1, 0, 1] = P[1, 1, 1] = 1.0
    env = MDPEnv(TabularMDP(P=P, r=[[0.0, -np.inf], [1.0, 0.0]], gamma=0.9, nu0=[1.0, 0.0]))
    state, info = env.reset(seed=0)
    assert state == 0 and info["action_mask"].tolist() == [1, 0]
    with pytest.raises(InvalidInputError, match="action 1 is not available in state 0"):
        env.step(1)
    state, reward, _, _, info = env.step(0)
    assert (state, reward) == (1, 0.0) and info["action_mask"].tolist() == [1, 1]
    assert "action_mask" not in MDPEnv(envs.make("nchain")).reset(seed=0)[1]


def test_terminal_state_ignores_infeasible_actions():
    """An absorbing zero-reward last state is terminal even when one of its actions is
    infeasible (r = -inf there counts as no reward)."""
    from exactrl.envs._base import terminal_state

    P = np.zeros((2, 2, 2))
    P[0, :, 1] = P[1, :, 1] = 1.0
    assert terminal_state(TabularMDP(P=P, r=[[1.0, 0.0], [0.0, -np.inf]], gamma=0.9)) == 1
    assert terminal_state(TabularMDP(P=P, r=[[1.0, 0.0], [0.5, -np.inf]], gamma=0.9)) is None
