r"""Benchmark: what ``exactrl solve`` costs around the solve itself, on a large maze, in one run.

Usage::

    python bench/bench_cli.py [--size 1000] [--repeat 3] [--out bench/results.md]

The maze ``gridmaze:size=N`` (N = 1000: 8·10^5 states, 3.2·10^6 Q values) is exported to a
temporary ``.npz`` with ``exactrl export``; then ``exactrl solve mpi MAZE.npz`` runs as a
subprocess for each output: the readable table, ``--out result.npz`` and ``--json`` (stdout to a
file). For each, the process wall time and the solver's own ``time_s`` (read back from what that
process wrote: the table's status line, the ``.npz``, the JSON) give

    overhead = process wall time - time_s,

everything the command line adds (interpreter start, imports, reading the file, exact policy
evaluation, formatting and writing). Targets (issue 8): overhead <= 5 s for the table and the
``.npz``, <= 10 s with ``--json``. Each is run ``--repeat`` times; the table shows the median and
the minimum (the machine may be shared). The outputs are checked: the ``.npz`` and the JSON hold
the same V, Q and policy, bit for bit.

Then, in this process, where the overhead goes: the interpreter and imports (a subprocess that only
imports ``exactrl.cli``), reading and validating the file, the solver call (its wall time, which
includes loading the numba kernels from their cache, against its ``time_s``), the exact policy
evaluation (``dp.policy_value``), the JSON text and the ``.npz`` arrays. Last, one table run with an
empty numba cache (``NUMBA_CACHE_DIR`` set to a new folder): what the first run after an install
pays to compile the kernels (``cache=True`` keeps them for every later process).

The lines go into ``--out`` between ``<!-- bench_cli -->`` markers; the rest of the file is kept.
"""

from __future__ import annotations

import argparse
import json
import os
import re
import resource
import statistics
import subprocess
import sys
import tempfile
import time

import numpy as np

sys.path.insert(0, os.path.dirname(os.path.abspath(__file__)))
sys.path.insert(0, os.path.dirname(os.path.dirname(os.path.abspath(__file__))))

from _common import machine, update_section

#: The repository root: the subprocesses run ``python -m exactrl`` from it.
ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))

#: Overhead targets of issue 8 (seconds): table and --out .npz, and --json.
TARGET_S, TARGET_JSON_S = 5.0, 10.0
#: The table's status line: "status  optimal (numba-gauss-seidel, 2 iterations, 0.703 s)".
STATUS_TIME = re.compile(r"^\s*status\s.*, ([0-9.]+) s\)$", re.MULTILINE)


def _children_cpu() -> float:
    usage = resource.getrusage(resource.RUSAGE_CHILDREN)
    return usage.ru_utime + usage.ru_stime


def _cli(*argv: str, stdout=subprocess.PIPE, env: dict | None = None) -> tuple[float, float, str]:
    """Run ``python -m exactrl ARGV`` from the repository root.

    Returns its wall seconds, its CPU seconds (user + system: what it costs on a machine shared
    with other work, where the wall time also counts the waits for a core) and its stdout.
    """
    environment = {**os.environ, "PYTHONPATH": ROOT, **(env or {})}
    cpu = _children_cpu()
    start = time.perf_counter()
    done = subprocess.run(
        [sys.executable, "-m", "exactrl", *argv],
        cwd=ROOT,
        env=environment,
        stdout=stdout,
        stderr=subprocess.PIPE,
        text=True,
    )
    wall = time.perf_counter() - start
    if done.returncode != 0:
        raise SystemExit(f"exactrl {' '.join(argv)} failed ({done.returncode}): {done.stderr}")
    return wall, _children_cpu() - cpu, done.stdout or ""


