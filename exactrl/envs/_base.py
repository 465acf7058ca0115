r"""What every environment shares: the registry records, the default discount, value checks.

An environment is registered as an :class:`EnvSpec` — a name, a one-line summary, the factory that
builds the :class:`~exactrl.TabularMDP` and the :class:`Parameter` records the factory accepts —
so that :func:`exactrl.envs.make` can parse ``name:key=value,...`` and ``exactrl list`` can print
every environment with its parameters and defaults.

Terminal states follow ``DESIGN.md``: one absorbing, zero-reward state at the **last** index.
:func:`terminal_state` is the one test of that convention (used by the Gymnasium adapter to decide
when an episode is ``terminated``).
"""

from __future__ import annotations

import dataclasses
from collections.abc import Callable
from typing import Any

import numpy as np

from exactrl.errors import InvalidInputError
from exactrl.mdp import PROBABILITY_ATOL, TabularMDP

__all__ = [
    "DEFAULT_GAMMA",
    "EnvSpec",
    "Parameter",
    "check_float",
    "check_gamma",
    "check_int",
    "terminal_state",
]

#: The discount of every environment unless the user passes ``gamma``.
DEFAULT_GAMMA = 0.99


@dataclasses.dataclass(frozen=True)
class Parameter:
    """One keyword an environment factory accepts.

    Attributes
    ----------
    name : str
        The keyword, as written in a spec (``nchain:n=10``).
    type : type
        ``int``, ``float``, ``bool`` or ``str``; a spec's text value is converted to it.
    default : Any
        The value used when the key is absent (``None`` where the help says what absence means).
    help : str
        One line: meaning and valid range.
    """

    name: str
    type: type
    default: Any
    help: str


@dataclasses.dataclass(frozen=True)
class EnvSpec:
    """A registered environment: ``factory(**{p.name: value for p in parameters})`` builds it.

    Attributes
    ----------
    name : str
        The registry key (``"nchain"``).
    summary : str
        One line for ``exactrl list``.
    factory : Callable[..., TabularMDP]
        Builds the MDP; it validates its arguments and raises
        :class:`~exactrl.errors.InvalidInputError` on a bad value.
    parameters : tuple[Parameter, ...]
        Every keyword the factory accepts, ``gamma`` included.
    """

    name: str
    summary: str
    factory: Callable[..., TabularMDP]
    parameters: tuple[Parameter, ...]

    def parameter(self, name: str) -> Parameter | None:
        """The parameter called ``name``, or ``None``."""
        for parameter in self.parameters:
            if parameter.name == name:
                return parameter
        return None


def _is_integer(value: object) -> bool:
    return isinstance(value, int | np.integer) and not isinstance(value, bool | np.bool_)


def _is_real(value: object) -> bool:
    return isinstance(value, int | float | np.integer | np.floating) and not isinstance(
        value, bool | np.bool_
    )


def check_int(env: str, name: str, value: object, *, low: int, high: int | None = None) -> int:
    """``value`` as an int in ``[low, high]``, or an :class:`InvalidInputError` saying why not.

    >>> check_int("nchain", "n", 5, low=2)
    5
    >>> check_int("nchain", "n", -3, low=2)
    Traceback (most recent call last):
    ...
    exactrl.errors.InvalidInputError: nchain: n must be an integer >= 2; got n = -3
    """
    bound = f">= {low}" if high is None else f"in [{low}, {high}]"
    if not _is_integer(value) or value < low or (high is not None and value > high):
        raise InvalidInputError(f"{env}: {name} must be an integer {bound}; got {name} = {value!r}")
    return int(value)


def check_float(
    env: str,
    name: str,
    value: object,
    *,
    low: float | None = None,
    high: float | None = None,
    high_open: bool = False,
) -> float:
    """``value`` as a finite float in ``[low, high]`` (``[low, high)`` if ``high_open``).

    >>> check_float("nchain", "slip", 0.2, low=0.0, high=1.0)
    0.2
    >>> check_float("nchain", "slip", 2, low=0.0, high=1.0)
    Traceback (most recent call last):
    ...
    exactrl.errors.InvalidInputError: nchain: slip must be a number in [0, 1]; got slip = 2
    """
    if low is not None and high is not None:
        bound = f"in [{low:g}, {high:g}{')' if high_open else ']'}"
    elif low is not None:
        bound = f">= {low:g}"
    elif high is not None:
        bound = f"{'<' if high_open else '<='} {high:g}"
    else:
        bound = "(finite)"
    ok = _is_real(value) and bool(np.isfinite(value))
    if ok and low is not None:
        ok = value >= low
    if ok and high is not None:
        ok = value < high if high_open else value <= high
    if not ok:
        raise InvalidInputError(f"{env}: {name} must be a number {bound}; got {name} = {value!r}")
    return float(value)


def check_gamma(env: str, gamma: object) -> float:
    """The discount, a number in [0, 1] (1 is valid; only average-reward solvers accept it).

    The message for a number out of range is :class:`~exactrl.TabularMDP`'s, with the env's name.

    >>> check_gamma("nchain", 1.5)
    Traceback (most recent call last):
    ...
    exactrl.errors.InvalidInputError: nchain: gamma must lie in [0, 1]; got gamma = 1.5
    """
    if _is_real(gamma) and not 0.0 <= gamma <= 1.0:
        raise InvalidInputError(f"{env}: gamma must lie in [0, 1]; got gamma = {gamma:g}")
    return check_float(env, "gamma", gamma, low=0.0, high=1.0)


def terminal_state(mdp: TabularMDP) -> int | None:
    r"""The index of ``mdp``'s terminal state, or ``None`` if it has none.

    The convention (``DESIGN.md``): a terminal state is the **last** state, absorbing under every
    action (:math:`P(S-1 \mid S-1, a) = 1`) with zero reward (:math:`r(S-1, a) = 0`, and
    ``R[S-1, a, :] = 0`` when ``R`` is kept). An MDP whose last state is absorbing and pays
    nothing therefore *is* read as having a terminal state — the two are indistinguishable to
    every objective in exactrl, since such a state contributes nothing from then on.

    >>> import numpy as np
    >>> P = np.zeros((2, 1, 2)); P[0, 0, 1] = P[1, 0, 1] = 1.0
    >>> terminal_state(TabularMDP(P=P, r=[[1.0], [0.0]], gamma=0.9))
    1
    >>> terminal_state(TabularMDP(P=P, r=[[1.0], [0.5]], gamma=0.9)) is None
    True
    """
    S, A = mdp.num_states, mdp.num_actions
    last = S - 1
    feasible = mdp.actions[last]  # infeasible actions (r = -inf) do not count
    rows = mdp.P[last * A : (last + 1) * A][feasible]
    if np.any(mdp.r[last][feasible] != 0.0):
        return None
    diagonal = np.asarray(rows[:, last].todense()).ravel()
    if not np.all(diagonal >= 1.0 - PROBABILITY_ATOL):
        return None
    if mdp.R is not None and mdp.R[last * A : (last + 1) * A][feasible].count_nonzero() != 0:
        return None
    return last
