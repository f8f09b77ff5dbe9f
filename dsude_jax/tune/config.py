"""The tune job's configuration: ``TuneConfig`` ([scenario], [population], [tuning]) and its presets.

The [tuning] table is ``Tuning``, a frozen dataclass: each field carries its type, its default
and the check of its values, so that a configuration file, ``--set`` and a script calling
``dsude_jax.tune.run`` meet the same rules with the same one-line messages
(``TuneConfig.from_dict``). Fields that set a field of the library's classes
(``studies.tuning``: LossWeights, Tuner, Constraint55, HybridSearch) take that field's default
(``FIELDS``), so that the classes stay the one source of them.
"""

from __future__ import annotations

import dataclasses
import json
import math

from ..studies import tuning as tu
from ..validation import DSUDEInputError

# tuning.* keys that set a field of the library's classes: key -> (class name, field).
FIELDS = {
    "rms_weights": ("LossWeights", "channels"),
    "overshoot_weight": ("LossWeights", "overshoot"),
    "peak_weight": ("LossWeights", "peak"),
    "iae_weight": ("LossWeights", "iae"),
    "effort_weight": ("LossWeights", "effort"),
    "rate_weight": ("LossWeights", "rate"),
    "damping_weight": ("LossWeights", "damping"),
    "damping_floor": ("LossWeights", "damping_floor"),
    "corner_floor": ("LossWeights", "corner_floor"),
    "slow_weight": ("LossWeights", "slow"),
    "slow_floor": ("LossWeights", "slow_floor"),
    "steps": ("Tuner", "steps"),
    "learning_rate": ("Tuner", "learning_rate"),
    "optimizer": ("Tuner", "optimizer"),
    "schedule": ("Tuner", "schedule"),
    "clip": ("Tuner", "clip"),
    "controller": ("Tuner", "controller"),
    "risk": ("Tuner", "risk"),
    "nominal_weight": ("Tuner", "nominal_weight"),
    "alpha_max": ("Tuner", "alpha_max"),
    "damping_min": ("Tuner", "damping_min"),
    "corner_damping_min": ("Tuner", "corner_damping_min"),
    "delay_factor": ("Tuner", "delay_factor"),
    "margin": ("Constraint55", "margin"),
    "sample_steps": ("HybridSearch", "sample_steps"),
    "starts": ("HybridSearch", "keep"),
    "popsize": ("HybridSearch", "popsize"),
    "sigma": ("HybridSearch", "sigma"),
    "seed": ("HybridSearch", "seed"),
}
SCENARIO_KEYS = {"Ta", "td", "dt", "T", "J", "tau_d", "integrator", "rms_window", "peak_after"}


def field_default(cls_name: str, field: str):
    """The default of ``studies.tuning.<cls_name>.<field>`` (a list where it is a tuple, as TOML has it)."""
    cls = getattr(tu, cls_name)
    if dataclasses.is_dataclass(cls):
        v = next(f.default for f in dataclasses.fields(cls) if f.name == field)
    else:
        v = cls._field_defaults[field]
    return list(v) if isinstance(v, tuple) else v


def _number(v) -> bool:
    return isinstance(v, (int, float)) and not isinstance(v, bool)


# The checks: value -> None, or the message's tail (what is allowed, and the value).
def integer(lo: int):
    def check(v):
        ok = isinstance(v, int) and not isinstance(v, bool) and v >= lo
        return None if ok else f"must be an integer >= {lo}, got {v!r}"

    return check


def finite(v):
    return None if _number(v) and 0 <= v < math.inf else f"must be a finite number >= 0, got {v!r}"


def negative(v):
    return None if _number(v) and v < 0 else f"must be a number < 0 [1/s], got {v!r}"


def positive_or_none(v):
    return None if v is None or (_number(v) and v > 0) else f"must be a number > 0 [s], got {v!r}"


def nonnegative_or_none(v):
    return None if v is None or (_number(v) and v >= 0) else f"must be a number >= 0 [s], got {v!r}"


def one_of(*choices):
    return lambda v: None if v in choices else f"unknown {v!r}; choose {', '.join(choices[:-1])} or {choices[-1]}"


def unit_range(lo_open: bool, hi_open: bool, what: str = ""):
    lo, hi = "(" if lo_open else "[", ")" if hi_open else "]"

    def check(v):
        ok = _number(v) and (0 < v if lo_open else 0 <= v) and (v < 1 if hi_open else v <= 1)
        return None if ok else f"allowed range {lo}0, 1{hi}{what}, got {v!r}"

    return check


def weights3(v):
    ok = isinstance(v, (list, tuple)) and len(v) == 3 and all(_number(x) and x >= 0 for x in v)
    return None if ok else f"must be 3 numbers >= 0 (roll, pitch, yaw), got {v!r}"


def anything(v):
    return None


