"""What the command line writes: the JSON record, ``--out PATH.npz``, file modes and names.

Oracles: the JSON text is checked against the original per-value converter (kept here as
:func:`reference_json_value`, the route the CLI used before the vectorized one), the ``.npz``
result against the ``--json`` record of the same run, file modes against what :func:`open`
gives under the same umask.
"""

from __future__ import annotations

import json
import math
import os
import stat
import sys

import numpy as np
import pytest

from exactrl import cli, envs
from exactrl._atomic import atomic_open
from exactrl.errors import InvalidInputError
from tests.test_cli import CONTRACT_KEYS, run, solve_json

#: Values that stress a float formatter: signed zero, the extremes, subnormals, non-finite.
AWKWARD = [
    0.0,
    -0.0,
    1.0,
    0.1,
    -1e-8,
    1.7976931348623157e308,
    -1.7976931348623157e308,
    2.2250738585072014e-308,
    5e-324,
    1e22,
    1e16,
    123456789012345680.0,
    2.0**-1074 * 3,
    1 / 3,
    -np.inf,
    np.inf,
    np.nan,
]


def reference_json_value(value):
    """The CLI's original numpy → JSON route, one Python call per value (the oracle)."""
    if isinstance(value, np.ndarray):
        return (
            [reference_json_value(v) for v in value.tolist()]
            if value.ndim
            else reference_json_value(value.item())
        )
    if isinstance(value, list | tuple):
        return [reference_json_value(v) for v in value]
    if isinstance(value, dict):
        return {str(k): reference_json_value(v) for k, v in value.items()}
    if isinstance(value, np.generic):
        value = value.item()
    if isinstance(value, float) and not math.isfinite(value):
        return None
    return value


def strict_loads(text: str):
    """json.loads that refuses NaN / Infinity (not JSON): the output must be valid JSON."""

    def refuse(name: str):
        raise AssertionError(f"not JSON: {name}")

    return json.loads(text, parse_constant=refuse)


def awkward_record() -> dict:
    rng = np.random.default_rng(0)
    bits = rng.integers(0, 2**63, size=2000, dtype=np.uint64).view(np.float64)  # all exponents
    Q = np.array(AWKWARD[:16]).reshape(4, 4)
    return {
        "V": np.array(AWKWARD),
        "Q": Q,
        "policy": np.eye(4)[[0, 3, 1, 2]],
        "bits": bits,
        "cube": bits[:24].reshape(2, 3, 4),
        "scalar": np.float64(-np.inf),
        "zero_d": np.array(np.nan),
        "float32": np.array([1.5, np.inf, 0.1], dtype=np.float32),
        "ints": np.arange(3, dtype=np.int64),
        "mask": np.array([[True, False]]),
        "nested": {"a": [np.float64(1e-300), float("nan"), (1, 2.5)], "b": {"c": np.inf}},
        "objects": np.array([1.0, None, "x"], dtype=object),
        "empty": np.zeros((0, 4)),
        "name": "gridmaze:size=3",
        "count": 7,
        "flag": True,
        "nothing": None,
    }


def test_json_line_equals_the_reference_route_value_for_value():
    record = awkward_record()
    line = cli._json_line(record)
    assert "\n" not in line
    assert line == json.dumps(reference_json_value(record))  # the same text as before
    assert strict_loads(line) == reference_json_value(record)
    # floats round-trip bit for bit (== would let 0.0 match -0.0)
    decoded = strict_loads(line)["bits"]
    assert np.array_equal(np.array(decoded).view(np.uint64), record["bits"].view(np.uint64))
    assert strict_loads(line)["V"][1] == 0.0 and math.copysign(1, strict_loads(line)["V"][1]) < 0


SHAPES = [(1,), (7,), (1, 1), (3, 1), (1, 3), (2, 3, 4), (2, 0), (1, 2, 1, 2)]


@pytest.mark.parametrize("shape", SHAPES)
@pytest.mark.parametrize("dtype", [np.float64, np.float32, np.int64, np.uint8, np.bool_])
def test_array_json_is_the_text_json_dumps_writes(shape, dtype):
    rng = np.random.default_rng(1)
    pool = np.array(AWKWARD) if np.dtype(dtype).kind == "f" else np.arange(-3, 4)
    with np.errstate(over="ignore"):  # float32 of 1.8e308 is inf: one more non-finite case
        array = rng.choice(pool, size=shape).astype(dtype)
    for view in (array, array.T, array[..., ::-1]):  # non-contiguous too
        assert cli._json_line(view) == json.dumps(reference_json_value(view))


