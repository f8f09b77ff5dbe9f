"""Gain tuning by gradient descent through the simulator, inside the stability constraints.

- ``Constraint55``: an unconstrained parameterization z (8 x 3 reals) onto
  exactly the gains where (55) holds with a relative margin m:
    k1, k2, k3, Tf1, Tf2, Tfa = exp(z)                       (all > 0)
    Ts2 = (1 - m) sigmoid(z) (Tf1 + 1/k1)                    (Tf1 + 1/k1 > Ts2)
    Ts3 = (1 - m) sigmoid(z) / (2 (1/Tf2 + k2))              (1/Ts3 > 2 (1/Tf2 + k2))
  so no optax step can leave (55). Logs make steps scale-free in time constants
  that span decades.
- ``make_loss``: weighted 14-16 s RMS [deg] plus optional peak and effort
  terms; a sample that fails (diverges, leaves the domain) costs a finite
  penalty, so nothing infinite reaches the optimizer.
- ``Tuner``: optax steps on many starting points at once (one vmapped batch,
  sharded over the local devices),
  rejecting any candidate that the delay-aware linear check or the simulation
  finds unstable, or that is too stiff for the run's dt (the step is undone and
  that start's learning rate halved); one simulation per step, whose loss
  decides the candidate and whose gradient drives the next step. State is a
  small pytree, so a run can be checkpointed and resumed exactly.
- ``random_search``: the gradient-free baseline on the same loss.
"""

from __future__ import annotations

import dataclasses
import time
from typing import Any, NamedTuple

import jax
import jax.numpy as jnp
import numpy as np
import optax

from . import stability as st
from .cli_common import stop_on_sigint
from .controllers import CONTROLLERS, DSUDEGains, PIDGains
from .linear import fastest_rate
from .metrics import OK
from .rollout import evaluate
from .scenario import DT_RATE, Scenario
from .validation import DSUDEInputError, channels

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
    channels: tuple = (1.0, 1.0, 1.0)  # weights of the channels' RMS
    peak: float = 0.0  # weight of the peak |error| after peak_after [deg]
    effort: float = 0.0  # weight of sqrt(integral u_a^2 / T) [N m]
    fail: float = 100.0  # loss of a failed sample [deg]
    peak_cap: tuple | None = None  # per-channel cap on the peak |error| after peak_after [deg]
    rms_cap: tuple | None = None  # per-channel cap on the RMS [deg]
    cap_weight: float = 10.0  # weight of the hinges max(0, x / cap - 1)


def population(
    sc: Scenario,
    n: int,
    seed: int = 0,
    J_spread: float = 0.2,
    Ta_range=(0.03, 0.07),
    td_range=(0.03, 0.05),
    tau_d_spread: float = 0.5,
) -> Scenario:
    """n uncertain airframes around ``sc`` (robust tuning): per-axis inertia x U(1 -+ J_spread),
    actuator Ta ~ U(Ta_range) and td uniform on the dt grid in td_range, disturbance torque
    x U(1 -+ tau_d_spread); the controller keeps the nominal J, Ta, td of ``sc``."""
    rng = np.random.default_rng(seed)
    J = np.asarray(channels(sc.J, "J"), np.float64)
    steps = np.arange(round(td_range[0] / sc.dt), round(td_range[1] / sc.dt) + 1)
    const = np.asarray(channels(sc.tau_d.const, "tau_d"), np.float64)
    return sc.replace(
        J=J * rng.uniform(1 - J_spread, 1 + J_spread, (n, 3)),
        J_nom=J,
        Ta=rng.uniform(*Ta_range, (n, 1)),
        Ta_nom=sc.Ta,
        td=rng.choice(steps, (n, 1)) * sc.dt,
        td_nom=sc.td,
        tau_d=sc.tau_d._replace(const=const * rng.uniform(1 - tau_d_spread, 1 + tau_d_spread, (n, 3))),
    )


