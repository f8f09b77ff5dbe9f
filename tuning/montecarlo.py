#!/usr/bin/env python3
"""montecarlo.py: Monte Carlo robustness runs of given gains (see --help).

The command-line logic lives in dsude_jax/cli/montecarlo.py so that `pip install`
also provides it as the console command `dsude-montecarlo`.
"""

import os
import sys

sys.path.insert(0, os.path.join(os.path.dirname(os.path.abspath(__file__)), ".."))

from dsude_jax.cli.montecarlo import main  # noqa: E402

if __name__ == "__main__":
    raise SystemExit(main())
