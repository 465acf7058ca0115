r"""Offline datasets: episodes from a behaviour policy, saved as ``.npz``, and their empirical MDP.

An offline algorithm sees a fixed dataset :math:`\mathcal D` of transitions
:math:`(s_n, a_n, r_n, s'_n, \mathrm{done}_n)` grouped into episodes. This module makes such
datasets from a :class:`~exactrl.TabularMDP` and a behaviour policy :math:`\pi_b`, stores them,
and turns a dataset into the **empirical MDP** on which the exact offline fixed points (IQL,
EIQL, CQL) are computed, so that "what the algorithm would converge to on these data" is an
exact answer too.

Behaviour policies
------------------
:func:`behavior_policy` reads a spec (``DESIGN.md``, command line ``--behavior``):
``uniform``; ``optimal``, greedy for :math:`Q^*` of :func:`exactrl.dp.policy_iteration` with ties
going to the lowest action; ``epsilon:E``, the mixture :math:`(1-E)\,\pi^* + E\,\pi_{\rm unif}`;
``always:A``, action ``A`` in every state (``always:0`` is Lineworld's always-left behaviour of
the CQL experiments).

On an MDP with infeasible actions (:mod:`exactrl.mdp`) every spec ranges over the feasible
actions only: ``uniform`` (and the uniform part of ``epsilon:E``) is uniform over each state's
feasible actions, ``optimal`` is greedy for a :math:`Q^*` that is :math:`-\infty` on infeasible
pairs, and ``always:A`` is an error if A is infeasible in some state (it names the state): a
silent fallback there would change the behaviour the spec names, and ``uniform`` or
``epsilon:E`` already express a behaviour that exists everywhere. So :func:`generate_dataset`
never takes an infeasible action (it rejects a ``pi_b`` with mass on one).

Episodes
--------
:func:`generate_dataset` runs ``episodes`` roll-outs at once: :math:`s_0 \sim \nu_0`, then
:math:`a_t \sim \pi_b(\cdot\mid s_t)`, :math:`s_{t+1} \sim P(\cdot\mid s_t, a_t)`, with the
reward :math:`R(s_t, a_t, s_{t+1})` where the MDP keeps ``R`` and :math:`r(s_t, a_t)` otherwise
(the convention of :mod:`exactrl.sampling`). An episode ends with ``done = True`` on entering the
terminal state (the absorbing zero-reward **last** state, :func:`exactrl.envs.terminal_state`),
or after ``horizon`` steps with ``done = False`` (a truncation). An episode that *starts* in the
terminal state (possible when :math:`\nu_0` puts mass there) records one step, the terminal's
zero-reward self-loop, with ``done = True``; so every episode has at least one transition and a
dataset of ``episodes`` roll-outs has exactly ``episodes`` episode ids. All live episodes step
together; both draws are inverse-CDF lookups into the cumulative sums of the CSR rows of
:math:`\pi_b` and :math:`P`, the lookup of :func:`exactrl.sampling.sample_transitions`.

The IQL toy maze
----------------
:func:`iql_maze_dataset` is the data of the U-maze experiment of Kostrikov, Nair & Levine (2022),
Fig. 2 (``iql-slides.txt`` p. 15: "1 optimal trajectory and 99 trajectories with uniform random
actions"), meant for ``gridmaze:map=umaze``. The sources give no episode length; the default
:func:`default_horizon` is :math:`4S` steps (144 on the U-maze, whose shortest path takes 16
moves), capped at :data:`MAX_DEFAULT_HORIZON`. :math:`4S` is a horizon defined by the MDP
alone that (i) always fits the optimal path of a deterministic maze, which visits each of the
:math:`S - 1` non-terminal states at most once, and (ii) lets uniform walks spread over nearly
all of a small maze: on the U-maze the default dataset (seed 0, 14087 transitions) takes 138 of the
140 state-action pairs, while only a few of its random walks reach the goal, so the reward
signal comes mostly from the one optimal trajectory, as in the paper's experiment.

The empirical MDP
-----------------
With the counts :math:`n(s, a, s')` of the dataset, :math:`n(s, a) = \sum_{s'} n(s, a, s')` and
:math:`n(s) = \sum_a n(s, a)` (transitions *leaving* s), :func:`empirical_mdp` returns

.. math::

    \hat P(s' \mid s, a) = \frac{n(s, a, s')}{n(s, a)}, \qquad
    \hat R(s, a, s') = \frac{1}{n(s, a, s')} \sum_{n:\,(s_n, a_n, s'_n) = (s, a, s')} r_n, \qquad
    \hat r(s, a) = \sum_{s'} \hat P \hat R = \frac{1}{n(s, a)} \sum_{n:\,(s_n, a_n) = (s, a)} r_n,
    \qquad \hat\pi_b(a \mid s) = \frac{n(s, a)}{n(s)},

the maximum-likelihood model of the data (the "count-based" MDP of tabular offline RL). Rows the
data say nothing about must still make a valid :class:`~exactrl.TabularMDP`:

- an **unseen pair** (:math:`n(s, a) = 0`, ``seen[s, a] = False``) gets a zero-reward self-loop,
  :math:`\hat P(s \mid s, a) = 1`, :math:`\hat r(s, a) = 0`, and :math:`\hat\pi_b(a \mid s) = 0`.
  The fill is a placeholder, not an estimate: the support :math:`\hat\pi_b > 0` excludes it, and
  each fixed point decides how an unseen pair enters (IQL's expectile and CQL's per-state problem
  use only the support; a method that maximizes over all actions sees
  :math:`\hat Q(s, a) = \gamma \hat V(s)` there and should mask with ``seen``);
- a **state never left** (:math:`n(s) = 0`, ``left[s] = False``: never visited, or only ever
  entered, e.g. the terminal state or the last state of a truncated episode) gets the
  zero-reward self-loop on *every* action and a **uniform** :math:`\hat\pi_b` row, so its value
  under any policy is 0: it is *treated as terminal*;
- an **infeasible pair** of the MDP the data come from (``actions=`` its mask, e.g.
  ``mdp.actions``) stays infeasible: :math:`\hat r = -\infty` and the self-loop row, as the core
  stores it, never counted as unseen, and :math:`\hat\pi_b` is uniform over the *feasible*
  actions of a state never left. A dataset that takes an infeasible action is an error. Without
  ``actions`` every pair is feasible, as before.

The terminal state of a dataset with ``done`` flags (index ``S - 1``) is therefore absorbing with
zero reward in the empirical MDP, as :func:`exactrl.envs.terminal_state` requires: it is never
left, or only by the zero-reward self-loops that :class:`Dataset` allows there. The start
distribution is the true :math:`\nu_0` when given, else the empirical distribution of the
episodes' first states.

References
----------
I. Kostrikov, A. Nair, S. Levine, "Offline reinforcement learning with implicit Q-learning",
ICLR 2022, Fig. 2 (the U-maze data; ``iql-slides.txt`` p. 15).
A. Kumar, J. Fu, G. Tucker, S. Levine, "Stabilizing off-policy Q-learning via bootstrapping error
reduction", NeurIPS 2019 (Lineworld, always-left data; as in ``cql-value-optimization.txt`` §5.1).
"""

