"""2DOF H-infinity design (paper Sec. 3.1).

Generalized plant, exactly as printed, with inputs ``[r, d_u, n, u]`` and
outputs ``[z1, z2, r, y]``::

    z1 = W1 (y - r),  z2 = W2 (u + d_u),  y = G~ (u + d_u) + eps_n n

``G~ = G_yu * Pade_2(tau_n)``.  The printed ``P`` has no noise on the
measurements, so ``D21`` is rank-deficient and ``hinfsyn`` (slycot ``sb10ad``)
refuses it; the extra input ``n`` with a small weight ``eps_n`` regularises it.
The controller pole near ``-eps`` (from W1's near-integrator) is replaced by an
exact integrator, and the controller is reduced by balanced truncation.
The loop is ``L = -C_inf,2 * G`` (positive-feedback convention of hinfsyn).
"""

from __future__ import annotations

import signal
from dataclasses import dataclass
from multiprocessing.connection import Connection
from typing import Any

import control as ct
import numpy as np
import scipy.linalg as sla

from ..config import Config, HinfDesignParams
from ..errors import DesignError
from ..model import nominal_delay, pade, plant_ss
from ..processes import die_with_parent, fork_context

__all__ = ["HinfDesign", "design_hinf", "generalized_plant", "substitute_integrator", "weights"]


def weights(h: HinfDesignParams) -> tuple[ct.TransferFunction, ct.TransferFunction]:
    """``W1 = g1 (s + z1)/(s + p1)`` and ``W2 = g2 (s + z2)/(s + p2)``."""
    W1 = ct.zpk([-h.w1_zero_rad_s], [-h.w1_pole_rad_s], h.w1_gain)
    W2 = ct.zpk([-h.w2_zero_rad_s], [-h.w2_pole_rad_s], h.w2_gain)
    return ct.tf(W1), ct.tf(W2)


def generalized_plant(G_tilde: ct.StateSpace, W1, W2, noise_weight: float) -> ct.StateSpace:
    """The generalized plant ``P`` with inputs ``[r, d_u, n, u]``, outputs ``[z1, z2, r, y]``."""
    Gt = ct.ss(G_tilde.A, G_tilde.B, G_tilde.C, G_tilde.D, inputs="v", outputs="yg", name="G_tilde")
    W1s = ct.ss(ct.tf(W1), inputs="e", outputs="z1", name="W1")
    W2s = ct.ss(ct.tf(W2), inputs="v", outputs="z2", name="W2")
    blocks = [
        Gt,
        W1s,
        W2s,
        ct.summing_junction(["u", "d_u"], "v", name="plant_input"),
        ct.summing_junction(["yg", "-r"], "e", name="error"),
        ct.summing_junction(["yg", "n_y"], "y_m", name="measurement"),
        ct.ss([], [], [], [[1.0]], inputs="r", outputs="r_m", name="reference"),
        ct.ss([], [], [], [[noise_weight]], inputs="n", outputs="n_y", name="noise_weight"),
    ]
    return ct.interconnect(
        blocks,
        inplist=["r", "d_u", "n", "u"],
        outlist=["z1", "z2", "r_m", "y_m"],
        inputs=["r", "d_u", "n", "u"],
        outputs=["z1", "z2", "r", "y"],
        name="P",
        check_unused=False,
    )


def substitute_integrator(K: ct.StateSpace, near_rad_s: float) -> tuple[ct.StateSpace, float]:
    """Replace the real controller pole nearest ``near`` by an exact integrator.

    The pole's mode is split off additively, ``K = c b/(s - lam) + K_rest``
    (ordered real Schur form and a Sylvester equation), and ``c b/(s - lam)``
    becomes ``c b / s``.  Returns the new controller (integrator as state 0)
    and the pole that was replaced.
    """
    A, B, C, D = (np.asarray(M, dtype=float) for M in (K.A, K.B, K.C, K.D))
    ev = np.linalg.eigvals(A)
    lam = ev[np.argmin(np.abs(ev - near_rad_s))]
    if abs(lam.imag) > 1e-9 * max(1.0, abs(lam)):
        raise DesignError(f"the controller pole nearest {near_rad_s:g} rad/s is complex ({lam:.4g})")
    lam = lam.real
    T, Z, sdim = sla.schur(A, output="real", sort=lambda re, im: abs(complex(re, im) - lam) <= 1e-9 * max(1.0, abs(lam)))
    if sdim != 1:
        raise DesignError("the near-integrator pole of the controller is not simple")
    A12, A22 = T[:1, 1:], T[1:, 1:]
    # x = [1 X; 0 I] xi decouples the first mode: lam X - X A22 + A12 = 0
    X = sla.solve_sylvester(lam * np.eye(1), -A22, -A12)
    n = A.shape[0]
    W = np.eye(n)
    W[:1, 1:] = X
    Winv = np.eye(n)
    Winv[:1, 1:] = -X
    Ab = Winv @ T @ W
    Bb = Winv @ Z.T @ B
    Cb = C @ Z @ W
    Ab[0, :] = 0.0
    Ab[:, 0] = 0.0  # exact integrator, decoupled from the rest
    return ct.ss(Ab, Bb, Cb, D, inputs=K.input_labels, outputs=K.output_labels), float(lam)


