"""The average reward of multichain MDPs (γ = 1): the multichain LP (lp_models.occupancy) and
multichain policy iteration (exactrl.dp), against each other and against brute force.

The brute-force oracle shares no code with either route: it enumerates every deterministic policy
and evaluates its gain with dense numpy written here (recurrent classes from a transitive closure,
stationary distributions by least squares, absorption by a dense solve). A deterministic policy
is optimal from every state at once (Puterman Thm 9.1.8), so g*(s) = max_d g^d(s).
"""

from __future__ import annotations

import itertools

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from exactrl import InvalidInputError, TabularMDP, dp, envs
from exactrl.cli import main
from exactrl.qreps import qreps
from exactrl.reps import reps
from lp_models import solve_occupancy_lp
from tests.strategies import mdps
from tests.test_lp import average_reward_policy_iteration, nchain

#: The brief's agreement of the two routes (LP polished vs multichain policy iteration, and each
#: against brute force), relative to max(1, max |r|).
ROUTE_TOL = 1e-8
#: The conic solution itself (Clarabel at gap tolerance 1e-10): its gain vector and certificate.
CONIC_TOL = 1e-7
#: Hypothesis examples (each: two or three small conic solves plus up to 3^5 dense evaluations).
EXAMPLES = 25


# ------------------------------------------------------------------ the independent oracle


def dense_gain(P_pi: np.ndarray, r_pi: np.ndarray) -> np.ndarray:
    """g = P* r of a Markov chain, dense and from first principles."""
    S = r_pi.size
    reach = (P_pi > 0) | np.eye(S, dtype=bool)
    for _ in range(S):  # transitive closure
        reach = reach | ((reach.astype(int) @ reach.astype(int)) > 0)
    # s is recurrent iff every state it reaches reaches it back.
    recurrent = np.array([np.all(reach[reach[s], s]) for s in range(S)])
    g = np.zeros(S)
    done = np.zeros(S, dtype=bool)
    for s in np.flatnonzero(recurrent):
        if done[s]:
            continue
        members = np.flatnonzero(reach[s] & reach[:, s])
        k = members.size
        block = P_pi[np.ix_(members, members)]
        system = np.vstack([(np.eye(k) - block).T, np.ones(k)])
        mu = np.linalg.lstsq(system, np.append(np.zeros(k), 1.0), rcond=None)[0]
        g[members] = mu @ r_pi[members]
        done[members] = True
    T, R = np.flatnonzero(~recurrent), np.flatnonzero(recurrent)
    if T.size:
        g[T] = np.linalg.solve(np.eye(T.size) - P_pi[np.ix_(T, T)], P_pi[np.ix_(T, R)] @ g[R])
    return g


def brute_force_gain(mdp: TabularMDP) -> np.ndarray:
    """g*(s) = max over deterministic policies using feasible actions of g^d(s)."""
    S = mdp.num_states
    P = mdp.dense_P()
    feasible = [np.flatnonzero(mdp.actions[s]) for s in range(S)]
    best = np.full(S, -np.inf)
    for actions in itertools.product(*feasible):
        actions = np.array(actions)
        g = dense_gain(P[np.arange(S), actions], mdp.r[np.arange(S), actions])
        best = np.maximum(best, g)
    return best


@st.composite
def multichain_mdps(draw, max_states: int = 5, max_actions: int = 3) -> TabularMDP:
    """A random MDP with several closed groups of states: states get random group labels, and a
    pair moves only within its group or, unless the group is drawn closed, to groups of higher
    label; rewards differ by group, so the optimal gain does too."""
    S = draw(st.integers(2, max_states))
    A = draw(st.integers(1, max_actions))
    rng = np.random.default_rng(draw(st.integers(0, 2**32 - 1)))
    groups = draw(st.integers(2, S))
    group = rng.integers(0, groups, size=S)
    closed = rng.random(groups) < 0.5
    # (s, t) allowed: t in the same group, or in a later one if the group of s is not closed.
    same = group[None, :] == group[:, None]
    allowed = same | ((group[None, :] > group[:, None]) & ~closed[group][:, None])
    weights = rng.exponential(size=(S, A, S)) * (rng.random((S, A, S)) < 0.5) * allowed[:, None]
    own = np.where(weights.sum(axis=2) == 0.0)
    weights[own[0], own[1], own[0]] = 1.0  # keep every row a distribution: a self-loop
    P = weights / weights.sum(axis=2, keepdims=True)
    r = rng.normal(size=(S, A)) + 3.0 * group[:, None]
    nu0 = rng.exponential(size=S) * (rng.random(S) < 0.6)
    nu0[rng.integers(S)] += 1.0
    return TabularMDP(P=P, r=r, gamma=1.0, nu0=nu0 / nu0.sum(), name="multichain")


