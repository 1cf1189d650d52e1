"""``python -m sb3_gps.bench``: the benchmark CLI (:mod:`sb3_gps.bench.cli`)."""

import sys

from sb3_gps.bench.cli import main

sys.exit(main())