@dataclass(frozen=True)
class HinfDesign:
    """The 2DOF H-infinity controller and the steps that led to it."""

    K: ct.StateSpace                  # reduced controller, inputs [r, y], output u
    K_full: ct.StateSpace             # hinfsyn's controller
    K_integrator: ct.StateSpace       # after integrator substitution
    P: ct.StateSpace                  # generalized plant used
    gamma: float                      # closed-loop H-infinity bound reported by hinfsyn
    replaced_pole_rad_s: float        # the pole near -eps that became the integrator
    hankel_sv: np.ndarray             # Hankel singular values of the stable part before truncation
    tau_n_s: float


HINFSYN_TIMEOUT_S = 60.0
"""The longest the H-infinity synthesis may take [s] (the defaults take about 0.5 s; weights decades
apart can make slycot's gamma iteration run for many minutes)."""


def _hinfsyn_child(P: ct.StateSpace, conn: Connection) -> None:
    # inside slycot's Fortran no Python handler runs: SIGTERM must end this process by itself, and the
    # parent's death too (a SIGKILLed command left the child computing for 80 minutes)
    signal.signal(signal.SIGTERM, signal.SIG_DFL)
    signal.signal(signal.SIGINT, signal.SIG_DFL)
    die_with_parent(signal.SIGKILL)
    try:
        K, _, gamma, _ = ct.hinfsyn(P, 2, 1)
        conn.send(("ok", (np.asarray(K.A), np.asarray(K.B), np.asarray(K.C), np.asarray(K.D), float(gamma))))
    except Exception as exc:  # slycot raises its own error types
        conn.send(("error", " ".join(str(exc).split()) or type(exc).__name__))  # slycot's messages span several lines
    finally:
        conn.close()


def hinfsyn_bounded(P: ct.StateSpace, h: HinfDesignParams, timeout_s: float | None = None) -> tuple[Any, ...]:
    """``hinfsyn(P, 2, 1)`` in a forked process that is killed after ``timeout_s`` (default
    :data:`HINFSYN_TIMEOUT_S`): slycot's Fortran cannot be interrupted from Python.

    Returns
    -------
    tuple
        ``A, B, C, D`` of the controller and ``gamma``.

    Raises
    ------
    DesignError
        If the synthesis fails or does not finish in time (naming the weights of ``[design.hinf]``).
    """
    limit = HINFSYN_TIMEOUT_S if timeout_s is None else timeout_s
    ctx = fork_context()
    if ctx is None:  # no fork (not on Linux, or a daemon process): unbounded, in this process
        try:
            K, _, gamma, _ = ct.hinfsyn(P, 2, 1)
        except Exception as exc:
            raise DesignError(f"hinfsyn failed: {' '.join(str(exc).split())[:200]}") from None
        return np.asarray(K.A), np.asarray(K.B), np.asarray(K.C), np.asarray(K.D), float(gamma)
    recv, send = ctx.Pipe(duplex=False)
    proc = ctx.Process(target=_hinfsyn_child, args=(P, send), daemon=True)
    proc.start()
    send.close()
    try:
        if not recv.poll(limit):
            raise DesignError(f"hinfsyn did not finish within {limit:g} s: the weights of [design.hinf] (w1_gain = {h.w1_gain:g}, "
                              f"w2_gain = {h.w2_gain:g}, measurement_noise_weight = {h.measurement_noise_weight:g}) make the "
                              "gamma iteration ill-conditioned")
        try:
            kind, value = recv.recv()
        except EOFError:
            raise DesignError(f"hinfsyn failed: its process ended with code {proc.exitcode}") from None
    finally:
        if proc.is_alive():
            proc.kill()
        proc.join()
        recv.close()
    if kind != "ok":
        raise DesignError(f"hinfsyn failed: {str(value)[:200]}")
    return value


def design_hinf(cfg: Config) -> HinfDesign:
    """Synthesize, substitute the integrator and reduce ``C_inf`` from the model and ``[design.hinf]``."""
    h = cfg.design.hinf
    tau_n = nominal_delay(cfg.plant)
    G_tilde = ct.series(ct.ss(pade(tau_n, h.pade_order)), plant_ss(cfg.plant))
    W1, W2 = weights(h)
    P = generalized_plant(G_tilde, W1, W2, h.measurement_noise_weight)
    A, B, C, D, gamma = hinfsyn_bounded(P, h)
    K = ct.ss(A, B, C, D, inputs=["r", "y"], outputs=["u"], name="C_inf")
    Ki, lam = substitute_integrator(K, -h.w1_pole_rad_s)
    if h.reduced_order < 1 or h.reduced_order > Ki.nstates:
        raise DesignError(f"reduced_order must lie in [1, {Ki.nstates}]")
    stable = ct.ss(Ki.A[1:, 1:], Ki.B[1:], Ki.C[:, 1:], 0)
    hsv = np.asarray(ct.hankel_singular_values(stable)) if stable.nstates else np.array([])
    if h.reduced_order < Ki.nstates:
        Kr = ct.balanced_reduction(Ki, h.reduced_order)
    else:
        Kr = Ki
    Kr = ct.ss(Kr.A, Kr.B, Kr.C, Kr.D, inputs=["r", "y"], outputs=["u"], name="C_inf")
    return HinfDesign(
        K=Kr,
        K_full=K,
        K_integrator=Ki,
        P=P,
        gamma=float(gamma),
        replaced_pole_rad_s=lam,
        hankel_sv=hsv,
        tau_n_s=tau_n,
    )
