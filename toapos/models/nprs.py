"""NB-IoT positioning reference signal (NPRS) and the correlation TOA receiver (eqs. 4.2-4.4).

What is modelled (every choice of [N-15, N-16] is an argument with the default named here):

* **Reference sequence.** The LTE pseudo-random (Gold) sequence c(n) of 3GPP TS 36.211 7.2
  (two length-31 LFSRs, N_c = 1600), QPSK-mapped, with the PRS initialisation
  c_init = 2^10 (7 (n_s + 1) + l + 1)(2 N_ID + 1) + 2 N_ID + 1 (normal CP).  Simplification
  [N-15]: the QPSK symbols fill all 12 subcarriers (180 kHz, one PRB) of all 14 OFDM symbols of a
  subframe, instead of the diagonal NPRS resource-element pattern; the bandwidth, and hence the
  TOA resolution, is the NPRS's.
* **Waveform.** OFDM at 1.92 MHz (128-point FFT, 15 kHz spacing, normal CP of 10 / 9 samples):
  1920 complex samples per 1 ms subframe, unit mean power.
* **Receiver** (4.2)-(4.3): r = u * h + w per subframe; the cross-correlation R_s(tau) with the
  known reference on an upsampled lag grid (band-limited interpolation, ``upsample``); the
  average over the N_NPRS subframes of an occasion [A-6], ``averaging="magnitude"``
  (mean_s |R_s|, non-coherent; the functions' default) or ``"coherent"`` (|mean_s R_s|, the
  NB-IoT study's default: it loses signal when the channel changes within the occasion); the
  first-tap estimate tau = min{tau : R_ave(tau) >= zeta max R_ave} with zeta = 0.5 (4.3).
* **Calibration.** With 180 kHz of bandwidth the main lobe of |R| is microseconds wide, so the
  half-maximum crossing precedes the path delay by a fixed offset of the pulse (about 1 km!).
  ``first_tap_offset`` measures that offset on the noise-free autocorrelation and
  :func:`estimate_toa` adds it back, so a single LOS path gives an unbiased TOA.  The offset is
  common to all cells and cancels in RSTDs (4.4) anyway.
* **Fast receiver** (:func:`make_receiver`, :func:`receive_occasion`): the same correlation
  receiver behind a channel filter that passes the NPRS's band (+-100 kHz [S-5]; the 12
  subcarriers reach +-97.5 kHz), computed in the frequency domain: the cross spectrum of each
  subframe, ``|U(f)|^2 H_s(f) + W_s(f) U(f)^*``, evaluated on the lag grid by one matrix product
  (band-limited interpolation, equal to the zero-padded FFT of :func:`correlate` with
  ``band_edge_hz``), with ``W`` the FFT of white noise (independent CN(0, n sigma^2) bins).  It
  also returns the occasion's channel gain and a **detection test** [S-7]: the occasion is
  reported only when ``(zeta - rho) max R_ave >= (1 + 4.5 cv) floor``.  ``floor`` is the mean
  of R_ave over lags 100-300 us before the search window (where no path arrives);
  ``cv = sqrt((4 - pi) / pi) / sqrt(N_NPRS)`` is the coefficient of variation of a noise-only
  magnitude average (Rayleigh), ``sqrt((4 - pi) / pi)`` that of the magnitude of a coherent
  average; ``rho`` is the reference's own mean sidelobe level relative to its peak (measured on
  the noise-free calibration pulse with the same averaging, ~0.08 for the magnitude average:
  168 QPSK symbols per subframe).
  Ahead of the true path R_ave is at most sidelobe + noise, so the test asks the first-tap level
  to clear both, the noise by 4.5 noise standard deviations: noise ahead of the path then does
  not cross it, and an occasion in a deep fade is rejected instead of reporting noise.

Example:
    >>> ref = nprs_occasion(cell_id=7, num_subframes=40)          # (40, 1920) complex
    >>> tau = estimate_toa(key, ref, 2.1e-6, taps, EPA.delays_s, snr_db=-10.0)  # doctest: +SKIP
"""

