r"""From a config and an environment to a ready trainer: :func:`create`.

On a tabular environment (any exactrl ``ENV``: ``nchain``, ``gridmaze:map=umaze``, ``gym:ID`` with
``P``, an ``.npz``) the data are

- for the offline learners (IQL, EIQL, CQL, CQL-IM, BC: ``data = "dataset"``), an
  :class:`exactrl.datasets.Dataset`: given, or a ``--dataset`` spec, by default 100 episodes of the
  environment's default behaviour policy (always left on Lineworld, else uniform), exactly as
  ``exactrl solve iql ENV`` uses without ``--behavior``;
- for REPS and Q-REPS (``data = "transitions"``), ``N`` i.i.d. transitions from the occupancy
  measure of the uniform policy (:func:`exactrl.sampling.sample_transitions`), exactly as
  ``exactrl sample qreps ENV --transitions N`` draws them.

The trainer's default evaluation is the extracted policy's exact value in the true MDP,
:math:`J(\pi) = \langle\nu_0, V^\pi\rangle` (``policy_value``).

On CartPole (``cartpole`` or ``gym:CartPole-v1``, :mod:`function_approx.gym_tasks`) observations
are float vectors (features ``random-relu:WxL`` or ``mlp:...``) and

- the offline learners train on a :class:`~function_approx.gym_tasks.GymDataset` (given, or a
  spec ``cartpole:QUALITY[,episodes=N][,seed=S]``, by default ``cartpole:medium``);
- REPS and Q-REPS train online (:class:`~function_approx.data.OnlineBatches`): each iteration runs
  the current policy for ``iteration_episodes`` episodes and takes ``iteration_steps`` steps on
  them.

On a MuJoCo task (``mujoco:ID``, :mod:`function_approx.mujoco_tasks`) actions are vectors in a
box (the learners' continuous heads, default features ``mlp:256,256``) and

- the offline learners (IQL, EIQL, CQL, BC) train on a dataset made here in Minari's format
  (``exactrl dataset make``), named by ``--dataset`` (no default: a dataset is made on purpose);
- SAC trains online from a replay buffer (:class:`~function_approx.data.ReplayBatches`).

Every evaluation runs the extracted policy's mode for ``eval_episodes`` seeded episodes (the same
start states every time: :data:`EVAL_SEED`) and reports the mean ``return``, its D4RL-style
``normalized_return`` (100 (R - R_random)/(R_expert - R_random), with the reference returns
measured here and stored with the task; left out on a task that has none yet, HalfCheetah-v5
before its first dataset from a SAC run), and the value check that needs
no exact solver: ``q_s0``, the learned :math:`Q(s_0, \pi(s_0))` averaged over the start states,
beside ``mc_return_s0``, the Monte-Carlo discounted return of the same episodes. Online runs also
log ``episodes`` and ``train_return_last5``, the mean return of the last 5 training episodes.
"""

from __future__ import annotations

import dataclasses
from typing import Any

import numpy as np
import torch

from exactrl.errors import InvalidInputError
from exactrl.mdp import TabularMDP
from function_approx.config import TrainConfig
from function_approx.data import TransitionTable, make_source
from function_approx.features import Features, parse_features
from function_approx.networks import Task
from function_approx.trainer import Trainer

__all__ = [
    "DEFAULT_TRANSITIONS",
    "EVAL_SEED",
    "GYM_ENVS",
    "GymRun",
    "TabularRun",
    "create",
    "is_gym",
    "is_mujoco",
]

#: REPS/Q-REPS transitions drawn when none are given (as ``exactrl sample``).
DEFAULT_TRANSITIONS = 10_000

#: The ENV strings of the vector task.
GYM_ENVS = ("cartpole", "gym:CartPole-v1")

#: Seeds the evaluation episodes (never the training data's seeds).
EVAL_SEED = 1_000_003

#: The CartPole dataset offline learners get without one.
DEFAULT_GYM_DATASET = "cartpole:medium"


