"""Controller files: JSON (continuous TF and zpk, state space, Tustin at Ts) and MATLAB ``.mat``.

Both files describe the same two-input controller ``u = C_r r + C_y y`` (inputs
in the order ``[r, y]``, metres; output ``u``, model volts) and hold the same
numbers.  In the continuous forms, round-off that stands for an exact zero
(``-2.3e-18`` for a root at the origin, a vanishing leading coefficient) is
written as ``0.0``; see :func:`clean`, :func:`clean_roots` and
:func:`clean_poly`.  The discrete matrices are written as executed.
"""

from __future__ import annotations

import json
from collections.abc import Mapping
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from ..config import Config
from ..files import atomic_write, atomic_write_bytes
from ..model.rational import Rational, zpk_of
from .controller import Controller, DiscreteController

__all__ = ["CLEAN_RTOL", "INPUTS", "OUTPUT", "SIGN_CONVENTION", "clean", "clean_poly", "clean_roots", "controller_documents",
           "controller_to_dict", "write_controller_files"]

CLEAN_RTOL = 1e-12
"""Entries smaller than this times the largest of their array are round-off and written as 0.0."""

INPUTS = ("r_m", "y_m")
"""The controller's inputs in order: reference and measured load position [m]."""

OUTPUT = "u_V (model volts around the gravity equilibrium)"

SIGN_CONVENTION = "u = C_r r + C_y y; loop L = -C_y G"
"""How the two channels combine (``C_y`` carries the negative feedback sign)."""


def clean(a: Any, rtol: float = CLEAN_RTOL) -> np.ndarray:
    """Round-off to exact zeros: entries with ``|x| < rtol * max|x|`` of the array become 0.0.

    Parameters
    ----------
    a : array_like
        Real numbers (a matrix, a vector).
    rtol : float
        The threshold relative to the array's largest magnitude.

    Returns
    -------
    numpy.ndarray
        A float copy; every entry at or above the threshold is unchanged, bit for bit.
    """
    x = np.array(a, dtype=float)
    if x.size:
        x[np.abs(x) < rtol * np.max(np.abs(x))] = 0.0
    x[x == 0.0] = 0.0  # no -0.0
    return x


def clean_roots(r: Any, rtol: float = CLEAN_RTOL) -> np.ndarray:
    """Zeros or poles with round-off cleared: a root far smaller than the largest is 0, and so is a part far smaller than its root.

    Parameters
    ----------
    r : array_like
        Complex roots.
    rtol : float
        A root with ``|z| < rtol * max|z|`` becomes 0 (a root at the origin); of
        the others, a real or imaginary part below ``rtol * |z|`` becomes 0 (a
        real root, a root on the imaginary axis).

    Returns
    -------
    numpy.ndarray
        Complex, the same order; every other part is unchanged.
    """
    z = np.array(r, dtype=complex).ravel()
    if not z.size:
        return z
    mag = np.abs(z)
    re, im = z.real.copy(), z.imag.copy()
    tiny = mag < rtol * np.max(mag)
    re[tiny | (np.abs(re) < rtol * mag)] = 0.0
    im[tiny | (np.abs(im) < rtol * mag)] = 0.0
    return (re + 0.0) + 1j * (im + 0.0)


def clean_poly(c: Any, roots: Any, rtol: float = CLEAN_RTOL) -> np.ndarray:
    """Polynomial coefficients (highest power first) with round-off cleared.

    A coefficient is round-off only if it is negligible both in the array
    (``|c_i| < rtol * max|c|``) and at the polynomial's own frequency scale
    ``w`` (the geometric mean of its non-zero root magnitudes):
    ``|c_i| w^i < rtol * max_j |c_j| w^j``.  The second test keeps a small but
    real leading coefficient (``C_inf,1`` has ``0.016 s^6`` beside ``1.7e11``).

    Parameters
    ----------
    c : array_like
        Real coefficients, highest power first.
    roots : array_like
        The polynomial's roots (cleaned, see :func:`clean_roots`).
    rtol : float
        The threshold.

    Returns
    -------
    numpy.ndarray
        A float copy; every coefficient kept is unchanged, bit for bit.
    """
    x = np.array(c, dtype=float)
    if x.size < 2 or not np.any(x):
        return clean(x, rtol)
    mag = np.abs(np.asarray(roots, dtype=complex))
    mag = mag[mag > 0]
    w = float(np.exp(np.mean(np.log(mag)))) if mag.size else 1.0
    powers = np.arange(x.size - 1, -1, -1, dtype=float)
    with np.errstate(over="ignore", under="ignore"):
        scaled = np.abs(x) * w ** powers
    small = (np.abs(x) < rtol * np.max(np.abs(x))) & (scaled < rtol * np.max(scaled))
    x[small] = 0.0
    x[x == 0.0] = 0.0
    return x