from __future__ import annotations

from functools import lru_cache
from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np
from jax import Array, lax

from toapos.models.channel import apply_channel

__all__ = [
    "FS",
    "SUBFRAME_SAMPLES",
    "gold_sequence",
    "nprs_subframe",
    "nprs_occasion",
    "correlate",
    "first_tap",
    "first_tap_offset",
    "estimate_toa",
    "BAND_EDGE_HZ",
    "Receiver",
    "Occasion",
    "make_receiver",
    "receive_occasion",
    "detection_factor",
]

#: Sampling rate of the simulated receiver [Hz] [N-15].
FS = 1.92e6
#: FFT size at FS (15 kHz subcarriers).
NFFT = 128
#: Samples per 1 ms subframe at FS.
SUBFRAME_SAMPLES = 1920
#: Edge of the receiver's channel filter [Hz] (the NPRS's subcarriers reach +-97.5 kHz) [S-5].
BAND_EDGE_HZ = 100e3
#: How the correlations of an occasion's subframes are averaged [A-6].
AVERAGING = ("coherent", "magnitude")
_CP = (10, 9, 9, 9, 9, 9, 9)  # normal CP per slot at 1.92 MHz
_NC = 1600


def _check_averaging(averaging: str) -> None:
    if averaging not in AVERAGING:
        raise ValueError(f"averaging must be one of {AVERAGING}, got {averaging!r}")


def gold_sequence(c_init: int, length: int) -> np.ndarray:
    """LTE pseudo-random sequence c(n), n = 0..length-1 (3GPP TS 36.211 7.2).

    x1(n+31) = x1(n+3) + x1(n) mod 2 with x1(0) = 1, x1(1..30) = 0;
    x2(n+31) = x2(n+3) + x2(n+2) + x2(n+1) + x2(n) mod 2 with x2(0..30) the bits of c_init;
    c(n) = x1(n + 1600) + x2(n + 1600) mod 2.

    Returns:
        ``(length,)`` array of 0/1 (uint8).
    """
    total = length + _NC + 31
    x1 = np.zeros(total, dtype=np.uint8)
    x2 = np.zeros(total, dtype=np.uint8)
    x1[0] = 1
    x2[:31] = [(c_init >> i) & 1 for i in range(31)]
    for n in range(total - 31):
        x1[n + 31] = x1[n + 3] ^ x1[n]
        x2[n + 31] = x2[n + 3] ^ x2[n + 2] ^ x2[n + 1] ^ x2[n]
    return x1[_NC : _NC + length] ^ x2[_NC : _NC + length]


def _qpsk(bits: np.ndarray) -> np.ndarray:
    b = bits.reshape(-1, 2).astype(float)
    return ((1 - 2 * b[:, 0]) + 1j * (1 - 2 * b[:, 1])) / np.sqrt(2.0)


@lru_cache(maxsize=512)
def _subframe_cached(cell_id: int, subframe: int) -> np.ndarray:
    symbols = []
    for slot in (2 * subframe, 2 * subframe + 1):
        for sym in range(7):
            c_init = (2**10) * (7 * (slot + 1) + sym + 1) * (2 * cell_id + 1) + 2 * cell_id + 1
            qam = _qpsk(gold_sequence(c_init % (2**31), 24))  # 12 subcarriers
            grid = np.zeros(NFFT, dtype=complex)
            grid[1:7] = qam[6:]  # subcarriers +1..+6 (DC left empty)
            grid[-6:] = qam[:6]  # subcarriers -6..-1
            body = np.fft.ifft(grid) * np.sqrt(NFFT / 12.0) * np.sqrt(NFFT)
            symbols.append(np.concatenate([body[-_CP[sym] :], body]))
    out = np.concatenate(symbols)
    return out / np.sqrt(np.mean(np.abs(out) ** 2))


