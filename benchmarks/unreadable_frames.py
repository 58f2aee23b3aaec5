"""How often `plausible` flags frames the CNN can read, and frames it cannot: CNN views
of random-step rollouts (nominal, randomised, dark, bright light; seeds 500,000+) as
rendered, and the same views corrupted (channels swapped, grey, inverted, black, white,
uniform noise, mirrored). Shows where `perception.inference.NOVELTY_LIMIT` and
`BLANK_STD` sit between the two.

    python benchmarks/unreadable_frames.py --out benchmarks/results/unreadable_frames.json   # about 1 min
"""

from __future__ import annotations

import argparse
import json

import softfinger_env  # noqa: F401  (selects headless EGL before MuJoCo loads)
import gymnasium as gym
import numpy as np

from perception.files import atomic_write_json
from perception.inference import BLANK_STD, NOVELTY_LIMIT, BendingPerception

CONDITIONS = {"nominal": {}, "randomized": {"randomize": True}, "dark": {"lighting": "dark"}, "bright": {"lighting": "bright"}}


def rollout_views(kw: dict, episodes: int, seed: int) -> np.ndarray:
    """Every 2nd CNN view of random-step rollouts: a new random command every 10 steps."""
    rng = np.random.default_rng(seed)
    env = gym.make("SoftFingerReach-v0", obs_mode="image", **kw)
    views = []
    try:
        for ep in range(episodes):
            env.reset(seed=seed + ep)
            for t in range(90):
                if t % 10 == 0:
                    a = rng.uniform(-1, 1, 4).astype(np.float32)
                obs, *_ = env.step(a)
                if t % 2 == 0:
                    views.append(obs["image"])
    finally:
        env.close()
    return np.stack(views)


def flags(model: BendingPerception, views: np.ndarray) -> dict:
    out = model.predict(np.ascontiguousarray(views))
    nov = np.asarray(out.novelty, np.float64)
    sampled = views[:, ::8, ::8].reshape(len(views), -1, 3).astype(np.float32)  # as `blank` samples a frame
    return {"frames": len(views), "flagged": round(float(np.mean(~np.asarray(out.plausible))), 4),
            "spread_min": round(float(sampled.std(axis=1).max(axis=1).min()), 2),
            "novelty_median": round(float(np.median(nov)), 3), "novelty_max": round(float(nov.max()), 3),
            "novelty_min": round(float(nov.min()), 3)}


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--model", default="loop-A")
    ap.add_argument("--episodes", type=int, default=8, help="episodes per condition (45 views each)")
    ap.add_argument("--out", default=None)
    args = ap.parse_args()
    model = BendingPerception.load(args.model)
    result: dict = {"model": args.model, "novelty_limit": NOVELTY_LIMIT, "blank_std": BLANK_STD,
                    "as_rendered": {}, "corrupted": {}}
    all_views = []
    for i, (name, kw) in enumerate(CONDITIONS.items()):
        views = rollout_views(kw, args.episodes, 500_000 + 1000 * i)
        all_views.append(views)
        result["as_rendered"][name] = flags(model, views)
        print(name, result["as_rendered"][name], flush=True)
    v = np.concatenate(all_views)[::4]
    rng = np.random.default_rng(0)
    corrupted = {
        "BGR": v[..., ::-1], "GBR": v[..., [1, 2, 0]], "BRG": v[..., [2, 0, 1]],
        "grey": np.repeat(v.mean(-1, keepdims=True).astype(np.uint8), 3, -1), "inverted": 255 - v,
        "black": np.zeros_like(v), "white": np.full_like(v, 255),
        "uniform noise": rng.integers(0, 256, v.shape, dtype=np.uint8),
        "mirrored up-down (the mirrored finger's frame: read)": v[:, ::-1],
        "mirrored left-right (the mirrored finger's frame: read)": v[:, :, ::-1],
    }
    for name, x in corrupted.items():
        result["corrupted"][name] = flags(model, x)
        print(name, result["corrupted"][name], flush=True)
    if args.out:
        atomic_write_json(args.out, result)
    print(json.dumps(result, indent=1))


if __name__ == "__main__":
    main()
