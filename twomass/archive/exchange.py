"""Bringing measurements in (CSV, MATLAB) and taking runs out (CSV, parquet, MATLAB)."""

from __future__ import annotations

import json
from datetime import datetime
from pathlib import Path
from typing import TYPE_CHECKING, Any

import numpy as np
import pandas as pd

from ..config import MAX_REPETITIONS, MAX_RUN_SAMPLES, MAX_SEED
from ..errors import ArchiveError, InputError, reason
from ..files import check_replaceable
from ..status import RunStatus
from .ids import check_name
from .schemas import SAMPLE_COLUMNS
from .store import Archive

if TYPE_CHECKING:
    from ..config import RigParams

__all__ = ["COLUMN_ALIASES", "EXPORT_FORMATS", "EXPORT_METADATA_KEYS", "MIN_IMPORT_SAMPLES", "check_eval_window", "export_metadata",
           "export_run", "import_measurement", "metadata_sidecar", "read_measurement"]

EXPORT_FORMATS = ("csv", "parquet", "mat", "mcap")
MIN_IMPORT_SAMPLES = 10   # fewer samples (in the record and in its evaluation window) give no meaningful metrics
_TS_TOLERANCE = 0.01      # the record's sample spacing must be within 1 % of the configured Ts

# accepted column names -> archive column (SI units: s, m, V)
COLUMN_ALIASES = {
    "t": "t_s", "t_s": "t_s", "time": "t_s",
    "r": "r_m", "r_m": "r_m",
    "y": "y_m", "y_m": "y_m",
    "u": "u_V", "u_v": "u_V",
    "u_ff": "u_ff_V", "u_ff_v": "u_ff_V",
    "d": "d_V", "d_v": "d_V",
    "x1": "x1_m", "x1_m": "x1_m",
}
REQUIRED = ("t_s", "r_m", "y_m", "u_V")


EXPORT_METADATA_KEYS = ("run_id", "protocol", "controller", "delay_factor", "tau_s", "repetition", "seed", "driver", "status",
                        "samples", "Ts_s", "eval_start_s", "eval_stop_s", "config_digest", "plan_key", "started_utc",
                        "finished_utc", "software_version")
"""Index columns an exported parquet file carries as flat schema-metadata keys (all of them are in its ``twomass`` key too)."""


def _plain(v: Any) -> Any:
    """Strict JSON: numpy scalars become Python, NaN and infinities None (in nested dicts and lists too)."""
    if isinstance(v, dict):
        return {str(k): _plain(x) for k, x in v.items()}
    if isinstance(v, (list, tuple)):
        return [_plain(x) for x in v]
    if isinstance(v, np.generic):
        v = v.item()
    if isinstance(v, float) and not np.isfinite(v):
        return None
    if isinstance(v, datetime):  # the index's timestamps: ISO 8601 UTC, as the MCAP's metadata writes them
        return v.isoformat(timespec="microseconds")
    return v


def export_metadata(archive: Archive, run_id: str) -> dict[str, Any]:
    """What an export carries besides the samples.

    Parameters
    ----------
    archive : Archive
        The run's archive.
    run_id : str
        The run.

    Returns
    -------
    dict
        ``{"format": "twomass-export/1", "run": <the run's index row>, "metadata": <the metadata in its MCAP file>}``;
        strict JSON (NaN becomes null).
    """
    return {"format": "twomass-export/1", "run": _plain(archive.row(run_id).to_dict()), "metadata": _plain(archive.metadata(run_id))}


def metadata_sidecar(out: Path) -> Path:
    """The metadata file written beside a CSV export: ``<out>.meta.json``."""
    out = Path(out)
    return out.with_name(out.name + ".meta.json")


def _check_export_path(archive: Archive, out: Path) -> None:
    """Refuse an export path inside the archive's managed areas, under a missing directory or on a directory."""
    archive.check_output_path(out)
    check_replaceable(out)
    check_replaceable(metadata_sidecar(out))
    if not out.parent.exists():
        raise InputError(f"output directory {out.parent} does not exist")
    if not out.parent.is_dir():
        raise InputError(f"cannot write {out}: {out.parent} is not a directory")
    if out.is_dir():
        raise InputError(f"cannot write {out}: it is a directory")


