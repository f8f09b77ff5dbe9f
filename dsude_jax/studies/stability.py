"""Stability verdicts for DSUDE gains, four notions, and region maps over two gains.

1. ``conditions_55``: the paper's sufficient conditions (55), with margins.
2. ``spectral_abscissa(g, Ta, td=0)``: rightmost real part of the linearized
   closed loop of one channel (plant x1' = x2, x2' = xi; actuator; DSUDE) about
   hover, where the channels decouple. Its matrices come from ``jax.jacfwd`` of
   the very controller code the simulator runs, not from hand-typed entries.
3. ``spectral_abscissa(g, Ta, td>0)``: the same loop with the actuator delay,
   x' = A0 x + A1 x(t - td). Its rightmost characteristic root is computed by
   Chebyshev collocation of the infinitesimal generator on [-td, 0]
   (Breda, Maset, Vermiglio 2005): spectral accuracy in the number of nodes M,
   checked in the tests by refining M.
4. ``simulate_verdict``: batched rollouts of the full nonlinear 3-channel
   model, classified as converged, oscillating or diverged (criterion below).

Only the first is the paper's; docs/model.md section 5 explains why it is
neither necessary nor sufficient here.
"""

from __future__ import annotations

import concurrent.futures
import functools
import os
import time
from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

from ..model.controllers import CONTROLLERS, Controller, ControllerParams, DSUDEGains, Measurement, resolve
from ..model.references import RefSample
from ..sim.metrics import OK, Status
from ..validation import DSUDEInputError, channels

# ---------------------------------------------------------------- (55)


class Conditions55(NamedTuple):
    """Margin of each inequality of (55), per channel; > 0 where it holds.

    k1, k2, k3: the gains themselves; c4 = Tf1 + 1/k1 - Ts2 [s];
    c5 = 1/Ts3 - 2 (1/Tf2 + k2) [1/s].
    """

    k1: np.ndarray
    k2: np.ndarray
    k3: np.ndarray
    c4: np.ndarray
    c5: np.ndarray

    @property
    def holds(self) -> np.ndarray:
        return np.all(np.stack(self) > 0, axis=0)


def conditions_55(g: DSUDEGains) -> Conditions55:
    """The five inequalities of (55) with their margins, shapes (..., 3)."""
    g = DSUDEGains(*g).per_channel()
    return Conditions55(
        k1=g.k1,
        k2=g.k2,
        k3=g.k3,
        c4=g.Tf1 + 1.0 / g.k1 - g.Ts2,
        c5=1.0 / g.Ts3 - 2.0 * (1.0 / g.Tf2 + g.k2),
    )


# ---------------------------------------------------------------- linear loop


def loop_state_names(controller="dsude") -> tuple[str, ...]:
    """One channel's linear-loop state: plant x1, x2, actuator xi = tau / J_nom, then the
    controller's ``loop_states`` (DSUDE: I1, x2d, I2, xid, I3; RDSUDE without I3)."""
    ctrl = resolve(controller)
    return ("x1", "x2", "xi") + tuple(ctrl.loop_states or ctrl.state_cls._fields)


def _channel_rhs(ctrl: Controller, z, z_delayed, gains, Ta, Ta_plant, J_ratio):
    """One channel about hover, reference and disturbances zero, xi measured.

    z = (x1, x2, xi, controller loop states) of ``loop_state_names``. The
    controller runs its own ``update`` on a one-channel airframe with J = 1, so
    its command is per nominal inertia, in xi's units; ``Ta`` is its nominal
    actuator constant. The plant's actuator (``Ta_plant``) is driven by the
    command computed from the delayed state z_delayed = z(t - td) (z_delayed = z:
    the delay-free loop), and the body accelerates by tau / J = J_ratio xi with
    J_ratio = J_nom / J. At hover the Euler kinematics are the identity and the
    gyroscopic torque is quadratic in the rates, so the channels decouple.
    """
    fields = ctrl.state_cls._fields
    loop = ctrl.loop_states or fields
    one = lambda v: jnp.reshape(v, (1,))  # noqa: E731
    zero = jnp.zeros((1,), z.dtype)
    params = ControllerParams(gains=type(gains)(*(one(v) for v in gains)), J=1.0, Ta=one(Ta))
    ref = RefSample(zero, zero, zero, zero)

    def update(z):
        held = dict(zip(loop, z[3:]))
        st = ctrl.state_cls(**{f: one(held[f]) if f in held else zero for f in fields})
        return ctrl.update(params, st, Measurement(one(z[0]), one(z[1]), one(z[2])), ref)

    _, dst, _ = update(z)
    u_del = update(z_delayed)[0][0]
    x2, xi = z[1], z[2]
    return jnp.stack([x2, J_ratio * xi, (-xi + u_del) / Ta_plant, *(getattr(dst, f)[0] for f in loop)])


