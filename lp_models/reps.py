r"""REPS as conic programs: the primal over occupancy measures and the dual, two CVXPY problems.

Relative Entropy Policy Search (Peters et al. 2010) replaces the occupancy-measure LP by an
entropy-regularized (or entropy-constrained) problem whose constraints only match state features.
With :math:`E \in \{0,1\}^{SA \times S}`, :math:`E_{(s,a),s} = 1`, the flow operator
:math:`F = (E - \gamma P)^\top` (shape ``(S, S*A)``), state features :math:`\psi` (shape
``(S, k)``) and a reference distribution :math:`p_0` over state-action pairs (``DESIGN.md``,
"REPS"):

**Regularized REPS (fixed η > 0).**

.. math::

    \max_{p \ge 0}\; \langle p, r\rangle - \frac1\eta \mathrm{KL}(p \,\|\, p_0)
    \quad\text{s.t.}\quad \psi^\top F p = (1-\gamma)\,\psi^\top \nu_0, \qquad \mathbf 1^\top p = 1 .

**Constrained REPS (KL ≤ ε, η learned).**

.. math::

    \max_{p \ge 0}\; \langle p, r\rangle
    \quad\text{s.t.}\quad \mathrm{KL}(p \,\|\, p_0) \le \varepsilon,\quad
    \psi^\top F p = (1-\gamma)\,\psi^\top \nu_0, \quad \mathbf 1^\top p = 1 .

:math:`\mathrm{KL}(p\|p_0) = \sum p \log(p/p_0)` is summed with ``cp.rel_entr`` over the support of
:math:`p_0` only: a pair with :math:`p_0 = 0` must carry :math:`p = 0` (else the KL is infinite),
so it is simply not a variable. With :math:`\sum p = \sum p_0 = 1` this is the paper's
unnormalized divergence :math:`D(p\|p_k)` (its extra terms :math:`-\sum p + \sum p_k` vanish).

**The duals.** Put multipliers θ on the feature constraint (so that :math:`V_\theta = \psi\theta`
appears) and λ on the normalization. The Lagrangian is

.. math::

    \langle p,\, \delta_\theta - \lambda \mathbf 1\rangle - \tfrac1\eta \mathrm{KL}(p\|p_0)
    + (1-\gamma)\langle \nu_0, V_\theta\rangle + \lambda,
    \qquad \delta_\theta = r + \gamma P V_\theta - E V_\theta = r - F^\top V_\theta ,

and :math:`\sup_{p \ge 0} \langle p, x\rangle - \frac1\eta \sum p\log(p/p_0) = \frac1\eta \sum
p_0 e^{\eta x - 1}`; minimizing over λ then gives :math:`\lambda = \frac1\eta \log\sum p_0
e^{\eta\delta}` and the dual of ``DESIGN.md``,

.. math::

    g(\theta) = \frac1\eta \log \sum_{s,a} p_0(s,a)\, e^{\eta\,\delta_\theta(s,a)}
      + (1-\gamma)\langle \nu_0, V_\theta\rangle,
    \qquad p^*(s,a) = \frac{p_0(s,a)\, e^{\eta\,\delta_{\theta^*}(s,a)}}
      {\sum p_0\, e^{\eta\,\delta_{\theta^*}}} .

For the constrained problem a multiplier η ≥ 0 on the KL constraint turns the inner supremum into
:math:`\eta \log\sum p_0 e^{\delta/\eta}`, the perspective of the log-sum-exp, which is jointly
convex in (θ, η):

.. math::

    g(\theta, \eta) = \eta\,\varepsilon
      + \eta \log \sum_{s,a} p_0(s,a)\, e^{\delta_\theta(s,a)/\eta}
      + (1-\gamma)\langle \nu_0, V_\theta\rangle, \qquad
    p^* \propto p_0\, e^{\delta_{\theta^*}/\eta^*} .

(The paper's :math:`\eta\log\sum p_k \exp(\varepsilon + \delta/\eta)` is the same expression
without the :math:`(1-\gamma)\langle\nu_0, V\rangle` term, which its OCR drops.) In CVXPY the
regularized dual is one ``cp.log_sum_exp`` of :math:`\eta\delta_\theta + \log p_0` over the support
of :math:`p_0`; the perspective is written with exponential cones,
:math:`t \ge \eta \log\sum p_0 e^{\delta/\eta} \iff \exists u:\ \eta\, e^{(\delta_i - t)/\eta} \le
u_i,\ \sum_i p_{0,i} u_i \le \eta` (``cp.constraints.ExpCone(δ - t, η, u)``).

**Gauge.** If the constant vector lies in the span of ψ (tabular features, or any ψ with a
constant column), :math:`V + c\mathbf 1` changes :math:`\delta` by :math:`-(1-\gamma)c` and g not
at all: the dual is flat along that direction. The dual problem pins it with the linear constraint
:math:`\frac1S \mathbf 1^\top \psi\theta = 0`; the returned V is then shifted to the gauge of the
L-BFGS version (:mod:`exactrl.reps`), :math:`\sum p_0 e^{\eta\delta} = 1` (regularized) or
:math:`\sum p_0 e^{\delta/\eta} = 1` (constrained), so that :math:`g^* = \eta\varepsilon\,[\text{if
constrained}] + (1-\gamma)\langle\nu_0, V^*\rangle`. For γ = 1 the shift leaves δ unchanged and g
has no ν0 term; V is then shifted to :math:`\langle\nu_0, V\rangle = 0` (as :mod:`exactrl._duals`).

**Certificate.** Both problems are solved; the certificate ties them together: the duality gap
between the primal value at :math:`p^*` and the dual value at θ* (both recomputed in NumPy from the
returned points), the feature-flow residual of :math:`p^*` (primal feasibility) and of
:math:`p_{\theta^*}` (the dual's gradient, i.e. stationarity), the distance between :math:`p^*` and
:math:`p_{\theta^*}`, the KL and, for the constrained problem, its slack and the distance between
η* of the dual and the multiplier of the KL constraint in the primal.

**Size.** Each pair of the support of :math:`p_0` is one exponential cone in each problem, so the
models are slower than the LP (:mod:`lp_models.occupancy`) by a small factor. Measured with
Clarabel (tabular ψ, random sparse MDPs with 4 actions and 4 successors per pair, γ = 0.95, primal
+ dual, 2 CPU cores): see :data:`MEASURED_SECONDS`. Up to about 10^3 states they are the reference;
beyond, use the L-BFGS version :func:`exactrl.reps.reps_step`.

References
----------
.. [1] J. Peters, K. Mülling, Y. Altün, "Relative Entropy Policy Search", AAAI 2010.
.. [2] J. Bas-Serrano, S. Curi, A. Krause, G. Neu, "Logistic Q-Learning", AISTATS 2021, §2
   (the regularized form as mirror descent).
"""

