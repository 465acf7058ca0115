r"""The README's MuJoCo offline table: IQL, EIQL, CQL(H) and BC on InvertedPendulum-v5 datasets
made here in Minari's format (issue 10, parts 2, 3 and 6).

Usage::

    python bench/mujoco_offline.py [--seeds 5] [--steps 20000]
                                   [--datasets medium,medium-expert,expert,random]
                                   [--algos iql,eiql,cql,bc] [--data-episodes 100]
                                   [--out bench/mujoco_offline_results] [--estimate] [--fresh]

Compute budget (measured here, 2-core machine, one torch thread, ``mlp:64,64``): IQL 345, EIQL
310, BC 930, CQL 56 steps/s, so a (dataset, seed) costs ~58 s for IQL, ~65 s for EIQL, ~22 s for
BC and ~6 min for CQL at 2·10^4 steps: the whole table (4 datasets × 5 seeds × 4 learners) ~2.8 h
on one core; ``--estimate`` prints the estimate for a machine and stops. It resumes per cell.

The datasets (:func:`function_approx.mujoco_tasks.make_dataset`, collection seed 0, into a
temporary Minari root: they are rebuilt bit for bit from their seeds, not stored), with
``--data-episodes E`` scaling the episode counts by E/100:

============== =========== ======================================================================
dataset        episodes    behaviour
============== =========== ======================================================================
random         2000        uniform in the action box (~5 steps per episode)
medium         100         the angle-only PD controller with Gaussian action noise σ = 1 (~160)
expert         20          the LQR with noise σ = 0.5 (still 1000, the time limit)
medium-expert  100         half medium (σ = 1), half expert (σ = 0.5)
============== =========== ======================================================================

Why noise. D4RL's datasets are its SAC policies' *stochastic* actions. The deterministic PD
controller (261 ± 23) gives every state one action, so no learner can tell a better one: measured
(IQL τ 0.7, β 3, 2·10^4 steps, seed 0, 100 episodes) normalized 26.1, its behaviour's 25.7 — IQL
*is* BC there. With σ = 1 the actions vary, the behaviour scores 148 (normalized 14.4) and IQL
reaches 1000 by 10^4 steps (one seed; the table has five); σ = 0.3 gives the behaviour 306 and
IQL 92 after 2·10^4 steps (the noise too small to show the cart's recovery).

Settings (:data:`COMMON`, :data:`OBJECTIVE`): the MuJoCo defaults of
:data:`function_approx.config.TASK_DEFAULTS` (minibatch 256, Adam at 3e-4, cosine decay) with two
changes: ``mlp:64,64`` networks (the papers' 256-wide ones are 2.6x (IQL) to 5x (CQL) slower per
step here: 134 against 345 IQL steps/s) and target rate 0.05 instead of 0.005: with 0.005 the value
needs far more than 2·10^4 steps (measured on the deterministic medium data: Q(s0) 63 against a
Monte-Carlo return of 93 at 2·10^4 steps; 0.05: 93.7 against 92.8). IQL τ 0.7, β 3 (the IQL
paper's locomotion values); EIQL p 0.1, τ 0.7, the out-of-sample action the AWR actor's mode;
CQL(H) α 5 (the CQL paper's MuJoCo value), 10 sampled actions per proposal, entropy weight 0.2;
BC a Gaussian. γ 0.99. The columns, the Mann-Whitney U p-values against BC and the value check
(learned Q(s0, π(s0)) against the Monte-Carlo return of π, and the behaviour's): see
``bench/_offline_table.py``.
"""

from __future__ import annotations

import os
import sys
import tempfile

sys.path.insert(0, os.path.dirname(os.path.abspath(__file__)))
sys.path.insert(0, os.path.dirname(os.path.dirname(os.path.abspath(__file__))))

import _offline_table

from function_approx.config import TASK_DEFAULTS

ENV = "mujoco:InvertedPendulum-v5"

#: Settings every learner shares (the same budget for all; ``--steps`` adds the step count): the
#: MuJoCo defaults' minibatch and learning rate, the module docstring's networks and target rate.
COMMON = {
    "batch_size": TASK_DEFAULTS["mujoco"]["batch_size"],
    "lr": TASK_DEFAULTS["mujoco"]["lr"],
    "lr_schedule": "cosine",
    "optimizer": "adam",
    "features": "mlp:64,64",
    "polyak": 0.05,
}
#: Each learner's objective parameters.
OBJECTIVE = {
    "iql": {"tau": 0.7, "beta": 3.0, "weight_clip": 100.0},
    "eiql": {"p": 0.1, "tau": 0.7, "beta": 3.0, "policy": "greedy"},
    "cql": {"alpha": 5.0, "num_samples": 10, "ent": 0.2},
    "bc": {},
}
DATASETS = ("medium", "medium-expert", "expert", "random")
#: Episodes per dataset at ``--data-episodes 100`` and the behaviour's action noise.
EPISODES = {"random": 2000, "medium": 100, "expert": 20, "medium-expert": 100}
NOISE = {
    "random": 0.0,
    "medium": 1.0,
    "expert": 0.5,
    "medium-expert": {"medium": 1.0, "expert": 0.5},
}
DATA_SEED = 0
DEFAULT_OUT = os.path.join(os.path.dirname(os.path.abspath(__file__)), "mujoco_offline_results")


def _episodes(quality: str, scale: int) -> int:
    return max(1, EPISODES[quality] * scale // 100)


def _make_data(quality: str, scale: int, seed: int):
    """The dataset, written in Minari's format under a temporary root and read back."""
    from function_approx import mujoco_tasks

    with (
        tempfile.TemporaryDirectory(prefix="exactrl-bench-minari-") as root,
        mujoco_tasks.minari_root(root),
    ):
        name = mujoco_tasks.make_dataset(
            ENV, quality, _episodes(quality, scale), seed, name=f"bench-{quality}",
            noise=NOISE[quality],
        )  # fmt: skip
        return mujoco_tasks.load_dataset(name)


def _spec(quality: str, scale: int, seed: int) -> str:
    noise = NOISE[quality]
    noise = ",".join(f"{k} σ {v}" for k, v in noise.items()) if isinstance(noise, dict) else noise
    return f"{quality}: {_episodes(quality, scale)} episodes, noise {noise}, seed {seed}"


def _normalized(mean: float) -> float:
    from function_approx import mujoco_tasks

    return float(mujoco_tasks.normalized_score(ENV, mean))


#: The InvertedPendulum-v5 table (bench/_offline_table.py runs it).
INVERTED_PENDULUM = _offline_table.Bench(
    title="InvertedPendulum-v5 offline: IQL, EIQL, CQL(H), BC",
    script="bench/mujoco_offline.py",
    env=ENV,
    common=COMMON,
    objective=OBJECTIVE,
    datasets=DATASETS,
    qualities=tuple(EPISODES),
    data_episodes=100,
    data_seed=DATA_SEED,
    steps=20_000,
    make_data=_make_data,
    spec=_spec,
    normalized=_normalized,
    packages=("torch", "gymnasium", "mujoco", "minari", "scipy"),
    data_settings={"episodes": EPISODES, "noise": NOISE},
)


def main(argv: list[str] | None = None) -> int:
    return _offline_table.main(INVERTED_PENDULUM, DEFAULT_OUT, argv)


if __name__ == "__main__":
    raise SystemExit(main())
