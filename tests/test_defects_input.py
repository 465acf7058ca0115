"""Regression tests for the input and usability defects of issue 8 (items 1, 2, 7, 8, 9, 11)."""

from __future__ import annotations

import doctest
import importlib
import json
import os
import pathlib
import pkgutil
import re
import subprocess
import sys

import numpy as np
import pytest

import exactrl
import lp_models
from exactrl import InvalidInputError, InvalidMDPError, TabularMDP, cli, envs
from exactrl._duals import BLACKWELL_GAMMA
from exactrl.algorithms import ALGORITHMS, FROM_SIGNATURE
from exactrl.envs.npz import OPTIONAL_DEFAULTS, load_npz, missing_defaults
from exactrl.mdp import AVERAGE_REWARD_HORIZON, VALUE_BOUND, value_scale

#: The repository root: subprocesses import this checkout's exactrl and tests from there.
ROOT = pathlib.Path(__file__).resolve().parents[1]

# ----------------------------------------------------------------------------------------------
# Item 1: no doctest may depend on the sign of zero, BLAS summation order or thread count.

# A zero printed as a float ("0.", "-0.", "0.0"): after rounding it may come out as -0. on another
# machine (lstsq gave -1.3e-16 for exactrl._duals.gauge_direction).
_ZERO_FLOAT = re.compile(r"(?<![\w.])-?0\.0*(?![\d])")


def _doctest_examples():
    names = ["exactrl", "lp_models"]
    for package in (exactrl, lp_models):
        names += [
            m.name
            for m in pkgutil.walk_packages(package.__path__, package.__name__ + ".")
            if not m.name.endswith("__main__")
        ]
    finder = doctest.DocTestFinder()
    for name in names:
        for test in finder.find(importlib.import_module(name)):
            for example in test.examples:
                yield test.name, example


def test_no_doctest_prints_a_rounded_zero():
    """A doctest that rounds must not print a zero float (its sign is roundoff)."""
    offenders = [
        f"{name}: {example.source.strip()} -> {example.want.strip()}"
        for name, example in _doctest_examples()
        if "round(" in example.source and _ZERO_FLOAT.search(example.want)
    ]
    assert not offenders, "\n".join(offenders)


def test_zero_float_pattern():
    """The pattern finds the zero of the old gauge_direction doctest and nothing else here."""
    assert _ZERO_FLOAT.search("array([ 1., -0.])")
    assert _ZERO_FLOAT.search("[0.25, 0.0, 0.75]")
    assert not _ZERO_FLOAT.search("(array([ -8.571429, -20.      ]), -0.428571, 0, 2)")
    assert not _ZERO_FLOAT.search("(0.375, True, 1.0)")


# ----------------------------------------------------------------------------------------------
# Item 2: the README's test command is as deterministic as CI, and a conic cross-check survives
# a Clarabel stall.


def test_default_hypothesis_profile_is_deterministic():
    """Without CI (the README's command), hypothesis is derandomized and keeps no database."""
    env = {k: v for k, v in os.environ.items() if k not in ("CI", "HYPOTHESIS_PROFILE")}
    code = (
        "import tests.conftest\n"
        "from hypothesis import settings\n"
        "print(settings.default.derandomize, settings.default.database)"
    )
    out = subprocess.run(
        [sys.executable, "-c", code], env=env, cwd=ROOT, capture_output=True, text=True, check=True
    )
    assert out.stdout.split() == ["True", "None"]


def test_random_exploration_is_opt_in():
    env = {k: v for k, v in os.environ.items() if k != "CI"}
    env["HYPOTHESIS_PROFILE"] = "explore"
    code = (
        "import tests.conftest\n"
        "from hypothesis import settings\n"
        "print(settings.default.derandomize)"
    )
    out = subprocess.run(
        [sys.executable, "-c", code], env=env, cwd=ROOT, capture_output=True, text=True, check=True
    )
    assert out.stdout.split() == ["False"]


