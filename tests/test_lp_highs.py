"""The direct HiGHS routes of the occupancy LP (``solve_occupancy_lp(solver="highs-ipm" |
"highs-simplex")``), against the CVXPY/Clarabel route and against policy iteration.

Oracles: exact policy iteration (:func:`exactrl.dp.policy_iteration`, exact evaluations), the
Gauss-Seidel MPI certified to 1e-10 on a larger maze, and the independent CVXPY model solved by
Clarabel (an interior-point conic code unrelated to HiGHS). The HiGHS answers are vertices (simplex,
or interior point with crossover), so their conic certificates are at roundoff, not at a solver
tolerance. ``highs-simplex`` runs both ways: warm-started from MPI's policy (its default) and cold
(``warm_start=False``); a start from a wrong policy must still end at the optimum.
"""

from __future__ import annotations

import json

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from exactrl import InvalidInputError, SolverError, TabularMDP, cli, dp, envs
from exactrl._gauss_seidel import gauss_seidel_mpi
from lp_models import DEFAULT_MAX_PAIRS, occupancy, solve_occupancy_lp
from lp_models.occupancy import HIGHS_ROUTES, WARM_START_ROUTE
from tests.strategies import masked_mdps, mdps

ROUTES = sorted(HIGHS_ROUTES)
#: (route, warm_start): every direct route, and the simplex also without its warm start.
RUNS = [(route, None) for route in ROUTES] + [(WARM_START_ROUTE, False)]
RUN_IDS = [route + ("-cold" if warm is False else "") for route, warm in RUNS]

#: V of the polished LP against policy iteration: both are exact evaluations of optimal policies,
#: so they agree to float64 roundoff of values of size max|V| (seen: 4e-15 relative).
AGREEMENT_RTOL = 1e-9
#: A vertex's conic certificate: HiGHS's primal/dual feasibility tolerance is 1e-7, and a basic
#: solution meets it with roundoff to spare (seen: below 1e-12 on the built-in environments).
VERTEX_TOL = 1e-7
#: Clarabel's conic V is accurate to its own error_bound (about 1e-8 on these environments);
#: the two conic V's are compared to the sum of both routes' certified bounds.
BUILT_IN = ["nchain", "lineworld:n=20", "gridmaze:map=umaze", "gym:FrozenLake-v1"]


def agree(V: np.ndarray, W: np.ndarray) -> bool:
    return bool(np.max(np.abs(V - W)) <= AGREEMENT_RTOL * max(1.0, float(np.max(np.abs(W)))))


def random_mdp(
    *, seed: int, S: int, A: int, density: float, gamma: float, linked: int = 0
) -> TabularMDP:
    """A random MDP: exponential weights on a ``density`` fraction of the successors, plus a
    little mass on state ``linked`` from every pair (so every state reaches it), normal rewards."""
    rng = np.random.default_rng(seed)
    P = rng.exponential(size=(S, A, S)) * (rng.random((S, A, S)) < density)
    P[:, :, linked] += 1e-3
    P /= P.sum(axis=2, keepdims=True)
    return TabularMDP(P=P, r=rng.normal(size=(S, A)), gamma=gamma)


def check_against_pi(mdp: TabularMDP, sol) -> None:
    """V against policy iteration, the conic certificate at vertex level, the policy optimal."""
    pi = dp.policy_iteration(mdp)
    assert agree(np.asarray(sol.V), np.asarray(pi.V))
    scale = 1.0 + float(np.max(np.abs(pi.V)))
    # The solver's own V is within its certified bound (a vertex: at HiGHS's tolerance at most).
    conic_error = float(np.max(np.abs(sol.extras["conic_V"] - pi.V)))
    assert conic_error <= sol.certificate["error_bound"] + AGREEMENT_RTOL * scale
    assert sol.certificate["error_bound"] <= VERTEX_TOL * scale / (1.0 - mdp.gamma)
    cert = sol.certificate
    for key in ("flow_residual", "primal_infeasibility", "dual_infeasibility", "duality_gap"):
        assert cert[key] <= VERTEX_TOL * scale, (key, cert[key])
    assert cert["polished_error_bound"] <= 1e-9 * scale
    # The policy is optimal: its exact value is V* from nu0, and greedy for V*.
    assert abs(dp.policy_value(mdp, sol.policy) - float(mdp.nu0 @ pi.V)) <= AGREEMENT_RTOL * scale
    value = dp.policy_evaluation(mdp, np.asarray(sol.policy))
    assert agree(value, np.asarray(pi.V))
    assert sol.extras["vertex"] is True
    assert sol.status == "optimal"


