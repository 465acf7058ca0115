r"""Benchmark: what a sweep's engine costs per cell, local against Ray, and the speed-up of a
training sweep on 2 processes against 1, in one run (issue 11, part 4).

Usage::

    python bench/bench_sweep.py [--quick] [--solves 10000] [--train-cells 200]
                                [--train-steps 100] [--out bench/sweep_results.md]

1. **Engine overhead.** A sweep of ``--solves`` tiny exact solves (``solve vi nchain``, one cell
   per value of ``gamma``) runs through :func:`exactrl.sweep.run_sweep`, the whole pipeline a user
   runs (cells, engine, one fsync'd table append per row), for each engine (``local``: worker
   processes; ``ray``: a local Ray instance that :func:`~exactrl.sweep_ray.run_ray` starts) with
   ``jobs`` = 1 and 2, each into a fresh folder. For each run: the wall time (engine start
   included), the time to the first row (the engine's start), and the steady rate

   .. math::

       \text{rows/s} = \frac{N - 1}{t_\text{last} - t_\text{first}}

   from the rows' ``finished_at`` stamps. The cost of one cell without any engine, ``c``, is the
   median of the rows' own ``time_s`` (the command's wall time inside its worker) in the same
   run, so it is measured at that run's load; a worker spends ``jobs / rows/s`` per row, and
   ``jobs / rows/s - c`` is what the engine and the table add per cell. The table alone
   (:meth:`~exactrl.sweep_table.Table.append` of rows like these, each fsync'd) is timed too.
2. **Training speed-up.** ``--train-cells`` seeds of ``train bc cartpole --dataset
   cartpole:medium,episodes=5 --steps S --eval-episodes 2`` (each cell: a dataset, S gradient
   steps, two evaluation episodes, a run folder with a checkpoint) through the local engine with
   ``jobs`` = 1 and then 2, in this run: speed-up = wall(1) / wall(2). Each cell gets one torch
   thread (``cpus = 1``).

The machine may be shared: the load average is printed before each run (with 2 cores and other
work, 2 processes cannot give 2x). Ray runs its workers at niceness 15 (its ``worker_niceness``;
the local engine's workers keep the caller's), so on a machine busy with other work Ray's cells
yield to it: measured here with two training jobs at niceness 0 beside it, a pure-Python loop took
1.41 s in a Ray task against 0.07 s in the driver, and the cells' own ``time_s`` was 0.24-0.26 s
under Ray against 12 ms under the local engine (``--quick``, same run). ``--quick`` runs 200
solves and 20 training cells of 20 steps (a smoke test, about a minute). The lines go into
``--out`` between ``<!-- bench_sweep -->`` markers (``<!-- bench_sweep_quick -->`` with
``--quick``); the rest of the file is kept.
"""

from __future__ import annotations

import argparse
import datetime
import os
import shlex
import statistics
import sys
import tempfile
import time

sys.path.insert(0, os.path.dirname(os.path.abspath(__file__)))
sys.path.insert(0, os.path.dirname(os.path.dirname(os.path.abspath(__file__))))

from _common import machine, update_section

from exactrl.sweep import run_sweep
from exactrl.sweep_table import Table, read_table

#: The repository root: the engines' workers import exactrl from it.
ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))

#: Rows appended in the table-alone measurement.
TABLE_ROWS = 1000


def solves_sweep(n: int) -> str:
    """``n`` cells of ``solve vi nchain``, one per discount in [0.5, 0.99)."""
    gammas = [0.5 + 0.49 * k / n for k in range(n)]
    head = 'name = "tiny-solves"\ncommand = "solve"\nalgorithm = "vi"\nenv = "nchain"\n'
    return f"{head}\n[grid]\ngamma = [{', '.join(map(repr, gammas))}]\n"


def train_sweep(cells: int, steps: int) -> str:
    """``cells`` seeds of a tiny ``train bc cartpole`` (module docstring)."""
    head = 'name = "cartpole-tiny"\ncommand = "train"\nalgorithm = "bc"\nenv = "cartpole"\n'
    grid = f'\n[grid]\ndataset = "cartpole:medium,episodes=5"\nsteps = {steps}\neval_episodes = 2\n'
    return f"{head}seeds = {cells}\n{grid}"


def _stamp(text: str) -> float:
    return datetime.datetime.fromisoformat(text).timestamp()


def timed_run(sweep_file: str, out_dir: str, engine: str, jobs: int) -> dict:
    """One :func:`run_sweep` into a fresh folder: wall, first row, steady rows/s, failures."""
    load = os.getloadavg()[0]
    start_wall = time.time()
    start = time.perf_counter()
    counts = run_sweep(sweep_file, out_dir, engine=engine, jobs=jobs, retries=0, progress=False)
    wall = time.perf_counter() - start
    rows = read_table(os.path.join(out_dir, "results.csv"))
    stamps = sorted(_stamp(row["finished_at"]) for row in rows)
    steady = (
        (len(stamps) - 1) / (stamps[-1] - stamps[0]) if stamps[-1] > stamps[0] else float("nan")
    )
    return {
        "engine": engine,
        "jobs": jobs,
        "load": load,
        "wall": wall,
        "first": stamps[0] - start_wall,
        "steady": steady,
        "cost": statistics.median(row["time_s"] for row in rows),
        "rows": len(rows),
        "failed": counts["failed"],
    }


