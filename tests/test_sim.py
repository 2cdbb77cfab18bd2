"""The simulated rig: against an independent python-control loop, limits, seeds, the paper's regime."""

from __future__ import annotations

import control as ct
import numpy as np
import pytest

from twomass import model
from twomass.config import load_config
from twomass.design import build_controller
from twomass.drivers.sim import SimDriver, SimSession, twin_from_config
from twomass.experiments import disturbance_plan, open_loop_plan, tracking_plan


def _run(cfg, plan, block=10**9):
    drv = SimDriver(cfg, block_samples=block)
    drv.load(plan)
    batches = list(drv.run())
    y = np.concatenate([b.y_m for b in batches])
    u = np.concatenate([b.u_V for b in batches])
    x1 = np.concatenate([b.x1_m for b in batches])
    return y, u, x1, drv.end


def _metrics(plan, y, u):
    t = plan.t_s[: y.size]
    m = (t >= plan.eval_start_s) & (t < plan.eval_stop_s)
    e = (plan.r_m[: y.size] - y)[m]
    return np.sqrt(np.mean(e**2)) * 1e3, np.max(np.abs(e)) * 1e3, np.max(np.abs(u[m]))


def _linear_cfg(**protocol):
    """The twin made linear: k_u constant (= 1), k_m = 1, no jitter, friction or noise."""
    ud = model.gravity_feedforward(load_config().plant)
    flat = [ud, 0.0, 0.0]
    return load_config(overrides={
        "actuator": {"u_ss_coeffs": flat, "k_m": 1.0},
        "sim": {"u_ss_coeffs": flat, "k_m": 1.0, "sensor_noise_std_m": 0.0, "static_friction_N": 0.0, "coulomb_friction_N": 0.0},
        "rig": {"jitter_amplitude_V": 0.0},
        "protocol": protocol,
    })


def _reference_loop(cfg, plan):
    """An independent discrete closed loop built from python-control blocks (interconnect)."""
    Ts = plan.Ts_s
    ud = model.gravity_feedforward(cfg.plant)
    G = model.plant_ss(cfg.plant)
    Gd = ct.c2d(ct.ss(G.A, G.B, G.C, 0), Ts, "zoh")
    Gd = ct.ss(Gd.A, Gd.B, Gd.C, Gd.D, Ts, inputs="w", outputs="y", name="plant")
    c = plan.controller
    K = ct.ss(c.A, c.B, c.C, c.D, Ts, inputs=["r", "y"], outputs="uc", name="ctrl")
    nd = plan.delay_samples
    shift = ct.ss(np.eye(nd, k=-1), np.eye(nd, 1), np.eye(1, nd, nd - 1), 0, Ts, inputs="ucmd", outputs="udel", name="delay")
    cmd = ct.summing_junction(["uc", "uff"], "ucmd", dt=Ts, name="cmd")
    inp = ct.summing_junction(["udel", "d"], "w", dt=Ts, name="inp")
    loop = ct.interconnect([Gd, K, shift, cmd, inp], inplist=["r", "uff", "d"], outlist=["y", "ucmd"], dt=Ts)
    x0 = np.concatenate([np.array(plan.x0), plan.controller_x0, np.zeros(nd)])
    res = ct.forced_response(loop, T=plan.t_s, U=np.vstack([plan.r_m, plan.u_ff_V, plan.d_V]), X0=x0)
    y = res.outputs[0]
    u = ud + res.outputs[1]  # the command around the gravity compensation
    return y, u


@pytest.mark.parametrize("name", ["fo", "hinf"])
@pytest.mark.parametrize("protocol", ["tracking", "disturbance"])
def test_linear_twin_matches_python_control(name, protocol):
    cfg = _linear_cfg(tracking={"start_s": 0.5, "horizon_s": 3.0}, disturbance={"start_s": 0.5, "horizon_s": 3.0, "amplitude_V": 0.3})
    ctrl = build_controller(cfg, name)
    # a short delay keeps the reference model small; the twin's delay line is the same code at any length
    f = 0.1
    plan = tracking_plan(cfg, ctrl, f, 1, 1) if protocol == "tracking" else disturbance_plan(cfg, ctrl, f, 1, 4)
    assert plan.delay_samples == round(0.1 * model.nominal_delay(cfg.plant) / cfg.rig.Ts_s)
    y, u, _, end = _run(cfg, plan)
    assert end.status == "complete"
    y_ref, u_ref = _reference_loop(cfg, plan)
    assert np.max(np.abs(y - y_ref)) < 1e-9
    assert np.max(np.abs(u - u_ref)) < 1e-9
    assert np.ptp(y) > 1e-4  # something happened


