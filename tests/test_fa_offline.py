"""Cross-checks of the offline torch learners (IQL, EIQL, CQL(H), CQL-IM, BC) against exactrl.

Every learner trains with one-hot features (a zero-initialized table) on a fixed dataset and is
compared with the exact fixed point of the same objective on the dataset's empirical MDP
(:func:`exactrl.datasets.empirical_mdp`), computed by exactrl's own solvers:

=======  =====================================================================================
iql      ``iql(emp.mdp, emp.pi_b, tau=, beta=)``
eiql     ``eiql(emp.mdp, emp.pi_b, p=, tau=, tau_out=, form="minimizer", policy=, beta=,
         unseen="initial", q_init=0.0)``: the out-of-sample max reads table entries no loss ever
         trains, which keep their initial 0 (:mod:`exactrl.sampled_offline`)
cql      ``cql(emp.mdp, emp.pi_b, alpha=)``: -inf off the support, never compared there
cql-im   ``cql_im(emp.mdp, pi_b, alpha=, temp=)`` with ``pi_b`` = ``emp.pi_b`` made deterministic
         at the states the data never leave (:func:`_no_bonus_pi_b`, tested below)
bc       ``log emp.pi_b``, per state up to a constant
=======  =====================================================================================

The distance is the max over the supported pairs (``pi_b > 0``, states never left included,
where both sides are 0). Datasets: ``nchain:gamma=0.9`` the default ``uniform`` (100 episodes,
2000 transitions); ``lineworld`` ``epsilon:0.5`` (372 transitions: the default always-left data
would show one pair); ``gridmaze:map=umaze`` the IQL maze data ``iql`` (1 optimal + 99 uniform
episodes, 14087 transitions, two unseen pairs at a visited state).

Tolerances (issue 9): the expected-loss mode within ``1e-3 * max(1, max|Q*|)``, the minibatch mode
(batch 256, cosine-decayed step) within ``1e-2 * max(1, max|Q*|)`` over three seeds; the measured
numbers are beside each setting (ratio = error / tolerance). Steps and learning rates are those
measured to converge: Adam moves an entry by about ``lr`` per step, so ``lr * steps`` must exceed
the values' scale, and too large an ``lr`` overshoots (on the U-maze, EIQL's τ = 0.9 leaves only
the slope 1 - τ = 0.1 to bring an overshoot down: lr 0.1 for 2000 steps ends 15 away, lr 0.03 for
3000 steps within 7e-5).
"""

from __future__ import annotations

import math

import numpy as np
import pytest
import torch

import function_approx as fa
from exactrl import datasets
from exactrl.cql import cql, cql_im
from exactrl.eiql import eiql
from exactrl.iql import iql

torch.set_num_threads(1)

#: The dataset of each environment (module docstring).
DATASETS = {
    "nchain:gamma=0.9": "uniform",
    "lineworld": "epsilon:0.5",
    "gridmaze:map=umaze": "iql",
}

#: (steps, lr) of the expected-loss runs (Adam, cosine), with the measured error / tolerance.
FULL_BATCH = {
    # nchain (max|Q*| 27-35, tolerance 0.027-0.035)
    ("iql", "nchain:gamma=0.9"): (1000, 0.5),  # ratio 4.6e-4
    ("eiql", "nchain:gamma=0.9"): (1000, 0.5),  # ratio 0.019
    ("cql", "nchain:gamma=0.9"): (1000, 0.5),  # ratio 6.3e-4
    ("cql-im", "nchain:gamma=0.9"): (1000, 0.5),  # ratio 2.9e-4
    ("bc", "nchain:gamma=0.9"): (1000, 0.5),  # ratio 5.6e-5
    # lineworld (max|Q*| 4.5-7.8)
    ("iql", "lineworld"): (1000, 0.5),  # ratio 4.5e-4
    ("eiql", "lineworld"): (1000, 0.5),  # ratio 3.0e-4
    ("cql", "lineworld"): (1000, 0.5),  # ratio 4.6e-4
    ("cql-im", "lineworld"): (1000, 0.5),  # ratio 1.9e-4
    ("bc", "lineworld"): (1000, 0.5),  # ratio 3.0e-5
    # U-maze (max|Q*| 10-10.3; gamma 0.99)
    ("iql", "gridmaze:map=umaze"): (2000, 0.05),  # ratio 3.5e-3
    ("eiql", "gridmaze:map=umaze"): (3000, 0.03),  # ratio 6.7e-3
    ("cql", "gridmaze:map=umaze"): (2000, 0.1),  # ratio 1.4e-3
    ("cql-im", "gridmaze:map=umaze"): (2000, 0.1),  # ratio 8.9e-4
    ("bc", "gridmaze:map=umaze"): (2000, 0.1),  # ratio 0.044
}

