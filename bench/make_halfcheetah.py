r"""HalfCheetah-v5's offline datasets, made here the way D4RL made them (issue 10, part 2).

Usage::

    python bench/make_halfcheetah.py [--out runs/halfcheetah-sac] [--steps 200000]
                                     [--eval-every 10000] [--eval-episodes 10] [--seed 0]
                                     [--device cpu|cuda] [--transitions 100000] [--train-only]
                                     [--results bench/halfcheetah_results.md]

What it does, in order (every part resumable: rerun the same command to continue):

(a) **SAC** (:class:`function_approx.learners.cql.SAC`, Haarnoja et al. 2018 with the fixed
    entropy weight 0.2; tanh-Gaussian actor, twin critics ``mlp:256,256``, batch 256, Adam at 3e-4
    with a constant learning rate, Polyak rate 0.005, γ = 0.99, 5000 uniform warm-up steps, one
    environment step per gradient step, a 10^6 replay buffer) trains on HalfCheetah-v5 into the
    run folder ``--out`` for ``--steps`` steps: the run of ``exactrl train sac
    mujoco:HalfCheetah-v5 --steps N --eval-every E --eval-episodes 10 --lr-schedule constant
    --out DIR`` (the same config.json, so either resumes the other's run), plus a copy of the
    checkpoint at every evaluation, ``DIR/checkpoints/step-K.pt`` (``Trainer.keep_checkpoints``).
    Each evaluation runs the policy's mode on 10 seeded episodes. A folder that holds the run
    resumes from ``checkpoints/last.pt`` (bit-identical on CPU; at most ``checkpoint_every`` =
    5000 steps are redone after a kill).
(b) **The medium checkpoint**: the evaluated step whose return is closest to one third of the
    final evaluated return (D4RL: "a policy trained to approximately 1/3 the performance of the
    expert"; ties to the earlier step).
(c) **The datasets** (:func:`function_approx.mujoco_tasks.make_dataset_from_run`) under
    ``MINARI_DATASETS_PATH``: ``halfcheetah-medium`` (the medium checkpoint's policy, stochastic
    actions as D4RL's), ``halfcheetah-medium-replay`` (that checkpoint's replay buffer: every
    transition SAC saw up to it), ``halfcheetah-expert`` (the final policy). The first one made
    records the reference returns (R_random: uniform actions, 1000 episodes, seed 0; R_expert: the
    final policy's, 20 episodes, seed 0). An existing dataset is kept, never remade.
    ``--transitions`` 10^5 (100 episodes: HalfCheetah never terminates, every episode is 1000
    steps) instead of D4RL's 10^6: one tenth of the collection and disk (~20 MB a dataset), and the
    offline learners' budget here (a few 10^4 steps of batch 256) reads each transition a few
    dozen times at most anyway.
(d) **The results file** ``--results``: the learning curve, the chosen checkpoint, each dataset's
    size and mean ± std return and normalized score, the time spent and the machine.

Compute budget. Measured on this machine (2 cores shared with other jobs, one torch thread): SAC
with 2x256 networks at ~100 gradient steps/s on a free core (9.5 ms per update of actor and both
critics, 0.6 ms per environment step), 45-80/s under load. The default run (2·10^5 steps) took
53.7 min of sampling, updating and evaluating (63 steps/s on average; ~59 min of wall clock with
the checkpoints, 637 MB of them with the 20 kept copies), the evaluations 1.2 min of it, the
three datasets and the reference returns 1.2 min; it ends at an evaluated return of 6908
(``bench/halfcheetah_results.md``), the medium checkpoint at step 8·10^4. With ``--device cuda``
the updates run on the GPU (the environment stays on the CPU; not measured: no GPU here).
"""

from __future__ import annotations

import argparse
import json
import math
import os
import sys
import time
from pathlib import Path

sys.path.insert(0, os.path.dirname(os.path.abspath(__file__)))
sys.path.insert(0, os.path.dirname(os.path.dirname(os.path.abspath(__file__))))

import torch

import function_approx as fa
from function_approx import mujoco_tasks
from function_approx.trainer import kept_checkpoint

