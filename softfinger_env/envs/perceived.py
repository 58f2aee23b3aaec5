"""The perceived observation: the embedded camera's CNN view passed through the trained
perception (`perception.inference.BendingPerception`), the same object that reads
real frames.

- `Perceiver` runs the CNN on a batch of frames and turns its output into observation
  entries (`markers` with exactly the key, scaling and frame of `obs_mode="state"`,
  and `direction_probs`) and info entries (`markers_pred_mm`, `direction_pred`,
  `perception_error_mm`).
- `obs_mode="perception"` uses it inside each environment, one frame a step.
- `PerceivedVectorEnv` wraps a Gymnasium vector env whose sub-envs render
  (`obs_mode="image"`) and runs the CNN once per step over all their frames in the
  main process; `make_perceived_vec` builds one. `agents.vec_env.VecPerceived` is the
  same for Stable-Baselines3's `VecEnv`.
"""

from __future__ import annotations

import functools
import os
from typing import Any

import gymnasium as gym
import numpy as np
from gymnasium import spaces
from gymnasium.vector import AutoresetMode, VectorEnv, VectorWrapper
from gymnasium.vector.utils import batch_space

from perception.directions import DIRECTIONS
from perception.labels import MARKER_SCALE_MM
from perception.runtime import BACKENDS, check_num_threads, torch_threads

# torch and the CNN are imported where a Perceiver is made, not with softfinger_env:
# state and image environments (and their worker processes) never load them.

# loop-AP72k (loop-A that also reads the measured chamber pressures, on 72,000 loop
# frames) fine-tuned on 48,000 more, the frames whose tip lies far off the axis (where
# the camera loses sight of the tip section) drawn twice as often; read with its three
# mirror images: on the environments' rollouts 0.54 / 0.59 mm mean
# (nominal / randomised) against loop-AP72k's 0.56 / 0.59 read the same way, and the
# closed loop on a 20 % softer finger 94 % against 90 % on 200 seeds (README).
DEFAULT_PERCEPTION_MODEL = "loop-AP120k-bent"
# The defaults of earlier versions (0.12.0; 0.13.0-0.14.0; 0.15.0-0.22.0): a run or demo
# recorded with one of them, and not asked for another now, was made under that default,
# not another config.
EARLIER_DEFAULT_PERCEPTION_MODELS = ("loop-AP", "loop-AP48k", "loop-AP72k")
# None: each model as its metadata says (`BendingPerception.mirror_average_default`).
# loop-AP120k-bent, loop-AP120k-slim, loop-AP72k and loop-AP48k are read with their three mirror images and
# the four readings averaged (perception.inference.mirror_averaged): on loop-AP120k-bent's
# rollouts 0.54 / 0.59 mm mean against 0.83 / 0.81 read once, for four CNN readings a
# frame (README).
DEFAULT_PERCEPTION_MIRROR_AVERAGE: bool | None = None


def resolve_mirror_average(model: str | os.PathLike[str], mirror_average: bool | None) -> bool:
    """`mirror_average` as given, or for None the model's own default (its metadata's
    `mirror_average`), read from its metadata file without loading the network."""
    if mirror_average is not None:
        return bool(mirror_average)
    import json

    from perception.inference import mirror_average_default, resolve_weights

    return mirror_average_default(json.loads(resolve_weights(model).with_suffix(".json").read_text()))
# Where the CNN runs (`Perceiver`). perception.runtime loads onnxruntime only when a session is made.
PERCEPTION_BACKENDS = BACKENDS
DEFAULT_PERCEPTION_BACKEND = "onnxruntime"
PERCEPTION_INFO_KEYS = ("markers_pred_mm", "direction_pred", "perception_error_mm", "perception_plausible",
                        "perception_uncertainty_mm", "markers_cnn_mm", "perception_uncertainty_cnn_mm")
# A predicted error of l (100 mm) or more says only "do not trust this frame": the
# observation's uncertainty entry is clipped there, so its space is bounded.
MAX_UNCERTAINTY = 1.0


@functools.lru_cache(maxsize=8)
def _load(path: str) -> Any:
    # One copy per process however many environments use it: inference has no state.
    from perception.inference import BendingPerception

    return BendingPerception.load(path)


