"""Regression tests for the input and usability defects of issue 8 (items 1, 2, 7, 8, 9, 11)."""

from __future__ import annotations

import doctest
import importlib
import pkgutil
import re

import exactrl
import lp_models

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
