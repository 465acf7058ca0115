r"""Benchmark: gradient steps per second of function_approx's IQL and CQL(H) against a single-file
reference written here in plain torch (issue 9, part 8).

Usage::

    python bench/bench_function_approx.py [--quick] [--threads 1] [--steps 300] [--rounds 5]
                                          [--device cpu] [--out bench/function_approx_results.md]

The task: random float32 vector observations (``obs_dim`` 17), 6 discrete actions, N = 100,000
transitions with rewards N(0, 1), γ = 0.99 and 1 % terminal transitions (no environment: only the
speed of a step is measured). Both sides train the same networks, ``mlp:256,256`` (two hidden
ReLU layers of 256 units; ``Linear(17, 256) -> ReLU -> Linear(256, 256) -> ReLU -> Linear(256,
out)``), on minibatches of 256 drawn uniformly with replacement, Adam at lr 3e-4 (constant),
Polyak rate 0.005, float32, and the same losses (``FA_SPEC.md``):

- IQL (τ 0.7, β 3, clip 100): the expectile value step, then the Q regression to
  :math:`r + d\,V(s')` with the updated V, then the AWR policy step with the updated V's
  advantage; one optimizer step each.
- CQL(H) (α 1): :math:`\sum_n w_n[\alpha(\operatorname{lse} Q(s_n,\cdot) - Q(s_n,a_n)) +
  \tfrac12(Q(s_n,a_n) - y_n)^2]`, :math:`y = r + d\max_{a'}\bar Q(s',a')`. Discrete actions:
  the log-sum-exp is exact over the 6 actions, one forward pass of Q on the batch (no sampled
  actions to batch).

"ours" is the library's :class:`~function_approx.trainer.Trainer` loop (``Minibatches`` of a
``TransitionTable(tabular=False)``, the learner's ``update``, ``end_step``, metrics rows every 100
steps); "ours, main's Adam" is the same with torch's default per-tensor Adam (as main 81bb4d1
had it); "reference" is a loop written as a user would, in this file. Each round times
``--steps`` steps of every implementation after a warm-up, interleaved in one process, the order
rotated each round (so a change of the machine's load hits all alike). Steps/s are by process CPU
time on CPU (on a shared machine the wall time also counts waiting for a core; it is shown
beside) and by synchronized wall time on CUDA. The table gives the median over ``--rounds`` and
the ratio ours/reference of the medians, and where the time goes: the trainer's sample/update
timers, a manual phase split of the reference step (sampling, forward, backward, optimizer,
Polyak) and, with ``--profile``, torch.profiler's operator table.
"""

from __future__ import annotations

import argparse
import copy
import os
import shlex
import statistics
import sys
import time

import numpy as np
import torch
from torch import nn

sys.path.insert(0, os.path.dirname(os.path.abspath(__file__)))
sys.path.insert(0, os.path.dirname(os.path.dirname(os.path.abspath(__file__))))

from _common import machine, update_section

OBS_DIM, NUM_ACTIONS, N, GAMMA = 17, 6, 100_000, 0.99
BATCH, LR, POLYAK, WIDTHS = 256, 3e-4, 0.005, (256, 256)
TAU, BETA, CLIP, ALPHA = 0.7, 3.0, 100.0, 1.0


def make_data(seed: int = 0) -> dict[str, np.ndarray]:
    rng = np.random.default_rng(seed)
    obs = rng.standard_normal((N + 1, OBS_DIM)).astype(np.float32)
    done = rng.random(N) < 0.01
    return {
        "obs": obs[:-1],
        "action": rng.integers(NUM_ACTIONS, size=N),
        "reward": rng.standard_normal(N),
        # a separate array, as datasets store it (views of one array would share cache lines)
        "next_obs": obs[1:].copy(),
        "discount": GAMMA * (1.0 - done),
    }


# ---------------------------------------------------------------------------- the library side


