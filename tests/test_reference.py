"""dsude_jax against the independent adaptive solver (scipy DOP853, or Radau where stiff; method of steps).

Bar from the core issue: within 0.5% on the 14-16 s RMS and on the peak |error|
after 5 s, at the default dt (Table 3 at the dt the simulator recommends).
The measured agreement is ~1e-5, so the assertions use 0.1% to catch regressions
well before they reach the bar.
The five 20 s CASES and the SOLVER_RUNS compare with the solver's results stored by
make_reference.py (a test refuses them when the solver or a case changed).
"""

import os

import jax.numpy as jnp
import numpy as np
import pytest
from reference_solver import Loop

import dsude_jax as dj

J = (0.1025, 0.0859, 0.115)
TAU_D = (0.05, 0.02, 0.01)
TOL = 1e-3

GAINS_A = dj.DSUDEGains(k1=3.0, Tf1=0.3, Ts2=0.02, k2=2.0, Tf2=0.15, Ts3=0.005, k3=2.0, Tfa=0.03)
GAINS_B = dj.DSUDEGains(
    k1=(1.5, 2.0, 2.5),
    Tf1=(0.4, 0.5, 0.6),
    Ts2=0.008,
    k2=(1.0, 1.5, 0.8),
    Tf2=0.25,
    Ts3=(0.012, 0.01, 0.008),
    k3=1.5,
    Tfa=0.04,
)

CASES = {
    # name: (gains, controller, scenario overrides, reference-solver overrides)
    "table1": (dj.DSUDEGains.table1(), "dsude", {}, {}),
    "rdsude": (dj.DSUDEGains.table1(), "rdsude", {}, {}),
    "A_Ta0.08_td0.02": (GAINS_A, "dsude", dict(Ta=0.08, td=0.02), dict(Ta=0.08, td=0.02)),
    "B_Ta0.03_td0.06_model_mismatch": (
        GAINS_B,
        "dsude",
        dict(Ta=0.03, td=0.06, xi_source="model", J_nom=tuple(1.1 * np.array(J)), Ta_nom=0.04),
        dict(Ta=0.03, td=0.06, xi_source="model", J_nom=1.1 * np.array(J), Ta_nom=0.04),
    ),
    "table3_recommended_dt": (dj.DSUDEGains.table3(), "dsude", {}, {}),
}


def _plain(gains) -> dict:
    return {k: np.asarray(v, float).tolist() for k, v in gains._asdict().items()}


SIN = dict(const=[0.02, -0.01, 0.03], amp=[0.04, 0.05, 0.03], freq=[0.3, 1.7, 0.9], phase=[0.5, 2.0, 4.0])
D_A = [0.03, -0.02, 0.015]  # [N m]
PAPER_LOOP = dict(J=list(J), Ta=0.05, td=0.04, tau_d=list(TAU_D))
FLEET_GAINS = dj.DSUDEGains.load(os.path.join(os.path.dirname(__file__), "..", "docs", "tuned_gains_fleet.json"))
# The solver runs stored by make_reference.py beyond CASES: name -> what is integrated
# (make_reference.integrate's specification).
SOLVER_RUNS = {
    "sinusoidal_torque": dict(
        gains=_plain(dj.DSUDEGains.table1()), loop={**PAPER_LOOP, "tau_d": SIN}, solve=dict(rtol=1e-9, atol=1e-11),
        report=["metrics"],
    ),
    **{
        name: dict(
            gains=_plain(GAINS_A), loop=dict(J=list(J), Ta=0.08, td=0.02, tau_d=list(TAU_D), d_a=d_a),
            solve=dict(T=5.0, rtol=1e-10, atol=1e-12), report=["error"], t=[0.0, 5.0, 1001],
        )
        for name, d_a in (("actuator_disturbance", D_A), ("actuator_disturbance_off", 0.0))
    },
    "fleet_tuned_gains": dict(
        gains=_plain(FLEET_GAINS), loop=PAPER_LOOP, solve=dict(rtol=1e-9, atol=1e-11), report=["metrics", "overshoot"]
    ),
}  # fmt: skip


