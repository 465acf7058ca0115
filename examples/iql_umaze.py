r"""IQL on the toy U-maze, exactly: true V*, one-step evaluation (τ = 0.5) and IQL (τ = 0.9).

Reproduces Fig. 2 of Kostrikov, Nair & Levine, "Offline reinforcement learning with implicit
Q-learning", ICLR 2022 (``papers/iql-slides.txt`` p. 15-16): a U-shaped maze, reward 10 on
entering the goal, data = 1 optimal trajectory + 99 uniform-random ones
(:func:`exactrl.datasets.iql_maze_dataset`), and heatmaps of (b) the true :math:`V^*`,
(c) one-step policy evaluation and (d) IQL. The slides' reading: the one-step values "decay
faster than the true value function", IQL "closely approximates V*".

Every value here is an exact fixed point on the dataset's empirical MDP :math:`(\hat P, \hat r,
\hat\pi_b)` (:func:`exactrl.datasets.empirical_mdp`), not a network trained by SGD. With exact
minimization of both IQL losses the stationary point solves (:func:`exactrl.iql.iql`)

.. math::

    V_\tau(s) = \mathcal E_\tau\{Q_\tau(s, a) : a \sim \hat\pi_b(\cdot\mid s)\},\qquad
    Q_\tau = \hat r + \gamma \hat P V_\tau,

with :math:`\mathcal E_\tau` the τ-expectile. τ = 0.5 is the mean, so :math:`V_{0.5} =
V^{\hat\pi_b}` — exactly the one-step (SARSA) evaluation of the baseline; :math:`V_\tau` grows
with τ towards :math:`V^*_{\rm supp}`, the optimal value using only actions in the data
(Kostrikov et al., Lemma 1). The maze is deterministic and the optimal path is in the data, so
:math:`V^*_{\rm supp}(\text{start}) = V^*(\text{start}) = 10\,\gamma^{L-1}`, :math:`L` = the
shortest path length. The script also traces :math:`V_\tau(\text{start})` against τ, on the
empirical MDP and on the true MDP with a uniform :math:`\pi_b`, and prints the true value of the
AWR policies :math:`\pi \propto \hat\pi_b e^{\beta(Q - V)}` with β = 10 (the paper's AntMaze
value, with τ = 0.9) and of the greedy policies over the data's actions.

What the exact answer shows: the figure is reproduced — at the start :math:`V^* = 8.60`, IQL
7.92, one-step 0.48 (its values fall off away from G much faster than V*). IQL's AWR policy is
better (J = 7.87 against 7.55), but the slides' "one-step policy dominated by noise" is not what
the exact fixed point gives: the greedy policies of both are optimal (J = 8.60).
Run ``python examples/iql_umaze.py [--fast] [--out DIR]``.
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

import numpy as np

from exactrl import dp, envs
from exactrl.datasets import behavior_policy, empirical_mdp, iql_maze_dataset
from exactrl.envs.gridmaze import shortest_path_length
from exactrl.iql import iql, support_optimal

ENV = "gridmaze:map=umaze"
TAU_ONE_STEP, TAU_IQL, BETA = 0.5, 0.9, 10.0  # IQL paper App. B (AntMaze): tau 0.9, beta 10
#: Two exact routes (pattern policy iteration vs a sparse linear solve) agree to roundoff.
ATOL = 1e-8


def heatmaps(maze, panels: dict[str, np.ndarray], path: Path) -> None:
    import matplotlib.pyplot as plt

    fig, axes = plt.subplots(1, len(panels), figsize=(3.4 * len(panels), 2.6), layout="constrained")
    cmap = plt.get_cmap("viridis").with_extremes(bad="0.35")  # walls and the goal: grey
    vmax = max(float(np.max(v)) for v in panels.values())
    goal = tuple(np.argwhere(maze.state_grid == maze.terminal_state)[0])
    start = tuple(maze.cells[maze.start_state])
    for ax, (title, V) in zip(axes, panels.items(), strict=True):
        # Walls and the goal cell (the terminal, value 0) are masked; G and S are marked.
        image = ax.imshow(maze.to_grid(V[:-1]), cmap=cmap, vmin=0.0, vmax=vmax)
        for (row, col), text in ((goal, "G"), (start, "S")):
            ax.text(col, row, text, ha="center", va="center", color="w", weight="bold")
        ax.set(title=title, xticks=[], yticks=[])
    fig.colorbar(image, ax=axes, shrink=0.8, label="V(s)")
    fig.savefig(path, dpi=120)


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--fast", action="store_true", help="fewer tau points (< 5 s)")
    parser.add_argument("--out", type=Path, default=Path("examples/out"))
    args = parser.parse_args(argv)
    taus = np.linspace(0.5, 0.99, 6 if args.fast else 25)

    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    args.out.mkdir(parents=True, exist_ok=True)
    mdp, maze = envs.make(ENV), envs.geometry(ENV)
    s0, gamma = maze.start_state, mdp.gamma
    data = iql_maze_dataset(mdp)  # 1 optimal + 99 uniform episodes, seed 0
    emp = empirical_mdp(data, gamma=gamma, nu0=mdp.nu0)
    seen = emp.seen[:-1]  # the terminal (last) state is never left
    print(f"{ENV}: S = {mdp.num_states}, gamma = {gamma}; dataset: {len(data)} transitions, "
          f"{int(seen.sum())} of {seen.size} non-terminal pairs seen")  # fmt: skip

    V_star = dp.policy_iteration(mdp).V  # the true MDP
    one_step = iql(emp.mdp, emp.pi_b, tau=TAU_ONE_STEP, beta=BETA)
    iql_sol = iql(emp.mdp, emp.pi_b, tau=TAU_IQL, beta=BETA)
    V_supp = support_optimal(emp.mdp, emp.pi_b).V
    V_b = dp.policy_evaluation(emp.mdp, emp.pi_b)  # V^{pi_b hat}, by a linear solve
    panels = {
        "(b) true optimal V*": V_star,
        f"(c) one-step, τ = {TAU_ONE_STEP}": one_step.V,
        f"(d) IQL, τ = {TAU_IQL}": iql_sol.V,
    }
    print("\nV(start), and the true value J of the AWR (beta = 10) and greedy policies:")
    for name, V in panels.items():
        print(f"  {name:<24s} V(start) = {V[s0]:7.4f}")
    for name, sol in (("one-step", one_step), ("IQL", iql_sol)):
        greedy = dp.greedy_policy(np.where(emp.pi_b > 0, sol.Q, -np.inf))  # over the data's actions
        J_awr, J_greedy = (dp.policy_value(mdp, pi) for pi in (sol.policy, greedy))
        print(f"  {name:<8s} J(AWR) = {J_awr:7.4f}, J(greedy) = {J_greedy:7.4f}")
    print(f"  V*_supp(start) = {V_supp[s0]:.4f} (optimal within the data's actions)")
    heatmaps(maze, panels, args.out / "iql_umaze_values.png")

    # V_tau(start) against tau, on the data and on the true MDP with uniform behaviour.
    uniform = behavior_policy(mdp, "uniform")
    on_data = np.array([iql(emp.mdp, emp.pi_b, tau=t).V[s0] for t in taus])
    on_true = np.array([iql(mdp, uniform, tau=t).V[s0] for t in taus])
    print("\ntau                   " + " ".join(f"{t:7.3f}" for t in taus))
    print("V_tau(start), data    " + " ".join(f"{v:7.4f}" for v in on_data))
    print("V_tau(start), uniform " + " ".join(f"{v:7.4f}" for v in on_true))
    fig, ax = plt.subplots(figsize=(5.5, 3.8))
    ax.plot(taus, on_data, "o-", label="IQL on the dataset's empirical MDP")
    ax.plot(taus, on_true, "s--", label="IQL on the true MDP, uniform π_b")
    ax.axhline(V_star[s0], color="k", lw=0.8, label=f"V*(start) = {V_star[s0]:.3f}")
    title = r"$\tau = 0.5$ gives $V^{\hat\pi_b}$, $\tau \to 1$ gives $V^*_{\rm supp}$"
    ax.set(xlabel=r"expectile $\tau$", ylabel=r"$V_\tau$(start)", title=title)
    ax.legend(fontsize=8)
    fig.tight_layout()
    fig.savefig(args.out / "iql_umaze_tau.png", dpi=120)
    plt.close("all")

    # The known answers.
    closed_form = 10.0 * gamma ** (shortest_path_length(maze) - 1)
    checks = {
        "one-step (tau = 0.5) == V^{pi_b hat} by a linear solve": np.allclose(
            one_step.V, V_b, rtol=0.0, atol=ATOL
        ),
        "V_0.5 <= V_0.9 <= V*_supp <= V* at every state (Lemma 1)": bool(
            np.all(one_step.V <= iql_sol.V + ATOL)
            and np.all(iql_sol.V <= V_supp + ATOL)
            and np.all(V_supp <= V_star + ATOL)
        ),
        "V_tau(start) non-decreasing in tau": bool(np.all(np.diff(on_data) >= -ATOL)),
        "V*(start) == V*_supp(start) == 10 gamma^(L-1)": bool(
            abs(V_star[s0] - closed_form) < ATOL and abs(V_supp[s0] - closed_form) < ATOL
        ),
        "one-step(start) < IQL(start) < V*(start)": bool(
            one_step.V[s0] < iql_sol.V[s0] < V_star[s0]
        ),
    }
    print(
        f"\nknown answers (10 gamma^(L-1) = {closed_form:.6f}, L = {shortest_path_length(maze)}):"
    )
    for name, ok in checks.items():
        print(f"  {'ok  ' if ok else 'FAIL'} {name}")
    if not all(checks.values()):
        print("FAILED: a known answer was missed", file=sys.stderr)
        return 1
    print("OK: IQL's value lies between one-step evaluation and V*, as in the paper's figure")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
