"""Environments as :class:`~exactrl.TabularMDP`: the registry, :func:`make` and the adapters.

``make("nchain:n=10,slip=0.1")``, ``make("gridmaze:size=1000,seed=3")``,
``make("gym:FrozenLake-v1")``, ``make("mdp.npz")``; :data:`ENVIRONMENTS` lists the registered
ones with their :class:`Parameter` records. The submodules ``nchain``, ``lineworld`` and
``gridmaze`` hold each environment (its factory of the same name, its geometry, its closed-form
values: ``envs.nchain.nchain(n=10)``, ``envs.gridmaze.GridMaze``). All grid environments use one
action order: 0 up, 1 right, 2 down, 3 left. A terminal state is one absorbing zero-reward
state at the last index.

:func:`from_gym` and :class:`MDPEnv` need gymnasium, which is imported on their first use (so
``import exactrl`` does not import it).
"""

from exactrl.envs._base import DEFAULT_GAMMA, EnvSpec, Parameter, terminal_state
from exactrl.envs.gridmaze import (
    GOAL_REWARD,
    MOVES,
    GridMaze,
    build_maze,
    builtin_maps,
    generate_maze,
    load_maze,
    parse_layout,
    shortest_path_length,
)
from exactrl.envs.lineworld import lineworld_optimal_values
from exactrl.envs.nchain import nchain_optimal_values
from exactrl.envs.npz import load_npz, save_npz
from exactrl.envs.registry import ENVIRONMENTS, SPECIAL_FORMS, geometry, make, parse_spec

__all__ = [
    "DEFAULT_GAMMA",
    "ENVIRONMENTS",
    "GOAL_REWARD",
    "MOVES",
    "SPECIAL_FORMS",
    "EnvSpec",
    "GridMaze",
    "MDPEnv",
    "Parameter",
    "build_maze",
    "builtin_maps",
    "from_gym",
    "generate_maze",
    "geometry",
    "gridmaze",
    "gym_adapter",
    "lineworld",
    "lineworld_optimal_values",
    "load_maze",
    "load_npz",
    "make",
    "nchain",
    "nchain_optimal_values",
    "npz",
    "parse_layout",
    "parse_spec",
    "registry",
    "save_npz",
    "shortest_path_length",
    "terminal_state",
]

_GYMNASIUM_NAMES = ("MDPEnv", "from_gym")


def __getattr__(name: str):
    # PEP 562: re-export the gymnasium adapter lazily, so gymnasium loads only when it is used.
    if name == "gym_adapter" or name in _GYMNASIUM_NAMES:
        import importlib

        module = importlib.import_module("exactrl.envs.gym_adapter")
        return module if name == "gym_adapter" else getattr(module, name)
    raise AttributeError(f"module 'exactrl.envs' has no attribute {name!r}")
