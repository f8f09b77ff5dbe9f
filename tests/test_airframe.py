"""Airframe files (dsude_jax.airframe): the shipped files, the defaults, the errors, the CSV manoeuvre."""

import math
import os

import jax.numpy as jnp
import numpy as np
import pytest

import dsude_jax as dj
from dsude_jax import airframe as A
from dsude_jax import uncertainty as U
from dsude_jax.model.references import DEG, Tabulated

ROOT = os.path.join(os.path.dirname(__file__), "..")
EXAMPLES = os.path.join(ROOT, "examples", "airframes")


def _sampler(pop, cls):
    (c,) = [c for c in pop.components if isinstance(c, cls)]
    return c


def test_paper_file_is_the_built_in_airframe_scenario_and_population():
    """examples/airframes/paper.toml, airframe.PAPER, paper_scenario() and the default Monte Carlo
    population are one airframe: the main job on the file is the main job without it."""
    f, p = A.load(os.path.join(EXAMPLES, "paper.toml")), A.paper()
    assert f.scenario == p.scenario and f.population == p.population and f.is_paper()
    assert f.switch_at == p.switch_at == 8.0 and f.sensor_period == p.sensor_period == 0.005
    assert p.scenario == dj.paper_scenario()
    assert p.population.describe() == U.default_population().describe()


@pytest.mark.parametrize("name", ["heavy_slow", "light_delay"])
def test_shipped_airframes_differ_from_the_paper_in_every_table(name):
    af, p = A.load(os.path.join(EXAMPLES, f"{name}.toml")), A.paper()
    assert not af.is_paper() and af.name == name
    sc, ps = af.scenario, p.scenario
    for field in ("J", "Ta", "td"):
        assert not np.allclose(getattr(sc, field), getattr(ps, field)), field
    assert not np.allclose(sc.tau_d.const, ps.tau_d.const)
    assert np.all(np.isfinite(sc.u_limit)) and np.all(np.isfinite(sc.rate_limit))  # the paper's are unlimited
    assert type(sc.reference) is not type(ps.reference) and sc.T != ps.T
    assert af.sensor_period != p.sensor_period
    for cls in (U.ActuatorLag, U.DeadTime, U.Inertia):
        assert _sampler(af.population, cls) != _sampler(p.population, cls), cls.__name__


def test_a_file_with_only_the_nominal_model_gets_relative_uncertainty(tmp_path):
    """[airframe] alone is a complete airframe: Ta x [0.6, 1.4], td +- 20 ms on the 5 ms grid,
    J +- 20 %, torques scaled by J, the paper's manoeuvre, no limits."""
    path = tmp_path / "mine.toml"
    path.write_text("[airframe]\nJ = [0.2, 0.17, 0.23]\nTa = 0.12\ntd = 0.015\ntau_d = [0.0, 0.0, 0.0]\n")
    af = A.load(path)
    assert af.name == "mine" and af.scenario.reference == dj.paper_scenario().reference
    np.testing.assert_allclose(af.scenario.J, (0.2, 0.17, 0.23))
    lag = _sampler(af.population, U.ActuatorLag)
    assert (lag.low, lag.high) == (0.072, 0.168)  # rounded to 12 digits: 0.6 x 0.12 is 0.072
    dead = _sampler(af.population, U.DeadTime)
    assert (dead.low, dead.high, dead.step) == (0.0, 0.035, 0.005)  # 15 - 20 ms clipped at zero
    assert _sampler(af.population, U.Inertia).spread == 0.2
    tau = _sampler(af.population, U.ConstantTorque)  # 1 rad/s^2 times J, per axis
    np.testing.assert_allclose(tau.magnitude, (0.2, 0.17, 0.23))
    assert not [c for c in af.population.components if isinstance(c, (U.TorqueLimit, U.RateLimit))]
    assert np.all(np.isinf(af.scenario.u_limit))
    # Every draw lies in the stated ranges.
    draws, _ = U.sample_batch(af.population, af.scenario, 3, np.arange(256))
    assert 0.072 <= draws["Ta"].min() and draws["Ta"].max() <= 0.168
    assert set(np.round(np.unique(draws["td"]) / 0.005).astype(int)) <= set(range(8))
    ratio = draws["J"] / np.asarray(af.scenario.J)
    assert ratio.min() >= 0.8 and ratio.max() <= 1.2


