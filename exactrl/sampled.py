r"""Sampled (stochastic) Q-REPS and REPS, checked against the exact duals of :mod:`exactrl.qreps`
and :mod:`exactrl.reps`.

The exact objectives need the kernel :math:`P`; these versions see only a batch of transitions
:math:`\xi_n = (s_n, a_n, r_n, s'_n)`, :math:`(s_n, a_n) \sim p_0`, :math:`s'_n \sim P(\cdot\mid
s_n, a_n)` (:func:`exactrl.sampling.sample_transitions`). Notation as in ``DESIGN.md``:
:math:`Q_\theta = \phi\theta`, :math:`V_\theta(s) = \frac1\alpha \log \sum_a \pi_0(a\mid s)
e^{\alpha Q_\theta(s,a)}`, :math:`\pi_\theta(a\mid s) = \pi_0(a\mid s) e^{\alpha(Q_\theta(s,a) -
V_\theta(s))}`.

The empirical logistic Bellman error
------------------------------------
With the sampled Bellman error :math:`\hat\Delta_\theta(\xi) = r + \gamma V_\theta(s') -
Q_\theta(s, a)`,

.. math::

    \hat{\mathcal G}(\theta) = \frac1\eta \log \frac1N \sum_{n=1}^N e^{\eta\hat\Delta_\theta(\xi_n)}
        + (1-\gamma)\langle \nu_0, V_\theta\rangle ,

(Bas-Serrano et al. 2021, Eq. (9); the :math:`(1-\gamma)\langle\nu_0, V_\theta\rangle` term uses
the **true** :math:`\nu_0`, it is known and needs no samples). Its gradient, with the softmax
weights :math:`z_n \propto e^{\eta\hat\Delta_n}`, is

.. math::

    \nabla\hat{\mathcal G} = \phi^\top u, \qquad
    u(s, a) = \Big[\gamma \sum_n z_n 1\{s'_n = s\} + (1-\gamma)\nu_0(s)\Big]\pi_\theta(a\mid s)
              - \sum_n z_n 1\{(s_n, a_n) = (s, a)\},

a flow residual: "mass arriving in s, spread by :math:`\pi_\theta`" minus "mass reweighted at
(s, a)". :math:`\hat{\mathcal G}` depends on the batch only through the counts of the distinct
:math:`(s, a, s', r)`, so the minimizer aggregates them once (exactly the same function, cheaper).

The bias on stochastic transitions
----------------------------------
As :math:`N\to\infty`, :math:`\hat{\mathcal G}` converges to the *population* empirical LBE

.. math::

    \bar{\mathcal G}(\theta) = \frac1\eta \log \sum_{s,a} p_0(s,a) \sum_{s'} P(s'\mid s,a)
        e^{\eta\hat\Delta_\theta(s,a,s')} + (1-\gamma)\langle\nu_0, V_\theta\rangle ,

not to :math:`\mathcal G`. By Jensen's inequality over :math:`s'`,
:math:`\sum_{s'} P e^{\eta\hat\Delta} \ge e^{\eta \sum_{s'} P\hat\Delta} = e^{\eta\Delta}`, so
:math:`\bar{\mathcal G} \ge \mathcal G` pointwise, with equality for every θ exactly when the
transitions of the supported pairs are deterministic. The minimizer :math:`\bar\theta` of
:math:`\bar{\mathcal G}` therefore differs from :math:`\theta^*` on stochastic MDPs; sampled
minimizers converge (at the rate :math:`N^{-1/2}`) to :math:`\bar\theta`. :func:`lbe_bias`
measures the gap. For small η the gap is :math:`O(\eta\,\mathrm{Var}_{s'}[\gamma V])`
(second-order expansion of the log-mean-exp), the reason the paper asks for small η.

MinMax-Q-REPS
-------------
:math:`\hat{\mathcal G}(\theta) = \max_{z\in\Delta_N} S(\theta, z)` with

.. math::

    S(\theta, z) = \sum_n z(n)\Big(\hat\Delta_\theta(\xi_n) - \frac1\eta\log(N z(n))\Big)
        + (1-\gamma)\langle\nu_0, V_\theta\rangle

(the maximizer is :math:`z \propto e^{\eta\hat\Delta}`). Algorithm 1 of the validation paper runs
stochastic gradient descent on θ with the unbiased estimate :math:`\hat g = \gamma\phi(X', A') -
\phi(X, A) + (1-\gamma)\phi(\bar X, \bar A)` (:math:`I\sim z`, :math:`\bar X\sim\nu_0`,
:math:`A'\sim\pi_\theta(\cdot\mid X')`, :math:`\bar A \sim\pi_\theta(\cdot\mid\bar X)`; a minibatch
of such draws is averaged) against an exponentiated-gradient ascent on z,
:math:`z \leftarrow z e^{\beta' h}/\cdot` with :math:`h = \nabla_z S = \hat\Delta -
\frac1\eta(\log(Nz) + 1)` (the constant drops in the normalization), or the best response
:math:`z \propto e^{\eta\hat\Delta}`; the averaged θ is returned.

Sample-based REPS
-----------------
With :math:`V_\theta = \psi\theta` and :math:`\hat\delta_\theta(\xi) = r + \gamma V_\theta(s') -
V_\theta(s)`, the empirical REPS dual :math:`\hat g(\theta) = \frac1\eta \log\frac1N\sum_n
e^{\eta\hat\delta_n} + (1-\gamma)\langle\nu_0, V_\theta\rangle` (exact :math:`\nu_0` term,
the same Jensen bias on stochastic transitions) is minimized by L-BFGS; the policy is the
maximizer of the weighted log-likelihood :math:`\sum_n w_n \log\pi(a_n\mid s_n)`, :math:`w_n
\propto e^{\eta\hat\delta_n}` (validation paper §IV-C). For a tabular softmax policy that
maximizer is in closed form — :math:`\pi(a\mid s) = \sum_{n: (s_n,a_n)=(s,a)} w_n /
\sum_{n: s_n = s} w_n` (the maximum-likelihood estimate of a categorical distribution with
weights) — so no gradient fit is needed: it is the exact maximizer, and a gradient fit can only
approach it. States without samples keep the previous policy (the likelihood does not depend on
them); pairs without samples get probability zero, as the maximizer demands.

References
----------
J. Bas-Serrano, S. Curi, A. Krause, G. Neu, "Logistic Q-learning", AISTATS 2021, §4-5, Alg. 1.
"Validating logistic Q-learning" (``papers/validating-logistic-q-learning.txt``), §III, §IV-C/D.
J. Peters, K. Mülling, Y. Altün, "Relative entropy policy search", AAAI 2010.
"""

from __future__ import annotations

import dataclasses
import math
import numbers
import time
from collections.abc import Mapping

import numpy as np
import scipy.sparse as sp
from scipy.special import logsumexp

from exactrl import dp
from exactrl._duals import (
    check_log_distribution,
    check_log_policy,
    check_policy0,
    check_reference_support,
    default_log_pi0,
    gauge_direction,
    minimize_dual,
    policy_from_log,
    row_log_softmax,
    safe_log,
)
from exactrl.errors import InvalidInputError
from exactrl.features import check_phi, check_psi, tabular_state, tabular_state_action
from exactrl.mdp import TabularMDP, require_discounted
from exactrl.sampling import Transitions, _lookup, check_transitions, sample_transitions
from exactrl.solution import Solution

__all__ = [
    "LBEBias",
    "SampledStep",
    "distance_to_exact",
    "empirical_lbe",
    "empirical_qreps_step",
    "empirical_reps_dual",
    "lbe_bias",
    "minmax_qreps",
    "minmax_qreps_step",
    "population_empirical_lbe",
    "population_empirical_qreps_step",
    "sampled_reps",
    "sampled_reps_step",
]

SAMPLERS = ("eg", "br")


