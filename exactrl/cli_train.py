r"""``exactrl train`` and ``exactrl crosscheck``: the torch learners of :mod:`function_approx`.

::

    exactrl train ALG ENV [--dataset SPEC | --transitions N] [--features SPEC] [--steps N]
                  [--batch-size B] [--lr LR] [--seed S] [--device cpu|cuda] [--out DIR]
                  [--resume] [--json] [--OBJECTIVE-PARAMETER VALUE ...]
    exactrl crosscheck ALG ENV [the same data/config options] [--rtol R] [--json]

This module imports neither torch nor :mod:`function_approx` at import time: ``exactrl --help``,
``solve`` and ``list`` stay light (:data:`LEARNERS` is a static table for ``exactrl list``, which
``tests/test_cli_train.py`` checks against ``function_approx.LEARNERS``). Only a command line whose
command is ``train`` or ``crosscheck`` imports them, to build the options: one ``--NAME`` per field
of the learners' config dataclasses (the shared :class:`function_approx.config.TrainConfig` fields
and each learner's objective parameters, ``tau``, ``beta``, ``alpha``, ``eta``, ``p``, ...), with
the dataclass's docstring line as help. Without torch that is one line naming the extra to
install, exit 2.

``train`` also runs on CartPole (``cartpole``: offline learners on ``--dataset
cartpole:QUALITY[,...]``, REPS/Q-REPS online, :mod:`function_approx.runs`) and on MuJoCo
(``mujoco:ID``: IQL, EIQL, CQL and BC on ``--dataset NAME``, a dataset made by ``exactrl dataset
make``; SAC online); ``crosscheck`` needs a tabular ENV.

The run folder (``train``): ``--out DIR``, by default ``runs/ALG-ENV-seedS`` (ENV with every
character other than letters, digits and ``._=+-`` made ``-``; an ``.npz`` ENV by its file stem),
holds ``config.json``, ``metrics.csv``, ``summary.json`` and ``checkpoints/last.pt``
(:mod:`function_approx.trainer`). A folder that holds a run is never overwritten: ``--resume``
continues it from its last checkpoint (with the same settings), anything else is an error.

``crosscheck`` prints the record of :func:`function_approx.crosscheck.crosscheck` (or a table of
the exact and learned Q side by side) and exits 0 if it passes its tolerance, 1 if not.

``EXACTRL_TRAIN_SLEEP_S`` (a test hook, not an option): seconds slept after every step, so that a
test can kill a run part-way (``tests/test_cli_train.py``).
"""

from __future__ import annotations

import argparse
import dataclasses
import inspect
import os
import re
import time
import types
import typing
from collections.abc import Callable
from pathlib import Path
from typing import Any, TextIO

from exactrl.errors import InvalidInputError

__all__ = ["LEARNERS", "add_parsers", "crosscheck", "default_out", "train"]

#: The learners of ``function_approx`` (name -> (summary, what it trains on)), for ``exactrl
#: list`` without importing torch. tests/test_cli_train.py checks it against
#: ``function_approx.LEARNERS``.
LEARNERS: dict[str, tuple[str, str]] = {
    "iql": ("IQL: expectile value regression, one-step Q regression, AWR policy", "dataset"),
    "eiql": ("EIQL: IQL with the Bernoulli-mixed (in/out-of-sample) value loss", "dataset"),
    "cql": ("CQL(H): logsumexp penalty plus the Bellman regression to max Q", "dataset"),
    "cql-im": ("CQL-IM: CQL with a jointly trained BC policy's log-probability bonus", "dataset"),
    "bc": ("BC: maximum-likelihood behaviour cloning", "dataset"),
    "qreps": ("Q-REPS: the (empirical) logistic Bellman error, ELBE or MinMax", "transitions"),
    "reps": ("REPS: the sample-based dual and the weighted-NLL policy", "transitions"),
    "sac": ("SAC: CQL's actor-critic without the penalty, online from a replay buffer", "replay"),
}

