"""Steps/s of 8 softfinger sub-envs in worker processes: one process a sub-env (Gymnasium's
AsyncVectorEnv, SB3's SubprocVecEnv) against one process per core, each stepping its
share in turn (`GroupedAsyncVectorEnv`, `GroupedSubprocVecEnv`), printed as JSON.

    python benchmarks/bench_vector_workers.py [--num-envs 8] [--steps 150] [--repeats 3]

For each API (Gymnasium, SB3) and observation (`image`: the workers' own rendering;
`perceived`: the same through `PerceivedVectorEnv` / `VecPerceived`, one batched CNN
forward a step in this process, the environments' default perception), both layouts
are run one after the other in every repeat, so that a slow spell of a shared machine
hits both; medians over repeats, the ratio of the two medians, and the median of each
repeat's own ratio (`paired_ratio_median`: the steadier figure on a noisy machine) with
how many repeats the grouped layout won.
"""

from __future__ import annotations

import argparse
import functools
import json
import statistics
import time

import softfinger_env  # noqa: F401  (first: headless GL before mujoco loads; registers the ids)

import gymnasium as gym  # noqa: E402
import numpy as np  # noqa: E402

from softfinger_env.envs.workers import check_num_workers  # noqa: E402

ENV_ID = "softfinger_env:SoftFingerReach-v0"


def gymnasium_rate(num_envs: int, workers: int, perceived: bool, steps: int, seed: int) -> float:
    from softfinger_env.envs.perceived import make_perceived_vec
    from softfinger_env.envs.workers import GroupedAsyncVectorEnv

    if perceived:
        venv = make_perceived_vec(ENV_ID, num_envs, num_workers=workers)
    elif workers < num_envs:
        venv = GroupedAsyncVectorEnv([functools.partial(gym.make, ENV_ID, obs_mode="image")] * num_envs,
                                     num_workers=workers)
    else:
        venv = gym.make_vec(ENV_ID, num_envs=num_envs, vectorization_mode="async",
                            vector_kwargs={"context": "forkserver"}, obs_mode="image")
    return timed(venv, lambda: venv.reset(seed=seed), num_envs, steps, seed)


def timed(venv, reset, num_envs: int, steps: int, seed: int) -> float:
    """Env steps/s summed over a vector env's `steps` steps of random actions after one
    warm-up step; closes it."""
    try:
        reset()
        actions = np.random.default_rng(seed).uniform(-1, 1, (steps + 1, num_envs, 4)).astype(np.float32)
        venv.step(actions[0])  # warm-up
        t0 = time.perf_counter()
        for a in actions[1:]:
            venv.step(a)
        return steps * num_envs / (time.perf_counter() - t0)
    finally:
        venv.close()


def sb3_rate(num_envs: int, workers: int, perceived: bool, steps: int, seed: int) -> float:
    from stable_baselines3.common.env_util import make_vec_env

    from agents.vec_env import make_perceived_sb3_vec
    from agents.workers import subprocess_vec_env

    if perceived:
        venv = make_perceived_sb3_vec(ENV_ID, num_envs, seed=seed, num_workers=workers)
    else:
        cls, kw = subprocess_vec_env(num_envs, workers)
        venv = make_vec_env(ENV_ID, n_envs=num_envs, seed=seed, vec_env_cls=cls, vec_env_kwargs=kw,
                            env_kwargs={"obs_mode": "image"})
    return timed(venv, venv.reset, num_envs, steps, seed)  # seeded by make_vec_env


def paired(base: list[float], grouped: list[float]) -> dict[str, float]:
    """Each repeat's grouped/base ratio: their median and the repeats the grouped layout won."""
    ratios = [g / b for b, g in zip(base, grouped)]
    return {"paired_ratio_median": round(statistics.median(ratios), 3), "grouped_faster_in": sum(r > 1 for r in ratios)}


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--num-envs", type=int, default=8)
    ap.add_argument("--steps", type=int, default=150)
    ap.add_argument("--repeats", type=int, default=3)
    args = ap.parse_args()
    grouped = check_num_workers(None, args.num_envs)
    if grouped == args.num_envs:
        raise SystemExit(f"this machine has {grouped} or more CPUs: {args.num_envs} sub-envs get one process each "
                         "either way; ask for more with --num-envs")
    runs: dict[str, dict[str, list[float]]] = {}
    for r in range(args.repeats):
        for api, rate in (("gymnasium", gymnasium_rate), ("sb3", sb3_rate)):
            for obs in ("image", "perceived"):
                row = runs.setdefault(f"{api}_{obs}", {"one_process_per_env": [], "one_process_per_core": []})
                row["one_process_per_env"].append(rate(args.num_envs, args.num_envs, obs == "perceived", args.steps, r))
                row["one_process_per_core"].append(rate(args.num_envs, grouped, obs == "perceived", args.steps, r))
    out: dict[str, object] = {"num_envs": args.num_envs, "num_workers_grouped": grouped, "steps": args.steps,
                              "repeats": args.repeats}
    for key, row in runs.items():
        med = {k: statistics.median(v) for k, v in row.items()}
        out[key] = {"steps_per_s": {k: round(v, 1) for k, v in med.items()},
                    "runs": {k: [round(x, 1) for x in v] for k, v in row.items()},
                    "grouped_over_one_per_env": round(med["one_process_per_core"] / med["one_process_per_env"], 3),
                    **paired(row["one_process_per_env"], row["one_process_per_core"])}
    print(json.dumps(out, indent=2))


if __name__ == "__main__":
    main()
