"""Actuator limits against the adaptive solver; the random inputs' statistics and reproducibility."""

import numpy as np
from reference_solver import Loop

import dsude_jax as dj

J = (0.1025, 0.0859, 0.115)
G = dj.DSUDEGains.table1()


def test_saturation_and_slew_limit_against_adaptive_solver():
    """Both limits bind (Table 1 commands up to 0.62 / 0.44 / 15.7 N m). At the kinks
    RK4 drops to low order, so this is held to the core accuracy bar (0.5%) at the
    default dt; measured: RMS 1e-4, peaks 1.6e-3 relative at 5 ms."""
    u_limit, rate_limit = np.array([0.5, 0.35, 3.0]), 30.0
    g = {k: np.asarray(v, float) for k, v in G._asdict().items()}
    loop = Loop(g, J=J, Ta=0.05, td=0.04, tau_d=(0.05, 0.02, 0.01), u_limit=u_limit, rate_limit=rate_limit)
    rms_ref, peak_ref = loop.solve(rtol=1e-9, atol=1e-11).metrics()
    unlimited = dj.evaluate(dj.paper_scenario(dtype="float64"), G)
    m = dj.evaluate(dj.paper_scenario(dtype="float64", u_limit=u_limit, rate_limit=rate_limit), G)
    assert int(m.status) == dj.OK
    # The limits change the answer (peaks +14%, +5%, +45%), and the simulator follows.
    assert np.all(np.abs(peak_ref / np.asarray(unlimited.peak) - 1) > 0.03)
    np.testing.assert_allclose(m.rms, rms_ref, rtol=5e-3)
    np.testing.assert_allclose(m.peak, peak_ref, rtol=5e-3)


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