@pytest.mark.parametrize(("route", "warm"), RUNS, ids=RUN_IDS)
@pytest.mark.parametrize("env", BUILT_IN)
def test_built_in_envs_against_clarabel_and_pi(env, route, warm):
    mdp = envs.make(env)
    sol = solve_occupancy_lp(mdp, solver=route, warm_start=warm)
    assert sol.solver == "highs/" + route.removeprefix("highs-")
    assert sol.extras["warm_start"] is (route == WARM_START_ROUTE and warm is None)
    check_against_pi(mdp, sol)
    ref = solve_occupancy_lp(mdp)  # CVXPY + Clarabel
    assert set(sol.certificate) == set(ref.certificate)
    assert set(ref.extras) <= set(sol.extras)
    bound = ref.certificate["error_bound"] + sol.certificate["error_bound"]
    assert np.max(np.abs(sol.extras["conic_V"] - ref.extras["conic_V"])) <= bound + 1e-12
    assert abs(sol.objective - ref.objective) <= ref.certificate["duality_gap"] + 1e-9
    # Both policies are optimal (they may break ties differently: mazes have many).
    assert agree(
        dp.policy_evaluation(mdp, np.asarray(sol.policy)),
        dp.policy_evaluation(mdp, np.asarray(ref.policy)),
    )
    # The flow multipliers of the primal (the dependent route to V) agree on the support.
    assert sol.certificate["multiplier_gap"] <= VERTEX_TOL


@pytest.mark.parametrize(("route", "warm"), RUNS, ids=RUN_IDS)
@pytest.mark.parametrize("gamma", [0.0, 1e-3, 0.5, 0.999])
def test_puterman_example_closed_form(two_state_mdp, route, warm, gamma):
    """Puterman 6.2.1: V*(1) = -1/(1-γ); V*(0) = max(5 + γ(V0 + V1)/2, 10 + γ V1)."""
    mdp = TabularMDP(P=two_state_mdp.dense_P(), r=two_state_mdp.r, gamma=gamma, nu0=[1.0, 0.0])
    V1 = -1.0 / (1.0 - gamma)
    V0 = max((5.0 + 0.5 * gamma * V1) / (1.0 - 0.5 * gamma), 10.0 + gamma * V1)
    sol = solve_occupancy_lp(mdp, solver=route, warm_start=warm)
    assert np.allclose(sol.V, [V0, V1], rtol=1e-12, atol=1e-12)
    check_against_pi(mdp, sol)


@pytest.mark.parametrize(("route", "warm"), RUNS, ids=RUN_IDS)
@given(mdp=st.one_of(mdps(max_gamma=0.999), masked_mdps(max_gamma=0.999)))
@settings(max_examples=25)
def test_random_mdps_against_pi(route, warm, mdp):
    """Property: on random MDPs (infeasible actions, one start state, γ from 0 to 0.999) the
    polished V is policy iteration's V, the conic certificate is at vertex level and Q is -inf
    exactly on the infeasible pairs. Oracle: dp.policy_iteration."""
    sol = solve_occupancy_lp(mdp, solver=route, warm_start=warm)
    check_against_pi(mdp, sol)
    assert np.array_equal(np.isneginf(sol.Q), ~mdp.actions)
    assert np.all(sol.policy[~mdp.actions] == 0.0)


def test_random_mdp_against_clarabel():
    """A random sparse MDP with 200 states: both HiGHS routes and Clarabel, to their bounds."""
    mdp = random_mdp(seed=3, S=200, A=3, density=0.05, gamma=0.95)
    ref = solve_occupancy_lp(mdp)
    for route, warm in RUNS:
        sol = solve_occupancy_lp(mdp, solver=route, warm_start=warm)
        check_against_pi(mdp, sol)
        bound = ref.certificate["error_bound"] + sol.certificate["error_bound"]
        assert np.max(np.abs(sol.extras["conic_V"] - ref.extras["conic_V"])) <= bound


def test_maze_above_clarabels_limit_certified_quickly():
    """A 13k-state maze (52k pairs, above the CVXPY route's default limit) by highs-simplex with
    its default max_pairs, against the Gauss-Seidel MPI certified to 1e-10."""
    mdp = envs.make("gridmaze:size=130")
    assert mdp.num_states * mdp.num_actions > DEFAULT_MAX_PAIRS
    with pytest.raises(InvalidInputError, match="--solver highs-simplex"):
        solve_occupancy_lp(mdp)  # refused before any solve
    sol = solve_occupancy_lp(mdp, solver="highs-simplex")
    reference = gauss_seidel_mpi(mdp, tol=1e-10)
    assert np.max(np.abs(sol.V - reference.V)) <= 1e-10 + sol.certificate["polished_error_bound"]
    assert sol.certificate["error_bound"] <= 1e-9 and sol.certificate["duality_gap"] <= 1e-12
    assert sol.extras["vertex"] is True and sol.time_s < 30.0


