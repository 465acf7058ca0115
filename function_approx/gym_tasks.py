r"""CartPole-v1 (gymnasium): behaviour policies of stated quality, offline datasets, roll-outs.

The vector task of issue 9: Q-REPS and REPS run online on CartPole-v1, IQL/EIQL/CQL/BC train on
an offline CartPole dataset collected here. This module is numpy-only (no torch); the trainer
turns its arrays into a ``Batch``.

The environment
---------------
``gymnasium.make("CartPole-v1")``: observation :math:`s = (x, \dot x, \theta, \dot\theta)`
(float32, shape (4,)), actions 0 (push left, force :math:`-10` N) and 1 (push right,
:math:`+10` N), reward 1 on every step, including the one that ends the episode. An episode
**terminates** when :math:`|x| > 2.4` or :math:`|\theta| > 12°` (the pole fell or the cart left
the track: a true terminal, :math:`V = 0` after it) and is **truncated** by the time limit after
500 steps (not a terminal: the state has a value). So a return is the number of steps, 500 at best.

Behaviour policies
------------------
All are :class:`LinearPolicy`: push right iff :math:`w^\top s + b > 0`, and with probability
``epsilon`` a uniform random action instead, i.e.
:math:`\pi(a\mid s) = (1-\epsilon)\,1\{a = 1\{w^\top s + b > 0\}\} + \epsilon/2`.

- ``expert``: :math:`w = -K`, the sign of the LQR force of the cart-pole linearized at the
  upright equilibrium (:func:`lqr_gain`); deterministic.
- ``medium``: a **biased** angle PD controller, :math:`w = (0, 0, 1, 0.2)`, :math:`b = -0.03`,
  :math:`\epsilon = 0.2`. It ignores the cart and balances the pole about a tilt of 0.03 rad, so
  the cart accelerates to the right (:math:`\ddot x \approx g \tan 0.03`) until it leaves the
  track: every episode terminates at :math:`x > 2.4`, after about 230 steps. The bias is in the
  controller, not in the noise: the greedy policy (BC's argmax) makes the same mistake
  (:math:`\epsilon = 0`: 253.1 ± 16.4 over 20 episodes, seed 0), while the uniform actions give
  the data both actions in the states it visits.
- ``random``: uniform (:math:`\epsilon = 1`).
- ``medium-expert`` (datasets only): the first half of the episodes from ``medium``, the rest from
  ``expert`` (as D4RL's medium-expert).

Measured returns (``python -m function_approx.gym_tasks --episodes E``, which runs
``evaluate_policy(behavior_policy(name), E, seed=0)``; mean ± std over the episodes):

=========  =================  ===========  =================  ===========
policy     20 episodes        min - max    1000 episodes      min - max
=========  =================  ===========  =================  ===========
expert     500.0 ± 0.0        500 - 500    500.0 ± 0.0        500 - 500
medium     228.7 ± 31.3       160 - 299    229.3 ± 35.2       24 - 467
random     23.0 ± 7.4         13 - 39      22.3 ± 11.2        8 - 89
=========  =================  ===========  =================  ===========

The reference returns of normalized scores, :data:`R_RANDOM` and :data:`R_EXPERT`, are the
1000-episode means: :math:`\mathrm{normalized} = (R - R_{\rm random}) / (R_{\rm expert} -
R_{\rm random})` (:func:`normalized_return`).

Discount convention
-------------------
:math:`d_n = \gamma\,(1 - \mathrm{terminated}_n)`: a terminated transition has no successor
value; a truncated one **bootstraps** from ``next_obs`` (the time limit is not part of the MDP).
Hence a value learned from these data estimates the infinite-horizon value, and the
Monte-Carlo return of a 500-step episode (:func:`discounted_returns`) falls short of it by at most
:math:`\gamma^{500} r_{\max}/(1-\gamma)` (0.66 at :math:`\gamma = 0.99`).

Randomness
----------
:func:`collect_episodes` draws everything from one :class:`numpy.random.Generator`: per episode
the reset seed (``rng.integers(2**31)``), then one ``rng.random()`` per step for a policy that
returns action probabilities (none for one that returns an action). Saving
``rng.bit_generator.state`` between calls is therefore enough to resume bit-identically, and
collecting ``E1`` then ``E2`` episodes gives the transitions of ``E1 + E2`` at once.

References
----------
Barto, Sutton & Anderson (1983), "Neuronlike adaptive elements that can solve difficult learning
control problems" (the dynamics); Florian (2007), "Correct equations for the dynamics of the
cart-pole system" (the linearization of :func:`linear_dynamics`); validating-logistic-q-learning
§IV-V (the online Q-REPS/REPS setup: each iteration runs the current policy for an episode and
optimizes on its transitions); Fu et al. (2020), D4RL (medium / medium-expert datasets and
normalized scores).
"""

from __future__ import annotations

import argparse
import dataclasses
import difflib
import json
import os
from collections.abc import Callable, Sequence

import gymnasium
import numpy as np
import scipy.linalg

import exactrl
from exactrl._atomic import atomic_open
from exactrl.datasets import _check_int, _options, check_episode_ids
from exactrl.envs.npz import read_arrays
from exactrl.errors import InvalidInputError

