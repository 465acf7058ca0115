"""Sampled tabular IQL, EIQL and CQL(H) (exactrl.sampled_offline) against the exact fixed points.

Oracles: :func:`exactrl.iql.iql`, :func:`exactrl.eiql.eiql` and :func:`exactrl.cql.cql` on the
dataset's empirical MDP (:func:`exactrl.datasets.empirical_mdp`), where SGD should end; the same
solvers on the *true* MDP, where it should not; hand-computed answers on Lineworld; and invariants
of the updates (convex combinations, a strictly positive lse gradient) as hypothesis properties.

The bands come from a convergence study (gamma = 0.8, batch 256, default steps, 8 seeds):
the sup distance on the seen pairs after 500 / 2000 / 8000 steps (mean over seeds; max in
brackets), and the ratio of the means per 4x steps from 2000 to 8000 (and, for 4 seeds run to
32000 steps, from 8000 to 32000):

=============  ======================  ======================  ======================  ===========
               500                     2000                    8000                    4x ratios
=============  ======================  ======================  ======================  ===========
umaze IQL      0.404 (0.608)           0.138 (0.179)           0.069 (0.112)           0.50, 0.36
umaze EIQL     0.886 (1.431)           0.190 (0.264)           0.071 (0.116)           0.37, 0.30
umaze CQL      0.895 (1.162)           0.494 (0.631)           0.287 (0.398)           0.58, 0.47
nchain IQL     0.672 (1.159)           0.396 (0.665)           0.175 (0.275)           0.44, 0.44
nchain EIQL    0.800 (1.191)           0.432 (0.754)           0.176 (0.320)           0.41, 0.51
nchain CQL     0.616 (0.959)           0.330 (0.542)           0.149 (0.236)           0.45, 0.47
=============  ======================  ======================  ======================  ===========

After 32000 steps (4 seeds) the means are 0.029, 0.023, 0.155, 0.074, 0.085 and 0.069. The values
reach about 9.5 (U-maze) and 29-40 (NChain). The error falls about as T^{-1/2} (ratio 0.5 per 4x
steps) once the transient is over, the central-limit rate; single seeds scatter (per-seed ratios
up to 1.2), so the tests check that the mean over three seeds (the study's seeds 0-2) shrinks in
each case, and a rate of at least T^{-0.37} (0.6 per 4x steps) on the geometric mean of the six
cases' ratios.
"""

from __future__ import annotations

import dataclasses
import functools
import math

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from exactrl import envs
from exactrl.cql import cql
from exactrl.datasets import (
    Dataset,
    EmpiricalMDP,
    behavior_policy,
    empirical_mdp,
    generate_dataset,
    iql_maze_dataset,
)
from exactrl.eiql import eiql
from exactrl.errors import InvalidInputError, UnsupportedDiscountError
from exactrl.iql import awr_policy, iql
from exactrl.mdp import TabularMDP
from exactrl.sampled_offline import (
    SampledOfflineResult,
    default_lr_decay,
    fixed_point_distance,
    sampled_cql,
    sampled_eiql,
    sampled_iql,
)
from tests.strategies import mdps

GAMMA = 0.8
#: The run length and the earlier checkpoint, 4x fewer steps.
STEPS, EARLY = 8000, 2000
SEEDS = (0, 1, 2)
#: Per case: the mean error over SEEDS must shrink at least to this fraction per 4x steps (the
#: study's 8-seed ratios are 0.37-0.58; three seeds scatter more).
SHRINK = 0.75
#: Over all six cases: the geometric mean of those ratios, a T^{-0.37} rate at least (T^{-1/2}
#: gives 0.5; the study's six ratios have geometric mean 0.45).
RATE = 0.6
#: 1.5 x the study's largest error over 8 seeds after STEPS steps (table above).
BAND = {
    ("umaze", "iql"): 0.17,
    ("umaze", "eiql"): 0.18,
    ("umaze", "cql"): 0.6,
    ("nchain", "iql"): 0.42,
    ("nchain", "eiql"): 0.48,
    ("nchain", "cql"): 0.36,
}
TAU = 0.9
ALPHA = 1.0
#: EIQL with a strongly mixed loss, where the minimizer and the paper's form differ by 0.39
#: (U-maze) and 5.3 (NChain), over twice the bands.
EIQL = {"p": 0.5, "tau": 0.9, "tau_out": 0.1}


