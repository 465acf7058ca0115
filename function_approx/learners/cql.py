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

**On a box of actions** (MuJoCo; Kumar et al. 2020, Appendix F, the SAC-based CQL(H) of their
code and of CORL) the same class trains a tanh-Gaussian actor :math:`\pi` (``config.actor``) and two
critics :math:`Q_1, Q_2` (clipped double Q), with ``ent`` the fixed entropy weight:

.. math::

    \ell_\pi = \sum_n w_n\big[\mathrm{ent}\,\log\pi(\tilde a_n\mid s_n)
               - \min_i Q_i(s_n, \tilde a_n)\big],\quad \tilde a_n\sim\pi(\cdot\mid s_n)
               \text{ (reparametrized)},

    \ell_Q = \sum_{i=1,2}\sum_n w_n\Big[\alpha\big(\widehat{\mathrm{LSE}}_i(s_n)
             - Q_i(s_n, a_n)\big) + \tfrac12\big(Q_i(s_n, a_n) - y_n\big)^2\Big],\quad
    y_n = r_n + d_n\big(\min_i \bar Q_i(s'_n, a'_n) - \mathrm{ent}\,\log\pi(a'_n\mid s'_n)\big),

with :math:`a'_n \sim \pi(\cdot\mid s'_n)` and the entropy term of the target only with
``backup_entropy`` (SAC's soft value; off by default, as CORL's CQL, so that Q estimates the plain
discounted return that the value check compares with a Monte-Carlo return). The integral
:math:`\log\int e^{Q(s,a)}\,da` that replaces the log-sum-exp has no closed form;
:math:`\widehat{\mathrm{LSE}}` is the paper's importance-sampled estimate
(:func:`penalty_actions`, :func:`sampled_logsumexp`): N actions uniform in the box (density
:math:`1/\mathrm{vol}`), N from :math:`\pi(\cdot\mid s)`, N from
:math:`\pi(\cdot\mid s')`, each with the density :math:`p_m` of its own proposal,

.. math::

    \widehat{\mathrm{LSE}}(s) = \log\frac{1}{3N}\sum_{m=1}^{3N} e^{Q(s, a_m) - \log p_m(a_m)},