def _flat_channels(g, *per_channel):
    """Gains (..., 3) and per-channel arrays broadcast together and flattened to one batch of
    channels: (gains with (N,) fields, arrays (N,) each, the batch shape (..., 3))."""
    g = type(g)(*g).per_channel()
    xs = [np.asarray(channels(v, name), np.float64) for name, v in per_channel]
    shape = np.broadcast_shapes(*(np.shape(v) for v in g), *(np.shape(x) for x in xs))
    flat = lambda v: np.broadcast_to(v, shape).reshape(-1)  # noqa: E731
    return type(g)(*(flat(v) for v in g)), [flat(x) for x in xs], shape


@functools.partial(jax.jit, static_argnums=0)
def loop_jacobians(ctrl: Controller, g, Ta, Ta_plant, J_ratio):
    """A0, A1 (N, n, n) for N channels (fields of g and the rest (N,))."""
    z0 = jnp.zeros(len(loop_state_names(ctrl)), Ta.dtype)

    def one(g, Ta, Tp, r):
        A0 = jax.jacfwd(lambda z: _channel_rhs(ctrl, z, z0, g, Ta, Tp, r))(z0)
        A1 = jax.jacfwd(lambda zd: _channel_rhs(ctrl, z0, zd, g, Ta, Tp, r))(z0)
        return A0, A1

    return jax.vmap(one)(g, Ta, Ta_plant, J_ratio)


def loop_matrices(g, Ta=0.05, Ta_plant=None, J_ratio=1.0, controller: str = "dsude"):
    """A0, A1 of x' = A0 x + A1 x(t - td) per channel, shapes (..., 3, n, n), float64.

    ``Ta``: the controller's nominal actuator time constant [s]; ``Ta_plant``: the
    plant's (default the same); ``J_ratio`` = J_nom / J (default 1), per channel or one
    value; ``controller``: a name in ``CONTROLLERS`` (or a ``Controller``), whose own ``update`` is
    differentiated (n = len(loop_state_names(controller))). ``hover_loop`` takes all
    of these from a Scenario."""
    Ta_plant = Ta if Ta_plant is None else Ta_plant
    ctrl = resolve(controller)
    with jax.enable_x64(True):
        flat, (Ta_f, Tp_f, r_f), shape = _flat_channels(g, ("Ta", Ta), ("Ta_plant", Ta_plant), ("J_ratio", J_ratio))
        A0, A1 = loop_jacobians(
            ctrl, type(flat)(*(jnp.asarray(v) for v in flat)), *(jnp.asarray(x) for x in (Ta_f, Tp_f, r_f))
        )
    n = A0.shape[-1]
    return np.asarray(A0).reshape(shape + (n, n)), np.asarray(A1).reshape(shape + (n, n))


def hover_loop(sc, g, controller: str = "dsude"):
    """(A0, A1, td) of the scenario's loop about hover: the plant with the scenario's J, Ta
    and td, the controller with its nominal J_nom, Ta_nom (``loop_matrices``).

    The controller's td_nom enters only its actuator model (xi_source = "model"),
    whose second delay this single-delay analysis does not cover."""
    if sc.xi_source != "measured":
        raise DSUDEInputError(
            'Scenario.xi_source: the linear verdicts model a measured xi; got "model" (its actuator model '
            "adds a second delay, td_nom)"
        )
    td = np.unique(np.asarray(sc.td, np.float64))
    if td.size != 1:
        raise DSUDEInputError(f"Scenario.td: the linear verdicts need one td for all channels, got {td.tolist()}")
    J = np.asarray(sc.J, np.float64)
    J_nom, Ta_nom, _ = sc.nominal()
    J_nom = np.asarray(J_nom, np.float64)
    A0, A1 = loop_matrices(g, Ta_nom, sc.Ta, J_nom / J, controller)
    return A0, A1, float(td[0])


