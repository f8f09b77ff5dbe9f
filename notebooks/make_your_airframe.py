"""Builds and executes notebooks/your_airframe.ipynb (needs nbformat, nbclient, ipykernel).

python notebooks/make_your_airframe.py [--small]
"""

import argparse
import json
import os

from _build import build_and_run

MD_TARGETS = """The targets are the report's verdict on the tuned gains, each naming the check behind it.
Where the worst-case search or the robust loop's own airframes break the gains, the target reads
NOT MET, `tune.py` warns, and the report says where in the box the failures lie (the coordinates
at their worse end) and whether a slower loop would fly them: the part of the population to
narrow, or the hardware to change (a torque or slew limit, the dead time), before these
gains fly. Gains with a NOT MET are not verified, whatever the Monte Carlo check says."""

CELLS = [
    (
        "md",
        """# Your own drone: identify its airframe from a flight log, tune for it, check it

The loop a user with their own quadrotor runs, end to end (docs/airframes.md):

1. `tuning/identify.py LOG --out my_quad.toml`: fit J, the actuator lag Ta, the dead time td
   and the disturbance torques to a flight they already logged, with any controller;
2. `tuning/tune.py --airframe my_quad.toml` (here its library call, `dsude_jax.tune.run`):
   gains for that airframe and the uncertainty the fit leaves, inside (55);
3. `tuning/montecarlo.py --airframe ... --gains ...`: how those gains hold up.

We have no real flight here, so the log comes from `tests/reference_solver.py`: the plant and
actuator integrated by DOP853 (not the simulator's integrator), flown by a cascaded PID sampled
at 200 Hz on noisy angle and rate measurements (0.1 deg, 0.5 deg/s). Neither the loop nor the
integrator is the one the fit uses. The drone is `examples/airframes/heavy_slow.toml`'s: a heavy
airframe with slow motors (Ta = 110 ms), 25 ms of dead time, a constant torque from an offset
centre of gravity and a 0.3 Hz torque from a swinging payload. The fit is not told any of it.""",
    ),
    (
        "code",
        """import json
import os
import subprocess
import sys
import tempfile
import tomllib

import numpy as np
from IPython.display import Image, display

sys.path.insert(0, os.path.join("..", "tests"))  # the independent solver the tests use
from reference_solver import SampledFlight, write_log_csv

with open("../examples/airframes/heavy_slow.toml", "rb") as f:
    heavy = tomllib.load(f)
nominal, dist = heavy["airframe"], heavy["disturbance"]
TRUTH = {
    "J": nominal["J"], "Ta": nominal["Ta"], "td": nominal["td"], "tau_d": nominal["tau_d"],
    "amp": dist["amp"], "freq": dist["freq"], "phase": dist["phase"],
}
work = tempfile.mkdtemp()
log_path = os.path.join(work, "my_quad_flight.csv")
flight = SampledFlight(**TRUTH, period=5e-3, seed=1)
log = flight.fly(LOG_SECONDS)
write_log_csv(log_path, log)
err = np.degrees(np.abs(log["Theta"] - log["Theta_d"]).max(0))
print(f"logged {log['t'][-1]:g} s at 200 Hz; the PID's largest tracking error {np.round(err, 1)} deg")""",
    ),
    (
        "md",
        """## 1. Identify

The fit drives the simulator's plant and actuator with the logged commands, cuts the log into
1 s segments that restart from a fitted state (a whole-flight open-loop run drifts), scans td
over its 5 ms grid and reports each estimate with a 95 % interval from the fit's Jacobian.""",
    ),
    (
        "code",
        """def run(*cmd):
    res = subprocess.run([sys.executable, *cmd], capture_output=True, text=True)
    if res.returncode:
        raise RuntimeError(res.stderr[-3000:])
    return res.stdout

airframe_path = os.path.join(work, "my_quad.toml")
# fit at dt = 1 ms, finer than the log's 5 ms (the default step would be the log's)
print(run("../tuning/identify.py", log_path, "--out", airframe_path, "--name", "my_quad", "--dt", "0.001",
          *IDENTIFY_ARGS, "--no-progress"))
display(Image(filename=os.path.join(work, "my_quad_fit.png")))""",
    ),
    (
        "md",
        """The recovered error of each parameter, against the truth the log was flown with:""",
    ),
    (
        "code",
        """with open(os.path.join(work, "my_quad_fit.json")) as f:
    fit = json.load(f)
est = fit["estimates"]
rows = [(f"J_{a}", TRUTH["J"][i]) for i, a in enumerate(("phi", "theta", "psi"))]
rows += [("Ta", TRUTH["Ta"]), ("td", TRUTH["td"])]
rows += [(f"tau_d_{a}", TRUTH["tau_d"][i]) for i, a in enumerate(("phi", "theta", "psi"))]
rows += [(f"tau_sin_amp_{a}", TRUTH["amp"][i]) for i, a in enumerate(("phi", "theta"))]
rows += [(f"tau_sin_freq_{a}", TRUTH["freq"][i]) for i, a in enumerate(("phi", "theta"))]
print(f"{'parameter':>16} {'truth':>9} {'estimate':>9} {'error':>8}  95% interval holds the truth")
for name, truth in rows:
    e = est[name]
    rel = (e["value"] - truth) / abs(truth) if truth else float("nan")
    print(f"{name:>16} {truth:9.4g} {e['value']:9.4g} {rel:+8.2%}  {e['lo'] <= truth <= e['hi']}")
print("not detected:", fit["sinusoid_not_detected"], "| undetermined:", fit["undetermined"])""",
    ),
    (
        "md",
        """The identified file holds the nominal model, the sinusoid found, the sensors' noise and
the fit's intervals as the uncertainty (widened to a floor: a fit's interval assumes white
residuals). What a log cannot tell, the user adds: here the motors' torque and slew limits and
the manoeuvre they fly, from heavy_slow.toml.""",
    ),
    (
        "code",
        """with open("../examples/airframes/heavy_slow.toml") as f:
    text = f.read()
limits = text[text.index("[limits]") : text.index("[sensors]")]
manoeuvre = text[text.index("[reference]") : text.index("[uncertainty]")]
with open(airframe_path, "a") as f:
    f.write("\\n# added by hand: the motors' limits and the manoeuvre\\n" + limits + manoeuvre)
print(open(airframe_path).read())""",
    ),
    (
        "md",
        """## 2. Tune for it

No `--gains` here (the PID that flew the log is not DSUDE), so the baseline is the paper's
Table 1; on this airframe it may fail the tuner's checks, and then the report says so and the
search starts from Table 1 on a slower time scale that passes them.""",
    ),
    (
        "code",
        """import dsude_jax as dj
from dsude_jax import tune

dj.runtime.configure(**dj.runtime.CLI)  # the command-line tools' process settings, before JAX runs
config = tune.TuneConfig.preset("paper", **TUNE)
run_dir = os.path.join(work, "run")
result = tune.run(config, airframe_path, out=run_dir)  # tune.py --airframe my_quad.toml, in this process
print(result.format())
print("targets not met:", [t.name for t in result.targets if not t.met] or "none")
display(Image(filename=os.path.join(run_dir, "response.png")))""",
    ),
    (
        "md",
        MD_TARGETS,
    ),
    (
        "md",
        """## 3. Check it

The report's Monte Carlo check above drew its airframes around the *identified* one. The drone
is the truth, though, so the last check draws around the true airframe
(`examples/airframes/heavy_slow.toml`, with its own uncertainty): gains tuned on what the fit
said, flown on what the drone is.""",
    ),
    (
        "code",
        """mc_dir = os.path.join(work, "mc_truth")
print(run("../tuning/montecarlo.py", "--airframe", "../examples/airframes/heavy_slow.toml",
          "--configs", "table1,tuned", "--gains", os.path.join(run_dir, "gains.json"),
          "--n", str(MC_N), *MC_ARGS, "--out", mc_dir, "--no-progress"))
display(Image(filename=os.path.join(mc_dir, "cdf.png")))""",
    ),
    (
        "md",
        """The two checks differ, and that is the point of running both. The report's check draws
around the *identified* airframe, with the uncertainty the fit left: intervals of a few per cent,
widened only to the identification's floor (J +-10 %, Ta x/ 1.2, td +-10 ms). The last check draws
from `heavy_slow.toml`'s `[uncertainty]`, which is wider on every axis (Ta x [0.8, 1.5], td 15-40 ms,
torque and slew limits down to 70-85 % with battery sag, larger torques): the range the drone
will fly in, not the one airframe it was on the day of the log. Gains tuned for the narrow
population can fail in the wide one more often than the baseline does. A log pins down today's
airframe; before tuning, widen the identified file's `[uncertainty]` to what the drone will meet.""",
    ),
]


