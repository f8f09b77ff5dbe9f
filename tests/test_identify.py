"""Identification (dsude_jax.studies.identify, tuning/identify.py) on logs it did not make.

The logs come from tests/reference_solver.py's SampledFlight: the plant and actuator
integrated by DOP853, flown by a sampled cascaded PID on noisy measurements (0.1 deg,
0.5 deg/s), so neither the loop nor the integrator is the one the fit uses, and the
log's rate is not the fit's dt.
"""

import json
import math
import os
import subprocess
import sys
import tomllib

import numpy as np
import pytest
from log_writers import OLD_PX4, DataFlash, write_dataflash, write_px4_ulog
from reference_solver import SampledFlight, write_log_csv

from dsude_jax import airframe as airframes
from dsude_jax import flightlog
from dsude_jax.cli import identify as cli
from dsude_jax.studies import identify as idf

ROOT = os.path.join(os.path.dirname(__file__), "..")
ULOG = os.path.join(os.path.dirname(__file__), "data", "sample_px4_events.ulg")

# a non-paper airframe: lighter, slower actuator, shorter dead time, a sinusoid on roll
TRUTH = dict(J=(0.05, 0.062, 0.09), Ta=0.07, td=0.03, tau_d=(0.02, -0.012, 0.006))
SINE = dict(amp=(0.012, 0.0, 0.0), freq=(1.3, 1.0, 1.0), phase=(0.4, 0.0, 0.0))


def _log(period, T, seed=0, sine=True, **kw):
    fl = SampledFlight(**{**TRUTH, **kw}, **(SINE if sine else {}), period=period, seed=seed)
    return fl.fly(T)


def _identify_cli(*args):
    """tuning/identify.py in its own process, without the XLA CPU options the suite sets
    (conftest: multi-output fusion, in XLA_FLAGS), as a user runs it: they make this fit's
    scans, which stack their per-step states, several times slower."""
    env = {k: v for k, v in os.environ.items() if k != "XLA_FLAGS"}
    res = subprocess.run(
        [sys.executable, os.path.join(ROOT, "tuning", "identify.py"), *map(str, args), "--no-progress"],
        capture_output=True, text=True, timeout=600, env=env,
    )  # fmt: skip
    assert res.returncode == 0, res.stderr[-3000:]
    return res.stdout


def _fit_json(toml_path):
    return json.loads(toml_path.with_name(toml_path.stem + "_fit.json").read_text())


@pytest.fixture(scope="module")
def fit_250hz(tmp_path_factory):
    d = tmp_path_factory.mktemp("logs")
    write_log_csv(d / "flight.csv", _log(4e-3, 6.0))
    out = d / "fitted.toml"
    stdout = _identify_cli(d / "flight.csv", "--out", out, "--td-max", "0.05", "--name", "fitted")
    return _fit_json(out), out, stdout


@pytest.mark.slow
def test_recovers_every_parameter_of_a_pid_flown_log(fit_250hz):
    """250 Hz log, fit at dt = 1 ms (it divides the log period and the 5 ms td grid). The
    recovered errors: J and Ta within 2 %, td exact on its grid, constant torques within
    0.1 rad/s^2 x J, the sinusoid's amplitude within 10 % and frequency within 2 %."""
    fit, _, stdout = fit_250hz
    e = {k: v["value"] for k, v in fit["estimates"].items()}
    assert fit["dt"] == 1e-3 and fit["segments"] == 6
    for i, a in enumerate(idf.AXES):
        assert e[f"J_{a}"] == pytest.approx(TRUTH["J"][i], rel=0.02), a
        assert e[f"tau_d_{a}"] == pytest.approx(TRUTH["tau_d"][i], abs=0.1 * TRUTH["J"][i]), a
    assert e["Ta"] == pytest.approx(TRUTH["Ta"], rel=0.02)
    assert e["td"] == pytest.approx(TRUTH["td"], abs=1e-9)
    assert fit["sinusoid"] and fit["sinusoid_not_detected"] == ["theta", "psi"]
    assert e["tau_sin_amp_phi"] == pytest.approx(SINE["amp"][0], rel=0.1)
    assert e["tau_sin_freq_phi"] == pytest.approx(SINE["freq"][0], rel=0.02)
    assert fit["undetermined"] == []
    # the residuals are the sensors' noise: 0.1 deg and 0.5 deg/s, and white
    assert np.degrees(fit["residual_rms"]["angle"]) == pytest.approx([0.1] * 3, rel=0.15)
    assert np.degrees(fit["residual_rms"]["rate"]) == pytest.approx([0.5] * 3, rel=0.15)
    assert fit["whiteness"]["white"] and fit["intervals"] == "classical"
    assert len(fit["whiteness"]["ljung_box_over_lags"]) == 6
    assert "J_phi" in stdout and "residuals: white" in stdout and "wrote" in stdout


