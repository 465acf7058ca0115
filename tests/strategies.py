"""Hypothesis strategies that draw only valid inputs (no ``assume``).

Random MDPs are built by normalizing nonnegative arrays: every drawn ``P`` row sums to one, ``nu0``
is a distribution, rewards are finite. ``sparse=True`` zeroes most entries of each row but keeps at
least one (the row's argmax), so sparse kernels stay valid.
"""

from __future__ import annotations

import numpy as np
from hypothesis import strategies as st

from exactrl import TabularMDP

MAX_STATES = 12
MAX_ACTIONS = 5


@st.composite
def mdps(
    draw,
    *,
    min_states: int = 1,
    max_states: int = MAX_STATES,
    max_actions: int = MAX_ACTIONS,
    max_gamma: float = 0.99,
    sparse: bool | None = None,
) -> TabularMDP:
    """A random valid MDP: 1..12 states, 1..5 actions, gamma in [0, max_gamma], dense or sparse."""
    S = draw(st.integers(min_states, max_states))
    A = draw(st.integers(1, max_actions))
    seed = draw(st.integers(0, 2**32 - 1))
    gamma = draw(st.floats(0.0, max_gamma, allow_nan=False))
    if sparse is None:
        sparse = draw(st.booleans())
    rng = np.random.default_rng(seed)
    weights = rng.exponential(size=(S, A, S))
    if sparse:
        keep = rng.random((S, A, S)) < 0.3
        keep |= weights == weights.max(axis=2, keepdims=True)
        weights = np.where(keep, weights, 0.0)
    P = weights / weights.sum(axis=2, keepdims=True)
    r = rng.normal(size=(S, A)) * draw(st.sampled_from([0.1, 1.0, 10.0]))
    nu0 = rng.exponential(size=S)
    if draw(st.booleans()):
        nu0 = np.zeros(S)
        nu0[rng.integers(S)] = 1.0  # a single start state, as in most environments
    return TabularMDP(P=P, r=r, gamma=gamma, nu0=nu0 / nu0.sum(), name=f"random(seed={seed})")


@st.composite
def policies(draw, num_states: int, num_actions: int, deterministic: bool = False) -> np.ndarray:
    """A random (S, A) row-stochastic policy."""
    rng = np.random.default_rng(draw(st.integers(0, 2**32 - 1)))
    if deterministic:
        return np.eye(num_actions)[rng.integers(num_actions, size=num_states)]
    weights = rng.exponential(size=(num_states, num_actions))
    return weights / weights.sum(axis=1, keepdims=True)


@st.composite
def masks(draw, num_states: int, num_actions: int) -> np.ndarray:
    """A random (S, A) feasibility mask with at least one feasible action in every state and, when
    A >= 2, at least one infeasible pair."""
    rng = np.random.default_rng(draw(st.integers(0, 2**32 - 1)))
    mask = rng.random((num_states, num_actions)) < draw(st.sampled_from([0.3, 0.6, 0.9]))
    mask[np.arange(num_states), rng.integers(num_actions, size=num_states)] = True
    if num_actions >= 2 and mask.all():
        mask[rng.integers(num_states), rng.integers(num_actions)] = False  # others stay True
    return mask


@st.composite
def masked_mdps(draw, **options) -> TabularMDP:
    """A random MDP of :func:`mdps` (same options) with infeasible actions from :func:`masks`.

    The infeasible pairs are given as QuantEcon does (``r = -inf``), as an ``actions`` mask, or
    both, and their rows of P are kept or zeroed (the core turns zero rows into self-loops), so
    every form the core accepts is drawn.
    """
    base = draw(mdps(**options))
    S, A = base.num_states, base.num_actions
    mask = draw(masks(S, A))
    form = draw(st.sampled_from(["inf", "mask", "both"]))
    P = base.dense_P()
    if draw(st.booleans()):
        P[~mask] = 0.0
    r = np.array(base.r)
    if form in ("inf", "both"):
        r[~mask] = -np.inf
    actions = None if form == "inf" else mask
    return TabularMDP(
        P=P, r=r, gamma=base.gamma, nu0=base.nu0, actions=actions, name=f"masked {base.name}"
    )
