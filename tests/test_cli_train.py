"""``exactrl train`` / ``exactrl crosscheck``: options, run folder, exact resume, cross-check.

The SIGKILL test (issue 9, part 7) runs ``exactrl train`` in a subprocess slowed by the test hook
``EXACTRL_TRAIN_SLEEP_S`` (seconds slept after each step, :mod:`exactrl.cli_train`), kills it
once its first checkpoint is on disk, resumes it with ``--resume`` and compares the end with an
uninterrupted run of the same seed: every tensor of the checkpoint and every non-timing column of
``metrics.csv`` bit-identical. While the subprocess runs, the run folder's files are read over and
over: every read must parse (they are written atomically).
"""

from __future__ import annotations

import csv
import dataclasses
import io
import json
import math
import os
import signal
import subprocess
import sys
import time
from pathlib import Path
from typing import ClassVar

import numpy as np
import pytest
import torch

import function_approx as fa
from exactrl import cli_train, datasets, envs
from exactrl.cli import main
from exactrl.iql import iql
from function_approx.learners.iql import IQL, IQLConfig
from function_approx.trainer import CHECKPOINT, TIME_COLUMNS
from tests.helpers_train import assert_identical as _assert_identical

torch.set_num_threads(1)

ROOT = Path(__file__).resolve().parents[1]
ENV = "nchain:gamma=0.9"
#: The resume runs: minibatches of 32 (a generator state to restore), a row every 2 steps (the
#: files are rewritten often while the test reads them).
RESUME_ARGS = [
    "train",
    "iql",
    ENV,
    "--steps",
    "300",
    "--batch-size",
    "32",
    "--log-every",
    "2",
    "--checkpoint-every",
    "50",
]
#: Learners in the static table of ``exactrl list`` that are being written on other branches
#: (offline, qreps, reps); the integrator empties this set once they are merged.
PENDING: set[str] = set()  # registered in the static table but not yet in function_approx


def _run(argv, capsys):
    status = main(argv)
    out, err = capsys.readouterr()
    return status, out, err


def _subprocess_env(**extra) -> dict[str, str]:
    env = dict(os.environ, OMP_NUM_THREADS="1", PYTHONPATH=str(ROOT), **extra)
    env.pop("EXACTRL_DEBUG", None)
    return env


# ------------------------------------------------------------------------ light core, options


def test_help_solve_and_list_do_not_import_torch():
    code = (
        "import sys, contextlib, io\n"
        "from exactrl.cli import main\n"
        "with contextlib.redirect_stdout(io.StringIO()):\n"
        "    assert main(['--help']) == 0\n"
        "    assert main(['list']) == 0\n"
        "    assert main(['list', '--json']) == 0\n"
        "    assert main(['solve', 'pi', 'nchain']) == 0\n"
        "print(' '.join(sys.modules))\n"
    )
    out = subprocess.run(
        [sys.executable, "-c", code],
        capture_output=True,
        text=True,
        check=True,
        cwd=ROOT,
        env=_subprocess_env(),
    )
    loaded = {name.split(".")[0] for name in out.stdout.split()}
    assert not loaded & {"torch", "function_approx"}, sorted(loaded & {"torch", "function_approx"})


def test_list_table_matches_the_registry(capsys):
    registered = set(fa.LEARNERS)
    assert registered <= set(cli_train.LEARNERS), registered - set(cli_train.LEARNERS)
    assert set(cli_train.LEARNERS) - registered <= PENDING
    for name in registered:
        assert cli_train.LEARNERS[name][1] == fa.learner_class(name).data, name
    status, out, _ = _run(["list", "--json"], capsys)
    assert status == 0
    assert set(json.loads(out)["learners"]) == set(cli_train.LEARNERS)


