"""Smoothness metrics of executed trajectories: motion jerk, force jerk and SPARC.

* **Motion jerk** ``d^3 p / dt^3`` (m/s^3) of a position trajectory, by third-order finite
  differences on a uniform grid (exact for cubics).
* **Force jerk** ``dF/dt`` (N/s): the force-domain counterpart of jerk (``F = m a`` gives
  ``dF/dt = m j``); the rate at which inertial and contact force transients hit the sensor.
* **SPARC**, the spectral arc length of a speed profile (Balasubramanian, Melendez-Calderon,
  Roby-Brami, Burdet, "On the analysis of movement smoothness", J. NeuroEng. Rehabil. 2015): the
  arc length of the normalised Fourier magnitude spectrum up to an adaptive cut-off
  (amplitude threshold ``amp_th`` within ``fc``), the frequency axis normalised by that cut-off.
  Less negative is smoother; a Gaussian speed profile sampled at 100 Hz gives -1.41403.

Signals must be uniformly sampled (checked); :func:`block_average` decimates a 1 kHz log to a lower
rate with an anti-aliasing box filter first, so that finite differences do not amplify tick-level
noise.
"""

from __future__ import annotations

import math

import numpy as np

__all__ = ["sparc", "motion_jerk", "force_jerk", "block_average", "rms", "uniform_rate"]


def uniform_rate(t: np.ndarray, rtol: float = 1e-3) -> float:
    """Sampling rate (Hz) of strictly uniform timestamps ``t`` (s); raises ``ValueError`` if the
    steps differ by more than ``rtol`` relative."""
    t = np.asarray(t, dtype=float)
    if t.ndim != 1 or t.shape[0] < 2:
        raise ValueError("need at least 2 timestamps")
    d = np.diff(t)
    h = float(np.median(d))
    if not h > 0 or np.max(np.abs(d - h)) > rtol * h:
        raise ValueError("timestamps are not uniformly spaced; resample first")
    return 1.0 / h


def block_average(t: np.ndarray, x: np.ndarray, rate_hz: float) -> tuple[np.ndarray, np.ndarray]:
    """Average uniformly sampled ``x`` (N, ...) over blocks of ``fs / rate_hz`` samples (an
    integer); returns block-centre times (s) and means. Averaging is a box low-pass filter; it
    leaves polynomials of degree <= 1 unchanged and shifts none of the derivatives of a cubic."""
    fs = uniform_rate(t)
    k = int(round(fs / rate_hz))
    if k < 1 or abs(fs / rate_hz - k) > 1e-6 * k:
        raise ValueError(f"sampling rate {fs:.6g} Hz is not an integer multiple of {rate_hz} Hz")
    x = np.asarray(x, dtype=float)
    n = (x.shape[0] // k) * k
    if n < k:
        raise ValueError("signal shorter than one block")
    xb = x[:n].reshape(n // k, k, *x.shape[1:]).mean(axis=1)
    tb = np.asarray(t, dtype=float)[:n].reshape(n // k, k).mean(axis=1)
    return tb, xb


def motion_jerk(t: np.ndarray, p: np.ndarray, rate_hz: float | None = None) -> np.ndarray:
    """Jerk magnitude (m/s^3 for positions in m) at the interior samples of ``p`` (N, D) or (N,).

    Third differences over four consecutive samples, assigned to their centre; with ``rate_hz``
    the signal is first block-averaged to that rate. Returns ``N - 3`` values.
    """
    if rate_hz is not None:
        t, p = block_average(t, p, rate_hz)
    fs = uniform_rate(t)
    p = np.asarray(p, dtype=float)
    if p.shape[0] < 4:
        raise ValueError("need at least 4 samples for a third difference")
    j = (p[3:] - 3 * p[2:-1] + 3 * p[1:-2] - p[:-3]) * fs**3
    return np.abs(j) if j.ndim == 1 else np.linalg.norm(j, axis=1)


def force_jerk(t: np.ndarray, f: np.ndarray, rate_hz: float | None = None) -> np.ndarray:
    """Magnitude of ``dF/dt`` (N/s for forces in N) by central differences; ``N - 2`` values."""
    if rate_hz is not None:
        t, f = block_average(t, f, rate_hz)
    fs = uniform_rate(t)
    f = np.asarray(f, dtype=float)
    if f.shape[0] < 3:
        raise ValueError("need at least 3 samples for a central difference")
    d = (f[2:] - f[:-2]) * (0.5 * fs)
    return np.abs(d) if d.ndim == 1 else np.linalg.norm(d, axis=1)


def rms(x: np.ndarray) -> float:
    """Root mean square of a 1-D array."""
    x = np.asarray(x, dtype=float)
    return float(math.sqrt(np.mean(x * x)))


def sparc(speed: np.ndarray, fs: float, padlevel: int = 4, fc: float = 10.0,
          amp_th: float = 0.05) -> float:
    """Spectral arc length of a speed profile (module docstring) sampled at ``fs`` Hz.

    The profile is zero-padded to ``2^(ceil(log2 N) + padlevel)`` points; the magnitude spectrum,
    normalised by its maximum, is kept up to ``fc`` Hz and then from its first to its last bin at or
    above ``amp_th``; SPARC is minus the length of that curve with frequencies divided by the
    kept band's width. Raises ``ValueError`` for fewer than 2 samples, non-finite data or a
    profile with no spectrum (all zero).
    """
    v = np.asarray(speed, dtype=float)
    if v.ndim != 1 or v.shape[0] < 2:
        raise ValueError("speed profile must be 1-D with at least 2 samples")
    if not np.all(np.isfinite(v)) or not (fs > 0 and math.isfinite(fs)):
        raise ValueError("speed and fs must be finite (fs > 0)")
    nfft = int(2 ** (math.ceil(math.log2(v.shape[0])) + padlevel))
    f = np.arange(nfft) * (fs / nfft)
    mag = np.abs(np.fft.fft(v, nfft))
    peak = float(mag.max())
    if peak <= 0.0:
        raise ValueError("speed profile is identically zero: SPARC is undefined")
    mag = mag / peak
    band = f <= fc
    f_sel, m_sel = f[band], mag[band]
    above = np.nonzero(m_sel >= amp_th)[0]
    f_sel = f_sel[above[0]:above[-1] + 1]
    m_sel = m_sel[above[0]:above[-1] + 1]
    if f_sel.shape[0] < 2:
        return 0.0  # a single spectral line: no arc to measure
    df = np.diff(f_sel) / (f_sel[-1] - f_sel[0])
    return -float(np.sum(np.sqrt(df * df + np.diff(m_sel) ** 2)))
