#!/usr/bin/env python3
"""identify.py: an airframe file from a flight log (see --help).

The command-line logic lives in dsude_jax/cli/identify.py so that `pip install`
also provides it as the console command `dsude-identify`.
"""

import os
import sys

sys.path.insert(0, os.path.join(os.path.dirname(os.path.abspath(__file__)), ".."))

from dsude_jax.cli.identify import main  # noqa: E402

if __name__ == "__main__":
    raise SystemExit(main())