from __future__ import annotations

import dataclasses
import difflib
import os

import numpy as np
import scipy.sparse as sp

from exactrl import dp
from exactrl._atomic import atomic_open
from exactrl.envs import terminal_state
from exactrl.envs.npz import read_arrays
from exactrl.errors import InvalidInputError, UnsupportedDiscountError
from exactrl.mdp import TabularMDP
from exactrl.sampling import _inverse_cdf, _last_positive, _lookup

__all__ = [
    "BEHAVIOR_POLICIES",
    "DEFAULT_EPISODES",
    "IQL_SPECS",
    "MAX_DEFAULT_HORIZON",
    "Dataset",
    "EmpiricalMDP",
    "behavior_policy",
    "dataset_from_spec",
    "default_horizon",
    "empirical_mdp",
    "feasible_actions",
    "generate_dataset",
    "iql_maze_dataset",
]

#: The forms of a behaviour-policy spec (:func:`behavior_policy`).
BEHAVIOR_POLICIES: tuple[str, ...] = ("uniform", "optimal", "epsilon:E", "always:A")
#: Episodes of a ``dataset_from_spec`` dataset unless the spec says ``episodes=N``.
DEFAULT_EPISODES = 100
#: The largest horizon :func:`default_horizon` returns (keeps default datasets of large MDPs small).
MAX_DEFAULT_HORIZON = 1000
#: The names :func:`dataset_from_spec` reads as the IQL toy-maze recipe.
IQL_SPECS: tuple[str, ...] = ("umaze-iql", "iql")
#: The arrays of a dataset ``.npz`` file (with ``num_states``, ``num_actions`` as 0-d integers).
_FIELDS = ("s", "a", "r", "s_next", "done", "episode")
_FORMAT_KEY = "exactrl_dataset"
_FORMAT_VERSION = 1
#: Relative roundoff of a Q value from policy iteration (a few hundred units in the last place).
_ROUNDOFF = 256 * np.finfo(np.float64).eps


def _readonly(array: np.ndarray) -> np.ndarray:
    array.flags.writeable = False
    return array


def _is_int(value: object) -> bool:
    return isinstance(value, int | np.integer) and not isinstance(value, bool | np.bool_)


def _check_int(name: str, value: object, low: int) -> int:
    if not _is_int(value) or value < low:
        raise InvalidInputError(f"{name} must be an integer >= {low}; got {name} = {value!r}")
    return int(value)


def _check_mdp(mdp: object, where: str) -> TabularMDP:
    if not isinstance(mdp, TabularMDP):
        raise InvalidInputError(f"{where} needs a TabularMDP; got {type(mdp).__name__}")
    return mdp


# --------------------------------------------------------------------------------------------
# behaviour policies
# --------------------------------------------------------------------------------------------


def _optimal_policy(mdp: TabularMDP) -> np.ndarray:
    """Greedy for Q* of policy iteration; actions within the certified error of the max tie."""
    if mdp.gamma >= 1.0:
        raise UnsupportedDiscountError(
            f"behaviour policy 'optimal' needs gamma < 1 (it is greedy for Q* of policy "
            f"iteration); got gamma = {mdp.gamma:g}; pass a discount below 1 or use uniform or "
            "always:A"
        )
    solution = dp.policy_iteration(mdp)
    Q = solution.Q
    # |V - V*| <= error_bound gives |Q - Q*| <= gamma * error_bound per entry, so two exactly
    # tied actions differ by at most twice that (plus the roundoff of the backup).
    scale = float(np.max(np.abs(mdp.finite_r), initial=0.0)) + float(np.max(np.abs(solution.V)))
    slack = 2.0 * mdp.gamma * solution.certificate["error_bound"] + _ROUNDOFF * scale
    tied = Q >= Q.max(axis=1, keepdims=True) - slack  # never an infeasible pair: Q = -inf there
    policy = np.zeros_like(Q)
    policy[np.arange(mdp.num_states), np.argmax(tied, axis=1)] = 1.0  # the lowest tied action
    return policy


def _unknown_policy(spec: str, extra: tuple[str, ...] = ()) -> InvalidInputError:
    name = spec.partition(":")[0]
    forms = (*BEHAVIOR_POLICIES, *extra)
    names = [form.partition(":")[0] for form in forms]
    close = difflib.get_close_matches(name, names, n=1)
    hint = f"did you mean {close[0]!r}? " if close else ""
    return InvalidInputError(f"unknown behaviour policy {spec!r}; {hint}valid: {', '.join(forms)}")


