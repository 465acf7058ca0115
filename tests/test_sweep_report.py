"""The sweep report (exactrl/sweep_report.py) on tables built by hand: every expected number is
computed here from the same values by numpy / scipy, or known in closed form (the exact
Mann-Whitney U p-value of two separated samples of 5, 2/C(10, 5) = 2/252)."""

from __future__ import annotations

import argparse
import io
import itertools
import json
import math
import os
import subprocess
import sys

import numpy as np
import pytest
from scipy.stats import mannwhitneyu

from exactrl.errors import InvalidInputError
from exactrl.sweep_report import (
    EXACT_SPLITS,
    HEADLINE,
    check_report_config,
    draw_figure,
    figure_lines,
    format_report,
    main_report,
    mann_whitney_u,
    report,
    report_json,
)
from exactrl.sweep_table import Table

#: The smallest two-sided exact p of 5 against 5 values: both orders of complete separation.
P_SEPARATED_5_5 = 2 / math.comb(10, 5)


def _row(cell_id, command, algorithm, env, params, seed, results=None, status="ok"):
    """A row as a sweep writes it (columns in the order exactrl.sweep writes them)."""
    row = {"cell_id": cell_id, "command": command, "algorithm": algorithm, "env": env}
    row.update(params)
    row.update(
        {
            "seed": seed,
            "status": status,
            "exit_code": 0 if status == "ok" else 1,
            "error": None if status == "ok" else "exactrl: error: something went wrong",
            "attempts": 1,
            "time_s": 0.25,
            "host": "node0",
            "finished_at": "2026-12-17T12:00:00+00:00",
        }
    )
    if status == "ok":
        row.update({f"result.{k}": v for k, v in (results or {}).items()})
    return row


def _write(directory, rows, toml=None):
    table = Table(os.path.join(directory, "results.csv"))
    for row in rows:
        table.append(row)
    if toml is not None:
        with open(os.path.join(directory, "sweep.toml"), "w") as f:
            f.write(toml)
    return str(directory)


@pytest.fixture
def sampled(tmp_path):
    """Sampled Q-REPS on nchain over transitions (2 values) x eta (1 value) x 5 seeds; one failed
    cell at N = 100; the exact objective in result.exact.objective as `exactrl sample` writes it."""
    rng = np.random.default_rng(7)
    values, rows = {}, []
    for n in (100, 1000):
        for seed in range(5):
            if n == 100 and seed == 3:
                rows.append(
                    _row(
                        f"f{seed}",
                        "sample",
                        "qreps",
                        "nchain",
                        {"transitions": n, "eta": 10.0},
                        seed,
                        status="failed",
                    )
                )
                continue
            objective = float(rng.normal(3.0 + 10.0 / n, 1.0 / math.sqrt(n)))
            distance = float(rng.uniform(0, 10.0 / math.sqrt(n)))
            values.setdefault(n, []).append((objective, distance))
            rows.append(
                _row(
                    f"c{n}-{seed}",
                    "sample",
                    "qreps",
                    "nchain",
                    {"transitions": n, "eta": 10.0},
                    seed,
                    {
                        "objective": objective,
                        "distance_to_exact": distance,
                        "exact.objective": 3.354519583635523,
                        "solver": "minmax-q-reps/eg",
                        "certificate.num_transitions": float(n),
                    },
                )
            )
    toml = '[report]\nmetrics = ["result.objective", "result.distance_to_exact"]\n'
    return _write(tmp_path, rows, toml), values


def test_groups_are_mean_and_population_std_over_seeds_failed_rows_counted(sampled):
    directory, values = sampled
    result = report(directory, figures=os.path.join(directory, "figs"))
    assert result.metrics == ("result.objective", "result.distance_to_exact")
    assert [g.get("transitions") for g in result.groups] == [100, 1000]
    assert result.parameters == ("transitions", "eta")
    assert (result.rows, result.ok, result.failed) == (10, 9, 1)
    for group in result.groups:
        n = group.get("transitions")
        objective, distance = np.array(values[n]).T
        assert group.seeds == (0, 1, 2, 3, 4)  # the failed seed is a member of its group
        assert group.failed == (1 if n == 100 else 0)
        assert group.ok == len(objective) == (4 if n == 100 else 5)
        s = group.metrics["result.objective"]
        assert s.count == len(objective) and s.failed == group.failed
        assert s.mean == pytest.approx(np.mean(objective), abs=1e-15)
        assert s.std == pytest.approx(np.std(objective, ddof=0), abs=1e-15)
        assert s.std != pytest.approx(np.std(objective, ddof=1), abs=1e-6)  # population std
        assert s.exact == 3.354519583635523
        d = group.metrics["result.distance_to_exact"]
        assert d.mean == pytest.approx(np.mean(distance), abs=1e-15)
        assert d.std == pytest.approx(np.std(distance), abs=1e-15)
        assert d.exact is None  # no result.exact.distance_to_exact column