def _cheb(M: int):
    """Chebyshev points on [-1, 1] (descending) and the differentiation matrix (Trefethen)."""
    x = np.cos(np.pi * np.arange(M + 1) / M)
    c = np.r_[2.0, np.ones(M - 1), 2.0] * (-1.0) ** np.arange(M + 1)
    X = x[:, None] - x[None, :]
    D = np.outer(c, 1.0 / c) / (X + np.eye(M + 1))
    D -= np.diag(D.sum(axis=1))
    return x, D


def delay_generator(A0, A1, td: float, M: int = 12) -> np.ndarray:
    """Collocation matrix of the DDE's infinitesimal generator, (..., n (M+1), n (M+1)).

    The history phi(theta), theta in [-td, 0], is sampled at M+1 Chebyshev nodes
    (theta_0 = 0, theta_M = -td). Rows for theta_j, j >= 1, are d phi/d theta by
    the Chebyshev derivative; the row block for theta_0 is the DDE itself,
    A0 phi(0) + A1 phi(-td). Its eigenvalues approximate the characteristic roots.
    """
    n = A0.shape[-1]
    _, D = _cheb(M)
    D = D * (2.0 / td)  # map [-1, 1] onto [-td, 0]
    batch = A0.shape[:-2]
    G = np.zeros(batch + (n * (M + 1), n * (M + 1)))
    eye = np.eye(n)
    G[..., n:, :] = np.kron(D[1:], eye)
    G[..., :n, :n] = A0
    G[..., :n, n * M :] = A1
    return G


def spectral_abscissa(
    g, Ta=0.05, td: float = 0.0, M: int = 12, controller: str = "dsude", Ta_plant=None, J_ratio=1.0
) -> np.ndarray:
    """Rightmost real part of the linear loop's spectrum about hover per channel [1/s], (..., 3).

    A local verdict: it says whether small deviations from hover decay, not
    whether the loop stays stable along a large reference (see docs/stability.md).
    td = 0: eigenvalues of A0 + A1. td > 0: rightmost root of
    det(s I - A0 - A1 exp(-s td)) from the collocation of ``delay_generator``
    with M nodes (a few roots are spurious far left; the rightmost converge).
    ``controller``, ``Ta_plant``, ``J_ratio``: as in ``loop_matrices``.
    """
    if td < 0:
        raise DSUDEInputError(f"td: allowed range [0, inf), got {td:g}")
    return rightmost_root(*loop_matrices(g, Ta, Ta_plant, J_ratio, controller), td, M)


def rightmost_root(A0, A1, td: float, M: int = 12) -> np.ndarray:
    """``spectral_abscissa`` from the loop matrices (``loop_matrices``): numpy only, so it
    can run while JAX computes something else (``tuning.Tuner.step``)."""
    return loop_roots(A0, A1, td, M).real.max(axis=-1)


def loop_roots(A0, A1, td: float, M: int = 12) -> np.ndarray:
    """Characteristic roots of the linear loop (collocation for td > 0), (..., n (M+1)) complex."""
    if td == 0:
        return per_matrix(np.linalg.eigvals, A0 + A1)
    return per_matrix(np.linalg.eigvals, delay_generator(A0, A1, td, M))


# A stack of at least this many matrices is split across threads (``per_matrix``).
SPLIT_AT = 8
_POOLS: dict = {}


def per_matrix(f, G: np.ndarray, workers: int | None = None):
    """numpy.linalg's ``f`` (eigvals, eig, inv) over the stack G (..., m, m), the stack split
    across ``workers`` threads (None: one per CPU of this process). LAPACK goes one matrix at
    a time and numpy releases the GIL around it, so the parts run at once and every matrix's
    result is the one f gives it alone: the same bits as f(G). The tuner's linear checks are
    such stacks (candidates x channels of collocation matrices), computed on the host while
    the simulation runs."""
    G = np.asarray(G)
    batch = G.shape[:-2]
    n = int(np.prod(batch))
    if workers is None:
        workers = len(os.sched_getaffinity(0)) if hasattr(os, "sched_getaffinity") else os.cpu_count() or 1
    if workers < 2 or n < max(SPLIT_AT, workers):
        return f(G)
    if workers not in _POOLS:
        _POOLS[workers] = concurrent.futures.ThreadPoolExecutor(workers)
    flat = G.reshape((n,) + G.shape[-2:])
    parts = list(_POOLS[workers].map(f, np.array_split(flat, workers)))
    if isinstance(parts[0], tuple):  # eig: (eigenvalues, eigenvectors)
        return tuple(np.concatenate(p).reshape(batch + p[0].shape[1:]) for p in zip(*parts))
    return np.concatenate(parts).reshape(batch + parts[0].shape[1:])


