"""The command line: the JSON contract, the readable table, list/export, and every error path."""

from __future__ import annotations

import io
import json
import math
import re
import subprocess
import sys
import time

import numpy as np
import pytest

from exactrl import cli, envs
from exactrl.envs.lineworld import lineworld_optimal_values
from exactrl.envs.nchain import nchain_optimal_values

#: LP answers are certified by a duality gap below ~1e-8; values agree with closed forms to this.
LP_ATOL = 1e-6
#: DP solvers are certified to ||V - V*|| <= 1e-8 by default.
DP_ATOL = 1e-7

CONTRACT_KEYS = {
    "algorithm",
    "env",
    "gamma",
    "num_states",
    "num_actions",
    "V",
    "Q",
    "policy",
    "objective",
    "policy_value",
    "certificate",
    "solver",
    "status",
    "iterations",
    "time_s",
}


def run(capsys, *argv: str) -> tuple[int, str, str]:
    status = cli.main(list(argv))
    captured = capsys.readouterr()
    return status, captured.out, captured.err


def solve_json(capsys, *argv: str) -> dict:
    status, out, err = run(capsys, "solve", *argv, "--json")
    assert status == 0, err
    return json.loads(out)


def test_solve_lp_lineworld_json_matches_the_closed_form(capsys):
    record = solve_json(capsys, "lp", "lineworld:n=20", "--gamma", "0.95")
    assert CONTRACT_KEYS <= record.keys()
    assert record["algorithm"] == "lp" and record["env"] == "lineworld:n=20"
    assert record["gamma"] == 0.95 and record["num_states"] == 21 and record["num_actions"] == 2
    np.testing.assert_allclose(record["V"], lineworld_optimal_values(20, 0.95), atol=LP_ATOL)
    assert np.shape(record["Q"]) == (21, 2) and np.shape(record["policy"]) == (21, 2)
    assert record["status"] == "optimal" and record["solver"].startswith("cvxpy/")
    # objective = <p, r> = (1 - gamma) <nu0, V^pi> of the returned (optimal) policy.
    assert record["objective"] == pytest.approx((1 - 0.95) * record["policy_value"], abs=1e-8)
    assert record["certificate"]["duality_gap"] < 1e-7


def test_solve_vi_nchain_prints_a_readable_table(capsys):
    status, out, err = run(capsys, "solve", "vi", "nchain")
    assert status == 0, err
    assert "vi on nchain" in out and "certificate" in out and "V(s)" in out
    assert "bellman_residual" in out and "optimal" in out


@pytest.mark.parametrize("algorithm", ["vi", "pi", "mpi", "lp"])
def test_every_algorithm_agrees_on_nchain(capsys, algorithm):
    reference = solve_json(capsys, "pi", "nchain", "--gamma", "0.9")
    record = solve_json(capsys, algorithm, "nchain", "--gamma", "0.9")
    np.testing.assert_allclose(record["V"], reference["V"], atol=LP_ATOL)
    assert record["policy_value"] == pytest.approx(reference["policy_value"], abs=LP_ATOL)


def test_solve_pi_gridmaze_umaze_reaches_the_shortest_path_value(capsys):
    maze = envs.gridmaze.GridMaze.from_map("umaze")
    d = envs.gridmaze.shortest_path_length(maze)
    record = solve_json(capsys, "pi", "gridmaze:map=umaze", "--gamma", "0.9")
    start = int(np.argmax(envs.make("gridmaze:map=umaze").nu0))
    assert record["V"][start] == pytest.approx(10 * 0.9 ** (d - 1), abs=DP_ATOL)
    assert record["policy_value"] == pytest.approx(10 * 0.9 ** (d - 1), abs=DP_ATOL)


def test_solve_lp_frozenlake(capsys):
    record = solve_json(capsys, "lp", "gym:FrozenLake-v1")
    vi = solve_json(capsys, "vi", "gym:FrozenLake-v1")
    assert record["num_actions"] == 4
    np.testing.assert_allclose(record["V"], vi["V"], atol=LP_ATOL)


def test_export_then_solve_the_file(capsys, tmp_path):
    path = tmp_path / "my_mdp.npz"
    status, out, err = run(capsys, "export", "nchain:n=7,slip=0.1", str(path), "--gamma", "0.9")
    assert status == 0, err and "wrote" in out
    from_file = solve_json(capsys, "pi", str(path))
    direct = solve_json(capsys, "pi", "nchain:n=7,slip=0.1", "--gamma", "0.9")
    assert from_file["gamma"] == 0.9
    np.testing.assert_allclose(from_file["V"], direct["V"], rtol=0, atol=1e-12)


