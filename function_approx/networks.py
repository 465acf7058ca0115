r"""Networks built from a feature spec: action values, state values, policy heads.

Every network maps a batch of observations (state indices on tabular tasks, float vectors on
vector tasks) to one output per action (:class:`ActionNet`, for :math:`Q(s,\cdot)` and for a
discrete policy's logits) or one output per state (:class:`StateNet`, for :math:`V(s)`).
A policy is a network plus a *head* that turns its outputs into a distribution, and the head also
says how a critic reads an action. :func:`make_head` picks it from the task: :class:`DiscreteHead`
on finite action sets (the critic has one output per action, :math:`Q(s,\cdot)`, and an action
picks one), :class:`GaussianHead` (plain or tanh-squashed) or :class:`DeterministicHead` on a box of
actions (the critic :class:`PairNet` takes the action as an input, :math:`Q(s, a)`). A learner
builds its networks with ``head.critic(...)``/``head.policy(...)`` and reads them with
``head.q_at``, ``head.log_prob``, ``head.sample``; that is all that differs between the discrete
and the continuous version of a learner.

Initialization. The linear kinds start at zero (Q = 0, uniform policy), as exactrl's exact solvers
start; ``random-relu`` draws its frozen layers from the global torch generator (seeded by the
trainer) and zero-initializes its trained layer; ``mlp`` uses torch's default initialization.
"""

from __future__ import annotations

import dataclasses
import math
from collections.abc import Callable

import numpy as np
import torch
from torch import nn

from function_approx.features import Features, FeatureSpec, parse_features

__all__ = [
    "ActionNet",
    "DeterministicHead",
    "DiscreteHead",
    "GaussianHead",
    "PairNet",
    "StateNet",
    "Task",
    "build_action_net",
    "build_state_net",
    "make_head",
]


@dataclasses.dataclass(frozen=True)
class Task:
    """What a learner's networks need to know about the task.

    Attributes
    ----------
    num_actions : int or None
        The size of a finite action set; None on a box of actions (``action_dim``).
    gamma : float
    num_states : int or None
        Tabular tasks: observations are state indices in ``[0, num_states)``.
    obs_dim : int or None
        Vector tasks: observations are float vectors of this length.
    features : Features or None
        The fixed features of the linear kinds ``coarse`` and ``linear``.
    online : bool
        The learner trains online, one iteration of ``iteration_steps`` steps per batch of fresh
        episodes (:class:`function_approx.data.OnlineBatches`).
    obs_scale : tuple of float or None
        Vector tasks: the networks see ``obs / obs_scale`` (``TrainConfig.obs_scale``).
    action_dim : int or None
        Continuous tasks: actions are float vectors of this length, in the box
        ``[action_low, action_high]``.
    action_low, action_high : tuple of float or None
        The box's bounds, one per action coordinate.
    """

    num_actions: int | None
    gamma: float
    num_states: int | None = None
    obs_dim: int | None = None
    features: Features | None = None
    online: bool = False
    obs_scale: tuple[float, ...] | None = None
    action_dim: int | None = None
    action_low: tuple[float, ...] | None = None
    action_high: tuple[float, ...] | None = None

    @property
    def tabular(self) -> bool:
        return self.num_states is not None

    @property
    def continuous(self) -> bool:
        """Actions are vectors in a box (``action_dim``), not indices."""
        return self.action_dim is not None


def _check_tabular(spec: FeatureSpec, task: Task) -> None:
    from exactrl.errors import InvalidInputError

    if spec.is_linear and not task.tabular:
        raise InvalidInputError(
            f"--features {spec}: linear features need a tabular task; use random-relu:200x2 or "
            f"mlp:256,256 on vector observations"
        )


def _encoder(task: Task) -> tuple[nn.Module, int]:
    """State index -> one-hot on tabular tasks; the observation itself on vector tasks."""
    if task.tabular:
        return _OneHot(task.num_states), task.num_states
    if task.obs_scale is not None:
        return _Scale(task.obs_scale), task.obs_dim
    return nn.Identity(), task.obs_dim


class _Scale(nn.Module):
    """``obs / scale`` per coordinate (``TrainConfig.obs_scale``): the input normalization."""

    def __init__(self, scale: tuple[float, ...]) -> None:
        super().__init__()
        self.register_buffer("scale", torch.tensor(scale), persistent=False)

    def forward(self, obs: torch.Tensor) -> torch.Tensor:
        return obs / self.scale


class _OneHot(nn.Module):
    def __init__(self, n: int) -> None:
        super().__init__()
        self.n = n
        self.register_buffer("eye", torch.eye(n), persistent=False)

    def forward(self, obs: torch.Tensor) -> torch.Tensor:
        return self.eye[obs]


