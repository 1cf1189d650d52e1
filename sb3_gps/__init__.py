"""sb3-gps: guided policy search and local inverse optimal control for Gymnasium and Stable-Baselines3."""

from importlib.metadata import PackageNotFoundError, version

import gymnasium as gym

try:
    __version__ = version("sb3-gps")
except PackageNotFoundError:  # running from a source tree that was not installed
    __version__ = "0.0.0"

# Every env of the package: ``import sb3_gps`` (which importing any of its modules runs first) registers them, so
# ``gym.make("sb3_gps/PlanarNavigation-v0")`` works. The entry points are strings, so registering imports no env
# module; a new env is one more line here.
ENV_ENTRY_POINTS: dict[str, str] = {
    "sb3_gps/PlanarNavigation-v0": "sb3_gps.envs.navigation:PlanarNavigationEnv",
    "sb3_gps/RobotArm-v0": "sb3_gps.envs.arm:RobotArmEnv",
}


def _register_envs() -> None:
    """Register every env of ``ENV_ENTRY_POINTS`` with Gymnasium, skipping the ids it already has.

    Skipping keeps a re-import (``importlib.reload``) from overriding them, which Gymnasium warns about.
    """
    for env_id, entry_point in ENV_ENTRY_POINTS.items():
        if env_id not in gym.registry:
            gym.register(id=env_id, entry_point=entry_point)


_register_envs()

from sb3_gps.algos import ISGPS, ConstrainedGPS, VariationalGPS  # noqa: E402  (after __version__, which it does not need)

__all__ = ["ISGPS", "ConstrainedGPS", "VariationalGPS", "__version__"]
