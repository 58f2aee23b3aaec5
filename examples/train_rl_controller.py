"""Train an RL controller that sees the finger only through its embedded camera.

SAC from Stable-Baselines3 on `SoftFingerReach-v0` with the perceived observation (the
embedded camera through the environments' default CNN, `loop-AP120k-bent` read with its mirror
images), the shipped rl-zoo3 hyperparameters, held-out
evaluations, checkpoints and TensorBoard logs in `--out`; then the trained policy on
held-out seeds under two conditions. Interrupted, the same command resumes.

    python examples/train_rl_controller.py --out runs/example-sac --steps 60000   # the shipped agent's budget (23 min here on loop-A read once; four CNN readings a frame take longer)
    python examples/train_rl_controller.py --out runs/example-sac-tiny --steps 300 --episodes 2
"""

from __future__ import annotations

import argparse

from agents.evaluation import CONDITIONS, held_out_seeds, run_episodes, summarize
from agents.training import load_agent, train_agent


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--out", default="runs/example-sac", help="run folder (the same --out resumes)")
    parser.add_argument("--steps", type=int, default=60_000, help="environment steps (default: %(default)s)")
    parser.add_argument("--episodes", type=int, default=20, help="held-out episodes per condition afterwards")
    parser.add_argument("--seed", type=int, default=0)
    args = parser.parse_args()

    model_zip = train_agent(args.out, "sac", "SoftFingerReach-v0", n_timesteps=args.steps, seed=args.seed,
                            eval_freq=max(args.steps // 4, 100), eval_episodes=min(args.episodes, 20))
    model = load_agent(args.out)
    print(f"trained: {model_zip}")
    for condition in ("nominal", "stiffness_-30%"):
        kwargs = {**model.softfinger["env_kwargs"], **CONDITIONS[condition]}
        s = summarize(run_episodes(model, "SoftFingerReach-v0", kwargs, seeds=held_out_seeds(args.episodes)))
        print(f"{condition:>15}: {s['success_rate']:.0%} success, median final marker error "
              f"{s['marker_error_median_mm']:.2f} mm, sensor error {s['perception_error_mean_mm']:.2f} mm")


if __name__ == "__main__":
    main()
