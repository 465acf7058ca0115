r"""What every learner shares: optimizers with their schedules, target copies, the policy head.

A learner subclasses :class:`Learner`, builds its networks in ``__init__`` (with
:meth:`Learner.optimize` for each trained group, :meth:`Learner.target` for each Polyak copy) and
writes :meth:`Learner.update`: the losses of one batch and the gradient steps they take. Batches,
the loop, evaluation, logging, timing and checkpoints are the trainer's
(:mod:`function_approx.trainer`).

Everything a resume needs is in :meth:`Learner.state_dict`: the networks and targets (as an
``nn.Module``), and the optimizers' and schedulers' states.
"""

from __future__ import annotations

import copy
from typing import TYPE_CHECKING, Any, ClassVar

import numpy as np
import torch
from torch import nn

from function_approx.config import TrainConfig
from function_approx.networks import Task, make_head

if TYPE_CHECKING:
    from collections.abc import Iterable

    from exactrl.mdp import TabularMDP
    from function_approx.data import Batch

__all__ = ["Learner", "expectile_loss"]


def expectile_loss(u: torch.Tensor, tau: float) -> torch.Tensor:
    r""":math:`L_2^\tau(u) = |\tau - \mathbb 1\{u < 0\}|\,u^2`, elementwise."""
    return torch.where(u < 0, 1.0 - tau, tau) * u.square()