def _write_parquet(df: pd.DataFrame, doc: dict[str, Any], path: Path) -> None:
    """Samples as zstd-compressed parquet, the run's metadata in the schema metadata."""
    import pyarrow as pa
    import pyarrow.parquet as pq

    table = pa.Table.from_pandas(df, preserve_index=False)
    run = doc["run"]
    flat = {k: (run[k] if isinstance(run.get(k), str) else json.dumps(run.get(k))) for k in EXPORT_METADATA_KEYS}
    meta = {**(table.schema.metadata or {}), **{k.encode(): v.encode() for k, v in flat.items()},
            b"twomass": json.dumps(doc, allow_nan=False).encode()}
    pq.write_table(table.replace_schema_metadata(meta), path, compression="zstd")


def export_run(archive: Archive, run_id: str, fmt: str, out: Path | None = None) -> Path:
    """Write one run's samples as ``csv``, ``parquet``, ``mat`` or ``mcap``, with its metadata.

    Parameters
    ----------
    archive : Archive
        The run's archive.
    run_id : str
        The run.
    fmt : str
        ``csv``: one column per sample signal (SI units in the names), floats in
        their shortest exact form (``float(text) == value`` for every value;
        ``read_measurement``/``archive import`` read it back unchanged); the
        metadata (:func:`export_metadata`) goes into :func:`metadata_sidecar`,
        ``<out>.meta.json``, so the CSV stays plain for every CSV reader.
        ``parquet``: zstd-compressed; the schema metadata holds the index
        columns :data:`EXPORT_METADATA_KEYS` as flat keys (strings as they are,
        other values as JSON) and the whole :func:`export_metadata` document as
        JSON under ``twomass``.
        ``mat``: one ``N x 1`` column vector per column (as MATLAB's ``iddata`` and
        ``timeseries`` take them), ``run_id``, ``run_json`` (the index row) and ``metadata_json``.
    out : Path, optional
        The file (default ``<run_id>.<fmt>`` in the working directory).

    Returns
    -------
    Path
        The file written (whole or not at all, mode 0644; the CSV's sidecar likewise).

    Raises
    ------
    InputError
        On an unknown format, a path inside the archive's managed areas, or a path that cannot be written.
    """
    import secrets

    from ..files import atomic_write, atomic_write_bytes

    if fmt not in EXPORT_FORMATS:
        raise InputError(f"unknown export format '{fmt}' (choose from {', '.join(EXPORT_FORMATS)})")
    out = Path(out) if out is not None else Path(f"{run_id}.{fmt}")
    _check_export_path(archive, out)
    if fmt == "csv":
        _check_export_path(archive, metadata_sidecar(out))
    if fmt == "mcap":
        return _export_mcap(archive, run_id, out)
    df = archive.samples(run_id)
    doc = export_metadata(archive, run_id)
    # the temporary file keeps the last suffix: pandas infers a compression (x.csv.gz) from it
    tmp = out.with_name(f".{out.name}.{secrets.token_hex(4)}.tmp{out.suffix}")
    try:
        if fmt == "csv":
            # no float_format: pandas writes each float's repr, the shortest text that reads back as the same double
            atomic_write(out, lambda p: df.to_csv(p, index=False), tmp=tmp)
            atomic_write_bytes(metadata_sidecar(out), (json.dumps(doc, indent=1, allow_nan=False) + "\n").encode())
        elif fmt == "parquet":
            atomic_write(out, lambda p: _write_parquet(df, doc, p), tmp=tmp)
        else:
            import scipy.io

            # columns as N x 1 (savemat writes a 1-D array as 1 x N): what iddata, timeseries and plot take
            mat = {**{c: df[c].to_numpy().reshape(-1, 1) for c in df.columns}, "run_id": run_id,
                   "run_json": json.dumps(doc["run"], allow_nan=False), "metadata_json": json.dumps(doc["metadata"], allow_nan=False)}
            atomic_write(out, lambda p: scipy.io.savemat(p, mat, appendmat=False), tmp=tmp)
    except OSError as exc:
        raise InputError(f"cannot write {out}: {exc.strerror or str(exc).strip() or type(exc).__name__}") from None
    return out


