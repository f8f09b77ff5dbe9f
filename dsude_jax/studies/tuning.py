"""Gain tuning through the simulator, inside the stability constraints.

- ``Constraint55``: an unconstrained parameterization z (8 x 3 reals) onto
  exactly the gains where (55) holds with a relative margin m:
    k1, k2, k3, Tf1, Tf2, Tfa = exp(z)                       (all > 0)
    Ts2 = (1 - m) sigmoid(z) (Tf1 + 1/k1)                    (Tf1 + 1/k1 > Ts2)
    Ts3 = (1 - m) sigmoid(z) / (2 (1/Tf2 + k2))              (1/Ts3 > 2 (1/Tf2 + k2))
  so no step can leave (55). Logs make steps scale-free in time constants
  that span decades.
- ``LossWeights``, ``sample_loss``: the loss of one airframe's run over the
  whole response (RMS, overshoot, peak after the switch, IAE, effort, command
  rate), and a damping floor on the delay-aware loop's dominant modes.
- ``tuning_members``: the nominal airframe and K airframes of an
  ``uncertainty.Population`` (sensor noise included), each gain set's members.
- ``Guard``: airframes held to a margin of closeness to failing by a hinge (the
  robust loop's adversarial members, found by ``studies.worst``), in a program of
  their own at the worst-case search's scenario.
- ``Tuner``: the problem (loss over the members, gradient, admissibility:
  every run OK and the nominal one not oscillating, delay-aware stable and
  damped on the nominal airframe and at the worst corner (slowest actuator,
  longest dead time, at least 1.5x td), resolved at dt) and its gradient
  method: optax steps on many starts at once, a rejected candidate undone and
  its step halved.
- ``CMASearch``, ``RandomSearch``: gradient-free methods on the same problem
  (``search.CMAES``, ``search.GaussianSteps``: the ask/tell methods the
  worst-case search shares);
  ``HybridSearch`` (the tune job's default): CMA-ES, then gradient steps from
  its best points. ``benchmarks/tuners.py`` compares them at equal wall time.
"""

from __future__ import annotations

import dataclasses
from typing import Any, NamedTuple

import jax
import jax.numpy as jnp
import numpy as np
import optax

from ..model.controllers import DSUDEGains, PIDGains, resolve
from ..sim.arrays import pad_rows
from ..sim.metrics import OK, Metrics
from ..sim.rollout import Options, batch_layout, evaluate
from ..sim.scenario import Scenario, loop_rate, stiff_limit
from ..validation import DSUDEInputError, channels
from . import search
from . import stability as st
from .montecarlo import max_delay_steps
from .uncertainty import Population, apply, sample_batch

POSITIVE = ("k1", "Tf1", "k2", "Tf2", "k3", "Tfa")


@dataclasses.dataclass(frozen=True)
class Constraint55:
    """The (55)-by-construction map z -> gains, and its inverse. margin in [0, 1)."""

    margin: float = 0.05
    gains_cls = DSUDEGains

    def gains(self, z: DSUDEGains) -> DSUDEGains:
        pos = {f: jnp.exp(getattr(z, f)) for f in POSITIVE}
        ts2 = (1 - self.margin) * jax.nn.sigmoid(z.Ts2) * (pos["Tf1"] + 1 / pos["k1"])
        ts3 = (1 - self.margin) * jax.nn.sigmoid(z.Ts3) / (2 * (1 / pos["Tf2"] + pos["k2"]))
        return DSUDEGains(Ts2=ts2, Ts3=ts3, **pos)

    def params(self, g: DSUDEGains) -> DSUDEGains:
        """Inverse map; the gains must satisfy (55) with this margin."""
        g = DSUDEGains(*g).per_channel()
        f2 = g.Ts2 / ((1 - self.margin) * (g.Tf1 + 1 / g.k1))
        f3 = g.Ts3 * 2 * (1 / g.Tf2 + g.k2) / (1 - self.margin)
        for name, f in (("Ts2", f2), ("Ts3", f3)):
            if np.any((f <= 0) | (f >= 1)):
                raise DSUDEInputError(
                    f"gains.{name}: outside (55) with margin {self.margin:g}; "
                    f"fraction of its bound = {np.max(f):.3g} (allowed (0, 1))"
                )
        logit = lambda f: np.log(f) - np.log1p(-f)  # noqa: E731
        return DSUDEGains(Ts2=logit(f2), Ts3=logit(f3), **{f: np.log(getattr(g, f)) for f in POSITIVE})


@dataclasses.dataclass(frozen=True)
class LogGains:
    """For controllers without (55) (cascaded PID): gains = exp(z), so they stay positive and
    steps are scale-free; fields that may be infinite (``MAY_BE_INF``, e.g. u_max) are held fixed."""

    gains_cls: type = PIDGains

    def gains(self, z):
        fixed = getattr(self.gains_cls, "MAY_BE_INF", ())
        return self.gains_cls(
            *(jax.lax.stop_gradient(v) if f in fixed else jnp.exp(v) for f, v in zip(self.gains_cls._fields, z))
        )

    def params(self, g):
        g = g.per_channel()
        fixed = getattr(self.gains_cls, "MAY_BE_INF", ())
        for f, v in zip(g._fields, g):
            if f not in fixed and np.any(v <= 0):
                raise DSUDEInputError(f"gains.{f}: must be > 0 to be tuned (log scale), got {np.min(v):g}")
        return self.gains_cls(*(v if f in fixed else np.log(v) for f, v in zip(g._fields, g)))


class LossWeights(NamedTuple):
    """Weights of the tuning loss. Per airframe, in degrees where the term is an angle:

        sum_c channels[c] RMS_c                 14-16 s RMS (the scenario's rms_window) [deg]
      + overshoot  sum_c overshoot_c            largest |e| after e first changes sign [deg]
      + peak       sum_c peak_c                 largest |e| after the scenario's peak_after [deg]
                                                (the tune job sets 8 s: the peak after the switch)
      + iae        sum_c IAE_c / T              mean |e| over the whole run [deg]
      + effort     sum_c sqrt(effort_c / T)     RMS command [N m]
      + rate       sum_c TV(u_a)_c / T          mean |du_a/dt| [N m/s] (noise chatter shows here)
      + cap_weight sum_c max(0, x_c / cap_c - 1)  for x = peak, RMS, with peak_cap / rms_cap [deg],
                                                and on the nominal airframe alone nominal_rms_cap

    a failed airframe (diverged, left the domain) costs ``fail`` instead; and per gain set

      + damping    sum_c sum_modes [max(0, damping_floor - zeta) + max(0, corner_floor - zeta_corner)]
      + slow       sum_c sum_modes max(0, Re s - slow_floor)   [1/s]

    over the dominant modes of the delay-aware linear loop at the nominal Ta, td
    and at the worst corner (``Tuner.corner``: the slowest plant actuator, the
    longest dead time), ``stability.damping_hinge``; the slow term keeps the
    slowest modes off the admissibility bound ``Tuner.alpha_max`` smoothly, where
    a rejection would stop a gradient step dead. These defaults are the tune job's
    (``cli.tune.TUNING`` takes them from here).
    """

    channels: tuple = (1.0, 1.0, 1.5)
    overshoot: float = 0.05
    peak: float = 0.05
    iae: float = 0.2
    effort: float = 0.02
    rate: float = 1e-4
    damping: float = 10.0
    damping_floor: float = 0.35
    corner_floor: float = 0.12
    slow: float = 10.0
    slow_floor: float = -0.27
    fail: float = 100.0
    peak_cap: tuple | None = None
    rms_cap: tuple | None = None
    nominal_rms_cap: tuple | None = None  # on the nominal airframe only (member 0) [deg]
    cap_weight: float = 10.0


