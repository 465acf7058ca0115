r"""The report of a sweep: its results table grouped over seeds, the figures, the p-values.

``exactrl sweep report DIR`` reads ``DIR/results.csv`` (:mod:`exactrl.sweep_table`, one row per
finished cell) and the ``[report]`` table of ``DIR/sweep.toml`` (the sweep file, saved there by
``exactrl sweep``; :func:`check_report_config` checks the table). Where that file parses as a
sweep, the rows of cells it no longer has (a sweep file edited and rerun into the same ``DIR``)
are left out, and counted in the report's first line.

Groups
------
A row's group key is its ``command, algorithm, env`` and its parameter columns (every column
that is neither reserved, :data:`RESERVED`, nor a ``result.`` column), without the seed: the
rows of one group differ only in their seed. Per group and metric :math:`m` the report gives,
over the group's ``ok`` rows :math:`i = 1..n` that hold a number :math:`x_i` in the metric's
column,

.. math::

    \bar x = \frac{1}{n} \sum_i x_i, \qquad
    s = \Big(\frac{1}{n} \sum_i (x_i - \bar x)^2\Big)^{1/2}

(the population standard deviation, ``ddof = 0``, as the bench tables), the count :math:`n` and
the number of ``failed`` rows of the group (counted, never averaged). A NaN or infinite value is
kept: it shows in the mean. Where the table has a column ``result.exact.M`` for a metric
``result.M`` (``exactrl sample`` writes the exact answer there), the group's mean of it is its
``exact`` value.

Metrics
-------
``--metric COL`` (repeatable; ``objective`` is read as ``result.objective`` where only that is a
column), else ``[report] metrics``, else the headline of each command in the table:
:data:`HEADLINE` (for ``train`` the first of its list that the table holds). A metric is a
``result.`` column that holds numbers, or ``time_s`` (the wall time of a cell).

Figures
-------
One per swept parameter, a parameter column with at least two distinct numeric values:
``FIGURES/PARAM.png``, one panel per metric, :math:`x` the parameter, one line per combination
of the other group keys (:func:`figure_lines`), the mean with a ± std band, and the exact answer
dashed where a cell has one: its ``result.exact.M`` column, else (for a line that is not an exact
solve) the ``solve`` rows of the same algorithm and env at that :math:`x` (and equal in every
other parameter both give); those solve rows are then drawn only as that dashed line. A
parameter named in ``[report] log_x`` gets a log axis. Drawn with matplotlib's Agg renderer
(imported only here, only when there is a figure to draw).

Mann-Whitney U
--------------
Between every pair of groups whose ``compare`` key (``[report] compare``, default ``algorithm``)
holds two values :math:`a < b` and which are equal in every other key, per metric, over the
seeds: the two-sided Mann-Whitney U test of the two samples (:func:`mann_whitney_u`), with
:math:`U` the statistic of the :math:`a` sample: its exact permutation distribution, ties
included, where the pooled sample has at most :data:`EXACT_SPLITS` splits (``method`` exact),
else the normal approximation (``method`` asymptotic; each test records which). "Equal"
skips a parameter that one of the two leaves unset (empty): in a sweep whose ``[[cases]]`` give
each algorithm its own options (IQL ``tau``, CQL ``alpha``), IQL and CQL on one dataset are
compared. A pair is tested only where both samples
hold at least two values (a single value, e.g. an exact solve, has no distribution over seeds).
With 5 against 5 seeds the smallest possible :math:`p` is
:math:`2 / \binom{10}{5} = 2/252 \approx 0.0079`.

Examples
--------
>>> import os, tempfile
>>> from exactrl.sweep_table import Table
>>> with tempfile.TemporaryDirectory() as d:
...     table = Table(os.path.join(d, "results.csv"))
...     for seed, value in enumerate([1.0, 3.0]):
...         table.append({"cell_id": f"c{seed}", "command": "sample", "algorithm": "qreps",
...                       "env": "nchain", "seed": seed, "status": "ok",
...                       "result.distance_to_exact": value})
...     summary = report(d).groups[0].metrics["result.distance_to_exact"]
>>> (summary.mean, summary.std, summary.count, summary.failed)
(2.0, 1.0, 2, 0)
"""

from __future__ import annotations

import argparse
import dataclasses
import itertools
import json
import math
import os
import tomllib
from collections.abc import Collection, Mapping, Sequence
from typing import TYPE_CHECKING, Any, TextIO

import numpy as np

from exactrl.errors import InvalidInputError
from exactrl.sweep import RESERVED, RESULT
from exactrl.sweep_table import Value, is_number, read_table

if TYPE_CHECKING:
    from matplotlib.figure import Figure

__all__ = [
    "HEADLINE",
    "RESERVED",
    "Comparison",
    "Group",
    "Line",
    "Report",
    "Summary",
    "check_report_config",
    "draw_figure",
    "figure_lines",
    "format_report",
    "main_report",
    "mann_whitney_u",
    "report",
    "report_json",
]