#: The extra that ``train``/``crosscheck`` need.
NEURAL_EXTRA = "pip install -e '.[neural]'"
_DATA_KINDS = ("dataset", "transitions", "replay")
#: Test hook: seconds slept after each step (module docstring).
SLEEP_ENV = "EXACTRL_TRAIN_SLEEP_S"
#: Options of the command line itself, never taken from a config field.
_OWN = frozenset(
    {
        "algorithm",
        "env",
        "dataset",
        "transitions",
        "out",
        "run_dir",
        "resume",
        "json",
        "rtol",
        "config_fields",
    }
)


def _import_function_approx() -> types.ModuleType:
    """``function_approx``, or one line naming the extra when torch is missing."""
    try:
        import torch  # noqa: F401

        import function_approx
    except ImportError as error:
        raise InvalidInputError(
            f"exactrl train/crosscheck need torch ({error.name or 'torch'} is not installed): "
            f"{NEURAL_EXTRA}"
        ) from None
    return function_approx


# ------------------------------------------------------------------------------------- options


@dataclasses.dataclass(frozen=True)
class _Field:
    """One config field as an option: its name, parser, help, and the learners that have it."""

    name: str
    parse: Callable[[str], Any]
    help: str
    defaults: dict[str, Any]  # learner -> its default
    shared: bool

    @property
    def flag(self) -> str:
        return "--" + self.name.replace("_", "-")


def _parse_bool(text: str) -> bool:
    value = text.strip().lower()
    if value in ("true", "yes", "1", "on"):
        return True
    if value in ("false", "no", "0", "off"):
        return False
    raise argparse.ArgumentTypeError(f"expected true or false, got {text!r}")


def _parser_for(hint: Any) -> Callable[[str], Any]:
    """The argparse ``type`` of a field annotation (``X | None`` also reads ``none``)."""
    args = typing.get_args(hint)
    if args and type(None) in args:
        inner = _parser_for(next(a for a in args if a is not type(None)))

        def optional(text: str) -> Any:
            return None if text.strip().lower() == "none" else inner(text)

        optional.__name__ = f"{getattr(inner, '__name__', 'value')} or none"
        return optional
    if hint is bool:
        return _parse_bool
    if hint in (int, float, str):
        return hint
    if typing.get_origin(hint) is tuple and typing.get_args(hint)[:1] == (float,):
        return _parse_floats
    return str


def _parse_floats(text: str) -> tuple[float, ...]:
    """``"0.5,0.5,0.05,0.5"`` -> a tuple of floats (e.g. ``--obs-scale``)."""
    try:
        return tuple(float(x) for x in text.split(","))
    except ValueError:
        raise argparse.ArgumentTypeError(
            f"expected comma-separated numbers, e.g. 0.5,0.5,0.05,0.5; got {text!r}"
        ) from None


def _attribute_help(cls: type) -> dict[str, str]:
    """``name -> description`` from the ``Attributes`` sections of ``cls`` and its bases."""
    helps: dict[str, str] = {}
    for klass in reversed(cls.__mro__):
        doc = inspect.cleandoc(klass.__dict__.get("__doc__") or "")
        section = re.split(r"\nAttributes\n-+\n", doc, maxsplit=1)
        if len(section) < 2:
            continue
        for match in re.finditer(r"^(\w+) : [^\n]*\n((?:[ ]{4}[^\n]*\n?)+)", section[1], re.M):
            text = " ".join(line.strip() for line in match.group(2).splitlines())
            text = re.sub(r":\w+:`~?([^`]*)`", r"\1", text).replace("``", "")
            helps[match.group(1)] = text
    return helps


def learner_fields(fa: types.ModuleType) -> dict[str, _Field]:
    """Every config field of every registered learner, shared ones first."""
    from function_approx.config import TrainConfig

    shared = {f.name for f in dataclasses.fields(TrainConfig)}
    fields: dict[str, _Field] = {}
    for name in fa.LEARNERS:
        config = fa.learner_class(name).config_class
        hints = typing.get_type_hints(config)
        helps = _attribute_help(config)
        for field in dataclasses.fields(config):
            if field.name in _OWN:
                raise RuntimeError(f"{config.__name__}.{field.name} clashes with an own option")
            default = field.default
            if default is dataclasses.MISSING and field.default_factory is not dataclasses.MISSING:
                default = field.default_factory()
            entry = fields.get(field.name)
            if entry is None:
                entry = fields[field.name] = _Field(
                    name=field.name,
                    parse=_parser_for(hints[field.name]),
                    help=helps.get(field.name, field.name).replace("%", "%%"),
                    defaults={},
                    shared=field.name in shared,
                )
            entry.defaults[name] = default
    return dict(sorted(fields.items(), key=lambda item: not item[1].shared))


