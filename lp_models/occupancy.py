r"""The linear program over occupancy measures, and its dual: as two CVXPY problems, or (γ < 1) as
two sparse LPs handed to HiGHS directly.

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

**Average reward (γ = 1): the multichain LP** (Puterman §9.3). With :math:`B = E - P` and a
strictly positive weight c, the dual LP has a gain vector g and a bias h,

.. math::

    \min_{g, h}\; \langle c, g\rangle \quad\text{s.t.}\quad
    g(s) \ge \sum_{s'} P(s' \mid s,a)\, g(s'), \qquad
    g(s) + h(s) \ge r(s,a) + \sum_{s'} P(s' \mid s,a)\, h(s') \qquad \forall (s, a),

and its dual, the primal, has two nonnegative state-action variables x and y:

.. math::

    \max_{x, y \ge 0}\; \langle r, x\rangle \quad\text{s.t.}\quad
    B^\top x = 0, \qquad E^\top x + B^\top y = c .

Every feasible g dominates the optimal gain :math:`g^*` (Puterman Thm 9.3.4), so with c > 0 the
dual's g is :math:`g^*` on *every* state, uniquely; with :math:`c = \nu_0` it would be pinned only
on the states that ν0 reaches (as in the discounted case). We take :math:`c = (\nu_0 + 1/S)/2` and
report the optimal average reward from ν0, :math:`\langle\nu_0, g^*\rangle`. (The unichain LP,
:math:`\max\langle p, r\rangle` over stationary distributions p, would give
:math:`\max_s g^*(s)` instead, the best recurrent class whether ν0 reaches it or not.)

The policy (Puterman Thm 9.3.8): :math:`\pi(a|s) = x(s,a)/\sum_a x(s,a)` on
:math:`S_x = \{s: \sum_a x(s,a) > 0\}` and :math:`y(s,a)/\sum_a y(s,a)` elsewhere. It is optimal
for every optimal (x, y), not only a basic one, which matters for an interior-point solution:
summing :math:`B^\top x = 0` over :math:`S_x` shows :math:`S_x` closed under π and x an invariant
measure there, so :math:`S_x` consists of recurrent states, on which complementary slackness
(:math:`g^* + h = r + P h` where x > 0, and :math:`g^*` superharmonic, hence constant on a
recurrent class) gives :math:`g^\pi = g^*`; off :math:`S_x`, :math:`\sum_a y(s,a) \ge c(s) +
\sum_{s' \notin S_x} P_\pi(s \mid s') \sum_a y(s',a)` with c > 0 leaves no closed class, so those
states are transient, and y > 0 only where :math:`P_a g^* = g^*` makes :math:`g^*` harmonic for
π, so :math:`g^\pi = P^*_\pi g^* = g^*` there too. This is where the strict positivity of c is
needed a second time: with c(s) = 0 a state off :math:`S_x` may carry no y at all.

h is not unique (beyond constants, the inequalities leave h free from above where they are not
tight). Where the dual's g is constant (unichain and weakly communicating MDPs), a second LP,
with that gain fixed and the gauge :math:`h(s_\mathrm{ref}) = 0` at the state
:math:`s_\mathrm{ref}` of largest mass in x (a recurrent state of an optimal policy), takes the
least h over the other states:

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
the gain is not constant, or the second LP is unbounded (optimal classes that do not communicate:
h on such a class can drop without limit), the first stage's h, a feasible but non-unique bias,
is kept and ``extras["bias"]`` says so.

**Polish.** An interior-point solution is accurate to the solver's tolerance, relative to the
scale of the problem: V to about 2e-8 at γ = 0.999 on NChain. The returned V, Q and policy are
therefore those of the LP's policy after exact policy iteration from it: one exact evaluation
(:func:`exactrl.dp.policy_evaluation`; γ = 1: :func:`exactrl.dp.gain_and_bias`), and improvement
steps where the policy is not greedy for its own value (it puts mass on an action whose Q is below
the best by more than the evaluation can err: :func:`exactrl.dp.policy_iteration`'s threshold; γ
= 1: :func:`exactrl.dp.multichain_policy_iteration`'s lexicographic steps). Rows of an
interior-point policy that split the mass between tied optimal actions are kept as they are; a row
with any mass on a worse action (an interior point leaves about 1e-10 there) and the uniform row of
a state without mass become the greedy action, so the polish takes two to four evaluations on the
built-in environments (the whole LP: 0.04 s at 104 states); V then agrees with policy iteration to
about 1e-14 up to γ = 0.999. For γ < 1 the polish starts, on the states without mass, from the
action greedy for the separately solved dual's V (which is :math:`V^*` on every state: the weight
c > 0), not from the uniform row that ``conic_policy`` reports there: from the uniform row, policy
iteration needs about one step per cell of the longest path on a maze the start state does not
explore (10^4 states: 3.7 s of polish against 0.7 s for both LPs). Both certificates are
reported: the conic one of the solver's (V, p) under the original keys, the polished one under
``polished_*`` keys.

**Infeasible actions** (``mdp.actions``): only feasible pairs are LP variables (p, x, y) and only
their inequalities enter the dual; Q is ``-inf`` on infeasible pairs, and a state with no mass
gets the uniform policy over its feasible actions (``mdp.uniform_policy()``).

**Direct HiGHS routes** (``solver="highs-simplex"`` or ``"highs-ipm"``, γ < 1). The same two
LPs, the primal :math:`\min -\langle r, p\rangle` s.t. :math:`(E-\gamma P)^\top p =
(1-\gamma)\nu_0`, p ≥ 0 and, separately, the dual :math:`\min\langle c, V\rangle` s.t.
:math:`(E-\gamma P)V \ge r`, assembled as scipy.sparse matrices on the feasible pairs and passed
to HiGHS's C API through ``highspy`` (:func:`lp_models.highs.solve_highs_lp`), with no CVXPY
canonicalization. The primal's row duals y give the multipliers :math:`-y` (HiGHS's sign
convention for a minimization), compared with the dual's V as above. ``highs-simplex`` runs the
primal simplex on the primal and the dual simplex on the dual (the other pairing was 2-5x
slower on the mazes and random MDPs measured); ``highs-ipm`` runs HiGHS's interior point (IPX)
with crossover. Either way both answers are vertices (``extras["vertex"]``), so the conic
certificate is at roundoff (duality gap 1e-17, ``error_bound`` 0 on the mazes below) instead of
at an interior-point tolerance, and the polish takes one evaluation. The certificate and the
polish are those of the CVXPY route (one shared function). γ = 1 is refused with an error that
names the CVXPY route (``solver="CLARABEL"``).

Why ``highspy`` and not ``scipy.optimize.linprog(method="highs-ipm")``: on the 10^5-state maze
(``gridmaze:size=360``) both run the same interior point with crossover to the same vertex
(identical certificates: gap 2e-19, all residuals 0), linprog in 103 s + 119 s (primal + dual),
highspy in 101 s + 115 s; but only highspy selects the *primal* simplex (linprog's
``highs-ds`` is the dual simplex only), which is what makes the maze fast (below), and it reports
whether the solution is basic.

**Warm start** (``highs-simplex``, on by default: ``warm_start``, ``--warm-start on|off``). Both
simplex runs start from the basis of one deterministic policy π, the greedy policy of
:func:`exactrl.dp.modified_policy_iteration`: in the primal the pairs (s, π(s)) are basic (the
basis matrix is :math:`(I - \gamma P_\pi)^\top`, nonsingular for γ < 1, and
:math:`p_\pi = (1-\gamma)\nu_0^\top (I - \gamma P_\pi)^{-1} \ge 0` is feasible), in the dual V
and the slacks of the other pairs (V = V^π, with nonnegative multipliers: dual feasible). The
basis is optimal exactly when π is, so the simplex checks the guess (reduced costs, primal
feasibility at HiGHS's 1e-7 tolerances) and pivots on from it where it is not: a wrong guess
costs pivots, never the answer (tests start it from the worst-looking policy). From MPI's policy
the solver reports 0 iterations on the mazes and random MDPs measured; the time left is HiGHS's
factorization of the basis, which stays sparse on mazes (the 10^5-state maze: about 1.4 s in
all, against about a minute cold) and fills in on random MDPs (10^3 states: 0.8 s against 7 s
cold; 10^4 states: 212 s to factorize, as long as the cold run or longer). ``iterations`` and
``extras["warm_start"]`` say what ran; ``extras["times_s"]["warm_start"]`` is MPI's time.

**Size.** The CVXPY LP is the reference for small problems, up to about 10^4 state-action pairs.
Measured with Clarabel on random sparse MDPs (5 actions, 5 successors per pair, γ = 0.95, 2 CPU
cores; primal + dual): S = 100: 0.05 s; 10^3: 2 s; 2·10^3: 8 s; 3·10^3: 21 s; 10^4: 13 min (the
KKT factorization fills in on random graphs). The per-state accuracy of V also degrades with S
(``error_bound`` 1e-7 at S ≤ 10^3, up to 3e-5 at S = 2·10^3), which the certificate reports.
Beyond that use policy iteration or modified policy iteration (:mod:`exactrl.dp`, CLI
``exactrl solve pi`` / ``mpi``). :func:`solve_occupancy_lp` refuses more than ``max_pairs``
(default :data:`DEFAULT_MAX_PAIRS` for CVXPY, :data:`HIGHS_MAX_PAIRS` for the direct HiGHS
routes) state-action pairs unless told otherwise.

The routes compared without the warm start (``bench/bench_lp.py``, one run, γ = 0.99, random MDPs
with 5 actions and 8 successors per pair; 2 CPU cores shared with two training jobs and another
test run, load average about 4, so the times are inflated about 1.5-2x; seconds in total, primal /
dual in brackets; the polish takes under 0.6 s everywhere; every polished V agrees with MPI
certified to 1e-10 to 1e-14 or better):

=============================  ==================  ========================  =================
problem (states, pairs)        highs-simplex cold  highs-ipm                 CLARABEL (CVXPY)
=============================  ==================  ========================  =================
maze size=36 (915, 3660)       0.06                0.12                      0.06
maze size=115 (10177, 4.1e4)   0.83 (0.38 / 0.30)  3.4 (1.3 / 2.0)           1.2 (0.56 / 0.37)
maze size=360 (102190, 4.1e5)  57 (35 / 21)        > 150 (alone: 101 / 115)  22 (13 / 8.7)
random S=1e3 (5e3 pairs)       7.3 (3.8 / 3.5)     2.6 (2.2 / 0.37)          1.4 (0.68 / 0.59)
random S=1e4 (5e4 pairs)       > 150 (see below)   > 200                     > 200 (13 min)
random S=1e5 (5e5 pairs)       > 100               > 100                     (not run)
=============================  ==================  ========================  =================

Certificates: the HiGHS answers are vertices, with duality gap 1e-17 and ``error_bound`` 0 on
the mazes and 6e-8 (simplex) / 6e-7 (ipm) on the random MDP (HiGHS's feasibility tolerance
1e-7), where Clarabel's interior point has gap 4e-9 and ``error_bound`` 1e-5 (915 states), 5e-5
(10^4) and 1.6e-4 (10^5) on the mazes, 5e-7 on the random MDP; after the polish all routes
agree (``polished_error_bound`` 2e-11 or better). So on the maze the CVXPY route scales far past
its default limit (a near-planar graph: the KKT factorization does not fill in) and is the
fastest; the direct routes' gain there is a vertex (an exact certificate before the polish), not
speed, and IPX's interior point is the slowest route (its normal equations are solved by
preconditioned CG, which the long paths of a maze make hard). On random MDPs every route fills
in: at 10^4 states the interior points run past 200 s per solve (IPX: 236 s for the primal
alone) and HiGHS's simplex runs past 150 s (without the scaling of the primal's right-hand side
by its largest entry it stopped with model status "Not Set" after 94 s, 86 s of them in its
presolve's search for dependent equations). :data:`HIGHS_MAX_PAIRS` (10^6) admits mazes up to
about 2.5·10^5 states.

References
----------
.. [1] M. L. Puterman, *Markov Decision Processes*, Wiley 1994, §6.9 (discounted LP), §8.8
   (average-reward LP, unichain), §9.2 (multichain policy iteration) and §9.3 (multichain LP,
   Thm 9.3.8: the policy of an optimal solution).
"""

