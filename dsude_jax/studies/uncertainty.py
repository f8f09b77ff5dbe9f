"""Uncertainty models for Monte Carlo runs: small pure samplers, composed into a population.

A sampler draws the uncertain inputs of ONE airframe from a ``jax.random`` key:
``sampler(key, sc) -> {field: value}``, where ``sc`` is the nominal scenario
and ``field`` a ``Scenario`` field (``"tau_d.const"`` etc. for the parts of the
disturbance torque). Values are (3,) per channel. Samplers are frozen
dataclasses: their settings are the documented defaults below, they hold no
state, and ``check()`` validates the settings before anything is traced.

A ``Population`` composes samplers; it gives each component the key
``fold_in(key, crc32(its class name))``, so adding, dropping or reordering
components does not change what the others draw (one sampler of each kind).
The plant gets the sampled values; the controller keeps the nominal J, Ta and
td of ``sc`` and sees only noisy measurements.

Bounds are absolute (an airframe file's relative ranges are resolved into them,
``dsude_jax.airframe``). Where a setting is per axis it takes one number for all
three axes or three numbers (roll, pitch, yaw): a per-axis nominal Ta or torque
limit scaled by a relative range gives three bounds.

Samples are indexed: sample i of a run with seed s uses ``fold_in(key(s), i)``,
so the same seed gives the same samples whatever the chunk size or device
count (``sample_batch``).
"""

from __future__ import annotations

import dataclasses
import functools
import math
import zlib
from typing import Any, ClassVar

import jax
import jax.numpy as jnp
import numpy as np

from ..model.plant import Disturbance
from ..model.references import DEG
from ..sim.scenario import Scenario
from ..validation import DSUDEInputError, channels, on_grid

_TAU_D_PARTS = ("const", "amp", "freq", "phase")
# An airframe file's default torque ranges as angular accelerations [rad/s^2], times the
# airframe's J per axis: on the paper's J (0.1025, 0.0859, 0.115 kg m^2) they come to about the
# paper population's 0.1, 0.05, 0.03 and 0.02 N m.
TORQUE_SCALE = {"tau_d": 1.0, "tau_d_amp": 0.5, "tau_band": 0.3, "d_a": 0.2}


def _axes(v):
    """A setting as given (one number) or as a (3,) array (three numbers); anything else is refused."""
    if isinstance(v, (tuple, list)):
        a = np.asarray(v, np.float64)
        if a.shape != (3,):
            raise DSUDEInputError(f"expected one number or three (roll, pitch, yaw), got {v!r}")
        return a
    return float(v)


def _check_range(owner: str, name: str, lo_hi, low: float = 0.0, low_inclusive: bool = True, high=math.inf):
    try:
        lo, hi = (np.asarray(_axes(v), np.float64) for v in lo_hi)
    except (DSUDEInputError, TypeError, ValueError):
        raise DSUDEInputError(
            f"population.{owner}.{name}: expected numbers (one, or three: roll, pitch, yaw), got {lo_hi!r}"
        ) from None
    ok_lo = lo >= low if low_inclusive else lo > low
    if not np.all(np.isfinite(lo) & np.isfinite(hi) & ok_lo & (lo <= hi) & (hi <= high)):
        bracket = "[" if low_inclusive else "("
        raise DSUDEInputError(
            f"population.{owner}.{name}: need low <= high inside {bracket}{low:g}, {high:g}], got {tuple(lo_hi)!r}"
        )


def _log(v):
    return tuple(math.log(x) for x in v) if isinstance(v, (tuple, list)) else math.log(v)


def _uniform(key, lo, hi, shape=(3,)):
    lo, hi = (jnp.asarray(v) if isinstance(v, (tuple, list)) else v for v in (lo, hi))
    return jax.random.uniform(key, shape, minval=lo, maxval=hi)


