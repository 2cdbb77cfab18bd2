"""The paper's figures (matplotlib; PNG and PDF, axes labelled with units).

Design figures come from the model and the controllers; time-response figures
from archived runs.

Drawing is the report's most expensive step, so:

* every figure is a bare :class:`matplotlib.figure.Figure` on the Agg canvas
  (no pyplot, no global backend switch), and matplotlib, the model and the
  design stage are imported at the first figure drawn, not with this module:
  a report whose figures are all up to date (:mod:`twomass.report.figcache`)
  imports none of them;
* :func:`save` solves the (constrained) layout once, for the PNG, and the PDF
  reuses it;
* long time series are drawn through :func:`envelope` (the smallest and the
  largest sample of each of :data:`DRAW_BINS` bins): what is drawn is thinned,
  never a number that is computed;
* log-axis tick labels are plain text with superscripts (:func:`plain_log_ticks`):
  the same labels as matplotlib's, without its mathtext parser.

:data:`FIGURES_VERSION` is part of every figure's cache key: bump it when what
a figure shows changes without this module's source changing.
"""

from __future__ import annotations

import re
from collections.abc import Iterable, Mapping, Sequence
from functools import cache
from pathlib import Path
from typing import TYPE_CHECKING, Any

import numpy as np

from ..files import atomic_write
from ..names import LATEX

if TYPE_CHECKING:
    from matplotlib.figure import Figure

    from ..config import Config
    from ..design.controller import Controller

__all__ = [
    "DRAW_BINS",
    "FIGURES_VERSION",
    "PNG_DPI",
    "bode_open_loops",
    "design_figures",
    "envelope",
    "feedforward_magnitudes",
    "new_figure",
    "overlay",
    "period_mean",
    "plain_log_ticks",
    "plain_power",
    "preload",
    "save",
    "sensitivity_magnitudes",
    "time_responses",
    "uss_fit",
]

LABELS = LATEX
COLORS = {"fo": "tab:blue", "hinf": "tab:red"}
FIGURES_VERSION = 2
"""Part of every figure's cache key (2: layout solved once, time series drawn as their envelope, plain log tick labels)."""
PNG_DPI = 150
"""Resolution of the PNGs [dots per inch]."""
DRAW_BINS = 2000
"""Bins per drawn time series (at most two points each): more than twice the widest panel's width in PNG pixels."""


def new_figure(**kwargs: Any) -> Figure:
    """A :class:`matplotlib.figure.Figure` (``kwargs`` as for it, e.g. ``figsize``, ``layout``) on the Agg canvas."""
    from matplotlib.backends.backend_agg import FigureCanvasAgg
    from matplotlib.figure import Figure

    fig = Figure(**kwargs)
    FigureCanvasAgg(fig)
    return fig


_SUPERSCRIPT = str.maketrans("0123456789-", "⁰¹²³⁴⁵⁶⁷⁸⁹⁻")
_MATH_POWER = re.compile(r"\$\\mathdefault\{(-?)(?:([0-9.]+)\\times)?([0-9.]+)\^\{(-?\d+)\}\}\$")
_MATH_NUMBER = re.compile(r"\$\\mathdefault\{(-?[0-9.e+]+)\}\$")


def preload() -> None:
    """Import what drawing needs (matplotlib, its Agg and PDF backends, the model and frequency responses) and draw
    one small figure into memory (fonts, the mathtext parser, the PDF writer's first use): the drawing process does
    this once, before it forks the helpers that inherit it (:mod:`twomass.report.figcache`)."""
    import io

    from matplotlib.backends import backend_pdf  # noqa: F401  (imported at the first PDF otherwise)

    from .. import model  # noqa: F401
    from ..design import margins  # noqa: F401

    fig = new_figure(figsize=(2.0, 1.5), layout="constrained")
    ax = fig.subplots()
    ax.loglog([1.0, 10.0], [1.0, 10.0], label=r"$\omega$")
    ax.set_title("preload")
    ax.legend()
    plain_log_ticks(ax)
    for fmt in ("png", "pdf"):
        fig.savefig(io.BytesIO(), format=fmt)


