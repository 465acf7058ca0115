"""HalfCheetah-v5's datasets from a SAC run (issue 10, part 2): the CI version of
``bench/make_halfcheetah.py``.

One tiny SAC run (200 steps, ``mlp:16``, an evaluation and a kept checkpoint every 100 steps) in a
temporary run folder; from it ``medium`` (the kept checkpoint nearest a third of the final
return), ``medium-replay`` (its replay buffer) and ``expert`` (the final policy) under a
temporary ``MINARI_DATASETS_PATH``. Checked: the replay dataset is the buffer, transition for
transition; the policy datasets are the roll-outs of the checkpoint's policy (the same episodes
again from the same seed, by a second route: the learner restored by hand); the metadata, the
reference returns recorded once, and the refusals.
"""

from __future__ import annotations

import json
import os

import minari
import numpy as np
import pytest
import torch

import function_approx as fa
from exactrl.cli import main
from exactrl.errors import InvalidInputError
from function_approx import mujoco_tasks as mt
from function_approx.trainer import CHECKPOINT, kept_checkpoint

torch.set_num_threads(1)

ENV = "mujoco:HalfCheetah-v5"
STEPS = 200


@pytest.fixture(scope="module")
def root(tmp_path_factory):
    path = tmp_path_factory.mktemp("minari")
    with pytest.MonkeyPatch.context() as patch:
        patch.setenv("MINARI_DATASETS_PATH", str(path))
        # one 1000-step episode for R_expert instead of 20 (a CI budget); R_random the constant
        patch.setitem(mt.REFERENCE_EPISODES, "expert", 1)
        yield path


@pytest.fixture(scope="module")
def run_dir(tmp_path_factory, root):
    out = tmp_path_factory.mktemp("sac") / "run"
    cfg = fa.make_config(
        "sac", defaults="mujoco", steps=STEPS, start_steps=50, features="mlp:16",
        batch_size=32, eval_every=100, log_every=100, eval_episodes=1, checkpoint_every=100,
        lr_schedule="constant",
    )  # fmt: skip
    run = fa.create(cfg, ENV, out=out, meta={"dataset": "online"})
    run.keep_checkpoints = True
    run.prepare()
    run.fit()
    return out


def test_kept_checkpoints_are_the_checkpoints_of_each_evaluation(run_dir):
    """Each step-K.pt holds the run as it was at step K (its step, its rows up to K), and the
    last one is last.pt byte for byte apart from nothing: the same state."""
    for step in (100, 200):
        state = torch.load(run_dir / kept_checkpoint(step), weights_only=False)
        assert state["step"] == step and state["rows"][-1]["step"] == step
        assert "return" in state["rows"][-1]
    last = torch.load(run_dir / CHECKPOINT, weights_only=False)
    kept = torch.load(run_dir / kept_checkpoint(200), weights_only=False)
    assert last["step"] == 200
    for key, value in last["learner"]["modules"].items():
        assert torch.equal(value, kept["learner"]["modules"][key]), key
    assert sorted(os.listdir(run_dir / "checkpoints")) == [
        "last.pt",
        "step-100.pt",
        "step-200.pt",
    ]


def _restored(run_dir, step):
    """The run at ``step`` rebuilt by hand from config.json and the kept checkpoint."""
    record = json.loads((run_dir / "config.json").read_text())
    cfg = fa.make_config("sac", **record["config"])
    run = fa.create(cfg, ENV)
    run.load(run_dir / kept_checkpoint(step))
    return run


def test_medium_replay_is_the_replay_buffer(root, run_dir):
    step = mt.medium_step(run_dir)
    did = mt.make_dataset_from_run(ENV, run_dir, "medium-replay", name="hc-replay")
    data = mt.load_dataset(did)
    source = _restored(run_dir, step).source
    table = source.table()
    assert len(data) == step == len(table["reward"])  # one environment step per gradient step
    for key in ("obs", "action", "reward", "next_obs", "terminated", "episode"):
        np.testing.assert_array_equal(getattr(data, key), table[key], err_msg=key)
    # the episode the checkpoint cut (HalfCheetah's are 1000 steps) is kept, marked truncated
    assert data.num_episodes == 1 and data.truncated[-1] and not table["truncated"].any()
    assert data.metadata["cut_episode"] is True
    assert data.metadata["buffer"] == {"env_steps": step, "first_env_step": 0, "capacity": 10**6}
    np.testing.assert_allclose(data.returns, [table["reward"].sum()], rtol=1e-12)
    assert data.metadata["run"]["step"] == step and data.metadata["policy"]["kind"] == "sac"


