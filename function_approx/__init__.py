r"""Function approximation (torch): exactrl's objectives trained from samples with features or
networks, each checkable against its exact answer on tabular tasks.

A learner is one objective of ``DESIGN.md`` (:data:`LEARNERS`): its config dataclass (the shared
:class:`~function_approx.config.TrainConfig` fields and the objective's parameters, named as in
the exact solver) -> :func:`create` -> a :class:`~function_approx.trainer.Trainer` with ``fit``,
``evaluate``, ``save``/``load`` and ``q_table``:

>>> import function_approx as fa
>>> run = fa.create(fa.make_config("iql", steps=300, lr=0.3), "nchain:gamma=0.9")
>>> summary = run.fit()
>>> summary["steps"], run.q_table().shape, run.q_table().dtype
(300, (5, 2), dtype('float64'))

This package imports torch; :mod:`exactrl` never imports it (the command line loads it lazily for
``train`` and ``crosscheck``).
"""

from __future__ import annotations

import importlib
from typing import TYPE_CHECKING, Any

if TYPE_CHECKING:
    from function_approx.config import TrainConfig
    from function_approx.trainer import Trainer

__all__ = ["LEARNERS", "create", "learner_class", "make_config"]

#: name -> (module, class) of each learner; loaded on first use.
LEARNERS: dict[str, tuple[str, str]] = {
    "iql": ("function_approx.learners.iql", "IQL"),
    "qreps": ("function_approx.learners.qreps", "QREPS"),
    "reps": ("function_approx.learners.reps", "REPS"),
    "eiql": ("function_approx.learners.eiql", "EIQL"),
    "cql": ("function_approx.learners.cql", "CQL"),
    "cql-im": ("function_approx.learners.cql", "CQLIM"),
    "bc": ("function_approx.learners.bc", "BC"),
    "sac": ("function_approx.learners.cql", "SAC"),
}


def learner_class(name: str) -> type:
    """The learner class registered as ``name`` (one clear error line for an unknown one)."""
    from exactrl.errors import InvalidInputError

    key = name.strip().lower() if isinstance(name, str) else name
    if key not in LEARNERS:
        raise InvalidInputError(
            f"unknown learner {name!r}; valid: {', '.join(LEARNERS)} (see exactrl list)"
        )
    module, cls = LEARNERS[key]
    return getattr(importlib.import_module(module), cls)


def make_config(name: str, *, defaults: str | None = None, **values: Any) -> TrainConfig:
    """The config of learner ``name`` with ``values`` set, the others at their defaults: the
    dataclass's, or with ``defaults="mujoco"`` those of
    :data:`function_approx.config.TASK_DEFAULTS` where it has one.

    >>> make_config("iql", defaults="mujoco", steps=10).batch_size
    256
    """
    from exactrl.errors import InvalidInputError
    from function_approx.config import TASK_DEFAULTS, config_from_dict

    if defaults is not None and defaults not in TASK_DEFAULTS:
        raise InvalidInputError(
            f"defaults must be None or one of {', '.join(TASK_DEFAULTS)}; got {defaults!r}"
        )
    base = {} if defaults is None else TASK_DEFAULTS[defaults]
    return config_from_dict(learner_class(name).config_class, {**base, **values})


def create(cfg: TrainConfig, env: Any, **kwargs: Any) -> Trainer:
    """Build the trainer of ``cfg`` on ``env``: see :func:`function_approx.runs.create`."""
    from function_approx.runs import create as _create

    return _create(cfg, env, **kwargs)
