r"""``exactrl dataset``: offline datasets of the MuJoCo tasks in Minari's format.

::

    exactrl dataset make mujoco:InvertedPendulum-v5 --quality medium --episodes N [--seed S]
                         [--name ID] [--noise STD] [--json]
    exactrl dataset make mujoco:HalfCheetah-v5 --quality medium|medium-replay|expert
                         --from-run DIR [--step K] [--episodes N] [--seed S] [--name ID] [--json]
    exactrl dataset list [--json]

``make`` collects the episodes of a behaviour policy and writes them under Minari's root
(``MINARI_DATASETS_PATH``, default ``~/.minari/datasets``), where ``minari.load_dataset(ID)``
reads them (:func:`function_approx.mujoco_tasks.make_dataset`); it prints the id, the folder, the
transitions and the mean ± std return. An existing id is never overwritten. With ``--from-run
DIR`` the episodes come from a SAC run instead
(:func:`function_approx.mujoco_tasks.make_dataset_from_run`: the policy of a checkpoint, or its
replay buffer for ``medium-replay``; needs torch). ``list`` shows the datasets on disk.

This module imports neither mujoco nor minari (nor torch) at import time: ``exactrl --help``,
``solve`` and ``list`` stay light; the handlers import :mod:`function_approx.mujoco_tasks`, and a
missing extra is one line naming it (``pip install -e '.[mujoco]'``), exit 2.
"""

from __future__ import annotations

import argparse
import json
import math
from typing import Any, TextIO

from exactrl.errors import InvalidInputError

__all__ = ["add_parser", "dataset"]

#: The extra, for the help text (function_approx.mujoco_tasks.MUJOCO_EXTRA: the parser must not
#: import function_approx, ``tests/test_mujoco_tasks.py`` checks that).
_EXTRA = "pip install -e '.[mujoco]'"


def add_parser(commands: Any) -> None:
    """Add ``dataset`` (with its subcommands ``make`` and ``list``) to the subparsers
    ``commands``."""
    parser = commands.add_parser(
        "dataset",
        help="make and list offline MuJoCo datasets in Minari's format",
        description=(
            "Offline datasets of the MuJoCo tasks, written in Minari's format under "
            "MINARI_DATASETS_PATH (default ~/.minari/datasets). Needs the mujoco extra: "
            + _EXTRA
            + "."
        ),
    )
    actions = parser.add_subparsers(
        dest="dataset_command", metavar="ACTION", parser_class=type(parser)
    )
    actions.required = True
    make = actions.add_parser(
        "make",
        help="collect episodes of a behaviour policy and write them as a Minari dataset",
        description=(
            "Collect EPISODES episodes of the behaviour policy QUALITY on ENV and write them as "
            "a Minari dataset (never overwriting one); print its id, folder, transitions and "
            "mean +- std return."
        ),
    )
    make.add_argument(
        "env", metavar="ENV", help="mujoco:InvertedPendulum-v5 (with --from-run: any mujoco:ID)"
    )
    make.add_argument(
        "--quality",
        required=True,
        help="expert (LQR), medium (angle-only PD), random (uniform) or medium-expert; with "
        "--from-run: medium, medium-replay or expert",
    )
    make.add_argument(
        "--episodes",
        type=int,
        help="number of episodes, >= 1 (required, except for medium-replay, which takes none)",
    )
    make.add_argument(
        "--from-run",
        metavar="DIR",
        help="a SAC run folder (exactrl train sac ENV --out DIR, bench/make_halfcheetah.py): "
        "medium/expert roll out its policy's stochastic actions, medium-replay is its replay "
        "buffer",
    )
    make.add_argument(
        "--step",
        type=int,
        metavar="K",
        help="with --from-run: the checkpoint DIR/checkpoints/step-K.pt (default: the one "
        "nearest a third of the final return for medium and medium-replay, the last for expert)",
    )
    make.add_argument("--seed", type=int, default=0, help="seed of the episodes (default 0)")
    make.add_argument(
        "--name",
        metavar="ID",
        help="the Minari id, (namespace/)name(-vN); -v0 is added without a version (default "
        "exactrl/invertedpendulum/QUALITY-v0)",
    )
    make.add_argument(
        "--noise",
        type=float,
        default=0.0,
        help="standard deviation of Gaussian action noise of expert/medium (default 0)",
    )
    make.add_argument("--json", action="store_true", help="print one JSON object")
    listing = actions.add_parser("list", help="list the datasets under Minari's root")
    listing.add_argument("--json", action="store_true", help="print one JSON object")


