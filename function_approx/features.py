r"""Features: what a network sees of a state, from a one-line spec.

A spec names how an observation becomes the input of the last, trained layer:

============================  ===================================================================
``onehot``                    tabular: :math:`e_s`; the network *is* a table (zero-initialized)
``coarse:B``                  a gridmaze's cells in ``B`` x ``B`` squares
                              (:func:`exactrl.features.gridmaze_coarse`): linear in one weight per
                              square (and action)
``linear``                    a user's :math:`\phi` (S·A, m) and/or :math:`\psi` (S, k), passed
                              from Python (:class:`Features`)
``random-relu:WxL``           ``L`` frozen random ``W``-unit ReLU layers, then a trained linear
                              layer (Q-REPS' CartPole features, ``200x2``)
``mlp:W1,W2,...``             a learned MLP with ReLU hidden layers of those widths
============================  ===================================================================

The linear kinds (``onehot``, ``coarse``, ``linear``) give :math:`Q_\theta(s, a) =
\phi(s,a)^\top\theta` and :math:`V_\theta(s) = \psi(s)^\top\theta`, exactly the parametrization of
exactrl's feature-constrained solvers (:mod:`exactrl.qreps`, :mod:`exactrl.reps`), so a learner with
them converges to the same answer. ``random-relu`` and ``mlp`` take a state index as a one-hot
vector on tabular tasks and the raw observation on vector tasks (CartPole).

Everything at the torch boundary is ``float32`` unless ``dtype="float64"`` is asked for; the exact
core stays ``float64``.

Examples
--------
>>> parse_features("mlp:256,256")
FeatureSpec(kind='mlp', widths=(256, 256), block=None)
>>> parse_features("random-relu:200x2")
FeatureSpec(kind='random-relu', widths=(200, 200), block=None)
>>> parse_features("mlp:")
Traceback (most recent call last):
...
exactrl.errors.InvalidInputError: --features 'mlp:': mlp needs hidden widths, e.g. mlp:256,256
"""

from __future__ import annotations

import dataclasses

import numpy as np
import scipy.sparse as sp

from exactrl.errors import InvalidInputError

__all__ = ["FEATURE_KINDS", "FeatureSpec", "Features", "parse_features"]

#: The spec forms, as the command line lists them.
FEATURE_KINDS = ("onehot", "coarse:B", "linear", "random-relu:WxL", "mlp:W1,W2,...")


@dataclasses.dataclass(frozen=True)
class FeatureSpec:
    """A parsed ``--features`` spec.

    Attributes
    ----------
    kind : str
        ``"onehot"``, ``"coarse"``, ``"linear"``, ``"random-relu"`` or ``"mlp"``.
    widths : tuple of int
        Hidden widths (``random-relu``, ``mlp``); empty otherwise.
    block : int or None
        The square size of ``coarse``.
    """

    kind: str
    widths: tuple[int, ...] = ()
    block: int | None = None

    @property
    def is_linear(self) -> bool:
        """Linear in fixed features (``onehot``, ``coarse``, ``linear``): a convex problem."""
        return self.kind in ("onehot", "coarse", "linear")

    def __str__(self) -> str:
        if self.kind == "coarse":
            return f"coarse:{self.block}"
        if self.kind == "random-relu":
            return f"random-relu:{self.widths[0]}x{len(self.widths)}"
        if self.kind == "mlp":
            return "mlp:" + ",".join(map(str, self.widths))
        return self.kind


def _positive_int(text: str, spec: str, what: str) -> int:
    try:
        value = int(text)
    except ValueError:
        value = 0
    if value < 1:
        raise InvalidInputError(
            f"--features {spec!r}: {what} must be a positive integer; got {text!r}"
        )
    return value


def parse_features(spec: str | FeatureSpec) -> FeatureSpec:
    """Parse a ``--features`` spec (module docstring); one clear error line for a bad one."""
    if isinstance(spec, FeatureSpec):
        return spec
    if not isinstance(spec, str) or not spec.strip():
        raise InvalidInputError(
            f"--features must be one of {', '.join(FEATURE_KINDS)}; got {spec!r}"
        )
    kind, sep, rest = spec.strip().partition(":")
    kind = kind.lower()
    if kind in ("onehot", "linear"):
        if sep:
            raise InvalidInputError(f"--features {spec!r}: {kind} takes no parameters")
        return FeatureSpec(kind)
    if kind == "coarse":
        return FeatureSpec("coarse", block=_positive_int(rest, spec, "the block size B"))
    if kind == "random-relu":
        width, x, layers = rest.partition("x")
        if not x:
            raise InvalidInputError(
                f"--features {spec!r}: random-relu needs WIDTHxLAYERS, e.g. random-relu:200x2"
            )
        w = _positive_int(width, spec, "the width")
        return FeatureSpec("random-relu", (w,) * _positive_int(layers, spec, "the layer count"))
    if kind == "mlp":
        if not rest.strip():
            raise InvalidInputError(
                f"--features {spec!r}: mlp needs hidden widths, e.g. mlp:256,256"
            )
        widths = tuple(_positive_int(w, spec, "a width") for w in rest.split(","))
        return FeatureSpec("mlp", widths)
    raise InvalidInputError(
        f"--features {spec!r}: unknown kind {kind!r}; valid: {', '.join(FEATURE_KINDS)}"
    )


def _dense(name: str, matrix, rows: int) -> np.ndarray:
    array = matrix.toarray() if sp.issparse(matrix) else np.asarray(matrix, dtype=np.float64)
    if array.ndim != 2 or array.shape[0] != rows or not np.all(np.isfinite(array)):
        raise InvalidInputError(
            f"{name} must be a finite (rows={rows}, m) matrix; got shape {np.shape(array)}"
        )
    return np.asarray(array, dtype=np.float64)


@dataclasses.dataclass(frozen=True)
class Features:
    r"""Fixed linear features of a tabular task, for the linear kinds.

    Attributes
    ----------
    phi : ndarray, shape (S, A, m), optional
        State-action features: :math:`Q_\theta(s, \cdot) = \phi(s, \cdot)\,\theta`.
    psi : ndarray, shape (S, k), optional
        State features: :math:`V_\theta(s) = \psi(s)^\top\theta`.
    """

    phi: np.ndarray | None = None
    psi: np.ndarray | None = None

    @classmethod
    def from_matrices(cls, S: int, A: int, phi=None, psi=None) -> Features:
        """From exactrl's layout: ``phi`` (S·A, m) with row ``s*A + a``, ``psi`` (S, k)."""
        phi3 = None if phi is None else _dense("phi", phi, S * A).reshape(S, A, -1)
        psi2 = None if psi is None else _dense("psi", psi, S)
        return cls(phi3, psi2)
