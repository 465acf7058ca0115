r"""Conservative Q-learning made exact: the CQL(H), CQL-Bohn and CQL-IM fixed points.

The per-state problem
---------------------
CQL(H) (``cql-value-optimization.txt`` Eq. 1; Kumar et al. 2020, Eq. 4) fits Q to a Bellman target
``y`` while pushing down a soft maximum of Q and pushing up its mean under the behaviour policy.
With the dataset distribution :math:`d(s)\,\pi_b(a|s)` and no sampling error the objective is a
sum over states of :math:`d(s)` times

.. math::

    f_s(q) = \alpha\,\big[\operatorname{lse}(q) - \pi_b\!\cdot q\big]
             + \tfrac12 \sum_a \pi_b(a)\,(q_a - y_a)^2,
    \qquad \operatorname{lse}(q) = \log\sum_{a \in \mathcal A} e^{q_a},
    \qquad y = r + \gamma P V^k,

so :math:`d(s) > 0` factors out and every state is solved on its own (``DESIGN.md``, "CQL").
The log-sum-exp runs over **all** actions (Eq. 1: :math:`\log\sum_a \exp Q(s,a)`).

**Actions outside the support go to** :math:`-\infty`. Let :math:`B = \{a : \pi_b(a) > 0\}` and
:math:`N` its complement. For :math:`a \in N` the quadratic has weight 0, so
:math:`\partial f/\partial q_a = \alpha\,\sigma_a(q) > 0` with
:math:`\sigma = \operatorname{softmax}(q)`: f strictly decreases in :math:`q_a` everywhere and has
no minimizer in :math:`\mathbb R^{\mathcal A}`.
Since :math:`\operatorname{lse}(q) > \operatorname{lse}(q_B)` for every finite q and
:math:`\operatorname{lse}(q) \to \operatorname{lse}(q_B)` as :math:`q_N \to -\infty`,

.. math::

    \inf_{q \in \mathbb R^{\mathcal A}} f(q) = \min_{q_B} f_B(q_B),\qquad
    f_B(q_B) = \alpha\,\big[\operatorname{lse}(q_B) - \pi_b\!\cdot q_B\big]
               + \tfrac12\sum_{a \in B} \pi_b(a)(q_a - y_a)^2,

attained in the extended reals at :math:`(q_B^*, -\infty)`: the lse of the reduced problem runs
over the supported actions only. Off-support entries are returned as ``-inf`` (never a huge finite
number) and the fixed point's maximum is over finite entries. :math:`f_B` is strictly convex
(Hessian below) and coercive (:math:`\operatorname{lse}(q_B) \ge \pi_b\!\cdot q_B` because lse
dominates the max, which dominates any mean), so :math:`q_B^*` exists and is unique.
An infeasible action (:mod:`exactrl.mdp`) carries no mass of :math:`\pi_b` (it is checked), so
it lies in N and its Q is ``-inf`` by the same rule: the fixed points do not change form.

**Stationarity, Hessian, conditioning** (Eq. 2, Eq. 128 of App. F.2). On the support,

.. math::

    \nabla f_B = \alpha(\sigma - \pi_b) + \pi_b \odot (q - y) = 0
    \iff q_a = y_a - \alpha\Big(\frac{\sigma_a}{\pi_b(a)} - 1\Big),
    \qquad
    \nabla^2 f_B = \alpha\,(\operatorname{diag}\sigma - \sigma\sigma^\top)
                   + \operatorname{diag}\pi_b .

Summing the stationarity equation over B (:math:`\sum_B \sigma = \sum_B \pi_b = 1`) gives
:math:`\pi_b\!\cdot q^* = \pi_b\!\cdot y`: the penalty moves values between actions but keeps their
behaviour mean. A state with a single supported action therefore has :math:`q^* = y` there. The
diagnostic of the paper is the condition number :math:`\kappa = \lambda_{\max}/\lambda_{\min}` of
this Hessian on the support block (the full :math:`|\mathcal A| \times |\mathcal A|` matrix has zero
rows off the support), reported along the iterations.

**The solver: damped Newton, with a scalar equation as its safeguard; vectorized over states.**
With :math:`M = \nabla^2 f_B = \Lambda - \alpha\sigma\sigma^\top`,
:math:`\Lambda = \operatorname{diag}(\alpha\sigma + \pi_b)`, Sherman–Morrison gives the Newton step
in O(|A|) per state,

.. math::

    M^{-1} g = \Lambda^{-1} g + \alpha\,\frac{\Lambda^{-1}\sigma\;\sigma^\top\Lambda^{-1}g}{\delta},
    \qquad
    \delta = 1 - \alpha\,\sigma^\top\Lambda^{-1}\sigma = \sum_{a\in B}
    \frac{\sigma_a\,\pi_b(a)}{\alpha\sigma_a + \pi_b(a)} > 0

(the last form has no cancellation), taken with an Armijo backtracking line search on
:math:`f_B`. From the previous iterate of the fixed-point loop it converges in one or two steps.
From a poor start it is globally convergent but can be very slow where α times the spread of y is
large: the softmax saturates, the Hessian no longer sees the kink of the soft maximum and the
iterates zig-zag (measured: over 100 steps of length 1/64 for α = 100 and targets of size 10³).
Rows that have not converged after three steps are therefore solved through an exact reduction
to one scalar. Write :math:`w_a = \alpha\sigma_a/\pi_b(a)`, so stationarity reads
:math:`q_a = y_a + \alpha - w_a`; with :math:`L = \operatorname{lse}(q_B)` and
:math:`\sigma_a = e^{q_a - L}` this gives :math:`w_a e^{w_a} = (\alpha/\pi_b(a))\,
e^{y_a + \alpha - L}`, i.e.

.. math::

    q_a(L) = y_a + \alpha - \omega\big(\log(\alpha/\pi_b(a)) + y_a + \alpha - L\big),
    \qquad F(L) = \operatorname{lse}(q_B(L)) - L = 0,

with ω the Wright omega function (:math:`\omega + \log\omega = u`, ``scipy.special.wrightomega``).
F is strictly decreasing, :math:`F'(L) = \sum_a \operatorname{softmax}(q)_a\, w_a/(1+w_a) - 1 \in
(-1, 0)`, and the root is bracketed by :math:`[\pi_b\!\cdot y,\ \alpha + \operatorname{lse}(y_B)]`
(:math:`L^* > \max q^* \ge \pi_b\!\cdot q^* = \pi_b\!\cdot y` and :math:`q^* < y + \alpha`). A
safeguarded Newton iteration on L (bisection when a step leaves the bracket) finds it from any
start, and damped Newton on :math:`f_B` polishes the result; a state with one supported action
has :math:`q^* = y` exactly. Newton stops when every supported action has
:math:`|g_a|/\pi_b(a) \le 10^{-14} \max(1, \|y\|_\infty, \|q\|_\infty)` (:data:`NEWTON_RTOL`) or
stops improving at float64 roundoff. That quantity bounds the error: an approximate
:math:`\tilde q` with gradient g is the *exact* minimizer for the target :math:`y + g/\pi_b`, and
the solution map is sup-norm nonexpansive (next paragraph), so
:math:`\|\tilde q - q^*\|_\infty \le \max_a |g_a|/\pi_b(a)` (``newton_error_bound``).

The fixed point and why it is unique
------------------------------------
The solution map :math:`G: y \mapsto q^*_B` satisfies :math:`G(y + c\mathbf 1) = G(y) + c\mathbf 1`
(the penalty is shift invariant because :math:`\pi_b\!\cdot\mathbf 1 = 1`), and by the implicit
function theorem its Jacobian is :math:`J = M^{-1}\operatorname{diag}\pi_b`. By Sherman–Morrison
:math:`M^{-1} = \Lambda^{-1} + \alpha\Lambda^{-1}\sigma\sigma^\top\Lambda^{-1}/\delta` is entrywise
nonnegative, and :math:`M\mathbf 1 = \pi_b` gives :math:`J\mathbf 1 = \mathbf 1`. A nonnegative
matrix with unit row sums has :math:`\|J\|_\infty = 1`, so G is monotone and nonexpansive in the
sup norm. The CQL map

.. math::

    \mathcal T(Q)(s, \cdot) = G_s\big(r(s,\cdot) + \gamma\, P(\cdot\mid s,\cdot)\, V_Q\big),
    \qquad V_Q(s) = \max_{a\in B_s} Q(s,a) \ \text{ or }\ \sum_a \pi(a|s) Q(s,a),

composes G with a max (or a π-mean) over finite entries, both nonexpansive, and the γ-scaled
backup, so :math:`\|\mathcal T Q - \mathcal T Q'\|_\infty \le \gamma \|Q - Q'\|_\infty` on the
supported entries: a γ-contraction with a unique fixed point (the argument of IQL's expectile).

**Certificate.** The iteration :math:`Q^{k+1} = \mathcal T Q^k` (Newton warm-started from
:math:`Q^k`) stops when :math:`\gamma\|Q^{k+1}-Q^k\|_\infty/(1-\gamma) \le` ``tol``. The returned
Q is then mapped once more; with :math:`\rho = \|\tilde{\mathcal T}Q - Q\|_\infty` (``residual``)
and the Newton error :math:`\epsilon` of that step,
:math:`\|Q - Q^*\|_\infty \le (\rho + \epsilon)/(1-\gamma)` (``error_bound``); the loop goes on
until this bound, not the step, meets ``tol``. Float64 cannot certify much below
:math:`10^{-13}\max(1, \|Q\|_\infty)/(1-\gamma)` (:data:`ROUNDOFF_RTOL`); a smaller ``tol`` is
raised to that floor and ``certificate["tol"]`` says what was met. ``stationarity`` is
:math:`\max |\nabla f_B|` of the per-state problems that produced the returned Q.

CQL-Bohn
--------
Böhning's bound (§4.3, Eq. 5–7): for :math:`\hat H = \frac12[I_n - \mathbf 1\mathbf 1^\top/(n+1)]`
one has :math:`\operatorname{diag}\sigma - \sigma\sigma^\top \preceq \hat H` for every softmax
vector σ of n coordinates (Böhning 1992; it holds with :math:`\sum\sigma = 1`, the limit of his
bound with a reference class of vanishing probability), so the second-order Taylor expansion with
:math:`\hat H` in place of the Hessian is an upper bound, tight to first order at ψ:

.. math::

    \operatorname{lse}(q) \le \operatorname{Bohn}_\psi(q) = \operatorname{lse}(\psi)
      + g(\psi)^\top(q - \psi) + \tfrac12 (q-\psi)^\top \hat H (q - \psi),
    \qquad g(\psi) = \operatorname{softmax}(\psi).

(Expanded, :math:`\frac12 q^\top\hat H q - b^\top q + c` with :math:`b = \hat H\psi - g(\psi)`;
the paper's Eq. 7 and §I.5 print :math:`b = -(\hat H\psi - g(\psi))`, a sign slip, since that
would not be the Taylor form of Eq. 5; its Eq. 10 has the same slip.) Replacing lse in
:math:`f_s` by :math:`\operatorname{Bohn}_\psi` gives a strongly convex quadratic with the
closed-form minimizer

.. math::

    (\alpha\hat H + \operatorname{diag}\pi_b)\, q
      = \operatorname{diag}\pi_b\, y + \alpha\big(\hat H\psi - g(\psi) + \pi_b\big)

(the paper's Eq. 10 up to that sign). Which actions it covers (``actions``):

- ``"support"`` (default): Böhning's bound replaces the lse of the reduced problem :math:`f_B`
  (n = |B|, off-support actions at −∞ as for CQL(H)); the maximum is over the support.
- ``"all"``: the bound replaces the lse over all :math:`|\mathcal A|` actions, literally Eq. 9.
  Then off-support values are *finite* (they are tied to the supported ones through the
  off-diagonal of :math:`\hat H`), they enter the maximum, and the bootstrap can pick
  out-of-distribution actions (the overestimation the paper reports for CQL-Bohn, Table 3).

Two anchors:

- ``anchor="fixed"`` (the paper, §I.5: ψ a fixed parameter vector, "alternatively a vector of
  1s", the default here). The map is affine in y with Jacobian
  :math:`(\alpha\hat H + D)^{-1}D \ge 0` (Sherman–Morrison again) and row sums
  :math:`\le 1` (because :math:`(\alpha\hat H + D)\mathbf 1 = \pi_b + \frac{\alpha}{2(n+1)}\mathbf 1
  \ge D\mathbf 1`), so the fixed-point map is again a γ-contraction, with its own fixed point.
  It shares CQL(H)'s fixed point :math:`Q^*` only if :math:`\psi = Q^*` on the support: then
  :math:`\nabla\operatorname{Bohn}_\psi(\psi) = g(\psi) = \nabla\operatorname{lse}(\psi)`, so
  :math:`Q^*` satisfies the Bohn stationarity equation and by uniqueness it is the fixed point.
  For a generic ψ (ones) it does not.
- ``anchor="previous"``: :math:`\psi = Q^k` (per state, on the support). At a fixed point
  :math:`q = \psi`, where the bound is tight to first order, so the Bohn stationarity equation
  *is* the CQL(H) equation: **the fixed points coincide with CQL(H)'s** (on the support; the
  iteration is CQL(H) with its inner Newton solve replaced by one majorize–minimize step, and
  converges at that step's rate: measured 955 iterations against CQL(H)'s 454 at α = 1 and 3714
  against 447 at α = 10 on a random 30-state MDP, γ = 0.95). This map is not shown to be a
  sup-norm contraction, so its certificate uses CQL(H)'s map instead:
  ``error_bound`` :math:`= (\|\mathcal T_{\mathrm{CQL(H)}}Q - Q\|_\infty + \epsilon)/(1-\gamma)`,
  a bound on the distance to the common fixed point. With ``actions="all"`` it has *no* finite
  fixed point where some action is off the support (the off-support rows of the stationarity
  equation at :math:`q = \psi` read :math:`g_N(\psi) = 0`), so that combination is refused.

The Hessian of the Bohn objective is the constant :math:`\alpha\hat H + \operatorname{diag}\pi_b`;
``extras["kappa"]`` is its condition number and ``extras["kappa_cqlh"]`` that of the CQL(H)
Hessian at the same iterates (the comparison of the paper's Eq. 3 and Eq. 8).

CQL-IM
------
The behaviour-cloning regularizer (§4.4, Eq. 11–12, App. C.2): the mutual information between
agent and behaviour policy is bounded below by :math:`\mathbb E[\log q(\pi\mid\hat\pi_\beta)] +
\mathcal H(\pi)` (Eq. 11) with a tractable posterior q; Eq. 73 adds :math:`\log q_t` to the reward
of each step t, and Eq. 74–77 regroup the sum into :math:`\hat Q^k + \mathbb E[\log\prod_t
q_t^{\gamma^{t-1}}]` (Eq. 12), the discounted sum of the per-step log terms. In the exact tabular
setting the posterior is the behaviour-cloning model fitted by maximum likelihood on
:math:`d\,\pi_b`, whose optimum is :math:`\pi_b` itself, and Algorithms 1–2 weight it by the
temperature ``temp``. A per-step reward term summed with :math:`\gamma^{t-1}` along the trajectory
is what the Bellman recursion produces from the augmented reward, so CQL-IM is CQL(H) with

.. math::

    y = r + \mathrm{temp}\cdot\log\pi_b + \gamma P V^k
    \qquad(\log\pi_b = -\infty \text{ off the support, where } y \text{ has weight } 0),

following ``DESIGN.md`` (which wins where the paper is ambiguous: Algorithm 2 adds
``temp * log(q(batch)).mean()``, a batch mean; read as one constant for all pairs it would only
shift Q by :math:`c/(1-\gamma)` and leave the greedy policy unchanged, since G is shift
equivariant). It is a γ-contraction by the same argument; with a deterministic behaviour policy
(:math:`\log\pi_b = 0` on the support) it equals CQL(H).

Lower bounds
------------
The CQL paper's lower-bound theorems (Kumar et al. 2020, Thm 3.1–3.2) are about the *linear*
penalties, not the lse. ``cql-value-optimization.txt`` restates only the mechanism of Thm 3.1
(App. F.1, Eq. 123–125) and argues in App. F.2 that CQL(H) need not underestimate; Thm 3.2 is
not in that text and is taken from Kumar et al. Implemented here are the exact tabular forms
(:math:`\hat{\mathcal B} = \mathcal B`: the statements without the sampling-error term, which
then hold for every α ≥ 0), each derived below from its fixed point:

- :func:`cql_q_lower_bound`, Thm 3.1 (Eq. 1 of Kumar et al.; App. F.1 Eq. 123–125): with the
  penalty :math:`\alpha\,\mathbb E_{a\sim\mu}Q` and :math:`\operatorname{supp}\mu \subseteq
  \operatorname{supp}\pi_b`, the evaluation fixed point is :math:`\hat Q = \mathcal B^\pi\hat Q -
  \alpha\mu/\pi_b`, i.e. :math:`Q^\pi - \hat Q = \alpha(I - \gamma P^\pi)^{-1}[\mu/\pi_b] \ge 0`
  pointwise on the support.
- :func:`cql_v_lower_bound`, Thm 3.2 (Eq. 2 of Kumar et al., penalty
  :math:`\alpha(\mathbb E_{\mu}Q - \mathbb E_{\pi_b}Q)` with μ = π): :math:`\hat Q = \mathcal
  B^\pi\hat Q - \alpha(\pi/\pi_b - 1)`, so :math:`V^\pi - \hat V^\pi = \alpha(I-\gamma P_\pi)^{-1}
  c \ge 0` with :math:`c(s) = \sum_a \pi^2/\pi_b - 1 \ge 0` (Cauchy–Schwarz). Q itself may lie
  above :math:`Q^\pi`.
- :func:`cqlh_value_gap`: CQL(H) (this module's :func:`cql` with ``target=π``). No theorem: the
  same computation gives :math:`V^\pi - \hat V = \alpha(I-\gamma P_\pi)^{-1}c` with
  :math:`c(s) = \sum_a \pi(a|s)\sigma_a(s)/\pi_b(a|s) - 1`, σ the softmax of the fixed point,
  which can be negative (App. F.2: "CQL(H) does not always underestimate"). It is zero for
  π = π_b (then :math:`\hat V = V^{\pi_b}` exactly) and negative, e.g., for the greedy action of
  a state where the behaviour puts most of its mass on it.

Each returns a :class:`LowerBound` with both sides, the gap and ``holds``. ``true_mdp`` (the
true MDP when ``mdp`` is an empirical one) brings the sampling error back; then the bounds can
fail for small α.

A note on terminal states. The fixed point is that of the map on the MDP as given: at an absorbing
zero-reward state with a *non-uniform* behaviour row of full support, all targets are equal
and the penalty lifts the best action, so :math:`V = -\alpha\min_a(\sigma_a/\pi_b(a) - 1)/(1-\gamma)
> 0` there (CQL(H) overestimates, App. F.2). A deterministic or uniform behaviour row there gives 0.

References
----------
.. [1] A. Kumar, A. Zhou, G. Tucker, S. Levine, "Conservative Q-Learning for Offline Reinforcement
   Learning", NeurIPS 2020: Eq. 1–2, Thm 3.1–3.2, the CQL(H) objective Eq. 4.
.. [2] ``cql-value-optimization.txt``: CQL(H) Eq. 1, its Hessian Eq. 2; Böhning's bound Eq. 5–7,
   CQL-Bohn Eq. 9–10, §I.5 (Algorithm 3, ψ fixed); CQL-IM Eq. 11–12, App. C.2, Algorithms 1–2;
   App. F.1–F.2; Lineworld §5.1 and App. I.1.
.. [3] D. Böhning, "Multinomial logistic regression algorithm", Ann. Inst. Statist. Math. 44
   (1992) 197–200.
"""

