"""Train and measure the marker filter (`perception.temporal`) on the CNN's readings of
environment rollouts.

    softfinger train-filter --out runs/filter                  # for the environments' default CNN
    softfinger eval-perception --rollouts --filter runs/filter --out runs/eval-filter

The episodes are those of `eval-perception --rollouts` (random steps, random walks,
feedforward reaches: `agents.perception_eval.iter_episodes`), nominal and randomised,
every step from the reset frame on, each read by the CNN as the environments read it
(`mirror_average` as the model's metadata says unless told). Training seeds start at
70,000 (randomised) and 80,000 (nominal), far from eval-perception's 10,000.

Each episode's readings are written to `<out>/episodes/` as it is collected (one .npz
each, atomically), so an interrupted run resumes where it stopped; the filter is
`<out>/filter.pt` and `filter.json`; a finished run started again says so and does
nothing.
"""

from __future__ import annotations

import contextlib
import io
import os
from dataclasses import asdict, dataclass
from pathlib import Path
from typing import Any

import numpy as np

from perception.files import atomic_write_bytes, atomic_write_json, remove_stale_temporaries
from perception.inference import SHIPPED, BendingPerception, mirror_average_default, resolve_weights
from perception.runtime import torch_threads
from perception.temporal import Episode, MarkerFilter, file_sha256, fit_filter, fit_uncertainty

from .perception_eval import EVAL_SEED, ROLLOUT_POLICIES, forward_batches, iter_episodes

SEED_RANDOMISED = 70_000
SEED_NOMINAL = 80_000
# The fit's torch threads, whatever the machine: its float sums, so the filter it gives,
# depend on the thread count as well as on the seed (measured: the shipped
# filter-AP120k-bent-1320, fitted on 2, is remade bit for bit on 2 threads; fitted on 1,
# the same episodes and seed give a filter whose nominal rollout mean is 0.454 mm, not
# 0.429: benchmarks/filter_seeds.py). The shipped filters were fitted on 2. (Bit for bit
# on the same CPU and torch build; another may still differ.)
FIT_THREADS = 2


@dataclass(frozen=True)
class FilterConfig:
    """What `train_filter` collects and how it fits. These defaults are the shipped
    `filter-AP120k-bent-1320`'s; `filter-AP120k-bent` (0.26.0) is the same with 120
    randomised and 40 nominal episodes a policy (its episodes are the first of these)."""

    weights: str = "loop-AP120k-bent"  # the CNN the filter corrects (a shipped name, model.pt or run folder)
    mirror_average: bool | None = None  # None: as the model's metadata says (as the environments read it)
    episodes_randomised: int = 360  # per rollout policy
    episodes_nominal: int = 80  # per rollout policy
    hidden: int = 128
    epochs: int = 100
    seed: int = 0
    # The uncertainty head (perception.temporal.fit_uncertainty), fitted after the markers'
    # network on the same episodes; 0: none (the observation then keeps the CNN's own).
    uncertainty_epochs: int = 30

    def __post_init__(self) -> None:
        for name in ("episodes_randomised", "episodes_nominal", "hidden", "epochs", "uncertainty_epochs"):
            v = getattr(self, name)
            least = 1 if name in ("hidden", "epochs") else 0
            if not (isinstance(v, int) and not isinstance(v, bool) and v >= least):
                raise ValueError(f"{name} must be an integer >= {least}, got {v!r}")
        if max(self.episodes_randomised, self.episodes_nominal) > 1000:
            raise ValueError(f"at most 1000 episodes per policy (episode seeds are seed + 1000 * policy + episode), got "
                             f"{self.episodes_randomised} randomised and {self.episodes_nominal} nominal")
        if self.episodes_randomised + self.episodes_nominal == 0:
            raise ValueError("a filter needs episodes: episodes_randomised and episodes_nominal are both 0")


def read_episode(model: BendingPerception, episode: dict[str, Any], mirror_average: bool) -> Episode:
    """One rollout episode (`iter_episodes`) read by the CNN, as the filter learns from it."""
    return read_episode_with_uncertainty(model, episode, mirror_average)[0]


def read_episode_with_uncertainty(model: BendingPerception, episode: dict[str, Any],
                                  mirror_average: bool) -> tuple[Episode, np.ndarray, np.ndarray]:
    """`read_episode`, and the CNN's uncertainty (T, 3) mm and novelty (T,) of each frame."""
    _, markers, unc, nov = forward_batches(model, episode["images"], episode["pressure_kpa"] if model.reads_pressure else None,
                                           mirror_average=mirror_average)
    return Episode(markers.astype(np.float64), episode["pressure_kpa"], episode["markers_mm"]), unc, nov


