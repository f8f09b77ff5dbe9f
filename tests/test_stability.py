"""Stability verdicts: (55), the Jacobian route, the delay-aware root, the simulated verdict, maps."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import dsude_jax as dj
from dsude_jax import stability as st
from dsude_jax.model import linear
from dsude_jax.model.controllers import DSUDEState, Measurement, _loops12
from dsude_jax.model.linear import error_matrix
from dsude_jax.model.references import RefSample

G1 = dj.DSUDEGains.table1()
# docs/model.md section 5: (55) holds, delay-free loop unstable (rightmost +33.7)
G_BAD = dj.DSUDEGains(k1=2.054, Tf1=0.00191, Ts2=0.00741, k2=0.1478, Tf2=0.0268, Ts3=0.01, k3=1.0, Tfa=0.05)


def test_conditions_55_hand_checked():
    c = st.conditions_55(G1)
    np.testing.assert_allclose(c.c4, 0.5 + 1 / 2 - 0.01)
    np.testing.assert_allclose(c.c5, 1 / 0.01 - 2 * (1 / 0.2 + 1))
    assert c.holds.all()
    c = st.conditions_55(G1._replace(Ts3=(0.01, 0.1, 0.01), Ts2=(0.01, 0.01, 1.5)))
    np.testing.assert_allclose(c.c5[1], 10 - 12)
    np.testing.assert_allclose(c.c4[2], 1.0 - 1.5)
    assert list(c.holds) == [True, False, False]


@pytest.mark.x64
def test_loop1_characteristic_polynomial_is_eq21():
    """Loop 1 alone (x2 = x2d: ideal inner loop) via jacfwd of the controller code equals (21)."""
    g = dj.DSUDEGains(k1=2.0, Tf1=0.5, Ts2=0.01, k2=1.0, Tf2=0.2, Ts3=0.01, k3=1.0, Tfa=0.05)

    def loop1(z):  # z = (x1, I1, x2d)
        x1, I1, x2d = z
        st_ = DSUDEState(I1=I1, x2d=x2d, I2=0.0, xid=0.0, I3=0.0)
        s1, _, _, x2d_dot, *_ = _loops12(g, st_, Measurement(x1, x2d, 0.0), RefSample(0.0, 0.0))
        return jnp.stack([x2d, s1, x2d_dot])

    A = np.asarray(jax.jacfwd(loop1)(jnp.zeros(3)))
    k1, Tf1, Ts2 = 2.0, 0.5, 0.01
    np.testing.assert_allclose(np.poly(A), [1, 1 / Ts2, (Tf1 * k1 + 1) / (Ts2 * Tf1), k1 / (Ts2 * Tf1)], rtol=1e-10)


def test_jacobian_spectrum_matches_error_coordinates():
    rng = np.random.default_rng(0)
    for _ in range(5):
        g = dj.DSUDEGains(*np.exp(rng.uniform(np.log(0.01), np.log(5.0), 8)))
        A0, A1 = st.loop_matrices(g, 0.05)
        ours = np.sort_complex(np.linalg.eigvals(A0[0] + A1[0]))
        ref = np.sort_complex(np.linalg.eigvals(error_matrix(*g, 0.05)))
        np.testing.assert_allclose(ours, ref, rtol=1e-8, atol=1e-8)


def test_55_holds_but_delay_free_loop_unstable_confirmed_by_simulation():
    assert st.conditions_55(G_BAD).holds.all()
    np.testing.assert_allclose(st.spectral_abscissa(G_BAD, 0.05), 33.75, atol=0.05)
    sc = dj.paper_scenario(td=0.0, T=2.0, rms_window=(1.0, 2.0), peak_after=1.0)
    sc = sc.replace(dt=dj.recommended_dt(sc, G_BAD))
    verdict, m = st.simulate_verdict(sc, G_BAD)
    assert int(verdict) in (dj.DIVERGED, dj.LEFT_DOMAIN) and float(m.t_fail) < 2.0


def test_delay_destabilizes_a_55_and_hurwitz_point_confirmed_by_simulation():
    assert st.conditions_55(G1).holds.all() and np.all(st.spectral_abscissa(G1, 0.05) < 0)
    assert np.all(st.spectral_abscissa(G1, 0.05, td=0.12) > 1.0)
    verdict, _ = st.simulate_verdict(dj.paper_scenario(td=0.12), G1)
    assert int(verdict) in (dj.DIVERGED, dj.LEFT_DOMAIN)
    verdict, _ = st.simulate_verdict(dj.paper_scenario(td=0.04), G1)
    assert int(verdict) == dj.OK


def test_delay_aware_root_converges_with_collocation_nodes():
    alphas = [st.spectral_abscissa(G1, 0.05, td=0.1, M=M)[0] for M in (4, 6, 8, 12, 20)]
    errs = np.abs(np.array(alphas[:-1]) - alphas[-1])
    assert np.all(np.diff(errs) < 0) and errs[2] < 1e-6, errs
    # the characteristic equation det(s I - A0 - A1 e^{-s td}) vanishes there
    A0, A1 = st.loop_matrices(G1, 0.05)
    G = st.delay_generator(A0[0], A1[0], 0.1, 20)
    lam = np.linalg.eigvals(G)
    s = lam[np.argmax(lam.real)]
    d = np.linalg.det(s * np.eye(8) - A0[0] - A1[0] * np.exp(-s * 0.1))
    scale = np.linalg.det(abs(s) * np.eye(8) + np.abs(A0[0]) + np.abs(A1[0]))
    assert abs(d) < 1e-8 * scale


@pytest.mark.parametrize("td, grows", [(0.09, False), (0.105, True)])
@pytest.mark.x64
def test_delay_boundary_matches_nonlinear_simulation(td, grows):
    """Linear critical td for Table 1 lies in (0.095, 0.1) s; a small-signal nonlinear run agrees on each side."""
    alpha = st.spectral_abscissa(G1, 0.05, td=td)[0]
    assert (alpha > 0) == grows
    sc = dj.paper_scenario(td=td, reference=dj.Step(value=(0.01, 0.0, 0.0)), tau_d=0.0, dtype="float64")
    out = dj.simulate(sc, G1)
    e = np.abs(np.asarray(out.error))
    t = np.asarray(out.t)
    early, late = e[(t > 5) & (t < 10)].max(), e[t > 15].max()
    assert (late > 3 * early) if grows else (late < early / 3), (early, late)


def _small_signal_rate(sc, controller, windows=((4.0, 7.0), (12.0, 15.0))):
    """Growth rate [1/s] of a 0.01 rad roll step's error envelope between two windows, float64."""
    out = dj.simulate(sc, G1, controller)
    t, e = np.asarray(out.t), np.abs(np.asarray(out.error))[:, 0]
    (a0, a1), (b0, _) = windows
    peak = [e[(t > lo) & (t < hi)].max() for lo, hi in windows]
    return np.log(peak[1] / peak[0]) / (b0 - a0)


