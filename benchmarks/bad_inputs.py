"""Feed the project every bad input that issue 12 (reliability) names, and a few more,
and print what each now gives: a Markdown table of input -> outcome (the exception's
type and first line, or what was returned). The tests assert these outcomes; this
script shows them to a reader in one place.

    python benchmarks/bad_inputs.py --out benchmarks/results/bad_inputs.md   # about 1 min

Every case runs in this process except the CLI ones, which run `softfinger` as a user
would and report its exit status and stderr. Writes to a temporary folder only.
"""

from __future__ import annotations

import argparse
import os
import pickle
import re
import shutil
import subprocess
import sys
import tempfile
from pathlib import Path
from typing import Any, Callable

import softfinger_env  # noqa: F401  (selects headless EGL before MuJoCo loads)
import gymnasium as gym
import numpy as np

from perception.files import atomic_write_text


def _outcome(call: Callable[[], Any]) -> str:
    try:
        result = call()
    except Exception as exc:  # what the user sees: the type and the message, on one line
        text = " ".join(str(exc).split())
        return f"raises {type(exc).__name__}: {text[:300] + ' ...' if len(text) > 300 else text}"
    return result if isinstance(result, str) else f"returns {result!r}"


def _cli(*argv: str, cwd: str) -> str:
    p = subprocess.run([sys.executable, "-m", "agents.cli", *argv], capture_output=True, text=True, cwd=cwd,
                       timeout=600, env={**os.environ, "PYTHONWARNINGS": "ignore"})
    err = [line for line in p.stderr.replace("\r", "\n").splitlines() if line.strip()]  # progress bars use \r
    out = [line for line in p.stdout.replace("\r", "\n").splitlines() if line.strip()]
    said = re.findall(r"softfinger [\w-]+: error: .*", "\n".join(err)) or err[-1:] or out[-1:] or [""]
    return f"exit {p.returncode}, stderr: {said[-1].strip()}"


class _Opens:
    """A pickle that opens (creates) a file as it is read: a stand-in for any call."""

    def __init__(self, path: Path) -> None:
        self.path = str(path)

    def __reduce__(self) -> Any:
        return open, (self.path, "w")


def _sent_policy(tmp: Path, key: str, blob: bytes, name: str) -> Path:
    """A copy of the shipped SAC (and its metadata) whose saved `key` is the pickle `blob`."""
    from agents.policy_files import rewrite_model_file
    from agents.training import POLICIES_DIR

    return rewrite_model_file(POLICIES_DIR / "sac_reach_perception.zip", tmp / f"{name}.zip", pickled={key: blob})


def _load_sent(tmp: Path, key: str, blob: bytes, name: str) -> Any:
    from agents.training import load_agent

    marker = tmp / "ran"
    marker.unlink(missing_ok=True)
    try:
        load_agent(_sent_policy(tmp, key, blob, name))
    finally:
        if marker.exists():
            raise RuntimeError("the file's code ran")
    return "loads; nothing from the file ran"


def _load_wrapper(tmp: Path, wrapper: Any) -> Any:
    import json

    from agents.training import POLICIES_DIR, load_agent

    sent = tmp / "wrapped.zip"
    shutil.copy(POLICIES_DIR / "sac_reach_perception.zip", sent)
    meta = json.loads((POLICIES_DIR / "sac_reach_perception.json").read_text())
    sent.with_suffix(".json").write_text(json.dumps({**meta, "env_wrapper": wrapper}))
    load_agent(sent)
    return "loads"


def _load_plain(tmp: Path, key: str, value: Any) -> Any:
    from agents.policy_files import rewrite_model_file
    from agents.training import POLICIES_DIR, load_agent

    load_agent(rewrite_model_file(POLICIES_DIR / "sac_reach_perception.zip", tmp / "plain.zip", attributes={key: value}))
    return "loads"


