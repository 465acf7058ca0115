r"""MuJoCo tasks (gymnasium v5): behaviour policies, offline datasets in Minari's format, roll-outs.

The continuous-control tasks of issue 10. D4RL's MuJoCo datasets cannot be downloaded here, so
this module makes its own the way D4RL made them (a behaviour policy of stated quality, run for
whole episodes) and writes them in Minari's format, so that ``minari.load_dataset(ID)`` reads
them. numpy/gymnasium/mujoco/minari only (no torch); the trainer turns the arrays of
:func:`batch_arrays` into a ``Batch``. Needs the ``mujoco`` extra: ``pip install -e
'.[mujoco]'`` (``gymnasium[mujoco]`` and ``minari[hdf5]``).

Environments
------------
``mujoco:ID`` with ``ID`` one of :data:`ENV_IDS` (``InvertedPendulum-v5``, ``HalfCheetah-v5``,
``Hopper-v5``); :func:`make_env` builds it. Hand-made behaviour policies exist for
InvertedPendulum-v5 only (``random``, uniform actions, for every task); the other tasks' datasets
come from a SAC run (below).

**InvertedPendulum-v5.** A cart on a rail (slide joint, :math:`|x| \le 1`) carries a hinged pole.
Observation :math:`s = (x, \theta, \dot x, \dot\theta)` (qpos then qvel; float64, shape (4,)),
action :math:`a \in [-3, 3]` (the motor's control, gear 100), one env step = ``frame_skip`` = 2
MuJoCo steps of 0.02 s (RK4), :math:`\Delta t = 0.04` s. Reward :math:`1\{\text{not
terminated}\}`: 1 on every step except the one that ends the episode. An episode **terminates**
when :math:`|\theta| > 0.2` rad (a true terminal) and is **truncated** after 1000 steps (not a
terminal: the state still has a value). Start state: qpos, qvel uniform in :math:`\pm 0.01`.
So a return is the number of steps before the pole falls, 1000 at best.

Behaviour policies (InvertedPendulum-v5)
----------------------------------------
Each is a :class:`BoxPolicy`: :math:`a = \mathrm{clip}(G s + b + \xi, \text{low}, \text{high})`,
:math:`\xi \sim \mathcal N(0, \sigma^2 I)` (``noise``, 0 by default: deterministic), or uniform
in the action box.

- ``expert``: LQR, :math:`a = -K (s - z^*)` with :math:`K` from the discrete Riccati equation
  of the finite-difference linearization of one env step about the upright rest state
  :math:`z^*` (:func:`upright_state`, :func:`linearize`, :func:`lqr_gain`).
- ``medium``: an angle-only PD controller, :math:`a = k_p \theta + k_d \dot\theta` with
  :math:`(k_p, k_d) =` :data:`MEDIUM_GAINS` = (10, 2): it keeps the pole up but ignores the cart,
  which drifts until it hits the end of the rail, where the pole falls (a biased policy: BC
  recovers it, an offline RL learner can do better).
- ``random``: uniform in the action box.
- ``medium-expert`` (datasets only): the first half of the episodes from ``medium``, the rest
  from ``expert`` (D4RL's medium-expert).

Measured returns (``python -m function_approx.mujoco_tasks --episodes 100``, which runs
``evaluate_policy("mujoco:InvertedPendulum-v5", behavior_policy(name), 100, seed=0)``; mean ±
std over the episodes, min - max; mujoco 4.1.0, gymnasium 1.4.0):

=========  =================  ===========  =================  ===========
policy     20 episodes        min - max    100 episodes       min - max
=========  =================  ===========  =================  ===========
expert     1000.0 ± 0.0       1000 - 1000  1000.0 ± 0.0       1000 - 1000
medium     264.9 ± 21.8       230 - 297    261.1 ± 23.5       216 - 311
random     5.0 ± 3.5          2 - 14       4.6 ± 2.8          2 - 14
=========  =================  ===========  =================  ===========

The reference returns of the normalized score (:func:`reference_returns`) are
:data:`REFERENCE_RETURNS`: R_random over 1000 episodes, R_expert over 20, seed 0.

Datasets
--------
:func:`make_dataset` collects the episodes and writes them with
``minari.create_dataset_from_buffers`` (HDF5) under Minari's root, ``MINARI_DATASETS_PATH``
(default ``~/.minari/datasets``). The id is ``exactrl/invertedpendulum/QUALITY-v0`` unless a name
is given (a name without Minari's ``-vN`` suffix gets ``-v0``: ``ip-medium`` is stored as
``ip-medium-v0``, and :func:`load_dataset` finds it by either). Minari's ``ref_min_score`` /
``ref_max_score`` are :data:`REFERENCE_RETURNS`; the metadata key ``exactrl`` records the
behaviour policy (kind, parameters), the seed, the episode seeds, the measured mean/std return
and the versions. Making a :math:`10^4`-transition ``medium`` dataset (38 episodes, seed 0:
10071 transitions) takes 0.7 - 1.3 s on this machine (2 cores shared with other jobs; 0.5 -
0.7 s of it collecting, the rest writing), and :func:`load_dataset` reads it back in < 0.1 s.

A dataset is written into a hidden folder under the root (``.exactrl-tmp-*``, which Minari's
listing skips) and renamed into place when complete, so an interrupted write leaves no dataset
visible (at most a hidden folder to delete); an existing id is never overwritten.

Discount convention: :math:`d_n = \gamma (1 - \mathrm{terminated}_n)`; truncation bootstraps
(as :mod:`function_approx.gym_tasks`).

Datasets from a SAC run (HalfCheetah-v5)
----------------------------------------
D4RL's way: :func:`make_dataset_from_run` reads a SAC run folder (``exactrl train sac
mujoco:HalfCheetah-v5 --out DIR``; ``bench/make_halfcheetah.py`` trains one keeping a checkpoint
at every evaluation) and writes ``medium`` (the policy of the checkpoint whose evaluated return
is nearest a third of the final one, :func:`medium_step`), ``medium-replay`` (that checkpoint's
replay buffer) or ``expert`` (the final policy); the policies' datasets are their stochastic
actions, as D4RL's. The reference returns of such a task are not constants: R_random
(:data:`RANDOM_RETURNS`) is, R_expert is the final policy's return, measured from the first
finished run a dataset is made from (:func:`record_reference_returns`) and kept beside the
datasets in :data:`REFERENCE_FILE` under Minari's root, where :func:`reference_returns` reads it;
until then the task has none (:func:`has_reference_returns`: a SAC run's evaluations leave
``normalized_return`` out).

Randomness
----------
:func:`rollouts` draws everything from ``np.random.default_rng(seed)``: per episode the reset
seed ``int(rng.integers(2**31))``, then, for a stochastic :class:`BoxPolicy`, its noise at each
step. The same seed gives the same episodes.

References
----------
Todorov, Erez & Tassa (2012), "MuJoCo: A physics engine for model-based control"; Fu et al.
(2020), "D4RL: Datasets for deep data-driven reinforcement learning" (medium / medium-expert
datasets and the normalized score :math:`100 (R - R_{\rm random}) / (R_{\rm expert} -
R_{\rm random})`); Younis et al. (2024), Minari (the dataset format); Anderson & Moore,
"Optimal Control: Linear Quadratic Methods" (the discrete LQR).
"""

from __future__ import annotations

import argparse
import contextlib
import copy
import dataclasses
import json
import os
import re
import shutil
import tempfile
import time
import warnings
from collections.abc import Callable, Iterator, Sequence

import gymnasium
import numpy as np
import scipy.linalg
import scipy.optimize

import exactrl
from exactrl.datasets import _check_int
from exactrl.errors import InvalidInputError
from function_approx import gym_tasks
from function_approx.gym_tasks import (
    EpisodeSteps,
    _check_steps,
    _flag_array,
    _float_array,
    _int_array,
    _readonly,
    _unknown,
)

__all__ = [
    "ENV_IDS",
    "MEDIUM_GAINS",
    "MUJOCO_EXTRA",
    "POLICY_NAMES",
    "QUALITIES",
    "RANDOM_RETURNS",
    "REFERENCE_EPISODES",
    "REFERENCE_FILE",
    "REFERENCE_RETURNS",
    "RUN_QUALITIES",
    "BoxPolicy",
    "MujocoDataset",
    "batch_arrays",
    "behavior_policy",
    "dataset_id",
    "datasets_root",
    "env_id",
    "evaluate_policy",
    "has_reference_returns",
    "linearize",
    "list_datasets",
    "load_dataset",
    "lqr_gain",
    "make_dataset",
    "make_dataset_from_run",
    "make_env",
    "measure_reference_returns",
    "medium_step",
    "normalized_score",
    "random_return",
    "record_reference_returns",
    "reference_returns",
    "rollouts",
    "upright_state",
]

