r"""Batches: what a learner's update sees, drawn from a dataset once for every learner.

A :class:`Batch` is a weighted set of transitions :math:`\xi_n = (s_n, a_n, r_n, s'_n, d_n)` with
weights :math:`w_n \ge 0`, :math:`\sum_n w_n = 1`, and :math:`d_n` the discount of the bootstrap
(:math:`\gamma(1 - \mathrm{done}_n)`: a terminal transition does not bootstrap). Every learner's
loss is :math:`\sum_n w_n \ell(\xi_n)`; two sources fill it:

- :class:`Minibatches` draws :math:`B` transitions uniformly with replacement, :math:`w_n = 1/B`:
  an unbiased estimate of the dataset-average loss (what deep RL libraries run).
- :class:`ExpectedBatches` gives the whole dataset, aggregated: the distinct :math:`(s, a, s', r,
  d)` of a tabular dataset with :math:`w = \mathrm{count}/N`, so :math:`\sum w\,\ell` *is* the
  dataset-average loss, at a cost of :math:`O(S\cdot A + \mathrm{nnz})` per step, whatever N. On
  vector tasks (nothing to aggregate) it is the full batch, :math:`w = 1/N`. Its gradient steps are
  deterministic, so a learner converges to the exact stationary point of its objective on the data
  (the cross-checks' mode).

``init_obs``/``init_weight`` carry the start distribution :math:`\nu_0` for the
:math:`(1-\gamma)\langle\nu_0, V\rangle` term of REPS and Q-REPS. ``index`` is each entry's row in
the table (Q-REPS' MinMax samplers keep a distribution over those rows).
"""

from __future__ import annotations

import dataclasses
from typing import TYPE_CHECKING, Any

import numpy as np
import torch

from exactrl.errors import InvalidInputError

if TYPE_CHECKING:
    from collections.abc import Callable

    import gymnasium

    from function_approx.learners.base import Learner

__all__ = [
    "Batch",
    "ExpectedBatches",
    "Minibatches",
    "OnlineBatches",
    "ReplayBatches",
    "TransitionTable",
    "make_source",
]


@dataclasses.dataclass
class Batch:
    """Weighted transitions as tensors (module docstring); ``obs`` are state indices (int64) on
    tabular tasks and float vectors on vector tasks."""

    obs: torch.Tensor
    action: torch.Tensor
    reward: torch.Tensor
    next_obs: torch.Tensor
    discount: torch.Tensor
    weight: torch.Tensor
    init_obs: torch.Tensor
    init_weight: torch.Tensor
    index: torch.Tensor
    #: Rows of the table ``index`` points into (None: the batch is the whole table).
    num_rows: int | None = None

    def __len__(self) -> int:
        return int(self.action.shape[0])


