r"""Linear features for the REPS and Q-REPS duals.

A feature matrix turns a parameter vector into a value function:

.. math::

    Q_\theta = \phi\,\theta \quad(\phi \in \mathbb R^{SA\times m},\ \text{row } s A + a),
    \qquad V_\theta = \psi\,\theta \quad(\psi \in \mathbb R^{S\times k}).

Tabular features are the identity (:func:`tabular_state_action`, :func:`tabular_state`): then the
feature constraints :math:`\phi^\top d = \phi^\top p` of Q-REPS and
:math:`\psi^\top E^\top p = \psi^\top(\gamma P^\top p + (1-\gamma)\nu_0)` of REPS are the exact flow
constraints. :func:`gridmaze_coarse` aggregates a maze's cells into squares (state aggregation):
the constraints then hold only summed over each square, and the solutions are those of the
aggregated problem.

Every constructor returns float64 CSR matrices; :func:`check_phi` / :func:`check_psi` accept dense
or sparse input and validate the shape against an MDP.
"""

from __future__ import annotations

import numpy as np
import scipy.sparse as sp

from exactrl.envs.gridmaze import GridMaze
from exactrl.errors import InvalidInputError
from exactrl.mdp import TabularMDP

__all__ = [
    "check_phi",
    "check_psi",
    "gridmaze_coarse",
    "is_identity",
    "tabular_state",
    "tabular_state_action",
]


def _check_count(name: str, value) -> int:
    if isinstance(value, bool) or not isinstance(value, int | np.integer) or value < 1:
        raise InvalidInputError(f"{name} must be a positive integer; got {value!r}")
    return int(value)


def tabular_state_action(S: int, A: int) -> sp.csr_matrix:
    """Tabular state-action features: the ``(S*A, S*A)`` identity (``Q_theta = theta``).

    >>> tabular_state_action(2, 3).shape
    (6, 6)
    """
    S, A = _check_count("S", S), _check_count("A", A)
    return sp.identity(S * A, dtype=np.float64, format="csr")


def tabular_state(S: int) -> sp.csr_matrix:
    """Tabular state features: the ``(S, S)`` identity (``V_theta = theta``).

    >>> tabular_state(4).nnz
    4
    """
    return sp.identity(_check_count("S", S), dtype=np.float64, format="csr")


def gridmaze_coarse(maze: GridMaze, block: int) -> tuple[sp.csr_matrix, sp.csr_matrix]:
    r"""Aggregate a maze's cells into ``block`` x ``block`` squares: one-hot features.

    Cell (row, col) belongs to square (row // block, col // block); the squares that hold at least
    one state are numbered row-major, ``0 .. n-1``, and the terminal state is its own square
    ``n``. Then

    - ``psi`` (S, n + 1): ``psi[s, square(s)] = 1``;
    - ``phi`` (S*A, (n + 1) * A): ``phi[s*A + a, square(s)*A + a] = 1`` (one weight per square
      and action).

    Both have one 1 per row, so they span the constants (the duals' gauge is the all-ones
    direction). ``block = 1`` gives tabular features (up to the column order).

    Parameters
    ----------
    maze : GridMaze
    block : int
        Side of a square in cells, >= 1.

    Returns
    -------
    phi, psi : scipy.sparse.csr_matrix

    Examples
    --------
    >>> from exactrl.envs import load_maze
    >>> maze = load_maze("corridor")  # 9 cells in a row and the terminal
    >>> phi, psi = gridmaze_coarse(maze, 4)
    >>> psi.shape, phi.shape
    ((10, 4), (40, 16))
    >>> psi.toarray().argmax(axis=1).tolist()
    [0, 0, 0, 1, 1, 1, 1, 2, 2, 3]
    """
    if not isinstance(maze, GridMaze):
        raise InvalidInputError(
            f"gridmaze_coarse needs a GridMaze (e.g. exactrl.envs.load_maze('umaze')); got "
            f"{type(maze).__name__}"
        )
    block = _check_count("block", block)
    A = 4
    squares = maze.cells // block  # (N, 2)
    width = int(squares[:, 1].max(initial=0)) + 1
    codes = squares[:, 0] * width + squares[:, 1]
    _, square = np.unique(codes, return_inverse=True)  # row-major order of the squares
    n = int(square.max(initial=-1)) + 1
    square = np.append(square.ravel(), n)  # the terminal: its own square
    S = maze.num_states
    psi = sp.csr_matrix((np.ones(S), (np.arange(S), square)), shape=(S, n + 1))
    rows = np.arange(S * A)
    cols = np.repeat(square, A) * A + np.tile(np.arange(A), S)
    phi = sp.csr_matrix((np.ones(S * A), (rows, cols)), shape=(S * A, (n + 1) * A))
    return phi, psi