class _Table(nn.Module):
    """A table ``(S, out)``, zero-initialized: the tabular (one-hot) parametrization."""

    def __init__(self, S: int, out: int | None) -> None:
        super().__init__()
        self.squeeze = out is None
        self.weight = nn.Parameter(torch.zeros(S, 1 if out is None else out))

    def forward(self, obs: torch.Tensor) -> torch.Tensor:
        out = self.weight[obs]
        return out.squeeze(-1) if self.squeeze else out


class _Linear(nn.Module):
    r"""Fixed features times trained weights: :math:`\phi(s,\cdot)\theta` or
    :math:`\psi(s)^\top\theta`, :math:`\theta` zero-initialized."""

    def __init__(self, features: np.ndarray) -> None:
        super().__init__()
        # float64 until Learner.place casts it to the learner's dtype
        self.register_buffer("features", torch.as_tensor(features, dtype=torch.float64))
        self.theta = nn.Parameter(torch.zeros(features.shape[-1]))

    def forward(self, obs: torch.Tensor) -> torch.Tensor:
        return self.features[obs] @ self.theta


class _Deep(nn.Module):
    """Encoder, hidden ReLU layers (frozen for ``random-relu``), and a trained linear output.

    ``extra`` input coordinates (a continuous action) are appended to the encoded observation."""

    def __init__(self, spec: FeatureSpec, task: Task, out: int | None, extra: int = 0) -> None:
        super().__init__()
        self.squeeze = out is None
        encoder, width = _encoder(task)
        width += extra
        layers: list[nn.Module] = [encoder]  # body[0]; an action joins its output
        for hidden in spec.widths:
            layers += [nn.Linear(width, hidden), nn.ReLU()]
            width = hidden
        self.body = nn.Sequential(*layers)
        self.frozen = spec.kind == "random-relu"
        if self.frozen:
            self.body.requires_grad_(False)
        self.out = nn.Linear(width, 1 if out is None else out)
        if self.frozen:
            nn.init.zeros_(self.out.weight)
            nn.init.zeros_(self.out.bias)

    def features(self, obs: torch.Tensor, action: torch.Tensor | None = None) -> torch.Tensor:
        """The input of the last layer (the CQL paper's effective-rank diagnostic reads it)."""
        x = self.body[0](obs)
        if action is not None:
            x = torch.cat([x, action], dim=-1)
        return self.body[1:](x)

    def forward(self, obs: torch.Tensor, action: torch.Tensor | None = None) -> torch.Tensor:
        out = self.out(self.features(obs, action))
        return out.squeeze(-1) if self.squeeze else out


class _Net(nn.Module):
    def __init__(self, net: nn.Module, spec: FeatureSpec) -> None:
        super().__init__()
        self.net = net
        self.spec = spec

    def forward(self, obs: torch.Tensor) -> torch.Tensor:
        return self.net(obs)


class ActionNet(_Net):
    """``obs -> (B, A)``: Q-values or a discrete policy's logits."""


class StateNet(_Net):
    """``obs -> (B,)``: state values."""


class PairNet(_Net):
    """``(obs, action) -> (B,)``: :math:`Q(s, a)` with the action an input (continuous tasks).

    Any leading batch shape: ``obs`` (..., obs_dim) and ``action`` (..., action_dim) give (...,),
    so a learner scores K sampled actions per state in one forward pass."""

    def forward(self, obs: torch.Tensor, action: torch.Tensor) -> torch.Tensor:
        return self.net(obs, action)


def _missing(task: Task, what: str):
    from exactrl.errors import InvalidInputError

    return InvalidInputError(
        f"these features need {what} (Features(phi=..., psi=...)); the task has none"
    )


def build_action_net(spec: str | FeatureSpec, task: Task) -> ActionNet:
    """A network with one output per action, for the feature spec (module docstring)."""
    spec = parse_features(spec)
    _check_tabular(spec, task)
    if spec.kind == "onehot":
        return ActionNet(_Table(task.num_states, task.num_actions), spec)
    if spec.kind in ("coarse", "linear"):
        if task.features is None or task.features.phi is None:
            raise _missing(task, "state-action features phi")
        return ActionNet(_Linear(task.features.phi), spec)
    return ActionNet(_Deep(spec, task, task.num_actions), spec)


def _check_deep(spec: FeatureSpec, what: str) -> None:
    from exactrl.errors import InvalidInputError

    if spec.kind not in ("mlp", "random-relu"):
        raise InvalidInputError(
            f"--features {spec}: a {what} on a box of actions needs mlp:W1,W2,... or "
            f"random-relu:WxL features"
        )


def build_pair_net(spec: str | FeatureSpec, task: Task) -> PairNet:
    """:math:`Q(s, a)` for a continuous task: the features' MLP on ``[obs / scale, action]``."""
    spec = parse_features(spec)
    _check_deep(spec, "critic")
    return PairNet(_Deep(spec, task, None, extra=task.action_dim), spec)