ENV = "mujoco:HalfCheetah-v5"
#: The SAC settings besides the MuJoCo defaults (batch 256, lr 3e-4, polyak 0.005).
SAC = {"features": "mlp:256,256", "lr_schedule": "constant", "start_steps": 5000}
#: HalfCheetah-v5's episodes: always truncated at 1000 steps, never terminated.
EPISODE_STEPS = 1000
QUALITIES = ("medium", "medium-replay", "expert")


def sac_run(args: argparse.Namespace):
    """The run of (a), prepared (new or resumed), keeping a checkpoint at every evaluation."""
    cfg = fa.make_config(
        "sac",
        defaults="mujoco",
        steps=args.steps,
        eval_every=args.eval_every,
        log_every=math.gcd(1000, args.eval_every),  # an evaluation happens on a log step
        eval_episodes=args.eval_episodes,
        seed=args.seed,
        device=args.device,
        **SAC,
    )
    # meta as `exactrl train` writes it, so that the two resume each other's run
    run = fa.create(cfg, ENV, out=args.out, meta={"dataset": "online"})
    run.keep_checkpoints = True
    run.prepare(resume=os.path.exists(os.path.join(args.out, "config.json")))
    evaluate = run.evaluate_fn

    def logged(learner) -> dict[str, float]:
        result = evaluate(learner)
        spent = sum(run.timers.values())
        print(
            f"step {run.step:>7d}  return {result['return']:9.1f} ± {result['return_std']:6.1f}"
            f"  train_last5 {result.get('train_return_last5', float('nan')):9.1f}  "
            f"{spent / 60:6.1f} min",
            flush=True,
        )
        return result

    run.evaluate_fn = logged
    return run


def learning_curve(run) -> list[dict]:
    """The evaluated rows of the run (step, return, its std, normalized where known)."""
    return [row for row in run.rows if "return" in row]


def make_datasets(args: argparse.Namespace, step: int) -> dict[str, str]:
    """(c): the three datasets (existing ones kept); ``quality -> id``."""
    episodes = math.ceil(args.transitions / EPISODE_STEPS)
    out = {}
    for quality in QUALITIES:
        name = mujoco_tasks.dataset_id(f"{args.prefix}-{quality}")
        if os.path.isdir(os.path.join(mujoco_tasks.datasets_root(), name, "data")):
            print(f"{name}: exists, kept", flush=True)
            out[quality] = name
            continue
        start = time.perf_counter()
        out[quality] = mujoco_tasks.make_dataset_from_run(
            ENV,
            args.out,
            quality,
            episodes=None if quality == "medium-replay" else episodes,
            seed=args.seed,
            name=name,
            step=None if quality == "expert" else step,
        )
        print(f"{name}: made in {time.perf_counter() - start:.1f} s", flush=True)
    return out


def _fmt(x: float, digits: int = 1) -> str:
    return "n/a" if x is None or not math.isfinite(x) else f"{x:.{digits}f}"


