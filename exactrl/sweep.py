r"""Sweeps: every cell of a grid of ``exactrl`` command lines, run in parallel, one table row each.

A sweep file (TOML) names a command (``solve``, ``sample``, ``crosscheck`` or ``train``), the
algorithm(s), the environment(s), a ``[grid]`` of option values, optional ``[[cases]]`` and the
seeds. Its cells are the product

.. math::

    \text{cells} = \bigcup_{c \in \text{cases}} \text{algorithms}_c \times \text{envs}_c
    \times \prod_{k \in \text{grid} \cup c} \text{values}_k \times \text{seeds},

where a command without ``--seed`` (``solve``) is not repeated over the seeds (its ``seed`` is
None). Each cell is one command line, ``exactrl COMMAND ALG ENV --opt value ... --seed S --json``;
its row in ``DIR/results.csv`` (:mod:`exactrl.sweep_table`) holds the parameters, the seed, the
status, the time and every scalar of the command's JSON record as ``result.PATH``.

The table. A row's columns, in this order: ``cell_id, command, algorithm, env``, each parameter
(its key in the file, ``_`` form), ``seed, status`` (``ok`` or ``failed``), ``exit_code, error``
(the command's last stderr line, or ``worker died: ...``), ``attempts, time_s`` (the last
attempt's wall time), ``host, finished_at`` (ISO-8601 UTC), ``version`` (exactrl's), then
``result.PATH`` for every scalar leaf of the command's JSON record (nested keys joined by ``.``;
lists left out). The columns that are neither :data:`RESERVED` nor ``result.*`` are the
parameters.

A cell's id is ``c`` and the first 16 hex digits of the SHA-256 of its command, algorithm,
environment, parameters and seed (:attr:`Cell.id`), so a rerun of the same sweep skips every cell
that has a row: resume and deduplication need nothing but the table.

The sweep's folder ``DIR``: ``sweep.toml`` (the file's text), ``results.csv`` (the table, written
by the driver alone), ``runs/<id>/`` (a ``train`` cell's run folder), ``running/<id>.json``
(``{"pid", "host", "started_at", "attempt"}`` while a cell runs), ``attempts/<id>`` (a line per
start of the cell, across processes and engines) and ``lock`` (one sweep per folder at a time).

Decisions the design leaves open, and how they were taken:

- A list inside a ``[[cases]]`` table is swept within that case, as in ``[grid]`` (so one case
  can sweep ``transitions`` while an exact ``solve`` case beside it does not); a key given both in
  ``[grid]`` and in a case is an error (which one wins would be a guess). Case positions in
  messages count from 0 (``cases[0]``).
- The algorithm is checked against the command's registry before anything runs; the environment
  spec is not (building it is the command's work: a bad one is a failed row).
- A string parameter that the table would read back as another type (``"0.5"``, ``"true"``) is
  refused in the file: write it as a number or a bool. A string in a command's JSON record that
  the table cannot hold that way is left out of the row, as lists are.
- A ``train`` cell's run folder is ``DIR/runs/<id>``; it gets ``--resume`` as soon as that folder
  holds a run (``config.json`` or a checkpoint), since ``train --resume`` also restarts a run killed
  before its first checkpoint while a plain ``train`` refuses a folder that holds one.
- The local engine keeps ``jobs`` worker processes of its own (:mod:`multiprocessing`, "spawn")
  rather than a :class:`concurrent.futures.ProcessPoolExecutor`: a killed worker then costs an
  attempt of its own cell only (an executor's broken pool would kill and charge every cell in
  flight), and its exit signal is known. A worker that died is replaced.
- A row of a cell whose worker died has ``exit_code`` 128 + the signal number (the shells'
  convention) or the worker's exit status.
- ``--jobs`` defaults to :func:`usable_cores` divided by the largest ``ceil(cpus)`` of the
  cells' ``[resources]`` (a cell of 4 threads on 16 cores: 4 at once), not to the core count,
  which would oversubscribe the cores; ``gpus`` is for Ray only (the local engine runs what it
  is given).
- An integer given to a float option (``alpha = 1``) is made a float (``1.0``) before the id is
  taken: the same run has one id, so ``alpha = [1, 1.0]`` is a duplicate cell.
- An error of the sweep's own machinery in a worker (not of the command: a full disk) is a
  failed row ``sweep worker error: ...``, not a crashed sweep.
- The exit status of ``exactrl sweep`` counts every cell of the sweep: a failed row kept from an
  earlier run (not retried) still makes it 1.
"""

from __future__ import annotations

import contextlib
import dataclasses
import datetime
import glob
import hashlib
import io
import itertools
import json
import math
import os
import signal
import socket
import sys
import time
import tomllib
from collections import deque
from collections.abc import Callable, Iterable, Iterator, Mapping, Sequence
from functools import cache
from typing import Any, TextIO

from exactrl._atomic import atomic_open
from exactrl.errors import InvalidInputError
from exactrl.sweep_table import Table, Value, drop_rows, holds, parse_value, read_table

__all__ = [
    "COMMANDS",
    "RESERVED",
    "Cell",
    "Resources",
    "Sweep",
    "SweepInterrupted",
    "attempts_of",
    "died_row",
    "execute_cell",
    "load_sweep",
    "parse_sweep",
    "run_local",
    "run_sweep",
    "running_path",
    "worker_execute",
]

#: The commands a sweep can run.
COMMANDS = ("solve", "sample", "crosscheck", "train")
#: The columns of a row that are not parameters (the module docstring, "The table").
RESERVED = frozenset(
    {
        "cell_id",
        "command",
        "algorithm",
        "env",
        "seed",
        "status",
        "exit_code",
        "error",
        "attempts",
        "time_s",
        "host",
        "finished_at",
        "version",
    }
)
#: Prefix of the columns that hold the command's JSON record.
RESULT = "result."
#: Top-level keys of a sweep file.
TOP_KEYS = (
    "name",
    "description",
    "command",
    "algorithm",
    "env",
    "seeds",
    "grid",
    "cases",
    "resources",
    "report",
)
#: Options the sweep sets itself.
SWEEP_OPTIONS = ("json", "out", "resume")
#: The table, the saved sweep file and the folders of a sweep's output folder.
TABLE_NAME, SWEEP_NAME = "results.csv", "sweep.toml"
#: The one line for ``--engine ray`` without ray.
RAY_MISSING = "the ray engine needs ray: pip install -e '.[ray]'"
#: Non-TTY progress: a line each time this fraction of the cells more has finished.
PROGRESS_STEP = 0.05
EXIT_INTERRUPTED = 130