def method(name: str) -> str:
    # Table 3's 1 ms filters make the loop stiff: DOP853 needed 32,000 steps; the implicit
    # Radau gives the same metrics to 7 digits in a quarter of the time.
    return "Radau" if name.startswith("table3") else "DOP853"


def reference(name: str):
    """The independent solver's (RMS 14-16 s, peak after 5 s) for a case (what make_reference.py stores)."""
    gains, controller, _, ref_kw = CASES[name]
    kw = dict(J=J, Ta=0.05, td=0.04, tau_d=TAU_D)
    kw.update(ref_kw)
    g = {k: np.asarray(v, float) for k, v in gains._asdict().items()}
    return Loop(g, controller=controller, **kw).solve(rtol=1e-9, atol=1e-11, method=method(name)).metrics()


def test_stored_reference_is_the_solvers_for_these_cases():
    """tests/data/reference_metrics.json was written by the solver as it is, for the cases as they
    are (else: python tests/make_reference.py)."""
    import make_reference as mr

    data = mr.load()
    assert data["solver_sha256"] == mr.solver_sha256(), "the solver changed: run python tests/make_reference.py"
    assert sorted(data["cases"]) == sorted(CASES), "CASES changed: run python tests/make_reference.py"
    for name in CASES:
        assert data["cases"][name]["spec"] == mr.spec(name), f"{name} changed: run python tests/make_reference.py"
    assert sorted(data["runs"]) == sorted(mr.runs()), "the solver runs changed: run python tests/make_reference.py"
    for name in data["runs"]:
        mr.stored_run(name)


@pytest.mark.parametrize("name", list(CASES))
@pytest.mark.parametrize("dtype", ["float32", pytest.param("float64", marks=pytest.mark.x64)])
def test_against_adaptive_solver(name, dtype, monkeypatch):
    """Against the solver's metrics stored by make_reference.py (test_stored_reference_is_the_solvers_for_these_cases
    holds them to the solver and the cases; the tests below integrate the solver in the run)."""
    import make_reference as mr

    gains, controller, sc_kw, _ = CASES[name]
    sc = dj.paper_scenario(dtype=dtype, **sc_kw)
    if name.startswith("table3"):
        dt = dj.recommended_dt(sc, gains, controller)
        assert dt < sc.dt, "Table 3 is stiffer than the default dt allows"
        sc = sc.replace(dt=dt)
    stored = mr.load()["cases"][name]
    rms_ref, peak_ref = np.asarray(stored["rms"]), np.asarray(stored["peak"])
    # float32 runs both trigonometries: XLA's (a single airframe) and trig.sincos (what
    # batches of scenario.FAST_TRIG_FROM or more use), forced here on the single airframe;
    # on the mismatched-model case only (every channel moving, the largest angles), to save
    # suite time: the sinusoidal-disturbance test below runs both too.
    both = dtype == "float32" and name.startswith("B_")
    for fast_from in (None, 0) if both else (None,):
        if fast_from is not None:
            monkeypatch.setattr(dj.sim.scenario, "FAST_TRIG_FROM", fast_from)
        m = dj.evaluate(sc, gains, controller)
        assert int(m.status) == dj.OK
        np.testing.assert_allclose(m.rms, rms_ref, rtol=TOL, err_msg=f"{name} RMS 14-16 s")
        np.testing.assert_allclose(m.peak, peak_ref, rtol=TOL, err_msg=f"{name} peak after 5 s")


@pytest.mark.x64
def test_disturbance_by_angle_addition_equals_its_formula():
    """at_offsets(phasor(t), rotations(dt_k)) = tau_d(t + dt_k), also late in a run (large arguments)."""
    d = dj.Disturbance(*(jnp.asarray(v, jnp.float64) for v in ((0.02, -0.01, 0.03), (0.04, 0.05, 0.03),
                                                                (0.3, 1.7, 2.0), (0.5, 2.0, 6.0))))  # fmt: skip
    offsets = (0.0, 0.0025, 0.005)
    rot = d.rotations(offsets)
    for t in (0.0, 1.234, 19.995):
        want = np.stack([d(t + o) for o in offsets])
        np.testing.assert_allclose(d.at_offsets(d.phasor(jnp.asarray(t)), rot), want, rtol=0, atol=1e-13)


