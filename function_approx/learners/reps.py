r"""REPS (Peters et al. 2010) from samples: a value network on the dual, a weighted-NLL policy.

The objective (``DESIGN.md``, "REPS"; sample form in :mod:`exactrl.sampled`). With batch weights
:math:`w_n`, bootstrap discounts :math:`d_n` and the sampled Bellman error of state values
:math:`\hat\delta_n = r_n + d_n V(s'_n) - V(s_n)`, the value network minimizes the empirical REPS
dual, regularized (fixed η) or constrained (:math:`D(p\,\|\,p_k) \le \varepsilon`, the temperature
η learned):

.. math::

    g(\theta) = \frac1\eta \log\sum_n w_n e^{\eta\hat\delta_n}
        + (1-\gamma)\sum_k \nu_k V(\bar s_k), \qquad
    g(\theta, \eta) = \eta\varepsilon + \eta\log\sum_n w_n e^{\hat\delta_n/\eta}
        + (1-\gamma)\sum_k \nu_k V(\bar s_k)

(:math:`\bar s_k, \nu_k` = ``batch.init_obs``, ``batch.init_weight``: the start distribution,
known exactly). Its minimizer reweights the samples, :math:`z_n = \operatorname{softmax}_n(\eta
\hat\delta_n + \log w_n)` (resp. :math:`\hat\delta_n/\eta`), the sampled :math:`p_{k+1} \propto
p_k e^{\eta\delta}`; the policy network maximizes the weighted log-likelihood

.. math::

    \ell_\pi = -\sum_n z_n \log\pi(a_n\mid s_n), \qquad z \text{ detached}

("Validating logistic Q-learning" §IV-C). Each step takes one gradient step on :math:`g` and one on
:math:`\ell_\pi` with the weights at the θ that step started from.

Exact counterpart. On the expected loss over N i.i.d. transitions of a tabular task (``data =
"transitions"``: :math:`d_n = \gamma` for every transition, exactly as :mod:`exactrl.sampled`
bootstraps through the absorbing terminal state) the stationary point is
:func:`exactrl.sampled.sampled_reps_step` ``(batch, mdp, eta=, psi=)`` on the same transitions: its
``V`` (= :math:`\psi\theta`, with the ``coarse``/``linear`` features the same ψ) and its ``policy``,
the weighted frequency :math:`\pi(a\mid s) = \sum_{n\in(s,a)} z_n / \sum_{n\in s} z_n`, the exact
maximizer of :math:`\ell_\pi` over tabular softmax policies, which the one-hot policy network
approaches (states without samples keep the network's previous policy, as ``sampled_reps_step``
keeps its ``policy`` argument there). With ``coarse``/``linear`` features the policy network is a
softmax linear in φ, and its fit is the weighted-NLL maximizer within that class (convex, no closed
form): only V is compared there.

The gauge. Because every transition bootstraps with the same :math:`d_n = \gamma`, :math:`V + c`
moves every :math:`\hat\delta_n` by :math:`-(1-\gamma)c` and the start term by :math:`+(1-\gamma)c`:
:math:`g` is flat along :math:`V + c` and the weights :math:`z` do not move. Learned and exact V are
therefore compared up to a constant (:func:`exactrl.sampled.distance_to_exact`). With terminal
transitions (:math:`d_n = 0`, e.g. CartPole) the flat direction is gone and V is identified.

``q_table`` convention. REPS learns V, not Q (its exact solvers report :math:`r + \gamma PV`, which
needs the model). :meth:`REPS.q_values` is **V broadcast over the actions**, :math:`Q(s, a) :=
V(s)`, and :meth:`REPS.v_table` gives V itself. The cross-check (:mod:`function_approx.crosscheck`)
compares the sample backup of the learned V, :func:`function_approx.exact.empirical_backup` (the
mean of :math:`r_n + \gamma V(s'_n)` over the samples of each pair), with the exact one, gauge-free,
on the pairs where the dual determines V and every sampled successor's V
(:func:`function_approx.exact.identified_states`), and the policy separately.

Where the empirical dual has no minimizer. A state never sampled as a source enters only the
terms of the transitions into it, which fall as its V falls: V -> -inf there, and then the same at
every state all of whose sampled paths end in such states; a set of states that no sampled path
from :math:`\nu_0`'s support reaches has V -> +inf. Both L-BFGS and the learner stop somewhere
along those rays (on lineworld with 10^4 transitions, V = -188 and -34 at state 8): compare only
on :func:`function_approx.exact.identified_states`.

The iterated (online) algorithm. REPS iterates :math:`p_{k+1} \propto p_k e^{\eta\delta_k}`,
:math:`\pi_{k+1} \propto p_{k+1}`. From samples (:func:`exactrl.sampled.sampled_reps`, and CartPole
in the paper) :math:`p_k` is represented by fresh transitions of :math:`\pi_k` with uniform weights,
and :math:`\pi_{k+1}` is the fitted policy network. One iteration is ``config.steps`` = T gradient
steps (the paper's T = 300); between iterations the caller collects new transitions with
:meth:`~function_approx.learners.base.Learner.act`, gives the trainer a new source and calls
:meth:`REPS.next_iteration`, which restarts the optimizers and their schedules and keeps both
networks (the warm start of ``sampled_reps``; the learned η carries over too)::

    for k in range(K):
        trainer.source = make_source(table_of(transitions_from(learner)), ...)
        trainer.fit((k + 1) * cfg.steps)
        learner.next_iteration()

Minibatches. The log of a minibatch mean is a biased estimate of the log of the dataset mean
(Jensen): with ``batch_size`` B the minibatch dual's gradient, :math:`\sum_b z_b\nabla\hat\delta_b`
with weights normalized within the batch, is biased by :math:`O(1/B)`, so minibatch SGD settles
near, not at, the expected-loss minimizer. ``normalizer="learned"`` removes the bias with the
variational form of the log-partition, :math:`\log\sum_n w_n e^{x_n} = \min_\lambda
\sum_n w_n e^{x_n - \lambda} + \lambda - 1` (minimum at :math:`\lambda = \log\sum w e^x`): the
value optimizer also learns the scalar λ, the dual becomes a plain sum over transitions whose
minibatch gradients are unbiased, and the policy's weights are :math:`w_n e^{x_n - \lambda}`
(unbiased too, unnormalized). Measured (``tests/test_fa_reps.py``): nchain, B = 64, the batch
estimate stays 1.2-2.0 from the minimizer (max|V| = 66), the learned one 0.05-0.43; on the
expected loss the batch estimate (the default) converges faster.

References
----------
J. Peters, K. Mülling, Y. Altün, "Relative entropy policy search", AAAI 2010.
"Validating logistic Q-learning" (``papers/validating-logistic-q-learning.txt``), §II-B, §IV-C,
Table I.
"""

