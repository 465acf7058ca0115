"""Gymnasium adapters: toy-text tables -> TabularMDP, TabularMDP -> gymnasium.Env."""

from __future__ import annotations

import json
import subprocess
import sys
import warnings
from typing import ClassVar

import gymnasium
import numpy as np
import pytest
from gymnasium.utils.env_checker import check_env

from exactrl import InvalidInputError, TabularMDP, cli
from exactrl.envs import MDPEnv, from_gym, load_maze, make, terminal_state
from exactrl.envs.gym_adapter import SUCCESSORS, SuccessorNote
from exactrl.envs.lineworld import lineworld
from exactrl.envs.nchain import nchain

#: Probabilities and rewards are copied, merged by addition and averaged: a few ulps.
TABLE_ATOL = 1e-12

#: Sampled frequencies must lie within this many binomial standard errors of P (a two-sided
#: normal tail of 5.7e-7 per entry, so with fixed seeds and < 10^3 entries this never flakes).
SE_BAND = 5.0

#: Plus this absolute slack, for entries with P = 0 or 1 (standard error 0).
FREQ_SLACK = 1e-12

SAMPLES_PER_PAIR = 4000

TOY_TEXT = [
    ("FrozenLake-v1", {}),
    ("FrozenLake-v1", {"is_slippery": False}),
    ("FrozenLake-v1", {"map_name": "8x8"}),
    ("CliffWalking-v1", {}),
    ("CliffWalking-v1", {"is_slippery": True}),
    ("Taxi-v4", {}),
    ("Taxi-v4", {"is_rainy": True}),
]


def dense_from_table(env: gymnasium.Env) -> tuple[np.ndarray, np.ndarray]:
    """P (S+1, A, S+1) and r (S+1, A) from env.P by the plain loop the docstring describes."""
    unwrapped = env.unwrapped
    n, A = unwrapped.observation_space.n, unwrapped.action_space.n
    P = np.zeros((n + 1, A, n + 1))
    r = np.zeros((n + 1, A))
    for s in range(n):
        for a in range(A):
            for prob, nxt, reward, done in unwrapped.P[s][a]:
                P[s, a, n if done else nxt] += prob
                r[s, a] += prob * reward
    P[n, :, n] = 1.0
    return P, r


@pytest.mark.parametrize(("env_id", "kwargs"), TOY_TEXT)
def test_from_gym_keeps_the_table(env_id: str, kwargs: dict) -> None:
    mdp = from_gym(env_id, gamma=0.95, **kwargs)
    env = gymnasium.make(env_id, **kwargs)
    P, r = dense_from_table(env)
    np.testing.assert_allclose(mdp.dense_P(), P, rtol=0.0, atol=TABLE_ATOL)
    np.testing.assert_allclose(mdp.r, r, rtol=0.0, atol=TABLE_ATOL)
    S, A = mdp.num_states, mdp.num_actions
    R = mdp.R.toarray().reshape(S, A, S)
    np.testing.assert_allclose(np.einsum("sat,sat->sa", P, R), r, atol=TABLE_ATOL)
    np.testing.assert_allclose(mdp.nu0, np.append(env.unwrapped.initial_state_distrib, 0.0))
    assert terminal_state(mdp) == S - 1
    assert mdp.gamma == 0.95 and mdp.name == f"gym:{env_id}"


def test_from_gym_known_entries() -> None:
    """FrozenLake 4x4 slippery: from the start, 'left' stays with 2/3 and goes down with 1/3."""
    mdp = from_gym("FrozenLake-v1")
    np.testing.assert_allclose(mdp.dense_P()[0, 0, [0, 4]], [2 / 3, 1 / 3], atol=TABLE_ATOL)
    # CliffWalking: stepping into the cliff costs 100 and returns to the start (not terminal).
    cliff = from_gym("CliffWalking-v1")
    assert cliff.dense_P()[36, 1, 36] == 1.0 and cliff.r[36, 1] == -100.0
    # Taxi: 500 states (plus the terminal), built at once.
    assert make("gym:Taxi-v4").num_states == 501


class TwoStates(gymnasium.Env):
    """A table env without ``initial_state_distrib``; it always starts in state 1."""

    observation_space = gymnasium.spaces.Discrete(2)
    action_space = gymnasium.spaces.Discrete(1)
    P: ClassVar = {
        0: {0: [(1.0, 1, 1.0, False)]},
        1: {0: [(0.5, 0, 2.0, False), (0.5, 1, 0.0, True)]},
    }

    def reset(self, *, seed=None, options=None):
        super().reset(seed=seed)
        return 1, {}


def test_from_gym_accepts_an_env_and_falls_back_to_reset() -> None:
    env = gymnasium.make("FrozenLake-v1", is_slippery=False)
    assert (from_gym(env).P != from_gym("FrozenLake-v1", is_slippery=False).P).nnz == 0
    mdp = from_gym(TwoStates())
    np.testing.assert_array_equal(mdp.nu0, [0.0, 1.0, 0.0])
    np.testing.assert_array_equal(mdp.dense_P()[:, 0], [[0, 1, 0], [0.5, 0, 0.5], [0, 0, 1]])
    np.testing.assert_array_equal(mdp.r[:, 0], [1.0, 1.0, 0.0])
    assert mdp.name == "TwoStates"