def test_medium_is_the_chosen_checkpoints_policy(root, run_dir):
    rows = [r for r in mt._evaluations(run_dir)]
    third = rows[-1]["return"] / 3
    step = mt.medium_step(run_dir)
    assert step == min((r["step"] for r in rows), key=lambda s: abs(
        next(r["return"] for r in rows if r["step"] == s) - third))  # fmt: skip
    did = mt.make_dataset_from_run(ENV, run_dir, "medium", episodes=1, seed=3, name="hc-medium")
    data = mt.load_dataset(did)
    # the second route: the same checkpoint restored by hand, rolled out with the same seeds
    learner = _restored(run_dir, step).learner
    again = mt.rollouts(ENV, mt._draws(learner, 3), 1, seed=3)
    assert len(data) == 1000 and data.num_episodes == 1
    np.testing.assert_array_equal(data.obs, again.obs)
    np.testing.assert_array_equal(data.action, again.action)
    np.testing.assert_array_equal(data.returns, again.returns)
    meta = data.metadata
    assert meta["quality"] == "medium" and meta["run"]["step"] == step
    assert meta["run"]["eval_return"] == next(r["return"] for r in rows if r["step"] == step)
    assert meta["run"]["config"]["features"] == "mlp:16" and meta["seed"] == 3
    assert meta["mean_return"] == pytest.approx(float(again.returns.mean()), rel=1e-12)
    # the draws are not the mode: a tanh-Gaussian's draws differ from its mean action
    mode = mt.rollouts(ENV, lambda obs: learner.act(torch.as_tensor(obs, dtype=torch.float32)[
        None])[0].double().numpy(), 1, seed=3)  # fmt: skip
    assert not np.array_equal(mode.action, again.action)


def test_expert_is_the_final_policy_and_records_the_reference(root, run_dir):
    did = mt.make_dataset_from_run(ENV, run_dir, "expert", episodes=1, seed=0, name="hc-expert")
    data = mt.load_dataset(did)
    assert data.metadata["run"]["step"] == STEPS
    recorded = json.loads((root / mt.REFERENCE_FILE).read_text())[ENV.split(":")[1]]
    # R_expert: the final policy's draws, 1 episode (patched), seed 0 = this dataset's episode
    assert recorded["expert"] == pytest.approx(float(data.returns[0]), rel=1e-12)
    assert recorded["random"] == mt.RANDOM_RETURNS["HalfCheetah-v5"]
    assert recorded["expert_source"]["step"] == STEPS
    assert mt.reference_returns(ENV) == (recorded["random"], recorded["expert"])
    assert minari.load_dataset(did).total_steps == 1000
    assert data.metadata["ref_max_score"] == pytest.approx(recorded["expert"])
    low, high = mt.reference_returns(ENV)
    assert mt.normalized_score(ENV, high) == pytest.approx(100.0)
    assert mt.normalized_score(ENV, low) == pytest.approx(0.0)


def test_the_cli_makes_one_from_a_run(root, run_dir, capsys):
    code = main(
        ["dataset", "make", ENV, "--quality", "expert", "--from-run", str(run_dir),
         "--episodes", "1", "--name", "hc-expert-cli", "--json"]
    )  # fmt: skip
    record = json.loads(capsys.readouterr().out)
    assert code == 0 and record["id"] == "hc-expert-cli-v0" and record["transitions"] == 1000
    assert record["run"]["step"] == STEPS and record["quality"] == "expert"


