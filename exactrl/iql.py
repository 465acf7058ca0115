r"""Implicit Q-learning (IQL) solved exactly: the expectile fixed point and its AWR policy.

The fixed point
---------------
IQL fits :math:`V` to an upper expectile of :math:`Q` over the dataset's actions and :math:`Q` to
the one-step target (Kostrikov, Nair & Levine 2022, Eqs. (5)-(6); ``iql-slides.txt``,
"Implicit Q-Learning"). With exact (tabular) minimization of both losses their joint stationary
point solves

.. math::

    V(s) = \mathcal E_\tau\big\{Q(s,a) : a \sim \pi_b(\cdot\mid s)\big\},\qquad
    Q = r + \gamma P V ,

with :math:`\mathcal E_\tau` the exact expectile (:func:`exactrl.expectile.expectile`). Write
:math:`(TV)(s) = \mathcal E_\tau\{(r + \gamma PV)(s, \cdot); \pi_b(\cdot|s)\}`. The expectile is
monotone in each atom and shift-equivariant, so :math:`V \le W \Rightarrow TV \le TW` and
:math:`T(V + c\mathbf 1) = TV + \gamma c\mathbf 1`; by Blackwell's argument :math:`T` is a
:math:`\gamma`-contraction in the sup norm and has one fixed point :math:`V_\tau`.

IQL is an MDP over "pattern policies"
-------------------------------------
For :math:`\tau \ge 1/2` the expectile is a maximum over box-reweighted distributions
(:mod:`exactrl.expectile`): with
:math:`\Omega_s = \{\omega \propto c\,\pi_b(\cdot|s) : c \in [1-\tau, \tau]^A\}`,

.. math::

    (TV)(s) = \max_{\omega \in \Omega_s} \sum_a \omega(a)\, Q_V(s, a),

the Bellman optimality operator of an MDP whose "actions" at :math:`s` are the distributions
:math:`\omega \in \Omega_s` (a polytope; its vertices, the *sign patterns* :math:`c_a \in
\{1-\tau, \tau\}`, suffice). For :math:`\tau \le 1/2` it is a minimum. Three facts follow:

- :math:`V_\tau = V^{\omega^*}` is the value of the stochastic policy
  :math:`\omega^*(a|s) \propto \pi_b(a|s)\,(\tau \text{ if } Q(s,a) > V(s) \text{ else } 1-\tau)`
  (``extras["omega"]``), and :math:`V_\tau = \max_\omega V^\omega` (min for :math:`\tau < 1/2`);
- :math:`\Omega_s` grows with :math:`\tau` and every :math:`\omega` lives on the support of
  :math:`\pi_b`, so :math:`V_\tau` is non-decreasing in :math:`\tau`, :math:`V_{1/2} = V^{\pi_b}`
  and :math:`V_\tau \le V^*_{\mathrm{supp}}`, the optimal value of the MDP restricted to the
  support (Kostrikov et al. 2022, Lemma 1), with :math:`V_\tau \to V^*_{\mathrm{supp}}` as
  :math:`\tau \to 1` (:func:`support_optimal`);
- Howard's policy iteration on this MDP is an exact finite solve.

The exact solve
---------------
Start from :math:`V_0 = V^{\pi_b}` (:math:`\pi_b \in \Omega_s`). Repeat: compute
:math:`m = TV_k` exactly (sorting), take the pattern :math:`\omega_{k+1}` of the linear piece at
:math:`m` (:func:`exactrl.expectile.expectile_weights`), so that
:math:`T_{\omega_{k+1}} V_k = T V_k`, and evaluate it,
:math:`V_{k+1} = (I - \gamma P_{\omega_{k+1}})^{-1} r_{\omega_{k+1}}` (a sparse direct solve,
:func:`exactrl.dp.policy_evaluation`). For :math:`\tau > 1/2`,
:math:`T_{\omega_{k+1}}V_k = TV_k \ge T_{\omega_k}V_k = V_k`, hence :math:`V_{k+1} \ge V_k`
(mirror image for :math:`\tau < 1/2`); each state has at most :math:`A + 1` patterns (thresholds
in the sorted atoms), so no pattern repeats and the loop ends after finitely many solves (usually
a handful), when :math:`\|TV - V\|_\infty` is at the requested accuracy. If floating-point ties
ever made a pattern repeat, the solver falls back to the contraction iteration
:math:`V \leftarrow TV` with the MacQueen midpoint shift (as :func:`exactrl.dp.value_iteration`;
valid because :math:`T` is monotone and :math:`T(V+c) = TV + \gamma c`).

The certificate
---------------
For the returned :math:`V` let :math:`\delta = TV - V` (one more exact application of
:math:`T`). Monotonicity and the shift property give the MacQueen bounds
:math:`V + \min\delta/(1-\gamma) \le V_\tau \le V + \max\delta/(1-\gamma)`, so

.. math::

    \|V - V_\tau\|_\infty \le \frac{\|TV - V\|_\infty}{1-\gamma}\ (\texttt{error\_bound}),\qquad
    \|Q - Q_\tau\|_\infty = \gamma\|P(V - V_\tau)\|_\infty
    \le \frac{\gamma\,\|TV - V\|_\infty}{1-\gamma}\ (\texttt{q\_error\_bound}).

Policy extraction (AWR)
-----------------------
Advantage-weighted regression with exact (tabular) maximization of
:math:`\mathbb E_{(s,a)\sim D}[e^{\beta(Q - V)} \log\pi(a|s)]` gives

.. math::

    \pi(a\mid s) \propto \pi_b(a\mid s)\, \min\{e^{\beta(Q(s,a) - V(s))}, \text{clip}\},

the clip being what IQL implementations do (``exp_adv.clamp(max=100)``); :func:`awr_policy`.

What Q means off the support
----------------------------
:math:`Q = r + \gamma P V` is computed on *every* pair from the MDP given. On the true MDP that is
the honest one-step value of an unseen action; on an empirical MDP the unseen rows are whatever
fill the dataset module chose (a zero-reward self-loop), so read Q only on ``extras["support"]``
there. Neither :math:`V` nor the AWR policy depends on off-support Q.

Infeasible actions
------------------
A behaviour policy may put no mass on an infeasible pair (:mod:`exactrl.mdp`; ``pi_b`` is
checked), so the support, the patterns :math:`\omega`, the AWR policy and
:math:`V^*_{\mathrm{supp}}` all live on feasible pairs, and ``Q = mdp.backup(V)`` is
:math:`-\infty` on the infeasible ones (the expectile ignores atoms of zero weight, whatever
their value).

References
----------
I. Kostrikov, A. Nair, S. Levine, "Offline reinforcement learning with implicit Q-learning",
ICLR 2022, Eqs. (5)-(7), Lemma 1, and App. B (τ = 0.7 and β = 3 on MuJoCo locomotion, τ = 0.9
and β = 10 on AntMaze). X. B. Peng et al., "Advantage-weighted regression", 2019.
J. MacQueen, J. Math. Anal. Appl. 14 (1966) (the bounds). M. L. Puterman, *Markov Decision
Processes*, 1994, §6.4 (policy iteration).
"""

