r"""Benchmark: one continuous CQL(H) step against one continuous IQL step (issue 10, part 1).

Usage::

    python bench/bench_continuous.py [--steps 20] [--rounds 5] [--threads 1] [--samples 10]

Hopper sizes: batch 256, ``mlp:256,256``, obs_dim 11, action_dim 3 in [-1, 1]^3, float32, CPU,
``torch.set_num_threads(1)``, Adam, Polyak 0.005; random batches (no environment: only the step's
cost). The library's learners (``function_approx.learners``) as the trainer calls them,
``update`` + ``end_step``: IQL with a Gaussian actor (V, Q, AWR policy: three networks, one step
each) and CQL(H) (tanh-Gaussian actor, two critics, N = ``--samples`` actions per proposal).
"CQL, vmap twin" is the same CQL with the two critics as one module of stacked parameters
evaluated by ``torch.func.vmap`` (the "one module evaluated once" alternative to the library's
:class:`~function_approx.learners.cql.TwinCritic`, which calls each critic once on the stacked
actions). Each round times ``--steps`` steps of each, interleaved, in process CPU time (the
machine is shared: wall time also counts waiting for a core); the medians over ``--rounds``.

Measured here (Intel Xeon with AMX, 2 logical cores shared with other jobs, load average 6.3;
process CPU time, median of 5 rounds of 20 steps; 14:30 UTC, main 9328d75 + this branch)::

    IQL step                   7.7 ms
    CQL step (TwinCritic)     93.7 ms   12.2x IQL
    CQL step (vmap twin)     109.4 ms   14.3x IQL (slower: so the library calls each critic once)
    CQL phases (ms/step): actor loss + step 6.1; critic loss forward 41.5, of which the two
    critics on the stacked (3N+1)·B = 7936 rows 38.6; critic backward 52.8; Adam + Polyak 1.1.

Where the time goes: about 90 % of the CQL step is the penalty's pass, both critics on 3N + 1 = 31
actions per state, forward and backward: 2 × 7936 rows through the 256-wide MLP, ~3.3·10^9
multiply-adds a step (forward 1.1·10^9; the backward twice that, the hidden layer's input and
weight gradients), against ~0.21·10^9 for IQL's whole step (about 12 passes of 256 rows: V, Q, π
forward and backward, the target and V(s')); the ratio of the arithmetic is ~16, the measured
ratio 12 (IQL's step has relatively more per-op overhead). The fp32 matmuls run near the core's
peak (one (7936 × 256) @ (256 × 256) product: 7.8 ms, 66·10^9 multiply-adds/s), so the ratio is the
estimator's arithmetic at N = 10 (the CQL paper's and CORL's), not overhead, and ≤ 5x is not
reachable without changing the numbers computed: fewer samples (``--samples 4``, 13 rows per
state: 43.0 ms, 5.9x IQL at 7.3 ms, same session),
or bf16 matmuls on this CPU's AMX (the same product in bfloat16: 0.83 ms, 9.4x faster; not done:
bf16 keeps 8 bits of mantissa, too few for a TD regression to Q ~ 300). Computing the first
layer's observation part once per state instead of once per action gains nothing measurable (the
two critics' pass, forward and backward, in a micro-benchmark: 71 against 72 ms): the first layer
is 5 % of the multiply-adds. The issue's "~15x" compared single-file
implementations; this is the library's, both sides.
"""

from __future__ import annotations

import argparse
import copy
import statistics
import sys
import time
from pathlib import Path

import torch
from torch import nn
from torch.func import functional_call, stack_module_state, vmap

sys.path.insert(0, str(Path(__file__).resolve().parent))
sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from _common import machine

from function_approx.data import Batch
from function_approx.learners.cql import CQL, CQLConfig
from function_approx.learners.iql import IQL, IQLConfig
from function_approx.networks import Task

B, OBS_DIM, ACTION_DIM, FEATURES = 256, 11, 3, "mlp:256,256"


class VmapTwin(nn.Module):
    """Two critics as one module: their parameters stacked, evaluated by one ``vmap``."""

    def __init__(self, first: nn.Module, second: nn.Module) -> None:
        super().__init__()
        params, buffers = stack_module_state([first, second])
        self.params = nn.ParameterDict(
            {k.replace(".", "/"): nn.Parameter(v) for k, v in params.items()}
        )
        self.buffers_ = buffers
        self.base = [copy.deepcopy(first).to("meta")]  # a list: not a submodule

    def forward(self, obs: torch.Tensor, action: torch.Tensor) -> torch.Tensor:
        params = {k.replace("/", "."): v for k, v in self.params.items()}

        def one(p, b):
            return functional_call(self.base[0], (p, b), (obs, action))

        return vmap(one)(params, self.buffers_)


