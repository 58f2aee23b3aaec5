"""Soak: many env steps in the perceived mode and many make/close cycles, with resident
memory, open file descriptors and threads recorded, to show nothing leaks.

    python benchmarks/soak.py                      # 100,000 steps, 200 make/close cycles
    python benchmarks/soak.py --steps 5000 --cycles 20
    python benchmarks/soak.py --steps 0 --cycles 0 --vector-cycles 30   # the worker-process vector envs alone

Prints JSON: the figures at the start (after a warm-up), every 10 % and at the end, and
the growth. `--vector-cycles` (default 30) also makes, steps and closes the vector envs
of several sub-envs a worker process (Gymnasium's `GroupedAsyncVectorEnv` and SB3's
`GroupedSubprocVecEnv`, 4 image envs on 2 workers each) that many times, with the
worker processes still alive after each close. Linux only (reads /proc/self).
"""

from __future__ import annotations

import argparse
import json
import os
import threading
import time

import gymnasium as gym
import numpy as np

import softfinger_env  # noqa: F401


def snapshot() -> dict[str, float]:
    with open("/proc/self/status") as f:
        rss_kb = next(int(line.split()[1]) for line in f if line.startswith("VmRSS:"))
    return {"rss_mb": round(rss_kb / 1024, 1), "open_fds": len(os.listdir("/proc/self/fd")),
            "threads": threading.active_count(), "os_threads": len(os.listdir("/proc/self/task"))}


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--steps", type=int, default=100_000)
    ap.add_argument("--cycles", type=int, default=200)
    ap.add_argument("--obs-mode", default="perception")
    ap.add_argument("--vector-cycles", type=int, default=30)
    args = ap.parse_args()

    env = gym.make("SoftFingerTrack-v0", obs_mode=args.obs_mode, trajectory="random_walk", randomize=True)
    rng = np.random.default_rng(0)
    env.reset(seed=0)
    for _ in range(500):  # warm-up: caches, allocator, the CNN's first passes
        env.step(rng.uniform(-1, 1, 4).astype(np.float32))
    start = snapshot()
    series = [{"step": 0, **start}]
    t0 = time.perf_counter()
    episode = 0
    for i in range(1, args.steps + 1):
        _, _, terminated, truncated, _ = env.step(rng.uniform(-1, 1, 4).astype(np.float32))
        if terminated or truncated:
            episode += 1
            env.reset(seed=episode)
        if i % max(1, args.steps // 10) == 0:
            series.append({"step": i, **snapshot()})
    steps_per_s = args.steps / (time.perf_counter() - t0)
    env.close()
    after_steps = snapshot()

    cycles = []
    for c in range(args.cycles):
        e = gym.make("SoftFingerReach-v0", obs_mode=args.obs_mode, render_mode="rgb_array")
        e.reset(seed=c)
        e.step(np.zeros(4, np.float32))
        e.render()
        e.close()
        if c in (0, args.cycles // 2, args.cycles - 1):
            cycles.append({"cycle": c + 1, **snapshot()})
    end = snapshot()
    vector = vector_cycles(args.vector_cycles) if args.vector_cycles else None
    print(json.dumps({
        "obs_mode": args.obs_mode, "steps": args.steps, "episodes": episode, "steps_per_s": round(steps_per_s, 1),
        "steps_series": series, "cycles": args.cycles, "cycle_series": cycles,
        "growth_over_steps": {k: round(after_steps[k] - start[k], 1) for k in start},
        "growth_over_cycles": {k: round(end[k] - cycles[0][k], 1) for k in start} if cycles else None,
        "vector_cycles": vector,
    }, indent=1))


def vector_cycles(n: int) -> dict[str, object]:
    """Make, reset, step and close both worker-process vector envs `n` times."""
    import functools
    import multiprocessing as mp

    from stable_baselines3.common.env_util import make_vec_env

    from agents.workers import GroupedSubprocVecEnv
    from softfinger_env.envs.workers import GroupedAsyncVectorEnv

    make = functools.partial(gym.make, "SoftFingerReach-v0", obs_mode="image")
    series, alive = [], 0
    for c in range(n):
        venv = GroupedAsyncVectorEnv([make] * 4, num_workers=2)
        venv.reset(seed=c)
        venv.step(np.zeros((4, 4), np.float32))
        venv.close()
        sb3 = make_vec_env("softfinger_env:SoftFingerReach-v0", n_envs=4, seed=c, vec_env_cls=GroupedSubprocVecEnv,
                           vec_env_kwargs={"num_workers": 2}, env_kwargs={"obs_mode": "image"})
        sb3.reset()
        sb3.step(np.zeros((4, 4), np.float32))
        sb3.close()
        alive = max(alive, len(mp.active_children()))
        if c in (0, n // 3, n - 1):
            series.append({"cycle": c + 1, **snapshot()})
    return {"cycles": n, "series": series, "most_workers_alive_after_a_close": alive,
            "growth": {k: round(series[-1][k] - series[0][k], 1) for k in series[0] if k != "cycle"}}


if __name__ == "__main__":
    main()