def main():
    ap = argparse.ArgumentParser()
    small = "a 4 s log fit at its 5 ms step, 8 s flown, 3 tuning steps, 16 airframes (the test suite)"
    ap.add_argument("--small", action="store_true", help=small)
    ap.add_argument("--out", default=os.path.join(os.path.dirname(__file__), "your_airframe.ipynb"))
    args = ap.parse_args()
    if args.small:
        # 8 s flown of the airframe's 14 (its last step is at 7 s), the tuner's peak from 5 s
        short = ["--set", "scenario.T=8.0", "--set", "scenario.rms_window=[6.0, 8.0]",
                 "--set", "scenario.peak_after=5.0"]  # fmt: skip
        tune = dict(scenario=dict(T=8.0, rms_window=[6.0, 8.0], peak_after=5.0), switch_at=5.0, steps=3,
                    sample_steps=2, popsize=4, starts=2, population=3, check_n=16, worst_sims=0,
                    adversarial_rounds=0)  # fmt: skip
        # the fit at the log's own 5 ms step (the later --dt wins)
        first = (f'LOG_SECONDS = 4.0\nIDENTIFY_ARGS = ["--td-max", "0.04", "--dt", "0.005"]\n'
                 f"TUNE = {json.dumps(tune)}\nMC_ARGS = {json.dumps(short)}\nMC_N = 16")  # fmt: skip
    else:
        tune = dict(check_n=2000)  # the main job's settings, a 2,000-airframe check
        first = f"LOG_SECONDS = 8.0\nIDENTIFY_ARGS = []\nTUNE = {json.dumps(tune)}\nMC_ARGS = []\nMC_N = 2000"
    # the sizes go into the first code cell, after its imports (a cell of its own would print
    # nothing); lists as JSON, in the double quotes ruff format keeps
    kind, source = CELLS[1]
    anchor = 'with open("../examples/airframes/heavy_slow.toml", "rb") as f:'
    source = source.replace(anchor, first + "\n\n" + anchor, 1)
    build_and_run([CELLS[0], (kind, source), *CELLS[2:]], args.out, timeout=1800)


if __name__ == "__main__":
    main()
