r"""Q-REPS (logistic Q-learning): the logistic Bellman error minimized exactly with L-BFGS.

The primal step
---------------
Bas-Serrano, Curi, Krause & Neu (2021) regularize the occupancy-measure LP with two relative
entropies and relax its constraints to features (``validating-logistic-q-learning.txt`` §III):

.. math::

    \max_{p,\, d \ge 0}\ \langle p, r\rangle - \frac1\eta D(p\,\|\,p_0)
    - \frac1\alpha H(d\,\|\,\pi_0)
    \quad\text{s.t.}\quad E^\top d = \gamma P^\top p + (1-\gamma)\nu_0,\quad
    \phi^\top d = \phi^\top p,\quad \textstyle\sum p = 1,

with :math:`H(d\|\pi_0) = \sum_{s,a} d(s,a) \log(\pi_d(a|s)/\pi_0(a|s))` the conditional relative
entropy. With tabular :math:`\phi` the second constraint is :math:`d = p`, so :math:`p` is an
occupancy measure and the step is one mirror-descent step on the LP.

The dual: the logistic Bellman error
------------------------------------
With :math:`Q_\theta = \phi\theta` and

.. math::

    V_\theta(s) = \frac1\alpha \log \sum_a \pi_0(a|s)\, e^{\alpha Q_\theta(s,a)},\qquad
    \Delta_\theta = r + \gamma P V_\theta - Q_\theta,

the dual of the step is the convex function (DESIGN.md)

.. math::

    G(\theta) = \frac1\eta \log \sum_{s,a} p_0(s,a)\, e^{\eta\Delta_\theta(s,a)}
                + (1-\gamma)\langle\nu_0, V_\theta\rangle .

Its gradient (derived here; the papers leave it implicit). Write
:math:`p_\theta = \operatorname{softmax}(\log p_0 + \eta\Delta_\theta)` and
:math:`\pi_\theta = \pi_0 e^{\alpha(Q_\theta - V_\theta)}`, so
:math:`\partial V_\theta(s)/\partial Q(s,a) = \pi_\theta(a|s)`. Then

.. math::

    \frac{\partial G}{\partial Q(s,a)}
    = \pi_\theta(a|s)\,\big[\gamma (P^\top p_\theta)(s) + (1-\gamma)\nu_0(s)\big] - p_\theta(s,a)
    = d_\theta(s,a) - p_\theta(s,a),
    \qquad \nabla_\theta G = \phi^\top (d_\theta - p_\theta).

So :math:`d_\theta` (the flow that :math:`p_\theta` sends on, spread by :math:`\pi_\theta`) is the
"demand" and :math:`p_\theta` the "supply"; at the minimizer :math:`\phi^\top d = \phi^\top p`,
and with tabular features :math:`p^* = d^*` is the occupancy measure of :math:`\pi^*`. Because
rarely visited pairs make :math:`d - p` tiny long before Q is right, stationarity is certified by
the **flow residual** :math:`\max |\log d_\theta - \log p_\theta|` on the support (DESIGN.md),
computed in log space (:class:`~exactrl._duals.LogKernel`).

Duality gap (derived). Put :math:`\log p_\theta = \log p_0 + \eta\Delta - \operatorname{lse}` and
:math:`\log(\pi_\theta/\pi_0) = \alpha(Q - V)` into the primal objective at
:math:`(p_\theta, d_\theta)`:

.. math::

    \langle p, r\rangle - \tfrac1\eta D(p\|p_0) - \tfrac1\alpha H(d\|\pi_0)
    = G(\theta) - \langle \nabla_\theta G, \theta\rangle,

so the gap is :math:`\theta^\top\nabla G`, zero at the minimizer (where :math:`d_\theta` is also
primal feasible); the certificate reports it computed from the primal objective directly.

Gauge and γ = 1
---------------
:math:`G` is flat along :math:`Q + c`. For γ < 1 the solver fixes :math:`\sum p_0 e^{\eta\Delta}
= 1`, so :math:`G^* = (1-\gamma)\langle\nu_0, V^*\rangle`. For γ = 1 (average reward: the
:math:`(1-\gamma)\nu_0` term drops, :math:`\sum p = 1` is the normalization of the log-sum-exp) it
fixes :math:`\langle\nu_0, V\rangle = 0` and :math:`G^* = \frac1\eta\operatorname{lse}` is the
regularized average reward.

Tabular steps with γ < 1: Newton on 2 unknowns per state
---------------------------------------------------------
With tabular features the stationarity conditions can be reduced to the states (derived here;
used by :func:`qreps_step` as its primary route). Write :math:`q = r + \gamma P V`,
:math:`\mu = \gamma P^\top p + (1-\gamma)\nu_0` (the demand), :math:`\ell = \log\mu`,
:math:`b = \log p_0 - \log\pi_0` and :math:`\kappa = \eta\alpha/(\eta+\alpha)`. At the gauge
:math:`\operatorname{lse} = 0` a stationary point has :math:`\log p = \log p_0 + \eta(q - Q)`,
:math:`\log\pi = \log\pi_0 + \alpha(Q - V)` and :math:`p = d = \pi\mu`, i.e.
:math:`\log p_0 + \eta(q - Q) = \log\pi_0 + \alpha(Q - V) + \ell`. Solved for Q:

.. math::

    Q = \frac{b + \eta q + \alpha V - \ell}{\eta + \alpha},\qquad
    \alpha(Q - V) = \kappa\Big(\frac b\eta + q - \frac\ell\eta - V\Big).

Normalizing :math:`\pi` (:math:`\sum_a \pi = 1`) gives a soft Bellman equation, and the demand
its flow equation, both per state:

.. math::

    \text{(E1)}\quad V(s) = -\frac{\ell(s)}\eta + \frac1\kappa\log\sum_a w_0(s,a)\,
        e^{\kappa q(s,a)},\qquad
    \text{(E2)}\quad \ell(s) = \log\Big(\gamma\sum_{s',a'} P(s|s',a')\,\pi(a'|s')\,
        e^{\ell(s')} + (1-\gamma)\nu_0(s)\Big),

with :math:`\log w_0 = \log\pi_0 + \kappa b/\eta = (\eta\log\pi_0 + \alpha\log p_0)/(\eta+\alpha)`
(a geometric mean of the two references: a pair with :math:`p_0 = 0` or :math:`\pi_0 = 0` drops
out, and no :math:`\infty - \infty` arises) and :math:`\pi(\cdot|s) =
\operatorname{softmax}(\log w_0 + \kappa q)(s, \cdot)`, in which :math:`\ell` cancels.
Conversely, let :math:`(V, \ell)` solve (E1)-(E2) and define Q by the formula above. Then
:math:`\alpha(Q - V) = \log\pi - \log\pi_0` with :math:`\sum_a\pi = 1`, so
:math:`V_Q = V`; :math:`\log p_0 + \eta\Delta_Q = \log\pi + \ell`; and summing (E2) over s gives
:math:`\sum\mu = \gamma\sum\mu + (1-\gamma)`, i.e. :math:`\sum\mu = 1`, so
:math:`\operatorname{lse}(\log p_0 + \eta\Delta_Q) = 0` and :math:`p_Q = \pi\mu = d_Q`: Q is the
gauge-fixed minimizer and :math:`G^* = (1-\gamma)\langle\nu_0, V\rangle`. The unknowns live on the
demanded states :math:`\mathcal D` (a start state, or a successor of a pair with :math:`p_0`
mass); elsewhere :math:`\mu = 0` and G does not depend on Q (nor on V), and the step keeps
``theta0`` there.

Interpretation: for :math:`p = \pi\mu`, :math:`D(p\|p_0) = \sum_s\mu\log\mu +
\mathbb E_\mu D(\pi\|\pi_0) - \langle p, b\rangle` and :math:`1/\eta + 1/\alpha = 1/\kappa`, so
with :math:`d = p` the step maximizes :math:`\langle p, r + b/\eta\rangle -
\frac1\eta\sum_s\mu\log\mu - \frac1\kappa\,\mathbb E_\mu D(\pi\|\pi_0)`: an entropy-regularized MDP
at temperature :math:`1/\kappa` with a state-occupancy bonus :math:`-\frac1\eta\log\mu`. (E1) is
its soft Bellman equation and (E2) the flow of its policy.

The system has 2|D| unknowns instead of S·A, and its Jacobian couples a state only to its
predecessors, its successors and the states it shares a predecessor with (:func:`_reduced_newton`
derives it and its Schur complement in V: one sparse LU of a state-by-state matrix per Newton
step; on a 10^5-state maze about 10 nonzeros per row against about 150 per row of the
(S·A)-square Hessian). Both equations are solved in
log space, so flows of :math:`e^{-5000}` are resolved like any other. The answer is certified
exactly as the L-BFGS route's: by the flow residual of Q computed from G's own definitions
(``_LBE.parts`` and :func:`_flow_residual`), not from (E1)-(E2). Where the route does not
apply (features, γ = 1, or :math:`p_0` mass that no flow can meet) or fails to certify,
:func:`qreps_step` falls back to L-BFGS.

When the dual has no minimizer
------------------------------
With tabular features, a pair :math:`(s,a)` with :math:`\pi_0(a|s) > 0` and :math:`p_0(s,a) = 0`
at a state the flow reaches (:math:`\nu_0(s) > 0`, or a supported pair moves there) has
:math:`\partial G/\partial Q(s,a) = d_\theta(s,a) > 0` for every θ: the infimum is approached
only as :math:`Q(s,a) \to -\infty`, and if the state has no :math:`p_0` mass at all :math:`G`
decreases without bound (the primal is infeasible). :func:`qreps_step` raises
:class:`~exactrl.errors.InvalidInputError` for this *before* solving, since it is a property of
the input (give ``p0`` mass there or set :math:`\pi_0(a|s) = 0`); with other features an L-BFGS
run that cannot converge raises :class:`~exactrl.errors.SolverError`.

The iterated algorithm
----------------------
:func:`qreps` starts from :math:`\pi_0` (uniform) and its occupancy :math:`p_0` and repeats the
step with :math:`\pi_0 \leftarrow \pi_k,\ p_0 \leftarrow p_k`. Exact tabular steps are the proximal
point method for the LP in the Bregman divergence :math:`D/\eta + H/\alpha`, so
:math:`J(\pi_k)` never decreases and

.. math::

    \langle p^\star - p_K, r\rangle \le \frac{D(p^\star\|p_0)/\eta + H(p^\star\|p_0)/\alpha}{K}

(Bas-Serrano et al. 2021, Thm. 1, with exact updates; :math:`p^\star` an optimal occupancy).

References
----------
J. Bas-Serrano, S. Curi, A. Krause, G. Neu, "Logistic Q-learning", AISTATS 2021, eqs. (5)-(8).
``validating-logistic-q-learning.txt`` §III.
"""

