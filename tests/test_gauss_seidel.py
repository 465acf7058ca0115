"""Gauss-Seidel modified policy iteration (numba) against an independent exact route.

The oracle is policy iteration written here with dense (or sparse) linear solves: it returns
V^* up to rounding, independent of any sweep, ordering or stopping rule of the solver under test.
"""

from __future__ import annotations

import numpy as np
import pytest
import scipy.sparse as sp
import scipy.sparse.linalg as spla
from hypothesis import given, settings

from exactrl import InvalidInputError, SolverError, TabularMDP, UnsupportedDiscountError
from exactrl._gauss_seidel import _solve, gauss_seidel_mpi, sweep_order
from exactrl.dp import certify
from tests.strategies import mdps

#: The accuracy the brief asks of every exact DP solver against an independent route.
AGREEMENT = 1e-7
#: Rounding slack for comparing a certified bound to a measured error (values are O(10^3) at most).
ROUNDING = 1e-9
TOL = 1e-8


def oracle_values(mdp: TabularMDP) -> np.ndarray:
    """V* by exact policy iteration: solve (I - γ P_π) V = r_π, improve, repeat until stable."""
    S, A = mdp.num_states, mdp.num_actions
    policy = np.zeros(S, dtype=np.int64)
    for _ in range(1000):
        rows = np.arange(S) * A + policy
        P_pi = mdp.P[rows]
        V = spla.spsolve(
            sp.identity(S, format="csc") - mdp.gamma * P_pi.tocsc(), mdp.r.ravel()[rows]
        )
        V = np.atleast_1d(V)
        Q = mdp.backup(V)
        # Switch only on a strict improvement so that ties cannot cycle.
        better = Q.max(axis=1) > Q[np.arange(S), policy] + 1e-12 * (1.0 + np.abs(V))
        if not better.any():
            return V
        policy = np.where(better, Q.argmax(axis=1), policy)
    raise AssertionError("oracle policy iteration did not stabilize")


def small_maze(size: int, slip: float, seed: int, gamma: float) -> TabularMDP:
    """A grid maze built here, independently of exactrl.envs: walls w.p. 0.2, G bottom-right
    (absorbing, last state, reward 10 on entry), actions up/right/down/left, slip to the sides.
    Walled-in pockets are kept: their states never reach G (value 0) and sweep last."""
    rng = np.random.default_rng(seed)
    wall = rng.random((size, size)) < 0.2
    wall[0, :] = wall[:, -1] = False  # an open top row and right column connect S to G
    cells = [(i, j) for i in range(size) for j in range(size) if not wall[i, j]]
    goal = (size - 1, size - 1)
    cells.remove(goal)
    cells.append(goal)
    index = {c: k for k, c in enumerate(cells)}
    S, A = len(cells), 4
    moves = [(-1, 0), (0, 1), (1, 0), (0, -1)]
    P = np.zeros((S, A, S))
    for (i, j), s in index.items():
        if (i, j) == goal:
            P[s, :, s] = 1.0
            continue
        for a in range(A):
            for d, p in ((a, 1 - slip), ((a + 1) % 4, slip / 2), ((a + 3) % 4, slip / 2)):
                t = (i + moves[d][0], j + moves[d][1])
                P[s, a, index.get(t, s)] += p
    r = 10.0 * P[:, :, S - 1]
    r[S - 1] = 0.0
    return TabularMDP(P=P, r=r, gamma=gamma, name=f"small_maze({size})")


def check(mdp: TabularMDP, sol, tol: float = TOL) -> None:
    V_star = oracle_values(mdp)
    recomputed = certify(mdp, sol.V)
    assert sol.certificate["error_bound"] == pytest.approx(recomputed["error_bound"], abs=1e-15)
    assert sol.certificate["error_bound"] <= tol
    # The certificate is truthful: the measured error lies within the certified bound.
    assert np.max(np.abs(sol.V - V_star)) <= sol.certificate["error_bound"] + ROUNDING
    np.testing.assert_allclose(sol.V, V_star, rtol=0, atol=AGREEMENT)
    np.testing.assert_allclose(sol.Q, mdp.backup(sol.V), rtol=0, atol=1e-12)
    assert sol.objective == pytest.approx(float(mdp.nu0 @ sol.V), abs=1e-12)
    assert sol.status == "optimal" and sol.algorithm == "mpi"
    assert sol.solver == "numba-gauss-seidel"
    # The returned policy is greedy for the returned Q (one-hot rows).
    np.testing.assert_array_equal(sol.policy.sum(axis=1), 1.0)
    chosen = sol.Q[np.arange(mdp.num_states), sol.policy.argmax(axis=1)]
    np.testing.assert_allclose(chosen, sol.Q.max(axis=1), rtol=0, atol=0)


