"""Reference, disturbance and jitter signals of the protocols (paper Sec. 4)."""

from __future__ import annotations

from math import factorial

import numpy as np

__all__ = ["bandlimited_noise", "square_wave", "transition", "transition_coefficients"]


def transition_coefficients(order: int = 7) -> np.ndarray:
    """Coefficients ``a_k`` of the normalised transition ``p(tau) = sum_k a_k tau^k``.

    ``p(0) = 0``, ``p(1) = 1`` and the derivatives up to ``(order - 1)/2`` vanish
    at both ends.  For order 7 this is ``35 tau^4 - 84 tau^5 + 70 tau^6 - 20 tau^7``:
    the paper prints ``(k-2)!`` in the denominator of its sum, which is an
    erratum for ``(k-4)!`` (SPEC section 3):
    ``a_k = 840 (-1)^(k-4) / (k (k-4)! (7-k)!)``.
    """
    if order != 7:
        raise ValueError("only the paper's 7th-order transition is implemented")
    a = np.zeros(order + 1)
    for k in range(4, order + 1):
        a[k] = 840.0 * (-1) ** (k - 4) / (k * factorial(k - 4) * factorial(7 - k))
    return a


def transition(t_s: np.ndarray, r0: float, r1: float, start_s: float, duration_s: float, n_derivs: int = 3) -> np.ndarray:
    """The set-point change ``r(t)`` and its derivatives, shape ``(n_derivs + 1, len(t))``.

    ``r(t) = r0 + (r1 - r0) p((t - start)/T)``, constant outside ``[start, start + T]``.
    """
    t = np.asarray(t_s, dtype=float)
    tau = np.clip((t - start_s) / duration_s, 0.0, 1.0)
    inside = (t > start_s) & (t < start_s + duration_s)
    a = np.polynomial.Polynomial(transition_coefficients())
    out = np.empty((n_derivs + 1, t.size))
    out[0] = r0 + (r1 - r0) * a(tau)
    for d in range(1, n_derivs + 1):
        out[d] = np.where(inside, (r1 - r0) * a.deriv(d)(tau) / duration_s**d, 0.0)
    return out


def bandlimited_noise(n: int, Ts_s: float, band_rad_s: tuple[float, float], peak: float, rng: np.random.Generator) -> np.ndarray:
    """Band-limited white noise by inverse FFT, scaled to the given peak ``max |d| = peak``.

    Unit-magnitude spectral lines with uniformly random phases in the band
    ``[w_low, w_high]`` (rad/s), zero elsewhere.
    """
    if n < 4:
        raise ValueError("need at least 4 samples")
    w = 2 * np.pi * np.fft.rfftfreq(n, Ts_s)
    spec = np.zeros(w.size, dtype=complex)
    band = (w >= band_rad_s[0]) & (w <= band_rad_s[1])
    if not band.any():
        raise ValueError("the band contains no FFT line; lengthen the signal")
    spec[band] = np.exp(2j * np.pi * rng.random(int(band.sum())))
    x = np.fft.irfft(spec, n)
    return peak * x / np.max(np.abs(x))


def square_wave(t_s: np.ndarray, amplitude: float, freq_rad_s: float, phase_rad: float = 0.0) -> np.ndarray:
    """``amplitude * sign(sin(w t + phase))`` with sign(0) = +1; the jitter of Sec. 4."""
    ph = np.mod(freq_rad_s * np.asarray(t_s) + phase_rad, 2 * np.pi)
    return np.where(ph < np.pi, amplitude, -amplitude)