def _export_mcap(archive: Archive, run_id: str, out: Path) -> Path:
    """The indexed copy of the run's MCAP file at ``out`` (whole or not at all)."""
    from mcap.exceptions import McapError

    from ..files import atomic_write
    from .mcapio import indexed_copy

    src = archive.mcap_path(run_id)
    try:
        f = open(src, "rb")  # noqa: SIM115  # closed by the with below, after the copy
    except OSError as exc:
        raise ArchiveError(f"run {run_id}: cannot read its MCAP file {src}: {reason(exc)}; see twomass archive verify") from None

    def write(p: Path) -> None:
        with open(p, "wb") as dst:
            indexed_copy(f, dst)

    with f:
        try:
            atomic_write(out, write)
        except McapError as exc:
            raise ArchiveError(f"run {run_id}: its MCAP file {src} cannot be read ({exc}); see twomass archive verify") from None
        except OSError as exc:
            raise InputError(f"cannot write {out}: {reason(exc)}") from None
    return out


def _plausible_ranges(rig: RigParams) -> dict[str, tuple[float, float]]:
    """Per column, the values a measurement of this rig can hold: its limits widened by their span."""
    def widen(lo: float, hi: float) -> tuple[float, float]:
        return lo - (hi - lo), hi + (hi - lo)

    y = widen(rig.y_min_m, rig.y_max_m)
    u = widen(rig.u_min_V, rig.u_max_V)
    return {"r_m": y, "y_m": y, "x1_m": widen(rig.x1_min_m, rig.x1_max_m), "u_V": u, "u_ff_V": u, "d_V": u}


def read_measurement(path: Path, rig: RigParams | None = None) -> pd.DataFrame:
    """Read and check a CSV or ``.mat`` file with named columns, as the archive's sample columns.

    Parameters
    ----------
    path : Path
        The measurement: columns t, r, y, u [, u_ff, d, x1] in s, m, V.
    rig : RigParams, optional
        The rig the measurement comes from (default: the default configuration's).  Its
        sample time and its stroke and input limits (widened by their span) bound what
        is accepted.

    Returns
    -------
    pandas.DataFrame
        Columns :data:`SAMPLE_COLUMNS`, time starting at 0.

    Raises
    ------
    InputError
        On anything that is not a plausible, uniformly sampled numeric record of at
        least :data:`MIN_IMPORT_SAMPLES` samples.
    """
    if rig is None:
        from ..config import load_config

        rig = load_config().rig
    path = Path(path)
    if not path.is_file():
        raise InputError(f"no such file: {path}")
    suffix = path.suffix.lower()
    try:
        if suffix == ".mat":
            import scipy.io

            raw = scipy.io.loadmat(path, squeeze_me=True)
            cols = {k: np.asarray(v, dtype=float).ravel() for k, v in raw.items()
                    if not k.startswith("__") and isinstance(v, np.ndarray) and v.dtype.kind in "fiu" and v.size > 1}
            lengths = {v.size for v in cols.values()}
            if len(lengths) > 1:
                raise InputError(f"{path.name}: the variables have different lengths {sorted(lengths)}")
            df = pd.DataFrame(cols)
        elif suffix in (".csv", ".txt"):
            df = pd.read_csv(path)
        else:
            raise InputError(f"{path.name}: unsupported file type (use .csv or .mat)")
    except InputError:
        raise
    except Exception as exc:  # pandas/scipy parse errors
        raise InputError(f"{path.name}: cannot read: {str(exc).strip().splitlines()[0] if str(exc).strip() else type(exc).__name__}") from None
    renamed: dict[Any, str] = {}
    for c in df.columns:
        key = COLUMN_ALIASES.get(str(c).strip().lower())
        if key is not None and key not in renamed.values():
            renamed[c] = key
    df = df.rename(columns=renamed)[list(renamed.values())]
    missing = [c for c in REQUIRED if c not in df.columns]
    if missing:
        raise InputError(f"{path.name}: missing column(s) {', '.join(missing)} (need t, r, y, u in s, m, V)")
    for c in df.columns:
        if df[c].dtype.kind == "b":
            raise InputError(f"{path.name}: column {c} holds booleans, not numbers")
        if df[c].dtype.kind not in "iuf":
            raise InputError(f"{path.name}: columns must be numeric (column {c} is not)")
    df = df.astype(float)
    if len(df) < 2:
        raise InputError(f"{path.name}: needs at least two samples")
    if len(df) > MAX_RUN_SAMPLES:
        raise InputError(f"{path.name}: {len(df)} samples, more than the {MAX_RUN_SAMPLES} one run may hold")
    for c in REQUIRED:
        if not np.all(np.isfinite(df[c].to_numpy())):
            raise InputError(f"{path.name}: column {c} has missing or non-finite values")
    t = df["t_s"].to_numpy()
    with np.errstate(all="ignore"):
        dt = np.diff(t)
    if not np.all(np.isfinite(dt)):
        raise InputError(f"{path.name}: time values are too large")
    if np.any(dt <= 0):
        raise InputError(f"{path.name}: time must increase strictly")
    Ts = float(np.median(dt))
    if np.max(np.abs(dt - Ts)) > 0.01 * Ts:
        raise InputError(f"{path.name}: samples are not uniformly spaced (Ts ~ {Ts:g} s)")
    if abs(Ts - rig.Ts_s) > _TS_TOLERANCE * rig.Ts_s:
        raise InputError(f"{path.name}: sample spacing {Ts:g} s is not the rig's Ts = {rig.Ts_s:g} s (is the time column in seconds?)")
    if len(df) < MIN_IMPORT_SAMPLES:
        raise InputError(f"{path.name}: needs at least {MIN_IMPORT_SAMPLES} samples, has {len(df)}")
    for c, (lo, hi) in _plausible_ranges(rig).items():
        if c not in df.columns:
            continue
        v = df[c].to_numpy()
        bad = ~np.isnan(v) & ((v < lo) | (v > hi)) if c == "x1_m" else (v < lo) | (v > hi)
        if c != "x1_m" and c not in REQUIRED and not np.all(np.isfinite(v)):
            raise InputError(f"{path.name}: column {c} has missing or non-finite values")
        if bad.any():
            i = int(np.flatnonzero(bad)[0])
            raise InputError(f"{path.name}: column {c} = {v[i]:g} at row {i + 1} is outside the plausible range "
                             f"[{lo:g}, {hi:g}] (the rig's limits widened by their span; units are s, m, V)")
    from ..experiments.plan import Limits

    refused = Limits.of(rig).violation(df["u_V"].to_numpy(), df["y_m"].to_numpy(), k0=1)  # what a host refuses from a target
    if refused is not None:
        raise InputError(f"{path.name}: {refused.replace('at sample ', 'at row ')} (the rig's limits)")
    for c in ("u_ff_V", "d_V", "x1_m"):
        if c not in df.columns:
            df[c] = 0.0 if c != "x1_m" else np.nan
    df["t_s"] = t - t[0]
    df.insert(0, "k", np.arange(len(df), dtype=np.int64))
    return df[list(SAMPLE_COLUMNS)]