#: The MuJoCo tasks, written ``mujoco:ID``.
ENV_IDS = ("InvertedPendulum-v5", "HalfCheetah-v5", "Hopper-v5")
#: How to install what this module needs.
MUJOCO_EXTRA = "pip install -e '.[mujoco]'"
_PREFIX = "mujoco:"
#: The tasks that have behaviour policies (and so datasets).
_POLICY_ENVS = ("InvertedPendulum-v5",)
#: The behaviour policies of InvertedPendulum-v5.
POLICY_NAMES = ("expert", "medium", "random")
#: The dataset qualities: a behaviour policy, or ``medium-expert``.
QUALITIES = (*POLICY_NAMES, "medium-expert")
#: :math:`(k_p, k_d)` of ``medium``: :math:`a = k_p\theta + k_d\dot\theta`. Measured over 20
#: episodes (seed 0) on a grid: (5, 1) 237.8 ± 22.0, (10, 1) 262.2 ± 13.7, (10, 2) 264.9 ± 21.8,
#: (20, 1) 274.7 ± 10.4; (10, 2) is the closest to the issue's 261 ± 23.
MEDIUM_GAINS = (10.0, 2.0)
#: State and action costs of the expert's LQR (:func:`lqr_gain`).
LQR_COSTS = ((1.0, 1.0, 1.0, 1.0), 1.0)

#: Episodes and seed of :func:`measure_reference_returns`.
REFERENCE_EPISODES = {"random": 1000, "expert": 20}
REFERENCE_SEED = 0
#: ``(R_random, R_expert)`` per task, the means of :func:`measure_reference_returns` with
#: :data:`REFERENCE_EPISODES` and seed 0: ``python -c "from function_approx import
#: mujoco_tasks as m; print(m.measure_reference_returns('InvertedPendulum-v5'))"`` (random:
#: std 3.556, min 2, max 27; expert: every episode 1000). ~2 s.
REFERENCE_RETURNS: dict[str, tuple[float, float]] = {"InvertedPendulum-v5": (5.092, 1000.0)}

#: R_random of the tasks without hand-made policies (their R_expert comes from a SAC run,
#: :func:`record_reference_returns`): the mean return of uniform actions over
#: ``REFERENCE_EPISODES["random"]`` = 1000 episodes, seed 0 (what :func:`random_return`
#: measures for a task not listed): ``evaluate_policy("mujoco:HalfCheetah-v5",
#: behavior_policy("random", "mujoco:HalfCheetah-v5"), 1000, 0)`` gives -283.373 (std 79.42,
#: min -559.3, max -65.6; ~100 s of CPU). D4RL's halfcheetah random score is -280.18 (v2).
RANDOM_RETURNS: dict[str, float] = {"HalfCheetah-v5": -283.373}
#: The file under Minari's root where :func:`record_reference_returns` keeps the reference
#: returns measured from SAC runs, ``{ID: {"random", "expert", "random_source",
#: "expert_source"}}`` (Minari's listing reads folders only).
REFERENCE_FILE = "exactrl-reference-returns.json"

_NAMESPACE = "exactrl"
_META_KEY = "exactrl"
_FORMAT_VERSION = 1
_TMP_PREFIX = ".exactrl-tmp-"
_ARRAYS = ("obs", "action", "reward", "next_obs", "terminated", "truncated", "episode")


# --------------------------------------------------------------------------------------------
# environments
# --------------------------------------------------------------------------------------------
def env_id(spec: str) -> str:
    """The gymnasium id of a MuJoCo env spec ``mujoco:ID`` (the bare ``ID`` is accepted too).

    >>> env_id("mujoco:InvertedPendulum-v5")
    'InvertedPendulum-v5'
    >>> env_id("mujoco:InvertedPendulum-v4")
    Traceback (most recent call last):
    ...
    exactrl.errors.InvalidInputError: unknown MuJoCo env 'mujoco:InvertedPendulum-v4'; did you \
mean 'mujoco:InvertedPendulum-v5'? valid: mujoco:InvertedPendulum-v5, mujoco:HalfCheetah-v5, \
mujoco:Hopper-v5
    """
    text = spec.strip() if isinstance(spec, str) else spec
    name = text[len(_PREFIX) :] if isinstance(text, str) and text.startswith(_PREFIX) else text
    if name not in ENV_IDS:
        raise _unknown("MuJoCo env", spec, [_PREFIX + e for e in ENV_IDS])
    return name


def require_mujoco() -> None:
    """Import mujoco and minari, or one line naming the extra that installs them."""
    try:
        import minari  # noqa: F401
        import mujoco  # noqa: F401
    except ImportError as error:
        raise InvalidInputError(
            f"the MuJoCo tasks need mujoco and minari ({error.name} is not installed): "
            f"{MUJOCO_EXTRA}"
        ) from None


def make_env(spec: str, **kwargs) -> gymnasium.Env:
    """``gymnasium.make(ID, **kwargs)`` for the spec ``mujoco:ID`` (:func:`env_id`).

    >>> env = make_env("mujoco:InvertedPendulum-v5")
    >>> env.observation_space.shape, env.action_space.shape, env.unwrapped.dt
    ((4,), (1,), 0.04)
    """
    name = env_id(spec)
    require_mujoco()
    return gymnasium.make(name, **kwargs)


def _require_policies(name: str) -> None:
    if name not in _POLICY_ENVS:
        valid = ", ".join(_PREFIX + e for e in _POLICY_ENVS)
        raise InvalidInputError(
            f"hand-made behaviour policies exist for {valid} only; got {_PREFIX + name}: make "
            f"its datasets from a SAC run (exactrl dataset make {_PREFIX + name} --quality "
            "medium --from-run DIR ...; bench/make_halfcheetah.py)"
        )


# --------------------------------------------------------------------------------------------
# the expert: LQR on a finite-difference linearization
# --------------------------------------------------------------------------------------------
def _model(env_spec: str):
    env = make_env(env_spec)
    model, frame_skip = env.unwrapped.model, env.unwrapped.frame_skip
    env.close()
    return model, frame_skip


def upright_state(env_spec: str = "mujoco:InvertedPendulum-v5") -> np.ndarray:
    r"""The upright rest state :math:`z^* = (0, \theta^*, 0, 0)` of InvertedPendulum-v5: the
    pole angle at which gravity exerts no torque, the root of the hinge's acceleration at rest
    (``mj_forward``, ``scipy.optimize.brentq``).

    It is not :math:`\theta = 0`: the pole capsule of ``inverted_pendulum.xml`` runs from
    (0, 0, 0) to (0.001, 0, 0.6), so :math:`\theta^* = -\arctan(0.001/0.6) = -1.667 \cdot
    10^{-3}` rad (at :math:`\theta = 0` the pole accelerates at 0.05 rad/s²).

    >>> z = upright_state()
    >>> bool(abs(z[1] + np.arctan(0.001 / 0.6)) < 1e-12), z[[0, 2, 3]].tolist()
    (True, [0.0, 0.0, 0.0])
    """
    _require_policies(env_id(env_spec))
    import mujoco

    model, _ = _model(env_spec)

    def hinge_acceleration(theta: float) -> float:
        data = mujoco.MjData(model)
        data.qpos[:] = (0.0, theta)
        mujoco.mj_forward(model, data)
        return float(data.qacc[1])

    theta = scipy.optimize.brentq(hinge_acceleration, -0.05, 0.05, xtol=1e-15)
    return np.array([0.0, theta, 0.0, 0.0])


def linearize(
    env_spec: str = "mujoco:InvertedPendulum-v5", eps: float = 1e-6
) -> tuple[np.ndarray, np.ndarray]:
    r"""The one-env-step map :math:`z_{t+1} = f(z_t, a_t)`, :math:`z = (q, \dot q)`, linearized at
    the upright rest state :math:`z^*` (:func:`upright_state`), :math:`a = 0`, by central finite
    differences: :math:`f(z^* + \delta, a) \approx z^* + A \delta + B a`.

    :math:`f` runs ``frame_skip`` ``mujoco.mj_step`` calls on a fresh ``MjData`` of the env's
    model with ``qpos``, ``qvel`` and ``ctrl`` set, as the env's ``step`` does;
    :math:`A_{:,j} = (f(z^* + \epsilon e_j, 0) - f(z^* - \epsilon e_j, 0)) / 2\epsilon`, and
    :math:`B` likewise in :math:`a`. On InvertedPendulum-v5, :math:`z` is the observation.

    Returns
    -------
    A : ndarray, shape (nq + nv, nq + nv)
    B : ndarray, shape (nq + nv, nu)

    Examples
    --------
    >>> A, B = linearize()
    >>> bool(np.abs(np.linalg.eigvals(A)).max() > 1)  # upright is unstable without control
    True
    """
    z_star = upright_state(env_spec)
    import mujoco

    model, frame_skip = _model(env_spec)
    nq, nv, nu = model.nq, model.nv, model.nu

    def step(z: np.ndarray, a: np.ndarray) -> np.ndarray:
        data = mujoco.MjData(model)
        data.qpos[:], data.qvel[:], data.ctrl[:] = z[:nq], z[nq:], a
        for _ in range(frame_skip):
            mujoco.mj_step(model, data)
        return np.concatenate([data.qpos, data.qvel])

    z0, a0 = z_star, np.zeros(nu)
    A = np.stack(
        [(step(z0 + eps * e, a0) - step(z0 - eps * e, a0)) / (2 * eps) for e in np.eye(nq + nv)],
        axis=1,
    )
    B = np.stack(
        [(step(z0, a0 + eps * e) - step(z0, a0 - eps * e)) / (2 * eps) for e in np.eye(nu)],
        axis=1,
    )
    return A, B