def test_one_group_per_combination_seeds_pooled(tmp_path):
    """Two algorithms x two alphas x 3 seeds: four groups of three, seeds never a key."""
    rows = [
        _row(f"{a}{x}{s}", "sample", a, "nchain", {"alpha": x}, s, {"objective": 10 * x + s})
        for a in ("qreps", "reps")
        for x in (1.0, 2.0)
        for s in (2, 0, 1)
    ]
    result = report(_write(tmp_path, rows), metrics=["result.objective"])
    keys = [(g.get("algorithm"), g.get("alpha")) for g in result.groups]
    assert keys == [("qreps", 1.0), ("qreps", 2.0), ("reps", 1.0), ("reps", 2.0)]
    for group in result.groups:
        assert group.seeds == (0, 1, 2)
        expected = [10 * group.get("alpha") + s for s in (0, 1, 2)]
        assert group.values["result.objective"] == tuple(expected)
        assert group.metrics["result.objective"].mean == pytest.approx(np.mean(expected))


def test_mann_whitney_u_against_scipy_separated_and_identical(tmp_path):
    rng = np.random.default_rng(3)
    mixed = {"iql": rng.normal(0, 1, 5), "cql": rng.normal(0.5, 1, 6)}
    separated = {"iql": [1.0, 2.0, 3.0, 4.0, 5.0], "cql": [6.0, 7.0, 8.0, 9.0, 10.0]}
    identical = {"iql": [4.0] * 5, "cql": [4.0] * 5}
    rows = []
    for dataset, samples in (("mixed", mixed), ("separated", separated), ("same", identical)):
        for algorithm, sample in samples.items():
            for seed, value in enumerate(sample):
                rows.append(
                    _row(
                        f"{dataset}-{algorithm}-{seed}",
                        "train",
                        algorithm,
                        "cartpole",
                        {"dataset": f"cartpole:{dataset}"},
                        seed,
                        {"return": float(value)},
                    )
                )
    result = report(_write(tmp_path, rows))
    assert result.metrics == ("result.return",)  # train's headline without normalized_return
    tests = {dict(c.context)["dataset"]: c for c in result.comparisons}
    assert len(result.comparisons) == 3
    for dataset, samples in (("mixed", mixed), ("separated", separated), ("same", identical)):
        c = tests[f"cartpole:{dataset}"]
        assert (c.compare, c.a, c.b, c.metric) == ("algorithm", "cql", "iql", "result.return")
        assert (c.n_a, c.n_b) == (len(samples["cql"]), len(samples["iql"]))
        expected = mannwhitneyu(
            samples["cql"], samples["iql"], alternative="two-sided", method="exact"
        )
        assert c.method == "exact"
        assert c.u == pytest.approx(float(expected.statistic), abs=1e-12)
        assert c.p == pytest.approx(float(expected.pvalue), abs=1e-12)
    assert tests["cartpole:separated"].p == pytest.approx(P_SEPARATED_5_5, abs=1e-12)
    assert tests["cartpole:separated"].u == 25.0  # every cql value above every iql value
    assert tests["cartpole:same"].p == 1.0
    assert 0.01 < tests["cartpole:mixed"].p < 1.0


def test_mann_whitney_u_compare_key_and_single_values(tmp_path):
    """[report] compare = a parameter; exact solves (one value per group) are not tested."""
    rows = [
        _row(
            f"s{a}",
            "solve",
            "cql",
            "lineworld",
            {"alpha": a, "lr": None},
            None,
            {"objective": -a, "policy_value": 1.0},
        )
        for a in (0.1, 1.0)
    ]
    rows += [
        _row(
            f"t{lr}{s}",
            "train",
            "iql",
            "nchain",
            {"alpha": None, "lr": lr},
            s,
            {"policy_value": lr * 100 + s},
        )
        for lr in (0.01, 0.1)
        for s in range(3)
    ]
    result = report(_write(tmp_path, rows, '[report]\ncompare = "lr"\n'), metrics=["policy_value"])
    assert result.metrics == ("result.policy_value",)  # "policy_value" read as its result column
    assert [(c.a, c.b) for c in result.comparisons] == [(0.01, 0.1)]
    expected = mannwhitneyu([1.0, 2.0, 3.0], [10.0, 11.0, 12.0], alternative="two-sided")
    assert result.comparisons[0].p == pytest.approx(expected.pvalue, abs=1e-12)


