r"""The offline results tables (bench/cartpole_offline.py, bench/mujoco_offline.py): the
machinery both share. A table is a :class:`Bench` (its task, datasets, settings); :func:`main`
parses the command line, trains every (learner, dataset, seed) cell not yet in the results file,
and writes ``OUT.json`` and ``OUT.md`` atomically after every cell (resumable: a rerun with the same
settings skips the finished cells; other settings are refused unless ``--fresh``). Two processes
can share the work with disjoint ``--algos`` and their own ``--out``; ``--merge OTHER`` then adds
the other's cells (the same settings only).

Columns. Normalized score :math:`100 (R - R_{\rm random})/(R_{\rm expert} - R_{\rm random})` and
raw return :math:`R`, mean ± std over seeds; the wall time of one training run; the two-sided
Mann-Whitney U p-value of the learner's per-seed scores against BC's on the same dataset
(``scipy.stats.mannwhitneyu``, as Kumar et al. 2020 report; with 5 against 5 seeds the smallest
possible p is 2/252 = 0.008). The value check that needs no exact solver: the learned
:math:`Q(s_0, \pi(s_0))` of the extracted policy :math:`\pi`, averaged over the evaluation start
states, beside the Monte-Carlo discounted return of :math:`\pi` from the same states, and, per
dataset, the behaviour policy's Monte-Carlo return from the data's start states and its
τ-expectile at IQL's τ. BC has no value (its "Q" is log π): "—".
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import math
import os
import shlex
import sys
import time
from collections.abc import Callable

import numpy as np

sys.path.insert(0, os.path.dirname(os.path.abspath(__file__)))
sys.path.insert(0, os.path.dirname(os.path.dirname(os.path.abspath(__file__))))

from _common import machine


@dataclasses.dataclass(frozen=True)
class Bench:
    """One results table.

    Attributes
    ----------
    title : str
        The Markdown title.
    script : str
        ``bench/NAME.py``, for the recorded command.
    env : str
        The ENV of :func:`function_approx.create`.
    common : dict
        Settings every learner shares (``--steps`` adds the step count).
    objective : dict
        Each learner's objective parameters.
    datasets : tuple of str
        The default ``--datasets``.
    qualities : tuple of str
        Every valid dataset name.
    data_episodes, data_seed : int
        Episodes per dataset (``--data-episodes`` default) and the collection seed.
    steps : int
        The default ``--steps``.
    make_data : callable
        ``make_data(quality, episodes, seed) -> dataset`` given to ``create(..., data=)``.
    spec : callable
        ``spec(quality, episodes, seed) -> str``: how the table names the dataset.
    normalized : callable
        ``normalized(mean return) -> score in percent``.
    packages : tuple of str
        Versions the table records.
    gamma : float
    """

    title: str
    script: str
    env: str
    common: dict
    objective: dict
    datasets: tuple[str, ...]
    qualities: tuple[str, ...]
    data_episodes: int
    data_seed: int
    steps: int
    make_data: Callable
    spec: Callable
    normalized: Callable
    packages: tuple[str, ...]
    gamma: float = 0.99
    algos: tuple[str, ...] = ("iql", "eiql", "cql", "bc")
    #: What else the datasets depend on (per-quality episodes, noise): part of the settings a
    #: resumed table must share.
    data_settings: dict = dataclasses.field(default_factory=dict)


def settings(bench: Bench, args: argparse.Namespace) -> dict:
    """What a cell's result depends on (a resumed run must have the same)."""
    return {
        "steps": args.steps,
        "eval_episodes": args.eval_episodes,
        "common": bench.common,
        "objective": bench.objective,
        "data_episodes": args.data_episodes,
        "data_seed": bench.data_seed,
        **({"data": bench.data_settings} if bench.data_settings else {}),
    }


def cell_key(algo: str, dataset: str, seed: int) -> str:
    return f"{algo}|{dataset}|{seed}"


