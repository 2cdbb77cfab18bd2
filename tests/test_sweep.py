"""``twomass sweep``: the spec, the points, the lean kernel against the driver, the store, the verdict,
and real Dask clusters (``dask scheduler`` + ``dask worker`` processes) with their faults."""

from __future__ import annotations

import contextlib
import dataclasses
import json
import os
import signal
import socket
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pandas as pd
import pytest

from tests.conftest import ROOT, assert_one_line_error, run_twomass
from twomass.config import dumps_toml, load_config
from twomass.design import build_controller
from twomass.drivers.lanes import run_lanes
from twomass.drivers.sim import SimSession, twin_from_config
from twomass.errors import ConfigError, InputError
from twomass.evaluate.metrics import run_metrics
from twomass.experiments import disturbance_plan, tracking_plan
from twomass.experiments.plan import Limits
from twomass.experiments.protocols import at_delay
from twomass.sweep import parse_spec
from twomass.sweep.points import draw_truth, make_batches, sweep_points, truth_config

from .conftest import short_protocol

# Runs of 7 s (tracking) / 8 s (disturbance) instead of 21 s / 22 s keep the tests short.
SHORT = dumps_toml(short_protocol(6.0, disturbance_start_s=2.0))
VERDICT = "[sweep.verdict]\nwindow_s = 1.5\n"


@pytest.fixture(scope="module")
def short_cfg(tmp_path_factory):
    p = tmp_path_factory.mktemp("cfg") / "short.toml"
    p.write_text(SHORT)
    return load_config([p]), p


@pytest.fixture(scope="module")
def fo(short_cfg):
    return build_controller(short_cfg[0], "fo")


def spec_text(name: str = "t", controllers: str = '["fo"]', protocols: str = '["tracking"]',
              delays: str = "[1.0, 1.6, 2.2]", draws: int = 3, seed: int = 0, uncertainty: str | None = None,
              verdict: str = VERDICT) -> str:
    unc = uncertainty if uncertainty is not None else ('[sweep.uncertainty]\nk = { dist = "normal", rel_std = 0.05 }\n'
                                                      'eta = { dist = "uniform", rel = 0.2 }\n')
    return (f'[sweep]\nname = "{name}"\ncontrollers = {controllers}\nprotocols = {protocols}\ndelay_factors = {delays}\n'
            f"draws = {draws}\nseed = {seed}\n{unc}{verdict}")


def _toml(text: str) -> dict:
    import tomllib

    return tomllib.loads(text)


# ----------------------------------------------------------------------------- spec

@pytest.mark.parametrize("text, needle", [
    (spec_text().replace("draws = 3", "draws = 3\nbogus = 1"), "unknown key 'sweep.bogus'"),
    (spec_text().replace("draws = 3", 'draws = "3"'), "'sweep.draws' must be an integer"),
    (spec_text().replace("draws = 3", "draws = 0"), "'sweep.draws' must lie in 1.."),
    (spec_text(delays="{ start = 0.5, stop = 2.5, num = 0 }"), "'sweep.delay_factors.num' must lie in 1.."),
    (spec_text().replace("rel_std = 0.05", "rel_std = -0.05"), "'sweep.uncertainty.k.rel_std' must be >= 0"),
    (spec_text().replace('"uniform"', '"cauchy"'), "'sweep.uncertainty.eta.dist' must be one of normal, uniform"),
    (spec_text().replace("eta = {", "etta = {"), "unknown key 'sweep.uncertainty.etta'"),
    (spec_text().replace("rel_std = 0.05", "rel = 0.05"), "unknown key 'sweep.uncertainty.k.rel'"),
    (spec_text(delays="[1.0, -1.0]"), "'sweep.delay_factors[1]' must be > 0"),
    (spec_text(controllers='["pid"]'), "'sweep.controllers[0]' must be one of fo, hinf"),
    (spec_text(protocols='["tracking", "tracking"]'), "lists 'tracking' twice"),
    (spec_text(name="Bad Name"), "'sweep.name' must be lowercase"),
    (spec_text(verdict="[sweep.verdict]\nwindow_s = 0.0\n"), "'sweep.verdict.window_s' must be > 0"),
])
def test_bad_spec_is_one_line_exit_2(cli, tmp_path, text, needle):
    p = tmp_path / "spec.toml"
    p.write_text(text)
    code, _, err = cli("sweep", p, "--archive", tmp_path / "a")
    assert code == 2, err
    assert_one_line_error(err)
    assert needle in err, err
    assert not (tmp_path / "a").exists()  # refused before anything is created