def test_a_figure_per_swept_parameter_with_band_and_exact_line(sampled):
    directory, values = sampled
    result = report(directory)
    path = os.path.join(directory, "figures", "transitions.png")
    assert result.figures == {"transitions": path}  # eta has one value: no figure
    assert not os.path.exists(os.path.join(directory, "figures", "eta.png"))
    with open(path, "rb") as f:
        assert f.read(8) == b"\x89PNG\r\n\x1a\n"
    figure = draw_figure(result, "transitions")
    objective_ax, distance_ax = figure.axes
    assert objective_ax.get_xlabel() == "transitions"
    mean = [np.mean(np.array(values[n])[:, 0]) for n in (100, 1000)]
    std = [np.std(np.array(values[n])[:, 0]) for n in (100, 1000)]
    data, exact = objective_ax.get_lines()
    assert data.get_xdata().tolist() == [100.0, 1000.0]
    np.testing.assert_allclose(data.get_ydata(), mean, rtol=0, atol=1e-14)
    assert exact.get_linestyle() == "--" and exact.get_label() == "exact"
    assert exact.get_xdata().tolist() == [100.0, 1000.0]
    assert exact.get_ydata().tolist() == [3.354519583635523] * 2
    (band,) = objective_ax.collections  # the ± std band: its outline spans mean - std .. mean + std
    vertices = band.get_paths()[0].vertices
    for x, m, s in zip((100.0, 1000.0), mean, std, strict=True):
        ys = vertices[np.isclose(vertices[:, 0], x), 1]
        assert ys.min() == pytest.approx(m - s, abs=1e-12)
        assert ys.max() == pytest.approx(m + s, abs=1e-12)
    assert [line.get_linestyle() for line in distance_ax.get_lines()] == ["-"]  # no exact there
    assert objective_ax.get_xscale() == "linear"
    assert "over up to 5 seeds" in objective_ax.get_title()
    first = figure_lines(result, "transitions")[0]
    assert (first.metric, first.count) == ("result.objective", (4, 5))


def test_exact_line_from_solve_rows_and_log_axis(tmp_path):
    """Train cells over alpha with 3 seeds, the exact solve at each alpha: one line, the solves
    its dashed exact answer (and not a line of their own); [report] log_x gives a log axis."""
    exact = {0.1: 9.5, 1.0: 7.25, 10.0: -1.0}
    rows = [
        _row(
            f"s{a}",
            "solve",
            "cql",
            "lineworld",
            {"alpha": a, "steps": None},
            None,
            {"objective": 0.0, "policy_value": v},
        )
        for a, v in exact.items()
    ]
    rows += [
        _row(
            f"t{a}{s}",
            "train",
            "cql",
            "lineworld",
            {"alpha": a, "steps": 200},
            s,
            {"policy_value": v - 0.5 * s},
        )
        for a, v in exact.items()
        for s in range(3)
    ]
    directory = _write(tmp_path, rows, '[report]\nlog_x = ["alpha"]\n')
    result = report(directory, metrics=["result.policy_value"])
    (line,) = figure_lines(result, "alpha")
    assert dict(line.key)["command"] == "train"
    assert line.x == (0.1, 1.0, 10.0) and line.exact_x == line.x
    assert line.exact == tuple(exact.values())
    assert line.mean == pytest.approx([v - 0.5 for v in exact.values()], abs=1e-12)
    assert line.std == pytest.approx([np.std([0.0, 0.5, 1.0])] * 3, abs=1e-12)
    (ax,) = draw_figure(result, "alpha").axes
    assert ax.get_xscale() == "log"
    dashed = [ln for ln in ax.get_lines() if ln.get_linestyle() == "--"]
    assert [ln.get_ydata().tolist() for ln in dashed] == [list(exact.values())]
    assert len(ax.get_lines()) == 2  # the train line and its exact answer
    assert os.path.exists(result.figures["alpha"])


def test_exact_solve_sweep_alone_is_its_own_line(tmp_path):
    rows = [
        _row(
            f"s{a}",
            "solve",
            "cql",
            "lineworld",
            {"alpha": a},
            None,
            {"objective": -a, "policy_value": 2 * a},
        )
        for a in (0.01, 0.1, 1.0)
    ]
    result = report(_write(tmp_path, rows))
    assert result.metrics == HEADLINE["solve"]
    assert result.comparisons == ()
    lines = figure_lines(result, "alpha")
    assert [(ln.metric, ln.mean, ln.std, ln.count, ln.exact) for ln in lines] == [
        ("result.objective", (-0.01, -0.1, -1.0), (0.0, 0.0, 0.0), (1, 1, 1), ()),
        ("result.policy_value", (0.02, 0.2, 2.0), (0.0, 0.0, 0.0), (1, 1, 1), ()),
    ]
    text = format_report(result)
    assert "| cql | 0.01 | 1 | 0 | -0.01 | 0.02 |" in text  # one value: no "± 0"
    assert "no Mann-Whitney U test: algorithm takes one value" in text


def test_headline_metrics_per_command(tmp_path):
    rows = [
        _row("a", "crosscheck", "iql", "nchain", {}, 0, {"max_abs_error": 1e-4, "steps": 2000}),
        _row("b", "train", "iql", "cartpole", {}, 0, {"normalized_return": 2.5, "return": 34.0}),
        _row("c", "train", "iql", "nchain", {}, 0, {"policy_value": 15.5}),
    ]
    result = report(_write(tmp_path, rows))
    assert result.metrics == ("result.max_abs_error", "result.normalized_return")
    assert result.figures == {}


