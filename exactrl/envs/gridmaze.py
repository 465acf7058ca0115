r"""Gridmaze: reach the goal of an ASCII maze, optionally on slippery floor.

Description
-----------
The agent moves between the open cells of a grid map: ``#`` wall, ``.`` floor, ``S`` the start
(exactly one), ``G`` a goal (one or more). Moving into a wall (or off the map) leaves the agent
where it is. With ``slip > 0`` the floor is slippery: the intended move happens with probability
``1 - slip`` and each of the two perpendicular moves with probability ``slip / 2`` (``slip = 0.2``
gives 0.8 / 0.1 / 0.1). The built-in map ``umaze`` is the U-shaped toy maze of Kostrikov, Nair &
Levine (2022), "Offline reinforcement learning with implicit Q-learning", ICLR, Fig. 2 (one start,
one goal, reward 10 on entering the goal; ``iql-slides.txt`` p. 15); ``fourrooms`` is the four-room
grid of Sutton, Precup & Singh (1999), "Between MDPs and semi-MDPs", Artificial Intelligence 112;
``corridor`` is a straight corridor. :func:`generate_maze` builds large random mazes for scale
tests (``gridmaze:size=1000`` has about :math:`8 \cdot 10^5` states).

Action Space
------------
``Discrete(4)``, one convention for every grid in exactrl, clockwise from north:
**0 up, 1 right, 2 down, 3 left** (:data:`MOVES` holds the (row, col) offsets).

Observation Space
-----------------
``Discrete(N + 1)``: the ``N`` open non-goal cells in row-major order (:attr:`GridMaze.cells`
maps a state to its (row, col)), then one absorbing terminal state at the **last** index ``N``
that stands for every goal cell.

Starting State
--------------
The ``S`` cell (``nu0`` is one-hot).

Rewards
-------
:data:`GOAL_REWARD` = 10 on every transition from a non-terminal state into the terminal (the goal),
0 otherwise; ``R`` is kept and :math:`r(s, a) = 10\, P(\text{goal} \mid s, a)`.

Episode End
-----------
On entering a goal cell (the terminal state).

Arguments
---------
``map="umaze"`` (a built-in name or a path to a ``.txt`` map) or ``size=N, seed=0, walls=0.2``
(a generated maze; give one or the other), ``slip=0.0`` (in [0, 1)), ``gamma=0.99``.

Version History
---------------
- v0: initial version.

Optimal value
-------------
Without slip the optimal policy follows a shortest path; if it takes ``d`` moves from the start
into the goal (:func:`shortest_path_length`) the only reward, 10, arrives at step :math:`d - 1`:

.. math::

    V^*(\text{start}) = 10\, \gamma^{\,d-1}.
"""

from __future__ import annotations

import dataclasses
import difflib
import importlib.resources
import os

import numpy as np
import scipy.sparse as sp
from scipy import ndimage
from scipy.sparse import csgraph

from exactrl.envs._base import DEFAULT_GAMMA, check_float, check_gamma, check_int
from exactrl.errors import InvalidInputError
from exactrl.mdp import TabularMDP

__all__ = [
    "GOAL_REWARD",
    "MOVES",
    "GridMaze",
    "builtin_maps",
    "generate_maze",
    "gridmaze",
    "load_maze",
    "parse_layout",
    "shortest_path_length",
]

#: Reward for entering a goal cell.
GOAL_REWARD = 10.0

#: (row, col) offsets of the actions 0 up, 1 right, 2 down, 3 left.
MOVES = np.array([[-1, 0], [0, 1], [1, 0], [0, -1]])
MOVES.flags.writeable = False

WALL, FLOOR, START, GOAL = "#", ".", "S", "G"
_SYMBOLS = WALL + FLOOR + START + GOAL
_LEGEND = "use '#' wall, '.' floor, 'S' start (exactly one), 'G' goal (at least one)"


def parse_layout(text: str, *, source: str = "map") -> np.ndarray:
    """Turn the text of an ASCII map into an ``(H, W)`` array of single characters.

    Blank lines at either end and trailing whitespace of each line are ignored; every other line is
    a row and all rows must have the same length. Characters are checked by :class:`GridMaze`.

    >>> parse_layout("####\\n#SG#\\n####\\n").shape
    (3, 4)
    >>> parse_layout("####\\n#SG#\\n###\\n", source="m.txt")
    Traceback (most recent call last):
    ...
    exactrl.errors.InvalidInputError: m.txt: ragged rows: line 3 has 3 characters, line 1 has 4; \
every row of a map must have the same length
    """
    lines = [line.rstrip() for line in text.splitlines()]
    while lines and not lines[0]:
        lines.pop(0)
    while lines and not lines[-1]:
        lines.pop()
    if not lines:
        raise InvalidInputError(f"{source}: the map is empty; {_LEGEND}")
    width = len(lines[0])
    for number, line in enumerate(lines, start=1):
        if len(line) != width:
            raise InvalidInputError(
                f"{source}: ragged rows: line {number} has {len(line)} characters, line 1 has "
                f"{width}; every row of a map must have the same length"
            )
    return np.array([list(line) for line in lines], dtype="<U1")