#: The columns of a group key that every row has, before its parameters.
BASE_KEYS = ("command", "algorithm", "env")
#: Each command's headline metrics (the keys of its ``--json`` record); for ``train`` only the
#: first that the table holds: the normalized return on a task that has one (CartPole, MuJoCo),
#: else the raw return, else the exact value of the learned policy (tabular tasks).
HEADLINE = {
    "solve": ("result.objective", "result.policy_value"),
    "sample": ("result.distance_to_exact",),
    "crosscheck": ("result.max_abs_error",),
    "train": ("result.normalized_return", "result.return", "result.policy_value"),
}
#: The keys of a sweep file's ``[report]`` table.
REPORT_KEYS = ("metrics", "compare", "log_x")
#: Non-result columns that may be reported as a metric.
EXTRA_METRICS = ("time_s",)
EXACT = "result.exact."
#: The most splits :math:`\binom{n_a + n_b}{n_a}` of the pooled sample for which a Mann-Whitney
#: p-value is exact (:func:`mann_whitney_u`); beyond, the normal approximation.
EXACT_SPLITS = 10**5


@dataclasses.dataclass(frozen=True)
class Summary:
    """One metric of one group: ``mean ± std`` (ddof 0) over its ``count`` ok rows that hold a
    number, the group's ``failed`` rows, and ``exact``, the mean of the ``result.exact.M``
    column for ``result.M`` (None where there is none). ``mean``/``std`` are None if count is 0."""

    mean: float | None
    std: float | None
    count: int
    failed: int
    exact: float | None = None


@dataclasses.dataclass(frozen=True)
class Group:
    """The rows of one combination of ``command, algorithm, env`` and parameters, over seeds.

    ``key`` holds the group keys in :attr:`Report.group_keys` order; ``seeds`` the seeds of every
    row (None for a solve); ``values`` per metric the numbers of the ok rows, in seed order."""

    key: tuple[tuple[str, Value], ...]
    seeds: tuple[int | None, ...]
    ok: int
    failed: int
    metrics: dict[str, Summary]
    values: dict[str, tuple[float, ...]]

    def get(self, name: str) -> Value:
        """The value of the group key ``name``."""
        return dict(self.key)[name]


@dataclasses.dataclass(frozen=True)
class Comparison:
    """A two-sided Mann-Whitney U test of ``metric`` between the groups ``key_a`` and ``key_b``,
    whose ``compare`` key is ``a`` and ``b`` (they agree in every other key both set);
    ``context`` holds the keys other than ``compare`` that both set to one value; ``n_a, n_b``
    are the sample sizes and ``u`` is the statistic of the ``a`` sample; ``method`` says how ``p``
    was computed (:func:`mann_whitney_u`: ``"exact"`` or ``"asymptotic"``; None where a sample
    holds a NaN, and ``u, p`` are NaN)."""

    context: tuple[tuple[str, Value], ...]
    compare: str
    a: Value
    b: Value
    metric: str
    n_a: int
    n_b: int
    u: float
    p: float
    key_a: tuple[tuple[str, Value], ...] = ()
    key_b: tuple[tuple[str, Value], ...] = ()
    method: str | None = None


@dataclasses.dataclass(frozen=True)
class Report:
    """The report of the sweep in ``out_dir`` (module docstring); ``figures`` maps each swept
    parameter to the path of its figure; ``left_out`` counts the rows of the table left out as
    rows of cells that ``DIR/sweep.toml`` no longer has (``rows`` counts the others)."""

    out_dir: str
    rows: int
    ok: int
    failed: int
    metrics: tuple[str, ...]
    group_keys: tuple[str, ...]
    parameters: tuple[str, ...]
    groups: tuple[Group, ...]
    compare: str
    comparisons: tuple[Comparison, ...]
    log_x: tuple[str, ...]
    figures: dict[str, str]
    left_out: int = 0


@dataclasses.dataclass(frozen=True)
class Line:
    """One line of a figure (:func:`figure_lines`): the groups equal in every key but ``param``,
    ``mean ± std`` of ``metric`` over ``count`` values at each ``x`` (where a row holds it) and
    the exact answer at ``exact_x`` (empty where there is none)."""

    param: str
    metric: str
    label: str
    key: tuple[tuple[str, Value], ...]
    x: tuple[float, ...]
    mean: tuple[float, ...]
    std: tuple[float, ...]
    count: tuple[int, ...]
    exact_x: tuple[float, ...]
    exact: tuple[float, ...]


def _order(value: Value) -> tuple:
    """A sort key for mixed table values: None, then numbers, then bools, then strings."""
    if value is None:
        return (0, 0)
    if is_number(value):
        return (1, value)
    if isinstance(value, bool):
        return (2, value)
    return (3, str(value))


def _mean_std(values: Sequence[float]) -> tuple[float, float]:
    with np.errstate(all="ignore"):  # an infinite value: mean inf, std nan, and no warning
        array = np.asarray(values, dtype=float)
        return float(np.mean(array)), float(np.std(array))


def _read_config(out_dir: str) -> dict[str, Any]:
    """The ``[report]`` table of ``DIR/sweep.toml`` as written (empty where there is none)."""
    path = os.path.join(out_dir, "sweep.toml")
    if not os.path.exists(path):
        return {}
    try:
        with open(path, "rb") as f:
            return tomllib.load(f).get("report", {})
    except tomllib.TOMLDecodeError as error:
        raise InvalidInputError(f"{path}: not a TOML file: {error}") from None


