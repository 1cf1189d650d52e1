"""rl-zoo3's tuned hyperparameters for the stock MuJoCo envs, as typed settings.

Source: DLR-RM/rl-baselines3-zoo, ``hyperparams/ppo.yml`` (commit 208b6fd), ``hyperparams/a2c.yml``
(commit c6c209e) and ``hyperparams/sac.yml`` (commit c94924e), the entries for ``Swimmer-v4``,
``Hopper-v4`` and ``Walker2d-v4`` (SAC: ``Swimmer-v3``, ``Hopper-v3``, ``Walker2d-v3``). The numbers are
copied; the v5 envs have the same dynamics and rewards as v4 at their default arguments. Settings an entry
does not give are SB3's defaults (the dataclass defaults of :mod:`sb3_gps.bench.config`).

The entries of ``Reacher-v5``, ``InvertedPendulum-v5``, ``InvertedDoublePendulum-v5`` and ``Pusher-v5`` (the
``vs-ppo-model`` suite) come from the same three files at commit eec15dc (:data:`ZOO_MODEL_ENVS_COMMIT`), the
last to change them. Only ``ppo.yml`` lists any of them, and only as tuned ``-v2`` entries (``Reacher-v2``,
``InvertedPendulum-v2``, ``InvertedDoublePendulum-v2``; no ``Pusher``); ``a2c.yml`` and ``sac.yml`` list none
of the four. For an env a file does not list, rl-zoo3 (since eec15dc) trains with that file's ``default``
entry, ``n_timesteps: 1e6`` and ``policy: 'MlpPolicy'`` and nothing else: no ``normalize``, one env, and SB3's
own defaults for every algorithm setting (SAC's ``learning_starts`` is then SB3's 100, not the mujoco
defaults' 10000, which are ``<<:``-merged only into the envs that name them). Those entries are written out
here with the values SB3 gives them, so that no env of a suite falls back silently. rl-zoo3 matches env ids
exactly, so rl-zoo3 itself would train the v5 envs with ``default`` too; the tuned ``-v2`` PPO entries are
taken for them as the ``-v4`` ones are for Swimmer, Hopper and Walker2d. The v5 envs differ from
v2 in small ways (gymnasium's version notes): Reacher's and Pusher's distance rewards are read after the
physics step, the pendulums' alive bonus is paid only while healthy, and v5 drops observation entries that
were always 0 (Reacher's fingertip z, InvertedDoublePendulum's constraint forces).
"""

from __future__ import annotations

from dataclasses import dataclass

from sb3_gps.bench.config import A2CHyperparams, PPOHyperparams, SACHyperparams

ZOO_COMMITS = {
    "ppo": "208b6fdf3a9aa24de44b2e068c6e5f6a07d97fcc",
    "a2c": "c6c209e7d487635f0b835fb916ec4468142b28ff",
    "sac": "c94924e5b31bce36920f29d3eb18b975231bdec4",
}
"""The rl-baselines3-zoo commits the Swimmer, Hopper and Walker2d entries were copied from."""

ZOO_MODEL_ENVS_COMMIT = "eec15dc22e1ec7167064aae0c1218eefccaf0ff4"
"""The rl-baselines3-zoo commit of ``ppo.yml``, ``a2c.yml`` and ``sac.yml`` that the Reacher, InvertedPendulum,
InvertedDoublePendulum and Pusher entries were copied from: the one that added the ``default`` entry, and the
last to change the three files. Its ``ppo.yml`` ``-v2`` entries are unchanged since 208b6fd."""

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
    # ppo.yml "Reacher-v2" (the "# Tuned / 10 mujoco envs" block; the file has no Reacher-v4)
    "Reacher-v5": PPOHyperparams(
        n_envs=1,
        normalize=True,
        n_timesteps=1_000_000,
        batch_size=32,
        n_steps=512,
        gamma=0.9,
        learning_rate=0.000104019,
        ent_coef=7.52585e-08,
        clip_range=0.3,
        n_epochs=5,
        gae_lambda=1.0,
        max_grad_norm=0.9,
        vf_coef=0.950368,
    ),
    # ppo.yml "InvertedPendulum-v2" (no -v4 entry). Its n_steps (32) is below its batch_size (64): SB3 warns,
    # and each epoch is one minibatch of the whole 32-step rollout, as in rl-zoo3.
    "InvertedPendulum-v5": PPOHyperparams(
        n_envs=1,
        normalize=True,
        n_timesteps=1_000_000,
        batch_size=64,
        n_steps=32,
        gamma=0.999,
        learning_rate=0.000222425,
        ent_coef=1.37976e-07,
        clip_range=0.4,
        n_epochs=5,
        gae_lambda=0.9,
        max_grad_norm=0.3,
        vf_coef=0.19816,
    ),
    # ppo.yml "InvertedDoublePendulum-v2" (no -v4 entry); as above, one minibatch of the whole 128-step rollout
    "InvertedDoublePendulum-v5": PPOHyperparams(
        n_envs=1,
        normalize=True,
        n_timesteps=1_000_000,
        batch_size=512,
        n_steps=128,
        gamma=0.98,
        learning_rate=0.000155454,
        ent_coef=1.05057e-06,
        clip_range=0.4,
        n_epochs=10,
        gae_lambda=0.8,
        max_grad_norm=0.5,
        vf_coef=0.695929,
    ),
    # ppo.yml has no Pusher entry (no -v2, -v4 or mujoco-defaults one): its "default" entry, n_timesteps 1e6 and
    # nothing else, so no VecNormalize and SB3's PPO defaults.
    "Pusher-v5": PPOHyperparams(normalize=False, n_timesteps=1_000_000),
}

