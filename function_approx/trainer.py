r"""The one training loop: batches, updates, evaluation, logging, timing, checkpoints, resume.

Each step draws a batch from the source (:mod:`function_approx.data`), calls the learner's
:meth:`~function_approx.learners.base.Learner.update`, then
:meth:`~function_approx.learners.base.Learner.end_step` (schedules, targets). Every
``log_every`` steps a row goes to ``metrics.csv`` (the losses; every ``eval_every`` steps also the
evaluation's numbers; always the seconds spent sampling, updating and evaluating so far); every
``checkpoint_every`` steps, and at the end, a checkpoint.

A run folder
------------
``config.json``
    The algorithm, environment, dataset, the config, the versions and the git commit.
``metrics.csv``
    One wide row per log step (a column per logged name; blank where a row has no value).
``summary.json``
    The last row, the totals, the time split.
``checkpoints/last.pt``
    Networks, targets, optimizers, schedules, the step, the data source's generator, the global
    torch RNG and the rows logged so far: with it a run killed at any moment (even by SIGKILL:
    every file is written atomically, :mod:`exactrl._atomic`) and resumed ends bit-identical to an
    uninterrupted one on CPU, timing columns apart.
``checkpoints/step-K.pt``
    With ``keep_checkpoints``: a copy of the checkpoint at every evaluation step K, so that a
    policy (and, online, the replay buffer) of any evaluated step can be read afterwards
    (``bench/make_halfcheetah.py`` picks the one third of the final return from them).
"""

from __future__ import annotations

import csv
import dataclasses
import io
import json
import math
import os
import platform
import subprocess
import time
from collections.abc import Callable
from pathlib import Path
from typing import Any, TextIO

import torch

from exactrl._atomic import atomic_open
from exactrl.errors import InvalidInputError

__all__ = ["CHECKPOINT", "Trainer", "kept_checkpoint", "versions"]

#: The checkpoint inside a run folder.
CHECKPOINT = os.path.join("checkpoints", "last.pt")


def kept_checkpoint(step: int) -> str:
    """The copy of the checkpoint at evaluation step ``step`` inside a run folder
    (``keep_checkpoints``): ``checkpoints/step-K.pt``.

    >>> kept_checkpoint(10000)
    'checkpoints/step-10000.pt'
    """
    return os.path.join("checkpoints", f"step-{int(step)}.pt")


#: Timing columns: the only ones that differ between a resumed and an uninterrupted run.
TIME_COLUMNS = ("time_s", "sample_s", "update_s", "eval_s")

Evaluator = Callable[[Any], dict[str, float]]


def versions() -> dict[str, str]:
    """Python, torch, numpy, exactrl and the git commit of the checkout (when there is one)."""
    import numpy

    import exactrl

    out = {
        "python": platform.python_version(),
        "torch": torch.__version__,
        "numpy": numpy.__version__,
        "exactrl": getattr(exactrl, "__version__", "unknown"),
    }
    try:
        commit = subprocess.run(
            ["git", "rev-parse", "HEAD"],
            cwd=Path(__file__).resolve().parent,
            capture_output=True,
            text=True,
            timeout=5,
            check=False,
        )
        if commit.returncode == 0:
            out["git_commit"] = commit.stdout.strip()
    except (OSError, subprocess.SubprocessError):
        pass
    return out


def _write_json(path: Path, value: Any) -> None:
    with atomic_open(path, "w") as f:
        json.dump(value, f, indent=2, sort_keys=True, allow_nan=True)
        f.write("\n")


def _write_csv(path: Path, rows: list[dict[str, Any]]) -> None:
    columns: list[str] = []
    for row in rows:
        columns += [k for k in row if k not in columns]
    text = io.StringIO()
    writer = csv.DictWriter(text, fieldnames=columns, lineterminator="\n")
    writer.writeheader()
    for row in rows:
        writer.writerow({k: (repr(v) if isinstance(v, float) else v) for k, v in row.items()})
    with atomic_open(path, "w") as f:
        f.write(text.getvalue())


def _differences(
    saved: dict[str, Any], mine: dict[str, Any], defaults: dict[str, Any] | None = None
) -> list[str]:
    """``"key saved, not mine"`` for each setting of a run folder that differs from ours. A field
    the saved config lacks (a run made before the field existed) counts as its default there."""
    out = []
    for key in ("algorithm", "env", "dataset"):
        if saved.get(key) != mine.get(key):
            out.append(f"{key} {json.dumps(saved.get(key))}, not {json.dumps(mine.get(key))}")
    old, new = dict(saved.get("config", {})), mine.get("config", {})
    for key, value in (defaults or {}).items():
        old.setdefault(key, value)
    for key in sorted(set(old) | set(new)):
        if old.get(key) != new.get(key):
            out.append(f"{key} {json.dumps(old.get(key))}, not {json.dumps(new.get(key))}")
    return out