from __future__ import annotations

import dataclasses
from typing import TYPE_CHECKING, ClassVar

import numpy as np
import torch
from torch import nn

from exactrl.errors import InvalidInputError
from function_approx.config import TrainConfig, _choice, _positive_real
from function_approx.learners.base import Learner
from function_approx.networks import Task, build_action_net, build_state_net

if TYPE_CHECKING:
    from exactrl.mdp import TabularMDP
    from function_approx.data import Batch

__all__ = ["REPS", "REPSConfig"]

#: η when neither ``eta`` nor ``epsilon`` is given.
DEFAULT_ETA = 1.0
#: The estimates of the dual's log-partition (:attr:`REPSConfig.normalizer`).
NORMALIZERS = ("batch", "learned")


@dataclasses.dataclass
class REPSConfig(TrainConfig):
    """REPS's settings: :class:`~function_approx.config.TrainConfig` and the objective's.

    Exactly one of ``eta`` and ``epsilon`` (as :func:`exactrl.reps.reps`); neither: ``eta = 1``.

    Attributes
    ----------
    eta : float or None
        The regularized form's fixed η > 0 (the KL weight is 1/η): the dual
        :math:`\\frac1\\eta\\log\\sum w e^{\\eta\\delta}`.
    epsilon : float or None
        The constrained form's KL bound ε > 0: the dual :math:`\\eta\\varepsilon + \\eta\\log\\sum
        w e^{\\delta/\\eta}` with the temperature η learned (as log η, from η = 1, by the value
        optimizer); its current value is :attr:`REPS.eta`.
    normalizer : str
        How the log-partition :math:`\\log\\sum_n w_n e^{x_n}` of the dual is estimated:
        ``"batch"``, the log-sum-exp of the batch (exact on the expected loss; on minibatches the
        log of a minibatch mean, biased by O(1/B)), or ``"learned"``, a learned scalar λ with
        :math:`\\log\\sum w e^{x} = \\min_\\lambda \\sum w e^{x-\\lambda} + \\lambda - 1`, whose
        minibatch gradients are unbiased (module docstring).
    """

    learner: ClassVar[str] = "reps"

    eta: float | None = None
    epsilon: float | None = None
    normalizer: str = "batch"

    def __post_init__(self) -> None:
        super().__post_init__()
        _choice("normalizer", self.normalizer, NORMALIZERS)
        if self.eta is not None and self.epsilon is not None:
            raise InvalidInputError(
                f"reps needs exactly one of eta (regularized) or epsilon (constrained); got "
                f"eta={self.eta!r}, epsilon={self.epsilon!r}"
            )
        if self.epsilon is None:
            if self.eta is None:
                self.eta = DEFAULT_ETA
            _positive_real("eta", self.eta)
        else:
            _positive_real("epsilon", self.epsilon)

    @property
    def constrained(self) -> bool:
        """The constrained form (``epsilon`` given, η learned)."""
        return self.epsilon is not None