#: The minibatch runs: lineworld on ``epsilon:0.2`` data (672 transitions, every state left at
#: least 41 times), SGD (Adam's per-entry normalization leaves a noise floor that falls only like
#: steps^(-1/3): 2-5 % at 1000-3000 steps here), cosine-decayed; (steps, lr) and the measured max
#: over the seeds of error / max(1, max|Q*|).
MINIBATCH_ENV, MINIBATCH_DATA, SEEDS = "lineworld", "epsilon:0.2", (0, 1, 2)
MINIBATCH = {
    "iql": (1000, 2.0, {}),  # 0.0045 (seeds 0.0045, 0.0040, 0.0018)
    "eiql": (1000, 2.0, {}),  # 0.0015 (0.0015, 0.0011, 0.0012); Bernoulli coins
    "cql": (1000, 2.0, {}),  # 0.0024 (0.0024, 0.0021, 0.0015)
    # temp 0.1: at the paper's 0.01 the bonus moves Q by less than this bar on these data (the
    # learner without it passed); at 0.1 without it: 0.037 at every seed.
    "cql-im": (1000, 2.0, {"temp": 0.1}),  # 0.0025 (0.0025, 0.0023, 0.0016)
    "bc": (4000, 0.5, {}),  # 0.0038 (0.0023, 0.0035, 0.0038); 1000 steps: 0.0078
}

FULL_BATCH_RTOL = 1e-3
MINIBATCH_RTOL = 1e-2


def _train(name: str, env: str, data: str, steps: int, lr: float, **values):
    values = {"steps": steps, "lr": lr, "log_every": steps, "eval_every": steps, **values}
    run = fa.create(fa.make_config(name, **values), env, data=data)
    run.fit()
    emp = datasets.empirical_mdp(run.data, gamma=run.mdp.gamma, nu0=run.mdp.nu0)
    return run, emp


def _no_bonus_pi_b(emp) -> np.ndarray:
    """``emp.pi_b`` with a deterministic row (action 0) at the states the data never leave: no
    BC bonus there, as the learner has none (module docstring of function_approx.learners.cql)."""
    pi_b = np.array(emp.pi_b)
    pi_b[~emp.left] = 0.0
    pi_b[~emp.left, 0] = 1.0
    return pi_b


def _exact(name: str, config, emp) -> tuple[np.ndarray, np.ndarray]:
    """(exact table, supported pairs) of the learner ``name``'s objective on ``emp``."""
    if name == "iql":
        return iql(emp.mdp, emp.pi_b, tau=config.tau, beta=config.beta).Q, emp.pi_b > 0
    if name == "eiql":
        solution = eiql(
            emp.mdp, emp.pi_b, p=config.p, tau=config.tau, tau_out=config.tau_out,
            form="minimizer", policy=config.policy, beta=config.beta, unseen="initial",
            q_init=0.0,
        )  # fmt: skip
        return solution.Q, emp.pi_b > 0
    if name == "cql":
        return cql(emp.mdp, emp.pi_b, alpha=config.alpha).Q, emp.pi_b > 0
    if name == "cql-im":
        pi_b = _no_bonus_pi_b(emp)
        return cql_im(emp.mdp, pi_b, alpha=config.alpha, temp=config.temp).Q, pi_b > 0
    assert name == "bc"
    with np.errstate(divide="ignore"):
        return np.log(emp.pi_b), emp.pi_b > 0


def _distance(name: str, learned, exact, support) -> float:
    """Max |learned - exact| over the supported pairs (BC: per state up to a constant)."""
    diff = np.where(support, learned - np.where(support, exact, 0.0), 0.0)
    if name == "bc":
        diff -= (diff.sum(axis=1) / np.maximum(support.sum(axis=1), 1))[:, None]
    return float(np.abs(diff[support]).max())


def _scale(exact, support) -> float:
    return max(1.0, float(np.abs(exact[support]).max()))


