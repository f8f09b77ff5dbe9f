"""Actuator limits against the adaptive solver; the random inputs' statistics and reproducibility."""

import numpy as np
import pytest

import dsude_jax as dj

J = (0.1025, 0.0859, 0.115)
G = dj.DSUDEGains.table1()


U_LIMIT, RATE_LIMIT = [0.5, 0.35, 3.0], 30.0
# stored by make_reference.py (its integrate's specification)
SOLVER_RUNS = {
    "torque_and_slew_limits": dict(
        gains={k: np.asarray(v, float).tolist() for k, v in G._asdict().items()},
        loop=dict(J=list(J), Ta=0.05, td=0.04, tau_d=[0.05, 0.02, 0.01], u_limit=U_LIMIT, rate_limit=RATE_LIMIT),
        solve=dict(rtol=1e-9, atol=1e-11),
        report=["metrics"],
    )
}


@pytest.mark.x64
def test_saturation_and_slew_limit_against_adaptive_solver():
    """Both limits bind (Table 1 commands up to 0.62 / 0.44 / 15.7 N m). At the kinks
    RK4 drops to low order, so this is held to the core accuracy bar (0.5%) at the
    default dt; measured: RMS 1e-4, peaks 1.6e-3 relative at 5 ms."""
    import make_reference as mr

    ref = mr.stored_run("torque_and_slew_limits")
    unlimited = dj.evaluate(dj.paper_scenario(dtype="float64"), G)
    m = dj.evaluate(dj.paper_scenario(dtype="float64", u_limit=U_LIMIT, rate_limit=RATE_LIMIT), G)
    assert int(m.status) == dj.OK
    # The limits change the answer (peaks +14%, +5%, +45%), and the simulator follows.
    assert np.all(np.abs(ref["peak"] / np.asarray(unlimited.peak) - 1) > 0.03)
    np.testing.assert_allclose(m.rms, ref["rms"], rtol=5e-3)
    np.testing.assert_allclose(m.peak, ref["peak"], rtol=5e-3)


def test_saturated_command_never_exceeds_the_limit():
    out = dj.simulate(dj.paper_scenario(T=10.0, u_limit=0.3, rms_window=(8.0, 10.0)), G)
    tau = np.asarray(out.tau)
    # tau follows a first-order lag of a command clipped to +-0.3 (plus d_a = 0): it stays inside.
    assert np.max(np.abs(tau)) <= 0.3 + 1e-6
    assert np.max(np.abs(tau)) > 0.29


NOISY = dict(Theta_noise=2e-3, omega_noise=1e-2, tau_noise=0.03, tau_noise_tc=0.1, T=20.0)


def test_noise_statistics():
    """Sensor noise has the requested std per sample; the OU torque its stationary std
    and the lag-one autocorrelation exp(-dt / tc) of its exact discretization."""
    seeds = np.arange(32)
    sc = dj.paper_scenario(noise_seed=seeds, **NOISY)
    out = dj.simulate(sc, G)
    n_Theta = np.asarray(out.Theta_meas - out.Theta)[:, :-1]
    assert abs(n_Theta.std() / NOISY["Theta_noise"] - 1) < 0.01
    eta = np.asarray(out.tau_noise)[:, :-1]
    assert abs(eta.std() / NOISY["tau_noise"] - 1) < 0.03
    lag1 = np.mean(eta[:, 1:] * eta[:, :-1]) / np.mean(eta * eta)
    assert abs(lag1 - np.exp(-sc.dt / NOISY["tau_noise_tc"])) < 0.01
    # Different seeds give independent draws.
    c = np.corrcoef(n_Theta[0, :, 0], n_Theta[1, :, 0])[0, 1]
    assert abs(c) < 0.1


def test_noise_is_a_function_of_the_key_only():
    """A sample's noise does not depend on its batch neighbours, its position or chunking."""
    sc = dj.paper_scenario(**NOISY)
    alone = dj.evaluate(sc.replace(noise_seed=7), G)
    seeds = np.arange(300)  # > CPU chunk: runs as several sequential chunks
    batch = dj.evaluate(sc.replace(noise_seed=seeds), G)
    np.testing.assert_allclose(batch.rms[7], alone.rms, rtol=1e-5)  # float32, other vector width
    assert len(np.unique(np.asarray(batch.rms[:, 0]))) == 300
    again = dj.evaluate(sc.replace(noise_seed=7), G)
    np.testing.assert_array_equal(again.rms, alone.rms)


def test_noise_degrades_tracking_and_zero_noise_is_the_paper_run():
    clean = dj.evaluate(dj.paper_scenario(), G)
    zero = dj.evaluate(dj.paper_scenario(noise_seed=3), G)
    np.testing.assert_array_equal(zero.rms, clean.rms)
    noisy = dj.evaluate(dj.paper_scenario(noise_seed=np.arange(8), **NOISY), G)
    assert np.all(noisy.ok)
    assert np.all(np.mean(np.asarray(noisy.rms), axis=0) > np.asarray(clean.rms))