@dataclasses.dataclass(frozen=True, eq=False)
class GridMaze:
    """The geometry of a grid maze, validated once; :meth:`to_mdp` builds its MDP.

    Parameters
    ----------
    layout : array_like of str, shape (H, W)
        One character per cell from ``#.SG``; cells beyond the border count as walls.
    slip : float
        Probability in [0, 1) of slipping to one of the two perpendicular moves (half each).
    name : str
        Used in messages and as the MDP's name.

    Attributes
    ----------
    cells : ndarray of int, shape (N, 2)
        (row, col) of each non-terminal state, row-major.
    start : tuple[int, int]
        (row, col) of ``S``.
    goals : ndarray of int, shape (K, 2)
        (row, col) of every ``G`` (all map to the terminal state ``N``).
    start_state : int
        The state index of ``S``.
    terminal_state : int
        ``N``, the last index.
    num_states : int
        ``N + 1``.

    Examples
    --------
    >>> maze = GridMaze(parse_layout("#####\\n#S.G#\\n#####"))
    >>> maze.cells.tolist(), maze.start_state, maze.terminal_state
    ([[1, 1], [1, 2]], 0, 2)
    >>> GridMaze(parse_layout("#S.#"), name="m")
    Traceback (most recent call last):
    ...
    exactrl.errors.InvalidInputError: m: the map has no goal 'G'; \
use '#' wall, '.' floor, 'S' start (exactly one), 'G' goal (at least one)
    """

    layout: np.ndarray
    slip: float = 0.0
    name: str = "gridmaze"
    cells: np.ndarray = dataclasses.field(init=False, repr=False)
    goals: np.ndarray = dataclasses.field(init=False, repr=False)
    start: tuple[int, int] = dataclasses.field(init=False)
    start_state: int = dataclasses.field(init=False)
    _index: np.ndarray = dataclasses.field(init=False, repr=False)

    def __post_init__(self) -> None:
        layout = np.array(self.layout, dtype="<U1")
        name = self.name
        if layout.ndim != 2 or layout.size == 0:
            raise InvalidInputError(
                f"{name}: a layout must be a non-empty 2-D array of characters; "
                f"got shape {layout.shape}"
            )
        bad = ~np.isin(layout, list(_SYMBOLS))
        if bad.any():
            row, col = np.argwhere(bad)[0]
            raise InvalidInputError(
                f"{name}: unknown character {str(layout[row, col])!r} at row {row}, column {col} "
                f"(0-based); {_LEGEND}"
            )
        starts = np.argwhere(layout == START)
        if len(starts) == 0:
            raise InvalidInputError(f"{name}: the map has no start 'S'; {_LEGEND}")
        if len(starts) > 1:
            where = ", ".join(f"({r}, {c})" for r, c in starts[:5])
            raise InvalidInputError(
                f"{name}: the map has {len(starts)} starts 'S' at (row, col) = {where}; "
                "keep exactly one"
            )
        goals = np.argwhere(layout == GOAL)
        if len(goals) == 0:
            raise InvalidInputError(f"{name}: the map has no goal 'G'; {_LEGEND}")
        slip = check_float("gridmaze", "slip", self.slip, low=0.0, high=1.0, high_open=True)

        is_state = (layout != WALL) & (layout != GOAL)
        cells = np.argwhere(is_state)  # row-major, as the state order
        N = len(cells)
        index = np.full(layout.shape, -1, dtype=np.int64)
        index[is_state] = np.arange(N)
        index[layout == GOAL] = N
        for array in (layout, cells, goals, index):
            array.flags.writeable = False
        object.__setattr__(self, "layout", layout)
        object.__setattr__(self, "slip", slip)
        object.__setattr__(self, "cells", cells)
        object.__setattr__(self, "goals", goals)
        object.__setattr__(self, "start", (int(starts[0, 0]), int(starts[0, 1])))
        object.__setattr__(self, "start_state", int(index[starts[0, 0], starts[0, 1]]))
        object.__setattr__(self, "_index", index)

    @classmethod
    def from_map(cls, map: str | os.PathLike = "umaze", *, slip: float = 0.0) -> GridMaze:
        """A built-in map by name, or a map file by path (the same as :func:`load_maze`).

        >>> GridMaze.from_map("corridor").num_states  # 9 floor cells and the terminal
        10
        """
        return load_maze(map, slip=slip)

    @property
    def shape(self) -> tuple[int, int]:
        """(H, W) of the layout."""
        return self.layout.shape

    @property
    def terminal_state(self) -> int:
        """The absorbing terminal state (all goal cells), the last index ``N``."""
        return len(self.cells)

    @property
    def num_states(self) -> int:
        """``N + 1``: the open non-goal cells and the terminal."""
        return len(self.cells) + 1

    @property
    def state_grid(self) -> np.ndarray:
        """(H, W) int array: the state of each cell, ``-1`` for walls, ``N`` for goal cells."""
        return self._index

    def to_grid(self, values: np.ndarray, *, fill: float = np.nan) -> np.ndarray:
        """Lay per-state ``values`` (shape (N + 1,) or (N,)) out on the (H, W) grid for plotting.

        Walls get ``fill``; goal cells get the terminal's value if given, else ``fill``.

        >>> maze = GridMaze(parse_layout("#####\\n#S.G#\\n#####"))
        >>> maze.to_grid(np.array([1.0, 2.0, 0.0]))[1].tolist()
        [nan, 1.0, 2.0, 0.0, nan]
        """
        values = np.asarray(values, dtype=np.float64)
        N = len(self.cells)
        if values.shape not in ((N,), (N + 1,)):
            raise InvalidInputError(
                f"{self.name}: values must have shape ({N + 1},) or ({N},); got {values.shape}"
            )
        padded = np.append(values, fill) if values.shape == (N,) else values
        grid = np.full(self.layout.shape, fill, dtype=np.float64)
        open_ = self._index >= 0
        grid[open_] = padded[self._index[open_]]
        return grid

    def neighbours(self) -> np.ndarray:
        """(N, 4) int array: the state reached from each state by each move, without slip.

        A wall (or the map's edge) keeps the state; a goal cell gives the terminal ``N``.
        """
        H, W = self.layout.shape
        # Pad with walls so that every move from an open cell stays inside the array.
        padded = np.full((H + 2, W + 2), -1, dtype=np.int64)
        padded[1:-1, 1:-1] = self._index
        flat = padded.ravel()
        position = (self.cells[:, 0] + 1) * (W + 2) + (self.cells[:, 1] + 1)
        offsets = MOVES[:, 0] * (W + 2) + MOVES[:, 1]
        target = flat[position[:, None] + offsets[None, :]]
        stay = np.broadcast_to(np.arange(len(self.cells))[:, None], target.shape)
        return np.where(target < 0, stay, target)

    def to_mdp(self, gamma: float = DEFAULT_GAMMA) -> TabularMDP:
        r"""The maze as a :class:`~exactrl.TabularMDP` with ``A = 4`` and ``R`` kept.

        Row ``s*4 + a`` of ``P`` puts :math:`1 - \text{slip}` on the move ``a`` and
        :math:`\text{slip}/2` on each of ``(a + 1) % 4`` and ``(a + 3) % 4`` (the perpendicular
        moves); moves that land in the same cell are summed. Built without Python loops over
        cells.

        >>> mdp = GridMaze(parse_layout("#####\n#S.G#\n#####"), slip=0.2).to_mdp(0.9)
        >>> mdp.dense_P()[1, 1].tolist()  # right from the cell next to G: 0.8 into the goal
        [0.0, 0.2, 0.8]
        >>> mdp.r[1].tolist()  # up and down slip right (into G) with probability 0.1
        [1.0, 8.0, 1.0, 0.0]
        """
        gamma = check_gamma("gridmaze", gamma)
        N, A = len(self.cells), len(MOVES)
        S = N + 1
        target = self.neighbours()
        actions = np.arange(A)
        if self.slip == 0.0:
            directions = actions[:, None]
            probabilities = np.ones(1)
        else:
            directions = np.stack([actions, (actions + 1) % A, (actions + 3) % A], axis=1)
            probabilities = np.array([1.0 - self.slip, self.slip / 2, self.slip / 2])
        k = directions.shape[1]
        columns = target[:, directions]  # (N, A, k)
        data = np.broadcast_to(probabilities, columns.shape)
        # The terminal's A rows: absorbing, one entry each.
        indices = np.concatenate([columns.ravel(), np.full(A, N)])
        values = np.concatenate([data.ravel(), np.ones(A)])
        indptr = np.concatenate([np.arange(0, N * A * k + 1, k), N * A * k + np.arange(1, A + 1)])
        P = sp.csr_matrix((values, indices, indptr), shape=(S * A, S))
        P.sum_duplicates()  # sorts the indices too
        row = np.repeat(np.arange(S * A), np.diff(P.indptr))
        entering_goal = (P.indices == N) & (row < N * A)
        R = sp.csr_matrix(
            (np.where(entering_goal, GOAL_REWARD, 0.0), P.indices.copy(), P.indptr.copy()),
            shape=P.shape,
        )
        R.eliminate_zeros()  # in place, hence the copies: P keeps its own structure
        nu0 = np.zeros(S)
        nu0[self.start_state] = 1.0
        name = self.name
        if self.slip != 0.0:  # "umaze(slip=0.2)", "gridmaze(size=9, seed=0, walls=0.2, slip=0.2)"
            inner = name[:-1] + ", " if name.endswith(")") else name + "("
            name = f"{inner}slip={self.slip:g})"
        return TabularMDP(P=P, R=R, gamma=gamma, nu0=nu0, name=name)