@settings(max_examples=40, deadline=None)
@given(mdps())
def test_agrees_with_policy_iteration_on_random_mdps(mdp):
    """Property: V agrees with exact policy iteration to 1e-7 and its certificate is truthful."""
    check(mdp, gauss_seidel_mpi(mdp, tol=TOL))


@settings(max_examples=25, deadline=None)
@given(mdps(min_states=2))
def test_both_sweep_kinds_agree_with_policy_iteration(mdp):
    """Property: forced Gauss-Seidel and forced Jacobi sweeps both certify (oracle: exact PI)."""
    for method in ("gauss-seidel", "jacobi"):
        check(mdp, _solve(mdp, TOL, 100_000, None, method))


@pytest.mark.parametrize("gamma", [0.9, 0.99])
def test_maze(gamma):
    """A 25x25 slippery maze against exact policy iteration, with either kind of sweep."""
    mdp = small_maze(25, slip=0.2, seed=3, gamma=gamma)
    sol = gauss_seidel_mpi(mdp, tol=TOL)
    check(mdp, sol)
    assert sol.V[-1] == pytest.approx(0.0, abs=TOL)  # the goal is absorbing with zero reward
    assert sol.extras["depth"] > 40  # the goal is connected: BFS reaches the far corner
    for method in ("gauss-seidel", "jacobi"):
        check(mdp, _solve(mdp, TOL, 100_000, None, method))


def test_maze_from_environment_registry():
    """The real gridmaze environment, where it exists."""
    envs = pytest.importorskip("exactrl.envs")
    if not hasattr(envs, "make"):
        pytest.skip("exactrl.envs.make does not exist yet")
    mdp = envs.make("gridmaze:size=20,slip=0.2,seed=0").replace(gamma=0.99)
    check(mdp, gauss_seidel_mpi(mdp, tol=TOL))


def test_known_answer_two_state(two_state_mdp):
    """Puterman Example 6.2.1: V* = (-8.5714..., -20) with action 0 in state 0."""
    sol = gauss_seidel_mpi(two_state_mdp, tol=1e-10)
    np.testing.assert_allclose(sol.V, [-4.5 / 0.525, -20.0], rtol=0, atol=1e-10)
    assert sol.policy.argmax(axis=1)[0] == 0


def test_one_state(one_state_mdp):
    """V* = r / (1 - γ) = 20."""
    sol = gauss_seidel_mpi(one_state_mdp, tol=1e-12)
    assert sol.V[0] == pytest.approx(20.0, abs=1e-12)


def test_sweep_order_walks_back_from_the_goal():
    """A chain 0 -> 1 -> ... -> 4 with 4 absorbing: the order is 4, 3, 2, 1, 0, then state 5,
    which stays or jumps to 0 (not absorbing: one of its actions leaves), five steps from 4."""
    S = 6
    P = np.zeros((S, 2, S))
    for s in range(4):
        P[s, :, s + 1] = 1.0
    P[4, :, 4] = 1.0
    P[5, 0, 5] = 1.0
    P[5, 1, 0] = 1.0
    r = np.full((S, 2), -1.0)
    r[4] = 0.0
    order = sweep_order(TabularMDP(P=P, r=r, gamma=0.9))
    np.testing.assert_array_equal(order, [4, 3, 2, 1, 0, 5])


def test_progress_is_called_every_iteration():
    mdp = small_maze(10, slip=0.2, seed=0, gamma=0.95)
    calls = []
    sol = gauss_seidel_mpi(mdp, progress=lambda i, res: calls.append((i, res)))
    assert [i for i, _ in calls] == list(range(1, sol.iterations + 1))
    assert all(np.isfinite(res) and res >= 0 for _, res in calls)


def test_gamma_one_rejected():
    mdp = TabularMDP(P=np.ones((1, 1, 1)), r=[[1.0]], gamma=1.0)
    with pytest.raises(UnsupportedDiscountError, match=r"mpi needs gamma < 1.*lp"):
        gauss_seidel_mpi(mdp)