def test_one_line_errors(tmp_path, sampled):
    with pytest.raises(InvalidInputError, match=r"no results table in .*results\.csv does not"):
        report(tmp_path / "nothing-here")
    directory, _ = sampled
    with pytest.raises(InvalidInputError) as error:
        report(directory, metrics=["result.objectiv"])
    message = str(error.value)
    assert "\n" not in message
    assert message.startswith("--metric: 'result.objectiv' is not a column of the table; valid: ")
    assert "result.objective, result.distance_to_exact, result.exact.objective" in message
    assert "result.solver" not in message  # a string column is not a metric
    with pytest.raises(InvalidInputError, match=r"'result.solver' holds no numbers; valid: "):
        report(directory, metrics=["result.solver"])
    toml = os.path.join(directory, "sweep.toml")
    for text, match in (
        ('[report]\nmetric = ["x"]\n', r"sweep.toml: report.metric: unknown key; allowed: metrics"),
        ('[report]\nmetrics = ["x"]\n', r"report.metrics: 'x' is not a column"),
        (
            '[report]\ncompare = "seed"\n',
            r"report.compare: 'seed' is not a key .* algorithm, env, eta, transitions$",
        ),
        (
            '[report]\nlog_x = ["gamma"]\n',
            r"log_x: 'gamma' is not a parameter of the sweep; allowed: eta, transitions$",
        ),
        ("[report\n", r"sweep.toml: not a TOML file"),
    ):
        with open(toml, "w") as f:
            f.write(text)
        with pytest.raises(InvalidInputError, match=match):
            report(directory)


def test_log_axis_refuses_nonpositive_values(tmp_path):
    rows = [
        _row(f"s{a}", "solve", "cql", "lineworld", {"alpha": a}, None, {"objective": a})
        for a in (0.0, 1.0)
    ]
    directory = _write(tmp_path, rows, '[report]\nlog_x = ["alpha"]\n')
    with pytest.raises(InvalidInputError, match=r"log_x: alpha takes the value 0.0, which a log"):
        report(directory)


def test_missing_matplotlib_is_one_line_only_where_a_figure_is_drawn(sampled, monkeypatch):
    directory, _ = sampled
    monkeypatch.setitem(sys.modules, "matplotlib.figure", None)  # the import fails
    with pytest.raises(
        InvalidInputError, match=r"need matplotlib: pip install -e '\.\[examples\]'"
    ):
        report(directory)
    flat = os.path.join(directory, "flat")  # nothing swept: no figure, no matplotlib needed
    os.mkdir(flat)
    rows = [
        _row(f"c{s}", "sample", "qreps", "nchain", {}, s, {"distance_to_exact": s}) for s in (0, 1)
    ]
    assert report(_write(flat, rows)).figures == {}


def test_cli_text_and_json(sampled):
    directory, values = sampled
    args = argparse.Namespace(dir=directory, metric=None, figures=None, json=False)
    stdout, stderr = io.StringIO(), io.StringIO()
    assert main_report(args, stdout, stderr) == 0
    text = stdout.getvalue()
    objective = np.array(values[1000])[:, 0]
    assert f"{np.mean(objective):.6g} ± {np.std(objective):.3g}" in text
    assert "| algorithm | transitions | n | failed | objective | exact objective |" in text
    assert "| qreps | 100 | 4 | 1 |" in text
    assert "fixed: command = sample, env = nchain, eta = 10.0" in text
    assert os.path.join(directory, "figures", "transitions.png") in text
    assert stderr.getvalue() == ""

    args = argparse.Namespace(
        dir=directory, metric=["result.objective"], figures=str(directory) + "/f", json=True
    )
    stdout = io.StringIO()
    assert main_report(args, stdout, io.StringIO()) == 0
    record = json.loads(stdout.getvalue())
    again = report(directory, ["result.objective"], figures=str(directory) + "/f")
    assert record == json.loads(json.dumps(report_json(again)))
    assert record["metrics"] == ["result.objective"]
    assert record["figures"] == {"transitions": str(directory) + "/f/transitions.png"}
    first = record["groups"][0]
    assert first["key"] == {
        "command": "sample",
        "algorithm": "qreps",
        "env": "nchain",
        "transitions": 100,
        "eta": 10.0,
    }
    assert first["seeds"] == [0, 1, 2, 3, 4] and (first["ok"], first["failed"]) == (4, 1)
    summary = first["metrics"]["result.objective"]
    assert summary["mean"] == pytest.approx(np.mean(np.array(values[100])[:, 0]), abs=1e-15)
    assert summary["count"] == 4 and summary["exact"] == 3.354519583635523
    assert record["comparisons"] == []


def test_json_nan_is_null_and_p_nan(tmp_path):
    rows = [
        _row(f"{a}{s}", "sample", a, "nchain", {}, s, {"distance_to_exact": v})
        for a, sample in (("qreps", [1.0, float("nan")]), ("reps", [2.0, 3.0]))
        for s, v in enumerate(sample)
    ]
    directory = _write(tmp_path, rows)
    stdout = io.StringIO()
    args = argparse.Namespace(dir=directory, metric=None, figures=None, json=True)
    assert main_report(args, stdout, io.StringIO()) == 0
    record = json.loads(stdout.getvalue())
    (c,) = record["comparisons"]
    assert (c["a"], c["b"], c["p"]) == ("qreps", "reps", None)
    assert set(c) == {"context", "compare", "a", "b", "metric", "n_a", "n_b", "U", "p", "method",
                      "key_a", "key_b"}  # fmt: skip
    assert c["method"] is None  # no test of a sample with a NaN
    assert c["key_a"]["algorithm"] == "qreps" and c["context"] == {"command": "sample",
                                                                   "env": "nchain"}  # fmt: skip
    assert record["groups"][0]["metrics"]["result.distance_to_exact"]["mean"] is None  # NaN
    assert "nan" in format_report(report(directory))