@functools.lru_cache(maxsize=8)
def _onnx(path: str, num_threads: int) -> Any:
    # One session per model and thread count in a process (exporting takes about 2 s).
    from perception.runtime import OnnxCNN

    return OnnxCNN(_load(path), num_threads)


def perception_spaces(uncertainty: bool = False) -> dict[str, spaces.Space]:
    """The entries the perceived observation adds to `target` and `pressure`
    (`uncertainty` for a model that predicts its own error)."""
    out: dict[str, spaces.Space] = {
        "markers": spaces.Box(-1.2, 1.2, shape=(9,), dtype=np.float32),
        "direction_probs": spaces.Box(0.0, 1.0, shape=(len(DIRECTIONS),), dtype=np.float32),
    }
    if uncertainty:
        out["uncertainty"] = spaces.Box(0.0, MAX_UNCERTAINTY, shape=(3,), dtype=np.float32)
    return out


# The env keywords that configure the perception: a vector wrapper runs it for its
# sub-envs, which render, so they are not passed to them.
PERCEPTION_KWARGS = ("perception_model", "perception_threads", "perception_backend", "perception_mirror_average",
                     "perception_filter")


def check_perception_settings(num_threads: Any, backend: Any, mirror_average: Any = None) -> None:
    """Refuse a thread count, backend or mirror setting that `Perceiver` cannot use,
    naming the value (vector-env makers call it before they start workers)."""
    check_num_threads(num_threads, "perception_threads", zero="the backend's default")
    if backend not in PERCEPTION_BACKENDS:
        raise ValueError(f"perception_backend must be one of {PERCEPTION_BACKENDS}, got {backend!r}")
    if mirror_average is not None and not isinstance(mirror_average, (bool, np.bool_)):
        raise ValueError(f"perception_mirror_average must be True, False or None (the model's own default), "
                         f"got {mirror_average!r}")


