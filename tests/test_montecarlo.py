"""Monte Carlo: samplers, reproducibility under chunking and resume (devices: test_sharding), statistics, CLI."""

import json
import math
import os
import subprocess
import sys

import numpy as np
import pytest
from conftest import ctrl_c_when

import dsude_jax as dj
from dsude_jax import montecarlo as mc
from dsude_jax import uncertainty as U
from dsude_jax.cli import montecarlo_report as mc_report

ROOT = os.path.join(os.path.dirname(__file__), "..")
SHORT = dict(T=2.0, rms_window=(1.0, 2.0), peak_after=1.0, noise_period=5e-3)
CONFIGS = [mc.Config("table1", dj.DSUDEGains.table1()), mc.Config("rdsude", dj.DSUDEGains.table1(), "rdsude")]


def test_samplers_respect_their_ranges_and_seeds():
    sc = dj.paper_scenario()
    pop = U.default_population()
    d, key = U.sample_batch(pop, sc, seed=3, index=np.arange(4000))
    J = np.asarray(sc.J)
    assert np.all((d["J"] >= 0.8 * J - 1e-7) & (d["J"] <= 1.2 * J + 1e-7))
    assert np.all((d["Ta"] >= 0.03) & (d["Ta"] <= 0.07)) and np.all(d["Ta"] == d["Ta"][:, :1])
    steps = d["td"] / 0.005
    np.testing.assert_allclose(steps, np.round(steps), atol=1e-9)
    assert set(np.unique(np.round(d["td"][:, 0], 6))) == {round(0.02 + 0.005 * k, 6) for k in range(9)}
    assert np.all(np.abs(d["tau_d.const"]) <= 0.1) and np.all(np.abs(d["d_a"]) <= 0.02)
    assert np.all((d["tau_d.freq"] >= 0.1 - 1e-6) & (d["tau_d.freq"] <= 2.0 + 1e-6))
    assert np.all(np.abs(d["Theta0"]) <= 5 * dj.DEG + 1e-9) and np.all((d["u_limit"] >= 2) & (d["u_limit"] <= 4))
    assert abs(np.mean(d["J"] / J) - 1) < 0.01  # uniform around nominal
    # Same seed and index, same draw; another seed, another draw; index i is the same sample in any batch.
    d2, key2 = U.sample_batch(pop, sc, seed=3, index=np.arange(10, 20))
    np.testing.assert_array_equal(d2["J"], d["J"][10:20])
    np.testing.assert_array_equal(key2, key[10:20])
    # sample_batch pads the batch to a few sizes (one compiled sampler for many): the same
    # values as the sampler's program at exactly this batch
    exact, key_exact = U._draw(pop, U._hashable(sc), U.sample_keys(3, np.arange(10, 20)))
    for field, v in exact.items():
        v = np.asarray(v, np.float64)
        np.testing.assert_array_equal(d2[field], np.round(v, 9) if field == "td" else v, err_msg=field)
    np.testing.assert_array_equal(key2, np.asarray(key_exact))
    d3, _ = U.sample_batch(pop, sc, seed=4, index=np.arange(10))
    assert not np.any(d3["J"] == d["J"][:10])
    # Dropping or reordering components does not change what the others draw.
    smaller = U.Population(tuple(c for c in pop.components if not isinstance(c, U.ActuatorLag))[::-1])
    d4, _ = U.sample_batch(smaller, sc, seed=3, index=np.arange(10))
    assert "Ta" not in d4
    for field in ("J", "td", "Theta0", "u_limit", "rate_limit", "tau_d.const"):
        np.testing.assert_array_equal(d4[field], d[field][:10], err_msg=field)


def test_batched_nominal_scenario_is_refused():
    with pytest.raises(dj.DSUDEInputError, match="must be one airframe"):
        mc.run(dj.paper_scenario(Ta=np.array([[0.05], [0.06]]), **SHORT), CONFIGS[:1], U.default_population(), 4)