from __future__ import annotations

import dataclasses
import time
from typing import Any

import numpy as np
import scipy.sparse as sp
from scipy.special import logsumexp

from exactrl._duals import (
    DualStep,
    LogKernel,
    check_log_distribution,
    check_reference_support,
    default_log_pi0,
    gauge_direction,
    kl_divergence,
    log_occupancy,
    safe_log,
)
from exactrl.errors import InvalidInputError, SolverError
from exactrl.features import check_psi, is_identity
from exactrl.mdp import TabularMDP
from exactrl.reps import _log_flow_residual
from lp_models.occupancy import _resolve_solver, solve_ladder

__all__ = [
    "CONIC_TOLERANCES",
    "FALLBACK_TOLERANCES",
    "GAUGE_SPAN_TOL",
    "KL_ACTIVE_RTOL",
    "LOG_NORMAL_MIN",
    "MEASURED_SECONDS",
    "STATIC_REGULARIZATION",
    "relative_entropy",
    "reps_step_cvxpy",
]

#: Clarabel settings for the exponential-cone models (its defaults are 1e-8). The gap tolerances
#: are tighter than the LP's (1e-10): the dual's flat directions (rarely visited pairs) make θ
#: accurate only to about sqrt(gap tolerance / curvature), and 1e-12 is what brings p* and the
#: gauge-fixed V within 1e-7 of the L-BFGS answer on the tested MDPs.
CONIC_TOLERANCES: dict[str, float] = {
    "tol_gap_abs": 1e-12,
    "tol_gap_rel": 1e-12,
    "tol_feas": 1e-10,
    "tol_ktratio": 1e-8,
}

