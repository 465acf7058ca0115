"""Finite horizons: dp.backward_induction against QuantEcon's known answer, T steps of value
iteration, the infinite-horizon limit and closed forms; ``exactrl solve bi`` and its errors."""

from __future__ import annotations

import json
import re

import numpy as np
import pytest
from hypothesis import given
from hypothesis import strategies as st

from exactrl import InvalidInputError, TabularMDP, cli, dp
from exactrl.envs.nchain import nchain
from tests.strategies import mdps

#: Backward induction is T backups: its values agree with another order of the same sums to a few
#: ulps of the largest value.
ROUNDOFF_RTOL = 1e-12

#: value_iteration's certified ||V - V*||_inf in the convergence test.
VI_TOL = 1e-10

# ---------------------------------------------------------------------------------------------
# QuantEcon's finite-horizon example: Puterman (1994) §3.2 / §4.6.1, single-product stochastic
# inventory control, gamma = 1, T = 3, terminal value 0. Problem data and expected values from
# QuantEcon.py, quantecon/markov/tests/test_ddp.py, class TestFiniteHorizon
# (github.com/QuantEcon/QuantEcon.py, commit 13b436b8a43aa53313f6523509bd3f7a35d9dfd2), there in
# state-action-pairs form: stock s in 0..3, order a with s + a <= 3.
# ---------------------------------------------------------------------------------------------

INVENTORY_PAIRS = [(0, 0), (0, 1), (0, 2), (0, 3), (1, 0), (1, 1), (1, 2), (2, 0), (2, 1), (3, 0)]
INVENTORY_R = [0.0, -1.0, -2.0, -5.0, 5.0, 0.0, -3.0, 6.0, -1.0, 5.0]
INVENTORY_Q = [
    [1.0, 0.0, 0.0, 0.0],
    [0.75, 0.25, 0.0, 0.0],
    [0.25, 0.5, 0.25, 0.0],
    [0.0, 0.25, 0.5, 0.25],
    [0.75, 0.25, 0.0, 0.0],
    [0.25, 0.5, 0.25, 0.0],
    [0.0, 0.25, 0.5, 0.25],
    [0.25, 0.5, 0.25, 0.0],
    [0.0, 0.25, 0.5, 0.25],
    [0.0, 0.25, 0.5, 0.25],
]
INVENTORY_T = 3
INVENTORY_V_T = np.array(
    [
        [67 / 16, 129 / 16, 194 / 16, 227 / 16],
        [2, 25 / 4, 10, 21 / 2],
        [0, 5, 6, 5],
        [0, 0, 0, 0],
    ]
)
INVENTORY_ACTIONS_T = np.array([[3, 0, 0, 0], [2, 0, 0, 0], [0, 0, 0, 0]])

#: Reward of an infeasible order (s + a > 3) in the finite-reward form of the example (the masked
#: and -inf forms are tested below): every feasible total over T = 3 stages lies in
#: [3 * -5, 3 * 6] = [-15, 18], so a pair paying -1000 now (and at most 18 later) is never a
#: maximizer and the answer is that of the feasible problem exactly.
INFEASIBLE_REWARD = -1000.0


def inventory_mdp() -> TabularMDP:
    S = A = 4
    P = np.zeros((S, A, S))
    r = np.full((S, A), INFEASIBLE_REWARD)
    P[:, :, 0] = 1.0  # infeasible pairs: any valid row (they are never chosen)
    for (s, a), reward, row in zip(INVENTORY_PAIRS, INVENTORY_R, INVENTORY_Q, strict=True):
        P[s, a], r[s, a] = row, reward
    return TabularMDP(P=P, r=r, gamma=1.0, name="inventory")


def test_quantecon_inventory_example() -> None:
    """Known answer: QuantEcon's V_t (t = 0..3) and sigma_t (t = 0..2), reproduced."""
    solution = dp.backward_induction(inventory_mdp(), INVENTORY_T)
    np.testing.assert_allclose(solution.extras["V_t"], INVENTORY_V_T, rtol=ROUNDOFF_RTOL, atol=0)
    policy_t = solution.extras["policy_t"]
    np.testing.assert_array_equal(policy_t.argmax(axis=2), INVENTORY_ACTIONS_T)
    assert np.all(policy_t.max(axis=2) == 1.0)  # one-hot rows
    assert solution.algorithm == "bi" and solution.status == "optimal"
    assert solution.iterations == INVENTORY_T
    np.testing.assert_array_equal(solution.V, solution.extras["V_t"][0])
    np.testing.assert_array_equal(solution.policy, policy_t[0])
    np.testing.assert_array_equal(solution.Q, solution.extras["Q_t"][0])
    # nu0 is uniform: the objective is the mean of V_0.
    assert solution.objective == pytest.approx(np.mean(INVENTORY_V_T[0]), rel=ROUNDOFF_RTOL)
    assert solution.certificate["bellman_residual"] <= ROUNDOFF_RTOL * 16
    assert solution.certificate["policy_residual"] <= ROUNDOFF_RTOL * 16


