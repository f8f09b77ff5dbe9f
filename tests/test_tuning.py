"""Tuning: the (55) parameterization, the loss gradient, descent, resume, and the CLI's errors."""

import json
import os
import subprocess
import sys
from types import SimpleNamespace

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from conftest import ctrl_c_when

import dsude_jax as dj
from dsude_jax import stability as st
from dsude_jax import uncertainty as U
from dsude_jax.studies import checkpoint
from dsude_jax.studies import tuning as tu

SMALL = dict(T=3.0, rms_window=(2.0, 3.0), peak_after=1.0, reference=dj.PaperReference(psi_switch=1.5))
ROOT = os.path.join(os.path.dirname(__file__), "..")


@pytest.mark.x64
def test_parameterization_satisfies_55_and_round_trips():
    rng = np.random.default_rng(0)
    c = tu.Constraint55(margin=0.05)
    z = dj.DSUDEGains(*(rng.normal(0.0, 3.0, (500, 3)) for _ in range(8)))
    g = dj.DSUDEGains(*(np.asarray(v, np.float64) for v in c.gains(z)))
    cond = st.conditions_55(g)
    assert cond.holds.all()
    # and with the margin: Ts2 <= 0.95 (Tf1 + 1/k1), 1/Ts3 >= 2 (1/Tf2 + k2) / 0.95
    assert np.all(g.Ts2 <= 0.95 * (g.Tf1 + 1 / g.k1) * (1 + 1e-9))
    assert np.all(1 / g.Ts3 >= 2 * (1 / g.Tf2 + g.k2) / 0.95 * (1 - 1e-9))
    back = c.params(g)
    ok = np.all(np.abs(np.stack(z)) < 15, axis=0)  # sigmoid saturates beyond that in float64
    np.testing.assert_allclose(np.stack(back)[:, ok], np.stack(z)[:, ok], rtol=1e-6, atol=1e-6)
    with pytest.raises(dj.DSUDEInputError, match=r"gains\.Ts3: outside \(55\)"):
        c.params(dj.DSUDEGains.table1()._replace(Ts3=0.2))


def _members(K=2, dtype="float64", seed=3):
    """The nominal SMALL airframe and K of the default population (sensor noise included)."""
    sc = dj.paper_scenario(dtype=dtype, dt=5e-3, noise_period=5e-3, **SMALL)
    return tu.tuning_members(sc, U.default_population(), K, seed=seed)


# damping_floor 0.75 and corner_floor 0.3: above Table 1's 0.67 and 0.25, so the terms are active,
# and slow_floor -1.2, right of Table 1's slowest modes (-0.97, -1.72)
ALL_TERMS = tu.LossWeights(
    overshoot=0.3,
    peak=0.3,
    iae=0.5,
    effort=0.2,
    rate=2e-3,
    damping=1.0,
    damping_floor=0.75,
    corner_floor=0.3,
    slow=0.5,
    slow_floor=-1.2,
)


def _directional_check(tn, z, n_dir=2, h=1e-5, rtol=2e-4):
    """Gradient of Tuner.loss_and_grad against central differences of Tuner.loss along random directions."""
    _, _, grad = tn.loss_and_grad(z)
    g = np.concatenate([np.ravel(x) for x in grad])
    rng = np.random.default_rng(0)
    for _ in range(n_dir):
        d = rng.standard_normal(g.size)
        parts = np.split(d, np.cumsum([np.size(x) for x in z])[:-1])
        dz = type(z)(*(p.reshape(np.shape(x)) for p, x in zip(parts, z)))
        up = type(z)(*(np.asarray(a) + h * b for a, b in zip(z, dz)))
        dn = type(z)(*(np.asarray(a) - h * b for a, b in zip(z, dz)))
        both = type(z)(*(np.concatenate([a, b]) for a, b in zip(up, dn)))
        loss, _ = tn.loss(both)
        fd = (loss[0] - loss[1]) / (2 * h)
        np.testing.assert_allclose(float(g @ d), fd, rtol=rtol, atol=1e-7)


@pytest.mark.x64
def test_new_metrics_gradients_match_central_differences():
    """Overshoot and the command's total variation are differentiable through the rollout."""
    sc = dj.paper_scenario(dtype="float64", **SMALL)

    def f(x, field):
        m = dj.evaluate(sc, dj.DSUDEGains.table1()._replace(k1=x[0], Tf2=x[1]))
        return jnp.sum(getattr(m, field))

    x0 = jnp.array([2.0, 0.2])
    for field in ("overshoot", "rate"):
        g = np.asarray(jax.grad(f)(x0, field))
        fd = [(float(f(x0.at[i].add(1e-6), field)) - float(f(x0.at[i].add(-1e-6), field))) / 2e-6 for i in range(2)]
        np.testing.assert_allclose(g, fd, rtol=1e-4, err_msg=field)
        assert np.all(np.abs(g) > 0), field


def test_damping_hinge_value_and_gradient():
    """The damping term: Table 3's 4.5 Hz mode (-3.40 +- 28.56j, zeta 0.118) is its one dominant
    mode below 0.3, Table 1's (zeta 0.67) none; its matrix gradient (eigenvalue perturbation)
    matches central differences along random directions."""
    A0, A1 = st.loop_matrices(dj.DSUDEGains.table3(), 0.05)
    zeta = st.least_damping(st.loop_roots(A0, A1, 0.04))
    assert abs(zeta[0] - 0.118) < 5e-3
    p, d0, d1 = st.damping_hinge(A0, A1, 0.04, 0.3)
    np.testing.assert_allclose(p, 0.3 - zeta, rtol=1e-9)
    assert np.all(st.damping_hinge(*st.loop_matrices(dj.DSUDEGains.table1(), 0.05), 0.04, 0.3)[0] == 0)
    rng = np.random.default_rng(1)
    for _ in range(2):
        E0, E1 = rng.standard_normal(A0.shape), rng.standard_normal(A1.shape)
        h = 1e-6
        fd = (
            st.damping_hinge(A0 + h * E0, A1 + h * E1, 0.04, 0.3)[0]
            - st.damping_hinge(A0 - h * E0, A1 - h * E1, 0.04, 0.3)[0]
        ) / (2 * h)
        np.testing.assert_allclose(np.sum(d0 * E0, (-2, -1)) + np.sum(d1 * E1, (-2, -1)), fd, rtol=1e-4)


@pytest.mark.x64
def test_tuner_loss_gradient_matches_central_differences_mean_and_cvar():
    """Every loss term on, the robust loss over the nominal airframe and 2 noisy members:
    mean and CVaR, through the host-side aggregation of per-sample gradients."""
    tn = tu.Tuner(_members(2), weights=ALL_TERMS)
    z = tn.stack([dj.DSUDEGains.table1()._replace(Tf1=0.3)])
    z = type(z)(*(np.asarray(v, np.float64) for v in z))
    per, m, _ = tn.loss_and_grad(z)
    assert m.rms.shape == (1, 3) and np.isfinite(per).all()
    _directional_check(tn, z)
    tn.risk, tn.cvar_alpha = "cvar", 0.5
    _directional_check(tn, z)


