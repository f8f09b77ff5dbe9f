"""Gradients of the RMS loss w.r.t. every gain (3 channels x 8) against central differences, float64."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import dsude_jax as dj

pytestmark = pytest.mark.x64  # float64 checks throughout

SC = dj.paper_scenario(
    dtype="float64", T=3.0, rms_window=(2.0, 3.0), peak_after=1.0, reference=dj.PaperReference(psi_switch=1.5)
)
G0 = dj.DSUDEGains(
    *(
        np.array(v)
        for v in [
            (2.0, 2.2, 1.8),
            (0.5, 0.45, 0.55),
            (0.01, 0.012, 0.009),
            (1.0, 1.1, 0.9),
            (0.2, 0.22, 0.18),
            (0.01, 0.011, 0.009),
            (1.0, 1.2, 0.8),
            (0.05, 0.045, 0.055),
        ]
    )
)


def loss(g, options=None):
    m = dj.evaluate(SC, g, options=options)
    return jnp.sum(m.rms * np.array([1.0, 2.0, 3.0]))  # weights make channels distinguishable


def test_gradient_matches_central_differences_in_both_reverse_schemes():
    """adjoint.scan and the jax.checkpoint scan against central differences, and against each
    other to float64's rounding (DSUDEState, which RDSUDE shares; BSUDE and PID below)."""
    grads = {}
    for mode in ("adjoint", "checkpoint"):
        opts = dj.Options(reverse=mode)
        grad = jax.grad(lambda g, o=opts: loss(g, o))(G0)
        grads[mode] = np.concatenate([np.asarray(x) for x in grad])
    fd = []
    for f, name in enumerate(dj.DSUDEGains._fields):
        for c in range(3):
            base = np.asarray(G0[f], float)
            h = 1e-5 * base[c]
            up, dn = base.copy(), base.copy()
            up[c] += h
            dn[c] -= h
            fd.append((float(loss(G0._replace(**{name: up}))) - float(loss(G0._replace(**{name: dn})))) / (2 * h))
    fd = np.array(fd)
    for mode, flat in grads.items():
        assert np.all(np.isfinite(flat)), mode
        assert np.max(np.abs(flat)) > 1e-6  # the loss depends on the gains
        np.testing.assert_allclose(flat, fd, rtol=2e-5, atol=1e-7 * np.max(np.abs(fd)), err_msg=mode)
    np.testing.assert_allclose(
        grads["adjoint"], grads["checkpoint"], rtol=1e-10, atol=1e-12 * np.max(np.abs(grads["checkpoint"]))
    )


def test_gradient_in_scenario_fields_with_noise_matches_central_differences():
    """Batched gains, unbatched inertia / actuator lag / sinusoid amplitude, noise on, nominal-model xi:
    the custom reverse mode (adjoint.scan) sums each shared field's gradient over the batch
    (jax.checkpoint's scan is plain JAX; it agrees with adjoint.scan in the tests above)."""
    reverse = dj.Options(reverse="adjoint")
    sc0 = SC.replace(
        T=2.0,
        rms_window=(1.0, 2.0),
        xi_source="model",
        Theta_noise=1e-4,
        tau_noise=2e-3,
        noise_seed=np.array([3, 4]),
        tau_d=dj.Disturbance(const=(0.05, 0.02, 0.01), amp=0.02, freq=1.0, phase=0.3),
    )
    g = G0._replace(k1=np.array([[2.0, 2.2, 1.8], [1.6, 2.4, 2.0]]))
    x0 = dict(J=np.array([0.1025, 0.0859, 0.115]), Ta=np.array([0.05, 0.06, 0.045]), amp=np.array(0.02))

    def f(x):
        sc = sc0.replace(J=x["J"], Ta=x["Ta"], tau_d=sc0.tau_d._replace(amp=x["amp"]))
        return jnp.sum(dj.evaluate(sc, g, options=reverse).rms * np.array([[1.0, 2.0, 3.0]]))

    grad = jax.grad(f)(x0)
    for name, base in x0.items():
        base = np.atleast_1d(np.asarray(base, float))
        for c in range(base.size):
            h = 1e-5 * base[c]
            up, dn = base.copy(), base.copy()
            up[c] += h
            dn[c] -= h
            shape = np.shape(x0[name])
            fd = (float(f({**x0, name: up.reshape(shape)})) - float(f({**x0, name: dn.reshape(shape)}))) / (2 * h)
            got = float(np.ravel(grad[name])[c])
            assert abs(fd) > 1e-8, (name, c)
            np.testing.assert_allclose(got, fd, rtol=5e-5, err_msg=f"{name}[{c}]")


@pytest.mark.parametrize("controller", ["bsude", "pid"])
def test_both_reverse_schemes_agree_for_every_controller_and_a_diverging_sample(controller):
    """adjoint.scan and the jax.checkpoint scan give the same gradient (float64), whatever the
    controller's state (BSUDEState, PIDState; DSUDEState in the central-difference test), on a
    batch of two with the gains scaled apart, one of which leaves the domain: every gradient
    finite, the healthy sample's not zero."""
    # td = 0.3 s tips the airframe over before the RMS window (2-3 s): its sse stays 0
    sc = SC.replace(td=np.array([[0.04], [0.3]]))
    g = dj.PIDGains.default() if controller == "pid" else dj.DSUDEGains.table1()
    g = type(g)(*(np.broadcast_to(np.asarray(v, float), (2, 3)) * np.array([[1.0], [1.1]]) for v in g))
    assert list(np.asarray(dj.evaluate(sc, g, controller).status)) == [dj.OK, dj.LEFT_DOMAIN]
    grads = {}
    for mode in ("adjoint", "checkpoint"):
        opts = dj.Options(reverse=mode)

        def total(g, opts=opts):
            m = dj.evaluate(sc, g, controller, options=opts)
            return jnp.sum(jnp.where(m.ok[:, None], m.rms, 0.0))

        gr = jax.grad(total)(g)
        grads[mode] = np.stack([np.asarray(x) for x in gr])  # (field, sample, channel)
        assert np.all(np.isfinite(grads[mode])), mode
    assert np.max(np.abs(grads["checkpoint"][:, 0])) > 0
    np.testing.assert_allclose(
        grads["adjoint"], grads["checkpoint"], rtol=1e-10, atol=1e-12 * np.max(np.abs(grads["checkpoint"]))
    )
