r"""Exact expectiles of discrete distributions: sort the atoms, solve one linear equation.

The asymmetric squared loss
---------------------------
For a level :math:`\tau \in (0, 1)` the expectile loss of a residual :math:`u` is

.. math::

    L_2^\tau(u) = |\tau - 1\{u < 0\}|\, u^2 ,

so a *positive* residual (the atom above the estimate, :math:`u = q - m > 0`) is weighted by
:math:`\tau` and a negative one by :math:`1 - \tau`. With :math:`u = Q(s,a) - V(s)` as in IQL,
:math:`\tau \to 1` pushes :math:`V` up to the largest atom, :math:`\tau \to 0` down to the smallest
and :math:`\tau = 1/2` gives the mean (``tests/test_expectile.py`` pins this direction with a table:
rlax's ``expectile_loss`` docstring states it backwards).

The first-order condition
-------------------------
The :math:`\tau`-expectile of a discrete distribution with atoms :math:`q_i` and weights
:math:`w_i \ge 0` minimizes :math:`\sum_i w_i L_2^{\tau_i}(q_i - m)`; we allow one level
:math:`\tau_i` per atom, which is what the mixed loss of EIQL needs. The minimizer is the root of

.. math::

    g(m) = \sum_i w_i\, |\tau_i - 1\{q_i < m\}|\, (q_i - m) = 0 ,

a continuous, piecewise-linear function of :math:`m` with breakpoints at the atoms and slope
:math:`-\sum_i w_i c_i(m) < 0`, where :math:`c_i = \tau_i` for atoms above :math:`m` and
:math:`1 - \tau_i` for atoms below. So the root is unique. Sort the atoms,
:math:`q_{(1)} \le \dots \le q_{(n)}`; on the segment :math:`[q_{(k)}, q_{(k+1)}]` the atoms
:math:`1..k` are below and the rest above, and

.. math::

    g(m) = B_k - C_k\, m,\qquad
    B_k = \sum_{i \le k} (1-\tau_i) w_i q_i + \sum_{i > k} \tau_i w_i q_i,\qquad
    C_k = \sum_{i \le k} (1-\tau_i) w_i + \sum_{i > k} \tau_i w_i .

Cumulative sums give :math:`g(q_{(j)}) = B_j - C_j q_{(j)}` at every breakpoint at once;
:math:`g(q_{(1)}) \ge 0 \ge g(q_{(n)})` and :math:`g` is decreasing, so with :math:`k` the last
breakpoint where :math:`g \ge 0` the expectile is :math:`m = B_k / C_k` — closed form, no
bisection. Atoms of zero weight do not enter :math:`g` and are excluded (their values may be
anything, :math:`-\infty` included).

The linear piece as a distribution
----------------------------------
At the root, :math:`m = \sum_i \omega_i q_i` with

.. math::

    \omega_i = \frac{c_i w_i}{\sum_j c_j w_j},\qquad c_i = \tau_i \text{ if } q_i > m
    \text{ else } 1 - \tau_i ,

a probability vector (:func:`expectile_weights`; atoms *at* :math:`m` may take either coefficient,
the value is the same). With one level :math:`\tau \ge 1/2` this is the maximizer of the weighted
mean over the box :math:`c \in [1-\tau, \tau]^n` (a linear-fractional program whose optimality
condition is exactly :math:`g(m) = 0`), and for :math:`\tau \le 1/2` the minimizer over
:math:`[\tau, 1-\tau]^n`:

.. math::

    \mathcal E_\tau(q; w) = \max_{c \in [1-\tau,\tau]^n}
    \frac{\sum_i c_i w_i q_i}{\sum_i c_i w_i} \quad(\tau \ge \tfrac12).

Hence the expectile is monotone in every atom and shift-equivariant,
:math:`\mathcal E_\tau(q + t) = \mathcal E_\tau(q) + t`; :mod:`exactrl.iql` builds on both.

References
----------
W. K. Newey and J. L. Powell, "Asymmetric least squares estimation and testing", Econometrica 55
(1987) (expectiles). I. Kostrikov, A. Nair, S. Levine, "Offline reinforcement learning with
implicit Q-learning", ICLR 2022, Eq. (5) (``iql-slides.txt``, "Implicit Q-Learning").
"""

