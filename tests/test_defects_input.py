"""Regression tests for the input and usability defects of issue 8 (items 1, 2, 7, 8, 9, 11)."""

from __future__ import annotations

import doctest
import importlib
import os
import pkgutil
import re
import subprocess
import sys

import numpy as np
import pytest

import exactrl
import lp_models
from exactrl import TabularMDP

# ----------------------------------------------------------------------------------------------
# Item 1: no doctest may depend on the sign of zero, BLAS summation order or thread count.

# A zero printed as a float ("0.", "-0.", "0.0"): after rounding it may come out as -0. on another
# machine (lstsq gave -1.3e-16 for exactrl._duals.gauge_direction).
_ZERO_FLOAT = re.compile(r"(?<![\w.])-?0\.0*(?![\d])")


def _doctest_examples():
    names = ["exactrl", "lp_models"]
    for package in (exactrl, lp_models):
        names += [
            m.name
            for m in pkgutil.walk_packages(package.__path__, package.__name__ + ".")
            if not m.name.endswith("__main__")
        ]
    finder = doctest.DocTestFinder()
    for name in names:
        for test in finder.find(importlib.import_module(name)):
            for example in test.examples:
                yield test.name, example


def test_no_doctest_prints_a_rounded_zero():
    """A doctest that rounds must not print a zero float (its sign is roundoff)."""
    offenders = [
        f"{name}: {example.source.strip()} -> {example.want.strip()}"
        for name, example in _doctest_examples()
        if "round(" in example.source and _ZERO_FLOAT.search(example.want)
    ]
    assert not offenders, "\n".join(offenders)


def test_zero_float_pattern():
    """The pattern finds the zero of the old gauge_direction doctest and nothing else here."""
    assert _ZERO_FLOAT.search("array([ 1., -0.])")
    assert _ZERO_FLOAT.search("[0.25, 0.0, 0.75]")
    assert not _ZERO_FLOAT.search("(array([ -8.571429, -20.      ]), -0.428571, 0, 2)")
    assert not _ZERO_FLOAT.search("(0.375, True, 1.0)")


# ----------------------------------------------------------------------------------------------
# Item 2: the README's test command is as deterministic as CI, and a conic cross-check survives
# a Clarabel stall.


def test_default_hypothesis_profile_is_deterministic():
    """Without CI (the README's command), hypothesis is derandomized and keeps no database."""
    env = {k: v for k, v in os.environ.items() if k not in ("CI", "HYPOTHESIS_PROFILE")}
    code = (
        "import tests.conftest\n"
        "from hypothesis import settings\n"
        "print(settings.default.derandomize, settings.default.database)"
    )
    out = subprocess.run(
        [sys.executable, "-c", code], env=env, capture_output=True, text=True, check=True
    )
    assert out.stdout.split() == ["True", "None"]


def test_random_exploration_is_opt_in():
    env = {k: v for k, v in os.environ.items() if k != "CI"}
    env["HYPOTHESIS_PROFILE"] = "explore"
    code = (
        "import tests.conftest\n"
        "from hypothesis import settings\n"
        "print(settings.default.derandomize)"
    )
    out = subprocess.run(
        [sys.executable, "-c", code], env=env, capture_output=True, text=True, check=True
    )
    assert out.stdout.split() == ["False"]


def _stalling_reps_mdp() -> TabularMDP:
    """5 states, 1 action, γ = 0.368: Clarabel stalls at the 1e-12 and 1e-10 gap targets of the
    conic REPS dual on this machine ("optimal_inaccurate", the failure the issue names)."""
    rng = np.random.default_rng(3)
    # The second MDP drawn from this stream (the first, sparse one, is skipped), built as
    # tests/strategies.py builds them; found by a search over seeds at this γ.
    rng.exponential(size=(5, 1, 5)), rng.random((5, 1, 5)), rng.normal(size=5), rng.integers(5)
    weights = rng.exponential(size=(5, 1, 5))
    P = weights / weights.sum(axis=2, keepdims=True)
    r = rng.normal(size=(5, 1)) * 0.1
    nu0 = np.eye(5)[rng.integers(5)]
    return TabularMDP(P=P, r=r, gamma=0.368, nu0=nu0)


def test_reps_cross_check_survives_a_conic_stall():
    """The certified REPS cross-check compares at the accuracy the conic answer certifies,
    whether Clarabel meets the tight targets or stalls and is rerun at its defaults."""
    from tests.test_lp_duals import ROUTE_ATOL, assert_reps_agree, reference

    mdp = _stalling_reps_mdp()
    log_p0, _ = reference(mdp, 3)
    exact, conic = assert_reps_agree(mdp, log_p0, ROUTE_ATOL, certified=True, eta=2.0)
    assert conic is not None and conic.objective == pytest.approx(exact.objective, abs=1e-7)
