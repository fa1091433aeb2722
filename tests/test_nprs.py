"""NB-IoT channel models and the NPRS correlation receiver (thesis eqs. 4.1-4.4)."""

from functools import partial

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


# --- Doppler fading [S-8] ------------------------------------------------------------------


def test_doppler_of_30_kmh_at_2_ghz():
    assert channel.doppler_hz(30.0) == pytest.approx(30 / 3.6 * 2e9 / 299_792_458.0)


def test_jakes_taps_have_the_clarke_autocorrelation_and_the_profile_power():
    from scipy.special import j0

    fd, n, draws = 55.6, 40, 4000
    factor = jnp.asarray(channel.jakes_factor(n, fd))
    keys = jax.random.split(jax.random.PRNGKey(7), draws)
    taps = np.asarray(jax.vmap(lambda k: channel.draw_taps_doppler(k, channel.EPA, factor))(keys))
    p = channel.tap_powers(channel.EPA)
    # power of every tap at every time: exponential |alpha|^2 with mean p, se p / sqrt(draws)
    power = np.mean(np.abs(taps) ** 2, axis=0)  # (n, taps)
    assert np.all(np.abs(power - p) < 5 * p / np.sqrt(draws))
    # normalised autocorrelation of tap 0 against J0(2 pi f_D k 1 ms); |rho_hat - rho| has
    # standard error <= 1 / sqrt(draws)
    a = taps[:, :, 0] / np.sqrt(p[0])
    for lag in (1, 5, 10, 20, 39):
        rho = np.mean(a[:, lag:] * np.conj(a[:, :-lag])).real
        assert abs(rho - j0(2 * np.pi * fd * lag * 1e-3)) < 5 / np.sqrt(draws)
    # taps are independent of each other
    cross = np.mean(taps[:, :, 0] * np.conj(taps[:, :, 1])) / np.sqrt(p[0] * p[1])
    assert abs(cross) < 5 / np.sqrt(draws)


def test_zero_doppler_is_block_fading():
    factor = jnp.asarray(channel.jakes_factor(12, 0.0))
    taps = np.asarray(channel.draw_taps_doppler(jax.random.PRNGKey(2), channel.ETU, factor))
    np.testing.assert_allclose(taps, np.broadcast_to(taps[:1], taps.shape), atol=1e-12)


# --- fast receiver, detection test [S-7], delay bound [S-11] -------------------------------


@pytest.fixture(scope="module")
def rx40():
    return nprs.make_receiver(jnp.asarray(nprs.nprs_occasion(3, num_subframes=40)))


def _td_rx(occ, delay, taps, tap_delays, n, noise=None):
    """Time-domain received subframes (oracle): zero-padded reference through the channel."""
    num, n_ref = occ.shape
    padded = jnp.concatenate([occ, jnp.zeros((num, n - n_ref), occ.dtype)], axis=1)
    taps = jnp.broadcast_to(jnp.asarray(taps), (num, len(tap_delays)))
    out = jax.vmap(lambda s, t: channel.apply_channel(s, t, jnp.asarray(tap_delays) + delay,
                                                      nprs.FS))(padded, taps)
    return out if noise is None else out + noise


@pytest.mark.parametrize("doppler", [0.0, 55.6])
def test_fast_receiver_equals_the_band_limited_fft_correlation(rx40, doppler):
    """Noise-free multipath and with time-domain noise: the frequency-domain R_ave (one matrix
    product on the in-band bins) equals correlate(..., band_edge_hz) of the time-domain signal."""
    occ = jnp.asarray(nprs.nprs_occasion(3, num_subframes=40))
    n = int(rx40.n)
    factor = jnp.asarray(channel.jakes_factor(40, doppler))
    taps = channel.draw_taps_doppler(jax.random.PRNGKey(4), channel.ETU, factor)
    d = np.asarray(channel.ETU.delays_s)
    kr, ki = jax.random.split(jax.random.PRNGKey(9))
    noise = 0.3 * (jax.random.normal(kr, (40, n)) + 1j * jax.random.normal(ki, (40, n)))
    for w in (None, noise):
        sig = _td_rx(occ, 3.1e-6, taps, d, n, w)
        lags, mag = jax.vmap(lambda r, u: nprs.correlate(
            r, u, 48, 4, band_edge_hz=nprs.BAND_EDGE_HZ))(sig, occ)
        f = np.fft.fftfreq(n, 1 / nprs.FS)
        x = np.fft.fft(np.asarray(sig), axis=1)[:, np.abs(f) <= nprs.BAND_EDGE_HZ]
        x = x * np.conj(np.asarray(rx40.spectra))
        r_fast = np.mean(np.abs(x @ np.asarray(rx40.window)), axis=0)
        np.testing.assert_allclose(r_fast, np.mean(np.asarray(mag), axis=0), rtol=1e-9,
                                   atol=1e-9 * r_fast.max())
        np.testing.assert_allclose(np.asarray(rx40.lags_s), np.asarray(lags[0]), atol=1e-15)
    # the noise-free TOA of the fast receiver = that of the time-domain receiver
    occ_fast = nprs.receive_occasion(jax.random.PRNGKey(0), rx40, 3.1e-6, taps, d, None)
    td = nprs.estimate_toa(jax.random.PRNGKey(0), occ, 3.1e-6, taps, d, None,
                           band_edge_hz=nprs.BAND_EDGE_HZ, offset_s=float(rx40.offset_s))
    assert float(occ_fast.toa_s) == pytest.approx(float(td), abs=1e-12)
    assert float(occ_fast.gain) == pytest.approx(float(np.mean(np.sum(np.abs(taps) ** 2, -1))))


