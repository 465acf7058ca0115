r"""Diagnostics of a critic: the conditioning of its objective and the rank of its features.

Two quantities of the CQL-analysis paper (``cql-value-optimization.txt`` §4.1-4.2, §5.2, Fig. 4
and 6), logged per evaluation by :func:`diagnostics_evaluator`:

**The condition number of the critic objective's Hessian.** For a critic loss
:math:`\ell(\theta)` (the batch's weighted loss with its targets held fixed) and its Hessian
:math:`H = \nabla^2_\theta \ell`,

.. math::

    \kappa = \frac{\lambda_{\max}(H)}{\lambda_{\min}(H)}

when :math:`\lambda_{\min} > 0`, and :math:`\kappa = \infty` otherwise (the objective is not
strongly convex in those parameters: a parameter the batch does not touch, or a non-convex
network); a :math:`\lambda_{\min}` below :math:`100\,\varepsilon\,|\lambda_{\max}|`
(:math:`\varepsilon` of the parameters' dtype) counts as 0, since the products cannot resolve it.
:math:`H` is never formed: :func:`hessian_vector_product` computes :math:`Hv` by double backward
(one extra backward pass per product), and :func:`lanczos` runs the Lanczos iteration on
it with full reorthogonalization. The extreme Ritz values :math:`\theta_1 \le \dots \le \theta_k`
of the tridiagonal :math:`T_k` lie inside the spectrum (Cauchy interlacing, :math:`\lambda_{\min}
\le \theta_1`, :math:`\theta_k \le \lambda_{\max}`) and each has an eigenvalue of :math:`H`
within its residual :math:`\beta_k |s_{k,i}|` (Parlett, *The Symmetric Eigenvalue Problem*,
Thm. 11.4.1), so for a positive definite :math:`H` the reported :math:`\theta_k/\theta_1` is a
lower bound of :math:`\kappa` that is exact once the residuals vanish (after at most
:math:`\dim\theta` steps, or at an invariant subspace). On a tabular critic (one-hot parameters)
the CQL(H) Hessian is block diagonal, one block :math:`d(s)\,[\alpha(\operatorname{diag}\sigma -
\sigma\sigma^\top) + \operatorname{diag}\hat\pi_b]` per state (Eq. 2; :mod:`exactrl.cql`), and
the tests check both the per-state κ (:func:`exactrl.cql.cql_hessian_condition`) and the whole
table's against these exact blocks.

**The effective rank of the last layer's features** (Kumar et al. 2021, "Implicit
Under-Parameterization", Def. 1): with the singular values :math:`\sigma_1 \ge \sigma_2 \ge \dots`
of the feature matrix :math:`\Phi` (batch × width, the input of the critic's last linear layer),

.. math::

    \operatorname{srank}_\delta(\Phi) = \min\Big\{k : \frac{\sum_{i \le k}\sigma_i}
    {\sum_i \sigma_i} \ge 1 - \delta\Big\}, \qquad \delta = 0.01.

Examples
--------
>>> import torch
>>> A = torch.tensor([[2.0, 0.0], [0.0, 0.5]], dtype=torch.float64)
>>> x = torch.zeros(2, dtype=torch.float64, requires_grad=True)
>>> spectrum = hessian_spectrum(lambda: 0.5 * x @ A @ x, [x])
>>> abs(spectrum.kappa - 4.0) < 1e-12
True
>>> effective_rank(torch.diag(torch.tensor([10.0, 1.0, 0.01])))
2
"""

from __future__ import annotations

import dataclasses
import math
from collections.abc import Callable, Sequence
from typing import Any

import numpy as np
import torch

from exactrl.errors import InvalidInputError

__all__ = [
    "HessianSpectrum",
    "LanczosResult",
    "critic_diagnostics",
    "diagnostics_evaluator",
    "effective_rank",
    "hessian_spectrum",
    "hessian_vector_product",
    "lanczos",
]

#: δ of srank_δ (Kumar et al. 2021 use 0.01).
SRANK_DELTA = 0.01
#: Lanczos steps at most (each is one Hessian-vector product).
LANCZOS_STEPS = 100
#: λmin <= NULL_RTOL * ε * |λmax| (ε of the parameters' dtype) counts as 0: κ = inf.
NULL_RTOL = 100.0
#: Stop when both extreme Ritz values have residual <= LANCZOS_RTOL * |Ritz value|.
LANCZOS_RTOL = 1e-6


