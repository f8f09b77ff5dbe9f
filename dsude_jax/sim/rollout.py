"""The rollout core: one pure step for one airframe, scanned over time, vmapped once.

Per step n (t = n dt) the explicit Runge-Kutta stages integrate plant (1)-(2),
actuator (5), the optional nominal actuator model (Remark 2) and the
controller states together. The delayed command at stage k is stage k of the
step one dead time back, read from the ring buffer; after the step the stage
commands are written to it (see ``actuator`` for why this keeps the order).
Piecewise references switch branch by the step's midpoint ``seg``.

The step is a chain of named parts (``_step``): the Runge-Kutta stages,
the failure classification, the freeze of a failed sample, the delay-line
write, the metric accumulators and the next step's random inputs.

Two ways out, from the same step function:
- ``evaluate``: metrics only, accumulated in the carry (memory independent of T);
  reverse mode through it by ``adjoint.scan`` or ``jax.checkpoint`` (``reverse_mode``);
- ``simulate``: the full trajectory as well (every ``save_every`` steps).
"""

from __future__ import annotations

import functools
from typing import Any, NamedTuple

import jax
import jax.numpy as jnp
import numpy as np
from jax.sharding import Mesh, NamedSharding
from jax.sharding import PartitionSpec as P

from ..model import noise as noise_mod
from ..model.actuator import delay_init, delay_read, delay_slot, delay_steps, delay_write, torque_rate
from ..model.controllers import DSUDEGains, Measurement, resolve
from ..model.plant import PlantState, body_rates_dot, euler_rates
from ..model.references import with_derivatives
from ..validation import DSUDEInputError
from . import adjoint
from .arrays import Packer, pad_rows
from .devices import loop_kernels_configured, warn_if_unconfigured
from .integrators import TABLEAUS
from .metrics import DIVERGED, LEFT_DOMAIN, OK, Metrics, acc_command, acc_error, acc_init, finalize
from .scenario import Scenario, SimParams, Static, prepare


class Y(NamedTuple):
    """The integrated state of one airframe and its controller."""

    plant: PlantState
    ctrl: Any  # the controller's state (DSUDEState, BSUDEState, PIDState, ...)
    tau_hat: Any  # nominal actuator model output [N m] (xi_source="model"), else None


class SimState(NamedTuple):
    y: Y  # the integrated state
    hist: jax.Array  # (slots, stages, 3) past stage commands [N m]
    status: jax.Array  # () int32, see metrics
    t_fail: jax.Array  # () [s]
    nz: jax.Array  # (3, 3) random inputs over the coming step: n_Theta, n_omega, eta (see noise)


class Invariants(NamedTuple):
    """What a step needs that depends on the parameters only, computed once before the scan."""

    N: jax.Array  # actuator dead time in steps, (3,)
    N_nom: jax.Array  # the nominal model's dead time in steps, (3,)
    rot: tuple | None  # Disturbance.rotations at the tableau's distinct stage offsets (None: no sinusoid)


class Trajectory(NamedTuple):
    """Full trajectory on the saved grid, shapes (..., n_saved) and (..., n_saved, 3).

    Values at each saved time are right limits (what the next step starts from).
    Theta_meas is what the controller measured (Theta plus sensor noise);
    tau_noise the band-limited disturbance torque (both see ``noise``).
    f1, f2, fa are the true lumped disturbances in controller coordinates,
    f1 = Theta_dot - omega, f2 = omega_dot - xi, fa = Ta_nom xi_dot + xi - u_a / J_nom,
    next to the UDE estimates f1_hat, f2_hat, fa_hat (Fig. 7).
    """

    t: jax.Array
    Theta: jax.Array
    Theta_meas: jax.Array
    Theta_d: jax.Array
    omega: jax.Array
    tau: jax.Array
    u_a: jax.Array
    f1: jax.Array
    f2: jax.Array
    fa: jax.Array
    f1_hat: jax.Array
    f2_hat: jax.Array
    fa_hat: jax.Array
    tau_noise: jax.Array
    metrics: Metrics

    @property
    def error(self) -> jax.Array:
        """Tracking error x1 - x1d [rad]."""
        return self.Theta - self.Theta_d


def _axpy(y, terms):
    """y + sum(c * k for c, k in terms), leaf by leaf (Y or one array); terms with c == 0 are skipped statically."""
    terms = [(c, k) for c, k in terms if c != 0.0]
    if not terms:
        return y
    coeffs = [c for c, _ in terms]
    return jax.tree_util.tree_map(
        lambda yl, *kl: yl + sum(c * k for c, k in zip(coeffs, kl)), y, *(k for _, k in terms)
    )