def _field_help(field: _Field, extra: str = "") -> str:
    by_default: dict[str, list[str]] = {}
    for learner, value in field.defaults.items():
        by_default.setdefault(str(value), []).append(learner)
    if len(by_default) == 1:
        return f"{field.help}{extra} (default {next(iter(by_default))})"
    text = "; ".join(f"{d} for {', '.join(names)}" for d, names in by_default.items())
    return f"{field.help}{extra} (default {text})"


def _add_common(parser: argparse.ArgumentParser, fields: dict[str, _Field] | None) -> None:
    parser.add_argument(
        "algorithm",
        metavar="ALG",
        help="a learner: " + ", ".join(LEARNERS) + " (exactrl list describes them)",
    )
    parser.add_argument(
        "env",
        metavar="ENV",
        help="name[:key=value,...], gym:ID or a .npz path (train also: cartpole, "
        "mujoco:InvertedPendulum-v5, mujoco:HalfCheetah-v5, mujoco:Hopper-v5)",
    )
    parser.add_argument(
        "--dataset",
        metavar="SPEC",
        help="offline learners: the dataset, as for solve: umaze-iql, "
        "POLICY[,episodes=N][,horizon=H][,seed=S] or PATH.npz (default: 100 episodes of the "
        "default behaviour policy, always:0 on lineworld, else uniform); on cartpole "
        "cartpole:QUALITY[,episodes=N][,seed=S] (default cartpole:medium); on mujoco:ID the "
        "name of a dataset made by 'exactrl dataset make' (exactrl dataset list)",
    )
    parser.add_argument(
        "--transitions",
        type=int,
        metavar="N",
        help="qreps/reps on a tabular ENV: N i.i.d. transitions from the uniform policy's "
        "occupancy measure, drawn with --seed (default 10000); on cartpole they train online",
    )
    parser.add_argument("--json", action="store_true", help="print one JSON object")
    if fields is None:
        parser.epilog = (
            "The config options (--steps, --batch-size, --lr, --seed, --device, --features, the "
            "objective's --tau, --beta, --alpha, --eta, --p, ...) are listed by "
            "'exactrl train ALG ENV --help' where torch is installed."
        )
        return
    group = parser.add_argument_group(
        "config (every field of the learners' config dataclasses; unset: the learner's default)"
    )
    from function_approx.features import FEATURE_KINDS

    for field in fields.values():
        extra = f" {', '.join(FEATURE_KINDS)}" if field.name == "features" else ""
        group.add_argument(
            field.flag,
            dest=field.name,
            type=field.parse,
            default=argparse.SUPPRESS,  # unset: absent (None is a value: --weight-clip none)
            metavar=field.name.upper(),
            help=_field_help(field, extra)
            + ("" if field.shared else f"; applies to {', '.join(field.defaults)}"),
        )


