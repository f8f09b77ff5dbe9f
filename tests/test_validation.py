"""Bad input fails fast with a message that names the field and the allowed range."""

import math
import time

import numpy as np
import pytest

import dsude_jax as dj
from dsude_jax.sim import rollout

G = dj.DSUDEGains.table1()
SC = dj.paper_scenario()


@pytest.mark.parametrize(
    "sc_kw, g_kw, controller, match",
    [
        ({}, dict(k1=-1.0), "dsude", r"gains\.k1: allowed range \(0, inf\)"),
        ({}, dict(Ts2=0.0), "dsude", r"gains\.Ts2: allowed range \(0, inf\)"),
        ({}, dict(Tfa=(0.05, math.nan, 0.05)), "dsude", r"gains\.Tfa: must be finite"),
        ({}, dict(k2=np.ones(5)), "dsude", r"gains\.k2: expected shape"),
        (dict(Ta=0.0), {}, "dsude", r"Scenario\.Ta: allowed range \(0, inf\)"),
        (dict(Ta_nom=-0.05), {}, "dsude", r"Scenario\.Ta_nom: allowed range"),
        (dict(J=(0.1, math.inf, 0.1)), {}, "dsude", r"Scenario\.J: must be finite"),
        (dict(td=-0.01), {}, "dsude", r"Scenario\.td: allowed range \[0, 20\]"),
        (dict(td=0.0413), {}, "dsude", r"Scenario\.td: must be an integer multiple of dt"),
        (dict(td=0.0437, dt=1e-3), {}, "dsude", r"Scenario\.td: must be an integer .*, got 0\.0437$"),
        ({}, dict(k1="fast"), "dsude", r"gains\.k1: expected a number or an array of numbers, got 'fast'"),
        (dict(dt=0.003), {}, "dsude", r"Scenario\.T = 20 s must be an integer multiple of dt"),
        (dict(dt=-1e-3), {}, "dsude", r"Scenario\.dt: must be a finite number > 0"),
        (dict(integrator="rk45"), {}, "dsude", r"Scenario\.integrator: unknown 'rk45'"),
        (dict(xi_source="guess"), {}, "dsude", r"Scenario\.xi_source: unknown"),
        (dict(rms_window=(16.0, 14.0)), {}, "dsude", r"Scenario\.rms_window"),
        (dict(Theta0=(0.0, 1.6, 0.0)), {}, "dsude", r"Scenario\.Theta0: initial pitch"),
        (dict(tau_d=dj.Disturbance(0.0, 0.1, -1.0, 0.0)), {}, "dsude", r"Scenario\.tau_d\.freq: allowed range"),
        (dict(td=np.zeros((4, 1))), dict(k1=np.ones((5, 1))), "dsude", r"batch size 5 differs"),
        (dict(u_limit=0.0), {}, "dsude", r"Scenario\.u_limit: allowed range \(0, inf\)"),
        (dict(rate_limit=math.nan), {}, "dsude", r"Scenario\.rate_limit: must not be NaN"),
        (dict(Theta_noise=-1e-3), {}, "dsude", r"Scenario\.Theta_noise: allowed range \[0, inf\)"),
        (dict(tau_noise=math.inf), {}, "dsude", r"Scenario\.tau_noise: must be finite"),
        (dict(tau_noise_tc=0.0), {}, "dsude", r"Scenario\.tau_noise_tc: allowed range \(0, inf\)"),
        (dict(noise_seed=1.5), {}, "dsude", r"Scenario\.noise_seed: expected an integer"),
        (dict(noise_seed=-1), {}, "dsude", r"Scenario\.noise_seed: integer seeds must lie in"),
        (dict(noise_seed=np.arange(3)), dict(k1=np.ones((5, 1))), "dsude", r"noise_seed: batch size 3 differs"),
        ({}, {}, "lqr", r"controller: unknown 'lqr'; choose one of \['bsude', 'dsude', 'pid', 'rdsude'\]"),
    ],
)
def test_bad_input_raises_before_compiling(sc_kw, g_kw, controller, match):
    before = rollout._core._cache_size()
    t0 = time.perf_counter()
    with pytest.raises(dj.DSUDEInputError, match=match):
        dj.evaluate(SC.replace(**sc_kw), G._replace(**g_kw), controller)
    assert time.perf_counter() - t0 < 1.0  # refused up front, nothing traced
    assert rollout._core._cache_size() == before


