"""The worst airframe of a population, found by search: falsification.

Random sampling (``montecarlo``) says how often a gain set fails; it says nothing
about the part of the population's support it did not draw. This module searches
the support for the airframe closest to failing, as falsification tools for
Simulink models do (Breach, S-TaLiRo), with the simulator's gradients among others:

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
  diverges or leaves the domain scores ``FAILED_SCORE``. A value above 1 fails.
- ``combined_search``, the verifier the tune job runs: a budget of simulations
  spent on a corner screen (random two-level corners of the box and each
  coordinate's main effect, ``corner_screen``, ``main_effects``), CMA-ES from the
  corner the screen points to, and gradient ascent from the best airframes found
  that have not failed yet. ``where_failures`` says in which part of the box the
  failures it finds lie.
- ``gradient_search``: many starts in one batch (drawn from the population, each with
  its own noise seed, held), Adam ascent on u projected back into the box, and
  after every gradient step a move of td to the neighbouring grid point where that
  scores higher (two forward runs per start); a start that fails restarts from the
  next draw.
- ``random_search`` and ``cma_search``: plain sampling (as the Monte Carlo check
  does) and CMA-ES from the box's centre (td rounded to its grid), the baselines of
  ``benchmarks/worst_case.py``.

Every search returns a ``Found``: every airframe it simulated with its score (copies:
each record replays, ``Problem.replay``), the simulations counted (forward and
gradient apart, by stage where it has stages), and the first failure's count.
"""

from __future__ import annotations

import collections
import dataclasses
import math
import time
from collections.abc import Callable
from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

from ..model.controllers import DSUDEGains
from ..sim.metrics import OK
from ..sim.rollout import evaluate
from ..sim.scenario import Scenario
from ..validation import DSUDEInputError
from . import montecarlo as mc
from . import search
from .uncertainty import Coordinate, Population, Sampler, apply, sample_batch

# log-sum-exp temperature over the three channels' ratios (a ratio of 1 fails): 0.02
# puts the combination within 0.02 ln 3 = 0.022 of the largest ratio.
TEMP = 0.02
# the score of a run that diverged or left the domain: a failure, ranked above the runs
# that stayed finite (whose ratios are their peaks over the limit, tens at most)
FAILED_SCORE = 1e3
MEASURES = ("peak", "rms")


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
        cs, fx, g = c.support(sc) if isinstance(c, Sampler) else Sampler.support(c, sc)  # the latter refuses
        coords += cs
        fixed.update(fx)
        grid = g if g is not None else grid
    return Support(tuple(coords), fixed, grid)


