"""Thesis §4.6.4 / Table 4.1 / Fig. 4.7: local IOC of three driving styles on ``sb3_gps/Driving-v0``.

The experiment lives in the package, :mod:`sb3_gps.bench.ioc_driving` (its docstring describes it and its
outputs), so that an installed ``sb3-gps[bench]`` runs it too, as ``sb3-gps-bench ioc-driving``. This script
and ``benchmarks/ioc_experiments.py driving`` run the same command with the same options::

    python benchmarks/ioc_driving.py [--styles ...] [--models gp linear] [--quick] [--out DIR] ...
"""

from __future__ import annotations

from sb3_gps.bench.ioc_driving import main

if __name__ == "__main__":
    main()
