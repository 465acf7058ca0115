"""The results table of a sweep: one CSV file, one row per finished cell, readable at every
moment, whatever kills the process writing it.

Format
------
RFC 4180 CSV (:mod:`csv`, ``lineterminator="\\n"``): a header line, then one line per row. The
columns are the union of the rows' keys in the order they first appeared. Values are written so
that :func:`read_table` gives them back: ``None`` as an empty field, ``True`` / ``False`` as
``true`` / ``false``, an int as its decimal digits, a float as its ``repr`` (shortest round-trip:
the same float comes back, ``nan`` and ``inf`` included) and a string as itself (a string that
would read back as another type, e.g. ``"1.5"`` or ``"true"``, is refused, and so is one with a
line break: a row is one line, so that an interrupted append can only cut the last line).

Writes
------
Only the process that runs the sweep writes (the workers return their rows to it).
:meth:`Table.append` of a row whose keys are all in the header appends one line with a
single :func:`os.write` to a file opened with ``O_APPEND``, then :func:`os.fsync`: an
interruption leaves at most a last line without its newline, which :func:`read_table` skips and
the next append first cuts off. A row with a new column rewrites the whole file, the header
extended, atomically (:func:`exactrl._atomic.atomic_open`): a reader sees the old file or the new
one. So no row is ever half there: a reader at any moment gets every complete row, and a row is
complete once :meth:`Table.append` returns.
"""

from __future__ import annotations

import csv
import io
import os
from collections.abc import Iterable, Mapping

from exactrl._atomic import atomic_open
from exactrl.errors import InvalidInputError

__all__ = ["Table", "drop_rows", "format_value", "is_number", "parse_value", "read_table"]

Value = str | int | float | bool | None


def format_value(value: Value) -> str:
    """The CSV field of one value (module docstring); :func:`parse_value` inverts it.

    >>> [format_value(v) for v in (None, True, 3, 0.1, float("nan"), "nchain")]
    ['', 'true', '3', '0.1', 'nan', 'nchain']
    """
    if value is None:
        return ""
    if isinstance(value, bool):
        return "true" if value else "false"
    if isinstance(value, int):
        return str(value)
    if isinstance(value, float):
        return repr(value)
    if isinstance(value, str):
        if "\n" in value or "\r" in value:
            raise InvalidInputError(
                f"the table holds one line per row: the string {value!r} has a line break; "
                "join its lines first"
            )
        if parse_value(value) != value:
            raise InvalidInputError(
                f"the table cannot hold the string {value!r}: it would read back as "
                f"{parse_value(value)!r}; give it as a number, or a name that is not one"
            )
        return value
    raise InvalidInputError(
        f"a table value must be a number, a bool, a string or None; got {type(value).__name__} "
        f"{value!r}"
    )


def holds(value: Value) -> bool:
    r"""Whether the table can hold ``value`` (:func:`format_value` would accept it).

    >>> [holds(v) for v in (1.5, "nchain", "1.5", "two\nlines", [1])]
    [True, True, False, False, False]
    """
    try:
        format_value(value)
    except InvalidInputError:
        return False
    return True


def parse_value(text: str) -> Value:
    """The value of one CSV field: ``""`` None, ``true``/``false`` bools, then int, float, str.

    >>> [parse_value(t) for t in ("", "false", "-7", "1e-3", "nchain")]
    [None, False, -7, 0.001, 'nchain']
    >>> parse_value("nan") != parse_value("nan")  # NaN
    True
    """
    if text == "":
        return None
    if text in ("true", "false"):
        return text == "true"
    try:
        return int(text)
    except ValueError:
        pass
    try:
        return float(text)
    except ValueError:
        return text


def _line(values: Iterable[str]) -> str:
    buffer = io.StringIO()
    csv.writer(buffer, lineterminator="\n").writerow(list(values))
    return buffer.getvalue()


def _complete_bytes(path: str) -> bytes:
    """The file's bytes up to its last newline (an interrupted append's tail dropped, even one
    cut inside a multi-byte character)."""
    with open(path, "rb") as f:
        data = f.read()
    return data[: data.rfind(b"\n") + 1]


def _complete_text(path: str) -> str:
    """The file's text up to its last newline."""
    return _complete_bytes(path).decode("utf-8")