def plain_power(label: str) -> str:
    """A log-axis tick label of matplotlib's mathtext form as plain text: ``$\\mathdefault{2\\times10^{-3}}$`` -> ``2×10⁻³``.

    The same label without the mathtext parser (about 10 ms a label, parsed anew for
    every figure and file).  Labels of another form are returned unchanged.
    """
    m = _MATH_POWER.fullmatch(label)
    if m:
        sign, coeff, base, exponent = m.groups()
        return ("−" if sign else "") + (f"{coeff}×" if coeff else "") + base + exponent.translate(_SUPERSCRIPT)
    m = _MATH_NUMBER.fullmatch(label)
    return m.group(1).replace("-", "−") if m else label


@cache
def _plain_log_formatter() -> type:
    from matplotlib.ticker import LogFormatterSciNotation

    class PlainLogFormatter(LogFormatterSciNotation):
        """matplotlib's log-axis labels (which ticks, which coefficients), written by :func:`plain_power`."""

        def __call__(self, x: float, pos: int | None = None) -> str:
            return plain_power(super().__call__(x, pos))

    return PlainLogFormatter


def plain_log_ticks(ax: Any, axis: str = "both") -> None:
    """Label the log-scaled ``axis`` (``"x"``, ``"y"`` or ``"both"``) of ``ax`` with :func:`plain_power` labels (major and minor ticks)."""
    cls = _plain_log_formatter()
    for name in ("x", "y") if axis == "both" else (axis,):
        a = ax.xaxis if name == "x" else ax.yaxis
        a.set_major_formatter(cls())
        a.set_minor_formatter(cls(labelOnlyBase=False))  # as matplotlib's log scale sets them


def save(fig: Figure, out_dir: Path, stem: str) -> list[Path]:
    """Write ``stem.png`` (:data:`PNG_DPI`) and ``stem.pdf``; returns both paths.

    The layout engine runs once, by itself, and is then switched off: matplotlib would
    otherwise solve it again in each file's draw.  It is not run through a draw without
    output (``Figure.draw_without_rendering``), which would draw every artist once more
    for nothing (a sixth of a design figure's time); the PNG and the PDF are each drawn
    once, with the same layout, pixel for pixel what ``savefig`` with the layout engine on
    writes (tested).
    """
    out_dir = Path(out_dir)
    out_dir.mkdir(parents=True, exist_ok=True)
    png, pdf = out_dir / f"{stem}.png", out_dir / f"{stem}.pdf"
    fig.set_dpi(PNG_DPI)  # the layout is solved at the PNG's resolution
    engine = fig.get_layout_engine()
    if engine is not None:
        engine.execute(fig)  # the layout, solved once (what Figure.draw does first, without the draw)
        fig.set_layout_engine(None)  # frozen: the axes and titles keep their places, and no file solves it again
    atomic_write(png, lambda p: fig.savefig(p, format="png", dpi=PNG_DPI))  # whole or not at all, as every output
    atomic_write(pdf, lambda p: fig.savefig(p, format="pdf"))
    if getattr(fig.canvas, "manager", None) is not None:  # a pyplot figure: release it
        import matplotlib.pyplot as plt

        plt.close(fig)
    return [png, pdf]