@pytest.mark.parametrize("tol", [0.0, -1e-8, float("nan"), float("inf"), "1e-8", True, None])
def test_bad_tol_rejected(one_state_mdp, tol):
    with pytest.raises(InvalidInputError, match="tol must be"):
        gauss_seidel_mpi(one_state_mdp, tol=tol)


@pytest.mark.parametrize("max_iter", [0, -3, 2.5, True])
def test_bad_max_iter_rejected(one_state_mdp, max_iter):
    with pytest.raises(InvalidInputError, match="max_iter must be a positive integer"):
        gauss_seidel_mpi(one_state_mdp, max_iter=max_iter)


def test_bad_progress_rejected(one_state_mdp):
    with pytest.raises(InvalidInputError, match="progress must be a callable"):
        gauss_seidel_mpi(one_state_mdp, progress=3)


def test_iteration_limit_raises_instead_of_returning_uncertified_values():
    mdp = small_maze(15, slip=0.2, seed=1, gamma=0.99)
    with pytest.raises(SolverError, match="max_iter = 2"):
        gauss_seidel_mpi(mdp, tol=1e-10, max_iter=2)


# --- the dispatch between Gauss-Seidel and Jacobi sweeps ---------------------------------------


def random_sparse(S: int, A: int, k: int, gamma: float, seed: int) -> TabularMDP:
    """k uniformly drawn successors per row, exponential weights, normal rewards."""
    rng = np.random.default_rng(seed)
    rows = np.repeat(np.arange(S * A), k)
    P = sp.csr_matrix((rng.exponential(size=S * A * k), (rows, rng.integers(S, size=S * A * k))))
    P = sp.csr_matrix(P, shape=(S * A, S))
    P = sp.diags(1.0 / np.asarray(P.sum(axis=1)).ravel()) @ P
    return TabularMDP(P=P.tocsr(), r=rng.normal(size=(S, A)), gamma=gamma)


def test_probe_settles_random_mdps_without_the_full_bfs(monkeypatch):
    import exactrl._gauss_seidel as gs

    mdp = random_sparse(S=2000, A=5, k=5, gamma=0.99, seed=3)
    depth = gs._order_and_depth(mdp)[1]
    assert gs._shallow_depth(mdp, gs._is_source(mdp)) == depth  # the probe's depth is exact
    monkeypatch.setattr(gs, "_order_and_depth", lambda *a: pytest.fail("full BFS not needed"))
    sol = gauss_seidel_mpi(mdp, tol=TOL)
    assert sol.extras["sweep"] == "jacobi" and sol.extras["depth"] == depth
    check(mdp, sol)


def test_probe_gives_up_on_mazes_and_the_full_bfs_picks_gauss_seidel():
    import exactrl._gauss_seidel as gs

    mdp = small_maze(30, slip=0.2, seed=0, gamma=0.9)
    assert gs._shallow_depth(mdp, gs._is_source(mdp)) is None
    sol = gauss_seidel_mpi(mdp, tol=TOL)
    assert sol.extras["sweep"] == "gauss-seidel" and sol.extras["depth"] > 40
    check(mdp, sol)


def test_probe_in_threads_gives_the_same_depth():
    """The probe's levels over 1, 2 or 3 ranges of states (threads): the same depth, or the same
    refusal on a maze, whatever the split."""
    import exactrl._gauss_seidel as gs

    for mdp, levels in (
        (random_sparse(S=3000, A=3, k=2, gamma=0.99, seed=5), 12),
        (random_sparse(S=3000, A=2, k=1, gamma=0.99, seed=6), 12),  # sparse: some unreached
        (small_maze(30, slip=0.2, seed=0, gamma=0.99), 12),
        (small_maze(30, slip=0.2, seed=0, gamma=0.99), 200),
    ):
        P = mdp.P
        state_ptr = np.ascontiguousarray(P.indptr[:: mdp.num_actions])
        args = (state_ptr, P.indices, P.data, gs._is_source(mdp), levels)
        depths = {gs._probe_depth(*args, n) for n in (1, 2, 3)}
        assert len(depths) == 1
        depth = depths.pop()
        assert depth == -1 or depth == gs._order_and_depth(mdp)[1]


