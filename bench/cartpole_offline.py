r"""The README's CartPole offline table: IQL, EIQL, CQL(H) and BC on datasets collected here
(issue 9, parts 4 and 5).

Usage::

    python bench/cartpole_offline.py [--seeds 5] [--steps 6000]
                                     [--datasets medium,medium-expert,random]
                                     [--algos iql,eiql,cql,bc]
                                     [--out bench/cartpole_offline_results] [--estimate] [--fresh]

The datasets are :func:`function_approx.gym_tasks.make_dataset` ``(quality, episodes=100,
seed=0)``: one dataset per quality, the same for every learner seed (as D4RL: seeds vary the
learner, not the data). ``medium`` is the biased controller (it balances the pole about a tilt and
drives the cart off the track, ~230 steps; its greedy version, what BC clones, still fails the
same way), ``medium-expert`` half of it and half the LQR expert's 500-step episodes, ``random``
the uniform policy's (~22 steps).

Each cell (learner, dataset, seed) trains for ``--steps`` minibatch steps with the same budget and
shared settings (:data:`COMMON`: ``mlp:64,64`` networks, batch 256, Adam at lr 1e-3 decayed by a
cosine to 0, Polyak rate 0.05, γ = 0.99 from :data:`function_approx.runs.GYM_GAMMA`) and the
learner's objective parameters (:data:`OBJECTIVE`), then evaluates the extracted policy's mode on
``--eval-episodes`` seeded episodes (:func:`function_approx.runs._gym_evaluator`: the same start
states for every cell).

Columns. Normalized score :math:`100 (R - R_{\rm random})/(R_{\rm expert} - R_{\rm random})` and
raw return :math:`R`, mean ± std over seeds; the wall time of one training run; the two-sided
Mann-Whitney U p-value of the learner's per-seed scores against BC's on the same dataset
(``scipy.stats.mannwhitneyu``, as Kumar et al. 2020 report; with 5 against 5 seeds the smallest
possible p is 2/252 = 0.008). The value check that needs no exact solver (part 5): the learned
:math:`Q(s_0, \pi(s_0))` of the extracted policy :math:`\pi`, averaged over the evaluation start
states, beside the Monte-Carlo discounted return of :math:`\pi` from the same states, and, per
dataset, the behaviour policy's Monte-Carlo return from the data's start states
(:func:`function_approx.gym_tasks.discounted_returns`) and its τ-expectile
(:func:`exactrl.expectile.expectile`) at IQL's τ. BC has no value (its "Q" is log π): "—".

How the settings were chosen (medium data, seed 0, 10k steps unless said; return R, learned Q(s0),
MC return of the policy): Polyak 0.005, the usual deep-RL rate, leaves Q far from converged within
such a budget (IQL Q(s0) 38 and CQL 42 against an MC return of 92: a value needs ~1/(1-γ) backups of
the target, each ~1/polyak steps); at 0.05 IQL reaches R 500 with Q(s0) 98.1 (MC 99.3). CQL α: 0.1
diverges (Q(s0) 2e5), 1 gives R 490 (Q 102), 5 gives R 279 (Q 106). IQL τ 0.9, β 10: R 17 (Q 118,
above the bound 1/(1-γ) = 100); τ 0.7, β 3 (the paper's): R 500. EIQL τ 0.9: R 10 (Q 162); τ 0.7
(8k steps): R 10 (Q 101). ``mlp:256,256`` is 2.5-3x slower per step here than ``mlp:64,64``
(IQL 131 against 360 steps/s on a free core), so the table uses the small one. Every learner gets
the same steps. EIQL's extracted policy is greedy in its Q, by definition; why that fails on
``medium`` (IQL's Q, acted on greedily, fails alike) is in the README's section.

Resumable: the JSON holds every finished cell; a rerun with the same settings skips them (other
settings: refused, unless ``--fresh``). Both files are written atomically after every cell.
"""

from __future__ import annotations

