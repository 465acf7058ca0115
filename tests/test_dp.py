"""Known-answer, guarantee and error-path tests of exactrl.dp (value, policy and modified PI)."""

from __future__ import annotations

import numpy as np
import pytest
import scipy.sparse as sp
import scipy.sparse.linalg as spla

from exactrl import InvalidInputError, SolverError, TabularMDP, UnsupportedDiscountError, dp

#: Closed-form answers are exact; the solvers certify 1e-10, the rest is float64 roundoff.
CLOSED_FORM_ATOL = 1e-9
#: Two independently computed values of the same quantity (a direct and a Krylov solve).
ROUTE_ATOL = 1e-9
#: Average reward vs (1-γ) V at γ = 1 - 1e-6: the Abelian limit converges like O(1-γ).
ABEL_ATOL = 1e-4

PUTERMAN_V = np.array([(5.0 - 9.5) / (1.0 - 0.475), -20.0])


def random_sparse_mdp(S: int, A: int, k: int, gamma: float, seed: int) -> TabularMDP:
    """A random MDP whose rows have about k next states (an expander-like, well mixing chain)."""
    rng = np.random.default_rng(seed)
    rows = np.repeat(np.arange(S * A), k)
    cols = rng.integers(S, size=S * A * k)
    P = sp.csr_matrix((rng.exponential(size=S * A * k), (rows, cols)), shape=(S * A, S))
    P.sum_duplicates()
    P = sp.diags(1.0 / np.asarray(P.sum(axis=1)).ravel()) @ P
    return TabularMDP(P=P, r=rng.normal(size=(S, A)), gamma=gamma, name=f"sparse({seed})")


def corridor_mdp(n: int, gamma: float) -> TabularMDP:
    """A corridor: action 0 steps right (reward 1 on reaching the end, absorbing), 1 stays."""
    P = np.zeros((n, 2, n))
    r = np.zeros((n, 2))
    for s in range(n - 1):
        P[s, 0, s + 1] = 1.0
        P[s, 1, s] = 1.0
    P[n - 1, :, n - 1] = 1.0
    r[n - 2, 0] = 1.0
    return TabularMDP(P=P, r=r, gamma=gamma, nu0=np.eye(n)[0])


def optimal_values_dense(mdp: TabularMDP, policy: np.ndarray) -> np.ndarray:
    """V^π by a dense np.linalg.solve: the independent route for V*."""
    P_pi = np.einsum("sa,sat->st", policy, mdp.dense_P())
    r_pi = np.einsum("sa,sa->s", policy, mdp.r)
    return np.linalg.solve(np.eye(mdp.num_states) - mdp.gamma * P_pi, r_pi)


def twin_mdp(seed: int, S: int = 15, gamma: float = 0.95) -> TabularMDP:
    """Every state has a twin; action 0 moves among originals, action 1 among twins, same rewards.

    So V(s) = V(twin s) and Q(s, 0) = Q(s, 1) exactly, but float64 evaluations of different
    policies break these ties in different directions.
    """
    rng = np.random.default_rng(seed)
    P0 = rng.exponential(size=(S, S))
    P0 /= P0.sum(axis=1, keepdims=True)
    r0 = np.round(rng.normal(size=S), 1)
    P = np.zeros((2 * S, 2, 2 * S))
    r = np.zeros((2 * S, 2))
    for base in (0, S):
        P[base : base + S, 0, :S] = P0
        P[base : base + S, 1, S:] = P0
        r[base : base + S, :] = r0[:, None]
    return TabularMDP(P=P, r=r, gamma=gamma)


def naive_policy_iteration(mdp: TabularMDP, max_iter: int) -> int:
    """Foil: PI that switches on any numerical improvement. Returns the steps it took."""
    S, A = mdp.num_states, mdp.num_actions
    actions = np.zeros(S, dtype=int)
    for k in range(max_iter):
        P_pi = mdp.P[np.arange(S) * A + actions]
        V = spla.spsolve(sp.csc_matrix(sp.identity(S) - mdp.gamma * P_pi), mdp.r[range(S), actions])
        Q = mdp.backup(V)
        best = Q.argmax(axis=1)
        switch = Q[np.arange(S), best] > Q[np.arange(S), actions]
        if not switch.any():
            return k
        actions = np.where(switch, best, actions)
    return max_iter


