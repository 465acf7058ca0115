"""The registry of exact algorithms: what ``exactrl solve NAME`` and ``exactrl list`` know.

Each entry names the function that implements it as ``"module:function"`` and is imported only when
it runs, so ``import exactrl`` stays light (the LP lives in :mod:`lp_models`, which needs CVXPY) and
the core never imports the packages built on top of it.
"""

from __future__ import annotations

import dataclasses
import difflib
import importlib
import inspect
from collections.abc import Callable

from exactrl.errors import InvalidInputError
from exactrl.mdp import AVERAGE_REWARD_ALGORITHMS

__all__ = ["ALGORITHMS", "FROM_SIGNATURE", "AlgorithmSpec", "Option", "get_algorithm"]

#: An Option default that is read from the implementing function's signature.
FROM_SIGNATURE = "(the function's default)"


def on_off(text: str) -> bool:
    """The value of a yes/no option on the command line: on, off (or true, false, yes, no, 1, 0).

    >>> on_off("off"), on_off("Yes")
    (False, True)
    """
    value = text.strip().lower()
    if value in ("on", "true", "yes", "1"):
        return True
    if value in ("off", "false", "no", "0"):
        return False
    raise ValueError(f"expected on or off; got {text!r}")


on_off.__name__ = "on|off"  # argparse names the type in its error: "invalid on|off value"


@dataclasses.dataclass(frozen=True)
class Option:
    """A keyword argument of an algorithm that the command line exposes as ``--NAME``."""

    name: str
    type: Callable[[str], object]  # the argparse type: int, float, str or on_off
    default: object
    help: str

    @property
    def flag(self) -> str:
        """The command-line spelling, e.g. ``--max-iter`` for ``max_iter``."""
        return "--" + self.name.replace("_", "-")


@dataclasses.dataclass(frozen=True)
class AlgorithmSpec:
    """One exact algorithm: its name, what it is, where it lives and which options it takes."""

    name: str
    summary: str
    target: str
    options: tuple[Option, ...]
    progress: bool = False
    #: ``"module:function"`` of the CVXPY step that ``--method cvxpy`` passes as ``step=``.
    cvxpy_step: str | None = None
    #: The keyword the algorithm takes its linear features by (``--features``): phi or psi.
    features: str | None = None
    #: An offline algorithm: called as ``fn(mdp, pi_b, ...)`` on the true MDP with a known
    #: behaviour policy (``--behavior``) or on a dataset's empirical MDP (``--dataset``).
    offline: bool = False
    #: A finite-horizon algorithm (``--horizon T``): γ = 1 is accepted as the undiscounted total
    #: reward over T stages (not an average reward), and its policy is time-indexed.
    finite_horizon: bool = False
    #: What the result's ``objective`` is for this algorithm (``exactrl list``, README).
    objective: str = ""

    @property
    def average_reward(self) -> bool:
        """Whether the algorithm accepts γ = 1 (has an average-reward form)."""
        return self.name in AVERAGE_REWARD_ALGORITHMS

    def load(self) -> Callable:
        """Import and return the implementing function."""
        return _load(self.target)

    def default(self, option: Option) -> object:
        """The option's default: its own, or the implementing function's (one source of truth)."""
        if option.default is not FROM_SIGNATURE:
            return option.default
        return inspect.signature(self.load()).parameters[option.name].default


def _load(target: str) -> Callable:
    module_name, function_name = target.split(":")
    return getattr(importlib.import_module(module_name), function_name)


_TOL = Option("tol", float, 1e-8, "certified bound on ||V - V*||_inf")
_MAX_ITER = Option("max_iter", int, 100_000, "iteration limit (a SolverError beyond it)")
#: The offline fixed points: ``tol`` bounds the distance of V to the algorithm's fixed point.
_FIXED_TOL = Option("tol", float, FROM_SIGNATURE, "certified bound on ||V - V_fixed||_inf")
_FIXED_MAX_ITER = Option(
    "max_iter", int, FROM_SIGNATURE, "iteration limit (a SolverError beyond it)"
)
_ITERATIONS = Option("iterations", int, FROM_SIGNATURE, "policy-update steps K")
_FEATURES = Option(
    "features", str, "tabular", "tabular, or coarse:B (B x B blocks of a gridmaze's cells)"
)
_TAU = Option("tau", float, FROM_SIGNATURE, "expectile level in (0, 1)")
_BETA = Option("beta", float, FROM_SIGNATURE, "inverse temperature of the extracted policy")
_CQL_ALPHA = Option("alpha", float, FROM_SIGNATURE, "weight of the conservative penalty")
_METHOD = Option("method", str, "lbfgs", "lbfgs (scipy L-BFGS-B) or cvxpy (Clarabel)")