class Perceiver:
    """The trained CNN as an observation: `model` is a shipped name ("loop-AP120k-bent",
    the default, which also reads the measured chamber pressures; "loop-AP120k-slim", its
    network pruned to 38 % of the multiply-adds and trained again; "loop-AP72k", the
    default before it; "loop-AP48k" and "loop-AP", the same kind on fewer frames;
    "loop-A", "default-A", "default-B"), a model.pt or a training run folder; `num_threads` CPU
    threads for its forward pass (0: one per CPU the process may run on with ONNX
    Runtime, torch's own setting with torch); `backend`
    runs it on "onnxruntime" (the default: the same network and weights, exported in
    memory, a frame in about 0.7 of torch's time on one thread; `perception.runtime`) or
    on "torch" (`BendingPerception.forward_full`, torch's threads set for each forward
    and restored after it); `mirror_average` reads each frame and its three mirror images
    and averages them (`perception.inference.mirror_averaged`: on loop-AP72k's rollouts
    27-28 % less marker error, on loop-AP120k-bent's 27-35 %, four CNN readings a frame);
    None: as the model's metadata says (`BendingPerception.mirror_average_default`:
    loop-AP120k-bent, loop-AP120k-slim, loop-AP72k and loop-AP48k yes, the others no);
    `marker_filter` (the envs' `perception_filter`) corrects the markers from each env's
    history (`perception.temporal`: "filter-AP120k-bent-1320" or "filter-AP120k-bent" for
    the default model read mirror-averaged, a filter.pt or a train-filter folder; refused for another model or
    read mode), one step per env per call of `filter_step`, restarted by `reset_filter`;
    a filter with the uncertainty head (both shipped, 0.28.0) gives the observation's
    `uncertainty` too, the CNN's own then in info's `perception_uncertainty_cnn_mm`."""

    def __init__(self, model: str | os.PathLike[str] = DEFAULT_PERCEPTION_MODEL, num_threads: int = 0,
                 backend: str = DEFAULT_PERCEPTION_BACKEND,
                 mirror_average: bool | None = DEFAULT_PERCEPTION_MIRROR_AVERAGE,
                 marker_filter: str | os.PathLike[str] | None = None) -> None:
        from perception.inference import resolve_weights

        check_perception_settings(num_threads, backend, mirror_average)
        self.path = str(resolve_weights(model))  # fails now, naming the model, if it does not exist
        self.name = str(model)  # as the user gave it, for messages
        self.num_threads = int(num_threads)
        self.backend = backend
        meta = self.model.metadata
        self.input_hw = (int(meta["input_hw"][0]), int(meta["input_hw"][1]))
        self.has_uncertainty = bool(self.model.has_uncertainty)
        self.reads_pressure = bool(self.model.reads_pressure)
        self.mirror_average = self.model.mirror_average_default if mirror_average is None else bool(mirror_average)
        # The marker filter over time (`perception.temporal`): None, or a filter trained on
        # this model read this way (refused otherwise), with one history per env.
        self.marker_filter = None
        self._stream: Any = None
        if marker_filter is not None:
            from perception.temporal import MarkerFilter

            self.marker_filter = MarkerFilter.load(marker_filter)
            self.marker_filter.check_base(self.path, self.mirror_average, f"perception_filter {str(marker_filter)!r}")
        # The envs' maximum pressure (kPa), which the observation's `pressure` is a fraction
        # of: `perceive_batch` turns it back into kPa for a model that reads pressures. The
        # vector wrappers set it from their sub-envs.
        self.max_kpa: float | None = None

    def set_max_kpa(self, max_kpa: float, who: str) -> None:
        """Say the envs' maximum pressure (kPa). For a model that reads pressures it must lie
        within the pressures the model was trained on: above them the CNN would be asked
        about pressures it has never seen, so this refuses, naming both, when the env is made
        rather than at the first high command."""
        self.model.check_max_kpa(max_kpa, who, repr(self.name))
        self.max_kpa = float(max_kpa)

    def check_sub_env_rates(self, control_dt_s: Any, who: str) -> None:
        """With a marker filter, refuse sub-envs stepped at another control period than its
        episodes (`get_attr("control_dt_s")`); nothing otherwise."""
        if self.marker_filter is not None:
            for dt in control_dt_s:
                self.marker_filter.check_rate(float(dt), who)

    def set_sub_env_max_kpa(self, values: Any, who: str) -> None:
        """`set_max_kpa` from a vector env's sub-envs (`get_attr("max_kpa")`), for a model
        that reads pressures or a marker filter (they must then agree: `sub_env_max_kpa`);
        nothing otherwise."""
        if self.needs_pressure:
            self.set_max_kpa(sub_env_max_kpa(values, who), who)

    @property
    def needs_pressure(self) -> bool:
        """Whether the measured pressures must come with each frame (the model reads them, or the filter does)."""
        return self.reads_pressure or self.marker_filter is not None

    def reset_filter(self, mask: Any = None) -> None:
        """Start the marker filter's history afresh for every env (`mask` None) or the
        masked ones; nothing without a filter (or before its first step)."""
        if self._stream is not None:
            self._stream.reset(mask)

    def filter_step(self, markers_mm: np.ndarray, pressure_kpa: np.ndarray, probs: np.ndarray, plausible_: np.ndarray,
                    uncertainty_mm: np.ndarray | None = None, novelty: np.ndarray | None = None,
                    active: Any = None) -> tuple[np.ndarray, np.ndarray, np.ndarray | None]:
        """One step of the marker filter over a batch (the same envs, in the same order,
        every step; `active` (N,) bool: the rows that step now, None: all): the filtered
        markers (N, 3, 3) mm, the plausibility flags, now also judged on them, and each
        marker's uncertainty (N, 3) mm. With the filter's uncertainty head that is its
        predicted RMS error of the filtered markers plus what the frame's `novelty` adds
        (`BendingPerception.novelty_excess_mm`, as the CNN's own adds it, of the mean
        novelty where the frame was read with its mirror images; required with the head;
        NaN on rows the filter passed unchanged, which the observation reads as the largest);
        without the head, the CNN's `uncertainty_mm` as given. Without a filter, all three
        as given. (A CNN without its own uncertainty head gives the observation no
        `uncertainty` entry, so a filter's head is then not seen there.)"""
        if self.marker_filter is None:
            return markers_mm, plausible_, uncertainty_mm
        from perception.inference import plausible

        if self._stream is None:
            self._stream = self.marker_filter.stream(len(markers_mm))
        elif self._stream.n != len(markers_mm):
            raise ValueError(f"the marker filter keeps one history per env: it has {self._stream.n}, this batch has "
                             f"{len(markers_mm)} (the same envs, in the same order, every step)")
        if self.marker_filter.has_uncertainty and novelty is None:  # before the history steps
            raise ValueError("filter_step: this marker filter predicts its own error, to which the frames' novelty adds "
                             "(Perceiver.read gives it); pass novelty (N,)")
        out, rms = self._stream.step(markers_mm, pressure_kpa, active)
        unc = uncertainty_mm if rms is None else rms + self.model.novelty_excess_mm(novelty)
        return out, plausible_ & plausible(out, probs), unc

    def spaces(self) -> dict[str, spaces.Space]:
        """The observation entries this model gives (`perception_spaces` for its heads)."""
        return perception_spaces(self.has_uncertainty)

    @property
    def model(self) -> Any:
        """The `BendingPerception` (loaded once per process)."""
        return _load(self.path)

    def __call__(self, images: np.ndarray, pressure_kpa: np.ndarray | None = None) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
        """`read`'s markers, probabilities, uncertainty and plausible flags (no novelty)."""
        return self.read(images, pressure_kpa)[:4]

    def read(self, images: np.ndarray, pressure_kpa: np.ndarray | None = None) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
        """Markers (N, 3, 3) mm, direction probabilities (N, 4), each marker's predicted
        RMS error (N, 3) mm (NaN for a model without an uncertainty head) and whether the
        output is plausible (N,) bool (`perception.inference.plausible`: the markers fit
        the finger, the frame is not blank and, for a model with the head, not unlike its
        training frames) of a batch of CNN views (N, 115, 224, 3) uint8 (or full 640x480
        frames), and each frame's novelty (N,) (NaN without the head). `pressure_kpa`:
        the measured chamber pressures (N, 4) when the frames were rendered, kPa; a model
        that reads them (`reads_pressure`, `loop-AP`) needs them, the others do not look at them."""
        from perception.inference import mirror_averaged, plausible

        m = self.model
        images = np.asarray(images)
        x = m.preprocess(images)
        p = pressure_kpa if self.reads_pressure else None  # the model refuses a missing one, naming the shape
        if self.backend == "onnxruntime":
            forward = _onnx(self.path, self.num_threads)
            probs, markers, unc, nov = mirror_averaged(forward, x, p) if self.mirror_average else forward(x, p)
        else:
            with torch_threads(self.num_threads):
                probs, markers, unc, nov = m.forward_full(x, p, self.mirror_average)
        return markers.astype(np.float64), probs.astype(np.float32), unc, plausible(markers, probs, nov, images), nov

    def perceived_space(self, rendered: spaces.Space, who: str) -> spaces.Dict:
        """The observation space of `rendered` (an `obs_mode="image"` space) once perceived:
        `image` replaced by the perception entries. `who` names the caller in errors."""
        if not (isinstance(rendered, spaces.Dict) and "image" in rendered.spaces):
            raise ValueError(
                f"{who} needs envs with obs_mode='image' (they render, the wrapper perceives); "
                f"got an observation space with keys {list(getattr(rendered, 'spaces', {}))}"
            )
        if tuple(rendered["image"].shape[:2]) != self.input_hw:
            raise ValueError(f"{who}: the envs render {rendered['image'].shape[:2]} images, the model reads {self.input_hw}")
        keep = {k: v for k, v in rendered.spaces.items() if k != "image"}
        return spaces.Dict({**keep, **self.spaces()})

    def perceive_batch(self, obs: dict[str, np.ndarray], reset: Any = None) -> tuple[dict[str, np.ndarray], np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
        """A batch of rendered observations, perceived: (observations, markers (N, 3, 3) mm,
        probabilities (N, 4), predicted errors (N, 3) mm, plausible (N,)). With a marker
        filter these are one step of every env's history (`reset`: (N,) True where an
        episode starts with this frame, None: none does) and the markers are filtered."""
        markers, probs, unc, ok, pressure, nov = self.read_batch(obs)
        if self.marker_filter is not None:
            if reset is not None:
                self.reset_filter(reset)
            markers, ok, unc = self.filter_step(markers, pressure, probs, ok, unc, nov)
        return self.perceived(obs, markers, probs, unc), markers, probs, unc, ok

    def read_batch(self, obs: dict[str, np.ndarray]) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray, np.ndarray | None, np.ndarray]:
        """The CNN's reading of a batch of rendered observations, before any filter:
        markers (N, 3, 3) mm, probabilities, predicted errors, plausible, the measured
        pressures (N, 4) kPa (None where neither the model nor a filter reads them) and
        the novelty (N,)."""
        pressure = None
        if self.needs_pressure:
            if self.max_kpa is None:
                raise RuntimeError("Perceiver.max_kpa is unset: the wrapper must say what the observation's pressure is a fraction of")
            pressure = np.asarray(obs["pressure"], dtype=np.float64) * self.max_kpa
        markers, probs, unc, ok, nov = self.read(obs["image"], pressure if self.reads_pressure else None)
        return markers, probs, unc, ok, pressure, nov

    def perceived(self, obs: dict[str, np.ndarray], markers: np.ndarray, probs: np.ndarray, unc: np.ndarray) -> dict[str, np.ndarray]:
        """Rendered observations with `image` replaced by these perception entries."""
        out = {k: v for k, v in obs.items() if k != "image"}
        out.update(self.observation(markers, probs, unc))
        return out

    def observation(self, markers_mm: np.ndarray, probs: np.ndarray, uncertainty_mm: np.ndarray) -> dict[str, np.ndarray]:
        """Observation entries of one prediction ((3, 3), (4,), (3,)) or a batch ((N, 3, 3), (N, 4), (N, 3))."""
        lead = markers_mm.shape[:-2]
        # Inside the spaces whatever the CNN gives: a non-finite output becomes 0 (the
        # base) and the frame is flagged in info (`perception_plausible`, which keeps the
        # raw values in `markers_pred_mm`), so a NaN never reaches a policy as an observation.
        markers = np.nan_to_num(markers_mm.reshape(*lead, 9) / MARKER_SCALE_MM, nan=0.0, posinf=1.2, neginf=-1.2)
        out = {
            "markers": np.clip(markers, -1.2, 1.2).astype(np.float32),
            "direction_probs": np.nan_to_num(np.asarray(probs, dtype=np.float32), nan=0.0),
        }
        if self.has_uncertainty:
            # NaN (a non-finite output) reads as the largest uncertainty, never as certainty.
            u = np.nan_to_num(np.asarray(uncertainty_mm, dtype=np.float64) / MARKER_SCALE_MM, nan=MAX_UNCERTAINTY)
            out["uncertainty"] = np.clip(u, 0.0, MAX_UNCERTAINTY).astype(np.float32)
        return out

    @staticmethod
    def info(markers_mm: np.ndarray, probs: np.ndarray, markers_true_mm: np.ndarray,
             uncertainty_mm: np.ndarray | None = None, plausible_: bool | None = None,
             cnn_markers_mm: np.ndarray | None = None, cnn_uncertainty_mm: np.ndarray | None = None) -> dict[str, Any]:
        """Info entries of one prediction, measured against the true markers (3, 3) mm.
        `plausible_`: the flag `__call__` gave (None: judged from the markers alone);
        `cnn_markers_mm`, `cnn_uncertainty_mm`: with a marker filter, the CNN's markers
        and uncertainty before it."""
        from perception.inference import plausible

        if plausible_ is None:
            plausible_ = bool(plausible(markers_mm[None], np.asarray(probs)[None])[0])
        out = {
            "markers_pred_mm": np.array(markers_mm, dtype=np.float64),
            "direction_pred": DIRECTIONS[int(np.argmax(probs))],
            "perception_error_mm": float(np.linalg.norm(markers_mm - markers_true_mm, axis=-1).mean()),
            "perception_plausible": bool(plausible_),
        }
        if uncertainty_mm is not None:  # a model with the uncertainty head: always present
            out["perception_uncertainty_mm"] = np.array(uncertainty_mm, dtype=np.float64)
        if cnn_markers_mm is not None:
            out["markers_cnn_mm"] = np.array(cnn_markers_mm, dtype=np.float64)
        if cnn_uncertainty_mm is not None:
            out["perception_uncertainty_cnn_mm"] = np.array(cnn_uncertainty_mm, dtype=np.float64)
        return out