SOLVERS = {
    "vi": lambda mdp, **kw: dp.value_iteration(mdp, **kw),
    "pi": lambda mdp, **kw: dp.policy_iteration(mdp, **kw),
    "mpi": lambda mdp, **kw: dp.modified_policy_iteration(mdp, backend="numpy", **kw),
}


# --- known answers -----------------------------------------------------------------------------


@pytest.mark.parametrize("name", SOLVERS)
def test_one_state_closed_form(name, one_state_mdp):
    solution = SOLVERS[name](one_state_mdp, tol=1e-10)
    assert solution.algorithm == name
    assert solution.V == pytest.approx([20.0], abs=CLOSED_FORM_ATOL)
    assert solution.objective == pytest.approx(20.0, abs=CLOSED_FORM_ATOL)
    assert solution.status == "optimal" and solution.solver == "numpy"
    assert solution.certificate["error_bound"] <= 1e-10


@pytest.mark.parametrize("name", SOLVERS)
def test_puterman_two_state_closed_form(name, two_state_mdp):
    solution = SOLVERS[name](two_state_mdp, tol=1e-10)
    np.testing.assert_allclose(solution.V, PUTERMAN_V, atol=CLOSED_FORM_ATOL)
    np.testing.assert_array_equal(solution.policy[0], [1.0, 0.0])  # action 0 is optimal in 0
    np.testing.assert_allclose(solution.Q, two_state_mdp.backup(solution.V), atol=0)
    assert solution.objective == pytest.approx(PUTERMAN_V[0], abs=CLOSED_FORM_ATOL)
    for key in ("bellman_residual", "error_bound", "tol"):
        assert key in solution.certificate
    assert solution.certificate["error_bound"] <= 1e-10


def test_policy_iteration_certificate_entries(two_state_mdp):
    solution = dp.policy_iteration(two_state_mdp)
    assert solution.certificate["evaluation_residual"] < 1e-12
    assert solution.certificate["improvement_threshold"] > 0.0
    assert solution.iterations == 2  # greedy(r) picks action 1 in state 0, one switch


def test_policy_evaluation_closed_form(two_state_mdp):
    V = dp.policy_evaluation(two_state_mdp, np.array([[0.0, 1.0], [1.0, 0.0]]))
    np.testing.assert_allclose(V, [10.0 + 0.95 * -20.0, -20.0], atol=CLOSED_FORM_ATOL)
    assert dp.policy_value(two_state_mdp, np.array([[0.0, 1.0], [1.0, 0.0]])) == pytest.approx(
        -9.0, abs=CLOSED_FORM_ATOL
    )


def test_occupancy_closed_form(one_state_mdp, two_state_mdp):
    np.testing.assert_allclose(dp.occupancy_measure(one_state_mdp, np.ones((1, 1))), [[1.0]])
    # Always action 0: from state 0, d(0) = (1-γ) / (1 - 0.5γ).
    p = dp.occupancy_measure(two_state_mdp, np.eye(2)[[0, 0]])
    d0 = 0.05 / (1.0 - 0.475)
    np.testing.assert_allclose(p, [[d0, 0.0], [1.0 - d0, 0.0]], atol=CLOSED_FORM_ATOL)


# --- ties: policy iteration must not cycle --------------------------------------------------------


@pytest.mark.parametrize("seed", [2, 10])
def test_policy_iteration_stops_on_tied_actions(seed):
    mdp = twin_mdp(seed)
    solution = dp.policy_iteration(mdp, max_iter=5)  # cycling would raise SolverError
    assert solution.iterations <= 2
    assert solution.certificate["error_bound"] <= 1e-8


def test_tied_actions_make_naive_policy_iteration_wander():
    """The foil: on these MDPs a switch on any improvement keeps flipping tied actions."""
    steps = [naive_policy_iteration(twin_mdp(seed), max_iter=30) for seed in (2, 10, 1, 15)]
    assert max(steps) >= 10


# --- the guarantee of value iteration ------------------------------------------------------------