@pytest.mark.slow
def test_airframe_file_from_the_fit_loads_with_its_ranges(fit_250hz):
    """The written airframe: the estimates as the nominal model (td on the grid), ranges that
    hold the truth, and it loads as tune.py --airframe reads it."""
    _, out, _ = fit_250hz
    af = airframes.load(out)
    assert af.scenario.td == pytest.approx(TRUTH["td"])
    inertia = next(c for c in af.population.components if type(c).__name__ == "Inertia")
    assert 0.1 <= inertia.spread < 0.2  # the 95 % interval is below 10 %: the floor
    text = out.read_text()
    assert "does not determine" not in text and "fitted" in text and "[disturbance]" in text


def test_fit_jacobian_matches_central_differences_with_sinusoid_and_damping():
    """The Levenberg-Marquardt Jacobian (forward mode, the segments' state columns spread from
    six tangents) against central differences of the residuals, for the model with every extra
    (the sinusoid, the rate damping, a torque limit) at a point away from the fit. In a process of its own
    without the suite's XLA options, as tuning/identify.py runs (with them this scan's compile
    takes a minute, not a second)."""
    env = {k: v for k, v in os.environ.items() if k != "XLA_FLAGS"}
    script = os.path.join(os.path.dirname(__file__), "identify_jacobian.py")
    res = subprocess.run([sys.executable, script], capture_output=True, text=True, timeout=300, env=env)
    assert res.returncode == 0, res.stdout[-2000:] + res.stderr[-3000:]
    assert "columns checked: 25" in res.stdout


@pytest.mark.parametrize("std", [0.01, 0.0629, 0.0631, 0.1234, 2.0])
def test_identified_ranges_load_whatever_their_width(std, tmp_path):
    """The [uncertainty] the fit writes loads for any interval width: the inertia range is the
    sampler's symmetric [1 - s, 1 + s] (rounding each end on its own broke that for a spread of
    0.1311), the other ranges as written."""
    J = [0.05, 0.062, 0.09]
    e = {f"J_{a}": idf.Estimate(f"J_{a}", v, std, True, 0, 0, True) for a, v in zip(idf.AXES, J)}
    e["Ta"] = idf.Estimate("Ta", 0.07, std, True, 0, 0, True)
    e["td"] = idf.Estimate("td", 0.03, 0.0, False, 0.025, 0.035, True)
    for a in idf.AXES:
        e[f"tau_d_{a}"] = idf.Estimate(f"tau_d_{a}", 0.0, std * 0.01, False, 0, 0, True)
    unc = idf._uncertainty(e, J, True, True, True, [True] * 3, 5e-3)
    path = tmp_path / "a.toml"
    nominal = {"name": "a", "J": J, "Ta": 0.07, "td": 0.03, "tau_d": [0.0] * 3}
    path.write_text(airframes.dumps({"airframe": nominal, "uncertainty": unc}))
    inertia = next(c for c in airframes.load(path).population.components if type(c).__name__ == "Inertia")
    w = min(max(math.expm1(idf.Z95 * std), idf.MIN_SPREAD["J"]), 0.9)
    assert inertia.spread == pytest.approx(w, abs=1e-4)


@pytest.mark.slow
def test_cli_on_a_100hz_log_without_rates(tmp_path):
    """The command end to end on a 100 Hz log with angles only (rates from their slope), fit
    at dt = 5 ms: exit 0, the airframe file, its fit.json and plot; J within 3 %, td exact."""
    path = tmp_path / "slow.csv"
    write_log_csv(path, _log(1e-2, 8.0, seed=3, sine=False), rates=False, reference=False)
    out = tmp_path / "quad.toml"
    _identify_cli(path, "--out", out, "--td-max", "0.06", "--no-sinusoid")
    fit = _fit_json(out)
    assert fit["dt"] == 5e-3 and (tmp_path / "quad_fit.png").stat().st_size > 10_000
    af = airframes.load(out)
    assert af.scenario.td == pytest.approx(TRUTH["td"])
    np.testing.assert_allclose(np.asarray(af.scenario.J), TRUTH["J"], rtol=0.03)