class Learner(nn.Module):
    """Base class of the learners (module docstring).

    Attributes
    ----------
    config : TrainConfig
        The learner's config (a subclass with its objective's parameters).
    task : Task
        Sizes, discount, features.
    head : DiscreteHead, GaussianHead or DeterministicHead
        The policy head (:func:`function_approx.networks.make_head`: discrete on a finite action
        set, ``config.actor`` on a box); it builds the critic and the policy networks and reads
        them, so a learner written with it runs on both kinds of action.
    """

    name: ClassVar[str] = ""
    config_class: ClassVar[type[TrainConfig]] = TrainConfig
    #: What it trains on: "dataset" (offline) or "transitions" (i.i.d. from an occupancy measure).
    data: ClassVar[str] = "dataset"
    #: Whether the learner is written for a box of actions too (through ``head`` only).
    box_actions: ClassVar[bool] = False

    def __init__(self, config: TrainConfig, task: Task) -> None:
        super().__init__()
        self.config = config
        self.task = task
        if task.continuous and not self.box_actions:
            import function_approx
            from exactrl.errors import InvalidInputError

            fa = function_approx
            box = [n for n in fa.LEARNERS if fa.learner_class(n).box_actions]
            raise InvalidInputError(
                f"{self.name} needs a finite action set; on a box of actions use one of "
                f"{', '.join(box)}"
            )
        self.head = make_head(task, config.actor)
        self._optimizers: dict[str, torch.optim.Optimizer] = {}
        self._schedulers: dict[str, torch.optim.lr_scheduler.LRScheduler] = {}
        self._targets: list[tuple[nn.Module, nn.Module]] = []

    # ------------------------------------------------------------------ what a learner writes

    def update(self, batch: Batch, step: int) -> dict[str, torch.Tensor]:
        """One step on ``batch``: losses -> gradient steps. Returns the losses to log (tensors;
        the trainer converts them only on log steps)."""
        raise NotImplementedError

    def q_values(self, obs: torch.Tensor) -> torch.Tensor:
        """``(B, A)``: the table the cross-check compares (Q for value learners)."""
        raise NotImplementedError

    def q_at(self, obs: torch.Tensor, action: torch.Tensor) -> torch.Tensor:
        """``(B,)``: :math:`Q(s_n, a_n)` of :meth:`q_values` (on a box of actions,
        ``q_values(obs, action)`` itself)."""
        return self.head.q_at(self.q_values, obs, action)

    def policy_logits(self, obs: torch.Tensor) -> torch.Tensor:
        """``(B, A)`` logits of the policy the learner extracts (default: greedy in
        :meth:`q_values`, ties to the lowest action, as :func:`exactrl.dp.greedy_policy`)."""
        q = self.q_values(obs)
        best = torch.nn.functional.one_hot(q.argmax(dim=-1), q.shape[-1]).bool()
        return torch.where(best, 0.0, -torch.inf).to(q.dtype)

    def next_iteration(self) -> None:
        """Iterated learners (REPS, Q-REPS online): make the current policy the reference of the
        next iteration. The others have no iterations and refuse online data."""
        from exactrl.errors import InvalidInputError

        raise InvalidInputError(f"{self.name} is an offline learner; it does not train online")

    # ------------------------------------------------------------------ helpers for learners

    @property
    def dtype(self) -> torch.dtype:
        return torch.float64 if self.config.dtype == "float64" else torch.float32

    @property
    def device(self) -> torch.device:
        return torch.device(self.config.device)

    @property
    def schedule_steps(self) -> int:
        """The length of a learning-rate schedule: the whole run, or one iteration online
        (``config.iteration_steps``, restarted by :meth:`next_iteration`)."""
        return self.config.iteration_steps if self.task.online else self.config.steps

    def place(self, module: nn.Module) -> nn.Module:
        """``module`` on the config's device, in its float dtype (call before :meth:`optimize`)."""
        return module.to(device=self.device, dtype=self.dtype)

    def optimize(
        self, name: str, parameters: Iterable[nn.Parameter], lr: float | None = None
    ) -> torch.optim.Optimizer:
        """Register an optimizer (and the config's learning-rate schedule) for ``parameters``,
        at learning rate ``lr`` (None: ``config.lr``)."""
        parameters = [p for p in parameters if p.requires_grad]
        config = self.config
        lr = config.lr if lr is None else lr
        if config.optimizer == "adam":
            # fused: one kernel for all tensors instead of ~10 ops per tensor (CPU and CUDA; the
            # same update up to roundoff; bench/function_approx_results.md: 1.15x IQL steps/s).
            optimizer = torch.optim.Adam(parameters, lr=lr, fused=True)
        else:
            optimizer = torch.optim.SGD(parameters, lr=lr)
        self._optimizers[name] = optimizer
        if config.lr_schedule == "cosine":
            self._schedulers[name] = torch.optim.lr_scheduler.CosineAnnealingLR(
                optimizer, T_max=self.schedule_steps
            )
        return optimizer

    def minimize(self, name: str, loss: torch.Tensor) -> None:
        """One gradient step of optimizer ``name`` on ``loss``."""
        optimizer = self._optimizers[name]
        optimizer.zero_grad(set_to_none=True)
        loss.backward()
        optimizer.step()

    def target(self, net: nn.Module) -> nn.Module:
        """A frozen copy of ``net`` that :meth:`end_step` moves toward it at rate ``polyak``."""
        copied = copy.deepcopy(net).requires_grad_(False)
        self._targets.append((copied, net))
        return copied

    # ------------------------------------------------------------------ the trainer's side

    @torch.no_grad()
    def end_step(self) -> None:
        """After :meth:`update`: advance the schedules, move the targets."""
        for scheduler in self._schedulers.values():
            scheduler.step()
        rate = self.config.polyak
        for target, net in self._targets:
            for t, p in zip(target.parameters(), net.parameters(), strict=True):
                if rate == 1.0:
                    t.copy_(p)
                else:
                    t.lerp_(p, rate)

    def training_state(self) -> dict[str, Any]:
        """Networks, targets, optimizers and schedulers: all a bit-identical resume needs."""
        return {
            "modules": self.state_dict(),
            "optimizers": {k: v.state_dict() for k, v in self._optimizers.items()},
            "schedulers": {k: v.state_dict() for k, v in self._schedulers.items()},
        }

    def load_training_state(self, state: dict[str, Any]) -> None:
        self.load_state_dict(state["modules"])
        for k, v in state["optimizers"].items():
            self._optimizers[k].load_state_dict(v)
        for k, v in state["schedulers"].items():
            self._schedulers[k].load_state_dict(v)

    def _table_obs(self, S: int) -> torch.Tensor:
        return torch.arange(S, device=self.device)

    @torch.no_grad()
    def q_table(self, mdp: TabularMDP) -> np.ndarray:
        """The (S, A) float64 table of :meth:`q_values` over the states of a tabular ``mdp``."""
        return self.q_values(self._table_obs(mdp.num_states)).double().cpu().numpy()

    @torch.no_grad()
    def policy_table(self, mdp: TabularMDP) -> np.ndarray:
        """The (S, A) float64 policy the learner extracts, on a tabular ``mdp``."""
        logits = self.policy_logits(self._table_obs(mdp.num_states)).double()
        return self.head.probs(logits).cpu().numpy()

    @torch.no_grad()
    def act(self, obs: torch.Tensor, generator: torch.Generator | None = None) -> torch.Tensor:
        """Actions of the extracted policy: sampled with ``generator``, the mode without."""
        logits = self.policy_logits(obs)
        return self.head.mode(logits) if generator is None else self.head.sample(logits, generator)
