"""Convergence order of each integrator on a short paper-like run that crosses grid-aligned jumps.

The run lasts 1 s with the yaw switch moved to t = 0.5 s (derivative jump of
the reference, so the command jumps there) and td = 0.04 s (the delayed command
jumps from zero at t = td and again at 0.54 s). The state at t = 1 s is compared
with the adaptive reference; the log-log slope of error vs dt must match the
design order. Picking the branch by stage time or interpolating the delay buffer
would drop every scheme to first order here.
"""

import functools

import numpy as np
import pytest
from reference_solver import Loop, paper_reference

import dsude_jax as dj
from dsude_jax.sim.integrators import TABLEAUS

pytestmark = pytest.mark.x64  # float64 checks throughout

T, SWITCH = 1.0, 0.5


@functools.cache
def _reference_state():
    g = {k: float(v) for k, v in dj.DSUDEGains.table1()._asdict().items()}
    loop = Loop(
        g,
        J=(0.1025, 0.0859, 0.115),
        Ta=0.05,
        td=0.04,
        tau_d=(0.05, 0.02, 0.01),
        reference=lambda t, b: paper_reference(t, b, SWITCH),
        breakpoints=(SWITCH,),
    )
    loop.solve(T=T, rtol=1e-12, atol=1e-14)
    return loop.state(T)[0][:9]  # Theta, omega, tau


def _final_state(integrator, dt):
    sc = dj.paper_scenario(
        T=T,
        dt=dt,
        integrator=integrator,
        dtype="float64",
        rms_window=(0.5, 1.0),
        peak_after=0.5,
        reference=dj.PaperReference(psi_switch=SWITCH),
    )
    out = dj.simulate(sc, dj.DSUDEGains.table1())
    return np.concatenate([out.Theta[-1], out.omega[-1], out.tau[-1]])


@pytest.mark.parametrize(
    "integrator, order, dts",
    [
        ("rk4", 4, (1e-2, 5e-3, 2.5e-3, 1.25e-3)),
        ("rk3", 3, (1e-2, 5e-3, 2.5e-3, 1.25e-3)),
        ("heun", 2, (5e-3, 2.5e-3, 1.25e-3, 6.25e-4)),
        ("euler", 1, (1.25e-3, 6.25e-4, 3.125e-4, 1.5625e-4)),
    ],
)
def test_design_order(integrator, order, dts):
    assert TABLEAUS[integrator].order == order  # the tableau's declared order is the one measured
    ref = _reference_state()
    scale = np.abs(ref) + 1e-3
    errs = [np.max(np.abs(_final_state(integrator, dt) - ref) / scale) for dt in dts]
    slope = np.polyfit(np.log(dts), np.log(errs), 1)[0]
    assert abs(slope - order) < 0.3, f"{integrator}: errors {errs}, slope {slope:.2f}"
