"""Accuracy and speed of the integrator choices for the finger, printed as JSON.

    python benchmarks/bench_integrators.py [--seconds 30]

The same pseudorandom pressure commands (a new one every 33 ms) drive the default
model under each integrator at the default 1 ms step; the tip trajectory is compared
with a 0.1 ms implicitfast reference. This is the evidence for PhysicsConfig's default.
"""

from __future__ import annotations

import argparse
import json
import time

import numpy as np

import softfinger_env  # noqa: F401  (headless GL before mujoco)
from softfinger_env import FingerConfig, FingerSim, PhysicsConfig


def rollout(physics: PhysicsConfig, seconds: float, seed: int = 0) -> tuple[float, np.ndarray]:
    sim = FingerSim(FingerConfig(physics=physics))
    sim.reset(seed=seed)
    rng = np.random.default_rng(seed)
    frame_steps = int(round(0.033 / physics.timestep_s))
    tips = []
    t0 = time.perf_counter()
    steps = 0
    for _ in range(int(seconds / 0.033)):
        sim.set_pressure_command(rng.uniform(0, sim.max_pressure_kpa, 4))
        sim.step(frame_steps)
        steps += frame_steps
        tips.append(sim.tip_position_mm())
    return steps / (time.perf_counter() - t0), np.array(tips)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--seconds", type=float, default=30.0)
    args = parser.parse_args()
    _, ref = rollout(PhysicsConfig(timestep_s=1e-4, integrator="implicitfast", implicit_damping=True), args.seconds)
    out = {}
    for name, phys in {
        "implicitfast": PhysicsConfig(integrator="implicitfast", implicit_damping=True),
        "Euler, implicit damping": PhysicsConfig(integrator="Euler", implicit_damping=True),
        "Euler, explicit damping (default)": PhysicsConfig(),
    }.items():
        speed, tips = rollout(phys, args.seconds)
        err = np.linalg.norm(tips - ref, axis=1)
        out[name] = {
            "steps_per_s": round(speed),
            "tip_error_vs_0.1ms_max_mm": round(float(err.max()), 3),
            "tip_error_vs_0.1ms_mean_mm": round(float(err.mean()), 3),
        }
    print(json.dumps(out, indent=2))


if __name__ == "__main__":
    main()