def sample_loss(m: Metrics, w: LossWeights, T: float, nominal=None) -> jax.Array:
    """Per-sample loss (B,) from batched metrics, the airframe terms of ``LossWeights``.

    ``nominal`` (B,) marks the samples that are the nominal airframe, which alone
    carry the ``nominal_rms_cap`` hinge (default: sample 0 of an unbatched run).
    A failed sample's metrics are inf; they are masked before any arithmetic (with a
    value whose derivative is finite) so that neither the loss nor its gradient is NaN.
    """
    ok = m.status == OK
    okc = ok[:, None]
    safe = lambda x, fill=0.0: jnp.where(okc, x, fill)  # noqa: E731
    value = jnp.sum(jnp.asarray(w.channels)[None, :] * jnp.degrees(safe(m.rms)), -1)
    for weight, x in (
        (w.overshoot, jnp.degrees(safe(m.overshoot))),
        (w.peak, jnp.degrees(safe(m.peak))),
        (w.iae, jnp.degrees(safe(m.iae)) / T),
        (w.rate, safe(m.rate) / T),
    ):
        if weight:
            value += weight * jnp.sum(x, -1)
    if w.effort:
        # sqrt of a masked 0 would have an infinite derivative: mask with 1 instead.
        value += w.effort * jnp.sum(jnp.where(okc, jnp.sqrt(safe(m.effort, 1.0) / T), 0.0), -1)
    for cap, x in ((w.peak_cap, m.peak), (w.rms_cap, m.rms)):
        if cap is not None:
            excess = jnp.maximum(jnp.degrees(safe(x)) / jnp.asarray(cap)[None, :] - 1.0, 0.0)
            value += w.cap_weight * jnp.sum(excess, -1)
    if w.nominal_rms_cap is not None:
        excess = jnp.maximum(jnp.degrees(safe(m.rms)) / jnp.asarray(w.nominal_rms_cap)[None, :] - 1.0, 0.0)
        mark = jnp.ones(ok.shape, bool) if nominal is None else jnp.asarray(nominal)
        value += jnp.where(mark, w.cap_weight * jnp.sum(excess, -1), 0.0)
    return jnp.where(ok, value, w.fail)


def tuning_members(sc: Scenario, pop: Population, K: int, seed: int = 0, extra=None) -> Scenario:
    """The airframes a gain set is scored on: member 0 the nominal ``sc`` (no random
    inputs), members 1..K samples 0..K-1 of ``pop`` with ``seed`` (``uncertainty``: the
    plant takes the draws, the controller keeps sc's nominal model), then the airframes
    of ``extra`` (draws {field: (A, 3)} with the population's fields, noise keys (A, 2):
    adversarial members, ``studies.worst``). One batched Scenario."""
    if not isinstance(K, int) or K < 1:
        raise DSUDEInputError(f"tuning.population: must be an integer >= 1 (airframes), got {K!r}")
    pop.check(sc)
    draws, keys = sample_batch(pop, sc, seed, np.arange(K))
    if extra is not None:
        more, more_keys = extra
        if set(more) != set(draws):
            raise DSUDEInputError(f"tuning_members: extra members need the fields {sorted(draws)}, got {sorted(more)}")
        draws = {f: np.concatenate([v, np.asarray(more[f], np.float64)]) for f, v in draws.items()}
        keys = np.concatenate([keys, np.asarray(more_keys, keys.dtype)])
    tau_d = sc.disturbance()
    nominal = {}
    for f, v in draws.items():
        x = getattr(tau_d, f.split(".", 1)[1]) if f.startswith("tau_d.") else getattr(sc, f)
        nominal[f] = np.broadcast_to(np.asarray(channels(x, f), np.float64), (1, v.shape[1]))
    merged = {f: np.concatenate([nominal[f], v]) for f, v in draws.items()}
    keys = np.concatenate([np.zeros((1, keys.shape[1]), keys.dtype), keys])
    return apply(sc.replace(max_delay_steps=max_delay_steps(pop, sc, sc.dt)), merged, keys)