from __future__ import annotations

import dataclasses
import math
import numbers
import time
from collections.abc import Callable
from typing import Any

import numpy as np
from scipy.special import wrightomega

from exactrl.dp import (
    _check_count,
    _check_policy,
    _check_tol,
    check_stochastic_rows,
    policy_evaluation,
)
from exactrl.errors import InvalidInputError, SolverError
from exactrl.mdp import TabularMDP, require_discounted
from exactrl.solution import Solution

__all__ = [
    "NEWTON_MAX_ITER",
    "NEWTON_RTOL",
    "ROUNDOFF_RTOL",
    "LowerBound",
    "bohn_states",
    "bohning_bound",
    "bohning_matrix",
    "cql",
    "cql_bohn",
    "cql_hessian_condition",
    "cql_im",
    "cql_q_lower_bound",
    "cql_state_gradient",
    "cql_state_hessian",
    "cql_state_objective",
    "cql_states",
    "cql_v_lower_bound",
    "cqlh_value_gap",
]

#: Newton stops when |g_a| / pi_b(a) <= NEWTON_RTOL max(1, |y|, |q|) on every supported action
#: (about 45 ulp of that scale), or when it stops improving below _STAGNATION_RTOL (module
#: docstring, "The solver").
NEWTON_RTOL = 1e-14