def make_loss(
    sc: Scenario,
    weights: LossWeights | None = None,
    controller: str = "dsude",
    devices=None,
    robust: bool = False,
    risk: str = "mean",
    cvar_alpha: float = 0.8,
):
    """loss(gains) -> (per-sample loss (B,), metrics); gains batched (B, 3).

    Without ``robust`` a batched ``sc`` pairs sample i of the scenario with gain
    set i. With ``robust=True``, ``sc`` is a batch of K airframes (``population``):
    each gain set is run on all K and its loss is their mean (``risk="mean"``)
    or CVaR, the mean of the worst (1 - cvar_alpha) share (``risk="cvar"``);
    a gain set counts as failed if any airframe fails, and the metrics returned
    are the worst over the K.

    ``devices`` defaults to one device: differentiating the batch's summed loss with
    the batch sharded over several host CPU devices hung in an XLA CPU all-reduce
    (jax 0.10.2). ``Tuner`` shards over all local devices, differentiating each
    sample's own loss instead (no collective); the robust loss, which reduces
    across samples, stays on one.
    """
    weights = weights or LossWeights()
    w = jnp.asarray(weights.channels)[None, :]
    devices = devices or jax.devices()[:1]
    if risk not in ("mean", "cvar"):
        raise DSUDEInputError(f"risk: unknown {risk!r}; choose mean or cvar")
    K = max((np.shape(x)[0] for x in jax.tree_util.tree_leaves(sc) if np.ndim(x) == 2), default=None)
    if robust and K is None:
        raise DSUDEInputError("make_loss: robust=True needs a batched scenario (see population)")

    def robust_loss(g: DSUDEGains):
        S = g.k1.shape[0]
        rep = DSUDEGains(*(jnp.repeat(v, K, axis=0) for v in g))
        tiled = jax.tree_util.tree_map(lambda x: np.tile(x, (S, 1)) if np.ndim(x) == 2 else x, sc)
        per, m = single(rep, tiled)
        per = per.reshape(S, K)
        if risk == "mean":
            value = jnp.mean(per, axis=1)
        else:
            n_tail = max(1, int(np.ceil((1 - cvar_alpha) * K)))
            value = jnp.mean(jnp.sort(per, axis=1)[:, -n_tail:], axis=1)
        worst = jax.tree_util.tree_map(lambda x: jnp.max(x.reshape((S, K) + x.shape[1:]), axis=1), m)
        return value, worst

    def loss(g: DSUDEGains):
        return robust_loss(g) if robust else single(g, sc)

    def single(g: DSUDEGains, sc: Scenario):
        m = evaluate(sc, g, controller, devices=devices)
        ok = m.status == OK
        safe = lambda x: jnp.where(ok[:, None], x, 0.0)  # noqa: E731  (inf never enters the graph's value)
        value = jnp.sum(w * jnp.degrees(safe(m.rms)), -1)
        if weights.peak:
            value += weights.peak * jnp.sum(jnp.degrees(safe(m.peak)), -1)
        if weights.effort:
            # sqrt of a masked 0 would have an infinite derivative: mask with 1 instead.
            effort = jnp.where(ok[:, None], m.effort, 1.0)
            value += weights.effort * jnp.sum(jnp.where(ok[:, None], jnp.sqrt(effort / sc.T), 0.0), -1)
        for cap, x in ((weights.peak_cap, m.peak), (weights.rms_cap, m.rms)):
            if cap is not None:
                excess = jnp.maximum(jnp.degrees(safe(x)) / jnp.asarray(cap)[None, :] - 1.0, 0.0)
                value += weights.cap_weight * jnp.sum(excess, -1)
        return jnp.where(ok, value, weights.fail), m

    return loss