def nprs_subframe(cell_id: int, subframe: int = 0) -> np.ndarray:
    """One NPRS subframe of cell ``cell_id`` (subframe index 0..9 of the frame).

    Returns:
        ``(1920,)`` complex samples at :data:`FS`, unit mean power.
    """
    return _subframe_cached(int(cell_id), int(subframe) % 10).copy()


def nprs_occasion(cell_id: int, num_subframes: int = 40) -> np.ndarray:
    """The ``num_subframes`` consecutive NPRS subframes of one positioning occasion (N_NPRS).

    Returns:
        ``(num_subframes, 1920)`` complex samples.
    """
    return np.stack([nprs_subframe(cell_id, s) for s in range(num_subframes)])


def correlate(
    rx: Array, ref: Array, max_lag: int, upsample: int = 1, min_lag: int = -16,
    band_edge_hz: float | None = None, magnitude: bool = True,
) -> tuple[Array, Array]:
    """Cross-correlation magnitude |R(tau)| = |sum_n rx[n + tau] conj(ref[n])| on a fine lag grid.

    Computed by FFT with zero-padding of the cross spectrum (band-limited interpolation).  The
    window starts before lag 0 (``min_lag``) because the main lobe of a path at delay 0 begins
    earlier: the first-tap crossing of a 180 kHz pulse lies ~2.9 us before the path.

    Args:
        rx: ``(..., num_samples)`` received samples (num_samples >= len(ref) + max_lag).
        ref: ``(len_ref,)`` reference samples.
        max_lag: largest lag in samples.
        upsample: interpolation factor of the lag grid.
        min_lag: smallest (negative) lag in samples.
        band_edge_hz: channel filter: bins with ``|f| > band_edge_hz`` are zeroed (None: all).
        magnitude: return |R| (True) or the complex R (False, for coherent averaging [A-6]).

    Returns:
        ``(lags_s, magnitude)``: ``(num_lags,)`` lags [s] (min_lag .. max_lag, step
        1/(upsample FS)) and ``(..., num_lags)`` |R| (or R).
    """
    n = rx.shape[-1]
    ref_pad = jnp.zeros(n, dtype=jnp.complex128 if rx.dtype == jnp.complex128 else rx.dtype)
    ref_pad = ref_pad.at[: ref.shape[-1]].set(ref)
    spec = jnp.fft.fft(rx) * jnp.conj(jnp.fft.fft(ref_pad))
    if band_edge_hz is not None:
        spec = jnp.where(jnp.abs(jnp.fft.fftfreq(n, d=1.0 / FS)) <= band_edge_hz, spec, 0.0)
    # zero-pad the spectrum in the middle (between positive and negative frequencies)
    half = n // 2
    pad = jnp.zeros((*spec.shape[:-1], n * (upsample - 1)), dtype=spec.dtype)
    spec_up = jnp.concatenate([spec[..., :half], pad, spec[..., half:]], axis=-1)
    r = jnp.fft.ifft(spec_up) * upsample
    first = min_lag * upsample  # negative lags wrap to the end of the circular correlation
    r = jnp.roll(r, -first, axis=-1)
    num_lags = (max_lag - min_lag) * upsample + 1
    lags = (first + jnp.arange(num_lags)) / (upsample * FS)
    r = r[..., :num_lags]
    return lags, jnp.abs(r) if magnitude else r


