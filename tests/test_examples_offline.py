"""The offline-RL examples run with ``--fast``, write their figures and print the known answers.

Each test runs one script as a subprocess (as a user would), then reads the numbers it prints and
checks them against answers known independently of the code: closed-form values of the U-maze
and of Lineworld, and identities of the estimators. ``tests/test_examples.py`` only checks that
every example exits 0 and writes a PNG; this file checks what the figures say.
"""

from __future__ import annotations

import os
import re
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

ROOT = Path(__file__).resolve().parents[1]
#: The examples promise --fast in a few seconds; the margin absorbs a slow shared CI machine.
TIMEOUT_S = 120
#: Printed with 4 decimals: a value agrees with its closed form to half the last digit.
PRINTED = 5e-5
GAMMA_MAZE = 0.99  # gridmaze default discount
SHORTEST_PATH = 16  # moves from S into G on the U-maze (exactrl/envs/maps/umaze)
GAMMA_LINE = 0.95  # Lineworld in cql-value-optimization.txt, App. I.1
NUMBER = r"[-+]?\d+(?:\.\d*)?(?:[eE][-+]?\d+)?"


def run_fast(name: str, out: Path) -> str:
    """Run ``examples/NAME --fast --out OUT``; return its stdout after checking exit 0 and OK."""
    result = subprocess.run(
        [sys.executable, str(ROOT / "examples" / name), "--fast", "--out", str(out)],
        cwd=ROOT,
        env=dict(os.environ, MPLBACKEND="Agg"),
        capture_output=True,
        text=True,
        timeout=TIMEOUT_S,
    )
    assert result.returncode == 0, f"{name} exited {result.returncode}:\n{result.stderr}"
    assert "FAIL" not in result.stdout, result.stdout
    assert re.search(r"^OK: ", result.stdout, re.M), result.stdout
    return result.stdout


def pngs(out: Path, *names: str) -> None:
    for name in names:
        assert (out / name).stat().st_size > 0, f"{name} missing from {out}"


def row(stdout: str, label: str) -> np.ndarray:
    """The numbers on the first line that starts (after spaces) with ``label``."""
    match = re.search(rf"^\s*{re.escape(label)}(.*)$", stdout, re.M)
    assert match, f"no line starting with {label!r} in:\n{stdout}"
    return np.array([float(x) for x in re.findall(NUMBER, match.group(1))])


def test_iql_umaze_values_between_one_step_and_v_star(tmp_path: Path) -> None:
    """Oracle: V*(start) = 10 γ^(d-1) on the deterministic U-maze; IQL's values grow with τ
    (the expectile is monotone in τ) from V^π_b (τ = 0.5) towards V*_supp ≤ V*."""
    stdout = run_fast("iql_umaze.py", tmp_path)
    pngs(tmp_path, "iql_umaze_values.png", "iql_umaze_tau.png")
    v_star = row(stdout, "(b) true optimal V*")[-1]
    one_step = row(stdout, "(c) one-step")[-1]
    iql = row(stdout, "(d) IQL")[-1]
    assert v_star == pytest.approx(10 * GAMMA_MAZE ** (SHORTEST_PATH - 1), abs=PRINTED)
    assert 0.0 < one_step < iql < v_star
    taus = row(stdout, "tau ")
    on_data = row(stdout, "V_tau(start), data")
    assert taus[0] == 0.5 and len(on_data) == len(taus)
    assert on_data[0] == pytest.approx(one_step, abs=PRINTED)  # tau = 0.5 is one-step
    assert np.all(np.diff(on_data) >= 0.0) and on_data[-1] <= v_star