def test_not_a_folder_is_one_line(tmp_path):
    args = argparse.Namespace(dir=str(tmp_path / "x"), metric=None, figures=None, json=False)
    with pytest.raises(InvalidInputError, match=r"no sweep folder .*x'"):
        main_report(args, io.StringIO(), io.StringIO())


def test_import_pulls_in_neither_matplotlib_nor_torch():
    code = (
        "import sys, exactrl.sweep_report; "
        "print(*(m in sys.modules for m in ('matplotlib', 'torch')))"
    )
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True)
    assert out.stdout.split() == ["False", "False"]


def test_mann_whitney_u_across_cases_with_their_own_options(tmp_path):
    """[[cases]] give each algorithm its own options: an option one group leaves unset does not
    separate it from another; one both set to different values does (steps 100 vs 200)."""
    rng = np.random.default_rng(11)
    options = {
        "iql": [{"tau": 0.7, "alpha": None}, {"tau": 0.9, "alpha": None}],
        "cql": [{"tau": None, "alpha": 1.0}],
        "bc": [{"tau": None, "alpha": None}],
    }
    rows, samples = [], {}
    for algorithm, settings in options.items():
        for number, params in enumerate(settings):
            for steps in (100, 200):
                values = rng.normal(number + len(algorithm), 1.0, 4).tolist()
                samples[(algorithm, params["tau"], steps)] = values
                for seed, value in enumerate(values):
                    rows.append(
                        _row(
                            f"{algorithm}{number}{steps}{seed}",
                            "train",
                            algorithm,
                            "cartpole",
                            {**params, "steps": steps},
                            seed,
                            {"normalized_return": value, "return": 2 * value},
                        )
                    )
    result = report(_write(tmp_path, rows))
    assert result.metrics == ("result.normalized_return",)
    pairs = sorted(
        (dict(c.context)["steps"], c.a, dict(c.key_a)["tau"], c.b, dict(c.key_b)["tau"])
        for c in result.comparisons
    )
    expected = [
        (steps, a, ta, b, tb)
        for steps in (100, 200)
        for a, ta, b, tb in [
            ("bc", None, "cql", None),
            ("bc", None, "iql", 0.7),
            ("bc", None, "iql", 0.9),
            ("cql", None, "iql", 0.7),
            ("cql", None, "iql", 0.9),
        ]
    ]
    assert pairs == expected  # no test across steps, none of iql against itself
    for c in result.comparisons:
        steps = dict(c.context)["steps"]
        x = samples[(c.a, dict(c.key_a)["tau"], steps)]
        y = samples[(c.b, dict(c.key_b)["tau"], steps)]
        expected = mannwhitneyu(x, y, alternative="two-sided", method="exact").pvalue
        assert c.p == pytest.approx(expected, abs=1e-12) and c.method == "exact"
        assert dict(c.context).get("tau") is None and "alpha" not in dict(c.context)
    text = format_report(result)  # a row per pair of groups, a p column per metric
    assert "| steps | a | b | n | method | normalized_return |" in text  # no test shares a tau
    for c in result.comparisons:
        tau = dict(c.key_b)["tau"]
        b = c.b if tau is None else f"{c.b} (tau={tau})"
        assert f"| {dict(c.context)['steps']} | {c.a} | {b} | 4 vs 4 | exact | {c.p:.3g} |" in text
    rows = [line for line in text.splitlines() if line.startswith(("| 100 |", "| 200 |"))]
    assert len(rows) == 10 and rows[0].startswith("| 100 | bc | cql |")  # by context


def test_no_test_between_single_values(tmp_path):
    """Two exact solves (one value each, no seeds) have no distribution to test; nor has a group
    with one ok seed against five."""
    rows = [
        _row(f"s{a}", "solve", a, "lineworld", {}, None, {"objective": v, "policy_value": v})
        for a, v in (("cql", 1.0), ("cql-bohn", 2.0))
    ]
    rows += [_row(f"t{s}", "train", "iql", "nchain", {}, s, {"policy_value": s}) for s in range(5)]
    rows += [_row("u0", "train", "cql", "nchain", {}, 0, {"policy_value": 9.0})]
    rows += [_row(f"u{s}", "train", "cql", "nchain", {}, s, status="failed") for s in (1, 2)]
    result = report(_write(tmp_path, rows), metrics=["result.policy_value"])
    assert result.comparisons == ()
    assert [(g.get("algorithm"), g.ok, g.failed) for g in result.groups][-2:] == [
        ("cql", 1, 2),
        ("iql", 5, 0),
    ]


