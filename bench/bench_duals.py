r"""Benchmark: one exact Q-REPS step and one REPS step, L-BFGS against CVXPY/Clarabel.

Usage::

    python bench/bench_duals.py [--quick] [--out bench/duals_results.md] [--cap 15]
                                [--headline-cap 60] [--sizes 114,360] [--nu0 uniform]
                                [--solvers qreps,qreps-lbfgs-route,reps,reps-old-polish]
                                [--append --title "..."]

Problems: ``gridmaze:size=N,slip=0.1`` (γ = 0.99, a single start state) with N chosen for about
10^2, 10^3, 10^4 and 10^5 states, tabular features, the default reference distribution ``p0``
(the occupancy measure of the uniform policy, computed inside the timed call). Each maze is also
run with a uniform start distribution (``mdp.replace(nu0=uniform)``): with a single start the
default ``p0`` of far states underflows at γ = 0.99, which the duals cannot absorb.

Steps: ``exactrl.qreps.qreps_step(mdp, eta=1, alpha=1)`` (method ``exactrl``: tabular γ < 1
steps take the reduced Newton route, L-BFGS-B is the fallback; the status names the route) and
``exactrl.reps.reps_step(mdp, eta=1)`` (L-BFGS-B, ``tol=1e-10``, then the Newton polish), each
with the certified flow residual, against ``lp_models.qreps_step_cvxpy`` and
``lp_models.reps_step_cvxpy`` (Clarabel at ``lp_models.CONIC_TOLERANCES``, gap 1e-12,
feasibility 1e-10). ``--solvers`` picks a subset (keys in :data:`SOLVERS`) and two reference
variants for before/after comparisons: ``qreps-lbfgs-route`` (Q-REPS forced onto the L-BFGS-B
route, as before the reduced Newton route) and ``reps-old-polish`` (REPS polished only up to
``POLISH_MAX_VARIABLES`` = 50,000 parameters, as before the sparse rule). ``--sizes`` picks maze
sizes N, ``--nu0`` the start distributions; ``--append`` adds the table under ``--title`` to
``--out`` instead of rewriting it.

Every solve runs in a forked child with a wall-clock cap (``> cap`` in the table); an exception
is the result and is reported with its message. A CVXPY model that hits the cap at
one size is not run at larger sizes. The 10^5-state exactrl steps get the longer
``--headline-cap``.

Columns: ``time`` (wall seconds of the call), ``objective`` (the dual value), ``flow res.``
(exactrl: :math:`\max|\log d - \log p|` on the support; CVXPY: the primal's constraint
residual, with the dual's log flow residual in brackets for Q-REPS), ``gap`` (certified
duality gap), ``|Δobj|`` (|objective of this row - objective of the ``exactrl`` row| where both
succeeded).
"""

from __future__ import annotations

import argparse
import os
import shlex
import sys
import time

import numpy as np

sys.path.insert(0, os.path.dirname(os.path.abspath(__file__)))
sys.path.insert(0, os.path.dirname(os.path.dirname(os.path.abspath(__file__))))

from _common import machine, run_capped

from exactrl import envs

_MDP = None  # the problem of the current child process (inherited by fork)

FULL_SIZES = [14, 38, 114, 360]  # 118, 1034, 9990, 102190 states
QUICK_SIZES = [14, 38]

#: key -> (step, method); the first four run by default.
SOLVERS = {
    "qreps": ("Q-REPS", "exactrl"),
    "qreps-cvxpy": ("Q-REPS", "CVXPY/Clarabel"),
    "reps": ("REPS", "exactrl"),
    "reps-cvxpy": ("REPS", "CVXPY/Clarabel"),
    "qreps-lbfgs-route": ("Q-REPS", "exactrl, L-BFGS route only"),
    "reps-old-polish": ("REPS", "exactrl, polish <= 5e4 params"),
}
DEFAULT_SOLVERS = ["qreps", "qreps-cvxpy", "reps", "reps-cvxpy"]
NU0 = ("single start", "uniform")