def _centred(key, center, magnitude):
    """U(center - magnitude, center + magnitude) per axis; the zero centre draws exactly as
    U(-magnitude, magnitude)."""
    draw = _uniform(key, _neg(magnitude), magnitude)
    return draw if _is_zero(center) else jnp.asarray(center) + draw


def _neg(v):
    return tuple(-x for x in v) if isinstance(v, (tuple, list)) else -v


def _is_zero(v) -> bool:
    return not np.any(np.asarray(v, np.float64))


def _largest(v) -> float:
    return float(np.max(np.asarray(v, np.float64)))


@dataclasses.dataclass(frozen=True)
class Coordinate:
    """One sampled field as coordinates u in [0, 1]: value = lo + u (hi - lo) per axis
    (geometric between lo and hi where ``log``); ``shared``: one u for the three axes."""

    field: str
    lo: tuple
    hi: tuple
    shared: bool = False
    log: bool = False

    @property
    def width(self) -> int:
        return 1 if self.shared else 3


def _three(v) -> tuple:
    return tuple(float(x) for x in np.broadcast_to(np.asarray(v, np.float64), (3,)))


def _span(center, magnitude):
    c, m = np.asarray(_three(center)), np.asarray(_three(magnitude))
    return tuple(c - m), tuple(c + m)


def _limit_default(f, key: str):
    """A limit's default range in an airframe file: +-20 % about a finite nominal limit, else none."""
    return {"relative": [0.8, 1.2]} if f.finite(f.nominal[key]) else False


class Sampler:
    """What a population asks of each sampler, beside its draw (``__call__``) and ``check``:

    - ``support(sc)``: the box it draws from, as (coordinates, fixed fields, td grid or None),
      which the worst-case search searches (``worst.support``);
    - ``corner()``: its part of the worst corner for the linear checks (``Ta``: the largest
      plant lag, ``td``: the largest dead time, ``J_ratio``: J_nominal / J at the lightest
      airframe); nothing by default;
    - ``time_grid()``: the time step its draws lie on (a dead-time grid), which a simulation's dt
      must divide; None by default.

    - ``FILE_KEYS`` and ``from_file``: its entries in an airframe file, their defaults, and the
      sampler they give (``airframe``'s reader asks each sampler in turn).

    A new sampler subclasses it (a frozen dataclass, its settings the defaults) and joins
    ``SAMPLERS``; nothing else switches on its type."""

    # The airframe file's [uncertainty] keys it reads: key -> (the forms the entry accepts, its
    # default as a function of the file's reader ``f``: a table, or False for none).
    FILE_KEYS: ClassVar[dict] = {}

    @classmethod
    def from_file(cls, f) -> Sampler | None:
        """The sampler an airframe file gives (``f``: ``airframe``'s reader of its [uncertainty],
        [sensors] and nominal model: checked reads that name the file and the key); None: off."""
        return None

    def support(self, sc: Scenario) -> tuple[list, dict, tuple | None]:
        raise DSUDEInputError(f"population: the worst-case search has no support for sampler {type(self).__name__!r}")

    def corner(self) -> dict:
        return {}

    def time_grid(self) -> float | None:
        return None


@dataclasses.dataclass(frozen=True)
class Inertia(Sampler):
    """Per-axis inertia J = J_nominal * U(1 - spread, 1 + spread) (default +-20%)."""

    spread: float = 0.2

    def check(self, sc: Scenario) -> None:
        _check_range("Inertia", "spread", (self.spread, self.spread), high=0.99)

    def __call__(self, key, sc: Scenario) -> dict:
        J = jnp.asarray(channels(sc.J, "J"))
        return {"J": J * _uniform(key, 1 - self.spread, 1 + self.spread)}

    def support(self, sc: Scenario):
        J = np.asarray(_three(sc.J))
        return [Coordinate("J", tuple(J * (1 - self.spread)), tuple(J * (1 + self.spread)))], {}, None

    def corner(self) -> dict:
        return {"J_ratio": 1.0 / (1.0 - self.spread)}

    FILE_KEYS: ClassVar[dict] = {"J": ({"relative"}, lambda f: {"relative": [0.8, 1.2]})}

    @classmethod
    def from_file(cls, f):
        if not f.spec("J"):
            return None
        _, lo, hi = f.range("J", per_axis=False)
        if abs((1 - lo) - (hi - 1)) > 1e-9 or not 0 < lo <= 1:
            raise f.error("J.relative", f"must be [1 - s, 1 + s] with 0 <= s < 1, got {[lo, hi]}")
        return cls(spread=f.r12(1 - lo))