@pytest.mark.parametrize("tol", [1e-4, 1e-8])
@pytest.mark.parametrize("seed", [0, 1, 2])
def test_value_iteration_guarantee_on_sparse_mdps(tol, seed):
    mdp = random_sparse_mdp(S=600, A=4, k=5, gamma=0.99, seed=seed)
    V_star = optimal_values_dense(mdp, dp.policy_iteration(mdp, tol=1e-10).policy)
    solution = dp.value_iteration(mdp, tol=tol)
    assert np.max(np.abs(solution.V - V_star)) <= tol
    assert solution.certificate["error_bound"] <= tol


def test_span_stop_alone_is_far_from_v_star():
    """The foil (pymdptoolbox's rule): stop plain VI when span(TV - V) < tol (1-γ)/γ."""
    mdp = random_sparse_mdp(S=600, A=4, k=5, gamma=0.99, seed=0)
    V_star = optimal_values_dense(mdp, dp.policy_iteration(mdp).policy)
    V = np.zeros(mdp.num_states)
    while True:
        TV = mdp.backup(V).max(axis=1)
        delta = TV - V
        V = TV
        if delta.max() - delta.min() < 1e-4 * (1 - mdp.gamma) / mdp.gamma:
            break
    assert np.max(np.abs(V - V_star)) > 1.0  # off by a constant, although the span is tiny
    assert np.max(np.abs(dp.value_iteration(mdp, tol=1e-4).V - V_star)) <= 1e-4


def test_progress_is_called_every_sweep(two_state_mdp):
    calls = []
    solution = dp.value_iteration(two_state_mdp, progress=lambda k, res: calls.append((k, res)))
    assert [k for k, _ in calls] == list(range(1, solution.iterations + 1))
    assert calls[-1][1] / (1 - two_state_mdp.gamma) <= 1e-8
    pi_calls = []
    dp.policy_iteration(two_state_mdp, progress=lambda k, res: pi_calls.append(k))
    assert pi_calls == [1, 2]


def test_value_iteration_from_v0(two_state_mdp):
    solution = dp.value_iteration(two_state_mdp, V0=PUTERMAN_V)
    assert solution.iterations == 1
    np.testing.assert_allclose(solution.V, PUTERMAN_V, atol=CLOSED_FORM_ATOL)


# --- the large-MDP routes ------------------------------------------------------------------------


def test_krylov_evaluation_agrees_with_direct(monkeypatch):
    mdp = random_sparse_mdp(S=400, A=3, k=5, gamma=0.99, seed=3)
    policy = np.random.default_rng(0).dirichlet(np.ones(3), size=400)
    V_direct = dp.policy_evaluation(mdp, policy)
    p_direct = dp.occupancy_measure(mdp, policy)
    pi_direct = dp.policy_iteration(mdp)
    monkeypatch.setattr(dp, "DIRECT_SOLVE_MAX_STATES", 10)
    np.testing.assert_allclose(dp.policy_evaluation(mdp, policy), V_direct, atol=ROUTE_ATOL)
    np.testing.assert_allclose(dp.occupancy_measure(mdp, policy), p_direct, atol=ROUTE_ATOL)
    pi_krylov = dp.policy_iteration(mdp)
    np.testing.assert_array_equal(pi_krylov.policy, pi_direct.policy)
    assert pi_krylov.certificate["error_bound"] <= 1e-8


def test_direct_fallback_on_a_slowly_mixing_chain(monkeypatch):
    mdp = corridor_mdp(300, gamma=0.999)
    V_direct = dp.policy_iteration(mdp).V
    monkeypatch.setattr(dp, "DIRECT_SOLVE_MAX_STATES", 10)
    monkeypatch.setattr(dp, "KRYLOV_BUDGET", 3)  # BiCGSTAB cannot cross 300 steps in 3 iterations
    fallbacks = []
    direct = dp._direct
    monkeypatch.setattr(dp, "_direct", lambda *args: fallbacks.append(1) or direct(*args))
    solution = dp.policy_iteration(mdp)
    assert fallbacks, "the slow Krylov solve must hand over to the direct solve"
    np.testing.assert_allclose(solution.V, V_direct, atol=ROUTE_ATOL)
    np.testing.assert_allclose(solution.V[:-1], 0.999 ** np.arange(298, -1, -1), atol=ROUTE_ATOL)