__all__ = [
    "DEFAULT_EPISODES",
    "ENV_ID",
    "NUM_ACTIONS",
    "OBS_DIM",
    "OBS_SCALE",
    "POLICIES",
    "QUALITIES",
    "R_EXPERT",
    "R_RANDOM",
    "GymDataset",
    "LinearPolicy",
    "batch_arrays",
    "behavior_policy",
    "collect_episodes",
    "discounted_returns",
    "evaluate_policy",
    "gym_dataset_from_spec",
    "linear_dynamics",
    "lqr_gain",
    "make_dataset",
    "normalized_return",
    "returns_to_go",
]

ENV_ID = "CartPole-v1"
OBS_DIM = 4
NUM_ACTIONS = 2
#: ``TrainConfig.obs_scale`` for CartPole (cart position, velocity, pole angle, angular
#: velocity): about the spread of each coordinate before termination. PyTorch's default first
#: layer (weights and biases uniform in +-1/2 for 4 inputs) on raw observations sees the pole
#: angle (|theta| < 0.21 rad, std 0.018 under ``medium``) only through pre-activations of
#: ~0.01 against biases of ~0.25: the frozen 200x2 features hardly depend on it (measured on 20
#: ``medium`` episodes: feature std over states / mean |feature| = 0.58 raw, 0.75 scaled).
OBS_SCALE = (0.5, 0.5, 0.05, 0.5)
#: Episodes of a dataset when the spec does not say.
DEFAULT_EPISODES = 100

#: Mean return of ``random`` over 1000 episodes, ``evaluate_policy(behavior_policy("random"),
#: 1000, seed=0)`` (``python -m function_approx.gym_tasks --episodes 1000``; std 11.186).
R_RANDOM = 22.271
#: Mean return of ``expert`` over 1000 episodes, the same command (every episode reaches 500).
R_EXPERT = 500.0

_FORMAT_KEY = "exactrl_gym_dataset"
_FORMAT_VERSION = 1
_ARRAYS = ("obs", "action", "reward", "next_obs", "terminated", "truncated", "episode")
#: Probabilities returned by a policy must sum to 1 within this (float32 softmax roundoff).
_PROB_ATOL = 1e-5


# --------------------------------------------------------------------------------------------
# the expert: LQR on the linearized cart-pole
# --------------------------------------------------------------------------------------------
def linear_dynamics() -> tuple[np.ndarray, np.ndarray]:
    r"""The Euler-discretized CartPole dynamics linearized at the upright rest state.

    With total mass :math:`M = m_c + m_p`, half pole length :math:`l` and force :math:`u`,
    gymnasium's equations (Florian 2007, with :math:`\mu = 0`) at :math:`\theta = \dot\theta = 0`
    give :math:`\ddot\theta = (g\theta - u/M)/L`, :math:`L = l (4/3 - m_p/M)`, and
    :math:`\ddot x = u/M - m_p l \ddot\theta / M`; the Euler step of length :math:`\tau` is
    :math:`s_{t+1} = A s_t + B u_t`. The constants are read from gymnasium's ``CartPoleEnv``.

    Returns
    -------
    A : ndarray, shape (4, 4)
    B : ndarray, shape (4, 1)

    Examples
    --------
    >>> A, B = linear_dynamics()
    >>> bool(A[3, 2] > 0 and B[3, 0] < 0)  # gravity tips the pole; pushing right rights it
    True
    """
    env = gymnasium.make(ENV_ID).unwrapped
    g, m_c, m_p, half, tau = env.gravity, env.masscart, env.masspole, env.length, env.tau
    M = m_c + m_p
    L = half * (4.0 / 3.0 - m_p / M)
    continuous_A = np.zeros((4, 4))
    continuous_B = np.zeros((4, 1))
    continuous_A[0, 1] = continuous_A[2, 3] = 1.0
    continuous_A[3, 2] = g / L
    continuous_B[3, 0] = -1.0 / (M * L)
    continuous_A[1, 2] = -m_p * half * continuous_A[3, 2] / M
    continuous_B[1, 0] = 1.0 / M - m_p * half * continuous_B[3, 0] / M
    return np.eye(4) + tau * continuous_A, tau * continuous_B


def lqr_gain(
    state_cost: Sequence[float] = (1.0, 1.0, 10.0, 1.0), force_cost: float = 1.0
) -> np.ndarray:
    r"""The discrete LQR gain :math:`K` of :func:`linear_dynamics`: :math:`u_t = -K s_t`.

    :math:`K = (R + B^\top P B)^{-1} B^\top P A` with :math:`P` the solution of the discrete
    algebraic Riccati equation for :math:`\sum_t s_t^\top Q s_t + R u_t^2`,
    :math:`Q = \mathrm{diag}(\text{state\_cost})`, :math:`R = \text{force\_cost}`. The expert
    pushes in the direction of :math:`-K s` (bang-bang: only the sign of the force is chosen).

    Returns
    -------
    ndarray, shape (4,)

    Examples
    --------
    >>> A, B = linear_dynamics()
    >>> K = lqr_gain()
    >>> bool(np.abs(np.linalg.eigvals(A - B @ K[None, :])).max() < 1)  # closed loop stable
    True
    """
    A, B = linear_dynamics()
    Q = np.diag(np.asarray(state_cost, dtype=np.float64))
    R = np.array([[float(force_cost)]])
    P = scipy.linalg.solve_discrete_are(A, B, Q, R)
    return np.linalg.solve(R + B.T @ P @ B, B.T @ P @ A)[0]