@pytest.mark.slow
def test_ulog_hover_says_what_it_does_not_determine(tmp_path):
    """pyulog's SITL sample (PX4, BSD-3; tests/data): a hover with almost no excitation and
    normalised commands. The fit must not hand back confident numbers: the dead time, the
    actuator lag and the torque scales are not determined, and the file says so and keeps
    the defaults."""
    log = flightlog.read(ULOG)
    assert log.normalised and log.span[1] - log.span[0] > 10
    out = tmp_path / "sitl.toml"
    _identify_cli(ULOG, "--J", 0.03, 0.03, 0.05, "--td-max", "0.03", "--out", out)
    fit = _fit_json(out)
    assert {"Ta", "td", "torque_scale_phi", "torque_scale_psi"} <= set(fit["undetermined"])
    tables = tomllib.loads(out.read_text())
    assert tables["airframe"]["Ta"] == airframes.PAPER["airframe"]["Ta"]
    assert tables["airframe"]["td"] == airframes.PAPER["airframe"]["td"]
    assert "Ta" not in tables.get("uncertainty", {}) and "td" not in tables.get("uncertainty", {})
    text = out.read_text()
    assert "does not determine" in text and "torque scale" in text


def _bad(tmp_path, name, rows, header="t,phi,theta,psi,u_phi,u_theta,u_psi"):
    p = tmp_path / name
    p.write_text(header + "\n" + "\n".join(",".join(str(v) for v in r) for r in rows) + "\n")
    return str(p)


def _good_rows(n=400, dt=0.01, scale=1.0):
    t = np.arange(n) * dt
    s = np.sin(2 * math.pi * 0.5 * t)
    return [[ti, 0.1 * si, 0.05 * si, 0.0, 0.2 * scale * si, 0.1 * scale, 0.05 * scale] for ti, si in zip(t, s)]


@pytest.mark.parametrize(
    "case, match",
    [
        ("missing", r"missing column\(s\) u_psi"),
        ("nan", r"row 12, column theta: 'nan' is not finite"),
        ("time", r"time not increasing: t goes from"),
        ("short", r"1\.99 s of flight; a fit needs at least 2 s"),
        ("milli", r"largest \|u\| is 200: more than 50 N m; torques must be in N m"),
        ("kilo", r"less than 0\.0001 N m; torques must be in N m"),
        ("degrees", r"are the angles in degrees"),
        ("ulog_no_J", r"normalised.*give J with --J"),
        ("no_file", r"no such file"),
        ("td_step", r"--td-step: allowed \(0, 0\.1\]"),
        # pyulog's AUAV X2.1 on an older PX4 (tests/data), carried by hand: never armed, thrust 0
        ("never_flew", r"never flew: the thrust \(actuator_controls_0 control\[3\]\) never exceeds 0 "),
        ("bin_on_ground", r"never flew: the throttle \(CTUN\.ThO\) never exceeds 0\.1 "),
        ("bin_no_rate", r"no RATE messages .* LOG_BITMASK"),
        ("frozen", r"the commands never move"),
        ("dropouts", r"drops out 2 time\(s\), at 1\.49-2\.00 s \(attitude, commands\), 3\.49-4\.00 s .*is 1\.49 s"),
        ("topic", r"--topic vehicle_torque_setpoint: picks a ULog"),
    ],
)
def test_bad_log_is_one_line_exit_2(case, match, tmp_path, capsys):
    rows = _good_rows()
    args = []
    if case == "missing":
        path = _bad(tmp_path, "a.csv", [r[:-1] for r in rows], "t,phi,theta,psi,u_phi,u_theta")
    elif case == "nan":
        rows[10][2] = "nan"
        path = _bad(tmp_path, "a.csv", rows)
    elif case == "time":
        rows[20][0] = rows[19][0]
        path = _bad(tmp_path, "a.csv", rows)
    elif case == "short":
        path = _bad(tmp_path, "a.csv", _good_rows(200))
    elif case == "milli":
        path = _bad(tmp_path, "a.csv", _good_rows(scale=1000.0))
    elif case == "kilo":
        path = _bad(tmp_path, "a.csv", _good_rows(scale=1e-4))
    elif case == "degrees":
        for r in rows:
            r[1] *= 57.3 * 20
        path = _bad(tmp_path, "a.csv", rows)
    elif case == "ulog_no_J":
        path = ULOG
    elif case == "no_file":
        path = str(tmp_path / "none.csv")
    elif case == "never_flew":
        path = OLD_PX4
    elif case in ("bin_on_ground", "bin_no_rate"):
        path = str(tmp_path / "a.bin")
        df = DataFlash()
        for k in range(400):
            df.add("ATT", 10_000 * k, Roll=math.sin(k / 20))
            df.add("CTUN", 10_000 * k, ThO=0.1)
            if case == "bin_on_ground":
                df.add("RATE", 10_000 * k, ROut=0.1 * math.sin(k / 20), AOut=0.1)
        df.write(path)
    elif case == "frozen":
        path = _bad(tmp_path, "a.csv", [r[:4] + [0.01, 0.02, 0.0] for r in rows])
    elif case == "dropouts":  # 1.5 s between gaps of half a second: no part long enough to fit
        path = _bad(tmp_path, "a.csv", [r for r in _good_rows(600) if (r[0] + 0.005) % 2.0 < 1.5])
    elif case == "topic":
        path, args = _bad(tmp_path, "a.csv", rows), ["--topic", "vehicle_torque_setpoint"]
    else:
        path, args = _bad(tmp_path, "a.csv", rows), ["--td-step", "0.5"]
    rc = cli.main([path, "--out", str(tmp_path / "x.toml"), "--no-progress", *args])
    err = capsys.readouterr().err.strip().splitlines()
    assert rc == 2 and len(err) == 1, err
    assert __import__("re").search(match, err[0]), err[0]
    assert not (tmp_path / "x.toml").exists()


