r"""The tabular MDP every solver in exactrl trusts.

A finite discounted MDP is a tuple :math:`(\mathcal S, \mathcal A, P, r, \gamma, \nu_0)`. exactrl
stores the transition kernel as one sparse matrix of shape ``(S*A, S)`` whose row ``s*A + a`` is
:math:`P(\cdot \mid s, a)` (C order, state major), so that the Bellman backup of a value vector is
one sparse product:

.. math::

    Q(s, a) = r(s, a) + \gamma \sum_{s'} P(s' \mid s, a) V(s')
    \quad\Longleftrightarrow\quad
    Q = r + \gamma\, (P V).\mathrm{reshape}(S, A).

Conventions (``DESIGN.md``): terminal states are a single absorbing, zero-reward state at the last
index; policies are ``(S, A)`` row-stochastic arrays; occupancy measures are normalized,
:math:`p(s,a) = (1-\gamma)\,\mathbb E[\sum_t \gamma^t 1\{s_t=s, a_t=a\}]`. γ = 1 is a valid MDP;
only solvers with an average-reward form accept it (:data:`AVERAGE_REWARD_ALGORITHMS`).

**Infeasible actions.** Not every action need be available in every state. A pair (s, a) is
infeasible when the reward given for it is ``-inf`` (QuantEcon's convention) or when the boolean
mask ``actions[s, a]`` is False; :attr:`TabularMDP.actions` holds the combined mask. An infeasible
pair stores ``r = -inf`` (so ``Q = r + γ P V`` is ``-inf`` there and no maximum picks it); its
row of P may be all zero (it becomes a self-loop), else it must be a distribution, as for any
pair; no policy may put mass on it (:func:`check_policy_support`).
Sums weighted by a policy or an occupancy use :attr:`TabularMDP.finite_r` (0 on those pairs), and
:meth:`TabularMDP.uniform_policy` is uniform over the feasible actions. A state without a feasible
action is an error naming the state.

The container is validated once, in ``__post_init__``; its arrays are read-only afterwards.
"""

from __future__ import annotations

import dataclasses

import numpy as np
import scipy.sparse as sp

from exactrl.errors import InvalidInputError, InvalidMDPError, UnsupportedDiscountError

__all__ = [
    "AVERAGE_REWARD_ALGORITHMS",
    "PROBABILITY_ATOL",
    "VALUE_BOUND",
    "TabularMDP",
    "as_real_array",
    "check_policy_support",
    "require_discounted",
    "value_scale",
]

#: How far a row of P, or ν0, may be from summing to one (the rule of ``TabularMDP``).
PROBABILITY_ATOL = 1e-9

#: The largest value scale :func:`value_scale` accepts, max|r| / (1 - γ) (a bound on |V| and |Q|
#: of every policy). Solvers form products and squares of values — CQL's squared penalty
#: ½ π_b (q - y)², L-BFGS's curvature pairs in Q-REPS and REPS, |V|·(1/tol) in certificates —
#: so |V|² must stay below float64's maximum 1.8e308 with room for sums over pairs and the
#: temperatures; measured on NChain at γ = 0.99 (``exactrl solve ALG``), the first overflow came
#: at a scale of 1e156 (Q-REPS) and 1e158 (CQL, CQL-IM), 1e202 (CQL-Bohn), 1e309 (VI, MPI).
VALUE_BOUND = 1e150

#: At γ = 1 the horizon 1/(1 - γ) of :func:`value_scale` is replaced by this, that of the
#: discount at which the average-reward reference is computed (``exactrl._duals.BLACKWELL_GAMMA``
#: = 1 - 1e-6); the bias of an average-reward solution is bounded by the same scale.
AVERAGE_REWARD_HORIZON = 1e6

#: Algorithms that implement an average-reward form and so accept γ = 1.
AVERAGE_REWARD_ALGORITHMS: tuple[str, ...] = ("lp", "reps", "qreps")