def first_tap(lags_s: Array, r_ave: Array, zeta: float = 0.5, interpolate: bool = True) -> Array:
    """First-tap TOA (4.3): the earliest lag with R_ave(tau) >= zeta * max R_ave.

    With ``interpolate`` the crossing of the level zeta * max is located by linear interpolation
    between the last lag below and the first lag above it [N-16]: the correlation of a 180 kHz
    signal sampled at 1.92 MHz is ten times oversampled, so the crossing is resolved far below
    the lag step.

    Args:
        lags_s: ``(num_lags,)`` lag grid [s], increasing and evenly spaced.
        r_ave: ``(..., num_lags)`` averaged correlation magnitude.
        zeta: threshold fraction of the peak (0.5 in the thesis, Table 4.2).
        interpolate: refine the crossing between grid points.

    Returns:
        ``(...)`` TOA estimates [s].
    """
    level = zeta * jnp.max(r_ave, axis=-1, keepdims=True)
    k = jnp.argmax(r_ave >= level, axis=-1)
    tau = lags_s[k]
    if not interpolate:
        return tau
    km1 = jnp.maximum(k - 1, 0)
    r_hi = jnp.take_along_axis(r_ave, k[..., None], axis=-1)[..., 0]
    r_lo = jnp.take_along_axis(r_ave, km1[..., None], axis=-1)[..., 0]
    frac = jnp.clip((level[..., 0] - r_lo) / jnp.maximum(r_hi - r_lo, 1e-300), 0.0, 1.0)
    step = lags_s[1] - lags_s[0]
    return jnp.where(k > 0, tau - (1.0 - frac) * step, tau)


def first_tap_offset(
    ref: Array, zeta: float = 0.5, upsample: int = 4, window_s: float = 25e-6,
    averaging: str = "magnitude",
) -> float:
    """Offset [s] between the path delay and the raw first-tap estimate of the noise-free pulse.

    The offset is a property of the reference occasion (its band-limited autocorrelation,
    averaged as the receiver averages), of ``zeta`` and of the lag grid: it is measured by the
    receiver itself on one noise-free path at delay 0.

    Args:
        ref: ``(num_subframes, 1920)`` reference subframes (:func:`nprs_occasion`).
        averaging: ``"magnitude"`` or ``"coherent"`` [A-6].
    """
    ref = jnp.asarray(ref)
    lags, r_ave = _averaged_correlation(
        jax.random.PRNGKey(0), ref, 0.0, jnp.ones(1, ref.dtype), jnp.zeros(1), None,
        window_s, upsample, averaging=averaging,
    )
    return float(-first_tap(lags, r_ave, zeta))


def _averaged_correlation(key, ref, delay_s, taps, tap_delays_s, snr_db, window_s, upsample,
                          band_edge_hz=None, averaging="magnitude"):
    """R_ave over the occasion [A-6]: received subframes correlated with the reference, then
    ``|mean_s R_s|`` (coherent) or ``mean_s |R_s|`` (magnitude)."""
    _check_averaging(averaging)
    num_sub, n_ref = ref.shape
    max_lag = int(np.ceil(window_s * FS))
    n = int(2 ** np.ceil(np.log2(n_ref + max_lag + 32)))  # FFT-friendly length
    taps = jnp.broadcast_to(jnp.asarray(taps), (num_sub, jnp.shape(taps)[-1]))
    delays = jnp.asarray(tap_delays_s) + delay_s
    padded = jnp.concatenate([ref, jnp.zeros((num_sub, n - n_ref), dtype=ref.dtype)], axis=1)
    rx = jax.vmap(lambda s, t: apply_channel(s, t, delays, FS))(padded, taps)
    if snr_db is not None:
        sd = jnp.sqrt(10.0 ** (-jnp.asarray(snr_db) / 10.0) / 2.0)
        kr, ki = jax.random.split(key)
        rx = rx + sd * (jax.random.normal(kr, rx.shape) + 1j * jax.random.normal(ki, rx.shape))
    coherent = averaging == "coherent"
    lags, r = jax.vmap(lambda r, u: correlate(r, u, max_lag, upsample, band_edge_hz=band_edge_hz,
                                              magnitude=not coherent))(rx, ref)
    if coherent:
        return lags[0], jnp.abs(jnp.mean(r, axis=0))
    return lags[0], jnp.mean(r, axis=0)


