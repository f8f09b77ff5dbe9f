"""Scenarios: what is simulated (plant, actuator, nominal model, reference) and how (dt, T, ...).

A ``Scenario`` mixes the two kinds of data on purpose, because users think of
"the paper's scenario with Ta = 0.1" as one thing. ``prepare`` splits it:

- static config (dt, horizon, integrator, xi source, dtype, metric windows):
  plain Python values; changing one recompiles;
- traced parameters (inertia, Ta, td, disturbances, nominal model, initial
  state, reference amplitudes) and the gains: arrays; changing a value never
  recompiles. Any of them may carry a leading batch axis.

All checks run here, on concrete values, before anything is traced.
"""

from __future__ import annotations

import dataclasses
import math
import warnings
from typing import Any, NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

from ..model.actuator import ActuatorParams, ring_slots
from ..model.controllers import CONTROLLERS, ControllerParams, DSUDEGains, controller_name, resolve
from ..model.noise import NoiseParams, seed_key, seed_key_host
from ..model.plant import THETA_LIMIT, Disturbance, PlantParams
from ..model.pytree import static_field
from ..model.references import PaperReference
from ..validation import DSUDEInputError, channels, check_multiple, check_values, is_tracer, on_grid
from .integrators import TABLEAUS

# Largest dt * |fastest closed-loop mode| allowed per integrator. For RK4 the
# 0.5% accuracy bar on RMS and peaks broke between 2.2 and 2.8 (Table 3, where
# RK4's stability limit 2.78 is reached); 1.0 keeps a factor two from that
# cliff. The other schemes' values come from the same study,
# benchmarks/dt_study.py, whose output docs/numerics.md quotes.
DT_RATE = {"rk4": 1.0, "rk3": 0.8, "heun": 0.5, "euler": 0.02}
# Slow gains alone do not justify a coarse grid: metrics are sampled on it (a
# peak sampled every 40 ms misses ~1% of a 1 Hz error wave), so dt <= 10 ms.
DT_MAX = 1e-2


class DtWarning(UserWarning):
    """dt is coarser than ``recommended_dt`` for the gains being run."""


