"""Registers the package's Gymnasium envs (imported by ``sb3_gps/__init__.py``, so ``import sb3_gps`` suffices).

Entry points are strings: nothing is imported until ``gym.make`` builds an env.
"""

import gymnasium as gym

ENV_ENTRY_POINTS = {
    "sb3_gps/PlanarNavigation-v0": "sb3_gps.envs.navigation:PlanarNavigationEnv",
    "sb3_gps/RobotArm-v0": "sb3_gps.envs.arm:RobotArmEnv",
    "sb3_gps/Driving-v0": "sb3_gps.envs.driving.env:DrivingEnv",
}


def register_envs() -> None:
    """Register every env of :data:`ENV_ENTRY_POINTS` not registered yet (idempotent)."""
    for env_id, entry_point in ENV_ENTRY_POINTS.items():
        if env_id not in gym.registry:
            gym.register(id=env_id, entry_point=entry_point)
