"""CartPole-v1 task: behaviour policies, offline datasets, roll-outs, returns (function_approx)."""

from __future__ import annotations

import dataclasses
import json

import gymnasium
import numpy as np
import pytest

from exactrl.errors import InvalidInputError
from function_approx import gym_tasks
from function_approx.gym_tasks import (
    NUM_ACTIONS,
    R_EXPERT,
    R_RANDOM,
    GymDataset,
    LinearPolicy,
    batch_arrays,
    behavior_policy,
    collect_episodes,
    discounted_returns,
    evaluate_policy,
    gym_dataset_from_spec,
    linear_dynamics,
    lqr_gain,
    make_dataset,
    normalized_return,
    returns_to_go,
)

#: A sample mean must lie within this many standard errors of the reference (two-sided normal
#: tail 5.7e-7; the seeds are fixed, so this never flakes, yet a policy that changed fails).
SE_BAND = 5.0
#: The stds the 1000-episode measurement of the module docstring gave (seed 0).
RANDOM_STD, MEDIUM_MEAN, MEDIUM_STD = 11.186, 229.257, 35.239
#: Central differences of the (smooth) dynamics with step 1e-6: error ~ h^2 * |f'''| << 1e-7.
FD_STEP, FD_ATOL = 1e-6, 1e-7
GAMMA = 0.99
X_LIMIT, THETA_LIMIT = 2.4, 12 * 2 * np.pi / 360


def _mean_band(n: int, std: float, reference_n: int = 1000) -> float:
    """5 standard errors of the difference of an n-episode mean and a reference_n-episode mean."""
    return SE_BAND * std * np.sqrt(1.0 / n + 1.0 / reference_n)


# --------------------------------------------------------------------------------------------
# the expert's model
# --------------------------------------------------------------------------------------------
def _env_step(state: np.ndarray, action: int) -> np.ndarray:
    env = gymnasium.make("CartPole-v1").unwrapped
    env.reset(seed=0)
    env.state = np.array(state, dtype=np.float64)
    env.step(action)
    return np.array(env.state, dtype=np.float64)


def test_linear_dynamics_match_finite_differences_of_the_env() -> None:
    """Property: A and B equal the Jacobians of gymnasium's own step at the upright rest state.

    The step is affine in the force (temp, thetaacc and xacc are linear in it), so the mean of the
    +F and -F steps is the zero-force step and their half difference is B * F exactly.
    """
    A, B = linear_dynamics()
    force = gymnasium.make("CartPole-v1").unwrapped.force_mag
    zero = np.zeros(4)
    B_fd = (_env_step(zero, 1) - _env_step(zero, 0)) / (2 * force)
    np.testing.assert_allclose(B[:, 0], B_fd, rtol=0, atol=FD_ATOL)

    def unforced(state: np.ndarray) -> np.ndarray:
        return (_env_step(state, 1) + _env_step(state, 0)) / 2

    A_fd = np.column_stack(
        [(unforced(FD_STEP * e) - unforced(-FD_STEP * e)) / (2 * FD_STEP) for e in np.eye(4)]
    )
    np.testing.assert_allclose(A, A_fd, rtol=0, atol=FD_ATOL)


def test_lqr_gain_solves_the_riccati_equation_and_stabilizes() -> None:
    A, B = linear_dynamics()
    K = lqr_gain()[None, :]
    Q, R = np.diag([1.0, 1.0, 10.0, 1.0]), np.eye(1)
    # the Riccati fixed point by iteration (an independent route to P, then K)
    P = Q.copy()
    for _ in range(20000):
        P = Q + A.T @ P @ A - A.T @ P @ B @ np.linalg.solve(R + B.T @ P @ B, B.T @ P @ A)
    K_iter = np.linalg.solve(R + B.T @ P @ B, B.T @ P @ A)
    np.testing.assert_allclose(K, K_iter, rtol=1e-8)
    assert np.abs(np.linalg.eigvals(A - B @ K)).max() < 1