# --------------------------------------------------------------------------------------------
# results
# --------------------------------------------------------------------------------------------


@dataclasses.dataclass(frozen=True, eq=False)
class SampledStep:
    """One step of a sampled algorithm (the sampled counterpart of ``exactrl._duals.DualStep``).

    Attributes
    ----------
    theta : ndarray, shape (m,)
        The parameters (as minimized: compare them up to the gauge, see :func:`distance_to_exact`).
    Q : ndarray, shape (S, A)
        :math:`\\phi\\theta` for Q-REPS; for REPS the empirical backup
        :math:`\\overline{r + \\gamma V(s')}` at each sampled pair, −inf at pairs without one.
    V : ndarray, shape (S,)
    p : ndarray, shape (S, A)
        The reweighted sample distribution :math:`\\sum_n z_n 1\\{(s_n, a_n) = (s, a)\\}` (the
        sampled :math:`p^* \\propto p_0 e^{\\eta\\Delta}`).
    policy : ndarray, shape (S, A)
        :math:`\\pi_\\theta` for Q-REPS, the weighted-NLL fit for REPS.
    weights : ndarray, shape (K,)
        The weights :math:`z` over the data items (the N transitions, or the distinct ones for
        the L-BFGS minimizers, or the (s, a, s') triples of the population objective).
    objective : float
        The minimized objective (:math:`\\hat{\\mathcal G}`, :math:`\\bar{\\mathcal G}` or the
        empirical REPS dual) at ``theta``.
    certificate : Mapping[str, float]
        ``gradient_inf`` (sup norm of the objective's gradient at ``theta``) and counts.
    iterations : int
    eta : float
    """

    theta: np.ndarray
    Q: np.ndarray
    V: np.ndarray
    p: np.ndarray
    policy: np.ndarray
    weights: np.ndarray
    objective: float
    certificate: Mapping[str, float]
    iterations: int
    eta: float

    def __post_init__(self) -> None:
        for name in ("theta", "Q", "V", "p", "policy", "weights"):
            array = np.array(getattr(self, name), dtype=np.float64)
            array.flags.writeable = False
            object.__setattr__(self, name, array)
        certificate = {k: float(v) for k, v in self.certificate.items()}
        object.__setattr__(self, "certificate", certificate)
        object.__setattr__(self, "objective", float(self.objective))
        object.__setattr__(self, "eta", float(self.eta))


@dataclasses.dataclass(frozen=True)
class LBEBias:
    """The bias of the empirical LBE on one MDP (see :func:`lbe_bias`).

    Attributes
    ----------
    G_at_exact : float
        :math:`\\mathcal G(\\theta^*) = \\min\\mathcal G`.
    G_at_population : float
        :math:`\\mathcal G(\\bar\\theta)` at the population-ELBE minimizer, :math:`\\ge` the above.
    population_at_exact : float
        :math:`\\bar{\\mathcal G}(\\theta^*) \\ge \\mathcal G(\\theta^*)` (Jensen).
    population_min : float
        :math:`\\bar{\\mathcal G}(\\bar\\theta) \\ge \\mathcal G(\\bar\\theta)`.
    Q_distance : float
        :func:`distance_to_exact` between :math:`Q_{\\bar\\theta}` and :math:`Q_{\\theta^*}` on the
        support of :math:`p_0`.
    policy_distance : float
        :math:`\\max |\\pi_{\\bar\\theta} - \\pi_{\\theta^*}|` on the states of the support.
    """

    G_at_exact: float
    G_at_population: float
    population_at_exact: float
    population_min: float
    Q_distance: float
    policy_distance: float


# --------------------------------------------------------------------------------------------
# checks and shared pieces
# --------------------------------------------------------------------------------------------


def _check_positive(name: str, value) -> float:
    if isinstance(value, bool) or not isinstance(value, numbers.Real):
        raise InvalidInputError(f"{name} must be a positive number; got {name} = {value!r}")
    value = float(value)
    if not (0.0 < value < math.inf):
        raise InvalidInputError(f"{name} must be a positive finite number; got {name} = {value:g}")
    return value


def _check_count(name: str, value, minimum: int = 1) -> int:
    if isinstance(value, bool) or not isinstance(value, numbers.Integral) or value < minimum:
        raise InvalidInputError(f"{name} must be an integer >= {minimum}; got {name} = {value!r}")
    return int(value)


def _check_rng(rng) -> np.random.Generator:
    if not isinstance(rng, np.random.Generator):
        raise InvalidInputError(
            f"rng must be a numpy.random.Generator (np.random.default_rng(seed)); got {rng!r}"
        )
    return rng


def _log_pi0(log_pi0, mdp: TabularMDP) -> np.ndarray:
    S, A = mdp.num_states, mdp.num_actions
    if log_pi0 is None:
        return default_log_pi0(mdp)  # uniform over the feasible actions
    log_pi0 = check_log_policy("log_pi0", log_pi0, S, A)
    check_reference_support(mdp, log_pi0, "log_pi0")
    return log_pi0


def _phi(phi, mdp: TabularMDP):
    S, A = mdp.num_states, mdp.num_actions
    return tabular_state_action(S, A) if phi is None else check_phi(phi, mdp)


def _psi(psi, mdp: TabularMDP):
    return tabular_state(mdp.num_states) if psi is None else check_psi(psi, mdp)


def _num_features(matrix) -> int:
    return int(matrix.shape[1])


def _theta0(theta0, m: int) -> np.ndarray:
    if theta0 is None:
        return np.zeros(m)
    theta0 = np.array(theta0, dtype=np.float64)
    if theta0.shape != (m,) or not np.all(np.isfinite(theta0)):
        raise InvalidInputError(
            f"theta0 must be a finite array of shape (m,) = ({m},); got shape {theta0.shape}"
        )
    return theta0


def _soft(Q: np.ndarray, log_pi0: np.ndarray, alpha: float) -> tuple[np.ndarray, np.ndarray]:
    r""":math:`V_\theta` (S,) and :math:`\log\pi_\theta` (S, A) of ``Q`` under the prior."""
    lse, log_policy = row_log_softmax(log_pi0 + alpha * Q)  # accurate for any alpha
    return lse / alpha, log_policy


@dataclasses.dataclass(frozen=True, eq=False)
class _Data:
    """Weighted transitions: flat pair index, next state, reward, weight (summing to 1)."""

    pair: np.ndarray
    s_next: np.ndarray
    r: np.ndarray
    weight: np.ndarray


def _aggregate(batch: Transitions, A: int) -> _Data:
    """The distinct (s, a, s', r) of a batch with their frequencies (the ELBE is unchanged)."""
    pair = batch.s * A + batch.a
    keys = np.column_stack([pair.astype(np.float64), batch.s_next.astype(np.float64), batch.r])
    unique, counts = np.unique(keys, axis=0, return_counts=True)
    return _Data(
        pair=unique[:, 0].astype(np.int64),
        s_next=unique[:, 1].astype(np.int64),
        r=unique[:, 2].copy(),
        weight=counts / len(batch),
    )


def _population(mdp: TabularMDP, p0: np.ndarray) -> _Data:
    """Every (s, a, s') with :math:`p_0(s,a) P(s'\\mid s,a) > 0`, weighted by that product."""
    P = mdp.P
    S = mdp.num_states
    rows = np.repeat(np.arange(P.shape[0]), np.diff(P.indptr))
    weight = p0.ravel()[rows] * P.data
    keep = weight > 0.0
    rows, cols = rows[keep], P.indices[keep]
    r = mdp.r.ravel()[rows] if mdp.R is None else _lookup(mdp.R, rows, cols, S)
    return _Data(pair=rows, s_next=cols.astype(np.int64), r=r, weight=weight[keep])


