r"""The linear program over occupancy measures, and its dual, as two CVXPY problems.

**Discounted (γ < 1).** With :math:`E \in \{0,1\}^{SA \times S}`, :math:`E_{(s,a), s} = 1`, the
normalized discounted occupancy measures :math:`p(s,a) = (1-\gamma)\,\mathbb E[\sum_t \gamma^t
1\{s_t=s, a_t=a\}]` of all policies are exactly the nonnegative solutions of the flow equations,
and the primal LP maximizes the reward over them (``DESIGN.md``, "LP"):

.. math::

    \max_{p \ge 0}\; \langle p, r\rangle
    \quad\text{s.t.}\quad (E - \gamma P)^\top p = (1-\gamma)\,\nu_0 ,
    \qquad\text{i.e.}\quad
    \sum_a p(s',a) = \gamma \sum_{s,a} P(s' \mid s,a)\, p(s,a) + (1-\gamma)\,\nu_0(s').

Its Lagrange dual is the classical LP of the Bellman inequalities,

.. math::

    \min_V\; (1-\gamma)\langle \nu_0, V\rangle
    \quad\text{s.t.}\quad V(s) \ge r(s,a) + \gamma \sum_{s'} P(s' \mid s,a) V(s')
    \quad \forall (s, a).

Every feasible V dominates :math:`V^*` (monotonicity of the Bellman operator), so the dual optimum
is :math:`V^*` *on the states reachable from* :math:`\nu_0` — elsewhere V may be anything above
:math:`V^*` and an interior-point solver returns some such point. The LP with a strictly positive
weight vector :math:`c`, :math:`\min_V \langle c, V\rangle` over the same constraints, has
:math:`V^*` as its *unique* solution for every such c. We therefore solve the dual with
:math:`c = (\nu_0 + 1/S)/2` (strictly positive, equal to the ν0-weighting up to a mixture) and
report the dual objective :math:`(1-\gamma)\langle\nu_0, V\rangle` of that V, which is the optimal
value of the ν0-weighted dual.

A second, dependent route to V: the multipliers of the flow constraint of the primal. CVXPY's
convention for ``Maximize(⟨r, p⟩)`` with the constraint ``(E - γP)ᵀ p == (1-γ) ν0`` gives the
multiplier y with :math:`(E-\gamma P) y \ge r` and :math:`\langle p^*, r\rangle =
(1-\gamma)\langle \nu_0, y\rangle`, i.e. :math:`y = V` with no sign change or scale. y is unique
only on the support of :math:`p^*` (there complementary slackness makes it the value of the LP's
policy); the certificate compares the two routes there (``multiplier_gap``).

**Average reward (γ = 1).** The (1-γ)ν0 term drops and the normalization :math:`\sum p = 1` is
enforced; the dual has a gain g and a bias h:

.. math::

    \max_{p \ge 0}\; \langle p, r\rangle \;\text{s.t.}\; (E - P)^\top p = 0,\; \mathbf 1^\top p = 1;
    \qquad
    \min_{g, h}\; g \;\text{s.t.}\; g + h(s) \ge r(s,a) + \sum_{s'} P(s' \mid s,a) h(s').

The primal's feasible set is the set of stationary state-action distributions, so its value is
the best gain of any recurrent class. For unichain and weakly communicating MDPs this is the
optimal average reward :math:`g^*` from every start state; for a multichain MDP it is
:math:`\max_s g^*(s)`, independent of ν0 (the multichain LP of Puterman §9.3 is not implemented).

h is not unique: beyond the additive constant, the Bellman inequality leaves the bias of states
outside the optimal recurrent class free from above, so the first dual stage (minimize g) pins g
but not h. A second LP, with g fixed at the dual optimum and the gauge
:math:`h(s_\mathrm{ref}) = 0` at the state :math:`s_\mathrm{ref}` of largest mass in :math:`p^*`
(a recurrent state of an optimal policy), takes the least h over the other states:

.. math::

    \min_{h}\; \sum_{s \ne s_\mathrm{ref}} c(s) h(s) \quad\text{s.t.}\quad
    h(s) \ge r(s,a) - g + \sum_{s'} P(s' \mid s,a) h(s')
    \quad \forall s \ne s_\mathrm{ref},\ a, \qquad h(s_\mathrm{ref}) = 0 .

For a unichain MDP whose optimal policies share one recurrent class this is a stochastic shortest
path problem to :math:`s_\mathrm{ref}` with costs :math:`g - r`, an optimal policy reaches
:math:`s_\mathrm{ref}` from everywhere, and every feasible h dominates the solution :math:`h^*` of
the optimality equation :math:`g^* + h = \max_a (r + P h)` with :math:`h^*(s_\mathrm{ref}) = 0`
(:math:`d = h - h^*` is superharmonic for that policy and vanishes at :math:`s_\mathrm{ref}`); so
the LP returns :math:`h^*`. The row of :math:`s_\mathrm{ref}` is left out on purpose: with it, at
:math:`g = g^*`, the feasible set has no interior (the rows of the recurrent class sum, under the
stationary distribution, to an identity), an LP that interior-point codes do not solve. Where
the LP is unbounded (a multichain MDP, or optimal classes that do not communicate: h on such a
class can drop without limit), the first stage's h, a feasible but non-unique bias, is returned
and ``extras["bias"]`` says so.

**Size.** The CVXPY LP is the reference for small problems, up to about 10^4 state-action pairs.
Measured with Clarabel on random sparse MDPs (5 actions, 5 successors per pair, γ = 0.95, 2 CPU
cores; primal + dual): S = 100: 0.05 s; 10^3: 2 s; 2·10^3: 8 s; 3·10^3: 21 s; 10^4: 13 min (the
KKT factorization fills in on random graphs). The per-state accuracy of V also degrades with S
(``error_bound`` 1e-7 at S ≤ 10^3, up to 3e-5 at S = 2·10^3), which the certificate reports.
Beyond that use policy iteration or modified policy iteration (:mod:`exactrl.dp`, CLI
``exactrl solve pi`` / ``mpi``). :func:`solve_occupancy_lp` refuses more than ``max_pairs``
(default :data:`DEFAULT_MAX_PAIRS`) state-action pairs unless told otherwise.

References
----------
.. [1] M. L. Puterman, *Markov Decision Processes*, Wiley 1994, §6.9 (discounted LP) and §8.8
   (average-reward LP, unichain).
"""

