"""Accuracy and latency of bending perception on a freshly simulated test set, printed as JSON.

    python benchmarks/eval_perception.py [--weights default-A default-B] [--n 600] [--lighting common]

The test set is simulated anew (seed 10000 onwards; the shipped weights were trained on
seed 0) with the collection's mix of pure, diagonal and mixed bends. Errors are
against the simulator's ground truth. Targets (common lighting): direction accuracy
>= 99.5 %, mean marker error <= 0.3 mm, 95th percentile <= 1 mm, method B at least as
accurate as method A, preprocessing + CNN <= 3 ms per 640x480 frame on one thread.
"""

from __future__ import annotations

import argparse
import json

import softfinger_env  # noqa: F401  (headless GL first)
from agents.perception_eval import EVAL_SEED, evaluate, latency, simulate_test_frames  # noqa: E402
from perception.inference import BendingPerception  # noqa: E402


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--weights", nargs="+", default=["default-A", "default-B"])
    parser.add_argument("--n", type=int, default=600)
    parser.add_argument("--seed", type=int, default=EVAL_SEED)
    parser.add_argument("--lighting", default="common")
    args = parser.parse_args()
    frames = simulate_test_frames(args.n, args.seed, args.lighting)
    out = {}
    for w in args.weights:
        model = BendingPerception.load(w)
        res = evaluate(model, frames=frames, seed=args.seed, lighting=args.lighting)
        res["latency"] = latency(model, frames[0])
        out[w] = res
    print(json.dumps(out, indent=2))


if __name__ == "__main__":
    main()
