r"""Exact dynamic programming on sparse transition kernels.

(The solvers are being written; this module already holds the certificate that all of them share.)

For any value vector :math:`V` let :math:`\delta = TV - V` with the Bellman optimality operator
:math:`(TV)(s) = \max_a r(s,a) + \gamma \sum_{s'} P(s' \mid s,a) V(s')`. Monotonicity and
:math:`T(V + c) = TV + \gamma c` give, elementwise,

.. math::

    V + \frac{\min \delta}{1-\gamma} \;\le\; V^* \;\le\; V + \frac{\max \delta}{1-\gamma},
    \qquad\text{so}\qquad \|V - V^*\|_\infty \le \frac{\|TV - V\|_\infty}{1-\gamma}.

The certificate of every DP solver is this bound, computed from the *returned* V by one more backup,
so it does not trust the solver's own bookkeeping.
"""

from __future__ import annotations

import numpy as np

from exactrl.mdp import TabularMDP

__all__ = ["certify", "greedy_policy"]


def greedy_policy(Q: np.ndarray) -> np.ndarray:
    """The deterministic greedy policy of ``Q`` (S, A) as one-hot rows; ties go to the lowest action.

    >>> greedy_policy(np.array([[1.0, 2.0], [3.0, 3.0]]))
    array([[0., 1.],
           [1., 0.]])
    """
    Q = np.asarray(Q, dtype=np.float64)
    policy = np.zeros_like(Q)
    policy[np.arange(Q.shape[0]), np.argmax(Q, axis=1)] = 1.0
    return policy


def certify(mdp: TabularMDP, V: np.ndarray) -> dict[str, float]:
    r"""Bellman residual of ``V`` and the bound on :math:`\|V - V^*\|_\infty` it implies (γ < 1).

    Returns ``{"bellman_residual": ||TV - V||, "error_bound": ||TV - V|| / (1 - γ)}``.

    >>> mdp = TabularMDP(P=np.ones((1, 1, 1)), r=[[1.0]], gamma=0.5)
    >>> certify(mdp, np.array([1.5]))
    {'bellman_residual': 0.25, 'error_bound': 0.5}
    """
    V = np.asarray(V, dtype=np.float64)
    residual = float(np.max(np.abs(mdp.backup(V).max(axis=1) - V)))
    return {"bellman_residual": residual, "error_bound": residual / (1.0 - mdp.gamma)}