# --------------------------------------------------------------------------------------------
# behaviour policies
# --------------------------------------------------------------------------------------------
@dataclasses.dataclass(frozen=True)
class LinearPolicy:
    r"""Push right iff :math:`w^\top s + b > 0`; with probability ``epsilon`` a uniform action.

    Calling it on observations of shape (..., 4) gives the action probabilities (..., 2):
    :math:`\pi(a\mid s) = (1-\epsilon)\,1\{a = 1\{w^\top s + b > 0\}\} + \epsilon/2`.

    Attributes
    ----------
    weights : tuple of 4 floats
        :math:`w`, on :math:`(x, \dot x, \theta, \dot\theta)`.
    bias : float
        :math:`b`.
    epsilon : float
        In [0, 1].

    Examples
    --------
    >>> policy = LinearPolicy(weights=(0.0, 0.0, 1.0, 0.0), epsilon=0.2)
    >>> policy(np.array([0.0, 0.0, 0.1, 0.0], dtype=np.float32)).tolist()
    [0.1, 0.9]
    """

    weights: tuple[float, ...]
    bias: float = 0.0
    epsilon: float = 0.0

    def __post_init__(self) -> None:
        weights = tuple(float(w) for w in self.weights)
        if len(weights) != OBS_DIM or not all(np.isfinite(weights)):
            raise InvalidInputError(
                f"LinearPolicy.weights must be {OBS_DIM} finite numbers; got {self.weights!r}"
            )
        if not np.isfinite(self.bias):
            raise InvalidInputError(f"LinearPolicy.bias must be finite; got {self.bias!r}")
        if not 0.0 <= self.epsilon <= 1.0:
            raise InvalidInputError(
                f"LinearPolicy.epsilon must lie in [0, 1]; got epsilon = {self.epsilon!r}"
            )
        object.__setattr__(self, "weights", weights)
        object.__setattr__(self, "bias", float(self.bias))
        object.__setattr__(self, "epsilon", float(self.epsilon))

    def __call__(self, obs: np.ndarray) -> np.ndarray:
        right = (np.asarray(obs, dtype=np.float64) @ np.asarray(self.weights) + self.bias) > 0
        greedy = np.stack([~right, right], axis=-1).astype(np.float64)
        return (1.0 - self.epsilon) * greedy + self.epsilon / NUM_ACTIONS

    def params(self) -> dict:
        """The parameters as a JSON-ready dict (for dataset metadata)."""
        return {"weights": list(self.weights), "bias": self.bias, "epsilon": self.epsilon}


def _medium() -> LinearPolicy:
    return LinearPolicy(weights=(0.0, 0.0, 1.0, 0.2), bias=-0.03, epsilon=0.2)


#: The behaviour policies by name (built on demand: the expert solves a Riccati equation).
POLICIES: dict[str, Callable[[], LinearPolicy]] = {
    "expert": lambda: LinearPolicy(weights=tuple(-lqr_gain())),
    "medium": _medium,
    "random": lambda: LinearPolicy(weights=(0.0,) * OBS_DIM, epsilon=1.0),
}
#: The dataset qualities: a policy of :data:`POLICIES`, or ``medium-expert``.
QUALITIES = (*POLICIES, "medium-expert")


def _unknown(what: str, name: object, valid: Sequence[str]) -> InvalidInputError:
    close = difflib.get_close_matches(str(name), valid, n=1)
    hint = f"did you mean {close[0]!r}? " if close else ""
    return InvalidInputError(f"unknown {what} {name!r}; {hint}valid: {', '.join(valid)}")


def behavior_policy(name: str) -> LinearPolicy:
    """The behaviour policy ``name`` of :data:`POLICIES` (``expert``, ``medium``, ``random``).

    >>> behavior_policy("medium").epsilon
    0.2
    >>> behavior_policy("expret")
    Traceback (most recent call last):
    ...
    exactrl.errors.InvalidInputError: unknown CartPole behaviour policy 'expret'; did you mean \
'expert'? valid: expert, medium, random
    """
    if name not in POLICIES:
        raise _unknown("CartPole behaviour policy", name, tuple(POLICIES))
    return POLICIES[name]()


# --------------------------------------------------------------------------------------------
# the dataset container
# --------------------------------------------------------------------------------------------
def _float_array(
    name: str, value, shape_tail: tuple[int, ...], dtype, owner: str = "GymDataset"
) -> np.ndarray:
    try:
        array = np.asarray(value, dtype=dtype)
    except (TypeError, ValueError):
        raise InvalidInputError(f"{owner}.{name} must hold numbers; got {value!r:.80}") from None
    if array.ndim != 1 + len(shape_tail) or array.shape[1:] != shape_tail:
        want = "(N, " + ", ".join(map(str, shape_tail)) + ")" if shape_tail else "(N,)"
        raise InvalidInputError(f"{owner}.{name} must have shape {want}; got {array.shape}")
    bad = np.argwhere(~np.isfinite(array))
    if bad.size:
        index = tuple(int(i) for i in bad[0])
        raise InvalidInputError(
            f"{owner}.{name} must be finite; {name}{list(index)} = {array[index]}"
        )
    return array


