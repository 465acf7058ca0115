r"""NChain: a chain of ``n`` states where the patient action pays ``large`` at the far end.

Description
-----------
The agent walks along states :math:`0, \dots, n-1`. Moving *forward* advances one state and pays
nothing until the last state, where moving forward stays put and pays ``large``; moving *backward*
returns to state 0 and pays ``small`` at once. With probability ``slip`` the *other* action is
carried out, so a myopic agent is lured into collecting ``small`` over and over. This is OpenAI
Gym's ``NChain-v0`` (``gym/envs/toy_text/nchain.py``, removed in gym 0.20), itself after
Strens (2000), "A Bayesian framework for reinforcement learning", ICML, §5.

Action Space
------------
``Discrete(2)``: 0 forward, 1 backward.

Observation Space
-----------------
``Discrete(n)``: the index of the state on the chain.

Starting State
--------------
State 0 (``nu0`` is one-hot).

Rewards
-------
The reward depends on the action actually carried out, hence on the next state:
``R[s, a, 0] = small`` (backward carried out), ``R[s, a, s+1] = 0`` for :math:`s < n-1` and
``R[n-1, a, n-1] = large`` (forward carried out). With :math:`p_0 = 1 - \text{slip}` and
:math:`p_1 = \text{slip}` the probability that action ``a`` moves forward,

.. math::

    r(s, a) = \sum_{s'} P(s' \mid s, a) R(s, a, s')
            = p_a \,\text{large}\, 1\{s = n-1\} + (1 - p_a)\,\text{small}.

Episode End
-----------
Never: the chain has no terminal state (gym truncated episodes at 1000 steps).

Arguments
---------
``n=5`` (>= 2), ``slip=0.2`` (in [0, 1]), ``small=2``, ``large=10``, ``gamma=0.99``.

Version History
---------------
- v0 (gym): the original; exactrl's ``nchain`` has the same dynamics and rewards.

Optimal value
-------------
There is no tidy closed form for every ``(n, slip, small, large, gamma)`` — the optimal policy can
switch between "always forward" and "backward in the first states" — so
:func:`nchain_optimal_values` computes :math:`V^*` by an exhaustive route that shares nothing with
value iteration: it evaluates each of the :math:`2^n` deterministic stationary policies with a
dense linear solve and takes the componentwise maximum (a single deterministic policy attains
:math:`V^*` in every state at once, Puterman 1994, Thm. 6.2.10).
"""

from __future__ import annotations

import numpy as np
import scipy.sparse as sp

from exactrl.envs._base import DEFAULT_GAMMA, check_float, check_gamma, check_int
from exactrl.errors import InvalidInputError
from exactrl.mdp import TabularMDP

__all__ = ["MAX_ENUMERATED_STATES", "nchain", "nchain_optimal_values"]

#: The largest chain :func:`nchain_optimal_values` enumerates (2**14 policies, ~25 MB of solves).
MAX_ENUMERATED_STATES = 14

FORWARD, BACKWARD = 0, 1


def _check(n, slip, small, large, gamma) -> tuple[int, float, float, float, float]:
    return (
        check_int("nchain", "n", n, low=2),
        check_float("nchain", "slip", slip, low=0.0, high=1.0),
        check_float("nchain", "small", small),
        check_float("nchain", "large", large),
        check_gamma("nchain", gamma),
    )