def estimate_toa(
    key: Array,
    ref: Array,
    delay_s: float,
    taps: Array,
    tap_delays_s: Array,
    snr_db: float,
    *,
    window_s: float = 25e-6,
    zeta: float = 0.5,
    upsample: int = 4,
    offset_s: float = 0.0,
    band_edge_hz: float | None = None,
    averaging: str = "magnitude",
) -> Array:
    """Simulate one positioning occasion and return the first-tap TOA estimate [s] (4.2)-(4.3).

    Each subframe s: r_s = (u_s * h_s)(t - delay) + w_s, w ~ CN(0, 10^(-snr/10)) per sample
    (the reference has unit power, so ``snr_db`` is the per-sample SNR before correlation;
    the correlation over 1920 x N_NPRS samples adds ~49 dB of processing gain at N_NPRS = 40).

    Args:
        key: PRNG key (noise).
        ref: ``(num_subframes, 1920)`` reference subframes of the cell (:func:`nprs_occasion`).
        delay_s: true propagation delay [s] (0 <= delay < window_s).
        taps: ``(num_taps,)`` gains constant over the occasion, or ``(num_subframes, num_taps)``
            (time-varying fading).
        tap_delays_s: ``(num_taps,)`` excess delays of the taps [s].
        snr_db: per-sample SNR of this cell [dB].
        window_s: search window of lags [s].
        zeta: first-tap threshold (4.3).
        upsample: lag-grid interpolation factor (4: a 130 ns grid, refined by interpolation).
        offset_s: pulse offset added to the raw first-tap lag (:func:`first_tap_offset`).
        band_edge_hz: the receiver's channel filter (None: no filter).
        averaging: ``"magnitude"`` (mean of |R_s|) or ``"coherent"`` (|mean of R_s|) [A-6].

    Returns:
        Scalar TOA estimate [s].
    """
    lags, r_ave = _averaged_correlation(
        key, jnp.asarray(ref), delay_s, taps, tap_delays_s, snr_db, window_s, upsample,
        band_edge_hz, averaging,
    )
    return first_tap(lags, r_ave, zeta) + offset_s


# ---------------------------------------------------------------------------------------------
# Fast receiver: frequency-domain correlation, channel gain, detection test
# ---------------------------------------------------------------------------------------------


class Receiver(NamedTuple):
    """Precomputed pieces of the band-limited correlation receiver (a pytree of arrays).

    Attributes:
        freqs: ``(B,)`` [Hz] in-band FFT bins of the zero-padded subframe.
        spectra: ``(num_subframes, B)`` reference spectra U_s(f) at those bins.
        lags_s: ``(L,)`` [s] lags of the search window.
        window: ``(B, L)`` ``exp(2 pi i f tau) / n``: cross spectrum -> correlation at the lags.
        noise: ``(B, L0)`` the same for the noise-floor lags (100-300 us before the window).
        n: ``()`` FFT length (float).
        zeta: ``()`` first-tap threshold (4.3).
        offset_s: ``()`` calibrated first-tap offset [s] (:func:`first_tap_offset`).
        kappa: ``()`` detection factor ``1 + detect_sigmas cv`` (:func:`detection_factor`).
        sidelobe: ``()`` mean sidelobe level of the noise-free pulse relative to its peak.
        coherent: ``()`` bool, R_ave = |mean_s R_s| (coherent) instead of mean_s |R_s| [A-6].
    """

    freqs: Array
    spectra: Array
    lags_s: Array
    window: Array
    noise: Array
    n: Array
    zeta: Array
    offset_s: Array
    kappa: Array
    sidelobe: Array
    coherent: Array = False


class Occasion(NamedTuple):
    """One positioning occasion at the receiver (leaves batch under ``vmap``).

    Attributes:
        toa_s: first-tap TOA estimate [s] (4.3), calibrated.
        detected: the detection test passed [S-7].
        peak_to_floor: ``max R_ave / floor``.
        gain: channel power gain of the occasion, ``mean_s sum_l |alpha_{s,l}|^2`` (mean 1).
    """

    toa_s: Array
    detected: Array
    peak_to_floor: Array
    gain: Array


