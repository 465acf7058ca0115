r"""The environment registry and :func:`make`, which turns an ``ENV`` string into an MDP.

An ``ENV`` string (``DESIGN.md``, "Command line contract") is one of

- ``name[:key=value,...]`` — a registered environment (:data:`ENVIRONMENTS`), e.g.
  ``nchain:n=10,slip=0.1``, ``gridmaze:map=umaze``, ``gridmaze:size=1000,seed=3,slip=0.2``;
  each value is converted to the type its :class:`Parameter` declares and checked by the factory;
- ``gym:ID[:key=value,...]`` — a Gymnasium toy-text env (:func:`exactrl.envs.from_gym`), the
  pairs going to :func:`gymnasium.make` (``gym:FrozenLake-v1:is_slippery=False``); values read as
  ``True``/``False``/``None``, an int, a float, or else a string;
- a path ending in ``.npz`` (:func:`exactrl.envs.load_npz`).

Every form accepts ``gamma=`` (except ``.npz``, whose file carries it); the ``gamma`` keyword of
:func:`make` overrides both the spec and the file. The default discount is 0.99 everywhere.
"""

from __future__ import annotations

import difflib
from typing import Any

from exactrl.envs._base import DEFAULT_GAMMA, EnvSpec, Parameter, check_gamma
from exactrl.envs.gridmaze import GridMaze, build_maze, gridmaze
from exactrl.envs.lineworld import lineworld
from exactrl.envs.nchain import nchain
from exactrl.errors import InvalidInputError
from exactrl.mdp import TabularMDP

__all__ = ["ENVIRONMENTS", "SPECIAL_FORMS", "geometry", "make", "parse_spec"]

#: The ENV forms that are not registry names, as printed in messages and by ``exactrl list``.
SPECIAL_FORMS = ("gym:ID", "PATH.npz")

_GAMMA = Parameter("gamma", float, DEFAULT_GAMMA, "discount factor, in [0, 1]")

#: Every registered environment, by name.
ENVIRONMENTS: dict[str, EnvSpec] = {
    "gridmaze": EnvSpec(
        name="gridmaze",
        summary="ASCII grid maze, reward 10 on entering the goal (terminal); optional slip",
        factory=gridmaze,
        parameters=(
            Parameter(
                "map",
                str,
                "umaze",
                "built-in map (corridor, fourrooms, umaze) or path to a .txt map; not with size",
            ),
            Parameter(
                "size",
                int,
                None,
                "generate a size x size random maze (>= 4, border walls included)",
            ),
            Parameter("seed", int, 0, "generator seed, >= 0 (with size only)"),
            Parameter("walls", float, 0.2, "wall probability of a cell, in [0, 1) (with size)"),
            Parameter("slip", float, 0.0, "probability in [0, 1) of a perpendicular move"),
            _GAMMA,
        ),
    ),
    "lineworld": EnvSpec(
        name="lineworld",
        summary="line of n states: right +1 to the goal, left -1 ends (CQL paper §5.1)",
        factory=lineworld,
        parameters=(Parameter("n", int, 10, "number of non-terminal states, >= 1"), _GAMMA),
    ),
    "nchain": EnvSpec(
        name="nchain",
        summary="chain of n states: forward to a large reward or back for a small one (gym NChain)",
        factory=nchain,
        parameters=(
            Parameter("n", int, 5, "number of states, an integer >= 2"),
            Parameter("slip", float, 0.2, "probability in [0, 1] that the other action is taken"),
            Parameter("small", float, 2.0, "reward of a backward move (any number)"),
            Parameter("large", float, 10.0, "reward of forward at the last state (any number)"),
            _GAMMA,
        ),
    ),
}

_TRUE, _FALSE = ("true", "yes", "on", "1"), ("false", "no", "off", "0")


def _valid_forms() -> str:
    return ", ".join([*sorted(ENVIRONMENTS), *SPECIAL_FORMS])


def _pairs(text: str, where: str) -> dict[str, str]:
    """``"a=1,b=x"`` as ``{"a": "1", "b": "x"}``, with an error for a malformed pair."""
    pairs: dict[str, str] = {}
    if not text:
        return pairs
    for item in text.split(","):
        key, equals, value = item.partition("=")
        key, value = key.strip(), value.strip()
        if not equals or not key or not value:
            raise InvalidInputError(
                f"{where}: expected key=value pairs separated by commas; got {item!r} "
                "(e.g. nchain:n=10,slip=0.1)"
            )
        if key in pairs:
            raise InvalidInputError(f"{where}: {key} is given twice; give it once")
        pairs[key] = value
    return pairs


def parse_spec(spec: str) -> tuple[str, dict[str, str]]:
    """Split ``name:key=value,...`` into the name and the raw (text) values.

    >>> parse_spec("nchain:n=10,slip=0.1")
    ('nchain', {'n': '10', 'slip': '0.1'})
    >>> parse_spec("gym:FrozenLake-v1:is_slippery=False")
    ('gym:FrozenLake-v1', {'is_slippery': 'False'})
    """
    if not isinstance(spec, str) or not spec.strip():
        raise InvalidInputError(
            f"an environment spec must be a non-empty string; got {spec!r}. Valid: {_valid_forms()}"
        )
    spec = spec.strip()
    if spec.startswith("gym:"):
        env_id, _, rest = spec[len("gym:") :].partition(":")
        if not env_id:
            raise InvalidInputError(
                "gym: needs a Gymnasium id, e.g. gym:FrozenLake-v1, gym:CliffWalking-v1, "
                "gym:Taxi-v4"
            )
        return f"gym:{env_id}", _pairs(rest, f"gym:{env_id}")
    name, _, rest = spec.partition(":")
    return name, _pairs(rest, name)


