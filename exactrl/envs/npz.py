r"""MDPs as ``.npz`` files (what ``exactrl export`` writes and ``ENV = PATH.npz`` reads).

Keys of the file (``DESIGN.md``):

=====================================  =======================================================
``r``                                  expected reward, float (S, A) — required
``nu0``                                initial distribution (S,) — optional, uniform if absent
``gamma``                              discount, a 0-d array — optional, 0.99 if absent
``P``                                  dense kernel (S, A, S) — or (not and) the CSR arrays
``P_data, P_indices, P_indptr``        CSR of the (S·A, S) matrix, row ``s*A + a``
``P_shape``                            ``(S·A, S)`` — optional with the CSR arrays
``R`` or ``R_data, R_indices, ...``    next-state reward, same forms as ``P`` — optional
``name``                               a 0-d string — optional
``action_mask``                        bool (S, A), False = infeasible action — optional
=====================================  =======================================================

:func:`save_npz` always writes the CSR form, so a :math:`10^6`-state MDP round-trips without a
dense array; it writes atomically (a temporary file in the target's directory, then
:func:`os.replace`), so a reader never sees half a file. :func:`load_npz` reads with
``allow_pickle=False``: a file can hold only arrays, never code. Every numeric array must hold
real numbers (a complex or string array is an error, never cast), and a kernel must come in
exactly one form: a file with both ``P`` and ``P_data, ...`` is refused, since the two could
disagree. :func:`missing_defaults` names the optional keys a file lacks, so that the command line
can say which defaults it used.
"""

from __future__ import annotations

import os
import zipfile

import numpy as np
import scipy.sparse as sp

from exactrl._atomic import atomic_open
from exactrl.envs._base import DEFAULT_GAMMA
from exactrl.errors import InvalidInputError
from exactrl.mdp import TabularMDP, as_real_array

__all__ = ["OPTIONAL_DEFAULTS", "load_npz", "missing_defaults", "read_arrays", "save_npz"]

#: The optional keys of an MDP file and what :func:`load_npz` uses where one is absent.
OPTIONAL_DEFAULTS = {
    "gamma": f"gamma = {DEFAULT_GAMMA:g}",
    "nu0": "the uniform initial distribution",
}

_CSR_PARTS = ("data", "indices", "indptr")


def save_npz(mdp: TabularMDP, path: str | os.PathLike, *, compress: bool = False) -> None:
    """Write ``mdp`` to ``path`` (exactly that name; no suffix is added), atomically.

    Parameters
    ----------
    mdp : TabularMDP
    path : str or PathLike
    compress : bool
        Use zip deflate (smaller, several times slower for large MDPs).

    Examples
    --------
    >>> import os, tempfile
    >>> from exactrl.envs.nchain import nchain
    >>> folder = tempfile.mkdtemp()
    >>> save_npz(nchain(), os.path.join(folder, "chain.npz"))
    >>> load_npz(os.path.join(folder, "chain.npz")).describe()
    'nchain(n=5, slip=0.2, small=2, large=10): S = 5, A = 2, nnz(P) = 20, gamma = 0.99'
    """
    if not isinstance(mdp, TabularMDP):
        raise InvalidInputError(f"save_npz needs a TabularMDP; got {type(mdp).__name__}")
    path = os.fspath(path)
    arrays: dict[str, np.ndarray] = {
        "r": np.asarray(mdp.r),
        "nu0": np.asarray(mdp.nu0),
        "gamma": np.asarray(mdp.gamma, dtype=np.float64),
        "name": np.asarray(str(mdp.name)),
    }
    if mdp.has_infeasible:  # (r is -inf there too; the mask says so explicitly)
        arrays["action_mask"] = np.asarray(mdp.actions)
    for key, matrix in (("P", mdp.P), ("R", mdp.R)):
        if matrix is None:
            continue
        for part in _CSR_PARTS:
            arrays[f"{key}_{part}"] = np.asarray(getattr(matrix, part))
        arrays[f"{key}_shape"] = np.asarray(matrix.shape, dtype=np.int64)
    with atomic_open(path, "wb") as file:
        (np.savez_compressed if compress else np.savez)(file, **arrays)


