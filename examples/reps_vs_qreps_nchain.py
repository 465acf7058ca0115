r"""REPS vs. Q-REPS on NChain, exactly and from samples (Figs. 3 and 5 of the validation paper).

Reproduces §V of "Validating Logistic Q-Learning" (``papers/validating-logistic-q-learning.txt``):
Fig. 3 (reward per episode of Q-REPS and REPS on NChain, n = 5, slip = 0.2) and Fig. 5 (REPS at
γ < 1 against γ = 1, where the paper reports that REPS "was not able to achieve any learning"
because "the value function collapses").

REPS (Peters et al. 2010) is the proximal point method on the occupancy LP,

.. math::

    p_{k+1} = \arg\max_p\ \langle p, r\rangle - \tfrac1\eta D(p\,\|\,p_k)
    \quad\text{s.t.}\quad \textstyle\sum_a p(s',a) = \gamma\sum_{s,a}P(s'|s,a)p(s,a)
    + (1-\gamma)\nu_0(s'),

solved through its dual :math:`g(V) = \frac1\eta\log\sum p_k e^{\eta\delta_V} + (1-\gamma)
\langle\nu_0, V\rangle`, :math:`\delta_V = r + \gamma PV - V`. Q-REPS (Bas-Serrano et al. 2021,
Eq. (9)) minimizes the logistic Bellman error
:math:`\mathcal G(\theta) = \frac1\eta\log\sum p_k e^{\eta(r + \gamma PV_\theta - Q_\theta)}
+ (1-\gamma)\langle\nu_0, V_\theta\rangle` with :math:`V_\theta = \frac1\alpha\log\sum_a\pi_k
e^{\alpha Q_\theta}`. "Exact" runs use P (:func:`exactrl.reps.reps`, :func:`exactrl.qreps.qreps`);
"sampled" runs draw N transitions from :math:`p_k` per iteration (:func:`exactrl.sampled.
sampled_reps`, and MinMax-Q-REPS, Algorithm 1, :func:`exactrl.sampled.minmax_qreps`). Every curve
is the exact :math:`J(\pi_k)`; for γ = 1 that is the average reward, :math:`g^* = 3.6768`.

What the exact answer shows: exact REPS at γ = 1 converges to :math:`g^* = 3.6768` (gap 0 to
float64), so REPS itself does not fail at γ = 1 and the value function does not "collapse"; the
failure in Fig. 5 comes from the paper's sampled implementation and its choices. The sampled REPS
here refuses γ = 1 (``UnsupportedDiscountError``); at γ = 0.9999, the closest it accepts, with the
paper's η = 2 (Table I) it learns the optimal policy like at γ = 0.99 (the script prints the
numbers). Run ``python examples/reps_vs_qreps_nchain.py [--fast] [--out DIR]``.
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

import numpy as np

from exactrl import envs
from exactrl.envs.nchain import nchain_optimal_values
from exactrl.errors import UnsupportedDiscountError
from exactrl.qreps import qreps
from exactrl.reps import reps
from exactrl.sampled import minmax_qreps, sampled_reps

GAMMA = 0.99  # Table I (REPS)
ETA_REPS = 2.0  # Table I
ETA_QREPS, BETA, BETA_PRIME, T = 5.0, 0.05, 0.1, 300  # Table II; alpha is not given: alpha = eta
GAMMA_NEAR_ONE = 0.9999  # the closest to 1 that the sampled solvers accept
AVERAGE_REWARD_STAR = 3.6768  # g* of NChain(n=5, slip=0.2) at gamma = 1 (exact REPS/Q-REPS/DP)
#: Exact REPS/Q-REPS reach J* to float64 in ~10 steps; 1e-6 relative leaves room for L-BFGS tol.
RELATIVE_GAP = 1e-6


def seeds_of(solver, n_seeds: int, **kwargs) -> np.ndarray:
    """J(pi_k), k = 0..K, of a sampled solver for seeds 0..n_seeds-1, shape (n_seeds, K+1)."""
    runs = [solver(rng=np.random.default_rng(seed), **kwargs) for seed in range(n_seeds)]
    return np.array([run.extras["policy_values"] for run in runs])


def show(name: str, curve: np.ndarray) -> None:
    print(f"  {name:<34s}" + " ".join(f"{v:9.4f}" for v in curve))


def band(ax, k, runs, label, ref=1.0) -> None:
    """Mean ± std over seeds of J(pi_k) / ref."""
    mean, std = runs.mean(0) / ref, runs.std(0) / ref
    line = ax.plot(k, mean, label=f"{label} (mean ± std, {len(runs)} seeds)")[0]
    ax.fill_between(k, mean - std, mean + std, color=line.get_color(), alpha=0.2)


def save(fig, ax, path: Path, **labels) -> None:
    ax.set(xlabel="iteration k", **labels)
    ax.legend(fontsize=8)
    fig.tight_layout()
    fig.savefig(path, dpi=120)


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--fast", action="store_true", help="small K, N and seeds (< 20 s)")
    parser.add_argument("--out", type=Path, default=Path("examples/out"))
    args = parser.parse_args(argv)
    K, N, n_seeds, steps = (6, 300, 2, 100) if args.fast else (30, 2000, 5, T)

    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    args.out.mkdir(parents=True, exist_ok=True)
    mdp, mdp_avg, mdp_near = (envs.make("nchain", gamma=g) for g in (GAMMA, 1.0, GAMMA_NEAR_ONE))
    k = np.arange(K + 1)

    # Fig. 3: J(pi_k) at gamma = 0.99.
    exact_reps = reps(mdp, eta=ETA_REPS, iterations=K)
    exact_qreps = qreps(mdp, eta=ETA_QREPS, alpha=ETA_QREPS, iterations=K)
    J_star = exact_reps.extras["history"][-1] + exact_reps.certificate["policy_gap"]
    s_reps = seeds_of(sampled_reps, n_seeds, mdp=mdp, eta=ETA_REPS, iterations=K, transitions=N)
    mm = seeds_of(minmax_qreps, n_seeds, mdp=mdp, eta=ETA_QREPS, alpha=ETA_QREPS, iterations=K,
                  transitions=N, steps=steps, beta=BETA, beta_prime=BETA_PRIME)  # fmt: skip
    print(f"Fig. 3: J(pi_k), NChain gamma = {GAMMA}, J* = {J_star:.4f}, K = {K}, N = {N}")
    show("exact REPS (eta=2)", exact_reps.extras["history"])
    show("exact Q-REPS (eta=alpha=5)", exact_qreps.extras["history"])
    show(f"sampled REPS mean of {n_seeds}", s_reps.mean(0))
    show(f"MinMax-Q-REPS mean of {n_seeds}", mm.mean(0))
    fig, ax = plt.subplots(figsize=(6, 4))
    ax.plot(k, exact_reps.extras["history"], "o-", label="exact REPS")
    ax.plot(k, exact_qreps.extras["history"], "s--", label="exact Q-REPS")
    band(ax, k, s_reps, "sampled REPS")
    band(ax, k, mm, "MinMax-Q-REPS")
    ax.axhline(J_star, color="k", lw=0.8, label=f"optimal J* = {J_star:.2f}")
    save(fig, ax, args.out / "fig3_reps_qreps.png", ylabel=r"$J(\pi_k)$", title=f"γ = {GAMMA}")

    # Fig. 5: REPS at gamma < 1 vs gamma = 1, each J(pi_k) divided by its optimum.
    exact_avg = reps(mdp_avg, eta=ETA_REPS, iterations=K)
    g_star = exact_avg.extras["history"][-1] + exact_avg.certificate["policy_gap"]
    try:
        sampled_reps(mdp_avg, eta=ETA_REPS, iterations=K, transitions=N, rng=None)
        raise AssertionError("sampled_reps accepted gamma = 1; update this example")
    except UnsupportedDiscountError as error:
        print(f"\nsampled REPS at gamma = 1 is not run: {str(error).split(';')[0]}")
    near_star = nchain_optimal_values(gamma=GAMMA_NEAR_ONE)[0]  # by enumeration (2**5 policies)
    s_near = seeds_of(
        sampled_reps, n_seeds, mdp=mdp_near, eta=ETA_REPS, iterations=K, transitions=N
    )
    print(f"Fig. 5: REPS (eta=2), J(pi_k) in average-reward units (1-gamma)J; g* = {g_star:.4f}")
    show("exact REPS gamma=0.99", (1 - GAMMA) * exact_reps.extras["history"])
    show("exact REPS gamma=1", exact_avg.extras["history"])
    show("sampled REPS gamma=0.99", (1 - GAMMA) * s_reps.mean(0))
    show(f"sampled REPS gamma={GAMMA_NEAR_ONE}", (1 - GAMMA_NEAR_ONE) * s_near.mean(0))
    fig, ax = plt.subplots(figsize=(6, 4))
    ax.plot(k, exact_reps.extras["history"] / J_star, "o-", label=f"exact REPS, γ = {GAMMA}")
    ax.plot(k, exact_avg.extras["history"] / g_star, "s--", label="exact REPS, γ = 1")
    band(ax, k, s_reps, f"sampled REPS, γ = {GAMMA}", J_star)
    band(ax, k, s_near, f"sampled REPS, γ = {GAMMA_NEAR_ONE} (γ = 1 refused)", near_star)
    ax.axhline(1.0, color="k", lw=0.8, label="optimum")
    save(fig, ax, args.out / "fig5_reps_gamma.png", ylabel=r"$J(\pi_k)\,/\,J^*$", title="η = 2")
    plt.close("all")

    # The known answer.
    gaps = {
        "exact REPS gamma=0.99": (J_star - exact_reps.extras["history"][-1]) / J_star,
        "exact Q-REPS gamma=0.99": (J_star - exact_qreps.extras["history"][-1]) / J_star,
        "exact REPS gamma=1": abs(AVERAGE_REWARD_STAR - exact_avg.extras["history"][-1]) / g_star,
    }
    print(f"\nrelative gaps to the optimum (must be < {RELATIVE_GAP:g}):")
    for name, gap in gaps.items():
        print(f"  {name:<26s} {gap:.2e}")
    near = s_near.mean(0)[-1] / near_star
    verdict = "learns the optimal policy" if near > 0.95 else "also fails to learn"
    print(
        f"exact REPS at gamma = 1 reaches g = {exact_avg.extras['history'][-1]:.4f} "
        f"(g* = {AVERAGE_REWARD_STAR}): REPS itself does not fail at gamma = 1.\n"
        f"Sampled REPS (eta = 2, N = {N}) refuses gamma = 1; at gamma = {GAMMA_NEAR_ONE} it ends "
        f"at {near:.1%} of its optimum: it {verdict}."
    )
    if not all(gap < RELATIVE_GAP for gap in gaps.values()):
        print("FAILED: an exact solver missed the known optimum", file=sys.stderr)
        return 1
    print("OK: exact REPS and Q-REPS reach the known optimum")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
