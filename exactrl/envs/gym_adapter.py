r"""Gymnasium in both directions: toy-text environments as MDPs, MDPs as environments.

:func:`from_gym` reads the transition table that Gymnasium's toy-text environments expose as
``env.unwrapped.P`` — a dict ``P[s][a] = [(prob, next_state, reward, terminated), ...]`` — into a
:class:`~exactrl.TabularMDP`:

- the environment's states keep their indices :math:`0, \dots, n-1`; one absorbing, zero-reward
  terminal state is **always** added at the last index ``n`` (``DESIGN.md``), and every transition
  with ``terminated=True`` goes there instead of to its ``next_state`` (FrozenLake's holes and
  goal, CliffWalking's goal, Taxi's drop-off). The reward of that transition is kept. The env's
  own terminal states (whose rows in ``P`` loop with ``terminated=True``) become unreachable
  states that lead to the terminal;
- entries with the same ``(s, a, next)`` are merged: probabilities add, and the reward kept in
  ``R[s, a, s']`` is their probability-weighted mean, so :math:`r = \sum_{s'} P R` is unchanged;
- ``nu0`` is the env's ``initial_state_distrib`` (all toy-text envs have it), padded with 0 for
  the terminal. An env without one is reset once with ``seed=0`` and ``nu0`` is one-hot at the
  state it returns — pass the right one with ``mdp.replace(nu0=...)`` if its start is random.

:class:`MDPEnv` turns any :class:`~exactrl.TabularMDP` into a :class:`gymnasium.Env` with
``Discrete(S)`` observations and ``Discrete(A)`` actions, for sampling and for
``function_approx``. An episode is ``terminated`` on entering the MDP's terminal state, which
exists iff the last state is absorbing with zero reward (:func:`exactrl.envs.terminal_state`).

This module imports gymnasium; :mod:`exactrl.envs` loads it only when one of its names is used, so
``import exactrl`` does not import gymnasium.

Deprecated ids: ``gymnasium.make`` refuses an id whose version it has retired (``Taxi-v3``, the id
DESIGN.md and older papers use, since gymnasium 1.3; ``CliffWalking-v0``, renamed in 2025; the
``FrozenLake*-v0`` of gym < 0.19). Where the successor has the same dynamics, ``gym:OLD`` builds
the successor and says so in a :class:`SuccessorNote` warning (the command line prints it as one
``exactrl: note:`` line on stderr); :data:`SUCCESSORS` lists them, each with the reason. Keyword
arguments are passed on only where they mean the same in both versions (otherwise the refusal
stands). Deprecated ids whose successor changed the dynamics (``Taxi-v2``: v3 corrected the map)
are refused with gymnasium's message.
"""

from __future__ import annotations

import dataclasses
import warnings
from typing import Any

import gymnasium
import numpy as np
import scipy.sparse as sp
from gymnasium import spaces

from exactrl.envs._base import DEFAULT_GAMMA, check_gamma, check_int, terminal_state
from exactrl.errors import InvalidInputError
from exactrl.mdp import TabularMDP

__all__ = ["SUCCESSORS", "MDPEnv", "Successor", "SuccessorNote", "from_gym"]


@dataclasses.dataclass(frozen=True)
class Successor:
    """The id that replaces a deprecated one, why its dynamics are the same, and which keyword
    arguments keep their meaning (the others make ``gym:OLD`` an error, as gymnasium has it)."""

    id: str
    reason: str
    same_kwargs: frozenset[str] = frozenset()


_FROZEN_LAKE_V1 = (
    "v1 (gym 0.19) only lowered the registry's unattainable reward_threshold (gym PRs #2205, "
    "#2315); the transition table is v0's"
)

#: Deprecated ids whose dynamics are unchanged in their successor (checked against the Version
#: History of each gymnasium env and the changes that bumped the version).
SUCCESSORS: dict[str, Successor] = {
    "Taxi-v3": Successor(
        "Taxi-v4",
        "v4 (gymnasium 1.3) only fixed the optional is_rainy and fickle_passenger modes; the "
        "default dynamics are v3's",
    ),
    "CliffWalking-v0": Successor(
        "CliffWalking-v1",
        "v1 only added the optional is_slippery mode (gymnasium PRs #1087, #1334); the default "
        "dynamics are v0's",
    ),
    "FrozenLake-v0": Successor(
        "FrozenLake-v1", _FROZEN_LAKE_V1, frozenset({"desc", "map_name", "is_slippery"})
    ),
    "FrozenLake8x8-v0": Successor(
        "FrozenLake8x8-v1", _FROZEN_LAKE_V1, frozenset({"desc", "map_name", "is_slippery"})
    ),
}


