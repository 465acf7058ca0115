r"""The occupancy LP's routes against each other and against modified policy iteration.

For each problem, each LP route of :func:`lp_models.solve_occupancy_lp` (``highs-simplex``,
started from MPI's policy, ``highs-simplex cold`` without that start, ``highs-ipm``: HiGHS
directly; ``CLARABEL``: CVXPY + Clarabel) runs in a forked child with a wall cap; reported are
the time of the warm start's MPI solve, of the primal solve, of the separate dual solve, of the
polish (exact policy iteration from the LP's policy) and the rest (building the sparse matrices,
the certificate), the solver's iterations (simplex pivots from the warm start: 0 where MPI's
policy was optimal), the certificate, and the distance of the polished V to V* from modified policy
iteration certified to :data:`REFERENCE_TOL` (``exactrl.dp.modified_policy_iteration``, the
Gauss-Seidel kernel on large MDPs).

``solve_lp_routes(mdp, cap_s)`` is the function other benchmarks call (``bench_dp.py``).

Run: ``python bench/bench_lp.py [--quick] [--cap 300] [--out bench/results.md]``.
"""

from __future__ import annotations

import argparse
import os
import sys
import time

import numpy as np

sys.path.insert(0, os.path.dirname(os.path.abspath(__file__)))
sys.path.insert(0, os.path.dirname(os.path.dirname(os.path.abspath(__file__))))

import problems
from _common import machine, run_capped, update_section

from exactrl import dp, envs

#: The routes measured, fastest first on the maze; "cold": ``warm_start=False``.
ROUTES = ("highs-simplex", "highs-simplex cold", "highs-ipm", "CLARABEL")

#: V* of the reference (MPI) is certified to this sup-norm distance.
REFERENCE_TOL = 1e-10


def _solve(mdp, route: str) -> dict:
    from lp_models import solve_occupancy_lp

    solver, _, how = route.partition(" ")
    warm_start = False if how == "cold" else None
    sol = solve_occupancy_lp(mdp, solver=solver, max_pairs=10**8, warm_start=warm_start)
    times = dict(sol.extras["times_s"])
    times["other"] = sol.time_s - sum(times.values())
    return {
        "solver": sol.solver,
        "time_s": sol.time_s,
        "times_s": times,
        "certificate": dict(sol.certificate),
        "iterations": sol.iterations,
        "vertex": sol.extras.get("vertex"),
        "V": np.asarray(sol.V),
    }


def solve_lp_routes(mdp, cap_s: float, routes: tuple[str, ...] = ROUTES) -> list[dict]:
    """Each LP route on ``mdp`` with a wall cap of ``cap_s`` seconds (each in a forked child).

    Returns one dict per route: ``route``, ``status`` (``"ok"``, ``"cap"`` or ``"error"``),
    ``wall_s`` (the child's whole run), and for ``"ok"`` also ``time_s`` (the solver's),
    ``times_s`` (``primal``, ``dual``, ``polish``, ``other``), ``certificate``, ``iterations``,
    ``vertex`` and ``V_error``, ``max |V - V*|`` against modified policy iteration certified to
    :data:`REFERENCE_TOL`; ``message`` for ``"error"``.
    """
    reference = dp.modified_policy_iteration(mdp, tol=REFERENCE_TOL).V
    rows = []
    for route in routes:
        start = time.perf_counter()
        result = run_capped(_solve, (mdp, route), cap_s)
        row = {"route": route, "status": result[0], "wall_s": time.perf_counter() - start}
        if result[0] == "ok":
            value = result[1]
            row.update({k: v for k, v in value.items() if k != "V"})
            row["V_error"] = float(np.max(np.abs(value["V"] - reference)))
        elif result[0] == "error":
            row["message"] = result[1]
        rows.append(row)
    return rows


def problem_list(quick: bool) -> list[tuple[str, object]]:
    """(label, maker) of the problems: the maze at ~1e3, 1e4, 1e5 states, random sparse MDPs
    (5 actions, 8 successors, γ 0.99) at 1e3, 1e4 (and 1e5 unless quick)."""
    mazes = (36, 115) if quick else (36, 115, 360)
    randoms = (1_000,) if quick else (1_000, 10_000, 100_000)
    out: list[tuple[str, object]] = [
        (f"gridmaze:size={n}", lambda n=n: envs.make(f"gridmaze:size={n}")) for n in mazes
    ]
    out += [
        (f"random S={S} A=5 k=8", lambda S=S: problems.random_sparse_mdp(S, A=5, k=8))
        for S in randoms
    ]
    return out


def _cells(row: dict) -> str:
    if row["status"] == "cap":
        return f"| over cap ({row['wall_s']:.0f} s) | | | | | | |"
    if row["status"] == "error":
        return f"| error: {row['message'][:80]} | | | | | | |"
    t, c = row["times_s"], row["certificate"]
    return (
        f"| {row['time_s']:.2f} | {t.get('warm_start', 0.0):.2f} / {t['primal']:.2f} / "
        f"{t['dual']:.2f} / {t['polish']:.2f} / {t['other']:.2f} | {row['iterations']} | "
        f"{c['duality_gap']:.1e} | {c['error_bound']:.1e} | "
        f"{c['polished_error_bound']:.1e} | {row['V_error']:.1e} |"
    )


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--quick", action="store_true", help="the small sizes only")
    parser.add_argument("--cap", type=float, default=300.0, help="seconds per route and problem")
    parser.add_argument("--out", default=None, help="Markdown file to update (section 'lp')")
    args = parser.parse_args(argv)
    lines = [
        "## The occupancy LP: direct HiGHS against CVXPY + Clarabel",
        "",
        *machine("scipy", "highspy", "cvxpy", "clarabel"),
        f"- cap {args.cap:.0f} s per route and problem (half that for the 1e5 random MDP); "
        f"CLARABEL on random MDPs only up to its default max_pairs; γ = 0.99; V* from MPI to "
        f"{REFERENCE_TOL:g}",
        "",
        "| problem | S | pairs | route | total s | warm start / primal / dual / polish / other s | "
        "iterations | duality gap | error bound | polished error bound | max abs(V - V*) |",
        "|---|---|---|---|---|---|---|---|---|---|---|",
    ]
    from lp_models import DEFAULT_MAX_PAIRS

    for label, make in problem_list(args.quick):
        mdp = make()
        pairs = int(mdp.actions.sum())
        # Clarabel on every maze (a near-planar graph: its KKT factorization does not fill in, so
        # it scales there, past its default max_pairs) and on random MDPs up to that default; the
        # 1e5 random MDP gets half the cap (it fills in: both HiGHS routes are far over it).
        maze = label.startswith("gridmaze")
        routes = ROUTES if maze or pairs <= DEFAULT_MAX_PAIRS else ROUTES[:3]
        cap = args.cap / 2 if mdp.num_states >= 100_000 and "random" in label else args.cap
        for row in solve_lp_routes(mdp, cap, routes):
            line = f"| {label} | {mdp.num_states} | {pairs} | {row['route']} " + _cells(row)
            print(line, flush=True)
            lines.append(line)
    if args.out:
        update_section(args.out, "lp", lines)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
