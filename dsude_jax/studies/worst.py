"""The worst airframe of a population, found by search: falsification with gradients.

Random sampling (``montecarlo``) says how often a gain set fails; it says nothing
about the part of the population's support it did not draw. This module searches
the support for the airframe closest to failing, as falsification tools for
Simulink models do (Breach, S-TaLiRo), with the simulator's gradients:

- ``support(pop, sc)``: the population's support as a box. Every continuous field a
  sampler draws becomes coordinates u in [0, 1] (one per axis, or one for the three
  where the sampler draws one value for all of them, as ``ActuatorLag`` does);
  ``SinusoidalTorque``'s frequency is log-spaced as the sampler draws it; the dead
  time is the ``DeadTime`` sampler's grid. Fields a sampler fixes (noise levels,
  the band-limited torque's correlation time) stay fixed.
- the objective: how close a run is to failing, ``closeness``: with ``measure="peak"``
  the peak |error| after ``peak_after`` over the failure limit (the Monte Carlo
  run's ``peak_limit_deg``), with ``"rms"`` the RMS over ``rms_window`` over a
  limit the user names; channels combined by a log-sum-exp (temperature ``TEMP``),
  so that the gradient shares between channels close to each other (the peak
  over time enters by its subgradient, the step where it is reached); a run that
  diverges or leaves the domain scores ``FAILED_SCORE``. A value above 1 fails,
  and a start that has failed stops there.
- ``gradient_search``: many starts in one batch (drawn from the population, each with
  its own noise seed, held), Adam ascent on u projected back into the box, and
  after every gradient step a move of td to the neighbouring grid point where that
  scores higher (two forward runs per start).
- ``random_search`` and ``cma_search``: the baselines at equal wall time (plain
  sampling, as the Monte Carlo check does; CMA-ES on the same box, td rounded to
  its grid), for ``benchmarks/worst_case.py``.

Every search returns a ``Found``: every airframe it simulated with its score, the
simulations counted (forward and gradient apart), and the first failure's count.
"""

from __future__ import annotations

import dataclasses
import math
import time
from collections.abc import Callable

import jax
import jax.numpy as jnp
import numpy as np

from ..model.controllers import DSUDEGains
from ..sim.metrics import OK
from ..sim.rollout import evaluate
from ..sim.scenario import Scenario
from ..validation import DSUDEInputError
from . import montecarlo as mc
from .uncertainty import Population, apply, sample_batch

# log-sum-exp temperature over the three channels' ratios (a ratio of 1 fails): 0.02
# puts the combination within 0.02 ln 3 = 0.022 of the largest ratio.
TEMP = 0.02
# the score of a run that diverged or left the domain: a failure, ranked above the runs
# that stayed finite (whose ratios are their peaks over the limit, tens at most)
FAILED_SCORE = 1e3
MEASURES = ("peak", "rms")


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


def _coordinates(c, sc: Scenario) -> tuple[list[Coordinate], dict, tuple | None]:
    """A sampler's coordinates, fixed fields and td grid (the support of what it draws)."""
    name = type(c).__name__
    if name == "Inertia":
        J = np.asarray(_three(sc.J))
        return [Coordinate("J", tuple(J * (1 - c.spread)), tuple(J * (1 + c.spread)))], {}, None
    if name == "ActuatorLag":
        return [Coordinate("Ta", _three(c.low), _three(c.high), shared=not c.per_channel)], {}, None
    if name == "DeadTime":
        n_lo, n_hi = round(c.low / c.step), round(c.high / c.step)
        return [], {}, tuple(round(n * c.step, 9) for n in range(n_lo, n_hi + 1))
    if name == "ConstantTorque":
        return [Coordinate("tau_d.const", *_span(c.center, c.magnitude))], {}, None
    if name == "SinusoidalTorque":
        return (
            [
                Coordinate("tau_d.amp", _three(c.amp[0]), _three(c.amp[1])),
                Coordinate("tau_d.freq", _three(c.freq[0]), _three(c.freq[1]), log=True),
                Coordinate("tau_d.phase", _three(0.0), _three(2 * math.pi)),
            ],
            {},
            None,
        )
    if name == "BandLimitedTorque":
        return [Coordinate("tau_noise", _three(c.std[0]), _three(c.std[1]))], {"tau_noise_tc": _three(c.tc)}, None
    if name == "ActuatorBias":
        return [Coordinate("d_a", *_span(c.center, c.magnitude))], {}, None
    if name == "SensorNoise":
        return [], {"Theta_noise": _three(c.Theta), "omega_noise": _three(c.omega)}, None
    if name == "InitialState":
        return [Coordinate("Theta0", *_span(0.0, c.Theta)), Coordinate("omega0", *_span(0.0, c.omega))], {}, None
    if name == "TorqueLimit":
        return [Coordinate("u_limit", _three(c.low), _three(c.high))], {}, None
    if name == "RateLimit":
        return [Coordinate("rate_limit", _three(c.low), _three(c.high))], {}, None
    raise DSUDEInputError(f"population: the worst-case search has no support for sampler {name!r}")