def test_spec_problems_found_with_the_configuration(cli, tmp_path, short_cfg):
    p = tmp_path / "spec.toml"
    p.write_text(spec_text(verdict="[sweep.verdict]\nwindow_s = 3.0\n"))  # 2 x 3 s do not fit after the transition of a 7 s run
    code, _, err = cli("--config", short_cfg[1], "sweep", p, "--archive", tmp_path / "a", "--workers", "1")
    assert code == 2
    assert_one_line_error(err)
    assert "verdict's two windows" in err
    p.write_text(spec_text(uncertainty='[sweep.uncertainty]\nk = { dist = "uniform", rel = 1.5 }\n', draws=40))
    code, _, err = cli("--config", short_cfg[1], "sweep", p, "--archive", tmp_path / "a", "--workers", "1")
    assert code == 2
    assert_one_line_error(err)
    assert "gives k =" in err and "must be > 0" in err


@pytest.mark.slow  # ~16 s: a real process waits out the connect timeout; CI runs it
def test_unreachable_scheduler_is_one_line_exit_2(cli, tmp_path, short_cfg):
    port = _free_port()
    p = tmp_path / "spec.toml"
    p.write_text(spec_text())
    t0 = time.monotonic()
    r = run_twomass("--config", short_cfg[1], "sweep", p, "--archive", tmp_path / "a", "--scheduler", f"tcp://127.0.0.1:{port}",
                    timeout=120, env={"PYTHONPATH": str(ROOT)})
    assert r.returncode == 2, r.stderr
    assert_one_line_error(r.stderr)
    assert "cannot reach the Dask scheduler" in r.stderr
    assert time.monotonic() - t0 < 60
    code, _, err = cli("--config", short_cfg[1], "sweep", p, "--archive", tmp_path / "a", "--scheduler", "nonsense")
    assert code == 2 and "--scheduler takes tcp://HOST:PORT" in err
    assert_one_line_error(err)


# ----------------------------------------------------------------------------- points

def test_points_keys_seeds_and_draws_are_deterministic(short_cfg):
    cfg = short_cfg[0]
    spec = parse_spec(_toml(spec_text(controllers='["fo", "hinf"]', protocols='["tracking", "disturbance"]', draws=5, seed=7)))
    pts = sweep_points(spec)
    assert len(pts) == spec.n_points == 2 * 2 * 3 * 5
    assert len({p.key for p in pts}) == len(pts)
    assert pts[0].key == "tracking/fo/1/0" and pts[0].seed == 8  # draw j uses seed + 1 + j (repetition j + 1)
    assert {p.seed for p in pts if p.draw == 4} == {12}
    # draw 0 is the nominal twin; the others are reproducible and the same for every grid point
    assert draw_truth(spec, cfg, 0) == {"eta": cfg.sim_plant.eta, "k": cfg.sim_plant.k}
    d3 = draw_truth(spec, cfg, 3)
    assert d3 == draw_truth(spec, cfg, 3) and d3 != draw_truth(spec, cfg, 2)
    assert abs(d3["eta"] / cfg.sim_plant.eta - 1) <= 0.2
    # adding a key does not change the draws of the others
    spec2 = parse_spec(_toml(spec_text(draws=5, seed=7, uncertainty='[sweep.uncertainty]\nk = { dist = "normal", rel_std = 0.05 }\n'
                                                                   'eta = { dist = "uniform", rel = 0.2 }\nM = { dist = "normal", rel_std = 0.1 }\n')))
    assert draw_truth(spec2, cfg, 3)["k"] == d3["k"]
    t = truth_config(cfg, d3, 3)
    assert t.sim_plant.k == d3["k"] and t.plant == cfg.plant and t.actuator == cfg.actuator  # only the twin changes
    # every batching covers every point exactly once
    for lanes, per in ((1, 1), (2, 5), (5, 16), (64, 512)):
        batches = make_batches(pts, lanes, per)
        keys = [p.key for b in batches for p in b.points]
        assert sorted(keys) == sorted(p.key for p in pts)
        assert all(len({p.protocol for p in b.points}) == 1 and len({p.controller for p in b.points}) == 1 for b in batches)
        assert len({b.batch_id for b in batches}) == len(batches)