class TabularRun(Trainer):
    """A :class:`~function_approx.trainer.Trainer` on a tabular MDP, with its tables.

    Attributes
    ----------
    mdp : TabularMDP
        The true MDP.
    data : Dataset or Transitions
        What the learner trains on.
    table : TransitionTable
        The same, as arrays.
    """

    def __init__(self, learner, source, *, mdp: TabularMDP, data, table, **kwargs: Any) -> None:
        super().__init__(learner, source, **kwargs)
        self.mdp = mdp
        self.data = data
        self.table = table

    def q_table(self) -> np.ndarray:
        """The learner's (S, A) float64 table (:meth:`Learner.q_table`)."""
        return self.learner.q_table(self.mdp)

    def policy_table(self) -> np.ndarray:
        """The learner's extracted (S, A) policy."""
        return self.learner.policy_table(self.mdp)


class GymRun(Trainer):
    """A :class:`~function_approx.trainer.Trainer` on a vector task, CartPole or MuJoCo (module
    docstring).

    Attributes
    ----------
    data : GymDataset, MujocoDataset or None
        The offline dataset (None online: the episodes are in ``source.returns``).
    gamma : float
    """

    def __init__(self, learner, source, *, data, gamma: float, **kwargs: Any) -> None:
        super().__init__(learner, source, **kwargs)
        self.data = data
        self.gamma = gamma


def is_gym(env) -> bool:
    """Whether ``env`` names the vector task (:data:`GYM_ENVS`)."""
    return isinstance(env, str) and env.strip().lower() in {e.lower() for e in GYM_ENVS}


#: The discount of the vector tasks (CartPole, MuJoCo) unless a learner's config sets ``gamma``
#: (the Q-REPS paper's and the offline RL papers' 0.99).
GYM_GAMMA = 0.99


def cfg_gamma(cfg: TrainConfig) -> float:
    """The discount of a vector-task run: the config's ``gamma`` if it has one, else
    :data:`GYM_GAMMA`."""
    gamma = getattr(cfg, "gamma", None)
    return GYM_GAMMA if gamma is None else float(gamma)


def _rollout_evaluator(run: GymRun, rollouts, normalized):
    """The evaluation of a vector task (module docstring): ``rollouts(act, episodes, seed)``
    gives the episodes of a policy, ``normalized(mean return)`` the D4RL-style score in percent
    (None where the task has no reference returns yet: no ``normalized_return`` column).
    """
    from function_approx import gym_tasks

    cfg = run.config
    continuous = run.learner.head.continuous

    def evaluate(learner) -> dict[str, float]:
        def act(obs: np.ndarray):
            x = torch.as_tensor(obs, dtype=learner.dtype, device=learner.device)[None]
            action = learner.act(x)[0]
            return action.double().cpu().numpy() if continuous else int(action)

        episodes = rollouts(act, cfg.eval_episodes, EVAL_SEED)
        returns = episodes.returns
        starts = episodes.starts
        s0 = torch.as_tensor(episodes.obs[starts], dtype=learner.dtype, device=learner.device)
        a0 = torch.as_tensor(episodes.action[starts], device=learner.device)
        if continuous:
            a0 = a0.to(learner.dtype)
        q0 = learner.q_at(s0, a0)
        mc = gym_tasks.discounted_returns(episodes.episode_rewards(), run.gamma)
        score = normalized(returns.mean())
        out = {
            "return": float(returns.mean()),
            "return_std": float(returns.std()),
            **({} if score is None else {"normalized_return": float(score)}),
            "q_s0": float(q0.double().mean()),
            "mc_return_s0": float(mc.mean()),
        }
        history = getattr(run.source, "returns", None)
        if history:
            out["episodes"] = float(len(history))
            out["train_return_last5"] = float(np.mean(history[-5:]))
        return out

    return evaluate


def _gym_evaluator(run: GymRun):
    from function_approx import gym_tasks

    return _rollout_evaluator(
        run,
        lambda act, n, seed: gym_tasks.collect_episodes(act, n, np.random.default_rng(seed)),
        lambda mean: 100.0 * gym_tasks.normalized_return(mean),
    )


