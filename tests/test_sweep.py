"""Sweeps (exactrl/sweep.py, exactrl/cli_sweep.py): the file's validation, cells and their ids,
the command lines, rows against the CLI run by hand, resume, retry_failed, failed cells, train
cells' run folders and the exit statuses of ``exactrl sweep``.

Each row is checked against a second route: the same command line run through
``exactrl.cli.main`` by hand (written out in the test, not built by the sweep), its JSON record
compared leaf by leaf.
"""

from __future__ import annotations

import contextlib
import hashlib
import io
import itertools
import json
import os
import subprocess
import sys
import textwrap
from pathlib import Path

import pytest

from exactrl import cli
from exactrl.errors import InvalidInputError
from exactrl.sweep import Cell, execute_cell, load_sweep, parse_sweep, run_sweep
from exactrl.sweep_table import Table, drop_rows, read_table

ROOT = Path(__file__).resolve().parents[1]


def write(tmp_path: Path, text: str, name: str = "s.toml") -> Path:
    path = tmp_path / name
    path.write_text(textwrap.dedent(text))
    return path


def run_cli(argv: list[str]) -> tuple[int, str, str]:
    stdout, stderr = io.StringIO(), io.StringIO()
    with contextlib.redirect_stdout(stdout), contextlib.redirect_stderr(stderr):
        code = cli.main(argv)
    return code, stdout.getvalue(), stderr.getvalue()


def leaves(record: dict, prefix: str = "") -> dict:
    """The scalar leaves of a JSON record by dotted path (the test's own walk)."""
    out = {}
    for key, value in record.items():
        if isinstance(value, dict):
            out.update(leaves(value, f"{prefix}{key}."))
        elif not isinstance(value, list):
            out[prefix + key] = value
    return out


# ------------------------------------------------------------------------------- validation

BASE = 'command = "solve"\nalgorithm = "cql"\nenv = "lineworld"\n'