def test_options_are_the_config_fields(capsys):
    fields = cli_train.learner_fields(fa)
    for name in fa.LEARNERS:
        for field in dataclasses.fields(fa.learner_class(name).config_class):
            assert field.name in fields, (name, field.name)
            assert name in fields[field.name].defaults
    status, out, _ = _run(["train", "iql", ENV, "--help"], capsys)
    assert status == 0
    for flag in ("--tau", "--beta", "--weight-clip", "--batch-size", "--lr", "--seed", "--out"):
        assert flag in out
    from exactrl.cli import _build_parser

    argv = ["train", "iql", ENV, "--tau", "0.8", "--batch-size", "none", "--weight-clip", "None"]
    parsed = _build_parser(argv).parse_args(argv)
    assert (parsed.tau, parsed.batch_size, parsed.weight_clip) == (0.8, None, None)


@dataclasses.dataclass
class _FakeConfig(IQLConfig):
    """IQL's config and one more objective parameter.

    Attributes
    ----------
    knob : float
        A parameter no other learner has.
    """

    learner: ClassVar[str] = "fake"

    knob: float = 1.0


class FakeLearner(IQL):
    name = "fake"
    config_class = _FakeConfig


def test_an_option_of_another_learner_is_refused(capsys, monkeypatch):
    monkeypatch.setitem(fa.LEARNERS, "fake", ("tests.test_cli_train", "FakeLearner"))
    status, out, _ = _run(["train", "fake", ENV, "--help"], capsys)
    assert status == 0
    text = " ".join(out.split())  # argparse wraps by the terminal's width
    assert "--knob KNOB A parameter no other learner has. (default 1.0); applies to fake" in text
    status, out, err = _run(["train", "iql", ENV, "--knob", "2"], capsys)
    assert status == 2 and out == ""
    assert err == "exactrl: error: --knob does not apply to iql; it applies to: fake\n"


def test_train_without_torch_names_the_extra(capsys, monkeypatch):
    monkeypatch.setitem(sys.modules, "torch", None)  # `import torch` raises ImportError
    status, out, err = _run(["train", "iql", ENV], capsys)
    assert status == 2 and out == ""
    assert err.count("\n") == 1 and "pip install -e '.[neural]'" in err, err


@pytest.mark.parametrize(
    ("argv", "message"),
    [
        (["train", "nope", ENV], "unknown learner 'nope'"),
        (["train", "iql", ENV, "--tau", "1.5"], "tau must be in (0, 1); got 1.5"),
        (["train", "iql", ENV, "--weight-clip", "x"], "argument --weight-clip"),
        (["crosscheck", "iql", ENV, "--rtol", "-1"], "--rtol must be a positive number"),
        (["train", "iql", ENV, "--transitions", "10"], "--transitions does not apply to iql"),
        pytest.param(
            ["train", "iql", ENV, "--device", "cuda"],
            "--device cuda: torch sees no CUDA device here",
            marks=pytest.mark.skipif(torch.cuda.is_available(), reason="CUDA is present"),
        ),
    ],
)
def test_bad_input_is_one_line_exit_2(argv, message, capsys, tmp_path):
    status, out, err = _run(
        [*argv, *(["--out", str(tmp_path / "r")] if argv[0] == "train" else [])], capsys
    )
    assert status == 2 and out == "", err
    assert err.startswith("exactrl: error: ") and err.count("\n") == 1, err
    assert message in err, err
    assert not (tmp_path / "r").exists()


def test_default_out():
    assert cli_train.default_out("iql", "nchain:gamma=0.9", 3) == os.path.join(
        "runs", "iql-nchain-gamma=0.9-seed3"
    )
    assert cli_train.default_out("cql", "gridmaze:map=umaze,slip=0.1", 0) == os.path.join(
        "runs", "cql-gridmaze-map=umaze-slip=0.1-seed0"
    )
    assert cli_train.default_out("iql", "/data/my mdp.npz", 0) == os.path.join(
        "runs", "iql-my-mdp-seed0"
    )


# ---------------------------------------------------------------------------- the run folder