def _listed(names: Collection[str]) -> str:
    """The keys of a sweep for a message: ``command, algorithm, env``, then the rest sorted."""
    ordered = [k for k in BASE_KEYS if k in names] + sorted(k for k in names if k not in BASE_KEYS)
    return ", ".join(ordered) or "(none: the sweep sets no option)"


def check_report_config(config: dict, parameters: Collection[str], source: str) -> None:
    """Check a sweep file's ``[report]`` table against the sweep's keys.

    The table may hold ``metrics`` (a column name or a list of them, checked against the
    results table only at report time), ``compare`` (one key of ``parameters``) and ``log_x``
    (a parameter name or a list of them: keys of ``parameters`` other than ``command``,
    ``algorithm`` and ``env``, which are not numbers).

    Parameters
    ----------
    config : dict
        The ``[report]`` table as TOML gives it.
    parameters : collection of str
        The sweep's keys: its parameter (option) names plus ``"command"``, ``"algorithm"`` and
        ``"env"`` (a set; the message lists them in that order, then sorted).
    source : str
        The sweep file's name, which begins the message.

    Raises
    ------
    InvalidInputError
        One line ``SOURCE: report.KEY: what is wrong; allowed: ...``: an unknown key, a value of
        the wrong type, an empty ``metrics`` list, a ``compare`` or ``log_x`` that names no key
        of the sweep.

    Examples
    --------
    >>> keys = {"command", "algorithm", "env", "alpha"}
    >>> check_report_config({"compare": "alpha", "log_x": ["alpha"]}, keys, "s.toml")
    >>> check_report_config({"log_x": "gamma"}, keys, "s.toml")  # doctest: +ELLIPSIS
    Traceback (most recent call last):
    ...
    exactrl.errors.InvalidInputError: s.toml: report.log_x: 'gamma' is not a ...; allowed: alpha
    """
    if not isinstance(config, dict):
        raise InvalidInputError(
            f"{source}: report: must be a table; allowed: [report] with {', '.join(REPORT_KEYS)}"
        )
    numeric = [k for k in parameters if k not in BASE_KEYS]
    for key, value in config.items():
        where = f"{source}: report.{key}"
        if key not in REPORT_KEYS:
            raise InvalidInputError(f"{where}: unknown key; allowed: {', '.join(REPORT_KEYS)}")
        if key == "compare":
            if not isinstance(value, str):
                raise InvalidInputError(
                    f"{where}: got {value!r}, not a key name; allowed: {_listed(parameters)}"
                )
            if value not in parameters:
                raise InvalidInputError(
                    f"{where}: {value!r} is not a key of the sweep; allowed: {_listed(parameters)}"
                )
            continue
        names = [value] if isinstance(value, str) else value
        if not isinstance(names, list) or not all(isinstance(n, str) for n in names):
            what = "column names" if key == "metrics" else "parameter names"
            example = '["result.objective", "time_s"]' if key == "metrics" else '["alpha"]'
            raise InvalidInputError(
                f"{where}: got {value!r}, not a list of {what}; allowed: a list of strings "
                f"such as {example}"
            )
        if key == "metrics" and not names:
            raise InvalidInputError(
                f"{where}: an empty list names no metric; allowed: result columns of the "
                "table, or leave metrics out for each command's headline"
            )
        if key == "log_x":
            for name in names:
                if name not in numeric:
                    raise InvalidInputError(
                        f"{where}: {name!r} is not a parameter of the sweep; allowed: "
                        f"{_listed(numeric)}"
                    )


def _metric_columns(columns: Sequence[str], rows: Sequence[Mapping[str, Value]]) -> list[str]:
    """The columns that can be reported: result and :data:`EXTRA_METRICS` columns with a number."""
    return [
        c
        for c in columns
        if (c.startswith(RESULT) or c in EXTRA_METRICS) and any(is_number(r.get(c)) for r in rows)
    ]


def _choose_metrics(
    asked: Sequence[str] | None,
    where: str,
    columns: Sequence[str],
    rows: Sequence[Mapping[str, Value]],
) -> tuple[str, ...]:
    valid = _metric_columns(columns, rows)
    if asked is None:
        commands = {row.get("command") for row in rows}
        chosen: list[str] = []
        for command, headline in HEADLINE.items():
            if command not in commands:
                continue
            has = [c for c in headline if c in valid]
            chosen += has[:1] if command == "train" else has
        return tuple(dict.fromkeys(chosen))
    chosen = []
    for name in asked:
        column = name if name in columns or RESULT + name not in columns else RESULT + name
        if column not in valid:
            what = "holds no numbers" if column in columns else "is not a column of the table"
            raise InvalidInputError(
                f"{where}: {name!r} {what}; valid: {', '.join(valid) or '(none: no ok rows)'}"
            )
        chosen.append(column)
    if not chosen:
        raise InvalidInputError(f"{where}: no metric given; valid: {', '.join(valid)}")
    return tuple(dict.fromkeys(chosen))


