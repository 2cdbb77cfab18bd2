"""Does the calibrated twin predict the rig?  The calibration workflow end to end, per emulated rig.

For one rig (a truth for the target emulator, sensor noise on), exactly what a
user does, with the default host configuration:

1. serve the rig: ``twomass --config truth.toml rig serve`` in its own process
   (:func:`twomass.drivers.rig.emulator.serve_process`), its truth ``[sim]`` / ``[sim.plant]`` unknown to the host;
2. ``twomass identify all --driver rig`` -> ``identified.toml``
   (:func:`twomass.identify.calibrate.identify_all`);
3. ``twomass --config identified.toml campaign --driver rig`` into the
   *measured* archive (the controllers redesigned for the calibrated plant);
4. ``twomass --config identified.toml campaign`` on the twin (which is the
   calibrated model) into the *predicted* archive;
5. every cell of Table 2 compared: ``rel_diff = (measured - predicted) / predicted``.

A cell passes within :data:`TOLERANCES` (e_RMS 10 %, |e_max| 15 %, |u_max| 5 %).
``twomass bench --calibration`` runs this for the test rigs :data:`RIGS` and
prints the worst cell of each.
"""

from __future__ import annotations

import time
from collections.abc import Callable, Mapping, Sequence
from pathlib import Path
from typing import Any

import numpy as np

from . import model
from .archive import Archive, open_archive
from .campaign import run_campaign
from .config import Config, dumps_toml, load_config
from .drivers import DriverSpec
from .drivers.rig.emulator import serve_process
from .engine import RunContext
from .evaluate.evaluation import evaluate_archive, metrics_table
from .experiments import PROTOCOLS
from .identify.calibrate import identify_all

__all__ = ["METRICS", "RIGS", "TOLERANCES", "compare_archives", "predict_rig", "truth_error"]

RIGS: dict[str, dict[str, Any]] = {
    "A": {"sim": {"plant": {"eta": 110.0}}},
    "B": {"sim": {"plant": {"k": 170.0, "eta": 140.0}, "k_m": 1.45}},
    "C": {"sim": {"plant": {"k": 260.0, "eta": 280.0}}},
    "D": {},
    "E": {"sim": {"plant": {"k": 190.0, "eta": 90.0}}},
    "F": {"sim": {"plant": {"k": 230.0, "eta": 120.0}, "k_m": 1.2}},
    "G": {"sim": {"plant": {"k": 210.0, "eta": 100.0}, "k_m": 1.38, "u_ss_coeffs": [4.5, -12.0, 150.0]}},
}
"""The emulated test rigs (truth files for ``twomass --config truth.toml rig serve``); D is Table 1 itself.
A, E, F and G are less damped than Table 1 (eta <= 120 kg/s): the FO design's gain must follow them."""

METRICS = ("e_rms_mm", "e_max_mm", "u_max_V")
TOLERANCES = {"e_rms_mm": 0.10, "e_max_mm": 0.15, "u_max_V": 0.05}
"""Largest ``|rel_diff|`` of a cell for the prediction to count as matching the rig."""


def _cell_means(arch: Archive, cfg: Config) -> dict[tuple[str, str, float], dict[str, Any]]:
    evaluate_archive(arch)
    m = metrics_table(arch)
    if m.empty:
        return {}
    m = m[m["protocol"].isin(PROTOCOLS) & (m["config_digest"] == cfg.digest())]
    out = {}
    for (proto, ctrl, f), g in m.groupby(["protocol", "controller", "delay_factor"]):
        key = (str(proto), str(ctrl), float(f))  # type: ignore[arg-type]  # groupby keys: the three columns' values
        out[key] = {"n": len(g), **{k: float(g[k].mean()) for k in METRICS}}
    return out


