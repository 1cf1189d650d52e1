"""sb3-gps: guided policy search and local inverse optimal control for Gymnasium and Stable-Baselines3."""

from importlib.metadata import PackageNotFoundError, version

try:
    __version__ = version("sb3-gps")
except PackageNotFoundError:  # running from a source tree that was not installed
    __version__ = "0.0.0"

from sb3_gps._registration import register_envs  # noqa: E402
from sb3_gps.algos import ISGPS, ConstrainedGPS, VariationalGPS  # noqa: E402  (after __version__, which it does not need)

register_envs()  # `import sb3_gps` alone makes gym.make("sb3_gps/...") work

__all__ = ["ISGPS", "ConstrainedGPS", "VariationalGPS", "__version__"]