Row = dict[str, Value]
Scalar = str | int | float | bool


# ------------------------------------------------------------------------------------ cells


@dataclasses.dataclass(frozen=True)
class Resources:
    """What one cell needs: ``cpus`` (> 0; the local engine gives a cell ``ceil(cpus)`` torch
    threads) and ``gpus`` (>= 0; declared to Ray)."""

    cpus: float = 1
    gpus: float = 0


@dataclasses.dataclass(frozen=True)
class Cell:
    """One command line of a sweep.

    Parameters
    ----------
    command : str
        One of :data:`COMMANDS`.
    algorithm, env : str
        The command's two positional arguments.
    params : tuple of (str, value)
        The options, by name with ``_`` (``num_samples`` is ``--num-samples``), sorted by name.
    seed : int or None
        ``--seed``; None for a command that has none (``solve``).
    resources : Resources
        Not part of :attr:`id`.

    Examples
    --------
    >>> cell = Cell("solve", "cql", "lineworld", (("alpha", 0.1),), None)
    >>> cell.id
    'cbb2dd242c8f2c10a'
    >>> cell.argv("out")
    ['solve', 'cql', 'lineworld', '--alpha', '0.1', '--json']
    """

    command: str
    algorithm: str
    env: str
    params: tuple[tuple[str, Scalar], ...]
    seed: int | None
    resources: Resources = Resources()

    @property
    def id(self) -> str:
        """``c`` and the first 16 hex digits of the SHA-256 of the cell's canonical JSON (module
        docs). The letter keeps every id a string: about 1 bare 16-hex-digit id in 700 reads as a
        number (``"24606e7892374128"``), in the table and in any CSV reader."""
        key = {
            "command": self.command,
            "algorithm": self.algorithm,
            "env": self.env,
            "params": dict(self.params),
            "seed": self.seed,
        }
        text = json.dumps(key, sort_keys=True, separators=(",", ":"))
        return "c" + hashlib.sha256(text.encode("utf-8")).hexdigest()[:16]

    def label(self) -> str:
        """``command algorithm env k=v ... seed=S``, for messages."""
        words = [self.command, self.algorithm, self.env]
        words += [f"{k}={_argument(v)}" for k, v in self.params]
        if self.seed is not None:
            words.append(f"seed={self.seed}")
        return " ".join(words)

    def run_dir(self, out_dir: str | os.PathLike) -> str | None:
        """``DIR/runs/<id>`` for a ``train`` cell, else None."""
        if self.command != "train":
            return None
        return os.path.join(os.fspath(out_dir), "runs", self.id)

    def argv(self, out_dir: str | os.PathLike) -> list[str]:
        """The command line: ``[command, algorithm, env, --opt value ..., (--seed S), --json]``.

        A bool goes to a ``store_true`` option as its presence and to any other option as
        ``true``/``false``. A ``train`` cell adds ``--out DIR/runs/<id>``, and ``--resume`` when
        that folder holds a run already (module docstring).
        """
        flags = _flag_options(self.command) if self.params else frozenset()
        argv = [self.command, self.algorithm, self.env]
        for name, value in self.params:
            flag = "--" + name.replace("_", "-")
            if isinstance(value, bool) and name in flags:
                if value:
                    argv.append(flag)
                continue
            argv += [flag, _argument(value)]
        if self.seed is not None:
            argv += ["--seed", str(self.seed)]
        argv.append("--json")
        run_dir = self.run_dir(out_dir)
        if run_dir is not None:
            argv += ["--out", run_dir]
            if _holds_run(run_dir):
                argv.append("--resume")
        return argv


def _argument(value: Scalar) -> str:
    if isinstance(value, bool):
        return "true" if value else "false"
    if isinstance(value, float):
        return repr(value)
    return str(value)


def _holds_run(run_dir: str) -> bool:
    return os.path.exists(os.path.join(run_dir, "config.json")) or os.path.exists(
        os.path.join(run_dir, "checkpoints", "last.pt")
    )


@cache
def _command_parser(command: str) -> Any:
    """The real argparse subparser of ``command`` (``train``/``crosscheck`` need torch)."""
    import argparse

    from exactrl.cli import _build_parser

    parser = _build_parser([command])
    for action in parser._actions:
        if isinstance(action, argparse._SubParsersAction):
            return action.choices[command]
    raise RuntimeError("the exactrl parser has no subcommands")  # pragma: no cover


@cache
def _command_options(command: str) -> dict[str, bool]:
    """The options of ``command`` by name with ``_`` -> whether it takes no value."""
    options = {}
    for action in _command_parser(command)._actions:
        for flag in action.option_strings:
            if flag.startswith("--") and flag != "--help":
                options[flag[2:].replace("-", "_")] = action.nargs == 0
    return options


def _flag_options(command: str) -> frozenset[str]:
    return frozenset(name for name, flag in _command_options(command).items() if flag)


@cache
def _float_options(command: str) -> frozenset[str]:
    """The options of ``command`` whose argparse type is float."""
    return frozenset(
        action.dest
        for action in _command_parser(command)._actions
        if action.type is float and action.option_strings
    )


def _algorithms(command: str) -> tuple[str, ...]:
    if command == "solve":
        from exactrl.algorithms import ALGORITHMS

        return tuple(ALGORITHMS)
    if command == "sample":
        from exactrl.cli import SAMPLED

        return SAMPLED
    from exactrl.cli_train import LEARNERS

    return tuple(LEARNERS)


# ------------------------------------------------------------------------------- sweep files


@dataclasses.dataclass(frozen=True)
class Sweep:
    """A parsed and validated sweep file.

    Attributes
    ----------
    name, description : str
    text : str
        The file's text (saved as ``DIR/sweep.toml``).
    cells : tuple of Cell
        In the file's order: cases, then algorithms, environments, the options as written,
        then seeds.
    parameters : tuple of str
        Every option name (``_`` form) of any cell, in the order first written.
    report : dict
        The ``[report]`` table, for :mod:`exactrl.sweep_report`.
    """

    name: str
    description: str
    text: str
    cells: tuple[Cell, ...]
    parameters: tuple[str, ...]
    report: dict[str, Any]