SMALL = dict(reference=dj.Step(value=(0.01, 0.0, 0.0)), tau_d=0.0, dtype="float64")


@pytest.mark.x64
def test_rdsude_loop_is_linearized_from_its_own_update():
    """Fig. 4's case (Ta = 0.1, td = 0.04): RDSUDE's loop has a lightly damped pair near
    -0.29 +- 7.95j (DSUDE's rightmost is -0.98); a small-signal simulation decays at that rate."""
    assert st.loop_state_names("rdsude") == ("x1", "x2", "xi", "I1", "x2d", "I2", "xid")
    A0, A1 = st.loop_matrices(G1, 0.1, controller="rdsude")
    roots = st.loop_roots(A0, A1, 0.04)[0]
    s = roots[np.argmax(roots.real)]
    np.testing.assert_allclose([s.real, abs(s.imag)], [-0.2911, 7.945], atol=2e-3)
    np.testing.assert_allclose(st.spectral_abscissa(G1, 0.1, 0.04, controller="rdsude"), s.real, rtol=1e-9)
    assert np.all(st.spectral_abscissa(G1, 0.1, 0.04) < -0.9)  # DSUDE
    # With every state kept, I3 is a decoupled integrator: a zero row and column, a root at 0.
    full = dj.CONTROLLERS["rdsude"]._replace(loop_states=None)
    B0, B1 = st.loop_matrices(G1, 0.1, controller=full)
    assert not np.any(B0[0, 7]) and not np.any(B0[0, :, 7]) and not np.any(B1[0, 7]) and not np.any(B1[0, :, 7])
    np.testing.assert_array_equal(B0[0, :7, :7], A0[0])
    assert np.min(np.abs(np.linalg.eigvals(B0[0] + B1[0]))) == 0.0
    rate = _small_signal_rate(dj.paper_scenario(Ta=0.1, **SMALL), "rdsude")
    np.testing.assert_allclose(rate, s.real, rtol=0.05)


