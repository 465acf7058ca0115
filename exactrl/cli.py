"""The ``exactrl`` command line (``DESIGN.md``, "Command line contract").

::

    exactrl solve ALGORITHM ENV [--gamma G] [--tol T] [--max-iter N] [--solver S] [--json]
    exactrl list [--json]
    exactrl export ENV out.npz [--gamma G]
    exactrl train ALG ENV [...]       # torch learners: exactrl/cli_train.py
    exactrl crosscheck ALG ENV [...]
    exactrl dataset make|list [...]   # MuJoCo datasets in Minari's format: exactrl/cli_dataset.py
    exactrl sweep FILE [...]          # sweeps of these commands: exactrl/cli_sweep.py

Errors are one line on stderr saying what is wrong and how to fix it; the exit status is 2 for bad
input and 1 for a solver that failed. No traceback reaches the user unless ``EXACTRL_DEBUG=1``.
"""

from __future__ import annotations

import argparse
import dataclasses
import gc
import importlib
import json
import math
import os
import sys
import threading
import time
import traceback
import warnings
from collections.abc import Callable, Mapping, Sequence
from typing import Any, NoReturn, TextIO

import numpy as np

from exactrl import envs
from exactrl._atomic import atomic_open, check_target
from exactrl.algorithms import ALGORITHMS, AlgorithmSpec, Option, get_algorithm
from exactrl.errors import ExactRLError, InvalidInputError, SolverError
from exactrl.mdp import TabularMDP, require_discounted
from exactrl.solution import Solution

__all__ = ["main"]

EXIT_OK, EXIT_SOLVER_FAILED, EXIT_BAD_INPUT = 0, 1, 2

#: Solves that run longer than this print a progress line on stderr.
PROGRESS_AFTER_S = 2.0
#: States shown in the readable table before it is cut (``--json`` has them all).
TABLE_ROWS = 20
#: A policy row within this of one-hot is printed as its action (the LP's p has ~1e-12 noise).
DETERMINISTIC_ATOL = 1e-9


#: ``--out`` of solve and sample; the layout of the .npz is :func:`_npz_arrays` (and the README).
OUT_HELP = (
    "also write the result to PATH, atomically. PATH.npz: binary arrays under the JSON's keys, "
    "read with numpy.load(PATH, allow_pickle=False): V (S,), Q (S, A), policy (S, A) as float64 "
    "(-inf kept), the numbers as 0-d arrays, algorithm/env/solver/status as 0-d strings, each "
    "certificate entry as certificate.NAME (a nested entry as KEY.NAME); any other name: the JSON"
)


class _ArgumentParser(argparse.ArgumentParser):
    """argparse with one-line errors raised as InvalidInputError instead of usage + exit."""

    def error(self, message: str) -> NoReturn:
        raise InvalidInputError(f"{message} (see '{self.prog} --help')")


class _LazyHelp(str):
    """A help text computed only when ``--help`` prints it (the defaults some options read from
    their function's signature need that function imported)."""

    def __new__(cls, make: Callable[[], str]) -> _LazyHelp:
        text = super().__new__(cls, "(computed for --help)")
        text.make = make
        return text


class _HelpFormatter(argparse.HelpFormatter):
    """Resolves :class:`_LazyHelp` texts."""

    def _get_help_string(self, action: argparse.Action) -> str | None:
        text = action.help
        return text.make().replace("%", "%%") if isinstance(text, _LazyHelp) else text


def _option_help(takers: list[tuple[str, Option]]) -> str:
    """``HELP (default D1 for a, b; D2 for c)``, with each algorithm's actual default."""
    by_default: dict[str, list[str]] = {}
    for algorithm, option in takers:
        value = get_algorithm(algorithm).default(option)
        if value is None and _REQUIRED in option.help:
            continue  # no default to show: the help says it must be given
        by_default.setdefault(str(value), []).append(algorithm)
    if not by_default:
        names = ", ".join(algorithm for algorithm, _ in takers)
        return takers[0][1].help.replace(_REQUIRED, f"(required for {names})")
    defaults = "; ".join(f"{d} for {', '.join(names)}" for d, names in by_default.items())
    return f"{takers[0][1].help} (default {defaults})"


#: How an option's help says that it has no default (``bi --horizon``).
_REQUIRED = "(required)"