def sub_env_max_kpa(values: Any, who: str) -> float:
    """The one maximum pressure (kPa) of a vector env's sub-envs (`get_attr("max_kpa")`)."""
    vals = {float(v) for v in values}
    if len(vals) != 1:
        raise ValueError(f"{who}: the sub-envs' maximum pressures differ ({sorted(vals)} kPa); one perception model "
                         f"reading pressures needs one scale")
    return vals.pop()


class PerceivedVectorEnv(VectorWrapper):
    """A Gymnasium vector env of softfinger sub-envs in `obs_mode="image"`, observed
    through the CNN: one batched forward per step for all sub-envs, in this process.

    Observations and infos are those of `obs_mode="perception"`, batched (infos carry
    Gymnasium's `_key` masks); `image` is dropped. Build one with `make_perceived_vec`.
    """

    def __init__(self, env: VectorEnv, perception_model: str | os.PathLike[str] = DEFAULT_PERCEPTION_MODEL,
                 perception_threads: int = 0, perception_backend: str = DEFAULT_PERCEPTION_BACKEND,
                 perception_mirror_average: bool | None = DEFAULT_PERCEPTION_MIRROR_AVERAGE,
                 perception_filter: str | os.PathLike[str] | None = None) -> None:
        super().__init__(env)
        mode = env.metadata.get("autoreset_mode", AutoresetMode.NEXT_STEP)
        if mode != AutoresetMode.NEXT_STEP:
            raise ValueError(
                f"PerceivedVectorEnv supports Gymnasium's default autoreset mode NEXT_STEP, got {mode!r}: "
                "build the vector env without autoreset_mode"
            )
        self.perceiver = Perceiver(perception_model, perception_threads, perception_backend, perception_mirror_average,
                                   perception_filter)
        self.single_observation_space = self.perceiver.perceived_space(env.single_observation_space, "PerceivedVectorEnv")
        # Sub-envs whose episode ended on the last step: in NEXT_STEP autoreset their next
        # frame is a new episode's first, where the marker filter's history starts afresh.
        self._ended = np.zeros(self.num_envs, dtype=bool)
        # The last perception of each sub-env (the CNN's markers, probabilities, uncertainty,
        # plausible and novelty; then the markers, plausible and uncertainty the observation
        # got): what a partial reset gives the sub-envs it leaves.
        self._last: tuple[np.ndarray, ...] | None = None
        self.perceiver.set_sub_env_max_kpa(env.get_attr("max_kpa"), "PerceivedVectorEnv")
        self.perceiver.check_sub_env_rates(env.get_attr("control_dt_s"), "PerceivedVectorEnv")
        self.observation_space = batch_space(self.single_observation_space, self.num_envs)

    def _perceive(self, obs: dict[str, np.ndarray], info: dict[str, Any], reset: np.ndarray,
                  fresh: np.ndarray | None = None) -> tuple[dict[str, np.ndarray], dict[str, Any]]:
        """Perceive a batch of rendered observations. `reset`: (N,) True where an episode
        starts with this frame; `fresh`: (N,) True where the frame is new (None: all). A
        partial reset (`options["reset_mask"]`) hands back the other sub-envs' last frames:
        their perception is the one they last gave, and their filter history does not step."""
        n = self.num_envs
        fresh = np.ones(n, dtype=bool) if fresh is None else fresh
        if fresh.all():
            markers, probs, unc, ok, pressure, nov = self.perceiver.read_batch(obs)
        else:
            part = self.perceiver.read_batch({k: np.asarray(v)[fresh] for k, v in obs.items()})
            markers, probs, unc, ok, nov = (last.copy() for last in self._last[:5])
            for whole, new in zip((markers, probs, unc, ok, nov), part[:4] + part[5:]):
                whole[fresh] = new
            pressure = None if part[4] is None else np.asarray(obs["pressure"], dtype=np.float64) * self.perceiver.max_kpa
        info = dict(info)
        cnn, cnn_ok, cnn_unc = markers, ok, unc
        if self.perceiver.marker_filter is not None:
            info["markers_cnn_mm"] = cnn
            if self.perceiver.has_uncertainty:
                info["perception_uncertainty_cnn_mm"] = cnn_unc
            self.perceiver.reset_filter(reset)
            markers, ok, unc = self.perceiver.filter_step(cnn, pressure, probs, cnn_ok, cnn_unc, nov, active=fresh)
            if not fresh.all():  # the rows the filter did not step pass unchanged: theirs is their last filtered reading
                markers[~fresh], ok[~fresh] = self._last[5][~fresh], self._last[6][~fresh]
                unc = unc.copy()
                unc[~fresh] = self._last[7][~fresh]
        # Copies: the arrays handed out in info may be changed by the caller.
        self._last = tuple(np.array(a, copy=True) for a in (cnn, probs, cnn_unc, cnn_ok, nov, markers, ok, unc))
        out = self.perceiver.perceived(obs, markers, probs, unc)
        if self.perceiver.has_uncertainty:
            info["perception_uncertainty_mm"] = unc
        true = info.get("markers_true_mm")
        info["markers_pred_mm"] = markers
        info["direction_pred"] = np.array([DIRECTIONS[i] for i in probs.argmax(axis=1)], dtype=object)
        if true is not None:
            info["perception_error_mm"] = np.linalg.norm(markers - np.asarray(true, dtype=np.float64), axis=-1).mean(axis=1)
        info["perception_plausible"] = ok
        for key in PERCEPTION_INFO_KEYS:
            if key in info:
                info[f"_{key}"] = fresh.copy()  # as Gymnasium's own entries: the sub-envs this call stepped or reset
        return out, info

    def _dead_workers(self) -> str:
        procs = getattr(self.env.unwrapped, "processes", None) or []
        dead = [(i, p.exitcode) for i, p in enumerate(procs) if p.exitcode is not None]
        return ", ".join(f"worker {i} (exit code {code}{'' if code >= 0 else ', killed by signal ' + str(-code)})"
                         for i, code in dead) or "a worker"

    def _call(self, fn: Any, *args: Any, **kwargs: Any) -> Any:
        try:
            return fn(*args, **kwargs)
        except (BrokenPipeError, EOFError, ConnectionResetError) as exc:
            raise RuntimeError(f"{self._dead_workers()} of the vector env died; close it and make a new one") from exc

    def reset(self, *, seed: int | list[int] | None = None, options: dict[str, Any] | None = None):
        """Reset every sub-env, or those of `options["reset_mask"]` (Gymnasium's partial
        reset: the others keep their episode, their last observation and their filter history)."""
        # Read before the vector env, which pops it from `options` (and checks it).
        mask = None if not options or "reset_mask" not in options else options["reset_mask"]
        partial = mask is not None and not bool(np.all(mask))
        if partial and self._last is None:
            raise ValueError("PerceivedVectorEnv: a partial reset (options['reset_mask']) comes after a reset of every "
                             "sub-env: the others keep the perception that gave them")
        obs, info = self._call(self.env.reset, seed=seed, options=options)
        if not partial:
            self._ended[:] = False
            return self._perceive(obs, info, np.ones(self.num_envs, dtype=bool))
        mask = np.asarray(mask, dtype=bool)
        self._ended[mask] = False
        return self._perceive(obs, info, mask, fresh=mask)

    def step(self, actions: np.ndarray):
        obs, reward, terminated, truncated, info = self._call(self.env.step, actions)
        obs, info = self._perceive(obs, info, self._ended)
        self._ended = np.asarray(terminated, dtype=bool) | np.asarray(truncated, dtype=bool)
        return obs, reward, terminated, truncated, info

    def close(self, **kwargs: Any) -> None:
        """Close the workers; with a dead one, terminate the rest instead of waiting on them."""
        try:
            self.env.close(**kwargs)
        except (BrokenPipeError, EOFError, ConnectionResetError):
            self.env.close(terminate=True)


