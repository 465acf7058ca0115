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

The columns and the resume rules: ``bench/_offline_table.py``. The value check (part 5) reads
the behaviour policy's Monte-Carlo return from :func:`function_approx.gym_tasks.discounted_returns`
and its τ-expectile from :func:`exactrl.expectile.expectile`.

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

"""

from __future__ import annotations

import os
import sys

sys.path.insert(0, os.path.dirname(os.path.abspath(__file__)))
sys.path.insert(0, os.path.dirname(os.path.dirname(os.path.abspath(__file__))))

import _offline_table

from function_approx.gym_tasks import QUALITIES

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
DATASETS = ("medium", "medium-expert", "random")
#: Episodes per dataset (``--data-episodes``) and the seed of its collection.
DATA_EPISODES, DATA_SEED = 100, 0
DEFAULT_OUT = os.path.join(os.path.dirname(os.path.abspath(__file__)), "cartpole_offline_results")


def _make_data(quality: str, episodes: int, seed: int):
    from function_approx import gym_tasks

    return gym_tasks.make_dataset(quality, episodes=episodes, seed=seed)


def _normalized(mean: float) -> float:
    from function_approx import gym_tasks

    return 100.0 * float(gym_tasks.normalized_return(mean))


#: The CartPole table (bench/_offline_table.py runs it).
CARTPOLE = _offline_table.Bench(
    title="CartPole offline: IQL, EIQL, CQL(H), BC",
    script="bench/cartpole_offline.py",
    env="cartpole",
    common=COMMON,
    objective=OBJECTIVE,
    datasets=DATASETS,
    qualities=QUALITIES,
    data_episodes=DATA_EPISODES,
    data_seed=DATA_SEED,
    steps=6000,
    make_data=_make_data,
    spec=lambda quality, episodes, seed: f"cartpole:{quality},episodes={episodes},seed={seed}",
    normalized=_normalized,
    packages=("torch", "gymnasium", "scipy"),
)


def main(argv: list[str] | None = None) -> int:
    return _offline_table.main(CARTPOLE, DEFAULT_OUT, argv)


if __name__ == "__main__":
    raise SystemExit(main())