def test_warm_start_from_the_optimal_policy_needs_no_pivot():
    """From MPI's policy (optimal, and on a random MDP without ties) HiGHS finds the starting
    basis optimal: no simplex pivot in either LP; cold, the simplex pivots. Same vertex."""
    mdp = random_mdp(seed=5, S=300, A=4, density=0.03, gamma=0.97, linked=1)
    warm = solve_occupancy_lp(mdp, solver="highs-simplex")
    cold = solve_occupancy_lp(mdp, solver="highs-simplex", warm_start=False)
    assert warm.extras["warm_start"] is True and cold.extras["warm_start"] is False
    assert warm.iterations == 0 < cold.iterations
    assert "warm_start" in warm.extras["times_s"] and "warm_start" not in cold.extras["times_s"]
    for sol in (warm, cold):
        check_against_pi(mdp, sol)
    np.testing.assert_allclose(warm.extras["p"], cold.extras["p"], rtol=0.0, atol=1e-12)
    np.testing.assert_array_equal(warm.policy, cold.policy)


@pytest.mark.parametrize("env", ["gridmaze:map=umaze", "lineworld:n=20"])
def test_warm_start_from_a_wrong_policy_still_ends_at_the_optimum(env, monkeypatch):
    """The warm start is a guess the simplex checks: started from the worst-looking policy (the
    action of lowest reward in every state), both LPs pivot to the optimum. Oracle: policy
    iteration, and the cold simplex."""
    mdp = envs.make(env)
    worst = np.argmin(np.where(mdp.actions, mdp.r, np.inf), axis=1)
    assert not np.array_equal(worst, np.argmax(dp.policy_iteration(mdp).policy, axis=1))
    guess = np.arange(mdp.num_states) * mdp.num_actions + worst
    monkeypatch.setattr(occupancy, "_start", lambda mdp: (guess, 0.0))
    sol = solve_occupancy_lp(mdp, solver="highs-simplex")
    assert sol.iterations > 0
    check_against_pi(mdp, sol)
    cold = solve_occupancy_lp(mdp, solver="highs-simplex", warm_start=False)
    assert abs(sol.objective - cold.objective) <= VERTEX_TOL


def test_warm_start_on_an_infeasible_action_is_refused(monkeypatch):
    """A guess on an infeasible pair is not a basis of the LP (whose columns are the feasible
    pairs): refused in one line that names the way out."""
    P = np.zeros((2, 2, 2))
    P[:, :, 1] = 1.0
    mdp = TabularMDP(P=P, r=[[0.0, -np.inf], [1.0, 0.0]], gamma=0.9)
    assert not mdp.actions[0, 1]
    monkeypatch.setattr(occupancy, "_start", lambda mdp: (np.array([1, 2]), 0.0))
    with pytest.raises(SolverError, match=r"infeasible action.*--warm-start off"):
        solve_occupancy_lp(mdp, solver="highs-simplex")


def test_warm_start_arguments(two_state_mdp):
    with pytest.raises(InvalidInputError, match=r"warm_start applies to the simplex route only"):
        solve_occupancy_lp(two_state_mdp, warm_start=True)  # Clarabel
    with pytest.raises(InvalidInputError, match=r"warm_start applies.*solver='highs-ipm'"):
        solve_occupancy_lp(two_state_mdp, solver="highs-ipm", warm_start=True)
    with pytest.raises(InvalidInputError, match=r"warm_start must be True, False or None"):
        solve_occupancy_lp(two_state_mdp, solver="highs-simplex", warm_start="yes")
    # False is accepted by every solver (nothing to turn off elsewhere).
    assert solve_occupancy_lp(two_state_mdp, solver="highs-ipm", warm_start=False).V is not None


def test_the_1e5_state_maze_lp_certified():
    """The issue's LP: the 10^5-state maze (102,190 states, 408,760 pairs) by the default direct
    route, with its default max_pairs: a vertex at roundoff, V within 1e-10 of the Gauss-Seidel
    MPI certified to 1e-10 (the warm start takes about a second here; cold, about a minute)."""
    mdp = envs.make("gridmaze:size=360")
    assert mdp.num_states > 10**5
    sol = solve_occupancy_lp(mdp, solver="highs-simplex")
    cert = sol.certificate
    assert cert["duality_gap"] <= 1e-12 and cert["error_bound"] <= 1e-9
    assert cert["polished_error_bound"] <= 1e-10 and sol.extras["vertex"] is True
    reference = gauss_seidel_mpi(mdp, tol=1e-10)
    assert np.max(np.abs(sol.V - reference.V)) <= 1e-10 + cert["polished_error_bound"]