#: Most damped Newton steps of the polish after the scalar stage (0-2 are typical).
NEWTON_MAX_ITER = 100

#: Damped Newton steps tried from the warm start before the scalar stage takes the rows left.
_WARM_STEPS = 3

#: A state whose Newton error stops decreasing is accepted at this looser relative level (roundoff
#: floor of badly scaled rows, e.g. pi_b(a) ~ 1e-8); beyond it the solve raises SolverError.
_STAGNATION_RTOL = 1e-10

#: Most safeguarded Newton steps on the scalar L per solve (typically 2-15).
_SCALAR_MAX_ITER = 200

_EPS = float(np.finfo(np.float64).eps)

#: Armijo constant of the backtracking line search.
_ARMIJO = 1e-4

#: Below this Newton decrement (relative to 1 + |f|) the Armijo test only sees roundoff of f; the
#: full step is taken (it lies deep inside the region of quadratic convergence).
_FULL_STEP_DECREMENT = 1e-12

#: The fixed points' certificate is not asked to go below ROUNDOFF_RTOL max(1, |Q|) / (1 - gamma),
#: what float64 can certify (the per-state solves stop at NEWTON_RTOL of that scale); a smaller
#: tol is raised to it and the tolerance met is reported as certificate["tol"].
ROUNDOFF_RTOL = 1e-13

#: Certificate checks in a row that may fail without the bound shrinking (iterates that no longer
#: move, a bound above the target) before a fixed-point loop gives up with SolverError.
_MAX_FAILED_CHECKS = 100

#: Halvings of the step before a line search gives up on a state (stagnation, see above).
_MAX_HALVINGS = 60

Target = str | np.ndarray


# --------------------------------------------------------------------------------------------
# validation
# --------------------------------------------------------------------------------------------


def _check_nonnegative(name: str, value: Any, *, positive: bool = False) -> float:
    if isinstance(value, bool) or not isinstance(value, numbers.Real):
        raise InvalidInputError(f"{name} must be a real number; got {name} = {value!r}")
    value = float(value)
    if not math.isfinite(value) or value < 0.0 or (positive and value == 0.0):
        need = "positive" if positive else "nonnegative"
        raise InvalidInputError(
            f"{name} must be {need} and finite (e.g. {name}=1.0); got {name} = {value!r}"
        )
    return value


def _as_rows(name: str, value: Any) -> tuple[np.ndarray, bool]:
    """A float64 2-D copy of a (S, A) or (A,) array; the flag says it was 1-D."""
    array = np.array(value, dtype=np.float64)
    if array.ndim == 1:
        return array[None, :], True
    if array.ndim != 2 or array.shape[1] == 0:
        raise InvalidInputError(
            f"{name} must have shape (S, A) or (A,) with A >= 1; got shape {array.shape}"
        )
    return array, False


def _check_rows_stochastic(pi_b: np.ndarray) -> np.ndarray:
    """The support mask of a (S, A) row-stochastic pi_b (InvalidInputError otherwise)."""
    check_stochastic_rows(pi_b, "pi_b")
    return pi_b > 0.0


def _state_inputs(
    y: Any, pi_b: Any, alpha: Any
) -> tuple[np.ndarray, np.ndarray, np.ndarray, float, bool]:
    """Checked (y, pi_b, support, alpha, was_1d) of the per-state functions."""
    y, one = _as_rows("y", y)
    pi_b, one_b = _as_rows("pi_b", pi_b)
    if y.shape != pi_b.shape:
        raise InvalidInputError(
            f"y and pi_b must have the same shape; got y {y.shape} and pi_b {pi_b.shape}"
        )
    mask = _check_rows_stochastic(pi_b)
    bad = np.argwhere(mask & ~np.isfinite(y))
    if bad.size:
        s, a = bad[0]
        raise InvalidInputError(
            f"y must be finite on the support of pi_b: y[{s}, {a}] = {y[s, a]!r}"
        )
    return y, pi_b, mask, _check_nonnegative("alpha", alpha), one and one_b


def _out(array: np.ndarray, one: bool) -> np.ndarray:
    return array[0] if one else array


# --------------------------------------------------------------------------------------------
# the per-state problem
# --------------------------------------------------------------------------------------------


def _rsum(x: np.ndarray) -> np.ndarray:
    """``x.sum(axis=1)`` of an (S, A) array by A column additions (the same values up to the
    order of summation; numpy's reduction along a short contiguous axis is several times slower,
    see :func:`exactrl.dp._row_max`)."""
    total = x[:, 0].copy()
    for a in range(1, x.shape[1]):
        total += x[:, a]
    return total


def _rmax(x: np.ndarray) -> np.ndarray:
    """``x.max(axis=1)`` of an (S, A) array by A column maxima."""
    best = x[:, 0].copy()
    for a in range(1, x.shape[1]):
        np.maximum(best, x[:, a], out=best)
    return best