@dataclasses.dataclass(frozen=True)
class ActuatorLag(Sampler):
    """Actuator time constant Ta ~ U(low, high) [s] (default 30-70 ms around the nominal 50 ms),
    one value for all three channels unless ``per_channel``. With three bounds per side, one
    uniform draw places every axis at the same point of its own range (a shared lag factor)."""

    low: float | tuple = 0.03
    high: float | tuple = 0.07
    per_channel: bool = False

    def check(self, sc: Scenario) -> None:
        _check_range("ActuatorLag", "(low, high)", (self.low, self.high), low_inclusive=False)

    @property
    def max_Ta(self) -> float:
        return _largest(self.high)

    def __call__(self, key, sc: Scenario) -> dict:
        shape = (3,) if self.per_channel else (1,)
        if isinstance(self.low, tuple) or isinstance(self.high, tuple):
            u = jax.random.uniform(key, shape)
            lo, hi = jnp.asarray(self.low), jnp.asarray(self.high)
            return {"Ta": jnp.broadcast_to(lo + u * (hi - lo), (3,))}
        Ta = _uniform(key, self.low, self.high, shape)
        return {"Ta": jnp.broadcast_to(Ta, (3,))}

    def support(self, sc: Scenario):
        return [Coordinate("Ta", _three(self.low), _three(self.high), shared=not self.per_channel)], {}, None

    def corner(self) -> dict:
        return {"Ta": self.max_Ta}

    FILE_KEYS: ClassVar[dict] = {"Ta": ({"relative", "absolute", "per_channel"}, lambda f: {"relative": [0.6, 1.4]})}

    @classmethod
    def from_file(cls, f):
        s = f.spec("Ta")
        if not s:
            return None
        form, lo, hi = f.range("Ta")
        if form == "relative":
            lo, hi = f.times(f.nominal["Ta"], lo), f.times(f.nominal["Ta"], hi)
        return cls(low=lo, high=hi, per_channel=bool(s.get("per_channel", False)))


@dataclasses.dataclass(frozen=True)
class DeadTime(Sampler):
    """Dead time td uniform on the grid {low, low + step, ..., high} [s] (default 20-60 ms
    in 5 ms steps; td must be a multiple of every dt it runs at), one value for all channels."""

    low: float = 0.02
    high: float = 0.06
    step: float = 0.005

    def check(self, sc: Scenario) -> None:
        _check_range("DeadTime", "(low, high)", (self.low, self.high), high=sc.T)
        _check_range("DeadTime", "step", (self.step, self.step), low_inclusive=False)
        for name, v in (("low", self.low), ("high", self.high)):
            if abs(v / self.step - round(v / self.step)) > 1e-6:
                raise DSUDEInputError(f"population.DeadTime.{name}: must be a multiple of step = {self.step:g} s")

    @property
    def max_td(self) -> float:
        return self.high

    def __call__(self, key, sc: Scenario) -> dict:
        n_lo, n_hi = round(self.low / self.step), round(self.high / self.step)
        n = jax.random.randint(key, (1,), n_lo, n_hi + 1)
        return {"td": jnp.broadcast_to(n * self.step, (3,))}

    def support(self, sc: Scenario):
        n_lo, n_hi = round(self.low / self.step), round(self.high / self.step)
        return [], {}, tuple(round(n * self.step, 9) for n in range(n_lo, n_hi + 1))

    def corner(self) -> dict:
        return {"td": self.max_td}

    def time_grid(self) -> float:
        return self.step

    FILE_KEYS: ClassVar[dict] = {
        "td": ({"offset", "absolute", "step"}, lambda f: {"offset": [-0.02, 0.02], "step": 0.005})
    }

    @classmethod
    def from_file(cls, f):
        s = f.spec("td")
        if not s:
            return None
        step = f.number("td.step", s.get("step", cls.step), 0.0, False)
        form, lo, hi = f.range("td", per_axis=False)
        td = f.nominal["td"]
        if form == "offset":
            lo, hi = max(0.0, f.r12(td + lo)), f.r12(td + hi)
        if not on_grid(td, step):
            raise DSUDEInputError(
                f"{f.where}: airframe.td = {td:g} s must be a multiple of uncertainty.td.step = {step:g} s "
                "(the dead-time grid); round td or give a finer step"
            )
        lo, hi = f.r12(step * math.ceil(lo / step - 1e-9)), f.r12(step * math.floor(hi / step + 1e-9))
        return cls(low=lo, high=hi, step=step)