@pytest.mark.parametrize("gamma", [0.5, 0.9])
def test_probe_depth_matches_the_bfs_or_defers(gamma):
    import exactrl._gauss_seidel as gs

    for mdp in (
        random_sparse(S=500, A=2, k=2, gamma=gamma, seed=1),
        small_maze(8, slip=0.2, seed=1, gamma=gamma),
    ):
        depth = gs._order_and_depth(mdp)[1]
        probe = gs._shallow_depth(mdp, gs._is_source(mdp))
        assert probe is None or (probe == depth and depth * (1.0 - gamma) < 1.0)
        sol = gauss_seidel_mpi(mdp, tol=TOL)
        assert sol.extras["sweep"] == ("gauss-seidel" if depth * (1.0 - gamma) >= 1.0 else "jacobi")
        check(mdp, sol)


def test_jacobi_eliminates_only_suboptimal_actions_and_still_certifies(monkeypatch):
    """Action elimination deactivates pairs, never an optimal one, and the answer is exact."""
    import exactrl._gauss_seidel as gs

    mdp = random_sparse(S=3000, A=4, k=3, gamma=0.99, seed=4)
    seen = []
    real = gs._bellman_range
    monkeypatch.setattr(gs, "_bellman_range", lambda *a: seen.append(a[10]) or real(*a))
    sol = gs._solve(mdp, TOL, 100_000, None, "jacobi", eliminate=True)  # on below its size
    check(mdp, sol)
    assert sol.extras["certifications"] == 1  # a wrong elimination fails it and restores all
    active = seen[-1].reshape(mdp.num_states, mdp.num_actions)  # after the last step's test
    Q = mdp.backup(oracle_values(mdp))
    optimal = Q >= Q.max(axis=1, keepdims=True) - 1e-9
    assert active.sum() < 0.5 * active.size  # most suboptimal pairs were dropped
    assert active[optimal].all()  # no optimal pair was


def test_jacobi_elimination_with_tied_and_nearly_tied_actions():
    """Duplicated actions (exact ties) and copies shifted by 1e-10 in reward: elimination must
    keep a best action in every state; the certified answer is checked against the oracle."""
    base = random_sparse(S=2000, A=3, k=4, gamma=0.999, seed=7)
    S, A = base.num_states, base.num_actions
    # Actions a, a + A (tie), a + 2A (nearly tied): row s*3A + b of P is base row s*A + b % A.
    rows = (np.arange(S)[:, None] * A + np.arange(3 * A)[None, :] % A).ravel()
    r = np.concatenate([base.r, base.r, base.r - 1e-10], axis=1)
    mdp = TabularMDP(P=base.P[rows], r=r, gamma=base.gamma)
    sol = _solve(mdp, TOL, 100_000, None, "jacobi", eliminate=True)
    check(mdp, sol)
    assert sol.extras["certifications"] == 1  # no optimal action was lost on the way


def test_elimination_runs_from_its_size_on_and_the_answers_agree(monkeypatch):
    """Below ELIMINATION_MIN_STATES states every Bellman step after the first is the lean
    all-pairs one and nothing is eliminated; from it on (here by lowering the bound) pairs are
    dropped. Both answers are certified and agree with the oracle."""
    import exactrl._gauss_seidel as gs

    mdp = random_sparse(S=1500, A=4, k=3, gamma=0.99, seed=8)
    steps = []
    real = gs._bellman_range
    monkeypatch.setattr(gs, "_bellman_range", lambda *a: steps.append(1) or real(*a))
    assert mdp.num_states < gs.ELIMINATION_MIN_STATES
    plain = gauss_seidel_mpi(mdp, tol=TOL)
    assert plain.extras["sweep"] == "jacobi" and plain.extras["eliminated"] == 0
    assert len(steps) == 1  # the first step only (constant V); the others were lean
    monkeypatch.setattr(gs, "ELIMINATION_MIN_STATES", mdp.num_states)
    pruned = gauss_seidel_mpi(mdp, tol=TOL)
    assert pruned.extras["eliminated"] > 0 and len(steps) > 2
    for sol in (plain, pruned):
        check(mdp, sol)
    bound = plain.certificate["error_bound"] + pruned.certificate["error_bound"]
    assert np.max(np.abs(plain.V - pruned.V)) <= bound + ROUNDING