def write_results(args, run, curve, step, target, ids, times) -> None:
    """(d): the results file."""
    from _common import machine

    low, high = mujoco_tasks.reference_returns(ENV)
    lines = [
        "# HalfCheetah-v5 datasets made here (issue 10, part 2)",
        "",
        f"Made by `python bench/make_halfcheetah.py --out {args.out} --steps {args.steps} "
        f"--eval-every {args.eval_every} --seed {args.seed} --device {args.device} "
        f"--transitions {args.transitions}` (the script's docstring says how and why).",
        "",
        "## Machine",
        "",
        *machine("torch", "numpy", "gymnasium", "mujoco", "minari"),
        f"- device: {args.device}; torch threads {torch.get_num_threads()}",
        "",
        "## SAC learning curve",
        "",
        f"Evaluation: the policy's mode, {args.eval_episodes} seeded episodes (the same start "
        "states at every step); train_last5: the mean return of the last 5 training episodes "
        "(stochastic actions).",
        "",
        "| step | return (mean ± std) | train_last5 | minutes |",
        "|---:|---:|---:|---:|",
    ]
    for row in curve:
        lines.append(
            f"| {row['step']} | {_fmt(row['return'])} ± {_fmt(row['return_std'])} | "
            f"{_fmt(row.get('train_return_last5', float('nan')))} | "
            f"{_fmt(row['time_s'] / 60)} |"
        )
    lines += [
        "",
        f"Training: {run.step} steps in {times['train_s'] / 60:.1f} min of this machine "
        f"({run.step / max(run.timers['update_s'] + run.timers['sample_s'], 1e-9):.1f} steps/s "
        f"sampling and updating; evaluations {run.timers['eval_s'] / 60:.1f} min).",
        "",
        "## The medium checkpoint",
        "",
        f"Final evaluated return {_fmt(curve[-1]['return'])}; one third of it {_fmt(target)}; "
        f"the closest evaluated step: **{step}** ({kept_checkpoint(step)}, return "
        f"{_fmt(next(r['return'] for r in curve if r['step'] == step))}).",
        "",
        "## Datasets",
        "",
        f"Reference returns (`{mujoco_tasks.REFERENCE_FILE}` under MINARI_DATASETS_PATH): "
        f"R_random = {low:.1f} (uniform actions), R_expert = {high:.1f} (the final policy, "
        "stochastic actions); normalized score 100 (R - R_random) / (R_expert - R_random).",
        "",
        "| dataset | from | episodes | transitions | return (mean ± std) | normalized |",
        "|---|---|---:|---:|---:|---:|",
    ]
    for quality in QUALITIES:
        data = mujoco_tasks.load_dataset(ids[quality])
        meta = data.metadata
        returns = data.returns
        score = mujoco_tasks.normalized_score(ENV, returns.mean())
        source = f"step {meta['run']['step']}" + (" buffer" if quality == "medium-replay" else "")
        lines.append(
            f"| {ids[quality]} | {source} | {data.num_episodes} | {len(data)} | "
            f"{_fmt(returns.mean())} ± {_fmt(returns.std())} | {_fmt(float(score))} |"
        )
    lines += [
        "",
        f"Datasets made in {times['datasets_s'] / 60:.1f} min (the reference returns' 20 "
        "episodes included). D4RL's HalfCheetah (v2 environment, 10^6 transitions a dataset, "
        "reference returns -280.2 and 12135) is not comparable: another environment version, "
        "another SAC run and length, other sizes.",
        "",
    ]
    Path(args.results).write_text("\n".join(lines))
    print(f"wrote {args.results}", flush=True)


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--out", default="runs/halfcheetah-sac", help="the SAC run folder")
    parser.add_argument("--steps", type=int, default=200_000)
    parser.add_argument("--eval-every", type=int, default=10_000)
    parser.add_argument("--eval-episodes", type=int, default=10)
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument(
        "--device", default="cuda" if torch.cuda.is_available() else "cpu", help="cpu or cuda"
    )
    parser.add_argument("--transitions", type=int, default=100_000)
    parser.add_argument("--prefix", default="halfcheetah", help="dataset names PREFIX-QUALITY")
    parser.add_argument("--threads", type=int, default=1, help="torch threads (default 1)")
    parser.add_argument("--train-only", action="store_true", help="stop after (a)")
    parser.add_argument("--results", default="bench/halfcheetah_results.md")
    args = parser.parse_args(argv)
    torch.set_num_threads(args.threads)

    start = time.perf_counter()
    run = sac_run(args)
    if run.step < args.steps:
        print(f"training from step {run.step} to {args.steps} in {args.out}", flush=True)
        run.fit()
    times = {"train_s": sum(run.timers.values())}
    curve = learning_curve(run)
    step, target = mujoco_tasks.medium_step(args.out), curve[-1]["return"] / 3.0
    print(
        json.dumps({"final_return": curve[-1]["return"], "third": target, "medium_step": step}),
        flush=True,
    )
    if args.train_only:
        return 0
    start = time.perf_counter()
    ids = make_datasets(args, step)
    times["datasets_s"] = time.perf_counter() - start
    write_results(args, run, curve, step, target, ids, times)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
