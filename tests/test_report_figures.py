"""Figures drawn once per content (the figure cache), thinned for drawing only, and the evaluation's stale check."""

from __future__ import annotations

import errno
import hashlib
import json
import os
import shutil
import subprocess
import sys
import warnings
from pathlib import Path

import numpy as np
import pandas as pd
import pytest

from twomass import cachestore
from twomass.archive import open_archive
from twomass.config import load_config
from twomass.errors import TwomassWarning
from twomass.evaluate.evaluation import evaluate_archive, metrics_table, stale_runs
from twomass.evaluate.metrics import METRICS_VERSION
from twomass.files import untrusted_reason
from twomass.report import figcache
from twomass.report.build import build_report
from twomass.report.figcache import MANIFEST, FigureJob, figure_key, produce
from twomass.report.figures import envelope, plain_power

TIME_FIGURES = ("disturbance_response", "setpoint_response", "setpoint_control")
DESIGN_FIGURES = ("bode_open_loop", "feedforward_magnitude", "disturbance_sensitivity")


# ------------------------------------------------------------------ thinning for drawing
def test_envelope_keeps_every_bins_extremes_and_the_ends():
    rng = np.random.default_rng(1)
    n, bins = 100_003, 1000
    t = np.arange(n) * 2e-4
    y = np.sin(t * 40) + 0.1 * rng.standard_normal(n)
    tx, yx = envelope(t, y, bins)
    width = -(-n // bins)  # samples per bin
    nb = -(-n // width)  # bins (at most ``bins``)
    assert nb <= bins and len(tx) == len(yx) and nb <= len(yx) <= 2 * nb + 2
    assert (tx[0], tx[-1]) == (t[0], t[-1]) and np.all(np.diff(tx) > 0)  # in order, the ends kept
    for b in (0, 17, 500, nb - 1):  # the first, inner and the last (short) bins
        lo, hi = b * width, min(n, (b + 1) * width)
        kept = yx[(tx >= t[lo]) & (tx <= t[hi - 1])]
        assert kept.min() == y[lo:hi].min() and kept.max() == y[lo:hi].max()
    assert set(yx) <= set(y)  # samples only, nothing interpolated
    assert yx.max() == y.max() and yx.min() == y.min()


def test_envelope_leaves_short_series_and_keeps_gaps():
    t = np.arange(30.0)
    x, y = envelope(t, np.ones(30), bins=10)
    assert x is t and np.array_equal(y, np.ones(30))
    y = np.ones(10_000)
    y[5000:5100] = np.nan
    tx, yx = envelope(np.arange(10_000.0), y, bins=100)
    assert np.isnan(yx).any() and tx[np.isnan(yx)][0] == 5000.0  # the gap's first sample stays: the line breaks there


def test_plain_log_labels():
    assert plain_power(r"$\mathdefault{10^{-2}}$") == "10⁻²"
    assert plain_power(r"$\mathdefault{10^{3}}$") == "10³"
    assert plain_power(r"$\mathdefault{2\times10^{1}}$") == "2×10¹"
    assert plain_power(r"$\mathdefault{-10^{12}}$") == "−10¹²"
    assert plain_power(r"$\mathdefault{1}$") == "1"
    assert plain_power("") == "" and plain_power(r"$C_\infty$") == r"$C_\infty$"  # anything else unchanged



def test_save_solves_the_layout_once_and_draws_what_savefig_with_the_layout_on_draws(tmp_path):
    """:func:`save` runs the constrained layout by itself (no draw without output), freezes it and writes both files, each
    drawn once; the PNG is pixel for pixel
    what matplotlib's own ``savefig`` with the layout engine on writes (which solves it again in each draw)."""
    from matplotlib.image import imread

    from twomass.report.figures import PNG_DPI, new_figure, plain_log_ticks, save

    def draw():
        fig = new_figure(figsize=(6.4, 5.2), layout="constrained")
        ax_m, ax_p = fig.subplots(2, 1, sharex=True)
        w = np.logspace(-2, 3, 400)
        ax_m.loglog(w, 1e3 / (1 + (w / 2.0) ** 2), label=r"$|G(j\omega)|$")
        ax_p.semilogx(w, -np.degrees(np.arctan(w)))
        ax_m.set_ylabel("magnitude [m/V]")
        ax_p.set_xlabel(r"frequency $\omega$ [rad/s]")
        ax_m.legend()
        ax_m.grid(True, which="both")
        ax_m.set_title("a long title, which the layout must make room for")
        plain_log_ticks(ax_m)
        return fig

    fig = draw()
    solved, drawn = [], []
    engine, fig_draw = fig.get_layout_engine(), fig.draw
    run = engine.execute
    engine.execute = lambda f: (solved.append(1), run(f))[1]
    fig.draw = lambda renderer: (drawn.append(1), fig_draw(renderer))[1]
    png, pdf = save(fig, tmp_path / "ours", "f")
    assert solved == [1] and fig.get_layout_engine() is None  # solved once, then frozen
    assert drawn == [1, 1]  # one draw per file, none without output
    assert pdf.read_bytes().startswith(b"%PDF") and pdf.stat().st_size > 1000
    theirs = tmp_path / "theirs.png"
    draw().savefig(theirs, format="png", dpi=PNG_DPI)
    a, b = imread(png), imread(theirs)
    assert a.shape == b.shape == (round(5.2 * PNG_DPI), round(6.4 * PNG_DPI), 4)
    assert np.array_equal(a, b)

# ------------------------------------------------------------------ the cache itself
class _Fig:
    """A fake figure: counts its renders, writes a PNG and a PDF that hold its content."""

    def __init__(self, stem: str, content: str) -> None:
        self.stem, self.content, self.calls = stem, content, 0

    def job(self, **kw) -> FigureJob:
        return FigureJob(self.stem, figure_key(self.stem, {"content": self.content}), self.render, **kw)

    def render(self, out: Path) -> list[Path]:
        self.calls += 1
        paths = [out / f"{self.stem}.png", out / f"{self.stem}.pdf"]
        for p in paths:
            p.write_text(f"{self.content} {self.calls}")
        return paths


def test_cache_skips_what_did_not_change_and_redraws_what_did(tmp_path, empty_store, monkeypatch):
    figcache.forget()
    a, b = _Fig("a", "one"), _Fig("b", "two")
    first = produce([a.job(), b.job()], tmp_path, workers=1)
    assert first.rendered == ["a", "b"] and (a.calls, b.calls) == (1, 1)
    assert [p.name for p in first.files] == ["a.png", "a.pdf", "b.png", "b.pdf"]
    doc = json.loads((tmp_path / MANIFEST).read_text())
    assert set(doc["figures"]) == {"a", "b"} and doc["figures"]["a"]["key"] == a.job().key

    again = produce([a.job(), b.job()], tmp_path, workers=1)
    assert again.rendered == [] and again.reused == ["a", "b"] and (a.calls, b.calls) == (1, 1)
    assert again.files == first.files and (tmp_path / "a.png").read_text() == "one 1"

    b.content = "two, changed"  # an input of b changed: b alone is drawn again
    third = produce([a.job(), b.job()], tmp_path, workers=1)
    assert third.rendered == ["b"] and third.reused == ["a"] and (a.calls, b.calls) == (1, 2)
    assert (tmp_path / "b.pdf").read_text() == "two, changed 2"

    (tmp_path / "a.pdf").write_text("edited by hand")  # a file that is not what was drawn is written again: from memory
    fourth = produce([a.job(), b.job()], tmp_path, workers=1)
    assert fourth.copied == ["a"] and fourth.reused == ["b"] and a.calls == 1 and (tmp_path / "a.pdf").read_text() == "one 1"
    figcache.forget()  # a new process: restored from the store, not drawn
    (tmp_path / "a.png").unlink()
    assert produce([a.job()], tmp_path, workers=1).restored == ["a"] and a.calls == 1
    assert (tmp_path / "a.png").read_text() == "one 1"
    figcache.forget()  # a new process without a store: drawn again
    monkeypatch.setenv(figcache.STORE_ENV, "")
    (tmp_path / "a.png").unlink()
    assert figcache.store_dir() is None
    assert produce([a.job()], tmp_path, workers=1).rendered == ["a"] and a.calls == 2


def test_cache_writes_from_memory_into_another_directory(tmp_path, empty_store):
    figcache.forget()
    a = _Fig("a", "memory")
    produce([a.job()], tmp_path / "one", workers=1)
    other = produce([a.job()], tmp_path / "two", workers=1)
    assert other.copied == ["a"] and other.rendered == [] and a.calls == 1
    assert (tmp_path / "two" / "a.png").read_bytes() == (tmp_path / "one" / "a.png").read_bytes()
    assert produce([a.job()], tmp_path / "two", workers=1).reused == ["a"]  # and recorded there
    figcache.forget()
    assert produce([a.job()], tmp_path / "three", workers=1).restored == ["a"] and a.calls == 1  # the store
    assert (tmp_path / "three" / "a.png").read_bytes() == (tmp_path / "one" / "a.png").read_bytes()
    assert produce([a.job()], tmp_path / "four", workers=1).copied == ["a"]  # restored once, then in memory again


def test_the_store_is_used_only_where_every_file_is_as_recorded(tmp_path, empty_store):
    """An entry with a changed, missing or extra-named file, a foreign format or another key is drawn anew
    (and replaced); a store that cannot be written only means drawing again."""
    a = _Fig("a", "stored")
    key = a.job().key
    figcache.forget()
    produce([a.job()], tmp_path / "one", workers=1)
    entry = empty_store / key
    assert sorted(p.name for p in entry.iterdir()) == ["a.pdf", "a.png", "entry.json"]
    assert json.loads((entry / "entry.json").read_text())["key"] == key
    spoil = [lambda: (entry / "a.pdf").write_text("one 1 but edited"),
             lambda: os.remove(entry / "a.png"),
             lambda: (entry / "entry.json").write_text("{not json"),
             lambda: (entry / "entry.json").write_text(json.dumps({"format": 99, "key": key, "files": []})),
             lambda: (entry / "entry.json").write_text(json.dumps(
                 {"format": figcache.STORE_FORMAT, "key": key, "files": [["../a.png", "x"]]}))]
    for i, damage in enumerate(spoil):
        damage()
        figcache.forget()
        done = produce([a.job()], tmp_path / f"d{i}", workers=1)
        assert done.rendered == ["a"] and done.restored == [], i
        assert a.calls == i + 2 and (tmp_path / f"d{i}" / "a.pdf").read_text() == f"stored {i + 2}"
        figcache.forget()  # the entry was replaced by what was just drawn: good again
        assert produce([a.job()], tmp_path / f"r{i}", workers=1).restored == ["a"], i
    figcache.forget()
    shutil.rmtree(empty_store)
    empty_store.parent.mkdir(parents=True, exist_ok=True)
    empty_store.write_text("a file where the store's directory should be")  # cannot be written
    b = _Fig("b", "nowhere")
    assert produce([b.job()], tmp_path / "b", workers=1).rendered == ["b"]
    figcache.forget()
    assert produce([b.job()], tmp_path / "b2", workers=1).rendered == ["b"] and b.calls == 2


def _forge(entry: Path, name: str, forged: bytes) -> None:
    """Replace a stored file and its sha256 in ``entry.json``: what whoever can write the store can do."""
    doc = json.loads((entry / "entry.json").read_text())
    (entry / name).write_bytes(forged)
    doc["files"] = [[n, hashlib.sha256(forged).hexdigest() if n == name else sha] for n, sha in doc["files"]]
    (entry / "entry.json").write_text(json.dumps(doc))


@pytest.mark.parametrize("who", ["others", "group", "entry", "file", "owner"])
def test_a_store_that_others_can_write_is_not_trusted(tmp_path, empty_store, who):
    """A forged entry (file and checksum replaced) is shown from the user's own store -- their business -- but
    never from one that others can write or that another user owns: the figure is drawn anew, said once."""
    a = _Fig("a", "trusted")
    figcache.forget()
    produce([a.job()], tmp_path / "one", workers=1)
    entry = empty_store / a.job().key
    _forge(entry, "a.png", b"forged")
    figcache.forget()
    assert produce([a.job()], tmp_path / "own", workers=1).restored == ["a"]  # the user's own 0755 store
    assert (tmp_path / "own" / "a.png").read_bytes() == b"forged"
    if who == "owner":
        if os.geteuid() != 0:
            pytest.skip("chown to another user needs root")
        os.chown(empty_store, 65534, 65534)
    else:
        target = {"others": empty_store, "group": empty_store, "entry": entry, "file": entry / "a.png"}[who]
        target.chmod(target.stat().st_mode | (0o020 if who == "group" else 0o002))
    cachestore._DISTRUSTED.clear()
    whole_store = who in ("others", "group", "owner")
    with warnings.catch_warnings(record=True) as seen:
        warnings.simplefilter("always")
        for i in range(2 if whole_store else 1):
            figcache.forget()
            done = produce([a.job()], tmp_path / f"shared{i}", workers=1)
            assert done.restored == [] and done.rendered == ["a"], who
            assert (tmp_path / f"shared{i}" / "a.png").read_bytes() == f"trusted {i + 2}".encode()
    said = [str(w.message) for w in seen if issubclass(w.category, TwomassWarning)]
    assert len(said) == 1 and said[0].startswith("figure store not used: ") and "drawn anew" in said[0], said
    assert ("another user" in said[0]) if who == "owner" else ("writable by" in said[0])
    if whole_store:  # nothing is written into an untrusted store either
        assert (entry / "a.png").read_bytes() == b"forged"
    else:  # the loose entry was replaced by what was drawn, with this user's modes
        assert (entry / "a.png").read_bytes() == b"trusted 2" and untrusted_reason(entry / "a.png") is None


def test_the_store_keeps_the_most_recently_used_entries_within_its_size(tmp_path, empty_store):
    figs = [_Fig(s, s * 1000) for s in "abcd"]
    figcache.forget()
    for f in figs:
        produce([f.job()], tmp_path / f.stem, workers=1)
    entries = {f.stem: empty_store / f.job().key for f in figs}
    size = sum(p.stat().st_size for p in entries["a"].iterdir())
    for i, f in enumerate(figs):  # distinct mtimes; "a" is then used again: the most recent
        os.utime(entries[f.stem], (1e9 + i, 1e9 + i))
    figcache.forget()
    assert produce([figs[0].job()], tmp_path / "again", workers=1).restored == ["a"]
    stale = empty_store / ".tmp-0123456789ab-x1y2"
    stale.mkdir()
    os.utime(stale, (1e9, 1e9))
    figcache._prune(empty_store, max_bytes=int(2.5 * size))
    assert sorted(p.name for p in empty_store.iterdir()) == sorted([entries[s].name for s in ("a", "d")] + ["CACHEDIR.TAG"])  # b, c oldest


def test_the_store_prunes_only_its_own_entries_and_only_where_it_is_marked(tmp_path, empty_store):
    """TWOMASS_CACHE_DIR pointed at a directory that had a figures/ of the user's: nothing of theirs goes."""
    theirs = [empty_store / "my_paper_plots", empty_store / ("0" * 64 + "-notes"), empty_store / ".tmp-old"]
    for d in theirs:
        d.mkdir(parents=True)
        (d / "fig1.png").write_bytes(b"x" * 200_000)
        os.utime(d, (1e9, 1e9))  # older than anything the store writes
    (empty_store / "plot.png").write_bytes(b"y" * 100)
    figcache.forget()
    a = _Fig("a", "mine")
    produce([a.job()], tmp_path / "one", workers=1)
    assert (empty_store / "CACHEDIR.TAG").read_text().startswith("Signature: 8a477f597d28d172789f06886806bc55")
    figcache._prune(empty_store, max_bytes=0)  # over the limit whatever it holds: every entry of the store goes
    assert sorted(p.name for p in empty_store.iterdir()) == sorted([d.name for d in theirs] + ["plot.png", "CACHEDIR.TAG"])
    produce([_Fig("b", "mine too").job()], tmp_path / "two", workers=1)
    (empty_store / "CACHEDIR.TAG").unlink()  # not marked as the store: prune touches nothing
    figcache._prune(empty_store, max_bytes=0)
    assert len([p for p in empty_store.iterdir() if figcache._KEY.fullmatch(p.name)]) == 1


class _Full(_Fig):
    """A figure whose drawing finds the disk full."""

    def render(self, out: Path) -> list[Path]:
        self.calls += 1
        raise OSError(errno.ENOSPC, "No space left on device")


def test_a_drawing_that_fails_in_a_worker_is_raised_not_drawn_again_here(tmp_path, empty_store):
    """Only a pool that cannot start (or dies) makes the figures be drawn in this process: a worker's own error
    (a full disk) is raised at once; drawing everything again here would double the time for the same error."""
    figcache.forget()
    figs = [_Full("a", "x"), _Full("b", "y")]
    with pytest.raises(OSError) as info:
        produce([f.job() for f in figs], tmp_path, workers=2)
    assert info.value.errno == errno.ENOSPC
    assert [f.calls for f in figs] == [0, 0]  # drawn in the forked workers only: this process's counts never moved
    assert not list(empty_store.glob("*/entry.json"))


def test_dist_version_is_what_the_metadata_says():
    from importlib.metadata import version

    for name in ("matplotlib", "control", "slycot", "numpy", "scipy"):
        assert figcache.dist_version(name) == version(name), name
    assert figcache.dist_version("no_such_distribution_here") == "unknown"


def test_a_figure_that_could_not_draw_everything_is_not_kept(tmp_path):
    figcache.forget()
    a = _Fig("a", "partial")
    job = a.job()
    job.prepare = lambda: setattr(job, "cacheable", False)
    assert produce([job], tmp_path, workers=1).rendered == ["a"]
    assert "a" not in json.loads((tmp_path / MANIFEST).read_text())["figures"]
    assert produce([a.job()], tmp_path, workers=1).rendered == ["a"] and a.calls == 2


def test_forked_workers_draw_the_same_files(tmp_path):
    figcache.forget()
    figs = [_Fig(s, s * 3) for s in "abc"]
    done = produce([f.job() for f in figs], tmp_path, workers=2)
    assert done.rendered == ["a", "b", "c"]
    assert [p.name for p in done.files] == ["a.png", "a.pdf", "b.png", "b.pdf", "c.png", "c.pdf"]
    assert (tmp_path / "c.pdf").read_text() == "ccc 1"  # drawn in a worker: the count there, not here
    assert produce([f.job() for f in figs], tmp_path, workers=2).reused == ["a", "b", "c"]


# ------------------------------------------------------------------ the drawing process
class _Where(_Fig):
    """A fake figure that writes where (pid) and when (monotonic clock) it was drawn; ``die`` kills a drawing
    process other than ``home`` (SIGKILL: the OOM killer) instead of drawing."""

    def __init__(self, stem: str, content: str, die: bool = False) -> None:
        super().__init__(stem, content)
        self.home, self.die = os.getpid(), die

    def render(self, out: Path) -> list[Path]:
        import signal
        import time

        if self.die and os.getpid() != self.home:
            os.kill(os.getpid(), signal.SIGKILL)
        self.calls += 1
        p = out / f"{self.stem}.png"
        p.write_text(json.dumps({"pid": os.getpid(), "t": time.monotonic()}))
        return [p]


def _drawn(path: Path) -> dict:
    return json.loads(path.read_text())


def _gone(pid: int, timeout_s: float = 10.0) -> bool:
    """Whether ``pid`` has ended (gone, or a zombie nobody reaped yet) within ``timeout_s``."""
    import time

    end = time.monotonic() + timeout_s
    while time.monotonic() < end:
        try:
            with open(f"/proc/{pid}/stat") as f:
                if f.read().rsplit(")", 1)[1].split()[0] == "Z":
                    return True
        except FileNotFoundError:
            return True
        time.sleep(0.05)
    return False


def test_the_drawing_process_draws_ahead_and_produce_takes_what_it_drew(tmp_path, empty_store):
    """Figures handed to ``drawing`` are drawn at once, elsewhere, while this process goes on; ``produce`` takes
    them from there (and hands it the rest); the drawing process and its helpers end with the block."""
    import time

    figcache.forget()
    a, b, c = _Where("a", "1"), _Where("b", "2"), _Where("c", "3")
    with figcache.drawing([a.job(), b.job()], workers=2, background=True):
        batch = figcache._ACTIVE[-1].ahead[a.job().key][0]
        end = time.monotonic() + 120
        while not batch.done() and time.monotonic() < end:  # this process "works" meanwhile
            time.sleep(0.05)
        asked = time.monotonic()
        done = produce([a.job(), b.job(), c.job()], tmp_path, workers=2)
        assert done.rendered == ["a", "b", "c"] and [p.name for p in done.files] == ["a.png", "b.png", "c.png"]
        got = {s: _drawn(tmp_path / f"{s}.png") for s in "abc"}
        assert got["a"]["t"] < asked and got["b"]["t"] < asked  # drawn ahead, before produce asked
        assert got["a"]["pid"] == got["b"]["pid"] != os.getpid()  # background: by the drawing process alone
        assert (a.calls, b.calls, c.calls) == (0, 0, 0)  # nothing drawn here
        two = produce([_Where("d", "4").job(), _Where("e", "5").job()], tmp_path / "two", workers=2)
        pids = {_drawn(p)["pid"] for p in two.files}
        assert len(pids) == 2 and os.getpid() not in pids  # a batch someone waits for: shared with a helper
    drawers = pids | {got["a"]["pid"]}
    assert all(_gone(pid) for pid in drawers)
    assert produce([a.job(), b.job(), c.job()], tmp_path, workers=2).reused == ["a", "b", "c"]


def test_what_is_in_the_store_is_not_drawn_ahead(tmp_path, empty_store):
    figcache.forget()
    a = _Where("a", "stored")
    produce([a.job()], tmp_path / "one", workers=1)
    figcache.forget()
    with figcache.drawing([a.job()], workers=2):
        assert not figcache._ACTIVE  # nothing to draw: no drawing process
        assert produce([a.job()], tmp_path / "two", workers=2).restored == ["a"]


def test_a_drawing_process_that_dies_leaves_its_figures_to_this_one(tmp_path, empty_store):
    figcache.forget()
    import time

    a, b = _Where("a", "x", die=True), _Where("b", "y", die=True)
    with figcache.drawing([a.job()], workers=2, background=True):
        batch = figcache._ACTIVE[-1].ahead[a.job().key][0]
        end = time.monotonic() + 120
        while not batch.done() and time.monotonic() < end:  # it died drawing a: b is handed to a pool that is gone
            time.sleep(0.05)
        done = produce([a.job(), b.job()], tmp_path, workers=2)
    assert done.rendered == ["a", "b"]
    assert {_drawn(p)["pid"] for p in done.files} == {os.getpid()}  # the drawing process died: drawn here
    assert (a.calls, b.calls) == (1, 1)


def test_a_figure_that_cannot_be_sent_is_drawn_here(tmp_path):
    figcache.forget()
    where: list[int] = []

    def render(out: Path) -> list[Path]:  # a closure: cannot be pickled
        where.append(os.getpid())
        (out / "z.png").write_bytes(b"z")
        return [out / "z.png"]

    done = produce([FigureJob("z", figure_key("z", {"v": 1}), render)], tmp_path, workers=2)
    assert done.rendered == ["z"] and where == [os.getpid()] and (tmp_path / "z.png").read_bytes() == b"z"


def test_split_balances_the_drawing_costs():
    assert figcache._split([1.0, 0.6, 1.0, 0.2], 2) == [[0, 1], [2, 3]]  # 1.6 and 1.2: longest first, into the least loaded
    assert figcache._split([0.5], 3) == [[0], [], []]
    assert sorted(i for g in figcache._split([0.3] * 7, 2) for i in g) == list(range(7))


@pytest.mark.slow  # draws the six figures in a report process, then again here (about 8 s on 2 cores); CI runs it
def test_a_report_s_figures_drawn_ahead_elsewhere_are_those_drawn_here(tmp_path, empty_store):
    """``twomass report``'s way: the design figures drawn ahead in the drawing process, the time responses handed to
    it; the report's own process never imports matplotlib, and every PNG is pixel for pixel what drawing here gives."""
    from matplotlib.image import imread

    cfg = load_config(overrides={"protocol": {"repetitions": 1}})
    a = _archive(tmp_path / "a", cfg, delays=(0.9, 1.0))
    cfg_file = tmp_path / "cfg.toml"
    cfg_file.write_text(cfg.to_toml())
    script = (
        "import json, sys\n"
        "from twomass.archive import open_archive\n"
        "from twomass.config import load_config\n"
        "from twomass.report.build import build_report\n"
        "from twomass.report.designfigs import drawing_ahead\n"
        f"cfg = load_config([{str(cfg_file)!r}])\n"
        "with drawing_ahead(cfg):\n"
        f"    rep = build_report(cfg, open_archive({str(a.root)!r}), {str(tmp_path / 'there')!r}, workers=2)\n"
        "print(json.dumps({'rendered': rep.figures.rendered, 'mpl': 'matplotlib' in sys.modules}))\n"
    )
    r = subprocess.run([sys.executable, "-c", script], capture_output=True, text=True, timeout=300,
                       env={**os.environ, figcache.STORE_ENV: str(tmp_path / "store")})
    assert r.returncode == 0, r.stderr
    there = json.loads(r.stdout)
    assert sorted(there["rendered"]) == sorted(DESIGN_FIGURES + TIME_FIGURES) and there["mpl"] is False
    figcache.forget()
    here = build_report(cfg, a, tmp_path / "here", workers=1)
    assert sorted(here.figures.rendered) == sorted(DESIGN_FIGURES + TIME_FIGURES)
    for stem in DESIGN_FIGURES + TIME_FIGURES:
        x, y = imread(tmp_path / "there" / f"{stem}.png"), imread(tmp_path / "here" / f"{stem}.png")
        assert x.shape == y.shape and np.array_equal(x, y), stem
        assert (tmp_path / "there" / f"{stem}.pdf").read_bytes()[:5] == b"%PDF-"


def test_the_key_covers_the_drawing_code():
    k = figure_key("x", {"v": 1})
    assert figure_key("x", {"v": 1}) == k and figure_key("x", {"v": 2}) != k and figure_key("y", {"v": 1}) != k
    assert figure_key("x", {"v": 1}, ("report/figures.py", "design")) != k


# ------------------------------------------------------------------ in the report
def _archive(root: Path, cfg, delays=(0.9, 1.0, 1.1), samples: int = 400):
    """Complete runs of both protocols and controllers at ``delays``, with the configuration's digest (one repetition)."""
    a = open_archive(root, create=True)
    _add_runs(a, cfg, delays, samples)
    return a


def _add_runs(a, cfg, delays, samples: int = 400) -> None:
    k = np.arange(samples)
    Ts = cfg.rig.Ts_s
    for proto in ("tracking", "disturbance"):
        for ctrl in ("fo", "hinf"):
            for f in delays:
                meta = {"protocol": proto, "controller": ctrl, "delay_factor": f, "repetition": 1, "seed": 1, "driver": "sim",
                        "Ts_s": Ts, "eval_start_s": 0.0, "eval_stop_s": samples * Ts, "config_digest": cfg.digest()}
                with a.begin_run(meta) as w:
                    w.append({"k": k, "t_s": k * Ts, "r_m": np.full(samples, 0.01), "y_m": 0.01 + 1e-4 * f * np.sin(k / 9.0),
                              "u_V": 4.2 + 0.1 * np.cos(k / 7.0), "u_ff_V": np.zeros(samples), "d_V": np.zeros(samples)})


@pytest.mark.slow  # draws the six figures twice (measured >= 5 s on 2 cores); CI runs it
def test_report_redraws_only_the_figures_whose_runs_changed(tmp_path, empty_store):
    cfg = load_config(overrides={"protocol": {"repetitions": 1}})
    a = _archive(tmp_path / "a", cfg, delays=(0.9, 1.0))
    out = tmp_path / "rep"
    figcache.forget()
    first = build_report(cfg, a, out, workers=2)
    assert sorted(first.figures.rendered) == sorted(DESIGN_FIGURES + TIME_FIGURES)
    stamps = {p: Path(p).stat().st_mtime_ns for p in first.files if p.endswith((".png", ".pdf"))}
    assert len(stamps) == 12
    table = (out / "table.json").read_text()

    again = build_report(cfg, a, out)
    assert again.figures.rendered == [] and sorted(again.figures.reused) == sorted(DESIGN_FIGURES + TIME_FIGURES)
    assert {p: Path(p).stat().st_mtime_ns for p in stamps} == stamps  # not one file written again
    assert again.files == first.files and (out / "table.json").read_text() == table
    assert (out / "index.html").read_text().count("data:image/png;base64,") == 6

    _add_runs(a, cfg, (1.1,))  # new runs at 1.1 tau_n: the set-point figures show them, the rest does not change
    third = build_report(cfg, a, out)
    assert sorted(third.figures.rendered) == ["setpoint_control", "setpoint_response"]
    assert sorted(third.figures.reused) == sorted((*DESIGN_FIGURES, "disturbance_response"))
    assert Path(out / "bode_open_loop.png").stat().st_mtime_ns == stamps[str(out / "bode_open_loop.png")]
    new = set(a.runs(delay_factor=1.1)["run_id"])
    shown = (out / "index.md").read_text()
    assert all(r in shown for r in new if "tracking" in r)


@pytest.mark.slow  # draws the six figures once, then a report process (measured ~5 s on 2 cores); CI runs it
def test_a_report_into_a_new_directory_restores_every_figure_without_the_control_toolbox(tmp_path, empty_store):
    """What made a cold report over 1000 runs take 4.5 s: the design figures were drawn again (importing
    python-control, designing both controllers).  With the store they are restored, byte for byte."""
    cfg = load_config(overrides={"protocol": {"repetitions": 1}})
    a = _archive(tmp_path / "a", cfg, delays=(0.9, 1.0))
    figcache.forget()
    first = build_report(cfg, a, tmp_path / "one", workers=2)
    assert sorted(first.figures.rendered) == sorted(DESIGN_FIGURES + TIME_FIGURES)
    cfg_file = tmp_path / "cfg.toml"
    cfg_file.write_text(cfg.to_toml())
    code = ("import sys, json; from twomass.cli.main import main; "
            f"rc = main(['--config', {str(cfg_file)!r}, 'report', '--archive', {str(a.root)!r}, '--out', {str(tmp_path / 'two')!r}]); "
            "print(json.dumps([rc, sorted(m for m in ('control', 'scipy.signal', 'slycot') if m in sys.modules)]))")
    r = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True)
    assert json.loads(r.stdout.splitlines()[-1]) == [0, []]
    for p in first.files:
        if p.endswith((".png", ".pdf")):
            assert (tmp_path / "two" / Path(p).name).read_bytes() == Path(p).read_bytes(), p
    manifest = json.loads((tmp_path / "two" / MANIFEST).read_text())["figures"]
    assert sorted(manifest) == sorted(DESIGN_FIGURES + TIME_FIGURES)


@pytest.mark.slow  # 1 s of drawing on 2 cores: CI runs it
def test_report_figures_of_an_unreadable_run_are_not_kept(tmp_path, empty_store):
    from twomass.report.build import _run_figures

    cfg = load_config(overrides={"protocol": {"repetitions": 1, "delay_factors": [1.0]}})
    a = _archive(tmp_path / "a", cfg, delays=(1.0,), samples=200)
    evaluate_archive(a)
    m = metrics_table(a)
    victim = a.runs(protocol="disturbance", controller="fo").iloc[0]
    (a.root / victim["samples_file"]).write_bytes(b"not parquet")
    figcache.forget()
    files, shown = _run_figures(cfg, a, m, ("sim",), tmp_path / "figs", workers=1)
    assert victim["run_id"] not in shown and len(shown) == 3  # the other disturbance run and both tracking runs
    assert {p.name for p in files} >= {"disturbance_response.png", "setpoint_response.png"}
    kept = json.loads((tmp_path / "figs" / MANIFEST).read_text())["figures"]
    assert "disturbance_response" not in kept and "setpoint_response" in kept


# ------------------------------------------------------------------ the evaluation's stale check
def test_stale_runs_for_the_whole_index_at_once():
    complete = pd.DataFrame({"run_id": ["a", "b", "c", "d", "e", "f"], "sha256": ["1", "2", "3", "4", "5", "6"],
                             "eval_start_s": [1.0] * 6, "eval_stop_s": [21.0] * 6})
    have = pd.DataFrame({"run_id": ["a", "b", "c", "d", "e", "a"], "sha256": ["x", "2", "3", "4", "5", "1"],
                         "metrics_version": [METRICS_VERSION, METRICS_VERSION, METRICS_VERSION - 1, METRICS_VERSION, METRICS_VERSION,
                                             METRICS_VERSION],
                         "eval_start_s": [1.0, 1.0, 1.0, 1.5, 1.0, 1.0], "eval_stop_s": [21.0] * 6,
                         "mcap_bytes": [10, 20, 30, 40, 51, 10]})
    sizes = np.array([10, 20, 30, 40, 50, 60])
    # a: its last row counts (the same file); b: up to date; c: old version; d: other window; e: other size; f: no row
    assert stale_runs(complete, have, sizes).tolist() == [False, False, True, True, True, True]
    assert stale_runs(complete, have.drop(columns="mcap_bytes"), sizes).all()  # no recorded size: stale
    assert stale_runs(complete, pd.DataFrame(), sizes).all()
    assert stale_runs(complete.iloc[:0], have, sizes[:0]).tolist() == []


def test_evaluation_in_threads_keeps_the_index_order(tmp_path):
    cfg = load_config()
    a = _archive(tmp_path / "a", cfg, samples=300)
    ev = evaluate_archive(a)
    assert ev.evaluated == a.index()["run_id"].tolist() and ev.skipped == [] and len(ev.rows) == 12
    again = evaluate_archive(a)
    assert again.evaluated == [] and again.up_to_date == ev.evaluated
    pd.testing.assert_frame_equal(again.rows, ev.rows)
