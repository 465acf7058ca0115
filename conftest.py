"""Repository-wide pytest settings (the test-only fixtures are in tests/conftest.py).

torch, once a test or doctest has imported it, runs on one thread: the tiny problems of the tests
are slower on more threads, and a thread count must never change a verdict (README)."""

from __future__ import annotations

import sys

import pytest


@pytest.fixture(autouse=True)
def _torch_one_thread():
    torch = sys.modules.get("torch")
    if torch is not None and torch.get_num_threads() != 1:
        torch.set_num_threads(1)
    yield
