"""Worst-case search: the support box, the objective and its gradient, the searches, the command."""

import json

import jax
import numpy as np
import pytest

import dsude_jax as dj
from dsude_jax import uncertainty as U
from dsude_jax.studies import worst as W

SHORT = dict(T=2.0, rms_window=(1.0, 2.0), peak_after=1.0, noise_period=5e-3)
SHORT_SET = ["--set", "scenario.T=2.0", "--set", "scenario.rms_window=[1.0, 2.0]", "--set", "scenario.peak_after=1.0"]


def test_support_holds_every_draw_and_maps_it_back():
    """Every field the default population draws is a box coordinate or fixed; a draw's point
    maps back onto the draw (Ta one coordinate for the three axes, freq log-spaced, td on
    its grid); the box's corners are the samplers' bounds."""
    sc = dj.paper_scenario()
    pop = U.default_population()
    box = W.support(pop, sc)
    draws, _ = U.sample_batch(pop, sc, seed=5, index=np.arange(64))
    u, idx = box.point(draws)
    assert u.shape == (64, box.size) and np.all((u >= 0) & (u <= 1))
    assert box.td_grid == tuple(round(0.02 + 0.005 * k, 9) for k in range(9))
    back = box.fields(u, np.asarray(box.td_grid)[idx], xp=np)
    assert set(back) == set(draws)  # the Monte Carlo results' param/* fields
    for k, v in draws.items():
        np.testing.assert_allclose(back[k], v, rtol=2e-6, atol=1e-7, err_msg=k)
    ta = next(c for c in box.coords if c.field == "Ta")
    assert ta.shared and ta.width == 1
    hi = box.fields(np.ones((1, box.size)), np.array([0.06]), xp=np)
    np.testing.assert_allclose(hi["J"][0], 1.2 * np.asarray(sc.J))
    np.testing.assert_allclose(hi["tau_d.freq"][0], 2.0)
    np.testing.assert_allclose(hi["rate_limit"][0], 200.0)


def test_a_sampler_without_a_support_is_refused():
    class Mine:
        def check(self, sc):
            pass

    with pytest.raises(dj.DSUDEInputError, match="no support for sampler 'Mine'"):
        W.support(U.Population((Mine(),)), dj.paper_scenario())


def test_closeness_is_the_worst_channel_against_the_limit():
    lim = np.radians(20.0)
    peak = np.radians(np.array([[10.0, 5.0, 2.0], [19.0, 19.0, 1.0], [25.0, 1.0, 1.0], [1.0, 1.0, 1.0]]))
    z = np.zeros((4, 3))
    m = dj.Metrics(z, peak, z, z, z, None, None, np.array([0, 0, 0, 1]), np.zeros(4))
    s = np.asarray(W.closeness(m, "peak", lim))
    np.testing.assert_allclose(s[0], 0.5, atol=1e-4)  # one channel dominates
    assert 0.95 < s[1] < 0.95 + W.TEMP * np.log(2) + 1e-6  # two channels close: a little above either
    assert s[2] > 1.0 and s[3] == W.FAILED_SCORE  # fails by its peak; diverged


@pytest.fixture(scope="module")
def short_problem():
    """Table 3's gains (the least damped loop) on the default population, 2 s runs in float64
    (for the central differences; the search runs in float32 as well, its gradient within
    0.3 % of float64's on this problem)."""
    with jax.enable_x64(True):  # module-scoped: set up before the tests' x64 marker applies
        sc = dj.paper_scenario(**SHORT, dtype="float64")
        return W.Problem(sc, dj.DSUDEGains.table3(), U.default_population(), "dsude", name="table3")


@pytest.mark.x64
def test_score_gradient_matches_central_differences(short_problem):
    """d score / d u through the simulator (the search's direction) against central differences,
    on a few coordinates of four starts (float64)."""
    p = short_problem
    u, idx, noise = p.draws(0, np.arange(4))  # 4: the batch of every test here (one compile)
    found = W.Found(p.support)
    s, g = p.value_and_grad(u, idx, noise, found)
    assert found.gradient == 4 and np.all(s <= 1.0)
    assert np.all(np.abs(g).max(axis=1) > 0.05)
    u = np.clip(u, 1e-4, 1 - 1e-4)  # central differences inside the box
    s, g = p.value_and_grad(u, idx, noise, found)
    for j in (0, 3, 5, 11, 29, 32):  # J, Ta, tau_d.const, tau_d.freq, u_limit, rate_limit
        h = 1e-6 * np.eye(p.support.size)[j]
        fd = (p.forward(u + h, idx, noise, found) - p.forward(u - h, idx, noise, found)) / 2e-6
        np.testing.assert_allclose(g[:, j], fd, rtol=1e-4, atol=1e-5 * np.abs(g).max(), err_msg=f"coordinate {j}")