def _setting(check, default=dataclasses.MISSING, lib: str | None = None):
    """A [tuning] field: its check, and its default (``lib``: the library class's, by ``FIELDS``)."""
    if lib is not None:
        default = field_default(*FIELDS[lib])
    if isinstance(default, list):
        return dataclasses.field(default_factory=lambda d=tuple(default): list(d), metadata={"check": check})
    return dataclasses.field(default=default, metadata={"check": check})


@dataclasses.dataclass(frozen=True)
class Tuning:
    """The [tuning] table: the search, its loss, the report's checks and the robust loop."""

    method: str = _setting(one_of(*tu.METHODS), "hybrid")
    rms_weights: list = _setting(weights3, lib="rms_weights")
    overshoot_weight: float = _setting(finite, lib="overshoot_weight")
    peak_weight: float = _setting(finite, lib="peak_weight")
    iae_weight: float = _setting(finite, lib="iae_weight")
    effort_weight: float = _setting(finite, lib="effort_weight")
    rate_weight: float = _setting(finite, lib="rate_weight")
    damping_weight: float = _setting(finite, lib="damping_weight")
    damping_floor: float = _setting(finite, lib="damping_floor")
    corner_floor: float = _setting(finite, lib="corner_floor")
    slow_weight: float = _setting(finite, lib="slow_weight")
    slow_floor: float = _setting(negative, lib="slow_floor")
    steps: int = _setting(integer(1), lib="steps")
    learning_rate: float = _setting(finite, lib="learning_rate")
    optimizer: str = _setting(one_of(*tu.OPTIMIZERS), lib="optimizer")
    schedule: str = _setting(one_of("constant", "cosine"), lib="schedule")
    clip: float = _setting(finite, lib="clip")
    controller: str = _setting(anything, lib="controller")  # the Tuner names the choices
    risk: str = _setting(one_of("mean", "cvar"), lib="risk")
    nominal_weight: float = _setting(finite, lib="nominal_weight")
    alpha_max: float = _setting(negative, lib="alpha_max")
    damping_min: float = _setting(finite, lib="damping_min")
    corner_damping_min: float = _setting(finite, lib="corner_damping_min")
    delay_factor: float = _setting(finite, lib="delay_factor")
    margin: float = _setting(unit_range(False, True), lib="margin")
    sample_steps: int = _setting(integer(0), lib="sample_steps")
    starts: int = _setting(integer(1), lib="starts")
    popsize: int = _setting(integer(2), lib="popsize")
    sigma: float = _setting(finite, lib="sigma")
    seed: int = _setting(integer(0), lib="seed")
    dt: float | None = _setting(positive_or_none, 5e-3)  # the tuning runs' dt [s]
    horizon: float | None = _setting(positive_or_none, None)  # [s]; None: the end of the RMS window
    population: int = _setting(integer(0), 31)  # members drawn from the population besides the nominal
    population_seed: int = _setting(integer(0), 1)
    switch_at: float | None = _setting(nonnegative_or_none, None)  # [s]; None: the airframe's manoeuvre's
    peak_cap_factor: float = _setting(finite, 0.0)
    nominal_rms_cap_factor: float = _setting(finite, 0.9)
    check_n: int = _setting(integer(0), 10000)  # the Monte Carlo check's airframes
    check_seed: int = _setting(integer(0), 0)
    check_peak_limit_deg: float = _setting(finite, 20.0)
    # the report's worst-case search per gain set (studies.worst.combined_search), in simulations
    worst_sims: int = _setting(integer(0), 4096)
    worst_batch: int = _setting(integer(2), 64)
    worst_starts: int = _setting(integer(1), 16)
    # the robust loop: rounds of falsify (a combined search of falsify_sims), add the airframes
    # above the aim (adversarial_margin less adversarial_buffer) as adversarial members, hinged
    # there, adversarial_steps steps; at most adversarial_rounds rounds: room for seven that tune
    # and the clean_searches that confirm the last
    adversarial_rounds: int = _setting(integer(0), 10)
    adversarial_members: int = _setting(integer(1), 8)
    adversarial_sample_steps: int = _setting(integer(0), 0)
    adversarial_steps: int = _setting(integer(1), 60)
    adversarial_margin: float = _setting(unit_range(True, False, " (closeness to failing)"), 0.75)
    adversarial_buffer: float = _setting(finite, 0.1)
    adversarial_weight: float = _setting(finite, 20.0)
    falsify_sims: int = _setting(integer(1), 4096)
    # the loop ends after this many rounds in a row whose searches (each its own seed) find nothing
    # above the aim: one seed's miss is not a verdict (docs/tuning.md, "When the loop stops")
    clean_searches: int = _setting(integer(1), 3)

    def check(self) -> None:
        """Raise DSUDEInputError naming the first field whose value is not allowed."""
        for f in dataclasses.fields(self):
            v = getattr(self, f.name)
            why = f.metadata["check"](v)
            if why:
                raise DSUDEInputError(f"tuning.{f.name}: {why}")
        if not self.adversarial_buffer < self.adversarial_margin:
            raise DSUDEInputError(
                f"tuning.adversarial_buffer: must be below tuning.adversarial_margin = {self.adversarial_margin:g}, "
                f"got {self.adversarial_buffer!r}"
            )
        for name in ("worst_sims", "falsify_sims"):
            v = getattr(self, name)
            if 0 < v < self.worst_batch:
                raise DSUDEInputError(
                    f"tuning.{name}: 0 or at least tuning.worst_batch = {self.worst_batch} simulations, got {v}"
                )

    @property
    def aim(self) -> float:
        """The closeness the robust loop works to: the report's margin less a buffer, so that a search
        of other seeds than the loop's (the report's) still finds every airframe inside the margin."""
        return float(self.adversarial_margin) - float(self.adversarial_buffer)

    @property
    def robust(self) -> bool:
        """Whether the job runs the robust loop (it needs a population and a search budget)."""
        return self.adversarial_rounds > 0 and self.population > 0 and self.falsify_sims > 0

    def by_class(self, cls_name: str) -> dict:
        """The fields that set ``cls_name``'s (``FIELDS``), by that class's field names."""
        return {f: getattr(self, key) for key, (c, f) in FIELDS.items() if c == cls_name}