def _terminal_uniform(mdp: TabularMDP, policy: np.ndarray) -> np.ndarray:
    """``policy`` with a uniform row at the terminal state (all its actions are the same).

    A tie-broken one-hot row there would make offline penalties tell the actions apart: CQL's
    fixed point on an absorbing zero-reward state with a non-uniform behaviour row lies above 0.
    """
    terminal = terminal_state(mdp)
    if terminal is not None:
        policy = policy.copy()
        policy[terminal] = 1.0 / mdp.num_actions
    return policy


def behavior_policy(mdp: TabularMDP, spec: str) -> np.ndarray:
    r"""The behaviour policy :math:`\pi_b` (S, A) named by ``spec``.

    Parameters
    ----------
    mdp : TabularMDP
    spec : str
        ``"uniform"`` (:math:`1/A` everywhere; :math:`1/A_s` over the :math:`A_s` feasible
        actions of s where some are infeasible); ``"optimal"`` (one-hot on the greedy action of
        :math:`Q^*` from :func:`exactrl.dp.policy_iteration`; actions whose :math:`Q^*` lies
        within the certified error of the maximum count as tied, and ties go to the lowest
        action); ``"epsilon:E"`` with E in [0, 1] (:math:`(1-E)\,\pi^* + E\,\pi_{\rm unif}`,
        :math:`\pi_{\rm unif}` the uniform spec); ``"always:A"`` (one-hot on action A in every
        state; A must be feasible in every state). ``optimal`` and ``epsilon:E`` are uniform at
        the terminal state, where every action is the same (a tie-broken one-hot row would let an
        offline penalty such as CQL's lift the terminal value above 0).

    Returns
    -------
    ndarray, shape (S, A)
        A row-stochastic float64 policy.

    Raises
    ------
    InvalidInputError
        For an unknown form (listing the valid ones), a bad argument, or ``always:A`` with A
        infeasible in some state (naming the first such state).
    UnsupportedDiscountError
        For ``optimal`` and ``epsilon:E`` when ``mdp.gamma = 1``.

    Examples
    --------
    On NChain (action 0 forward) the optimal policy goes forward in every state:

    >>> from exactrl import envs
    >>> mdp = envs.make("nchain")
    >>> behavior_policy(mdp, "optimal")[:, 0].tolist()
    [1.0, 1.0, 1.0, 1.0, 1.0]
    >>> bool(np.allclose(behavior_policy(mdp, "epsilon:0.1")[0], [0.95, 0.05], rtol=0, atol=1e-12))
    True
    >>> behavior_policy(mdp, "always:1")[:2].tolist()
    [[0.0, 1.0], [0.0, 1.0]]
    >>> behavior_policy(mdp, "greedy")  # doctest: +ELLIPSIS
    Traceback (most recent call last):
    ...
    exactrl.errors.InvalidInputError: unknown behaviour policy 'greedy'; valid: uniform, ...
    """
    _check_mdp(mdp, "behavior_policy")
    if not isinstance(spec, str):
        raise InvalidInputError(
            f"a behaviour policy spec must be a string ({', '.join(BEHAVIOR_POLICIES)}); "
            f"got {spec!r}"
        )
    S, A = mdp.num_states, mdp.num_actions
    name, colon, argument = spec.strip().partition(":")
    if name in ("uniform", "optimal"):
        if colon:
            raise InvalidInputError(
                f"behaviour policy {name!r} takes no argument; got {spec!r} (write {name!r})"
            )
        return (
            mdp.uniform_policy()
            if name == "uniform"
            else _terminal_uniform(mdp, _optimal_policy(mdp))
        )
    if name == "epsilon":
        try:
            epsilon = float(argument)
        except ValueError:
            epsilon = float("nan")
        if not 0.0 <= epsilon <= 1.0:
            raise InvalidInputError(
                f"epsilon:E needs a number E in [0, 1] (the weight of the uniform policy); "
                f"got {spec!r}, e.g. write epsilon:0.1"
            )
        # epsilon * actions / A_s: the bits of epsilon / A where every action is feasible.
        uniform_part = epsilon * mdp.actions / mdp.actions.sum(axis=1, keepdims=True)
        return _terminal_uniform(mdp, (1.0 - epsilon) * _optimal_policy(mdp) + uniform_part)
    if name == "always":
        try:
            action = int(argument)
        except ValueError:
            action = -1
        if not 0 <= action < A:
            raise InvalidInputError(
                f"always:A needs an action index A in [0, {A}) for this MDP's {A} actions; "
                f"got {spec!r}"
            )
        missing = np.flatnonzero(~mdp.actions[:, action])
        if missing.size:
            raise InvalidInputError(
                f"always:{action} takes action {action} in every state, but it is infeasible in "
                f"state {int(missing[0])} ({missing.size} such states); use uniform or "
                "epsilon:E, which range over each state's feasible actions"
            )
        policy = np.zeros((S, A))
        policy[:, action] = 1.0
        return policy
    raise _unknown_policy(spec.strip())


# --------------------------------------------------------------------------------------------
# the dataset
# --------------------------------------------------------------------------------------------


def _index_array(name: str, value) -> np.ndarray:
    """``value`` as int64, refusing booleans and non-integral numbers (no silent truncation)."""
    array = np.asarray(value)
    if array.dtype == bool or not (
        np.issubdtype(array.dtype, np.integer) or np.issubdtype(array.dtype, np.floating)
    ):
        raise InvalidInputError(f"Dataset.{name} must hold integers; got dtype {array.dtype}")
    if np.issubdtype(array.dtype, np.floating):
        bad = np.flatnonzero(~np.isfinite(array) | (array != np.round(array)))
        if bad.size:
            n = int(bad[0])
            raise InvalidInputError(
                f"Dataset.{name} must hold integers; {name}[{n}] = {float(array.ravel()[n])!r}"
            )
    return array.astype(np.int64)