BAD_FILES = [
    (BASE + "colour = 1\n", r"^s\.toml: colour: unknown key or table; allowed: name, descr"),
    ('command = "slove"\nalgorithm = "vi"\nenv = "lineworld"\n', r"command: 'slove' is not a"),
    ('command = "solve"\nenv = "lineworld"\n', r"^s\.toml: algorithm: no algorithm given"),
    ('command = "solve"\nalgorithm = "foo"\nenv = "lineworld"\n', r"algorithm: 'foo' is not one"),
    (BASE + "[grid]\nalpah = 1.0\n", r"grid\.alpah: solve has no option --alpah; allowed: .*alpha"),
    (BASE + "[grid]\nseed = [0, 1]\n", r"grid\.seed: the seeds are given at the top level"),
    (BASE + "[grid]\njson = true\n", r"grid\.json: --json is set by the sweep"),
    (BASE + "[grid]\nout = 'x'\n", r"grid\.out: --out is set by the sweep"),
    (BASE + "[grid]\nresume = true\n", r"grid\.resume: --resume is set by the sweep"),
    (BASE + "[grid]\nstatus = 1\n", r"grid\.status: the name of a column of the results table"),
    (BASE + '[grid]\n"result.x" = 1\n', r"grid\.result\.x: the name of a column"),
    (BASE + "[grid]\nalpha = []\n", r"grid\.alpha: an empty list has no cells"),
    (BASE + "[grid]\nalpha = [[1.0]]\n", r"grid\.alpha: list \[1\.0\] is not a TOML scalar"),
    (BASE + "[grid]\nalpha = {a = 1}\n", r"grid\.alpha: dict .* is not a TOML scalar"),
    (BASE + "[grid]\nalpha = '0.5'\n", r"grid\.alpha: the string '0\.5' would read back"),
    (BASE + "[grid]\nalpha = 1.0\nalpha_ = 2\n", r"solve has no option --alpha-"),
    (BASE + "[grid]\nmax_iter = 1\nmax-iter = 2\n", r"grid\.max-iter: given twice"),
    (BASE + "seeds = -1\n", r"seeds: -1 seeds is no seed; allowed: a count"),
    (BASE + "seeds = [0, 1.5]\n", r"seeds: 1\.5 is not an integer >= 0"),
    (BASE + "seeds = [0, true]\n", r"seeds: True is not an integer >= 0"),
    (BASE + "seeds = [2, 2]\n", r"seeds: \[2, 2\] repeats a seed"),
    (BASE + "seeds = 5\n", r"seeds: no cell takes --seed \(solve is exact\); allowed: leave"),
    (BASE + "[grid]\nalpha = 1.0\n[report]\nlog_x = ['alhpa']\n", r"report\.log_x: 'alhpa' is"),
    (BASE + "[report]\nmetric = 'x'\n", r"s\.toml: report\.metric: "),
    (BASE + "[resources]\ncpus = 0\n", r"resources\.cpus: got 0; allowed: a number > 0"),
    (BASE + "[resources]\ngpus = -1\n", r"resources\.gpus: got -1; allowed: a number >= 0"),
    (BASE + "[resources]\ncpus = 'two'\n", r"resources\.cpus: got 'two'"),
    (BASE + "[resources]\nmemory = 2\n", r"resources\.memory: unknown key; allowed: cpus, gpus"),
    (BASE + "[grid]\ngamma = 0.9\n[[cases]]\ngamma = 0.5\n", r"cases\[0\]\.gamma: also given in"),
    (BASE + "[[cases]]\ntol = 1e-6\n[[cases]]\ntol = 1e-6\n", r"cells: the cell 'solve cql line"),
    (BASE + "[grid]\ngamma = 'high'\n", r"cell 'solve cql lineworld gamma=high'.*invalid float"),
    (BASE + "seeds = [", r"^s\.toml: not valid TOML"),
    (BASE + "[grid]\nalpha = [1, 1.0]\n", r"cells: the cell 'solve cql lineworld alpha=1\.0' is"),
    (BASE + "name = 'a/b'\n", r"name: 'a/b' cannot name a folder"),
]


@pytest.mark.parametrize(("text", "message"), BAD_FILES)
def test_a_bad_sweep_file_is_one_line_naming_the_key(text: str, message: str) -> None:
    with pytest.raises(InvalidInputError, match=message) as raised:
        parse_sweep(text, source="s.toml")
    assert "\n" not in str(raised.value)
    assert str(raised.value).startswith("s.toml: ")


def test_every_validation_message_lists_what_is_allowed() -> None:
    for text, _ in BAD_FILES:
        if "not valid TOML" in _ or "invalid float" in _:
            continue
        with pytest.raises(InvalidInputError) as raised:
            parse_sweep(text, source="s.toml")
        assert "; allowed: " in str(raised.value) or "given twice" in str(raised.value), text


# ---------------------------------------------------------------------------------- cells


def test_cell_id_is_the_sha256_of_the_canonical_json_written_by_hand() -> None:
    cell = Cell("sample", "qreps", "nchain", (("eta", 2.0), ("transitions", 100)), 3)
    text = (
        '{"algorithm":"qreps","command":"sample","env":"nchain",'
        '"params":{"eta":2.0,"transitions":100},"seed":3}'
    )
    assert cell.id == "c" + hashlib.sha256(text.encode()).hexdigest()[:16]
    solve = Cell("solve", "vi", "lineworld", (), None)
    text = '{"algorithm":"vi","command":"solve","env":"lineworld","params":{},"seed":null}'
    assert solve.id == "c" + hashlib.sha256(text.encode()).hexdigest()[:16]


