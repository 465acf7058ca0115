r"""From a config and an environment to a ready trainer: :func:`create`.

On a tabular environment (any exactrl ``ENV``: ``nchain``, ``gridmaze:map=umaze``, ``gym:ID`` with
``P``, an ``.npz``) the data are

- for the offline learners (IQL, EIQL, CQL, CQL-IM, BC: ``data = "dataset"``), an
  :class:`exactrl.datasets.Dataset`: given, or a ``--dataset`` spec, by default 100 episodes of the
  environment's default behaviour policy (always left on Lineworld, else uniform), exactly as
  ``exactrl solve iql ENV`` uses without ``--behavior``;
- for REPS and Q-REPS (``data = "transitions"``), ``N`` i.i.d. transitions from the occupancy
  measure of the uniform policy (:func:`exactrl.sampling.sample_transitions`), exactly as
  ``exactrl sample qreps ENV --transitions N`` draws them.

The trainer's default evaluation is the extracted policy's exact value in the true MDP,
:math:`J(\pi) = \langle\nu_0, V^\pi\rangle` (``policy_value``).
"""

from __future__ import annotations

from typing import Any

import numpy as np
import torch

from exactrl.errors import InvalidInputError
from exactrl.mdp import TabularMDP
from function_approx.config import TrainConfig
from function_approx.data import TransitionTable, make_source
from function_approx.features import Features, parse_features
from function_approx.networks import Task
from function_approx.trainer import Trainer

__all__ = ["DEFAULT_TRANSITIONS", "TabularRun", "create", "tabular_data"]

#: REPS/Q-REPS transitions drawn when none are given (as ``exactrl sample``).
DEFAULT_TRANSITIONS = 10_000


class TabularRun(Trainer):
    """A :class:`~function_approx.trainer.Trainer` on a tabular MDP, with its tables.

    Attributes
    ----------
    mdp : TabularMDP
        The true MDP.
    data : Dataset or Transitions
        What the learner trains on.
    table : TransitionTable
        The same, as arrays.
    """

    def __init__(self, learner, source, *, mdp: TabularMDP, data, table, **kwargs: Any) -> None:
        super().__init__(learner, source, **kwargs)
        self.mdp = mdp
        self.data = data
        self.table = table

    def q_table(self) -> np.ndarray:
        """The learner's (S, A) float64 table (:meth:`Learner.q_table`)."""
        return self.learner.q_table(self.mdp)

    def policy_table(self) -> np.ndarray:
        """The learner's extracted (S, A) policy."""
        return self.learner.policy_table(self.mdp)


def _mdp(env) -> tuple[TabularMDP, str]:
    if isinstance(env, TabularMDP):
        return env, "<TabularMDP>"
    if not isinstance(env, str):
        raise InvalidInputError(
            f"env must be an ENV string or a TabularMDP; got {type(env).__name__}"
        )
    from exactrl import envs

    return envs.make(env), env


def _features(cfg: TrainConfig, env, mdp: TabularMDP, features: Features | None) -> Features | None:
    spec = parse_features(cfg.features)
    if spec.kind == "coarse":
        from exactrl.envs import geometry
        from exactrl.features import gridmaze_coarse

        maze = geometry(env) if isinstance(env, str) else None
        if maze is None:
            raise InvalidInputError(
                f"--features {spec}: the coarse map needs a gridmaze ENV (e.g. "
                f"gridmaze:map=umaze); got {env if isinstance(env, str) else 'a TabularMDP'}"
            )
        phi, psi = gridmaze_coarse(maze, spec.block)
        return Features.from_matrices(mdp.num_states, mdp.num_actions, phi, psi)
    if spec.kind == "linear" and features is None:
        raise InvalidInputError(
            "--features linear needs your features: create(..., features=Features.from_matrices(S, "
            "A, phi=..., psi=...)); from the command line use onehot, coarse:B, random-relu or mlp"
        )
    return features