def test_at_delay_equals_building_the_plan(short_cfg, fo):
    cfg = short_cfg[0]
    for build in (lambda f: tracking_plan(cfg, fo, f, 1, 3), lambda f: disturbance_plan(cfg, fo, f, 1, 3, check_saturation=False)):
        a, b = at_delay(cfg, build(1.0), 1.7, fo), build(1.7)
        assert a.describe() == b.describe()
        assert not at_delay(cfg, build(1.0), 1.7).loop  # without the controller, the loop is not predicted
        for name in ("r_m", "u_ff_V", "d_V"):
            assert np.array_equal(getattr(a, name), getattr(b, name))


# ----------------------------------------------------------------------------- the lean kernel

def test_lanes_reproduce_the_sim_driver(short_cfg, fo):
    """Lane by lane the lean path is SimSession + run_metrics: perturbed truths, friction, no noise,
    a disturbance, the watchdog; |e_max| and |u_max| bit for bit, e_RMS to round-off of the sum."""
    cfg = short_cfg[0]

    def twin(**kw):
        sim_keys = {"k_m", "sensor_noise_std_m", "static_friction_N", "coulomb_friction_N"}
        sim = dataclasses.replace(cfg.sim, plant={**cfg.sim.plant, **{k: v for k, v in kw.items() if k not in sim_keys}},
                                  **{k: v for k, v in kw.items() if k in sim_keys})
        return twin_from_config(dataclasses.replace(cfg, sim=sim))

    twins = [twin(), twin(k=185.0, eta=240.0), twin(k_m=1.1, sensor_noise_std_m=0.0),
             twin(static_friction_N=0.4, coulomb_friction_N=0.3), twin(M=0.9, zeta=0.05)]
    seeds = [11, 12, 13, 14, 15]
    watchdogs = 0
    tight = Limits(u_min_V=0.0, u_max_V=10.0, y_min_m=-0.002, y_max_m=0.0115)  # the overshoot at 2.4 tau_n trips this watchdog
    for proto, f, limits in (("tracking", 1.0, None), ("tracking", 2.4, None), ("tracking", 2.4, tight), ("disturbance", 1.0, None),
                             ("disturbance", 2.6, None)):
        plans = [tracking_plan(cfg, fo, f, 1, s) if proto == "tracking" else disturbance_plan(cfg, fo, f, 1, s, check_saturation=False)
                 for s in seeds]
        if limits is not None:
            plans = [dataclasses.replace(p, limits=limits) for p in plans]
        n = plans[0].n_samples
        w = 5000
        st = run_lanes(plans[0], twins, seeds, (n - 2 * w, n - w, n), disturbances=[p.d_V for p in plans])
        for b, (tw, plan) in enumerate(zip(twins, plans, strict=True)):
            s = SimSession(plan, tw)
            s.step(n)
            m = run_metrics(np.arange(s.k) * plan.Ts_s, plan.r_m[:s.k], s.y[:s.k], s.u[:s.k], plan.eval_start_s, plan.eval_stop_s)
            assert st.samples[b] == s.k
            assert bool(st.watchdog[b]) == (str(s.status) == "aborted")
            assert st.e_max_mm[b] == m.e_max_mm and st.u_max_V[b] == m.u_max_V
            assert abs(st.e_rms_mm[b] - m.e_rms_mm) <= 1e-12 * max(1.0, m.e_rms_mm)
            y = s.y[:s.k]
            last = slice(n - w, min(n, s.k))
            if s.k > n - w:  # the windows' statistics, computed independently
                e = plan.r_m[last] - y[last]
                assert st.sigma_last_mm[b] == pytest.approx(np.std(e) * 1e3, rel=1e-9, abs=1e-12)
                lim = plan.limits
                at = (s.u[last] <= lim.u_min_V) | (s.u[last] >= lim.u_max_V) | (s.x1[last] <= 0.0) | (s.x1[last] >= 0.02)
                assert st.limit_fraction[b] == pytest.approx(at.mean(), abs=1e-15)
            watchdogs += int(st.watchdog[b])
    assert watchdogs >= 1  # the watchdog path was exercised


