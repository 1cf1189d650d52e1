"""rl-zoo3's tuned hyperparameters for the stock MuJoCo envs, as typed settings.

Source: DLR-RM/rl-baselines3-zoo, ``hyperparams/ppo.yml`` (commit 208b6fd), ``hyperparams/a2c.yml``
(commit c6c209e) and ``hyperparams/sac.yml`` (commit c94924e), the entries for ``Swimmer-v4``,
``Hopper-v4`` and ``Walker2d-v4`` (SAC: ``Swimmer-v3``, ``Hopper-v3``, ``Walker2d-v3``). The numbers are
copied; the v5 envs have the same dynamics and rewards as v4 at their default arguments. Settings an entry
does not give are SB3's defaults (the dataclass defaults of :mod:`sb3_gps.bench.config`).
"""

from __future__ import annotations

from dataclasses import dataclass

from sb3_gps.bench.config import A2CHyperparams, PPOHyperparams, SACHyperparams

ZOO_COMMITS = {
    "ppo": "208b6fdf3a9aa24de44b2e068c6e5f6a07d97fcc",
    "a2c": "c6c209e7d487635f0b835fb916ec4468142b28ff",
    "sac": "c94924e5b31bce36920f29d3eb18b975231bdec4",
}
"""The rl-baselines3-zoo commits the tables were copied from."""

PPO_ZOO: dict[str, PPOHyperparams] = {
    # ppo.yml "Swimmer-v4" (marked "tuned"): <<: *mujoco-defaults (normalize: true, n_timesteps: 1e6),
    # gamma 0.9999, n_envs 4, n_steps 1024, batch_size 256, learning_rate 6e-4, gae_lambda 0.98
    "Swimmer-v5": PPOHyperparams(
        n_envs=4,
        normalize=True,
        n_timesteps=1_000_000,
        n_steps=1024,
        batch_size=256,
        gamma=0.9999,
        learning_rate=6e-4,
        gae_lambda=0.98,
    ),
    # ppo.yml "Hopper-v4"
    "Hopper-v5": PPOHyperparams(
        n_envs=1,
        normalize=True,
        n_timesteps=1_000_000,
        batch_size=32,
        n_steps=512,
        gamma=0.999,
        learning_rate=9.80828e-05,
        ent_coef=0.00229519,
        clip_range=0.2,
        n_epochs=5,
        gae_lambda=0.99,
        max_grad_norm=0.7,
        vf_coef=0.835671,
        log_std_init=-2.0,
        ortho_init=False,
        relu=True,
        net_arch=(256, 256),
    ),
    # ppo.yml "Walker2d-v4" (no policy_kwargs in that entry)
    "Walker2d-v5": PPOHyperparams(
        n_envs=1,
        normalize=True,
        n_timesteps=1_000_000,
        batch_size=32,
        n_steps=512,
        gamma=0.99,
        learning_rate=5.05041e-05,
        ent_coef=0.000585045,
        clip_range=0.1,
        n_epochs=20,
        gae_lambda=0.95,
        max_grad_norm=1.0,
        vf_coef=0.871923,
    ),
}

A2C_ZOO: dict[str, A2CHyperparams] = {
    # a2c.yml "Swimmer-v4": <<: *mujoco-defaults (normalize: true, n_timesteps: 1e6), gamma 0.9999
    "Swimmer-v5": A2CHyperparams(normalize=True, n_timesteps=1_000_000, gamma=0.9999),
    # a2c.yml "Hopper-v4" and "Walker2d-v4": the mujoco defaults only
    "Hopper-v5": A2CHyperparams(normalize=True, n_timesteps=1_000_000),
    "Walker2d-v5": A2CHyperparams(normalize=True, n_timesteps=1_000_000),
}

SAC_ZOO: dict[str, SACHyperparams] = {
    # sac.yml "Swimmer-v3": <<: *mujoco-defaults (n_timesteps: 1e6, learning_starts: 10000), gamma 0.9999
    "Swimmer-v5": SACHyperparams(n_timesteps=1_000_000, learning_starts=10_000, gamma=0.9999),
    # sac.yml "Hopper-v3" and "Walker2d-v3": the mujoco defaults only
    "Hopper-v5": SACHyperparams(n_timesteps=1_000_000, learning_starts=10_000),
    "Walker2d-v5": SACHyperparams(n_timesteps=1_000_000, learning_starts=10_000),
}


@dataclass(frozen=True)
class PublishedScore:
    """A trained agent's score in rl-baselines3-zoo's ``benchmark.md`` (deterministic policy, one run).

    :param algo: the zoo's algorithm name.
    :param zoo_env_id: the env the zoo trained on (the v3 envs; same rewards as v5 at default arguments).
    :param mean_reward: mean episode return of the zoo's evaluation.
    :param std_reward: its standard deviation over episodes.
    :param n_timesteps: training env steps.
    """

    algo: str
    zoo_env_id: str
    mean_reward: float
    std_reward: float
    n_timesteps: int


ZOO_BENCHMARK_COMMIT = "0088472b8cb622732bdbc4aa3d0d0abde86c67ed"
"""The rl-baselines3-zoo commit of ``benchmark.md`` the scores below were copied from."""

PUBLISHED_SCORES: dict[tuple[str, str], PublishedScore] = {
    ("ppo", "Swimmer-v5"): PublishedScore("ppo", "Swimmer-v3", 281.561, 9.671, 1_000_000),
    ("ppo", "Hopper-v5"): PublishedScore("ppo", "Hopper-v3", 2410.435, 10.026, 1_000_000),
    ("ppo", "Walker2d-v5"): PublishedScore("ppo", "Walker2d-v3", 3478.798, 821.708, 1_000_000),
    ("sac", "Swimmer-v5"): PublishedScore("sac", "Swimmer-v3", 345.568, 3.084, 1_000_000),
    ("sac", "Hopper-v5"): PublishedScore("sac", "Hopper-v3", 2325.547, 1129.676, 1_000_000),
    ("sac", "Walker2d-v5"): PublishedScore("sac", "Walker2d-v3", 3863.203, 254.347, 1_000_000),
}
"""``(algo, our env id) -> score`` of the zoo's trained agents, the reference a new user compares with."""