@dataclasses.dataclass(frozen=True)
class Case:
    mdp: TabularMDP
    data: Dataset
    emp: EmpiricalMDP


@functools.cache
def case(name: str) -> Case:
    if name == "umaze":
        mdp = envs.make("gridmaze:map=umaze")
        data = iql_maze_dataset(mdp)
    else:  # a small stochastic chain with uniform behaviour: 20 episodes of 20 steps
        mdp = envs.make("nchain:slip=0.2")
        data = generate_dataset(
            mdp, behavior_policy(mdp, "uniform"), episodes=20, horizon=20, seed=0
        )
    return Case(mdp, data, empirical_mdp(data, gamma=GAMMA, nu0=mdp.nu0))


def exact_of(method: str, mdp: TabularMDP, pi_b: np.ndarray, **options):
    if method == "iql":
        return iql(mdp, pi_b, tau=TAU)
    if method == "eiql":
        return eiql(mdp, pi_b, unseen="initial", **EIQL, **options)
    return cql(mdp, pi_b, alpha=ALPHA)


def sampled(method: str, data: Dataset, **options) -> SampledOfflineResult:
    if method == "iql":
        return sampled_iql(data, gamma=GAMMA, tau=TAU, **options)
    if method == "eiql":
        return sampled_eiql(data, gamma=GAMMA, unseen="initial", **EIQL, **options)
    return sampled_cql(data, gamma=GAMMA, alpha=ALPHA, **options)


@functools.cache
def exact(name: str, method: str):
    c = case(name)
    return exact_of(method, c.emp.mdp, c.emp.pi_b)


#: A U-maze state with two actions the data never show (CQL's off-support entries).
OFF_SUPPORT_STATE = 27


@functools.cache
def runs(name: str, method: str) -> tuple[tuple[SampledOfflineResult, np.ndarray], ...]:
    """The runs of SEEDS, each with its Q tables (k, S, A) at the record steps."""
    out = []
    for seed in SEEDS:
        tables: list[np.ndarray] = []
        result = sampled(
            method,
            case(name).data,
            steps=STEPS,
            seed=seed,
            exact=exact(name, method),
            record_every=500,
            callback=lambda t, Q, V, tables=tables: tables.append(Q),
        )
        out.append((result, np.array(tables)))
    return tuple(out)


def at(result: SampledOfflineResult, step: int) -> float:
    return float(result.history[list(result.history_steps).index(step)])


CASES = [(name, method) for name in ("umaze", "nchain") for method in ("iql", "eiql", "cql")]


# --------------------------------------------------------------------------------------------
# convergence to the empirical MDP's fixed point
# --------------------------------------------------------------------------------------------


@pytest.mark.parametrize(("name", "method"), CASES)
def test_sgd_ends_in_the_band_of_the_empirical_fixed_point(name, method):
    """Property: after STEPS steps every seed is within the measured band of the exact fixed
    point of the empirical MDP, and the mean error shrank from EARLY to STEPS steps."""
    results = [result for result, _ in runs(name, method)]
    final = [result.history[-1] for result in results]
    assert max(final) <= BAND[name, method]
    early = np.mean([at(result, EARLY) for result in results])
    assert np.mean(final) <= SHRINK * early
    for result in results:
        assert result.steps == STEPS and result.history_steps[-1] == STEPS
        assert result.history[-1] == fixed_point_distance(result, exact(name, method))


def test_error_falls_at_the_central_limit_rate():
    """Property: pooled over the six cases, 4x more steps cut the mean error to at most RATE."""
    ratios = []
    for name, method in CASES:
        results = [result for result, _ in runs(name, method)]
        early = np.mean([at(result, EARLY) for result in results])
        ratios.append(np.mean([result.history[-1] for result in results]) / early)
    assert math.exp(np.mean(np.log(ratios))) <= RATE