def test_a_diverging_lane_ends_diverged_and_leaves_the_healthy_lanes_bit_for_bit(short_cfg, fo):
    """A lane whose numerics blow up ends at the sample where its command or measurement is not finite, as
    SimSession's run does (kernel STATUS_NONFINITE, reason "diverged: ..."), with no metrics and the verdict
    "diverged"; the healthy lanes of the same batch are those of a batch without it, bit for bit."""
    from twomass.sweep.criterion import VerdictCriterion
    from twomass.sweep.verdict import classify

    cfg = short_cfg[0]
    base = twin_from_config(cfg)
    tiny_mass = dataclasses.replace(base, plant=dataclasses.replace(base.plant, m=1e-300))  # what validation refuses, built directly
    friction = dataclasses.replace(base, sim=dataclasses.replace(base.sim, static_friction_N=0.4, coulomb_friction_N=0.3))
    plan = tracking_plan(cfg, fo, 1.0, 1, 21)
    n = plan.n_samples
    k_bad = 20_000  # inside the evaluation window
    d_nan = np.array(plan.d_V, dtype=float)
    d_nan[k_bad:] = np.nan  # a disturbance that went NaN: y is NaN from k_bad + 1 on, then the command
    twins = [base, tiny_mass, friction, base, base]
    seeds = [21, 22, 23, 24, 25]
    dists = [plan.d_V, plan.d_V, plan.d_V, d_nan, plan.d_V]
    w = 5000
    windows = (n - 2 * w, n - w, n)
    st = run_lanes(plan, twins, seeds, windows, disturbances=dists)
    healthy = [0, 2, 4]
    ref = run_lanes(plan, [twins[b] for b in healthy], [seeds[b] for b in healthy], windows, disturbances=[dists[b] for b in healthy])
    _stable, verdict = classify(st, VerdictCriterion(window_s=w * plan.Ts_s), True)

    for b, k_end in ((1, 2), (3, k_bad + 2)):  # as SimSession: the first non-finite sample is recorded, nothing after it
        s = SimSession(dataclasses.replace(plan, seed=seeds[b], d_V=dists[b]), twins[b])
        s.step(n)
        assert str(s.status) == "aborted" and s.reason.startswith("diverged: non-finite") and s.k == k_end, s.reason
        assert st.samples[b] == k_end and st.diverged[b] and not st.watchdog[b]
        assert np.isnan([st.e_rms_mm[b], st.e_max_mm[b], st.u_max_V[b], st.sigma_last_mm[b], st.limit_fraction[b]]).all()
        assert verdict[b] == "diverged"
    for j, b in enumerate(healthy):
        assert not st.diverged[b] and not st.watchdog[b] and st.samples[b] == n and verdict[b] == "stable"
        for name in ("samples", "e_rms_mm", "e_max_mm", "u_max_V", "n_eval", "sigma_prev_mm", "sigma_last_mm", "limit_fraction"):
            assert getattr(st, name)[b] == getattr(ref, name)[j], name  # bit for bit
        s = SimSession(dataclasses.replace(plan, seed=seeds[b]), twins[b])
        s.step(n)
        m = run_metrics(np.arange(s.k) * plan.Ts_s, plan.r_m[:s.k], s.y[:s.k], s.u[:s.k], plan.eval_start_s, plan.eval_stop_s)
        assert str(s.status) == "complete" and st.e_max_mm[b] == m.e_max_mm and st.u_max_V[b] == m.u_max_V


# ----------------------------------------------------------------------------- verdict and store

def test_verdict_rules():
    from twomass.drivers.lanes import LaneStats
    from twomass.sweep.criterion import VerdictCriterion
    from twomass.sweep.verdict import classify

    def stats(**kw):
        base = {"samples": np.array([10]), "watchdog": np.array([False]), "diverged": np.array([False]), "e_rms_mm": np.array([1.0]),
                "e_max_mm": np.array([1.0]),
                "u_max_V": np.array([5.0]), "n_eval": np.array([10]), "sigma_prev_mm": np.array([1.0]),
                "sigma_last_mm": np.array([0.5]), "limit_fraction": np.array([0.0])}
        base.update({k: np.array([v]) for k, v in kw.items()})
        return LaneStats(**base)

    c = VerdictCriterion()
    assert classify(stats(), c, True)[1][0] == "stable"                                      # decaying
    assert classify(stats(sigma_last_mm=0.99), c, True)[1][0] == "not-decaying"              # sustained
    assert classify(stats(sigma_last_mm=0.99), c, False)[1][0] == "stable"                   # rule 3 off (disturbance)
    assert classify(stats(sigma_prev_mm=0.003, sigma_last_mm=0.003), c, True)[1][0] == "stable"  # at the noise floor
    assert classify(stats(limit_fraction=0.02), c, False)[1][0] == "saturated"
    assert classify(stats(watchdog=True, limit_fraction=0.5), c, True)[1][0] == "watchdog"
    stable, verdict = classify(stats(diverged=True, e_rms_mm=np.nan, sigma_last_mm=np.nan, limit_fraction=np.nan), c, True)
    assert verdict.tolist() == ["diverged"] and stable.tolist() == [False]