def shortest_path_length(maze: GridMaze) -> int:
    r"""The number of moves ``d`` on a shortest path from ``S`` into a goal cell (BFS).

    With ``slip = 0``, :math:`V^*(\text{start}) = 10 \gamma^{d-1}`.

    Raises
    ------
    InvalidInputError
        If no goal can be reached from the start.

    Examples
    --------
    >>> shortest_path_length(load_maze("corridor"))
    9
    """
    N = len(maze.cells)
    target = maze.neighbours()
    source = np.repeat(np.arange(N), target.shape[1])
    graph = sp.csr_matrix((np.ones(source.size), (source, target.ravel())), shape=(N + 1, N + 1))
    distance = csgraph.dijkstra(graph, indices=maze.start_state, unweighted=True)[N]
    if not np.isfinite(distance):
        raise InvalidInputError(
            f"{maze.name}: no goal 'G' can be reached from the start 'S' at {maze.start}"
        )
    return int(distance)


def _maps_folder():
    return importlib.resources.files("exactrl.envs") / "maps"


def builtin_maps() -> tuple[str, ...]:
    """The names of the maps that ship with exactrl.

    >>> builtin_maps()
    ('corridor', 'fourrooms', 'umaze')
    """
    return tuple(
        sorted(p.name[: -len(".txt")] for p in _maps_folder().iterdir() if p.name.endswith(".txt"))
    )


