"""Products per Jacobi MPI solve against the evaluation rule (``_EVALUATION_KAPPA``).

Counts Bellman steps (B) and policy steps (P) of a plain-numpy replica of the shallow route's
loop (no action elimination) on random sparse MDPs, for the relative stop ``kappa`` while the
policy changes (``kappa_stable`` once it is unchanged) and at most ``m`` policy steps; the cost
column is 5 B + P (a Bellman step over 5 actions reads five rows per state, a policy step one).

Run: ``python bench/dp_counts.py`` (about a minute; counts, not times, so any machine gives the
same table).
"""

from __future__ import annotations

import os
import sys

import numpy as np

sys.path.insert(0, os.path.dirname(os.path.abspath(__file__)))
sys.path.insert(0, os.path.dirname(os.path.dirname(os.path.abspath(__file__))))

import problems

from exactrl import dp


def solve(mdp, tol: float, kappa: float, kappa_stable: float, m: int):
    """V (shifted), Bellman steps, policy steps."""
    S, A, g = mdp.num_states, mdp.num_actions, mdp.gamma
    P, r = mdp.P, mdp.r.ravel()
    V = np.full(S, r.min() / (1 - g))
    policy = np.full(S, -1)
    target = 2 * (1 - g) * tol
    bellman = steps = 0
    while True:
        Q = (r + g * (P @ V)).reshape(S, A)
        bellman += 1
        new = Q.argmax(1)
        changed = bool((new != policy).any())
        policy, TV = new, Q.max(1)
        d = TV - V
        lo, hi = d.min(), d.max()
        if hi - lo <= 0.9 * target:
            return V + (lo + hi) / (2 * (1 - g)), bellman, steps
        V = TV
        rows = np.arange(S) * A + policy
        P_pi, r_pi = g * P[rows], r[rows]
        goal = max(0.9 * target, (kappa if changed else kappa_stable) * (hi - lo))
        for _ in range(m):
            W = r_pi + P_pi @ V
            steps += 1
            d, V = W - V, W
            if d.max() - d.min() <= goal:
                break


def main() -> int:
    rules = [(0.0, 0.0, 10), (0.01, 0.01, 50), (0.01, 0.0, 50), (0.03, 0.0, 50), (0.1, 0.0, 50),
             (0.3, 0.0, 50)]  # fmt: skip
    print("| S | γ | " + " | ".join(f"κ {k}, stable {ks}, m {m}" for k, ks, m in rules) + " |")
    print("|---:|---:|" + "---|" * len(rules))
    for S, gamma in ((10_000, 0.9), (10_000, 0.99), (100_000, 0.99), (10_000, 0.999),
                     (100_000, 0.999)):  # fmt: skip
        mdp = problems.random_sparse_mdp(S, A=5, k=8, gamma=gamma, seed=0)
        cells = []
        for kappa, stable, m in rules:
            V, bellman, steps = solve(mdp, 1e-8, kappa, stable, m)
            assert dp.certify(mdp, V)["error_bound"] <= 1e-8
            cells.append(f"B {bellman}, P {steps}: {5 * bellman + steps}")
        print(f"| {S} | {gamma} | " + " | ".join(cells) + " |", flush=True)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