def _convert(env: str, parameter: Parameter, text: str) -> Any:
    """A spec's text value as the parameter's type (range checks are the factory's)."""
    kind = parameter.type
    try:
        if kind is bool:
            if text.lower() in _TRUE:
                return True
            if text.lower() in _FALSE:
                return False
            raise ValueError(text)
        if kind is int:
            try:
                return int(text)
            except ValueError:
                number = float(text)  # accept 1e3 and 10.0, not 10.5
                if not number.is_integer():
                    raise
                return int(number)
        if kind is float:
            return float(text)
        return kind(text)
    except (ValueError, OverflowError):
        noun = {int: "an integer", float: "a number", bool: "true or false"}.get(kind, str(kind))
        raise InvalidInputError(
            f"{env}: {parameter.name} must be {noun} ({parameter.help}); "
            f"got {parameter.name}={text!r}"
        ) from None


def _literal(text: str) -> Any:
    """A gym keyword value: True/False/None, an int, a float, or the text itself."""
    lowered = text.lower()
    if lowered in ("true", "false"):
        return lowered == "true"
    if lowered == "none":
        return None
    for kind in (int, float):
        try:
            return kind(text)
        except ValueError:
            pass
    return text


def make(spec: str, *, gamma: float | None = None) -> TabularMDP:
    """The :class:`~exactrl.TabularMDP` an ``ENV`` string names (see the module docstring).

    Parameters
    ----------
    spec : str
        ``name[:key=value,...]``, ``gym:ID[:key=value,...]`` or ``PATH.npz``.
    gamma : float, optional
        Overrides the spec's (or file's) discount; the default is 0.99.

    Raises
    ------
    InvalidInputError
        An unknown environment or key (listing the valid ones, with a close match), a value of the
        wrong type or out of range (naming the key, the value and the valid range).

    Examples
    --------
    >>> make("nchain:n=10,slip=0.1").describe()
    'nchain(n=10, slip=0.1, small=2, large=10): S = 10, A = 2, nnz(P) = 40, gamma = 0.99'
    >>> make("lineworld:n=3,gamma=0.5").gamma
    0.5
    >>> make("nchian")
    Traceback (most recent call last):
    ...
    exactrl.errors.InvalidInputError: unknown environment 'nchian'; did you mean 'nchain'? \
Valid: gridmaze, lineworld, nchain, gym:ID, PATH.npz
    >>> make("nchain:sllip=0.1")
    Traceback (most recent call last):
    ...
    exactrl.errors.InvalidInputError: nchain: unknown parameter 'sllip'; did you mean 'slip'? \
Valid: n, slip, small, large, gamma
    """
    if gamma is not None:
        gamma = check_gamma(spec.strip() if isinstance(spec, str) else repr(spec), gamma)
    if isinstance(spec, str) and spec.strip().lower().endswith(".npz"):
        from exactrl.envs.npz import load_npz

        return load_npz(spec.strip(), gamma=gamma)
    name, raw = parse_spec(spec)

    if name.startswith("gym:"):
        from exactrl.envs.gym_adapter import from_gym

        kwargs = {key: _literal(value) for key, value in raw.items()}
        spec_gamma = kwargs.pop("gamma", DEFAULT_GAMMA)
        if gamma is None:
            gamma = check_gamma(name, spec_gamma)
        return from_gym(name[len("gym:") :], gamma=gamma, **kwargs)

    kwargs = _typed_parameters(name, raw)
    if gamma is not None:
        kwargs["gamma"] = gamma
    return ENVIRONMENTS[name].factory(**kwargs)


def geometry(spec: str) -> GridMaze | None:
    """The :class:`GridMaze` behind a ``gridmaze`` ENV string, or None for any other ENV.

    >>> geometry("gridmaze:map=umaze").start_state
    0
    >>> geometry("nchain") is None
    True
    """
    if not isinstance(spec, str) or spec.strip().lower().endswith(".npz"):
        return None
    name, raw = parse_spec(spec)
    if name != "gridmaze":
        return None
    kwargs = _typed_parameters(name, raw)
    kwargs.pop("gamma", None)
    return build_maze(**kwargs)


def _typed_parameters(name: str, raw: dict[str, str]) -> dict[str, Any]:
    """The spec's key=value pairs converted to the registered environment's parameter types."""
    env = ENVIRONMENTS.get(name)
    if env is None:
        close = difflib.get_close_matches(name, [*ENVIRONMENTS, "gym"], n=1)
        hint = ""
        if close:
            hint = f"did you mean {'gym:ID' if close[0] == 'gym' else repr(close[0])}? "
        raise InvalidInputError(f"unknown environment {name!r}; {hint}Valid: {_valid_forms()}")
    kwargs = {}
    for key, text in raw.items():
        parameter = env.parameter(key)
        if parameter is None:
            names = [p.name for p in env.parameters]
            close = difflib.get_close_matches(key, names, n=1)
            hint = f"did you mean {close[0]!r}? " if close else ""
            raise InvalidInputError(
                f"{name}: unknown parameter {key!r}; {hint}Valid: {', '.join(names)}"
            )
        kwargs[key] = _convert(name, parameter, text)
    return kwargs