@dataclass(frozen=True)
class _Zpk:
    """A transfer function's cleaned coefficients and zero-pole-gain form."""

    num: np.ndarray
    den: np.ndarray
    zeros: np.ndarray
    poles: np.ndarray
    gain: float


def _zpk(G: Rational) -> _Zpk:
    """``G`` as cleaned ``num``/``den`` and ``zeros``/``poles`` (sorted) and gain ``k``."""
    z, p, k = zpk_of(G)
    z, p = np.sort_complex(clean_roots(z)), np.sort_complex(clean_roots(p))
    num = clean_poly(np.asarray(G.num[0][0], dtype=float), z)
    den = clean_poly(np.asarray(G.den[0][0], dtype=float), p)
    return _Zpk(num, den, z, p, float(k))


def _tf_dict(G: Rational) -> dict[str, Any]:
    """``num``, ``den``, ``zeros`` and ``poles`` as ``[re, im]`` pairs, and ``gain`` of ``k prod(s - z) / prod(s - p)``."""
    t = _zpk(G)
    return {
        "num": t.num.tolist(),
        "den": t.den.tolist(),
        "zeros": [[float(v.real), float(v.imag)] for v in t.zeros],
        "poles": [[float(v.real), float(v.imag)] for v in t.poles],
        "gain": t.gain,
    }


def _ss(ctrl: Controller) -> dict[str, np.ndarray]:
    """The continuous state space ``A, B, C, D`` (B and D columns: ``[r, y]``), cleaned.

    ``A``, ``B`` and ``C`` are cleaned each on its own (:func:`clean`).  A
    feedthrough ``D[0, j]`` is ``lim C_j(s)`` for ``s -> oo``: it is 0.0 where the
    cleaned transfer function of that channel is strictly proper (``C_inf,1``'s
    ``-2.3e-18``), else kept.
    """
    out = {k: clean(getattr(ctrl, k)) for k in ("A", "B", "C")}
    D = clean(ctrl.D)
    for j, G in enumerate((ctrl.C_r, ctrl.C_y)):
        t = _zpk(G)
        if len(t.num) < len(t.den) or not np.any(t.num[: len(t.num) - len(t.den) + 1]):
            D[0, j] = 0.0
    out["D"] = D
    return out


def controller_to_dict(ctrl: Controller, disc: DiscreteController, extra: dict[str, Any] | None = None) -> dict[str, Any]:
    """Everything a user or a target needs to run the controller.

    Parameters
    ----------
    ctrl : Controller
        The continuous controller.
    disc : DiscreteController
        Its discretisation.
    extra : dict, optional
        Further keys (analysis, configuration digest).

    Returns
    -------
    dict
        JSON-ready: names, :data:`INPUTS`, the output, :data:`SIGN_CONVENTION`,
        the ``tuning`` (:attr:`Controller.tuning`), the continuous ``C_r``/``C_y`` (TF and zpk) and state space with
        round-off written as 0.0, and the discrete state space exactly as a run
        executes it (not cleaned: re-simulating an archived run from its
        ``controller.json`` must reproduce it bit for bit).
    """
    ss = _ss(ctrl)
    return {
        "name": ctrl.name,
        "label": ctrl.label,
        "inputs": list(INPUTS),
        "output": OUTPUT,
        "convention": SIGN_CONVENTION,
        "flatness_feedforward": ctrl.flatness_feedforward,
        "order": ctrl.order,
        "tuning": dict(ctrl.tuning),  # how the design chose what the configuration left to a rule (K_PIL's gain)
        "continuous": {
            "C_r": _tf_dict(ctrl.C_r),
            "C_y": _tf_dict(ctrl.C_y),
            "ss": {k: v.tolist() for k, v in ss.items()},
        },
        "discrete": disc.to_dict(),  # exactly what a run executes (re-simulation from the archive is bit-exact)
        **(extra or {}),
    }