# --- backends ------------------------------------------------------------------------------------


def test_mpi_auto_falls_back_to_numpy_without_the_numba_module(monkeypatch):
    mdp = random_sparse_mdp(S=3000, A=4, k=3, gamma=0.9, seed=4)
    real_find_spec = dp.importlib.util.find_spec
    monkeypatch.setattr(
        dp.importlib.util,
        "find_spec",
        lambda name, *a: None if name == "exactrl._gauss_seidel" else real_find_spec(name, *a),
    )
    assert dp.modified_policy_iteration(mdp, backend="auto").solver == "numpy"
    with pytest.raises(InvalidInputError, match=r"backend='numba' needs exactrl\._gauss_seidel"):
        dp.modified_policy_iteration(mdp, backend="numba")


def test_mpi_numba_backend_agrees_with_numpy():
    pytest.importorskip("exactrl._gauss_seidel")
    mdp = random_sparse_mdp(S=3000, A=4, k=3, gamma=0.9, seed=4)
    numpy_solution = dp.modified_policy_iteration(mdp, backend="numpy")
    numba_solution = dp.modified_policy_iteration(mdp, backend="auto")
    assert numba_solution.solver != "numpy"
    np.testing.assert_allclose(numba_solution.V, numpy_solution.V, atol=2e-8)


# --- γ = 1 ---------------------------------------------------------------------------------------


def multichain_mdp() -> TabularMDP:
    """State 0 transient (stays w.p. 0.5, else 0.3 : 0.7 to the classes {1} and {2, 3}).

    {1} absorbs with reward 1; {2, 3} is a periodic 2-cycle with rewards 0 and 4 (average 2).
    From state 0 the average reward is 0.3 * 1 + 0.7 * 2 = 1.7.
    """
    P = np.zeros((4, 1, 4))
    P[0, 0] = [0.5, 0.15, 0.35, 0.0]
    P[1, 0, 1] = 1.0
    P[2, 0, 3] = P[3, 0, 2] = 1.0
    return TabularMDP(P=P, r=[[0.0], [1.0], [0.0], [4.0]], gamma=1.0, nu0=[1.0, 0, 0, 0])


def test_average_reward_of_a_multichain_policy():
    mdp = multichain_mdp()
    policy = np.ones((4, 1))
    assert dp.policy_value(mdp, policy) == pytest.approx(1.7, abs=CLOSED_FORM_ATOL)
    np.testing.assert_allclose(
        dp.occupancy_measure(mdp, policy).ravel(), [0.0, 0.3, 0.35, 0.35], atol=CLOSED_FORM_ATOL
    )
    # Abelian limit, an independent route: (1-γ) <ν0, V^π_γ> -> g as γ -> 1.
    near = mdp.replace(gamma=1.0 - 1e-6)
    assert 1e-6 * dp.policy_value(near, policy) == pytest.approx(1.7, abs=ABEL_ATOL)


def test_average_reward_of_a_large_class_uses_krylov(monkeypatch):
    mdp = random_sparse_mdp(S=300, A=2, k=4, gamma=0.99, seed=5).replace(gamma=1.0)
    policy = np.full((300, 2), 0.5)
    g_direct = dp.policy_value(mdp, policy)
    p = dp.occupancy_measure(mdp, policy)
    d = p.sum(axis=1)
    P_pi = 0.5 * (mdp.dense_P()[:, 0] + mdp.dense_P()[:, 1])
    assert np.max(np.abs(d @ P_pi - d)) < 1e-12 and d.sum() == pytest.approx(1.0, abs=1e-12)
    monkeypatch.setattr(dp, "DIRECT_SOLVE_MAX_STATES", 10)
    assert dp.policy_value(mdp, policy) == pytest.approx(g_direct, abs=ROUTE_ATOL)


# --- errors --------------------------------------------------------------------------------------


@pytest.mark.parametrize(
    "call",
    [
        lambda m: dp.value_iteration(m),
        lambda m: dp.policy_iteration(m),
        lambda m: dp.modified_policy_iteration(m),
        lambda m: dp.policy_evaluation(m, np.ones((2, 1))),
    ],
    ids=["vi", "pi", "mpi", "policy_evaluation"],
)
def test_gamma_one_is_rejected_naming_lp(call):
    mdp = TabularMDP(P=np.eye(2)[:, None, :], r=[[1.0], [0.0]], gamma=1.0)
    with pytest.raises(UnsupportedDiscountError, match=r"needs gamma < 1.*\(lp, reps, qreps\)"):
        call(mdp)


