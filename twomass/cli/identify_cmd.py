"""``twomass identify ku|eigen|gain|validate`` (library: :mod:`twomass.identify`)."""

from __future__ import annotations

from pathlib import Path
from typing import TYPE_CHECKING, Any

import typer

from .common import (
    ALLOW_UNSTABLE_OPT,
    ARCHIVE_OPT,
    DRIVER_OPT,
    LIVE_OPT,
    LIVE_WAIT_OPT,
    REALTIME_OPT,
    TARGET_OPT,
    Command,
    complete_controller,
    complete_run_id,
    config,
    console,
    emit_json,
    err_console,
    fmt,
    say,
)
from .common import progress as _progress

if TYPE_CHECKING:  # the engine imports the control toolbox: only when a command runs
    from collections.abc import Sequence

    from ..drivers import DriverSpec
    from ..engine import RunContext
    from ..record import RunObserver

app = typer.Typer(no_args_is_help=True)

DEFAULT_OUT = Path("twomass-identified.toml")

JSON_OPT = typer.Option(False, "--json", help="Print the result as JSON.")
PLOTS_OPT = typer.Option(None, "--plots", metavar="DIR", help="Write the figure (PNG and PDF) into this directory.")
GRID_OPT = typer.Option(None, "--grid", metavar="START:STOP:STEP", help="ku reference grid in mm (default [identify] ku_grid_mm).")
WORKERS_OPT = typer.Option(1, "--workers", metavar="N", help="Parallel processes for the ku runs (driver sim).")
CONTROLLER_OPT = typer.Option("fo", "--controller", metavar="NAME", help="Controller with integral action: fo or hinf.",
                              autocompletion=complete_controller)


def _spec(driver: str, target: str | None, realtime: bool) -> DriverSpec:
    """The driver (an unknown one, or rig without --target, is refused before anything runs)."""
    from ..drivers import DriverSpec

    return DriverSpec(driver, target, realtime)


def _context(spec: DriverSpec, archive: Path | None, observers: Sequence[RunObserver], out: Path | None,
             plots: Path | None, workers: int = 1, allow_unstable: bool = False, controller: str | None = None) -> RunContext:
    """Where and how the runs go; the controller and the output paths are checked before the archive is created."""
    from ..archive import open_archive
    from ..engine import RunContext
    from ..names import check_controller
    from ..outputs import check_out_dir, check_out_file

    if controller is not None:
        check_controller(controller)

    if plots is not None:
        check_out_dir(plots, "--plots")
    if out is not None:
        check_out_file(out, "--out")
    spec.preflight(config())  # an unreachable target ends here too
    return RunContext(open_archive(archive, create=True), spec, workers, observers, allow_unstable)


def _live(address: str | None, wait_s: float | None) -> Any:
    """The live view of ``--live`` and ``--live-wait`` (a context manager giving the observers; none without it)."""
    from ..live import live_observers

    return live_observers(address, lambda line: say(line, err=True), wait_s, err_console().is_terminal)


@app.command("ku", cls=Command)
def ku(
    grid: str | None = GRID_OPT,
    driver: str = DRIVER_OPT,
    target: str | None = TARGET_OPT,
    archive: Path | None = ARCHIVE_OPT,
    out: Path = typer.Option(DEFAULT_OUT, "--out", metavar="FILE", help="Identified-parameters TOML to write ([actuator] u_ss_coeffs; other keys kept)."),
    plots: Path | None = PLOTS_OPT,
    controller: str = CONTROLLER_OPT,
    workers: int = WORKERS_OPT,
    live: str | None = LIVE_OPT,
    live_wait: float | None = LIVE_WAIT_OPT,
    realtime: bool = REALTIME_OPT,
    allow_unstable: bool = ALLOW_UNSTABLE_OPT,
    as_json: bool = JSON_OPT,
) -> None:
    """Closed-loop steady states on a grid from both ends of the stroke; least-squares u_ss(x1), k_u, mean(k_u^-1).

    One archived run (protocol identify-ku) per grid point and side."""
    from ..identify.ku import grid_points, identify_ku, parse_grid

    cfg = config()
    grid_mm = parse_grid(grid) if grid is not None else None
    pts = grid_points(cfg, grid_mm)
    spec = _spec(driver, target, realtime)
    with _live(live, live_wait) as observers, _progress(not as_json, unit="runs") as bar:
        ctx = _context(spec, archive, observers, out, plots, workers, allow_unstable, controller)
        task = bar.add_task("identify ku runs", total=2 * len(pts))
        res = identify_ku(cfg, ctx, grid_mm=grid_mm, out=out, plots=plots, controller=controller,
                          on_run=lambda rec: bar.advance(task))
    d = res.to_dict()
    if as_json:
        emit_json(d)
    else:
        _print_ku(d)
    if d["unsettled"]:
        say(f"warning: {len(d['unsettled'])} run(s) did not settle within identify.settle_max_s and "
            f"were left out of the fit: " + ", ".join(p["run_id"] for p in d["unsettled"]), err=True)


