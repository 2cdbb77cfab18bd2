"""``twomass design``: both controllers from their ingredients, beside the paper's."""

from __future__ import annotations

from pathlib import Path
from typing import Any

import typer

from .common import Command, complete_controller, config, console, emit_json, fmt, say

ROWS = [
    ("order", "order", "{:d}"),
    ("crossover_rad_s", "crossover ωc [rad/s]", "{:.3f}"),
    ("phase_margin_deg", "phase margin PM [°]", "{:.2f}"),
    ("gain_margin", "gain margin GM [-]", "{:.3f}"),
    ("delay_margin_s", "delay margin DM [s]", "{:.4f}"),
    ("syd_hinf_norm", "‖S_yd‖∞ [m/V]", "{:.4f}"),
    ("syd_peak_rad_s", "‖S_yd‖∞ at ω [rad/s]", "{:.3f}"),
]
"""(key in the design result, row header with its unit, format) of the terminal table."""


def register(app: typer.Typer) -> None:
    """Add ``design`` to ``app``."""

    @app.command("design", cls=Command)
    def design(
        controller: str = typer.Option("all", "--controller", metavar="NAME", help="fo, hinf or all.", autocompletion=complete_controller),
        out: Path = typer.Option(Path("twomass-design"), "--out", metavar="DIR", help="Directory for the controller files (JSON and .mat)."),
        plots: Path | None = typer.Option(None, "--plots", metavar="DIR", help="Write the design figures (PNG and PDF) here."),
        as_json: bool = typer.Option(False, "--json", help="Print the result as JSON."),
    ) -> None:
        """Design C_FO and C_inf, analyse them with the exact delay, save them."""
        from ..design import CONTROLLERS, build_controller, design_stage
        from ..names import check_controller
        from ..outputs import check_out_dir

        cfg = config()
        check_controller(controller, also=("all",))
        names = list(CONTROLLERS) if controller == "all" else [controller]
        check_out_dir(out, "--out")  # checked, not created: a design that fails writes nothing
        if plots is not None:
            check_out_dir(plots, "--plots")
        result = design_stage(cfg, names, out_dir=out)
        if "fo" in names:  # the protocol's flatness feedforward too: with the design, the design store holds all a campaign needs
            from ..experiments.protocols import tracking_signals

            tracking_signals(cfg, feedforward=True)
        if plots is not None:
            from ..paper import printed_c_fo, printed_c_inf
            from ..report.figures import design_figures

            ctrls = {n: build_controller(cfg, n) for n in names}
            printed = {"fo": printed_c_fo(), "hinf": -printed_c_inf()[1]}
            files = design_figures(cfg, ctrls, plots, {n: printed[n] for n in names})
            result["figures"] = [str(p) for p in files]
        if as_json:
            emit_json(result)
            return
        _print(result)


def _cell(d: dict[str, Any], key: str, form: str) -> str:
    """One value of the table, ``-`` where there is none."""
    v = d.get(key)
    return "-" if v is None else (form.format(v) if isinstance(v, (int, float)) else fmt(v))


RULES = {"crossover": "solved for the crossover ωc = {wc:.4g} rad/s ([design.fo] crossover_rad_s)",
         "hinf_crossover": "solved for C_inf's crossover ωc = {wc:.4g} rad/s ([design.fo] crossover_rad_s = \"hinf\")",
         "literal": "as given ([design.fo] kpil_gain)"}
"""How ``design`` says which rule set K_PIL's gain (:data:`twomass.design.fo.GAIN_RULES`)."""


def _tuning_lines(c: dict[str, Any]) -> list[str]:
    """The K_PIL gain and its rule (C_FO), then the verdict on the specification."""
    lines = []
    if "kpil_gain" in c:
        rule = RULES[c["gain_rule"]].format(wc=c.get("target_crossover_rad_s") or float("nan"))
        lines.append(f"K_PIL gain {c['kpil_gain']:.5g} V/m, {rule}")
    spec = c["spec"]
    delays = ", ".join(spec["stability"])
    gm = f", GM ≥ {spec['min_gain_margin']:g}" if spec.get("min_gain_margin") is not None else ""
    head = f"specification (PM ≥ {spec['min_phase_margin_deg']:g}°{gm}, stable at {delays} τn):"
    lines.append(f"{head} met" if spec["ok"] else f"{head} VIOLATED: " + "; ".join(spec["violations"]))
    return lines


def _print(result: dict[str, Any]) -> None:
    """The plant, then per controller a table of paper / printed / designed values with their units."""
    from rich.table import Table

    con = console()
    p = result["plant"]
    say(f"plant: ω0 = {p['omega0_rad_s']:.4f} rad/s, ζ0 = {p['zeta0']:.4f}, τn = {p['tau_n_s']:.4f} s, "
        f"u_d = {p['u_d_V']:.3f} V, Padé-1 zero {p['pade1_zero_rad_s']:.3f} rad/s")
    for name, c in result["controllers"].items():
        t = Table(title=f"{c['label']}  ({name})", title_justify="left")
        t.add_column("quantity [unit]")
        t.add_column("paper", justify="right")
        t.add_column("printed controller", justify="right")
        t.add_column("designed here", justify="right")
        for key, label, form in ROWS:
            t.add_row(label, _cell(c["paper"], key, form), _cell(c["printed"], key, form), _cell(c, key, form))
        con.print(t)
        for line in _tuning_lines(c):
            say(f"  {line}")
        if c.get("file"):
            say(f"  saved {c['file']} and {c['mat_file']}")
    for f in result.get("figures", []):
        say(f"  figure {f}")
