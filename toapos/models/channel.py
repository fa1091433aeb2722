"""EPA / ETU tapped-delay-line multipath channels (thesis Table 4.1; eq. 4.1).

h(t) = sum_l alpha_l delta(t - tau_l)  (4.1), with the 3GPP TS 36.101/36.104 Annex B delay
profiles.  The thesis does not give the tap statistics [N-17]; toapos draws independent complex
Gaussian (Rayleigh) taps with E|alpha_l|^2 equal to the tabulated linear powers, normalised to
unit total power, and places taps at fractional delays by band-limited (frequency-domain)
interpolation, so a tap at 30 ns is not rounded to the 520 ns sample grid of 1.92 MHz.

Time-varying (Doppler) fading [S-8]: for a moving UE every tap is a complex Gaussian process with
the Clarke/Jakes autocorrelation ``E[alpha_l(t) alpha_l(t + dt)^*] = p_l J0(2 pi f_D dt)``,
``f_D = v f_c / c`` (f_c = 2 GHz), sampled once per 1 ms subframe (the phase
moves by 2 pi f_D 1 ms <= 0.35 rad within a subframe at 30 km/h, so a tap is held constant over
one); :func:`draw_taps_doppler` draws it exactly through a square root of the correlation matrix.

Example:
    >>> taps = draw_taps(jax.random.PRNGKey(0), EPA)            # (7,) complex
    >>> rx = apply_channel(tx, taps, EPA.delays_s, 1.92e6)       # doctest: +SKIP
"""

from __future__ import annotations

from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np
from jax import Array

from toapos.constants import SPEED_OF_LIGHT

__all__ = [
    "TDLProfile",
    "EPA",
    "ETU",
    "PROFILES",
    "tap_powers",
    "draw_taps",
    "doppler_hz",
    "jakes_factor",
    "draw_taps_doppler",
    "delay_signal",
    "apply_channel",
]


class TDLProfile(NamedTuple):
    """A tapped-delay-line power-delay profile.

    Attributes:
        name: profile name (``"EPA"``, ``"ETU"``).
        delays_s: ``(num_taps,)`` excess tap delays [s].
        powers_db: ``(num_taps,)`` relative tap powers [dB].
    """

    name: str
    delays_s: np.ndarray
    powers_db: np.ndarray


#: Extended Pedestrian A: low delay spread (thesis Table 4.1).
EPA = TDLProfile(
    "EPA",
    np.array([0, 30, 70, 90, 110, 190, 410], dtype=float) * 1e-9,
    np.array([0.0, -1.0, -2.0, -3.0, -8.0, -17.2, -20.8]),
)

#: Extended Typical Urban: high delay spread (thesis Table 4.1).
ETU = TDLProfile(
    "ETU",
    np.array([0, 50, 120, 200, 230, 500, 1600, 2300, 5000], dtype=float) * 1e-9,
    np.array([-1.0, -1.0, -1.0, 0.0, 0.0, 0.0, -3.0, -5.0, -7.0]),
)

#: Profiles by name.
PROFILES = {"EPA": EPA, "ETU": ETU}


def tap_powers(profile: TDLProfile) -> np.ndarray:
    """Linear tap powers E|alpha_l|^2, normalised to unit total power; ``(num_taps,)``."""
    p = 10.0 ** (np.asarray(profile.powers_db) / 10.0)
    return p / p.sum()


def draw_taps(key: Array, profile: TDLProfile, num_draws: int | None = None) -> Array:
    """Draw Rayleigh tap gains alpha_l ~ CN(0, p_l) of ``profile`` [N-17].

    Args:
        key: PRNG key.
        profile: the delay profile.
        num_draws: ``None`` for one realisation, else that many independent ones (leading axis).

    Returns:
        ``(num_taps,)`` or ``(num_draws, num_taps)`` complex gains; E sum |alpha|^2 = 1.
    """
    p = jnp.asarray(tap_powers(profile))
    shape = p.shape if num_draws is None else (num_draws, *p.shape)
    kr, ki = jax.random.split(key)
    z = jax.random.normal(kr, shape) + 1j * jax.random.normal(ki, shape)
    return z * jnp.sqrt(p / 2.0)


#: Carrier frequency of the Doppler model [Hz] (2 GHz) [S-8].
CARRIER_HZ = 2.0e9