def load_sweep(path: str | os.PathLike) -> Sweep:
    """Read and validate the sweep file at ``path`` (:func:`parse_sweep`); the name defaults
    to the file's stem."""
    path = os.fspath(path)
    try:
        with open(path, encoding="utf-8") as f:
            text = f.read()
    except OSError as error:
        raise InvalidInputError(f"{path}: cannot read the sweep file: {error.strerror}") from None
    except UnicodeDecodeError:
        raise InvalidInputError(f"{path}: not a text file; a sweep file is TOML") from None
    stem = os.path.splitext(os.path.basename(path))[0]
    return parse_sweep(text, source=path, name=stem)


def _fail(source: str, key: str, what: str, allowed: str | Iterable[str] | None = None) -> None:
    message = f"{source}: {key}: {what}"
    if allowed is not None:
        if not isinstance(allowed, str):
            allowed = ", ".join(allowed)
        message += f"; allowed: {allowed}"
    raise InvalidInputError(message)


def _is_scalar(value: Any) -> bool:
    return isinstance(value, str | int | float | bool)


def _values(source: str, key: str, value: Any) -> list[Scalar]:
    """A scalar as ``[value]``, a list of scalars as itself; anything else an error."""
    values = value if isinstance(value, list) else [value]
    if not values:
        _fail(source, key, "an empty list has no cells", "a scalar or a non-empty list")
    for item in values:
        if not _is_scalar(item):
            _fail(
                source,
                key,
                f"{type(item).__name__} {item!r} is not a TOML scalar",
                "a string, an integer, a float, a bool, or a list of them",
            )
        if isinstance(item, str) and ("\n" in item or "\r" in item):
            _fail(source, key, f"the string {item!r} has a line break", "one line")
        if isinstance(item, str) and parse_value(item) != item:
            _fail(
                source,
                key,
                f"the string {item!r} would read back from the table as {parse_value(item)!r}",
                "write it as a number or a bool, without quotes",
            )
    return values


def _names(source: str, key: str, value: Any) -> list[str]:
    values = _values(source, key, value)
    for item in values:
        if not isinstance(item, str) or not item:
            _fail(source, key, f"{item!r} is not a name", "a non-empty string or a list of them")
    return values  # type: ignore[return-value]


def _seeds(source: str, value: Any) -> list[int]:
    allowed = "a count n >= 1 (seeds 0..n-1) or a non-empty list of distinct integers >= 0"
    if isinstance(value, int) and not isinstance(value, bool):
        if value < 1:
            _fail(source, "seeds", f"{value} seeds is no seed", allowed)
        return list(range(value))
    if not isinstance(value, list) or not value:
        _fail(source, "seeds", f"got {value!r}", allowed)
    for seed in value:
        if not isinstance(seed, int) or isinstance(seed, bool) or seed < 0:
            _fail(source, "seeds", f"{seed!r} is not an integer >= 0", allowed)
    if len(set(value)) != len(value):
        _fail(source, "seeds", f"{value!r} repeats a seed", allowed)
    return value


def _option_key(source: str, where: str, key: str) -> str:
    """An option key of ``[grid]``/a case in ``_`` form, the reserved names refused."""
    name = key.replace("-", "_")
    at = f"{where}.{key}"
    if name == "seed":
        _fail(source, at, "the seeds are given at the top level", "seeds = N or seeds = [...]")
    if name in SWEEP_OPTIONS:
        _fail(source, at, f"--{key} is set by the sweep", "the command's other options")
    if name in RESERVED or name.startswith(RESULT) or key.startswith(RESULT):
        _fail(
            source,
            at,
            "the name of a column of the results table",
            "an option of the command" + ("" if where == "grid" else ", command, algorithm, env"),
        )
    return name


def _options(source: str, where: str, table: Mapping[str, Any]) -> dict[str, list[Scalar]]:
    options: dict[str, list[Scalar]] = {}
    written: dict[str, str] = {}
    for key, value in table.items():
        name = _option_key(source, where, key)
        if name in options:
            _fail(source, f"{where}.{key}", f"given twice (also as {written[name]!r})")
        options[name] = _values(source, f"{where}.{key}", value)
        written[name] = key
    return options


def _resources(source: str, table: Any) -> Resources:
    if not isinstance(table, dict):
        _fail(source, "resources", "must be a table", "[resources] with cpus, gpus")
    for key in table:
        if key not in ("cpus", "gpus"):
            _fail(source, f"resources.{key}", "unknown key", "cpus, gpus")
    values = {}
    for key, default, rule in (("cpus", 1, "> 0"), ("gpus", 0, ">= 0")):
        value = table.get(key, default)
        ok = isinstance(value, int | float) and not isinstance(value, bool) and math.isfinite(value)
        if not ok or (value <= 0 if key == "cpus" else value < 0):
            _fail(source, f"resources.{key}", f"got {value!r}", f"a number {rule}")
        values[key] = value
    return Resources(**values)


