"""The CQL paper's diagnostics logged by a training run (part 6 of issue 9), end to end: the κ a
tabular CQL(H) run logs equals the κ of the exact fixed point's Hessian."""

from __future__ import annotations

import numpy as np
import torch

import function_approx as fa
from exactrl import cql, datasets, envs

torch.set_num_threads(1)


def test_logged_kappa_is_the_exact_fixed_points():
    r"""With one-hot parameters the expected CQL(H) loss is :math:`\sum_s \hat d(s) f_s(q_s)`, so
    its Hessian is block diagonal with blocks :math:`\hat d(s) H_s` (:func:`exactrl.cql.
    cql_state_hessian`) and :math:`\kappa = \max_s \hat d(s)\lambda_{\max}(H_s) / \min_s \hat
    d(s)\lambda_{\min}(H_s)`. NChain's uniform data show every pair, so the learner's log-sum-exp
    and the exact one range over the same actions. Measured: logged 48.40 against exact 48.40
    (relative gap 2e-6 after 1000 steps, the Q error being 6e-4 of max|Q*|)."""
    mdp = envs.make("nchain:gamma=0.9")
    config = fa.make_config(
        "cql", steps=1000, lr=0.5, eval_every=1000, diagnostics=True, dtype="float64"
    )
    run = fa.create(config, mdp, data="uniform,episodes=200")
    summary = run.fit()

    emp = datasets.empirical_mdp(run.data, gamma=mdp.gamma, nu0=mdp.nu0)
    assert emp.seen.all()
    exact = cql.cql(emp.mdp, emp.pi_b, alpha=1.0)
    d = emp.counts.sum(axis=1) / emp.counts.sum()
    eigenvalues = np.linalg.eigvalsh(cql.cql_state_hessian(exact.Q, emp.pi_b, 1.0))
    kappa = (d * eigenvalues[:, -1]).max() / (d * eigenvalues[:, 0]).min()
    assert abs(summary["kappa"] - kappa) <= 1e-4 * kappa
    assert summary["kappa"] > 2.0  # not a trivially conditioned problem