def load_maze(map: str = "umaze", *, slip: float = 0.0) -> GridMaze:
    """A built-in map by name, or a map file by path.

    >>> load_maze("umaze").shape
    (8, 10)
    >>> load_maze("umze")
    Traceback (most recent call last):
    ...
    exactrl.errors.InvalidInputError: gridmaze: no built-in map 'umze' and no such file; \
did you mean 'umaze'? Built-in maps: corridor, fourrooms, umaze, or give a path to a .txt map
    """
    if not isinstance(map, str | os.PathLike):
        raise InvalidInputError(f"gridmaze: map must be a name or a path; got {map!r}")
    names = builtin_maps()
    if map in names:
        text = (_maps_folder() / f"{map}.txt").read_text(encoding="utf-8")
        return GridMaze(parse_layout(text, source=str(map)), slip=slip, name=str(map))
    path = os.fspath(map)
    if not os.path.isfile(path):
        close = difflib.get_close_matches(str(map), names, n=1)
        hint = f"did you mean {close[0]!r}? " if close else ""
        raise InvalidInputError(
            f"gridmaze: no built-in map {str(map)!r} and no such file; {hint}Built-in maps: "
            f"{', '.join(names)}, or give a path to a .txt map"
        )
    try:
        with open(path, encoding="utf-8") as handle:
            text = handle.read()
    except (OSError, UnicodeDecodeError) as error:
        raise InvalidInputError(f"gridmaze: cannot read map file {path!r}: {error}") from None
    return GridMaze(parse_layout(text, source=path), slip=slip, name=os.path.basename(path))


