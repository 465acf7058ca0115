"""Offline datasets and the empirical MDP (exactrl.datasets).

Oracles: the true model (which transitions are possible, the closed-form optimal policies of NChain
and the maze's shortest path), the central limit theorem for the count estimates (bands of 5
standard errors), and a plain Python loop over the transitions as a second route to the counts.
Every test is seeded.
"""

from __future__ import annotations

import itertools
import os
from collections import Counter, defaultdict

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from exactrl import TabularMDP, dp, envs
from exactrl.datasets import (
    DEFAULT_EPISODES,
    Dataset,
    behavior_policy,
    dataset_from_spec,
    default_horizon,
    empirical_mdp,
    generate_dataset,
    iql_maze_dataset,
)
from exactrl.errors import InvalidInputError, UnsupportedDiscountError
from tests.strategies import mdps, policies

#: Bands of count estimates: 5 standard errors (a two-sided miss has probability < 1e-6 each).
Z = 5.0
UMAZE = "gridmaze:map=umaze"


def small_dataset(**changes) -> dict:
    fields = {
        "s": [0, 1, 0],
        "a": [1, 1, 0],
        "r": [0.0, 1.0, 0.5],
        "s_next": [1, 2, 0],
        "done": [False, True, False],
        "episode": [0, 0, 1],
        "num_states": 3,
        "num_actions": 2,
    }
    fields.update(changes)
    return fields


def episode_slices(data: Dataset) -> list[slice]:
    cuts = np.r_[0, np.flatnonzero(np.diff(data.episode)) + 1, len(data)]
    return [slice(int(a), int(b)) for a, b in itertools.pairwise(cuts)]


# --------------------------------------------------------------------------------------------
# behaviour policies
# --------------------------------------------------------------------------------------------


def test_behavior_policies_on_nchain():
    """Known answers: NChain's optimal policy is always-forward (action 0), and the mixtures."""
    mdp = envs.make("nchain")
    S, A = mdp.num_states, mdp.num_actions
    forward = np.zeros((S, A))
    forward[:, 0] = 1.0
    # Second route: greedy for the closed-form V* of NChain.
    Q_star = mdp.backup(envs.nchain_optimal_values())
    np.testing.assert_array_equal(np.argmax(Q_star, axis=1), 0)
    np.testing.assert_array_equal(behavior_policy(mdp, "optimal"), forward)
    np.testing.assert_array_equal(behavior_policy(mdp, "uniform"), np.full((S, A), 0.5))
    np.testing.assert_allclose(
        behavior_policy(mdp, "epsilon:0.3"), np.tile([0.85, 0.15], (S, 1)), rtol=0, atol=1e-15
    )
    np.testing.assert_allclose(behavior_policy(mdp, "epsilon:0"), forward, atol=0)
    np.testing.assert_allclose(behavior_policy(mdp, "epsilon:1"), np.full((S, A), 0.5), atol=0)
    np.testing.assert_array_equal(behavior_policy(mdp, "always:1"), 1.0 - forward)
    np.testing.assert_allclose(behavior_policy(mdp, "epsilon:0.3").sum(axis=1), 1.0, atol=1e-15)


def test_optimal_ties_go_to_the_lowest_action():
    """Known answers: identical actions pick action 0; at the U-maze start, right (1) and down (2)
    both begin a 16-move shortest path, so the tie goes to right; ties within roundoff are ties;
    a real gap of 1e-6 is no tie."""
    P = np.ones((1, 3, 1))
    tied = TabularMDP(P=P, r=[[1.0, 1.0, 1.0]], gamma=0.9)
    np.testing.assert_array_equal(behavior_policy(tied, "optimal"), [[1.0, 0.0, 0.0]])
    gap = TabularMDP(P=P, r=[[1.0, 1.0, 1.0 + 1e-6]], gamma=0.9)
    np.testing.assert_array_equal(behavior_policy(gap, "optimal"), [[0.0, 0.0, 1.0]])
    # Equal in exact arithmetic, not in float64: 0.3 vs 0.1 + 0.5 * 0.4 = 0.30000000000000004.
    P = np.zeros((3, 2, 3))
    P[0, 0, 2] = P[0, 1, 1] = 1.0
    P[1:, :, 2] = 1.0
    roundoff = TabularMDP(P=P, r=[[0.3, 0.1], [0.4, 0.4], [0.0, 0.0]], gamma=0.5)
    Q = dp.policy_iteration(roundoff).Q
    assert 0 < Q[0, 1] - Q[0, 0] < 1e-15
    np.testing.assert_array_equal(behavior_policy(roundoff, "optimal")[0], [1.0, 0.0])
    maze = envs.make(UMAZE)
    Q = dp.policy_iteration(maze).Q
    start = int(np.argmax(maze.nu0))
    assert abs(Q[start, 1] - Q[start, 2]) < 1e-10 < Q[start, 1] - Q[start, 0]
    assert int(np.argmax(behavior_policy(maze, "optimal")[start])) == 1


