"""The CartPole offline table script (bench/cartpole_offline.py): one tiny cell, the output files,
and the resume that skips a finished cell."""

from __future__ import annotations

import importlib.util
import json
from pathlib import Path

import torch

torch.set_num_threads(1)

SCRIPT = Path(__file__).resolve().parents[1] / "bench" / "cartpole_offline.py"
TINY = ["--seeds", "1", "--steps", "5", "--algos", "bc", "--datasets", "medium"]
TINY += ["--eval-episodes", "1", "--data-episodes", "2"]


def _script():
    spec = importlib.util.spec_from_file_location("cartpole_offline", SCRIPT)
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


def test_one_cell_writes_parsable_files_and_resume_skips_it(tmp_path, capsys) -> None:
    script = _script()
    out = str(tmp_path / "results")
    assert script.main([*TINY, "--out", out]) == 0
    first = json.loads(Path(out + ".json").read_text())
    assert list(first["cells"]) == ["bc|medium|0"]
    cell = first["cells"]["bc|medium|0"]
    assert cell["q_s0"] is None and 0 < cell["return"] <= 500
    assert first["summary"][0]["algorithm"] == "bc" and first["summary"][0]["seeds"] == 1
    assert first["command"].endswith("--out " + out)
    markdown = Path(out + ".md").read_text()
    assert "| medium | BC | 1 |" in markdown and first["command"] in markdown
    capsys.readouterr()

    assert script.main([*TINY, "--out", out]) == 0  # resumed: nothing left to train
    assert "0 cells to run (1 already done)" in capsys.readouterr().out
    again = json.loads(Path(out + ".json").read_text())
    assert again["cells"] == first["cells"]  # the same numbers, time_s included: not rerun

    other = [*TINY, "--out", out]
    other[other.index("--steps") + 1] = "6"
    assert script.main(other) == 2  # other settings: refused, the file kept
    assert "other settings" in capsys.readouterr().err
    assert json.loads(Path(out + ".json").read_text())["cells"] == first["cells"]