def test_out_writes_the_json_atomically(capsys, tmp_path):
    path = tmp_path / "result.json"
    status, out, _ = run(capsys, "solve", "vi", "nchain", "--out", str(path))
    assert status == 0 and "V(s)" in out
    assert json.loads(path.read_text())["algorithm"] == "vi"
    assert [p.name for p in tmp_path.iterdir()] == ["result.json"]  # no temporary left behind


def test_list_shows_algorithms_environments_and_defaults(capsys):
    status, out, _ = run(capsys, "list")
    assert status == 0
    for name in ("vi", "pi", "mpi", "lp", "nchain", "lineworld", "gridmaze", "gym:ID"):
        assert name in out
    assert "slip=0.2" in out  # NChain's default
    status, out, _ = run(capsys, "list", "--json")
    listing = json.loads(out)
    assert listing["algorithms"]["lp"]["average_reward"] is True
    assert listing["environments"]["nchain"]["parameters"]["n"]["default"] == 5


def test_gamma_one_runs_the_average_reward_lp(capsys):
    record = solve_json(capsys, "lp", "nchain", "--gamma", "1")
    assert record["objective"] == pytest.approx(3.6768, abs=5e-5)
    assert record["policy_value"] == pytest.approx(record["objective"], abs=1e-7)


@pytest.mark.parametrize(
    ("argv", "status", "match"),
    [
        (["solve", "vl", "nchain"], 2, "unknown algorithm 'vl'; did you mean 'vi'"),
        (["solve", "vi", "nchian"], 2, "unknown environment 'nchian'; did you mean 'nchain'"),
        (["solve", "vi", "nchain:m=3"], 2, "'m'"),
        (["solve", "vi", "nchain:n=-3"], 2, "n"),
        (["solve", "vi", "nchain", "--gamma", "1"], 2, r"vi needs gamma < 1.*lp"),
        (["solve", "pi", "nchain", "--gamma", "1.5"], 2, r"gamma must lie in \[0, 1\]"),
        (["solve", "vi", "nchain", "--solver", "SCS"], 2, "--solver does not apply to vi"),
        (["solve", "vi", "missing.npz"], 2, "missing.npz"),
        (["solve", "vi", "nchain", "--gamma", "abc"], 2, "invalid float value: 'abc'"),
        (["solve", "lp", "nchain", "--solver", "NOPE"], 2, "NOPE"),
        (["solve", "vi", "nchain", "--max-iter", "1"], 1, "solver failed"),
        (["solve", "pi", "nchain", "--max-iter", "1"], 1, "pi did not converge within max_iter"),
        (["solve", "vi", "nchain", "--backend", "numba"], 2, "it applies to: mpi$"),
        (["solve", "mpi", "nchain", "--backend", "gpu"], 2, "gpu"),
        (["solve", "vi", "nchain", "--tol", "-1"], 2, "tol"),
        (["export", "nchain", "/no/such/folder/x.npz"], 2, "does not exist"),
        (["frobnicate"], 2, "invalid choice: 'frobnicate'"),
        ([], 2, "required"),
    ],
)
def test_errors_are_one_line_with_the_right_exit_status(capsys, argv, status, match):
    code, out, err = run(capsys, *argv)
    assert code == status
    assert out == ""
    assert err.count("\n") == 1 and err.startswith("exactrl: "), err
    assert "Traceback" not in err
    assert re.search(match, err.strip()), err


def test_console_script_runs_without_traceback():
    ok = subprocess.run(
        [sys.executable, "-m", "exactrl", "solve", "vi", "nchain", "--json"],
        capture_output=True,
        text=True,
    )
    assert ok.returncode == 0, ok.stderr
    assert json.loads(ok.stdout)["algorithm"] == "vi"
    bad = subprocess.run(
        [sys.executable, "-m", "exactrl", "solve", "vi", "nchain:slip=7"],
        capture_output=True,
        text=True,
    )
    assert bad.returncode == 2 and "Traceback" not in bad.stderr and bad.stderr.count("\n") == 1


def test_json_turns_non_finite_values_into_null():
    converted = cli._to_json_value({"V": np.array([1.0, -np.inf]), "x": np.float64(np.nan)})
    assert converted == {"V": [1.0, None], "x": None}
    assert json.loads(json.dumps(converted))["V"][1] is None


def test_progress_line_appears_on_slow_solves(monkeypatch):
    monkeypatch.setattr(cli, "PROGRESS_AFTER_S", 0.05)
    stream = io.StringIO()
    with cli._Progress("vi on big", stream) as progress:
        progress.update(12, 3.5e-4)
        time.sleep(0.3)
    assert "exactrl: vi on big" in stream.getvalue()
    assert "iteration 12, residual 3.50e-04" in stream.getvalue()
    quiet = io.StringIO()
    with cli._Progress("fast", quiet):
        pass
    assert quiet.getvalue() == ""
    assert math.isfinite(cli.PROGRESS_AFTER_S)