# ------------------------------------------------------------ autopilot logs as users have them

SCALE = (0.4, 0.4, 0.25)  # [N m per unit command]: what the fit's torque scales must find


@pytest.fixture(scope="module")
def flight():
    return _log(4e-3, 6.0, seed=1, sine=False)


def test_dataflash_reads_attitude_rates_outputs_and_the_airborne_part(flight, tmp_path):
    """An ArduPilot DataFlash log (tests/log_writers.py, from the format's document): ATT in
    centidegrees and yaw on 0..360, RATE in deg/s and normalised outputs, 1 s armed on the
    ground first. The reader gives the flight back on its own time base, cut at the airborne
    event or, without flight events, where the throttle leaves idle."""
    for events in (True, False):
        path = tmp_path / f"flight_{events}.bin"
        write_dataflash(path, flight, SCALE, t_boot=3.0, takeoff=1.0, events=events)
        log = flightlog.read(path)
        assert log.normalised and log.span == pytest.approx((3.0, 9.0))
        n = len(flight["t"])
        np.testing.assert_allclose(log.t, flight["t"] + 3.0, atol=1e-6)
        np.testing.assert_allclose(log.Theta, flight["Theta"], atol=math.radians(0.006))  # centidegrees
        np.testing.assert_allclose(log.omega, flight["omega"], rtol=1e-6, atol=1e-7)
        np.testing.assert_allclose(log.u * SCALE, flight["u"], rtol=1e-6, atol=1e-9)
        assert len(log.t_u) == n and log.notes == ()


def test_older_px4_and_ardupilot_logs_fit_through_the_cli(flight, tmp_path):
    """The command end to end on the two autopilots' logs of one flight (J given, normalised
    commands): ArduPilot at the loop's rate recovers the torque scales, Ta and td; an older
    PX4 whose logger wrote the commands at 50 Hz (every 5th sample of the 250 Hz loop), the
    attitude at 125 Hz and dropped out for 0.3 s says where its rates came from, what it cut,
    and that 20 ms between commands cannot place td on a 5 ms grid: td's interval is widened
    to +-10 ms around the estimate and holds the truth."""
    J = [str(v) for v in TRUTH["J"]]
    bin_, ulg = tmp_path / "flight.bin", tmp_path / "old_px4.ulg"
    write_dataflash(bin_, flight, SCALE)
    write_px4_ulog(ulg, flight, SCALE, command_every=5, attitude_every=2, gap=(1.0, 1.3))
    out = tmp_path / "ardupilot.toml"
    _identify_cli(bin_, "--J", *J, "--td-max", "0.06", "--no-sinusoid", "--out", out)
    est = _fit_json(out)["estimates"]
    for ax, s in zip(("phi", "theta", "psi"), SCALE):
        assert est[f"torque_scale_{ax}"]["value"] == pytest.approx(s, rel=0.01)
    assert est["Ta"]["value"] == pytest.approx(TRUTH["Ta"], rel=0.02)
    assert est["td"]["value"] == pytest.approx(TRUTH["td"]) and est["td"]["determined"]
    out = tmp_path / "px4.toml"
    stdout = _identify_cli(ulg, "--J", *J, "--td-max", "0.08", "--no-sinusoid", "--out", out)
    fit = _fit_json(out)
    notes = "\n".join(fit["notes"])
    assert "body rates from vehicle_attitude" in notes and "note: body rates" in stdout
    assert "the log drops out at 1.98-2.32 s (commands, attitude, rates): fitted 2.32-7.00 s" in notes
    assert "logged at 50 Hz (every 20 ms)" in notes
    td = fit["estimates"]["td"]
    assert td["hi"] - td["lo"] >= 0.02 - 1e-9 and td["lo"] <= TRUTH["td"] <= td["hi"], td
    for ax, s in zip(("phi", "theta", "psi"), SCALE):
        assert fit["estimates"][f"torque_scale_{ax}"]["value"] == pytest.approx(s, rel=0.03)