def require_discounted(gamma: float, algorithm: str) -> None:
    """Raise :class:`UnsupportedDiscountError` unless ``gamma < 1``.

    The message names the algorithms that accept γ = 1, so a user knows where to go.
    """
    if gamma >= 1.0:
        accepted = ", ".join(AVERAGE_REWARD_ALGORITHMS)
        raise UnsupportedDiscountError(
            f"{algorithm} needs gamma < 1, got gamma = {gamma:g}; it has no average-reward form. "
            f"Use one that does ({accepted}), backward induction over a finite horizon (bi "
            "--horizon T), or pass a discount below 1 (e.g. --gamma 0.99)"
        )


def value_scale(max_abs_reward: float, gamma: float) -> float:
    r"""The value scale :math:`\max|r| / (1 - \gamma)`, a bound on :math:`|V^\pi|` for every π.

    At γ = 1 the horizon :math:`1/(1-\gamma)` is :data:`AVERAGE_REWARD_HORIZON`. Overflow gives
    ``inf``.

    >>> value_scale(2.0, 0.5), value_scale(2.0, 1.0)
    (4.0, 2000000.0)
    """
    horizon = AVERAGE_REWARD_HORIZON if gamma >= 1.0 else 1.0 / (1.0 - gamma)
    with np.errstate(over="ignore"):
        return float(np.float64(max_abs_reward) * horizon)


def _check_value_scale(mdp: TabularMDP) -> None:
    """Reject rewards whose value scale exceeds :data:`VALUE_BOUND` (the rule of ``TabularMDP``).

    Called at the end of ``__post_init__``; R (the rewards that sampling draws) counts as well
    (all its entries), the -inf of r on infeasible pairs does not.
    """
    rewards = mdp.finite_r if mdp.R is None else np.concatenate([mdp.finite_r.ravel(), mdp.R.data])
    if rewards.size == 0:
        return
    flat = np.abs(rewards).ravel()
    k = int(np.argmax(flat))
    scale = value_scale(flat[k], mdp.gamma)
    if scale <= VALUE_BOUND:
        return
    if k < mdp.r.size:
        where = "r[{}, {}]".format(*divmod(k, mdp.num_actions))
    else:
        j = k - mdp.r.size
        row = int(np.searchsorted(mdp.R.indptr, j, side="right") - 1)
        where = "R[{}, {}, {}]".format(*divmod(row, mdp.num_actions), int(mdp.R.indices[j]))
    if mdp.gamma >= 1.0:
        rule = "max|r| * 1e6 (the horizon used at gamma = 1)"
    else:
        rule = "max|r| / (1 - gamma)"
    raise InvalidMDPError(
        f"rewards too large for float64: {rule} = {scale:.3g} (|{where}| = {flat[k]:.3g}, "
        f"gamma = {mdp.gamma:g}) exceeds {VALUE_BOUND:g}, the bound on |V| under which every "
        "solver's products and squares of values stay finite; rescale the rewards (values "
        "scale with them) or lower gamma"
    )


def _readonly(array: np.ndarray) -> np.ndarray:
    array.flags.writeable = False
    return array


def as_real_array(name: str, value) -> np.ndarray:
    """``value`` as a float64 array; InvalidMDPError unless every entry is a real number.

    Booleans and integers are cast; complex entries are refused (a cast would silently drop the
    imaginary part), as are strings and other non-numeric data.

    >>> as_real_array("P", [[1, 0]]).dtype
    dtype('float64')
    >>> as_real_array("P", [[1.0 + 0.5j]])
    Traceback (most recent call last):
    ...
    exactrl.errors.InvalidMDPError: P must hold real numbers; got complex entries (dtype \
complex128, largest |imaginary part| 0.5); pass the real part if the imaginary one is roundoff
    """
    try:
        array = value.data if sp.issparse(value) else np.asarray(value)
    except (TypeError, ValueError) as error:  # ragged nested lists
        raise InvalidMDPError(f"{name} must be an array of real numbers; {error}") from None
    kind = array.dtype.kind
    if kind == "c":
        imaginary = float(np.max(np.abs(array.imag), initial=0.0))
        raise InvalidMDPError(
            f"{name} must hold real numbers; got complex entries (dtype {array.dtype}, largest "
            f"|imaginary part| {imaginary:.3g}); pass the real part if the imaginary one is "
            "roundoff"
        )
    if kind not in "biuf":
        what = _DTYPE_KINDS.get(kind, kind)
        raise InvalidMDPError(f"{name} must hold real numbers; got dtype {array.dtype} ({what})")
    return np.asarray(array, dtype=np.float64)