@dataclasses.dataclass(frozen=True)
class ConstantTorque(Sampler):
    """Constant external torque tau_d.const ~ U(center - magnitude, center + magnitude) per axis
    [N m] (default 0 +- 0.1, twice the paper's largest component)."""

    magnitude: float | tuple = 0.1
    center: float | tuple = 0.0

    def check(self, sc: Scenario) -> None:
        _check_range("ConstantTorque", "magnitude", (self.magnitude, self.magnitude))
        _check_range("ConstantTorque", "center", (self.center, self.center), low=-math.inf)

    def __call__(self, key, sc: Scenario) -> dict:
        return {"tau_d.const": _centred(key, self.center, self.magnitude)}

    def support(self, sc: Scenario):
        return [Coordinate("tau_d.const", *_span(self.center, self.magnitude))], {}, None

    FILE_KEYS: ClassVar[dict] = {
        "tau_d": ({"offset", "absolute"}, lambda f: {"offset": f.pm(f.scaled(TORQUE_SCALE["tau_d"]))})
    }

    @classmethod
    def from_file(cls, f):
        return f.centred(cls, "tau_d", f.nominal["tau_d"].const) if f.spec("tau_d") else None


@dataclasses.dataclass(frozen=True)
class SinusoidalTorque(Sampler):
    """tau_d.amp ~ U(amp) [N m], freq log-uniform in ``freq`` [Hz], phase ~ U(0, 2 pi), per axis
    (default amplitude 0-0.05 N m, 0.1-2 Hz; each bound one number or three)."""

    amp: tuple = (0.0, 0.05)
    freq: tuple = (0.1, 2.0)

    def check(self, sc: Scenario) -> None:
        _check_range("SinusoidalTorque", "amp", self.amp)
        _check_range("SinusoidalTorque", "freq", self.freq, low_inclusive=False)

    def __call__(self, key, sc: Scenario) -> dict:
        ka, kf, kp = jax.random.split(key, 3)
        log_f = _uniform(kf, *(_log(f) for f in self.freq))
        return {
            "tau_d.amp": _uniform(ka, *self.amp),
            "tau_d.freq": jnp.exp(log_f),
            "tau_d.phase": _uniform(kp, 0.0, 2 * math.pi),
        }

    def support(self, sc: Scenario):
        amp, freq = self.amp, self.freq
        return (
            [
                Coordinate("tau_d.amp", _three(amp[0]), _three(amp[1])),
                Coordinate("tau_d.freq", _three(freq[0]), _three(freq[1]), log=True),
                Coordinate("tau_d.phase", _three(0.0), _three(2 * math.pi)),
            ],
            {},
            None,
        )

    FILE_KEYS: ClassVar[dict] = {
        "tau_d_amp": (
            {"relative", "absolute"},
            lambda f: {"relative": [0.5, 1.5]} if f.has_sine else {"absolute": [0.0, list(f.scaled(0.5))]},
        ),
        "tau_d_freq": (
            {"relative", "absolute"},
            lambda f: {"relative": [0.8, 1.25]} if f.has_sine else {"absolute": [0.1, 2.0]},
        ),
    }

    @classmethod
    def from_file(cls, f):
        if not f.spec("tau_d_amp"):
            return None
        tau_d = f.nominal["tau_d"]
        form, *amp = f.range("tau_d_amp")
        if form == "relative":
            amp = [f.times(tau_d.amp, a) for a in amp]
        form, *freq = f.range("tau_d_freq", spec=f.spec("tau_d_freq") or {"absolute": [0.1, 2.0]})
        if form == "relative":
            freq = [f.times(tau_d.freq, x) for x in freq]
        if np.any(np.asarray(freq[0]) <= 0):
            raise f.error("tau_d_freq", f"frequencies must be > 0 [Hz], got {list(freq)}")
        return cls(amp=tuple(amp), freq=tuple(freq))


