r"""The result every exact solver returns.

A :class:`Solution` holds what the command line prints and what ``--json`` writes (``DESIGN.md``,
"Command line contract"): the values ``V`` (S,) and ``Q`` (S, A), the ``policy`` (S, A), the
value of the ``objective`` the algorithm optimizes, a ``certificate`` of residuals and gaps that
says how far the answer can be from the truth, the ``solver`` that produced it, its ``status``,
the number of ``iterations`` and the wall-clock ``time_s``. Algorithm-specific arrays (an
occupancy measure, the value of the dual LP) go in ``extras``.
"""

from __future__ import annotations

import dataclasses
import types
from collections.abc import Mapping
from typing import Any

import numpy as np

__all__ = ["Solution"]


def _frozen_mapping(values: Mapping[str, Any]) -> Mapping[str, Any]:
    return types.MappingProxyType(dict(values))


@dataclasses.dataclass(frozen=True, eq=False)
class Solution:
    """An exact solver's answer and the certificate that backs it.

    Attributes
    ----------
    algorithm : str
        The registry name (``"vi"``, ``"pi"``, ``"mpi"``, ``"lp"``, ...).
    V : ndarray, shape (S,)
        State values (for γ = 1, the bias h of the average-reward optimality equation).
    Q : ndarray, shape (S, A)
        Action values ``r + γ P V`` (for γ = 1, ``r - g + P h``).
    policy : ndarray, shape (S, A)
        A row-stochastic policy.
    objective : float
        The value of the objective the algorithm optimizes (``⟨ν0, V⟩`` for DP, ``⟨p, r⟩`` for the
        LP, which equals ``(1-γ)⟨ν0, V⟩``).
    certificate : Mapping[str, float]
        Residuals, gaps and the error bounds they imply; every entry is a float.
    solver : str
        What computed it (``"numpy"``, ``"numba"``, ``"cvxpy/CLARABEL"``, ...).
    status : str
        ``"optimal"`` when the certificate meets the requested tolerance.
    iterations : int
        Sweeps, policy-improvement steps or interior-point iterations.
    time_s : float
        Wall-clock seconds of the solve.
    extras : Mapping[str, Any]
        Further arrays and numbers of the algorithm (e.g. ``p`` for the LP).
    """

    algorithm: str
    V: np.ndarray
    Q: np.ndarray
    policy: np.ndarray
    objective: float
    certificate: Mapping[str, float]
    solver: str
    status: str
    iterations: int
    time_s: float
    extras: Mapping[str, Any] = dataclasses.field(default_factory=dict)

    def __post_init__(self) -> None:
        for name in ("V", "Q", "policy"):
            array = np.array(getattr(self, name), dtype=np.float64)
            array.flags.writeable = False
            object.__setattr__(self, name, array)
        object.__setattr__(self, "objective", float(self.objective))
        object.__setattr__(
            self, "certificate", _frozen_mapping({k: float(v) for k, v in self.certificate.items()})
        )
        object.__setattr__(self, "extras", _frozen_mapping(self.extras))

    def with_time(self, time_s: float) -> Solution:
        """The same solution with its wall-clock time set."""
        return dataclasses.replace(self, time_s=float(time_s))
