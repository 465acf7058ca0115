r"""IQL (Kostrikov et al. 2022): expectile value regression, one-step Q regression, AWR policy.

The objective (``DESIGN.md``, "Expectiles"; sample form in :mod:`exactrl.sampled_offline`): with
batch weights :math:`w_n`, bootstrap discounts :math:`d_n` and the target copy :math:`\bar Q`,

.. math::

    \ell_V = \sum_n w_n L_2^\tau\big(\bar Q(s_n, a_n) - V(s_n)\big), \qquad
    \ell_Q = \sum_n w_n \tfrac12\big(r_n + d_n V(s'_n) - Q(s_n, a_n)\big)^2,

    \ell_\pi = -\sum_n w_n \min\big(e^{\beta(\bar Q(s_n, a_n) - V(s_n))}, c\big)
               \log\pi(a_n\mid s_n).

On the expected loss of a tabular dataset the stationary point is the exact IQL fixed point of the
dataset's empirical MDP, :func:`exactrl.iql.iql` ``(emp.mdp, emp.pi_b, tau, beta)``, on the pairs
the data show; the policy's is :func:`exactrl.iql.awr_policy` (with the clip ``c``).
"""

from __future__ import annotations

import dataclasses
from typing import TYPE_CHECKING, ClassVar

import torch

from exactrl.errors import InvalidInputError
from function_approx.config import TrainConfig
from function_approx.learners.base import Learner, expectile_loss
from function_approx.networks import Task, build_state_net

if TYPE_CHECKING:
    from function_approx.data import Batch

__all__ = ["IQL", "IQLConfig"]


@dataclasses.dataclass
class IQLConfig(TrainConfig):
    """IQL's settings: :class:`~function_approx.config.TrainConfig` and the objective's.

    Attributes
    ----------
    tau : float
        The expectile level τ ∈ (0, 1) of the value regression (0.5: SARSA's V^{π_b}).
    beta : float
        The AWR inverse temperature β ≥ 0 of the policy extraction.
    weight_clip : float or None
        The AWR weight's clip c (IQL's 100); None: no clip.
    """

    learner: ClassVar[str] = "iql"

    tau: float = 0.7
    beta: float = 3.0
    weight_clip: float | None = 100.0

    def __post_init__(self) -> None:
        super().__post_init__()
        if not 0.0 < self.tau < 1.0:
            raise InvalidInputError(f"tau must be in (0, 1); got {self.tau!r}")
        if self.beta < 0:
            raise InvalidInputError(f"beta must be >= 0; got {self.beta!r}")
        if self.weight_clip is not None and not self.weight_clip > 0:
            raise InvalidInputError(
                f"weight_clip must be positive or None; got {self.weight_clip!r}"
            )


class IQL(Learner):
    """IQL's update (module docstring): V, then Q, then the AWR policy, each one step."""

    name = "iql"
    config_class = IQLConfig
    box_actions = True
    #: Train the AWR policy network (EIQL extracts its policy from Q instead).
    awr: ClassVar[bool] = True

    def __init__(self, config: IQLConfig, task: Task) -> None:
        super().__init__(config, task)
        self.q = self.place(self.head.critic(config.features, task))
        self.v = self.place(build_state_net(config.features, task))
        self.q_target = self.target(self.q)
        self.optimize("v", self.v.parameters())
        self.optimize("q", self.q.parameters())
        if self.trains_policy:
            self.pi = self.place(self.head.policy(config.features, task))
            self.optimize("pi", self.pi.parameters())

    @property
    def trains_policy(self) -> bool:
        """Whether the AWR network is trained: IQL's; EIQL's only on a box of actions, where its
        out-of-sample actions come from it."""
        return self.awr or self.task.continuous

    def value_loss(self, batch: Batch, taken: torch.Tensor, v: torch.Tensor) -> torch.Tensor:
        """:math:`\\ell_V`, with ``taken`` :math:`= \\bar Q(s_n, a_n)` (EIQL overrides it with
        its mixed loss)."""
        return (batch.weight * expectile_loss(taken - v, self.config.tau)).sum()

    def update(self, batch: Batch, step: int) -> dict[str, torch.Tensor]:
        w = batch.weight
        with torch.no_grad():
            taken = self.head.q_at(self.q_target, batch.obs, batch.action)
        v = self.v(batch.obs)
        value_loss = self.value_loss(batch, taken, v)
        self.minimize("v", value_loss)

        with torch.no_grad():
            y = batch.reward + batch.discount * self.v(batch.next_obs)
            advantage = taken - self.v(batch.obs)
        q = self.head.q_at(self.q, batch.obs, batch.action)
        q_loss = (w * 0.5 * (y - q).square()).sum()
        self.minimize("q", q_loss)
        losses = {"value_loss": value_loss.detach(), "q_loss": q_loss.detach()}
        if self.trains_policy:
            with torch.no_grad():
                weight = torch.exp(self.config.beta * advantage)
                if self.config.weight_clip is not None:
                    weight = weight.clamp(max=self.config.weight_clip)
            log_prob = self.head.log_prob(self.pi(batch.obs), batch.action)
            policy_loss = -(w * weight * log_prob).sum()
            self.minimize("pi", policy_loss)
            losses["policy_loss"] = policy_loss.detach()
        return losses

    def q_values(self, obs: torch.Tensor, *action: torch.Tensor) -> torch.Tensor:
        """:math:`Q(s,\\cdot)` (B, A), or :math:`Q(s, a)` (B,) on a box of actions."""
        return self.q(obs, *action)

    def policy_logits(self, obs: torch.Tensor) -> torch.Tensor:
        return self.pi(obs)