#: The two meanings of ``objective`` (README, "What objective means").
_DISCOUNTED_VALUE = "<nu0, V>: the expected discounted return from nu0 (V = V*)"
_FIXED_POINT_VALUE = "<nu0, V> of the fixed point V (not the extracted policy's value)"
_AVERAGE = "(at gamma = 1: the average reward, and V is a bias)"
_PER_STEP = "(1 - gamma) <nu0, V>, on the per-step scale of the LP " + _AVERAGE

ALGORITHMS: dict[str, AlgorithmSpec] = {
    spec.name: spec
    for spec in (
        AlgorithmSpec(
            "vi",
            "value iteration with a certified stopping rule",
            "exactrl.dp:value_iteration",
            (_TOL, _MAX_ITER),
            progress=True,
            objective=_DISCOUNTED_VALUE,
        ),
        AlgorithmSpec(
            "pi",
            "policy iteration: exact (Krylov) evaluation, strict-improvement switching",
            "exactrl.dp:policy_iteration",
            (_TOL, Option("max_iter", int, 10_000, "policy-improvement steps at most")),
            progress=True,
            objective=_DISCOUNTED_VALUE,
        ),
        AlgorithmSpec(
            "mpi",
            "modified policy iteration (Gauss-Seidel, numba, on large MDPs)",
            "exactrl.dp:modified_policy_iteration",
            (
                _TOL,
                _MAX_ITER,
                Option("backend", str, "auto", "auto, numpy or numba"),
            ),
            progress=True,
            objective=_DISCOUNTED_VALUE,
        ),
        AlgorithmSpec(
            "bi",
            "backward induction: the exact T-stage values V_t and policies pi_t (any gamma <= 1)",
            "exactrl.dp:backward_induction",
            (
                Option(
                    "horizon", int, None, "number of decision stages T, an integer >= 1 (required)"
                ),
            ),
            finite_horizon=True,
            objective="<nu0, V>: the expected total discounted reward over the T stages (V = V_0)",
        ),
        AlgorithmSpec(
            "reps",
            "relative entropy policy search: iterated exact (L-BFGS) steps of the REPS dual",
            "exactrl.reps:reps",
            (
                Option(
                    "eta",
                    float,
                    10.0,  # exactrl.reps.DEFAULT_ETA (tests/test_cli.py checks they agree)
                    "inverse temperature of the KL regularizer (not used with --epsilon)",
                ),
                Option(
                    "epsilon", float, FROM_SIGNATURE, "KL bound (constrained REPS, eta learned)"
                ),
                _ITERATIONS,
                _FEATURES,
                _METHOD,
            ),
            cvxpy_step="lp_models:reps_step_cvxpy",
            features="psi",
            objective="the REPS dual g(theta*) of the last step, V in the gauge "
            "sum p0 exp(eta delta) = 1: " + _PER_STEP,
        ),
        AlgorithmSpec(
            "qreps",
            "Q-REPS (logistic Q-learning): iterated exact steps on the logistic Bellman error",
            "exactrl.qreps:qreps",
            (
                Option("eta", float, FROM_SIGNATURE, "temperature of the occupancy KL (eta)"),
                Option("alpha", float, FROM_SIGNATURE, "temperature of the policy KL (alpha)"),
                _ITERATIONS,
                _FEATURES,
                _METHOD,
            ),
            cvxpy_step="lp_models:qreps_step_cvxpy",
            features="phi",
            objective="the logistic Bellman error G(theta*) of the last step, Q in the gauge "
            "sum p0 exp(eta Delta) = 1: " + _PER_STEP,
        ),
        AlgorithmSpec(
            "iql",
            "IQL: the exact expectile fixed point V = expectile_tau(Q | pi_b), AWR policy",
            "exactrl.iql:iql",
            (
                _TAU,
                _BETA,
                Option("weight_clip", float, None, "clip of the AWR weights exp(beta (Q - V))"),
                _FIXED_TOL,
                _FIXED_MAX_ITER,
            ),
            offline=True,
            objective=_FIXED_POINT_VALUE,
        ),
        AlgorithmSpec(
            "eiql",
            "EIQL: the exact minimizer of the Bernoulli-mixed expectile value loss",
            "exactrl.eiql:eiql",
            (
                Option("p", float, FROM_SIGNATURE, "probability of the out-of-sample term"),
                _TAU,
                Option("tau_out", float, None, "expectile level of the out-of-sample term"),
                Option("form", str, FROM_SIGNATURE, "minimizer (what SGD finds) or paper"),
                Option("policy", str, FROM_SIGNATURE, "out-of-sample policy: greedy or softmax"),
                _BETA,
                Option(
                    "unseen",
                    str,
                    FROM_SIGNATURE,
                    "Q outside the data's support: model (the true MDP), support, initial",
                ),
                Option("q_init", float, FROM_SIGNATURE, "Q outside the support (unseen=initial)"),
                _FIXED_TOL,
                _FIXED_MAX_ITER,
            ),
            offline=True,
            objective=_FIXED_POINT_VALUE,
        ),
        AlgorithmSpec(
            "cql",
            "CQL(H): the exact fixed point of the conservative per-state problem (damped Newton)",
            "exactrl.cql:cql",
            (_CQL_ALPHA, _FIXED_TOL, _FIXED_MAX_ITER),
            offline=True,
            objective=_FIXED_POINT_VALUE,
        ),
        AlgorithmSpec(
            "cql-bohn",
            "CQL with Boehning's quadratic bound of the log-sum-exp (closed-form steps)",
            "exactrl.cql:cql_bohn",
            (
                _CQL_ALPHA,
                Option("anchor", str, FROM_SIGNATURE, "previous (the last iterate) or fixed"),
                _FIXED_TOL,
                _FIXED_MAX_ITER,
            ),
            offline=True,
            objective=_FIXED_POINT_VALUE,
        ),
        AlgorithmSpec(
            "cql-im",
            "CQL-IM: CQL(H) with the behaviour-cloning reward temp * log pi_b",
            "exactrl.cql:cql_im",
            (
                _CQL_ALPHA,
                Option("temp", float, FROM_SIGNATURE, "weight of log pi_b"),
                _FIXED_TOL,
                _FIXED_MAX_ITER,
            ),
            offline=True,
            objective=_FIXED_POINT_VALUE,
        ),
        AlgorithmSpec(
            "lp",
            "occupancy-measure LP, primal and dual, in CVXPY (small MDPs) or handed to HiGHS "
            "directly (--solver highs-simplex / highs-ipm), V polished by exact "
            "policy iteration; Puterman's multichain LP at gamma = 1 (CVXPY)",
            "lp_models:solve_occupancy_lp",
            (
                Option(
                    "solver",
                    str,
                    "CLARABEL",
                    "any installed CVXPY solver (HIGHS is CVXPY's), or a direct HiGHS route: "
                    "highs-simplex, highs-ipm (gamma < 1)",
                ),
                Option(
                    "max_pairs",
                    int,
                    50_000,  # the CVXPY solvers' (the default solver's); an int, as it always was
                    "refuse MDPs with more state-action pairs (Clarabel's time grows fast); "
                    "1000000 by default for highs-simplex and highs-ipm",
                ),
                Option(
                    "warm_start",
                    on_off,
                    None,
                    "on|off: start highs-simplex from the basis of MPI's greedy policy (the "
                    "simplex pivots on until it is optimal); on by default for highs-simplex",
                ),
            ),
            objective="the LP value <p*, r> = (1 - gamma) <nu0, V*>, the expected reward per "
            "step (at gamma = 1: <nu0, g*>, the optimal average reward from nu0, g* the gain "
            "vector; V is a bias)",
        ),
    )
}


def get_algorithm(name: str) -> AlgorithmSpec:
    """The registry entry for ``name``; an unknown name lists the valid ones with a close match.

    >>> get_algorithm("lp").average_reward
    True
    >>> get_algorithm("vl")  # doctest: +ELLIPSIS
    Traceback (most recent call last):
    ...
    exactrl.errors.InvalidInputError: unknown algorithm 'vl'; did you mean 'vi'? Valid: bi, cql, ...
    """
    try:
        return ALGORITHMS[name]
    except KeyError:
        close = difflib.get_close_matches(name, ALGORITHMS, n=1, cutoff=0.5)
        hint = f"; did you mean {close[0]!r}?" if close else ";"
        valid = ", ".join(sorted(ALGORITHMS))
        raise InvalidInputError(f"unknown algorithm {name!r}{hint} Valid: {valid}") from None
