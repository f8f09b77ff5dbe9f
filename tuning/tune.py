#!/usr/bin/env python3
"""tune.py: tune DSUDE gains by gradient descent through the simulator (see --help).

The command-line logic lives in dsude_jax/cli/tune.py so that `pip install`
also provides it as the console command `dsude-tune`.
"""

import os
import sys

# Before numpy loads OpenBLAS: the tuner's linear checks (numpy eigenvalues) run while
# JAX simulates (dsude_jax.studies.tuning.Tuner.step), and OpenBLAS's own threads spin against
# XLA's (a paper-preset step takes up to 1.5x as long: benchmarks/dev/tune_step.py). A value
# you set wins.
os.environ.setdefault("OPENBLAS_NUM_THREADS", "1")
sys.path.insert(0, os.path.join(os.path.dirname(os.path.abspath(__file__)), ".."))

from dsude_jax.cli.tune import main  # noqa: E402

if __name__ == "__main__":
    raise SystemExit(main())