from __future__ import annotations

import math
import numbers
import time
from collections.abc import Callable

import numpy as np

from exactrl import dp
from exactrl.errors import InvalidInputError, SolverError
from exactrl.expectile import _mixed_expectile, _pattern_weights, check_level
from exactrl.mdp import TabularMDP, require_discounted
from exactrl.solution import Solution

__all__ = ["awr_policy", "iql", "iql_operator", "support_optimal"]

#: Relative roundoff of one application of an expectile fixed-point map (a backup, a sort and a
#: few cumulative sums over at most 2A atoms): the residual cannot be certified below this times
#: the size of the values.
ROUNDOFF = 64 * np.finfo(np.float64).eps


def iql(
    mdp: TabularMDP,
    pi_b: np.ndarray,
    *,
    tau: float = 0.7,
    beta: float = 3.0,
    weight_clip: float | None = None,
    tol: float = 1e-10,
    max_iter: int = 100_000,
) -> Solution:
    r"""The exact IQL fixed point :math:`V = \mathcal E_\tau\{Q(s,a): a\sim\pi_b\}`, :math:`Q = r +
    \gamma PV`, and its AWR policy.

    Solved by policy iteration over sign patterns (module docstring): a few sparse linear solves,
    each an exact policy evaluation, stopped when :math:`\|TV - V\|_\infty \le (1-\gamma)\,`
    ``tol``; contraction iteration takes over only if a pattern repeats.

    Parameters
    ----------
    mdp : TabularMDP
        With ``gamma < 1``: the true MDP, or an empirical one (then ``pi_b`` is the count-based
        :math:`\hat\pi_b`).
    pi_b : ndarray, shape (S, A)
        Row-stochastic behaviour policy; its support :math:`\pi_b > 0` is the set of pairs the
        expectile sees.
    tau : float
        Expectile level in (0, 1). Default 0.7, the IQL paper's value on MuJoCo locomotion (0.9 on
        AntMaze; the command-line examples use 0.9). 0.5 gives :math:`V^{\pi_b}`; values near 1
        the in-support optimum.
    beta : float
        AWR inverse temperature :math:`\beta \ge 0` (default 3.0, the paper's locomotion value);
        0 returns :math:`\pi_b`.
    weight_clip : float, optional
        Upper clip of the AWR weights :math:`e^{\beta(Q-V)}` (IQL implementations use 100);
        ``None`` for none.
    tol : float
        Required certified bound :math:`\|V - V_\tau\|_\infty \le` ``tol`` (float64 roundoff,
        about :math:`10^{-14}\,\|V\|_\infty/(1-\gamma)`, is accepted where larger).
    max_iter : int
        Most linear solves plus contraction sweeps.

    Returns
    -------
    Solution
        ``algorithm="iql"``; ``V`` (S,); ``Q = r + γPV`` (S, A) on every pair of ``mdp``;
        ``policy`` the AWR policy; ``objective`` :math:`\langle\nu_0, V\rangle`; certificate
        ``residual`` (:math:`\|TV - V\|_\infty`), ``error_bound``, ``q_error_bound``, ``tol``;
        ``iterations`` the linear solves (plus sweeps); extras ``support`` (bool (S, A)),
        ``omega`` (the pattern policy whose value is V), ``tau``, ``beta``, ``linear_solves``,
        ``sweeps``.

    Raises
    ------
    UnsupportedDiscountError
        If ``gamma >= 1``.
    InvalidInputError
        For a bad ``pi_b``, ``tau``, ``beta``, ``weight_clip``, ``tol`` or ``max_iter``.
    SolverError
        If ``max_iter`` is exhausted.

    Examples
    --------
    One state, two actions paying 0 and 1, γ = 0.5, uniform behaviour. At τ = 0.5 the value is
    the behaviour value 0.5/(1-0.5) = 1; at τ = 0.9 the pattern (0.1, 0.9) gives
    V = 0.9/(1-0.5) = 1.8.

    >>> mdp = TabularMDP(P=np.ones((1, 2, 1)), r=[[0.0, 1.0]], gamma=0.5)
    >>> pi_b = np.full((1, 2), 0.5)
    >>> iql(mdp, pi_b, tau=0.5).V, iql(mdp, pi_b, tau=0.9).V
    (array([1.]), array([1.8]))
    >>> solution = iql(mdp, pi_b, tau=0.9, beta=1.0)
    >>> expected = np.exp([0.0, 1.0]) / np.exp([0.0, 1.0]).sum()  # softmax of the advantages
    >>> bool(np.allclose(solution.policy, [expected], rtol=0, atol=1e-9))
    True
    >>> bool(np.allclose(solution.extras["omega"], [[0.1, 0.9]], rtol=0, atol=1e-12))
    True
    """
    start = time.perf_counter()
    require_discounted(mdp.gamma, "iql")
    pi_b = dp._check_policy(mdp, pi_b, "pi_b")
    tau = check_level(tau, "tau")
    beta = check_beta(beta)
    weight_clip = _check_clip(weight_clip)
    tol = dp._check_tol(tol)
    max_iter = dp._check_count("max_iter", max_iter)
    gamma = mdp.gamma
    taus = np.full(pi_b.shape, tau)
    support = pi_b > 0.0

    def operator(V):
        return _mixed_expectile(mdp.backup(V), pi_b, taus)

    # Policy iteration over sign patterns, from omega_0 = pi_b (V_0 = V^{pi_b}).
    omega = pi_b
    V = dp.policy_evaluation(mdp, omega, tol=tol / 2.0)
    solves, seen = 1, set()
    while True:
        Q = mdp.backup(V)
        TV = _mixed_expectile(Q, pi_b, taus)
        residual = float(np.max(np.abs(TV - V)))
        if residual <= target_residual(mdp, V, tol):
            sweeps = 0
            break
        omega = _pattern_weights(Q, pi_b, taus, TV)
        key = np.packbits(support & (Q > TV[:, None])).tobytes()
        if solves >= max_iter:
            raise SolverError(
                f"iql did not reach tol = {tol:g} within max_iter = {max_iter} linear solves: "
                f"the residual is {residual:.3g} (error bound {residual / (1.0 - gamma):.3g}); "
                "raise max_iter (--max-iter) or loosen tol (--tol)"
            )
        if key in seen:
            # A repeated pattern (possible only through floating-point ties): finish with the
            # certified contraction iteration from the current V, on the remaining budget.
            V, residual, sweeps = shifted_fixed_point(
                operator, V, mdp, tol, max_iter - solves, "iql"
            )
            break
        seen.add(key)
        V = dp.policy_evaluation(mdp, omega, tol=tol / 2.0)
        solves += 1

    Q = mdp.backup(V)
    TV = _mixed_expectile(Q, pi_b, taus)
    residual = float(np.max(np.abs(TV - V)))
    omega = _pattern_weights(Q, pi_b, taus, TV)
    certificate = contraction_certificate(residual, gamma, tol)
    return Solution(
        algorithm="iql",
        V=V,
        Q=Q,
        policy=awr_policy(pi_b, Q, V, beta=beta, weight_clip=weight_clip),
        objective=float(mdp.nu0 @ V),
        certificate=certificate,
        solver="numpy",
        status="optimal",
        iterations=solves + sweeps,
        time_s=time.perf_counter() - start,
        extras={
            "support": support,
            "omega": omega,
            "tau": tau,
            "beta": beta,
            "linear_solves": solves,
            "sweeps": sweeps,
        },
    )