def test_eiql_bound_theorem_and_variances(tmp_path: Path) -> None:
    """Oracles: the cell below G has V*_supp = 10 γ² (detour) but an unseen move worth 10;
    p = 1 is Q-learning (V* = 10 there, 10 γ^15 at the start); Var Y2 − Var Y1 =
    p(1 − p) E(X1 − X2)² ≥ 0, with equality at p = 0 and p = 1."""
    stdout = run_fast("eiql_bound.py", tmp_path)
    pngs(tmp_path, "eiql_theorem41.png", "eiql_variances.png")
    p_paper = row(stdout, "paper     p_max =")[0]
    p_minimizer = row(stdout, "minimizer p_max =")[0]
    assert 0.0 < p_paper < 1.0 and 0.0 < p_minimizer < 1.0
    bound = row(stdout, "there V*_supp =")[0]
    assert bound == pytest.approx(10 * GAMMA_MAZE**2, abs=1e-6)
    ps = row(stdout, "p   ")
    assert ps[0] == 0.0 and ps[-1] == 1.0
    for form in ("paper", "minimizer"):
        bad, start = row(stdout, f"V_p(bad), {form}"), row(stdout, f"V_p(start), {form}")
        assert bad[0] < bound < bad[-1]  # holds at p = 0 (IQL, Lemma 1), fails at p = 1
        assert bad[-1] == pytest.approx(10.0, abs=PRINTED)
        assert start[-1] == pytest.approx(10 * GAMMA_MAZE ** (SHORTEST_PATH - 1), abs=PRINTED)
        assert np.all(np.diff(bad) >= 0.0)  # the fixed point grows with p (greedy pi)
    weighted, sampled = row(stdout, "Var Y1 (weighted)"), row(stdout, "Var Y2 (Bernoulli)")
    assert len(weighted) == len(sampled) == len(ps)
    assert np.all(sampled >= weighted)
    assert sampled[0] == weighted[0] and sampled[-1] == weighted[-1]
    for match in re.finditer(rf"Monte Carlo p = {NUMBER}: Var Y1 = ({NUMBER}) ± ({NUMBER}), "
                             rf"Var Y2 = ({NUMBER}) ± ({NUMBER})", stdout):  # fmt: skip
        v1, se1, v2, se2 = map(float, match.groups())
        assert v2 - v1 > 5 * (se1 + se2)  # sampling B adds variance, beyond the noise


def test_cql_lineworld_conditioning_and_regret(tmp_path: Path) -> None:
    """Oracles: at small α the CQL(H) Hessian is diag π_b + c[[1, −1], [−1, 1]] with
    0 ≤ c ≤ α/4, so κ lies in [κ(c = α/4), 0.9/0.1]; α = 0.01 moves each Q by at most
    9α/(1 − γ) = 1.8 < 2 ≤ Q*(right) − Q*(left), so CQL's greedy policy is still optimal; online
    Q-learning's greedy policy is optimal (regret 0); on always-left data CQL can only go left,
    regret V*(0) + 1 = (1 − γ^n)/(1 − γ) + 1."""
    stdout = run_fast("cql_lineworld.py", tmp_path)
    pngs(tmp_path, "cql_lineworld_alpha.png", "cql_lineworld_states.png")
    first = row(stdout, "0.01 ")  # alpha = 0.01: V*-V_CQL, V^pi-V_CQL, J, kappa H, Bohn, IM
    kappa = first[3]
    c = 0.01 / 4
    trace, det = 1 + 2 * c, 0.09 + c
    low = (trace + np.sqrt(trace**2 - 4 * det)) / (trace - np.sqrt(trace**2 - 4 * det))
    assert low <= kappa <= 9.0 + 1e-4
    v_star_20 = (1 - GAMMA_LINE**20) / (1 - GAMMA_LINE)
    assert first[2] == pytest.approx(v_star_20, abs=PRINTED)  # alpha small: still optimal
    table = re.findall(rf"^\s*(\d+)\s+({NUMBER})\s+({NUMBER})\s+({NUMBER})\s+(\d+)\s+(\d+)\s*$",
                       stdout, re.M)  # fmt: skip
    assert [int(t[0]) for t in table] == [10, 15]  # --fast: the two small sizes of §5.1
    for n, online, left, mix, _, _ in table:
        v_star = (1 - GAMMA_LINE ** int(n)) / (1 - GAMMA_LINE)
        assert float(online) == pytest.approx(0.0, abs=PRINTED)
        assert float(left) == pytest.approx(v_star + 1.0, abs=PRINTED)
        assert float(left) > float(online) and float(mix) > float(online)
