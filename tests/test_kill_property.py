"""A SIGKILL at any instant leaves an archive that ``gc`` and ``verify --deep`` make clean (issue 21, "A signal
never lands between a batch's writes"): a property test over real processes.

Four commands run as real processes on a short protocol -- ``run tracking --workers 2``, ``campaign``
(two workers), ``sweep SPEC`` (an embedded Dask cluster of two workers, keeping the worst runs) and
``identify all`` -- and each is SIGKILLed again and again at instants drawn uniformly over its measured
duration, into one archive per command so that the kills pile up their remains.  Two kills in three hit
only the command's own process (its workers then get SIGTERM from the kernel, ``PR_SET_PDEATHSIG``: the
issue's case), one in three its whole process group.  After each kill:

* no process of the command's session is left after 10 s;
* ``archive gc`` then ``archive verify --deep`` exit 0, and verify finds neither a problem (so every run the
  index calls complete holds every sample of its plan, and its MCAP, samples and index agree) nor a leftover;
* no run indexed before the kill is gone or changed, and no plan of a resuming command has two complete runs.

A resuming command (campaign, sweep) is killed twice on the same work -- the second time while it resumes --
and then given new work into the same archive (a campaign of another seed, a sweep of another name); one that
ends before its instant has done its work, and gets new work too.  At the end the command runs once more, to
its end: it exits 0, the resuming ones do only what is missing, and every plan has one complete run.

The instants come from ``random.Random(f"{seed}:{command}")`` with ``seed`` from ``TWOMASS_KILL_SEED``
(default 21), as fractions of the measured duration: a failure names the seed, the attempt, the fraction
and the instant, so ``TWOMASS_KILL_SEED=<seed>`` draws the same fractions again; ``TWOMASS_KILL_ROUNDS=n``
kills n times as often (a longer soak by hand).
"""

from __future__ import annotations

import json
import os
import random
import signal
import time
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path

import pyarrow.parquet as pq
import pytest

from .conftest import write_config
from .killing import (
    IDENTIFY,
    SHORT,
    SWEEP_POINTS,
    SWEEP_SPEC,
    describe,
    duplicated_plans,
    gc_then_verify,
    kill_session,
    lost_or_changed,
    one_error_line_or_nothing,
    run_states,
    runs,
    start,
    survivors_after,
    twomass_argv,
    wait_done,
)

pytestmark = pytest.mark.slow  # about five minutes of real processes on 2 cores: CI runs it

SEED = int(os.environ.get("TWOMASS_KILL_SEED", "21"))
ROUNDS = int(os.environ.get("TWOMASS_KILL_ROUNDS", "1"))
"""Each command's kills times this (CI runs one round)."""

KILLS_PER_GENERATION = 2
"""A resuming command is killed twice (the second time while it resumes), then gets new work: a new generation."""
GENERATIONS = 30
"""Configurations (campaign) and specs (sweep) written for the generations: more than any test gets through."""

@dataclass
class Command:
    """One command of the property: how it is called in generation ``g`` and how many kills it gets.

    A resuming command (campaign, sweep) skips what an earlier invocation completed; once an invocation ends
    before its kill, the next generation gives it work again (a campaign of another seed, a sweep of another
    name) -- into the same archive, whose remains keep piling up."""

    name: str
    kills: int
    resumes: bool
    argv: Callable[[Path, str], list[str]]
    """``argv(base, generation)``: the command line (``generation`` is ``"measure"`` for the measurement)."""
    setup: Callable[[Path], None] = field(default=lambda base: None)


def _setup_short(base: Path) -> None:
    write_config(base / "short.toml", SHORT)


def _setup_campaign(base: Path) -> None:
    for gen, seed in [("measure", 1000), *((str(g), 10 * g) for g in range(GENERATIONS))]:
        write_config(base / f"campaign-{gen}.toml", SHORT, {"protocol": {"seed": seed}})