@pytest.mark.parametrize(
    ("spec", "match"),
    [
        ("greedy", r"unknown behaviour policy 'greedy'; valid: uniform, optimal, epsilon:E"),
        ("unifrm", r"did you mean 'uniform'\?"),
        ("uniform:2", r"takes no argument"),
        ("epsilon", r"epsilon:E needs a number E in \[0, 1\]"),
        ("epsilon:1.5", r"epsilon:E needs a number E in \[0, 1\].*'epsilon:1.5'"),
        ("epsilon:x", r"epsilon:E needs a number"),
        ("always:2", r"always:A needs an action index A in \[0, 2\)"),
        ("always:-1", r"always:A needs an action index"),
        ("always:left", r"always:A needs an action index"),
    ],
)
def test_behavior_policy_errors(spec, match):
    with pytest.raises(InvalidInputError, match=match):
        behavior_policy(envs.make("nchain"), spec)


def test_behavior_policy_needs_a_discount_for_optimal():
    mdp = envs.make("nchain:gamma=1")
    with pytest.raises(UnsupportedDiscountError, match="'optimal' needs gamma < 1"):
        behavior_policy(mdp, "epsilon:0.5")
    with pytest.raises(InvalidInputError, match="must be a string"):
        behavior_policy(mdp, 3)
    np.testing.assert_array_equal(behavior_policy(mdp, "uniform"), np.full((5, 2), 0.5))


# --------------------------------------------------------------------------------------------
# generation
# --------------------------------------------------------------------------------------------


def test_generation_is_reproducible():
    mdp = envs.make("nchain")
    pi_b = behavior_policy(mdp, "uniform")
    one, two, other = (
        generate_dataset(mdp, pi_b, episodes=20, horizon=30, seed=seed) for seed in (7, 7, 8)
    )
    for name in ("s", "a", "r", "s_next", "done", "episode"):
        np.testing.assert_array_equal(getattr(one, name), getattr(two, name))
    assert not np.array_equal(one.a, other.a)


def test_episodes_end_at_the_terminal_with_done_or_at_the_horizon():
    """Property (Lineworld, uniform): an episode is a chain from s0 = 0; it ends with done on its
    last step, into the terminal, or has exactly `horizon` steps; done appears nowhere else."""
    mdp = envs.make("lineworld:n=6")
    horizon = 4
    data = generate_dataset(
        mdp, behavior_policy(mdp, "uniform"), episodes=400, horizon=horizon, seed=1
    )
    np.testing.assert_array_equal(np.unique(data.episode), np.arange(400))
    np.testing.assert_array_equal(data.done, data.s_next == 6)
    ended = truncated = 0
    for part in episode_slices(data):
        s, s_next, done = data.s[part], data.s_next[part], data.done[part]
        assert s[0] == 0
        np.testing.assert_array_equal(s[1:], s_next[:-1])
        assert not done[:-1].any()
        if done[-1]:
            ended += 1
        else:
            assert s.size == horizon
            truncated += 1
    assert ended and truncated  # both kinds occur (right 4 times in a row: p = 1/16)
    R = mdp.R.toarray().reshape(7, 2, 7)
    np.testing.assert_array_equal(data.r, R[data.s, data.a, data.s_next])


def test_an_episode_that_starts_in_the_terminal_records_its_self_loop():
    mdp = envs.make("lineworld:n=3").replace(nu0=np.full(4, 0.25))
    data = generate_dataset(mdp, behavior_policy(mdp, "uniform"), episodes=200, horizon=5, seed=2)
    assert data.num_episodes == 200
    starts = np.r_[0, np.flatnonzero(np.diff(data.episode)) + 1]
    in_terminal = starts[data.s[starts] == 3]
    assert in_terminal.size > 0
    np.testing.assert_array_equal(data.s_next[in_terminal], 3)
    np.testing.assert_array_equal(data.r[in_terminal], 0.0)
    assert data.done[in_terminal].all()
    model = empirical_mdp(data, gamma=0.9, nu0=mdp.nu0)
    assert model.left[3] and envs.terminal_state(model.mdp) == 3