def _build_parser(argv: Sequence[str] | None = None) -> argparse.ArgumentParser:
    parser = _ArgumentParser(
        prog="exactrl",
        description="Exact answers for the objectives of (offline) reinforcement learning.",
    )
    commands = parser.add_subparsers(
        dest="command", metavar="COMMAND", parser_class=_ArgumentParser
    )
    commands.required = True

    solve = commands.add_parser(
        "solve",
        formatter_class=_HelpFormatter,
        help="solve an MDP exactly and print the certified answer",
        description=(
            "Solve ENV with ALGORITHM and print V*, the policy, the objective, the certificate "
            "and the time. Algorithms: "
            + "; ".join(f"{s.name}: {s.summary}" for s in ALGORITHMS.values())
            + ". The LP (CVXPY) is for small MDPs, up to about 10^4 state-action pairs; its "
            "direct HiGHS route (--solver highs-simplex) solves a 10^5-state maze in about a "
            "second, started from MPI's policy (a minute with --warm-start off); use pi or mpi "
            "beyond that."
        ),
    )
    solve.add_argument("algorithm", metavar="ALGORITHM", help="one of: " + ", ".join(ALGORITHMS))
    solve.add_argument("env", metavar="ENV", help="name[:key=value,...], gym:ID or a .npz path")
    solve.add_argument("--gamma", type=float, help="discount in [0, 1] (default: the env's)")
    for name, takers in _options_by_name().items():
        first = takers[0][1]
        solve.add_argument(
            first.flag,
            dest=name,
            type=first.type,
            default=None,
            help=_LazyHelp(lambda takers=takers: _option_help(takers)),
        )
    solve.add_argument(
        "--behavior",
        metavar="SPEC",
        help="offline algorithms: the true MDP with this behaviour policy: uniform, optimal, "
        "epsilon:E ((1-E) optimal + E uniform) or always:A (default: always:0 on lineworld, "
        "else uniform)",
    )
    solve.add_argument(
        "--dataset",
        metavar="SPEC",
        help="offline algorithms: the empirical MDP of a dataset: umaze-iql (1 optimal + 99 "
        "uniform episodes), POLICY[,episodes=N][,horizon=H][,seed=S] or a saved PATH.npz",
    )
    solve.add_argument("--json", action="store_true", help="print one JSON object")
    solve.add_argument("--out", metavar="PATH", help=OUT_HELP)

    sample = commands.add_parser(
        "sample",
        help="run the sampled version of an algorithm and measure its distance to the exact one",
        description=(
            "qreps/reps: sample N transitions from p0 (the occupancy of the uniform policy), run "
            "the sampled algorithm on them and compare with the exact step on the same p0: "
            "distance_to_exact = max |Q_sampled - Q_exact| over the supported pairs, up to the "
            "gauge (the duals are flat along Q + c). For qreps: MinMax-Q-REPS (--sampler eg|br) "
            "and the minimizer of the empirical LBE, and the bias of the empirical LBE itself "
            "(its population limit against the exact LBE). For reps: sample-based REPS with "
            "the weighted-NLL policy fit. iql/eiql/cql: minibatch SGD on a dataset's "
            "transitions (--dataset, --steps), compared with the exact fixed point of the "
            "dataset's empirical MDP (distance_to_exact = max |Q_sampled - Q_exact| and |V - "
            "V_exact| on the data's support; EIQL's pairs outside it keep Q = 0)."
        ),
    )
    sample.add_argument("algorithm", metavar="ALGORITHM", help="one of: " + ", ".join(SAMPLED))
    sample.add_argument("env", metavar="ENV", help="name[:key=value,...], gym:ID or a .npz path")
    sample.add_argument("--gamma", type=float, help="discount in [0, 1) (default: the env's)")
    sample.add_argument(
        "--transitions", type=int, help=f"qreps/reps: N (default {SAMPLE_TRANSITIONS})"
    )
    sample.add_argument(
        "--sampler", help="qreps: eg (exponentiated gradient, the default) or br (best response)"
    )
    sample.add_argument("--seed", type=int, default=0, help="random seed, >= 0 (default 0)")
    sample.add_argument("--eta", type=float, help="qreps/reps: eta (default: the exact one's)")
    sample.add_argument(
        "--alpha", type=float, help="qreps/cql: alpha (default: the exact algorithm's)"
    )
    sample.add_argument(
        "--steps",
        type=int,
        help=f"qreps: MinMax rounds T (default {MINMAX_STEPS}); iql/eiql/cql: SGD steps "
        f"(default {OFFLINE_STEPS})",
    )
    sample.add_argument("--tau", type=float, help="iql/eiql: expectile level (default: exact's)")
    sample.add_argument("--p", type=float, help="eiql: out-of-sample probability (default 0.1)")
    sample.add_argument(
        "--dataset",
        metavar="SPEC",
        help="iql/eiql/cql: the dataset, as for solve (default: 100 episodes of the default "
        "behaviour policy, always:0 on lineworld, else uniform)",
    )
    sample.add_argument("--json", action="store_true", help="print one JSON object")
    sample.add_argument("--out", metavar="PATH", help=OUT_HELP)

    listing = commands.add_parser("list", help="list algorithms and environments")
    listing.add_argument("--json", action="store_true", help="print one JSON object")

    export = commands.add_parser("export", help="write an environment's MDP as .npz")
    export.add_argument("env", metavar="ENV")
    export.add_argument("path", metavar="OUT.npz")
    export.add_argument("--gamma", type=float, help="discount in [0, 1] (default: the env's)")

    from exactrl import cli_train  # torch only for a train/crosscheck command line

    cli_train.add_parsers(commands, list(sys.argv[1:] if argv is None else argv))
    from exactrl import cli_dataset  # mujoco/minari only inside its handler

    cli_dataset.add_parser(commands)
    from exactrl import cli_sweep  # the sweep engines only inside its handler

    cli_sweep.add_parser(commands, list(sys.argv[1:] if argv is None else argv))
    return parser


# --------------------------------------------------------------------------------------- progress


class _Progress:
    """Prints elapsed time (and the solver's last iteration/residual) once a solve passes 2 s."""

    def __init__(self, label: str, stream: TextIO) -> None:
        self.label = label
        self.stream = stream
        self.latest = ""
        self._done = threading.Event()
        self._thread = threading.Thread(target=self._run, daemon=True)
        self._start = time.perf_counter()
        self._printed = False

    def update(self, iteration: int, residual: float) -> None:
        self.latest = f", iteration {iteration}, residual {residual:.2e}"

    def _run(self) -> None:
        interval = 0.5 if self.stream.isatty() else 5.0
        if self._done.wait(PROGRESS_AFTER_S):
            return
        while True:
            elapsed = time.perf_counter() - self._start
            line = f"exactrl: {self.label}: {elapsed:.0f} s{self.latest}"
            end = "\r" if self.stream.isatty() else "\n"
            self.stream.write(line.ljust(72) + end)
            self.stream.flush()
            self._printed = True
            if self._done.wait(interval):
                return

    def __enter__(self) -> _Progress:
        self._thread.start()
        return self

    def __exit__(self, *exc: object) -> None:
        self._done.set()
        self._thread.join()
        if self._printed and self.stream.isatty():
            self.stream.write(" " * 72 + "\r")
            self.stream.flush()


# ---------------------------------------------------------------------------------------- solving


def _options_by_name() -> dict[str, list[tuple[str, Option]]]:
    """Each option name, with the algorithms that take it and their own Option records."""
    takers: dict[str, list[tuple[str, Option]]] = {}
    for spec in ALGORITHMS.values():
        for option in spec.options:
            takers.setdefault(option.name, []).append((spec.name, option))
    return takers


def _make_env(args: argparse.Namespace, stderr: TextIO) -> TabularMDP:
    """``envs.make(args.env, gamma=args.gamma)``, with a note on stderr for each optional key an
    ``.npz`` file lacks (gamma, nu0): the default used instead."""
    mdp = envs.make(args.env, gamma=args.gamma)
    path = args.env.strip()
    if _is_npz(path):
        from exactrl.envs.npz import missing_defaults

        for key, default in missing_defaults(path).items():
            if key == "gamma" and args.gamma is not None:
                continue
            how = "pass --gamma" if key == "gamma" else "add nu0 to the file"
            stderr.write(f"exactrl: note: {path} has no {key}; using {default} ({how} to set it)\n")
    return mdp


def _algorithm_kwargs(spec: AlgorithmSpec, args: argparse.Namespace) -> dict[str, Any]:
    """The options the user set, checked against those the algorithm takes."""
    accepted = {option.name for option in spec.options}
    kwargs = {}
    for name, takers in _options_by_name().items():
        value = getattr(args, name)
        if value is None:
            continue
        if name not in accepted:
            raise InvalidInputError(
                f"{takers[0][1].flag} does not apply to {spec.name}; it applies to: "
                + ", ".join(algorithm for algorithm, _ in takers)
            )
        kwargs[name] = value
    return kwargs