def iql_operator(mdp: TabularMDP, pi_b: np.ndarray, V: np.ndarray, *, tau: float) -> np.ndarray:
    r"""One exact application of the IQL map, :math:`(TV)(s) = \mathcal E_\tau\{(r + \gamma
    PV)(s, a) : a \sim \pi_b(\cdot|s)\}`.

    For checks and teaching (plain fixed-point iteration is ``V = iql_operator(mdp, pi_b, V,
    tau=tau)`` repeated).

    Examples
    --------
    >>> mdp = TabularMDP(P=np.ones((1, 2, 1)), r=[[0.0, 1.0]], gamma=0.5)
    >>> iql_operator(mdp, np.full((1, 2), 0.5), np.zeros(1), tau=0.9)
    array([0.9])
    """
    pi_b = dp._check_policy(mdp, pi_b, "pi_b")
    tau = check_level(tau, "tau")
    V = dp._initial_values(mdp, V)
    return _mixed_expectile(mdp.backup(V), pi_b, np.full(pi_b.shape, tau))


def awr_policy(
    pi_b: np.ndarray,
    Q: np.ndarray,
    V: np.ndarray,
    *,
    beta: float,
    weight_clip: float | None = None,
) -> np.ndarray:
    r"""The exact AWR policy :math:`\pi(a|s) \propto \pi_b(a|s)\,\min\{e^{\beta(Q(s,a)-V(s))},
    \text{clip}\}`.

    The maximizer over tabular policies of :math:`\mathbb E_{s}\mathbb E_{a\sim\pi_b}
    [w(s,a)\log\pi(a|s)]`, :math:`w = \min(e^{\beta(Q-V)}, \text{clip})` (Gibbs' inequality):
    :math:`\pi(\cdot|s) \propto \pi_b(\cdot|s)\, w(s, \cdot)`. Zero off the support of
    :math:`\pi_b`. Computed in log space (shifted by the row maximum) so that large
    :math:`\beta` does not overflow.

    Parameters
    ----------
    pi_b : ndarray, shape (S, A)
    Q : ndarray, shape (S, A)
        Finite on the support of ``pi_b`` (other entries are ignored).
    V : ndarray, shape (S,)
    beta : float
        Inverse temperature, ``>= 0``.
    weight_clip : float, optional
        Positive upper clip of the weights.

    Returns
    -------
    ndarray, shape (S, A)

    Examples
    --------
    Advantages (0, 1, 2), uniform behaviour, β = 1: weights (1, e, e²); clipped at 2: (1, 2, 2).

    >>> pi_b, Q, V = np.full((1, 3), 1 / 3), np.array([[0.0, 1.0, 2.0]]), np.zeros(1)
    >>> weights = np.exp([0.0, 1.0, 2.0])
    >>> bool(np.allclose(awr_policy(pi_b, Q, V, beta=1.0), [weights / weights.sum()], atol=1e-12))
    True
    >>> awr_policy(pi_b, Q, V, beta=1.0, weight_clip=2.0)
    array([[0.2, 0.4, 0.4]])
    """
    beta = check_beta(beta)
    weight_clip = _check_clip(weight_clip)
    pi_b = np.asarray(pi_b, dtype=np.float64)
    Q = np.asarray(Q, dtype=np.float64)
    V = np.asarray(V, dtype=np.float64)
    if Q.shape != pi_b.shape or V.shape != pi_b.shape[:1]:
        raise InvalidInputError(
            f"awr_policy needs pi_b and Q of one shape (S, A) and V of shape (S,); got "
            f"{pi_b.shape}, {Q.shape} and {V.shape}"
        )
    support = pi_b > 0.0
    if beta == 0.0:
        return pi_b / pi_b.sum(axis=1, keepdims=True)
    # log pi_b + log w on the support, -inf elsewhere (off-support Q is never read).
    log_weight = beta * (np.where(support, Q, 0.0) - V[:, None])
    if weight_clip is not None:
        log_weight = np.minimum(log_weight, math.log(weight_clip))
    logits = np.where(support, np.log(np.where(support, pi_b, 1.0)) + log_weight, -np.inf)
    logits -= logits.max(axis=1, keepdims=True)
    policy = np.exp(logits)
    return policy / policy.sum(axis=1, keepdims=True)