#: Tried when Clarabel stalls at :data:`CONIC_TOLERANCES` (status "optimal_inaccurate"): those of
#: the LP (:data:`lp_models.CLARABEL_TOLERANCES`). The tolerance met is in the certificate
#: (``solver_tol``).
FALLBACK_TOLERANCES: dict[str, float] = {
    "tol_gap_abs": 1e-10,
    "tol_gap_rel": 1e-10,
    "tol_feas": 1e-8,
    "tol_ktratio": 1e-8,
}

#: Clarabel's static regularization (its default is 1e-8) in the second attempt (the first, for
#: Q-REPS): smaller, it lets the KKT solves resolve the 1e-12 gap target on the LBE, where the
#: default stalls as AlmostSolved on about one random MDP in five.
STATIC_REGULARIZATION: dict[str, float] = {"static_regularization_constant": 1e-10}

#: The constrained dual has a minimizer with η > 0 only if the KL bound is active at the primal
#: solution; it counts as inactive when ε − KL(p*) exceeds this fraction of ε.
KL_ACTIVE_RTOL = 1e-6

#: The constant vector is "in the span of the features" (the dual is flat along it, see "Gauge")
#: when the least-squares residual of ``features @ w = 1`` is below this.
GAUGE_SPAN_TOL = 1e-9

#: Seconds for primal + dual with Clarabel, tabular features, A = 4 (module docstring, "Size"),
#: keyed by S: (REPS regularized, Q-REPS). Measured on 2 CPU cores.
MEASURED_SECONDS: dict[int, tuple[float, float]] = {}


# ------------------------------------------------------------------ shared helpers


def check_temperature(name: str, value: Any) -> float:
    """A positive, finite float (η, α, ε); InvalidInputError otherwise."""
    if isinstance(value, bool) or not isinstance(value, int | float | np.integer | np.floating):
        raise InvalidInputError(f"{name} must be a positive number; got {value!r}")
    value = float(value)
    if not (np.isfinite(value) and value > 0.0):
        raise InvalidInputError(f"{name} must be positive and finite; got {name} = {value:g}")
    return value


def default_log_p0(mdp: TabularMDP, log_pi0: np.ndarray) -> np.ndarray:
    r"""The log of the occupancy measure of :math:`\pi_0` (``DESIGN.md``: :math:`p_0` = occupancy
    of :math:`\pi_0`); -inf on pairs it never visits."""
    return log_occupancy(mdp, np.exp(log_pi0))


def solver_options(
    name: str, options: dict[str, Any], max_iter: int | None, *, static_first: bool = False
) -> list[dict[str, Any]]:
    """The option sets to try in turn (see :func:`solve_ladder`); the user's options win.

    Clarabel gets :data:`CONIC_TOLERANCES` with its default static regularization and with
    :data:`STATIC_REGULARIZATION` (in that order, or the reverse with ``static_first``), then
    :data:`FALLBACK_TOLERANCES`; none of these if the user set a tolerance. ``max_iter`` is
    Clarabel's iteration limit.
    """
    user = dict(options)
    if name != "CLARABEL":
        return [user]
    if max_iter is not None:
        user.setdefault("max_iter", int(max_iter))
    if set(user) & {*CONIC_TOLERANCES, *STATIC_REGULARIZATION}:
        return [{**CONIC_TOLERANCES, **user}]
    tight = [dict(CONIC_TOLERANCES), {**CONIC_TOLERANCES, **STATIC_REGULARIZATION}]
    if static_first:
        tight.reverse()
    return [{**tolerances, **user} for tolerances in [*tight, FALLBACK_TOLERANCES]]


#: The smallest log of a normal float64 (log 2.2e-308): references below it underflow when
#: exponentiated, so the models take them in log form (:func:`relative_entropy`).
LOG_NORMAL_MIN = float(np.log(np.finfo(np.float64).tiny))