def _solve(step: str, method: str):
    mdp = _MDP
    if method.startswith("exactrl"):
        from exactrl import qreps, reps

        if step == "Q-REPS":
            route = "lbfgs" if "L-BFGS route" in method else "auto"
            call = lambda: qreps._qreps_step(mdp, eta=1.0, alpha=1.0, route=route)  # noqa: E731
        else:
            if "polish <=" in method:
                reps.POLISH_MAX_SPARSE_VARIABLES = reps.POLISH_MAX_VARIABLES  # forked child
            call = lambda: reps.reps_step(mdp, eta=1.0)  # noqa: E731
    else:
        from lp_models import qreps_step_cvxpy, reps_step_cvxpy

        if step == "Q-REPS":
            call = lambda: qreps_step_cvxpy(mdp, eta=1.0, alpha=1.0)  # noqa: E731
        else:
            call = lambda: reps_step_cvxpy(mdp, eta=1.0)  # noqa: E731
    t = time.perf_counter()
    result = call()
    seconds = time.perf_counter() - t
    cert = result.certificate
    return {
        "seconds": seconds,
        "objective": float(result.objective),
        "flow": float(cert.get("flow_residual", np.nan)),
        "log_flow": float(cert.get("log_flow_residual", np.nan)),
        "gap": float(cert.get("duality_gap", np.nan)),
        "iterations": int(result.iterations),
        "route": str(result.extras.get("route", "")),
        "factorizations": int(result.extras.get("factorizations", 0)),
    }


def _fmt(x: float, spec: str = ".3g") -> str:
    return "-" if x is None or not np.isfinite(x) else format(x, spec)


def _cell(result, cap: float) -> tuple[str, str, str, str, str]:
    """(status, time, objective, flow residual, gap)."""
    if result is None:
        return ("not run (hit the cap at a smaller size)", "-", "-", "-", "-")
    if result[0] == "cap":
        return (f"> cap ({cap:g} s), killed", f"> {cap:g}", "-", "-", "-")
    if result[0] == "error":
        message = result[1].replace("|", "/")
        if len(message) > 220:
            message = message[:217] + "..."
        return (f"error: {message}", _fmt(result[2], ".2f"), "-", "-", "-")
    info = result[1]
    flow = _fmt(info["flow"], ".1e")
    if np.isfinite(info["log_flow"]):
        flow += f" [{_fmt(info['log_flow'], '.1e')}]"
    if info.get("route") == "newton":
        what = f"ok (reduced Newton: {info['iterations']} steps, {info['factorizations']} LUs)"
    elif info.get("route") == "lbfgs":
        what = f"ok (L-BFGS route: {info['iterations']} it.)"
    else:
        what = f"ok ({info['iterations']} it.)"
    return (
        what,
        _fmt(info["seconds"], ".2f"),
        _fmt(info["objective"], ".12g"),
        flow,
        _fmt(info["gap"], ".1e"),
    )