def _lbe_parts(theta, data: _Data, mdp: TabularMDP, phi, log_pi0, eta, alpha):
    """Value, gradient, Q, V, log-policy and softmax weights of the (population) ELBE."""
    S, A, gamma = mdp.num_states, mdp.num_actions, mdp.gamma
    Q = np.asarray(phi @ theta).reshape(S, A)
    V, log_policy = _soft(Q, log_pi0, alpha)
    delta = data.r + gamma * V[data.s_next] - Q.ravel()[data.pair]
    x = eta * delta + np.log(data.weight)
    L = logsumexp(x)
    z = np.exp(x - L)
    value = L / eta + (1.0 - gamma) * float(mdp.nu0 @ V)
    arriving = gamma * np.bincount(data.s_next, weights=z, minlength=S) + (1.0 - gamma) * mdp.nu0
    u = arriving[:, None] * np.exp(log_policy)
    u -= np.bincount(data.pair, weights=z, minlength=S * A).reshape(S, A)
    grad = np.asarray(phi.T @ u.ravel()).ravel()
    return value, grad, Q, V, log_policy, z


def _p0_from(mdp: TabularMDP, log_p0, log_pi0) -> np.ndarray:
    """:math:`p_0`: ``exp(log_p0)``, or the occupancy measure of :math:`\\pi_0` by default."""
    S, A = mdp.num_states, mdp.num_actions
    if log_p0 is None:
        return dp.occupancy_measure(mdp, np.exp(log_pi0))
    log_p0 = check_log_distribution("log_p0", log_p0, (S, A))
    check_reference_support(mdp, log_p0, "log_p0")
    return np.exp(log_p0)


# --------------------------------------------------------------------------------------------
# gauge-free distance
# --------------------------------------------------------------------------------------------


def distance_to_exact(Q_sampled, Q_exact, support) -> float:
    r"""The sup distance of two value tables on the supported entries, up to the gauge.

    The duals are flat along :math:`Q + c` (and :math:`V + c`), so the distance is taken in the
    quotient by constants, the smallest sup distance over all shifts:

    .. math::

        \operatorname{dist}(Q_s, Q_e) = \min_{c\in\mathbb R}
            \max_{(s,a)\in\text{support}} |Q_s(s,a) - Q_e(s,a) - c|
        = \tfrac12\Big(\max_{\text{support}} D - \min_{\text{support}} D\Big),
        \quad D = Q_s - Q_e .

    It does not depend on how either side fixed its gauge, and it is at most the distance after
    any particular convention (e.g. subtracting p0-weighted means, which can give up to twice it).

    Parameters
    ----------
    Q_sampled, Q_exact : array_like, one shape (``(S, A)`` for Q, ``(S,)`` for V)
    support : array_like of bool or of nonnegative weights, the same shape
        The entries compared: those that are True, or positive (pass ``p0``).

    Returns
    -------
    float
        ``inf`` if a supported entry of either table is not finite; 0 for an empty support.

    Examples
    --------
    >>> distance_to_exact([[1.0, 2.0]], [[11.0, 12.0]], [[True, True]])  # a pure shift
    0.0
    >>> distance_to_exact([[1.0, 2.0, 9.0]], [[0.0, 0.0, 0.0]], [[0.3, 0.7, 0.0]])
    0.5
    """
    Q_sampled = np.asarray(Q_sampled, dtype=np.float64)
    Q_exact = np.asarray(Q_exact, dtype=np.float64)
    support = np.asarray(support)
    if Q_sampled.shape != Q_exact.shape or support.shape != Q_exact.shape:
        raise InvalidInputError(
            "Q_sampled, Q_exact and support must have one shape; got "
            f"{Q_sampled.shape}, {Q_exact.shape} and {support.shape}"
        )
    mask = support.astype(bool) if support.dtype == bool else support > 0
    if not mask.any():
        return 0.0
    difference = Q_sampled[mask] - Q_exact[mask]
    if not np.all(np.isfinite(difference)):
        return math.inf
    return 0.5 * float(difference.max() - difference.min())


# --------------------------------------------------------------------------------------------
# the empirical LBE and its population limit
# --------------------------------------------------------------------------------------------


def empirical_lbe(
    theta: np.ndarray,
    batch: Transitions,
    mdp: TabularMDP,
    *,
    phi,
    log_pi0: np.ndarray,
    eta: float,
    alpha: float,
) -> tuple[float, np.ndarray]:
    r"""The empirical logistic Bellman error :math:`\hat{\mathcal G}(\theta)` and its gradient.

    .. math::

        \hat{\mathcal G}(\theta) = \frac1\eta\log\frac1N\sum_{n=1}^N
            e^{\eta(r_n + \gamma V_\theta(s'_n) - Q_\theta(s_n,a_n))}
            + (1-\gamma)\langle\nu_0, V_\theta\rangle

    (module docstring for the gradient). Convex in θ.

    Parameters
    ----------
    theta : ndarray, shape (m,)
    batch : Transitions
        N transitions of ``mdp``.
    mdp : TabularMDP
        Supplies γ, ν0 and the sizes only (never P).
    phi : array_like or sparse, shape (S*A, m)
    log_pi0 : ndarray, shape (S, A)
        Log of the prior policy (−inf where it is zero).
    eta, alpha : float
        The two temperatures, positive.

    Returns
    -------
    (float, ndarray of shape (m,))

    Examples
    --------
    One state, one action, reward 1, γ = 0.5: :math:`\hat\Delta = 1 + 0.5\theta - \theta` and
    :math:`\hat{\mathcal G} = 1 - 0.5\theta + 0.5\theta = 1` for every θ.

    >>> import numpy as np
    >>> from exactrl import TabularMDP
    >>> mdp = TabularMDP(P=np.ones((1, 1, 1)), r=[[1.0]], gamma=0.5)
    >>> batch = Transitions(s=[0], a=[0], r=[1.0], s_next=[0], done=[False])
    >>> value, grad = empirical_lbe(np.array([3.0]), batch, mdp, phi=np.eye(1),
    ...                             log_pi0=np.zeros((1, 1)), eta=1.0, alpha=1.0)
    >>> round(value, 12), bool(np.abs(grad).max() < 1e-12)
    (1.0, True)
    """
    batch = check_transitions(batch, mdp)
    phi = _phi(phi, mdp)
    log_pi0 = _log_pi0(log_pi0, mdp)
    eta, alpha = _check_positive("eta", eta), _check_positive("alpha", alpha)
    theta = _theta0(theta, _num_features(phi))
    data = _aggregate(batch, mdp.num_actions)
    value, grad, *_ = _lbe_parts(theta, data, mdp, phi, log_pi0, eta, alpha)
    return float(value), grad


