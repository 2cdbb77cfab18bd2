"""The vocabulary of the experiments: the one home of the protocols' and the controllers' names, labels and orders.

It imports nothing heavy: the evaluation and the report read it without loading the design's toolboxes.
"""

from __future__ import annotations

from .errors import InputError

__all__ = ["CONTROLLERS", "DISPLAY", "LABELS", "LATEX", "PAPER_ORDER", "PROTOCOLS", "TABLE2_ORDER", "check_controller",
           "check_protocol"]

PROTOCOLS = ("tracking", "disturbance")
"""The paper's protocols (Sec. 4), in the order a campaign runs them."""
TABLE2_ORDER = ("disturbance", "tracking")
"""The order of the paper's Table 2 (the disturbance experiment first)."""

CONTROLLERS = ("fo", "hinf")
"""The controllers by id, in the order the campaign runs them."""
LABELS = {"fo": "C_FO", "hinf": "C_inf"}
"""Plain-text names (messages, file names, JSON)."""
DISPLAY = {"fo": "C_FO", "hinf": "C∞"}
"""Names on the terminal, in Markdown, HTML and the figures."""
LATEX = {"fo": "$C_\\mathrm{FO}$", "hinf": "$C_\\infty$"}
"""Names in the LaTeX table."""
PAPER_ORDER = ("hinf", "fo")
"""The order of the paper's Table 2 (C_inf first)."""


def check_controller(name: str, also: tuple[str, ...] = ()) -> str:
    """``name`` if it names a controller (or one of ``also``, e.g. ``"all"``); the one check of controller names.

    Raises
    ------
    InputError
        ``unknown controller 'pid' (choose from fo, hinf)``.
    """
    if name not in CONTROLLERS + also:
        raise InputError(f"unknown controller '{name}' (choose from {', '.join(CONTROLLERS + also)})")
    return name


def check_protocol(name: str) -> str:
    """``name`` if it names a protocol; the one check of protocol names.

    Raises
    ------
    InputError
        ``unknown protocol 'trackng' (choose from tracking, disturbance)``.
    """
    if name not in PROTOCOLS:
        raise InputError(f"unknown protocol '{name}' (choose from {', '.join(PROTOCOLS)})")
    return name
