r"""Q-REPS (logistic Q-learning, Bas-Serrano et al. 2021): the empirical logistic Bellman error
minimized directly, or as the MinMax saddle point with an EG or best-response sampler.

The objective (``DESIGN.md``, "Q-REPS"; sample form in :mod:`exactrl.sampled`). With batch
weights :math:`w_n`, discounts :math:`d_n` and the prior policy :math:`\pi_0`,

.. math::

    V_\theta(s) = \frac1\alpha \log \sum_a \pi_0(a\mid s)\, e^{\alpha Q_\theta(s,a)}, \qquad
    \hat\Delta_n = r_n + d_n V_\theta(s'_n) - Q_\theta(s_n, a_n),

    \hat{\mathcal G}(\theta) = \frac1\eta \log \sum_n w_n e^{\eta\hat\Delta_n}
        + (1-\gamma) \sum_k \nu_k V_\theta(\bar s_k)

(:math:`\bar s_k, \nu_k` = ``init_obs``, ``init_weight``). In the expected-loss mode the
:math:`w_n` are the frequencies of the distinct transitions, so this *is* the empirical LBE of
:func:`exactrl.sampled.empirical_lbe`, and its minimizer is that of
:func:`exactrl.sampled.empirical_qreps_step` (on stochastic transitions that is the minimizer of
the biased empirical LBE, not the exact :math:`\theta^*` of :func:`exactrl.qreps.qreps_step`:
:func:`exactrl.sampled.lbe_bias`). The extracted policy is
:math:`\pi_\theta(a\mid s) = \pi_0(a\mid s)\,e^{\alpha(Q_\theta(s,a) - V_\theta(s))}`.

Samplers (``sampler``)
----------------------
``"elbe"``
    Gradient steps on :math:`\hat{\mathcal G}` of each batch. Exact in the expected-loss mode; on
    minibatches the log of a minibatch mean of exponentials is a *biased* estimate of
    :math:`\hat{\mathcal G}` (Jensen, :math:`O(1/B)`), so minibatch ``elbe`` converges near, not
    to, the minimizer.
``"eg"``, ``"br"``
    MinMax-Q-REPS (validation paper §III-A, Algorithm 1): :math:`\hat{\mathcal G}(\theta) =
    \max_z S(\theta, z)` over distributions :math:`z` on the rows :math:`j` of the batch source's
    table (``Batch.index``), with base weights :math:`b_j` (the expected-loss weights, or
    :math:`1/N` for the un-aggregated table of minibatches),

    .. math::

        S(\theta, z) = \sum_j z_j\Big(\hat\Delta_j - \frac1\eta \log\frac{z_j}{b_j}\Big)
            + (1-\gamma)\sum_k \nu_k V_\theta(\bar s_k)

    (:math:`b_j = 1/N` gives the paper's :math:`\log(N z(n))`; aggregating equal transitions
    changes nothing: the maximizer is :math:`z \propto b\,e^{\eta\hat\Delta}`). Each step
    computes :math:`\hat\Delta(\theta_{t-1})` once; the sampler moves :math:`z`,

    .. math::

        \log z \leftarrow \log z + \beta'\Big(\hat\Delta - \frac1\eta\log\frac{z}{b}\Big)
            \ (\texttt{"eg"}), \qquad
        \log z \leftarrow \eta\hat\Delta + \log b\ (\texttt{"br"}),

    normalized (the updates of :func:`exactrl.sampled.minmax_qreps_step`), and the learner takes
    one optimizer step on :math:`\sum_n w_n (z_{j_n}/b_{j_n})\hat\Delta_n +
    (1-\gamma)\sum_k\nu_k V_\theta(\bar s_k)`, whose gradient is :math:`\nabla_\theta
    S(\theta, z)` exactly in the expected-loss mode (the expectation of the paper's estimate
    :math:`\gamma\phi(X',A') - \phi(X,A) + (1-\gamma)\phi(\bar X,\bar A)`) and an unbiased
    estimate of it on uniform minibatches.

    *Order.* By default the sampler moves first and θ steps against the new :math:`z_t`
    (alternating). With the best response that step is exactly one on :math:`\nabla\hat{\mathcal
    G}(\theta_{t-1})` (Danskin: :math:`\nabla\hat{\mathcal G}(\theta) = \nabla_\theta
    S(\theta, z_{\rm BR}(\theta))`), so in the expected-loss mode ``"br"`` retraces ``"elbe"``.
    Algorithm 1 (``simultaneous=True``, as exactrl's ``minmax_qreps_step``) steps θ against
    :math:`z_{t-1}`, one step stale; the fixed point is the same, but with Adam the stale
    weights steer the rarely visited pairs, whose gradients are tiny: measured on
    ``gridmaze:map=umaze`` (N = 20000, η = α = 1, Adam, cosine lr 0.3, 4000 steps, last
    iterate) 0.27 from the ELBE minimizer simultaneous against 1.1e-4 alternating.

    *Minibatches.* Only the drawn rows' :math:`\hat\Delta` are known: the sampler keeps the last
    one computed for every row (``delta_memory``, 0 before a row is drawn) and updates all of
    :math:`z` with it, so its fixed point is still the best response at the current θ. The EG map
    on :math:`\log(z/b)` is :math:`x \mapsto (1 - \beta'/\eta)x + \beta'\hat\Delta`: it
    converges for :math:`0 < \beta' < 2\eta` (β' = η is the best response) and diverges
    otherwise, hence the check; for β' < η it is a lagged best response, slower on badly
    conditioned tasks. The reported Q (:meth:`QREPS.q_values`) is the running average of the
    iterates :math:`\theta_t` after ``burn_in`` steps of the iteration (by default half of
    ``steps``, the suffix averaging of Rakhlin, Shamir & Sridharan 2012; Algorithm 1 averages
    from :math:`t = 1`; its transient then decays only as :math:`1/T` — measured on
    ``nchain:gamma=0.9``, 0.49 after 2000 steps against 1e-4 with ``burn_in=1000`` — so a
    burn-in makes the average usable at finite T), or the last iterate with ``average=False``.

    The step size β of :func:`~exactrl.sampled.minmax_qreps_step` is this config's ``lr``
    (with ``optimizer="sgd"``, ``lr_schedule="constant"`` the θ update is its update in
    expectation); ``beta`` is not a field here because it names the AWR temperature elsewhere.

The gauge
---------
:math:`\hat{\mathcal G}` and :math:`S` are flat along :math:`Q \to Q + c`: :math:`V \to V + c`,
every :math:`\hat\Delta` moves by :math:`-(1-\gamma)c`, the log term by :math:`-(1-\gamma)c` and
the :math:`\nu_0` term by :math:`+(1-\gamma)c` (when the features span the constants: one-hot,
``coarse:B``). The gradient has no component along that direction, but Adam's per-coordinate
scaling can move the learner along it, and exactrl fixes its own gauge (log term = 0), so a
learned Q is compared with exactrl's up to the best constant,
:func:`exactrl.sampled.distance_to_exact`; the policy :math:`\pi_\theta` and
:math:`z \propto b\,e^{\eta\hat\Delta}` do not depend on the gauge.

The iterated algorithm (:meth:`QREPS.next_iteration`)
------------------------------------------------------
Q-REPS' policy iteration sets :math:`\pi_{k+1} \propto \pi_k e^{\alpha Q_k} = \pi_0
e^{\alpha\sum_{i\le k} Q_i}` and :math:`p_0 \leftarrow p_{k+1}` (new transitions from
:math:`\pi_{k+1}`: the data's side, not the learner's). The learner keeps :math:`\sum_{i\le k}
Q_i` as **one** frozen network, a copy of the Q network whose trained parameters are the sum of
those of :math:`Q_0, \dots, Q_k`: exact when Q is linear in its trained parameters (``onehot``,
``coarse``, ``linear``, and ``random-relu``, whose hidden layers are frozen), so no past network
is stored (the validation paper's §III-A remark) and
:math:`\log\pi_k(\cdot\mid s) = \operatorname{log\,softmax}(\alpha\, Q_{\rm prior}(s, \cdot))` with
:math:`\pi_0` uniform. ``mlp`` features are refused there (their sum is not one MLP). θ is
warm-started at :math:`\theta_k` (as :func:`exactrl.sampled.minmax_qreps`), so until the first
update of iteration k + 1 :meth:`QREPS.policy_logits` returns the reference :math:`\pi_{k+1}`
itself — the policy whose transitions the iteration must train on
(:class:`function_approx.data.OnlineBatches` samples right after :meth:`QREPS.next_iteration`) —
not :math:`\pi_{k+1} e^{\alpha(Q_{\theta_k} - V)}`.

Online with little data (CartPole)
----------------------------------
With one episode per iteration (the validation paper's setting) every visited state has one
sampled action. The other action's :math:`Q(s', \cdot)` enters :math:`\hat{\mathcal G}` only
through :math:`V_\theta(s')`, which the objective lowers (both the log term and the
:math:`\nu_0` term increase in V), so the ELBE minimizer pushes the Q of the actions *not
taken* down wherever the features let it, and :math:`\pi_{k+1} \propto \pi_k e^{\alpha Q_k}`
repeats the actions taken, failures included. Measured (``random-relu:200x2``, η = α = 4.8, BR,
Adam lr 0.02, seed 0, after 1-3 iterations of one episode): :math:`Q(s,a_{\rm taken}) >
Q(s,a_{\rm other})` on 75-81 % of the visited states and :math:`\pi(a_{\rm taken}\mid s)`
0.63 -> 0.76 -> 0.80; over 50 episodes the mean of the last 5 is 10-19 (10 is one push all
along) for (η, α) = (4.8, 4.8), (0.01, 0.01), (4.8, 0.05), (0.1, 0.1). Besides, on raw
observations the frozen features with PyTorch's default initialization hardly see the pole
angle (:data:`function_approx.gym_tasks.OBS_SCALE`). With the observations scaled and 5 episodes per
iteration Q-REPS learns (``bench/cartpole_online.py``, which gives the 5-seed numbers).

References
----------
J. Bas-Serrano, S. Curi, A. Krause, G. Neu, "Logistic Q-learning", AISTATS 2021, Eq. (9), Alg. 1.
"Validating logistic Q-learning" (``papers/validating-logistic-q-learning.txt``), §III, §IV-D.
"""

