"""Bringing measurements in (CSV, MATLAB) and taking runs out (CSV, parquet, MATLAB)."""

from __future__ import annotations

import json
from pathlib import Path
from typing import Any

import numpy as np
import pandas as pd

from ..errors import InputError
from .ids import check_name
from .store import SAMPLE_COLUMNS, Archive

__all__ = ["export_run", "import_measurement", "read_measurement", "EXPORT_FORMATS", "COLUMN_ALIASES"]

EXPORT_FORMATS = ("csv", "parquet", "mat")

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


def export_run(archive: Archive, run_id: str, fmt: str, out: Path | None = None) -> Path:
    """Write one run's samples as ``csv``, ``parquet`` or ``mat``; returns the file written."""
    if fmt not in EXPORT_FORMATS:
        raise InputError(f"unknown export format '{fmt}' (choose from {', '.join(EXPORT_FORMATS)})")
    df = archive.samples(run_id)
    out = Path(out) if out is not None else Path(f"{run_id}.{fmt}")
    if out.parent and not out.parent.exists():
        raise InputError(f"output directory {out.parent} does not exist")
    try:
        if fmt == "csv":
            df.to_csv(out, index=False, float_format="%.17g")
        elif fmt == "parquet":
            df.to_parquet(out, index=False)
        else:
            import scipy.io

            meta = archive.metadata(run_id)
            scipy.io.savemat(out, {**{c: df[c].to_numpy() for c in df.columns},
                                   "run_id": run_id, "metadata_json": json.dumps(meta)})
    except OSError as exc:
        raise InputError(f"cannot write {out}: {exc.strerror}") from None
    return out


def read_measurement(path: Path) -> pd.DataFrame:
    """Read a CSV or ``.mat`` file with named columns into the archive's sample columns."""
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
    renamed = {}
    for c in df.columns:
        key = COLUMN_ALIASES.get(str(c).strip().lower())
        if key is not None and key not in renamed.values():
            renamed[c] = key
    df = df.rename(columns=renamed)[list(renamed.values())]
    missing = [c for c in REQUIRED if c not in df.columns]
    if missing:
        raise InputError(f"{path.name}: missing column(s) {', '.join(missing)} (need t, r, y, u in s, m, V)")
    try:
        df = df.astype(float)
    except (TypeError, ValueError):
        raise InputError(f"{path.name}: columns must be numeric") from None
    if len(df) < 2:
        raise InputError(f"{path.name}: needs at least two samples")
    for c in REQUIRED:
        if not np.all(np.isfinite(df[c].to_numpy())):
            raise InputError(f"{path.name}: column {c} has missing or non-finite values")
    t = df["t_s"].to_numpy()
    dt = np.diff(t)
    if np.any(dt <= 0):
        raise InputError(f"{path.name}: time must increase strictly")
    Ts = float(np.median(dt))
    if np.max(np.abs(dt - Ts)) > 0.01 * Ts:
        raise InputError(f"{path.name}: samples are not uniformly spaced (Ts ~ {Ts:g} s)")
    for c in ("u_ff_V", "d_V", "x1_m"):
        if c not in df.columns:
            df[c] = 0.0 if c != "x1_m" else np.nan
    df["t_s"] = t - t[0]
    df.insert(0, "k", np.arange(len(df), dtype=np.int64))
    return df[list(SAMPLE_COLUMNS)]


def import_measurement(archive: Archive, path: Path, protocol: str, controller: str, delay_factor: float,
                       repetition: int | None = None, eval_window_s: tuple[float, float] | None = None,
                       tau_n_s: float | None = None, extra: dict[str, Any] | None = None) -> dict[str, Any]:
    """Store a measurement recorded elsewhere as a complete run of driver ``import``.

    The eval window defaults to the whole record.  Returns the index row.
    """
    from ..experiments import PROTOCOLS
    from ..design import CONTROLLERS

    check_name("protocol", protocol)
    check_name("controller", controller)
    if protocol not in PROTOCOLS:
        raise InputError(f"unknown protocol '{protocol}' (choose from {', '.join(PROTOCOLS)})")
    if controller not in CONTROLLERS:
        raise InputError(f"unknown controller '{controller}' (choose from {', '.join(CONTROLLERS)})")
    if not np.isfinite(delay_factor) or delay_factor <= 0:
        raise InputError(f"delay factor must be > 0, got {delay_factor:g}")
    df = read_measurement(path)
    if repetition is None:
        have = archive.runs(protocol=protocol, controller=controller, delay_factor=delay_factor, driver="import")
        repetition = int(have["repetition"].max()) + 1 if len(have) else 1
    t = df["t_s"].to_numpy()
    Ts = float(np.median(np.diff(t)))
    start, stop = eval_window_s if eval_window_s else (0.0, float(t[-1] + Ts))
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
        return w.finish("complete")