@dataclasses.dataclass(frozen=True)
class LanczosResult:
    """The Ritz values of a Lanczos run and their residual bounds.

    Attributes
    ----------
    ritz : ndarray, shape (k,)
        Eigenvalues of the tridiagonal :math:`T_k`, ascending.
    residual : ndarray, shape (k,)
        :math:`\\beta_k |s_{k,i}|`: an eigenvalue of the operator lies within it of ``ritz[i]``
        (0 when the Krylov space became invariant).
    steps : int
        Operator applications.
    converged : bool
        Both extremes met the tolerance (or the space became invariant).
    """

    ritz: np.ndarray
    residual: np.ndarray
    steps: int
    converged: bool


def lanczos(
    matvec: Callable[[np.ndarray], np.ndarray],
    dim: int,
    *,
    steps: int = LANCZOS_STEPS,
    rtol: float = LANCZOS_RTOL,
    seed: int = 0,
) -> LanczosResult:
    r"""Extreme eigenvalues of a symmetric operator by Lanczos with full reorthogonalization.

    .. math::

        \beta_j q_{j+1} = A q_j - \alpha_j q_j - \beta_{j-1} q_{j-1},\qquad
        T_k = \operatorname{tridiag}(\beta, \alpha, \beta),

    each new vector orthogonalized twice against all previous ones (so no spurious copies of
    converged Ritz values appear). Stops after ``steps`` products, when the Krylov space is
    invariant (:math:`\beta_j \le 10^{-12}\|T\|`), or when the smallest and largest Ritz values
    both have residual :math:`\le` ``rtol`` times their size.

    Parameters
    ----------
    matvec : callable
        ``v (dim,) float64 -> A v (dim,)`` for a symmetric A.
    dim : int
        The dimension.
    steps : int
        At most this many products (capped at ``dim``).
    rtol : float
        Relative residual tolerance of the two extreme Ritz values.
    seed : int
        Seeds the random start vector (a local generator: no global RNG is touched).

    Returns
    -------
    LanczosResult

    Examples
    --------
    >>> A = np.diag([1.0, 2.0, 10.0])
    >>> result = lanczos(lambda v: A @ v, 3)
    >>> bool(np.allclose(result.ritz, [1.0, 2.0, 10.0]))
    True
    """
    if not isinstance(dim, int | np.integer) or dim < 1:
        raise InvalidInputError(f"lanczos: dim must be a positive integer; got {dim!r}")
    if not isinstance(steps, int | np.integer) or steps < 1:
        raise InvalidInputError(f"lanczos: steps must be a positive integer; got {steps!r}")
    if not rtol > 0:
        raise InvalidInputError(f"lanczos: rtol must be positive; got {rtol!r}")
    steps = min(int(steps), int(dim))
    rng = np.random.default_rng(seed)
    basis = np.empty((steps, dim))
    q = rng.standard_normal(dim)
    basis[0] = q / np.linalg.norm(q)
    alphas: list[float] = []
    betas: list[float] = []
    ritz = residual = np.zeros(0)
    converged = False
    for j in range(steps):
        w = np.asarray(matvec(basis[j]), dtype=np.float64).reshape(dim)
        if not np.all(np.isfinite(w)):
            raise InvalidInputError(
                "lanczos: the operator returned non-finite values; the loss or its Hessian is "
                "not finite at these parameters"
            )
        alphas.append(float(basis[j] @ w))
        for _ in range(2):  # "twice is enough" (Kahan-Parlett) against all previous vectors
            w -= basis[: j + 1].T @ (basis[: j + 1] @ w)
        beta = float(np.linalg.norm(w))
        T = np.diag(alphas) + np.diag(betas, 1) + np.diag(betas, -1)
        ritz, vectors = np.linalg.eigh(T)
        scale = max(float(np.abs(ritz).max()), np.finfo(float).tiny)
        invariant = beta <= 1e-12 * scale
        residual = (0.0 if invariant else beta) * np.abs(vectors[-1])
        ends = [0, -1]
        if invariant or np.all(residual[ends] <= rtol * np.abs(ritz[ends])):
            converged = True
            break
        if j + 1 < steps:
            basis[j + 1] = w / beta
            betas.append(beta)
    return LanczosResult(ritz, residual, len(alphas), converged)


def _parameters(params: Sequence[torch.Tensor]) -> list[torch.Tensor]:
    params = list(params)
    if not params or not all(isinstance(p, torch.Tensor) for p in params):
        raise InvalidInputError("hessian: params must be a non-empty sequence of tensors")
    bad = [i for i, p in enumerate(params) if not p.requires_grad]
    if bad:
        raise InvalidInputError(
            f"hessian: params[{bad[0]}] does not require grad; pass only trained parameters"
        )
    return params