def compare_archives(measured: Archive, predicted: Archive, cfg: Config) -> list[dict[str, Any]]:
    """Every Table-2 cell of both archives (runs of ``cfg``'s digest): measured, predicted, relative difference.

    Returns one dict per (protocol, controller, delay factor, metric) with
    ``measured``, ``predicted``, ``rel_diff = (measured - predicted) / predicted``,
    ``n_measured``, ``n_predicted`` and ``ok`` (within :data:`TOLERANCES`; a cell
    missing on either side is not ok).
    """
    a, b = _cell_means(measured, cfg), _cell_means(predicted, cfg)
    cells = []
    for key in sorted(set(a) | set(b)):
        for metric in METRICS:
            ma = a.get(key, {}).get(metric)
            mb = b.get(key, {}).get(metric)
            rel = None if ma is None or mb is None or mb == 0 else (ma - mb) / mb
            cells.append({"protocol": key[0], "controller": key[1], "delay_factor": key[2], "metric": metric,
                          "measured": ma, "predicted": mb, "rel_diff": rel, "n_measured": a.get(key, {}).get("n", 0),
                          "n_predicted": b.get(key, {}).get("n", 0),
                          "ok": rel is not None and abs(rel) <= TOLERANCES[metric]})
    return cells


def truth_error(identified: Config, truth: Config) -> dict[str, float]:
    """Relative errors of the calibration against the emulator's truth: k, eta, k_m, and u_ss over the stroke."""
    tp, ip = truth.sim_plant, identified.plant
    x = np.linspace(truth.rig.x1_min_m, truth.rig.x1_max_m, 401)
    u_t = model.u_ss(truth.sim.u_ss_coeffs, x)
    return {"k": ip.k / tp.k - 1, "eta": ip.eta / tp.eta - 1, "k_m": identified.actuator.k_m / truth.sim.k_m - 1,
            "u_ss_max": float(np.max(np.abs(model.u_ss(identified.actuator.u_ss_coeffs, x) / u_t - 1)))}


def predict_rig(truth: Mapping[str, Any], root: Path, host_paths: Sequence[Path] = (), grid_mm: Sequence[float] | None = None,
                workers: int = 2, say: Callable[[str], None] | None = None) -> dict[str, Any]:
    """The calibration workflow on one emulated rig (see the module docstring).

    Parameters
    ----------
    truth : mapping
        Overrides of the emulator's configuration (``[sim]``, ``[sim.plant]``), written to ``root/truth.toml``.
    root : path
        Working directory: ``truth.toml``, ``identified.toml``, ``measured/``, ``predicted/``.
    host_paths : sequence of path
        The host's ``--config`` files before identification (default: none, the paper's model).
    grid_mm : (start, stop, step), optional
        The ``ku`` grid [mm].
    workers : int
        Processes for the twin's campaign.
    say : callable, optional
        Progress messages.
    """
    note = say or (lambda _m: None)
    root = Path(root)
    root.mkdir(parents=True, exist_ok=True)
    (root / "truth.toml").write_text(dumps_toml(dict(truth)), encoding="utf-8")
    truth_cfg = load_config([root / "truth.toml"])
    host = load_config(host_paths)
    ident = root / "identified.toml"
    measured = open_archive(root / "measured", create=True)
    predicted = open_archive(root / "predicted", create=True)
    times: dict[str, float] = {}
    with serve_process([root / "truth.toml"]) as target:
        note("identify all (rig)")
        t0 = time.perf_counter()
        rig = DriverSpec("rig", target)
        cal = identify_all(host, RunContext(measured, rig), out=ident, grid_mm=grid_mm)
        times["identify_s"] = time.perf_counter() - t0
        cfg_id = load_config([*host_paths, ident])
        note("campaign (rig)")
        t0 = time.perf_counter()
        run_campaign(cfg_id, RunContext(measured, rig))
        times["campaign_rig_s"] = time.perf_counter() - t0
    note("campaign (twin = calibrated model)")
    t0 = time.perf_counter()
    run_campaign(cfg_id, RunContext(predicted, workers=workers))
    times["campaign_twin_s"] = time.perf_counter() - t0
    cells = compare_archives(measured, predicted, cfg_id)
    worst = {}
    for metric in METRICS:
        mine = [c for c in cells if c["metric"] == metric]
        bad = max(mine, key=lambda c: float("inf") if c["rel_diff"] is None else abs(c["rel_diff"]))
        worst[metric] = bad
    return {"truth": dict(truth), "identified": str(ident), "truth_error": truth_error(cfg_id, truth_cfg),
            "validate": cal.to_dict()["validate"], "cells": cells, "worst": worst,
            "ok": bool(cells) and all(c["ok"] for c in cells), "times": times}