from __future__ import annotations

import time
from collections.abc import Callable

import numpy as np
import scipy.sparse as sp

from exactrl import dp
from exactrl._duals import (
    NEWTON_MAX_STEPS,
    NEWTON_START_TOL,
    NEWTON_TOL,
    DualStep,
    FlowSupport,
    LogKernel,
    check_iterations,
    check_log_distribution,
    check_log_policy,
    check_policy0,
    check_reference_support,
    convergence,
    default_log_pi0,
    demanded_states,
    gauge_direction,
    kl_divergence,
    log_occupancy,
    minimize_dual,
    newton_polish,
    optimal_reference,
    policy_from_log,
    row_log_softmax,
    safe_log,
    segment_logsumexp,
    softmax_weights,
    sparse_lu,
)
from exactrl.errors import InvalidInputError, SolverError
from exactrl.features import check_phi, is_identity
from exactrl.mdp import TabularMDP
from exactrl.solution import Solution

__all__ = [
    "DEFAULT_ALPHA",
    "DEFAULT_ETA",
    "DEFAULT_ITERATIONS",
    "FLOW_TOL",
    "logistic_bellman_error",
    "qreps",
    "qreps_step",
]

#: Default temperatures and number of steps of :func:`qreps`, chosen on NChain (gamma 0.99): see
#: the docstring of :func:`qreps` for the measurement.
DEFAULT_ETA = 10.0
DEFAULT_ALPHA = 10.0
DEFAULT_ITERATIONS = 20

#: Stopping rule in log space, tabular features: :math:`\max|\log d_\theta - \log p_\theta|` at
#: most this (a relative error of 1e-7 in every pair's flow; float64 resolves G to ~1e-16, which
#: limits the flow of pairs with mass below ~1e-9 to about this accuracy).
FLOW_TOL = 1e-7

#: On the L-BFGS route, steps with at most this many parameters are polished by Newton's method
#: after L-BFGS-B (one sparse LU of the (S·A)-square Jacobian per step, ~150 nonzeros per row on
#: mazes); larger ones keep the L-BFGS-B answer. Tabular steps with γ < 1 take the reduced Newton
#: route first, which has no such limit.
POLISH_MAX_VARIABLES = 50_000

#: Halvings of the temperatures tried by the continuation when a step fails to certify.
CONTINUATION_STEPS = 6

#: Up to this many pairs the log-space Newton step is a dense least-squares solve.
DENSE_NEWTON_MAX = 1500


#: Which way :func:`qreps_step` solves a step: ``"auto"`` (the reduced Newton route where it
#: applies, tabular with γ < 1, and L-BFGS where it does not or fails), ``"newton"`` (that
#: route only; a failure raises) or ``"lbfgs"`` (L-BFGS-B + log-space Newton polish only).
ROUTES = ("auto", "newton", "lbfgs")


class _LBE:
    """The logistic Bellman error of one step, with every intermediate kept for the certificate."""

    def __init__(self, mdp, phi, log_p0, log_pi0, eta, alpha):
        S, A = mdp.num_states, mdp.num_actions
        self.mdp, self.S, self.A = mdp, S, A
        self.phi = None if phi is None or is_identity(phi) else phi
        self.log_p0 = log_p0.reshape(S * A)
        self.log_pi0 = log_pi0
        self.eta, self.alpha = float(eta), float(alpha)
        self.gamma = mdp.gamma
        self.nu_term = (1.0 - mdp.gamma) * mdp.nu0
        self.m = S * A if self.phi is None else self.phi.shape[1]

    def Q(self, theta: np.ndarray) -> np.ndarray:
        flat = theta if self.phi is None else self.phi @ theta
        return np.asarray(flat, dtype=np.float64).reshape(self.S, self.A)

    def parts(self, theta: np.ndarray) -> dict:
        Q = self.Q(theta)
        z = self.log_pi0 + self.alpha * Q  # -inf where pi0 = 0
        L, log_pi = row_log_softmax(z)  # log_pi accurate for any alpha (not z - alpha V)
        V = L / self.alpha
        Delta = self.mdp.r + self.gamma * (self.mdp.P @ V).reshape(self.S, self.A) - Q
        logits = self.log_p0 + self.eta * Delta.ravel()
        p, lse = softmax_weights(logits)
        demand = self.nu_term.copy()
        if self.gamma > 0.0:
            demand += self.gamma * (self.mdp.P.T @ p)
        d = np.exp(log_pi) * demand[:, None]
        return {
            "Q": Q,
            "V": V,
            "log_pi": log_pi,
            "Delta": Delta,
            "logits": logits,
            "p": p,
            "lse": lse,
            "demand": demand,
            "d": d,
        }

    def __call__(self, theta: np.ndarray) -> tuple[float, np.ndarray]:
        parts = self.parts(theta)
        value = parts["lse"] / self.eta + float(self.nu_term @ parts["V"])
        grad_Q = (parts["d"].ravel() - parts["p"]).astype(np.float64)
        grad = grad_Q if self.phi is None else np.asarray(self.phi.T @ grad_Q).ravel()
        return value, grad