def test_store_refuses_another_spec_and_keeps_each_key_once(tmp_path, short_cfg):
    from twomass.sweep.store import SweepStore

    cfg = short_cfg[0]
    spec = parse_spec(_toml(spec_text()))
    cols = {name: [] for name in ("key", "index", "protocol", "controller", "delay_factor", "tau_s", "draw", "seed", "truth_eta",
                                  "truth_k", "e_rms_mm", "e_max_mm", "u_max_V", "samples", "status", "stable", "verdict",
                                  "sigma_prev_mm", "sigma_last_mm", "limit_fraction")}
    for p in sweep_points(spec)[:2]:
        for k, v in (("key", p.key), ("index", p.index), ("protocol", p.protocol), ("controller", p.controller),
                     ("delay_factor", p.delay_factor), ("tau_s", 0.4), ("draw", p.draw), ("seed", p.seed), ("truth_eta", 200.0),
                     ("truth_k", 200.0), ("e_rms_mm", 1.0), ("e_max_mm", 2.0), ("u_max_V", 5.0), ("samples", 10),
                     ("status", "complete"), ("stable", True), ("verdict", "stable"), ("sigma_prev_mm", 0.1),
                     ("sigma_last_mm", 0.05), ("limit_fraction", 0.0)):
            cols[k].append(v)
    root = tmp_path / "sweeps" / "t"
    with SweepStore(root, spec, cfg) as st:
        st.write_chunk("a", cols)
        st.write_chunk("b", cols)  # a duplicate (as if a task were stored twice)
        with pytest.raises(InputError, match="being run by another process"):
            SweepStore(root, spec, cfg)
        assert st.done_keys() == {"tracking/fo/1/0", "tracking/fo/1/1"}
        assert st.compact().num_rows == 2
        assert not list(st.chunks_dir.iterdir())
    other = parse_spec(_toml(spec_text(draws=4)))
    with pytest.raises(InputError, match="different spec"):
        SweepStore(root, other, cfg)
    with pytest.raises(InputError, match="different spec"):  # the same spec with another configuration is another sweep
        SweepStore(root, spec, load_config())
    with pytest.raises(ConfigError):
        parse_spec(_toml(spec_text(draws=0)))


def test_a_kept_run_already_in_the_archive_is_not_run_again(tmp_path, short_cfg, fo):
    """A resumed sweep (here: keep_worst once more, as after a kill in its keep phase) kept its worst points'
    runs a second time: two complete runs of one plan on one twin (issue 21, found by test_kill_property)."""
    from twomass.archive import open_archive
    from twomass.sweep.run import keep_worst

    cfg = short_cfg[0]
    spec = parse_spec(_toml(spec_text(delays="[1.0]", draws=2)))
    points = pd.DataFrame([{"index": p.index, "protocol": p.protocol, "controller": p.controller, "delay_factor": p.delay_factor,
                            "draw": p.draw, "seed": p.seed, "e_rms_mm": 1.0 + p.draw, "verdict": "stable"} for p in sweep_points(spec)])
    arch = open_archive(tmp_path / "a", create=True)
    first = keep_worst(spec, cfg, {"fo": fo}, points, arch, 1)
    again = keep_worst(spec, cfg, {"fo": fo}, points, arch, 1)
    assert [k["key"] for k in first] == ["tracking/fo/1/1"] and first[0]["status"] == "complete"
    assert again == first  # the same run, its e_RMS read back from the archive
    runs = open_archive(tmp_path / "a").runs()
    assert runs["run_id"].tolist() == [first[0]["run_id"]] and runs["status"].tolist() == ["complete"]
    assert not list((tmp_path / "a" / ".claims").iterdir())  # the claim let go


# ----------------------------------------------------------------------------- real clusters

