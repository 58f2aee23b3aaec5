"""A scripted target-curve tracking demo in twenty lines of the public API.

The closed loop follows `SoftFingerTrack-v0`'s moving target (a tip circle by default)
on the perceived markers; every frame of `render_mode="rgb_array"` (the outside view:
target orange, true blue, perceived magenta, on a 10 mm grid) goes into an MP4 through
imageio. `softfinger demo` is the full version with every panel.

    python examples/scripted_tracking_demo.py --out runs/example-track
    python examples/scripted_tracking_demo.py --trajectory star --seconds 2 --out runs/example-track-tiny
"""

from __future__ import annotations

import argparse
from pathlib import Path

import gymnasium as gym
import imageio.v2 as imageio
import numpy as np

import softfinger_env  # noqa: F401  (registers the environments)
from agents.benchmark import scripted_controller
from agents.scripted import SteadyStateTable


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--out", default="runs/example-track")
    parser.add_argument("--trajectory", default="circle", choices=["sweep", "star", "circle", "random_walk"])
    parser.add_argument("--seconds", type=float, default=10.0)
    parser.add_argument("--seed", type=int, default=0)
    args = parser.parse_args()

    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    ctrl = scripted_controller("closed_loop", SteadyStateTable.cached(out / "steady_state_table.npz"), "SoftFingerTrack-v0")
    env = gym.make("SoftFingerTrack-v0", trajectory=args.trajectory, render_mode="rgb_array")
    obs, info = env.reset(seed=args.seed)
    state, start, tip_errors = None, np.ones(1, bool), []
    partial = out / ".tracking.partial.mp4"  # renamed once complete: an interrupted run leaves no cut video
    with imageio.get_writer(partial, fps=30, macro_block_size=16, ffmpeg_log_level="error") as video:
        for _ in range(int(round(args.seconds * 30))):
            action, state = ctrl.predict(obs, state=state, episode_start=start)
            start = np.zeros(1, bool)
            obs, reward, terminated, truncated, info = env.step(action)
            tip_errors.append(info["tip_error_mm"])
            video.append_data(env.render())
            if terminated or truncated:
                break
    env.close()
    partial.replace(out / "tracking.mp4")
    e = np.array(tip_errors)
    print(f"{args.trajectory}: {len(e)} steps, tip error mean {e.mean():.2f} mm, RMS {np.sqrt((e ** 2).mean()):.2f} mm; "
          f"wrote {out / 'tracking.mp4'}")


if __name__ == "__main__":
    main()