@dataclasses.dataclass
class TransitionTable:
    """A dataset's transitions as numpy arrays, before they become tensors.

    Attributes
    ----------
    obs, next_obs : ndarray, shape (N,) int64 or (N, obs_dim) float
    action : ndarray, shape (N,) int64 or (N, action_dim) float
        Action indices, or vectors in a box (continuous tasks).
    reward, discount : ndarray of float64, shape (N,)
    init_obs : ndarray, shape (K,) or (K, obs_dim)
        Start states.
    init_weight : ndarray, shape (K,)
        Their probabilities (summing to 1).
    tabular : bool
        Observations are state indices.
    """

    obs: np.ndarray
    action: np.ndarray
    reward: np.ndarray
    next_obs: np.ndarray
    discount: np.ndarray
    init_obs: np.ndarray
    init_weight: np.ndarray
    tabular: bool

    def __len__(self) -> int:
        return len(self.action)

    @classmethod
    def from_dataset(
        cls, dataset: Any, gamma: float, nu0: np.ndarray | None = None
    ) -> TransitionTable:
        """An :class:`exactrl.datasets.Dataset`: :math:`d_n = \\gamma(1-\\mathrm{done}_n)`; the
        start distribution ``nu0`` (S,) if given, else the episodes' first states."""
        discount = gamma * (1.0 - dataset.done.astype(np.float64))
        return cls._tabular(dataset, discount, dataset.num_states, nu0, first=dataset.episode)

    @classmethod
    def from_transitions(cls, batch: Any, gamma: float, nu0: np.ndarray) -> TransitionTable:
        """An :class:`exactrl.sampling.Transitions` batch drawn from an occupancy measure, as the
        sampled REPS/Q-REPS of :mod:`exactrl.sampled` see it: the terminal state is an absorbing
        state of the MDP, so every transition bootstraps, :math:`d_n = \\gamma`."""
        discount = np.full(len(batch), float(gamma))
        return cls._tabular(batch, discount, len(nu0), nu0, first=None)

    @classmethod
    def _tabular(cls, data, discount, S, nu0, first) -> TransitionTable:
        if nu0 is None:
            starts = data.s[np.r_[True, first[1:] != first[:-1]]]
            nu0 = np.bincount(starts, minlength=S) / len(starts)
        nu0 = np.asarray(nu0, dtype=np.float64)
        init = np.flatnonzero(nu0 > 0)
        return cls(
            obs=np.asarray(data.s, dtype=np.int64),
            action=np.asarray(data.a, dtype=np.int64),
            reward=np.asarray(data.r, dtype=np.float64),
            next_obs=np.asarray(data.s_next, dtype=np.int64),
            discount=discount,
            init_obs=init,
            init_weight=nu0[init],
            tabular=True,
        )

    def aggregated(self) -> tuple[TransitionTable, np.ndarray]:
        """The distinct (s, a, s', r, d) of a tabular table and their frequencies count/N."""
        if not self.tabular:
            return self, np.full(len(self), 1.0 / len(self))
        keys = np.column_stack(
            [self.obs, self.action, self.next_obs, self.reward, self.discount]
        ).astype(np.float64)
        unique, counts = np.unique(keys, axis=0, return_counts=True)
        table = dataclasses.replace(
            self,
            obs=unique[:, 0].astype(np.int64),
            action=unique[:, 1].astype(np.int64),
            next_obs=unique[:, 2].astype(np.int64),
            reward=unique[:, 3].copy(),
            discount=unique[:, 4].copy(),
        )
        return table, counts / len(self)


class _Tensors:
    """A table's arrays as tensors on the device, in the learner's float dtype."""

    def __init__(self, table: TransitionTable, dtype: torch.dtype, device: torch.device) -> None:
        def obs(x):
            x = torch.tensor(np.asarray(x), device=device)
            return x if table.tabular else x.to(dtype)

        def real(x):
            return torch.tensor(np.asarray(x), dtype=dtype, device=device)

        self.obs, self.next_obs = obs(table.obs), obs(table.next_obs)
        self.action = torch.tensor(np.asarray(table.action), device=device)
        if self.action.is_floating_point():  # a box of actions: the learner's float dtype
            self.action = self.action.to(dtype)
        self.reward, self.discount = real(table.reward), real(table.discount)
        self.init_obs, self.init_weight = obs(table.init_obs), real(table.init_weight)
        self.n = len(table)

    def batch(self, index: torch.Tensor | None, weight: torch.Tensor) -> Batch:
        pick = (lambda x: x) if index is None else (lambda x: x[index])
        rows = torch.arange(self.n, device=weight.device) if index is None else index
        return Batch(
            obs=pick(self.obs),
            action=pick(self.action),
            reward=pick(self.reward),
            next_obs=pick(self.next_obs),
            discount=pick(self.discount),
            weight=weight,
            init_obs=self.init_obs,
            init_weight=self.init_weight,
            index=rows,
            num_rows=self.n,
        )


class ExpectedBatches:
    """The whole dataset, aggregated, every step (module docstring). Stateless."""

    def __init__(self, table: TransitionTable, dtype: torch.dtype, device: torch.device) -> None:
        table, weight = table.aggregated()
        self.table = table
        self._batch = _Tensors(table, dtype, device).batch(
            None, torch.as_tensor(weight, dtype=dtype, device=device)
        )

    def __len__(self) -> int:
        return len(self._batch)

    def next(self) -> Batch:
        return self._batch

    def state_dict(self) -> dict[str, Any]:
        return {}

    def load_state_dict(self, state: dict[str, Any]) -> None:
        pass


