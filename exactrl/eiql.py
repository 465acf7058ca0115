r"""Extended implicit Q-learning (EIQL) solved exactly, its Theorem 4.1 as a check, and §4.3.

The value loss
--------------
EIQL (``eiql-expectile-q-learning.txt``, Eq. (1)) trains :math:`V` on an in-sample expectile
loss and, with probability :math:`p`, on an out-of-sample one over actions of a policy
:math:`\pi` (greedy in :math:`Q`); :math:`Q` is fitted to :math:`r + \gamma PV` (Eq. (2)). In
expectation over :math:`B \sim \mathrm{Bernoulli}(p)` the value loss at a state is

.. math::

    \ell_s(v) = (1-p)\,\mathbb E_{a\sim\pi_b} L_2^\tau\big(Q(s,a) - v\big)
              + p\,\mathbb E_{a'\sim\pi} L_2^{\tau'}\big(Q(s,a') - v\big),

and SGD on Eq. (1) converges to its minimizer: the root of the *mixed* first-order condition,
i.e. the mixed expectile (:func:`exactrl.expectile.mixed_expectile`) of the :math:`2A` atoms
:math:`\{(Q(s,a), (1-p)\pi_b(a|s), \tau)\} \cup \{(Q(s,a'), p\,\pi(a'|s), \tau')\}`
(``form="minimizer"``, the default). The paper's analysis (§4.2, Theorem 4.1) instead writes the
linear mix

.. math::

    V_{\tau,\tau'}(s) = (1-p)\,\mathcal E_\tau^{\pi_b}[Q(s,\cdot)] + p\,\mathcal E_{\tau'}^{\pi}
    [Q(s,\cdot)]

(``form="paper"``), which is *not* the minimizer of :math:`\ell_s` (one state, :math:`\gamma =
0`, :math:`Q = (0, 1)`, :math:`\pi_b = (1, 0)`, greedy :math:`\pi`, :math:`p = 1/2`,
:math:`\tau = 0.9`, :math:`\tau' = 0.5`: the paper form gives 0.5, the minimizer solves
:math:`0.1(0 - v) + 0.5(1 - v) = 0`, :math:`v = 5/6`). With a greedy :math:`\pi` the paper form
does not depend on :math:`\tau'` at all (the expectile of a point mass is the point).

The paper never gives a value for :math:`\tau'`, and its §4.3 writes :math:`L_2^\tau` in both
terms; so ``tau_out=None`` means :math:`\tau' = \tau`.

Off the support of :math:`\pi_b`
--------------------------------
The out-of-sample term queries :math:`Q(s, a')` where the data has nothing. ``unseen`` says what
that value is:

- ``"model"``: :math:`Q = r + \gamma P V` from a model on every pair — the MDP itself by default,
  which is the natural choice on the true MDP. On an empirical MDP the unseen rows are the
  dataset module's fill (a zero-reward self-loop), so for toy domains pass the true MDP as
  ``model=``: it supplies :math:`Q` on the pairs outside the support only;
- ``"support"``: :math:`\pi` is restricted to the support (greedy or softmax over seen actions);
- ``"initial"``: :math:`Q(s, a') =` ``q_init`` outside the support, forever — a network whose
  unseen outputs never move from their initialization.

Whatever the rule, an infeasible pair (:mod:`exactrl.mdp`) is not an action: its Q is
:math:`-\infty` (never ``q_init`` or a model's value) and :math:`\pi` ranges over the feasible
actions only ("over all actions" below means all feasible ones).

Is it still a contraction?
--------------------------
Let :math:`T` be the map :math:`V \mapsto` (minimizer or paper form of) :math:`Q_V = r + \gamma P
V` (with the ``unseen`` rule). With a greedy :math:`\pi` the out-of-sample atom is the single value
:math:`\max_{a'} Q(s, a')` (over the allowed actions), which is monotone and shift-equivariant in
:math:`Q`, whichever maximizer breaks a tie. The mixed expectile is monotone and shift-equivariant
in its atoms (:mod:`exactrl.expectile`), as is the paper's convex combination. So
:math:`V \le W \Rightarrow TV \le TW` and :math:`T(V + c) \le TV + \gamma c` for :math:`c \ge 0`
(with equality unless ``unseen="initial"``, whose constant entries do not shift): a
:math:`\gamma`-contraction (Blackwell), certified by
:math:`\|V - V_p\|_\infty \le \|TV - V\|_\infty/(1-\gamma)`. Where the shift is exact we iterate
with the MacQueen midpoint shift (as :func:`exactrl.dp.value_iteration`); with
``unseen="initial"``, plainly.

A softmax :math:`\pi = \operatorname{softmax}(\beta Q)` keeps shift-equivariance but not
monotonicity: raising one :math:`Q(s,a)` far below the mean moves weight away from it, and
:math:`\partial_{Q_a}\mathbb E_\sigma Q = \sigma_a(1 + \beta(Q_a - \mathbb E_\sigma Q))` can be
negative; then :math:`\sum_a |\partial T| > 1` and the map need not contract. For
``policy="softmax"`` we run plain iteration :math:`V \leftarrow TV` and report the *local*
Lipschitz constant :math:`L = \gamma \max_s \sum_a |\partial (TV)(s)/\partial Q(s,a)|` at the
answer (certificate ``lipschitz``) with the first-order bound ``error_bound``
:math:`= \|TV - V\|/(1-L)` (infinite when :math:`L \ge 1`): a linearization, not a guarantee.

Theorem 4.1, read precisely
---------------------------
Theorem 4.1 claims: there is an :math:`\epsilon > 0` such that for all :math:`p \in [0,\epsilon)`
the fixed point of the paper form satisfies

.. math::

    V_{\tau,\tau'}(s) \le \max_{a:\,\pi_b(a|s)>0} Q^*(s,a) = V^*_{\mathrm{supp}}(s)\quad
    \text{for every } s,

with :math:`Q^*` the optimal Q of the MDP restricted to the support
(:func:`exactrl.iql.support_optimal`). The appendix argues by continuity from :math:`p = 0`,
where the bound holds (Kostrikov et al.'s Lemma 1), but continuity gives room only where the
bound is *strict*; at a state where IQL already attains :math:`V^*_{\mathrm{supp}}` (one seen
action leading straight to the end) while an unseen action is better, every :math:`p > 0`
breaks it. :func:`theorem_4_1` decides the statement on an instance: it returns the largest
:math:`p` for which the bound holds at every state, found by a scan and a bisection on the exact
check. For a greedy :math:`\pi` over a set containing the support the out-of-sample atom is at
least every in-sample one, so the map grows with :math:`p` and so does its fixed point: the set
of good :math:`p` is an interval :math:`[0, p_{\max}]` and bisection finds its end. (For the
minimizer form the same holds: at the root, :math:`\partial_p` of the first-order condition is
:math:`g_{\mathrm{out}}(m) - g_{\mathrm{in}}(m) \ge 0`.)

§4.3: sampling the Bernoulli does not lower the variance
--------------------------------------------------------
§4.3 compares the estimator that draws :math:`B \sim \mathrm{Bernoulli}(p)` and uses the
out-of-sample term :math:`X_2` if :math:`B = 1` and the in-sample term :math:`X_1` otherwise,
:math:`Y_2 = (1-B)X_1 + BX_2`, with the weighted one :math:`Y_1 = (1-p)X_1 + pX_2`. Both have mean
:math:`(1-p)\mu_1 + p\mu_2`. For :math:`B` independent of :math:`(X_1, X_2)`,

.. math::

    \operatorname{Var} Y_2 &= (1-p)\operatorname{Var}X_1 + p\operatorname{Var}X_2
                              + p(1-p)(\mu_1 - \mu_2)^2, \\
    \operatorname{Var} Y_1 &= (1-p)^2\operatorname{Var}X_1 + p^2\operatorname{Var}X_2
                              + 2p(1-p)\operatorname{Cov}(X_1, X_2), \\
    \operatorname{Var} Y_2 - \operatorname{Var} Y_1 &= p(1-p)\,\mathbb E[(X_1 - X_2)^2]
    \;\ge\; 0 .

(The paper's Eqs. (5)-(6) also swap :math:`p` and :math:`1-p` relative to its definitions of
:math:`Y_1, Y_2`.) So the Bernoulli-sampled loss never has lower variance than the weighted one;
equality needs :math:`p \in \{0, 1\}` or :math:`X_1 = X_2` almost surely. A high covariance
shrinks the gap but cannot reverse it: the paper's conclusion that sampling "provides a more
effective strategy for minimizing variance" is backwards. If :math:`X_1, X_2` are the full
expectations the paper writes (constants given :math:`Q, V`), :math:`\operatorname{Var} Y_1 = 0`
and the gap is :math:`p(1-p)(X_1 - X_2)^2`; for one-sample (minibatch-entry) estimates it is the
formula above. :func:`value_loss_variances` computes all terms in closed form for one-sample
estimators on a tabular instance (the tests check them against Monte Carlo).

References
----------
Anonymous, "Optimizing Q-learning using expectile regression: a dual approach to handle
in-sample and out-of-sample data" (``eiql-expectile-q-learning.txt``), Eqs. (1)-(3),
Theorem 4.1 and Appendix A, §4.3 Eqs. (4)-(8). I. Kostrikov, A. Nair, S. Levine, ICLR 2022,
Lemma 1.
"""