def envelope(x: np.ndarray, y: np.ndarray, bins: int = DRAW_BINS) -> tuple[np.ndarray, np.ndarray]:
    """The samples of ``y(x)`` worth drawing: in each of ``bins`` runs of consecutive samples its smallest and its largest.

    A line through them has the same extent, pixel column by pixel column, as the line
    through all samples whenever ``bins`` is at least the width in pixels; a bin with a
    non-finite sample keeps its first one, so a gap stays a gap.  For drawing only.

    Parameters
    ----------
    x, y : numpy.ndarray
        The abscissa (e.g. time [s]) and the signal, of one length.
    bins : int
        How many runs of samples; series of at most ``3 * bins`` samples are returned as they are.

    Returns
    -------
    (numpy.ndarray, numpy.ndarray)
        The chosen samples of ``x`` and ``y``, in their order (always with the first and the last).
    """
    x = np.asarray(x)
    y = np.asarray(y, dtype=float)
    n = y.size
    if bins < 1 or n <= 3 * bins:
        return x, y
    width = -(-n // bins)  # samples per bin
    nb = -(-n // width)
    pad = nb * width - n
    finite = np.isfinite(y)
    lo = np.concatenate([np.where(finite, y, np.inf), np.full(pad, np.inf)]).reshape(nb, width)
    hi = np.concatenate([np.where(finite, y, -np.inf), np.full(pad, -np.inf)]).reshape(nb, width)
    bad = np.concatenate([~finite, np.zeros(pad, dtype=bool)]).reshape(nb, width)
    start = np.arange(nb) * width
    keep = np.zeros(n, dtype=bool)
    keep[[0, n - 1]] = True
    keep[start + lo.argmin(axis=1)] = True  # a bin without finite samples gives its start
    keep[start + hi.argmax(axis=1)] = True
    has_bad = bad.any(axis=1)
    keep[(start + bad.argmax(axis=1))[has_bad]] = True
    return x[keep], y[keep]


def _w() -> np.ndarray:
    return np.logspace(-2, 3, 2000)


def bode_open_loops(cfg: Config, ctrls: Mapping[str, Controller], out_dir: Path, printed: Mapping[str, object] | None = None) -> list[Path]:
    """Bode plot of ``L = C_fb G_yu exp(-tau_n s)`` for each controller (paper Fig. 'Bode plot of the open loop')."""
    from .. import model
    from ..design.margins import frequency_response

    w = _w()
    G = model.g_yu_response(cfg.plant, w)  # numpy alone: a report whose designs are stored needs no control toolbox
    tau = model.nominal_delay(cfg.plant)
    fig = new_figure(figsize=(6.4, 5.2), layout="constrained")
    ax_m, ax_p = fig.subplots(2, 1, sharex=True)
    for name, c in ctrls.items():
        L = frequency_response(c.C_fb, w, tau) * G
        ax_m.semilogx(w, 20 * np.log10(np.abs(L)), color=COLORS.get(name), label=f"$L$ with {LABELS.get(name, name)}")
        ax_p.semilogx(w, np.degrees(np.unwrap(np.angle(L))), color=COLORS.get(name))
    for name, C_fb in (printed or {}).items():
        from ..paper import PRINTED_TAU_N_S, printed_g_yu

        L = frequency_response(C_fb * printed_g_yu(), w, PRINTED_TAU_N_S)
        ax_m.semilogx(w, 20 * np.log10(np.abs(L)), "--", lw=0.8, color=COLORS.get(name), label=f"printed {LABELS.get(name, name)}")
        ax_p.semilogx(w, np.degrees(np.unwrap(np.angle(L))), "--", lw=0.8, color=COLORS.get(name))
    ax_m.axhline(0, color="k", lw=0.5)
    ax_p.axhline(-180, color="k", lw=0.5)
    ax_m.set_ylabel("magnitude [dB]")
    ax_p.set_ylabel("phase [deg]")
    ax_p.set_xlabel(r"frequency $\omega$ [rad/s]")
    ax_p.set_ylim(-720, 90)
    ax_m.legend(fontsize=8)
    ax_m.grid(True, which="both", alpha=0.3)
    ax_p.grid(True, which="both", alpha=0.3)
    ax_m.set_title(r"Open loop $L = C\,G_\mathrm{yu}\,e^{-\tau_n s}$")
    plain_log_ticks(ax_p, "x")
    return save(fig, out_dir, "bode_open_loop")


def feedforward_magnitudes(cfg: Config, ctrls: Mapping[str, Controller], out_dir: Path) -> list[Path]:
    """``|F_FO| = |C_FO + G_yu^-1 e^{j w tau_n}|`` (the feedforward issued tau_n early) and ``|F_inf| = |C_inf,1|``."""
    from .. import model
    from ..design.margins import frequency_response

    w = _w()
    tau = model.nominal_delay(cfg.plant)
    fig = new_figure(figsize=(6.4, 3.6), layout="constrained")
    ax = fig.subplots()
    for name, c in ctrls.items():
        F = frequency_response(c.C_r, w)
        if c.flatness_feedforward:
            F = F + np.exp(1j * w * tau) / model.g_yu_response(cfg.plant, w)
        ax.loglog(w, np.abs(F), color=COLORS.get(name), label=f"$F$ of {LABELS.get(name, name)}")
    ax.set_xlabel(r"frequency $\omega$ [rad/s]")
    ax.set_ylabel(r"$|F(j\omega)|$ [V/m]")
    ax.grid(True, which="both", alpha=0.3)
    ax.legend(fontsize=8)
    ax.set_title("Feedforward paths from r to u")
    plain_log_ticks(ax)
    return save(fig, out_dir, "feedforward_magnitude")


def sensitivity_magnitudes(cfg: Config, ctrls: Mapping[str, Controller], out_dir: Path) -> list[Path]:
    """``|S_yd(j w)|`` at ``tau = tau_n`` for each controller (paper Fig. 'disturbance sensitivity')."""
    from .. import model
    from ..design.margins import frequency_response

    w = _w()
    G = model.g_yu_response(cfg.plant, w)
    tau = model.nominal_delay(cfg.plant)
    fig = new_figure(figsize=(6.4, 3.6), layout="constrained")
    ax = fig.subplots()
    for name, c in ctrls.items():
        S = G / (1.0 + frequency_response(c.C_fb, w, tau) * G)  # S_yd = G_yu / (1 + C G_yu e^{-s tau})
        ax.loglog(w, np.abs(S), color=COLORS.get(name), label=f"$S_{{yd}}$ with {LABELS.get(name, name)}")
    ax.set_xlabel(r"frequency $\omega$ [rad/s]")
    ax.set_ylabel(r"$|S_\mathrm{yd}(j\omega)|$ [m/V]")
    ax.grid(True, which="both", alpha=0.3)
    ax.legend(fontsize=8)
    ax.set_title(r"Disturbance sensitivity at $\tau = \tau_n$")
    plain_log_ticks(ax)
    return save(fig, out_dir, "disturbance_sensitivity")


def design_figures(cfg: Config, ctrls: Mapping[str, Controller], out_dir: Path, printed: Mapping[str, object] | None = None) -> list[Path]:
    """All design figures; returns the files written."""
    return (bode_open_loops(cfg, ctrls, out_dir, printed) + feedforward_magnitudes(cfg, ctrls, out_dir)
            + sensitivity_magnitudes(cfg, ctrls, out_dir))


def period_mean(t_s: np.ndarray, x: np.ndarray, period_s: float | None) -> np.ndarray:
    """Centred moving mean of ``x`` over one period (the square-wave jitter's), for figures.

    The samples are held over their sample time (as the target outputs them) and
    the window is exactly ``period_s`` long, also when that is not a whole number
    of samples (450 rad/s at 0.2 ms: 69.8 samples), so the jitter averages out
    without a beat.

    Parameters
    ----------
    t_s : numpy.ndarray
        Uniform time axis [s].
    x : numpy.ndarray
        The signal (NaN where missing).
    period_s : float or None
        The averaging window; None, or shorter than two samples, returns ``x``.

    Returns
    -------
    numpy.ndarray
        Same length; where the window reaches past an end it is shifted inside
        the record; NaN stays NaN.
    """
    x = np.asarray(x, dtype=float)
    t = np.asarray(t_s, dtype=float)
    if period_s is None or t.size < 2:
        return x.copy()
    n = period_s / float(np.median(np.diff(t)))  # window in samples, fractional
    if not n >= 2 or x.size < n:
        return x.copy()
    ok = np.isfinite(x)
    grid = np.arange(x.size + 1, dtype=float)
    area = np.concatenate([[0.0], np.cumsum(np.where(ok, x, 0.0))])  # integral of the held signal, in samples
    lo = np.clip(np.arange(x.size) + 0.5 - n / 2, 0.0, x.size - n)
    out = (np.interp(lo + n, grid, area) - np.interp(lo, grid, area)) / n
    out[~ok] = np.nan
    return out


def _row_key(s: Mapping) -> str:
    """The group a series belongs to in the control-signal grid: its ``row``, else its label without the source prefix ('M. ')."""
    return str(s.get("row") or re.sub(r"^[A-Z]\.\s+", "", str(s["label"])))


def _control_signals(series: Sequence[dict], out_dir: Path, stem: str, title: str, window_s: tuple[float, float] | None,
                     jitter_period_s: float | None) -> list[Path]:
    """Control signals: one row per delay (series group), one column per panel; jitter-period means over the faint raw signal."""
    panels = sorted({s.get("panel", 0) for s in series}) or [0]
    rows = list(dict.fromkeys(_row_key(s) for s in series)) or [""]
    fig = new_figure(layout="constrained", figsize=(4.2 * len(panels) + 1.0, 1.9 * len(rows) + 1.0))
    axes = fig.subplots(len(rows), len(panels), sharex=True, sharey=True, squeeze=False)
    for s in series:
        i, j = rows.index(_row_key(s)), panels.index(s.get("panel", 0))
        ax = axes[i, j]
        t = np.asarray(s["t_s"], dtype=float)
        u = np.asarray(s["u_V"], dtype=float)
        mean = period_mean(t, u, jitter_period_s)
        m = slice(None) if window_s is None else (t >= window_s[0]) & (t <= window_s[1])
        style = s.get("style", "-")
        if jitter_period_s is not None:
            ax.plot(*envelope(t[m], u[m]), style, color=s.get("color"), lw=0.4, alpha=0.25)
        ax.plot(*envelope(t[m], mean[m]), style, color=s.get("color"), lw=1.3, label=s["label"])
        if i == 0 and "panel_title" in s:
            ax.set_title(s["panel_title"], fontsize=9)
    for i, key in enumerate(rows):
        axes[i, 0].set_ylabel(f"{key}\nu [V]" if key else "u [V]", fontsize=8)
        for ax in axes[i]:
            ax.grid(True, alpha=0.3)
            if len(ax.get_lines()) > (2 if jitter_period_s is not None else 1):
                ax.legend(fontsize=7, loc="best")
    for ax in axes[-1]:
        ax.set_xlabel("time t [s]")
    note = "" if jitter_period_s is None else f"\nbold: mean over one jitter period ({jitter_period_s * 1e3:.3g} ms); faint: as commanded"
    fig.suptitle(title + note, fontsize=10)
    return save(fig, out_dir, stem)


def time_responses(series: Sequence[dict], out_dir: Path, stem: str, title: str, signal: str = "y",
                   window_s: tuple[float, float] | None = None, jitter_period_s: float | None = None) -> list[Path]:
    """Time responses from archived runs.

    Parameters
    ----------
    series : sequence of dict
        ``t_s``, ``r_m``, ``y_m``, ``u_V``, ``label``, optional ``style`` ('-' or
        '--'), ``color``, ``panel`` (subplot index), ``panel_title`` and, for
        ``signal="u"``, ``row`` (default: the label without its 'M. ' prefix).
    out_dir : Path
        Where ``stem.png`` and ``stem.pdf`` go.
    stem, title : str
        File stem and figure title.
    signal : str
        ``"y"``: positions in mm, one panel per ``panel``, the reference dotted.
        ``"u"``: the command in V, one row per ``row`` (the delay) and one
        column per ``panel``, the moving mean over one jitter period bold over
        the faint raw command (the square-wave jitter hides it otherwise).
    window_s : (float, float), optional
        Time span shown [s].
    jitter_period_s : float, optional
        ``2 pi / jitter_freq_rad_s`` of the runs' rig [s] (signal ``"u"`` only): the
        control signal is drawn as its mean over one period, over the faint raw
        signal; None (no jitter) draws it as commanded.

    Returns
    -------
    list of Path
        The PNG and the PDF.
    """
    if signal == "u":
        return _control_signals(series, out_dir, stem, title, window_s, jitter_period_s)
    panels = sorted({s.get("panel", 0) for s in series}) or [0]
    fig = new_figure(figsize=(6.4, 2.4 + 1.8 * len(panels)), layout="constrained")
    axes = fig.subplots(len(panels), 1, sharex=True, squeeze=False)
    axes = axes[:, 0]
    drawn_ref = set()
    for s in series:
        ax = axes[panels.index(s.get("panel", 0))]
        t = np.asarray(s["t_s"])
        m = slice(None) if window_s is None else (t >= window_s[0]) & (t <= window_s[1])
        if s.get("panel", 0) not in drawn_ref and "r_m" in s:
            ax.plot(*envelope(t[m], np.asarray(s["r_m"])[m] * 1e3), "k:", lw=1.0, label="r")
            drawn_ref.add(s.get("panel", 0))
        ax.plot(*envelope(t[m], np.asarray(s["y_m"])[m] * 1e3), s.get("style", "-"), color=s.get("color"), lw=1.0, label=s["label"])
        ax.set_ylabel("position [mm]")
        ax.grid(True, alpha=0.3)
        ax.legend(fontsize=7, loc="best")
        if "panel_title" in s:
            ax.set_title(s["panel_title"], fontsize=9)
    axes[-1].set_xlabel("time t [s]")
    fig.suptitle(title, fontsize=10)
    return save(fig, out_dir, stem)


def uss_fit(points: Iterable[dict], coeffs: Sequence[float], x1_range_m: tuple[float, float], out_dir: Path,
            true_coeffs: Sequence[float] | None = None) -> list[Path]:
    """``u_ss(x1)``: data points from both initial conditions and the least-squares fit (paper Fig. u_ss)."""
    from .. import model

    pts = list(points)
    fig = new_figure(figsize=(6.4, 3.6), layout="constrained")
    ax = fig.subplots()
    for side, marker, color in (("low", "^", "tab:blue"), ("high", "v", "tab:red")):
        xs = [p["x1_m"] * 1e3 for p in pts if p["from"] == side]
        us = [p["u_ss_V"] for p in pts if p["from"] == side]
        if xs:
            ax.plot(xs, us, marker, color=color, ls="none", label=f"from x0 {'= 0' if side == 'low' else 'at top'}")
    x = np.linspace(x1_range_m[0], x1_range_m[1], 200)
    ax.plot(x * 1e3, model.u_ss(coeffs, x), "k-", label="LS fit (2nd order)")
    if true_coeffs is not None:
        ax.plot(x * 1e3, model.u_ss(true_coeffs, x), "k:", lw=0.8, label="twin's truth")
    ax.set_xlabel(r"$x_{1,\mathrm{ss}}$ [mm]")
    ax.set_ylabel(r"$u_\mathrm{ss}$ [V]")
    ax.grid(True, alpha=0.3)
    ax.legend(fontsize=8)
    ax.set_title("Steady-state input voltage compensating gravity")
    return save(fig, out_dir, "u_ss_fit")


def overlay(t_s: np.ndarray, measured: Mapping[str, np.ndarray], simulated: Mapping[str, np.ndarray], out_dir: Path,
            stem: str, title: str) -> list[Path]:
    """Measured ('M.') against re-simulated ('S.') y and u of one run."""
    fig = new_figure(figsize=(6.4, 4.8), layout="constrained")
    ax_y, ax_u = fig.subplots(2, 1, sharex=True)
    ax_y.plot(*envelope(t_s, np.asarray(measured["y_m"]) * 1e3), "-", lw=1.0, label="M. y")
    ax_y.plot(*envelope(t_s, np.asarray(simulated["y_m"]) * 1e3), "--", lw=1.0, label="S. y")
    if "r_m" in measured:
        ax_y.plot(*envelope(t_s, np.asarray(measured["r_m"]) * 1e3), "k:", lw=0.8, label="r")
    ax_u.plot(*envelope(t_s, measured["u_V"]), "-", lw=0.6, label="M. u")
    ax_u.plot(*envelope(t_s, simulated["u_V"]), "--", lw=0.6, label="S. u")
    ax_y.set_ylabel("position [mm]")
    ax_u.set_ylabel("u [V]")
    ax_u.set_xlabel("time t [s]")
    for ax in (ax_y, ax_u):
        ax.grid(True, alpha=0.3)
        ax.legend(fontsize=7)
    fig.suptitle(title, fontsize=10)
    return save(fig, out_dir, stem)