@pytest.mark.parametrize("old", list(SUCCESSORS))
def test_deprecated_ids_are_built_from_their_successor_with_a_note(old: str) -> None:
    """gym:CliffWalking-v0, Taxi-v3, FrozenLake(8x8)-v0: gymnasium refuses them; each is the MDP of
    its successor (the same table), and a SuccessorNote says so."""
    new = SUCCESSORS[old].id
    with warnings.catch_warnings(), pytest.raises(gymnasium.error.DeprecatedEnv):
        warnings.simplefilter("ignore", DeprecationWarning)  # gymnasium's "out of date"
        gymnasium.make(old)  # the table holds only ids this gymnasium retired
    with pytest.warns(SuccessorNote, match=rf"gym:{old} is deprecated .*; built {new}, which has"):
        mdp = make(f"gym:{old}")
    expected = make(f"gym:{new}")
    assert mdp.name == f"gym:{old}" and mdp.num_states == expected.num_states
    assert (mdp.P != expected.P).nnz == 0 and (mdp.R != expected.R).nnz == 0
    np.testing.assert_array_equal(mdp.r, expected.r)
    np.testing.assert_array_equal(mdp.nu0, expected.nu0)


def test_deprecated_ids_keep_only_the_kwargs_that_mean_the_same() -> None:
    with pytest.warns(SuccessorNote, match=r"gym:FrozenLake-v0 is deprecated"):
        v0 = from_gym("FrozenLake-v0", is_slippery=False)
    assert (v0.P != from_gym("FrozenLake-v1", is_slippery=False).P).nnz == 0
    # CliffWalking-v0 had no is_slippery, Taxi-v3's is_rainy is not v4's: gymnasium's refusal.
    for old, option in (("CliffWalking-v0", "is_slippery"), ("Taxi-v3", "is_rainy")):
        with pytest.raises(InvalidInputError, match=rf"gym:{old}: .*deprecated"):
            from_gym(old, **{option: True})
    # Taxi-v2 -> v3 corrected the map: no successor with the same dynamics.
    with pytest.raises(InvalidInputError, match=r"gym:Taxi-v2: .*deprecated.*Taxi-v4"):
        from_gym("Taxi-v2")


def test_cli_prints_the_successor_note_on_stderr(capsys) -> None:
    """exactrl solve on gym:CliffWalking-v0: one 'exactrl: note:' line, the answer of v1."""
    answers = {}
    for env_id in ("CliffWalking-v0", "CliffWalking-v1"):
        status = cli.main(["solve", "pi", f"gym:{env_id}", "--json"])
        captured = capsys.readouterr()
        assert status == 0, captured.err
        answers[env_id] = json.loads(captured.out)
        if env_id.endswith("v0"):
            assert captured.err == (
                "exactrl: note: gym:CliffWalking-v0 is deprecated in gymnasium "
                f"{gymnasium.__version__}; built CliffWalking-v1, which has the same dynamics: "
                f"{SUCCESSORS['CliffWalking-v0'].reason}\n"
            )
        else:
            assert captured.err == ""
    assert answers["CliffWalking-v0"]["V"] == answers["CliffWalking-v1"]["V"]
    assert answers["CliffWalking-v0"]["policy"] == answers["CliffWalking-v1"]["policy"]


def test_make_gym_spec() -> None:
    mdp = make("gym:FrozenLake-v1:is_slippery=False,gamma=0.5")
    assert mdp.gamma == 0.5 and mdp.P.nnz == 17 * 4
    assert make("gym:FrozenLake-v1", gamma=0.7).gamma == 0.7


@pytest.mark.parametrize(
    ("call", "match"),
    [
        (lambda: from_gym("NoSuchEnv-v0"), r"gym:NoSuchEnv-v0: gymnasium cannot make it"),
        (lambda: from_gym("Taxi-v3", is_rainy=True), r"gym:Taxi-v3: .*deprecated.*Taxi-v4"),
        (lambda: from_gym("FrozenLake-v1", bad=1), r"gym:FrozenLake-v1: bad keyword arguments"),
        (lambda: from_gym("CartPole-v1"), r"exposes no transition table env\.unwrapped\.P"),
        (lambda: from_gym("Blackjack-v1"), r"exposes no transition table"),
        (
            lambda: from_gym(gymnasium.make("FrozenLake-v1"), is_slippery=False),
            r"keyword arguments \['is_slippery'\] apply only to an id",
        ),
        (lambda: from_gym(3), r"from_gym needs a gymnasium.Env or an id string; got int"),
        (lambda: from_gym("Taxi-v4", fickle_passenger=True), r"fickle_passenger=True changes"),
        (
            lambda: from_gym("FrozenLake-v1", gamma=2.0),
            r"gym: gamma must lie in \[0, 1\]; got gamma = 2",
        ),
        (lambda: make("gym:FrozenLake-v1:gamma=x"), r"gamma must be a number in \[0, 1\]"),
    ],
)
def test_from_gym_errors(call, match: str) -> None:
    with pytest.raises(InvalidInputError, match=match):
        call()