def _real(arrays, key: str, path: str) -> np.ndarray:
    """The file's array ``key`` as float64; InvalidMDPError naming the file unless it is real."""
    return as_real_array(f"{path}: {key}", arrays[key])


def _matrix(arrays, key: str, path: str, S: int, A: int):
    """``key`` (P or R) in dense or CSR form from the file, or None when absent."""
    present = [part for part in _CSR_PARTS if f"{key}_{part}" in arrays]
    if key in arrays and present:
        raise InvalidInputError(
            f"{path}: holds {key} twice, dense as {key} and as the CSR arrays "
            f"{', '.join(f'{key}_{part}' for part in present)}; keep one form (exactrl export "
            "writes the CSR one)"
        )
    if key in arrays:
        dense = _real(arrays, key, path)
        if dense.shape != (S, A, S):
            raise InvalidInputError(
                f"{path}: {key} must have shape (S, A, S) = ({S}, {A}, {S}) to match r; "
                f"got {dense.shape}"
            )
        return dense
    if not present:
        return None
    if len(present) < len(_CSR_PARTS):
        missing = [f"{key}_{p}" for p in _CSR_PARTS if p not in present]
        raise InvalidInputError(
            f"{path}: the CSR form of {key} needs {key}_data, {key}_indices, {key}_indptr; "
            f"missing {', '.join(missing)}"
        )
    data = _real(arrays, f"{key}_data", path)
    indices, indptr = arrays[f"{key}_indices"], arrays[f"{key}_indptr"]
    expected = (S * A, S)
    if f"{key}_shape" in arrays:
        stored = arrays[f"{key}_shape"]
        if not np.issubdtype(stored.dtype, np.integer):
            raise InvalidInputError(
                f"{path}: {key}_shape must be integers (S*A, S); got dtype {stored.dtype}"
            )
        shape = tuple(int(v) for v in stored.ravel())
        if shape != expected:
            raise InvalidInputError(
                f"{path}: {key}_shape must be (S*A, S) = {expected} to match r of shape "
                f"({S}, {A}); got {shape}"
            )
    for name, array in ((f"{key}_indices", indices), (f"{key}_indptr", indptr)):
        if array.ndim != 1 or not np.issubdtype(array.dtype, np.integer):
            raise InvalidInputError(
                f"{path}: {name} must be a 1-D integer array; got dtype {array.dtype}, "
                f"shape {array.shape}"
            )
    if indptr.shape != (S * A + 1,):
        raise InvalidInputError(
            f"{path}: {key}_indptr must have shape (S*A + 1,) = ({S * A + 1},) for r of shape "
            f"({S}, {A}); got {indptr.shape}"
        )
    nnz = int(indptr[-1])
    if data.shape != (nnz,) or indices.shape != (nnz,):
        raise InvalidInputError(
            f"{path}: {key}_data and {key}_indices must have shape ({key}_indptr[-1],) = "
            f"({nnz},); got {data.shape} and {indices.shape}"
        )
    if indptr[0] != 0 or np.any(np.diff(indptr) < 0):
        raise InvalidInputError(f"{path}: {key}_indptr must start at 0 and never decrease")
    if nnz and (indices.min() < 0 or indices.max() >= S):
        raise InvalidInputError(
            f"{path}: {key}_indices must lie in [0, {S - 1}]; got values in "
            f"[{indices.min()}, {indices.max()}]"
        )
    return sp.csr_matrix((data, indices, indptr), shape=expected)


def read_arrays(path: str, *, what: str, writer: str) -> dict[str, np.ndarray]:
    """The named arrays of the ``.npz`` file at ``path`` (``allow_pickle=False``).

    Every failure is one InvalidInputError that starts with the path: no such file (``what`` it
    should be), a single array instead of an archive (``writer`` makes the right kind), or an
    unreadable file.
    """
    if not os.path.isfile(path):
        raise InvalidInputError(f"no such file: {path!r}; give the path of {what}")
    try:
        archive = np.load(path, allow_pickle=False)
        if not isinstance(archive, np.lib.npyio.NpzFile):
            raise InvalidInputError(
                f"{path}: holds a single array, not an .npz archive of named arrays; "
                f"write it with {writer}"
            )
        with archive:
            return {key: archive[key] for key in archive.files}
    except InvalidInputError:
        raise
    except (OSError, ValueError, zipfile.BadZipFile, EOFError) as error:
        raise InvalidInputError(f"{path}: not a readable .npz file of arrays: {error}") from None