def assert_conic_certified(sol) -> None:
    for key in ("duality_gap", "flow_residual", "primal_infeasibility", "dual_infeasibility"):
        assert sol.certificate[key] < CONIC_TOL, (key, sol.certificate[key])
    assert sol.certificate["multiplier_gap"] < CONIC_TOL
    assert sol.certificate["gain_residual"] < CONIC_TOL


def assert_routes_agree(mdp: TabularMDP, g_star: np.ndarray) -> None:
    """Both routes, the polished and the conic LP, and the returned policy's exact value."""
    scale = max(1.0, float(np.abs(mdp.finite_r).max()))
    value = float(mdp.nu0 @ g_star)
    lp = solve_occupancy_lp(mdp)
    pi = dp.multichain_policy_iteration(mdp)
    assert lp.status == "optimal" and pi.status == "optimal"
    assert lp.objective == pytest.approx(value, abs=ROUTE_TOL * scale)
    assert pi.objective == pytest.approx(value, abs=ROUTE_TOL * scale)
    assert lp.extras["gain"] == lp.extras["polished_objective"] == lp.objective
    assert lp.extras["gain_vector"] == pytest.approx(g_star, abs=ROUTE_TOL * scale)
    assert pi.extras["gain_vector"] == pytest.approx(g_star, abs=ROUTE_TOL * scale)
    assert lp.extras["conic_gain_vector"] == pytest.approx(g_star, abs=CONIC_TOL * scale)
    assert lp.extras["conic_objective"] == pytest.approx(value, abs=CONIC_TOL * scale)
    # The policies attain it: their exact average reward from nu0 (Cesàro limit of exactrl.dp).
    assert dp.policy_value(mdp, lp.policy) == pytest.approx(value, abs=ROUTE_TOL * scale)
    assert dp.policy_value(mdp, pi.policy) == pytest.approx(value, abs=ROUTE_TOL * scale)
    g, _ = dp.gain_and_bias(mdp, lp.extras["conic_policy"])
    assert np.all(g <= g_star + ROUTE_TOL * scale)  # as every policy's
    assert_conic_certified(lp)
    # The returned (g, V) solve the multichain optimality equations.
    assert lp.certificate["polished_gain_residual"] < 1e-10 * scale
    assert lp.certificate["polished_bellman_residual"] < 1e-9 * scale
    assert pi.certificate["gain_residual"] < 1e-10 * scale
    assert pi.certificate["bias_residual"] < 1e-9 * scale


# ------------------------------------------------------------------ known answers


def two_absorbing(nu0=(0.5, 0.5)) -> TabularMDP:
    P = np.zeros((2, 1, 2))
    P[0, 0, 0] = P[1, 0, 1] = 1.0
    return TabularMDP(P=P, r=[[1.0], [2.0]], gamma=1.0, nu0=list(nu0))


def transient_class_mdp(nu0=(0.5, 0.5, 0.0, 0.0, 0.0)) -> TabularMDP:
    """Five states, three actions (rewards 0 unless given):

    - 0: a0 -> 1 (pays 0); a1 -> 3 or 4 with probability 1/2 each (pays 0); a2 stays, pays 1.
    - {1, 2}: a periodic class, 1 -> 2 pays 0, 2 -> 1 pays 4 (every action): gain 2.
    - 3: absorbing, pays 3. 4: a0 stays (0); a1 -> 3 paying -10.
    g* = (3, 2, 2, 3, 3): from 0 the best is a1 (gain 3/2 + 3/2 through 4 -> 3), not the class
    {1, 2} nor staying; 4 is transient under the optimal policy. From nu0 = (1/2, 1/2, 0, 0, 0):
    <nu0, g*> = 2.5 < max g* = 3.
    """
    S, A = 5, 3
    P = np.zeros((S, A, S))
    r = np.zeros((S, A))
    P[0, 0, 1] = 1.0
    P[0, 1, 3] = P[0, 1, 4] = 0.5
    P[0, 2, 0] = 1.0
    r[0, 2] = 1.0
    P[1, :, 2] = 1.0
    P[2, :, 1] = 1.0
    r[2, :] = 4.0
    P[3, :, 3] = 1.0
    r[3, :] = 3.0
    P[4, 0, 4] = P[4, 2, 4] = 1.0
    P[4, 1, 3] = 1.0
    r[4, 1] = -10.0
    return TabularMDP(P=P, r=r, gamma=1.0, nu0=list(nu0), name="transient-class")


