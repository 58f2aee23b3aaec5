"""Speed of the simulated finger on this machine, printed as JSON.

    python benchmarks/bench_sim.py [--repeats 5] [--out result.json]

Physics steps/s (default model, pseudorandom pressure commands), embedded-camera
frames/s at 640x480 and at the CNN's 224x115 (scene update + rasterisation + readback,
as `FingerSim.render_embedded*` returns them), and the GL renderer string. The process
is pinned to one core. Medians over `--repeats` runs.
Targets on the development machine: >= 40,000 steps/s and >= 500 frames/s at 640x480.
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import statistics
import time

import softfinger_env  # noqa: F401  (chooses the headless GL backend before mujoco loads)
from softfinger_env import FingerSim
from softfinger_env.sim.rendering import scene_option


def physics_steps_per_s(sim: FingerSim, n_steps: int, seed: int) -> float:
    import numpy as np

    rng = np.random.default_rng(seed)
    sim.reset(seed=seed)
    chunk = 33  # one 30 Hz frame
    t0 = time.perf_counter()
    done = 0
    while done < n_steps:
        sim.set_pressure_command(rng.uniform(0, sim.max_pressure_kpa, 4))
        sim.step(chunk)
        done += chunk
    return done / (time.perf_counter() - t0)


def frames_per_s(render, n_frames: int) -> float:
    render()  # warm-up: buffers, shader compilation
    t0 = time.perf_counter()
    for _ in range(n_frames):
        render()
    return n_frames / (time.perf_counter() - t0)


def gl_renderer_string(sim: FingerSim) -> str:
    sim.render_embedded(8, 8)
    try:
        from OpenGL import GL

        return GL.glGetString(GL.GL_RENDERER).decode()
    except Exception as exc:  # PyOpenGL missing or no current context
        return f"unknown ({exc})"


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--repeats", type=int, default=5)
    parser.add_argument("--steps", type=int, default=20000)
    parser.add_argument("--frames", type=int, default=300)
    parser.add_argument("--out", default=None, help="also write the JSON here")
    args = parser.parse_args()
    if hasattr(os, "sched_setaffinity"):
        os.sched_setaffinity(0, {sorted(os.sched_getaffinity(0))[0]})

    with FingerSim() as sim:
        sim.reset(seed=0)
        sim.set_pressure_command([40.0, 0.0, 0.0, 60.0])
        sim.advance(0.5)
        renderer = gl_renderer_string(sim)
        steps = [physics_steps_per_s(sim, args.steps, seed=r) for r in range(args.repeats)]
        sim.set_pressure_command([40.0, 0.0, 0.0, 60.0])
        sim.advance(0.5)
        full = [frames_per_s(sim.render_embedded, args.frames) for _ in range(args.repeats)]
        cnn = [frames_per_s(sim.render_embedded_cnn, args.frames) for _ in range(args.repeats)]
        small = [frames_per_s(lambda: sim.render_embedded(224, 115), args.frames) for _ in range(args.repeats)]
        # The floor for any 640x480 frame here: clear + readback of a scene with nothing drawn.
        nothing = scene_option(())
        sim.renderer.update(sim.data, sim.model.cam("embedded").id, nothing)
        floor = [frames_per_s(lambda: sim.renderer.draw(640, 480), args.frames) for _ in range(args.repeats)]
    result = {
        "physics_steps_per_s": round(statistics.median(steps)),
        "embedded_fps_640x480": round(statistics.median(full), 1),
        "embedded_fps_224x115_cnn_view": round(statistics.median(cnn), 1),
        "embedded_fps_224x115_full_view": round(statistics.median(small), 1),
        "empty_scene_fps_640x480_clear_and_readback_only": round(statistics.median(floor), 1),
        "gl_renderer": renderer,
        "mujoco_gl": os.environ.get("MUJOCO_GL"),
        "lp_num_threads": os.environ.get("LP_NUM_THREADS"),
        "cores_used": 1,
        "repeats": args.repeats,
        "timestep_s": sim.timestep_s,
        "machine": platform.processor() or platform.machine(),
        "targets": {"physics_steps_per_s": 40000, "embedded_fps_640x480": 500},
    }
    text = json.dumps(result, indent=2)
    print(text)
    if args.out:
        with open(args.out + ".tmp", "w") as f:
            f.write(text + "\n")
        os.replace(args.out + ".tmp", args.out)


if __name__ == "__main__":
    main()
