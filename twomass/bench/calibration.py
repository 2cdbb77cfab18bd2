"""``twomass bench --calibration``: how well the calibrated twin predicts each emulated test rig."""

from __future__ import annotations

import functools
import tempfile
from collections.abc import Callable, Sequence
from pathlib import Path

__all__ = ["calibration_bench"]


def _say_rig(say: Callable[[str], None], rig: str, message: str) -> None:
    say(f"rig {rig}: {message}")


def calibration_bench(rigs: Sequence[str] | None = None, progress: Callable[[str], None] | None = None,
                      grid_mm: Sequence[float] | None = None) -> dict:
    """The calibration workflow (:func:`twomass.prediction.predict_rig`) on the emulated test rigs.

    Returns ``{"rigs": {name: result}}``, each with the worst cell per metric and a ``status``: ``"pass"``
    (every cell within :data:`~twomass.prediction.TOLERANCES`), ``"refused"`` (a stage refused with its
    reason before the campaign ran anything: an untrustworthy fit, an unstable loop, a disturbance the
    model predicts would hit a limit) or ``"fail"`` (cells out of tolerance).
    """
    from ..errors import InputError, TwomassError
    from ..prediction import RIGS, predict_rig

    names = list(RIGS) if not rigs else [str(r).upper() for r in rigs]
    unknown = [n for n in names if n not in RIGS]
    if unknown:
        raise InputError(f"unknown rig '{unknown[0]}' (choose from {', '.join(RIGS)})")
    def say(message: str) -> None:
        if progress is not None:
            progress(message)

    out: dict = {"rigs": {}}
    with tempfile.TemporaryDirectory(prefix="twomass-calibration-") as td:
        for name in names:
            try:
                res = predict_rig(RIGS[name], Path(td) / name, grid_mm=grid_mm, say=functools.partial(_say_rig, say, name))
                res["status"] = "pass" if res["ok"] else "fail"
            except TwomassError as exc:  # a refused stage is a result of the benchmark, not its end
                res = {"truth": RIGS[name], "error": str(exc), "ok": False, "status": "refused"}
            out["rigs"][name] = res
    return out
