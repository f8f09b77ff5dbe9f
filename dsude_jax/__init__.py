"""dsude_jax: a differentiable JAX simulator of UDE-based dynamic surface control (DSUDE)
for quadrotor attitude tracking under first-order-plus-dead-time actuators.

Layout (docs/model.md for the equations):

- ``model``: the paper, written for one airframe: ``plant`` (1)-(3), ``actuator``
  (5)-(7) and the dead-time buffer, ``controllers`` (9)-(50), ``references``
  (Fig. 3), ``noise`` (sensor noise, band-limited torque), ``linear`` (error
  dynamics), ``trig``;
- ``sim``: the engine: ``scenario`` (Section 4, input checks, ``prepare``), ``rollout``
  (the step, scanned over time, vmapped once), ``adjoint``, ``metrics``,
  ``integrators``, ``arrays``, ``devices``;
- ``studies``: ``stability``, ``tuning``, ``uncertainty``, ``montecarlo``, ``paper``;
- ``tune``: the tune job as a library call (``tune.run(config, airframe) -> TuneResult``);
- ``cli``: the command lines behind ``tuning/tune.py``, ``tuning/montecarlo.py`` and
  ``python -m dsude_jax.cli.paper`` (configuration, progress, Ctrl-C, reports, CSV, plots).

Importing it changes nothing about the process; ``runtime.configure`` applies
the process settings (host devices, XLA CPU options, compilation cache).
"""

from . import runtime
from .model.controllers import (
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
from .model.plant import Disturbance
from .model.references import DEG, FromFunction, PaperReference, RefSample, Sinusoid, Step
from .sim import devices
from .sim.devices import enable_compilation_cache, init_distributed, use_cpu_loop_kernels, use_host_devices
from .sim.metrics import DIVERGED, LEFT_DOMAIN, OK, Metrics, Status
from .sim.rollout import Options, Trajectory, batch_mesh, evaluate, rms, simulate
from .sim.scenario import DtWarning, Scenario, paper_scenario, prepare, recommended_dt
from .studies import montecarlo, stability, uncertainty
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
    "Status",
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