def test_linear_twin_fo_tracks_perfectly_at_the_nominal_delay():
    cfg = _linear_cfg(tracking={"start_s": 1.0, "horizon_s": 6.0})
    plan = tracking_plan(cfg, build_controller(cfg, "fo"), 1.0, 1, 1)
    y, u, _, _ = _run(cfg, plan)
    _rms, emax, _ = _metrics(plan, y, u)
    assert emax < 5e-3  # mm: the feedforward alone carries the move


def test_block_stepping_is_bit_identical(cfg, ctrls):
    plan = disturbance_plan(cfg, ctrls["hinf"], 1.1, 1, 3)
    y1, u1, x1a, _ = _run(cfg, plan)
    y2, u2, x1b, _ = _run(cfg, plan, block=997)
    assert np.array_equal(y1, y2) and np.array_equal(u1, u2) and np.array_equal(x1a, x1b)


def test_same_seed_same_run_other_seed_other_disturbance(cfg, ctrls):
    a = disturbance_plan(cfg, ctrls["fo"], 1.0, 1, 7)
    b = disturbance_plan(cfg, ctrls["fo"], 1.0, 1, 7)
    c = disturbance_plan(cfg, ctrls["fo"], 1.0, 1, 8)
    assert np.array_equal(a.d_V, b.d_V) and not np.allclose(a.d_V, c.d_V)
    ya, ua, _, _ = _run(cfg, a)
    yb, ub, _, _ = _run(cfg, b)
    yc, _, _, _ = _run(cfg, c)
    assert np.array_equal(ya, yb) and np.array_equal(ua, ub)
    assert not np.allclose(ya, yc)


def test_disturbance_signal_band_and_peak(cfg, ctrls):
    plan = disturbance_plan(cfg, ctrls["fo"], 1.0, 1, 5)
    dp = cfg.protocol.disturbance
    k0 = int(round(dp.start_s / cfg.rig.Ts_s))
    d = plan.d_V
    assert np.all(d[:k0] == 0)
    assert np.max(np.abs(d)) == pytest.approx(dp.amplitude_V)
    spec = np.abs(np.fft.rfft(d[k0:]))
    w = 2 * np.pi * np.fft.rfftfreq(d.size - k0, cfg.rig.Ts_s)
    inband = (w >= dp.band_low_rad_s) & (w <= dp.band_high_rad_s)
    assert np.sum(spec[~inband] ** 2) < 1e-20 * np.sum(spec[inband] ** 2)


def test_end_stops_hold_under_a_saturating_disturbance():
    cfg = load_config(overrides={"rig": {"y_min_m": -1.0, "y_max_m": 1.0}})  # watchdog out of the way
    plan = disturbance_plan(cfg, build_controller(cfg, "fo"), 1.0, 1, 2, amplitude_V=4.0, check_saturation=False)
    _y, u, x1, end = _run(cfg, plan)
    assert end.status == "complete"
    assert x1.min() == cfg.rig.x1_min_m and x1.max() == cfg.rig.x1_max_m  # both stops reached, never passed
    assert u.min() >= cfg.rig.u_min_V and u.max() <= cfg.rig.u_max_V


def test_command_is_clipped_to_the_input_range():
    cfg = load_config(overrides={"rig": {"y_min_m": -1.0, "y_max_m": 1.0}})
    n = 2000
    plan = open_loop_plan(cfg, np.linspace(-5.0, 15.0, n), (0.01, 0.0, 0.01, 0.0), "identify-eigen")
    _y, u, _x1, _end = _run(cfg, plan)
    assert u.min() == cfg.rig.u_min_V and u.max() == cfg.rig.u_max_V
    inside = (plan.u_ff_V > 0) & (plan.u_ff_V < 10)
    assert u[inside] == pytest.approx(plan.u_ff_V[inside])


def test_end_stop_and_watchdog_in_open_loop(cfg):
    # full voltage open loop: the active mass runs into its upper stop, the load swings past the watchdog
    n = int(3.0 / cfg.rig.Ts_s)
    plan = open_loop_plan(cfg, np.full(n, cfg.rig.u_max_V), (0.01, 0.0, 0.01, 0.0), "identify-eigen")
    y, _u, x1, end = _run(cfg, plan)
    assert x1.max() <= cfg.rig.x1_max_m + 1e-15
    assert np.isclose(x1.max(), cfg.rig.x1_max_m)
    assert end.status == "aborted" and "watchdog" in end.reason
    assert y[-1] > cfg.rig.y_max_m and y.size < n


