r"""REPS (relative entropy policy search): the REPS duals minimized exactly with L-BFGS.

The primal step
---------------
Peters, Mülling & Altün (2010) and, in its regularized form, Neu, Jonsson & Gómez (2017) bound
(or penalize) the relative entropy between successive occupancy measures and relax the flow
constraint to state features :math:`\psi` (``validating-logistic-q-learning.txt`` §II-B):

.. math::

    \text{regularized:}\quad \max_p\ \langle p, r\rangle - \frac1\eta D(p\,\|\,p_0),\qquad
    \text{constrained:}\quad \max_p\ \langle p, r\rangle\ \text{ s.t. }
    D(p\,\|\,p_0) \le \varepsilon,

both subject to :math:`\psi^\top E^\top p = \psi^\top(\gamma P^\top p + (1-\gamma)\nu_0)` and
:math:`\sum p = 1`.

The duals
---------
With :math:`V_\theta = \psi\theta` and the Bellman error of state values
:math:`\delta_\theta(s,a) = r(s,a) + \gamma (P V_\theta)(s,a) - V_\theta(s)` (DESIGN.md):

.. math::

    g(\theta) &= \frac1\eta \log\sum_{s,a} p_0 e^{\eta\delta_\theta} + (1-\gamma)\langle\nu_0,
    V_\theta\rangle, \\
    g(\theta, \eta) &= \eta\varepsilon + \eta \log\sum_{s,a} p_0 e^{\delta_\theta/\eta}
    + (1-\gamma)\langle\nu_0, V_\theta\rangle \quad(\eta > 0,\ \text{jointly convex: a
    perspective}),

with :math:`p^* \propto p_0 e^{\eta\delta}` (resp. :math:`p_0 e^{\delta/\eta}`) and
:math:`\pi^* = p^*/\sum_a p^*`. Gradients (derived): with :math:`p_\theta` the tilted
distribution,

.. math::

    \nabla_\theta g = \psi^\top\big(\gamma P^\top p_\theta + (1-\gamma)\nu_0 - E^\top p_\theta\big),
    \qquad
    \frac{\partial g}{\partial\eta} = \varepsilon + \operatorname{lse} - \frac{\langle p_\theta,
    \delta\rangle}{\eta} = \varepsilon - D(p_\theta\,\|\,p_0),

so the minimizer satisfies the feature flow constraint and, where :math:`\eta^* > 0`, the KL
constraint with equality. :math:`\eta` is kept positive by an L-BFGS-B bound
(:data:`ETA_MIN`); a minimizer on that bound means the KL constraint is inactive (the LP optimum
is within :math:`\varepsilon`) and raises :class:`~exactrl.errors.SolverError`.

Duality gap (derived as for Q-REPS): the primal objective at :math:`p_\theta` equals
:math:`g - \langle\nabla_\theta g, \theta\rangle` (regularized) and
:math:`g - \langle\nabla g, (\theta, \eta)\rangle` (constrained), so it vanishes at the minimizer.

Gauge, support, γ = 1
---------------------
The duals are flat along :math:`V + c` when :math:`\psi` spans the constants; the solution is
gauge-fixed as in :mod:`exactrl._duals` (γ < 1: :math:`\sum p_0 e^{\eta\delta} = 1`; γ = 1:
:math:`\langle\nu_0, V\rangle = 0`). With tabular :math:`\psi`, a state the flow reaches (a start
state, or the successor of a supported pair) without any :math:`p_0` mass makes :math:`g`
unbounded below (:math:`\partial g/\partial V(s) > 0` for every θ; the primal is infeasible):
:class:`~exactrl.errors.InvalidInputError` before solving. For γ = 1 the
:math:`(1-\gamma)\nu_0` term drops and :math:`\sum p = 1` is the normalization.

At γ = 1 on NChain, REPS does **not** fail: with exact steps the iterated algorithm converges to the
optimal average reward 3.6768 (see :func:`reps` and ``tests/test_reps.py``); the failure reported
in ``validating-logistic-q-learning.txt`` §V-B (Fig. 5) comes from the sampled implementation.

Tabular steps with γ < 1: Newton on the flow equations
--------------------------------------------------------
With tabular :math:`\psi` the stationarity conditions of the regularized dual are S equations
in the S unknowns V (derived here; the primary route of :func:`reps_step`, and so of the
regularized steps inside the constrained step's root-finding on η). At the gauge
:math:`\operatorname{lse} = 0` the tilted distribution needs no normalization,
:math:`p(s,a) = p_0(s,a)\,e^{\eta\delta(s,a)}` with :math:`\delta = r + \gamma PV - V`, and
:math:`\nabla g = 0` is the flow constraint :math:`\sum_a p(s,a) = \gamma\sum_{s',a'}
P(s|s',a')\,p(s',a') + (1-\gamma)\nu_0(s)`. Taken in log space on the demanded states
:math:`\mathcal D` (a start state, or a successor of a pair with :math:`p_0` mass):

.. math::

    F(s) = \log\sum_a p_0(s,a)\,e^{\eta\delta(s,a)}
    - \log\Big(\gamma\sum_{s',a'} P(s|s',a')\,p(s',a') + (1-\gamma)\nu_0(s)\Big) = 0 .

Conversely, a root of F has :math:`\sum p = 1` (sum the flow equation over s:
:math:`\sum p = \gamma\sum p + (1-\gamma)`), so :math:`\operatorname{lse} = 0`, the normalized
:math:`p_\theta` equals p, and :math:`\nabla g = 0`: it is the gauge-fixed minimizer, with
:math:`g^* = (1-\gamma)\langle\nu_0, V\rangle`. The :math:`(1-\gamma)\nu_0` term fixes the
gauge, which is why the route needs γ < 1. States outside :math:`\mathcal D` carry no
:math:`p_0` mass (else there is no minimizer: V → +∞ there; such steps go to L-BFGS) and g does
not depend on V there: the step keeps ``theta0``. Pairs without :math:`p_0` mass drop out.

Writing :math:`z = \log p_0 + \eta(r + \gamma PV)` and :math:`L(s) = \log\sum_a e^{z(s,a)}`,
:math:`F = L - \eta V - \log\mu_{\rm in}`; its Jacobian (:func:`_reduced_newton`) couples a state to
its successors, its predecessors and the states it shares a predecessor with (the 2-hop pattern of
the dual's Hessian): one sparse LU per Newton step, with an Armijo line search on :math:`\|F\|_2^2`,
from the soft-Bellman start of :mod:`exactrl.qreps`, and a continuation in η where that start is too
far (large η: the Jacobian can be singular to float64 far from the root). Everything is in log
space, so states of tiny mass are resolved like any other: L-BFGS-B on g stalls there (a 1034-state
maze with one start state: :math:`10^4` iterations, gradient 4e-8) or certifies only in total
variation (status "inaccurate"). The answer is certified as on the L-BFGS route, by the log flow
residual computed from g's own definitions; where the route does not apply (features, γ = 1,
:math:`p_0` mass no flow meets) or fails to certify, :func:`reps_step` falls back to L-BFGS-B.

References
----------
J. Peters, K. Mülling, Y. Altün, "Relative entropy policy search", AAAI 2010.
G. Neu, A. Jonsson, V. Gómez, "A unified view of entropy-regularized Markov decision processes",
arXiv:1705.07798 (2017). ``validating-logistic-q-learning.txt`` §II-B.
"""