def test_gamma_one_names_the_clarabel_route():
    mdp = envs.make("nchain", gamma=1.0)
    with pytest.raises(InvalidInputError, match=r"gamma < 1 only.*solver='CLARABEL'"):
        solve_occupancy_lp(mdp, solver="highs-ipm")


def test_size_limit_of_the_direct_route(two_state_mdp):
    with pytest.raises(InvalidInputError, match=r"above max_pairs = 3.*solve pi"):
        solve_occupancy_lp(two_state_mdp, solver="highs-simplex", max_pairs=3)


def test_rejected_option_and_limit(two_state_mdp):
    with pytest.raises(InvalidInputError, match=r"HiGHS rejected the option bogus=1"):
        solve_occupancy_lp(two_state_mdp, solver="highs-ipm", bogus=1)
    mdp = envs.make("gridmaze:map=umaze")
    with pytest.raises(SolverError, match=r"HiGHS status 'Iteration limit reached'"):
        solve_occupancy_lp(
            mdp, solver="highs-simplex", warm_start=False, presolve="off", simplex_iteration_limit=1
        )  # cold: from MPI's policy it would need no iteration


def run(capsys, *argv: str) -> tuple[int, str, str]:
    status = cli.main(list(argv))
    captured = capsys.readouterr()
    return status, captured.out, captured.err


def test_cli_direct_route(capsys):
    status, out, err = run(capsys, "solve", "lp", "nchain", "--solver", "HiGHS-IPM", "--json")
    assert status == 0, err
    record = json.loads(out)
    assert record["solver"] == "highs/ipm" and record["status"] == "optimal"
    assert agree(np.array(record["V"]), np.asarray(dp.policy_iteration(envs.make("nchain")).V))
    assert record["certificate"]["duality_gap"] <= VERTEX_TOL
    # --solver HIGHS keeps meaning CVXPY's HiGHS.
    status, out, err = run(capsys, "solve", "lp", "nchain", "--solver", "HIGHS", "--json")
    assert status == 0, err
    assert json.loads(out)["solver"] == "cvxpy/HIGHS"


def test_cli_warm_start_flag(capsys):
    """--warm-start off: the cold simplex, the same answer; the record says which ran."""
    records = {}
    for flag in ("on", "off"):
        argv = ("solve", "lp", "nchain", "--solver", "highs-simplex", "--warm-start", flag)
        status, out, err = run(capsys, *argv, "--json")
        assert status == 0, err
        records[flag] = json.loads(out)
    assert records["on"]["warm_start"] is True and records["off"]["warm_start"] is False
    assert records["on"]["iterations"] == 0 < records["off"]["iterations"]
    assert records["on"]["V"] == records["off"]["V"]  # the polished V: exact evaluations


@pytest.mark.parametrize(
    ("argv", "needles"),
    [
        (["--solver", "highs-nope"], ["unknown or uninstalled CVXPY solver 'highs-nope'"]),
        (["--solver", "highs-ipm", "--gamma", "1"], ["HiGHS route", "solver='CLARABEL'"]),
        (["--solver", "highs-ipm", "--warm-start", "on"], ["highs-ipm", "--solver highs-simplex"]),
        (["--solver", "highs-simplex", "--warm-start", "maybe"], ["invalid on|off value: 'maybe'"]),
    ],
)
def test_cli_errors_are_one_line(capsys, argv, needles):
    status, out, err = run(capsys, "solve", "lp", "nchain", *argv)
    assert status == 2 and out == ""
    assert all(needle in err for needle in needles), err
    assert len(err.strip().splitlines()) == 1 and "Traceback" not in err


def test_cli_help_states_the_defaults():
    """exactrl/algorithms.py cannot import lp_models: its help text repeats the defaults."""
    from exactrl.algorithms import get_algorithm
    from lp_models.occupancy import HIGHS_MAX_PAIRS

    spec = get_algorithm("lp")
    option = next(o for o in spec.options if o.name == "max_pairs")
    assert option.default == DEFAULT_MAX_PAIRS  # `exactrl list --json` keeps an int here
    assert f"{HIGHS_MAX_PAIRS} by default for highs-simplex" in option.help
    solver_help = next(o.help for o in spec.options if o.name == "solver")
    assert all(route in solver_help for route in ROUTES)