def _check_obs_scale(cfg: TrainConfig, obs_dim: int, where: str) -> None:
    if cfg.obs_scale is not None and len(cfg.obs_scale) != obs_dim:
        raise InvalidInputError(
            f"obs_scale needs one number per observation coordinate ({obs_dim} on {where}); got "
            f"{len(cfg.obs_scale)}: {list(cfg.obs_scale)}"
        )


def _vector_run(cfg: TrainConfig, cls, task: Task, env: str, source_of, evaluator, *, out,
                evaluate, meta) -> GymRun:  # fmt: skip
    """What the CartPole and the MuJoCo runs share: the seeded learner, its batch source
    (``source_of(learner, dtype, device, record) -> (data, source, table or None)``, None for
    online sources), the run, its evaluation (``evaluate``, else ``evaluator(run)``) and the
    critic diagnostics (which need the fixed table of an offline source)."""
    dtype = torch.float64 if cfg.dtype == "float64" else torch.float32
    device = torch.device(cfg.device)
    torch.manual_seed(cfg.seed)
    learner = cls(cfg, task)
    record = {"algorithm": cfg.learner, "env": env, **(meta or {})}
    data, source, table = source_of(learner, dtype, device, record)
    run = GymRun(learner, source, data=data, gamma=task.gamma, out=out, meta=record)
    run.evaluate_fn = evaluate or evaluator(run)
    if cfg.diagnostics:
        if table is None:
            raise InvalidInputError("diagnostics: online learners have no fixed batch to read")
        _with_diagnostics(run, table, dtype, device)
    return run


def _create_gym(cfg: TrainConfig, cls, env: str, data, out, evaluate, meta) -> GymRun:
    from function_approx import gym_tasks
    from function_approx.data import OnlineBatches

    gamma = cfg_gamma(cfg)
    online = cls.data == "transitions"
    task = Task(
        num_actions=gym_tasks.NUM_ACTIONS,
        gamma=gamma,
        obs_dim=gym_tasks.OBS_DIM,
        online=online,
        obs_scale=cfg.obs_scale,
    )
    _check_obs_scale(cfg, gym_tasks.OBS_DIM, "CartPole")

    def source_of(learner, dtype, device, record):
        if online:
            if data is not None:
                raise InvalidInputError(
                    f"{cfg.learner} trains online on CartPole; it takes no --dataset"
                )
            source = OnlineBatches(
                learner,
                gym_tasks.collect_episodes,
                lambda episodes: gym_tasks.batch_arrays(episodes, gamma),
                episodes=cfg.iteration_episodes,
                iteration_steps=cfg.iteration_steps,
                batch_size=cfg.batch_size,
                seed=cfg.seed,
                dtype=dtype,
                device=device,
            )
            return None, source, None
        given = DEFAULT_GYM_DATASET if data is None else data
        if isinstance(given, str):
            record.setdefault("dataset", given)
            given = gym_tasks.gym_dataset_from_spec(given)
        if not isinstance(given, gym_tasks.GymDataset):
            raise InvalidInputError(
                f"offline learners on CartPole train on a GymDataset or a spec "
                f"cartpole:QUALITY[,episodes=N][,seed=S]; got {type(given).__name__}"
            )
        table = TransitionTable(**gym_tasks.batch_arrays(given, gamma), tabular=False)
        return given, make_source(table, cfg.batch_size, cfg.seed, dtype, device), table

    return _vector_run(
        cfg, cls, task, env, source_of, _gym_evaluator, out=out, evaluate=evaluate, meta=meta
    )


def is_mujoco(env) -> bool:
    """Whether ``env`` names a MuJoCo task, ``mujoco:ID`` (:mod:`function_approx.mujoco_tasks`)."""
    return isinstance(env, str) and env.strip().lower().startswith("mujoco:")


