r"""Experiment: the Logistic-Q-learning authors' practical Q-REPS on CartPole-v1 (issue 9, part 4).

Usage::

    python bench/cartpole_qreps_authors.py [--variant NAME ...] [--set FIELD=VALUE ...]
                                           [--seeds 0-4] [--jobs 2] [--json runs.jsonl]

A standalone re-implementation, from a reading of sebascuri/qreps (``exps/environments/
cart_pole/cart_pole_run.py`` with ``QREPSAgent``, ``QREPS``, ``QREPSPolicy``,
``SoftValueFunction``, ``AccumulativeModule``) on the rllib commit it pins (16fd889), of the
algorithm that reached 200 on CartPole-v0 at episode 13 (their seed 0). Not our library's
learner (``function_approx.learners.qreps``, the textbook iterated Q-REPS), which
``bench/cartpole_online.py`` tunes (best 0/5 seeds at 475).

The algorithm (``authors``; what the code does, read line by line)
----------------------------------------------------------------
- Features: :math:`\phi(s) = \tanh(A s + b)`, one hidden layer of 200 units with PyTorch's
  default initialization, frozen; raw observations. (rllib's ``NNQFunction`` defaults to
  ``non_linearity="Tanh"``: not ReLU.) :math:`Q_\theta(s, \cdot) = W \phi(s) + c`, only
  :math:`(W, c)` trained, warm-started across iterations, one Adam (lr 0.08, coupled L2
  ``weight_decay`` 1e-4) for the whole run, so its moments persist.
- Acting: episode :math:`e = 1, 2, \dots` samples :math:`a \sim \mathrm{softmax}(\alpha\, e\,
  Q(s, \cdot))` (``QREPSPolicy`` returns ``temperature * q * counter`` and its ``counter`` is
  incremented by ``policy.reset()``, which ``AbstractAgent.start_episode`` calls at every
  episode): the temperature grows with the number of EPISODES, not of iterations.
- Every 4 episodes (``num_rollouts``): 200 full-batch Adam steps on those episodes'
  transitions (the buffer is emptied after each learn) of

  .. math:: L = \frac1N \sum_n \Big[\tfrac1\eta \log\!\sum_{\text{1 term}} e^{\eta\,\delta_n}
            + (1-\gamma) V(s_n)\Big]
            = \frac1N \sum_n \big[\delta_n + (1-\gamma) V(s_n)\big],\qquad
     \delta_n = r_n + \gamma (1-d_n) V(s'_n) - Q(s_n, a_n),\quad
     V(s) = \tfrac1\alpha \log \textstyle\sum_a e^{\alpha Q(s, a)}.

  The shapes: ``ExperienceReplay.all_data`` stacks the stored 0-d actions and rewards into
  (N,) and the states into (N, 4); ``NNQFunction(state, action)`` gathers to (N,), so
  ``td`` is (N,), ``td.unsqueeze(-1)`` is (N, 1) and ``logsumexp(dim=-1)`` runs over one
  element: the loss is per-sample, LINEAR in δ, and η drops out; so does the reward, from the
  gradient, whatever its values (δ is linear in r, which does not depend on θ). Telescoping
  over an episode (:math:`s'_n = s_{n+1}`, :math:`d = 1` on the last step, which old gym set
  at the 200-step limit too):
  :math:`N L = \sum_n [V(s_n) - Q(s_n, a_n)] - \gamma \sum_{\text{episodes}} V(s_0) + \text{const}
  = \tfrac1\alpha \sum_n -\log \mathrm{softmax}(\alpha Q(s_n))_{a_n} - \gamma \sum V(s_0)
  + \text{const}`: behaviour cloning of the batch's own actions, in which an episode weighs its
  length (= its return), plus a push up on the start states' values.
- ``AccumulativeModule`` (the average :math:`\bar Q = (k \bar Q_{k-1} + Q_\theta)/(k+1)`) is
  INERT on CartPole: its ``reset()`` (which accumulates and increments ``k``) is called only by
  the exact and saddle-point agents' ``algorithm.reset()``; ``QREPSAgent``'s algorithm
  (``QREPS``) inherits rllib's ``AbstractAlgorithm.reset``, which copies the old policy only.
  So ``k = 0`` throughout and :math:`\bar Q = Q_\theta`.
- The prior in V is uniform (without the :math:`-\log A` term: a constant, no effect).

On CartPole-v1 episodes are capped at 500 (the v1 time limit; the authors' v0 cap was 200) and,
as in old gym, the time limit ends an episode with ``d = 1`` unless ``bootstrap_truncated``.

Switches (:class:`Variant`), for the ablations: ``loss="elbe"`` the true empirical
logistic Bellman error, :math:`\frac1\eta \log \frac1N \sum_n e^{\eta \delta_n} + (1-\gamma)
\frac1N \sum_n V(s_n)`; ``average=True`` makes the accumulation live (after each learn
:math:`\bar W \leftarrow (k \bar W + W)/(k+1)`, :math:`k \leftarrow k + 1`, and both the
objective and the policy see :math:`\bar Q`); ``prior="policy"``: :math:`V(s) = \frac1\alpha
\log \sum_a \pi_{\rm old}(a|s) e^{\alpha \bar Q(s,a)}` with :math:`\pi_{\rm old}` the acting
policy when the learn starts (frozen); ``counter`` ``"episode"`` (theirs), ``"iteration"``
(the number of the current iteration, from 1) or ``"one"``; ``activation="relu"``;
``obs_scale=True`` divides the observations by :data:`function_approx.gym_tasks.OBS_SCALE`;
``rollouts`` episodes per iteration; ``weight_decay``.

Each run: 50 training episodes; its final return is the mean of the last 5 (the issue's bar:
>= 475 in >= 4 of 5 seeds). Randomness: ``torch.manual_seed(seed)`` for the initialization, a
``numpy.random.default_rng(seed)`` for the reset seeds and the actions. ``torch.set_num_threads
(1)``; ``--jobs`` processes run seeds in parallel.

Results
-------
The full tables, the commands and the discussion are in
``bench/cartpole_qreps_authors_results.md``; times are per run with 2 processes on a shared
2-core machine. Final returns (mean of the last 5 of 50 training episodes) per seed, seeds
0-4 unless said; the bar needs >= 475 on 4 of 5 seeds. Nothing meets it.

- (a) ``authors``: 9, 10, 10, 10, 13 (0/5; seeds 0-19: 0/20, 20 ± 26), 2.7 s/run. With their
  200-step cap (``authors-v0cap``) 0 of 50 seeds reach 200 within 25 episodes (their seed 0 did at
  episode 13; the first iteration's logged loss, mean δ and mean V match theirs: 50, 47, 365 over
  50 seeds against their 58, 54, 345).
- (b) ``authors-elbe``: 21, 31, 43, 23, 18 (0/5; seeds 0-19: 0/20, 40 ± 29), 2.9 s/run.
- the brief's reading (ReLU, average live) ``brief``: 13, 11, 10, 21, 15; ``brief-elbe``: 16, 74,
  58, 52, 22.
- (c) ``authors-scaled`` 10, 11, 9, 10, 39; ``authors-5ep`` 10, 9, 9, 10, 15;
  ``authors-scaled-5ep`` 10, 9, 500, 12, 500 (2/5, 3.9 s/run); ``elbe-scaled`` 500, 33, 228, 35,
  42; ``elbe-5ep`` 15, 34, 54, 20, 20; ``elbe-scaled-5ep`` 10, 56, 500, 28, 17. Best neighbour
  found: ``--set obs_scale=true rollouts=5 loss=elbe eta=0.03`` 500, 47, 500, 36, 500 (3/5,
  11 s/run).
- (d) that one on the fresh seeds 5-9: 500, 34, 54, 35, 49 (1/5; seeds 0-19: 5/20, 228 ± 206).
- one switch at a time on ``authors-scaled-5ep`` (seeds 0-19, hits / mean): base 3/20, 89; Q̄ live
  2/20, 66; prior π_old 0/20, 11; ELBE 4/20, 135; no weight decay 1/20, 60; counter per iteration
  1/20, 39; counter 1 0/20, 21; ReLU 0/20, 19. The per-episode sharpening, the tanh features and
  the scaled observations matter; the average, the weight decay and the per-sample form do not
  (the ELBE is at least as good).
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import sys
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(ROOT))

#: Training episodes per run, the bar and the window of the issue.
EPISODES, TARGET, WINDOW = 50, 475.0, 5


@dataclasses.dataclass(frozen=True)
class Variant:
    """One setting of the re-implementation (module docstring)."""

    #: "sample" (theirs: (1/η) logsumexp over a singleton = δ) or "elbe" (log-mean-exp over N).
    loss: str = "sample"
    #: the logistic temperature η (drops out of the per-sample loss).
    eta: float = 0.01
    #: the soft-max temperature α of V and of the policy.
    alpha: float = 0.01
    #: Adam learning rate.
    lr: float = 0.08
    #: Adam's coupled L2 weight decay.
    weight_decay: float = 1e-4
    #: episodes per iteration.
    rollouts: int = 4
    #: full-batch Adam steps per iteration.
    steps: int = 200
    #: discount.
    gamma: float = 0.99
    #: hidden units of the frozen layer.
    hidden: int = 200
    #: "tanh" (rllib's default, theirs) or "relu".
    activation: str = "tanh"
    #: make the AccumulativeModule live (theirs is inert).
    average: bool = False
    #: "uniform" (theirs) or "policy" (the acting policy at the learn, frozen).
    prior: str = "uniform"
    #: the policy's multiplier: "episode" (theirs), "iteration" or "one".
    counter: str = "episode"
    #: divide observations by gym_tasks.OBS_SCALE.
    obs_scale: bool = False
    #: episode cap (CartPole-v1's time limit).
    max_steps: int = 500
    #: bootstrap V(s') on time-limit truncation (theirs: d = 1 there, old gym).
    bootstrap_truncated: bool = False


#: The named variants; ``authors`` is the reading of their code, the others change one thing
#: (or the few named) on top of it.
VARIANTS: dict[str, Variant] = {
    "authors": Variant(),
    "authors-elbe": Variant(loss="elbe"),
    "authors-scaled": Variant(obs_scale=True),
    "authors-5ep": Variant(rollouts=5),
    "authors-scaled-5ep": Variant(obs_scale=True, rollouts=5),
    "authors-relu": Variant(activation="relu"),
    "authors-avg": Variant(average=True),
    "authors-prior": Variant(prior="policy"),
    "authors-nowd": Variant(weight_decay=0.0),
    "authors-iter": Variant(counter="iteration"),
    "authors-one": Variant(counter="one"),
    "authors-boot": Variant(bootstrap_truncated=True),
    "authors-v0cap": Variant(max_steps=200),
    "elbe-scaled": Variant(loss="elbe", obs_scale=True),
    "elbe-5ep": Variant(loss="elbe", rollouts=5),
    "elbe-scaled-5ep": Variant(loss="elbe", obs_scale=True, rollouts=5),
    # the integrator's reading: ReLU features, the average live
    "brief": Variant(activation="relu", average=True),
    "brief-elbe": Variant(activation="relu", average=True, loss="elbe"),
}


def run_one(variant: Variant, seed: int) -> dict:
    """Train ``variant`` for :data:`EPISODES` episodes on CartPole-v1; its returns and time."""
    import gymnasium
    import torch

    from function_approx.gym_tasks import OBS_SCALE

    torch.set_num_threads(1)
    torch.manual_seed(seed)
    rng = np.random.default_rng(seed)
    v = variant
    start = time.perf_counter()

    hidden_layer = torch.nn.Linear(4, v.hidden)  # frozen: PyTorch's default initialization
    head = torch.nn.Linear(v.hidden, 2)  # trained, warm-started
    A = hidden_layer.weight.detach().double().numpy()
    b = hidden_layer.bias.detach().double().numpy()
    scale = np.asarray(OBS_SCALE if v.obs_scale else (1.0, 1.0, 1.0, 1.0))
    act = np.tanh if v.activation == "tanh" else (lambda x: np.maximum(x, 0.0))

    def features(obs: np.ndarray) -> np.ndarray:
        return act((obs / scale) @ A.T + b)

    optimizer = torch.optim.Adam(head.parameters(), lr=v.lr, weight_decay=v.weight_decay)
    # the accumulated average of the finished iterations' heads, and their count k
    W_bar = head.weight.detach().clone()
    c_bar = head.bias.detach().clone()
    k = 0

    def q_bar(phi: torch.Tensor) -> torch.Tensor:
        q = head(phi)
        if v.average and k > 0:
            q = (k * (phi @ W_bar.T + c_bar) + q) / (k + 1)
        return q

    env = gymnasium.make("CartPole-v1")
    returns: list[float] = []
    entropies: list[float] = []  # the policy's mean entropy per step, per episode
    duals: list[float] = []  # the loss averaged over each iteration's steps (their dual_loss)
    tds: list[float] = []  # the mean δ, averaged likewise (their td)
    values: list[float] = []  # the mean V(s_n), averaged likewise
    buffer: list[tuple] = []
    iteration = 1
    for episode in range(1, EPISODES + 1):
        multiplier = {"episode": episode, "iteration": iteration, "one": 1}[v.counter]
        with torch.no_grad():
            W = head.weight.double().numpy().copy()
            c = head.bias.double().numpy().copy()
            if v.average and k > 0:
                W = (k * W_bar.double().numpy() + W) / (k + 1)
                c = (k * c_bar.double().numpy() + c) / (k + 1)
        obs, _ = env.reset(seed=int(rng.integers(2**31)))
        total = entropy = 0.0
        for _t in range(v.max_steps):
            logits = v.alpha * multiplier * (W @ features(obs) + c)
            p1 = 1.0 / (1.0 + np.exp(np.clip(logits[0] - logits[1], -700.0, 700.0)))
            a = int(rng.random() < p1)
            entropy -= sum(p * np.log(p) for p in (p1, 1.0 - p1) if p > 0.0)
            next_obs, r, terminated, truncated, _ = env.step(a)
            total += r
            stop = terminated or truncated or _t + 1 == v.max_steps
            done = terminated or (stop and not v.bootstrap_truncated)
            buffer.append((obs, a, r, next_obs, float(done)))
            obs = next_obs
            if stop:
                break
        returns.append(total)
        entropies.append(entropy / total)

        if episode % v.rollouts == 0:  # learn on this iteration's episodes, then forget them
            s, a_, r_, s2, d = (np.asarray(x) for x in zip(*buffer, strict=True))
            buffer = []
            phi = torch.as_tensor(features(s), dtype=torch.float32)
            phi2 = torch.as_tensor(features(s2), dtype=torch.float32)
            a_t = torch.as_tensor(a_, dtype=torch.long)
            r_t = torch.as_tensor(r_, dtype=torch.float32)
            d_t = torch.as_tensor(d, dtype=torch.float32)
            if v.prior == "policy":
                with torch.no_grad():
                    logp = torch.log_softmax(v.alpha * multiplier * q_bar(phi), -1)
                    logp2 = torch.log_softmax(v.alpha * multiplier * q_bar(phi2), -1)
            else:
                logp = logp2 = torch.zeros(())
            dual = mean_td = mean_v = 0.0
            for _ in range(v.steps):
                q = q_bar(phi)
                value = torch.logsumexp(v.alpha * q + logp, -1) / v.alpha
                next_value = torch.logsumexp(v.alpha * q_bar(phi2) + logp2, -1) / v.alpha
                td = r_t + v.gamma * (1.0 - d_t) * next_value - q.gather(1, a_t[:, None])[:, 0]
                if v.loss == "sample":
                    loss = td.mean()  # (1/η) logsumexp(η td) over a singleton axis = td
                else:
                    log_n = float(np.log(len(td)))
                    loss = (torch.logsumexp(v.eta * td, 0) - log_n) / v.eta
                loss = loss + (1.0 - v.gamma) * value.mean()
                dual += float(loss) / v.steps
                mean_td += float(td.mean()) / v.steps
                mean_v += float(value.mean()) / v.steps
                optimizer.zero_grad()
                loss.backward()
                optimizer.step()
            duals.append(dual)
            tds.append(mean_td)
            values.append(mean_v)
            if v.average:
                with torch.no_grad():
                    W_bar = (k * W_bar + head.weight) / (k + 1)
                    c_bar = (k * c_bar + head.bias) / (k + 1)
                k += 1
            iteration += 1
    env.close()
    return {
        "seed": seed,
        "returns": returns,
        "entropy": entropies,
        "dual_loss": duals,
        "td": tds,
        "value": values,
        "final": float(np.mean(returns[-WINDOW:])),
        "time_s": time.perf_counter() - start,
    }


def _job(item: tuple[str, Variant, int]) -> dict:
    name, variant, seed = item
    record = run_one(variant, seed)
    record["variant"] = name
    record["settings"] = dataclasses.asdict(variant)
    return record


def _seeds(text: str) -> list[int]:
    if "-" in text:
        lo, hi = text.split("-")
        return list(range(int(lo), int(hi) + 1))
    return [int(x) for x in text.split(",")]


def _overrides(pairs: list[str]) -> dict:
    fields = {f.name: f.type for f in dataclasses.fields(Variant)}
    out: dict = {}
    for pair in pairs:
        key, _, text = pair.partition("=")
        if key not in fields:
            raise SystemExit(f"--set: unknown field {key!r}; fields: {', '.join(fields)}")
        kind = fields[key]
        if kind == "bool":
            out[key] = text.lower() in ("1", "true", "yes")
        elif kind == "int":
            out[key] = int(text)
        elif kind == "float":
            out[key] = float(text)
        else:
            out[key] = text
    return out


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--variant", nargs="+", default=["authors"], choices=sorted(VARIANTS))
    parser.add_argument("--seeds", default="0-4", help="'0-4' or '0,2,5'")
    parser.add_argument("--jobs", type=int, default=2)
    parser.add_argument("--json", type=Path, help="append one JSON line per run")
    parser.add_argument(
        "--set",
        nargs="+",
        default=[],
        metavar="FIELD=VALUE",
        help="override Variant fields of every variant run, e.g. --set obs_scale=true rollouts=5",
    )
    args = parser.parse_args(argv)
    seeds = _seeds(args.seeds)
    overrides = _overrides(args.set)
    suffix = "".join(f" {k}={v}" for k, v in overrides.items())
    variants = {
        name + suffix: dataclasses.replace(VARIANTS[name], **overrides) for name in args.variant
    }
    items = [(name, variant, s) for name, variant in variants.items() for s in seeds]
    if args.jobs > 1:
        import multiprocessing

        with multiprocessing.get_context("spawn").Pool(args.jobs) as pool:
            records = pool.map(_job, items, chunksize=1)
    else:
        records = [_job(item) for item in items]
    if args.json:
        with open(args.json, "a") as f:
            for record in records:
                f.write(json.dumps(record) + "\n")
    for name in variants:
        runs = [r for r in records if r["variant"] == name]
        finals = [r["final"] for r in runs]
        hits = sum(f >= TARGET for f in finals)
        times = np.mean([r["time_s"] for r in runs])
        text = ", ".join(f"{f:.0f}" for f in finals)
        print(
            f"{name:28s} seeds {args.seeds}: finals {text}; mean {np.mean(finals):.0f} ± "
            f"{np.std(finals):.0f}; >= {TARGET:.0f}: {hits}/{len(finals)}; {times:.1f} s/run"
        )
    return 0


if __name__ == "__main__":
    sys.exit(main())
