r"""Benchmark: Q-REPS and REPS online on CartPole-v1, 5 seeds each, 50 training episodes (issue 9,
part 4).

Usage::

    python bench/cartpole_online.py [--seeds 5] [--runs bench/cartpole_online_runs]
                                    [--out bench/cartpole_online_results]

Each (algorithm, seed) run is one :func:`function_approx.create` ``(config, "cartpole")`` with
the settings of :data:`SETTINGS` and ``fit()``: every iteration runs the current policy for
``iteration_episodes`` episodes, then takes ``iteration_steps`` full-batch Adam steps on those
transitions only (:class:`function_approx.data.OnlineBatches`), until 50 episodes. A finished
run is written to ``RUNS/ALGO_seedS.json`` (its returns, seconds, settings) and skipped when the
script runs again with the same settings, so an interrupted benchmark resumes per (algorithm,
seed). The report (``OUT.md``, ``OUT.json``): the learning curve (mean ± std over seeds of the
training episodes' returns), the final return (mean of the last 5 training episodes, the issue's
bar: >= 475 in >= 4 of 5 seeds), the episodes until the 5-episode running mean first reaches 475,
the compute time, and the two-sided Mann-Whitney U p-value of the final returns, Q-REPS against
REPS (``scipy.stats.mannwhitneyu``).

The settings, against the validation paper's (``papers/validating-logistic-q-learning.txt``,
Tables I-II: Q-REPS η 4.8, β 0.02, γ 0.99, T 300, Adam, BR; REPS η 5, dual lr 0.01, γ 1, T 300;
frozen 2×200 ReLU features, PyTorch's default initialization; one episode per iteration):

- the observations are divided by :data:`function_approx.gym_tasks.OBS_SCALE` before the frozen
  features (on raw observations the features hardly see the pole angle; no setting learned
  without it: returns 10-30 after 50 episodes);
- 5 episodes per iteration (10 iterations), not 1: with one episode Q-REPS's empirical LBE pushes
  the Q of the actions not taken down (they enter only through V(s'), which the objective
  lowers), so π_{k+1} ∝ π_k e^{αQ_k} repeats the actions taken and the returns fall to 10;
- Q-REPS: Adam lr 0.005 (the paper's 0.02: 179 on seed 0; 0.005: 432 on seed 0, but 165 ± 146
  over the 5 seeds, the table);
- REPS: γ 0.99 (the library's CartPole discount; REPS has no γ field here), policy lr = dual lr.

Neither reaches the issue's bar (Q-REPS >= 475 in >= 4 of 5 seeds). Tried on seed 0 (mean of the
last 5 of 50 episodes; BR, lr 0.02, η = α = 4.8, obs scaled, 5 episodes per iteration unless said):
paper settings, raw obs, 1 episode/iteration 11; the same with (η, α) = (0.01, 0.01) 10, (4.8,
0.05) 19, (0.1, 0.1) 13; raw obs, 5 episodes, η = α = 0.01, lr 0.08 (the original authors' CartPole
values) 25; scaled obs 179; obs scale /2 or /5 of OBS_SCALE 114, 26; 3 or 10 episodes per iteration
29, 41; obs scale /2 with 2 episodes per iteration 11, with lr 0.1 108; α 1, 15 181, 275; η 1, 20
117, 160; T = 1000 148; the ELBE sampler 120; replaying all past episodes 62 (1 episode/iteration:
127, 239 s); lr 0.002 88; lr 0.005 with α 1, 10 71, 104; one hidden layer 96; last iterate 162. On
seeds 0-2: lr 0.005 α 1 (71, 115, 159), lr 0.01 α 1 (127, 172, 94), α 0.3 (116, 97, 46), obs scale
2x (110, 115, 133). On seeds 1-3 (lr 0.005: 170, 57, 12 in the table): a policy network fitted by
the weighted NLL of the sampled actions with the BR weights z (the validation paper's §IV-D; not in
the library) with lr 0.005 (139, 140, 72), 0.01 (165, 130, 133); iterations of at least 200 (500)
transitions instead of 5 episodes (67, 500, 68), (33, 42, 54).
The scale of η and α (obs scaled, BR, 5 episodes per iteration, 300 Adam steps; seeds 0, 1 unless
said). Every CartPole reward is 1, so r shifts every ηΔ̂ by the same ηr and drops out of
z ∝ b e^{ηΔ̂} and of the gradient Σ z ∇Δ̂ + (1-γ)∇V (BR and ELBE alike): the rewards' scale
changes nothing here (dividing them by 1000, as sebimarkgraf/q_reps does, is no remedy). With Q
zero-initialized, (cη, cα, lr/c) takes the same gradients with steps 1/c as large, so Q/c, the
same policies and the same episodes: a run depends on (η, α, lr) only through η/α and α·lr
(measured bit-identical for (0.05, 0.5, 0.3) ~ (0.1, 1, 0.15): 309, 41 and (0.05, 1, 0.3) ~
(0.1, 2, 0.15): 47, 246). (η, α, lr): seed 0, seed 1 — η 0.01, α 0.02/0.1/0.5,
lr 0.01/0.03/0.08: all 10-53;
(0.05, 0.02, 0.01/0.03/0.08) 23, 28 / 30, 39 / 104, 123; (0.05, 0.1, ·) 12, 26 / 11, 81 /
258, 113; (0.05, 0.5, ·) 38, 16 / 10, 42 / 256, 181; (0.1, 0.02, ·) 15, 47 / 24, 72 / 61, 69;
(0.1, 0.1, ·) 12, 64 / 15, 44 / 102, 81; (0.1, 0.5, ·) 17, 95 / 47, 23 / 380, 121 (seeds 2-4:
54, 37, 18; 5 seeds 122 ± 134); lr 0.15/0.3: (0.05, 0.5) 14, 62 / 309, 41; (0.1, 0.5) 122, 207 /
102, 91; α 1, 2 with η 0.05, 0.1, 0.3 and lr 0.08/0.15/0.3: (0.05, 1) 102, 60 / 100, 78 /
47, 246; (0.05, 2) 149, 102 / 78, 43 / 87, 100; (0.1, 1) 80, 73 / 309, 41 / 115, 139; (0.1, 2)
157, 33 / 47, 246 / 90, 64; (0.3, 0.5) 93, 45 / 129, 122 / 42, 249; (0.3, 1) 144, 176 / 88, 119 /
216, 79; (0.3, 2) 184, 86 / 410, 87 / 416, 98 (seeds 2-4: 58, 30, 44; 5 seeds 129 ± 145);
α 1, lr 0.04/0.1 with η 1: 48, 92 / 184, 83; η 2: 116, 105 / 217, 101; η 5: 162, 78 / 118, 163;
η 10: 100, 91 / 123, 87. ELBE, lr 0.08: (0.1, 0.5) 346, 82; (0.05, 0.1) 80, 109; (0.3, 1)
29, 100. (0.1, 0.5, 0.08) with 2/3/4 episodes per iteration: 12, 10 / 41, 500 / 500, 77 (seeds
2-4: 42, 29, 147; 5 seeds 159 ± 175); (0.05, 0.5, 0.08): 13, 10 / 13, 112 / 291, 91. None beats
the table's setting (432, 170 on seeds 0, 1; 165 ± 146, 0/5 seeds at 475): η 0.01 does not learn
(10-53 at every α and lr), elsewhere the seeds scatter from 10 to 500 and no setting has both
seeds 0 and 1 above 400. Adam weight decay 1e-4/1e-3/1e-2 (torch's ``weight_decay``, patched in
for the test; not a config field): (0.1, 0.5, 0.08) 179, 27 / 11, 30 / 13, 35; (4.8, 4.8, 0.005)
371, 93 / 97, 132 / 18, 117; (0.01, 0.01, 0.08) 14, 46 / 15, 24 / 19, 25.
The reference implementations differ from the paper's table: sebimarkgraf/q_reps (the validation
paper's code) divides the rewards by 1000, runs 5 episodes per iteration of CartPole-v0 (200 steps)
and trains a 128x128 MLP Q; sebascuri/qreps (the Logistic Q-learning authors) uses η = α = 0.01, lr
0.08, weight decay 1e-4, 4 episodes per iteration, one frozen 200-unit layer.
"""