class TuneState(NamedTuple):
    """Everything a run needs to continue exactly: per-start parameters, optimizer state, step sizes."""

    z: Any  # DSUDEGains of (S, 3) unconstrained parameters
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
    scenario: Scenario
    constraint: Any = None  # Constraint55() for DSUDE-gain controllers, LogGains otherwise
    weights: LossWeights = LossWeights()
    optimizer: str = "adam"
    learning_rate: float = 0.05
    schedule: str = "constant"  # or "cosine"
    steps: int = 200
    clip: float = 1.0
    controller: str = "dsude"
    alpha_max: float = -0.05  # reject candidates whose delay-aware rightmost root exceeds this [1/s]
    robust: bool = False  # scenario is a population (see population): aggregate over it
    risk: str = "mean"  # robust mode: "mean" or "cvar"
    devices: Any = None  # default: every local device (robust: the first); see __post_init__

    def __post_init__(self):
        if self.controller not in CONTROLLERS:
            raise DSUDEInputError(f"controller: unknown {self.controller!r}; choose one of {sorted(CONTROLLERS)}")
        cls = CONTROLLERS[self.controller].gains_cls
        if self.constraint is None:
            self.constraint = Constraint55() if cls is DSUDEGains else LogGains(cls)
        if self.constraint.gains_cls is not cls:
            raise DSUDEInputError(f"constraint: {type(self.constraint).__name__} does not map to {cls.__name__}")
        if self.optimizer not in ("adam", "adamw", "sgd", "lion", "rmsprop", "adabelief"):
            raise DSUDEInputError(
                f"optimizer: unknown {self.optimizer!r}; choose adam, adamw, sgd, lion, rmsprop or adabelief"
            )
        if not self.learning_rate > 0:
            raise DSUDEInputError(f"learning_rate: allowed range (0, inf), got {self.learning_rate!r}")
        if self.schedule not in ("constant", "cosine"):
            raise DSUDEInputError(f"schedule: unknown {self.schedule!r}; choose constant or cosine")
        lr = (
            optax.cosine_decay_schedule(self.learning_rate, max(self.steps, 1))
            if self.schedule == "cosine"
            else self.learning_rate
        )
        self.tx = optax.chain(optax.clip_by_global_norm(self.clip), getattr(optax, self.optimizer)(lr))
        # The starts are sharded over the local devices (one per core where tune.py
        # runs, devices.use_host_devices): each start's gradient is a vjp of its own loss,
        # with no sum over the batch, so the program has no collective (the summed
        # loss's all-reduce hung XLA CPU, see make_loss). The robust loss averages over
        # airframes spread across samples and stays on one device.
        devices = self.devices or (jax.local_devices()[:1] if self.robust else jax.local_devices())
        self._n_devices = len(devices)
        loss = make_loss(self.scenario, self.weights, self.controller, devices, robust=self.robust, risk=self.risk)

        def at(z):
            per, pull, m = jax.vjp(lambda z: loss(self.constraint.gains(z)), z, has_aux=True)
            (grads,) = pull(jnp.ones_like(per))
            return per, m, grads

        self._at_jit = jax.jit(at)
        self._loss_jit = jax.jit(lambda z: loss(self.constraint.gains(z)))

    def init(self, starts: list[DSUDEGains]) -> TuneState:
        zs = [self.constraint.params(g) for g in starts]
        cls = self.constraint.gains_cls
        z = cls(*(jnp.asarray(np.stack([getattr(zi, f) for zi in zs])) for f in cls._fields))
        at_z = self._collect(self._at(z))
        return TuneState(z, self.tx.init(z), np.ones(len(starts)), 0, z, np.asarray(at_z[0]), at_z)

    def _at(self, z):
        """(per-start loss, metrics, gradient of each start's loss) at z: one jitted simulation
        with its reverse pass, dispatched, not awaited (``_collect`` takes the results)."""
        return self._dispatch(self._at_jit, z)

    def _loss(self, z):
        """(per-start loss, metrics) at z, on the host: the simulation without the reverse pass."""
        return self._collect(self._dispatch(self._loss_jit, z))

    def _dispatch(self, f, z):
        """Start f(z) with the starts padded to a multiple of the device count (repeating
        the last). Padding and cutting inside the sharded program would take collectives,
        and collectives have hung XLA CPU's host devices (see make_loss)."""
        S = np.shape(z[0])[0]
        pad = -S % self._n_devices
        if pad:
            z = type(z)(*(jnp.concatenate([v, jnp.repeat(v[-1:], pad, axis=0)]) for v in z))
        return f(z), S

    @staticmethod
    def _collect(pending):
        """Wait for ``_dispatch``'s results and bring them to the host as numpy, cut to the
        starts. The optax update and the bookkeeping that follow are small eager ops, which
        on arrays sharded over host devices would compile collectives (one hung in
        benchmarks/tune_step.py's first try); on numpy inputs they run on one device."""
        out, S = pending
        return jax.tree_util.tree_map(lambda x: np.asarray(x)[:S], out)

    def admissible(self, g, m) -> np.ndarray:
        """(S,) True where a candidate is simulated OK, delay-aware stable and resolved at the run's dt.

        The linear checks are DSUDE's linearization (stability.py), so they apply to
        dsude and rdsude; other controllers are checked by the simulation alone.
        """
        return (np.asarray(m.status) == OK) & self.linear_admissible(g)

    def linear_admissible(self, g) -> np.ndarray:
        """(S,) The linear part of ``admissible``: delay-aware stable and resolved at the run's dt
        (all True for controllers without DSUDE's linearization)."""
        return self._linear_verdict(self._linearize(g), np.shape(g[0])[0])

    def _linearize(self, g):
        """The linear checks' JAX part: the candidates' loop matrices (``stability.loop_matrices``,
        a jitted Jacobian), with their float64 gains and Ta; None for a controller without
        DSUDE's linearization."""
        if self.controller not in ("dsude", "rdsude"):
            return None
        g = DSUDEGains(*(np.asarray(v, np.float64) for v in g))
        sc = self.scenario
        Ta = np.asarray(channels(sc.Ta if sc.Ta_nom is None else sc.Ta_nom, "Ta"), np.float64)  # the controller's
        return g, Ta, st.loop_matrices(g, Ta)

    def _linear_verdict(self, lin, n: int) -> np.ndarray:
        """The linear checks' numpy part (eigenvalues) for n candidates, from ``_linearize``."""
        if lin is None:  # a controller without the linearization: the simulation decides alone
            return np.ones(n, bool)
        g, Ta, (A0, A1) = lin
        sc = self.scenario
        td = float(np.max(np.asarray(sc.td)))  # the worst (largest) dead time of the scenario or population
        alpha = st.rightmost_root(A0, A1, td).max(-1)
        Ta_plant_min = float(np.min(np.asarray(sc.Ta)))
        rate = np.maximum(fastest_rate(g, Ta), 1 / Ta_plant_min).max(-1)
        return (alpha < self.alpha_max) & (sc.dt * rate <= DT_RATE[sc.integrator])

    def step(self, s: TuneState, cache: bool = True):
        """One optax step on every start; inadmissible candidates are undone. Returns (state, info).

        One simulation per step: the candidate's loss, which decides whether it is
        accepted, comes from the same value_and_grad that gives the gradient for the
        next step (``at_z``; a rejected start keeps the one at its old z). While it
        runs, numpy does the candidate's linear checks. ``cache=False`` is the
        two-simulation step this replaced, the same iterates: value_and_grad at z,
        then a forward evaluation of the candidate, then the linear checks
        (``benchmarks/tune_step.py`` times both, ``tests/test_tuning.py`` compares them).
        """
        if s.at_z is None or not cache:  # resumed from a checkpoint, or the old scheme
            s = s._replace(at_z=self._collect(self._at(s.z)))
        per, m, grads = s.at_z
        grads = jax.tree_util.tree_map(jnp.nan_to_num, grads)
        updates, opt_state = self.tx.update(grads, s.opt_state, s.z)
        # Backtracking acts on the step, not the gradient (Adam would undo a gradient scale).
        updates = jax.tree_util.tree_map(lambda u: u * s.lr_scale[:, None], updates)
        z_new = optax.apply_updates(s.z, updates)
        # The linear checks' JAX part goes first: queued behind the simulation on the
        # same device it would wait for it, and the numpy part with it.
        lin = self._linearize(self.constraint.gains(z_new))
        pending = self._at(z_new) if cache else None
        lin_ok = self._linear_verdict(lin, len(s.lr_scale))  # numpy, while the simulation runs
        # cache=False, the old step: the candidate's own forward pass, not overlapped
        at_new = self._collect(pending) if cache else self._loss(z_new) + (None,)
        per_new, m_new, _ = at_new
        ok = (np.asarray(m_new.status) == OK) & lin_ok
        keep = lambda a, b: jnp.where(ok.reshape((-1,) + (1,) * (a.ndim - 1)), a, b)  # noqa: E731
        z = jax.tree_util.tree_map(keep, z_new, s.z)
        at_z = jax.tree_util.tree_map(keep, at_new, s.at_z) if cache else None
        per_new = np.where(ok, np.asarray(per_new), np.asarray(per))
        lr_scale = np.where(ok, np.minimum(s.lr_scale * 1.1, 1.0), s.lr_scale * 0.5)
        better = per_new < s.best_loss
        best_z = jax.tree_util.tree_map(
            lambda a, b: jnp.where(better.reshape((-1,) + (1,) * (a.ndim - 1)), a, b), z, s.best_z
        )
        best_loss = np.where(better, per_new, s.best_loss)
        info = dict(loss=per_new, accepted=ok, metrics=m_new)
        return TuneState(z, opt_state, lr_scale, s.step + 1, best_z, best_loss, at_z), info

    def best(self, s: TuneState):
        i = int(np.argmin(s.best_loss))
        g = self.constraint.gains(jax.tree_util.tree_map(lambda x: x[i : i + 1], s.best_z))
        return self.constraint.gains_cls(*(np.asarray(v[0], np.float64) for v in g)), float(s.best_loss[i])