def _groups(
    rows: Sequence[Mapping[str, Value]], group_keys: Sequence[str], metrics: Sequence[str]
) -> tuple[Group, ...]:
    members: dict[tuple, list[Mapping[str, Value]]] = {}
    for row in rows:
        members.setdefault(tuple(row.get(k) for k in group_keys), []).append(row)
    groups = []
    for key in sorted(members, key=lambda values: tuple(_order(v) for v in values)):
        mine = sorted(members[key], key=lambda row: _order(row.get("seed")))
        ok = [row for row in mine if row.get("status") == "ok"]
        failed = sum(row.get("status") == "failed" for row in mine)
        summaries, values = {}, {}
        for metric in metrics:
            numbers = tuple(float(r[metric]) for r in ok if is_number(r.get(metric)))
            exacts = [float(r[e]) for r in ok if is_number(r.get(e := _exact_column(metric)))]
            mean, std = _mean_std(numbers) if numbers else (None, None)
            exact = _mean_std(exacts)[0] if exacts else None
            summaries[metric] = Summary(mean, std, len(numbers), failed, exact)
            values[metric] = numbers
        groups.append(
            Group(
                key=tuple(zip(group_keys, key, strict=True)),
                seeds=tuple(row.get("seed") for row in mine),  # type: ignore[misc]
                ok=len(ok),
                failed=failed,
                metrics=summaries,
                values=values,
            )
        )
    return tuple(groups)


def _exact_column(metric: str) -> str:
    """``result.exact.M`` for ``result.M`` (no column for any other name)."""
    return EXACT + metric[len(RESULT) :] if metric.startswith(RESULT) else ""


def _agree(first: Group, second: Group, skip: Sequence[str]) -> bool:
    """Whether two groups are equal in every key outside ``skip`` that both set (a None
    parameter is one the cell does not set, e.g. another algorithm's option in [[cases]])."""
    return all(
        a == b or a is None or b is None
        for (name, a), (_, b) in zip(first.key, second.key, strict=True)
        if name not in skip
    )


def mann_whitney_u(x: Sequence[float], y: Sequence[float]) -> tuple[float, float, str]:
    r"""The two-sided Mann-Whitney U test of the samples ``x`` and ``y``: ``(u, p, method)``.

    With the pooled sample's midranks :math:`r` (tied values share the mean of their ranks),
    :math:`U = \sum_{i \in x} r_i - n_x (n_x + 1) / 2`, of mean :math:`\mu = n_x n_y / 2` under
    the null hypothesis that every split of the pooled values into samples of :math:`n_x` and
    :math:`n_y` is equally likely. Where there are at most :data:`EXACT_SPLITS` splits,
    :math:`\binom{n_x + n_y}{n_x}`, ``p`` is exact (``method = "exact"``): the fraction of them
    with :math:`|U - \mu| \ge |u - \mu|`, counted in integers by dynamic programming over the
    (doubled, so integer) midranks, ties included; else the normal approximation with the tie and
    continuity corrections, :func:`scipy.stats.mannwhitneyu` ``method="asymptotic"``
    (``method = "asymptotic"``). (scipy's own ``"auto"`` switches to that approximation on any
    tie, however small the samples: 5 against 5 values with ties.)

    Examples
    --------
    >>> u, p, method = mann_whitney_u([1.0] * 5, [2.0] * 5)  # every split but 2 is less extreme
    >>> (u, method, abs(p - 2 / 252) < 1e-15)
    (0.0, 'exact', True)
    >>> mann_whitney_u([3.0, 3.0], [3.0, 3.0, 3.0])
    (3.0, 1.0, 'exact')
    """
    n_x, n_y = len(x), len(y)
    n = n_x + n_y
    from scipy.stats import mannwhitneyu, rankdata

    if math.comb(n, n_x) > EXACT_SPLITS:
        test = mannwhitneyu(x, y, alternative="two-sided", method="asymptotic")
        return float(test.statistic), float(test.pvalue), "asymptotic"
    doubled = np.rint(2 * rankdata(np.concatenate([np.asarray(x, float), np.asarray(y, float)])))
    ranks = doubled.astype(np.int64)
    k = min(n_x, n_y)  # the smaller side's rank sum has the same |U - mu| (U_x + U_y = n_x n_y)
    top = int(np.sort(ranks)[n - k :].sum())
    counts = np.zeros((k + 1, top + 1), dtype=np.int64)  # [j, s]: j of the ranks so far, sum s
    counts[0, 0] = 1
    for r in ranks:
        counts[1:, r:] = counts[1:, r:] + counts[:-1, : top + 1 - r]
    center = k * (n + 1)  # twice the mean rank sum of k values
    mine = ranks[:n_x] if n_x == k else ranks[n_x:]
    observed = abs(int(mine.sum()) - center)
    extreme = np.abs(np.arange(top + 1) - center) >= observed
    p = int(counts[k][extreme].sum()) / math.comb(n, n_x)
    u = int(ranks[:n_x].sum()) / 2 - n_x * (n_x + 1) / 2
    return float(u), p, "exact"