def support_optimal(mdp: TabularMDP, pi_b: np.ndarray, *, tol: float = 1e-10) -> Solution:
    r"""The optimal value of the MDP restricted to the support of :math:`\pi_b` (IQL's τ → 1).

    .. math::

        V^*_{\mathrm{supp}}(s) = \max_{a:\,\pi_b(a|s) > 0} Q^*_{\mathrm{supp}}(s, a),\qquad
        Q^*_{\mathrm{supp}} = r + \gamma P V^*_{\mathrm{supp}} .

    Computed by :func:`exactrl.dp.policy_iteration` on a copy of the MDP whose unsupported
    actions duplicate the first supported one (so the maximum runs over the support only).
    ``Q`` is :math:`r + \gamma P V^*_{\mathrm{supp}}` on every pair of ``mdp`` (on the support it
    is :math:`Q^*_{\mathrm{supp}}`); ``policy`` is greedy over the support. This is the right-hand
    side of Kostrikov et al.'s Lemma 1 and of EIQL's Theorem 4.1.

    Examples
    --------
    >>> mdp = TabularMDP(P=np.ones((1, 2, 1)), r=[[0.5, 1.0]], gamma=0.5)
    >>> support_optimal(mdp, np.array([[1.0, 0.0]])).V, support_optimal(mdp, np.full((1, 2), 0.5)).V
    (array([1.]), array([2.]))
    """
    require_discounted(mdp.gamma, "support_optimal")
    pi_b = dp._check_policy(mdp, pi_b, "pi_b")
    S, A = mdp.num_states, mdp.num_actions
    support = pi_b > 0.0
    first = np.argmax(support, axis=1)
    source = np.where(support, np.arange(A)[None, :], first[:, None])  # (S, A) action copied
    rows = (np.arange(S)[:, None] * A + source).ravel()
    restricted = mdp.replace(P=mdp.P[rows], r=mdp.r[np.arange(S)[:, None], source], R=None)
    solution = dp.policy_iteration(restricted, tol=tol)
    Q = mdp.backup(solution.V)
    greedy = dp.greedy_policy(np.where(support, Q, -np.inf))
    return Solution(
        algorithm="support-optimal",
        V=solution.V,
        Q=Q,
        policy=greedy,
        objective=float(mdp.nu0 @ solution.V),
        certificate=solution.certificate,
        solver=solution.solver,
        status=solution.status,
        iterations=solution.iterations,
        time_s=solution.time_s,
        extras={"support": support},
    )