#: numpy dtype kinds, for messages.
_DTYPE_KINDS = {"U": "strings", "S": "bytes", "O": "Python objects", "V": "records", "M": "dates"}


def _as_csr(name: str, value, num_states: int | None) -> sp.csr_matrix:
    """Cast ``value`` (dense (S, A, S), dense (S*A, S) or sparse) to a canonical float64 CSR."""
    if sp.issparse(value):
        as_real_array(name, value)  # the stored entries are real numbers
        matrix = sp.csr_matrix(value, dtype=np.float64, copy=True)
    else:
        dense = as_real_array(name, value)
        if dense.ndim == 3:
            S, A, T = dense.shape
            if S != T:
                raise InvalidMDPError(
                    f"{name} as a dense array must have shape (S, A, S); got {dense.shape}"
                )
            dense = dense.reshape(S * A, T)
        elif dense.ndim != 2:
            raise InvalidMDPError(
                f"{name} must be an array of shape (S, A, S) or a sparse matrix of shape (S*A, S); "
                f"got an array with shape {dense.shape}"
            )
        matrix = sp.csr_matrix(dense)
    if matrix.ndim != 2:
        raise InvalidMDPError(f"{name} must be 2-D as a sparse matrix; got {matrix.ndim} dims")
    if num_states is not None and matrix.shape[1] != num_states:
        raise InvalidMDPError(
            f"{name} must have S = {num_states} columns; got shape {matrix.shape}"
        )
    matrix.sum_duplicates()
    matrix.sort_indices()
    return matrix