def parse_sweep(text: str, source: str = "sweep.toml", name: str | None = None) -> Sweep:
    """Parse and validate a sweep file's text; every cell's command line is checked with the
    real ``exactrl`` parser before anything runs.

    Parameters
    ----------
    text : str
        The TOML text.
    source : str
        The file's name, which begins every error message.
    name : str, optional
        The sweep's name when the file gives none.

    Returns
    -------
    Sweep

    Raises
    ------
    InvalidInputError
        One line ``SOURCE: KEY: what is wrong; allowed: ...``.

    Examples
    --------
    >>> sweep = parse_sweep('''
    ... command = "solve"
    ... algorithm = ["cql", "iql"]
    ... env = "lineworld"
    ... [grid]
    ... gamma = [0.9, 0.99]
    ... ''', name="demo")
    >>> len(sweep.cells), {cell.seed for cell in sweep.cells}   # solve has no --seed
    (4, {None})
    >>> sweep.cells[0].argv("out")
    ['solve', 'cql', 'lineworld', '--gamma', '0.9', '--json']
    >>> parse_sweep('command = "slove"', source="s.toml")  # doctest: +ELLIPSIS
    Traceback (most recent call last):
    ...
    exactrl.errors.InvalidInputError: s.toml: command: 'slove' is not a command; allowed: solve, ...
    """
    try:
        data = tomllib.loads(text)
    except tomllib.TOMLDecodeError as error:
        raise InvalidInputError(f"{source}: not valid TOML: {error}") from None
    for key in data:
        if key not in TOP_KEYS:
            _fail(source, key, "unknown key or table", TOP_KEYS)
    for key in ("name", "description"):
        if key in data and not isinstance(data[key], str):
            _fail(source, key, f"got {data[key]!r}", "a string")
    sweep_name = data.get("name", name or os.path.splitext(os.path.basename(source))[0])
    if not sweep_name or sweep_name in (".", "..") or any(c in sweep_name for c in "/\\"):
        _fail(source, "name", f"{sweep_name!r} cannot name a folder", "a name without / or \\")
    seeds = _seeds(source, data["seeds"]) if "seeds" in data else [0]
    grid = data.get("grid", {})
    if not isinstance(grid, dict):
        _fail(source, "grid", "must be a table", "[grid] with option = value or [values]")
    grid_options = _options(source, "grid", grid)
    resources = _resources(source, data.get("resources", {}))
    report = data.get("report", {})
    if not isinstance(report, dict):
        _fail(source, "report", "must be a table", "[report] with metrics, compare, log_x")
    cases = data.get("cases", [{}])
    if not isinstance(cases, list) or not all(isinstance(case, dict) for case in cases):
        _fail(source, "cases", "must be an array of tables", "[[cases]] tables")
    if not cases:
        _fail(source, "cases", "an empty list has no cells", "one or more [[cases]] tables")

    cells: list[Cell] = []
    parameters: dict[str, None] = dict.fromkeys(grid_options)
    for index, case in enumerate(cases):
        where = f"cases[{index}]"
        top = {key: data[key] for key in ("command", "algorithm", "env") if key in data}
        given = {**top, **{k: case[k] for k in ("command", "algorithm", "env") if k in case}}
        at = {key: (f"{where}.{key}" if key in case else key) for key in given}
        for key in ("command", "algorithm", "env"):
            if key == "command" and key in given and given[key] not in COMMANDS:
                _fail(source, at[key], f"{given[key]!r} is not a command", COMMANDS)
            if key not in given:
                allowed = COMMANDS if key == "command" else f"{key} = NAME or [NAMES]"
                _fail(source, where if "cases" in data else key, f"no {key} given", allowed)
        command = given["command"]
        algorithms = _names(source, at["algorithm"], given["algorithm"])
        known = _algorithms(command)
        for algorithm in algorithms:
            if algorithm not in known:
                _fail(source, at["algorithm"], f"{algorithm!r} is not one for {command}", known)
        env_specs = _names(source, at["env"], given["env"])
        own = {k: v for k, v in case.items() if k not in ("command", "algorithm", "env")}
        case_options = _options(source, where, own)
        for key in case_options:
            if key in grid_options:
                _fail(source, f"{where}.{key}", "also given in [grid]", "one of the two")
        options = {**grid_options, **case_options}
        parameters.update(dict.fromkeys(case_options))
        allowed = _command_options(command)
        for key in options:
            if key not in allowed:
                origin = "grid" if key in grid_options else where
                choices = [k for k in allowed if k not in (*SWEEP_OPTIONS, "seed")]
                _fail(
                    source,
                    f"{origin}.{key}",
                    f"{command} has no option --{key.replace('_', '-')}",
                    (k.replace("_", "-") for k in choices),
                )
        cell_seeds: list[int | None] = seeds if "seed" in allowed else [None]
        floats = _float_options(command)
        for key, values in options.items():  # alpha = 1 is alpha = 1.0: one cell, one id
            if key in floats:
                options[key] = [_as_float(v) for v in values]
        keys = list(options)
        for algorithm, env, values, seed in itertools.product(
            algorithms, env_specs, itertools.product(*(options[k] for k in keys)), cell_seeds
        ):
            params = tuple(sorted(zip(keys, values, strict=True)))
            cells.append(Cell(command, algorithm, env, params, seed, resources))

    if "seeds" in data and all(cell.seed is None for cell in cells):
        _fail(
            source,
            "seeds",
            f"no cell takes --seed ({', '.join(sorted({c.command for c in cells}))} is exact)",
            "leave seeds out, or sweep a command with --seed: "
            + ", ".join(c for c in COMMANDS if "seed" in _command_options(c)),
        )
    seen: dict[str, Cell] = {}
    for cell in cells:
        if cell.id in seen:
            _fail(
                source,
                "cells",
                f"the cell {cell.label()!r} is given twice (id {cell.id})",
                "cases and grid values that differ",
            )
        seen[cell.id] = cell
    for cell in cells:
        _check_argv(source, cell)
    # imported here: exactrl.sweep_report imports this module
    from exactrl.sweep_report import check_report_config

    check_report_config(report, {"command", "algorithm", "env", *parameters}, source)
    return Sweep(
        name=sweep_name,
        description=data.get("description", ""),
        text=text,
        cells=tuple(cells),
        parameters=tuple(parameters),
        report=report,
    )


def _free_name(path: str) -> str:
    """``path``, or ``path.1``, ``path.2``, ... : the first that does not exist."""
    candidate, k = path, 0
    while os.path.exists(candidate):
        k += 1
        candidate = f"{path}.{k}"
    return candidate


def _as_float(value: Scalar) -> Scalar:
    return float(value) if isinstance(value, int) and not isinstance(value, bool) else value


def _check_argv(source: str, cell: Cell) -> None:
    """Parse the cell's command line with the real parser: its message, naming the cell."""
    parser = _command_parser(cell.command)
    argv = cell.argv(os.devnull)[1:]
    try:
        with contextlib.redirect_stderr(io.StringIO()):
            parser.parse_args(argv)
    except InvalidInputError as error:
        _fail(source, f"cell {cell.label()!r}", str(error))
    except SystemExit:  # pragma: no cover - the project's parser raises instead of exiting
        _fail(source, f"cell {cell.label()!r}", "the command line does not parse")


# ------------------------------------------------------------------------------- one cell


def _flatten(record: Mapping[str, Any], prefix: str = RESULT) -> Row:
    """Every scalar leaf of a JSON record as ``prefix + "a.b.c"``; lists left out.

    >>> _flatten({"objective": 1.5, "exact": {"objective": 2.0}, "V": [1, 2], "solver": "numpy"})
    {'result.objective': 1.5, 'result.exact.objective': 2.0, 'result.solver': 'numpy'}
    """
    row: Row = {}
    for key, value in record.items():
        if isinstance(value, dict):
            row.update(_flatten(value, f"{prefix}{key}."))
        elif value is None or isinstance(value, bool | int | float):
            row[prefix + key] = value
        elif isinstance(value, str) and holds(value):  # a string the table can hold
            row[prefix + key] = value
    return row


def _now() -> str:
    return datetime.datetime.now(datetime.UTC).isoformat(timespec="milliseconds")