def _ours(name: str, data, device: str, default_adam: bool = False):
    """A Trainer of the library's learner ``name`` on the vector data, or None if not merged.

    ``default_adam``: torch's default (unfused, per-tensor) Adam, as main 81bb4d1 had it: the
    before of the one change this benchmark led to (``Learner.optimize``: ``fused=True``).
    """
    import function_approx as fa
    from exactrl.errors import InvalidInputError
    from function_approx.data import Minibatches, TransitionTable
    from function_approx.networks import Task
    from function_approx.trainer import Trainer

    try:
        cls = fa.learner_class(name)
    except InvalidInputError:
        # TODO(cql): function_approx.learners.cql (branch `offline`) registers "cql"; once merged
        # this row times it with no change here (its config must accept alpha=).
        return None
    params = {"iql": {"tau": TAU, "beta": BETA, "weight_clip": CLIP}, "cql": {"alpha": ALPHA}}
    config = fa.make_config(
        name,
        steps=10**9,
        batch_size=BATCH,
        lr=LR,
        lr_schedule="constant",
        features="mlp:" + ",".join(map(str, WIDTHS)),
        polyak=POLYAK,
        device=device,
        **params[name],
    )
    table = TransitionTable(
        obs=data["obs"],
        action=data["action"],
        reward=data["reward"],
        next_obs=data["next_obs"],
        discount=data["discount"],
        init_obs=data["obs"][:1],
        init_weight=np.ones(1),
        tabular=False,
    )
    task = Task(num_actions=NUM_ACTIONS, gamma=GAMMA, obs_dim=OBS_DIM)
    torch.manual_seed(0)
    learner = cls(config, task)
    if default_adam:
        for key, opt in learner._optimizers.items():
            learner._optimizers[key] = torch.optim.Adam(opt.param_groups[0]["params"], lr=LR)
    source = Minibatches(table, BATCH, 0, learner.dtype, learner.device)
    trainer = Trainer(learner, source)

    def run(steps: int) -> None:
        trainer.fit(trainer.step + steps)

    return run, trainer


# ---------------------------------------------------------------------------- the reference


def mlp(out: int) -> nn.Sequential:
    layers, width = [], OBS_DIM
    for hidden in WIDTHS:
        layers += [nn.Linear(width, hidden), nn.ReLU()]
        width = hidden
    return nn.Sequential(*layers, nn.Linear(width, out))


class Reference:
    """IQL and CQL(H) written as a single-file script would: tensors, networks, one loop."""

    def __init__(self, algo: str, data, device: str) -> None:
        self.algo, self.device = algo, torch.device(device)
        self.t = {k: torch.as_tensor(v, device=self.device) for k, v in data.items()}
        for k in ("reward", "discount"):
            self.t[k] = self.t[k].float()
        torch.manual_seed(0)
        self.q = mlp(NUM_ACTIONS).to(self.device)
        self.q_target = copy.deepcopy(self.q).requires_grad_(False)
        self.opt_q = torch.optim.Adam(self.q.parameters(), lr=LR)
        if algo == "iql":
            self.v = mlp(1).to(self.device)
            self.pi = mlp(NUM_ACTIONS).to(self.device)
            self.opt_v = torch.optim.Adam(self.v.parameters(), lr=LR)
            self.opt_pi = torch.optim.Adam(self.pi.parameters(), lr=LR)
        self.gen = torch.Generator().manual_seed(0)
        self.phases = dict.fromkeys(("sample", "forward", "backward", "optimizer", "polyak"), 0.0)
        self.timed = False
        self.clock = time.perf_counter if self.device.type == "cuda" else time.process_time

    def _mark(self, phase: str, since: float) -> float:
        if not self.timed:
            return since
        if self.device.type == "cuda":
            torch.cuda.synchronize()
        now = self.clock()
        self.phases[phase] += now - since
        return now

    def sample(self):
        idx = torch.randint(N, (BATCH,), generator=self.gen).to(self.device)
        t = self.t
        return (
            t["obs"][idx],
            t["action"][idx],
            t["reward"][idx],
            t["next_obs"][idx],
            t["discount"][idx],
        )

    def _step(self, opt, loss, now):
        opt.zero_grad(set_to_none=True)
        now = self._mark("forward", now)
        loss.backward()
        now = self._mark("backward", now)
        opt.step()
        return self._mark("optimizer", now)

    def step(self) -> None:
        now = self.clock() if self.timed else 0.0
        o, a, r, o2, d = self.sample()
        now = self._mark("sample", now)
        if self.algo == "iql":
            with torch.no_grad():
                q_t = self.q_target(o).gather(1, a[:, None]).squeeze(1)
            u = q_t - self.v(o).squeeze(1)
            v_loss = (torch.where(u < 0, 1 - TAU, TAU) * u.square()).mean()
            now = self._step(self.opt_v, v_loss, now)
            with torch.no_grad():
                y = r + d * self.v(o2).squeeze(1)
                w = torch.exp(BETA * (q_t - self.v(o).squeeze(1))).clamp(max=CLIP)
            q = self.q(o).gather(1, a[:, None]).squeeze(1)
            q_loss = 0.5 * (y - q).square().mean()
            now = self._step(self.opt_q, q_loss, now)
            logp = torch.log_softmax(self.pi(o), -1).gather(1, a[:, None]).squeeze(1)
            pi_loss = -(w * logp).mean()
            now = self._step(self.opt_pi, pi_loss, now)
        else:
            with torch.no_grad():
                y = r + d * self.q_target(o2).max(1).values
            q = self.q(o)
            taken = q.gather(1, a[:, None]).squeeze(1)
            loss = (ALPHA * (torch.logsumexp(q, 1) - taken) + 0.5 * (taken - y).square()).mean()
            now = self._step(self.opt_q, loss, now)
        with torch.no_grad():
            for t, p in zip(self.q_target.parameters(), self.q.parameters(), strict=True):
                t.mul_(1 - POLYAK).add_(p, alpha=POLYAK)
        self._mark("polyak", now)

    def run(self, steps: int) -> None:
        for _ in range(steps):
            self.step()