def test_overrides_move_relative_ranges_and_absolute_ones_stay(tmp_path):
    """[scenario] Ta (the tune job's override) moves a relative range with it; an absolute range
    stays where the file put it."""
    path = tmp_path / "a.toml"
    path.write_text(
        "[airframe]\nJ = [0.1, 0.1, 0.2]\nTa = 0.05\ntd = 0.02\ntau_d = [0.0, 0.0, 0.0]\n"
        "[uncertainty]\nTa = {absolute = [0.04, 0.09]}\ntd = {absolute = [0.01, 0.03], step = 0.01}\n"
    )
    af = A.load(path, {"Ta": 0.06, "J": [0.2, 0.2, 0.4]}, "[scenario]")
    assert np.all(np.asarray(af.scenario.Ta) == 0.06)
    assert (_sampler(af.population, U.ActuatorLag).low, _sampler(af.population, U.ActuatorLag).high) == (0.04, 0.09)
    np.testing.assert_allclose(_sampler(af.population, U.ConstantTorque).magnitude, (0.2, 0.2, 0.4))
    rel = A.paper({"Ta": 0.1})
    lag = _sampler(rel.population, U.ActuatorLag)
    assert (lag.low, lag.high) == (0.06, 0.14)


BASE = "[airframe]\nJ = [0.1, 0.1, 0.2]\nTa = 0.05\ntd = 0.02\ntau_d = [0.0, 0.0, 0.0]\n"


@pytest.mark.parametrize(
    "text, match",
    [
        ("[sensors]\nperiod = 0.001\n", r"missing table \[airframe\]"),
        ("[airframe]\nJ = [0.1, 0.1, 0.2]\nTa = 0.05\n", r"\[airframe\] missing key\(s\) \['td', 'tau_d'\]"),
        (BASE.replace("Ta = 0.05", "Ta = -0.05"), r"Ta: must be a finite number > 0"),
        (BASE.replace("J = [0.1, 0.1, 0.2]", "J = [0.1, 0.1]"), r"J: expected 3 numbers"),
        (BASE.replace("td = 0.02", "td = 0.022"), r"airframe\.td = 0\.022 s must be a multiple of uncertainty"),
        (BASE + "[wind]\nspeed = 3\n", r"unknown table \[wind\]"),
        (BASE + "[limits]\nu_max = 3\n", r"\[limits\] unknown key\(s\) \['u_max'\]"),
        (BASE + "[uncertainty]\nTa = {relative = [1.4, 0.6]}\n", r"uncertainty\.Ta\.relative: need low <= high"),
        (BASE + "[uncertainty]\nJ = {relative = [0.7, 1.2]}\n", r"uncertainty\.J\.relative: must be \[1 - s, 1 \+ s\]"),
        (BASE + "[uncertainty]\nTa = {offset = [0.0, 0.01]}\n", r"uncertainty\.Ta: unknown \['offset'\]"),
        (BASE + "[uncertainty]\nu_limit = {relative = [0.9, 1.0]}\n", r"relative to limits\.u_limit = inf"),
        (BASE + '[reference]\nkind = "loops"\n', r"reference\.kind: unknown 'loops'"),
        (BASE + '[reference]\nkind = "steps"\namp_deg = 3\n', r"do not belong to kind = 'steps'"),
        (BASE + '[reference]\nkind = "csv"\nfile = "none.csv"\n', r"reference\.file .*none\.csv: cannot read"),
        (BASE + "[reference]\nT = 10.0\nrms_window = [8.0, 12.0]\n", r"reference\.rms_window: need 0 <= t0 < t1 <= T"),
        (BASE + "[sensors]\nperiod = 0.5\n", r"sensors\.period: allowed range \(0, 0\.1\] s"),
        ("J = ", r"not TOML"),
    ],
)
def test_bad_files_are_one_error_naming_the_file_and_key(tmp_path, text, match):
    path = tmp_path / "bad.toml"
    path.write_text(text)
    with pytest.raises(dj.DSUDEInputError, match=match) as e:
        A.load(path)
    assert str(path) in str(e.value) and "\n" not in str(e.value)