def hessian_vector_product(
    loss_fn: Callable[[], torch.Tensor], params: Sequence[torch.Tensor]
) -> tuple[Callable[[np.ndarray], np.ndarray], int]:
    r"""``(matvec, dim)``: :math:`v \mapsto \nabla^2_\theta \ell\, v` over the flattened ``params``.

    The loss and its gradient are computed once, with the graph kept (``create_graph``); each
    product is then one backward pass of :math:`\nabla\ell^\top v`
    (:math:`\nabla_\theta(\nabla\ell^\top v) = Hv`). Vectors are float64 numpy arrays outside
    and the parameters' dtype inside.

    Parameters
    ----------
    loss_fn : callable
        ``() -> scalar tensor``: the objective at the current parameters.
    params : sequence of tensors
        The parameters (``requires_grad``) the Hessian is taken over.
    """
    params = _parameters(params)
    with torch.enable_grad():
        loss = loss_fn()
        if not isinstance(loss, torch.Tensor) or loss.numel() != 1:
            raise InvalidInputError("hessian: loss_fn must return a scalar tensor")
        grads = torch.autograd.grad(loss, params, create_graph=True, allow_unused=True)
    sizes = [p.numel() for p in params]
    # Entries whose gradient does not depend on θ (loss linear or constant in them): H rows = 0.
    live = [i for i, g in enumerate(grads) if g is not None and g.requires_grad]

    def matvec(v: np.ndarray) -> np.ndarray:
        pieces = torch.as_tensor(np.asarray(v, dtype=np.float64)).split(sizes)
        out = [torch.zeros(n, dtype=torch.float64) for n in sizes]
        if live:
            with torch.enable_grad():
                hv = torch.autograd.grad(
                    [grads[i] for i in live],
                    params,
                    grad_outputs=[pieces[i].reshape(params[i].shape).to(params[i]) for i in live],
                    retain_graph=True,
                    allow_unused=True,
                )
            for i, h in enumerate(hv):
                if h is not None:
                    out[i] = h.detach().reshape(-1).to(device="cpu", dtype=torch.float64)
        return torch.cat(out).numpy()

    return matvec, sum(sizes)


@dataclasses.dataclass(frozen=True)
class HessianSpectrum:
    """The extreme eigenvalues of a Hessian and its condition number (module docstring).

    Attributes
    ----------
    lambda_max, lambda_min : float
        The largest and smallest Ritz values (inside the spectrum; exact when converged).
    kappa : float
        ``lambda_max / lambda_min`` if ``lambda_min > 100 ε |lambda_max|``, else ``inf``.
    residual_max, residual_min : float
        Their residual bounds: an eigenvalue of H lies within each of each.
    steps : int
        Hessian-vector products used.
    dim : int
        The number of parameters.
    converged : bool
        Whether both extremes met the tolerance.
    """

    lambda_max: float
    lambda_min: float
    kappa: float
    residual_max: float
    residual_min: float
    steps: int
    dim: int
    converged: bool


def hessian_spectrum(
    loss_fn: Callable[[], torch.Tensor],
    params: Sequence[torch.Tensor],
    *,
    steps: int = LANCZOS_STEPS,
    rtol: float = LANCZOS_RTOL,
    seed: int = 0,
) -> HessianSpectrum:
    r"""κ, :math:`\lambda_{\max}`, :math:`\lambda_{\min}` of :math:`\nabla^2_\theta` ``loss_fn()``
    by Hessian-vector products and :func:`lanczos` (module docstring).

    Parameters
    ----------
    loss_fn : callable
        ``() -> scalar tensor`` built from ``params``.
    params : sequence of tensors
        The parameters the Hessian is over (all of them together).
    steps, rtol, seed
        As in :func:`lanczos`.

    Returns
    -------
    HessianSpectrum
    """
    matvec, dim = hessian_vector_product(loss_fn, params)
    result = lanczos(matvec, dim, steps=steps, rtol=rtol, seed=seed)
    lam_max, lam_min = float(result.ritz[-1]), float(result.ritz[0])
    # Below 100 ε |λmax| (ε of the parameters' dtype) the products cannot tell λmin from 0.
    eps = max(torch.finfo(p.dtype).eps for p in params)
    positive = lam_min > NULL_RTOL * eps * abs(lam_max)
    kappa = lam_max / lam_min if positive else math.inf
    return HessianSpectrum(
        lambda_max=lam_max,
        lambda_min=lam_min,
        kappa=kappa,
        residual_max=float(result.residual[-1]),
        residual_min=float(result.residual[0]),
        steps=result.steps,
        dim=dim,
        converged=result.converged,
    )