@pytest.mark.parametrize(
    "pop, match",
    [
        (U.Population((U.Inertia(spread=1.5),)), r"population\.Inertia\.spread"),
        (U.Population((U.ActuatorLag(low=0.08, high=0.05),)), r"population\.ActuatorLag"),
        (U.Population((U.DeadTime(low=0.021),)), r"population\.DeadTime\.low: must be a multiple"),
        (U.Population((U.Inertia(), U.Inertia())), r"Inertia and Inertia both sample J"),
        (U.Population((U.DeadTime(step=0.0025),)), r"population\.DeadTime\.step = 0.0025 s must be a multiple"),
    ],
)
def test_bad_population_is_refused(pop, match):
    with pytest.raises(dj.DSUDEInputError, match=match):
        mc.run(dj.paper_scenario(**SHORT), [CONFIGS[0]._replace(dt=5e-3)], pop, 4)


def test_dt_follows_the_gains_and_the_td_grid():
    sc, pop = dj.paper_scenario(noise_period=5e-3), U.default_population()
    assert mc.resolve_dt(sc, CONFIGS[0], pop) == 5e-3
    # Table 3 needs <= 0.8 ms; 0.5 ms is the largest nice step that also divides 5 ms.
    assert mc.resolve_dt(sc, mc.Config("t3", dj.DSUDEGains.table3()), pop) == 5e-4
    fine = U.Population((U.DeadTime(step=0.0025),))
    assert mc.resolve_dt(dj.paper_scenario(), CONFIGS[0], fine) == 2.5e-3


def test_chunking_does_not_change_results():
    sc, pop = dj.paper_scenario(**SHORT), U.default_population()
    # one configuration: chunking is the same for each
    whole = mc.run(sc, CONFIGS[:1], pop, 40, seed=1, chunk=40)
    seen = []
    # At most 16 per chunk: three chunks, balanced to 14 + 14 + 12 (the last padded to 14).
    pieces = mc.run(sc, CONFIGS[:1], pop, 40, seed=1, chunk=16, progress=lambda done, res: seen.append(done))
    assert bool(pieces["complete"]) and seen == [14, 28, 40]
    for k in whole:
        np.testing.assert_allclose(pieces[k], whole[k], rtol=1e-5, err_msg=k)
    assert pieces["index"].tolist() == list(range(40))


def test_accuracy_note_only_with_limits_and_no_step_check():
    pop = U.default_population()
    note = mc.accuracy_note(pop, 0)
    assert "TorqueLimit and RateLimit" in note and "--step-check" in note
    assert mc.accuracy_note(pop, 16) is None
    smooth = U.Population(tuple(c for c in pop.components if type(c).__name__ not in mc.KINKED))
    assert mc.accuracy_note(smooth, 0) is None
    assert "RateLimit put" in mc.accuracy_note(U.Population((U.Inertia(), U.RateLimit())), 0)


def test_step_check_compares_dt_with_half_dt():
    sc = dj.paper_scenario(**SHORT)
    smooth = U.Population(tuple(c for c in U.default_population().components
                                if type(c).__name__ not in ("TorqueLimit", "RateLimit")))  # fmt: skip
    check = mc.step_check(sc, CONFIGS, smooth, 6, seed=3)
    assert set(check) == {"table1", "rdsude"}
    json.dumps(check, allow_nan=False)
    for name, e in check.items():
        assert e["dt"] == mc.resolve_dt(sc, CONFIGS[0], smooth) and e["n_compared"] == 6 and e["status_changed"] == 0
        # Without kinks RK4 at 5 ms is well inside the 0.5% bar (benchmarks/mc_accuracy.py: 1.4e-3 on peaks).
        assert 0 <= e["rms"]["max"] < 5e-3 and 0 <= e["peak"]["max"] < 5e-3, (name, e)
        assert e["peak"]["share_over_0.5%"] == 0.0
    assert "rdsude" in mc_report.format_step_check(check)
    with pytest.raises(dj.DSUDEInputError, match="step_check: n must be"):
        mc.step_check(sc, CONFIGS, smooth, 0)


