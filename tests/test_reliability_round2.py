"""Reliability, round 2 (issue 21): a signal never lands between a batch's writes, files that disagree are
repaired, a killed worker loses only its own plans, and verify checks a complete run against its plan."""

from __future__ import annotations

import os
import signal
import subprocess
import sys
import time

import numpy as np
import psutil
import pyarrow as pa
import pyarrow.parquet as pq
import pytest

from twomass.archive import open_archive
from twomass.archive.parquetio import write_parquet
from twomass.archive.schemas import INDEX_SCHEMA
from twomass.drivers import DriverSpec
from twomass.engine import execute
from twomass.errors import Terminated
from twomass.experiments import tracking_plan
from twomass.processes import deferred_interrupts, install_sigterm

from .conftest import ROOT, SMALL_TOML, make_cfg, short_protocol


@pytest.fixture(scope="module")
def short(tmp_path_factory):
    from twomass.design import build_controller

    cfg = make_cfg(short_protocol(1.0))
    return cfg, build_controller(cfg, "fo")


def _run(arch, cfg, ctrl, rep):
    return execute(tracking_plan(cfg, ctrl, 1.0, rep, rep), DriverSpec().make(cfg), arch, cfg)


def test_an_interrupt_inside_the_block_is_raised_at_its_end():
    order = []
    with install_sigterm(), pytest.raises(Terminated):
        with deferred_interrupts():
            os.kill(os.getpid(), signal.SIGTERM)
            time.sleep(0.05)  # the handler has run by now: held, not raised
            order.append("after the signal, inside")
        order.append("never")
    assert order == ["after the signal, inside"]


def test_sigterm_between_a_batchs_writes_lands_after_them(tmp_path, short):
    """The old handler raised right after the MCAP took a batch and before the samples' columns did: the MCAP
    held 60 000 messages where the index said 40 000, for good.  Now the batch goes into both, then SIGTERM."""
    cfg, ctrl = short
    arch = open_archive(tmp_path / "A", create=True)
    plan = tracking_plan(cfg, ctrl, 1.0, 1, 1)
    w = arch.begin_run({"protocol": "tracking", "controller": "fo", "delay_factor": 1.0, "repetition": 1, "Ts_s": plan.Ts_s})

    def kill_self(point):
        if point == "batch_in_mcap":
            os.kill(os.getpid(), signal.SIGTERM)
            time.sleep(0.05)

    k = np.arange(1000)
    cols = {"k": k, "t_s": plan.t_s[:1000], "r_m": plan.r_m[:1000], "y_m": plan.r_m[:1000], "u_V": plan.r_m[:1000] * 0}
    w.append(cols)
    w.fault = kill_self
    with install_sigterm(), pytest.raises(Terminated):
        w.append({**cols, "k": k + 1000, "t_s": plan.t_s[1000:2000]})
    w.fault = None
    row = w.finish("aborted", "terminated (SIGTERM)")
    assert row["samples"] == 2000 == w.count
    rep = arch.verify(deep=True)
    assert rep.ok, rep.problems


def _damage_counts(arch, run_id, keep):
    """What the old kill left: the samples file and the index row shorter than the MCAP."""
    row = arch.row(run_id)
    path = arch.root / row["samples_file"]
    write_parquet(pq.read_table(path).slice(0, keep), path)
    idx = arch.index_table().to_pandas()
    idx.loc[idx.run_id == run_id, "samples"] = keep
    write_parquet(pa.Table.from_pandas(idx, schema=INDEX_SCHEMA, preserve_index=False), arch.index_path)


