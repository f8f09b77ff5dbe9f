"""identify.py on logs of airframes that have what its model lacks, with and without the
nuisance terms (a rate damping, a torque limit) it tries where the residuals are not white.

The logs are ``tests/reference_solver.SampledFlight``'s (the plant and actuator integrated by
DOP853, flown by a cascaded PID on noisy sensors: neither the loop nor the integrator is the
fit's), of the test suite's airframe (J 0.05 / 0.062 / 0.09, Ta 70 ms, td 30 ms) with:

- ``damping``: a rate damping of 0.01 N m s/rad on every axis, 20 s at 200 Hz;
- ``saturation``: a yaw torque limit of 0.17 N m (the log records the command asked), 20 s;
- ``mismatch 12 s`` and ``mismatch 30 s``: both, and a 3 deg/s 70 Hz vibration on the gyro
  (the test suite's mismatch log, and a longer one at 250 Hz).

For each, the fit with the nuisances (the default) and with ``nuisances=False``
(``--no-nuisances``): each estimate's error and whether its 95 % interval holds the truth, the
damping and the torque limits found, the residuals' largest Ljung-Box statistic. Writes
benchmarks/results/identify_mismatch.json and prints the table docs/airframes.md shows. Needs
the test extras (scipy). About 10 min on 2 cores.

    python benchmarks/identify_mismatch.py
"""

from __future__ import annotations

import argparse
import math
import os
import sys
import tempfile

import numpy as np

HERE = os.path.dirname(os.path.abspath(__file__))
ROOT = os.path.dirname(HERE)
TRUTH = dict(J=(0.05, 0.062, 0.09), Ta=0.07, td=0.03, tau_d=(0.02, -0.012, 0.006))
VIBRATION = (math.radians(3.0), 70.0)
SAT = (np.inf, np.inf, 0.17)
CASES = {
    "damping": (dict(period=5e-3, damping=(0.01,) * 3), 20.0, 1.0),
    "saturation": (dict(period=5e-3, torque_limit=SAT), 20.0, 1.0),
    "mismatch 12 s": (dict(period=5e-3, damping=(0.01,) * 3, torque_limit=SAT, vibration=VIBRATION), 12.0, 0.5),
    "mismatch 30 s": (dict(period=4e-3, damping=(0.01,) * 3, torque_limit=SAT, vibration=VIBRATION), 30.0, 1.0),
}
PARAMS = {
    "J_phi": TRUTH["J"][0],
    "J_theta": TRUTH["J"][1],
    "J_psi": TRUTH["J"][2],
    "Ta": TRUTH["Ta"],
    "td": TRUTH["td"],
}


def fit_case(name: str, folder: str, nuisances: bool) -> dict:
    from reference_solver import SampledFlight, write_log_csv

    from dsude_jax import flightlog
    from dsude_jax.studies import identify as idf

    kw, T, segment = CASES[name]
    path = os.path.join(folder, name.replace(" ", "_") + ".csv")
    if not os.path.exists(path):
        write_log_csv(path, SampledFlight(**TRUTH, **kw, seed=5).fly(T))
    fit = idf.identify(flightlog.read(path), segment=segment, td_max=0.06, nuisances=nuisances)
    e = fit.estimates
    row = {
        k: dict(
            value=e[k].value,
            lo=e[k].lo,
            hi=e[k].hi,
            error=e[k].value / truth - 1.0,
            holds=bool(e[k].lo <= truth * (1 + 1e-9) and truth * (1 - 1e-9) <= e[k].hi),
        )
        for k, truth in PARAMS.items()
    }
    row["rate_damping"] = [e[f"rate_damping_{a}"].value for a in idf.AXES] if fit.damping else None
    row["torque_limit"] = (
        [e[f"torque_limit_{a}"].value if e[f"torque_limit_{a}"].determined else None for a in idf.AXES]
        if fit.limit
        else None
    )
    row["ljung_box_max"] = max(fit.whiteness.values())
    row["white"], row["intervals"] = fit.white, fit.intervals
    return row


def table(results: dict) -> str:
    head = "| log | damping c [N m s/rad] | torque limit [N m] | " + " | ".join(PARAMS) + " | residuals |"
    lines = [head, "|" + "---|" * (len(PARAMS) + 4)]
    for name, rows in results.items():
        for key in ("with", "without"):
            r = rows[key]
            c = "-" if r["rate_damping"] is None else " / ".join(f"{v:.4f}" for v in r["rate_damping"])
            lim = (
                "-"
                if r["torque_limit"] is None
                else " / ".join("-" if v is None else f"{v:.3f}" for v in r["torque_limit"])
            )
            cells = [f"{100 * r[k]['error']:+.1f} %" + ("" if r[k]["holds"] else " (outside)") for k in PARAMS]
            res = "white" if r["white"] else f"not white (Q/20 {r['ljung_box_max']:.3g}), {r['intervals']}"
            lines.append(
                f"| {name}{'' if key == 'with' else ', --no-nuisances'} | {c} | {lim} | "
                + " | ".join(cells)
                + f" | {res} |"
            )
    return "\n".join(lines)


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--cases", nargs="+", choices=list(CASES), default=list(CASES))
    ap.add_argument("--no-save", action="store_true", help="print only")
    args = ap.parse_args(argv)
    sys.path[:0] = [HERE, os.path.join(ROOT, "tests"), ROOT]
    from provenance import provenance, save

    origin = provenance()
    results = {}
    with tempfile.TemporaryDirectory() as folder:
        for name in args.cases:
            results[name] = {key: fit_case(name, folder, key == "with") for key in ("with", "without")}
            print(f"{name}: done", flush=True)
    print(table(results))
    if not args.no_save:
        save("identify_mismatch", dict(truth=TRUTH, cases=results, table=table(results)), origin)
    return 0


if __name__ == "__main__":
    sys.exit(main())
