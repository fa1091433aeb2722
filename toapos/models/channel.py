"""EPA / ETU tapped-delay-line multipath channels (SPEC.md 5.3, Table 8.2-B; eq. 4.1).

h(t) = sum_l alpha_l delta(t - tau_l)  (4.1), with the 3GPP TS 36.101/36.104 Annex B delay
profiles.  The thesis does not give the tap statistics [NIT]; toapos draws independent complex
Gaussian (Rayleigh) taps with E|alpha_l|^2 equal to the tabulated linear powers, normalised to
unit total power, and places taps at fractional delays by band-limited (frequency-domain)
interpolation, so a tap at 30 ns is not rounded to the 520 ns sample grid of 1.92 MHz.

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

__all__ = [
    "TDLProfile",
    "EPA",
    "ETU",
    "PROFILES",
    "tap_powers",
    "draw_taps",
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


#: Extended Pedestrian A: low delay spread (Table 8.2-B).
EPA = TDLProfile(
    "EPA",
    np.array([0, 30, 70, 90, 110, 190, 410], dtype=float) * 1e-9,
    np.array([0.0, -1.0, -2.0, -3.0, -8.0, -17.2, -20.8]),
)

#: Extended Typical Urban: high delay spread (Table 8.2-B).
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
    """Draw Rayleigh tap gains alpha_l ~ CN(0, p_l) of ``profile`` [NIT: tap statistics].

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