def _create_mujoco(cfg: TrainConfig, cls, env: str, data, out, evaluate, meta) -> GymRun:
    """A run on a MuJoCo task (module docstring): offline learners on a Minari dataset made here
    (``exactrl dataset make``), SAC online with a replay buffer."""
    from function_approx import mujoco_tasks
    from function_approx.data import ReplayBatches

    spec = env.strip()
    probe = mujoco_tasks.make_env(spec)
    space = probe.action_space
    obs_dim = int(np.prod(probe.observation_space.shape))
    probe.close()
    gamma = cfg_gamma(cfg)
    _check_obs_scale(cfg, obs_dim, spec)
    task = Task(
        num_actions=None,
        gamma=gamma,
        obs_dim=obs_dim,
        obs_scale=cfg.obs_scale,
        action_dim=int(np.prod(space.shape)),
        action_low=tuple(float(x) for x in np.ravel(space.low)),
        action_high=tuple(float(x) for x in np.ravel(space.high)),
    )
    if not cls.box_actions:
        raise InvalidInputError(
            f"{cfg.learner} needs a finite action set; on {spec} (a box of actions) use one of "
            f"{', '.join(_continuous_learners())}"
        )

    def source_of(learner, dtype, device, record):
        if cls.data == "replay":
            if data is not None:
                raise InvalidInputError(
                    f"{cfg.learner} trains online on {spec}; it takes no --dataset"
                )
            source = ReplayBatches(
                learner,
                lambda: mujoco_tasks.make_env(spec),
                capacity=cfg.replay_capacity,
                start_steps=cfg.start_steps,
                batch_size=cfg.batch_size or DEFAULT_REPLAY_BATCH,
                seed=cfg.seed,
                gamma=gamma,
                dtype=dtype,
                device=device,
            )
            return None, source, None
        if data is None:
            raise InvalidInputError(
                f"{cfg.learner} on {spec} needs --dataset NAME (make one with: exactrl dataset "
                f"make {spec} --quality medium --episodes 100; list them with exactrl dataset list)"
            )
        given = data
        if isinstance(given, str):
            record.setdefault("dataset", given)
            given = mujoco_tasks.load_dataset(given)
        if not isinstance(given, mujoco_tasks.MujocoDataset):
            raise InvalidInputError(
                f"offline learners on {spec} train on a MujocoDataset or a dataset name; got "
                f"{type(given).__name__}"
            )
        made_on = given.metadata.get("env_id")
        if made_on is not None and made_on != mujoco_tasks.env_id(spec):
            raise InvalidInputError(
                f"the dataset was made on {made_on}, not {mujoco_tasks.env_id(spec)}; train on "
                f"mujoco:{made_on} or make a dataset for {spec}"
            )
        table = TransitionTable(**mujoco_tasks.batch_arrays(given, gamma), tabular=False)
        return given, make_source(table, cfg.batch_size, cfg.seed, dtype, device), table

    def evaluator(run: GymRun):
        return _rollout_evaluator(
            run,
            lambda act, n, seed: mujoco_tasks.rollouts(spec, act, n, seed),
            lambda mean: (
                mujoco_tasks.normalized_score(spec, mean)
                if mujoco_tasks.has_reference_returns(spec)
                else None
            ),
        )

    return _vector_run(
        cfg, cls, task, spec, source_of, evaluator, out=out, evaluate=evaluate, meta=meta
    )


def _continuous_learners() -> list[str]:
    import function_approx

    return [n for n in function_approx.LEARNERS if function_approx.learner_class(n).box_actions]


def _with_diagnostics(run: Trainer, table: TransitionTable, dtype, device) -> None:
    """Add the critic diagnostics to ``run``'s evaluation, on a batch fixed now: the expected
    loss, or one minibatch of a generator of its own (never the training source's)."""
    cfg = run.config
    if not cfg.diagnostics:
        return
    if not hasattr(run.learner, "critic_loss"):
        raise InvalidInputError(
            f"diagnostics: {cfg.learner} has no critic loss to diagnose (CQL and CQL-IM have)"
        )
    from function_approx.diagnostics import diagnostics_evaluator

    batch = make_source(table, cfg.batch_size, cfg.seed + 7919, dtype, device).next()
    run.evaluate_fn = diagnostics_evaluator(batch, run.evaluate_fn)


