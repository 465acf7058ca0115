"""TabularMDP: every validation rule, the storage format, read-only arrays."""

from __future__ import annotations

import numpy as np
import pytest
import scipy.sparse as sp
from hypothesis import given

from exactrl import InvalidInputError, InvalidMDPError, TabularMDP, UnsupportedDiscountError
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


# ------------------------------------------------------------------------- infeasible actions


def test_minus_inf_reward_and_mask_mark_the_same_infeasible_pairs():
    P = chain()
    by_reward = TabularMDP(P=P, r=[[0, 1], [-np.inf, 2], [3, 0]], gamma=0.9)
    mask = np.array([[True, True], [False, True], [True, True]])
    by_mask = TabularMDP(P=P, r=[[0, 1], [7, 2], [3, 0]], gamma=0.9, actions=mask)
    for mdp in (by_reward, by_mask):
        np.testing.assert_array_equal(mdp.actions, mask)
        assert mdp.has_infeasible and mdp.r[1, 0] == -np.inf
        np.testing.assert_array_equal(mdp.finite_r, [[0, 1], [0, 2], [3, 0]])
        np.testing.assert_array_equal(mdp.uniform_policy(), [[0.5, 0.5], [0, 1], [0.5, 0.5]])
        Q = mdp.backup(np.ones(3))
        assert Q[1, 0] == -np.inf and np.isfinite(np.delete(Q.ravel(), 2)).all()
        with pytest.raises(ValueError, match="read-only"):
            mdp.actions[0, 0] = False
    # Both ways at once: the union of the infeasible pairs.
    both = TabularMDP(P=P, r=[[0, -np.inf], [1, 2], [3, 0]], gamma=0.9, actions=mask)
    assert both.actions.sum() == 4 and not both.actions[0, 1] and not both.actions[1, 0]


def test_unmasked_mdp_has_every_action():
    mdp = TabularMDP(P=chain(), r=np.zeros((3, 2)), gamma=0.9)
    assert mdp.actions.all() and not mdp.has_infeasible
    np.testing.assert_array_equal(mdp.finite_r, mdp.r)
    np.testing.assert_array_equal(mdp.uniform_policy(), np.full((3, 2), 0.5))


def test_empty_row_of_an_infeasible_pair_becomes_a_self_loop():
    P = chain()
    P[1, 0, :] = 0.0  # action 0 unavailable in state 1: no kernel needed
    mdp = TabularMDP(P=P, r=[[0, 1], [-np.inf, 2], [3, 0]], gamma=0.9)
    np.testing.assert_array_equal(mdp.dense_P()[1, 0], [0.0, 1.0, 0.0])
    with pytest.raises(InvalidMDPError, match=r"sum to 1.*\(s, a\) = \(1, 0\), sum = 0.0"):
        TabularMDP(P=P, r=[[0, 1], [5, 2], [3, 0]], gamma=0.9)  # a feasible pair needs a row


@pytest.mark.parametrize(
    ("kwargs", "match"),
    [
        ({"r": [[0, 1], [-np.inf, -np.inf], [0, 0]]}, r"state 1 has none \(1 such states\)"),
        ({"actions": [[1, 1], [0, 0], [1, 1]]}, r"state 1 has none"),
        ({"actions": np.ones((3, 3), bool)}, r"actions must be a boolean mask of shape \(S, A\)"),
        ({"actions": [[1, 2], [1, 1], [1, 1]]}, r"actions must be a boolean mask.*int"),
        ({"r": [[0, np.inf], [0, 0], [0, 0]]}, r"finite, or -inf.*\(0, 1\).*inf"),
    ],
)
def test_infeasible_action_rules(kwargs, match):
    args = {"P": chain(), "r": np.zeros((3, 2)), "gamma": 0.9, **kwargs}
    with pytest.raises(InvalidMDPError, match=match):
        TabularMDP(**args)


def test_replace_keeps_the_mask_unless_r_changes():
    mdp = TabularMDP(P=chain(), r=[[0, 1], [-np.inf, 2], [3, 0]], gamma=0.9)
    assert not mdp.replace(gamma=0.5).actions[1, 0]
    assert mdp.replace(r=np.zeros((3, 2))).actions.all()  # the new r says every pair is feasible


def test_policy_support_check_names_the_pair():
    from exactrl.mdp import check_policy_support

    mdp = TabularMDP(P=chain(), r=[[0, 1], [-np.inf, 2], [3, 0]], gamma=0.9)
    check_policy_support(mdp, mdp.uniform_policy())
    with pytest.raises(InvalidInputError, match=r"\(s, a\) = \(1, 0\).*not available in state 1"):
        check_policy_support(mdp, np.full((3, 2), 0.5))


@pytest.mark.parametrize("field", ["r", "nu0"])
def test_r_and_nu0_must_hold_real_numbers(field):
    """A complex r or nu0 is refused, never cast (the imaginary part would be dropped)."""
    args = {"P": chain(), "r": np.zeros((3, 2)), "gamma": 0.9, "nu0": np.full(3, 1 / 3)}
    args[field] = args[field] + 0.5j
    with pytest.raises(InvalidMDPError, match=f"{field} must hold real numbers; got complex"):
        TabularMDP(**args)
    args[field] = np.full(np.shape(args[field]), "1.0")
    with pytest.raises(InvalidMDPError, match=f"{field} must hold real numbers; got dtype"):
        TabularMDP(**args)
