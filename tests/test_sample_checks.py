"""Issue 14, items 5 and 6: a non-finite command or measurement ends a run (kernel, sim, emulator); the host and
``archive import`` refuse samples outside the plan's limits.

Every emulator binds 127.0.0.1 on an ephemeral port and is stopped by its test.
"""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest

from twomass.archive import open_archive
from twomass.config import load_config
from twomass.design.controller import DiscreteController
from twomass.drivers.base import SampleBatch, check_batch
from twomass.drivers.rig import RigDriver, start_emulator
from twomass.drivers.rig import emulator as emulator_mod
from twomass.drivers.sim import SimDriver, SimSession
from twomass.engine import execute
from twomass.errors import RunAborted
from twomass.experiments import tracking_plan

from .conftest import assert_one_line_error, merge, short_protocol

SHORT = merge(short_protocol(1.0), {"link": {"reply_timeout_s": 0.5}})
K_BAD = 1500


@pytest.fixture(scope="module")
def short_cfg():
    return load_config(overrides=SHORT)


@pytest.fixture(scope="module")
def plan(short_cfg, ctrls):
    return tracking_plan(short_cfg, ctrls["fo"], 1.0, 1, 1)


def _nan_ff_plan(plan):
    """The plan with a NaN feedforward from sample :data:`K_BAD` on (numerics that blew up)."""
    uff = np.array(plan.u_ff_V, dtype=float)
    uff[K_BAD:] = np.nan
    return dataclasses.replace(plan, u_ff_V=uff)


def _extreme_plan(plan):
    """The plan with a finite but wildly unstable controller: its state grows by 1e6 per sample until it overflows."""
    ctrl = DiscreteController("fo", plan.Ts_s, np.array([[1e6]]), np.array([[0.0, 1.0]]), np.array([[1.0]]), np.zeros((1, 2)))
    return dataclasses.replace(plan, controller=ctrl, controller_x0=np.array([1.0]))


def _assert_diverged(arch, plan, k_max):
    row = arch.runs().iloc[-1]
    assert row["status"] == "aborted" and row["reason"].startswith("diverged: non-finite"), row["reason"]
    assert 0 < row["samples"] <= k_max < plan.n_samples
    df = arch.samples(row["run_id"])
    assert len(df) == row["samples"]
    u = df["u_V"].to_numpy()
    assert np.isfinite(u[:-1]).all() and not np.isfinite(u[-1])  # recorded up to the bad sample, never applied
    return row


# --------------------------------------------------------------------------
# (5) the kernel: a non-finite command or measurement is a fault


def test_kernel_nan_feedforward_ends_the_run_diverged(short_cfg, plan):
    s = SimSession(_nan_ff_plan(plan), SimDriver(short_cfg).twin)
    s.step(plan.n_samples)
    assert s.status == "aborted" and s.k == K_BAD + 1
    assert s.reason.startswith(f"diverged: non-finite command or measurement at sample {K_BAD} ")
    assert np.isfinite(s.u[:K_BAD]).all() and np.isnan(s.u[K_BAD])


def test_sim_nan_run_is_archived_aborted_not_complete(tmp_path, short_cfg, plan):
    arch = open_archive(tmp_path / "a", create=True)
    with pytest.raises(RunAborted, match="diverged"):
        execute(_nan_ff_plan(plan), SimDriver(short_cfg), arch, short_cfg)
    row = _assert_diverged(arch, plan, K_BAD + 1)
    assert row["samples"] == K_BAD + 1


def test_sim_extreme_controller_diverges(tmp_path, short_cfg, plan):
    arch = open_archive(tmp_path / "a", create=True)
    with pytest.raises(RunAborted, match="diverged"):
        execute(_extreme_plan(plan), SimDriver(short_cfg), arch, short_cfg)
    _assert_diverged(arch, plan, 200)


def test_emulator_extreme_controller_in_a_load_diverges(tmp_path, short_cfg, plan):
    arch = open_archive(tmp_path / "a", create=True)
    with start_emulator(short_cfg) as emu:
        with pytest.raises(RunAborted, match="diverged"):
            execute(_extreme_plan(plan), RigDriver(short_cfg, emu.target), arch, short_cfg)
        assert emu.wait_idle()
        rec = emu.runs[-1]
        assert rec.status == "aborted" and rec.cause == "target_fault" and rec.reason.startswith("diverged")
        assert rec.safe_output and emu.emulator.output_V == short_cfg.rig.safe_output_V
    _assert_diverged(arch, plan, 200)


# --------------------------------------------------------------------------
# (6) the host refuses what breaks the plan's limits


def test_check_batch(plan):
    n = 5
    good = SampleBatch(k0=10, y_m=np.zeros(n), u_V=np.full(n, 5.0), x1_m=np.full(n, np.nan))
    assert check_batch(plan, good) is None
    lim = plan.limits
    edge = SampleBatch(k0=0, y_m=np.array([lim.y_min_m, lim.y_max_m]), u_V=np.array([lim.u_min_V, lim.u_max_V]), x1_m=np.zeros(2))
    assert check_batch(plan, edge) is None
    for u, y, words in [(50.0, 0.0, "u = 50 V at sample 12 is outside"), (np.nan, 0.0, "u = nan V at sample 12 is not finite"),
                        (5.0, np.inf, "y = inf m at sample 12 is not finite"), (5.0, 0.5, "y = 0.5 m at sample 12 is outside")]:
        uu, yy = good.u_V.copy(), good.y_m.copy()
        uu[2], yy[2] = u, y
        assert (check_batch(plan, SampleBatch(k0=10, y_m=yy, u_V=uu, x1_m=good.x1_m)) or "").startswith(words)