A2C_ZOO: dict[str, A2CHyperparams] = {
    # a2c.yml "Swimmer-v4": <<: *mujoco-defaults (normalize: true, n_timesteps: 1e6), gamma 0.9999
    "Swimmer-v5": A2CHyperparams(normalize=True, n_timesteps=1_000_000, gamma=0.9999),
    # a2c.yml "Hopper-v4" and "Walker2d-v4": the mujoco defaults only
    "Hopper-v5": A2CHyperparams(normalize=True, n_timesteps=1_000_000),
    "Walker2d-v5": A2CHyperparams(normalize=True, n_timesteps=1_000_000),
    # a2c.yml lists none of Reacher, InvertedPendulum, InvertedDoublePendulum, Pusher (any version): its
    # "default" entry, n_timesteps 1e6 and nothing else, so no VecNormalize and SB3's A2C defaults.
    "Reacher-v5": A2CHyperparams(normalize=False, n_timesteps=1_000_000),
    "InvertedPendulum-v5": A2CHyperparams(normalize=False, n_timesteps=1_000_000),
    "InvertedDoublePendulum-v5": A2CHyperparams(normalize=False, n_timesteps=1_000_000),
    "Pusher-v5": A2CHyperparams(normalize=False, n_timesteps=1_000_000),
}

SB3_SAC_LEARNING_STARTS = 100
"""``stable_baselines3.SAC``'s own ``learning_starts``, which rl-zoo3's ``default`` entry leaves in place (the
dataclass default of :class:`~sb3_gps.bench.config.SACHyperparams` is the mujoco defaults' 10000)."""

SAC_ZOO: dict[str, SACHyperparams] = {
    # sac.yml "Swimmer-v3": <<: *mujoco-defaults (n_timesteps: 1e6, learning_starts: 10000), gamma 0.9999
    "Swimmer-v5": SACHyperparams(n_timesteps=1_000_000, learning_starts=10_000, gamma=0.9999),
    # sac.yml "Hopper-v3" and "Walker2d-v3": the mujoco defaults only
    "Hopper-v5": SACHyperparams(n_timesteps=1_000_000, learning_starts=10_000),
    "Walker2d-v5": SACHyperparams(n_timesteps=1_000_000, learning_starts=10_000),
    # sac.yml lists none of Reacher, InvertedPendulum, InvertedDoublePendulum, Pusher (any version): its
    # "default" entry, n_timesteps 1e6 and nothing else, so SB3's SAC defaults, learning_starts 100 among them
    # (the mujoco defaults' 10000 apply only to the envs that merge them).
    "Reacher-v5": SACHyperparams(n_timesteps=1_000_000, learning_starts=SB3_SAC_LEARNING_STARTS),
    "InvertedPendulum-v5": SACHyperparams(n_timesteps=1_000_000, learning_starts=SB3_SAC_LEARNING_STARTS),
    "InvertedDoublePendulum-v5": SACHyperparams(n_timesteps=1_000_000, learning_starts=SB3_SAC_LEARNING_STARTS),
    "Pusher-v5": SACHyperparams(n_timesteps=1_000_000, learning_starts=SB3_SAC_LEARNING_STARTS),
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
"""``(algo, our env id) -> score`` of the zoo's trained agents, the reference a new user compares with.

``benchmark.md`` has no MuJoCo Reacher, InvertedPendulum, InvertedDoublePendulum or Pusher row (at this commit
and at 61a0d13, the last to change it; its only Reacher and pendulum rows are PyBullet's ``ReacherBulletEnv-v0``
and the classic-control ``Pendulum-v1``, other envs), so those envs have no published score here."""