def population_empirical_lbe(
    theta: np.ndarray,
    mdp: TabularMDP,
    *,
    phi,
    log_p0: np.ndarray,
    log_pi0: np.ndarray,
    eta: float,
    alpha: float,
) -> tuple[float, np.ndarray]:
    r"""The :math:`N\to\infty` limit of the empirical LBE, exactly, and its gradient.

    .. math::

        \bar{\mathcal G}(\theta) = \frac1\eta\log\sum_{s,a}p_0(s,a)\sum_{s'}P(s'\mid s,a)
            e^{\eta(R(s,a,s') + \gamma V_\theta(s') - Q_\theta(s,a))}
            + (1-\gamma)\langle\nu_0, V_\theta\rangle \;\ge\; \mathcal G(\theta),

    with :math:`R(s,a,s') = r(s,a)` when the MDP keeps no ``R``. Equality for all θ when the
    supported transitions are deterministic.

    Parameters
    ----------
    theta : ndarray, shape (m,)
    mdp : TabularMDP
    phi : array_like or sparse, shape (S*A, m)
    log_p0, log_pi0 : ndarray, shape (S, A)
        Logs of the sampling distribution (sums to 1) and of the prior policy.
    eta, alpha : float

    Returns
    -------
    (float, ndarray of shape (m,))

    Examples
    --------
    A coin flip between two absorbing states paying 0 and 2 from state 0 (γ = 0.5, θ = 0):
    :math:`\mathcal G = \Delta(0) = 1` but :math:`\bar{\mathcal G} = \log\frac{1 + e^2}{2}`.

    >>> import numpy as np
    >>> from exactrl import TabularMDP
    >>> P = np.zeros((3, 1, 3)); P[0, 0, 1:] = 0.5; P[1, 0, 1] = P[2, 0, 2] = 1.0
    >>> R = np.zeros((3, 1, 3)); R[0, 0, 2] = 2.0
    >>> mdp = TabularMDP(P=P, R=R, gamma=0.5, nu0=[1.0, 0.0, 0.0])
    >>> log_p0 = np.log([[1.0], [1e-300], [1e-300]]); log_p0 -= np.log(np.exp(log_p0).sum())
    >>> value, _ = population_empirical_lbe(np.zeros(3), mdp, phi=np.eye(3), log_p0=log_p0,
    ...                                     log_pi0=np.zeros((3, 1)), eta=1.0, alpha=1.0)
    >>> bool(abs(value - np.log((1 + np.e**2) / 2)) < 1e-12)
    True
    """
    phi = _phi(phi, mdp)
    log_pi0 = _log_pi0(log_pi0, mdp)
    eta, alpha = _check_positive("eta", eta), _check_positive("alpha", alpha)
    theta = _theta0(theta, _num_features(phi))
    data = _population(mdp, _p0_from(mdp, log_p0, log_pi0))
    value, grad, *_ = _lbe_parts(theta, data, mdp, phi, log_pi0, eta, alpha)
    return float(value), grad


def _gauge_shift(theta, direction, log_term: float, gamma: float) -> np.ndarray:
    r"""Shift θ along the constant direction so that the log-partition term is zero.

    Q (or V) + c moves every sampled Bellman error by :math:`-(1-\gamma)c`, hence the log term
    by :math:`-(1-\gamma)c` and the ν0 term by :math:`+(1-\gamma)c`; :math:`c = \ell/(1-\gamma)`
    makes the log term :math:`\ell` zero (the convention of :mod:`exactrl._duals`), so that
    :math:`\hat{\mathcal G}^* = (1-\gamma)\langle\nu_0, V\rangle`. No-op when the features do
    not span the constants.
    """
    if direction is None:
        return theta
    return theta + log_term / (1.0 - gamma) * direction


#: Problems with at most this many parameters get Newton polishing after L-BFGS (dense Hessian).
NEWTON_MAX_PARAMETERS = 2000
#: Eigenvalues of the Hessian below this fraction of the largest are treated as the gauge (zero).
_NEWTON_RCOND = 1e-11


def _dense(matrix) -> np.ndarray:
    return matrix.toarray() if sp.issparse(matrix) else np.asarray(matrix, dtype=np.float64)


def _lbe_hessian(theta, data: _Data, mdp: TabularMDP, phi, log_pi0, eta, alpha) -> np.ndarray:
    r"""The Hessian of the (population) ELBE in θ, :math:`\phi^\top H \phi` with

    .. math::

        H = \eta D^\top(\operatorname{diag} z - z z^\top) D
            + \alpha \sum_s c(s)\,(\operatorname{diag}\pi_s - \pi_s\pi_s^\top),

    :math:`D_j = \gamma\,\partial V(s'_j)/\partial Q - e_{(s_j, a_j)}` (row j: γπ(·|s'_j) at
    the pairs of :math:`s'_j`, −1 at the pair of j), :math:`c = \gamma\sum_j z_j e_{s'_j} +
    (1-\gamma)\nu_0` (the mass that reaches each soft maximum) and :math:`\pi_s` the block of
    :math:`\pi_\theta` at state s.
    """
    S, A, gamma = mdp.num_states, mdp.num_actions, mdp.gamma
    _, _, _, _, log_policy, z = _lbe_parts(theta, data, mdp, phi, log_pi0, eta, alpha)
    policy = np.exp(log_policy)
    K = data.pair.size
    rows = np.repeat(np.arange(K), A)
    cols = (data.s_next[:, None] * A + np.arange(A)[None, :]).ravel()
    D = sp.csr_matrix((gamma * policy[data.s_next].ravel(), (rows, cols)), shape=(K, S * A))
    D = D - sp.csr_matrix((np.ones(K), (np.arange(K), data.pair)), shape=(K, S * A))
    Dz = np.asarray(D.T @ z).ravel()
    H = eta * (_dense(D.T @ sp.diags(z) @ D) - np.outer(Dz, Dz))
    arriving = gamma * np.bincount(data.s_next, weights=z, minlength=S) + (1.0 - gamma) * mdp.nu0
    blocks = (
        alpha
        * arriving[:, None, None]
        * (np.einsum("sa,ab->sab", policy, np.eye(A)) - np.einsum("sa,sb->sab", policy, policy))
    )
    index = np.arange(S)[:, None] * A + np.arange(A)[None, :]
    H[index[:, :, None], index[:, None, :]] += blocks
    Phi = _dense(phi)
    return Phi.T @ H @ Phi


def _newton_polish(theta, fun, hessian, steps: int = 8) -> np.ndarray:
    """A few damped Newton steps (pseudo-inverse: the gauge direction is left alone).

    The duals are badly conditioned (rarely visited pairs give Hessian eigenvalues of 1e-6 and
    below), so an L-BFGS gradient of 1e-9 can still mean errors of 1e-3 in Q; Newton with the
    exact Hessian removes them. A step is kept only if the gradient's sup norm decreases.
    """
    _, grad = fun(theta)
    best = float(np.max(np.abs(grad), initial=0.0))
    for _ in range(steps):
        if best <= 1e-14:
            break
        w, U = np.linalg.eigh(hessian(theta))
        keep = w > _NEWTON_RCOND * max(float(w.max(initial=0.0)), 1e-300)
        step = U[:, keep] @ ((U[:, keep].T @ grad) / w[keep])
        improved = False
        for scale in (1.0, 0.5, 0.25, 0.125):
            candidate = theta - scale * step
            c_value, c_grad = fun(candidate)
            c_norm = float(np.max(np.abs(c_grad), initial=0.0))
            if np.isfinite(c_value) and c_norm < best:
                theta, grad, best, improved = candidate, c_grad, c_norm, True
                break
        if not improved:
            break
    return theta


def _minimize_lbe(data, mdp, phi, log_pi0, eta, alpha, theta0, tol, max_iter, extra):
    def fun(theta):
        value, grad, *_ = _lbe_parts(theta, data, mdp, phi, log_pi0, eta, alpha)
        return value, grad

    theta, result = minimize_dual(fun, theta0, tol=tol, max_iter=max_iter, what="the ELBE")
    S, A = mdp.num_states, mdp.num_actions
    if theta.size <= NEWTON_MAX_PARAMETERS:
        theta = _newton_polish(
            theta, fun, lambda th: _lbe_hessian(th, data, mdp, phi, log_pi0, eta, alpha)
        )
    value, _, _, V, _, _ = _lbe_parts(theta, data, mdp, phi, log_pi0, eta, alpha)
    log_term = value - (1.0 - mdp.gamma) * float(mdp.nu0 @ V)
    theta = _gauge_shift(theta, gauge_direction(phi, S * A), log_term, mdp.gamma)
    value, grad, Q, V, log_policy, z = _lbe_parts(theta, data, mdp, phi, log_pi0, eta, alpha)
    p = np.bincount(data.pair, weights=z, minlength=S * A).reshape(S, A)
    certificate = {"gradient_inf": float(np.max(np.abs(grad), initial=0.0))}
    certificate.update(extra)
    return SampledStep(
        theta=theta,
        Q=np.where(mdp.actions, Q, -np.inf),  # no Q for an infeasible action
        V=V,
        p=p,
        policy=policy_from_log(log_policy),
        weights=z,
        objective=value,
        certificate=certificate,
        iterations=int(getattr(result, "nit", 0)),
        eta=eta,
    )


