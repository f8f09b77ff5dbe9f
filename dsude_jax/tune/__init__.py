"""The tune job as a library call: gains for an airframe, and the checks that say whether to fly them.

    from dsude_jax import tune

    config = tune.TuneConfig.preset("paper", check_n=2000)
    result = tune.run(config, "examples/airframes/heavy_slow.toml", out="runs/heavy")
    result.gains, result.targets, result.verified
    print(result.format())

Layout: ``config`` (``TuneConfig``, ``Tuning``, the presets), ``problem`` (the configuration
resolved against its airframe, the Tuner), ``baselines`` (the gain sets it is set against),
``robust`` (the robust loop), ``checks`` (the report's rows), ``result`` (``TuneResult``: the
targets, report.txt, report.json, gains.json's ``verified`` block), ``plots``, ``job`` (``run``).
``tuning/tune.py`` (dsude_jax/cli/tune.py) is this with a command line, a progress bar and Ctrl-C.
"""

from .config import PRESETS, TuneConfig, Tuning
from .job import run
from .problem import Event, Job, resolve
from .result import Target, TuneResult

__all__ = ["PRESETS", "Event", "Job", "Target", "TuneConfig", "TuneResult", "Tuning", "resolve", "run"]