#: ``features=None`` on each kind of task (TrainConfig.features); MuJoCo's are the IQL and CQL
#: papers' two 256-unit layers.
DEFAULT_FEATURES = {
    "tabular": "onehot",
    "online": "random-relu:200x2",
    "offline": "mlp:64,64",
    "mujoco": "mlp:256,256",
}

#: The minibatch of online replay learners (SAC) when ``batch_size`` is None.
DEFAULT_REPLAY_BATCH = 256


def _with_default_features(
    cfg: TrainConfig, *, gym: bool, online: bool, mujoco: bool = False
) -> TrainConfig:
    if cfg.features is not None:
        return cfg
    kind = "mujoco" if mujoco else "tabular" if not gym else "online" if online else "offline"
    return dataclasses.replace(cfg, features=DEFAULT_FEATURES[kind])


def _mdp(env) -> tuple[TabularMDP, str]:
    if isinstance(env, TabularMDP):
        return env, "<TabularMDP>"
    if not isinstance(env, str):
        raise InvalidInputError(
            f"env must be an ENV string or a TabularMDP; got {type(env).__name__}"
        )
    from exactrl import envs

    return envs.make(env), env


def _features(cfg: TrainConfig, env, mdp: TabularMDP, features: Features | None) -> Features | None:
    spec = parse_features(cfg.features)
    if spec.kind == "coarse":
        from exactrl.envs import geometry
        from exactrl.features import gridmaze_coarse

        maze = geometry(env) if isinstance(env, str) else None
        if maze is None:
            raise InvalidInputError(
                f"--features {spec}: the coarse map needs a gridmaze ENV (e.g. "
                f"gridmaze:map=umaze); got {env if isinstance(env, str) else 'a TabularMDP'}"
            )
        phi, psi = gridmaze_coarse(maze, spec.block)
        return Features.from_matrices(mdp.num_states, mdp.num_actions, phi, psi)
    if spec.kind == "linear" and features is None:
        raise InvalidInputError(
            "--features linear needs your features: create(..., linear_features=Features."
            "from_matrices(S, A, phi=..., psi=...)); from the command line use onehot, coarse:B, "
            "random-relu or mlp"
        )
    return features


def tabular_data(
    kind: str, mdp: TabularMDP, env: str | TabularMDP, data: Any, seed: int
) -> tuple[Any, TransitionTable]:
    """``(data, TransitionTable)`` for a learner that trains on ``kind`` data (module docstring)."""
    if kind == "transitions":
        from exactrl import dp, sampling

        if data is None or isinstance(data, int):
            n = DEFAULT_TRANSITIONS if data is None else data
            p0 = dp.occupancy_measure(mdp, mdp.uniform_policy())
            data = sampling.sample_transitions(mdp, p0, n, np.random.default_rng(seed))
        if not isinstance(data, sampling.Transitions):
            raise InvalidInputError(
                f"REPS/Q-REPS train on Transitions (or their number N); got {type(data).__name__}"
            )
        sampling.check_transitions(data, mdp)
        return data, TransitionTable.from_transitions(data, mdp.gamma, mdp.nu0)
    from exactrl import datasets

    if data is None:
        from exactrl.cli import default_behavior

        data = default_behavior(env if isinstance(env, str) else "")
    if isinstance(data, str):
        data = datasets.dataset_from_spec(mdp, data)
    if not isinstance(data, datasets.Dataset):
        raise InvalidInputError(
            f"offline learners train on a Dataset or a --dataset spec; got {type(data).__name__}"
        )
    if (data.num_states, data.num_actions) != (mdp.num_states, mdp.num_actions):
        raise InvalidInputError(
            f"the dataset has S, A = {data.num_states}, {data.num_actions}; the MDP "
            f"{mdp.num_states}, {mdp.num_actions}"
        )
    return data, TransitionTable.from_dataset(data, mdp.gamma, mdp.nu0)