class SuccessorNote(UserWarning):
    """``gym:OLD`` was built from its successor id (:data:`SUCCESSORS`), with the same dynamics."""


def _make(env_id: str, kwargs: dict[str, Any]) -> gymnasium.Env:
    # Hold gymnasium's warnings back until make succeeds: on failure the error says it all.
    successor = None
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        try:
            try:
                env = gymnasium.make(env_id, **kwargs)
            except gymnasium.error.DeprecatedEnv:
                successor = SUCCESSORS.get(env_id)
                if successor is None or not kwargs.keys() <= successor.same_kwargs:
                    raise
                del caught[:]  # gymnasium's "out of date" warning: the note below replaces it
                env = gymnasium.make(successor.id, **kwargs)
        except gymnasium.error.Error as error:
            raise InvalidInputError(
                f"gym:{env_id}: gymnasium cannot make it: {str(error).rstrip('.')}. Environments "
                "with a transition table: FrozenLake-v1, FrozenLake8x8-v1, CliffWalking-v1, "
                "Taxi-v4"
            ) from None
        except TypeError as error:
            raise InvalidInputError(
                f"gym:{env_id}: bad keyword arguments {kwargs}: {error}"
            ) from None
    for warning in caught:
        warnings.warn_explicit(warning.message, warning.category, warning.filename, warning.lineno)
    if successor is not None:
        warnings.warn(
            f"gym:{env_id} is deprecated in gymnasium {gymnasium.__version__}; built "
            f"{successor.id}, which has the same dynamics: {successor.reason}",
            SuccessorNote,
            stacklevel=3,
        )
    return env


def from_gym(
    env_or_id: gymnasium.Env | str, *, gamma: float = DEFAULT_GAMMA, **kwargs: Any
) -> TabularMDP:
    r"""The :class:`~exactrl.TabularMDP` of a Gymnasium env that exposes ``unwrapped.P``.

    Parameters
    ----------
    env_or_id : gymnasium.Env or str
        An environment, or an id for :func:`gymnasium.make` (``"FrozenLake-v1"``).
    gamma : float
        Discount in [0, 1].
    **kwargs
        Passed to :func:`gymnasium.make` (only with an id), e.g. ``is_slippery=False``.

    Returns
    -------
    TabularMDP
        ``S = n + 1`` (the added terminal last), ``A`` the env's actions, ``R`` kept.

    Raises
    ------
    InvalidInputError
        Unknown id, an env without a transition table, or dynamics ``P`` does not describe
        (Taxi's ``fickle_passenger``).

    Warns
    -----
    SuccessorNote
        When a deprecated id was built from its successor with the same dynamics
        (:data:`SUCCESSORS`, e.g. ``CliffWalking-v0`` from ``CliffWalking-v1``).

    Examples
    --------
    >>> mdp = from_gym("FrozenLake-v1", is_slippery=False, gamma=0.9)
    >>> mdp.num_states, mdp.num_actions  # 16 cells and the terminal
    (17, 4)
    >>> mdp.dense_P()[14, 2, 16], mdp.r[14, 2]  # right from cell 14 reaches the goal
    (np.float64(1.0), np.float64(1.0))
    """
    gamma = check_gamma("gym", gamma)
    if isinstance(env_or_id, str):
        env = _make(env_or_id, kwargs)
        label = f"gym:{env_or_id}"
    elif isinstance(env_or_id, gymnasium.Env):
        if kwargs:
            raise InvalidInputError(
                f"from_gym: keyword arguments {sorted(kwargs)} apply only to an id; "
                "pass them to gymnasium.make yourself or give the id"
            )
        env = env_or_id
        label = f"gym:{env.spec.id}" if env.spec is not None else type(env.unwrapped).__name__
    else:
        raise InvalidInputError(
            f"from_gym needs a gymnasium.Env or an id string; got {type(env_or_id).__name__}"
        )
    unwrapped = env.unwrapped
    table = getattr(unwrapped, "P", None)
    obs, act = unwrapped.observation_space, unwrapped.action_space
    if not isinstance(table, dict):
        raise InvalidInputError(
            f"{label} exposes no transition table env.unwrapped.P (a dict s -> a -> "
            "[(prob, next, reward, terminated)]); toy-text envs such as FrozenLake-v1, "
            "CliffWalking-v1 and Taxi-v4 do"
        )
    if not (isinstance(obs, spaces.Discrete) and isinstance(act, spaces.Discrete)):
        raise InvalidInputError(
            f"{label} needs Discrete observation and action spaces; got {obs} and {act}"
        )
    if getattr(unwrapped, "fickle_passenger", False):
        raise InvalidInputError(
            f"{label}: fickle_passenger=True changes the destination outside env.P, so the "
            "table is not the environment's dynamics; use fickle_passenger=False"
        )
    n, A = int(obs.n), int(act.n)
    try:
        entries = np.array(
            [
                (s * A + a, prob, nxt, reward, done)
                for s in range(n)
                for a in range(A)
                for prob, nxt, reward, done in table[s][a]
            ],
            dtype=np.float64,
        ).reshape(-1, 5)
    except (KeyError, IndexError, TypeError, ValueError) as error:
        raise InvalidInputError(
            f"{label}: env.unwrapped.P must map every s < {n} and a < {A} to a list of "
            f"(prob, next, reward, terminated); reading it failed with {error!r}"
        ) from None
    row, prob, nxt, reward, done = entries.T
    S = n + 1  # the added terminal is state n
    column = np.where(done != 0.0, n, nxt).astype(np.int64)
    # Merge equal (row, column): probabilities add, the kept reward is their weighted mean.
    key = row.astype(np.int64) * S + column
    key = np.concatenate([key, (n * A + np.arange(A)) * S + n])  # the terminal's rows
    prob = np.concatenate([prob, np.ones(A)])
    reward = np.concatenate([reward, np.zeros(A)])
    unique, inverse = np.unique(key, return_inverse=True)
    P_data = np.bincount(inverse, weights=prob, minlength=unique.size)
    weighted = np.bincount(inverse, weights=prob * reward, minlength=unique.size)
    keep = P_data > 0.0
    unique, P_data = unique[keep], P_data[keep]
    R_data = weighted[keep] / P_data
    rows, columns = np.divmod(unique, S)
    P = sp.csr_matrix((P_data, (rows, columns)), shape=(S * A, S))
    nonzero = R_data != 0.0
    R = sp.csr_matrix((R_data[nonzero], (rows[nonzero], columns[nonzero])), shape=(S * A, S))

    distribution = getattr(unwrapped, "initial_state_distrib", None)
    if distribution is not None:
        nu0 = np.append(np.asarray(distribution, dtype=np.float64), 0.0)
    else:
        start, _ = env.reset(seed=0)
        nu0 = np.zeros(S)
        nu0[int(start)] = 1.0
    if nu0.shape != (S,):
        raise InvalidInputError(
            f"{label}: initial_state_distrib must have shape ({n},); got {nu0.shape[0] - 1} entries"
        )
    return TabularMDP(P=P, R=R, gamma=gamma, nu0=nu0, name=label)