@pytest.mark.parametrize(("name", "env"), list(FULL_BATCH))
def test_expected_loss_reaches_the_exact_fixed_point(name, env):
    """The expected-loss mode ends within 1e-3 max(1, max|Q*|) of the exact answer."""
    steps, lr = FULL_BATCH[name, env]
    run, emp = _train(name, env, DATASETS[env], steps, lr)
    exact, support = _exact(name, run.config, emp)
    learned = run.q_table()
    assert np.all(np.isfinite(exact[support]))
    error = _distance(name, learned, exact, support)
    assert error <= FULL_BATCH_RTOL * _scale(exact, support), (name, env, error)
    if name in ("cql", "cql-im", "bc"):
        # Off the support the exact side is -inf (reported so), and the learner's entries fall
        # without bound: far below the supported ones, with negligible softmax mass (BC: the
        # probability). The U-maze data make this non-vacuous: two unseen pairs at state 27,
        # which the data leave 3 times; measured there: gap 12.3 below the row's supported
        # minimum and mass 1.8e-6 (CQL, CQL-IM), probability 1.0e-4 (BC, gap 8.1).
        assert np.array_equal(np.isneginf(exact), ~support)
        unsupported = ~emp.seen & emp.left[:, None]
        assert unsupported.sum() == (2 if env == "gridmaze:map=umaze" else 0)
        mass = torch.softmax(torch.as_tensor(learned), dim=-1).numpy()
        assert np.all(mass[unsupported] < 1e-3), mass[unsupported]
        for s in np.flatnonzero(unsupported.any(axis=1)):
            below = learned[s][emp.seen[s]].min() - learned[s][unsupported[s]].max()
            assert below > 5.0, (s, below)


def test_unseen_pairs_keep_their_initial_value():
    """The pair (1, right) of these Lineworld data (0 -right-> 1 -left-> end, 0 -left-> end) is
    never trained, so it keeps its initial 0. EIQL's out-of-sample max reads it: the learner is
    exactrl's ``unseen="initial"`` (measured 2.3e-8), not "support" (0.89 away) or "model"
    (0.81). CQL's entry there falls (measured -9.6) below the seen Q(1, left) = -1, so its max over
    all actions ends as the exact max over the support (measured error 1.8e-4)."""
    data = datasets.Dataset(
        s=[0, 1, 0], a=[1, 0, 0], r=[1.0, -1.0, -1.0], s_next=[1, 3, 3],
        done=[False, True, True], episode=[0, 0, 1], num_states=4, num_actions=2,
    )  # fmt: skip
    run, emp = _train("eiql", "lineworld:n=3", data, 1000, 0.5, p=0.5)
    support = emp.pi_b > 0
    assert not support[1, 1] and emp.left[1]
    c = run.config
    for unseen, near in (("initial", True), ("support", False), ("model", False)):
        extra = {"q_init": 0.0} if unseen == "initial" else {}
        exact = eiql(emp.mdp, emp.pi_b, p=c.p, tau=c.tau, unseen=unseen, **extra).Q
        error = _distance("eiql", run.q_table(), exact, support)
        assert (error <= FULL_BATCH_RTOL * _scale(exact, support)) == near, (unseen, error)
    run, emp = _train("cql", "lineworld:n=3", data, 1000, 0.5)
    exact, support = _exact("cql", run.config, emp)
    learned = run.q_table()
    assert _distance("cql", learned, exact, support) <= FULL_BATCH_RTOL * _scale(exact, support)
    assert learned[1, 1] < learned[1, 0] - 5.0


def test_eiql_softmax_policy():
    """EIQL with pi = softmax(beta Q) in the out-of-sample term (p = 0.5 so that it matters:
    the exact greedy and softmax answers differ by 0.043, 5.0x the tolerance), lineworld,
    expected loss: measured error 4.5e-6 (ratio 5.3e-4)."""
    run, emp = _train(
        "eiql", "lineworld", DATASETS["lineworld"], 1000, 0.5, p=0.5, policy="softmax"
    )
    exact, support = _exact("eiql", run.config, emp)
    tolerance = FULL_BATCH_RTOL * _scale(exact, support)
    assert _distance("eiql", run.q_table(), exact, support) <= tolerance
    greedy, _ = _exact("eiql", fa.make_config("eiql", p=0.5), emp)
    assert np.abs(greedy - exact)[support].max() > 4 * tolerance
    policy = run.policy_table()
    expected = torch.softmax(torch.as_tensor(run.config.beta * run.q_table()), dim=-1).numpy()
    assert np.allclose(policy, expected, atol=1e-6)