def empirical_qreps_step(
    batch: Transitions,
    mdp: TabularMDP,
    *,
    eta: float,
    alpha: float,
    phi=None,
    log_pi0: np.ndarray | None = None,
    theta0: np.ndarray | None = None,
    tol: float = 1e-10,
    max_iter: int = 10_000,
) -> SampledStep:
    r"""Minimize the empirical LBE :math:`\hat{\mathcal G}` of a batch by L-BFGS.

    Parameters
    ----------
    batch : Transitions
        Drawn from the sampling distribution :math:`p_0` (e.g. ``sample_transitions(mdp,
        occupancy_measure(mdp, pi0), N, rng)``).
    mdp : TabularMDP
        Supplies γ, ν0 and the sizes (the kernel is never used).
    eta, alpha : float
    phi : array_like or sparse, shape (S*A, m), optional
        Tabular (the identity) by default.
    log_pi0 : ndarray, shape (S, A), optional
        Log prior policy; uniform by default.
    theta0, tol, max_iter
        Start, tolerance and iteration limit of the L-BFGS driver.

    Returns
    -------
    SampledStep
        ``weights`` over the distinct (s, a, s', r) of the batch; ``certificate`` has
        ``gradient_inf`` and ``unsampled_pairs`` (pairs of demanded states without a sample;
        :math:`\hat{\mathcal G}` reaches its infimum only as their Q goes to −∞).

    Raises
    ------
    InvalidInputError
        With the default tabular features, when ``unsampled_pairs > 0`` (no minimizer).

    Examples
    --------
    On a deterministic chain the sampled minimizer is close to the exact one:

    >>> import numpy as np
    >>> from exactrl import envs, dp
    >>> mdp = envs.make("nchain:slip=0,gamma=0.9")
    >>> p0 = dp.occupancy_measure(mdp, np.full((5, 2), 0.5))
    >>> batch = sample_transitions(mdp, p0, 10_000, np.random.default_rng(0))
    >>> step = empirical_qreps_step(batch, mdp, eta=1.0, alpha=1.0)
    >>> step.Q.shape, step.certificate["unsampled_pairs"]
    ((5, 2), 0.0)
    """
    batch = check_transitions(batch, mdp)
    require_discounted(mdp.gamma, "empirical_qreps_step")
    eta, alpha = _check_positive("eta", eta), _check_positive("alpha", alpha)
    tabular = phi is None
    phi = _phi(phi, mdp)
    S, A = mdp.num_states, mdp.num_actions
    log_pi0 = _log_pi0(log_pi0, mdp)
    theta0 = _theta0(theta0, _num_features(phi))
    data = _aggregate(batch, A)
    # The states the empirical flow demands: start states and those a sample leads to.
    visited = np.zeros(S, dtype=bool)
    visited[batch.s_next] = mdp.gamma > 0.0
    visited |= (mdp.nu0 > 0) & (mdp.gamma < 1.0)
    sampled = np.zeros(S * A, dtype=bool)
    sampled[batch.s * A + batch.a] = True
    unsampled = visited[:, None] & (log_pi0 > -np.inf) & ~sampled.reshape(S, A)
    if tabular and unsampled.any():
        s, a = (int(i) for i in np.argwhere(unsampled)[0])
        raise InvalidInputError(
            f"the empirical LBE with tabular features has no minimizer: {int(unsampled.sum())} "
            f"pair(s) of states the batch reaches have no transition in it, first (s, a) = "
            f"({s}, {a}), so the minimum is reached only as Q(s, a) -> -inf. Collect more "
            "transitions (or from a distribution that covers the pair), or set pi0(a|s) = 0"
        )
    extra = {"num_transitions": len(batch), "unsampled_pairs": int(unsampled.sum())}
    return _minimize_lbe(data, mdp, phi, log_pi0, eta, alpha, theta0, tol, max_iter, extra)


def population_empirical_qreps_step(
    mdp: TabularMDP,
    *,
    eta: float,
    alpha: float,
    phi=None,
    log_p0: np.ndarray | None = None,
    log_pi0: np.ndarray | None = None,
    theta0: np.ndarray | None = None,
    tol: float = 1e-10,
    max_iter: int = 10_000,
) -> SampledStep:
    r"""Minimize the population empirical LBE :math:`\bar{\mathcal G}` (the :math:`N\to\infty`
    limit of :func:`empirical_qreps_step`) by L-BFGS.

    Parameters as in :func:`exactrl.qreps.qreps_step`; ``log_p0`` defaults to the log occupancy
    measure of :math:`\pi_0` (uniform by default). ``weights`` are over the (s, a, s') triples
    with :math:`p_0 P > 0`.

    Examples
    --------
    >>> from exactrl import envs
    >>> step = population_empirical_qreps_step(envs.make("nchain:gamma=0.9"), eta=1.0, alpha=1.0)
    >>> bool(step.certificate["gradient_inf"] < 1e-6)
    True
    """
    require_discounted(mdp.gamma, "population_empirical_qreps_step")
    eta, alpha = _check_positive("eta", eta), _check_positive("alpha", alpha)
    phi = _phi(phi, mdp)
    log_pi0 = _log_pi0(log_pi0, mdp)
    theta0 = _theta0(theta0, _num_features(phi))
    data = _population(mdp, _p0_from(mdp, log_p0, log_pi0))
    return _minimize_lbe(data, mdp, phi, log_pi0, eta, alpha, theta0, tol, max_iter, {})


def lbe_bias(
    mdp: TabularMDP,
    *,
    eta: float,
    alpha: float,
    phi=None,
    log_p0: np.ndarray | None = None,
    log_pi0: np.ndarray | None = None,
    tol: float = 1e-10,
) -> LBEBias:
    r"""Measure the bias of the empirical LBE: the exact LBE at its minimizer θ* and at the
    population-ELBE minimizer :math:`\bar\theta`, and the distance of their Q's.

    Pointwise :math:`\bar{\mathcal G}\ge\mathcal G`, hence :math:`\mathcal G(\theta^*) \le
    \mathcal G(\bar\theta) \le \bar{\mathcal G}(\bar\theta) \le \bar{\mathcal G}(\theta^*)`;
    all four are equal on deterministic transitions.

    Examples
    --------
    >>> from exactrl import envs
    >>> bias = lbe_bias(envs.make("nchain:slip=0.2,gamma=0.9"), eta=1.0, alpha=1.0)
    >>> bool(bias.Q_distance > 0.1), bool(bias.G_at_exact <= bias.G_at_population)
    (True, True)
    >>> bias = lbe_bias(envs.make("nchain:slip=0,gamma=0.9"), eta=1.0, alpha=1.0)
    >>> bool(bias.Q_distance < 1e-5)
    True
    """
    from exactrl.qreps import logistic_bellman_error, qreps_step

    require_discounted(mdp.gamma, "lbe_bias")
    eta, alpha = _check_positive("eta", eta), _check_positive("alpha", alpha)
    phi = _phi(phi, mdp)
    log_pi0 = _log_pi0(log_pi0, mdp)
    p0 = _p0_from(mdp, log_p0, log_pi0)
    log_p0 = safe_log(p0)
    exact = qreps_step(mdp, eta=eta, alpha=alpha, phi=phi, log_p0=log_p0, log_pi0=log_pi0, tol=tol)
    population = population_empirical_qreps_step(
        mdp, eta=eta, alpha=alpha, phi=phi, log_p0=log_p0, log_pi0=log_pi0, tol=tol
    )
    kwargs = {"phi": phi, "log_p0": log_p0, "log_pi0": log_pi0, "eta": eta, "alpha": alpha}
    G_exact, _ = logistic_bellman_error(exact.theta, mdp, **kwargs)
    G_population, _ = logistic_bellman_error(population.theta, mdp, **kwargs)
    population_at_exact, _ = population_empirical_lbe(exact.theta, mdp, **kwargs)
    states = p0.sum(axis=1) > 0
    return LBEBias(
        G_at_exact=float(G_exact),
        G_at_population=float(G_population),
        population_at_exact=float(population_at_exact),
        population_min=population.objective,
        Q_distance=distance_to_exact(population.Q, exact.Q, p0),
        policy_distance=float(np.max(np.abs(population.policy - exact.policy)[states])),
    )