def _stalling_reps_mdp() -> TabularMDP:
    """5 states, 1 action, γ = 0.368: Clarabel stalls at the 1e-12 and 1e-10 gap targets of the
    conic REPS dual on this machine ("optimal_inaccurate", the failure the issue names)."""
    rng = np.random.default_rng(3)
    # The second MDP drawn from this stream (the first, sparse one, is skipped), built as
    # tests/strategies.py builds them; found by a search over seeds at this γ.
    rng.exponential(size=(5, 1, 5)), rng.random((5, 1, 5)), rng.normal(size=5), rng.integers(5)
    weights = rng.exponential(size=(5, 1, 5))
    P = weights / weights.sum(axis=2, keepdims=True)
    r = rng.normal(size=(5, 1)) * 0.1
    nu0 = np.eye(5)[rng.integers(5)]
    return TabularMDP(P=P, r=r, gamma=0.368, nu0=nu0)


def test_reps_cross_check_survives_a_conic_stall():
    """The certified REPS cross-check compares at the accuracy the conic answer certifies,
    whether Clarabel meets the tight targets or stalls and is rerun at its defaults."""
    from tests.test_lp_duals import ROUTE_ATOL, assert_reps_agree, reference

    mdp = _stalling_reps_mdp()
    log_p0, _ = reference(mdp, 3)
    exact, conic = assert_reps_agree(mdp, log_p0, ROUTE_ATOL, certified=True, eta=2.0)
    assert conic is not None and conic.objective == pytest.approx(exact.objective, abs=1e-7)


# ----------------------------------------------------------------------------------------------
# Item 7: rewards whose values overflow are rejected at load time; no RuntimeWarning reaches the
# user.

CLI_ALGORITHMS = sorted(ALGORITHMS)


def run(capsys, *argv: str) -> tuple[int, str, str]:
    status = cli.main(list(argv))
    captured = capsys.readouterr()
    return status, captured.out, captured.err


@pytest.mark.parametrize(
    ("reward", "gamma"), [(1e308, 0.99), (1e300, 0.99), (1e149, 0.9), (1e145, 1.0), (-1e160, 0.0)]
)
def test_rewards_whose_values_overflow_are_rejected(reward, gamma):
    with pytest.raises(InvalidMDPError, match=r"rewards too large for float64: max\|r\|"):
        TabularMDP(P=np.ones((1, 2, 1)), r=[[0.0, reward]], gamma=gamma)


def test_the_value_bound_names_the_entry_and_counts_R():
    with pytest.raises(InvalidMDPError, match=r"\|r\[0, 1\]\| = 1e\+300, gamma = 0\.5\) exceeds"):
        TabularMDP(P=np.ones((1, 2, 1)), r=[[0.0, 1e300]], gamma=0.5)
    R = np.zeros((2, 1, 2))
    R[1, 0, 0] = 1e200
    P = np.full((2, 1, 2), 0.5)
    with pytest.raises(InvalidMDPError, match=r"\|R\[1, 0, 0\]\| = 1e\+200"):
        TabularMDP(P=P, R=R, gamma=0.5)


def test_values_up_to_the_bound_are_accepted():
    """max|r| / (1 - γ) = VALUE_BOUND / 2 passes; at γ = 1 the horizon is 1e6."""
    half = VALUE_BOUND / 2
    mdp = TabularMDP(P=np.ones((1, 1, 1)), r=[[half * 0.01]], gamma=0.99)
    assert value_scale(float(mdp.r.max()), mdp.gamma) == pytest.approx(half)
    TabularMDP(P=np.ones((1, 1, 1)), r=[[half / AVERAGE_REWARD_HORIZON]], gamma=1.0)
    assert 1.0 / (1.0 - BLACKWELL_GAMMA) == pytest.approx(AVERAGE_REWARD_HORIZON)


def test_cli_rejects_overflowing_rewards_in_one_line(capsys):
    status, out, err = run(capsys, "solve", "cql", "nchain:large=1e300")
    assert status == 2 and out == ""
    assert err.count("\n") == 1 and "rewards too large for float64" in err and "1e+150" in err


@pytest.mark.parametrize("algorithm", CLI_ALGORITHMS)
def test_every_algorithm_at_the_value_bound_computes_without_overflow(capsys, algorithm):
    """On NChain at γ = 0.99 with max|r| / (1 - γ) = 1e149 (just inside the bound), no solver
    meets a floating-point error: it answers, or fails for its tolerance (absolute tolerances
    cannot be met at this scale), never on inf or NaN."""
    horizon = ["--horizon", "50"] if ALGORITHMS[algorithm].finite_horizon else []
    status, _, err = run(
        capsys, "solve", algorithm, "nchain:large=1e147,small=2e146", "--gamma", "0.99", *horizon
    )
    assert "floating-point" not in err and "RuntimeWarning" not in err
    assert status in (0, 1), err