@jax.tree_util.register_dataclass
@dataclasses.dataclass(frozen=True)
class Scenario:
    """One simulation setup. Per-channel fields take a scalar, (3,), or a batch (B, 3).

    Plant and actuator (the truth):
      J: inertia (Jx, Jy, Jz) [kg m^2]; Ta: actuator time constant [s];
      td: actuator dead time [s], a multiple of dt; d_a: actuator disturbance
      [N m]; tau_d: external disturbance torque (constant + sinusoid) [N m];
      u_limit: actuator command saturation [N m]; rate_limit: actuator output
      slew limit [N m/s] (both inf = unlimited, as in the paper).
    Random inputs (see ``noise``; all zero = a deterministic run, the paper's):
      Theta_noise [rad], omega_noise [rad/s]: measurement noise std per step;
      tau_noise: band-limited (Ornstein-Uhlenbeck) disturbance torque, stationary
      std [N m], with correlation time tau_noise_tc [s]; noise_seed: an integer
      (or (B,) integers, or raw (2,) / (B, 2) uint32 key data) for the draws.
    Controller's nominal model (None = same as the plant):
      J_nom [kg m^2], Ta_nom [s], td_nom [s] (the last only for xi_source="model").
    Initial state: Theta0 [rad], omega0 [rad/s]; torques start at zero.
    reference: a pytree reference (see ``references``).

    Static: dt [s]; T horizon [s]; integrator ("rk4", "rk3", "heun", "euler");
    xi_source: "measured" (xi = tau / J_nom from a torque measurement) or
    "model" (the nominal actuator model of Remark 2); dtype "float32" or
    "float64"; rms_window [s]; peak_after [s]; theta_limit: pitch beyond which
    the sample has left the model's domain [rad]; state_bound: |state| beyond
    which it has diverged; max_delay_steps: ring-buffer length (None = from the
    batch's largest td, rounded up to a power of two so nearby td values share
    one compile); save_every: trajectory decimation; dt_check: "warn", "raise"
    or "off" when dt is coarser than ``recommended_dt``; noise_period: the
    random inputs are redrawn every noise_period [s] (a multiple of dt; None =
    every step), so with a fixed period the same seed gives the same noise
    realization at any dt (the sensor rate, not the integrator, sets it);
    transient: accumulate the overshoot and the command's total variation
    (``Metrics.overshoot``, ``Metrics.rate``; False: they are None and the
    step does a tenth less work, which the Monte Carlo runner takes).
    """

    J: Any = (0.1025, 0.0859, 0.115)
    Ta: Any = 0.05
    td: Any = 0.04
    d_a: Any = 0.0
    tau_d: Any = Disturbance(const=(0.05, 0.02, 0.01), amp=0.0, freq=0.0, phase=0.0)
    u_limit: Any = math.inf
    rate_limit: Any = math.inf
    Theta_noise: Any = 0.0
    omega_noise: Any = 0.0
    tau_noise: Any = 0.0
    tau_noise_tc: Any = 0.1
    noise_seed: Any = 0
    J_nom: Any = None
    Ta_nom: Any = None
    td_nom: Any = None
    Theta0: Any = 0.0
    omega0: Any = 0.0
    reference: Any = PaperReference()

    dt: float = static_field(5e-3)
    T: float = static_field(20.0)
    integrator: str = static_field("rk4")
    xi_source: str = static_field("measured")
    dtype: str = static_field("float32")
    rms_window: tuple = static_field((14.0, 16.0))
    peak_after: float = static_field(5.0)
    theta_limit: float = static_field(THETA_LIMIT)
    state_bound: float = static_field(1e6)
    max_delay_steps: Any = static_field(None)
    save_every: int = static_field(1)
    dt_check: str = static_field("warn")
    noise_period: Any = static_field(None)
    transient: bool = static_field(True)

    def __post_init__(self):
        # Config files and JSON give lists; static fields must be hashable.
        if isinstance(self.rms_window, list):
            object.__setattr__(self, "rms_window", tuple(self.rms_window))

    def replace(self, **kw) -> Scenario:
        return dataclasses.replace(self, **kw)

    def nominal(self) -> tuple:
        """The controller's nominal model (J_nom, Ta_nom, td_nom), the plant's where not set."""
        pick = lambda v, plant: plant if v is None else v  # noqa: E731
        return pick(self.J_nom, self.J), pick(self.Ta_nom, self.Ta), pick(self.td_nom, self.td)

    def disturbance(self) -> Disturbance:
        """``tau_d`` as a ``Disturbance`` (a plain torque is its constant part)."""
        return self.tau_d if isinstance(self.tau_d, Disturbance) else Disturbance(self.tau_d, 0.0, 0.0, 0.0)


def paper_scenario(**overrides) -> Scenario:
    """The paper's Section 4 scenario (docs/model.md section 4); any field can be overridden.

    ``tau_d`` may be given as a (3,) constant torque or as a ``Disturbance``.
    Assumptions (the paper is silent): Ta = 0.05 s, zero initial state,
    zero command before t = 0, xi measured.
    """
    if "tau_d" in overrides and not isinstance(overrides["tau_d"], Disturbance):
        overrides["tau_d"] = Disturbance(const=overrides["tau_d"], amp=0.0, freq=0.0, phase=0.0)
    unknown = set(overrides) - {f.name for f in dataclasses.fields(Scenario)}
    if unknown:
        raise DSUDEInputError(
            f"paper_scenario: unknown field(s) {sorted(unknown)}; "
            f"known: {[f.name for f in dataclasses.fields(Scenario)]}"
        )
    return Scenario(**overrides)


class SimParams(NamedTuple):
    """Traced parameters of one run (after ``prepare``), (3,) per leaf or (B, 3) when batched."""

    plant: PlantParams
    act: ActuatorParams
    ctrl: ControllerParams
    td_nom: jax.Array
    Theta0: jax.Array
    omega0: jax.Array
    reference: Any
    noise: NoiseParams
    key: jax.Array  # raw PRNG key data, (2,) or (B, 2) uint32, for the noise


