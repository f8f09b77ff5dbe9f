"""Metrics and per-sample status: a diverging sample is reported, never NaN, never contagious."""

import numpy as np
import pytest

import dsude_jax as dj

SC = dj.paper_scenario(dtype="float64")


@pytest.mark.x64
def test_trajectory_rms_equals_scan_metrics():
    out = dj.simulate(SC, dj.DSUDEGains.table1())
    np.testing.assert_allclose(dj.rms(out, 14.0, 16.0), out.metrics.rms, rtol=1e-10)
    t = np.asarray(out.t)
    late = t >= SC.peak_after - 1e-12
    np.testing.assert_allclose(np.abs(np.asarray(out.error))[late].max(0), out.metrics.peak, rtol=1e-12)
    iae = np.trapezoid(np.abs(np.asarray(out.error)), t, axis=0)
    np.testing.assert_allclose(out.metrics.iae, iae, rtol=1e-10)
    assert out.t.shape == (int(round(SC.T / SC.dt)) + 1,) and out.t[-1] == SC.T


@pytest.mark.x64
def test_save_every_decimates_consistently():
    full = dj.simulate(SC.replace(T=2.0, rms_window=(1.0, 2.0), peak_after=1.0), dj.DSUDEGains.table1())
    dec = dj.simulate(SC.replace(T=2.0, rms_window=(1.0, 2.0), peak_after=1.0, save_every=8), dj.DSUDEGains.table1())
    np.testing.assert_allclose(dec.Theta, full.Theta[::8], rtol=1e-12)
    np.testing.assert_allclose(dec.metrics.rms, full.metrics.rms, rtol=1e-12)


@pytest.mark.x64
def test_diverging_sample_is_flagged_and_isolated():
    """td = 0.2 s tips the airframe over; its neighbours in the batch are unaffected."""
    g = dj.DSUDEGains.table1()
    sc = SC.replace(td=np.array([[0.04], [0.2], [0.04]]), Ta=np.array([[0.05], [0.05], [0.08]]))
    m = dj.evaluate(sc, g)
    assert list(np.asarray(m.status)) == [dj.OK, dj.LEFT_DOMAIN, dj.OK]
    assert 1.0 < float(m.t_fail[1]) < 5.0 and np.isinf(m.t_fail[0]) and np.isinf(m.t_fail[2])
    for field in ("rms", "peak", "iae", "effort", "u_max"):
        x = np.asarray(getattr(m, field))
        assert not np.any(np.isnan(x)), field
        assert np.all(np.isinf(x[1])) and np.all(np.isfinite(x[[0, 2]])), field
    alone = dj.evaluate(SC.replace(Ta=0.08), g)
    np.testing.assert_allclose(m.rms[2], alone.rms, rtol=1e-12)
    assert "1 left domain" in m.summary()


@pytest.mark.x64
def test_diverged_status_on_state_bound():
    """A blow-up below the domain limit (tiny state_bound) is DIVERGED, with its time."""
    m = dj.evaluate(SC.replace(state_bound=1.0), dj.DSUDEGains.table1())
    assert int(m.status) == dj.DIVERGED and 0.0 < float(m.t_fail) < 20.0


@pytest.mark.x64
def test_float32_matches_float64():
    g = dj.DSUDEGains.table1()
    m32 = dj.evaluate(SC.replace(dtype="float32"), g)
    m64 = dj.evaluate(SC, g)
    assert m32.rms.dtype == np.float32
    np.testing.assert_allclose(m32.rms, m64.rms, rtol=5e-3)
    np.testing.assert_allclose(m32.peak, m64.peak, rtol=5e-3)


@pytest.mark.x64
def test_ude_estimates_track_lumped_disturbances():
    """Fig. 7: the UDE estimation errors are small next to the disturbances they estimate."""
    out = dj.simulate(SC, dj.DSUDEGains.table1())
    t = np.asarray(out.t)
    w = (t >= 14.0) & (t <= 16.0)
    for f, fh in ((out.f1, out.f1_hat), (out.f2, out.f2_hat), (out.fa, out.fa_hat)):
        f, fh = np.asarray(f)[w, 1], np.asarray(fh)[w, 1]  # pitch channel
        assert np.sqrt(np.mean((f - fh) ** 2)) < 0.5 * np.sqrt(np.mean(f**2))
    # f2 for pitch is dominated by the constant disturbance tau_dy / Jy in steady state
    f2 = np.asarray(out.f2)[w, 1]
    assert abs(np.mean(f2) - 0.02 / 0.0859) < 0.05 * 0.02 / 0.0859


@pytest.mark.x64
def test_custom_and_builtin_references():
    """A user reference via FromFunction (derivative by jvp) equals the built-in Sinusoid."""
    import jax.numpy as jnp

    sc = SC.replace(T=2.0, rms_window=(1.0, 2.0), peak_after=1.0)
    sine = dj.Sinusoid(amp=(0.1, 0.2, 0.05), freq=(0.5, 0.2, 1.0))
    amp, freq = jnp.array([0.1, 0.2, 0.05]), jnp.array([0.5, 0.2, 1.0])
    fn = dj.FromFunction(lambda t, seg: amp * jnp.sin(2 * jnp.pi * freq * t))
    a = dj.evaluate(sc.replace(reference=sine), dj.DSUDEGains.table1())
    b = dj.evaluate(sc.replace(reference=fn), dj.DSUDEGains.table1())
    np.testing.assert_allclose(a.rms, b.rms, rtol=1e-12)
    step = dj.evaluate(sc.replace(reference=dj.Step(value=0.1, t_step=0.5)), dj.DSUDEGains.table1())
    assert np.all(np.asarray(step.peak) > 0) and int(step.status) == dj.OK


def test_diverged_test_catches_nan_inf_and_large():
    """The rollout's one-reduction divergence test: NaN, +-inf and |x| > bound in any leaf."""
    from dsude_jax.sim.rollout import _diverged

    ok = {"a": np.zeros(3), "b": np.full(3, 9.0)}
    assert not bool(_diverged(ok, 10.0))
    for bad in (np.nan, np.inf, -np.inf, -11.0):
        y = {"a": np.zeros(3), "b": np.array([1.0, bad, 2.0])}
        assert bool(_diverged(y, 10.0)), bad
        assert bool(_diverged({"a": np.array([bad, 0.0, 0.0]), "b": np.zeros(3)}, 10.0)), bad


@pytest.mark.x64
def test_overshoot_and_rate_from_the_trajectory_and_optional():
    """overshoot: the largest |e| after e first changes sign (whole run where e(0) = 0); rate: the
    command's total variation. transient=False leaves both out (None), the rest unchanged."""
    out = dj.simulate(SC, dj.DSUDEGains.table1())
    e, u = np.asarray(out.error), np.asarray(out.u_a)
    want = []
    for c in range(3):
        s0 = np.sign(e[0, c]) if abs(e[0, c]) > 1e-9 else 0.0
        k = 0 if s0 == 0 else int(np.argmax(e[:, c] * s0 < 0))
        want.append(np.abs(e[k:, c]).max())
    assert e[0, 1] == 0 and e[0, 0] < 0  # pitch starts on its reference, roll below it
    np.testing.assert_allclose(out.metrics.overshoot, want, rtol=1e-12)
    np.testing.assert_allclose(out.metrics.rate, np.abs(np.diff(u[:-1], axis=0)).sum(0), rtol=1e-10)
    m = dj.evaluate(SC.replace(transient=False), dj.DSUDEGains.table1())
    assert m.overshoot is None and m.rate is None
    np.testing.assert_allclose(m.rms, out.metrics.rms, rtol=1e-12)