def effective_rank(features: torch.Tensor | np.ndarray, delta: float = SRANK_DELTA) -> int:
    r""":math:`\operatorname{srank}_\delta(\Phi)`: the fewest singular values that carry a
    :math:`1-\delta` share of their sum (module docstring; Kumar et al. 2021, Def. 1).

    Parameters
    ----------
    features : tensor or ndarray, shape (B, d)
        Rows are the feature vectors of a batch (the input of the critic's last layer).
    delta : float
        In [0, 1).

    Returns
    -------
    int
        In [0, min(B, d)]; 0 for an all-zero matrix.
    """
    phi = torch.as_tensor(features).detach()
    if phi.ndim != 2 or not bool(torch.isfinite(phi).all()):
        raise InvalidInputError(
            f"effective_rank: features must be a finite (batch, width) matrix; got shape "
            f"{tuple(phi.shape)}"
        )
    if not 0.0 <= delta < 1.0:
        raise InvalidInputError(f"effective_rank: delta must be in [0, 1); got {delta!r}")
    sigma = torch.linalg.svdvals(phi.to(device="cpu", dtype=torch.float64))
    total = float(sigma.sum())
    if total == 0.0:
        return 0
    share = torch.cumsum(sigma, 0) / total
    return int(torch.searchsorted(share, torch.tensor([1.0 - delta], dtype=share.dtype))[0]) + 1


def _features_fn(critic: Any) -> Callable[..., torch.Tensor] | None:
    """``critic.features`` or that of the network it wraps (networks.ActionNet -> _Deep); of a
    twin critic (``critics``, CQL on a box of actions), the first one's."""
    twins = getattr(critic, "critics", None)
    if twins is not None:
        critic = twins[0]
    for module in (critic, getattr(critic, "net", None)):
        fn = getattr(module, "features", None)
        if callable(fn):
            return fn
    return None


def critic_diagnostics(
    learner: Any,
    batch: Any,
    *,
    steps: int = LANCZOS_STEPS,
    rtol: float = LANCZOS_RTOL,
    delta: float = SRANK_DELTA,
    seed: int = 0,
) -> dict[str, float]:
    """κ of the learner's critic objective on ``batch`` and its features' effective rank.

    The learner must expose ``critic`` (the ``nn.Module`` whose trained parameters the Hessian is
    over) and ``critic_loss(batch) -> scalar tensor`` (the critic's objective at the current
    parameters, targets held fixed, exactly the loss its update minimizes). ``srank`` is reported
    when the critic (or the network it wraps) has ``features(obs)``: the input of its last layer,
    :meth:`function_approx.networks._Deep.features` (on a box of actions ``features(obs,
    action)`` of the data's pairs, of the first critic of a twin). Nothing of the learner changes
    (no ``.grad`` is written, no global RNG is drawn), so a run that logs these resumes
    bit-identically.

    Returns
    -------
    dict
        ``kappa``, ``lambda_max``, ``lambda_min``, ``lanczos_steps`` and, with features,
        ``srank``.
    """
    for name in ("critic", "critic_loss"):
        if not hasattr(learner, name):
            raise InvalidInputError(
                f"critic_diagnostics: the learner {type(learner).__name__} has no {name!r}; it "
                f"needs `critic` (a module) and `critic_loss(batch)`"
            )
    critic = learner.critic
    params = [p for p in critic.parameters() if p.requires_grad]
    spectrum = hessian_spectrum(
        lambda: learner.critic_loss(batch), params, steps=steps, rtol=rtol, seed=seed
    )
    out = {
        "kappa": spectrum.kappa,
        "lambda_max": spectrum.lambda_max,
        "lambda_min": spectrum.lambda_min,
        "lanczos_steps": float(spectrum.steps),
    }
    features = _features_fn(critic)
    if features is not None:
        # a box of actions: the critic's features of the data's (s, a) pairs
        inputs = (batch.obs, batch.action) if learner.head.continuous else (batch.obs,)
        with torch.no_grad():
            out["srank"] = float(effective_rank(features(*inputs), delta))
    return out


def diagnostics_evaluator(
    batch: Any,
    evaluate: Callable[[Any], dict[str, float]] | None = None,
    **options: Any,
) -> Callable[[Any], dict[str, float]]:
    """A trainer ``evaluate`` that adds :func:`critic_diagnostics` on a fixed ``batch`` to
    ``evaluate``'s numbers (pass it as ``Trainer(..., evaluate=...)``).

    Use a batch fixed before training (``ExpectedBatches(...).next()``, or a :class:`Minibatches`
    of its own seed), never the training source, whose generator the checkpoints replay.
    """

    def evaluator(learner) -> dict[str, float]:
        out = dict(evaluate(learner)) if evaluate is not None else {}
        out.update(critic_diagnostics(learner, batch, **options))
        return out

    return evaluator