def _int_array(name: str, value, owner: str = "GymDataset") -> np.ndarray:
    array = np.asarray(value)
    if array.dtype == bool or not np.issubdtype(array.dtype, np.integer):
        raise InvalidInputError(f"{owner}.{name} must hold integers; got dtype {array.dtype}")
    if array.ndim != 1:
        raise InvalidInputError(f"{owner}.{name} must have shape (N,); got {array.shape}")
    return array.astype(np.int64)


def _flag_array(name: str, value, owner: str = "GymDataset") -> np.ndarray:
    array = np.asarray(value)
    if array.dtype != bool:
        raise InvalidInputError(f"{owner}.{name} must hold booleans; got dtype {array.dtype}")
    if array.ndim != 1:
        raise InvalidInputError(f"{owner}.{name} must have shape (N,); got {array.shape}")
    return array


def _readonly(array: np.ndarray) -> np.ndarray:
    array = np.ascontiguousarray(array)
    array.flags.writeable = False
    return array


def _check_steps(owner: str, arrays: dict[str, np.ndarray], metadata: object) -> dict:
    """The rules every episode container shares (:class:`GymDataset`, and the MuJoCo one of
    :mod:`function_approx.mujoco_tasks`): one length N, contiguous episode ids, an episode's
    terminated/truncated step is its last, ``next_obs[n] == obs[n + 1]`` inside an episode, and
    JSON-ready metadata (returned as its JSON round trip)."""
    lengths = {name: len(value) for name, value in arrays.items()}
    if len(set(lengths.values())) != 1:
        listed = ", ".join(f"{name} {n}" for name, n in lengths.items())
        raise InvalidInputError(f"{owner} fields must have one length N; got {listed}")
    episode = arrays["episode"]
    check_episode_ids(owner, episode)
    same = episode[1:] == episode[:-1]
    ended = arrays["terminated"][:-1] | arrays["truncated"][:-1]
    bad = np.flatnonzero(ended & same)
    if bad.size:
        n = int(bad[0])
        raise InvalidInputError(
            f"{owner}: transition {n} ends episode {episode[n]} (terminated or truncated) "
            f"but transition {n + 1} continues it; give it a new episode id"
        )
    jumps = np.flatnonzero(same & np.any(arrays["next_obs"][:-1] != arrays["obs"][1:], axis=1))
    if jumps.size:
        n = int(jumps[0])
        raise InvalidInputError(
            f"{owner}: next_obs[{n}] != obs[{n + 1}] inside episode {episode[n]}; "
            "transitions of an episode must be consecutive steps"
        )
    if not isinstance(metadata, dict):
        raise InvalidInputError(f"{owner}.metadata must be a dict; got {type(metadata).__name__}")
    try:
        return json.loads(json.dumps(metadata))
    except (TypeError, ValueError) as error:
        raise InvalidInputError(f"{owner}.metadata must be JSON-ready: {error}") from None


class EpisodeSteps:
    """Episode bookkeeping shared by the transition containers (``episode`` and ``reward``
    arrays of length N, episodes contiguous and in time order)."""

    episode: np.ndarray
    reward: np.ndarray

    def __len__(self) -> int:
        return int(self.episode.shape[0])

    @property
    def num_episodes(self) -> int:
        """The number of distinct episode ids."""
        return int(np.count_nonzero(np.diff(self.episode)) + 1) if len(self) else 0

    @property
    def starts(self) -> np.ndarray:
        """Index of the first transition of each episode, shape (E,)."""
        if not len(self):
            return np.zeros(0, dtype=np.int64)
        return np.concatenate([[0], np.flatnonzero(np.diff(self.episode)) + 1]).astype(np.int64)

    def episode_rewards(self) -> list[np.ndarray]:
        """The rewards of each episode, in time order (the input of :func:`discounted_returns`)."""
        return np.split(self.reward, self.starts[1:])

    @property
    def returns(self) -> np.ndarray:
        """Undiscounted return of each episode, shape (E,), float64."""
        return np.add.reduceat(self.reward, self.starts) if len(self) else np.zeros(0)