@pytest.mark.parametrize("method", ["iql", "eiql", "cql"])
def test_sgd_is_not_the_true_mdp_fixed_point_on_a_small_dataset(method):
    """Property: with 400 transitions of NChain the empirical MDP's fixed point is far (8 to 16)
    from the true MDP's, and SGD ends at the first, not the second."""
    c = case("nchain")
    true = c.mdp.replace(gamma=GAMMA)
    truth = exact_of(method, true, behavior_policy(true, "uniform"))
    gap = fixed_point_distance(exact("nchain", method), truth, c.emp.seen)
    band = BAND["nchain", method]
    assert gap > 10 * band
    for result, _ in runs("nchain", method):
        assert fixed_point_distance(result, truth) >= gap - band


@pytest.mark.parametrize("name", ["umaze", "nchain"])
def test_eiql_sgd_converges_to_the_minimizer_not_the_paper_form(name):
    """Property: the Bernoulli-mixed value step minimizes the expected mixed loss, so SGD ends
    at form="minimizer" and away from the paper's linear mix, which is over two bands off."""
    c = case(name)
    paper = exact_of("eiql", c.emp.mdp, c.emp.pi_b, form="paper")
    band = BAND[name, "eiql"]
    gap = fixed_point_distance(exact(name, "eiql"), paper, c.emp.seen)
    assert gap > 2 * band
    for result, _ in runs(name, "eiql"):
        assert result.history[-1] <= band < fixed_point_distance(result, paper)


def test_eiql_unseen_model_rule_follows_the_given_model():
    """Property: with unseen="model" and the true U-maze as the model, the unseen pairs of state
    27 enter the greedy target through the true kernel; SGD ends at that exact answer, which is
    2.3 away from the answer with untrained unseen entries (unseen="initial")."""
    c = case("umaze")
    with_model = eiql(
        c.emp.mdp, c.emp.pi_b, unseen="model", model=c.mdp.replace(gamma=GAMMA), **EIQL
    )
    gap = fixed_point_distance(with_model, exact("umaze", "eiql"), c.emp.seen)
    assert gap > 2.0
    result = sampled_eiql(
        c.data, gamma=GAMMA, unseen="model", model=c.mdp, steps=STEPS, seed=1, **EIQL
    )
    assert fixed_point_distance(result, with_model) < gap / 5
    assert fixed_point_distance(result, exact("umaze", "eiql")) > gap / 2


def test_cql_off_support_entries_fall_monotonically_far_below_the_support():
    """Property: an action the data never show at a visited state only feels alpha softmax > 0,
    so its entry decreases at every record and ends far (> 4) below the seen ones; the exact
    answer there is -inf."""
    seen = case("umaze").emp.seen[OFF_SUPPORT_STATE]
    assert not seen.all() and seen.any()
    assert np.all(np.isneginf(exact("umaze", "cql").Q[OFF_SUPPORT_STATE, ~seen]))
    for result, tables in runs("umaze", "cql"):
        rows = tables[:, OFF_SUPPORT_STATE]
        off = rows[:, ~seen]
        assert np.all(np.diff(off, axis=0) < 0.0)
        assert off[-1].max() < rows[-1, seen].min() - 4.0
        assert np.array_equal(rows[-1], result.Q[OFF_SUPPORT_STATE])


def test_cql_with_a_polyak_target_has_the_same_fixed_point():
    """Property: a Polyak target table (polyak = 0.5) lags Q but shares its fixed point: the run
    ends in the band of the same exact answer."""
    result = sampled(
        "cql", case("nchain").data, steps=STEPS, polyak=0.5, exact=exact("nchain", "cql")
    )
    assert result.history[-1] <= BAND["nchain", "cql"]