def test_one_dashed_line_per_distinct_exact_answer(tmp_path):
    """Lines that share an exact answer (it does not depend on steps) share one dashed line."""
    exact = {"nchain": 3.35, "nchain:slip=0": 9.21}
    rows = [
        _row(f"{env}{steps}{n}{s}", "sample", "qreps", env, {"transitions": n, "steps": steps}, s,
             {"objective": exact[env] + 1000 / steps + s, "exact.objective": exact[env]})
        for env in exact
        for steps in (3000, 30000)
        for n in (100, 1000)
        for s in range(2)
    ]  # fmt: skip
    result = report(_write(tmp_path, rows), metrics=["objective"])
    (ax,) = draw_figure(result, "transitions").axes
    dashed = {
        ln.get_label(): ln.get_ydata().tolist()
        for ln in ax.get_lines()
        if ln.get_linestyle() == "--"
    }
    assert dashed == {"exact (nchain)": [3.35, 3.35], "exact (nchain:slip=0)": [9.21, 9.21]}
    solid = [ln.get_label() for ln in ax.get_lines() if ln.get_linestyle() == "-"]
    assert solid == [
        "nchain, steps=3000",
        "nchain, steps=30000",
        "nchain:slip=0, steps=3000",
        "nchain:slip=0, steps=30000",
    ]
    assert len(figure_lines(result, "transitions")) == 4


def test_p_value_table_names_the_context_even_where_one_context_is_tested(tmp_path):
    """Two datasets, only one with two seeds per learner: its test still says which dataset."""
    rows = [
        _row(f"{a}{d}{s}", "train", a, "cartpole", {"dataset": d}, s, {"return": 10.0 * s + len(a)})
        for a in ("bc", "iql")
        for d, seeds in (("cartpole:medium", 2), ("cartpole:random", 1))
        for s in range(seeds)
    ]
    result = report(_write(tmp_path, rows))
    (c,) = result.comparisons
    expected = mannwhitneyu([2.0, 12.0], [3.0, 13.0], alternative="two-sided", method="exact")
    assert (dict(c.context)["dataset"], c.p) == ("cartpole:medium", pytest.approx(expected.pvalue))
    text = format_report(result)
    assert "| dataset | a | b | n | method | return |" in text
    assert f"| cartpole:medium | bc | iql | 2 vs 2 | exact | {expected.pvalue:.3g} |" in text
    assert "\nmethod: exact: the permutation distribution of U over all C(n_a + n_b, n_a)" in text


EXAMPLES = os.path.join(os.path.dirname(os.path.dirname(os.path.abspath(__file__))), "examples")


@pytest.mark.parametrize(
    ("name", "cells"),
    [("cql_alpha_lineworld", 27), ("qreps_samples_nchain", 60), ("cartpole_offline", 60)],
)
def test_example_sweep_files_are_valid_and_their_report_table_too(name, cells, tmp_path):
    """The example files pass the sweep's own validation (every cell's argv through the real
    parser) and their [report] tables pass the report's (on a table of their cells' keys)."""
    sweep = pytest.importorskip("exactrl.sweep")  # the runner (branch sweep-core)
    path = os.path.join(EXAMPLES, "sweeps", f"{name}.toml")
    loaded = sweep.load_sweep(path)
    assert len(loaded.cells) == cells
    with open(path) as f:
        header = f.read().split("\nname = ")[0]
    assert f"exactrl sweep examples/sweeps/{name}.toml --out" in header and "# Time:" in header
    rows = []
    for number, cell in enumerate(loaded.cells):
        metrics = {m.removeprefix("result."): 1.0 + number for m in loaded.report["metrics"]}
        metrics.pop("time_s", None)
        params = dict(cell.params)
        rows.append(
            _row(cell.id, cell.command, cell.algorithm, cell.env, params, cell.seed, metrics)
        )
    with open(path) as f:
        toml = f.read()
    result = report(_write(tmp_path, rows, toml), figures=tmp_path / "figures")
    assert result.metrics == tuple(loaded.report["metrics"])
    assert set(result.figures) == set(loaded.report.get("log_x", ()))  # each log axis is drawn


def test_cli_sweep_report_exit_statuses(sampled, tmp_path, capsys):
    """`exactrl sweep report` through the real command line: 0 and the JSON; 2 and one line."""
    pytest.importorskip("exactrl.cli_sweep")
    from exactrl.cli import main

    directory, _ = sampled
    assert main(["sweep", "report", directory, "--json", "--metric", "objective"]) == 0
    record = json.loads(capsys.readouterr().out)
    assert record["metrics"] == ["result.objective"] and len(record["groups"]) == 2
    assert main(["sweep", "report", str(tmp_path / "none")]) == 2
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and err.startswith("exactrl: error: no sweep folder")
    assert main(["sweep", "report", directory, "--metric", "result.nope"]) == 2
    err = capsys.readouterr().err
    assert "'result.nope' is not a column of the table; valid: time_s, result.objective," in err


