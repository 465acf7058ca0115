r"""Benchmark problems: random sparse MDPs and large grid mazes.

``random_sparse_mdp`` draws an MDP with ``k`` uniformly chosen successors per state-action row
(duplicates merged), exponential weights normalized to one, and standard-normal rewards.

``gridmaze`` prefers the real environment ``exactrl.envs.make("gridmaze:size=N,slip=p,seed=s")``;
until that exists it builds an equivalent maze here (``fallback_gridmaze``, a temporary stand-in
for the benchmark only): an N x N grid whose interior cells are walls with probability 0.2, the
connected component of the goal, start S top-left, goal G bottom-right, actions up/right/down/left,
the intended move with probability ``1 - slip`` and each perpendicular move with ``slip / 2``,
bumping a wall or the border stays, reward 10 for entering G, G absorbing with zero reward and the
last state index.
"""

from __future__ import annotations

import numpy as np
import scipy.ndimage as ndi
import scipy.sparse as sp

from exactrl import TabularMDP

__all__ = ["fallback_gridmaze", "gridmaze", "random_sparse_mdp"]

# up, right, down, left as (row, column) steps: the DESIGN.md action order for grids.
_MOVES = np.array([[-1, 0], [0, 1], [1, 0], [0, -1]])


def random_sparse_mdp(
    S: int, A: int = 5, k: int = 5, gamma: float = 0.99, seed: int = 0
) -> TabularMDP:
    """A random MDP with ``k`` successors per row (fewer where two draws coincide)."""
    rng = np.random.default_rng(seed)
    rows = np.repeat(np.arange(S * A), k)
    cols = rng.integers(S, size=S * A * k)
    w = rng.exponential(size=S * A * k)
    P = sp.csr_matrix((w, (rows, cols)), shape=(S * A, S))
    P.sum_duplicates()
    P = sp.diags(1.0 / np.asarray(P.sum(axis=1)).ravel()) @ P
    r = rng.normal(size=(S, A))
    return TabularMDP(P=P.tocsr(), r=r, gamma=gamma, name=f"random(S={S},seed={seed})")


def fallback_gridmaze(
    size: int, slip: float = 0.2, seed: int = 0, wall_prob: float = 0.2, gamma: float = 0.99
) -> TabularMDP:
    """The maze described in the module docstring, built with vectorized numpy (no state loops)."""
    N = size
    rng = np.random.default_rng(seed)
    wall = rng.random((N, N)) < wall_prob
    wall[0, 0] = wall[N - 1, N - 1] = False
    labels, _ = ndi.label(~wall)  # 4-connectivity
    open_ = labels == labels[N - 1, N - 1]
    if not open_[0, 0]:  # carve the top row and the right column so S reaches G
        wall[0, :] = False
        wall[:, N - 1] = False
        labels, _ = ndi.label(~wall)
        open_ = labels == labels[N - 1, N - 1]
    goal = (N - 1) * N + (N - 1)
    flat_open = open_.ravel()
    cells = np.flatnonzero(flat_open)
    cells = np.concatenate([cells[cells != goal], [goal]])  # G is the last state
    S = cells.size
    index = np.full(N * N, -1, dtype=np.int64)
    index[cells] = np.arange(S)

    live = cells[:-1]
    rr, cc = np.divmod(live, N)
    A = 4
    probs = np.array([1.0 - slip, slip / 2.0, slip / 2.0])
    row_ids, col_ids, vals = [], [], []
    for a in range(A):  # 4 actions x 3 outcomes: vectorized over all states
        for outcome, d in enumerate((a, (a + 1) % 4, (a + 3) % 4)):
            if probs[outcome] == 0.0:
                continue
            nr, nc = rr + _MOVES[d, 0], cc + _MOVES[d, 1]
            inside = (nr >= 0) & (nr < N) & (nc >= 0) & (nc < N)
            target = np.where(inside, nr * N + nc, live)
            target = np.where(flat_open[target], target, live)
            row_ids.append(np.arange(S - 1) * A + a)
            col_ids.append(index[target])
            vals.append(np.full(S - 1, probs[outcome]))
    g = S - 1
    row_ids.append(g * A + np.arange(A))
    col_ids.append(np.full(A, g))
    vals.append(np.ones(A))
    P = sp.csr_matrix(
        (np.concatenate(vals), (np.concatenate(row_ids), np.concatenate(col_ids))),
        shape=(S * A, S),
    )
    P.sum_duplicates()
    r = 10.0 * P[:, g].toarray().reshape(S, A)
    r[g] = 0.0
    nu0 = np.zeros(S)
    nu0[index[0]] = 1.0
    return TabularMDP(P=P, r=r, gamma=gamma, nu0=nu0, name=f"maze(N={N},slip={slip},seed={seed})")


def gridmaze(size: int, slip: float = 0.2, seed: int = 0, gamma: float = 0.99):
    """The real ``gridmaze`` environment if it exists, else the fallback; returns (mdp, source)."""
    try:
        from exactrl import envs

        mdp = envs.make(f"gridmaze:size={size},slip={slip},seed={seed}")
        return mdp.replace(gamma=gamma), "exactrl.envs"
    except (AttributeError, ImportError, NotImplementedError, KeyError, ValueError):
        return fallback_gridmaze(size, slip=slip, seed=seed, gamma=gamma), "bench fallback"