def test_a_floating_point_warning_is_a_solver_failure_in_one_line():
    """CQL-IM with temp = 1e300 overflows in its objective; the CLI says so in one line, exit 1,
    instead of leaking the RuntimeWarning and printing an 'optimal' answer."""
    done = subprocess.run(
        [sys.executable, "-m", "exactrl", "solve", "cql-im", "nchain", "--temp", "1e300"],
        cwd=ROOT,
        capture_output=True,
        text=True,
        timeout=120,
    )
    assert done.returncode == 1, done.stderr
    assert "RuntimeWarning" not in done.stderr and done.stderr.count("\n") == 1
    assert done.stderr.startswith("exactrl: solver failed: floating-point error in ")
    assert "overflow" in done.stderr and done.stdout == ""


# ----------------------------------------------------------------------------------------------
# Item 8: every hint names an option that exists.

_SOURCES = sorted(
    path
    for package in (exactrl, lp_models)
    for path in pathlib.Path(package.__path__[0]).rglob("*.py")
)
#: A parameter a message tells the user to change, by its Python name.
_BARE_HINT = re.compile(
    r"(raise|loosen|lower|pass a larger|pass a smaller) (max_iter|tol|max_pairs|beta)\b"
    r"(?![\s\"]*\()"  # the flag may follow in the next literal of a wrapped string
)


def _cli_flags() -> set[str]:
    parser = cli._build_parser()
    flags = set()
    for action in parser._subparsers._group_actions[0].choices.values():  # solve, sample, ...
        for option in action._actions:
            flags.update(s for s in option.option_strings if s.startswith("--"))
    return flags


def test_every_flag_a_message_names_exists():
    flags = _cli_flags()
    named = {
        (path.name, flag)
        for path in _SOURCES
        for flag in re.findall(r"\((--[a-z][a-z-]*)", path.read_text())
    }
    assert named, "no message names a flag"
    assert not [(where, flag) for where, flag in named if flag not in flags]


def test_no_message_names_a_parameter_without_its_flag():
    """A hint such as 'raise max_iter' says how: '(--max-iter)' or '(a keyword of ...)'."""
    offenders = [
        f"{path.name}: {match.group(0)}"
        for path in _SOURCES
        for match in _BARE_HINT.finditer(path.read_text())
    ]
    assert not offenders


@pytest.mark.parametrize("algorithm", ["iql", "eiql", "cql", "cql-bohn", "cql-im"])
def test_offline_algorithms_take_the_max_iter_and_tol_their_errors_name(capsys, algorithm):
    status, out, err = run(capsys, "solve", algorithm, "nchain", "--max-iter", "1")
    assert status == 1 and out == ""
    assert "raise max_iter (--max-iter)" in err and "(--tol)" in err


def test_cql_at_a_large_alpha_follows_its_own_advice(capsys):
    """α = 1e4 stalls above the default tolerance; the error says --tol, and --tol 1e-7 solves."""
    status, _, err = run(capsys, "solve", "cql", "nchain", "--alpha", "1e4")
    assert status == 1 and "loosen tol (--tol)" in err and "--max-iter" not in err
    status, out, err = run(capsys, "solve", "cql", "nchain", "--alpha", "1e4", "--tol", "1e-7")
    assert status == 0, err
    assert "optimal" in out


def test_lp_max_pairs_is_a_cli_option(capsys):
    status, _, err = run(capsys, "solve", "lp", "nchain", "--max-pairs", "9")
    assert status == 2 and "above max_pairs = 9" in err and "(--max-pairs)" in err
    status, _, err = run(capsys, "solve", "lp", "nchain", "--max-pairs", "10", "--json")
    assert status == 0, err
    status, _, err = run(capsys, "solve", "vi", "nchain", "--max-pairs", "10")
    assert status == 2 and "--max-pairs does not apply to vi; it applies to: lp" in err


# ----------------------------------------------------------------------------------------------
# Item 9 (the command line part): bad sample input is exit 2, options that do not apply refused.