def lqr_gain(
    state_cost: Sequence[float] = LQR_COSTS[0], action_cost: float = LQR_COSTS[1]
) -> np.ndarray:
    r"""The discrete LQR gain :math:`K` of :func:`linearize` (InvertedPendulum-v5): :math:`a_t =
    -K \delta_t`, :math:`\delta_t = z_t - z^*`, minimizes :math:`\sum_t \delta_t^\top Q
    \delta_t + R\,a_t^2` for the linear dynamics :math:`\delta_{t+1} = A\delta_t + B a_t`.

    :math:`K = (R + B^\top P B)^{-1} B^\top P A` with :math:`P` the solution of the discrete
    algebraic Riccati equation :math:`P = A^\top P A - A^\top P B (R + B^\top P B)^{-1}
    B^\top P A + Q` (``scipy.linalg.solve_discrete_are``), :math:`Q =
    \mathrm{diag}(\text{state\_cost})`, :math:`R = \text{action\_cost}`.

    Returns
    -------
    ndarray, shape (1, 4)

    Examples
    --------
    >>> A, B = linearize()
    >>> K = lqr_gain()
    >>> bool(np.abs(np.linalg.eigvals(A - B @ K)).max() < 1)  # the closed loop is stable
    True
    """
    A, B = linearize()
    Q = np.diag(np.asarray(state_cost, dtype=np.float64))
    R = np.array([[float(action_cost)]])
    P = scipy.linalg.solve_discrete_are(A, B, Q, R)
    return np.linalg.solve(R + B.T @ P @ B, B.T @ P @ A)


# --------------------------------------------------------------------------------------------
# behaviour policies
# --------------------------------------------------------------------------------------------
@dataclasses.dataclass(frozen=True)
class BoxPolicy:
    r"""A policy on a Box action space: :math:`a = \mathrm{clip}(G s + b + \xi, \text{low},
    \text{high})` with :math:`\xi \sim \mathcal N(0, \text{noise}^2 I)`, or (``uniform``)
    :math:`a \sim U[\text{low}, \text{high}]`.

    Calling it on one observation gives the action, float32 of shape (act_dim,); a stochastic
    policy (``uniform`` or ``noise > 0``) needs the generator ``rng`` (:func:`rollouts` passes
    its own).

    Attributes
    ----------
    name : str
        ``expert``, ``medium``, ``random`` or a user's label.
    gain : tuple of tuples, shape (act_dim, obs_dim)
        :math:`G`; ignored when ``uniform``.
    bias : tuple of floats, shape (act_dim,)
        :math:`b` (default zeros).
    low, high : tuple of floats, shape (act_dim,)
        The action box.
    noise : float
        Standard deviation of the Gaussian action noise, >= 0.
    uniform : bool
        Uniform in the box instead of :math:`G s`.

    Examples
    --------
    >>> policy = BoxPolicy("pd", gain=((0.0, 10.0, 0.0, 2.0),), low=(-3.0,), high=(3.0,))
    >>> policy(np.array([0.0, 0.1, 0.0, 0.5])).tolist()  # 10 * 0.1 + 2 * 0.5
    [2.0]
    >>> policy(np.array([0.0, 0.2, 0.0, 1.0])).tolist()  # clipped at the bound
    [3.0]
    """

    name: str
    gain: tuple[tuple[float, ...], ...]
    low: tuple[float, ...]
    high: tuple[float, ...]
    bias: tuple[float, ...] | None = None
    noise: float = 0.0
    uniform: bool = False

    def __post_init__(self) -> None:
        gain = np.asarray(self.gain, dtype=np.float64)
        low = np.asarray(self.low, dtype=np.float64).reshape(-1)
        high = np.asarray(self.high, dtype=np.float64).reshape(-1)
        bias = np.zeros(low.size) if self.bias is None else np.asarray(self.bias, np.float64)
        if bias.shape != low.shape or not np.all(np.isfinite(bias)):
            raise InvalidInputError(
                f"BoxPolicy.bias must be {low.size} finite numbers; got {self.bias!r}"
            )
        if gain.ndim != 2 or gain.shape[0] != low.size or not np.all(np.isfinite(gain)):
            raise InvalidInputError(
                f"BoxPolicy.gain must be finite, of shape (act_dim, obs_dim) = ({low.size}, .); "
                f"got shape {gain.shape}"
            )
        if low.shape != high.shape or not np.all(
            np.isfinite(low) & np.isfinite(high) & (low < high)
        ):
            raise InvalidInputError(
                f"BoxPolicy.low < high must be finite and of one shape; got low {low.tolist()}, "
                f"high {high.tolist()}"
            )
        if not (np.isfinite(self.noise) and self.noise >= 0):
            raise InvalidInputError(
                f"the action noise (--noise) must be a finite number >= 0; got {self.noise!r}"
            )
        object.__setattr__(self, "gain", tuple(tuple(row) for row in gain.tolist()))
        object.__setattr__(self, "bias", tuple(bias.tolist()))
        object.__setattr__(self, "low", tuple(low.tolist()))
        object.__setattr__(self, "high", tuple(high.tolist()))
        object.__setattr__(self, "noise", float(self.noise))
        object.__setattr__(self, "uniform", bool(self.uniform))

    @property
    def stochastic(self) -> bool:
        """Whether a call needs ``rng``."""
        return self.uniform or self.noise > 0

    def __call__(self, obs: np.ndarray, rng: np.random.Generator | None = None) -> np.ndarray:
        if self.stochastic and not isinstance(rng, np.random.Generator):
            raise InvalidInputError(
                f"the stochastic policy {self.name!r} needs rng=np.random.default_rng(seed)"
            )
        low, high = np.asarray(self.low), np.asarray(self.high)
        if self.uniform:
            return rng.uniform(low, high).astype(np.float32)
        action = np.asarray(self.gain) @ np.asarray(obs, dtype=np.float64) + np.asarray(self.bias)
        if self.noise > 0:
            action = action + self.noise * rng.standard_normal(action.shape)
        return np.clip(action, low, high).astype(np.float32)

    def params(self) -> dict:
        """The parameters as a JSON-ready dict (for dataset metadata)."""
        out = dataclasses.asdict(self)
        out["gain"] = [list(row) for row in self.gain]
        out["low"], out["high"], out["bias"] = list(self.low), list(self.high), list(self.bias)
        out["kind"] = _KINDS.get(self.name, "uniform" if self.uniform else "linear")
        return out


def behavior_policy(
    name: str, env_spec: str = "mujoco:InvertedPendulum-v5", noise: float = 0.0
) -> BoxPolicy:
    """The behaviour policy ``name`` (``expert``, ``medium``, ``random``) of the task ``env_spec``.

    ``expert``: :math:`G = -K` of :func:`lqr_gain`, :math:`b = K z^*` (:func:`upright_state`);
    ``medium``: :math:`G = (0, k_p, 0, k_d)` with :data:`MEDIUM_GAINS`; ``random``: uniform
    (on every task; ``expert`` and ``medium`` on InvertedPendulum-v5 only).
    ``noise``: Gaussian action noise of that standard deviation (not for ``random``; a noisy
    dataset needs its own ``name``, the default id names the quality only).

    >>> behavior_policy("medium").gain
    ((0.0, 10.0, 0.0, 2.0),)
    >>> behavior_policy("expret")
    Traceback (most recent call last):
    ...
    exactrl.errors.InvalidInputError: unknown MuJoCo behaviour policy 'expret'; did you mean \
'expert'? valid: expert, medium, random
    """
    task = env_id(env_spec)
    if name not in POLICY_NAMES:
        raise _unknown("MuJoCo behaviour policy", name, POLICY_NAMES)
    if name != "random":
        _require_policies(task)
    env = make_env(env_spec)
    space, obs_dim = env.action_space, int(np.prod(env.observation_space.shape))
    env.close()
    box = {"low": tuple(space.low.tolist()), "high": tuple(space.high.tolist())}
    if name == "random":
        if noise:
            raise InvalidInputError(f"noise applies to expert and medium, not random; got {noise}")
        gain = ((0.0,) * obs_dim,) * space.shape[0]
        return BoxPolicy(name, gain=gain, uniform=True, **box)
    if name == "expert":
        K = lqr_gain()
        return BoxPolicy(name, gain=-K, bias=K @ upright_state(env_spec), noise=noise, **box)
    kp, kd = MEDIUM_GAINS
    return BoxPolicy(name, gain=((0.0, kp, 0.0, kd),), noise=noise, **box)


