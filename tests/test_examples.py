"""Every ``examples/*.py`` runs with ``--fast``, passes its own known-answer check, writes PNGs.

The offline examples (IQL, EIQL, CQL) are run by tests/test_examples_offline.py.
"""

from __future__ import annotations

import os
import subprocess
import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
EXAMPLES = sorted((ROOT / "examples").glob("*.py"))
#: --fast promises < 20 s; the margin absorbs a slow shared CI machine.
TIMEOUT_S = 120


def test_every_example_has_a_test() -> None:
    """Each script is run in --fast mode, with checks of its numbers, by a test of its own
    (the dedicated tests name it in quotes)."""
    tests = (ROOT / "tests" / "test_examples.py").read_text() + (
        ROOT / "tests" / "test_examples_offline.py"
    ).read_text()
    untested = [path.name for path in EXAMPLES if f'"{path.name}"' not in tests]
    assert not untested, f"examples without a test: {untested}"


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