def save_state(path: str, s: TuneState) -> None:
    """Checkpoint a run (numpy arrays only, no pickle)."""
    leaves = jax.tree_util.tree_leaves(s._replace(at_z=None))
    np.savez(path, *[np.asarray(x) for x in leaves])


def load_state(path: str, like: TuneState) -> TuneState:
    """Restore a checkpoint into the structure of ``like`` (a freshly initialized state)."""
    with np.load(path) as f:
        arrays = [f[f"arr_{i}"] for i in range(len(f.files))]
    leaves, treedef = jax.tree_util.tree_flatten(like._replace(at_z=None))
    if len(arrays) != len(leaves):
        raise DSUDEInputError(f"{path}: checkpoint does not match this configuration (different starts or optimizer)")
    out = []
    for a, ref in zip(arrays, leaves):
        if np.shape(a) != np.shape(ref):
            raise DSUDEInputError(
                f"{path}: checkpoint does not match this configuration (shape {np.shape(a)} vs {np.shape(ref)})"
            )
        out.append(
            jnp.asarray(a, dtype=jnp.asarray(ref).dtype)
            if isinstance(ref, jax.Array)
            else (type(ref)(a) if np.ndim(ref) == 0 and not isinstance(ref, np.ndarray) else a)
        )
    return jax.tree_util.tree_unflatten(treedef, out)