def _setup_sweep(base: Path) -> None:
    _setup_short(base)
    for gen in ["measure", *map(str, range(GENERATIONS))]:
        (base / f"sweep-{gen}.toml").write_text(SWEEP_SPEC.format(name=f"kill-{gen}"))


def _setup_identify(base: Path) -> None:
    write_config(base / "identify.toml", SHORT, IDENTIFY)


COMMANDS = [
    Command("run", 10, False, lambda b, g: twomass_argv("--config", b / "short.toml", "run", "tracking", "--reps", 2, "--workers", 2,
                                                       "--archive", b / "A", "--json"), _setup_short),
    Command("campaign", 8, True, lambda b, g: twomass_argv("--config", b / f"campaign-{g}.toml", "campaign", "--workers", 2,
                                                           "--archive", b / "A", "--json"), _setup_campaign),
    Command("sweep", 5, True, lambda b, g: twomass_argv("--config", b / "short.toml", "sweep", b / f"sweep-{g}.toml", "--workers", 2,
                                                        "--batch-points", 8, "--keep-samples", 1, "--archive", b / "A", "--json"),
            _setup_sweep),
    Command("identify", 7, False, lambda b, g: twomass_argv("--config", b / "identify.toml", "identify", "all", "--archive", b / "A",
                                                            "--out", b / "identified.toml", "--json"), _setup_identify),
]
assert sum(c.kills for c in COMMANDS) >= 30  # the "at least 30 kills at random instants"


def _wait_until(s, instant_s: float) -> bool:
    """Sleep until ``instant_s`` after the start of ``s``; True if it ended by itself before."""
    while True:
        if s.proc.poll() is not None:
            return True
        left = s.t0 + instant_s - time.monotonic()
        if left <= 0:
            return False
        time.sleep(min(left, 0.02))


def _complete_run(s, argv: list[str], where: str, timeout_s: float = 300) -> dict:
    """Wait for ``s`` to end; it must exit 0 with no error line and no traceback; its ``--json`` document."""
    rc = wait_done(s, timeout_s)
    err = s.stderr()
    assert rc == 0 and one_error_line_or_nothing(err) is None and "error:" not in err, \
        f"{where}: {' '.join(map(str, argv))} exited {rc}:\n{err[-3000:]}"
    return json.loads(s.stdout())


def _check_resumed(cmd: Command, base: Path, gen: str, doc: dict, before: dict, where: str) -> None:
    """What the final, uninterrupted invocation must have done: every plan once, nothing twice."""
    df = runs(base / "A")
    new = df[~df["run_id"].isin(set(before))]
    if cmd.name in ("run", "identify"):  # no resume: every plan runs again, exactly once
        ids = [r["run_id"] for r in doc["runs"]] if cmd.name == "run" else list(doc["runs"])
        assert len(ids) == (12 if cmd.name == "run" else 13), where
        assert sorted(new["run_id"]) == sorted(ids), where
        assert (new["status"] == "complete").all() and new["plan_key"].is_unique, (where, new[["run_id", "status", "plan_key"]])
    elif cmd.name == "campaign":
        assert len(doc["runs"]) == 12 and all(r["status"] == "complete" for r in doc["runs"]), (where, doc["runs"])
        ids = {r["run_id"] for r in doc["runs"]}
        mine = df[df["run_id"].isin(ids)]
        (digest,) = set(mine["config_digest"])  # the seed is no part of it: it is in the plan keys
        done = df[(df["config_digest"] == digest) & (df["status"] == "complete") & df["plan_key"].isin(set(mine["plan_key"]))]
        assert len(done) == 12 and done["plan_key"].is_unique, (where, done[["run_id", "plan_key"]])
        assert (new["status"] == "complete").all() and set(new["run_id"]) <= ids, (where, new[["run_id", "status"]])
    else:  # sweep: every point once, the kept runs not archived twice
        assert doc["points"] == SWEEP_POINTS, (where, doc)
        table = pq.read_table(base / "A" / "sweeps" / f"kill-{gen}" / "points.parquet")
        keys = table.column("key").to_pylist()
        assert len(keys) == SWEEP_POINTS == len(set(keys)), where
        assert len(doc["kept"]) == 2 and {k["run_id"] for k in doc["kept"]} <= set(df["run_id"]), (where, doc["kept"])
    if cmd.resumes:
        assert duplicated_plans(base / "A") == {}, where


