"""Features: shapes, one-hot structure, validation errors."""

from __future__ import annotations

import numpy as np
import pytest
import scipy.sparse as sp

from exactrl import envs
from exactrl.errors import InvalidInputError
from exactrl.features import (
    check_phi,
    check_psi,
    gridmaze_coarse,
    is_identity,
    tabular_state,
    tabular_state_action,
)


def test_tabular_features_are_identities():
    assert is_identity(tabular_state_action(3, 2)) and tabular_state_action(3, 2).shape == (6, 6)
    assert is_identity(tabular_state(4))


def test_gridmaze_coarse_aggregates_squares_and_keeps_terminal_alone():
    maze = envs.load_maze("umaze")
    phi, psi = gridmaze_coarse(maze, 2)
    S, A = maze.num_states, 4
    assert psi.shape[0] == S and phi.shape == (S * A, psi.shape[1] * A)
    # one 1 per row; the terminal is the only state of the last column
    assert np.all(psi.sum(axis=1) == 1) and np.all(phi.sum(axis=1) == 1)
    assert psi[:, -1].toarray().ravel().nonzero()[0].tolist() == [maze.terminal_state]
    # two states share a column iff their cells fall in the same 2x2 square
    square = psi.toarray().argmax(axis=1)[:-1]
    blocks = maze.cells // 2
    same = (blocks[:, None, :] == blocks[None, :, :]).all(axis=2)
    assert np.array_equal(same, square[:, None] == square[None, :])
    # phi pairs the square with the action
    dense = phi.toarray().reshape(S, A, -1)
    assert np.all(dense.argmax(axis=2) == psi.toarray().argmax(axis=1)[:, None] * A + np.arange(A))


def test_gridmaze_coarse_block_one_is_tabular_up_to_order():
    maze = envs.load_maze("corridor")
    _, psi = gridmaze_coarse(maze, 1)
    assert psi.shape == (maze.num_states, maze.num_states)


def test_check_features_cast_and_errors():
    mdp = envs.make("nchain")
    assert check_phi(np.eye(10, dtype=int), mdp).dtype == np.float64
    assert check_psi(sp.identity(5, format="coo"), mdp).format == "csr"
    with pytest.raises(InvalidInputError, match=r"phi must have shape \(10, m\)"):
        check_phi(np.eye(4), mdp)
    with pytest.raises(InvalidInputError, match="psi must be 2-D"):
        check_psi(np.ones(5), mdp)
    with pytest.raises(InvalidInputError, match="must be finite"):
        check_psi(np.full((5, 1), np.nan), mdp)
    with pytest.raises(InvalidInputError, match="needs a GridMaze"):
        gridmaze_coarse(mdp, 2)
    with pytest.raises(InvalidInputError, match="block must be a positive integer"):
        gridmaze_coarse(envs.load_maze("umaze"), 0)
