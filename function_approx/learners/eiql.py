r"""EIQL (``eiql-expectile-q-learning.txt``, Eq. (1)): IQL with a Bernoulli-mixed value loss.

The value loss adds, with probability :math:`p`, an out-of-sample residual at the action of a
policy :math:`\pi` greedy in (or softmax :math:`\operatorname{softmax}(\beta\bar Q)` of) the target
copy :math:`\bar Q` over **all** actions, at its own level :math:`\tau'`. In expectation over the
coins (``DESIGN.md``, "Expectiles"; sample form in :mod:`exactrl.sampled_offline`)

.. math::

    \ell_V = \sum_n w_n\Big[(1-p)\,L_2^\tau\big(\bar Q(s_n, a_n) - V(s_n)\big)
             + p\sum_{a'}\pi(a'\mid s_n)\,L_2^{\tau'}\big(\bar Q(s_n, a') - V(s_n)\big)\Big],

with :math:`\sum_{a'}\pi L_2^{\tau'}(\bar Q(s,a') - V) = L_2^{\tau'}(\max_{a'}\bar Q(s,a') - V)` for
the greedy :math:`\pi`. The Q loss (and the AWR network IQL trains beside it) are IQL's.

Which form a step uses. In the expected-loss mode (``batch_size=None``) always the expected form
above. In the minibatch mode, with ``bernoulli=True`` (default), each batch entry draws
:math:`B_n \sim \mathrm{Bernoulli}(p)` — Eq. (1) as written — and uses the out-of-sample term
where :math:`B_n = 1`, the in-sample one otherwise; the coins come from a torch generator the
learner owns (seeded from ``seed``, independent of the batch draws) and its checkpoints keep.
``bernoulli=False`` uses the expected form in minibatches too: the same mean, and never a larger
variance (:func:`exactrl.eiql.value_loss_variances`, the paper's §4.3 read correctly).

What it converges to. At a state the expected value loss is the mixed loss whose minimizer is the
mixed expectile of :func:`exactrl.eiql.eiql` ``(form="minimizer")`` — not the paper's linear mix.
The out-of-sample term reads :math:`\bar Q` at pairs the data never show; those entries get no
gradient from any loss, so they keep their initial value, which is exactrl's ``unseen="initial"``
rule. With one-hot features (a zero-initialized table) the stationary point of the expected loss
is ``eiql(emp.mdp, emp.pi_b, p=p, tau=tau, tau_out=tau_out, form="minimizer", policy=policy,
beta=beta, unseen="initial", q_init=0.0)`` on the dataset's empirical MDP, on the pairs of the
support.

The extracted policy (:meth:`EIQL.policy_logits`) is :math:`\pi` itself, greedy in Q (or
:math:`\operatorname{softmax}(\beta Q)`), over all actions — the ``policy`` of the exact solution.

On a box of actions (MuJoCo) neither the max nor the softmax over actions is computable, so the
out-of-sample action comes from the current policy: EIQL trains IQL's AWR network
:math:`\pi_\phi` there (with its ``beta``), and the out-of-sample residual is
:math:`L_2^{\tau'}(\bar Q(s_n, a'_n) - V(s_n))` with :math:`a'_n` the mode of
:math:`\pi_\phi(\cdot\mid s_n)` for ``policy="greedy"`` (the actor's estimate of the argmax) or a
draw from it for ``policy="softmax"`` (drawn with the coins' generator). The extracted policy is
then :math:`\pi_\phi`.
"""

from __future__ import annotations

import dataclasses
from typing import TYPE_CHECKING, Any, ClassVar

import numpy as np
import torch

from exactrl.errors import InvalidInputError
from function_approx.config import _real
from function_approx.learners.base import expectile_loss
from function_approx.learners.iql import IQL, IQLConfig
from function_approx.networks import Task

if TYPE_CHECKING:
    from function_approx.data import Batch

__all__ = ["EIQL", "EIQLConfig"]

#: ``policy``: the out-of-sample (and extracted) policy, as :data:`exactrl.eiql.POLICIES`.
POLICIES = ("greedy", "softmax")


