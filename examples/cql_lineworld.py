r"""CQL on Lineworld, exactly: conservatism and κ against α, and offline vs online as n grows.

Reproduces, with exact fixed points in place of networks, §5.1 of "How does conservatism affect
offline learning?" (``papers/cql-value-optimization.txt``; Lineworld of Kumar et al. 2019,
γ = 0.95 as in App. I.1): n states, +1 per step right, −1 and the end for a step left, offline
data from a behaviour that "always opposes the optimal policy by going left". CQL(H) (Eq. 1) at
a state solves, with :math:`y = r + \gamma P V^k` and :math:`V^k = \max_a Q^k`
(:func:`exactrl.cql.cql`),

.. math::

    \min_q\ \alpha\,[\operatorname{lse}(q) - \pi_b\!\cdot q] + \tfrac12\sum_a\pi_b(a)(q_a - y_a)^2,
    \qquad \kappa = \operatorname{cond}\big(\alpha(\operatorname{diag}\sigma - \sigma\sigma^\top)
    + \operatorname{diag}\pi_b\big)\ \text{(Eq. 2-3)},

a γ-contraction with one fixed point; actions outside the support of :math:`\pi_b` get −∞.

1. **α sweep** (n = 20; the paper's Figs. 4-5 show κ and the gap :math:`\hat Q - Q` in training).
   Always-left data support only "left": :math:`Q = -1` and κ = 1 for *every* α. So the script
   also uses :math:`\pi_b` = 0.9 left + 0.1 right, the infinite-data limit of a mostly-left
   behaviour (uniform at the terminal: a non-uniform row there would lift its value above 0).
   Plotted: :math:`V^*(0) - V_{\rm CQL}(0)`, :math:`V^{\pi}(0) - V_{\rm CQL}(0)` for π greedy
   in :math:`Q_{\rm CQL}`, and κ of CQL(H), CQL-Bohn and CQL-IM (``temp`` = 0.01).
2. **n sweep** ({10, 15, 100, 200, 500, 1000}, App. I.1). The paper plots the regret of online
   Q-learning and offline CQL over 100 training steps with data collection, which has no exact
   counterpart; here: the regret :math:`V^*(0) - V^\pi(0)` of each fixed point's greedy policy —
   online Q-learning on full-coverage data (value iteration), offline CQL (α = 1) on always-left
   episodes (their empirical MDP) and on the 0.9-left :math:`\pi_b` — and the iterations taken.

What the exact answer shows: the paper's qualitative claim survives — offline regret grows with
n, to :math:`(1-\gamma^n)/(1-\gamma) + 1 \to 21`, online regret is 0. CQL's greedy policy is
optimal up to α ≈ 0.2 and goes left at the start from α ≈ 0.3 (everywhere from 0.5), where
:math:`V_{\rm CQL}(0)` lies *above* the true −1 of that policy (CQL(H) is not a lower bound,
App. F.2); at α = 1 CQL converges in 12 iterations for every n: the goal's reward never
propagates. κ of CQL(H) has a minimum
near α = 1.5 and then grows like α; CQL-Bohn's stays below 9 (→ 3); CQL-IM's is CQL(H)'s within
0.5%, so the paper's "well-conditioned CQL-IM" is not a property of the exact fixed point.
Run ``python examples/cql_lineworld.py [--fast] [--out DIR]``.
"""

from __future__ import annotations

import argparse
import sys
from collections import defaultdict
from pathlib import Path

import numpy as np

from exactrl import dp, envs
from exactrl.cql import cql, cql_bohn, cql_im
from exactrl.datasets import behavior_policy, empirical_mdp, generate_dataset
from exactrl.envs.lineworld import lineworld_optimal_values

GAMMA, N_ALPHA, ALPHA_N, TEMP = 0.95, 20, 1.0, 0.01  # App. I.1; Algorithms 1-2 (temp)
SIZES = (10, 15, 100, 200, 500, 1000)  # App. I.1
ATOL = 1e-8  # certified fixed points (tol 1e-10) compared with closed forms


