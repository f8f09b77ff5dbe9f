"""Builds and executes notebooks/monte_carlo.ipynb (needs nbformat, nbclient, ipykernel).

python notebooks/make_monte_carlo.py [--small]
"""

import argparse
import os

from _build import build_and_run

CELLS = [
    (
        "md",
        """# How robust are the paper's gains? A Monte Carlo comparison

The paper shows one airframe per run. Here four controllers meet the *same* population of
uncertain airframes: DSUDE with the paper's Table 1 gains, DSUDE with its "smaller parameters"
(Table 3), the reduced RDSUDE (Table 1, no actuator loop), and DSUDE with the gains `tune.py`
found on the nominal airframe (`docs/tuned_gains.json`). Every airframe draws its inertia,
actuator lag and dead time, constant, sinusoidal and band-limited disturbance torques, actuator
bias, sensor noise, initial state and torque / slew limits from `dsude_jax.studies.uncertainty`'s
documented defaults; the controllers keep the nominal model and see noisy measurements.
Sensor noise is redrawn every 5 ms whatever dt a controller runs at, so all four see the same
noise realization. A run *fails* when it diverges, leaves the Euler-angle domain, or its error
still exceeds 20 deg after 5 s.""",
    ),
    (
        "code",
        """import dsude_jax as dj
from dsude_jax import montecarlo as mc
from dsude_jax import uncertainty as U
from dsude_jax.cli import montecarlo_report as mc_report
from dsude_jax.model.controllers import PIDGains

dj.runtime.configure(cpu_flags=True, compilation_cache=True)  # XLA CPU options, compilation cache
sc = dj.paper_scenario(noise_period=5e-3, **SC_KW)
pop = U.default_population()
for d in pop.describe():
    print(d)
tuned = dj.DSUDEGains.load("../docs/tuned_gains.json")
configs = [
    mc.Config("Table 1", dj.DSUDEGains.table1()),
    mc.Config("Table 3", dj.DSUDEGains.table3()),
    mc.Config("RDSUDE", dj.DSUDEGains.table1(), "rdsude"),
    mc.Config("tuned", tuned),
    mc.Config("BSUDE", dj.DSUDEGains.table1(), "bsude"),
    mc.Config("PID", PIDGains.default(), "pid"),
]
for c in configs:
    print(f"{c.name}: dt = {mc.resolve_dt(sc, c, pop) * 1e3:g} ms")""",
    ),
    (
        "code",
        """res = mc.run(sc, configs, pop, N, seed=0)
summary = mc.summarize(res, peak_limit_deg=20.0)
print(mc_report.format_table(summary))""",
    ),
    (
        "md",
        """Table 3 needs a ten times finer step (its 1 ms filters) and is the most accurate on the
nominal airframe, but it is the one that fails under this population: its dynamic-surface filters
(Ts2 = Ts3 = 1 ms) pass the sensor noise through two near-differentiators, and its critical dead
time is close to the population's range. The figures: CDFs of the RMS and of the late peak per
channel (curves end below 1 by the failure rate), then the failure rate and the median RMS
binned along the parameters that matter most.""",
    ),
    (
        "code",
        """import tempfile

from IPython.display import Image, display

tmp = tempfile.mkdtemp()
for path in mc_report.plots(res, summary, tmp):
    display(Image(filename=path))""",
    ),
    (
        "md",
        """## Which uncertainty hurts? The same population without sensor noise

Setting the sensor noise to zero leaves every other draw unchanged (each sampler has its own key),
so this isolates the effect of sensor noise on the same airframes. Its sampler is kept, at zero
std, rather than dropped: the batch then has the same fields, and the programs compiled above run
again instead of compiling anew (the results are the same bit for bit as without the sampler).""",
    ),
    (
        "code",
        """quiet = U.Population(
    tuple(U.SensorNoise(Theta=0.0, omega=0.0) if isinstance(c, U.SensorNoise) else c for c in pop.components)
)
res_q = mc.run(sc, configs, quiet, N, seed=0)
summary_q = mc.summarize(res_q, peak_limit_deg=20.0)
print(mc_report.format_table(summary_q))
for name in summary["configs"]:
    a, b = summary["configs"][name], summary_q["configs"][name]
    print(f"{name}: failure rate {a['failure_rate']:.1%} with sensor noise, {b['failure_rate']:.1%} without")""",
    ),
    (
        "md",
        """## The worst cases, with the parameters that produced them""",
    ),
    (
        "code",
        """for name in summary["configs"]:
    w = summary["configs"][name]["worst"][0]
    keep = {k: round(v, 4) for k, v in w["params"].items() if k in ("td", "Ta") or k.startswith("J[")}
    print(f"{name}: sample {w['index']}, {w['status']}, peak {w['peak_deg']}, {keep}")
c = summary["configs"]["Table 3"]["sensitivity"]["td"]
print("Table 3 failure rate per td bin:", [(round(b["low"], 3), round(b["rate"], 2)) for b in c["bins"]])""",
    ),
    (
        "md",
        """Reading the results (the printed tables are the evidence; the prose only points at them):
Table 1 keeps every run bounded and close to its nominal accuracy. Back-stepping UDE with the
same gains also stays bounded in this population (its dead times stay below what it tolerates,
`benchmarks/bsude_vs_dsude.py`), with larger late peaks. RDSUDE, which ignores the actuator,
has a heavy tail in roll. Table 3 fails mostly through sensor noise: without it the failure
rate drops by an order of magnitude. The two sets tuned for the nominal airframe only, the
DSUDE `tuned` gains and the tuned PID (`PIDGains.default()`, the most accurate of all on the
nominal airframe), trade robustness for nominal accuracy: they fail in a fifth and in half of
the runs, the PID's failures independent of the sensor noise. Tuning for the population
instead is `tune.py --set tuning.robust=K` (mean or CVaR over K sampled airframes).""",
    ),
]


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("--small", action="store_true", help="32 airframes, 4 s horizon (for the test suite)")
    ap.add_argument("--out", default=os.path.join(os.path.dirname(__file__), "monte_carlo.ipynb"))
    args = ap.parse_args()
    n = 32 if args.small else 2000
    # The small mode (test suite) also shortens the horizon; the committed notebook runs the paper's 20 s.
    kw = "dict(T=4.0, rms_window=(3.0, 4.0), peak_after=2.0)" if args.small else "{}"
    first = ("code", f'N = {n}  # sampled airframes\nSC_KW = {kw}  # scenario overrides\nprint(N, "airframes", SC_KW)')
    build_and_run([CELLS[0], first, *CELLS[1:]], args.out, timeout=1200)


if __name__ == "__main__":
    main()
