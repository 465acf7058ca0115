r"""Q-REPS (logistic Q-learning) as conic programs: the primal in (p, d) and the LBE dual in θ.

Bas-Serrano et al. (2021) relax the occupancy-measure LP with a "mirror image" d of the occupancy
measure p, regularize p by the relative entropy to a reference :math:`p_0` and d by the
*conditional* relative entropy to a reference policy :math:`\pi_0` (``DESIGN.md``, "Q-REPS";
validating-logistic-q-learning.txt §III). With state-action features φ (shape ``(S*A, m)``),
:math:`E^\top d = \sum_a d(\cdot, a)` and the reference :math:`d_0 = \pi_0`:

**Primal.**

.. math::

    \max_{p \ge 0,\ d \ge 0}\; \langle p, r\rangle - \frac1\eta \mathrm{KL}(p\,\|\,p_0)
      - \frac1\alpha H(d\,\|\,\pi_0)
    \quad\text{s.t.}\quad E^\top d = \gamma P^\top p + (1-\gamma)\nu_0,\quad
    \Phi^\top d = \Phi^\top p,\quad \mathbf 1^\top p = 1,

    H(d\,\|\,\pi_0) = \sum_{s,a} d(s,a) \log\frac{\pi_d(a\mid s)}{\pi_0(a\mid s)},\qquad
    \pi_d(a \mid s) = \frac{d(s,a)}{\sum_{a'} d(s,a')} .

Written this way H is the difference :math:`\mathrm{KL}(d\|d_0) - \mathrm{KL}(d_S\|d_{0,S})` of two
convex functions, which CVXPY cannot certify. It is nevertheless convex, and DCP in the form

.. math::

    H(d\,\|\,\pi_0) = \sum_{s,a} \operatorname{rel\_entr}\Big(d(s,a),\;
      \pi_0(a\mid s) \sum_{a'} d(s,a')\Big),

since ``rel_entr(x, y) = x log(x/y)`` is jointly convex and its second argument is affine in d.
Pairs with :math:`\pi_0(a\mid s) = 0` must carry :math:`d = 0` and pairs with :math:`p_0 = 0`
must carry :math:`p = 0`; neither is a variable. (For γ = 1 the flow constraint is
:math:`E^\top d = P^\top p`.) The paper's primal has no :math:`\sum p = 1`; it follows from the
two constraints whenever the constants lie in the span of φ (sum the flow constraint), and
otherwise it is what makes the dual a *log*-sum-exp, as below.

**The dual (the logistic Bellman error).** Multipliers V on the flow constraint, θ on the feature
constraint (:math:`Q_\theta = \phi\theta`) and λ on the normalization give the Lagrangian

.. math::

    \langle p, \Delta - \lambda\rangle - \tfrac1\eta\mathrm{KL}(p\|p_0)
    + \langle d, Q_\theta - E V\rangle - \tfrac1\alpha H(d\|\pi_0)
    + (1-\gamma)\langle\nu_0, V\rangle + \lambda,
    \qquad \Delta = r + \gamma P V - Q_\theta .

H is positively homogeneous in d: with :math:`d(s,a) = m(s)\pi(a\mid s)` the d-part is
:math:`\sum_s m(s)\,[\langle\pi, Q_\theta(s,\cdot)\rangle - \frac1\alpha\mathrm{KL}(\pi\|\pi_0)
- V(s)]`, whose supremum over :math:`m \ge 0` and π is 0 if
:math:`V(s) \ge V_\theta(s) = \frac1\alpha\log\sum_a \pi_0(a\mid s) e^{\alpha Q_\theta(s,a)}` and
:math:`+\infty` otherwise. The p-part gives :math:`\frac1\eta\log\sum p_0 e^{\eta\Delta}` after
minimizing over λ (as for REPS, :mod:`lp_models.reps`). Since the result is nondecreasing in V
(γP ≥ 0, ν0 ≥ 0), the minimum over :math:`V \ge V_\theta` is at :math:`V = V_\theta`:

.. math::

    G(\theta) = \frac1\eta \log\sum_{s,a} p_0(s,a)\, e^{\eta\Delta_\theta(s,a)}
      + (1-\gamma)\langle\nu_0, V_\theta\rangle, \qquad
    \Delta_\theta = r + \gamma P V_\theta - Q_\theta,

    p^* \propto p_0\, e^{\eta\Delta_{\theta^*}}, \qquad
    \pi^*(a\mid s) = \pi_0(a\mid s)\, e^{\alpha(Q_{\theta^*}(s,a) - V_{\theta^*}(s))} .

**DCP.** :math:`V_\theta` is ``cp.log_sum_exp(α Q + log π0, axis=1) / α`` — convex in θ. Pairs with
:math:`\pi_0 = 0` cannot be left out of a rectangular ``(S, A)`` argument, so each is replaced by a
copy of the state's first supported pair and that pair's weight is split evenly between its
copies (the sum of exponentials is unchanged, exactly). :math:`\gamma P V_\theta` has nonnegative
coefficients, so :math:`\Delta_\theta` is convex, and the outer ``cp.log_sum_exp(ηΔ + log p0)``
(over the support of :math:`p_0`) is convex and increasing: G is DCP.

**Gauge.** If the constants lie in the span of φ (:math:`\phi w = \mathbf 1`), G is flat along
:math:`Q + c`. The dual problem pins it with :math:`\frac1{SA}\mathbf 1^\top\phi\theta = 0`, and
the returned θ is then moved to the gauge of :mod:`exactrl._duals`: :math:`\sum p_0 e^{\eta\Delta}
= 1` for γ < 1 (:math:`c = \log Z/(\eta(1-\gamma))`, then :math:`G^* = (1-\gamma)\langle\nu_0,
V^*\rangle`), :math:`\langle\nu_0, V\rangle = 0` for γ = 1.

**Dual forms.** For γ < 1 with the constants in the span of φ, :math:`\log Z \le Z - 1`
(:math:`Z = \sum p_0 e^{\eta\Delta}`) with equality at :math:`Z = 1`, and the flat direction
reaches :math:`Z = 1` from any θ, so :math:`\tilde G(\theta) = (Z - 1)/\eta + (1-\gamma)\langle
\nu_0, V_\theta\rangle \ge G` has G's minimum, at G's minimizer in the gauge :math:`Z = 1`,
with one nesting of exponentials less and no gauge constraint. The log-sum-exp form is solved
first (it is the more accurate on NChain: flow residual 1e-10 against 6e-7 for
:math:`\tilde G`); :math:`\tilde G` is the fallback when Clarabel stalls on it
("optimal_inaccurate"), as it did on a one-state, three-action MDP (r = (0.118, 0.174,
-0.018), γ = 0.2) at every tolerance of :func:`lp_models.reps.solver_options`, where
:math:`\tilde G` reaches "optimal" with a gradient of 8e-11.

**Accuracy of Q.** Q(s, a) is unique (beyond the gauge) but pinned only by a curvature of about
:math:`(\alpha+\eta)\,p^*(s,a)(1-\pi^*(a|s))`: a flow residual ε (Clarabel's, ~1e-10) moves it
by ε / that, e.g. 1.8e-4 on a pair with :math:`p^* = 2.8\cdot 10^{-7}`. Compare Q to another
route only where :math:`p^*` is not small; p, π and G are accurate everywhere.

**Certificate.** Primal and dual are separate problems; the certificate compares them: the
duality gap (both objectives recomputed in NumPy at the returned points), the primal's constraint
residual, the dual's flow residual :math:`\|\Phi^\top(d_\theta - p_\theta)\|_\infty` with
:math:`d_\theta = \pi_\theta \odot (\gamma P^\top p_\theta + (1-\gamma)\nu_0)` (this is
:math:`\nabla G`), for tabular φ the same in log space on the support, and the distances between
the two routes' p and π.

**Size.** Every supported pair is one exponential cone in the dual and two in the primal; see
:data:`lp_models.reps.MEASURED_SECONDS`. Up to about 10^3 states with a few actions this is the
reference; beyond, use the L-BFGS version :func:`exactrl.qreps.qreps_step`.

References
----------
.. [1] J. Bas-Serrano, S. Curi, A. Krause, G. Neu, "Logistic Q-Learning", AISTATS 2021, eqs. (4)
   (primal), (6) (LBE) and Theorem 1.
"""

