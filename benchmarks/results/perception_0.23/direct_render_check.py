"""One-off check (0.23.0): is the CNN's error set by the direct 224x115 render (no
multisampling) against the training frames' crop-and-scale of 640x480 renders
(INTER_AREA)? The eval-perception rollout frames, both ways; prints and writes JSON.

    python benchmarks/results/perception_0.23/direct_render_check.py nom 10 loop-AP72k
    (writes /tmp/diag/aa_nom.json, kept here as direct_render_check_nominal.json)
"""
import sys, json, time
import softfinger_env  # noqa
import gymnasium as gym, numpy as np, cv2
from agents.perception_eval import EVAL_SEED, ROLLOUT_POLICIES, _policy_actions, _stats, forward_batches
from perception.inference import BendingPerception

randomize = sys.argv[1] == "rnd"
eps = int(sys.argv[2])
direct, scaled, markers, pressures = [], [], [], []
for p_i, policy in enumerate(ROLLOUT_POLICIES):
    env_id, kw = ("SoftFingerTrack-v0", {"trajectory": "random_walk"}) if policy == "random_walk" else ("SoftFingerReach-v0", {})
    env = gym.make(env_id, obs_mode="image", lighting="common", randomize=randomize, **kw)
    steps = env.spec.max_episode_steps
    sim = env.unwrapped.sim
    cam = sim.config.embedded_camera
    cw, ch = cam.crop_px
    for ep in range(eps):
        ep_seed = EVAL_SEED + 1000 * p_i + ep
        obs, info = env.reset(seed=ep_seed)
        rng = np.random.default_rng(ep_seed)
        for t, action in enumerate(_policy_actions(policy, env, rng, steps)):
            obs, _, term, trunc, info = env.step(action)
            if t % 2 == 0:
                full = sim.render_embedded()
                y0, x0 = (full.shape[0] - ch) // 2, (full.shape[1] - cw) // 2
                scaled.append(cv2.resize(full[y0:y0+ch, x0:x0+cw], cam.cnn_input_px, interpolation=cv2.INTER_AREA))
                direct.append(obs["image"]); markers.append(info["markers_true_mm"]); pressures.append(info["pressure_kpa"])
            if term or trunc:
                break
    env.close()
direct, scaled, markers, pressures = map(np.asarray, (direct, scaled, markers, pressures))
print("frames", len(direct), "mean abs diff grey", float(np.abs(direct.astype(float) - scaled).mean()))
out = {}
for name in sys.argv[3:]:
    m = BendingPerception.load(name)
    p = pressures if m.reads_pressure else None
    for mirror in (False, True):
        for view, imgs in (("direct", direct), ("crop_scale", scaled)):
            probs, mk, unc, nov = forward_batches(m, imgs, p, 64, mirror)
            e = np.linalg.norm(mk - markers, axis=-1)
            s = _stats(e)
            key = f"{name} {'mirror' if mirror else 'once'} {view}"
            out[key] = {k: round(float(s[k]), 3) for k in ("mean_mm", "p95_mm", "tip_mean_mm", "tip_p95_mm")}
            print(key, out[key], flush=True)
json.dump(out, open(f"/tmp/diag/aa_{sys.argv[1]}.json", "w"), indent=1)