def _prepare(mdp, phi, log_p0, log_pi0, eta, alpha):
    """Validate and default the inputs of a step; returns (phi, log_p0 (S, A), log_pi0)."""
    S, A = mdp.num_states, mdp.num_actions
    for name, value in (("eta", eta), ("alpha", alpha)):
        if not (isinstance(value, int | float | np.floating | np.integer)) or not (
            np.isfinite(value) and value > 0
        ):
            raise InvalidInputError(
                f"{name} must be a positive finite number (an inverse temperature); got {value!r}"
            )
    phi = None if phi is None else check_phi(phi, mdp)
    if log_pi0 is None:
        log_pi0 = default_log_pi0(mdp)
    else:
        log_pi0 = check_log_policy("log_pi0", log_pi0, S, A)
        check_reference_support(mdp, log_pi0, "log_pi0")
    if log_p0 is None:
        log_p0 = log_occupancy(mdp, np.exp(log_pi0))
    else:
        log_p0 = np.asarray(log_p0, dtype=np.float64)
        if log_p0.shape == (S * A,):
            log_p0 = log_p0.reshape(S, A)
        log_p0 = check_log_distribution("log_p0", log_p0, (S, A))
        check_reference_support(mdp, log_p0, "log_p0")
    return phi, log_p0, log_pi0


def _check_support(mdp: TabularMDP, log_p0: np.ndarray, log_pi0: np.ndarray) -> None:
    """Tabular features: raise when p0 misses a pair the flow demands (see the module docstring)."""
    supported = np.isfinite(log_p0)
    demand = demanded_states(mdp, supported.ravel())
    bad = demand[:, None] & np.isfinite(log_pi0) & ~supported
    if not bad.any():
        return
    s, a = (int(i) for i in np.argwhere(bad)[0])
    count = int(bad.sum())
    why = (
        "it is a start state"
        if mdp.gamma < 1 and mdp.nu0[s] > 0
        else "a supported pair leads there"
    )
    if not supported[s].any():
        consequence = (
            "state s has no p0 mass at all, so the logistic Bellman error decreases without bound "
            "(the primal step is infeasible)"
        )
    else:
        consequence = (
            "the gradient in Q(s, a) stays positive, so the minimum is reached only as "
            "Q(s, a) -> -inf (no minimizer)"
        )
    raise InvalidInputError(
        f"Q-REPS needs p0(s, a) > 0 wherever pi0(a|s) > 0 at a state the flow reaches; "
        f"violated at {count} pair(s), first (s, a) = ({s}, {a}) ({why}): {consequence}. Give p0 "
        "mass there (the occupancy measure of a policy that plays a in s), or set pi0(a|s) = 0"
    )


def logistic_bellman_error(
    theta: np.ndarray,
    mdp: TabularMDP,
    *,
    phi: sp.csr_matrix | np.ndarray | None,
    log_p0: np.ndarray,
    log_pi0: np.ndarray,
    eta: float,
    alpha: float,
) -> tuple[float, np.ndarray]:
    r"""The logistic Bellman error :math:`G(\theta)` and its gradient (see the module docstring).

    .. math::

        G(\theta) = \frac1\eta \log \sum_{s,a} p_0(s,a)\, e^{\eta\Delta_\theta(s,a)}
                    + (1-\gamma)\langle\nu_0, V_\theta\rangle,\qquad
        \nabla G = \phi^\top(d_\theta - p_\theta).

    All sums are taken in log space, so ``log_p0`` and ``log_pi0`` may hold ``-inf`` (no mass)
    and values far below -1000, and ``eta``, ``alpha`` up to 1e3 and beyond do not overflow.
    For ``scipy.optimize.minimize(..., jac=True, method="L-BFGS-B")``.

    Parameters
    ----------
    theta : ndarray, shape (m,)
    mdp : TabularMDP
    phi : sparse or ndarray, shape (S*A, m), or None
        State-action features (``None``: tabular, ``m = S*A``).
    log_p0 : ndarray, shape (S, A) or (S*A,)
        Log of the reference distribution over pairs (sums to 1 in linear space).
    log_pi0 : ndarray, shape (S, A)
        Log of the reference policy.
    eta, alpha : float
        Positive inverse temperatures.

    Returns
    -------
    value : float
    grad : ndarray, shape (m,)

    Examples
    --------
    One state, one action, reward 1, γ = 0.5: :math:`V = Q`, :math:`\Delta = 1 - Q/2`, and
    :math:`G = 1 - Q/2 + Q/2 = 1` for every Q (flat: the gauge).

    >>> mdp = TabularMDP(P=np.ones((1, 1, 1)), r=[[1.0]], gamma=0.5)
    >>> value, grad = logistic_bellman_error(np.array([3.0]), mdp, phi=None,
    ...     log_p0=np.zeros((1, 1)), log_pi0=np.zeros((1, 1)), eta=2.0, alpha=1.0)
    >>> round(value, 12), bool(np.abs(grad).max() < 1e-12)
    (1.0, True)
    """
    S, A = mdp.num_states, mdp.num_actions
    log_p0 = np.asarray(log_p0, dtype=np.float64).reshape(S * A)
    log_pi0 = np.asarray(log_pi0, dtype=np.float64).reshape(S, A)
    if phi is not None and not (sp.issparse(phi) or isinstance(phi, np.ndarray)):
        phi = check_phi(phi, mdp)
    return _LBE(mdp, phi, log_p0, log_pi0, eta, alpha)(np.asarray(theta, dtype=np.float64))


def _hessian(problem: _LBE, parts: dict, w: np.ndarray | None):
    r"""The Hessian of G as ``(B, U, c)`` with :math:`H = B + U \operatorname{diag}(c) U^\top`.

    Derived from :math:`\nabla_Q G = d - p` (module docstring). With
    :math:`\Pi \in \mathbb R^{S\times SA}` holding :math:`\pi_\theta` (the Jacobian of
    :math:`V_\theta`), :math:`M = \gamma P\Pi - I` (the Jacobian of :math:`\Delta`) and
    :math:`D_\pi` block diagonal with blocks :math:`\alpha(\operatorname{diag}\pi(\cdot|s)
    - \pi\pi^\top)`:

    .. math::

        \nabla^2_Q G = \operatorname{diag}(E\,\text{demand})\, D_\pi
        + \eta\, M^\top (\operatorname{diag} p - p p^\top) M,

    symmetric and positive semidefinite (:math:`M^\top = \gamma\,\operatorname{diag}(\pi) E P^\top
    - I` is what the chain rule through the demand gives). For features,
    :math:`\phi^\top(\cdot)\phi`. U holds :math:`\phi^\top M^\top p` (c = -η) and the gauge
    direction w (c = the largest diagonal entry of B).
    """
    S, A, mdp = problem.S, problem.A, problem.mdp
    pi = np.exp(parts["log_pi"])
    SA = S * A
    states = np.repeat(np.arange(S), A)
    Pi = sp.csr_matrix((pi.ravel(), (states, np.arange(SA))), shape=(S, SA))
    M = (problem.gamma * (mdp.P @ Pi) - sp.identity(SA, format="csr")).tocsr()
    p = parts["p"]
    # D_pi * demand, one A x A block per state: alpha * demand(s) * (diag pi - pi pi^T).
    blocks = (
        problem.alpha
        * parts["demand"][:, None, None]
        * (np.einsum("sa,ab->sab", pi, np.eye(A)) - pi[:, :, None] * pi[:, None, :])
    )
    rows = np.repeat(np.arange(SA), A)
    cols = (states[:, None] * A + np.arange(A)[None, :]).ravel()
    D = sp.csr_matrix((blocks.ravel(), (rows, cols)), shape=(SA, SA))
    B = D + problem.eta * (M.T @ sp.diags(p) @ M)
    u = M.T @ p
    if problem.phi is not None:
        phi = sp.csr_matrix(problem.phi)
        B = phi.T @ B @ phi
        u = phi.T @ u
    B = sp.csr_matrix(B)
    columns, c = [np.asarray(u).ravel()], [-problem.eta]
    if w is not None:
        columns.append(w)
        c.append(max(float(np.max(B.diagonal(), initial=0.0)), 1e-300))
    return B, np.stack(columns, axis=1), np.array(c)