class Static(NamedTuple):
    """Hashable static configuration: the jit cache key."""

    controller: str
    dt: float
    n_steps: int
    integrator: str
    xi_source: str
    slots: int
    dtype: str
    n_win: tuple[int, int]
    n_peak: int
    theta_limit: float
    state_bound: float
    save_every: int
    noise_every: int  # random inputs are redrawn every noise_every steps and held in between
    noise: bool  # any random input present (else the noise draws are left out of the step)
    sinusoid: bool  # tau_d has a sinusoidal part (else only its constant is evaluated)
    fast_trig: bool  # trig.sincos in the kinematics (batches of FAST_TRIG_FROM or more), else XLA's sin, cos
    transient: bool = True  # accumulate overshoot and rate (Scenario.transient)


# From this batch size on, the kinematics take sin and cos from trig.sincos
# (see there for the figures), below from XLA's own functions.
FAST_TRIG_FROM = 32


class Prepared(NamedTuple):
    static: Static
    params: SimParams
    batched: tuple[bool, ...]  # per flattened leaf of params: has a leading batch axis
    batch: int | None


_CHOICES = {
    "integrator": tuple(TABLEAUS),
    "xi_source": ("measured", "model"),
    "dtype": ("float32", "float64"),
    "dt_check": ("warn", "raise", "off"),
}


def _steps(name: str, t: float, dt: float) -> int:
    if not on_grid(t, dt):
        raise DSUDEInputError(f"{name} = {t:g} s must be an integer multiple of dt = {dt:g} s")
    return int(round(t / dt))


def _check_static(sc: Scenario, controller: str) -> None:
    resolve(controller)
    for field, allowed in _CHOICES.items():
        if getattr(sc, field) not in allowed:
            raise DSUDEInputError(f"Scenario.{field}: unknown {getattr(sc, field)!r}; choose one of {allowed}")
    for field in ("dt", "T", "peak_after", "theta_limit", "state_bound"):
        v = getattr(sc, field)
        if not isinstance(v, (int, float)) or not math.isfinite(v) or v <= 0 and field != "peak_after":
            raise DSUDEInputError(f"Scenario.{field}: must be a finite number > 0, got {v!r}")
    if sc.dt > sc.T:
        raise DSUDEInputError(f"Scenario.dt: allowed range (0, T = {sc.T:g}], got {sc.dt:g}")
    if not 0.0 <= sc.peak_after <= sc.T:
        raise DSUDEInputError(f"Scenario.peak_after: allowed range [0, T = {sc.T:g}], got {sc.peak_after:g}")
    if not sc.theta_limit < math.pi / 2:
        raise DSUDEInputError(f"Scenario.theta_limit: allowed range (0, pi/2), got {sc.theta_limit:g}")
    w = sc.rms_window
    if not (isinstance(w, tuple) and len(w) == 2 and 0.0 <= w[0] < w[1] <= sc.T):
        raise DSUDEInputError(f"Scenario.rms_window: need (t0, t1) with 0 <= t0 < t1 <= T = {sc.T:g}, got {w!r}")
    if not isinstance(sc.save_every, int) or sc.save_every < 1:
        raise DSUDEInputError(f"Scenario.save_every: must be an integer >= 1, got {sc.save_every!r}")
    if sc.noise_period is not None:
        p = sc.noise_period
        if not isinstance(p, (int, float)) or not math.isfinite(p) or p < sc.dt * (1 - 1e-9):
            raise DSUDEInputError(f"Scenario.noise_period: allowed None or [dt = {sc.dt:g}, inf) s, got {p!r}")
        _steps("Scenario.noise_period", float(p), sc.dt)
    if sc.dtype == "float64" and not jax.config.jax_enable_x64:
        raise DSUDEInputError(
            "Scenario.dtype: 'float64' needs jax_enable_x64; call jax.config.update('jax_enable_x64', True) first"
        )


def _leaves_with_names(prefix: str, tree):
    flat, treedef = jax.tree_util.tree_flatten_with_path(tree)
    return [(prefix + jax.tree_util.keystr(path), leaf) for path, leaf in flat], treedef


