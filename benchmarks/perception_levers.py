"""Where the shipped perception's rollout error sits, and four levers that need no
training, measured on `softfinger eval-perception --rollouts`' frames. Prints JSON.

    python benchmarks/perception_levers.py [--models loop-AP72k loop-AP48k loop-AP] [--episodes 10] [--out FILE]

- `by_bend`: each marker's mean error by how far the true tip lies from the finger's
  axis (mm), mirror-averaged: is the error the hidden tip's alone?
- `ensemble`: the models' mirror-averaged markers averaged (the first alone, the first
  two, all): does a second model's reading cancel the first's error (variance), or do
  they share it (bias)?
- `kinematic_prior`: the tip from the CNN's first two markers (and the measured
  pressures) through a small MLP fitted on simulated poses (state-mode rollouts of the
  same policies on other seeds, nominal and randomised, mirrored), alone and blended
  with the CNN's tip; `floor` applies it to the true first two markers.
- `adaptive_mirror`: read once, and with the three mirror images only where the
  once-read tip uncertainty exceeds a threshold: the error against the CNN readings a
  frame.
- `int8`: ONNX Runtime's static int8 quantisation (QDQ, per channel, calibrated on 100
  of the frames) against float32: latency on one thread (batch 1 and 4, medians over
  frames) and the markers' difference (mm).
Seeds: the rollouts' (agents.perception_eval.EVAL_SEED), poses from 50,000, torch 0.
"""

from __future__ import annotations

import argparse
import io
import json
import statistics
import tempfile
import time
from pathlib import Path

import softfinger_env  # noqa: F401  (first: headless GL before mujoco loads)

import gymnasium as gym  # noqa: E402
import numpy as np  # noqa: E402
import torch  # noqa: E402

from agents.perception_eval import EVAL_SEED, ROLLOUT_POLICIES, _policy_actions, _stats, forward_batches, rollout_frames  # noqa: E402
from perception.directions import mirror_pressure  # noqa: E402
from perception.train import mirror_markers  # noqa: E402
from perception.inference import BendingPerception  # noqa: E402

BANDS_MM = ((0, 40), (40, 55), (55, 65), (65, 70), (70, 80))


def _err(pred: np.ndarray, true: np.ndarray) -> np.ndarray:
    return np.linalg.norm(pred - true, axis=-1)


def _summary(e: np.ndarray) -> dict[str, float]:
    """eval-perception's overall figures (`agents.perception_eval._stats`) of (N, 3) errors, to 3 decimals."""
    stats = _stats(e)
    return {k: round(stats[k], 3) for k in ("mean_mm", "p95_mm", "tip_mean_mm", "tip_p95_mm")}


def poses(n_episodes: int, seed: int) -> tuple[np.ndarray, np.ndarray]:
    """True markers (N, 3, 3) mm and chamber pressures (N, 4) kPa of state-mode rollouts."""
    markers, pressure = [], []
    for randomize in (False, True):
        for p_i, policy in enumerate(ROLLOUT_POLICIES):
            env_id, kw = ("SoftFingerTrack-v0", {"trajectory": "random_walk"}) if policy == "random_walk" else ("SoftFingerReach-v0", {})
            env = gym.make(env_id, obs_mode="state", randomize=randomize, **kw)
            for ep in range(n_episodes):
                s = seed + 1000 * p_i + ep + (500 if randomize else 0)
                env.reset(seed=s)
                for a in _policy_actions(policy, env, np.random.default_rng(s), env.spec.max_episode_steps):
                    _, _, terminated, truncated, info = env.step(a)
                    markers.append(info["markers_true_mm"])
                    pressure.append(info["pressure_kpa"])
                    if terminated or truncated:
                        break
            env.close()
    return np.array(markers), np.array(pressure)


def _mirror(markers: np.ndarray, pressure: np.ndarray, h: bool, v: bool) -> tuple[np.ndarray, np.ndarray]:
    """The mirrored poses: markers' x negated for a left-right flip, y for an up-down one,
    the chamber pressures swapped with them (`perception.train.mirror_markers`,
    `perception.directions.mirror_pressure`)."""
    fh, fv = np.full(len(markers), h), np.full(len(markers), v)
    return mirror_markers(markers, fh, fv), mirror_pressure(pressure, fh, fv)


