"""The fields every learner's config shares, and their validation.

A learner's config is a dataclass that extends :class:`TrainConfig` with the parameters of its
objective, named as in exactrl's exact solver of that objective (``tau``, ``beta``, ``alpha``,
``eta``, ...), so that :mod:`function_approx.exact` can hand them to it unchanged.
"""

from __future__ import annotations

import dataclasses
import math
import numbers
from typing import Any, ClassVar

from exactrl.errors import InvalidInputError
from function_approx.features import parse_features

__all__ = [
    "ACTORS",
    "LR_SCHEDULES",
    "OPTIMIZERS",
    "TASK_DEFAULTS",
    "TrainConfig",
    "config_from_dict",
    "objective_params",
]

LR_SCHEDULES = ("cosine", "constant")
OPTIMIZERS = ("adam", "sgd")
DTYPES = ("float32", "float64")
#: The policy heads on a box of actions (``actor``; :func:`function_approx.networks.make_head`).
ACTORS = ("gaussian", "tanh-gaussian", "deterministic")


@dataclasses.dataclass
class TrainConfig:
    """Training settings shared by every learner.

    Attributes
    ----------
    steps : int
        Gradient steps (one update of every network per step).
    batch_size : int or None
        Transitions per minibatch, drawn uniformly with replacement; ``None``: the expected loss
        over the whole dataset, aggregated by (s, a, s', r), every step.
    lr : float
        The optimizer's learning rate at step 0.
    lr_schedule : str
        ``"cosine"`` (decayed to 0 at ``steps``: what makes minibatch SGD converge) or
        ``"constant"``.
    optimizer : str
        ``"adam"`` or ``"sgd"``.
    features : str or None
        The ``--features`` spec (:mod:`function_approx.features`); None: the task's default,
        ``onehot`` on tabular tasks, on CartPole ``random-relu:200x2`` for REPS/Q-REPS (the Q-REPS
        paper's) and ``mlp:64,64`` for the offline learners (the results table's), on MuJoCo
        ``mlp:256,256`` (the IQL and CQL papers').
    polyak : float
        Target-network rate: ``target <- target + polyak (net - target)`` after each step; 1
        copies the network.
    seed : int
        Seeds the networks' initialization, the batches and every other draw.
    device : str
        ``"cpu"`` or ``"cuda"``.
    dtype : str
        ``"float32"`` or ``"float64"`` at the torch boundary.
    log_every : int
        Steps between rows of ``metrics.csv``.
    eval_every : int
        Steps between evaluations (also logged).
    eval_episodes : int
        Episodes per evaluation on gymnasium tasks.
    checkpoint_every : int
        Steps between checkpoints (and one at the end).
    iteration_steps : int
        Online tasks (REPS/Q-REPS on CartPole): steps per iteration, on that iteration's data.
    iteration_episodes : int
        Online tasks: episodes the current policy runs at the start of each iteration.
    obs_scale : tuple of float or None
        Vector tasks: each observation coordinate is divided by this before the features (the
        input layer of ``random-relu`` and ``mlp``); None: raw observations. On CartPole the
        frozen random features of PyTorch's default initialization barely vary over the raw
        states (:data:`function_approx.gym_tasks.OBS_SCALE`).
    actor : str
        The policy head on a box of actions (MuJoCo): ``"gaussian"`` (a diagonal Gaussian, the
        actions clipped to the box), ``"tanh-gaussian"`` (squashed into the box: SAC's and CQL's)
        or ``"deterministic"`` (:mod:`function_approx.networks`); unused on finite action sets.
    diagnostics : bool
        Log the critic's Hessian condition number κ (and λ_max, λ_min) and the effective rank of
        its last layer at every evaluation (:mod:`function_approx.diagnostics`; learners with a
        ``critic_loss``: CQL, CQL-IM).
    """

    #: The registry name of the learner this config is for (function_approx.LEARNERS).
    learner: ClassVar[str] = ""

    steps: int = 5000
    batch_size: int | None = None
    lr: float = 0.01
    lr_schedule: str = "cosine"
    optimizer: str = "adam"
    features: str | None = None
    polyak: float = 1.0
    seed: int = 0
    device: str = "cpu"
    dtype: str = "float32"
    log_every: int = 100
    eval_every: int = 1000
    eval_episodes: int = 10
    checkpoint_every: int = 1000
    iteration_steps: int = 300
    iteration_episodes: int = 1
    obs_scale: tuple[float, ...] | None = None
    actor: str = "gaussian"
    diagnostics: bool = False

    def __post_init__(self) -> None:
        for name in (
            "steps",
            "log_every",
            "eval_every",
            "eval_episodes",
            "checkpoint_every",
            "iteration_steps",
            "iteration_episodes",
        ):
            _positive_int(name, getattr(self, name))
        if self.batch_size is not None:
            _positive_int("batch_size", self.batch_size)
        _positive_real("lr", self.lr)
        _choice("lr_schedule", self.lr_schedule, LR_SCHEDULES)
        _choice("optimizer", self.optimizer, OPTIMIZERS)
        _choice("dtype", self.dtype, DTYPES)
        _choice("actor", self.actor, ACTORS)
        if not _real(self.polyak) or not 0.0 < self.polyak <= 1.0:
            raise InvalidInputError(f"polyak must be in (0, 1]; got {self.polyak!r}")
        if not isinstance(self.seed, numbers.Integral) or isinstance(self.seed, bool):
            raise InvalidInputError(f"seed must be an integer; got {self.seed!r}")
        if self.device not in ("cpu", "cuda") and not str(self.device).startswith("cuda:"):
            raise InvalidInputError(f"device must be cpu or cuda; got {self.device!r}")
        if self.features is not None:
            parse_features(self.features)
        if self.obs_scale is not None:
            scale = self.obs_scale
            if isinstance(scale, str | bytes) or not hasattr(scale, "__len__"):
                raise InvalidInputError(
                    f"obs_scale must be a sequence of positive numbers (one per observation "
                    f"coordinate) or None; got {scale!r}"
                )
            if not scale or not all(_real(x) and x > 0 for x in scale):
                raise InvalidInputError(
                    f"obs_scale must hold positive finite numbers; got {list(scale)!r}"
                )
            self.obs_scale = tuple(float(x) for x in scale)