from __future__ import annotations

import argparse
import json
import os
import sys
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(ROOT))

#: Training episodes per run, the bar and the window of the issue.
EPISODES, TARGET, WINDOW = 50, 475.0, 5

#: make_config(...) of each algorithm (module docstring).
SETTINGS: dict[str, dict] = {
    "qreps": dict(
        sampler="br",
        eta=4.8,
        alpha=4.8,
        lr=0.005,
        optimizer="adam",
        features="random-relu:200x2",
        iteration_steps=300,
        iteration_episodes=5,
        obs_scale=(0.5, 0.5, 0.05, 0.5),
    ),
    "reps": dict(
        eta=5.0,
        lr=0.01,
        optimizer="adam",
        features="random-relu:200x2",
        iteration_steps=300,
        iteration_episodes=5,
        obs_scale=(0.5, 0.5, 0.05, 0.5),
    ),
}

NAMES = {"qreps": "Q-REPS (BR)", "reps": "REPS"}


def run_one(algo: str, seed: int) -> dict:
    """Train ``algo`` with :data:`SETTINGS` for :data:`EPISODES` episodes; its returns and time."""
    import torch

    import function_approx as fa

    torch.set_num_threads(1)
    values = SETTINGS[algo]
    iterations = EPISODES // values["iteration_episodes"]
    cfg = fa.make_config(
        algo,
        steps=iterations * values["iteration_steps"],
        seed=seed,
        eval_every=10**9,  # one evaluation, at the end
        log_every=10**9,
        checkpoint_every=10**9,
        eval_episodes=10,
        **values,
    )
    run = fa.create(cfg, "cartpole")
    start = time.perf_counter()
    summary = run.fit()
    seconds = time.perf_counter() - start
    return {
        "algorithm": algo,
        "seed": seed,
        "settings": _jsonable(values),
        "returns": [float(x) for x in run.source.returns],
        "eval_return": float(summary.get("return", float("nan"))),
        "time_s": seconds,
    }