# --------------------------------------------------------------------------------------------
# behaviour policies, measured
# --------------------------------------------------------------------------------------------
def test_expert_reaches_the_time_limit() -> None:
    returns = evaluate_policy(behavior_policy("expert"), 5, seed=7)
    assert returns.tolist() == [R_EXPERT] * 5


def test_reference_returns_remeasured() -> None:
    """R_RANDOM (1000 episodes) re-measured on 200 other episodes: within 5 standard errors."""
    returns = evaluate_policy(behavior_policy("random"), 200, seed=1)
    assert abs(returns.mean() - R_RANDOM) < _mean_band(200, RANDOM_STD)  # band 4.3
    assert evaluate_policy(behavior_policy("expert"), 3, seed=1).mean() == R_EXPERT


def test_medium_is_clearly_below_expert_and_biased() -> None:
    medium = behavior_policy("medium")
    data = collect_episodes(medium, 20, np.random.default_rng(2))
    returns = data.returns
    assert abs(returns.mean() - MEDIUM_MEAN) < _mean_band(20, MEDIUM_STD)  # band 40
    assert returns.max() < R_EXPERT
    # the bias: every episode ends with the cart off the track to the right, the pole up
    last = data.next_obs[np.append(np.flatnonzero(np.diff(data.episode)), len(data) - 1)]
    assert data.terminated.sum() == 20 and np.all(last[:, 0] > X_LIMIT)
    assert np.all(np.abs(last[:, 2]) < THETA_LIMIT)
    # ... and it is in the controller, not the noise: the greedy policy fails too
    greedy = dataclasses.replace(medium, epsilon=0.0)
    assert evaluate_policy(greedy, 5, seed=2).max() < 400


def test_sampled_actions_follow_the_probabilities() -> None:
    """medium takes the non-greedy action with probability epsilon / 2 = 0.1 (5 se band)."""
    medium = behavior_policy("medium")
    data = collect_episodes(medium, 10, np.random.default_rng(3))
    greedy = (data.obs.astype(np.float64) @ np.array([0.0, 0.0, 1.0, 0.2]) - 0.03 > 0).astype(int)
    rate = np.mean(data.action != greedy)
    assert abs(rate - 0.1) < SE_BAND * np.sqrt(0.1 * 0.9 / len(data))


def test_random_policy_is_uniform() -> None:
    policy = behavior_policy("random")
    np.testing.assert_array_equal(policy(np.ones((3, 4), dtype=np.float32)), np.full((3, 2), 0.5))


def test_evaluation_is_deterministic_given_the_seed() -> None:
    medium = behavior_policy("medium")
    first, again = evaluate_policy(medium, 4, seed=5), evaluate_policy(medium, 4, seed=5)
    np.testing.assert_array_equal(first, again)
    assert not np.array_equal(first, evaluate_policy(medium, 4, seed=6))


def test_bad_policies_and_policy_outputs() -> None:
    with pytest.raises(InvalidInputError, match="did you mean 'medium'"):
        behavior_policy("meduim")
    with pytest.raises(InvalidInputError, match="epsilon must lie in"):
        LinearPolicy(weights=(0.0,) * 4, epsilon=1.5)
    with pytest.raises(InvalidInputError, match="sum to 1"):
        evaluate_policy(lambda obs: np.array([0.6, 0.6]), 1, seed=0)
    with pytest.raises(InvalidInputError, match=r"must lie in \[0, 2\); got 2"):
        evaluate_policy(lambda obs: 2, 1, seed=0)
    with pytest.raises(InvalidInputError, match="integer action"):
        evaluate_policy(lambda obs: "left", 1, seed=0)


def test_normalized_return() -> None:
    np.testing.assert_allclose(
        normalized_return(np.array([R_RANDOM, (R_RANDOM + R_EXPERT) / 2, R_EXPERT])),
        [0.0, 0.5, 1.0],
        atol=1e-12,
    )


# --------------------------------------------------------------------------------------------
# the online collector
# --------------------------------------------------------------------------------------------
def _arrays(data: GymDataset) -> dict[str, np.ndarray]:
    return {name: getattr(data, name) for name in gym_tasks._ARRAYS}