def _diverged(y, bound: float) -> jax.Array:
    """Whether any state value is non-finite or above ``bound`` in magnitude, as one test.

    NaN compares false and max propagates it. The leaves (all of one shape)
    are combined elementwise before a single reduction: a reduction per leaf
    was one kernel per leaf, a sixth of the forward step's kernels.
    """
    worst = jnp.max(functools.reduce(jnp.maximum, [jnp.abs(v) for v in jax.tree_util.tree_leaves(y)]))
    return ~(worst <= bound)


class _Kit(NamedTuple):
    """What a step needs from the static configuration, derived once per compilation."""

    static: Static
    tab: Any  # integrators.Tableau
    ctrl: Any  # controllers.Controller
    h: float  # dt [s]
    model_xi: bool  # xi from the nominal actuator model (Remark 2) instead of measured
    offsets: list  # the tableau's distinct stage offsets c (RK4: 0, 1/2, 1)
    slot: list  # stage i's index into offsets
    recorded: bool  # reverse mode records this step's residuals JAX's way (actuator.delay_write)
    forward_only: bool  # differentiated in forward mode only (actuator.delay_read)


class StepFns(NamedTuple):
    """The functions of one static configuration, as the scans use them."""

    init: Any  # (p, inv) -> (SimState, accumulators)
    invariants: Any  # p -> Invariants
    step: Any  # (p, inv, (SimState, acc), n) -> ((SimState, acc), log of step n)
    final_log: Any  # (p, inv, SimState) -> log at the horizon


def _ref_at(k: _Kit, p: SimParams, t):
    """The reference at the distinct stage offsets of the step from t, one RefSample each."""
    return [with_derivatives(p.reference, t + c * k.h, t + 0.5 * k.h, k.ctrl.ref_order) for c in k.offsets]


def _invariants(k: _Kit, p: SimParams) -> Invariants:
    N = delay_steps(p.act.td, k.h)
    N_nom = delay_steps(p.td_nom, k.h)
    rot = p.plant.tau_d.rotations([c * k.h for c in k.offsets]) if k.static.sinusoid else None
    return Invariants(N, N_nom, rot)


def _tau_d_at(k: _Kit, p: SimParams, inv: Invariants, t):
    """The disturbance torque at the step's stage offsets, (offsets, 3)."""
    if not k.static.sinusoid:  # the paper's constant torque: no trigonometry at all
        return jnp.broadcast_to(p.plant.tau_d.const, (len(k.offsets), 3))
    return p.plant.tau_d.at_offsets(p.plant.tau_d.phasor(t, k.static.fast_trig), inv.rot)


def _deriv(k: _Kit, p: SimParams, y: Y, ref, u_del, u_del_nom, N, N_nom, nz, tau_d):
    """dy/dt of plant (1)-(2), actuator (5), controller and nominal model at one stage."""
    static = k.static
    n_Theta, n_omega, eta = nz
    tau_seen = y.tau_hat if k.model_xi else y.plant.tau
    meas = Measurement(y.plant.Theta + n_Theta, y.plant.omega + n_omega, tau_seen / p.ctrl.J)
    u_a, dctrl, info = k.ctrl.update(p.ctrl, y.ctrl, meas, ref)
    # td = 0 has no past to read: the actuator sees this stage's own command.
    u_in = jnp.where(N == 0, u_a, u_del)
    dplant = PlantState(
        Theta=euler_rates(y.plant.Theta, y.plant.omega, static.theta_limit, static.fast_trig),
        omega=body_rates_dot(p.plant, y.plant.omega, y.plant.tau, tau_d + eta),
        tau=torque_rate(p.act.Ta, y.plant.tau, u_in, p.act.d_a, p.act.u_limit, p.act.rate_limit),
    )
    dtau_hat = None
    if k.model_xi:
        # The nominal model of Remark 2 knows neither the saturation nor the slew limit.
        dtau_hat = torque_rate(p.ctrl.Ta, y.tau_hat, jnp.where(N_nom == 0, u_a, u_del_nom), 0.0)
    return Y(dplant, dctrl, dtau_hat), u_a, (ref, meas, info)