@dataclasses.dataclass(frozen=True, eq=False)
class GymDataset(EpisodeSteps):
    r"""``N`` CartPole transitions in episodes, validated once (arrays are read-only).

    Attributes
    ----------
    obs, next_obs : ndarray of float32, shape (N, 4)
        :math:`s_n` and :math:`s'_n`; within an episode ``next_obs[n] == obs[n + 1]``.
    action : ndarray of int64, shape (N,)
        In {0, 1}.
    reward : ndarray of float64, shape (N,)
    terminated : ndarray of bool, shape (N,)
        The episode ended in a true terminal (pole fell or cart left the track): no value after
        ``next_obs``. Discount :math:`\gamma(1 - \mathrm{terminated})` (:func:`batch_arrays`).
    truncated : ndarray of bool, shape (N,)
        The time limit ended the episode; ``next_obs`` still has a value (bootstrap).
    episode : ndarray of int64, shape (N,)
        Nonnegative and non-decreasing; a terminated or truncated transition is its episode's
        last.
    metadata : dict
        JSON-ready: ``env_id``, ``quality``, ``policy`` (parameters), ``seed``, ``episodes``,
        ``mean_return``, ``std_return``, ``exactrl_version``, ``gymnasium_version``, ...

    Raises
    ------
    InvalidInputError
        One line naming the field, the first offending entry and its value.

    Examples
    --------
    >>> data = make_dataset("random", episodes=2, seed=0)
    >>> data.obs.shape[1], data.obs.dtype, data.num_episodes, bool(data.terminated[-1])
    (4, dtype('float32'), 2, True)
    """

    obs: np.ndarray
    action: np.ndarray
    reward: np.ndarray
    next_obs: np.ndarray
    terminated: np.ndarray
    truncated: np.ndarray
    episode: np.ndarray
    metadata: dict = dataclasses.field(default_factory=dict)

    def __post_init__(self) -> None:
        arrays = {
            "obs": _float_array("obs", self.obs, (OBS_DIM,), np.float32),
            "action": _int_array("action", self.action),
            "reward": _float_array("reward", self.reward, (), np.float64),
            "next_obs": _float_array("next_obs", self.next_obs, (OBS_DIM,), np.float32),
            "terminated": _flag_array("terminated", self.terminated),
            "truncated": _flag_array("truncated", self.truncated),
            "episode": _int_array("episode", self.episode),
        }
        metadata = _check_steps("GymDataset", arrays, self.metadata)
        action = arrays["action"]
        bad = np.flatnonzero((action < 0) | (action >= NUM_ACTIONS))
        if bad.size:
            n = int(bad[0])
            raise InvalidInputError(
                f"GymDataset.action must lie in [0, {NUM_ACTIONS}); action[{n}] = {action[n]}"
            )
        for name, value in arrays.items():
            object.__setattr__(self, name, _readonly(value))
        object.__setattr__(self, "metadata", metadata)

    def save(self, path: str | os.PathLike) -> None:
        """Write the dataset to ``path`` (an ``.npz``, exactly that name), atomically.

        The arrays, the metadata as a one-element string array holding JSON, and a format marker;
        :meth:`load` reads it back with ``allow_pickle=False``.

        >>> import tempfile
        >>> data = make_dataset("random", episodes=1, seed=3)
        >>> path = os.path.join(tempfile.mkdtemp(), "cartpole.npz")
        >>> data.save(path)
        >>> back = GymDataset.load(path)
        >>> bool(np.array_equal(back.obs, data.obs)), back.metadata == data.metadata
        (True, True)
        """
        arrays = {name: getattr(self, name) for name in _ARRAYS}
        arrays["metadata"] = np.array([json.dumps(self.metadata, sort_keys=True)])
        arrays[_FORMAT_KEY] = np.asarray(_FORMAT_VERSION, dtype=np.int64)
        with atomic_open(os.fspath(path), "wb") as file:
            np.savez(file, **arrays)

    @classmethod
    def load(cls, path: str | os.PathLike) -> GymDataset:
        """Read a dataset written by :meth:`save`, validated like a new :class:`GymDataset`.

        Raises
        ------
        InvalidInputError
            A missing or unreadable file, a missing key, or arrays that break a rule; the
            message starts with the path.
        """
        path = os.fspath(path)
        arrays = read_arrays(
            path,
            what="a CartPole dataset .npz written by GymDataset.save",
            writer="GymDataset.save",
        )
        missing = [key for key in (*_ARRAYS, "metadata", _FORMAT_KEY) if key not in arrays]
        if missing:
            raise InvalidInputError(
                f"{path}: not a CartPole dataset of GymDataset.save: missing "
                f"{', '.join(missing)}; keys present: {', '.join(sorted(arrays)) or 'none'}"
            )
        text = arrays["metadata"]
        if text.shape != (1,) or text.dtype.kind != "U":
            raise InvalidInputError(
                f"{path}: metadata must be a 1-element string array of JSON; got dtype "
                f"{text.dtype}, shape {text.shape}"
            )
        try:
            metadata = json.loads(str(text[0]))
        except ValueError as error:
            raise InvalidInputError(f"{path}: metadata is not valid JSON: {error}") from None
        try:
            return cls(**{key: arrays[key] for key in _ARRAYS}, metadata=metadata)
        except InvalidInputError as error:
            raise InvalidInputError(f"{path}: {error}") from None


# --------------------------------------------------------------------------------------------
# roll-outs
# --------------------------------------------------------------------------------------------
def _action(result: object, rng: np.random.Generator) -> int:
    """The action of a policy's output: an integer action, or probabilities to sample from."""
    if isinstance(result, int | np.integer) and not isinstance(result, bool | np.bool_):
        action = int(result)
    else:
        array = np.asarray(result)
        if array.dtype.kind in "iu" and array.size == 1:
            action = int(array.reshape(()))
        elif array.dtype.kind == "f" and array.shape == (NUM_ACTIONS,):
            total = float(array.sum())
            if np.any(~np.isfinite(array)) or np.any(array < 0) or abs(total - 1) > _PROB_ATOL:
                raise InvalidInputError(
                    f"a policy's action probabilities must be nonnegative and sum to 1; got "
                    f"{array.tolist()}"
                )
            # inverse CDF: the first a with cumsum(p)[a] > u (clipped for roundoff)
            action = min(int(np.searchsorted(np.cumsum(array), rng.random(), side="right")), 1)
        else:
            raise InvalidInputError(
                f"a policy must return an integer action in [0, {NUM_ACTIONS}) or "
                f"{NUM_ACTIONS} action probabilities; got {result!r:.80}"
            )
    if not 0 <= action < NUM_ACTIONS:
        raise InvalidInputError(f"a policy's action must lie in [0, {NUM_ACTIONS}); got {action}")
    return action