def test_quantecon_policy_evaluated_by_its_own_recursion() -> None:
    """Second route: QuantEcon's sigma_t, evaluated without a max, gives its V_t; any other policy
    (always order nothing) is no better at any stage."""
    mdp = inventory_mdp()
    sigma = np.eye(4)[INVENTORY_ACTIONS_T]  # (T, S, A) one-hot
    V_pi = dp.finite_horizon_evaluation(mdp, sigma)
    np.testing.assert_allclose(V_pi, INVENTORY_V_T, rtol=ROUNDOFF_RTOL, atol=0)
    never_order = np.zeros((INVENTORY_T, 4, 4))
    never_order[:, :, 0] = 1.0
    V_never = dp.finite_horizon_evaluation(mdp, never_order)
    assert np.all(V_never <= INVENTORY_V_T + ROUNDOFF_RTOL * 16)
    assert V_never[0, 0] == 0.0 < INVENTORY_V_T[0, 0]


def test_quantecon_inventory_example_with_infeasible_actions() -> None:
    """The same example stated as QuantEcon does: infeasible pairs by an action mask, or by a
    -inf reward; their Q_t is -inf and the answer is QuantEcon's."""
    mask = np.zeros((4, 4), dtype=bool)
    for s, a in INVENTORY_PAIRS:
        mask[s, a] = True
    mdp = inventory_mdp()
    for infeasible in (
        TabularMDP(P=mdp.P, r=np.where(mask, mdp.r, 0.0), gamma=1.0, actions=mask),
        TabularMDP(P=mdp.P, r=np.where(mask, mdp.r, -np.inf), gamma=1.0),
    ):
        solution = dp.backward_induction(infeasible, INVENTORY_T)
        V_t = solution.extras["V_t"]
        np.testing.assert_allclose(V_t, INVENTORY_V_T, rtol=ROUNDOFF_RTOL, atol=0)
        np.testing.assert_array_equal(
            solution.extras["policy_t"].argmax(axis=2), INVENTORY_ACTIONS_T
        )
        assert np.all(solution.extras["Q_t"][:, ~mask] == -np.inf)
        assert solution.certificate["policy_residual"] <= ROUNDOFF_RTOL * 16


@pytest.mark.parametrize(
    ("env_id", "old_threshold"), [("FrozenLake-v1", 0.78), ("FrozenLake8x8-v1", 0.99)]
)
def test_frozen_lake_within_its_time_limit(env_id: str, old_threshold: float) -> None:
    """Known answer: the best success probability of FrozenLake within its time limit (T =
    max_episode_steps, gamma = 1) is about 0.74 on 4x4 (gym PR #2205, which computed it by
    backward induction); it lies above the registry's reward_threshold, lowered there to be
    attainable, and below the old one it replaced."""
    gymnasium = pytest.importorskip("gymnasium")
    from exactrl.envs import make

    spec = gymnasium.spec(env_id)
    solution = dp.backward_induction(make(f"gym:{env_id}", gamma=1.0), spec.max_episode_steps)
    assert spec.reward_threshold < solution.objective < old_threshold
    if env_id == "FrozenLake-v1":
        assert round(solution.objective, 2) == 0.74


# ---------------------------------------------------------------------------------------------
# second routes: value iteration from the terminal value, the infinite-horizon limit, closed forms
# ---------------------------------------------------------------------------------------------


def value_iteration_steps(mdp: TabularMDP, terminal: np.ndarray, T: int) -> np.ndarray:
    """[V_0, ..., V_T] by T plain value-iteration sweeps on the dense kernel, from V_T."""
    P, r, gamma = mdp.dense_P(), mdp.r, mdp.gamma
    values = [np.asarray(terminal, dtype=np.float64)]
    for _ in range(T):
        Q = r + gamma * np.einsum("sat,t->sa", P, values[-1])
        values.append(Q.max(axis=1))
    return np.array(values[::-1])


