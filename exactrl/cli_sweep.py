"""``exactrl sweep``: run a sweep file, and ``exactrl sweep report``: read its table.

::

    exactrl sweep FILE [--out DIR] [--engine local|ray] [--jobs N] [--address ADDR]
                  [--retries K] [--retry-failed] [--quiet] [--json]
    exactrl sweep report DIR [--metric COL ...] [--figures DIR] [--json]

``exactrl sweep FILE`` (:func:`exactrl.sweep.run_sweep`) prints one summary line and exits 0 if
every cell of the sweep has an ``ok`` row, 1 if some failed (also a failed row kept from an
earlier run), 2 for bad input and 130 when interrupted by Ctrl-C or SIGTERM (rerun the same
command to resume).
``report`` is :func:`exactrl.sweep_report.main_report`. Which of the two parsers is built
depends on the word after ``sweep`` (as ``train`` builds its options from its command line), so a
sweep file named ``report`` is given as ``./report``.
"""

from __future__ import annotations

import argparse
import json
import os
import signal
import threading
from typing import Any, TextIO

from exactrl.errors import InvalidInputError

__all__ = ["add_parser", "sweep"]


def _is_report(argv: list[str]) -> bool:
    words = [a for a in argv if not a.startswith("-")]
    return words[:2] == ["sweep", "report"]


def add_parser(commands: Any, argv: list[str]) -> None:
    """Add ``sweep`` to the subparsers ``commands``: the report form when ``argv`` is
    ``sweep report ...``, else the run form."""
    if _is_report(argv):
        parser = commands.add_parser(
            "sweep",
            help="run a sweep file of exactrl commands; 'sweep report DIR' reads its table",
            description="Print a sweep's table grouped over seeds (mean +- std, count), write "
            "one figure per swept parameter and the Mann-Whitney U p-values between methods.",
        )
        parser.add_argument("action", choices=["report"], help="report")
        parser.add_argument("dir", metavar="DIR", help="the sweep's folder (--out of the run)")
        parser.add_argument(
            "--metric",
            action="append",
            metavar="COL",
            help="a result column to report (repeat for several; default [report] metrics, "
            "else the command's headline)",
        )
        parser.add_argument(
            "--figures", metavar="DIR", help="where the figures go (default DIR/figures)"
        )
        parser.add_argument("--json", action="store_true", help="print one JSON object")
        parser.set_defaults(sweep_action="report")
        return
    parser = commands.add_parser(
        "sweep",
        help="run a sweep file of exactrl commands; 'sweep report DIR' reads its table",
        description=(
            "Run every cell of the sweep file FILE (TOML: command, algorithm(s), env(s), "
            "[grid], [[cases]], seeds, [resources]) and write one row per cell to "
            "DIR/results.csv as cells finish; rerunning the same command skips the cells that "
            "have a row. 'exactrl sweep report DIR' prints the grouped table and the figures."
        ),
    )
    parser.add_argument("file", metavar="FILE", help="the sweep file (.toml)")
    parser.add_argument(
        "--out", dest="out_dir", metavar="DIR", help="the sweep's folder (default sweeps/NAME)"
    )
    parser.add_argument(
        "--engine", default="local", help="local (processes on this machine, default) or ray"
    )
    parser.add_argument(
        "--jobs",
        type=int,
        metavar="N",
        help="cells at once (default: local, the usable cores over the cells' cpus; ray, no cap)",
    )
    parser.add_argument(
        "--address", metavar="ADDR", help="ray: the cluster's address (default a local one)"
    )
    parser.add_argument(
        "--retries",
        type=int,
        default=2,
        metavar="K",
        help="extra attempts of a cell whose worker died (default 2)",
    )
    parser.add_argument(
        "--retry-failed", action="store_true", help="run the cells with a failed row again"
    )
    parser.add_argument("--quiet", action="store_true", help="no progress bar")
    parser.add_argument("--json", action="store_true", help="print the counts as one JSON object")
    parser.set_defaults(sweep_action="run")


def _report(args: argparse.Namespace, stdout: TextIO, stderr: TextIO) -> int:
    try:
        from exactrl import sweep_report
    except ImportError as error:
        if error.name != "exactrl.sweep_report":
            raise
        raise InvalidInputError(
            "exactrl sweep report needs exactrl/sweep_report.py, which this installation of "
            "exactrl lacks; reinstall exactrl (pip install -e .)"
        ) from None
    return sweep_report.main_report(args, stdout, stderr)


def _raise_interrupt(signum: int, frame: Any) -> None:
    raise KeyboardInterrupt


def _terminate_as_interrupt() -> Any:
    """SIGTERM (a scheduler's stop, ``kill``) ends the sweep as Ctrl-C does: workers stopped,
    rows kept. Returns the handler to restore (None off the main thread)."""
    if threading.current_thread() is not threading.main_thread():
        return None
    return signal.signal(signal.SIGTERM, _raise_interrupt)


def sweep(args: argparse.Namespace, stdout: TextIO, stderr: TextIO) -> int:
    """The handler of ``exactrl sweep`` (module docstring for the exit statuses)."""
    if args.sweep_action == "report":
        return _report(args, stdout, stderr)
    from exactrl.sweep import EXIT_INTERRUPTED, SweepInterrupted, load_sweep, run_sweep

    out = args.out_dir
    if out is None:
        out = os.path.join("sweeps", load_sweep(args.file).name)
    previous = _terminate_as_interrupt()
    try:
        counts = run_sweep(
            args.file,
            out,
            engine=args.engine,
            jobs=args.jobs,
            address=args.address,
            retries=args.retries,
            retry_failed=args.retry_failed,
            progress=not args.quiet,
            stream=stderr,
        )
    except SweepInterrupted as interrupted:
        stderr.write(f"exactrl: {interrupted.message()}\n")
        if args.json:
            stdout.write(json.dumps(interrupted.counts) + "\n")
        return EXIT_INTERRUPTED
    finally:
        if previous is not None:
            signal.signal(signal.SIGTERM, previous)
    failed = counts["failed"] + counts["skipped_failed"]
    if args.json:
        stdout.write(json.dumps(counts) + "\n")
    else:
        kept = f" ({counts['skipped_failed']} failed)" if counts["skipped_failed"] else ""
        hint = "; rerun with --retry-failed to run the failed cells again" if failed else ""
        stdout.write(
            f"sweep {counts['name']}: {counts['ok']} ok, {counts['failed']} failed, "
            f"{counts['skipped']} skipped{kept} of {counts['cells']} cells in "
            f"{counts['time_s']:.1f} s; table {counts['table']}; report: exactrl sweep report "
            f"{out}{hint}\n"
        )
    return 1 if failed else 0
