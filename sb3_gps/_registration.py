"""The package's Gymnasium envs, registered by ``import sb3_gps`` (``sb3_gps/__init__.py``); a new env is one more
line in :data:`ENV_ENTRY_POINTS`.

Entry points are strings: nothing is imported until ``gym.make`` builds an env.
"""

import gymnasium as gym

ENV_ENTRY_POINTS: dict[str, str] = {
    "sb3_gps/PlanarNavigation-v0": "sb3_gps.envs.navigation:PlanarNavigationEnv",
    "sb3_gps/RobotArm-v0": "sb3_gps.envs.arm:RobotArmEnv",
    "sb3_gps/Driving-v0": "sb3_gps.envs.driving.env:DrivingEnv",
    "sb3_gps/ThesisSwimmer-v0": "sb3_gps.envs.thesis_models:ThesisSwimmerEnv",
    "sb3_gps/ThesisHopper-v0": "sb3_gps.envs.thesis_models:ThesisHopperEnv",
    "sb3_gps/ThesisWalker2d-v0": "sb3_gps.envs.thesis_models:ThesisWalker2dEnv",
    # The same model; its default cost switches from walking to prancing (sb3_gps.costs.phased).
    "sb3_gps/ThesisWalker2dPrancing-v0": "sb3_gps.envs.thesis_models:ThesisWalker2dEnv",
}

ENV_MAX_EPISODE_STEPS: dict[str, int] = {
    "sb3_gps/ThesisSwimmer-v0": 500,
    "sb3_gps/ThesisHopper-v0": 500,
    "sb3_gps/ThesisWalker2d-v0": 500,
    "sb3_gps/ThesisWalker2dPrancing-v0": 500,
}
"""Episode limits (``TimeLimit``) of the ids that have one: the thesis models' T = 500."""


def register_envs() -> None:
    """Register every env of :data:`ENV_ENTRY_POINTS` not registered yet.

    Skipping the registered ids keeps a re-import (``importlib.reload``) from overriding them, which Gymnasium
    warns about.
    """
    for env_id, entry_point in ENV_ENTRY_POINTS.items():
        if env_id not in gym.registry:
            gym.register(id=env_id, entry_point=entry_point, max_episode_steps=ENV_MAX_EPISODE_STEPS.get(env_id))
