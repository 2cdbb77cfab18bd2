"""The archive for an analyst's notebook: ``twomass.open(path)`` gives a :class:`Catalog`.

Every method returns plain pandas (typed columns) or Python values, read through the same code as the
command line: :meth:`Catalog.table` is the Table 2 that ``twomass report`` prints (:func:`twomass.report.build.table2`),
:meth:`Catalog.evaluate` the metrics ``twomass evaluate`` stores.  See ``docs/python-api.md``.

>>> import twomass
>>> cat = twomass.open("twomass-archive")                  # doctest: +SKIP
>>> cat.runs(protocol="tracking", controller="fo").head()  # doctest: +SKIP
>>> cat.table().query("metric == 'e_rms_mm'")              # doctest: +SKIP
"""

from __future__ import annotations

import contextlib
import json
from collections.abc import Iterable
from pathlib import Path
from typing import Any

import pandas as pd

from .archive import Archive, open_archive
from .config import Config, load_config
from .errors import InputError
from .evaluate.metrics import METRICS, run_metrics
from .timestamps import parse_utc

__all__ = ["TABLE_COLUMNS", "Catalog", "open"]

TABLE_COLUMNS = ["experiment", "controller", "metric", "delay_factor", "mean", "std", "n", "run_ids", "mark", "paper",
                 "compare_mean", "compare_n", "compare_rel_diff"]
"""The columns of :meth:`Catalog.table`, one row per cell of Table 2."""


