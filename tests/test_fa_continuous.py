"""The continuous-action side of function_approx: the policy heads on a box of actions against
torch.distributions, and IQL, EIQL and BC on a one-step task whose answers have closed forms.

The task (``_bandit``): s ~ U(-1, 1), the behaviour acts a = s + 0.5 + 0.3 ε (biased: the best
action is a = s), the reward is r = -(a - s)^2 and every transition ends the episode (d = 0). So
Q(s, a) = -(a - s)^2 exactly, V is the τ-expectile of the data's rewards (computed here by root
finding, independently of the learner), and AWR's Gaussian fit to the weights
exp(β(Q - V)) is the weighted mean and variance of the data's a - s (computed from the data).
"""

from __future__ import annotations

import numpy as np
import pytest
import torch
from scipy import optimize

from exactrl.errors import InvalidInputError
from function_approx import make_config
from function_approx.data import TransitionTable, make_source
from function_approx.learners.bc import BC
from function_approx.learners.eiql import EIQL
from function_approx.learners.iql import IQL
from function_approx.learners.qreps import QREPS
from function_approx.networks import DeterministicHead, GaussianHead, Task, make_head

BOX = Task(
    num_actions=None,
    gamma=0.9,
    obs_dim=3,
    action_dim=2,
    action_low=(-1.0, -2.0),
    action_high=(1.0, 3.0),
)


def _outputs(B: int = 7, seed: int = 0) -> tuple[torch.Tensor, torch.Tensor]:
    g = torch.Generator().manual_seed(seed)
    mean = torch.randn(B, 2, generator=g, dtype=torch.float64)
    log_std = 0.5 * torch.randn(B, 2, generator=g, dtype=torch.float64)
    return torch.cat([mean, log_std], dim=-1), g


def test_gaussian_log_prob_is_torch_normal():
    head = GaussianHead(BOX)
    out, g = _outputs()
    action = torch.randn(7, 2, generator=g, dtype=torch.float64)
    mean, log_std = out.split(2, dim=-1)
    expected = torch.distributions.Normal(mean, log_std.exp()).log_prob(action).sum(-1)
    torch.testing.assert_close(head.log_prob(out, action), expected)


def test_tanh_gaussian_log_prob_is_the_transformed_distribution():
    head = GaussianHead(BOX, tanh=True)
    out, g = _outputs()
    mean, log_std = out.split(2, dim=-1)
    low, high = torch.tensor(BOX.action_low), torch.tensor(BOX.action_high)
    centre, half = ((low + high) / 2).double(), ((high - low) / 2).double()
    reference = torch.distributions.TransformedDistribution(
        torch.distributions.Normal(mean, log_std.exp()),
        [torch.distributions.TanhTransform(), torch.distributions.AffineTransform(centre, half)],
    )
    action = reference.sample(torch.Size([5]))  # (5, 7, 2) inside the box
    expected = reference.log_prob(action).sum(-1)
    got = head.log_prob(out.expand(5, -1, -1), action)
    # float64 atanh of a tanh: agreement to ~1e-9, not roundoff (the box edge clamp is 1e-6 away)
    torch.testing.assert_close(got, expected, rtol=1e-7, atol=1e-7)
    a, log_p = head.rsample(out, g, n=4)
    assert a.shape == (4, 7, 2) and log_p.shape == (4, 7)
    assert bool(((a > low) & (a < high)).all())
    torch.testing.assert_close(log_p, head.log_prob(out.expand(4, -1, -1), a), rtol=1e-6, atol=1e-6)


def test_gaussian_rsample_is_differentiable_and_mode_is_clipped():
    head = GaussianHead(BOX)
    out, g = _outputs()
    out.requires_grad_(True)
    a, log_p = head.rsample(out, g)
    (a.sum() + log_p.sum()).backward()
    assert out.grad is not None and bool(out.grad.abs().sum() > 0)
    far = torch.tensor([[5.0, -9.0, 0.0, 0.0]], dtype=torch.float64)
    assert head.mode(far).tolist() == [[1.0, -2.0]]


def test_deterministic_head_is_least_squares():
    head = DeterministicHead(BOX)
    mu = torch.tensor([[0.5, 4.0]])
    action = torch.tensor([[0.0, 1.0]])
    assert head.log_prob(mu, action).tolist() == [-0.5 * (0.25 + 9.0)]
    assert head.mode(mu).tolist() == [[0.5, 3.0]]  # clipped into the box


def test_heads_and_learners_refuse_what_they_cannot_do():
    assert not make_head(Task(num_actions=2, gamma=0.9, obs_dim=3)).continuous
    with pytest.raises(InvalidInputError, match="actor must be one of"):
        make_head(BOX, "beta")
    with pytest.raises(InvalidInputError, match="actor must be one of"):
        make_config("iql", actor="beta")
    with pytest.raises(InvalidInputError, match="needs a finite action set"):
        QREPS(make_config("qreps", features="mlp:8"), BOX)
    with pytest.raises(InvalidInputError, match="needs mlp"):
        IQL(make_config("iql", features="onehot"), BOX)