def test_sinusoidal_disturbance_against_adaptive_solver(monkeypatch):
    """A per-channel sinusoidal torque (what the Monte Carlo population samples) at float32:
    the rollout evaluates it once per step and reaches the stage times by angle addition."""
    import make_reference as mr

    ref = mr.stored_run("sinusoidal_torque")
    sc = dj.paper_scenario(tau_d=dj.Disturbance(*(SIN[k] for k in ("const", "amp", "freq", "phase"))))
    for fast_from in (None, 0):  # XLA's sin and cos, then trig.sincos (see test_against_adaptive_solver)
        if fast_from is not None:
            monkeypatch.setattr(dj.sim.scenario, "FAST_TRIG_FROM", fast_from)
        m = dj.evaluate(sc, dj.DSUDEGains.table1())
        np.testing.assert_allclose(m.rms, ref["rms"], rtol=TOL, err_msg="RMS 14-16 s")
        np.testing.assert_allclose(m.peak, ref["peak"], rtol=TOL, err_msg="peak after 5 s")


@pytest.mark.x64
def test_actuator_disturbance_against_adaptive_solver():
    """A constant actuator disturbance d_a, eq. (5): the UDE rejects it, so the 14-16 s metrics
    hardly see it; the first 5 s do. float64, the error trajectory against the solver's."""
    import make_reference as mr

    sc = dj.paper_scenario(d_a=D_A, dtype="float64", T=5.0, rms_window=(4.0, 5.0), peak_after=1.0, Ta=0.08, td=0.02)
    out = dj.simulate(sc, GAINS_A)
    t, e = np.asarray(out.t), np.asarray(out.error)
    np.testing.assert_allclose(t, np.linspace(*SOLVER_RUNS["actuator_disturbance"]["t"]), atol=1e-12)
    ref, off = (mr.stored_run(name)["error"] for name in ("actuator_disturbance", "actuator_disturbance_off"))
    effect = np.abs(ref - off).max(axis=0)
    assert np.all(effect > 3e-4), effect  # d_a moves the error by ~0.05 deg
    np.testing.assert_allclose(e, ref, rtol=0, atol=1e-3 * effect.min())


def test_sanity_anchor():
    """The independent solver's anchor (docs/model.md section 4) (DOP853, rtol 1e-10), in degrees.

    Roll comes out 0.67787 here and from tests/reference_solver.py alike; the
    anchor prints 0.6780, 2e-4 relative away (more than its rounding), so roll
    is held to 3e-4 relative and the rest to the anchor's last digit.
    """
    m = dj.evaluate(dj.paper_scenario(), dj.DSUDEGains.table1())
    np.testing.assert_allclose(np.degrees(m.rms), [0.6780, 0.4285, 0.1467], rtol=3e-4)
    np.testing.assert_allclose(np.degrees(m.peak), [1.654, 0.5007, 1.2055], atol=1e-3)


@pytest.mark.x64
def test_fleet_tuned_gains_against_adaptive_solver():
    """The main job's gains (docs/tuned_gains_fleet.json): the report's nominal RMS, peak and
    overshoot, checked by the independent solver (float64, the paper scenario at 1 ms)."""
    import make_reference as mr

    ref = mr.stored_run("fleet_tuned_gains")
    m = dj.evaluate(dj.paper_scenario(dtype="float64", dt=1e-3), FLEET_GAINS)
    assert int(m.status) == dj.OK
    np.testing.assert_allclose(m.rms, ref["rms"], rtol=TOL, err_msg="RMS 14-16 s")
    np.testing.assert_allclose(m.peak, ref["peak"], rtol=TOL, err_msg="peak after 5 s")
    np.testing.assert_allclose(m.overshoot, ref["overshoot"], rtol=TOL, err_msg="overshoot")
