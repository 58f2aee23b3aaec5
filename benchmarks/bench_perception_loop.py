"""Speed of the sensor in the loop, printed as JSON.

    python benchmarks/bench_perception_loop.py [--model loop-AP120k-bent] [--steps 300] [--repeats 5] [--[no-]mirror-average] [--filter F]

By default the environments' own perception: their default model, read as its metadata
says (`loop-AP120k-bent`, mirror-averaged). `--mirror-average` reads every frame with its
three mirror images (the envs' `perception_mirror_average=True`: four CNN readings a
frame), `--no-mirror-average` once. Until 0.25.0 this script read `loop-AP72k` once
unless told otherwise; the records before it name what they ran. `--filter` runs the
env paths (single and batched) with that marker filter (`perception_filter`); the CNN
latency is the CNN's alone either way.

- `cnn_ms_per_frame`: preprocessing + CNN forward + plausibility check of one 224x115
  CNN view (the frame `obs_mode="perception"` renders) on one thread, on the default
  backend (ONNX Runtime) and on torch (`cnn_ms_per_frame_torch`), median over frames,
  and as a ratio to a fixed workload (ten 256x256 float32 matmuls on one torch thread,
  timed in the same loop) so that runs on noisy machines compare. Target <= 2 ms.
- `single_env_steps_per_s`: SoftFingerReach-v0 in `obs_mode="image"` and
  `obs_mode="perception"` (one CNN thread; on each backend), interleaved in one run on
  one pinned core. Target: perception >= 0.5 x image.
- `batched_steps_per_s`: env steps/s summed over `make_perceived_vec(num_envs=8)`
  (async workers render and step, the main process runs one batched forward per
  step; since 0.29.0 one worker process per core, each stepping its share of the
  sub-envs), against one perceived env on the same machine, both with the backend's
  default CNN threads (one per core). Target >= 1.6 x.
  `batched_one_worker_per_env_steps_per_s`: the same with Gymnasium's AsyncVectorEnv,
  one process a sub-env (make_perceived_vec's layout until 0.28.0), in the same
  repeats.
Medians over repeats.
"""

from __future__ import annotations

import argparse
import json
import os
import statistics
import time

import softfinger_env  # noqa: F401  (first: headless GL before mujoco loads; registers the ids)

import gymnasium as gym  # noqa: E402
import numpy as np  # noqa: E402
import torch  # noqa: E402

from softfinger_env.envs.perceived import (  # noqa: E402
    DEFAULT_PERCEPTION_BACKEND, DEFAULT_PERCEPTION_MODEL, Perceiver, make_perceived_vec, resolve_mirror_average)

from softfinger_env.envs.workers import check_num_workers  # noqa: E402

from bench_env import env_steps_per_s  # noqa: E402  (benchmarks/ is the script's folder)


def _frames(n: int, seed: int) -> tuple[np.ndarray, np.ndarray]:
    """CNN views of a random-step rollout and the measured pressures (kPa) with each."""
    env = gym.make("SoftFingerReach-v0", obs_mode="image")
    obs, _ = env.reset(seed=seed)
    rng = np.random.default_rng(seed)
    out, pressure = [], []
    for _ in range(n):
        obs, _, _, _, info = env.step(rng.uniform(-1, 1, 4).astype(np.float32))
        out.append(obs["image"])
        pressure.append(info["pressure_kpa"])
    env.close()
    return np.stack(out), np.array(pressure)


def cnn_latency(model: str, frames: np.ndarray, pressures: np.ndarray, backend: str,
                mirror_average: bool = False) -> dict[str, float]:
    """Both the CNN and the reference workload on one thread (`pressures`: kPa, one row per frame)."""
    perceiver = Perceiver(model, num_threads=1, backend=backend, mirror_average=mirror_average)
    a = torch.randn(256, 256)
    before = torch.get_num_threads()
    torch.set_num_threads(1)
    try:
        perceiver(frames[:1], pressures[:1])  # warm-up
        t_cnn, t_ref = [], []
        for f, p in zip(frames, pressures):
            t0 = time.perf_counter()
            perceiver(f[None], p[None])
            t1 = time.perf_counter()
            with torch.inference_mode():
                for _ in range(10):
                    a @ a
            t2 = time.perf_counter()
            t_cnn.append(t1 - t0)
            t_ref.append(t2 - t1)
    finally:
        torch.set_num_threads(before)
    cnn, ref = statistics.median(t_cnn), statistics.median(t_ref)
    return {"cnn_ms_per_frame": round(cnn * 1e3, 3), "reference_workload_ms": round(ref * 1e3, 3),
            "cnn_over_reference": round(cnn / ref, 3), "frames": len(frames)}


def single_env_rate(mode: str, model: str, steps: int, seed: int, threads: int = 1,
                    backend: str = DEFAULT_PERCEPTION_BACKEND, mirror_average: bool = False,
                    marker_filter: str | None = None) -> float:
    """`threads`: the CNN's threads in perception mode (0: the runtime's default)."""
    kw = ({"perception_model": model, "perception_threads": threads, "perception_backend": backend,
           "perception_mirror_average": mirror_average, "perception_filter": marker_filter} if mode == "perception" else {})
    return env_steps_per_s(mode, steps, seed, **kw)