@dataclasses.dataclass(frozen=True)
class BandLimitedTorque(Sampler):
    """Ornstein-Uhlenbeck disturbance torque (see ``noise``): stationary std ~ U(std) per axis [N m]
    (each bound one number or three), correlation time tc [s] (default 0-0.03 N m, tc = 0.1 s:
    flat up to 1.6 Hz)."""

    std: tuple = (0.0, 0.03)
    tc: float = 0.1

    def check(self, sc: Scenario) -> None:
        _check_range("BandLimitedTorque", "std", self.std)
        _check_range("BandLimitedTorque", "tc", (self.tc, self.tc), low_inclusive=False)

    def __call__(self, key, sc: Scenario) -> dict:
        return {"tau_noise": _uniform(key, *self.std), "tau_noise_tc": jnp.full((3,), self.tc)}

    def support(self, sc: Scenario):
        return (
            [Coordinate("tau_noise", _three(self.std[0]), _three(self.std[1]))],
            {"tau_noise_tc": _three(self.tc)},
            None,
        )

    FILE_KEYS: ClassVar[dict] = {
        "tau_band": (
            {"absolute", "tc"},
            lambda f: {"absolute": [0.0, list(f.scaled(TORQUE_SCALE["tau_band"]))], "tc": 0.1},
        )
    }

    @classmethod
    def from_file(cls, f):
        s = f.spec("tau_band")
        if not s:
            return None
        _, *std = f.range("tau_band")
        return cls(std=tuple(std), tc=f.number("tau_band.tc", s.get("tc", cls.tc), 0, False))


@dataclasses.dataclass(frozen=True)
class ActuatorBias(Sampler):
    """Actuator disturbance d_a ~ U(center - magnitude, center + magnitude) per axis [N m]
    (default 0 +- 0.02)."""

    magnitude: float | tuple = 0.02
    center: float | tuple = 0.0

    def check(self, sc: Scenario) -> None:
        _check_range("ActuatorBias", "magnitude", (self.magnitude, self.magnitude))
        _check_range("ActuatorBias", "center", (self.center, self.center), low=-math.inf)

    def __call__(self, key, sc: Scenario) -> dict:
        return {"d_a": _centred(key, self.center, self.magnitude)}

    def support(self, sc: Scenario):
        return [Coordinate("d_a", *_span(self.center, self.magnitude))], {}, None

    FILE_KEYS: ClassVar[dict] = {
        "d_a": ({"offset", "absolute"}, lambda f: {"offset": f.pm(f.scaled(TORQUE_SCALE["d_a"]))})
    }

    @classmethod
    def from_file(cls, f):
        return f.centred(cls, "d_a", f.nominal["d_a"]) if f.spec("d_a") else None


