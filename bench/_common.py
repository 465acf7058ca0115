"""What the benchmark scripts share: a capped run in a forked child, and the machine description."""

from __future__ import annotations

import importlib
import importlib.metadata
import multiprocessing as mp
import os
import platform
import re
import time
import traceback
from collections.abc import Callable


def _child(conn, func: Callable, args: tuple) -> None:
    start = time.perf_counter()
    try:
        conn.send(("ok", func(*args)))
    except Exception as exc:  # the error is the result: report it, never crash the benchmark
        message = " ".join(f"{type(exc).__name__}: {exc}".split())
        conn.send(("error", message, time.perf_counter() - start, traceback.format_exc()))
    conn.close()


def run_capped(func: Callable, args: tuple, cap: float) -> tuple:
    """``func(*args)`` in a forked child, killed after ``cap`` seconds.

    Returns ``("ok", value)``, ``("cap",)`` or ``("error", message, seconds, traceback)``.
    """
    ctx = mp.get_context("fork")
    parent, child = ctx.Pipe(duplex=False)
    proc = ctx.Process(target=_child, args=(child, func, args))
    proc.start()
    child.close()
    result: tuple = ("cap",)
    if parent.poll(cap):
        try:
            result = parent.recv()
        except EOFError:
            result = ("error", "the child died (out of memory?)", float("nan"), "")
    proc.kill()
    proc.join()
    return result


def machine(*packages: str) -> list[str]:
    """Markdown lines: CPU model, cores, memory, load average; Python and package versions."""
    model = "unknown"
    try:
        with open("/proc/cpuinfo") as f:
            model = next(
                (line.split(":", 1)[1].strip() for line in f if line.startswith("model name")),
                model,
            )
    except OSError:
        pass
    memory = "unknown"
    try:
        with open("/proc/meminfo") as f:
            memory = f"{int(f.readline().split()[1]) / 2**20:.1f} GiB"
    except (OSError, ValueError, IndexError):
        pass
    try:
        load = os.getloadavg()[0]
    except OSError:
        load = float("nan")
    versions = ", ".join(f"{name} {_version(name)}" for name in packages)
    return [
        f"- CPU: {model}, {os.cpu_count()} logical cores, {memory} RAM, "
        f"load average at start {load:.2f}",
        f"- Python {platform.python_version()}, {versions}",
    ]


def _version(package: str) -> str:
    """The package's ``__version__``, else its installed distribution's (highspy has no
    ``__version__``), else "?"."""
    version = getattr(importlib.import_module(package), "__version__", None)
    if version is None:
        try:
            version = importlib.metadata.version(package)
        except importlib.metadata.PackageNotFoundError:
            version = "?"
    return str(version)


def _markers(name: str) -> tuple[str, str]:
    return f"<!-- {name} -->", f"<!-- /{name} -->"


def update_section(path: str, name: str, lines: list[str]) -> None:
    """Put ``lines`` into the Markdown file ``path`` between the markers of section ``name``.

    An existing section of that name is replaced, else the section is appended; the rest of the
    file is kept (several benchmark scripts share ``results.md``).
    """
    begin, end = _markers(name)
    block = "\n".join([begin, *lines, end])
    text = ""
    if os.path.exists(path):
        with open(path) as f:
            text = f.read()
    if begin in text and end in text:
        head, _, rest = text.partition(begin)
        text = head + block + rest.partition(end)[2]
    else:
        text = text.rstrip("\n") + ("\n\n" if text else "") + block + "\n"
    with open(path, "w") as f:
        f.write(text)


def kept_sections(path: str) -> str:
    """The marked sections (:func:`update_section`) of ``path``, for a script that rewrites it."""
    if not os.path.exists(path):
        return ""
    with open(path) as f:
        text = f.read()
    found = re.finditer(r"^<!-- ([\w-]+) -->\n.*?^<!-- /\1 -->$", text, re.DOTALL | re.MULTILINE)
    return "".join("\n" + match.group(0) + "\n" for match in found)
