"""Faults of the local sweep engine: a worker SIGKILLed during a cell (retried, or a failed row
``worker died`` with ``retries=0``) and Ctrl-C of ``exactrl sweep``; every other row intact and
the table readable at every moment.

The worker to kill is found as the sweep documents it: ``DIR/running/<id>.json`` holds the pid
of the process running the cell.
"""

from __future__ import annotations

import contextlib
import io
import json
import os
import signal
import subprocess
import sys
import textwrap
import threading
import time
from pathlib import Path

import pytest

from exactrl import cli
from exactrl.sweep import execute_cell, load_sweep, run_sweep
from exactrl.sweep_table import read_table

ROOT = Path(__file__).resolve().parents[1]
#: How long a test waits for a worker to reach a state before it gives up.
PATIENCE_S = 60.0


def run_cli(argv: list[str]) -> tuple[int, str]:
    stdout = io.StringIO()
    with contextlib.redirect_stdout(stdout), contextlib.redirect_stderr(io.StringIO()):
        code = cli.main(argv)
    return code, stdout.getvalue()


def wait_for(condition, what: str) -> None:
    deadline = time.monotonic() + PATIENCE_S
    while not condition():
        if time.monotonic() > deadline:
            raise AssertionError(f"timed out waiting for {what}")
        time.sleep(0.01)


class Reader(threading.Thread):
    """Reads the table over and over while the sweep runs: every read must succeed, hold each
    cell at most once and keep every row an earlier read saw."""

    def __init__(self, path: Path) -> None:
        super().__init__(daemon=True)
        self.path, self.stop, self.reads, self.errors = path, threading.Event(), 0, []

    def run(self) -> None:
        seen: dict[str, dict] = {}
        while not self.stop.is_set():
            try:
                rows = read_table(self.path)
                ids = [row["cell_id"] for row in rows]
                assert len(ids) == len(set(ids)), f"a duplicated row: {ids}"
                now = {row["cell_id"]: row for row in rows}
                for key, row in seen.items():
                    assert key in now, f"row {key} went away"
                    assert {k: now[key][k] for k in row} == row, f"row {key} changed"
                seen = now
                self.reads += 1
            except Exception as error:  # any failure to read is reported by the test
                self.errors.append(repr(error))
            time.sleep(0.02)


def kill_worker(out: Path, cell_id: str, ready=lambda: True) -> int:
    """SIGKILL the worker running ``cell_id`` once ``ready()``; return its pid."""
    running = out / "running" / f"{cell_id}.json"

    def found() -> bool:
        try:
            json.loads(running.read_text())
        except (FileNotFoundError, ValueError):
            return False
        return ready()

    wait_for(found, f"the cell {cell_id} to run")
    pid = json.loads(running.read_text())["pid"]
    assert pid not in (os.getpid(), 0, 1)
    os.kill(pid, signal.SIGKILL)
    return pid


def write(tmp_path: Path, text: str) -> Path:
    path = tmp_path / "faults.toml"
    path.write_text(textwrap.dedent(text))
    return path


KILLED_TRAIN = """
[[cases]]
command = "solve"
algorithm = ["vi", "cql"]
env = "lineworld"
[[cases]]
command = "train"
algorithm = "iql"
env = "nchain"
steps = 40
checkpoint_every = 5
"""