def test_large_arrays_take_both_routes_to_the_same_text():
    """Mostly distinct values go to json.dumps, repeated ones to the numpy route: same text."""
    rng = np.random.default_rng(2)
    size = 3 * cli.DISTINCT_SAMPLE
    distinct = rng.integers(0, 2**63, size=size, dtype=np.uint64).view(np.float64).reshape(-1, 3)
    repeated = rng.choice(np.array(AWKWARD), size=(size, 3))
    assert cli._array_json(distinct) is None and cli._array_json(repeated) is not None
    for array in (distinct, repeated, repeated.T, (repeated > 0), repeated.argmax(axis=1)):
        assert cli._json_line(array) == json.dumps(reference_json_value(array))


def test_json_line_of_a_solution_with_minus_infinity_equals_the_reference(capsys):
    from exactrl import datasets
    from exactrl.cql import cql

    mdp = envs.make("lineworld:n=6")
    solution = cql(mdp, datasets.behavior_policy(mdp, "always:0"), alpha=1.0)
    assert np.isneginf(solution.Q).any()  # 'right' is never taken: -inf, JSON null
    record = cli.solution_record(solution, mdp, "lineworld:n=6", 0.25)
    assert CONTRACT_KEYS <= record.keys()
    assert cli._json_line(record) == json.dumps(reference_json_value(record))
    assert strict_loads(cli._json_line(record)) == reference_json_value(record)
    printed = solve_json(capsys, "cql", "lineworld:n=6", "--alpha", "1")
    assert printed.keys() == strict_loads(cli._json_line(record)).keys() | {
        "behavior",
        "optimal_value",
    }


def test_the_table_builds_no_json(capsys, monkeypatch):
    def refuse(*args, **kwargs):
        raise AssertionError("the table view converted the record to JSON")

    monkeypatch.setattr(cli, "_to_json_value", refuse)
    monkeypatch.setattr(cli.json, "dumps", refuse)
    status, out, err = run(capsys, "solve", "mpi", "gridmaze:map=umaze")
    assert status == 0, err
    assert "V(s)" in out


def test_out_npz_holds_the_record_as_arrays(capsys, tmp_path):
    path = tmp_path / "result.npz"
    argv = ("cql", "lineworld:n=6", "--alpha", "1")
    status, out, err = run(capsys, "solve", *argv, "--out", str(path))
    assert status == 0, err and "V(s)" in out
    assert [p.name for p in tmp_path.iterdir()] == ["result.npz"]
    printed = solve_json(capsys, *argv)
    with np.load(path, allow_pickle=False) as archive:
        arrays = {key: archive[key] for key in archive.files}
    for key in ("V", "Q", "policy"):
        assert arrays[key].dtype == np.float64
        assert reference_json_value(arrays[key]) == printed[key]
    assert np.isneginf(arrays["Q"][:6, 1]).all()  # binary keeps -inf (JSON has null)
    for key in ("objective", "policy_value", "gamma", "optimal_value"):
        assert arrays[key].shape == () and float(arrays[key]) == printed[key]
    for key in ("num_states", "num_actions", "iterations"):
        assert arrays[key].dtype.kind == "i" and int(arrays[key]) == printed[key]
    for key in ("algorithm", "env", "solver", "status", "behavior"):
        assert arrays[key].dtype.kind == "U" and str(arrays[key]) == printed[key]
    assert {f"certificate.{k}" for k in printed["certificate"]} <= arrays.keys()
    for name, value in printed["certificate"].items():
        assert reference_json_value(arrays[f"certificate.{name}"]) == value
    assert not any(array.dtype.kind == "O" for array in arrays.values())


def test_out_npz_of_an_iterated_algorithm_keeps_its_history(capsys, tmp_path):
    path = tmp_path / "reps.npz"
    status, _, err = run(capsys, "solve", "reps", "nchain", "--iterations", "3", "--out", str(path))
    assert status == 0, err
    printed = solve_json(capsys, "reps", "nchain", "--iterations", "3")
    with np.load(path, allow_pickle=False) as archive:
        assert archive["history"].tolist() == printed["history"]
        assert archive["p"].shape == (5, 2)


def test_out_json_still_writes_the_json(capsys, tmp_path):
    path = tmp_path / "result.JSON"
    status, _, err = run(capsys, "solve", "vi", "nchain", "--out", str(path))
    assert status == 0, err
    assert CONTRACT_KEYS <= strict_loads(path.read_text()).keys()