def check_eval_window(window: tuple[float | None, float | None] | None, t_s: np.ndarray, Ts_s: float) -> tuple[float, float]:
    """The evaluation window of an imported record, checked against its time axis.

    Parameters
    ----------
    window : (start, stop) or None
        In seconds from the record's first sample; None (or a None end) means the record's start/end.
    t_s : numpy.ndarray
        The record's time axis, starting at 0.
    Ts_s : float
        Its sample time.

    Returns
    -------
    (float, float)
        ``start < stop``, finite, inside ``[0, t_end + Ts]`` and holding at least
        :data:`MIN_IMPORT_SAMPLES` samples.

    Raises
    ------
    InputError
    """
    end = float(t_s[-1] + Ts_s)
    start, stop = window if window else (None, None)
    start = 0.0 if start is None else float(start)
    stop = end if stop is None else float(stop)
    if not (np.isfinite(start) and np.isfinite(stop)):
        raise InputError(f"evaluation window [{start:g}, {stop:g}] s must be finite")
    if not start < stop:
        raise InputError(f"evaluation window start {start:g} s must be before its stop {stop:g} s")
    tol = 1e-9 * max(1.0, end)
    if start < -tol or stop > end + tol:
        raise InputError(f"evaluation window [{start:g}, {stop:g}] s is not inside the record [0, {end:g}] s "
                         "(pass --eval-start/--eval-stop)")
    n = int(np.count_nonzero((t_s >= start) & (t_s < stop)))
    if n < MIN_IMPORT_SAMPLES:
        raise InputError(f"evaluation window [{start:g}, {stop:g}] s holds {n} samples, fewer than {MIN_IMPORT_SAMPLES}")
    return start, stop


def _check_repetition(repetition: Any) -> int:
    if isinstance(repetition, bool) or not isinstance(repetition, (int, np.integer)) or not 1 <= repetition <= MAX_REPETITIONS:
        raise InputError(f"repetition must be an integer in 1..{MAX_REPETITIONS}, got {repetition!r}")
    return int(repetition)