# --------------------------------------------------------------------------------------------
# MinMax-Q-REPS
# --------------------------------------------------------------------------------------------


def _draw_rows(policy: np.ndarray, rows: np.ndarray, rng: np.random.Generator) -> np.ndarray:
    """One action per entry of ``rows``, drawn from ``policy[rows]`` by inverse CDF."""
    table = np.cumsum(policy[rows], axis=1)
    targets = rng.random(rows.shape[0]) * table[:, -1]
    # The first column whose cumulative sum exceeds the target has positive probability; clip
    # roundoff at the end to the last column with positive probability.
    columns = np.sum(table <= targets[:, None], axis=1)
    A = policy.shape[1]
    last = A - 1 - np.argmax(policy[rows][:, ::-1] > 0.0, axis=1)
    return np.minimum(columns, last)


def _draw(weights: np.ndarray, size: int, rng: np.random.Generator) -> np.ndarray:
    """``size`` i.i.d. indices from the probability vector ``weights``."""
    cumulative = np.cumsum(weights)
    last = int(np.flatnonzero(weights > 0.0)[-1])
    return np.minimum(np.searchsorted(cumulative, rng.random(size) * cumulative[-1], "right"), last)


def minmax_qreps_step(
    batch: Transitions,
    mdp: TabularMDP,
    *,
    eta: float,
    alpha: float,
    steps: int,
    beta: float,
    beta_prime: float | None = None,
    sampler: str = "eg",
    rng: np.random.Generator,
    phi=None,
    log_pi0: np.ndarray | None = None,
    theta0: np.ndarray | None = None,
    batch_size: int = 1,
    average: bool = True,
) -> SampledStep:
    r"""The saddle-point optimization of Algorithm 1 (Q-REPS-Eval) on one batch.

    For :math:`\tau = 1..T` (``steps``), with :math:`\hat\Delta = \hat\Delta_{\theta_{\tau-1}}`:

    .. math::

        \theta_\tau = \theta_{\tau-1} - \beta\,\hat g_{\tau-1},\qquad
        z_\tau \propto \begin{cases}
            z_{\tau-1}\, e^{\beta'(\hat\Delta - \frac1\eta \log(N z_{\tau-1}))}
                & \text{EG (} \texttt{sampler="eg"}\text{)} \\
            e^{\eta\hat\Delta} & \text{best response (} \texttt{"br"}\text{)}
        \end{cases}

    with :math:`\hat g` the average of ``batch_size`` independent draws of
    :math:`\gamma\phi(X',A') - \phi(X_I,A_I) + (1-\gamma)\phi(\bar X,\bar A)`, :math:`I\sim
    z_{\tau-1}`, :math:`\bar X\sim\nu_0` (the true ν0), :math:`A'\sim\pi_{\theta_{\tau-1}}
    (\cdot\mid X'_I)`, :math:`\bar A\sim\pi_{\theta_{\tau-1}}(\cdot\mid\bar X)` — an unbiased
    estimate of :math:`\nabla_\theta S(\theta, z)`. Returns :math:`\bar\theta = \frac1T
    \sum_\tau\theta_\tau` (``average=True``) or :math:`\theta_T`.

    Parameters
    ----------
    batch : Transitions
    mdp : TabularMDP
        Supplies γ, ν0 and the sizes (never P).
    eta, alpha : float
    steps : int
        T, the number of learner/sampler rounds.
    beta : float
        Learner step size β.
    beta_prime : float, optional
        EG step size β' (required for ``sampler="eg"``).
    sampler : {"eg", "br"}
    rng : numpy.random.Generator
    phi, log_pi0, theta0
        Features (tabular), log prior policy (uniform), start (zeros).
    batch_size : int
        Draws averaged in each :math:`\hat g`.
    average : bool
        Return the averaged iterate (Algorithm 1) or the last one.

    Returns
    -------
    SampledStep
        ``weights`` = :math:`z_T` over the N transitions; ``objective`` = :math:`\hat{\mathcal
        G}` at the returned θ (the value of the saddle problem it approximates);
        ``certificate``: ``gradient_inf`` of :math:`\hat{\mathcal G}` there, ``saddle_gap_z``
        = :math:`\hat{\mathcal G}(\theta) - S(\theta, z_T)` (≥ 0, how far z is from the best
        response).

    Examples
    --------
    >>> import numpy as np
    >>> from exactrl import envs, dp
    >>> mdp = envs.make("nchain:gamma=0.9")
    >>> rng = np.random.default_rng(0)
    >>> batch = sample_transitions(mdp, dp.occupancy_measure(mdp, np.full((5, 2), .5)), 500, rng)
    >>> step = minmax_qreps_step(batch, mdp, eta=1.0, alpha=1.0, steps=200, beta=0.5,
    ...                          beta_prime=0.1, rng=rng, batch_size=16)
    >>> step.policy.shape, bool(step.certificate["saddle_gap_z"] >= 0)
    ((5, 2), True)
    """
    batch = check_transitions(batch, mdp)
    require_discounted(mdp.gamma, "minmax_qreps_step")
    rng = _check_rng(rng)
    eta, alpha = _check_positive("eta", eta), _check_positive("alpha", alpha)
    steps = _check_count("steps", steps)
    batch_size = _check_count("batch_size", batch_size)
    beta = _check_positive("beta", beta)
    if sampler not in SAMPLERS:
        raise InvalidInputError(f"sampler must be one of {SAMPLERS}; got sampler = {sampler!r}")
    if sampler == "eg":
        if beta_prime is None:
            raise InvalidInputError("sampler='eg' needs the step size beta_prime (e.g. 0.1)")
        beta_prime = _check_positive("beta_prime", beta_prime)
    phi = _phi(phi, mdp)
    S, A, gamma = mdp.num_states, mdp.num_actions, mdp.gamma
    log_pi0 = _log_pi0(log_pi0, mdp)
    theta = _theta0(theta0, _num_features(phi))
    phi_T = phi.T.tocsr() if sp.issparse(phi) else np.asarray(phi).T

    N = len(batch)
    pair = batch.s * A + batch.a
    log_z = np.full(N, -math.log(N))
    theta_sum = np.zeros_like(theta)
    for _ in range(steps):
        Q = np.asarray(phi @ theta).reshape(S, A)
        V, log_policy = _soft(Q, log_pi0, alpha)
        delta = batch.r + gamma * V[batch.s_next] - Q.ravel()[pair]
        policy = np.exp(log_policy)

        # Learner: the unbiased gradient estimate, as a vector over pairs, then phi^T.
        index = _draw(np.exp(log_z), batch_size, rng)
        x_next = batch.s_next[index]
        a_next = _draw_rows(policy, x_next, rng)
        x_bar = _draw(mdp.nu0, batch_size, rng)
        a_bar = _draw_rows(policy, x_bar, rng)
        u = gamma * np.bincount(x_next * A + a_next, minlength=S * A)
        u -= np.bincount(pair[index], minlength=S * A)
        u += (1.0 - gamma) * np.bincount(x_bar * A + a_bar, minlength=S * A)
        theta = theta - beta * np.asarray(phi_T @ (u / batch_size)).ravel()

        # Sampler: mirror ascent on z (EG) or the best response, at the same theta_{tau-1}.
        if sampler == "eg":
            log_z = log_z + beta_prime * (delta - (math.log(N) + log_z) / eta)
        else:
            log_z = eta * delta
        log_z -= logsumexp(log_z)
        theta_sum += theta

    theta_out = theta_sum / steps if average else theta
    data = _Data(pair=pair, s_next=batch.s_next, r=batch.r, weight=np.full(N, 1.0 / N))
    value, grad, Q, V, log_policy, _ = _lbe_parts(theta_out, data, mdp, phi, log_pi0, eta, alpha)
    z = np.exp(log_z)
    delta = batch.r + gamma * V[batch.s_next] - Q.ravel()[pair]
    saddle = float(z @ (delta - (math.log(N) + log_z) / eta)) + (1.0 - gamma) * float(mdp.nu0 @ V)
    return SampledStep(
        theta=theta_out,
        Q=np.where(mdp.actions, Q, -np.inf),  # no Q for an infeasible action
        V=V,
        p=np.bincount(pair, weights=z, minlength=S * A).reshape(S, A),
        policy=policy_from_log(log_policy),
        weights=z,
        objective=value,
        certificate={
            "gradient_inf": float(np.max(np.abs(grad), initial=0.0)),
            "saddle_gap_z": max(value - saddle, 0.0),
            "num_transitions": N,
        },
        iterations=steps,
        eta=eta,
    )