from __future__ import annotations

import numbers

import numpy as np

from exactrl.errors import InvalidInputError

__all__ = ["expectile", "expectile_loss", "expectile_weights", "mixed_expectile"]


def expectile_loss(u, tau: float) -> np.ndarray:
    r"""The asymmetric squared loss :math:`L_2^\tau(u) = |\tau - 1\{u < 0\}|\, u^2`, elementwise.

    Parameters
    ----------
    u : array_like
        Residuals, e.g. :math:`Q(s,a) - V(s)`.
    tau : float
        Level in (0, 1); positive residuals are weighted by ``tau``.

    Returns
    -------
    ndarray
        The shape of ``u``.

    Examples
    --------
    With :math:`\tau = 0.9` a residual of +1 costs 0.9 and one of -1 costs 0.1:

    >>> expectile_loss([1.0, -1.0, 2.0], 0.9)
    array([0.9, 0.1, 3.6])
    """
    tau = check_level(tau, "tau")
    u = np.asarray(u, dtype=np.float64)
    return np.where(u < 0.0, 1.0 - tau, tau) * u * u


def expectile(values, weights, tau: float) -> np.ndarray:
    r"""The exact :math:`\tau`-expectile of a discrete distribution, row by row.

    Solves :math:`\sum_i w_i |\tau - 1\{q_i < m\}| (q_i - m) = 0` by sorting the atoms (see the
    module docstring): the root on the right linear piece, in closed form.

    Parameters
    ----------
    values : array_like, shape (n,) or (S, n)
        Atoms :math:`q_i` (one distribution per row). Entries of zero weight are ignored and may be
        non-finite.
    weights : array_like, same shape as ``values``
        Nonnegative weights; each row needs a positive total (they need not sum to 1).
    tau : float
        Level in (0, 1): 0.5 is the mean, values near 1 approach the largest atom.

    Returns
    -------
    ndarray, shape (S,), or a float64 scalar for 1-D input

    Raises
    ------
    InvalidInputError
        For mismatched shapes, a level outside (0, 1), negative or non-finite weights, a row of
        zero total weight, or a non-finite value of positive weight.

    Examples
    --------
    Two equally likely atoms 0 and 1: the expectile equals :math:`\tau` (solve
    :math:`(1-\tau)(0 - m) + \tau(1 - m) = 0`).

    >>> float(expectile([0.0, 1.0], [0.5, 0.5], 0.9))
    0.9
    >>> expectile([[0.0, 1.0, 2.0], [5.0, -np.inf, 7.0]], [[1, 1, 1], [1, 0, 1]], 0.5)
    array([1., 6.])
    """
    tau = check_level(tau, "tau")
    values, weights, squeeze = _check_atoms(values, weights)
    m = _mixed_expectile(values, weights, np.full(values.shape, tau))
    return m[0] if squeeze else m


def mixed_expectile(values, weights, taus) -> np.ndarray:
    r"""The root of :math:`\sum_i w_i |\tau_i - 1\{q_i < m\}| (q_i - m) = 0`, one level per atom.

    The minimizer of :math:`\sum_i w_i L_2^{\tau_i}(q_i - m)`, i.e. of a mixture of expectile
    losses such as EIQL's :math:`(1-p)\,\mathbb E_{\pi_b} L_2^\tau + p\,\mathbb E_\pi
    L_2^{\tau'}` (stack both atom sets along the last axis). Exact, by sorting.

    Parameters
    ----------
    values : array_like, shape (n,) or (S, n)
    weights : array_like, same shape
        Nonnegative, a positive total per row.
    taus : float or array_like broadcastable to ``values``
        Per-atom levels in (0, 1).

    Returns
    -------
    ndarray, shape (S,), or a float64 scalar for 1-D input

    Raises
    ------
    InvalidInputError
        As :func:`expectile`, and for a level outside (0, 1).

    Examples
    --------
    Atom 0 at level 0.9 and atom 1 at level 0.5, equal weights: on (0, 1),
    :math:`0.1(0 - m) + 0.5(1 - m) = 0`, so :math:`m = 0.5/0.6`.

    >>> round(float(mixed_expectile([0.0, 1.0], [1.0, 1.0], [0.9, 0.5])), 12)
    0.833333333333
    """
    values, weights, squeeze = _check_atoms(values, weights)
    taus = _check_levels(taus, values.shape)
    m = _mixed_expectile(values, weights, taus)
    return m[0] if squeeze else m