def test_every_cell_id_is_a_string_the_table_gives_back() -> None:
    """A bare 16-hex-digit id reads as a number about 1 time in 700 ("24606e7892374128"): of
    these 5000 ids some would (P(none) ~ 0.1 %), and their rows would stop a sweep."""
    from exactrl.sweep_table import parse_value

    cells = [Cell("solve", "vi", "nchain", (("gamma", 0.5 + k * 1e-5),), None) for k in range(5000)]
    assert all(parse_value(c.id) == c.id and c.id[0].isalpha() for c in cells)
    assert len({c.id for c in cells}) == len(cells)


def test_cell_ids_are_deterministic_unique_and_ignore_order_and_resources() -> None:
    one = parse_sweep(
        BASE + "[grid]\nalpha = [0.1, 1.0, 10.0]\ngamma = [0.9, 0.99]\n[resources]\ncpus = 2\n"
    )
    two = parse_sweep(BASE + "[grid]\ngamma = [0.9, 0.99]\nalpha = [0.1, 1.0, 10.0]\n")
    ids = [cell.id for cell in one.cells]
    assert len(ids) == 6 and len(set(ids)) == 6
    assert ids == [cell.id for cell in parse_sweep(one.text).cells]  # same text, same ids
    assert sorted(ids) == sorted(cell.id for cell in two.cells)  # order and resources aside
    assert {cell.resources.cpus for cell in one.cells} == {2}
    # a changed value is another cell
    assert Cell("solve", "cql", "lineworld", (("alpha", 0.1),), None).id not in {
        Cell("solve", "cql", "lineworld", (("alpha", 0.2),), None).id,
        Cell("solve", "cql", "lineworld", (("alpha", 1),), None).id,  # an int is not a float
        Cell("sample", "cql", "lineworld", (("alpha", 0.1),), 0).id,
    }


def test_cells_are_cases_times_grid_times_seeds() -> None:
    sweep = parse_sweep(
        textwrap.dedent(
            """
            command = "sample"
            env = ["nchain", "lineworld"]
            seeds = [4, 7]
            [grid]
            gamma = [0.9, 0.95]
            [[cases]]
            algorithm = "qreps"
            transitions = [100, 1000, 10000]
            [[cases]]
            algorithm = ["iql", "cql"]
            steps = 50
            """
        )
    )
    expected = set()
    for env, gamma, transitions, seed in itertools.product(
        ["nchain", "lineworld"], [0.9, 0.95], [100, 1000, 10000], [4, 7]
    ):
        params = (("gamma", gamma), ("transitions", transitions))
        expected.add(("qreps", env, params, seed))
    for algorithm, env, gamma, seed in itertools.product(
        ["iql", "cql"], ["nchain", "lineworld"], [0.9, 0.95], [4, 7]
    ):
        expected.add((algorithm, env, (("gamma", gamma), ("steps", 50)), seed))
    got = [(c.algorithm, c.env, c.params, c.seed) for c in sweep.cells]
    assert len(got) == 2 * 2 * 3 * 2 + 2 * 2 * 2 * 2 == len(expected)
    assert set(got) == expected
    assert {c.command for c in sweep.cells} == {"sample"}
    assert sweep.parameters == ("gamma", "transitions", "steps")


def test_an_int_given_to_a_float_option_is_a_float() -> None:
    (cell,) = parse_sweep(BASE + "[grid]\nalpha = 1\nmax_iter = 50\n").cells
    assert cell.params == (("alpha", 1.0), ("max_iter", 50))
    assert isinstance(cell.params[0][1], float) and isinstance(cell.params[1][1], int)
    assert cell.id == parse_sweep(BASE + "[grid]\nalpha = 1.0\nmax-iter = 50\n").cells[0].id


def test_solve_cells_are_not_repeated_over_seeds() -> None:
    sweep = parse_sweep(
        textwrap.dedent(
            """
            env = "nchain"
            algorithm = "qreps"
            seeds = 5
            [grid]
            gamma = [0.9, 0.99]
            [[cases]]
            command = "solve"
            [[cases]]
            command = "sample"
            transitions = 200
            """
        )
    )
    solves = [c for c in sweep.cells if c.command == "solve"]
    samples = [c for c in sweep.cells if c.command == "sample"]
    assert len(solves) == 2 and {c.seed for c in solves} == {None}
    assert len(samples) == 10 and sorted({c.seed for c in samples}) == [0, 1, 2, 3, 4]
    assert all("--seed" not in c.argv("d") for c in solves)