def add_parsers(commands: Any, argv: list[str]) -> None:
    """Add ``train`` and ``crosscheck`` to the subparsers ``commands``.

    Their config options need the learners' dataclasses, hence torch: they are built only when
    ``argv``'s command is one of the two (module docstring).
    """
    command = next((a for a in argv if not a.startswith("-")), None)
    fields = None
    if command in ("train", "crosscheck"):
        fields = learner_fields(_import_function_approx())
    train_parser = commands.add_parser(
        "train",
        help="train a torch learner (function_approx): progress, metrics, checkpoints",
        description=(
            "Train ALG on ENV and write the run folder DIR: config.json (the config, versions, "
            "git commit), metrics.csv (one row per log step), summary.json and "
            "checkpoints/last.pt. Needs torch: " + NEURAL_EXTRA + "."
        ),
    )
    _add_common(train_parser, fields)
    train_parser.set_defaults(config_fields=fields)
    train_parser.add_argument(
        "--out",
        dest="run_dir",
        metavar="DIR",
        help="the run folder (default runs/ALG-ENV-seedS); a folder that holds a run is never "
        "overwritten",
    )
    train_parser.add_argument(
        "--resume",
        action="store_true",
        help="continue the run in DIR from its last checkpoint (same settings)",
    )
    check = commands.add_parser(
        "crosscheck",
        help="a torch learner on a tabular task against the exact answer of its objective",
        description=(
            "Train ALG on the tabular ENV (the expected loss over the data unless --batch-size "
            "is given) and compare its Q table with the exact fixed point of the same objective "
            "on the same data, computed by exactrl (the dataset's empirical MDP for the offline "
            "learners; Q-REPS/REPS up to the constant gauge; CQL's unsupported pairs reported, "
            "never compared). Passes when max_abs_error <= RTOL * max(1, max |Q_exact|) over the "
            "supported pairs (exit status 0; 1 when it does not pass). Needs torch: "
            + NEURAL_EXTRA
            + "."
        ),
    )
    _add_common(check, fields)
    check.set_defaults(config_fields=fields)
    check.add_argument(
        "--rtol",
        type=float,
        default=None,
        help="the tolerance relative to max(1, max |Q_exact|) (default 1e-3)",
    )


def _config_values(args: argparse.Namespace, algorithm: str, fields: dict[str, _Field]) -> dict:
    """The config fields set on the command line, refused where ``algorithm`` lacks one."""
    values = {}
    for field in fields.values():
        if not hasattr(args, field.name):
            continue
        value = getattr(args, field.name)
        if algorithm not in field.defaults:
            raise InvalidInputError(
                f"{field.flag} does not apply to {algorithm}; it applies to: "
                + ", ".join(field.defaults)
            )
        values[field.name] = value
    return values


def _data(args: argparse.Namespace, algorithm: str, kind: str) -> tuple[Any, str]:
    """``(data for create, its description)`` from ``--dataset``/``--transitions``."""
    from exactrl.cli import default_behavior
    from function_approx import runs

    takers = {k: [n for n, (_, d) in LEARNERS.items() if d == k] for k in _DATA_KINDS}
    if runs.is_mujoco(args.env):
        if args.transitions is not None:
            raise InvalidInputError(
                f"--transitions does not apply on {args.env.strip()}: offline learners take "
                f"--dataset NAME (exactrl dataset list), SAC trains online"
            )
        if kind == "replay":
            if args.dataset is not None:
                raise InvalidInputError(
                    f"--dataset does not apply to {algorithm}: it trains online, from its own "
                    f"replay buffer"
                )
            return None, "online"
        return args.dataset, args.dataset or "none"
    if runs.is_gym(args.env):
        if kind == "transitions":
            for flag, value in (("--dataset", args.dataset), ("--transitions", args.transitions)):
                if value is not None:
                    raise InvalidInputError(
                        f"{flag} does not apply to {algorithm} on {args.env.strip()}: it trains "
                        f"online, on the episodes that --iteration-episodes and "
                        f"--iteration-steps set"
                    )
            return None, "online"
        if args.transitions is not None:
            raise InvalidInputError(
                f"--transitions does not apply to {algorithm} (an offline learner: --dataset "
                f"cartpole:QUALITY[,episodes=N][,seed=S])"
            )
        spec = args.dataset or runs.DEFAULT_GYM_DATASET
        return spec, spec
    if kind == "transitions":
        if args.dataset is not None:
            raise InvalidInputError(
                f"--dataset does not apply to {algorithm} (it trains on i.i.d. transitions: "
                f"--transitions N); it applies to: {', '.join(takers['dataset'])}"
            )
        from function_approx.runs import DEFAULT_TRANSITIONS

        n = DEFAULT_TRANSITIONS if args.transitions is None else args.transitions
        if n < 1:
            raise InvalidInputError(f"--transitions must be >= 1; got {n}")
        return n, f"transitions={n}"
    if args.transitions is not None:
        raise InvalidInputError(
            f"--transitions does not apply to {algorithm} (an offline learner: --dataset SPEC); "
            f"it applies to: {', '.join(takers['transitions'])}"
        )
    spec = args.dataset or default_behavior(args.env)
    return spec, spec