from __future__ import annotations

import time
from typing import Any

import numpy as np
import scipy.sparse as sp
from scipy.special import logsumexp

from exactrl._duals import (
    DualStep,
    LogKernel,
    check_log_distribution,
    check_log_policy,
    check_reference_support,
    default_log_pi0,
    gauge_direction,
    kl_divergence,
    policy_from_log,
    row_log_softmax,
    safe_log,
)
from exactrl.errors import SolverError
from exactrl.features import check_phi, is_identity
from exactrl.mdp import TabularMDP
from exactrl.qreps import _LBE, _flow_residual
from lp_models.occupancy import _resolve_solver, solve_ladder
from lp_models.reps import (
    _row_mean,
    check_temperature,
    default_log_p0,
    relative_entropy,
    solver_options,
)

__all__ = ["LOG_FLOW_MASS_TOL", "qreps_step_cvxpy"]

#: The log-space flow residual :math:`|\log d_\theta - \log p_\theta|` is taken over pairs with
#: at least this mass in :math:`p_\theta`: an interior-point θ is accurate to about
#: (solver tolerance) / mass there, so lighter pairs would measure the tolerance.
LOG_FLOW_MASS_TOL = 1e-6


def _padded_log_weights(log_pi0: np.ndarray) -> tuple[sp.csr_matrix, np.ndarray]:
    r"""``(Sel, log_w)`` with :math:`\operatorname{lse}_a(\alpha (\mathrm{Sel}\,Q)(s,a) + \log
    w(s,a)) = \log\sum_a \pi_0(a\mid s) e^{\alpha Q(s,a)}` for every Q (module docstring, "DCP").

    A pair with :math:`\pi_0 = 0` reads the Q of its state's first supported pair ``a_s``; the
    weight :math:`\pi_0(a_s\mid s)` is split evenly over ``a_s`` and those copies.
    """
    S, A = log_pi0.shape
    columns = np.arange(S * A).reshape(S, A)
    log_w = log_pi0.copy()
    for s in np.flatnonzero(np.any(np.isneginf(log_pi0), axis=1)):
        missing = np.flatnonzero(np.isneginf(log_pi0[s]))
        first = int(np.flatnonzero(~np.isneginf(log_pi0[s]))[0])
        copies = np.append(missing, first)
        columns[s, missing] = s * A + first
        log_w[s, copies] = log_pi0[s, first] - np.log(copies.size)
    SA = S * A
    select = sp.csr_matrix((np.ones(SA), (np.arange(SA), columns.ravel())), shape=(SA, SA))
    return select, log_w.ravel()