def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def _env() -> dict:
    e = dict(os.environ)
    e["PYTHONPATH"] = str(ROOT) + (os.pathsep + e["PYTHONPATH"] if e.get("PYTHONPATH") else "")
    return e


class DaskCluster:
    """``dask scheduler`` and ``dask worker`` processes on 127.0.0.1 (free ports), each in its own process group."""

    def __init__(self, workers: int, tmp: Path) -> None:
        self.port = _free_port()
        self.address = f"tcp://127.0.0.1:{self.port}"
        self.tmp = tmp
        dask = str(Path(sys.executable).parent / "dask")
        self.scheduler = self._start([dask, "scheduler", "--host", "127.0.0.1", "--port", str(self.port), "--no-dashboard"], "scheduler")
        self._wait_port()
        self.workers = [self.start_worker(i) for i in range(workers)]
        self._wait_workers(workers)

    def _start(self, args: list[str], name: str) -> subprocess.Popen:
        with open(self.tmp / f"{name}.log", "wb") as log:  # the child keeps its own descriptor
            return subprocess.Popen(args, stdout=log, stderr=subprocess.STDOUT, env=_env(), start_new_session=True, cwd=self.tmp)

    def start_worker(self, i: int) -> subprocess.Popen:
        dask = str(Path(sys.executable).parent / "dask")
        return self._start([dask, "worker", self.address, "--nworkers", "1", "--nthreads", "1", "--no-dashboard",
                            "--name", f"w{i}"], f"worker{i}")

    def _wait_port(self) -> None:
        end = time.monotonic() + 60
        while time.monotonic() < end:
            with socket.socket() as s:
                if s.connect_ex(("127.0.0.1", self.port)) == 0:
                    return
            time.sleep(0.2)
        raise RuntimeError("dask scheduler did not start")

    def _wait_workers(self, n: int) -> None:
        from distributed import Client

        with Client(self.address, timeout=30) as c:
            c.wait_for_workers(n, timeout=120)

    def kill(self, proc: subprocess.Popen) -> None:
        os.killpg(proc.pid, signal.SIGKILL)
        proc.wait(timeout=30)

    def close(self) -> None:
        for p in [*self.workers, self.scheduler]:
            if p.poll() is None:
                try:
                    os.killpg(p.pid, signal.SIGTERM)
                    p.wait(timeout=20)
                except (ProcessLookupError, subprocess.TimeoutExpired):
                    os.killpg(p.pid, signal.SIGKILL)


@pytest.fixture()
def dask_cluster(tmp_path):
    c = DaskCluster(2, tmp_path)
    try:
        yield c
    finally:
        c.close()


def _sweep(tmp: Path, spec: Path, archive: Path, *opts: str, cfg: Path | None = None, timeout: float = 900) -> dict:
    args = (["--config", cfg] if cfg else []) + ["sweep", spec, "--archive", archive, "--json", *opts]
    r = run_twomass(*args, timeout=timeout, env={"PYTHONPATH": str(ROOT)})
    assert r.returncode == 0, r.stderr[-3000:]
    return json.loads(r.stdout)


def _points(archive: Path, name: str) -> pd.DataFrame:
    return pd.read_parquet(archive / "sweeps" / name / "points.parquet")