the log of an unbiased estimate of :math:`\int e^{Q(s,a)}da` (each third is one), so consistent
as N grows (``tests/test_fa_cql_continuous.py`` measures its error against a fine grid). The
sampled actions carry no gradient; the penalty moves the critics only. All 3N + 1 actions per
state (the data's first) go through both critics in one batched forward pass, ``(2, 3N+1, B)``
(:class:`TwinCritic`). The variance of the policy thirds is in fact infinite: the tanh-Gaussian's
density falls faster than any power of the distance to the box's faces, so
:math:`\int e^{2Q}/\pi\,da` diverges there; the estimate still converges (its mean is finite), as
the test measures.
"""

from __future__ import annotations

import contextlib
import dataclasses
import math
from typing import TYPE_CHECKING, Any, ClassVar

import numpy as np
import torch
from torch import nn

from exactrl.errors import InvalidInputError
from function_approx.config import TrainConfig, _positive_int, _positive_real, _real
from function_approx.learners.base import Learner
from function_approx.learners.bc import nll_loss
from function_approx.networks import Task, build_action_net

if TYPE_CHECKING:
    from collections.abc import Iterator

    from function_approx.data import Batch
    from function_approx.networks import GaussianHead

__all__ = [
    "CQL",
    "CQLIM",
    "SAC",
    "CQLConfig",
    "CQLIMConfig",
    "SACConfig",
    "TwinCritic",
    "penalty_actions",
    "sampled_logsumexp",
]


def _nonnegative(name: str, value) -> None:
    if not _real(value) or value < 0:
        raise InvalidInputError(f"{name} must be a finite number >= 0; got {value!r}")


@dataclasses.dataclass
class CQLConfig(TrainConfig):
    """CQL(H)'s settings: :class:`~function_approx.config.TrainConfig` and the penalty.

    On a box of actions the usual target rate is ``polyak=0.005`` (the CQL paper's code, CORL):
    pass it, the shared default 1 (copy every step) is the tabular cross-checks'.

    Attributes
    ----------
    alpha : float
        The penalty weight α ≥ 0 of the log-sum-exp term (0: Q-learning on the data; the CQL
        paper's MuJoCo runs use 5).
    actor : str
        The policy head on a box of actions: ``"tanh-gaussian"`` (SAC's and CQL's), the only one
        CQL takes there (its loss reads log π, and the sampled log-sum-exp integrates over the box,
        so the policy's draws must lie in it); unused on finite action sets.
    num_samples : int
        Box of actions: N, the actions drawn per state from each of the three proposals of the
        sampled log-sum-exp (uniform, π(·|s), π(·|s')); 10 in the CQL paper and CORL.
    ent : float
        Box of actions: the fixed entropy weight ≥ 0 of the actor loss and of the target (SAC's
        fixed temperature 0.2, Haarnoja et al. 2018; CORL tunes it automatically instead).
    actor_lr : float or None
        Box of actions: the actor's learning rate; None: ``lr`` (the CQL paper's code: 1e-4 for
        the actor, 3e-4 for the critics).
    backup_entropy : bool
        Box of actions: subtract ``ent · log π(a'|s')`` in the target (SAC's soft value). False
        (CORL's CQL default): Q estimates the plain discounted return, what the value check
        compares with a Monte-Carlo return.
    """

    learner: ClassVar[str] = "cql"

    alpha: float = 1.0
    actor: str = "tanh-gaussian"
    num_samples: int = 10
    ent: float = 0.2
    actor_lr: float | None = None
    backup_entropy: bool = False

    def __post_init__(self) -> None:
        super().__post_init__()
        _nonnegative("alpha", self.alpha)
        _positive_int("num_samples", self.num_samples)
        _nonnegative("ent", self.ent)
        if self.actor_lr is not None:
            _positive_real("actor_lr", self.actor_lr)
        _flag("backup_entropy", self.backup_entropy)


def _flag(name: str, value) -> None:
    if not isinstance(value, bool):
        raise InvalidInputError(f"{name} must be True or False; got {value!r}")


def penalty_actions(
    head: GaussianHead,
    out: torch.Tensor,
    next_out: torch.Tensor,
    n: int,
    generator: torch.Generator | None = None,
) -> tuple[torch.Tensor, torch.Tensor]:
    r"""The 3N actions per state of the sampled log-sum-exp and the log-density of each's proposal.

    Parameters
    ----------
    head : GaussianHead
        The actor's head on the box :math:`[\ell, h]` (``head.low``, ``head.high``).
    out, next_out : Tensor, shape (B, 2 d)
        The actor network's outputs at :math:`s_n` and :math:`s'_n`.
    n : int
        N, the draws from each proposal.
    generator : torch.Generator, optional

    Returns
    -------
    actions : Tensor, shape (3N, B, d)
        N uniform in the box, then N from :math:`\pi(\cdot\mid s_n)`, then N from
        :math:`\pi(\cdot\mid s'_n)` (no gradient).
    log_density : Tensor, shape (3N, B)
        :math:`\log p_m(a_m)`: :math:`-\log\mathrm{vol} = -\sum_i\log(h_i - \ell_i)` for
        the uniform draws, :math:`\log\pi(a_m\mid s_n)` and :math:`\log\pi(a_m\mid s'_n)`
        for the others.
    """
    with torch.no_grad():
        low, high = head.low.to(out), head.high.to(out)
        B = out.shape[0]
        u = torch.rand(
            (n, B, head.action_dim), generator=generator, dtype=out.dtype, device=out.device
        )
        uniform = low + (high - low) * u
        log_volume = float(torch.log(head.high - head.low).sum())  # float64, on the CPU: no sync
        policy, log_pi = head.rsample(torch.cat([out, next_out]), generator, n=n)
        actions = torch.cat([uniform, policy[:, :B], policy[:, B:]])
        log_density = torch.cat(
            [
                torch.full((n, B), -log_volume, dtype=out.dtype, device=out.device),
                log_pi[:, :B],
                log_pi[:, B:],
            ]
        )
    return actions, log_density


def sampled_logsumexp(q: torch.Tensor, log_density: torch.Tensor, dim: int = 0) -> torch.Tensor:
    r"""The importance-sampled :math:`\log\int e^{Q(s,a)}\,da` from M draws along ``dim``.

    .. math::

        \widehat{\mathrm{LSE}} = \log\frac1M\sum_{m=1}^M e^{Q(s, a_m) - \log p_m(a_m)},

    the log of an unbiased estimate of the integral when each :math:`a_m` is drawn from a density
    :math:`p_m` positive wherever :math:`e^Q` is (Kumar et al. 2020, Appendix F); differentiable
    in ``q``.

    Parameters
    ----------
    q : Tensor
        :math:`Q(s, a_m)`, the draws along ``dim`` (e.g. (3N, B), or (2, 3N, B) for two critics
        with ``dim=1``).
    log_density : Tensor
        :math:`\log p_m(a_m)`, broadcastable to ``q``.
    dim : int

    Examples
    --------
    Uniform draws on [0, 2] (density 1/2) of Q = 0: the integral is 2, whatever the draws.

    >>> q = torch.zeros(5, 1, dtype=torch.float64)
    >>> est = sampled_logsumexp(q, torch.full((5, 1), math.log(0.5), dtype=torch.float64))
    >>> bool(abs(est.item() - math.log(2.0)) < 1e-12)
    True
    """
    return torch.logsumexp(q - log_density, dim=dim) - math.log(q.shape[dim])


class TwinCritic(nn.Module):
    """Two critics read as one: ``(obs, action) -> (2, ...)``, :math:`(Q_1, Q_2)` (clipped
    double Q). Any leading batch shape, as :class:`~function_approx.networks.PairNet`."""

    def __init__(self, first: nn.Module, second: nn.Module) -> None:
        super().__init__()
        self.critics = nn.ModuleList([first, second])

    def forward(self, obs: torch.Tensor, action: torch.Tensor) -> torch.Tensor:
        return torch.stack([critic(obs, action) for critic in self.critics])


@contextlib.contextmanager
def _no_parameter_grad(module: nn.Module) -> Iterator[None]:
    """Within: ``module``'s trained parameters take no gradient (it still passes one through)."""
    trained = [p for p in module.parameters() if p.requires_grad]
    for p in trained:
        p.requires_grad_(False)
    try:
        yield
    finally:
        for p in trained:
            p.requires_grad_(True)


class CQL(Learner):
    """CQL(H)'s update (module docstring): one step on :math:`\\ell_Q`; on a box of actions both
    losses first, every action drawn from the actor as it was, then one step on
    :math:`\\ell_\\pi` and one on :math:`\\ell_Q` of both critics (as CORL)."""

    name = "cql"
    config_class = CQLConfig
    box_actions = True

    def __init__(self, config: CQLConfig, task: Task) -> None:
        super().__init__(config, task)
        if not self.head.continuous:
            self.q = self.place(build_action_net(config.features, task))
            self.q_target = self.target(self.q)
            self.optimize("q", self.q.parameters())
            return
        if config.actor != "tanh-gaussian":
            raise InvalidInputError(
                f"{self.name} on a box of actions needs --actor tanh-gaussian (the actor's draws "
                f"must lie in the box, where the critics are trained); got {config.actor!r}"
            )
        critic = self.head.critic
        self.q = self.place(
            TwinCritic(critic(config.features, task), critic(config.features, task))
        )
        self.q_target = self.target(self.q)
        self.pi = self.place(self.head.policy(config.features, task))
        self.optimize("q", self.q.parameters())
        self.optimize("pi", self.pi.parameters(), lr=config.actor_lr)
        # The actions' stream: seeded from `seed`, independent of the batches' and EIQL's coins.
        seed = int(np.random.SeedSequence([config.seed, 2]).generate_state(1, np.uint64)[0])
        self._draws = torch.Generator(device=self.device).manual_seed(seed)

    @property
    def critic(self):
        """The network the critic diagnostics read (:mod:`function_approx.diagnostics`); on a box
        of actions the :class:`TwinCritic` (the Hessian over both critics' parameters)."""
        return self.q

    def fit_behavior(self, batch) -> dict[str, torch.Tensor]:
        """Steps taken before the Q step, with their losses. CQL(H): none."""
        return {}

    def target_reward(self, batch) -> torch.Tensor:
        """The reward of the target, :math:`\\tilde r` (no gradient). CQL(H): the data's."""
        return batch.reward

    def critic_loss(self, batch: Batch, generator: torch.Generator | None = None) -> torch.Tensor:
        """:math:`\\ell_Q` of ``batch`` (module docstring), the target held fixed.

        On a box of actions the target's and the penalty's actions are drawn with ``generator``;
        None (the diagnostics' Hessian, which needs the same loss at every call): a generator
        seeded afresh with ``config.seed`` at each call, the training draws left alone."""
        if self.head.continuous:
            if generator is None:
                generator = torch.Generator(device=self.device).manual_seed(self.config.seed)
            return self._box_critic_loss(batch, generator)
        with torch.no_grad():
            y = self.target_reward(batch)
            y = y + batch.discount * self.q_target(batch.next_obs).max(dim=-1).values
        q = self.q(batch.obs)
        taken = q.gather(1, batch.action[:, None]).squeeze(1)
        penalty = torch.logsumexp(q, dim=-1) - taken
        return (batch.weight * (self.config.alpha * penalty + 0.5 * (taken - y).square())).sum()

    @property
    def penalty_weight(self) -> float:
        """α, the weight of the penalty (SAC: 0, and the sampled actions are not drawn)."""
        return self.config.alpha

    def _box_critic_loss(self, batch: Batch, generator: torch.Generator) -> torch.Tensor:
        """:math:`\\ell_Q` on a box of actions (module docstring): both critics, one pass."""
        config = self.config
        alpha = self.penalty_weight
        with torch.no_grad():
            out, next_out = self.pi(torch.cat([batch.obs, batch.next_obs])).chunk(2)
            next_action, next_log_pi = self.head.rsample(next_out, generator)
            value = self.q_target(batch.next_obs, next_action).min(dim=0).values
            if config.backup_entropy:  # the soft value of the stochastic actor
                value = value - config.ent * next_log_pi
            y = batch.reward + batch.discount * value
        if alpha == 0:  # SAC's (and CQL's at alpha 0) critic loss: the regression alone
            taken = self.q(batch.obs, batch.action)  # (2, B)
            return (batch.weight * 0.5 * (taken - y).square()).sum()
        with torch.no_grad():
            sampled, log_density = penalty_actions(
                self.head, out, next_out, config.num_samples, generator
            )
        actions = torch.cat([batch.action[None], sampled])  # (3N + 1, B, d), the data's first
        q = self.q(batch.obs.expand(len(actions), *batch.obs.shape), actions)  # (2, 3N + 1, B)
        taken = q[:, 0]
        penalty = sampled_logsumexp(q[:, 1:], log_density, dim=1) - taken
        return (batch.weight * (alpha * penalty + 0.5 * (taken - y).square())).sum()

    def actor_loss(self, batch: Batch, generator: torch.Generator) -> torch.Tensor:
        """:math:`\\ell_\\pi` (module docstring): SAC's, the critics held fixed."""
        action, log_pi = self.head.rsample(self.pi(batch.obs), generator)
        with _no_parameter_grad(self.q):
            q = self.q(batch.obs, action).min(dim=0).values
        return (batch.weight * (self.config.ent * log_pi - q)).sum()

    def update(self, batch: Batch, step: int) -> dict[str, torch.Tensor]:
        if self.head.continuous:
            # both losses before either step: every action is drawn from the actor as it was
            # (the critics' parameters do not move in the actor's step, so q_loss stays valid)
            policy_loss = self.actor_loss(batch, self._draws)
            q_loss = self.critic_loss(batch, self._draws)
            self.minimize("pi", policy_loss)
            self.minimize("q", q_loss)
            return {"policy_loss": policy_loss.detach(), "q_loss": q_loss.detach()}
        logged = self.fit_behavior(batch)
        q_loss = self.critic_loss(batch)
        self.minimize("q", q_loss)
        return {**logged, "q_loss": q_loss.detach()}

    def q_values(self, obs: torch.Tensor, *action: torch.Tensor) -> torch.Tensor:
        """:math:`Q(s,\\cdot)` (B, A); on a box of actions :math:`\\min_i Q_i(s, a)` (B,)."""
        if self.head.continuous:
            return self.q(obs, *action).min(dim=0).values
        return self.q(obs)

    def policy_logits(self, obs: torch.Tensor) -> torch.Tensor:
        """Greedy in Q on a finite action set; on a box of actions the actor's outputs."""
        if self.head.continuous:
            return self.pi(obs)
        return super().policy_logits(obs)

    def training_state(self) -> dict[str, Any]:
        state = super().training_state()
        if self.head.continuous:
            state["draws"] = self._draws.get_state()
        return state

    def load_training_state(self, state: dict[str, Any]) -> None:
        super().load_training_state(state)
        if self.head.continuous:
            self._draws.set_state(state["draws"])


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
    box_actions = False  # its BC bonus on a box of actions is not written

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


@dataclasses.dataclass
class SACConfig(TrainConfig):
    """SAC's settings (Haarnoja et al. 2018, with a fixed temperature): the actor-critic of CQL on
    a box of actions without its penalty, trained online from a replay buffer
    (:class:`function_approx.data.ReplayBatches`).

    Attributes
    ----------
    actor : str
        ``"tanh-gaussian"``, the only head SAC takes (its log π enters the target).
    ent : float
        The fixed entropy weight ≥ 0 (SAC's 0.2).
    actor_lr : float or None
        The actor's learning rate; None: ``lr``.
    start_steps : int
        Environment steps with uniform actions before the policy acts (and learning reads
        them from the first step: the buffer is never empty).
    replay_capacity : int
        Transitions the replay buffer holds (the newest); its contents become the
        ``medium-replay`` dataset.
    backup_entropy : bool
        The soft target of SAC (True): its Q is the soft value of the stochastic actor, below
        the plain return of its mode by about ``ent`` times the discounted sum of its
        log-densities (so its ``q_s0`` is not the Monte-Carlo return of the evaluated mode).

    The learning-rate schedule (``lr_schedule``, cosine by default) runs over ``steps``, online
    as offline.
    """

    learner: ClassVar[str] = "sac"

    actor: str = "tanh-gaussian"
    ent: float = 0.2
    actor_lr: float | None = None
    start_steps: int = 5000
    replay_capacity: int = 1_000_000
    backup_entropy: bool = True

    def __post_init__(self) -> None:
        super().__post_init__()
        _nonnegative("ent", self.ent)
        if self.actor_lr is not None:
            _positive_real("actor_lr", self.actor_lr)
        _flag("backup_entropy", self.backup_entropy)
        _positive_int("start_steps", self.start_steps)
        _positive_int("replay_capacity", self.replay_capacity)


class SAC(CQL):
    """SAC: :class:`CQL`'s update on a box of actions with no penalty (``penalty_weight`` 0: the
    critics regress on the soft target only), on online replay batches."""

    name = "sac"
    config_class = SACConfig
    data = "replay"

    def __init__(self, config: SACConfig, task: Task) -> None:
        if not task.continuous:
            raise InvalidInputError(
                "sac needs a box of actions (a MuJoCo task, mujoco:ID); on finite action sets use "
                "the offline learners or qreps/reps"
            )
        super().__init__(config, task)

    @property
    def penalty_weight(self) -> float:
        return 0.0