@pytest.mark.parametrize("cmd", COMMANDS, ids=[c.name for c in COMMANDS])
def test_a_kill_at_any_instant_leaves_an_archive_that_gc_and_verify_make_clean(cmd: Command, tmp_path: Path) -> None:
    base = tmp_path
    cmd.setup(base)
    logs = base / "logs"
    rng = random.Random(f"{SEED}:{cmd.name}")
    arch = base / "A"

    argv = cmd.argv(base, "measure")
    s = start(argv, logs, "measure")
    _complete_run(s, argv, f"seed {SEED}, {cmd.name}: the measurement")
    duration = time.monotonic() - s.t0
    assert gc_then_verify(arch) == []

    gen, kills, in_gen, attempts, history = 0, 0, 0, 0, []
    fresh = True  # no invocation of this generation ran yet: it has all its work before it
    want = cmd.kills * ROUNDS
    while kills < want:
        attempts += 1
        assert attempts <= 3 * want, f"seed {SEED}, {cmd.name}: {attempts} attempts for {kills} kills: {history}"
        fraction = rng.random()
        group = rng.random() < 1 / 3
        instant = fraction * duration
        where = (f"seed {SEED}, {cmd.name} attempt {attempts} (generation {gen}): SIGKILL to the "
                 f"{'process group' if group else 'parent'} at {instant:.2f} s = {fraction:.4f} of {duration:.2f} s")
        before = run_states(arch)
        argv = cmd.argv(base, str(gen))
        s = start(argv, logs, f"attempt-{attempts}")
        try:
            if _wait_until(s, instant):
                elapsed = time.monotonic() - s.t0
                rc = s.proc.returncode
                assert rc == 0 and one_error_line_or_nothing(s.stderr()) is None, f"{where}: ended first, exit {rc}:\n{s.stderr()[-3000:]}"
                history.append(f"{attempts}: ended at {elapsed:.2f} s, before {instant:.2f} s")
                if fresh:  # a whole invocation took this long: the typical duration is no longer than that
                    duration = min(duration, elapsed)
                if cmd.resumes:  # everything of this generation is done: the next one has work again
                    gen, in_gen, fresh = gen + 1, 0, True
            else:
                if group:
                    os.killpg(s.sid, signal.SIGKILL)
                else:
                    os.kill(s.sid, signal.SIGKILL)
                s.proc.wait(timeout=30)
                kills += 1
                history.append(f"{attempts}: killed at {instant:.2f} s ({'group' if group else 'parent'})")
                in_gen, fresh = in_gen + 1, not cmd.resumes
                if cmd.resumes and in_gen == KILLS_PER_GENERATION and kills < want:
                    gen, in_gen, fresh = gen + 1, 0, True
            left = survivors_after(s.sid)
            assert not left, f"{where}: processes alive 10 s after the kill: {describe(left)}"
        finally:
            kill_session(s.sid)
        bad = gc_then_verify(arch) + lost_or_changed(before, run_states(arch))
        if cmd.resumes:
            bad += [f"plan {k} has {n} complete runs" for k, n in duplicated_plans(arch).items()]
        assert not bad, f"{where}:\n" + "\n".join(bad)

    where = f"seed {SEED}, {cmd.name}: the resumed command (generation {gen}) after {history}"
    before = run_states(arch)
    argv = cmd.argv(base, str(gen))
    doc = _complete_run(start(argv, logs, "resume"), argv, where)
    assert gc_then_verify(arch) == [], where
    assert lost_or_changed(before, run_states(arch)) == [], where
    _check_resumed(cmd, base, str(gen), doc, before, where)
    print(f"{cmd.name}: seed {SEED}, measured {duration:.2f} s, {kills} kills in {attempts} attempts: {history}")
