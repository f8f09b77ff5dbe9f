"""Where benchmark results go: one JSON file per benchmark under benchmarks/results/, with the
command, date, machine and versions beside the figures (``benchmarks/report.py`` renders them)."""

from __future__ import annotations

import datetime
import json
import os
import platform
import sys

DIR = os.path.join(os.path.dirname(os.path.abspath(__file__)), "results")


# What a benchmark writes (its results, the pages and figures rendered from them): a change there
# is not a change of what is measured, so a second benchmark run after a first is still clean.
OUTPUTS = ("benchmarks/results", "docs")


def commit(root: str | None = None) -> str:
    """The checkout's commit (short hash), "+changes" where tracked files other than
    ``OUTPUTS`` differ from it; ``root``: another checkout's (default this one's)."""
    import subprocess

    root = root or os.path.dirname(DIR)
    try:
        head = subprocess.run(["git", "rev-parse", "--short", "HEAD"], cwd=root, capture_output=True, text=True)
        outside = [f":(top,exclude){p}" for p in OUTPUTS]
        dirty = subprocess.run(
            ["git", "status", "--porcelain", "--untracked-files=no", "--", ":(top)", *outside],
            cwd=root,
            capture_output=True,
        )
    except OSError:
        return "unknown (no git)"
    if head.returncode:
        return "unknown (not a git checkout)"
    return head.stdout.strip() + ("+changes" if dirty.stdout.strip() else "")


def cpu() -> str:
    """The processor, as far as the OS names it: the model, its family (AMD's EPYC generations
    share one model name) and whether it has AVX-512, which XLA's CPU code and the BLAS use
    where it exists, so that the same code's timings and its float rounding differ between
    two machines of one label."""
    try:
        with open("/proc/cpuinfo") as f:
            info = f.read()
    except OSError:
        return platform.processor() or "unknown CPU"
    field = {}
    for line in info.split("\n\n")[0].splitlines():
        key, _, value = line.partition(":")
        field[key.strip()] = value.strip()
    isa = "AVX-512" if "avx512f" in field.get("flags", "").split() else "no AVX-512"
    return f"{field.get('model name', 'unknown CPU')}, family {field.get('cpu family', '?')}, {isa}"


def provenance() -> dict:
    """The command that ran, at which commit, when, where and on what."""
    import jax
    import jaxlib
    import numpy

    return dict(
        command="python " + " ".join([os.path.relpath(sys.argv[0])] + sys.argv[1:]),
        commit=commit(),
        date=datetime.date.today().isoformat(),
        machine=f"{platform.machine()}, {os.cpu_count()} CPUs ({cpu()}), {platform.system()}",
        versions=f"python {platform.python_version()}, jax {jax.__version__}, jaxlib {jaxlib.__version__}, "
        f"numpy {numpy.__version__}",
    )


def save(name: str, data: dict, origin: dict | None = None) -> str:
    """Write ``data`` with its provenance (``origin``: taken when the run started; default now)
    to benchmarks/results/<name>.json; returns the path."""
    os.makedirs(DIR, exist_ok=True)
    path = os.path.join(DIR, f"{name}.json")
    origin = origin or provenance()  # before the file is opened: an emptied result file is a change
    with open(path, "w") as f:
        json.dump({**origin, **data}, f, indent=1)
        f.write("\n")
    print(f"wrote {os.path.relpath(path)}")
    return path
