"""Writes tests/data/reference_metrics.json: the independent solver's metrics for the
cases of test_reference.CASES (`python tests/make_reference.py`, about 3 minutes).

The suite compares the simulator against this file instead of integrating the five
20 s cases again in every run; the file records the solver's source hash and each
case's specification, and the test refuses a file that no longer matches them.
"""

from __future__ import annotations

import hashlib
import json
import os
import sys

HERE = os.path.dirname(os.path.abspath(__file__))
PATH = os.path.join(HERE, "data", "reference_metrics.json")
SOLVER = os.path.join(HERE, "reference_solver.py")


def solver_sha256() -> str:
    with open(SOLVER, "rb") as f:
        return hashlib.sha256(f.read()).hexdigest()


def spec(name: str) -> dict:
    """A case as plain data: what the solver is given (gains, controller, loop overrides, method)."""
    import numpy as np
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


def main() -> int:
    import platform

    import scipy
    from test_reference import CASES, reference

    cases = {}
    for name in CASES:
        rms, peak = reference(name)
        cases[name] = {"spec": spec(name), "rms": [float(v) for v in rms], "peak": [float(v) for v in peak]}
        print(f"{name}: rms {cases[name]['rms']}, peak {cases[name]['peak']}", flush=True)
    out = {
        "command": "python tests/make_reference.py",
        "solver_sha256": solver_sha256(),
        "scipy": scipy.__version__,
        "python": platform.python_version(),
        "cases": cases,
    }
    with open(PATH, "w") as f:
        json.dump(out, f, indent=1)
        f.write("\n")
    print(f"wrote {os.path.relpath(PATH)}")
    return 0


if __name__ == "__main__":
    sys.path.insert(0, HERE)
    raise SystemExit(main())