def run_outputs(maze: str, folder: str, repeat: int) -> tuple[dict[str, list], dict[str, str]]:
    """Each output ``repeat`` times: {name: [(wall, cpu, time_s), ...]}, and the commands."""
    result_npz = os.path.join(folder, "result.npz")
    result_json = os.path.join(folder, "result.json")
    commands = {
        "table": ["solve", "mpi", maze],
        "--out result.npz": ["solve", "mpi", maze, "--out", result_npz],
        "--json > result.json": ["solve", "mpi", maze, "--json"],
    }
    runs: dict[str, list] = {name: [] for name in commands}
    for _ in range(repeat):
        for name, argv in commands.items():
            if name.startswith("--json"):
                with open(result_json, "w") as handle:
                    wall, cpu, _ = _cli(*argv, stdout=handle)
                with open(result_json) as handle:
                    time_s = json.load(handle)["time_s"]
            else:
                wall, cpu, out = _cli(*argv)
                if name == "table":
                    time_s = float(STATUS_TIME.search(out).group(1))
                else:
                    with np.load(result_npz, allow_pickle=False) as archive:
                        time_s = float(archive["time_s"])
            runs[name].append((wall, cpu, time_s))
            print(f"{name}: wall {wall:.2f} s, cpu {cpu:.2f} s, time_s {time_s:.3f} s", flush=True)
    check_outputs(result_npz, result_json)
    name_of = {maze: os.path.basename(maze), result_npz: "result.npz"}
    shown = {
        name: " ".join(["exactrl", *(name_of.get(a, a) for a in argv)])
        for name, argv in commands.items()
    }
    shown["--json > result.json"] += " > result.json"
    return runs, shown


def check_outputs(result_npz: str, result_json: str) -> None:
    """The .npz and the JSON of the last runs hold the same V, Q and policy, bit for bit."""
    with open(result_json) as handle:
        record = json.load(handle)
    with np.load(result_npz, allow_pickle=False) as archive:
        for key in ("V", "Q", "policy"):
            from_json = np.array(record[key], dtype=np.float64)  # null -> nan
            binary = archive[key]
            same = np.isnan(from_json) == ~np.isfinite(binary)
            same &= np.where(np.isfinite(binary), from_json, 0.0) == np.where(
                np.isfinite(binary), binary, 0.0
            )
            if not same.all():
                raise SystemExit(f"{key} differs between {result_npz} and {result_json}")


