"""The Ray engine of a sweep (exactrl/sweep_ray.py) on one local Ray instance of 2 CPUs: the same
rows as the local engine, the declared resources, a worker killed during a cell (retried, or a
failed row when retries are exhausted), Ctrl-C, and that ``import exactrl`` never loads ray."""

from __future__ import annotations

import os
import re
import signal
import subprocess
import sys
import threading
import time

import pytest
import ray

from exactrl.errors import InvalidInputError
from exactrl.sweep import RAY_MISSING, Cell, Resources, attempts_of, execute_cell, run_local
from exactrl.sweep_ray import check_address, infeasible, run_ray

#: Columns that differ between two runs of the same cell: the wall times, the machine and the
#: clock. result.time_s is the command's own solver time; the check below asserts it is the only
#: result column excluded, so no result is hidden by the exclusion.
TIMING = {"time_s", "host", "finished_at"}

#: About a second of work: the cell the tests watch, kill and overlap.
SLOW = ("solve", "qreps", "gridmaze:size=20")


def _slow(eta: float, cpus: float = 1) -> Cell:
    return Cell(*SLOW, (("eta", eta), ("iterations", 60)), None, Resources(cpus=cpus))


def _quick(alpha: float) -> Cell:
    return Cell("solve", "cql", "lineworld", (("alpha", alpha),), None)


@pytest.fixture(scope="module", autouse=True)
def instance():
    """One local Ray instance for the whole file (starting one costs seconds)."""
    ray.init(num_cpus=2, include_dashboard=False, logging_level="warning")
    yield
    ray.shutdown()


def _run(cells, out_dir, retries=2, **options) -> dict[str, dict]:
    rows: list[dict] = []
    run_ray(cells, out_dir, retries=retries, on_row=rows.append, **options)
    by_id = {row["cell_id"]: row for row in rows}
    assert len(by_id) == len(rows) == len(cells), "a row per cell, none twice"
    return by_id


class _Watcher(threading.Thread):
    """Polls ``DIR/running/`` every 5 ms: the most cells seen running at once, and the first
    attempt of ``kill`` (a cell id) SIGKILLed through the pid its file gives."""

    def __init__(self, out_dir, kill: str | None = None) -> None:
        super().__init__(daemon=True)
        self.folder, self.kill = os.path.join(out_dir, "running"), kill
        self.most, self.killed, self.stop = 0, None, threading.Event()

    def run(self) -> None:
        import json

        while not self.stop.is_set():
            names = os.listdir(self.folder) if os.path.isdir(self.folder) else []
            self.most = max(self.most, len(names))
            if self.kill and self.killed is None and f"{self.kill}.json" in names:
                try:
                    with open(os.path.join(self.folder, f"{self.kill}.json")) as f:
                        running = json.load(f)
                except (OSError, ValueError):  # removed meanwhile: look again
                    continue
                assert running["pid"] != os.getpid() and running["attempt"] == 1
                os.kill(running["pid"], signal.SIGKILL)
                self.killed = running["pid"]
            time.sleep(0.005)

    def __enter__(self) -> _Watcher:
        self.start()
        return self

    def __exit__(self, *exc) -> None:
        self.stop.set()
        self.join()


def test_the_same_cells_give_the_same_rows_on_both_engines(tmp_path) -> None:
    sampled = (("steps", 200), ("transitions", 500))
    cells = [
        _quick(0.1),
        _quick(1.0),
        Cell("sample", "qreps", "nchain", sampled, 0),
        Cell("sample", "qreps", "nchain", sampled, 1),
        Cell("solve", "vi", "nosuchenv", (), None),  # a failed command: a failed row on both
    ]
    local: list[dict] = []
    run_local(cells, tmp_path / "local", retries=0, on_row=local.append, jobs=2)
    by_ray = _run(cells, tmp_path / "ray", retries=0)
    assert len(local) == len(cells)
    excluded = set()
    for row in local:
        other = by_ray[row["cell_id"]]
        assert list(other) == list(row), "the same columns in the same order"
        timing = TIMING | {key for key in row if key.startswith("result.") and key.endswith("_s")}
        excluded |= timing & set(row)
        assert {k: v for k, v in other.items() if k not in timing} == {
            k: v for k, v in row.items() if k not in timing
        }
    assert excluded == TIMING | {"result.time_s"}
    statuses = sorted((row["command"], row["status"], row["attempts"]) for row in local)
    expected = [("sample", "ok", 1)] * 2 + [("solve", "failed", 1)] + [("solve", "ok", 1)] * 2
    assert statuses == expected
    failed = by_ray[cells[-1].id]
    assert failed["exit_code"] == 2 and "nosuchenv" in failed["error"]
    seed0, seed1 = (by_ray[cell.id]["result.distance_to_exact"] for cell in cells[2:4])
    assert seed0 != seed1, "the seed reaches the sampled cells"


