"""sb3-gps: guided policy search and local inverse optimal control for Gymnasium and Stable-Baselines3."""

from importlib.metadata import PackageNotFoundError, version

try:
    __version__ = version("sb3-gps")
except PackageNotFoundError:  # running from a source tree that was not installed
    __version__ = "0.0.0"

# Every env of the package is registered here, so ``import sb3_gps`` (which importing any of its modules runs
# first) is all ``gym.make("sb3_gps/...")`` needs; the entry points are strings, so no env module is imported.
from sb3_gps._registration import ENV_ENTRY_POINTS, register_envs  # noqa: E402

register_envs()

from sb3_gps.algos import (  # noqa: E402  (after __version__, which it does not need)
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
