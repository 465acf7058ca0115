r"""EIQL's Theorem 4.1 and §4.3, checked exactly on the IQL U-maze data.

EIQL (``papers/eiql-expectile-q-learning.txt``, Eq. (1)) adds to IQL's in-sample expectile loss,
with probability p, an out-of-sample one over the greedy action :math:`a' = \arg\max_a Q(s, a)`.
In expectation the value loss at a state is

.. math::

    \ell_s(v) = (1-p)\,\mathbb E_{a\sim\pi_b} L_2^\tau(Q(s,a) - v)
              + p\,L_2^{\tau}(\max_{a'} Q(s,a') - v),

and SGD converges to its minimizer, the root of the mixed first-order condition
(``form="minimizer"``, :func:`exactrl.eiql.eiql`). The paper's analysis uses instead the linear
mix :math:`V = (1-p)\,\mathcal E_\tau^{\pi_b}[Q] + p\max_{a'} Q` (``form="paper"``), which is
not that minimizer. **Theorem 4.1** claims an :math:`\epsilon > 0` with
:math:`V_p(s) \le V^*_{\rm supp}(s) = \max_{a:\pi_b(a|s)>0} Q^*(s,a)` for all
:math:`p < \epsilon`. :func:`exactrl.eiql.theorem_4_1` finds the largest such p exactly
(scan + bisection on certified fixed points). The data are the IQL toy maze's (1 optimal + 99
uniform episodes, :func:`exactrl.datasets.iql_maze_dataset`) on its empirical MDP; the two unseen
pairs' Q comes from the true maze (``model=``). The bound breaks at the cell below G, whose
unseen move "up" pays :math:`10 > V^*_{\rm supp} = 10\gamma^2` (the detour right-up-left).

**§4.3** compares, for one-sample losses :math:`X_1 = L_2^\tau(Q(s,a) - V(s))`,
:math:`X_2 = L_2^\tau(Q(s,a') - V(s))`, the Bernoulli-sampled :math:`Y_2 = (1-B)X_1 + BX_2` with
the weighted :math:`Y_1 = (1-p)X_1 + pX_2`, and concludes that sampling lowers the variance.
Exactly (:func:`exactrl.eiql.value_loss_variances`),
:math:`\operatorname{Var}Y_2 - \operatorname{Var}Y_1 = p(1-p)\,\mathbb E[(X_1 - X_2)^2] \ge 0`:
the opposite. The script evaluates both variances at the EIQL fixed point (p = 0.1) for the
dataset's state distribution, and checks them against Monte Carlo.

What the exact answer shows: Theorem 4.1 holds here (some p > 0 keeps the bound) but only up
to p = 0.204 in the paper's form, and the minimizer that SGD actually reaches breaks it from
p = 0.038 on. Sampling B raises the variance at every p in (0, 1), by 1.75× at p = 1/2.
Run ``python examples/eiql_bound.py [--fast] [--out DIR]``.
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

import numpy as np

from exactrl import dp, envs
from exactrl.datasets import empirical_mdp, iql_maze_dataset
from exactrl.eiql import eiql, theorem_4_1, value_loss_variances
from exactrl.expectile import expectile_loss
from exactrl.iql import iql

ENV, TAU, P_VARIANCE = "gridmaze:map=umaze", 0.9, 0.1  # tau: IQL's AntMaze value
FORMS = ("paper", "minimizer")
ATOL = 1e-8  # two exact fixed-point routes agree to roundoff
MC_SIGMAS = 5.0  # Monte Carlo band: 5 standard errors of the sample variance


def draw(dist: np.ndarray, rng: np.random.Generator) -> np.ndarray:
    """One index per row of the row-stochastic ``dist`` (inverse CDF)."""
    u = rng.random((dist.shape[0], 1))
    return np.minimum((u >= np.cumsum(dist, axis=1)).sum(axis=1), dist.shape[1] - 1)


def monte_carlo(inputs, p: float, M: int, rng: np.random.Generator) -> list[float]:
    """[Var Y1, se, Var Y2, se, z] from M draws of (s, a, a', B); z = max |MC - exact| / se."""
    Q, V, d, pi_b, pi = inputs
    s = draw(np.broadcast_to(d, (M, d.size)), rng)
    X1 = expectile_loss(Q[s, draw(pi_b[s], rng)] - V[s], TAU)
    X2 = expectile_loss(Q[s, draw(pi[s], rng)] - V[s], TAU)
    out = []
    for Y in ((1 - p) * X1 + p * X2, np.where(rng.random(M) < p, X2, X1)):
        dev2 = (Y - Y.mean()) ** 2
        out += [dev2.mean(), dev2.std() / np.sqrt(M)]
    e = value_loss_variances(*inputs, p=p, tau=TAU)
    return [*out, max(abs(out[0] - e.var_weighted) / out[1], abs(out[2] - e.var_sampled) / out[3])]


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--fast", action="store_true", help="fewer p and samples (< 10 s)")
    parser.add_argument("--out", type=Path, default=Path("examples/out"))
    args = parser.parse_args(argv)
    ps = np.linspace(0.0, 1.0, 11 if args.fast else 41)
    mc_ps, M = ([0.5], 20_000) if args.fast else ([0.1, 0.3, 0.5, 0.7, 0.9], 400_000)

    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    args.out.mkdir(parents=True, exist_ok=True)
    mdp, maze = envs.make(ENV), envs.geometry(ENV)
    gamma, s0 = mdp.gamma, maze.start_state
    data = iql_maze_dataset(mdp)
    emp = empirical_mdp(data, gamma=gamma, nu0=mdp.nu0)
    M_hat, pi_b, V_star = emp.mdp, emp.pi_b, dp.policy_iteration(mdp).V

    # Theorem 4.1, both forms: the largest p with V_p <= V*_supp at every state.
    thm = {form: theorem_4_1(M_hat, pi_b, tau=TAU, form=form, model=mdp) for form in FORMS}
    bad, rhs = thm["paper"].worst_state, thm["paper"].rhs
    print(f"Theorem 4.1 on {ENV}, IQL data, tau = {TAU}:")
    for form, c in thm.items():
        cell = tuple(maze.cells[c.worst_state].tolist())
        print(f"  {form:<9s} p_max = {c.p_max:.6f}, fails first at state {c.worst_state} {cell}")
    Q_star = mdp.backup(V_star)
    print(f"  there V*_supp = {rhs[bad]:.6f} (10 gamma^2), max_a Q* = {Q_star[bad].max():.6f}")
    V_p = {
        form: np.array([eiql(M_hat, pi_b, p=p, tau=TAU, form=form, model=mdp).V for p in ps])
        for form in FORMS
    }
    shown = slice(None, None, len(ps) // 10)  # print p = 0, 0.1, ..., 1
    print("\np                     " + " ".join(f"{p:7.3f}" for p in ps[shown]))
    for form, V in V_p.items():
        print(f"V_p(bad), {form:<11s} " + " ".join(f"{v:7.4f}" for v in V[shown, bad]))
        print(f"V_p(start), {form:<9s} " + " ".join(f"{v:7.4f}" for v in V[shown, s0]))
    fig, axes = plt.subplots(1, 2, figsize=(10, 3.8), layout="constrained")
    for ax, s, name in ((axes[0], bad, f"state {bad}, below G"), (axes[1], s0, "start")):
        for (form, V), style, color in zip(V_p.items(), ("o-", "s--"), ("C0", "C1"), strict=True):
            ax.plot(ps, V[:, s], style, color=color, ms=3, label=f"EIQL, form = {form}")
            ax.axvline(thm[form].p_max, color=color, ls=":", label=f"p_max = {thm[form].p_max:.3f}")
        ax.axhline(rhs[s], color="k", lw=0.8, label=r"$V^*_{\rm supp}$ (the bound)")
        ax.set(xlabel="p", ylabel=r"$V_p(s)$", title=f"{name}, τ = {TAU}")
    axes[0].legend(fontsize=7)
    fig.savefig(args.out / "eiql_theorem41.png", dpi=120)

    # §4.3 at the EIQL fixed point for p = 0.1: the variance of the two estimators against p.
    sol = eiql(M_hat, pi_b, p=P_VARIANCE, tau=TAU, model=mdp)
    d = np.bincount(data.s, minlength=mdp.num_states) / len(data)  # the dataset's states
    inputs = (sol.Q, sol.V, d, pi_b, sol.policy)
    exact = [value_loss_variances(*inputs, p=float(p), tau=TAU) for p in ps]
    rng = np.random.default_rng(0)
    mc = {p: monte_carlo(inputs, p, M, rng) for p in mc_ps}
    z = max(row[-1] for row in mc.values())
    print(f"\n§4.3 at the EIQL fixed point (p = {P_VARIANCE}), one-sample losses:")
    print("  Var Y1 (weighted)  " + " ".join(f"{e.var_weighted:.2e}" for e in exact[shown]))
    print("  Var Y2 (Bernoulli) " + " ".join(f"{e.var_sampled:.2e}" for e in exact[shown]))
    for p, (v1, s1, v2, s2, _) in mc.items():
        print(f"  Monte Carlo p = {p}: Var Y1 = {v1:.3e} ± {s1:.0e}, Var Y2 = {v2:.3e} ± {s2:.0e}")
    fig, ax = plt.subplots(figsize=(5.5, 3.8), layout="constrained")
    ax.plot(ps, [e.var_weighted for e in exact], "C0-", label=r"Var $Y_1$, weighted (exact)")
    ax.plot(ps, [e.var_sampled for e in exact], "C1--", label=r"Var $Y_2$, Bernoulli (exact)")
    values = np.array(list(mc.values()))
    for k, fmt in ((0, "C0o"), (2, "C1^")):
        label = f"Monte Carlo $Y_{k // 2 + 1}$ (± {MC_SIGMAS:g} se, M = {M})"
        ax.errorbar(mc_ps, values[:, k], MC_SIGMAS * values[:, k + 1], fmt=fmt, label=label)
    ax.set(xlabel="p", ylabel="variance of the value loss", title="§4.3: sampling B adds variance")
    ax.legend(fontsize=7)
    fig.savefig(args.out / "eiql_variances.png", dpi=120)
    plt.close("all")

    # The known answers.
    V_iql = iql(M_hat, pi_b, tau=TAU).V  # policy iteration over sign patterns
    checks = {
        "both forms: p = 0 is IQL, p = 1 is V* of the true maze": all(
            np.abs(V[0] - V_iql).max() < ATOL and np.abs(V[-1] - V_star).max() < ATOL
            for V in V_p.values()
        ),
        "Theorem 4.1 holds (p_max > 0), but only up to p_max < 1": all(
            0.0 < c.p_max < 1.0 for c in thm.values()
        ),
        "it fails below G, where V*_supp = 10 gamma^2 < 10 = Q*(unseen up)": bool(
            all(c.worst_state == bad for c in thm.values())
            and abs(rhs[bad] - 10 * gamma**2) < ATOL
            and abs(Q_star[bad].max() - 10.0) < ATOL
        ),
        "Var Y2 - Var Y1 = p(1-p) E(X1-X2)^2 >= 0 at every p": all(
            e.gap >= 0 and abs(e.gap - e.p * (1 - e.p) * e.mean_squared_difference) < ATOL
            for e in exact
        ),
        f"Monte Carlo within {MC_SIGMAS:g} se of the closed form ({z:.2f} se)": z <= MC_SIGMAS,
    }
    print("\nknown answers:")
    for name, ok in checks.items():
        print(f"  {'ok  ' if ok else 'FAIL'} {name}")
    if not all(checks.values()):
        print("FAILED: a known answer was missed", file=sys.stderr)
        return 1
    print("OK: Theorem 4.1 holds only for small p, and sampling B never lowers the variance")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