@pytest.mark.parametrize(
    ("argv", "message"),
    [
        (["qreps", "nchain", "--seed", "-1"], "--seed must be a nonnegative integer; got -1"),
        (["iql", "nchain", "--seed", "-3"], "--seed must be a nonnegative integer; got -3"),
        (["qreps", "nchain", "--steps", "0"], "--steps must be >= 1; got 0"),
        (
            ["iql", "gridmaze:map=umaze", "--transitions", "100"],
            "--transitions does not apply to sample iql; it applies to: qreps, reps",
        ),
        (["reps", "nchain", "--alpha", "2"], "--alpha does not apply to sample reps; it applies"),
        (["reps", "nchain", "--sampler", "br"], "--sampler does not apply to sample reps"),
        (["reps", "nchain", "--steps", "5"], "--steps does not apply to sample reps"),
        (["cql", "nchain", "--eta", "1"], "--eta does not apply to sample cql"),
        (["qreps", "nchain", "--dataset", "uniform"], "--dataset does not apply to sample qreps"),
    ],
)
def test_sample_refuses_bad_or_inapplicable_options(capsys, argv, message):
    status, out, err = run(capsys, "sample", *argv)
    assert status == 2 and out == ""
    assert message in err and err.count("\n") == 1


# ----------------------------------------------------------------------------------------------
# Item 11: --help prints the actual defaults; `exactrl list` says what objective means.


def test_solve_help_prints_the_actual_defaults(capsys):
    status = cli.main(["solve", "--help"])
    text = " ".join(capsys.readouterr().out.split())
    assert status == 0
    assert "function's default" not in text and FROM_SIGNATURE not in text
    assert "expectile level in (0, 1) (default 0.7 for iql; 0.9 for eiql)" in text
    assert "(default 10.0 for qreps; 1.0 for cql, cql-bohn, cql-im)" in text


@pytest.mark.parametrize(
    ("algorithm", "normalized"),
    [(name, name in ("lp", "reps", "qreps")) for name in sorted(ALGORITHMS)],
)
def test_list_says_what_objective_means_and_it_is_so(capsys, algorithm, normalized):
    """The listing's objective line against the record: <nu0, V> or (1 - gamma) <nu0, V>."""
    status, out, _ = run(capsys, "list", "--json")
    assert status == 0
    meaning = json.loads(out)["algorithms"][algorithm]["objective"]
    assert bool(re.search(r"\(1 - gamma\) <nu0, V\*?>", meaning)) == normalized
    assert normalized or "<nu0, V>" in meaning
    horizon = ["--horizon", "20"] if ALGORITHMS[algorithm].finite_horizon else []
    status, out, err = run(capsys, "solve", algorithm, "gym:FrozenLake-v1", "--json", *horizon)
    assert status == 0, err
    record = json.loads(out)
    value = float(np.dot(envs.make("gym:FrozenLake-v1").nu0, record["V"]))
    factor = 1.0 - record["gamma"] if normalized else 1.0
    assert record["objective"] == pytest.approx(factor * value, rel=1e-9, abs=1e-12)
    status, out, _ = run(capsys, "list")
    assert f"objective: {meaning}" in out


# ----------------------------------------------------------------------------------------------
# Item 9 (the .npz part): a file that is not an MDP of real numbers is exit 2, never a cast.


def _chain_arrays() -> dict[str, np.ndarray]:
    mdp = envs.make("nchain:n=3")
    return {"r": mdp.r, "P": mdp.dense_P(), "nu0": mdp.nu0, "gamma": np.asarray(0.9)}


@pytest.mark.parametrize(
    ("change", "match"),
    [
        ({"P": np.full((3, 2, 3), "a")}, r"bad\.npz: P must hold real numbers; got dtype <U1"),
        ({"P": np.ones((3, 2, 3)) / 3 + 0j}, r"bad\.npz: P must hold real numbers; got complex"),
        ({"r": np.zeros((3, 2), dtype=np.complex128)}, r"bad\.npz: r must hold real numbers"),
        ({"r": np.full((3, 2), "1.0")}, r"bad\.npz: r must hold real numbers; got dtype <U3"),
        ({"nu0": np.array(["a", "b", "c"])}, r"bad\.npz: nu0 must hold real numbers"),
        ({"gamma": np.asarray("0.9")}, r"bad\.npz: gamma must be a real number in \[0, 1\]"),
        ({"gamma": np.asarray(0.9 + 0j)}, r"bad\.npz: gamma must be a real number"),
    ],
)
def test_npz_arrays_must_hold_real_numbers(tmp_path, capsys, change, match):
    path = tmp_path / "bad.npz"
    np.savez(path, **{**_chain_arrays(), **change})
    with pytest.raises(InvalidInputError, match=match):
        load_npz(path)
    status, out, err = run(capsys, "solve", "vi", str(path))
    assert status == 2 and out == "" and err.count("\n") == 1 and "internal error" not in err


