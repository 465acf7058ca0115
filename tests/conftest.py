"""Shared fixtures and the hypothesis profiles.

Every run is deterministic by default, with or without ``CI``: the ``ci`` profile is derandomized
(the same examples on every machine and every run), keeps no example database (a failure found
once is not replayed from ``.hypothesis/`` on later runs) and has no deadline (no flakes on a slow
machine). Random exploration is opt-in: ``HYPOTHESIS_PROFILE=explore`` draws new examples on each
run and saves failures to the local database, which then replays them.
"""

from __future__ import annotations

import os

import numpy as np
import pytest
from hypothesis import HealthCheck, settings

from exactrl import TabularMDP

settings.register_profile(
    "ci",
    derandomize=True,
    database=None,  # tests exactly the derandomized examples, never replays a local database
    deadline=None,
    max_examples=60,
    suppress_health_check=[HealthCheck.too_slow],
    print_blob=True,
)
settings.register_profile(
    "explore",
    deadline=None,
    max_examples=60,
    suppress_health_check=[HealthCheck.too_slow],
    print_blob=True,
)
settings.register_profile("dev", parent=settings.get_profile("explore"))  # the former name
settings.load_profile(os.environ.get("HYPOTHESIS_PROFILE", "ci"))


@pytest.fixture
def one_state_mdp() -> TabularMDP:
    """One state, one action, reward 2: V* = r / (1 - gamma) = 20 at gamma = 0.9."""
    return TabularMDP(P=np.ones((1, 1, 1)), r=[[2.0]], gamma=0.9)


@pytest.fixture
def two_state_mdp() -> TabularMDP:
    """Puterman (1994), Example 6.2.1 / Figure 3.1.1, with gamma = 0.95.

    State 0: action 0 pays 5 and stays with probability 0.5 (else moves to 1); action 1 pays 10 and
    moves to 1. State 1: one real action paying -1 and staying (action 1 duplicates it).
    Closed form: V*(1) = -1 / (1 - 0.95) = -20; V*(0) = max(5 + 0.95 (0.5 V0 + 0.5 V1),
    10 + 0.95 V1) gives V*(0) = (5 - 9.5) / (1 - 0.475) = -8.571428..., attained by action 0.
    """
    P = np.zeros((2, 2, 2))
    P[0, 0] = [0.5, 0.5]
    P[0, 1] = [0.0, 1.0]
    P[1, 0] = [0.0, 1.0]
    P[1, 1] = [0.0, 1.0]
    r = np.array([[5.0, 10.0], [-1.0, -1.0]])
    return TabularMDP(P=P, r=r, gamma=0.95, nu0=[1.0, 0.0], name="puterman-6.2.1")


@pytest.fixture(autouse=True)
def _no_progress_lines(monkeypatch):
    """A solve that passes ``PROGRESS_AFTER_S`` on a loaded machine prints a progress line on
    stderr, which tests that check stderr would read as noise: off in tests (the progress test
    sets its own threshold)."""
    from exactrl import cli

    monkeypatch.setattr(cli, "PROGRESS_AFTER_S", 1e6)