def random_search(tuner: Tuner, start: DSUDEGains, seconds: float, batch: int = 64, sigma: float = 0.3, seed: int = 0):
    """Gradient-free baseline: a (1+lambda) search in z, Gaussian steps of size sigma around the best
    admissible point, same loss and constraints, for a fixed wall time. Returns (gains, loss, evaluations)."""
    rng = np.random.default_rng(seed)
    cls = tuner.constraint.gains_cls
    z0 = tuner.constraint.params(start)
    best = np.stack([np.asarray(v) for v in z0])  # (n_fields, 3)
    best_z = cls(*(jnp.asarray(b[None]) for b in best))
    best_loss = float(np.asarray(tuner._loss(best_z)[0])[0])
    n_eval, t0 = 1, time.perf_counter()
    while time.perf_counter() - t0 < seconds:
        cand = best[None] + sigma * rng.standard_normal((batch,) + best.shape)
        cand[:, ~np.isfinite(best)] = best[~np.isfinite(best)]  # fixed infinite fields stay put
        z = cls(*(jnp.asarray(cand[:, i]) for i in range(len(cls._fields))))
        per, m = tuner._loss(z)
        per = np.where(tuner.admissible(tuner.constraint.gains(z), m), np.asarray(per), np.inf)
        n_eval += batch
        i = int(np.argmin(per))
        if per[i] < best_loss:
            best_loss, best = float(per[i]), cand[i]
    g = tuner.constraint.gains(cls(*(jnp.asarray(b[None]) for b in best)))
    return cls(*(np.asarray(v[0], np.float64) for v in g)), best_loss, n_eval


# ---------------------------------------------------------------- the tune.py job


def _scenario_from(cfg: dict) -> Scenario:
    from .scenario import paper_scenario

    kw = dict(cfg["scenario"])
    if "rms_window" in kw:
        kw["rms_window"] = tuple(kw["rms_window"])
    return paper_scenario(**kw)


def _evaluate_report(sc: Scenario, named: dict, controller: str) -> list[dict]:
    rows = []
    Ta = np.asarray(channels(sc.Ta, "Ta"))
    td = float(np.max(np.asarray(sc.td)))
    for name, g in named.items():
        m = evaluate(sc.replace(dt_check="off"), g, controller)
        row = dict(
            name=name, rms=np.degrees(np.asarray(m.rms)), peak=np.degrees(np.asarray(m.peak)), status=int(m.status)
        )
        if controller in ("dsude", "rdsude"):  # (55) and the linearization are DSUDE's
            c = st.conditions_55(g)
            row.update(
                c4=float(np.min(c.c4)),
                c5=float(np.min(c.c5)),
                holds55=bool(c.holds.all()),
                alpha0=float(np.max(st.spectral_abscissa(g, Ta))),
                alpha_td=float(np.max(st.spectral_abscissa(g, Ta, td))),
            )
        rows.append(row)
    return rows