@pytest.mark.slow  # 1.5 s on 2 cores: CI runs it
def test_repair_keeps_what_every_file_holds_and_marks_the_run_aborted(tmp_path, short):
    cfg, ctrl = short
    arch = open_archive(tmp_path / "A", create=True)
    bad, good = _run(arch, cfg, ctrl, 1), _run(arch, cfg, ctrl, 2)
    _damage_counts(arch, bad.run_id, 3000)
    arch = open_archive(tmp_path / "A")
    rep = arch.verify()
    assert not rep.ok and "10000 messages, index says 3000" in rep.problems[0]["problem"]
    res = subprocess.run([sys.executable, "-m", "twomass", "archive", "repair", "--archive", str(arch.root), "--dry-run"],
                         capture_output=True, text=True, cwd=ROOT)
    assert res.returncode == 0 and f"would repair {bad.run_id}" in res.stdout
    assert not open_archive(arch.root).verify().ok  # a dry run changes nothing
    res = subprocess.run([sys.executable, "-m", "twomass", "archive", "repair", "--archive", str(arch.root)],
                         capture_output=True, text=True, cwd=ROOT)
    assert res.returncode == 0, res.stderr
    arch = open_archive(tmp_path / "A")
    rep = arch.verify(deep=True)
    assert rep.ok, rep.problems
    row = arch.row(bad.run_id)
    assert row["status"] == "aborted" and row["samples"] == 3000
    assert "files disagreed (MCAP 10000 samples, samples file 3000, index 3000); kept the 3000" in row["reason"]
    assert arch.row(good.run_id)["status"] == "complete" and arch.row(good.run_id)["samples"] == 10000
    assert arch.samples(bad.run_id)["k"].tolist() == list(range(3000))
    assert arch.repair() == ([], [])


def test_a_complete_run_short_of_its_plan_is_found_and_repaired(tmp_path, short):
    """A target that ended early made a complete run of half a plan; verify now says so, and repair marks it aborted."""
    cfg, ctrl = short
    arch = open_archive(tmp_path / "A", create=True)
    plan = tracking_plan(cfg, ctrl, 1.0, 1, 1)
    from twomass.engine.execute import run_meta

    w = arch.begin_run(run_meta(plan, cfg, "rig"), {})
    n = 2000
    w.append({"k": np.arange(n), "t_s": plan.t_s[:n], "r_m": plan.r_m[:n], "y_m": plan.r_m[:n], "u_V": plan.r_m[:n] * 0})
    w.finish("complete")
    rep = arch.verify()
    assert [p["problem"] for p in rep.problems] == [f"complete with {n} samples, but its plan has {plan.n_samples}"]
    (done,), _ = arch.repair()
    assert done.reason == f"repaired: complete with {n} of its {plan.n_samples} planned samples"
    arch = open_archive(tmp_path / "A")
    assert arch.verify(deep=True).ok and arch.runs()["status"].tolist() == ["aborted"]


REPS = 3
"""Repetitions of the campaign whose worker is killed: 36 short runs, so that both workers are busy long enough to be seen."""


@pytest.mark.slow  # a campaign with a worker killed: about 10 s
def test_a_killed_worker_loses_its_plans_and_the_campaign_carries_on(tmp_path):
    """The OOM killer's way (SIGKILL to one pool worker): before, `internal error: BrokenProcessPool`; now the lost
    plans are named, the others run, and resuming runs the lost ones."""
    toml = tmp_path / "s.toml"
    toml.write_text(SMALL_TOML.replace("repetitions = 1", f"repetitions = {REPS}"))
    arch = tmp_path / "A"
    cmd = [sys.executable, "-m", "twomass", "--config", str(toml), "campaign", "--archive", str(arch)]
    proc = subprocess.Popen(cmd, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, cwd=ROOT)
    end = time.monotonic() + 120
    victim = None
    while victim is None and time.monotonic() < end and proc.poll() is None:
        kids = psutil.Process(proc.pid).children()
        done = open_archive(arch).runs().shape[0] if (arch / "twomass-archive.json").exists() else 0
        if len(kids) >= 2 and 1 <= done <= 12 * REPS - 3:  # both workers busy: each holds a plan
            victim = max(kids, key=lambda k: k.create_time()).pid  # a pool worker (a drawing process is older)
            os.kill(victim, signal.SIGKILL)
        time.sleep(0.05)
    _, err = proc.communicate(timeout=300)
    assert victim is not None, err
    assert proc.returncode == 1, err
    lines = [ln for ln in err.splitlines() if ln.startswith("error:")]
    assert len(lines) == 1 and "lost: the worker process running plan" in lines[0] and "Traceback" not in err
    res = subprocess.run(cmd, capture_output=True, text=True, cwd=ROOT)  # resume: the lost plans run
    assert res.returncode == 0, res.stderr
    runs = open_archive(arch).runs(status="complete")
    assert len(runs) == 12 * REPS and runs["plan_key"].is_unique
    gc = subprocess.run([sys.executable, "-m", "twomass", "archive", "gc", "--archive", str(arch)], capture_output=True, text=True, cwd=ROOT)
    assert gc.returncode == 0
    assert open_archive(arch).verify(deep=True).ok