def _real(value: Any) -> bool:
    return isinstance(value, numbers.Real) and not isinstance(value, bool) and math.isfinite(value)


def _positive_int(name: str, value: Any) -> None:
    if not isinstance(value, numbers.Integral) or isinstance(value, bool) or value < 1:
        raise InvalidInputError(f"{name} must be a positive integer; got {value!r}")


def _positive_real(name: str, value: Any) -> None:
    if not _real(value) or value <= 0:
        raise InvalidInputError(f"{name} must be a positive finite number; got {value!r}")


def _choice(name: str, value: Any, choices: tuple[str, ...]) -> None:
    if value not in choices:
        raise InvalidInputError(f"{name} must be one of {', '.join(choices)}; got {value!r}")


#: Settings of a kind of task that differ from the dataclasses' defaults (which suit the tabular
#: cross-checks): ``make_config(name, defaults="mujoco", ...)``, and what ``exactrl train`` uses
#: on ``mujoco:ID`` for the options not given. MuJoCo's are the IQL and CQL papers' (minibatch
#: 256, Adam at 3e-4, target rate 0.005; ``features`` defaults to ``mlp:256,256`` in
#: :func:`function_approx.runs.create`).
TASK_DEFAULTS: dict[str, dict[str, Any]] = {
    "mujoco": {
        "batch_size": 256,
        "lr": 3e-4,
        "polyak": 0.005,
        "log_every": 1000,
        "eval_every": 5000,
        "checkpoint_every": 5000,
    },
}

_SHARED = frozenset(f.name for f in dataclasses.fields(TrainConfig))


def objective_params(config: TrainConfig) -> dict[str, Any]:
    """The fields a learner's config adds to :class:`TrainConfig`: its objective's parameters."""
    return {
        f.name: getattr(config, f.name) for f in dataclasses.fields(config) if f.name not in _SHARED
    }


def config_from_dict(cls: type[TrainConfig], values: dict[str, Any]) -> TrainConfig:
    """``cls(**values)``, with one clear line for a key ``cls`` does not have."""
    names = {f.name for f in dataclasses.fields(cls)}
    unknown = sorted(set(values) - names)
    if unknown:
        raise InvalidInputError(
            f"{cls.__name__} has no field {unknown[0]!r}; valid: {', '.join(sorted(names))}"
        )
    return cls(**values)