from __future__ import annotations

import copy
import dataclasses
import math
from typing import TYPE_CHECKING, Any, ClassVar

import torch

from exactrl.errors import InvalidInputError
from exactrl.qreps import DEFAULT_ALPHA, DEFAULT_ETA
from function_approx.config import TrainConfig, _choice, _positive_real
from function_approx.learners.base import Learner
from function_approx.networks import Task, build_action_net

if TYPE_CHECKING:
    from function_approx.data import Batch

__all__ = ["QREPS", "SAMPLERS", "QREPSConfig"]

#: The values of ``QREPSConfig.sampler``.
SAMPLERS = ("elbe", "eg", "br")

#: The sampler's buffers over the rows of the data table, sized at the first batch.
_ROW_BUFFERS = ("log_z", "log_base", "delta_memory")


@dataclasses.dataclass
class QREPSConfig(TrainConfig):
    """Q-REPS' settings: :class:`~function_approx.config.TrainConfig` and the objective's.

    Attributes
    ----------
    eta : float
        η > 0, the temperature of the occupancy KL (exactrl.qreps.DEFAULT_ETA).
    alpha : float
        α > 0, the temperature of the conditional (policy) KL (exactrl.qreps.DEFAULT_ALPHA).
    sampler : str
        ``"elbe"`` (gradient steps on the empirical LBE), ``"eg"`` or ``"br"`` (MinMax-Q-REPS
        with the exponentiated-gradient or the best-response sampler).
    beta_prime : float
        The EG step size β' of ``sampler="eg"``, in (0, 2η).
    average : bool
        MinMax: report the average of the θ iterates (Algorithm 1), else the last one.
    burn_in : int or None
        MinMax: steps of each iteration left out of the average (Algorithm 1: 0); None: half
        an iteration (of ``steps``, or of ``iteration_steps`` online: suffix averaging).
    simultaneous : bool
        MinMax: update θ and z both at :math:`(\theta_{t-1}, z_{t-1})`, as Algorithm 1
        and :func:`exactrl.sampled.minmax_qreps_step` do; default False: the sampler moves
        first and θ steps against the new z (module docstring).
    """

    learner: ClassVar[str] = "qreps"

    eta: float = DEFAULT_ETA
    alpha: float = DEFAULT_ALPHA
    sampler: str = "elbe"
    beta_prime: float = 0.1
    average: bool = True
    burn_in: int | None = None
    simultaneous: bool = False

    def __post_init__(self) -> None:
        super().__post_init__()
        _positive_real("eta", self.eta)
        _positive_real("alpha", self.alpha)
        _choice("sampler", self.sampler, SAMPLERS)
        if self.sampler == "eg":
            _positive_real("beta_prime", self.beta_prime)
            if not self.beta_prime < 2.0 * self.eta:
                raise InvalidInputError(
                    f"beta_prime must be below 2 * eta = {2.0 * self.eta:g} (the EG sampler "
                    f"diverges beyond it; beta_prime = eta is the best response); got "
                    f"{self.beta_prime!r}"
                )
        for name in ("average", "simultaneous"):
            if not isinstance(getattr(self, name), bool):
                raise InvalidInputError(
                    f"{name} must be True or False; got {getattr(self, name)!r}"
                )
        burn_in = self.burn_in
        if burn_in is not None and (
            isinstance(burn_in, bool) or not isinstance(burn_in, int) or burn_in < 0
        ):
            raise InvalidInputError(f"burn_in must be an integer >= 0 or None; got {burn_in!r}")