# The dominant modes are the roots with |s| <= OMEGA_DOMINANT [rad/s]. Above it lie the
# delay's own chain of roots (at td = 40 ms from about 450 rad/s up, damping ratio about
# 0.2 whatever the gains: Table 1's, Table 3's and any tuned loop's alike), which the
# actuator lag filters and no gain choice moves; below it the modes that shape the
# response (Table 1: -10.8 +- 12.0j, zeta 0.67; Table 3: -3.4 +- 28.6j, zeta 0.12).
OMEGA_DOMINANT = 100.0


def least_damping(roots: np.ndarray, omega: float = OMEGA_DOMINANT) -> np.ndarray:
    """Least damping ratio zeta = -Re s / |s| of the roots with |s| <= omega, (...,); 1 where
    only real roots (or none) lie there. Unstable roots give zeta < 0."""
    mag = np.abs(roots)
    zeta = np.where(mag > 0, -roots.real / np.maximum(mag, 1e-300), 1.0)
    return np.where(mag <= omega, zeta, np.inf).min(axis=-1).clip(max=1.0)


def damping_hinge(
    A0,
    A1,
    td: float,
    floor: float,
    M: int = 12,
    omega: float = OMEGA_DOMINANT,
    alpha_floor: float | None = None,
    alpha_weight: float = 0.0,
    zeta_weight: float = 1.0,
):
    """Sum over the dominant modes (|s| <= omega, a complex pair once) of ``zeta_weight``
    max(0, floor - zeta) (plus ``alpha_weight`` max(0, Re s - alpha_floor), a floor on the
    slowest modes' decay),
    per loop (...,), and its gradient with respect to A0 and A1: (penalty, dP/dA0, dP/dA1).

    numpy only, from the same collocation as ``loop_roots``. A simple root s moves by
    ds = w^H dG v / (w^H v) (w, v its left and right eigenvectors; with V's inverse
    the rows of V^-1 are the w^H scaled so that w^H v = 1), and only the first
    block row of the generator G holds A0 and A1; zeta = -x / r with s = x + iy
    has dzeta/dx = -y^2 / r^3, dzeta/dy = x y / r^3. A root crossing |s| = omega
    changes the sum by at most its hinge. ``tuning.Tuner`` pulls dP/dA0, dP/dA1
    back to the gains through the Jacobians that made A0, A1.
    """
    n = A0.shape[-1]
    G = delay_generator(A0, A1, td, M)
    lam, V = per_matrix(np.linalg.eig, G)
    W = per_matrix(np.linalg.inv, V)  # rows: left eigenvectors with w^H v = 1
    penalty, px, py = _hinge(lam, floor, omega, alpha_floor, alpha_weight, zeta_weight)
    # ds_k/dG_ij = W[k, i] V[j, k]; dP/dG_ij = sum_k Re(ds_k) px_k + Im(ds_k) py_k
    c = px - 1j * py  # Re(a) px + Im(a) py = Re(a (px - i py))
    dG = np.real(np.einsum("...ki,...jk,...k->...ij", W[..., :, :n], V, c))
    return penalty, dG[..., :, :n], dG[..., :, n * M :]


def damping_penalty(
    roots,
    floor: float,
    omega: float = OMEGA_DOMINANT,
    alpha_floor: float | None = None,
    alpha_weight: float = 0.0,
    zeta_weight: float = 1.0,
) -> np.ndarray:
    """``damping_hinge``'s penalty alone, from the loop's roots (``loop_roots``), (...,): no
    eigenvectors, where no gradient is wanted."""
    return _hinge(np.asarray(roots), floor, omega, alpha_floor, alpha_weight, zeta_weight)[0]


def _hinge(lam, floor, omega, alpha_floor, alpha_weight, zeta_weight):
    """The damping hinge's penalty (...,) and its derivative in each root, as the real pair
    (dP/dx, dP/dy) with s = x + iy, (..., roots) each."""
    x, y = lam.real, lam.imag
    r = np.maximum(np.abs(lam), 1e-300)
    zeta = -x / r
    dominant = (np.abs(lam) <= omega) & (y >= 0)
    active = dominant & (zeta < floor)
    penalty = zeta_weight * np.sum(np.where(active, floor - zeta, 0.0), axis=-1)
    # -dzeta on active roots
    px = np.where(active, zeta_weight * y * y / r**3, 0.0)
    py = np.where(active, -zeta_weight * x * y / r**3, 0.0)
    if alpha_floor is not None and alpha_weight:
        slow = dominant & (x > alpha_floor)
        penalty = penalty + alpha_weight * np.sum(np.where(slow, x - alpha_floor, 0.0), axis=-1)
        px = px + np.where(slow, alpha_weight, 0.0)
    return penalty, px, py