def _check_features(name: str, value, rows: int, what: str) -> sp.csr_matrix | np.ndarray:
    if sp.issparse(value):
        matrix = sp.csr_matrix(value, dtype=np.float64, copy=True)
        data = matrix.data
    else:
        try:
            matrix = np.array(value, dtype=np.float64)
        except (TypeError, ValueError):
            raise InvalidInputError(
                f"{name} must be a 2-D array or a scipy.sparse matrix; got {type(value).__name__}"
            ) from None
        data = matrix
        if matrix.ndim != 2:
            raise InvalidInputError(
                f"{name} must be 2-D, shape ({rows}, m) ({what}); got shape {matrix.shape}"
            )
    if matrix.shape[0] != rows or matrix.shape[1] < 1:
        raise InvalidInputError(
            f"{name} must have shape ({rows}, m) with m >= 1 ({what}); got {matrix.shape}"
        )
    if not np.all(np.isfinite(data)):
        raise InvalidInputError(f"{name} must be finite; it holds NaN or inf entries")
    return matrix


def check_phi(phi, mdp: TabularMDP) -> sp.csr_matrix | np.ndarray:
    """Validate state-action features for ``mdp``: shape ``(S*A, m)``, finite; float64.

    Sparse input comes back as CSR, dense as an ndarray.

    >>> from exactrl import envs
    >>> check_phi(np.eye(10), envs.make("nchain")).shape
    (10, 10)
    >>> check_phi(np.eye(5), envs.make("nchain"))
    Traceback (most recent call last):
    ...
    exactrl.errors.InvalidInputError: phi must have shape (10, m) with m >= 1 (one row per \
state-action pair, row s*A + a, S = 5, A = 2); got (5, 5)
    """
    S, A = mdp.num_states, mdp.num_actions
    return _check_features(
        "phi", phi, S * A, f"one row per state-action pair, row s*A + a, S = {S}, A = {A}"
    )


def check_psi(psi, mdp: TabularMDP) -> sp.csr_matrix | np.ndarray:
    """Validate state features for ``mdp``: shape ``(S, k)``, finite; float64.

    >>> from exactrl import envs
    >>> check_psi(sp.identity(5), envs.make("nchain")).format
    'csr'
    >>> check_psi([1.0, 2.0], envs.make("nchain"))
    Traceback (most recent call last):
    ...
    exactrl.errors.InvalidInputError: psi must be 2-D, shape (5, m) (one row per state, S = 5); \
got shape (2,)
    """
    return _check_features("psi", psi, mdp.num_states, f"one row per state, S = {mdp.num_states}")


def is_identity(features: sp.csr_matrix | np.ndarray | None) -> bool:
    """Whether ``features`` is the identity matrix (``None`` counts as the identity).

    >>> is_identity(None), is_identity(tabular_state(3)), is_identity(np.ones((2, 2)))
    (True, True, False)
    """
    if features is None:
        return True
    n, m = features.shape
    if n != m:
        return False
    if sp.issparse(features):
        csr = sp.csr_matrix(features, copy=True)
        csr.eliminate_zeros()
        return bool(
            csr.nnz == n
            and np.array_equal(csr.indices, np.arange(n))
            and np.array_equal(csr.indptr, np.arange(n + 1))
            and np.all(csr.data == 1.0)
        )
    return bool(np.array_equal(features, np.eye(n)))