def test_policies_are_awr_of_the_count_based_behaviour_and_greedy_for_cql():
    """Property: the IQL/EIQL policy is awr_policy with the empirical MDP's pi_b; CQL's is greedy
    over the seen actions."""
    c = case("umaze")
    for method in ("iql", "eiql"):
        result = runs("umaze", method)[0][0]
        expected = awr_policy(c.emp.pi_b, result.Q, result.V, beta=3.0)
        np.testing.assert_allclose(result.policy, expected, rtol=0, atol=1e-15)
    result = runs("umaze", "cql")[0][0]
    masked = np.where(c.emp.seen | ~c.emp.left[:, None], result.Q, -np.inf)
    np.testing.assert_array_equal(result.policy.argmax(axis=1), masked.argmax(axis=1))
    np.testing.assert_array_equal(result.V, masked.max(axis=1))


# --------------------------------------------------------------------------------------------
# known answers, determinism
# --------------------------------------------------------------------------------------------


@pytest.fixture(scope="module")
def always_left():
    """Lineworld (n = 3) with always-left data: only (0, left) is seen, reward -1 into the end."""
    mdp = envs.make("lineworld:n=3")
    return generate_dataset(mdp, behavior_policy(mdp, "always:0"), episodes=5, horizon=10, seed=0)


def test_one_seen_pair_known_answers(always_left):
    """Known answer: the only target is -1 (done). IQL (tau = 1/2): Q(0, left) = V(0) = -1, the
    states never left stay at 0, the unseen (0, right) at its initial 0. CQL: the row of state 0
    has one seen action, so its stationary point is q = y + alpha softmax_right(q) -> -1 as the
    unseen entry falls; the exact solvers agree on the limit."""
    emp = empirical_mdp(always_left, gamma=GAMMA)
    exact_iql = iql(emp.mdp, emp.pi_b, tau=0.5)
    result = sampled_iql(always_left, gamma=GAMMA, tau=0.5, steps=300, exact=exact_iql)
    np.testing.assert_allclose(result.V, [-1.0, 0.0, 0.0, 0.0], atol=1e-10)
    np.testing.assert_allclose(result.Q[0], [-1.0, 0.0], atol=1e-10)
    assert result.history[-1] < 1e-10
    np.testing.assert_allclose(exact_iql.V, [-1.0, 0.0, 0.0, 0.0], atol=1e-12)
    exact_cql = cql(emp.mdp, emp.pi_b, alpha=ALPHA)
    assert exact_cql.Q[0, 0] == -1.0 and exact_cql.Q[0, 1] == -np.inf
    result = sampled_cql(always_left, gamma=GAMMA, alpha=ALPHA, steps=300)
    q = result.Q[0]
    softmax_right = 1.0 / (1.0 + np.exp(q[0] - q[1]))
    assert q[1] < -4.0 and -1.0 < q[0] < -1.0 + 2.0 * ALPHA * softmax_right
    np.testing.assert_array_equal(result.Q[1:], 0.0)


def test_same_seed_same_tables_and_shorter_runs_are_prefixes():
    """Property: a seed fixes the run; the first T steps of a longer run are the T-step run (here
    across the boundary of the 1024-step chunks in which batches are drawn); another seed gives
    other tables."""
    data = case("nchain").data
    for method in ("iql", "eiql", "cql"):
        snapshots: dict[int, np.ndarray] = {}

        def keep(t, Q, V, snapshots=snapshots):
            snapshots[t] = Q

        long = sampled(method, data, steps=2600, seed=3, record_every=1300, callback=keep)
        short = sampled(method, data, steps=1300, seed=3)
        again = sampled(method, data, steps=1300, seed=3)
        other = sampled(method, data, steps=300, seed=4)
        np.testing.assert_array_equal(short.Q, again.Q)
        np.testing.assert_array_equal(short.V, again.V)
        np.testing.assert_array_equal(short.Q, snapshots[1300])
        np.testing.assert_array_equal(long.Q, snapshots[2600])
        assert not np.array_equal(sampled(method, data, steps=300, seed=3).Q, other.Q)