class TipPrior:
    """Tip (mm) from the first two markers (and the pressures): an MLP on simulated poses."""

    def __init__(self, markers: np.ndarray, pressure: np.ndarray, use_pressure: bool, steps: int = 6000) -> None:
        ms, ps = zip(*[_mirror(markers, pressure, h, v) for h in (False, True) for v in (False, True)])
        m, p = np.concatenate(ms), np.concatenate(ps)
        self.use_pressure = use_pressure
        x, y = torch.tensor(self._features(m[:, :2], p)), torch.tensor(((m[:, 2] - m[:, 1]) / 30.0).astype(np.float32))
        torch.manual_seed(0)
        self.net = torch.nn.Sequential(torch.nn.Linear(x.shape[1], 128), torch.nn.Tanh(), torch.nn.Linear(128, 128),
                                       torch.nn.Tanh(), torch.nn.Linear(128, 3))
        opt = torch.optim.Adam(self.net.parameters(), 3e-3)
        sched = torch.optim.lr_scheduler.CosineAnnealingLR(opt, steps)
        gen = torch.Generator().manual_seed(0)
        for _ in range(steps):
            idx = torch.randint(0, len(x), (512,), generator=gen)
            loss = ((self.net(x[idx]) - y[idx]) ** 2).mean()
            opt.zero_grad()
            loss.backward()
            opt.step()
            sched.step()

    def _features(self, m12: np.ndarray, pressure: np.ndarray) -> np.ndarray:
        x = (m12.reshape(len(m12), 6) / 50.0).astype(np.float32)
        return np.concatenate([x, (pressure / 100.0).astype(np.float32)], 1) if self.use_pressure else x

    def __call__(self, m12: np.ndarray, pressure: np.ndarray) -> np.ndarray:
        with torch.no_grad():
            return m12[:, 1] + self.net(torch.tensor(self._features(m12, pressure))).numpy() * 30.0