def _bool_array(name: str, value) -> np.ndarray:
    array = np.asarray(value)
    if array.dtype != bool:
        if not np.issubdtype(array.dtype, np.number) or np.any((array != 0) & (array != 1)):
            raise InvalidInputError(
                f"Dataset.{name} must hold booleans (or 0/1); got dtype {array.dtype}"
            )
    return array.astype(bool)


@dataclasses.dataclass(frozen=True, eq=False)
class Dataset:
    r"""``N`` transitions in episodes, validated once (arrays are read-only).

    Attributes
    ----------
    s, a, s_next : ndarray of int64, shape (N,)
        States :math:`s_n` in [0, S), actions :math:`a_n` in [0, A), next states :math:`s'_n`.
    r : ndarray of float64, shape (N,)
        Rewards :math:`r_n` (finite).
    done : ndarray of bool, shape (N,)
        ``s_next`` is the terminal state, the last index ``S - 1``. A done transition ends its
        episode; where any transition is done, ``S - 1`` may be left only by zero-reward
        self-loops (an absorbing, zero-reward terminal).
    episode : ndarray of int64, shape (N,)
        The episode id of each transition: nonnegative and non-decreasing, so an episode's
        transitions are contiguous and in time order.
    num_states, num_actions : int
        S and A of the MDP the data come from.

    Raises
    ------
    InvalidInputError
        Naming the field, the first offending entry and its value.

    Examples
    --------
    >>> data = Dataset(s=[0, 1], a=[1, 1], r=[0.0, 1.0], s_next=[1, 2], done=[False, True],
    ...                episode=[0, 0], num_states=3, num_actions=2)
    >>> len(data), data.num_episodes, data.s.dtype
    (2, 1, dtype('int64'))
    >>> Dataset(s=[0, 1], a=[1, 1], r=[0.0, 1.0], s_next=[1, 2], done=[False, True],
    ...         episode=[1, 0], num_states=3, num_actions=2)  # doctest: +ELLIPSIS
    Traceback (most recent call last):
    ...
    exactrl.errors.InvalidInputError: Dataset.episode must be non-decreasing ...: episode[1] = 0 ...
    """

    s: np.ndarray
    a: np.ndarray
    r: np.ndarray
    s_next: np.ndarray
    done: np.ndarray
    episode: np.ndarray
    num_states: int
    num_actions: int

    def __post_init__(self) -> None:
        S = _check_int("Dataset.num_states", self.num_states, 1)
        A = _check_int("Dataset.num_actions", self.num_actions, 1)
        arrays = {
            "s": _index_array("s", self.s),
            "a": _index_array("a", self.a),
            "r": np.asarray(self.r, dtype=np.float64),
            "s_next": _index_array("s_next", self.s_next),
            "done": _bool_array("done", self.done),
            "episode": _index_array("episode", self.episode),
        }
        shapes = {name: value.shape for name, value in arrays.items()}
        if any(len(shape) != 1 for shape in shapes.values()) or len(set(shapes.values())) != 1:
            listed = ", ".join(f"{name} {shape}" for name, shape in shapes.items())
            raise InvalidInputError(
                f"Dataset fields must be 1-D arrays of one length N; got shapes {listed}"
            )
        for name, bound, label in (("s", S, "S"), ("a", A, "A"), ("s_next", S, "S")):
            values = arrays[name]
            bad = np.flatnonzero((values < 0) | (values >= bound))
            if bad.size:
                n = int(bad[0])
                raise InvalidInputError(
                    f"Dataset.{name} must lie in [0, {label}) = [0, {bound}): "
                    f"{name}[{n}] = {int(values[n])}"
                )
        r, episode = arrays["r"], arrays["episode"]
        if not np.all(np.isfinite(r)):
            n = int(np.flatnonzero(~np.isfinite(r))[0])
            raise InvalidInputError(f"Dataset.r must be finite; r[{n}] = {r[n]}")
        check_episode_ids("Dataset", episode)
        self._check_terminal(arrays, S)
        for name, value in arrays.items():
            object.__setattr__(self, name, _readonly(value))
        object.__setattr__(self, "num_states", S)
        object.__setattr__(self, "num_actions", A)

    @staticmethod
    def _check_terminal(arrays: dict[str, np.ndarray], S: int) -> None:
        """done means s_next = S - 1, ends the episode, and S - 1 is absorbing with zero reward."""
        s, r, s_next, done, episode = (arrays[k] for k in ("s", "r", "s_next", "done", "episode"))
        if not done.any():
            return
        terminal = S - 1
        bad = np.flatnonzero(done & (s_next != terminal))
        if bad.size:
            n = int(bad[0])
            raise InvalidInputError(
                f"Dataset.done[{n}] = True says s_next[{n}] is the terminal state, the last index "
                f"S - 1 = {terminal}; got s_next[{n}] = {int(s_next[n])}"
            )
        bad = np.flatnonzero(done[:-1] & (episode[1:] == episode[:-1]))
        if bad.size:
            n = int(bad[0])
            raise InvalidInputError(
                f"Dataset.done[{n}] = True ends episode {int(episode[n])}, but transition "
                f"{n + 1} continues it; give the transitions after a done a new episode id"
            )
        bad = np.flatnonzero((s == terminal) & ((s_next != terminal) | (r != 0.0)))
        if bad.size:
            n = int(bad[0])
            raise InvalidInputError(
                f"Dataset: the terminal state {terminal} (entered with done = True) must be "
                f"absorbing with zero reward; transition {n} leaves it to s_next = "
                f"{int(s_next[n])} with r = {r[n]}"
            )

    def __len__(self) -> int:
        return int(self.s.shape[0])

    @property
    def num_episodes(self) -> int:
        """The number of distinct episode ids."""
        return int(np.count_nonzero(np.diff(self.episode)) + 1) if len(self) else 0

    def save(self, path: str | os.PathLike) -> None:
        """Write the dataset to ``path`` (an ``.npz``, exactly that name), atomically.

        The file holds the six arrays, ``num_states`` and ``num_actions`` as 0-d integers and a
        format marker; :meth:`load` reads it back (``allow_pickle=False``) and validates it.

        >>> import os, tempfile
        >>> data = Dataset(s=[0], a=[1], r=[0.5], s_next=[0], done=[False], episode=[0],
        ...                num_states=1, num_actions=2)
        >>> path = os.path.join(tempfile.mkdtemp(), "data.npz")
        >>> data.save(path)
        >>> Dataset.load(path).r.tolist()
        [0.5]
        """
        arrays = {name: getattr(self, name) for name in _FIELDS}
        arrays["num_states"] = np.asarray(self.num_states, dtype=np.int64)
        arrays["num_actions"] = np.asarray(self.num_actions, dtype=np.int64)
        arrays[_FORMAT_KEY] = np.asarray(_FORMAT_VERSION, dtype=np.int64)
        with atomic_open(os.fspath(path), "wb") as file:
            np.savez(file, **arrays)

    @classmethod
    def load(cls, path: str | os.PathLike) -> Dataset:
        """Read a dataset written by :meth:`save`, validated like a new :class:`Dataset`.

        Raises
        ------
        InvalidInputError
            A missing or unreadable file, a missing key, or arrays that break a rule of
            :class:`Dataset`; the message starts with the path.

        >>> Dataset.load("no/such/data.npz")
        Traceback (most recent call last):
        ...
        exactrl.errors.InvalidInputError: no such file: 'no/such/data.npz'; give the path of \
a dataset .npz written by Dataset.save
        """
        path = os.fspath(path)
        arrays = read_arrays(
            path, what="a dataset .npz written by Dataset.save", writer="Dataset.save"
        )
        needed = (*_FIELDS, "num_states", "num_actions")
        missing = [key for key in needed if key not in arrays]
        if missing:
            hint = (
                " (this looks like an MDP file: pass it as ENV, not as a dataset)"
                if "r" in arrays and ("P" in arrays or "P_data" in arrays)
                else ""
            )
            raise InvalidInputError(
                f"{path}: not an exactrl dataset: missing {', '.join(missing)}; keys present: "
                f"{', '.join(sorted(arrays)) or 'none'}{hint}"
            )
        sizes = {}
        for key in ("num_states", "num_actions"):
            value = arrays[key]
            if value.shape != () or not np.issubdtype(value.dtype, np.integer):
                raise InvalidInputError(
                    f"{path}: {key} must be a 0-d integer; got dtype {value.dtype}, "
                    f"shape {value.shape}"
                )
            sizes[key] = int(value)
        try:
            return cls(**{key: arrays[key] for key in _FIELDS}, **sizes)
        except InvalidInputError as error:
            raise InvalidInputError(f"{path}: {error}") from None