def _host() -> str:
    """This machine's name, as the table can hold it (a name of digits would read back as a
    number: it gets a ``host:`` prefix)."""
    name = socket.gethostname()
    return name if holds(name) else f"host:{' '.join(name.split())}"


def _version() -> str:
    """The exactrl version that made a row: a table filled over an upgrade says so."""
    from exactrl import __version__

    return __version__


def _row(
    cell: Cell,
    *,
    exit_code: int,
    error: str | None,
    attempts: int,
    time_s: float,
    record: Mapping[str, Any] | None = None,
) -> Row:
    """A row, its columns in the order of the module docstring ("The table")."""
    row: Row = {
        "cell_id": cell.id,
        "command": cell.command,
        "algorithm": cell.algorithm,
        "env": cell.env,
    }
    row.update(dict(cell.params))
    ok = exit_code == 0 and record is not None
    row.update(
        {
            "seed": cell.seed,
            "status": "ok" if ok else "failed",
            "exit_code": exit_code,
            "error": None if error is None else " ".join(error.split()),  # one line
            "attempts": attempts,
            "time_s": time_s,
            "host": _host(),
            "finished_at": _now(),
            "version": _version(),
        }
    )
    if record is not None:
        row.update(_flatten(record))
    return row


def _attempts_path(out_dir: str, cell_id: str) -> str:
    return os.path.join(out_dir, "attempts", cell_id)


def attempts_of(out_dir: str | os.PathLike, cell_id: str) -> int:
    """How many times the cell has been started in ``out_dir`` (the lines of
    ``DIR/attempts/<id>``), across processes and engines."""
    try:
        with open(_attempts_path(os.fspath(out_dir), cell_id), "rb") as f:
            return f.read().count(b"\n")
    except FileNotFoundError:
        return 0


def _start_attempt(out_dir: str, cell: Cell) -> int:
    """Append this start to ``DIR/attempts/<id>`` (one ``os.write`` with ``O_APPEND``) and
    write ``DIR/running/<id>.json``; return the attempt's number."""
    os.makedirs(os.path.join(out_dir, "attempts"), exist_ok=True)
    os.makedirs(os.path.join(out_dir, "running"), exist_ok=True)
    host, started = socket.gethostname(), _now()
    line = json.dumps({"pid": os.getpid(), "host": host, "started_at": started}) + "\n"
    fd = os.open(_attempts_path(out_dir, cell.id), os.O_WRONLY | os.O_APPEND | os.O_CREAT, 0o644)
    try:
        os.write(fd, line.encode("utf-8"))
        os.fsync(fd)
    finally:
        os.close(fd)
    attempt = attempts_of(out_dir, cell.id)
    running = {"pid": os.getpid(), "host": host, "started_at": started, "attempt": attempt}
    with atomic_open(running_path(out_dir, cell.id), "w") as f:
        json.dump(running, f)
    return attempt


def remove_running_leftovers(out_dir: str | os.PathLike) -> None:
    """Remove the temporary files (``.exactrl-*.tmp``, :mod:`exactrl._atomic`) that a worker
    killed while it wrote its running file leaves in ``DIR/running``; called once every worker
    has ended, so that no writer of the folder remains."""
    folder = os.path.join(os.fspath(out_dir), "running")
    for leftover in glob.glob(os.path.join(folder, ".exactrl-*.tmp")):
        with contextlib.suppress(FileNotFoundError):
            os.remove(leftover)


def running_path(out_dir: str | os.PathLike, cell_id: str) -> str:
    """``DIR/running/<id>.json``: the cell's ``{"pid", "host", "started_at", "attempt"}`` while
    it runs (an engine removes it when the worker that ran it died)."""
    return os.path.join(os.fspath(out_dir), "running", cell_id + ".json")


def _last_line(text: str) -> str | None:
    lines = [part.strip() for part in text.replace("\r", "\n").split("\n")]
    lines = [line for line in lines if line]
    return lines[-1] if lines else None


def _record(stdout: str) -> dict[str, Any] | None:
    """The command's JSON object: the last stdout line that parses as one."""
    for line in reversed(stdout.splitlines()):
        if line.startswith("{"):
            try:
                value = json.loads(line)
            except ValueError:
                continue
            if isinstance(value, dict):
                return value
    return None


def _set_threads(cell: Cell) -> None:
    """Torch threads ceil(cpus) for the commands that use torch (none imported otherwise)."""
    if cell.command not in ("train", "crosscheck"):
        return
    try:
        import torch
    except ImportError:  # the command itself says which extra to install
        return
    torch.set_num_threads(max(1, math.ceil(cell.resources.cpus)))


def execute_cell(cell: Cell, out_dir: str | os.PathLike) -> Row:
    """Run one cell in this process and return its row; a failed command is a failed row.

    ``exactrl.cli.main(cell.argv(out_dir))`` runs with stdout and stderr captured; the row's
    ``error`` is the command's last stderr line. While it runs, ``DIR/running/<id>.json`` holds
    ``{"pid", "host", "started_at", "attempt"}``.

    Raises
    ------
    KeyboardInterrupt
        The command was interrupted (exit 130): that is no result, so no row.

    Examples
    --------
    >>> import tempfile
    >>> folder = tempfile.mkdtemp()
    >>> row = execute_cell(Cell("solve", "vi", "nchain", (("gamma", 0.9),), None), folder)
    >>> row["status"], row["attempts"], row["result.gamma"], row["result.status"]
    ('ok', 1, 0.9, 'optimal')
    >>> bad = execute_cell(Cell("solve", "vi", "nchain:n=1", (), None), folder)
    >>> bad["status"], bad["exit_code"], bad["error"]
    ('failed', 2, 'exactrl: error: nchain: n must be an integer >= 2; got n = 1')
    """
    out_dir = os.fspath(out_dir)
    attempt = _start_attempt(out_dir, cell)
    try:
        _set_threads(cell)
        argv = cell.argv(out_dir)
        if cell.command == "train":
            os.makedirs(os.path.dirname(cell.run_dir(out_dir)), exist_ok=True)
        from exactrl import cli

        stdout, stderr = io.StringIO(), io.StringIO()
        start = time.perf_counter()
        with contextlib.redirect_stdout(stdout), contextlib.redirect_stderr(stderr):
            code = cli.main(argv)
        elapsed = time.perf_counter() - start
    finally:
        with contextlib.suppress(FileNotFoundError):
            os.remove(running_path(out_dir, cell.id))
    if code == EXIT_INTERRUPTED:
        raise KeyboardInterrupt
    record = _record(stdout.getvalue())
    error = None
    if code != 0:
        error = _last_line(stderr.getvalue()) or f"exit status {code}"
    elif record is None:
        error = "the command printed no JSON record on stdout"
    return _row(cell, exit_code=code, error=error, attempts=attempt, time_s=elapsed, record=record)