def test_argv_is_the_command_line_the_cli_takes(tmp_path: Path) -> None:
    cell = Cell("sample", "iql", "lineworld", (("gamma", 0.9), ("steps", 200)), 3)
    assert cell.argv(tmp_path) == [
        "sample", "iql", "lineworld", "--gamma", "0.9", "--steps", "200", "--seed", "3", "--json",
    ]  # fmt: skip
    train = Cell("train", "qreps", "nchain", (("simultaneous", True), ("steps", 5)), 0)
    argv = train.argv(tmp_path)
    run_dir = str(tmp_path / "runs" / train.id)
    assert argv == [
        "train", "qreps", "nchain", "--simultaneous", "true", "--steps", "5", "--seed", "0",
        "--json", "--out", run_dir,
    ]  # fmt: skip
    parsed = cli._build_parser(argv).parse_args(argv)
    assert parsed.simultaneous is True and parsed.steps == 5 and parsed.run_dir == run_dir


def test_a_bool_goes_to_a_store_true_option_as_its_presence(monkeypatch) -> None:
    import exactrl.sweep as sweep

    monkeypatch.setattr(sweep, "_flag_options", lambda command: frozenset({"verbose"}))
    on = Cell("solve", "vi", "lineworld", (("verbose", True),), None)
    off = Cell("solve", "vi", "lineworld", (("verbose", False),), None)
    assert on.argv("d") == ["solve", "vi", "lineworld", "--verbose", "--json"]
    assert off.argv("d") == ["solve", "vi", "lineworld", "--json"]


def test_a_row_is_what_the_cli_gives_by_hand(tmp_path: Path) -> None:
    cell = Cell("sample", "iql", "nchain", (("gamma", 0.9), ("steps", 200)), 3)
    row = execute_cell(cell, tmp_path)
    code, stdout, _ = run_cli(
        ["sample", "iql", "nchain", "--gamma", "0.9", "--steps", "200", "--seed", "3", "--json"]
    )
    assert code == 0 and row["status"] == "ok" and row["exit_code"] == 0 and row["error"] is None
    expected = {f"result.{k}": v for k, v in leaves(json.loads(stdout)).items()}
    got = {k: v for k, v in row.items() if k.startswith("result.")}
    assert set(got) == set(expected)
    timing = {"result.time_s"}
    assert {k: got[k] for k in got if k not in timing} == {
        k: expected[k] for k in expected if k not in timing
    }
    # the seed reaches the command: seed 0 gives another answer
    code, stdout0, _ = run_cli(
        ["sample", "iql", "nchain", "--gamma", "0.9", "--steps", "200", "--json"]
    )
    assert json.loads(stdout0)["distance_to_exact"] != row["result.distance_to_exact"]
    head = ["cell_id", "command", "algorithm", "env", "gamma", "steps", "seed", "status"]
    assert list(row)[: len(head)] == head
    tail = ["exit_code", "error", "attempts", "time_s", "host", "finished_at", "version"]
    assert list(row)[len(head) : len(head) + len(tail)] == tail
    assert (row["seed"], row["gamma"], row["steps"], row["attempts"]) == (3, 0.9, 200, 1)
    assert not os.listdir(tmp_path / "running")  # removed at the end
    assert (tmp_path / "attempts" / cell.id).read_text().count("\n") == 1


def test_a_cell_that_fails_at_run_time_is_a_failed_row_with_its_error_line(tmp_path) -> None:
    cell = Cell("solve", "cql", "nchain:n=-3", (), None)
    row = execute_cell(cell, tmp_path)
    code, _, stderr = run_cli(["solve", "cql", "nchain:n=-3", "--json"])
    assert code == 2 and stderr.count("\n") == 1
    assert row["status"] == "failed" and row["exit_code"] == 2
    assert row["error"] == stderr.strip() and "n must be an integer >= 2" in row["error"]
    assert not any(k.startswith("result.") for k in row)