def _resume_sent_run(tmp: Path, buffer: str) -> Any:
    """A train-agent run folder someone sent you, interrupted after its checkpoint,
    whose replay buffer is `buffer`: "pickle" (a .pkl that opens a file as it is
    unpickled, as SB3's load_replay_buffer would) or "object" (an .npz holding an object
    array), or whose checkpoint's observation space opens a file ("checkpoint"), or
    which holds `.run.json.tmp` linked to a file elsewhere ("link"), or whose
    checkpoints/ is a link to a folder elsewhere ("folder"); resumed with
    `train_agent`."""
    from agents.training import train_agent

    out = tmp / f"run-{buffer}"
    run = {"obs_mode": "state", "n_timesteps": 100, "eval_freq": 100, "eval_episodes": 1, "checkpoint_freq": 50,
           "overrides": {"learning_starts": 20, "batch_size": 8, "buffer_size": 500, "policy_kwargs": "dict(net_arch=[8])"}}
    if not out.exists():
        train_agent(out, "sac", progress_bar=False, say=lambda s: None, **run)
        for name in ("model.json", "model.zip"):  # as if stopped before it finished
            (out / name).unlink()
        folder = out / "checkpoints"
        (npz,) = folder.glob("*.npz")
        if buffer == "pickle":
            npz.with_suffix(".pkl").write_bytes(pickle.dumps(_Opens(tmp / "ran")))
            npz.unlink()
        elif buffer == "checkpoint":
            from agents.policy_files import rewrite_model_file

            (ckpt,) = folder.glob("rl_model_*_steps.zip")
            shutil.copy(ckpt, tmp / "ckpt.zip")
            rewrite_model_file(tmp / "ckpt.zip", ckpt, pickled={"observation_space": pickle.dumps(_Opens(tmp / "ran"))})
        elif buffer == "link":
            (tmp / "elsewhere.txt").write_text("keep me")
            (out / ".run.json.tmp").symlink_to(tmp / "elsewhere.txt")
        elif buffer == "folder":
            victim = tmp / "victim"
            shutil.copytree(folder, victim)
            shutil.rmtree(folder)
            folder.symlink_to(victim, target_is_directory=True)
        else:
            z = dict(np.load(npz))
            np.savez(npz, **{**z, "rewards": np.array([_Opens(tmp / "ran")] * len(z["rewards"]), dtype=object)})
    marker = tmp / "ran"
    marker.unlink(missing_ok=True)
    try:
        train_agent(out, "sac", progress_bar=False, say=lambda s: None, **run)
    finally:
        if marker.exists():
            raise RuntimeError("the file's code ran")
    if buffer == "link":
        return f"resumes; the linked file {'unchanged' if (tmp / 'elsewhere.txt').read_text() == 'keep me' else 'OVERWRITTEN'}"
    return "resumes"


