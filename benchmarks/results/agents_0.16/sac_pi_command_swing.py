"""The SAC-PI policy's commands on one episode (seed 100001, stiffness 0.8) at four payloads:
the marker error along the episode and the commands' standard deviation over its last second.

    python benchmarks/results/agents_0.16/sac_pi_command_swing.py <run folder>   # output: sac_pi_command_swing.txt
"""
import numpy as np, gymnasium as gym, softfinger_env
from agents.training import load_agent
import sys
m = load_agent(sys.argv[1])  # the run folder of sac_pi_run.json
from agents.wrappers import ErrorIntegral, MarkerVelocity
for p in (0.0, 2.0, 5.0, 10.0):
    env = MarkerVelocity(ErrorIntegral(gym.make("SoftFingerReach-v0", perception_model="loop-AP72k", randomize={"tip_payload_g": [p, p], "stiffness_scale": [0.8, 0.8], "push_probability": 0.0, "lighting_levels": None})))
    obs, _ = env.reset(seed=100001)
    errs, acts = [], []
    done = False
    while not done:
        a, _ = m.predict(obs, deterministic=True)
        obs, r, te, tr, info = env.step(a); done = te or tr
        errs.append(info["marker_error_mm"]); acts.append(a)
    acts = np.array(acts)
    print(p, "err at 10,30,60,end:", [round(errs[i], 2) for i in (10, 30, 60, -1)], "action std last 30:", acts[-30:].std(0).round(3), "mean", acts[-30:].mean(0).round(2))