@given(
    mdp=mdps(max_gamma=1.0),
    T=st.integers(1, 12),
    terminal_scale=st.sampled_from([0.0, 1.0, 10.0]),
)
def test_property_backward_induction_is_value_iteration_from_the_terminal(
    mdp: TabularMDP, T: int, terminal_scale: float
) -> None:
    """Property: V_t = T^(T-t) V_T (oracle: a plain dense value-iteration loop), pi_t is greedy for
    Q_t = r + gamma P V_{t+1}, and the certificate is at roundoff."""
    terminal = terminal_scale * np.cos(np.arange(mdp.num_states))
    solution = dp.backward_induction(mdp, T, terminal=terminal)
    expected = value_iteration_steps(mdp, terminal, T)
    scale = 1.0 + float(np.max(np.abs(expected)))
    V_t = solution.extras["V_t"]
    assert V_t.shape == (T + 1, mdp.num_states)
    np.testing.assert_allclose(V_t, expected, rtol=0, atol=ROUNDOFF_RTOL * scale)
    Q_t, policy_t = solution.extras["Q_t"], solution.extras["policy_t"]
    assert Q_t.shape == policy_t.shape == (T, mdp.num_states, mdp.num_actions)
    chosen = np.take_along_axis(Q_t, policy_t.argmax(axis=2)[..., None], axis=2)[..., 0]
    np.testing.assert_array_equal(chosen, Q_t.max(axis=2))
    assert solution.certificate["bellman_residual"] <= ROUNDOFF_RTOL * scale
    assert solution.certificate["policy_residual"] <= ROUNDOFF_RTOL * scale
    assert solution.objective == pytest.approx(float(mdp.nu0 @ expected[0]), abs=1e-11 * scale)


@pytest.mark.parametrize("T", [1, 5, 20, 100, 400])
def test_long_horizons_approach_v_star_within_gamma_to_the_T(T: int) -> None:
    """As T grows, V_0 -> V* with ||V_0 - V*|| <= gamma^T ||V* - V_T|| (T^T is a gamma^T
    contraction), checked against dp.value_iteration's certified V* (error <= VI_TOL)."""
    mdp = nchain().replace(gamma=0.95)
    terminal = np.array([3.0, -1.0, 0.0, 50.0, 7.0])
    V_star = dp.value_iteration(mdp, tol=VI_TOL).V
    V_0 = dp.backward_induction(mdp, T, terminal=terminal).V
    bound = mdp.gamma**T * (np.max(np.abs(V_star - terminal)) + VI_TOL) + VI_TOL
    assert np.max(np.abs(V_0 - V_star)) <= bound
    if T >= 400:  # gamma^T = 1.2e-9: the stage-0 policy is the optimal stationary one
        np.testing.assert_array_equal(
            dp.backward_induction(mdp, T).policy, dp.policy_iteration(mdp).policy
        )


@pytest.mark.parametrize("gamma", [0.0, 0.5, 0.9, 1.0])
@pytest.mark.parametrize("T", [1, 2, 7])
def test_one_state_closed_form(gamma: float, T: int) -> None:
    """V_t = r (1 - gamma^(T-t)) / (1 - gamma) + gamma^(T-t) V_T (r (T - t) + V_T at gamma = 1)."""
    r, V_T = 2.0, -3.0
    mdp = TabularMDP(P=np.ones((1, 2, 1)), r=[[r, r - 1.0]], gamma=gamma)
    solution = dp.backward_induction(mdp, T, terminal=[V_T])
    k = T - np.arange(T + 1)  # stages to go
    geometric = k if gamma == 1.0 else (1.0 - gamma**k) / (1.0 - gamma)
    np.testing.assert_allclose(
        solution.extras["V_t"][:, 0], r * geometric + gamma**k * V_T, rtol=ROUNDOFF_RTOL
    )
    assert np.all(solution.extras["policy_t"][:, 0, 0] == 1.0)  # the better action, every stage


def test_ties_go_to_the_lowest_action() -> None:
    """Two identical actions: every stage picks action 0, as dp.greedy_policy does."""
    P = np.zeros((2, 2, 2))
    P[:, :, 1] = 1.0
    mdp = TabularMDP(P=P, r=[[1.0, 1.0], [0.5, 0.5]], gamma=1.0)
    policy_t = dp.backward_induction(mdp, 4).extras["policy_t"]
    assert np.all(policy_t[:, :, 0] == 1.0)


def test_results_are_read_only() -> None:
    solution = dp.backward_induction(nchain(), 3)
    for key in ("V_t", "Q_t", "policy_t"):
        with pytest.raises(ValueError, match="read-only"):
            solution.extras[key][0] = 0.0


@pytest.mark.parametrize(
    ("kwargs", "match"),
    [
        ({"horizon": 0}, r"horizon must be an integer >= 1; got horizon = 0"),
        ({"horizon": -2}, r"horizon must be an integer >= 1; got horizon = -2"),
        ({"horizon": 2.5}, r"horizon must be an integer >= 1; got horizon = 2\.5"),
        ({"horizon": True}, r"horizon must be an integer >= 1; got horizon = True"),
        ({"horizon": "3"}, r"horizon must be an integer >= 1; got horizon = '3'"),
        ({"horizon": None}, r"needs the horizon T.*--horizon T"),
        (
            {"horizon": 2, "terminal": np.zeros(4)},
            r"terminal must have shape \(S,\) = \(5,\), one value per state; got \(4,\)",
        ),
        (
            {"horizon": 2, "terminal": np.zeros((5, 1))},
            r"terminal must have shape \(S,\) = \(5,\).*got \(5, 1\)",
        ),
        (
            {"horizon": 2, "terminal": [0.0, 0.0, np.nan, 0.0, 0.0]},
            r"terminal must be finite: violated for s = 2, value = nan",
        ),
        (
            {"horizon": 2, "terminal": ["a"] * 5},
            r"terminal must be an array of S = 5 finite numbers",
        ),
    ],
)
def test_backward_induction_errors(kwargs: dict, match: str) -> None:
    with pytest.raises(InvalidInputError, match=match):
        dp.backward_induction(nchain(), **kwargs)