def dataset_record(bench: Bench, quality: str, episodes: int, tau: float):
    """The dataset and its behaviour policy's numbers: returns, MC return, its τ-expectile."""
    from exactrl.expectile import expectile
    from function_approx import gym_tasks

    data = bench.make_data(quality, episodes, bench.data_seed)
    G = gym_tasks.discounted_returns(data.episode_rewards(), bench.gamma)
    record = {
        "spec": bench.spec(quality, episodes, bench.data_seed),
        "transitions": len(data),
        "episodes": data.num_episodes,
        "return_mean": float(data.returns.mean()),
        "return_std": float(data.returns.std()),
        "normalized_return": float(bench.normalized(data.returns.mean())),
        "mc_return_s0_mean": float(G.mean()),
        "mc_return_s0_std": float(G.std()),
        "mc_return_s0_expectile": float(expectile(G, np.ones_like(G), tau)),
        "expectile_tau": tau,
    }
    return data, record


def make_run(bench: Bench, algo: str, data, seed: int, steps: int, eval_episodes: int):
    import function_approx as fa

    config = fa.make_config(
        algo,
        steps=steps,
        seed=seed,
        eval_every=steps,
        log_every=max(1, steps // 10),
        eval_episodes=eval_episodes,
        **bench.common,
        **bench.objective[algo],
    )
    return fa.create(config, bench.env, data=data)


def run_cell(bench: Bench, algo: str, data, seed: int, steps: int, eval_episodes: int) -> dict:
    """Train one (learner, dataset, seed) cell and evaluate it."""
    run = make_run(bench, algo, data, seed, steps, eval_episodes)
    start = time.perf_counter()
    summary = run.fit()
    wall = time.perf_counter() - start
    out = {
        key: float(summary[key])
        for key in ("return", "return_std", "normalized_return", "q_s0", "mc_return_s0")
    }
    if algo == "bc":  # its q_values are log pi, not a value
        out["q_s0"] = None
    out.update(
        time_s=wall,
        update_s=float(summary["update_s"]),
        eval_s=float(summary["eval_s"]),
        steps_per_s=float(summary["steps_per_s"]),
    )
    return out


def measure_rates(bench: Bench, algos, data, steps: int = 60) -> dict[str, float]:
    """Steps per second of each learner here, from a short run (for the estimate)."""
    rates = {}
    for algo in algos:
        run = make_run(bench, algo, data, 0, steps, 1)
        run.evaluate_fn = None
        start = time.perf_counter()
        run.fit()
        rates[algo] = steps / (time.perf_counter() - start)
    return rates


def mannwhitney_p(x: list[float], y: list[float]) -> float:
    """Two-sided Mann-Whitney U p-value (1 where both samples are one and the same constant)."""
    from scipy.stats import mannwhitneyu

    if len(x) < 1 or len(y) < 1:
        return float("nan")
    if len(set(x) | set(y)) == 1:
        return 1.0
    return float(mannwhitneyu(x, y, alternative="two-sided").pvalue)


def _ms(values: list[float], digits: int) -> str:
    if not values:
        return "—"
    return f"{np.mean(values):.{digits}f} ± {np.std(values):.{digits}f}"


def table(results: dict) -> tuple[list[dict], list[str]]:
    """The summary rows and the Markdown table of the finished cells."""
    rows, lines = [], []
    lines.append(
        "| dataset | learner | seeds | normalized score | return | time / run (s) | "
        "p vs BC (MWU) | learned Q(s0, π(s0)) | MC return of π from s0 |"
    )
    lines.append("|---|---|---:|---:|---:|---:|---:|---:|---:|")
    cells = results["cells"]
    for dataset in results["datasets_order"]:
        record = results["datasets"][dataset]
        lines.append(
            f"| {dataset} | *behaviour data* | — | {record['normalized_return']:.1f} | "
            f"{record['return_mean']:.1f} ± {record['return_std']:.1f} | — | — | "
            f"{record['expectile_tau']}-expectile {record['mc_return_s0_expectile']:.1f} | "
            f"{record['mc_return_s0_mean']:.1f} ± {record['mc_return_s0_std']:.1f} |"
        )

        def of(algo: str, key: str, dataset: str = dataset) -> list[float]:
            return [
                c[key]
                for k, c in sorted(cells.items())
                if k.split("|")[:2] == [algo, dataset] and c[key] is not None
            ]

        bc = of("bc", "normalized_return")
        for algo in results["algos_order"]:
            scores = of(algo, "normalized_return")
            if not scores:
                continue
            p = mannwhitney_p(scores, bc) if algo != "bc" and bc else float("nan")
            row = {
                "dataset": dataset,
                "algorithm": algo,
                "seeds": len(scores),
                "normalized_mean": float(np.mean(scores)),
                "normalized_std": float(np.std(scores)),
                "return_mean": float(np.mean(of(algo, "return"))),
                "return_std": float(np.std(of(algo, "return"))),
                "time_s_mean": float(np.mean(of(algo, "time_s"))),
                "p_vs_bc": None if math.isnan(p) else p,
                "q_s0_mean": float(np.mean(of(algo, "q_s0"))) if of(algo, "q_s0") else None,
                "mc_return_s0_mean": float(np.mean(of(algo, "mc_return_s0"))),
            }
            rows.append(row)
            lines.append(
                f"| {dataset} | {algo.upper()} | {len(scores)} | {_ms(scores, 1)} | "
                f"{_ms(of(algo, 'return'), 1)} | {row['time_s_mean']:.0f} | "
                f"{'—' if row['p_vs_bc'] is None else f'{p:.3f}'} | "
                f"{_ms(of(algo, 'q_s0'), 1)} | {_ms(of(algo, 'mc_return_s0'), 1)} |"
            )
    return rows, lines


def write(bench: Bench, results: dict, out: str) -> None:
    """``out.json`` and ``out.md``, each atomically."""
    from exactrl._atomic import atomic_open

    rows, lines = table(results)
    results["summary"] = rows
    with atomic_open(out + ".json", "w") as f:
        json.dump(results, f, indent=1, allow_nan=False)
        f.write("\n")
    done = len(results["cells"])
    s = results["settings"]
    objective = "; ".join(
        f"{algo.upper()} " + (", ".join(f"{k} {v}" for k, v in s["objective"][algo].items()) or "-")
        for algo in results["algos_order"]
    )
    text = [
        f"# {bench.title}",
        "",
        f"Made by `{results['command']}` ({done} of {results['planned']} cells done).",
        "",
        *machine(*bench.packages),
        f"- Shared settings: {s['steps']} steps, "
        + ", ".join(f"{k} {v}" for k, v in s["common"].items())
        + f", gamma {bench.gamma:g}; evaluation: the policy's mode on {s['eval_episodes']} "
        "seeded episodes",
        f"- Objectives: {objective}",
        "- Data: " + "; ".join(results["datasets"][d]["spec"] for d in results["datasets_order"]),
        "",
        *lines,
        "",
    ]
    with atomic_open(out + ".md", "w") as f:
        f.write("\n".join(text))


def main(bench: Bench, default_out: str, argv: list[str] | None = None) -> int:
    """The table's command line (module docstring)."""
    parser = argparse.ArgumentParser(description=bench.title)
    parser.add_argument("--seeds", type=int, default=5)
    parser.add_argument("--steps", type=int, default=bench.steps)
    parser.add_argument("--datasets", default=",".join(bench.datasets))
    parser.add_argument("--algos", default=",".join(bench.algos))
    parser.add_argument("--eval-episodes", type=int, default=10)
    parser.add_argument("--data-episodes", type=int, default=bench.data_episodes)
    parser.add_argument("--out", default=default_out, help="path without extension (.json, .md)")
    parser.add_argument("--estimate", action="store_true", help="print the estimate and stop")
    parser.add_argument("--fresh", action="store_true", help="discard an existing results file")
    parser.add_argument(
        "--merge",
        metavar="OTHER",
        action="append",
        default=[],
        help="first add the cells of OTHER.json (another process's --out, the same settings)",
    )
    args = parser.parse_args(argv)

    import torch

    torch.set_num_threads(1)
    algos = [a.strip() for a in args.algos.split(",") if a.strip()]
    datasets = [d.strip() for d in args.datasets.split(",") if d.strip()]
    for algo in algos:
        if algo not in bench.objective:
            parser.error(f"--algos: unknown learner {algo!r}; valid: {', '.join(bench.objective)}")
    for quality in datasets:
        if quality not in bench.qualities:
            valid = ", ".join(bench.qualities)
            parser.error(f"--datasets: unknown quality {quality!r}; valid: {valid}")
    if min(args.seeds, args.steps, args.eval_episodes, args.data_episodes) < 1:
        parser.error("--seeds, --steps, --eval-episodes, --data-episodes must be positive")

    words = sys.argv[1:] if argv is None else argv
    command = f"python {bench.script} " + " ".join(shlex.quote(a) for a in words)
    mine = settings(bench, args)
    results = None
    if os.path.exists(args.out + ".json") and not args.fresh:
        with open(args.out + ".json") as f:
            results = json.load(f)
        if results.get("settings") != json.loads(json.dumps(mine)):
            print(
                f"{args.out}.json was made with other settings ({results.get('command')}); "
                "pass --fresh to discard it, or another --out",
                file=sys.stderr,
            )
            return 2
    if results is None:
        results = {"settings": mine, "cells": {}, "datasets": {}}
    for other in args.merge:
        with open(other + ".json") as f:
            theirs = json.load(f)
        if theirs.get("settings") != results["settings"]:
            print(f"--merge {other}: made with other settings ({theirs.get('command')})",
                  file=sys.stderr)  # fmt: skip
            return 2
        results["cells"] = {**theirs["cells"], **results["cells"]}
        for key in ("algos_order", "datasets_order"):
            results[key] = list(dict.fromkeys(results.get(key, []) + theirs.get(key, [])))
    results["command"] = command
    results["algos_order"] = list(dict.fromkeys(results.get("algos_order", []) + algos))
    results["datasets_order"] = list(dict.fromkeys(results.get("datasets_order", []) + datasets))
    tau = bench.objective["iql"]["tau"]
    data = {}
    for quality in datasets:
        data[quality], results["datasets"][quality] = dataset_record(
            bench, quality, args.data_episodes, tau
        )
    todo = [
        (algo, quality, seed)
        for seed in range(args.seeds)  # seed-major: a cut-short run has every dataset alike
        for quality in datasets
        for algo in algos
        if cell_key(algo, quality, seed) not in results["cells"]
    ]
    results["planned"] = len(results["cells"]) + len(todo)

    rates = measure_rates(bench, algos, data[datasets[0]])
    estimate = sum(args.steps / rates[algo] for algo, _, _ in todo)
    print(
        f"{len(todo)} cells to run ({len(results['cells'])} already done), {args.steps} steps "
        f"each; steps/s here: "
        + ", ".join(f"{a} {r:.0f}" for a, r in rates.items())
        + f"; estimated {estimate / 60:.1f} min of training (plus evaluation)",
        flush=True,
    )
    if args.estimate:
        return 0
    for algo, quality, seed in todo:
        cell = run_cell(bench, algo, data[quality], seed, args.steps, args.eval_episodes)
        results["cells"][cell_key(algo, quality, seed)] = cell
        write(bench, results, args.out)
        q = "—" if cell["q_s0"] is None else f"{cell['q_s0']:.1f}"
        print(
            f"{algo:6s} {quality:14s} seed {seed}: return {cell['return']:.1f} "
            f"(normalized {cell['normalized_return']:.1f}), Q(s0) {q}, "
            f"MC {cell['mc_return_s0']:.1f}, {cell['time_s']:.0f} s",
            flush=True,
        )
    write(bench, results, args.out)
    print("\n".join(table(results)[1]))
    return 0
