"""The many-repetitions bench's own steps (twomass.bench.scale): real processes, numbers or a clear failure."""

from __future__ import annotations

import os

import pytest

from twomass.bench.scale import reps_numbers, run_reps

pytestmark = pytest.mark.slow  # two twomass processes of a few seconds each: CI runs them


def test_run_reps_measures_a_real_command_through_its_wrapper(tmp_path):
    got = run_reps(tmp_path / "a", 2)
    assert len(list((tmp_path / "a" / "runs").glob("*.mcap"))) == 2  # the command ran to its end: it was not ended early
    assert got["runs_per_s"] == pytest.approx(2 / got["wall_s"]) and got["wall_s"] > 0
    assert 50 < got["peak_rss_MB"] < 4000  # a Python process with numpy and pyarrow, as getrusage counts it


def test_a_failed_step_is_an_error_not_a_number(tmp_path):
    bad = tmp_path / "file"
    bad.write_text("not an archive")
    with pytest.raises(RuntimeError, match=r"run --reps 2 exited 2: error: "):
        run_reps(bad, 2, env={**os.environ})


def test_the_bench_goes_on_and_says_why_when_the_repetitions_fail(tmp_path):
    (tmp_path / "reps-10").write_text("a file where the archive should go")
    got = reps_numbers(tmp_path)
    assert set(got) == {"reps_error"} and "run --reps 10 exited 2: error: " in str(got["reps_error"])
