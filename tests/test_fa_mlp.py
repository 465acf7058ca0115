"""A learned MLP on one-hot input against the exact IQL fixed point (issue 9, part 3).

Why this is the bar. ``mlp:64,64`` on one-hot states of the U-maze (36 states) is wide enough to
represent any Q table, so the expected loss over the dataset has the same stationary points as the
table's: the exact IQL fixed point of the data's empirical MDP (``exactrl.iql.iql``). What an MLP
changes is the path: an update at one state moves the others, the targets included. Measured
on this setup (float32, expected loss, Adam at cosine lr 1e-3, 4000 steps, seed 0): with a target
network (polyak 0.05) relative error 9.0e-5 and argmax agreement 1.0 on every state whose actions
the data all show; without one (polyak 1, the target is the network itself, which a table
tolerates at lr 0.1) relative error 0.88 and argmax agreement 0.18 (0.28 at lr 3e-4; at lr 3e-3
it diverges, 55-74 over seeds 0-2). So the bar is the tabular one, 1e-3 relative, with the argmax
agreeing everywhere, and the run without a target network is checked to fail it.
"""

from __future__ import annotations

import numpy as np
import torch

import function_approx as fa
from exactrl import datasets, envs
from exactrl.iql import iql

torch.set_num_threads(1)


def _iql_mlp(polyak: float, steps: int = 4000) -> tuple[float, float]:
    mdp = envs.make("gridmaze:map=umaze")
    config = fa.make_config(
        "iql", steps=steps, lr=1e-3, polyak=polyak, features="mlp:64,64", eval_every=steps
    )
    run = fa.create(config, mdp, data="iql")
    run.fit()
    emp = datasets.empirical_mdp(run.data, gamma=mdp.gamma, nu0=mdp.nu0)
    exact = iql(emp.mdp, emp.pi_b, tau=0.7, beta=3.0, weight_clip=100.0)
    Q, seen = run.q_table(), emp.seen
    relative = np.abs(Q - exact.Q)[seen].max() / np.abs(exact.Q[seen]).max()
    full = seen.all(axis=1)
    agreement = (Q[full].argmax(axis=1) == exact.Q[full].argmax(axis=1)).mean()
    return float(relative), float(agreement)


def test_mlp_on_one_hot_reaches_the_exact_iql_fixed_point():
    relative, agreement = _iql_mlp(polyak=0.05)
    assert relative <= 1e-3  # measured 9.0e-5
    assert agreement == 1.0


def test_without_a_target_network_the_mlp_misses_the_bar():
    relative, agreement = _iql_mlp(polyak=1.0)
    assert relative > 0.1  # measured 0.88
    assert agreement < 0.5  # measured 0.18