# ------------------------------------------------------------------------------ run_sweep

SOLVES = """
name = "solves"
command = "solve"
algorithm = ["vi", "cql"]
env = "lineworld"
[grid]
gamma = [0.9, 0.99]
"""


def test_a_sweep_run_twice_appends_nothing_the_second_time(tmp_path: Path) -> None:
    path, out = write(tmp_path, SOLVES), tmp_path / "out"
    counts = run_sweep(path, out, jobs=2, progress=False)
    assert (counts["ran"], counts["ok"], counts["failed"], counts["skipped"]) == (4, 4, 0, 0)
    table = (out / "results.csv").read_bytes()
    rows = read_table(out / "results.csv")
    assert sorted(r["cell_id"] for r in rows) == sorted(c.id for c in load_sweep(path).cells)
    assert (out / "sweep.toml").read_text() == path.read_text()
    for row in rows:  # each against the CLI by hand
        code, stdout, _ = run_cli(["solve", row["algorithm"], "lineworld", "--gamma",
                                   repr(row["gamma"]), "--json"])  # fmt: skip
        assert code == 0 and row["result.objective"] == json.loads(stdout)["objective"]
    again = run_sweep(path, out, jobs=2, progress=False)
    assert (again["ran"], again["skipped"], again["done"]) == (0, 4, 4)
    assert (out / "results.csv").read_bytes() == table


def test_a_sweep_whose_table_holds_some_rows_runs_only_the_rest(tmp_path: Path) -> None:
    out = tmp_path / "out"
    small = write(tmp_path, SOLVES.replace("[0.9, 0.99]", "0.9"), "small.toml")
    run_sweep(small, out, jobs=1, progress=False)
    first = read_table(out / "results.csv")
    assert len(first) == 2
    counts = run_sweep(write(tmp_path, SOLVES), out, jobs=2, progress=False)
    assert (counts["ran"], counts["skipped"]) == (2, 2)
    rows = read_table(out / "results.csv")
    assert rows[:2] == first  # kept as they were
    assert sorted(r["gamma"] for r in rows[2:]) == [0.99, 0.99]
    assert len({r["cell_id"] for r in rows}) == 4


def test_retry_failed_runs_the_failed_cells_again(tmp_path: Path) -> None:
    mdp = tmp_path / "later.npz"
    path = write(tmp_path, f'command = "solve"\nalgorithm = "vi"\nenv = ["lineworld", "{mdp}"]\n')
    out = tmp_path / "out"
    counts = run_sweep(path, out, jobs=2, progress=False)
    assert (counts["ok"], counts["failed"]) == (1, 1)
    (bad,) = [r for r in read_table(out / "results.csv") if r["status"] == "failed"]
    assert bad["env"] == str(mdp) and bad["exit_code"] == 2 and "later.npz" in bad["error"]
    assert run_sweep(path, out, progress=False)["ran"] == 0  # a failed row is a result
    assert run_cli(["export", "lineworld", str(mdp)])[0] == 0  # the file exists now
    counts = run_sweep(path, out, retry_failed=True, progress=False)
    assert (counts["ran"], counts["ok"], counts["skipped"]) == (1, 1, 1)
    rows = read_table(out / "results.csv")
    assert len(rows) == 2 and {r["status"] for r in rows} == {"ok"}
    (retried,) = [r for r in rows if r["env"] == str(mdp)]
    assert retried["attempts"] == 2 and retried["cell_id"] == bad["cell_id"]
    lineworld = next(r for r in rows if r["env"] == "lineworld")
    assert retried["result.objective"] == lineworld["result.objective"]  # the same MDP