def build_state_net(spec: str | FeatureSpec, task: Task) -> StateNet:
    """A network with one output per state, for the feature spec (module docstring)."""
    spec = parse_features(spec)
    _check_tabular(spec, task)
    if spec.kind == "onehot":
        return StateNet(_Table(task.num_states, None), spec)
    if spec.kind in ("coarse", "linear"):
        if task.features is None or task.features.psi is None:
            raise _missing(task, "state features psi")
        return StateNet(_Linear(task.features.psi), spec)
    return StateNet(_Deep(spec, task, None), spec)


class DiscreteHead:
    r"""A categorical policy from logits: :math:`\pi(a\mid s) = \operatorname{softmax}(\ell(s))_a`;
    the critic has one output per action and an action (an int64 index) picks one."""

    continuous: bool = False

    @staticmethod
    def critic(spec: str | FeatureSpec, task: Task) -> ActionNet:
        r""":math:`Q(s,\cdot)`, (B, A)."""
        return build_action_net(spec, task)

    @staticmethod
    def policy(spec: str | FeatureSpec, task: Task) -> ActionNet:
        """The policy's logits, (B, A)."""
        return build_action_net(spec, task)

    @staticmethod
    def q_at(
        critic: Callable[[torch.Tensor], torch.Tensor], obs: torch.Tensor, action: torch.Tensor
    ) -> torch.Tensor:
        """:math:`Q(s_n, a_n)`, (B,), of a critic (a network or any ``obs -> (B, A)``)."""
        return critic(obs).gather(-1, action.unsqueeze(-1)).squeeze(-1)

    @staticmethod
    def log_prob(logits: torch.Tensor, action: torch.Tensor) -> torch.Tensor:
        return torch.log_softmax(logits, dim=-1).gather(-1, action.unsqueeze(-1)).squeeze(-1)

    @staticmethod
    def probs(logits: torch.Tensor) -> torch.Tensor:
        return torch.softmax(logits, dim=-1)

    @staticmethod
    def sample(logits: torch.Tensor, generator: torch.Generator | None = None) -> torch.Tensor:
        probs = torch.softmax(logits, dim=-1)
        return torch.multinomial(probs, 1, generator=generator).squeeze(-1)

    @staticmethod
    def mode(logits: torch.Tensor) -> torch.Tensor:
        return logits.argmax(dim=-1)


#: Bounds of a Gaussian head's log standard deviation (as SAC, CQL and IQL implementations clip).
LOG_STD_MIN, LOG_STD_MAX = -5.0, 2.0