@settings(max_examples=25, deadline=None)
@given(data=st.data())
def test_generated_transitions_are_possible_under_the_model(data):
    """Property (random MDPs): every step has pi_b(a|s) > 0 and P(s'|s, a) > 0, pays r(s, a),
    continues from the previous s'; each episode has 1..horizon steps; ids are 0..E-1."""
    mdp = data.draw(mdps(max_states=8, max_actions=4, sparse=True))
    S, A = mdp.num_states, mdp.num_actions
    pi_b = data.draw(policies(S, A))
    pi_b[pi_b < 0.2] = 0.0  # some actions never taken
    pi_b[np.arange(S), np.argmax(pi_b, axis=1)] += 1e-3
    pi_b /= pi_b.sum(axis=1, keepdims=True)
    episodes, horizon = data.draw(st.integers(1, 20)), data.draw(st.integers(1, 15))
    seed = data.draw(st.integers(0, 2**32 - 1))
    batch = generate_dataset(mdp, pi_b, episodes=episodes, horizon=horizon, seed=seed)
    P = mdp.dense_P()
    assert np.all(pi_b[batch.s, batch.a] > 0)
    assert np.all(P[batch.s, batch.a, batch.s_next] > 0)
    assert np.all(mdp.nu0[batch.s[[part.start for part in episode_slices(batch)]]] > 0)
    np.testing.assert_array_equal(batch.r, mdp.r[batch.s, batch.a])
    np.testing.assert_array_equal(np.unique(batch.episode), np.arange(episodes))
    lengths = np.bincount(batch.episode)
    assert lengths.min() >= 1 and lengths.max() <= horizon
    same = batch.episode[1:] == batch.episode[:-1]
    np.testing.assert_array_equal(batch.s[1:][same], batch.s_next[:-1][same])
    terminal = envs.terminal_state(mdp)
    expected_done = np.zeros(len(batch), bool) if terminal is None else batch.s_next == terminal
    np.testing.assert_array_equal(batch.done, expected_done)


def test_generation_errors():
    mdp = envs.make("nchain")
    pi_b = behavior_policy(mdp, "uniform")
    with pytest.raises(InvalidInputError, match="episodes must be an integer >= 1"):
        generate_dataset(mdp, pi_b, episodes=0, horizon=5, seed=0)
    with pytest.raises(InvalidInputError, match="horizon must be an integer >= 1"):
        generate_dataset(mdp, pi_b, episodes=1, horizon=2.5, seed=0)
    with pytest.raises(InvalidInputError, match="seed must be an integer >= 0"):
        generate_dataset(mdp, pi_b, episodes=1, horizon=5, seed=-1)
    with pytest.raises(InvalidInputError, match=r"pi_b must have shape \(S, A\) = \(5, 2\)"):
        generate_dataset(mdp, np.ones((2, 5)), episodes=1, horizon=5, seed=0)
    with pytest.raises(InvalidInputError, match="pi_b rows must sum to 1"):
        generate_dataset(mdp, np.ones((5, 2)), episodes=1, horizon=5, seed=0)
    with pytest.raises(InvalidInputError, match="needs a TabularMDP"):
        generate_dataset("nchain", pi_b, episodes=1, horizon=5, seed=0)


# --------------------------------------------------------------------------------------------
# the empirical MDP
# --------------------------------------------------------------------------------------------


def test_empirical_model_converges_within_five_standard_errors():
    """Property (NChain, slip 0.2, uniform data): |P̂ - P| <= 5 sqrt(P(1-P)/n(s,a)),
    |r̂ - r| <= 5 sd(R)/sqrt(n(s,a)), |π̂_b - 1/2| <= 5 sqrt(1/4 / n(s))."""
    mdp = envs.make("nchain:slip=0.2")
    S, A = mdp.num_states, mdp.num_actions
    data = generate_dataset(mdp, behavior_policy(mdp, "uniform"), episodes=200, horizon=250, seed=3)
    model = empirical_mdp(data, gamma=mdp.gamma, nu0=mdp.nu0)
    n = model.counts.astype(float)
    assert model.seen.all() and n.min() > 1000
    P, P_hat = mdp.dense_P(), model.mdp.dense_P()
    band = Z * np.sqrt(P * (1 - P) / n[:, :, None])
    assert np.all(np.abs(P_hat - P) <= band + 1e-12)
    assert np.any(np.abs(P_hat - P) > 0)  # the data are noisy: not a copy of the model
    R = mdp.R.toarray().reshape(S, A, S)
    sd = np.sqrt(np.maximum(np.einsum("sat,sat->sa", P, R**2) - mdp.r**2, 0.0))
    assert np.all(np.abs(model.mdp.r - mdp.r) <= Z * sd / np.sqrt(n) + 1e-12)
    visits = n.sum(axis=1, keepdims=True)
    assert np.all(np.abs(model.pi_b - 0.5) <= Z * np.sqrt(0.25 / visits))