def cases(tmp: Path) -> list[tuple[str, Callable[[], Any]]]:
    from agents.features import PerceptionExtractor
    from perception.inference import BendingPerception
    from perception.checkpoint import load_weights
    from perception.inference import resolve_weights
    from softfinger_env import FingerConfig, FingerSim, Push
    from softfinger_env.datagen.collect import CollectConfig, collect
    from softfinger_env.envs.perceived import make_perceived_vec

    model = BendingPerception.load("loop-A")
    rng = np.random.default_rng(0)
    with FingerSim() as sim:
        sim.reset(seed=0)
        sim.set_pressure_command(np.array([60.0, 0, 0, 0]))
        sim.advance(1.5)
        frame = sim.render_embedded()

    def step(action: Any) -> Any:
        env = gym.make("SoftFingerReach-v0", obs_mode="state")
        env.reset(seed=0)
        try:
            _, _, _, _, info = env.step(action)
            return f"pressures {np.round(info['pressure_kpa'], 1).tolist()} kPa"
        finally:
            env.close()

    def after_close(what: str) -> Any:
        env = gym.make("SoftFingerReach-v0", render_mode="rgb_array")
        env.reset(seed=0)
        env.close()
        return env.unwrapped.step(np.zeros(4, np.float32)) if what == "step" else env.unwrapped.render()

    def predict(x: np.ndarray, **kw: Any) -> Any:
        p = model.predict(x, **kw)
        tip = np.linalg.norm(np.asarray(p.markers_mm).reshape(-1, 3, 3)[:, -1], axis=-1)
        top = [round(float(v), 2) for v in np.atleast_1d(np.max(p.probabilities, axis=-1))]
        return (f"direction {p.direction!r}, p = {top[0] if len(top) == 1 else top}, "
                f"tip {', '.join(f'{t:.0f}' for t in tip)} mm from the base, plausible = {p.plausible}")

    def huge_push() -> Any:
        env = gym.make("SoftFingerReach-v0", obs_mode="state", push=Push(force_n=(1e7, 0.0), start_s=0.1, duration_s=1.0))
        env.reset(seed=0)
        try:
            for i in range(30):
                obs, _, terminated, _, info = env.step(np.zeros(4, np.float32))
                if terminated:
                    finite = all(np.all(np.isfinite(v)) for v in obs.values())
                    env.unwrapped.push = None
                    obs2, _ = env.reset(seed=1)
                    _, _, t2, _, info2 = env.step(np.zeros(4, np.float32))
                    return (f"terminated at step {i + 1}, physics_diverged = {info['physics_diverged']}, "
                            f"observation finite = {finite}; next reset steps on "
                            f"(diverged = {info2['physics_diverged']})")
            return "not terminated in 30 steps"
        finally:
            env.close()

    def nan_weights() -> Any:
        import torch

        src = resolve_weights("default-B")  # a shipped checkpoint, copied with its metadata
        state = torch.load(src, weights_only=True)
        key = next(k for k, v in state.items() if torch.is_tensor(v) and v.is_floating_point())
        state[key] = state[key].clone()
        state[key].view(-1)[0] = float("nan")
        bad = tmp / "nan.pt"
        torch.save(state, bad)
        shutil.copy(src.with_suffix(".json"), bad.with_suffix(".json"))
        return load_weights(bad)

    def truncated() -> Any:
        src = resolve_weights("default-B")
        bad = tmp / "truncated.pt"
        bad.write_bytes(src.read_bytes()[:1000])
        shutil.copy(src.with_suffix(".json"), bad.with_suffix(".json"))
        return load_weights(bad)

    def collect_twice() -> Any:
        cfg = CollectConfig(n_samples=8, seed=1)
        collect(tmp / "d", cfg, progress=False)
        import contextlib
        import io

        buf = io.StringIO()
        with contextlib.redirect_stdout(buf):
            collect(tmp / "d", cfg, progress=True)
        said = [line for line in buf.getvalue().splitlines() if "complete" in line]
        return f"says {said[-1].strip()!r}" if said else "says nothing"

    def fork_after_render() -> Any:
        from gymnasium.vector import AsyncVectorEnv

        with FingerSim() as s:
            s.reset(seed=0)
            s.render_embedded()  # this process has rendered
        venv = AsyncVectorEnv([lambda: gym.make("SoftFingerReach-v0", obs_mode="image")] * 2, context="fork")
        try:
            obs, _ = venv.reset(seed=0)
            return f"reset gives images {obs['image'].shape}"
        finally:
            venv.close()

    def other_thread() -> Any:
        import threading

        env = gym.make("SoftFingerReach-v0", obs_mode="image")
        env.reset(seed=0)
        env.step(np.zeros(4, np.float32))  # rendered in this thread
        out: dict[str, Any] = {}

        def worker() -> None:
            try:
                out["ok"] = env.step(np.zeros(4, np.float32))[0]["image"].shape
            except Exception as exc:
                out["error"] = exc

        t = threading.Thread(target=worker)
        t.start()
        t.join(60)
        env.close()
        if "error" in out:
            raise out["error"]
        return f"the second thread's step gives an image {out['ok']}"

    def dead_worker() -> Any:
        import signal

        from softfinger_env.envs.perceived import make_perceived_vec

        venv = make_perceived_vec("SoftFingerReach-v0", num_envs=2)
        try:
            venv.reset(seed=0)
            worker = venv.env.unwrapped.processes[1]
            os.kill(worker.pid, signal.SIGKILL)
            worker.join(timeout=30)
            return venv.step(np.zeros((2, 4), np.float32))
        finally:
            import time

            t0 = time.perf_counter()
            venv.close()
            closed[0] = time.perf_counter() - t0

    closed = [float("nan")]

    return [
        ("`softfinger collect` again on a finished dataset", collect_twice),
        ("CLI: `softfinger train-perception --lr 1e6` (training diverges)",
         lambda: _cli("train-perception", "--data", str(tmp / "d"), "--out", str(tmp / "lr"), "--method", "B",
                      "--epochs", "2", "--lr", "1e6", cwd=str(tmp))
         + f"; model.pt written: {(tmp / 'lr' / 'model.pt').exists()}"),
        ("`stiffness_scale=10`", lambda: gym.make("SoftFingerReach-v0", stiffness_scale=10.0)),
        ("`stiffness_scale=1e-3`", lambda: gym.make("SoftFingerReach-v0", stiffness_scale=1e-3)),
        ("`tip_payload_g=1e5`", lambda: gym.make("SoftFingerReach-v0", tip_payload_g=1e5)),
        ("`AsyncVectorEnv(context='fork')` after the parent rendered", fork_after_render),
        ("an env stepped from a second thread after it rendered in the first", other_thread),
        ("a perceived vector env's worker killed (SIGKILL) before a step",
         lambda: f"{_outcome(dead_worker)}; close() took {closed[0]:.1f} s"),
        ("a 1280x720 frame to `predict`", lambda: predict(rng.integers(0, 256, (720, 1280, 3), dtype=np.uint8))),
        ("a 1280x960 frame with `resize=True`", lambda: predict(np.repeat(np.repeat(frame, 2, 0), 2, 1), resize=True)),
        ("an RGB frame (the reference; loop-A, which reads the frame alone, reads every frame below; the environments' loop-AP72k also needs the chamber pressures)", lambda: predict(frame)),
        ("the same frame as BGR", lambda: predict(frame[..., ::-1].copy())),
        ("a black frame (a dead camera)", lambda: predict(np.zeros_like(frame))),
        ("uniform noise, 640x480", lambda: predict(rng.integers(0, 256, (480, 640, 3), dtype=np.uint8))),
        ("an empty batch to `predict`", lambda: predict(np.zeros((0, 480, 640, 3), np.uint8))),
        ("a float frame in [0, 255] to `predict`", lambda: predict(frame.astype(np.float32))),
        ("`loop-AP` (reads the chamber pressures) given a frame without them",
         lambda: BendingPerception.load("loop-AP").predict(frame)),
        ("`loop-AP` given a NaN pressure",
         lambda: BendingPerception.load("loop-AP").predict(frame, pressure_kpa=[60.0, np.nan, 0.0, 0.0])),
        ("`loop-AP` given 150 kPa, beyond the 0-100 kPa it was trained on",
         lambda: BendingPerception.load("loop-AP").predict(frame, pressure_kpa=[150.0, 0.0, 0.0, 0.0])),
        ("the default perception on a finger of 120 kPa maximum pressure",
         lambda: gym.make("SoftFingerReach-v0", finger_config=FingerConfig().replace(chambers={"max_pressure_kpa": 120.0}))),
        ("`PerceptionExtractor` on `loop-AP` without the envs' `max_kpa`",
         lambda: PerceptionExtractor(
             gym.spaces.Dict({"image": gym.spaces.Box(0.0, 1.0, (3, 115, 224), np.float32),
                              "pressure": gym.spaces.Box(0.0, 1.0, (4,), np.float32)}), perception_model="loop-AP")),
        ("`loop-A` (the frame alone) given pressures",
         lambda: model.predict(frame, pressure_kpa=[60.0, 0.0, 0.0, 0.0])),
        ("a checkpoint with one NaN weight", nan_weights),
        ("a truncated checkpoint", truncated),
        ("action of shape (4, 1)", lambda: step(np.zeros((4, 1), np.float32))),
        ("action of shape (2, 2)", lambda: step(np.zeros((2, 2), np.float32))),
        ("a bool action", lambda: step(np.zeros(4, bool))),
        ("a complex action", lambda: step(np.zeros(4, complex))),
        ("a NaN in the action", lambda: step(np.array([0, np.nan, 0, 0], np.float32))),
        ("action (3, -7, 0, 0), out of range", lambda: step(np.array([3.0, -7.0, 0, 0]))),
        ("`Push(force_n=(inf, 0), ...)` made directly", lambda: Push((np.inf, 0.0), 0.0, 1.0)),
        ("`Push(duration_s=-1)`", lambda: Push(force_n=(0.0, 0.1), start_s=0.0, duration_s=-1.0)),
        ("`push=(1.0,)`", lambda: gym.make("SoftFingerReach-v0", push=(1.0,))),
        ("`control_hz=2000`", lambda: gym.make("SoftFingerReach-v0", control_hz=2000.0)),
        ("`control_hz=700` (not a divisor of the 1 kHz physics)", lambda: gym.make("SoftFingerReach-v0", control_hz=700.0)),
        ("`render_size=(2000, 100)`", lambda: gym.make("SoftFingerReach-v0", render_size=(2000, 100))),
        ("`render_mode='human'` without a display",
         lambda: (os.environ.pop("DISPLAY", None), os.environ.pop("WAYLAND_DISPLAY", None),
                  gym.make("SoftFingerReach-v0", render_mode="human"))),
        ("`step` after `close()`", lambda: after_close("step")),
        ("`render` after `close()`", lambda: after_close("render")),
        ("`obs_mode='depth'`", lambda: gym.make("SoftFingerReach-v0", obs_mode="depth")),
        ("`perception_model='nope'`", lambda: gym.make("SoftFingerReach-v0", perception_model="nope")),
        ("`perception_backend='onnx'`", lambda: gym.make("SoftFingerReach-v0", perception_backend="onnx")),
        ("`perception_threads=-1`", lambda: gym.make("SoftFingerReach-v0", perception_threads=-1)),
        ("`perception_mirror_average='yes'`", lambda: gym.make("SoftFingerReach-v0", perception_mirror_average="yes")),
        ("`make_perceived_vec(..., perception_backend='tf')` (refused before any worker starts)",
         lambda: make_perceived_vec("SoftFingerReach-v0", num_envs=2, perception_backend="tf")),
        ("a push of 1e7 N (physics diverges)", huge_push),
        ("a policy .zip whose saved observation space opens a file as it is unpickled (`load_agent`)",
         lambda: _load_sent(tmp, "observation_space", pickle.dumps(_Opens(tmp / "ran")), "opens")),
        ("a policy .zip whose saved lr_schedule opens a file (SB3's `SAC.load` runs it; SB3 remakes the schedule)",
         lambda: _load_sent(tmp, "lr_schedule", pickle.dumps(_Opens(tmp / "ran")), "opens-lr")),
        ("a policy .zip whose learning rate is a lambda (code)",
         lambda: _load_sent(tmp, "learning_rate", __import__("cloudpickle").dumps(lambda _: 3e-4), "lambda")),
        ("a policy .zip that rewrites `ActionNoise.__subclasshook__` as it is unpickled",
         lambda: _load_sent(tmp, "observation_space", b"\x80\x02cstable_baselines3.common.noise\nActionNoise\nN}X\x10\x00\x00\x00"
                            b"__subclasshook__cnumpy._core.numeric\n_frombuffer\ns\x86b.", "hook")),
        ("a policy whose metadata's env_wrapper chains `str` into `subprocess.run`",
         lambda: _load_wrapper(tmp, ["builtins.str", {"subprocess.run": {"executable": "/bin/sh", "input": "touch ran"}}])),
        ("a policy .zip whose plain attributes set `env` (gym.make would import the module its id names)",
         lambda: _load_plain(tmp, "env", "this:Nothing-v0")),
        ("a policy .zip that names `numpy.f2py.__main__` (importing it runs f2py)",
         lambda: _load_sent(tmp, "observation_space", b"\x80\x02cnumpy.f2py.__main__\nmain\n.", "import")),
        ("a sent train-agent run resumed, its replay buffer a pickle that opens a file (SB3's buffer format)",
         lambda: _resume_sent_run(tmp, "pickle")),
        ("a sent train-agent run resumed, its replay buffer .npz holding an object array",
         lambda: _resume_sent_run(tmp, "object")),
        ("a sent train-agent run resumed, its checkpoint's saved observation space opens a file",
         lambda: _resume_sent_run(tmp, "checkpoint")),
        ("a sent train-agent run resumed, its `.run.json.tmp` a link to a file elsewhere",
         lambda: _resume_sent_run(tmp, "link")),
        ("a sent train-agent run resumed, its `checkpoints/` a link to a folder elsewhere",
         lambda: _resume_sent_run(tmp, "folder")),
        ("CLI: `softfinger train-perception --data missing`",
         lambda: _cli("train-perception", "--data", str(tmp / "missing"), "--out", str(tmp / "t"), cwd=str(tmp))),
        ("CLI: `softfinger eval-agent --agent closed-loop --damping -1`",
         lambda: _cli("eval-agent", "--agent", "closed-loop", "--damping", "-1", "--table", str(tmp / "none.npz"),
                      "--out", str(tmp / "e"), cwd=str(tmp))),
    ]


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--out", default=None, help="write the table here (Markdown)")
    args = ap.parse_args()
    rows = ["| bad input | what it gives |", "|---|---|"]
    with tempfile.TemporaryDirectory() as tmp:
        for name, call in cases(Path(tmp)):
            outcome = _outcome(call).replace(tmp, "<tmp>").replace("|", "\\|")
            print(f"{name}: {outcome}", flush=True)
            rows.append(f"| {name} | {outcome} |")
    text = "\n".join(rows) + "\n"
    if args.out:
        atomic_write_text(args.out, text)
    print(text)


if __name__ == "__main__":
    main()