def _translate(
    spec: AlgorithmSpec, mdp: TabularMDP, env: str, kwargs: dict[str, Any]
) -> dict[str, Any]:
    """Turn the command-line-only options into the solver's arguments.

    ``--features tabular|coarse:B`` becomes ``phi``/``psi`` (coarse: B x B blocks of a gridmaze's
    cells), ``--method cvxpy`` becomes ``step=`` the CVXPY step from :mod:`lp_models` (imported
    here, by name: the core never imports it).
    """
    kwargs = dict(kwargs)
    features = kwargs.pop("features", "tabular")
    if features != "tabular":
        from exactrl import features as feature_maps

        kind, _, block = features.partition(":")
        maze = envs.geometry(env)
        if kind != "coarse" or not block.isdigit() or int(block) < 1:
            raise InvalidInputError(
                f"--features must be 'tabular' or 'coarse:B' with a block size B >= 1; "
                f"got {features!r}"
            )
        if maze is None:
            raise InvalidInputError(
                f"--features {features} needs a gridmaze ENV (its cells are what is blocked); "
                f"got {env!r}; use --features tabular"
            )
        phi, psi = feature_maps.gridmaze_coarse(maze, int(block))
        kwargs[spec.features] = phi if spec.features == "phi" else psi
    method = kwargs.pop("method", "lbfgs")
    if method == "cvxpy":
        module_name, function_name = spec.cvxpy_step.split(":")
        kwargs["step"] = getattr(importlib.import_module(module_name), function_name)
    elif method != "lbfgs":
        raise InvalidInputError(f"--method must be lbfgs or cvxpy; got {method!r}")
    return kwargs


def _policy_value(mdp: TabularMDP, solution: Solution) -> float:
    from exactrl import dp

    if "policy_t" in solution.extras:  # finite horizon: the time-indexed policy over T stages
        V_t = solution.extras["V_t"]
        return float(
            mdp.nu0 @ dp.finite_horizon_evaluation(mdp, solution.extras["policy_t"], V_t[-1])[0]
        )
    return dp.policy_value(mdp, solution.policy)


def _to_json_value(value: Any) -> Any:
    """numpy → JSON: arrays to lists, non-finite floats (unreachable, -inf) to null.

    A float array is converted whole, not value by value: ``tolist`` (in C) after its non-finite
    entries are replaced by ``None`` through an object array, so the 3.2·10^6 Q values of
    ``gridmaze:size=1000`` take a fraction of a second, not ~15 s. The result is the same as the
    value-by-value route (``tests/test_cli_output.py`` checks it against that route).
    """
    if isinstance(value, np.ndarray):
        if value.ndim == 0:
            return _to_json_value(value.item())
        if value.dtype.kind == "f":
            finite = np.isfinite(value)
            if not finite.all():
                value = value.astype(object)
                value[~finite] = None
            return value.tolist()
        if value.dtype.kind in "biuU":  # tolist gives bool, int, str: JSON as they are
            return value.tolist()
        return [_to_json_value(v) for v in value.tolist()]
    if isinstance(value, list | tuple):
        return [_to_json_value(v) for v in value]
    if isinstance(value, dict):
        return {str(k): _to_json_value(v) for k, v in value.items()}
    if isinstance(value, np.generic):
        value = value.item()
    if isinstance(value, float) and not math.isfinite(value):
        return None
    return value


#: Values of the sample by which :func:`_array_json` judges whether an array repeats its values.
DISTINCT_SAMPLE = 4096


