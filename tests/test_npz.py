"""``.npz`` files: round trips (dense and CSR), atomic writes, and every load error."""

from __future__ import annotations

import os
import time

import numpy as np
import pytest

from exactrl import InvalidInputError, InvalidMDPError, TabularMDP
from exactrl.envs import generate_maze, load_npz, make, save_npz
from exactrl.envs.nchain import nchain


def assert_same_mdp(a: TabularMDP, b: TabularMDP) -> None:
    """Bit-for-bit equal arrays (a round trip copies, it does not compute)."""
    assert a.P.shape == b.P.shape and (a.P != b.P).nnz == 0
    np.testing.assert_array_equal(a.r, b.r)
    np.testing.assert_array_equal(a.nu0, b.nu0)
    assert a.gamma == b.gamma and a.name == b.name
    assert (a.R is None) == (b.R is None)
    if a.R is not None:
        assert (a.R != b.R).nnz == 0


def random_mdp(seed: int = 0, S: int = 5, A: int = 3) -> TabularMDP:
    rng = np.random.default_rng(seed)
    weights = rng.exponential(size=(S, A, S))
    return TabularMDP(
        P=weights / weights.sum(-1, keepdims=True),
        r=rng.normal(size=(S, A)),
        gamma=0.8,
        nu0=np.eye(S)[1],
        name="random",
    )


@pytest.mark.parametrize("compress", [False, True])
@pytest.mark.parametrize("mdp", [random_mdp(), nchain(slip=0.1, gamma=0.9)], ids=["r", "R"])
def test_round_trip(tmp_path, mdp: TabularMDP, compress: bool) -> None:
    path = tmp_path / "mdp.npz"
    save_npz(mdp, path, compress=compress)
    assert_same_mdp(load_npz(path), mdp)
    assert sorted(os.listdir(tmp_path)) == ["mdp.npz"]  # no temporary file left behind
    with np.load(path, allow_pickle=False) as archive:
        assert {"r", "nu0", "gamma", "P_data", "P_indices", "P_indptr", "P_shape"} <= set(
            archive.files
        )


def test_dense_file_and_defaults(tmp_path) -> None:
    """A hand-written file with dense P (S, A, S) and neither nu0 nor gamma."""
    mdp = random_mdp(3)
    path = tmp_path / "dense.npz"
    np.savez(path, P=mdp.dense_P(), r=mdp.r)
    loaded = load_npz(path)
    assert (loaded.P != mdp.P).nnz == 0
    np.testing.assert_array_equal(loaded.nu0, np.full(5, 0.2))  # uniform
    assert loaded.gamma == 0.99 and loaded.name == str(path)
    dense_R = nchain(3).R.toarray().reshape(3, 2, 3)
    np.savez(path, P=nchain(3).dense_P(), R=dense_R, r=nchain(3).r, gamma=0.5)
    assert (load_npz(path).R != nchain(3).R).nnz == 0  # explicit zeros of R aside, equal
    assert load_npz(path, gamma=0.25).gamma == 0.25


def test_make_reads_npz_and_overwrites_atomically(tmp_path) -> None:
    path = tmp_path / "chain.npz"
    save_npz(nchain(4), path)
    save_npz(nchain(6), path)  # replaces the old file
    assert make(str(path)).num_states == 6
    assert make(str(path), gamma=0.5).gamma == 0.5


def test_failed_write_keeps_the_old_file(tmp_path, monkeypatch) -> None:
    path = tmp_path / "chain.npz"
    save_npz(nchain(4), path)

    def broken(*args, **kwargs):
        raise OSError("disk full")

    monkeypatch.setattr(np, "savez", broken)
    with pytest.raises(OSError, match="disk full"):
        save_npz(nchain(6), path)
    monkeypatch.undo()
    assert load_npz(path).num_states == 4
    assert sorted(os.listdir(tmp_path)) == ["chain.npz"]


def test_large_maze_round_trips_quickly(tmp_path) -> None:
    """~1e5 states, 1.2e6 transitions: save + load in well under the time it takes to build."""
    mdp = generate_maze(360, seed=1, slip=0.2).to_mdp(0.95)
    assert mdp.num_states > 9e4
    path = tmp_path / "maze.npz"
    start = time.perf_counter()
    save_npz(mdp, path)
    loaded = load_npz(path)
    elapsed = time.perf_counter() - start
    assert_same_mdp(loaded, mdp)
    assert elapsed < 5.0, elapsed


