"""dsude_jax: a differentiable JAX simulator of UDE-based dynamic surface control (DSUDE)
for quadrotor attitude tracking under first-order-plus-dead-time actuators.

Layout: ``plant`` (1)-(3), ``actuator`` (5)-(7) and the dead-time buffer,
``controllers`` (9)-(50), ``references`` (Fig. 3), ``scenario`` (Section 4 and
input checks), ``integrators``, ``rollout`` (scan + vmap), ``metrics``,
``linear`` (error dynamics, docs/model.md section 5), ``noise`` (sensor noise,
band-limited torque), ``stability``, ``tuning``, ``uncertainty`` and
``montecarlo`` (robustness runs), ``paper`` (Section 4).

Importing it changes nothing about the process; ``runtime.configure`` applies
the process settings (host devices, XLA CPU options, compilation cache).
"""

from . import devices, montecarlo, runtime, stability, uncertainty
from .controllers import (
    CONTROLLERS,
    BSUDEState,
    Controller,
    ControllerParams,
    DSUDEGains,
    DSUDEState,
    Measurement,
    PIDGains,
    PIDState,
    bsude,
    dsude,
    pid,
    rdsude,
)
from .devices import enable_compilation_cache, init_distributed, use_cpu_loop_kernels, use_host_devices
from .metrics import DIVERGED, LEFT_DOMAIN, OK, Metrics
from .plant import Disturbance
from .references import DEG, FromFunction, PaperReference, RefSample, Sinusoid, Step
from .rollout import Options, Trajectory, batch_mesh, evaluate, rms, simulate
from .scenario import DtWarning, Scenario, paper_scenario, prepare, recommended_dt
from .validation import DSUDEInputError

__all__ = [
    "CONTROLLERS",
    "Controller",
    "ControllerParams",
    "DSUDEGains",
    "DSUDEState",
    "Measurement",
    "dsude",
    "rdsude",
    "bsude",
    "pid",
    "BSUDEState",
    "PIDGains",
    "PIDState",
    "DIVERGED",
    "LEFT_DOMAIN",
    "OK",
    "Metrics",
    "Disturbance",
    "DEG",
    "FromFunction",
    "PaperReference",
    "RefSample",
    "Sinusoid",
    "Step",
    "Trajectory",
    "Options",
    "evaluate",
    "rms",
    "simulate",
    "DtWarning",
    "Scenario",
    "paper_scenario",
    "prepare",
    "recommended_dt",
    "DSUDEInputError",
    "enable_compilation_cache",
    "use_host_devices",
    "init_distributed",
    "use_cpu_loop_kernels",
    "batch_mesh",
    "stability",
    "montecarlo",
    "uncertainty",
    "runtime",
    "devices",
]

__version__ = "0.1.0"