# --------------------------------------------------------------------------------------------
# the dataset container
# --------------------------------------------------------------------------------------------
_OWNER = "MujocoDataset"
#: ``params()["kind"]`` of the behaviour policies.
_KINDS = {"expert": "lqr", "medium": "pd-angle-only", "random": "uniform"}


@dataclasses.dataclass(frozen=True, eq=False)
class MujocoDataset(EpisodeSteps):
    r"""``N`` transitions of a MuJoCo task in episodes, validated once (arrays read-only).

    The Box-action counterpart of :class:`function_approx.gym_tasks.GymDataset` (the same rules
    and episode bookkeeping: ``len``, ``num_episodes``, ``starts``, ``returns``,
    ``episode_rewards``).

    Attributes
    ----------
    obs, next_obs : ndarray of float32, shape (N, obs_dim)
        :math:`s_n` and :math:`s'_n`; within an episode ``next_obs[n] == obs[n + 1]``.
    action : ndarray of float32, shape (N, act_dim)
    reward : ndarray of float64, shape (N,)
    terminated : ndarray of bool, shape (N,)
        A true terminal (discount :math:`\gamma (1 - \mathrm{terminated})`).
    truncated : ndarray of bool, shape (N,)
        The time limit ended the episode (bootstrap from ``next_obs``).
    episode : ndarray of int64, shape (N,)
        Nonnegative, non-decreasing.
    metadata : dict
        JSON-ready: ``env_id``, ``episodes``, ``env_seeds``, ``mean_return``, ``std_return``,
        the versions; a dataset of :func:`make_dataset` adds ``quality``, ``policy``, ``seed``,
        ... and, read by :func:`load_dataset`, ``dataset_id``, ``path``, ``ref_min_score``,
        ``ref_max_score``.

    Examples
    --------
    >>> data = rollouts("mujoco:InvertedPendulum-v5", behavior_policy("random"), 2, seed=0)
    >>> data.obs.shape[1], data.action.shape[1], data.action.dtype, data.num_episodes
    (4, 1, dtype('float32'), 2)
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
        obs = np.asarray(self.obs)
        act = np.asarray(self.action)
        obs_dim = obs.shape[1] if obs.ndim == 2 else 0
        act_dim = act.shape[1] if act.ndim == 2 else 0
        if not obs_dim or not act_dim:
            raise InvalidInputError(
                f"{_OWNER}.obs and .action must have shape (N, dim) with dim >= 1; got "
                f"{obs.shape} and {act.shape}"
            )
        arrays = {
            "obs": _float_array("obs", obs, (obs_dim,), np.float32, _OWNER),
            "action": _float_array("action", act, (act_dim,), np.float32, _OWNER),
            "reward": _float_array("reward", self.reward, (), np.float64, _OWNER),
            "next_obs": _float_array("next_obs", self.next_obs, (obs_dim,), np.float32, _OWNER),
            "terminated": _flag_array("terminated", self.terminated, _OWNER),
            "truncated": _flag_array("truncated", self.truncated, _OWNER),
            "episode": _int_array("episode", self.episode, _OWNER),
        }
        metadata = _check_steps(_OWNER, arrays, self.metadata)
        for name, value in arrays.items():
            object.__setattr__(self, name, _readonly(value))
        object.__setattr__(self, "metadata", metadata)


def batch_arrays(data: MujocoDataset, gamma: float) -> dict[str, np.ndarray]:
    r"""The arrays of the trainer's transition table: those of
    :func:`function_approx.gym_tasks.batch_arrays` (the same keys and rules: ``discount``
    :math:`= \gamma (1 - \mathrm{terminated})`, start states weighted :math:`1/E`), with
    ``action`` float32 of shape (N, act_dim).

    Examples
    --------
    >>> data = rollouts("mujoco:InvertedPendulum-v5", behavior_policy("random"), 1, seed=0)
    >>> arrays = batch_arrays(data, 0.99)
    >>> arrays["action"].shape[1], float(arrays["discount"][-1]), float(arrays["discount"][0])
    (1, 0.0, 0.99)
    """
    if not isinstance(data, MujocoDataset):
        raise InvalidInputError(
            f"batch_arrays needs a MujocoDataset (load_dataset or rollouts); got "
            f"{type(data).__name__}"
        )
    return gym_tasks.batch_arrays(data, gamma)


# --------------------------------------------------------------------------------------------
# roll-outs
# --------------------------------------------------------------------------------------------
@dataclasses.dataclass
class _Episode:
    seed: int
    observations: list  # T + 1 observations, float64 as the env returns them
    actions: list
    rewards: list
    terminations: list
    truncations: list


def _collect(name: str, act: Callable, episodes: int, rng: np.random.Generator) -> list[_Episode]:
    """Run ``act`` for ``episodes`` whole episodes; the env's own float64 observations."""
    env = make_env(name)
    low, high = env.action_space.low, env.action_space.high
    shape = env.action_space.shape
    step = (lambda obs: act(obs, rng)) if isinstance(act, BoxPolicy) and act.stochastic else act
    out = []
    try:
        for _ in range(episodes):
            seed = int(rng.integers(2**31))
            obs, _ = env.reset(seed=seed)
            episode = _Episode(seed, [obs], [], [], [], [])
            while True:
                result = step(obs)
                try:
                    action = np.asarray(result, dtype=np.float32).reshape(shape)
                except (TypeError, ValueError):
                    raise InvalidInputError(
                        f"a policy must return {shape[0]} numbers for {name}; got {result!r:.80}"
                    ) from None
                if not np.all(np.isfinite(action)):
                    raise InvalidInputError(f"a policy returned a non-finite action {action}")
                # the action applied: MuJoCo clamps ctrl to ctrlrange likewise
                action = np.clip(action, low, high)
                obs, reward, terminated, truncated, _ = env.step(action)
                episode.observations.append(obs)
                episode.actions.append(action)
                episode.rewards.append(float(reward))
                episode.terminations.append(bool(terminated))
                episode.truncations.append(bool(truncated))
                if terminated or truncated:
                    break
            out.append(episode)
    finally:
        env.close()
    return out


def _versions() -> dict:
    import mujoco

    return {
        "exactrl_version": exactrl.__version__,
        "gymnasium_version": gymnasium.__version__,
        "mujoco_version": mujoco.__version__,
    }


def _to_dataset(name: str, episodes: list[_Episode], metadata: dict) -> MujocoDataset:
    lengths = [len(e.rewards) for e in episodes]
    arrays = {
        "obs": np.concatenate([np.asarray(e.observations[:-1]) for e in episodes]),
        "next_obs": np.concatenate([np.asarray(e.observations[1:]) for e in episodes]),
        "action": np.concatenate([np.asarray(e.actions) for e in episodes]),
        "reward": np.concatenate([e.rewards for e in episodes]),
        "terminated": np.concatenate([e.terminations for e in episodes]).astype(bool),
        "truncated": np.concatenate([e.truncations for e in episodes]).astype(bool),
        "episode": np.repeat(np.arange(len(episodes)), lengths),
    }
    returns = np.array([sum(e.rewards) for e in episodes])
    info = {
        "env_id": name,
        "episodes": len(episodes),
        "env_seeds": [e.seed for e in episodes],
        "mean_return": float(returns.mean()),
        "std_return": float(returns.std()),
        **_versions(),
    }
    return MujocoDataset(**arrays, metadata={**info, **metadata})


