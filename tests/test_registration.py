"""``import sb3_gps`` registers every env of the package with Gymnasium, once.

The check runs in a fresh interpreter: in this one, other tests (or pytest's collection) may already have
imported ``sb3_gps.envs`` or registered the ids some other way.
"""

from __future__ import annotations

import subprocess
import sys
import textwrap

# What a user types: nothing but `import sb3_gps`, then `gym.make` by id.
FRESH_INTERPRETER = textwrap.dedent(
    """
    import importlib
    import warnings

    import gymnasium as gym

    import sb3_gps

    # Every id is registered by its entry-point string (so registering imports no env module).
    for env_id, entry_point in sb3_gps.ENV_ENTRY_POINTS.items():
        assert gym.spec(env_id).entry_point == entry_point, (env_id, gym.spec(env_id).entry_point)

    env = gym.make("sb3_gps/PlanarNavigation-v0")
    obs, _ = env.reset(seed=0)
    obs, reward, terminated, truncated, _ = env.step(env.action_space.sample())
    assert type(env.unwrapped).__name__ == "PlanarNavigationEnv"
    assert env.observation_space.contains(obs) and not terminated
    env.close()

    env = gym.make("sb3_gps/RobotArm-v0", n_links=3)
    obs, _ = env.reset(seed=0)
    obs, reward, terminated, truncated, _ = env.step(env.action_space.sample())
    assert type(env.unwrapped).__name__ == "RobotArmEnv" and env.unwrapped.n_links == 3
    assert obs.shape == (6,) and env.observation_space.contains(obs) and not terminated
    env.close()

    env = gym.make("sb3_gps/Driving-v0")
    obs, _ = env.reset(seed=0)
    obs, reward, terminated, truncated, _ = env.step(env.action_space.sample())
    assert type(env.unwrapped).__name__ == "DrivingEnv" and env.observation_space.contains(obs)
    env.close()

    # Registration is idempotent: a re-import does not override the ids (Gymnasium would warn).
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        importlib.reload(sb3_gps)
    overrides = [str(w.message) for w in caught if "sb3_gps/" in str(w.message)]
    assert not overrides, overrides
    print("ok", sorted(sb3_gps.ENV_ENTRY_POINTS))
    """
)


def test_import_sb3_gps_registers_every_env_in_a_fresh_interpreter() -> None:
    proc = subprocess.run(
        [sys.executable, "-c", FRESH_INTERPRETER], capture_output=True, text=True, timeout=300, check=False
    )
    assert proc.returncode == 0, f"stdout:\n{proc.stdout}\nstderr:\n{proc.stderr}"
    assert proc.stdout.strip().splitlines()[-1] == (
        "ok ['sb3_gps/Driving-v0', 'sb3_gps/PlanarNavigation-v0', 'sb3_gps/RobotArm-v0', "
        "'sb3_gps/ThesisHopper-v0', 'sb3_gps/ThesisSwimmer-v0', 'sb3_gps/ThesisWalker2d-v0', "
        "'sb3_gps/ThesisWalker2dPrancing-v0']"
    )
