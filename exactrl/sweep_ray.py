r"""The Ray engine of a sweep: every cell a Ray task with the resources its file declares.

:func:`run_ray` has the signature of every sweep engine (:mod:`exactrl.sweep`): it runs
:func:`exactrl.sweep.execute_cell` for each cell as a task of a Ray cluster, or of a local Ray
instance (no network: ``ray.init()`` with no address starts one on this machine), and calls
``on_row(row)`` in the driver, in the order the cells finish. The driver alone writes the table.

Scheduling
----------
A cell with ``[resources] cpus = c, gpus = g`` is a task declared with ``num_cpus=c,
num_gpus=g``: Ray starts it on a node where ``c`` CPUs and ``g`` GPUs are free and holds them until
it ends, so the cells that run at one moment on a node never ask for more than it has (with
``cpus = 2`` on a 2-CPU instance the cells run one at a time). ``jobs`` caps the cells in flight
(submitted and not finished), whatever the cluster's size; ``None``: every cell is submitted at
once and Ray's scheduler alone decides.

Faults
------
A task is retried by Ray when its worker process or its node dies (SIGKILL, the kernel's OOM
killer, a lost node), at most ``retries`` times (``max_retries``). Each start of a cell is
counted by :func:`~exactrl.sweep.execute_cell` in ``DIR/attempts/<id>``, so a retried cell's row
says ``attempts = 2`` or more, and a retried ``train`` cell resumes from its last checkpoint in
``DIR/runs/<id>``. A cell whose retries are exhausted is a failed row, ``error = "worker died:
..."`` (Ray's reason), built as the local engine builds it (:func:`~exactrl.sweep.died_row`;
``exit_code`` 1: Ray does not report the dead worker's signal or status). A failed *command* is no
fault: its task returns the failed row that :func:`~exactrl.sweep.execute_cell` makes, and it is
not retried; an exception of the sweep itself in the worker (a full disk) is a failed row ``sweep
worker error: ...``, as in the local engine.

On a cluster of several machines, ``DIR`` must be a path that every node sees (a shared file
system) for the attempt counts and the checkpoints of retried ``train`` cells; the rows come back
to the driver through Ray whatever the file system.

Interrupts
----------
Ctrl-C in the driver (:class:`KeyboardInterrupt`), or any exception from ``on_row``, cancels
every outstanding task (``ray.cancel(force=True)`` stops the workers that run them), shuts down
the Ray instance if this call started it, and is raised again: every row already passed to
``on_row`` is kept, and rerunning the sweep resumes with the cells that have none.

Ray is an optional dependency (the ``ray`` extra): this module imports it only inside
:func:`run_ray`, so ``import exactrl.sweep_ray`` never loads it.
"""

from __future__ import annotations

import contextlib
import datetime
import json
import os
import socket
from collections.abc import Callable, Iterable, Sequence
from typing import Any

from exactrl.errors import InvalidInputError
from exactrl.sweep import (
    RAY_MISSING,
    Cell,
    Row,
    died_row,
    remove_running_leftovers,
    running_path,
    worker_execute,
)

__all__ = ["check_address", "infeasible", "run_ray"]

#: The exit code of a row whose worker died under Ray: Ray does not say how (signal or status).
DIED_EXIT_CODE = 1
#: Seconds to wait for cancelled tasks to end before their ``running`` files are removed.
CANCEL_WAIT_S = 5.0
#: Seconds a TCP connection to ``--address`` may take before the address is refused.
CONNECT_TIMEOUT_S = 5.0


def _import_ray():
    try:
        import ray
    except ImportError:
        raise InvalidInputError(RAY_MISSING) from None
    return ray


def _one_line(exc: BaseException, limit: int = 300) -> str:
    """``Type: message`` on one line, cut at ``limit`` characters (Ray's reasons run long)."""
    text = " ".join(f"{type(exc).__name__}: {exc}".split())
    return text if len(text) <= limit else text[: limit - 3] + "..."