def test_collector_resumes_exactly_from_a_saved_generator_state() -> None:
    medium = behavior_policy("medium")
    rng = np.random.default_rng(11)
    saved = rng.bit_generator.state
    first = collect_episodes(medium, 3, rng)
    after = rng.bit_generator.state
    resumed = np.random.default_rng()
    resumed.bit_generator.state = saved
    again = collect_episodes(medium, 3, resumed)
    for name, value in _arrays(first).items():
        np.testing.assert_array_equal(value, getattr(again, name), err_msg=name)
    assert resumed.bit_generator.state == after
    # collecting 1 then 2 episodes from the same generator = 3 at once
    split = np.random.default_rng()
    split.bit_generator.state = saved
    one, two = collect_episodes(medium, 1, split), collect_episodes(medium, 2, split)
    for name in ("obs", "action", "next_obs", "terminated"):
        joined = np.concatenate([getattr(one, name), getattr(two, name)])
        np.testing.assert_array_equal(joined, getattr(first, name), err_msg=name)
    np.testing.assert_array_equal(np.concatenate([one.returns, two.returns]), first.returns)


def test_collector_start_states_are_the_seeded_resets() -> None:
    data = collect_episodes(behavior_policy("random"), 4, np.random.default_rng(4))
    env = gymnasium.make("CartPole-v1")
    resets = np.array([env.reset(seed=seed)[0] for seed in data.metadata["env_seeds"]])
    np.testing.assert_array_equal(batch_arrays(data, GAMMA)["init_obs"], resets)
    np.testing.assert_array_equal(data.returns, np.bincount(data.episode).astype(float))
    assert data.metadata["mean_return"] == pytest.approx(data.returns.mean(), abs=1e-12)


def test_collector_rejects_a_bad_generator_and_count() -> None:
    with pytest.raises(InvalidInputError, match=r"numpy\.random\.Generator"):
        collect_episodes(lambda obs: 0, 1, 42)
    with pytest.raises(InvalidInputError, match="episodes must be an integer >= 1"):
        collect_episodes(lambda obs: 0, 0, np.random.default_rng(0))


# --------------------------------------------------------------------------------------------
# discount convention and batch arrays
# --------------------------------------------------------------------------------------------
def test_discount_zero_only_at_true_termination() -> None:
    """Expert episodes end truncated (discount gamma), always-right ones terminated (0)."""
    expert = collect_episodes(behavior_policy("expert"), 1, np.random.default_rng(0))
    falls = collect_episodes(lambda obs: 1, 2, np.random.default_rng(0))
    for data in (expert, falls):
        arrays = batch_arrays(data, GAMMA)
        ends = data.terminated | data.truncated
        # a true terminal is out of bounds; every other next state is inside
        outside = (np.abs(data.next_obs[:, 0]) > X_LIMIT) | (
            np.abs(data.next_obs[:, 2]) > THETA_LIMIT
        )
        np.testing.assert_array_equal(outside, data.terminated)
        np.testing.assert_array_equal(arrays["discount"], np.where(outside, 0.0, GAMMA))
        assert ends.sum() == data.num_episodes
    assert expert.truncated[-1] and not expert.terminated[-1] and len(expert) == 500
    assert falls.terminated.sum() == 2 and not falls.truncated.any()


def test_batch_arrays_shapes_and_weights() -> None:
    data = make_dataset("medium-expert", episodes=3, seed=0)
    arrays = batch_arrays(data, GAMMA)
    N, E = len(data), data.num_episodes
    assert set(arrays) == {
        "obs",
        "action",
        "reward",
        "next_obs",
        "discount",
        "init_obs",
        "init_weight",
    }  # the fields of function_approx.data.TransitionTable but ``tabular``
    assert arrays["obs"].shape == arrays["next_obs"].shape == (N, 4)
    assert arrays["obs"].dtype == np.float32 and arrays["action"].dtype == np.int64
    assert arrays["reward"].dtype == arrays["discount"].dtype == np.float64
    lengths = np.bincount(data.episode)  # 2 medium episodes, then 1 expert one of 500 steps
    assert E == 3 and lengths[-1] == 500
    starts = [0, lengths[0], lengths[0] + lengths[1]]
    np.testing.assert_array_equal(arrays["init_obs"], data.obs[starts])
    np.testing.assert_allclose(arrays["init_weight"], np.full(E, 1 / 3), rtol=1e-15)
    with pytest.raises(InvalidInputError, match="gamma must lie in"):
        batch_arrays(data, 1.5)


