"""The function-approximation core: batches, configs, features, the trainer's run folder and its
exact resume (in-process; the SIGKILL round trip through the command line is in
test_cli_train.py)."""

from __future__ import annotations

import csv
import json

import numpy as np
import pytest
import torch

import function_approx as fa
from exactrl import datasets, envs
from exactrl.errors import InvalidInputError
from function_approx.data import ExpectedBatches, Minibatches, TransitionTable
from function_approx.features import parse_features
from function_approx.trainer import CHECKPOINT

torch.set_num_threads(1)


@pytest.fixture(scope="module")
def nchain():
    mdp = envs.make("nchain:gamma=0.9")
    return mdp, datasets.dataset_from_spec(mdp, "uniform,episodes=20,seed=3")


def test_expected_batch_is_the_dataset_average(nchain):
    """Σ w ℓ over the aggregated table equals the mean of ℓ over the raw transitions, for a loss
    that is not linear in any field (so a wrong weight or a lost row shows)."""
    mdp, data = nchain
    table = TransitionTable.from_dataset(data, mdp.gamma, mdp.nu0)
    batch = ExpectedBatches(table, torch.float64, torch.device("cpu")).next()
    assert len(batch) < len(data)  # aggregation happened
    assert abs(float(batch.weight.sum()) - 1.0) < 1e-12

    def loss(s, a, r, s2, d):
        return np.sin(1.0 + s) * np.cos(a + 0.3 * s2) + r**2 * (1.0 + d)

    raw = loss(table.obs, table.action, table.reward, table.next_obs, table.discount).mean()
    aggregated = float(
        (
            batch.weight
            * torch.as_tensor(
                loss(
                    batch.obs.numpy(),
                    batch.action.numpy(),
                    batch.reward.numpy(),
                    batch.next_obs.numpy(),
                    batch.discount.numpy(),
                )
            )
        ).sum()
    )
    assert abs(raw - aggregated) < 1e-12


def test_done_transitions_do_not_bootstrap():
    mdp = envs.make("lineworld:n=3")
    data = datasets.dataset_from_spec(mdp, "uniform,episodes=30,seed=0")
    table = TransitionTable.from_dataset(data, 0.9, mdp.nu0)
    assert np.all(table.discount[data.done] == 0.0)
    assert np.all(table.discount[~data.done] == 0.9)
    assert data.done.any() and (~data.done).any()


def test_minibatches_are_reproducible_and_resumable(nchain):
    mdp, data = nchain
    table = TransitionTable.from_dataset(data, mdp.gamma, mdp.nu0)

    def source():
        return Minibatches(table, 8, seed=5, dtype=torch.float32, device=torch.device("cpu"))

    a, b = source(), source()
    first = [a.next().index.tolist() for _ in range(3)]
    assert first == [b.next().index.tolist() for _ in range(3)]
    state = a.state_dict()
    ahead = a.next().index.tolist()
    c = source()
    c.load_state_dict(state)
    assert c.next().index.tolist() == ahead
    assert ahead != first[-1]


@pytest.mark.parametrize(
    ("spec", "message"),
    [
        ("mlp:", "mlp needs hidden widths"),
        ("random-relu:200", "WIDTHxLAYERS"),
        ("coarse:0", "positive integer"),
        ("fourier", "unknown kind 'fourier'"),
        ("onehot:3", "takes no parameters"),
    ],
)
def test_bad_feature_specs(spec, message):
    with pytest.raises(InvalidInputError, match=message):
        parse_features(spec)


def test_feature_spec_round_trip():
    for spec in ("onehot", "coarse:2", "random-relu:200x2", "mlp:256,256"):
        assert str(parse_features(spec)) == spec


@pytest.mark.parametrize(
    ("values", "message"),
    [
        ({"steps": 0}, "steps must be a positive integer"),
        ({"lr": -1.0}, "lr must be a positive finite number"),
        ({"lr_schedule": "linear"}, "lr_schedule must be one of cosine, constant"),
        ({"polyak": 0.0}, r"polyak must be in \(0, 1\]"),
        ({"tau": 1.0}, r"tau must be in \(0, 1\)"),
        ({"taus": 0.5}, "IQLConfig has no field 'taus'"),
    ],
)
def test_bad_configs(values, message):
    with pytest.raises(InvalidInputError, match=message):
        fa.make_config("iql", **values)


def test_unknown_learner():
    with pytest.raises(InvalidInputError, match="unknown learner 'dqn'"):
        fa.learner_class("dqn")


def _run(out, **values):
    config = dict(steps=300, lr=0.05, batch_size=16, log_every=50, eval_every=100)
    config.update(values)
    return fa.create(
        fa.make_config("iql", **config), "nchain:gamma=0.9", data="uniform,episodes=20", out=out
    )


def _rows(path):
    with open(path / "metrics.csv") as f:
        rows = list(csv.DictReader(f))
    return [{k: v for k, v in row.items() if not k.endswith("_s")} for row in rows]