@pytest.mark.parametrize("spec", [UMAZE, "nchain:slip=0", "lineworld:n=5"])
def test_deterministic_env_gives_the_true_model_on_seen_pairs(spec):
    """Known answer: with deterministic transitions P̂ = P and r̂ = r exactly on every seen pair
    (nchain:slip=0 stores zeros in P; they are never drawn, and P̂ matches the dense P)."""
    mdp = envs.make(spec)
    data = generate_dataset(
        mdp, behavior_policy(mdp, "uniform"), episodes=100, horizon=default_horizon(mdp), seed=4
    )
    model = empirical_mdp(data, gamma=mdp.gamma, nu0=mdp.nu0)
    seen = model.seen
    assert seen[model.left].mean() > 0.9
    np.testing.assert_array_equal(model.mdp.dense_P()[seen], mdp.dense_P()[seen])
    np.testing.assert_array_equal(model.mdp.r[seen], mdp.r[seen])
    S, A = mdp.num_states, mdp.num_actions
    R_hat, R = (m.R.toarray().reshape(S, A, S) for m in (model.mdp, mdp))
    possible = mdp.dense_P() > 0  # R of an outcome with P = 0 (a stored zero) is never observed
    np.testing.assert_array_equal(R_hat[seen], np.where(possible, R, 0.0)[seen])
    assert envs.terminal_state(model.mdp) == envs.terminal_state(mdp)


def test_full_coverage_of_a_deterministic_env_gives_the_true_values():
    """Two routes: with every pair seen on nchain:slip=0, V* of the empirical MDP is the
    closed-form V* of NChain (to the solver's 1e-8 certificate)."""
    mdp = envs.make("nchain:slip=0,gamma=0.9")
    data = generate_dataset(mdp, behavior_policy(mdp, "uniform"), episodes=20, horizon=50, seed=5)
    model = empirical_mdp(data, gamma=0.9, nu0=mdp.nu0)
    assert model.seen.all()
    V = dp.policy_iteration(model.mdp, tol=1e-10).V
    expected = envs.nchain_optimal_values(slip=0.0, gamma=0.9)
    np.testing.assert_allclose(V, expected, rtol=0, atol=1e-8)


def test_masks_of_always_left_lineworld_data():
    """Known answer: always-left data on Lineworld see only (0, left) -> terminal with -1; no
    other state is ever left, so each is a zero-reward self-loop with a uniform π̂_b row."""
    n = 5
    mdp = envs.make(f"lineworld:n={n}")
    data = generate_dataset(mdp, behavior_policy(mdp, "always:0"), episodes=30, horizon=20, seed=6)
    assert len(data) == 30 and data.done.all()
    model = empirical_mdp(data, gamma=0.9, nu0=mdp.nu0)
    expected_seen = np.zeros((n + 1, 2), bool)
    expected_seen[0, 0] = True
    np.testing.assert_array_equal(model.seen, expected_seen)
    np.testing.assert_array_equal(model.unseen, ~expected_seen)
    np.testing.assert_array_equal(model.left, np.arange(n + 1) == 0)
    np.testing.assert_array_equal(model.never_left, np.arange(n + 1) != 0)
    np.testing.assert_array_equal(model.counts[0], [30, 0])
    np.testing.assert_array_equal(model.pi_b[0], [1.0, 0.0])
    np.testing.assert_array_equal(model.pi_b[1:], 0.5)
    P_hat = model.mdp.dense_P()
    np.testing.assert_array_equal(P_hat[0, 0], np.eye(n + 1)[n])
    for s, a in np.argwhere(~expected_seen):
        np.testing.assert_array_equal(P_hat[s, a], np.eye(n + 1)[s])  # the self-loop fill
    np.testing.assert_array_equal(model.mdp.r, np.where(expected_seen, -1.0, 0.0))
    assert envs.terminal_state(model.mdp) == n
    # "Treated as terminal": every state never left has value 0 under any policy.
    V = dp.policy_evaluation(model.mdp, behavior_policy(model.mdp, "always:1"))
    np.testing.assert_array_equal(V[1:], 0.0)