from __future__ import annotations

import time
from collections.abc import Callable

import numpy as np
import scipy.optimize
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
    check_policy0,
    check_reference_support,
    convergence,
    demanded_states,
    gauge_direction,
    kl_divergence,
    log_occupancy,
    minimize_dual,
    newton_polish,
    optimal_reference,
    row_logsumexp,
    safe_log,
    segment_logsumexp,
    softmax_weights,
    sparse_lu,
)
from exactrl.errors import InvalidInputError, SolverError
from exactrl.features import check_psi, is_identity
from exactrl.mdp import TabularMDP
from exactrl.solution import Solution

__all__ = [
    "DEFAULT_ETA",
    "DEFAULT_ITERATIONS",
    "ETA_MIN",
    "FLOW_TOL",
    "InactiveConstraintError",
    "reps",
    "reps_constrained_dual",
    "reps_dual",
    "reps_step",
]

#: Defaults of :func:`reps`, measured on NChain (γ = 0.99): see its docstring.
DEFAULT_ETA = 10.0
DEFAULT_ITERATIONS = 20

#: Lower bound on the learned η of the constrained dual (L-BFGS-B bound).
ETA_MIN = 1e-8

#: Acceptance of a step: the flow residual in log space (tabular ψ) or the largest gradient entry.
FLOW_TOL = 1e-7

#: Steps with at most this many parameters are polished by Newton's method after L-BFGS-B.
POLISH_MAX_VARIABLES = 50_000

#: Larger steps, up to :data:`POLISH_MAX_SPARSE_VARIABLES` parameters, are polished too when the
#: Hessian has at most this many entries per row: then its LU stays cheap (a 10^5-state maze,
#: 9.6 entries per row: one LU in about 1 s, two Newton steps take the flow residual from
#: 1.4e-5 to 4e-15), while a dense kernel (S entries per row) would not.
POLISH_MAX_ROW_NONZEROS = 30
POLISH_MAX_SPARSE_VARIABLES = 1_000_000


#: The Newton route's continuation, when a step fails to certify: it starts at eta / 2^this,
#: accepts a level whose relative residual is at most CONTINUATION_TOL, and gives up after
#: CONTINUATION_MAX_SOLVES Newton solves.
CONTINUATION_STEPS = 6
CONTINUATION_TOL = 1e-10
CONTINUATION_MAX_SOLVES = 40

#: Which way :func:`reps_step` solves a regularized step: ``"auto"`` (the Newton route where it
#: applies, tabular ψ with γ < 1, and L-BFGS where it does not or fails to certify),
#: ``"newton"`` (that route only; a failure raises) or ``"lbfgs"`` (L-BFGS-B + Newton polish).
ROUTES = ("auto", "newton", "lbfgs")


class InactiveConstraintError(SolverError):
    """Constrained REPS whose KL ball contains the LP optimum: the learned η goes to 0."""


def _parts(theta, mdp, psi, log_p0, scale):
    """V, delta, logits (log p0 + scale * delta), p, lse for V = psi theta."""
    S, A = mdp.num_states, mdp.num_actions
    V = np.asarray(theta if psi is None else psi @ theta, dtype=np.float64).ravel()
    delta = mdp.r + mdp.gamma * (mdp.P @ V).reshape(S, A) - V[:, None]
    logits = log_p0.ravel() + scale * delta.ravel()
    p, lse = softmax_weights(logits)
    return V, delta, logits, p, lse


def _flow_gradient(mdp, psi, p):
    """psi^T (gamma P^T p + (1 - gamma) nu0 - E^T p) and the state-space vector before psi^T."""
    S, A = mdp.num_states, mdp.num_actions
    g_V = (1.0 - mdp.gamma) * mdp.nu0 - p.reshape(S, A).sum(axis=1)
    if mdp.gamma > 0.0:
        g_V = g_V + mdp.gamma * (mdp.P.T @ p)
    return (g_V if psi is None else np.asarray(psi.T @ g_V).ravel()), g_V


def reps_dual(
    theta: np.ndarray,
    mdp: TabularMDP,
    *,
    psi: sp.csr_matrix | np.ndarray | None,
    log_p0: np.ndarray,
    eta: float,
) -> tuple[float, np.ndarray]:
    r"""The regularized REPS dual :math:`g(\theta)` and its gradient (module docstring).

    .. math::

        g(\theta) = \frac1\eta \log\sum p_0 e^{\eta\delta_\theta} + (1-\gamma)\langle\nu_0,
        V_\theta\rangle,\qquad
        \nabla g = \psi^\top(\gamma P^\top p_\theta + (1-\gamma)\nu_0 - E^\top p_\theta).

    ``log_p0`` ((S, A) or (S*A,)) may hold ``-inf`` and values far below -1000; everything is
    computed in log space, so large ``eta`` does not overflow. ``psi=None`` is tabular.

    Examples
    --------
    One state, one action paying 1, γ = 0.5: :math:`\delta = 1 - V/2`, so
    :math:`g = 1 - V/2 + V/2 = 1` (flat along the gauge).

    >>> mdp = TabularMDP(P=np.ones((1, 1, 1)), r=[[1.0]], gamma=0.5)
    >>> value, grad = reps_dual(np.array([4.0]), mdp, psi=None, log_p0=np.zeros((1, 1)), eta=3.0)
    >>> round(value, 12), bool(np.abs(grad).max() < 1e-12)
    (1.0, True)
    """
    theta = np.asarray(theta, dtype=np.float64)
    V, _, _, p, lse = _parts(theta, mdp, psi, np.asarray(log_p0, dtype=np.float64), eta)
    grad, _ = _flow_gradient(mdp, psi, p)
    return lse / eta + (1.0 - mdp.gamma) * float(mdp.nu0 @ V), grad