@dataclasses.dataclass(frozen=True)
class SensorNoise(Sampler):
    """White measurement noise, std per sample: angles [rad] (default 0.1 deg), rates [rad/s]
    (default 0.5 deg/s). Fixed levels; the draws come from each sample's noise key."""

    Theta: float = 0.1 * DEG
    omega: float = 0.5 * DEG

    def check(self, sc: Scenario) -> None:
        _check_range("SensorNoise", "Theta", (self.Theta, self.Theta))
        _check_range("SensorNoise", "omega", (self.omega, self.omega))

    def __call__(self, key, sc: Scenario) -> dict:
        return {"Theta_noise": jnp.full((3,), self.Theta), "omega_noise": jnp.full((3,), self.omega)}

    def support(self, sc: Scenario):
        return [], {"Theta_noise": _three(self.Theta), "omega_noise": _three(self.omega)}, None

    @classmethod
    def from_file(cls, f):  # the file's [sensors] levels
        Theta, omega = f.sensors["Theta_std_deg"], f.sensors["omega_std_deg_s"]
        return cls(Theta=Theta * DEG, omega=omega * DEG) if Theta or omega else None


@dataclasses.dataclass(frozen=True)
class InitialState(Sampler):
    """Initial attitude ~ U(-Theta, Theta) [rad] and rates ~ U(-omega, omega) [rad/s] per axis
    (default 5 deg, 10 deg/s)."""

    Theta: float = 5 * DEG
    omega: float = 10 * DEG

    def check(self, sc: Scenario) -> None:
        _check_range("InitialState", "Theta", (self.Theta, self.Theta), high=sc.theta_limit)
        _check_range("InitialState", "omega", (self.omega, self.omega))

    def __call__(self, key, sc: Scenario) -> dict:
        k1, k2 = jax.random.split(key)
        return {"Theta0": _uniform(k1, -self.Theta, self.Theta), "omega0": _uniform(k2, -self.omega, self.omega)}

    def support(self, sc: Scenario):
        return [Coordinate("Theta0", *_span(0.0, self.Theta)), Coordinate("omega0", *_span(0.0, self.omega))], {}, None

    FILE_KEYS: ClassVar[dict] = {
        "initial": ({"Theta_deg", "omega_deg_s"}, lambda f: {"Theta_deg": 5.0, "omega_deg_s": 10.0})
    }

    @classmethod
    def from_file(cls, f):
        s = f.spec("initial")
        if not s:
            return None
        return cls(
            Theta=f.number("initial.Theta_deg", s.get("Theta_deg", 5.0), 0.0) * DEG,
            omega=f.number("initial.omega_deg_s", s.get("omega_deg_s", 10.0), 0.0) * DEG,
        )


class _Limit(Sampler):
    """An actuator limit per axis ~ U(low, high): its Scenario field and its airframe file's
    [uncertainty] key are both ``FIELD``; the file's default is +-20 % about a finite nominal
    limit (none for an infinite one)."""

    FIELD: ClassVar[str]

    def __init_subclass__(cls, **kw):
        super().__init_subclass__(**kw)
        cls.FILE_KEYS = {cls.FIELD: ({"relative", "absolute"}, lambda f, k=cls.FIELD: _limit_default(f, k))}

    def check(self, sc: Scenario) -> None:
        _check_range(type(self).__name__, "(low, high)", (self.low, self.high), low_inclusive=False)

    def __call__(self, key, sc: Scenario) -> dict:
        return {self.FIELD: _uniform(key, self.low, self.high)}

    def support(self, sc: Scenario):
        return [Coordinate(self.FIELD, _three(self.low), _three(self.high))], {}, None

    @classmethod
    def from_file(cls, f):
        return f.limits(cls, cls.FIELD)


@dataclasses.dataclass(frozen=True)
class TorqueLimit(_Limit):
    """Actuator saturation |u_a| <= u_limit, u_limit ~ U(low, high) [N m], per axis (default 2-4 N m:
    the paper's yaw command peaks at 15.7 N m at the 8 s switch, roll and pitch stay under 1)."""

    FIELD: ClassVar[str] = "u_limit"
    low: float | tuple = 2.0
    high: float | tuple = 4.0