def check_episode_ids(owner: str, episode: np.ndarray) -> None:
    """Episode ids are nonnegative and non-decreasing (each episode contiguous, in time order);
    one error line naming ``owner`` and the first offending entry."""
    if episode.size and episode.min() < 0:
        n = int(np.flatnonzero(episode < 0)[0])
        raise InvalidInputError(
            f"{owner}.episode must be nonnegative; episode[{n}] = {int(episode[n])}"
        )
    drops = np.flatnonzero(np.diff(episode) < 0)
    if drops.size:
        n = int(drops[0]) + 1
        raise InvalidInputError(
            f"{owner}.episode must be non-decreasing (each episode contiguous): "
            f"episode[{n}] = {int(episode[n])} < episode[{n - 1}] = {int(episode[n - 1])}; "
            "sort the transitions by episode"
        )


def _concatenate(parts: list[Dataset]) -> Dataset:
    """One dataset of ``parts`` in order, their episode ids renumbered 0, 1, ... ."""
    fields = {name: [] for name in _FIELDS}
    offset = 0
    for part in parts:
        for name in _FIELDS[:-1]:
            fields[name].append(getattr(part, name))
        ids = np.unique(part.episode, return_inverse=True)[1]
        fields["episode"].append(ids + offset)
        offset += part.num_episodes
    return Dataset(
        **{name: np.concatenate(values) for name, values in fields.items()},
        num_states=parts[0].num_states,
        num_actions=parts[0].num_actions,
    )


# --------------------------------------------------------------------------------------------
# generation
# --------------------------------------------------------------------------------------------


@dataclasses.dataclass(frozen=True)
class _RowSampler:
    """Column draws from the rows of a row-stochastic CSR matrix, vectorized over a batch.

    The inverse-CDF lookup of :func:`exactrl.sampling.sample_transitions` (which does it inline
    for ``P``), here for any matrix: ``pi_b`` (S, A), ``P`` (S·A, S) and ``nu0`` (1, S). Uses its
    helpers ``_inverse_cdf`` and ``_last_positive``, so stored zeros are never drawn.
    """

    matrix: sp.csr_matrix
    cumulative: np.ndarray
    last: np.ndarray

    @classmethod
    def of(cls, matrix) -> _RowSampler:
        matrix = sp.csr_matrix(matrix)
        return cls(matrix, np.cumsum(matrix.data), _last_positive(matrix))

    def draw(self, rows: np.ndarray, rng: np.random.Generator) -> np.ndarray:
        indptr, C = self.matrix.indptr, self.cumulative
        start, end = indptr[rows], indptr[rows + 1]
        before = np.where(start > 0, C[np.maximum(start - 1, 0)], 0.0)
        targets = before + rng.random(rows.size) * (C[end - 1] - before)
        return self.matrix.indices[_inverse_cdf(C, targets, self.last[rows])]