def died_row(
    cell: Cell, out_dir: str | os.PathLike, cause: str, exit_code: int, time_s: float
) -> Row:
    """The failed row of a cell whose worker died ``retries + 1`` times: ``worker died: ...``."""
    attempts = attempts_of(out_dir, cell.id)
    return _row(
        cell,
        exit_code=exit_code,
        error=f"worker died: {cause} (attempt {attempts})",
        attempts=attempts,
        time_s=time_s,
    )


def usable_cores() -> int:
    """The cores this process may run on (its CPU affinity: a batch scheduler's or a
    container's limit), else :func:`os.cpu_count`."""
    try:
        return max(1, len(os.sched_getaffinity(0)))
    except AttributeError:  # no sched_getaffinity (macOS, Windows)
        return max(1, os.cpu_count() or 1)


#: The thread-count variables of the BLAS and OpenMP libraries numpy, scipy and torch use, and
#: of exactrl's own DP kernels (:func:`exactrl._gauss_seidel.threads`).
THREAD_VARIABLES = (
    "OMP_NUM_THREADS",
    "OPENBLAS_NUM_THREADS",
    "MKL_NUM_THREADS",
    "EXACTRL_NUM_THREADS",
)


def worker_execute(cell: Cell, out_dir: str | os.PathLike) -> Row:
    """What an engine's worker runs for a cell: :func:`execute_cell`, with an exception of the
    sweep's own machinery (not of the command: a full disk) turned into the failed row ``sweep
    worker error: ...``, so that it is a row, not a crashed sweep."""
    try:
        return execute_cell(cell, out_dir)
    except Exception as error:
        return _row(
            cell,
            exit_code=1,
            error=f"sweep worker error: {type(error).__name__}: {error}",
            attempts=attempts_of(out_dir, cell.id),
            time_s=0.0,
        )


# ------------------------------------------------------------------------------ local engine


@contextlib.contextmanager
def _thread_variables(threads: int) -> Iterator[None]:
    """:data:`THREAD_VARIABLES` set to ``threads`` for the block (those the user set are kept)."""
    saved = {name: os.environ.get(name) for name in THREAD_VARIABLES}
    for name, value in saved.items():
        if value is None:
            os.environ[name] = str(threads)
    try:
        yield
    finally:
        for name, value in saved.items():
            if value is None:
                os.environ.pop(name, None)


def _exit_with_the_driver() -> None:
    """End this worker the moment the driver's process ends (a SIGKILL or the OOM killer gives
    the driver no time to stop its workers): an orphan would go on writing the run folder of a
    cell that a rerun starts again."""
    import multiprocessing
    import threading
    from multiprocessing.connection import wait

    parent = multiprocessing.parent_process()
    if parent is None:
        return

    def watch() -> None:
        wait([parent.sentinel])
        os._exit(1)

    threading.Thread(target=watch, daemon=True).start()


def _worker_main(conn: Any, out_dir: str) -> None:
    """A local worker: run the cells the driver sends until it sends None."""
    signal.signal(signal.SIGINT, signal.SIG_IGN)  # Ctrl-C is the driver's to handle
    _exit_with_the_driver()
    while True:
        try:
            cell = conn.recv()
        except EOFError:
            return
        if cell is None:
            return
        try:
            row = worker_execute(cell, out_dir)
        except KeyboardInterrupt:
            return
        conn.send(row)


def _death(exitcode: int | None) -> tuple[str, int]:
    """A worker's end as words and an exit code (128 + signal for a signal)."""
    if exitcode is not None and exitcode < 0:
        try:
            name = signal.Signals(-exitcode).name
        except ValueError:
            name = f"signal {-exitcode}"
        return f"the process running it was killed by {name}", 128 - exitcode
    if exitcode is None:
        return "the process running it stopped answering", 1
    return f"the process running it exited with status {exitcode}", exitcode


@contextlib.contextmanager
def _sigint_ignored() -> Iterator[None]:
    """SIGINT ignored in this process meanwhile (main thread only; elsewhere a no-op)."""
    import threading

    if threading.current_thread() is not threading.main_thread():
        yield
        return
    previous = signal.signal(signal.SIGINT, signal.SIG_IGN)
    try:
        yield
    finally:
        signal.signal(signal.SIGINT, previous)


@dataclasses.dataclass
class _Worker:
    process: Any
    conn: Any
    cell: Cell | None = None
    started: float = 0.0


