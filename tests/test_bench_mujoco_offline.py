"""The MuJoCo offline table script (bench/mujoco_offline.py): one tiny cell, the output files,
the dataset rebuilt from its seed in Minari's format, and the resume rule."""

from __future__ import annotations

import importlib.util
import json
import os
from pathlib import Path

import torch

torch.set_num_threads(1)

SCRIPT = Path(__file__).resolve().parents[1] / "bench" / "mujoco_offline.py"
TINY = ["--seeds", "1", "--steps", "5", "--algos", "bc", "--datasets", "medium"]
TINY += ["--eval-episodes", "1", "--data-episodes", "3"]


def _script():
    spec = importlib.util.spec_from_file_location("mujoco_offline", SCRIPT)
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


def test_one_cell_and_its_dataset(tmp_path, capsys, monkeypatch) -> None:
    monkeypatch.setenv("MINARI_DATASETS_PATH", str(tmp_path / "user-datasets"))
    script = _script()
    out = str(tmp_path / "results")
    assert script.main([*TINY, "--out", out]) == 0
    first = json.loads(Path(out + ".json").read_text())
    assert list(first["cells"]) == ["bc|medium|0"]
    record = first["datasets"]["medium"]
    # 3 % of the 100 noisy medium episodes: 3 episodes, their returns from the data
    assert record["episodes"] == 3 and record["spec"].startswith("medium: 3 episodes, noise 1.0")
    data = script._make_data("medium", 3, 0)  # rebuilt bit for bit from the seed
    assert len(data) == record["transitions"]
    assert abs(float(data.returns.mean()) - record["return_mean"]) < 1e-9
    assert "| medium | BC | 1 |" in Path(out + ".md").read_text()
    # the temporary Minari root is gone and the user's was never touched
    assert os.environ["MINARI_DATASETS_PATH"] == str(tmp_path / "user-datasets")
    assert not (tmp_path / "user-datasets").exists()
    capsys.readouterr()
    assert script.main([*TINY, "--out", out]) == 0
    assert "0 cells to run (1 already done)" in capsys.readouterr().out


def test_two_processes_cells_merge_into_one_table(tmp_path, capsys) -> None:
    """Disjoint --algos in two --out files, then --merge: one table with both, nothing rerun;
    a file made with other settings is refused."""
    script = _script()
    tiny = [a for a in TINY if a not in ("--algos", "bc")]
    first, second = str(tmp_path / "first"), str(tmp_path / "second")
    assert script.main([*tiny, "--algos", "bc", "--out", first]) == 0
    assert script.main([*tiny, "--algos", "iql", "--out", second]) == 0
    theirs = json.loads(Path(second + ".json").read_text())["cells"]
    capsys.readouterr()
    assert script.main([*tiny, "--algos", "bc,iql", "--out", first, "--merge", second]) == 0
    assert "0 cells to run (2 already done)" in capsys.readouterr().out
    merged = json.loads(Path(first + ".json").read_text())
    assert sorted(merged["cells"]) == ["bc|medium|0", "iql|medium|0"]
    assert merged["cells"]["iql|medium|0"] == theirs["iql|medium|0"]
    assert "| medium | IQL | 1 |" in Path(first + ".md").read_text()
    other = str(tmp_path / "other")
    assert script.main([*tiny, "--steps", "6", "--algos", "bc", "--out", other]) == 0
    capsys.readouterr()
    assert script.main([*tiny, "--algos", "bc", "--out", first, "--merge", other]) == 2
    assert "made with other settings" in capsys.readouterr().err


HALFCHEETAH = Path(__file__).resolve().parents[1] / "bench" / "halfcheetah_offline.py"


def _halfcheetah_script():
    spec = importlib.util.spec_from_file_location("halfcheetah_offline", HALFCHEETAH)
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


def test_halfcheetah_table_without_its_datasets_says_how_to_make_them(
    tmp_path, monkeypatch
) -> None:
    monkeypatch.setenv("MINARI_DATASETS_PATH", str(tmp_path))
    script = _halfcheetah_script()
    try:
        script.main(["--estimate", "--out", str(tmp_path / "results")])
    except SystemExit as stop:
        message = str(stop.code)
    else:
        raise AssertionError("no SystemExit without the datasets")
    assert "halfcheetah-medium-v0" in message and "bench/make_halfcheetah.py" in message