def read_table(path: str | os.PathLike) -> list[dict[str, Value]]:
    """Every complete row of the table at ``path`` (a missing file: none), values typed back.

    A row's missing trailing fields (columns added after it was written) are ``None``. Rows
    with a ``cell_id`` already seen are dropped (the first one is kept).

    >>> import tempfile
    >>> with tempfile.TemporaryDirectory() as d:
    ...     table = Table(os.path.join(d, "results.csv"))
    ...     table.append({"cell_id": "a", "alpha": 0.5})
    ...     table.append({"cell_id": "b", "alpha": 2.0, "status": "ok"})
    ...     read_table(table.path)
    [{'cell_id': 'a', 'alpha': 0.5, 'status': None}, {'cell_id': 'b', 'alpha': 2.0, 'status': 'ok'}]
    """
    path = os.fspath(path)
    if not os.path.exists(path):
        return []
    lines = list(csv.reader(io.StringIO(_complete_text(path), newline="")))
    if not lines:
        return []
    header, rows, seen = lines[0], [], set()
    for number, fields in enumerate(lines[1:], start=2):
        if len(fields) > len(header):
            raise InvalidInputError(
                f"{path}: line {number} has {len(fields)} fields but the header {len(header)}; "
                "the file was edited by hand: repair it or start the sweep in another folder"
            )
        row = {key: parse_value(text) for key, text in zip(header, fields, strict=False)}
        row.update({key: None for key in header[len(fields) :]})
        key = row.get("cell_id")
        if key is not None and key in seen:
            continue
        seen.add(key)
        rows.append(row)
    return rows


class Table:
    """The results table at ``path``, appended to row by row (module docstring).

    Parameters
    ----------
    path : str or PathLike
        The CSV file; made at the first :meth:`append` (its folder must exist).
    """

    def __init__(self, path: str | os.PathLike) -> None:
        self.path = os.fspath(path)
        self.columns: list[str] = []
        if os.path.exists(self.path):
            text = _complete_text(self.path)
            first = next(csv.reader(io.StringIO(text, newline="")), [])
            self.columns = list(first)

    def append(self, row: Mapping[str, Value]) -> None:
        """Add ``row`` to the table; complete on disk when this returns."""
        fields = {key: format_value(value) for key, value in row.items()}
        new = [key for key in fields if key not in self.columns]
        if new or not os.path.exists(self.path):
            self._rewrite(self.columns + new, fields)
            return
        data = _line(fields.get(key, "") for key in self.columns).encode("utf-8")
        fd = os.open(self.path, os.O_RDWR | os.O_APPEND)
        try:
            size = os.fstat(fd).st_size
            if size and os.pread(fd, 1, size - 1) != b"\n":
                # an interrupted append's tail (rare): cut it off first
                os.ftruncate(fd, len(_complete_bytes(self.path)))
            view = memoryview(data)
            while view:  # a write may take fewer bytes than given (a full disk, a signal)
                view = view[os.write(fd, view) :]
            os.fsync(fd)
        finally:
            os.close(fd)

    def _rewrite(self, columns: list[str], fields: dict[str, str]) -> None:
        old = []
        if os.path.exists(self.path):
            old = list(csv.reader(io.StringIO(_complete_text(self.path), newline="")))[1:]
        with atomic_open(self.path, "w") as f:
            f.write(_line(columns))
            for values in old:
                f.write(_line(values + [""] * (len(columns) - len(values))))
            f.write(_line(fields.get(key, "") for key in columns))
        self.columns = columns


def drop_rows(path: str | os.PathLike, cell_ids: Iterable[str]) -> int:
    """Remove the rows whose ``cell_id`` is in ``cell_ids`` from the table at ``path``, in one
    atomic rewrite (a reader sees the old table or the new one); return how many went.

    >>> import tempfile
    >>> with tempfile.TemporaryDirectory() as d:
    ...     table = Table(os.path.join(d, "results.csv"))
    ...     for key in "abc":
    ...         table.append({"cell_id": key, "status": "ok"})
    ...     removed = drop_rows(table.path, {"b", "z"})
    ...     removed, [row["cell_id"] for row in read_table(table.path)]
    (1, ['a', 'c'])
    """
    path, drop = os.fspath(path), set(cell_ids)
    if not drop or not os.path.exists(path):
        return 0
    lines = list(csv.reader(io.StringIO(_complete_text(path), newline="")))
    if not lines:
        return 0
    header = lines[0]
    column = header.index("cell_id") if "cell_id" in header else None
    if column is None:
        return 0
    kept = [f for f in lines[1:] if not (len(f) > column and f[column] in drop)]
    removed = len(lines) - 1 - len(kept)
    if removed:
        with atomic_open(path, "w") as f:
            f.write(_line(header))
            for values in kept:
                f.write(_line(values))
    return removed


def is_number(value: Value) -> bool:
    """Whether a table value is a number (an int or a float, NaN included; not a bool).

    >>> [is_number(v) for v in (1, 0.5, float("nan"), True, None, "x")]
    [True, True, True, False, False, False]
    """
    return isinstance(value, int | float) and not isinstance(value, bool)