def closeness(m, measure: str, limit: float) -> jax.Array:
    """How close each run is to failing (B,): above 1 fails (see the module docstring).
    ``limit`` [rad]: the peak (or RMS) that fails."""
    ok = m.status == OK
    # a failed run's metrics are inf: masked before any arithmetic, so that its gradient is 0, not NaN
    x = jnp.where(ok[:, None], m.peak if measure == "peak" else m.rms, 0.0) / limit
    score = TEMP * jax.nn.logsumexp(x / TEMP, axis=-1)
    bad = ~ok | ~jnp.isfinite(score)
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
    stages: list = dataclasses.field(default_factory=list)  # [(name, simulations)] of a staged search
    effects: dict | None = None  # a corner screen's main effects {"effect", "se"} (``main_effects``)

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

    def _all(self) -> dict:
        cat = lambda x: np.concatenate(x)  # noqa: E731
        return dict(
            u=cat(self.u),
            td=cat(self.td_index),
            score=cat(self.score),
            peak=cat(self.peak_deg),
            failed=cat(self.failed),
            noise=cat(self.noise),
        )

    def _distinct(self, a: dict, n: int, below: float = math.inf) -> np.ndarray:
        """Indices of the n highest-scoring distinct airframes of ``a`` (``_all``) scoring <= below:
        each differs from every one kept before it in some box coordinate or in td."""
        u, td = a["u"], a["td"]
        keep = []
        for i in np.argsort(-a["score"], kind="stable"):
            if len(keep) == n:
                break
            if a["score"][i] <= below and all(np.abs(u[i] - u[j]).max() > 1e-6 or td[i] != td[j] for j in keep):
                keep.append(i)
        return np.asarray(keep, int)

    def top(self, n: int, below: float = math.inf):
        """(u, td index, noise key) of the n highest-scoring distinct airframes scoring <= below
        (None if there is none): starts for a search that continues from this one's best."""
        if not self.score:
            return None
        a = self._all()
        keep = self._distinct(a, n, below)
        return None if keep.size == 0 else (a["u"][keep], a["td"][keep], a["noise"][keep])

    def worst(self, n: int = 10) -> list[dict]:
        """The n highest-scoring distinct airframes, worst first, as plain data."""
        if not self.score:
            return []
        a = self._all()
        keep = self._distinct(a, n)
        params = self.support.params(a["u"][keep], a["td"][keep] if self.support.td_grid is not None else None)
        return [
            {
                "params": p,
                "peak_deg": [float(x) if np.isfinite(x) else None for x in a["peak"][i]],
                "score": float(a["score"][i]),
                "failed": bool(a["failed"][i]),
                "diverged": bool(a["score"][i] >= FAILED_SCORE),
                "noise_key": [int(x) for x in a["noise"][i]],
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
            **({"stages": [dict(stage=k, simulations=n) for k, n in self.stages]} if self.stages else {}),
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
        self._forward, self._grad = _programs(self.scenario, self.support, controller, measure, self.limit)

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


# The jitted objectives of the last few problems, by what they are built from: a Problem like an
# earlier one (the robust loop's rounds, the report's search of the same gains' dt) reuses its
# programs instead of tracing, lowering and loading them again.
_PROGRAMS: collections.OrderedDict = collections.OrderedDict()
PROGRAMS_KEPT = 8


def _exact(x):
    """A hashable stand-in for x that is equal only where x is: arrays by their bytes, not their
    printed digits."""
    if x is None or isinstance(x, (str, bool, int, float)):
        return x
    if dataclasses.is_dataclass(x):
        return (type(x).__name__, *(_exact(getattr(x, f.name)) for f in dataclasses.fields(x)))
    if isinstance(x, dict):
        return tuple((k, _exact(v)) for k, v in sorted(x.items()))
    if isinstance(x, (tuple, list)):
        return (type(x).__name__, *(_exact(v) for v in x))
    a = np.asarray(x)
    if a.dtype == object:
        return object()  # equal to nothing: a problem holding it gets programs of its own
    return a.dtype.str, a.shape, a.tobytes()


def _programs(sc: Scenario, sup: Support, controller: str, measure: str, limit: float):
    """(forward, value and gradient in u) of a problem: jitted, shared by problems alike."""
    leaves, treedef = jax.tree_util.tree_flatten(sc)
    key = (str(treedef), _exact(leaves), _exact(sup), controller, measure, float(limit))
    if key in _PROGRAMS:
        _PROGRAMS.move_to_end(key)
        return _PROGRAMS[key]
    grid = None if sup.td_grid is None else jnp.asarray(sup.td_grid)

    # the gains are an argument, not a constant: gain sets at one dt share the programs
    def run(u, idx, noise, g):
        td = None if grid is None else grid[idx]
        m = evaluate(apply(sc, sup.fields(u, td), noise), g, controller)
        return closeness(m, measure, limit), m

    def loss(u, idx, noise, g):
        s, m = run(u, idx, noise, g)
        return jnp.sum(jnp.where(s <= 1.0, s, 0.0)), (s, m)  # failed starts: no gradient

    _PROGRAMS[key] = jax.jit(run), jax.jit(jax.value_and_grad(loss, has_aux=True))
    while len(_PROGRAMS) > PROGRAMS_KEPT:
        _PROGRAMS.popitem(last=False)
    return _PROGRAMS[key]


def _check_budget(name: str, budget_s, rounds, sims=None) -> None:
    if budget_s is None and rounds is None and sims is None:
        raise DSUDEInputError(f"{name}: give budget_s, rounds or sims")


class _Limits(NamedTuple):
    """When a search's rounds end: after ``budget_s`` seconds, ``rounds`` rounds or ``sims``
    simulations in all (whichever comes first), or when ``should_stop()``; ``progress(found)``
    after each round."""

    budget_s: float | None = None
    rounds: int | None = None
    sims: int | None = None
    should_stop: Callable[[], bool] | None = None
    progress: Callable[[Found], None] | None = None


def _rounds(found: Found, lim: _Limits):
    """A search's rounds (``_Limits``). A round starts only while the simulation budget is not
    spent, so a budget in simulations ends every machine's search at the same round."""
    done = 0
    while not (lim.should_stop is not None and lim.should_stop()):
        if lim.budget_s is not None and found.seconds >= lim.budget_s:
            return
        if (lim.rounds is not None and done >= lim.rounds) or (lim.sims is not None and found.simulations >= lim.sims):
            return
        yield done
        done += 1
        if lim.progress is not None:
            lim.progress(found)


def _ascend(problem: Problem, found: Found, start, refill, learning_rate: float, lim: _Limits) -> None:
    """Projected gradient ascent (``search.ProjectedAdam`` on the negated score) from the points
    ``start`` (u, td index, noise key); a start whose airframe fails is recorded and replaced by
    ``refill(n)``'s next n points, its moments reset."""
    u, idx, noise = (np.array(a) for a in start)
    n_grid = 1 if problem.support.td_grid is None else len(problem.support.td_grid)
    adam = search.ProjectedAdam(learning_rate)
    s = adam.init(u)
    for _ in _rounds(found, lim):
        u, s = adam.ask(s)
        score, g = problem.value_and_grad(u, idx, noise, found)
        live = score <= 1.0
        s = adam.tell(s, u, -score, -g, move=live)
        if n_grid > 1:
            # td, td - 1 and td + 1 in one call: a call's cost hardly grows with its rows at a
            # batch this small (16 starts), so three calls cost nearly three times one
            cands = [idx, *(np.clip(idx + move, 0, n_grid - 1) for move in (-1, 1))]
            s_all = problem.forward(np.tile(s.x, (3, 1)), np.concatenate(cands), np.tile(noise, (3, 1)), found)
            s_all = s_all.reshape(3, len(idx))
            best, best_idx = s_all[0], idx
            for s_c, cand in zip(s_all[1:], cands[1:]):
                better = s_c > best
                best, best_idx = np.where(better, s_c, best), np.where(better, cand, best_idx)
            idx = best_idx
            live &= best <= 1.0
        dead = np.flatnonzero(~live)
        if dead.size:  # failed: recorded in found; these starts begin again from refill's points
            u_new, idx_new, noise_new = refill(dead.size)
            s = adam.restart(s, dead, u_new)
            idx, noise = idx.copy(), noise.copy()
            idx[dead], noise[dead] = idx_new, noise_new


def _population_refill(problem: Problem, seed: int, drawn: int):
    """refill(n) for ``_ascend``: the population draws of ``seed`` from index ``drawn`` on."""
    count = [drawn]

    def refill(n):
        out = problem.draws(seed, np.arange(count[0], count[0] + n))
        count[0] += n
        return out

    return refill


def gradient_search(
    problem: Problem,
    starts: int = 16,
    seed: int = 0,
    budget_s: float | None = 60.0,
    rounds: int | None = None,
    learning_rate: float = 0.05,
    progress: Callable[[Found], None] | None = None,
    should_stop: Callable[[], bool] | None = None,
    sims: int | None = None,
) -> Found:
    """Projected gradient ascent from ``starts`` population draws (indices 0, 1, ... of
    ``seed``: the Monte Carlo run's first airframes), each start's noise seed held. A round:
    one gradient of every start's score, an Adam step in u (per start, clipped to the box),
    then td to the neighbouring grid point where that scores higher (forward runs at
    td - 1, td, td + 1 grid steps). A start whose airframe fails is recorded and restarts
    from the next population draw. Runs for ``budget_s`` seconds, ``rounds`` rounds or
    ``sims`` simulations (whichever ends first; one of them is needed)."""
    _check_budget("gradient_search", budget_s, rounds, sims)
    found = Found(problem.support)
    start = problem.draws(seed, np.arange(starts))
    lim = _Limits(budget_s, rounds, sims, should_stop, progress)
    _ascend(problem, found, start, _population_refill(problem, seed, starts), learning_rate, lim)
    return found


def random_search(
    problem: Problem,
    batch: int = 64,
    seed: int = 0,
    budget_s: float | None = 60.0,
    rounds: int | None = None,
    progress: Callable[[Found], None] | None = None,
    should_stop: Callable[[], bool] | None = None,
    sims: int | None = None,
) -> Found:
    """Plain sampling: batches of fresh population draws (what the Monte Carlo check does)."""
    _check_budget("random_search", budget_s, rounds, sims)
    found = Found(problem.support)
    for done in _rounds(found, _Limits(budget_s, rounds, sims, should_stop, progress)):
        u, idx, noise = problem.draws(seed, np.arange(done * batch, (done + 1) * batch))
        problem.forward(u, idx, noise, found)
    return found


def _dimension(problem: Problem) -> int:
    """The search space's dimension: the box's coordinates and, where td is sampled, its grid."""
    return problem.support.size + (0 if problem.support.td_grid is None else 1)


def _split(problem: Problem, x: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Points x (B, dimension) in [0, 1] -> box coordinates u and td grid indices (td rounded to its grid)."""
    k, grid = problem.support.size, problem.support.td_grid
    idx = np.zeros(len(x), int) if grid is None else np.rint(x[:, k] * (len(grid) - 1)).astype(int)
    return x[:, :k], idx


def _cma(problem: Problem, found: Found, x0, sigma0: float, noise, seed: int, lim: _Limits) -> None:
    """CMA-ES (``search.CMAES``) in [0, 1]^dimension from x0, a generation per round of
    len(noise) candidates, candidate i with noise key ``noise[i]``; maximises the score."""
    es = search.CMAES(len(noise), sigma0, seed + 1, bounds=(0.0, 1.0))
    s = es.init(x0)
    for _ in _rounds(found, lim):
        x, s = es.ask(s)
        u, idx = _split(problem, x)
        s = es.tell(s, x, -problem.forward(u, idx, noise, found))


def cma_search(
    problem: Problem,
    batch: int = 64,
    seed: int = 0,
    budget_s: float | None = 60.0,
    rounds: int | None = None,
    sigma0: float = 0.25,
    progress: Callable[[Found], None] | None = None,
    should_stop: Callable[[], bool] | None = None,
    sims: int | None = None,
) -> Found:
    """CMA-ES (the ``cma`` library) on the same box, td a coordinate rounded to its grid, the
    population size ``batch``; started at the box's centre; candidate i of every generation
    runs with the noise seed of population draw i (held, as the gradient search holds its)."""
    _check_budget("cma_search", budget_s, rounds, sims)
    if _dimension(problem) < 2:
        raise DSUDEInputError("cma_search: the population's support needs two coordinates or more")
    found = Found(problem.support)
    _, _, noise = problem.draws(seed, np.arange(batch))
    lim = _Limits(budget_s, rounds, sims, should_stop, progress)
    _cma(problem, found, np.full(_dimension(problem), 0.5), sigma0, noise, seed, lim)
    return found


def corner_screen(
    problem: Problem, found: Found, n: int, batch: int, seed: int, lim: _Limits, fixed=None, first: int = 0
):
    """``n`` random corners of the box (every coordinate, td included, at one of its two ends, each
    end with probability 1/2: a two-level random design), in batches of ``batch``, corner i with
    population draw ``first`` + i's noise key; ``fixed`` (dimension,): the ends of the coordinates
    held (0 or 1), NaN where free. Returns the design (n', dimension) in {0, 1} and the scores
    (n',) of the corners run (n' < n where ``lim`` ended it first)."""
    rng = np.random.default_rng(seed + first)
    X = rng.integers(0, 2, (n, _dimension(problem))).astype(np.float64)
    if fixed is not None:
        X = np.where(np.isnan(fixed), X, fixed)
    scores = []
    for r in _rounds(found, lim._replace(rounds=-(-n // batch))):
        x = X[r * batch : (r + 1) * batch]
        u, idx = _split(problem, x)
        _, _, noise = problem.draws(seed, first + np.arange(r * batch, r * batch + len(x)))
        scores.append(problem.forward(u, idx, noise, found))
    s = np.concatenate(scores) if scores else np.zeros(0)
    return X[: len(s)], s


def main_effects(X: np.ndarray, score: np.ndarray, cap: float = 2.0) -> tuple[np.ndarray, np.ndarray]:
    """Each coordinate's main effect on the score from a two-level design (``corner_screen``):
    the least-squares slope of min(score, cap) on the coded level 2 x - 1 (half the mean change
    from the low end to the high), and its standard error. ``cap``: a diverged run (scored
    ``FAILED_SCORE``) counts as a clear failure, not as a thousand of them."""
    n, d = X.shape
    if n <= d + 1:
        return np.zeros(d), np.full(d, np.inf)
    A = np.concatenate([np.ones((n, 1)), 2.0 * X - 1.0], axis=1)
    y = np.minimum(score, cap)
    coef, *_ = np.linalg.lstsq(A, y, rcond=None)
    resid = y - A @ coef
    cov = np.linalg.pinv(A.T @ A) * float(resid @ resid) / (n - d - 1)
    return coef[1:], np.sqrt(np.maximum(np.diag(cov)[1:], 0.0))


# Combined search: the shares of its simulation budget that go to the corner screen and to
# CMA-ES; the rest is gradient ascent from the best airframes found.
SCREEN_SHARE, CMA_SHARE = 0.25, 0.5
# ... and of CMA-ES's, to corners with the coordinates of clear main effect at their worse end,
# the rest at random ends: a failure that needs several coordinates at their worst together (a
# weak yaw: largest J_psi, slowest slew, least torque, longest td) is one corner in 2^k of the
# screen's, and the effects point to it
FOCUS_SHARE = 0.0625
EFFECT_Z = 2.0  # a main effect this many standard errors from zero sets its coordinate's end


def combined_search(
    problem: Problem,
    sims: int = 4096,
    seed: int = 0,
    batch: int = 64,
    starts: int = 16,
    learning_rate: float = 0.05,
    sigma0: float = 0.2,
    progress: Callable[[Found], None] | None = None,
    should_stop: Callable[[], bool] | None = None,
    stop_at_failure: bool = False,
) -> Found:
    """The verifier: a budget of ``sims`` simulations in four stages, one record of all.

    1. Corner screen (``SCREEN_SHARE``): random corners of the box (``corner_screen``), and
       each coordinate's main effect on the score (``main_effects``). Worst airframes sit at
       corners of a few coordinates (dead time, lag, inertia, limits) that the gradient at a
       typical draw does not point to; a two-level design finds them without 2^dimension runs.
    2. Focused corners (``FOCUS_SHARE``, where any effect is clear: ``EFFECT_Z`` standard
       errors): corners with those coordinates at their worse end, the others at random ends.
       A failure that needs several coordinates at their worst together is one corner in 2^k
       of the screen's; the effects point to it.
    3. CMA-ES (``CMA_SHARE``, less the focused corners) from the corner the screen points to:
       the clear coordinates at their worse end, the others at the centre; global, it reaches
       the far corners and mixes the coordinates.
    4. Gradient ascent (the rest) from the ``starts`` highest-scoring airframes found that have
       not failed yet: local, it climbs the near-failures over the limit.

    Every stage's noise keys are population draws of ``seed``; the stages' simulations are in
    ``found.stages``. The budget counts simulations (forward and gradient alike), so the same
    search ends at the same round on every machine. ``stop_at_failure``: end at the round that
    finds the first failure (for a verdict alone: the gains fail)."""
    if not (isinstance(sims, int) and sims >= batch):
        raise DSUDEInputError(f"combined_search: sims must be an integer >= batch = {batch}, got {sims!r}")
    found = Found(problem.support)

    def stop() -> bool:
        return (should_stop is not None and should_stop()) or (stop_at_failure and found.first_failure is not None)

    lim = _Limits(should_stop=stop, progress=progress)
    n_screen = max(1, round(SCREEN_SHARE * sims / batch)) * batch
    x0 = _corners(problem, found, n_screen, max(1, round(FOCUS_SHARE * sims / batch)) * batch, batch, seed, lim)
    if _dimension(problem) >= 2:
        _, _, noise = problem.draws(seed, np.arange(batch))
        _cma(problem, found, x0, sigma0, noise, seed, lim._replace(sims=n_screen + round(CMA_SHARE * sims)))
        found.stages.append(("CMA-ES", found.simulations - sum(n for _, n in found.stages)))
    # one program shape whatever was found: short of ``starts`` near-failures, population draws
    refill = _population_refill(problem, seed, batch)
    start = found.top(starts, below=1.0)
    n_top = 0 if start is None else len(start[0])
    if n_top < starts:
        more = refill(starts - n_top)
        start = more if start is None else tuple(np.concatenate([a, b]) for a, b in zip(start, more))
    _ascend(problem, found, start, refill, learning_rate, lim._replace(sims=sims))
    found.stages.append(("gradient", found.simulations - sum(n for _, n in found.stages)))
    return found


def _corners(problem: Problem, found: Found, n_screen: int, n_focus: int, batch: int, seed: int, lim) -> np.ndarray:
    """The combined search's first two stages: the corner screen and its main effects, then the
    focused corners where an effect is clear; returns CMA-ES's start (the clear coordinates at
    their worse end, the others at the centre)."""
    X, s = corner_screen(problem, found, n_screen, batch, seed, lim._replace(sims=n_screen))
    found.stages.append(("corner screen", found.simulations))
    effect, se = main_effects(X, s)
    clear = np.abs(effect) > EFFECT_Z * se
    worse = (effect > 0).astype(np.float64)
    found.effects = dict(effect=effect, se=se)
    if clear.any():
        lim_f = lim._replace(sims=found.simulations + n_focus)
        corner_screen(problem, found, n_focus, batch, seed, lim_f, fixed=np.where(clear, worse, np.nan), first=n_screen)
        if found.simulations > n_screen:
            found.stages.append(("focused corners", found.simulations - n_screen))
    return np.where(clear, worse, 0.5)


def coordinate_names(support: Support) -> list[tuple[str, int | None]]:
    """The search space's coordinates in order, as (field, axis): axis None for a coordinate shared
    by the three axes; the last is ("td", None) where td is sampled."""
    out = []
    for c in support.coords:
        out += [(c.field, None)] if c.shared else [(c.field, i) for i in range(3)]
    return out + ([("td", None)] if support.td_grid is not None else [])


def where_failures(support: Support, effects: dict | None, failing: list[dict]) -> list[dict]:
    """The part of the box where the failing airframes (``Found.worst``'s dicts) lie, by the corner
    screen's main effects (``combined_search``'s ``found.effects``): for each coordinate whose
    effect is clear (``EFFECT_Z`` standard errors), largest first, the range the failures span
    in it, where that range lies in the worse half of the coordinate's span. Each
    {"field", "axis" (None: all three), "worse" ("low" or "high"), "range": [min, max],
    "box": [lo, hi], "z": effect / standard error}; [] without effects or failures."""
    if not failing or effects is None:
        return []
    effect, se = np.asarray(effects["effect"]), np.asarray(effects["se"])
    z = np.where(se > 0, effect / np.where(se > 0, se, 1.0), 0.0)
    spans = []
    for c in support.coords:
        spans += [(c.lo[i], c.hi[i], c.log) for i in ((0,) if c.shared else range(3))]
    if support.td_grid is not None:
        spans.append((support.td_grid[0], support.td_grid[-1], False))
    out = []
    for j in np.argsort(-np.abs(z), kind="stable"):
        if abs(z[j]) <= EFFECT_Z:
            break
        field, axis = coordinate_names(support)[j]
        lo, hi, log = spans[j]
        v = np.asarray([a["params"][field][axis or 0] for a in failing], np.float64)
        mid = math.sqrt(lo * hi) if log else 0.5 * (lo + hi)
        worse = "high" if z[j] > 0 else "low"
        if hi > lo and (v.min() >= mid if worse == "high" else v.max() <= mid):
            out.append(
                dict(
                    field=field,
                    axis=axis,
                    worse=worse,
                    range=[float(v.min()), float(v.max())],
                    box=[float(lo), float(hi)],
                    z=float(z[j]),
                )
            )
    return out