def test_sample_out_npz(capsys, tmp_path):
    path = tmp_path / "sampled.npz"
    argv = ("sample", "reps", "nchain", "--transitions", "500")
    status, out, err = run(capsys, *argv, "--out", str(path))
    assert status == 0, err and "distance_to_exact" in out
    status, out, _ = run(capsys, *argv, "--json")
    printed = strict_loads(out)
    with np.load(path, allow_pickle=False) as archive:
        assert str(archive["status"]) == "sampled" == printed["status"]
        assert float(archive["exact.policy_value"]) == printed["exact"]["policy_value"]
        assert reference_json_value(archive["V"]) == printed["V"]


# ------------------------------------------------------------------------------- defect 10


@pytest.mark.skipif(sys.platform == "win32", reason="POSIX file modes")
@pytest.mark.parametrize("mask", [0o022, 0o077, 0o002])
@pytest.mark.parametrize("command", ["json", "npz", "export"])
def test_written_files_honour_the_umask(capsys, tmp_path, mask, command):
    plain = tmp_path / "plain"
    target = tmp_path / ("out.json" if command == "json" else "out.npz")
    old = os.umask(mask)
    try:
        with open(plain, "w"):
            pass
        if command == "export":
            status, _, err = run(capsys, "export", "nchain", str(target))
        else:
            status, _, err = run(capsys, "solve", "vi", "nchain", "--out", str(target))
    finally:
        os.umask(old)
    assert status == 0, err
    assert stat.S_IMODE(target.stat().st_mode) == stat.S_IMODE(plain.stat().st_mode)
    assert stat.S_IMODE(target.stat().st_mode) == 0o666 & ~mask


@pytest.mark.skipif(sys.platform == "win32", reason="POSIX file modes")
def test_replacing_a_file_keeps_its_mode(tmp_path):
    target = tmp_path / "out.txt"
    target.write_text("old")
    target.chmod(0o640)
    with atomic_open(target, "w") as handle:
        handle.write("new")
    assert target.read_text() == "new"
    assert stat.S_IMODE(target.stat().st_mode) == 0o640


def test_out_a_folder_names_the_folder(capsys, tmp_path):
    for out in (str(tmp_path), str(tmp_path / "results.npz")):
        os.makedirs(out, exist_ok=True)
        status, stdout, err = run(capsys, "solve", "vi", "nchain", "--out", out)
        assert status == 2 and stdout == ""
        assert err.count("\n") == 1 and out in err and "folder" in err, err
        assert ".exactrl-" not in err and ".tmp" not in err, err
    assert sorted(p.name for p in tmp_path.iterdir()) == ["results.npz"]  # no temporary left


def test_out_into_a_missing_folder_with_a_trailing_slash(capsys, tmp_path):
    out = str(tmp_path / "new") + os.sep
    status, _, err = run(capsys, "solve", "vi", "nchain", "--out", out)
    assert status == 2 and ".exactrl-" not in err and out in err, err


def test_out_empty_is_refused(capsys):
    status, out, err = run(capsys, "solve", "vi", "nchain", "--out", "")
    assert status == 2 and out == ""
    assert err.count("\n") == 1 and "--out" in err and "PATH.npz" in err, err
    status, out, err = run(capsys, "sample", "reps", "nchain", "--out", "")
    assert status == 2 and out == "" and "--out" in err, err


def test_atomic_open_refuses_an_empty_name():
    with pytest.raises(InvalidInputError, match="empty file name"):
        with atomic_open("", "w"):
            pass


def test_export_needs_the_npz_suffix_that_solve_reads(capsys, tmp_path):
    status, out, err = run(capsys, "export", "nchain", str(tmp_path / "chain"))
    assert status == 2 and out == ""
    assert "must end in .npz" in err and str(tmp_path / "chain.npz") in err, err
    assert list(tmp_path.iterdir()) == []
    status, out, err = run(capsys, "export", "nchain", str(tmp_path / "chain.NPZ"))
    assert status == 0, err
    assert solve_json(capsys, "vi", str(tmp_path / "chain.NPZ"))["num_states"] == 5


@pytest.mark.parametrize(
    ("argv", "match"),
    [
        (["solve", "pi", "nchain", "--gamma", "1.5"], r"^exactrl: error: nchain: gamma must lie"),
        (["solve", "pi", "nchain:n=3", "--gamma", "-1"], r"nchain:n=3: gamma must lie"),
        (["export", "nchain", "x.npz", "--gamma", "2"], r"nchain: gamma must lie"),
        (["solve", "pi", "nchain", "--gamma", "nan"], r"gamma"),
    ],
)
def test_gamma_errors_name_what_the_user_typed(capsys, argv, match):
    import re

    status, _, err = run(capsys, *argv)
    assert status == 2
    assert "make" not in err, err
    assert re.search(match, err), err