def detection_factor(num_subframes: int, detect_sigmas: float = 4.5,
                     averaging: str = "magnitude") -> float:
    """``1 + detect_sigmas * cv``, ``cv`` the coefficient of variation of R_ave at a noise-only
    lag: ``sqrt((4 - pi) / pi) / sqrt(num_subframes)`` for a magnitude average of
    ``num_subframes`` Rayleigh variables, ``sqrt((4 - pi) / pi)`` for the magnitude of a coherent
    average (one Rayleigh variable) [A-6].  The test ``zeta peak >= factor * floor`` then asks
    the first-tap level to clear the noise floor by ``detect_sigmas`` noise standard
    deviations [S-7]."""
    _check_averaging(averaging)
    looks = num_subframes if averaging == "magnitude" else 1
    return 1.0 + detect_sigmas * float(np.sqrt((4.0 - np.pi) / np.pi) / np.sqrt(looks))


def make_receiver(
    ref: Array,
    *,
    zeta: float = 0.5,
    upsample: int = 4,
    window_s: float = 25e-6,
    min_lag: int = -16,
    band_edge_hz: float = BAND_EDGE_HZ,
    noise_lags_s: tuple[float, float] = (-300e-6, -100e-6),
    num_noise_lags: int = 64,
    detect_sigmas: float = 4.5,
    averaging: str = "magnitude",
) -> Receiver:
    """Build the fast receiver for the reference occasion ``ref``.

    The lag grid is that of :func:`correlate` (``min_lag .. ceil(window_s FS)`` samples, step
    ``1 / (upsample FS)``), the FFT length that of :func:`estimate_toa`, so with
    ``band_edge_hz`` both compute the same R_ave.

    Args:
        ref: ``(num_subframes, 1920)`` reference subframes (:func:`nprs_occasion`).
        zeta: first-tap threshold (4.3).
        upsample, window_s, min_lag: lag grid.
        band_edge_hz: channel filter edge [Hz].
        noise_lags_s: range of the noise-floor lags [s] (before the window; circular).
        num_noise_lags: number of noise-floor lags (evenly spaced).
        detect_sigmas: margin of the detection test in noise standard deviations [S-7].
        averaging: ``"magnitude"`` (mean_s |R_s|) or ``"coherent"`` (|mean_s R_s|) [A-6].
    """
    _check_averaging(averaging)
    ref = np.asarray(ref)
    num_sub, n_ref = ref.shape
    max_lag = int(np.ceil(window_s * FS))
    n = int(2 ** np.ceil(np.log2(n_ref + max_lag + 32)))
    f_all = np.fft.fftfreq(n, d=1.0 / FS)
    bins = np.flatnonzero(np.abs(f_all) <= band_edge_hz)
    freqs = f_all[bins]
    padded = np.concatenate([ref, np.zeros((num_sub, n - n_ref), dtype=ref.dtype)], axis=1)
    spectra = np.fft.fft(padded, axis=1)[:, bins]
    num_lags = (max_lag - min_lag) * upsample + 1
    lags = (min_lag * upsample + np.arange(num_lags)) / (upsample * FS)
    noise_lags = np.linspace(noise_lags_s[0], noise_lags_s[1], num_noise_lags)
    window = np.exp(2j * np.pi * freqs[:, None] * lags[None, :]) / n
    noise = np.exp(2j * np.pi * freqs[:, None] * noise_lags[None, :]) / n
    rx = Receiver(jnp.asarray(freqs), jnp.asarray(spectra), jnp.asarray(lags),
                  jnp.asarray(window), jnp.asarray(noise), jnp.asarray(float(n)),
                  jnp.asarray(zeta), jnp.asarray(0.0),
                  jnp.asarray(detection_factor(num_sub, detect_sigmas, averaging)),
                  jnp.asarray(0.0), jnp.asarray(averaging == "coherent"))
    # calibration: the raw first-tap lag and the sidelobe level of one noise-free path at 0
    raw = _calibration_occasion(rx)
    return rx._replace(offset_s=-raw.toa_s, sidelobe=1.0 / raw.peak_to_floor)