def prepare(sc: Scenario, gains: DSUDEGains, controller: str = "dsude") -> Prepared:
    """Check everything, split static config from traced parameters, find the batch axis.

    ``gains`` is the controller's gains type (``CONTROLLERS[controller].gains_cls``);
    ``controller`` a name in ``CONTROLLERS`` or a ``Controller``.
    """
    want = _check_call(sc, gains, controller)
    # One static configuration, and one compilation, for a registered controller by name or object.
    controller = next((k for k, c in CONTROLLERS.items() if c is controller), controller)
    dt, T = float(sc.dt), float(sc.T)
    n_steps = _steps("Scenario.T", T, dt)
    if n_steps % sc.save_every:
        raise DSUDEInputError(f"Scenario.save_every: must divide the {n_steps} steps of T / dt")
    params, batch, batch_from = _checked_params(sc, _raw_params(sc, gains), want)
    key, batch = _key(sc.noise_seed, batch, batch_from)
    slots = _slots(sc, params)
    _warn_off_grid_switches(sc)
    if sc.dt_check != "off":
        _check_dt(sc, params, controller)
    static = static_field(sc, controller, params, batch, n_steps, slots)
    # Concrete values stay numpy arrays: jit moves them to the device in its C++
    # dispatch, where a jnp.asarray per leaf (27 of them) and a seed key from
    # jax.random would cost 1-2 ms of a single evaluation's latency.
    dtype = np.dtype(sc.dtype)
    params = jax.tree_util.tree_map(lambda x: jnp.asarray(x, dtype) if is_tracer(x) else np.asarray(x, dtype), params)
    params = params._replace(key=key)
    batched = tuple(x.ndim == 2 for x in jax.tree_util.tree_leaves(params))
    return Prepared(static, params, batched, batch)


def _check_call(sc: Scenario, gains, controller: str) -> type:
    """The scenario's static fields and the gains' type; returns the controller's gains class."""
    if not isinstance(sc, Scenario):
        raise DSUDEInputError(f"scenario: expected a dsude_jax.Scenario, got {type(sc).__name__}")
    _check_static(sc, controller)
    want = resolve(controller).gains_cls
    if not isinstance(gains, want):
        raise DSUDEInputError(
            f"gains: controller {controller_name(controller)!r} takes dsude_jax.{want.__name__}, "
            f"got {type(gains).__name__}"
        )
    return want


def _raw_params(sc: Scenario, gains) -> SimParams:
    """The traced parameters as the user gave them (the controller's nominal model
    defaulting to the plant), plain tuples and lists of numbers made arrays."""
    J_nom, Ta_nom, td_nom = sc.nominal()
    raw = SimParams(
        plant=PlantParams(J=sc.J, tau_d=sc.disturbance()),
        act=ActuatorParams(Ta=sc.Ta, td=sc.td, d_a=sc.d_a, u_limit=sc.u_limit, rate_limit=sc.rate_limit),
        ctrl=ControllerParams(gains=gains, J=J_nom, Ta=Ta_nom),
        td_nom=td_nom,
        Theta0=sc.Theta0,
        omega0=sc.omega0,
        reference=sc.reference,
        noise=NoiseParams(Theta=sc.Theta_noise, omega=sc.omega_noise, tau=sc.tau_noise, tau_tc=sc.tau_noise_tc),
        key=None,
    )
    # Plain tuples/lists of numbers are values, not pytree nodes (NamedTuples are nodes).
    return jax.tree_util.tree_map(
        lambda v: np.asarray(v, np.float64) if type(v) in (tuple, list) else v,
        raw,
        is_leaf=lambda v: type(v) in (tuple, list),
    )


# SimParams paths as the user knows them (error messages name these).
_USER_NAMES = {
    ".plant.J": "Scenario.J",
    ".act.Ta": "Scenario.Ta",
    ".act.td": "Scenario.td",
    ".act.d_a": "Scenario.d_a",
    ".act.u_limit": "Scenario.u_limit",
    ".act.rate_limit": "Scenario.rate_limit",
    ".noise.Theta": "Scenario.Theta_noise",
    ".noise.omega": "Scenario.omega_noise",
    ".noise.tau": "Scenario.tau_noise",
    ".noise.tau_tc": "Scenario.tau_noise_tc",
    ".ctrl.J": "Scenario.J_nom",
    ".ctrl.Ta": "Scenario.Ta_nom",
    ".td_nom": "Scenario.td_nom",
    ".Theta0": "Scenario.Theta0",
    ".omega0": "Scenario.omega0",
}