from __future__ import annotations

import time
import warnings
from typing import Any

import numpy as np
import scipy.sparse as sp

from exactrl.dp import certify
from exactrl.errors import InvalidInputError, SolverError
from exactrl.mdp import TabularMDP
from exactrl.solution import Solution

__all__ = [
    "CLARABEL_TOLERANCES",
    "DEFAULT_MAX_PAIRS",
    "MULTIPLIER_MASS_TOL",
    "SUPPORT_TOL",
    "solve_occupancy_lp",
]

#: Largest S·A the LP accepts by default: 5·10^4 pairs (10^4 states, 5 actions) already take
#: about 13 minutes with Clarabel (module docstring, "Size").
DEFAULT_MAX_PAIRS = 50_000

#: Clarabel's settings used unless overridden (its defaults are 1e-8): gap tolerances 1e-10, so
#: that the duality gap is far below 1e-7 on small problems. Feasibility stays at 1e-8: Clarabel's
#: static regularization (1e-8) holds the primal residual near 1e-10 on badly scaled problems
#: (γ ≈ 0 with one start state), where a tighter target stalls as "AlmostSolved" (a non-optimal
#: status); the flow residual actually reached is measured in the certificate (typically 1e-15).
CLARABEL_TOLERANCES: dict[str, float] = {
    "tol_gap_abs": 1e-10,
    "tol_gap_rel": 1e-10,
    "tol_feas": 1e-8,
    "tol_ktratio": 1e-8,
}