def _print_ku(d: dict[str, Any]) -> None:
    """The steady states (table), the fit and the files of ``identify ku``."""
    from rich.table import Table

    con = console()
    t = Table(title=f"steady states ({d['driver']}, {d['controller']})", title_justify="left")
    for col in ("from", "r (mm)", "x1,ss = y_ss (mm)", "u_ss (V)", "residual (mV)", "settled at (s)"):
        t.add_column(col, justify="right")
    for p in d["points"]:
        t.add_row(p["from"], f"{p['r_m'] * 1e3:.3f}", f"{p['x1_m'] * 1e3:.4f}", f"{p['u_ss_V']:.5f}",
                  f"{p['residual_V'] * 1e3:.3f}", f"{p['t_settle_s']:.2f}")
    con.print(t)
    c, ci = d["u_ss_coeffs"], d["u_ss_ci95"]
    say("u_ss(x1) = c0 + c1 x1 + c2 x1²  (x1 in m, V):")
    for i in range(3):
        say(f"  c{i} = {c[i]:.6g}   95 % CI [{fmt(ci[i][0], 6)}, {fmt(ci[i][1], 6)}]")
    say(f"residual RMS {d['residual_rms_V'] * 1e3:.3f} mV over {len(d['points'])} points; "
              f"mean(k_u⁻¹) = {d['ku_inv_mean']:.5f}; pre-compensation u_bias = {d['precompensation']['u_bias_V']:.4f} V, "
              f"u_gain = {d['precompensation']['u_gain']:.5f}")
    if "twin_u_ss_coeffs" in d:
        say(f"twin's truth {d['twin_u_ss_coeffs']}: max relative error over the stroke {d['twin_max_rel_error'] * 100:.3f} %")
    _files(d)


def _files(d: dict[str, Any]) -> None:
    """The identified-parameters file and the figures a command wrote."""
    if d.get("out"):
        say(f"wrote {d['out']}  (use: twomass --config {d['out']} design|run ...)")
    for f in d.get("figures", []):
        say(f"figure {f}")


@app.command("eigen", cls=Command)
def eigen(
    driver: str = DRIVER_OPT,
    target: str | None = TARGET_OPT,
    archive: Path | None = ARCHIVE_OPT,
    out: Path = typer.Option(DEFAULT_OUT, "--out", metavar="FILE", help="Identified-parameters TOML to write ([plant] k, eta; other keys kept)."),
    plots: Path | None = PLOTS_OPT,
    live: str | None = LIVE_OPT,
    live_wait: float | None = LIVE_WAIT_OPT,
    realtime: bool = REALTIME_OPT,
    as_json: bool = JSON_OPT,
) -> None:
    """Open-loop symmetric doublet at mid-stroke; fit omega0 and the damping, and calibrate k and eta (m, M held).

    Identify k_u first and pass it with --config: the doublet holds the load with the identified u_ss."""
    from ..identify.eigen import identify_eigen

    cfg = config()
    spec = _spec(driver, target, realtime)
    with _live(live, live_wait) as observers:
        d = identify_eigen(cfg, _context(spec, archive, observers, out, plots), plots=plots, out=out).to_dict()
    if as_json:
        emit_json(d)
        return
    say(f"run {d['run_id']} ({d['driver']}), fit over t = {d['window_s'][0]:.3f} .. {d['window_s'][1]:.3f} s")
    say(f"ω0 = Im(p) = {d['omega0_rad_s']:.4f} ± {d['omega0_std_rad_s']:.2g} rad/s   (model {d['model_omega0_rad_s']:.4f}, "
              f"{d['omega0_vs_model_pct']:+.2f} %)")
    say(f"ζ = {d['zeta']:.5f} ± {d['zeta_std']:.2g}   σ = {d['sigma_1_s']:.4f} 1/s   (model ζ0 {d['model_zeta']:.5f}, "
              f"σ {d['model_sigma_1_s']:.4f}; {d['zeta_vs_model_pct']:+.1f} %)   |p| = {d['omega_n_rad_s']:.4f} rad/s")
    if "twin_omega0_rad_s" in d:
        say(f"twin's truth: ω0 = {d['twin_omega0_rad_s']:.4f} rad/s, ζ = {d['twin_zeta']:.5f}")
    say(f"fit: NRMSE {d['nrmse_pct']:.3f} % (fit {d['fit_pct']:.2f} %), residual RMS {d['residual_rms_m'] * 1e6:.2f} µm")
    if d.get("plant"):
        _print_plant(d["plant"], d.get("twin_plant"))
    _files(d)