def delay_margin_linear(A0, A1, td_max: float = 0.5, step: float = 1e-3, M: int = 12) -> np.ndarray:
    """The largest td on a ``step`` grid up to ``td_max`` for which the loop (A0, A1 from
    ``loop_matrices`` or ``hover_loop``) is stable at every grid td up to it, per loop (...,) [s];
    td_max where none on the grid is unstable."""
    tds = np.arange(step, td_max + step / 2, step)
    out = np.full(A0.shape[:-2], td_max)
    found = np.zeros(A0.shape[:-2], bool)
    for td in tds:
        unstable = rightmost_root(A0, A1, float(td), M) >= 0
        new = unstable & ~found
        out = np.where(new, td - step, out)
        found |= unstable
        if found.all():
            break
    return out


# ---------------------------------------------------------------- simulation


def simulate_verdict(sc, g: DSUDEGains, controller: str = "dsude", tol: float = np.radians(3.0)):
    """Classify batched nonlinear rollouts: (verdict (B,), metrics), codes of ``Status``.

    DIVERGED or LEFT_DOMAIN: the rollout's own status (non-finite, |state| >
    state_bound, or pitch beyond theta_limit); OSCILLATING: finite, but the peak
    |error| after ``peak_after`` exceeds ``tol`` (default 3 deg) on some channel, i.e.
    the loop did not settle onto the reference; OK ("converged"): otherwise.
    """
    from ..sim.rollout import evaluate

    m = evaluate(sc, g, controller)
    status, peak = np.asarray(m.status), np.asarray(m.peak)
    verdict = np.where(status != OK, status, np.where(np.max(peak, axis=-1) > tol, Status.OSCILLATING, OK))
    return verdict, m


# ---------------------------------------------------------------- region maps


class RegionMap(NamedTuple):
    """Four verdicts on an (ny, nx) grid of two gains (the rest from ``base``).

    margins: Conditions55 of (ny, nx, 3); holds55 (ny, nx); alpha0, alpha_td:
    worst channel's rightmost real part about hover without / with the dead time
    [1/s] (local verdicts); unconverged: cells where the collocation with M and 2M
    nodes disagree (their alpha_td is the 2M value, not trusted); sim: ``Status``
    (OK: converged, OSCILLATING, DIVERGED / LEFT_DOMAIN, UNRESOLVED); dt: the step
    each cell was simulated at [s] (the scenario's, or halved until the cell's fastest mode is resolved); rms:
    14-16 s RMS per channel [rad] (inf where not converged); seconds: time per
    verdict; sim_groups: per simulated dt, the cells and seconds it took.
    """

    x_name: str
    y_name: str
    x: np.ndarray
    y: np.ndarray
    log: bool
    margins: Conditions55
    holds55: np.ndarray
    alpha0: np.ndarray
    alpha_td: np.ndarray
    unconverged: np.ndarray
    sim: np.ndarray
    dt: np.ndarray
    rms: np.ndarray
    td: float
    scenario_dt: float
    seconds: dict
    sim_groups: tuple = ()
    lyapunov: np.ndarray | None = None  # (ny, nx) exponent along the run [1/s] (trajectory=True), nan: not run

    def summary(self) -> dict:
        """Counts of agreement between (55) and the three other notions of stability."""
        lin, dly = self.alpha0 < 0, self.alpha_td < 0
        resolved = self.sim != Status.UNRESOLVED
        sim_ok = self.sim == OK
        h = self.holds55
        local_only = dly & resolved & ~sim_ok
        return {
            "points": int(h.size),
            "55 holds": int(h.sum()),
            "55 holds, linear unstable": int((h & ~lin).sum()),
            "55 holds, delay-aware unstable": int((h & ~dly).sum()),
            "55 holds, simulation not converged": int((h & resolved & ~sim_ok).sum()),
            "55 fails, linear stable": int((~h & lin).sum()),
            "55 fails, delay-aware stable": int((~h & dly).sum()),
            "55 fails, simulation converged": int((~h & resolved & sim_ok).sum()),
            "delay-aware not converged in M (M vs 2M)": int(self.unconverged.sum()),
            "simulation unresolved": int((~resolved).sum()),
            "simulated at a finer dt than the scenario's": int((resolved & (self.dt < self.scenario_dt)).sum()),
            "delay-aware and simulation agree (resolved points)": int((resolved & (dly == sim_ok)).sum()),
            "delay-aware stable, simulation not converged": int(local_only.sum()),
            # the most stable-looking of them: how far below 0 a local verdict must reach
            "most negative alpha_td among those [1/s]": float(self.alpha_td[local_only].min())
            if local_only.any()
            else None,
            "resolved points": int(resolved.sum()),
        }