def test_two_absorbing_states_value_is_the_mean_of_the_gains():
    """The issue's example: objective = policy value = 1.5 (the unichain LP said 2)."""
    mdp = two_absorbing()
    assert brute_force_gain(mdp) == pytest.approx([1.0, 2.0])
    assert_routes_agree(mdp, np.array([1.0, 2.0]))
    sol = solve_occupancy_lp(mdp)
    assert sol.objective == pytest.approx(1.5, abs=1e-12)
    assert sol.extras["bias"].startswith("feasible (not unique")


def test_transient_class_with_different_gains():
    mdp = transient_class_mdp()
    g_star = np.array([3.0, 2.0, 2.0, 3.0, 3.0])
    assert brute_force_gain(mdp) == pytest.approx(g_star)
    assert_routes_agree(mdp, g_star)
    sol = solve_occupancy_lp(mdp)
    assert sol.objective == pytest.approx(2.5, abs=1e-12)
    assert sol.policy[0].tolist() == [0.0, 1.0, 0.0]
    # Thm 9.3.8: the conic solution's policy is optimal already (x/sum x on the classes, y/sum y
    # on the transient states 0 and 4, where y may also stay at 4 for a while).
    g, _ = dp.gain_and_bias(mdp, sol.extras["conic_policy"])
    assert g == pytest.approx(g_star, abs=1e-9)
    # The optimal policy's classes: {1, 2} and {3}; 0 and 4 transient.
    labels = sol.extras["recurrent_class"]
    assert labels[0] == labels[4] == -1 and labels[1] == labels[2] != labels[3] >= 0
    # The bias on the transient states, from the optimality equations (V(3) = 0 fixes the
    # gauge on the class of 3): 3 + h(4) = -10 + h(3), 3 + h(0) = (h(3) + h(4)) / 2.
    V = sol.V - sol.V[3]
    assert V[[0, 4]] == pytest.approx([-9.5, -13.0], abs=1e-9)
    pi = dp.multichain_policy_iteration(mdp)
    assert (pi.V - pi.V[3])[[0, 4]] == pytest.approx([-9.5, -13.0], abs=1e-9)


def test_start_in_the_best_class_gives_the_best_gain():
    mdp = transient_class_mdp(nu0=(0.0, 0.0, 0.0, 1.0, 0.0))
    assert solve_occupancy_lp(mdp).objective == pytest.approx(3.0, abs=1e-12)
    assert dp.multichain_policy_iteration(mdp).objective == pytest.approx(3.0, abs=1e-12)


def test_nchain_unichain_both_routes_give_the_old_answer():
    """Unichain: both routes equal the dense unichain policy iteration of tests/test_lp.py."""
    mdp = nchain(1.0)
    g_star, h_star = average_reward_policy_iteration(mdp, reference=0)
    assert g_star == pytest.approx(3.6768, abs=5e-5)  # the known answer, 4 digits
    assert_routes_agree(mdp, np.full(5, g_star))
    sol = solve_occupancy_lp(mdp)
    assert sol.extras["bias"] == "minimal"
    assert (sol.V - sol.V[0]) == pytest.approx(h_star, abs=1e-9 * np.abs(h_star).max())
    assert envs.make("nchain", gamma=1.0).num_states == 5


@settings(max_examples=EXAMPLES)
@given(multichain_mdps())
def test_property_multichain_routes_equal_brute_force(mdp):
    """Property: on random multichain MDPs the LP and multichain policy iteration both give
    g* = brute force and <nu0, g*>, and their policies attain it."""
    assert_routes_agree(mdp, brute_force_gain(mdp))


@settings(max_examples=EXAMPLES)
@given(mdps(sparse=False, max_states=6))
def test_property_unichain_routes_equal_unichain_policy_iteration(mdp):
    """Property: on dense (unichain) MDPs both routes give the constant gain of the dense
    unichain policy iteration of tests/test_lp.py."""
    mdp = mdp.replace(gamma=1.0)
    g_star, _ = average_reward_policy_iteration(mdp, reference=0)
    assert_routes_agree(mdp, np.full(mdp.num_states, g_star))


# ------------------------------------------------------------------ unichain-only routes refuse