def _comparisons(
    groups: Sequence[Group], compare: str, metrics: Sequence[str]
) -> tuple[Comparison, ...]:
    found = []
    for first, second in itertools.combinations(groups, 2):
        a, b = first.get(compare), second.get(compare)
        if a is None or b is None or a == b or not _agree(first, second, (compare,)):
            continue
        if _order(a) > _order(b):
            first, second, a, b = second, first, b, a
        context = tuple(
            (name, value)
            for (name, value), (_, other) in zip(first.key, second.key, strict=True)
            if name != compare and value == other and value is not None
        )
        for metric in metrics:
            x, y = first.values[metric], second.values[metric]
            if len(x) < 2 or len(y) < 2:
                continue
            method: str | None = None
            if any(math.isnan(v) for v in x + y):
                u, p = math.nan, math.nan
            else:
                u, p, method = mann_whitney_u(x, y)
            found.append(
                Comparison(
                    context=context,
                    compare=compare,
                    a=a,
                    b=b,
                    metric=metric,
                    n_a=len(x),
                    n_b=len(y),
                    u=u,
                    p=p,
                    key_a=first.key,
                    key_b=second.key,
                    method=method,
                )
            )

    def order(c: Comparison) -> tuple:
        context = dict(c.context)
        where = tuple(_order(context.get(name)) for name, _ in c.key_a if name != compare)
        return (where, _order(c.a), _order(c.b), c.key_a, c.key_b, metrics.index(c.metric))

    return tuple(sorted(found, key=order))


def _swept(groups: Sequence[Group], parameters: Sequence[str]) -> list[str]:
    """The parameters with at least two distinct numeric values."""
    return [
        name
        for name in parameters
        if len({float(v) for g in groups if is_number(v := g.get(name))}) >= 2
    ]


def _label(key: tuple[tuple[str, Value], ...], varying: Sequence[str]) -> str:
    parts = [
        str(value) if name in BASE_KEYS else f"{name}={value}"
        for name, value in key
        if name in varying
    ]
    return ", ".join(parts) or str(dict(key)["algorithm"])


def figure_lines(report: Report, param: str) -> list[Line]:
    """The lines of the figure of ``param`` (module docstring), per metric in
    :attr:`Report.metrics` order; a line without a point for a metric is left out.

    The exact answer at ``x``: the line's own ``exact`` summary there, else, for a line whose
    command is not ``solve``, the mean of the one value the matching ``solve`` groups give
    (equal ``param``, agreeing elsewhere as for the tests; none if they disagree). A solve line
    used so is not a line itself.
    """
    if param not in report.parameters:
        raise InvalidInputError(
            f"{param!r} is not a parameter of the sweep; parameters: "
            f"{', '.join(report.parameters) or '(none)'}"
        )
    on_axis = [g for g in report.groups if is_number(g.get(param))]
    by_line: dict[tuple, list[Group]] = {}
    for group in on_axis:
        by_line.setdefault(tuple((k, v) for k, v in group.key if k != param), []).append(group)
    varying = [
        name
        for name in report.group_keys
        if name != param and len({dict(key)[name] for key in by_line}) > 1
    ]
    solves = [g for g in on_axis if g.get("command") == "solve"]
    lines = []
    for metric in report.metrics:
        used: set[tuple] = set()
        drafts = []
        for key, members in by_line.items():
            points = sorted(members, key=lambda g: float(g.get(param)))  # type: ignore[arg-type]
            have = [g for g in points if g.metrics[metric].count > 0]
            exact_x, exact = [], []
            for group in points:
                value = group.metrics[metric].exact
                if value is None and group.get("command") != "solve":
                    matches = [
                        s
                        for s in solves
                        if s.get(param) == group.get(param)
                        and _agree(s, group, ("command",))
                        and s.metrics[metric].count > 0
                    ]
                    found = {s.metrics[metric].mean for s in matches}
                    if len(found) == 1:
                        value = found.pop()
                        used.update(s.key for s in matches)
                if value is not None:
                    exact_x.append(float(group.get(param)))  # type: ignore[arg-type]
                    exact.append(value)
            drafts.append((key, members, have, exact_x, exact))
        for key, members, have, exact_x, exact in drafts:
            if any(g.key in used for g in members):
                continue  # an exact solve drawn as another line's exact answer
            if not have and not exact:
                continue
            lines.append(
                Line(
                    param=param,
                    metric=metric,
                    label=_label(key, varying),
                    key=key,
                    x=tuple(float(g.get(param)) for g in have),  # type: ignore[arg-type]
                    mean=tuple(g.metrics[metric].mean for g in have),  # type: ignore[misc]
                    std=tuple(g.metrics[metric].std for g in have),  # type: ignore[misc]
                    count=tuple(g.metrics[metric].count for g in have),
                    exact_x=tuple(exact_x),
                    exact=tuple(exact),
                )
            )
    return lines


def _matplotlib_figure() -> type[Figure]:
    try:
        from matplotlib.figure import Figure
    except ImportError:
        raise InvalidInputError(
            "the sweep's figures need matplotlib: pip install -e '.[examples]'"
        ) from None
    return Figure