import argparse
import json
import math
import os
import shlex
import sys
import time

import numpy as np

sys.path.insert(0, os.path.dirname(os.path.abspath(__file__)))
sys.path.insert(0, os.path.dirname(os.path.dirname(os.path.abspath(__file__))))

from _common import machine

#: Settings every learner shares (the same budget for all; ``--steps`` adds the step count).
COMMON = {
    "batch_size": 256,
    "features": "mlp:64,64",
    "lr": 1e-3,
    "lr_schedule": "cosine",
    "optimizer": "adam",
    "polyak": 0.05,
}
#: Each learner's objective parameters.
OBJECTIVE = {
    "iql": {"tau": 0.7, "beta": 3.0, "weight_clip": 100.0},
    "eiql": {"p": 0.1, "tau": 0.7, "policy": "greedy"},
    "cql": {"alpha": 1.0},
    "cql-im": {"alpha": 1.0, "temp": 0.01},
    "bc": {},
}
ALGOS = ("iql", "eiql", "cql", "bc")
DATASETS = ("medium", "medium-expert", "random")
#: Episodes per dataset (``--data-episodes``) and the seed of its collection.
DATA_EPISODES, DATA_SEED = 100, 0
DEFAULT_OUT = os.path.join(os.path.dirname(os.path.abspath(__file__)), "cartpole_offline_results")


def settings(args: argparse.Namespace) -> dict:
    """What a cell's result depends on (a resumed run must have the same)."""
    return {
        "steps": args.steps,
        "eval_episodes": args.eval_episodes,
        "common": COMMON,
        "objective": {algo: OBJECTIVE[algo] for algo in (*ALGOS, "cql-im")},
        "data_episodes": args.data_episodes,
        "data_seed": DATA_SEED,
    }


def cell_key(algo: str, dataset: str, seed: int) -> str:
    return f"{algo}|{dataset}|{seed}"


def dataset_record(quality: str, episodes: int, tau: float, gamma: float):
    """The dataset and its behaviour policy's numbers: returns, MC return, its τ-expectile."""
    from exactrl.expectile import expectile
    from function_approx import gym_tasks

    data = gym_tasks.make_dataset(quality, episodes=episodes, seed=DATA_SEED)
    G = gym_tasks.discounted_returns(data.episode_rewards(), gamma)
    record = {
        "spec": f"cartpole:{quality},episodes={episodes},seed={DATA_SEED}",
        "transitions": len(data),
        "episodes": data.num_episodes,
        "return_mean": float(data.returns.mean()),
        "return_std": float(data.returns.std()),
        "normalized_return": 100.0 * float(gym_tasks.normalized_return(data.returns.mean())),
        "mc_return_s0_mean": float(G.mean()),
        "mc_return_s0_std": float(G.std()),
        "mc_return_s0_expectile": float(expectile(G, np.ones_like(G), tau)),
        "expectile_tau": tau,
    }
    return data, record


