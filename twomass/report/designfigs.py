"""The design figures as figure jobs: keyed by the configuration, drawable before any run exists.

Each figure's drawing is a :class:`DesignFigure` (the configuration and the stem: picklable), so that the
drawing process (:func:`~twomass.report.figcache.drawing`) can take the controllers from the design store
(or design them) and draw them while the command that asked for them goes on: :func:`drawing_ahead`,
which ``twomass report`` and ``twomass campaign`` open first thing.

This module imports neither pandas nor the archive, nor (until a figure is drawn) matplotlib or the
design stage: opening :func:`drawing_ahead` before them is what lets the drawing overlap their imports.
"""

from __future__ import annotations

from collections.abc import Iterator
from contextlib import contextmanager
from pathlib import Path
from typing import TYPE_CHECKING, Any

from .figcache import FigureJob, drawing, figure_key

if TYPE_CHECKING:
    from ..config import Config
    from ..design.controller import Controller

__all__ = ["DESIGN_FIGURES", "DESIGN_FIGURE_CODE", "DESIGN_FIGURE_PACKAGES", "DesignFigure", "design_figure_jobs", "drawing_ahead"]

DESIGN_FIGURE_CODE = ("report/figures.py", "report/designfigs.py", "design", "model", "paper.py", "config")
"""The parts of twomass whose source enters the design figures' cache keys (they compute or draw them)."""
DESIGN_FIGURE_PACKAGES = ("control", "slycot", "scipy", "numpy")
"""The distributions whose versions enter the design figures' cache keys (they design the controllers and
compute the frequency responses)."""
DESIGN_FIGURES = {"bode_open_loop": 1.0, "feedforward_magnitude": 0.6, "disturbance_sensitivity": 1.0}
"""The design figures by file stem, each with its rough drawing cost (relative; the most expensive go first)."""


def _controllers(cfg: Config) -> tuple[dict[str, Controller], dict[str, Any]]:
    """The designed controllers of ``cfg`` (design store, else designed; held by the design stage) and the
    paper's printed feedback controllers, by name."""
    from ..design import CONTROLLERS, build_controller
    from ..paper import printed_c_fo, printed_c_inf

    return {n: build_controller(cfg, n) for n in CONTROLLERS}, {"fo": printed_c_fo(), "hinf": -printed_c_inf()[1]}


class DesignFigure:
    """The drawing of one design figure of ``cfg`` (a :attr:`FigureJob.render <twomass.report.figcache.FigureJob>`).

    Parameters
    ----------
    cfg : Config
        The configuration whose controllers are drawn.
    stem : str
        One of :data:`DESIGN_FIGURES`.
    """

    def __init__(self, cfg: Config, stem: str) -> None:
        if stem not in DESIGN_FIGURES:
            raise ValueError(f"not a design figure: {stem!r}")
        self.cfg, self.stem = cfg, stem

    def load(self) -> None:
        """Take (or design) the controllers: in the drawing process once, before its helpers fork and inherit them."""
        _controllers(self.cfg)

    def __call__(self, out: Path) -> list[Path]:
        from . import figures

        ctrls, printed = _controllers(self.cfg)
        if self.stem == "bode_open_loop":
            return figures.bode_open_loops(self.cfg, ctrls, out, printed)
        if self.stem == "feedforward_magnitude":
            return figures.feedforward_magnitudes(self.cfg, ctrls, out)
        return figures.sensitivity_magnitudes(self.cfg, ctrls, out)


def design_figure_jobs(cfg: Config) -> list[FigureJob]:
    """The design figures (Bode plot of the open loops, feedforward magnitudes, disturbance sensitivity) as jobs,
    keyed by the configuration's digest and the design and drawing code; the controllers are taken or designed
    only where a figure is drawn."""
    inputs = {"config_digest": cfg.digest(), "printed": True}
    return [FigureJob(stem, figure_key(stem, inputs, DESIGN_FIGURE_CODE, DESIGN_FIGURE_PACKAGES), DesignFigure(cfg, stem), cost=cost)
            for stem, cost in DESIGN_FIGURES.items()]


@contextmanager
def drawing_ahead(cfg: Config, workers: int | None = None, background: bool = False) -> Iterator[None]:
    """A :func:`~twomass.report.figcache.drawing` block that draws ``cfg``'s design figures at once (those that
    neither this process's memory nor the figure store holds); the reports made inside take them from it.
    ``background``: the block keeps the cores busy meanwhile (a campaign's runs; see there)."""
    with drawing(design_figure_jobs(cfg), workers, background):
        yield