def reps_constrained_dual(
    x: np.ndarray,
    mdp: TabularMDP,
    *,
    psi: sp.csr_matrix | np.ndarray | None,
    log_p0: np.ndarray,
    epsilon: float,
) -> tuple[float, np.ndarray]:
    r"""The constrained REPS dual :math:`g(\theta, \eta)`, ``x = concat(theta, [eta])``, η > 0.

    .. math::

        g = \eta\varepsilon + \eta\log\sum p_0 e^{\delta_\theta/\eta} + (1-\gamma)\langle\nu_0,
        V_\theta\rangle,\qquad
        \frac{\partial g}{\partial\eta} = \varepsilon - D(p_\theta\,\|\,p_0).

    η is a plain coordinate (keep it positive with a bound, as :func:`reps_step` does), so g stays
    jointly convex.

    Examples
    --------
    >>> mdp = TabularMDP(P=np.ones((1, 1, 1)), r=[[1.0]], gamma=0.5)
    >>> value, grad = reps_constrained_dual(np.array([4.0, 2.0]), mdp, psi=None,
    ...                                     log_p0=np.zeros((1, 1)), epsilon=0.1)
    >>> round(value, 12), bool(abs(grad[0]) < 1e-12), round(float(grad[1]), 12)  # d/d eta = eps
    (1.2, True, 0.1)
    """
    x = np.asarray(x, dtype=np.float64)
    theta, eta = x[:-1], float(x[-1])
    if not eta > 0.0:
        raise InvalidInputError(f"eta (the last entry of x) must be positive; got {eta!r}")
    log_p0 = np.asarray(log_p0, dtype=np.float64)
    V, delta, _, p, lse = _parts(theta, mdp, psi, log_p0, 1.0 / eta)
    grad, _ = _flow_gradient(mdp, psi, p)
    value = eta * epsilon + eta * lse + (1.0 - mdp.gamma) * float(mdp.nu0 @ V)
    # delta is -inf on infeasible pairs, where p = 0: leave them out of <p, delta>.
    grad_eta = epsilon + lse - float(p @ np.where(p > 0.0, delta.ravel(), 0.0)) / eta
    return value, np.append(grad, grad_eta)


def _log_flow_residual(mdp, log_p, kernel):
    r""":math:`\max_s |\log (E^\top p)(s) - \log(\gamma P^\top p + (1-\gamma)\nu_0)(s)|`."""
    S, A, gamma = mdp.num_states, mdp.num_actions, mdp.gamma
    outflow = row_logsumexp(log_p.reshape(S, A))
    with np.errstate(divide="ignore"):
        log_nu = np.log((1.0 - gamma) * mdp.nu0) if gamma < 1.0 else np.full(S, -np.inf)
        inflow = (
            np.logaddexp(np.log(gamma) + kernel.transpose_logmatvec(log_p.ravel()), log_nu)
            if gamma > 0.0
            else log_nu
        )
    either = np.isfinite(outflow) | np.isfinite(inflow)
    if not either.any():
        return 0.0
    if not np.all((np.isfinite(outflow) & np.isfinite(inflow))[either]):
        return float("inf")
    return float(np.max(np.abs(outflow[either] - inflow[either])))


def _hessian(mdp, psi, p, eta, w):
    r"""Hessian of the regularized dual as ``(B, U, c)``: :math:`\eta N^\top(\operatorname{diag}p
    - pp^\top)N` with :math:`N = \gamma P - E` (the Jacobian of δ in V), plus the gauge term."""
    S, A = mdp.num_states, mdp.num_actions
    E = sp.csr_matrix(
        (np.ones(S * A), (np.arange(S * A), np.repeat(np.arange(S), A))), shape=(S * A, S)
    )
    N = (mdp.gamma * mdp.P - E).tocsr()
    if psi is not None:
        N = sp.csr_matrix(N @ psi)
    B = sp.csr_matrix(eta * (N.T @ sp.diags(p) @ N))
    columns, c = [np.asarray(N.T @ p).ravel()], [-eta]
    if w is not None:
        columns.append(w)
        c.append(max(float(np.max(B.diagonal(), initial=0.0)), 1e-300))
    return B, np.stack(columns, axis=1), np.array(c)


