"""Atomic writes: no reader (nor a crash) sees half a file; a failed write keeps the old one.

The data goes to a temporary file in the target's folder and is moved over the target with
:func:`os.replace`, which is atomic on POSIX and Windows within one file system. The file gets the
mode a plain :func:`open` would give it: that of the file it replaces, or ``0o666`` less the
umask for a new one (:func:`tempfile.mkstemp` alone would leave ``0o600``). Errors name the
user's path, never the temporary one.
"""

from __future__ import annotations

import contextlib
import os
import stat
import tempfile
from collections.abc import Iterator
from typing import IO

from exactrl.errors import InvalidInputError

__all__ = ["atomic_open", "check_target"]


def _mode_for(path: str) -> int:
    """The permission bits ``open(path, "w")`` would leave: the old file's, or 0o666 & ~umask."""
    try:
        return stat.S_IMODE(os.stat(path).st_mode)
    except OSError:
        pass
    umask = os.umask(0o022)  # the only portable way to read the umask is to set it
    os.umask(umask)
    return 0o666 & ~umask


def check_target(path: str) -> str:
    """Refuse a file name that cannot be written (empty, a folder, or in a folder that does not
    exist) with one line; return the folder it will be written in.

    >>> check_target("")  # doctest: +ELLIPSIS
    Traceback (most recent call last):
    ...
    exactrl.errors.InvalidInputError: cannot write to an empty file name; ...
    """
    if not path.strip():
        raise InvalidInputError("cannot write to an empty file name; give a path such as out.npz")
    if os.path.isdir(path) or path.endswith((os.sep, os.altsep or os.sep)):
        raise InvalidInputError(
            f"cannot write {path!r}: it names a folder; give a file name in it, e.g. "
            f"{os.path.join(path, 'out.json')!r}"
        )
    folder = os.path.dirname(os.path.abspath(path))
    if not os.path.isdir(folder):
        raise InvalidInputError(f"cannot write {path!r}: the folder {folder!r} does not exist")
    return folder


@contextlib.contextmanager
def atomic_open(path: str | os.PathLike, mode: str = "wb") -> Iterator[IO]:
    """Open a temporary file beside ``path``; on success move it onto ``path``, else delete it.

    Raises
    ------
    InvalidInputError
        ``path`` is empty, names a folder, or lies in a folder that does not exist.
    OSError
        The write or the move failed (its ``filename`` is ``path``).

    Examples
    --------
    >>> import pathlib, tempfile
    >>> target = pathlib.Path(tempfile.mkdtemp()) / "out.txt"
    >>> with atomic_open(target, "w") as handle:
    ...     _ = handle.write("done")
    >>> target.read_text()
    'done'
    """
    if mode not in ("w", "wb"):
        raise ValueError(f"atomic_open writes whole files: mode must be 'w' or 'wb'; got {mode!r}")
    path = os.fspath(path)
    folder = check_target(path)
    permissions = _mode_for(path)
    try:
        handle, temporary = tempfile.mkstemp(dir=folder, prefix=".exactrl-", suffix=".tmp")
    except OSError as error:  # e.g. a folder without write permission: name the user's path
        raise OSError(error.errno, error.strerror, path) from None
    try:
        with os.fdopen(handle, mode, **({"encoding": "utf-8"} if mode == "w" else {})) as file:
            os.chmod(temporary, permissions)
            yield file
            file.flush()
            os.fsync(file.fileno())  # on disk before it replaces the old file: a crash keeps one
        os.replace(temporary, path)
    except BaseException as error:
        if os.path.exists(temporary):
            os.unlink(temporary)
        if isinstance(error, OSError) and error.filename == temporary:
            raise OSError(error.errno, error.strerror, path) from None
        raise