def _array_json(array: np.ndarray) -> str | None:
    """The JSON text of a numeric array, or None where :func:`json.dumps` should write it.

    Exactly ``json.dumps(_to_json_value(array))``, made by numpy rather than one Python call per
    value: each distinct value is written once (floats by ``float.__repr__``, the shortest text
    that reads back to the same float64, which is what :mod:`json` writes; non-finite ones as
    ``null``), then the values' texts are gathered by index and the brackets added per axis.
    Distinct is by bit pattern, so ``-0.0`` stays ``-0.0``. Value functions of large MDPs repeat
    few values (a maze's V depends on the distance to the goal only): 3.2·10^6 Q values of
    ``gridmaze:size=1000`` hold ~2·10^3 distinct ones. Where most values are distinct (judged on
    an evenly strided sample) the sort would not pay: None, and :func:`json.dumps` writes them.
    """
    kind = array.dtype.kind
    if array.ndim == 0 or array.size == 0 or kind not in "biuf" or array.dtype.itemsize > 8:
        return None
    if kind == "f":  # by bit pattern: -0.0 is not 0.0
        keys = np.ascontiguousarray(array, dtype=np.float64).reshape(-1).view(np.int64)
    else:
        keys = array.reshape(-1)
    sample = keys[:: max(1, keys.size // DISTINCT_SAMPLE)]
    if keys.size > DISTINCT_SAMPLE and 2 * np.unique(sample).size > sample.size:
        return None
    unique, inverse = np.unique(keys, return_inverse=True)
    if kind == "f":
        unique = unique.view(np.float64)
        texts = np.array(list(map(float.__repr__, unique.tolist())), dtype=object)
        texts[~np.isfinite(unique)] = "null"
    elif kind == "b":
        texts = np.where(unique, "true", "false").astype(object)
    else:
        texts = np.array(list(map(int.__repr__, unique.tolist())), dtype=object)
    tokens = texts[inverse.reshape(array.shape)]
    for axis in range(array.ndim):
        # The values whose indices from `axis` on are all first open a list at that depth, those
        # whose indices from `axis` on are all last close one.
        first = (slice(None),) * axis + (0,) * (array.ndim - axis)
        last = (slice(None),) * axis + (-1,) * (array.ndim - axis)
        tokens[first] = "[" + tokens[first]
        tokens[last] = tokens[last] + "]"
    return ", ".join(tokens.reshape(-1).tolist())


def _json_line(value: Any) -> str:
    """The JSON text of a record (or any value) on one line; the same text as ``json.dumps``.

    Strict JSON (no NaN or Infinity can remain: non-finite values are ``null``); floats
    round-trip exactly. Numeric arrays, also inside nested mappings, go through
    :func:`_array_json`, the rest through :func:`_to_json_value` and :func:`json.dumps`.
    """
    if isinstance(value, Mapping):
        items = (f"{json.dumps(str(k))}: {_json_line(v)}" for k, v in value.items())
        return "{" + ", ".join(items) + "}"
    if isinstance(value, np.ndarray):
        text = _array_json(value)
        if text is not None:
            return text
    collecting = gc.isenabled()
    gc.disable()  # tolist of a large array makes ~S lists: no use tracing them for cycles
    try:
        return json.dumps(_to_json_value(value), allow_nan=False)
    finally:
        if collecting:
            gc.enable()


def _npz_arrays(record: Mapping[str, Any], prefix: str = "") -> dict[str, np.ndarray]:
    """``record`` as named arrays that ``np.load(allow_pickle=False)`` reads (no object arrays).

    Arrays stay as they are (non-finite values included: -inf stays -inf); numbers become 0-d
    arrays, strings 0-d unicode arrays; a nested mapping's entries become ``KEY.NAME``; anything
    else (a ragged list, None) becomes its JSON text, a 0-d string.
    """
    arrays: dict[str, np.ndarray] = {}
    for key, value in record.items():
        name = f"{prefix}{key}"
        if isinstance(value, Mapping):
            arrays.update(_npz_arrays(value, f"{name}."))
            continue
        try:
            array = np.asarray(value)
        except (ValueError, TypeError, OverflowError):  # ragged or unconvertible
            array = np.asarray(None)
        if array.dtype.kind == "O":
            array = np.asarray(_json_line(value))
        arrays[name] = array
    return arrays


def _is_npz(path: str) -> bool:
    """Whether a path ends in ``.npz`` (any case), the test :func:`exactrl.envs.make` applies."""
    return path.strip().lower().endswith(".npz")


def _check_out(path: str | None) -> None:
    """Refuse an ``--out`` that cannot be written before the solve, not after it."""
    if path is None:
        return
    if not path.strip():
        raise InvalidInputError(
            f"--out needs a file name: PATH.npz (V, Q, policy and the scalars as arrays) or "
            f"PATH.json (the JSON record); got {path!r}"
        )
    try:
        check_target(path)
    except InvalidInputError as error:
        raise InvalidInputError(f"--out: {error}") from None


def solution_record(
    solution: Solution, mdp: TabularMDP, env: str, policy_value: float
) -> dict[str, Any]:
    """The JSON object of ``DESIGN.md``: the contract's keys first, then the algorithm's extras.

    The arrays stay numpy arrays (no copy: building the record costs nothing, whatever S);
    :func:`_json_line` turns it into the JSON text, :func:`_npz_arrays` into the ``.npz`` file,
    and only when ``--json`` or ``--out`` asks for them.
    """
    record: dict[str, Any] = {
        "algorithm": solution.algorithm,
        "env": env,
        "gamma": mdp.gamma,
        "num_states": mdp.num_states,
        "num_actions": mdp.num_actions,
        "V": solution.V,
        "Q": solution.Q,
        "policy": solution.policy,
        "objective": solution.objective,
        "policy_value": policy_value,
        "certificate": dict(solution.certificate),
        "solver": solution.solver,
        "status": solution.status,
        "iterations": solution.iterations,
        "time_s": solution.time_s,
    }
    for key, value in solution.extras.items():
        record.setdefault(key, value)
    return record


def _format_table(solution: Solution, mdp: TabularMDP, env: str, policy_value: float) -> str:
    gamma_note = " (average reward)" if mdp.gamma == 1.0 else ""
    value_note = "average reward" if mdp.gamma == 1.0 else "<nu0, V^pi>"
    if "horizon" in solution.extras:  # finite horizon: gamma = 1 is the undiscounted total reward
        gamma_note = f", horizon T = {solution.extras['horizon']} (V and policy of stage t = 0)"
        value_note = "<nu0, V_0^pi> over the T stages"
    lines = [
        f"{solution.algorithm} on {env}: S = {mdp.num_states}, A = {mdp.num_actions}, "
        f"gamma = {mdp.gamma:g}{gamma_note}",
        f"  status       {solution.status} ({solution.solver}, {solution.iterations} iterations, "
        f"{solution.time_s:.3f} s)",
        f"  objective    {solution.objective:.10g}",
        f"  policy value {policy_value:.10g}   ({value_note} of the returned policy, exact)",
        "  certificate  "
        + "\n               ".join(f"{k} = {v:.3g}" for k, v in solution.certificate.items()),
        "",
        f"  {'s':>6}  {'V(s)':>16}  policy",
    ]
    S = mdp.num_states
    for s in range(min(S, TABLE_ROWS)):
        row = solution.policy[s]
        if np.max(row) >= 1.0 - DETERMINISTIC_ATOL:
            action = f"a = {int(np.argmax(row))}"
        else:
            action = "[" + ", ".join(f"{x:.3f}" for x in row) + "]"
        lines.append(f"  {s:>6}  {solution.V[s]:>16.10g}  {action}")
    if S > TABLE_ROWS:
        lines.append(f"  ... {S - TABLE_ROWS} more states (--json prints them all)")
    return "\n".join(lines)


def default_behavior(env: str) -> str:
    """The behaviour policy an offline algorithm gets without ``--behavior``/``--dataset``.

    Lineworld's is always left (``DESIGN.md``, cql-value-optimization.txt §5.1); every other
    environment's is uniform.
    """
    name = env.strip().partition(":")[0]
    return "always:0" if name == "lineworld" else "uniform"


def _offline_problem(
    spec: AlgorithmSpec, args: argparse.Namespace, mdp: TabularMDP, kwargs: dict[str, Any]
) -> tuple[TabularMDP, np.ndarray, dict[str, Any], dict[str, Any]]:
    r"""``(mdp to solve, pi_b, kwargs, record entries)`` of an offline algorithm.

    ``--behavior SPEC``: the true MDP and the behaviour policy SPEC. ``--dataset SPEC``: the
    empirical MDP of the dataset (:func:`exactrl.datasets.empirical_mdp`) and its count-based
    :math:`\hat\pi_b`; for EIQL's ``--unseen model`` the model of the pairs the data miss is the
    true MDP (the "true model on toy domains" option).
    """
    from exactrl import datasets

    if args.behavior is not None and args.dataset is not None:
        raise InvalidInputError(
            "--behavior and --dataset exclude each other: --behavior SPEC solves the true MDP "
            "with a known behaviour policy, --dataset SPEC the empirical MDP of a dataset"
        )
    if args.dataset is None:
        behavior = args.behavior or default_behavior(args.env)
        return mdp, datasets.behavior_policy(mdp, behavior), kwargs, {"behavior": behavior}
    data = datasets.dataset_from_spec(mdp, args.dataset)
    empirical = datasets.empirical_mdp(data, gamma=mdp.gamma, nu0=mdp.nu0, actions=mdp.actions)
    kwargs = dict(kwargs)
    if spec.name == "eiql" and kwargs.get("unseen", "model") == "model":
        kwargs["model"] = mdp
    entries = {
        "dataset": args.dataset,
        "transitions": len(data),
        "episodes": data.num_episodes,
        "unseen_pairs": int(empirical.unseen.sum()),
        "never_left_states": int(empirical.never_left.sum()),
    }
    return empirical.mdp, empirical.pi_b, kwargs, entries


def _optimal_value(mdp: TabularMDP) -> float:
    r""":math:`J^* = \langle\nu_0, V^*\rangle` of the true MDP (policy iteration, certified at
    what float64 allows: :func:`exactrl._duals.reference_tol`)."""
    from exactrl._duals import optimal_reference

    return optimal_reference(mdp)[0]


def _solve(args: argparse.Namespace, stdout: TextIO, stderr: TextIO) -> int:
    spec = get_algorithm(args.algorithm)
    kwargs = _algorithm_kwargs(spec, args)
    if not spec.offline and (args.behavior is not None or args.dataset is not None):
        offline = ", ".join(s.name for s in ALGORITHMS.values() if s.offline)
        flag = "--behavior" if args.behavior is not None else "--dataset"
        raise InvalidInputError(
            f"{flag} applies only to the offline algorithms ({offline}); {spec.name} solves the "
            "MDP itself"
        )
    mdp = _make_env(args, stderr)
    if spec.finite_horizon:  # a finite sum: gamma = 1 is meaningful; the solver asks for T
        kwargs.setdefault("horizon", None)
    elif not spec.average_reward:
        require_discounted(mdp.gamma, spec.name)  # before any solver is imported or run
    kwargs = _translate(spec, mdp, args.env, kwargs)
    entries: dict[str, Any] = {}
    if spec.offline:
        problem, pi_b, kwargs, entries = _offline_problem(spec, args, mdp, kwargs)
        arguments: tuple[Any, ...] = (problem, pi_b)
    else:
        arguments = (mdp,)
    solver: Callable[..., Solution] = spec.load()
    with _Progress(f"{spec.name} on {args.env} (S = {mdp.num_states})", stderr) as progress:
        if spec.progress:
            kwargs["progress"] = progress.update
        solution = solver(*arguments, **kwargs)
        policy_value = _policy_value(mdp, solution)
        if spec.offline:
            entries["optimal_value"] = _optimal_value(mdp)
    record = solution_record(solution, mdp, args.env, policy_value)
    record.update(entries)

    def table() -> str:
        text = _format_table(solution, mdp, args.env, policy_value)
        if spec.offline:
            return _offline_lines(text, entries)
        if "history" in solution.extras and "policy_gap" in solution.certificate:
            return _iterated_lines(text, solution)
        return text

    return _emit(args, record, stdout, table)


def _emit(
    args: argparse.Namespace, record: dict[str, Any], stdout: TextIO, text: Callable[[], str]
) -> int:
    """Write ``record`` to ``--out``, then print it (``--json``) or ``text()``.

    ``--out PATH.npz`` writes the arrays (:func:`_npz_arrays`), any other name the JSON line; both
    atomically. The record is converted only for what is asked: the table converts nothing.
    """
    out = getattr(args, "out", None)
    line = _json_line(record) if args.json or (out and not _is_npz(out)) else ""
    if out and _is_npz(out):
        arrays = _npz_arrays(record)
        with atomic_open(out, "wb") as handle:
            np.savez(handle, **arrays)
    elif out:
        with atomic_open(out, "w") as handle:
            handle.write(line + "\n")
    stdout.write((line if args.json else text()) + "\n")
    return EXIT_OK


def _sampled_record(
    spec: AlgorithmSpec, args: argparse.Namespace, mdp: TabularMDP, result: Any, **fields: Any
) -> dict[str, Any]:
    """The contract's keys of a sampled run (``status`` "sampled"), then ``fields``."""
    return {
        "algorithm": spec.name,
        "env": args.env,
        "gamma": mdp.gamma,
        "num_states": mdp.num_states,
        "num_actions": mdp.num_actions,
        "V": result.V,
        "Q": result.Q,
        "policy": result.policy,
        "status": "sampled",
        "seed": args.seed,
        **fields,
    }


#: Steps of J(pi_k) shown by the readable table of an iterated algorithm (first and last ones).
HISTORY_SHOWN = 4


def _insert_after_policy_value(table: str, extra: list[str]) -> str:
    lines = table.split("\n")
    at = next(i for i, line in enumerate(lines) if line.startswith("  policy value")) + 1
    return "\n".join([*lines[:at], *extra, *lines[at:]])


def _iterated_lines(table: str, solution: Solution) -> str:
    """REPS/Q-REPS: J(pi_k) along the steps, J* (= J(pi_K) + the certified policy gap), and
    whether pi_K converged (``status`` is that of the exact steps, not of pi_K)."""
    history = [float(v) for v in solution.extras["history"]]
    shown = [f"{v:.10g}" for v in history[:HISTORY_SHOWN]]
    if len(history) > HISTORY_SHOWN:
        shown += ["...", f"{history[-1]:.10g}"]
    gap = solution.certificate["policy_gap"]
    optimal = history[-1] + gap
    lines = [
        f"  J(pi_k)      {' -> '.join(shown)}   (k = 0..{len(history) - 1})",
        f"  optimal      {optimal:.10g}   (J* of the MDP, exact; gap {gap:.3g})",
    ]
    if "converged" in solution.extras:
        steps = len(history) - 1
        tol = solution.extras["convergence_tol"]
        lines.append(
            f"  converged    yes: J* - J(pi_K) = {gap:.3g} <= {tol:.3g} (status: the {steps} "
            "exact steps)"
            if solution.extras["converged"]
            else f"  converged    NO: J* - J(pi_K) = {gap:.3g} > {tol:.3g}; status "
            f"{solution.status!r} is that of the {steps} exact steps, not of pi_K"
        )
    return _insert_after_policy_value(table, lines)


def _offline_lines(table: str, entries: dict[str, Any]) -> str:
    """The offline algorithms' extra lines, after the policy value: the data and J*."""
    if "dataset" in entries:
        data = (
            f"  data         empirical MDP of {entries['dataset']}: {entries['transitions']} "
            f"transitions in {entries['episodes']} episodes; {entries['unseen_pairs']} unseen "
            f"pairs, {entries['never_left_states']} states never left (treated as terminal)"
        )
    else:
        data = f"  data         true MDP, behaviour policy {entries['behavior']}"
    optimal = f"  optimal      {entries['optimal_value']:.10g}   (<nu0, V*> of the true MDP)"
    return _insert_after_policy_value(table, [optimal, data])


# --------------------------------------------------------------------------------------- sampling

#: Algorithms with a sampled version (``exactrl sample``).
SAMPLED = ("qreps", "reps", "iql", "eiql", "cql")
#: Offline algorithms with an SGD version, and the default number of SGD steps.
SAMPLED_OFFLINE = ("iql", "eiql", "cql")
OFFLINE_STEPS = 20_000
#: Transitions N that ``sample qreps|reps`` draws by default.
SAMPLE_TRANSITIONS = 10_000
#: The options of ``exactrl sample`` and the algorithms that take them (the others refuse them).
SAMPLE_OPTIONS: dict[str, tuple[str, ...]] = {
    "transitions": ("qreps", "reps"),
    "sampler": ("qreps",),
    "eta": ("qreps", "reps"),
    "alpha": ("qreps", "cql"),
    "steps": ("qreps", "iql", "eiql", "cql"),
    "tau": ("iql", "eiql"),
    "p": ("eiql",),
    "dataset": ("iql", "eiql", "cql"),
}
#: MinMax-Q-REPS defaults: rounds, learner step, EG step, gradient draws per round.
MINMAX_STEPS, MINMAX_BETA, MINMAX_BETA_PRIME, MINMAX_BATCH = 3000, 0.5, 0.1, 32


def _check_sample_options(args: argparse.Namespace) -> None:
    """Refuse a ``sample`` option the algorithm does not take (as ``solve`` does) and a bad
    ``--seed`` / ``--steps``, before anything runs."""
    for name, takers in SAMPLE_OPTIONS.items():
        if getattr(args, name) is not None and args.algorithm not in takers:
            raise InvalidInputError(
                f"--{name} does not apply to sample {args.algorithm}; it applies to: "
                + ", ".join(takers)
            )
    if args.seed < 0:
        raise InvalidInputError(f"--seed must be a nonnegative integer; got {args.seed}")
    if args.steps is not None and args.steps < 1:
        raise InvalidInputError(f"--steps must be >= 1; got {args.steps}")


def _sample(args: argparse.Namespace, stdout: TextIO, stderr: TextIO) -> int:
    import numpy.random

    from exactrl import dp, sampled, sampling

    if args.algorithm not in SAMPLED:
        get_algorithm(args.algorithm)  # an unknown name: the registry's message
        raise InvalidInputError(
            f"{args.algorithm} has no sampled version; sampled: {', '.join(SAMPLED)}"
        )
    _check_sample_options(args)
    if args.algorithm in SAMPLED_OFFLINE:
        return _sample_offline(args, stdout, stderr)
    if args.steps is None:
        args.steps = MINMAX_STEPS
    if args.transitions is None:
        args.transitions = SAMPLE_TRANSITIONS
    if args.sampler is None:
        args.sampler = "eg"
    if args.transitions < 1:
        raise InvalidInputError(f"--transitions must be >= 1; got {args.transitions}")
    if args.sampler not in ("eg", "br"):
        raise InvalidInputError(f"--sampler must be eg or br; got {args.sampler!r}")
    spec = get_algorithm(args.algorithm)
    mdp = _make_env(args, stderr)
    _require_discounted_sample(mdp, spec.name)
    rng = numpy.random.default_rng(args.seed)
    module = importlib.import_module(f"exactrl.{spec.name}")
    eta = module.DEFAULT_ETA if args.eta is None else args.eta
    uniform = mdp.uniform_policy()
    p0 = dp.occupancy_measure(mdp, uniform)
    start = time.perf_counter()
    with _Progress(f"sample {spec.name} on {args.env}", stderr):
        batch = sampling.sample_transitions(mdp, p0, args.transitions, rng)
        if spec.name == "qreps":
            from exactrl import qreps

            alpha = qreps.DEFAULT_ALPHA if args.alpha is None else args.alpha
            exact = qreps.qreps_step(mdp, eta=eta, alpha=alpha)
            result = sampled.minmax_qreps_step(
                batch,
                mdp,
                eta=eta,
                alpha=alpha,
                steps=args.steps,
                beta=MINMAX_BETA,
                beta_prime=MINMAX_BETA_PRIME,
                sampler=args.sampler,
                rng=rng,
                batch_size=MINMAX_BATCH,
            )
            empirical = sampled.empirical_qreps_step(batch, mdp, eta=eta, alpha=alpha)
            bias = sampled.lbe_bias(mdp, eta=eta, alpha=alpha)
            extra = {
                "sampler": args.sampler,
                "alpha": alpha,
                "empirical_distance_to_exact": sampled.distance_to_exact(empirical.Q, exact.Q, p0),
                "objective_bias": dataclasses.asdict(bias),
            }
            solver = f"minmax-q-reps/{args.sampler}"
            Q_exact = exact.Q
        else:
            from exactrl import reps

            exact = reps.reps_step(mdp, eta=eta)
            result = sampled.sampled_reps_step(batch, mdp, eta=eta)
            extra = {}
            solver = "sampled-reps/weighted-nll"
            Q_exact = exact.V  # REPS has state values only: compare V on the sampled states
        policy_value = dp.policy_value(mdp, result.policy)
        exact_value = dp.policy_value(mdp, exact.policy)
    support = p0 if spec.name == "qreps" else p0.sum(axis=1)
    ours = result.Q if spec.name == "qreps" else result.V
    record = _sampled_record(
        spec,
        args,
        mdp,
        result,
        objective=result.objective,
        policy_value=policy_value,
        certificate=dict(result.certificate),
        solver=solver,
        iterations=result.iterations,
        time_s=time.perf_counter() - start,
        transitions=args.transitions,
        eta=eta,
        distance_to_exact=sampled.distance_to_exact(ours, Q_exact, support),
        exact={"objective": exact.objective, "policy_value": exact_value},
        **extra,
    )
    return _emit(args, record, stdout, lambda: _sampled_lines(spec, args, mdp, record, exact))


def _require_discounted_sample(mdp: TabularMDP, name: str) -> None:
    """The sampled versions are discounted only; γ = 1 is for the exact average-reward solves."""
    if mdp.gamma >= 1.0:
        solver = name if name in ("qreps", "reps") else "lp"
        raise InvalidInputError(
            f"exactrl sample {name} needs gamma < 1, got gamma = {mdp.gamma:g}: the sampled "
            "versions have no average-reward form; pass --gamma (e.g. --gamma 0.99), or solve "
            f"gamma = 1 exactly with `exactrl solve {solver} ENV --gamma 1`"
        )


def _sampled_lines(
    spec: AlgorithmSpec,
    args: argparse.Namespace,
    mdp: TabularMDP,
    record: dict[str, Any],
    exact: Any,
) -> str:
    """The readable report of ``exactrl sample qreps|reps``."""
    solver, policy_value = record["solver"], record["policy_value"]
    exact_value = record["exact"]["policy_value"]
    lines = [
        f"sampled {spec.name} on {args.env}: S = {mdp.num_states}, A = {mdp.num_actions}, "
        f"gamma = {mdp.gamma:g}, N = {args.transitions} transitions from p0 (uniform policy), "
        f"seed {args.seed}",
        f"  solver             {solver} ({record['iterations']} iterations, "
        f"{record['time_s']:.3f} s)",
        f"  distance_to_exact  {record['distance_to_exact']:.4g}   "
        "(max |Q_sampled - Q_exact| on the supported pairs, up to a constant)",
        f"  objective          {record['objective']:.10g}   (exact: {exact.objective:.10g})",
        f"  policy value       {policy_value:.10g}   (exact step's policy: {exact_value:.10g})",
    ]
    if spec.name == "qreps":
        lines.append(
            f"  empirical LBE      minimizer's distance_to_exact "
            f"{record['empirical_distance_to_exact']:.4g}"
        )
        b = record["objective_bias"]
        lines.append(
            f"  bias of the ELBE   population minimizer: G = {b['G_at_population']:.10g} vs "
            f"min G = {b['G_at_exact']:.10g}; its Q is {b['Q_distance']:.4g} from Q*"
        )
    return "\n".join(lines)


def _sample_offline(args: argparse.Namespace, stdout: TextIO, stderr: TextIO) -> int:
    """``exactrl sample iql|eiql|cql``: SGD on a dataset against the empirical MDP's fixed point."""
    from exactrl import datasets, dp, sampled_offline

    spec = get_algorithm(args.algorithm)
    steps = OFFLINE_STEPS if args.steps is None else args.steps
    mdp = _make_env(args, stderr)
    _require_discounted_sample(mdp, spec.name)
    dataset_spec = args.dataset or default_behavior(args.env)
    data = datasets.dataset_from_spec(mdp, dataset_spec)
    empirical = datasets.empirical_mdp(data, gamma=mdp.gamma, nu0=mdp.nu0, actions=mdp.actions)
    options: dict[str, Any] = {}
    if args.tau is not None:
        options["tau"] = args.tau
    if args.p is not None:
        options["p"] = args.p
    if args.alpha is not None:
        options["alpha"] = args.alpha
    if spec.name == "eiql":
        options["unseen"] = "initial"  # the data alone: unseen pairs keep their initial Q = 0
    start = time.perf_counter()
    with _Progress(f"sample {spec.name} on {args.env}", stderr):
        exact = spec.load()(empirical.mdp, empirical.pi_b, **options)
        run = getattr(sampled_offline, f"sampled_{spec.name}")
        result = run(
            data, gamma=mdp.gamma, steps=steps, seed=args.seed, actions=mdp.actions, **options
        )
        policy_value = dp.policy_value(mdp, result.policy)
        exact_value = dp.policy_value(mdp, exact.policy)
    record = _sampled_record(
        spec,
        args,
        mdp,
        result,
        objective=float(mdp.nu0 @ result.V),
        policy_value=policy_value,
        certificate={},
        solver=f"sgd/{spec.name}",
        iterations=result.steps,
        time_s=time.perf_counter() - start,
        dataset=dataset_spec,
        transitions=len(data),
        distance_to_exact=sampled_offline.fixed_point_distance(result, exact),
        exact={"objective": exact.objective, "policy_value": exact_value},
    )
    lines = [
        f"sampled {spec.name} on {args.env}: S = {mdp.num_states}, A = {mdp.num_actions}, "
        f"gamma = {mdp.gamma:g}, dataset {dataset_spec} ({len(data)} transitions), seed "
        f"{args.seed}",
        f"  solver             SGD, {result.steps} steps ({record['time_s']:.3f} s)",
        f"  distance_to_exact  {record['distance_to_exact']:.4g}   (max |Q - Q_exact|, |V - "
        "V_exact| on the data's support; exact = the empirical MDP's fixed point)",
        f"  objective          {record['objective']:.10g}   (exact: {exact.objective:.10g})",
        f"  policy value       {policy_value:.10g}   (exact fixed point's policy: "
        f"{exact_value:.10g})",
    ]
    return _emit(args, record, stdout, lambda: "\n".join(lines))


# ---------------------------------------------------------------------------------- list / export


def _listing() -> dict[str, Any]:
    algorithms = {
        spec.name: {
            "summary": spec.summary,
            "average_reward": spec.average_reward,
            "finite_horizon": spec.finite_horizon,
            "offline": spec.offline,
            "objective": spec.objective,
            "options": {o.name: {"default": spec.default(o), "help": o.help} for o in spec.options},
        }
        for spec in ALGORITHMS.values()
    }
    environments = {
        spec.name: {
            "summary": spec.summary,
            "parameters": {
                p.name: {"type": p.type.__name__, "default": p.default, "help": p.help}
                for p in spec.parameters
            },
        }
        for spec in envs.ENVIRONMENTS.values()
    }
    from exactrl.cli_train import LEARNERS

    learners = {name: {"summary": s, "data": d} for name, (s, d) in LEARNERS.items()}
    return {"algorithms": algorithms, "environments": environments, "learners": learners}


def _list(args: argparse.Namespace, stdout: TextIO) -> int:
    listing = _listing()
    if args.json:
        stdout.write(json.dumps(_to_json_value(listing)) + "\n")
        return EXIT_OK
    lines = ["Algorithms (exactrl solve ALGORITHM ENV):"]
    width = max(map(len, listing["algorithms"]))
    for name, entry in listing["algorithms"].items():
        gamma_one = "  [gamma = 1 allowed]" if entry["average_reward"] else ""
        if entry["finite_horizon"]:
            gamma_one = "  [finite horizon; gamma = 1 allowed]"
        offline = "  [offline: --behavior SPEC or --dataset SPEC]" if entry["offline"] else ""
        lines.append(f"  {name:<{width}} {entry['summary']}{gamma_one}{offline}")
        lines.append(f"  {'':<{width}} objective: {entry['objective']}")
        for option, meta in entry["options"].items():
            flag = "--" + option.replace("_", "-")
            default = "" if _REQUIRED in meta["help"] else f" (default {meta['default']})"
            lines.append(f"  {'':<{width}} {flag}{default}: {meta['help']}")
    lines += ["", "Environments (ENV = name[:key=value,...], gym:ID or PATH.npz):"]
    for name, entry in listing["environments"].items():
        lines.append(f"  {name:<10} {entry['summary']}")
        for parameter, meta in entry["parameters"].items():
            lines.append(
                f"             {parameter}={meta['default']} ({meta['type']}): {meta['help']}"
            )
    lines.append("  gym:ID     a gymnasium toy-text env exposing P (e.g. gym:FrozenLake-v1)")
    lines.append("  cartpole   CartPole-v1, for exactrl train (vector observations)")
    lines.append("  mujoco:ID  a MuJoCo task for exactrl train (mujoco:InvertedPendulum-v5, ...)")
    lines.append(
        "  PATH.npz   an MDP file (r, P or P_data/P_indices/P_indptr, nu0, gamma, action_mask)"
    )
    lines += ["", "Learners (exactrl train|crosscheck ALG ENV; torch: pip install -e '.[neural]'):"]
    for name, entry in listing["learners"].items():
        data = {"dataset": "--dataset SPEC", "transitions": "--transitions N"}.get(
            entry["data"], "online, mujoco:ID"
        )
        lines.append(f"  {name:<10} {entry['summary']}  [{data}]")
    stdout.write("\n".join(lines) + "\n")
    return EXIT_OK


def _export(args: argparse.Namespace, stdout: TextIO, stderr: TextIO) -> int:
    if not _is_npz(args.path):
        raise InvalidInputError(
            f"export: OUT must end in .npz (an ENV is read as a file by that suffix); got "
            f"{args.path!r}; use {args.path + '.npz'!r}"
        )
    mdp = _make_env(args, stderr)
    envs.save_npz(mdp, args.path)
    stdout.write(f"wrote {args.path}: {mdp.describe()}\n")
    return EXIT_OK


def _run(args: argparse.Namespace, stdout: TextIO, stderr: TextIO) -> int:
    if args.command == "solve":
        return _solve(args, stdout, stderr)
    if args.command == "sample":
        return _sample(args, stdout, stderr)
    if args.command == "list":
        return _list(args, stdout)
    if args.command in ("train", "crosscheck"):
        from exactrl import cli_train

        return getattr(cli_train, args.command)(args, stdout, stderr)
    if args.command == "dataset":
        from exactrl import cli_dataset

        return cli_dataset.dataset(args, stdout, stderr)
    if args.command == "sweep":
        from exactrl import cli_sweep

        return cli_sweep.sweep(args, stdout, stderr)
    return _export(args, stdout, stderr)


def _show_notes(stderr: TextIO) -> Callable[..., None]:
    """A ``warnings.showwarning`` that prints exactrl's own warnings (e.g. a deprecated gym id
    built from its successor) as one ``exactrl: note:`` line, and passes the others on."""
    show = warnings.showwarning

    def showwarning(message, category, filename, lineno, file=None, line=None) -> None:
        if category.__module__.partition(".")[0] == "exactrl":
            stderr.write(f"exactrl: note: {message}\n")
        else:
            show(message, category, filename, lineno, file, line)

    return showwarning


def _floating_point_failure(warning: RuntimeWarning) -> str:
    """One line for a floating-point warning raised as an error: what and where it happened."""
    frames = traceback.extract_tb(warning.__traceback__)
    where = ""
    if frames:
        frame = frames[-1]
        where = f" in {os.path.basename(frame.filename)}:{frame.lineno} ({frame.name})"
    return (
        f"floating-point error{where}: {warning}; the computation left float64's range — try "
        "smaller values of the algorithm's parameters (see 'exactrl list') or rescale the rewards"
    )


def main(argv: Sequence[str] | None = None) -> int:
    """Run the command line; returns the exit status (0 ok, 1 solver failed, 2 bad input)."""
    stdout, stderr = sys.stdout, sys.stderr
    try:
        with warnings.catch_warnings():
            # A floating-point warning (overflow, invalid value, division by zero) means the
            # solver computed with inf or NaN: it has failed, whatever it would have printed.
            warnings.simplefilter("error", RuntimeWarning)
            warnings.showwarning = _show_notes(stderr)
            args = _build_parser(argv).parse_args(argv)
            _check_out(getattr(args, "out", None))  # before the solve, not after it
            return _run(args, stdout, stderr)
    except SystemExit as exit_:  # --help
        return int(exit_.code or 0)
    except RuntimeWarning as warning:
        stderr.write(f"exactrl: solver failed: {_floating_point_failure(warning)}\n")
        return EXIT_SOLVER_FAILED
    except InvalidInputError as error:
        stderr.write(f"exactrl: error: {error}\n")
        return EXIT_BAD_INPUT
    except SolverError as error:
        stderr.write(f"exactrl: solver failed: {error}\n")
        return EXIT_SOLVER_FAILED
    except ExactRLError as error:
        stderr.write(f"exactrl: error: {error}\n")
        return EXIT_SOLVER_FAILED
    except OSError as error:  # a file the user named could not be read or written
        stderr.write(f"exactrl: error: {error.strerror or error}: {error.filename or ''}\n")
        return EXIT_BAD_INPUT
    except KeyboardInterrupt:
        stderr.write("exactrl: interrupted\n")
        return 130
    except MemoryError:
        stderr.write("exactrl: out of memory; try a smaller MDP or the pi/mpi solvers\n")
        return EXIT_SOLVER_FAILED
    except Exception as error:  # never a traceback for the user
        if os.environ.get("EXACTRL_DEBUG"):
            raise
        stderr.write(
            f"exactrl: internal error: {type(error).__name__}: {error} "
            "(rerun with EXACTRL_DEBUG=1 for the traceback and please report it)\n"
        )
        return EXIT_SOLVER_FAILED


if __name__ == "__main__":  # pragma: no cover
    sys.exit(main())