#: ``multiplier_gap`` compares V with the flow multipliers on states with at least this mass: by
#: complementary slackness an interior-point multiplier is accurate to about (solver tolerance) /
#: mass, so lighter states would measure the solver's tolerance, not a disagreement.
MULTIPLIER_MASS_TOL = 1e-3

#: A state whose occupancy mass ∑_a p(s, a) is at most this carries "no mass": its policy row is
#: uniform and it is left out of the multiplier comparison. Interior-point solutions put
#: about the solver tolerance (1e-10) on states that the optimal policy never visits.
SUPPORT_TOL = 1e-8


def _resolve_solver(solver: str) -> str:
    import cvxpy as cp

    if not isinstance(solver, str):
        raise InvalidInputError(f"solver must be a CVXPY solver name (a string); got {solver!r}")
    installed = cp.installed_solvers()
    name = solver.upper()
    if name not in installed:
        raise InvalidInputError(
            f"unknown or uninstalled CVXPY solver {solver!r}; installed: {', '.join(installed)} "
            "(case-insensitive); pass one of them, e.g. solver='CLARABEL' (--solver CLARABEL)"
        )
    return name


#: What to use instead when the LP fails.
POLICY_ITERATION = "policy iteration (exactrl.dp.policy_iteration; CLI: exactrl solve pi)"


def _solve_lp(problem, solver: str, options: dict[str, Any], what: str) -> int:
    """One LP solve with the given options; its iterations (SolverError unless "optimal")."""
    return solve_ladder(problem, solver, [options], what, POLICY_ITERATION)[0]


def solve_ladder(
    problem, solver: str, ladder: list[dict[str, Any]], what: str, fallback: str
) -> tuple[int, float]:
    """Solve ``problem`` with the first option set of ``ladder`` that reaches "optimal".

    Moves to the next set on "optimal_inaccurate" (Clarabel's AlmostSolved: the tight gap target
    stalled on roundoff) or a numerical failure; any other status (infeasible, unbounded, an
    iteration limit), or a failure of the last set, raises SolverError naming the status and the
    solver. Returns the iterations (summed over the attempts) and the gap tolerance that was met
    (NaN for a solver's own default).
    """
    import cvxpy as cp

    iterations = 0
    for attempt, options in enumerate(ladder):
        last = attempt == len(ladder) - 1
        try:
            with warnings.catch_warnings():
                # CVXPY warns "Solution may be inaccurate" for inaccurate statuses; we decide.
                warnings.simplefilter("ignore", UserWarning)
                problem.solve(solver=solver, **options)
        except cp.error.SolverError as error:
            if not last:
                continue
            raise SolverError(
                f"{what}: CVXPY solver {solver} failed ({error}); try another solver "
                f"(installed: {', '.join(cp.installed_solvers())}) or {fallback}"
            ) from error
        except TypeError as error:  # an option the solver does not know
            raise InvalidInputError(
                f"{what}: solver {solver} rejected an option of {sorted(options)}: {error}; "
                "check the option names in the solver's documentation"
            ) from error
        stats = problem.solver_stats
        count = getattr(stats, "num_iters", None) if stats is not None else None
        iterations += int(count) if count is not None else 0
        if problem.status == cp.OPTIMAL:
            return iterations, float(options.get("tol_gap_rel", np.nan))
        if problem.status != cp.OPTIMAL_INACCURATE:
            break
    raise SolverError(
        f"{what}: CVXPY status {problem.status!r} from solver {solver}, expected 'optimal'; "
        "try another solver (solver=..., --solver for lp), raise its iteration limit or loosen "
        "its tolerances (from Python: solver options such as max_iter=..., tol_gap_rel=...), "
        f"or use {fallback}"
    )


