"""The paper's quantitative comparison (Table 2) from the metrics table.

Rows: experiment x controller x metric; columns: the delay factors.  Each cell
is the mean over the repetitions (with n, the spread and the run ids behind
it).  For each experiment and metric the best of its cells (both controllers,
all delays; smaller is better for every metric) is marked ``best`` and the
worst ``worst``, as the paper colours them green and orange.

A second archive's table can be put beside this one (``twomass report
--compare-archive DIR``): :func:`attach_compare` gives every cell a
:class:`CompareValue` with that archive's mean and n for the same cell and the
relative difference ``rel_diff = (mean - compare_mean) / compare_mean`` (None
when either mean is missing or the compare mean is 0).
"""

from __future__ import annotations

from collections.abc import Iterable, Sequence
from dataclasses import asdict, dataclass, field

import numpy as np
import pandas as pd

from ..names import PAPER_ORDER, TABLE2_ORDER
from .metrics import METRICS

__all__ = [
    "CONTROLLER_ORDER",
    "EXPERIMENTS",
    "METRIC_LABELS",
    "Cell",
    "CompareValue",
    "attach_compare",
    "comparison_table",
    "fill_commands",
    "missing_cells",
    "paper_value",
    "relative_difference",
]

EXPERIMENTS = TABLE2_ORDER
CONTROLLER_ORDER = PAPER_ORDER
METRIC_LABELS = {"e_rms_mm": ("e_RMS", "mm"), "e_max_mm": ("|e_max|", "mm"), "u_max_V": ("|u_max|", "V")}


@dataclass
class CompareValue:
    """The compare archive's value of a cell.

    ``mean`` and ``n``: that archive's mean over its runs of the cell and how
    many there are (``None`` and 0 if it has none); ``std`` and ``run_ids`` as in
    :class:`Cell`; ``rel_diff = (cell mean - compare mean) / compare mean``
    (None when either mean is missing or the compare mean is 0).
    """

    mean: float | None
    n: int
    rel_diff: float | None
    std: float | None = None
    run_ids: list[str] = field(default_factory=list)


@dataclass
class Cell:
    """One cell of the comparison table."""

    experiment: str
    controller: str
    metric: str
    delay_factor: float
    mean: float | None
    n: int
    std: float | None
    run_ids: list[str] = field(default_factory=list)
    mark: str | None = None
    paper: float | None = None
    compare: CompareValue | None = None

    def to_dict(self) -> dict:
        """The cell as plain data; ``compare`` only when a compare archive was attached."""
        d = asdict(self)
        if self.compare is None:
            del d["compare"]
        return d


def paper_value(experiment: str, controller: str, metric: str, delay_factor: float) -> float | None:
    """The paper's measured value (Table 2) for a cell, if the paper has that delay."""
    from ..paper import PAPER_TABLE2, PAPER_TABLE2_DELAY_FACTORS

    for i, f in enumerate(PAPER_TABLE2_DELAY_FACTORS):
        if np.isclose(f, delay_factor):
            return PAPER_TABLE2.get(experiment, {}).get(controller, {}).get(metric, (None,) * 3)[i]
    return None


