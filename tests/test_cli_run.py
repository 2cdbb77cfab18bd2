"""``twomass run`` and ``twomass campaign`` from the command line."""

from __future__ import annotations

import json
import signal
import subprocess
import sys
import time

import pytest

from twomass.archive import open_archive
from twomass.archive.layout import MARKER

from .conftest import SMALL_TOML, assert_one_line_error, run_twomass


@pytest.fixture()
def small(tmp_path):
    f = tmp_path / "small.toml"
    f.write_text(SMALL_TOML)
    return f


def test_run_json_shape(cli, small, tmp_path):
    code, out, err = cli("--config", small, "run", "tracking", "--controller", "fo", "--delay", "0.9", "--delay", "1.1",
                         "--reps", "2", "--archive", tmp_path / "a", "--json")
    assert code == 0, err
    runs = json.loads(out)["runs"]
    assert len(runs) == 4
    keys = {"run_id", "protocol", "controller", "delay_factor", "tau_s", "repetition", "seed", "e_rms_mm", "e_max_mm", "u_max_V", "status"}
    assert all(set(r) == keys for r in runs)
    assert [(r["delay_factor"], r["repetition"], r["seed"]) for r in runs] == [(0.9, 1, 1), (0.9, 2, 2), (1.1, 1, 1), (1.1, 2, 2)]
    assert all(r["status"] == "complete" and 0 < r["e_rms_mm"] < 1 for r in runs)
    assert runs[0]["tau_s"] == pytest.approx(0.9 * 0.38440, rel=1e-4)
    a = open_archive(tmp_path / "a")
    assert sorted(a.runs()["run_id"]) == sorted(r["run_id"] for r in runs)


def test_run_json_names_the_archived_id_of_an_aborted_run(cli, small, tmp_path):
    """An aborted run is archived with an id: --json gives it (it said "run_id": null)."""
    tight = tmp_path / "tight.toml"
    tight.write_text("[rig]\ny_max_m = 0.0101\n")  # the move to r1 = 10 mm overshoots by 0.4 mm: the watchdog ends it
    code, out, err = cli("--config", small, "--config", tight, "run", "tracking", "--controller", "fo", "--delay", "1",
                         "--reps", "1", "--archive", tmp_path / "a", "--json")
    assert code == 1, err
    (run,) = json.loads(out)["runs"]
    assert run["status"] == "aborted" and "stroke watchdog" in run["error"]
    row = open_archive(tmp_path / "a").row(run["run_id"])
    assert row["status"] == "aborted" and row["plan_key"] == run["plan_key"]


def test_run_seed_option(cli, small, tmp_path):
    code, out, _ = cli("--config", small, "run", "disturbance", "--controller", "hinf", "--delay", "1", "--seed", "40",
                       "--archive", tmp_path / "a", "--json")
    assert code == 0
    (r,) = json.loads(out)["runs"]
    assert r["seed"] == 41


@pytest.mark.parametrize("args, words", [
    (["run", "tracking", "--delay", "0"], "delay factor"),
    (["run", "tracking", "--delay", "-0.5"], "delay factor"),
    (["run", "tracking", "--delay", "abc"], "--delay"),
    (["run", "sinus"], "unknown protocol"),
    (["run", "tracking", "--controller", "pid"], "unknown controller"),
    (["run", "tracking", "--reps", "0"], "--reps"),
    (["run", "disturbance", "--amplitude", "5"], "would reach the"),
    (["run", "disturbance", "--amplitude", "-1"], "amplitude"),
    (["run", "tracking", "--driver", "usb"], "unknown driver"),
    # found by a bad-input sweep: these crashed (MemoryError, OverflowError), hung, or ran nothing with exit 0
    (["run", "tracking", "--delay", "1e9"], "not shorter than the 4 s run"),
    (["run", "disturbance", "--delay", "20"], "not shorter than the 4 s run"),
    (["run", "tracking", "--seed", "-5"], "seed must be in 0.."),
    (["run", "tracking", "--seed", "99999999999999999999999"], "seed must be in 0.."),
    (["run", "tracking", "--reps", "1000000000"], "--reps must be in 1..1000"),
    (["run", "tracking", "--delay", ","], "--delay has an empty item"),
    (["run", "tracking", "--delay", "1_0"], "--delay takes a number"),
    (["run", "tracking", "--delay", "1,,2"], "--delay has an empty item in '1,,2'"),
    (["run", "tracking", "--controller", ","], "--controller has an empty item"),
    (["campaign", "--out", "small.toml"], "not a directory"),
])
def test_run_bad_input_one_line_exit_2(cli, small, tmp_path, args, words):
    args = [str(small) if a == "small.toml" else a for a in args]
    code, _out, err = cli("--config", small, *args, "--archive", tmp_path / "a")
    assert code == 2, err
    assert_one_line_error(err)
    assert words in err
    # nothing was archived by a refused request
    if (tmp_path / "a").exists():
        assert open_archive(tmp_path / "a").runs().empty