def _jsonable(values: dict) -> dict:
    return json.loads(json.dumps(values))


def episodes_to_target(returns: list[float]) -> int | None:
    """The first episode (1-based) at which the mean of the last :data:`WINDOW` training
    episodes reaches :data:`TARGET`; None if it never does."""
    r = np.asarray(returns, dtype=np.float64)
    for e in range(WINDOW, len(r) + 1):
        if r[e - WINDOW : e].mean() >= TARGET:
            return e
    return None


def _cached(path: Path, algo: str) -> dict | None:
    if not path.exists():
        return None
    record = json.loads(path.read_text())
    return record if record.get("settings") == _jsonable(SETTINGS[algo]) else None


def _write(path: Path, text: str) -> None:
    from exactrl._atomic import atomic_open

    with atomic_open(path, "w") as f:
        f.write(text)


def summarize(records: dict[str, list[dict]]) -> dict:
    """The report's numbers (module docstring)."""
    from scipy.stats import mannwhitneyu

    out: dict = {"episodes": EPISODES, "target": TARGET, "window": WINDOW, "algorithms": {}}
    finals = {}
    for algo, runs in records.items():
        curves = np.array([r["returns"][:EPISODES] for r in runs])
        final = curves[:, -WINDOW:].mean(axis=1)
        finals[algo] = final
        reach = [episodes_to_target(r["returns"]) for r in runs]
        times = np.array([r["time_s"] for r in runs])
        out["algorithms"][algo] = {
            "settings": _jsonable(SETTINGS[algo]),
            "seeds": [r["seed"] for r in runs],
            "curve_mean": curves.mean(axis=0).tolist(),
            "curve_std": curves.std(axis=0).tolist(),
            "final_returns": final.tolist(),
            "final_mean": float(final.mean()),
            "final_std": float(final.std()),
            "seeds_at_target": int((final >= TARGET).sum()),
            "episodes_to_target": reach,
            "eval_return": [r["eval_return"] for r in runs],
            "time_s": times.tolist(),
            "time_mean_s": float(times.mean()),
            "time_std_s": float(times.std()),
        }
    if {"qreps", "reps"} <= set(finals):
        test = mannwhitneyu(finals["qreps"], finals["reps"], alternative="two-sided")
        out["mannwhitneyu_qreps_vs_reps"] = {
            "statistic": float(test.statistic),
            "p_value": float(test.pvalue),
        }
    return out