def test_cql_im_has_no_bonus_where_the_data_never_go():
    """Why the CQL-IM reference makes pi_b deterministic at the states never left: exactrl's
    ``cql_im`` on ``emp.pi_b`` (uniform there) adds temp log(1/A) per step at the terminal state,
    temp log(1/A) / (1 - gamma) in all, while the learner has no data there and keeps 0."""
    run, emp = _train("cql-im", "lineworld", DATASETS["lineworld"], 1000, 0.5)
    mdp, config = emp.mdp, run.config
    terminal = mdp.num_states - 1
    assert not emp.left[terminal]
    uniform = cql_im(mdp, emp.pi_b, alpha=config.alpha, temp=config.temp)
    bonus = config.temp * math.log(1.0 / mdp.num_actions) / (1.0 - mdp.gamma)
    assert uniform.V[terminal] == pytest.approx(bonus, rel=1e-9)
    assert run.q_table()[terminal].tolist() == [0.0, 0.0]
    fixed = cql_im(mdp, _no_bonus_pi_b(emp), alpha=config.alpha, temp=config.temp)
    assert fixed.V[terminal] == 0.0
    # The two references differ by more than the tolerance on the pairs that reach the goal.
    support = emp.seen
    gap = np.abs(uniform.Q[support] - fixed.Q[support]).max()
    assert gap > 10 * FULL_BATCH_RTOL * _scale(fixed.Q, support)


@pytest.mark.parametrize("name", list(MINIBATCH))
def test_minibatch_with_decayed_step_is_within_one_percent(name):
    """Minibatch 256, SGD with a cosine-decayed step: within 1e-2 max(1, max|Q*|), 3 seeds."""
    steps, lr, values = MINIBATCH[name]
    for seed in SEEDS:
        run, emp = _train(
            name, MINIBATCH_ENV, MINIBATCH_DATA, steps, lr, batch_size=256, optimizer="sgd",
            seed=seed, **values,
        )  # fmt: skip
        exact, support = _exact(name, run.config, emp)
        error = _distance(name, run.q_table(), exact, support)
        assert error <= MINIBATCH_RTOL * _scale(exact, support), (name, seed, error)


def test_constant_step_minibatch_misses_the_full_batch_bar():
    """The bar can fail: the same IQL minibatch run with a constant step stays at its noise
    floor, far outside the expected-loss tolerance (measured: error / max|Q*| = 0.018 at seed 0,
    18x the 1e-3 bar, and 0.022, 0.020 at seeds 1, 2; the decayed run above: 0.0045)."""
    steps, lr, _ = MINIBATCH["iql"]
    run, emp = _train(
        "iql", MINIBATCH_ENV, MINIBATCH_DATA, steps, lr, batch_size=256, optimizer="sgd",
        lr_schedule="constant",
    )  # fmt: skip
    exact, support = _exact("iql", run.config, emp)
    error = _distance("iql", run.q_table(), exact, support)
    assert error > 10 * FULL_BATCH_RTOL * _scale(exact, support), error


def test_eiql_coins_resume_bit_identical(tmp_path):
    """EIQL's Bernoulli coins are drawn from the learner's own generator, which the checkpoint
    keeps: 30 steps, save, 30 more equals a fresh learner loaded at 30 and run to 60; and the
    coins change the run (p = 0.5 vs the expected form)."""
    values = dict(steps=60, lr=0.1, batch_size=16, p=0.5, log_every=60, eval_every=60)

    def make(**more):
        return fa.create(fa.make_config("eiql", **{**values, **more}), "nchain:gamma=0.9")

    straight = make()
    straight.fit(30)
    straight.save(tmp_path / "half.pt")
    straight.fit()
    resumed = make()
    resumed.load(tmp_path / "half.pt")
    resumed.fit()
    assert np.array_equal(straight.q_table(), resumed.q_table())
    assert "coins" in straight.learner.training_state()
    expected_form = make(bernoulli=False)
    expected_form.fit()
    assert not np.array_equal(straight.q_table(), expected_form.q_table())


@pytest.mark.parametrize(
    ("name", "values", "match"),
    [
        ("eiql", {"p": 1.5}, r"p \(the probability of the out-of-sample term\) must be in \[0, 1"),
        ("eiql", {"tau_out": 1.0}, r"tau_out must be in \(0, 1\) or None; got 1.0"),
        ("eiql", {"policy": "max"}, "policy must be one of greedy, softmax; got 'max'"),
        ("eiql", {"bernoulli": 1}, "bernoulli must be True or False; got 1"),
        ("cql", {"alpha": -1.0}, "alpha must be a finite number >= 0; got -1.0"),
        ("cql-im", {"temp": math.nan}, "temp must be a finite number >= 0; got nan"),
        ("bc", {"alpha": 1.0}, "BCConfig has no field 'alpha'"),
    ],
)
def test_config_errors_name_the_field(name, values, match):
    from exactrl.errors import InvalidInputError

    with pytest.raises(InvalidInputError, match=match):
        fa.make_config(name, **values)