@pytest.mark.slow
def test_a_log_the_model_does_not_fit_says_so(tmp_path):
    """An airframe with what the model lacks (reference_solver.SampledFlight): rate damping
    0.01 N m s/rad on every axis, a yaw torque that saturates 9 % of the time, a 3 deg/s 70 Hz
    vibration on the gyro; 12 s at 200 Hz. The fit must say that its residuals are not the
    sensors' noise (Ljung-Box), take its intervals from the segment sandwich, and report no
    sinusoid (mismatch leaves torques at the manoeuvre's frequencies that a sinusoid would fit:
    without the test it reported one on every axis). It fits the rate damping (the truth within
    3 standard errors on every axis) and the yaw torque limit (no limit found on roll and pitch,
    which have none), and with them every interval of J, Ta and td holds the truth (left out, J
    came out 2-13 % high and Ta 15 % low, each outside its interval: benchmarks/identify_mismatch.py)."""
    fl = SampledFlight(**TRUTH, period=5e-3, seed=5, damping=(0.01,) * 3, torque_limit=(np.inf, np.inf, 0.17),
                       vibration=(math.radians(3.0), 70.0)).fly(12.0)  # fmt: skip
    assert 0.05 < np.mean(np.abs(fl["u"][:, 2]) > 0.17) < 0.1
    write_log_csv(tmp_path / "mismatch.csv", fl)
    out = tmp_path / "mismatch.toml"
    stdout = _identify_cli(tmp_path / "mismatch.csv", "--td-max", "0.06", "--segment", "0.5", "--out", out)
    fit = _fit_json(out)
    assert not fit["whiteness"]["white"] and fit["intervals"] == "sandwich"
    assert max(fit["whiteness"]["ljung_box_over_lags"].values()) > 100 * idf.WHITE_LIMIT
    assert "residuals are NOT the sensors' noise" in stdout and "segment sandwich (cluster-robust over 24" in stdout
    e = fit["estimates"]
    assert not any(e[f"tau_sin_amp_{a}"]["determined"] for a in idf.AXES if f"tau_sin_amp_{a}" in e)
    assert fit["rate_damping"] and fit["torque_limit"] and "a rate damping (-c omega" in stdout
    for a in idf.AXES:
        c = e[f"rate_damping_{a}"]
        assert c["determined"] and abs(c["value"] - 0.01) < 3 * c["std"], c
    L = e["torque_limit_psi"]
    assert L["determined"] and L["lo"] <= 0.17 <= L["hi"] and L["value"] == pytest.approx(0.17, rel=0.02), L
    assert not e["torque_limit_phi"]["determined"] and not e["torque_limit_theta"]["determined"]
    truths = {**{f"J_{a}": J for a, J in zip(idf.AXES, TRUTH["J"])}, "Ta": TRUTH["Ta"], "td": TRUTH["td"]}
    for k, truth in truths.items():
        assert e[k]["lo"] <= truth * (1 + 1e-9) and truth * (1 - 1e-9) <= e[k]["hi"], (k, e[k])
    assert "a torque limit was fitted" in out.read_text() and "psi 0.17" in out.read_text()
    tables = tomllib.loads(out.read_text())
    assert "disturbance" not in tables and "residuals are NOT the sensors' noise" in out.read_text()
