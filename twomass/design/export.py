"""Controller files: JSON (continuous TF and zpk, state space, Tustin at Ts) and MATLAB ``.mat``."""

from __future__ import annotations

import json
from pathlib import Path
from typing import Mapping

import control as ct
import numpy as np
import scipy.io

from ..config import Config
from ..files import atomic_write, atomic_write_bytes
from .analysis import zpk_of
from .controller import Controller, DiscreteController

__all__ = ["controller_to_dict", "controller_documents", "write_controller_files"]


def _tf_dict(G: ct.TransferFunction) -> dict:
    z, p, k = zpk_of(G)
    return {
        "num": [float(v) for v in np.asarray(G.num[0][0], dtype=float)],
        "den": [float(v) for v in np.asarray(G.den[0][0], dtype=float)],
        "zeros": [[float(v.real), float(v.imag)] for v in np.sort_complex(z)],
        "poles": [[float(v.real), float(v.imag)] for v in np.sort_complex(p)],
        "gain": k,
    }


def controller_to_dict(ctrl: Controller, disc: DiscreteController, extra: dict | None = None) -> dict:
    """Everything a user or a target needs to run the controller."""
    ss = ctrl.ss
    return {
        "name": ctrl.name,
        "label": ctrl.label,
        "inputs": ["r_m", "y_m"],
        "output": "u_V (model volts around the gravity equilibrium)",
        "convention": "u = C_r r + C_y y; loop L = -C_y G",
        "flatness_feedforward": ctrl.flatness_feedforward,
        "order": ctrl.order,
        "continuous": {
            "C_r": _tf_dict(ctrl.C_r),
            "C_y": _tf_dict(ctrl.C_y),
            "ss": {"A": np.asarray(ss.A).tolist(), "B": np.asarray(ss.B).tolist(), "C": np.asarray(ss.C).tolist(), "D": np.asarray(ss.D).tolist()},
        },
        "discrete": disc.to_dict(),
        **(extra or {}),
    }


def controller_documents(cfg: Config, ctrls: Mapping[str, Controller]) -> dict[str, bytes]:
    """The controller JSON attached to every run, by controller name (continuous form and Tustin at ``cfg.rig.Ts_s``)."""
    return {n: json.dumps(controller_to_dict(c, c.discretize(cfg.rig.Ts_s), {"config_digest": cfg.digest()}), indent=1).encode()
            for n, c in ctrls.items()}


def write_controller_files(ctrl: Controller, disc: DiscreteController, out_dir: Path, extra: dict | None = None) -> tuple[Path, Path]:
    """Write ``<name>.json`` and ``<name>.mat`` into ``out_dir``; returns both paths."""
    out_dir = Path(out_dir)
    out_dir.mkdir(parents=True, exist_ok=True)
    d = controller_to_dict(ctrl, disc, extra)
    jpath = out_dir / f"{ctrl.name}.json"
    atomic_write_bytes(jpath, json.dumps(d, indent=1).encode())
    mpath = out_dir / f"{ctrl.name}.mat"
    mat = {
        "A": np.asarray(ctrl.ss.A), "B": np.asarray(ctrl.ss.B), "C": np.asarray(ctrl.ss.C), "D": np.asarray(ctrl.ss.D),
        "Ad": disc.A, "Bd": disc.B, "Cd": disc.C, "Dd": disc.D, "Ts": disc.Ts_s,
        "num_r": np.asarray(ctrl.C_r.num[0][0], dtype=float), "den_r": np.asarray(ctrl.C_r.den[0][0], dtype=float),
        "num_y": np.asarray(ctrl.C_y.num[0][0], dtype=float), "den_y": np.asarray(ctrl.C_y.den[0][0], dtype=float),
        "name": ctrl.name,
    }
    atomic_write(mpath, lambda tmp: scipy.io.savemat(tmp, mat, appendmat=False))
    return jpath, mpath