def relative_entropy(x, log_ref: np.ndarray, scale=None):
    r""":math:`\sum_i x_i \log\big(x_i / (\text{ref}_i\, \text{scale}_i)\big)`, a CVXPY expression,
    with the reference given by its logarithm (``scale``: an optional nonnegative affine
    expression, the state mass of the conditional entropy).

    Where :math:`\text{ref}_i = e^{\log \text{ref}_i}` is a normal float64 it is
    ``rel_entr(x, ref * scale)``; where it would underflow to 0 (log ref < :data:`LOG_NORMAL_MIN`,
    reached by occupancies after a few mirror steps or at γ = 1) it is
    ``rel_entr(x, scale) - log ref * x`` (or ``-entr(x) - log ref * x``), the same function with
    :math:`\log \text{ref}` as a linear coefficient, so nothing takes the log of an underflowed 0.
    """
    import cvxpy as cp

    log_ref = np.asarray(log_ref, dtype=np.float64)
    normal = np.flatnonzero(log_ref >= LOG_NORMAL_MIN)
    tiny = np.flatnonzero(log_ref < LOG_NORMAL_MIN)
    terms = []
    if normal.size:
        ref = np.exp(log_ref[normal])
        target = ref if scale is None else cp.multiply(ref, scale[normal])
        terms.append(cp.sum(cp.rel_entr(x[normal], target)))
    if tiny.size:
        own = -cp.entr(x[tiny]) if scale is None else cp.rel_entr(x[tiny], scale[tiny])
        terms.append(cp.sum(own) - log_ref[tiny] @ x[tiny])
    return sum(terms[1:], terms[0]) if terms else cp.Constant(0.0)


def _row_mean(features: sp.csr_matrix | np.ndarray, rows: np.ndarray) -> np.ndarray:
    """The mean of the given rows of a (dense or sparse) feature matrix, a 1-D array."""
    return np.asarray(features[rows].mean(axis=0), dtype=np.float64).ravel()