def _guard_airframes():
    """Three airframes of the population as a guard's batch: (scenario, draws, keys, batch); the
    third, unlimited and at td 0.3 s, leaves the domain."""
    sc = dj.paper_scenario(dtype="float64", dt=5e-3, noise_period=5e-3, **SMALL)
    draws, keys = U.sample_batch(U.default_population(), sc, 4, np.arange(3))
    draws = {k: np.array(v) for k, v in draws.items()}
    draws["td"] = np.array([[0.06] * 3, [0.03] * 3, [0.3] * 3])
    draws["u_limit"][2], draws["rate_limit"][2] = 1e3, 1e5
    guarded = U.apply(sc.replace(max_delay_steps=80), draws, keys)
    return sc, draws, keys, guarded


@pytest.mark.x64
def test_guard_adds_each_airframes_hinge_and_its_gradient():
    """The robust loop's adversarial airframes (``Guard``): each adds weight x max(0, closeness -
    margin) to the loss, closeness as the worst-case search scores the airframe's own run; an
    inactive (padding) row adds nothing, even where it diverges; the gradient through the
    hinge matches central differences; an airframe that diverges makes the gains inadmissible;
    ``hold`` swaps in another set of airframes without a compile."""
    from dsude_jax.studies import worst as W

    members = _members(1)
    sc, draws, keys, guarded = _guard_airframes()
    limit, margin, weight = np.radians(20.0), 0.02, 3.0
    plain = tu.Tuner(members)
    tn = tu.Tuner(members, guard=tu.Guard(guarded, limit, margin, weight, active=np.array([True, True, False])))
    g = [dj.DSUDEGains.table1(), dj.DSUDEGains.table1()._replace(k1=3.0)]
    z = type(tn.stack(g))(*(np.asarray(v, np.float64) for v in tn.stack(g)))
    loss, _ = tn.loss(z)
    base, _ = plain.loss(z)
    c = tn.guard_closeness(z)
    gz = dj.DSUDEGains(*(np.asarray(v, np.float64) for v in tn.constraint.gains(type(z)(*map(jnp.asarray, z)))))
    owns = []
    for i in range(2):
        m = dj.evaluate(guarded, dj.DSUDEGains(*(v[i] for v in gz)))
        owns.append(own := np.asarray(W.closeness(m, "peak", limit)))
        np.testing.assert_allclose(c[i, :2], own[:2], rtol=1e-9)
        assert own[2] == W.FAILED_SCORE and own[0] > margin
        np.testing.assert_allclose(loss[i] - base[i], weight * np.maximum(own[:2] - margin, 0).sum(), rtol=1e-9)
    _directional_check(tn, type(z)(*(v[:1] for v in z)))
    assert np.all(tn.loss(z)[1].status == dj.OK)
    loose = tu.Tuner(members, guard=tu.Guard(guarded, limit, margin, weight))  # the diverging one counts
    assert not np.any(loose.loss(z)[1].status == dj.OK)
    assert loose.fail_score == loose.weights.fail + weight * 1.0 * 3  # below every admissible gain set
    # the next round's set, held by the programs compiled for the last: airframe 1 twice, 2 inactive
    twice = {k: v[[1, 1, 2]] for k, v in draws.items()}
    programs = dict(loose._programs)
    again = U.apply(sc.replace(max_delay_steps=80), twice, keys[[1, 1, 2]])
    loose.hold(tu.Guard(again, limit, margin, weight, active=np.array([True, True, False])))
    held, m = loose.loss(z)
    assert loose._programs == programs and np.all(m.status == dj.OK)
    # the programs hold the shared leaves and the hinge as constants: a set that differs there is refused
    leaves, tdef = jax.tree_util.tree_flatten(again)
    i = next(i for i, x in enumerate(leaves) if i not in tu._airframe_rows(leaves) and np.size(x))
    leaves[i] = np.asarray(leaves[i]) + 0.01
    shifted = jax.tree_util.tree_unflatten(tdef, leaves)
    for other in (tu.Guard(shifted, limit, margin, weight), tu.Guard(again, limit, 2 * margin, weight)):
        with pytest.raises(dj.DSUDEInputError, match="guard: another set of airframes at the same scenario"):
            loose.hold(other)
    fewer = U.apply(sc.replace(max_delay_steps=80), {k: v[:2] for k, v in draws.items()}, keys[:2])
    with pytest.raises(dj.DSUDEInputError, match="holds another set of 3 airframes, got 2"):
        loose.hold(tu.Guard(fewer, limit, margin, weight))
    for i, own in enumerate(owns):
        np.testing.assert_allclose(held[i] - base[i], 2 * weight * max(own[1] - margin, 0), rtol=1e-9)


@pytest.mark.x64
def test_guard_in_blocks_gives_one_runs_loss_and_skips_the_blocks_with_no_active_airframe():
    """``Guard.block``: the airframes run a block a call, the last block padded; the loss,
    gradient, status and closeness are those of one call over them all, and a block that holds no
    active airframe is not run (its closeness NaN), nor does its diverging airframe count."""
    members = _members(1)
    sc, draws, keys, guarded = _guard_airframes()
    limit, margin, weight = np.radians(20.0), 0.02, 3.0
    g = [dj.DSUDEGains.table1(), dj.DSUDEGains.table1()._replace(k1=3.0)]
    for active in (np.array([True, True, False]), np.array([True, False, True])):
        one, blocked = (
            tu.Tuner(members, guard=tu.Guard(guarded, limit, margin, weight, active=active, block=b)) for b in (None, 2)
        )
        z = type(one.stack(g))(*(np.asarray(v, np.float64) for v in one.stack(g)))
        assert blocked.guard.blocks == ([0] if not active[2] else [0, 1]) and one.guard.blocks == [0]
        (l1, m1, g1), (l2, m2, g2) = one.loss_and_grad(z), blocked.loss_and_grad(z)
        np.testing.assert_allclose(l2, l1, rtol=1e-12)
        np.testing.assert_array_equal(m2.status, m1.status)
        assert np.all(m1.status == dj.OK) == (not active[2])
        for a, b in zip(g2, g1):
            np.testing.assert_allclose(a, b, rtol=1e-10, atol=1e-14)
        c1, c2 = one.guard_closeness(z), blocked.guard_closeness(z)
        np.testing.assert_allclose(c2[:, :2], c1[:, :2], rtol=1e-12)
        assert np.isnan(c2[:, 2]).all() != bool(active[2])
    with pytest.raises(dj.DSUDEInputError, match="limit, margin, weight, cap and block"):
        blocked.hold(tu.Guard(guarded, limit, margin, weight, active=active))