def infeasible(cells: Iterable[Cell], nodes: Sequence[dict[str, Any]]) -> str | None:
    """The first cell no node can hold, as one line, or ``None`` when every cell fits one node.

    ``nodes`` are ``ray.nodes()``: a node can hold a cell when its total ``CPU`` and ``GPU``
    resources are at least the cell's ``cpus`` and ``gpus``. Ray would keep such a task pending
    for ever, waiting for a node that never comes; :func:`run_ray` checks it on an instance of
    this machine that it started or joined itself (a cluster's autoscaler may still add such a
    node).
    """
    totals = [node.get("Resources", {}) for node in nodes if node.get("Alive", True)]
    biggest_cpu = max((float(t.get("CPU", 0)) for t in totals), default=0.0)
    biggest_gpu = max((float(t.get("GPU", 0)) for t in totals), default=0.0)
    for cell in cells:
        cpus, gpus = float(cell.resources.cpus), float(cell.resources.gpus)
        if not any(
            float(t.get("CPU", 0)) >= cpus and float(t.get("GPU", 0)) >= gpus for t in totals
        ):
            return (
                f"cell {cell.id} asks for cpus = {cpus:g}, gpus = {gpus:g} but the largest node "
                f"of the Ray instance has {biggest_cpu:g} CPUs and {biggest_gpu:g} GPUs; lower "
                "[resources] in the sweep file or pass --address of a cluster with such a node"
            )
    return None


def check_address(address: str, timeout: float = CONNECT_TIMEOUT_S) -> None:
    """Refuse at once a ``HOST:PORT`` (or ``ray://HOST:PORT``) where nothing listens.

    ``ray.init`` retries such an address for minutes before it gives up; a TCP connection that is
    refused or times out after ``timeout`` seconds says the same at once. Other addresses
    (``"auto"``, ``"local"``) are left to Ray.

    >>> check_address("auto")  # nothing to check here
    """
    text = address.removeprefix("ray://")
    host, _, port = text.rpartition(":")
    if not host or not port.isdigit():
        return
    try:
        socket.create_connection((host.strip("[]"), int(port)), timeout=timeout).close()
    except OSError as exc:
        raise InvalidInputError(
            f"--address {address!r}: no Ray cluster answers there ({_one_line(exc)}); start one "
            "with `ray start --head`, give the address `ray status` prints on its head node, or "
            "leave --address out for a local instance"
        ) from None


def _init(ray, address: str | None) -> tuple[bool, bool]:
    """Connect to (or start) the Ray instance unless one is up.

    Returns whether this call started or joined one (then it shuts it down at the end) and
    whether that is this machine's own (no address, no ``RAY_ADDRESS``: a new local instance, or
    the one ``ray start --head`` left here), whose nodes no autoscaler grows.
    """
    if ray.is_initialized():
        return False, False
    if address is not None:
        check_address(address)
    try:
        ray.init(address=address, logging_level="warning")
    except (ConnectionError, ValueError, RuntimeError) as exc:
        where = f"the Ray cluster at {address!r}" if address else "a local Ray instance"
        raise InvalidInputError(
            f"could not start or reach {where}: {_one_line(exc)}; check the address "
            "(`ray status` on the head node prints it) or leave --address out for a local instance"
        ) from None
    return True, address is None and not os.environ.get("RAY_ADDRESS")