def test_resumed_run_equals_uninterrupted(tmp_path):
    sc, pop = dj.paper_scenario(**SHORT), U.default_population()
    full = mc.run(sc, CONFIGS, pop, 30, seed=2, chunk=10, out=str(tmp_path / "a"))
    calls = []
    part = mc.run(
        sc,
        CONFIGS,
        pop,
        30,
        seed=2,
        chunk=10,
        out=str(tmp_path / "b"),
        should_stop=lambda: calls.append(1) or len(calls) > 1,
    )
    assert not bool(part["complete"]) and len(part["index"]) == 10
    with pytest.raises(dj.DSUDEInputError, match="already holds a run"):
        mc.run(sc, CONFIGS, pop, 30, seed=2, chunk=10, out=str(tmp_path / "b"))
    with pytest.raises(dj.DSUDEInputError, match="different seed"):
        mc.run(sc, CONFIGS, pop, 30, seed=5, chunk=10, out=str(tmp_path / "b"), resume=True)
    resumed = mc.run(sc, CONFIGS, pop, 30, seed=2, chunk=10, out=str(tmp_path / "b"), resume=True)
    assert bool(resumed["complete"])
    for k in full:
        np.testing.assert_array_equal(resumed[k], full[k], err_msg=k)
    on_disk = mc.load_results(str(tmp_path / "b"))
    np.testing.assert_array_equal(on_disk["table1/rms"], full["table1/rms"])


def test_destabilizing_samples_are_failures_not_nans():
    """Dead times of 150-250 ms (Table 1's critical td is ~0.1 s) make most runs tip over."""
    sc = dj.paper_scenario(T=6.0, rms_window=(4.0, 6.0), peak_after=2.0)
    pop = U.Population((U.DeadTime(low=0.0, high=0.25, step=0.05), U.Inertia()))
    res = mc.run(sc, CONFIGS[:1], pop, 48, seed=0, chunk=48)
    s = mc.summarize(res)
    c = s["configs"]["table1"]
    td = res["param/td"][:, 0]
    bad = res["table1/status"] != dj.OK
    assert bad[td >= 0.15].all() and not bad[td <= 0.05].any()
    assert c["failures"] == int(bad.sum()) and 0 < c["failure_rate"] < 1
    assert c["worst"][0]["status"] != "ok" and c["worst"][0]["params"]["td"] >= 0.15
    rows = c["sensitivity"]["td"]["bins"]
    assert rows[-1]["rate"] == 1.0 and rows[0]["rate"] == 0.0
    text = json.dumps(s, allow_nan=False)  # raises on NaN or inf anywhere
    assert "NaN" not in text
    assert np.all(np.isfinite(c["metrics"]["rms_deg"]["p99"]))


def test_wilson_interval_on_known_counts():
    # Textbook values (Wilson 1927 / Agresti & Coull 1998), z = 1.96.
    np.testing.assert_allclose(mc.wilson(0, 10), (0.0, 0.2775), atol=1e-4)
    np.testing.assert_allclose(mc.wilson(5, 10), (0.2366, 0.7634), atol=1e-4)
    np.testing.assert_allclose(mc.wilson(10, 10), (0.7225, 1.0), atol=1e-4)
    # 1/1000 by hand: center (0.001 + 1.92e-3) / 1.00384 = 2.910e-3, half-width 2.733e-3.
    lo, hi = mc.wilson(1, 1000)
    assert math.isclose(lo, 1.765e-4, rel_tol=2e-3) and math.isclose(hi, 5.643e-3, rel_tol=1e-3)


def _cli(*args, **kw):
    return subprocess.run(
        [sys.executable, os.path.join(ROOT, "tuning", "montecarlo.py"), *args],
        capture_output=True,
        text=True,
        timeout=600,
        **kw,
    )