@pytest.fixture(scope="module")
def rx40_coherent():
    return nprs.make_receiver(jnp.asarray(nprs.nprs_occasion(3, num_subframes=40)),
                              averaging="coherent")


def test_coherent_fast_receiver_equals_the_time_domain_average_and_its_toa(rx40_coherent):
    """Coherent averaging [A-6]: |mean_s R_s| of the fast receiver equals |mean_s R_s| of the
    band-limited time-domain correlation, with noise and Doppler fading; the noise-free TOA
    equals estimate_toa(averaging="coherent")."""
    rx = rx40_coherent
    occ = jnp.asarray(nprs.nprs_occasion(3, num_subframes=40))
    n = int(rx.n)
    taps = channel.draw_taps_doppler(jax.random.PRNGKey(4), channel.ETU,
                                     jnp.asarray(channel.jakes_factor(40, 18.5)))
    d = np.asarray(channel.ETU.delays_s)
    kr, ki = jax.random.split(jax.random.PRNGKey(9))
    noise = 0.3 * (jax.random.normal(kr, (40, n)) + 1j * jax.random.normal(ki, (40, n)))
    sig = _td_rx(occ, 3.1e-6, taps, d, n, noise)
    _, r = jax.vmap(lambda a, u: nprs.correlate(a, u, 48, 4, band_edge_hz=nprs.BAND_EDGE_HZ,
                                                magnitude=False))(sig, occ)
    f = np.fft.fftfreq(n, 1 / nprs.FS)
    x = np.fft.fft(np.asarray(sig), axis=1)[:, np.abs(f) <= nprs.BAND_EDGE_HZ]
    x = x * np.conj(np.asarray(rx.spectra))
    r_fast = np.abs(np.mean(x, axis=0) @ np.asarray(rx.window))
    np.testing.assert_allclose(r_fast, np.abs(np.mean(np.asarray(r), axis=0)), rtol=1e-9,
                               atol=1e-9 * r_fast.max())
    occ_fast = nprs.receive_occasion(jax.random.PRNGKey(0), rx, 3.1e-6, taps, d, None)
    td = nprs.estimate_toa(jax.random.PRNGKey(0), occ, 3.1e-6, taps, d, None,
                           band_edge_hz=nprs.BAND_EDGE_HZ, offset_s=float(rx.offset_s),
                           averaging="coherent")
    assert float(occ_fast.toa_s) == pytest.approx(float(td), abs=1e-12)


def test_coherent_and_magnitude_averages_agree_for_a_constant_channel():
    """Block fading without noise: the subframes' correlations differ only in their sidelobes
    (different sequences), so the two averages have the same peak and the same first tap up to
    the sidelobe differences; with one subframe they are identical."""
    occ = jnp.asarray(nprs.nprs_occasion(5, num_subframes=1))
    taps = channel.draw_taps(jax.random.PRNGKey(2), channel.EPA)
    d = channel.EPA.delays_s
    a, b = (nprs.estimate_toa(jax.random.PRNGKey(0), occ, 4e-6, taps, d, None,
                              band_edge_hz=nprs.BAND_EDGE_HZ, averaging=m)
            for m in ("magnitude", "coherent"))
    assert float(a) == pytest.approx(float(b), abs=1e-15)
    with pytest.raises(ValueError, match="averaging"):
        nprs.make_receiver(occ, averaging="mean")