@dataclasses.dataclass(frozen=True)
class Support:
    """The population's support: continuous coordinates, fixed fields, the td grid (None: td fixed)."""

    coords: tuple[Coordinate, ...]
    fixed: dict
    td_grid: tuple | None

    @property
    def size(self) -> int:
        return sum(c.width for c in self.coords)

    def fields(self, u, td=None, xp=jnp) -> dict:
        """{field: (B, 3)} of points u (B, size) in the box and td (B,) values (None: not
        sampled); ``xp``: jax.numpy (traced) or numpy (float64, for reporting)."""
        out, i = {}, 0
        B = u.shape[0]
        for c in self.coords:
            w = xp.broadcast_to(u[:, i : i + c.width], (B, 3))
            i += c.width
            lo, hi = xp.asarray(c.lo, u.dtype)[None], xp.asarray(c.hi, u.dtype)[None]
            out[c.field] = lo * (hi / lo) ** w if c.log else lo + w * (hi - lo)
        for f, v in self.fixed.items():
            out[f] = xp.broadcast_to(xp.asarray(v, u.dtype)[None], (B, 3))
        if td is not None:
            out["td"] = xp.broadcast_to(xp.asarray(td, u.dtype)[:, None], (B, 3))
        return out

    def point(self, draws: dict) -> tuple[np.ndarray, np.ndarray | None]:
        """The box coordinates (B, size) and td grid indices (B,) of a population's draws."""
        cols = []
        for c in self.coords:
            v = np.asarray(draws[c.field], np.float64)
            lo, hi = np.asarray(c.lo), np.asarray(c.hi)
            with np.errstate(divide="ignore", invalid="ignore"):
                w = np.log(v / lo) / np.log(hi / lo) if c.log else (v - lo) / (hi - lo)
            w = np.where(hi > lo, w, 0.0)
            cols.append(w[:, :1] if c.shared else w)
        u = np.clip(np.concatenate(cols, axis=1), 0.0, 1.0) if cols else np.zeros((len(draws["td"]), 0))
        idx = None
        if self.td_grid is not None:
            idx = np.abs(np.asarray(draws["td"])[:, :1] - np.asarray(self.td_grid)[None]).argmin(axis=1)
        return u, idx

    def params(self, u: np.ndarray, td_index: np.ndarray | None) -> list[dict]:
        """Per point, the Monte Carlo results' ``param/*`` fields (lists of three), plain JSON."""
        td = None if td_index is None else np.asarray(self.td_grid)[td_index]
        f = self.fields(np.asarray(u, np.float64), td, xp=np)
        return [{k: [float(x) for x in v[b]] for k, v in f.items()} for b in range(u.shape[0])]


def support(pop: Population, sc: Scenario) -> Support:
    """The box that ``pop`` draws from around ``sc``'s nominal airframe (see the module docstring)."""
    coords, fixed, grid = [], {}, None
    for c in pop.components:
        cs, fx, g = _coordinates(c, sc)
        coords += cs
        fixed.update(fx)
        grid = g if g is not None else grid
    return Support(tuple(coords), fixed, grid)


def closeness(m, measure: str, limit: float) -> jax.Array:
    """How close each run is to failing (B,): above 1 fails (see the module docstring).
    ``limit`` [rad]: the peak (or RMS) that fails."""
    x = (m.peak if measure == "peak" else m.rms) / limit
    score = TEMP * jax.nn.logsumexp(x / TEMP, axis=-1)
    bad = (m.status != OK) | ~jnp.isfinite(score)
    return jnp.where(bad, FAILED_SCORE, score)


