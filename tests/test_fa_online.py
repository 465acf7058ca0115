"""Online REPS/Q-REPS on CartPole (function_approx.data.OnlineBatches): an interrupted run resumes
bit-identically, and the observation scaling of the features (TrainConfig.obs_scale)."""

from __future__ import annotations

import numpy as np
import pytest
import torch

import function_approx as fa
from exactrl.errors import InvalidInputError
from function_approx import gym_tasks
from function_approx.networks import Task, build_action_net
from function_approx.trainer import CHECKPOINT

torch.set_num_threads(1)


def _online(algo: str, out, **values):
    config = dict(
        steps=75,
        iteration_steps=25,
        iteration_episodes=2,
        features="random-relu:16x2",
        obs_scale=gym_tasks.OBS_SCALE,
        checkpoint_every=10,
        log_every=5,
        eval_every=25,
        eval_episodes=1,
        seed=3,
    )
    config.update(values)
    return fa.create(fa.make_config(algo, **config), "cartpole", out=out)


@pytest.mark.parametrize(
    ("algo", "values"),
    [("qreps", dict(sampler="br", eta=4.8, alpha=4.8, lr=0.02)), ("reps", dict(eta=5.0))],
)
def test_online_run_killed_mid_iteration_resumes_bit_identical(tmp_path, algo, values):
    """Killed at step 37 (iteration 1 of 0-2, 7 steps after the checkpoint at 30 are lost) and
    resumed from that checkpoint: the same episodes are collected (the numpy generator, the table
    of the iteration in progress and the returns are in the checkpoint), and the networks, the
    optimizers and the learning curve end equal to an uninterrupted run's."""
    whole = _online(algo, tmp_path / "whole", **values)
    whole.prepare()
    whole.fit()

    cut = _online(algo, tmp_path / "cut", **values)
    cut.prepare()
    cut.fit(stop=lambda step: step == 37)
    torch.manual_seed(12345)  # a resumed process starts from another global RNG state
    resumed = _online(algo, tmp_path / "cut", **values)
    resumed.prepare(resume=True)
    assert resumed.step == 30 and resumed.source.count == 30  # mid-iteration 1 (steps 25-49)
    resumed.fit()

    assert len(whole.source.returns) == 6  # 3 iterations x 2 episodes
    assert resumed.source.returns == whole.source.returns
    a = torch.load(tmp_path / "whole" / CHECKPOINT, weights_only=False)
    b = torch.load(tmp_path / "cut" / CHECKPOINT, weights_only=False)
    for name, tensor in a["learner"]["modules"].items():
        assert torch.equal(tensor, b["learner"]["modules"][name]), name
    for name, state in a["learner"]["optimizers"].items():
        moments = state["state"][0]["exp_avg"]
        assert torch.equal(moments, b["learner"]["optimizers"][name]["state"][0]["exp_avg"])
    obs = torch.as_tensor(np.asarray(whole.source.table.obs), dtype=torch.float32)
    with torch.no_grad():
        assert torch.equal(whole.learner.policy_logits(obs), resumed.learner.policy_logits(obs))


def test_obs_scale_divides_the_observations_before_the_features():
    """A network on obs / scale == the same network with its first layer's columns divided by
    scale (up to float32 rounding), and it differs from the raw one."""
    obs = torch.as_tensor(
        gym_tasks.collect_episodes(lambda o: 0, 1, np.random.default_rng(0)).obs.copy()
    )
    task = Task(num_actions=2, gamma=0.99, obs_dim=4)
    scaled_task = Task(num_actions=2, gamma=0.99, obs_dim=4, obs_scale=gym_tasks.OBS_SCALE)
    torch.manual_seed(0)
    raw = build_action_net("random-relu:16x2", task)
    torch.manual_seed(0)
    scaled = build_action_net("random-relu:16x2", scaled_task)
    with torch.no_grad():
        first = raw.net.body[1]
        assert torch.equal(first.weight, scaled.net.body[1].weight)
        f_scaled = scaled.net.features(obs)
        f_raw = raw.net.features(obs)
        first.weight.div_(torch.tensor(gym_tasks.OBS_SCALE))
        f_by_weights = raw.net.features(obs)
    assert torch.allclose(f_scaled, f_by_weights, rtol=1e-5, atol=1e-6)
    assert not torch.allclose(f_scaled, f_raw, rtol=1e-2, atol=1e-3)


@pytest.mark.parametrize(
    ("values", "env", "match"),
    [
        (dict(obs_scale=(1.0, 0.0, 1.0, 1.0)), "cartpole", "obs_scale must hold positive finite"),
        (dict(obs_scale="0.5"), "cartpole", "obs_scale must be a sequence of positive numbers"),
        (dict(obs_scale=(1.0, 1.0)), "cartpole", r"one number per observation coordinate \(4"),
        (dict(obs_scale=(1.0,)), "nchain", "obs_scale scales vector observations; nchain is"),
    ],
)
def test_bad_obs_scale_is_one_clear_line(values, env, match):
    with pytest.raises(InvalidInputError, match=match):
        fa.create(fa.make_config("qreps", features="random-relu:8x1", **values), env)
