"""The architecture: lp_models -> exactrl <- function_approx, and a light core."""

from __future__ import annotations

import subprocess
import sys

HEAVY = (
    "cvxpy",
    "torch",
    "gymnasium",
    "lp_models",
    "function_approx",
    "matplotlib",
    "mujoco",
    "minari",
    "h5py",
)


def _modules_after(statement: str) -> set[str]:
    code = f"import sys; {statement}; print(' '.join(sys.modules))"
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True)
    return {name.split(".")[0] for name in out.stdout.split()}


def test_import_exactrl_pulls_in_no_heavy_package():
    loaded = _modules_after("import exactrl, exactrl.cli, exactrl.envs, exactrl.dp")
    assert not loaded & set(HEAVY), sorted(loaded & set(HEAVY))


def test_packages_import_and_expose_all():
    import exactrl
    import function_approx
    import lp_models

    for package in (exactrl, lp_models, function_approx):
        assert isinstance(package.__all__, list)
        for name in package.__all__:
            assert hasattr(package, name), (package.__name__, name)