def _log_flows(problem: _LBE, parts: dict, kernel: LogKernel):
    """``(log_p, log_demand, log_d)``, flat, all in log space."""
    gamma, mdp = problem.gamma, problem.mdp
    log_p = parts["logits"] - parts["lse"]
    with np.errstate(divide="ignore"):
        log_nu = np.log((1.0 - gamma) * mdp.nu0) if gamma < 1.0 else np.full(problem.S, -np.inf)
        if gamma > 0.0:
            log_demand = np.logaddexp(np.log(gamma) + kernel.transpose_logmatvec(log_p), log_nu)
        else:
            log_demand = log_nu
    log_d = (parts["log_pi"] + log_demand[:, None]).ravel()
    return log_p, log_demand, log_d


def _log_newton(
    problem: _LBE, theta: np.ndarray, kernel: LogKernel, target: float, max_steps: int = 100
) -> tuple[np.ndarray, int]:
    r"""Newton's method on the tabular stationarity equations *in log space*.

    Solves :math:`F(Q) = \log d_Q - \log p_Q = 0` on the support. Unlike the gradient
    :math:`d - p`, F is well scaled for pairs of any mass (a pair with :math:`p = e^{-5000}`, which
    L-BFGS cannot see, has an O(1) residual here). Linearization (derived from the module
    docstring's definitions; :math:`M = \gamma P\Pi - I`):

    .. math::

        \delta\log p = \eta M\delta Q - \mathbf 1\, p^\top\eta M\delta Q,\qquad
        \delta\log\pi = \alpha(I - E\Pi)\,\delta Q,\qquad
        \delta\log\text{demand} = W\,\delta\log p,

    with :math:`W[s,(s',a')] = \gamma P(s|s',a')\,p(s',a')/\text{demand}(s)` (the share of the
    inflow, at most 1, formed in log space). So
    :math:`J = \alpha(I - E\Pi) + (EW - I)\,\eta M + c\,(\eta M^\top p)^\top` with
    :math:`c = E\,(1-\gamma)\nu_0/\text{demand}`: sparse plus rank one (Woodbury). J is singular
    along the gauge :math:`\mathbf 1` (and :math:`p^\top J \approx 0`), so one pair, the heaviest,
    is pinned and its equation dropped. Steps are halved until :math:`\max|F|` decreases.
    """
    import scipy.sparse.linalg as spla

    S, A, mdp = problem.S, problem.A, problem.mdp
    SA = S * A
    active = np.flatnonzero(np.isfinite(problem.log_p0))
    states = np.repeat(np.arange(S), A)
    PT = sp.csr_matrix(mdp.P.T)
    PT_rows = np.repeat(np.arange(S), np.diff(PT.indptr))

    def residual(theta):
        parts = problem.parts(theta)
        log_p, log_demand, log_d = _log_flows(problem, parts, kernel)
        F = log_d[active] - log_p[active]
        bad = ~np.isfinite(F)
        value = float("inf") if bad.any() else float(np.max(np.abs(F), initial=0.0))
        return value, F, parts, log_p, log_demand

    value, F, parts, log_p, log_demand = residual(theta)
    steps = 0
    while value > target and steps < max_steps and np.isfinite(value):
        pi = np.exp(parts["log_pi"])
        p = parts["p"]
        Pi = sp.csr_matrix((pi.ravel(), (states, np.arange(SA))), shape=(S, SA))
        M = (problem.gamma * (mdp.P @ Pi) - sp.identity(SA, format="csr")).tocsr()
        EPi = sp.csr_matrix(
            (
                pi[states].ravel(),
                (
                    (np.arange(SA)[:, None] + 0 * np.arange(A)).ravel(),
                    (states[:, None] * A + np.arange(A)).ravel(),
                ),
            ),
            shape=(SA, SA),
        )
        with np.errstate(divide="ignore", invalid="ignore"):
            w_log = (
                np.log(problem.gamma) + np.log(PT.data) + log_p[PT.indices] - log_demand[PT_rows]
            )
            W_data = np.where(np.isfinite(w_log), np.exp(np.minimum(w_log, 0.0)), 0.0)
            c = np.where(
                log_demand > -np.inf,
                np.exp(np.log((1.0 - problem.gamma) * mdp.nu0) - log_demand)
                if problem.gamma < 1.0
                else 0.0,
                0.0,
            )
        W = sp.csr_matrix((W_data, PT.indices, PT.indptr), shape=(S, SA))
        EW = W[states]
        eye = sp.identity(SA, format="csr")
        Js = problem.alpha * (eye - EPi) + problem.eta * ((EW - eye) @ M)
        ell = problem.eta * (M.T @ p)
        cvec = c[states]
        # Pin the heaviest active pair (the gauge).
        k0 = active[int(np.argmax(p[active]))]
        keep = active[active != k0]
        pos = np.searchsorted(active, keep)
        u, v = cvec[keep], ell[keep]
        if active.size <= DENSE_NEWTON_MAX:
            # Small: least squares on all equations (robust far from the solution too).
            J = Js[active][:, keep].toarray() + np.outer(cvec[active], v)
            delta_keep = np.linalg.lstsq(J, -F, rcond=None)[0]
            pos = np.arange(active.size)
        else:
            # Large: drop the pinned pair's equation (p^T J = 0 at the solution) and solve the
            # square sparse-plus-rank-one system by Woodbury.
            J = Js[keep][:, keep].tocsc()
            try:
                lu = spla.splu(J)
            except RuntimeError:
                break
            x = lu.solve(-F[pos])
            y = lu.solve(u)
            denominator = 1.0 + v @ y
            if denominator == 0.0 or not np.isfinite(denominator):
                break
            delta_keep = x - y * (v @ x) / denominator
        if not np.all(np.isfinite(delta_keep)):
            break
        delta = np.zeros(SA)
        delta[keep] = delta_keep
        # Newton's direction descends on the squared residual of the kept equations.
        merit = float(F[pos] @ F[pos])
        for _ in range(40):
            candidate = theta + delta
            new = residual(candidate)
            F_new = new[1][pos]
            if np.all(np.isfinite(F_new)) and float(F_new @ F_new) < merit:
                break
            delta = delta / 2
        else:
            break
        theta = candidate
        value, F, parts, log_p, log_demand = new
        steps += 1
    return theta, steps