def test_a_failed_cell_leaves_the_other_rows_fine(tmp_path: Path) -> None:
    path = write(
        tmp_path,
        'command = "solve"\nalgorithm = "vi"\nenv = ["nchain", "nchain:n=1", "lineworld"]\n',
    )
    counts = run_sweep(path, tmp_path / "out", jobs=2, progress=False)
    assert (counts["ok"], counts["failed"]) == (2, 1)
    rows = {r["env"]: r for r in read_table(tmp_path / "out" / "results.csv")}
    assert rows["nchain:n=1"]["status"] == "failed"
    assert rows["nchain:n=1"]["error"].startswith("exactrl: error: nchain: n must be")
    for env in ("nchain", "lineworld"):
        _, stdout, _ = run_cli(["solve", "vi", env, "--json"])
        assert rows[env]["status"] == "ok"
        assert rows[env]["result.objective"] == json.loads(stdout)["objective"]


TRAIN = """
command = "train"
algorithm = "iql"
env = "nchain"
seeds = [0, 1]
[grid]
steps = 20
checkpoint_every = 10
"""


def test_train_cells_get_their_own_run_folder_and_resume(tmp_path: Path) -> None:
    """In this process (torch is imported once): the workers run exactly ``execute_cell``; a
    train cell through the engine is in tests/test_sweep_faults.py."""
    torch = pytest.importorskip("torch")
    threads = torch.get_num_threads()
    out = tmp_path / "out"
    cells = load_sweep(write(tmp_path, TRAIN)).cells
    assert len(cells) == 2 and all("--resume" not in cell.argv(out) for cell in cells)
    try:
        rows = {cell.id: execute_cell(cell, out) for cell in cells}
        for cell in cells:
            run = out / "runs" / cell.id
            row = rows[cell.id]
            assert row["status"] == "ok", row["error"]
            summary = json.loads((run / "summary.json").read_text())
            assert row["result.out"] == str(run) and row["result.resumed_from"] == 0
            assert row["result.policy_value"] == summary["policy_value"]
            assert json.loads((run / "config.json").read_text())["config"]["seed"] == cell.seed
            assert cell.argv(out)[-3:] == ["--out", str(run), "--resume"]
        # a train cell run again continues its run folder from its checkpoint
        again = execute_cell(cells[0], out)
    finally:
        torch.set_num_threads(threads)
    assert again["status"] == "ok", again["error"]
    assert again["result.resumed_from"] == 20 and again["attempts"] == 2
    assert again["result.policy_value"] == rows[cells[0].id]["result.policy_value"]


def test_retry_failed_starts_a_failed_train_cell_afresh(tmp_path: Path) -> None:
    """Its old run folder is moved aside, not resumed (the failure may have been the code's)."""
    pytest.importorskip("torch")
    path, out = write(tmp_path, TRAIN.replace("seeds = [0, 1]", "seeds = [0]")), tmp_path / "out"
    (cell,) = load_sweep(path).cells
    assert run_sweep(path, out, jobs=1, progress=False)["ok"] == 1
    (row,) = read_table(out / "results.csv")
    drop_rows(out / "results.csv", {cell.id})
    Table(out / "results.csv").append({**row, "status": "failed", "error": "it broke"})
    assert run_sweep(path, out, retry_failed=True, jobs=1, progress=False)["ok"] == 1
    (again,) = read_table(out / "results.csv")
    assert again["status"] == "ok" and again["result.resumed_from"] == 0
    assert (out / "runs" / (cell.id + ".failed") / "config.json").exists()
    assert again["result.policy_value"] == row["result.policy_value"]


# ------------------------------------------------------------------------------------ CLI


