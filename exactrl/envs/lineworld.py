r"""Lineworld: walk right along a line to the goal; a single step left ends the episode.

Description
-----------
The agent starts at state 0 of a line of ``n`` non-terminal states :math:`0, \dots, n-1` and has
to reach the goal beyond state :math:`n-1` by moving right every step. Each step right pays +1;
a step left pays −1 and ends the episode. This is the Lineworld domain of Kumar et al. (2019),
"Stabilizing off-policy Q-learning via bootstrapping error reduction", NeurIPS, as used in
``cql-value-optimization.txt`` §5.1 (Fig. 2), where offline data come from a behaviour policy
that always goes **left** — the default behaviour policy for offline data on this environment
(``pi_b = always:0``).

Action Space
------------
``Discrete(2)``: 0 left, 1 right.

Observation Space
-----------------
``Discrete(n + 1)``: the position :math:`0, \dots, n-1`, and index ``n``, the absorbing terminal
state (goal reached or episode ended by a step left).

Starting State
--------------
State 0 (``nu0`` is one-hot).

Rewards
-------
Right: +1 (also on the last step, into the goal). Left: −1. Zero in the terminal state.
``R`` is kept (``R[s, 1, s+1] = 1``, ``R[n-1, 1, n] = 1``, ``R[s, 0, n] = -1``).

Episode End
-----------
On entering the terminal state ``n``: after a step left, or after the step right from ``n - 1``.

Arguments
---------
``n=10`` (>= 1), ``gamma=0.99``.

Version History
---------------
- v0: as described in the paper.

Optimal value
-------------
Always right is optimal; it collects +1 for :math:`n - s` steps, so

.. math::

    V^*(s) = \sum_{k=0}^{n-s-1} \gamma^k = \frac{1 - \gamma^{n-s}}{1 - \gamma}
    \quad (= n - s \text{ at } \gamma = 1), \qquad V^*(n) = 0

(:func:`lineworld_optimal_values`).
"""

from __future__ import annotations

import numpy as np
import scipy.sparse as sp

from exactrl.envs._base import DEFAULT_GAMMA, check_gamma, check_int
from exactrl.mdp import TabularMDP

__all__ = ["lineworld", "lineworld_optimal_values"]

LEFT, RIGHT = 0, 1


def lineworld(n: int = 10, gamma: float = DEFAULT_GAMMA) -> TabularMDP:
    """The Lineworld MDP (see the module docstring).

    Parameters
    ----------
    n : int
        Number of non-terminal states, at least 1.
    gamma : float
        Discount in [0, 1].

    Returns
    -------
    TabularMDP
        ``S = n + 1`` (terminal last), ``A = 2``, ``R`` kept, ``nu0`` one-hot at state 0.

    Examples
    --------
    >>> mdp = lineworld(3)
    >>> mdp.num_states, mdp.r.tolist()
    (4, [[-1.0, 1.0], [-1.0, 1.0], [-1.0, 1.0], [0.0, 0.0]])
    """
    n = check_int("lineworld", "n", n, low=1)
    gamma = check_gamma("lineworld", gamma)
    S, terminal = n + 1, n
    s = np.repeat(np.arange(S), 2)  # row s*2 + a, one entry each
    a = np.tile([LEFT, RIGHT], S)
    indices = np.where(a == RIGHT, np.minimum(s + 1, terminal), terminal)
    indices[s == terminal] = terminal
    R_data = np.where(a == RIGHT, 1.0, -1.0)
    R_data[s == terminal] = 0.0
    indptr = np.arange(2 * S + 1)
    P = sp.csr_matrix((np.ones(2 * S), indices, indptr), shape=(2 * S, S))
    R = sp.csr_matrix((R_data, indices, indptr), shape=(2 * S, S))
    nu0 = np.zeros(S)
    nu0[0] = 1.0
    return TabularMDP(P=P, R=R, gamma=gamma, nu0=nu0, name=f"lineworld(n={n})")


def lineworld_optimal_values(n: int = 10, gamma: float = DEFAULT_GAMMA) -> np.ndarray:
    r"""The closed form :math:`V^*(s) = (1 - \gamma^{n-s})/(1 - \gamma)`, and 0 at the terminal.

    Returns an array of shape ``(n + 1,)``; at γ = 1 the value is :math:`n - s`.

    >>> lineworld_optimal_values(3, gamma=0.5).tolist()
    [1.75, 1.5, 1.0, 0.0]
    """
    n = check_int("lineworld", "n", n, low=1)
    gamma = check_gamma("lineworld", gamma)
    steps = np.arange(n, -1, -1, dtype=np.float64)  # n - s steps right remain
    if gamma == 1.0:
        return steps
    return (1.0 - gamma**steps) / (1.0 - gamma)