def test_finite_horizon_evaluation_errors() -> None:
    mdp = nchain()
    with pytest.raises(
        InvalidInputError, match=r"policy_t must have shape \(T, S, A\) = \(T, 5, 2"
    ):
        dp.finite_horizon_evaluation(mdp, np.ones((5, 2)))
    bad = np.full((2, 5, 2), 0.5)
    bad[1, 3] = [0.7, 0.7]
    with pytest.raises(InvalidInputError, match=r"policy_t\[1\] rows must sum to 1.*s = 3"):
        dp.finite_horizon_evaluation(mdp, bad)


# ---------------------------------------------------------------------------------------------
# the command line
# ---------------------------------------------------------------------------------------------


def run(capsys, *argv: str) -> tuple[int, str, str]:
    status = cli.main(list(argv))
    captured = capsys.readouterr()
    return status, captured.out, captured.err


@pytest.mark.parametrize("gamma", ["0.9", "1"])
def test_cli_solve_bi_json(capsys, gamma: str) -> None:
    status, out, err = run(
        capsys, "solve", "bi", "nchain", "--horizon", "4", "--gamma", gamma, "--json"
    )
    assert status == 0, err
    record = json.loads(out)
    assert {"algorithm", "env", "gamma", "num_states", "num_actions", "V", "Q", "policy"} <= set(
        record
    )
    assert {"objective", "policy_value", "certificate", "solver", "status", "iterations"} <= set(
        record
    )
    assert {"time_s", "horizon", "V_t", "Q_t", "policy_t"} <= set(record)
    assert record["algorithm"] == "bi" and record["horizon"] == 4 and record["iterations"] == 4
    assert np.shape(record["V_t"]) == (5, 5) and np.shape(record["policy_t"]) == (4, 5, 2)
    mdp = nchain().replace(gamma=float(gamma))
    expected = value_iteration_steps(mdp, np.zeros(5), 4)
    np.testing.assert_allclose(record["V_t"], expected, rtol=ROUNDOFF_RTOL)
    # nchain starts in state 0: the objective is V_0(0); the returned policy attains it.
    assert record["objective"] == pytest.approx(expected[0, 0], rel=ROUNDOFF_RTOL)
    assert record["policy_value"] == pytest.approx(expected[0, 0], rel=ROUNDOFF_RTOL)


def test_cli_solve_bi_table_and_list(capsys) -> None:
    status, out, _ = run(capsys, "solve", "bi", "nchain", "--horizon", "3", "--gamma", "1")
    assert status == 0
    assert "gamma = 1, horizon T = 3 (V and policy of stage t = 0)" in out
    assert "average reward" not in out
    assert "over the T stages" in out
    status, out, _ = run(capsys, "list")
    assert status == 0
    assert "[finite horizon; gamma = 1 allowed]" in out
    assert "--horizon: number of decision stages T" in out
    status, out, _ = run(capsys, "list", "--json")
    entry = json.loads(out)["algorithms"]["bi"]
    assert entry["finite_horizon"] is True and entry["options"]["horizon"]["default"] is None


@pytest.mark.parametrize(
    ("argv", "match"),
    [
        ((), r"needs the horizon T.*--horizon T"),
        (("--horizon", "0"), r"horizon must be an integer >= 1; got horizon = 0"),
        (("--horizon", "2.5"), r"argument --horizon: invalid int value: '2\.5'"),
        (("--horizon", "3", "--tol", "1e-6"), r"--tol does not apply to bi"),
        (("--horizon", "3", "--gamma", "1.5"), r"gamma must lie in \[0, 1\]"),
    ],
)
def test_cli_bi_errors(capsys, argv: tuple[str, ...], match: str) -> None:
    status, out, err = run(capsys, "solve", "bi", "nchain", *argv)
    assert status == 2 and out == ""
    assert err.startswith("exactrl: error: ") and err.count("\n") == 1
    assert re.search(match, err), err


def test_horizon_option_does_not_apply_to_infinite_horizon_solvers(capsys) -> None:
    status, _, err = run(capsys, "solve", "vi", "nchain", "--horizon", "3")
    assert status == 2 and "--horizon does not apply to vi; it applies to: bi" in err