def collect_episodes(
    policy: Callable[[np.ndarray], np.ndarray | int],
    episodes: int,
    rng: np.random.Generator,
    *,
    metadata: dict | None = None,
) -> GymDataset:
    r"""Run ``policy`` for ``episodes`` full episodes of CartPole-v1; the transitions in order.

    The online collector of Q-REPS/REPS (validating-logistic-q-learning §III Algorithm 1: "run
    :math:`\pi_k` and collect sample transitions"; there one iteration is one episode) and the
    generator of offline datasets (:func:`make_dataset`).

    Parameters
    ----------
    policy : callable
        Called on one observation, a float32 array of shape (4,); returns an integer action, or
        a float array of 2 action probabilities (then sampled by inverse CDF from one
        ``rng.random()``).
    episodes : int
        At least 1; each runs until terminated or truncated (500 steps).
    rng : numpy.random.Generator
        The only source of randomness: the reset seed of each episode is
        ``int(rng.integers(2**31))``, drawn at its start. Save ``rng.bit_generator.state`` to
        resume exactly.
    metadata : dict, optional
        Extra metadata for the result (``env_id``, ``episodes``, ``env_seeds`` and the returns
        are always recorded).

    Returns
    -------
    GymDataset
        Episodes numbered 0 .. episodes-1; ``.returns`` the episode returns.

    Examples
    --------
    >>> rng = np.random.default_rng(0)
    >>> data = collect_episodes(lambda obs: 1, 2, rng)  # always push right: falls quickly
    >>> data.num_episodes, bool(data.terminated[-1]), data.returns.tolist() == [
    ...     float(n) for n in np.bincount(data.episode)]
    (2, True, True)
    """
    episodes = _check_int("episodes", episodes, 1)
    if not isinstance(rng, np.random.Generator):
        raise InvalidInputError(
            f"rng must be a numpy.random.Generator (np.random.default_rng(seed)); got "
            f"{type(rng).__name__}"
        )
    env = gymnasium.make(ENV_ID)
    columns: dict[str, list] = {name: [] for name in _ARRAYS}
    seeds = []
    try:
        for e in range(episodes):
            seed = int(rng.integers(2**31))
            seeds.append(seed)
            obs, _ = env.reset(seed=seed)
            while True:
                action = _action(policy(obs), rng)
                next_obs, reward, terminated, truncated, _ = env.step(action)
                for name, value in zip(
                    _ARRAYS, (obs, action, reward, next_obs, terminated, truncated, e), strict=True
                ):
                    columns[name].append(value)
                obs = next_obs
                if terminated or truncated:
                    break
    finally:
        env.close()
    arrays = {name: np.asarray(values) for name, values in columns.items()}
    arrays["terminated"] = arrays["terminated"].astype(bool)
    arrays["truncated"] = arrays["truncated"].astype(bool)
    returns = np.add.reduceat(
        arrays["reward"].astype(np.float64), np.searchsorted(arrays["episode"], np.arange(episodes))
    )
    info = {
        "env_id": ENV_ID,
        "episodes": episodes,
        "env_seeds": seeds,
        "mean_return": float(returns.mean()),
        "std_return": float(returns.std()),
        "exactrl_version": exactrl.__version__,
        "gymnasium_version": gymnasium.__version__,
    }
    return GymDataset(**arrays, metadata={**info, **(metadata or {})})


def evaluate_policy(
    act: Callable[[np.ndarray], np.ndarray | int], episodes: int, seed: int
) -> np.ndarray:
    """Undiscounted returns of ``act`` over ``episodes`` seeded episodes of CartPole-v1.

    ``collect_episodes(act, episodes, np.random.default_rng(seed)).returns``: the same seed gives
    the same start states (and the same action draws), so policies evaluated with one seed are
    compared on the same episodes. For the Monte-Carlo value from the start states use
    :func:`collect_episodes` and :func:`discounted_returns` (the start observations are
    ``data.obs[data.starts]``).

    Returns
    -------
    ndarray of float64, shape (episodes,)

    Examples
    --------
    >>> evaluate_policy(behavior_policy("expert"), 2, seed=0).tolist()
    [500.0, 500.0]
    """
    seed = _check_int("seed", seed, 0)
    return collect_episodes(act, episodes, np.random.default_rng(seed)).returns


