#!/usr/bin/env python3
"""tune.py: tune DSUDE gains by gradient descent through the simulator (see --help).

The command-line logic lives in dsude_jax/cli/tune.py so that `pip install`
also provides it as the console command `dsude-tune`.
"""

import os
import sys

sys.path.insert(0, os.path.join(os.path.dirname(os.path.abspath(__file__)), ".."))

from dsude_jax.cli.tune import main  # noqa: E402

if __name__ == "__main__":
    raise SystemExit(main())