def _format_report(rows: list[dict], sc: Scenario) -> str:
    out = [
        f"scenario: paper, dt = {sc.dt:g} s, T = {sc.T:g} s, Ta = {sc.Ta}, td = {sc.td}; angles in degrees",
        f"{'gains':>10s} | {'RMS 14-16 s (r, p, y)':>26s} | {'peak after 5 s (r, p, y)':>26s} | "
        f"{'(55)':>4s} {'min c4':>7s} {'min c5':>8s} | {'alpha0':>7s} {'alpha_td':>8s} | sim",
    ]
    for r in rows:
        f = lambda a: " ".join(f"{x:8.4f}" for x in a)  # noqa: E731
        if "holds55" in r:
            lin = (
                f"{'yes' if r['holds55'] else 'NO':>4s} {r['c4']:7.3f} {r['c5']:8.2f} | "
                f"{r['alpha0']:7.3f} {r['alpha_td']:8.3f}"
            )
        else:
            lin = f"{'-':>4s} {'-':>7s} {'-':>8s} | {'-':>7s} {'-':>8s}"
        out.append(
            f"{r['name']:>10s} | {f(r['rms']):>26s} | {f(r['peak']):>26s} | {lin} | "
            f"{'ok' if r['status'] == OK else 'FAILED'}"
        )
    return "\n".join(out)


def run_tuning(cfg: dict, out: str, gains_file: str | None = None, resume: bool = False, progress: bool = True) -> int:
    """The tune.py job: returns the exit code (0 done, 130 interrupted)."""
    import csv
    import os

    from tqdm import tqdm

    t = cfg["tuning"]
    sc = _scenario_from(cfg)
    os.makedirs(out, exist_ok=True)
    cls = CONTROLLERS[t["controller"]].gains_cls if t["controller"] in CONTROLLERS else DSUDEGains
    if cls is DSUDEGains:
        g1, g3 = DSUDEGains.table1(), DSUDEGains.table3()
        reference_gains = {"Table 1": g1, "Table 3": g3}
    else:
        reference_gains = {"hand-placed": cls.hand_placed()}
    before = _evaluate_report(sc, reference_gains, t["controller"])
    cap = tuple(float(x) * t["peak_cap_factor"] for x in before[0]["peak"]) if t["peak_cap_factor"] > 0 else None
    sc_tune = population(sc, int(t["robust"]), seed=t["seed"]) if t.get("robust") else sc
    tuner = Tuner(
        sc_tune,
        robust=bool(t.get("robust")),
        risk=t.get("risk", "mean"),
        constraint=Constraint55(t["margin"]) if cls is DSUDEGains else None,
        weights=LossWeights(peak=t["peak_weight"], effort=t["effort_weight"], peak_cap=cap),
        optimizer=t["optimizer"],
        learning_rate=t["learning_rate"],
        schedule=t["schedule"],
        steps=t["steps"],
        clip=t["clip"],
        controller=t["controller"],
    )

    # Starts: the user's gains or Tables 1 and 3, then seeded perturbations of the first (in z).
    base = [cls.load(gains_file)] if gains_file else list(reference_gains.values())[::-1]
    rng = np.random.default_rng(t["seed"])
    starts = list(base)
    z0 = tuner.constraint.params(base[0])
    while len(starts) < t["starts"]:
        z = cls(*(v + 0.2 * rng.standard_normal(np.shape(v)) * np.isfinite(v) for v in z0))
        starts.append(cls(*(np.asarray(v) for v in tuner.constraint.gains(z))))
    starts = starts[: t["starts"]]
    state = tuner.init(starts)
    ckpt, hist_path = os.path.join(out, "checkpoint.npz"), os.path.join(out, "history.csv")
    history = []
    if resume:
        if not os.path.exists(ckpt):
            raise DSUDEInputError(f"--resume: no checkpoint at {ckpt}")
        state = load_state(ckpt, state)
        with open(hist_path) as f:
            history = [dict(r) for r in csv.DictReader(f)][: state.step]
    t_start = time.perf_counter() - (float(history[-1]["time_s"]) if history else 0.0)
    bar = tqdm(total=t["steps"], initial=state.step, disable=not progress, desc="tuning", unit="step")
    # The first Ctrl-C only asks the loop to stop after the step in progress, so the
    # checkpoint and history always describe the same step; a second one aborts.
    message = (
        "tune.py: interrupted; finishing this step, then writing the best gains so far "
        "(resume with --resume; Ctrl-C again to abort)"
    )
    try:
        with stop_on_sigint(message) as stop:
            while state.step < t["steps"] and not stop:
                state, info = tuner.step(state)
                g_best, loss_best = tuner.best(state)
                i = int(np.argmin(state.best_loss))
                row = dict(
                    step=state.step,
                    time_s=round(time.perf_counter() - t_start, 3),
                    best_loss=loss_best,
                    accepted=int(np.sum(info["accepted"])),
                    **{f"loss_{k}": float(v) for k, v in enumerate(info["loss"])},
                )
                rms = np.degrees(np.asarray(info["metrics"].rms[i]))
                history.append(row)
                bar.set_postfix(loss=f"{loss_best:.4f}", rms=" ".join(f"{x:.3f}" for x in rms))
                bar.update(1)
                if state.step % 10 == 0 or state.step == t["steps"]:
                    save_state(ckpt, state)
                    _write_history(hist_path, history)
    finally:
        bar.close()
    interrupted = bool(stop)
    save_state(ckpt, state)
    _write_history(hist_path, history)
    wall = time.perf_counter() - t_start
    g_best, loss_best = tuner.best(state)
    g_best.save(os.path.join(out, "gains.json"))
    rows = before + _evaluate_report(sc, {"tuned": g_best}, t["controller"])
    report = _format_report(rows, sc)
    report += f"\n\ngradient tuning: {state.step} steps, {len(starts)} starts, {wall:.1f} s, best loss {loss_best:.4f}"
    if t["baseline_seconds"] and not interrupted:
        secs = wall if t["baseline_seconds"] < 0 else float(t["baseline_seconds"])
        g_rs, loss_rs, n_rs = random_search(tuner, starts[0], secs, seed=t["seed"])
        rows_rs = _evaluate_report(sc, {"random": g_rs}, t["controller"])
        report += (
            f"\ngradient-free baseline (random search, same loss and constraints): {secs:.1f} s, "
            f"{n_rs} evaluations, best loss {loss_rs:.4f}\n" + _format_report(rows_rs, sc).split("\n", 1)[1]
        )
    with open(os.path.join(out, "report.txt"), "w") as f:
        f.write(report + "\n")
    print(report)
    _plots(out, sc, history, {**reference_gains, "tuned": g_best}, t["controller"])
    print(f"wrote {out}/gains.json, report.txt, history.csv, loss.png, errors.png")
    return 130 if interrupted else 0