def batched_rate(model: str, num_envs: int, steps: int, seed: int, mirror_average: bool = False,
                 marker_filter: str | None = None, num_workers: int | None = None) -> float:
    """`num_workers`: make_perceived_vec's (None: its default, one per core)."""
    venv = make_perceived_vec("softfinger_env:SoftFingerReach-v0", num_envs=num_envs, perception_model=model,
                              perception_mirror_average=mirror_average, perception_filter=marker_filter,
                              num_workers=num_workers)
    venv.reset(seed=seed)
    actions = np.random.default_rng(seed).uniform(-1, 1, (steps, num_envs, 4)).astype(np.float32)
    venv.step(actions[0])  # warm-up
    t0 = time.perf_counter()
    for a in actions:
        venv.step(a)  # NEXT_STEP autoreset: finished sub-envs reset inside the next step
    rate = steps * num_envs / (time.perf_counter() - t0)
    venv.close()
    return rate


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--model", default=DEFAULT_PERCEPTION_MODEL, help="default: the environments' (%(default)s)")
    ap.add_argument("--steps", type=int, default=300)
    ap.add_argument("--repeats", type=int, default=5)
    ap.add_argument("--num-envs", type=int, default=8)
    ap.add_argument("--mirror-average", action=argparse.BooleanOptionalAction, default=None,
                    help="each frame read with its three mirror images, or once (default: as the model's metadata says, "
                         "as the environments read it; a training run folder has no such key and is read once)")
    ap.add_argument("--filter", default=None, help="a marker filter on the env paths (a shipped name, filter.pt or run folder)")
    args = ap.parse_args()
    mirror = resolve_mirror_average(args.model, args.mirror_average)
    cores = sorted(os.sched_getaffinity(0)) if hasattr(os, "sched_getaffinity") else None
    frames, pressures = _frames(200, seed=0)

    # One pinned core for the single-env figures, as an RL loop of one env would use.
    if cores:
        os.sched_setaffinity(0, {cores[0]})
    latency = cnn_latency(args.model, frames, pressures, DEFAULT_PERCEPTION_BACKEND, mirror)
    latency_torch = cnn_latency(args.model, frames, pressures, "torch", mirror)
    single: dict[str, list[float]] = {"image": [], "perception": [], "perception_torch": []}
    for r in range(args.repeats):
        single["image"].append(single_env_rate("image", args.model, args.steps, seed=r))
        single["perception"].append(single_env_rate("perception", args.model, args.steps, seed=r, mirror_average=mirror,
                                                    marker_filter=args.filter))
        single["perception_torch"].append(single_env_rate("perception", args.model, args.steps, seed=r,
                                                          backend="torch", mirror_average=mirror, marker_filter=args.filter))
    if cores:
        os.sched_setaffinity(0, set(cores))
    # The batched path uses the whole machine: workers render in parallel.
    batched, batched_per_env = [], []
    for r in range(args.repeats):  # the two layouts interleaved, so that a slow spell hits both
        batched.append(batched_rate(args.model, args.num_envs, args.steps // 2, seed=r, mirror_average=mirror,
                                    marker_filter=args.filter))
        batched_per_env.append(batched_rate(args.model, args.num_envs, args.steps // 2, seed=r, mirror_average=mirror,
                                            marker_filter=args.filter, num_workers=args.num_envs))
    # The single perceived env again, unpinned and with the runtime's default threads as the
    # batched path has, as its baseline.
    single_unpinned = [single_env_rate("perception", args.model, args.steps, seed=r, threads=0, mirror_average=mirror,
                                       marker_filter=args.filter) for r in range(args.repeats)]

    med = {k: statistics.median(v) for k, v in single.items()}
    b, s = statistics.median(batched), statistics.median(single_unpinned)
    print(json.dumps({
        "model": args.model,
        "mirror_average": mirror,
        "filter": args.filter,
        "cores": len(cores) if cores else os.cpu_count(),
        "backend": DEFAULT_PERCEPTION_BACKEND,
        **latency,
        "cnn_ms_per_frame_torch": latency_torch["cnn_ms_per_frame"],
        "cnn_over_reference_torch": latency_torch["cnn_over_reference"],
        "target_cnn_ms_per_frame": 2.0,
        "single_env_steps_per_s": {m: round(v, 1) for m, v in med.items()},
        "perception_over_image": round(med["perception"] / med["image"], 3),
        "perception_torch_over_image": round(med["perception_torch"] / med["image"], 3),
        "target_perception_over_image": 0.5,
        "batched_steps_per_s": round(b, 1),
        "single_perceived_env_unpinned_steps_per_s": round(s, 1),
        "batched_over_single": round(b / s, 3),
        "batched_one_worker_per_env_steps_per_s": round(statistics.median(batched_per_env), 1),
        "batched_one_worker_per_env_over_single": round(statistics.median(batched_per_env) / s, 3),
        "num_workers": check_num_workers(None, args.num_envs),
        "target_batched_over_single": 1.6,
        "num_envs": args.num_envs,
        "steps_per_repeat": args.steps,
        "repeats": args.repeats,
    }, indent=2))


if __name__ == "__main__":
    main()
