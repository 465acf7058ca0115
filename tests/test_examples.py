"""Every ``examples/*.py`` runs with ``--fast``, passes its own known-answer check, writes PNGs."""

from __future__ import annotations

import os
import subprocess
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
EXAMPLES = sorted((ROOT / "examples").glob("*.py"))
#: --fast promises < 20 s; the margin absorbs a slow shared CI machine.
TIMEOUT_S = 120


@pytest.mark.parametrize("script", EXAMPLES, ids=[path.name for path in EXAMPLES])
def test_example_runs_fast_and_writes_its_figures(script: Path, tmp_path: Path) -> None:
    env = dict(os.environ, MPLBACKEND="Agg")
    result = subprocess.run(
        [sys.executable, str(script), "--fast", "--out", str(tmp_path)],
        cwd=ROOT,
        env=env,
        capture_output=True,
        text=True,
        timeout=TIMEOUT_S,
    )
    assert result.returncode == 0, f"{script.name} exited {result.returncode}:\n{result.stderr}"
    assert sorted(tmp_path.glob("*.png")), f"{script.name} wrote no PNG to {tmp_path}"


def test_reps_vs_qreps_writes_both_figures(tmp_path: Path) -> None:
    script = ROOT / "examples" / "reps_vs_qreps_nchain.py"
    subprocess.run(
        [sys.executable, str(script), "--fast", "--out", str(tmp_path)],
        cwd=ROOT,
        env=dict(os.environ, MPLBACKEND="Agg"),
        check=True,
        capture_output=True,
        timeout=TIMEOUT_S,
    )
    for name in ("fig3_reps_qreps.png", "fig5_reps_gamma.png"):
        assert (tmp_path / name).stat().st_size > 0, name