def test_twin_truth_comes_from_sim_sections():
    c = load_config(overrides={"sim": {"plant": {"k": 240.0}, "k_m": 1.1}})
    twin = twin_from_config(c)
    assert twin.plant.k == 240.0 and c.plant.k == 200.0 and twin.sim.k_m == 1.1


def test_friction_makes_the_actuator_stick(cfg, ctrls):
    sticky = load_config(overrides={"sim": {"static_friction_N": 2.0, "coulomb_friction_N": 1.5}})
    plan = tracking_plan(sticky, build_controller(sticky, "fo"), 1.0, 1, 1)
    y0, u0, _, _ = _run(cfg, tracking_plan(cfg, ctrls["fo"], 1.0, 1, 1))
    y1, u1, _, _ = _run(sticky, plan)
    e0 = _metrics(plan, y0, u0)[0]
    e1 = _metrics(plan, y1, u1)[0]
    assert e1 > 1.2 * e0


# --------------------------------------------------------------------- the paper's regime on the default twin
@pytest.fixture(scope="module")
def table(cfg, ctrls):
    out = {}
    for proto in ("tracking", "disturbance"):
        for name, c in ctrls.items():
            row = []
            for f in cfg.protocol.delay_factors:
                plan = tracking_plan(cfg, c, f, 1, 1) if proto == "tracking" else disturbance_plan(cfg, c, f, 1, 1)
                y, u, _, end = _run(cfg, plan)
                assert end.status == "complete"
                row.append(_metrics(plan, y, u))
            out[(proto, name)] = np.array(row)
    return out


def test_hinf_tracking_is_about_1_2_mm_and_delay_insensitive(table):
    rms = table[("tracking", "hinf")][:, 0]
    assert np.all((rms > 1.0) & (rms < 1.4))
    assert np.ptp(rms) / np.mean(rms) < 0.10


def test_fo_tracking_is_an_order_smaller_and_grows_with_the_delay(table):
    fo = table[("tracking", "fo")][:, 0]
    hinf = table[("tracking", "hinf")][:, 0]
    assert np.all(fo < 0.25 * hinf)
    assert fo[0] < fo[1] < fo[2]
    assert table[("tracking", "fo")][2, 1] > 1.5 * table[("tracking", "fo")][0, 1]  # e_max grows too


def test_disturbance_rows_are_alike(table):
    fo = table[("disturbance", "fo")][:, 0]
    hinf = table[("disturbance", "hinf")][:, 0]
    assert np.all(np.abs(fo / hinf - 1) < 0.2)
    assert np.all((fo > 1.0) & (fo < 2.5))


def test_session_reports_progress_in_blocks(cfg, ctrls):
    s = SimSession(tracking_plan(cfg, ctrls["hinf"], 1.0, 1, 1), twin_from_config(cfg))
    assert s.step(1000) == (0, 1000)
    assert s.step(500) == (1000, 1500)
    assert not s.done


@pytest.mark.slow  # measured >= 5 s on 2 cores; CI runs it
def test_kernel_runs_from_a_read_only_install(tmp_path):
    """numba's cache falls back to a user directory when the package directory is not writable."""
    import os
    import subprocess
    import sys
    from pathlib import Path

    import twomass

    from .conftest import read_only_command

    pkg = Path(twomass.__file__).parent
    script = ("from twomass.config import load_config; from twomass.design import build_controller; "
              "from twomass.experiments import tracking_plan; from twomass.drivers.sim import SimDriver; "
              "c = load_config(overrides={'protocol': {'tracking': {'horizon_s': 1.0, 'transition_s': 0.5}}}); d = SimDriver(c); "
              "d.load(tracking_plan(c, build_controller(c, 'hinf'), 1.0, 1, 1)); n = sum(len(b) for b in d.run()); "
              "print(n, d.end.status)")
    # only through a private read-only mount: never change the permissions of the installed package
    cmd = read_only_command(pkg, [sys.executable, "-c", script]) if os.geteuid() == 0 else None
    if cmd is None:
        pytest.skip("needs a private mount namespace to make the installed package read-only")
    env = {**os.environ, "HOME": str(tmp_path), "XDG_CACHE_HOME": str(tmp_path / "cache")}
    env.pop("NUMBA_CACHE_DIR", None)
    res = subprocess.run(cmd, capture_output=True, text=True, timeout=300, env=env)
    assert res.returncode == 0, res.stderr[-2000:]
    assert res.stdout.split() == ["10000", "complete"]
    assert any((tmp_path / "cache" / "twomass-numba").rglob("*.nbi"))