@dataclasses.dataclass(frozen=True, eq=False)
class TabularMDP:
    r"""A finite MDP with sparse transitions, validated once.

    Parameters
    ----------
    P : array_like or scipy.sparse matrix
        Transition kernel, dense ``(S, A, S)`` or sparse/dense ``(S*A, S)`` with row ``s*A + a``
        equal to :math:`P(\cdot \mid s, a)`. Stored as a float64 CSR matrix of shape ``(S*A, S)``.
    r : array_like, shape (S, A), optional
        Expected reward :math:`r(s, a)`. Required unless ``R`` is given.
    gamma : float
        Discount factor in [0, 1]; 1 is valid but only average-reward solvers accept it.
    nu0 : array_like, shape (S,), optional
        Initial state distribution; uniform if omitted.
    R : array_like or sparse, optional
        Reward depending on the next state, ``R[s, a, s']`` (same shapes as ``P``), kept for
        sampling. If given, ``r(s, a) = \sum_{s'} P(s' \mid s, a) R(s, a, s')``; if ``r`` is given
        too, the two must agree.
    name : str
        A label used in printed output.
    actions : array_like of bool, shape (S, A), optional
        Which actions are available in each state (module docstring, "Infeasible actions"); all of
        them if omitted. Combined with the pairs whose ``r`` is ``-inf``. Rows of P for
        infeasible pairs may be all zero.

    Raises
    ------
    InvalidMDPError
        Naming the rule, the first offending entry and its value. Besides the shapes, P
        row-stochastic, r finite and ν0 a distribution, the value scale max|r| / (1 - γ) (with
        1/(1 - γ) read as 1e6 at γ = 1; R counts too) must not exceed :data:`VALUE_BOUND` =
        1e150, so that no solver overflows on squares of values.

    Examples
    --------
    A two-state chain: action 0 stays, action 1 moves to the other state and pays 1.

    >>> import numpy as np
    >>> P = np.zeros((2, 2, 2))
    >>> P[0, 0, 0] = P[1, 0, 1] = P[0, 1, 1] = P[1, 1, 0] = 1.0
    >>> mdp = TabularMDP(P=P, r=[[0.0, 1.0], [0.0, 1.0]], gamma=0.9, nu0=[1.0, 0.0])
    >>> mdp.num_states, mdp.num_actions, mdp.P.shape
    (2, 2, (4, 2))
    >>> TabularMDP(P=P, r=[[0.0, 1.0], [0.0, 1.0]], gamma=1.5)
    Traceback (most recent call last):
    ...
    exactrl.errors.InvalidMDPError: gamma must lie in [0, 1]; got gamma = 1.5

    Action 1 unavailable in state 1, by a ``-inf`` reward: its Q is ``-inf``.

    >>> masked = TabularMDP(P=P, r=[[0.0, 1.0], [0.0, -np.inf]], gamma=0.9)
    >>> masked.actions.tolist(), masked.backup(np.zeros(2)).tolist()
    ([[True, True], [True, False]], [[0.0, 1.0], [0.0, -inf]])
    >>> masked.uniform_policy().tolist(), masked.finite_r.tolist()
    ([[0.5, 0.5], [1.0, 0.0]], [[0.0, 1.0], [0.0, 0.0]])
    """

    P: sp.csr_matrix
    r: np.ndarray | None = None
    gamma: float = 0.99
    nu0: np.ndarray | None = None
    R: sp.csr_matrix | None = None
    name: str = "mdp"
    actions: np.ndarray | None = None

    def __post_init__(self) -> None:
        P = _as_csr("P", self.P, None)
        SA, S = P.shape
        if S == 0:
            raise InvalidMDPError("an MDP needs at least one state; got P with 0 columns")
        if SA % S != 0 or SA == 0:
            raise InvalidMDPError(
                f"P must have S*A rows for S = {S} states (its columns); got {SA} rows, "
                f"which is not a positive multiple of {S}"
            )
        A = SA // S
        actions = self._given_actions(S, A)

        R = None
        if self.R is not None:
            R = _as_csr("R", self.R, S)
            if R.shape != P.shape:
                raise InvalidMDPError(f"R must have the shape of P, {P.shape}; got {R.shape}")
            if not np.all(np.isfinite(R.data)):
                bad = int(np.flatnonzero(~np.isfinite(R.data))[0])
                row = int(np.searchsorted(R.indptr, bad, side="right") - 1)
                raise InvalidMDPError(
                    f"R must be finite: violated for (s, a) = {divmod(row, A)}, "
                    f"s' = {int(R.indices[bad])}, value = {R.data[bad]}"
                )
            r_from_R = np.asarray(P.multiply(R).sum(axis=1)).reshape(S, A)

        if self.r is None:
            if R is None:
                raise InvalidMDPError("give the reward as r (S, A) or as R (S, A, S); got neither")
            r = r_from_R
        else:
            r = np.array(as_real_array("r", self.r))  # a copy
            if r.shape != (S, A):
                raise InvalidMDPError(
                    f"r must have shape (S, A) = ({S}, {A}) to match P; got {r.shape}"
                )
            bad = np.argwhere(~(np.isfinite(r) | (r == -np.inf)))
            if bad.size:
                s, a = bad[0]
                raise InvalidMDPError(
                    f"r must be finite, or -inf for an infeasible action: violated for "
                    f"(s, a) = ({s}, {a}), value = {r[s, a]}"
                )
            actions = actions & (r > -np.inf)
            if R is not None and not np.allclose(
                r[actions], r_from_R[actions], rtol=1e-9, atol=1e-9
            ):
                gap = np.where(actions, np.abs(r - r_from_R), 0.0)
                s, a = np.unravel_index(np.argmax(gap), r.shape)
                raise InvalidMDPError(
                    "r must equal sum_s' P R when both are given: violated for "
                    f"(s, a) = ({s}, {a}), r = {r[s, a]}, sum_s' P R = {r_from_R[s, a]}"
                )
        empty = np.flatnonzero(~actions.any(axis=1))
        if empty.size:
            raise InvalidMDPError(
                f"every state needs at least one feasible action: state {int(empty[0])} has none "
                f"({empty.size} such states); give it an action (e.g. a zero-reward self-loop)"
            )
        if not actions.all():
            r = np.where(actions, r, -np.inf)
            P = self._self_loops_where_empty(P, actions)
        self._check_probabilities(P, A)

        gamma = self.gamma
        if isinstance(gamma, bool) or not isinstance(gamma, int | float | np.floating | np.integer):
            raise InvalidMDPError(f"gamma must be a number in [0, 1]; got {gamma!r}")
        gamma = float(gamma)
        if not 0.0 <= gamma <= 1.0:
            raise InvalidMDPError(f"gamma must lie in [0, 1]; got gamma = {gamma:g}")

        if self.nu0 is None:
            nu0 = np.full(S, 1.0 / S)
        else:
            nu0 = np.array(as_real_array("nu0", self.nu0))  # a copy
            if nu0.shape != (S,):
                raise InvalidMDPError(f"nu0 must have shape (S,) = ({S},); got {nu0.shape}")
            bad = np.flatnonzero(~(nu0 >= 0.0))  # catches NaN too
            if bad.size:
                raise InvalidMDPError(
                    f"nu0 must be a distribution (nonnegative): violated for s = {bad[0]}, "
                    f"value = {nu0[bad[0]]}"
                )
            total = nu0.sum()
            if not abs(total - 1.0) <= PROBABILITY_ATOL:
                raise InvalidMDPError(
                    f"nu0 must be a distribution (sum to 1 within {PROBABILITY_ATOL:g}); "
                    f"sum = {float(total)!r}"
                )

        for matrix in (P,) if R is None else (P, R):
            for array in (matrix.data, matrix.indices, matrix.indptr):
                _readonly(array)
        object.__setattr__(self, "P", P)
        object.__setattr__(self, "R", R)
        object.__setattr__(self, "r", _readonly(r))
        object.__setattr__(self, "gamma", gamma)
        object.__setattr__(self, "nu0", _readonly(nu0))
        object.__setattr__(self, "actions", _readonly(actions))
        object.__setattr__(self, "finite_r", _readonly(np.where(actions, r, 0.0)))
        _check_value_scale(self)

    def _given_actions(self, S: int, A: int) -> np.ndarray:
        """The ``actions`` argument as an (S, A) bool array (all True when omitted)."""
        if self.actions is None:
            return np.ones((S, A), dtype=bool)
        given = np.asarray(self.actions)
        if given.shape != (S, A):
            raise InvalidMDPError(
                f"actions must be a boolean mask of shape (S, A) = ({S}, {A}); got {given.shape}"
            )
        if given.dtype != bool:
            if not (np.issubdtype(given.dtype, np.integer) and np.isin(given, (0, 1)).all()):
                raise InvalidMDPError(
                    f"actions must be a boolean mask (True = available); got dtype {given.dtype}"
                )
            given = given.astype(bool)
        return given.copy()

    @staticmethod
    def _self_loops_where_empty(P: sp.csr_matrix, actions: np.ndarray) -> sp.csr_matrix:
        """An infeasible pair whose row of P is all zero becomes a self-loop (P stays a kernel)."""
        A = actions.shape[1]
        empty = np.asarray(abs(P).sum(axis=1)).ravel() == 0.0
        rows = np.flatnonzero(~actions.ravel() & empty)
        if rows.size == 0:
            return P
        loops = sp.csr_matrix((np.ones(rows.size), (rows, rows // A)), shape=P.shape)
        P = (P + loops).tocsr()
        P.sort_indices()
        return P

    @staticmethod
    def _check_probabilities(P: sp.csr_matrix, A: int) -> None:
        """Entries finite and nonnegative, every row summing to one within PROBABILITY_ATOL."""
        bad = np.flatnonzero(~(P.data >= 0.0) | ~np.isfinite(P.data))
        if bad.size:
            k = int(bad[0])
            row = int(np.searchsorted(P.indptr, k, side="right") - 1)
            value = P.data[k]
            raise InvalidMDPError(
                f"P[s, a, :] must be nonnegative and finite: violated for (s, a) = "
                f"{divmod(row, A)}, s' = {int(P.indices[k])}, value = {value}"
            )
        sums = np.asarray(P.sum(axis=1)).ravel()
        off = np.flatnonzero(np.abs(sums - 1.0) > PROBABILITY_ATOL)
        if off.size:
            row = int(off[0])
            raise InvalidMDPError(
                f"P[s, a, :] must sum to 1 (within {PROBABILITY_ATOL:g}): violated for "
                f"(s, a) = {divmod(row, A)}, sum = {float(sums[row])!r}"
            )

    @property
    def has_infeasible(self) -> bool:
        """Whether some action is unavailable in some state."""
        return not bool(self.actions.all())

    def uniform_policy(self) -> np.ndarray:
        """The uniform policy over each state's feasible actions, ``(S, A)``."""
        return self.actions / self.actions.sum(axis=1, keepdims=True)

    @property
    def num_states(self) -> int:
        """S, the number of states."""
        return self.P.shape[1]

    @property
    def num_actions(self) -> int:
        """A, the number of actions (the same in every state)."""
        return self.P.shape[0] // self.P.shape[1]

    def dense_P(self) -> np.ndarray:
        """The kernel as a dense ``(S, A, S)`` array (for small MDPs and tests)."""
        S, A = self.num_states, self.num_actions
        return self.P.toarray().reshape(S, A, S)

    def backup(self, V: np.ndarray) -> np.ndarray:
        r"""The Bellman backup :math:`Q = r + \gamma P V`, shape ``(S, A)``."""
        Q = (self.P @ V).reshape(self.r.shape)
        Q *= self.gamma  # in place: the same numbers as r + gamma * (P V), one array fewer
        Q += self.r
        return Q

    def replace(self, **changes) -> TabularMDP:
        """A copy with some fields changed (e.g. ``mdp.replace(gamma=0.9)``), validated again."""
        fields = {f.name: getattr(self, f.name) for f in dataclasses.fields(self)}
        fields.update(changes)
        if "r" in changes and "actions" not in changes:
            fields["actions"] = None  # the new r's -inf entries say which pairs are infeasible
        if fields["R"] is not None and "r" not in changes and ({"P", "R"} & changes.keys()):
            fields["r"] = None  # r follows from the new P and R
        return TabularMDP(**fields)

    def describe(self) -> str:
        """One line: name, sizes, number of transitions, gamma."""
        infeasible = int(self.actions.size - self.actions.sum())
        note = f", {infeasible} infeasible pairs" if infeasible else ""
        return (
            f"{self.name}: S = {self.num_states}, A = {self.num_actions}, "
            f"nnz(P) = {self.P.nnz}, gamma = {self.gamma:g}{note}"
        )


def check_policy_support(mdp: TabularMDP, policy: np.ndarray, name: str = "policy") -> None:
    """Raise :class:`InvalidInputError` if ``policy`` puts mass on an infeasible (s, a)."""
    if not mdp.has_infeasible:
        return
    bad = np.argwhere((np.asarray(policy) > 0.0) & ~mdp.actions)
    if bad.size:
        s, a = bad[0]
        raise InvalidInputError(
            f"{name} must put no mass on infeasible actions: violated for (s, a) = ({s}, {a}), "
            f"{name}[s, a] = {policy[s, a]:g} ({bad.shape[0]} such pairs); action {a} is not "
            f"available in state {s}"
        )