def test_a_failure_of_the_sweep_itself_is_the_same_failed_row_on_both_engines(tmp_path) -> None:
    # DIR/running is a file: execute_cell cannot start the cell (the sweep's fault, not the
    # command's); both engines' workers turn that into one failed row, not a crash
    cell = _quick(0.75)
    rows = {}
    (tmp_path / "running").write_text("")  # one folder for both: the message names it
    for engine, run in (("local", run_local), ("ray", run_ray)):
        found: list[dict] = []
        run([cell], tmp_path, retries=2, on_row=found.append, jobs=1)
        rows[engine] = {k: v for k, v in found[0].items() if k not in TIMING}
    assert rows["ray"] == rows["local"]
    assert (rows["ray"]["status"], rows["ray"]["exit_code"], rows["ray"]["attempts"]) == (
        "failed",
        1,
        0,
    )
    assert rows["ray"]["error"].startswith("sweep worker error: FileExistsError: ")


def test_a_cell_holds_the_cpus_it_declares(tmp_path) -> None:
    # Second route: DIR/running/ watched from outside. Cells of 2 CPUs on a 2-CPU instance never
    # run two at once; cells of 1 CPU do (so the watcher would see an overlap).
    wide = [_slow(eta, cpus=2) for eta in (1.0, 2.0, 3.0)]
    with _Watcher(tmp_path / "wide") as watcher:
        rows = _run(wide, tmp_path / "wide")
    assert watcher.most == 1
    narrow = [_slow(eta, cpus=1) for eta in (1.0, 2.0, 3.0, 4.0)]
    with _Watcher(tmp_path / "narrow") as watcher:
        rows.update(_run(narrow, tmp_path / "narrow"))
    assert watcher.most == 2
    assert all(row["status"] == "ok" for row in rows.values())


def test_jobs_caps_the_cells_in_flight(tmp_path) -> None:
    cells = [_slow(eta) for eta in (1.0, 2.0, 3.0)]
    with _Watcher(tmp_path) as watcher:
        rows = _run(cells, tmp_path, jobs=1)
    assert watcher.most == 1 and all(row["status"] == "ok" for row in rows.values())


def test_a_killed_worker_is_retried_and_the_other_rows_are_intact(tmp_path) -> None:
    target = _slow(5.0)
    cells = [_quick(0.5), target, _quick(2.0), _quick(4.0)]
    with _Watcher(tmp_path, kill=target.id) as watcher:
        rows = _run(cells, tmp_path, retries=2)
    assert watcher.killed is not None
    row = rows[target.id]
    assert (row["status"], row["attempts"], row["error"]) == ("ok", 2, None)
    assert attempts_of(tmp_path, target.id) == 2
    # the retried cell's result is the result of the cell run once, here, without a fault
    alone = execute_cell(target, tmp_path / "alone")
    assert row["result.objective"] == alone["result.objective"]
    assert row["result.policy_value"] == alone["result.policy_value"]
    for cell in cells[::2] + cells[3:]:
        assert (rows[cell.id]["status"], rows[cell.id]["attempts"]) == ("ok", 1)
    assert os.listdir(tmp_path / "running") == []


def test_with_no_retries_a_killed_worker_is_a_failed_row(tmp_path) -> None:
    target = _slow(6.0)
    cells = [target, _quick(0.25), _quick(3.0)]
    with _Watcher(tmp_path, kill=target.id) as watcher:
        rows = _run(cells, tmp_path, retries=0)
    assert watcher.killed is not None
    row = rows[target.id]
    assert (row["status"], row["attempts"], row["exit_code"]) == ("failed", 1, 1)
    assert row["error"].startswith("worker died: WorkerCrashedError: ")
    assert row["error"].endswith("(attempt 1)") and "\n" not in row["error"]
    assert row["time_s"] > 0 and "result.objective" not in row
    assert all(rows[cell.id]["status"] == "ok" for cell in cells[1:])
    assert os.listdir(tmp_path / "running") == []