def test_csv_manoeuvre_errors_name_the_csv(tmp_path):
    csv = tmp_path / "m.csv"
    csv.write_text("t,phi_d,theta_d,psi_d\n0,0,0,0\n1,10,0,0\n2,0,0,0\n3,0,0,0\n")
    path = tmp_path / "a.toml"
    path.write_text(BASE + '[reference]\nkind = "csv"\nfile = "m.csv"\nT = 3.0\nrms_window = [1.0, 3.0]\n')
    with pytest.raises(dj.DSUDEInputError, match=r"m\.csv: reference angles beyond pi rad; the columns are radians"):
        A.load(path)
    csv.write_text("t,phi_d,theta_d,psi_d\n0,0,0,0\n1,0.1,0,0\n2,0,0,0\n3,0,0,0\n")
    path.write_text(BASE + '[reference]\nkind = "csv"\nfile = "m.csv"\nT = 5.0\nrms_window = [1.0, 3.0]\n')
    with pytest.raises(dj.DSUDEInputError, match=r"reference\.file covers 0\.\.3 s; the manoeuvre needs T = 5 s"):
        A.load(path)


def _manoeuvre(t, w):
    y = np.stack([0.2 * np.sin(w * t), 0.1 * np.cos(w * t), 0.05 * np.sin(0.5 * w * t)], axis=1)
    rate = np.stack([0.2 * w * np.cos(w * t), -0.1 * w * np.sin(w * t), 0.025 * w * np.cos(0.5 * w * t)], axis=1)
    return y, rate


@pytest.mark.parametrize("uneven", [False, True])
@pytest.mark.x64
def test_tabulated_reference_follows_a_smooth_manoeuvre_and_its_rate(uneven):
    """The CSV manoeuvre is a C2 spline: on samples of sines every 20 ms (or jittered by up to
    4 ms, resampled) its angle and rate between the samples match the functions, away from the
    natural end conditions."""
    w = 2 * np.pi * 0.4
    t = np.arange(0.0, 6.0 + 1e-9, 0.02)
    if uneven:
        t[1:-1] += 0.004 * np.sin(37 * t[1:-1])
    ref = Tabulated.from_samples(t, _manoeuvre(t, w)[0])
    tq = np.linspace(1.0, 5.0, 377)
    out = [ref(jnp.float64(s), jnp.float64(s)) for s in tq]
    y, rate = _manoeuvre(tq, w)
    tol = (1e-6, 1e-4) if uneven else (1e-7, 1e-5)
    np.testing.assert_allclose(np.array([o.x1d for o in out]), y, atol=tol[0])
    np.testing.assert_allclose(np.array([o.x1d_dot for o in out]), rate, atol=tol[1])
    assert ref.breakpoints() == () and math.isclose(ref.t_end, 6.0)


@pytest.mark.x64
def test_light_delay_manoeuvre_is_the_committed_csv():
    """light_delay's reference is its CSV (make_light_manoeuvre.py wrote it), in radians."""
    af = A.load(os.path.join(EXAMPLES, "light_delay.toml"))
    data = np.loadtxt(os.path.join(EXAMPLES, "light_manoeuvre.csv"), delimiter=",", skiprows=1)
    ref = af.scenario.reference
    for row in data[:: max(1, len(data) // 50)]:
        got = np.asarray(ref(jnp.float64(row[0]), jnp.float64(row[0])).x1d)
        np.testing.assert_allclose(got, row[1:4], atol=1e-9)
    assert np.abs(data[:, 1:4]).max() < 45 * DEG