@dataclasses.dataclass(frozen=True)
class TuneConfig:
    """A tune job's configuration: [scenario] (simulation settings and the nominal model's
    J, Ta, td, tau_d over the airframe's), [population] (samplers over the airframe's own,
    ``uncertainty.population_from_config``) and [tuning] (``Tuning``)."""

    scenario: dict = dataclasses.field(default_factory=dict)
    population: dict = dataclasses.field(default_factory=dict)
    tuning: Tuning = dataclasses.field(default_factory=Tuning)

    @classmethod
    def from_dict(cls, cfg: dict) -> TuneConfig:
        """A checked configuration from its tables (TOML's shape); DSUDEInputError names the first
        bad key and what it allows."""
        cfg = json.loads(json.dumps(cfg))  # a copy: nothing the caller holds is kept
        unknown = set(cfg) - {"scenario", "population", "tuning"}
        if unknown:
            raise DSUDEInputError(f"unknown section(s) {sorted(unknown)}; allowed scenario, population, tuning")
        scenario, population, tuning = cfg.get("scenario", {}), cfg.get("population", {}), cfg.get("tuning", {})
        _known("scenario", scenario, SCENARIO_KEYS)
        _known("tuning", tuning, [f.name for f in dataclasses.fields(Tuning)])
        t = Tuning(**tuning)
        t.check()
        if not isinstance(population, dict):
            raise DSUDEInputError("[population]: expected a table of samplers")
        return cls(scenario, population, t)

    @classmethod
    def preset(cls, name: str = "paper", scenario: dict | None = None, **tuning) -> TuneConfig:
        """A preset (``PRESETS``) with [scenario] keys and [tuning] fields changed."""
        if name not in PRESETS:
            raise DSUDEInputError(f"preset: unknown {name!r}; choose {' or '.join(sorted(PRESETS))}")
        cfg = PRESETS[name]
        scenario = {**cfg["scenario"], **(scenario or {})}
        return cls.from_dict({**cfg, "scenario": scenario, "tuning": {**cfg["tuning"], **tuning}})

    def replace(self, **tuning) -> TuneConfig:
        """This configuration with [tuning] fields changed (checked)."""
        t = dataclasses.replace(self.tuning, **tuning)
        t.check()
        return dataclasses.replace(self, tuning=t)

    def to_dict(self) -> dict:
        """The tables as TOML has them (plain data)."""
        t = dataclasses.asdict(self.tuning)
        return dict(scenario=dict(self.scenario), population=dict(self.population), tuning=t)


def _known(section: str, table, allowed) -> None:
    if not isinstance(table, dict):
        raise DSUDEInputError(f"[{section}]: expected a table")
    unknown = set(table) - set(allowed)
    if unknown:
        raise DSUDEInputError(f"[{section}]: unknown key(s) {sorted(unknown)}; allowed {sorted(allowed)}")


TUNING = dataclasses.asdict(Tuning())  # the [tuning] defaults as plain data
PRESETS = {
    # The fleet: nominal airframe + 31 of the default population, tuned at 5 ms (the
    # population's sensor period), reported at the paper's 1 ms.
    "paper": {"scenario": {"dt": 1e-3}, "population": {}, "tuning": dict(TUNING)},
    # The nominal airframe alone, at 1 ms (the paper's single-airframe problem).
    "nominal": {"scenario": {"dt": 1e-3}, "population": {}, "tuning": dict(TUNING, population=0, dt=1e-3)},
}