class _LyingSession(SimSession):
    """A target that reports a command it cannot have applied (``BAD``) at sample :data:`K_BAD` and runs on."""

    BAD = 50.0

    def step(self, n: int) -> tuple[int, int]:
        k0, k1 = super().step(n)
        if k0 <= K_BAD < k1:
            self.u[K_BAD] = self.BAD
        return k0, k1


@pytest.mark.parametrize("bad", [50.0, np.nan])
def test_host_aborts_a_target_that_reports_bad_u(tmp_path, short_cfg, plan, monkeypatch, bad):
    monkeypatch.setattr(_LyingSession, "BAD", bad)
    monkeypatch.setattr(emulator_mod, "SimSession", _LyingSession)
    arch = open_archive(tmp_path / "a", create=True)
    with start_emulator(short_cfg) as emu:
        with pytest.raises(RunAborted, match="which the plan's limits forbid") as ei:
            execute(plan, RigDriver(short_cfg, emu.target), arch, short_cfg)
        assert f"u = {bad:g} V at sample {K_BAD}" in str(ei.value)
        assert emu.wait_idle()
        assert emu.runs[-1].safe_output and emu.emulator.output_V == short_cfg.rig.safe_output_V
    row = arch.runs().iloc[-1]
    assert row["status"] == "aborted" and f"u = {bad:g} V at sample {K_BAD}" in row["reason"]
    assert K_BAD < row["samples"] < plan.n_samples


def test_host_accepts_the_targets_own_watchdog_trip(tmp_path, cfg):
    # the target's stroke watchdog records one sample outside the stroke and ends the run: its reason is kept
    from twomass.experiments import open_loop_plan

    n = int(3.0 / cfg.rig.Ts_s)
    plan = open_loop_plan(cfg, np.full(n, cfg.rig.u_max_V), (0.01, 0.0, 0.01, 0.0), "identify-eigen")
    arch = open_archive(tmp_path / "a", create=True)
    with start_emulator(cfg) as emu, pytest.raises(RunAborted, match="stroke watchdog"):
        execute(plan, RigDriver(cfg, emu.target), arch, cfg)
    assert arch.runs().iloc[-1]["reason"].startswith("stroke watchdog")


# --------------------------------------------------------------------------
# (6) archive import uses the same check


def _csv(path, u_bad):
    n = 4000
    t = np.arange(n) * 2e-4
    u = np.full(n, 5.0)
    u[100] = u_bad
    rows = "\n".join(f"{ti:.6f},0.001,0.001,{ui}" for ti, ui in zip(t, u, strict=True))
    path.write_text("t_s,r_m,y_m,u_V\n" + rows + "\n")
    return path


@pytest.mark.parametrize("u_bad,words", [(15.0, "u = 15 V at row 101 is outside [0, 10] V"), (-5.0, "u = -5 V at row 101"),
                                         ("nan", "non-finite")])
def test_import_refuses_u_outside_the_limits(tmp_path, cli, u_bad, words):
    f = _csv(tmp_path / "m.csv", u_bad)
    code, _, err = cli("archive", "import", str(f), "--protocol", "tracking", "--controller", "fo", "--delay", "1",
                       "--archive", str(tmp_path / "a"))
    assert code == 2, err
    assert_one_line_error(err)
    assert words in err


def test_import_accepts_u_inside_the_limits(tmp_path, cli):
    f = _csv(tmp_path / "m.csv", 10.0)
    code, _, err = cli("archive", "import", str(f), "--protocol", "tracking", "--controller", "fo", "--delay", "1",
                       "--eval-start", "0", "--eval-stop", "0.8", "--archive", str(tmp_path / "a"))
    assert code == 0, err


# --------------------------------------------------------------------------
# the conftest check itself


def test_the_archive_check_finds_a_bad_complete_run(tmp_path):
    import shutil

    from twomass.status import RunStatus

    from .conftest import complete_runs_with_bad_u

    root = tmp_path / "a"
    arch = open_archive(root, create=True)
    n = 10
    meta = {"protocol": "tracking", "controller": "fo", "delay_factor": 1.0, "tau_s": float("nan"), "repetition": 1, "seed": -1,
            "driver": "import", "Ts_s": 2e-4, "eval_start_s": 0.0, "eval_stop_s": n * 2e-4, "plan_key": "tracking/fo/1/1/import"}
    cols = {c: np.zeros(n) for c in ("t_s", "r_m", "y_m", "u_V", "u_ff_V", "d_V", "x1_m")}
    cols["k"] = np.arange(n, dtype=np.int64)
    cols["t_s"] = np.arange(n) * 2e-4
    with arch.begin_run(meta, {}) as w:
        w.append(cols)
        w.finish(RunStatus.COMPLETE)
    assert complete_runs_with_bad_u(root, (0.0, 10.0)) == []
    cols["u_V"][3] = 50.0
    with arch.begin_run({**meta, "repetition": 2, "plan_key": "tracking/fo/1/2/import"}, {}) as w:
        w.append(cols)
        w.finish(RunStatus.COMPLETE)
    bad = complete_runs_with_bad_u(root, (0.0, 10.0))
    assert len(bad) == 1 and "outside [0, 10] V" in bad[0]
    shutil.rmtree(root)  # not for the autouse check to find
