r"""Train a learner on a tabular task and measure it against the exact answer of its objective.

:func:`crosscheck` is what ``exactrl crosscheck ALG ENV`` runs: it trains the learner (by default
on the **expected loss** over the data, ``batch_size=None``: deterministic gradient steps that
converge to the stationary point of the objective on the data), then computes with exactrl the
exact fixed point of the *same* objective on the *same* data
(:func:`function_approx.exact.exact_target`: the dataset's empirical MDP for the offline learners,
the sampled transitions for Q-REPS/REPS) and compares the learned table with it
(:meth:`~function_approx.exact.ExactTarget.compare`). It passes when

.. math::

    \text{max\_abs\_error} = \max_{(s,a)\in\text{support}} |Q_{\rm learned} - Q_{\rm exact}|
    \le \text{rtol}\cdot\max\big(1, \max_{\rm support}|Q_{\rm exact}|\big),

over the pairs the data support (up to the constant gauge for Q-REPS/REPS, per state for BC's
logits; CQL's unsupported pairs are :math:`-\infty` in the exact answer: counted, never compared).

Defaults (:data:`DEFAULTS`): the steps and learning rate per learner with which the default
cross-check (``nchain:gamma=0.9``, the default dataset, one-hot features, expected loss) passes
its tolerance ``rtol = 1e-3``; Adam moves a weight by about ``lr`` per step, so ``lr * steps``
must exceed :math:`\max|Q^*|`, and the cosine schedule's tail does the last digits.
"""

from __future__ import annotations

import time
from typing import Any, TextIO

import numpy as np

import function_approx
from exactrl.errors import InvalidInputError
from exactrl.mdp import TabularMDP
from function_approx.config import objective_params
from function_approx.features import Features

__all__ = ["DEFAULTS", "DEFAULT_RTOL", "crosscheck"]

#: The default tolerance, relative to max(1, max |Q_exact|) (issue 9, part 3).
DEFAULT_RTOL = 1e-3

#: Config values per learner for the default cross-check (module docstring); what is not here
#: is the config's default. Measured max_abs_error on nchain:gamma=0.9, the default data (100
#: uniform episodes = 2000 transitions; Q-REPS/REPS 10^4 transitions), one-hot, expected loss:
#: iql 2000 steps 8.3e-5 (tolerance 0.027; 1000 steps: 0.36, fails); eiql 4000 steps lr 0.05
#: 4.1e-3 (tol 0.035; on gridmaze:map=umaze 2.0e-5, tol 0.01, where lr 0.1 fails at 11);
#: cql 5000 1.4e-4 (tol 0.032; 2000: 0.024, a thin margin); cql-im 5000 1.4e-4 (tol 0.032);
#: bc 1000 5.6e-8 (tol 1e-3); qreps 1000 9.2e-7 (tol 0.097); reps 2000 lr 1.0 1.95e-6 (tol
#: 0.064; lineworld 1.3e-4, tol 1e-3, where lr 0.1 fails at 1.4e-3).
DEFAULTS: dict[str, dict[str, Any]] = {
    "iql": {"steps": 2000, "lr": 0.1},
    "eiql": {"steps": 4000, "lr": 0.05},
    "cql": {"steps": 5000, "lr": 0.1},
    "cql-im": {"steps": 5000, "lr": 0.1},
    "bc": {"steps": 1000, "lr": 0.1},
    "qreps": {"steps": 1000, "lr": 0.1},
    "reps": {"steps": 2000, "lr": 1.0},
}


def _exact_params(algorithm: str, config, features) -> dict[str, Any]:
    """The objective's parameters as the exact target takes them, and the features' matrices."""
    from function_approx import exact

    accepted = exact.PARAMETERS[algorithm]
    params = {k: v for k, v in objective_params(config).items() if k in accepted}
    if features is not None:
        S, A = features.phi.shape[:2] if features.phi is not None else (features.psi.shape[0], 0)
        if "phi" in accepted and features.phi is not None:
            params["phi"] = features.phi.reshape(S * A, -1)
        if "psi" in accepted and features.psi is not None:
            params["psi"] = features.psi
    return params