class Minibatches:
    """``batch_size`` transitions drawn uniformly with replacement, by a seeded torch generator
    whose state the checkpoints keep."""

    def __init__(
        self,
        table: TransitionTable,
        batch_size: int,
        seed: int,
        dtype: torch.dtype,
        device: torch.device,
    ) -> None:
        self.table = table
        self.batch_size = batch_size
        self._tensors = _Tensors(table, dtype, device)
        self._device = device
        self._generator = torch.Generator(device="cpu").manual_seed(seed)
        self._weight = torch.full((batch_size,), 1.0 / batch_size, dtype=dtype, device=device)

    def next(self) -> Batch:
        index = torch.randint(self._tensors.n, (self.batch_size,), generator=self._generator)
        return self._tensors.batch(index.to(self._device), self._weight)

    def state_dict(self) -> dict[str, Any]:
        return {"generator": self._generator.get_state()}

    def load_state_dict(self, state: dict[str, Any]) -> None:
        self._generator.set_state(state["generator"])


def make_source(
    table: TransitionTable,
    batch_size: int | None,
    seed: int,
    dtype: torch.dtype,
    device: torch.device,
) -> ExpectedBatches | Minibatches:
    """:class:`ExpectedBatches` for ``batch_size=None``, else :class:`Minibatches`."""
    if len(table) == 0:
        raise InvalidInputError("the dataset has no transitions; a learner needs at least one")
    if batch_size is None:
        return ExpectedBatches(table, dtype, device)
    return Minibatches(table, batch_size, seed, dtype, device)