# --- REPS and Q-REPS (issue 3) ------------------------------------------------------------------

#: Iterated REPS/Q-REPS reach V*(nu0) to this relative gap with the default settings.
ITERATED_RTOL = 1e-3


@pytest.mark.parametrize("algorithm", ["qreps", "reps"])
def test_solve_iterated_duals_reach_the_optimal_policy_of_nchain(capsys, algorithm):
    from exactrl.envs import nchain_optimal_values

    record = solve_json(capsys, algorithm, "nchain")
    assert CONTRACT_KEYS <= record.keys()
    v_star = nchain_optimal_values(gamma=0.99)[0]
    assert record["policy_value"] == pytest.approx(v_star, rel=ITERATED_RTOL)
    assert np.argmax(record["policy"], axis=1).tolist() == [0] * 5  # always forward
    assert record["certificate"]["flow_residual"] < 1e-8


def test_solve_qreps_average_reward_and_cvxpy_method(capsys):
    record = solve_json(capsys, "qreps", "nchain", "--gamma", "1")
    assert record["policy_value"] == pytest.approx(3.6768, abs=5e-5)
    lbfgs = solve_json(capsys, "qreps", "nchain", "--iterations", "2", "--gamma", "0.9")
    conic = solve_json(
        capsys, "qreps", "nchain", "--iterations", "2", "--gamma", "0.9", "--method", "cvxpy"
    )
    assert conic["objective"] == pytest.approx(lbfgs["objective"], rel=1e-7)


def test_solve_qreps_with_coarse_gridmaze_features(capsys):
    record = solve_json(capsys, "qreps", "gridmaze:map=umaze", "--features", "coarse:2")
    assert record["num_actions"] == 4 and np.isfinite(record["policy_value"])


@pytest.mark.parametrize(
    ("argv", "match"),
    [
        (["solve", "qreps", "nchain", "--features", "coarse:2"], "needs a gridmaze ENV"),
        (["solve", "qreps", "gridmaze", "--features", "fine"], "'tabular' or 'coarse:B'"),
        (["solve", "qreps", "nchain", "--method", "sgd"], "--method must be lbfgs or cvxpy"),
        (["solve", "qreps", "nchain", "--tol", "1e-3"], "--tol does not apply to qreps"),
        (["sample", "vi", "nchain"], "vi has no sampled version"),
        (["sample", "qreps", "nchain", "--sampler", "sgd"], "--sampler must be eg or br"),
        (["sample", "qreps", "nchain", "--transitions", "0"], "--transitions must be >= 1"),
        (["sample", "qreps", "nchain", "--gamma", "1"], "needs gamma < 1"),
    ],
)
def test_dual_cli_errors(capsys, argv, match):
    code, out, err = run(capsys, *argv)
    assert code == 2 and out == "" and err.count("\n") == 1, err
    assert re.search(match, err), err


@pytest.mark.parametrize("sampler", ["eg", "br"])
def test_sample_qreps_reports_its_distance_to_the_exact_step(capsys, sampler):
    argv = ["sample", "qreps", "nchain:slip=0", "--gamma", "0.9", "--eta", "1", "--alpha", "1"]
    argv += ["--transitions", "3000", "--steps", "400", "--sampler", sampler, "--json"]
    status, out, err = run(capsys, *argv)
    assert status == 0, err
    record = json.loads(out)
    assert CONTRACT_KEYS <= record.keys()
    assert record["transitions"] == 3000 and record["sampler"] == sampler
    # Deterministic chain: the empirical LBE is unbiased, its population minimizer is theta*.
    assert record["objective_bias"]["Q_distance"] < 1e-6
    assert 0 <= record["empirical_distance_to_exact"] < 2.0
    assert np.isfinite(record["distance_to_exact"])


def test_sample_reps_runs(capsys):
    status, out, err = run(capsys, "sample", "reps", "nchain", "--transitions", "2000")
    assert status == 0, err
    assert "distance_to_exact" in out


def test_main_command_table_shows_the_steps_against_v_star(capsys):
    """`exactrl solve qreps nchain`: J(pi_k) along the steps, then J* = V*(s0) (closed form)."""
    status, out, _ = run(capsys, "solve", "qreps", "nchain")
    assert status == 0
    line = next(x for x in out.splitlines() if x.startswith("  optimal"))
    assert float(line.split()[1]) == pytest.approx(nchain_optimal_values(gamma=0.99)[0], abs=1e-6)
    steps = next(x for x in out.splitlines() if x.startswith("  J(pi_k)"))
    assert steps.endswith("(k = 0..20)") and " -> " in steps
