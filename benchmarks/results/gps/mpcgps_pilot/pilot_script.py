import time, sys, json, numpy as np, logging
from sb3_gps import MPCGuidedGPS
from sb3_gps.costs import LocomotionCost
from sb3_gps.trajopt.teacher import TeacherSettings
from sb3_gps.callbacks import StopTrainingOnIterations
from sb3_gps.evaluation import evaluate_policy_episodes
env_id = "Hopper-v5"; iters = int(sys.argv[1]); H = int(sys.argv[2])
ts = TeacherSettings(horizon=80, iterations_per_replan=2, replan_every=2, initial_iterations=30)
cost = LocomotionCost.for_env(env_id, target_velocity=1.3, posture_weight=5.0)
t0 = time.time()
m = MPCGuidedGPS("MlpPolicy", env_id, cost=cost, teacher_settings=ts, n_conditions=2, horizon=H, seed=0, n_threads=1,
                 policy_kwargs={"net_arch": [64, 64]}, policy_fit_iterations=100, verbose=1, exploration_std=0.05)
m.learn(10**8, callback=StopTrainingOnIterations(iters))
print("train s", time.time() - t0, flush=True)
m.save("/work/scratch/pilot2_hopper.zip")
eps = evaluate_policy_episodes(lambda o: m.predict(o, deterministic=True)[0], env_id, list(range(1000, 1010)), horizon=1000, max_steps=1000)
print(json.dumps([(e.seed, e.healthy_steps, round(e.mean_velocity, 2), round(e.total_reward, 1)) for e in eps]), flush=True)