def _masked_lse(q: np.ndarray, mask: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """lse over the masked entries of each row and the softmax (0 off the mask)."""
    z = np.where(mask, q, -np.inf)
    top = _rmax(z)
    e = np.exp(z - top[:, None])
    total = _rsum(e)
    return top + np.log(total), e / total[:, None]


def _objective(q, y, pi, mask, alpha) -> np.ndarray:
    lse, _ = _masked_lse(q, mask)
    lin = _rsum(np.where(mask, pi * q, 0.0))
    quad = 0.5 * _rsum(np.where(mask, pi * (q - y) ** 2, 0.0))
    return alpha * (lse - lin) + quad


def _gradient(q, y, pi, mask, alpha, sigma=None) -> np.ndarray:
    if sigma is None:
        _, sigma = _masked_lse(q, mask)
    return np.where(mask, alpha * (sigma - pi) + pi * (q - y), 0.0)


def _error_bound(g: np.ndarray, pi: np.ndarray, mask: np.ndarray) -> np.ndarray:
    """max_a |g_a| / pi_b(a) per state: the sup-norm distance of q to the exact minimizer."""
    return _rmax(np.where(mask, np.abs(g) / np.where(mask, pi, 1.0), 0.0))


def _scalar_stage(y, pi, mask, alpha, q0) -> tuple[np.ndarray, int]:
    """The per-state solution through the scalar equation for L = lse(q*_B) (module docstring).

    Safeguarded Newton on the decreasing F(L) = lse(q(L)) − L inside the bracket
    [π_b·y, α + lse(y_B)], vectorized over rows; returns q(L) (0 off the mask) and the steps.
    """
    log_ratio = np.log(alpha / np.where(mask, pi, 1.0))
    base = np.where(mask, y + alpha, 0.0)
    lo = _rsum(np.where(mask, pi * y, 0.0))
    hi = alpha + _masked_lse(y, mask)[0]
    L = np.clip(_masked_lse(q0, mask)[0], lo, hi)
    single = _rsum(mask.astype(np.float64)) == 1.0
    q = np.where(single[:, None] & mask, y, 0.0)  # one supported action: q* = y exactly
    rows = np.flatnonzero(~single)
    F_prev = np.full(y.shape[0], np.inf)
    steps = 0
    for _ in range(_SCALAR_MAX_ITER):
        m, b, Lr = mask[rows], base[rows], L[rows]
        w = np.where(m, wrightomega(np.where(m, log_ratio[rows] + b - Lr[:, None], 0.0)), 0.0)
        qr = np.where(m, b - w, 0.0)
        q[rows] = qr
        lse, soft = _masked_lse(qr, m)
        F = lse - Lr
        # q = (y + α) − w carries roundoff eps·max(|y + α|, w), and so does F: stop within a few
        # of those, or when |F| stops decreasing near that level (roundoff amplified by 1/slope)
        size = np.maximum(np.abs(Lr), _rmax(np.where(m, np.maximum(np.abs(b), w), 1.0)))
        width = 8.0 * _EPS * size
        stalled = (np.abs(F) >= F_prev[rows]) & (np.abs(F) <= 1e3 * width)
        F_prev[rows] = np.abs(F)
        keep = (np.abs(F) > width) & (hi[rows] - lo[rows] > width) & ~stalled
        if not keep.any():
            break
        steps += 1
        rows, F, Lr = rows[keep], F[keep], Lr[keep]
        # -F'(L) = 1 - sum softmax(q) w/(1+w) = sum softmax(q)/(1+w), in (0, 1], no cancellation
        slope = _rsum(soft[keep] / (1.0 + w[keep]))
        lo[rows] = np.where(F > 0.0, Lr, lo[rows])
        hi[rows] = np.where(F < 0.0, Lr, hi[rows])
        step = Lr + F / slope
        inside = (step >= lo[rows]) & (step <= hi[rows])  # the bracket is closed
        L_new = np.where(inside, step, 0.5 * (lo[rows] + hi[rows]))
        L[rows] = L_new
        moved = np.abs(L_new - Lr) > width[keep]
        rows = rows[moved]  # a step that no longer moves L is at roundoff: q(L) stands
        if rows.size == 0:
            break
    return q, steps


def _damped_newton(y, pi, mask, alpha, q, max_steps) -> tuple[np.ndarray, np.ndarray, int]:
    """Damped Newton with an Armijo line search on every row at once (each step only on the rows
    not yet converged); returns q, the rows that did not converge in ``max_steps``, the steps."""
    q = q.copy()
    scale_y = np.maximum(1.0, _rmax(np.where(mask, np.abs(y), 0.0)))
    rows = np.arange(y.shape[0])  # the rows still to do
    previous = np.full(y.shape[0], np.inf)
    steps = 0
    while True:
        qr, yr, pr, mr = q[rows], y[rows], pi[rows], mask[rows]
        _, sigma = _masked_lse(qr, mr)
        g = _gradient(qr, yr, pr, mr, alpha, sigma)
        err = _error_bound(g, pr, mr)
        scale = np.maximum(scale_y[rows], _rmax(np.where(mr, np.abs(qr), 0.0)))
        stalled = (err >= previous[rows]) & (err <= _STAGNATION_RTOL * (1.0 + alpha) * scale)
        keep = (err > NEWTON_RTOL * scale) & ~stalled
        previous[rows] = err
        rows = rows[keep]
        if rows.size == 0 or steps == max_steps:
            failed = np.zeros(y.shape[0], dtype=bool)
            failed[rows] = True
            return q, failed, steps
        steps += 1
        qr, yr, pr, mr = qr[keep], yr[keep], pr[keep], mr[keep]
        sigma, g = sigma[keep], g[keep]
        # Newton direction by Sherman–Morrison (module docstring, "The solver").
        lam = np.where(mr, alpha * sigma + pr, 1.0)
        delta = _rsum(np.where(mr, sigma * pr / lam, 0.0))
        u, v = g / lam, np.where(mr, sigma / lam, 0.0)
        d = np.where(mr, -(u + alpha * v * (_rsum(sigma * u) / delta)[:, None]), 0.0)
        f0 = _objective(qr, yr, pr, mr, alpha)
        slope = _rsum(g * d)  # = -(Newton decrement)^2 <= 0
        t = np.ones_like(f0)
        accepted = -slope <= _FULL_STEP_DECREMENT * (1.0 + np.abs(f0))
        for _ in range(_MAX_HALVINGS):
            if accepted.all():
                break
            trial = _objective(qr + t[:, None] * d, yr, pr, mr, alpha)
            accepted |= trial <= f0 + _ARMIJO * t * slope
            t = np.where(accepted, t, 0.5 * t)
        t = np.where(accepted, t, 0.0)  # a failed search leaves the row; it stalls next round
        q[rows] = qr + t[:, None] * d


def _newton(y, pi, mask, alpha, q0) -> tuple[np.ndarray, dict[str, float]]:
    """The per-state solver (module docstring, "The solver"); q finite, 0 off the mask.

    Damped Newton from ``q0`` first (a few steps: from the previous iterate of the fixed-point
    loop it converges in one or two); the rows it leaves go through the scalar stage and a
    final damped Newton polish. Returns q and the stationarity, error bound and step counts.
    """
    y = np.where(mask, y, 0.0)
    q = np.where(mask, q0, 0.0)
    steps = scalar_steps = 0
    if alpha == 0.0:
        q = y.copy()  # the problem is ½ Σ π_b (q − y)²
    else:
        q, failed, steps = _damped_newton(y, pi, mask, alpha, q, _WARM_STEPS)
        if failed.any():
            rows = np.flatnonzero(failed)
            y_f, pi_f, mask_f = y[rows], pi[rows], mask[rows]
            start, scalar_steps = _scalar_stage(y_f, pi_f, mask_f, alpha, q[rows])
            q_f, left, more = _damped_newton(y_f, pi_f, mask_f, alpha, start, NEWTON_MAX_ITER)
            steps += more
            if left.any():
                s = int(rows[np.argmax(left)])
                raise SolverError(
                    f"CQL per-state Newton did not converge in {NEWTON_MAX_ITER} steps at state "
                    f"{s}; rescale the rewards or change alpha"
                )
            q[rows] = q_f
    g = _gradient(q, y, pi, mask, alpha)
    info = {
        "stationarity": float(np.abs(g).max(initial=0.0)),
        "error_bound": float(_error_bound(g, pi, mask).max(initial=0.0)),
        "newton_steps": float(steps),
        "scalar_steps": float(scalar_steps),
    }
    return q, info


def _hessian(q, pi, mask, alpha) -> np.ndarray:
    """α(diag σ − σσᵀ) + diag π_b over the masked actions, zero rows/columns elsewhere."""
    _, sigma = _masked_lse(q, mask)
    H = alpha * (-sigma[:, :, None] * sigma[:, None, :])
    idx = np.arange(q.shape[1])
    H[:, idx, idx] += alpha * sigma + np.where(mask, pi, 0.0)
    return H


def _condition(M: np.ndarray, mask: np.ndarray) -> np.ndarray:
    """κ = λmax/λmin of each masked block of M (S, A, A), whose other rows/columns are zero.

    The unmasked diagonal is filled with a diagonal entry of the block, which lies between the
    block's extreme eigenvalues (a Rayleigh quotient), so the spectrum's extremes are unchanged.
    """
    M = np.array(M, dtype=np.float64)
    idx = np.arange(M.shape[1])
    first = np.argmax(mask, axis=1)
    fill = M[np.arange(M.shape[0]), first, first]
    M[:, idx, idx] = np.where(mask, M[:, idx, idx], fill[:, None])
    w = np.linalg.eigvalsh(M)
    return w[:, -1] / w[:, 0]


def cql_state_objective(q: Any, y: Any, pi_b: Any, alpha: float) -> np.ndarray:
    r"""The reduced per-state CQL(H) objective :math:`f_B(q_B)` of each row (module docstring).

    .. math::

        f_B(q) = \alpha\,[\operatorname{lse}(q_B) - \pi_b\!\cdot q_B]
                 + \tfrac12\sum_{a\in B}\pi_b(a)(q_a - y_a)^2,\qquad B = \{a: \pi_b(a) > 0\};

    entries of q off the support are ignored (they are :math:`-\infty` at the minimum).

    Parameters
    ----------
    q, y, pi_b : ndarray, shape (S, A) or (A,)
        Values, Bellman targets and behaviour rows.
    alpha : float
        The CQL penalty weight α ≥ 0.

    Returns
    -------
    ndarray, shape (S,) (a float for 1-D input)

    Examples
    --------
    >>> bool(cql_state_objective([0.0, 0.0], [0.0, 0.0], [0.5, 0.5], 1.0) == np.log(2.0))
    True
    """
    y, pi, mask, alpha, one = _state_inputs(y, pi_b, alpha)
    q, _ = _as_rows("q", q)
    value = _objective(np.where(mask, q, 0.0), y, pi, mask, alpha)
    return value[0] if one else value


def cql_state_gradient(q: Any, y: Any, pi_b: Any, alpha: float) -> np.ndarray:
    r""":math:`\nabla f_B = \alpha(\sigma - \pi_b) + \pi_b\odot(q - y)` on the support, 0 elsewhere.

    Examples
    --------
    >>> cql_state_gradient([0.0, 0.0], [0.0, 0.0], [0.75, 0.25], 1.0).tolist()
    [-0.25, 0.25]
    """
    y, pi, mask, alpha, one = _state_inputs(y, pi_b, alpha)
    q, _ = _as_rows("q", q)
    return _out(_gradient(np.where(mask, q, 0.0), y, pi, mask, alpha), one)


def cql_state_hessian(q: Any, pi_b: Any, alpha: float) -> np.ndarray:
    r"""The Hessian :math:`\alpha(\operatorname{diag}\sigma - \sigma\sigma^\top) +
    \operatorname{diag}\pi_b` of :math:`f_B` (Eq. 2), σ the softmax over the support.

    Rows and columns of off-support actions are zero. Shape (S, A, A), or (A, A) for 1-D input.

    Examples
    --------
    >>> cql_state_hessian([0.0, 0.0], [0.5, 0.5], 1.0).tolist()
    [[0.75, -0.25], [-0.25, 0.75]]
    """
    pi, one = _as_rows("pi_b", pi_b)
    mask = _check_rows_stochastic(pi)
    q, _ = _as_rows("q", q)
    H = _hessian(np.where(mask, q, 0.0), pi, mask, _check_nonnegative("alpha", alpha))
    return _out(H, one)


def cql_hessian_condition(q: Any, pi_b: Any, alpha: float) -> np.ndarray:
    r"""The condition number κ of the per-state Hessian on the support block, per state.

    Examples
    --------
    >>> round(float(cql_hessian_condition([0.0, 0.0], [0.5, 0.5], 1.0)), 12)
    2.0
    """
    pi, one = _as_rows("pi_b", pi_b)
    mask = _check_rows_stochastic(pi)
    q, _ = _as_rows("q", q)
    alpha = _check_nonnegative("alpha", alpha)
    kappa = _condition(_hessian(np.where(mask, q, 0.0), pi, mask, alpha), mask)
    return kappa[0] if one else kappa


def cql_states(y: Any, pi_b: Any, alpha: float, *, q0: Any = None) -> np.ndarray:
    r"""Minimize the per-state CQL(H) problem of every row exactly (damped Newton; see the module).

    .. math::

        q^* = \arg\min_q\ \alpha\,[\operatorname{lse}(q) - \pi_b\!\cdot q]
              + \tfrac12\sum_a \pi_b(a)(q_a - y_a)^2,

    with :math:`q^*_a = -\infty` off the support of :math:`\pi_b` (module docstring); on the
    support to float64 roundoff (:data:`NEWTON_RTOL`).

    Parameters
    ----------
    y : ndarray, shape (S, A) or (A,)
        Bellman targets, finite on the support.
    pi_b : ndarray, same shape
        Row-stochastic behaviour rows.
    alpha : float
        Penalty weight α ≥ 0 (α = 0 gives q = y on the support).
    q0 : ndarray, optional
        A warm start (its off-support entries are ignored); y by default.

    Returns
    -------
    ndarray, same shape, ``-inf`` off the support.

    Raises
    ------
    InvalidInputError
        For bad shapes, a pi_b that is not row-stochastic, y not finite on the support, α < 0.
    SolverError
        If Newton does not converge (:data:`NEWTON_MAX_ITER`).

    Examples
    --------
    One supported action keeps its target; the other goes to −∞.

    >>> cql_states([2.0, 5.0], [1.0, 0.0], 1.0).tolist()
    [2.0, -inf]
    >>> q = cql_states([1.0, 1.0], [0.75, 0.25], 1.0)
    >>> bool(abs(0.75 * q[0] + 0.25 * q[1] - 1.0) < 1e-14)  # the behaviour mean is kept
    True
    """
    y, pi, mask, alpha, one = _state_inputs(y, pi_b, alpha)
    start = y if q0 is None else np.broadcast_to(_as_rows("q0", q0)[0], y.shape)
    if np.any(mask & ~np.isfinite(start)):
        raise InvalidInputError("q0 must be finite on the support of pi_b")
    q, _ = _newton(y, pi, mask, alpha, start)
    return _out(np.where(mask, q, -np.inf), one)


# --------------------------------------------------------------------------------------------
# Böhning's bound
# --------------------------------------------------------------------------------------------


def bohning_matrix(n: int) -> np.ndarray:
    r"""Böhning's bound :math:`\hat H = \frac12[I_n - \mathbf 1\mathbf 1^\top/(n+1)]` (Eq. 6).

    Examples
    --------
    >>> (bohning_matrix(2) * 6).tolist()
    [[2.0, -1.0], [-1.0, 2.0]]
    """
    n = _check_count("n", n)
    return 0.5 * (np.eye(n) - np.ones((n, n)) / (n + 1))


def bohning_bound(q: Any, psi: Any) -> np.ndarray:
    r""":math:`\operatorname{Bohn}_\psi(q) = \operatorname{lse}(\psi) + g(\psi)^\top(q-\psi) +
    \frac12(q-\psi)^\top\hat H(q-\psi) \ge \operatorname{lse}(q)` over the last axis.

    Parameters
    ----------
    q, psi : ndarray, shape (..., n)
        Finite points and anchors (broadcast against each other).

    Examples
    --------
    Tight at the anchor:

    >>> float(bohning_bound([1.0, 2.0], [1.0, 2.0])) == float(np.logaddexp(1.0, 2.0))
    True
    """
    q = np.asarray(q, dtype=np.float64)
    psi = np.asarray(psi, dtype=np.float64)
    q, psi = np.broadcast_arrays(q, psi)
    if q.ndim == 0 or not (np.all(np.isfinite(q)) and np.all(np.isfinite(psi))):
        raise InvalidInputError("bohning_bound needs finite arrays q, psi of shape (..., n)")
    n = q.shape[-1]
    top = psi.max(axis=-1, keepdims=True)
    e = np.exp(psi - top)
    lse = top[..., 0] + np.log(e.sum(axis=-1))
    g = e / e.sum(axis=-1, keepdims=True)
    x = q - psi
    quad = 0.5 * (np.einsum("...i,...i->...", x, x) - x.sum(axis=-1) ** 2 / (n + 1))
    return lse + np.einsum("...i,...i->...", g, x) + 0.5 * quad


def _bohning_masked(mask: np.ndarray) -> np.ndarray:
    """Ĥ of each row's masked block (n = row count), zero elsewhere; shape (S, A, A)."""
    n = mask.sum(axis=1).astype(np.float64)
    outer = (mask[:, :, None] & mask[:, None, :]).astype(np.float64)
    H = -0.5 * outer / (n + 1.0)[:, None, None]
    idx = np.arange(mask.shape[1])
    H[:, idx, idx] += 0.5 * mask
    return H


def _bohn_solve(y, pi, mask, alpha, psi) -> tuple[np.ndarray, dict[str, float]]:
    """The closed-form minimizer of the Bohn objective per row (module docstring)."""
    Hhat = _bohning_masked(mask)
    psi = np.where(mask, psi, 0.0)
    _, g = _masked_lse(psi, mask)
    idx = np.arange(mask.shape[1])
    M = alpha * Hhat
    M[:, idx, idx] += np.where(mask, pi, 1.0)
    rhs = np.where(
        mask,
        pi * np.where(mask, y, 0.0) + alpha * (np.einsum("sij,sj->si", Hhat, psi) - g + pi),
        0.0,
    )
    q = np.linalg.solve(M, rhs[..., None])[..., 0]
    correction = np.linalg.solve(M, (np.einsum("sij,sj->si", M, q) - rhs)[..., None])[..., 0]
    q = q - correction  # one step of iterative refinement
    grad = np.where(
        mask,
        alpha * (np.einsum("sij,sj->si", Hhat, q - psi) + g - pi)
        + pi * (q - np.where(mask, y, 0.0)),
        0.0,
    )
    info = {
        "stationarity": float(np.abs(grad).max(initial=0.0)),
        "error_bound": float(np.abs(correction).max(initial=0.0)),
    }
    return q, info


def bohn_states(
    y: Any, pi_b: Any, alpha: float, psi: Any, *, actions: str = "support"
) -> np.ndarray:
    r"""Minimize the per-state CQL-Bohn problem of every row in closed form.

    .. math::

        q^* = \arg\min_q\ \alpha\,[\operatorname{Bohn}_\psi(q) - \pi_b\!\cdot q]
              + \tfrac12\sum_a\pi_b(a)(q_a - y_a)^2
        \iff (\alpha\hat H + \operatorname{diag}\pi_b)\,q
        = \operatorname{diag}\pi_b\,y + \alpha(\hat H\psi - g(\psi) + \pi_b).

    Parameters
    ----------
    y, pi_b : ndarray, shape (S, A) or (A,)
        Targets (finite on the actions covered) and behaviour rows.
    alpha : float
        Penalty weight (> 0 for ``actions="all"`` where pi_b has zeros).
    psi : ndarray, shape (S, A) or (A,)
        The anchor; finite on the actions covered (off-support entries are ignored for
        ``actions="support"``).
    actions : {"support", "all"}
        Bound the lse of the supported actions (others −∞) or of all actions (module docstring).

    Examples
    --------
    With ψ at the CQL(H) solution the Bohn minimizer is that solution (first-order tightness):

    >>> y, pi_b = np.array([1.0, 0.0, 2.0]), np.array([0.5, 0.3, 0.2])
    >>> q = cql_states(y, pi_b, 2.0)
    >>> bool(np.allclose(bohn_states(y, pi_b, 2.0, q), q, rtol=0, atol=1e-13))
    True
    """
    actions = _check_actions(actions)
    y_rows, one = _as_rows("y", y)
    pi, _ = _as_rows("pi_b", pi_b)
    if actions == "all":
        mask_all = np.ones_like(pi, dtype=bool)
        _check_rows_stochastic(pi)
        if y_rows.shape != pi.shape or not np.all(np.isfinite(y_rows)):
            raise InvalidInputError("y must have the shape of pi_b and be finite (actions='all')")
        alpha = _check_nonnegative("alpha", alpha, positive=not np.all(pi > 0))
        mask = mask_all
    else:
        y_rows, pi, mask, alpha, one = _state_inputs(y, pi_b, alpha)
    psi = np.broadcast_to(np.asarray(psi, dtype=np.float64), pi.shape)
    if np.any(mask & ~np.isfinite(psi)):
        raise InvalidInputError(f"psi must be finite on the actions covered ({actions!r})")
    q, _ = _bohn_solve(y_rows, pi, mask, alpha, psi)
    return _out(np.where(mask, q, -np.inf), one)


def _check_actions(actions: Any) -> str:
    if actions not in ("support", "all"):
        raise InvalidInputError(f"actions must be 'support' or 'all'; got actions = {actions!r}")
    return actions


# --------------------------------------------------------------------------------------------
# the fixed points
# --------------------------------------------------------------------------------------------

#: (y, Q_prev) -> (Q_next, info with "stationarity" and "error_bound")
StepFn = Callable[[np.ndarray, np.ndarray], tuple[np.ndarray, dict[str, float]]]


def _check_target(mdp: TabularMDP, target: Any, mask: np.ndarray) -> np.ndarray | None:
    """None for "max", else the checked policy (its mass must lie where Q is finite)."""
    if isinstance(target, str):
        if target != "max":
            raise InvalidInputError(
                f"target must be 'max' or a policy array of shape (S, A); got {target!r}"
            )
        return None
    policy = _check_policy(mdp, target, "target")
    bad = np.argwhere((policy > 0.0) & ~mask)
    if bad.size:
        s, a = bad[0]
        raise InvalidInputError(
            f"target policy puts mass {policy[s, a]:g} on (s, a) = ({s}, {a}), outside the "
            "support of pi_b, where CQL's Q is -inf; restrict the policy to the support"
        )
    return policy


def _values(Q: np.ndarray, mask: np.ndarray, policy: np.ndarray | None) -> np.ndarray:
    if policy is None:
        return _rmax(np.where(mask, Q, -np.inf))
    return _rsum(policy * np.where(mask, Q, 0.0))


def _initial_q(mdp: TabularMDP, Q0: Any, mask: np.ndarray) -> np.ndarray:
    if Q0 is None:
        return np.zeros(mask.shape)
    Q0 = np.array(Q0, dtype=np.float64)
    if Q0.shape != mask.shape:
        raise InvalidInputError(f"Q0 must have shape (S, A) = {mask.shape}; got {Q0.shape}")
    if np.any(mask & ~np.isfinite(Q0)):
        s, a = np.argwhere(mask & ~np.isfinite(Q0))[0]
        raise InvalidInputError(f"Q0 must be finite where Q is: Q0[{s}, {a}] = {Q0[s, a]!r}")
    return np.where(mask, Q0, 0.0)


@dataclasses.dataclass
class _Run:
    """What the shared fixed-point loop needs from one algorithm."""

    algorithm: str
    mask: np.ndarray  # the entries with finite values
    reward: np.ndarray  # r (or r + temp log pi_b), finite
    step: StepFn
    kappa: Callable[[np.ndarray], np.ndarray]  # per-state κ at an iterate
    certify: StepFn | None = None  # the contraction whose residual certifies (default: step)
    extras: dict[str, Any] = dataclasses.field(default_factory=dict)
    kappa_other: Callable[[np.ndarray], np.ndarray] | None = None


def _fixed_point(
    mdp: TabularMDP,
    run: _Run,
    policy: np.ndarray | None,
    Q0: np.ndarray,
    tol: float,
    max_iter: int,
    track_kappa: bool,
    start: float,
) -> Solution:
    gamma, (S, A) = mdp.gamma, run.mask.shape
    mask = run.mask

    def backup(Q):
        return run.reward + gamma * (mdp.P @ _values(Q, mask, policy)).reshape(S, A)

    def distance(Q1, Q2):
        return float(np.where(mask, np.abs(Q1 - Q2), 0.0).max(initial=0.0))

    Q = Q0
    kappas: list[float] = []
    others: list[float] = []
    newton_steps = scalar_steps = 0.0
    certified, failed_checks, best, iteration = None, 0, np.inf, 0
    while iteration < max_iter:
        iteration += 1
        Q_next, info = run.step(backup(Q), Q)
        newton_steps += info.get("newton_steps", 0.0)
        scalar_steps += info.get("scalar_steps", 0.0)
        delta = distance(Q_next, Q)
        Q, last = Q_next, info
        if track_kappa:
            kappas.append(float(run.kappa(Q).max()))
            if run.kappa_other is not None:
                others.append(float(run.kappa_other(Q).max()))
        # float64 cannot certify below the roundoff floor (as exactrl.dp.policy_evaluation)
        scale = max(1.0, float(np.where(mask, np.abs(Q), 0.0).max(initial=0.0)))
        target = max(tol, ROUNDOFF_RTOL * scale / (1.0 - gamma))
        if gamma * delta > (1.0 - gamma) * target:
            continue
        certified = _certificate(run, Q, backup(Q), distance, gamma)
        if certified["error_bound"] <= target:
            break
        # a bound that still shrinks (CQL-Bohn's slow majorize-minimize tail) is progress
        improved = certified["error_bound"] < best
        best = min(best, certified["error_bound"])
        failed_checks = 0 if improved else failed_checks + 1
        if failed_checks > _MAX_FAILED_CHECKS:
            break  # the iterates no longer move but the bound stays above the target
    if certified is None or certified["error_bound"] > target:
        bound = certified["error_bound"] if certified else float("nan")
        if iteration < max_iter:  # stopped by the stall check: more iterations do not help
            hint = "the iterates stopped improving at this accuracy: loosen tol (--tol)"
        else:
            hint = "raise max_iter (--max-iter) or loosen tol (--tol)"
        raise SolverError(
            f"{run.algorithm} did not reach tol = {target:g} in {iteration} iterations "
            f"(error bound {bound:.3g}); {hint}"
        )
    certified["stationarity"] = last["stationarity"]
    certified["tol"] = target
    V = _values(Q, mask, policy)
    kappa_state = run.kappa(Q)
    certified["kappa"] = float(kappa_state.max())
    greedy = np.zeros((S, A))
    greedy[np.arange(S), np.argmax(np.where(mask, Q, -np.inf), axis=1)] = 1.0
    extras = {
        "support": mask.copy(),
        "kappa": np.array(kappas),
        "kappa_state": kappa_state,
        "newton_steps": int(newton_steps),
        "scalar_steps": int(scalar_steps),
        **run.extras,
    }
    if run.kappa_other is not None:
        extras["kappa_cqlh"] = np.array(others)
    return Solution(
        algorithm=run.algorithm,
        V=V,
        Q=np.where(mask, Q, -np.inf),
        policy=greedy,
        objective=float(mdp.nu0 @ V),
        certificate=certified,
        solver="numpy",
        status="optimal",
        iterations=iteration,
        time_s=time.perf_counter() - start,
        extras=extras,
    )


def _certificate(run: _Run, Q, y, distance, gamma) -> dict[str, float]:
    """residual and error bound of the returned Q by one more application of the map(s)."""
    Q_next, info = run.step(y, Q)
    certificate = {"residual": distance(Q_next, Q), "newton_error_bound": info["error_bound"]}
    if run.certify is None:
        bound = (certificate["residual"] + info["error_bound"]) / (1.0 - gamma)
    else:  # anchor="previous": CQL(H)'s map, whose fixed point it shares, certifies
        Q_cqlh, cinfo = run.certify(y, Q)
        certificate["cqlh_residual"] = distance(Q_cqlh, Q)
        certificate["newton_error_bound"] = cinfo["error_bound"]
        bound = (certificate["cqlh_residual"] + cinfo["error_bound"]) / (1.0 - gamma)
    certificate["error_bound"] = bound
    return certificate


def _prepare(mdp, pi_b, alpha, algorithm) -> tuple[np.ndarray, np.ndarray, float]:
    require_discounted(mdp.gamma, algorithm)
    pi_b = _check_policy(mdp, pi_b, "pi_b")
    return pi_b, pi_b > 0.0, _check_nonnegative("alpha", alpha)


def _cqlh_run(algorithm, pi_b, mask, alpha, reward, extras=None) -> _Run:
    def step(y, Q):
        return _newton(y, pi_b, mask, alpha, Q)

    def kappa(Q):
        return _condition(_hessian(Q, pi_b, mask, alpha), mask)

    return _Run(algorithm, mask, reward, step, kappa, extras=extras or {})


def cql(
    mdp: TabularMDP,
    pi_b: np.ndarray,
    *,
    alpha: float = 1.0,
    target: Target = "max",
    tol: float = 1e-10,
    max_iter: int = 100_000,
    Q0: np.ndarray | None = None,
    track_kappa: bool = True,
) -> Solution:
    r"""The exact CQL(H) fixed point (module docstring).

    Iterates :math:`Q^{k+1}(s,\cdot) = \arg\min_q \alpha[\operatorname{lse}(q) - \pi_b\!\cdot q]
    + \frac12\sum_a\pi_b(a)(q_a - y_a)^2` with :math:`y = r + \gamma P V^k`,
    :math:`V^k = \max_{a \in B} Q^k` (or :math:`\mathbb E_\pi Q^k` for a policy target), each
    per-state problem solved by damped Newton to roundoff; the map is a γ-contraction.

    Parameters
    ----------
    mdp : TabularMDP
        With ``gamma < 1`` (an empirical MDP for offline data, or the true one).
    pi_b : ndarray, shape (S, A)
        The behaviour policy; its support ``pi_b > 0`` is where Q is finite.
    alpha : float
        Penalty weight α ≥ 0 (α = 0: Q-learning restricted to the support).
    target : "max" or ndarray (S, A)
        ``"max"`` (CQL's Q-learning target) or a policy π to evaluate (:math:`\mathbb E_\pi`);
        π must put no mass outside the support.
    tol : float
        Required bound on :math:`\|Q - Q^*\|_\infty` (``certificate["error_bound"]``), raised to
        the float64 floor :data:`ROUNDOFF_RTOL` :math:`\max(1, \|Q\|_\infty)/(1-\gamma)` where
        that is larger (the tolerance met is ``certificate["tol"]``).
    max_iter : int
        Most fixed-point iterations.
    Q0 : ndarray, shape (S, A), optional
        The starting iterate (zeros by default); its off-support entries are ignored.
    track_kappa : bool
        Record κ at every iteration (``extras["kappa"]``: one batched eigenvalue computation per
        iteration, about half the time on large MDPs); the final per-state κ is always given.

    Returns
    -------
    Solution
        ``algorithm="cql"``; ``Q`` with ``-inf`` off the support, ``V`` = max over the support (or
        :math:`\mathbb E_\pi Q`), ``policy`` greedy over the support (ties to the lowest action),
        ``objective`` :math:`\langle\nu_0, V\rangle`. ``certificate``: ``residual``,
        ``error_bound``, ``stationarity`` (max per-state gradient), ``newton_error_bound``,
        ``kappa`` (the final max κ), ``tol``. ``extras``: ``support``, ``kappa`` (max over states
        of κ per iteration), ``kappa_state`` (S,), ``newton_steps`` and ``scalar_steps`` (totals of
        the two solver stages).

    Raises
    ------
    UnsupportedDiscountError
        If ``gamma = 1``.
    InvalidInputError
        For a bad pi_b, alpha, target, tol, max_iter or Q0.
    SolverError
        If ``max_iter`` iterations do not reach ``tol`` or a Newton solve fails.

    Examples
    --------
    Lineworld with the always-left behaviour: every supported action ends the episode, so
    :math:`Q(s, \text{left}) = y = -1` exactly, and right is off the support.

    >>> from exactrl.envs import make
    >>> mdp = make("lineworld:n=3,gamma=0.9")
    >>> solution = cql(mdp, np.tile([1.0, 0.0], (4, 1)), alpha=1.0)
    >>> solution.V.tolist(), solution.Q[:, 1].tolist()
    ([-1.0, -1.0, -1.0, 0.0], [-inf, -inf, -inf, -inf])
    """
    start = time.perf_counter()
    pi_b, mask, alpha = _prepare(mdp, pi_b, alpha, "cql")
    tol, max_iter = _check_tol(tol), _check_count("max_iter", max_iter)
    policy = _check_target(mdp, target, mask)
    run = _cqlh_run("cql", pi_b, mask, alpha, mdp.r)
    return _fixed_point(
        mdp, run, policy, _initial_q(mdp, Q0, mask), tol, max_iter, track_kappa, start
    )


def cql_im(
    mdp: TabularMDP,
    pi_b: np.ndarray,
    *,
    alpha: float = 1.0,
    temp: float = 0.01,
    target: Target = "max",
    tol: float = 1e-10,
    max_iter: int = 100_000,
    Q0: np.ndarray | None = None,
    track_kappa: bool = True,
) -> Solution:
    r"""The exact CQL-IM fixed point: CQL(H) with the reward :math:`r + \mathrm{temp}\,\log\pi_b`.

    See the module docstring ("CQL-IM") for the derivation from Eq. 11–12.

    Parameters
    ----------
    temp : float
        The temperature of the behaviour-cloning term (Algorithms 1–2; 0.01 there), ≥ 0.
    mdp, pi_b, alpha, target, tol, max_iter, Q0, track_kappa
        As for :func:`cql`.

    Returns
    -------
    Solution
        As :func:`cql`, ``algorithm="cql-im"``; V and Q include the bonus; ``extras["bonus"]`` is
        :math:`\mathrm{temp}\log\pi_b` (``-inf`` off the support).

    Examples
    --------
    A deterministic behaviour policy has :math:`\log\pi_b = 0` on its support: CQL-IM = CQL(H).

    >>> from exactrl.envs import make
    >>> mdp = make("lineworld:n=3,gamma=0.9")
    >>> cql_im(mdp, np.tile([1.0, 0.0], (4, 1)), alpha=1.0, temp=0.5).V.tolist()
    [-1.0, -1.0, -1.0, 0.0]
    """
    start = time.perf_counter()
    pi_b, mask, alpha = _prepare(mdp, pi_b, alpha, "cql-im")
    temp = _check_nonnegative("temp", temp)
    tol, max_iter = _check_tol(tol), _check_count("max_iter", max_iter)
    policy = _check_target(mdp, target, mask)
    with np.errstate(divide="ignore"):
        log_pi_b = np.log(pi_b)
    bonus = np.where(mask, temp * np.where(mask, log_pi_b, 0.0), -np.inf)
    reward = mdp.r + np.where(mask, bonus, 0.0)
    run = _cqlh_run("cql-im", pi_b, mask, alpha, reward, {"bonus": bonus})
    return _fixed_point(
        mdp, run, policy, _initial_q(mdp, Q0, mask), tol, max_iter, track_kappa, start
    )


def cql_bohn(
    mdp: TabularMDP,
    pi_b: np.ndarray,
    *,
    alpha: float = 1.0,
    anchor: str = "previous",
    psi: np.ndarray | None = None,
    actions: str = "support",
    target: Target = "max",
    tol: float = 1e-10,
    max_iter: int = 100_000,
    Q0: np.ndarray | None = None,
    track_kappa: bool = True,
) -> Solution:
    r"""The exact CQL-Bohn fixed point: lse replaced by Böhning's quadratic bound (Eq. 9–10).

    Parameters
    ----------
    anchor : {"previous", "fixed"}
        ψ = the previous iterate :math:`Q^k` (shares CQL(H)'s fixed point) or a fixed ψ (the
        paper's §I.5; its own fixed point). See the module docstring, "CQL-Bohn".
    psi : ndarray, shape (A,) or (S, A), optional
        The fixed anchor (``anchor="fixed"`` only); a vector of ones by default (§I.5). Off-support
        entries are ignored with ``actions="support"`` (so a CQL(H) Q with its ``-inf`` can be
        passed).
    actions : {"support", "all"}
        Bound the lse of the supported actions (others −∞, the default) or of all feasible
        actions (then all their values are finite and enter the max, infeasible ones stay −∞;
        ``anchor="fixed"`` only, α > 0).
    mdp, pi_b, alpha, target, tol, max_iter, Q0, track_kappa
        As for :func:`cql` (Q0 is also the first anchor for ``anchor="previous"``).

    Returns
    -------
    Solution
        As :func:`cql`, ``algorithm="cql-bohn"``. ``certificate["error_bound"]`` bounds the
        distance to this method's fixed point (for ``"previous"`` via CQL(H)'s map, whose
        residual is ``cqlh_residual``). ``extras``: ``kappa`` (the Bohn Hessian
        :math:`\alpha\hat H + \operatorname{diag}\pi_b`), ``kappa_cqlh`` (CQL(H)'s Hessian at the
        same iterates), ``psi`` (fixed anchor), ``anchor``, ``actions``.

    Raises
    ------
    InvalidInputError
        Also for ``psi`` with ``anchor="previous"``, and ``anchor="previous"`` with
        ``actions="all"`` where pi_b has zeros (no finite fixed point).

    Examples
    --------
    >>> from exactrl.envs import make
    >>> mdp = make("lineworld:n=3,gamma=0.9")
    >>> pi_b = np.tile([0.75, 0.25], (4, 1))
    >>> exact = cql(mdp, pi_b, alpha=1.0)
    >>> previous = cql_bohn(mdp, pi_b, alpha=1.0, anchor="previous")
    >>> bool(np.max(np.abs(previous.Q - exact.Q)) < 1e-9)
    True
    >>> fixed = cql_bohn(mdp, pi_b, alpha=1.0, anchor="fixed")
    >>> bool(np.max(np.abs(fixed.Q - exact.Q)) > 1e-2)
    True
    """
    start = time.perf_counter()
    pi_b, support, alpha = _prepare(mdp, pi_b, alpha, "cql-bohn")
    tol, max_iter = _check_tol(tol), _check_count("max_iter", max_iter)
    actions = _check_actions(actions)
    if anchor not in ("previous", "fixed"):
        raise InvalidInputError(f"anchor must be 'previous' or 'fixed'; got anchor = {anchor!r}")
    S, A = support.shape
    # "all": every feasible action (an infeasible one has r = -inf and is no action at all)
    mask = support if actions == "support" else np.array(mdp.actions)
    if actions == "all" and np.any(mask & ~support):
        if anchor == "previous":
            raise InvalidInputError(
                "anchor='previous' with actions='all' has no finite fixed point where pi_b has "
                "zeros (off-support values drift to -inf); use actions='support' or anchor='fixed'"
            )
        alpha = _check_nonnegative("alpha", alpha, positive=True)
    policy = _check_target(mdp, target, mask)
    Q0 = _initial_q(mdp, Q0, mask)
    extras: dict[str, Any] = {"anchor": anchor, "actions": actions}
    if anchor == "fixed":
        psi = np.ones(A) if psi is None else np.array(psi, dtype=np.float64)
        if psi.shape not in ((A,), (S, A)):
            raise InvalidInputError(f"psi must have shape (A,) = ({A},) or (S, A); got {psi.shape}")
        psi = np.broadcast_to(psi, (S, A))
        if np.any(mask & ~np.isfinite(psi)):
            s, a = np.argwhere(mask & ~np.isfinite(psi))[0]
            raise InvalidInputError(
                f"psi must be finite on the actions covered ({actions!r}): psi[{s}, {a}] = "
                f"{psi[s, a]!r}"
            )
        anchor_psi = np.where(mask, psi, 0.0)
        extras["psi"] = np.where(mask, psi, np.nan)
    elif psi is not None:
        raise InvalidInputError("psi is only used with anchor='fixed'; drop psi or set anchor")

    def step(y, Q):
        return _bohn_solve(y, pi_b, mask, alpha, anchor_psi if anchor == "fixed" else Q)

    Hhat = _bohning_masked(mask)
    bohn_hessian = alpha * Hhat
    idx = np.arange(A)
    bohn_hessian[:, idx, idx] += np.where(mask, pi_b, 0.0)
    kappa_bohn = _condition(bohn_hessian, mask)

    def kappa(Q):
        return kappa_bohn

    def kappa_cqlh(Q):
        return _condition(_hessian(Q, pi_b, mask, alpha), mask)

    run = _Run("cql-bohn", mask, mdp.r, step, kappa, extras=extras, kappa_other=kappa_cqlh)
    if anchor == "previous":
        run.certify = lambda y, Q: _newton(y, pi_b, mask, alpha, Q)
    return _fixed_point(mdp, run, policy, Q0, tol, max_iter, track_kappa, start)


# --------------------------------------------------------------------------------------------
# lower bounds
# --------------------------------------------------------------------------------------------


@dataclasses.dataclass(frozen=True, eq=False)
class LowerBound:
    """Both sides of a CQL lower-bound statement, computed exactly.

    Attributes
    ----------
    statement : str
        Which statement (paper, theorem, the exact tabular form).
    estimate : ndarray
        The CQL side: :math:`\\hat V` (S,) or :math:`\\hat Q` (S, A) (NaN where undetermined).
    true : ndarray
        :math:`V^\\pi` or :math:`Q^\\pi` on the true MDP.
    gap : ndarray
        ``true - estimate`` (nonnegative where the bound holds; NaN where undetermined).
    min_gap : float
        The smallest finite gap.
    holds : bool
        ``min_gap >= -atol``.
    """

    statement: str
    estimate: np.ndarray
    true: np.ndarray
    gap: np.ndarray
    min_gap: float
    holds: bool


def _bound(statement, estimate, true, atol) -> LowerBound:
    gap = true - estimate
    min_gap = float(np.nanmin(gap))
    for array in (estimate, true, gap):
        array.flags.writeable = False
    return LowerBound(statement, estimate, true, gap, min_gap, bool(min_gap >= -atol))


def _lower_bound_inputs(mdp, pi_b, policy, alpha, true_mdp, atol, mu=None):
    require_discounted(mdp.gamma, "cql lower bound")
    pi_b = _check_policy(mdp, pi_b, "pi_b")
    mask = pi_b > 0.0
    policy = _check_target(mdp, policy, mask)
    if policy is None:
        raise InvalidInputError("the lower bounds evaluate a policy: pass an (S, A) array")
    alpha = _check_nonnegative("alpha", alpha)
    atol = _check_nonnegative("atol", atol)
    true_mdp = mdp if true_mdp is None else true_mdp
    if not isinstance(true_mdp, TabularMDP) or true_mdp.r.shape != mdp.r.shape:
        raise InvalidInputError(
            f"true_mdp must be a TabularMDP with (S, A) = {mdp.r.shape}; got {true_mdp!r}"
        )
    if mu is not None:
        mu = _check_target(mdp, mu, mask)
        if mu is None:
            raise InvalidInputError("mu must be a policy array of shape (S, A)")
    return pi_b, mask, policy, alpha, true_mdp, atol, mu


def _linear_penalty_value(mdp, policy, penalty) -> np.ndarray:
    """V̂ of Q̂ = r − penalty + γ P E_π Q̂: policy evaluation with the penalized reward."""
    return policy_evaluation(mdp.replace(r=mdp.r - penalty, R=None), policy, tol=1e-12)


def cql_q_lower_bound(
    mdp: TabularMDP,
    pi_b: np.ndarray,
    policy: np.ndarray,
    *,
    alpha: float,
    mu: np.ndarray | None = None,
    true_mdp: TabularMDP | None = None,
    atol: float = 1e-9,
) -> LowerBound:
    r"""Kumar et al. (2020), Thm 3.1, exact tabular form: :math:`\hat Q^\pi \le Q^\pi` on the
    support.

    The fixed point of :math:`\hat Q \leftarrow \arg\min_Q \alpha\,\mathbb E_{s,a\sim\mu}Q +
    \frac12\mathbb E_{d\pi_b}(Q - \mathcal B^\pi\hat Q)^2` is, per supported pair,
    :math:`\hat Q = \mathcal B^\pi\hat Q - \alpha\mu/\pi_b` (App. F.1, Eq. 125), so
    :math:`Q^\pi - \hat Q = \alpha(I-\gamma P^\pi)^{-1}[\mu/\pi_b] \ge 0` for every α ≥ 0 when
    :math:`\hat{\mathcal B} = \mathcal B` (``true_mdp`` None). Off the support the objective has no
    term, so :math:`\hat Q` is NaN there.

    Parameters
    ----------
    mdp : TabularMDP
        The MDP the CQL iteration uses (γ < 1).
    pi_b, policy : ndarray, shape (S, A)
        Behaviour policy and the evaluated policy π (no mass outside the support of pi_b).
    alpha : float
        Penalty weight ≥ 0.
    mu : ndarray, shape (S, A), optional
        The penalty distribution μ (supported inside pi_b's support); π by default.
    true_mdp : TabularMDP, optional
        Where :math:`Q^\pi` is computed (default ``mdp``).
    atol : float
        ``holds`` allows this much negative gap (roundoff).

    Returns
    -------
    LowerBound
        ``estimate`` :math:`\hat Q` and ``true`` :math:`Q^\pi`, shape (S, A).

    Examples
    --------
    >>> mdp = TabularMDP(P=np.ones((1, 2, 1)), r=[[1.0, 0.0]], gamma=0.5)
    >>> bound = cql_q_lower_bound(mdp, np.array([[0.5, 0.5]]), np.array([[1.0, 0.0]]), alpha=1.0)
    >>> bound.holds, bool(np.allclose(bound.gap, [[4.0, 2.0]], rtol=0.0, atol=1e-12))
    (True, True)
    """
    pi_b, mask, policy, alpha, true_mdp, atol, mu = _lower_bound_inputs(
        mdp, pi_b, policy, alpha, true_mdp, atol, mu
    )
    mu = policy if mu is None else mu
    penalty = np.where(mask, alpha * mu / np.where(mask, pi_b, 1.0), 0.0)
    V_hat = _linear_penalty_value(mdp, policy, penalty)
    Q_hat = np.where(mask, mdp.backup(V_hat) - penalty, np.nan)
    Q_true = np.where(mask, true_mdp.backup(policy_evaluation(true_mdp, policy, tol=1e-12)), np.nan)
    statement = (
        "Kumar et al. 2020, Thm 3.1 (exact tabular, penalty alpha E_mu Q): "
        "Q_hat(s, a) <= Q^pi(s, a) on the support of pi_b"
    )
    return _bound(statement, Q_hat, Q_true, atol)


def cql_v_lower_bound(
    mdp: TabularMDP,
    pi_b: np.ndarray,
    policy: np.ndarray,
    *,
    alpha: float,
    true_mdp: TabularMDP | None = None,
    atol: float = 1e-9,
) -> LowerBound:
    r"""Kumar et al. (2020), Thm 3.2, exact tabular form: :math:`\hat V^\pi(s) \le V^\pi(s)`.

    With the penalty :math:`\alpha(\mathbb E_{a\sim\pi}Q - \mathbb E_{a\sim\pi_b}Q)` (μ = π) the
    fixed point is :math:`\hat Q = \mathcal B^\pi\hat Q - \alpha(\pi/\pi_b - 1)` on the support,
    so :math:`V^\pi - \hat V^\pi = \alpha(I - \gamma P_\pi)^{-1}c` with
    :math:`c(s) = \sum_a \pi(a|s)^2/\pi_b(a|s) - 1 \ge 0` (Cauchy–Schwarz; 0 iff π = π_b at s).

    Parameters and Returns as :func:`cql_q_lower_bound` (without ``mu``), shapes (S,).

    Examples
    --------
    >>> mdp = TabularMDP(P=np.ones((1, 2, 1)), r=[[1.0, 0.0]], gamma=0.5)
    >>> bound = cql_v_lower_bound(mdp, np.array([[0.5, 0.5]]), np.array([[1.0, 0.0]]), alpha=1.0)
    >>> bound.holds, bool(np.allclose(bound.gap, [2.0], rtol=0.0, atol=1e-12))
    (True, True)
    """
    pi_b, mask, policy, alpha, true_mdp, atol, _ = _lower_bound_inputs(
        mdp, pi_b, policy, alpha, true_mdp, atol
    )
    penalty = np.where(mask, alpha * (policy / np.where(mask, pi_b, 1.0) - 1.0), 0.0)
    V_hat = _linear_penalty_value(mdp, policy, penalty)
    V_true = policy_evaluation(true_mdp, policy, tol=1e-12)
    statement = (
        "Kumar et al. 2020, Thm 3.2 (exact tabular, penalty alpha (E_pi Q - E_pi_b Q)): "
        "V_hat^pi(s) <= V^pi(s) for all s"
    )
    return _bound(statement, V_hat, V_true, atol)


def cqlh_value_gap(
    mdp: TabularMDP,
    pi_b: np.ndarray,
    policy: np.ndarray,
    *,
    alpha: float,
    true_mdp: TabularMDP | None = None,
    atol: float = 1e-9,
    tol: float = 1e-12,
) -> LowerBound:
    r"""CQL(H) (lse penalty) evaluating π against :math:`V^\pi`: no theorem, the exact gap.

    :math:`\hat V = \mathbb E_\pi \hat Q` of :func:`cql` with ``target=policy``; on the same MDP
    :math:`V^\pi - \hat V = \alpha(I - \gamma P_\pi)^{-1}c`, :math:`c(s) = \sum_a
    \pi\,\sigma/\pi_b - 1` (module docstring, "Lower bounds"), which can be negative, so
    ``holds`` may be False (App. F.2).

    Examples
    --------
    Evaluating the behaviour policy itself is exact (c = 0); the greedy action of a state where
    the behaviour puts most mass on it is overestimated.

    >>> mdp = TabularMDP(P=np.ones((1, 2, 1)), r=[[0.0, 0.0]], gamma=0.5)
    >>> pi_b = np.array([[0.9, 0.1]])
    >>> bool(abs(cqlh_value_gap(mdp, pi_b, pi_b, alpha=1.0).min_gap) < 1e-12)
    True
    >>> cqlh_value_gap(mdp, pi_b, np.array([[1.0, 0.0]]), alpha=1.0).holds
    False
    """
    pi_b, _, policy, alpha, true_mdp, atol, _ = _lower_bound_inputs(
        mdp, pi_b, policy, alpha, true_mdp, atol
    )
    V_hat = cql(mdp, pi_b, alpha=alpha, target=policy, tol=tol, track_kappa=False).V.copy()
    V_true = policy_evaluation(true_mdp, policy, tol=1e-12)
    statement = (
        "CQL(H) (lse penalty) evaluating pi, exact tabular: no lower-bound theorem; "
        "V^pi - V_hat = alpha (I - gamma P_pi)^{-1} (sum_a pi sigma / pi_b - 1)"
    )
    return _bound(statement, V_hat, V_true, atol)