def default_out(algorithm: str, env: str, seed: int) -> str:
    """The default run folder ``runs/ALG-ENV-seedS`` (module docstring)."""
    text = env.strip()
    if text.lower().endswith(".npz"):
        text = Path(text).stem
    slug = re.sub(r"[^A-Za-z0-9._=+-]+", "-", text).strip("-.") or "env"
    return os.path.join("runs", f"{algorithm}-{slug}-seed{seed}")


def _prepare(args: argparse.Namespace) -> tuple[types.ModuleType, type, dict[str, Any]]:
    fa = _import_function_approx()
    cls = fa.learner_class(args.algorithm)
    args.algorithm = cls.name
    values = _config_values(args, cls.name, args.config_fields or learner_fields(fa))
    return fa, cls, values


def _sleeper() -> Callable[[int], bool] | None:
    text = os.environ.get(SLEEP_ENV)
    if not text:
        return None
    delay = float(text)

    def stop(step: int) -> bool:
        time.sleep(delay)
        return False

    return stop


# --------------------------------------------------------------------------------------- train


def train(args: argparse.Namespace, stdout: TextIO, stderr: TextIO) -> int:
    """``exactrl train`` (module docstring)."""
    from exactrl.cli import EXIT_OK, _json_line

    fa, cls, values = _prepare(args)
    from function_approx import runs

    defaults = "mujoco" if runs.is_mujoco(args.env) else None
    config = fa.make_config(cls.name, defaults=defaults, **values)
    data, described = _data(args, cls.name, cls.data)
    out = args.run_dir or default_out(cls.name, args.env, config.seed)
    if os.path.exists(out) and not os.path.isdir(out):
        raise InvalidInputError(f"--out {out!r} is a file; give a folder for the run")
    run = fa.create(config, args.env, data=data, out=out, meta={"dataset": described})
    run.prepare(resume=args.resume)
    start_step = run.step
    try:
        summary = run.fit(progress=stderr, stop=_sleeper())
    except KeyboardInterrupt:
        stderr.write(
            f"exactrl: interrupted at step {run.step}; the last checkpoint is in {out} "
            f"(continue with --resume --out {out})\n"
        )
        return 130
    summary = {**summary, "out": out, "resumed_from": start_step}
    if args.json:
        stdout.write(_json_line(summary) + "\n")
        return EXIT_OK
    stdout.write(_train_lines(summary, run, described) + "\n")
    return EXIT_OK


#: Keys of the summary that the readable table prints in its header, not as rows.
_HEADER = frozenset(
    {"algorithm", "env", "dataset", "steps", "time_s", "sample_s", "update_s", "eval_s"}
)


def _train_lines(summary: dict[str, Any], run: Any, described: str) -> str:
    config = run.config
    mode = "expected loss" if config.batch_size is None else f"minibatch {config.batch_size}"
    resumed = f", resumed at step {summary['resumed_from']}" if summary["resumed_from"] else ""
    rows = [k for k in summary if k not in _HEADER and k not in ("out", "resumed_from")]
    width = max([14, *map(len, rows)])
    mdp = getattr(run, "mdp", None)  # None on CartPole
    sizes = "" if mdp is None else f"S = {mdp.num_states}, A = {mdp.num_actions}, "
    gamma = run.gamma if mdp is None else mdp.gamma
    data = run.data
    size = None if data is None else len(data) if hasattr(data, "__len__") else len(data.obs)
    count = "" if size is None else f" ({size} transitions)"
    lines = [
        f"{summary['algorithm']} on {summary['env']}: {sizes}gamma = {gamma:g}; data "
        f"{described}{count}; features {config.features}, {mode}, {config.optimizer} lr "
        f"{config.lr:g} ({config.lr_schedule}), seed {config.seed}",
        f"  {'steps':<{width}} {summary['steps']}{resumed} ({summary['time_s']:.2f} s: sample "
        f"{summary['sample_s']:.2f}, update {summary['update_s']:.2f}, eval "
        f"{summary['eval_s']:.2f})",
    ]
    for key in rows:
        value = summary[key]
        note = ""
        if key == "policy_value":
            note = "   (<nu0, V^pi> of the extracted policy, exact, in the true MDP)"
        text = f"{value:.6g}" if isinstance(value, float) else str(value)
        lines.append(f"  {key:<{width}} {text}{note}")
    lines.append(f"  {'run folder':<{width}} {summary['out']}")
    return "\n".join(lines)