def run_ray(
    cells: Sequence[Cell],
    out_dir: str | os.PathLike,
    *,
    retries: int,
    on_row: Callable[[dict], None],
    jobs: int | None = None,
    address: str | None = None,
) -> None:
    """Run ``cells`` as Ray tasks; ``on_row(row)`` in this process as each one finishes.

    Parameters
    ----------
    cells : sequence of Cell
        The cells to run (those without a row; :func:`exactrl.sweep.run_sweep` picks them).
    out_dir : str or PathLike
        The sweep's folder (``DIR``), passed to :func:`~exactrl.sweep.execute_cell`.
    retries : int
        Ray's ``max_retries`` of each task: how many times a cell whose worker died is started
        again. After ``retries + 1`` tries the cell is a failed row ``"worker died: ..."``.
    on_row : callable
        Called with each row, in the driver only, in the order the cells finish.
    jobs : int, optional
        The most cells in flight at once; ``None``: all of them (Ray schedules them by their
        resources).
    address : str, optional
        ``ray.init(address=...)``: a cluster (``"auto"``, ``"ray://HOST:10001"``, ``"HOST:6379"``)
        or ``None`` for a new local instance (or the cluster of ``RAY_ADDRESS``). Not used when
        Ray is already initialized in this process.

    Raises
    ------
    InvalidInputError
        Ray is not installed, the cluster cannot be reached, a cell asks for more CPUs or GPUs than
        any node of a local instance has, or bad ``retries`` / ``jobs``.
    """
    if isinstance(retries, bool) or not isinstance(retries, int) or retries < 0:
        raise InvalidInputError(f"retries must be an integer >= 0; got {retries!r}")
    if jobs is not None and (isinstance(jobs, bool) or not isinstance(jobs, int) or jobs < 1):
        raise InvalidInputError(f"jobs must be an integer >= 1; got {jobs!r}")
    cells = list(cells)
    if not cells:
        return
    ray = _import_ray()
    out_dir = os.path.abspath(os.fspath(out_dir))
    started, local = _init(ray, address)
    try:
        if local and (problem := infeasible(cells, ray.nodes())):
            raise InvalidInputError(problem)
        task = ray.remote(worker_execute)
        waiting = list(reversed(cells))
        limit = jobs or len(cells)
        pending: dict[Any, Cell] = {}
        try:
            while waiting or pending:
                while waiting and len(pending) < limit:
                    cell = waiting.pop()
                    ref = task.options(
                        num_cpus=cell.resources.cpus,
                        num_gpus=cell.resources.gpus,
                        max_retries=retries,
                        retry_exceptions=False,
                    ).remote(cell, out_dir)
                    pending[ref] = cell
                refs = list(pending)
                ready, rest = ray.wait(refs, num_returns=1)
                if rest:  # every other task done by now, in the same round trip
                    more, _ = ray.wait(rest, num_returns=len(rest), timeout=0)
                    ready += more
                for ref in ready:
                    on_row(_finished(ray, ref, pending.pop(ref), out_dir))
        except BaseException:
            _cancel(ray, pending, out_dir)
            raise
    finally:
        if started:
            ray.shutdown()


def _cancel(ray, pending: dict[Any, Cell], out_dir: str) -> None:
    """Stop the outstanding tasks (their workers killed) and remove their ``running`` files."""
    for ref in pending:
        with contextlib.suppress(Exception):
            ray.cancel(ref, force=True)
    with contextlib.suppress(Exception):  # cancelled tasks end at once; never wait long
        ray.wait(list(pending), num_returns=len(pending), timeout=CANCEL_WAIT_S)
    for cell in pending.values():
        with contextlib.suppress(FileNotFoundError):
            os.remove(running_path(out_dir, cell.id))
    remove_running_leftovers(out_dir)  # every writer of the folder is cancelled now


def _finished(ray, ref, cell: Cell, out_dir: str) -> Row:
    """The row of a finished task: the cell's own, or a failed row when its worker died."""
    try:
        return ray.get(ref)
    except ray.exceptions.RayTaskError as exc:
        # the task raised past _execute (a KeyboardInterrupt in the worker): raised here as such
        raise exc.as_instanceof_cause() from None
    except ray.exceptions.RayError as exc:  # the worker or its node died, retries exhausted
        return died_row(
            cell, out_dir, _one_line(exc), DIED_EXIT_CODE, _last_wall_time(out_dir, cell)
        )


def _last_wall_time(out_dir: str, cell: Cell) -> float:
    """Seconds since the last attempt started, from the ``DIR/running/<id>.json`` its dead worker
    left (then removed); NaN where there is none (a worker lost before the cell started, or a
    ``DIR`` this machine does not share)."""
    path = running_path(out_dir, cell.id)
    try:
        with open(path, encoding="utf-8") as f:
            started = datetime.datetime.fromisoformat(json.load(f)["started_at"])
    except (OSError, ValueError, KeyError, TypeError):
        return float("nan")
    with contextlib.suppress(FileNotFoundError):
        os.remove(path)
    return (datetime.datetime.now(datetime.UTC) - started).total_seconds()