@dataclasses.dataclass
class EIQLConfig(IQLConfig):
    """EIQL's settings: IQL's and the out-of-sample term's.

    Attributes
    ----------
    p : float
        The probability p ∈ [0, 1] of the out-of-sample term (0: IQL).
    tau : float
        The in-sample expectile level τ ∈ (0, 1).
    tau_out : float or None
        The out-of-sample level τ' ∈ (0, 1); None: τ (as the paper's §4.3).
    policy : str
        The out-of-sample and extracted policy π: ``"greedy"`` in Q or ``"softmax"`` (β Q), over
        all actions.
    beta : float
        The inverse temperature β ≥ 0 of the softmax π (and of the AWR network IQL trains).
    bernoulli : bool
        Minibatch mode: draw B_n ~ Bernoulli(p) per entry (Eq. (1)); False: the expected form.
    """

    learner: ClassVar[str] = "eiql"

    p: float = 0.1
    tau: float = 0.9
    tau_out: float | None = None
    policy: str = "greedy"
    beta: float = 1.0
    bernoulli: bool = True

    def __post_init__(self) -> None:
        super().__post_init__()
        if not _real(self.p) or not 0.0 <= self.p <= 1.0:
            raise InvalidInputError(
                f"p (the probability of the out-of-sample term) must be in [0, 1]; got {self.p!r}"
            )
        if self.tau_out is not None and not (_real(self.tau_out) and 0.0 < self.tau_out < 1.0):
            raise InvalidInputError(f"tau_out must be in (0, 1) or None; got {self.tau_out!r}")
        if self.policy not in POLICIES:
            raise InvalidInputError(
                f"policy must be one of {', '.join(POLICIES)}; got {self.policy!r}"
            )
        if not isinstance(self.bernoulli, bool):
            raise InvalidInputError(f"bernoulli must be True or False; got {self.bernoulli!r}")


class EIQL(IQL):
    """IQL with EIQL's mixed value loss (module docstring); the rest of the update is IQL's."""

    name = "eiql"
    config_class = EIQLConfig
    box_actions = True
    awr = False  # its policy is greedy (or softmax) in Q: no AWR network (but on a box)

    def __init__(self, config: EIQLConfig, task: Task) -> None:
        super().__init__(config, task)
        # The coins' stream: seeded from `seed` but independent of the batch draws (which use a
        # generator seeded with `seed` itself).
        seed = int(np.random.SeedSequence([config.seed, 1]).generate_state(1, np.uint64)[0])
        self._coins = torch.Generator(device=self.device).manual_seed(seed)

    def out_policy(self, q: torch.Tensor) -> torch.Tensor:
        """``(B, A)``: π over all actions, greedy in ``q`` (ties to the lowest action, as
        :func:`exactrl.dp.greedy_policy`) or ``softmax(beta q)``."""
        if self.config.policy == "softmax":
            return torch.softmax(self.config.beta * q, dim=-1)
        best = q.argmax(dim=-1, keepdim=True)  # the first maximum
        return torch.zeros_like(q).scatter_(-1, best, 1.0)

    def value_loss(self, batch: Batch, taken: torch.Tensor, v: torch.Tensor) -> torch.Tensor:
        """:math:`\\ell_V` of the module docstring (expected, or Bernoulli-drawn per entry)."""
        config = self.config
        tau_out = config.tau if config.tau_out is None else config.tau_out
        inside = expectile_loss(taken - v, config.tau)
        if self.head.continuous:
            outside = expectile_loss(self._policy_q(batch.obs) - v, tau_out)
        elif config.policy == "greedy":
            with torch.no_grad():
                q_target = self.q_target(batch.obs)
            outside = expectile_loss(q_target.max(dim=-1).values - v, tau_out)
        else:
            with torch.no_grad():
                q_target = self.q_target(batch.obs)
            pi = self.out_policy(q_target)
            outside = (pi * expectile_loss(q_target - v[:, None], tau_out)).sum(dim=-1)
        if config.batch_size is not None and config.bernoulli:
            coins = torch.rand(len(batch), generator=self._coins, device=self.device) < config.p
            mixed = torch.where(coins.to(v.device), outside, inside)
        else:
            mixed = (1.0 - config.p) * inside + config.p * outside
        return (batch.weight * mixed).sum()

    @torch.no_grad()
    def _policy_q(self, obs: torch.Tensor) -> torch.Tensor:
        """On a box: :math:`\\bar Q(s, a')` at the AWR actor's mode (``greedy``) or a draw."""
        out = self.pi(obs)
        if self.config.policy == "greedy":
            action = self.head.mode(out)
        else:
            action = self.head.sample(out, self._coins)
        return self.q_target(obs, action)

    def policy_logits(self, obs: torch.Tensor) -> torch.Tensor:
        if self.head.continuous:
            return self.pi(obs)
        q = self.q_values(obs)
        if self.config.policy == "softmax":
            return self.config.beta * q
        return torch.log(self.out_policy(q))

    def training_state(self) -> dict[str, Any]:
        return {**super().training_state(), "coins": self._coins.get_state()}

    def load_training_state(self, state: dict[str, Any]) -> None:
        super().load_training_state(state)
        self._coins.set_state(state["coins"])