# ------------------------------------------------------------------ the one-step task

SIGMA, SHIFT, N = 0.3, 0.5, 512


def _bandit(seed: int = 0) -> TransitionTable:
    rng = np.random.default_rng(seed)
    s = rng.uniform(-1, 1, size=(N, 1)).astype(np.float32)
    a = (s + SHIFT + SIGMA * rng.standard_normal((N, 1))).astype(np.float32)
    r = -((a - s) ** 2)[:, 0].astype(np.float64)
    return TransitionTable(
        obs=s,
        action=a,
        reward=r,
        next_obs=s,
        discount=np.zeros(N),
        init_obs=s[:1],
        init_weight=np.ones(1),
        tabular=False,
    )


TASK = Task(
    num_actions=None, gamma=0.9, obs_dim=1, action_dim=1, action_low=(-3.0,), action_high=(3.0,)
)
GRID = torch.linspace(-0.9, 0.9, 19)[:, None]


def _train(cls, steps: int = 1000, **fields):
    torch.manual_seed(0)
    cfg = make_config(cls.name, features="mlp:32,32", lr=3e-3, steps=steps, **fields)
    learner = cls(cfg, TASK)
    source = make_source(_bandit(), None, 0, torch.float32, torch.device("cpu"))
    for step in range(steps):
        learner.update(source.next(), step)
        learner.end_step()
    return learner


def _expectile(y: np.ndarray, tau: float) -> float:
    """The τ-expectile of the sample ``y``: the root of mean(|τ - 1{y < v}| (y - v))."""
    return optimize.brentq(
        lambda v: float(np.mean(np.where(y >= v, tau, 1.0 - tau) * (y - v))), -5.0, 0.0
    )


def _awr_fit(beta: float) -> tuple[float, float]:
    """The weighted mean and std of the data's a - s with the weights exp(β Q) = exp(-β (a-s)^2)
    (V is a constant per state here): the maximizer of AWR's weighted Gaussian likelihood."""
    table = _bandit()
    x = (table.action - table.obs)[:, 0].astype(np.float64)
    w = np.exp(-beta * x**2)
    mean = float((w * x).sum() / w.sum())
    return mean, float(np.sqrt((w * (x - mean) ** 2).sum() / w.sum()))


@pytest.mark.parametrize("tau", [0.5, 0.9])
def test_iql_on_a_box_reaches_the_closed_form(tau):
    learner = _train(IQL, tau=tau, beta=3.0)
    with torch.no_grad():
        v = learner.v(GRID).double()
        q = learner.q_at(GRID, GRID + SHIFT).double()
        mean, log_std = learner.pi(GRID).double().split(1, dim=-1)
    # V: the τ-expectile of the data's rewards (V(s) is a constant in the population; the net
    # regresses it over s from one sample per state). Measured: within 1e-3 of it at both τ
    # (-0.3067 vs -0.3076 at 0.5; -0.1234 vs -0.1230 at 0.9), and 0.5 vs 0.9 differ by 0.18.
    assert abs(float(v.mean()) - _expectile(_bandit().reward, tau)) < 5e-3
    assert float((q + SHIFT**2).abs().max()) < 0.02  # Q(s, s + 0.5) = -0.25; measured 0.006
    offset, std = _awr_fit(3.0)
    # AWR's fit (measured: offset within 0.002, std within 0.01 of the data's weighted moments)
    assert abs(float((mean - GRID).mean()) - offset) < 0.01
    assert abs(float(log_std.exp().mean()) - std) < 0.02


def test_bc_on_a_box_fits_the_behaviour():
    learner = _train(BC)
    with torch.no_grad():
        mean, log_std = learner.pi(GRID).double().split(1, dim=-1)
    table = _bandit()
    x = (table.action - table.obs)[:, 0]
    assert abs(float((mean - GRID).mean()) - float(x.mean())) < 0.01
    assert abs(float(log_std.exp().mean()) - float(x.std())) < 0.02


def test_eiql_on_a_box_uses_the_actor_for_the_out_of_sample_term():
    # p = 1: V regresses on Q(s, mode of the AWR actor) only; the actor's mode is s + offset, so
    # V -> -offset^2 (the 0.5-expectile of a constant), far from the in-sample expectile.
    learner = _train(EIQL, p=1.0, tau=0.5, beta=3.0)
    offset, _ = _awr_fit(3.0)
    with torch.no_grad():
        v = learner.v(GRID).double()
    assert abs(float(v.mean()) + offset**2) < 0.02
    assert abs(float(v.mean()) - _expectile(_bandit().reward, 0.5)) > 0.1
    actor = learner.policy_logits(GRID)
    assert actor.shape == (19, 2)