def comparison_table(metrics: pd.DataFrame, delay_factors: Sequence[float], controllers: Iterable[str] = CONTROLLER_ORDER,
                     experiments: Iterable[str] = EXPERIMENTS) -> list[Cell]:
    """All cells, marked; cells without runs have ``mean = None`` and ``n = 0``.

    ``metrics`` has columns protocol, controller, delay_factor, run_id and the metric columns.
    """
    experiments, controllers, delay_factors = list(experiments), list(controllers), list(delay_factors)
    cells: list[Cell] = []
    if metrics.empty:
        rows: dict[tuple[str, str, float], np.ndarray] = {}
    else:  # the rows of each (experiment, controller, delay), found once for all metrics
        proto = metrics["protocol"].to_numpy(dtype=object)
        ctrl_of = metrics["controller"].to_numpy(dtype=object)
        delay = metrics["delay_factor"].to_numpy(dtype=float)
        run_id = metrics["run_id"].to_numpy(dtype=object)
        values = {m: metrics[m].to_numpy(dtype=float) for m in METRICS}
        rows = {(exp, ctrl, f): (proto == exp) & (ctrl_of == ctrl) & np.isclose(delay, f, rtol=0, atol=1e-9)
                for exp in experiments for ctrl in controllers for f in delay_factors}
    for exp in experiments:
        for ctrl in controllers:
            for metric in METRICS:
                for f in delay_factors:
                    if metrics.empty:
                        vals, ids = np.zeros(0), []
                    else:
                        keep = rows[(exp, ctrl, f)] & np.isfinite(values[metric])
                        vals, ids = values[metric][keep], sorted(run_id[keep].tolist())
                    cells.append(Cell(
                        experiment=exp, controller=ctrl, metric=metric, delay_factor=float(f),
                        mean=float(vals.mean()) if vals.size else None, n=int(vals.size),
                        std=float(vals.std(ddof=1)) if vals.size > 1 else (0.0 if vals.size == 1 else None),
                        run_ids=ids, paper=paper_value(exp, ctrl, metric, f)))
    _mark(cells)
    return cells


def _mark(cells: list[Cell]) -> None:
    groups: dict[tuple[str, str], list[Cell]] = {}
    for c in cells:
        groups.setdefault((c.experiment, c.metric), []).append(c)
    for group in groups.values():
        present = [c for c in group if c.mean is not None]
        if len(present) < 2:
            continue
        best = min(present, key=lambda c: float(c.mean or 0.0))  # present: every mean is a number
        worst = max(present, key=lambda c: float(c.mean or 0.0))
        if best is not worst:
            best.mark = "best"
            worst.mark = "worst"


def relative_difference(value: float | None, reference: float | None) -> float | None:
    """``(value - reference) / reference``; None if either is missing or not finite, or ``reference`` is 0."""
    if value is None or reference is None or not (np.isfinite(value) and np.isfinite(reference)) or reference == 0:
        return None
    return float((value - reference) / reference)


def attach_compare(cells: Iterable[Cell], compare_cells: Iterable[Cell]) -> None:
    """Give every cell the same cell of another table (experiment, controller, metric, delay factor) as ``compare``.

    A cell the other table lacks, or has no runs for, gets ``CompareValue(None, 0, None)``.
    """
    by = {(c.experiment, c.controller, c.metric, round(c.delay_factor, 9)): c for c in compare_cells}
    for c in cells:
        o = by.get((c.experiment, c.controller, c.metric, round(c.delay_factor, 9)))
        if o is None or o.mean is None:
            c.compare = CompareValue(mean=None, n=0, rel_diff=None)
        else:
            c.compare = CompareValue(mean=o.mean, n=o.n, rel_diff=relative_difference(c.mean, o.mean), std=o.std,
                                     run_ids=list(o.run_ids))


def missing_cells(cells: Iterable[Cell]) -> list[tuple[str, str, float]]:
    """``(experiment, controller, delay_factor)`` of every cell without runs (once per metric triple)."""
    out = []
    for c in cells:
        key = (c.experiment, c.controller, c.delay_factor)
        if c.n == 0 and key not in out:
            out.append(key)
    return out


def fill_commands(missing: Iterable[tuple[str, str, float]], repetitions: int) -> list[str]:
    """The ``twomass run`` commands that would fill the missing cells (grouped by experiment and controller)."""
    grouped: dict[tuple[str, str], list[float]] = {}
    for exp, ctrl, f in missing:
        grouped.setdefault((exp, ctrl), []).append(f)
    return [f"twomass run {exp} --controller {ctrl} " + " ".join(f"--delay {f:g}" for f in fs) + f" --reps {repetitions}"
            for (exp, ctrl), fs in grouped.items()]