def int8_check(model: BendingPerception, images: np.ndarray, pressure_kpa: np.ndarray) -> dict[str, object]:
    import onnxruntime as ort
    from onnxruntime.quantization import CalibrationDataReader, QuantFormat, QuantType, quantize_static
    from onnxruntime.quantization.shape_inference import quant_pre_process

    x = model.preprocess(images).numpy()
    p = model.pressure_input(pressure_kpa, len(pressure_kpa)).numpy() if model.reads_pressure else None

    def feed(s: slice) -> dict[str, np.ndarray]:
        return {"image": x[s]} if p is None else {"image": x[s], "pressure": p[s]}

    n_cal = min(100, len(x) // 3)  # calibration frames; latency and differences on the rest
    calib = iter(range(n_cal))

    class Reader(CalibrationDataReader):
        def get_next(self) -> dict[str, np.ndarray] | None:
            i = next(calib, None)
            return None if i is None else feed(slice(i, i + 1))

    def session(path: Path) -> ort.InferenceSession:
        o = ort.SessionOptions()
        o.intra_op_num_threads = o.inter_op_num_threads = 1
        o.graph_optimization_level = ort.GraphOptimizationLevel.ORT_ENABLE_ALL
        o.log_severity_level = 3
        return ort.InferenceSession(str(path), o, providers=["CPUExecutionProvider"])

    with tempfile.TemporaryDirectory() as folder:  # the quantiser works on files; the sessions keep their graphs
        tmp = Path(folder)
        buf = io.BytesIO()
        model.export_onnx(buf)
        (tmp / "fp32.onnx").write_bytes(buf.getvalue())
        quant_pre_process(str(tmp / "fp32.onnx"), str(tmp / "pre.onnx"))
        quantize_static(str(tmp / "pre.onnx"), str(tmp / "int8.onnx"), Reader(), quant_format=QuantFormat.QDQ,
                        per_channel=True, activation_type=QuantType.QUInt8, weight_type=QuantType.QInt8)
        s32, s8 = session(tmp / "fp32.onnx"), session(tmp / "int8.onnx")

    def ms(s: ort.InferenceSession, b: int) -> float:
        t = []
        for i in range(n_cal, min(len(x) - b, n_cal + 200)):
            t0 = time.perf_counter()
            s.run(None, feed(slice(i, i + b)))
            t.append(time.perf_counter() - t0)
        return round(statistics.median(t) * 1e3, 3)

    out: dict[str, object] = {"what": "bare ONNX Runtime sessions on preprocessed views, one thread: batches of 1 and of 4 frames",
                              "onnxruntime": ort.__version__}
    out.update({f"{k}_batch{b}_ms": ms(s, b) for b in (1, 4) for k, s in (("float32", s32), ("int8", s8))})
    test = feed(slice(n_cal, None))
    d = np.linalg.norm((s32.run(None, test)[1] - s8.run(None, test)[1]).reshape(-1, 3, 3), axis=-1) * model.marker_scale_mm
    out.update({"markers_difference_mean_mm": round(float(d.mean()), 3), "markers_difference_p95_mm": round(float(np.percentile(d, 95)), 3)})
    return out


def rollout_arguments(ap: argparse.ArgumentParser, models: list[str]) -> None:
    """The options of this script that tip_visibility.py shares."""
    ap.add_argument("--models", nargs="+", default=models)
    ap.add_argument("--episodes", type=int, default=10, help="rollout episodes per policy and condition (eval-perception's 10)")
    ap.add_argument("--pose-episodes", type=int, default=40, help="state-mode episodes per policy and condition for the tip prior")
    ap.add_argument("--out", type=Path, default=None, help="also write the JSON here")


def check_rollout_arguments(ap: argparse.ArgumentParser, args: argparse.Namespace) -> None:
    """Refuse, by name, episode counts below 1 (`rollout_arguments`)."""
    for flag, value in (("--episodes", args.episodes), ("--pose-episodes", args.pose_episodes)):
        if value < 1:
            ap.error(f"{flag} must be a positive integer, got {value}")


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    rollout_arguments(ap, ["loop-AP72k", "loop-AP48k", "loop-AP"])
    args = ap.parse_args()
    check_rollout_arguments(ap, args)
    torch.set_num_threads(1)
    models = [BendingPerception.load(m) for m in args.models]
    first = models[0]
    pose_markers, pose_pressure = poses(args.pose_episodes, 50_000)
    priors = {f"mlp{'_with_pressure' if up else ''}": TipPrior(pose_markers, pose_pressure, use_pressure=up)
              for up in (False, True)}
    result: dict[str, object] = {"models": args.models, "episodes": args.episodes, "pose_episodes": args.pose_episodes,
                                 "poses": len(pose_markers), "conditions": {}}
    for cond in ("nominal", "randomised"):
        fr = rollout_frames(n_episodes=args.episodes, seed=EVAL_SEED, randomize=cond == "randomised")
        true, p = fr.markers_mm, fr.pressure_kpa
        mirrored = [forward_batches(m, fr.images, fr.pressure(slice(None), m), 64, True)[1] for m in models]
        _, once, unc_once, _ = forward_batches(first, fr.images, fr.pressure(slice(None), first), 64, False)
        e = _err(mirrored[0], true)
        off = np.linalg.norm(true[:, 2, :2], axis=-1)
        bands = {f"{lo}-{hi}": (off >= lo) & (off < hi) for lo, hi in BANDS_MM}
        by_bend = {name: {"share_of_frames": round(float(sel.mean()), 3), "per_marker_mean_mm": e[sel].mean(0).round(3).tolist()}
                   for name, sel in bands.items() if sel.any()}
        ensemble = {"+".join(args.models[:k]): _summary(_err(np.mean(mirrored[:k], axis=0), true))
                    for k in range(1, len(models) + 1)}
        prior: dict[str, object] = {"cnn": _summary(e)}
        for name, f in priors.items():
            tip = f(mirrored[0][:, :2], p)
            prior[name] = {"floor_tip_mean_mm": round(float(_err(f(true[:, :2], p), true[:, 2]).mean()), 3)}
            for w in (0.25, 0.5, 1.0):
                blend = mirrored[0].copy()
                blend[:, 2] = (1 - w) * blend[:, 2] + w * tip
                prior[name][f"weight_{w}"] = _summary(_err(blend, true))  # type: ignore[index]
        adaptive = {}
        for tau in (1.5, 2.0, 3.0):
            sel = unc_once[:, 2] > tau
            adaptive[f"tip_uncertainty_above_{tau}_mm"] = {
                "readings_per_frame": round(float(1 + 3 * sel.mean()), 2), "share_read_four_times": round(float(sel.mean()), 3),
                **_summary(_err(np.where(sel[:, None, None], mirrored[0], once), true))}
        adaptive["read_once"] = {"readings_per_frame": 1.0, **_summary(_err(once, true))}
        adaptive["mirror_averaged"] = {"readings_per_frame": 4.0, **_summary(e)}
        result["conditions"][cond] = {"frames": len(true), "by_bend_tip_off_axis_mm": by_bend, "ensemble": ensemble,  # type: ignore[index]
                                      "kinematic_prior": prior, "adaptive_mirror": adaptive}
        if cond == "nominal":
            result["int8"] = int8_check(first, fr.images, p)
    text = json.dumps(result, indent=1)
    print(text)
    if args.out is not None:
        args.out.parent.mkdir(parents=True, exist_ok=True)
        tmp = args.out.with_suffix(args.out.suffix + ".tmp")
        tmp.write_text(text + "\n")
        tmp.replace(args.out)


if __name__ == "__main__":
    main()