def test_an_interrupt_cancels_the_outstanding_tasks(tmp_path) -> None:
    cells = [_quick(0.5)] + [_slow(eta) for eta in (7.0, 8.0, 9.0, 10.0)]

    def on_row(row: dict) -> None:
        raise KeyboardInterrupt  # Ctrl-C in the driver at the first row

    with pytest.raises(KeyboardInterrupt):
        run_ray(cells, tmp_path, retries=2, on_row=on_row)
    started = {name for name in os.listdir(tmp_path / "attempts")}
    # Ray runs its workers at niceness 15: beside other CPU-bound jobs the killed ones take
    # longer than 20 s to give their CPU back (a run beside two training jobs saw it).
    deadline = time.monotonic() + 60
    while ray.available_resources().get("CPU", 0) < 2 and time.monotonic() < deadline:
        time.sleep(0.1)
    assert ray.available_resources().get("CPU", 0) == 2, "the cancelled tasks hold no CPU"
    time.sleep(1.0)
    assert set(os.listdir(tmp_path / "attempts")) == started, "no cell starts after Ctrl-C"
    assert len(started) < len(cells)
    assert os.listdir(tmp_path / "running") == []


def test_a_cell_no_node_can_hold_is_named() -> None:
    nodes = ray.nodes()
    assert infeasible([_quick(1.0), _slow(1.0, cpus=2)], nodes) is None
    message = infeasible([_quick(1.0), _slow(1.0, cpus=4)], nodes)
    assert message.startswith(f"cell {_slow(1.0, cpus=4).id} asks for cpus = 4, gpus = 0 ")
    assert "has 2 CPUs and 0 GPUs" in message
    gpu = Cell("solve", "vi", "nchain", (), None, Resources(gpus=1))
    assert "gpus = 1" in infeasible([gpu], nodes)


def test_bad_arguments_and_no_ray_are_one_line(tmp_path, monkeypatch) -> None:
    with pytest.raises(InvalidInputError, match=r"^retries must be an integer >= 0; got -1$"):
        run_ray([_quick(1.0)], tmp_path, retries=-1, on_row=print)
    with pytest.raises(InvalidInputError, match=r"^jobs must be an integer >= 1; got 0$"):
        run_ray([_quick(1.0)], tmp_path, retries=0, on_row=print, jobs=0)
    monkeypatch.setitem(sys.modules, "ray", None)  # `import ray` raises ImportError
    with pytest.raises(InvalidInputError) as error:
        run_ray([_quick(1.0)], tmp_path, retries=0, on_row=print)
    assert str(error.value) == RAY_MISSING


def test_importing_exactrl_and_its_sweeps_does_not_import_ray() -> None:
    code = "import sys, exactrl, exactrl.sweep, exactrl.sweep_ray; print('ray' in sys.modules)"
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True)
    assert out.stdout.strip() == "False"


def test_an_instance_it_starts_is_checked_and_shut_down(tmp_path) -> None:
    # A fresh process (no Ray in it): run_ray starts the instance itself, refuses a cell no node
    # can hold before running anything, and shuts down what it started, error or not.
    code = f"""
import ray
from exactrl.errors import InvalidInputError
from exactrl.sweep import Cell, Resources
from exactrl.sweep_ray import run_ray
huge = Cell("solve", "vi", "nchain", (), None, Resources(cpus=1000))
try:
    run_ray([huge], {str(tmp_path)!r}, retries=0, on_row=print)
except InvalidInputError as error:
    print("refused:", error)
import os
import re
print("after the error:", ray.is_initialized(), os.listdir({str(tmp_path)!r}))
rows = []
run_ray([Cell("solve", "vi", "nchain", (), None)], {str(tmp_path)!r}, retries=0, on_row=rows.append)
print("row:", rows[0]["status"], "after the run:", ray.is_initialized())
"""
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=120)
    lines = out.stdout.splitlines()
    assert out.returncode == 0, out.stderr[-2000:]
    assert lines[0].startswith("refused: cell ") and "asks for cpus = 1000, gpus = 0" in lines[0]
    assert lines[1:] == ["after the error: False []", "row: ok after the run: False"]


def test_an_address_where_no_cluster_answers_is_refused_at_once(tmp_path) -> None:
    # ray.init would retry it for minutes; the CLI says so in one line, exit 2, before any cell
    sweep = tmp_path / "s.toml"
    sweep.write_text('command = "solve"\nalgorithm = "vi"\nenv = "nchain"\n')
    argv = [sys.executable, "-m", "exactrl", "sweep", str(sweep), "--out", str(tmp_path / "out")]
    argv += ["--engine", "ray", "--address", "127.0.0.1:1"]
    start = time.monotonic()
    out = subprocess.run(argv, capture_output=True, text=True, timeout=60)
    assert time.monotonic() - start < 30
    assert out.returncode == 2 and out.stdout == ""
    assert out.stderr.count("\n") == 1 and "Traceback" not in out.stderr
    assert "--address '127.0.0.1:1': no Ray cluster answers there (" in out.stderr
    assert not (tmp_path / "out" / "results.csv").exists()
    with pytest.raises(InvalidInputError, match=re.escape("ray://127.0.0.1:1")):
        check_address("ray://127.0.0.1:1")