def behaviours(mdp) -> tuple[np.ndarray, np.ndarray]:
    """Always-left, and 0.9 left + 0.1 right with a uniform row at the terminal."""
    left = behavior_policy(mdp, "always:0")
    mix = 0.8 * left + 0.2 * behavior_policy(mdp, "uniform")
    mix[-1] = 0.5
    return left, mix


def kappa(solution) -> float:
    return float(solution.extras["kappa_state"][:-1].max())  # the terminal is no decision


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--fast", action="store_true", help="4 alphas, n in {10, 15} (< 5 s)")
    parser.add_argument("--out", type=Path, default=Path("examples/out"))
    args = parser.parse_args(argv)
    alphas = np.array([0.01, 0.1, 1.0, 10.0]) if args.fast else np.logspace(-2, 2, 25)
    sizes = SIZES[:2] if args.fast else SIZES

    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    args.out.mkdir(parents=True, exist_ok=True)
    checks: dict[str, list[bool]] = defaultdict(list)  # each must hold at every alpha / n

    # 1. The alpha sweep, n = 20.
    mdp = envs.make(f"lineworld:n={N_ALPHA}", gamma=GAMMA)
    left, mix = behaviours(mdp)
    V_star = lineworld_optimal_values(N_ALPHA, GAMMA)
    rows = []
    for alpha in alphas:
        h = cql(mdp, mix, alpha=alpha, track_kappa=False)
        # From CQL(H)'s fixed point, which must also be Bohn's with psi = Q^k (from Q = 0 its
        # majorize-minimize tail is slow at large alpha); its kappa is that of alpha H + diag pi_b.
        bohn = cql_bohn(mdp, mix, alpha=alpha, Q0=h.Q, track_kappa=False)
        im = cql_im(mdp, mix, alpha=alpha, temp=TEMP, track_kappa=False)
        J = dp.policy_value(mdp, h.policy)
        rows.append((V_star[0] - h.V[0], J - h.V[0], J, kappa(h), kappa(bohn), kappa(im)))
        kept = np.sum(mix * (h.Q - mdp.backup(h.V)), axis=1)  # stationarity summed over a
        checks["pi_b . Q_CQL == pi_b . (r + gamma P V_CQL)"].append(np.abs(kept).max() < ATOL)
        checks["CQL(H)'s fixed point is CQL-Bohn's (psi = Q^k)"].append(
            np.abs(bohn.V - h.V).max() < ATOL
        )
        lw = cql(mdp, left, alpha=alpha)
        checks["always-left data: V_CQL = -1 and kappa = 1 at every alpha"].append(
            np.allclose(lw.V[:-1], -1.0, atol=ATOL, rtol=0) and abs(kappa(lw) - 1.0) < ATOL
        )
    rows = np.array(rows)
    zero = cql(mdp, mix, alpha=0.0)
    checks["alpha = 0: V_CQL = V* (closed form), kappa = 0.9/0.1"].append(
        np.allclose(zero.V, V_star, atol=ATOL, rtol=0) and abs(kappa(zero) - 9.0) < 1e-9
    )
    print(f"lineworld n = {N_ALPHA}, gamma = {GAMMA}, pi_b = 0.9 left + 0.1 right, "
          f"V*(0) = {V_star[0]:.4f}")  # fmt: skip
    print("   alpha  V*-V_CQL  V^pi-V_CQL J(pi_CQL)  kappa H      Bohn        IM")
    for alpha, row in zip(alphas, rows, strict=True):
        print(f"{alpha:8.3g} " + " ".join(f"{v:9.4f}" for v in row))
    print("always-left pi_b: V_CQL(0) = -1, kappa = 1 at every alpha (one supported action)")
    fig, axes = plt.subplots(1, 2, figsize=(10, 3.8), layout="constrained")
    axes[0].semilogx(alphas, rows[:, 0], "o-", ms=3, label=r"$V^*(0) - V_{\rm CQL}(0)$")
    axes[0].semilogx(alphas, rows[:, 1], "s--", ms=3, label=r"$V^{\pi}(0) - V_{\rm CQL}(0)$, "
                     r"$\pi$ greedy in $Q_{\rm CQL}$")  # fmt: skip
    axes[0].axhline(0.0, color="k", lw=0.8)
    axes[0].set(xlabel=r"$\alpha$", ylabel="gap at the start", title="conservatism, n = 20")
    for k, label in ((3, "CQL(H)"), (4, "CQL-Bohn"), (5, f"CQL-IM (temp = {TEMP})")):
        axes[1].loglog(alphas, rows[:, k], "o-" if k == 3 else "--", ms=3, label=label)
    axes[1].axhline(1.0, color="k", lw=0.8, label="always-left data (κ = 1)")
    axes[1].set(xlabel=r"$\alpha$", ylabel=r"$\kappa$ (max over states)", title="conditioning")
    for ax in axes:
        ax.legend(fontsize=8)
    fig.savefig(args.out / "cql_lineworld_alpha.png", dpi=120)

    # 2. Online Q-learning against offline CQL as the number of states grows.
    table = []
    for n in sizes:
        mdp = envs.make(f"lineworld:n={n}", gamma=GAMMA)
        left, mix = behaviours(mdp)
        V_star = lineworld_optimal_values(n, GAMMA)
        online = dp.value_iteration(mdp, tol=1e-10)  # exact Q-learning on full-coverage data
        data = generate_dataset(mdp, left, episodes=100, horizon=n, seed=0)
        emp = empirical_mdp(data, gamma=GAMMA, nu0=mdp.nu0)
        offline, offline_mix = cql(emp.mdp, emp.pi_b, alpha=ALPHA_N), cql(mdp, mix, alpha=ALPHA_N)
        # Rounded to 1e-12 so that a roundoff regret prints as 0.0000, not -0.0000.
        regret = [round(V_star[0] - dp.policy_value(mdp, sol.policy), 12) + 0.0
                  for sol in (online, offline, offline_mix)]  # fmt: skip
        table.append((n, *regret, online.iterations, offline_mix.iterations))
        checks["online: V(0) = V*(0), regret 0; left data: regret V*(0) + 1"].append(
            abs(online.V[0] - V_star[0]) < ATOL
            and abs(regret[0]) < ATOL
            and abs(regret[1] - (V_star[0] + 1.0)) < ATOL
        )
    table = np.array(table)
    print(f"\nregret V*(0) - V^pi(0) of the greedy policy; CQL alpha = {ALPHA_N}")
    print("    n    online left data  0.9-left VI iters CQL iters")
    for n, *regret, it_vi, it_cql in table:
        print(f"{n:5.0f} " + " ".join(f"{v:9.4f}" for v in regret) + f" {it_vi:8.0f} {it_cql:9.0f}")
    labels = ("online Q-learning (Q*)", "offline CQL, always-left data", "offline CQL, 0.9-left")
    fig, axes = plt.subplots(1, 2, figsize=(10, 3.8), layout="constrained")
    for k, (label, style) in enumerate(zip(labels, ("o-", "s--", "^:"), strict=True), 1):
        axes[0].semilogx(table[:, 0], table[:, k], style, label=label)
    axes[0].set(xlabel="number of states n", ylabel="regret at the fixed point", title="regret")
    axes[1].loglog(table[:, 0], table[:, 4], "o-", label="value iteration (online)")
    axes[1].loglog(table[:, 0], table[:, 5], "^:", label=f"CQL(H), α = {ALPHA_N}, 0.9-left")
    axes[1].set(xlabel="number of states n", ylabel="iterations to tol 1e-10", title="iterations")
    for ax in axes:
        ax.legend(fontsize=8)
    fig.savefig(args.out / "cql_lineworld_states.png", dpi=120)
    plt.close("all")

    verdicts = {name: all(values) for name, values in checks.items()}
    print("\nknown answers:")
    for name, ok in verdicts.items():
        print(f"  {'ok  ' if ok else 'FAIL'} {name}")
    if not all(verdicts.values()):
        print("FAILED: a known answer was missed", file=sys.stderr)
        return 1
    print("OK: offline CQL's regret grows with n, online Q-learning's is 0")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