def nchain(
    n: int = 5,
    slip: float = 0.2,
    small: float = 2.0,
    large: float = 10.0,
    gamma: float = DEFAULT_GAMMA,
) -> TabularMDP:
    r"""The NChain MDP (see the module docstring for the full description).

    Parameters
    ----------
    n : int
        Number of states, at least 2 (with one state "forward" and "backward" would land in the
        same next state with different rewards, which ``R[s, a, s']`` cannot express).
    slip : float
        Probability in [0, 1] that the other action is carried out.
    small, large : float
        Reward of a backward move, and of a forward move at the last state.
    gamma : float
        Discount in [0, 1].

    Returns
    -------
    TabularMDP
        ``S = n``, ``A = 2``, ``R`` kept, ``nu0`` one-hot at state 0.

    Examples
    --------
    >>> mdp = nchain()
    >>> mdp.num_states, mdp.num_actions
    (5, 2)
    >>> mdp.r[4]  # forward at the end: 0.8 * 10 + 0.2 * 2; backward: 0.2 * 10 + 0.8 * 2
    array([8.4, 3.6])
    """
    n, slip, small, large, gamma = _check(n, slip, small, large, gamma)
    s = np.repeat(np.arange(n), 2)  # row s*2 + a
    a = np.tile([FORWARD, BACKWARD], n)
    p_forward = np.where(a == FORWARD, 1.0 - slip, slip)
    forward_next = np.minimum(s + 1, n - 1)
    forward_reward = np.where(s == n - 1, large, 0.0)
    # Two entries per row, backward outcome (column 0) first so the indices are sorted.
    indices = np.stack([np.zeros_like(s), forward_next], axis=1).ravel()
    P_data = np.stack([1.0 - p_forward, p_forward], axis=1).ravel()
    R_data = np.stack([np.full(2 * n, small), forward_reward], axis=1).ravel()
    indptr = np.arange(0, 4 * n + 1, 2)
    P = sp.csr_matrix((P_data, indices, indptr), shape=(2 * n, n))
    R = sp.csr_matrix((R_data, indices, indptr), shape=(2 * n, n))
    nu0 = np.zeros(n)
    nu0[0] = 1.0
    name = f"nchain(n={n}, slip={slip:g}, small={small:g}, large={large:g})"
    return TabularMDP(P=P, R=R, gamma=gamma, nu0=nu0, name=name)


def nchain_optimal_values(
    n: int = 5,
    slip: float = 0.2,
    small: float = 2.0,
    large: float = 10.0,
    gamma: float = DEFAULT_GAMMA,
) -> np.ndarray:
    r""":math:`V^*` of NChain by exhaustive policy enumeration (an independent route, not DP).

    For each of the :math:`2^n` deterministic policies :math:`\pi` solve the dense system
    :math:`(I - \gamma P_\pi) V^\pi = r_\pi` exactly, then

    .. math::

        V^*(s) = \max_{\pi \in \{0, 1\}^n} V^\pi(s),

    which is attained by one policy in all states simultaneously. Cost :math:`O(2^n n^3)`, so
    ``n`` is limited to :data:`MAX_ENUMERATED_STATES`.

    Parameters
    ----------
    n, slip, small, large : as in :func:`nchain`
    gamma : float
        Discount in [0, 1).

    Returns
    -------
    ndarray, shape (n,)

    Examples
    --------
    With no slip, always forward from state 0 earns ``large`` from step ``n - 1`` on, while always
    backward earns ``small`` every step; at γ = 0.9, :math:`10 \cdot 0.9^4/0.1 = 65.61 > 20`:

    >>> round(float(nchain_optimal_values(5, slip=0.0, gamma=0.9)[0]), 10)
    65.61
    """
    n, slip, small, large, gamma = _check(n, slip, small, large, gamma)
    if n > MAX_ENUMERATED_STATES:
        raise InvalidInputError(
            f"nchain_optimal_values enumerates 2**n policies and accepts n <= "
            f"{MAX_ENUMERATED_STATES}; got n = {n}. Use a DP solver on nchain(n) instead"
        )
    if gamma >= 1.0:
        raise InvalidInputError(
            f"nchain_optimal_values needs gamma < 1 (the chain never ends); got gamma = {gamma:g}"
        )
    mdp = nchain(n, slip, small, large, gamma)
    P = mdp.dense_P()  # (n, 2, n)
    codes = np.arange(2**n)
    actions = (codes[:, None] >> np.arange(n)[None, :]) & 1  # (2**n, n): action of state s
    states = np.arange(n)
    P_pi = P[states[None, :], actions]  # (2**n, n, n)
    r_pi = mdp.r[states[None, :], actions]  # (2**n, n)
    V = np.linalg.solve(np.eye(n)[None] - gamma * P_pi, r_pi[..., None])[..., 0]
    return V.max(axis=0)
