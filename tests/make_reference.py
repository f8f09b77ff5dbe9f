"""Writes tests/data/reference_metrics.json: the independent solver's results for the
cases of test_reference.CASES and for the solver runs the test modules list in SOLVER_RUNS
(`python tests/make_reference.py`, about 4 minutes).

The suite compares the simulator against this file instead of integrating the solver in
every run; the file records the solver's source hash and each case's specification (for a
solver run, the specification is what is integrated), and the suite refuses a file that no longer
matches them.
"""

from __future__ import annotations

import hashlib
import json
import os
import re
import sys

import numpy as np

HERE = os.path.dirname(os.path.abspath(__file__))
PATH = os.path.join(HERE, "data", "reference_metrics.json")
SOLVER = os.path.join(HERE, "reference_solver.py")


def solver_sha256() -> str:
    with open(SOLVER, "rb") as f:
        return hashlib.sha256(f.read()).hexdigest()


def spec(name: str) -> dict:
    """A case as plain data: what the solver is given (gains, controller, loop overrides, method)."""
    from test_reference import CASES, method

    gains, controller, _, ref_kw = CASES[name]
    plain = lambda v: np.asarray(v, float).tolist()  # noqa: E731
    return {
        "gains": {k: plain(v) for k, v in gains._asdict().items()},
        "controller": controller,
        "loop": {k: (plain(v) if not isinstance(v, str) else v) for k, v in ref_kw.items()},
        "method": method(name),
    }


def load() -> dict:
    with open(PATH) as f:
        return json.load(f)


def runs() -> dict:
    """Every stored solver run beyond CASES: name -> its specification (plain data), from the
    test modules that compare with it."""
    from test_noise_limits import SOLVER_RUNS as limits
    from test_reference import SOLVER_RUNS as reference

    return {**reference, **limits}


def stored_run(name: str) -> dict:
    """A run's stored results, refused (with the command to rewrite them) when its
    specification or the solver changed since they were written."""
    data = load()
    run = data["runs"].get(name)
    why = "the solver changed" if data["solver_sha256"] != solver_sha256() else None
    if run is None or run["spec"] != runs()[name]:
        why = f"the run {name!r} changed"
    if why:
        raise AssertionError(f"{why}: run python tests/make_reference.py")
    return {k: np.asarray(v) for k, v in run["result"].items()}


def integrate(spec: dict) -> dict:
    """One solver run from its specification: the loop (a ``tau_d`` given as a dict is the
    per-channel sinusoid const + amp sin(2 pi freq t + phase)), the tolerances, and what it
    reports: "metrics" (RMS 14-16 s and peak after 5 s), "overshoot" (the largest |e| after e
    first changes sign, on a 4 kHz grid) or "error" (the error at ``spec["t"]``)."""
    from reference_solver import Loop

    loop = {k: (np.asarray(v, float) if isinstance(v, list) else v) for k, v in spec["loop"].items()}
    if isinstance(loop.get("tau_d"), dict):
        c, a, f, ph = (np.asarray(loop["tau_d"][k]) for k in ("const", "amp", "freq", "phase"))
        loop["tau_d"] = lambda t: c + a * np.sin(2 * np.pi * f * t + ph)
    gains = {k: np.asarray(v, float) for k, v in spec["gains"].items()}
    solved = Loop(gains, **loop).solve(**spec["solve"])
    out = {}
    if "metrics" in spec["report"]:
        out["rms"], out["peak"] = solved.metrics()
    if "overshoot" in spec["report"]:
        T = spec["solve"].get("T", 20.0)
        e = solved.error(np.linspace(0.0, T, int(T * 4000) + 1))
        over = []
        for c in range(3):  # the whole run where e(0) = 0
            s0 = np.sign(e[0, c]) if abs(e[0, c]) > 1e-9 else 0.0
            k = 0 if s0 == 0 else int(np.argmax(e[:, c] * s0 < 0))
            over.append(np.abs(e[k:, c]).max())
        out["overshoot"] = over
    if "error" in spec["report"]:
        out["error"] = solved.error(np.linspace(*spec["t"]))
    return {k: np.asarray(v, float).tolist() for k, v in out.items()}


def main() -> int:
    import platform

    import scipy
    from test_reference import CASES, reference

    cases = {}
    for name in CASES:
        rms, peak = reference(name)
        cases[name] = {"spec": spec(name), "rms": [float(v) for v in rms], "peak": [float(v) for v in peak]}
        print(f"{name}: rms {cases[name]['rms']}, peak {cases[name]['peak']}", flush=True)
    stored = {}
    for name, run in runs().items():
        stored[name] = {"spec": run, "result": integrate(run)}
        print(f"{name}: {', '.join(stored[name]['result'])}", flush=True)
    out = {
        "command": "python tests/make_reference.py",
        "solver_sha256": solver_sha256(),
        "scipy": scipy.__version__,
        "python": platform.python_version(),
        "cases": cases,
        "runs": stored,
    }
    text = json.dumps(out, indent=1)
    # each innermost list of numbers on one line (an error trajectory: a line per time)
    text = re.sub(r"\[\s+([^\[\]{}\"]*?)\s+\]", lambda m: "[" + " ".join(m.group(1).split()) + "]", text)
    with open(PATH, "w") as f:
        f.write(text + "\n")
    print(f"wrote {os.path.relpath(PATH)}")
    return 0


if __name__ == "__main__":
    sys.path.insert(0, HERE)
    raise SystemExit(main())
