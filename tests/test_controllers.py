"""Back-stepping UDE (exact jvp derivatives) and cascaded PID: derivatives, limits, hand-solved responses."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest
import scipy.linalg
from scipy.integrate import solve_ivp

import dsude_jax as dj
from dsude_jax import montecarlo as mc
from dsude_jax import uncertainty as U
from dsude_jax.model.controllers import BSUDEState, ControllerParams, PIDGains, bsude_virtual
from dsude_jax.model.references import with_derivatives

G = dj.DSUDEGains.table1()
J = np.array([0.1025, 0.0859, 0.115])


@pytest.mark.x64
def test_reference_derivatives_are_exact():
    ref = dj.PaperReference()
    t = 3.7
    r = with_derivatives(ref, t, t, 3)
    w = 2 * np.pi / 10
    amp = 30 * dj.DEG
    np.testing.assert_allclose(r.x1d_ddot[1], -amp * w**2 * np.sin(w * t), rtol=1e-12)
    np.testing.assert_allclose(r.x1d_dddot[1], -amp * w**3 * np.cos(w * t), rtol=1e-12)


@pytest.mark.x64
def test_bsude_jvp_derivatives_match_finite_differences_along_the_model_flow():
    """Integrate the model the controller believes (Theta' = omega + f1_hat, omega' = xi + f2_hat,
    I1' = s1, I2' = s2) with a smooth xi(t); along it, d/dt of x2z and xiz by central differences
    must equal the jvp values that the back-stepping law uses."""
    params = ControllerParams(gains=G, J=J, Ta=np.full(3, 0.05))
    ref = dj.PaperReference()
    xi_of = lambda t: 0.3 * np.array([np.sin(3 * t), np.cos(2 * t), 0.5 * np.sin(t)])  # noqa: E731

    @jax.jit
    def _virtual(y, t, xi):
        st = BSUDEState(y[6:9], y[9:12], jnp.zeros(3))
        meas = dj.Measurement(y[0:3], y[3:6], xi)
        return bsude_virtual(params, st, meas, with_derivatives(ref, t, t, 3))

    def virtual(y, t):
        return [np.asarray(v) for v in _virtual(jnp.asarray(y), jnp.asarray(t), jnp.asarray(xi_of(t)))]

    def rhs(t, y):
        _, _, _, _, s1, s2, f1_hat, f2_hat = virtual(y, t)
        return np.concatenate([y[3:6] + f1_hat, xi_of(t) + f2_hat, s1, s2])

    y0 = np.concatenate([[0.05, -0.1, 0.02], [0.1, 0.0, -0.2], np.zeros(6)])
    sol = solve_ivp(rhs, (0.0, 2.0), y0, method="DOP853", rtol=1e-12, atol=1e-13, dense_output=True)
    h = 1e-4
    for t in (0.5, 1.2, 1.9):
        x2z_p, _, xiz_p, *_ = virtual(sol.sol(t + h), t + h)
        x2z_m, _, xiz_m, *_ = virtual(sol.sol(t - h), t - h)
        _, x2z_dot, _, xiz_dot, *_ = virtual(sol.sol(t), t)
        np.testing.assert_allclose(x2z_dot, (x2z_p - x2z_m) / (2 * h), rtol=1e-6, atol=1e-8)
        np.testing.assert_allclose(xiz_dot, (xiz_p - xiz_m) / (2 * h), rtol=1e-6, atol=1e-7)


@pytest.mark.x64
def test_bsude_converges_in_dt_and_tracks():
    sc = dj.paper_scenario(dtype="float64")
    coarse = dj.evaluate(sc, G, "bsude")
    fine = dj.evaluate(sc.replace(dt=1e-3), G, "bsude")
    assert int(coarse.status) == dj.OK
    np.testing.assert_allclose(coarse.rms, fine.rms, rtol=5e-3)
    np.testing.assert_allclose(coarse.peak, fine.peak, rtol=5e-3)
    assert np.all(np.degrees(np.asarray(fine.rms)) < 1.0)


def _pid_linear_roll(g: PIDGains, Jx: float, Ta: float, r: float, t: np.ndarray) -> np.ndarray:
    """Roll channel alone (pitch = yaw = 0, so the plant is linear): x = [phi, p, tau, I, w_f],
    reference step r at t = 0, no saturation; solved with the matrix exponential."""
    Kp, Kr, Ki, Kd, Tf = g.Kp_att, g.Kp_rate, g.Ki_rate, g.Kd_rate, g.Tf_d
    # e = Kp (r - phi) - p ; v = Kr e + Ki I - Kd (p - w_f) / Tf ; u = Jx v
    e_row = np.array([-Kp, -1.0, 0.0, 0.0, 0.0]), Kp
    v_row = Kr * e_row[0] + np.array([0.0, -Kd / Tf, 0.0, Ki, Kd / Tf]), Kr * e_row[1]
    A = np.zeros((5, 5))
    b = np.zeros(5)
    A[0, 1] = 1.0
    A[1, 2] = 1.0 / Jx
    A[2] = Jx * v_row[0] / Ta
    A[2, 2] -= 1.0 / Ta
    b[2] = Jx * v_row[1] / Ta
    A[3], b[3] = e_row
    A[4, 1], A[4, 4] = 1.0 / Tf, -1.0 / Tf
    # Augment with the constant input: d/dt [x; r] = [[A, b], [0, 0]] [x; r].
    M = np.zeros((6, 6))
    M[:5, :5], M[:5, 5] = A, b
    z0 = np.zeros(6)
    z0[5] = r
    return np.array([(scipy.linalg.expm(M * ti) @ z0)[0] for ti in t])


@pytest.mark.x64
def test_pid_on_a_linear_plant_matches_the_hand_solved_response():
    g = PIDGains.hand_placed()
    r = 0.1
    sc = dj.paper_scenario(
        J=(0.1, 0.1, 0.1), td=0.0, tau_d=(0.0, 0.0, 0.0), dt=1e-3, dtype="float64",
        reference=dj.Step(value=(r, 0.0, 0.0), t_step=0.0),
        T=4.0, rms_window=(3.0, 4.0), peak_after=1.0,
    )  # fmt: skip
    out = dj.simulate(sc, g, "pid")
    t = np.asarray(out.t)[::200]
    expected = _pid_linear_roll(g, 0.1, 0.05, r, t)
    np.testing.assert_allclose(np.asarray(out.Theta)[::200, 0], expected, atol=1e-9, rtol=1e-7)
    assert np.all(np.asarray(out.Theta)[:, 1:] == 0.0)
    assert abs(expected[-1] - r) < 1e-3  # integral action: no steady-state error


@pytest.mark.x64
def test_pid_anti_windup_limits_the_overshoot():
    """With the command saturated at 0.2 N m, back-calculation keeps the integrator from
    winding up: less overshoot than the same PID with Kaw = 0."""
    sc = dj.paper_scenario(
        td=0.0, tau_d=(0.05, 0.0, 0.0), reference=dj.Step(value=(0.5, 0.0, 0.0), t_step=0.0),
        T=6.0, rms_window=(5.0, 6.0), peak_after=1.0, dtype="float64", u_limit=0.2,
    )  # fmt: skip
    g = PIDGains.default()._replace(u_max=0.2)
    with_aw = dj.simulate(sc, g, "pid")
    without = dj.simulate(sc, g._replace(Kaw=0.0), "pid")
    over = lambda out: float(np.max(np.asarray(out.Theta)[:, 0]) - 0.5)  # noqa: E731
    assert np.max(np.abs(np.asarray(with_aw.u_a)[:, 0])) <= 0.2 + 1e-12
    assert over(with_aw) < 0.5 * over(without), (over(with_aw), over(without))


def test_every_controller_runs_through_the_same_machinery():
    sc = dj.paper_scenario(T=2.0, rms_window=(1.0, 2.0), peak_after=1.0, noise_period=5e-3)
    configs = [
        mc.Config("dsude", G),
        mc.Config("rdsude", G, "rdsude"),
        mc.Config("bsude", G, "bsude"),
        mc.Config("pid", PIDGains.default(), "pid"),
    ]
    res = mc.run(sc, configs, U.default_population(), 16, seed=0)
    s = mc.summarize(res)
    assert set(s["configs"]) == {c.name for c in configs}
    for c in configs:
        assert np.all(np.isfinite(res[f"{c.name}/rms"][res[f"{c.name}/status"] == dj.OK]))
    # vmap over a batch of PID gains equals one-at-a-time
    kp = np.array([[1.5], [2.0], [2.5]])
    batch = dj.evaluate(sc, PIDGains.default()._replace(Kp_att=kp), "pid")
    one = dj.evaluate(sc, PIDGains.default()._replace(Kp_att=2.5), "pid")
    np.testing.assert_allclose(batch.rms[2], one.rms, rtol=1e-5)


def test_wrong_gains_type_is_refused():
    with pytest.raises(dj.DSUDEInputError, match=r"controller 'pid' takes dsude_jax\.PIDGains"):
        dj.evaluate(dj.paper_scenario(), G, "pid")
    with pytest.raises(dj.DSUDEInputError, match=r"gains\.Kd_rate: allowed range \[0, inf\)"):
        dj.evaluate(dj.paper_scenario(), PIDGains.default()._replace(Kd_rate=-1.0), "pid")
    with pytest.raises(dj.DSUDEInputError, match=r"gains\.Tf_d: allowed range \(0, inf\)"):
        dj.evaluate(dj.paper_scenario(), PIDGains.default()._replace(Tf_d=0.0), "pid")
