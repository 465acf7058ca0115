"""ReplayBatches (function_approx.data): the online replay source of off-policy actor-critics.

Checked on gymnasium's Pendulum-v1 (a box of actions, no MuJoCo needed): the warm-up draws
uniform actions, the policy acts afterwards, terminal flags set the discount, the ring buffer
keeps the newest transitions in order, and a source restored from its state_dict in the middle of
an episode continues bit-identically to one never interrupted.
"""

from __future__ import annotations

import gymnasium
import numpy as np
import pytest
import torch

from exactrl.errors import InvalidInputError
from function_approx import make_config
from function_approx.data import ReplayBatches
from function_approx.learners.bc import BC
from function_approx.networks import Task

ENV = "Pendulum-v1"  # 200-step episodes, truncated only


def _task() -> Task:
    env = gymnasium.make(ENV)
    space = env.action_space
    return Task(
        num_actions=None,
        gamma=0.99,
        obs_dim=env.observation_space.shape[0],
        action_dim=space.shape[0],
        action_low=tuple(space.low.tolist()),
        action_high=tuple(space.high.tolist()),
    )


def _source(capacity: int = 1000, start_steps: int = 50, seed: int = 3) -> ReplayBatches:
    torch.manual_seed(0)
    learner = BC(make_config("bc", features="mlp:16"), _task())
    return ReplayBatches(
        learner,
        lambda: gymnasium.make(ENV),
        capacity=capacity,
        start_steps=start_steps,
        batch_size=8,
        seed=seed,
        gamma=0.99,
        dtype=torch.float32,
        device=torch.device("cpu"),
    )


def test_it_steps_the_environment_once_per_batch_and_records_episodes():
    source = _source()
    batches = [source.next() for _ in range(450)]
    assert source.env_steps == 450 and source.size == 450
    assert len(source.returns) == 2  # two 200-step episodes finished
    table = source.table()
    np.testing.assert_array_equal(table["episode"], np.repeat([0, 1, 2], [200, 200, 50]))
    assert table["truncated"].sum() == 2 and not table["terminated"].any()
    # within an episode next_obs[n] == obs[n + 1]; the returns are the episodes' reward sums
    same = table["episode"][1:] == table["episode"][:-1]
    np.testing.assert_array_equal(table["next_obs"][:-1][same], table["obs"][1:][same])
    np.testing.assert_allclose(
        source.returns, [table["reward"][:200].sum(), table["reward"][200:400].sum()]
    )
    assert len(batches[-1]) == 8 and torch.all(batches[-1].discount == 0.99)


def test_the_warm_up_is_uniform_and_the_policy_acts_after_it():
    source = _source(start_steps=100)
    for _ in range(200):
        source.next()
    actions = source.table()["action"][:, 0]
    # the untrained BC Gaussian is N(~0, ~1), clipped to [-2, 2]; the warm-up is U(-2, 2)
    assert np.abs(actions[:100]).mean() > 0.8  # uniform: 1.0
    assert np.abs(actions[100:]).mean() < 0.95  # |N(0, 1)|: ~0.8
    assert np.all(np.abs(actions) <= 2.0)


def test_the_ring_buffer_keeps_the_newest_in_order():
    source = _source(capacity=100)
    for _ in range(250):
        source.next()
    table = source.table()
    assert source.size == 100 and len(table["obs"]) == 100
    steps = np.arange(150, 250)
    np.testing.assert_array_equal(table["episode"], steps // 200)  # steps 150..249


@pytest.mark.parametrize("stop", [130, 200])  # mid-episode, and at an episode's end
def test_a_restored_source_continues_bit_identically(stop):
    reference = _source()
    expected = [reference.next() for _ in range(stop + 120)]
    first = _source()
    for _ in range(stop):
        first.next()
    state = first.state_dict()
    resumed = _source(seed=99)  # a different seed: everything must come from the state
    resumed.load_state_dict(state)
    for want in expected[stop:]:
        got = resumed.next()
        for name in ("obs", "action", "reward", "next_obs", "discount", "index"):
            torch.testing.assert_close(getattr(got, name), getattr(want, name), rtol=0, atol=0)
    assert resumed.returns == reference.returns
    for name, values in resumed.table().items():
        np.testing.assert_array_equal(values, reference.table()[name])


def test_a_state_from_another_environment_is_refused():
    source = _source()
    for _ in range(30):
        source.next()
    state = source.state_dict()
    state["episode_seed"] += 1  # the replayed episode starts elsewhere
    with pytest.raises(InvalidInputError, match="not deterministic"):
        _source().load_state_dict(state)


def test_resume_when_the_episode_in_progress_outgrew_the_buffer():
    """130 steps into a 200-step episode with a 50-transition buffer: the replay rebuilds the
    simulator from all 130 actions but can only check the 50 observations still held."""
    reference = _source(capacity=50)
    expected = [reference.next() for _ in range(170)]
    first = _source(capacity=50)
    for _ in range(130):
        first.next()
    resumed = _source(capacity=50, seed=99)
    resumed.load_state_dict(first.state_dict())
    for want in expected[130:]:
        got = resumed.next()
        torch.testing.assert_close(got.obs, want.obs, rtol=0, atol=0)
        torch.testing.assert_close(got.action, want.action, rtol=0, atol=0)


def test_terminal_transitions_do_not_bootstrap():
    """InvertedPendulum-v5 terminates when the pole falls: those rows get discount 0 in the
    batches, the others gamma (a truncation at 1000 steps would bootstrap)."""
    pytest.importorskip("mujoco")
    env = gymnasium.make("InvertedPendulum-v5")
    space = env.action_space
    task = Task(
        num_actions=None, gamma=0.99, obs_dim=4, action_dim=1,
        action_low=tuple(space.low.tolist()), action_high=tuple(space.high.tolist()),
    )  # fmt: skip
    torch.manual_seed(0)
    source = ReplayBatches(
        BC(make_config("bc", features="mlp:8"), task),
        lambda: gymnasium.make("InvertedPendulum-v5"),
        capacity=500, start_steps=500, batch_size=500, seed=0, gamma=0.99,
        dtype=torch.float64, device=torch.device("cpu"),
    )  # fmt: skip
    for _ in range(200):
        batch = source.next()
    table = source.table()
    assert table["terminated"].sum() == len(source.returns) > 5  # random actions: short episodes
    done = torch.as_tensor(table["terminated"][batch.index.numpy()])
    assert torch.equal(batch.discount == 0, done)
    assert torch.all(batch.discount[~done] == 0.99)