@dataclasses.dataclass
class Found:
    """What a search simulated: every airframe (u, td index, noise key, score, failed, peak [deg])
    and the simulations counted."""

    support: Support
    u: list = dataclasses.field(default_factory=list)
    td_index: list = dataclasses.field(default_factory=list)
    score: list = dataclasses.field(default_factory=list)
    peak_deg: list = dataclasses.field(default_factory=list)
    failed: list = dataclasses.field(default_factory=list)
    noise: list = dataclasses.field(default_factory=list)
    forward: int = 0
    gradient: int = 0
    first_failure: dict | None = None  # {"forward", "gradient", "seconds"} when the first failure came
    seconds: float = 0.0
    start: float = dataclasses.field(default_factory=time.perf_counter)

    def add(self, u, td_index, noise, score, peak_deg, failed, kind: str) -> None:
        n = len(score)
        if kind == "forward":
            self.forward += n
        else:
            self.gradient += n
        # Copies: a search goes on to overwrite its arrays in place (a restarted start gets a
        # fresh draw), and np.asarray would keep a view of what the record must not follow.
        self.u.append(np.array(u, np.float64))
        self.td_index.append(np.zeros(n, int) if td_index is None else np.array(td_index))
        self.score.append(np.array(score, np.float64))
        self.peak_deg.append(np.array(peak_deg, np.float64))
        self.failed.append(np.array(failed, bool))
        self.noise.append(np.array(noise))
        self.seconds = time.perf_counter() - self.start
        if self.first_failure is None and np.any(failed):
            self.first_failure = dict(forward=self.forward, gradient=self.gradient, seconds=self.seconds)

    @property
    def simulations(self) -> int:
        return self.forward + self.gradient

    def worst(self, n: int = 10) -> list[dict]:
        """The n highest-scoring distinct airframes, worst first, as plain data."""
        if not self.score:
            return []
        score = np.concatenate(self.score)
        u, td = np.concatenate(self.u), np.concatenate(self.td_index)
        peak, bad = np.concatenate(self.peak_deg), np.concatenate(self.failed)
        noise = np.concatenate(self.noise)
        order, keep = np.argsort(-score, kind="stable"), []
        for i in order:
            if all(np.abs(u[i] - u[j]).max() > 1e-6 or td[i] != td[j] for j in keep):
                keep.append(i)
            if len(keep) == n:
                break
        keep = np.asarray(keep, int)
        params = self.support.params(u[keep], td[keep] if self.support.td_grid is not None else None)
        return [
            {
                "params": p,
                "peak_deg": [float(x) if np.isfinite(x) else None for x in peak[i]],
                "score": float(score[i]),
                "failed": bool(bad[i]),
                "diverged": bool(score[i] >= FAILED_SCORE),
                "noise_key": [int(x) for x in noise[i]],
            }
            for p, i in zip(params, keep)
        ]

    def summary(self) -> dict:
        return dict(
            simulations=dict(forward=self.forward, gradient=self.gradient),
            failing_simulations=int(sum(int(np.sum(f)) for f in self.failed)),
            first_failure=self.first_failure,
            worst_score=float(max((s.max() for s in self.score if s.size), default=float("nan"))),
            seconds=self.seconds,
        )