def draw_figure(report: Report, param: str) -> Figure | None:
    """The :class:`matplotlib.figure.Figure` of ``param``: a panel per metric with a line
    (:func:`figure_lines`), a ± std band per line and the exact answer dashed (one dashed line
    per distinct answer, in the colour of its first line); None where no metric has a point.
    It is not saved (:func:`report` saves them)."""
    lines = figure_lines(report, param)
    metrics = [m for m in report.metrics if any(line.metric == m for line in lines)]
    if not metrics:
        return None
    figure = _matplotlib_figure()(figsize=(5.5 * len(metrics), 4.6), layout="constrained")
    axes = figure.subplots(1, len(metrics), squeeze=False)[0]
    for ax, metric in zip(axes, metrics, strict=True):
        mine = [line for line in lines if line.metric == metric]
        exacts: dict[tuple, list[int]] = {}  # one dashed line per distinct exact answer
        for number, line in enumerate(mine):
            color = f"C{number % 10}"
            if line.x:
                mean, std = np.array(line.mean), np.array(line.std)
                with np.errstate(all="ignore"):  # a diverged cell (inf, nan): no band, no warning
                    low, high = mean - std, mean + std
                ax.plot(line.x, mean, "o-", color=color, label=line.label)
                ax.fill_between(line.x, low, high, color=color, alpha=0.2, lw=0)
            if line.exact:
                exacts.setdefault((line.exact_x, line.exact), []).append(number)
        varying = [
            name
            for name, _ in (mine[0].key if mine else ())
            if len({_order(dict(line.key)[name]) for line in mine}) > 1
        ]
        for (exact_x, exact), numbers in exacts.items():
            shared = [
                (name, value)
                for name, value in mine[numbers[0]].key
                if name in varying and all(dict(mine[n].key)[name] == value for n in numbers)
            ]
            label = "exact" if len(exacts) == 1 else f"exact ({_label(tuple(shared), varying)})"
            ax.plot(exact_x, exact, "--", color=f"C{numbers[0] % 10}", label=label)
        if param in report.log_x:
            ax.set_xscale("log")
        ax.set_xlabel(param)
        ax.set_ylabel(metric.removeprefix(RESULT))
        most = max((n for line in mine for n in line.count), default=0)
        ax.set_title(
            metric.removeprefix(RESULT)
            + (f" (mean ± std over up to {most} seeds)" if most > 1 else " (one cell per point)")
        )
        ax.title.set_fontsize("medium")
        ax.grid(alpha=0.3)
        ax.legend(fontsize="small", loc="upper center", bbox_to_anchor=(0.5, -0.16), ncol=2)
    return figure


def _cell_ids(toml: str) -> set[str] | None:
    """The ids of the cells of the sweep file ``toml`` (:attr:`exactrl.sweep.Cell.id`); None
    where there is none or it does not parse as a sweep (a ``[report]`` table alone)."""
    if not os.path.exists(toml):
        return None
    from exactrl.sweep import load_sweep

    try:
        return {cell.id for cell in load_sweep(toml).cells}
    except InvalidInputError:
        return None


def report(
    out_dir: str | os.PathLike,
    metrics: Sequence[str] | None = None,
    figures: str | os.PathLike | None = None,
) -> Report:
    """The report of the sweep in ``out_dir`` (module docstring), its figures written.

    Where ``out_dir/sweep.toml`` parses as a sweep (:func:`exactrl.sweep.load_sweep`), only
    the rows of its cells are read: a sweep file edited and rerun into the same folder leaves
    the rows of its old cells in the table; they are counted in :attr:`Report.left_out`.

    Parameters
    ----------
    out_dir : str or PathLike
        The sweep's folder: ``results.csv`` and (optional) ``sweep.toml``.
    metrics : sequence of str, optional
        The columns to report; None: ``[report] metrics``, else each command's headline.
    figures : str or PathLike, optional
        Where the figures go (made if missing); None: ``out_dir/figures``.

    Returns
    -------
    Report
        The groups, the Mann-Whitney U tests and the figures' paths.

    Raises
    ------
    InvalidInputError
        No table in ``out_dir`` (or no row of a cell of its ``sweep.toml``); an unknown or
        non-numeric metric; a bad ``[report]`` table (:func:`check_report_config`, with the
        table's keys); no matplotlib where there is a figure to draw.
    """
    out_dir = os.fspath(out_dir)
    path = os.path.join(out_dir, "results.csv")
    rows = read_table(path)
    if not rows:
        what = "has no rows yet" if os.path.exists(path) else "does not exist"
        raise InvalidInputError(
            f"no results table in {out_dir}: {path} {what}; run 'exactrl sweep FILE --out "
            f"{out_dir}' first"
        )
    columns = list(rows[0])
    toml = os.path.join(out_dir, "sweep.toml")
    cell_ids = _cell_ids(toml)
    left_out = 0
    if cell_ids is not None:
        kept = [row for row in rows if row.get("cell_id") in cell_ids]
        left_out = len(rows) - len(kept)
        if not kept:
            raise InvalidInputError(
                f"no row of a cell of {toml} in {path}: its {len(rows)} rows are of cells no "
                f"longer in the sweep file; run 'exactrl sweep {toml} --out {out_dir}' first"
            )
        if left_out:  # a parameter column that only the left-out rows set is no parameter
            columns = [
                c
                for c in columns
                if c in RESERVED or c.startswith(RESULT) or any(r.get(c) is not None for r in kept)
            ]
        rows = kept
    parameters = tuple(c for c in columns if c not in RESERVED and not c.startswith(RESULT))
    group_keys = BASE_KEYS + parameters
    config = _read_config(out_dir)
    check_report_config(config, set(group_keys), toml)
    config = {k: [v] if isinstance(v, str) and k != "compare" else v for k, v in config.items()}
    if metrics is not None:
        chosen = _choose_metrics(list(metrics), "--metric", columns, rows)
    elif "metrics" in config:
        chosen = _choose_metrics(config["metrics"], f"{toml}: report.metrics", columns, rows)
    else:
        chosen = _choose_metrics(None, "", columns, rows)
    compare = config.get("compare", "algorithm")
    log_x = tuple(config.get("log_x", ()))
    for name in log_x:
        bad = [v for r in rows if is_number(v := r.get(name)) and not v > 0]
        if bad:
            raise InvalidInputError(
                f"{toml}: report.log_x: {name} takes the value {bad[0]!r}, which a log axis "
                "cannot show; drop it from log_x or sweep positive values only"
            )
    groups = _groups(rows, group_keys, chosen)
    result = Report(
        out_dir=out_dir,
        rows=len(rows),
        ok=sum(r.get("status") == "ok" for r in rows),
        failed=sum(r.get("status") == "failed" for r in rows),
        metrics=chosen,
        group_keys=group_keys,
        parameters=parameters,
        groups=groups,
        compare=compare,
        comparisons=_comparisons(groups, compare, chosen),
        log_x=log_x,
        figures={},
        left_out=left_out,
    )
    folder = os.path.join(out_dir, "figures") if figures is None else os.fspath(figures)
    for param in _swept(groups, parameters):
        figure = draw_figure(result, param)
        if figure is None:
            continue
        from exactrl._atomic import atomic_open

        os.makedirs(folder, exist_ok=True)
        target = os.path.join(folder, f"{param}.png")
        with atomic_open(target, "wb") as f:
            figure.savefig(f, format="png", dpi=120)
        result.figures[param] = target
    return result


