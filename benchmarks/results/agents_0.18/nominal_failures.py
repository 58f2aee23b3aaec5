"""Per-episode diagnosis of a policy's nominal Reach failures: final true error, the
error between perceived and target markers, perception error, the target's tip
position, and the error over the last second.

    python benchmarks/results/agents_0.18/nominal_failures.py AGENT N OUT.json ['{"env": "kwargs"}']
    # this folder: sac-reach-randomized 100 sac_reach_randomized_nominal_failures.json
"""
import json, sys, numpy as np
from agents.training import load_agent, trained_env_kwargs
from agents.evaluation import make_env
agent, n, out = sys.argv[1], int(sys.argv[2]), sys.argv[3]
extra = json.loads(sys.argv[4]) if len(sys.argv) > 4 else {}
model = load_agent(agent)
kw = trained_env_kwargs(model.softfinger) | extra
env = make_env("SoftFingerReach-v0", kw, model.softfinger.get("env_wrapper"))
rows = []
for seed in range(100000, 100000 + n):
    obs, info = env.reset(seed=seed)
    errs, perc_to_target, done = [], [], False
    while not done:
        a, _ = model.predict(obs, deterministic=True)
        obs, r, te, tr, info = env.step(a)
        done = te or tr
        errs.append(info["marker_error_mm"])
        pred = np.asarray(info["markers_pred_mm"]); tgt = np.asarray(info["target_markers_mm"])
        perc_to_target.append(float(np.linalg.norm(pred - tgt, axis=1).mean()))
    tgt_tip = np.asarray(info["target_markers_mm"])[-1]
    rows.append({"seed": seed, "final": errs[-1], "at_2s": errs[60], "min_last_s": min(errs[-30:]), "max_last_s": max(errs[-30:]),
                 "perceived_to_target": perc_to_target[-1], "perception_error": info["perception_error_mm"],
                 "tip_target_lateral": float(np.hypot(tgt_tip[0], tgt_tip[1])), "pressure": np.asarray(info["pressure_kpa"]).round(1).tolist(),
                 "drawn": info.get("randomization")})
json.dump(rows, open(out, "w"), indent=1, default=str)
fails = [r for r in rows if r["final"] > 2.0]
print(f"{len(fails)} of {n} fail")
for r in fails:
    print({k: (round(v, 2) if isinstance(v, float) else v) for k, v in r.items() if k != "drawn"}, (r["drawn"] or {}).get("stiffness_scale"), (r["drawn"] or {}).get("tip_payload_g"))
ok = [r for r in rows if r["final"] <= 2.0]
print("successes: median lateral", np.median([r["tip_target_lateral"] for r in ok]), "fails:", np.median([r["tip_target_lateral"] for r in fails]) if fails else None)