def test_noise_period_makes_the_realization_independent_of_dt():
    """With noise_period fixed, dt = 5 ms and dt = 1 ms see the same draws at the same times."""
    kw = dict(NOISY, T=2.0, rms_window=(1.0, 2.0), peak_after=1.0, noise_period=5e-3, noise_seed=11)
    coarse = dj.simulate(dj.paper_scenario(dt=5e-3, **kw), G)
    fine = dj.simulate(dj.paper_scenario(dt=1e-3, **kw), G)
    np.testing.assert_allclose(fine.tau_noise[::5], coarse.tau_noise, rtol=1e-6)
    n_fine = np.asarray(fine.Theta_meas - fine.Theta)[::5]
    np.testing.assert_allclose(n_fine[:-1], np.asarray(coarse.Theta_meas - coarse.Theta)[:-1], atol=1e-6)
    # Held over the period: the four fine steps inside one period carry the same draw.
    eta = np.asarray(fine.tau_noise)[:-1].reshape(-1, 5, 3)
    assert np.all(eta == eta[:, :1])


def _threefry2x32(key, ctr):
    """Threefry-2x32-20 in plain Python integers, from the Random123 specification."""
    mask = 0xFFFFFFFF
    rot = ((13, 15, 26, 6), (17, 29, 16, 24))
    ks = (key[0], key[1], key[0] ^ key[1] ^ 0x1BD11BDA)
    x0, x1 = (ctr[0] + ks[0]) & mask, (ctr[1] + ks[1]) & mask
    for g in range(5):
        for r in rot[g % 2]:
            x0 = (x0 + x1) & mask
            x1 = ((x1 << r) | (x1 >> (32 - r))) & mask
            x1 ^= x0
        x0 = (x0 + ks[(g + 1) % 3]) & mask
        x1 = (x1 + ks[(g + 2) % 3] + g + 1) & mask
    return x0, x1


def test_threefry_reference_matches_random123_known_answers():
    assert _threefry2x32((0, 0), (0, 0)) == (0x6B200159, 0x99BA4EFE)
    m = 0xFFFFFFFF
    assert _threefry2x32((m, m), (m, m)) == (0x1CB996FC, 0xBB002BE7)
    assert _threefry2x32((0x13198A2E, 0x03707344), (0x243F6A88, 0x85A308D3)) == (0xC4923A9C, 0x483DF7A0)


@pytest.mark.x64
def test_noise_stream_is_threefry_blocks_through_box_muller():
    """noise.normals against the same stream built here independently (float64)."""
    from dsude_jax.model import noise

    key = np.asarray(noise.seed_key(12345))
    for m in (0, 1, 4999, 2**31 + 7):
        got = np.asarray(noise.normals(key, m, np.float64)).ravel()
        z = []
        for j in range(5):
            w0, w1 = _threefry2x32((int(key[0]), int(key[1])), (m, j))
            u1, u2 = ((w0 >> 8) + 0.5) / 2**24, ((w1 >> 8) + 0.5) / 2**24
            r = np.sqrt(-2 * np.log(u1))
            z.append((r * np.cos(2 * np.pi * u2), r * np.sin(2 * np.pi * u2)))
        want = np.array([c for c, _ in z] + [s for _, s in z])[:9]
        np.testing.assert_allclose(got, want, rtol=1e-12, atol=1e-12)


def test_host_seed_key_equals_jax_key_data():
    """prepare builds keys of concrete seeds in numpy (noise.seed_key_host): the same data as jax.random.key."""
    from dsude_jax.model import noise

    seeds = np.array([0, 1, 12345, 2**31 - 1, 2**31, 2**32 - 1], np.uint32)
    for s in seeds:
        host = noise.seed_key_host(s)
        assert host.dtype == np.uint32 and host.shape == (2,)
        np.testing.assert_array_equal(host, np.asarray(noise.seed_key(s)))
    np.testing.assert_array_equal(noise.seed_key_host(seeds), np.asarray(noise.seed_key(seeds)))


@pytest.mark.x64
def test_noise_stream_moments_tails_and_correlations():
    """400 keys x 500 periods x 9 components (1.8M normals), float32 as in the simulator."""
    import jax
    from scipy import stats

    from dsude_jax.model import noise

    keys = noise.seed_key(np.arange(400))
    z = jax.jit(jax.vmap(jax.vmap(lambda k, m: noise.normals(k, m, np.float32), (None, 0)), (0, None)))(
        keys, np.arange(500)
    )
    z = np.asarray(z, np.float64).reshape(400, 500, 9)
    flat = z.ravel()
    n = flat.size
    assert abs(flat.mean()) < 4 / np.sqrt(n)
    assert abs(flat.var() - 1) < 4 * np.sqrt(2 / n)
    assert abs(stats.kurtosis(flat)) < 4 * np.sqrt(24 / n)
    assert stats.kstest(flat, "norm").pvalue > 1e-3
    # Tail counts beyond 3 and 4 sigma within 4 standard errors of the normal law.
    for c in (3.0, 4.0):
        p = 2 * stats.norm.sf(c)
        assert abs(np.mean(np.abs(flat) > c) - p) < 4 * np.sqrt(p / n)
    # Components of one period (incl. the cos/sin pair of a block), successive periods, different keys.
    cm = np.corrcoef(z.reshape(-1, 9).T)
    assert np.max(np.abs(cm - np.eye(9))) < 4 / np.sqrt(400 * 500)
    lag = np.mean(z[:, 1:] * z[:, :-1])
    assert abs(lag) < 4 / np.sqrt(400 * 499 * 9)
    cross = np.mean(z[1:] * z[:-1])
    assert abs(cross) < 4 / np.sqrt(399 * 500 * 9)
