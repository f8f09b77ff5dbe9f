"""vmap equals a loop, jit equals no jit, values never recompile, per-sample td and Ta work."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import dsude_jax as dj
from dsude_jax.sim import rollout
from dsude_jax.sim.scenario import prepare

SHORT = dict(T=2.0, rms_window=(1.0, 2.0), peak_after=0.5, reference=dj.PaperReference(psi_switch=1.0))


def _stack(items):
    return jax.tree_util.tree_map(
        lambda *xs: np.stack([np.broadcast_to(np.asarray(x, float), (3,)) for x in xs]), *items
    )


@pytest.mark.x64
def test_vmap_equals_loop_with_per_sample_td_and_Ta():
    """One batch, each sample with its own gains, dead time (0 to 0.06 s) and Ta."""
    base = dj.DSUDEGains.table1()
    gains = [base, base._replace(k1=3.0, Ts2=0.02), base._replace(Tf2=0.1, k3=2.0), base._replace(Ts3=0.005)]
    tds = [0.0, 0.02, 0.04, 0.06]
    Tas = [0.05, 0.03, 0.08, 0.05]
    # one ring-buffer length for all (the batch needs 12 steps of 5 ms), so the one-at-a-time runs share a program
    sc = dj.paper_scenario(dtype="float64", max_delay_steps=16, **SHORT)
    batch = dj.evaluate(sc.replace(td=np.array(tds)[:, None], Ta=np.array(Tas)[:, None]), _stack(gains))
    assert batch.rms.shape == (4, 3) and batch.status.shape == (4,)
    for i, (g, td, Ta) in enumerate(zip(gains, tds, Tas)):
        one = dj.evaluate(sc.replace(td=td, Ta=Ta), g)
        for field in ("rms", "peak", "iae", "effort", "u_max"):
            np.testing.assert_allclose(getattr(batch, field)[i], getattr(one, field), rtol=1e-12, atol=1e-15)


@pytest.mark.x64
def test_batch_of_16_equals_one_at_a_time():
    """A batch of 16 (gains and per-sample td) gives each sample's own numbers, with the
    nominal actuator model's extra state (xi_source="model") too."""
    rng = np.random.default_rng(3)
    base = dj.DSUDEGains.table1()
    gains = [base._replace(k1=base.k1 * s, Ts2=base.Ts2 / s) for s in rng.uniform(0.7, 1.3, 16)]
    tds = rng.choice([0.0, 0.02, 0.04], 16)
    for xi_source in ("measured", "model"):
        sc = dj.paper_scenario(dtype="float64", xi_source=xi_source, max_delay_steps=16, **SHORT)  # as above
        batched = sc.replace(td=tds[:, None])
        m = dj.evaluate(batched, _stack(gains))
        for i, g in enumerate(gains):
            one = dj.evaluate(sc.replace(td=float(tds[i])), g)
            for field in ("rms", "peak", "effort"):
                np.testing.assert_allclose(getattr(m, field)[i], getattr(one, field), rtol=1e-12, atol=1e-15)


@pytest.mark.x64
def test_per_channel_td():
    """Different td per channel in one airframe: each channel reads its own offset, so its
    torque stays exactly zero (the command history before t = 0) until t = td, then moves."""
    sc = dj.paper_scenario(dtype="float64", **SHORT)
    tds = (0.0, 0.02, 0.04)
    out = dj.simulate(sc.replace(td=tds), dj.DSUDEGains.table1())
    for c, td in enumerate(tds):
        first = float(out.t[np.argmax(np.abs(np.asarray(out.tau[:, c])) > 0)])
        assert abs(first - (td + sc.dt)) < 1e-9, (c, first, td)


@pytest.mark.x64
def test_per_sample_sinusoids_equal_one_at_a_time():
    """A batch with per-sample sinusoidal torques gives each sample's own numbers."""
    sc = dj.paper_scenario(dtype="float64", **SHORT)
    amp = np.array([[0.05, 0.0, 0.03], [0.02, 0.04, 0.0], [0.0, 0.01, 0.05]])
    freq = np.array([[0.3, 1.0, 2.0], [1.7, 0.2, 0.5], [0.9, 0.9, 0.1]])
    phase = np.array([[0.0, 1.0, 2.0], [3.0, 4.0, 5.0], [6.0, 0.5, 1.5]])
    const = np.array([[0.01, -0.02, 0.0], [0.0, 0.03, 0.01], [-0.01, 0.0, 0.02]])
    batched = sc.replace(tau_d=dj.Disturbance(const, amp, freq, phase))
    m = dj.evaluate(batched, dj.DSUDEGains.table1())
    for i in range(3):
        one = sc.replace(tau_d=dj.Disturbance(const[i], amp[i], freq[i], phase[i]))
        mi = dj.evaluate(one, dj.DSUDEGains.table1())
        np.testing.assert_allclose(m.rms[i], mi.rms, rtol=1e-12)
        np.testing.assert_allclose(m.peak[i], mi.peak, rtol=1e-12)