def test_npz_csr_arrays_must_hold_real_numbers(tmp_path):
    mdp = envs.make("nchain:n=3")
    arrays = {"r": mdp.r, "P_data": mdp.P.data}
    arrays.update(P_indices=mdp.P.indices, P_indptr=mdp.P.indptr, P_shape=np.array(["6", "3"]))
    np.savez(tmp_path / "bad.npz", **arrays)
    with pytest.raises(InvalidInputError, match=r"P_shape must be integers \(S\*A, S\)"):
        load_npz(tmp_path / "bad.npz")
    arrays.update(P_shape=np.array(mdp.P.shape), P_data=mdp.P.data.astype(np.complex128))
    np.savez(tmp_path / "bad.npz", **arrays)
    with pytest.raises(InvalidInputError, match=r"bad\.npz: P_data must hold real numbers"):
        load_npz(tmp_path / "bad.npz")


def test_the_python_api_refuses_non_real_kernels():
    with pytest.raises(InvalidMDPError, match=r"P must hold real numbers; got dtype <U1"):
        TabularMDP(P=[[["a"]]], r=[[1.0]], gamma=0.5)
    with pytest.raises(InvalidMDPError, match=r"largest \|imaginary part\| 0\.5"):
        TabularMDP(P=np.array([[[1.0 + 0.5j]]]), r=[[1.0]], gamma=0.5)


def test_npz_with_a_dense_and_a_csr_kernel_is_refused(tmp_path):
    """The two forms could disagree (here they do): neither is picked silently."""
    other = envs.make("nchain:n=3,slip=0.5")
    arrays = {**_chain_arrays(), "P_data": other.P.data}
    arrays.update(P_indices=other.P.indices, P_indptr=other.P.indptr)
    np.savez(tmp_path / "both.npz", **arrays)
    with pytest.raises(InvalidInputError, match=r"holds P twice, dense as P and as the CSR"):
        load_npz(tmp_path / "both.npz")


def test_missing_gamma_and_nu0_are_noted_on_stderr(tmp_path, capsys):
    """The defaults stay (0.99, uniform) and the CLI says so; --gamma silences the gamma note."""
    arrays = _chain_arrays()
    del arrays["gamma"], arrays["nu0"]
    path = tmp_path / "bare.npz"
    np.savez(path, **arrays)
    assert missing_defaults(path) == OPTIONAL_DEFAULTS
    record_status, out, err = run(capsys, "solve", "vi", str(path), "--json")
    assert record_status == 0 and json.loads(out)["gamma"] == 0.99
    assert f"exactrl: note: {path} has no gamma; using gamma = 0.99 (pass --gamma" in err
    assert "has no nu0; using the uniform initial distribution (add nu0" in err
    status, out, err = run(capsys, "solve", "vi", str(path), "--gamma", "0.5")
    assert status == 0 and "no gamma" not in err and "no nu0" in err
    np.savez(path, **_chain_arrays())
    status, out, err = run(capsys, "solve", "vi", str(path))
    assert status == 0 and err == ""


@pytest.mark.parametrize("algorithm", ["qreps", "reps", "iql"])
def test_sample_at_gamma_one_names_a_command_that_runs(capsys, algorithm):
    """sample has no gamma = 1 form: the message's suggestion is a command that does run."""
    status, _, err = run(capsys, "sample", algorithm, "nchain", "--gamma", "1")
    assert status == 2 and err.count("\n") == 1 and "pass --gamma" in err
    suggested = re.search(r"`exactrl (solve \S+) ENV --gamma 1`", err).group(1).split()
    assert run(capsys, *suggested, "nchain", "--gamma", "1")[0] == 0