def state_action_matrix(S: int, A: int) -> sp.csr_matrix:
    """E, shape (S*A, S): (E V)(s, a) = V(s), row s*A + a."""
    SA = S * A
    return sp.csr_matrix((np.ones(SA), (np.arange(SA), np.arange(SA) // A)), shape=(SA, S))


def policy_from_occupancy(mdp: TabularMDP, p: np.ndarray) -> np.ndarray:
    """π(a|s) ∝ p(s, a), uniform over the feasible actions on states without mass."""
    clipped = np.maximum(p, 0.0)
    mass = clipped.sum(axis=1)
    policy = mdp.uniform_policy()
    supported = mass > 0.0
    policy[supported] = clipped[supported] / mass[supported, None]
    return policy


@dataclasses.dataclass(frozen=True)
class _RepsData:
    """What both problems need, restricted to the support of p0 (index ``support``)."""

    S: int
    A: int
    gamma: float
    psi: sp.csr_matrix | np.ndarray
    support: np.ndarray  # flat pair indices with p0 > 0
    log_p0: np.ndarray  # (S*A,), -inf off the support
    B: sp.csr_matrix  # (S*A, S): E - γP, so δ = r - B V
    r: np.ndarray  # (S*A,)
    nu0: np.ndarray


def _reps_dual_values(data: _RepsData, V: np.ndarray, kappa: float):
    r"""NumPy route: δ, :math:`\log\sum p_0 e^{\kappa\delta}` (κ = η, or 1/η constrained) and
    :math:`p_\theta \propto p_0 e^{\kappa\delta}`."""
    delta = data.r - data.B @ V
    logits = np.full(delta.shape, -np.inf)
    logits[data.support] = kappa * delta[data.support] + data.log_p0[data.support]
    log_z = float(logsumexp(logits[data.support]))
    p = np.zeros_like(delta)
    p[data.support] = np.exp(logits[data.support] - log_z)
    return delta, log_z, p


def _feature_flow_residual(data: _RepsData, p: np.ndarray) -> float:
    """max |ψᵀ(F p − (1−γ)ν0)| and |Σp − 1| for p (S*A,): the REPS constraints."""
    rhs = (1.0 - data.gamma) * data.nu0
    flow = data.psi.T @ (data.B.T @ p - rhs)
    return float(max(np.max(np.abs(flow)), abs(float(p.sum()) - 1.0)))


def reps_step_cvxpy(
    mdp: TabularMDP,
    *,
    eta: float | None = None,
    epsilon: float | None = None,
    psi: Any = None,
    log_p0: Any = None,
    solver: str = "CLARABEL",
    theta0: Any = None,
    tol: float | None = None,
    max_iter: int | None = None,
    **options: Any,
):
    r"""One REPS step by conic programming: the primal and the dual as two CVXPY problems.

    Give exactly one of ``eta`` (regularized REPS) or ``epsilon`` (KL-constrained REPS); the
    problems, their duals and the gauge are in the module docstring.

    Parameters
    ----------
    mdp : TabularMDP
        γ = 1 is accepted (the (1−γ)ν0 terms drop; Σp = 1 is a constraint anyway).
    eta : float, optional
        Regularization temperature η > 0: :math:`\max \langle p,r\rangle - \frac1\eta
        \mathrm{KL}(p\|p_0)`.
    epsilon : float, optional
        KL bound ε > 0 of the constrained form; η is then the optimal multiplier.
    psi : array_like or sparse, shape (S, k), optional
        State features, :math:`V_\theta = \psi\theta`; tabular (the identity) if omitted.
    log_p0 : array_like, shape (S, A), optional
        :math:`\log p_0` (-inf where :math:`p_0 = 0`); :math:`p_0` must sum to 1. Default: the
        occupancy measure of the uniform policy. :math:`p_0` should satisfy the feature
        constraints (an occupancy measure does), otherwise the problems may be infeasible.
    solver : str
        An installed CVXPY solver that handles exponential cones (Clarabel, SCS).
        Clarabel gets :data:`CONIC_TOLERANCES`.
    theta0, tol
        Accepted for signature compatibility with :func:`exactrl.reps.reps_step` and ignored: an
        interior-point method needs no start and stops on its own tolerances.
    max_iter : int, optional
        Clarabel's iteration limit (ignored for other solvers).
    **options
        Passed to ``Problem.solve`` (e.g. ``tol_gap_rel=1e-10``).

    Returns
    -------
    DualStep
        ``theta`` (k,) and ``V = ψθ`` from the dual problem in the gauge above, ``Q = r + γPV``,
        ``p`` (S, A) the primal's :math:`p^*`, ``policy`` :math:`\propto p^*` per state (uniform
        where it has no mass), ``objective`` the dual value :math:`g(\theta^*)` (``g(θ*, η*)``),
        ``primal_value`` the primal objective at :math:`p^*`, ``eta`` (the given η, or η* of the
        constrained dual), ``iterations`` summed over both problems, ``certificate``:
        ``duality_gap``, ``flow_residual`` (as in :func:`exactrl.reps.reps_step`: the flow
        constraint at the :math:`p_\theta` of the dual's θ*, tabular ψ in log space over the
        whole support, where an interior-point θ resolves a state of mass m only to about
        tolerance / m; else ``dual_flow_residual``), ``primal_flow_residual`` (the primal
        problem's constraints at its p*), ``dual_flow_residual``
        (:math:`\|\psi^\top(F p_\theta - (1-\gamma)\nu_0)\|_\infty`, the dual's gradient),
        ``p_gap`` (:math:`\max|p^* - p_{\theta^*}|`), ``kl``; constrained also ``kl_slack``
        (ε − KL, ≥ 0, 0 when active) and ``eta_gap`` (η* vs the KL multiplier of the primal);
        ``time_s``.

    Raises
    ------
    InvalidInputError
        Neither or both of ``eta``/``epsilon``, a non-positive temperature, a bad ``psi`` or
        ``log_p0``, an unknown solver or option.
    SolverError
        A CVXPY status other than ``"optimal"`` (named, with the solver).

    Examples
    --------
    One state, two actions paying 0 and 1: :math:`p^* \propto p_0 e^{\eta r}`, whatever V is.

    >>> import numpy as np
    >>> from exactrl import TabularMDP
    >>> mdp = TabularMDP(P=np.ones((1, 2, 1)), r=[[0.0, 1.0]], gamma=0.9)
    >>> step = reps_step_cvxpy(mdp, eta=np.log(3.0))
    >>> bool(np.allclose(step.p, [[0.25, 0.75]], atol=1e-6))
    True
    >>> step.certificate["duality_gap"] < 1e-9
    True
    """
    del theta0, tol  # signature compatibility only (see Parameters)
    import cvxpy as cp

    if (eta is None) == (epsilon is None):
        raise InvalidInputError(
            "give exactly one of eta (regularized REPS) or epsilon (KL-constrained REPS); got "
            f"eta = {eta!r}, epsilon = {epsilon!r}"
        )
    regularized = eta is not None
    temperature = check_temperature("eta", eta) if regularized else None
    bound = None if regularized else check_temperature("epsilon", epsilon)
    name = _resolve_solver(solver)
    opts = solver_options(name, options, max_iter)
    start = time.perf_counter()

    S, A, gamma = mdp.num_states, mdp.num_actions, mdp.gamma
    psi_m = sp.identity(S, format="csr") if psi is None else check_psi(psi, mdp)
    if log_p0 is None:
        flat_log_p0 = default_log_p0(mdp, default_log_pi0(mdp)).ravel()
    else:
        flat_log_p0 = check_log_distribution("log_p0", log_p0, (S, A))
        check_reference_support(mdp, flat_log_p0, "log_p0")
        flat_log_p0 = flat_log_p0.ravel()
    support = np.flatnonzero(flat_log_p0 > -np.inf)
    data = _RepsData(
        S=S,
        A=A,
        gamma=gamma,
        psi=psi_m,
        support=support,
        log_p0=flat_log_p0,
        B=(state_action_matrix(S, A) - gamma * mdp.P).tocsr(),
        r=mdp.finite_r.ravel(),  # 0 on infeasible pairs, which lie outside the support
        nu0=mdp.nu0,
    )
    # log p0 enters every expression as it is: exp(log p0) underflows to 0 (log 0 = -inf) on
    # pairs of mass below 1e-308, which an occupancy reaches after a few steps or at gamma = 1.
    log_p0_supp = flat_log_p0[support]
    r_supp = data.r[support]
    B_supp = data.B[support]  # (n, S): δ on the support = r_supp - B_supp V
    rhs = (1.0 - gamma) * (psi_m.T @ mdp.nu0)
    fallback = "the L-BFGS version (exactrl.reps.reps_step; CLI: --method lbfgs)"
    label = "regularized" if regularized else "KL-constrained"

    # --- Primal: p on the support of p0. ---
    p_var = cp.Variable(support.size, nonneg=True)
    kl = relative_entropy(p_var, log_p0_supp)
    constraints = [(psi_m.T @ B_supp.T) @ p_var == rhs, cp.sum(p_var) == 1.0]
    if regularized:
        primal = cp.Problem(cp.Maximize(r_supp @ p_var - kl / temperature), constraints)
    else:
        kl_constraint = kl <= bound
        primal = cp.Problem(cp.Maximize(r_supp @ p_var), [*constraints, kl_constraint])
    iterations, primal_tol = solve_ladder(primal, name, opts, f"REPS ({label}) primal", fallback)
    p = np.zeros(S * A)
    p[support] = np.maximum(np.asarray(p_var.value, dtype=np.float64), 0.0)
    kl_value = kl_divergence(p, safe_log(p), flat_log_p0)
    if not regularized and bound - kl_value > KL_ACTIVE_RTOL * bound:
        raise SolverError(
            f"REPS (KL-constrained): the KL bound is not active (KL(p*||p0) = {kl_value:.6g} < "
            f"epsilon = {bound:g}: the best p within the feature constraints is that close to p0), "
            "so the dual's eta* is 0 and it has no minimizer with eta > 0; use a smaller epsilon "
            "or the regularized form (eta=...)"
        )

    # --- Dual: θ (and η for the constrained form), a separate problem. ---
    theta_var = cp.Variable(psi_m.shape[1])
    V_expr = psi_m @ theta_var
    delta_supp = r_supp - B_supp @ V_expr
    linear = (1.0 - gamma) * (mdp.nu0 @ V_expr)
    w = gauge_direction(psi_m, S)
    # Pin the flat direction by the mean of V over the states of the support (V elsewhere is free).
    states = np.unique(support // A)
    gauge = [] if w is None else [_row_mean(psi_m, states) @ theta_var == 0.0]
    if regularized:
        objective = cp.log_sum_exp(temperature * delta_supp + log_p0_supp) / temperature
        dual = cp.Problem(cp.Minimize(objective + linear), gauge)
    else:
        # t >= η log Σ p0 exp(δ/η)  <=>  η exp((δ - t)/η) <= u,  Σ p0 u <= η  (perspective);
        # on pairs whose p0 underflows, u absorbs p0: η exp((δ - t)/η + log p0) <= u, weight 1
        # (η log p0 is affine in η, so log p0 needs no exponentiation).
        eta_var = cp.Variable(nonneg=True)
        t_var = cp.Variable()
        u_var = cp.Variable(support.size)
        normal = log_p0_supp >= LOG_NORMAL_MIN
        shift = np.where(normal, 0.0, log_p0_supp)
        cones = [
            cp.constraints.ExpCone(
                delta_supp - t_var + eta_var * shift, eta_var * np.ones(support.size), u_var
            ),
            np.where(normal, np.exp(np.where(normal, log_p0_supp, 0.0)), 1.0) @ u_var <= eta_var,
        ]
        dual = cp.Problem(cp.Minimize(bound * eta_var + t_var + linear), [*cones, *gauge])
    more, dual_tol = solve_ladder(dual, name, opts, f"REPS ({label}) dual", fallback)
    iterations += more
    theta = np.asarray(theta_var.value, dtype=np.float64).reshape(-1)
    if not regularized:
        temperature = float(eta_var.value)
    kappa = temperature if regularized else 1.0 / temperature  # δ enters as exp(κδ)

    theta, V, shift, gauge_residual = _fix_gauge(data, psi_m @ theta, theta, w, kappa)
    _, log_z, p_theta = _reps_dual_values(data, V, kappa)
    linear_value = (1.0 - gamma) * float(mdp.nu0 @ V)
    if regularized:
        dual_value = log_z / temperature + linear_value
        primal_value = float(data.r @ p) - kl_value / temperature
    else:
        dual_value = temperature * (bound + log_z) + linear_value
        primal_value = float(data.r @ p)
    dual_flow = _feature_flow_residual(data, p_theta)
    log_p = np.full(S * A, -np.inf)
    log_p[support] = kappa * (data.r - data.B @ V)[support] + flat_log_p0[support] - log_z
    # As in exactrl.reps.reps_step: the flow constraint at the p_theta of theta*, in log space
    # over the whole support with tabular psi, as the feature flow residual otherwise.
    tabular = is_identity(psi_m)
    flow = _log_flow_residual(mdp, log_p, LogKernel(mdp.P)) if tabular else dual_flow
    certificate = {
        "duality_gap": abs(primal_value - dual_value),
        "flow_residual": flow,
        "primal_flow_residual": _feature_flow_residual(data, p),
        "dual_flow_residual": dual_flow,
        "grad_norm": dual_flow,
        "p_gap": float(np.max(np.abs(p - p_theta))),  # primal route vs dual route
        "gauge": shift,
        "gauge_residual": gauge_residual,
        "kl": kl_value,
        "solver_tol": float(np.nanmax([primal_tol, dual_tol, np.nan])),
    }
    if not regularized:
        certificate["kl_slack"] = bound - kl_value
        certificate["eta_gap"] = abs(temperature - float(kl_constraint.dual_value))
    p_sa = p_theta.reshape(S, A)
    return DualStep(
        theta=theta,
        Q=None,
        V=V,
        p=p_sa,
        policy=policy_from_occupancy(mdp, p_sa),
        objective=dual_value,
        primal_value=primal_value,
        certificate=certificate,
        iterations=iterations,
        eta=temperature,
        log_p=log_p.reshape(S, A),
        status="optimal",
        extras={
            "p_primal": p.reshape(S, A),
            "solver": f"cvxpy/{name}",
            "time_s": time.perf_counter() - start,
        },
    )


def _fix_gauge(
    data: _RepsData, V: np.ndarray, theta: np.ndarray, w: np.ndarray | None, kappa: float
) -> tuple[np.ndarray, np.ndarray, float, float]:
    r"""Move (θ, V) along the flat direction w to the L-BFGS gauge; also the shift and residual.

    γ < 1: :math:`V \to V + c` moves :math:`\log\sum p_0 e^{\kappa\delta}` by
    :math:`-\kappa(1-\gamma)c`, so :math:`c = \log Z / (\kappa(1-\gamma))` makes it 0.
    γ = 1: δ is invariant and :math:`c = -\langle\nu_0, V\rangle` makes that 0.
    """
    if w is None:
        return theta, V, 0.0, 0.0
    if data.gamma < 1.0:
        _, log_z, _ = _reps_dual_values(data, V, kappa)
        shift = log_z / (kappa * (1.0 - data.gamma))
    else:
        shift = -float(data.nu0 @ V)
    theta = theta + shift * w
    V = data.psi @ theta
    if data.gamma < 1.0:
        residual = abs(_reps_dual_values(data, V, kappa)[1])
    else:
        residual = abs(float(data.nu0 @ V))
    return theta, V, shift, residual