def _observe(k: _Kit, p: SimParams, t, y: Y, dy: Y, u_a, aux, eta) -> dict:
    """A Trajectory row at the start of a step, from its first stage."""
    ref, meas, info = aux
    xi_dot = (dy.tau_hat if k.model_xi else dy.plant.tau) / p.ctrl.J
    return dict(
        t=t,
        Theta=y.plant.Theta,
        Theta_meas=meas.Theta,
        Theta_d=ref.x1d,
        omega=y.plant.omega,
        tau=y.plant.tau,
        u_a=u_a,
        f1=dy.plant.Theta - y.plant.omega,
        f2=dy.plant.omega - meas.xi,
        fa=p.ctrl.Ta * xi_dot + meas.xi - u_a / p.ctrl.J,
        f1_hat=info.f1_hat,
        f2_hat=info.f2_hat,
        fa_hat=info.fa_hat,
        tau_noise=eta,
    )


def _stage_inputs(k: _Kit, p: SimParams, inv: Invariants, st: SimState, n):
    """What every stage of step n reads: t, delayed commands, noise, disturbance, references."""
    t = n * jnp.asarray(k.h, p.Theta0.dtype)
    u_del = delay_read(st.hist, n, inv.N, k.forward_only)
    u_nom = delay_read(st.hist, n, inv.N_nom, k.forward_only) if k.model_xi else None
    tau_d = _tau_d_at(k, p, inv, t)
    return t, u_del, u_nom, (st.nz[0], st.nz[1], st.nz[2]), tau_d, _ref_at(k, p, t)


def _rk_stages(k: _Kit, p: SimParams, inv: Invariants, st: SimState, n):
    """The explicit Runge-Kutta step: the new state, each stage's command, and step n's log."""
    h, tab = k.h, k.tab
    t, u_del, u_nom, nz, tau_d, ref = _stage_inputs(k, p, inv, st, n)
    ks, us = [], []
    for i in range(tab.stages):
        yi = _axpy(st.y, [(h * a, ki) for a, ki in zip(tab.a[i], ks)])
        u_nom_i = None if u_nom is None else u_nom[i]
        ki, u, aux = _deriv(k, p, yi, ref[k.slot[i]], u_del[i], u_nom_i, inv.N, inv.N_nom, nz, tau_d[k.slot[i]])
        if i == 0:
            log = _observe(k, p, t, st.y, ki, u, aux, nz[2])
        ks.append(ki)
        us.append(u)
    return _axpy(st.y, [(h * b, ki) for b, ki in zip(tab.b, ks)]), us, log


def _classify(k: _Kit, st: SimState, y_new, t_next):
    """The sample's status after the step (a failure is kept, with its time t_fail).

    Returns status, t_fail, live_before (OK when the step began), live (OK after it)."""
    diverged = _diverged(y_new, k.static.state_bound)
    left = jnp.abs(y_new.plant.Theta[1]) > k.static.theta_limit
    event = jnp.where(diverged, DIVERGED, jnp.where(left, LEFT_DOMAIN, OK))
    live_before = st.status == OK
    status = jnp.where(live_before, event, st.status)
    live = status == OK
    t_fail = jnp.where(live_before & ~live, t_next, st.t_fail)
    return status, t_fail, live_before, live


def _freeze(live, y_new, y_old):
    """A failed sample stays at its last good state: its values stay finite, so neither
    its metrics nor any gradient through the batch turn NaN."""
    return jax.tree_util.tree_map(lambda a, b: jnp.where(live, a, b), y_new, y_old)


def _accumulate(k: _Kit, p: SimParams, acc, u0, y_new, n, t_next, live_before, live):
    """The metrics' running sums: step n's command, the error at t_next = t_(n+1)."""
    x1d_next = p.reference(t_next, t_next + 0.5 * k.h).x1d
    acc = acc_command(acc, u0, live_before, k.static, n == 0)
    return acc_error(acc, y_new.plant.Theta - x1d_next, n + 1, live, k.static)


def _advance_noise(k: _Kit, p: SimParams, st: SimState, n):
    """The random inputs of step n + 1 (drawn here and carried: see ``noise``)."""
    if not k.static.noise:
        return st.nz
    return noise_mod.advance(p.noise, p.key, n + 1, st.nz, k.h, k.static.noise_every, k.static.fast_trig)