# --------------------------------------------------------------------------------------------
# shared by iql and eiql
# --------------------------------------------------------------------------------------------


def target_residual(mdp: TabularMDP, V: np.ndarray, tol: float) -> float:
    """The residual ``||TV - V||`` to stop at: (1-γ) tol, or float64 roundoff where larger."""
    scale = float(np.max(np.abs(mdp.finite_r), initial=0.0)) + float(np.max(np.abs(V), initial=0.0))
    return max((1.0 - mdp.gamma) * tol, ROUNDOFF * scale)


def contraction_certificate(residual: float, gamma: float, tol: float) -> dict[str, float]:
    """residual, error_bound = residual/(1-γ) on V, q_error_bound = γ residual/(1-γ) on Q, tol."""
    return {
        "residual": residual,
        "error_bound": residual / (1.0 - gamma),
        "q_error_bound": gamma * residual / (1.0 - gamma),
        "tol": tol,
    }


def shifted_fixed_point(
    operator: Callable[[np.ndarray], np.ndarray],
    V: np.ndarray,
    mdp: TabularMDP,
    tol: float,
    max_iter: int,
    name: str,
) -> tuple[np.ndarray, float, int]:
    r"""Iterate a monotone, shift-equivariant :math:`\gamma`-contraction with the midpoint shift.

    With :math:`\delta = TV - V` the MacQueen bounds hold for any such map, and
    :math:`W = V + \frac{\max\delta + \min\delta}{2(1-\gamma)}` has
    :math:`\|TW - W\|_\infty = \operatorname{sp}(\delta)/2` (as in
    :func:`exactrl.dp.value_iteration`).
    Returns ``(W, ||TW - W||, sweeps)`` once the residual meets :func:`target_residual`.
    """
    gamma = mdp.gamma
    residual = math.inf
    for sweep in range(1, max_iter + 1):
        TV = operator(V)
        delta = TV - V
        high, low = float(delta.max()), float(delta.min())
        c = (high + low) / (2.0 * (1.0 - gamma))
        W = V + c
        if (high - low) / 2.0 <= target_residual(mdp, W, tol):
            residual = float(np.max(np.abs(operator(W) - W)))
            if residual <= target_residual(mdp, W, tol):
                return W, residual, sweep
        V = TV + gamma * c  # = T(W) by the shift property
        residual = (high - low) / 2.0
    raise SolverError(
        f"{name} did not reach tol = {tol:g} within max_iter = {max_iter} sweeps: the residual "
        f"is {residual:.3g} (error bound {residual / (1.0 - gamma):.3g}); raise max_iter "
        "(--max-iter) or loosen tol (--tol)"
    )


def check_beta(beta, name: str = "beta") -> float:
    """An inverse temperature: a finite number >= 0."""
    if isinstance(beta, bool) or not isinstance(beta, numbers.Real) or not (0.0 <= beta < math.inf):
        raise InvalidInputError(
            f"{name} must be a finite number >= 0 (an inverse temperature, e.g. 3.0); got "
            f"{name} = {beta!r}"
        )
    return float(beta)


def _check_clip(weight_clip) -> float | None:
    if weight_clip is None:
        return None
    if (
        isinstance(weight_clip, bool)
        or not isinstance(weight_clip, numbers.Real)
        or not (0.0 < weight_clip < math.inf)
    ):
        raise InvalidInputError(
            "weight_clip must be None or a positive finite number (IQL implementations use 100); "
            f"got weight_clip = {weight_clip!r}"
        )
    return float(weight_clip)