def rollouts(
    env_spec: str, act: Callable[[np.ndarray], np.ndarray], episodes: int, seed: int
) -> MujocoDataset:
    r"""``episodes`` whole episodes of the policy ``act`` on the task ``env_spec``.

    Parameters
    ----------
    env_spec : str
        ``mujoco:ID``.
    act : callable
        One observation (float64, shape (obs_dim,)) to an action of shape (act_dim,); the action
        is clipped to the action box (MuJoCo clamps the control likewise) and recorded clipped.
        A stochastic :class:`BoxPolicy` draws its noise from the roll-outs' generator.
    episodes : int
        At least 1.
    seed : int
        ``np.random.default_rng(seed)`` gives the reset seed of each episode (module docstring).

    Returns
    -------
    MujocoDataset
        ``metadata`` records ``env_id``, ``episodes``, ``env_seeds``, the mean/std return.

    Examples
    --------
    >>> data = rollouts("mujoco:InvertedPendulum-v5", lambda obs: np.zeros(1), 1, seed=0)
    >>> bool(data.terminated[-1]), data.returns.tolist() == [len(data) - 1.0]  # 0 at the end
    (True, True)
    """
    name = env_id(env_spec)
    episodes = _check_int("episodes", episodes, 1)
    seed = _check_int("seed", seed, 0)
    return _to_dataset(name, _collect(name, act, episodes, np.random.default_rng(seed)), {})


def evaluate_policy(
    env_spec: str, act: Callable[[np.ndarray], np.ndarray], episodes: int, seed: int
) -> np.ndarray:
    """Undiscounted returns of ``act`` over ``episodes`` seeded episodes: ``rollouts(env_spec, act,
    episodes, seed).returns`` (float64, shape (episodes,)).

    >>> evaluate_policy("mujoco:InvertedPendulum-v5", behavior_policy("expert"), 2, seed=0).tolist()
    [1000.0, 1000.0]
    """
    return rollouts(env_spec, act, episodes, seed).returns


def measure_reference_returns(
    env_spec: str, episodes: dict[str, int] | None = None, seed: int = REFERENCE_SEED
) -> tuple[float, float]:
    """``(R_random, R_expert)``: the mean returns of ``random`` and ``expert`` over
    ``episodes`` (default :data:`REFERENCE_EPISODES`: 1000 and 20), both with ``seed`` (what
    :data:`REFERENCE_RETURNS` caches)."""
    counts = {**REFERENCE_EPISODES, **(episodes or {})}
    return tuple(
        float(evaluate_policy(env_spec, behavior_policy(name, env_spec), counts[name], seed).mean())
        for name in ("random", "expert")
    )


def _reference_path() -> str:
    return os.path.join(datasets_root(), REFERENCE_FILE)


def _recorded_references() -> dict:
    path = _reference_path()
    if not os.path.exists(path):
        return {}
    try:
        with open(path) as f:
            return json.load(f)
    except (OSError, ValueError) as error:
        raise InvalidInputError(
            f"{path} is not a readable JSON file of reference returns ({error}); remove it and "
            "make a dataset from a finished SAC run again"
        ) from None


def has_reference_returns(env_spec: str) -> bool:
    """Whether :func:`reference_returns` knows the task's (without raising).

    >>> has_reference_returns("mujoco:InvertedPendulum-v5")
    True
    """
    name = env_id(env_spec)
    return name in REFERENCE_RETURNS or name in _recorded_references()


def reference_returns(env_spec: str) -> tuple[float, float]:
    """``(R_random, R_expert)`` of the task: :data:`REFERENCE_RETURNS` (InvertedPendulum-v5),
    else the ones recorded from a SAC run in :data:`REFERENCE_FILE` under Minari's root
    (:func:`record_reference_returns`).

    >>> reference_returns("mujoco:InvertedPendulum-v5")
    (5.092, 1000.0)
    """
    name = env_id(env_spec)
    if name in REFERENCE_RETURNS:
        return REFERENCE_RETURNS[name]
    recorded = _recorded_references().get(name)
    if recorded is None:
        raise InvalidInputError(
            f"no reference returns for {name} under {datasets_root()} (MINARI_DATASETS_PATH): "
            f"its R_expert is a finished SAC run's final return, recorded when a dataset is "
            f"first made from the run: exactrl dataset make {_PREFIX + name} --quality expert "
            "--from-run DIR --episodes N"
        )
    return float(recorded["random"]), float(recorded["expert"])


def normalized_score(env_spec: str, returns: float | np.ndarray) -> float | np.ndarray:
    r"""D4RL's normalized score :math:`100 (R - R_{\rm random}) / (R_{\rm expert} -
    R_{\rm random})` with :func:`reference_returns`.

    >>> scores = normalized_score("mujoco:InvertedPendulum-v5", np.array([5.092, 1000.0]))
    >>> bool(np.allclose(scores, [0.0, 100.0], rtol=0.0, atol=1e-12))
    True
    """
    low, high = reference_returns(env_spec)
    return 100.0 * (np.asarray(returns, dtype=np.float64) - low) / (high - low)


# --------------------------------------------------------------------------------------------
# datasets in Minari's format
# --------------------------------------------------------------------------------------------
def _id_re() -> re.Pattern:
    from minari.dataset.minari_dataset import DATASET_ID_RE

    return DATASET_ID_RE


def dataset_id(name: str) -> str:
    """The Minari id of a dataset name: the name itself if it ends in ``-vN``, else ``name-v0``.

    >>> dataset_id("ip-medium"), dataset_id("exactrl/invertedpendulum/medium-v1")
    ('ip-medium-v0', 'exactrl/invertedpendulum/medium-v1')
    """
    text = name.strip() if isinstance(name, str) else ""
    match = _id_re().fullmatch(text) if text else None
    if not match:
        raise InvalidInputError(
            f"dataset name {name!r} is not a Minari id: (namespace/)name(-vN) of letters, "
            "digits, '-' and '_', e.g. exactrl/invertedpendulum/medium-v0 or ip-medium"
        )
    return text if match.group("version") is not None else f"{text}-v0"


def _default_id(name: str, quality: str) -> str:
    return f"{_NAMESPACE}/{name.split('-')[0].lower()}/{quality}-v0"


@contextlib.contextmanager
def minari_root(path: str | os.PathLike) -> Iterator[None]:
    """Minari's root set to ``path`` for the block (Minari reads ``MINARI_DATASETS_PATH`` at
    each call; not thread-safe)."""
    old = os.environ.get("MINARI_DATASETS_PATH")
    os.environ["MINARI_DATASETS_PATH"] = os.fspath(path)
    try:
        yield
    finally:
        if old is None:
            del os.environ["MINARI_DATASETS_PATH"]
        else:
            os.environ["MINARI_DATASETS_PATH"] = old


def datasets_root() -> str:
    """Minari's root folder: ``MINARI_DATASETS_PATH``, default ``~/.minari/datasets`` (made if
    missing)."""
    from minari.storage.datasets_root_dir import get_dataset_path

    try:
        return os.fspath(get_dataset_path())
    except OSError as error:
        where = os.environ.get("MINARI_DATASETS_PATH", "~/.minari/datasets")
        raise InvalidInputError(
            f"cannot use the dataset folder {where} ({error.strerror}); set MINARI_DATASETS_PATH "
            f"to a folder you can write"
        ) from None


def _exists_error(did: str, path: str) -> InvalidInputError:
    return InvalidInputError(
        f"dataset {did!r} already exists at {path}; datasets are never overwritten: pass another "
        f"--name, or remove it (minari delete {did}, or rm -r {path})"
    )


def _buffers(episodes: list[_Episode]) -> list:
    from minari.data_collector import EpisodeBuffer

    return [
        EpisodeBuffer(
            id=i,
            seed=e.seed,
            observations=np.asarray(e.observations),
            actions=np.asarray(e.actions),
            rewards=np.asarray(e.rewards),
            terminations=np.asarray(e.terminations),
            truncations=np.asarray(e.truncations),
        )
        for i, e in enumerate(episodes)
    ]


def _write(
    did: str, name: str, episodes: list[_Episode], metadata: dict, source: str | None = None
) -> str:
    """Write the Minari dataset ``did`` under a hidden folder of the root, then rename it into
    place; returns its folder. ``source`` says where the episodes come from (default: the
    behaviour policy ``metadata["quality"]``)."""
    algorithm = f"exactrl behaviour policy: {metadata['quality']}"
    if source is None:
        source = f"the behaviour policy {metadata['quality']!r}"
    else:
        algorithm = f"exactrl {metadata['quality']}: {source}"
    import minari
    from minari.namespace import create_namespace, list_local_namespaces

    root = datasets_root()
    target = os.path.join(root, did)
    if os.path.exists(target):
        raise _exists_error(did, target)
    scratch = tempfile.mkdtemp(prefix=_TMP_PREFIX, dir=root)
    try:
        with minari_root(scratch), warnings.catch_warnings():
            # Minari warns about every optional field left out (code_permalink, author_email)
            warnings.filterwarnings("ignore", message=".*is set to None", category=UserWarning)
            dataset = minari.create_dataset_from_buffers(
                dataset_id=did,
                buffer=_buffers(episodes),
                env=name,
                eval_env=name,
                algorithm_name=algorithm,
                author="exactrl",
                description=(
                    f"{name}, {metadata['episodes']} episodes of {source} "
                    f"(exactrl.function_approx.mujoco_tasks); mean return "
                    f"{metadata['mean_return']:.1f}"
                ),
                ref_min_score=metadata["reference_returns"][0],
                ref_max_score=metadata["reference_returns"][1],
                data_format="hdf5",
            )
            dataset.storage.update_metadata({_META_KEY: metadata})
        namespace = os.path.dirname(did)
        if namespace:
            with contextlib.suppress(ValueError):  # made meanwhile by another process
                if namespace not in list_local_namespaces():
                    create_namespace(namespace)
        os.makedirs(os.path.dirname(target), exist_ok=True)
        if os.path.exists(target):
            raise _exists_error(did, target)
        os.rename(os.path.join(scratch, did), target)  # atomic on one file system
    finally:
        shutil.rmtree(scratch, ignore_errors=True)
    return target