@settings(max_examples=25, deadline=None)
@given(data=st.data())
def test_empirical_mdp_matches_a_loop_over_the_transitions(data):
    """Two routes (random MDPs, sparse behaviour): P̂, r̂, π̂_b and the masks from numpy's
    bincount/unique agree with a plain dictionary count to 1e-12; the fill is as documented."""
    mdp = data.draw(mdps(max_states=8, max_actions=4))
    S, A = mdp.num_states, mdp.num_actions
    pi_b = np.eye(A)[np.arange(S) % A] * 0.5 + data.draw(policies(S, A)) * 0.5
    seed = data.draw(st.integers(0, 2**32 - 1))
    batch = generate_dataset(mdp, pi_b, episodes=3, horizon=data.draw(st.integers(1, 6)), seed=seed)
    model = empirical_mdp(batch, gamma=0.5)
    n_sa, n_s = Counter(), Counter()
    n_sas, reward = Counter(), defaultdict(float)
    for s, a, r, t in zip(batch.s, batch.a, batch.r, batch.s_next, strict=True):
        n_sa[s, a] += 1
        n_s[s] += 1
        n_sas[s, a, t] += 1
        reward[s, a] += r
    P_hat, r_hat = model.mdp.dense_P(), model.mdp.r
    for s in range(S):
        assert model.left[s] == (n_s[s] > 0)
        for a in range(A):
            assert model.counts[s, a] == n_sa[s, a] and model.seen[s, a] == (n_sa[s, a] > 0)
            if n_sa[s, a]:
                row = [n_sas[s, a, t] / n_sa[s, a] for t in range(S)]
                np.testing.assert_allclose(P_hat[s, a], row, rtol=0, atol=1e-12)
                assert abs(r_hat[s, a] - reward[s, a] / n_sa[s, a]) <= 1e-12 * (
                    1 + abs(r_hat[s, a])
                )
            else:
                np.testing.assert_array_equal(P_hat[s, a], np.eye(S)[s])
                assert r_hat[s, a] == 0.0
            expected_pi = n_sa[s, a] / n_s[s] if n_s[s] else 1.0 / A
            assert abs(model.pi_b[s, a] - expected_pi) <= 1e-12
    # Without nu0, the start distribution is that of the episodes' first states.
    firsts = batch.s[[part.start for part in episode_slices(batch)]]
    np.testing.assert_allclose(model.mdp.nu0, np.bincount(firsts, minlength=S) / firsts.size)
    assert model.mdp.gamma == 0.5


def test_empirical_mdp_errors():
    data = Dataset(**small_dataset())
    with pytest.raises(InvalidInputError, match="gamma must lie in"):
        empirical_mdp(data, gamma=1.5)
    with pytest.raises(InvalidInputError, match=r"nu0 must have shape \(S,\) = \(3,\)"):
        empirical_mdp(data, gamma=0.9, nu0=np.ones(2) / 2)
    with pytest.raises(InvalidInputError, match="needs a Dataset"):
        empirical_mdp("data.npz", gamma=0.9)
    empty = Dataset(**small_dataset(s=[], a=[], r=[], s_next=[], done=[], episode=[]))
    assert len(empty) == 0 and empty.num_episodes == 0
    with pytest.raises(InvalidInputError, match="at least one transition"):
        empirical_mdp(empty, gamma=0.9)


# --------------------------------------------------------------------------------------------
# the dataset container and its file
# --------------------------------------------------------------------------------------------