def test_coherent_peak_loses_the_clarke_correlation_of_the_occasion(rx40_coherent):
    """One path under Clarke/Jakes fading [S-8], no noise: at the path's lag the coherent
    average is mean_s(alpha_s) E (E the subframe energy), so the peak power relative to a
    constant unit channel is |mean_s alpha_s|^2 with expectation (1/N^2) sum_ij J0(2 pi f_D
    |i - j| dt) -- the Doppler loss of coherent averaging (closed form)."""
    from scipy.special import j0

    rx = rx40_coherent
    one = channel.TDLProfile("one", np.zeros(1), np.zeros(1))
    unit, _ = nprs.cross_spectra(None, rx, 2e-6, jnp.ones(1, complex), jnp.zeros(1), None)
    r0 = jnp.max(jnp.abs(jnp.mean(unit, axis=0) @ rx.window))
    t = np.arange(40) * 1e-3

    @jax.jit  # the Doppler factor is an argument: one compilation for both f_D
    @partial(jax.vmap, in_axes=(0, None))
    def peak(k, factor):
        x, _ = nprs.cross_spectra(None, rx, 2e-6, channel.draw_taps_doppler(k, one, factor),
                                  jnp.zeros(1), None)
        return (jnp.max(jnp.abs(jnp.mean(x, axis=0) @ rx.window)) / r0) ** 2

    for f_d in (5.6, 55.6):
        factor = jnp.asarray(channel.jakes_factor(40, f_d))
        p = np.asarray(peak(jax.random.split(jax.random.PRNGKey(11), 1000), factor))
        expected = np.mean(j0(2 * np.pi * f_d * np.abs(t[:, None] - t[None, :])))
        # |mean alpha|^2 is exponential (sd = mean): 1000 draws give a 3 % standard error
        assert np.mean(p) == pytest.approx(expected, rel=0.1)


def test_coherent_noise_is_never_detected(rx40_coherent):
    """Noise only, coherent average: every lag is one Rayleigh variable, the detection factor
    uses cv = sqrt((4 - pi) / pi) (no 1/sqrt(N)); none of 1000 noise-only occasions passes
    (3000 in the slow run, test_noise_only_occasions_are_never_detected_at_full_size)."""
    assert float(rx40_coherent.kappa) == pytest.approx(
        1 + 4.5 * np.sqrt((4 - np.pi) / np.pi))
    assert not _noise_only(rx40_coherent, 1000)[0].detected.any()


def test_calibrated_single_path_is_unbiased(rx40):
    one = jnp.ones(1, complex)
    for delay in (0.7e-6, 5.3e-6, 11.1e-6):
        occ = nprs.receive_occasion(jax.random.PRNGKey(0), rx40, delay, one, jnp.zeros(1), None)
        assert abs(float(occ.toa_s) - delay) * 3e8 < 0.5 and bool(occ.detected)


@jax.jit
@partial(jax.vmap, in_axes=(0, None, None))
def _noise_only_batch(k, rx, snr):
    # the receiver is an argument (its averaging a traced flag): one compilation serves the
    # magnitude and the coherent receivers of equal size
    zero = jnp.zeros(1, complex)
    x, gain = nprs.cross_spectra(k, rx, 0.0, zero, jnp.zeros(1), snr)
    return nprs.occasion_from_spectra(rx, x, gain), jnp.abs(x @ rx.noise)


def _noise_only(rx, num, snr=-10.0, seed=5):
    """``num`` noise-only occasions through ``rx``: the Occasion and the noise lags' |R_s|
    (``(num, num_subframes, 64)``), both from the same cross spectra."""
    occ, floor = _noise_only_batch(jax.random.split(jax.random.PRNGKey(seed), num), rx,
                                   jnp.asarray(snr))
    return jax.tree.map(np.asarray, occ), np.asarray(floor)