@pytest.mark.parametrize("tol", [0.0, -1.0, float("nan"), float("inf"), "1e-8", True])
def test_bad_tol(two_state_mdp, tol):
    for solve in SOLVERS.values():
        with pytest.raises(InvalidInputError, match="tol must be a positive finite number"):
            solve(two_state_mdp, tol=tol)


def test_bad_counts_and_options(two_state_mdp):
    with pytest.raises(InvalidInputError, match="max_iter must be an integer >= 1"):
        dp.value_iteration(two_state_mdp, max_iter=0)
    with pytest.raises(InvalidInputError, match="m must be an integer >= 1; got m = 0"):
        dp.modified_policy_iteration(two_state_mdp, m=0)
    with pytest.raises(InvalidInputError, match=r"m must be an integer >= 1; got m = 2\.5"):
        dp.modified_policy_iteration(two_state_mdp, m=2.5)
    with pytest.raises(InvalidInputError, match="backend must be one of 'auto', 'numpy', 'numba'"):
        dp.modified_policy_iteration(two_state_mdp, backend="cuda")
    with pytest.raises(InvalidInputError, match="progress must be None or a callable"):
        dp.policy_iteration(two_state_mdp, progress=3)
    with pytest.raises(InvalidInputError, match=r"V0 must have shape \(S,\) = \(2,\)"):
        dp.value_iteration(two_state_mdp, V0=np.zeros(3))
    with pytest.raises(InvalidInputError, match="V0 must be finite: violated for s = 1"):
        dp.value_iteration(two_state_mdp, V0=[0.0, np.nan])


@pytest.mark.parametrize(
    ("policy", "match"),
    [
        (np.ones((2, 3)) / 3, r"policy must have shape \(S, A\) = \(2, 2\); got \(2, 3\)"),
        ([[1.5, -0.5], [1.0, 0.0]], r"nonnegative and finite: violated for \(s, a\) = \(0, 1\)"),
        ([[0.5, 0.4], [1.0, 0.0]], "rows must sum to 1 .* violated for s = 0, sum = 0.9"),
        ([[np.nan, 1.0], [1.0, 0.0]], "nonnegative and finite"),
    ],
)
def test_bad_policy(two_state_mdp, policy, match):
    for call in (dp.policy_evaluation, dp.policy_value, dp.occupancy_measure):
        with pytest.raises(InvalidInputError, match=match):
            call(two_state_mdp, policy)


def test_policy0_must_be_deterministic(two_state_mdp):
    with pytest.raises(InvalidInputError, match=r"policy0 must be deterministic .* row s = 0"):
        dp.policy_iteration(two_state_mdp, policy0=np.full((2, 2), 0.5))
    solution = dp.policy_iteration(two_state_mdp, policy0=np.eye(2)[[0, 0]])
    assert solution.iterations == 1


def test_iteration_limits_raise_solver_error(two_state_mdp):
    with pytest.raises(SolverError, match=r"vi did not reach tol = 1e-08 within max_iter = 3"):
        dp.value_iteration(two_state_mdp, max_iter=3)
    with pytest.raises(SolverError, match=r"mpi did not reach tol = 1e-08 within max_iter = 1"):
        dp.modified_policy_iteration(two_state_mdp, max_iter=1, backend="numpy")
    with pytest.raises(SolverError, match="pi did not converge within max_iter = 1"):
        dp.policy_iteration(two_state_mdp, max_iter=1)


def test_failed_residual_check_raises_solver_error(two_state_mdp, monkeypatch):
    class BrokenLU:
        def solve(self, b):
            return np.zeros_like(b)

    monkeypatch.setattr(dp.spla, "splu", lambda matrix: BrokenLU())
    with pytest.raises(SolverError, match="policy_evaluation: the linear solve did not reach"):
        dp.policy_evaluation(two_state_mdp, np.eye(2)[[0, 0]])