def test_linear_checks_collocation_agrees_with_twice_the_nodes():
    """The tuner's linear checks and damping term take the delay-aware roots at ``NODES``
    collocation nodes: over Table 1, Table 3 and 126 gain sets around them (log-normal, 0.5 in
    each log-gain), nominal and at the worst corner, the rightmost root and the least damping
    ratio of the dominant modes agree with twice the nodes, so the verdicts do too."""
    from dsude_jax.studies import stability as st

    tn = tu.Tuner(_members(1))
    rng = np.random.default_rng(0)
    base = [dj.DSUDEGains.table1().per_channel(), dj.DSUDEGains.table3().per_channel()]
    gs = base + [
        dj.DSUDEGains(*(np.asarray(v) * np.exp(0.5 * rng.standard_normal(3)) for v in base[i % 2])) for i in range(126)
    ]
    g = dj.DSUDEGains(*(np.stack([getattr(x, f) for x in gs]) for f in dj.DSUDEGains._fields))
    _, (A0, A1), (C0, C1) = tn._linearize(g)
    for X0, X1, td in ((A0, A1, tn._td0), (C0, C1, tn._corner[1])):
        lo, hi = (st.loop_roots(X0, X1, td, M) for M in (tu.NODES, 2 * tu.NODES))
        right = [r.real.max(-1).max(-1) for r in (lo, hi)]
        zeta = [st.least_damping(r).min(-1) for r in (lo, hi)]
        assert (right[1] < -0.25).sum() > 20 and (right[1] > 0).sum() > 20  # both sides of alpha_max
        np.testing.assert_allclose(right[0], right[1], atol=1e-4)  # measured 2e-5: 16 against 24 nodes, 4e-5
        np.testing.assert_allclose(zeta[0], zeta[1], atol=1e-6)  # measured 2e-8


@pytest.mark.x64
def test_robust_loss_is_weighted_nominal_plus_mean_or_cvar_over_members():
    K = 3
    members = _members(K)
    tn = tu.Tuner(members, nominal_weight=2.0)
    g = [dj.DSUDEGains.table1(), dj.DSUDEGains.table1()._replace(k1=3.0)]
    z = tn.stack(g)
    z = type(z)(*(np.asarray(v, np.float64) for v in z))
    mean_loss, worst = tn.loss(z)
    tn.risk, tn.cvar_alpha = "cvar", 0.5
    cvar_loss, _ = tn.loss(z)
    assert worst.rms.shape == (2, 3)

    def member(k):  # member k of the batch as a scenario of its own
        return jax.tree_util.tree_map(lambda x: x[k] if np.ndim(x) == 2 else x, members)

    gz = dj.DSUDEGains(*(np.asarray(v, np.float64) for v in tn.constraint.gains(type(z)(*map(jnp.asarray, z)))))
    w = tn.weights
    Tp, td, r = tn._corner
    nominal, corner = st.loop_matrices(gz, 0.05), st.loop_matrices(gz, 0.05, Tp, r)
    roots = st.loop_roots(*nominal, 0.04, 8)
    slow = np.where((np.abs(roots) <= st.OMEGA_DOMINANT) & (roots.imag >= 0), roots.real - w.slow_floor, 0.0)
    damp = (
        w.damping * st.damping_hinge(*nominal, 0.04, w.damping_floor, 8)[0].sum(-1)
        + w.slow * np.maximum(slow, 0.0).sum((-2, -1))
        + w.damping * st.damping_hinge(*corner, td, w.corner_floor, 8)[0].sum(-1)
    )
    for i in range(2):
        each = []
        for k in range(K + 1):
            m = dj.evaluate(member(k), g[i])
            each.append(float(tu.sample_loss(jax.tree_util.tree_map(lambda x: x[None], m), tn.weights, members.T)[0]))
        each = np.array(each)
        np.testing.assert_allclose(mean_loss[i], 2.0 * each[0] + each[1:].mean() + damp[i], rtol=1e-6)
        np.testing.assert_allclose(cvar_loss[i], 2.0 * each[0] + np.sort(each[1:])[-2:].mean() + damp[i], rtol=1e-6)