def _cell_exponents(sc, g: DSUDEGains, controller, sim: np.ndarray, dts: np.ndarray) -> np.ndarray:
    """The exponent along the run of every simulated cell, at the dt it was simulated at: one
    batch per dt (nan where the run failed or the cell was not simulated)."""
    lam = np.full(sim.shape, np.nan)
    for dt in np.unique(dts[sim != Status.UNRESOLVED]):
        sel = (dts == dt) & (sim != Status.UNRESOLVED)
        cells = DSUDEGains(*(v[sel] for v in g))
        l_, s_ = trajectory_exponent(sc.replace(dt=float(dt), dt_check="off"), cells, controller)
        lam[sel] = np.where(s_ == OK, l_, np.nan)
    return lam


def _check_map_args(x_name, y_name, x_range, y_range, n, max_halvings, controller) -> None:
    for name in (x_name, y_name):
        if name not in DSUDEGains._fields:
            raise DSUDEInputError(f"region_map: unknown gain {name!r}; choose from {DSUDEGains._fields}")
    if x_name == y_name:
        raise DSUDEInputError("region_map: x_name and y_name must differ")
    for name, (lo, hi) in ((x_name, x_range), (y_name, y_range)):
        if not (0 < lo < hi and np.isfinite(hi)):
            raise DSUDEInputError(f"region_map: range of {name} must satisfy 0 < low < high, got {(lo, hi)}")
    if not isinstance(n, int) or n < 2:
        raise DSUDEInputError(f"region_map: n must be an integer >= 2, got {n!r}")
    if not isinstance(max_halvings, int) or max_halvings < 0:
        raise DSUDEInputError(f"region_map: max_halvings must be an integer >= 0, got {max_halvings!r}")
    if resolve(controller).gains_cls is not DSUDEGains:
        raise DSUDEInputError(f"region_map: maps planes of DSUDEGains; controller {controller!r} takes other gains")


def _map_grid(x_name, y_name, x_range, y_range, n, log, base: DSUDEGains):
    """The grid's axes and its n * n gain sets, row-major (y, x), each field (n * n, 3)."""
    space = np.geomspace if log else np.linspace
    xs, ys = space(*x_range, n), space(*y_range, n)
    X, Y = np.meshgrid(xs, ys)
    fields = {
        f: np.broadcast_to(np.asarray(channels(v, f"base.{f}"), np.float64), (n * n, 3))
        for f, v in base._asdict().items()
    }
    fields[x_name] = np.repeat(X.reshape(-1, 1), 3, axis=1)
    fields[y_name] = np.repeat(Y.reshape(-1, 1), 3, axis=1)
    return xs, ys, DSUDEGains(**fields)


def _delay_aware_roots(A0, A1, td, M, converge_band, converge_tol):
    """Rightmost delay-aware root per cell and channel, and whether it failed the M vs 2M check."""
    # Channels with equal loop matrices have equal spectra: solve each distinct one once.
    nz = A0.shape[-1]
    key = np.concatenate([A0.reshape(-1, nz * nz), A1.reshape(-1, nz * nz)], axis=1)
    _, first, inv = np.unique(key, axis=0, return_index=True, return_inverse=True)
    A0u, A1u = A0.reshape(-1, nz, nz)[first], A1.reshape(-1, nz, nz)[first]
    a_u = rightmost_root(A0u, A1u, td, M)
    near = np.abs(a_u) < converge_band
    bad_u = np.zeros(a_u.shape, bool)
    if near.any():
        fine = rightmost_root(A0u[near], A1u[near], td, 2 * M)
        bad_u[near] = np.abs(fine - a_u[near]) > converge_tol * (1.0 + np.abs(fine))
        a_u[near] = fine
    return a_u[inv.reshape(-1)].reshape(A0.shape[:2]), bad_u[inv.reshape(-1)].reshape(A0.shape[:2])