def _save_episode(path: Path, ep: Episode, policy: str, seed: int) -> None:
    buf = io.BytesIO()
    np.savez(buf, cnn_markers_mm=ep.cnn_markers_mm, pressure_kpa=ep.pressure_kpa, true_markers_mm=ep.true_markers_mm,
             policy=np.array(policy), seed=np.array(seed))
    atomic_write_bytes(path, buf.getvalue())


def _load_episode(path: Path) -> Episode:
    with np.load(path) as z:
        return Episode(z["cnn_markers_mm"], z["pressure_kpa"], z["true_markers_mm"])


def collect_episodes(out: str | os.PathLike[str], cfg: FilterConfig, progress: bool = False) -> list[Episode]:
    """The training episodes of `cfg`, read by its CNN: from `<out>/episodes/` where
    already collected (under the same CNN: the folder's `base.json` names it), collected
    and written there otherwise."""
    folder = Path(out) / "episodes"
    folder.mkdir(parents=True, exist_ok=True)
    remove_stale_temporaries(folder)
    weights = resolve_weights(cfg.weights)
    model = BendingPerception.load(weights)
    mirror = mirror_average_default(model.metadata) if cfg.mirror_average is None else bool(cfg.mirror_average)
    # A shipped name as it is; a path made absolute, so that the filter's metadata finds it from anywhere.
    name = str(cfg.weights) if str(cfg.weights) in SHIPPED else str(Path(weights).resolve())
    import gymnasium as gym

    probe = gym.make("SoftFingerReach-v0", obs_mode="state")  # the rate iter_episodes' envs step at (their default)
    control_dt_s = float(probe.unwrapped.control_dt_s)
    probe.close()
    base = {"base_model": name, "base_model_sha256": file_sha256(weights), "mirror_average": mirror,
            "control_dt_s": control_dt_s}
    base_path = folder / "base.json"
    if base_path.exists():
        import json

        held = json.loads(base_path.read_text())
        if "control_dt_s" not in held and {**held, "control_dt_s": control_dt_s} == base:
            # A 0.26.0 folder: its episodes were stepped at the same rate, which it did not record yet.
            atomic_write_json(base_path, base)
            held = base
        if held != base:
            raise ValueError(f"{folder} holds episodes read by another CNN or read mode ({base_path.read_text().strip()}), "
                             f"not {base}: give a new --out")
    else:
        atomic_write_json(base_path, base)
    plan = [(True, SEED_RANDOMISED, cfg.episodes_randomised), (False, SEED_NOMINAL, cfg.episodes_nominal)]
    total = sum(n for _, _, n in plan) * len(ROLLOUT_POLICIES)
    bar = None
    if progress:
        from tqdm import tqdm

        bar = tqdm(total=total, unit="episode", desc="filter episodes")
    episodes: list[Episode] = []
    for randomize, seed, n in plan:
        if n == 0:
            continue
        tag = "randomised" if randomize else "nominal"
        for p_i, policy in enumerate(ROLLOUT_POLICIES):
            todo = [ep for ep in range(n) if not (folder / f"{tag}-{policy}-{ep:04d}.npz").exists()]
            if todo:
                # Episode ep of the p_i-th policy has seed + 1000 * p_i + ep, as in iter_episodes
                # over all policies: collect from the first missing one on, in order.
                start = todo[0]
                if bar is not None:
                    bar.update(start)  # those before it are there
                for ep, e in enumerate(iter_episodes(n - start, seed + 1000 * p_i + start, randomize, policies=(policy,)),
                                       start=start):
                    path = folder / f"{tag}-{policy}-{ep:04d}.npz"
                    if not path.exists():
                        _save_episode(path, read_episode(model, e, mirror), policy, int(e["seed"]))
                    if bar is not None:
                        bar.update(1)
            elif bar is not None:
                bar.update(n)
            episodes += [_load_episode(folder / f"{tag}-{policy}-{ep:04d}.npz") for ep in range(n)]
    if bar is not None:
        bar.close()
    return episodes