def _sync(device: str) -> None:
    if device.startswith("cuda"):
        torch.cuda.synchronize()


def timed(run, steps: int, device: str) -> tuple[float, float]:
    """Steps per second of wall time and of this process's CPU time (on a shared machine the CPU
    time is what the work costs; the wall time also counts waiting for a core)."""
    _sync(device)
    start, cpu = time.perf_counter(), time.process_time()
    run(steps)
    _sync(device)
    return steps / (time.perf_counter() - start), steps / (time.process_time() - cpu)


def _profile(run, steps: int, rows: int = 12) -> list[str]:
    from torch.profiler import ProfilerActivity, profile

    with profile(activities=[ProfilerActivity.CPU]) as prof:
        run(steps)
    table = prof.key_averages().table(sort_by="self_cpu_time_total", row_limit=rows)
    return ["```", *table.strip("\n").splitlines(), "```"]


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--quick", action="store_true", help="few steps (a smoke test)")
    parser.add_argument("--threads", type=int, default=1, help="torch.set_num_threads")
    parser.add_argument("--steps", type=int, default=300, help="timed steps per round")
    parser.add_argument("--rounds", type=int, default=5)
    parser.add_argument("--device", default="cuda" if torch.cuda.is_available() else "cpu")
    parser.add_argument("--profile", action="store_true", help="append torch.profiler tables")
    parser.add_argument("--out", default=None, help="put the Markdown section into this file")
    args = parser.parse_args(argv)
    if args.quick:
        args.steps, args.rounds = 20, 1
    torch.set_num_threads(args.threads)
    data = make_data()
    impls: dict[tuple[str, str], object] = {}
    trainers = {}
    for algo in ("iql", "cql"):
        for variant, default_adam in (("ours", False), ("ours, main's Adam", True)):
            mine = _ours(algo, data, args.device, default_adam)
            if mine is not None:
                impls[(algo, variant)], trainers[(algo, variant)] = mine
        impls[(algo, "reference")] = Reference(algo, data, args.device).run
    warm = max(10, args.steps // 5)
    for run in impls.values():
        run(warm)
    for trainer in trainers.values():
        trainer.timers.update(sample_s=0.0, update_s=0.0)
        trainer._timed_steps = 0
    wall: dict[tuple[str, str], list[float]] = {k: [] for k in impls}
    speed: dict[tuple[str, str], list[float]] = {k: [] for k in impls}
    order = list(impls)
    for r in range(args.rounds):
        # rotate the order each round: a position in the round must not favour anyone
        for key in order[r % len(order) :] + order[: r % len(order)]:
            w, c = timed(impls[key], args.steps, args.device)
            wall[key].append(w)
            speed[key].append(c if args.device == "cpu" else w)
            if key in trainers:
                trainers[key]._timed_steps += args.steps
    median = {k: statistics.median(v) for k, v in speed.items()}
    median_wall = {k: statistics.median(v) for k, v in wall.items()}

    # the reference's phase split, on extra steps (the marks synchronize on CUDA)
    phases = {}
    for algo in ("iql", "cql"):
        ref = Reference(algo, data, args.device)
        ref.run(warm)
        ref.timed = True
        ref.run(args.steps)
        phases[algo] = {k: v / args.steps for k, v in ref.phases.items()}

    clock = "process CPU time" if args.device == "cpu" else "wall time (CUDA synchronized)"
    lines = [
        "# function_approx: gradient steps per second, ours vs a single-file reference",
        "",
        *machine("torch", "numpy"),
        f"- command: `python bench/bench_function_approx.py {shlex.join(argv or sys.argv[1:])}`",
        f"- device {args.device}, torch.set_num_threads({args.threads}) "
        f"(torch.get_num_threads() = {torch.get_num_threads()})",
        f"- {args.rounds} rounds x {args.steps} timed steps after {warm} warm-up steps, all "
        "implementations interleaved in each round (order rotated); "
        f"steps/s by {clock} (median of the rounds; the wall-time median beside it)",
        f"- obs_dim {OBS_DIM}, {NUM_ACTIONS} actions, N = {N}, batch {BATCH}, mlp:256,256, "
        f"Adam lr {LR} constant, polyak {POLYAK}, float32",
        "",
        "| learner | implementation | steps/s | wall steps/s | ours / reference "
        "| rounds (steps/s) |",
        "|---|---|---|---|---|---|",
    ]
    for algo in ("iql", "cql"):
        ref = median[(algo, "reference")]
        keys = [k for k in impls if k[0] == algo]
        if (algo, "ours") not in impls:
            lines.append(
                f"| {algo.upper()} | ours | not merged yet (function_approx.learners.{algo}) "
                "| - | - | - |"
            )
        for key in keys:
            m = median[key]
            ratio = "-" if key[1] == "reference" else f"{m / ref:.2f}"
            rounds = ", ".join(f"{v:.0f}" for v in speed[key])
            lines.append(
                f"| {algo.upper()} | {key[1]} | {m:.0f} | {median_wall[key]:.0f} | {ratio} "
                f"| {rounds} |"
            )
    iql_ref, cql_ref = median[("iql", "reference")], median[("cql", "reference")]
    ours_cql = (
        f"ours {median[('iql', 'ours')] / median[('cql', 'ours')]:.2f}"
        if ("cql", "ours") in median
        else "ours: CQL not merged yet"
    )
    lines += [
        "",
        f"A CQL(H) step costs {iql_ref / cql_ref:.2f} IQL steps (reference; {ours_cql}).",
        "",
        f"Where the time goes, ms per step ({clock}): the reference's phases (marked inside its "
        "step), the trainer's own sample/update timers (wall time) for ours.",
        "",
        "| learner | implementation | sample | forward | backward | optimizer | polyak |",
        "|---|---|---|---|---|---|---|",
    ]
    for algo in ("iql", "cql"):
        p = {k: 1e3 * v for k, v in phases[algo].items()}
        lines.append(
            f"| {algo.upper()} | reference | {p['sample']:.2f} | {p['forward']:.2f} | "
            f"{p['backward']:.2f} | {p['optimizer']:.2f} | {p['polyak']:.2f} |"
        )
        for key, tr in trainers.items():
            if key[0] != algo:
                continue
            n = tr._timed_steps
            sample, update = 1e3 * tr.timers["sample_s"] / n, 1e3 * tr.timers["update_s"] / n
            lines.append(
                f"| {algo.upper()} | {key[1]} (Trainer timers, wall) | {sample:.2f} | "
                f"update = forward + backward + optimizer + end_step: {update:.2f} "
                f"({100 * sample / (sample + update):.1f} % sampling) | | | |"
            )
    if args.profile:
        for key, run in impls.items():
            if key[1] == "ours, main's Adam":
                continue
            lines += ["", f"torch.profiler, {key[0].upper()} {key[1]}, {args.steps} steps:", ""]
            lines += _profile(run, args.steps)
    if args.out:  # the measured section only: notes written around it are kept
        update_section(args.out, "bench-function-approx", lines)
    print("\n".join(lines))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