class _Reduced(FlowSupport):
    r"""The log-space flow equations of a tabular regularized step with γ < 1 (module docstring).

    Unknowns V on the demanded states :math:`\mathcal D`; pairs the supported ones,
    :math:`\mathcal K = \{(s,a): p_0(s,a) > 0\}`, sorted by state. With
    :math:`q = r + \gamma P V` and :math:`z = \log p_0 + \eta q` on :math:`\mathcal K`,
    :math:`L(s) = \log\sum_a e^{z(s,a)}` and :math:`\log p = z - \eta V(s)`:

    .. math::

        F = L - \eta V - \log\big(\gamma P^\top p + (1-\gamma)\nu_0\big),

    the inflow a segment log-sum-exp (:class:`~exactrl._duals.LogKernel`).
    """

    def __init__(self, mdp: TabularMDP, log_p0: np.ndarray, eta: float) -> None:
        super().__init__(mdp, log_p0)
        if not self.applicable:
            return  # no minimizer (V -> +inf at a state with p0 mass but no flow): L-BFGS reports
        self.eta = eta
        self.log_p0 = log_p0.ravel()[self.pairs]

    def residual(self, V: np.ndarray, ell: np.ndarray | None = None):
        r"""``(F, aux)``, aux = (L, log_pi, log_p, log_in); with ``ell``, the start's
        :math:`F_1 = L - \eta V - \ell` (the soft Bellman equation for that state flow)."""
        q = self.r + self.gamma * (self.P @ V) if self.gamma > 0.0 else self.r
        z = self.log_p0 + self.eta * q
        L = segment_logsumexp(z, self.starts)
        log_pi = z - L[self.at]
        if ell is not None:
            return L - self.eta * V - ell, (L, log_pi, None, None)
        log_p = z - self.eta * V[self.at]
        log_in = self.log_nu
        if self.gamma > 0.0:
            log_in = np.logaddexp(
                self.log_gamma + self.kernel.transpose_logmatvec(log_p), self.log_nu
            )
        return L - self.eta * V - log_in, (L, log_pi, log_p, log_in)

    def policy_matrix(self, log_pi: np.ndarray) -> sp.csr_matrix:
        r""":math:`\Pi P` (n, n): row s is :math:`\sum_a \pi(a|s) P(\cdot|s,a)`."""
        K = self.pairs.size
        Pi = sp.csr_matrix((np.exp(log_pi), (self.at, np.arange(K))), shape=(self.n, K))
        return sp.csr_matrix(Pi @ self.P)

    def jacobian(self, aux) -> sp.csc_matrix:
        r""":math:`-\frac1\eta\,\partial F/\partial V = I - \gamma\Pi P + X(\gamma P - E)`
        (:func:`_reduced_newton`)."""
        _, log_pi, log_p, log_in = aux
        gamma, PT = self.gamma, self.PT
        J = self.eye - gamma * self.policy_matrix(log_pi)
        if gamma > 0.0:
            with np.errstate(divide="ignore", invalid="ignore"):
                log_x = self.log_gamma + np.log(PT.data) + log_p[PT.indices] - log_in[self.PT_rows]
            x = np.where(np.isfinite(log_x), np.exp(np.minimum(log_x, 0.0)), 0.0)
            X = sp.csr_matrix((x, PT.indices, PT.indptr), shape=PT.shape)
            J = J + gamma * (X @ self.P) - X @ self.E
        return sp.csc_matrix(J)


def _reduced_newton(
    reduced: _Reduced, V0: np.ndarray | None = None, max_steps: int = NEWTON_MAX_STEPS
):
    r"""Newton's method on the flow equations :math:`F(V) = 0` of :class:`_Reduced`.

    Jacobian (derived; :math:`\Pi P` the state-to-state kernel of
    :math:`\pi = \operatorname{softmax}(z)`, :math:`E` the pair-to-state indicator,
    :math:`X[s,(s',a')] = \gamma P(s|s',a')\,p(s',a')/\mu_{\rm in}(s)` the share of the inflow of
    s that comes from :math:`(s',a')`, formed in log space, so at most 1): from
    :math:`\partial L/\partial V = \eta\gamma\Pi P`, :math:`\partial\log p/\partial V =
    \eta(\gamma P - E)` and :math:`\partial\log\mu_{\rm in}/\partial\log p = X`,

    .. math::

        \frac{\partial F}{\partial V} = -\eta\,\big(I - \gamma\Pi P + X(\gamma P - E)\big),

    whose pattern (successors, predecessors, states that share a predecessor) is symmetric: one
    sparse LU per step (:func:`exactrl._duals.sparse_lu`). Steps are halved until
    :math:`\|F\|_2^2` falls by the Armijo factor :math:`1 - 10^{-4} t`.

    Start: ``V0`` if given (the warm start of :func:`_continuation`); else, as in
    :func:`exactrl.qreps._reduced_newton`, V solving the soft Bellman equation
    :math:`\eta V = L(V) - \ell_0` for the state distribution :math:`\ell_0 = \log\sum_a p_0` of
    :math:`p_0` to :data:`NEWTON_START_TOL` by soft policy iteration (Newton in V, one LU of
    :math:`I - \gamma\Pi P` per step; globally convergent: a γ-contraction); second candidate:
    :math:`\ell` the log occupancy of its soft policy :math:`\pi` (a transposed solve with that
    LU) and V corrected for it by one more step. For that pair the outflow
    :math:`p = \pi e^\ell` meets the inflow exactly up to the change of :math:`\pi` with V; the
    candidate with the smaller :math:`\|F\|_2` is used.

    Returns ``(V, steps, start_steps, factorizations, residual)``, ``residual`` the largest
    :math:`|F|` (log space: a relative error of the flows) relative to
    :math:`1 + \eta\|V\|_\infty + \|\log\mu_{\rm in}\|_\infty` (the size of the terms it
    is a difference of), or None when a factorization fails or a value is not finite.
    """
    eta, gamma = reduced.eta, reduced.gamma
    start_steps = factorizations = 0
    if V0 is not None:
        V = V0
        F, aux = reduced.residual(V)
        merit = float(F @ F)
    else:
        ell = reduced.mu0_log
        V = np.zeros(reduced.n)
        try:
            for _ in range(max_steps):
                F1, aux = reduced.residual(V, ell)
                if not np.all(np.isfinite(F1)):
                    return None
                J11 = reduced.eye - gamma * reduced.policy_matrix(aux[1])
                lu = sparse_lu(sp.csc_matrix(J11), symmetric=False)
                factorizations += 1
                if np.max(np.abs(F1)) <= NEWTON_START_TOL * eta * (1.0 + np.max(np.abs(V))):
                    break  # with the factorization at this V, for the occupancy below
                V = V + lu.solve(F1) / eta
                start_steps += 1
        except RuntimeError:  # a singular factorization
            return None
        F, aux = reduced.residual(V)
        merit = float(F @ F)
        occupancy = lu.solve(reduced.nu_term, trans="T")
        with np.errstate(divide="ignore", invalid="ignore", over="ignore"):
            ell_b = np.log(np.maximum(occupancy, np.finfo(np.float64).tiny))
            V_b = V + lu.solve(F1 - (ell_b - ell)) / eta
            F_b, aux_b = reduced.residual(V_b)
            merit_b = float(F_b @ F_b)
        if np.isfinite(merit_b) and merit_b < merit:
            V, F, aux, merit = V_b, F_b, aux_b, merit_b
    residual = _scaled(F, V, aux, eta)
    steps = 0
    while residual > NEWTON_TOL and steps < max_steps and np.isfinite(merit):
        try:
            lu = sparse_lu(reduced.jacobian(aux), symmetric=True)
        except RuntimeError:
            return None
        factorizations += 1
        dV = lu.solve(F) / eta
        if not np.all(np.isfinite(dV)):
            return None
        t = 1.0
        for _ in range(40):
            V_new = V + t * dV
            with np.errstate(over="ignore", invalid="ignore"):
                F_new, aux_new = reduced.residual(V_new)
                merit_new = float(F_new @ F_new)
            if np.isfinite(merit_new) and merit_new <= (1.0 - 1e-4 * t) * merit:
                break
            t /= 2
        else:
            break  # no decrease: the roundoff floor (or a failure, judged by the caller)
        V, F, aux, merit = V_new, F_new, aux_new, merit_new
        residual = _scaled(F, V, aux, eta)
        steps += 1
    return V, steps, start_steps, factorizations, residual