class _Reduced(FlowSupport):
    r"""The reduced stationarity equations of a tabular step with γ < 1 (module docstring).

    Unknowns :math:`x = (V, \ell)` on the demanded states :math:`\mathcal D`; the pairs are the
    supported ones, :math:`\mathcal K = \{(s,a): p_0(s,a) > 0\}`, sorted by state (each
    demanded state has at least one: :func:`_check_support`). With
    :math:`q = r + \gamma P V` on :math:`\mathcal K`, :math:`z = \log w_0 + \kappa q` and
    :math:`L(s) = \log\sum_a e^{z(s,a)}`:

    .. math::

        F_1 = V + \ell/\eta - L/\kappa,\qquad
        F_2 = \ell - \log\big(\gamma P^\top(\pi e^{\ell}) + (1-\gamma)\nu_0\big),\qquad
        \log\pi = z - L,

    all in log space (the inflow is a segment log-sum-exp, :class:`~exactrl._duals.LogKernel`),
    so states of mass :math:`e^{-5000}` are resolved like any other.
    """

    def __init__(self, mdp: TabularMDP, log_p0, log_pi0, eta: float, alpha: float) -> None:
        super().__init__(mdp, log_p0)
        if self.applicable and not np.all(np.isfinite(log_pi0[np.isfinite(log_p0)])):
            self.applicable = False  # p0 mass where pi0 has none: Q -> +inf there, no minimizer
        if not self.applicable:
            return  # the L-BFGS route reports why
        self.S, self.A = mdp.num_states, mdp.num_actions
        self.eta, self.alpha = eta, alpha
        self.kappa = eta * alpha / (eta + alpha)
        log_p0_k = log_p0.ravel()[self.pairs]
        log_pi0_k = log_pi0.ravel()[self.pairs]
        self.b = log_p0_k - log_pi0_k
        self.log_w0 = (eta * log_pi0_k + alpha * log_p0_k) / (eta + alpha)

    def residual(self, V: np.ndarray, ell: np.ndarray):
        """``(F1, F2, aux)`` with aux = (q, log_pi, log_flow, log_inflow) for the Jacobian."""
        q = self.r + self.gamma * (self.P @ V) if self.gamma > 0.0 else self.r
        z = self.log_w0 + self.kappa * q
        L = segment_logsumexp(z, self.starts)
        F1 = V + ell / self.eta - L / self.kappa
        log_pi = z - L[self.at]
        log_flow = log_pi + ell[self.at]
        if self.gamma > 0.0:
            log_in = np.logaddexp(
                self.log_gamma + self.kernel.transpose_logmatvec(log_flow), self.log_nu
            )
        else:
            log_in = self.log_nu
        return F1, ell - log_in, (q, log_pi, log_flow, log_in)

    def policy_matrix(self, log_pi: np.ndarray) -> sp.csr_matrix:
        r""":math:`\Pi P` (n, n): row s is :math:`\sum_a \pi(a|s) P(\cdot|s,a)`."""
        K = self.pairs.size
        Pi = sp.csr_matrix((np.exp(log_pi), (self.at, np.arange(K))), shape=(self.n, K))
        return sp.csr_matrix(Pi @ self.P)

    def schur(self, aux) -> tuple[sp.csc_matrix, sp.csr_matrix, sp.csr_matrix]:
        r"""``(J21 - eta J22 J11, J11, J22)``, the blocks of :func:`_reduced_newton`."""
        _, log_pi, log_flow, log_in = aux
        gamma, PT = self.gamma, self.PT
        PiP = self.policy_matrix(log_pi)
        J11 = self.eye - gamma * PiP
        with np.errstate(divide="ignore", invalid="ignore"):
            log_x = self.log_gamma + np.log(PT.data) + log_flow[PT.indices] - log_in[self.PT_rows]
        x = np.where(np.isfinite(log_x), np.exp(np.minimum(log_x, 0.0)), 0.0)
        X = sp.csr_matrix((x, PT.indices, PT.indptr), shape=PT.shape)
        XE = sp.csr_matrix(X @ self.E)
        J21 = -self.kappa * gamma * (X @ self.P - XE @ PiP)
        J22 = self.eye - XE
        return sp.csc_matrix(J21 - self.eta * (J22 @ J11)), J11, J22

    def Q(self, V: np.ndarray, ell: np.ndarray, q: np.ndarray) -> np.ndarray:
        r""":math:`Q = (b + \eta q + \alpha V - \ell)/(\eta + \alpha)` on the supported pairs."""
        return (self.b + self.eta * q + self.alpha * V[self.at] - ell[self.at]) / (
            self.eta + self.alpha
        )


def _reduced_newton(reduced: _Reduced, max_steps: int = NEWTON_MAX_STEPS):
    r"""Newton's method on the reduced equations :math:`F(V, \ell) = 0` of :class:`_Reduced`.

    Jacobian (derived; :math:`\Pi P` the state-to-state kernel of :math:`\pi`, :math:`E` the
    pair-to-state indicator, :math:`X[s,(s',a')] = \gamma P(s|s',a')\,p(s',a')/\mu_{\rm in}(s)`
    the share of the inflow of s that comes from :math:`(s',a')`, formed in log space, so at
    most 1):

    .. math::

        J = \begin{pmatrix} J_{11} & I/\eta \\ J_{21} & J_{22}\end{pmatrix},\qquad
        J_{11} = I - \gamma\Pi P,\quad
        J_{21} = -\kappa\gamma\, X (P - E\,\Pi P),\quad
        J_{22} = I - X E,

    from :math:`\partial L/\partial V = \kappa\gamma\Pi P`,
    :math:`\partial\log\pi/\partial V = \kappa\gamma(P - E\Pi P)` and
    :math:`\partial\log\mu_{\rm in}/\partial(\log\pi + E\ell) = X`. The (1,2) block is
    diagonal, so :math:`\delta\ell = -\eta(F_1 + J_{11}\delta V)` and

    .. math::

        (J_{21} - \eta J_{22} J_{11})\,\delta V = -F_2 + \eta J_{22} F_1,

    an n x n system whose pattern (states that share a predecessor, plus predecessors and
    successors) is symmetric: one sparse LU per step (:func:`~exactrl._duals.sparse_lu`).
    Steps are halved until :math:`\|F\|_2^2` falls by the Armijo factor :math:`1 - 10^{-4} t`.

    Start: :math:`\ell_0 = \log\sum_a p_0(s,a)` (the state distribution of :math:`p_0`) and
    :math:`V_0` solving :math:`F_1(V; \ell_0) = 0` to :data:`NEWTON_START_TOL`, by soft policy
    iteration (Newton on :math:`F_1` in V alone, one LU of :math:`J_{11}` per step; globally
    convergent, :math:`F_1` being a γ-contraction's fixed-point equation). Second candidate:
    :math:`\ell` the log occupancy of the soft policy of :math:`V_0` (a solve with
    :math:`J_{11}^\top`, :math:`\mu = (I - \gamma(\Pi P)^\top)^{-1}(1-\gamma)\nu_0`) and V
    corrected for it by one more step; the one with the smaller :math:`\|F\|_2` is used. (When
    :math:`p_0` is an occupancy measure, as in :func:`qreps`, the two are close; for an arbitrary
    :math:`p_0` the first can be so far off that the Jacobian is singular to float64 there.)

    Returns ``(V, ell, aux, steps, start_steps, factorizations, residual)``, ``residual`` the
    largest scaled entry of F (:math:`|F_1|/(1 + \|V\|_\infty + \|\ell\|_\infty/\eta)`,
    :math:`|F_2|/(1 + \|\ell\|_\infty)`), or None when a factorization fails or a value is not
    finite.
    """
    n, eta = reduced.n, reduced.eta

    def scaled(F1, F2, V, ell):
        big = float(np.max(np.abs(ell)))
        s1 = 1.0 + float(np.max(np.abs(V))) + big / eta
        return max(float(np.max(np.abs(F1))) / s1, float(np.max(np.abs(F2))) / (1.0 + big))

    ell = reduced.mu0_log.copy()
    V = np.zeros(n)
    start_steps = 0
    factorizations = 0
    try:
        for _ in range(max_steps):
            F1, _, aux = reduced.residual(V, ell)
            if not np.all(np.isfinite(F1)):
                return None
            J11 = reduced.eye - reduced.gamma * reduced.policy_matrix(aux[1])
            lu = sparse_lu(sp.csc_matrix(J11), symmetric=False)
            factorizations += 1
            if np.max(np.abs(F1)) <= NEWTON_START_TOL * (1.0 + np.max(np.abs(V))):
                break  # with the factorization at this V, for the occupancy below
            V = V - lu.solve(F1)
            start_steps += 1
    except RuntimeError:  # a singular factorization
        return None
    F1, F2, aux = reduced.residual(V, ell)
    F = np.concatenate([F1, F2])
    merit = float(F @ F)
    # A second candidate: ell from the occupancy of the soft policy of V (a linear solve with
    # the factorization at hand), V corrected for it by one more step. The state distribution
    # of an arbitrary p0 can be far from any occupancy measure (e^-200 on the start state), and
    # there the joint Jacobian is nearly singular; the occupancy of a policy never is.
    occupancy = lu.solve(reduced.nu_term, trans="T")
    with np.errstate(divide="ignore", invalid="ignore"):
        ell_b = np.log(np.maximum(occupancy, np.finfo(np.float64).tiny))
        V_b = V - lu.solve(F1 + (ell_b - ell) / eta)
        F1_b, F2_b, aux_b = reduced.residual(V_b, ell_b)
        F_b = np.concatenate([F1_b, F2_b])
        merit_b = float(F_b @ F_b)
    if np.isfinite(merit_b) and merit_b < merit:
        V, ell, F1, F2, aux, merit = V_b, ell_b, F1_b, F2_b, aux_b, merit_b
    residual = scaled(F1, F2, V, ell)
    steps = 0
    while residual > NEWTON_TOL and steps < max_steps and np.isfinite(merit):
        S_matrix, J11, J22 = reduced.schur(aux)
        try:
            lu = sparse_lu(S_matrix, symmetric=True)
        except RuntimeError:
            return None
        factorizations += 1
        dV = lu.solve(-F2 + eta * (J22 @ F1))
        dell = -eta * (F1 + J11 @ dV)
        if not (np.all(np.isfinite(dV)) and np.all(np.isfinite(dell))):
            return None
        t = 1.0
        for _ in range(40):
            V_new, ell_new = V + t * dV, ell + t * dell
            F1_new, F2_new, aux_new = reduced.residual(V_new, ell_new)
            F_new = np.concatenate([F1_new, F2_new])
            merit_new = float(F_new @ F_new)
            if np.isfinite(merit_new) and merit_new <= (1.0 - 1e-4 * t) * merit:
                break
            t /= 2
        else:
            break  # no decrease: the roundoff floor (or a failure, judged by the caller)
        V, ell, F1, F2, aux, merit = V_new, ell_new, F1_new, F2_new, aux_new, merit_new
        residual = scaled(F1, F2, V, ell)
        steps += 1
    return V, ell, aux, steps, start_steps, factorizations, residual