def normalized_return(returns: float | np.ndarray) -> float | np.ndarray:
    r""":math:`(R - R_{\rm random}) / (R_{\rm expert} - R_{\rm random})`: 0 for ``random``, 1
    for ``expert`` (D4RL's normalized score divided by 100).

    >>> scores = normalized_return(np.array([R_RANDOM, R_EXPERT]))
    >>> bool(np.allclose(scores, [0.0, 1.0], rtol=0.0, atol=1e-12))
    True
    """
    return (np.asarray(returns, dtype=np.float64) - R_RANDOM) / (R_EXPERT - R_RANDOM)


# --------------------------------------------------------------------------------------------
# discounted returns and the arrays of a Batch
# --------------------------------------------------------------------------------------------
def _check_gamma(gamma: object) -> float:
    if isinstance(gamma, bool) or not isinstance(gamma, int | float | np.floating | np.integer):
        raise InvalidInputError(f"gamma must be a number in [0, 1]; got {gamma!r}")
    if not 0.0 <= float(gamma) <= 1.0:
        raise InvalidInputError(f"gamma must lie in [0, 1]; got gamma = {gamma!r}")
    return float(gamma)


def discounted_returns(rewards: Sequence[np.ndarray], gamma: float) -> np.ndarray:
    r"""The Monte-Carlo discounted return :math:`G_0 = \sum_{t<T} \gamma^t r_t` of each episode.

    Parameters
    ----------
    rewards : sequence of 1-D arrays
        The rewards of each episode in time order (e.g. :meth:`GymDataset.episode_rewards`).
    gamma : float
        In [0, 1].

    Returns
    -------
    ndarray of float64, shape (E,)

    Notes
    -----
    On a truncated episode this is the value of the first T steps only; the infinite-horizon
    value that a bootstrapping learner estimates exceeds it by at most
    :math:`\gamma^T r_{\max}/(1-\gamma)`.

    Examples
    --------
    >>> discounted_returns([[1.0, 1.0, 1.0], [2.0]], 0.5).tolist()  # 1 + 0.5 + 0.25; 2
    [1.75, 2.0]
    """
    gamma = _check_gamma(gamma)
    out = np.empty(len(rewards))
    for e, episode in enumerate(rewards):
        r = np.asarray(episode, dtype=np.float64)
        if r.ndim != 1:
            raise InvalidInputError(
                f"discounted_returns needs 1-D reward arrays; episode {e} has shape {r.shape}"
            )
        out[e] = r @ gamma ** np.arange(r.size, dtype=np.float64)
    return out


def returns_to_go(data: GymDataset, gamma: float) -> np.ndarray:
    r"""The discounted return-to-go :math:`G_n = r_n + \gamma G_{n+1}` of every transition,
    restarted at each episode's end (so :math:`G` at an episode's first step is its
    :func:`discounted_returns` value). Truncated ends are not bootstrapped here.

    Returns
    -------
    ndarray of float64, shape (N,)

    Examples
    --------
    >>> data = collect_episodes(lambda obs: 0, 1, np.random.default_rng(0))
    >>> G = returns_to_go(data, 0.9)
    >>> bool(abs(G[0] - discounted_returns(data.episode_rewards(), 0.9)[0]) < 1e-12)
    True
    """
    gamma = _check_gamma(gamma)
    G = np.empty(len(data))
    following = 0.0
    last = np.append(data.episode[1:] != data.episode[:-1], True) if len(data) else []
    for n in range(len(data) - 1, -1, -1):  # the backward recursion, reset at episode ends
        following = data.reward[n] + (0.0 if last[n] else gamma * following)
        G[n] = following
    return G


def batch_arrays(data: GymDataset, gamma: float) -> dict[str, np.ndarray]:
    r"""The arrays of the trainer's transition table over the whole dataset (FA_SPEC data
    conventions): ``function_approx.data.TransitionTable(**batch_arrays(data, gamma),
    tabular=False)``.

    ``discount`` :math:`= \gamma\,(1 - \mathrm{terminated})`: truncation bootstraps. The start
    states are the first observations of the episodes, weight :math:`1/E` each (the empirical
    :math:`\nu_0` of the :math:`(1-\gamma)\langle\nu_0, V\rangle` terms). Continuous states do
    not repeat, so the expected-loss weights are :math:`1/N` (the trainer's full batch).

    Returns
    -------
    dict
        ``obs``, ``next_obs`` (N, 4) float32 (the learner casts to its dtype); ``action`` (N,)
        int64; ``reward``, ``discount`` (N,) float64; ``init_obs`` (E, 4) float32;
        ``init_weight`` (E,) float64.

    Examples
    --------
    >>> data = collect_episodes(lambda obs: 1, 1, np.random.default_rng(0))
    >>> arrays = batch_arrays(data, 0.99)
    >>> float(arrays["discount"][-1]), float(arrays["discount"][0])
    (0.0, 0.99)
    """
    gamma = _check_gamma(gamma)
    starts = data.starts
    return {
        "obs": data.obs.copy(),
        "action": data.action.copy(),
        "reward": data.reward.copy(),
        "next_obs": data.next_obs.copy(),
        "discount": gamma * (1.0 - data.terminated.astype(np.float64)),
        "init_obs": data.obs[starts],
        "init_weight": np.full(starts.size, 1.0 / max(starts.size, 1)),
    }