def _scaled(F, V, aux, eta):
    """max |F| relative to the size of the logs it is a difference of (a few roundoffs)."""
    size = 1.0 + eta * float(np.max(np.abs(V))) + float(np.max(np.abs(aux[3])))
    return float(np.max(np.abs(F))) / size


def _certify(mdp, log_p0, eta, theta0, reduced, V, kernel):
    """theta (V on the demanded states, ``theta0`` elsewhere) and its log flow residual, from the
    dual's own definitions (:func:`_parts`), not from the flow equations solved."""
    theta = np.array(theta0, dtype=np.float64)
    theta[reduced.states] = V
    _, _, logits, _, lse = _parts(theta, mdp, None, log_p0, eta)
    return theta, _log_flow_residual(mdp, logits - lse, kernel)


def _continuation(mdp, log_p0, eta):
    r"""The Newton route at :math:`\eta / 2^j`, :math:`j =` :data:`CONTINUATION_STEPS`, then at
    larger η warm-started from the last solved one, doubling η while that works and taking
    smaller ratios (square roots) where it does not; at most :data:`CONTINUATION_MAX_SOLVES`
    solves. Returns the output of :func:`_reduced_newton` at ``eta`` (its counts summed over
    the solves), or None."""
    level, V, ratio = eta / 2**CONTINUATION_STEPS, None, 2.0
    totals, target = np.zeros(3, dtype=int), level
    for _ in range(CONTINUATION_MAX_SOLVES):
        out = _reduced_newton(_Reduced(mdp, log_p0, target), V0=V)
        if out is not None:
            totals += out[1:4]
        if out is not None and out[4] <= CONTINUATION_TOL:
            V, level = out[0], target
            if level >= eta:
                return (V, *(int(x) for x in totals), out[4])
            ratio = min(2.0, ratio * ratio)
        elif V is None:
            return None  # the first level has no warm start to fall back on
        else:
            ratio = np.sqrt(ratio)
        target = min(eta, level * ratio)
    return None


def _newton_route(mdp, log_p0, eta, theta0, tabular, kernel, info):
    """``(theta, "")`` from the Newton route on the flow equations, certified, or
    ``(None, why not)``."""
    if not tabular:
        return None, "features are not tabular"
    if mdp.gamma >= 1.0:
        return None, "gamma = 1 (the average-reward form)"
    reduced = _Reduced(mdp, log_p0, eta)
    if not reduced.applicable:
        return None, "p0 has mass at a state no flow reaches (no minimizer)"
    out = _reduced_newton(reduced)
    flow, theta = float("inf"), None
    if out is not None:
        theta, flow = _certify(mdp, log_p0, eta, theta0, reduced, out[0], kernel)
    if not flow <= FLOW_TOL:
        # Continuation: far from the answer at large eta the Jacobian can be singular to
        # float64 (flows e^-100 apart); solve at smaller eta and warm-start upwards.
        info["continuation"] = True
        out = _continuation(mdp, log_p0, eta)
        if out is None:
            return None, "no certified point, also with a continuation in eta"
        theta, flow = _certify(mdp, log_p0, eta, theta0, reduced, out[0], kernel)
    _, steps, start_steps, factorizations, residual = out
    if not flow <= FLOW_TOL:
        return None, (
            f"flow residual {flow:.3g} > {FLOW_TOL:g} after {steps} Newton steps (reduced "
            f"residual {residual:.3g}, with a continuation in eta)"
        )
    info.update(
        route="newton",
        newton_steps=steps,
        start_steps=start_steps,
        factorizations=factorizations,
        reduced_residual=residual,
    )
    return theta, ""


def _polish_affordable(mdp, psi, k: int) -> bool:
    r"""Whether the Newton polish's sparse LU is cheap: :math:`k \le` :data:`POLISH_MAX_VARIABLES`,
    or up to :data:`POLISH_MAX_SPARSE_VARIABLES` with a Hessian pattern
    (:math:`N^\top N`, :math:`N = (\gamma P - E)\psi`) of at most
    :data:`POLISH_MAX_ROW_NONZEROS` entries per row."""
    if k <= POLISH_MAX_VARIABLES:
        return True
    if k > POLISH_MAX_SPARSE_VARIABLES:
        return False
    S, A = mdp.num_states, mdp.num_actions
    E = sp.csr_matrix(
        (np.ones(S * A), (np.arange(S * A), np.repeat(np.arange(S), A))), shape=(S * A, S)
    )
    N = (mdp.gamma * mdp.P - E).tocsr()
    if psi is not None:
        N = sp.csr_matrix(N @ psi)
    pattern = sp.csr_matrix((np.ones(N.nnz), N.indices, N.indptr), shape=N.shape)
    return (pattern.T @ pattern).nnz <= POLISH_MAX_ROW_NONZEROS * k


def _check_positive(name, value):
    if not isinstance(value, int | float | np.floating | np.integer) or not (
        np.isfinite(value) and value > 0
    ):
        raise InvalidInputError(f"{name} must be a positive finite number; got {value!r}")
    return float(value)