def _print_plant(p: dict[str, Any], twin: dict[str, Any] | None) -> None:
    """The calibrated plant of ``identify eigen``."""
    say(f"calibrated plant (output error over the record, NRMSE {p['nrmse_pct']:.3f} %): "
              f"k = {p['k_N_m']:.4f} ± {p['k_std_N_m']:.2g} N/m, η = {p['eta_kg_s']:.4f} ± {p['eta_std_kg_s']:.2g} kg/s "
              f"-> ω0 = {p['omega0_rad_s']:.4f} rad/s, ζ = {p['zeta']:.5f}")
    say("  held: " + ", ".join(f"{k} = {v:g}" for k, v in p["held"].items())
         + f"; open-loop k_m = {p['k_m_open_loop']:.4f} (cross-check; identify gain fits k_m)")
    if twin:
        say(f"  twin's truth: k = {twin['k']:g} N/m, η = {twin['eta']:g} kg/s")


@app.command("gain", cls=Command)
def gain(
    driver: str = DRIVER_OPT,
    target: str | None = TARGET_OPT,
    archive: Path | None = ARCHIVE_OPT,
    out: Path = typer.Option(DEFAULT_OUT, "--out", metavar="FILE", help="Identified-parameters TOML to write ([actuator] k_m; other keys kept)."),
    plots: Path | None = PLOTS_OPT,
    controller: str = CONTROLLER_OPT,
    live: str | None = LIVE_OPT,
    live_wait: float | None = LIVE_WAIT_OPT,
    realtime: bool = REALTIME_OPT,
    allow_unstable: bool = ALLOW_UNSTABLE_OPT,
    as_json: bool = JSON_OPT,
) -> None:
    """Closed-loop step; least-squares k_m against the model re-simulated with the same plan.

    Identify k_u first and pass it with --config: k_m absorbs any mismatch of the loop's low-frequency gain."""
    from ..identify.gain import identify_gain

    cfg = config()
    spec = _spec(driver, target, realtime)
    with _live(live, live_wait) as observers:
        ctx = _context(spec, archive, observers, out, plots, allow_unstable=allow_unstable, controller=controller)
        d = identify_gain(cfg, ctx, out=out, plots=plots, controller=controller).to_dict()
    if as_json:
        emit_json(d)
        return
    say(f"run {d['run_id']} ({d['driver']}, {d['controller']})")
    say(f"k_m = {d['k_m']:.5f} ± {d['k_m_std']:.2g}   (model {d['model_k_m']:g})   NRMSE(y) {d['nrmse_y_pct']:.3f} %")
    if "twin_k_m" in d:
        say(f"twin's truth: k_m = {d['twin_k_m']:g} (low-frequency equivalent on the model: {d['twin_k_m_equivalent']:.5f})")
    _files(d)


