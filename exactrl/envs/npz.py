r"""MDPs as ``.npz`` files (what ``exactrl export`` writes and ``ENV = PATH.npz`` reads).

Keys of the file (``DESIGN.md``):

=====================================  =======================================================
``r``                                  expected reward, float (S, A) — required
``nu0``                                initial distribution (S,) — optional, uniform if absent
``gamma``                              discount, a 0-d array — optional, 0.99 if absent
``P``                                  dense kernel (S, A, S) — or the CSR arrays below
``P_data, P_indices, P_indptr``        CSR of the (S·A, S) matrix, row ``s*A + a``
``P_shape``                            ``(S·A, S)`` — optional with the CSR arrays
``R`` or ``R_data, R_indices, ...``    next-state reward, same forms as ``P`` — optional
``name``                               a 0-d string — optional
``action_mask``                        bool (S, A), False = infeasible action — optional
=====================================  =======================================================

:func:`save_npz` always writes the CSR form, so a :math:`10^6`-state MDP round-trips without a
dense array; it writes atomically (a temporary file in the target's directory, then
:func:`os.replace`), so a reader never sees half a file. :func:`load_npz` reads with
``allow_pickle=False``: a file can hold only arrays, never code.
"""

from __future__ import annotations

import os
import zipfile

import numpy as np
import scipy.sparse as sp

from exactrl._atomic import atomic_open
from exactrl.envs._base import DEFAULT_GAMMA
from exactrl.errors import InvalidInputError
from exactrl.mdp import TabularMDP

__all__ = ["load_npz", "read_arrays", "save_npz"]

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


def _matrix(arrays, key: str, path: str, S: int, A: int):
    """``key`` (P or R) in dense or CSR form from the file, or None when absent."""
    if key in arrays:
        dense = arrays[key]
        if dense.shape != (S, A, S):
            raise InvalidInputError(
                f"{path}: {key} must have shape (S, A, S) = ({S}, {A}, {S}) to match r; "
                f"got {dense.shape}"
            )
        return dense
    present = [part for part in _CSR_PARTS if f"{key}_{part}" in arrays]
    if not present:
        return None
    if len(present) < len(_CSR_PARTS):
        missing = [f"{key}_{p}" for p in _CSR_PARTS if p not in present]
        raise InvalidInputError(
            f"{path}: the CSR form of {key} needs {key}_data, {key}_indices, {key}_indptr; "
            f"missing {', '.join(missing)}"
        )
    data, indices, indptr = (arrays[f"{key}_{part}"] for part in _CSR_PARTS)
    expected = (S * A, S)
    if f"{key}_shape" in arrays:
        shape = tuple(int(v) for v in np.asarray(arrays[f"{key}_shape"]).ravel())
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
        A missing or unreadable file, a missing key, or an array of the wrong shape (naming the key
        and the shape); :class:`~exactrl.errors.InvalidMDPError` if the arrays break a rule of
        :class:`~exactrl.TabularMDP`.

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
    r = arrays["r"]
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
    nu0 = arrays.get("nu0")
    if nu0 is not None and nu0.shape != (S,):
        raise InvalidInputError(f"{path}: nu0 must have shape (S,) = ({S},); got {nu0.shape}")
    if gamma is None:
        stored = arrays.get("gamma")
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