def test_refusals(root, run_dir, tmp_path, capsys):
    cases = [
        (lambda: mt.make_dataset_from_run(ENV, tmp_path / "none", "medium", 1), "no run in"),
        (lambda: mt.make_dataset_from_run(ENV, run_dir, "medium-expert", 1), "did you mean"),
        (lambda: mt.make_dataset_from_run(ENV, run_dir, "random", 1), "from a run"),
        (lambda: mt.make_dataset_from_run(ENV, run_dir, "medium", 0), "episodes must be"),
        (lambda: mt.make_dataset_from_run(ENV, run_dir, "medium-replay", 5), "no episode count"),
        (lambda: mt.make_dataset_from_run(ENV, run_dir, "medium", 1, step=150), "kept steps: 100"),
        (lambda: mt.make_dataset_from_run("mujoco:Hopper-v5", run_dir, "expert", 1), "trained on"),
        (lambda: mt.make_dataset_from_run(ENV, run_dir, "medium-replay", name="twice"), "already"),
        (lambda: mt.make_dataset(ENV, "medium", 2), "InvertedPendulum-v5 only.*--from-run"),
    ]
    mt.make_dataset_from_run(ENV, run_dir, "medium-replay", name="twice")
    for call, match in cases:
        with pytest.raises(InvalidInputError, match=match) as error:
            call()
        assert "\n" not in str(error.value)
    code = main(["dataset", "make", ENV, "--quality", "medium", "--episodes", "1"])
    assert code == 2 and "--from-run" in capsys.readouterr().err


def test_an_unfinished_run_gives_no_reference(tmp_path, monkeypatch):
    monkeypatch.setenv("MINARI_DATASETS_PATH", str(tmp_path / "fresh"))
    cfg = fa.make_config(
        "sac", defaults="mujoco", steps=40, start_steps=10, features="mlp:8", batch_size=8,
        eval_every=20, log_every=10, eval_episodes=1, checkpoint_every=10,
    )  # fmt: skip
    run = fa.create(cfg, ENV, out=tmp_path / "half")
    run.prepare()
    run.fit(stop=lambda step: step >= 20)
    # without keep_checkpoints (the default) no copy is kept at the evaluation
    assert os.listdir(tmp_path / "half" / "checkpoints") == ["last.pt"]
    assert not mt.has_reference_returns(ENV)
    with pytest.raises(InvalidInputError, match=r"not finished .*step 20 of 40"):
        mt.make_dataset_from_run(ENV, tmp_path / "half", "expert", 1)
    with pytest.raises(InvalidInputError, match="no reference returns for HalfCheetah-v5"):
        mt.reference_returns(ENV)
    # the run's own evaluations leave the score out until the task has reference returns
    assert "normalized_return" not in run.rows[-1] and "return" in run.rows[-1]


def test_random_return_is_the_stated_measurement(monkeypatch):
    """R_random of a task without the constant is measured by random_return: uniform actions,
    REFERENCE_EPISODES["random"] episodes, seed 0 (2 here; the constant is 1000, ~100 s)."""
    policy = mt.behavior_policy("random", ENV)
    assert policy.uniform and len(policy.gain) == 6 and len(policy.gain[0]) == 17
    monkeypatch.setitem(mt.REFERENCE_EPISODES, "random", 2)
    monkeypatch.delitem(mt.RANDOM_RETURNS, "HalfCheetah-v5")
    direct = mt.evaluate_policy(ENV, policy, 2, seed=0)
    assert mt.random_return(ENV) == float(direct.mean())
    assert -600 < direct.mean() < 0  # the constant's 1000 episodes: -283.4 ± 79.4


def test_the_halfcheetah_table_script_runs_on_datasets_made_from_a_run(run_dir, root, tmp_path):
    """bench/halfcheetah_offline.py: one tiny BC cell on a 'medium' dataset made from the tiny
    run under the id the script reads, scored with the reference returns recorded from it."""
    import importlib.util
    from pathlib import Path

    script_path = Path(__file__).resolve().parents[1] / "bench" / "halfcheetah_offline.py"
    spec = importlib.util.spec_from_file_location("halfcheetah_offline", script_path)
    script = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(script)
    did = mt.make_dataset_from_run(ENV, run_dir, "medium", 1, seed=1, name="halfcheetah-medium")
    assert did == script.DATASET_IDS["medium"]
    out = str(tmp_path / "results")
    tiny = ["--seeds", "1", "--steps", "5", "--algos", "bc", "--eval-episodes", "1"]
    assert script.main([*tiny, "--out", out]) == 0
    results = json.loads(Path(out + ".json").read_text())
    record = results["datasets"]["medium"]
    assert record["transitions"] == 1000 and record["episodes"] == 1
    assert record["spec"].startswith("medium: halfcheetah-medium-v0")
    cell = results["cells"]["bc|medium|0"]
    low, high = mt.reference_returns(ENV)
    assert abs(cell["normalized_return"] - 100 * (cell["return"] - low) / (high - low)) < 1e-9
    assert "| medium | BC | 1 |" in Path(out + ".md").read_text()