# --------------------------------------------------------------------------------------------
# Monte-Carlo returns
# --------------------------------------------------------------------------------------------
def test_discounted_returns_by_hand() -> None:
    # 1 + 0.5 * 2 + 0.25 * 3 = 2.75; 4; an empty episode has return 0
    np.testing.assert_allclose(discounted_returns([[1, 2, 3], [4.0], []], 0.5), [2.75, 4.0, 0.0])
    # constant reward 1 for T steps: the geometric sum (1 - gamma^T) / (1 - gamma)
    T = 500
    np.testing.assert_allclose(
        discounted_returns([np.ones(T)], GAMMA), [(1 - GAMMA**T) / (1 - GAMMA)], rtol=1e-13
    )
    assert discounted_returns([[3.0, 5.0]], 0.0).tolist() == [3.0]
    with pytest.raises(InvalidInputError, match="1-D reward arrays"):
        discounted_returns([np.ones((2, 2))], 0.5)


def test_returns_to_go_agree_with_discounted_returns() -> None:
    data = make_dataset("random", episodes=6, seed=2)
    G = returns_to_go(data, GAMMA)
    np.testing.assert_allclose(
        G[data.starts], discounted_returns(data.episode_rewards(), GAMMA), rtol=1e-13
    )
    # reward 1 per step: the return-to-go with k steps left is the geometric sum of k terms
    left = np.concatenate([np.arange(n, 0, -1) for n in np.bincount(data.episode)])
    np.testing.assert_allclose(G, (1 - GAMMA**left) / (1 - GAMMA), rtol=1e-12)
    np.testing.assert_array_equal(returns_to_go(data, 1.0)[data.starts], data.returns)


# --------------------------------------------------------------------------------------------
# datasets: generation, save/load, validation, specs
# --------------------------------------------------------------------------------------------
def test_make_dataset_is_deterministic_and_records_its_metadata() -> None:
    data = make_dataset("medium", episodes=3, seed=4)
    again = make_dataset("medium", episodes=3, seed=4)
    for name, value in _arrays(data).items():
        np.testing.assert_array_equal(value, getattr(again, name), err_msg=name)
    meta = data.metadata
    assert (meta["env_id"], meta["quality"], meta["seed"], meta["episodes"]) == (
        "CartPole-v1",
        "medium",
        4,
        3,
    )
    assert meta["policy"]["medium"]["epsilon"] == 0.2 and meta["exactrl_version"]
    assert meta["mean_return"] == pytest.approx(data.returns.mean(), abs=1e-12)
    assert meta["std_return"] == pytest.approx(data.returns.std(), abs=1e-12)


def test_medium_expert_halves() -> None:
    data = make_dataset("medium-expert", episodes=5, seed=0)
    assert data.metadata["episodes_per_policy"] == {"medium": 3, "expert": 2}
    assert data.returns[3:].tolist() == [R_EXPERT, R_EXPERT]
    assert np.all(data.returns[:3] < R_EXPERT)
    np.testing.assert_array_equal(np.unique(data.episode), np.arange(5))


def test_save_load_round_trip(tmp_path) -> None:
    data = make_dataset("medium-expert", episodes=2, seed=1)
    path = tmp_path / "cartpole.npz"
    data.save(path)
    with np.load(path, allow_pickle=False) as archive:  # no object arrays in the file
        assert json.loads(str(archive["metadata"][0])) == data.metadata
    back = GymDataset.load(path)
    for name, value in _arrays(data).items():
        np.testing.assert_array_equal(value, getattr(back, name), err_msg=name)
        assert getattr(back, name).dtype == value.dtype
    assert back.metadata == data.metadata
    spec = gym_dataset_from_spec(str(path))
    np.testing.assert_array_equal(spec.obs, data.obs)