def minmax_qreps(
    mdp: TabularMDP,
    *,
    eta: float,
    alpha: float,
    iterations: int,
    transitions: int,
    steps: int,
    beta: float,
    rng: np.random.Generator,
    beta_prime: float | None = None,
    sampler: str = "eg",
    batch_size: int = 1,
    phi=None,
    pi0: np.ndarray | None = None,
    average: bool = True,
    warm_start: bool = True,
) -> Solution:
    r"""MinMax-Q-REPS (Algorithm 1): sample from :math:`\pi_k`, solve the saddle point, update.

    For :math:`k = 0..K-1`: draw ``transitions`` i.i.d. transitions from the occupancy measure
    :math:`p_k` of :math:`\pi_k` (:func:`exactrl.sampling.sample_transitions`; the i.i.d.
    idealization of running :math:`\pi_k`), run :func:`minmax_qreps_step` with the prior
    :math:`\pi_k`, and set :math:`\pi_{k+1}(a\mid s) \propto \pi_k(a\mid s)\, e^{\alpha
    Q_k(s,a)}` (= :math:`\pi_{\theta_k}`; the same as :math:`\pi_0 e^{\alpha\sum_{i\le k} Q_i}`).

    Parameters
    ----------
    mdp : TabularMDP
    eta, alpha : float
    iterations : int
        K.
    transitions : int
        N, transitions collected per iteration.
    steps, beta, beta_prime, sampler, batch_size, phi, average
        As in :func:`minmax_qreps_step`.
    rng : numpy.random.Generator
    pi0 : ndarray, shape (S, A), optional
        The initial policy (uniform).
    warm_start : bool
        Start each saddle-point run from the previous θ (else from zero).

    Returns
    -------
    Solution
        ``policy`` = :math:`\pi_K`, ``Q``/``V`` of the last step, ``objective`` its empirical LBE;
        ``extras["policy_values"]`` = :math:`[J(\pi_0), \dots, J(\pi_K)]`, each
        :math:`\langle\nu_0, V^{\pi_k}\rangle` evaluated exactly (:func:`exactrl.dp.policy_value`).

    Examples
    --------
    >>> import numpy as np
    >>> from exactrl import envs
    >>> mdp = envs.make("nchain:gamma=0.9")
    >>> sol = minmax_qreps(mdp, eta=1.0, alpha=0.5, iterations=3, transitions=500, steps=100,
    ...                    beta=0.5, beta_prime=0.1, batch_size=16, rng=np.random.default_rng(0))
    >>> len(sol.extras["policy_values"])
    4
    """
    start = time.perf_counter()
    require_discounted(mdp.gamma, "minmax_qreps")
    rng = _check_rng(rng)
    iterations = _check_count("iterations", iterations)
    transitions = _check_count("transitions", transitions)
    policy = check_policy0(mdp, pi0)
    phi = _phi(phi, mdp)
    theta = None
    values = [dp.policy_value(mdp, policy)]
    for _ in range(iterations):
        batch = sample_transitions(mdp, dp.occupancy_measure(mdp, policy), transitions, rng)
        step = minmax_qreps_step(
            batch,
            mdp,
            eta=eta,
            alpha=alpha,
            steps=steps,
            beta=beta,
            beta_prime=beta_prime,
            sampler=sampler,
            rng=rng,
            phi=phi,
            log_pi0=safe_log(policy),
            theta0=theta if warm_start else None,
            batch_size=batch_size,
            average=average,
        )
        theta = step.theta
        policy = step.policy / step.policy.sum(axis=1, keepdims=True)
        values.append(dp.policy_value(mdp, policy))
    certificate = dict(step.certificate)
    certificate["policy_value"] = values[-1]
    return Solution(
        algorithm="minmax_qreps",
        V=step.V,
        Q=step.Q,
        policy=policy,
        objective=step.objective,
        certificate=certificate,
        solver=f"numpy/sgd+{sampler}",
        status="sampled",
        iterations=iterations,
        time_s=time.perf_counter() - start,
        extras={"policy_values": np.array(values), "theta": step.theta},
    )


# --------------------------------------------------------------------------------------------
# sample-based REPS
# --------------------------------------------------------------------------------------------


def _reps_parts(theta, batch: Transitions, mdp: TabularMDP, psi, eta: float):
    S, gamma = mdp.num_states, mdp.gamma
    V = np.asarray(psi @ theta).ravel()
    delta = batch.r + gamma * V[batch.s_next] - V[batch.s]
    x = eta * delta
    L = logsumexp(x) - math.log(len(batch))
    z = np.exp(x - L) / len(batch)
    value = L / eta + (1.0 - gamma) * float(mdp.nu0 @ V)
    u = gamma * np.bincount(batch.s_next, weights=z, minlength=S)
    u -= np.bincount(batch.s, weights=z, minlength=S)
    u += (1.0 - gamma) * mdp.nu0
    grad = np.asarray(psi.T @ u).ravel()
    return value, grad, V, delta, z


def _reps_hessian(theta, batch: Transitions, mdp: TabularMDP, psi, eta: float) -> np.ndarray:
    r"""Hessian of the empirical REPS dual: :math:`\eta\,\psi^\top D^\top(\operatorname{diag}z
    - zz^\top)D\,\psi` with :math:`D_n = \gamma e_{s'_n} - e_{s_n}` (V is linear in θ)."""
    S, N = mdp.num_states, len(batch)
    *_, z = _reps_parts(theta, batch, mdp, psi, eta)
    rows = np.arange(N)
    D = sp.csr_matrix((np.full(N, mdp.gamma), (rows, batch.s_next)), shape=(N, S))
    D = D - sp.csr_matrix((np.ones(N), (rows, batch.s)), shape=(N, S))
    Dz = np.asarray(D.T @ z).ravel()
    H = eta * (_dense(D.T @ sp.diags(z) @ D) - np.outer(Dz, Dz))
    Psi = _dense(psi)
    return Psi.T @ H @ Psi