def _user_name(path: str) -> str:
    if path.startswith(".ctrl.gains."):
        return "gains." + path.split(".")[-1]
    if path.startswith(".plant.tau_d."):
        return "Scenario.tau_d." + path.split(".")[-1]
    if path.startswith(".reference"):
        return "Scenario.reference" + path[len(".reference") :]
    return _USER_NAMES.get(path, path)


def _checked_params(sc: Scenario, raw: SimParams, gains_cls: type):
    """Every leaf as (3,) or (B, 3), range-checked under its user name; returns
    (params, batch size or None, the name of the field that set it)."""
    named, treedef = _leaves_with_names("", raw)
    leaves, batch, batch_from = [], None, None
    for path, leaf in named:
        name = _user_name(path)
        leaf = channels(leaf, name)
        if leaf.ndim == 2:
            if batch is not None and leaf.shape[0] != batch:
                raise DSUDEInputError(
                    f"{name}: batch size {leaf.shape[0]} differs from {batch_from}'s {batch}; "
                    "all batched fields must share the leading axis"
                )
            batch, batch_from = leaf.shape[0], name
        _check_leaf(name, leaf, sc, gains_cls)
        leaves.append(leaf)
    return jax.tree_util.tree_unflatten(treedef, leaves), batch, batch_from


def _warn_off_grid_switches(sc: Scenario) -> None:
    for t_b in sc.reference.breakpoints():
        if 0.0 < t_b < sc.T and not on_grid(t_b, sc.dt):
            warnings.warn(
                f"Scenario.reference: switch time {t_b:g} s is not a multiple of dt = {sc.dt:g} s; "
                "the step that straddles it is only first-order accurate",
                DtWarning,
                stacklevel=4,
            )


def static_field(sc: Scenario, controller: str, params: SimParams, batch, n_steps: int, slots: int) -> Static:
    """The static configuration of a run: what the step branches on."""
    dt = float(sc.dt)
    # The static flags below read the values as given (numbers, or tracers from the
    # caller's transformation), before the conversion to the scenario's dtype: under
    # an outer jit that conversion is itself traced, and every flag would read
    # "traced" (a jitted loss would then run the noise draws and the sinusoid at zero
    # amplitude, half again the forward's time).
    noisy = [params.noise.Theta, params.noise.omega, params.noise.tau]
    noise = any(is_tracer(x) or bool(np.any(np.asarray(x) != 0)) for x in noisy)
    amp = params.plant.tau_d.amp
    sinusoid = is_tracer(amp) or bool(np.any(np.asarray(amp) != 0))
    return Static(
        controller=controller,
        dt=dt,
        n_steps=n_steps,
        integrator=sc.integrator,
        xi_source=sc.xi_source,
        slots=slots,
        dtype=sc.dtype,
        n_win=(int(round(sc.rms_window[0] / dt)), int(round(sc.rms_window[1] / dt))),
        n_peak=int(math.ceil(sc.peak_after / dt - 1e-9)),
        theta_limit=float(sc.theta_limit),
        state_bound=float(sc.state_bound),
        save_every=int(sc.save_every),
        noise_every=1 if sc.noise_period is None else _steps("Scenario.noise_period", float(sc.noise_period), dt),
        transient=bool(sc.transient),
        noise=noise,
        sinusoid=sinusoid,
        fast_trig=(batch or 1) >= FAST_TRIG_FROM,  # a single airframe counts as a batch of one
    )