def _policy_value(run: TabularRun):
    from exactrl import dp

    def evaluate(learner) -> dict[str, float]:
        return {"policy_value": dp.policy_value(run.mdp, learner.policy_table(run.mdp))}

    return evaluate


def create(
    cfg: TrainConfig,
    env: str | TabularMDP,
    *,
    data: Any = None,
    linear_features: Features | None = None,
    out=None,
    evaluate=None,
    meta: dict[str, Any] | None = None,
) -> TabularRun | GymRun:
    """The trainer of the learner ``cfg`` configures, on ``env`` (module docstring).

    Parameters
    ----------
    cfg : TrainConfig
        A learner's config (``function_approx.make_config("iql", ...)``).
    env : str or TabularMDP
        An exactrl ``ENV`` string, an MDP, ``cartpole`` or ``mujoco:ID``.
    data : Dataset, GymDataset, MujocoDataset, str, Transitions or int, optional
        Offline learners: a dataset or a ``--dataset`` spec (on MuJoCo a dataset name).
        REPS/Q-REPS on a tabular ENV: Transitions or their number N. Online learners: None.
    linear_features : Features, optional
        The user's ``phi``/``psi`` for the config's ``features="linear"``.
    out : path, optional
        The run folder (:mod:`function_approx.trainer`).
    evaluate : callable, optional
        ``evaluate(learner) -> {name: float}``; default: the policy's exact value on a tabular
        ENV, seeded roll-outs of its mode on a vector task (module docstring).
    meta : dict, optional
        Recorded in ``config.json`` and ``summary.json``.
    """
    import function_approx

    if not isinstance(cfg, TrainConfig):
        raise InvalidInputError(f"create needs a learner config; got {type(cfg).__name__}")
    cls = function_approx.learner_class(cfg.learner)
    cfg = _with_default_features(
        cfg, gym=is_gym(env), online=cls.data == "transitions", mujoco=is_mujoco(env)
    )
    if cfg.device.startswith("cuda") and not torch.cuda.is_available():
        raise InvalidInputError("--device cuda: torch sees no CUDA device here; use --device cpu")
    if is_mujoco(env):
        if linear_features is not None:
            raise InvalidInputError("MuJoCo tasks have no tabular features; use features='mlp:...'")
        return _create_mujoco(cfg, cls, env, data, out, evaluate, meta)
    if is_gym(env):
        if linear_features is not None:
            raise InvalidInputError("CartPole has no tabular features; use features='mlp:...'")
        return _create_gym(cfg, cls, env, data, out, evaluate, meta)
    mdp, env_name = _mdp(env)
    if cfg.obs_scale is not None:
        raise InvalidInputError(
            f"obs_scale scales vector observations; {env_name} is tabular (state indices): drop it"
        )
    if mdp.has_infeasible:
        raise InvalidInputError(
            f"the MDP has {int((~mdp.actions).sum())} infeasible (s, a) pairs; the torch learners "
            f"do not mask actions yet (their policies and maxes range over all actions): solve it "
            f"exactly with 'exactrl solve', or give the learners an MDP without an action mask"
        )
    data, table = tabular_data(cls.data, mdp, env, data, cfg.seed)
    task = Task(
        num_actions=mdp.num_actions,
        gamma=mdp.gamma,
        num_states=mdp.num_states,
        features=_features(cfg, env, mdp, linear_features),
    )
    dtype = torch.float64 if cfg.dtype == "float64" else torch.float32
    torch.manual_seed(cfg.seed)
    learner = cls(cfg, task)
    source = make_source(table, cfg.batch_size, cfg.seed, dtype, torch.device(cfg.device))
    record = {"algorithm": cfg.learner, "env": env_name, **(meta or {})}
    run = TabularRun(learner, source, mdp=mdp, data=data, table=table, out=out, meta=record)
    run.evaluate_fn = evaluate or _policy_value(run)
    _with_diagnostics(run, table, dtype, torch.device(cfg.device))
    return run