def tabular_data(kind: str, mdp: TabularMDP, env, data, seed: int):
    """``(data, TransitionTable)`` for a learner that trains on ``kind`` data (module docstring)."""
    if kind == "transitions":
        from exactrl import dp, sampling

        if data is None or isinstance(data, int):
            n = DEFAULT_TRANSITIONS if data is None else data
            p0 = dp.occupancy_measure(mdp, mdp.uniform_policy())
            data = sampling.sample_transitions(mdp, p0, n, np.random.default_rng(seed))
        if not isinstance(data, sampling.Transitions):
            raise InvalidInputError(
                f"REPS/Q-REPS train on Transitions (or their number N); got {type(data).__name__}"
            )
        sampling.check_transitions(data, mdp)
        return data, TransitionTable.from_transitions(data, mdp.gamma, mdp.nu0)
    from exactrl import datasets

    if data is None:
        from exactrl.cli import default_behavior

        data = default_behavior(env if isinstance(env, str) else "")
    if isinstance(data, str):
        data = datasets.dataset_from_spec(mdp, data)
    if not isinstance(data, datasets.Dataset):
        raise InvalidInputError(
            f"offline learners train on a Dataset or a --dataset spec; got {type(data).__name__}"
        )
    if (data.num_states, data.num_actions) != (mdp.num_states, mdp.num_actions):
        raise InvalidInputError(
            f"the dataset has S, A = {data.num_states}, {data.num_actions}; the MDP "
            f"{mdp.num_states}, {mdp.num_actions}"
        )
    return data, TransitionTable.from_dataset(data, mdp.gamma, mdp.nu0)


def _policy_value(run: TabularRun):
    from exactrl import dp

    def evaluate(learner) -> dict[str, float]:
        return {"policy_value": dp.policy_value(run.mdp, learner.policy_table(run.mdp))}

    return evaluate


def create(
    cfg: TrainConfig,
    env,
    *,
    data=None,
    features: Features | None = None,
    out=None,
    evaluate=None,
    meta: dict[str, Any] | None = None,
) -> TabularRun:
    """The trainer of the learner ``cfg`` configures, on ``env`` (module docstring).

    Parameters
    ----------
    cfg : TrainConfig
        A learner's config (``function_approx.make_config("iql", ...)``).
    env : str or TabularMDP
        An exactrl ``ENV`` string or an MDP.
    data : Dataset, str, Transitions or int, optional
        Offline learners: a Dataset or a ``--dataset`` spec. REPS/Q-REPS: Transitions or their
        number N.
    features : Features, optional
        The user's ``phi``/``psi`` for ``features="linear"``.
    out : path, optional
        The run folder (:mod:`function_approx.trainer`).
    evaluate : callable, optional
        ``evaluate(learner) -> {name: float}``; default: the policy's exact value.
    meta : dict, optional
        Recorded in ``config.json`` and ``summary.json``.
    """
    import function_approx

    if not isinstance(cfg, TrainConfig):
        raise InvalidInputError(f"create needs a learner config; got {type(cfg).__name__}")
    cls = function_approx.learner_class(cfg.learner)
    mdp, env_name = _mdp(env)
    data, table = tabular_data(cls.data, mdp, env, data, cfg.seed)
    task = Task(
        num_actions=mdp.num_actions,
        gamma=mdp.gamma,
        num_states=mdp.num_states,
        features=_features(cfg, env, mdp, features),
    )
    dtype = torch.float64 if cfg.dtype == "float64" else torch.float32
    if cfg.device.startswith("cuda") and not torch.cuda.is_available():
        raise InvalidInputError("--device cuda: torch sees no CUDA device here; use --device cpu")
    torch.manual_seed(cfg.seed)
    learner = cls(cfg, task)
    source = make_source(table, cfg.batch_size, cfg.seed, dtype, torch.device(cfg.device))
    record = {"algorithm": cfg.learner, "env": env_name, **(meta or {})}
    run = TabularRun(learner, source, mdp=mdp, data=data, table=table, out=out, meta=record)
    run.evaluate_fn = evaluate or _policy_value(run)
    return run
