"""Searches over a vector of coordinates: one ask/tell interface for the tuner and the
worst-case search.

A method is a frozen dataclass of its settings; its state is a NamedTuple of arrays (a
PyTree), so that ``checkpoint`` stores any of them by its leaves. Every method minimises,
like pycma and optax; a caller that maximises tells the negated values:

    state = method.init(x0)                       # where the search starts
    X, state = method.ask(state)                  # candidates (popsize, n)
    state = method.tell(state, X, values, ...)    # their values (popsize,)

- ``CMAES``: pycma's CMA-ES. Its strategy object is not a PyTree, and is not stored: the state
  is the start and every generation's candidates and values (``CMAESState``), which told
  again to a fresh strategy, whose normal draws are seeded (``Randn``), rebuild it exactly.
  The method keeps the strategy of the last state it saw, so a run tells each generation
  once; a state from a file replays (``strategy``), and a history that does not replay is
  refused.
- ``GaussianSteps``: a (1 + popsize) random search, Gaussian steps around the best point
  told so far; its Generator's state is six uint64 words of the state.
- ``ProjectedAdam``: optax's Adam on S points at once (one moment estimate and one step
  count per point), each step projected back into the box; ``restart`` begins rows again
  from new points with fresh moments. It runs in float64 (``jax.enable_x64``) like the
  numpy coordinates it moves.

The tuner (``tuning.CMASearch``, ``tuning.RandomSearch``, ``tuning.HybridSearch``) and the
worst-case search (``worst.cma_search``, ``worst.gradient_search`` and the combined verifier
built from both) drive these; a new method is a class here with ``init``/``ask``/``tell``.
"""

from __future__ import annotations

import dataclasses
from typing import Any, NamedTuple

import jax
import jax.numpy as jnp
import numpy as np
import optax


class Randn:
    """cma's ``randn`` option drawing from our own seeded Generator (cma's default is
    numpy's global one), so that a strategy's history replays to the same strategy."""

    def __init__(self, seed: int):
        self.rng = np.random.default_rng(seed)

    def __call__(self, *shape):
        return self.rng.standard_normal(shape)


# ------------------------------------------------------------------ CMA-ES


class CMAESState(NamedTuple):
    x0: np.ndarray  # (n,) the first mean
    asked: np.ndarray  # (generations, popsize, n) every generation's candidates, as told
    told: np.ndarray  # (generations, popsize) their values


@dataclasses.dataclass(frozen=True)
class CMAES:
    """CMA-ES (the ``cma`` package), ``popsize`` candidates a generation, step size ``sigma0``,
    normal draws seeded by ``seed``. ``bounds`` (lo, hi): cma's bound handling, candidates
    clipped into the box; ``fixed`` {coordinate: value}: coordinates held (cma's
    ``fixed_variables``)."""

    popsize: int
    sigma0: float
    seed: int = 0
    bounds: tuple[float, float] | None = None
    fixed: dict | None = None
    # the strategy after the last state seen, and the one an ask left for its tell
    _memo: dict = dataclasses.field(default_factory=dict, compare=False, repr=False)

    def init(self, x0) -> CMAESState:
        x0 = np.array(x0, np.float64)
        return CMAESState(x0, np.zeros((0, self.popsize, x0.size)), np.zeros((0, self.popsize)))

    def _fresh(self, x0):
        import cma

        opts = {"popsize": self.popsize, "randn": Randn(self.seed), "verbose": -9, "seed": np.nan}
        if self.bounds is not None:
            opts["bounds"] = list(self.bounds)
        if self.fixed is not None:
            opts["fixed_variables"] = self.fixed or None
        return cma.CMAEvolutionStrategy(np.array(x0, np.float64), self.sigma0, opts)

    def _ask(self, es) -> np.ndarray:
        X = np.asarray(es.ask())
        return X if self.bounds is None else np.clip(X, *self.bounds)

    def strategy(self, s: CMAESState):
        """The strategy after ``s``'s generations (not to be changed). Raises ValueError where a
        generation's candidates are not what this method asks there."""
        seen = self._memo.get("told")
        if seen is not None and _same(seen[0], s):
            return seen[1]
        es = self._fresh(s.x0)
        for k, (X, f) in enumerate(zip(s.asked, s.told)):
            if not np.array_equal(self._ask(es), X):
                why = "another cma version, or a changed history"
                raise ValueError(f"CMA-ES generation {k + 1} does not replay ({why})")
            es.tell(list(X), f.tolist())
        self._memo["told"] = (s, es)
        return es

    def ask(self, s: CMAESState) -> tuple[np.ndarray, CMAESState]:
        # The strategy kept for s is asked itself, not a copy (a copy a generation costs as
        # much as cma's own update): it leaves the memo, and asking s again replays s.
        es = self.strategy(s)
        del self._memo["told"]
        X = self._ask(es)
        self._memo["asked"] = (s, X, es)
        return X, s

    def tell(self, s: CMAESState, X, values) -> CMAESState:
        X, f = np.asarray(X, np.float64), np.asarray(values, np.float64)
        pending = self._memo.pop("asked", None)
        if pending is not None and _same(pending[0], s) and np.array_equal(pending[1], X):
            es = pending[2]
        else:
            es = self.strategy(s)
            del self._memo["told"]
            if not np.array_equal(self._ask(es), X):
                raise ValueError("CMA-ES: tell the candidates that ask gave for this state")
        es.tell(list(X), f.tolist())
        out = CMAESState(s.x0, np.concatenate([s.asked, X[None]]), np.concatenate([s.told, f[None]]))
        self._memo["told"] = (out, es)
        return out

    def mean(self, s: CMAESState) -> np.ndarray:
        return np.array(self.strategy(s).mean)