def make_perceived_vec(
    env_id: str,
    num_envs: int,
    vectorization_mode: str = "async",
    perception_model: str | os.PathLike[str] = DEFAULT_PERCEPTION_MODEL,
    perception_threads: int = 0,
    perception_backend: str = DEFAULT_PERCEPTION_BACKEND,
    perception_mirror_average: bool | None = DEFAULT_PERCEPTION_MIRROR_AVERAGE,
    perception_filter: str | os.PathLike[str] | None = None,
    vector_kwargs: dict[str, Any] | None = None,
    num_workers: int | None = None,
    **env_kwargs: Any,
) -> PerceivedVectorEnv:
    """`num_envs` sub-envs that render, wrapped so that the CNN runs once per step over
    all of them. "async": worker processes, `num_workers` of them (default: one per CPU
    this process may run on, at most one a sub-env), each stepping its share of the
    sub-envs (`softfinger_env.envs.workers.GroupedAsyncVectorEnv`; README "Worker
    processes" measures it); with one worker a sub-env, Gymnasium's own
    `AsyncVectorEnv` (`gym.make_vec`). Workers start by "forkserver": a fork of a
    process that has rendered would inherit its GL context. "sync": the sub-envs in
    this process (`gym.make_vec`). `vector_kwargs` go to the vector env; `wrappers`
    (in `env_kwargs`, as `gym.make_vec` takes it) wrap each sub-env."""
    if "obs_mode" in env_kwargs and env_kwargs["obs_mode"] not in ("perception", "image"):
        raise ValueError(f"make_perceived_vec makes perceived observations; obs_mode {env_kwargs['obs_mode']!r} is not one")
    check_perception_settings(perception_threads, perception_backend, perception_mirror_average)  # before any worker starts
    env_kwargs = {k: v for k, v in env_kwargs.items() if k not in ("obs_mode", *PERCEPTION_KWARGS)}
    vector_kwargs = dict(vector_kwargs or {})
    venv: VectorEnv
    vectorization_mode = getattr(vectorization_mode, "value", vectorization_mode)  # gym.VectorizeMode too
    if vectorization_mode == "async":
        from .workers import GroupedAsyncVectorEnv, check_num_workers

        workers = check_num_workers(num_workers, num_envs)
        vector_kwargs.setdefault("context", "forkserver")
        if workers < num_envs:
            unknown = sorted(set(vector_kwargs) - GROUPED_VECTOR_KWARGS)
            if unknown:
                raise ValueError(f"make_perceived_vec with {workers} workers for {num_envs} sub-envs takes vector_kwargs "
                                 f"{sorted(GROUPED_VECTOR_KWARGS)}, not {unknown} (AsyncVectorEnv's: pass "
                                 f"num_workers={num_envs} for one worker a sub-env)")
            wrappers = env_kwargs.pop("wrappers", None)  # gym.make_vec's keyword, not the env's
            make = functools.partial(_make_sub_env, env_id, tuple(wrappers or ()), {"obs_mode": "image", **env_kwargs})
            venv = GroupedAsyncVectorEnv([make] * num_envs, num_workers=workers, **vector_kwargs)
        else:
            venv = gym.make_vec(env_id, num_envs=num_envs, vectorization_mode="async", vector_kwargs=vector_kwargs,
                                obs_mode="image", **env_kwargs)
    else:
        if num_workers is not None:
            raise ValueError(f"num_workers is for vectorization_mode='async' (worker processes); got {num_workers!r} "
                             f"with vectorization_mode={vectorization_mode!r}")
        venv = gym.make_vec(env_id, num_envs=num_envs, vectorization_mode=vectorization_mode,
                            vector_kwargs=vector_kwargs, obs_mode="image", **env_kwargs)
    try:
        return PerceivedVectorEnv(venv, perception_model, perception_threads, perception_backend, perception_mirror_average,
                                  perception_filter)
    except Exception:
        venv.close()  # its workers, made here, must not outlive a refusal
        raise


def _make_sub_env(env_id: str, wrappers: tuple[Any, ...], kwargs: dict[str, Any]) -> gym.Env:
    """One sub-env, wrapped as `gym.make_vec(..., wrappers=...)` wraps it."""
    env = gym.make(env_id, **kwargs)
    for wrapper in wrappers:
        env = wrapper(env)
    return env


# GroupedAsyncVectorEnv's keywords that make_perceived_vec passes through vector_kwargs.
GROUPED_VECTOR_KWARGS = frozenset({"context", "daemon", "copy"})


__all__ = ["DEFAULT_PERCEPTION_BACKEND", "DEFAULT_PERCEPTION_MIRROR_AVERAGE", "DEFAULT_PERCEPTION_MODEL", "PERCEPTION_BACKENDS", "PERCEPTION_KWARGS", "check_perception_settings", "resolve_mirror_average", "PerceivedVectorEnv", "Perceiver", "make_perceived_vec", "perception_spaces", "sub_env_max_kpa"]