def reps_step(
    mdp: TabularMDP,
    *,
    eta: float | None = None,
    epsilon: float | None = None,
    psi: sp.csr_matrix | np.ndarray | None = None,
    log_p0: np.ndarray | None = None,
    theta0: np.ndarray | None = None,
    tol: float = 1e-10,
    max_iter: int = 10_000,
) -> DualStep:
    r"""One exact REPS step, regularized (``eta``) or constrained (``epsilon``): give exactly one.

    Two routes for each regularized step (``extras["route"]``; a constrained step solves
    regularized steps inside its root-finding on η). Tabular ψ with γ < 1: Newton's method on
    the log-space flow equations in V, one sparse LU per step (module docstring, "Tabular
    steps"). Otherwise, or if that fails to certify: L-BFGS-B on the dual, then a Newton polish.
    Either way the answer is certified by the same check, the flow residual computed from the
    dual's own definitions.

    Parameters
    ----------
    mdp : TabularMDP
        Any γ in [0, 1] (γ = 1: average reward).
    eta : float, optional
        Fixed inverse temperature (regularized form).
    epsilon : float, optional
        KL bound (constrained form, η learned from :math:`\eta_0 = 1`).
    psi : sparse or ndarray, shape (S, k), optional
        State features; tabular by default.
    log_p0 : ndarray, shape (S, A), optional
        Log of the reference distribution; default the occupancy of the uniform policy.
    theta0 : ndarray, shape (k,), optional
        Start (default 0).
    tol, max_iter
        L-BFGS-B's gtol and iteration limit (L-BFGS route). The L-BFGS-B point is then polished by
        Newton's method (one sparse LU of the Hessian per step) up to :data:`POLISH_MAX_VARIABLES`
        parameters, and up to :data:`POLISH_MAX_SPARSE_VARIABLES` where the Hessian is sparse
        (:data:`POLISH_MAX_ROW_NONZEROS`; a 10^5-state maze: two steps, flow residual 4e-15).

    Returns
    -------
    DualStep
        ``Q`` is None; ``certificate``: ``flow_residual`` (log space, tabular ψ; otherwise the
        largest feature residual), ``feature_residual``, ``grad_norm``, ``duality_gap``,
        ``gauge``, ``kl`` and, constrained, ``kl_slack`` :math:`= \varepsilon - D(p^*\|p_0)`.
        ``iterations``: the Newton steps of the Newton route (start and joint phases), or the
        L-BFGS-B iterations. ``extras``: ``route`` (``"newton"`` or ``"lbfgs"``),
        ``newton_steps`` (joint Newton steps, or polish steps), ``start_steps``,
        ``factorizations`` (the Newton route's sparse LUs), ``lbfgs_iterations``,
        ``reduced_residual`` (the flow equations' largest relative residual; NaN on the L-BFGS
        route), ``newton_failure`` (why the Newton route was not used, "" if it was),
        ``continuation`` (whether the Newton route needed its continuation in η).

    Raises
    ------
    InvalidInputError
        Not exactly one of eta/epsilon, bad shapes, or (tabular) a state the flow reaches with no
        p0 mass.
    SolverError
        L-BFGS-B did not converge, or the learned η sits on its lower bound (KL constraint
        inactive).

    Examples
    --------
    >>> from exactrl import envs
    >>> step = reps_step(envs.make("nchain"), eta=5.0)
    >>> step.certificate["flow_residual"] < FLOW_TOL, abs(step.certificate["duality_gap"]) < 1e-8
    (True, True)
    >>> step.extras["route"]
    'newton'
    """
    return _reps_step(
        mdp,
        eta=eta,
        epsilon=epsilon,
        psi=psi,
        log_p0=log_p0,
        theta0=theta0,
        tol=tol,
        max_iter=max_iter,
        route="auto",
    )