def _policy_from_occupancy(p: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """π(a|s) = p(s,a)/∑_a p(s,a), uniform on states with mass ≤ SUPPORT_TOL; also the mask."""
    clipped = np.maximum(p, 0.0)
    mass = clipped.sum(axis=1)
    supported = mass > SUPPORT_TOL
    policy = np.full_like(p, 1.0 / p.shape[1])
    policy[supported] = clipped[supported] / mass[supported, None]
    return policy, supported


def solve_occupancy_lp(
    mdp: TabularMDP,
    *,
    solver: str = "CLARABEL",
    max_pairs: int = DEFAULT_MAX_PAIRS,
    **solver_options: Any,
) -> Solution:
    r"""Solve the occupancy-measure LP and, separately, its dual; certify both.

    See the module docstring for the two LPs, the positive weight of the dual and, for γ = 1, the
    gauge and the minimal bias.

    Parameters
    ----------
    mdp : TabularMDP
        The MDP; γ = 1 selects the average-reward LP.
    solver : str
        An installed CVXPY solver (case-insensitive). Clarabel gets :data:`CLARABEL_TOLERANCES`.
    max_pairs : int
        Refuse MDPs with more than this many state-action pairs (see "Size" in the module text).
    **solver_options
        Passed to ``Problem.solve`` (override the tolerances, e.g. ``max_iter=500``).

    Returns
    -------
    Solution
        ``algorithm="lp"``, ``solver=f"cvxpy/{SOLVER}"``; ``V`` from the dual LP (γ = 1: the bias
        h with :math:`h(s_\mathrm{ref}) = 0`), ``Q = r + γ P V`` (γ = 1: ``r - g + P h``),
        ``policy`` :math:`p^*(s,a)/\sum_a p^*(s,a)` (uniform on states with no mass, i.e. states
        the optimal occupancy never visits), ``objective`` :math:`\langle p^*, r\rangle` (γ = 1:
        the gain). ``certificate``: ``duality_gap`` :math:`|\langle p^*, r\rangle -
        (1-\gamma)\langle\nu_0, V\rangle|` (γ = 1: :math:`|\langle p^*, r\rangle - g|`),
        ``flow_residual`` (max violation of the flow equations and, for γ = 1, of ∑p = 1),
        ``primal_infeasibility`` :math:`\max(0, -\min p^*)`, ``dual_infeasibility``
        :math:`\max(0, \max(r + \gamma P V - V))` (γ = 1: :math:`\max(0, \max(r + P h - h - g))`),
        ``multiplier_gap`` (max :math:`|V - y|` over states with mass at least
        :data:`MULTIPLIER_MASS_TOL`, y the flow multipliers, re-gauged for γ = 1), and
        ``bellman_residual``, ``error_bound``: for γ < 1 those of :func:`exactrl.dp.certify`;
        for γ = 1 :math:`\|\max_a Q - h\|_\infty` and the bound
        :math:`\max(\max\delta - g, g - \min\delta)` on :math:`|g - g^*(s)|`, with
        :math:`\delta = \max_a(r + P h) - h` (valid for every MDP). ``iterations``: the solver's
        iterations summed over the problems solved. ``extras``: ``p`` (S, A), ``V_multipliers``
        (S,), ``dual_objective``, ``policy_greedy`` (greedy in Q, defined on every state); for
        γ = 1 also ``gain``, ``reference_state`` and ``bias`` (``"minimal"`` or
        ``"feasible (not unique: ...)"``).

    Raises
    ------
    InvalidInputError
        Unknown or uninstalled solver, options the solver rejects, or more than ``max_pairs``
        state-action pairs.
    SolverError
        A CVXPY status other than ``"optimal"`` (the message names it and the solver).

    Examples
    --------
    Puterman's Example 6.2.1 (γ = 0.95, start in state 0): :math:`V^* = (-60/7, -20)`.

    >>> import numpy as np
    >>> from exactrl import TabularMDP
    >>> P = np.zeros((2, 2, 2))
    >>> P[0, 0] = [0.5, 0.5]; P[0, 1] = [0.0, 1.0]; P[1, :, 1] = 1.0
    >>> mdp = TabularMDP(P=P, r=[[5.0, 10.0], [-1.0, -1.0]], gamma=0.95, nu0=[1.0, 0.0])
    >>> sol = solve_occupancy_lp(mdp)
    >>> np.round(sol.V, 6), round(sol.objective, 6), int(sol.policy[0].argmax())
    (array([ -8.571429, -20.      ]), -0.428571, 0)
    >>> sol.certificate["duality_gap"] < 1e-7
    True
    """
    import cvxpy as cp

    name = _resolve_solver(solver)
    if isinstance(max_pairs, bool) or not isinstance(max_pairs, int | np.integer) or max_pairs < 1:
        raise InvalidInputError(f"max_pairs must be a positive integer; got {max_pairs!r}")
    S, A = mdp.num_states, mdp.num_actions
    SA = S * A
    if SA > max_pairs:
        raise InvalidInputError(
            f"the LP has S*A = {S}*{A} = {SA} state-action pairs, above max_pairs = {max_pairs}; "
            "the CVXPY LP is the reference for small MDPs (up to ~1e4 pairs: Clarabel takes ~2 s "
            "at 1e3 states and ~13 min at 1e4 states with 5 actions). Use policy iteration or "
            "modified policy iteration (exactrl.dp, CLI `exactrl solve pi` / `mpi`), "
            "or pass a larger max_pairs (--max-pairs)"
        )
    options = dict(CLARABEL_TOLERANCES) if name == "CLARABEL" else {}
    options.update(solver_options)
    solver_label = f"cvxpy/{name}"
    start = time.perf_counter()

    gamma = mdp.gamma
    average = gamma >= 1.0
    r_flat = np.asarray(mdp.r, dtype=np.float64).ravel()  # index s*A + a, C order
    # E (S*A, S) maps a state-value vector to state-action rows: (E V)(s, a) = V(s).
    E = sp.csr_matrix((np.ones(SA), (np.arange(SA), np.arange(SA) // A)), shape=(SA, S))
    bellman = (E - gamma * mdp.P).tocsr()  # (S*A, S): rows V(s) - γ Σ P V
    flow = bellman.T.tocsr()  # (S, S*A): (E - γP)ᵀ p = Σ_a p(s',a) - γ Σ P p
    rhs = np.zeros(S) if average else (1.0 - gamma) * mdp.nu0

    # --- Primal: the occupancy measure. ---
    p_var = cp.Variable(SA)
    flow_constraint = flow @ p_var == rhs
    constraints = [flow_constraint, p_var >= 0]
    if average:
        constraints.append(cp.sum(p_var) == 1.0)
    primal = cp.Problem(cp.Maximize(r_flat @ p_var), constraints)
    iterations = _solve_lp(primal, name, options, "occupancy LP (primal)")
    p_flat = np.asarray(p_var.value, dtype=np.float64)
    multipliers = np.asarray(flow_constraint.dual_value, dtype=np.float64).reshape(S)
    p = p_flat.reshape(S, A)
    primal_value = float(r_flat @ p_flat)
    policy, _ = _policy_from_occupancy(p)

    # The strictly positive weight that makes the dual's solution unique (module docstring).
    weight = 0.5 * (mdp.nu0 + 1.0 / S)
    extras: dict[str, Any] = {}

    if not average:
        # --- Dual: the Bellman inequalities, a separate problem. ---
        V_var = cp.Variable(S)
        dual = cp.Problem(cp.Minimize(weight @ V_var), [bellman @ V_var >= r_flat])
        iterations += _solve_lp(dual, name, options, "occupancy LP (dual)")
        V = np.asarray(V_var.value, dtype=np.float64)
        dual_value = float((1.0 - gamma) * (mdp.nu0 @ V))
        Q = mdp.backup(V)
        flow_residual = float(np.max(np.abs(flow @ p_flat - rhs)))
        dual_infeasibility = max(0.0, float(np.max(Q - V[:, None])))
        bound = certify(mdp, V)
        V_multipliers = multipliers
    else:
        # --- Dual, stage 1: the optimal gain. ---
        g_var = cp.Variable()
        h_var = cp.Variable(S)
        dual = cp.Problem(cp.Minimize(g_var), [g_var + bellman @ h_var >= r_flat])
        iterations += _solve_lp(dual, name, options, "average-reward LP (dual, gain)")
        gain = float(g_var.value)
        dual_value = gain
        reference = int(np.argmax(p.sum(axis=1)))
        h_feasible = np.asarray(h_var.value, dtype=np.float64)
        h_feasible = h_feasible - h_feasible[reference]
        # --- Dual, stage 2: the least bias with h(reference) = 0. ---
        V, extras["bias"], more = _least_bias(
            mdp, h_feasible, gain, reference, weight, name, options
        )
        iterations += more
        Q = mdp.r - gain + (mdp.P @ V).reshape(S, A)
        flow_residual = float(max(np.max(np.abs(flow @ p_flat)), abs(float(p_flat.sum()) - 1.0)))
        dual_infeasibility = max(0.0, float(np.max(Q - V[:, None])))
        delta = (mdp.r + (mdp.P @ V).reshape(S, A)).max(axis=1) - V
        bound = {
            "bellman_residual": float(np.max(np.abs(delta - gain))),
            "error_bound": float(max(np.max(delta) - gain, gain - np.min(delta))),
        }
        V_multipliers = multipliers - multipliers[reference]
        extras.update(gain=gain, reference_state=reference)

    heavy = p.sum(axis=1) >= MULTIPLIER_MASS_TOL
    multiplier_gap = float(np.max(np.abs(V - V_multipliers)[heavy])) if heavy.any() else 0.0
    certificate = {
        "duality_gap": abs(primal_value - dual_value),
        "flow_residual": flow_residual,
        "primal_infeasibility": max(0.0, -float(np.min(p_flat))),
        "dual_infeasibility": dual_infeasibility,
        "multiplier_gap": multiplier_gap,
        **bound,
    }
    extras.update(
        p=p,
        V_multipliers=V_multipliers,
        dual_objective=dual_value,
        policy_greedy=_greedy(Q),
    )
    return Solution(
        algorithm="lp",
        V=V,
        Q=Q,
        policy=policy,
        objective=primal_value,
        certificate=certificate,
        solver=solver_label,
        status="optimal",
        iterations=iterations,
        time_s=time.perf_counter() - start,
        extras=extras,
    )


def _greedy(Q: np.ndarray) -> np.ndarray:
    from exactrl.dp import greedy_policy

    return greedy_policy(Q)


def _least_bias(
    mdp: TabularMDP,
    h: np.ndarray,
    gain: float,
    reference: int,
    weight: np.ndarray,
    solver: str,
    options: dict[str, Any],
) -> tuple[np.ndarray, str, int]:
    """Second γ = 1 dual stage (module docstring): the least h with h(reference) = 0."""
    import cvxpy as cp

    S, A = mdp.num_states, mdp.num_actions
    if S == 1:
        return np.zeros(1), "minimal", 0
    others = np.flatnonzero(np.arange(S) != reference)
    rows = (others[:, None] * A + np.arange(A)).ravel()  # pairs (s, a), s != reference, C order
    # h(s) - Σ_{t != ref} P h(t) >= r(s, a) - g (h(ref) = 0 drops out of P h).
    E_rows = sp.csr_matrix(
        (np.ones(rows.size), (np.arange(rows.size), np.repeat(np.arange(others.size), A))),
        shape=(rows.size, others.size),
    )
    lhs = (E_rows - mdp.P[rows][:, others]).tocsr()
    rhs = mdp.r.ravel()[rows] - gain
    x = cp.Variable(others.size)
    problem = cp.Problem(cp.Minimize(weight[others] @ x), [lhs @ x >= rhs])
    try:
        iterations = _solve_lp(problem, solver, options, "average-reward LP (dual, bias)")
    except SolverError:
        if problem.status not in (cp.UNBOUNDED, cp.UNBOUNDED_INACCURATE):
            raise
        return h, "feasible (not unique: multichain or non-communicating optimal classes)", 0
    result = np.zeros(S)
    result[others] = x.value
    return result, "minimal", iterations
