"""Environment speed at 30 Hz control, printed as JSON.

    python benchmarks/bench_env.py [--steps 600] [--repeats 5]

Env steps/s of SoftFingerReach-v0 (made with gymnasium.make, wrappers included,
resets counted) in the "state", "image" and "boundary" modes, and in the same run the
raw limit: the same 33 physics steps plus one render of the same 224x115 view on the
bare MuJoCo model, with no environment around it. Target: image mode >= 0.7 x raw.
One core (the process is pinned); medians over repeats.
"""

from __future__ import annotations

import argparse
import json
import os
import statistics
import time

import softfinger_env  # noqa: F401  (first: headless GL before mujoco loads; registers the ids)

import gymnasium as gym  # noqa: E402
import mujoco  # noqa: E402
import numpy as np  # noqa: E402
from softfinger_env.sim.mjcf import compile_scene  # noqa: E402
from softfinger_env.sim.rendering import EMBEDDED_GROUPS, OffscreenRenderer, scene_option  # noqa: E402


def env_steps_per_s(mode: str, steps: int, seed: int, **env_kw) -> float:
    """Steps/s of one SoftFingerReach-v0 in `mode` under random actions, resets counted."""
    env = gym.make("SoftFingerReach-v0", obs_mode=mode, **env_kw)
    env.reset(seed=seed)
    rng = np.random.default_rng(seed)
    actions = rng.uniform(-1, 1, (steps, 4)).astype(np.float32)
    env.step(actions[0])  # warm-up (GL context, buffers)
    t0 = time.perf_counter()
    for a in actions:
        _, _, term, trunc, _ = env.step(a)
        if term or trunc:
            env.reset()
    rate = steps / (time.perf_counter() - t0)
    env.close()
    return rate


def raw_steps_per_s(steps: int, frame_skip: int, seed: int) -> float:
    model = compile_scene()
    data = mujoco.MjData(model)
    renderer = OffscreenRenderer(model)
    cam = model.cam("embedded_cnn").id
    opt = scene_option(EMBEDDED_GROUPS)
    rng = np.random.default_rng(seed)
    ctrls = rng.uniform(0, 100, (steps, 4))
    renderer.render(data, cam, opt, 224, 115)
    t0 = time.perf_counter()
    for c in ctrls:
        data.ctrl[:] = c
        mujoco.mj_step(model, data, nstep=frame_skip)
        renderer.render(data, cam, opt, 224, 115)
    rate = steps / (time.perf_counter() - t0)
    renderer.close()
    return rate


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--steps", type=int, default=600)
    parser.add_argument("--repeats", type=int, default=5)
    args = parser.parse_args()
    if hasattr(os, "sched_setaffinity"):
        os.sched_setaffinity(0, {sorted(os.sched_getaffinity(0))[0]})
    probe = gym.make("SoftFingerReach-v0")
    frame_skip = probe.unwrapped.frame_skip
    probe.close()
    results: dict[str, list[float]] = {m: [] for m in ("state", "image", "boundary", "raw")}
    # Interleave the measurements so that machine noise hits them alike.
    for r in range(args.repeats):
        for mode in ("state", "image", "boundary"):
            results[mode].append(env_steps_per_s(mode, args.steps, seed=r))
        results["raw"].append(raw_steps_per_s(args.steps, frame_skip, seed=r))
    med = {k: statistics.median(v) for k, v in results.items()}
    out = {
        "env_steps_per_s": {m: round(med[m], 1) for m in ("state", "image", "boundary")},
        "raw_limit_steps_per_s": round(med["raw"], 1),
        "image_over_raw": round(med["image"] / med["raw"], 3),
        "boundary_over_raw": round(med["boundary"] / med["raw"], 3),
        "physics_steps_per_env_step": frame_skip,
        "steps_per_repeat": args.steps,
        "repeats": args.repeats,
        "target_image_over_raw": 0.7,
    }
    print(json.dumps(out, indent=2))


if __name__ == "__main__":
    main()