@jax.jit
def _calibration_occasion(rx: Receiver) -> Occasion:
    """One noise-free path at delay 0 through ``rx`` (one compiled program per receiver
    shape, not one per operation: make_receiver runs in every study and test)."""
    return receive_occasion(jax.random.PRNGKey(0), rx, 0.0, jnp.ones(1, rx.spectra.dtype),
                            jnp.zeros(1), None)


def cross_spectra(key: Array, rx: Receiver, delay_s, taps: Array, tap_delays_s: Array,
                  snr_db) -> tuple[Array, Array]:
    """In-band cross spectra of the received subframes with the reference (4.2).

    ``X_s(f) = |U_s(f)|^2 H_s(f) + W_s(f) U_s(f)^*``, ``H_s(f) = sum_l alpha_{s,l}
    exp(-2 pi i f (tau_l + delay))``, ``W_s(f) ~ CN(0, n 10^(-snr/10))`` (the FFT of white noise
    of per-sample SNR ``snr_db`` against the unit-power reference).

    Args:
        taps: ``(num_taps,)`` (block fading) or ``(num_subframes, num_taps)`` complex gains.
        tap_delays_s: ``(num_taps,)`` [s]; delay_s: bulk delay [s]; snr_db: dB or None.

    Returns:
        ``(X (num_subframes, B), gain ())``.
    """
    u = rx.spectra
    num_sub = u.shape[0]
    taps = jnp.broadcast_to(jnp.asarray(taps), (num_sub, jnp.shape(taps)[-1]))
    phase = jnp.exp(-2j * jnp.pi * rx.freqs[None, :]
                    * (jnp.asarray(tap_delays_s)[:, None] + delay_s))  # (L, B)
    h = taps @ phase
    x = (jnp.abs(u) ** 2) * h
    if snr_db is not None:
        sd = jnp.sqrt(rx.n * 10.0 ** (-jnp.asarray(snr_db) / 10.0) / 2.0)
        kr, ki = jax.random.split(key)
        w = sd * (jax.random.normal(kr, u.shape) + 1j * jax.random.normal(ki, u.shape))
        x = x + w * jnp.conj(u)
    gain = jnp.mean(jnp.sum(jnp.abs(taps) ** 2, axis=-1))
    return x, gain


def occasion_from_spectra(rx: Receiver, x: Array, gain) -> Occasion:
    """R_ave on the window (coherent or magnitude average [A-6]), first-tap TOA (4.3), detection
    test [S-7]."""
    def coherent():
        xm = jnp.mean(x, axis=0)
        return jnp.abs(xm @ rx.window), jnp.mean(jnp.abs(xm @ rx.noise))

    def magnitude():
        return jnp.mean(jnp.abs(x @ rx.window), axis=0), jnp.mean(jnp.abs(x @ rx.noise))

    r_ave, floor = lax.cond(rx.coherent, coherent, magnitude)
    peak = jnp.max(r_ave)
    toa = first_tap(rx.lags_s, r_ave, rx.zeta) + rx.offset_s
    detected = (rx.zeta - rx.sidelobe) * peak >= rx.kappa * floor
    return Occasion(toa, detected, peak / floor, jnp.asarray(gain))


def receive_occasion(key: Array, rx: Receiver, delay_s, taps: Array, tap_delays_s: Array,
                     snr_db) -> Occasion:
    """Simulate one positioning occasion with the fast receiver (4.2)-(4.3) and [S-7].

    Args:
        key: PRNG key (noise).
        rx: :func:`make_receiver`.
        delay_s: true propagation delay [s] (0 <= delay < window).
        taps: ``(num_taps,)`` or ``(num_subframes, num_taps)`` complex gains.
        tap_delays_s: ``(num_taps,)`` excess tap delays [s].
        snr_db: per-sample SNR [dB], or None (noise-free).

    Returns:
        :class:`Occasion`.
    """
    x, gain = cross_spectra(key, rx, delay_s, taps, tap_delays_s, snr_db)
    return occasion_from_spectra(rx, x, gain)