@pytest.mark.slow
def test_cluster_sweep_equals_embedded_and_nominal_equals_twomass_run(tmp_path, dask_cluster, short_cfg):
    cfgp = short_cfg[1]
    spec = tmp_path / "spec.toml"
    spec.write_text(spec_text(name="eq", protocols='["tracking", "disturbance"]', draws=4))
    remote = _sweep(tmp_path, spec, tmp_path / "remote", "--scheduler", dask_cluster.address, "--batch-points", "4", cfg=cfgp)
    local = _sweep(tmp_path, spec, tmp_path / "local", "--workers", "2", cfg=cfgp)
    assert remote["points"] == local["points"] == 24 and remote["ran"] == 24
    assert remote["tasks"] >= 4 and remote["workers"] == 2
    a, b = _points(tmp_path / "remote", "eq"), _points(tmp_path / "local", "eq")
    pd.testing.assert_frame_equal(a, b)  # the same numbers, bit for bit, whatever the cluster and the batching
    assert remote["boundary"] == local["boundary"]
    assert set(remote) >= {"sweep", "points", "complete", "boundary", "linear_boundary", "files"}
    assert all(Path(f).is_file() for f in remote["files"])
    page = next(Path(f) for f in remote["files"] if f.endswith("report.html")).read_text()  # one file, its figures inside
    n_png = sum(f.endswith(".png") for f in remote["files"])
    assert n_png and page.count("src='data:image/png;base64,") == n_png and ".png'" not in page
    # a nominal point (draws = 1, no uncertainty) is `twomass run` with the same delay and seed
    nom = tmp_path / "nominal.toml"
    nom.write_text(spec_text(name="nominal", controllers='["fo", "hinf"]', protocols='["tracking", "disturbance"]',
                             delays="[1.3]", draws=1, seed=5, uncertainty=""))
    res = _sweep(tmp_path, nom, tmp_path / "nom", "--scheduler", dask_cluster.address, cfg=cfgp)
    pts = _points(tmp_path / "nom", "nominal")
    assert res["points"] == 4
    for proto in ("tracking", "disturbance"):
        r = run_twomass("--config", cfgp, "run", proto, "--controller", "all", "--delay", "1.3", "--seed", "5", "--reps", "1",
                        "--archive", tmp_path / "runs", "--json", timeout=600, env={"PYTHONPATH": str(ROOT)})
        assert r.returncode == 0, r.stderr
        for run in json.loads(r.stdout)["runs"]:
            row = pts[(pts.protocol == proto) & (pts.controller == run["controller"])].iloc[0]
            assert row.seed == run["seed"] == 6
            assert abs(row.e_rms_mm - run["e_rms_mm"]) <= 1e-9
            assert abs(row.e_max_mm - run["e_max_mm"]) <= 1e-9 and abs(row.u_max_V - run["u_max_V"]) <= 1e-9


def _reference(spec_path: Path, cfg) -> pd.DataFrame:
    """The sweep's results computed in this process, without Dask: one task holding every point."""
    from twomass.sweep import load_spec
    from twomass.sweep.execute import BatchJob, run_batch

    spec = load_spec(spec_path)
    ctrl = build_controller(cfg, "fo")
    rows = []
    for b in make_batches(sweep_points(spec), 64, 10**6):
        out = run_batch(BatchJob(cfg=cfg, controller=ctrl, disc=ctrl.discretize(cfg.rig.Ts_s), crit=spec.verdict, batch=b,
                                 truths={p.draw: draw_truth(spec, cfg, p.draw) for p in b.points},
                                 truth_keys=tuple(u.key for u in spec.uncertainty), lanes=64))
        rows.append(pd.DataFrame(out["columns"]))
    return pd.concat(rows).sort_values("index").reset_index(drop=True)


def _same(df: pd.DataFrame, ref: pd.DataFrame) -> None:
    assert df["key"].is_unique and len(df) == len(ref)
    pd.testing.assert_frame_equal(df.reset_index(drop=True)[ref.columns], ref, check_dtype=False)


def _wait_chunks(chunks: Path, proc: subprocess.Popen, n: int = 1, timeout: float = 300) -> int:
    end = time.monotonic() + timeout
    while time.monotonic() < end:
        if proc.poll() is not None:
            raise AssertionError(f"the sweep ended (rc {proc.returncode}) before {n} chunk(s) appeared")
        have = len(list(chunks.glob("*.parquet"))) if chunks.is_dir() else 0
        if have >= n:
            return have
        time.sleep(0.05)
    raise AssertionError("no chunk appeared")


@pytest.mark.slow
def test_killing_a_worker_mid_sweep_loses_and_duplicates_nothing(tmp_path, dask_cluster, short_cfg):
    cfg, cfgp = short_cfg
    spec = tmp_path / "spec.toml"
    spec.write_text(spec_text(name="kw", protocols='["tracking", "disturbance"]', delays="[1.0, 1.3, 1.6, 1.9, 2.2, 2.5]", draws=12))
    archive = tmp_path / "a"
    proc = subprocess.Popen([sys.executable, "-m", "twomass", "--config", str(cfgp), "sweep", str(spec), "--archive", str(archive),
                             "--scheduler", dask_cluster.address, "--batch-points", "4", "--json"],
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE, env=_env(), text=True)
    _wait_chunks(archive / "sweeps" / "kw" / "chunks", proc, 2)
    dask_cluster.kill(dask_cluster.workers[0])  # the worker and its nanny: gone for good
    out, err = proc.communicate(timeout=900)
    assert proc.returncode == 0, err[-3000:]
    res = json.loads(out)
    assert res["points"] == 144 and res["ran"] == 144 and res["skipped"] == 0
    _same(_points(archive, "kw"), _reference(spec, cfg))