def _number(value: float | None, digits: int = 6) -> str:
    return "—" if value is None else f"{value:.{digits}g}"


def _cell(value: Value) -> str:
    return "—" if value is None else str(value)


def _side(report: Report, comparison: Comparison, key: tuple[tuple[str, Value], ...]) -> str:
    """One side of a test: its ``compare`` value, with the parameters outside the shared context
    that its groups sweep (so that two tests of one pair of values can be told apart)."""
    mine = dict(key)
    value = mine[comparison.compare]
    alike = [g for g in report.groups if g.get(comparison.compare) == value]
    context = dict(comparison.context)
    extra = [
        f"{name}={mine[name]}"
        for name in report.parameters
        if name != comparison.compare
        and name not in context
        and mine[name] is not None
        and len({_order(g.get(name)) for g in alike if g.get(name) is not None}) > 1
    ]
    return _cell(value) + (f" ({', '.join(extra)})" if extra else "")


def format_report(report: Report) -> str:
    """The readable report: a Markdown table of the groups (keys that vary, seeds, failed, each
    metric's ``mean ± std`` and its exact value where there is one), then the p-values."""
    varying = [
        name
        for name in report.group_keys
        if len({g.get(name) for g in report.groups}) > 1 or name in BASE_KEYS[1:2]
    ]
    fixed = [
        f"{name} = {_cell(report.groups[0].get(name))}"
        for name in report.group_keys
        if name not in varying
    ]
    with_exact = [
        m for m in report.metrics if any(g.metrics[m].exact is not None for g in report.groups)
    ]
    lines = [
        f"sweep report: {report.out_dir}: {report.rows} rows ({report.ok} ok, {report.failed} "
        f"failed) in {len(report.groups)} groups over seeds; mean ± std (ddof 0) over the ok rows"
        + (
            f"; {report.left_out} rows of cells not in sweep.toml left out"
            if report.left_out
            else ""
        ),
    ]
    if fixed:
        lines.append("fixed: " + ", ".join(fixed))
    header = [*varying, "n", "failed"]
    for metric in report.metrics:
        header.append(metric.removeprefix(RESULT))
        if metric in with_exact:
            header.append(f"exact {metric.removeprefix(RESULT)}")
    lines += ["", "| " + " | ".join(header) + " |"]
    lines.append("|" + "---|" * len(varying) + "---:|" * (len(header) - len(varying)))
    for group in report.groups:
        cells = [_cell(group.get(name)) for name in varying] + [str(group.ok), str(group.failed)]
        for metric in report.metrics:
            s = group.metrics[metric]
            if s.mean is None:
                text = "—"
            elif s.count == 1:  # one value (an exact solve, one seed): no spread to show
                text = _number(s.mean)
            else:
                text = f"{_number(s.mean)} ± {_number(s.std, 3)}"
            if s.count and s.count < group.ok:
                text += f" (n = {s.count})"
            cells.append(text)
            if metric in with_exact:
                cells.append(_number(s.exact))
        lines.append("| " + " | ".join(cells) + " |")
    if report.comparisons:
        contexts = [dict(c.context) for c in report.comparisons]
        context_keys = [  # the keys that vary over the groups and that some test shares
            name
            for name in report.group_keys
            if name != report.compare
            and len({_order(g.get(name)) for g in report.groups}) > 1
            and any(name in c for c in contexts)
        ]
        tested = [m for m in report.metrics if any(c.metric == m for c in report.comparisons)]
        pairs: dict[tuple, dict[str, Comparison]] = {}  # one row per pair of groups
        for c in report.comparisons:
            pairs.setdefault((c.key_a, c.key_b), {})[c.metric] = c
        lines += [
            "",
            f"Mann-Whitney U p-values (two-sided, over seeds) between values of {report.compare}:",
            "",
            "| "
            + " | ".join(
                [*context_keys, "a", "b", "n", "method"] + [m.removeprefix(RESULT) for m in tested]
            )
            + " |",
            "|" + "---|" * (len(context_keys) + 2) + "---:|" + "---|" + "---:|" * len(tested),
        ]
        for tests in pairs.values():
            first = next(iter(tests.values()))
            context = dict(first.context)
            cells = [_cell(context.get(name)) for name in context_keys]
            cells += [_side(report, first, first.key_a), _side(report, first, first.key_b)]
            cells.append(f"{first.n_a} vs {first.n_b}")
            method = next((c.method for c in tests.values() if c.method is not None), None)
            cells.append(_cell(method))
            for metric in tested:
                c = tests.get(metric)
                text = "—" if c is None else _number(c.p, 3)
                notes = []
                if c is not None and (c.n_a, c.n_b) != (first.n_a, first.n_b):
                    notes.append(f"{c.n_a} vs {c.n_b}")
                if c is not None and c.method not in (None, method):
                    notes.append(c.method)
                cells.append(text + (f" ({', '.join(notes)})" if notes else ""))
            lines.append("| " + " | ".join(cells) + " |")
        used = {c.method for c in report.comparisons}
        lines += [
            "",
            "method: "
            + "; ".join(
                text
                for name, text in (
                    (
                        "exact",
                        "exact: the permutation distribution of U over all C(n_a + n_b, n_a) "
                        "splits of the pooled values (ties at midranks)",
                    ),
                    (
                        "asymptotic",
                        f"asymptotic: over {EXACT_SPLITS} splits, the normal approximation "
                        "(tie and continuity corrected)",
                    ),
                )
                if name in used
            ),
        ]
    elif report.metrics:
        values = {_order(g.get(report.compare)) for g in report.groups}
        why = (
            f"{report.compare} takes one value"
            if len(values) < 2
            else f"no two values of {report.compare} with >= 2 values each in comparable groups"
        )
        lines += ["", f"no Mann-Whitney U test: {why}"]
    if report.figures:
        lines += ["", "figures: " + ", ".join(report.figures.values())]
    return "\n".join(lines)