def test_train_writes_the_run_folder_and_refuses_to_overwrite(capsys, tmp_path):
    out_dir = tmp_path / "run"
    argv = ["train", "iql", ENV, "--steps", "200", "--lr", "0.1", "--weight-clip", "none"]
    argv += ["--out", str(out_dir)]
    status, out, err = _run([*argv, "--json"], capsys)
    assert status == 0, err
    summary = json.loads(out)
    assert summary["algorithm"] == "iql" and summary["env"] == ENV and summary["steps"] == 200
    assert summary["out"] == str(out_dir) and summary["dataset"] == "uniform"
    assert set(os.listdir(out_dir)) == {"config.json", "metrics.csv", "summary.json", "checkpoints"}
    assert (out_dir / CHECKPOINT).is_file()
    config = json.loads((out_dir / "config.json").read_text())
    assert config["config"]["steps"] == 200 and config["config"]["lr"] == 0.1
    assert config["config"]["weight_clip"] is None and config["config"]["tau"] == 0.7
    assert config["algorithm"] == "iql" and "torch" in config["versions"]
    rows = list(csv.DictReader(io.StringIO((out_dir / "metrics.csv").read_text())))
    assert [int(r["step"]) for r in rows] == [100, 200]
    on_disk = json.loads((out_dir / "summary.json").read_text())
    assert on_disk["policy_value"] == summary["policy_value"] == float(rows[-1]["policy_value"])

    status, out, err = _run(argv, capsys)  # the same folder again, without --resume
    assert status == 2 and out == ""
    assert err.count("\n") == 1 and "already holds a run; pass --resume" in err, err

    status, _, err = _run([*argv[:-2], "--lr", "0.2", "--out", str(out_dir), "--resume"], capsys)
    assert status == 2 and err.count("\n") == 1 and "--resume: the run in" in err, err

    status, out, err = _run([*argv, "--resume"], capsys)  # already finished: nothing to do
    assert status == 0, err
    assert "steps          200, resumed at step 200" in out


def test_train_on_cartpole_and_no_crosscheck_there(capsys, tmp_path):
    argv = ["train", "iql", "cartpole", "--features", "mlp:16", "--steps", "20"]
    argv += ["--batch-size", "32", "--eval-every", "20", "--eval-episodes", "1"]
    argv += ["--dataset", "cartpole:medium,episodes=5", "--out", str(tmp_path / "run"), "--json"]
    status, out, err = _run(argv, capsys)
    assert status == 0, err
    summary = json.loads(out)
    assert summary["steps"] == 20 and summary["dataset"] == "cartpole:medium,episodes=5"
    assert {"return", "q_s0", "mc_return_s0"} <= set(summary)
    status, out, err = _run(["crosscheck", "iql", "cartpole"], capsys)
    assert status == 2 and out == "" and "crosscheck needs a tabular ENV" in err, err
    status, out, err = _run(["train", "iql", "cartpole", "--transitions", "9"], capsys)
    assert status == 2 and "--transitions does not apply to iql" in err, err


def _parse_run_files(folder: Path) -> int:
    """Parse every file of the run folder that exists; the number of metrics rows (or -1)."""
    if (folder / "config.json").exists():
        json.loads((folder / "config.json").read_text())
    if (folder / "summary.json").exists():
        json.loads((folder / "summary.json").read_text())
    rows = -1
    if (folder / "metrics.csv").exists():
        table = list(csv.reader(io.StringIO((folder / "metrics.csv").read_text())))
        assert table, "metrics.csv is empty: a reader saw a half-written file"
        header, body = table[0], table[1:]
        for row in body:
            assert len(row) == len(header), row
            for value in row:
                if value:
                    float(value)
            assert int(row[0]) % 2 == 0, row
        rows = len(body)
    return rows