@pytest.mark.x64
def test_jit_equals_no_jit():
    # 60 steps: past the 40 ms dead time (op by op, each step costs thousands of dispatches)
    sc = dj.paper_scenario(dtype="float64", T=0.06, rms_window=(0.03, 0.06), peak_after=0.03)
    prep = prepare(sc, dj.DSUDEGains.table1())
    jitted = dj.evaluate(sc, dj.DSUDEGains.table1())
    with jax.disable_jit():
        plain = rollout._run_single(prep.static, False, rollout.reverse_mode(), prep.params)
    for a, b in zip(jitted, plain):
        np.testing.assert_allclose(a, b, rtol=1e-12)


@pytest.mark.x64
def test_scan_equals_python_loop_of_steps():
    """The scanned step equals calling the same step function in a Python loop."""
    sc = dj.paper_scenario(dtype="float64", T=0.1, rms_window=(0.05, 0.1), peak_after=0.05)
    prep = prepare(sc, dj.DSUDEGains.table1())
    init, invariants, step, _ = rollout._build(prep.static)
    p = prep.params
    inv = invariants(p)
    carry = init(p, inv)
    step = jax.jit(step)  # one program for the step, called from Python (not one per operation)
    for n in range(prep.static.n_steps):
        carry, _ = step(p, inv, carry, jnp.int32(n))
    out = dj.simulate(sc, dj.DSUDEGains.table1())
    y = carry[0].y
    np.testing.assert_allclose(y.plant.Theta, out.Theta[-1], rtol=1e-12)
    np.testing.assert_allclose(y.plant.tau, out.tau[-1], rtol=1e-12)


def test_no_recompile_when_only_values_change():
    sc = dj.paper_scenario(**SHORT)
    g = dj.DSUDEGains.table1()
    dj.evaluate(sc, g)
    before = rollout._core._cache_size()
    dj.evaluate(sc.replace(Ta=0.07, td=0.03, J=(0.1, 0.09, 0.12)), g._replace(k1=2.5, Ts2=0.012))
    assert rollout._core._cache_size() == before
    # Switching a sinusoidal torque on compiles once (like switching noise on); its values do not.
    dj.evaluate(sc.replace(tau_d=dj.Disturbance(0.01, 0.02, 1.0, 0.3)), g._replace(Tfa=0.06))
    with_sine = rollout._core._cache_size()
    dj.evaluate(sc.replace(tau_d=dj.Disturbance(0.03, -0.01, 0.4, 2.0)), g)
    assert rollout._core._cache_size() == with_sine


def test_static_flags_same_inside_jit():
    """The static configuration (noise, sinusoid, carried torque, ...) read from the
    scenario's values must not change when the caller traces the gains: the flags
    once read the dtype-converted (traced) values, and a jitted loss ran every
    optional path with zero amplitudes."""
    sc = dj.paper_scenario(**SHORT)
    g = dj.DSUDEGains.table1()._replace(k1=np.full((4, 3), 2.0))
    seen = []
    jax.jit(lambda k1: seen.append(prepare(sc, g._replace(k1=k1)).static) or k1)(g.k1)
    assert seen[0] == prepare(sc, g).static
    assert not (seen[0].noise or seen[0].sinusoid)


def test_batch_of_gains_only_broadcasts_scenario():
    g = dj.DSUDEGains.table1()._replace(Ts2=np.array([[0.005], [0.01], [0.02]]))
    m = dj.evaluate(dj.paper_scenario(**SHORT), g)
    assert m.rms.shape == (3, 3)
    single = dj.evaluate(dj.paper_scenario(**SHORT), dj.DSUDEGains.table1())
    np.testing.assert_allclose(m.rms[1], single.rms, rtol=1e-5)
