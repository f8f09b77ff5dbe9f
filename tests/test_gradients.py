"""Gradients of the RMS loss w.r.t. every gain (3 channels x 8) against central differences, float64."""

import jax
import jax.numpy as jnp
import numpy as np

import dsude_jax as dj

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


def loss(g):
    m = dj.evaluate(SC, g)
    return jnp.sum(m.rms * np.array([1.0, 2.0, 3.0]))  # weights make channels distinguishable


def test_gradient_matches_central_differences():
    grad = jax.grad(loss)(G0)
    flat = np.concatenate([np.asarray(x) for x in grad])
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
    assert np.all(np.isfinite(flat))
    assert np.max(np.abs(flat)) > 1e-6  # the loss depends on the gains
    np.testing.assert_allclose(flat, fd, rtol=2e-5, atol=1e-7 * np.max(np.abs(fd)))


def test_gradient_finite_for_diverging_sample():
    """A batch with one sample that leaves the domain: finite gradients for every sample."""
    # td = 0.3 s tips the airframe over at 1.9 s, before the RMS window (2-3 s): its sse stays 0
    sc = SC.replace(td=np.array([[0.04], [0.3]]))
    g = dj.DSUDEGains.table1()

    def batch_loss(g):
        m = dj.evaluate(sc, g)
        return jnp.sum(jnp.where(m.ok[:, None], m.rms, 0.0))

    m = dj.evaluate(sc, g)
    assert list(np.asarray(m.status)) == [dj.OK, dj.LEFT_DOMAIN]
    grads = jax.grad(batch_loss)(g)
    for x in grads:
        assert np.all(np.isfinite(np.asarray(x)))