def test_eiql_with_p_zero_is_iql_step_for_step():
    """Property: p = 0 never draws the out-of-sample term, so EIQL is IQL bit for bit."""
    data = case("umaze").data
    a = sampled_iql(data, gamma=GAMMA, tau=0.8, steps=400, seed=5)
    b = sampled_eiql(data, gamma=GAMMA, p=0.0, tau=0.8, tau_out=0.3, steps=400, seed=5)
    np.testing.assert_array_equal(a.Q, b.Q)
    np.testing.assert_array_equal(a.V, b.V)


@settings(max_examples=20, deadline=None)
@given(mdp=mdps(max_states=6, max_actions=3, max_gamma=0.95), seed=st.integers(0, 2**16))
def test_iql_and_eiql_iterates_stay_in_the_reward_hull(mdp, seed):
    """Property: with lr <= 1 every Q step is a convex combination of Q and the targets and every
    V step moves V at most part-way to its atoms, so from 0 all values stay in [min(0,
    r_min/(1-γ)), max(0, r_max/(1-γ))]."""
    data = generate_dataset(mdp, behavior_policy(mdp, "uniform"), episodes=3, horizon=8, seed=seed)
    low = min(0.0, data.r.min() / (1.0 - mdp.gamma))
    high = max(0.0, data.r.max() / (1.0 - mdp.gamma))
    slack = 1e-9 * (1.0 + abs(low) + abs(high))
    tables: list[np.ndarray] = []

    def keep(t, Q, V):
        tables.extend([Q, V])

    sampled_iql(data, gamma=mdp.gamma, tau=0.9, steps=60, batch_size=8, seed=seed,
                record_every=1, callback=keep)  # fmt: skip
    sampled_eiql(data, gamma=mdp.gamma, p=0.5, tau=0.9, tau_out=0.2, unseen="support", steps=60,
                 batch_size=8, seed=seed, record_every=1, callback=keep)  # fmt: skip
    values = np.concatenate([table.ravel() for table in tables])
    assert np.all(values >= low - slack) and np.all(values <= high + slack)


@settings(max_examples=20, deadline=None)
@given(mdp=mdps(max_states=6, max_actions=3, max_gamma=0.95), seed=st.integers(0, 2**16))
def test_cql_unseen_entries_only_fall(mdp, seed):
    """Property: at pairs the data never show, CQL's gradient is alpha softmax > 0: those entries
    never rise, and fall at every state the batches visit; seen entries stay finite."""
    data = generate_dataset(mdp, behavior_policy(mdp, "uniform"), episodes=2, horizon=3, seed=seed)
    seen = np.bincount(data.s * mdp.num_actions + data.a, minlength=mdp.num_states
                       * mdp.num_actions).reshape(mdp.num_states, mdp.num_actions) > 0  # fmt: skip
    tables: list[np.ndarray] = []
    sampled_cql(data, gamma=mdp.gamma, alpha=2.0, steps=40, batch_size=4, seed=seed,
                record_every=1, callback=lambda t, Q, V: tables.append(Q))  # fmt: skip
    Q = np.array(tables)
    assert np.all(np.isfinite(Q))
    unseen = ~seen
    assert np.all(np.diff(np.concatenate([np.zeros((1, *seen.shape)), Q]), axis=0)[:, unseen] <= 0)
    visited_rows = seen.any(axis=1)
    assert np.all(Q[-1][unseen & visited_rows[:, None]] < 0.0)


# --------------------------------------------------------------------------------------------
# the distance, defaults and errors
# --------------------------------------------------------------------------------------------


def test_distance_to_exact_known_answers():
    """Known answers: the sup over supported Q entries and the V of their states; inf where a
    compared entry is not finite; no gauge shift."""

    @dataclasses.dataclass
    class Tables:
        Q: np.ndarray
        V: np.ndarray

    a = Tables(np.array([[1.0, 9.0], [2.0, 2.0]]), np.array([1.0, 5.0]))
    b = Tables(np.array([[1.5, -np.inf], [2.0, 2.0]]), np.array([1.25, -3.0]))
    assert fixed_point_distance(a, b, np.array([[True, False], [False, False]])) == 0.5
    assert fixed_point_distance(a, b, np.array([[True, False], [True, False]])) == 8.0
    assert fixed_point_distance(a, b, np.array([[False, True], [False, False]])) == math.inf
    assert fixed_point_distance(a, b, np.zeros((2, 2), dtype=bool)) == 0.0
    shifted = Tables(a.Q + 1.0, a.V + 1.0)
    assert fixed_point_distance(shifted, a, np.ones((2, 2), dtype=bool)) == 1.0
    with pytest.raises(InvalidInputError, match="needs support="):
        fixed_point_distance(a, b)
    with pytest.raises(InvalidInputError, match="one shape"):
        fixed_point_distance(a, b, np.ones((2, 3), dtype=bool))
    with pytest.raises(InvalidInputError, match="must have Q"):
        fixed_point_distance(a, object(), np.ones((2, 2), dtype=bool))