def test_slotted_rows_are_copied_only_where_the_greedy_action_changed():
    """After a Bellman sweep each state's slot holds the row of its greedy action; a second
    sweep with the same actions copies nothing (a marker written into the slots survives)."""
    import exactrl._gauss_seidel as gs

    mdp = random_sparse(S=200, A=3, k=4, gamma=0.9, seed=2)
    S, A = mdp.num_states, mdp.num_actions
    P = mdp.P
    rows = gs._slotted_rows(P.indptr, P.indices, S, A)
    start, count, idx, dat, rew = rows
    V = np.zeros(S)
    policy = np.full(S, -1, dtype=np.int64)
    gs._bellman_sweep(P.indptr, P.indices, P.data, mdp.r.ravel(), A, V, policy, rows, 0, S)
    for k in range(S):
        row = P[k * A + policy[k]]
        seg = slice(start[k], start[k] + count[k])
        assert idx[seg].tolist() == row.indices.tolist() and dat[seg].tolist() == row.data.tolist()
        assert rew[k] == mdp.r[k, policy[k]]
    before = policy.copy()
    dat[start[:-1]] = -1.0  # a marker in every slot
    V_same = V.copy()
    gs._bellman_sweep(P.indptr, P.indices, P.data, mdp.r.ravel(), A, V, policy, rows, 0, S)
    kept = policy == before
    assert kept.any() and (dat[start[:-1]][kept] == -1.0).all()
    assert not np.array_equal(V, V_same)  # the sweep did run


def test_lean_all_pairs_step_equals_the_general_step_bit_for_bit():
    """With every pair active and nothing to test, the lean kernel gives the general kernel's
    values, greedy actions, slotted rows and returned range exactly (the same arithmetic)."""
    import exactrl._gauss_seidel as gs

    mdp = random_sparse(S=300, A=4, k=5, gamma=0.95, seed=3)
    S, A, P, r = mdp.num_states, mdp.num_actions, mdp.P, mdp.r.ravel()
    V = np.random.default_rng(0).normal(size=S)
    outputs = []
    for lean in (True, False):
        rows = gs._slotted_rows(P.indptr, P.indices, S, A)
        out, policy = np.empty(S), np.full(S, -1, dtype=np.int64)
        common = (P.indptr, P.indices, P.data, r, A, mdp.gamma, V)
        if lean:
            ret = gs._bellman_all_range(*common, out, policy, rows, True, 0, S)
        else:
            active, q, best = np.ones(S * A, dtype=np.bool_), np.empty(S * A), np.empty(S)
            ret = gs._bellman_range(
                *common, np.nan, out, policy, active, q, best, np.inf, False, rows, 0, S
            )
        outputs.append((ret, out, policy, rows))
    (ret1, out1, pol1, rows1), (ret2, out2, pol2, rows2) = outputs
    assert ret1 == ret2 and ret1[2] == S  # every state's action was new
    assert np.array_equal(out1, out2) and np.array_equal(pol1, pol2)
    (start, count1, idx1, dat1, rew1), (_, count2, idx2, dat2, rew2) = rows1, rows2
    assert np.array_equal(count1, count2) and np.array_equal(rew1, rew2)
    filled = np.concatenate([np.arange(start[k], start[k] + count1[k]) for k in range(S)])
    assert np.array_equal(idx1[filled], idx2[filled]) and np.array_equal(dat1[filled], dat2[filled])
    # scipy's backup sums each row left to right, the kernels in their own order (_REORDER):
    # equal up to the rounding of two sums of n terms, n + 2 ulps of the sum of |terms| each.
    Q = mdp.backup(V)
    n = np.diff(P.indptr).max() + 2
    scale = (np.abs(r) + mdp.gamma * (abs(P) @ np.abs(V))).reshape(S, A).max(axis=1)
    rounding = 2 * n * np.finfo(float).eps * scale
    assert np.all(np.abs(out1 - Q.max(axis=1)) <= rounding)
    assert np.all(Q[np.arange(S), pol1] >= Q.max(axis=1) - rounding)  # a greedy action of Q