def controller_documents(cfg: Config, ctrls: Mapping[str, Controller]) -> dict[str, bytes]:
    """The controller JSON attached to every run, by controller name (continuous form and Tustin at ``cfg.rig.Ts_s``)."""
    return {n: json.dumps(controller_to_dict(c, c.discretize(cfg.rig.Ts_s), {"config_digest": cfg.digest()}), indent=1).encode()
            for n, c in ctrls.items()}


def _column(v: np.ndarray) -> np.ndarray:
    """A MATLAB column vector (``n x 1``, also for ``n = 0``); real if no entry has an imaginary part."""
    v = np.asarray(v).reshape(-1, 1)
    return v.real.astype(float) if np.iscomplexobj(v) and not np.any(v.imag) else v


def _mat_variables(ctrl: Controller, disc: DiscreteController) -> dict[str, Any]:
    """The ``.mat`` file's variables: what MATLAB needs for ``ss``, ``tf`` and ``zpk`` of both channels."""
    ss = _ss(ctrl)
    r, y = _zpk(ctrl.C_r), _zpk(ctrl.C_y)
    return {
        **ss,
        "Ad": disc.A, "Bd": disc.B, "Cd": disc.C, "Dd": disc.D, "Ts": disc.Ts_s,  # as executed, not cleaned
        "num_r": r.num, "den_r": r.den, "num_y": y.num, "den_y": y.den,
        "z_r": _column(r.zeros), "p_r": _column(r.poles), "k_r": r.gain,
        "z_y": _column(y.zeros), "p_y": _column(y.poles), "k_y": y.gain,
        "inputs": np.array(INPUTS, dtype=object).reshape(1, -1),  # a 1x2 cellstr {'r_m', 'y_m'}
        "output": OUTPUT,
        "sign_convention": SIGN_CONVENTION,
        "name": ctrl.name,
        "label": ctrl.label,
        "order": float(ctrl.order),
        "flatness_feedforward": bool(ctrl.flatness_feedforward),
        "description": (
            f"{ctrl.label} ({ctrl.name}): {SIGN_CONVENTION}. Inputs [r; y] in m (columns of B, D, Bd, Dd), output u in V. "
            "MATLAB: C = ss(A, B, C, D); Cz = ss(Ad, Bd, Cd, Dd, Ts); "
            "C_r = tf(num_r, den_r) = zpk(z_r, p_r, k_r); C_y = tf(num_y, den_y) = zpk(z_y, p_y, k_y)."
        ),
    }


def write_controller_files(ctrl: Controller, disc: DiscreteController, out_dir: Path,
                           extra: dict[str, Any] | None = None) -> tuple[Path, Path]:
    """Write ``<name>.json`` and ``<name>.mat`` into ``out_dir``.

    Parameters
    ----------
    ctrl : Controller
        The continuous controller.
    disc : DiscreteController
        Its discretisation.
    out_dir : Path
        Created if missing.
    extra : dict, optional
        Further keys of the JSON file.

    Returns
    -------
    (Path, Path)
        The JSON and the ``.mat`` file (both written whole or not at all, mode 0644).  The
        ``.mat`` file holds ``A, B, C, D``, ``Ad, Bd, Cd, Dd, Ts``, ``num_r, den_r,
        num_y, den_y``, the zpk forms ``z_r, p_r, k_r, z_y, p_y, k_y`` (column
        vectors), ``inputs`` (cellstr ``{'r_m', 'y_m'}``), ``output``,
        ``sign_convention`` and a ``description`` of how to rebuild the controller.
    """
    out_dir = Path(out_dir)
    out_dir.mkdir(parents=True, exist_ok=True)
    d = controller_to_dict(ctrl, disc, extra)
    jpath = out_dir / f"{ctrl.name}.json"
    atomic_write_bytes(jpath, json.dumps(d, indent=1).encode())
    mpath = out_dir / f"{ctrl.name}.mat"
    mat = _mat_variables(ctrl, disc)
    import scipy.io  # only where a .mat file is written

    atomic_write(mpath, lambda tmp: scipy.io.savemat(tmp, mat, appendmat=False))
    return jpath, mpath
