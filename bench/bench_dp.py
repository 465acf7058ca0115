r"""Benchmark: exact DP solvers of exactrl against QuantEcon and pymdptoolbox, in one run.

Usage::

    python bench/bench_dp.py [--quick] [--out bench/results.md] [--cap 30] [--headline-cap 240]
                             [--lp-cap 60]

The LP routes (``bench_lp.py``: direct HiGHS and CVXPY + Clarabel, mazes and random MDPs of
10^3..10^5 states) run at the end of the same run, into their own section of the same file.

Every solver runs in a forked child process with a wall-clock cap (a solver past its cap is
reported as ``> cap``); only the solve is timed, never the construction of the peer's model. A
solve under :data:`REPEAT_BELOW` seconds runs at least :data:`REPEATS` times, and for at least
:data:`REPEAT_SECONDS` seconds in all, in its child, every library's alike: the best time is
reported, the first in brackets, and a speed-up compares best with best only where both solvers
were repeated (first with first otherwise).
Every returned V is checked in the parent against a reference V* (the Gauss-Seidel solver at a
certified 1e-10) and by the Jacobi certificate :func:`exactrl.dp.certify`:
``certified = ||TV - V||/(1-γ)``, ``measured = max|V - V_ref|``.

Accuracy. exactrl's solvers are asked for a certified ``acc`` (``tol=acc``). QuantEcon's
``epsilon`` asks for an epsilon-optimal *policy*; its value iteration stops when
``||Tv - v|| < ε(1-β)/(2β)`` and its MPI when ``span(Tv - v) < ε(1-β)/β`` (then shifts by the
midrange), so its returned v is within about ``ε/2`` of V*: it gets ``epsilon = 2 acc`` and the
table shows the certificate actually reached. pymdptoolbox gets ``epsilon = acc`` (its span test
does not shift V, so V can be far from V*: the table shows the measured error).

Machine and memory bandwidth: the output starts with the CPU model, core count and library
versions, a STREAM-like copy bandwidth and, per problem, how long one Gauss-Seidel Bellman sweep
takes against the time to stream its bytes (P.data, P.indices, indptr, r, V) at that bandwidth.
"""

from __future__ import annotations

import argparse
import os
import sys
import time

import numba
import numpy as np

sys.path.insert(0, os.path.dirname(os.path.abspath(__file__)))
sys.path.insert(0, os.path.dirname(os.path.dirname(os.path.abspath(__file__))))

import problems
from _common import kept_sections, machine, run_capped

from exactrl import _gauss_seidel as gs
from exactrl import dp

_MDP = None  # the problem of the current child process (inherited by fork)


# ------------------------------------------------------------------------------------------
# Solvers: each returns V (natural state order) and the solve time, timing only the solve.
# ------------------------------------------------------------------------------------------


#: A solve faster than this many seconds is repeated (at least REPEATS runs and REPEAT_SECONDS
#: seconds in all, in the same child) and its best time reported, as ``timeit`` does: on a shared
#: machine the noise only adds time, and a first run in a fresh process also pays for faulting in
#: the memory it allocates. Five runs at least, ``timeit``'s default: with three, a 10^4-state
#: solve (6-7 ms) often had not reached its steady time by the third run in a fresh child (runs
#: measured here: 11, 7.3, 6.1, 5.9, 6.0 ms; QuantEcon's 21.7, 14.5, 13.5, 14.3, 13.6 ms). Half a
#: second at least, so that a few milliseconds of another process on the shared machine cannot
#: slow every run of a short solve: in one run five 10^4-state solves all took 11 ms or more,
#: against 6-7 ms in the run before.
REPEAT_BELOW = 1.0
REPEATS = 5
REPEAT_SECONDS = 0.5