def _brute_force_mann_whitney(x, y):
    """U of x and the two-sided p by enumerating every split of the pooled sample into |x| and
    |y| values: p = P(|U - mean| >= |u_obs - mean|), U from the pooled midranks."""
    pooled = np.array(list(x) + list(y), dtype=float)
    ranks = np.array([np.mean(np.flatnonzero(np.sort(pooled) == v)) + 1 for v in pooled])
    n_x = len(x)
    mean = n_x * len(y) / 2
    u = ranks[:n_x].sum() - n_x * (n_x + 1) / 2
    splits = list(itertools.combinations(range(len(pooled)), n_x))
    us = np.array([ranks[list(split)].sum() - n_x * (n_x + 1) / 2 for split in splits])
    return float(u), float(np.mean(np.abs(us - mean) >= abs(u - mean))), len(splits)


@pytest.mark.parametrize(
    ("x", "y", "count"),
    [
        ([1.0] * 5, [2.0] * 5, 2),  # 2 of the 252 splits are as extreme: p = 2/252
        ([1.0, 1.0, 2.0, 3.0, 4.0], [2.0, 5.0, 6.0, 7.0, 8.0], 10),
        ([500.0, 500.0, 500.0, 3.0], [500.0, 500.0, 1.0, 1.0, 2.0], None),  # capped returns
    ],
)
def test_mann_whitney_u_with_ties_is_the_exact_permutation_p(tmp_path, x, y, count):
    """Ties over seeds (a capped return): p over all splits of the pooled sample, by brute force
    here; scipy's method="auto" would give the normal approximation (5 x [1] vs 5 x [2]: 0.0040,
    below the smallest possible exact p 2/252)."""
    u, p, splits = _brute_force_mann_whitney(x, y)
    if count is not None:
        assert p * splits == pytest.approx(count, abs=1e-9)
    rows = [
        _row(f"{a}{s}", "train", a, "cartpole", {}, s, {"return": v})
        for a, sample in (("cql", x), ("iql", y))
        for s, v in enumerate(sample)
    ]
    result = report(_write(tmp_path, rows))
    (c,) = result.comparisons
    assert (c.method, c.n_a, c.n_b) == ("exact", len(x), len(y))
    assert c.u == u and c.p == pytest.approx(p, rel=1e-12)
    assert mann_whitney_u(x, y) == (c.u, c.p, "exact")
    auto = mannwhitneyu(x, y, alternative="two-sided").pvalue  # the approximation on ties
    assert abs(auto - p) > 1e-3
    assert mann_whitney_u(y, x)[1] == pytest.approx(p, rel=1e-12)  # two-sided: symmetric


def test_mann_whitney_u_exact_without_ties_asymptotic_beyond_the_splits_bound():
    rng = np.random.default_rng(11)
    for n_x, n_y in ((2, 2), (3, 7), (6, 5), (9, 10)):  # C(19, 9) = 92378 splits at most
        x, y = rng.normal(0, 1, n_x), rng.normal(0.7, 1, n_y)
        assert math.comb(n_x + n_y, n_x) <= EXACT_SPLITS
        expected = mannwhitneyu(x, y, alternative="two-sided", method="exact")
        u, p, method = mann_whitney_u(list(x), list(y))
        assert method == "exact" and u == float(expected.statistic)
        assert p == pytest.approx(float(expected.pvalue), rel=1e-12)
    assert mann_whitney_u([4.0] * 4, [4.0] * 6) == (12.0, 1.0, "exact")  # identical samples
    x, y = [round(v, 1) for v in rng.normal(0, 1, 10)], [round(v, 1) for v in rng.normal(1, 1, 10)]
    assert math.comb(20, 10) > EXACT_SPLITS
    expected = mannwhitneyu(x, y, alternative="two-sided", method="asymptotic")
    assert mann_whitney_u(x, y) == (float(expected.statistic), float(expected.pvalue), "asymptotic")


def test_p_value_method_in_the_table_and_the_json(tmp_path):
    rows = [
        _row(f"{a}{d}{s}", "train", a, "cartpole", {"dataset": d}, s, {"return": float(s % 3)})
        for d, seeds in (("small", 5), ("large", 11))
        for a in ("bc", "iql")
        for s in range(seeds)
    ]
    directory = _write(tmp_path, rows)
    result = report(directory)
    methods = {dict(c.context)["dataset"]: c.method for c in result.comparisons}
    assert methods == {"small": "exact", "large": "asymptotic"}  # C(22, 11) = 705432 splits
    text = format_report(result)
    assert "| dataset | a | b | n | method | return |" in text
    assert "| large | bc | iql | 11 vs 11 | asymptotic | 1 |" in text
    assert "| small | bc | iql | 5 vs 5 | exact | 1 |" in text
    assert "asymptotic: over 100000 splits, the normal approximation" in text
    record = report_json(result)
    assert [c["method"] for c in record["comparisons"]] == ["asymptotic", "exact"]


SWEEP = """command = "solve"
algorithm = "cql"
env = "lineworld"
[grid]
gamma = [0.9, 0.99]
[report]
compare = "gamma"
"""


