"""The paper's qualitative claims (Section 4), as assertions."""

import numpy as np

import dsude_jax as dj

G1 = dj.DSUDEGains.table1()


def test_rdsude_fails_to_converge_at_Ta_0_1_while_dsude_converges():
    sc = dj.paper_scenario(Ta=0.1)
    ds = dj.simulate(sc, G1, "dsude")
    rd = dj.simulate(sc, G1, "rdsude")
    t = np.asarray(ds.t)
    mid, late = (t > 5) & (t < 10), t > 15
    # DSUDE: converged, as accurate as at the nominal Ta = 0.05
    nominal = dj.evaluate(dj.paper_scenario(), G1, "dsude")
    assert int(ds.metrics.status) == dj.OK
    np.testing.assert_allclose(ds.metrics.rms, nominal.rms, rtol=0.05)
    # RDSUDE: an oscillation that does not decay, an order of magnitude worse
    e = np.abs(np.asarray(rd.error))
    assert np.all(e[late].max(0) >= e[mid].max(0))
    assert np.all(np.asarray(rd.metrics.rms) > 10 * np.asarray(ds.metrics.rms))


def test_rdsude_close_to_dsude_at_small_Ta():
    """Fig. 4's other end: when the actuator is fast, ignoring it costs little."""
    sc = dj.paper_scenario(Ta=0.02)
    a, b = dj.evaluate(sc, G1, "dsude"), dj.evaluate(sc, G1, "rdsude")
    np.testing.assert_allclose(a.rms, b.rms, rtol=0.05)


def test_table2_smaller_Ts_gives_lower_pitch_rms():
    sc = dj.paper_scenario()
    pitch = []
    for Ts in (0.05, 0.03, 0.01, 0.001):
        g = G1._replace(Ts2=Ts, Ts3=Ts)
        m = dj.evaluate(sc.replace(dt=dj.recommended_dt(sc, g)), g)
        assert int(m.status) == dj.OK
        pitch.append(float(m.rms[1]))
    assert all(a > b for a, b in zip(pitch, pitch[1:])), pitch


def test_table3_lower_steady_state_rms_than_table1():
    sc = dj.paper_scenario()
    g3 = dj.DSUDEGains.table3()
    m1 = dj.evaluate(sc, G1)
    m3 = dj.evaluate(sc.replace(dt=dj.recommended_dt(sc, g3)), g3)
    assert int(m3.status) == dj.OK
    assert np.all(np.asarray(m3.rms) < np.asarray(m1.rms))


def test_verdict_rules_on_the_numbers_they_read():
    """The rules docs/paper_claims.md states (the verdicts themselves are compared with the page
    in tests/test_notebooks.py, which runs `python -m dsude_jax.cli.paper` in the notebook)."""
    from dsude_jax.studies import paper

    assert paper._trend([3.75, 3.65, 3.2, 5.17], smaller_ts_larger=True) == 2
    assert paper._overshoot(np.array([-1.0, -0.5, 0.2, 0.4, 0.1]), np.arange(5.0), 0.0, 5.0) == 0.4
    t = np.linspace(0, 20, 2001)
    e = np.sin(7 * t)[:, None] * np.exp(np.array([0.05, 0.0, -0.3])[None, :] * t[:, None])
    np.testing.assert_allclose(paper.envelope_growth(t, e), [0.05, 0.0, -0.3], atol=0.01)