def _reps_step(
    mdp: TabularMDP,
    *,
    eta=None,
    epsilon=None,
    psi=None,
    log_p0=None,
    theta0=None,
    tol: float = 1e-10,
    max_iter: int = 10_000,
    route: str = "auto",
) -> DualStep:
    """:func:`reps_step` with the route chosen: one of :data:`ROUTES` (tests, benchmarks)."""
    if route not in ROUTES:
        raise InvalidInputError(f"route must be one of {ROUTES}; got {route!r}")
    S, A = mdp.num_states, mdp.num_actions
    if (eta is None) == (epsilon is None):
        raise InvalidInputError(
            "reps_step needs exactly one of eta (regularized REPS) or epsilon (KL-constrained "
            f"REPS); got eta={eta!r}, epsilon={epsilon!r}"
        )
    constrained = epsilon is not None
    if constrained:
        epsilon = _check_positive("epsilon", epsilon)
    else:
        eta = _check_positive("eta", eta)
    psi = None if psi is None else check_psi(psi, mdp)
    if psi is not None and is_identity(psi):
        psi = None
    tabular = psi is None
    if log_p0 is None:
        log_p0 = log_occupancy(mdp, mdp.uniform_policy())
    else:
        log_p0 = np.asarray(log_p0, dtype=np.float64)
        if log_p0.shape == (S * A,):
            log_p0 = log_p0.reshape(S, A)
        log_p0 = check_log_distribution("log_p0", log_p0, (S, A))
        check_reference_support(mdp, log_p0, "log_p0")
    if tabular:
        supported = np.isfinite(log_p0)
        demand = demanded_states(mdp, supported.ravel())
        bad = np.flatnonzero(demand & ~supported.any(axis=1))
        if bad.size:
            s = int(bad[0])
            start = mdp.gamma < 1 and mdp.nu0[s] > 0
            where = "a start state" if start else "reached from a supported pair"
            raise InvalidInputError(
                f"REPS needs p0 mass at every state the flow reaches; state s = {s} "
                f"({where}) "
                f"has none ({bad.size} such state(s)), so the dual decreases without bound (the "
                "primal step is infeasible). Give p0 mass there"
            )
    k = S if tabular else psi.shape[1]
    theta0 = np.zeros(k) if theta0 is None else np.asarray(theta0, dtype=np.float64)
    if theta0.shape != (k,):
        raise InvalidInputError(
            f"theta0 must have shape ({k},) (one per feature); got {theta0.shape}"
        )
    kernel = LogKernel(mdp.P)
    w = gauge_direction(psi, S)
    polish = _polish_affordable(mdp, psi, k)

    info = {
        "route": "lbfgs",
        "newton_steps": 0,
        "start_steps": 0,
        "factorizations": 0,
        "lbfgs_iterations": 0,
        "reduced_residual": float("nan"),
        "newton_failure": "",
        "continuation": False,
    }

    def regularized(inverse_temperature: float, start: np.ndarray):
        info.update(route="lbfgs", newton_steps=0, start_steps=0, factorizations=0)
        info.update(lbfgs_iterations=0, reduced_residual=float("nan"), newton_failure="")
        info["continuation"] = False
        if route != "lbfgs":
            theta, why = _newton_route(
                mdp, log_p0, inverse_temperature, start, tabular, kernel, info
            )
            if theta is not None:
                return theta, None, info["newton_steps"]
            if route == "newton":
                raise SolverError(f"the REPS Newton route failed: {why}")
            info["newton_failure"] = why

        def fun(theta):
            return reps_dual(theta, mdp, psi=psi, log_p0=log_p0, eta=inverse_temperature)

        def merit(theta):
            if tabular:
                logits, lse = _parts(theta, mdp, psi, log_p0, inverse_temperature)[2:5:2]
                return _log_flow_residual(mdp, logits - lse, kernel)
            return float(np.max(np.abs(fun(theta)[1]), initial=0.0))

        theta, result = minimize_dual(fun, start, tol=tol, max_iter=max_iter, what="the REPS dual")
        info["route"] = "lbfgs"
        info["lbfgs_iterations"] = int(result.nit)
        steps = 0
        if polish:
            theta, steps = newton_polish(
                lambda t: fun(t)[1],
                lambda t: _hessian(
                    mdp,
                    psi,
                    _parts(t, mdp, psi, log_p0, inverse_temperature)[3],
                    inverse_temperature,
                    w,
                ),
                merit,
                theta,
                target=FLOW_TOL * 1e-3 if tabular else tol,
            )
        info["newton_steps"] = steps
        return theta, result, steps

    if constrained:
        # min over (theta, eta) = min over eta of [eta * eps + eta * g_reg(theta*; 1/eta)]: for a
        # fixed eta the theta-minimizer is the regularized step at inverse temperature 1/eta, and
        # d/d eta = eps - KL(p_eta || p0) (envelope theorem), increasing in 1/eta. Solve
        # KL = eps by bisection on log(1/eta), each evaluation a certified regularized step.
        cache: dict[float, tuple] = {}

        def kl_at(log_beta: float) -> float:
            beta = float(np.exp(log_beta))
            theta_b, result_b, steps_b = regularized(beta, theta0)
            _, _, logits_b, p_b, lse_b = _parts(theta_b, mdp, psi, log_p0, beta)
            cache[log_beta] = (theta_b, result_b, steps_b, dict(info))
            return kl_divergence(p_b, logits_b - lse_b, log_p0.ravel()) - epsilon

        lo, hi = 0.0, 0.0
        f_lo = f_hi = kl_at(0.0)
        while f_hi < 0.0:
            if hi >= np.log(1.0 / ETA_MIN):
                raise InactiveConstraintError(
                    f"constrained REPS: KL(p || p0) stays below epsilon = {epsilon:g} up to eta = "
                    f"{ETA_MIN:g} (the KL constraint is inactive: the ball holds the LP optimum "
                    "itself); use a smaller epsilon, or solve the LP"
                )
            lo, f_lo = hi, f_hi
            hi += np.log(10.0)
            f_hi = kl_at(hi)
        while f_lo > 0.0:
            hi, f_hi = lo, f_lo
            lo -= np.log(10.0)
            f_lo = kl_at(lo)
        root = (
            scipy.optimize.brentq(kl_at, lo, hi, xtol=1e-13, rtol=1e-13)
            if f_lo < 0 < f_hi
            else (lo if f_lo == 0.0 else hi)
        )
        if root not in cache:
            kl_at(root)
        theta, result, polish_steps, snapshot = cache[root]
        info.update(snapshot)
        scale = float(np.exp(root))
        eta_used = 1.0 / scale
    else:
        theta, result, polish_steps = regularized(eta, theta0)
        eta_used, scale = eta, eta

    V, _, logits, p, lse = _parts(theta, mdp, psi, log_p0, scale)
    shift = 0.0
    if w is not None:
        shift = lse / (scale * (1.0 - mdp.gamma)) if mdp.gamma < 1.0 else -float(mdp.nu0 @ V)
        theta = theta + shift * w
        V, _, logits, p, lse = _parts(theta, mdp, psi, log_p0, scale)
    log_p = logits - lse
    grad, _ = _flow_gradient(mdp, psi, p)
    feature_residual = float(np.max(np.abs(grad), initial=0.0))
    flow = _log_flow_residual(mdp, log_p, kernel) if tabular else feature_residual
    flow_l1 = float(np.sum(np.abs(grad))) if tabular else feature_residual
    accept = FLOW_TOL if tabular else max(tol, FLOW_TOL)
    # Accepted on the flow residual in log space, or else on its linear (total-variation) form:
    # on the L-BFGS route (features, gamma = 1, or a Newton failure) states with mass below
    # ~1e-12 may keep a log residual above FLOW_TOL, and so may steps too large or too dense to
    # polish (_polish_affordable); reported in the certificate, status "inaccurate" then.
    status = "optimal" if flow <= accept else "inaccurate"
    if not (flow <= accept or flow_l1 <= accept):
        why = info["newton_failure"]
        tried = f" (the Newton route: {why})" if why else ""
        measure = "flow residual" if tabular else "largest gradient entry"
        done = (
            f"{result.nit} L-BFGS-B iterations ({result.message}) and {polish_steps} Newton steps"
            if result is not None
            else f"{polish_steps} Newton steps"
        )
        raise SolverError(
            f"REPS step did not converge: {measure} = {flow:.3g} > {accept:g} after {done}"
            f"{tried}; try a smaller eta (--eta) or (from Python) a p0 with more mass where the "
            "flow goes"
        )
    kl = kl_divergence(p, log_p, log_p0.ravel())
    reward = float(p @ mdp.finite_r.ravel())
    if constrained:
        objective = eta_used * epsilon + eta_used * lse + (1.0 - mdp.gamma) * float(mdp.nu0 @ V)
        primal = reward
    else:
        objective = lse / eta_used + (1.0 - mdp.gamma) * float(mdp.nu0 @ V)
        primal = reward - kl / eta_used
    log_p = log_p.reshape(S, A)
    row = row_logsumexp(log_p)
    # States without mass get the uniform policy over their feasible actions.
    with np.errstate(invalid="ignore", divide="ignore"):
        uniform = np.log(mdp.uniform_policy())
        log_policy = np.where(np.isfinite(row)[:, None], log_p - row[:, None], uniform)
    certificate = {
        "flow_residual": flow,
        "flow_l1": flow_l1,
        "feature_residual": feature_residual,
        "grad_norm": float(np.linalg.norm(grad)),
        "duality_gap": objective - primal,
        "gauge": shift,
        "kl": kl,
    }
    if constrained:
        certificate["kl_slack"] = epsilon - kl
    return DualStep(
        theta=theta,
        Q=None,
        V=V,
        p=p.reshape(S, A),
        policy=np.exp(log_policy),
        objective=objective,
        primal_value=primal,
        certificate=certificate,
        iterations=int(result.nit)
        if result is not None
        else info["newton_steps"] + info["start_steps"],
        eta=eta_used,
        log_p=log_p,
        log_policy=log_policy,
        status=status,
        extras=info,
    )