def test_rows_of_cells_not_in_sweep_toml_are_left_out(tmp_path):
    """A sweep file edited and rerun into the same folder: the old cells' rows stay in the table,
    the report reads only the rows of the file's cells and says how many it left out."""
    from exactrl.sweep import parse_sweep

    sweep = parse_sweep(SWEEP)
    rows = [
        _row(cell.id, cell.command, cell.algorithm, cell.env, dict(cell.params), None,
             {"objective": 1.0 + dict(cell.params)["gamma"]})
        for cell in sweep.cells
    ]  # fmt: skip
    old = [  # cells of the file before the edit: another gamma, an option it no longer sets
        _row("c0123456789abcdef", "solve", "cql", "lineworld", {"gamma": 0.5}, None,
             {"objective": 9.0}),
        _row("cfedcba9876543210", "solve", "cql", "lineworld", {"gamma": 0.9, "alpha": 0.1}, None,
             {"objective": 7.0}),
    ]  # fmt: skip
    directory = _write(tmp_path, rows[:1] + old + rows[1:], SWEEP)
    result = report(directory)
    assert (result.rows, result.left_out) == (2, 2)
    assert result.parameters == ("gamma",)  # alpha: set by a left-out row only
    assert [g.get("gamma") for g in result.groups] == [0.9, 0.99]
    assert [g.metrics["result.objective"].mean for g in result.groups] == [1.9, 1.99]
    first = format_report(result).splitlines()[0]
    assert first.endswith("; 2 rows of cells not in sweep.toml left out")
    assert "2 rows (2 ok, 0 failed)" in first
    assert report_json(result)["left_out"] == 2
    with open(os.path.join(directory, "sweep.toml"), "w") as f:
        f.write("[report]\n")  # not a sweep: every row is read
    again = report(directory)
    assert (again.rows, again.left_out) == (4, 0)
    assert "left out" not in format_report(again)
    with open(os.path.join(directory, "sweep.toml"), "w") as f:
        f.write(SWEEP.replace("0.9, 0.99", "0.8"))  # none of its cells has a row
    with pytest.raises(InvalidInputError, match=r"no row of a cell of .*sweep.toml in .*: its 4 "):
        report(directory)


KEYS = {"command", "algorithm", "env", "alpha", "transitions"}


@pytest.mark.parametrize(
    ("config", "message"),
    [
        ({"metric": ["x"]}, "report.metric: unknown key; allowed: metrics, compare, log_x"),
        ({"metrics": 3}, "report.metrics: got 3, not a list of column names; allowed: a list of "
                         'strings such as ["result.objective", "time_s"]'),
        ({"metrics": ["a", 1]}, "report.metrics: got ['a', 1], not a list of column names;"),
        ({"metrics": []}, "report.metrics: an empty list names no metric; allowed: "),
        ({"compare": ["alpha"]}, "report.compare: got ['alpha'], not a key name; allowed: "
                                 "command, algorithm, env, alpha, transitions"),
        ({"compare": "seed"}, "report.compare: 'seed' is not a key of the sweep; allowed: "
                              "command, algorithm, env, alpha, transitions"),
        ({"log_x": "gamma"}, "report.log_x: 'gamma' is not a parameter of the sweep; allowed: "
                             "alpha, transitions"),
        ({"log_x": ["alpha", "env"]}, "report.log_x: 'env' is not a parameter of the sweep;"),
        ({"log_x": {"alpha": 1}}, "report.log_x: got {'alpha': 1}, not a list of parameter names"),
    ],
)  # fmt: skip
def test_check_report_config_one_line_per_error(config, message):
    with pytest.raises(InvalidInputError) as error:
        check_report_config(config, KEYS, "s.toml")
    text = str(error.value)
    assert text.startswith("s.toml: " + message) and "\n" not in text and "; allowed: " in text


def test_check_report_config_accepts_the_documented_forms():
    for config in (
        {},
        {"metrics": "objective", "compare": "algorithm", "log_x": "alpha"},
        {"metrics": ["result.objective", "time_s"], "compare": "transitions",
         "log_x": ["alpha", "transitions"]},
    ):  # fmt: skip
        assert check_report_config(config, KEYS, "s.toml") is None
    with pytest.raises(InvalidInputError, match=r"^s.toml: report: must be a table; allowed: "):
        check_report_config(["metrics"], KEYS, "s.toml")  # type: ignore[arg-type]
    with pytest.raises(InvalidInputError, match=r"allowed: \(none: the sweep sets no option\)$"):
        check_report_config({"log_x": "alpha"}, {"command", "algorithm", "env"}, "s.toml")


def test_module_imports_no_scipy_or_matplotlib_at_its_top_level():
    """scipy and matplotlib are imported inside the functions that use them (exactrl itself
    imports scipy, so sys.modules cannot tell); the constants come from exactrl.sweep."""
    import ast

    import exactrl.sweep
    import exactrl.sweep_report

    with open(exactrl.sweep_report.__file__) as f:
        tree = ast.parse(f.read())
    top = set()
    for node in tree.body:
        if isinstance(node, ast.Import):
            top.update(alias.name.split(".")[0] for alias in node.names)
        elif isinstance(node, ast.ImportFrom):
            top.add((node.module or "").split(".")[0])
    assert top.isdisjoint({"scipy", "matplotlib", "torch"}) and "numpy" in top
    assert exactrl.sweep_report.RESERVED is exactrl.sweep.RESERVED
    assert exactrl.sweep_report.RESULT is exactrl.sweep.RESULT