def expectile_weights(values, weights, taus, m=None) -> np.ndarray:
    r"""The distribution :math:`\omega` of the linear piece at ``m``: :math:`m = \omega \cdot q`.

    .. math::

        \omega_i = \frac{c_i w_i}{\sum_j c_j w_j},\qquad
        c_i = \tau_i \text{ if } q_i > m \text{ else } 1 - \tau_i .

    At the expectile (``m=None`` computes it) :math:`\sum_i \omega_i q_i = m`: the expectile is the
    mean of ``values`` under :math:`\omega`, and :math:`\omega` is the "sign pattern" that IQL's
    exact solve (:func:`exactrl.iql.iql`) iterates on.

    Parameters
    ----------
    values, weights : array_like, shape (n,) or (S, n)
    taus : float or array_like broadcastable to ``values``
    m : array_like, shape () or (S,), optional
        Where to linearize; the (mixed) expectile by default.

    Returns
    -------
    ndarray, the shape of ``values``
        Nonnegative rows summing to 1, zero where ``weights`` is zero.

    Examples
    --------
    >>> expectile_weights([0.0, 1.0], [0.5, 0.5], 0.9)
    array([0.1, 0.9])
    """
    values, weights, squeeze = _check_atoms(values, weights)
    taus = _check_levels(taus, values.shape)
    if m is None:
        m = _mixed_expectile(values, weights, taus)
    else:
        m = np.asarray(m, dtype=np.float64).reshape(-1)
        if m.shape != (values.shape[0],) or not np.all(np.isfinite(m)):
            raise InvalidInputError(
                f"m must be finite with one entry per row ({values.shape[0]}); got {m!r}"
            )
    omega = _pattern_weights(values, weights, taus, m)
    return omega[0] if squeeze else omega


# --------------------------------------------------------------------------------------------
# the unchecked kernels (solvers call these on arrays they built themselves)
# --------------------------------------------------------------------------------------------


def _mixed_expectile(values: np.ndarray, weights: np.ndarray, taus: np.ndarray) -> np.ndarray:
    """Row-wise root of the mixed first-order condition; (S, n) float64 arrays, checked inputs."""
    positive = weights > 0.0
    low = np.min(np.where(positive, values, np.inf), axis=1)
    # Centre every row at its smallest atom (shift equivariance): then all atoms are >= 0, the
    # breakpoint sums have no cancellation, and g at the first breakpoint is exactly >= 0.
    # Zero-weight atoms get the stand-in value 0: they add nothing to any sum.
    q = np.where(positive, values - low[:, None], 0.0)
    order = np.argsort(q, axis=1, kind="stable")
    q = np.take_along_axis(q, order, axis=1)
    w = np.take_along_axis(weights, order, axis=1)
    t = np.take_along_axis(taus, order, axis=1)
    below = (1.0 - t) * w  # coefficient of an atom at or below m
    above = t * w  # coefficient of an atom above m
    # Segment j: atoms 0..j below (the atom at q_j itself adds 0 to g(q_j)), j+1.. above.
    C_low = np.cumsum(below, axis=1)
    B_low = np.cumsum(below * q, axis=1)
    C_high = _sum_after(above)
    B_high = _sum_after(above * q)
    C = C_low + C_high
    B = B_low + B_high
    g = B - C * q  # g at every breakpoint, nonincreasing along the row
    rows = np.arange(q.shape[0])
    k = np.maximum(np.count_nonzero(g >= 0.0, axis=1) - 1, 0)
    m = B[rows, k] / C[rows, k]
    upper = np.where(k + 1 < q.shape[1], q[rows, np.minimum(k + 1, q.shape[1] - 1)], np.inf)
    m = np.clip(m, q[rows, k], upper)  # roundoff only: the root lies on segment k
    return m + low


