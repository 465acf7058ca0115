r"""Networks built from a feature spec: action values, state values, policy heads.

Every network maps a batch of observations (state indices on tabular tasks, float vectors on
vector tasks) to one output per action (:class:`ActionNet`, for :math:`Q(s,\cdot)` and for a
discrete policy's logits) or one output per state (:class:`StateNet`, for :math:`V(s)`).
A policy is a network plus a *head* that turns its outputs into a distribution: the discrete
learners use :class:`DiscreteHead`; continuous-action learners (MuJoCo) swap in a Gaussian head and
change nothing else.

Initialization. The linear kinds start at zero (Q = 0, uniform policy), as exactrl's exact solvers
start; ``random-relu`` draws its frozen layers from the global torch generator (seeded by the
trainer) and zero-initializes its trained layer; ``mlp`` uses torch's default initialization.
"""

from __future__ import annotations

import dataclasses

import numpy as np
import torch
from torch import nn

from function_approx.features import Features, FeatureSpec, parse_features

__all__ = ["ActionNet", "DiscreteHead", "StateNet", "Task", "build_action_net", "build_state_net"]


@dataclasses.dataclass(frozen=True)
class Task:
    """What a learner's networks need to know about the task.

    Attributes
    ----------
    num_actions : int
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
    """

    num_actions: int
    gamma: float
    num_states: int | None = None
    obs_dim: int | None = None
    features: Features | None = None
    online: bool = False
    obs_scale: tuple[float, ...] | None = None

    @property
    def tabular(self) -> bool:
        return self.num_states is not None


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
    """Encoder, hidden ReLU layers (frozen for ``random-relu``), and a trained linear output."""

    def __init__(self, spec: FeatureSpec, task: Task, out: int | None) -> None:
        super().__init__()
        self.squeeze = out is None
        encoder, width = _encoder(task)
        layers: list[nn.Module] = [encoder]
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

    def features(self, obs: torch.Tensor) -> torch.Tensor:
        """The input of the last layer (the CQL paper's effective-rank diagnostic reads it)."""
        return self.body(obs)

    def forward(self, obs: torch.Tensor) -> torch.Tensor:
        out = self.out(self.body(obs))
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
    r"""A categorical policy from logits: :math:`\pi(a\mid s) = \operatorname{softmax}(\ell(s))_a`.

    The continuous learners of the next issue replace this head (a Gaussian over actions); the
    learners call only these methods.
    """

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