@pytest.mark.parametrize(
    ("changes", "match"),
    [
        ({"a": [1, 1]}, r"one length N; got shapes s \(3,\), a \(2,\)"),
        ({"s": [[0, 1, 0]]}, r"1-D arrays"),
        ({"s": [0, 3, 0]}, r"Dataset.s must lie in \[0, S\) = \[0, 3\): s\[1\] = 3"),
        ({"a": [0, 2, 0]}, r"Dataset.a must lie in \[0, A\) = \[0, 2\): a\[1\] = 2"),
        ({"s_next": [-1, 2, 0]}, r"Dataset.s_next must lie in \[0, S\)"),
        ({"s": [0.5, 1, 0]}, r"Dataset.s must hold integers; s\[0\] = 0.5"),
        ({"a": [True, False, True]}, r"Dataset.a must hold integers; got dtype bool"),
        ({"r": [0.0, np.nan, 1.0]}, r"Dataset.r must be finite; r\[1\] = nan"),
        ({"done": [0, 2, 0]}, r"Dataset.done must hold booleans"),
        ({"episode": [1, 1, 0]}, r"non-decreasing .*episode\[2\] = 0 < episode\[1\] = 1"),
        ({"episode": [-1, -1, 0]}, r"nonnegative; episode\[0\] = -1"),
        ({"s_next": [1, 1, 0]}, r"done\[1\] = True says s_next\[1\] is the terminal state"),
        ({"episode": [0, 0, 0]}, r"done\[1\] = True ends episode 0, but transition 2"),
        ({"s": [0, 2, 0]}, r"terminal state 2 .* must be absorbing with zero reward"),
        ({"num_states": 0}, r"num_states must be an integer >= 1"),
        ({"num_actions": 2.0}, r"num_actions must be an integer >= 1"),
    ],
)
def test_dataset_validation(changes, match):
    with pytest.raises(InvalidInputError, match=match):
        Dataset(**small_dataset(**changes))


def test_dataset_is_read_only_and_cast():
    data = Dataset(**small_dataset(s=np.array([0.0, 1.0, 0.0]), done=[0, 1, 0]))
    assert data.s.dtype == np.int64 and data.done.dtype == bool and data.r.dtype == np.float64
    assert (len(data), data.num_episodes) == (3, 2)
    with pytest.raises(ValueError, match="read-only"):
        data.r[0] = 1.0


def test_save_load_round_trip(tmp_path):
    mdp = envs.make("lineworld:n=4")
    data = generate_dataset(mdp, behavior_policy(mdp, "uniform"), episodes=10, horizon=6, seed=7)
    path = tmp_path / "data.npz"
    data.save(path)
    assert os.listdir(tmp_path) == ["data.npz"]  # no temporary file left behind
    loaded = Dataset.load(path)
    for name in ("s", "a", "r", "s_next", "done", "episode"):
        value = getattr(loaded, name)
        np.testing.assert_array_equal(value, getattr(data, name))
        assert value.dtype == getattr(data, name).dtype
    assert (loaded.num_states, loaded.num_actions) == (5, 2)
    np.testing.assert_array_equal(
        empirical_mdp(loaded, gamma=0.9).mdp.dense_P(), empirical_mdp(data, gamma=0.9).mdp.dense_P()
    )
    # dataset_from_spec reads the file too, and checks its sizes against the MDP.
    np.testing.assert_array_equal(dataset_from_spec(mdp, str(path)).a, data.a)
    with pytest.raises(InvalidInputError, match=r"the dataset has S = 5, A = 2, but the MDP has"):
        dataset_from_spec(envs.make("nchain:n=4"), str(path))


def test_load_errors(tmp_path):
    with pytest.raises(InvalidInputError, match="no such file"):
        Dataset.load(tmp_path / "missing.npz")
    mdp_file = tmp_path / "mdp.npz"
    envs.save_npz(envs.make("nchain"), mdp_file)
    with pytest.raises(InvalidInputError, match=r"not an exactrl dataset: missing s, a.*MDP file"):
        Dataset.load(mdp_file)
    garbage = tmp_path / "garbage.npz"
    garbage.write_bytes(b"not a zip file")
    with pytest.raises(InvalidInputError, match=r"not a readable \.npz file"):
        Dataset.load(garbage)
    fields = small_dataset(episode=np.array([1, 1, 0]))
    fields = {k: np.asarray(v) for k, v in fields.items()}
    bad = tmp_path / "bad.npz"
    np.savez(bad, **fields)
    with pytest.raises(InvalidInputError, match=r"bad.npz: Dataset.episode must be non-decreasing"):
        Dataset.load(bad)
    fields["num_states"] = np.array([3])
    np.savez(bad, **fields)
    with pytest.raises(InvalidInputError, match="num_states must be a 0-d integer"):
        Dataset.load(bad)
    with pytest.raises(InvalidInputError, match="does not exist"):
        Dataset(**small_dataset()).save(tmp_path / "no" / "data.npz")


