r"""Behaviour cloning: the maximum-likelihood policy of the dataset's actions.

.. math::

    \ell_\pi = -\sum_n w_n \log\pi(a_n\mid s_n).

On the expected loss of a tabular dataset this is :math:`-\sum_s \hat d(s)\sum_a
\hat\pi_b(a|s)\log\pi(a|s)`, minimized (Gibbs' inequality) by the count-based behaviour policy
:math:`\hat\pi_b` of :func:`exactrl.datasets.empirical_mdp` at every state the data leave: that is
its exact answer. The logits of actions a state never shows get only the gradient
:math:`\hat d(s)\,\pi(a|s) > 0` and fall without bound (:math:`\log\hat\pi_b = -\infty` there);
states never left keep their initial logits (a uniform policy with one-hot features, as
:math:`\hat\pi_b` is there).

:meth:`BC.q_values` is :math:`\log\pi(\cdot|s)`, the table the cross-check compares with
:math:`\log\hat\pi_b` on the supported pairs (per state up to a constant: the mass left on the
falling logits shifts a row). :func:`nll_loss` is also CQL-IM's behaviour-cloning step.
"""

from __future__ import annotations

import dataclasses
from typing import TYPE_CHECKING, ClassVar

import torch

from function_approx.config import TrainConfig
from function_approx.learners.base import Learner
from function_approx.networks import DeterministicHead, DiscreteHead, GaussianHead, Task

if TYPE_CHECKING:
    from function_approx.data import Batch

__all__ = ["BC", "BCConfig", "nll_loss"]


def nll_loss(
    head: DiscreteHead | GaussianHead | DeterministicHead, logits: torch.Tensor, batch: Batch
) -> torch.Tensor:
    r""":math:`-\sum_n w_n \log\pi(a_n\mid s_n)` for the policy ``head`` on its network's
    outputs ``logits``."""
    return -(batch.weight * head.log_prob(logits, batch.action)).sum()


@dataclasses.dataclass
class BCConfig(TrainConfig):
    """BC's settings: :class:`~function_approx.config.TrainConfig` only (the NLL has no
    parameters)."""

    learner: ClassVar[str] = "bc"


class BC(Learner):
    """BC's update (module docstring): one step on the NLL of the batch's actions."""

    name = "bc"
    config_class = BCConfig
    box_actions = True

    def __init__(self, config: BCConfig, task: Task) -> None:
        super().__init__(config, task)
        self.pi = self.place(self.head.policy(config.features, task))
        self.optimize("pi", self.pi.parameters())

    def update(self, batch: Batch, step: int) -> dict[str, torch.Tensor]:
        policy_loss = nll_loss(self.head, self.pi(batch.obs), batch)
        self.minimize("pi", policy_loss)
        return {"policy_loss": policy_loss.detach()}

    def q_values(self, obs: torch.Tensor, *action: torch.Tensor) -> torch.Tensor:
        """:math:`\\log\\pi(\\cdot\\mid s)`, (B, A); on a box of actions
        :math:`\\log\\pi(a\\mid s)`, (B,)."""
        if action:
            return self.head.log_prob(self.pi(obs), *action)
        return torch.log_softmax(self.pi(obs), dim=-1)

    def policy_logits(self, obs: torch.Tensor) -> torch.Tensor:
        return self.pi(obs)