def test_a_state_left_with_its_greedy_action_reads_the_slot_row():
    """Where elimination left one pair, the greedy action's, the step reads its slotted row:
    the same value as the full backup up to rounding, and that action stays greedy."""
    import exactrl._gauss_seidel as gs

    mdp = random_sparse(S=300, A=4, k=5, gamma=0.95, seed=5)
    S, A, P, r, gamma = mdp.num_states, mdp.num_actions, mdp.P, mdp.r.ravel(), mdp.gamma
    V = np.random.default_rng(1).normal(size=S)
    rows = gs._slotted_rows(P.indptr, P.indices, S, A)
    out, policy = np.empty(S), np.full(S, -1, dtype=np.int64)
    gs._bellman_all_range(
        P.indptr, P.indices, P.data, r, A, gamma, V, out, policy, rows, True, 0, S
    )
    # Keep only the greedy pair active in even states; the slots then hold its row.
    active = np.ones((S, A), dtype=np.bool_)
    even = np.arange(0, S, 2)
    active[even] = False
    active[even, policy[even]] = True
    active = active.ravel()
    dat = rows[3]
    dat *= 1.0 + 1e-9  # a mark: only values read through the slots see it
    W = V + 0.5
    q, best = np.empty(S * A), np.empty(S)
    ret = gs._bellman_range(P.indptr, P.indices, P.data, r, A, gamma, W, np.nan, out,
                            policy, active, q, best, np.inf, True, rows, 0, S)  # fmt: skip
    Q = mdp.backup(W)
    assert ret[2] == 0  # no action changed: the even states have one, the odd ones keep theirs
    exact = Q[np.arange(S), policy]
    marked = np.abs(out - exact) > 1e-12 * np.abs(exact).max()
    assert marked[even].all() and not marked[1::2].any()  # the slot was read exactly there
    assert np.allclose(out, exact, rtol=0.0, atol=1e-8 * np.abs(exact).max())
    assert np.array_equal(q.reshape(S, A)[even, policy[even]], out[even])
    assert np.array_equal(best, out)


def test_verification_shift_is_the_midpoint_of_the_jacobi_residual():
    """_verify's shift (from the compiled step) is (min + max)(TV - V)/(2(1-γ)) of the
    vectorized backup, and its certificate is certify() of the shifted V."""
    import exactrl._gauss_seidel as gs

    mdp = small_maze(15, slip=0.2, seed=4, gamma=0.95)
    V = np.random.default_rng(2).normal(size=mdp.num_states)
    delta = mdp.backup(V).max(axis=1) - V
    expected = (delta.min() + delta.max()) / (2.0 * (1.0 - mdp.gamma))
    candidate, bound, shift, Q = gs._verify(mdp, V)
    assert shift == pytest.approx(expected, rel=1e-12, abs=1e-12)
    assert np.array_equal(candidate, V + shift)
    assert bound == certify(mdp, candidate) and np.array_equal(Q, mdp.backup(candidate))


def test_absorbing_states_are_those_every_action_keeps():
    """A state is absorbing only if every action stays in it with probability one."""
    import exactrl._gauss_seidel as gs

    P = np.zeros((3, 2, 3))
    P[0, :, 0] = 1.0  # both actions stay: absorbing
    P[1, 0, 1] = 1.0  # the first stays, the second leaves
    P[1, 1, 2] = 1.0
    P[2, 0, 0] = 1.0  # the first leaves, the second stays
    P[2, 1, 2] = 1.0
    mdp = TabularMDP(P=P, r=np.zeros((3, 2)), gamma=0.9)
    got = gs._absorbing(mdp.P.indptr, mdp.P.indices, mdp.P.data, mdp.num_actions)
    assert got.tolist() == [True, False, False]


def test_threads_give_the_same_answer_bit_for_bit(monkeypatch):
    """The Jacobi kernels split the states into ranges, one per thread: V, Q and the counts
    are identical for 1, 2 and 3 threads (each state's arithmetic does not depend on the split)."""
    import exactrl._gauss_seidel as gs

    mdp = random_sparse(S=gs.PARALLEL_MIN_STATES + 1, A=3, k=3, gamma=0.99, seed=11)
    monkeypatch.setattr(gs, "ELIMINATION_MIN_STATES", mdp.num_states)  # its steps in threads too
    solutions = []
    for n in ("1", "2", "3"):
        monkeypatch.setenv("EXACTRL_NUM_THREADS", n)
        solutions.append(gauss_seidel_mpi(mdp, tol=TOL))
        assert solutions[-1].extras["threads"] == int(n)
    first = solutions[0]
    # The second route (a sparse LU of the oracle fills in on this graph): forced Gauss-Seidel.
    reference = _solve(mdp, 1e-10, 100_000, None, "gauss-seidel")
    assert np.max(np.abs(first.V - reference.V)) <= first.certificate["error_bound"] + 1e-10
    assert first.certificate["error_bound"] <= TOL
    assert first.extras["sweep"] == "jacobi" and first.extras["eliminated"] > 0
    for other in solutions[1:]:
        assert np.array_equal(other.V, first.V) and np.array_equal(other.Q, first.Q)
        assert other.extras["sweeps"] == first.extras["sweeps"]