def markdown(summary: dict, command: str) -> str:
    """The report as Markdown."""
    from bench._common import machine

    lines = [
        "# CartPole-v1 online: Q-REPS and REPS (issue 9, part 4)",
        "",
        f"Command: `{command}` (see `bench/cartpole_online.py` for the settings and why they",
        "differ from the paper's).",
        "",
        f"{len(next(iter(summary['algorithms'].values()))['seeds'])} seeds, "
        f"{summary['episodes']} training episodes each. Final = mean return of the last "
        f"{summary['window']} training episodes (sampled from the learner's policy); the bar: "
        f">= {summary['target']:g} in >= 4 of 5 seeds. Time: wall seconds of one run "
        "(training, rollouts and one 10-episode evaluation), one thread.",
        "",
        "| algorithm | final (mean ± std) | seeds >= 475 | episodes to 475 (per seed) | "
        "eval return (greedy, 10 ep.) | time per run (s) |",
        "|---|---|---|---|---|---|",
    ]
    for algo, s in summary["algorithms"].items():
        reach = ", ".join("-" if e is None else str(e) for e in s["episodes_to_target"])
        evals = np.asarray(s["eval_return"])
        lines.append(
            f"| {NAMES[algo]} | {s['final_mean']:.1f} ± {s['final_std']:.1f} | "
            f"{s['seeds_at_target']}/{len(s['seeds'])} | {reach} | "
            f"{evals.mean():.1f} ± {evals.std():.1f} | "
            f"{s['time_mean_s']:.1f} ± {s['time_std_s']:.1f} |"
        )
    test = summary.get("mannwhitneyu_qreps_vs_reps")
    if test:
        lines += [
            "",
            f"Mann-Whitney U (final returns, Q-REPS vs REPS, two-sided): U = "
            f"{test['statistic']:g}, p = {test['p_value']:.3g}.",
        ]
    lines += ["", "Learning curve (training-episode return, mean ± std over seeds):", ""]
    marks = [e for e in (1, 5, 10, 20, 30, 40, 50) if e <= summary["episodes"]]
    lines.append("| algorithm | " + " | ".join(f"ep. {e}" for e in marks) + " |")
    lines.append("|---|" + "---|" * len(marks))
    for algo, s in summary["algorithms"].items():
        cells = [f"{s['curve_mean'][e - 1]:.0f} ± {s['curve_std'][e - 1]:.0f}" for e in marks]
        lines.append(f"| {NAMES[algo]} | " + " | ".join(cells) + " |")
    lines += ["", "Final return per seed:", ""]
    for algo, s in summary["algorithms"].items():
        values = ", ".join(f"{x:.1f}" for x in s["final_returns"])
        lines.append(f"- {NAMES[algo]}: {values}")
    lines += ["", "Machine:", "", *machine("torch", "gymnasium", "scipy"), ""]
    return "\n".join(lines)


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--seeds", type=int, default=5)
    parser.add_argument("--algos", default="qreps,reps")
    parser.add_argument("--runs", default=str(ROOT / "bench" / "cartpole_online_runs"))
    parser.add_argument("--out", default=str(ROOT / "bench" / "cartpole_online_results"))
    args = parser.parse_args(argv)
    runs_dir = Path(args.runs)
    runs_dir.mkdir(parents=True, exist_ok=True)
    records: dict[str, list[dict]] = {}
    for algo in args.algos.split(","):
        records[algo] = []
        for seed in range(args.seeds):
            path = runs_dir / f"{algo}_seed{seed}.json"
            record = _cached(path, algo)
            if record is None:
                record = run_one(algo, seed)
                _write(path, json.dumps(record, indent=1) + "\n")
            final = np.mean(record["returns"][-WINDOW:])
            print(f"{algo} seed {seed}: final {final:.1f}, {record['time_s']:.1f} s", flush=True)
            records[algo].append(record)
    summary = summarize(records)
    command = "python bench/cartpole_online.py" + (
        "" if args.seeds == 5 else f" --seeds {args.seeds}"
    )
    _write(Path(args.out + ".json"), json.dumps(summary, indent=1) + "\n")
    _write(Path(args.out + ".md"), markdown(summary, command))
    print(f"wrote {args.out}.md and .json")
    return 0


if __name__ == "__main__":
    os.environ.setdefault("OMP_NUM_THREADS", "1")
    raise SystemExit(main())
