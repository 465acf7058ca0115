"""The few exception types of exactrl.

Every error a user can cause is one of these, so the command line can turn it into one line on
stderr and an exit status (2 for bad input, 1 for a solver that failed) without a traceback.

- :class:`InvalidMDPError` — an MDP (or its parts) breaks a rule of :class:`exactrl.TabularMDP`.
- :class:`InvalidInputError` — any other bad user input: an unknown name, a malformed spec, a bad
  parameter value, a file that is not an MDP.
- :class:`UnsupportedDiscountError` — a solver without an average-reward form was given γ = 1.
- :class:`SolverError` — a solver ran but did not reach a certified answer (non-optimal CVXPY
  status, a Krylov solve whose residual check failed, an iteration limit).
"""

from __future__ import annotations

__all__ = [
    "ExactRLError",
    "InvalidInputError",
    "InvalidMDPError",
    "SolverError",
    "UnsupportedDiscountError",
]


class ExactRLError(Exception):
    """Base class of every exception exactrl raises on purpose."""


class InvalidInputError(ExactRLError, ValueError):
    """Bad user input: the message says what is wrong, the offending value, and how to fix it."""


class InvalidMDPError(InvalidInputError):
    """An MDP breaks a rule: the message names the rule, the first offender and its value."""


class UnsupportedDiscountError(InvalidInputError):
    """γ = 1 given to a solver that has no average-reward form."""


class SolverError(ExactRLError, RuntimeError):
    """A solver did not reach a certified answer (status, residual or iteration limit)."""