def check_import(path: Path, protocol: str, controller: str, delay_factor: float, repetition: int | None = None,
                 eval_window_s: tuple[float | None, float | None] | None = None, rig: RigParams | None = None,
                 extra: dict[str, Any] | None = None) -> tuple[pd.DataFrame, tuple[float, float]]:
    """Check everything about an import that does not need the archive, before anything is written.

    Parameters
    ----------
    path, protocol, controller, delay_factor, repetition, eval_window_s, extra
        As for :func:`import_measurement`.
    rig : RigParams, optional
        See :func:`read_measurement`.

    Returns
    -------
    (pandas.DataFrame, (float, float))
        The samples and the checked evaluation window.

    Raises
    ------
    InputError
    """
    from ..design import CONTROLLERS
    from ..names import check_protocol

    check_name("protocol", protocol)
    check_name("controller", controller)
    check_protocol(protocol)
    if controller not in CONTROLLERS:
        raise InputError(f"unknown controller '{controller}' (choose from {', '.join(CONTROLLERS)})")
    if not np.isfinite(delay_factor) or delay_factor <= 0:
        raise InputError(f"delay factor must be > 0, got {delay_factor:g}")
    if repetition is not None:
        _check_repetition(repetition)
    seed = (extra or {}).get("seed")
    if seed is not None and (isinstance(seed, bool) or not isinstance(seed, (int, np.integer)) or not 0 <= seed <= MAX_SEED):
        raise InputError(f"seed must be an integer in 0..{MAX_SEED}, got {seed!r}")
    df = read_measurement(path, rig)
    t = df["t_s"].to_numpy()
    Ts = float(np.median(np.diff(t)))
    return df, check_eval_window(eval_window_s, t, Ts)


def import_measurement(archive: Archive, path: Path, protocol: str, controller: str, delay_factor: float,
                       repetition: int | None = None, eval_window_s: tuple[float | None, float | None] | None = None,
                       tau_n_s: float | None = None, extra: dict[str, Any] | None = None,
                       rig: RigParams | None = None) -> dict[str, Any]:
    """Store a measurement recorded elsewhere as a complete run of driver ``import``.

    Everything is checked (see :func:`check_import`) before anything is written.

    Parameters
    ----------
    archive : Archive
        Where to store it.
    path : Path
        CSV or ``.mat`` file (see :func:`read_measurement`).
    protocol, controller : str
        The experiment and the controller that ran it.
    delay_factor : float
        Delay factor tau/tau_n of the measurement, > 0.
    repetition : int, optional
        1..MAX_REPETITIONS; default one more than the archive's imports of this cell.
    eval_window_s : (start, stop), optional
        Evaluation window [s]; default (and for a None end) the whole record.
    tau_n_s : float, optional
        Nominal delay, to record tau.
    extra : dict, optional
        Further metadata (a ``seed`` must lie in 0..MAX_SEED).
    rig : RigParams, optional
        Bounds on Ts and on the values (default: the default configuration's rig).

    Returns
    -------
    dict
        The run's index row.
    """
    df, (start, stop) = check_import(path, protocol, controller, delay_factor, repetition, eval_window_s, rig, extra)
    if repetition is None:
        have = archive.runs(protocol=protocol, controller=controller, delay_factor=delay_factor, driver="import")
        repetition = int(have["repetition"].max()) + 1 if len(have) else 1
        if repetition > MAX_REPETITIONS:
            raise InputError(f"the archive already holds {MAX_REPETITIONS} repetitions of this import; pass --rep")
    t = df["t_s"].to_numpy()
    Ts = float(np.median(np.diff(t)))
    meta = {
        "protocol": protocol, "controller": controller, "delay_factor": float(delay_factor),
        "tau_s": float(delay_factor * tau_n_s) if tau_n_s else float("nan"), "repetition": int(repetition),
        "seed": -1, "driver": "import", "Ts_s": Ts, "eval_start_s": float(start), "eval_stop_s": float(stop),
        "plan_key": f"{protocol}/{controller}/{delay_factor:g}/{repetition}/import", "source_file": Path(path).name,
        **(extra or {}),
    }
    raw = Path(path).read_bytes()
    media = "text/csv" if Path(path).suffix.lower() != ".mat" else "application/x-matlab-data"
    with archive.begin_run(meta, {f"source{Path(path).suffix.lower()}": (media, raw)}) as w:
        w.append({c: df[c].to_numpy() for c in SAMPLE_COLUMNS})
        return w.finish(RunStatus.COMPLETE)