# ---------------------------------------------------------------------------------- crosscheck


#: States of the readable cross-check table before it is cut (--json has them all).
TABLE_ROWS = 20


def crosscheck(args: argparse.Namespace, stdout: TextIO, stderr: TextIO) -> int:
    """``exactrl crosscheck`` (module docstring): :func:`function_approx.crosscheck.crosscheck`;
    exit status 0 when it passes its tolerance, 1 when not (the record is printed either way)."""
    from exactrl.cli import EXIT_OK, EXIT_SOLVER_FAILED, _json_line

    _, cls, values = _prepare(args)
    from function_approx.runs import is_gym, is_mujoco

    if is_gym(args.env) or is_mujoco(args.env):
        raise InvalidInputError(
            f"crosscheck needs a tabular ENV (an MDP with an exact answer); {args.env.strip()} "
            f"has none: train on it with 'exactrl train {cls.name} {args.env.strip()}'"
        )
    from function_approx.crosscheck import DEFAULT_RTOL
    from function_approx.crosscheck import crosscheck as run_crosscheck

    data, described = _data(args, cls.name, cls.data)
    rtol = DEFAULT_RTOL if args.rtol is None else args.rtol
    record = run_crosscheck(
        cls.name, args.env, data=data, rtol=rtol, progress=stderr, dataset=described, **values
    )
    stdout.write((_json_line(record) if args.json else _crosscheck_lines(record)) + "\n")
    return EXIT_OK if record["passed"] else EXIT_SOLVER_FAILED


def _pairs(n: int) -> str:
    return f"{n} pair" if n == 1 else f"{n} pairs"


def _crosscheck_lines(record: dict[str, Any]) -> str:
    import numpy as np

    verdict = "PASSED" if record["passed"] else "FAILED"
    lines = [
        f"crosscheck {record['algorithm']} on {record['env']}: S = {record['num_states']}, A = "
        f"{record['num_actions']}, gamma = {record['gamma']:g}; data {record['dataset']} "
        f"({record['transitions']} transitions); features {record['features']}, "
        f"{record['mode']}, {record['steps']} steps ({record['time_s']:.2f} s)",
        f"  {verdict:<16} max_abs_error {record['max_abs_error']:.3g} "
        f"{'<=' if record['passed'] else '>'} tolerance {record['tolerance']:.3g} "
        f"(= {record['rtol']:g} * max(1, max |Q_exact|)); rel_error {record['rel_error']:.3g}",
        f"  weighted_error   {record['weighted_error']:.3g}   (data-weighted mean |Q - Q_exact|)",
        f"  policy value     learned {record['learned_policy_value']:.8g}, exact "
        f"{record['exact_policy_value']:.8g} (gap {record['policy_value_gap']:.3g}); "
        f"normalized return {record['normalized_return']:.4g}",
        f"  compared         {_pairs(int(np.sum(record['support'])))} (supported)"
        + (f", gauge {record['gauge']}" if record["gauge"] != "none" else "")
        + (
            f"; {_pairs(record['unsupported_pairs'])} unsupported (not compared)"
            if record["unsupported_pairs"]
            else ""
        ),
        "",
        f"  {'s':>4} {'a':>3}  {'exact Q':>14}  {'learned Q':>14}  {'|difference|':>12}",
    ]
    exact, learned = np.asarray(record["exact_Q"]), np.asarray(record["learned_Q"])
    support, error = np.asarray(record["support"]), np.asarray(record["error"])
    S, A = exact.shape
    for s in range(min(S, TABLE_ROWS)):
        for a in range(A):
            diff = f"{error[s, a]:12.3g}" if support[s, a] else f"{'(unseen)':>12}"
            lines.append(f"  {s:>4} {a:>3}  {exact[s, a]:14.8g}  {learned[s, a]:14.8g}  {diff}")
    if S > TABLE_ROWS:
        lines.append(f"  ... {S - TABLE_ROWS} more states (--json prints them all)")
    return "\n".join(lines)