def _sum_after(x: np.ndarray) -> np.ndarray:
    """``out[:, j] = x[:, j+1:].sum(axis=1)``, summed from the right (small terms first)."""
    out = np.zeros_like(x)
    out[:, :-1] = np.cumsum(x[:, :0:-1], axis=1)[:, ::-1]
    return out


def _pattern_weights(
    values: np.ndarray, weights: np.ndarray, taus: np.ndarray, m: np.ndarray
) -> np.ndarray:
    """The normalized weights of the linear piece at ``m`` (see :func:`expectile_weights`)."""
    positive = weights > 0.0
    is_above = positive & (np.where(positive, values, -np.inf) > m[:, None])
    c = np.where(is_above, taus, 1.0 - taus) * weights
    return c / c.sum(axis=1, keepdims=True)


# --------------------------------------------------------------------------------------------
# checks
# --------------------------------------------------------------------------------------------


def check_level(tau, name: str = "tau") -> float:
    """A level in the open interval (0, 1) as a float, or InvalidInputError."""
    if isinstance(tau, bool) or not isinstance(tau, numbers.Real) or not (0.0 < tau < 1.0):
        raise InvalidInputError(
            f"{name} must be a number in the open interval (0, 1); got {name} = {tau!r} "
            "(use e.g. 1 - 1e-9 for the in-support maximum, 0.5 for the mean)"
        )
    return float(tau)


def _check_levels(taus, shape: tuple[int, ...]) -> np.ndarray:
    try:
        taus = np.broadcast_to(np.asarray(taus, dtype=np.float64), shape)
    except ValueError as error:
        raise InvalidInputError(
            f"taus must be a number or an array broadcastable to the values' shape {shape}; "
            f"got shape {np.shape(taus)}"
        ) from error
    bad = ~((taus > 0.0) & (taus < 1.0))
    if bad.any():
        index = tuple(int(i) for i in np.argwhere(bad)[0])
        raise InvalidInputError(
            f"taus must lie in the open interval (0, 1): violated at {index}, value = {taus[index]}"
        )
    return np.ascontiguousarray(taus)


def _check_atoms(values, weights) -> tuple[np.ndarray, np.ndarray, bool]:
    """(S, n) float64 copies of values and weights, and whether the input was 1-D."""
    values = np.array(values, dtype=np.float64)
    weights = np.array(weights, dtype=np.float64)
    if values.shape != weights.shape:
        raise InvalidInputError(
            f"values and weights must have the same shape; got {values.shape} and {weights.shape}"
        )
    if values.ndim not in (1, 2) or values.shape[-1] == 0:
        raise InvalidInputError(
            f"values must have shape (n,) or (S, n) with n >= 1 atoms; got {values.shape}"
        )
    squeeze = values.ndim == 1
    if squeeze:
        values, weights = values[None, :], weights[None, :]
    bad = np.argwhere(~(weights >= 0.0) | ~np.isfinite(weights))
    if bad.size:
        index = tuple(int(i) for i in bad[0])
        raise InvalidInputError(
            f"weights must be nonnegative and finite: violated at {index}, value = {weights[index]}"
        )
    totals = weights.sum(axis=1)
    empty = np.flatnonzero(totals <= 0.0)
    if empty.size:
        raise InvalidInputError(
            f"every row of weights needs a positive total: row {int(empty[0])} sums to 0; "
            "give each distribution at least one atom of positive weight"
        )
    bad = np.argwhere((weights > 0.0) & ~np.isfinite(values))
    if bad.size:
        index = tuple(int(i) for i in bad[0])
        raise InvalidInputError(
            f"values must be finite where the weight is positive: violated at {index}, "
            f"value = {values[index]}"
        )
    return values, weights, squeeze