def _timed(call):
    """``(result, times)``: ``call()``'s result and the seconds of its runs: when the first is
    faster than :data:`REPEAT_BELOW` seconds, at least :data:`REPEATS` of them and
    :data:`REPEAT_SECONDS` in all, else the one."""
    times = []
    while True:
        t = time.perf_counter()
        result = call()
        times.append(time.perf_counter() - t)
        if times[0] >= REPEAT_BELOW or (len(times) >= REPEATS and sum(times) >= REPEAT_SECONDS):
            return result, times


def _ratio(reference: list[float], times: list[float]) -> float:
    """``reference`` time over ``times``: best over best where both were repeated, else first
    run over first run (a repeated run must not meet another library's single first one)."""
    if len(reference) > 1 and len(times) > 1:
        return min(reference) / min(times)
    return reference[0] / times[0]


def _ours(name: str, acc: float):
    mdp = _MDP
    if name == "exactrl GS-MPI (numba)":
        call = lambda: gs.gauss_seidel_mpi(mdp, tol=acc)  # noqa: E731
    elif name == "exactrl VI":
        call = lambda: dp.value_iteration(mdp, tol=acc)  # noqa: E731
    elif name == "exactrl PI":
        call = lambda: dp.policy_iteration(mdp, tol=acc)  # noqa: E731
    elif name == "exactrl MPI (numpy)":
        call = lambda: dp.modified_policy_iteration(mdp, tol=acc, backend="numpy")  # noqa: E731
    elif name == "exactrl LP (CVXPY/Clarabel)":
        from lp_models import solve_occupancy_lp

        call = lambda: solve_occupancy_lp(mdp)  # noqa: E731
    else:
        raise KeyError(name)
    sol, times = _timed(call)
    return np.asarray(sol.V), times


def _quantecon(method: str, acc: float):
    from quantecon.markov import DiscreteDP

    mdp = _MDP
    S, A = mdp.num_states, mdp.num_actions
    ddp = DiscreteDP(
        mdp.r.ravel(), mdp.P, mdp.gamma, np.repeat(np.arange(S), A), np.tile(np.arange(A), S)
    )
    res, times = _timed(lambda: ddp.solve(method, epsilon=2.0 * acc, max_iter=10**6))
    return np.asarray(res.v), times


def _mdptoolbox(cls: str, acc: float):
    import mdptoolbox.mdp as tb

    mdp = _MDP
    A = mdp.num_actions
    P = [mdp.P[a::A].tocsr() for a in range(A)]
    R = np.asarray(mdp.r)
    make = tb.ValueIteration if cls == "ValueIteration" else tb.PolicyIterationModified

    def call():
        solver = make(P, R, mdp.gamma, epsilon=acc, max_iter=10**6)
        solver.run()
        return solver

    solver, times = _timed(call)
    return np.asarray(solver.V, dtype=np.float64), times


SOLVERS = [
    ("exactrl GS-MPI (numba)", _ours, "exactrl GS-MPI (numba)"),
    ("exactrl VI", _ours, "exactrl VI"),
    ("exactrl PI", _ours, "exactrl PI"),
    ("exactrl MPI (numpy)", _ours, "exactrl MPI (numpy)"),
    ("exactrl LP (CVXPY/Clarabel)", _ours, "exactrl LP (CVXPY/Clarabel)"),
    ("QuantEcon VI", _quantecon, "value_iteration"),
    ("QuantEcon PI", _quantecon, "policy_iteration"),
    ("QuantEcon MPI", _quantecon, "modified_policy_iteration"),
    ("pymdptoolbox VI", _mdptoolbox, "ValueIteration"),
    ("pymdptoolbox MPI", _mdptoolbox, "PolicyIterationModified"),
]


# ------------------------------------------------------------------------------------------
# Machine and bandwidth
# ------------------------------------------------------------------------------------------


def bandwidth() -> float:
    """STREAM-like copy bandwidth in bytes/s (read + write of a 400 MB array, best of 5)."""
    a = np.ones(50_000_000)
    b = np.empty_like(a)
    best = np.inf
    for _ in range(5):
        t = time.perf_counter()
        np.copyto(b, a)
        best = min(best, time.perf_counter() - t)
    return 2 * a.nbytes / best