def _simulated_cells(sc, g: DSUDEGains, controller, max_halvings: int, progress):
    """The simulated verdict of every cell, stiff cells at dt / 2^k (one batch per k):
    (verdicts, dt per cell, RMS where converged, one record per batch)."""
    from ..sim.scenario import loop_rate, stiff_limit

    cells = g.k1.shape[0]
    sim, rms, dts, groups = np.full(cells, Status.UNRESOLVED), np.full((cells, 3), np.inf), np.full(cells, sc.dt), []
    _, Ta_nom, _ = sc.nominal()
    # A controller without its own rate analysis (BSUDE) shares DSUDE's gains and loops.
    ctrl = resolve(controller)
    ctrl = ctrl if ctrl.has_rates else CONTROLLERS["dsude"]
    rate = loop_rate(ctrl, g, channels(Ta_nom, "Scenario.Ta"), channels(sc.Ta, "Scenario.Ta"))
    # the first k with dt / 2^k <= the stiffness limit; halving keeps td, T and the windows on the grid
    k = np.maximum(np.ceil(np.log2(sc.dt / stiff_limit(sc.integrator, rate)) - 1e-9), 0).astype(int)
    for kk in np.unique(k[k <= max_halvings]):
        sel = k == kk
        dt = sc.dt / 2.0**kk
        if progress is not None:
            progress(dt, int(sel.sum()))
        t1 = time.perf_counter()
        sub = DSUDEGains(*(v[sel] for v in g))
        verdict, m = simulate_verdict(sc.replace(dt=dt, dt_check="off"), sub, controller)
        sim[sel], dts[sel] = verdict, dt
        rms[sel] = np.where(verdict[:, None] == OK, np.asarray(m.rms), np.inf)
        groups.append(dict(dt=dt, cells=int(sel.sum()), seconds=time.perf_counter() - t1))
    return sim, dts, rms, groups


def trajectory_exponent(sc, g, controller: str = "dsude", t0: float | None = None, chunk: int = 1024):
    """The largest Lyapunov exponent of the loop along the scenario's run [1/s] and the run's
    status, per gain set or airframe (``sim.rollout.lyapunov``), batches of ``chunk`` at a
    time (one compilation: the last chunk padded). A verdict along the manoeuvre: below
    zero, small perturbations of this trajectory decay; unlike the verdicts about hover it
    sees the reference and the nonlinear loop, and unlike the simulated one it has a margin.
    """
    from ..sim.rollout import lyapunov

    flat = [np.asarray(v) for v in g]
    B = max((v.shape[0] for v in flat if v.ndim == 2), default=0)
    if B <= chunk:
        lam, status = lyapunov(sc, g, controller, t0)
        return np.asarray(lam), np.asarray(status)
    lam, status = np.empty(B), np.empty(B, np.int32)
    for lo in range(0, B, chunk):
        idx = np.minimum(np.arange(lo, lo + chunk), B - 1)
        sub = type(g)(*(v[idx] if v.ndim == 2 else v for v in flat))
        l_, s_ = lyapunov(sc, sub, controller, t0)
        n = min(chunk, B - lo)
        lam[lo : lo + n], status[lo : lo + n] = np.asarray(l_)[:n], np.asarray(s_)[:n]
    return lam, status


class Collocation(NamedTuple):
    """The delay-aware verdict of a region map: the rightmost root by ``M`` collocation nodes;
    where |alpha| < ``band`` [1/s] it is recomputed with 2M, and cells whose two values differ
    by more than ``tol`` (1 + |alpha|) are flagged ``unconverged`` (they keep the 2M value)."""

    M: int = 8
    band: float = 0.5
    tol: float = 1e-3


class MapSimulation(NamedTuple):
    """The simulated verdict of a region map: ``run`` it at all; cells too stiff for the
    scenario's dt (``recommended_dt``'s bound) are simulated at dt / 2^k, the first k that
    resolves them, k <= ``max_halvings`` (one batch, and one compilation, per k; the rest
    ``Status.UNRESOLVED``); ``trajectory``: also the largest Lyapunov exponent along the run of
    every simulated cell, at its dt (``trajectory_exponent``; nan where the run failed)."""

    run: bool = True
    max_halvings: int = 8
    trajectory: bool = False