def test_cli_exit_statuses_and_summary_line(tmp_path: Path, monkeypatch) -> None:
    monkeypatch.chdir(tmp_path)
    ok = write(tmp_path, SOLVES.replace("[0.9, 0.99]", "0.9"))
    code, stdout, stderr = run_cli(["sweep", str(ok), "--quiet", "--jobs", "2"])
    assert code == 0 and stderr == ""
    assert stdout.startswith("sweep solves: 2 ok, 0 failed, 0 skipped of 2 cells in ")
    assert os.path.join("sweeps", "solves", "results.csv") in stdout  # the default --out
    assert "exactrl sweep report sweeps/solves" in stdout
    code, stdout, _ = run_cli(["sweep", str(ok), "--quiet", "--json"])
    assert code == 0 and json.loads(stdout)["skipped"] == 2

    bad_cell = write(tmp_path, 'command = "solve"\nalgorithm = "vi"\nenv = "nchain:n=0"\n', "f")
    code, stdout, _ = run_cli(["sweep", str(bad_cell), "--out", "fo", "--quiet"])
    assert code == 1 and "0 ok, 1 failed" in stdout and "--retry-failed" in stdout
    code, stdout, _ = run_cli(["sweep", str(bad_cell), "--out", "fo", "--quiet"])
    assert code == 1 and "1 skipped (1 failed)" in stdout  # a kept failed row still counts


@pytest.mark.parametrize(
    ("args", "message"),
    [
        (["missing.toml"], r"missing\.toml: cannot read the sweep file"),
        (["BAD", "--engine", "spark"], r"--engine must be local or ray; got 'spark'"),
        (["BAD", "--jobs", "0"], r"--jobs must be an integer >= 1; got 0"),
        (["BAD", "--retries", "-1"], r"--retries must be an integer >= 0; got -1"),
        (["BAD", "--address", "x:1"], r"--address is for --engine ray"),
        (["BAD", "--jobs", "two"], r"argument --jobs: invalid int value: 'two'"),
        (["FILE"], r"s\.toml: grid\.alpah: solve has no option --alpah; allowed: "),
    ],
)
def test_cli_bad_input_is_one_line_exit_2(tmp_path: Path, monkeypatch, args, message) -> None:
    monkeypatch.chdir(tmp_path)
    write(tmp_path, BASE + "[grid]\nalpah = 1\n")
    write(tmp_path, BASE, "BAD")
    args = [{"FILE": "s.toml"}.get(a, a) for a in args]
    code, stdout, stderr = run_cli(["sweep", *args, "--quiet", "--out", "o"])
    assert code == 2 and stdout == ""
    assert stderr.count("\n") == 1 and stderr.startswith("exactrl: error: ")
    assert "Traceback" not in stderr
    import re

    assert re.search(message, stderr), stderr


def test_cli_ray_engine_without_ray_is_one_line(tmp_path: Path, monkeypatch) -> None:
    import importlib.util

    find_spec = importlib.util.find_spec
    monkeypatch.setattr(
        importlib.util, "find_spec", lambda name, *a: None if name == "ray" else find_spec(name, *a)
    )
    path = write(tmp_path, BASE)
    code, _, stderr = run_cli(["sweep", str(path), "--engine", "ray", "--out", str(tmp_path)])
    assert code == 2
    assert stderr == "exactrl: error: the ray engine needs ray: pip install -e '.[ray]'\n"
    assert not (tmp_path / "results.csv").exists()


def test_cli_report_without_its_module_is_one_line(tmp_path: Path, monkeypatch) -> None:
    import exactrl

    monkeypatch.setitem(sys.modules, "exactrl.sweep_report", None)
    monkeypatch.delattr(exactrl, "sweep_report", raising=False)  # imported by another test
    code, _, stderr = run_cli(["sweep", "report", str(tmp_path)])
    assert code == 2 and stderr.count("\n") == 1
    assert "exactrl sweep report needs exactrl/sweep_report.py" in stderr