class Problem:
    """One gain set against one population: the scenario at the Monte Carlo run's dt, the
    support, and the jitted objective (forward, and value-and-gradient in u)."""

    def __init__(
        self,
        sc: Scenario,
        gains: DSUDEGains,
        pop: Population,
        controller: str = "dsude",
        measure: str = "peak",
        limit_deg: float = 20.0,
        name: str = "gains",
    ):
        if measure not in MEASURES:
            raise DSUDEInputError(f"measure: one of {list(MEASURES)}, got {measure!r}")
        if not (limit_deg > 0 and math.isfinite(limit_deg)):
            raise DSUDEInputError(f"limit_deg: a number > 0, got {limit_deg!r}")
        pop.check(sc)
        self.support = support(pop, sc)
        self.pop, self.nominal = pop, sc
        dt = mc.resolve_dt(sc, mc.Config(name, gains, controller), pop)
        self.scenario = sc.replace(dt=dt, max_delay_steps=mc.max_delay_steps(pop, sc, dt), dt_check="off")
        # per channel, whatever was given (a scalar gain is the same for the three): one program shape
        self.gains = type(gains)(*(np.broadcast_to(np.asarray(v, np.float64), (3,)) for v in gains))
        self.controller = controller
        self.measure, self.limit = measure, math.radians(limit_deg)
        self.limit_deg = float(limit_deg)
        grid = self.support.td_grid
        self._grid = None if grid is None else jnp.asarray(grid)

        # the gains are an argument, not a constant: gain sets at one dt share the programs
        # (the compilation cache's key is the program, not the Python function)
        def run(u, idx, noise, g):
            td = None if self._grid is None else self._grid[idx]
            m = evaluate(apply(self.scenario, self.support.fields(u, td), noise), g, controller)
            return closeness(m, measure, self.limit), m

        def loss(u, idx, noise, g):
            s, m = run(u, idx, noise, g)
            return jnp.sum(jnp.where(s <= 1.0, s, 0.0)), (s, m)  # failed starts: no gradient

        self._forward = jax.jit(run)
        self._grad = jax.jit(jax.value_and_grad(loss, has_aux=True))

    def draws(self, seed: int, index: np.ndarray):
        """Population draws as (u, td index, noise key data)."""
        draws, noise = sample_batch(self.pop, self.nominal, seed, np.asarray(index))
        u, idx = self.support.point(draws)
        return u, (np.zeros(len(u), int) if idx is None else idx), np.array(noise)

    def replay(self, airframes: list[dict]) -> tuple[np.ndarray, np.ndarray]:
        """Simulate again airframes as a search reports them (``Found.worst``'s dicts, worst.json's
        "airframes"), from their ``params`` and ``noise_key`` alone: (peak [deg] (n, 3), status (n,)).
        A record replays when this is its ``peak_deg``."""
        if not airframes:
            return np.zeros((0, 3)), np.zeros(0, int)
        fields = {k: np.asarray([a["params"][k] for a in airframes], np.float64) for k in airframes[0]["params"]}
        noise = np.asarray([a["noise_key"] for a in airframes], np.uint32)
        m = evaluate(apply(self.scenario, fields, noise), self.gains, self.controller)
        return self._peak(m).astype(np.float64), np.asarray(m.status)

    def _peak(self, m) -> np.ndarray:
        return np.degrees(np.asarray(m.peak))

    def forward(self, u, idx, noise, found: Found) -> np.ndarray:
        s, m = self._forward(jnp.asarray(u), jnp.asarray(idx), jnp.asarray(noise), self.gains)
        s = np.asarray(s, np.float64)
        found.add(u, idx, noise, s, self._peak(m), s > 1.0, "forward")
        return s

    def value_and_grad(self, u, idx, noise, found: Found):
        (_, (s, m)), g = self._grad(jnp.asarray(u), jnp.asarray(idx), jnp.asarray(noise), self.gains)
        s, g = np.asarray(s, np.float64), np.asarray(g, np.float64)
        found.add(u, idx, noise, s, self._peak(m), s > 1.0, "gradient")
        return s, np.where(np.isfinite(g), g, 0.0)


def _check_budget(name: str, budget_s, rounds) -> None:
    if budget_s is None and rounds is None:
        raise DSUDEInputError(f"{name}: give budget_s or rounds")


def _rounds(found: Found, budget_s, rounds, should_stop, progress):
    """A search's rounds: until ``budget_s`` seconds, ``rounds`` rounds or ``should_stop()``;
    ``progress(found)`` after each."""
    done = 0
    while not (should_stop is not None and should_stop()) and (budget_s is None or found.seconds < budget_s):
        if rounds is not None and done >= rounds:
            return
        yield done
        done += 1
        if progress is not None:
            progress(found)