def _step(k: _Kit, p: SimParams, inv: Invariants, carry, n):
    """Step n -> n + 1 of one airframe: the scan body."""
    st, acc = carry
    y_new, us, log = _rk_stages(k, p, inv, st, n)
    t_next = (n + 1) * jnp.asarray(k.h, p.Theta0.dtype)
    status, t_fail, live_before, live = _classify(k, st, y_new, t_next)
    y_new = _freeze(live, y_new, st.y)
    hist = delay_write(st.hist, n, jnp.where(live, jnp.stack(us), 0.0), recorded=k.recorded)
    acc = _accumulate(k, p, acc, us[0], y_new, n, t_next, live_before, live)
    return (SimState(y_new, hist, status, t_fail, _advance_noise(k, p, st, n)), acc), log


def _init(k: _Kit, p: SimParams, inv: Invariants):
    """The state at t = 0 and the accumulators holding the t = 0 error."""
    static, dtype = k.static, p.Theta0.dtype
    z = jnp.zeros_like(p.Theta0)
    ref0 = with_derivatives(p.reference, jnp.zeros((), dtype), jnp.asarray(0.5 * k.h, dtype), k.ctrl.ref_order)
    ctrl0 = k.ctrl.init(p.ctrl, Measurement(p.Theta0, p.omega0, z), ref0)
    y0 = Y(PlantState(p.Theta0, p.omega0, z), ctrl0, z if k.model_xi else None)
    nz0 = noise_mod.init(p.noise, p.key, static.fast_trig) if static.noise else jnp.zeros((3, 3), dtype)
    st = SimState(
        y0,
        delay_init(static.slots, k.tab.stages, dtype),
        jnp.array(OK, jnp.int32),
        jnp.array(jnp.inf, dtype),
        nz0,
    )
    acc = acc_error(acc_init(z, static.transient), p.Theta0 - ref0.x1d, 0, True, static)
    return st, acc


def _final_log(k: _Kit, p: SimParams, inv: Invariants, st: SimState) -> dict:
    """The Trajectory row at the horizon."""
    n = jnp.array(k.static.n_steps, jnp.int32)
    t, u_del, u_nom, nz, tau_d, ref = _stage_inputs(k, p, inv, st, n)
    y = st.y
    u_nom_0 = None if u_nom is None else u_nom[0]
    dy, u, aux = _deriv(k, p, y, ref[k.slot[0]], u_del[0], u_nom_0, inv.N, inv.N_nom, nz, tau_d[k.slot[0]])
    return _observe(k, p, t, y, dy, u, aux, nz[2])


def _build(static: Static, recorded: bool = False, forward_only: bool = False) -> StepFns:
    """The step functions of one static configuration (Python branches on it only below here).

    ``recorded``: reverse mode through the loop that scans this step would
    record its residuals JAX's way, one array at a time (``simulate``, or
    ``evaluate`` under ``jax.checkpoint``; see ``actuator.delay_write``).
    ``forward_only``: the step is differentiated in forward mode only (``lyapunov``;
    see ``actuator.delay_read``).
    """
    tab, ctrl = TABLEAUS[static.integrator], resolve(static.controller)
    # Stage times t + c h take few distinct values (RK4: 0, h/2, h); the
    # disturbance torque is evaluated once per step at each (see at_offsets).
    offsets = sorted(set(tab.c))
    k = _Kit(
        static, tab, ctrl, static.dt, static.xi_source == "model", offsets,
        [offsets.index(c) for c in tab.c], recorded, forward_only,
    )  # fmt: skip
    part = functools.partial
    return StepFns(part(_init, k), part(_invariants, k), part(_step, k), part(_final_log, k))