def test_save_errors(tmp_path) -> None:
    with pytest.raises(InvalidInputError, match=r"save_npz needs a TabularMDP; got dict"):
        save_npz({}, tmp_path / "x.npz")  # type: ignore[arg-type]
    with pytest.raises(InvalidInputError, match=r"the folder .*nowhere.* does not exist"):
        save_npz(nchain(), tmp_path / "nowhere" / "x.npz")


def good_arrays() -> dict[str, np.ndarray]:
    mdp = nchain(3)
    return {
        "r": mdp.r,
        "P_data": mdp.P.data,
        "P_indices": mdp.P.indices,
        "P_indptr": mdp.P.indptr,
        "P_shape": np.array(mdp.P.shape),
    }


def broken(**changes) -> dict[str, np.ndarray]:
    arrays = good_arrays()
    for key, value in changes.items():
        if value is None:
            del arrays[key]
        else:
            arrays[key] = value
    return arrays


@pytest.mark.parametrize(
    ("arrays", "match"),
    [
        (broken(r=None), r"missing key 'r' \(expected reward, shape \(S, A\)\); keys present: P_"),
        (broken(r=np.zeros(3)), r"r must have shape \(S, A\) with S, A >= 1; got \(3,\)"),
        (
            broken(P_data=None, P_indices=None, P_indptr=None),
            r"missing the transition kernel: give P \(S, A, S\) or the CSR arrays",
        ),
        (broken(P_indptr=None), r"the CSR form of P needs .*; missing P_indptr"),
        (
            broken(P=np.ones((3, 2, 2)), P_data=None, P_indices=None, P_indptr=None, P_shape=None),
            r"P must have shape \(S, A, S\) = \(3, 2, 3\) .*\(3, 2, 2\)",
        ),
        (
            broken(P_shape=np.array([6, 4])),
            r"P_shape must be \(S\*A, S\) = \(6, 3\) .*got \(6, 4\)",
        ),
        (broken(P_indptr=np.arange(6)), r"P_indptr must have shape \(S\*A \+ 1,\) = \(7,\)"),
        (broken(P_data=np.ones(5)), r"P_data and P_indices must have shape .*\(12,\); got \(5,\)"),
        (
            broken(P_indices=np.full(12, 0.0)),
            r"P_indices must be a 1-D integer array; got dtype float64",
        ),
        (
            broken(P_indices=np.full(12, 7)),
            r"P_indices must lie in \[0, 2\]; got values in \[7, 7\]",
        ),
        (
            broken(P_indptr=np.array([0, 4, 2, 6, 8, 10, 12])),
            r"P_indptr must start at 0 and never decrease",
        ),
        (broken(nu0=np.ones(2) / 2), r"nu0 must have shape \(S,\) = \(3,\); got \(2,\)"),
        (broken(gamma=np.array([0.9, 0.8])), r"gamma must be a scalar; got shape \(2,\)"),
        (broken(R_data=np.ones(12)), r"the CSR form of R needs .*missing R_indices, R_indptr"),
    ],
)
def test_load_errors(tmp_path, arrays: dict, match: str) -> None:
    path = tmp_path / "bad.npz"
    np.savez(path, **arrays)
    with pytest.raises(InvalidInputError, match=match):
        load_npz(path)


def test_load_rejects_what_is_not_an_mdp_file(tmp_path) -> None:
    with pytest.raises(InvalidInputError, match=r"no such file: .*nothing\.npz"):
        load_npz(tmp_path / "nothing.npz")
    text = tmp_path / "text.npz"
    text.write_text("not a zip")
    with pytest.raises(InvalidInputError, match=r"text\.npz: not a readable \.npz file"):
        load_npz(text)
    single = tmp_path / "single.npz"
    with open(single, "wb") as handle:
        np.save(handle, np.zeros(3))
    with pytest.raises(InvalidInputError, match=r"holds a single array, not an \.npz archive"):
        load_npz(single)
    pickled = tmp_path / "pickled.npz"
    np.savez(pickled, r=np.array([{"code": 1}], dtype=object))
    with pytest.raises(InvalidInputError, match=r"pickled\.npz: not a readable .*allow_pickle"):
        load_npz(pickled)
    negative = tmp_path / "negative.npz"
    np.savez(negative, **broken(P_data=-good_arrays()["P_data"]))
    with pytest.raises(InvalidMDPError, match=r"P\[s, a, :\] must be nonnegative"):
        load_npz(negative)