def _linear_verdicts(sc, g, controller: str, col: Collocation, secs: dict):
    """The map's three analytic verdicts, each timed into ``secs``: (55)'s conditions, the
    delay-free linear loop's rightmost root, and the delay-aware one (with where it did not
    converge); returns (conditions, alpha0, alpha_td, unconverged, td)."""
    t0 = time.perf_counter()
    c = conditions_55(g)
    secs["55"] = time.perf_counter() - t0
    t0 = time.perf_counter()
    A0, A1, td = hover_loop(sc, g, controller)
    alpha0 = np.linalg.eigvals(A0 + A1).real.max(axis=-1)
    secs["linear"] = time.perf_counter() - t0
    t0 = time.perf_counter()
    if td > 0:
        alpha_td, unconverged = _delay_aware_roots(A0, A1, td, col.M, col.band, col.tol)
    else:
        alpha_td, unconverged = alpha0, np.zeros(alpha0.shape, bool)
    secs["delay-aware"] = time.perf_counter() - t0
    return c, alpha0, alpha_td, unconverged, td


def _simulated_verdicts(sc, g, controller: str, simu: MapSimulation, n: int, progress, secs: dict):
    """The map's simulated verdict (and the exponent along the run where asked), timed into
    ``secs``: (verdicts, dt per cell, RMS, the dt groups, exponents or None)."""
    t0 = time.perf_counter()
    if simu.run:
        sim, dts, rms, groups = _simulated_cells(sc, g, controller, simu.max_halvings, progress)
    else:
        sim, dts, groups = np.full(n * n, Status.UNRESOLVED), np.full(n * n, sc.dt), []
        rms = np.full((n * n, 3), np.inf)
    secs["simulation"] = time.perf_counter() - t0
    lam = None
    if simu.trajectory and simu.run:
        t0 = time.perf_counter()
        lam = _cell_exponents(sc, g, controller, sim, dts).reshape(n, n)
        secs["trajectory"] = time.perf_counter() - t0
    return sim, dts, rms, groups, lam


def region_map(
    x_name: str,
    x_range,
    y_name: str,
    y_range,
    base: DSUDEGains | None = None,
    scenario=None,
    n: int = 128,
    log: bool = True,
    controller: str = "dsude",
    collocation: Collocation | None = None,
    simulation: MapSimulation | None = None,
    progress=None,
) -> RegionMap:
    """Evaluate all four verdicts on an n x n grid over two gains (any of DSUDEGains' fields),
    log-spaced (``log``) or linear.

    ``base`` gives the other gains (default Table 1), ``scenario`` the plant,
    actuator (its Ta, td) and the run for the simulated verdict (default the
    paper's); the linear verdicts take the plant from it and the controller's
    nominal model (``hover_loop``). ``collocation``: how the delay-aware root is
    computed and checked (default ``Collocation()``); ``simulation``: the simulated
    verdict (default ``MapSimulation()``). ``progress(dt, cells)`` is called before each simulated batch.
    """
    from ..sim.scenario import paper_scenario

    col, simu = collocation or Collocation(), simulation or MapSimulation()
    _check_map_args(x_name, y_name, x_range, y_range, n, simu.max_halvings, controller)
    sc = scenario or paper_scenario()
    if np.ndim(sc.Ta) > 1 or np.ndim(sc.J) > 1:
        raise DSUDEInputError("region_map: needs an unbatched scenario (one airframe)")
    xs, ys, g = _map_grid(x_name, y_name, x_range, y_range, n, log, base or DSUDEGains.table1())
    secs = {}
    c, alpha0, alpha_td, unconverged, td = _linear_verdicts(sc, g, controller, col, secs)
    sim, dts, rms, groups, lam = _simulated_verdicts(sc, g, controller, simu, n, progress, secs)
    shape = (n, n)
    return RegionMap(
        x_name=x_name,
        y_name=y_name,
        x=xs,
        y=ys,
        log=log,
        margins=Conditions55(*(v.reshape(shape + (3,)) for v in c)),
        holds55=c.holds.all(axis=-1).reshape(shape),
        alpha0=alpha0.max(axis=-1).reshape(shape),
        alpha_td=alpha_td.max(axis=-1).reshape(shape),
        unconverged=unconverged.any(axis=-1).reshape(shape),
        sim=sim.reshape(shape),
        dt=dts.reshape(shape),
        rms=rms.reshape(shape + (3,)),
        td=td,
        scenario_dt=sc.dt,
        seconds=secs,
        sim_groups=tuple(groups),
        lyapunov=lam,
    )