def test_a_killed_worker_is_retried_and_its_train_cell_resumes(tmp_path, monkeypatch) -> None:
    torch = pytest.importorskip("torch")
    torch.set_num_threads(1)
    monkeypatch.setenv("EXACTRL_TRAIN_SLEEP_S", "0.05")  # 40 steps: ~2 s, long enough to kill
    path, out = write(tmp_path, KILLED_TRAIN), tmp_path / "out"
    (train,) = [cell for cell in load_sweep(path).cells if cell.command == "train"]
    checkpoint = out / "runs" / train.id / "checkpoints" / "last.pt"
    # an attempt of an earlier, interrupted run: retries count this run's deaths only
    (out / "attempts").mkdir(parents=True)
    (out / "attempts" / train.id).write_text('{"pid": 1}\n')
    reader = Reader(out / "results.csv")
    reader.start()
    killed: list[int] = []
    killer = threading.Thread(
        target=lambda: killed.append(kill_worker(out, train.id, checkpoint.exists)), daemon=True
    )
    killer.start()
    try:
        counts = run_sweep(path, out, jobs=2, retries=1, progress=False)
    finally:
        reader.stop.set()
        reader.join()
        killer.join(timeout=PATIENCE_S)
    assert killed, "the worker was never killed"
    assert reader.errors == [] and reader.reads > 0
    assert (counts["ran"], counts["ok"], counts["failed"]) == (3, 3, 0)
    rows = {row["cell_id"]: row for row in read_table(out / "results.csv")}
    assert len(rows) == 3
    row = rows[train.id]
    assert row["status"] == "ok" and row["attempts"] == 3 and row["error"] is None
    assert (out / "attempts" / train.id).read_text().count("\n") == 3
    assert row["result.steps"] == 40
    assert row["result.resumed_from"] > 0 and row["result.resumed_from"] % 5 == 0  # --resume
    # the resumed run ends where an uninterrupted one does, to the last bit
    clean = execute_cell(train, tmp_path / "clean")
    assert clean["status"] == "ok" and clean["result.resumed_from"] == 0
    assert row["result.policy_value"] == clean["result.policy_value"]
    assert not os.listdir(out / "running")
    for other in rows.values():  # the other rows, against the CLI by hand
        if other["command"] == "solve":
            code, stdout = run_cli(["solve", other["algorithm"], "lineworld", "--json"])
            assert code == 0 and other["status"] == "ok" and other["attempts"] == 1
            assert other["result.objective"] == json.loads(stdout)["objective"]


KILLED_SAMPLE = """
[[cases]]
command = "solve"
algorithm = "vi"
env = "nchain"
[[cases]]
command = "sample"
algorithm = "qreps"
env = "nchain"
transitions = 200
"""


def test_with_no_retries_a_killed_worker_is_a_failed_row(tmp_path: Path) -> None:
    path, out = write(tmp_path, KILLED_SAMPLE), tmp_path / "out"
    (sample,) = [cell for cell in load_sweep(path).cells if cell.command == "sample"]
    reader = Reader(out / "results.csv")
    reader.start()
    killer = threading.Thread(target=kill_worker, args=(out, sample.id), daemon=True)
    killer.start()
    try:
        counts = run_sweep(path, out, jobs=2, retries=0, progress=False)
    finally:
        reader.stop.set()
        reader.join()
        killer.join(timeout=PATIENCE_S)
    assert reader.errors == []
    assert (counts["ok"], counts["failed"]) == (1, 1)
    rows = {row["cell_id"]: row for row in read_table(out / "results.csv")}
    failed = rows[sample.id]
    assert failed["status"] == "failed" and failed["attempts"] == 1
    assert failed["error"].startswith("worker died: ") and "SIGKILL" in failed["error"]
    assert failed["exit_code"] == 128 + signal.SIGKILL
    assert not any(key.startswith("result.") and failed[key] is not None for key in failed)
    (solve,) = [row for key, row in rows.items() if key != sample.id]
    code, stdout = run_cli(["solve", "vi", "nchain", "--json"])
    assert code == 0 and solve["status"] == "ok"
    assert solve["result.objective"] == json.loads(stdout)["objective"]


INTERRUPTED = """
name = "interrupted"
[[cases]]
command = "solve"
algorithm = ["vi", "pi"]
env = "lineworld"
[[cases]]
command = "sample"
algorithm = "qreps"
env = "nchain"
transitions = [200, 300]
steps = 1000
"""


def _default_sigint() -> None:
    """SIGINT as a terminal's job has it, in the child about to run the sweep: a test run
    started in the background (``nohup``, ``&`` in a script) hands its children SIGINT ignored,
    and the sweep would not see the Ctrl-C (a run started so here exited 0 instead of 130)."""
    signal.signal(signal.SIGINT, signal.SIG_DFL)


def _alive(pid: int) -> bool:
    try:
        with open(f"/proc/{pid}/stat") as f:
            return f.read().rsplit(")", 1)[1].split()[0] != "Z"
    except FileNotFoundError:
        return False