def missing_defaults(path: str | os.PathLike) -> dict[str, str]:
    """The optional keys (:data:`OPTIONAL_DEFAULTS`) the MDP file at ``path`` lacks, each with
    the default :func:`load_npz` uses for it; ``{}`` for a file that is not a readable archive
    (:func:`load_npz` then says why).

    Reads only the archive's directory, not its arrays.
    """
    try:
        with np.load(os.fspath(path), allow_pickle=False) as archive:
            files = set(archive.files)
    except (OSError, ValueError, AttributeError, zipfile.BadZipFile, EOFError):
        return {}
    return {key: default for key, default in OPTIONAL_DEFAULTS.items() if key not in files}


def load_npz(path: str | os.PathLike, *, gamma: float | None = None) -> TabularMDP:
    """Read an MDP written by :func:`save_npz` (or by hand, see the module docstring).

    Parameters
    ----------
    path : str or PathLike
    gamma : float, optional
        Overrides the file's discount.

    Raises
    ------
    InvalidInputError
        A missing or unreadable file, a missing key, an array of the wrong shape (naming the key
        and the shape), or a kernel given both dense and as CSR arrays;
        :class:`~exactrl.errors.InvalidMDPError` for an array that does not hold real numbers
        (complex, strings) or arrays that break a rule of :class:`~exactrl.TabularMDP`.

    Examples
    --------
    >>> load_npz("no/such/file.npz")
    Traceback (most recent call last):
    ...
    exactrl.errors.InvalidInputError: no such file: 'no/such/file.npz'; \
give the path of an .npz file written by save_npz or exactrl export
    """
    path = os.fspath(path)
    arrays = read_arrays(
        path,
        what="an .npz file written by save_npz or exactrl export",
        writer="save_npz or numpy.savez",
    )

    if "r" not in arrays:
        raise InvalidInputError(
            f"{path}: missing key 'r' (expected reward, shape (S, A)); keys present: "
            f"{', '.join(sorted(arrays)) or 'none'}"
        )
    r = _real(arrays, "r", path)
    if r.ndim != 2 or 0 in r.shape:
        raise InvalidInputError(f"{path}: r must have shape (S, A) with S, A >= 1; got {r.shape}")
    S, A = r.shape
    P = _matrix(arrays, "P", path, S, A)
    if P is None:
        raise InvalidInputError(
            f"{path}: missing the transition kernel: give P (S, A, S) or the CSR arrays "
            "P_data, P_indices, P_indptr of the (S*A, S) matrix"
        )
    R = _matrix(arrays, "R", path, S, A)
    nu0 = _real(arrays, "nu0", path) if "nu0" in arrays else None
    if nu0 is not None and nu0.shape != (S,):
        raise InvalidInputError(f"{path}: nu0 must have shape (S,) = ({S},); got {nu0.shape}")
    if gamma is None:
        stored = arrays.get("gamma")
        if stored is not None and stored.dtype.kind not in "iuf":
            raise InvalidInputError(
                f"{path}: gamma must be a real number in [0, 1]; got dtype {stored.dtype}"
            )
        if stored is not None and stored.size != 1:
            raise InvalidInputError(f"{path}: gamma must be a scalar; got shape {stored.shape}")
        gamma = DEFAULT_GAMMA if stored is None else float(stored.ravel()[0])
    stored_name = arrays.get("name")
    name = str(stored_name) if stored_name is not None and stored_name.ndim == 0 else path
    mask = arrays.get("action_mask")
    if mask is not None and (mask.shape != (S, A) or mask.dtype != bool):
        raise InvalidInputError(
            f"{path}: action_mask must be a bool array of shape (S, A) = ({S}, {A}) (False = "
            f"infeasible); got dtype {mask.dtype}, shape {mask.shape}"
        )
    return TabularMDP(P=P, r=r, gamma=gamma, nu0=nu0, R=R, name=name, actions=mask)
