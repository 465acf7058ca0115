r"""CQL(H) (Kumar et al. 2020, Eq. (4)) and CQL-IM (``cql-value-optimization.txt`` §4.4).

CQL(H) regresses Q on the Q-learning target of the target copy :math:`\bar Q` and pushes Q down
on all actions (the log-sum-exp) and up on the data's (``DESIGN.md``, "CQL"; sample form in
:mod:`exactrl.sampled_offline`):

.. math::

    \ell_Q = \sum_n w_n\Big[\alpha\Big(\log\sum_a e^{Q(s_n, a)} - Q(s_n, a_n)\Big)
             + \tfrac12\big(Q(s_n, a_n) - y_n\big)^2\Big],\qquad
    y_n = \tilde r_n + d_n\max_{a'}\bar Q(s'_n, a'),

with :math:`\tilde r_n = r_n` for CQL(H). On the expected loss of a tabular dataset the loss at a
state is :math:`\hat d(s)` times the per-state problem of :mod:`exactrl.cql`, so the stationary
point on the supported pairs is ``cql(emp.mdp, emp.pi_b, alpha=alpha)`` on the dataset's empirical
MDP. An action a visited state never shows gets only the gradient
:math:`\alpha\hat d(s)\operatorname{softmax}(Q(s,\cdot))_a > 0` and falls without bound (the exact
answer is :math:`-\infty`); so the target's max over all actions is, once those entries are below
the others, the exact solver's max over the support. States never left keep their initial
entries (0 with one-hot features: their value in the empirical MDP).

CQL-IM adds the behaviour-cloning bonus to the reward, :math:`\tilde r_n = r_n +
\mathrm{temp}\,\log\pi_{bc}(a_n\mid s_n)`, with :math:`\pi_{bc}` a BC network
(:func:`function_approx.learners.bc.nll_loss`) trained in the same update, one step before the Q
step, and read without gradient. :math:`\pi_{bc}` converges to :math:`\hat\pi_b` on the states the
data leave, so the stationary point is ``cql_im(emp.mdp, pi_b, alpha=alpha, temp=temp)`` — with
one caveat: a state the data never leave (the terminal state among them) has no data, so no bonus
(its Q stays 0: a terminal transition does not bootstrap, a truncated one bootstraps the untrained
0), whereas ``cql_im`` on ``emp.pi_b`` (uniform there) adds :math:`\mathrm{temp}\log(1/A)` at every
step spent there, :math:`\mathrm{temp}\log(1/A)/(1-\gamma)` in all. The exact counterpart of the
learner is ``cql_im`` with a deterministic :math:`\pi_b` row at the states never left (no bonus;
the same 0 value), which is what the cross-check tests pass.
"""

from __future__ import annotations

import dataclasses
from typing import TYPE_CHECKING, ClassVar

import torch

from exactrl.errors import InvalidInputError
from function_approx.config import TrainConfig, _real
from function_approx.learners.base import Learner
from function_approx.learners.bc import nll_loss
from function_approx.networks import Task, build_action_net

if TYPE_CHECKING:
    from function_approx.data import Batch

__all__ = ["CQL", "CQLIM", "CQLConfig", "CQLIMConfig"]


def _nonnegative(name: str, value) -> None:
    if not _real(value) or value < 0:
        raise InvalidInputError(f"{name} must be a finite number >= 0; got {value!r}")


@dataclasses.dataclass
class CQLConfig(TrainConfig):
    """CQL(H)'s settings: :class:`~function_approx.config.TrainConfig` and the penalty.

    Attributes
    ----------
    alpha : float
        The penalty weight α ≥ 0 of the log-sum-exp term (0: Q-learning on the data).
    """

    learner: ClassVar[str] = "cql"

    alpha: float = 1.0

    def __post_init__(self) -> None:
        super().__post_init__()
        _nonnegative("alpha", self.alpha)


class CQL(Learner):
    """CQL(H)'s update (module docstring): one step on :math:`\\ell_Q`."""

    name = "cql"
    config_class = CQLConfig

    def __init__(self, config: CQLConfig, task: Task) -> None:
        super().__init__(config, task)
        self.q = self.place(build_action_net(config.features, task))
        self.q_target = self.target(self.q)
        self.optimize("q", self.q.parameters())

    @property
    def critic(self):
        """The network the critic diagnostics read (:mod:`function_approx.diagnostics`)."""
        return self.q

    def fit_behavior(self, batch) -> dict[str, torch.Tensor]:
        """Steps taken before the Q step, with their losses. CQL(H): none."""
        return {}

    def target_reward(self, batch) -> torch.Tensor:
        """The reward of the target, :math:`\\tilde r` (no gradient). CQL(H): the data's."""
        return batch.reward

    def critic_loss(self, batch: Batch) -> torch.Tensor:
        """:math:`\\ell_Q` of ``batch`` (module docstring), the target held fixed."""
        with torch.no_grad():
            y = self.target_reward(batch)
            y = y + batch.discount * self.q_target(batch.next_obs).max(dim=-1).values
        q = self.q(batch.obs)
        taken = q.gather(1, batch.action[:, None]).squeeze(1)
        penalty = torch.logsumexp(q, dim=-1) - taken
        return (batch.weight * (self.config.alpha * penalty + 0.5 * (taken - y).square())).sum()

    def update(self, batch: Batch, step: int) -> dict[str, torch.Tensor]:
        logged = self.fit_behavior(batch)
        q_loss = self.critic_loss(batch)
        self.minimize("q", q_loss)
        return {**logged, "q_loss": q_loss.detach()}

    def q_values(self, obs: torch.Tensor) -> torch.Tensor:
        return self.q(obs)


@dataclasses.dataclass
class CQLIMConfig(CQLConfig):
    """CQL-IM's settings: CQL(H)'s and the bonus temperature.

    Attributes
    ----------
    temp : float
        The temperature ≥ 0 of the bonus temp · log π_bc(a|s) (0.01 in the paper's Algorithms
        1-2; 0: CQL(H)).
    """

    learner: ClassVar[str] = "cql-im"

    temp: float = 0.01

    def __post_init__(self) -> None:
        super().__post_init__()
        _nonnegative("temp", self.temp)


class CQLIM(CQL):
    """CQL-IM: CQL(H)'s update on the reward with the BC bonus (module docstring)."""

    name = "cql-im"
    config_class = CQLIMConfig

    def __init__(self, config: CQLIMConfig, task: Task) -> None:
        super().__init__(config, task)
        self.bc = self.place(build_action_net(config.features, task))
        self.optimize("bc", self.bc.parameters())

    def fit_behavior(self, batch) -> dict[str, torch.Tensor]:
        """One BC step on ``batch`` (before the Q step reads :math:`\\pi_{bc}`)."""
        bc_loss = nll_loss(self.head, self.bc(batch.obs), batch)
        self.minimize("bc", bc_loss)
        return {"bc_loss": bc_loss.detach()}

    def target_reward(self, batch) -> torch.Tensor:
        with torch.no_grad():
            log_pi = self.head.log_prob(self.bc(batch.obs), batch.action)
        return batch.reward + self.config.temp * log_pi
