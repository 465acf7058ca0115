r"""Benchmark: one exact Q-REPS step and one REPS step, L-BFGS against CVXPY/Clarabel.

Usage::

    python bench/bench_duals.py [--quick] [--out bench/duals_results.md] [--cap 15]
                                [--headline-cap 60]

Problems: ``gridmaze:size=N,slip=0.1`` (γ = 0.99, a single start state) with N chosen for about
10^2, 10^3, 10^4 and 10^5 states, tabular features, the default reference distribution ``p0``
(the occupancy measure of the uniform policy, computed inside the timed call). Each maze is also
run with a uniform start distribution (``mdp.replace(nu0=uniform)``): with a single start the
default ``p0`` of far states underflows at γ = 0.99, which the duals cannot absorb.

Steps: ``exactrl.qreps.qreps_step(mdp, eta=1, alpha=1)`` and ``exactrl.reps.reps_step(mdp,
eta=1)`` (L-BFGS-B, ``tol=1e-10``, then the certified flow residual) against
``lp_models.qreps_step_cvxpy`` and ``lp_models.reps_step_cvxpy`` (Clarabel at
``lp_models.CONIC_TOLERANCES``, gap 1e-12, feasibility 1e-10).

Every solve runs in a forked child with a wall-clock cap (``> cap`` in the table); an exception
is the result and is reported with its message. A CVXPY model that hits the cap at
one size is not run at larger sizes. The 10^5-state L-BFGS Q-REPS step gets the longer
``--headline-cap``.

Columns: ``time`` (wall seconds of the call), ``objective`` (the dual value), ``flow res.``
(L-BFGS: :math:`\max|\log d - \log p|` on the support; CVXPY: the primal's constraint
residual, with the dual's log flow residual in brackets for Q-REPS), ``gap`` (certified
duality gap), ``|Δobj|`` (|objective_lbfgs - objective_cvxpy| where both succeeded).
"""

from __future__ import annotations

import argparse
import os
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

SOLVERS = [
    ("Q-REPS", "L-BFGS"),
    ("Q-REPS", "CVXPY/Clarabel"),
    ("REPS", "L-BFGS"),
    ("REPS", "CVXPY/Clarabel"),
]


def _solve(step: str, method: str):
    mdp = _MDP
    if method == "L-BFGS":
        from exactrl import qreps, reps

        if step == "Q-REPS":
            call = lambda: qreps.qreps_step(mdp, eta=1.0, alpha=1.0)  # noqa: E731
        else:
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
    return (
        f"ok ({info['iterations']} it.)",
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
        "--headline-cap", type=float, default=None, help="seconds for 10^5 L-BFGS Q-REPS"
    )
    args = parser.parse_args(argv)
    sizes = QUICK_SIZES if args.quick else FULL_SIZES
    cap = args.cap if args.cap is not None else (10.0 if args.quick else 15.0)
    headline_cap = args.headline_cap if args.headline_cap is not None else max(cap, 60.0)

    lines = ["# One exact Q-REPS / REPS step: L-BFGS vs CVXPY/Clarabel", ""]
    lines += machine("numpy", "scipy", "cvxpy", "clarabel")
    lines += [
        f"- mode: {'quick' if args.quick else 'full'}; cap {cap:g} s per solve "
        f"({headline_cap:g} s for the 10^5-state L-BFGS Q-REPS step), each in a forked child",
        "- eta = 1 (Q-REPS also alpha = 1), tabular features, default p0 = occupancy of the "
        "uniform policy (computed inside the timed call), L-BFGS tol 1e-10 + flow-residual "
        "certificate, Clarabel at gap 1e-12 / feasibility 1e-10",
        "- flow res.: L-BFGS max|log d - log p| on the support; CVXPY the primal constraint "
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
        variants = [
            ("single start", base),
            ("uniform", base.replace(nu0=np.full(S, 1.0 / S))),
        ]
        for nu_name, mdp in variants:
            _MDP = mdp
            results = {}
            for step, method in SOLVERS:
                key = (nu_name, step, method)
                if method != "L-BFGS" and key in dead:
                    results[(step, method)] = None
                    continue
                this_cap = headline_cap if (S > 50_000 and step == "Q-REPS") else cap
                if method != "L-BFGS":
                    this_cap = cap
                res = run_capped(_solve, (step, method), this_cap)
                results[(step, method)] = (res, this_cap)
                if method != "L-BFGS" and res[0] == "cap":
                    dead.add(key)
                shown = res[0] if res[0] != "error" else "error: " + res[1][:90]
                print(
                    f"[{time.perf_counter() - started:6.1f}s] N={n} S={S} {nu_name} {step} "
                    f"{method}: {shown}",
                    flush=True,
                )
            for step, method in SOLVERS:
                entry = results[(step, method)]
                res, this_cap = entry if entry is not None else (None, cap)
                status, t, obj, flow, gap = _cell(res, this_cap)
                agree = "-"
                if method != "L-BFGS":
                    other = results[(step, "L-BFGS")][0]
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
        with open(args.out, "w") as f:
            f.write(text)
    return 0


if __name__ == "__main__":
    sys.exit(main())