class _Bar:
    """A one-line progress bar on a terminal; nothing off a terminal."""

    def __init__(self, total: int, stream: TextIO | None) -> None:
        self.total = total
        self.stream = stream if stream is not None and stream.isatty() else None
        self._last = 0.0

    def show(self, step: int, text: str = "", force: bool = False) -> None:
        if self.stream is None:
            return
        now = time.perf_counter()
        if not force and now - self._last < 0.2:
            return
        self._last = now
        width = 30
        filled = int(width * step / self.total)
        line = f"[{'#' * filled}{'.' * (width - filled)}] {step}/{self.total} {text}"
        self.stream.write("\r" + line[:100].ljust(100))
        self.stream.flush()

    def close(self) -> None:
        if self.stream is not None:
            self.stream.write("\n")
            self.stream.flush()


class Trainer:
    """Runs a learner on a batch source (module docstring).

    Parameters
    ----------
    learner : Learner
    source : ExpectedBatches or Minibatches
        Or any object with ``next()``, ``state_dict()`` and ``load_state_dict()``.
    evaluate : callable, optional
        ``evaluate(learner) -> {name: float}`` every ``eval_every`` steps and at the end.
    out : path, optional
        The run folder; nothing is written without one.
    meta : dict, optional
        What ``config.json`` records beside the config (algorithm, env, dataset, ...).
    keep_checkpoints : bool
        Also keep a copy of the checkpoint at every evaluation, ``checkpoints/step-K.pt``
        (:func:`kept_checkpoint`; a run folder is needed). An attribute, not a config field:
        it changes what is kept, never the training.
    """

    def __init__(
        self,
        learner,
        source,
        *,
        evaluate: Evaluator | None = None,
        out: str | os.PathLike | None = None,
        meta: dict[str, Any] | None = None,
        keep_checkpoints: bool = False,
    ) -> None:
        self.learner = learner
        self.source = source
        self.config = learner.config
        self.evaluate_fn = evaluate
        self.out = None if out is None else Path(out)
        self.meta = dict(meta or {})
        self.keep_checkpoints = keep_checkpoints
        self.step = 0
        self.rows: list[dict[str, Any]] = []
        self.timers = {"sample_s": 0.0, "update_s": 0.0, "eval_s": 0.0}
        self.last_eval: dict[str, float] = {}

    # ------------------------------------------------------------------ run folder

    def config_record(self) -> dict[str, Any]:
        return {**self.meta, "config": dataclasses.asdict(self.config), "versions": versions()}

    def prepare(self, resume: bool = False) -> None:
        """Create the run folder, or, with ``resume``, load its checkpoint.

        A folder that already holds a run is never overwritten: without ``resume`` that is an
        error; with it, its config must be the one given.
        """
        if self.out is None:
            return
        checkpoint = self.out / CHECKPOINT
        config_path = self.out / "config.json"
        if resume:
            saved = json.loads(config_path.read_text()) if config_path.exists() else None
            mine = json.loads(json.dumps(self.config_record(), allow_nan=True))
            if saved is not None:
                defaults = json.loads(
                    json.dumps(
                        {
                            f.name: f.default
                            for f in dataclasses.fields(self.config)
                            if f.default is not dataclasses.MISSING
                        }
                    )
                )
                differences = _differences(saved, mine, defaults)
                if differences:
                    raise InvalidInputError(
                        f"--resume: the run in {self.out} was made with "
                        f"{'; '.join(differences)}; give the same settings or another --out"
                    )
            if not checkpoint.exists():  # killed before its first checkpoint: start it again
                (self.out / "checkpoints").mkdir(parents=True, exist_ok=True)
                _write_json(config_path, self.config_record())
                return
            self.load(checkpoint)
            return
        if config_path.exists() or checkpoint.exists():
            raise InvalidInputError(
                f"--out {self.out} already holds a run; pass --resume to continue it, or choose "
                f"another folder"
            )
        (self.out / "checkpoints").mkdir(parents=True, exist_ok=True)
        _write_json(config_path, self.config_record())

    def state(self) -> dict[str, Any]:
        return {
            "format": 1,
            "step": self.step,
            "learner": self.learner.training_state(),
            "source": self.source.state_dict(),
            "torch_rng": torch.get_rng_state(),
            "rows": self.rows,
            "timers": self.timers,
            "last_eval": self.last_eval,
        }

    def save(self, path: str | os.PathLike | None = None) -> Path:
        """Write a checkpoint atomically (default: the run folder's ``checkpoints/last.pt``)."""
        if path is None:
            if self.out is None:
                raise InvalidInputError("Trainer.save needs a path (the trainer has no run folder)")
            path = self.out / CHECKPOINT
        path = Path(path)
        path.parent.mkdir(parents=True, exist_ok=True)
        with atomic_open(path, "wb") as f:
            torch.save(self.state(), f)
        return path

    def load(self, path: str | os.PathLike) -> None:
        """Restore everything from a checkpoint written by :meth:`save`."""
        state = torch.load(Path(path), map_location=self.learner.device, weights_only=False)
        self.step = state["step"]
        self.learner.load_training_state(state["learner"])
        self.source.load_state_dict(state["source"])
        torch.set_rng_state(state["torch_rng"])
        self.rows = state["rows"]
        self.timers = state["timers"]
        self.last_eval = state["last_eval"]

    # ------------------------------------------------------------------ the loop

    def evaluate(self) -> dict[str, float]:
        """The evaluator's numbers now (timed into ``eval_s``)."""
        if self.evaluate_fn is None:
            return {}
        start = time.perf_counter()
        self.learner.eval()
        try:
            with torch.no_grad():
                result = {k: float(v) for k, v in self.evaluate_fn(self.learner).items()}
        finally:
            self.learner.train()
        self.timers["eval_s"] += time.perf_counter() - start
        self.last_eval = result
        return result

    def fit(
        self,
        steps: int | None = None,
        *,
        progress: TextIO | None = None,
        stop: Callable[[int], bool] | None = None,
    ) -> dict[str, Any]:
        """Train to ``steps`` (default the config's) and return the summary.

        ``stop(step)``, called after every step, ends the loop early when it returns True (the
        tests use it to interrupt a run at a chosen step).
        """
        config = self.config
        total = config.steps if steps is None else steps
        bar = _Bar(total, progress)
        start = time.perf_counter() - sum(self.timers.values())
        losses: dict[str, torch.Tensor] = {}
        while self.step < total:
            t0 = time.perf_counter()
            batch = self.source.next()
            t1 = time.perf_counter()
            losses = self.learner.update(batch, self.step)
            self.learner.end_step()
            t2 = time.perf_counter()
            self.timers["sample_s"] += t1 - t0
            self.timers["update_s"] += t2 - t1
            self.step += 1
            last = self.step == total
            evaluated = False
            if self.step % config.log_every == 0 or last:
                row: dict[str, Any] = {"step": self.step}
                row.update({k: float(v) for k, v in losses.items()})
                if self.step % config.eval_every == 0 or last:
                    row.update(self.evaluate())
                    evaluated = True
                row["time_s"] = time.perf_counter() - start
                row.update(self.timers)
                self.rows.append(row)
                self._check_finite(row)
                if self.out is not None:
                    _write_csv(self.out / "metrics.csv", self.rows)
                bar.show(self.step, _bar_text(row), force=last)
            else:
                bar.show(self.step)
            if self.out is not None and (self.step % config.checkpoint_every == 0 or last):
                self.save()
            if self.out is not None and self.keep_checkpoints and evaluated:
                self.save(self.out / kept_checkpoint(self.step))
            if stop is not None and stop(self.step):
                break
        bar.close()
        summary = self.summary(time.perf_counter() - start)
        if self.out is not None and self.step >= total:
            _write_json(self.out / "summary.json", summary)
        return summary

    def _check_finite(self, row: dict[str, Any]) -> None:
        bad = [k for k, v in row.items() if isinstance(v, float) and math.isnan(v)]
        if bad:
            from exactrl.errors import SolverError

            raise SolverError(
                f"training diverged at step {self.step}: {bad[0]} is nan; lower --lr "
                f"(now {self.config.lr}) or use float64"
            )

    def summary(self, time_s: float) -> dict[str, Any]:
        last = self.rows[-1] if self.rows else {}
        return {
            **self.meta,
            "steps": self.step,
            "time_s": time_s,
            **{k: v for k, v in last.items() if k not in ("step", "time_s")},
            **self.timers,
            "steps_per_s": self.step / self.timers["update_s"] if self.timers["update_s"] else 0.0,
        }


def _bar_text(row: dict[str, Any]) -> str:
    keys = [k for k in row if k not in ("step", *TIME_COLUMNS)][:3]
    return " ".join(f"{k}={row[k]:.3g}" for k in keys)
