"""``twomass bench``: print the benchmark numbers."""

from __future__ import annotations

from typing import Any

import typer

from .common import Command, config, emit_json, err_console, say

LABELS = [
    ("kernel_ns_per_step", "stepping kernel (numba)", "ns/step"),
    ("c_reference_ns_per_step", "same loop in plain C (-O2)", "ns/step"),
    ("kernel_vs_c", "kernel / C", "x"),
    ("run_end_to_end_s", "one 21 s run end to end (plan, sim, MCAP + parquet + index row)", "s"),
    ("run_bytes_per_sample", "  its files (MCAP + parquet) per sample", "B"),
    ("archive_write_s", "archiving one run (MCAP + parquet)", "s"),
    ("samples_read_s", "reading its samples back", "s"),
    ("live_overhead", "--live: unpaced run with one Foxglove client / without - 1", ""),
    ("campaign_cold_s", "twomass campaign, cold process (36 runs, evaluation, report)", "s"),
    ("bytes_per_sample", "  its runs' files (MCAP + parquet) per sample", "B"),
    ("campaign_s", "36-run campaign in the library (2 processes)", "s"),
    ("campaign_report_s", "report of that campaign", "s"),
    ("list_1000_s", "archive list over 1000 runs (library)", "s"),
    ("list_1000_cli_s", "twomass archive list over 1000 runs (process)", "s"),
    ("report_1000_s", "report over 1000 runs (library, figures in memory)", "s"),
    ("report_1000_cli_s", "twomass report over 1000 runs, new directory (figure store warm)", "s"),
    ("report_1000_cold_s", "  the same with an empty figure store (first report of a configuration)", "s"),
    ("reps_100_runs_per_s", "twomass run --reps 100 (process): runs archived per second", "runs/s"),
    ("reps_100_peak_rss_MB", "  its peak memory (largest process)", "MB"),
    ("reps_10_peak_rss_MB", "  the same with --reps 10", "MB"),
    ("first_run_latency_900_plans_s", "twomass run --reps 300 (900 plans): until the first run is archived", "s"),
    ("rig_stream_samples_per_s", "rig link: host receives (emulator not paced)", "samples/s"),
    ("rig_run_s", "rig link: one 20 s run, START to DONE (not paced)", "s"),
    ("rig_realtime_deadline_misses", "rig serve --realtime: deadline misses in a 20 s run", ""),
    ("rig_realtime_blocks", "  out of blocks", ""),
    ("rig_realtime_max_lateness_s", "  largest lateness of a block", "s"),
    ("rig_host_busy_fraction", "  host busy fraction while streaming", ""),
    ("emulator_lateness_p99_us", "  block lateness, 99th percentile", "us"),
    ("emulator_lateness_max_us", "  block lateness, largest", "us"),
    ("emulator_stream_samples_per_s", "rig serve as a process: host receives (not paced)", "samples/s"),
    ("c_target_stream_samples_per_s", "C target: host receives (not paced)", "samples/s"),
    ("c_target_lateness_p99_us", "C target --realtime, 21 s run: sample lateness, p99", "us"),
    ("c_target_lateness_max_us", "  sample lateness, largest", "us"),
    ("c_target_late_samples", "  samples later than Ts/2", ""),
    ("c_target_deadline_misses", "  samples later than Ts (deadline misses)", ""),
    ("c_target_lateness_count", "  out of samples", ""),
    ("peak_rss_MB", "peak memory", "MB"),
]


def register(app: typer.Typer) -> None:
    """Add ``bench`` to ``app``."""

    @app.command("bench", cls=Command)
    def bench(quick: bool = typer.Option(False, "--quick", help="Skip the campaign and the 1000-run archive."),
              calibration: bool = typer.Option(False, "--calibration", help="Instead: the calibration workflow on the "
                                               "emulated test rigs A-G; print the worst Table-2 cell per rig."),
              rig: list[str] = typer.Option([], "--rig", metavar="NAME", help="With --calibration: only these rigs (A..G, twomass.prediction.RIGS)."),
              as_json: bool = typer.Option(False, "--json", help="Print the result as JSON.")) -> None:
        """Measure the kernel, one run, the campaign, the archive and peak memory (or, with --calibration,
        how well the calibrated twin predicts each emulated rig)."""
        from ..bench import run_bench

        err = err_console()
        if calibration:
            _calibration(rig, as_json, err)
            return
        res = run_bench(config(), quick=quick, progress=(None if as_json else lambda m: err.print(f"bench: {m} ...")))
        if as_json:
            emit_json(res)
            return
        for key, label, unit in LABELS:
            if key in res and res[key] is not None:
                v = res[key]
                say(f"{label:<58} {v:>12.4g} {unit}")
        if res.get("c_target_scheduling"):
            say(f"{'  C target scheduling':<58} {res['c_target_scheduling']} (network thread {res.get('c_target_network_scheduling')})")
        for key in (k for k in res if k.endswith("_error")):  # a step that failed: said, not a number
            say(f"{key.removesuffix('_error').replace('_', ' ')}: not measured ({res[key]})")


def _calibration(rigs: list[str], as_json: bool, err: Any) -> None:
    """``bench --calibration``: per emulated rig, the worst cell of Table 2; progress through ``err``."""
    from ..bench import calibration_bench
    from ..prediction import TOLERANCES

    res = calibration_bench(rigs or None, progress=(None if as_json else lambda m: err.print(f"bench: {m} ...")))
    if as_json:
        emit_json(res)
        return
    tol = ", ".join(f"{k} {v:.0%}" for k, v in TOLERANCES.items())
    say(f"calibrated twin vs emulated rig, worst cell of Table 2 per metric (tolerances: {tol})")
    for name, r in res["rigs"].items():
        if "error" in r:
            say(f"rig {name} {r['truth']}: refused: {r['error']}")
            continue
        e = r["truth_error"]
        say(f"rig {name} {r['truth']}: k {e['k']:+.3%}, eta {e['eta']:+.3%}, k_m {e['k_m']:+.3%}, "
            f"u_ss max {e['u_ss_max']:.3%}; validation NRMSE y {r['validate']['nrmse_y_pct']:.3f} %")
        for metric, c in r["worst"].items():
            rel = "missing" if c["rel_diff"] is None else f"{c['rel_diff']:+.2%}"
            say(f"   worst {metric:<9} {c['protocol']:<11} {c['controller']:<4} {c['delay_factor']:g} tau_n: "
                f"rig {c['measured']!s:.6} twin {c['predicted']!s:.6} ({rel}) {'ok' if c['ok'] else 'OUT'}")
        say(f"   {'all cells within tolerance' if r['ok'] else 'NOT all cells within tolerance'}")