def default_horizon(mdp: TabularMDP) -> int:
    r"""The default episode length :math:`\min(4S, 1000)` (:data:`MAX_DEFAULT_HORIZON`).

    :math:`4S` always fits the optimal path of a deterministic maze (at most :math:`S - 1` moves)
    and lets uniform walks cover a small maze (see the module docstring); the cap keeps a
    default dataset of a large MDP at most :math:`10^5` transitions per 100 episodes.

    >>> from exactrl import envs
    >>> default_horizon(envs.make("gridmaze:map=umaze"))
    144
    """
    return min(4 * _check_mdp(mdp, "default_horizon").num_states, MAX_DEFAULT_HORIZON)


def generate_dataset(
    mdp: TabularMDP, pi_b: np.ndarray, *, episodes: int, horizon: int, seed: int
) -> Dataset:
    r"""Roll out ``episodes`` episodes of :math:`\pi_b` from :math:`\nu_0`, all at once.

    .. math::

        s_0 \sim \nu_0,\quad a_t \sim \pi_b(\cdot\mid s_t),\quad
        s_{t+1} \sim P(\cdot\mid s_t, a_t),\quad
        r_t = R(s_t, a_t, s_{t+1}) \text{ (or } r(s_t, a_t) \text{ without } R),

    until the terminal state is entered (``done = True``) or ``horizon`` steps are taken.

    Parameters
    ----------
    mdp : TabularMDP
    pi_b : ndarray, shape (S, A)
        The behaviour policy, row-stochastic (e.g. from :func:`behavior_policy`).
    episodes : int
        Number of episodes, at least 1; every one has at least one transition.
    horizon : int
        Most steps per episode, at least 1.
    seed : int
        Seed of ``numpy.random.default_rng``; the same seed gives the same dataset.

    Returns
    -------
    Dataset
        Episode ids ``0 .. episodes - 1``, each episode's transitions contiguous, in time order.

    Examples
    --------
    Lineworld's always-left behaviour: every episode is one step left, -1, into the terminal.

    >>> from exactrl import envs
    >>> mdp = envs.make("lineworld:n=4")
    >>> data = generate_dataset(mdp, behavior_policy(mdp, "always:0"), episodes=3, horizon=10,
    ...                         seed=0)
    >>> data.s.tolist(), data.r.tolist(), data.s_next.tolist(), data.done.tolist()
    ([0, 0, 0], [-1.0, -1.0, -1.0], [4, 4, 4], [True, True, True])
    """
    _check_mdp(mdp, "generate_dataset")
    pi_b = dp._check_policy(mdp, pi_b, "pi_b")
    episodes = _check_int("episodes", episodes, 1)
    horizon = _check_int("horizon", horizon, 1)
    seed = _check_int("seed", seed, 0)
    rng = np.random.default_rng(seed)
    S, A = mdp.num_states, mdp.num_actions
    terminal = terminal_state(mdp)
    policy = _RowSampler.of(pi_b)
    kernel = _RowSampler.of(mdp.P)
    live = np.arange(episodes)
    state = _RowSampler.of(mdp.nu0[None, :]).draw(np.zeros(episodes, dtype=np.int64), rng)
    steps: list[tuple[np.ndarray, ...]] = []
    for _ in range(horizon):
        action = policy.draw(state, rng)
        pairs = state * A + action
        s_next = kernel.draw(pairs, rng)
        reward = mdp.r[state, action] if mdp.R is None else _lookup(mdp.R, pairs, s_next, S)
        done = np.zeros(live.size, dtype=bool) if terminal is None else s_next == terminal
        steps.append((live, state, action, reward, s_next, done))
        live, state = live[~done], s_next[~done]
        if live.size == 0:
            break
    episode, s, a, r, s_next, done = (np.concatenate(column) for column in zip(*steps, strict=True))
    order = np.argsort(episode, kind="stable")  # time-major -> episode-major, time order kept
    return Dataset(
        s=s[order],
        a=a[order],
        r=r[order],
        s_next=s_next[order],
        done=done[order],
        episode=episode[order],
        num_states=S,
        num_actions=A,
    )


def iql_maze_dataset(
    mdp: TabularMDP, *, random_episodes: int = 99, horizon: int | None = None, seed: int = 0
) -> Dataset:
    r"""The IQL toy-maze data: 1 optimal trajectory, then ``random_episodes`` uniform ones.

    Kostrikov et al. (2022), Fig. 2, on ``gridmaze:map=umaze`` (defined for any MDP). Episode 0
    follows ``behavior_policy(mdp, "optimal")`` — on a maze without slip, a shortest path into
    the goal — and episodes ``1 .. random_episodes`` the uniform policy. The two parts use
    independent streams of one ``numpy.random.SeedSequence(seed)``.

    Parameters
    ----------
    mdp : TabularMDP
    random_episodes : int
        Uniform-random episodes after the optimal one, at least 0.
    horizon : int, optional
        Most steps per episode; :func:`default_horizon` (4S, 144 on the U-maze) if omitted.
    seed : int

    Examples
    --------
    >>> from exactrl import envs
    >>> data = iql_maze_dataset(envs.make("gridmaze:map=umaze"))
    >>> first = data.episode == 0  # the optimal episode: 16 moves into the goal
    >>> data.num_episodes, int(first.sum()), bool(data.done[first][-1]), data.r[first].sum()
    (100, 16, True, np.float64(10.0))
    """
    _check_mdp(mdp, "iql_maze_dataset")
    random_episodes = _check_int("random_episodes", random_episodes, 0)
    horizon = default_horizon(mdp) if horizon is None else _check_int("horizon", horizon, 1)
    seed = _check_int("seed", seed, 0)
    optimal_seed, random_seed = (int(v) for v in np.random.SeedSequence(seed).generate_state(2))
    parts = [
        generate_dataset(
            mdp, behavior_policy(mdp, "optimal"), episodes=1, horizon=horizon, seed=optimal_seed
        )
    ]
    if random_episodes:
        uniform = behavior_policy(mdp, "uniform")
        parts.append(
            generate_dataset(
                mdp, uniform, episodes=random_episodes, horizon=horizon, seed=random_seed
            )
        )
    return _concatenate(parts)