def _key(seed, batch: int | None, batch_from: str | None):
    """Scenario.noise_seed as raw key data, (2,) or (B, 2) uint32."""
    name = "Scenario.noise_seed"
    if not is_tracer(seed):
        a = np.asarray(seed)
        if a.dtype == np.uint32 and a.ndim in (1, 2) and a.shape[-1] == 2:
            key = a
        elif a.ndim in (0, 1) and (np.issubdtype(a.dtype, np.integer) or a.dtype == bool):
            if np.any(a < 0) or np.any(a >= 2**32):
                raise DSUDEInputError(f"{name}: integer seeds must lie in [0, 2**32), got {a.min()}..{a.max()}")
            key = seed_key_host(a)
        else:
            raise DSUDEInputError(
                f"{name}: expected an integer, (B,) integers or uint32 key data (2,) / (B, 2), "
                f"got dtype {a.dtype} shape {a.shape}"
            )
    else:
        key = seed if seed.dtype == jnp.uint32 and seed.shape[-1:] == (2,) else seed_key(seed)
    if key.ndim == 2:
        if batch is not None and key.shape[0] != batch:
            raise DSUDEInputError(
                f"{name}: batch size {key.shape[0]} differs from {batch_from}'s {batch}; "
                "all batched fields must share the leading axis"
            )
        batch = key.shape[0]
    return key, batch


def _check_leaf(name: str, leaf, sc: Scenario, gains_cls: type) -> None:
    field = name.split(".")[-1] if name.startswith("gains.") else name
    if name.startswith("gains.") and field in getattr(gains_cls, "MAY_BE_INF", ()):
        check_values(name, leaf, 0.0, False, allow_inf=True)
    elif name.startswith("gains.") and field in getattr(gains_cls, "NONNEGATIVE", ()):
        check_values(name, leaf, 0.0, True)
    elif name.startswith("gains.") or field in (
        "Scenario.J",
        "Scenario.J_nom",
        "Scenario.Ta",
        "Scenario.Ta_nom",
        "Scenario.tau_noise_tc",
    ):
        check_values(name, leaf, 0.0, False)
    elif field in ("Scenario.u_limit", "Scenario.rate_limit"):
        check_values(name, leaf, 0.0, False, allow_inf=True)
    elif field in ("Scenario.Theta_noise", "Scenario.omega_noise", "Scenario.tau_noise"):
        check_values(name, leaf, 0.0, True)
    elif field in ("Scenario.td", "Scenario.td_nom"):
        check_values(name, leaf, 0.0, True, sc.T)
        check_multiple(name, leaf, sc.dt)
    elif field == "Scenario.tau_d.freq":
        check_values(name, leaf, 0.0, True)
    elif field == "Scenario.Theta0":
        check_values(name, leaf, -math.inf, True)
        if not is_tracer(leaf) and np.any(np.abs(np.asarray(leaf)[..., 1]) >= sc.theta_limit):
            raise DSUDEInputError(
                f"Scenario.Theta0: initial pitch must lie inside +-theta_limit = {sc.theta_limit:g} rad"
            )
    else:
        check_values(name, leaf, -math.inf, True)


def _slots(sc: Scenario, params: SimParams) -> int:
    """Ring-buffer length: the largest delay in steps over the batch, rounded up to a power of two."""
    tds = [params.act.td] + ([params.td_nom] if sc.xi_source == "model" else [])
    if any(is_tracer(x) for x in tds):
        if sc.max_delay_steps is None:
            raise DSUDEInputError("Scenario.max_delay_steps: required when td is traced (inside jit/grad)")
        return int(sc.max_delay_steps)
    n_max = max(int(np.max(np.round(np.asarray(x) / sc.dt))) for x in tds)
    if sc.max_delay_steps is not None:
        if not isinstance(sc.max_delay_steps, int) or sc.max_delay_steps < max(n_max, 1):
            raise DSUDEInputError(
                f"Scenario.max_delay_steps: must be an integer >= {max(n_max, 1)} "
                f"(largest td / dt in the batch), got {sc.max_delay_steps!r}"
            )
        return sc.max_delay_steps
    return ring_slots(n_max)


def loop_rate(controller, gains, Ta_nom, Ta) -> np.ndarray | None:
    """The fastest closed-loop rate per sample [1/s], shape (...,) (max over channels): the
    controller's linear error dynamics (``Controller.rates``, docs/model.md section 5)
    with its nominal Ta_nom, and the plant actuator's pole 1 / Ta. ``controller``: a name
    in CONTROLLERS or a Controller. None for a controller without a linear rate analysis."""
    rates = resolve(controller).rates
    if rates is None:
        return None
    rate = rates(type(gains)(*(np.asarray(x) for x in gains)), np.asarray(Ta_nom))
    return np.maximum(rate, 1.0 / np.asarray(Ta)).max(axis=-1)