@pytest.mark.parametrize("solve", [reps, qreps], ids=["reps", "qreps"])
@pytest.mark.parametrize("mdp", [two_absorbing(), transient_class_mdp()], ids=["two", "transient"])
def test_stationary_distribution_methods_refuse_multichain_input(solve, mdp):
    with pytest.raises(
        InvalidInputError, match=r"gamma = 1 .*communicates; here .* never reaches state .*solve lp"
    ):
        solve(mdp)


def transient_start() -> TabularMDP:
    """State 0 (transient under every policy) leaves to the communicating pair {1, 2}: weakly
    communicating, g* = 3 everywhere, but no stationary distribution charges state 0, so the
    steps leave its policy undefined there."""
    P = np.zeros((3, 2, 3))
    P[0, 0, 1] = P[0, 1, 2] = 1.0
    P[1, 0, 1] = P[1, 1, 2] = P[2, 0, 2] = P[2, 1, 1] = 1.0
    return TabularMDP(P=P, r=[[5.0, 0.0], [1.0, 0.0], [3.0, 0.0]], gamma=1.0, nu0=[1, 0, 0])


def class_with_an_exit() -> TabularMDP:
    """State 0 -> state 1; in 1, action 0 stays (r = 2), action 1 exits to the absorbing state 2
    (r = 1). g* = (2, 2, 1): from nu0 = state 0 the optimal average reward is 2, but the uniform
    start policy leaks out of state 1, so its Cesàro limit holds state 2 only."""
    P = np.zeros((3, 2, 3))
    P[0, :, 1] = P[1, 0, 1] = P[1, 1, 2] = P[2, :, 2] = 1.0
    return TabularMDP(P=P, r=[[0.0, 0.0], [2.0, 0.0], [1.0, 1.0]], gamma=1.0, nu0=[1, 0, 0])


def transient_choice() -> TabularMDP:
    """State 0 chooses between the absorbing states 1 (r = 1) and 2 (r = 2): <nu0, g*> = 2 =
    max g*, yet the uniform start policy reaches both classes."""
    P = np.zeros((3, 2, 3))
    P[0, 0, 1] = P[0, 1, 2] = P[1, :, 1] = P[2, :, 2] = 1.0
    return TabularMDP(P=P, r=[[0.0, 0.0], [1.0, 1.0], [2.0, 2.0]], gamma=1.0, nu0=[1, 0, 0])


@pytest.mark.parametrize("solve", [reps, qreps], ids=["reps", "qreps"])
@pytest.mark.parametrize("make", [class_with_an_exit, transient_choice, transient_start])
def test_refused_where_the_best_class_gain_equals_the_value_from_nu0(solve, make):
    """Where <nu0, g*> = max g* but the reachable states do not communicate, the start policy's
    support decides which classes and states the steps see: refused (the first two returned
    objective 1, or a policy of value 1.5, with status optimal under a value-based check)."""
    mdp = make()
    g = dp.multichain_policy_iteration(mdp).extras["gain_vector"]
    assert float(mdp.nu0 @ g) == pytest.approx(g.max())  # a value-based check passes them
    with pytest.raises(InvalidInputError, match="communicates; here"):
        solve(mdp)


@pytest.mark.parametrize("solve", [reps, qreps], ids=["reps", "qreps"])
def test_a_start_policy_that_splits_the_mdp_is_refused(solve):
    """Two states, action 0 stays, action 1 switches: communicating, accepted with the uniform
    start policy; a start policy that only stays splits it into two classes: refused."""
    P = np.zeros((2, 2, 2))
    P[0, 0, 0] = P[1, 0, 1] = P[0, 1, 1] = P[1, 1, 0] = 1.0
    mdp = TabularMDP(P=P, r=[[0.0, 1.0], [2.0, 0.0]], gamma=1.0)
    assert solve(mdp).extras["history"][-1] == pytest.approx(2.0, abs=1e-6)
    stay = np.array([[1.0, 0.0], [1.0, 0.0]])
    with pytest.raises(InvalidInputError, match="communicates; here"):
        solve(mdp, pi0=stay)


@pytest.mark.parametrize("solve", [reps, qreps], ids=["reps", "qreps"])
def test_stationary_distribution_methods_accept_multichain_input_they_get_right(solve):
    """Starting in the best class, the best stationary distribution is the optimum."""
    mdp = two_absorbing(nu0=(0.0, 1.0))
    dp.require_stationary_optimum(mdp, "reps")  # no error
    assert solve(mdp).extras["history"][-1] == pytest.approx(2.0, abs=1e-9)