def breakdown(maze: str, folder: str) -> list[tuple[str, float]]:
    """Where the overhead goes, stage by stage, in this process (see the module docstring)."""
    from exactrl import cli, dp, envs
    from exactrl.algorithms import get_algorithm

    start = time.perf_counter()
    subprocess.run(
        [sys.executable, "-c", "import exactrl.cli"],
        cwd=ROOT,
        env={**os.environ, "PYTHONPATH": ROOT},
        check=True,
    )
    marks = [start, time.perf_counter()]
    mdp = envs.make(maze)
    marks.append(time.perf_counter())
    solution = get_algorithm("mpi").load()(mdp)
    marks.append(time.perf_counter())
    policy_value = dp.policy_value(mdp, solution.policy)
    marks.append(time.perf_counter())
    record = cli.solution_record(solution, mdp, maze, policy_value)
    line = cli._json_line(record)
    marks.append(time.perf_counter())
    with open(os.path.join(folder, "breakdown.json"), "w") as handle:
        handle.write(line + "\n")
    marks.append(time.perf_counter())
    np.savez(os.path.join(folder, "breakdown.npz"), **cli._npz_arrays(record))
    marks.append(time.perf_counter())
    names = [
        "interpreter start + import exactrl.cli (a subprocess)",
        f"envs.make({os.path.basename(maze)}): read + validate the MDP",
        f"the solver call (first in the process; its time_s: {solution.time_s:.3f} s)",
        "dp.policy_value (exact evaluation of the returned policy)",
        f"the JSON text ({len(line) / 1e6:.0f} MB)",
        "writing the JSON text to a file",
        "the .npz arrays, written (np.savez)",
    ]
    return [(name, b - a) for name, a, b in zip(names, marks[:-1], marks[1:], strict=True)]


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--size", type=int, default=1000, help="gridmaze:size=N (default 1000)")
    ap.add_argument("--repeat", type=int, default=3, help="runs of each output (default 3)")
    ap.add_argument("--out", default=os.path.join(os.path.dirname(__file__), "results.md"))
    args = ap.parse_args(argv)
    env = f"gridmaze:size={args.size}"
    lines = [
        f"## The command line around the solve: `exactrl solve mpi` on {env}",
        "",
        *machine("numpy", "scipy", "numba"),
        f"- command: `python bench/bench_cli.py --size {args.size} --repeat {args.repeat}`",
        "- process CPU = user + system time of the subprocess: on a shared machine the wall time "
        "also counts the waits for a core (compare the load average)",
    ]
    print("\n".join(lines), flush=True)
    with tempfile.TemporaryDirectory(prefix="exactrl-bench-cli-") as folder:
        maze = os.path.join(folder, f"maze{args.size}.npz")
        export_s, _, exported = _cli("export", env, maze)
        exported = exported.strip().replace(folder + os.sep, "")
        export_line = f"`exactrl export {env} {os.path.basename(maze)}`: {export_s:.1f} s"
        lines.append(f"- {export_line}; {exported}")
        lines.append(f"- file size: {os.path.getsize(maze) / 1e6:.0f} MB")
        _cli("solve", "mpi", "nchain")  # numba's cache in place before anything is timed
        runs, shown = run_outputs(maze, folder, args.repeat)
        stages = breakdown(maze, folder)
        cold_cache = os.path.join(folder, "numba-cache")
        os.mkdir(cold_cache)
        cold = {"NUMBA_CACHE_DIR": cold_cache}
        cold_wall, cold_cpu, cold_out = _cli("solve", "mpi", maze, env=cold)
        cold_time_s = float(STATUS_TIME.search(cold_out).group(1))
    lines += [
        "",
        "| output | command | process wall (s), median [min] | process CPU (s), median | "
        "solver time_s (s) | overhead = wall − time_s (s), median [min] | target | met |",
        "|---|---|---:|---:|---:|---:|---:|---|",
    ]
    for name, measured in runs.items():
        walls = [wall for wall, _, _ in measured]
        overheads = [wall - time_s for wall, _, time_s in measured]
        target = TARGET_JSON_S if name.startswith("--json") else TARGET_S
        median = statistics.median(overheads)
        lines.append(
            f"| {name} | `{shown[name]}` | {statistics.median(walls):.2f} [{min(walls):.2f}] | "
            f"{statistics.median(cpu for _, cpu, _ in measured):.2f} | "
            f"{statistics.median(t for _, _, t in measured):.3f} | {median:.2f} "
            f"[{min(overheads):.2f}] | ≤ {target:g} | {'yes' if median <= target else 'NO'} |"
        )
    lines.append(
        f"| table, empty numba cache | `NUMBA_CACHE_DIR=(new folder) exactrl solve mpi "
        f"{os.path.basename(maze)}` | {cold_wall:.2f} | {cold_cpu:.2f} | {cold_time_s:.3f} | "
        f"{cold_wall - cold_time_s:.2f} | (first run after an install) | |"
    )
    lines += [
        "",
        "Where the overhead goes (one run of each stage, in the benchmark's process):",
        "",
        "| stage | time (s) |",
        "|---|---:|",
        *(f"| {name} | {seconds:.2f} |" for name, seconds in stages),
        "",
        "The `.npz` and the JSON of the runs above hold the same V, Q and policy, bit for bit "
        "(checked). The solver's `time_s` includes loading its numba kernels from the cache "
        "(`cache=True`); with an empty cache the kernels compile, once per install.",
    ]
    update_section(args.out, "bench_cli", lines)
    print("\n".join(lines[4:]))
    print(f"wrote {args.out}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