def test_a_controller_object_runs_as_its_name_does():
    """evaluate takes a Controller as stability does: a registered one shares its name's
    program (nothing new compiles), and one of the user's own runs through the same engine."""
    from dsude_jax.model import controllers as C

    by_name = dj.evaluate(SC, G, "dsude")
    before = rollout._core._cache_size()
    np.testing.assert_array_equal(dj.evaluate(SC, G, C.CONTROLLERS["dsude"]).rms, by_name.rms)
    assert rollout._core._cache_size() == before
    update = C.CONTROLLERS["dsude"].update
    mine = C.CONTROLLERS["dsude"]._replace(update=lambda *a, **k: update(*a, **k))  # the same law, not registered
    np.testing.assert_allclose(dj.evaluate(SC, G, mine).rms, by_name.rms, rtol=1e-12)
    with pytest.raises(dj.DSUDEInputError, match="gains: controller '<lambda>' takes dsude_jax.DSUDEGains"):
        dj.evaluate(SC, dj.PIDGains.hand_placed(), mine)


def test_gains_file_that_is_not_a_gains_json(tmp_path):
    bad = tmp_path / "g.json"
    bad.write_text("k1 = 2")
    with pytest.raises(dj.DSUDEInputError, match=r"g\.json: not a gains JSON"):
        dj.DSUDEGains.load(bad)
    bad.write_text('{"k1": "fast"}')
    with pytest.raises(dj.DSUDEInputError, match=r"missing fields"):
        dj.DSUDEGains.load(bad)


def test_gains_file_keeps_what_verified_it(tmp_path):
    """A tune job's gains.json carries a "verified" block beside the gains: load reads the gains
    exactly, the block stays in the file, and any other extra key is still refused."""
    import json

    path = tmp_path / "g.json"
    g = dj.DSUDEGains.table1()._replace(k1=2.5)
    g.save(path, verified={"monte_carlo": {"airframes": 10, "failures": 0}})
    back = dj.DSUDEGains.load(path)
    assert all(np.array_equal(a, b) for a, b in zip(back, g.per_channel()))
    assert json.loads(path.read_text())["verified"]["monte_carlo"]["failures"] == 0
    path.write_text(json.dumps({**json.loads(path.read_text()), "note": "x"}))
    with pytest.raises(dj.DSUDEInputError, match=r"unknown fields \['note'\]"):
        dj.DSUDEGains.load(path)


def test_wrong_types():
    with pytest.raises(dj.DSUDEInputError, match="gains: controller .dsude. takes dsude_jax.DSUDEGains"):
        dj.evaluate(SC, {"k1": 1.0})
    with pytest.raises(dj.DSUDEInputError, match="paper_scenario: unknown field"):
        dj.paper_scenario(Ta2=0.1)


def test_coarse_dt_warns_or_raises():
    """Table 3 is too stiff for the default dt: warn by default, refuse on request."""
    g3 = dj.DSUDEGains.table3()
    with pytest.warns(dj.DtWarning, match="coarser than"):
        dj.evaluate(SC.replace(T=1.0, rms_window=(0.5, 1.0), peak_after=0.5), g3)
    with pytest.raises(dj.DSUDEInputError, match=r"Scenario\.dt = 0\.005 s is coarser"):
        dj.evaluate(SC.replace(dt_check="raise"), g3)
    dt = dj.recommended_dt(SC, g3)
    assert dt < SC.dt and round(0.04 / dt) * dt == pytest.approx(0.04)


def test_float64_needs_x64():
    """As a user runs it (x64 off): a float64 scenario is refused in one line."""
    with pytest.raises(dj.DSUDEInputError, match="jax_enable_x64"):
        dj.evaluate(SC.replace(dtype="float64"), G)


def test_bad_options_raise_before_compiling():
    before = rollout._core._cache_size()
    with pytest.raises(dj.DSUDEInputError, match="options.reverse: 'fast'; allowed: auto, adjoint, checkpoint"):
        dj.evaluate(SC, G, options=dj.Options(reverse="fast"))
    with pytest.raises(dj.DSUDEInputError, match="options.cpu_chunk: an integer >= 0, got -1"):
        dj.evaluate(SC, G, options=dj.Options(cpu_chunk=-1))
    assert rollout._core._cache_size() == before