class _BoxHead:
    """What the heads on a box of actions share: the critic :math:`Q(s, a)`, the bounds."""

    continuous: bool = True

    def __init__(self, task: Task) -> None:
        self.action_dim = int(task.action_dim)
        self.low = torch.tensor(task.action_low, dtype=torch.float64)
        self.high = torch.tensor(task.action_high, dtype=torch.float64)

    def _bounds(self, like: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        return self.low.to(like), self.high.to(like)

    @staticmethod
    def critic(spec: str | FeatureSpec, task: Task) -> PairNet:
        """:math:`Q(s, a)`, (B,)."""
        return build_pair_net(spec, task)

    @staticmethod
    def q_at(
        critic: Callable[[torch.Tensor, torch.Tensor], torch.Tensor],
        obs: torch.Tensor,
        action: torch.Tensor,
    ) -> torch.Tensor:
        """:math:`Q(s_n, a_n)`, (B,)."""
        return critic(obs, action)

    def clip(self, action: torch.Tensor) -> torch.Tensor:
        low, high = self._bounds(action)
        return torch.maximum(torch.minimum(action, high), low)

    def probs(self, out: torch.Tensor) -> torch.Tensor:
        from exactrl.errors import InvalidInputError

        raise InvalidInputError("a policy over a box of actions has no table of probabilities")


class GaussianHead(_BoxHead):
    r"""A diagonal Gaussian :math:`\mathcal N(\mu(s), \operatorname{diag}\sigma(s)^2)`, the network
    giving :math:`(\mu, \log\sigma)` (``2 · action_dim`` outputs, :math:`\log\sigma` clipped to
    [:data:`LOG_STD_MIN`, :data:`LOG_STD_MAX`]); actions sent to the environment are clipped to the
    box. With ``tanh=True`` the action is :math:`a = c + h\tanh(u)`, :math:`u \sim \mathcal N`
    (:math:`c, h` the box's centre and half-width): SAC's and CQL's actor, whose log-density
    carries the change of variables :math:`-\sum_i \log(h_i(1 - \tanh^2 u_i))`.
    """

    def __init__(self, task: Task, tanh: bool = False) -> None:
        super().__init__(task)
        self.tanh = tanh

    def policy(self, spec: str | FeatureSpec, task: Task) -> ActionNet:
        spec = parse_features(spec)
        _check_deep(spec, "policy")
        return ActionNet(_Deep(spec, task, 2 * self.action_dim), spec)

    def _split(self, out: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        mean, log_std = out.split(self.action_dim, dim=-1)
        return mean, log_std.clamp(LOG_STD_MIN, LOG_STD_MAX)

    def _squash(self, u: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        r""":math:`a = c + h\tanh u` and :math:`\log|\det da/du|` (summed over coordinates)."""
        low, high = self._bounds(u)
        half = (high - low) / 2
        t = torch.tanh(u)
        # log(1 - tanh^2 u) = 2 (log 2 - u - softplus(-2u)), stable for large |u|
        log_1m_t2 = 2.0 * (math.log(2.0) - u - nn.functional.softplus(-2.0 * u))
        log_det = (torch.log(half) + log_1m_t2).sum(-1)
        return low + half * (t + 1.0), log_det

    def log_prob(self, out: torch.Tensor, action: torch.Tensor) -> torch.Tensor:
        r""":math:`\log\pi(a\mid s)`, (B,); with ``tanh`` the data's actions are pulled inside the
        open box by 1e-6 of its half-width before :math:`u = \operatorname{atanh}`."""
        mean, log_std = self._split(out)
        if self.tanh:
            low, high = self._bounds(action)
            half = (high - low) / 2
            t = ((action - low) / half - 1.0).clamp(-1.0 + 1e-6, 1.0 - 1e-6)
            u = torch.atanh(t)
            _, log_det = self._squash(u)
        else:
            u, log_det = action, 0.0
        z = (u - mean) / torch.exp(log_std)
        log_density = -0.5 * z.square() - log_std - 0.5 * math.log(2.0 * math.pi)
        return log_density.sum(-1) - log_det

    def rsample(
        self, out: torch.Tensor, generator: torch.Generator | None = None, n: int | None = None
    ) -> tuple[torch.Tensor, torch.Tensor]:
        r"""A reparametrized draw and its :math:`\log\pi`: ``(B, d)`` and ``(B,)``, or with ``n``
        draws per state ``(n, B, d)`` and ``(n, B)`` (differentiable in ``out``)."""
        mean, log_std = self._split(out)
        shape = mean.shape if n is None else (n, *mean.shape)
        eps = torch.randn(shape, generator=generator, dtype=mean.dtype, device=mean.device)
        u = mean + torch.exp(log_std) * eps
        log_density = (-0.5 * eps.square() - log_std - 0.5 * math.log(2.0 * math.pi)).sum(-1)
        if not self.tanh:
            return u, log_density
        action, log_det = self._squash(u)
        return action, log_density - log_det

    def sample(self, out: torch.Tensor, generator: torch.Generator | None = None) -> torch.Tensor:
        with torch.no_grad():
            return self.clip(self.rsample(out, generator)[0])

    def mode(self, out: torch.Tensor) -> torch.Tensor:
        mean, _ = self._split(out)
        return self._squash(mean)[0] if self.tanh else self.clip(mean)


class DeterministicHead(_BoxHead):
    r"""A deterministic actor :math:`a = \mu(s)` (IQL's MuJoCo option): its "log-likelihood" is
    :math:`-\frac12\lVert a - \mu(s)\rVert^2`, a unit-variance Gaussian's up to a constant, so
    weighted NLL (AWR, BC) becomes weighted least squares."""

    def policy(self, spec: str | FeatureSpec, task: Task) -> ActionNet:
        spec = parse_features(spec)
        _check_deep(spec, "policy")
        return ActionNet(_Deep(spec, task, self.action_dim), spec)

    @staticmethod
    def log_prob(out: torch.Tensor, action: torch.Tensor) -> torch.Tensor:
        return -0.5 * (action - out).square().sum(-1)

    def sample(self, out: torch.Tensor, generator: torch.Generator | None = None) -> torch.Tensor:
        return self.mode(out)

    def mode(self, out: torch.Tensor) -> torch.Tensor:
        return self.clip(out)


def make_head(
    task: Task, actor: str = "gaussian"
) -> DiscreteHead | GaussianHead | DeterministicHead:
    """The head of ``task``: :class:`DiscreteHead` on a finite action set, else the ``actor``
    (one of :data:`ACTORS`) on the box."""
    if not task.continuous:
        return DiscreteHead()
    if actor == "deterministic":
        return DeterministicHead(task)
    if actor in ("gaussian", "tanh-gaussian"):
        return GaussianHead(task, tanh=actor == "tanh-gaussian")
    from exactrl.errors import InvalidInputError
    from function_approx.config import ACTORS

    raise InvalidInputError(f"actor must be one of {', '.join(ACTORS)}; got {actor!r}")