@pytest.mark.x64
def test_gradient_search_climbs_and_beats_its_starts(short_problem):
    """Rounds raise the worst score above the start draws' own; td moves up its grid (a longer
    dead time is worse for this loop); the counts add up."""
    p = short_problem
    f = W.gradient_search(p, starts=4, seed=0, rounds=4, budget_s=None)
    start = f.score[0]  # the first gradient call scores the start draws
    assert max(s.max() for s in f.score) > start.max() + 0.02
    assert f.gradient == 4 * 4 and f.forward == 4 * 4 * 3
    worst = f.worst(3)
    assert [w["score"] for w in worst] == sorted((w["score"] for w in worst), reverse=True)
    assert worst[0]["params"]["td"][0] > np.median(U.sample_batch(p.pop, p.nominal, 0, np.arange(4))[0]["td"])
    json.dumps(worst)  # plain data


def test_gradient_rounds_move_td_to_the_neighbour_that_scores_higher():
    """A gradient round runs td, td - 1 and td + 1 at the new point in one forward call and
    moves each start to the one that scores highest: it stays on a tie, takes td - 1 where
    both neighbours tie above td, and stays on the grid."""
    peak = np.array([3, 0, 5, -1])  # starts 0-2: the td index each scores best at

    class Problem:
        support = type("Box", (), {"td_grid": tuple(0.01 * k for k in range(6))})()

        def __init__(self):
            self.calls = []

        def score(self, idx):
            k = np.tile(np.arange(4), len(idx) // 4)
            s = 0.5 - 0.01 * np.abs(idx - peak[k])
            return np.where(k == 3, 0.5 + 0.01 * np.abs(idx - 2), s)  # start 3: a valley at td 2

        def value_and_grad(self, u, idx, noise, found):
            return self.score(idx), np.zeros_like(u)

        def forward(self, u, idx, noise, found):
            self.calls.append(np.asarray(idx).reshape(3, -1)[0])  # the td each start holds
            return self.score(np.asarray(idx))

    class Found:
        seconds, simulations = 0.0, 0

    p = Problem()
    start = (np.full((4, 2), 0.5), np.array([1, 0, 5, 2]), np.zeros((4, 2), np.uint32))
    W._ascend(p, Found(), start, lambda n: None, 0.05, W._Limits(rounds=4))
    # start 0 climbs 1 -> 2 -> 3 and stays; 1 and 2 stay at their best (0, and 5 at the grid's
    # end); 3 leaves its valley downwards, 2 -> 1 -> 0, and stays at the grid's start
    np.testing.assert_array_equal(p.calls, [[1, 0, 5, 2], [2, 0, 5, 1], [3, 0, 5, 0], [3, 0, 5, 0]])


@pytest.mark.x64
def test_baselines_count_their_simulations(short_problem):
    p = short_problem
    r = W.random_search(p, batch=4, seed=0, rounds=2, budget_s=None)
    assert r.forward == 8 and r.gradient == 0
    c = W.cma_search(p, batch=4, seed=0, rounds=2, budget_s=None)
    assert c.forward == 8 and len(c.worst(1)) == 1


def test_problems_alike_share_their_programs():
    """A Problem built from the same scenario, support, controller, measure and limit as an
    earlier one (other gains: the robust loop's rounds) reuses its jitted programs; one that
    differs in any of those, by as little as one ulp, gets its own."""
    sc, pop = dj.paper_scenario(**SHORT), U.default_population()
    p = W.Problem(sc, dj.DSUDEGains.table1(), pop, "rdsude", limit_deg=8.0)
    q = W.Problem(sc, dj.DSUDEGains.table1()._replace(k1=2.0), pop, "rdsude", limit_deg=8.0)
    assert q._forward is p._forward and q._grad is p._grad
    tau = sc.tau_d._replace(const=tuple(float(np.nextafter(x, 1.0)) for x in sc.tau_d.const))  # one ulp
    for other in (
        W.Problem(sc, dj.DSUDEGains.table1(), pop, "rdsude", limit_deg=8.0 + 1e-12),
        W.Problem(sc, dj.DSUDEGains.table1(), pop, "rdsude", measure="rms", limit_deg=8.0),
        W.Problem(sc.replace(tau_d=tau), dj.DSUDEGains.table1(), pop, "rdsude", limit_deg=8.0),
    ):
        assert other._forward is not p._forward


def test_every_record_replays_from_its_params_and_noise_key():
    """Each method, with failures (and so the gradient search's restarts) forced by a low limit:
    every airframe a search records, simulated again from its reported params and noise key
    alone, reaches its reported peak (float32: the same program shape, regrouped)."""
    sc = dj.paper_scenario(**SHORT)
    p = W.Problem(sc, dj.DSUDEGains.table1(), U.default_population(), "rdsude", limit_deg=8.0, name="rdsude")
    found = {
        "gradient": W.gradient_search(p, starts=4, seed=0, rounds=3, budget_s=None),
        "random": W.random_search(p, batch=4, seed=0, rounds=2, budget_s=None),
        "cma": W.cma_search(p, batch=4, seed=0, rounds=3, budget_s=None),
        "combined": W.combined_search(p, sims=48, seed=0, batch=4, starts=4),
    }
    assert found["gradient"].summary()["failing_simulations"] >= 2  # restarts happened
    c = found["combined"].summary()
    # the budget by stage: 12 corners, 24 CMA-ES candidates, then gradient rounds of 4 x (1 + 3) until 48
    assert [s["simulations"] for s in c["stages"]] == [12, 24, 16]
    assert sum(c["simulations"].values()) == 52 and c["simulations"]["gradient"] == 4
    for name, f in found.items():
        records = f.worst(10**6)
        assert len(records) >= 8 and (name in ("random", "cma") or any(a["failed"] for a in records)), name
        peak, status = p.replay(records)
        assert np.all(status == dj.OK), name
        np.testing.assert_allclose(peak, [a["peak_deg"] for a in records], rtol=2e-5, atol=2e-5, err_msg=name)
        np.testing.assert_array_equal(peak.max(axis=1) > 8.0, [a["failed"] for a in records], err_msg=name)


def test_main_effects_and_where_the_failures_lie():
    """A two-level design's main effects: the least-squares slopes recover known effects within
    three standard errors, a null coordinate is not called clear, and ``where_failures`` names the
    coordinates whose clear effect the failing airframes sit at the worse end of."""
    sc = dj.paper_scenario()
    pop = U.Population((U.Inertia(), U.ActuatorLag(), U.DeadTime()))
    box = W.support(pop, sc)
    assert W.coordinate_names(box) == [("J", 0), ("J", 1), ("J", 2), ("Ta", None), ("td", None)]
    rng = np.random.default_rng(3)
    X = rng.integers(0, 2, (400, 5)).astype(float)
    truth = np.array([-0.2, 0.0, 0.0, 0.0, 0.3])  # light roll axis and long dead time are worse
    y = 0.5 + (2 * X - 1) @ truth + 0.05 * rng.standard_normal(400)
    effect, se = W.main_effects(X, y)
    assert np.all(np.abs(effect - truth) < 3 * se) and np.all(se < 0.01)
    clear = np.abs(effect) > W.EFFECT_Z * se
    assert list(clear) == [True, False, False, False, True]
    J = np.asarray(sc.J)
    failing = [{"params": {"J": list(J * [0.8 + 0.05 * k, 1.0, 1.1]), "Ta": [0.05] * 3, "td": [0.06] * 3}}
               for k in range(3)]  # fmt: skip
    where = W.where_failures(box, {"effect": effect, "se": se}, failing)
    assert [(c["field"], c["axis"], c["worse"]) for c in where] == [("td", None, "high"), ("J", 0, "low")]
    np.testing.assert_allclose(where[1]["range"], [0.8 * J[0], 0.9 * J[0]])
    assert where[0]["box"] == [0.02, 0.06]
    failing[0]["params"]["J"][0] = 1.1 * J[0]  # one failure on the other side: J is no longer "where"
    assert [c["field"] for c in W.where_failures(box, {"effect": effect, "se": se}, failing)] == ["td"]


@pytest.mark.parametrize(
    "args, match",
    [
        (["--budget", "0"], r"--budget: must be a number > 0, got 0"),
        (["--config", "nonsense"], r"--config: unknown 'nonsense'"),
        (["--config", "tuned"], r"'tuned' needs --gains FILE"),
        (["--gains", "/no/such.json"], r"--gains /no/such.json: no such file"),
        (["--set", "search.measure='max'"], r"search.measure: 'peak' or 'rms', got 'max'"),
        (["--starts", "0"], r"search.starts: must be an integer >= 1, got 0"),
        (["--set", "search.nonsense=1"], r"\[search\]: unknown key\(s\) \['nonsense'\]"),
        (["--set", "population.DeadTime.high=-1"], r"population.DeadTime"),
        (["--sims", "10"], r"--sims: at least search.batch = 64 simulations, got 10"),
    ],
)
def test_bad_input_is_one_line_and_exit_2(tmp_path, args, match, run_main):
    from dsude_jax.cli import worst as cli

    rc, lines = run_main(cli.main, [*args, "--out", str(tmp_path / "w"), "--no-progress"])
    assert rc == 2 and len(lines) == 1 and __import__("re").search(match, lines[0]), lines


def test_combined_search_focuses_on_the_corner_its_screen_points_to():
    """Where the screen's main effects are clear, the combined search spends a stage on corners
    with those coordinates at their worse end and the others at random ends, with population
    draws after the screen's as noise keys; its records replay like the others'."""
    sc = dj.paper_scenario(**SHORT)
    p = W.Problem(sc, dj.DSUDEGains.table1(), U.default_population(), "rdsude", limit_deg=8.0, name="rdsude")
    f = W.combined_search(p, sims=256, seed=3, batch=16, starts=4)
    effect, se = f.effects["effect"], f.effects["se"]
    clear = np.abs(effect) > W.EFFECT_Z * se
    assert clear.any() and not clear.all()
    assert [k for k, _ in f.stages] == ["corner screen", "focused corners", "CMA-ES", "gradient"]
    assert dict(f.stages)["corner screen"] == 64 and dict(f.stages)["focused corners"] == 16
    fixed = np.where(clear, (effect > 0).astype(float), np.nan)
    X, score = W.corner_screen(p, W.Found(p.support), 32, 16, 3, W._Limits(), fixed=fixed, first=64)
    assert X.shape == (32, len(effect)) and np.isfinite(score).all()
    np.testing.assert_array_equal(X[:, clear], np.broadcast_to(fixed[clear], (32, int(clear.sum()))))
    assert set(np.unique(X[:, ~clear])) == {0.0, 1.0}
    records = f.worst(10**6)
    peak, status = p.replay(records)
    np.testing.assert_allclose(peak, [a["peak_deg"] for a in records], rtol=2e-5, atol=2e-5)


@pytest.mark.slow
def test_command_writes_the_airframes_found_worst_first(tmp_path, run_main, capsys):
    """worst.py on RDSUDE (which fails on a few percent of the population) at 2 s runs: its
    worst.json lists airframes worst first with the Monte Carlo fields, and the failures found
    are failures when the airframe is simulated again by itself."""
    from dsude_jax.cli import worst as cli

    out = tmp_path / "w"
    args = ["--config", "rdsude", "--sims", "32", "--set", "search.batch=8", "--starts", "4", *SHORT_SET]
    rc = cli.main([*args, "--out", str(out), "--no-progress"])
    assert rc == 0
    rep = json.loads((out / "worst.json").read_text())
    assert rep["config"] == "rdsude" and rep["method"] == "combined" and rep["simulations"]["gradient"] == 4
    assert [s["simulations"] for s in rep["stages"]] == [8, 16, 16]
    scores = [a["score"] for a in rep["airframes"]]
    assert scores == sorted(scores, reverse=True)
    sc = dj.paper_scenario(**SHORT)
    draws, _ = U.sample_batch(U.default_population(), sc, 0, np.arange(1))
    p = W.Problem(sc, dj.DSUDEGains.table1(), U.default_population(), "rdsude", name="rdsude")
    for a in rep["airframes"][:2]:  # simulated again from the file's parameters and noise key
        assert set(a["params"]) == set(draws)
        fields = {k: np.asarray([v]) for k, v in a["params"].items()}
        m = dj.evaluate(U.apply(p.scenario, fields, np.asarray([a["noise_key"]], np.uint32)), p.gains, "rdsude")
        if a["diverged"]:
            assert int(m.status[0]) != dj.OK and a["failed"]
        else:
            np.testing.assert_allclose(np.degrees(np.asarray(m.peak))[0], a["peak_deg"], rtol=1e-4)
    assert "worst found: peak" in capsys.readouterr().out