@pytest.mark.slow  # measured >= 5 s on 2 cores; CI runs it
def test_bad_input_in_a_real_process(small, tmp_path):
    res = run_twomass("--config", small, "run", "tracking", "--delay", "-1", "--archive", tmp_path / "a")
    assert res.returncode == 2
    assert_one_line_error(res.stderr)
    assert res.stdout == ""


@pytest.mark.slow
def test_killed_campaign_resumes(small, tmp_path):
    root = tmp_path / "a"
    cmd = [sys.executable, "-m", "twomass", "--config", str(small), "campaign", "--archive", str(root), "--workers", "1", "--json"]
    proc = subprocess.Popen(cmd, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    deadline = time.time() + 240
    first = []
    while time.time() < deadline:
        if (root / MARKER).exists():  # written last when the archive is created, after its empty run index
            first = list(open_archive(root).runs(status="complete")["run_id"])
            if len(first) >= 3:
                break
        time.sleep(0.2)
    proc.send_signal(signal.SIGKILL)
    proc.wait()
    assert 3 <= len(first) < 12
    before = set(open_archive(root).runs(status="complete")["run_id"])
    res = subprocess.run(cmd, capture_output=True, text=True, timeout=600)
    assert res.returncode == 0, res.stderr[-2000:]
    doc = json.loads(res.stdout)
    a = open_archive(root)
    done = a.runs(status="complete")
    assert len(done) == 12  # every plan exactly once
    assert done["plan_key"].is_unique
    assert before <= set(done["run_id"])  # what was complete was not repeated
    skipped = [r for r in doc["runs"] if r.get("skipped")]
    assert len(skipped) == len(before)
    assert a.verify().ok
    assert len(doc["report"]["cells"]) == 36 and doc["report"]["missing"] == []


@pytest.mark.slow  # measured >= 5 s on 2 cores; CI runs it
def test_campaign_then_again_repeats_nothing(cli, small, tmp_path):
    code, out, err = cli("--config", small, "campaign", "--archive", tmp_path / "a", "--json")
    assert code == 0, err
    doc = json.loads(out)
    assert len(doc["runs"]) == 12 and not any(r.get("skipped") for r in doc["runs"])
    code, out, _ = cli("--config", small, "campaign", "--archive", tmp_path / "a", "--json")
    again = json.loads(out)
    assert all(r.get("skipped") for r in again["runs"])
    assert {r["run_id"] for r in again["runs"]} == {r["run_id"] for r in doc["runs"]}
    assert len(open_archive(tmp_path / "a").runs()) == 12


def test_report_and_campaign_refuse_to_write_into_the_archive(cli, small, tmp_path):
    # `report --out A/index` wrote report files among the index tables (exit 0)
    a = tmp_path / "a"
    code, _, err = cli("--config", small, "run", "tracking", "--controller", "fo", "--delay", "1", "--reps", "1", "--archive", a)
    assert code == 0, err
    before = {p: p.read_bytes() for p in a.rglob("*") if p.is_file() and p.name != ".lock"}
    for args in (["report", "--out", a / "index"], ["campaign", "--out", a / "runs" / "report"], ["report", "--out", a / "samples"]):
        code, _out, err = cli("--config", small, *args, "--archive", a)
        assert code == 2, err
        assert_one_line_error(err)
        assert "inside the archive" in err
    assert {p: p.read_bytes() for p in a.rglob("*") if p.is_file() and p.name != ".lock"} == before
    code, _out, err = cli("archive", "verify", "--archive", a)
    assert code == 0, err