# --------------------------------------------------------------------------------------------
# offline datasets
# --------------------------------------------------------------------------------------------
def _concatenate(parts: list[GymDataset], metadata: dict) -> GymDataset:
    offsets = np.cumsum([0] + [part.num_episodes for part in parts[:-1]])
    arrays = {name: np.concatenate([getattr(part, name) for part in parts]) for name in _ARRAYS}
    arrays["episode"] = np.concatenate(
        [part.episode + offset for part, offset in zip(parts, offsets, strict=True)]
    )
    return GymDataset(**arrays, metadata=metadata)


def make_dataset(quality: str, episodes: int = DEFAULT_EPISODES, seed: int = 0) -> GymDataset:
    """An offline CartPole dataset of ``episodes`` episodes of the behaviour policy ``quality``.

    ``collect_episodes(behavior_policy(quality), episodes, np.random.default_rng(seed))``; for
    ``medium-expert`` the first ``ceil(episodes / 2)`` episodes come from ``medium`` and the rest
    from ``expert``, both drawn from the same generator in that order. The metadata record the
    quality, the policy parameters, the seed and the measured mean/std of the returns.

    Examples
    --------
    >>> data = make_dataset("medium-expert", episodes=2, seed=0)
    >>> data.returns.tolist()[1], data.metadata["quality"]  # the second episode is the expert's
    (500.0, 'medium-expert')
    """
    if quality not in QUALITIES:
        raise _unknown("CartPole dataset quality", quality, QUALITIES)
    episodes = _check_int("episodes", episodes, 1)
    seed = _check_int("seed", seed, 0)
    rng = np.random.default_rng(seed)
    names = [quality] if quality in POLICIES else ["medium", "expert"]
    counts = [episodes] if quality in POLICIES else [(episodes + 1) // 2, episodes // 2]
    parts = [
        collect_episodes(behavior_policy(name), count, rng)
        for name, count in zip(names, counts, strict=True)
        if count
    ]
    returns = np.concatenate([part.returns for part in parts])
    metadata = {
        "env_id": ENV_ID,
        "quality": quality,
        "policy": {name: behavior_policy(name).params() for name in names},
        "episodes_per_policy": dict(zip(names, counts, strict=True)),
        "seed": seed,
        "episodes": episodes,
        "env_seeds": [s for part in parts for s in part.metadata["env_seeds"]],
        "mean_return": float(returns.mean()),
        "std_return": float(returns.std()),
        "exactrl_version": exactrl.__version__,
        "gymnasium_version": gymnasium.__version__,
    }
    return _concatenate(parts, metadata)


def gym_dataset_from_spec(spec: str) -> GymDataset:
    """The CartPole dataset a spec names: ``cartpole:QUALITY[,episodes=N][,seed=S]`` or
    ``PATH.npz`` (:meth:`GymDataset.load`).

    ``QUALITY`` is one of :data:`QUALITIES`; ``episodes`` defaults to :data:`DEFAULT_EPISODES`
    = 100 and ``seed`` to 0.

    Examples
    --------
    >>> gym_dataset_from_spec("cartpole:random,episodes=3,seed=1").num_episodes
    3
    >>> gym_dataset_from_spec("cartpole:medium,episode=3")
    Traceback (most recent call last):
    ...
    exactrl.errors.InvalidInputError: dataset spec 'cartpole:medium,episode=3': unknown key \
'episode'; did you mean 'episodes'? valid keys: episodes, seed
    """
    if not isinstance(spec, str) or not spec.strip():
        raise InvalidInputError(
            "a CartPole dataset spec must be a non-empty string, "
            f"cartpole:QUALITY[,episodes=N][,seed=S] or PATH.npz; got {spec!r}"
        )
    text = spec.strip()
    if text.lower().endswith(".npz"):
        return GymDataset.load(text)
    head, *items = text.split(",")
    env, colon, quality = (part.strip() for part in head.partition(":"))
    if env.lower() != "cartpole" or not colon:
        raise InvalidInputError(
            f"dataset spec {spec!r}: expected cartpole:QUALITY[,episodes=N][,seed=S] (QUALITY "
            f"one of {', '.join(QUALITIES)}) or PATH.npz"
        )
    if quality not in QUALITIES:
        error = _unknown("quality", quality, QUALITIES)
        raise InvalidInputError(f"dataset spec {spec!r}: {error}")
    options = _options(spec, items, ("episodes", "seed"))
    try:
        return make_dataset(quality, **options)
    except InvalidInputError as error:
        raise InvalidInputError(f"dataset spec {spec!r}: {error}") from None


def main(argv: list[str] | None = None) -> int:
    """Measure every behaviour policy: ``python -m function_approx.gym_tasks --episodes 20``."""
    parser = argparse.ArgumentParser(description=main.__doc__)
    parser.add_argument("--episodes", type=int, default=20)
    parser.add_argument("--seed", type=int, default=0)
    args = parser.parse_args(argv)
    print(f"{'policy':8s} {'mean':>8s} {'std':>7s} {'min':>5s} {'max':>5s}  ({args.episodes} ep.)")
    for name in POLICIES:
        returns = evaluate_policy(behavior_policy(name), args.episodes, args.seed)
        print(
            f"{name:8s} {returns.mean():8.3f} {returns.std():7.3f} "
            f"{returns.min():5.0f} {returns.max():5.0f}"
        )
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