def table_rate(row: dict, out_dir: str, count: int) -> float:
    """Rows per second of :meth:`Table.append` (one fsync'd append each) of rows like ``row``."""
    table = Table(os.path.join(out_dir, "table-alone.csv"))
    start = time.perf_counter()
    for k in range(count):
        table.append({**row, "cell_id": f"bench{k:011d}"})
    return count / (time.perf_counter() - start)


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--quick", action="store_true", help="200 solves, 20 training cells")
    parser.add_argument("--solves", type=int, default=10_000, help="tiny solves (default 10^4)")
    parser.add_argument("--train-cells", type=int, default=200, help="CartPole cells (200)")
    parser.add_argument("--train-steps", type=int, default=100, help="steps per cell (100)")
    parser.add_argument(
        "--out", default=os.path.join(os.path.dirname(__file__), "sweep_results.md")
    )
    args = parser.parse_args(argv)
    # Ray's workers and the local engine's import exactrl from PYTHONPATH: this checkout's.
    os.environ["PYTHONPATH"] = os.pathsep.join(filter(None, [ROOT, os.environ.get("PYTHONPATH")]))
    if args.quick:
        args.solves, args.train_cells, args.train_steps = 200, 20, 20
    shown = ["python", "bench/bench_sweep.py", *(argv if argv is not None else sys.argv[1:])]
    lines = [
        f"## Sweep engines: {args.solves} tiny exact solves, {args.train_cells} CartPole "
        "training cells",
        "",
        *machine("numpy", "torch", "ray"),
        f"- command: `{shlex.join(shown)}`",
    ]
    print("\n".join(lines), flush=True)
    with tempfile.TemporaryDirectory(prefix="exactrl-bench-sweep-") as folder:
        solves = os.path.join(folder, "solves.toml")
        with open(solves, "w") as f:
            f.write(solves_sweep(args.solves))
        runs = []
        for engine in ("local", "ray"):
            for jobs in (1, 2):
                run = timed_run(solves, os.path.join(folder, f"{engine}-{jobs}"), engine, jobs)
                print(run, flush=True)
                runs.append(run)
        example = read_table(os.path.join(folder, "local-1", "results.csv"))[0]
        appends = table_rate(example, folder, min(TABLE_ROWS, args.solves))
        training = os.path.join(folder, "train.toml")
        with open(training, "w") as f:
            f.write(train_sweep(args.train_cells, args.train_steps))
        trains = []
        for jobs in (1, 2):
            run = timed_run(training, os.path.join(folder, f"train-{jobs}"), "local", jobs)
            print(run, flush=True)
            trains.append(run)
    lines += [
        "",
        f"### Engine overhead: {args.solves} cells of `exactrl solve vi nchain --gamma G` "
        "through `run_sweep`",
        "",
        "c = the median of the rows' own `time_s` in the same run (a cell's wall time inside its "
        "worker: the command itself); a worker spends jobs/rate per row, so jobs/rate − c is "
        "what the engine and the table add per cell. The table alone (fsync'd appends of such "
        f"rows): {appends:.0f} rows/s. Ray's workers run at niceness 15: with other work on the "
        "machine their c grows.",
        "",
        "| engine | jobs | load avg before | wall (s) | first row after (s) | rows/s, steady "
        "| wall per row (ms) | c (ms) | engine + table per cell, jobs/rate − c (ms) | failed |",
        "|---|---:|---:|---:|---:|---:|---:|---:|---:|---:|",
    ]
    for run in runs:
        per_row = 1e3 / run["steady"]
        cost = run["cost"] * 1e3
        overhead = f"{run['jobs'] * per_row - cost:.1f}"
        lines.append(
            f"| {run['engine']} | {run['jobs']} | {run['load']:.2f} | {run['wall']:.1f} | "
            f"{run['first']:.1f} | {run['steady']:.0f} | {per_row:.1f} | {cost:.1f} | "
            f"{overhead} | {run['failed']} |"
        )
    one, two = trains
    lines += [
        "",
        f"### Training speed-up: {args.train_cells} cells of `exactrl train bc cartpole --dataset "
        f"cartpole:medium,episodes=5 --steps {args.train_steps} --eval-episodes 2 --seed S`, "
        "local engine",
        "",
        "| jobs | load avg before | wall (s) | first row after (s) | rows/s, steady | failed |",
        "|---:|---:|---:|---:|---:|---:|",
        *(
            f"| {run['jobs']} | {run['load']:.2f} | {run['wall']:.1f} | {run['first']:.1f} | "
            f"{run['steady']:.2f} | {run['failed']} |"
            for run in trains
        ),
        "",
        f"Speed-up of 2 processes over 1 (wall): {one['wall'] / two['wall']:.2f}x "
        f"(steady rows/s: {two['steady'] / one['steady']:.2f}x).",
    ]
    update_section(args.out, "bench_sweep_quick" if args.quick else "bench_sweep", lines)
    print("\n".join(lines[4:]))
    print(f"wrote {args.out}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