def test_default_step_sizes():
    """Known answer: t0 = 5 / ((1 - gamma) lr), so lr t0 = 5 / (1 - gamma)."""
    assert default_lr_decay(0.8) == pytest.approx(25.0)
    assert default_lr_decay(0.9, lr=0.5) == pytest.approx(100.0)


def test_result_is_frozen_and_read_only(always_left):
    result = sampled_iql(always_left, gamma=GAMMA, steps=5)
    with pytest.raises(dataclasses.FrozenInstanceError):
        result.steps = 3
    with pytest.raises(ValueError, match="read-only"):
        result.Q[0, 0] = 1.0
    assert result.history.size == 0 and result.history_steps.size == 0


@pytest.mark.parametrize(
    ("call", "error", "match"),
    [
        (lambda d: sampled_iql("data", gamma=0.9, steps=1), InvalidInputError, "needs a Dataset"),
        (lambda d: sampled_iql(d, gamma=1.0, steps=1), UnsupportedDiscountError, "gamma < 1"),
        (lambda d: sampled_iql(d, gamma=0.9, steps=0), InvalidInputError, "steps must be"),
        (lambda d: sampled_iql(d, gamma=0.9, steps=1, lr=1.5), InvalidInputError, r"lr must be"),
        (lambda d: sampled_iql(d, gamma=0.9, steps=1, tau=1.0), InvalidInputError, "tau must"),
        (
            lambda d: sampled_iql(d, gamma=0.9, steps=1, lr_power=0.5),
            InvalidInputError,
            "lr_power must be in",
        ),
        (lambda d: sampled_iql(d, gamma=0.9, steps=1, polyak=0), InvalidInputError, "polyak"),
        (lambda d: sampled_iql(d, gamma=0.9, steps=1, seed=-1), InvalidInputError, "seed must"),
        (
            lambda d: sampled_iql(d, gamma=0.9, steps=1, exact=np.zeros((2, 2))),
            InvalidInputError,
            "exact must be a Solution",
        ),
        (
            lambda d: sampled_iql(d, gamma=0.9, steps=1, callback=3),
            InvalidInputError,
            "callback must be",
        ),
        (lambda d: sampled_eiql(d, gamma=0.9, steps=1, p=2.0), InvalidInputError, "p .the prob"),
        (
            lambda d: sampled_eiql(d, gamma=0.9, steps=1, unseen="zero"),
            InvalidInputError,
            "unseen must be one of",
        ),
        (
            lambda d: sampled_eiql(d, gamma=0.9, steps=1, model=envs.make("lineworld:n=3")),
            InvalidInputError,
            "only with unseen='model'",
        ),
        (
            lambda d: sampled_eiql(
                d, gamma=0.9, steps=1, unseen="model", model=envs.make("nchain")
            ),
            InvalidInputError,
            "sizes of the dataset",
        ),
        (lambda d: sampled_cql(d, gamma=0.9, steps=1, alpha=-1), InvalidInputError, "alpha"),
        (
            lambda d: sampled_cql(d, gamma=0.9, steps=1, alpha=2.0, lr=1.0),
            InvalidInputError,
            r"lr must be in \(0, 1\)",
        ),
    ],
)
def test_bad_input_raises_one_clear_error(always_left, call, error, match):
    with pytest.raises(error, match=match):
        call(always_left)