def report_json(report: Report) -> dict[str, Any]:
    """The report as one JSON-ready object (``--json``; non-finite numbers become null).

    Keys: ``dir, rows, left_out, ok, failed, metrics, group_keys, parameters, compare, log_x``;
    ``groups``,
    each ``{key: {name: value}, seeds, ok, failed, metrics: {M: {mean, std, count, failed,
    exact}}}``; ``comparisons``, each ``{context, compare, a, b, metric, n_a, n_b, U, p, method,
    key_a, key_b}`` (``method``: :attr:`Comparison.method`); ``figures`` ``{param: path}``.
    """

    def summary(s: Summary) -> dict[str, Any]:
        return dataclasses.asdict(s)

    def finite(value: Any) -> Any:
        if isinstance(value, dict):
            return {k: finite(v) for k, v in value.items()}
        if isinstance(value, list):
            return [finite(v) for v in value]
        return None if isinstance(value, float) and not math.isfinite(value) else value

    return finite(
        {
            "dir": report.out_dir,
            "rows": report.rows,
            "left_out": report.left_out,
            "ok": report.ok,
            "failed": report.failed,
            "metrics": list(report.metrics),
            "group_keys": list(report.group_keys),
            "parameters": list(report.parameters),
            "compare": report.compare,
            "log_x": list(report.log_x),
            "groups": [
                {
                    "key": dict(g.key),
                    "seeds": list(g.seeds),
                    "ok": g.ok,
                    "failed": g.failed,
                    "metrics": {m: summary(s) for m, s in g.metrics.items()},
                }
                for g in report.groups
            ],
            "comparisons": [
                {
                    "context": dict(c.context),
                    "compare": c.compare,
                    "a": c.a,
                    "b": c.b,
                    "metric": c.metric,
                    "n_a": c.n_a,
                    "n_b": c.n_b,
                    "U": c.u,
                    "p": c.p,
                    "method": c.method,
                    "key_a": dict(c.key_a),
                    "key_b": dict(c.key_b),
                }
                for c in report.comparisons
            ],
            "figures": dict(report.figures),
        }
    )


def main_report(args: argparse.Namespace, stdout: TextIO, stderr: TextIO) -> int:
    """``exactrl sweep report DIR [--metric COL ...] [--figures DIR] [--json]``: print the report
    (:func:`format_report`, or :func:`report_json` as one line), write the figures; 0.

    ``args`` holds ``dir``, ``metric`` (a list or None), ``figures`` (None: ``DIR/figures``) and
    ``json``. Bad input raises :class:`InvalidInputError` (the CLI prints its one line)."""
    if not os.path.isdir(args.dir):
        raise InvalidInputError(
            f"no sweep folder {args.dir!r}: give the --out folder of an 'exactrl sweep' run"
        )
    result = report(args.dir, metrics=args.metric, figures=args.figures)
    text = json.dumps(report_json(result), allow_nan=False) if args.json else format_report(result)
    stdout.write(text + "\n")
    return 0