def train_filter(out: str | os.PathLike[str], cfg: FilterConfig | None = None, progress: bool = False) -> Path:
    """Collect (or resume collecting) `cfg`'s episodes and fit the filter: `<out>/filter.pt`
    and `filter.json`. A folder that already holds a filter trained with `cfg` is left as
    it is (its path is returned); one that holds the same filter without an uncertainty
    head (0.27.0's, or `uncertainty_epochs=0`) while `cfg` asks for one gets the head
    fitted on its episodes, its markers unchanged; one trained with another configuration
    is refused."""
    cfg = cfg or FilterConfig()
    out = Path(out)
    path = out / "filter.pt"
    want = asdict(cfg)
    if path.exists():
        done = MarkerFilter.load(path)
        # A filter of 0.27.0 or before has no uncertainty head and no key for it.
        theirs = {"uncertainty_epochs": 0, **(done.metadata.get("config") or {})}
        if theirs == want:
            return path
        if {**theirs, "uncertainty_epochs": want["uncertainty_epochs"]} == want and theirs["uncertainty_epochs"] == 0:
            # The same filter asked for with an uncertainty head: fit the head on its episodes (the markers
            # stay), its metadata brought up to date with what the episodes' base.json records.
            episodes = collect_episodes(out, cfg, progress)
            import json

            done.metadata.update(json.loads((out / "episodes" / "base.json").read_text()))
            return _fit_head(done, episodes, cfg, progress).save(path)
        # The flags that name the filter there (a missing head is not among them: asked
        # for with the rest, it is added).
        flags = " ".join(f"--{k.replace('_', '-')} {v}" for k, v in theirs.items()
                         if k in ("episodes_randomised", "episodes_nominal", "hidden", "epochs", "seed", "uncertainty_epochs")
                         and v != want.get(k) and not (k == "uncertainty_epochs" and v == 0))
        raise ValueError(f"{out} holds a filter trained with {theirs}, not {want}: give a new --out"
                         + (f", or {flags} for the one it holds (train-filter's defaults changed in 0.27.0 and 0.28.0)"
                            if flags else ""))
    episodes = collect_episodes(out, cfg, progress)
    import json

    base = json.loads((out / "episodes" / "base.json").read_text())
    bar = None
    if progress:
        from tqdm import tqdm

        bar = tqdm(total=cfg.epochs, unit="epoch", desc="fit")
    with fit_threads():
        filt = fit_filter(episodes, {**base, "config": want}, hidden=cfg.hidden, epochs=cfg.epochs, seed=cfg.seed,
                          progress=None if bar is None else (lambda loss: (bar.update(1), bar.set_postfix(loss=f"{loss:.2e}"))))
    if bar is not None:
        bar.close()
    if cfg.uncertainty_epochs:
        filt = _fit_head(filt, episodes, cfg, progress)
    return filt.save(path)


def fit_threads() -> contextlib.AbstractContextManager[None]:
    """Run with FIT_THREADS torch threads, restoring the setting afterwards."""
    return torch_threads(FIT_THREADS)


def _fit_head(filt: MarkerFilter, episodes: list[Episode], cfg: FilterConfig, progress: bool) -> MarkerFilter:
    """`filt` with the uncertainty head of `cfg` fitted on `episodes`, its config now `cfg`'s."""
    bar = None
    if progress:
        from tqdm import tqdm

        bar = tqdm(total=cfg.uncertainty_epochs, unit="epoch", desc="fit uncertainty")
    with fit_threads():
        with_head = fit_uncertainty(filt, episodes, cfg.uncertainty_epochs, seed=cfg.seed,
                                    progress=None if bar is None else (lambda loss: (bar.update(1), bar.set_postfix(loss=f"{loss:.2f}"))))
    if bar is not None:
        bar.close()
    with_head.metadata["config"] = asdict(cfg)
    return with_head


def filtered_markers(filt: MarkerFilter, episodes: list[Episode]) -> list[np.ndarray]:
    """Each episode's markers (T, 3, 3) mm after the filter, run from its reset frame on."""
    return [m for m, _ in filtered_with_uncertainty(filt, episodes)]


def filtered_with_uncertainty(filt: MarkerFilter, episodes: list[Episode]) -> list[tuple[np.ndarray, np.ndarray | None]]:
    """Each episode's filtered markers (T, 3, 3) mm and, for a filter with the uncertainty
    head, their predicted RMS error (T, 3) mm (before any novelty is added; None without it)."""
    out = []
    for ep in episodes:
        stream = filt.stream(1)
        rows = [stream.step(m[None], p[None]) for m, p in zip(ep.cnn_markers_mm, ep.pressure_kpa)]
        out.append((np.stack([m[0] for m, _ in rows]), None if rows[0][1] is None else np.stack([u[0] for _, u in rows])))
    return out


class EpisodeReader:
    """Reads each rollout episode (`iter_episodes`) it is called with by a filter's CNN, as
    the filter reads in the environments; `episodes` holds the readings with the frames'
    policy, net command and light, for `filter_report`."""

    def __init__(self, filt: MarkerFilter) -> None:
        self.model = BendingPerception.load(filt.metadata["base_model"])
        filt.check_base(resolve_weights(filt.metadata["base_model"]), filt.mirror_average, "evaluate_filter")
        self.mirror_average = filt.mirror_average
        self.episodes: list[tuple[Episode, dict[str, Any]]] = []

    def __call__(self, e: dict[str, Any]) -> None:
        ep, unc, nov = read_episode_with_uncertainty(self.model, e, self.mirror_average)
        self.episodes.append((ep, {"policy": e["policy"], "net_command": e["net_command"], "lighting": e["lighting"],
                               "cnn_uncertainty_mm": unc, "novelty_excess_mm": self.model.novelty_excess_mm(nov)}))