@pytest.fixture(scope="module")
def killed_run(tmp_path_factory):
    """A run SIGKILLed after its first checkpoint, the reads made while it ran, and its end."""
    folder = tmp_path_factory.mktemp("killed") / "run"
    process = subprocess.Popen(
        [sys.executable, "-m", "exactrl.cli", *RESUME_ARGS, "--out", str(folder)],
        cwd=ROOT,
        env=_subprocess_env(EXACTRL_TRAIN_SLEEP_S="0.02"),
        stdout=subprocess.DEVNULL,
        stderr=subprocess.PIPE,
    )
    reads = 0
    deadline = time.monotonic() + 60
    try:
        while not (folder / CHECKPOINT).exists():  # reading as fast as we can
            assert process.poll() is None, process.stderr.read()
            assert time.monotonic() < deadline, "no checkpoint within 60 s"
            _parse_run_files(folder)
            reads += 1
        end = time.monotonic() + 1.0
        while time.monotonic() < end:  # and while it goes on, past the first checkpoint
            _parse_run_files(folder)
            reads += 1
    finally:
        process.send_signal(signal.SIGKILL)
        process.wait()
    assert process.returncode == -signal.SIGKILL
    killed_at = torch.load(folder / CHECKPOINT, weights_only=False)["step"]
    return {"folder": folder, "reads": reads, "killed_at": killed_at}


def test_run_files_always_parse(killed_run):
    """Fails with a plain open(path, "w") in the trainer's writes (checked: an empty
    metrics.csv is read within the first second)."""
    assert killed_run["reads"] >= 100
    assert _parse_run_files(killed_run["folder"]) >= 2  # what the kill left parses too
    assert not (killed_run["folder"] / "summary.json").exists()  # the run did not finish


def test_sigkill_then_resume_is_bit_identical(killed_run, capsys, tmp_path):
    folder = killed_run["folder"]
    assert 50 <= killed_run["killed_at"] < 300  # killed mid-run, after the first checkpoint
    status, _, err = _run([*RESUME_ARGS, "--out", str(folder), "--resume"], capsys)
    assert status == 0, err
    reference = tmp_path / "reference"
    status, _, err = _run([*RESUME_ARGS, "--out", str(reference)], capsys)
    assert status == 0, err

    resumed = torch.load(folder / CHECKPOINT, weights_only=False)
    uninterrupted = torch.load(reference / CHECKPOINT, weights_only=False)
    assert resumed["step"] == uninterrupted["step"] == 300
    _assert_identical(resumed["learner"], uninterrupted["learner"], "learner")
    _assert_identical(resumed["source"], uninterrupted["source"], "source")
    assert torch.equal(resumed["torch_rng"], uninterrupted["torch_rng"])

    def table(path):
        rows = list(csv.DictReader(io.StringIO((path / "metrics.csv").read_text())))
        return [{k: v for k, v in r.items() if k not in TIME_COLUMNS} for r in rows]

    assert table(folder) == table(reference)
    assert len(table(reference)) == 150
    a = json.loads((folder / "summary.json").read_text())
    b = json.loads((reference / "summary.json").read_text())
    timing = {*TIME_COLUMNS, "steps_per_s"}
    assert {k: v for k, v in a.items() if k not in timing} == {
        k: v for k, v in b.items() if k not in timing
    }


# ------------------------------------------------------------------------------- crosscheck


def test_crosscheck_default_passes_against_an_independent_exact_route(capsys):
    status, out, err = _run(["crosscheck", "iql", ENV, "--json"], capsys)
    assert status == 0, err
    record = json.loads(out)
    for key in (
        "algorithm",
        "env",
        "max_abs_error",
        "rel_error",
        "tolerance",
        "passed",
        "exact_Q",
        "learned_Q",
        "weighted_error",
        "policy_value_gap",
        "normalized_return",
        "steps",
        "time_s",
    ):
        assert key in record, key
    assert record["passed"] is True and record["steps"] == 2000
    # Route 2 for the exact numbers: exactrl.iql on the empirical MDP of the same dataset.
    mdp = envs.make(ENV)
    data = datasets.dataset_from_spec(mdp, "uniform")
    emp = datasets.empirical_mdp(data, gamma=mdp.gamma, nu0=mdp.nu0)
    exact = iql(emp.mdp, emp.pi_b, tau=0.7, beta=3.0, weight_clip=100.0)
    np.testing.assert_allclose(record["exact_Q"], exact.Q, rtol=0, atol=1e-10)
    learned, support = np.array(record["learned_Q"]), np.array(record["support"])
    assert support.all()  # uniform data see every pair of nchain
    distance = float(np.abs(learned - exact.Q).max())
    assert math.isclose(record["max_abs_error"], distance, rel_tol=1e-9, abs_tol=1e-12)
    assert record["tolerance"] == pytest.approx(1e-3 * np.abs(exact.Q).max(), rel=1e-12)
    # Measured: 8.3e-5 (tolerance 0.027); the bar: the tolerance itself.
    assert record["max_abs_error"] <= record["tolerance"]