@settings(max_examples=EXAMPLES)
@given(multichain_mdps())
def test_property_gains_lie_in_the_cyclic_reward_range(mdp):
    """Property: the bounds that let require_stationary_optimum skip the policy iteration hold:
    L <= g*(s) <= U (brute force)."""
    low, high = dp._cyclic_reward_range(mdp)
    g_star = brute_force_gain(mdp)
    assert np.all(low - 1e-12 <= g_star) and np.all(g_star <= high + 1e-12)


def test_mazes_skip_the_policy_iteration():
    """A maze's only reward leads into the terminal state: every gain is 0, no check is run."""
    mdp = envs.make("gridmaze:size=100", gamma=1.0)
    assert dp._cyclic_reward_range(mdp) == (0.0, 0.0)
    dp.require_stationary_optimum(mdp, "reps")


def test_require_stationary_optimum_ignores_discounted_and_communicating_mdps():
    dp.require_stationary_optimum(two_absorbing().replace(gamma=0.9), "reps")
    dp.require_stationary_optimum(nchain(1.0), "reps")


# ------------------------------------------------------------------ the command line


def test_cli_solve_lp_gamma_one_prints_the_multichain_value(tmp_path, capsys):
    mdp = transient_class_mdp()
    path = tmp_path / "multichain.npz"
    np.savez(path, P=mdp.dense_P(), r=mdp.r, nu0=mdp.nu0, gamma=1.0)
    assert main(["solve", "lp", str(path), "--json"]) == 0
    import json

    record = json.loads(capsys.readouterr().out)
    assert record["objective"] == pytest.approx(2.5, abs=1e-12)
    assert record["policy_value"] == pytest.approx(2.5, abs=1e-12)
    assert record["gain"] == pytest.approx(2.5, abs=1e-12)
    assert record["gain_vector"] == pytest.approx([3.0, 2.0, 2.0, 3.0, 3.0], abs=1e-12)
    assert main(["solve", "lp", str(path)]) == 0
    table = capsys.readouterr().out
    assert "objective    2.5\n" in table and "policy value 2.5 " in table
    assert main(["solve", "reps", str(path)]) == 2
    assert "exactrl solve lp" in capsys.readouterr().err


def test_stationary_distribution_of_a_nearly_decoupled_chain():
    """Two states that switch with probabilities a = 1e-200 and b = 1e-300: mu = (b, a)/(a + b)
    = (1e-100, 1) to float64's relative accuracy (the GTH reduction; a normalized LU solve
    returned nan on such chains, as REPS's late iterates produce)."""
    import scipy.sparse as sp

    a, b = 1e-200, 1e-300
    mu = dp._stationary(sp.csr_matrix([[1.0 - a, a], [b, 1.0 - b]]))
    np.testing.assert_allclose(mu, [b / (a + b), a / (a + b)], rtol=1e-14, atol=0.0)


@settings(max_examples=EXAMPLES)
@given(mdps(sparse=False, max_states=6))
def test_property_gth_equals_the_balance_equations(mdp):
    """Property: the GTH stationary distribution of a dense (irreducible) chain solves
    mu P = mu, sum mu = 1 to roundoff (the oracle: the balance equations themselves)."""
    import scipy.sparse as sp

    P = mdp.dense_P()[:, 0, :]
    P = 0.5 * P + 0.5 / P.shape[0]  # irreducible
    mu = dp._stationary(sp.csr_matrix(P))
    assert mu.sum() == pytest.approx(1.0, abs=1e-14)
    np.testing.assert_allclose(mu @ P, mu, rtol=0.0, atol=1e-14)


def test_lp_p_at_gamma_one_is_the_distribution_of_the_returned_policy_from_nu0():
    """extras['p'] at gamma = 1: the Cesàro limit of the returned policy from nu0, so <p, r>
    equals the objective (1.0 from state 0); the LP's x (weighted by c, not nu0) is 'x'."""
    mdp = two_absorbing(nu0=(1.0, 0.0))
    solution = solve_occupancy_lp(mdp)
    p = solution.extras["p"]
    np.testing.assert_allclose(p, dp.occupancy_measure(mdp, solution.policy), atol=1e-15)
    assert float((p * mdp.finite_r).sum()) == pytest.approx(solution.objective, abs=1e-12)
    assert solution.objective == pytest.approx(1.0, abs=1e-12)
    assert solution.extras["x"].sum() == pytest.approx(1.0, abs=1e-8)