SHORT_SET = ["--set", "scenario.T=2.0", "--set", "scenario.rms_window=[1.0, 2.0]", "--set", "scenario.peak_after=1.0"]


@pytest.mark.parametrize(
    "args, match",
    [
        (["--n", "0"], "run.n: must be an integer >= 1"),
        (["--set", "population.Wobble=false"], "unknown sampler 'Wobble'"),
        (["--set", "population.Inertia.spread=2.0"], r"population\.Inertia\.spread"),
        (["--configs", "table1,lqr"], "run.configs: unknown 'lqr'"),
        (["--configs", "tuned"], "needs --gains FILE"),
        (["--set", "run.colour=1"], r"\[run\]: unknown key"),
        (["--set", "scenario.Ta=-1"], r"\[scenario\]: Ta: must be a finite number > 0"),
    ],
)
def test_cli_bad_config_is_one_line_and_exit_2(tmp_path, args, match, run_main):
    """In this process (the command's main): the error is caught before anything compiles."""
    from dsude_jax.cli import montecarlo as cli

    rc, lines = run_main(cli.main, [*args, "--out", str(tmp_path / "x"), "--no-progress"])
    assert rc == 2 and len(lines) == 1 and __import__("re").search(match, lines[0]), lines


def test_cli_bad_config_exits_2_as_a_command(tmp_path):
    res = _cli("--n", "0", "--out", str(tmp_path / "x"), "--no-progress")
    assert res.returncode == 2, res.stderr
    assert res.stderr.strip() == "montecarlo.py: run.n: must be an integer >= 1, got 0"


@pytest.mark.slow
def test_cli_ctrl_c_keeps_chunks_resumes_and_writes_its_outputs(tmp_path, capsys):
    """The command's main in this process (a real SIGINT; the notebook tests run montecarlo.py
    as a command): Ctrl-C keeps the finished chunks (exit 130), --resume completes the run,
    which then writes the step-size check, the summary and the plots for table1 and the
    gains file's configuration."""
    from dsude_jax.cli import montecarlo as cli

    gains = tmp_path / "g.json"
    dj.DSUDEGains.table1()._replace(k1=2.5).save(gains)
    out = tmp_path / "run"
    args = ["--n", "1280", "--chunk", "32", "--configs", "table1", "--gains", str(gains), *SHORT_SET,
            "--step-check", "4", "--out", str(out), "--no-progress"]  # fmt: skip

    with ctrl_c_when(out / "chunks" / "000001.npz"):  # after the second chunk
        rc = cli.main(args)
    err = capsys.readouterr().err
    assert rc == 130, err[-2000:]
    assert "interrupted" in err
    s = json.loads((out / "summary.json").read_text())
    assert not s["complete"] and 0 < s["n"] < 1280 and s["n"] % 32 == 0
    n_done = len(list((out / "chunks").glob("*.npz")))
    assert n_done == s["n"] // 32
    rc = cli.main([*args, "--resume"])
    stdout, err = capsys.readouterr()
    assert rc == 0, err[-2000:]
    s = json.loads((out / "summary.json").read_text())
    assert s["complete"] and s["n"] == 1280 and len(list((out / "chunks").glob("*.npz"))) == 40 > n_done
    assert set(s["configs"]) == {"table1", "tuned"}
    assert set(s["step_check"]) == {"table1", "tuned"} and s["step_check"]["table1"]["n_compared"] == 4
    assert "step-size check" in stdout and "step-size check" in (out / "summary.txt").read_text()
    for name in s["configs"]:
        assert s["configs"][name]["metrics"]["rms_deg"]["p95"][1] > 0
    for f in ("results.npz", "summary.txt", "cdf.png", "failure_vs_param.png", "worst_cases.png"):
        assert (out / f).exists(), f
    assert "table1" in stdout and "tuned" in stdout
