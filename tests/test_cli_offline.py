"""The offline algorithms on the command line: --behavior, --dataset, J* and the error paths.

Oracles: closed forms (Lineworld under always-left, NChain's V*), exact policy evaluation
(exactrl.dp.policy_evaluation: IQL at tau = 0.5 is V^{pi_b}) and the library called directly.
"""

from __future__ import annotations

import json

import numpy as np
import pytest

from exactrl import datasets, dp, envs
from exactrl.envs.nchain import nchain_optimal_values
from exactrl.iql import iql
from tests.test_cli import run, solve_json

#: The offline fixed points are certified to ~1e-12; closed forms agree to this.
ATOL = 1e-9


def test_iql_at_tau_one_half_is_the_behaviour_value(capsys):
    record = solve_json(
        capsys, "iql", "gridmaze:map=umaze", "--tau", "0.5", "--behavior", "uniform"
    )
    mdp = envs.make("gridmaze:map=umaze")
    uniform = np.full((mdp.num_states, mdp.num_actions), 0.25)
    np.testing.assert_allclose(record["V"], dp.policy_evaluation(mdp, uniform), atol=ATOL)
    assert record["behavior"] == "uniform" and record["algorithm"] == "iql"
    assert record["certificate"]["residual"] < 1e-10
    # J* of the true maze: 10 gamma^(d-1) with d = 16 moves from S to G.
    assert record["optimal_value"] == pytest.approx(10 * 0.99**15, abs=ATOL)
    assert record["policy_value"] == pytest.approx(
        dp.policy_value(mdp, np.array(record["policy"])), abs=ATOL
    )


def test_eiql_with_p_one_is_q_learning(capsys):
    """p = 1, greedy out-of-sample policy, the true model everywhere: V = V*."""
    record = solve_json(capsys, "eiql", "nchain", "--p", "1", "--behavior", "uniform")
    np.testing.assert_allclose(record["V"], nchain_optimal_values(gamma=0.99), atol=ATOL)
    assert record["policy_value"] == pytest.approx(record["optimal_value"], abs=ATOL)


def test_lineworld_defaults_to_always_left(capsys):
    """Only 'left' is supported: V(s) = Q(s, left) = -1 on every non-terminal state."""
    record = solve_json(capsys, "iql", "lineworld:n=6", "--tau", "0.9")
    assert record["behavior"] == "always:0"
    np.testing.assert_allclose(record["V"], [-1.0] * 6 + [0.0], atol=ATOL)


def test_dataset_solves_the_empirical_mdp(capsys):
    spec = "uniform,episodes=30,horizon=20,seed=3"
    record = solve_json(capsys, "iql", "nchain", "--tau", "0.8", "--dataset", spec)
    mdp = envs.make("nchain")
    empirical = datasets.empirical_mdp(
        datasets.dataset_from_spec(mdp, spec), gamma=mdp.gamma, nu0=mdp.nu0
    )
    direct = iql(empirical.mdp, empirical.pi_b, tau=0.8)
    np.testing.assert_allclose(record["V"], direct.V, atol=1e-12)
    assert record["transitions"] == 600 and record["episodes"] == 30
    assert record["dataset"] == spec and "behavior" not in record
    # The empirical fixed point is not the true MDP's (the data are finite).
    true = iql(mdp, datasets.behavior_policy(mdp, "uniform"), tau=0.8)
    assert np.max(np.abs(direct.V - true.V)) > 1e-3


def test_saved_dataset_round_trips_through_the_cli(capsys, tmp_path):
    mdp = envs.make("lineworld:n=5")
    data = datasets.generate_dataset(
        mdp, datasets.behavior_policy(mdp, "uniform"), episodes=40, horizon=10, seed=0
    )
    path = tmp_path / "data.npz"
    data.save(path)
    from_file = solve_json(capsys, "iql", "lineworld:n=5", "--dataset", str(path))
    generated = solve_json(
        capsys, "iql", "lineworld:n=5", "--dataset", "uniform,episodes=40,horizon=10,seed=0"
    )
    assert from_file["V"] == generated["V"]


def test_table_shows_the_data_and_the_optimal_value(capsys):
    status, out, _ = run(capsys, "solve", "iql", "gridmaze:map=umaze", "--dataset", "umaze-iql")
    assert status == 0
    assert "optimal      8.600583546" in out
    assert "empirical MDP of umaze-iql: " in out and "100 episodes" in out