@dataclasses.dataclass(frozen=True)
class RateLimit(_Limit):
    """Actuator slew limit |tau_dot| <= rate_limit ~ U(low, high) [N m/s], per axis (default 50-200)."""

    FIELD: ClassVar[str] = "rate_limit"
    low: float | tuple = 50.0
    high: float | tuple = 200.0


SAMPLERS = {
    cls.__name__: cls
    for cls in (
        Inertia,
        ActuatorLag,
        DeadTime,
        ConstantTorque,
        SinusoidalTorque,
        BandLimitedTorque,
        ActuatorBias,
        SensorNoise,
        InitialState,
        TorqueLimit,
        RateLimit,
    )
}


@dataclasses.dataclass(frozen=True)
class Population:
    """Samplers composed: each draws its own fields from its own key stream; no field twice."""

    components: tuple = ()

    def check(self, sc: Scenario) -> None:
        seen: dict[str, str] = {}
        key = jax.random.key(0)
        for c in self.components:
            name = type(c).__name__
            if not callable(c) or not hasattr(c, "check"):
                raise DSUDEInputError(f"population: {c!r} is not a sampler (see dsude_jax.uncertainty.SAMPLERS)")
            c.check(sc)
            for field in jax.eval_shape(lambda k, c=c: c(k, sc), key):
                if field in seen:
                    raise DSUDEInputError(f"population: {name} and {seen[field]} both sample {field}")
                seen[field] = name

    def __call__(self, key, sc: Scenario) -> dict:
        out = {}
        for c in self.components:
            out.update(c(jax.random.fold_in(key, _stream(type(c).__name__)), sc))
        return out

    @property
    def max_td(self) -> float:
        return max([c.corner().get("td", 0.0) for c in self.components if isinstance(c, Sampler)], default=0.0)

    def corner(self) -> dict:
        """The components' worst corner for the linear checks (``Sampler.corner``), merged."""
        out = {}
        for c in self.components:
            if isinstance(c, Sampler):
                out.update(c.corner())
        return out

    def time_grids(self) -> list[float]:
        """The time steps the components' draws lie on (``Sampler.time_grid``)."""
        return [g for c in self.components if isinstance(c, Sampler) and (g := c.time_grid()) is not None]

    def describe(self) -> list[dict]:
        return [{"sampler": type(c).__name__, **dataclasses.asdict(c)} for c in self.components]


def _stream(name: str) -> int:
    """A sampler's key stream, from its name (not its position): adding, dropping or reordering
    components leaves every other component's draws unchanged."""
    return zlib.crc32(name.encode()) & 0x7FFFFFFF


def default_population() -> Population:
    """Every uncertainty model at its documented default (docs/montecarlo.md's robustness population)."""
    return Population(tuple(cls() for cls in SAMPLERS.values()))


def population_from_config(cfg: dict[str, Any], base: Population | None = None) -> Population:
    """``{"Inertia": {"spread": 0.3}, "TorqueLimit": false, ...}``: ``base`` (default: the default
    population) with components changed (a table of settings, over the component's own) or
    removed (false); a sampler ``base`` lacks starts from its defaults. Unknown names are refused."""
    base = default_population() if base is None else base
    comps = {type(c).__name__: c for c in base.components}
    for name, value in cfg.items():
        if name not in SAMPLERS:
            raise DSUDEInputError(f"population: unknown sampler {name!r}; choose from {sorted(SAMPLERS)}")
        if value is False:
            comps.pop(name, None)
        elif value is True:
            comps.setdefault(name, SAMPLERS[name]())
        elif isinstance(value, dict):
            fields = {f.name for f in dataclasses.fields(SAMPLERS[name])}
            bad = set(value) - fields
            if bad:
                raise DSUDEInputError(f"population.{name}: unknown setting(s) {sorted(bad)}; allowed {sorted(fields)}")
            comps[name] = dataclasses.replace(comps.get(name, SAMPLERS[name]()), **_frozen(value))
        else:
            raise DSUDEInputError(f"population.{name}: expected a table of settings or false, got {value!r}")
    return Population(tuple(comps.values()))


