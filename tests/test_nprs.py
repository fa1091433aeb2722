"""NB-IoT channel models and the NPRS correlation receiver (SPEC.md 5.2-5.4)."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from toapos.models import channel, nprs


def _lfsr_reference(c_init: int, length: int) -> np.ndarray:
    """Independent oracle: the two LFSRs of TS 36.211 7.2 as Python integers (bit i = x(n+i))."""
    x1, x2 = 1, c_init
    out = []
    for n in range(length + 1600):
        if n >= 1600:
            out.append((x1 ^ x2) & 1)
        b1 = ((x1 >> 3) ^ x1) & 1
        b2 = ((x2 >> 3) ^ (x2 >> 2) ^ (x2 >> 1) ^ x2) & 1
        x1 = (x1 >> 1) | (b1 << 30)
        x2 = (x2 >> 1) | (b2 << 30)
    return np.array(out, dtype=np.uint8)


@pytest.mark.parametrize("c_init", [0, 1, 12345, 2**30 + 7])
def test_gold_sequence_matches_bitwise_lfsr(c_init):
    np.testing.assert_array_equal(nprs.gold_sequence(c_init, 300), _lfsr_reference(c_init, 300))


def test_gold_sequence_is_balanced():
    c = nprs.gold_sequence(777, 20000).astype(float)
    # fraction of ones of a pseudo-random sequence: 0.5 within 4 binomial standard errors
    assert abs(c.mean() - 0.5) < 4 * np.sqrt(0.25 / c.size)


def test_subframe_shape_power_and_band():
    u = nprs.nprs_subframe(5, 3)
    assert u.shape == (nprs.SUBFRAME_SAMPLES,)
    assert np.mean(np.abs(u) ** 2) == pytest.approx(1.0)
    # all energy of an OFDM symbol body sits in the 12 subcarriers around DC (180 kHz)
    body = u[10 : 10 + 128]
    spec = np.abs(np.fft.fft(body)) ** 2
    inband = spec[1:7].sum() + spec[-6:].sum()
    assert inband / spec.sum() > 1 - 1e-12
    # cells get different sequences
    assert np.abs(np.vdot(nprs.nprs_subframe(5, 3), nprs.nprs_subframe(6, 3))) < 0.2 * u.size


def test_delay_signal_integer_delay_is_a_shift():
    x = jnp.asarray(np.random.default_rng(0).normal(size=64) + 0j)
    y = channel.delay_signal(x, 5 / nprs.FS, nprs.FS)
    np.testing.assert_allclose(np.asarray(y), np.roll(np.asarray(x), 5), atol=1e-12)


def test_apply_channel_is_the_sum_of_delayed_taps():
    rng = np.random.default_rng(1)
    x = jnp.asarray(rng.normal(size=256) + 1j * rng.normal(size=256))
    taps = jnp.asarray([0.8 + 0.1j, -0.3j, 0.2])
    delays = jnp.asarray([1e-7, 4.3e-7, 2.5e-6])
    pairs = zip(taps, delays, strict=True)
    expected = sum(t * channel.delay_signal(x, d, nprs.FS) for t, d in pairs)
    np.testing.assert_allclose(
        np.asarray(channel.apply_channel(x, taps, delays, nprs.FS)), np.asarray(expected),
        atol=1e-12,
    )


@pytest.mark.parametrize("profile", [channel.EPA, channel.ETU])
def test_tap_powers_match_the_profile(profile):
    taps = channel.draw_taps(jax.random.PRNGKey(3), profile, num_draws=20000)
    power = np.mean(np.abs(np.asarray(taps)) ** 2, axis=0)
    expected = channel.tap_powers(profile)
    assert expected.sum() == pytest.approx(1.0)
    # |alpha|^2 is exponential with mean p: the sample mean has standard error p / sqrt(n)
    np.testing.assert_array_less(np.abs(power - expected), 4 * expected / np.sqrt(20000))


def test_first_tap_takes_the_earliest_lag_above_the_threshold():
    lags = jnp.arange(6) * 1.0
    r = jnp.asarray([0.1, 0.3, 0.6, 0.4, 1.0, 0.2])
    assert float(nprs.first_tap(lags, r, 0.5, interpolate=False)) == 2.0
    assert float(nprs.first_tap(lags, r, 0.9, interpolate=False)) == 4.0
    # interpolated: the level 0.5 is crossed between lag 1 (0.3) and lag 2 (0.6)
    assert float(nprs.first_tap(lags, r, 0.5)) == pytest.approx(1 + 2 / 3)


@pytest.fixture(scope="module")
def occasion():
    return jnp.asarray(nprs.nprs_occasion(11, num_subframes=4))


@pytest.mark.parametrize("delay", [0.0, 1.37e-6, 7.9e-6])
def test_single_path_noise_free_toa_is_exact_to_the_lag_grid(occasion, delay):
    off = nprs.first_tap_offset(occasion)
    one_tap = jnp.asarray([1.0 + 0j])
    tau = nprs.estimate_toa(jax.random.PRNGKey(0), occasion, delay, one_tap, jnp.zeros(1), 200.0,
                            offset_s=off)
    # a delayed band-limited pulse is the same pulse: the calibrated estimate is exact to
    # round-off and interpolation error (far below the 156 m lag step)
    assert abs(float(tau) - delay) * 3e8 < 0.5


def test_rstd_cancels_the_pulse_offset(occasion):
    """Without calibration both TOAs carry the same offset; their difference (4.4) does not."""
    one_tap = jnp.asarray([1.0 + 0j])
    est = [
        nprs.estimate_toa(jax.random.PRNGKey(0), occasion, d, one_tap, jnp.zeros(1), 200.0)
        for d in (2.0e-6, 6.5e-6)
    ]
    assert abs(float(est[1] - est[0]) - 4.5e-6) * 3e8 < 0.5
