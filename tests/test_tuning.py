"""Tuning: the (55) parameterization, the loss gradient, descent, resume, and the CLI's errors."""

import json
import os
import subprocess
import sys

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import dsude_jax as dj
from dsude_jax import stability as st
from dsude_jax import tuning as tu

SMALL = dict(T=3.0, rms_window=(2.0, 3.0), peak_after=1.0, reference=dj.PaperReference(psi_switch=1.5))
ROOT = os.path.join(os.path.dirname(__file__), "..")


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


def test_loss_gradient_matches_central_differences():
    sc = dj.paper_scenario(dtype="float64", **SMALL)
    c = tu.Constraint55()
    loss = tu.make_loss(sc, tu.LossWeights(peak=0.1, effort=0.01))
    z0 = c.params(dj.DSUDEGains.table1())
    z0 = dj.DSUDEGains(*(jnp.asarray(v[None]) for v in z0))
    f = lambda z: jnp.sum(loss(c.gains(z))[0])  # noqa: E731
    grad = np.concatenate([np.ravel(x) for x in jax.grad(f)(z0)])
    fd = []
    for i in range(8):
        for ch in range(3):
            e = np.zeros((1, 3))
            e[0, ch] = 1e-5
            up = z0._replace(**{z0._fields[i]: z0[i] + e})
            dn = z0._replace(**{z0._fields[i]: z0[i] - e})
            fd.append((float(f(up)) - float(f(dn))) / 2e-5)
    np.testing.assert_allclose(grad, fd, rtol=1e-4, atol=1e-6)


def test_failed_sample_gives_finite_loss_and_gradient():
    sc = dj.paper_scenario(dtype="float64", **SMALL).replace(td=np.array([[0.04], [0.3]]))
    c = tu.Constraint55()
    loss = tu.make_loss(sc)
    z = c.params(dj.DSUDEGains.table1())
    z = dj.DSUDEGains(*(jnp.asarray(np.stack([v, v])) for v in z))
    per, m = loss(c.gains(z))
    assert int(m.status[1]) != dj.OK and float(per[1]) == tu.LossWeights().fail
    g = jax.grad(lambda z: jnp.sum(loss(c.gains(z))[0]))(z)
    assert all(np.all(np.isfinite(np.asarray(x))) for x in g)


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
    assert np.all(st.spectral_abscissa(g, 0.05, 0.04) < 0)


@pytest.mark.parametrize("controller", ["pid", "bsude"])
def test_other_controllers_tune_through_the_same_machinery(controller):
    """PID in log-gains (u_max = inf held fixed), back-stepping UDE in the (55) map; both descend."""
    from dsude_jax.controllers import PIDGains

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
    tn = _tuner()
    starts = [dj.DSUDEGains.table1(), dj.DSUDEGains.table1()._replace(Tf2=0.3)]
    s = tn.init(starts)
    for _ in range(4):
        s, _ = tn.step(s)
    straight = s
    s = tn.init(starts)
    for _ in range(2):
        s, _ = tn.step(s)
    tu.save_state(str(tmp_path / "ck.npz"), s)
    s = tu.load_state(str(tmp_path / "ck.npz"), tn.init(starts))
    assert s.step == 2
    for _ in range(2):
        s, _ = tn.step(s)
    for a, b in zip(jax.tree_util.tree_leaves(straight), jax.tree_util.tree_leaves(s)):
        np.testing.assert_array_equal(np.asarray(a), np.asarray(b))


def test_one_simulation_per_step_gives_the_two_simulation_iterates():
    """Tuner.step takes the candidate's loss from the value_and_grad it keeps for the next
    step; the old step (cache=False) evaluated the candidate by a separate forward and the
    gradient at z afresh. Same iterates, a rejected candidate included (its start keeps the
    gradient at its old z)."""
    starts = [dj.DSUDEGains.table1(), dj.DSUDEGains.table1()._replace(Tf2=0.3)]
    runs = {}
    for cache in (True, False):
        tn = _tuner()
        verdict, calls = tn._linear_verdict, []

        def reject_second_start_once(lin, n, verdict=verdict, calls=calls):
            calls.append(1)
            ok = verdict(lin, n)
            return ok & (np.arange(len(ok)) != 1) if len(calls) == 2 else ok

        tn._linear_verdict = reject_second_start_once
        s, trail = tn.init(starts), []
        for _ in range(4):
            s, info = tn.step(s, cache=cache)
            trail.append((s.z, info["accepted"], info["loss"]))
        runs[cache] = trail
    assert not runs[True][1][1][1] and runs[True][2][1][1]  # step 2 rejected start 1, step 3 did not
    for (z_a, ok_a, loss_a), (z_b, ok_b, loss_b) in zip(runs[True], runs[False]):
        np.testing.assert_array_equal(ok_a, ok_b)
        for a, b in zip(z_a, z_b):
            np.testing.assert_array_equal(np.asarray(a), np.asarray(b))
        # the loss from the gradient's forward pass and from a forward alone: float32 regrouping
        np.testing.assert_allclose(loss_a, loss_b, rtol=1e-5)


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
        (["--set", "scenario.Ta=-1", "--steps", "1"], r"Scenario\.Ta: allowed range \(0, inf\)"),
        (["--steps", "0"], r"tuning\.steps: must be an integer >= 1"),
        (["--set", "tuning.optimizer='newton'"], r"optimizer: unknown 'newton'"),
        (["--set", "nonsense"], r"expected section\.key=value"),
    ],
)
def test_bad_config_exits_2_with_one_line(args, match, tmp_path):
    res = _cli(*args, "--out", str(tmp_path / "run"), "--no-progress")
    assert res.returncode == 2, res.stderr[-2000:]
    lines = [line for line in res.stderr.strip().splitlines() if line.strip()]
    assert len(lines) == 1 and __import__("re").search(match, lines[0]), res.stderr