@app.command("all", cls=Command)
def all_(
    grid: str | None = GRID_OPT,
    driver: str = DRIVER_OPT,
    target: str | None = TARGET_OPT,
    archive: Path | None = ARCHIVE_OPT,
    out: Path = typer.Option(DEFAULT_OUT, "--out", metavar="FILE", help="Identified-parameters TOML: [actuator] u_ss_coeffs, k_m and [plant] k, eta."),
    plots: Path | None = PLOTS_OPT,
    controller: str = CONTROLLER_OPT,
    workers: int = WORKERS_OPT,
    live: str | None = LIVE_OPT,
    live_wait: float | None = LIVE_WAIT_OPT,
    realtime: bool = REALTIME_OPT,
    allow_unstable: bool = ALLOW_UNSTABLE_OPT,
    as_json: bool = JSON_OPT,
) -> None:
    """Calibrate the model: ku -> eigen -> gain -> validate, each stage on the model the previous ones calibrated.

    Writes one identified-parameters file (only if every stage can be trusted); then
    `twomass --config FILE design|campaign` designs for, and predicts, the calibrated rig."""
    from ..identify.calibrate import identify_all
    from ..identify.ku import grid_points, parse_grid

    cfg = config()
    grid_mm = parse_grid(grid) if grid is not None else None
    n_ku = 2 * len(grid_points(cfg, grid_mm))
    spec = _spec(driver, target, realtime)
    with _live(live, live_wait) as observers, _progress(not as_json, unit="runs") as bar:
        ctx = _context(spec, archive, observers, out, plots, workers, allow_unstable, controller)
        task = bar.add_task("identify all: ku", total=n_ku + 3)
        res = identify_all(cfg, ctx, out=out, plots=plots, controller=controller, grid_mm=grid_mm,
                           on_run=lambda rec: bar.advance(task),
                           on_stage=lambda name: bar.update(task, description=f"identify all: {name}"))
    d = res.to_dict()
    if as_json:
        emit_json(d)
        return
    p = d["plant"]
    c = d["u_ss_coeffs"]
    say(f"identified on driver {d['driver']} ({len(d['runs'])} archived runs):")
    say(f"  u_ss(x1) = {c[0]:.6g} + {c[1]:.6g} x1 + {c[2]:.6g} x1²  V   ({len(d['stages']['ku']['points'])} steady states)")
    say(f"  k   = {p['k']:.5g} ± {d['std']['k']:.2g} N/m     η = {p['eta']:.5g} ± {d['std']['eta']:.2g} kg/s   (fitted)")
    say(f"  k_m = {d['k_m']:.5g} ± {d['std']['k_m']:.2g}   (closed-loop step; open-loop cross-check {d['k_m_open_loop']:.5g})")
    say("  held: " + ", ".join(f"{k} = {v:g}" for k, v in d["held"].items()))
    say(f"  -> ω0 = {d['omega0_rad_s']:.5g} rad/s, ζ = {d['zeta']:.4g}, τn = {d['tau_n_s']:.5g} s")
    v = d["validate"]
    say(f"validation run {v['run_id']}: NRMSE y {v['nrmse_y_pct']:.3f} %, u {v['nrmse_u_pct']:.3f} %")
    _files(d)


@app.command("validate", cls=Command)
def validate(
    run_id: str = typer.Argument(..., metavar="RUN_ID", help="An archived run.", autocompletion=complete_run_id),
    archive: Path | None = ARCHIVE_OPT,
    plots: Path | None = PLOTS_OPT,
    as_json: bool = JSON_OPT,
) -> None:
    """Re-simulate an archived run on the model ([plant], [actuator] of --config); NRMSE of y and u, overlay figure."""
    from ..archive import check_run_id
    from ..identify.validate import validate_run

    check_run_id(run_id)
    d = validate_run(config(), run_id, archive, plots).to_dict()
    if as_json:
        emit_json(d)
        return
    say(f"run {d['run_id']} ({d['protocol']}, {d['controller']}, {d['n_samples']} samples) against the model:")
    say(f"  y: NRMSE {d['nrmse_y_pct']:.3f} % (fit {d['fit_y_pct']:.2f} %), RMS error {d['rms_error_y_m'] * 1e3:.4f} mm")
    say(f"  u: NRMSE {d['nrmse_u_pct']:.3f} % (fit {d['fit_u_pct']:.2f} %), RMS error {d['rms_error_u_V']:.4f} V")
    _files(d)