def test_noise_floor_is_the_rayleigh_mean_and_noise_is_never_detected(rx40):
    """Noise only: every lag's |R_s| is Rayleigh with E|R| = sqrt(pi/4 var), var = sigma^2
    sum_f |U_s(f)|^2 / n, and the magnitude average over the N = 40 subframes has the
    coefficient of variation sqrt((4 - pi) / pi) / sqrt(N) that the detection factor is built
    from [S-7]; the test passes with probability < 1e-4 per occasion, so none of 1000
    noise-only occasions may pass (3000 in the slow run)."""
    snr = -10.0
    occ, r = _noise_only(rx40, 1000, snr)
    assert not np.any(occ.detected)
    var = 10 ** (-snr / 10) * np.sum(np.abs(np.asarray(rx40.spectra)) ** 2, axis=1) / float(rx40.n)
    expected = np.mean(np.sqrt(np.pi / 4 * var))
    # the mean over 1000 occasions x 40 subframes x 64 lags: well below 1 % standard error
    assert np.mean(r) == pytest.approx(expected, rel=0.02)
    # cv of the 40-subframe average at each noise lag over the 1000 occasions: its standard
    # error is ~cv / sqrt(2 x 1000) = 2.2 % per lag, less pooled over the 64 lags
    ave = r.mean(axis=1)  # (occasions, lags)
    cv = np.mean(ave.std(axis=0, ddof=1) / ave.mean(axis=0))
    assert cv == pytest.approx(np.sqrt((4 - np.pi) / np.pi) / np.sqrt(40), rel=0.05)


@pytest.mark.slow
@pytest.mark.parametrize("averaging", ["magnitude", "coherent"])
def test_noise_only_occasions_are_never_detected_at_full_size(rx40, rx40_coherent, averaging):
    """The false-alarm checks above at 3000 noise-only occasions (a false-alarm rate of 1e-3
    fails with probability 0.95, against 0.63 with the default run's 1000)."""
    rx = rx40 if averaging == "magnitude" else rx40_coherent
    assert not _noise_only(rx, 3000)[0].detected.any()


def test_detection_rejects_deep_fades_that_would_report_noise(rx40):
    """EPA at -13 dB: occasions failing the test include the noise-led first taps (km early);
    the detected ones never are."""
    d = jnp.asarray(channel.EPA.delays_s)
    f = jax.jit(jax.vmap(lambda k: nprs.receive_occasion(
        k, rx40, 6e-6, channel.draw_taps(jax.random.fold_in(k, 1), channel.EPA), d, -13.0)))
    occ = f(jax.random.split(jax.random.PRNGKey(8), 600))
    err = (np.asarray(occ.toa_s) - 6e-6) * 3e8
    det = np.asarray(occ.detected)
    assert 0.0 < det.mean() < 1.0
    assert np.max(np.abs(err[det])) < 600.0
    assert np.min(err[~det]) < -1000.0
    # strong single path: always detected
    one = nprs.receive_occasion(jax.random.PRNGKey(1), rx40, 6e-6, jnp.ones(1, complex),
                                jnp.zeros(1), -5.0)
    assert bool(one.detected)


def test_toa_bound_matches_finite_difference_fisher_information(rx40):
    """J = (2 / sigma^2) sum |d s / d tau|^2 of the band-limited received signal by central
    differences in the time domain, against the Parseval form of toa_crlb_m [S-11]."""
    from toapos.analysis.studies.nbiot import toa_crlb_m

    occ = jnp.asarray(nprs.nprs_occasion(3, num_subframes=40))
    n = int(rx40.n)
    f = np.fft.fftfreq(n, 1 / nprs.FS)
    keep = np.abs(f) <= nprs.BAND_EDGE_HZ

    def band_limited(delay):
        s = np.fft.fft(np.asarray(_td_rx(occ, delay, jnp.ones(1, complex), [0.0], n)), axis=1)
        return np.fft.ifft(np.where(keep, s, 0.0), axis=1)

    eps = 1e-9
    deriv = (band_limited(2e-6 + eps) - band_limited(2e-6 - eps)) / (2 * eps)
    snr_db = -10.0
    sigma2 = 10 ** (-snr_db / 10)
    info = 2.0 / sigma2 * np.sum(np.abs(deriv) ** 2)
    assert toa_crlb_m(rx40, snr_db) == pytest.approx(3e8 / np.sqrt(info) * 299_792_458.0 / 3e8,
                                                     rel=1e-4)


@pytest.mark.slow
def test_first_tap_errors_respect_the_delay_bound(rx40):
    """Single path in white noise: the first-tap estimator's sd is not below the CRLB."""
    from toapos.analysis.studies.nbiot import toa_crlb_m

    one = jnp.ones(1, complex)
    for snr in (-15.0, -5.0):
        f = jax.jit(jax.vmap(lambda k, s=snr: nprs.receive_occasion(k, rx40, 4e-6, one,
                                                                    jnp.zeros(1), s)))
        occ = f(jax.random.split(jax.random.PRNGKey(3), 800))
        e = (np.asarray(occ.toa_s) - 4e-6) * 299_792_458.0
        # sample sd of 800 draws: relative standard error ~2.5 %
        assert np.std(e) > 0.9 * toa_crlb_m(rx40, snr)