def test_cli_short_run_writes_its_outputs(tmp_path):
    cfg = tmp_path / "c.toml"
    cfg.write_text(
        "[scenario]\nT = 3.0\nrms_window = [2.0, 3.0]\npeak_after = 1.0\ndt = 5e-3\n[tuning]\nsteps = 3\nstarts = 2\n"
    )
    out = tmp_path / "run"
    res = _cli("--config", str(cfg), "--out", str(out), "--no-progress")
    assert res.returncode == 0, res.stderr[-3000:]
    for f in ("gains.json", "history.csv", "report.txt", "loss.png", "errors.png", "checkpoint.npz"):
        assert (out / f).exists(), f
    g = dj.DSUDEGains.load(out / "gains.json")
    assert np.shape(g.k1) == (3,) and st.conditions_55(g).holds.all()
    assert len((out / "history.csv").read_text().strip().splitlines()) == 1 + 3
    assert "tuned" in (out / "report.txt").read_text()
    json.loads((out / "gains.json").read_text())


def test_robust_loss_is_mean_or_cvar_over_the_population():
    sc = dj.paper_scenario(**SMALL)
    K = 6
    pop = tu.population(sc, K, seed=1)
    assert pop.J.shape == (K, 3) and np.all(np.isin(np.round(pop.td / sc.dt), np.arange(6, 11)))
    g = dj.DSUDEGains(*(jnp.asarray(np.stack([np.broadcast_to(v, 3)] * 2)) for v in dj.DSUDEGains.table1()))
    g = g._replace(k1=g.k1.at[1].set(3.0))
    mean_loss, worst = tu.make_loss(pop, robust=True)(g)
    cvar_loss, _ = tu.make_loss(pop, robust=True, risk="cvar", cvar_alpha=0.5)(g)
    assert worst.rms.shape == (2, 3)

    def airframe(k):  # the k-th member of the population as a scenario of its own
        return pop.replace(J=pop.J[k], Ta=pop.Ta[k], td=pop.td[k], tau_d=pop.tau_d._replace(const=pop.tau_d.const[k]))

    for i in range(2):
        gi = dj.DSUDEGains(*(v[i : i + 1] for v in g))
        each = np.array([float(tu.make_loss(airframe(k))(gi)[0][0]) for k in range(K)])
        np.testing.assert_allclose(float(mean_loss[i]), each.mean(), rtol=1e-5)
        np.testing.assert_allclose(float(cvar_loss[i]), np.sort(each)[-3:].mean(), rtol=1e-5)


def test_ctrl_c_stops_cleanly_and_keeps_the_best(tmp_path):
    import signal
    import time

    cfg = tmp_path / "c.toml"
    cfg.write_text(
        "[scenario]\nT = 3.0\nrms_window = [2.0, 3.0]\npeak_after = 1.0\ndt = 5e-3\n"
        "[tuning]\nsteps = 100000\nstarts = 2\n"
    )
    out = tmp_path / "run"
    proc = subprocess.Popen(
        [
            sys.executable,
            os.path.join(ROOT, "tuning", "tune.py"),
            "--config",
            str(cfg),
            "--out",
            str(out),
            "--no-progress",
        ],
        stdout=subprocess.PIPE,
        stderr=subprocess.PIPE,
        text=True,
    )
    deadline = time.time() + 240
    while not (out / "history.csv").exists() and time.time() < deadline and proc.poll() is None:
        time.sleep(0.5)
    assert (out / "history.csv").exists(), proc.communicate()[1][-2000:]
    proc.send_signal(signal.SIGINT)
    _, err = proc.communicate(timeout=240)
    assert proc.returncode == 130, err[-2000:]
    assert "interrupted" in err
    g = dj.DSUDEGains.load(out / "gains.json")
    assert st.conditions_55(g).holds.all()
    # and the run resumes from its checkpoint
    steps_done = len((out / "history.csv").read_text().strip().splitlines()) - 1
    cfg.write_text(cfg.read_text().replace("steps = 100000", f"steps = {steps_done + 2}"))
    res = _cli("--config", str(cfg), "--out", str(out), "--no-progress", "--resume")
    assert res.returncode == 0, res.stderr[-2000:]
    assert len((out / "history.csv").read_text().strip().splitlines()) - 1 == steps_done + 2
