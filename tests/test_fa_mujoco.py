"""The learners on MuJoCo (issue 10, part 5): the CI smoke versions of the full runs.

One 10^4-transition InvertedPendulum-v5 ``medium`` dataset made in Minari's format under a
temporary ``MINARI_DATASETS_PATH``; a few thousand IQL, EIQL and BC steps and a few hundred CQL
steps on it with small networks, one evaluation episode each; ``exactrl train`` on it, killed with
SIGKILL after its first checkpoint and resumed, bit-identical to an uninterrupted run. The full
runs (the results table) are ``bench/mujoco_offline.py``.
"""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest
import torch

import function_approx as fa
from exactrl.cli import main
from exactrl.errors import InvalidInputError
from function_approx import mujoco_tasks
from function_approx.trainer import CHECKPOINT, TIME_COLUMNS
from tests.helpers_train import assert_identical

torch.set_num_threads(1)

ROOT = Path(__file__).resolve().parents[1]
ENV = "mujoco:InvertedPendulum-v5"
NAME = "ip-medium-smoke"
#: The smoke settings: small networks, the MuJoCo defaults otherwise.
SMALL = dict(features="mlp:32,32", batch_size=128, lr=1e-3, eval_episodes=1, log_every=500)


@pytest.fixture(scope="module")
def root(tmp_path_factory):
    path = tmp_path_factory.mktemp("minari")
    with pytest.MonkeyPatch.context() as patch:
        patch.setenv("MINARI_DATASETS_PATH", str(path))
        # 38 episodes of ~261 steps: 10071 transitions (mujoco_tasks' docstring)
        mujoco_tasks.make_dataset(ENV, "medium", episodes=38, seed=0, name=NAME)
        yield path


@pytest.fixture(scope="module")
def data(root):
    return mujoco_tasks.load_dataset(NAME)


def _fit(algo: str, data, steps: int, **extra):
    cfg = fa.make_config(
        algo, defaults="mujoco", steps=steps, eval_every=steps, **{**SMALL, **extra}
    )
    run = fa.create(cfg, ENV, data=data)
    return run, run.fit()


def test_the_dataset_is_in_minari_format(root, data):
    import minari

    assert 9_000 < len(data) < 11_000 and data.num_episodes == 38
    loaded = minari.load_dataset(mujoco_tasks.dataset_id(NAME))
    assert loaded.total_steps == len(data)
    assert data.metadata["quality"] == "medium"


def test_bc_clones_the_medium_controller(data):
    """BC's mode against the behaviour's own actions a = 10 θ + 2 θ' on the data's states (the
    medium policy is deterministic, so the clone can be exact). Measured after 1500 steps: mean
    |error| 0.009 (the actions' std: 0.37). Its return is not the behaviour's: the data's
    episodes all drift to one end of the rail (θ > 0 after the first steps), so near the start
    states the clone extrapolates (measured: return 22 on the evaluation episode, the behaviour
    231-298 from the same starts) — the coverage problem offline learners face."""
    run, summary = _fit("bc", data, 1500)
    obs = torch.as_tensor(data.obs[:2000].copy())
    with torch.no_grad():
        mode = run.learner.act(obs).double().numpy()[:, 0]
    target = data.action[:2000, 0].astype(np.float64)
    assert np.abs(mode - target).mean() < 0.05 < 0.3 < target.std()
    assert summary["return"] >= 1 and "q_s0" in summary


@pytest.mark.parametrize("algo", ["iql", "eiql"])
def test_iql_and_eiql_train_and_report_the_value_check(algo, data):
    _, summary = _fit(algo, data, 1500)
    for key in ("return", "normalized_return", "q_s0", "mc_return_s0", "value_loss", "q_loss"):
        assert np.isfinite(summary[key]), key
    # Q(s0, a0) is learned on returns of ~100 (gamma 0.99, reward 1): positive, below 1/(1-g)
    assert 0 < summary["q_s0"] < 110
    assert summary["normalized_return"] == pytest.approx(
        float(mujoco_tasks.normalized_score(ENV, summary["return"]))
    )


def test_cql_on_a_box_runs_a_few_hundred_steps(data):
    _, summary = _fit("cql", data, 200)
    assert np.isfinite(summary["q_loss"]) and np.isfinite(summary["q_s0"])