def _task() -> Task:
    return Task(
        num_actions=None,
        gamma=0.99,
        obs_dim=OBS_DIM,
        action_dim=ACTION_DIM,
        action_low=(-1.0,) * ACTION_DIM,
        action_high=(1.0,) * ACTION_DIM,
    )


def _batches(n: int, seed: int = 0) -> list[Batch]:
    g = torch.Generator().manual_seed(seed)
    out = []
    for _ in range(n):
        out.append(
            Batch(
                obs=torch.randn(B, OBS_DIM, generator=g),
                action=torch.rand(B, ACTION_DIM, generator=g) * 2 - 1,
                reward=torch.randn(B, generator=g),
                next_obs=torch.randn(B, OBS_DIM, generator=g),
                discount=torch.full((B,), 0.99),
                weight=torch.full((B,), 1.0 / B),
                init_obs=torch.zeros(1, OBS_DIM),
                init_weight=torch.ones(1),
                index=torch.arange(B),
            )
        )
    return out


def _learners(samples: int) -> dict[str, torch.nn.Module]:
    common = {"features": FEATURES, "batch_size": B, "polyak": 0.005, "lr": 3e-4}
    torch.manual_seed(0)
    learners = {
        "IQL": IQL(IQLConfig(**common), _task()),
        "CQL": CQL(CQLConfig(num_samples=samples, **common), _task()),
    }
    vm = CQL(CQLConfig(num_samples=samples, **common), _task())
    vm.q = VmapTwin(*vm.q.critics)
    vm.q_target = copy.deepcopy(vm.q).requires_grad_(False)
    vm._targets = [(vm.q_target, vm.q)]
    vm.optimize("q", vm.q.parameters())
    learners["CQL, vmap twin"] = vm
    return learners


def _time(learner, batches, steps: int) -> float:
    start = time.process_time()
    for step in range(steps):
        learner.update(batches[step % len(batches)], step)
        learner.end_step()
    return (time.process_time() - start) / steps


def _phases(learner: CQL, batches, steps: int) -> dict[str, float]:
    """Process CPU seconds per step of the CQL step's parts."""
    totals = dict.fromkeys(
        (
            "actor",
            "critic forward",
            "critics on the stacked rows",
            "critic backward",
            "critic Adam + Polyak",
        ),
        0.0,
    )
    for step in range(steps):
        batch = batches[step % len(batches)]
        t0 = time.process_time()
        learner.minimize("pi", learner.actor_loss(batch, learner._draws))
        t1 = time.process_time()
        loss = learner.critic_loss(batch, learner._draws)
        t2 = time.process_time()
        optimizer = learner._optimizers["q"]
        optimizer.zero_grad(set_to_none=True)
        loss.backward()
        t3 = time.process_time()
        optimizer.step()
        learner.end_step()
        t4 = time.process_time()
        n = 3 * learner.config.num_samples + 1
        obs = batch.obs.expand(n, *batch.obs.shape)
        action = batch.action.expand(n, *batch.action.shape)
        t5 = time.process_time()
        learner.q(obs, action)
        t6 = time.process_time()
        for name, dt in zip(totals, (t1 - t0, t2 - t1, t6 - t5, t3 - t2, t4 - t3), strict=True):
            totals[name] += dt / steps
    return totals


def main(argv: list[str] | None = None) -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--steps", type=int, default=20)
    parser.add_argument("--rounds", type=int, default=5)
    parser.add_argument("--threads", type=int, default=1)
    parser.add_argument("--samples", type=int, default=10)
    args = parser.parse_args(argv)
    print("\n".join(machine("torch")))
    torch.set_num_threads(args.threads)
    learners = _learners(args.samples)
    batches = _batches(8)
    for learner in learners.values():  # warm-up
        _time(learner, batches, 3)
    times: dict[str, list[float]] = {name: [] for name in learners}
    names = list(learners)
    for r in range(args.rounds):
        for name in names[r % len(names) :] + names[: r % len(names)]:
            times[name].append(_time(learners[name], batches, args.steps))
    median = {name: statistics.median(v) for name, v in times.items()}
    for name, t in median.items():
        ratio = t / median["IQL"]
        rounds = [round(1e3 * x, 1) for x in times[name]]
        print(f"{name:16s} {1e3 * t:8.1f} ms/step  ({ratio:.1f}x IQL)  rounds {rounds}")
    phases = _phases(learners["CQL"], batches, args.steps)
    print("CQL phases (ms/step):", {k: round(1e3 * v, 1) for k, v in phases.items()})


if __name__ == "__main__":
    main()