def make_dataset(
    env_spec: str,
    quality: str,
    episodes: int,
    seed: int = 0,
    name: str | None = None,
    noise: float | dict[str, float] = 0.0,
) -> str:
    """Collect ``episodes`` episodes of the behaviour policy ``quality`` and write them as a
    Minari dataset; returns its id.

    Parameters
    ----------
    env_spec : str
        ``mujoco:InvertedPendulum-v5``.
    quality : str
        ``expert``, ``medium``, ``random`` or ``medium-expert`` (the first ``ceil(episodes / 2)``
        episodes from ``medium``, the rest from ``expert``, one generator in that order).
    episodes : int
        At least 1.
    seed : int
        ``np.random.default_rng(seed)`` draws each episode's reset seed and the policy's noise.
    name : str, optional
        The Minari id (:func:`dataset_id`); default ``exactrl/invertedpendulum/QUALITY-v0``.
    noise : float or dict
        Gaussian action noise of ``expert`` and ``medium`` (0: deterministic), or one per policy,
        ``{"medium": 1.0, "expert": 0.5}`` (medium-expert; a policy not named gets 0).

    Returns
    -------
    str
        The dataset id, for :func:`load_dataset` and ``minari.load_dataset``.

    Raises
    ------
    InvalidInputError
        An unknown task or quality, a bad count or seed, a malformed name, or an id that exists.

    Notes
    -----
    The metadata (Minari's key ``exactrl``): ``env_id``, ``quality``, ``policy`` (name ->
    :meth:`BoxPolicy.params`), ``episodes_per_policy``, ``seed``, ``episodes``,
    ``transitions``, ``env_seeds``, ``mean_return``, ``std_return``, ``reference_returns``,
    ``format_version``, ``time_s`` (collection) and the versions of exactrl, gymnasium, mujoco and
    minari. Minari's ``ref_min_score``/``ref_max_score`` are :func:`reference_returns`.
    """
    name_ = env_id(env_spec)
    if quality not in QUALITIES:
        raise _unknown("MuJoCo dataset quality", quality, QUALITIES)
    _require_policies(name_)
    episodes = _check_int("episodes", episodes, 1)
    seed = _check_int("seed", seed, 0)
    did = dataset_id(name) if name is not None else _default_id(name_, quality)
    require_mujoco()
    import minari

    target = os.path.join(datasets_root(), did)
    if os.path.exists(target):  # before collecting, not only after
        raise _exists_error(did, target)
    start = time.perf_counter()
    rng = np.random.default_rng(seed)
    names = [quality] if quality in POLICY_NAMES else ["medium", "expert"]
    counts = [episodes] if quality in POLICY_NAMES else [(episodes + 1) // 2, episodes // 2]
    if quality == "random" and (noise if not isinstance(noise, dict) else any(noise.values())):
        raise InvalidInputError(f"noise applies to expert and medium, not random; got {noise}")
    if isinstance(noise, dict):
        unknown = sorted(set(noise) - {"medium", "expert"})
        if unknown:
            raise InvalidInputError(
                f"noise per policy takes the keys medium and expert; got {unknown[0]!r}"
            )
        stds = {n: float(noise.get(n, 0.0)) for n in names}
    else:
        stds = {n: noise for n in names}
    policies = {
        n: behavior_policy(n, env_spec, noise=0.0 if n == "random" else stds[n]) for n in names
    }
    collected = [
        e
        for n, c in zip(names, counts, strict=True)
        if c
        for e in _collect(name_, policies[n], c, rng)
    ]
    returns = np.array([sum(e.rewards) for e in collected])
    metadata = {
        "format_version": _FORMAT_VERSION,
        "env_id": name_,
        "quality": quality,
        "policy": {n: p.params() for n, p in policies.items()},
        "episodes_per_policy": dict(zip(names, counts, strict=True)),
        "seed": seed,
        "episodes": episodes,
        "transitions": int(sum(len(e.rewards) for e in collected)),
        "env_seeds": [e.seed for e in collected],
        "mean_return": float(returns.mean()),
        "std_return": float(returns.std()),
        "reference_returns": list(reference_returns(name_)),
        "time_s": round(time.perf_counter() - start, 3),
        **_versions(),
        "minari_version": minari.__version__,
    }
    _write(did, name_, collected, metadata)
    return did


# --------------------------------------------------------------------------------------------
# datasets from a SAC run (the tasks without hand-made policies: HalfCheetah-v5, Hopper-v5)
# --------------------------------------------------------------------------------------------
#: The qualities of :func:`make_dataset_from_run`.
RUN_QUALITIES = ("medium", "medium-replay", "expert")


def _run_record(env_spec: str | None, run_dir: str | os.PathLike) -> dict:
    """The ``config.json`` of the SAC run in ``run_dir`` on ``env_spec`` (None: any task),
    refused otherwise."""
    path = os.path.join(os.fspath(run_dir), "config.json")
    if not os.path.isfile(path):
        task = "mujoco:HalfCheetah-v5" if env_spec is None else _PREFIX + env_id(env_spec)
        raise InvalidInputError(
            f"no run in {os.fspath(run_dir)!r} (no config.json): train one with 'exactrl train "
            f"sac {task} --out DIR' or bench/make_halfcheetah.py"
        )
    with open(path) as f:
        record = json.load(f)
    if record.get("algorithm") != "sac":
        raise InvalidInputError(
            f"datasets come from a SAC run; {os.fspath(run_dir)!r} holds a "
            f"{record.get('algorithm')!r} run"
        )
    if env_spec is not None and record.get("env") != _PREFIX + env_id(env_spec):
        raise InvalidInputError(
            f"the run in {os.fspath(run_dir)!r} trained on {record.get('env')}, not "
            f"{_PREFIX + env_id(env_spec)}"
        )
    return record


def _evaluations(run_dir: str | os.PathLike) -> list[dict]:
    """The evaluated rows of the run's ``metrics.csv``: ``{"step", "return", ...}`` floats."""
    import csv

    path = os.path.join(os.fspath(run_dir), "metrics.csv")
    if not os.path.isfile(path):
        return []
    with open(path, newline="") as f:
        rows = list(csv.DictReader(f))
    return [
        {k: float(v) for k, v in row.items() if v not in ("", None)}
        for row in rows
        if row.get("return") not in ("", None)
    ]


def _finished(run_dir: str | os.PathLike, record: dict) -> dict:
    """The run's ``summary.json``, which :class:`~function_approx.trainer.Trainer` writes once the
    run reaches its steps (refused before)."""
    path = os.path.join(os.fspath(run_dir), "summary.json")
    if not os.path.isfile(path):
        evaluated = _evaluations(run_dir)
        at = int(evaluated[-1]["step"]) if evaluated else 0
        raise InvalidInputError(
            f"the run in {os.fspath(run_dir)!r} is not finished (last evaluation at step {at} "
            f"of {record['config']['steps']}); resume it first (exactrl train sac "
            f"{record['env']} --resume --out {os.fspath(run_dir)} with its settings, or rerun "
            "bench/make_halfcheetah.py)"
        )
    with open(path) as f:
        return json.load(f)


def medium_step(run_dir: str | os.PathLike) -> int:
    r"""The medium checkpoint of a finished SAC run: among the evaluated steps with a kept
    checkpoint (``checkpoints/step-K.pt``, ``Trainer.keep_checkpoints``), the one whose
    evaluated return is closest to a third of the final evaluated return (D4RL's "trained to
    approximately 1/3 the performance of the expert"; ties to the earlier step)."""
    from function_approx.trainer import kept_checkpoint

    folder = os.fspath(run_dir)
    record = _run_record(None, folder)
    _finished(folder, record)
    rows = _evaluations(folder)
    kept = [r for r in rows if os.path.exists(os.path.join(folder, kept_checkpoint(r["step"])))]
    if not rows or not kept:
        raise InvalidInputError(
            f"the run in {folder!r} kept no checkpoint at its evaluations (checkpoints/step-K.pt); "
            "train it with keep_checkpoints (bench/make_halfcheetah.py) or pass the step"
        )
    target = rows[-1]["return"] / 3.0
    return int(min(kept, key=lambda r: (abs(r["return"] - target), r["step"]))["step"])


def _load_run(env_spec: str, run_dir: str | os.PathLike, step: int | None):
    """``(trainer, record, checkpoint path)``: the run's learner and replay source restored from
    ``checkpoints/last.pt`` (``step`` None) or ``checkpoints/step-K.pt`` with
    ``Trainer.load``; the caller's global torch RNG left as it was."""
    import torch

    import function_approx as fa
    from function_approx.config import config_from_dict
    from function_approx.trainer import CHECKPOINT, kept_checkpoint

    folder = os.fspath(run_dir)
    record = _run_record(env_spec, folder)
    path = os.path.join(folder, CHECKPOINT if step is None else kept_checkpoint(step))
    if not os.path.exists(path):
        kept = (
            sorted(
                int(m.group(1))
                for entry in os.listdir(os.path.join(folder, "checkpoints"))
                if (m := re.fullmatch(r"step-(\d+)\.pt", entry))
            )
            if os.path.isdir(os.path.join(folder, "checkpoints"))
            else []
        )
        raise InvalidInputError(
            f"the run in {folder!r} has no checkpoint {path}; kept steps: "
            f"{', '.join(map(str, kept)) or 'none'}"
        )
    cfg = config_from_dict(fa.learner_class("sac").config_class, record["config"])
    if cfg.device.startswith("cuda") and not torch.cuda.is_available():
        raise InvalidInputError(
            f"the run in {folder!r} trained on {cfg.device}; torch sees no CUDA device here: "
            "make its datasets on a machine with one"
        )
    run = fa.create(cfg, record["env"], evaluate=lambda learner: {})
    with torch.random.fork_rng(devices=[]):
        run.load(path)
    return run, record, path


def _draws(learner, seed: int) -> Callable[[np.ndarray], np.ndarray]:
    """The policy's stochastic actions (a tanh-Gaussian draw per step, D4RL's), from a torch
    generator of its own seeded by ``(seed, 1)``."""
    import torch

    stream = int(np.random.SeedSequence([seed, 1]).generate_state(1, np.uint64)[0] >> 1)
    generator = torch.Generator(device=learner.device).manual_seed(stream)

    def act(obs: np.ndarray) -> np.ndarray:
        x = torch.as_tensor(obs, dtype=learner.dtype, device=learner.device)[None]
        return learner.act(x, generator)[0].double().cpu().numpy()

    return act


def random_return(env_spec: str) -> float:
    """R_random: :data:`RANDOM_RETURNS`, else measured now (uniform actions,
    ``REFERENCE_EPISODES["random"]`` episodes, seed :data:`REFERENCE_SEED`)."""
    name = env_id(env_spec)
    if name in RANDOM_RETURNS:
        return RANDOM_RETURNS[name]
    episodes = REFERENCE_EPISODES["random"]
    policy = behavior_policy("random", name)
    return float(evaluate_policy(name, policy, episodes, REFERENCE_SEED).mean())


def record_reference_returns(env_spec: str, run_dir: str | os.PathLike) -> tuple[float, float]:
    r"""Record the task's reference returns from a finished SAC run, unless recorded already;
    returns those in force (:func:`reference_returns`).

    :math:`R_{\rm expert}` is the run's final policy's mean return (D4RL's convention: its expert
    is its best SAC policy) over ``REFERENCE_EPISODES["expert"]`` = 20 episodes of its
    stochastic actions, seed :data:`REFERENCE_SEED`; :math:`R_{\rm random}` is
    :func:`random_return`. Kept in :data:`REFERENCE_FILE` under Minari's root (written
    atomically, never overwritten: another run's datasets are scored against the first run's
    expert; delete the file's entry to record another), with where each number comes from.
    """
    from exactrl._atomic import atomic_open

    name = env_id(env_spec)
    if has_reference_returns(name):
        return reference_returns(name)
    record = _run_record(name, run_dir)
    _finished(run_dir, record)
    run, _, path = _load_run(name, run_dir, None)
    episodes = REFERENCE_EPISODES["expert"]
    expert = rollouts(name, _draws(run.learner, REFERENCE_SEED), episodes, REFERENCE_SEED)
    entry = {
        "random": random_return(name),
        "expert": float(expert.returns.mean()),
        "random_source": {
            "policy": "uniform",
            "episodes": REFERENCE_EPISODES["random"],
            "seed": REFERENCE_SEED,
        },
        "expert_source": {
            "run": os.path.abspath(os.fspath(run_dir)),
            "checkpoint": os.path.abspath(path),
            "step": run.step,
            "actions": "draws",
            "episodes": episodes,
            "seed": REFERENCE_SEED,
            "std_return": float(expert.returns.std()),
        },
    }
    recorded = _recorded_references()
    recorded.setdefault(name, entry)  # another process may have recorded it meanwhile
    with atomic_open(_reference_path(), "w") as f:
        json.dump(recorded, f, indent=2, sort_keys=True)
        f.write("\n")
    return reference_returns(name)


def _replay_episodes(table: dict[str, np.ndarray]) -> tuple[list[_Episode], bool]:
    """The buffer's transitions (push order) as episodes; an episode the checkpoint cut is kept,
    its last step marked truncated. Returns ``(episodes, cut)``."""
    index = table["episode"]
    starts = np.flatnonzero(np.r_[True, index[1:] != index[:-1]])
    out, cut = [], False
    for rows in np.split(np.arange(len(index)), starts[1:]):
        terminations = table["terminated"][rows].copy()
        truncations = table["truncated"][rows].copy()
        if not (terminations[-1] or truncations[-1]):
            truncations[-1], cut = True, True
        observations = np.concatenate([table["obs"][rows], table["next_obs"][rows[-1:]]])
        out.append(
            _Episode(
                seed=None,  # the replay source does not keep its episodes' reset seeds
                observations=observations.astype(np.float64),
                actions=table["action"][rows],
                rewards=table["reward"][rows],
                terminations=terminations,
                truncations=truncations,
            )
        )
    return out, cut


def make_dataset_from_run(
    env_spec: str,
    run_dir: str | os.PathLike,
    quality: str,
    episodes: int | None = None,
    seed: int = 0,
    name: str | None = None,
    step: int | None = None,
) -> str:
    r"""A Minari dataset of a task from a SAC run (D4RL's way); returns its id.

    Parameters
    ----------
    env_spec : str
        ``mujoco:ID`` (HalfCheetah-v5; any task a SAC run trained on).
    run_dir : path
        The run folder of ``exactrl train sac`` or ``bench/make_halfcheetah.py``; its
        ``config.json`` gives the config, the policy comes from a checkpoint through
        ``Trainer.load``.
    quality : str
        ``medium`` or ``expert``: ``episodes`` whole episodes of the checkpoint's policy, its
        **stochastic** actions (a draw of the tanh-Gaussian at every step, as D4RL's datasets;
        not the mode the evaluations run). ``medium-replay``: the checkpoint's replay buffer,
        every transition SAC saw up to it (all of them unless the buffer's capacity was
        reached: then the newest), the episodes as pushed; an episode the checkpoint cut is
        kept, its last step marked truncated (``metadata["cut_episode"]``).
    episodes : int, optional
        ``medium``/``expert``: at least 1 (HalfCheetah's episodes are all 1000 steps).
        ``medium-replay``: not given (the buffer decides).
    seed : int
        ``np.random.default_rng(seed)`` draws each episode's reset seed, a torch generator
        seeded by ``(seed, 1)`` the actions.
    name : str, optional
        The Minari id (:func:`dataset_id`); default ``exactrl/TASK/QUALITY-v0``.
    step : int, optional
        The checkpoint: ``checkpoints/step-K.pt``. Default: :func:`medium_step` for ``medium``
        and ``medium-replay`` (a third of the final return), ``checkpoints/last.pt`` (the final
        policy) for ``expert``.

    Returns
    -------
    str
        The dataset id.

    Raises
    ------
    InvalidInputError
        No run (or not a SAC run, or another task's) in ``run_dir``; an unknown quality; a
        missing checkpoint; a run not finished when the task has no reference returns yet (the
        first dataset records them, :func:`record_reference_returns`); bad counts; an id that
        exists.

    Notes
    -----
    The metadata (key ``exactrl``) holds what :func:`make_dataset`'s does (``quality``,
    ``seed``, ``episodes``, ``transitions``, ``env_seeds`` — None for the replay buffer's —,
    ``mean_return``, ``std_return``, ``reference_returns``, ``time_s``, the versions) and
    ``run``: the folder, the checkpoint, its ``step``, the ``config`` and ``versions`` of its
    ``config.json``, the run's evaluated return at that step (``eval_return``, the mode's) and
    ``policy_return`` (the mean return of these episodes: the measured return of the policy's
    draws); ``medium-replay`` adds ``buffer`` (``env_steps``, ``first_env_step``,
    ``capacity``) and ``cut_episode``.
    """
    name_ = env_id(env_spec)
    if quality not in RUN_QUALITIES:
        raise _unknown(f"quality of a dataset from a run (on {name_})", quality, RUN_QUALITIES)
    replay = quality == "medium-replay"
    if replay:
        if episodes is not None:
            raise InvalidInputError(
                f"medium-replay is the run's replay buffer: it takes no episode count; got "
                f"episodes = {episodes!r}"
            )
    else:
        episodes = _check_int("episodes", episodes, 1)
    seed = _check_int("seed", seed, 0)
    if step is not None:
        step = _check_int("step", step, 1)
    did = dataset_id(name) if name is not None else _default_id(name_, quality)
    require_mujoco()
    import minari

    record = _run_record(name_, run_dir)
    target = os.path.join(datasets_root(), did)
    if os.path.exists(target):  # before any work
        raise _exists_error(did, target)
    start = time.perf_counter()
    references = record_reference_returns(name_, run_dir)
    if step is None and quality != "expert":
        step = medium_step(run_dir)
    run, _, path = _load_run(name_, run_dir, step)
    extra: dict = {}
    if replay:
        table = run.source.table()
        collected, cut = _replay_episodes(table)
        source = f"the replay buffer of a SAC run at step {run.step}"
        extra = {
            "buffer": {
                "env_steps": run.source.env_steps,
                "first_env_step": run.source.env_steps - len(table["reward"]),
                "capacity": run.source.capacity,
            },
            "cut_episode": cut,
        }
    else:
        collected = _collect(
            name_, _draws(run.learner, seed), episodes, np.random.default_rng(seed)
        )
        source = f"a SAC policy at step {run.step} (stochastic actions)"
    returns = np.array([float(np.sum(e.rewards)) for e in collected])
    evaluated = {int(r["step"]): r["return"] for r in _evaluations(run_dir)}
    metadata = {
        "format_version": _FORMAT_VERSION,
        "env_id": name_,
        "quality": quality,
        "policy": {"kind": "sac", "actions": "replay buffer" if replay else "draws"},
        "seed": seed,
        "episodes": len(collected),
        "transitions": int(sum(len(e.rewards) for e in collected)),
        "env_seeds": [e.seed for e in collected],
        "mean_return": float(returns.mean()),
        "std_return": float(returns.std()),
        "reference_returns": list(references),
        "run": {
            "dir": os.path.abspath(os.fspath(run_dir)),
            "checkpoint": os.path.abspath(path),
            "step": run.step,
            "config": record["config"],
            "versions": record.get("versions", {}),
            "eval_return": evaluated.get(run.step),
            "policy_return": float(returns.mean()),
        },
        **extra,
        "time_s": round(time.perf_counter() - start, 3),
        **_versions(),
        "minari_version": minari.__version__,
    }
    _write(did, name_, collected, metadata, source=source)
    return did


def _resolve(name_or_id: str) -> str:
    """The stored id of ``name_or_id``: itself, or (no ``-vN``) the highest local version."""
    text = name_or_id.strip() if isinstance(name_or_id, str) else ""
    match = _id_re().fullmatch(text) if text else None
    if not match:
        dataset_id(name_or_id)  # raises the malformed-name error
    if match.group("version") is not None:
        return text
    root = datasets_root()
    folder, base = os.path.split(os.path.join(root, text))
    pattern = re.compile(re.escape(base) + r"-v(\d+)")
    versions = [
        int(m.group(1))
        for entry in (os.listdir(folder) if os.path.isdir(folder) else [])
        if (m := pattern.fullmatch(entry))
    ]
    return f"{text}-v{max(versions)}" if versions else f"{text}-v0"


def load_dataset(name_or_id: str) -> MujocoDataset:
    """The dataset ``name_or_id`` (an id, or a name without ``-vN``: its highest version), read
    with ``minari.load_dataset``.

    Observations and actions become float32; ``next_obs`` are Minari's observations shifted by
    one within each episode (Minari stores T + 1 per episode). ``metadata`` is the ``exactrl``
    metadata of :func:`make_dataset` plus ``dataset_id``, ``path``, ``ref_min_score`` and
    ``ref_max_score``.

    Raises
    ------
    InvalidInputError
        No such dataset under the root (the message names the root and how to make one).
    """
    require_mujoco()
    import minari

    did = _resolve(name_or_id)
    root = datasets_root()
    path = os.path.join(root, did)
    if not os.path.isdir(os.path.join(path, "data")):
        raise InvalidInputError(
            f"no dataset {name_or_id!r} under {root} (MINARI_DATASETS_PATH); make one with "
            "'exactrl dataset make mujoco:InvertedPendulum-v5 --quality medium --episodes N' "
            "or see 'exactrl dataset list'"
        )
    dataset = minari.load_dataset(did)
    raw = dataset.storage.metadata
    metadata = copy.deepcopy(raw.get(_META_KEY, {}))
    gym_spec = json.loads(raw["env_spec"]) if isinstance(raw.get("env_spec"), str) else {}
    metadata.setdefault("env_id", gym_spec.get("id"))
    metadata.update(
        dataset_id=did,
        path=path,
        ref_min_score=raw.get("ref_min_score"),
        ref_max_score=raw.get("ref_max_score"),
    )
    columns: dict[str, list] = {key: [] for key in _ARRAYS}
    for e, episode in enumerate(dataset.iterate_episodes()):
        observations = np.asarray(episode.observations)
        columns["obs"].append(observations[:-1])
        columns["next_obs"].append(observations[1:])
        columns["action"].append(np.asarray(episode.actions).reshape(len(episode), -1))
        columns["reward"].append(np.asarray(episode.rewards, dtype=np.float64))
        columns["terminated"].append(np.asarray(episode.terminations, dtype=bool))
        columns["truncated"].append(np.asarray(episode.truncations, dtype=bool))
        columns["episode"].append(np.full(len(episode), e, dtype=np.int64))
    arrays = {key: np.concatenate(values) for key, values in columns.items()}
    try:
        return MujocoDataset(**arrays, metadata=metadata)
    except InvalidInputError as error:
        raise InvalidInputError(f"{path}: {error}") from None


def list_datasets() -> list[dict]:
    """The datasets under Minari's root: one dict each with ``id``, ``env``, ``quality`` (None
    for one not made here), ``episodes``, ``transitions``, ``mean_return`` and ``std_return``
    (None likewise), ``path``; sorted by id. Read from the metadata only (no episode is loaded)."""
    require_mujoco()
    import minari

    root = datasets_root()  # first: a root that cannot be used is one clear line
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", UserWarning)  # Minari: "Misconfigured dataset ..."
        found = minari.list_local_datasets()
    out = []
    for did, raw in sorted(found.items()):
        ours = raw.get(_META_KEY, {})
        gym_spec = json.loads(raw["env_spec"]) if isinstance(raw.get("env_spec"), str) else {}
        out.append(
            {
                "id": did,
                "env": ours.get("env_id", gym_spec.get("id")),
                "quality": ours.get("quality"),
                "episodes": int(raw.get("total_episodes", 0)),
                "transitions": int(raw.get("total_steps", 0)),
                "mean_return": ours.get("mean_return"),
                "std_return": ours.get("std_return"),
                "path": os.path.join(root, did),
            }
        )
    return out


def main(argv: list[str] | None = None) -> int:
    """Measure every behaviour policy: ``python -m function_approx.mujoco_tasks --episodes 20``."""
    parser = argparse.ArgumentParser(description=main.__doc__)
    parser.add_argument("--episodes", type=int, default=20)
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--env", default="mujoco:InvertedPendulum-v5")
    args = parser.parse_args(argv)
    print(f"{'policy':8s} {'mean':>8s} {'std':>7s} {'min':>5s} {'max':>5s}  ({args.episodes} ep.)")
    for name in POLICY_NAMES:
        returns = evaluate_policy(
            args.env, behavior_policy(name, args.env), args.episodes, args.seed
        )
        print(
            f"{name:8s} {returns.mean():8.3f} {returns.std():7.3f} "
            f"{returns.min():5.0f} {returns.max():5.0f}"
        )
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
