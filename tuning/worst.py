#!/usr/bin/env python3
"""worst.py: the worst airframe of the population for given gains, found by search (see --help).

The command-line logic lives in dsude_jax/cli/worst.py so that `pip install`
also provides it as the console command `dsude-worst`.
"""

import os
import sys

sys.path.insert(0, os.path.join(os.path.dirname(os.path.abspath(__file__)), ".."))

from dsude_jax.cli.worst import main  # noqa: E402

if __name__ == "__main__":
    raise SystemExit(main())