def _flow_residual(problem: _LBE, parts: dict, kernel: LogKernel) -> float:
    r""":math:`\max|\log d_\theta - \log p_\theta|` over the pairs where either has mass."""
    log_p, _, log_d = _log_flows(problem, parts, kernel)
    either = np.isfinite(log_p) | np.isfinite(log_d)
    if not either.any():
        return 0.0
    both = np.isfinite(log_p) & np.isfinite(log_d)
    if not np.all(both[either]):
        return float("inf")
    return float(np.max(np.abs(log_d[either] - log_p[either])))


def qreps_step(
    mdp: TabularMDP,
    *,
    eta: float,
    alpha: float,
    phi: sp.csr_matrix | np.ndarray | None = None,
    log_p0: np.ndarray | None = None,
    log_pi0: np.ndarray | None = None,
    theta0: np.ndarray | None = None,
    tol: float = 1e-10,
    max_iter: int = 10_000,
) -> DualStep:
    r"""One exact Q-REPS step: the minimizer of the logistic Bellman error, certified.

    Returns the gauge-fixed minimizer :math:`\theta^*`, :math:`Q^* = \phi\theta^*`,
    :math:`V^* = V_{\theta^*}`, :math:`p^* \propto p_0 e^{\eta\Delta_{\theta^*}}` and
    :math:`\pi^* = \pi_0 e^{\alpha(Q^* - V^*)}` (module docstring).

    Two routes (``extras["route"]``). Tabular features with γ < 1: Newton's method on the
    reduced equations in :math:`(V, \log\mu)`, 2 unknowns per demanded state, one sparse LU of
    a state-by-state matrix per step (module docstring, "Tabular steps"). Otherwise, or if that
    fails to certify: L-BFGS-B on G, then a Newton polish (tabular: in log space, up to
    :data:`POLISH_MAX_VARIABLES` parameters) and, for large temperatures, a continuation. Either
    way the answer is certified by the same independent check: the flow residual of
    :math:`\theta^*` computed from G's own definitions.

    Parameters
    ----------
    mdp : TabularMDP
        Any γ in [0, 1]; γ = 1 is the average-reward form.
    eta, alpha : float
        Inverse temperatures of the two relative entropies (> 0).
    phi : sparse or ndarray, shape (S*A, m), optional
        State-action features; tabular (the identity) by default.
    log_p0 : ndarray, shape (S, A), optional
        Log of the reference pair distribution; default the occupancy measure of ``pi0``
        (:func:`exactrl.dp.occupancy_measure`).
    log_pi0 : ndarray, shape (S, A), optional
        Log of the reference policy; default uniform.
    theta0 : ndarray, shape (m,), optional
        Starting point of L-BFGS-B (default 0). The reduced Newton route does not need one; it
        keeps ``theta0`` on the coordinates G does not depend on (pairs without :math:`p_0`
        mass), as L-BFGS-B does (its gradient there is exactly 0).
    tol : float
        L-BFGS-B's ``gtol``: the largest entry of :math:`\nabla G` at the end. With tabular
        features the run must also reach a flow residual of at most :data:`FLOW_TOL`.
    max_iter : int
        L-BFGS-B iteration limit over all restarts.

    Returns
    -------
    DualStep
        ``certificate``: ``flow_residual``, the residual of the step's flow constraint at the
        :math:`(p_\theta, d_\theta)` of :math:`\theta^*` (tabular features: :math:`d = p`, as
        :math:`\max|\log d_\theta - \log p_\theta|` over the support; with features:
        :math:`\phi^\top d = \phi^\top p`, as :math:`\|\phi^\top(d_\theta - p_\theta)\|_\infty`,
        since d and p differ there), ``feature_residual``
        (:math:`\|\phi^\top(d-p)\|_\infty`, the gradient), ``grad_norm`` (its 2-norm),
        ``duality_gap`` (dual minus primal value), ``gauge`` (the shift c applied to Q), ``kl``
        (:math:`D(p^*\|p_0)`), ``conditional_kl`` (:math:`H(d^*\|\pi_0)`).
        ``iterations``: the Newton steps of the reduced route (start and joint phases), or the
        L-BFGS-B iterations. ``extras``: ``route`` (``"newton"`` or ``"lbfgs"``),
        ``newton_steps`` (joint reduced-Newton steps, or log-space polish steps),
        ``start_steps`` (soft policy iteration steps of the reduced route's start),
        ``factorizations`` (its sparse LUs), ``lbfgs_iterations``, ``reduced_residual`` (the
        reduced equations' largest relative residual; NaN on the L-BFGS route),
        ``newton_failure`` (why the reduced route was not used, "" if it was).

    Raises
    ------
    InvalidInputError
        Bad temperatures, shapes or distributions; with tabular features, ``p0`` without mass on a
        pair the flow demands (no minimizer; the message names the pair).
    SolverError
        L-BFGS-B did not meet the stopping rule.

    Examples
    --------
    >>> from exactrl import envs
    >>> step = qreps_step(envs.make("nchain"), eta=5.0, alpha=5.0)
    >>> step.certificate["flow_residual"] < FLOW_TOL, abs(step.certificate["duality_gap"]) < 1e-8
    (True, True)
    >>> step.extras["route"]
    'newton'
    >>> bool(np.allclose(step.p, dp.occupancy_measure(envs.make("nchain"), step.policy)))
    True
    """
    return _qreps_step(
        mdp,
        eta=eta,
        alpha=alpha,
        phi=phi,
        log_p0=log_p0,
        log_pi0=log_pi0,
        theta0=theta0,
        tol=tol,
        max_iter=max_iter,
        route="auto",
    )