def gradient_search(
    problem: Problem,
    starts: int = 16,
    seed: int = 0,
    budget_s: float | None = 60.0,
    rounds: int | None = None,
    learning_rate: float = 0.05,
    progress: Callable[[Found], None] | None = None,
    should_stop: Callable[[], bool] | None = None,
) -> Found:
    """Projected gradient ascent from ``starts`` population draws (indices 0, 1, ... of
    ``seed``: the Monte Carlo run's first airframes), each start's noise seed held. A round:
    one gradient of every start's score, an Adam step in u (per start, clipped to the box),
    then td to the neighbouring grid point where that scores higher (forward runs at
    td - 1, td, td + 1 grid steps). A start whose airframe fails is recorded and restarts
    from the next population draw. Runs for ``budget_s`` seconds or ``rounds`` rounds
    (whichever ends first; one of them is needed)."""
    _check_budget("gradient_search", budget_s, rounds)
    found = Found(problem.support)
    u, idx, noise = problem.draws(seed, np.arange(starts))
    drawn = starts
    n_grid = 1 if problem.support.td_grid is None else len(problem.support.td_grid)
    b1, b2, eps = 0.9, 0.999, 1e-8  # Adam (Kingma and Ba), kept per start so that a restart resets it
    m, v, t = np.zeros_like(u), np.zeros_like(u), np.zeros(starts)
    for _ in _rounds(found, budget_s, rounds, should_stop, progress):
        s, g = problem.value_and_grad(u, idx, noise, found)
        live = s <= 1.0
        t = t + 1
        m = b1 * m + (1 - b1) * g
        v = b2 * v + (1 - b2) * g * g
        step = learning_rate * (m / (1 - b1 ** t[:, None])) / (np.sqrt(v / (1 - b2 ** t[:, None])) + eps)
        u = np.where(live[:, None], np.clip(u + step, 0.0, 1.0), u)
        if n_grid > 1:
            best, best_idx = problem.forward(u, idx, noise, found), idx
            for move in (-1, 1):
                cand = np.clip(idx + move, 0, n_grid - 1)
                s_c = problem.forward(u, cand, noise, found)
                better = s_c > best
                best, best_idx = np.where(better, s_c, best), np.where(better, cand, best_idx)
            idx = best_idx
            live &= best <= 1.0
        dead = np.flatnonzero(~live)
        if dead.size:  # failed: recorded in found; these starts begin again from fresh draws
            u_new, idx_new, noise_new = problem.draws(seed, np.arange(drawn, drawn + dead.size))
            drawn += dead.size
            u[dead], idx[dead], noise[dead] = u_new, idx_new, noise_new
            m[dead], v[dead], t[dead] = 0.0, 0.0, 0.0
    return found


def random_search(
    problem: Problem,
    batch: int = 64,
    seed: int = 0,
    budget_s: float | None = 60.0,
    rounds: int | None = None,
    progress: Callable[[Found], None] | None = None,
    should_stop: Callable[[], bool] | None = None,
) -> Found:
    """Plain sampling: batches of fresh population draws (what the Monte Carlo check does)."""
    _check_budget("random_search", budget_s, rounds)
    found = Found(problem.support)
    for done in _rounds(found, budget_s, rounds, should_stop, progress):
        u, idx, noise = problem.draws(seed, np.arange(done * batch, (done + 1) * batch))
        problem.forward(u, idx, noise, found)
    return found


def cma_search(
    problem: Problem,
    batch: int = 64,
    seed: int = 0,
    budget_s: float | None = 60.0,
    rounds: int | None = None,
    sigma0: float = 0.25,
    progress: Callable[[Found], None] | None = None,
    should_stop: Callable[[], bool] | None = None,
) -> Found:
    """CMA-ES (the ``cma`` library) on the same box, td a coordinate rounded to its grid, the
    population size ``batch``; started at the box's centre; candidate i of every generation
    runs with the noise seed of population draw i (held, as the gradient search holds its)."""
    import cma

    _check_budget("cma_search", budget_s, rounds)
    found = Found(problem.support)
    k = problem.support.size
    grid = problem.support.td_grid
    dim = k + (0 if grid is None else 1)
    if dim < 2:
        raise DSUDEInputError("cma_search: the population's support needs two coordinates or more")
    _, _, noise = problem.draws(seed, np.arange(batch))
    es = cma.CMAEvolutionStrategy(
        np.full(dim, 0.5), sigma0, {"bounds": [0.0, 1.0], "popsize": batch, "seed": seed + 1, "verbose": -9}
    )
    for _ in _rounds(found, budget_s, rounds, should_stop, progress):
        x = np.clip(np.asarray(es.ask()), 0.0, 1.0)
        u = x[:, :k]
        idx = np.zeros(batch, int) if grid is None else np.rint(x[:, k] * (len(grid) - 1)).astype(int)
        s = problem.forward(u, idx, noise, found)
        es.tell(list(x), list(-s))
    return found