class Catalog:
    """One archive, read for analysis (nothing here runs an experiment).

    Parameters
    ----------
    archive : Archive
        The archive.
    config : Config, optional
        The configuration whose runs :meth:`table` shows; default: the one the archive's runs of Table 2 were
        made with, when there is exactly one (else the defaults', and :meth:`configurations` lists them).
    """

    def __init__(self, archive: Archive, config: Config | None = None) -> None:
        self.archive = archive
        self._config = config

    def __repr__(self) -> str:
        return f"Catalog({str(self.archive.root)!r}: {len(self.archive.index())} runs)"

    # ------------------------------------------------------------------ runs
    def runs(self, **filters: Any) -> pd.DataFrame:
        """The archive's runs, one row each, with typed columns (text, float, int, UTC timestamps).

        Parameters
        ----------
        **filters
            Equality on ``protocol``, ``controller``, ``delay_factor`` (to 1e-9), ``status``, ``driver``,
            ``repetition``; any other column of the index by equality too (``config_digest="..."``).

        Returns
        -------
        pandas.DataFrame
            The run index's columns: ``run_id, protocol, controller, delay_factor, tau_s [s], repetition, seed,
            driver, status, reason, samples, Ts_s [s], eval_start_s [s], eval_stop_s [s], ..., started_utc,
            finished_utc, config_digest, plan_key, ...``.
        """
        known = ("protocol", "controller", "delay_factor", "status", "driver", "repetition")
        df = self.archive.runs(**{k: v for k, v in filters.items() if k in known})
        for key, value in filters.items():
            if key in known:
                continue
            if key not in df.columns:
                raise InputError(f"runs(): no column '{key}' (columns: {', '.join(df.columns)})")
            df = df[df[key] == value]
        return df.reset_index(drop=True)

    def samples(self, run_ids: str | Iterable[str], columns: list[str] | None = None) -> pd.DataFrame:
        """The samples of one or more runs as one DataFrame with a ``run_id`` column first.

        Parameters
        ----------
        run_ids : str or iterable of str
            The runs (e.g. ``cat.runs(...).run_id``).
        columns : list of str, optional
            Only these sample columns (``k, t_s [s], r_m [m], y_m [m], u_V [V], u_ff_V [V], d_V [V], x1_m [m]``).
        """
        ids = [run_ids] if isinstance(run_ids, str) else [str(r) for r in run_ids]
        frames = []
        for rid in ids:
            df = self.archive.samples(rid, columns)
            df.insert(0, "run_id", rid)
            frames.append(df)
        if not frames:
            return pd.DataFrame(columns=["run_id", *(columns or [])])
        return pd.concat(frames, ignore_index=True)

    def metadata(self, run_id: str) -> dict[str, Any]:
        """A run's metadata with its values typed: numbers as numbers, ``started_utc``/``finished_utc`` as
        timestamps, the parameters, the plan and the driver's description as dicts."""
        meta = self.archive.metadata(run_id)
        for key in ("started_utc", "finished_utc"):
            if isinstance(meta.get(key), str) and meta[key]:
                meta[key] = pd.Timestamp(parse_utc(meta[key]))
        for key, value in list(meta.items()):  # a format-1 run file kept nested values as JSON text
            if isinstance(value, str) and value[:1] in ("{", "["):
                with contextlib.suppress(ValueError):
                    meta[key] = json.loads(value)
        return meta

    def evaluate(self, run_id: str) -> dict[str, float]:
        """A run's metrics over its evaluation window: ``e_rms_mm`` [mm], ``e_max_mm`` [mm], ``u_max_V`` [V] (what
        ``twomass evaluate`` computes and stores)."""
        row = self.archive.row(run_id)
        s = self.archive.samples(run_id, columns=["t_s", "r_m", "y_m", "u_V"])
        m = run_metrics(s["t_s"].to_numpy(), s["r_m"].to_numpy(), s["y_m"].to_numpy(), s["u_V"].to_numpy(),
                        float(row["eval_start_s"]), float(row["eval_stop_s"]))
        return {name: float(getattr(m, name)) for name in METRICS}

    # ------------------------------------------------------------------ Table 2
    def configurations(self) -> list[dict[str, Any]]:
        """The configurations the archive's runs of Table 2 were made with, most runs first: ``config_digest``,
        ``runs``, ``config_sources`` (their ``--config`` files, where recorded) and one ``run_id``."""
        from .evaluate.evaluation import evaluate_archive
        from .report.build import other_configurations

        return other_configurations(self.archive, evaluate_archive(self.archive).rows)

    @property
    def config(self) -> Config:
        """The configuration :meth:`table` selects runs by (see the class)."""
        if self._config is None:
            confs = self.configurations()
            if len(confs) == 1:
                params = self.archive.metadata(confs[0]["run_id"]).get("parameters")
                self._config = load_config(overrides=params) if isinstance(params, dict) else load_config()
            else:
                self._config = load_config()
        return self._config

    def table(self, compare_paper: bool = False, compare_archive: str | Path | Archive | None = None, driver: str = "auto",
              any_config: bool = False) -> pd.DataFrame:
        """The paper's Table 2 as a DataFrame, one row per cell: :data:`TABLE_COLUMNS`.

        Parameters
        ----------
        compare_paper : bool
            Keep the ``paper`` column (the paper's measured value of the cell); else it is left out.
        compare_archive : path or Archive, optional
            A second archive: ``compare_mean``, ``compare_n``, ``compare_rel_diff = (mean - compare) / compare``.
        driver : str
            Runs of: ``auto`` (measured if any, else sim), ``sim``, ``rig``, ``import``, ``measured``, ``any``.
        any_config : bool
            Also runs made with other configurations than :attr:`config`.

        Returns
        -------
        pandas.DataFrame
            ``experiment, controller, metric, delay_factor [-], mean, std, n, run_ids, mark`` (best/worst),
            and ``paper`` and the ``compare_*`` columns when asked for; metrics in mm or V as their names say.
        """
        from .report.build import table2

        other = None
        if compare_archive is not None:
            other = compare_archive if isinstance(compare_archive, Archive) else open_archive(compare_archive)
        t2 = table2(self.config, self.archive, driver, any_config, other)
        rows = []
        for c in t2.cells:
            row = {"experiment": c.experiment, "controller": c.controller, "metric": c.metric, "delay_factor": c.delay_factor,
                   "mean": c.mean, "std": c.std, "n": c.n, "run_ids": list(c.run_ids), "mark": c.mark, "paper": c.paper}
            cmp = c.compare
            row |= {"compare_mean": cmp.mean if cmp else None, "compare_n": cmp.n if cmp else 0,
                    "compare_rel_diff": cmp.rel_diff if cmp else None}
            rows.append(row)
        df = pd.DataFrame(rows, columns=TABLE_COLUMNS).astype({"mean": float, "std": float, "paper": float, "compare_mean": float,
                                                              "compare_rel_diff": float, "n": int, "compare_n": int})
        drop = ([] if compare_paper else ["paper"]) + ([] if other is not None else ["compare_mean", "compare_n", "compare_rel_diff"])
        return df.drop(columns=drop)


def open(path: str | Path | None = None, config: Config | str | Path | None = None) -> Catalog:  # twomass.open
    """The archive at ``path`` (default ``$TWOMASS_ARCHIVE`` or ``./twomass-archive``) for analysis.

    Parameters
    ----------
    path : str or Path, optional
        The archive's directory.
    config : Config or path of a TOML file, optional
        The configuration whose runs :meth:`Catalog.table` shows (default: see :class:`Catalog`).

    Raises
    ------
    ArchiveError
        No archive there.
    ConfigError
        A bad configuration file.
    """
    cfg = load_config([config]) if isinstance(config, str | Path) else config
    return Catalog(open_archive(path), cfg)