# --------------------------------------------------------------------------------------------
# the IQL toy maze and the specs
# --------------------------------------------------------------------------------------------


def test_iql_umaze_dataset():
    """Known answers: 100 episodes; episode 0 is optimal, i.e. reaches G in the shortest-path
    number of moves (BFS on the maze) for the reward 10; the rest have at most 4S steps."""
    mdp = envs.make(UMAZE)
    d = envs.shortest_path_length(envs.load_maze("umaze"))
    data = iql_maze_dataset(mdp)
    assert data.num_episodes == 100
    first = data.episode == 0
    assert first.sum() == d and data.done[first][-1] and not data.done[first][:-1].any()
    assert data.r[first].sum() == envs.GOAL_REWARD
    np.testing.assert_array_equal(
        data.a[first], np.argmax(behavior_policy(mdp, "optimal"), 1)[data.s[first]]
    )
    assert default_horizon(mdp) == 4 * mdp.num_states
    assert np.bincount(data.episode).max() <= 4 * mdp.num_states
    random_actions = data.a[~first]
    counts = np.bincount(random_actions, minlength=4)
    assert np.all(np.abs(counts / counts.sum() - 0.25) <= Z * np.sqrt(0.25 * 0.75 / counts.sum()))
    again = iql_maze_dataset(mdp)
    np.testing.assert_array_equal(again.s_next, data.s_next)
    only = iql_maze_dataset(mdp, random_episodes=0, horizon=d, seed=3)
    assert only.num_episodes == 1 and len(only) == d and only.done[-1]


def test_dataset_from_spec():
    mdp = envs.make("nchain")
    got = dataset_from_spec(mdp, " epsilon:0.2 , episodes=7, horizon=9 ,seed=3")
    expected = generate_dataset(
        mdp, behavior_policy(mdp, "epsilon:0.2"), episodes=7, horizon=9, seed=3
    )
    np.testing.assert_array_equal(got.a, expected.a)
    np.testing.assert_array_equal(got.s_next, expected.s_next)
    default = dataset_from_spec(mdp, "uniform")
    assert default.num_episodes == DEFAULT_EPISODES and len(default) == 100 * 20  # 4S = 20 steps
    maze = envs.make(UMAZE)
    for spec in ("iql", "umaze-iql"):
        np.testing.assert_array_equal(dataset_from_spec(maze, spec).a, iql_maze_dataset(maze).a)
    small = dataset_from_spec(maze, "iql,random_episodes=3,seed=2")
    assert small.num_episodes == 4


@pytest.mark.parametrize(
    ("spec", "match"),
    [
        ("greedy", r"unknown behaviour policy 'greedy'; valid: .*always:A, umaze-iql, PATH.npz"),
        ("unifrom,episodes=3", r"did you mean 'uniform'\?"),
        (
            "uniform,episode=3",
            r"unknown key 'episode'; did you mean 'episodes'\? valid keys: "
            r"episodes, horizon, seed",
        ),
        ("iql,episodes=3", r"unknown key 'episodes'.*valid keys: random_episodes, horizon, seed"),
        ("uniform,episodes", r"'episodes' is not key=value"),
        ("uniform,episodes=many", r"episodes must be an integer; got episodes='many'"),
        ("uniform,seed=1,seed=2", r"key 'seed' given twice"),
        ("uniform,episodes=0", r"episodes must be an integer >= 1"),
        ("always:9", r"always:A needs an action index A in \[0, 2\)"),
        ("", r"non-empty string"),
        ("missing.npz", r"no such file"),
    ],
)
def test_dataset_from_spec_errors(spec, match):
    with pytest.raises(InvalidInputError, match=match):
        dataset_from_spec(envs.make("nchain"), spec)


def test_optimal_and_epsilon_are_uniform_at_the_terminal_state():
    """Every action of the terminal state is the same; a one-hot row there would let CQL lift
    its value above 0 (the CQL check lives in tests/test_cli_offline.py)."""
    mdp = envs.make("lineworld:n=4")
    for spec in ("optimal", "epsilon:0.3"):
        policy = behavior_policy(mdp, spec)
        np.testing.assert_array_equal(policy[-1], [0.5, 0.5])
    np.testing.assert_array_equal(behavior_policy(mdp, "optimal")[:-1], [[0.0, 1.0]] * 4)
