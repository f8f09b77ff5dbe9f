"""trig.sincos against float64 numpy, its derivative, and its edge cases."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from dsude_jax.model.trig import sincos

ULP1 = float(np.spacing(np.float32(1.0)))  # 1.19e-7


@pytest.mark.parametrize("R", [1.0, 4.0, 100.0, 1e5])
def test_float32_within_one_ulp_of_float64(R):
    rng = np.random.default_rng(0)
    # random points plus the neighbourhoods of quadrant boundaries, where the
    # float32 quotient x 2/pi can pick the neighbouring q
    k = rng.integers(-int(R / 1.6), int(R / 1.6) + 1, 20_000)
    edges = (k * np.pi / 4).astype(np.float32)
    x = np.concatenate([rng.uniform(-R, R, 200_000).astype(np.float32), edges, np.nextafter(edges, np.inf)])
    s, c = jax.jit(sincos)(x)
    x64 = x.astype(np.float64)
    assert np.max(np.abs(np.asarray(s, np.float64) - np.sin(x64))) < ULP1
    assert np.max(np.abs(np.asarray(c, np.float64) - np.cos(x64))) < ULP1
    # near zero sin is accurate relative to x, as the kinematics need for small angles
    tiny = np.float32([1e-30, 1e-8, -3e-5, 1e-3])
    np.testing.assert_allclose(np.asarray(sincos(tiny)[0]), np.sin(tiny.astype(np.float64)), rtol=2 * ULP1)


@pytest.mark.x64
def test_exact_derivative_and_float64_passthrough():
    x = jnp.linspace(-7.0, 7.0, 101, dtype=jnp.float32)
    ds = jax.vmap(jax.grad(lambda x: sincos(x)[0]))(x)
    dc = jax.vmap(jax.grad(lambda x: sincos(x)[1]))(x)
    s, c = sincos(x)
    np.testing.assert_array_equal(np.asarray(ds), np.asarray(c))
    np.testing.assert_array_equal(np.asarray(dc), np.asarray(-s))
    x64 = jnp.linspace(-7.0, 7.0, 11, dtype=jnp.float64)
    s64, c64 = sincos(x64)
    assert s64.dtype == jnp.float64
    np.testing.assert_array_equal(np.asarray(s64), np.asarray(jnp.sin(x64)))
    np.testing.assert_array_equal(np.asarray(c64), np.asarray(jnp.cos(x64)))


def test_non_finite_and_huge_inputs_stay_as_jnp_sin_does():
    s, c = jax.jit(sincos)(jnp.array([np.nan, np.inf, -np.inf, 1e30, -3e38], jnp.float32))
    assert np.all(np.isnan(np.asarray(s[:3]))) and np.all(np.isnan(np.asarray(c[:3])))
    # no digits left in the reduction there, but bounded, so a diverged sample stays finite
    assert np.all(np.abs(np.asarray(s[3:])) <= 1.0) and np.all(np.abs(np.asarray(c[3:])) <= 1.0)


def test_rollout_picks_by_batch_size_and_both_agree(monkeypatch):
    import warnings

    import dsude_jax as dj
    from dsude_jax.sim import scenario

    warnings.simplefilter("ignore", dj.DtWarning)
    sc = dj.paper_scenario(T=2.0, rms_window=(1.0, 2.0), peak_after=0.5)
    g1 = dj.DSUDEGains.table1()
    rng = np.random.default_rng(1)
    gb = dj.DSUDEGains(*(v * np.exp(rng.uniform(-0.2, 0.2, (8, 3))) for v in g1))
    small = scenario.prepare(sc, g1, "dsude").static  # one airframe, no batch axis
    assert not small.fast_trig
    big = scenario.prepare(sc, dj.DSUDEGains(*(np.repeat(v, 4, 0) for v in gb)), "dsude").static
    assert big.fast_trig and scenario.FAST_TRIG_FROM == 32
    out = {}
    for name, threshold in (("fast", 0), ("xla", 10**9)):
        monkeypatch.setattr(scenario, "FAST_TRIG_FROM", threshold)
        assert scenario.prepare(sc, gb, "dsude").static.fast_trig == (name == "fast")
        out[name] = dj.evaluate(sc, gb)
    for f in ("rms", "peak", "iae", "effort", "u_max"):
        np.testing.assert_allclose(getattr(out["fast"], f), getattr(out["xla"], f), rtol=2e-5, err_msg=f)


def test_gradient_through_sincos_equals_the_xla_one(monkeypatch):
    """The float32 gradient of the RMS w.r.t. the gains, with trig.sincos forced and without: the
    finite-difference checks run in float64, where sincos is jnp.sin, so this ties them to it."""
    import warnings

    import dsude_jax as dj
    from dsude_jax.sim import scenario

    warnings.simplefilter("ignore", dj.DtWarning)
    sc = dj.paper_scenario(T=2.0, rms_window=(1.0, 2.0), peak_after=0.5)
    rng = np.random.default_rng(2)
    gb = dj.DSUDEGains(*(jnp.asarray(v * np.exp(rng.uniform(-0.2, 0.2, (4, 3))), jnp.float32)
                         for v in dj.DSUDEGains.table1()))  # fmt: skip
    grads = {}
    for name, threshold in (("fast", 0), ("xla", 10**9)):
        monkeypatch.setattr(scenario, "FAST_TRIG_FROM", threshold)
        g = jax.grad(lambda g: jnp.sum(dj.evaluate(sc, g).rms))(gb)
        grads[name] = np.concatenate([np.ravel(x) for x in g])
    assert np.all(np.isfinite(grads["fast"]))
    scale = np.max(np.abs(grads["xla"]))
    np.testing.assert_allclose(grads["fast"], grads["xla"], rtol=1e-3, atol=1e-5 * scale)
