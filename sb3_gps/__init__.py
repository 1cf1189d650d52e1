"""sb3-gps: guided policy search and local inverse optimal control for Gymnasium and Stable-Baselines3."""

# Every env of the package is registered here, so ``import sb3_gps`` (which importing any of its modules runs
# first) is all ``gym.make("sb3_gps/...")`` needs; the entry points are strings, so no env module is imported.
from sb3_gps._registration import ENV_ENTRY_POINTS, register_envs
from sb3_gps._version import __version__

register_envs()

from sb3_gps.algos import (  # noqa: E402  (after register_envs())
    ISGPS,
    TBDP,
    ConstrainedGPS,
    CostWeighted,
    DAgger,
    MPCGuidedGPS,
    PolicyGradient,
    VariationalGPS,
)

__all__ = [
    "ENV_ENTRY_POINTS",
    "ISGPS",
    "TBDP",
    "ConstrainedGPS",
    "CostWeighted",
    "DAgger",
    "MPCGuidedGPS",
    "PolicyGradient",
    "VariationalGPS",
    "__version__",
    "register_envs",
]
