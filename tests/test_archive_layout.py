"""The archive's layout has one home: ``sweeps/`` and ``report/`` are the archive's too.

No archive is created inside them, no output of another command goes into them (the report into its own
``report/``), and ``verify`` / ``gc`` see the temporary files a killed sweep or report leaves there -- but
leave them alone while their writer holds the directory's lock.
"""

from __future__ import annotations

import io
from contextlib import redirect_stderr, redirect_stdout

import pytest

from twomass.archive import open_archive
from twomass.archive.layout import LOCK, REPORT, SWEEPS, enclosing_archive
from twomass.archive.lock import hold_file, release_file
from twomass.cli.main import main
from twomass.errors import ArchiveError

from .conftest import assert_one_line_error


def _cli(*args):
    out, err = io.StringIO(), io.StringIO()
    with redirect_stdout(out), redirect_stderr(err):
        code = main([str(a) for a in args])
    return code, out.getvalue(), err.getvalue()


@pytest.fixture()
def arch(tmp_path):
    a = open_archive(tmp_path / "A", create=True)
    a.sweep_dir("s1").mkdir(parents=True)
    a.report_dir.mkdir()
    return a


@pytest.mark.parametrize("where", [SWEEPS, REPORT])
def test_no_archive_inside_sweeps_or_report(arch, where):
    inner = arch.root / where / "nested"
    with pytest.raises(ArchiveError, match=f"inside the {where} \\({where}/\\) of the archive"):
        open_archive(inner, create=True)
    assert not inner.exists()
    code, _, err = _cli("run", "tracking", "--controller", "fo", "--reps", "1", "--archive", inner)
    assert code == 2
    assert_one_line_error(err)


def test_outputs_are_refused_in_sweeps_and_report_but_the_report_writes_its_own(arch, tmp_path):
    assert enclosing_archive(arch.root / SWEEPS / "s1" / "x.csv") == (arch.root, f"sweeps ({SWEEPS}/)")
    assert enclosing_archive(arch.root / REPORT / "x", allow={REPORT}) is None
    for args in (["design", "--out", arch.root / SWEEPS / "d"], ["design", "--out", arch.root / REPORT / "d"],
                 ["identify", "ku", "--out", arch.root / REPORT / "id.toml", "--archive", tmp_path / "B"]):
        code, _, err = _cli(*args)
        assert code == 2, args
        assert_one_line_error(err)
        assert "refusing to write --out" in err
    assert not (tmp_path / "B").exists()
    with pytest.raises(Exception, match="sweeps"):
        arch.check_output_path(arch.root / SWEEPS / "s1" / "report")
    assert arch.check_output_path(arch.report_dir, allow={REPORT}) == arch.report_dir


def test_gc_and_verify_see_the_temporaries_of_a_killed_sweep_or_report(arch):
    chunk_tmp = arch.sweep_dir("s1") / "chunks" / ".a.parquet.x1y2.tmp"
    chunk_tmp.parent.mkdir()
    report_tmp = arch.report_dir / ".index.html.z3.tmp"
    for p in (chunk_tmp, report_tmp):
        p.write_bytes(b"half")
    keep = arch.report_dir / "index.html"
    keep.write_text("a report")
    # while their writers hold the directories' locks, the files are being written: listed, kept
    fds = [(hold_file(d / LOCK, wait=False), d / LOCK) for d in (arch.sweep_dir("s1"), arch.report_dir)]
    rep = arch.verify()
    assert rep.ok
    listed = {x["file"]: x for x in rep.leftovers}
    assert listed[f"{SWEEPS}/s1/chunks/{chunk_tmp.name}"]["removable"] is False
    assert "being written (the sweep 's1' is running)" in listed[f"{SWEEPS}/s1/chunks/{chunk_tmp.name}"]["problem"]
    assert listed[f"{REPORT}/{report_tmp.name}"]["removable"] is False
    assert arch.gc() == [] and chunk_tmp.exists() and report_tmp.exists()
    for fd, path in fds:
        release_file(fd, path)
    # their writers gone: leftovers of killed writes, which gc removes (and nothing else)
    rep = arch.verify()
    assert all(x["removable"] for x in rep.leftovers) and len(rep.leftovers) == 2
    assert sorted(arch.gc()) == sorted([f"{REPORT}/{report_tmp.name}", f"{SWEEPS}/s1/chunks/{chunk_tmp.name}"])
    assert not chunk_tmp.exists() and not report_tmp.exists() and keep.read_text() == "a report"
    assert arch.verify().leftovers == []