# --------------------------------------------------------------------------------------------
# specs
# --------------------------------------------------------------------------------------------


def _options(spec: str, items: list[str], valid: tuple[str, ...]) -> dict[str, int]:
    """``key=value`` items of a dataset spec as integers, each key in ``valid`` at most once."""
    options: dict[str, int] = {}
    for item in items:
        key, equals, text = (part.strip() for part in item.partition("="))
        if not equals or not key:
            raise InvalidInputError(
                f"dataset spec {spec!r}: {item.strip()!r} is not key=value; valid keys: "
                f"{', '.join(valid)}"
            )
        if key not in valid:
            close = difflib.get_close_matches(key, valid, n=1)
            hint = f"did you mean {close[0]!r}? " if close else ""
            raise InvalidInputError(
                f"dataset spec {spec!r}: unknown key {key!r}; {hint}valid keys: {', '.join(valid)}"
            )
        if key in options:
            raise InvalidInputError(f"dataset spec {spec!r}: key {key!r} given twice")
        try:
            options[key] = int(text)
        except ValueError:
            raise InvalidInputError(
                f"dataset spec {spec!r}: {key} must be an integer; got {key}={text!r}"
            ) from None
    return options


def dataset_from_spec(mdp: TabularMDP, spec: str) -> Dataset:
    """The dataset a spec names (the command line's ``--dataset SPEC``).

    Forms:

    - ``umaze-iql`` or ``iql``, optionally ``,random_episodes=N,horizon=H,seed=S``:
      :func:`iql_maze_dataset`;
    - ``PATH.npz``: :meth:`Dataset.load`, checked against the sizes of ``mdp`` (and its
      infeasible actions, which the data must never take);
    - ``POLICY[,episodes=N][,horizon=H][,seed=S]`` with ``POLICY`` a :func:`behavior_policy`
      spec: :func:`generate_dataset` with ``episodes`` :data:`DEFAULT_EPISODES` = 100,
      ``horizon`` :func:`default_horizon` and ``seed`` 0 unless given.

    Examples
    --------
    >>> from exactrl import envs
    >>> mdp = envs.make("nchain")
    >>> data = dataset_from_spec(mdp, "epsilon:0.2,episodes=10,horizon=5,seed=1")
    >>> len(data), data.num_episodes
    (50, 10)
    >>> dataset_from_spec(mdp, "uniform,episode=10")
    Traceback (most recent call last):
    ...
    exactrl.errors.InvalidInputError: dataset spec 'uniform,episode=10': unknown key 'episode'; \
did you mean 'episodes'? valid keys: episodes, horizon, seed
    """
    _check_mdp(mdp, "dataset_from_spec")
    if not isinstance(spec, str) or not spec.strip():
        raise InvalidInputError(
            f"a dataset spec must be a non-empty string (umaze-iql, PATH.npz or "
            f"POLICY[,episodes=N][,horizon=H][,seed=S]); got {spec!r}"
        )
    text = spec.strip()
    S, A = mdp.num_states, mdp.num_actions
    if text.lower().endswith(".npz"):
        data = Dataset.load(text)
        if (data.num_states, data.num_actions) != (S, A):
            raise InvalidInputError(
                f"{text}: the dataset has S = {data.num_states}, A = {data.num_actions}, but the "
                f"MDP has S = {S}, A = {A}; pass the environment the data were generated from"
            )
        if mdp.has_infeasible:
            feasible_actions(data, mdp.actions, text)
        return data
    head, *items = text.split(",")
    head = head.strip()
    if head in IQL_SPECS:
        options = _options(spec, items, ("random_episodes", "horizon", "seed"))
        return iql_maze_dataset(mdp, **options)
    if head.partition(":")[0] not in {form.partition(":")[0] for form in BEHAVIOR_POLICIES}:
        raise _unknown_policy(head, ("umaze-iql", "PATH.npz"))
    options = _options(spec, items, ("episodes", "horizon", "seed"))
    return generate_dataset(
        mdp,
        behavior_policy(mdp, head),
        episodes=options.get("episodes", DEFAULT_EPISODES),
        horizon=options.get("horizon", default_horizon(mdp)),
        seed=options.get("seed", 0),
    )


# --------------------------------------------------------------------------------------------
# the empirical MDP
# --------------------------------------------------------------------------------------------


def feasible_actions(dataset: Dataset, actions, where: str) -> np.ndarray:
    """The (S, A) feasibility mask ``actions`` (all True if None), checked against ``dataset``:
    the right shape, boolean, at least one feasible action per state, and no transition of the
    data taking an infeasible action (InvalidInputError naming the first)."""
    S, A = dataset.num_states, dataset.num_actions
    if actions is None:
        return np.ones((S, A), dtype=bool)
    mask = np.asarray(actions)
    if mask.shape != (S, A) or mask.dtype != bool:
        raise InvalidInputError(
            f"{where}: actions must be the bool feasibility mask (S, A) = ({S}, {A}) of the MDP "
            f"the data come from (mdp.actions); got dtype {mask.dtype}, shape {mask.shape}"
        )
    empty = np.flatnonzero(~mask.any(axis=1))
    if empty.size:
        raise InvalidInputError(
            f"{where}: actions must leave every state a feasible action; state {int(empty[0])} "
            "has none"
        )
    bad = np.flatnonzero(~mask[dataset.s, dataset.a])
    if bad.size:
        n = int(bad[0])
        raise InvalidInputError(
            f"{where}: transition {n} takes action a = {int(dataset.a[n])} in state s = "
            f"{int(dataset.s[n])}, which is infeasible there ({bad.size} such transitions); "
            "the data must come from this MDP"
        )
    return mask.copy()