def _zeroed(net: torch.nn.Module) -> torch.nn.Module:
    """A frozen copy of ``net`` with its trained parameters set to zero (frozen ones kept)."""
    copied = copy.deepcopy(net)
    with torch.no_grad():
        for p, q in zip(copied.parameters(), net.parameters(), strict=True):
            if q.requires_grad:
                p.zero_()
    return copied.requires_grad_(False)


class QREPS(Learner):
    """Q-REPS' update (module docstring): one optimizer step on the ELBE, or on the MinMax saddle
    point followed by the sampler's step on z.

    Attributes
    ----------
    q : ActionNet
        :math:`Q_\\theta`, trained.
    q_avg : ActionNet
        The running average of the MinMax iterates (what :meth:`q_values` reports there).
    prior : ActionNet
        :math:`\\sum_{i<k} Q_i`, frozen: :math:`\\pi_0^{(k)} \\propto e^{\\alpha\\,\\text{prior}}`.
    log_z, log_base, delta_memory : Tensor, shape (rows,)
        The sampler's :math:`\\log z`, :math:`\\log b` and last :math:`\\hat\\Delta` per row.
    """

    name = "qreps"
    config_class = QREPSConfig
    data = "transitions"

    def __init__(self, config: QREPSConfig, task: Task) -> None:
        super().__init__(config, task)
        self.q = self.place(build_action_net(config.features, task))
        if task.online:
            self._check_iterable()
        self.q_avg = copy.deepcopy(self.q).requires_grad_(False)
        self.prior = _zeroed(self.q)
        self.optimize("q", self.q.parameters())
        long = {"dtype": torch.int64, "device": self.device}
        self.register_buffer("iteration", torch.zeros((), **long))
        self.register_buffer("iteration_step", torch.zeros((), **long))
        self.register_buffer("averaged", torch.zeros((), **long))
        for name in _ROW_BUFFERS:
            self.register_buffer(name, torch.empty(0, dtype=self.dtype, device=self.device))
        self._has_prior = False
        self._fresh = True  # no update yet in this iteration: the policy is the reference

    # ------------------------------------------------------------------ the objective's pieces

    def log_pi0(self, obs: torch.Tensor) -> torch.Tensor:
        """``(B, A)``: :math:`\\log\\pi_0(\\cdot\\mid s)` of the current iteration."""
        if not self._has_prior:
            n = obs.shape[0]
            return torch.full(
                (n, self.task.num_actions),
                -math.log(self.task.num_actions),
                dtype=self.dtype,
                device=self.device,
            )
        return torch.log_softmax(self.config.alpha * self.prior(obs), dim=-1)

    def soft_value(self, q: torch.Tensor, log_pi0: torch.Tensor) -> torch.Tensor:
        """:math:`V(s) = \\frac1\\alpha\\log\\sum_a\\pi_0(a|s)e^{\\alpha Q(s,a)}` per row."""
        alpha = self.config.alpha
        return torch.logsumexp(log_pi0 + alpha * q, dim=-1) / alpha

    def bellman_errors(self, batch) -> tuple[torch.Tensor, torch.Tensor]:
        """:math:`\\hat\\Delta_n` (B,) and the :math:`(1-\\gamma)\\sum_k\\nu_k V(\\bar s_k)` term,
        both differentiable in θ (one forward pass over obs, next_obs and init_obs)."""
        B, K = len(batch), batch.init_obs.shape[0]
        obs = torch.cat([batch.obs, batch.next_obs, batch.init_obs])
        q = self.q(obs)
        v = self.soft_value(q[B:], self.log_pi0(obs[B:]))
        taken = q[:B].gather(1, batch.action[:, None]).squeeze(1)
        delta = batch.reward + batch.discount * v[:B] - taken
        nu_term = (1.0 - self.task.gamma) * (batch.init_weight * v[B : B + K]).sum()
        return delta, nu_term

    def _elbe(self, batch, delta: torch.Tensor, nu_term: torch.Tensor) -> torch.Tensor:
        eta = self.config.eta
        return torch.logsumexp(eta * delta + torch.log(batch.weight), dim=0) / eta + nu_term

    # ------------------------------------------------------------------ the update

    def update(self, batch: Batch, step: int) -> dict[str, torch.Tensor]:
        self.iteration_step += 1
        self._fresh = False
        delta, nu_term = self.bellman_errors(batch)
        if self.config.sampler == "elbe":
            loss = self._elbe(batch, delta, nu_term)
            self.minimize("q", loss)
            return {"elbe": loss.detach()}
        return self._minmax(batch, delta, nu_term)

    def _minmax(self, batch, delta: torch.Tensor, nu_term: torch.Tensor) -> dict[str, Any]:
        config = self.config
        self._size_sampler(batch)
        rows = batch.index
        with torch.no_grad():
            self.delta_memory[rows] = delta.detach()
            log_ratio = self.log_z - self.log_base  # log(z / b)
            # S(theta_{t-1}, z_{t-1}) (over the remembered errors on minibatches)
            saddle = (torch.exp(self.log_z) * (self.delta_memory - log_ratio / config.eta)).sum()
            saddle = saddle + nu_term.detach()
            if config.sampler == "eg":
                new = self.log_z + config.beta_prime * (self.delta_memory - log_ratio / config.eta)
            else:
                new = config.eta * self.delta_memory + self.log_base
            new = new - torch.logsumexp(new, dim=0)
            if not config.simultaneous:  # the sampler moves first: theta sees z_t
                self.log_z.copy_(new)
            weight = batch.weight * torch.exp(self.log_z[rows] - self.log_base[rows])
        # grad_theta S(theta, z): z_j / b_j reweights the batch's (expected-loss or uniform) w.
        loss = (weight * delta).sum() + nu_term
        self.minimize("q", loss)
        with torch.no_grad():
            if config.simultaneous:  # Algorithm 1: theta saw z_{t-1}
                self.log_z.copy_(new)
            self._average()
        return {
            "saddle": saddle,
            "elbe": self._elbe(batch, delta.detach(), nu_term.detach()),
        }

    def _size_sampler(self, batch) -> None:
        """Size z over the rows of the batch's table at the first batch (z = b: uniform over the
        transitions), and check that later batches come from a table of that size."""
        rows = len(batch) if batch.num_rows is None else int(batch.num_rows)
        if self.log_z.numel() == rows:
            return
        if self.log_z.numel() != 0:
            raise InvalidInputError(
                f"Q-REPS' sampler holds z over {self.log_z.numel()} rows but this batch comes from "
                f"a table of {rows}; call next_iteration() when the transitions change"
            )
        index = torch.arange(rows, device=batch.index.device)
        full = len(batch) == rows and torch.equal(batch.index, index)
        if full:  # the expected loss: the base weights are the batch's
            if not bool((batch.weight > 0).all()):
                raise InvalidInputError("Q-REPS' MinMax sampler needs positive batch weights")
            log_base = torch.log(batch.weight.to(self.dtype))
        else:  # uniform minibatches from the un-aggregated table
            log_base = torch.full((rows,), -math.log(rows), dtype=self.dtype, device=self.device)
        self.log_base = log_base.clone()
        self.log_z = log_base.clone()
        self.delta_memory = torch.zeros_like(log_base)

    @torch.no_grad()
    def _average(self) -> None:
        burn_in = self.config.burn_in
        if int(self.iteration_step) <= (self.schedule_steps // 2 if burn_in is None else burn_in):
            return
        self.averaged += 1
        rate = 1.0 / int(self.averaged)
        for a, p in zip(self.q_avg.parameters(), self.q.parameters(), strict=True):
            a.lerp_(p, rate)

    # ------------------------------------------------------------------ what it reports

    def _reported(self) -> torch.nn.Module:
        minmax = self.config.sampler != "elbe" and self.config.average
        return self.q_avg if minmax and int(self.averaged) > 0 else self.q

    def q_values(self, obs: torch.Tensor) -> torch.Tensor:
        """:math:`Q_\\theta` (the averaged θ for the MinMax samplers with ``average``)."""
        return self._reported()(obs)

    def policy_logits(self, obs: torch.Tensor) -> torch.Tensor:
        """:math:`\\log\\pi_0 + \\alpha(Q_\\theta - V_\\theta)`: the log of
        :math:`\\pi_\\theta = \\pi_0 e^{\\alpha(Q - V)}`; before the first update of an
        iteration, :math:`\\log\\pi_0` itself (the reference :math:`\\pi_k` whose transitions
        the iteration trains on: Algorithm 1 "runs :math:`\\pi_k`", and the warm-started θ has
        learned nothing about it yet)."""
        if self._fresh:
            return self.log_pi0(obs)
        return torch.log_softmax(self.log_pi0(obs) + self.config.alpha * self.q_values(obs), -1)

    # ------------------------------------------------------------------ the iterated algorithm

    def _check_iterable(self) -> None:
        spec = self.q.spec
        if not (spec.is_linear or spec.kind == "random-relu"):
            raise InvalidInputError(
                f"next_iteration keeps pi_k ~ pi_0 exp(alpha sum_i Q_i) as one network with the "
                f"summed parameters, exact only for features linear in the trained parameters "
                f"(onehot, coarse:B, linear, random-relu); got --features {spec}"
            )

    @torch.no_grad()
    def next_iteration(self) -> None:
        """Freeze the current policy as the prior: :math:`\\pi_0 \\leftarrow \\pi_\\theta`.

        The prior network's trained parameters get the reported θ added (module docstring), the
        Q network restarts from the reported θ (a warm start, as
        :func:`exactrl.sampled.minmax_qreps` does), the sampler's z and the average are reset
        (the next batches are new transitions, from :math:`p_{k+1}`), and the optimizer and its
        learning-rate schedule start afresh (over :attr:`schedule_steps`: each iteration is a new
        saddle-point run). Until the next update :meth:`policy_logits` is :math:`\\pi_{k+1}`.
        """
        self._check_iterable()
        reported = self._reported()
        trained = [p.requires_grad for p in self.q.parameters()]
        for keep, prior, p in zip(
            trained, self.prior.parameters(), reported.parameters(), strict=True
        ):
            if keep:
                prior.add_(p)
        if reported is not self.q:
            for p, a in zip(self.q.parameters(), reported.parameters(), strict=True):
                p.copy_(a)
        for name in _ROW_BUFFERS:
            setattr(self, name, torch.empty(0, dtype=self.dtype, device=self.device))
        self.iteration += 1
        self.iteration_step.zero_()
        self.averaged.zero_()
        self._has_prior = True
        self._fresh = True
        self.optimize("q", self.q.parameters())

    # ------------------------------------------------------------------ resume

    def load_state_dict(self, state_dict, strict: bool = True, assign: bool = False):
        # The row buffers are sized by the data: take the checkpoint's size before loading.
        for name in _ROW_BUFFERS:
            if name in state_dict:
                setattr(self, name, torch.empty_like(state_dict[name], device=self.device))
        result = super().load_state_dict(state_dict, strict=strict, assign=assign)
        self._has_prior = int(self.iteration) > 0
        self._fresh = int(self.iteration_step) == 0
        return result