def _tasks() -> Any:
    """:mod:`function_approx.mujoco_tasks` (numpy/gymnasium), its mujoco and minari checked."""
    from function_approx import mujoco_tasks

    mujoco_tasks.require_mujoco()
    return mujoco_tasks


def _finite(value: Any) -> Any:
    return value if not isinstance(value, float) or math.isfinite(value) else None


def dataset(args: argparse.Namespace, stdout: TextIO, stderr: TextIO) -> int:
    """Run ``exactrl dataset make|list``; exit status 0 (bad input raises InvalidInputError)."""
    tasks = _tasks()
    if args.dataset_command == "list":
        rows = tasks.list_datasets()
        root = tasks.datasets_root()
        if args.json:
            stdout.write(json.dumps({"root": root, "datasets": rows}) + "\n")
            return 0
        stdout.write(f"{len(rows)} dataset(s) under {root}\n")
        for row in rows:
            mean = row["mean_return"]
            shown = "" if mean is None else f", return {mean:.1f} +- {row['std_return']:.1f}"
            stdout.write(
                f"  {row['id']}: {row['env']}, {row['quality'] or '-'}, {row['episodes']} "
                f"episodes, {row['transitions']} transitions{shown}\n"
            )
        return 0
    if args.from_run is not None:
        if args.noise:
            raise InvalidInputError(
                f"--noise applies to the hand-made policies, not --from-run; got {args.noise}"
            )
        try:
            import torch  # noqa: F401
        except ImportError:
            raise InvalidInputError(
                "--from-run reads a torch checkpoint; torch is not installed: "
                "pip install -e '.[neural]'"
            ) from None
        did = tasks.make_dataset_from_run(
            args.env,
            args.from_run,
            args.quality,
            args.episodes,
            seed=args.seed,
            name=args.name,
            step=args.step,
        )
    else:
        if args.step is not None:
            raise InvalidInputError("--step applies with --from-run DIR only")
        if args.episodes is None:
            raise InvalidInputError(
                "dataset make needs --episodes N (or --from-run DIR --quality medium-replay)"
            )
        did = tasks.make_dataset(
            args.env, args.quality, args.episodes, seed=args.seed, name=args.name, noise=args.noise
        )
    data = tasks.load_dataset(did)
    meta = data.metadata
    record = {
        "id": did,
        "path": meta["path"],
        "env": meta["env_id"],
        "quality": meta["quality"],
        "episodes": data.num_episodes,
        "transitions": len(data),
        "seed": meta["seed"],
        "mean_return": meta["mean_return"],
        "std_return": meta["std_return"],
        "normalized_score": _finite(
            float(tasks.normalized_score(meta["env_id"], meta["mean_return"]))
        ),
        "ref_min_score": meta["ref_min_score"],
        "ref_max_score": meta["ref_max_score"],
        "policy": meta["policy"],
        **({"run": meta["run"]} if "run" in meta else {}),
        "time_s": meta["time_s"],
    }
    if args.json:
        stdout.write(json.dumps(record) + "\n")
        return 0
    stdout.write(
        f"wrote {did}: {record['env']} {record['quality']}, {record['episodes']} episodes, "
        f"{record['transitions']} transitions, return {record['mean_return']:.1f} +- "
        f"{record['std_return']:.1f} (normalized {record['normalized_score']:.1f}), "
        f"{record['time_s']:.2f} s\n  path {record['path']}\n"
    )
    return 0