def _frozen(value: dict) -> dict:
    """Settings from a config file made hashable: lists (of lists) become tuples."""
    freeze = lambda v: tuple(freeze(x) for x in v) if isinstance(v, (list, tuple)) else v  # noqa: E731
    return {k: freeze(v) for k, v in value.items()}


def sample_keys(seed: int, index: np.ndarray):
    """Per-sample keys ``fold_in(key(seed), i)`` for global sample indices i."""
    base = jax.random.key(seed, impl="threefry2x32")  # noise keys are Threefry key data
    return jax.vmap(lambda i: jax.random.fold_in(base, i))(jnp.asarray(index, jnp.uint32))


@functools.partial(jax.jit, static_argnames=("pop", "sc"))
def _draw(pop: Population, sc: Scenario, keys):
    def one(k):
        k_params, k_noise = jax.random.split(k)
        return pop(k_params, sc), jax.random.key_data(k_noise)

    return jax.vmap(one)(keys)


# The sampler's program is costly to compile next to what it computes (every draw inlines
# its own Threefry rounds), so batches are padded to a few sizes: one program serves the tune
# job's members, its Monte Carlo check and its worst-case search alike. A sample's draw
# depends on its key alone, so the padding changes no value.
DRAW_MIN_BATCH = 64


def _draw_batch(n: int) -> int:
    """The padded batch for n draws: DRAW_MIN_BATCH, or the power of two at or above n."""
    return max(DRAW_MIN_BATCH, 1 << max(n - 1, 0).bit_length())


def sample_batch(pop: Population, sc: Scenario, seed: int, index: np.ndarray) -> tuple[dict, np.ndarray]:
    """Draws for global sample indices ``index``: ({field: (n, 3) float64}, noise key data (n, 2))."""
    index = np.asarray(index).reshape(-1)
    n = index.shape[0]
    padded = np.concatenate([index, np.zeros(_draw_batch(n) - n, index.dtype)])
    # this process's own CPU device: under jax.distributed, jax.devices()[0] may be another's
    with jax.default_device(jax.local_devices(backend="cpu")[0]):
        draws, noise = _draw(pop, _hashable(sc), sample_keys(seed, padded))
    out = {k: np.asarray(v, np.float64)[:n] for k, v in draws.items()}
    if "td" in out:  # float32 draws: put them back on the grid exactly
        out["td"] = np.round(out["td"], 9)
    return out, np.asarray(noise)[:n]


def _hashable(sc: Scenario) -> Scenario:
    """Samplers read only the nominal J and static fields; a jit static argument must hash."""
    J = tuple(float(x) for x in np.broadcast_to(np.asarray(sc.J, np.float64), (3,)))
    return Scenario(J=J, dt=sc.dt, T=sc.T, theta_limit=sc.theta_limit)


def apply(sc: Scenario, draws: dict, noise_key: np.ndarray) -> Scenario:
    """The batch of airframes: the plant takes the draws, the controller keeps ``sc``'s nominal model."""
    tau_d = sc.disturbance()
    n = noise_key.shape[0]
    parts = {p: draws.get(f"tau_d.{p}", np.broadcast_to(channels(getattr(tau_d, p), p), (n, 3))) for p in _TAU_D_PARTS}
    fields = {k: v for k, v in draws.items() if not k.startswith("tau_d.")}
    J_nom, Ta_nom, td_nom = sc.nominal()
    return sc.replace(
        J_nom=J_nom,
        Ta_nom=Ta_nom,
        td_nom=td_nom,
        tau_d=Disturbance(**parts),
        noise_seed=noise_key,
        **fields,
    )