@pytest.mark.parametrize("Ta, td, grows", [(0.1, 0.06, False), (0.08, 0.07, True)])
@pytest.mark.x64
def test_mismatched_airframe_linearization_matches_simulation(Ta, td, grows):
    """Plant Ta and J differ from the controller's nominal (Ta_nom = 0.05, J_nom = 1.5 J): the
    loop about hover takes each from its side (hover_loop), and its rightmost root is the
    small-signal simulation's growth rate. With the nominal model on both sides the loop would
    look well damped (rightmost -0.96)."""
    sc = dj.paper_scenario(Ta=Ta, td=td, **SMALL)
    sc = sc.replace(Ta_nom=0.05, J_nom=1.5 * np.asarray(sc.J))
    A0, A1, td_ = st.hover_loop(sc, G1)
    assert td_ == td
    alpha = st.rightmost_root(A0, A1, td)[0]
    assert (alpha > 0) == grows
    assert np.all(st.spectral_abscissa(G1, 0.05, td) < -0.9)
    np.testing.assert_allclose(_small_signal_rate(sc, "dsude"), alpha, rtol=0.05)
    with pytest.raises(dj.DSUDEInputError, match="xi_source"):
        st.hover_loop(sc.replace(xi_source="model"), G1)


def test_region_map_small_grid():
    m = st.region_map("Ts2", (1e-3, 0.9), "Tf1", (1e-3, 1.0), n=6)
    assert m.holds55.shape == (6, 6) and m.alpha_td.shape == (6, 6)
    s = m.summary()
    assert s["points"] == 36
    # consistency with the pointwise functions at one cell
    i, j = 5, 3
    g = G1._replace(Ts2=m.x[j], Tf1=m.y[i])
    np.testing.assert_allclose(m.alpha_td[i, j], st.spectral_abscissa(g, 0.05, 0.04, M=8).max(), rtol=1e-6)
    assert m.holds55[i, j] == st.conditions_55(g).holds.all()
    # Every cell answered: the stiff ones at the first halved dt that resolves their fastest mode,
    # one batch per dt.
    sc = dj.paper_scenario()
    assert s["simulation unresolved"] == 0 and s["simulated at a finer dt than the scenario's"] > 0
    assert sorted(grp["dt"] for grp in m.sim_groups) == sorted(set(m.dt.ravel()))
    assert sum(grp["cells"] for grp in m.sim_groups) == 36
    gg = dj.DSUDEGains(*(np.full((6, 6, 3), v) for v in G1))._replace(
        Ts2=np.broadcast_to(m.x[None, :, None], (6, 6, 3)), Tf1=np.broadcast_to(m.y[:, None, None], (6, 6, 3))
    )
    bound = 1.0 / np.maximum(linear.fastest_rate(gg, 0.05), 1 / 0.05).max(-1)  # RK4: DT_RATE 1
    assert np.all(m.dt <= bound) and np.all((m.dt == sc.dt) | (2 * m.dt > bound))
    from dsude_jax.cli import stability_plots

    fig = stability_plots.regions(m)  # smoke: the figure draws
    assert len(fig.axes) == 4
    with pytest.raises(dj.DSUDEInputError, match="unknown gain 'Ta'"):
        st.region_map("Ta", (0.01, 0.1), "Tf1", (0.1, 1.0), n=4)