class REPS(Learner):
    """REPS's update (module docstring): a step on the dual for V, a weighted-NLL step for π."""

    name = "reps"
    config_class = REPSConfig
    data = "transitions"

    def __init__(self, config: REPSConfig, task: Task) -> None:
        super().__init__(config, task)
        self.v = self.place(build_state_net(config.features, task))
        self.pi = self.place(build_action_net(config.features, task))
        if config.constrained:
            self.log_eta = nn.Parameter(torch.zeros((), device=self.device, dtype=self.dtype))
        if config.normalizer == "learned":
            self.log_normalizer = nn.Parameter(
                torch.zeros((), device=self.device, dtype=self.dtype)
            )
        self._optimizers_from_start()

    def _optimizers_from_start(self) -> None:
        value = list(self.v.parameters())
        if self.config.constrained:
            value.append(self.log_eta)
        if self.config.normalizer == "learned":
            value.append(self.log_normalizer)
        self.optimize("v", value)
        self.optimize("pi", self.pi.parameters())

    @property
    def eta(self) -> float:
        """The temperature η now: the config's (regularized) or the learned one (constrained)."""
        return (
            float(self.log_eta.detach().exp())
            if self.config.constrained
            else float(self.config.eta)
        )

    def logits(self, batch) -> tuple[torch.Tensor, torch.Tensor]:
        """``(x, dual)``: :math:`x_n = \\eta\\hat\\delta_n + \\log w_n` (constrained:
        :math:`\\hat\\delta_n/\\eta + \\log w_n`), whose softmax is the weights :math:`z`, and the
        dual :math:`g` of the batch (module docstring; with ``normalizer="learned"`` its
        upper bound through λ, equal to it at the best λ)."""
        delta = batch.reward + batch.discount * self.v(batch.next_obs) - self.v(batch.obs)
        start = (1.0 - self.task.gamma) * (batch.init_weight * self.v(batch.init_obs)).sum()
        log_w = torch.log(batch.weight)
        if self.config.constrained:
            eta = self.log_eta.exp()
            x = delta / eta + log_w
            scale, offset = eta, eta * self.config.epsilon
        else:
            x = self.config.eta * delta + log_w
            scale, offset = 1.0 / self.config.eta, 0.0
        if self.config.normalizer == "learned":
            lam = self.log_normalizer
            log_partition = torch.exp(x - lam).sum() + lam - 1.0
        else:
            log_partition = torch.logsumexp(x, 0)
        return x, scale * log_partition + offset + start

    def update(self, batch: Batch, step: int) -> dict[str, torch.Tensor]:
        x, dual = self.logits(batch)
        self.minimize("v", dual)

        log_z = torch.log_softmax(x.detach(), 0)
        z = log_z.exp()
        if self.config.normalizer == "learned":
            # w_n e^{eta delta_n - lambda}: unbiased for the weights over the whole data set.
            nll_weight = torch.exp(x.detach() - self.log_normalizer.detach())
        else:
            nll_weight = z
        log_prob = self.head.log_prob(self.pi(batch.obs), batch.action)
        policy_loss = -(nll_weight * log_prob).sum()
        self.minimize("pi", policy_loss)
        losses = {"dual": dual.detach(), "policy_loss": policy_loss.detach()}
        if self.config.constrained:
            # D(z || w): the KL the constraint bounds (= epsilon at the minimizer).
            losses["kl"] = (z * (log_z - torch.log(batch.weight))).sum()
            losses["eta"] = self.log_eta.detach().exp()
        return losses

    def next_iteration(self) -> None:
        """Start iteration k + 1 of the iterated algorithm (module docstring): fresh optimizers
        and learning-rate schedules (over :attr:`schedule_steps` again); V, π and η are kept."""
        self._optimizers_from_start()

    def q_values(self, obs: torch.Tensor) -> torch.Tensor:
        """V broadcast over the actions, :math:`Q(s, a) := V(s)` (module docstring)."""
        v = self.v(obs)
        return v.unsqueeze(-1).expand(*v.shape, self.task.num_actions)

    def policy_logits(self, obs: torch.Tensor) -> torch.Tensor:
        return self.pi(obs)

    @torch.no_grad()
    def v_table(self, mdp: TabularMDP) -> np.ndarray:
        """The (S,) float64 values :math:`V(s)` over the states of a tabular ``mdp`` (gauge-free:
        compare up to a constant)."""
        return self.v(self._table_obs(mdp.num_states)).double().cpu().numpy()
