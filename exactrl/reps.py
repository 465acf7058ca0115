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
    DualStep,
    LogKernel,
    check_iterations,
    check_log_distribution,
    check_policy0,
    demanded_states,
    gauge_direction,
    kl_divergence,
    log_occupancy,
    minimize_dual,
    newton_polish,
    optimal_reference,
    row_logsumexp,
    safe_log,
    softmax_weights,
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
    >>> reps_dual(np.array([4.0]), mdp, psi=None, log_p0=np.zeros((1, 1)), eta=3.0)
    (1.0, array([0.]))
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
    >>> reps_constrained_dual(np.array([4.0, 2.0]), mdp, psi=None, log_p0=np.zeros((1, 1)),
    ...                       epsilon=0.1)
    (1.2, array([0. , 0.1]))
    """
    x = np.asarray(x, dtype=np.float64)
    theta, eta = x[:-1], float(x[-1])
    if not eta > 0.0:
        raise InvalidInputError(f"eta (the last entry of x) must be positive; got {eta!r}")
    log_p0 = np.asarray(log_p0, dtype=np.float64)
    V, delta, _, p, lse = _parts(theta, mdp, psi, log_p0, 1.0 / eta)
    grad, _ = _flow_gradient(mdp, psi, p)
    value = eta * epsilon + eta * lse + (1.0 - mdp.gamma) * float(mdp.nu0 @ V)
    grad_eta = epsilon + lse - float(p @ delta.ravel()) / eta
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
        L-BFGS-B's gtol and iteration limit. The L-BFGS-B point is then polished by Newton's
        method (one sparse LU of the Hessian per step) up to :data:`POLISH_MAX_VARIABLES`
        parameters, and up to :data:`POLISH_MAX_SPARSE_VARIABLES` where the Hessian is sparse
        (:data:`POLISH_MAX_ROW_NONZEROS`; a 10^5-state maze: two steps, flow residual 4e-15).

    Returns
    -------
    DualStep
        ``Q`` is None; ``certificate``: ``flow_residual`` (log space, tabular ψ; otherwise the
        largest feature residual), ``feature_residual``, ``grad_norm``, ``duality_gap``,
        ``gauge``, ``kl`` and, constrained, ``kl_slack`` :math:`= \varepsilon - D(p^*\|p_0)`.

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
    """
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
        log_p0 = log_occupancy(mdp, np.full((S, A), 1.0 / A))
    else:
        log_p0 = np.asarray(log_p0, dtype=np.float64)
        if log_p0.shape == (S * A,):
            log_p0 = log_p0.reshape(S, A)
        log_p0 = check_log_distribution("log_p0", log_p0, (S, A))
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

    def regularized(inverse_temperature: float, start: np.ndarray):
        def fun(theta):
            return reps_dual(theta, mdp, psi=psi, log_p0=log_p0, eta=inverse_temperature)

        def merit(theta):
            if tabular:
                logits, lse = _parts(theta, mdp, psi, log_p0, inverse_temperature)[2:5:2]
                return _log_flow_residual(mdp, logits - lse, kernel)
            return float(np.max(np.abs(fun(theta)[1]), initial=0.0))

        theta, result = minimize_dual(fun, start, tol=tol, max_iter=max_iter, what="the REPS dual")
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
            cache[log_beta] = (theta_b, result_b, steps_b)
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
        theta, result, polish_steps = cache[root]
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
    # REPS has no log-space Newton yet, so states with mass below ~1e-12 may keep a log
    # residual above FLOW_TOL, and so may steps too large or too dense to polish
    # (_polish_affordable); reported in the certificate, status "inaccurate" then.
    status = "optimal" if flow <= accept else "inaccurate"
    if not (flow <= accept or flow_l1 <= accept):
        measure = "flow residual" if tabular else "largest gradient entry"
        raise SolverError(
            f"REPS step did not converge: {measure}"
            f" = {flow:.3g} > {accept:g} after {result.nit} L-BFGS-B iterations "
            f"({result.message}) and {polish_steps} Newton steps; try a smaller eta or a p0 with "
            "more mass where the flow goes"
        )
    kl = kl_divergence(p, log_p, log_p0.ravel())
    reward = float(p @ mdp.r.ravel())
    if constrained:
        objective = eta_used * epsilon + eta_used * lse + (1.0 - mdp.gamma) * float(mdp.nu0 @ V)
        primal = reward
    else:
        objective = lse / eta_used + (1.0 - mdp.gamma) * float(mdp.nu0 @ V)
        primal = reward - kl / eta_used
    log_p = log_p.reshape(S, A)
    row = row_logsumexp(log_p)
    with np.errstate(invalid="ignore"):
        log_policy = np.where(np.isfinite(row)[:, None], log_p - row[:, None], -np.log(A))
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
        iterations=int(result.nit),
        eta=eta_used,
        log_p=log_p,
        log_policy=log_policy,
        status=status,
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
    with ``epsilon``. Starts from :math:`\pi_0` (uniform) and its occupancy measure.

    Defaults (measured on NChain, γ = 0.99, this machine): η = 10, K = 20 reach the optimal
    policy with :math:`J(\pi_K) = V^*(\nu_0)` to about 1e-12 relative in about 0.1 s (the gap is
    below 1e-3 relative after two steps).

    Returns
    -------
    Solution
        ``algorithm="reps"``, ``Q = r + γ P V`` of the last step's V (REPS has no Q of its own),
        ``V``, ``policy``, ``objective`` of the last step; ``certificate``: the last step's plus
        ``policy_gap`` :math:`= J^* - J(\pi_K)` and, regularized, ``gap_bound``
        :math:`= D(p^\star\|p_0)/(\eta K)` in J units (tabular ψ: each step is the proximal point
        step of the LP); ``extras``: ``history``, ``eta`` (the last, learned if constrained),
        ``epsilon``, ``steps``, ``p``, ``lbfgs_iterations``.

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
    log_p = log_occupancy(mdp, policy0)
    log_p_start = log_p
    J_star, pi_star = optimal_reference(mdp)
    history = [dp.policy_value(mdp, policy0)]
    theta, last, total = None, None, 0
    stopped = None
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
        log_p = last.log_p if last.log_p is not None else safe_log(last.p)
        theta = np.asarray(last.theta)
        total += int(last.iterations)
        history.append(dp.policy_value(mdp, last.policy))
    certificate = dict(last.certificate)
    certificate["policy_gap"] = J_star - history[-1]
    if epsilon is None:
        p_star = dp.occupancy_measure(mdp, pi_star)
        D = kl_divergence(p_star.ravel(), safe_log(p_star).ravel(), log_p_start.ravel())
        units = 1.0 if mdp.gamma == 1.0 else 1.0 / (1.0 - mdp.gamma)
        certificate["gap_bound"] = units * D / (eta * K)
    V = np.asarray(last.V)
    return Solution(
        algorithm="reps",
        V=V,
        Q=mdp.backup(V),
        policy=last.policy,
        objective=last.objective,
        certificate=certificate,
        solver="scipy/L-BFGS-B" if step is reps_step else getattr(step, "__module__", "custom"),
        status=last.status,
        iterations=K,
        time_s=time.perf_counter() - t0,
        extras={
            "history": np.array(history),
            "eta": float(last.eta),
            "epsilon": float("nan") if epsilon is None else float(epsilon),
            "steps": K,
            "p": np.asarray(last.p),
            "lbfgs_iterations": total,
            "stopped_at": K if stopped is None else stopped,
        },
    )