def test_learners_without_a_box_version_are_refused(data):
    with pytest.raises(InvalidInputError, match="needs a finite action set"):
        _fit("qreps", data, 2)
    with pytest.raises(InvalidInputError, match="needs --dataset NAME"):
        fa.create(fa.make_config("iql", defaults="mujoco"), ENV)


# ------------------------------------------------------------------------------ SIGKILL, resume

ARGS = ["train", "iql", ENV, "--dataset", NAME, "--steps", "120", "--features", "mlp:16",
        "--batch-size", "64", "--checkpoint-every", "20", "--log-every", "10",
        "--eval-every", "60", "--eval-episodes", "1"]  # fmt: skip


def test_sigkill_then_resume_is_bit_identical(root, tmp_path, capsys):
    folder = tmp_path / "killed"
    env = dict(os.environ, OMP_NUM_THREADS="1", PYTHONPATH=str(ROOT),
               MINARI_DATASETS_PATH=str(root), EXACTRL_TRAIN_SLEEP_S="0.02")  # fmt: skip
    process = subprocess.Popen(
        [sys.executable, "-m", "exactrl.cli", *ARGS, "--out", str(folder)],
        cwd=tmp_path, env=env, stdout=subprocess.DEVNULL, stderr=subprocess.PIPE,
    )  # fmt: skip
    deadline = time.monotonic() + 60
    try:
        while not (folder / CHECKPOINT).exists():
            assert process.poll() is None, process.stderr.read()
            assert time.monotonic() < deadline, "no checkpoint within 60 s"
            time.sleep(0.01)
        time.sleep(0.3)
    finally:
        process.send_signal(signal.SIGKILL)
        process.wait()
    killed_at = torch.load(folder / CHECKPOINT, weights_only=False)["step"]
    assert 20 <= killed_at < 120
    with pytest.MonkeyPatch.context() as patch:
        patch.setenv("MINARI_DATASETS_PATH", str(root))
        assert main([*ARGS, "--out", str(folder), "--resume"]) == 0
        assert main([*ARGS, "--out", str(tmp_path / "reference")]) == 0
    capsys.readouterr()
    resumed = torch.load(folder / CHECKPOINT, weights_only=False)
    uninterrupted = torch.load(tmp_path / "reference" / CHECKPOINT, weights_only=False)
    assert resumed["step"] == uninterrupted["step"] == 120
    for part in ("learner", "source"):
        assert_identical(resumed[part], uninterrupted[part], part)

    def untimed(rows):
        return [{k: v for k, v in row.items() if k not in TIME_COLUMNS} for row in rows]

    assert_identical(untimed(resumed["rows"]), untimed(uninterrupted["rows"]), "rows")
    summary = json.loads((folder / "summary.json").read_text())
    assert summary["env"] == ENV and summary["dataset"] == NAME


# ------------------------------------------------------------------------------ SAC, online


def _sac(steps: int, out=None):
    cfg = fa.make_config(
        "sac", defaults="mujoco", steps=steps, start_steps=100, features="mlp:16",
        batch_size=32, eval_every=10**6, eval_episodes=1, checkpoint_every=10**6,
    )  # fmt: skip
    return fa.create(cfg, ENV, out=out)


def test_sac_trains_online_and_resumes_bit_identically_mid_episode(tmp_path):
    """A run saved at step 150 (inside an episode: the replay source rebuilds the simulator by
    replaying the episode's actions) and continued in a new process-like trainer ends
    bit-identical to one never stopped: networks, optimizers, buffer, generators, returns."""
    reference = _sac(300)
    reference.fit()
    first = _sac(300)
    first.fit(stop=lambda step: step >= 150)
    assert first.step == 150 and first.source._obs is not None  # inside an episode
    first.save(tmp_path / "sac.pt")
    resumed = _sac(300)
    resumed.load(tmp_path / "sac.pt")
    resumed.fit()
    assert resumed.source.env_steps == reference.source.env_steps == 300
    assert_identical(resumed.learner.training_state(), reference.learner.training_state(), "sac")
    assert_identical(resumed.source.state_dict(), reference.source.state_dict(), "replay")
    assert reference.source.returns and all(r >= 1 for r in reference.source.returns)


def test_sac_is_refused_where_it_cannot_run():
    with pytest.raises(InvalidInputError, match="sac needs a box of actions"):
        fa.create(fa.make_config("sac", steps=2), "cartpole")
    with pytest.raises(InvalidInputError, match="takes no --dataset"):
        fa.create(fa.make_config("sac", steps=2), ENV, data=NAME)