@pytest.mark.parametrize(
    ("argv", "message"),
    [
        (
            ["iql", "nchain", "--behavior", "uniform", "--dataset", "uniform"],
            "--behavior and --dataset exclude each other",
        ),
        (["vi", "nchain", "--behavior", "uniform"], "--behavior applies only to the offline"),
        (["pi", "nchain", "--dataset", "uniform"], "--dataset applies only to the offline"),
        (["iql", "nchain", "--behavior", "greedy"], "greedy"),
        (["iql", "nchain", "--dataset", "missing.npz"], "missing.npz"),
        (["iql", "nchain", "--tau", "1.5"], "tau"),
        (["iql", "nchain", "--gamma", "1"], "iql needs gamma < 1"),
        (["eiql", "nchain", "--unseen", "everywhere"], "unseen"),
        (["iql", "nchain", "--p", "0.1"], "--p does not apply to iql"),
    ],
)
def test_offline_errors_are_one_line(capsys, argv, message):
    status, out, err = run(capsys, "solve", *argv)
    assert status == 2 and out == ""
    assert message in err and err.count("\n") == 1 and "Traceback" not in err


def test_listing_marks_the_offline_algorithms_and_reps_eta_is_the_libraries(capsys):
    from exactrl import reps

    status, out, _ = run(capsys, "list", "--json")
    assert status == 0
    listing = json.loads(out)["algorithms"]
    offline = {name for name, entry in listing.items() if entry["offline"]}
    assert offline == {"iql", "eiql", "cql", "cql-bohn", "cql-im"}
    assert listing["reps"]["options"]["eta"]["default"] == reps.DEFAULT_ETA


def test_cql_always_left_is_minus_one_and_off_support_is_null(capsys):
    record = solve_json(capsys, "cql", "lineworld:n=8", "--alpha", "1")
    np.testing.assert_allclose(record["V"], [-1.0] * 8 + [0.0], atol=ATOL)
    assert all(row[1] is None for row in record["Q"][:8])  # 'right' is never taken: -inf
    assert record["certificate"]["stationarity"] < 1e-12


def test_cql_keeps_the_terminal_value_at_zero_under_a_mixed_behaviour(capsys):
    """epsilon:E is uniform at the terminal state, so CQL's penalty cannot lift its value."""
    record = solve_json(capsys, "cql", "lineworld:n=8", "--behavior", "epsilon:0.2")
    assert record["V"][-1] == pytest.approx(0.0, abs=ATOL)


def test_cql_bohn_anchored_at_the_last_iterate_shares_the_cql_fixed_point(capsys):
    cql = solve_json(capsys, "cql", "nchain", "--alpha", "2", "--behavior", "epsilon:0.5")
    bohn = solve_json(capsys, "cql-bohn", "nchain", "--alpha", "2", "--behavior", "epsilon:0.5")
    np.testing.assert_allclose(bohn["V"], cql["V"], atol=1e-8)
    fixed = solve_json(
        capsys,
        "cql-bohn",
        "nchain",
        "--alpha",
        "2",
        "--behavior",
        "epsilon:0.5",
        "--anchor",
        "fixed",
    )
    assert np.max(np.abs(np.array(fixed["V"]) - cql["V"])) > 1e-3


def test_sample_iql_converges_to_the_empirical_fixed_point(capsys):
    """SGD on the data lands near the dataset's exact fixed point (band: the 8-seed study of
    tests/test_sampled_offline.py, max 0.275 after 8000 steps at gamma = 0.8, shrinking ~T^-1/2)."""
    spec = "uniform,episodes=20,horizon=20"
    status, out, err = run(
        capsys,
        "sample",
        "iql",
        "nchain",
        "--gamma",
        "0.8",
        "--dataset",
        spec,
        "--steps",
        "32000",
        "--json",
    )
    assert status == 0, err
    record = json.loads(out)
    assert record["distance_to_exact"] < 0.2 and record["status"] == "sampled"
    mdp = envs.make("nchain", gamma=0.8)
    empirical = datasets.empirical_mdp(
        datasets.dataset_from_spec(mdp, spec), gamma=0.8, nu0=mdp.nu0
    )
    exact = iql(empirical.mdp, empirical.pi_b)
    assert record["exact"]["objective"] == pytest.approx(exact.objective, abs=1e-12)


@pytest.mark.parametrize(
    ("argv", "message"),
    [
        (
            ["qreps", "nchain", "--tau", "0.9"],
            "--tau does not apply to sample qreps; it applies to: iql, eiql",
        ),
        (
            ["iql", "nchain", "--eta", "1"],
            "--eta does not apply to sample iql; it applies to: qreps, reps",
        ),
        (["cql", "nchain", "--p", "0.1"], "--p does not apply to sample cql; it applies to: eiql"),
        (["iql", "nchain", "--dataset", "nope"], "nope"),
    ],
)
def test_sample_offline_errors_are_one_line(capsys, argv, message):
    status, out, err = run(capsys, "sample", *argv)
    assert status == 2 and out == ""
    assert message in err and err.count("\n") == 1


def test_optimal_value_near_gamma_one(capsys):
    """J* is certified at what float64 allows (policy iteration cannot reach 1e-10 there)."""
    record = solve_json(capsys, "iql", "nchain", "--gamma", "0.9999")
    assert record["optimal_value"] == pytest.approx(
        nchain_optimal_values(gamma=0.9999)[0], rel=1e-9
    )