def empirical_reps_dual(
    theta: np.ndarray, batch: Transitions, mdp: TabularMDP, *, psi, eta: float
) -> tuple[float, np.ndarray]:
    r"""The empirical REPS dual (regularized, fixed η) and its gradient.

    .. math::

        \hat g(\theta) = \frac1\eta\log\frac1N\sum_n e^{\eta(r_n + \gamma V_\theta(s'_n)
            - V_\theta(s_n))} + (1-\gamma)\langle\nu_0, V_\theta\rangle, \qquad
        \nabla\hat g = \psi^\top\Big(\gamma\sum_n z_n e_{s'_n} - \sum_n z_n e_{s_n}
            + (1-\gamma)\nu_0\Big),

    :math:`z \propto e^{\eta\hat\delta}`; the ν0 term is exact.

    Examples
    --------
    >>> import numpy as np
    >>> from exactrl import TabularMDP
    >>> mdp = TabularMDP(P=np.ones((1, 1, 1)), r=[[1.0]], gamma=0.5)
    >>> batch = Transitions(s=[0, 0], a=[0, 0], r=[1.0, 1.0], s_next=[0, 0], done=[False] * 2)
    >>> value, grad = empirical_reps_dual(np.array([2.0]), batch, mdp, psi=np.eye(1), eta=1.0)
    >>> round(value, 12), bool(np.abs(grad).max() < 1e-12)
    (1.0, True)
    """
    batch = check_transitions(batch, mdp)
    psi = _psi(psi, mdp)
    eta = _check_positive("eta", eta)
    value, grad, *_ = _reps_parts(_theta0(theta, _num_features(psi)), batch, mdp, psi, eta)
    return float(value), grad


def sampled_reps_step(
    batch: Transitions,
    mdp: TabularMDP,
    *,
    eta: float,
    psi=None,
    policy: np.ndarray | None = None,
    theta0: np.ndarray | None = None,
    tol: float = 1e-10,
    max_iter: int = 10_000,
) -> SampledStep:
    r"""Sample-based REPS: minimize the empirical dual by L-BFGS, fit the policy by weighted NLL.

    The policy maximizes :math:`\sum_n w_n\log\pi(a_n\mid s_n)`, :math:`w_n \propto
    e^{\eta\hat\delta_n}`, over tabular softmax policies; the maximizer is the weighted
    frequency :math:`\pi(a\mid s) = \sum_{n\in(s,a)} w_n / \sum_{n\in s} w_n` (module
    docstring), exactly. States without samples keep ``policy`` (the previous one, uniform by
    default).

    Parameters
    ----------
    batch : Transitions
        Drawn from :math:`p_k`.
    mdp : TabularMDP
        Supplies γ, ν0 and the sizes (never P).
    eta : float
        The regularization temperature (the KL weight is 1/η).
    psi : array_like or sparse, shape (S, k), optional
        State features; tabular by default.
    policy : ndarray, shape (S, A), optional
        The policy kept on states without samples.
    theta0, tol, max_iter
        L-BFGS start, tolerance and limit.

    Returns
    -------
    SampledStep
        ``Q`` is the empirical backup :math:`V(s) + \overline{\hat\delta}(s,a)` on sampled pairs
        and −inf elsewhere; ``p`` the weighted pair frequencies (the sampled :math:`p_{k+1}`).

    Examples
    --------
    >>> import numpy as np
    >>> from exactrl import envs, dp
    >>> mdp = envs.make("nchain:slip=0,gamma=0.9")
    >>> p0 = dp.occupancy_measure(mdp, np.full((5, 2), 0.5))
    >>> batch = sample_transitions(mdp, p0, 5_000, np.random.default_rng(0))
    >>> step = sampled_reps_step(batch, mdp, eta=0.5)
    >>> bool(np.allclose(step.policy.sum(axis=1), 1.0))
    True
    """
    batch = check_transitions(batch, mdp)
    require_discounted(mdp.gamma, "sampled_reps_step")
    eta = _check_positive("eta", eta)
    psi = _psi(psi, mdp)
    S, A = mdp.num_states, mdp.num_actions
    previous = check_policy0(mdp, policy)
    theta0 = _theta0(theta0, _num_features(psi))

    def fun(theta):
        value, grad, *_ = _reps_parts(theta, batch, mdp, psi, eta)
        return value, grad

    theta, result = minimize_dual(fun, theta0, tol=tol, max_iter=max_iter, what="the REPS dual")
    if theta.size <= NEWTON_MAX_PARAMETERS:
        theta = _newton_polish(theta, fun, lambda th: _reps_hessian(th, batch, mdp, psi, eta))
    value, _, V, _, _ = _reps_parts(theta, batch, mdp, psi, eta)
    log_term = value - (1.0 - mdp.gamma) * float(mdp.nu0 @ V)
    theta = _gauge_shift(theta, gauge_direction(psi, S), log_term, mdp.gamma)
    value, grad, V, delta, z = _reps_parts(theta, batch, mdp, psi, eta)
    pair = batch.s * A + batch.a
    p = np.bincount(pair, weights=z, minlength=S * A).reshape(S, A)
    mass = p.sum(axis=1, keepdims=True)
    fitted = np.divide(p, mass, out=previous.copy(), where=mass > 0)
    fitted = np.where(mass > 0, fitted, previous)
    counts = np.bincount(pair, minlength=S * A).reshape(S, A)
    delta_sum = np.bincount(pair, weights=delta, minlength=S * A).reshape(S, A)
    with np.errstate(invalid="ignore", divide="ignore"):
        Q = np.where(counts > 0, V[:, None] + delta_sum / np.maximum(counts, 1), -np.inf)
    return SampledStep(
        theta=theta,
        Q=Q,
        V=V,
        p=p,
        policy=fitted,
        weights=z,
        objective=value,
        certificate={
            "gradient_inf": float(np.max(np.abs(grad), initial=0.0)),
            "num_transitions": len(batch),
        },
        iterations=int(getattr(result, "nit", 0)),
        eta=eta,
    )


def sampled_reps(
    mdp: TabularMDP,
    *,
    eta: float,
    iterations: int,
    transitions: int,
    rng: np.random.Generator,
    psi=None,
    pi0: np.ndarray | None = None,
    tol: float = 1e-10,
    max_iter: int = 10_000,
) -> Solution:
    r"""Iterated sample-based REPS: :math:`p_k` = occupancy of :math:`\pi_k`, sample N
    transitions, :func:`sampled_reps_step`, :math:`\pi_{k+1}` = its weighted-NLL policy.

    Returns
    -------
    Solution
        ``extras["policy_values"]`` = :math:`[J(\pi_0), \dots, J(\pi_K)]` (exact).

    Examples
    --------
    >>> import numpy as np
    >>> from exactrl import envs
    >>> sol = sampled_reps(envs.make("nchain:gamma=0.9"), eta=0.5, iterations=2,
    ...                    transitions=1000, rng=np.random.default_rng(0))
    >>> len(sol.extras["policy_values"])
    3
    """
    start = time.perf_counter()
    require_discounted(mdp.gamma, "sampled_reps")
    rng = _check_rng(rng)
    iterations = _check_count("iterations", iterations)
    transitions = _check_count("transitions", transitions)
    policy = check_policy0(mdp, pi0)
    psi = _psi(psi, mdp)
    values = [dp.policy_value(mdp, policy)]
    theta = None
    for _ in range(iterations):
        batch = sample_transitions(mdp, dp.occupancy_measure(mdp, policy), transitions, rng)
        step = sampled_reps_step(
            batch, mdp, eta=eta, psi=psi, policy=policy, theta0=theta, tol=tol, max_iter=max_iter
        )
        theta, policy = step.theta, step.policy
        values.append(dp.policy_value(mdp, policy))
    certificate = dict(step.certificate)
    certificate["policy_value"] = values[-1]
    return Solution(
        algorithm="sampled_reps",
        V=step.V,
        Q=step.Q,
        policy=policy,
        objective=step.objective,
        certificate=certificate,
        solver="scipy/L-BFGS-B",
        status="sampled",
        iterations=iterations,
        time_s=time.perf_counter() - start,
        extras={"policy_values": np.array(values), "theta": step.theta},
    )