def _write_history(path: str, history: list[dict]) -> None:
    import csv

    if not history:
        return
    keys = list(history[0])
    with open(path, "w", newline="") as f:
        w = csv.DictWriter(f, fieldnames=keys)
        w.writeheader()
        w.writerows(history)


def _plots(out: str, sc: Scenario, history: list[dict], named: dict, controller: str) -> None:
    import os

    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    from .rollout import simulate

    if history:
        fig, ax = plt.subplots(figsize=(6, 3.5))
        ax.semilogy([int(r["step"]) for r in history], [float(r["best_loss"]) for r in history])
        ax.set_xlabel("step")
        ax.set_ylabel("best loss [deg]")
        ax.grid(alpha=0.3)
        fig.tight_layout()
        fig.savefig(os.path.join(out, "loss.png"), dpi=100)
        plt.close(fig)
    fig, axes = plt.subplots(3, 1, figsize=(8, 7), sharex=True)
    for name, g in named.items():
        tr = simulate(sc.replace(dt_check="off"), g, controller)
        err = np.degrees(np.asarray(tr.error))
        for c, ax in enumerate(axes):
            ax.plot(np.asarray(tr.t), err[:, c], lw=0.8, label=name)
    for ax, name in zip(axes, ("roll", "pitch", "yaw")):
        ax.set_ylabel(f"{name} error [deg]")
        ax.grid(alpha=0.3)
    axes[0].legend()
    axes[-1].set_xlabel("t [s]")
    fig.tight_layout()
    fig.savefig(os.path.join(out, "errors.png"), dpi=100)
    plt.close(fig)
