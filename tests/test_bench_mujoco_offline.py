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