def make_run(algo: str, data, seed: int, steps: int, eval_episodes: int):
    import function_approx as fa

    config = fa.make_config(
        algo,
        steps=steps,
        seed=seed,
        eval_every=steps,
        log_every=max(1, steps // 10),
        eval_episodes=eval_episodes,
        **COMMON,
        **OBJECTIVE[algo],
    )
    return fa.create(config, "cartpole", data=data)


def run_cell(algo: str, data, seed: int, steps: int, eval_episodes: int) -> dict:
    """Train one (learner, dataset, seed) cell and evaluate it."""
    run = make_run(algo, data, seed, steps, eval_episodes)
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


def measure_rates(algos, data, steps: int = 60) -> dict[str, float]:
    """Steps per second of each learner here, from a short run (for the estimate)."""
    rates = {}
    for algo in algos:
        run = make_run(algo, data, 0, steps, 1)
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


def write(results: dict, out: str) -> None:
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
        "# CartPole offline: IQL, EIQL, CQL(H), BC",
        "",
        f"Made by `{results['command']}` ({done} of {results['planned']} cells done).",
        "",
        *machine("torch", "gymnasium", "scipy"),
        f"- Shared settings: {s['steps']} steps, "
        + ", ".join(f"{k} {v}" for k, v in s["common"].items())
        + f", gamma 0.99; evaluation: the policy's mode on {s['eval_episodes']} seeded episodes",
        f"- Objectives: {objective}",
        f"- Data: {s['data_episodes']} episodes per dataset, collection seed {s['data_seed']}",
        "",
        *lines,
        "",
    ]
    with atomic_open(out + ".md", "w") as f:
        f.write("\n".join(text))


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--seeds", type=int, default=5)
    parser.add_argument("--steps", type=int, default=6000)
    parser.add_argument("--datasets", default=",".join(DATASETS))
    parser.add_argument("--algos", default=",".join(ALGOS))
    parser.add_argument("--eval-episodes", type=int, default=10)
    parser.add_argument("--data-episodes", type=int, default=DATA_EPISODES)
    parser.add_argument("--out", default=DEFAULT_OUT, help="path without extension (.json, .md)")
    parser.add_argument("--estimate", action="store_true", help="print the estimate and stop")
    parser.add_argument("--fresh", action="store_true", help="discard an existing results file")
    args = parser.parse_args(argv)

    import torch

    from function_approx.gym_tasks import QUALITIES
    from function_approx.runs import GYM_GAMMA

    torch.set_num_threads(1)
    algos = [a.strip() for a in args.algos.split(",") if a.strip()]
    datasets = [d.strip() for d in args.datasets.split(",") if d.strip()]
    for algo in algos:
        if algo not in OBJECTIVE:
            parser.error(f"--algos: unknown learner {algo!r}; valid: {', '.join(OBJECTIVE)}")
    for quality in datasets:
        if quality not in QUALITIES:
            parser.error(f"--datasets: unknown quality {quality!r}; valid: {', '.join(QUALITIES)}")
    if min(args.seeds, args.steps, args.eval_episodes, args.data_episodes) < 1:
        parser.error("--seeds, --steps, --eval-episodes, --data-episodes must be positive")

    command = "python bench/cartpole_offline.py " + " ".join(shlex.quote(a) for a in sys.argv[1:])
    if argv is not None:
        command = "python bench/cartpole_offline.py " + " ".join(shlex.quote(a) for a in argv)
    mine = settings(args)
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
    results["command"] = command
    results["algos_order"] = list(dict.fromkeys(results.get("algos_order", []) + algos))
    results["datasets_order"] = list(dict.fromkeys(results.get("datasets_order", []) + datasets))
    tau = OBJECTIVE["iql"]["tau"]
    data = {}
    for quality in datasets:
        data[quality], results["datasets"][quality] = dataset_record(
            quality, args.data_episodes, tau, GYM_GAMMA
        )
    todo = [
        (algo, quality, seed)
        for seed in range(args.seeds)  # seed-major: a cut-short run has every dataset alike
        for quality in datasets
        for algo in algos
        if cell_key(algo, quality, seed) not in results["cells"]
    ]
    results["planned"] = len(results["cells"]) + len(todo)

    rates = measure_rates(algos, data[datasets[0]])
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
        cell = run_cell(algo, data[quality], seed, args.steps, args.eval_episodes)
        results["cells"][cell_key(algo, quality, seed)] = cell
        write(results, args.out)
        q = "—" if cell["q_s0"] is None else f"{cell['q_s0']:.1f}"
        print(
            f"{algo:6s} {quality:14s} seed {seed}: return {cell['return']:.1f} "
            f"(normalized {cell['normalized_return']:.1f}), Q(s0) {q}, "
            f"MC {cell['mc_return_s0']:.1f}, {cell['time_s']:.0f} s",
            flush=True,
        )
    write(results, args.out)
    print("\n".join(table(results)[1]))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