def test_region_map_flags_collocation_that_has_not_converged():
    """With too few nodes (M = 2) the rightmost root moves when M doubles: those cells are
    flagged and carry the 2M value; with M = 8 none in the same plane is flagged."""
    kw = dict(n=5, simulation=st.MapSimulation(run=False))
    coarse = st.region_map("Ts2", (1e-3, 0.9), "Tf1", (1e-2, 1.0), collocation=st.Collocation(M=2), **kw)
    fine = st.region_map("Ts2", (1e-3, 0.9), "Tf1", (1e-2, 1.0), **kw)
    assert coarse.unconverged.any() and not fine.unconverged.any()
    i, j = np.argwhere(coarse.unconverged)[0]
    g = G1._replace(Ts2=coarse.x[j], Tf1=coarse.y[i])
    np.testing.assert_allclose(coarse.alpha_td[i, j], st.spectral_abscissa(g, 0.05, 0.04, M=4).max(), rtol=1e-9)
    assert abs(st.spectral_abscissa(g, 0.05, 0.04, M=2).max() - coarse.alpha_td[i, j]) > 1e-3
    assert coarse.summary()["delay-aware not converged in M (M vs 2M)"] == int(coarse.unconverged.sum())


@pytest.mark.x64
def test_trajectory_exponent_at_hover_is_the_rightmost_root():
    """A constant reference held from rest: the loop stays at its equilibrium, where the
    tangent dynamics are the linear loop's, so the exponent is the rightmost delay-aware root
    (Table 1: a slow complex pair, -0.970 +- 0.08j; at td = 120 ms past the margin, +1.107).
    float64, 40 s runs at 5 ms averaged after 10 s (the next pair, -1.72, has died out by then)."""
    g = dj.DSUDEGains.table1()
    hover = dict(reference=dj.Step((0.0, 0.0, 0.0)), tau_d=(0.0, 0.0, 0.0), T=40.0, dtype="float64",
                 rms_window=(39.0, 40.0), peak_after=10.0)  # fmt: skip
    for td, tol in ((0.04, 0.02), (0.12, 0.03)):  # measured: 0.003 and 0.021 away
        sc = dj.paper_scenario(td=td, **hover)
        A0, A1, _ = st.hover_loop(sc, g)
        want = st.rightmost_root(A0, A1, td).max()
        lam, status = st.trajectory_exponent(sc, g)
        assert int(status) == dj.OK and abs(float(lam) - want) < tol, (td, float(lam), want)


@pytest.mark.x64
def test_trajectory_exponent_batched_equals_one_by_one():
    """Per gain set in a batch (chunked, the last chunk padded) as alone; the paper's manoeuvre."""
    sc = dj.paper_scenario(T=4.0, rms_window=(3.0, 4.0), peak_after=1.0, dtype="float64")
    gs = [dj.DSUDEGains.table1(), dj.DSUDEGains.table1()._replace(k1=1.0), dj.DSUDEGains.table1()._replace(k2=6.0)]
    batch = dj.DSUDEGains(*(np.stack([np.broadcast_to(np.asarray(v, float), (3,)) for v in f]) for f in zip(*gs)))
    lam, status = st.trajectory_exponent(sc, batch, chunk=2)
    for i, g in enumerate(gs):
        one, s1 = st.trajectory_exponent(sc, g)
        np.testing.assert_allclose(lam[i], float(one), rtol=1e-9)
        assert status[i] == int(s1) == dj.OK


def test_split_stacks_give_the_same_bits():
    """per_matrix splits a stack of matrices across threads: eigenvalues, eigenvectors and
    inverses equal numpy's over the whole stack bit for bit, real and complex spectra mixed
    (numpy gives a whole stack one dtype), for stacks above and below SPLIT_AT."""
    rng = np.random.default_rng(4)
    sym = rng.standard_normal((6, 2, 9, 9))
    G = np.concatenate([sym + np.swapaxes(sym, -1, -2), rng.standard_normal((6, 2, 9, 9))])  # real, then complex
    for stack in (G, G[:6], G[:2]):
        for workers in (2, 3):
            for f in (np.linalg.eigvals, np.linalg.inv):
                want, got = f(stack), st.per_matrix(f, stack, workers)
                assert got.dtype == want.dtype and np.array_equal(got, want), f.__name__
            lam, V = st.per_matrix(np.linalg.eig, stack, workers)
            want = np.linalg.eig(stack)
            assert np.array_equal(lam, want.eigenvalues) and np.array_equal(V, want.eigenvectors)
    assert np.isrealobj(st.per_matrix(np.linalg.eigvals, G[:6], 3))  # the symmetric ones alone: real
