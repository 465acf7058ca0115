r"""The README's HalfCheetah-v5 offline table: IQL, CQL(H) and BC (EIQL on request) on the
datasets made here from a SAC run (issue 10, parts 2, 3 and 6).

Usage::

    python bench/make_halfcheetah.py ...        # once: the datasets (its docstring; ~1 h of CPU)
    python bench/halfcheetah_offline.py [--seeds 5] [--steps 60000]
                                        [--datasets medium] [--algos iql,cql,bc]
                                        [--out bench/halfcheetah_offline_results] [--estimate]
                                        [--fresh]

The datasets are read from Minari's root (``MINARI_DATASETS_PATH``, default
``~/.minari/datasets``): ``halfcheetah-medium-v0`` (10^5 transitions of the SAC policy at the
step whose evaluated return is nearest a third of the final one), ``halfcheetah-medium-replay-v0``
(that step's replay buffer) and ``halfcheetah-expert-v0`` (the final policy), with the reference
returns the normalized score uses; ``bench/halfcheetah_results.md`` records how they were made
and their returns. They are not in git (about 30 MB each) and not rebuilt here: without them the
script stops with the command that makes them. ``--data-episodes`` has no effect (the datasets
are files, used whole).

Compute budget, measured here (2 shared cores, one torch thread a run; ``--estimate`` prints it
for another machine): an IQL run of 6·10^4 steps ~10 min (~110 steps/s), BC ~3 min (~400
steps/s), CQL(H) ~35 min (~30 steps/s with 3 sampled actions per proposal): the defaults (5 seeds
× IQL, CQL, BC on ``medium``) are about 4 h of one core; run two processes with disjoint
``--algos`` and their own ``--out``, then ``--merge`` (``bench/_offline_table.py``), or use a
GPU. It resumes per cell.

Settings (:data:`COMMON`, :data:`OBJECTIVE`): the MuJoCo defaults of
:data:`function_approx.config.TASK_DEFAULTS` (minibatch 256, Adam at 3e-4, cosine decay,
``mlp:256,256``, the papers' width) with the target rate 0.05 instead of 0.005 (as the
InvertedPendulum table, ``bench/mujoco_offline.py``: the value needs far fewer steps), and 6·10^4
steps instead of the papers' 10^6 (the CPU budget; IQL, one seed: normalized 20.6 / 42.7 / 46.5
at 2 / 4 / 6·10^4 steps). IQL τ 0.7, β 3 (the IQL paper's locomotion values); CQL(H) α 5 (the CQL
paper's MuJoCo value) with :data:`CQL_NUM_SAMPLES` = 3 sampled actions per proposal (the paper's
10 cost 2.6x per step here: 11.5 against 29.6 steps/s), entropy weight 0.2; BC a Gaussian.
γ 0.99. D4RL's published HalfCheetah numbers are not comparable: other data (another SAC run,
10^6 transitions), another environment version (v2), 10^6 training steps.
"""

from __future__ import annotations

import os
import sys

sys.path.insert(0, os.path.dirname(os.path.abspath(__file__)))
sys.path.insert(0, os.path.dirname(os.path.dirname(os.path.abspath(__file__))))

import _offline_table

from function_approx.config import TASK_DEFAULTS

ENV = "mujoco:HalfCheetah-v5"

#: Settings every learner shares (``--steps`` adds the step count).
COMMON = {
    "batch_size": TASK_DEFAULTS["mujoco"]["batch_size"],
    "lr": TASK_DEFAULTS["mujoco"]["lr"],
    "lr_schedule": "cosine",
    "optimizer": "adam",
    "features": "mlp:256,256",
    "polyak": 0.05,
}
#: CQL's sampled actions per proposal.
CQL_NUM_SAMPLES = 3
#: Each learner's objective parameters.
OBJECTIVE = {
    "iql": {"tau": 0.7, "beta": 3.0, "weight_clip": 100.0},
    "eiql": {"p": 0.1, "tau": 0.7, "beta": 3.0, "policy": "greedy"},
    "cql": {"alpha": 5.0, "num_samples": CQL_NUM_SAMPLES, "ent": 0.2},
    "bc": {},
}
#: The dataset of each quality (Minari ids, as bench/make_halfcheetah.py names them).
DATASET_IDS = {
    "medium": "halfcheetah-medium-v0",
    "medium-replay": "halfcheetah-medium-replay-v0",
    "expert": "halfcheetah-expert-v0",
}
DEFAULT_OUT = os.path.join(
    os.path.dirname(os.path.abspath(__file__)), "halfcheetah_offline_results"
)


def _make_data(quality: str, scale: int, seed: int):
    """The dataset made by bench/make_halfcheetah.py, from Minari's root."""
    from exactrl.errors import InvalidInputError
    from function_approx import mujoco_tasks

    try:
        return mujoco_tasks.load_dataset(DATASET_IDS[quality])
    except InvalidInputError as error:
        raise SystemExit(
            f"{error}\nmake the HalfCheetah datasets first: python bench/make_halfcheetah.py "
            "(bench/halfcheetah_results.md)"
        ) from None


def _spec(quality: str, scale: int, seed: int) -> str:
    return f"{quality}: {DATASET_IDS[quality]} (bench/halfcheetah_results.md)"


def _normalized(mean: float) -> float:
    from function_approx import mujoco_tasks

    return float(mujoco_tasks.normalized_score(ENV, mean))


#: The HalfCheetah-v5 table (bench/_offline_table.py runs it).
HALFCHEETAH = _offline_table.Bench(
    title="HalfCheetah-v5 offline: IQL, CQL(H), BC",
    script="bench/halfcheetah_offline.py",
    env=ENV,
    common=COMMON,
    objective=OBJECTIVE,
    datasets=("medium",),
    qualities=tuple(DATASET_IDS),
    data_episodes=100,
    data_seed=0,
    steps=60_000,
    make_data=_make_data,
    spec=_spec,
    normalized=_normalized,
    packages=("torch", "gymnasium", "mujoco", "minari", "scipy"),
    algos=("iql", "cql", "bc"),
    data_settings={"ids": DATASET_IDS},
)


def main(argv: list[str] | None = None) -> int:
    return _offline_table.main(HALFCHEETAH, DEFAULT_OUT, argv)


if __name__ == "__main__":
    raise SystemExit(main())