def generate_maze(size: int, *, seed: int = 0, walls: float = 0.2, slip: float = 0.0) -> GridMaze:
    r"""A random ``size`` x ``size`` maze, the same for the same ``seed``.

    The border is wall; every interior cell is a wall independently with probability ``walls``
    (``numpy.random.default_rng(seed)``). Only the largest 4-connected open component is kept
    (:func:`scipy.ndimage.label`); the rest become walls. ``S`` is the cell of that component with
    the least ``row + col`` (closest to the top-left corner), ``G`` the one with the largest
    (closest to the bottom-right), ties broken row-major. Vectorized: ``size = 1000`` takes about
    0.3 s here, and its :meth:`GridMaze.to_mdp` about 2 s (``slip = 0.2``, 9.2e6 transitions).

    Parameters
    ----------
    size : int
        Side length including the border walls, at least 4.
    seed : int
        Seed, >= 0.
    walls : float
        Wall probability of an interior cell, in [0, 1).
    slip : float
        As in :class:`GridMaze`.

    Examples
    --------
    >>> maze = generate_maze(6, seed=1)
    >>> print("\n".join("".join(row) for row in maze.layout))
    ######
    #S.#.#
    #....#
    #.#..#
    #...G#
    ######
    """
    size = check_int("gridmaze", "size", size, low=4)
    seed = check_int("gridmaze", "seed", seed, low=0)
    walls = check_float("gridmaze", "walls", walls, low=0.0, high=1.0, high_open=True)
    rng = np.random.default_rng(seed)
    is_open = np.zeros((size, size), dtype=bool)
    is_open[1:-1, 1:-1] = rng.random((size - 2, size - 2)) >= walls
    labels, count = ndimage.label(is_open)  # the default structure is 4-connectivity
    sizes = np.bincount(labels.ravel())
    sizes[0] = 0  # label 0 is the walls
    largest = int(np.argmax(sizes))
    if count == 0 or sizes[largest] < 2:
        raise InvalidInputError(
            f"gridmaze: the maze of size={size}, seed={seed}, walls={walls:g} has no two "
            "connected open cells; lower walls, raise size or try another seed"
        )
    component = labels == largest
    layout = np.where(component, FLOOR, WALL).astype("<U1")
    rows, cols = np.nonzero(component)  # row-major
    distance = rows + cols
    first, last = int(np.argmin(distance)), int(np.argmax(distance))
    layout[rows[first], cols[first]] = START
    layout[rows[last], cols[last]] = GOAL
    name = f"gridmaze(size={size}, seed={seed}, walls={walls:g})"
    return GridMaze(layout, slip=slip, name=name)


def gridmaze(
    map: str | None = None,
    size: int | None = None,
    seed: int | None = None,
    walls: float | None = None,
    slip: float = 0.0,
    gamma: float = DEFAULT_GAMMA,
) -> TabularMDP:
    """The Gridmaze MDP of a built-in map, a map file, or a generated maze.

    Give ``map`` (default ``"umaze"``) *or* ``size`` (with optional ``seed`` = 0 and
    ``walls`` = 0.2), not both; see the module docstring for the dynamics.

    Examples
    --------
    >>> gridmaze().describe()
    'umaze: S = 36, A = 4, nnz(P) = 144, gamma = 0.99'
    >>> gridmaze(map="umaze", size=10)
    Traceback (most recent call last):
    ...
    exactrl.errors.InvalidInputError: gridmaze: give either map= (a built-in or a file) or \
size= (a generated maze), not both; got map='umaze', size=10
    """
    return build_maze(map=map, size=size, seed=seed, walls=walls, slip=slip).to_mdp(gamma)


def build_maze(
    map: str | None = None,
    size: int | None = None,
    seed: int | None = None,
    walls: float | None = None,
    slip: float = 0.0,
) -> GridMaze:
    """The :class:`GridMaze` geometry that :func:`gridmaze` turns into an MDP (same arguments).

    >>> build_maze(size=8, seed=1).layout.shape
    (8, 8)
    """
    if size is None:
        if seed is not None or walls is not None:
            given = "seed" if seed is not None else "walls"
            raise InvalidInputError(
                f"gridmaze: {given}= applies only to generated mazes; add size=N "
                "(e.g. gridmaze:size=100,seed=3)"
            )
        maze = load_maze("umaze" if map is None else map, slip=slip)
    else:
        if map is not None:
            raise InvalidInputError(
                "gridmaze: give either map= (a built-in or a file) or size= (a generated maze), "
                f"not both; got map={map!r}, size={size!r}"
            )
        maze = generate_maze(
            size,
            seed=0 if seed is None else seed,
            walls=0.2 if walls is None else walls,
            slip=slip,
        )
    return maze