def run_local(
    cells: Sequence[Cell],
    out_dir: str | os.PathLike,
    *,
    retries: int,
    on_row: Callable[[Row], None],
    jobs: int | None = None,
    address: str | None = None,
) -> None:
    """Run ``cells`` in ``jobs`` worker processes of this machine; ``on_row(row)`` for each.

    Parameters
    ----------
    cells : sequence of Cell
    out_dir : str or PathLike
        The sweep's folder (``running/``, ``attempts/``, ``runs/`` live there).
    retries : int
        A cell whose worker died is run again until its worker has died ``retries + 1`` times in
        this run (attempts of earlier, interrupted runs do not count, as for Ray's
        ``max_retries``), then it is a failed row ``worker died: ...``. A failed command is never
        retried (its row is its result).
    on_row : callable
        Called in this process with each row as it arrives.
    jobs : int, optional
        Worker processes (default :func:`usable_cores` divided by the largest ``ceil(cpus)``
        of the cells, at least 1).
    address : None
        Only for the Ray engine; must be None.
    """
    import multiprocessing
    from multiprocessing.connection import wait

    if address is not None:
        raise InvalidInputError("--address is for --engine ray; the local engine takes none")
    out_dir = os.fspath(out_dir)
    widest = max((math.ceil(cell.resources.cpus) for cell in cells), default=1)
    if jobs is None:  # as many cells at once as their declared cpus fit in the cores
        jobs = max(1, usable_cores() // widest)
    context = multiprocessing.get_context("spawn")
    queue: deque[Cell] = deque(cells)
    deaths: dict[str, int] = {}
    workers: list[_Worker] = []

    def start_worker() -> _Worker:
        parent, child = context.Pipe()
        process = context.Process(target=_worker_main, args=(child, out_dir), daemon=True)
        # inherited through exec: a worker ignores Ctrl-C from birth, and its BLAS/OpenMP
        # libraries start with the threads its widest cell declares
        with _sigint_ignored(), _thread_variables(widest):
            process.start()
        child.close()
        worker = _Worker(process, parent)
        workers.append(worker)
        return worker

    def lost(worker: _Worker) -> None:
        workers.remove(worker)
        worker.process.join(timeout=5)
        worker.conn.close()
        cell = worker.cell
        if cell is None:
            return
        with contextlib.suppress(FileNotFoundError):
            os.remove(running_path(out_dir, cell.id))
        deaths[cell.id] = deaths.get(cell.id, 0) + 1
        if deaths[cell.id] < retries + 1:  # per run, as Ray's max_retries
            queue.appendleft(cell)
            return
        cause, code = _death(worker.process.exitcode)
        on_row(died_row(cell, out_dir, cause, code, time.perf_counter() - worker.started))

    try:
        while queue or any(w.cell is not None for w in workers):
            for worker in [w for w in workers if w.cell is None and not w.process.is_alive()]:
                workers.remove(worker)  # died idle (after its last row): no cell to charge
                worker.conn.close()
            idle = [w for w in workers if w.cell is None]
            while queue and (idle or len(workers) < jobs):
                worker = idle.pop() if idle else start_worker()
                try:
                    worker.conn.send(queue[0])
                except OSError:  # an idle worker that died: replace it, the cell never started
                    workers.remove(worker)
                    worker.process.join(timeout=5)
                    worker.conn.close()
                    continue
                worker.cell, worker.started = queue.popleft(), time.perf_counter()
            busy = [w for w in workers if w.cell is not None]
            ready = set(wait([w.conn for w in busy] + [w.process.sentinel for w in busy]))
            for worker in busy:
                if worker.conn in ready:
                    try:
                        row = worker.conn.recv()
                    except (EOFError, OSError):
                        worker.process.join(timeout=5)
                        lost(worker)
                        continue
                    worker.cell = None
                    on_row(row)
                elif worker.process.sentinel in ready:
                    lost(worker)
    finally:
        # idle workers hold no state (a clean exit of one that imported torch takes seconds);
        # busy ones only at Ctrl-C or an error here, and their cells have no row yet
        for worker in workers:
            if worker.process.is_alive():
                worker.process.terminate()
        for worker in workers:
            worker.process.join(timeout=10)
            if worker.process.is_alive():  # pragma: no cover - a worker ignoring SIGTERM
                worker.process.kill()
                worker.process.join()
            if worker.cell is not None:
                with contextlib.suppress(FileNotFoundError):
                    os.remove(running_path(out_dir, worker.cell.id))
        remove_running_leftovers(out_dir)


# -------------------------------------------------------------------------------- the sweep


class SweepInterrupted(KeyboardInterrupt):
    """Ctrl-C during :func:`run_sweep`; ``counts`` is what it returns otherwise, with
    ``interrupted`` True. Every row written before it is kept."""

    def __init__(self, counts: dict[str, Any]) -> None:
        super().__init__()
        self.counts = counts

    def message(self) -> str:
        """``interrupted: K of N cells in DIR/results.csv; rerun the same command to resume``."""
        c = self.counts
        return (
            f"interrupted: {c['done']} of {c['cells']} cells in {c['table']}; rerun the same "
            "command to resume"
        )


class _ProgressBar:
    """``[####......] 12/40 cells, 1 failed, 0:12 elapsed, ~0:30 left`` on stderr: redrawn with
    ``\\r`` on a TTY, else a line each time another 5 % of the cells has finished."""

    WIDTH = 24

    def __init__(self, total: int, stream: TextIO | None) -> None:
        self.total, self.stream = total, stream
        self.done = self.failed = 0
        self.start = time.perf_counter()
        self.tty = bool(stream is not None and getattr(stream, "isatty", lambda: False)())
        self.step = max(1, math.ceil(PROGRESS_STEP * total))
        self.next_line = self.step
        self.drawn = 0

    def update(self, ok: bool) -> None:
        self.done += 1
        self.failed += not ok
        if self.stream is None:
            return
        if self.tty:
            line = self.line()
            self.stream.write("\r" + line.ljust(self.drawn))  # a shorter line wipes the last
            self.drawn = len(line)
        elif self.done >= self.next_line or self.done == self.total:
            self.stream.write(self.line() + "\n")
            self.next_line = (self.done // self.step + 1) * self.step
        self.stream.flush()

    def close(self) -> None:
        if self.stream is not None and self.tty and self.done:
            self.stream.write("\n")
            self.stream.flush()

    def line(self) -> str:
        elapsed = time.perf_counter() - self.start
        filled = self.WIDTH * self.done // max(1, self.total)
        bar = "#" * filled + "." * (self.WIDTH - filled)
        left = elapsed / self.done * (self.total - self.done) if self.done else 0.0
        return (
            f"[{bar}] {self.done}/{self.total} cells, {self.failed} failed, "
            f"{_clock(elapsed)} elapsed, ~{_clock(left)} left"
        )


def _clock(seconds: float) -> str:
    minutes, secs = divmod(round(seconds), 60)
    hours, minutes = divmod(minutes, 60)
    return f"{hours}:{minutes:02d}:{secs:02d}" if hours else f"{minutes}:{secs:02d}"


def _engine(engine: str) -> Callable[..., None]:
    if engine == "local":
        return run_local
    if engine != "ray":
        raise InvalidInputError(f"--engine must be local or ray; got {engine!r}")
    import importlib.util

    if importlib.util.find_spec("ray") is None:
        raise InvalidInputError(RAY_MISSING)
    try:
        from exactrl.sweep_ray import run_ray
    except ImportError as error:
        if (error.name or "").partition(".")[0] == "ray":
            raise InvalidInputError(RAY_MISSING) from None
        if error.name == "exactrl.sweep_ray":
            raise InvalidInputError(
                "the ray engine is not part of this installation of exactrl "
                "(exactrl/sweep_ray.py is missing); reinstall exactrl or use --engine local"
            ) from None
        raise
    return run_ray


def run_sweep(
    path: str | os.PathLike,
    out_dir: str | os.PathLike,
    *,
    engine: str = "local",
    jobs: int | None = None,
    address: str | None = None,
    retries: int = 2,
    retry_failed: bool = False,
    progress: bool = True,
    stream: TextIO | None = None,
) -> dict[str, Any]:
    """Run the sweep file at ``path`` into ``out_dir``, skipping the cells that have a row.

    Parameters
    ----------
    path : str or PathLike
        The sweep file (:func:`load_sweep`).
    out_dir : str or PathLike
        Made if missing: ``sweep.toml`` (the file's text), ``results.csv`` (the table),
        ``runs/<id>`` (train cells), ``running/`` and ``attempts/``.
    engine : {"local", "ray"}
    jobs : int, optional
        Local worker processes (default :func:`usable_cores` over the cells' ``ceil(cpus)``);
        for Ray, at most this many cells at once.
    address : str, optional
        The Ray cluster (None: a local instance).
    retries : int
        Extra attempts of a cell whose worker died (not of a failed command).
    retry_failed : bool
        Remove the failed rows of this sweep's cells first (atomically) and run those again.
    progress : bool
        Draw the progress bar on ``stream`` (default stderr).

    Returns
    -------
    dict
        ``cells`` (of the sweep), ``ran``, ``ok``, ``failed`` (this run), ``skipped`` (rows
        found), ``skipped_failed`` (failed rows kept), ``done`` (cells with a row now),
        ``time_s``, ``table``, ``name``.

    Raises
    ------
    InvalidInputError
        A bad sweep file or argument (nothing has run).
    SweepInterrupted
        Ctrl-C: the workers stopped, every row written kept.

    Examples
    --------
    >>> import pathlib, tempfile
    >>> folder = pathlib.Path(tempfile.mkdtemp())
    >>> lines = ['command = "solve"', 'algorithm = "vi"', 'env = "nchain"', "[grid]",
    ...          "gamma = [0.5, 0.9]"]
    >>> _ = (folder / "demo.toml").write_text("".join(line + chr(10) for line in lines))
    >>> counts = run_sweep(folder / "demo.toml", folder / "out", jobs=1, progress=False)
    >>> counts["ok"], counts["failed"], counts["skipped"]
    (2, 0, 0)
    >>> run_sweep(folder / "demo.toml", folder / "out", progress=False)["skipped"]  # resumed
    2
    """
    start = time.perf_counter()
    run_engine = _engine(engine)
    if isinstance(retries, bool) or not isinstance(retries, int) or retries < 0:
        raise InvalidInputError(f"--retries must be an integer >= 0; got {retries!r}")
    if jobs is not None and (isinstance(jobs, bool) or not isinstance(jobs, int) or jobs < 1):
        raise InvalidInputError(f"--jobs must be an integer >= 1; got {jobs!r}")
    if engine == "local" and address is not None:
        raise InvalidInputError("--address is for --engine ray; the local engine takes none")
    sweep = load_sweep(path)
    out_dir = os.fspath(out_dir)
    if os.path.exists(out_dir) and not os.path.isdir(out_dir):
        raise InvalidInputError(f"--out {out_dir!r} is a file; give a folder for the sweep")
    os.makedirs(out_dir, exist_ok=True)
    with _lock(out_dir):
        return _run_sweep(
            sweep,
            out_dir,
            run_engine,
            start,
            jobs,
            address,
            retries,
            retry_failed,
            (stream or sys.stderr) if progress else None,
        )


@contextlib.contextmanager
def _lock(out_dir: str) -> Iterator[None]:
    """Hold ``DIR/lock`` (:func:`fcntl.flock`, released when the process ends however it
    ends): a second sweep in the same folder would run the same cells twice."""
    try:
        import fcntl
    except ImportError:  # pragma: no cover - not POSIX: no lock
        yield
        return
    path = os.path.join(out_dir, "lock")
    with open(path, "a+", encoding="utf-8") as f:
        try:
            fcntl.flock(f.fileno(), fcntl.LOCK_EX | fcntl.LOCK_NB)
        except BlockingIOError:
            f.seek(0)
            holder = f.read().strip() or "?"
            raise InvalidInputError(
                f"{out_dir}: another exactrl sweep is running in this folder (pid {holder}); "
                "wait for it to finish or give another --out"
            ) from None
        f.truncate(0)
        f.write(str(os.getpid()))
        f.flush()
        try:
            yield
        finally:
            fcntl.flock(f.fileno(), fcntl.LOCK_UN)


def _run_sweep(
    sweep: Sweep,
    out_dir: str,
    run_engine: Callable[..., None],
    start: float,
    jobs: int | None,
    address: str | None,
    retries: int,
    retry_failed: bool,
    stream: TextIO | None,
) -> dict[str, Any]:
    """:func:`run_sweep` once the folder is locked."""
    with atomic_open(os.path.join(out_dir, SWEEP_NAME), "w") as f:
        f.write(sweep.text)
    table_path = os.path.join(out_dir, TABLE_NAME)
    ids = {cell.id for cell in sweep.cells}
    if retry_failed:
        failed = {
            row["cell_id"]
            for row in read_table(table_path)
            if row.get("cell_id") in ids and row.get("status") != "ok"
        }
        for cell_id in failed:  # a retried train cell starts afresh, not from the failed run
            run = os.path.join(out_dir, "runs", cell_id)
            if os.path.isdir(run):
                os.replace(run, _free_name(run + ".failed"))
        drop_rows(table_path, failed)
    status = {row["cell_id"]: row.get("status") for row in read_table(table_path)}
    todo = [cell for cell in sweep.cells if cell.id not in status]
    skipped = [status[cell.id] for cell in sweep.cells if cell.id in status]
    counts: dict[str, Any] = {
        "name": sweep.name,
        "cells": len(sweep.cells),
        "ran": 0,
        "ok": 0,
        "failed": 0,
        "skipped": len(skipped),
        "skipped_failed": sum(s != "ok" for s in skipped),
        "done": len(skipped),
        "time_s": 0.0,
        "table": table_path,
        "interrupted": False,
    }
    table = Table(table_path)
    bar = _ProgressBar(len(todo), stream)

    def on_row(row: Row) -> None:
        table.append(row)
        ok = row.get("status") == "ok"
        counts["ran"] += 1
        counts["done"] += 1
        counts["ok" if ok else "failed"] += 1
        bar.update(ok)

    try:
        if todo:
            run_engine(todo, out_dir, retries=retries, on_row=on_row, jobs=jobs, address=address)
    except KeyboardInterrupt:
        bar.close()
        # from the table, not the counter: Ctrl-C can land between a row's write and its count
        counts["done"] = len(ids & {row["cell_id"] for row in read_table(table_path)})
        counts["interrupted"] = True
        counts["time_s"] = time.perf_counter() - start
        raise SweepInterrupted(counts) from None
    bar.close()
    counts["time_s"] = time.perf_counter() - start
    return counts
