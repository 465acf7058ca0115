"""TabularMDP: every validation rule, the storage format, read-only arrays."""

from __future__ import annotations

import numpy as np
import pytest
import scipy.sparse as sp
from hypothesis import given

from exactrl import InvalidMDPError, TabularMDP, UnsupportedDiscountError
from exactrl.mdp import PROBABILITY_ATOL, require_discounted
from tests.strategies import mdps


def chain(S: int = 3, A: int = 2) -> np.ndarray:
    """A valid dense (S, A, S) kernel: every action moves to the next state (mod S)."""
    P = np.zeros((S, A, S))
    for s in range(S):
        P[s, :, (s + 1) % S] = 1.0
    return P


def test_dense_and_sparse_inputs_give_the_same_csr():
    P = chain()
    dense = TabularMDP(P=P, r=np.zeros((3, 2)), gamma=0.9)
    flat = TabularMDP(P=P.reshape(6, 3), r=np.zeros((3, 2)), gamma=0.9)
    sparse = TabularMDP(P=sp.coo_matrix(P.reshape(6, 3)), r=np.zeros((3, 2)), gamma=0.9)
    for mdp in (dense, flat, sparse):
        assert sp.isspmatrix_csr(mdp.P) and mdp.P.shape == (6, 3)
        assert mdp.P.dtype == np.float64
        np.testing.assert_array_equal(mdp.dense_P(), P)
    # Row s*A + a holds P(.|s, a): C order, state major.
    assert dense.P[2 * 2 + 1, 0] == 1.0


def test_defaults_nu0_uniform_and_casts_float64():
    mdp = TabularMDP(P=chain(), r=np.zeros((3, 2), dtype=np.int64), gamma=1)
    np.testing.assert_array_equal(mdp.nu0, np.full(3, 1 / 3))
    assert mdp.r.dtype == np.float64 and isinstance(mdp.gamma, float)


def test_arrays_are_read_only_and_copies_of_the_input():
    r = np.zeros((3, 2))
    mdp = TabularMDP(P=chain(), r=r, gamma=0.9)
    r[0, 0] = 5.0
    assert mdp.r[0, 0] == 0.0
    for array in (mdp.r, mdp.nu0, mdp.P.data, mdp.P.indices, mdp.P.indptr):
        with pytest.raises(ValueError, match="read-only"):
            array[0] = 1
    with pytest.raises(AttributeError):
        mdp.gamma = 0.5  # type: ignore[misc]


@pytest.mark.parametrize(
    ("change", "match"),
    [
        (lambda P: P.__setitem__((1, 0, 2), -0.5), r"nonnegative.*\(s, a\) = \(1, 0\).*-0.5"),
        (lambda P: P.__setitem__((2, 1, 0), np.nan), r"nonnegative.*\(s, a\) = \(2, 1\).*nan"),
        (lambda P: P.__setitem__((0, 1, 1), 0.97), r"sum to 1.*\(s, a\) = \(0, 1\), sum = 0.97"),
        (lambda P: P.__setitem__((2, 0, 1), np.inf), r"finite.*\(2, 0\).*inf"),
    ],
)
def test_probability_rules_name_the_first_offender(change, match):
    P = chain()
    if "sum" in match:
        P[0, 1] = 0.0
    change(P)
    with pytest.raises(InvalidMDPError, match=match):
        TabularMDP(P=P, r=np.zeros((3, 2)), gamma=0.9)


def test_row_sum_tolerance_is_1e_9():
    P = chain()
    P[0, 0, 1] = 1.0 + 0.5 * PROBABILITY_ATOL
    TabularMDP(P=P, r=np.zeros((3, 2)), gamma=0.9)  # within the tolerance: accepted
    P[0, 0, 1] = 1.0 + 3 * PROBABILITY_ATOL
    with pytest.raises(InvalidMDPError, match="sum to 1"):
        TabularMDP(P=P, r=np.zeros((3, 2)), gamma=0.9)


