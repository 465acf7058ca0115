"""The CartPole offline table reproduced through a sweep file (issue 11): the committed sweep
table (examples/sweeps/results/cartpole-offline, made by ``exactrl sweep
examples/sweeps/cartpole_offline.toml --out examples/sweeps/results/cartpole-offline``) holds the
bench's cells (bench/cartpole_offline_results.json, made by bench/cartpole_offline.py) to the
last digit, and its cells are the sweep file's."""

from __future__ import annotations

import json
from pathlib import Path

from exactrl.sweep import load_sweep
from exactrl.sweep_table import read_table

ROOT = Path(__file__).resolve().parents[1]
RESULTS = ROOT / "examples" / "sweeps" / "results" / "cartpole-offline"


def test_the_cartpole_sweep_reproduces_the_bench_table_cell_for_cell() -> None:
    rows = read_table(RESULTS / "results.csv")
    bench = json.loads((ROOT / "bench" / "cartpole_offline_results.json").read_text())["cells"]
    assert len(rows) == len(bench) == 60
    for row in rows:
        quality = row["dataset"].split(":")[1].split(",")[0]
        cell = bench[f"{row['algorithm']}|{quality}|{row['seed']}"]
        assert row["status"] == "ok"
        assert row["result.normalized_return"] == cell["normalized_return"]
        assert row["result.return"] == cell["return"]
        assert row["result.mc_return_s0"] == cell["mc_return_s0"]
        if cell["q_s0"] is not None:  # the bench leaves BC's "Q" (its log pi) out
            assert row["result.q_s0"] == cell["q_s0"]


def test_the_committed_table_is_the_example_files_cells() -> None:
    sweep = load_sweep(ROOT / "examples" / "sweeps" / "cartpole_offline.toml")
    assert {cell.id for cell in sweep.cells} == {
        r["cell_id"] for r in read_table(RESULTS / "results.csv")
    }
    assert (RESULTS / "sweep.toml").read_text() == sweep.text