def test_run_folder_and_exact_resume(tmp_path):
    """An interrupted run resumed from its last checkpoint ends bit-identical (networks, targets,
    optimizer moments, schedule, batch generator, global RNG), and logs the same rows."""
    whole = _run(tmp_path / "whole", checkpoint_every=100)
    whole.prepare()
    whole.fit()

    cut = _run(tmp_path / "cut", checkpoint_every=100)
    cut.prepare()
    cut.fit(stop=lambda step: step == 170)  # 70 steps after the last checkpoint are lost
    torch.manual_seed(12345)  # a resumed process starts from another global RNG state
    resumed = _run(tmp_path / "cut", checkpoint_every=100)
    resumed.prepare(resume=True)
    assert resumed.step == 100
    resumed.fit()

    assert np.array_equal(whole.q_table(), resumed.q_table())
    assert np.array_equal(whole.policy_table(), resumed.policy_table())
    a = torch.load(tmp_path / "whole" / CHECKPOINT, weights_only=False)
    b = torch.load(tmp_path / "cut" / CHECKPOINT, weights_only=False)
    for name, tensor in a["learner"]["modules"].items():
        assert torch.equal(tensor, b["learner"]["modules"][name]), name
    moments = a["learner"]["optimizers"]["q"]["state"][0]["exp_avg"]
    assert torch.equal(moments, b["learner"]["optimizers"]["q"]["state"][0]["exp_avg"])
    assert _rows(tmp_path / "whole") == _rows(tmp_path / "cut")

    config = json.loads((tmp_path / "whole" / "config.json").read_text())
    assert config["algorithm"] == "iql" and config["config"]["steps"] == 300
    assert {"python", "torch", "numpy", "exactrl"} <= set(config["versions"])
    summary = json.loads((tmp_path / "whole" / "summary.json").read_text())
    assert summary["steps"] == 300 and "policy_value" in summary and summary["update_s"] > 0


def test_a_run_folder_is_never_overwritten(tmp_path):
    first = _run(tmp_path / "run", steps=100)
    first.prepare()
    first.fit()
    with pytest.raises(InvalidInputError, match="already holds a run; pass --resume"):
        _run(tmp_path / "run", steps=100).prepare()
    with pytest.raises(InvalidInputError, match="was made with steps 100, not 200; give"):
        _run(tmp_path / "run", steps=200).prepare(resume=True)


def test_resume_of_a_finished_run_changes_nothing(tmp_path):
    run = _run(tmp_path / "run", steps=100)
    run.prepare()
    run.fit()
    again = _run(tmp_path / "run", steps=100)
    again.prepare(resume=True)
    assert again.step == 100
    again.fit()
    assert np.array_equal(run.q_table(), again.q_table())


def test_expected_mode_reaches_the_exact_iql_fixed_point():
    """The core end to end, on one learner (the full cross-check matrix is in
    test_fa_offline.py): 2000 deterministic Adam steps, cosine lr 0.1 (measured 1.4e-3 on
    Q* max 31.7 in float32, 4.2e-7 at lr 0.3)."""
    from exactrl.iql import iql

    mdp = envs.make("nchain:gamma=0.9")
    run = fa.create(
        fa.make_config("iql", steps=2000, lr=0.1, eval_every=2000), mdp, data="uniform,episodes=200"
    )
    run.fit()
    emp = datasets.empirical_mdp(run.data, gamma=mdp.gamma, nu0=mdp.nu0)
    exact = iql(emp.mdp, emp.pi_b, tau=0.7, beta=3.0, weight_clip=100.0)
    error = np.abs(run.q_table() - exact.Q)[emp.seen].max()
    assert error < 1e-3 * np.abs(exact.Q[emp.seen]).max()


def test_resume_before_the_first_checkpoint_starts_again(tmp_path):
    """A run killed before its first checkpoint left only config.json: --resume starts it again
    (nothing was saved to continue from) and ends as an uninterrupted run."""
    first = _run(tmp_path / "run", steps=100, checkpoint_every=100)
    first.prepare()  # config.json written, no checkpoint yet
    again = _run(tmp_path / "run", steps=100, checkpoint_every=100)
    again.prepare(resume=True)
    assert again.step == 0
    again.fit()
    whole = _run(None, steps=100)
    whole.fit()
    assert np.array_equal(again.q_table(), whole.q_table())


def test_masked_mdps_are_refused_in_one_line():
    mdp = envs.make("nchain:gamma=0.9")
    mask = np.ones((mdp.num_states, mdp.num_actions), dtype=bool)
    mask[2, 1] = False
    masked = type(mdp)(P=mdp.P, r=mdp.r, gamma=mdp.gamma, nu0=mdp.nu0, actions=mask)
    with pytest.raises(InvalidInputError, match=r"1 infeasible .* do not mask actions yet"):
        fa.create(fa.make_config("iql"), masked)


def test_default_features_follow_the_task():
    assert fa.create(fa.make_config("iql", steps=1), "nchain").config.features == "onehot"
    assert fa.create(fa.make_config("qreps", steps=1), "cartpole").config.features == (
        "random-relu:200x2"
    )
    offline = fa.create(
        fa.make_config("bc", steps=1), "cartpole", data="cartpole:random,episodes=2"
    )
    assert offline.config.features == "mlp:64,64"


def test_a_run_made_before_a_field_existed_resumes(tmp_path):
    """config.json of an older version lacks the fields added since (here ``actor``): resuming
    with that field at its default is the same run; another value is a difference, named."""
    out = tmp_path / "run"
    run = fa.create(fa.make_config("iql", steps=4, checkpoint_every=2), "nchain:gamma=0.9", out=out)
    run.prepare()
    run.fit()
    record = json.loads((out / "config.json").read_text())
    del record["config"]["actor"]
    (out / "config.json").write_text(json.dumps(record))
    again = fa.create(
        fa.make_config("iql", steps=4, checkpoint_every=2), "nchain:gamma=0.9", out=out
    )
    again.prepare(resume=True)
    assert again.step == 4
    other = fa.create(
        fa.make_config("iql", steps=4, checkpoint_every=2, actor="deterministic"),
        "nchain:gamma=0.9",
        out=out,
    )
    with pytest.raises(InvalidInputError, match='actor "gaussian", not "deterministic"'):
        other.prepare(resume=True)