def test_ghost_columns_point_across_blocks_only_and_back_to_their_state():
    """After _ghost_columns every entry of a block's rows reads a state of that block or a
    ghost, and each ghost stands for the column the entry had before."""
    import exactrl._gauss_seidel as gs

    mdp = small_maze(20, slip=0.2, seed=1, gamma=0.99)
    S, A, P = mdp.num_states, mdp.num_actions, mdp.P
    order, _ = gs._order_and_depth(mdp)
    ip, ix, *_ = gs._relabel(P.indptr, P.indices, P.data, mdp.r.ravel(), order, 0.99, A, True)
    before = ix.copy()
    bounds = np.array([0, S // 3, 2 * S // 3, S])
    source = gs._ghost_columns(ip, ix, A, bounds)
    row_state = np.repeat(np.arange(S), np.diff(ip).reshape(S, A).sum(axis=1))
    block = np.searchsorted(bounds, np.arange(S), side="right") - 1
    ghost = ix >= S
    assert ghost.any() and source.size == np.unique(before[ghost]).size
    assert np.array_equal(source[ix[ghost] - S], before[ghost])  # a ghost stands for its column
    assert (block[before[ghost]] != block[row_state[ghost]]).all()  # only across blocks
    assert np.array_equal(ix[~ghost], before[~ghost])
    assert (block[ix[~ghost]] == block[row_state[~ghost]]).all()


@pytest.mark.parametrize("n", ["2", "3"])
def test_gauss_seidel_in_blocks_is_certified_and_deterministic(monkeypatch, n):
    """Gauss-Seidel sweeps in 2 or 3 blocks (threads) reach the certificate, agree with the
    one-block answer within it, and give the same answer bit for bit when run again."""
    import exactrl._gauss_seidel as gs

    mdp = small_maze(40, slip=0.2, seed=2, gamma=0.99)
    solve = lambda: gs._solve(mdp, TOL, 100_000, None, "gauss-seidel")  # noqa: E731
    serial = solve()
    assert serial.extras["sweep"] == "gauss-seidel" and serial.extras["threads"] == 1
    monkeypatch.setattr(gs, "GAUSS_SEIDEL_PARALLEL_MIN_STATES", 1)
    monkeypatch.setenv("EXACTRL_NUM_THREADS", n)
    first, again = solve(), solve()
    assert first.extras["threads"] == int(n)
    check(mdp, first)
    bound = first.certificate["error_bound"] + serial.certificate["error_bound"]
    assert np.max(np.abs(first.V - serial.V)) <= bound
    assert not np.array_equal(first.V, serial.V)  # the blocks did run: other iterates
    assert np.array_equal(first.V, again.V) and first.extras["sweeps"] == again.extras["sweeps"]


@pytest.mark.parametrize("value", ["0", "two", "-1", "1.5"])
def test_a_bad_thread_count_is_one_clear_error(monkeypatch, value):
    import exactrl._gauss_seidel as gs

    monkeypatch.setenv("EXACTRL_NUM_THREADS", value)
    with pytest.raises(InvalidInputError, match="EXACTRL_NUM_THREADS must be a positive integer"):
        gs.threads()
    monkeypatch.delenv("EXACTRL_NUM_THREADS")
    assert gs.threads() >= 1


def test_threads_work_in_a_forked_child_of_a_process_that_used_them(monkeypatch):
    """A child forked after the pool started gets its own threads (the parent's do not exist
    there); it solves and exits instead of waiting on them forever."""
    import multiprocessing

    import exactrl._gauss_seidel as gs

    monkeypatch.setenv("EXACTRL_NUM_THREADS", "2")
    mdp = random_sparse(S=gs.PARALLEL_MIN_STATES + 1, A=2, k=3, gamma=0.9, seed=5)
    V = gauss_seidel_mpi(mdp, tol=TOL).V  # starts the pool in this process
    context = multiprocessing.get_context("fork")
    with context.Pool(1) as pool:
        child = pool.apply_async(_solve_values, (mdp,)).get(timeout=120)
    assert np.array_equal(child, V)


def _solve_values(mdp: TabularMDP) -> np.ndarray:
    return gauss_seidel_mpi(mdp, tol=TOL).V