def filter_report(filt: MarkerFilter, episodes: list[tuple[Episode, dict[str, Any]]], frame_stride: int = 2) -> dict[str, Any]:
    """eval-perception's rollout figures (`rollout_report`: overall, per policy, per light,
    the heat map) of the CNN alone and with the filter on episodes read by an `EpisodeReader`,
    on every `frame_stride`-th step (the frames `rollout_frames` takes). The filter runs on
    every step from the reset frame, as in the environments."""
    from .perception_eval import RolloutFrames, rollout_report, uncertainty_vs_error

    sel = slice(1, None, frame_stride)  # step t is row t + 1, as rollout_frames takes them
    raw, filtered, frames, cnn_unc, filt_unc = [], [], [], [], []
    for ep, meta in episodes:
        raw.append(ep.cnn_markers_mm[sel])
        markers, rms = filtered_with_uncertainty(filt, [ep])[0]
        filtered.append(markers[sel])
        if "cnn_uncertainty_mm" in meta:
            cnn_unc.append(meta["cnn_uncertainty_mm"][sel])
            if rms is not None:  # as the environments report it: the head's error plus what novelty adds
                filt_unc.append((rms + meta["novelty_excess_mm"])[sel])
        frames.append(RolloutFrames(np.empty((len(raw[-1]), 0)), ep.true_markers_mm[sel], meta["net_command"][sel],
                                    np.array([meta["policy"]] * len(raw[-1])), meta["lighting"][sel]))
    cat = RolloutFrames(*(np.concatenate([getattr(f, k) for f in frames])
                          for k in ("images", "markers_mm", "net_command", "policy", "lighting")))
    cnn_err = np.linalg.norm(np.concatenate(raw) - cat.markers_mm, axis=-1)
    filt_err = np.linalg.norm(np.concatenate(filtered) - cat.markers_mm, axis=-1)
    out = {"cnn": rollout_report(cnn_err, cat), "filtered": rollout_report(filt_err, cat), "frames": len(cat.markers_mm)}
    def judged(pred: np.ndarray, err: np.ndarray) -> dict[str, Any]:
        rows = np.isfinite(pred).all(axis=1) & np.isfinite(err).all(axis=1)  # a non-finite reading is flagged, not judged
        return {**uncertainty_vs_error(pred[rows], err[rows]), "frames": int(rows.sum())}

    if len(cnn_unc) == len(episodes) and np.isfinite(np.concatenate(cnn_unc)).any():  # a CNN with the uncertainty head
        cu = np.concatenate(cnn_unc)
        out["cnn"]["uncertainty"] = judged(cu, cnn_err)
        # what the observation's uncertainty would say of the filtered markers without the filter's head
        out["filtered"]["cnn_uncertainty"] = judged(cu, filt_err)
    if filt_unc and len(filt_unc) == len(episodes):
        out["filtered"]["uncertainty"] = judged(np.concatenate(filt_unc), filt_err)
    return out


def evaluate_filter(filt: MarkerFilter, n_episodes: int = 10, seed: int = EVAL_SEED, randomize: bool = False,
                    lighting: str = "common", frame_stride: int = 2, progress: bool = False) -> dict[str, Any]:
    """eval-perception's rollout figures of the filter's CNN alone and with the filter
    (`filter_report`), on the same frames as `eval-perception --rollouts` (every
    `frame_stride`-th step of the same episodes)."""
    read = EpisodeReader(filt)
    eps = iter_episodes(n_episodes, seed, randomize, lighting)
    if progress:
        from tqdm import tqdm

        eps = tqdm(eps, total=n_episodes * len(ROLLOUT_POLICIES), unit="episode", desc="rollouts")
    for e in eps:
        read(e)
    rep = filter_report(filt, read.episodes, frame_stride)
    return {
        "method": read.model.method,
        "cnn": rep["cnn"],
        "filtered": rep["filtered"],
        "rollouts": {"episodes_per_policy": n_episodes, "seed": seed, "randomize": randomize, "frames": rep["frames"],
                     "mirror_average": filt.mirror_average, "base_model": filt.metadata["base_model"]},
    }


__all__ = ["FilterConfig", "SEED_NOMINAL", "SEED_RANDOMISED", "EpisodeReader", "collect_episodes", "evaluate_filter",
           "FIT_THREADS", "filter_report", "filtered_markers", "fit_threads", "filtered_with_uncertainty", "read_episode_with_uncertainty",
           "read_episode", "train_filter"]