@pytest.mark.parametrize(
    ("kwargs", "match"),
    [
        ({"P": np.ones((2, 2, 3)) / 3}, r"shape \(S, A, S\); got \(2, 2, 3\)"),
        ({"P": np.ones(3)}, r"shape \(S, A, S\).*\(3,\)"),
        ({"P": np.ones((5, 2)) / 2}, "not a positive multiple of 2"),
        ({"r": np.zeros((3, 3))}, r"r must have shape \(S, A\) = \(3, 2\).*\(3, 3\)"),
        ({"r": [[0, 0], [0, np.inf], [0, 0]]}, r"r must be finite.*\(1, 1\).*inf"),
        ({"r": [[0, 0], [0, 0], [np.nan, 0]]}, r"r must be finite.*\(2, 0\).*nan"),
        ({"gamma": 1.01}, r"gamma must lie in \[0, 1\]; got gamma = 1.01"),
        ({"gamma": -0.1}, r"gamma must lie in \[0, 1\]; got gamma = -0.1"),
        ({"gamma": float("nan")}, r"gamma must lie in \[0, 1\]; got gamma = nan"),
        ({"gamma": "0.9"}, "gamma must be a number"),
        ({"nu0": [0.5, 0.5]}, r"nu0 must have shape \(S,\) = \(3,\); got \(2,\)"),
        ({"nu0": [1.5, -0.5, 0.0]}, r"nonnegative\): violated for s = 1, value = -0.5"),
        ({"nu0": [0.5, 0.4, 0.0]}, r"sum to 1 within 1e-09\); sum = 0.9"),
        ({"nu0": [np.nan, 0.5, 0.5]}, r"nonnegative\): violated for s = 0, value = nan"),
        ({"r": None}, "give the reward as r"),
    ],
)
def test_validation_rules(kwargs, match):
    arguments = {"P": chain(), "r": np.zeros((3, 2)), "gamma": 0.9} | kwargs
    with pytest.raises(InvalidMDPError, match=match):
        TabularMDP(**arguments)


def test_reward_from_next_state_rewards():
    P = chain()
    P[0, 0] = [0.5, 0.5, 0.0]
    R = np.zeros((3, 2, 3))
    R[0, 0] = [4.0, 2.0, 7.0]  # the 7 sits on a zero-probability transition and must not count
    mdp = TabularMDP(P=P, R=R, gamma=0.9)
    assert mdp.r[0, 0] == pytest.approx(3.0)
    assert mdp.R is not None and mdp.R.shape == (6, 3)
    with pytest.raises(InvalidMDPError, match=r"r must equal sum_s' P R.*\(0, 0\)"):
        TabularMDP(P=P, R=R, r=np.zeros((3, 2)), gamma=0.9)
    with pytest.raises(InvalidMDPError, match="R must have the shape of P"):
        TabularMDP(P=P, R=np.zeros((3, 3, 3)), gamma=0.9)
    R[1, 1, 2] = np.inf
    with pytest.raises(InvalidMDPError, match=r"R must be finite.*\(1, 1\), s' = 2"):
        TabularMDP(P=P, R=R, gamma=0.9)


def test_replace_revalidates_and_keeps_r_consistent_with_R():
    P = chain()
    R = np.ones((3, 2, 3))
    mdp = TabularMDP(P=P, R=R, gamma=0.9)
    assert mdp.replace(gamma=0.5).gamma == 0.5
    with pytest.raises(InvalidMDPError, match="gamma"):
        mdp.replace(gamma=2.0)
    halved = mdp.replace(R=R / 2)
    np.testing.assert_allclose(halved.r, 0.5)


def test_backup_is_r_plus_gamma_PV():
    P = chain()
    mdp = TabularMDP(P=P, r=np.arange(6.0).reshape(3, 2), gamma=0.5)
    V = np.array([1.0, 2.0, 4.0])
    expected = mdp.r + 0.5 * np.einsum("sat,t->sa", P, V)
    np.testing.assert_allclose(mdp.backup(V), expected, rtol=0, atol=1e-15)


def test_require_discounted_names_the_average_reward_solvers():
    require_discounted(0.999, "vi")
    with pytest.raises(UnsupportedDiscountError, match=r"vi needs gamma < 1.*\(lp, reps, qreps\)"):
        require_discounted(1.0, "vi")


@given(mdps())
def test_strategy_draws_valid_mdps(mdp):
    """Property: every drawn MDP validates and its rows sum to one (oracle: the dense kernel)."""
    np.testing.assert_allclose(mdp.dense_P().sum(axis=2), 1.0, atol=PROBABILITY_ATOL)
    assert mdp.r.shape == (mdp.num_states, mdp.num_actions)
