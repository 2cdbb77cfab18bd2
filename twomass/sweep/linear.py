"""Linear predictions of the stability boundary ``tau / tau_n`` of the nominal controllers.

* **design** -- ``(tau_n + DM) / tau_n`` with the delay margin ``DM`` of ``twomass
  design`` (the design model: Table 1, the actuator as a constant gain).
* **twin** -- the same on the twin linearised at its operating point ``x1*``: the
  actuator's effective input ``k_m u_d (v / u_ss(x1) - 1)`` has, around the
  holding voltage, the incremental gain ``k_m u_d / u_ss(x1*)`` on ``v`` and the
  gain ``-k_m u_d u_ss'(x1*) / u_ss(x1*)`` on ``x1`` -- a position feedback (an
  "anti-spring" on the active mass for a falling ``u_ss``) that the design
  model does not have.  Together with the pre-compensation's gain this is the
  loop the twin closes for small signals.
"""

from __future__ import annotations

import control as ct
import numpy as np

from .. import model
from ..config import Config
from ..design import Controller, analyze_controller, delay_margins

__all__ = ["design_boundary", "operating_point_m", "twin_boundary", "twin_loop_plant"]


def design_boundary(cfg: Config, ctrl: Controller) -> tuple[float, float]:
    """``((tau_n + DM) / tau_n, DM)`` of ``ctrl`` on the design model (DM [s] as ``twomass design`` reports it)."""
    tau_n = model.nominal_delay(cfg.plant)
    dm = float(analyze_controller(cfg, ctrl).margins.delay_margin_s)
    return (tau_n + dm) / tau_n, dm


def operating_point_m(cfg: Config, protocol: str) -> float:
    """The set point [m] a protocol holds at its end: tracking ``r1``, disturbance ``x0[2]``."""
    return float(cfg.protocol.tracking.r1_m if protocol == "tracking" else cfg.protocol.disturbance.x0[2])


def twin_loop_plant(cfg: Config, x1_m: float) -> ct.TransferFunction:
    """From the controller output ``u_c`` [V] to ``y`` [m] on the nominal twin linearised at ``x1_m``."""
    sm = model.state_matrices(cfg.sim_plant)
    c = cfg.sim.u_ss_coeffs
    us = c[0] + c[1] * x1_m + c[2] * x1_m**2
    dus = c[1] + 2.0 * c[2] * x1_m
    km_ud = cfg.sim.k_m * model.gravity_feedforward(cfg.sim_plant)
    k_v = km_ud / us                      # d ueff / d v
    k_x = -km_ud * dus / us               # d ueff / d x1 at v = u_ss(x1)
    A = sm.A + sm.B @ np.array([[k_x, 0.0, 0.0, 0.0]])
    gain = k_v * model.precompensation(cfg).gain
    return ct.tf(ct.ss(A, sm.B * gain, sm.C, 0.0))


def twin_boundary(cfg: Config, ctrl: Controller, protocol: str) -> tuple[float, float]:
    """``((tau_n + DM) / tau_n, DM)`` of ``ctrl`` on the twin linearised at the protocol's operating point."""
    tau_n = model.nominal_delay(cfg.plant)
    G = twin_loop_plant(cfg, operating_point_m(cfg, protocol))
    dm = float(delay_margins(ctrl.C_fb * G, tau_n).delay_margin_s)
    return (tau_n + dm) / tau_n, dm