@dataclasses.dataclass(frozen=True, eq=False)
class EmpiricalMDP:
    r"""The count-based model of a dataset and what the data cover (arrays read-only).

    Attributes
    ----------
    mdp : TabularMDP
        :math:`\hat P`, :math:`\hat R`, :math:`\hat r` from the counts; unseen pairs and states
        never left are zero-reward self-loops (module docstring).
    pi_b : ndarray, shape (S, A)
        :math:`\hat\pi_b(a\mid s) = n(s, a)/n(s)`: zero on unseen pairs of states that were left,
        uniform over the feasible actions on states never left.
    counts : ndarray of int64, shape (S, A)
        :math:`n(s, a)`.
    seen : ndarray of bool, shape (S, A)
        :math:`n(s, a) > 0`. The infeasible pairs (``mdp.actions`` False, when the mask was
        given) are never seen.
    left : ndarray of bool, shape (S,)
        :math:`n(s) > 0`: the data hold a transition out of s.
    """

    mdp: TabularMDP
    pi_b: np.ndarray
    counts: np.ndarray
    seen: np.ndarray
    left: np.ndarray

    @property
    def unseen(self) -> np.ndarray:
        """The feasible pairs not seen (``~seen`` without infeasible pairs): the zero-reward
        self-loop fill."""
        return ~self.seen & self.mdp.actions

    @property
    def never_left(self) -> np.ndarray:
        """``~left``: the states treated as terminal (self-loops, uniform ``pi_b`` row)."""
        return ~self.left


def empirical_mdp(
    dataset: Dataset,
    *,
    gamma: float,
    nu0: np.ndarray | None = None,
    actions: np.ndarray | None = None,
) -> EmpiricalMDP:
    r"""The empirical MDP :math:`(\hat P, \hat R, \hat r)` and :math:`\hat\pi_b` of ``dataset``.

    Parameters
    ----------
    dataset : Dataset
        At least one transition.
    gamma : float
        The discount of the returned MDP.
    nu0 : ndarray, shape (S,), optional
        Its start distribution (pass the true one, ``mdp.nu0``, where it is known); the empirical
        distribution of the episodes' first states if omitted.
    actions : ndarray of bool, shape (S, A), optional
        The feasibility mask of the MDP the data come from (``mdp.actions``): its infeasible
        pairs stay infeasible in the empirical MDP. All pairs feasible if omitted.

    Returns
    -------
    EmpiricalMDP
        See the module docstring for the estimates, the fill of unseen rows and the masks.

    Examples
    --------
    Lineworld with always-left data sees one pair, (0, left); every other state is never left.

    >>> from exactrl import envs
    >>> line = envs.make("lineworld:n=3")
    >>> data = generate_dataset(line, behavior_policy(line, "always:0"), episodes=5, horizon=10,
    ...                         seed=0)
    >>> model = empirical_mdp(data, gamma=0.9, nu0=line.nu0)
    >>> model.seen.astype(int).tolist(), model.left.tolist()
    ([[1, 0], [0, 0], [0, 0], [0, 0]], [True, False, False, False])
    >>> model.pi_b.tolist()
    [[1.0, 0.0], [0.5, 0.5], [0.5, 0.5], [0.5, 0.5]]
    >>> model.mdp.r[0].tolist(), model.mdp.dense_P()[0].tolist()
    ([-1.0, 0.0], [[0.0, 0.0, 0.0, 1.0], [1.0, 0.0, 0.0, 0.0]])
    """
    if not isinstance(dataset, Dataset):
        raise InvalidInputError(
            f"empirical_mdp needs a Dataset (see generate_dataset); got {type(dataset).__name__}"
        )
    if len(dataset) == 0:
        raise InvalidInputError("empirical_mdp needs at least one transition; got N = 0")
    S, A = dataset.num_states, dataset.num_actions
    feasible = feasible_actions(dataset, actions, "empirical_mdp")
    pairs = dataset.s * A + dataset.a
    counts = np.bincount(pairs, minlength=S * A)
    reward_sums = np.bincount(pairs, weights=dataset.r, minlength=S * A)

    # n(s, a, s') and the reward sums per (s, a, s'), by the sorted flat key (s*A + a)*S + s'.
    keys, inverse, n_sas = np.unique(
        pairs * S + dataset.s_next, return_inverse=True, return_counts=True
    )
    R_sums = np.bincount(inverse, weights=dataset.r, minlength=keys.size)
    rows, cols = np.divmod(keys, S)
    P_values, R_values = n_sas / counts[rows], R_sums / n_sas

    # Unseen pairs (all pairs of a state never left among them): a zero-reward self-loop.
    unseen = np.flatnonzero(counts == 0)
    rows = np.concatenate([rows, unseen])
    cols = np.concatenate([cols, unseen // A])
    P_values = np.concatenate([P_values, np.ones(unseen.size)])
    R_values = np.concatenate([R_values, np.zeros(unseen.size)])
    P = sp.csr_matrix((P_values, (rows, cols)), shape=(S * A, S))
    R = sp.csr_matrix((R_values, (rows, cols)), shape=(S * A, S))
    r = np.divide(reward_sums, counts, out=np.zeros(S * A), where=counts > 0).reshape(S, A)

    counts = counts.reshape(S, A)
    visits = counts.sum(axis=1)
    left = visits > 0
    pi_b = feasible / feasible.sum(axis=1, keepdims=True)  # uniform over the feasible actions
    pi_b[left] = counts[left] / visits[left, None]
    if nu0 is None:
        firsts = dataset.s[np.r_[0, np.flatnonzero(np.diff(dataset.episode)) + 1]]
        nu0 = np.bincount(firsts, minlength=S) / firsts.size
    name = f"empirical(N={len(dataset)}, episodes={dataset.num_episodes})"
    model = TabularMDP(
        P=P,
        r=r,
        R=R,
        gamma=gamma,
        nu0=nu0,
        name=name,
        actions=None if actions is None else feasible,
    )
    return EmpiricalMDP(
        mdp=model,
        pi_b=_readonly(pi_b),
        counts=_readonly(counts),
        seen=_readonly(counts > 0),
        left=_readonly(left),
    )
