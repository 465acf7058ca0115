"""exactrl: exact answers for the objectives of (offline) reinforcement learning on small MDPs.

The core (this package) needs only numpy and scipy (numba for the fast sweeps); CVXPY models live
in :mod:`lp_models` and torch code in :mod:`function_approx`, which import this package, never
the other way round.
"""

from exactrl import dp, envs
from exactrl.errors import (
    ExactRLError,
    InvalidInputError,
    InvalidMDPError,
    SolverError,
    UnsupportedDiscountError,
)
from exactrl.mdp import TabularMDP
from exactrl.solution import Solution

__all__ = [
    "ExactRLError",
    "InvalidInputError",
    "InvalidMDPError",
    "Solution",
    "SolverError",
    "TabularMDP",
    "UnsupportedDiscountError",
    "dp",
    "envs",
]

__version__ = "0.1.0"