def test_load_errors(tmp_path) -> None:
    with pytest.raises(InvalidInputError, match="no such file"):
        GymDataset.load(tmp_path / "missing.npz")
    other = tmp_path / "other.npz"
    np.savez(other, s=np.zeros(2))
    with pytest.raises(InvalidInputError, match="missing obs, action"):
        GymDataset.load(other)
    data = make_dataset("random", episodes=1, seed=0)
    arrays = {**_arrays(data), "metadata": np.array(["{not json"]), "exactrl_gym_dataset": 1}
    bad = tmp_path / "bad.npz"
    np.savez(bad, **arrays)
    with pytest.raises(InvalidInputError, match=r"bad\.npz: metadata is not valid JSON"):
        GymDataset.load(bad)
    arrays["metadata"] = np.array(["{}"])
    arrays["action"] = np.full(len(data), 3)
    np.savez(bad, **arrays)
    with pytest.raises(InvalidInputError, match=r"bad\.npz: GymDataset\.action must lie in"):
        GymDataset.load(bad)
    with pytest.raises(InvalidInputError, match="does not exist"):
        data.save(tmp_path / "no" / "such" / "folder.npz")


def test_validation_errors() -> None:
    good = _arrays(make_dataset("random", episodes=2, seed=0))
    n = int(np.flatnonzero(good["terminated"])[0])  # the end of episode 0

    def check(match: str, **changes) -> None:
        with pytest.raises(InvalidInputError, match=match):
            GymDataset(**{**good, **changes})

    obs = good["obs"].copy()
    obs[1, 2] = np.nan
    check(r"obs must be finite; obs\[1, 2\] = nan", obs=obs)
    check(r"obs must have shape \(N, 4\)", obs=good["obs"][:, :3])
    check("action must hold integers", action=good["action"].astype(float))
    check("terminated must hold booleans", terminated=good["terminated"].astype(int))
    check("one length N", reward=good["reward"][:-1])
    check("episode must be non-decreasing", episode=good["episode"][::-1].copy())
    one = np.zeros_like(good["episode"])
    check(f"transition {n} ends episode 0 .* but transition {n + 1} continues it", episode=one)
    jumped = good["next_obs"].copy()
    jumped[0, 0] += 1.0
    check(r"next_obs\[0\] != obs\[1\]", next_obs=jumped)
    check("metadata must be JSON-ready", metadata={"x": object()})


def test_spec_forms_and_errors() -> None:
    data = gym_dataset_from_spec("cartpole:random, episodes=4, seed=3")
    assert data.num_episodes == 4 and data.metadata["seed"] == 3
    assert gym_dataset_from_spec("cartpole:expert,episodes=1").metadata["seed"] == 0
    cases = [
        ("cartpole:medium,episode=3", "unknown key 'episode'; did you mean 'episodes'"),
        ("cartpole:medium,seed=x", "seed must be an integer; got seed='x'"),
        ("cartpole:medium,episodes=0", "episodes must be an integer >= 1"),
        ("cartpole:medium,episodes", "'episodes' is not key=value; valid keys: episodes, seed"),
        ("cartpole:expret", "did you mean 'expert'\\? valid: expert, medium, random"),
        ("pendulum:expert", "expected cartpole:QUALITY"),
        ("cartpole", "expected cartpole:QUALITY"),
        ("", "non-empty string"),
    ]
    for spec, match in cases:
        with pytest.raises(InvalidInputError, match=match):
            gym_dataset_from_spec(spec)


def test_policy_returning_probabilities_or_actions_agree() -> None:
    """A deterministic policy gives the same episodes as probabilities or as an action."""
    expert = behavior_policy("expert")
    probs = collect_episodes(expert, 1, np.random.default_rng(9))
    actions = collect_episodes(lambda obs: int(np.argmax(expert(obs))), 1, np.random.default_rng(9))
    np.testing.assert_array_equal(probs.obs, actions.obs)
    assert probs.action.max() < NUM_ACTIONS