def crosscheck(
    algorithm: str,
    env: str | TabularMDP,
    *,
    data: Any = None,
    linear_features: Features | None = None,
    rtol: float = DEFAULT_RTOL,
    progress: TextIO | None = None,
    dataset: str | None = None,
    **config: Any,
) -> dict[str, Any]:
    r"""Train ``algorithm`` on the tabular ``env`` and compare with the exact answer.

    Parameters
    ----------
    algorithm : str
        A learner of :data:`function_approx.LEARNERS`.
    env : str or TabularMDP
        An exactrl ``ENV`` string or an MDP.
    data : Dataset, str, Transitions or int, optional
        As :func:`function_approx.runs.create` takes it (default: the environment's default
        dataset, or 10^4 transitions for Q-REPS/REPS).
    linear_features : Features, optional
        The user's ``phi``/``psi`` for ``features="linear"`` (then the exact target is the
        feature-constrained one where the objective has one: Q-REPS, REPS; so is it for
        ``features="coarse:B"``).
    rtol : float
        The tolerance relative to :math:`\max(1, \max|Q_{\rm exact}|)`.
    progress : text stream, optional
        Where the trainer draws its progress bar (only on a terminal).
    dataset : str, optional
        How the data are described in the record (default: ``str(data)``).
    **config
        Config fields (``steps``, ``lr``, ``batch_size``, ``features``, ``tau``, ...) over
        :data:`DEFAULTS` and the config's defaults.

    Returns
    -------
    dict
        ``algorithm, env, max_abs_error, rel_error, tolerance, passed, exact_Q, learned_Q,
        weighted_error, policy_value_gap, normalized_return, steps, time_s`` and: ``rtol``,
        ``gamma, num_states, num_actions, dataset, transitions, features, mode, seed``,
        ``support`` (bool (S, A)), ``error`` (the compared (S, A) distances, 0 off the
        support), ``gauge``, ``unsupported_pairs``, ``exact_policy_value``,
        ``learned_policy_value``, ``optimal_value``, ``uniform_value``, ``exact_policy``,
        ``learned_policy``, ``config`` (the learner's config), ``train_s``/``exact_s``, and
        ``max_abs_error_V`` for a learner with ``v_table`` (REPS); for constrained REPS
        (``epsilon``) ``eta``, ``kl`` and ``kl_error`` = :math:`|KL - \epsilon|`, which must be
        within ``rtol * epsilon`` to pass.
        Arrays stay numpy arrays (``-inf`` kept; JSON's ``null`` is the CLI's job).

    Examples
    --------
    Too few steps to reach the exact fixed point, then BC with its defaults:

    >>> crosscheck("iql", "nchain:gamma=0.9", steps=300, lr=0.1)["passed"]
    False
    >>> out = crosscheck("bc", "nchain:gamma=0.9")
    >>> out["passed"], bool(out["max_abs_error"] <= out["tolerance"])
    (True, True)
    """
    import dataclasses

    from function_approx import exact

    if not isinstance(rtol, int | float) or not rtol > 0:
        raise InvalidInputError(f"--rtol must be a positive number; got {rtol!r}")
    cls = function_approx.learner_class(algorithm)
    if cls.name not in exact.PARAMETERS:
        raise InvalidInputError(
            f"{cls.name} has no exact counterpart yet; cross-checked: {', '.join(exact.ALGORITHMS)}"
        )
    values = {**DEFAULTS.get(cls.name, {}), **config}
    cfg = function_approx.make_config(cls.name, **values)
    start = time.perf_counter()
    run = function_approx.create(cfg, env, data=data, linear_features=linear_features)
    created = time.perf_counter()
    # the exact target first: data without an exact answer fail before any training
    params = _exact_params(cls.name, cfg, run.learner.task.features)
    if cls.name != "reps" or getattr(cfg, "epsilon", None) is None:
        target = exact.exact_target(cls.name, params, run.mdp, run.data)
    exact_s = time.perf_counter() - created
    run.fit(progress=progress)
    train_s = time.perf_counter() - start - exact_s
    learned_Q, learned_policy = run.q_table(), run.policy_table()
    # A learner of state values (REPS) also has v_table: its V is compared too, and REPS's Q
    # table is the empirical backup of its V, as the exact target's (function_approx.exact).
    learned_V = run.learner.v_table(run.mdp) if hasattr(run.learner, "v_table") else None
    if cls.name == "reps" and learned_V is not None:
        learned_Q = exact.empirical_backup(learned_V, run.data, run.mdp)
    if cls.name == "reps" and getattr(cfg, "epsilon", None) is not None:
        # The constrained dual at its learned temperature is the regularized one at 1/η
        # (exactrl's convention: δ/η there, ηδ here; function_approx.learners.reps).
        start_exact = time.perf_counter()
        params["eta"] = 1.0 / run.learner.eta
        target = exact.exact_target(cls.name, params, run.mdp, run.data)
        exact_s += time.perf_counter() - start_exact
    result = target.compare(learned_Q, learned_policy, run.mdp, learned_V=learned_V)
    time_s = time.perf_counter() - start
    supported = target.support & np.isfinite(target.Q)
    scale = max(1.0, float(np.abs(target.Q[supported]).max(initial=0.0)))
    tolerance = rtol * scale
    passed = bool(result["max_abs_error"] <= tolerance)
    constrained = {}
    if cls.name == "reps" and getattr(cfg, "epsilon", None) is not None:
        # θ is checked at the learned η above; η itself by the constraint KL(p‖p_k) = ε
        kl = float(run.rows[-1]["kl"])
        constrained = {"eta": run.learner.eta, "kl": kl, "kl_error": abs(kl - cfg.epsilon)}
        passed = passed and constrained["kl_error"] <= rtol * cfg.epsilon
    return {
        "algorithm": cls.name,
        "env": run.meta["env"],
        "max_abs_error": result["max_abs_error"],
        "rel_error": result["rel_error"],
        "tolerance": tolerance,
        "passed": passed,
        "exact_Q": result["exact_Q"],
        "learned_Q": result["learned_Q"],
        "weighted_error": result["weighted_error"],
        "policy_value_gap": result["policy_value_gap"],
        "normalized_return": result["normalized_return"],
        "steps": run.step,
        "time_s": time_s,
        "rtol": rtol,
        "gamma": run.mdp.gamma,
        "num_states": run.mdp.num_states,
        "num_actions": run.mdp.num_actions,
        "dataset": str(data) if dataset is None else dataset,
        "transitions": len(run.data),
        "features": run.config.features,
        "mode": "expected loss" if cfg.batch_size is None else f"minibatch {cfg.batch_size}",
        "seed": cfg.seed,
        "support": result["support"],
        "error": target.errors(learned_Q),
        "gauge": target.gauge,
        "unsupported_pairs": result["unsupported_pairs"],
        "exact_policy_value": result["exact_policy_value"],
        "learned_policy_value": result["learned_policy_value"],
        "optimal_value": result["optimal_value"],
        "uniform_value": result["uniform_value"],
        "exact_policy": target.policy,
        "learned_policy": learned_policy,
        "config": dataclasses.asdict(cfg),
        **({"max_abs_error_V": result["max_abs_error_V"]} if learned_V is not None else {}),
        "train_s": train_s,
        "exact_s": exact_s,
        **constrained,
    }