class Guard(NamedTuple):
    """Airframes the gains are held to a margin on: the robust loop's adversarial members (the
    worst airframes a search found, ``studies.worst``), run as that search runs them.

    Each airframe's closeness to failing (``worst.closeness``: the peak |error| after the
    scenario's peak_after over ``limit``, channels combined) adds
    ``weight * clip(closeness - margin, 0, cap)`` to a gain set's loss: a hinge, so that an
    airframe already inside the margin costs nothing and the typical airframe is not traded
    for it, as it would be in the members' mean; capped, because a run that spins or
    oscillates far past the limit has no gradient worth following (its peak is chaotic in the
    gains) and should rank as a clear failure, not as a thousand of them. A gain set on which
    one of them diverges is not admissible. ``active`` (A,) marks the airframes in use; the
    others pad the batch to a fixed size, so that the rounds of a robust loop share one program.
    ``block`` airframes run in one call of that program (None: all at once), and a block with no
    active airframe is not run: the first rounds' few airframes do not pay for the whole batch."""

    scenario: Scenario  # A airframes in one batch (``uncertainty.apply``) at the search's dt, T, peak_after
    limit: float  # the peak that fails [rad]
    margin: float = 0.75
    weight: float = 20.0
    active: Any = None  # (A,) bool; None: all
    cap: float = 1.0  # the hinge's largest value per airframe, over weight (closeness margin + cap and above)
    block: int | None = None  # airframes a call (the last block padded by inactive copies); None: all

    @property
    def blocks(self) -> list[int]:
        """The blocks (by index) that hold an active airframe: the ones a step runs."""
        n, B = self.size, self.block or self.size
        active = np.ones(n, bool) if self.active is None else np.asarray(self.active, bool)
        return [b for b in range(-(-n // B)) if active[b * B : (b + 1) * B].any()]

    @property
    def size(self) -> int:
        """The airframes in the batch, padding included."""
        return _members(self.scenario)


def _airframe_rows(leaves: list) -> list[int]:
    """Which of a batched scenario's leaves hold one row per airframe (the 2-D ones)."""
    return [i for i, x in enumerate(leaves) if np.ndim(x) == 2]


def _members(sc: Scenario) -> int:
    """The number of airframes in a (possibly batched) scenario: 1 if unbatched."""
    return max((np.shape(x)[0] for x in jax.tree_util.tree_leaves(sc) if np.ndim(x) == 2), default=1)


OPTIMIZERS = ("adam", "adamw", "sgd", "lion", "rmsprop", "adabelief")  # optax's, by name

# Collocation nodes of the delay-aware loop's roots in the tuner (its linear checks and its
# damping term alike). The dominant roots converge spectrally (docs/stability.md): at 8 nodes
# the rightmost root agrees with 16's to 2e-5 1/s (16 with 24: 4e-5) and the least damping
# ratio to 2e-8 (``test_tuning``), and the eigenvalues of a CMA-ES step's 16 candidates x 3
# channels x 2 loops, O(n^3) in the generator's n = 8 (nodes + 1), cost (9/13)^3 of 12 nodes'.
NODES = 8


class TuneState(NamedTuple):
    """Everything a gradient run needs to continue exactly: per-start parameters, optimizer state, step sizes."""

    z: Any  # gains class of (S, 3) unconstrained parameters
    opt_state: Any
    lr_scale: np.ndarray  # (S,) backtracking factor per start
    step: int
    best_z: Any
    best_loss: np.ndarray  # (S,)
    # (per-start loss, metrics, gradient) at z: a cache, not checkpointed (a resumed
    # run recomputes it, the same values: one evaluation per start, deterministic).
    at_z: Any = None


@dataclasses.dataclass
class Tuner:
    """The tuning problem (loss, gradient, admissibility) and its gradient method (optax).

    ``scenario`` is one airframe, or a batch of members from ``tuning_members``
    (member 0 the nominal airframe). A gain set's loss is
    ``nominal_weight * loss_0 + aggregate(loss_1..K)`` (the mean, or with
    ``risk="cvar"`` the mean of the worst 1 - cvar_alpha share) plus the damping
    term; on one airframe, that airframe's loss plus the damping term; with a
    ``guard``, plus its airframes' hinges at the margin (``Guard``). A gain
    set is admissible when every member's (and guard airframe's) run is OK and the nominal one converged
    (``simulated_ok``: no oscillation above ``oscillation_tol`` after peak_after) and, for
    controllers with a rate analysis (DSUDE, RDSUDE), the delay-aware linear loop
    about hover (the plant of member 0, the controller with its nominal model)
    has its rightmost root below ``alpha_max`` and its dominant modes a damping
    ratio of at least ``damping_min``, and at the worst corner (``corner``: plant
    Ta, td and J) the rightmost root below ``alpha_max`` and a damping ratio of at
    least ``corner_damping_min``,
    and its fastest mode resolved at dt.

    Every program runs all (gain set, member) pairs as one batch sharded over the
    local devices, each sample's loss and gradient its own (no collective: an
    all-reduce over XLA CPU host devices has hung); the members are combined on
    the host.
    """

    scenario: Scenario
    constraint: Any = None  # Constraint55() for DSUDE-gain controllers, LogGains otherwise
    weights: LossWeights = LossWeights()
    optimizer: str = "adam"
    learning_rate: float = 0.02
    schedule: str = "constant"  # or "cosine"
    steps: int = 140  # the schedule's length
    clip: float = 1.0
    controller: str = "dsude"
    # Reject candidates whose delay-aware rightmost root about hover exceeds this [1/s] (a 4 s
    # time constant). A local verdict: with damping_min it rejects the lightly damped loops that
    # fail along the reference, and the simulated verdict the rest (docs/stability.md).
    alpha_max: float = -0.25
    oscillation_tol: float | None = float(np.radians(3.0))  # nominal peak |error| after peak_after [rad]
    damping_min: float = 0.3  # reject candidates whose dominant modes are less damped than this
    delay_factor: float = 1.5  # and those unstable at this multiple of the nominal td
    # The worst corner (plant Ta [s], td [s], J_nom / J) the linear loop must also be stable
    # at, with its dominant modes damped at least corner_damping_min; None: the members'
    # largest plant Ta, max(largest td, delay_factor x nominal td) and largest J_nom / J.
    corner: tuple | None = None
    corner_damping_min: float = 0.08
    risk: str = "mean"  # over members 1..K: "mean" or "cvar"
    cvar_alpha: float = 0.8
    nominal_weight: float = 1.0  # weight of member 0 (the nominal airframe) in a batch of members
    devices: Any = None  # default: every local device
    options: Any = None  # rollout.Options of every simulation (default Options())
    guard: Guard | None = None  # airframes held to a margin (the robust loop's), in a program of their own

    def __post_init__(self):
        self._check_settings()
        lr = (
            optax.cosine_decay_schedule(self.learning_rate, max(self.steps, 1))
            if self.schedule == "cosine"
            else self.learning_rate
        )
        self.tx = optax.chain(optax.clip_by_global_norm(self.clip), getattr(optax, self.optimizer)(lr))
        self._devices = list(self.devices or jax.local_devices())
        self.K = _members(self.scenario)
        self.A = 0 if self.guard is None else self.guard.size
        self.B = 0 if self.guard is None else min(self.guard.block or self.A, self.A)  # airframes a guard call
        self._programs = {}
        self._guard_fns = None  # the guard's programs: one pair for every shape (``_guard_program``)
        sc = self.scenario
        first = lambda x: np.asarray(x, np.float64)[0] if np.ndim(x) == 2 else np.asarray(x, np.float64)  # noqa: E731
        # The controller's nominal model is shared by every member; member 0 is the nominal airframe.
        J_nom, Ta_nom, _ = sc.nominal()
        self._Ta_nom = np.asarray(channels(first(Ta_nom), "Ta"), np.float64)
        J = np.asarray(channels(sc.J, "J"), np.float64)
        J_nom = np.asarray(channels(first(J_nom), "J"), np.float64)
        self._plant0 = (
            np.asarray(channels(first(sc.Ta), "Ta"), np.float64),
            J_nom / (J[0] if J.ndim == 2 else J),
        )
        self._td0 = float(np.ravel(first(sc.td))[0])
        td_hi = max(float(np.max(np.asarray(sc.td))), self.delay_factor * self._td0)
        Ta_hi = float(np.max(np.asarray(sc.Ta)))
        r_hi = float(np.max(J_nom / J))
        corner = tuple(float(x) for x in self.corner) if self.corner else (Ta_hi, td_hi, r_hi)
        self._corner = corner + (1.0,) * (3 - len(corner))
        ctrl = resolve(self.controller)
        self._linearized = ctrl.has_rates
        if self._linearized and sc.xi_source != "measured":
            raise DSUDEInputError(
                'Scenario.xi_source: tuning checks the linear loop, which models a measured xi; got "model"'
            )

        self._mats_pull = None  # the damping term's pullback (None: no damping term)
        if self._linearized and (self.weights.damping or self.weights.slow):
            self._mats_pull = self._matrices_pullback(ctrl)

    def _check_settings(self) -> None:
        """The settings' checks, before anything is traced; the constraint's default for the controller."""
        cls = resolve(self.controller).gains_cls
        if self.constraint is None:
            self.constraint = Constraint55() if resolve(self.controller).has_55 else LogGains(cls)
        if self.constraint.gains_cls is not cls:
            raise DSUDEInputError(f"constraint: {type(self.constraint).__name__} does not map to {cls.__name__}")
        if self.optimizer not in OPTIMIZERS:
            raise DSUDEInputError(f"optimizer: unknown {self.optimizer!r}; choose one of {', '.join(OPTIMIZERS)}")
        if not self.learning_rate > 0:
            raise DSUDEInputError(f"learning_rate: allowed range (0, inf), got {self.learning_rate!r}")
        if self.schedule not in ("constant", "cosine"):
            raise DSUDEInputError(f"schedule: unknown {self.schedule!r}; choose constant or cosine")
        if self.risk not in ("mean", "cvar"):
            raise DSUDEInputError(f"risk: unknown {self.risk!r}; choose mean or cvar")
        if not 0 <= self.cvar_alpha < 1:
            raise DSUDEInputError(f"cvar_alpha: allowed range [0, 1), got {self.cvar_alpha!r}")

    def _matrices_pullback(self, ctrl):
        """The pullback, compiled, of the loop matrices (nominal airframe, worst corner) of the
        gain sets in z, (S, 3, n, n): the damping and slow-mode terms' gradient in z."""
        Ta_nom = jnp.asarray(self._Ta_nom, jnp.float32)
        Tp0, r0 = (jnp.asarray(x, jnp.float32) for x in self._plant0)

        def mats(z):
            """The loop matrices (nominal airframe, worst corner) of the gain sets in z, (S, 3, n, n)."""
            g = self.constraint.gains(z)
            S = g.k1.shape[0]
            flat = DSUDEGains(*(jnp.broadcast_to(v, (S, 3)).reshape(-1) for v in g))
            per = lambda x: jnp.broadcast_to(x.astype(flat.k1.dtype), (S, 3)).reshape(-1)  # noqa: E731
            Ta = per(Ta_nom)
            Tp, r = jnp.full_like(Ta, self._corner[0]), jnp.full_like(Ta, self._corner[2])
            out = st.loop_jacobians(ctrl, flat, Ta, per(Tp0), per(r0)) + st.loop_jacobians(ctrl, flat, Ta, Tp, r)
            return tuple(a.reshape((S, 3) + a.shape[-2:]) for a in out)

        def pull(z, cot):
            out, vjp = jax.vjp(mats, z)
            return vjp(tuple(c.astype(o.dtype) for c, o in zip(cot, out)))[0]

        return jax.jit(pull)

    # ------------------------------------------------------------ the loss, on the host

    def _program(self, S_pad: int):
        """The jitted per-sample loss with its vjp, and alone, for S_pad gain sets on all members."""
        if S_pad not in self._programs:
            K = self.K
            sc = self.scenario
            if K > 1:  # sample s K + k: gain set s on member k
                sc = jax.tree_util.tree_map(
                    lambda x: np.tile(x, (S_pad,) + (1,) * (np.ndim(x) - 1)) if np.ndim(x) == 2 else x, sc
                )

            nominal = np.tile(np.arange(K) == 0, S_pad)

            def per_sample(zrep):
                m = evaluate(sc, self.constraint.gains(zrep), self.controller, self._devices, self.options)
                return sample_loss(m, self.weights, sc.T, nominal), m

            def at(zrep):
                per, pull, m = jax.vjp(per_sample, zrep, has_aux=True)
                (grads,) = pull(jnp.ones_like(per))
                return per, m, grads

            self._programs[S_pad] = (jax.jit(at), jax.jit(per_sample))
        return self._programs[S_pad]

    def _guard_program(self):
        """The jitted hinge of every (gain set, guard airframe) pair (``Guard``) and its vjp; None
        without a guard. The airframes (the scenario's per-airframe rows) and ``active`` are
        arguments, not constants, so that ``hold`` swaps in the next round's set without a compile.
        Built once: the guard runs on the unpadded gain sets, whatever the members' padding."""
        if self.guard is None or self._guard_fns is not None:
            return self._guard_fns
        from .worst import closeness

        gd = self.guard
        leaves, treedef = jax.tree_util.tree_flatten(gd.scenario)
        rows = _airframe_rows(leaves)

        def hinge(zrep, per_airframe, active):
            full = list(leaves)
            for i, x in zip(rows, per_airframe):
                full[i] = x
            sc = jax.tree_util.tree_unflatten(treedef, full)
            m = evaluate(sc, self.constraint.gains(zrep), self.controller, self._devices, self.options)
            c = closeness(m, "peak", gd.limit)
            return jnp.where(active, gd.weight * jnp.clip(c - gd.margin, 0.0, gd.cap), 0.0), (c, m.status)

        def at(zrep, per_airframe, active):
            h, pull, aux = jax.vjp(lambda z: hinge(z, per_airframe, active), zrep, has_aux=True)
            (grads,) = pull(jnp.ones_like(h))
            return h, aux, grads

        self._guard_fns = jax.jit(at), jax.jit(hinge)
        return self._guard_fns

    def _guard_args(self, S: int, b: int = 0) -> tuple:
        """The guard program's data for S gain sets and the airframes of block b (``Guard.block``;
        the last block padded by inactive copies of its first): each per-airframe row of the
        guard's scenario and ``active``, tiled once per gain set and padded on the host to
        ``_guard_batch`` (as ``_pad`` does the members' batch: padding inside a sharded program
        takes collectives)."""
        gd, A, B = self.guard, self.A, self.B
        idx = np.arange(b * B, (b + 1) * B)
        real = idx < A
        idx = np.where(real, idx, b * B)
        extra = self._guard_batch(S) - S * B
        leaves = jax.tree_util.tree_leaves(gd.scenario)
        per = [pad_rows(np.tile(np.asarray(leaves[i])[idx], (S, 1)), extra) for i in _airframe_rows(leaves)]
        active = (np.ones(A, bool) if gd.active is None else np.asarray(gd.active, bool))[idx] & real
        return per, np.concatenate([np.tile(active, S), np.zeros(extra, bool)])

    def hold(self, guard: Guard) -> None:
        """Hold the gains to another set of airframes of the same batch (the robust loop's next
        round): the compiled programs are kept; only the airframes and ``active`` change."""
        if self.guard is None or guard.size != self.A:
            raise DSUDEInputError(f"guard: a Tuner holds another set of {self.A} airframes, got {guard.size}")
        (old, old_def), (new, new_def) = (jax.tree_util.tree_flatten(g.scenario) for g in (self.guard, guard))
        # the programs hold the old set's shared leaves as constants: only the per-airframe rows may differ
        rows = set(_airframe_rows(old))
        same = old_def == new_def and all(
            np.array_equal(a, b) for i, (a, b) in enumerate(zip(old, new)) if i not in rows
        )
        if not same or (guard.limit, guard.margin, guard.weight, guard.cap, guard.block) != (
            self.guard.limit, self.guard.margin, self.guard.weight, self.guard.cap, self.guard.block
        ):  # fmt: skip
            raise DSUDEInputError(
                "guard: another set of airframes at the same scenario, limit, margin, weight, cap and block"
            )
        self.guard = guard

    @property
    def fail_score(self) -> float:
        """What an inadmissible candidate scores: ``weights.fail``, and with a guard its largest
        possible hinge sum besides, so that it ranks below every admissible one, hinges and all."""
        gd = self.guard
        return self.weights.fail + (0.0 if gd is None else gd.weight * gd.cap * gd.size)

    def _guard_batch(self, S: int) -> int:
        """The guard program's batch for S gain sets: S x B (a block), padded to the devices' layout."""
        return batch_layout(S * self.B, self._devices, (self.options or Options()).cpu_chunk)[0]

    def _guard_rows(self, z, S: int):
        """Each of the S gain sets of z once per airframe of a guard block, padded to ``_guard_batch``."""
        extra = self._guard_batch(S) - S * self.B
        return type(z)(*(pad_rows(np.repeat(np.asarray(v), self.B, axis=0), extra) for v in z))

    def _pad(self, S: int) -> int:
        """Gain sets padded so that the batch (gain sets x members) divides the devices and fills
        the CPU chunks (``rollout.batch_layout``): padding inside a sharded program would take
        collectives. No padding where the members alone fill them (one start of the paper preset's
        32 members)."""
        n = len(self._devices)
        for cand in range(S, S + 64 * n):
            if batch_layout(cand * self.K, self._devices, (self.options or Options()).cpu_chunk)[0] == cand * self.K:
                return cand
        return -(-S // n) * n

    def _dispatch(self, z, grad: bool):
        """Start the per-sample programs on z (S gain sets), each gain set repeated once per member
        on the host: the forward on the gain sets padded (``_pad``) by repeating the last, the
        gradient in calls of one start's shape, the guard's on the S gain sets; not awaited
        (``_collect`` takes them)."""
        S = np.shape(z[0])[0]
        per_member = lambda z: type(z)(*(np.repeat(v, self.K, axis=0) for v in z)) if self.K > 1 else z  # noqa: E731
        if grad:
            # ``_pad(1)`` gain sets a call, the last call padded: the robust loop's Tuner, another
            # object with one start, then finds the program this one compiled in the compilation
            # cache (whose key is the program) instead of compiling its own.
            n = self._pad(1)
            calls = -(-S // n)
            zc = per_member(type(z)(*(pad_rows(np.asarray(v), calls * n - S) for v in z)))
            at, rows = self._program(n)[0], n * self.K
            out = [at(type(z)(*(v[i * rows : (i + 1) * rows] for v in zc))) for i in range(calls)]
        else:
            S_pad = self._pad(S)
            zp = type(z)(*(pad_rows(np.asarray(v), S_pad - S) for v in z))
            out = [self._program(S_pad)[1](per_member(zp))]
        held, guard = None, self._guard_program()
        if guard is not None:
            # the S gain sets, unpadded: the padding copies of the members' batch would double the guard's
            zg, fn = self._guard_rows(z, S), guard[0] if grad else guard[1]
            held = [(b, fn(zg, *self._guard_args(S, b))) for b in self.guard.blocks]
        return out, z if grad else None, S, held

    def _damping(self, lin, roots, z):
        """The damping term (S,) from the linear checks' loops (``_linearize``) and their roots
        (``_roots``), and, given z (the S gain sets), its gradient in z: the roots' sensitivity
        to the loop matrices (``stability.damping_hinge``) pulled back through the JAX program
        that builds them."""
        _, (A0, A1), (C0, C1) = lin
        w = self.weights
        nominal = dict(floor=w.damping_floor, alpha_floor=w.slow_floor, alpha_weight=w.slow, zeta_weight=w.damping)
        corner = dict(floor=w.corner_floor, zeta_weight=w.damping)
        if z is None:  # the values alone: no eigenvectors
            value = st.damping_penalty(roots[0], **nominal).sum(-1) + st.damping_penalty(roots[1], **corner).sum(-1)
            return value, None
        pn, dA0, dA1 = st.damping_hinge(A0, A1, self._td0, M=NODES, **nominal)
        pc, dC0, dC1 = st.damping_hinge(C0, C1, self._corner[1], M=NODES, **corner)
        cot = tuple(jnp.asarray(d) for d in (dA0, dA1, dC0, dC1))
        zj = type(z)(*(jnp.asarray(v) for v in z))
        return pn.sum(-1) + pc.sum(-1), [np.asarray(v) for v in self._mats_pull(zj, cot)]

    def _member_weights(self, per: np.ndarray) -> np.ndarray:
        """(S, K) weights of each member's loss in its gain set's loss (see the class docstring)."""
        S, K = per.shape
        if K == 1:
            return np.ones((S, 1))
        w = np.zeros((S, K))
        w[:, 0] = self.nominal_weight
        rest = per[:, 1:]
        if self.risk == "mean":
            w[:, 1:] = 1.0 / (K - 1)
        else:
            n_tail = max(1, int(np.ceil((1 - self.cvar_alpha) * (K - 1))))
            tail = np.argsort(rest, axis=1, kind="stable")[:, -n_tail:]
            np.put_along_axis(w[:, 1:], tail, 1.0 / n_tail, axis=1)
        return w

    def _collect(self, pending, lin, roots):
        """(loss (S,), metrics (S, ...), gradient (S, 3) or None) as numpy, the damping term from
        the linear checks' loops and roots (``_linearize``, ``_roots``). Each metric is the worst
        over the members but ``peak``: the nominal member's (member 0, no random inputs), whose
        run ``simulated_ok`` judges for oscillation as ``stability.simulate_verdict`` judges a
        scenario's."""
        outs, z, S, held = pending
        K = self.K
        damp = None if self._mats_pull is None else self._damping(lin, roots, z)
        out = jax.tree_util.tree_map(lambda *x: np.concatenate([np.asarray(a) for a in x]), *outs)
        per, m = np.asarray(out[0], np.float64), out[1]
        per = per.reshape(-1, K)[:S]
        w = self._member_weights(per)
        loss = np.sum(w * per, axis=1)
        by_member = lambda x: np.asarray(x).reshape((-1, K) + np.shape(x)[1:])[:S]  # noqa: E731
        worst = jax.tree_util.tree_map(lambda x: by_member(x).max(axis=1), m)
        worst = worst._replace(peak=by_member(m.peak)[:, 0])
        grads = None
        if len(out) == 3:
            cls = type(out[2])
            wg = w.reshape(S, K, *(1,) * (np.ndim(out[2][0]) - 1))
            grads = cls(*(np.sum(wg * np.asarray(v).reshape((-1, K) + np.shape(v)[1:])[:S], axis=1) for v in out[2]))
        if damp is not None:
            loss = loss + np.asarray(damp[0], np.float64)[:S]
            if grads is not None:
                grads = type(grads)(*(a + np.asarray(b)[:S] for a, b in zip(grads, damp[1])))
        if held is not None:
            loss, worst, grads = self._add_guard(held, S, loss, worst, grads)
        return loss, worst, grads

    def _add_guard(self, held, S: int, loss, worst, grads):
        """The guard's hinges (``held``: each run block's outputs) summed into each gain set's loss
        and gradient; a gain set on which a guard airframe failed gets that status (so
        ``simulated_ok`` refuses it)."""
        A, B = self.A, self.B
        active = np.ones(A, bool) if self.guard.active is None else np.asarray(self.guard.active, bool)
        for b, out in held:
            n = min(B, A - b * B)  # the block's airframes, its padding left out
            by = lambda x, n=n: np.asarray(x)[: S * B].reshape((S, B) + np.shape(x)[1:])[:, :n]  # noqa: E731
            h, (_, status) = out[0], out[1]
            loss = loss + by(h).astype(np.float64).sum(axis=1)
            status = np.where(active[None, b * B : b * B + n], by(status), OK).max(axis=1)
            worst = worst._replace(status=np.maximum(np.asarray(worst.status), status))
            if len(out) == 3:
                # a failed airframe's hinge is constant: its gradient row is 0 (non-finite rows too)
                g = [np.nan_to_num(by(v), nan=0.0, posinf=0.0, neginf=0.0).sum(axis=1) for v in out[2]]
                grads = type(grads)(*(x + y for x, y in zip(grads, g)))
        return loss, worst, grads

    def guard_closeness(self, z) -> np.ndarray:
        """(S, A) each guard airframe's closeness to failing for the S gain sets in z (``Guard``);
        NaN in the blocks that are not run (no active airframe)."""
        S, A, B = np.shape(z[0])[0], self.A, self.B
        at = self._guard_program()[0]  # the steps' program: no compile
        zg, c = self._guard_rows(z, S), np.full((S, A), np.nan)
        for b in self.guard.blocks:
            n = min(B, A - b * B)
            _, (cb, _), _ = at(zg, *self._guard_args(S, b))
            c[:, b * B : b * B + n] = np.asarray(cb, np.float64)[: S * B].reshape(S, B)[:, :n]
        return c

    def score(self, z, grad: bool = False):
        """(loss (S,), worst metrics, gradient in z or None, admissible (S,)) of S gain sets in
        z, on the host: what a step of any method needs of its candidates."""
        # The linear checks' JAX part goes first: queued behind the simulation on the
        # same device it would wait for it, and the numpy part with it.
        lin = self._linearize(self.constraint.gains(z))
        pending = self._dispatch(z, grad=grad)
        roots = self._roots(lin)  # numpy, while the simulation runs; the checks' and the damping term's
        lin_ok = self._linear_verdict(lin, np.shape(z[0])[0], roots)
        loss, m, g = self._collect(pending, lin, roots)
        return loss, m, g, self.simulated_ok(m) & lin_ok

    def loss(self, z):
        """(loss (S,), worst metrics) of S gain sets in z, on the host."""
        return self.score(z)[:2]

    def loss_and_grad(self, z):
        """(loss (S,), worst metrics, gradient in z) of S gain sets in z, on the host."""
        return self.score(z, grad=True)[:3]

    # ------------------------------------------------------------ admissibility

    def admissible(self, g, m) -> np.ndarray:
        """(S,) True where every member's run converged (``simulated_ok``) and the linear checks pass."""
        return self.simulated_ok(m) & self.linear_admissible(g)

    def simulated_ok(self, m) -> np.ndarray:
        """(S,) Every member's run is OK and the nominal airframe's does not oscillate: its peak
        |error| after the scenario's peak_after stays within ``oscillation_tol`` on every
        channel (``stability.simulate_verdict``'s "converged"; the other members, with sensor
        noise and their own airframes, are held to OK, as in the Monte Carlo runs). The linear
        checks are local, about hover; this is the verdict along the reference."""
        ok = np.asarray(m.status) == OK
        if self.oscillation_tol is not None:
            ok &= np.max(np.asarray(m.peak), axis=-1) <= self.oscillation_tol
        return ok

    def linear_admissible(self, g) -> np.ndarray:
        """(S,) The linear part of ``admissible`` (all True without DSUDE's linearization)."""
        return self._linear_verdict(self._linearize(g), np.shape(g[0])[0])

    def linear_checks(self, g) -> dict[str, np.ndarray]:
        """The linear checks one by one, each (S,) True where it passes (``linear_admissible`` is
        their conjunction), named as a report states them; empty without a rate analysis."""
        lin = self._linearize(g)
        return {} if lin is None else self._checks(lin)

    def _linearize(self, g):
        """The linear checks' JAX part: the candidates' loop matrices, the controller with its
        nominal model, on the nominal airframe and at the worst corner (``stability.loop_matrices``);
        None for a controller without a rate analysis (``Controller.rates``)."""
        if not self._linearized:
            return None
        g = DSUDEGains(*(np.asarray(v, np.float64) for v in g))
        Tp, _, r = self._corner
        Tp0, r0 = self._plant0
        c = self.controller
        return g, st.loop_matrices(g, self._Ta_nom, Tp0, r0, c), st.loop_matrices(g, self._Ta_nom, Tp, r, c)

    def _roots(self, lin):
        """The delay-aware roots of ``_linearize``'s loops at ``NODES`` nodes: (nominal, worst
        corner), each (S, 3, roots); None without a rate analysis."""
        if lin is None:
            return None
        _, (A0, A1), (C0, C1) = lin
        return st.loop_roots(A0, A1, self._td0, NODES), st.loop_roots(C0, C1, self._corner[1], NODES)

    def _checks(self, lin, roots=None) -> dict[str, np.ndarray]:
        """The linear checks' numpy part (eigenvalues: ``_roots``), from ``_linearize``."""
        g = lin[0]
        roots, corner = roots or self._roots(lin)
        sc = self.scenario
        rate = loop_rate(self.controller, g, self._Ta_nom, float(np.min(np.asarray(sc.Ta))))
        Ta, td, r = self._corner
        at = f"at the worst corner (Ta {Ta * 1e3:.0f} ms, td {td * 1e3:.0f} ms, J x {1 / r:.2f})"
        return {
            f"slowest mode below {self.alpha_max:g} 1/s": roots.real.max(-1).max(-1) < self.alpha_max,
            f"least damping ratio >= {self.damping_min:g}": st.least_damping(roots).min(-1) >= self.damping_min,
            f"slowest mode below {self.alpha_max:g} 1/s {at}": corner.real.max(-1).max(-1) < self.alpha_max,
            f"least damping ratio >= {self.corner_damping_min:g} {at}": (
                st.least_damping(corner).min(-1) >= self.corner_damping_min
            ),
            f"fastest mode resolved at dt = {sc.dt:g} s": sc.dt <= stiff_limit(sc.integrator, rate),
        }

    def _linear_verdict(self, lin, n: int, roots=None) -> np.ndarray:
        """The linear checks' conjunction for n candidates, from ``_linearize`` (and ``_roots``)."""
        if lin is None:
            return np.ones(n, bool)
        return np.logical_and.reduce(list(self._checks(lin, roots).values()))

    # ------------------------------------------------------------ gradient steps (optax)

    def stack(self, gains: list) -> Any:
        """Gain sets -> z of (S, ...) numpy (through the constraint's inverse)."""
        zs = [self.constraint.params(g) for g in gains]
        cls = self.constraint.gains_cls
        return cls(*(np.stack([np.asarray(getattr(zi, f), np.float32) for zi in zs]) for f in cls._fields))

    def init(self, starts: list) -> TuneState:
        return self.init_z(self.stack(starts))

    def init_z(self, z) -> TuneState:
        """A gradient run from the S points in z (unconstrained, (S, ...))."""
        z = type(z)(*(jnp.asarray(v) for v in z))
        at_z = self.loss_and_grad(z)
        # An inadmissible start is not a result (best_loss inf) until a step makes it one.
        ok = self.admissible(self.constraint.gains(z), at_z[1])
        best = np.where(ok, np.asarray(at_z[0]), np.inf)
        return TuneState(z, self.tx.init(z), np.ones(len(at_z[0])), 0, z, best, at_z)

    def restored(self, s: TuneState, like=None) -> TuneState:
        """A state read from a file (``checkpoint``) as the Tuner holds one: jax arrays for what it
        differentiates, numpy for its bookkeeping (``at_z`` recomputed at the next step)."""
        as_jax = lambda t: jax.tree_util.tree_map(jnp.asarray, t)  # noqa: E731
        return TuneState(
            as_jax(s.z), as_jax(s.opt_state), np.asarray(s.lr_scale), int(s.step), as_jax(s.best_z),
            np.asarray(s.best_loss),
        )  # fmt: skip

    def step(self, s: TuneState):
        """One optax step on every start; inadmissible candidates are undone. Returns (state, info).

        One simulation per step: the candidate's loss, which decides whether it is
        accepted, comes from the same pass that gives the gradient for the next step
        (``at_z``; a rejected start keeps the one at its old z). While it runs, numpy
        does the candidate's linear checks.
        """
        if s.at_z is None:  # resumed from a checkpoint
            s = s._replace(at_z=self.loss_and_grad(s.z))
        per, m, grads = s.at_z
        grads = jax.tree_util.tree_map(lambda x: jnp.nan_to_num(jnp.asarray(x)), grads)
        updates, opt_state = self.tx.update(grads, s.opt_state, s.z)
        # Backtracking acts on the step, not the gradient (Adam would undo a gradient scale).
        updates = jax.tree_util.tree_map(lambda u: u * s.lr_scale[:, None], updates)
        z_new = optax.apply_updates(s.z, updates)
        per_new, m_new, g_new, ok = self.score(z_new, grad=True)
        at_new = (per_new, m_new, g_new)
        mask = lambda a: ok.reshape((-1,) + (1,) * (np.ndim(a) - 1))  # noqa: E731
        z = jax.tree_util.tree_map(lambda a, b: jnp.where(mask(a), a, b), z_new, s.z)
        # on the host, in the precision _collect gives: a resumed run recomputes at_z so
        at_z = jax.tree_util.tree_map(lambda a, b: np.where(mask(a), np.asarray(a), np.asarray(b)), at_new, s.at_z)
        per_new = np.where(ok, np.asarray(per_new), np.asarray(per))
        lr_scale = np.where(ok, np.minimum(s.lr_scale * 1.1, 1.0), s.lr_scale * 0.5)
        better = per_new < s.best_loss
        best_z = jax.tree_util.tree_map(
            lambda a, b: jnp.where(better.reshape((-1,) + (1,) * (a.ndim - 1)), a, b), z, s.best_z
        )
        best_loss = np.where(better, per_new, s.best_loss)
        info = dict(loss=per_new, accepted=ok, metrics=m_new)
        return TuneState(z, opt_state, lr_scale, s.step + 1, best_z, best_loss, at_z), info

    def best(self, s):
        """(gains, loss) of the best admissible point so far (a TuneState or a SearchState)."""
        i = int(np.argmin(s.best_loss))
        g = self.constraint.gains(jax.tree_util.tree_map(lambda x: jnp.asarray(x[i : i + 1]), s.best_z))
        return self.constraint.gains_cls(*(np.asarray(v[0], np.float64) for v in g)), float(s.best_loss[i])


def slowed(g: DSUDEGains, s) -> DSUDEGains:
    """``g`` on an ``s`` times slower time scale: gains k / s, time constants T s (s broadcasts
    against the channels, (S, 1) gives S designs). An airframe whose Ta and td are s times
    longer has the loop of ``g`` with every root divided by s, and (55) holds for the slowed
    gains exactly where it holds for ``g`` (both sides of each inequality scale alike)."""
    g = g.per_channel()
    return DSUDEGains(*(v / s if f in ("k1", "k2", "k3") else v * s for f, v in zip(g._fields, g)))


# Time scales stable_designs tries: 1 to 8 in steps of 8 %.
DESIGN_SCALES = tuple(float(x) for x in np.geomspace(1.0, 8.0, 28))


def stable_designs(tuner: Tuner, g: DSUDEGains, scales=DESIGN_SCALES) -> list[tuple[float, DSUDEGains]]:
    """Every slowed ``g`` (``slowed``, over ``scales``) that passes ``tuner``'s linear checks on
    the nominal airframe and at the worst corner, least slowed first, as (scale, gains)."""
    s = np.asarray(scales, np.float64)[:, None]
    ok = tuner.linear_admissible(slowed(g, s))
    gs = slowed(g, s)
    return [(float(s[i, 0]), DSUDEGains(*(np.asarray(v[i]) for v in gs))) for i in np.flatnonzero(ok)]


# ---------------------------------------------------------------- gradient-free searches


class SearchState(NamedTuple):
    """A gradient-free search's state: the method's own (``search.CMAESState``,
    ``search.GaussianState``) and the best few admissible points so far (``top_loss``
    ascending, inf where none yet; ``top_z`` their flat z rows)."""

    sampler: Any
    step: int
    best_z: Any  # gains class of (1, ...) unconstrained parameters
    best_loss: np.ndarray  # (1,)
    top_loss: np.ndarray  # (keep,)
    top_z: np.ndarray  # (keep, n)
    free: np.ndarray  # (n,) the flat z entries searched; the others (PID's u_max = inf) fixed
    fixed: np.ndarray  # (n,) their values

    @property
    def top(self) -> np.ndarray:
        """The admissible points kept (k, n), best first."""
        return self.top_z[np.isfinite(self.top_loss)]


def _flat(z) -> np.ndarray:
    """z (gains class of (S, 3)) -> (S, n_fields * 3)."""
    return np.stack([np.asarray(v, np.float64) for v in z], axis=1).reshape(np.shape(z[0])[0], -1)


def _unflat(cls, X: np.ndarray):
    X = np.asarray(X, np.float32).reshape(len(X), len(cls._fields), -1)
    return cls(*(X[:, i] for i in range(len(cls._fields))))


@dataclasses.dataclass
class Search:
    """Shared part of the gradient-free methods: a ``search`` method's candidates scored by
    ``Tuner`` on the same loss and admissibility checks (an inadmissible candidate scores
    ``Tuner.fail_score``, and the method is told inf for it)."""

    tuner: Tuner
    popsize: int = 16
    sigma: float = 0.3  # step size in z (log-gains)
    seed: int = 0
    keep: int = 4  # admissible points kept in ``top``

    def score(self, X: np.ndarray, s: SearchState):
        """(loss with inadmissible = fail, accepted, worst metrics) of flat candidates X."""
        tn = self.tuner
        per, m, _, ok = tn.score(_unflat(tn.constraint.gains_cls, np.where(s.free, X, s.fixed)))
        return np.where(ok, per, tn.fail_score), ok, m

    def init(self, starts: list) -> SearchState:
        """The state at the best admissible start (the first start if none is)."""
        X = _flat(self.tuner.stack(starts))
        free = np.isfinite(X[0])
        fixed = np.where(free, 0.0, X[0])
        empty = (np.full(self.keep, np.inf), np.zeros((self.keep, X.shape[1])))
        s = SearchState(None, 0, None, np.array([np.inf]), *empty, free, fixed)
        L, ok, _ = self.score(np.where(free, X, 0.0), s)
        i = int(np.argmin(np.where(ok, L, np.inf))) if ok.any() else 0
        s = self._record(s, X[i : i + 1], L[i : i + 1], ok[i : i + 1])
        if s.best_z is None:
            s = s._replace(best_z=_unflat(self.tuner.constraint.gains_cls, X[i : i + 1]))
        x0 = np.where(free, X[i], 0.0)
        return s._replace(sampler=self._start(self._method(free, fixed), x0, float(L[i]) if ok[i] else np.inf))

    def step(self, s: SearchState):
        method = self._method(s.free, s.fixed)
        X, sampler = method.ask(s.sampler)
        L, ok, m = self.score(X, s)
        sampler = method.tell(sampler, X, self._told(L, ok))
        s = self._record(s._replace(sampler=sampler, step=s.step + 1), X, L, ok)
        return s, dict(loss=L, accepted=ok, metrics=m)

    def restored(self, s: SearchState, like: SearchState) -> SearchState:
        """A state read from a file (``checkpoint``), checked against ``like``, this
        configuration's: the same gains searched, and the method's own check."""
        if not (np.array_equal(s.free, like.free) and np.array_equal(s.fixed, like.fixed)):
            raise ValueError("it searches other gains than this configuration")
        return s._replace(step=int(s.step))

    def _record(self, s: SearchState, X, L, ok) -> SearchState:
        """``s`` with the admissible candidates among X kept in ``top`` and the best of all in best_z."""
        n_top = int(np.isfinite(s.top_loss).sum())
        loss = np.concatenate([s.top_loss[:n_top], np.asarray(L, np.float64)[ok]])
        Z = np.concatenate([s.top_z[:n_top], np.asarray(X, np.float64)[ok]])
        order = np.argsort(loss, kind="stable")[: self.keep]
        top_loss = np.full(self.keep, np.inf)
        top_z = np.zeros_like(s.top_z)
        top_loss[: len(order)], top_z[: len(order)] = loss[order], Z[order]
        s = s._replace(top_loss=top_loss, top_z=top_z)
        if len(order) and top_loss[0] < float(s.best_loss[0]):
            best_z = _unflat(self.tuner.constraint.gains_cls, np.where(s.free, top_z[0], s.fixed)[None])
            return s._replace(best_z=best_z, best_loss=np.array([top_loss[0]]))
        return s

    def best(self, s: SearchState):
        return self.tuner.best(s)


@dataclasses.dataclass
class CMASearch(Search):
    """CMA-ES (``search.CMAES``) in z, from the best admissible start, ``popsize`` candidates a step."""

    def _method(self, free, fixed) -> search.CMAES:
        fixed = {int(i): float(fixed[i]) for i in np.flatnonzero(~free)}
        m = getattr(self, "_cma", None)  # the same object from step to step: it keeps the strategy
        if m is None or m.fixed != fixed:
            self._cma = m = search.CMAES(self.popsize, self.sigma, self.seed, fixed=fixed)
        return m

    def _start(self, method, x0, value):
        return method.init(x0)

    def _told(self, L, ok):
        return L

    def restored(self, s: SearchState, like: SearchState) -> SearchState:
        s = super().restored(s, like)
        if len(s.sampler.asked) != s.step:
            raise ValueError(f"a CMA-ES history of {len(s.sampler.asked)} generations in {s.step} steps")
        self._method(s.free, s.fixed).strategy(s.sampler)  # replays it, or refuses
        return s

    def mean(self, s: SearchState) -> np.ndarray:
        return self._method(s.free, s.fixed).mean(s.sampler)


@dataclasses.dataclass
class RandomSearch(Search):
    """(1 + popsize) random search in z (``search.GaussianSteps``): Gaussian steps of size sigma
    around the best admissible point."""

    def _method(self, free, fixed) -> search.GaussianSteps:
        return search.GaussianSteps(self.popsize, self.sigma, self.seed, free=free)

    def _start(self, method, x0, value):
        return method.init(x0, value)

    def _told(self, L, ok):
        return np.where(ok, L, np.inf)


class HybridState(NamedTuple):
    search: SearchState
    grad: TuneState | None  # None during the sampling phase
    step: int

    @property
    def best_loss(self):
        if self.grad is None:
            return self.search.best_loss
        return np.minimum(self.grad.best_loss, self.search.best_loss[0])

    @property
    def best_z(self):
        if self.grad is None or float(self.search.best_loss[0]) <= float(np.min(self.grad.best_loss)):
            n = len(self.best_loss)
            return jax.tree_util.tree_map(lambda x: np.repeat(np.asarray(x), n, 0), self.search.best_z)
        return self.grad.best_z


@dataclasses.dataclass
class HybridSearch:
    """CMA-ES for ``sample_steps`` steps, then ``Tuner``'s gradient steps from its best ``keep``
    admissible points (one batch): the sampler finds the basin, the gradient descends in it."""

    tuner: Tuner
    sample_steps: int = 100
    popsize: int = 16
    sigma: float = 0.3
    seed: int = 0
    keep: int = 4

    def __post_init__(self):
        self.sampler = CMASearch(self.tuner, self.popsize, self.sigma, self.seed, self.keep)

    def init(self, starts: list) -> HybridState:
        return HybridState(self.sampler.init(starts), None, 0)

    def step(self, s: HybridState):
        if s.step < self.sample_steps:
            search, info = self.sampler.step(s.search)
            return HybridState(search, None, s.step + 1), info
        grad = s.grad
        if grad is None:
            tn = self.tuner
            X = s.search.top if len(s.search.top) else _flat(s.search.best_z)
            z = _unflat(tn.constraint.gains_cls, np.where(s.search.free, X, s.search.fixed))
            grad = tn.init_z(z)
        grad, info = self.tuner.step(grad)
        return HybridState(s.search, grad, s.step + 1), info

    def restored(self, s: HybridState, like: HybridState) -> HybridState:
        search = self.sampler.restored(s.search, like.search)
        return s._replace(search=search, grad=None if s.grad is None else self.tuner.restored(s.grad))

    def best(self, s: HybridState):
        return self.tuner.best(s)


METHODS = {"hybrid": HybridSearch, "adam": None, "cma": CMASearch, "random": RandomSearch}


def make_method(name: str, tuner: Tuner, **kw):
    """The tuning method by name: "hybrid" (CMA-ES then gradient steps), "adam" (gradient steps
    alone: the Tuner itself), "cma" or "random"; ``kw`` go to the search's constructor."""
    if name not in METHODS:
        raise DSUDEInputError(f"tuning.method: unknown {name!r}; choose one of {sorted(METHODS)}")
    return tuner if METHODS[name] is None else METHODS[name](tuner, **kw)