def doppler_hz(speed_kmh: float, carrier_hz: float = CARRIER_HZ) -> float:
    """Maximum Doppler shift ``f_D = v f_c / c`` [Hz] of a UE moving at ``speed_kmh``."""
    return float(speed_kmh) / 3.6 * float(carrier_hz) / SPEED_OF_LIGHT


def jakes_factor(num_times: int, doppler: float, dt_s: float = 1e-3) -> np.ndarray:
    """A square root ``A`` (``A A^T = C``) of the Clarke/Jakes correlation matrix
    ``C_ij = J0(2 pi f_D |i - j| dt)`` of ``num_times`` samples ``dt_s`` apart.

    Computed by a symmetric eigendecomposition with round-off eigenvalues set to zero, so
    it also serves the nearly rank-deficient slow-fading case (and ``doppler = 0``: block
    fading, ``C = 1 1^T``).

    Returns:
        ``(num_times, num_times)`` real matrix.
    """
    from scipy.special import j0

    t = np.arange(num_times) * dt_s
    c = j0(2.0 * np.pi * doppler * np.abs(t[:, None] - t[None, :]))
    w, v = np.linalg.eigh(c)
    w = np.where(w > 1e-12 * w.max(), w, 0.0)  # round-off of a (nearly) singular C
    return v * np.sqrt(w)[None, :]


def draw_taps_doppler(key: Array, profile: TDLProfile, factor: Array) -> Array:
    """Rayleigh taps that vary over time with the Clarke/Jakes spectrum [S-8].

    ``alpha_l(t_i) = sqrt(p_l / 2) sum_j A_ij (g_lj + i h_lj)`` with ``g, h ~ N(0, 1)``, so each
    tap is CN(0, p_l) at every time with correlation ``J0(2 pi f_D (t_i - t_j))``; taps are
    independent of each other.

    Args:
        key: PRNG key.
        profile: the delay profile.
        factor: ``(num_times, num_times)`` :func:`jakes_factor`.

    Returns:
        ``(num_times, num_taps)`` complex gains.
    """
    p = jnp.asarray(tap_powers(profile))
    a = jnp.asarray(factor)
    n = a.shape[0]
    kr, ki = jax.random.split(key)
    z = jax.random.normal(kr, (n, p.shape[0])) + 1j * jax.random.normal(ki, (n, p.shape[0]))
    return (a @ z) * jnp.sqrt(p / 2.0)


def delay_signal(signal: Array, delay_s: Array, fs: float) -> Array:
    """Delay a band-limited signal by a (fractional) delay with a frequency-domain phase ramp.

    The delay is circular over the signal length: pad the signal with enough trailing zeros for
    the largest delay used.

    Args:
        signal: ``(num_samples,)`` complex baseband samples at rate ``fs``.
        delay_s: scalar delay [s] (any real value; non-integer multiples of 1/fs allowed).
        fs: sampling rate [Hz].

    Returns:
        ``(num_samples,)`` delayed samples.
    """
    n = signal.shape[-1]
    f = jnp.fft.fftfreq(n, d=1.0 / fs)
    return jnp.fft.ifft(jnp.fft.fft(signal) * jnp.exp(-2j * jnp.pi * f * delay_s))


def apply_channel(signal: Array, taps: Array, delays_s: Array, fs: float) -> Array:
    """Pass ``signal`` through the tapped delay line (4.1): sum_l alpha_l s(t - tau_l).

    Args:
        signal: ``(num_samples,)`` complex baseband samples at ``fs`` (zero-padded at the end).
        taps: ``(num_taps,)`` complex gains alpha_l.
        delays_s: ``(num_taps,)`` tap delays tau_l [s] (include any bulk propagation delay).
        fs: sampling rate [Hz].

    Returns:
        ``(num_samples,)`` received samples (noise-free).
    """
    n = signal.shape[-1]
    f = jnp.fft.fftfreq(n, d=1.0 / fs)
    phase = -2j * jnp.pi * f[None, :] * jnp.asarray(delays_s)[:, None]
    response = jnp.sum(jnp.asarray(taps)[:, None] * jnp.exp(phase), axis=0)
    return jnp.fft.ifft(jnp.fft.fft(signal) * response)
