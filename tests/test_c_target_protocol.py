"""The C reference target's safety as a process: a SIGKILLed host leaves it serving with the safe output; SIGTERM
and SIGINT end a run with the safe output and exit 0.  (Its protocol behaviour, the same as the emulator's, is
tested on both targets in tests/test_rig.py and tests/test_rig_fuzz.py.)  Real sockets on 127.0.0.1; every wait
bounded.
"""

from __future__ import annotations

import signal
import subprocess
import sys
import time

import pytest

from twomass.config import load_config
from twomass.drivers.rig import protocol as P
from twomass.drivers.rig.client import load_message, ping
from twomass.experiments import tracking_plan

from .conftest import ROOT
from .test_c_target_harness import SHORT, CTarget, RawHost, build, cli_env, overrides, rig_run, samples_of

_rig, _overrides, _env = rig_run, overrides, cli_env


@pytest.fixture(scope="session")
def c_target_binary():
    return build()


@pytest.fixture(scope="module")
def plan(ctrls):
    return tracking_plan(load_config(overrides=SHORT), ctrls["fo"], 1.0, 1, 1)


# --------------------------------------------------------------------------
# safety: a killed host, a stopped target


@pytest.mark.slow  # a twomass host process that designs a controller: ~7 s; CI runs it
def test_a_host_sigkilled_mid_run_leaves_the_target_serving_with_the_safe_output(tmp_path, c_target_binary):
    cfg = load_config(overrides={"rig": {"safe_output_V": 1.5}})
    toml = tmp_path / "safe.toml"
    toml.write_text("[rig]\nsafe_output_V = 1.5\n[link]\nreply_timeout_s = 1.0\n")
    with CTarget(config_paths=[toml], realtime=True) as t:
        host = subprocess.Popen([sys.executable, "-m", "twomass", "--config", str(toml), "run", "tracking", "--controller",
                                 "fo", "--delay", "1", "--reps", "1", "--driver", "rig", "--target", t.target,
                                 "--archive", str(tmp_path / "arch")], stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL,
                                env=_env(), cwd=ROOT)
        try:
            t.wait_for(r"run '.*' started \(realtime\)", timeout=120)
            time.sleep(0.5)  # 2500 samples into a 21 s run
            host.send_signal(signal.SIGKILL)
            host.wait(10)
        finally:
            if host.poll() is None:
                host.kill()
                host.wait()
        m = t.wait_for(r"run '.*' aborted \(link_lost\) after (\d+) of 105000 samples.*output at the safe 1.5 V; DONE not sent")
        assert 1000 < int(m.group(1)) < 105000
        assert t.wait_idle() and t.alive
        info = ping(t.target, cfg)["info"]  # the next host finds the safe output applied
        assert info["output_V"] == 1.5 and info["safe_output_V"] == 1.5
        quick = load_config(overrides=_overrides(SHORT, {"rig": {"safe_output_V": 1.5}}))
        plan = tracking_plan(quick, build_fo(quick), 1.0, 1, 1)
        _, _, end = _rig(quick, t.target, plan)
        assert end.status == "complete" and end.info["output_V"] == 1.5


def build_fo(cfg):
    from twomass.design import build_controller

    return build_controller(cfg, "fo")


@pytest.mark.parametrize("sig", [signal.SIGTERM, signal.SIGINT], ids=["sigterm", "sigint"])
def test_sigterm_and_sigint_end_the_run_with_the_safe_output_and_exit_0(c_target_binary, plan, sig):
    cfg = load_config(overrides=_overrides(SHORT, {"rig": {"safe_output_V": 2.0}}))
    t = CTarget(cfg, realtime=True)
    try:
        with RawHost(t.target, flags=P.HOST_FLAG_DONE_STATS) as h:
            h.hello()
            h.send(load_message(plan))
            h.send(P.Start())
            got = h.messages(P.Samples)
            t.proc.send_signal(sig)
            got += h.messages(P.Done)
            got += h.messages()  # then the target closes
        done = next(m for m in got if isinstance(m, P.Done))
        assert (done.cause, done.status, done.reason) == (P.Cause.TARGET_FAULT, P.DoneStatus.ABORTED, "target shut down")
        assert done.safe_output and done.output_V == 2.0 and samples_of(got) == done.n_samples < plan.n_samples
        assert t.proc.wait(10) == 0
        name = "SIGTERM" if sig == signal.SIGTERM else "SIGINT"
        assert t.log_lines()[-1] == f"stopped ({name}); output at the safe 2 V"
        assert "target shut down" in t.runs[-1].reason and t.stderr() == ""
    finally:
        t.close()