def _qreps_step(
    mdp: TabularMDP,
    *,
    eta: float,
    alpha: float,
    phi=None,
    log_p0=None,
    log_pi0=None,
    theta0=None,
    tol: float = 1e-10,
    max_iter: int = 10_000,
    route: str = "auto",
) -> DualStep:
    """:func:`qreps_step` with the route chosen: one of :data:`ROUTES` (tests, benchmarks)."""
    if route not in ROUTES:
        raise InvalidInputError(f"route must be one of {ROUTES}; got {route!r}")
    S, A = mdp.num_states, mdp.num_actions
    phi, log_p0, log_pi0 = _prepare(mdp, phi, log_p0, log_pi0, eta, alpha)
    tabular = phi is None or is_identity(phi)
    if tabular:
        _check_support(mdp, log_p0, log_pi0)
    problem = _LBE(mdp, None if tabular else phi, log_p0, log_pi0, eta, alpha)
    kernel = LogKernel(mdp.P)
    m = problem.m
    if theta0 is None:
        theta0 = np.zeros(m)
    else:
        theta0 = np.asarray(theta0, dtype=np.float64)
        if theta0.shape != (m,):
            raise InvalidInputError(
                f"theta0 must have shape ({m},) (one per feature); got {theta0.shape}"
            )

    w = gauge_direction(problem.phi, S * A)
    target = FLOW_TOL * 1e-3 if tabular else tol
    accept = FLOW_TOL if tabular else max(tol, FLOW_TOL)
    info = {
        "route": "lbfgs",
        "newton_steps": 0,
        "start_steps": 0,
        "lbfgs_iterations": 0,
        "factorizations": 0,
        "reduced_residual": float("nan"),
        "newton_failure": "",
    }

    theta = None
    if route != "lbfgs":
        theta, info["newton_failure"] = _newton_route(
            problem, kernel, theta0, accept, tabular, info
        )
        if theta is None and route == "newton":
            raise SolverError(f"the reduced Newton route failed: {info['newton_failure']}")
    if theta is None:
        theta, info = _lbfgs_route(
            problem, kernel, theta0, w, tol, max_iter, target, accept, tabular, info
        )

    # Fix the gauge (module docstring) along w with phi w = 1.
    parts = problem.parts(theta)
    shift = 0.0
    if w is not None:
        if mdp.gamma < 1.0:
            shift = parts["lse"] / (eta * (1.0 - mdp.gamma))
        else:
            shift = -float(mdp.nu0 @ parts["V"])
        theta = theta + shift * w
        parts = problem.parts(theta)
    value, grad = problem(theta)

    p = parts["p"].reshape(S, A)
    log_p = (parts["logits"] - parts["lse"]).reshape(S, A)
    policy = policy_from_log(parts["log_pi"])
    kl = kl_divergence(p.ravel(), log_p.ravel(), problem.log_p0)
    d = parts["d"]
    pos = d > 0
    conditional_kl = float(np.sum(d[pos] * (parts["log_pi"][pos] - log_pi0[pos])))
    primal = float(np.sum(p * mdp.finite_r)) - kl / eta - conditional_kl / alpha
    feature_residual = float(np.max(np.abs(grad), initial=0.0))
    certificate = {
        # One meaning on every route (README, "Certificates"): the flow constraint of the step
        # at the point theta* implies; tabular d = p in log space, with features phi^T d = phi^T p
        # (d != p there, so max|log d - log p| would measure nothing the step enforces).
        "flow_residual": _flow_residual(problem, parts, kernel) if tabular else feature_residual,
        "feature_residual": feature_residual,
        "grad_norm": float(np.linalg.norm(grad)),
        "duality_gap": value - primal,
        "gauge": shift,
        "kl": kl,
        "conditional_kl": conditional_kl,
    }
    newton = info["route"] == "newton"
    return DualStep(
        theta=theta,
        Q=np.where(mdp.actions, parts["Q"], -np.inf),  # no Q for an infeasible action
        V=parts["V"],
        p=p,
        policy=policy,
        objective=value,
        primal_value=primal,
        certificate=certificate,
        iterations=(info["newton_steps"] + info["start_steps"])
        if newton
        else info["lbfgs_iterations"],
        eta=eta,
        log_p=log_p,
        log_policy=parts["log_pi"],
        extras=info,
    )


def _newton_route(problem: _LBE, kernel: LogKernel, theta0, accept, tabular, info):
    """``(theta, "")`` from the reduced Newton route, certified, or ``(None, why not)``."""
    if not tabular:
        return None, "features are not tabular"
    if problem.gamma >= 1.0:
        return None, "gamma = 1 (the average-reward form)"
    reduced = _Reduced(
        problem.mdp,
        problem.log_p0.reshape(problem.S, problem.A),
        problem.log_pi0,
        problem.eta,
        problem.alpha,
    )
    if not reduced.applicable:
        return None, "p0 has mass where pi0 has none or where no flow goes (no minimizer)"
    out = _reduced_newton(reduced)
    if out is None:
        return None, "a sparse factorization failed or a value overflowed"
    V, ell, aux, steps, start_steps, factorizations, residual = out
    theta = np.array(theta0, dtype=np.float64)
    theta[reduced.pairs] = reduced.Q(V, ell, aux[0])
    flow = _flow_residual(problem, problem.parts(theta), kernel)
    if not flow <= accept:
        return None, (
            f"flow residual {flow:.3g} > {accept:g} after {steps} Newton steps (reduced "
            f"residual {residual:.3g})"
        )
    info.update(
        route="newton",
        newton_steps=steps,
        start_steps=start_steps,
        factorizations=factorizations,
        reduced_residual=residual,
    )
    return theta, ""


def _lbfgs_route(problem: _LBE, kernel, theta0, w, tol, max_iter, target, accept, tabular, info):
    """L-BFGS-B + Newton polish (+ continuation); returns ``(theta, info)`` or raises."""
    mdp, m = problem.mdp, problem.m
    eta, alpha = problem.eta, problem.alpha

    def solve(problem: _LBE, start: np.ndarray):
        def merit(theta: np.ndarray) -> float:
            if tabular:
                return _flow_residual(problem, problem.parts(theta), kernel)
            return float(np.max(np.abs(problem(theta)[1]), initial=0.0))

        theta, result = minimize_dual(
            problem, start, tol=tol, max_iter=max_iter, what="the logistic Bellman error"
        )
        steps = 0
        if m <= POLISH_MAX_VARIABLES and tabular:
            theta, steps = _log_newton(problem, theta, kernel, target)
        elif m <= POLISH_MAX_VARIABLES:
            theta, steps = newton_polish(
                lambda x: problem(x)[1],
                lambda x: _hessian(problem, problem.parts(x), w),
                merit,
                theta,
                target=target,
            )
        return theta, result, steps, merit(theta)

    theta, result, polish_steps, final = solve(problem, theta0)
    nit = int(result.nit)
    if not final <= accept and m <= POLISH_MAX_VARIABLES:
        # Continuation: with large temperatures the flows of rare pairs (e^-60 and below) are far
        # from an L-BFGS point in log space; solve at eta/2^j, alpha/2^j and warm-start upwards.
        theta = theta0
        for j in range(CONTINUATION_STEPS, -1, -1):
            easier = _LBE(
                mdp, problem.phi, problem.log_p0, problem.log_pi0, eta / 2**j, alpha / 2**j
            )
            theta, result, more, final = solve(easier, theta)
            polish_steps += more
            nit += int(result.nit)
    if not final <= accept:
        measure = "flow residual max|log d - log p|" if tabular else "largest gradient entry"
        why = info["newton_failure"]
        tried = f" (the reduced Newton route: {why})" if tabular and why else ""
        raise SolverError(
            f"Q-REPS step did not converge: {measure} = {final:.3g} > {accept:g} after "
            f"{nit} L-BFGS-B iterations ({result.message}) and {polish_steps} Newton "
            f"steps{tried}. Pairs with very little mass limit float64 here: try a smaller "
            "eta or alpha (--eta, --alpha), or (from Python) a reference p0 with more mass "
            "where the flow goes"
        )
    info.update(route="lbfgs", newton_steps=polish_steps, lbfgs_iterations=nit)
    return theta, info