def test_gradient_runs_in_one_starts_shape_shared_by_tuners_alike():
    """The gradient of several gain sets runs in calls of one start's shape, the values those of
    one call each, and a second Tuner alike (the robust loop's, with its one start) lowers the
    same program, which the compilation cache then holds for it."""
    members = _members(1, dtype="float32")
    tn, again = tu.Tuner(members), tu.Tuner(members)
    g = [dj.DSUDEGains.table1(), dj.DSUDEGains.table1()._replace(k1=3.0), dj.DSUDEGains.table1()._replace(k2=3.0)]
    z = tn.stack(g)
    calls = tn._dispatch(z, grad=True)[0]
    n = tn._pad(1)
    assert len(calls) == -(-3 // n) and {c[0].shape for c in calls} == {(n * tn.K,)}
    loss, _, grad = tn.loss_and_grad(z)
    for i in range(3):
        one = again.loss_and_grad(type(z)(*(np.asarray(v)[i : i + 1] for v in z)))
        np.testing.assert_allclose(loss[i], one[0][0], rtol=1e-6)
        for a, b in zip(grad, one[2]):
            np.testing.assert_allclose(a[i], b[0], rtol=1e-5, atol=1e-8)
    zrep = type(z)(*(np.repeat(np.asarray(v)[:n], tn.K, axis=0) for v in z))
    assert tn._program(n)[0].lower(zrep).as_text() == again._program(n)[0].lower(zrep).as_text()


@pytest.mark.x64
def test_failed_sample_gives_finite_loss_and_gradient():
    """A member that tips over costs ``fail`` with a zero, finite gradient: the gain set's loss
    and gradient are its healthy member's plus that."""
    sc = dj.paper_scenario(dtype="float64", **SMALL)
    w = ALL_TERMS._replace(damping=0.0, slow=0.0)
    tn = tu.Tuner(sc.replace(td=np.array([[0.04], [0.3]])), weights=w)
    z = tn.stack([dj.DSUDEGains.table1()])
    (call,) = tn._dispatch(z, grad=True)[0]  # one gain set: one call
    per_sample, m, grads = (jax.tree_util.tree_map(np.asarray, x) for x in call)
    assert list(m.status) == [dj.OK, dj.LEFT_DOMAIN] and per_sample[1] == w.fail
    assert all(np.all(np.isfinite(a)) and np.all(a[1] == 0) and np.any(a[0] != 0) for a in grads)
    per, worst, grad = tn.loss_and_grad(z)
    assert int(worst.status[0]) != dj.OK
    np.testing.assert_allclose(per[0], per_sample[0] + w.fail, rtol=1e-12)
    for a, b in zip(grad, grads):
        np.testing.assert_allclose(a[0], b[0], rtol=1e-12)


def _tuner(steps=6):
    sc = dj.paper_scenario(**SMALL)
    return tu.Tuner(sc, steps=steps, learning_rate=0.05)


def test_short_tuning_reduces_the_loss_and_stays_admissible():
    tn = _tuner()
    s = tn.init([dj.DSUDEGains.table1(), dj.DSUDEGains.table1()._replace(k1=1.5)])
    first = s.best_loss.copy()
    for _ in range(6):
        s, info = tn.step(s)
    assert np.all(s.best_loss < first)
    g, _ = tn.best(s)
    assert st.conditions_55(g).holds.all()
    assert np.all(st.spectral_abscissa(g, 0.05, 0.04) < tn.alpha_max)
    assert st.least_damping(st.loop_roots(*st.loop_matrices(g, 0.05), 0.04)).min() >= tn.damping_min
    assert np.all(st.spectral_abscissa(g, 0.05, 0.06) < tn.alpha_max)  # 1.5 x the nominal td


def test_admissibility_uses_each_controllers_loop_and_the_simulated_verdict():
    """Fig. 4's case (Ta = 0.1): RDSUDE's own loop about hover (rightmost -0.29 +- 7.95j), not
    DSUDE's (-0.98), decides its linear checks; and its run, OK (finite) but oscillating with a
    peak error of ~15 deg, is not admissible whatever the linear checks say."""
    sc = dj.paper_scenario(Ta=0.1, T=10.0, rms_window=(8.0, 10.0), peak_after=5.0)
    g = dj.DSUDEGains(*(np.full((1, 3), v) for v in dj.DSUDEGains.table1()))
    loose = dict(damping_min=0.0, corner_damping_min=0.0, alpha_max=-0.5, corner=(0.1, 0.04, 1.0))
    rd, ds = tu.Tuner(sc, controller="rdsude", **loose), tu.Tuner(sc, controller="dsude", **loose)
    assert not rd.linear_admissible(g)[0] and ds.linear_admissible(g)[0]
    _, m = rd.loss(rd.stack([dj.DSUDEGains.table1()]))
    assert int(m.status[0]) == dj.OK and np.degrees(m.peak[0].max()) > 10
    assert not rd.simulated_ok(m)[0]
    assert tu.Tuner(sc, controller="rdsude", oscillation_tol=None, **loose).simulated_ok(m)[0]


@pytest.mark.parametrize("controller", ["pid", "bsude"])
def test_other_controllers_tune_through_the_same_machinery(controller):
    """PID in log-gains (u_max = inf held fixed), back-stepping UDE in the (55) map; both descend."""
    from dsude_jax.model.controllers import PIDGains

    sc = dj.paper_scenario(**SMALL)
    tn = tu.Tuner(sc, controller=controller, steps=6, learning_rate=0.05)
    start = PIDGains.hand_placed() if controller == "pid" else dj.DSUDEGains.table1()
    s = tn.init([start])
    first = s.best_loss.copy()
    for _ in range(6):
        s, _ = tn.step(s)
    assert np.all(s.best_loss < first)
    g, _ = tn.best(s)
    assert isinstance(g, type(start))
    if controller == "pid":
        assert np.all(np.isinf(g.u_max)) and np.all(np.asarray(g.Kp_att) > 0)


def test_resume_continues_the_same_trajectory(tmp_path):
    """Every method, checkpointed mid-run and resumed, ends bit for bit where the straight run does.
    Hybrid is checkpointed in its CMA phase and again in its gradient phase, so it covers the
    states of "cma" (the sampler's) and "adam" (the Tuner's) as well. One Tuner for both: the
    methods differ in their state, not in the programs they run."""
    tn = tu.Tuner(_members(1, dtype="float32"))
    starts = [dj.DSUDEGains.table1(), dj.DSUDEGains.table1()._replace(Tf2=0.3)]
    for method in ("random", "hybrid"):
        kw = dict(popsize=4, seed=5)
        if method == "hybrid":
            kw.update(sample_steps=2, keep=2)

        def run(n, s=None, method=method, kw=kw):
            m = tu.make_method(method, tn, **kw)
            s = s if s is not None else m.init(starts)
            for _ in range(n):
                s, _ = m.step(s)
            return s

        straight = run(4)
        s = run(1)
        for k in (1, 2):
            path = str(tmp_path / f"{method}{k}.npz")
            checkpoint.save(path, s)
            m = tu.make_method(method, tn, **kw)
            s = checkpoint.load(path, m.init(starts), m)
            s = run(2 if k == 1 else 1, s)
        assert s.step == straight.step == 4, method
        np.testing.assert_array_equal(np.asarray(s.best_loss), np.asarray(straight.best_loss), err_msg=method)
        for a, b in zip(jax.tree_util.tree_leaves(straight.best_z), jax.tree_util.tree_leaves(s.best_z)):
            np.testing.assert_array_equal(np.asarray(a), np.asarray(b), err_msg=method)
    for a, b in zip(straight.search.sampler, s.search.sampler):  # CMA-ES's history, so its strategy
        np.testing.assert_array_equal(a, b)
    fresh = tu.make_method("hybrid", tn, **kw).sampler  # rebuilt from the arrays alone
    np.testing.assert_array_equal(fresh.mean(straight.search), fresh.mean(s.search))
    for a, b in zip(jax.tree_util.tree_leaves(straight.grad.z), jax.tree_util.tree_leaves(s.grad.z)):
        np.testing.assert_array_equal(np.asarray(a), np.asarray(b))
    _tampered_checkpoints_are_refused(tmp_path, s, tn, kw, starts)


def _tampered_checkpoints_are_refused(tmp_path, s, tn, kw, starts):
    """A checkpoint is read as numbers, checked against the configuration's own state: a
    pickle, a changed shape, a rewritten CMA-ES history, another format version or another
    method's file is refused in one line, and nothing in it runs."""
    import pickle

    good = str(tmp_path / "good.npz")
    checkpoint.save(good, s)
    with np.load(good) as f:
        arrays = {k: f[k] for k in f.files}

    def write(name, **change):
        path = str(tmp_path / name)
        np.savez(path, **{**arrays, **change})
        return path

    meta = json.loads(arrays["meta"].tobytes().decode())
    ran = tmp_path / "ran"
    evil = tmp_path / "evil.npz"

    class Opens:  # unpickled, it would create the file ``ran``
        def __reduce__(self):
            return (open, (str(ran), "w"))

    evil.write_bytes(pickle.dumps(Opens()))
    first = next(k for k in arrays if k.startswith("state.grad."))
    asked = arrays["state.search.sampler.asked"].copy()
    asked[0, 0, 0] += 1e-3
    cases = {
        str(evil): "not a tune.py checkpoint .it holds pickled objects, which are never loaded.",
        write("shape.npz", **{first: np.zeros((7, 3), arrays[first].dtype)}): "has shape",
        write("cma.npz", **{"state.search.sampler.asked": asked}): "does not replay",
        write("version.npz", meta=np.frombuffer(json.dumps({**meta, "version": 99}).encode(), np.uint8)): "version 99",
        write("extra.npz", **{"state.other": np.zeros(1)}): "fields this configuration does not",
    }
    for path, message in cases.items():
        m = tu.make_method("hybrid", tn, **kw)
        with pytest.raises(dj.DSUDEInputError, match=message) as e:
            checkpoint.load(path, m.init(starts), m)
        assert "\n" not in str(e.value)
    other = tu.make_method("random", tn, popsize=4, seed=5)
    with pytest.raises(dj.DSUDEInputError, match="of method 'hybrid'; this configuration runs 'random'"):
        checkpoint.load(good, other.init(starts), other)
    assert not ran.exists()


def test_the_tune_jobs_defaults_are_the_library_classes():
    """One source: the preset's tuning keys that set a field of LossWeights, Tuner,
    Constraint55 or HybridSearch equal that field's default, and build_tuner passes each
    key by name (a non-default value for every mapped key arrives on its field)."""
    import dataclasses

    from dsude_jax import tune
    from dsude_jax.tune.config import FIELDS, PRESETS, field_default
    from dsude_jax.tune.problem import build_tuner

    preset = PRESETS["paper"]["tuning"]
    for key, where in FIELDS.items():
        assert preset[key] == field_default(*where), key
    cls = {"LossWeights": tu.LossWeights, "Tuner": tu.Tuner, "Constraint55": tu.Constraint55}
    cls["HybridSearch"] = tu.HybridSearch
    for name, field in FIELDS.values():
        c = cls[name]
        assert field in (c._fields if name == "LossWeights" else [f.name for f in dataclasses.fields(c)])

    changed = {
        "rms_weights": [0.5, 0.6, 0.7], "risk": "cvar", "optimizer": "sgd", "schedule": "cosine",
        "controller": "dsude", "margin": 0.1, "population": 0,
    }  # fmt: skip
    for key, v in preset.items():
        if key in FIELDS and key not in changed:
            changed[key] = v + 1 if isinstance(v, int) else v * 0.5 if isinstance(v, float) else v
    jb = tune.resolve(tune.TuneConfig.preset("paper", **changed, switch_at=8.0))
    tuner, method = build_tuner(jb.cfg, jb.sc, jb.pop, rms_reference=None)
    objs = {"LossWeights": tuner.weights, "Tuner": tuner, "Constraint55": tuner.constraint, "HybridSearch": method}
    for key, (name, field) in FIELDS.items():
        got = getattr(objs[name], field)
        assert (list(got) if isinstance(got, tuple) else got) == changed[key], key


def test_tune_config_checks_what_the_command_line_checks():
    """TuneConfig is the one place a configuration is checked: the library call refuses what
    tune.py refuses, with the same line; a checked configuration survives its plain-data form;
    an Airframe object with [scenario]'s nominal-model keys is refused (they apply to a file)."""
    from dsude_jax import airframe as A
    from dsude_jax import tune

    for bad, match in (
        (dict(steps=0), r"^tuning\.steps: must be an integer >= 1, got 0$"),
        (dict(method="newton"), r"^tuning\.method: unknown 'newton'; choose hybrid, adam, cma or random$"),
        (dict(rms_weights=[1, 2]), r"^tuning\.rms_weights: must be 3 numbers >= 0"),
        (dict(adversarial_margin=1.5), r"^tuning\.adversarial_margin: allowed range \(0, 1\]"),
        (dict(adversarial_buffer=0.8), r"^tuning\.adversarial_buffer: must be below tuning\.adversarial_margin"),
        (dict(worst_sims=10), r"^tuning\.worst_sims: 0 or at least tuning\.worst_batch = 64"),
        (dict(stepz=3), r"^\[tuning\]: unknown key\(s\) \['stepz'\]"),
    ):
        with pytest.raises(dj.DSUDEInputError, match=match):
            tune.TuneConfig.preset("paper", **bad)
    c = tune.TuneConfig.preset("paper", scenario={"T": 8.0}, check_n=16)
    assert tune.TuneConfig.from_dict(c.to_dict()) == c and c.scenario == {"dt": 1e-3, "T": 8.0}
    assert c.replace(steps=5).tuning.steps == 5 and c.tuning.steps == 140
    with pytest.raises(dj.DSUDEInputError, match=r"^\[scenario\]: J change an airframe's nominal model"):
        tune.resolve(tune.TuneConfig.preset("paper", scenario={"J": [0.1, 0.1, 0.2]}), A.paper())
    jb = tune.resolve(tune.TuneConfig.preset("paper"), os.path.join(ROOT, "examples", "airframes", "heavy_slow.toml"))
    assert jb.cfg.tuning.switch_at == jb.airframe.switch_at and jb.cfg.tuning.horizon == jb.sc.rms_window[1]


def test_report_monte_carlo_check_counts_what_the_runs_say(monkeypatch):
    """The report's check: the fresh airframes (check_seed), each gain set at its own dt, the
    failure count and median RMS equal to evaluating those airframes directly. A reference that
    fails one of the first SETTLE_N airframes stops there (Table 3 here); the others and the
    tuned gains run them all."""
    from dsude_jax import montecarlo as mc
    from dsude_jax import tune
    from dsude_jax.tune import checks

    monkeypatch.setattr(checks, "SETTLE_N", 8)
    jb = tune.resolve(tune.TuneConfig.preset("paper", check_n=24, check_seed=7))
    pop = jb.pop
    named = {
        "Table 1": dj.DSUDEGains.table1(),
        "Table 3": dj.DSUDEGains.table3(),
        "tuned": dj.DSUDEGains.table1()._replace(k1=0.5),
    }
    rep = checks.mc_check(jb.cfg, jb, named, "dsude")
    sc = dj.paper_scenario(noise_period=5e-3)
    for name, g in named.items():
        n = rep[name]["n"]  # the airframes 0..n-1, in one batch as the check ran them
        draws, keys = U.sample_batch(pop, sc, 7, np.arange(n))
        dt = mc.resolve_dt(sc, mc.Config(name, g), pop)
        m = dj.evaluate(U.apply(sc.replace(dt=dt, max_delay_steps=mc.max_delay_steps(pop, sc, dt)), draws, keys), g)
        bad = (np.asarray(m.status) != dj.OK) | (np.degrees(np.asarray(m.peak)).max(1) > 20.0)
        assert n == (8 if name != "tuned" and bad[:8].any() else 24), name
        assert rep[name]["failures"] == int(bad.sum()), name
        ok = np.asarray(m.status) == dj.OK
        p50 = np.median(np.degrees(np.asarray(m.rms))[ok], 0)
        # Table 3's loop is barely stable (68 % of the population fails it): the float32 rounding
        # that differs between the runner's compiled program and this one moves its RMS by 1e-4
        rtol = 1e-3 if name == "Table 3" else 1e-6
        np.testing.assert_allclose(rep[name]["rms_p50"], p50, rtol=rtol, err_msg=name)
        lo, hi = rep[name]["wilson95"]
        assert lo <= bad.mean() <= hi
    assert rep["Table 3"]["n"] == 8 and rep["Table 1"]["n"] == rep["tuned"]["n"] == 24


def test_robust_loop_converges_after_clean_searches_in_a_row(monkeypatch):
    """The loop's control, with the search and the steps stubbed: a round whose search finds
    airframes above the aim holds them and tunes; a clean round searches again with the next
    seed; the loop ends after ``clean_searches`` clean rounds in a row, and the report says so."""
    from dsude_jax import tune
    from dsude_jax.tune import result, robust

    scores = iter([0.9, 0.2, 0.8, 0.3, 0.1, 0.5, 0.9])  # the worst airframe's closeness, round by round
    seeds = []

    class Found:
        def __init__(self, score):
            self.score = score

        def worst(self, n):
            p = {"J": [0.01, 0.02, 0.03], "td": [0.02]}
            return [dict(params=p, noise_key=[0, 1], peak_deg=[30 * self.score] * 3, score=self.score, failed=False)]

        def summary(self):
            return dict(simulations=dict(forward=16, gradient=0))

    class Problem:
        scenario = None

    def search(cfg, jb, g, controller, seed, sims, name, progress, should_stop):
        seeds.append(seed)
        return Problem(), Found(next(scores))

    tuned = dict(guarded=1, members=4, start=dict(scale=1.0, channel=None), loss_before=1.0, loss_after=0.5,
                 closeness_before=0.9, closeness_after=0.5)  # fmt: skip
    monkeypatch.setattr(robust, "worst_search", search)
    monkeypatch.setattr(robust._Loop, "hold", lambda self, scenario: None)
    monkeypatch.setattr(robust._Loop, "tune", lambda self, r, over, progress, stop: {**tuned, "added": over})
    cfg = tune.TuneConfig.preset("paper", adversarial_rounds=8, check_seed=3)
    assert cfg.tuning.clean_searches == 3 and cfg.tuning.aim == pytest.approx(0.65)
    g, rounds, added, stopped = robust.robust_rounds(cfg, None, None, "gains")
    assert [r["clean"] for r in rounds] == [0, 1, 0, 1, 2, 3] and seeds == [4, 5, 6, 7, 8, 9]
    assert [r["converged"] for r in rounds] == [False] * 5 + [True] and len(added) == 2 and not stopped
    record = robust.loop_record(cfg.tuning, rounds)
    lines = result._robust_lines(record, 20.0)
    assert "until 3 searches in a row find none" in lines[1]
    assert lines[3].endswith("within the aim, searched again with the next seed") and lines[-1].endswith("done")
    # the clean rounds after the last that tuned searched the gains that came out: the margin target counts them
    assert result.confirming(record, 3) == [(7, 0.3, 16), (8, 0.1, 16), (9, 0.5, 16)]
    assert result.confirming(dict(rounds=rounds[:3]), 3) == [] and result.confirming(None, 0) == []


def test_margin_target_counts_the_robust_loops_confirming_searches():
    """ "worst airframe found within the margin" is the report's search and the robust loop's last
    clean searches together (all of them on the tuned gains): met only if none of them found an
    airframe past the margin, and its numbers name every search and the simulations in all."""
    from dsude_jax.tune import result

    row = dict(rms=[0.1] * 3, overshoot=[1.0] * 3)
    search = dict(score=0.6, diverged=False, failed=False, peak_deg=[12.0, 3.0, 4.0], failures=[],
                  simulations=dict(forward=3072, gradient=1024),
                  stages=[dict(stage="corner screen", simulations=4096)])  # fmt: skip
    sims = dict(simulations=dict(forward=4096, gradient=0))
    clean = lambda r, c: dict(round=r, added=[], worst=dict(score=c), search=sims)  # noqa: E731
    tuned = dict(round=1, added=[{}], worst=dict(score=0.9), search=sims)
    rep = result.TuneResult(
        airframe="a", scenario="s", notes=[], rms_window=[14, 16], switch_at=8.0, td=0.04, J_nominal=[0.1] * 3,
        peak_after=5.0, check_seed=0, peak_limit_deg=20.0, margin=0.75, delay_factor=1.5, damping_min=0.3,
        baseline="Table 1", nominal_reference="Table 3", nominal={"Table 1": row, "Table 3": row, "tuned": row},
        worst={"tuned": search},
    )  # fmt: skip
    name = "worst airframe found within the margin (closeness <= 0.75, peak <= 15 deg)"
    for rounds, met, numbers in (
        (None, True, "closeness 0.600 (seed 0)"),
        ([tuned, clean(2, 0.5), clean(3, 0.62)], True,
         "closeness 0.600 (seed 0); the robust loop's confirming searches of these gains, seed 2: 0.500, 3: 0.620; "
         "3 searches, 12288 simulations"),
        ([clean(1, 0.8), tuned, clean(3, 0.5)], True, "seed 3: 0.500; 2 searches, 8192 simulations"),
        ([tuned, clean(2, 0.76)], False, "seed 2: 0.760; 2 searches"),
    ):  # fmt: skip
        rep.robust = None if rounds is None else dict(rounds=rounds)
        target = {t.name: t for t in rep.check_targets()}[name]
        assert target.met == met and numbers in target.numbers, target


def test_robust_round_start_tries_small_slowings_where_no_large_one_is_admissible():
    """``_round_start`` with a capped hinge, or a guard airframe past the limit (closeness 1): the
    least-loss admissible of the gains and their SLOWINGS; where none of those slowings passes
    the checks, of FINE_SLOWINGS (the same batch). Inside the limit, the gains themselves."""
    from dsude_jax.tune import robust

    g = dj.DSUDEGains.table1()

    class Tuner:
        guard = SimpleNamespace(margin=0.65, cap=1.0)

        def __init__(self, admissible):
            self.admissible, self.batches = admissible, []

        def stack(self, gs):
            return gs

        def score(self, gs, grad=False):
            self.batches.append(len(gs))
            # the loss falls with the slowing (k1 halves at 2x); admissible below a scale
            slow = np.array([np.max(g.per_channel().k1 / c.k1) for c in gs])
            ok = (slow <= self.admissible) | (len(gs) == 1)
            return 1.0 / slow, None, None, ok

    t = Tuner(admissible=1.3)
    start, move, own = robust._round_start(t, g, np.array([2.0]))
    assert move == (1.25, None) and t.batches == [1, 16] and own == 1.0
    t = Tuner(admissible=1.1)
    start, move, own = robust._round_start(t, g, np.array([2.0]))
    assert move == (1.09, None) and t.batches == [1, 16, 16] and len(robust.FINE_SLOWINGS) == 15
    np.testing.assert_allclose(start.k1, g.k1 / 1.09)
    for closeness, batches in ((1.2, [1, 16]), (0.99, [1])):
        t = Tuner(admissible=1.3)
        start, move, own = robust._round_start(t, g, np.array([0.5, closeness]))
        assert t.batches == batches and move == ((1.25, None) if closeness > 1 else (1.0, None))


def _cli(*args, cwd=None):
    return subprocess.run(
        [sys.executable, os.path.join(ROOT, "tuning", "tune.py"), *args],
        capture_output=True,
        text=True,
        timeout=600,
        cwd=cwd,
    )


@pytest.mark.parametrize(
    "args, match",
    [
        (["--set", "tuning.stepz=3"], r"\[tuning\]: unknown key\(s\) \['stepz'\]"),
        (["--set", "scenario.Ta=-1", "--steps", "1"], r"\[scenario\]: Ta: must be a finite number > 0"),
        (["--steps", "0"], r"tuning\.steps: must be an integer >= 1"),
        (["--set", "tuning.optimizer='newton'"], r"optimizer: unknown 'newton'"),
        (["--set", "nonsense"], r"expected section\.key=value"),
        (["--gains", __file__], r"test_tuning\.py: not a gains JSON"),
        (["--out", "/proc/no/such/dir"], r"--out /proc/no/such/dir: cannot write there"),
        (["--set", "tuning.method='newton'"], r"tuning\.method: unknown 'newton'"),
    ],
)
def test_bad_config_is_one_line_and_exit_2(args, match, tmp_path, run_main):
    """In this process (the command's main): the error is caught before anything compiles."""
    from dsude_jax.cli import tune as cli

    out = [] if "--out" in args else ["--out", str(tmp_path / "run")]
    rc, lines = run_main(cli.main, [*args, *out, "--no-progress"])
    assert rc == 2 and len(lines) == 1 and __import__("re").search(match, lines[0]), lines


def test_bad_config_exits_2_as_a_command(tmp_path):
    res = _cli("--steps", "0", "--out", str(tmp_path / "run"), "--no-progress")
    assert res.returncode == 2, res.stderr
    assert res.stderr.strip() == "tune.py: tuning.steps: must be an integer >= 1, got 0"


SHORT_TOML = (
    "[scenario]\nT = 3.0\nrms_window = [2.0, 3.0]\npeak_after = 1.0\ndt = 5e-3\n"
    "[tuning]\nsteps = 3\nsample_steps = 2\npopsize = 4\nstarts = 2\npopulation = 3\nswitch_at = 1.5\n"
    "check_n = 16\nworst_sims = 32\nworst_batch = 8\nworst_starts = 2\n"
    "falsify_sims = 16\nadversarial_rounds = 2\nadversarial_members = 2\nadversarial_steps = 2\n"
    "adversarial_margin = 0.1\nadversarial_buffer = 0.05\nadversarial_sample_steps = 1\n"
)


@pytest.mark.slow
def test_the_job_as_a_library_call_writes_nothing_without_a_folder(tmp_path, monkeypatch):
    """``dsude_jax.tune.run`` with out=None and a stop that answers at once: the setup's references,
    no tuning step, no checks; the result says it was interrupted, holds the report's rows and
    targets, and serializes to report.json's plain data; nothing is written anywhere."""
    import tomllib

    from dsude_jax import tune

    monkeypatch.chdir(tmp_path)
    c = tomllib.loads(SHORT_TOML)
    cfg = tune.TuneConfig.preset("paper", scenario=c["scenario"], **c["tuning"])
    events = []
    rep = tune.run(cfg, out=None, progress=events.append, stop=lambda: True)
    assert rep.interrupted and rep.mc is None and rep.worst is None and "skipped" in rep.mc_note
    assert set(rep.nominal) == {"Table 1", "Table 3", "tuned"} and rep.targets and rep.written == []
    assert isinstance(rep.gains, dj.DSUDEGains) and st.conditions_55(rep.gains).holds.all()
    data = rep.to_json()
    assert json.loads(json.dumps(data)) == data and "gains" not in data and data["targets"][0][0] == rep.targets[0].name
    assert "targets for the tuned gains" in rep.format() and rep.verified["targets"]
    assert [e.phase for e in events] == ["tuning (hybrid)"] and events[0].done == 0
    assert list(tmp_path.iterdir()) == []


@pytest.mark.slow
def test_ctrl_c_then_resume_on_an_own_airframe_with_baseline_gains(tmp_path, capsys):
    """The main job end to end on a small problem, on an airframe file with [airframe] alone and
    baseline gains (--airframe, --gains), in this process (the command's main, a real SIGINT; the
    notebook test runs tune.py as a command). Ctrl-C stops it after the step in progress (exit
    130, gains written, no Monte Carlo check); --resume finishes it and writes the run folder.
    The report is the simulator's about the file's airframe; the targets compare with the
    baseline; the Monte Carlo check (Table 3 left out, not its airframe) drew 16 airframes
    around the file's nominal model (its J +- 20 %, Ta x [0.6, 1.4])."""
    import re

    from dsude_jax import airframe as A
    from dsude_jax.cli import tune as cli

    af = tmp_path / "mine.toml"
    af.write_text("[airframe]\nJ = [0.2, 0.17, 0.23]\nTa = 0.08\ntd = 0.03\ntau_d = [0.02, 0.0, 0.0]\n")
    gains = tmp_path / "flown.json"
    dj.DSUDEGains.table1()._replace(k1=2.0, k2=4.0).save(gains)
    cfg = tmp_path / "c.toml"
    cfg.write_text(SHORT_TOML.replace("steps = 3\n", "steps = 100000\n"))
    out = tmp_path / "run"
    args = ["--config", str(cfg), "--airframe", str(af), "--gains", str(gains), "--out", str(out)]
    with ctrl_c_when(out / "history.csv"):
        rc = cli.main(args)
    stdout, err = capsys.readouterr()
    assert rc == 130, err[-2000:]
    assert "interrupted" in err and "Monte Carlo check: skipped" in stdout
    assert re.search(r"tuning \(hybrid\):.*step", err)  # the progress bar
    assert st.conditions_55(dj.DSUDEGains.load(out / "gains.json")).holds.all()
    steps_done = len((out / "history.csv").read_text().strip().splitlines()) - 1
    cfg.write_text(cfg.read_text().replace("steps = 100000", f"steps = {steps_done + 2}"))
    # resumed, and stopped again once the robust loop's first round is written
    with ctrl_c_when(out / "robust.json"):
        rc = cli.main([*args, "--no-progress", "--resume"])
    assert rc == 130, capsys.readouterr().err[-3000:]
    first = json.loads((out / "robust.json").read_text())
    assert len(first["rounds"]) == 1 and "robust round in progress is dropped" in capsys.readouterr().err
    rc = cli.main([*args, "--no-progress", "--resume"])
    assert rc == 0, capsys.readouterr().err[-3000:]
    assert len((out / "history.csv").read_text().strip().splitlines()) - 1 == steps_done + 2
    for f in ("gains.json", "report.txt", "report.json", "loss.png", "response.png", "margins.png"):
        assert (out / f).exists(), f
    g = dj.DSUDEGains.load(out / "gains.json")
    assert np.shape(g.k1) == (3,) and st.conditions_55(g).holds.all()
    rep = json.loads((out / "report.json").read_text())
    assert rep["airframe"].startswith("airframe: mine (") and "J = (0.2, 0.17, 0.23)" in rep["airframe"]
    assert set(rep["nominal"]) >= {"Table 1", "baseline", "tuned"} and "Table 3" not in rep["mc"]
    assert rep["baseline"] in ("baseline", "slowed baseline") and rep["nominal_reference"] == rep["baseline"]
    assert rep["mc"]["tuned"]["n"] == 16
    sc = A.load(af).scenario.replace(T=3.0, rms_window=(2.0, 3.0), peak_after=1.5, dt=5e-3, dt_check="off")
    for name, gs in (("tuned", g), ("baseline", dj.DSUDEGains.load(gains))):
        m = dj.evaluate(sc, gs)
        np.testing.assert_allclose(rep["nominal"][name]["rms"], np.degrees(np.asarray(m.rms)), rtol=1e-5)
    A0, A1, td = st.hover_loop(sc, dj.DSUDEGains.table1())
    np.testing.assert_allclose(rep["linear"]["Table 1"]["slowest"], st.rightmost_root(A0, A1, td).max(), rtol=1e-6)
    d = rep["delay"]["Table 1"]  # the largest grid td with every grid td up to it converged
    bad = [td for td, v in zip(d["td"], d["verdict"]) if v != dj.OK]
    assert d["delay_margin_sim"] == (round(bad[0] - 0.005, 9) if bad else d["td"][-1])
    with np.load(out / "mc_check" / "results.npz") as r:
        J, Ta = r["param/J"], r["param/Ta"]
    ratio = J / np.array([0.2, 0.17, 0.23])
    assert 0.8 <= ratio.min() and ratio.max() <= 1.2 and 0.048 <= Ta.min() and Ta.max() <= 0.112
    assert set(rep["lyapunov"]) == set(rep["nominal"]) and rep["lyapunov"]["Table 1"] < 0
    w = rep["worst"]["tuned"]  # the combined search's row: 8 corners, 16 CMA-ES, 1 gradient round of 2 x (1 + 3)
    assert set(rep["worst"]) == set(rep["mc"]) and w["simulations"] == {"forward": 30, "gradient": 2}
    assert [s["simulations"] for s in w["stages"]] == [8, 16, 8]
    assert w["failed"] == (max(w["peak_deg"]) > 20.0) and 0.8 <= w["params"]["J"][0] / 0.2 <= 1.2
    _replays(cfg, af, rep, g, dj.DSUDEGains.load(gains), first)
    text = (out / "report.txt").read_text()
    assert "Monte Carlo check: 16 fresh airframes" in text and "targets for the tuned gains" in text
    assert "airframe: mine" in text and "worst airframe found" in text and "robust loop" in text
    assert "no failure found by the worst-case search: combined search, 32 simulations" in text
    phases = [r["phase"] for r in rep["profile"]]  # this (resumed) process's phases, in order
    assert phases[:3] == ["setup: references, tuner", "tuning", "robust loop"] and phases[-1] == "plots"
    assert {"Monte Carlo check", "worst-case search"} <= set(phases)
    assert all(r["wall_s"] >= 0 and r["compile_s"] >= 0 for r in rep["profile"]) and "time by phase" in text
    assert next(r["wall_s"] for r in rep["profile"] if r["phase"] == "Monte Carlo check") > 0
    verified = json.loads((out / "gains.json").read_text())["verified"]
    assert verified["monte_carlo"]["airframes"] == 16 and verified["worst_case"]["worst"]["params"] == w["params"]


def _replays(cfg, af, rep, tuned, baseline, first):
    """What the job reports replays: every worst-case row's airframe and the failures it keeps,
    simulated again by themselves with their gains, reach the reported peaks; the robust loop's
    adversarial airframes (its file's, one round kept across the Ctrl-C) give the report's row."""
    from dsude_jax import tune
    from dsude_jax.cli.common import merge_config
    from dsude_jax.studies import worst as W
    from dsude_jax.tune.problem import mc_scenario

    c = tune.TuneConfig.from_dict(merge_config(tune.PRESETS["paper"], str(cfg), [], ""))
    jb = tune.resolve(c, str(af))
    robust = json.loads((cfg.parent / "run" / "robust.json").read_text())
    assert robust["rounds"][0] == first["rounds"][0] and len(robust["rounds"]) == 2
    assert robust["added"][: len(first["added"])] == first["added"] and rep["robust"]["rounds"] == robust["rounds"]
    gains = {"tuned": tuned, "baseline": baseline, "Table 1": dj.DSUDEGains.table1()}
    for name, row in rep["worst"].items():
        if name not in gains:  # a slowed baseline: the report's own design
            continue
        p = W.Problem(mc_scenario(jb), gains[name], jb.pop, "dsude", "peak", 20.0, name)
        records = [row, *row["failures"]]
        peak, status = p.replay(records)
        diverged = np.array([a["diverged"] for a in records])
        np.testing.assert_array_equal(status != dj.OK, diverged, err_msg=name)
        reported = np.array([a["peak_deg"] for a in records if not a["diverged"]], np.float64).reshape(-1, 3)
        np.testing.assert_allclose(peak[~diverged], reported, rtol=2e-5, atol=2e-5, err_msg=name)
    p = W.Problem(mc_scenario(jb), tuned, jb.pop, "dsude", "peak", 20.0, "tuned")
    peak, _ = p.replay(robust["added"])
    assert rep["adversarial_check"]["n"] == len(robust["added"]) >= 1
    np.testing.assert_allclose(rep["adversarial_check"]["worst_peak_deg"], peak.max(), rtol=1e-6)