def test_crosscheck_too_few_steps_fails_with_exit_1(capsys):
    status, out, err = _run(["crosscheck", "iql", ENV, "--steps", "300", "--lr", "0.1"], capsys)
    assert status == 1, err
    assert "FAILED" in out and "exact Q" in out and "learned Q" in out
    # Measured: max_abs_error 12.8 at 300 steps (tolerance 0.027).


def test_crosscheck_with_coarse_features_against_the_feature_constrained_answer(capsys):
    """--features reaches the learner's config and the exact side (REPS with the U-maze coarse
    map against exactrl's feature-constrained step; measured 7.8e-6 within 6.7e-3): the
    features were once taken for the Python-only linear-features object and crashed."""
    status, out, err = _run(
        [
            "crosscheck",
            "reps",
            "gridmaze:map=umaze",
            "--features",
            "coarse:2",
            "--steps",
            "2000",
            "--json",
        ],
        capsys,
    )
    assert status == 0, err
    record = json.loads(out)
    assert record["features"] == "coarse:2" and record["passed"] is True
    assert record["max_abs_error"] <= record["tolerance"]


def test_constrained_reps_crosscheck_checks_the_kl(capsys):
    """Constrained REPS passes only with KL(p||p_k) within rtol * epsilon of epsilon: at 100
    steps theta matches at the learned eta but KL is 0.10059 (5.9e-3 relative), so it fails."""
    argv = ["crosscheck", "reps", "nchain:gamma=0.9", "--epsilon", "0.1", "--json"]
    status, out, _ = _run([*argv, "--steps", "100"], capsys)
    short = json.loads(out)
    assert status == 1 and short["passed"] is False
    assert short["kl_error"] > 1e-3 * 0.1
    status, out, _ = _run(argv, capsys)
    full = json.loads(out)
    assert status == 0 and full["kl_error"] <= 1e-3 * 0.1  # measured 9.5e-8
    assert full["eta"] > 0


def test_cuda_without_a_device_is_one_line_on_cartpole(capsys):
    import torch

    if torch.cuda.is_available():
        pytest.skip("a CUDA device is present: nothing to refuse")
    status, _, err = _run(["train", "iql", "cartpole", "--device", "cuda", "--steps", "5"], capsys)
    assert status == 2 and err.count("\n") == 1 and "no CUDA device" in err


def test_tuple_options_parse_from_the_command_line(tmp_path, capsys):
    """--obs-scale takes comma-separated numbers (a tuple field of TrainConfig); a bad one is one
    line, exit 2."""
    argv = ["train", "qreps", "cartpole", "--steps", "4", "--iteration-steps", "2", "--json"]
    status, _, err = _run(
        [*argv, "--obs-scale", "0.5,0.5,0.05,0.5", "--out", str(tmp_path / "a")], capsys
    )
    assert status == 0, err
    saved = json.loads((tmp_path / "a" / "config.json").read_text())
    assert saved["config"]["obs_scale"] == [0.5, 0.5, 0.05, 0.5]
    status, _, err = _run([*argv, "--obs-scale", "0.5,x", "--out", str(tmp_path / "b")], capsys)
    assert status == 2 and "comma-separated numbers" in err and err.count("\n") == 1