@pytest.mark.skipif(sys.platform == "win32", reason="signals to a process group are POSIX")
@pytest.mark.parametrize("stop", ["ctrl-c", "sigterm"])
def test_ctrl_c_keeps_a_readable_table_and_a_rerun_completes_it(tmp_path: Path, stop) -> None:
    """Ctrl-C (SIGINT to the process group, as a terminal sends it) or SIGTERM to the driver
    alone (``kill PID``, a scheduler's stop)."""
    path, out = write(tmp_path, INTERRUPTED), tmp_path / "out"
    cells = load_sweep(path).cells
    solves = sum(cell.command == "solve" for cell in cells)
    command = ["sweep", str(path), "--out", str(out), "--quiet", "--jobs", "2"]
    process = subprocess.Popen(
        [sys.executable, "-m", "exactrl", *command],
        cwd=ROOT,
        stdout=subprocess.PIPE,
        stderr=subprocess.PIPE,
        text=True,
        start_new_session=True,  # its own process group, as a terminal's foreground job
        preexec_fn=_default_sigint,
    )
    try:

        def sampling() -> bool:
            rows = len(read_table(out / "results.csv"))
            running = out / "running"
            return rows >= solves and running.is_dir() and bool(os.listdir(running))

        wait_for(sampling, "the sampled cells to start")
        if stop == "ctrl-c":
            os.killpg(process.pid, signal.SIGINT)  # the driver and its workers
        else:
            process.send_signal(signal.SIGTERM)
        stdout, stderr = process.communicate(timeout=PATIENCE_S)
    finally:
        if process.poll() is None:
            process.kill()
            process.wait()
    assert process.returncode == 130, stderr
    rows = read_table(out / "results.csv")
    assert solves <= len(rows) < len(cells)
    assert stderr.splitlines()[-1] == (
        f"exactrl: interrupted: {len(rows)} of {len(cells)} cells in {out / 'results.csv'}; "
        "rerun the same command to resume"
    )
    assert "Traceback" not in stderr and stdout == ""
    assert not os.listdir(out / "running")
    pids = {
        json.loads(line)["pid"]
        for name in os.listdir(out / "attempts")
        for line in (out / "attempts" / name).read_text().splitlines()
    }
    wait_for(lambda: not any(_alive(pid) for pid in pids), "the workers to stop")
    if stop == "sigterm":
        return  # the rerun is the same as after Ctrl-C

    counts = run_sweep(path, out, jobs=2, progress=False)
    assert (counts["ran"], counts["skipped"]) == (len(cells) - len(rows), len(rows))
    after = read_table(out / "results.csv")
    assert [{k: new[k] for k in old} for new, old in zip(after, rows, strict=False)] == rows
    assert sorted(row["cell_id"] for row in after) == sorted(cell.id for cell in cells)
    assert {row["status"] for row in after} == {"ok"}


@pytest.mark.skipif(sys.platform == "win32", reason="signals to a process group are POSIX")
def test_ctrl_c_while_the_workers_start_prints_no_traceback(tmp_path: Path) -> None:
    """The workers ignore SIGINT from birth (not only once their loop runs): a Ctrl-C while
    they import exactrl is the driver's one line, not a worker's traceback."""
    gammas = ", ".join(repr(0.5 + k / 100) for k in range(40))
    path = write(tmp_path, f'command = "solve"\nalgorithm = "vi"\nenv = "lineworld"\n'
                           f"[grid]\ngamma = [{gammas}]\n")  # fmt: skip
    out = tmp_path / "out"
    process = subprocess.Popen(
        [sys.executable, "-m", "exactrl", "sweep", str(path), "--out", str(out), "--quiet"],
        cwd=ROOT,
        stdout=subprocess.PIPE,
        stderr=subprocess.PIPE,
        text=True,
        start_new_session=True,
        preexec_fn=_default_sigint,
    )
    try:
        wait_for(lambda: (out / "sweep.toml").exists(), "the sweep to start")
        time.sleep(0.2)  # the workers are being spawned now
        os.killpg(process.pid, signal.SIGINT)
        _, stderr = process.communicate(timeout=PATIENCE_S)
    finally:
        if process.poll() is None:
            process.kill()
            process.wait()
    assert process.returncode in (0, 130)  # 0: it had finished (a fast machine)
    assert "Traceback" not in stderr and "KeyboardInterrupt" not in stderr, stderr
    if process.returncode == 130:
        assert stderr.splitlines() == [stderr.splitlines()[-1]]
        assert stderr.startswith("exactrl: interrupted: ")