@numba.njit(cache=True)
def _read_words(words):  # pragma: no cover - compiled
    """The wrapping sum of ``words`` (uint64): integer addition is associative, so the compiler
    vectorizes the loop and the time is that of reading the bytes."""
    total = np.uint64(0)
    for j in range(words.size):
        total += words[j]
    return total


def _reader(arrays):
    """A call that reads every byte of ``arrays`` once (as 8-byte words; a tail under 8 bytes
    is left out), in a vectorized compiled loop: the time no kernel reading those arrays can
    beat on this core, from wherever they are in the caches."""
    words = [np.ascontiguousarray(a).reshape(-1).view(np.uint8) for a in arrays]
    words = [w[: w.size // 8 * 8].view(np.uint64) for w in words]
    return lambda: [_read_words(w) for w in words]


def read_bandwidth() -> float:
    """One core's read bandwidth in bytes/s: :func:`_reader` on a 400 MB array, best of 5."""
    a = np.ones(50_000_000)
    return a.nbytes / _best_time(_reader([a]))


def _best_time(call, repeat: int = 5) -> float:
    best = np.inf
    for _ in range(repeat):
        t = time.perf_counter()
        call()
        best = min(best, time.perf_counter() - t)
    return best


def sweep_bound(mdp, bw: float) -> list[tuple[str, float, float, float, float]]:
    """Each kernel of one MPI step against the bandwidth bound: ``(kernel, bytes it reads and
    writes, their streaming time at bw, the time to read the same arrays once, its measured
    time)``, best of 5.

    Kernels: the Gauss-Seidel Bellman sweep (relabelled, self-loops divided out, as the maze
    route runs it); the Jacobi Bellman step over all pairs (the shallow route's first steps),
    plain and keeping every pair's value for action elimination (the steps after); the Jacobi
    policy step (one row per state). One thread each, against one core's bandwidth. Bytes: P's
    data and indices, the row pointer, r, V read and written, the policy (and q, the flags and
    the row maxima where values are kept); the Jacobi policy step reads the slotted rows. The
    read time (:func:`_reader`) reads each of those arrays once, the ones written included.
    """
    S, A = mdp.num_states, mdp.num_actions
    P = mdp.P
    order, _ = gs._order_and_depth(mdp)
    ip, ix, data, r = gs._relabel(
        P.indptr, P.indices, P.data, mdp.r.ravel(), order, mdp.gamma, A, True
    )
    V = np.zeros(S)
    policy = np.zeros(S, dtype=np.int64)
    rows = gs._slotted_rows(ip, ix, S, A)
    gs._bellman_sweep(ip, ix, data, r, A, V, np.full(S, -1, dtype=np.int64), rows, 0, S)
    out = []

    def row(kernel, arrays, extra, call):
        nbytes = sum(a.nbytes for a in arrays) + extra
        out.append((kernel, nbytes, nbytes / bw, _best_time(_reader(arrays)), _best_time(call)))

    sweep = (ip, ix, data, r, A, V, policy, rows, 0, S)
    row("Gauss-Seidel Bellman sweep", [data, ix, ip, r, V, policy], V.nbytes,
        lambda: gs._bellman_sweep(*sweep))  # fmt: skip
    # Jacobi steps on the natural order (as the shallow route runs them, one thread).
    rows = gs._slotted_rows(P.indptr, P.indices, S, A)
    r_flat = mdp.r.ravel()
    TV, W = np.empty(S), np.empty(S)
    active = np.ones(S * A, dtype=np.bool_)
    q, best = np.empty(S * A), np.empty(S)
    step = (P.indptr, P.indices, P.data, r_flat, A, mdp.gamma, V, np.nan, TV,
            np.full(S, -1, dtype=np.int64), active, q, best, np.inf, False, rows)  # fmt: skip
    gs._bellman_range(*step, 0, S)  # fills the greedy rows
    lean = (P.indptr, P.indices, P.data, r_flat, A, mdp.gamma, V, TV, step[9], rows, True)
    arrays = [P.data, P.indices, P.indptr, r_flat, V, TV, policy]
    row("Jacobi Bellman step (all pairs)", arrays, 0,
        lambda: gs._bellman_all_range(*lean, 0, S))  # fmt: skip
    # The same step keeping every pair's value for the next elimination test (q read and
    # written, the activity flags read).
    tracked = (*step[:13], 1e300, True, rows)
    row("Jacobi Bellman step (all pairs, values kept)", [*arrays, active, q, best], q.nbytes,
        lambda: gs._bellman_range(*tracked, 0, S))  # fmt: skip
    start, count, idx, dat, rew = rows
    used = int(count.sum())
    row("Jacobi policy step", [idx[:used], dat[:used], start, count, rew, V, W], 0,
        lambda: gs._policy_range(*rows, V, W, 0, S))  # fmt: skip
    return out


# ------------------------------------------------------------------------------------------
# The run
# ------------------------------------------------------------------------------------------


def problem_list(quick: bool):
    if quick:
        return [("random", 1000), ("random", 10_000), ("gridmaze", 100)]
    return [("random", 10_000), ("random", 100_000), ("random", 1_000_000), ("gridmaze", 350),
            ("gridmaze", 1000)]  # fmt: skip


#: Discounts per problem kind: issue 12's random family at 0.9, 0.99, 0.999; mazes at 0.9, 0.99.
GAMMAS = {"random": (0.9, 0.99, 0.999), "gridmaze": (0.9, 0.99)}

#: The random family: 5 actions, 8 uniformly drawn successors per pair (issue 12).
RANDOM_ACTIONS, RANDOM_SUCCESSORS = 5, 8


def build(kind: str, size: int, gamma: float):
    if kind == "random":
        mdp = problems.random_sparse_mdp(
            size, A=RANDOM_ACTIONS, k=RANDOM_SUCCESSORS, gamma=gamma, seed=0
        )
        return mdp, "random"
    mdp, source = problems.gridmaze(size, slip=0.2, seed=0, gamma=gamma)
    return mdp, source


def warm_up() -> None:
    """Compile the numba kernels in the parent so that forked children inherit them."""
    for gamma in (0.5, 0.99):
        small = problems.fallback_gridmaze(12, gamma=gamma)
        gs.gauss_seidel_mpi(small)
        gs._solve(small, 1e-8, 10_000, None, "jacobi")
        gs._solve(problems.random_sparse_mdp(50, gamma=gamma), 1e-8, 10_000, None, "gauss-seidel")
        gs._solve(problems.random_sparse_mdp(50, gamma=gamma), 1e-8, 10_000, None, "jacobi")


def main(argv: list[str] | None = None) -> int:
    global _MDP
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--quick", action="store_true", help="small sizes only (about a minute)")
    ap.add_argument("--out", default=os.path.join(os.path.dirname(__file__), "results.md"))
    ap.add_argument("--cap", type=float, default=None, help="seconds per solver run (20; 4 quick)")
    ap.add_argument(
        "--headline-cap", type=float, default=None,
        help="seconds for QuantEcon MPI on the largest maze (the headline comparison)",
    )  # fmt: skip
    ap.add_argument(
        "--lp-cap", type=float, default=None,
        help="seconds per LP route and problem in the LP section (bench_lp.py; 60, quick 20)",
    )  # fmt: skip
    args = ap.parse_args(argv)
    if args.lp_cap is None:
        args.lp_cap = 20.0 if args.quick else 60.0
    if args.cap is None:
        args.cap = 4.0 if args.quick else 20.0
    if args.headline_cap is None:
        args.headline_cap = 10.0 if args.quick else 240.0
    acc = 1e-8
    start = time.perf_counter()
    lines = ["# exactrl DP benchmark", "", *machine("numpy", "scipy", "numba", "quantecon")]
    bw = bandwidth()
    lines.append(f"- STREAM-like copy bandwidth (numpy, 400 MB, 1 core): {bw / 1e9:.1f} GB/s")
    lines.append(
        f"- read bandwidth (a compiled vectorized read of 400 MB, 1 core): "
        f"{read_bandwidth() / 1e9:.1f} GB/s"
    )
    print("\n".join(lines), flush=True)
    warm_up()
    rows, sweep_rows = [], []
    largest = problem_list(args.quick)[-1]
    second = problem_list(args.quick)[-2]
    capped = set()  # (kind, gamma, solver) that hit the cap: skipped at larger sizes
    for kind, size in problem_list(args.quick):
        for gamma in GAMMAS[kind]:
            mdp, source = build(kind, size, gamma)
            _MDP = mdp
            S, A = mdp.num_states, mdp.num_actions
            label = f"{kind}({size})" + ("" if kind == "random" else f" [{source}]")
            ref = gs.gauss_seidel_mpi(mdp, tol=1e-10 if gamma < 0.999 else 1e-9)
            V_ref = np.asarray(ref.V)
            if gamma == 0.99:
                for kernel, nbytes, t_bw, t_read, t_sweep in sweep_bound(mdp, bw):
                    sweep_rows.append((label, S, kernel, nbytes, t_bw, t_read, t_sweep))
            results = {}
            accuracies = [acc] + ([1e-6] if (kind, size) == second and gamma == 0.99 else [])
            for target in accuracies:
                for name, func, arg in SOLVERS:
                    if target != acc and name not in ("exactrl GS-MPI (numba)", "QuantEcon MPI"):
                        continue
                    if name.startswith("exactrl LP") and S * A > 4 * 10**4:
                        continue
                    if (kind, gamma, name) in capped:
                        entry = (
                            label,
                            S,
                            gamma,
                            target,
                            name,
                            "skipped",
                            None,
                            "> cap at a smaller size",
                        )
                        rows.append(entry)
                        continue
                    cap = args.cap
                    if name == "QuantEcon MPI" and (kind, size) == largest:
                        cap = args.headline_cap
                    out = run_capped(func, (arg, target), cap)  # -> (V, times)
                    if out[0] == "ok":
                        V, times = out[1]
                        seconds = min(times)
                        cert = dp.certify(mdp, V)["error_bound"]
                        err = float(np.max(np.abs(V - V_ref)))
                        results[(name, target)] = times
                        shown = f"{seconds:.3f}" + (f" [{times[0]:.3f}]" if len(times) > 1 else "")
                        entry = (label, S, gamma, target, name, shown, cert, err)
                    elif out[0] == "cap":
                        if not (name == "QuantEcon MPI" and (kind, size) == largest):
                            capped.add((kind, gamma, name))
                        entry = (label, S, gamma, target, name, f"> {cap:g}", None, None)
                    else:
                        entry = (label, S, gamma, target, name, "error", None, out[1])
                    rows.append(entry)
                    print(entry, flush=True)
            qe_caps = {r[3]: r[5] for r in rows if r[0] == label and r[2] == gamma
                       and r[4] == "QuantEcon MPI" and r[5].startswith(">")}  # fmt: skip
            for i, row in enumerate(rows):
                if row[0] != label or row[2] != gamma or len(row) > 8:
                    continue
                qe = results.get(("QuantEcon MPI", row[3]))
                t = results.get((row[4], row[3]))
                speed = ""
                if qe and t:
                    speed = f"{_ratio(qe, t):.1f}x"
                elif t and row[3] in qe_caps:
                    speed = f"> {float(qe_caps[row[3]][2:]) / t[0]:.0f}x"
                rows[i] = (*row, speed)
    elapsed = time.perf_counter() - start
    lines += [f"- total benchmark time: {elapsed:.0f} s", ""]
    lines += [
        "| problem | S | γ | target | solver | time (s) | certified ‖V−V*‖ bound | measured max|V−V_ref| | speedup vs QuantEcon MPI |",  # noqa: E501
        "|---|---:|---:|---:|---|---:|---:|---:|---:|",
    ]
    for label, S, gamma, target, name, t, cert, err, *speed in rows:
        cert_s = "" if cert is None else f"{cert:.1e}"
        err_s = err if isinstance(err, str) else ("" if err is None else f"{err:.1e}")
        sp_s = speed[0] if speed else ""
        lines.append(
            f"| {label} | {S} | {gamma} | {target:g} | {name} | {t} | {cert_s} | {err_s} | {sp_s} |"
        )
    lines += [
        "",
        "Each kernel of an MPI step against the memory-bandwidth bound (γ = 0.99 problems, one "
        "thread; bytes read and written once):",
        "",
        "| problem | S | kernel | bytes | streaming time at copy bandwidth (ms) | reading the same arrays once (ms) | measured (ms) | ratio to copy bandwidth | ratio to reading |",  # noqa: E501
        "|---|---:|---|---:|---:|---:|---:|---:|---:|",
    ]
    for label, S, kernel, nbytes, t_bw, t_read, t_sweep in sweep_rows:
        lines.append(
            f"| {label} | {S} | {kernel} | {nbytes / 1e6:.1f} MB | {1e3 * t_bw:.2f} | "
            f"{1e3 * t_read:.2f} | {1e3 * t_sweep:.2f} | {t_sweep / t_bw:.1f}x | "
            f"{t_sweep / t_read:.1f}x |"
        )
    lines += [
        "",
        "Notes:",
        "- target = the accuracy asked for: exactrl `tol=target` (a certified bound); QuantEcon "
        "`epsilon = 2·target` (its epsilon is for an epsilon-optimal policy; its returned v is "
        "within about epsilon/2 of V*); pymdptoolbox `epsilon = target` (span-based stop without a "
        "shift). The certified column is `exactrl.dp.certify` of each returned V, the measured "
        "column its distance to a reference V* (GS-MPI at a certified 1e-10).",
        f"- `> cap`: stopped after the cap ({args.cap:g} s; {args.headline_cap:g} s for QuantEcon "
        "MPI on the largest maze); `skipped`: the solver hit the cap on a smaller problem of the "
        "same kind and γ. Times exclude building each library's model. LP only where S·A ≤ 4·10^4.",
        f"- Each solver runs in its own forked process; one whose first solve took under "
        f"{REPEAT_BELOW:g} s is run at least {REPEATS} times and for at least {REPEAT_SECONDS:g} s "
        "there (every library alike): the time shown "
        "is the best, [the first run's] in brackets. A speed-up is best over best where both "
        "solvers were repeated, first run over first run otherwise.",
        "- Speedup `> Nx`: QuantEcon MPI hit its cap, so the ratio is at least cap / time.",
        "- The two bounds of the kernel table: the copy bandwidth counts a copy's read and write "
        "streams together, which a kernel that mostly reads cannot use, since one core reads "
        "slower than that (the read bandwidth above). So the second bound is measured: a "
        "compiled, vectorized read of the kernel's own arrays, once each, from wherever they "
        "sit in the caches (the 10^4- and 10^5-state problems fit in this machine's L3). It "
        "has none of the kernel's indexed reads of V, so a kernel whose V is larger than the "
        "L2 cache (random successors, 10^6 states) stays well above it.",
        "- The machine is shared and noisy: compare times within this run only.",
    ]
    kept = kept_sections(args.out)  # the other scripts' sections (bench_cli.py) stay
    with open(args.out, "w") as f:
        f.write("\n".join(lines) + "\n" + kept)
    print("\n".join(lines[-(len(rows) + len(sweep_rows) + 12) :]))
    # The LP routes in the same run, into their own section of the same file.
    import bench_lp

    bench_lp.main(["--cap", str(args.lp_cap), "--out", args.out] + ["--quick"] * args.quick)
    print(f"wrote {args.out}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