@pytest.mark.slow
def test_sigkilled_sweep_runs_only_the_missing_points_again(tmp_path, short_cfg):
    cfg, cfgp = short_cfg
    spec = tmp_path / "spec.toml"
    spec.write_text(spec_text(name="resume", protocols='["tracking", "disturbance"]', delays="[1.0, 1.3, 1.6, 1.9, 2.2, 2.5]", draws=12))
    archive = tmp_path / "a"
    chunks = archive / "sweeps" / "resume" / "chunks"
    proc = subprocess.Popen([sys.executable, "-m", "twomass", "--config", str(cfgp), "sweep", str(spec), "--archive", str(archive),
                             "--workers", "1", "--batch-points", "4", "--json"],
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE, env=_env(), start_new_session=True)
    try:
        _wait_chunks(chunks, proc, 3)
        os.kill(proc.pid, signal.SIGKILL)  # the sweep command only
        proc.wait(timeout=30)
    finally:
        with contextlib.suppress(ProcessLookupError):
            os.killpg(proc.pid, signal.SIGKILL)  # and the embedded cluster's processes it leaves behind
    stored = sum(len(pd.read_parquet(p)) for p in chunks.glob("*.parquet"))
    assert 0 < stored < 144
    res = _sweep(tmp_path, spec, archive, "--workers", "2", cfg=cfgp)
    assert res["skipped"] == stored and res["ran"] == 144 - stored
    _same(_points(archive, "resume"), _reference(spec, cfg))
    # the same spec once more: nothing runs; another spec under the name is refused
    again = _sweep(tmp_path, spec, archive, "--workers", "1", cfg=cfgp)
    assert again["ran"] == 0 and again["skipped"] == 144
    spec.write_text(spec_text(name="resume", draws=2))
    r = run_twomass("--config", cfgp, "sweep", spec, "--archive", archive, env={"PYTHONPATH": str(ROOT)}, timeout=300)
    assert r.returncode == 2
    assert_one_line_error(r.stderr)
    assert "different spec" in r.stderr


@pytest.mark.slow
def test_keep_samples_archives_the_worst_runs_as_ordinary_runs(tmp_path, short_cfg):
    cfgp = short_cfg[1]
    spec = tmp_path / "spec.toml"
    spec.write_text(spec_text(name="keep", delays="[1.0, 2.4]", draws=3))
    res = _sweep(tmp_path, spec, tmp_path / "a", "--workers", "1", "--keep-samples", "2", cfg=cfgp)
    kept = res["kept"]
    assert len(kept) == 2 and all(k["key"].startswith("tracking/fo/2.4/") for k in kept)
    for k in kept:
        assert abs(k["e_rms_mm_sweep"] - k["e_rms_mm_run"]) <= 1e-9
    r = run_twomass("archive", "list", "--archive", tmp_path / "a", "--json", env={"PYTHONPATH": str(ROOT)}, timeout=120)
    assert r.returncode == 0
    assert all(k["run_id"] in r.stdout for k in kept)


@pytest.mark.slow
def test_a_sweep_shows_its_progress_and_dashboard_on_a_terminal_and_nothing_on_a_pipe(tmp_path, short_cfg):
    """Issue 23: 4100 runs and nothing on stderr.  On a terminal: a bar (done of total, the rate, the time left) and
    the Dask dashboard's link (bokeh installed); on a pipe: neither."""
    from .test_cli_conventions import on_terminal, twomass

    spec = tmp_path / "spec.toml"
    spec.write_text(spec_text(name="shown", draws=8, delays="[1.0, 1.3, 1.6, 1.9]"))
    code, _out, err = on_terminal("--config", short_cfg[1], "sweep", spec, "--workers", "2", "--archive", tmp_path / "a",
                                 "--batch-points", "8", stdout_tty=False)
    assert code == 0, err
    assert "sweep: Dask dashboard at http://127.0.0.1:" in err and "/status" in err
    assert "sweep shown" in err and "/32" in err and "runs/s" in err and "left" in err  # the bar, while it ran
    piped = twomass("--config", short_cfg[1], "sweep", spec, "--workers", "2", "--archive", tmp_path / "b")
    assert piped.returncode == 0 and piped.stderr == "", piped.stderr