class OnlineBatches:
    r"""Online data for the iterated REPS/Q-REPS: every ``iteration_steps`` steps, run the
    learner's current (sampling) policy for ``episodes`` episodes and train on those transitions
    only (validating-logistic-q-learning §III, Algorithm 1: iteration k runs :math:`\pi_k`, then
    optimizes on its samples for T steps; between iterations
    :meth:`~function_approx.learners.base.Learner.next_iteration` makes the new policy the
    reference :math:`\pi_k`).

    ``collect(policy, episodes, rng)`` returns the episodes as a dataset and ``arrays(data)`` its
    :class:`TransitionTable` fields (:func:`function_approx.gym_tasks.collect_episodes` and
    :func:`~function_approx.gym_tasks.batch_arrays`). Everything random comes from one numpy
    generator whose state, with the current table and the returns so far, is in
    :meth:`state_dict`: a resumed run collects the same episodes.

    Attributes
    ----------
    returns : list of float
        The undiscounted return of every episode collected so far (the learning curve).
    """

    def __init__(
        self,
        learner,
        collect,
        arrays,
        *,
        episodes: int,
        iteration_steps: int,
        batch_size: int | None,
        seed: int,
        dtype: torch.dtype,
        device: torch.device,
    ) -> None:
        self.learner = learner
        self.collect = collect
        self.arrays = arrays
        self.episodes = episodes
        self.iteration_steps = iteration_steps
        self.batch_size = batch_size
        self.seed = seed
        self.dtype, self.device = dtype, device
        self.rng = np.random.default_rng(seed)
        self.count = 0
        self.returns: list[float] = []
        self.table: TransitionTable | None = None
        self._inner: ExpectedBatches | Minibatches | None = None

    def _policy(self, obs: np.ndarray) -> np.ndarray:
        with torch.no_grad():
            x = torch.as_tensor(obs, dtype=self.dtype, device=self.device)[None]
            probs = self.learner.head.probs(self.learner.policy_logits(x).double())[0]
        return probs.cpu().numpy()

    def _start(self, table: TransitionTable, iteration: int) -> None:
        self.table = table
        seed = self.seed + 1 + iteration
        self._inner = make_source(table, self.batch_size, seed, self.dtype, self.device)

    def next(self) -> Batch:
        if self.count % self.iteration_steps == 0:
            if self.count:
                self.learner.next_iteration()
            data = self.collect(self._policy, self.episodes, self.rng)
            self.returns += [float(x) for x in data.returns]
            self._start(
                TransitionTable(**self.arrays(data), tabular=False),
                self.count // self.iteration_steps,
            )
        self.count += 1
        return self._inner.next()

    def state_dict(self) -> dict[str, Any]:
        return {
            "rng": self.rng.bit_generator.state,
            "count": self.count,
            "returns": list(self.returns),
            "table": None if self.table is None else dataclasses.asdict(self.table),
            "inner": None if self._inner is None else self._inner.state_dict(),
        }

    def load_state_dict(self, state: dict[str, Any]) -> None:
        self.rng.bit_generator.state = state["rng"]
        self.returns = list(state["returns"])
        self.count = state["count"]
        if state["table"] is not None:  # the iteration in progress
            self._start(TransitionTable(**state["table"]), (self.count - 1) // self.iteration_steps)
            self._inner.load_state_dict(state["inner"])


class ReplayBatches:
    r"""Online data for an off-policy actor-critic (SAC): before every gradient step, one step of
    the environment, pushed into a replay buffer, then ``batch_size`` transitions drawn uniformly
    from the buffer.

    The action of an environment step is uniform in the box for the first ``start_steps`` steps
    (SAC's warm-up), then a draw from the learner's policy (:meth:`Learner.act` with a generator).
    A terminated transition does not bootstrap (:math:`d = \gamma(1 - \mathrm{terminated})`); a
    truncated one (the time limit) does, and the next step starts a new episode.

    Exact resume. :meth:`state_dict` holds the buffer, the counters, the returns so far and every
    generator (numpy: episode seeds and warm-up actions; torch: the policy's draws and the
    minibatch indices). The environment's state in the middle of an episode is not read out of the
    simulator: the source keeps the episode's reset seed and its actions so far, and a resumed
    source resets with that seed and replays them, which rebuilds the simulator's state bit for
    bit (MuJoCo and gymnasium's classic-control are deterministic functions of the seed and the
    actions; the replayed observations are checked against the buffer's).

    Parameters
    ----------
    learner : Learner
        Acts through :meth:`~function_approx.learners.base.Learner.act`.
    make_env : callable
        ``make_env() -> gymnasium.Env`` with a Box action space.
    capacity : int
        The buffer's size; when full, the oldest transitions are overwritten.
    start_steps : int
        Environment steps with uniform actions before the policy acts.
    batch_size : int
    seed : int
    gamma : float
    dtype, device
        Of the batches' tensors.

    Attributes
    ----------
    returns : list of float
        The undiscounted return of every finished training episode (the learning curve).
    """

    _FIELDS = ("obs", "action", "reward", "next_obs", "terminated", "truncated", "episode")

    def __init__(
        self,
        learner: Learner,
        make_env: Callable[[], gymnasium.Env],
        *,
        capacity: int,
        start_steps: int,
        batch_size: int,
        seed: int,
        gamma: float,
        dtype: torch.dtype,
        device: torch.device,
    ) -> None:
        self.learner = learner
        self.env = make_env()
        space = self.env.action_space
        self.low = np.asarray(space.low, dtype=np.float64)
        self.high = np.asarray(space.high, dtype=np.float64)
        obs_dim = int(np.prod(self.env.observation_space.shape))
        action_dim = int(np.prod(space.shape))
        self.capacity, self.start_steps, self.batch_size = capacity, start_steps, batch_size
        self.gamma, self.dtype, self.device = gamma, dtype, device
        self.buffer = {
            "obs": np.zeros((capacity, obs_dim), dtype=np.float32),
            "action": np.zeros((capacity, action_dim), dtype=np.float32),
            "reward": np.zeros(capacity, dtype=np.float64),
            "next_obs": np.zeros((capacity, obs_dim), dtype=np.float32),
            "terminated": np.zeros(capacity, dtype=bool),
            "truncated": np.zeros(capacity, dtype=bool),
            "episode": np.zeros(capacity, dtype=np.int64),
        }
        self.size = 0  # transitions held
        self.env_steps = 0  # transitions ever pushed
        self.started = 0  # episodes started (``returns`` holds the finished ones)
        self.returns: list[float] = []
        self.rng = np.random.default_rng(seed)
        self._act = torch.Generator(device=device).manual_seed(seed + 1)  # the policy's draws
        self._draw = torch.Generator(device="cpu").manual_seed(seed + 2)
        self._obs: np.ndarray | None = None  # None: the next step resets
        self._episode_seed = 0
        self._episode_actions: list[np.ndarray] = []
        self._episode_return = 0.0

    # ------------------------------------------------------------------ the environment

    def _reset(self) -> None:
        self._episode_seed = int(self.rng.integers(2**31 - 1))
        self._obs, _ = self.env.reset(seed=self._episode_seed)
        self._episode_actions = []
        self._episode_return = 0.0
        self.started += 1

    def _action(self) -> np.ndarray:
        if self.env_steps < self.start_steps:
            return self.rng.uniform(self.low, self.high).astype(np.float32)
        x = torch.as_tensor(self._obs, dtype=self.dtype, device=self.device)[None]
        return self.learner.act(x, self._act)[0].double().cpu().numpy().astype(np.float32)

    def _env_step(self) -> None:
        if self._obs is None:
            self._reset()
        action = self._action()
        next_obs, reward, terminated, truncated, _ = self.env.step(action)
        row = self.env_steps % self.capacity
        values = (self._obs, action, reward, next_obs, terminated, truncated, self.started - 1)
        for name, value in zip(self._FIELDS, values, strict=True):
            self.buffer[name][row] = value
        self.env_steps += 1
        self.size = min(self.size + 1, self.capacity)
        self._episode_actions.append(action)
        self._episode_return += float(reward)
        self._obs = next_obs
        if terminated or truncated:
            self.returns.append(self._episode_return)
            self._obs = None

    # ------------------------------------------------------------------ batches

    def next(self) -> Batch:
        self._env_step()
        index = torch.randint(self.size, (self.batch_size,), generator=self._draw).numpy()

        def real(x):
            return torch.as_tensor(x, dtype=self.dtype, device=self.device)

        b = self.buffer
        obs = real(b["obs"][index])
        weight = torch.full((self.batch_size,), 1.0 / self.batch_size, dtype=self.dtype)
        return Batch(
            obs=obs,
            action=real(b["action"][index]),
            reward=real(b["reward"][index]),
            next_obs=real(b["next_obs"][index]),
            discount=real(self.gamma * (1.0 - b["terminated"][index])),
            weight=weight.to(self.device),
            init_obs=obs[:1],  # unused by the off-policy learners
            init_weight=torch.ones(1, dtype=self.dtype, device=self.device),
            index=torch.as_tensor(index, device=self.device),
            num_rows=self.size,
        )

    def table(self) -> dict[str, np.ndarray]:
        """The buffer's transitions in the order they were pushed (oldest first), copied."""
        if self.env_steps <= self.capacity:
            order = np.arange(self.size)
        else:
            start = self.env_steps % self.capacity
            order = np.r_[start : self.capacity, 0:start]
        return {name: self.buffer[name][order].copy() for name in self._FIELDS}

    # ------------------------------------------------------------------ resume

    def state_dict(self) -> dict[str, Any]:
        return {
            "buffer": {name: self.buffer[name][: self.size].copy() for name in self._FIELDS},
            "size": self.size,
            "env_steps": self.env_steps,
            "started": self.started,
            "returns": list(self.returns),
            "rng": self.rng.bit_generator.state,
            "act": self._act.get_state(),
            "draw": self._draw.get_state(),
            "in_episode": self._obs is not None,
            "episode_seed": self._episode_seed,
            "episode_actions": np.array(self._episode_actions, dtype=np.float32),
            "episode_return": self._episode_return,
        }

    def load_state_dict(self, state: dict[str, Any]) -> None:
        self.size, self.env_steps = state["size"], state["env_steps"]
        self.started, self.returns = state["started"], list(state["returns"])
        for name in self._FIELDS:
            self.buffer[name][: self.size] = state["buffer"][name]
        self.rng.bit_generator.state = state["rng"]
        self._act.set_state(state["act"])
        self._draw.set_state(state["draw"])
        self._obs = None
        if state["in_episode"]:  # rebuild the simulator's state: reset, replay the actions
            self._episode_seed = state["episode_seed"]
            obs, _ = self.env.reset(seed=self._episode_seed)
            actions = list(state["episode_actions"])
            held = len(actions) - min(len(actions), self.size)  # older steps were overwritten
            for k, action in enumerate(actions):
                row = (self.env_steps - len(actions) + k) % self.capacity
                if k >= held and not np.array_equal(np.float32(obs), self.buffer["obs"][row]):
                    raise InvalidInputError(
                        "resume: replaying the episode in progress does not reproduce its "
                        f"observations (step {k}); the environment is not deterministic here"
                    )
                obs, *_ = self.env.step(action)
            self._obs = obs
            self._episode_actions = actions
            self._episode_return = state["episode_return"]