def _chunk_length(n: int) -> int:
    """The divisor of n closest to sqrt(n) (chunk length of the checkpointed scan)."""
    divisors = [d for d in range(1, int(n**0.5) + 1) if n % d == 0]
    return min(divisors + [n // d for d in divisors], key=lambda d: abs(d - n**0.5))


def _run_single(static: Static, with_traj: bool, reverse: str, p: SimParams):
    init, invariants, step, final_log = _build(static, with_traj or reverse == "checkpoint")
    inv = invariants(p)
    carry = init(p, inv)
    body = functools.partial(step, p, inv)
    if not with_traj:
        # A two-level scan: reverse mode keeps one carry per chunk of about
        # sqrt(N) steps plus one chunk's worth, O(sqrt(N)) memory instead of
        # O(N), for about one extra forward pass. The forward pass alone is
        # the plain two-level scan either way (see reverse_mode for which).
        k = _chunk_length(static.n_steps)
        if reverse == "adjoint":
            ring = adjoint.Ring(
                split=lambda c: ((c[0]._replace(hist=None), c[1]), c[0].hist),
                join=lambda rest, hist: (rest[0]._replace(hist=hist), rest[1]),
                slot=lambda n: delay_slot(static.slots, n),
            )
            st, acc = adjoint.scan(lambda pi, c, n: step(*pi, c, n)[0], (p, inv), carry, static.n_steps, k, ring)
        else:

            @jax.checkpoint
            def chunk(c, ns):
                return jax.lax.scan(lambda c, n: (body(c, n)[0], None), c, ns)[0], None

            ns = jnp.arange(static.n_steps, dtype=jnp.int32).reshape(-1, k)
            st, acc = jax.lax.scan(chunk, carry, ns)[0]
        return finalize(acc, st.status, st.t_fail, static)

    se = static.save_every
    ns = jnp.arange(static.n_steps, dtype=jnp.int32).reshape(-1, se)

    # Each saved step's values go out as one packed row (arrays.Packer): a loop
    # stacking one buffer can be one CPU kernel (devices.use_cpu_loop_kernels),
    # one stacking each of the 15 fields cannot. The steps between saved ones
    # run in a loop of their own that stacks nothing.
    layout = {}

    def chunk(c, n_chunk):
        c, log = body(c, n_chunk[0])
        if se > 1:
            c = jax.lax.scan(lambda c, n: (body(c, n)[0], None), c, n_chunk[1:])[0]
        leaves, layout["treedef"] = jax.tree_util.tree_flatten(log)
        layout["packer"] = Packer.like(leaves, jnp.result_type(*leaves))
        return c, layout["packer"].pack(leaves)

    (st, acc), rows = jax.lax.scan(chunk, carry, ns)
    logs = jax.tree_util.tree_unflatten(layout["treedef"], jax.vmap(layout["packer"].unpack)(rows))
    last = final_log(p, inv, st)
    logs = jax.tree_util.tree_map(lambda a, b: jnp.concatenate([a, b[None]]), logs, last)
    return Trajectory(**logs, metrics=finalize(acc, st.status, st.t_fail, static))


@functools.partial(jax.jit, static_argnames=("static", "with_traj", "reverse", "batched", "mesh", "chunk"))
def _core(static: Static, with_traj: bool, reverse: str, batched: tuple, mesh, chunk, params: SimParams):
    return _over_batch(functools.partial(_run_single, static, with_traj, reverse), batched, mesh, chunk, params)


def _over_batch(fn, batched: tuple, mesh, chunk, params: SimParams):
    """``fn`` (one airframe's params -> outputs) over the batched fields of ``params``:
    vmapped, in sequential chunks of ``chunk``, sharded over ``mesh``."""
    if not any(batched):
        return fn(params)
    treedef = jax.tree_util.tree_structure(params)
    in_axes = jax.tree_util.tree_unflatten(treedef, [0 if b else None for b in batched])
    fn = jax.vmap(fn, in_axes=(in_axes,))
    if chunk:
        fn = _chunked(fn, batched, chunk)
    if mesh is None:
        return fn(params)
    # Each device runs the vmapped rollout on its slice of the batch; samples never
    # talk to each other, so shard_map needs no communication at all and the
    # result is the same whatever the device count.
    specs = jax.tree_util.tree_unflatten(treedef, [P(BATCH_AXIS) if b else P() for b in batched])
    return jax.shard_map(fn, mesh=mesh, in_specs=(specs,), out_specs=P(BATCH_AXIS), check_vma=False)(params)


def _chunked(fn, batched, chunk):
    """Run a vmapped fn over the batch in sequential chunks of ``chunk`` samples.

    On a CPU the scan's working set (state, delay buffer, accumulators) for a
    few hundred samples stays in cache; a few thousand at once spill it, and
    throughput per sample fell by a third (benchmarks/throughput.py).
    """

    def run(params):
        leaves, treedef = jax.tree_util.tree_flatten(params)
        n = next(x.shape[0] for x, b in zip(leaves, batched) if b) // chunk
        split = [x.reshape(n, chunk, *x.shape[1:]) if b else x for x, b in zip(leaves, batched)]
        fixed = [None if b else x for x, b in zip(split, batched)]

        def one(chunk_leaves):
            it = iter(chunk_leaves)
            return fn(jax.tree_util.tree_unflatten(treedef, [next(it) if b else f for f, b in zip(fixed, batched)]))

        out = jax.lax.map(one, [x for x, b in zip(split, batched) if b])
        return jax.tree_util.tree_map(lambda x: x.reshape(n * chunk, *x.shape[2:]), out)

    return run


BATCH_AXIS = "batch"

REVERSE_MODES = ("auto", "adjoint", "checkpoint")
RENORM_S = 0.01  # [s] simulated time between renormalisations of the tangent in ``lyapunov``


class Options(NamedTuple):
    """How ``evaluate`` and ``simulate`` run (static: changing one recompiles), per call.

    reverse: how reverse mode goes through the time scan: "adjoint" (``adjoint.scan``),
      "checkpoint" (``jax.checkpoint`` on each chunk) or "auto": "adjoint" where the process
      asked for XLA's CPU loop kernels (``runtime.configure(loop_kernels=True)``; set
      "adjoint" yourself if you put them in XLA_FLAGS by hand), where every loop is one
      kernel and the adjoint is the faster scheme ("checkpoint"'s residual recording must
      stay kernel by kernel: ``actuator.delay_write``); "checkpoint" otherwise, where the
      adjoint's extra recomputation makes it the slower one, and on other backends, where
      the adjoint was not measured (``benchmarks/gradients.py`` times both).
    cpu_chunk: samples per sequential chunk on a CPU device (0: none); accelerators
      take the whole batch. On a CPU the scan's working set for a few hundred samples
      stays in cache (benchmarks/throughput.py).
    """

    reverse: str = "auto"
    cpu_chunk: int = 128

    def check(self) -> Options:
        if self.reverse not in REVERSE_MODES:
            raise DSUDEInputError(f"options.reverse: {self.reverse!r}; allowed: {', '.join(REVERSE_MODES)}")
        if not isinstance(self.cpu_chunk, int) or isinstance(self.cpu_chunk, bool) or self.cpu_chunk < 0:
            raise DSUDEInputError(f"options.cpu_chunk: an integer >= 0, got {self.cpu_chunk!r}")
        return self


def reverse_mode(options: Options | None = None) -> str:
    """The reverse-mode scheme ``evaluate`` uses with ``options``: "adjoint" or "checkpoint"."""
    options = (options or Options()).check()
    if options.reverse != "auto":
        return options.reverse
    on_cpu = jax.default_backend() == "cpu"
    return "adjoint" if on_cpu and loop_kernels_configured() else "checkpoint"


def batch_mesh(devices=None) -> Mesh | None:
    """A 1-D mesh over ``devices`` (default: every device JAX sees, all hosts under
    ``jax.distributed``) along which batches are sharded; None for a single device."""
    devices = jax.devices() if devices is None else list(devices)
    return Mesh(np.array(devices), (BATCH_AXIS,)) if len(devices) > 1 else None


def batch_layout(batch: int, devices, cpu_chunk: int = Options().cpu_chunk) -> tuple[int, int | None]:
    """Padded batch size and CPU chunk length for ``batch`` samples over ``devices``."""
    n_dev = len(devices)
    per_dev = -(-batch // n_dev)
    if devices[0].platform == "cpu" and 0 < cpu_chunk < per_dev:
        per_dev = -(-per_dev // cpu_chunk) * cpu_chunk
        return per_dev * n_dev, cpu_chunk
    return per_dev * n_dev, None


def _pad_and_place(prep, padded: int, mesh):
    """Pad the batch (repeating the last sample) and lay batched leaves out along
    the mesh, replicated leaves on every device. Concrete leaves are padded on the
    host, so the sharded program never sees the padding."""
    pad = padded - prep.batch
    leaves, treedef = jax.tree_util.tree_flatten(prep.params)
    out = []
    for leaf, b in zip(leaves, prep.batched):
        traced = isinstance(leaf, jax.core.Tracer)
        if b and pad:
            leaf = pad_rows(leaf if traced else np.asarray(leaf), pad)
        if mesh is not None and not traced:
            sharding = NamedSharding(mesh, P(BATCH_AXIS) if b else P())
            host = np.asarray(leaf)
            leaf = jax.make_array_from_callback(host.shape, sharding, lambda idx, host=host: host[idx])
        out.append(leaf)
    return jax.tree_util.tree_unflatten(treedef, out)


def to_host(x) -> np.ndarray:
    """A (possibly sharded, possibly multi-process) array as numpy on this process.

    One process: the shards are copied out, no computation. Several processes
    (``jax.distributed``): ``multihost_utils.process_allgather``, the one cross-process
    collective, over gloo on CPU (``devices.init_distributed``)."""
    if isinstance(x, jax.Array) and not x.is_fully_addressable:
        from jax.experimental import multihost_utils

        return np.asarray(multihost_utils.process_allgather(x, tiled=True))
    return np.asarray(x)


def _placed(sc: Scenario, gains, controller: str, devices, options: Options):
    """The prepared run and its batch laid out over ``devices``: (prep, mesh, padded, chunk, params)."""
    prep = prepare(sc, gains, controller)
    if prep.batch is None:
        return prep, None, None, None, prep.params
    devices = jax.devices() if devices is None else list(devices)
    warn_if_unconfigured(prep.batch, devices)
    mesh = batch_mesh(devices)
    padded, chunk = batch_layout(prep.batch, devices, options.cpu_chunk)
    return prep, mesh, padded, chunk, _pad_and_place(prep, padded, mesh)


def _call(sc: Scenario, gains: DSUDEGains, controller: str, with_traj: bool, devices=None, options=None):
    options = (options or Options()).check()
    prep, mesh, padded, chunk, params = _placed(sc, gains, controller, devices, options)
    out = _core(prep.static, with_traj, reverse_mode(options), prep.batched, mesh, chunk, params)
    if prep.batch is None:
        return out
    traced = any(isinstance(x, jax.core.Tracer) for x in jax.tree_util.tree_leaves(params))
    if mesh is not None and not traced:
        # Sharded results come to the host and are cut there: an eager slice of a sharded
        # array is one more program, which may move data between devices.
        return jax.tree_util.tree_map(lambda x: to_host(x)[: prep.batch], out)
    return jax.tree_util.tree_map(lambda x: x[: prep.batch], out) if padded != prep.batch else out


def compiled_text(
    sc: Scenario, gains, controller: str = "dsude", devices=None, with_traj: bool = False, options=None
) -> str:
    """The optimized HLO of the program ``evaluate`` (``simulate``: with_traj) runs for these
    inputs, as XLA compiled it: what tests search for collectives."""
    options = (options or Options()).check()
    prep, mesh, padded, chunk, params = _placed(sc, gains, controller, devices, options)
    lowered = _core.lower(prep.static, with_traj, reverse_mode(options), prep.batched, mesh, chunk, params)
    return lowered.compile().as_text()


def simulate(sc: Scenario, gains: DSUDEGains, controller: str = "dsude", devices=None, options=None) -> Trajectory:
    """Full trajectory (and metrics) for one airframe, or a batch along a leading axis.

    Args:
      sc: the scenario (``paper_scenario()`` or your own).
      gains: ``DSUDEGains``; each field a scalar, (3,) or (B, 3).
      controller: a name in ``CONTROLLERS``: "dsude", "rdsude", "bsude" (gains: DSUDEGains)
        or "pid" (gains: PIDGains), or a ``Controller`` (``model.controllers``).
      devices: where a batch runs, sharded along its leading axis (default: all
        devices JAX sees, every process's under ``jax.distributed``; a list of one
        device to keep it on one).
      options: ``Options`` (reverse-mode scheme, CPU chunk length); default ``Options()``.
    Returns:
      ``Trajectory`` with arrays of shape ([B,] n_saved[, 3]); a batch sharded over
      several devices (and not traced) comes back as numpy arrays on the host,
      on every process.
    """
    return _call(sc, gains, controller, with_traj=True, devices=devices, options=options)


def evaluate(sc: Scenario, gains: DSUDEGains, controller: str = "dsude", devices=None, options=None) -> Metrics:
    """Metrics only, accumulated in the scan (memory independent of the horizon).

    Any gain or scenario field may carry a leading batch axis (B, 3) or (B, 1);
    all batched fields share B. Returns ``Metrics`` with shapes ([B,] 3) and ([B,]).
    Differentiable in the gains and the scenario's traced fields. A batch is
    sharded over ``devices`` (default: all devices JAX sees), see ``simulate``, which
    also says what ``options`` holds.
    """
    return _call(sc, gains, controller, with_traj=False, devices=devices, options=options)


def _lyapunov_single(static: Static, t0: float, p: SimParams):
    """The largest Lyapunov exponent of one airframe's loop along its run (see ``lyapunov``)."""
    init, invariants, step, _ = _build(static, forward_only=True)
    inv = invariants(p)
    st, acc = init(p, inv)
    dtype = p.Theta0.dtype

    def norm(tree):
        return jnp.sqrt(sum(jnp.sum(jnp.square(x)) for x in jax.tree_util.tree_leaves(tree)))

    # The state of the delay system: the integrated state and the buffer of past commands.
    v = jax.tree_util.tree_map(jnp.ones_like, (st.y, st.hist))
    v = jax.tree_util.tree_map(lambda x: x / norm(v), v)
    n0 = int(round(t0 / static.dt))

    # Renormalising costs the whole buffer (td / dt slots), so it happens once per
    # RENORM_S of simulated time, not every step: the cost per step stays independent
    # of dt, and the growth in between (exp(lambda RENORM_S)) stays far inside the range
    # of the dtype for any loop that has not already failed. The log growths telescope,
    # so the exponent is the same; a renormalisation also falls on step n0 - 1 so that
    # exactly the steps from n0 on are counted.
    every = max(1, int(round(RENORM_S / static.dt)))
    last = static.n_steps - 1

    def body(c, n):
        st, acc, v, total = c

        def f(y, hist):
            (st2, acc2), _ = step(p, inv, (st._replace(y=y, hist=hist), acc), n)
            return (st2.y, st2.hist), (st2, acc2)

        _, w, (st2, acc2) = jax.jvp(f, (st.y, st.hist), v, has_aux=True)

        def renormalise(w, total):
            g = norm(w)
            # after t0, while the run is alive: the log growth since the last renormalisation
            total = total + jnp.where((n >= n0) & (st2.status == OK), jnp.log(g), 0.0)
            return jax.tree_util.tree_map(lambda x: x / g, w), total

        due = ((n + 1) % every == 0) | (n + 1 == n0) | (n == last)
        w, total = jax.lax.cond(due, renormalise, lambda w, total: (w, total), w, total)
        return (st2, acc2, w, total), None

    ns = jnp.arange(static.n_steps, dtype=jnp.int32)
    (st, _, _, total), _ = jax.lax.scan(body, (st, acc, v, jnp.zeros((), dtype)), ns)
    span = (static.n_steps - n0) * static.dt
    return total / span, st.status


@functools.partial(jax.jit, static_argnames=("static", "batched", "t0", "mesh", "chunk"))
def _lyapunov_core(static: Static, batched: tuple, t0: float, mesh, chunk, params: SimParams):
    return _over_batch(functools.partial(_lyapunov_single, static, t0), batched, mesh, chunk, params)


def lyapunov(sc: Scenario, gains, controller: str = "dsude", t0: float | None = None, devices=None, options=None):
    """The largest Lyapunov exponent of the closed loop along the scenario's run [1/s], and
    the run's status, per airframe ([B]).

    The loop with its dead time is a delay system: its state is the integrated state
    (plant, controller) and the buffer of the commands still in flight. A tangent
    vector of that whole state goes through each step by ``jax.jvp`` with it and is
    renormalised every ``RENORM_S`` of simulated time; the exponent is the mean log
    growth per second from ``t0`` (default: the scenario's ``peak_after``, past the
    start-up transient) to ``T``. Below
    zero, small perturbations of the trajectory decay along this manoeuvre; for a
    constant reference and a run that has settled it is the rightmost root of the
    (discretised) loop about that point. Not for a run that failed (status not OK).
    A batch is laid out over ``devices`` as ``evaluate`` lays it out.
    """
    t0 = float(sc.peak_after if t0 is None else t0)
    if not 0.0 <= t0 < float(sc.T):
        raise DSUDEInputError(f"t0: allowed range [0, T = {float(sc.T):g}), got {t0:g}")
    options = (options or Options()).check()
    prep, mesh, padded, chunk, params = _placed(sc, gains, controller, devices, options)
    out = _lyapunov_core(prep.static, prep.batched, t0, mesh, chunk, params)
    if prep.batch is None:
        return out
    return tuple(to_host(x)[: prep.batch] for x in out)


def rms(out: Trajectory, t0: float = 14.0, t1: float = 16.0) -> jax.Array:
    """Per-channel RMS of the tracking error over [t0, t1] (trapezoid on the saved grid) [rad]."""
    t = out.t[..., :]
    sel = (t >= t0 - 1e-9) & (t <= t1 + 1e-9)
    e2 = jnp.where(sel[..., None], out.error**2, 0.0)
    dt = jnp.diff(t, axis=-1)[..., None]
    area = 0.5 * jnp.sum((e2[..., 1:, :] + e2[..., :-1, :]) * (sel[..., 1:] & sel[..., :-1])[..., None] * dt, axis=-2)
    span = jnp.sum(jnp.where(sel[..., 1:] & sel[..., :-1], dt[..., 0], 0.0), axis=-1)
    return jnp.sqrt(area / span[..., None])