def main(argv=None) -> int:
    global _MDP
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--quick", action="store_true", help="10^2 and 10^3 states only")
    parser.add_argument("--out", default=None, help="write the markdown here too")
    parser.add_argument("--cap", type=float, default=None, help="seconds per solve")
    parser.add_argument(
        "--headline-cap", type=float, default=None, help="seconds for 10^5 exactrl steps"
    )
    parser.add_argument("--sizes", default=None, help="maze sizes N, comma-separated")
    parser.add_argument(
        "--solvers",
        default=",".join(DEFAULT_SOLVERS),
        help=f"comma-separated, from {', '.join(SOLVERS)}",
    )
    parser.add_argument("--nu0", choices=[*NU0, "both"], default="both")
    parser.add_argument("--append", action="store_true", help="append to --out")
    parser.add_argument("--title", default=None, help="heading of the table (with --append)")
    args = parser.parse_args(argv)
    sizes = QUICK_SIZES if args.quick else FULL_SIZES
    if args.sizes:
        sizes = [int(n) for n in args.sizes.split(",")]
    unknown = [key for key in args.solvers.split(",") if key not in SOLVERS]
    if unknown:
        parser.error(f"unknown solver(s) {unknown}; choose from {', '.join(SOLVERS)}")
    solvers = [SOLVERS[key] for key in args.solvers.split(",")]
    nu_names = NU0 if args.nu0 == "both" else (args.nu0,)
    cap = args.cap if args.cap is not None else (10.0 if args.quick else 15.0)
    headline_cap = args.headline_cap if args.headline_cap is not None else max(cap, 60.0)

    if args.append:
        lines = ["", f"## {args.title or 'Additional runs'}", ""]
    else:
        lines = ["# One exact Q-REPS / REPS step: exactrl vs CVXPY/Clarabel", ""]
    command = sys.argv[1:] if argv is None else list(argv)
    lines += machine("numpy", "scipy", "cvxpy", "clarabel")
    lines += [
        f"- command: `python bench/bench_duals.py {shlex.join(command)}`",
        f"- mode: {'quick' if args.quick else 'full'}; cap {cap:g} s per solve "
        f"({headline_cap:g} s for the 10^5-state exactrl steps), each in a forked child",
        "- eta = 1 (Q-REPS also alpha = 1), tabular features, default p0 = occupancy of the "
        "uniform policy (computed inside the timed call), L-BFGS tol 1e-10 + flow-residual "
        "certificate, Clarabel at gap 1e-12 / feasibility 1e-10",
        "- exactrl Q-REPS: the reduced Newton route (tabular, gamma < 1), L-BFGS-B as fallback; "
        "exactrl REPS: L-BFGS-B + Newton polish (sparse Hessians up to 10^6 parameters)",
        "- flow res.: exactrl max|log d - log p| on the support; CVXPY the primal constraint "
        "residual [Q-REPS: the dual's log flow residual on pairs with p >= 1e-6]",
        "",
        "| maze (states) | nu0 | step | solver | status | time (s) | objective | flow res. "
        "| gap | \\|Δobj\\| |",
        "|---|---|---|---|---|---|---|---|---|---|",
    ]
    rows = []
    dead: set[tuple[str, str, str]] = set()  # CVXPY models that hit the cap: skip larger
    started = time.perf_counter()
    for n in sizes:
        base = envs.make(f"gridmaze:size={n},slip=0.1")
        S = base.num_states
        variants = {
            "single start": base,
            "uniform": base.replace(nu0=np.full(S, 1.0 / S)),
        }
        for nu_name in nu_names:
            mdp = variants[nu_name]
            _MDP = mdp
            results = {}
            for step, method in solvers:
                key = (nu_name, step, method)
                exact = method.startswith("exactrl")
                if not exact and key in dead:
                    results[(step, method)] = None
                    continue
                this_cap = headline_cap if (S > 50_000 and exact) else cap
                if not exact:
                    this_cap = cap
                res = run_capped(_solve, (step, method), this_cap)
                results[(step, method)] = (res, this_cap)
                if not exact and res[0] == "cap":
                    dead.add(key)
                shown = res[0] if res[0] != "error" else "error: " + res[1][:90]
                print(
                    f"[{time.perf_counter() - started:6.1f}s] N={n} S={S} {nu_name} {step} "
                    f"{method}: {shown}",
                    flush=True,
                )
            for step, method in solvers:
                entry = results[(step, method)]
                res, this_cap = entry if entry is not None else (None, cap)
                status, t, obj, flow, gap = _cell(res, this_cap)
                agree = "-"
                reference = results.get((step, "exactrl"))
                if method != "exactrl" and reference is not None:
                    other = reference[0]
                    if res is not None and res[0] == "ok" and other[0] == "ok":
                        agree = _fmt(abs(other[1]["objective"] - res[1]["objective"]), ".1e")
                rows.append(
                    f"| size={n} ({S}) | {nu_name} | {step} | {method} | {status} | {t} | "
                    f"{obj} | {flow} | {gap} | {agree} |"
                )
    lines += rows
    lines += ["", f"Total benchmark wall time: {time.perf_counter() - started:.0f} s."]
    text = "\n".join(lines) + "\n"
    print(text)
    if args.out:
        with open(args.out, "a" if args.append else "w") as f:
            f.write(text)
    return 0


if __name__ == "__main__":
    sys.exit(main())