def _lbe_values(mdp, phi, theta, log_pi0, log_p0, eta, alpha):
    r"""The NumPy route at θ: Q, V, p_θ, π_θ, d_θ, log Z and G (module docstring)."""
    S, A, gamma = mdp.num_states, mdp.num_actions, mdp.gamma
    Q = np.asarray(phi @ theta, dtype=np.float64).reshape(S, A)
    L, log_policy = row_log_softmax(alpha * Q + log_pi0)  # accurate for any alpha
    V = L / alpha
    Delta = mdp.r + gamma * (mdp.P @ V).reshape(S, A) - Q
    with np.errstate(invalid="ignore"):
        logits_p = np.where(np.isneginf(log_p0), -np.inf, eta * Delta + log_p0)
    log_z = float(logsumexp(logits_p))
    log_p = logits_p - log_z
    p = np.exp(log_p)
    policy = policy_from_log(log_policy)
    inflow = gamma * (mdp.P.T @ p.ravel()) + (1.0 - gamma) * mdp.nu0
    d = policy * inflow[:, None]
    G = log_z / eta + (1.0 - gamma) * float(mdp.nu0 @ V)
    return Q, V, p, log_p, policy, log_policy, d, log_z, G


def qreps_step_cvxpy(
    mdp: TabularMDP,
    *,
    eta: float,
    alpha: float,
    phi: Any = None,
    log_p0: Any = None,
    log_pi0: Any = None,
    solver: str = "CLARABEL",
    theta0: Any = None,
    tol: float | None = None,
    max_iter: int | None = None,
    **options: Any,
) -> DualStep:
    r"""One Q-REPS step by conic programming: the primal (p, d) and the LBE dual θ, two problems.

    See the module docstring for the problems, the derivation of the dual, the DCP form of the
    conditional relative entropy and the gauge.

    Parameters
    ----------
    mdp : TabularMDP
        γ = 1 is accepted (flow :math:`E^\top d = P^\top p`, no ν0 term).
    eta, alpha : float
        The two temperatures, > 0: η on :math:`\mathrm{KL}(p\|p_0)`, α on :math:`H(d\|\pi_0)`.
    phi : array_like or sparse, shape (S*A, m), optional
        State-action features (row ``s*A + a``), :math:`Q_\theta = \phi\theta`; tabular if
        omitted.
    log_p0 : array_like, shape (S, A), optional
        :math:`\log p_0`, -inf off its support; default: the occupancy measure of
        :math:`\pi_0`. With tabular φ its support must lie within that of :math:`\pi_0`
        (otherwise the LBE has no minimizer).
    log_pi0 : array_like, shape (S, A), optional
        :math:`\log\pi_0` (rows sum to one; -inf allowed); default uniform.
    solver : str
        An installed CVXPY solver with exponential cones (Clarabel, SCS); Clarabel gets
        :data:`lp_models.reps.CONIC_TOLERANCES`.
    theta0, tol
        Accepted for signature compatibility with :func:`exactrl.qreps.qreps_step`; ignored.
    max_iter : int, optional
        Clarabel's iteration limit (ignored for other solvers).
    **options
        Passed to ``Problem.solve``.

    Returns
    -------
    DualStep
        ``theta`` (m,), ``Q = φθ`` and ``V = V_θ`` from the dual problem in the gauge above;
        ``p`` :math:`\propto p_0 e^{\eta\Delta_\theta}` and ``policy``
        :math:`\pi_0 e^{\alpha(Q - V)}` implied by it (``log_p``, ``log_policy`` too);
        ``objective`` :math:`G(\theta^*)`; ``primal_value`` the primal objective at the primal
        problem's (p*, d*); ``eta`` the given η; ``iterations`` summed over both problems.
        ``certificate``: ``duality_gap``, ``flow_residual`` (as in
        :func:`exactrl.qreps.qreps_step`: the flow constraint at the :math:`(p_\theta, d_\theta)`
        of the dual's θ*; tabular φ: :math:`\max|\log d_\theta - \log p_\theta|` over the whole
        support, where an interior-point θ resolves a pair of mass m only to about
        tolerance / m; else :math:`\|\Phi^\top(d_\theta - p_\theta)\|_\infty`),
        ``primal_flow_residual`` (the primal problem's constraints at its (p*, d*)),
        ``dual_flow_residual`` = ``grad_norm`` (:math:`\|\Phi^\top(d_\theta - p_\theta)\|_\infty`),
        ``log_flow_residual`` (tabular φ: :math:`\max|\log d_\theta - \log p_\theta|` over pairs
        with :math:`p_\theta \ge` :data:`LOG_FLOW_MASS_TOL`; else 0), ``p_gap`` (primal p* vs
        :math:`p_\theta`), ``primal_policy_gap`` (:math:`\pi_{d^*}` vs :math:`\pi_\theta` on
        states with mass; not the iterated algorithm's ``policy_gap``), ``gauge``, ``kl``,
        ``conditional_kl``. ``extras``: ``p_primal``, ``d_primal``,
        ``solver``, ``time_s``.

    Raises
    ------
    InvalidInputError
        Bad temperatures, features, reference distributions, solver name or option.
    SolverError
        A CVXPY status other than ``"optimal"``.

    Examples
    --------
    One state, two actions paying 0 and 1, γ = 0: the constraint d = p ties the two entropies and
    :math:`\pi^* \propto \pi_0 e^{\alpha\eta r/(\alpha+\eta)}`, here :math:`\propto 3^r`.

    >>> import numpy as np
    >>> from exactrl import TabularMDP
    >>> mdp = TabularMDP(P=np.ones((1, 2, 1)), r=[[0.0, 1.0]], gamma=0.0)
    >>> step = qreps_step_cvxpy(mdp, eta=2 * np.log(3.0), alpha=2 * np.log(3.0))
    >>> bool(np.allclose(step.policy, [[0.25, 0.75]], atol=1e-6))
    True
    >>> step.certificate["duality_gap"] < 1e-9
    True
    """
    del theta0, tol  # signature compatibility only (see Parameters)
    import cvxpy as cp

    eta = check_temperature("eta", eta)
    alpha = check_temperature("alpha", alpha)
    name = _resolve_solver(solver)
    opts = solver_options(name, options, max_iter, static_first=True)
    start = time.perf_counter()

    S, A, gamma = mdp.num_states, mdp.num_actions, mdp.gamma
    SA = S * A
    phi_m = sp.identity(SA, format="csr") if phi is None else check_phi(phi, mdp)
    tabular = is_identity(phi_m)
    log_pi0 = (
        default_log_pi0(mdp) if log_pi0 is None else check_log_policy("log_pi0", log_pi0, S, A)
    )
    check_reference_support(mdp, log_pi0, "log_pi0")
    if log_p0 is None:
        log_p0 = default_log_p0(mdp, log_pi0)
    else:
        log_p0 = check_log_distribution("log_p0", log_p0, (S, A))
    check_reference_support(mdp, log_p0, "log_p0")
    flat_log_p0, flat_log_pi0 = log_p0.ravel(), log_pi0.ravel()
    p_support = np.flatnonzero(flat_log_p0 > -np.inf)
    d_support = np.flatnonzero(flat_log_pi0 > -np.inf)
    r_flat = mdp.finite_r.ravel()  # 0 on infeasible pairs (outside both supports)
    # log p0 and log π0 enter as they are (exp underflows to 0 below 1e-308; iterates get there).
    log_p0_supp = flat_log_p0[p_support]
    fallback = "the L-BFGS version (exactrl.qreps.qreps_step; CLI: --method lbfgs)"

    # --- Primal: p on the support of p0, d on the support of π0. ---
    p_var = cp.Variable(p_support.size, nonneg=True)
    d_var = cp.Variable(d_support.size, nonneg=True)
    # E_d (n_d, S): pair -> state, so E_dᵀ d = Σ_a d(s, a) and E_d E_dᵀ d repeats it per pair.
    E_d = sp.csr_matrix(
        (np.ones(d_support.size), (np.arange(d_support.size), d_support // A)),
        shape=(d_support.size, S),
    )
    state_mass = E_d @ (E_d.T @ d_var)
    # H(d || π0) = Σ d log(d / (π0 m)), m the state mass; KL(p || p0) (both from the logs).
    conditional_kl = relative_entropy(d_var, flat_log_pi0[d_support], state_mass)
    kl = relative_entropy(p_var, log_p0_supp)
    P_p = mdp.P[p_support]  # (n_p, S)
    constraints = [
        E_d.T @ d_var == gamma * (P_p.T @ p_var) + (1.0 - gamma) * mdp.nu0,
        phi_m[d_support].T @ d_var == phi_m[p_support].T @ p_var,
        cp.sum(p_var) == 1.0,
    ]
    primal = cp.Problem(
        cp.Maximize(r_flat[p_support] @ p_var - kl / eta - conditional_kl / alpha), constraints
    )
    iterations, primal_tol = solve_ladder(primal, name, opts, "Q-REPS primal", fallback)
    p_primal = np.zeros(SA)
    p_primal[p_support] = np.maximum(np.asarray(p_var.value, dtype=np.float64), 0.0)
    d_primal = np.zeros(SA)
    d_primal[d_support] = np.maximum(np.asarray(d_var.value, dtype=np.float64), 0.0)

    # --- Dual: the logistic Bellman error G(θ), a separate problem. ---
    theta_var = cp.Variable(phi_m.shape[1])
    Q_expr = phi_m @ theta_var
    select, log_w = _padded_log_weights(log_pi0)
    V_expr = (
        cp.log_sum_exp(cp.reshape(alpha * (select @ Q_expr) + log_w, (S, A), order="C"), axis=1)
        / alpha
    )
    Delta_supp = r_flat[p_support] + gamma * (P_p @ V_expr) - phi_m[p_support] @ theta_var
    w = gauge_direction(phi_m, SA)
    nu_term = (1.0 - gamma) * (mdp.nu0 @ V_expr)
    # Pin the flat direction by the mean of Q over the support of p0 (Q off it may be free).
    gauge = [] if w is None else [_row_mean(phi_m, p_support) @ theta_var == 0.0]
    dual = cp.Problem(
        cp.Minimize(cp.log_sum_exp(eta * Delta_supp + flat_log_p0[p_support]) / eta + nu_term),
        gauge,
    )
    try:
        more, dual_tol = solve_ladder(dual, name, opts, "Q-REPS dual (LBE)", fallback)
    except SolverError:
        if w is None or gamma == 1.0:
            raise
        # Module docstring, "Dual forms": the same minimum without the outer log-sum-exp.
        exp_sum = cp.sum(cp.exp(eta * Delta_supp + log_p0_supp))
        dual = cp.Problem(cp.Minimize((exp_sum - 1.0) / eta + nu_term))
        more, dual_tol = solve_ladder(dual, name, opts, "Q-REPS dual (exp-sum form)", fallback)
    iterations += more
    theta = np.asarray(theta_var.value, dtype=np.float64).reshape(-1)

    values = _lbe_values(mdp, phi_m, theta, log_pi0, log_p0, eta, alpha)
    shift = gauge_residual = 0.0
    if w is not None:
        # Q -> Q + c moves Δ by -(1-γ)c: c = log Z / (η(1-γ)) makes Σ p0 e^{ηΔ} = 1 (γ < 1);
        # for γ = 1 Δ is invariant and c = -<ν0, V> sets <ν0, V> = 0.
        V = values[1]
        shift = values[7] / (eta * (1.0 - gamma)) if gamma < 1.0 else -float(mdp.nu0 @ V)
        theta = theta + shift * w
        values = _lbe_values(mdp, phi_m, theta, log_pi0, log_p0, eta, alpha)
        gauge_residual = abs(values[7]) if gamma < 1.0 else abs(float(mdp.nu0 @ values[1]))
    Q, V, p, log_p, policy, log_policy, d, _, G = values

    # The primal objective at (p*, d*), in NumPy.
    d_state = np.bincount(np.arange(SA) // A, weights=d_primal, minlength=S)
    pi_d_mask = d_primal > 0.0
    log_pi_d = np.zeros(SA)
    log_pi_d[pi_d_mask] = np.log(d_primal[pi_d_mask] / np.repeat(d_state, A)[pi_d_mask])
    conditional_value = float(
        np.sum(d_primal[pi_d_mask] * (log_pi_d[pi_d_mask] - flat_log_pi0[pi_d_mask]))
    )
    kl_value = kl_divergence(p_primal, safe_log(p_primal), flat_log_p0)
    primal_value = float(r_flat @ p_primal) - kl_value / eta - conditional_value / alpha

    rhs = gamma * (mdp.P.T @ p_primal) + (1.0 - gamma) * mdp.nu0
    residuals = [
        np.max(np.abs(np.bincount(np.arange(SA) // A, weights=d_primal, minlength=S) - rhs)),
        np.max(np.abs(phi_m.T @ (d_primal - p_primal))),
        abs(float(p_primal.sum()) - 1.0),
    ]
    dual_flow = float(np.max(np.abs(phi_m.T @ (d - p).ravel())))
    log_flow = 0.0
    flow = dual_flow  # features: the constraint phi^T d = phi^T p at theta*
    if tabular:
        heavy = p >= LOG_FLOW_MASS_TOL
        log_flow = float(np.max(np.abs(safe_log(d[heavy]) - safe_log(p[heavy])), initial=0.0))
        # d = p at theta*, in log space over the whole support: what exactrl.qreps certifies.
        lbe = _LBE(mdp, None, flat_log_p0, log_pi0, eta, alpha)
        flow = _flow_residual(lbe, lbe.parts(Q.ravel()), LogKernel(mdp.P))
    visited = d_state > LOG_FLOW_MASS_TOL
    pi_d = np.zeros((S, A))
    pi_d[visited] = d_primal.reshape(S, A)[visited] / d_state[visited, None]
    certificate = {
        "duality_gap": abs(primal_value - G),
        "flow_residual": flow,
        "primal_flow_residual": float(max(residuals)),
        "dual_flow_residual": dual_flow,
        "grad_norm": dual_flow,
        "log_flow_residual": log_flow,
        "p_gap": float(np.max(np.abs(p.ravel() - p_primal))),
        "primal_policy_gap": float(np.max(np.abs(pi_d - policy)[visited], initial=0.0)),
        "gauge": shift,
        "gauge_residual": gauge_residual,
        "kl": kl_value,
        "conditional_kl": conditional_value,
        "solver_tol": float(np.nanmax([primal_tol, dual_tol, np.nan])),
    }
    return DualStep(
        theta=theta,
        Q=Q,
        V=V,
        p=p,
        policy=policy,
        objective=G,
        primal_value=primal_value,
        certificate=certificate,
        iterations=iterations,
        eta=eta,
        log_p=log_p,
        log_policy=log_policy,
        status="optimal",
        extras={
            "p_primal": p_primal.reshape(S, A),
            "d_primal": d_primal.reshape(S, A),
            "solver": f"cvxpy/{name}",
            "time_s": time.perf_counter() - start,
        },
    )