def test_from_gym_rejects_a_broken_table() -> None:
    env = gymnasium.make("FrozenLake-v1")
    del env.unwrapped.P[3][2]
    with pytest.raises(InvalidInputError, match=r"must map every s < 16 and a < 4 .*KeyError"):
        from_gym(env)


# -------------------------------------------------------------------------------- MDPEnv


def random_mdp(seed: int = 0, S: int = 4, A: int = 3) -> TabularMDP:
    rng = np.random.default_rng(seed)
    weights = rng.exponential(size=(S, A, S)) * (rng.random((S, A, S)) < 0.6)
    weights[..., 0] += 1e-3  # every row keeps some mass
    return TabularMDP(P=weights / weights.sum(-1, keepdims=True), r=rng.normal(size=(S, A)))


@pytest.mark.parametrize(
    "mdp",
    [random_mdp(), nchain(), lineworld(4), load_maze("corridor", slip=0.2).to_mdp()],
    ids=["random", "nchain", "lineworld", "corridor"],
)
def test_sampled_frequencies_reproduce_P(mdp: TabularMDP) -> None:
    """Property: empirical next-state frequencies lie in P ± (5 se + 1e-12) for every (s, a)."""
    env = MDPEnv(mdp)
    env.reset(seed=123)
    S, A = mdp.num_states, mdp.num_actions
    P = mdp.dense_P()
    counts = np.zeros((S, A, S))
    R = None if mdp.R is None else mdp.R.toarray().reshape(S, A, S)
    terminal = terminal_state(mdp)
    for s in range(S):
        for a in range(A):
            for _ in range(SAMPLES_PER_PAIR):
                env.reset(options={"state": s})
                s_next, reward, terminated, truncated, info = env.step(a)
                counts[s, a, s_next] += 1
                expected = mdp.r[s, a] if R is None else R[s, a, s_next]
                assert reward == expected and info["prob"] == P[s, a, s_next]
                assert terminated == (s_next == terminal) and not truncated
    frequency = counts / SAMPLES_PER_PAIR
    se = np.sqrt(P * (1.0 - P) / SAMPLES_PER_PAIR)
    assert np.all(np.abs(frequency - P) <= SE_BAND * se + FREQ_SLACK)


def test_reset_samples_nu0() -> None:
    mdp = random_mdp(1).replace(nu0=[0.1, 0.2, 0.3, 0.4])
    env = MDPEnv(mdp)
    env.reset(seed=7)
    draws = np.array([env.reset()[0] for _ in range(20000)])
    frequency = np.bincount(draws, minlength=4) / draws.size
    se = np.sqrt(mdp.nu0 * (1 - mdp.nu0) / draws.size)
    assert np.all(np.abs(frequency - mdp.nu0) <= SE_BAND * se)


@pytest.mark.parametrize(
    "mdp",
    [random_mdp(), nchain(), lineworld(4), from_gym("FrozenLake-v1")],
    ids=["random", "nchain", "lineworld", "frozenlake"],
)
def test_env_checker_passes(mdp: TabularMDP) -> None:
    check_env(MDPEnv(mdp, max_episode_steps=50), skip_render_check=True)


def test_episodes_end() -> None:
    env = MDPEnv(lineworld(3), max_episode_steps=2)
    assert env.reset(seed=0) == (0, {})
    assert env.step(1)[2:4] == (False, False)
    assert env.step(1)[2:4] == (False, True)  # the time limit
    env.reset()
    assert env.step(0)[:4] == (3, -1.0, True, False)  # left ends the episode
    endless = MDPEnv(nchain())
    assert endless.terminal is None


def test_mdp_env_errors() -> None:
    with pytest.raises(InvalidInputError, match=r"MDPEnv needs a TabularMDP; got str"):
        MDPEnv("nchain")  # type: ignore[arg-type]
    with pytest.raises(InvalidInputError, match=r"max_episode_steps must be an integer >= 1"):
        MDPEnv(nchain(), max_episode_steps=0)
    env = MDPEnv(nchain())
    with pytest.raises(gymnasium.error.ResetNeeded, match=r"call reset\(\) before step\(\)"):
        env.step(0)
    env.reset(seed=0)
    with pytest.raises(InvalidInputError, match=r"action must be an integer in \[0, 1\]; got 2"):
        env.step(2)
    with pytest.raises(InvalidInputError, match=r"options\['state'\] must be an integer in \[0, 4"):
        env.reset(options={"state": 5})


def test_lazy_gymnasium() -> None:
    """``import exactrl`` (and building a native env) must not import gymnasium."""
    code = (
        "import sys, exactrl; exactrl.envs.make('gridmaze'); "
        "assert 'gymnasium' not in sys.modules, 'gymnasium was imported'; "
        "exactrl.envs.MDPEnv; assert 'gymnasium' in sys.modules"
    )
    subprocess.run([sys.executable, "-c", code], check=True)
    with pytest.raises(AttributeError, match=r"has no attribute 'nope'"):
        _ = __import__("exactrl").envs.nope