def reps(
    mdp: TabularMDP,
    *,
    eta: float | None = None,
    epsilon: float | None = None,
    iterations: int = DEFAULT_ITERATIONS,
    psi: sp.csr_matrix | np.ndarray | None = None,
    pi0: np.ndarray | None = None,
    tol: float = 1e-10,
    step: Callable[..., DualStep] = reps_step,
) -> Solution:
    r"""Iterated REPS: K exact steps, :math:`p_{k+1} \propto p_k e^{\eta\delta_k}`,
    :math:`\pi_{k+1} \propto p_{k+1}`.

    Regularized with ``eta`` (default :data:`DEFAULT_ETA` when neither is given) or constrained
    with ``epsilon``. Starts from :math:`\pi_0` (uniform over the feasible actions, or ``pi0``,
    which must put no mass on an infeasible action) and its occupancy measure.

    Defaults (measured on NChain, γ = 0.99, this machine): η = 10, K = 20 reach the optimal
    policy with :math:`J(\pi_K) = V^*(\nu_0)` to about 1e-12 relative in about 0.1 s (the gap is
    below 1e-3 relative after two steps).

    Returns
    -------
    Solution
        ``algorithm="reps"``, ``Q = r + γ P V`` of the last step's V (REPS has no Q of its own;
        ``-inf`` on infeasible pairs), ``V``, ``policy``, ``objective`` of the last step;
        ``status`` = ``extras["steps_status"]``: ``"optimal"`` when every step was solved and
        certified, not that π_K is optimal (``extras["converged"]``,
        :func:`exactrl._duals.convergence`); ``certificate``: the last step's plus
        ``policy_gap`` :math:`= J^* - J(\pi_K)` and, regularized with tabular ψ only,
        ``gap_bound`` :math:`= D(p^\star\|p_0)/(\eta K)` in J units (each step is then the
        proximal point step of the LP; with features it is not, and no bound is reported);
        ``extras``: ``steps_status``, ``converged``, ``convergence_tol``, ``history``, ``eta``
        (the last, learned if constrained), ``epsilon``, ``steps``, ``p``, ``lbfgs_iterations``,
        ``routes`` (the routes of :func:`reps_step` the steps took).

    Examples
    --------
    >>> from exactrl import envs
    >>> solution = reps(envs.make("nchain"))
    >>> solution.certificate["policy_gap"] < 1e-9
    True
    """
    t0 = time.perf_counter()
    if eta is None and epsilon is None:
        eta = DEFAULT_ETA
    if eta is not None and epsilon is not None:
        raise InvalidInputError(
            f"reps needs exactly one of eta or epsilon; got eta={eta!r}, epsilon={epsilon!r}"
        )
    K = check_iterations(iterations)
    policy0 = check_policy0(mdp, pi0)
    dp.require_stationary_optimum(mdp, "reps", policy0)  # gamma = 1: weakly communicating
    log_p = log_occupancy(mdp, policy0)
    log_p_start = log_p
    J_star, pi_star = optimal_reference(mdp)
    history = [dp.policy_value(mdp, policy0)]
    theta, last, total = None, None, 0
    stopped = None
    routes: set[str] = set()
    statuses: list[str] = []
    for k in range(K):
        try:
            current = step(
                mdp, eta=eta, epsilon=epsilon, psi=psi, log_p0=log_p, theta0=theta, tol=tol
            )
        except InactiveConstraintError:
            if last is None:
                raise
            stopped = k  # the KL ball around p_k holds the LP optimum: converged
            break
        last = current
        statuses.append(last.status)
        routes.add(last.extras.get("route", "custom"))
        log_p = last.log_p if last.log_p is not None else safe_log(last.p)
        theta = np.asarray(last.theta)
        total += int(last.iterations)
        history.append(dp.policy_value(mdp, last.policy))
    certificate = dict(last.certificate)
    certificate["policy_gap"] = J_star - history[-1]
    if epsilon is None and (psi is None or is_identity(check_psi(psi, mdp))):
        # The proximal-point bound of exact LP steps: tabular psi only (with features p_k is
        # not an occupancy measure and the bound fails), so it is not reported there.
        p_star = dp.occupancy_measure(mdp, pi_star)
        D = kl_divergence(p_star.ravel(), safe_log(p_star).ravel(), log_p_start.ravel())
        units = 1.0 if mdp.gamma == 1.0 else 1.0 / (1.0 - mdp.gamma)
        certificate["gap_bound"] = units * D / (eta * K)
    V = np.asarray(last.V)
    summary, status = convergence(J_star, history[-1], statuses)
    return Solution(
        algorithm="reps",
        V=V,
        Q=mdp.backup(V),
        policy=last.policy,
        objective=last.objective,
        certificate=certificate,
        solver=_solver_name(routes) if step is reps_step else getattr(step, "__module__", "custom"),
        status=status,
        iterations=K,
        time_s=time.perf_counter() - t0,
        extras={
            **summary,
            "history": np.array(history),
            "eta": float(last.eta),
            "epsilon": float("nan") if epsilon is None else float(epsilon),
            "steps": K,
            "p": np.asarray(last.p),
            "lbfgs_iterations": total,
            "stopped_at": K if stopped is None else stopped,
            "routes": sorted(routes),
        },
    )


def _solver_name(routes: set[str]) -> str:
    """The ``solver`` of :func:`reps`: which routes of :func:`reps_step` its steps took."""
    names = {"newton": "exactrl/log-flow-Newton (SuperLU)", "lbfgs": "scipy/L-BFGS-B"}
    return " + ".join(names.get(route, route) for route in sorted(routes))