def qreps(
    mdp: TabularMDP,
    *,
    eta: float = DEFAULT_ETA,
    alpha: float = DEFAULT_ALPHA,
    iterations: int = DEFAULT_ITERATIONS,
    phi: sp.csr_matrix | np.ndarray | None = None,
    pi0: np.ndarray | None = None,
    tol: float = 1e-10,
    step: Callable[..., DualStep] = qreps_step,
) -> Solution:
    r"""Iterated Q-REPS: K exact steps, each from the last step's policy and occupancy.

    Starts from :math:`\pi_0` (uniform over the feasible actions by default) and its occupancy
    measure :math:`p_0` (:func:`exactrl.dp.occupancy_measure`), then for
    :math:`k = 0, \dots, K-1` runs ``step(mdp, eta=eta, alpha=alpha, phi=phi, log_p0=log p_k,
    log_pi0=log pi_k, theta0=theta_k, tol=tol)`` and sets :math:`\pi_{k+1} = \pi^*_k`,
    :math:`p_{k+1} = p^*_k` (DESIGN.md).

    Defaults (measured on NChain, γ = 0.99, 2 shared cores): :math:`\eta = \alpha = 10` and
    ``K = 20`` reach the optimal policy (greedy of every iterate from k = 1 is "always forward";
    :math:`J(\pi_1) = 354.643`, :math:`J(\pi_2) = 354.7677`, :math:`J(\pi_3) = 354.76810` against
    :math:`V^*(\nu_0) = 354.768101`; ``policy_gap`` 0 to float64 at K = 20) in 0.2 s. With
    :math:`\eta = \alpha = 1` the gap falls below 1e-3 relative only after 9 steps (γ = 0.9: 21).

    Parameters
    ----------
    mdp : TabularMDP
        γ in [0, 1] (γ = 1: the average-reward form; ``policy_value`` is the average reward).
    eta, alpha : float
        Inverse temperatures of the two relative entropies.
    iterations : int
        K, the number of steps.
    phi : sparse or ndarray, shape (S*A, m), optional
        State-action features (default tabular).
    pi0 : ndarray, shape (S, A), optional
        Start policy (default uniform over the feasible actions; it must put no mass on an
        infeasible one).
    tol : float
        Passed to each step.
    step : callable
        A step function with the signature of :func:`qreps_step` (e.g. a CVXPY model's).

    Returns
    -------
    Solution
        ``algorithm="qreps"``; ``V``, ``Q`` (``-inf`` on infeasible pairs), ``policy``,
        ``objective`` of the last step; ``status`` = ``extras["steps_status"]``: ``"optimal"``
        when every one of the K steps was solved and certified, **not** that π_K is optimal
        (that is ``extras["converged"]``, :func:`exactrl._duals.convergence`);
        ``certificate``: the last step's, plus ``policy_gap`` :math:`= J^* - J(\pi_K)` (exact, by
        :mod:`exactrl.dp`) and, with tabular features only, ``gap_bound``
        :math:`= [D(p^\star\|p_0)/\eta + H(p^\star\|p_0)/\alpha]/K` in the same units (divided by
        :math:`1-\gamma` for γ < 1, since :math:`\langle p, r\rangle = (1-\gamma)J`): the
        proximal-point bound of exact LP steps, which features break (their p_k is no occupancy
        measure), so it is left out there;
        ``extras``: ``steps_status``, ``converged``, ``convergence_tol``,
        ``history`` (:math:`J(\pi_k)`, k = 0..K), ``eta``, ``alpha``, ``steps`` (K),
        ``p`` (the last :math:`p^*`), ``lbfgs_iterations`` and ``newton_steps`` (summed over
        the steps), ``routes`` (the routes of :func:`qreps_step` the steps took).

    Examples
    --------
    >>> from exactrl import envs
    >>> solution = qreps(envs.make("nchain"))
    >>> round(float(solution.extras["history"][-1]), 6), solution.certificate["policy_gap"] < 1e-9
    (354.768101, True)
    """
    t0 = time.perf_counter()
    K = check_iterations(iterations)
    policy0 = check_policy0(mdp, pi0)
    dp.require_stationary_optimum(mdp, "qreps", policy0)  # gamma = 1: weakly communicating
    log_pi = safe_log(policy0)
    log_p = log_occupancy(mdp, policy0)
    log_p_start, log_pi_start = log_p, log_pi
    J_star, pi_star = optimal_reference(mdp)
    history = [dp.policy_value(mdp, policy0)]
    theta = None
    total = newton_steps = 0
    routes: set[str] = set()
    statuses: list[str] = []
    last = None
    for _ in range(K):
        last = step(
            mdp,
            eta=eta,
            alpha=alpha,
            phi=phi,
            log_p0=log_p,
            log_pi0=log_pi,
            theta0=theta,
            tol=tol,
        )
        log_p = last.log_p if last.log_p is not None else safe_log(last.p)
        log_pi = last.log_policy if last.log_policy is not None else safe_log(last.policy)
        theta = np.asarray(last.theta)
        total += int(last.extras.get("lbfgs_iterations", last.iterations))
        newton_steps += int(last.extras.get("newton_steps", 0))
        routes.add(last.extras.get("route", "custom"))
        statuses.append(last.status)
        history.append(dp.policy_value(mdp, last.policy))
    certificate = dict(last.certificate)
    certificate["policy_gap"] = J_star - history[-1]
    if phi is None or is_identity(check_phi(phi, mdp)):
        # The proximal-point bound holds for exact tabular steps only: with features p_k is not
        # an occupancy measure and the step is not one on the LP (umaze, coarse:2: gap 8.59
        # against a "bound" of 2.45), so no bound is reported there.
        p_star = dp.occupancy_measure(mdp, pi_star)
        D = kl_divergence(p_star.ravel(), safe_log(p_star).ravel(), log_p_start.ravel())
        on = p_star > 0
        H = float(np.sum(p_star[on] * (safe_log(pi_star)[on] - log_pi_start[on])))
        units = 1.0 if mdp.gamma == 1.0 else 1.0 / (1.0 - mdp.gamma)
        certificate["gap_bound"] = units * (D / eta + H / alpha) / K
    summary, status = convergence(J_star, history[-1], statuses)
    return Solution(
        algorithm="qreps",
        V=last.V,
        Q=np.where(mdp.actions, last.Q, -np.inf),  # -inf on infeasible pairs, on every route
        policy=last.policy,
        objective=last.objective,
        certificate=certificate,
        solver=_solver_name(routes)
        if step is qreps_step
        else getattr(step, "__module__", "custom"),
        status=status,
        iterations=K,
        time_s=time.perf_counter() - t0,
        extras={
            **summary,
            "history": np.array(history),
            "eta": float(eta),
            "alpha": float(alpha),
            "steps": K,
            "p": np.asarray(last.p),
            "lbfgs_iterations": total,
            "newton_steps": newton_steps,
            "routes": sorted(routes),
        },
    )


def _solver_name(routes: set[str]) -> str:
    """The ``solver`` of :func:`qreps`: which routes of :func:`qreps_step` its steps took."""
    names = {"newton": "exactrl/reduced-Newton (SuperLU)", "lbfgs": "scipy/L-BFGS-B"}
    return " + ".join(names.get(route, route) for route in sorted(routes))