from __future__ import annotations

import dataclasses
import functools
import time
import warnings
from collections.abc import Callable
from typing import Any

import numpy as np
import scipy.sparse as sp

from exactrl.dp import _ROUNDOFF, certify  # _ROUNDOFF: the roundoff rule of policy iteration
from exactrl.errors import InvalidInputError, SolverError
from exactrl.mdp import TabularMDP
from exactrl.solution import Solution

__all__ = [
    "CLARABEL_TOLERANCES",
    "DEFAULT_MAX_PAIRS",
    "GAIN_TIE_RTOL",
    "HIGHS_MAX_PAIRS",
    "HIGHS_ROUTES",
    "MULTIPLIER_MASS_TOL",
    "POLISH_MAX_STEPS",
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


#: The direct HiGHS routes (no CVXPY; module docstring, "Direct HiGHS routes"), by solver name
#: (case-insensitive): the HiGHS options of the primal solve and of the dual solve. ``highs-ipm``:
#: HiGHS's interior point (IPX) with crossover, so both answers are vertices; ``highs-simplex``:
#: the primal simplex on the occupancy primal and the dual simplex on the Bellman dual (both the
#: pivots of a policy-iteration-like walk over vertices; the other pairing is 2-5x slower here).
HIGHS_ROUTES: dict[str, tuple[dict[str, Any], dict[str, Any]]] = {
    "highs-ipm": (
        {"solver": "ipm", "run_crossover": "on"},
        {"solver": "ipm", "run_crossover": "on"},
    ),
    "highs-simplex": (
        {"solver": "simplex", "simplex_strategy": 4},  # primal simplex
        {"solver": "simplex", "simplex_strategy": 1},  # dual simplex
    ),
}

#: The direct route that starts from a basis by default (``warm_start``, module docstring).
WARM_START_ROUTE = "highs-simplex"

#: Largest S·A the direct HiGHS routes accept by default: 10^6 pairs. The 10^5-state maze
#: (4·10^5 pairs) takes about a second with ``highs-simplex`` from MPI's policy, a minute cold;
#: random MDPs fill in far earlier (module docstring, "Warm start" and "Size").
HIGHS_MAX_PAIRS = 1_000_000


def _resolve_solver(solver: str) -> str:
    """The canonical name: a key of :data:`HIGHS_ROUTES` or an installed CVXPY solver."""
    import cvxpy as cp

    if not isinstance(solver, str):
        raise InvalidInputError(f"solver must be a CVXPY solver name (a string); got {solver!r}")
    if solver.lower() in HIGHS_ROUTES:
        return solver.lower()
    installed = cp.installed_solvers()
    name = solver.upper()
    if name not in installed:
        raise InvalidInputError(
            f"unknown or uninstalled CVXPY solver {solver!r}; installed: {', '.join(installed)} "
            f"(case-insensitive), or a direct HiGHS route: {', '.join(HIGHS_ROUTES)}; pass one "
            "of them, e.g. solver='CLARABEL' (--solver CLARABEL)"
        )
    return name


#: What to use instead when the LP fails (γ < 1, and γ = 1, which the CLI's pi refuses).
POLICY_ITERATION = "policy iteration (exactrl.dp.policy_iteration; CLI: exactrl solve pi)"
MULTICHAIN_POLICY_ITERATION = (
    "multichain policy iteration (exactrl.dp.multichain_policy_iteration, from Python)"
)


def _solve_lp(
    problem, solver: str, options: dict[str, Any], what: str, instead: str = POLICY_ITERATION
) -> int:
    """One LP solve with the given options; its iterations (SolverError unless "optimal")."""
    return solve_ladder(problem, solver, [options], what, instead)[0]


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


#: Most policy-iteration steps of the polish (module docstring, "Polish"); one is the rule.
POLISH_MAX_STEPS = 1_000

#: In the γ = 1 certificate, an action counts as gain-maximizing at s when its (P g)(s) is within
#: this much of ``1 + max |r|`` of the best: the conic gain is accurate to about 1e-10 of that
#: scale, and distinct gains of two classes differ by far more.
GAIN_TIE_RTOL = 1e-8


@dataclasses.dataclass(frozen=True)
class _Pairs:
    """The feasible state-action pairs, the LP's variables: flat index ``s*A + a``, the (n, S)
    state indicator E, the (n, S) rows of P and the rewards."""

    index: np.ndarray
    E: sp.csr_matrix
    P: sp.csr_matrix
    r: np.ndarray

    @classmethod
    def of(cls, mdp: TabularMDP) -> _Pairs:
        S, A = mdp.num_states, mdp.num_actions
        index = np.flatnonzero(mdp.actions.ravel())
        E = sp.csr_matrix(
            (np.ones(index.size), (np.arange(index.size), index // A)), shape=(index.size, S)
        )
        return cls(index, E, mdp.P[index].tocsr(), mdp.r.ravel()[index])

    def scatter(self, mdp: TabularMDP, values: np.ndarray) -> np.ndarray:
        """Values on the feasible pairs as an (S, A) array, 0 on the infeasible ones."""
        full = np.zeros(mdp.num_states * mdp.num_actions)
        full[self.index] = values
        return full.reshape(mdp.num_states, mdp.num_actions)


def _policy_from_occupancy(mdp: TabularMDP, p: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """π(a|s) = p(s,a)/∑_a p(s,a) on states with mass > SUPPORT_TOL, elsewhere uniform over the
    feasible actions; also the mask of the states with mass."""
    clipped = np.maximum(p, 0.0)
    mass = clipped.sum(axis=1)
    supported = mass > SUPPORT_TOL
    policy = np.array(mdp.uniform_policy(), dtype=np.float64)
    policy[supported] = clipped[supported] / mass[supported, None]
    return policy, supported


def _multichain_policy(mdp: TabularMDP, x: np.ndarray, y: np.ndarray) -> np.ndarray:
    """Puterman Thm 9.3.8 (module docstring): x/∑x on the states with x mass, y/∑y elsewhere,
    uniform over the feasible actions where neither has mass above SUPPORT_TOL.

    Entries of at most SUPPORT_TOL of their row are dropped (the row renormalized): they are
    zeros at the solver's accuracy, and at γ = 1 a leak of any size can change the recurrent
    classes of the policy, hence its gain (an interior point leaves about 1e-11 on actions that
    leave an optimal class).
    """
    policy, supported = _policy_from_occupancy(mdp, x)
    y = np.maximum(y, 0.0)
    mass = y.sum(axis=1)
    use_y = ~supported & (mass > SUPPORT_TOL)
    policy[use_y] = y[use_y] / mass[use_y, None]
    policy = np.where(policy > SUPPORT_TOL, policy, 0.0)
    return policy / policy.sum(axis=1, keepdims=True)


def solve_occupancy_lp(
    mdp: TabularMDP,
    *,
    solver: str = "CLARABEL",
    max_pairs: int | None = None,
    warm_start: bool | None = None,
    **solver_options: Any,
) -> Solution:
    r"""Solve the occupancy-measure LP and, separately, its dual; certify both; polish.

    See the module docstring for the two LPs (γ = 1: the multichain pair), the positive weight
    of the dual, for γ = 1 the policy of Puterman's Thm 9.3.8 and the least bias, and the polish.

    Parameters
    ----------
    mdp : TabularMDP
        The MDP; γ = 1 selects the (multichain) average-reward LP. Infeasible actions
        (``mdp.actions``) are not LP variables.
    solver : str
        An installed CVXPY solver (case-insensitive; Clarabel gets :data:`CLARABEL_TOLERANCES`),
        or a direct HiGHS route of :data:`HIGHS_ROUTES`, ``"highs-simplex"`` or ``"highs-ipm"``
        (γ < 1 only; module docstring, "Direct HiGHS routes"). ``"HIGHS"`` is CVXPY's HiGHS.
    max_pairs : int or None
        Refuse MDPs with more than this many state-action pairs (see "Size" in the module text);
        None: :data:`DEFAULT_MAX_PAIRS` for a CVXPY solver, :data:`HIGHS_MAX_PAIRS` for a direct
        HiGHS route.
    warm_start : bool or None
        ``highs-simplex`` only: start both simplex runs from the basis of the greedy policy of
        :func:`exactrl.dp.modified_policy_iteration` (module docstring, "Warm start"). None:
        on for ``highs-simplex``; True with another solver is an error.
    **solver_options
        Passed to ``Problem.solve`` (override the tolerances, e.g. ``max_iter=500``); for a direct
        HiGHS route, HiGHS options (``Highs.setOptionValue``, e.g. ``time_limit=60.0``) set for
        both solves over the route's own.

    Returns
    -------
    Solution
        ``algorithm="lp"``, ``solver=f"cvxpy/{SOLVER}"`` (direct HiGHS: ``"highs/simplex"``,
        ``"highs/ipm"``), ``iterations`` the solver's iterations summed over the problems solved
        (HiGHS: simplex + interior point + crossover); ``-inf`` in Q on infeasible pairs.

        - ``V``, ``Q``, ``policy``: the *polished* ones (module docstring, "Polish"): the policy
          after exact policy iteration from the LP's policy and its exact value,
          :math:`V = V^\pi`, ``Q = r + γ P V``. γ = 1: ``V`` is the bias of that policy
          re-gauged to :math:`h(s_\mathrm{ref}) = 0` (it solves the multichain optimality
          equations) and ``Q = r - g(s) + P h``.
        - ``objective``: :math:`\langle p^*, r\rangle` of the conic primal, as before (the
          polished :math:`(1-\gamma)\langle\nu_0, V\rangle` is ``extras["polished_objective"]``);
          γ = 1: :math:`\langle\nu_0, g\rangle` of the polished gain, the optimal average reward
          from ν0 (the multichain primal's own value is :math:`\langle c, g^*\rangle`).
        - ``certificate`` of the conic solution: ``duality_gap`` :math:`|\langle p^*, r\rangle -
          (1-\gamma)\langle\nu_0, V\rangle|` (γ = 1: :math:`|\langle r, x\rangle - \langle c,
          g\rangle|`); ``flow_residual``, the largest violation of the flow equations (γ = 1: of
          both groups); ``primal_infeasibility`` :math:`\max(0, -\min p^*)` (γ = 1: of x and y);
          ``dual_infeasibility`` :math:`\max(0, \max(r + \gamma P V - V))` (γ = 1: also of
          :math:`P g - g`); ``multiplier_gap``: γ < 1 max :math:`|V - y|` over the states with
          mass at least :data:`MULTIPLIER_MASS_TOL`, y the flow multipliers; γ = 1 max
          :math:`|g - \lambda|` over all states, λ the multipliers of :math:`E^\top x + B^\top y
          = c`; ``bellman_residual``, ``error_bound``: γ < 1 those of
          :func:`exactrl.dp.certify`; γ = 1 :math:`\|\max_{a \in A_g} (r + P h) - g - h\|_\infty`
          and the bound :math:`\max_s \max(\max\delta - g(s), g(s) - \min\delta)` on
          :math:`|g(s) - g^*(s)|`, :math:`\delta = \max_a(r + P h) - h` (valid for every MDP,
          tight where :math:`g^*` is constant), and ``gain_residual``
          :math:`\|\max_a P_a g - g\|_\infty`.
        - ``certificate`` of the polished solution: ``polished_bellman_residual``,
          ``polished_error_bound`` (the same formulas for the returned V and g), γ < 1
          ``polish_shift`` :math:`\|V - V_\mathrm{conic}\|_\infty`, γ = 1
          ``polished_gain_residual``.
        - ``extras``: ``p`` (S, A) (γ = 1: the Cesàro-limit state-action distribution of the
          returned policy from ν0, so :math:`\langle p, r\rangle` = ``objective``; the LP's x,
          weighted by c, is ``x``); ``V_multipliers`` (S,); ``dual_objective``, the
          dual's ν0-weighted value :math:`(1-\gamma)\langle\nu_0, V\rangle` (γ = 1
          :math:`\langle\nu_0, g\rangle`); ``policy_greedy``, greedy for the returned values on
          every state (γ = 1 lexicographic: :func:`exactrl.dp.average_reward_greedy`);
          ``conic_V``, ``conic_Q``, ``conic_policy`` (:math:`p^*/\sum_a p^*`; γ = 1 Thm 9.3.8,
          entries at most :data:`SUPPORT_TOL` of their row dropped), ``conic_objective``
          (:math:`\langle p^*, r\rangle`; γ = 1 :math:`\langle\nu_0, g_\mathrm{conic}\rangle`),
          ``polished_objective``, ``polish_steps`` (policy evaluations). γ < 1 also:
          ``times_s`` (seconds of the ``primal`` and the ``dual`` solve, CVXPY's
          canonicalization included, and of the ``polish``; ``warm_start``: MPI's, for the
          warm start); direct HiGHS also ``vertex`` (both solutions basic) and
          ``warm_start`` (whether the simplex started from MPI's policy). γ = 1 also: ``gain``
          (the scalar :math:`\langle\nu_0, g\rangle`), ``gain_vector`` (g, (S,)),
          ``conic_gain_vector``, ``gain_multipliers`` (λ), ``y`` (S, A), ``reference_state``,
          ``recurrent_class`` (the returned policy's class of each state, -1 if transient) and
          ``bias`` (of ``conic_V``: ``"minimal"`` or ``"feasible (not unique: ...)"``).

    Raises
    ------
    InvalidInputError
        Unknown or uninstalled solver, options the solver rejects, more than ``max_pairs``
        state-action pairs, or γ = 1 with a direct HiGHS route.
    SolverError
        A CVXPY status other than ``"optimal"``, or a HiGHS model status other than "Optimal"
        (the message names it and the solver).

    Examples
    --------
    Puterman's Example 6.2.1 (γ = 0.95, start in state 0): :math:`V^* = (-60/7, -20)`.

    >>> import numpy as np
    >>> from exactrl import TabularMDP
    >>> P = np.zeros((2, 2, 2))
    >>> P[0, 0] = [0.5, 0.5]; P[0, 1] = [0.0, 1.0]; P[1, :, 1] = 1.0
    >>> mdp = TabularMDP(P=P, r=[[5.0, 10.0], [-1.0, -1.0]], gamma=0.95, nu0=[1.0, 0.0])
    >>> sol = solve_occupancy_lp(mdp)
    >>> bool(np.allclose(sol.V, [-60 / 7, -20.0], rtol=0.0, atol=1e-8)), int(sol.policy[0].argmax())
    (True, 0)
    >>> bool(abs(sol.objective - 0.05 * (-60 / 7)) < 1e-8)
    True
    >>> sol.certificate["duality_gap"] < 1e-7, bool(abs(sol.V[0] + 60 / 7) < 1e-12)
    (True, True)

    The same LP handed to HiGHS directly: a vertex, so V is exact before the polish too.

    >>> direct = solve_occupancy_lp(mdp, solver="highs-simplex")
    >>> direct.solver, direct.extras["vertex"], int(direct.policy[0].argmax())
    ('highs/simplex', True, 0)
    >>> bool(np.allclose(direct.extras["conic_V"], [-60 / 7, -20.0], rtol=0.0, atol=1e-12))
    True

    Two absorbing states paying 1 and 2, started half in each (γ = 1): the optimal average
    reward from ν0 is 1.5, the gain vector (1, 2).

    >>> P = np.zeros((2, 1, 2))
    >>> P[0, 0, 0] = P[1, 0, 1] = 1.0
    >>> mdp = TabularMDP(P=P, r=[[1.0], [2.0]], gamma=1.0, nu0=[0.5, 0.5])
    >>> sol = solve_occupancy_lp(mdp)
    >>> sol.objective, sol.extras["gain_vector"].tolist()
    (1.5, [1.0, 2.0])
    """
    name = _resolve_solver(solver)
    direct = name in HIGHS_ROUTES
    if warm_start is None:
        warm_start = name == WARM_START_ROUTE
    elif not isinstance(warm_start, bool | np.bool_):
        raise InvalidInputError(f"warm_start must be True, False or None; got {warm_start!r}")
    elif warm_start and name != WARM_START_ROUTE:
        raise InvalidInputError(
            f"warm_start applies to the simplex route only (solver={WARM_START_ROUTE!r}, "
            f"--solver {WARM_START_ROUTE}); got solver={solver!r}: drop warm_start (--warm-start)"
        )
    if max_pairs is None:
        max_pairs = HIGHS_MAX_PAIRS if direct else DEFAULT_MAX_PAIRS
    if isinstance(max_pairs, bool) or not isinstance(max_pairs, int | np.integer) or max_pairs < 1:
        raise InvalidInputError(f"max_pairs must be a positive integer; got {max_pairs!r}")
    if direct and mdp.gamma >= 1.0:
        raise InvalidInputError(
            f"solver {name!r} (the direct HiGHS route) solves gamma < 1 only; got gamma = "
            f"{mdp.gamma}; for the multichain average-reward LP (gamma = 1) use the CVXPY "
            "route, solver='CLARABEL' (--solver CLARABEL)"
        )
    S, A = mdp.num_states, mdp.num_actions
    SA = S * A
    if SA > max_pairs:
        if direct:
            why = (
                "the direct HiGHS route takes ~1 s for the 1e5-state maze (4e5 pairs) started "
                "from MPI's policy (~1 min without) and minutes from 1e4 states on random MDPs, "
                "whose factorizations fill in. Use "
            )
        else:
            why = (
                "the CVXPY LP is the reference for small MDPs (up to ~1e4 pairs: Clarabel takes "
                "~2 s at 1e3 states and ~13 min at 1e4 states with 5 actions on random MDPs; "
                "sparse mazes scale further, ~25 s at 1e5 states). Use "
                + (
                    ""
                    if mdp.gamma >= 1.0
                    else f"the direct HiGHS route (--solver highs-simplex, up to {HIGHS_MAX_PAIRS} "
                    "pairs by default; ~1 s and a vertex for a 1e5-state maze), "
                )
            )
        raise InvalidInputError(
            f"the LP has S*A = {S}*{A} = {SA} state-action pairs, above max_pairs = {max_pairs}; "
            + why
            + (
                MULTICHAIN_POLICY_ITERATION
                if mdp.gamma >= 1.0
                else "policy iteration or modified policy iteration (exactrl.dp, CLI `exactrl "
                "solve pi` / `mpi`)"
            )
            + ", or pass a larger max_pairs (--max-pairs)"
        )
    start = time.perf_counter()
    pairs = _Pairs.of(mdp)
    # The strictly positive weight that makes the dual's solution unique (module docstring).
    weight = 0.5 * (mdp.nu0 + 1.0 / S)
    if direct:
        solve_pair = functools.partial(
            _highs_pair,
            route=name,
            options=solver_options,
            start=_start(mdp) if warm_start else None,
        )
        fields = _discounted(mdp, pairs, weight, solve_pair)
        fields["extras"]["warm_start"] = bool(warm_start)
        label = "highs/" + name.removeprefix("highs-")
    else:
        options = dict(CLARABEL_TOLERANCES) if name == "CLARABEL" else {}
        options.update(solver_options)
        if mdp.gamma < 1.0:
            fields = _discounted(
                mdp, pairs, weight, functools.partial(_cvxpy_pair, solver=name, options=options)
            )
        else:
            fields = _average(mdp, pairs, weight, name, options)
        label = f"cvxpy/{name}"
    return Solution(
        algorithm="lp",
        solver=label,
        status="optimal",
        time_s=time.perf_counter() - start,
        **fields,
    )


def _discounted(
    mdp: TabularMDP, pairs: _Pairs, weight: np.ndarray, solve_pair: Callable[..., _LPPair]
) -> dict[str, Any]:
    """The γ < 1 LP pair, its certificate and the polish: the fields of the Solution.

    ``solve_pair(pairs, bellman, flow, rhs, weight)`` solves the primal and, separately, the dual
    (the CVXPY route :func:`_cvxpy_pair` or the direct HiGHS route :func:`_highs_pair`); the
    certificate and the polish are the same for both.
    """
    from exactrl import dp

    gamma = mdp.gamma
    bellman = (pairs.E - gamma * pairs.P).tocsr()  # rows V(s) - γ Σ P V of the feasible pairs
    flow = bellman.T.tocsr()  # (E - γP)ᵀ p = Σ_a p(s',a) - γ Σ P p
    rhs = (1.0 - gamma) * mdp.nu0
    lp = solve_pair(pairs, bellman, flow, rhs, weight)
    x, multipliers, V_conic = lp.x, lp.multipliers, lp.V
    p = pairs.scatter(mdp, x)
    primal_value = float(pairs.r @ x)
    dual_value = float((1.0 - gamma) * (mdp.nu0 @ V_conic))
    Q_conic = mdp.backup(V_conic)
    heavy = p.sum(axis=1) >= MULTIPLIER_MASS_TOL
    gap = np.abs(V_conic - multipliers)
    certificate = {
        "duality_gap": abs(primal_value - dual_value),
        "flow_residual": float(np.max(np.abs(flow @ x - rhs))),
        "primal_infeasibility": max(0.0, -float(np.min(x))),
        "dual_infeasibility": max(0.0, float(np.max(Q_conic - V_conic[:, None]))),
        "multiplier_gap": float(np.max(gap[heavy])) if heavy.any() else 0.0,
        **certify(mdp, V_conic),
    }
    conic_policy, supported = _policy_from_occupancy(mdp, p)

    # --- Polish: exact policy iteration from the LP's policy, greedy for the dual's V where the
    # primal has no mass (module docstring, "Polish"). ---
    start = time.perf_counter()
    start_policy = np.where(supported[:, None], conic_policy, dp.greedy_policy(Q_conic))
    V, policy, steps = _polish_discounted(mdp, start_policy)
    Q = mdp.backup(V)
    polished = certify(mdp, V)
    polish_time = time.perf_counter() - start
    certificate.update(
        polished_bellman_residual=polished["bellman_residual"],
        polished_error_bound=polished["error_bound"],
        polish_shift=float(np.max(np.abs(V - V_conic))),
    )
    extras = {
        "p": p,
        "V_multipliers": multipliers,
        "dual_objective": dual_value,
        "policy_greedy": dp.greedy_policy(Q),
        "conic_V": V_conic,
        "conic_Q": Q_conic,
        "conic_policy": conic_policy,
        "conic_objective": primal_value,
        "polished_objective": float((1.0 - gamma) * (mdp.nu0 @ V)),
        "polish_steps": steps,
        "times_s": {**lp.times_s, "polish": polish_time},
    }
    if lp.vertex is not None:
        extras["vertex"] = lp.vertex
    return {
        "V": V,
        "Q": Q,
        "policy": policy,
        "objective": primal_value,
        "certificate": certificate,
        "iterations": lp.iterations,
        "extras": extras,
    }


@dataclasses.dataclass(frozen=True)
class _LPPair:
    """The solved γ < 1 pair: the primal's x (on the feasible pairs) and its flow multipliers
    (the dependent route to V), the separately solved dual's V, the iterations summed, the
    times of the two solves (``times_s["primal"]``, ``["dual"]``) and, for HiGHS, whether both
    solutions are vertices (None where the solver does not say)."""

    x: np.ndarray
    multipliers: np.ndarray
    V: np.ndarray
    iterations: int
    times_s: dict[str, float]
    vertex: bool | None = None


def _cvxpy_pair(
    pairs: _Pairs,
    bellman: sp.csr_matrix,
    flow: sp.csr_matrix,
    rhs: np.ndarray,
    weight: np.ndarray,
    *,
    solver: str,
    options: dict[str, Any],
) -> _LPPair:
    """The γ < 1 primal and dual as two CVXPY problems (module docstring)."""
    import cvxpy as cp

    S = flow.shape[0]
    # --- Primal: the occupancy measure. ---
    start = time.perf_counter()
    p_var = cp.Variable(pairs.index.size)
    flow_constraint = flow @ p_var == rhs
    primal = cp.Problem(cp.Maximize(pairs.r @ p_var), [flow_constraint, p_var >= 0])
    iterations = _solve_lp(primal, solver, options, "occupancy LP (primal)")
    x = np.asarray(p_var.value, dtype=np.float64)
    multipliers = np.asarray(flow_constraint.dual_value, dtype=np.float64).reshape(S)
    primal_time = time.perf_counter() - start

    # --- Dual: the Bellman inequalities, a separate problem. ---
    start = time.perf_counter()
    V_var = cp.Variable(S)
    dual = cp.Problem(cp.Minimize(weight @ V_var), [bellman @ V_var >= pairs.r])
    iterations += _solve_lp(dual, solver, options, "occupancy LP (dual)")
    V = np.asarray(V_var.value, dtype=np.float64)
    times = {"primal": primal_time, "dual": time.perf_counter() - start}
    return _LPPair(x, multipliers, V, iterations, times)


def _start(mdp: TabularMDP) -> tuple[np.ndarray, float]:
    """The warm start's guess: the flat pairs ``s*A + π(s)`` of the greedy policy π of modified
    policy iteration at its default tolerance (feasible pairs: Q is -inf on the others), and
    the seconds it took."""
    from exactrl import dp

    start = time.perf_counter()
    policy = np.argmax(dp.modified_policy_iteration(mdp).policy, axis=1)
    greedy = np.arange(mdp.num_states) * mdp.num_actions + policy
    return greedy, time.perf_counter() - start


def _highs_pair(
    pairs: _Pairs,
    bellman: sp.csr_matrix,
    flow: sp.csr_matrix,
    rhs: np.ndarray,
    weight: np.ndarray,
    *,
    route: str,
    options: dict[str, Any],
    start: tuple[np.ndarray, float] | None = None,
) -> _LPPair:
    r"""The γ < 1 primal and dual as two LPs handed to HiGHS directly (module docstring,
    "Direct HiGHS routes").

    The primal is :math:`\min -\langle r, p\rangle` s.t. :math:`(E-\gamma P)^\top p =
    (1-\gamma)\nu_0`, p ≥ 0; HiGHS's row duals y of it satisfy :math:`-r - (E-\gamma P) y \ge
    0`, so the multipliers on V's scale are :math:`-y`. The dual is :math:`\min \langle c,
    V\rangle` s.t. :math:`(E-\gamma P) V \ge r`, V free.

    ``start`` (:func:`_start`: the flat pairs ``s*A + π(s)`` of a policy π and the seconds it
    took): both LPs start from its basis (module docstring, "Warm start"): in the primal the
    pairs (s, π(s)) are basic, in the dual V and the slacks of the other pairs.
    """
    from lp_models.highs import solve_highs_lp

    S, n = flow.shape
    primal_options, dual_options = HIGHS_ROUTES[route]
    primal_basis = dual_basis = None
    times = {}
    if start is not None:
        greedy, times["warm_start"] = start
        if not np.isin(greedy, pairs.index).all():
            raise SolverError(
                "occupancy LP: the warm start's policy takes an infeasible action; start without "
                "it (warm_start=False, --warm-start off)"
            )
        chosen = np.isin(pairs.index, greedy)
        primal_basis = (chosen, np.zeros(S, dtype=bool))
        dual_basis = (np.ones(S, dtype=bool), ~chosen)
    # The flow's right-hand side (1-γ)ν0 is tiny for γ near 1 and a spread-out ν0 (1e-6 at γ =
    # 0.99, S = 1e4), which HiGHS flags as badly scaled: solve for p / κ with κ = max (1-γ)ν0.
    # The row duals are unchanged (the optimal value is positively homogeneous in the rhs).
    kappa = float(np.max(rhs))
    primal = solve_highs_lp(
        -pairs.r,
        flow,
        rhs / kappa,
        rhs / kappa,
        np.zeros(n),
        np.full(n, np.inf),
        {**primal_options, **options},
        "occupancy LP (primal)",
        POLICY_ITERATION,
        basis=primal_basis,
    )
    dual = solve_highs_lp(
        weight,
        bellman,
        pairs.r,
        np.full(n, np.inf),
        np.full(S, -np.inf),
        np.full(S, np.inf),
        {**dual_options, **options},
        "occupancy LP (dual)",
        POLICY_ITERATION,
        basis=dual_basis,
    )
    return _LPPair(
        x=kappa * primal.x,
        multipliers=-primal.row_dual,
        V=dual.x,
        iterations=primal.iterations + dual.iterations,
        times_s={**times, "primal": primal.time_s, "dual": dual.time_s},
        vertex=primal.vertex and dual.vertex,
    )


def _polish_discounted(mdp: TabularMDP, policy: np.ndarray) -> tuple[np.ndarray, np.ndarray, int]:
    r"""Policy iteration from ``policy`` (module docstring, "Polish"): ``(V^π, π, evaluations)``.

    A state switches to its greedy action when its row puts mass on an action whose Q is below
    the best by more than :math:`\theta = 2\gamma\rho/(1-\gamma) + \theta_\mathrm{fp}`
    (ρ the evaluation residual), the rule of :func:`exactrl.dp.policy_iteration`: every switch
    then improves the exact values, and a switched row is deterministic, so no policy repeats.
    """
    from exactrl import dp

    S, gamma = mdp.num_states, mdp.gamma
    states = np.arange(S)
    r_scale = float(np.max(np.abs(mdp.finite_r), initial=0.0))
    policy = np.array(policy, dtype=np.float64)
    for step in range(1, POLISH_MAX_STEPS + 1):
        V = dp.policy_evaluation(mdp, policy)
        Q = mdp.backup(V)
        on = policy > 0.0
        rho = float(np.max(np.abs(np.sum(policy * np.where(on, Q, 0.0), axis=1) - V)))
        theta = 2.0 * gamma * rho / (1.0 - gamma) + _ROUNDOFF * (r_scale + float(np.max(np.abs(V))))
        best = np.argmax(Q, axis=1)
        switch = np.any(on & (Q < Q[states, best][:, None] - theta), axis=1)
        if not switch.any():
            return V, policy, step
        policy[switch] = 0.0
        policy[states[switch], best[switch]] = 1.0
    raise SolverError(
        f"the LP's polish did not converge within {POLISH_MAX_STEPS} policy-iteration steps; "
        "use exactrl.dp.policy_iteration"
    )


def _average(
    mdp: TabularMDP, pairs: _Pairs, weight: np.ndarray, solver: str, options: dict[str, Any]
) -> dict[str, Any]:
    """The γ = 1 multichain LP pair, its certificate and the polish: the fields of the Solution."""
    import cvxpy as cp

    from exactrl import dp

    S = mdp.num_states
    B = (pairs.E - pairs.P).tocsr()  # rows u(s) - Σ P u of the feasible pairs
    r_scale = float(np.max(np.abs(mdp.finite_r), initial=0.0))
    theta_g = GAIN_TIE_RTOL * (1.0 + r_scale)

    # --- Primal: x (stationary part) and y (transient part), Puterman (9.3.2). ---
    x_var, y_var = cp.Variable(pairs.index.size), cp.Variable(pairs.index.size)
    gain_flow = B.T @ x_var == 0.0  # multiplier: h
    bias_flow = pairs.E.T @ x_var + B.T @ y_var == weight  # multiplier: g
    primal = cp.Problem(
        cp.Maximize(pairs.r @ x_var), [gain_flow, bias_flow, x_var >= 0, y_var >= 0]
    )
    iterations = _solve_lp(
        primal,
        solver,
        options,
        "multichain average-reward LP (primal)",
        MULTICHAIN_POLICY_ITERATION,
    )
    x = np.asarray(x_var.value, dtype=np.float64)
    y = np.asarray(y_var.value, dtype=np.float64)
    h_multipliers = np.asarray(gain_flow.dual_value, dtype=np.float64).reshape(S)
    g_multipliers = np.asarray(bias_flow.dual_value, dtype=np.float64).reshape(S)
    primal_value = float(pairs.r @ x)
    p, y_sa = pairs.scatter(mdp, x), pairs.scatter(mdp, y)
    reference = int(np.argmax(p.sum(axis=1)))

    # --- Dual, stage 1: the gain vector g* (and a feasible h). ---
    g_var, h_var = cp.Variable(S), cp.Variable(S)
    dual = cp.Problem(
        cp.Minimize(weight @ g_var), [B @ g_var >= 0.0, pairs.E @ g_var + B @ h_var >= pairs.r]
    )
    iterations += _solve_lp(
        dual, solver, options, "multichain average-reward LP (dual)", MULTICHAIN_POLICY_ITERATION
    )
    g_conic = np.asarray(g_var.value, dtype=np.float64)
    h_first = np.asarray(h_var.value, dtype=np.float64)
    h_first = h_first - h_first[reference]
    # --- Dual, stage 2 (a constant gain only): the least bias with h(reference) = 0. ---
    if float(np.ptp(g_conic)) <= theta_g:
        h_conic, bias, more = _least_bias(
            mdp, pairs, h_first, float(g_conic.max()), reference, weight, solver, options
        )
        iterations += more
    else:
        h_conic, bias = h_first, "feasible (not unique: multichain, the optimal gain varies)"
    Q_conic = mdp.r - g_conic[:, None] + _expect(mdp, h_conic)  # -inf on infeasible pairs
    certificate = {
        "duality_gap": abs(primal_value - float(weight @ g_conic)),
        "flow_residual": float(
            max(np.max(np.abs(B.T @ x)), np.max(np.abs(pairs.E.T @ x + B.T @ y - weight)))
        ),
        "primal_infeasibility": max(0.0, -float(np.min(x)), -float(np.min(y))),
        "dual_infeasibility": max(
            0.0,
            float(np.max(-(B @ g_conic))),
            float(np.max(Q_conic - h_conic[:, None])),
        ),
        "multiplier_gap": float(np.max(np.abs(g_conic - g_multipliers))),
        **_average_certificate(mdp, g_conic, h_conic, theta_g),
    }
    conic_policy = _multichain_policy(mdp, p, y_sa)

    # --- Polish: multichain policy iteration from the LP's policy. ---
    polished = dp.multichain_policy_iteration(mdp, policy0=conic_policy)
    g = np.asarray(polished.extras["gain_vector"])
    V = np.asarray(polished.V) - float(polished.V[reference])
    Q = mdp.r - g[:, None] + _expect(mdp, V)
    check = _average_certificate(mdp, g, V, theta_g)
    certificate.update(
        polished_bellman_residual=check["bellman_residual"],
        polished_error_bound=check["error_bound"],
        polished_gain_residual=check["gain_residual"],
    )
    objective = float(mdp.nu0 @ g)
    extras = {
        "p": dp.occupancy_measure(mdp, np.asarray(polished.policy)),
        "x": p,
        "V_multipliers": h_multipliers - h_multipliers[reference],
        "dual_objective": float(mdp.nu0 @ g_conic),
        "policy_greedy": dp.average_reward_greedy(mdp, g, V, theta_g),
        "conic_V": h_conic,
        "conic_Q": Q_conic,
        "conic_policy": conic_policy,
        "conic_objective": float(mdp.nu0 @ g_conic),
        "polished_objective": objective,
        "polish_steps": polished.iterations,
        "gain": objective,
        "gain_vector": g,
        "conic_gain_vector": g_conic,
        "gain_multipliers": g_multipliers,
        "y": y_sa,
        "reference_state": reference,
        "recurrent_class": np.asarray(polished.extras["recurrent_class"]),
        "bias": bias,
    }
    return {
        "V": V,
        "Q": Q,
        "policy": np.asarray(polished.policy),
        "objective": objective,
        "certificate": certificate,
        "iterations": iterations,
        "extras": extras,
    }


def _expect(mdp: TabularMDP, u: np.ndarray) -> np.ndarray:
    """(P u)(s, a) = Σ_s' P(s'|s, a) u(s'), shape (S, A)."""
    return (mdp.P @ u).reshape(mdp.num_states, mdp.num_actions)


def _average_certificate(
    mdp: TabularMDP, g: np.ndarray, h: np.ndarray, theta_g: float
) -> dict[str, float]:
    r"""``gain_residual``, ``bellman_residual`` (the bias equation's) and the gain bound
    :math:`\max_s \max(\max\delta - g(s), g(s) - \min\delta)`, :math:`\delta = \max_a(r + P h) -
    h`: every h gives :math:`\min\delta \le g^*(s) \le \max\delta` (a constant :math:`\max\delta`
    is dual feasible; a policy greedy for h gains at least :math:`\min\delta`)."""
    from exactrl import dp

    residuals = dp.average_reward_residuals(mdp, g, h, theta_g)
    delta = (mdp.r + _expect(mdp, h)).max(axis=1) - h
    return {
        "bellman_residual": residuals["bias_residual"],
        "error_bound": float(max(np.max(delta) - np.min(g), np.max(g) - np.min(delta))),
        "gain_residual": residuals["gain_residual"],
    }


def _least_bias(
    mdp: TabularMDP,
    pairs: _Pairs,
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
    column = np.full(S, -1)
    column[others] = np.arange(others.size)
    state = pairs.index // A
    keep = state != reference  # feasible pairs (s, a), s != reference
    rows = int(keep.sum())
    # h(s) - Σ_{t != ref} P h(t) >= r(s, a) - g (h(ref) = 0 drops out of P h).
    E_rows = sp.csr_matrix(
        (np.ones(rows), (np.arange(rows), column[state[keep]])), shape=(rows, others.size)
    )
    lhs = (E_rows - pairs.P[keep][:, others]).tocsr()
    rhs = pairs.r[keep] - gain
    x = cp.Variable(others.size)
    problem = cp.Problem(cp.Minimize(weight[others] @ x), [lhs @ x >= rhs])
    try:
        iterations = _solve_lp(
            problem, solver, options, "average-reward LP (dual, bias)", MULTICHAIN_POLICY_ITERATION
        )
    except SolverError:
        if problem.status not in (cp.UNBOUNDED, cp.UNBOUNDED_INACCURATE):
            raise
        return h, "feasible (not unique: multichain or non-communicating optimal classes)", 0
    result = np.zeros(S)
    result[others] = x.value
    return result, "minimal", iterations