def test_a_local_solve_sweep_imports_neither_torch_ray_nor_matplotlib(tmp_path: Path) -> None:
    path = write(tmp_path, SOLVES.replace("[0.9, 0.99]", "0.9"))
    code = (
        "import sys; from exactrl.cli import main; "
        f"status = main(['sweep', {str(path)!r}, '--out', {str(tmp_path / 'o')!r}, '--quiet']); "
        "heavy = sorted(m for m in ('torch', 'ray', 'matplotlib') if m in sys.modules); "
        "print(status, heavy)"
    )
    result = subprocess.run(
        [sys.executable, "-c", code], cwd=ROOT, capture_output=True, text=True, timeout=120
    )
    assert result.stdout.splitlines()[-1] == "0 []", result.stderr


def test_the_ray_engine_is_called_with_the_shared_signature(tmp_path: Path, monkeypatch) -> None:
    """A stand-in ``exactrl.sweep_ray`` records its call and runs the cells in this process."""
    import importlib.machinery
    import importlib.util
    import types

    calls = []

    def run_ray(cells, out_dir, *, retries, on_row, jobs=None, address=None):
        calls.append((list(cells), out_dir, retries, jobs, address))
        for cell in cells:
            on_row(execute_cell(cell, out_dir))

    module = types.ModuleType("exactrl.sweep_ray")
    module.run_ray = run_ray
    monkeypatch.setitem(sys.modules, "exactrl.sweep_ray", module)
    find_spec = importlib.util.find_spec
    ray_spec = importlib.machinery.ModuleSpec("ray", None)
    monkeypatch.setattr(
        importlib.util, "find_spec", lambda n, *a: ray_spec if n == "ray" else find_spec(n, *a)
    )
    path, out = write(tmp_path, SOLVES), tmp_path / "out"
    counts = run_sweep(path, out, engine="ray", jobs=3, address="auto", retries=1, progress=False)
    ((cells, out_dir, retries, jobs, address),) = calls
    assert [c.id for c in cells] == [c.id for c in load_sweep(path).cells]
    assert (out_dir, retries, jobs, address) == (str(out), 1, 3, "auto")
    assert counts["ok"] == 4 and len(read_table(out / "results.csv")) == 4


def test_progress_is_a_line_per_5_percent_off_a_tty_and_redrawn_on_one() -> None:
    from exactrl.sweep import _ProgressBar

    stream = io.StringIO()
    bar = _ProgressBar(40, stream)
    for k in range(40):
        bar.update(ok=k != 7)
    lines = stream.getvalue().splitlines()
    assert len(lines) == 20 and "\r" not in stream.getvalue()
    assert lines[0].startswith("[#") and " 2/40 cells, 0 failed, " in lines[0]
    assert " 40/40 cells, 1 failed, " in lines[-1] and "#" * _ProgressBar.WIDTH in lines[-1]

    class Terminal(io.StringIO):
        def isatty(self) -> bool:
            return True

    terminal = Terminal()
    bar = _ProgressBar(3, terminal)
    for _ in range(3):
        bar.update(ok=True)
    bar.close()
    text = terminal.getvalue()
    assert text.count("\r") == 3 and text.endswith(" left\n") and text.count("\n") == 1
    quiet = _ProgressBar(3, None)
    quiet.update(ok=True)  # no stream: nothing drawn, nothing raised


@pytest.mark.skipif(sys.platform == "win32", reason="the folder lock is fcntl's")
def test_a_second_sweep_in_the_same_folder_is_refused(tmp_path: Path) -> None:
    import fcntl

    path, out = write(tmp_path, SOLVES), tmp_path / "out"
    out.mkdir()
    with open(out / "lock", "w") as held:
        held.write("4242")
        held.flush()
        fcntl.flock(held.fileno(), fcntl.LOCK_EX | fcntl.LOCK_NB)
        with pytest.raises(InvalidInputError, match=r"another exactrl sweep is running in this "
                           r"folder \(pid 4242\); wait for it"):  # fmt: skip
            run_sweep(path, out, progress=False)
    assert not (out / "results.csv").exists()
    assert run_sweep(path, out, jobs=2, progress=False)["ok"] == 4  # released: it runs