def _same(a: CMAESState, b: CMAESState) -> bool:
    return a is b or all(x.shape == y.shape and np.array_equal(x, y) for x, y in zip(a, b))


# ------------------------------------------------------------------ random steps


class GaussianState(NamedTuple):
    centre: np.ndarray  # (n,) the best point told so far
    best: np.ndarray  # () its value
    rng: np.ndarray  # (6,) uint64: the PCG64 Generator's state (``_words``)


@dataclasses.dataclass(frozen=True)
class GaussianSteps:
    """(1 + popsize) random search: ``popsize`` Gaussian steps of size ``sigma`` around the best
    point so far, along the coordinates where ``free`` (None: all)."""

    popsize: int
    sigma: float
    seed: int = 0
    free: np.ndarray | None = dataclasses.field(default=None, compare=False)

    def init(self, x0, value: float = np.inf) -> GaussianState:
        return GaussianState(np.array(x0, np.float64), np.float64(value), _words(np.random.default_rng(self.seed)))

    def ask(self, s: GaussianState) -> tuple[np.ndarray, GaussianState]:
        rng = _generator(s.rng)
        steps = rng.standard_normal((self.popsize, s.centre.size))
        X = s.centre[None] + self.sigma * steps * (1 if self.free is None else self.free)
        return X, s._replace(rng=_words(rng))

    def tell(self, s: GaussianState, X, values) -> GaussianState:
        f = np.asarray(values, np.float64)
        i = int(np.argmin(f))
        if f[i] < s.best:
            return s._replace(centre=np.array(X[i], np.float64), best=np.float64(f[i]))
        return s


def _words(rng: np.random.Generator) -> np.ndarray:
    """A PCG64 Generator's state as six uint64 words (its 128-bit state and increment in two
    words each, the buffered 32 bits' flag and value)."""
    st = rng.bit_generator.state
    mask = (1 << 64) - 1
    s, inc = st["state"]["state"], st["state"]["inc"]
    return np.array([s >> 64, s & mask, inc >> 64, inc & mask, st["has_uint32"], st["uinteger"]], np.uint64)


def _generator(words: np.ndarray) -> np.random.Generator:
    w = [int(x) for x in np.asarray(words, np.uint64)]
    if len(w) != 6:
        raise ValueError(f"a random stream's state is 6 words, got {len(w)}")
    bg = np.random.PCG64()
    bg.state = {
        "bit_generator": "PCG64",
        "state": {"state": (w[0] << 64) | w[1], "inc": (w[2] << 64) | w[3]},
        "has_uint32": w[4],
        "uinteger": w[5],
    }
    return np.random.Generator(bg)


# ------------------------------------------------------------------ projected gradient


class AdamState(NamedTuple):
    x: np.ndarray  # (S, n) the points, in the box
    opt: Any  # optax's Adam state, one per point (its count (S,), moments (S, n))


@dataclasses.dataclass(frozen=True)
class ProjectedAdam:
    """optax's Adam on S points at once, each its own moments and step count, every step
    clipped into the box [lo, hi]: projected gradient descent."""

    learning_rate: float
    lo: float = 0.0
    hi: float = 1.0

    @property
    def _tx(self):
        return optax.adam(self.learning_rate)

    def init(self, x0) -> AdamState:
        x = np.array(x0, np.float64)
        with jax.enable_x64(True):
            opt = jax.vmap(self._tx.init)(jnp.asarray(x))
        return AdamState(x, _host(opt))

    def ask(self, s: AdamState) -> tuple[np.ndarray, AdamState]:
        return s.x, s

    def tell(self, s: AdamState, X, values, grad, move=None) -> AdamState:
        """An Adam step of every point on ``grad`` (S, n) (the gradient of ``values`` at X, the
        points ``ask`` gave); only the points where ``move`` (S,) (None: all) take theirs."""
        with jax.enable_x64(True):
            g = jnp.asarray(np.asarray(grad, np.float64))
            updates, opt = jax.vmap(self._tx.update)(g, s.opt, jnp.asarray(s.x))
            x = np.clip(np.asarray(optax.apply_updates(jnp.asarray(s.x), updates)), self.lo, self.hi)
        if move is not None:
            x = np.where(np.asarray(move)[:, None], x, s.x)
        return AdamState(x, _host(opt))

    def restart(self, s: AdamState, rows, x_new) -> AdamState:
        """The points ``rows`` begin again from ``x_new`` with fresh moments."""
        rows = np.asarray(rows)
        x = s.x.copy()
        x[rows] = x_new
        with jax.enable_x64(True):
            fresh = _host(jax.vmap(self._tx.init)(jnp.asarray(x)))
        keep = np.ones(len(x), bool)
        keep[rows] = False
        rows_of = lambda a: keep.reshape((-1,) + (1,) * (a.ndim - 1))  # noqa: E731
        opt = jax.tree_util.tree_map(lambda a, b: np.where(rows_of(a), a, b), s.opt, fresh)
        return AdamState(x, opt)


def _host(tree):
    return jax.tree_util.tree_map(np.asarray, tree)