def _aligned_rewards(mdp: TabularMDP) -> np.ndarray:
    """``R`` at each stored entry of ``P`` (0 where R has none); both are canonical CSR."""
    P, R, S = mdp.P, mdp.R, mdp.num_states
    key_P = np.repeat(np.arange(P.shape[0], dtype=np.int64), np.diff(P.indptr)) * S + P.indices
    key_R = np.repeat(np.arange(R.shape[0], dtype=np.int64), np.diff(R.indptr)) * S + R.indices
    if key_R.size == 0:
        return np.zeros(P.nnz)
    position = np.minimum(np.searchsorted(key_R, key_P), key_R.size - 1)
    return np.where(key_R[position] == key_P, R.data[position], 0.0)


class MDPEnv(gymnasium.Env):
    r"""A :class:`gymnasium.Env` that samples a :class:`~exactrl.TabularMDP`.

    Description
    -----------
    Each step draws :math:`s' \sim P(\cdot \mid s, a)` with the env's ``np_random``.

    Action Space
    ------------
    ``Discrete(A)``, in the MDP's action order.

    Observation Space
    -----------------
    ``Discrete(S)``: the state index (an ``int``).

    Starting State
    --------------
    :math:`s_0 \sim \nu_0`; ``reset(options={"state": s})`` starts in state ``s`` instead.

    Rewards
    -------
    ``R[s, a, s']`` when the MDP keeps ``R``, else the expected reward ``r[s, a]``.

    Episode End
    -----------
    ``terminated`` on entering the terminal state (the last state, if it is absorbing with zero
    reward, :func:`exactrl.envs.terminal_state`); ``truncated`` after ``max_episode_steps``
    steps if that is given. The ``info`` of a step holds ``prob``, :math:`P(s' \mid s, a)`.

    Arguments
    ---------
    ``mdp``, ``max_episode_steps=None`` (an int >= 1, or ``None`` for no limit).

    Version History
    ---------------
    - v0: initial version.

    Examples
    --------
    >>> from exactrl.envs.lineworld import lineworld
    >>> env = MDPEnv(lineworld(3))
    >>> env.reset(seed=0)
    (0, {})
    >>> env.step(1)
    (1, 1.0, False, False, {'prob': 1.0})
    >>> env.step(0)
    (3, -1.0, True, False, {'prob': 1.0})
    """

    metadata = {"render_modes": []}  # noqa: RUF012 (gymnasium's class attribute)

    def __init__(self, mdp: TabularMDP, max_episode_steps: int | None = None) -> None:
        if not isinstance(mdp, TabularMDP):
            raise InvalidInputError(f"MDPEnv needs a TabularMDP; got {type(mdp).__name__}")
        if max_episode_steps is not None:
            max_episode_steps = check_int("MDPEnv", "max_episode_steps", max_episode_steps, low=1)
        self.mdp = mdp
        self.max_episode_steps = max_episode_steps
        self.observation_space = spaces.Discrete(mdp.num_states)
        self.action_space = spaces.Discrete(mdp.num_actions)
        self.terminal = terminal_state(mdp)
        P = mdp.P
        self._indptr, self._indices, self._probabilities = P.indptr, P.indices, P.data
        # Running sums of P's entries within each row, so a step is one searchsorted on its row.
        # (A loop over the position in a row, not over rows: a global cumsum minus offsets would
        # lose ~nnz * 1e-16 of precision on a large MDP.)
        lengths = np.diff(P.indptr)
        cumulative = P.data.copy()
        for j in range(1, int(lengths.max(initial=0))):
            position = P.indptr[:-1][lengths > j] + j
            cumulative[position] += cumulative[position - 1]
        self._cumulative = cumulative
        self._rewards = _aligned_rewards(mdp) if mdp.R is not None else None
        self._nu0_cumulative = np.cumsum(mdp.nu0)
        self._state: int | None = None
        self._steps = 0

    def reset(
        self, *, seed: int | None = None, options: dict[str, Any] | None = None
    ) -> tuple[int, dict[str, Any]]:
        super().reset(seed=seed)
        if options is not None and "state" in options:
            state = check_int(
                "MDPEnv.reset",
                "options['state']",
                options["state"],
                low=0,
                high=self.mdp.num_states - 1,
            )
        else:
            u = self.np_random.random() * self._nu0_cumulative[-1]
            state = int(np.searchsorted(self._nu0_cumulative, u, side="right"))
            state = min(state, self.mdp.num_states - 1)
        self._state = state
        self._steps = 0
        return state, self._info(state)

    def _info(self, state: int, **entries: Any) -> dict[str, Any]:
        """The info dict; ``action_mask`` (the feasible actions of ``state``) on masked MDPs."""
        if self.mdp.has_infeasible:
            entries["action_mask"] = self.mdp.actions[state].astype(np.int8)
        return entries

    def step(self, action: int) -> tuple[int, float, bool, bool, dict[str, Any]]:
        if self._state is None:
            raise gymnasium.error.ResetNeeded("MDPEnv: call reset() before step()")
        if not self.action_space.contains(action):
            raise InvalidInputError(
                f"MDPEnv: action must be an integer in [0, {self.mdp.num_actions - 1}]; "
                f"got {action!r}"
            )
        if not self.mdp.actions[self._state, int(action)]:
            raise InvalidInputError(
                f"MDPEnv: action {int(action)} is not available in state {self._state} (an "
                f"infeasible action); info['action_mask'] lists the available ones"
            )
        row = self._state * self.mdp.num_actions + int(action)
        low, high = self._indptr[row], self._indptr[row + 1]
        cumulative = self._cumulative[low:high]
        u = self.np_random.random() * cumulative[-1]
        k = low + min(int(cumulative.searchsorted(u, side="right")), high - low - 1)
        next_state = int(self._indices[k])
        if self._rewards is not None:
            reward = float(self._rewards[k])
        else:
            reward = float(self.mdp.r[self._state, int(action)])
        self._state = next_state
        self._steps += 1
        terminated = self.terminal is not None and next_state == self.terminal
        truncated = self.max_episode_steps is not None and self._steps >= self.max_episode_steps
        return (
            next_state,
            reward,
            bool(terminated),
            bool(truncated),
            self._info(next_state, prob=float(self._probabilities[k])),
        )