from __future__ import annotations

import dataclasses
import math
import numbers
import time

import numpy as np

from exactrl import dp
from exactrl.errors import InvalidInputError, SolverError
from exactrl.expectile import _mixed_expectile, _pattern_weights, check_level
from exactrl.iql import (
    check_beta,
    contraction_certificate,
    shifted_fixed_point,
    support_optimal,
    target_residual,
)
from exactrl.mdp import TabularMDP, require_discounted
from exactrl.solution import Solution

__all__ = [
    "FORMS",
    "POLICIES",
    "UNSEEN",
    "Theorem41Check",
    "ValueLossVariances",
    "check_model",
    "eiql",
    "theorem_4_1",
    "value_loss_variances",
]

#: ``form``: the minimizer of the expected value loss, or the paper's linear mix of expectiles.
FORMS = ("minimizer", "paper")
#: ``policy``: the out-of-sample policy, greedy in Q or softmax(beta Q).
POLICIES = ("greedy", "softmax")
#: ``unseen``: where Q comes from outside the support of pi_b.
UNSEEN = ("model", "support", "initial")


@dataclasses.dataclass(frozen=True, eq=False)
class _Map:
    """The EIQL fixed-point map of one configuration (inputs already checked)."""

    mdp: TabularMDP
    model: TabularMDP
    pi_b: np.ndarray
    p: float
    tau: float
    tau_out: float
    form: str
    policy: str
    beta: float
    unseen: str
    q_init: float

    @property
    def support(self) -> np.ndarray:
        return self.pi_b > 0.0

    def q(self, V: np.ndarray) -> np.ndarray:
        """Q on every pair: r + γPV on the support, the ``unseen`` rule elsewhere."""
        Q = self.mdp.backup(V)
        if self.unseen == "model" and self.model is not self.mdp:
            Q = np.where(self.support, Q, self.model.backup(V))
        elif self.unseen == "initial":
            Q = np.where(self.support, Q, self.q_init)
        if self.mdp.has_infeasible:  # q_init or the model's row never stand in for -inf
            Q = np.where(self.mdp.actions, Q, -np.inf)
        return Q

    def allowed(self) -> np.ndarray:
        """The actions pi ranges over: the support, or every action that is feasible (in the
        model too, where it supplies Q)."""
        if self.unseen == "support":
            return self.support
        if self.unseen == "model":
            return self.mdp.actions & self.model.actions
        return self.mdp.actions

    def out_policy(self, Q: np.ndarray) -> np.ndarray:
        """pi over the allowed actions: greedy (ties to the lowest action) or softmax(beta Q)."""
        allowed = self.allowed()
        masked = np.where(allowed, Q, -np.inf)
        if self.policy == "greedy":
            return dp.greedy_policy(masked)
        top = masked.max(axis=1, keepdims=True)
        weights = np.where(allowed, np.exp(self.beta * (np.where(allowed, Q, top) - top)), 0.0)
        return weights / weights.sum(axis=1, keepdims=True)

    def apply_q(self, Q: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """(TV, pi) from the Q of V."""
        pi = self.out_policy(Q)
        p = self.p
        if self.form == "minimizer":
            values = np.concatenate([Q, Q], axis=1)
            weights = np.concatenate([(1.0 - p) * self.pi_b, p * pi], axis=1)
            taus = np.concatenate(
                [np.full(Q.shape, self.tau), np.full(Q.shape, self.tau_out)], axis=1
            )
            return _mixed_expectile(values, weights, taus), pi
        inside = _mixed_expectile(Q, self.pi_b, np.full(Q.shape, self.tau))
        if p == 0.0:
            return inside, pi
        outside = _mixed_expectile(Q, pi, np.full(Q.shape, self.tau_out))
        return (1.0 - p) * inside + p * outside, pi

    def __call__(self, V: np.ndarray) -> np.ndarray:
        return self.apply_q(self.q(V))[0]

    def lipschitz_local(self, V: np.ndarray) -> float:
        r""":math:`\gamma \max_s \sum_a |\partial (TV)(s) / \partial Q(s,a)|` over the pairs whose Q
        depends on V."""
        grad = self.q_jacobian(self.q(V))
        if self.unseen == "initial":
            grad = np.where(self.support, grad, 0.0)  # constant entries do not move with V
        return float(self.mdp.gamma * np.max(np.abs(grad).sum(axis=1)))

    def q_jacobian(self, Q: np.ndarray) -> np.ndarray:
        r""":math:`\partial m_s / \partial Q(s, a)`, (S, A), of the per-state value m = apply_q(Q)
        (a softmax pi's weights are differentiated too; greedy ones are piecewise constant)."""
        m, pi = self.apply_q(Q)
        soft = self.policy == "softmax"
        beta, p = self.beta, self.p
        if self.form == "minimizer":
            c_in = np.where(Q > m[:, None], self.tau, 1.0 - self.tau)
            c_out = np.where(Q > m[:, None], self.tau_out, 1.0 - self.tau_out)
            w_in, w_out = (1.0 - p) * self.pi_b, p * pi
            D = (w_in * c_in + w_out * c_out).sum(axis=1, keepdims=True)
            num = w_in * c_in + w_out * c_out
            if soft:
                u = np.where(pi > 0, Q - m[:, None], 0.0)  # Q = -inf (infeasible) has pi = 0
                s_out = np.where(pi > 0, pi * c_out * u, 0.0).sum(axis=1, keepdims=True)
                num = num + p * beta * pi * (np.where(pi > 0, c_out * u, 0.0) - s_out)
            grad = num / D
        else:
            inside = _mixed_expectile(Q, self.pi_b, np.full(Q.shape, self.tau))
            omega_in = _pattern_weights(Q, self.pi_b, np.full(Q.shape, self.tau), inside)
            m2 = _mixed_expectile(Q, pi, np.full(Q.shape, self.tau_out))
            c2 = np.where(Q > m2[:, None], self.tau_out, 1.0 - self.tau_out) * pi
            d2 = c2.copy()
            if soft:
                d2 = c2 * (1.0 + beta * np.where(pi > 0, Q - m2[:, None], 0.0))
            grad = (1.0 - p) * omega_in + p * d2 / c2.sum(axis=1, keepdims=True)
        return grad


def check_model(model: object, unseen: str, sizes: tuple[int, int], whose: str) -> TabularMDP:
    """``model`` (for the pairs outside the support), checked: only with ``unseen="model"``, and
    a TabularMDP with the ``sizes`` (S, A) ``whose`` names (e.g. "of mdp")."""
    if unseen != "model":
        raise InvalidInputError(
            f"model= is used only with unseen='model'; got unseen={unseen!r}. Drop model= or "
            "pass unseen='model'"
        )
    if not isinstance(model, TabularMDP) or (model.num_states, model.num_actions) != sizes:
        raise InvalidInputError(
            f"model must be a TabularMDP with the sizes {whose} (S, A) = {sizes}; got "
            f"{getattr(model, 'describe', lambda: type(model).__name__)()}"
        )
    return model


def eiql(
    mdp: TabularMDP,
    pi_b: np.ndarray,
    *,
    p: float = 0.1,
    tau: float = 0.9,
    tau_out: float | None = None,
    form: str = "minimizer",
    policy: str = "greedy",
    beta: float = 1.0,
    unseen: str = "model",
    model: TabularMDP | None = None,
    q_init: float = 0.0,
    tol: float = 1e-10,
    max_iter: int = 100_000,
) -> Solution:
    r"""The exact EIQL fixed point: :math:`V = \arg\min_v \ell_s(v)` (or the paper's mix),
    :math:`Q = r + \gamma P V`.

    See the module docstring for the loss, the two forms, the ``unseen`` rules and why the map
    is a :math:`\gamma`-contraction with a greedy :math:`\pi`.

    Parameters
    ----------
    mdp : TabularMDP
        With ``gamma < 1``; true or empirical.
    pi_b : ndarray, shape (S, A)
        Behaviour policy (the count-based :math:`\hat\pi_b` on an empirical MDP).
    p : float
        Probability of the out-of-sample term, in [0, 1]; 0 is IQL, 1 (greedy, ``unseen="model"``)
        is Q-learning's :math:`V^*`.
    tau : float
        In-sample level :math:`\tau \in (0, 1)`.
    tau_out : float, optional
        Out-of-sample level :math:`\tau'` of Eq. (1); the paper gives no value, ``None`` uses
        ``tau`` (as its §4.3 does).
    form : {"minimizer", "paper"}
        ``"minimizer"``: the exact minimizer of the expected loss (what SGD converges to);
        ``"paper"``: :math:`(1-p)\mathcal E_\tau^{\pi_b} + p\,\mathcal E_{\tau'}^{\pi}`
        (Theorem 4.1's form).
    policy : {"greedy", "softmax"}
        The out-of-sample :math:`\pi`: greedy in Q (ties to the lowest action) or
        :math:`\operatorname{softmax}(\beta Q)`, over all feasible actions (over the support with
        ``unseen="support"``); an infeasible action (of ``mdp``, or of ``model`` where it
        supplies Q) never gets mass and its Q is ``-inf``.
    beta : float
        Inverse temperature of the softmax, ``>= 0`` (unused for greedy).
    unseen : {"model", "support", "initial"}
        Q outside the support: from ``model``, not queried (π on the support), or ``q_init``.
    model : TabularMDP, optional
        Supplies :math:`Q = r + \gamma P_{\mathrm{model}} V` on the pairs outside the support
        (``unseen="model"`` only); ``mdp`` itself by default. Same S, A and γ as ``mdp``.
    q_init : float
        Q outside the support for ``unseen="initial"``.
    tol : float
        Target of the certified bound :math:`\|V - V_p\|_\infty` (roundoff accepted where larger).
    max_iter : int
        Most sweeps.

    Returns
    -------
    Solution
        ``algorithm="eiql"``; ``V``; ``Q``: :math:`r + \gamma PV` from ``mdp`` on the support,
        and off it from ``model`` (``"model"``), ``q_init`` (``"initial"``) or ``mdp``
        (``"support"``, where the map never reads it); ``policy`` the
        out-of-sample :math:`\pi` at the fixed point; ``objective`` :math:`\langle\nu_0,
        V\rangle`; certificate ``residual``, ``error_bound``, ``q_error_bound``, ``tol``,
        ``lipschitz`` (γ for greedy, the local constant for softmax); extras ``support``,
        ``p``, ``tau``, ``tau_out``, ``form``, ``policy``, ``unseen``.

    Raises
    ------
    UnsupportedDiscountError
        If ``gamma >= 1``.
    InvalidInputError
        For a bad ``pi_b``, ``p``, level, choice, ``beta``, ``model``, ``q_init``, ``tol`` or
        ``max_iter``.
    SolverError
        If ``max_iter`` sweeps do not reach ``tol``.

    Examples
    --------
    The example of the module docstring (one state, γ = 0, Q = r = (0, 1), only action 0 seen):

    >>> mdp = TabularMDP(P=np.ones((1, 2, 1)), r=[[0.0, 1.0]], gamma=0.0)
    >>> pi_b = np.array([[1.0, 0.0]])
    >>> float(eiql(mdp, pi_b, p=0.5, tau=0.9, tau_out=0.5).V[0]) == 0.5 / 0.6
    True
    >>> eiql(mdp, pi_b, p=0.5, tau=0.9, tau_out=0.5, form="paper").V
    array([0.5])
    """
    start = time.perf_counter()
    F = _make_map(
        mdp, pi_b, p, tau, tau_out, form, policy, beta, unseen, model, q_init, name="eiql"
    )
    tol = dp._check_tol(tol)
    max_iter = dp._check_count("max_iter", max_iter)
    V, residual, sweeps = _solve(F, np.zeros(mdp.num_states), tol, max_iter)
    return _finish(F, V, residual, sweeps, tol, start)


def _make_map(mdp, pi_b, p, tau, tau_out, form, policy, beta, unseen, model, q_init, name):
    require_discounted(mdp.gamma, name)
    pi_b = dp._check_policy(mdp, pi_b, "pi_b")
    p = _check_probability(p)
    tau = check_level(tau, "tau")
    tau_out = tau if tau_out is None else check_level(tau_out, "tau_out")
    form = _check_choice("form", form, FORMS)
    policy = _check_choice("policy", policy, POLICIES)
    beta = check_beta(beta)
    unseen = _check_choice("unseen", unseen, UNSEEN)
    if model is None:
        model = mdp
    else:
        check_model(model, unseen, (mdp.num_states, mdp.num_actions), "of mdp")
        if model.gamma != mdp.gamma:
            raise InvalidInputError(
                f"model must have the discount of mdp, gamma = {mdp.gamma:g}; got "
                f"{model.gamma:g} (use model.replace(gamma=...))"
            )
    if (
        isinstance(q_init, bool)
        or not isinstance(q_init, numbers.Real)
        or not math.isfinite(q_init)
    ):
        raise InvalidInputError(f"q_init must be a finite number; got q_init = {q_init!r}")
    return _Map(mdp, model, pi_b, p, tau, tau_out, form, policy, beta, unseen, float(q_init))


def _solve(F: _Map, V0: np.ndarray, tol: float, max_iter: int) -> tuple[np.ndarray, float, int]:
    """Midpoint-shifted iteration where T(V + c) = TV + γc (greedy, no constant entries), plain
    iteration otherwise."""
    if F.policy == "greedy" and F.unseen != "initial":
        return shifted_fixed_point(F, V0, F.mdp, tol, max_iter, "eiql")
    V, residual = V0, math.inf
    for sweep in range(1, max_iter + 1):
        TV = F(V)
        residual = float(np.max(np.abs(TV - V)))
        if not np.isfinite(residual):
            break
        if residual <= target_residual(F.mdp, V, tol):
            return V, residual, sweep
        V = TV
    hint = (
        "the softmax map need not contract for large beta; lower beta (--beta), raise max_iter "
        "(--max-iter), or use policy='greedy' (--policy greedy)"
        if F.policy == "softmax"
        else "raise max_iter (--max-iter) or loosen tol (--tol)"
    )
    raise SolverError(
        f"eiql did not reach tol = {tol:g} within max_iter = {max_iter} sweeps: residual "
        f"{residual:.3g}; {hint}"
    )


def _finish(F: _Map, V, residual, sweeps, tol, start) -> Solution:
    Q = F.q(V)
    TV, pi = F.apply_q(Q)
    residual = float(np.max(np.abs(TV - V)))
    gamma = F.mdp.gamma
    certificate = contraction_certificate(residual, gamma, tol)
    if F.policy == "greedy":
        certificate["lipschitz"] = gamma
    else:
        L = F.lipschitz_local(V)
        bound = residual / (1.0 - L) if L < 1.0 else math.inf
        certificate.update(lipschitz=L, error_bound=bound, q_error_bound=gamma * bound)
    return Solution(
        algorithm="eiql",
        V=V,
        Q=Q,
        policy=pi,
        objective=float(F.mdp.nu0 @ V),
        certificate=certificate,
        solver="numpy",
        status="optimal",
        iterations=sweeps,
        time_s=time.perf_counter() - start,
        extras={
            "support": F.support,
            "p": F.p,
            "tau": F.tau,
            "tau_out": F.tau_out,
            "form": F.form,
            "policy": F.policy,
            "unseen": F.unseen,
        },
    )


# --------------------------------------------------------------------------------------------
# Theorem 4.1
# --------------------------------------------------------------------------------------------


@dataclasses.dataclass(frozen=True, eq=False)
class Theorem41Check:
    r"""The outcome of :func:`theorem_4_1` on one instance.

    Attributes
    ----------
    p_max : float
        The largest :math:`p` (to ``p_tol``) with :math:`V_p \le V^*_{\mathrm{supp}}` at every
        state; 1.0 if it holds on all of [0, 1]. The theorem's claim (an :math:`\epsilon > 0`
        exists) is true on the instance iff ``p_max > 0``.
    p_fail : float or None
        The smallest checked :math:`p` where the bound fails (``p_max < p_fail <= p_max +
        p_tol``), or None if it never fails.
    lhs : ndarray, shape (S,)
        :math:`V_{\tau,\tau'}` at ``p_max``, the left side.
    rhs : ndarray, shape (S,)
        :math:`\max_{a:\pi_b(a|s)>0} Q^*(s,a) = V^*_{\mathrm{supp}}(s)`, the right side.
    Q_star_support : ndarray, shape (S, A)
        :math:`Q^*_{\mathrm{supp}} = r + \gamma P V^*_{\mathrm{supp}}` on every pair.
    lhs_fail : ndarray or None
        :math:`V_{\tau,\tau'}` at ``p_fail``.
    worst_state : int or None
        The state with the largest violation at ``p_fail``.
    slack : float
        The comparison's allowance: the certified error bounds of both sides.
    """

    p_max: float
    p_fail: float | None
    lhs: np.ndarray
    rhs: np.ndarray
    Q_star_support: np.ndarray
    lhs_fail: np.ndarray | None
    worst_state: int | None
    slack: float

    @property
    def holds(self) -> bool:
        """Whether the theorem's claim holds on this instance: some p > 0 keeps the bound."""
        return self.p_max > 0.0


def theorem_4_1(
    mdp: TabularMDP,
    pi_b: np.ndarray,
    *,
    tau: float = 0.9,
    tau_out: float | None = None,
    form: str = "paper",
    policy: str = "greedy",
    beta: float = 1.0,
    unseen: str = "model",
    model: TabularMDP | None = None,
    q_init: float = 0.0,
    grid: int = 20,
    p_tol: float = 1e-9,
    tol: float = 1e-11,
    max_iter: int = 100_000,
) -> Theorem41Check:
    r"""Check Theorem 4.1 on an instance: the largest :math:`p` with :math:`V_{\tau,\tau'} \le
    V^*_{\mathrm{supp}}` everywhere.

    The check at one :math:`p` solves EIQL exactly (:func:`eiql`, certified to ``tol``) and
    compares it state by state with :math:`V^*_{\mathrm{supp}}`
    (:func:`exactrl.iql.support_optimal`, policy iteration), allowing the two certified error
    bounds (``slack``). :math:`p` is scanned on ``grid`` equal steps of [0, 1] up to the first
    failure, then bisected to ``p_tol``. With a greedy :math:`\pi` the fixed point is
    non-decreasing in :math:`p` (module docstring), so the good set is :math:`[0, p_{\max}]` and
    this finds :math:`p_{\max}`; with a softmax it finds the first crossing at the grid's
    resolution.

    Parameters
    ----------
    mdp, pi_b, tau, tau_out, form, policy, beta, unseen, model, q_init
        As :func:`eiql`; ``form="paper"`` by default, the form the theorem states.
    grid : int
        Scan steps on [0, 1].
    p_tol : float
        Width of the final bisection interval.
    tol, max_iter
        Passed to each solve.

    Returns
    -------
    Theorem41Check

    Examples
    --------
    One state with two seen actions paying 1 and 0 and an unseen one paying 1.5, each ending the
    episode (γ irrelevant). IQL's τ = 0.7 gives 0.7, the bound is 1, and the paper form is
    :math:`0.7(1-p) + 1.5p \le 1` iff :math:`p \le 3/8`:

    >>> P = np.zeros((2, 3, 2)); P[:, :, 1] = 1.0
    >>> mdp = TabularMDP(P=P, r=[[1.0, 0.0, 1.5], [0.0, 0.0, 0.0]], gamma=0.9, nu0=[1.0, 0.0])
    >>> pi_b = np.array([[0.5, 0.5, 0.0], [1.0, 0.0, 0.0]])
    >>> check = theorem_4_1(mdp, pi_b, tau=0.7)
    >>> round(check.p_max, 8), check.holds, round(float(check.rhs[0]), 12)
    (0.375, True, 1.0)
    """
    F = _make_map(
        mdp, pi_b, 0.0, tau, tau_out, form, policy, beta, unseen, model, q_init, name="eiql"
    )
    grid = dp._check_count("grid", grid)
    if isinstance(p_tol, bool) or not isinstance(p_tol, numbers.Real) or not 0.0 < p_tol < 1.0:
        raise InvalidInputError(f"p_tol must be a number in (0, 1); got p_tol = {p_tol!r}")
    tol = dp._check_tol(tol)
    max_iter = dp._check_count("max_iter", max_iter)
    star = support_optimal(mdp, F.pi_b, tol=tol)
    rhs = star.V
    rhs_bound = star.certificate["error_bound"]
    scale = float(np.max(np.abs(rhs), initial=0.0)) + float(
        np.max(np.abs(mdp.finite_r), initial=0.0)
    )

    cache: dict[float, tuple[np.ndarray, float]] = {}

    def solve(p: float) -> tuple[np.ndarray, float]:
        if p not in cache:
            G = dataclasses.replace(F, p=p)
            V, residual, _ = _solve(G, rhs.copy(), tol, max_iter)
            residual = float(np.max(np.abs(G(V) - V)))
            cache[p] = (V, residual / (1.0 - mdp.gamma))
        return cache[p]

    def slack_of(bound: float) -> float:
        return bound + rhs_bound + 1e3 * np.finfo(np.float64).eps * scale

    def holds(p: float) -> bool:
        V, bound = solve(p)
        return bool(np.all(V - rhs <= slack_of(bound)))

    good, bad = 0.0, None
    for p in np.linspace(0.0, 1.0, grid + 1):
        if holds(float(p)):
            good = float(p)
        else:
            bad = float(p)
            break
    if bad is not None:
        while bad - good > p_tol:
            mid = 0.5 * (good + bad)
            if holds(mid):
                good = mid
            else:
                bad = mid
    V_good, bound_good = solve(good)
    lhs_fail = worst = None
    if bad is not None:
        lhs_fail = solve(bad)[0]
        worst = int(np.argmax(lhs_fail - rhs))
    return Theorem41Check(
        p_max=good,
        p_fail=bad,
        lhs=V_good,
        rhs=rhs,
        Q_star_support=star.Q,
        lhs_fail=lhs_fail,
        worst_state=worst,
        slack=slack_of(bound_good),
    )


# --------------------------------------------------------------------------------------------
# §4.3: variances of the two value-loss estimators
# --------------------------------------------------------------------------------------------


@dataclasses.dataclass(frozen=True)
class ValueLossVariances:
    r"""Closed-form moments of the one-sample value-loss estimators of EIQL §4.3.

    ``mean_in, mean_out`` (:math:`\mu_1, \mu_2`), ``var_in, var_out``, ``cov`` of
    :math:`(X_1, X_2)`; ``var_weighted`` :math:`= \operatorname{Var}[(1-p)X_1 + pX_2]`,
    ``var_sampled`` :math:`= \operatorname{Var}[(1-B)X_1 + BX_2]`, ``gap`` = their difference,
    ``mean_squared_difference`` :math:`= \mathbb E[(X_1 - X_2)^2]` (so ``gap`` equals
    :math:`p(1-p)` times it), ``mean`` the common mean, ``p``.
    """

    p: float
    mean: float
    mean_in: float
    mean_out: float
    var_in: float
    var_out: float
    cov: float
    var_weighted: float
    var_sampled: float
    gap: float
    mean_squared_difference: float


def value_loss_variances(
    Q: np.ndarray,
    V: np.ndarray,
    d: np.ndarray,
    pi_b: np.ndarray,
    pi: np.ndarray,
    *,
    p: float,
    tau: float,
    tau_out: float | None = None,
    quantity: str = "loss",
) -> ValueLossVariances:
    r"""Variances of the Bernoulli-sampled and the weighted one-sample value losses, in closed form.

    One sample draws :math:`s \sim d`, :math:`a \sim \pi_b(\cdot|s)` and :math:`a' \sim
    \pi(\cdot|s)` independently given :math:`s`, and :math:`B \sim \mathrm{Bernoulli}(p)`
    independently of all; :math:`X_1 = f_\tau(Q(s,a) - V(s))`, :math:`X_2 = f_{\tau'}(Q(s,a') -
    V(s))` with :math:`f = L_2` (``quantity="loss"``, the paper's §4.3) or its derivative in
    :math:`V(s)`, :math:`-2|\tau - 1\{u<0\}|u` (``"gradient"``, what an SGD step sees). Every
    moment is an exact sum over :math:`(s, a, a', B)`; the variances are computed from the joint
    distribution directly, not from the identity
    :math:`\operatorname{Var}Y_2 - \operatorname{Var}Y_1 = p(1-p)\mathbb E[(X_1 - X_2)^2]`
    (module docstring), which the tests check against them.

    What it says about the paper: ``gap >= 0`` always, so sampling the Bernoulli never lowers
    the variance relative to weighting the two terms by :math:`1-p` and :math:`p`; §4.3
    concludes the opposite.

    Parameters
    ----------
    Q : ndarray, shape (S, A)
        Finite where ``pi_b`` or ``pi`` is positive.
    V : ndarray, shape (S,)
    d : ndarray, shape (S,)
        State distribution of the samples (e.g. the dataset's).
    pi_b, pi : ndarray, shape (S, A)
        In-sample and out-of-sample action distributions.
    p : float
        In [0, 1].
    tau, tau_out : float
        Levels (``tau_out=None`` uses ``tau``).
    quantity : {"loss", "gradient"}

    Returns
    -------
    ValueLossVariances

    Examples
    --------
    One state, τ = 1/2 (so :math:`L_2 = u^2/2`): :math:`X_1 \in \{0, 1/2\}` equally likely and
    :math:`X_2 = 1`; :math:`\mathbb E(X_1 - X_2)^2 = (1 + 1/4)/2 = 5/8`, so at :math:`p = 1/2` the
    gap is :math:`\tfrac14 \cdot \tfrac58`.

    >>> r = value_loss_variances(np.array([[0.0, 1.0, np.sqrt(2.0)]]), np.zeros(1), np.ones(1),
    ...     np.array([[0.5, 0.5, 0.0]]), np.array([[0.0, 0.0, 1.0]]), p=0.5, tau=0.5)
    >>> round(r.var_sampled - r.var_weighted, 12), round(0.25 * r.mean_squared_difference, 12)
    (0.15625, 0.15625)
    """
    tau = check_level(tau, "tau")
    tau_out = tau if tau_out is None else check_level(tau_out, "tau_out")
    p = _check_probability(p)
    quantity = _check_choice("quantity", quantity, ("loss", "gradient"))
    Q = np.asarray(Q, dtype=np.float64)
    S, A = Q.shape if Q.ndim == 2 else (0, 0)
    arrays = {"V": (V, (S,)), "d": (d, (S,)), "pi_b": (pi_b, (S, A)), "pi": (pi, (S, A))}
    checked = {}
    for name, (value, shape) in arrays.items():
        value = np.asarray(value, dtype=np.float64)
        if Q.ndim != 2 or value.shape != shape:
            raise InvalidInputError(
                f"{name} must have shape {shape} to match Q of shape (S, A); got {value.shape}"
            )
        checked[name] = value
    V, d, pi_b, pi = checked["V"], checked["d"], checked["pi_b"], checked["pi"]
    for name, dist in (("d", d[None, :]), ("pi_b", pi_b), ("pi", pi)):
        if np.any(~(dist >= 0.0)) or np.any(np.abs(dist.sum(axis=1) - 1.0) > dp.POLICY_ATOL):
            raise InvalidInputError(
                f"{name} must be nonnegative with rows summing to 1; normalize it"
            )
    u = Q - V[:, None]

    def f(level):
        weight = np.where(u < 0.0, 1.0 - level, level)
        values = weight * u * u if quantity == "loss" else -2.0 * weight * u
        return values

    X1 = np.where(pi_b > 0.0, f(tau), 0.0)
    X2 = np.where(pi > 0.0, f(tau_out), 0.0)
    # The joint law of (s, a, a'): d(s) pi_b(a|s) pi(a'|s).
    joint = d[:, None, None] * pi_b[:, :, None] * pi[:, None, :]
    x1 = X1[:, :, None]
    x2 = X2[:, None, :]
    mean_in = float(np.sum(joint * x1))
    mean_out = float(np.sum(joint * x2))
    var_in = float(np.sum(joint * (x1 - mean_in) ** 2))
    var_out = float(np.sum(joint * (x2 - mean_out) ** 2))
    cov = float(np.sum(joint * (x1 - mean_in) * (x2 - mean_out)))
    mean = (1.0 - p) * mean_in + p * mean_out
    weighted = (1.0 - p) * x1 + p * x2
    var_weighted = float(np.sum(joint * (weighted - mean) ** 2))
    # B = 0 with probability 1 - p (the in-sample term), B = 1 with probability p.
    var_sampled = float(
        (1.0 - p) * np.sum(joint * (x1 - mean) ** 2) + p * np.sum(joint * (x2 - mean) ** 2)
    )
    msd = float(np.sum(joint * (x1 - x2) ** 2))
    return ValueLossVariances(
        p=p,
        mean=mean,
        mean_in=mean_in,
        mean_out=mean_out,
        var_in=var_in,
        var_out=var_out,
        cov=cov,
        var_weighted=var_weighted,
        var_sampled=var_sampled,
        gap=var_sampled - var_weighted,
        mean_squared_difference=msd,
    )


# --------------------------------------------------------------------------------------------
# checks
# --------------------------------------------------------------------------------------------


def _check_probability(p) -> float:
    if isinstance(p, bool) or not isinstance(p, numbers.Real) or not (0.0 <= p <= 1.0):
        raise InvalidInputError(
            f"p (the probability of the out-of-sample term) must be a number in [0, 1]; got "
            f"p = {p!r}"
        )
    return float(p)


def _check_choice(name: str, value, choices: tuple[str, ...]) -> str:
    if not isinstance(value, str) or value not in choices:
        raise InvalidInputError(
            f"{name} must be one of {', '.join(map(repr, choices))}; got {name} = {value!r}"
        )
    return value