def stiff_limit(integrator: str, rate) -> np.ndarray:
    """The largest dt that resolves a mode of ``rate`` [1/s] with ``integrator``: the one
    "too stiff for dt" rule (``DT_RATE``); elementwise."""
    return DT_RATE[integrator] / np.asarray(rate)


def batch_loop_rate(params: SimParams, controller: str) -> float | None:
    """``loop_rate`` over the whole batch; None for traced values as well."""
    g, Ta_nom, Ta = params.ctrl.gains, params.ctrl.Ta, params.act.Ta
    if any(is_tracer(x) for x in (*g, Ta_nom, Ta)):
        return None
    rate = loop_rate(controller, g, Ta_nom, Ta)
    return None if rate is None else float(np.max(rate))


def _dt_bound(sc: Scenario, rate: float) -> float:
    return min(float(stiff_limit(sc.integrator, rate)), DT_MAX)


# dt candidates: 1, 2, 2.5, 4, 5, 8 times a power of ten, largest first, up to DT_MAX.
_NICE = sorted((m * 10.0**e for e in range(-6, -2) for m in (1, 2, 2.5, 4, 5, 8)), reverse=True)
_NICE.insert(0, DT_MAX)


def nice_dt(limit: float, must_divide=()) -> float | None:
    """The largest "nice" dt (1, 2, 2.5, 4, 5, 8 x 10^k, at most DT_MAX) at or below ``limit``
    on whose grid every value of ``must_divide`` lies; None if there is none."""
    return next((dt for dt in _NICE if dt <= limit and all(on_grid(x, dt) for x in must_divide)), None)


def recommended_dt(sc: Scenario, gains: DSUDEGains, controller: str = "dsude") -> float:
    """The largest "nice" dt (1, 2, 2.5, 4, 5, 8 x 10^k, at most DT_MAX) that keeps the run accurate.

    The bound is ``DT_RATE[integrator] / |fastest closed-loop mode|`` (eigenvalues
    of the error dynamics, docs/model.md section 5, and the actuator pole 1/Ta),
    taken over the whole batch, then rounded down so that T, td, td_nom, the RMS
    window and the reference's switch times all lie on the grid.
    """
    prep = prepare(sc.replace(dt_check="off", dt=_NICE[-1]), gains, controller)
    rate = batch_loop_rate(prep.params, controller)
    if rate is None and not resolve(controller).has_rates:
        raise DSUDEInputError(
            f"recommended_dt: controller {controller_name(controller)!r} has no linear rate analysis; "
            "choose dt yourself (halve it until the metrics stop changing)"
        )
    if rate is None:
        raise DSUDEInputError("recommended_dt: needs concrete gains and time constants, not traced values")
    bound = _dt_bound(sc, rate)
    must_divide = [sc.T, *sc.rms_window, *sc.reference.breakpoints()]
    for x in (prep.params.act.td, prep.params.td_nom):
        must_divide += [float(v) for v in np.unique(np.asarray(x)) if v > 0]
    dt = nice_dt(bound, must_divide)
    if dt is not None:
        return dt
    raise DSUDEInputError(
        f"recommended_dt: no dt >= {_NICE[-1]:g} s puts td, T and the switch times on one grid "
        f"below the bound {bound:.3g} s"
    )


def _check_dt(sc: Scenario, params: SimParams, controller: str) -> None:
    rate = batch_loop_rate(params, controller)
    if rate is None:
        return
    limit = _dt_bound(sc, rate)
    if sc.dt > limit * (1.0 + 1e-9):
        msg = (
            f"Scenario.dt = {sc.dt:g} s is coarser than {limit:.3g} s, the bound for these gains "
            f"(fastest closed-loop mode {rate:.3g} 1/s); results may be off by more than 0.5%. "
            f"Use dsude_jax.recommended_dt(scenario, gains) or set Scenario.dt_check='off'."
        )
        if sc.dt_check == "raise":
            raise DSUDEInputError(msg)
        warnings.warn(msg, DtWarning, stacklevel=4)
