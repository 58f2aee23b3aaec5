"""A filter over time on the CNN's markers: what the last steps of an episode show
corrects what one frame cannot.

    from perception.temporal import MarkerFilter
    filt = MarkerFilter.load("filter-AP120k-bent")
    stream = filt.stream(num_envs)            # one history per env
    stream.reset()                            # at each env's reset (a mask: some of them)
    markers_mm = stream(cnn_markers_mm, pressure_kpa)   # (N, 3, 3) mm, every step
    markers_mm, rms_mm = stream.step(cnn_markers_mm, pressure_kpa)  # and each marker's predicted error (N, 3) mm

Why: at large bends the blue section hides the tip from the base camera, so one frame
and the chamber pressures place the tip only as well as the finger's pressure-to-bend
map is known. Two things the CNN cannot see in one frame are in the episode's history:
- how fast the finger moves (the last two steps' change of the markers and pressures):
  during a pressure step the hidden tip lags or overshoots what the visible part shows;
- how stiff the finger is (the visible markers' response to the pressures so far): a
  softer finger bends further for the same pressures, a payload sags it.
A small network (`FilterNet`) reads those features and the CNN's markers and predicts
the CNN's error, which the filter adds back. It is trained on the CNN's own readings of
environment rollouts (`agents.marker_filter`), so it corrects the CNN it was trained on
and no other: its metadata names that model's weights (sha256) and read mode, and
`check_base` refuses another.

A second small network on the same features (the uncertainty head, 0.28.0:
`fit_uncertainty`, fitted after the first on its residuals, so it changes no marker)
predicts each filtered marker's RMS error: `stream.step(...)` gives it beside the
markers, and the environments report it, plus what the frame's novelty adds, as the
observation's `uncertainty` in place of the CNN's own (which estimates the unfiltered
reading's error: 1.4-2.8 times the filtered one's on eval-perception's rollouts).

A frame whose CNN output is not finite passes unchanged (still non-finite, so the
plausibility check flags it) and leaves the history as it was.

The shipped `filter-AP120k-bent` (0.26.0; 120 randomised and 40 nominal episodes a policy) takes the
default CNN's rollout mean from 0.538 / 0.585 to 0.432 / 0.539 mm and its tip p95 from
2.28 / 3.40 to 1.98 / 2.94 mm (nominal / randomised, eval-perception's 2,440 frames a
condition; README "A marker filter over time"), for 0.15 ms of numpy a step.
`filter-AP120k-bent-1320` (today's train-filter defaults: three times the randomised
episodes) gives 0.429 / 0.537 mm and 1.81 / 3.00 mm on the same frames, and a nominal
worst heat-map cell of 2.46 mm against 3.93.
"""

from __future__ import annotations

import hashlib
import io
import json
import os
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Sequence

import numpy as np
import torch
from torch import nn

from .files import atomic_write_bytes, atomic_write_text, check_format, read_json, resolve_shipped
from .labels import MARKER_SCALE_MM
from .model import N_CHAMBERS, PRESSURE_SCALE_KPA

FILTER_FORMAT = "softfinger-marker-filter"
FILTER_VERSION = 1
LAGS = (1, 2)  # steps back whose change the features hold
# The visible markers' response to the pressures is a running least-squares slope of
# their lateral offset (x, y) on the net command (x: right - left, y: down - up), both
# as fractions of their scales. Its denominator starts at this many (command fraction)^2
# so that the first frames of an episode, with little pressure yet, give a slope near 0
# rather than noise; its log is a feature too (how much the slope can be trusted).
STIFFNESS_PRIOR = 0.05
RESPONSE_MARKERS = (0, 1)  # the 40 and 70 mm markers: the ones the base camera sees well
N_FEATURES = 9 + N_CHAMBERS + len(LAGS) * (9 + N_CHAMBERS) + len(RESPONSE_MARKERS) + 1
ERROR_FLOOR_MM = 0.01  # the least error the uncertainty head learns to predict (fit_uncertainty)
SHIPPED_FILTERS = ("filter-AP120k-bent", "filter-AP120k-bent-1320")
WEIGHTS_DIR = Path(__file__).resolve().parent / "weights"


class FilterError(ValueError):
    """A filter file is missing, malformed, or does not fit the CNN it is asked to correct."""


def file_sha256(path: str | os.PathLike[str]) -> str:
    """The sha256 of a file's bytes (hex)."""
    return hashlib.sha256(Path(path).read_bytes()).hexdigest()


class FilterNet(nn.Module):
    """(N, N_FEATURES) features -> (N, 9) the CNN's marker error, in units of MARKER_SCALE_MM.
    The features are standardised inside (`feature_mean`, `feature_std`, fitted on the
    training features)."""

    def __init__(self, hidden: int = 128, uncertainty: bool = False) -> None:
        super().__init__()
        if not (isinstance(hidden, int) and hidden > 0):
            raise ValueError(f"hidden must be a positive integer, got {hidden!r}")
        self.hidden = hidden
        self.register_buffer("feature_mean", torch.zeros(N_FEATURES))
        self.register_buffer("feature_std", torch.ones(N_FEATURES))
        self.mlp = nn.Sequential(nn.Linear(N_FEATURES, hidden), nn.ReLU(), nn.Linear(hidden, hidden), nn.ReLU(),
                                 nn.Linear(hidden, 9))
        # The filtered markers' own error: each marker's log mean squared error (units of
        # l^2) from the same features, fitted after `mlp` on its residuals (`fit_uncertainty`).
        self.unc_mlp = (nn.Sequential(nn.Linear(N_FEATURES, hidden), nn.ReLU(), nn.Linear(hidden, hidden), nn.ReLU(),
                                      nn.Linear(hidden, 3)) if uncertainty else None)

    def forward(self, features: torch.Tensor) -> torch.Tensor:
        return self.mlp((features - self.feature_mean) / self.feature_std)

    def log_squared_error(self, features: torch.Tensor) -> torch.Tensor:
        """(N, 3) each filtered marker's predicted log squared error (units of l^2)."""
        if self.unc_mlp is None:
            raise ValueError("this filter has no uncertainty head (fit_uncertainty adds one)")
        return self.unc_mlp((features - self.feature_mean) / self.feature_std)


class FilterStream:
    """The filter's history for `n` envs stepped together (n = 1 for one env). Call it
    once per step with every env's CNN markers and pressures; `reset` at an env's reset."""

    def __init__(self, weights: Sequence[tuple[np.ndarray, np.ndarray]], mean: np.ndarray, std: np.ndarray, n: int,
                 unc_weights: Sequence[tuple[np.ndarray, np.ndarray]] | None = None) -> None:
        if not (isinstance(n, (int, np.integer)) and not isinstance(n, bool) and n > 0):
            raise ValueError(f"a filter stream needs a positive number of envs, got {n!r}")
        self.n = int(n)
        self._layers = [(np.asarray(w, np.float64), np.asarray(b, np.float64)) for w, b in weights]
        self._unc_layers = (None if unc_weights is None
                            else [(np.asarray(w, np.float64), np.asarray(b, np.float64)) for w, b in unc_weights])
        self._mean, self._std = np.asarray(mean, np.float64), np.asarray(std, np.float64)
        depth = max(LAGS)
        # The last `depth` steps' markers (units of l) and pressures (units of the scale),
        # newest first; `fresh`: no step seen since the reset.
        self._markers = np.zeros((self.n, depth, 9))
        self._pressure = np.zeros((self.n, depth, N_CHAMBERS))
        self._num = np.zeros((self.n, len(RESPONSE_MARKERS)))
        self._den = np.full(self.n, STIFFNESS_PRIOR)
        self._fresh = np.ones(self.n, dtype=bool)

    def reset(self, mask: Any = None) -> None:
        """Forget the history of every env (`mask` None) or of those where `mask` (n,) is True."""
        m = np.ones(self.n, dtype=bool) if mask is None else np.asarray(mask, dtype=bool).reshape(-1)
        if m.shape != (self.n,):
            raise ValueError(f"reset mask must have one entry per env ({self.n}), got shape {np.shape(mask)}")
        self._markers[m] = 0.0
        self._pressure[m] = 0.0
        self._num[m] = 0.0
        self._den[m] = STIFFNESS_PRIOR
        self._fresh[m] = True

    def features(self, markers_mm: np.ndarray, pressure_kpa: np.ndarray, active: Any = None) -> tuple[np.ndarray, np.ndarray]:
        """This step's features (n, N_FEATURES) and which rows take part (n,): the
        `active` ones (None: all) whose inputs are finite. Only those rows' history advances."""
        m = np.asarray(markers_mm, dtype=np.float64).reshape(self.n, 9) / MARKER_SCALE_MM
        p = np.asarray(pressure_kpa, dtype=np.float64).reshape(self.n, N_CHAMBERS) / PRESSURE_SCALE_KPA
        ok = np.isfinite(m).all(axis=1) & np.isfinite(p).all(axis=1)
        if active is not None:
            ok &= np.asarray(active, dtype=bool).reshape(self.n)
        # A fresh history reads as standing still at this step (no change yet).
        for arr, now in ((self._markers, m), (self._pressure, p)):
            arr[self._fresh & ok] = now[self._fresh & ok][:, None, :]
        m, p = np.where(ok[:, None], m, 0.0), np.where(ok[:, None], p, 0.0)  # what is left out adds nothing
        net = np.stack([p[:, 3] - p[:, 2], p[:, 1] - p[:, 0]], axis=1)  # chambers up, down, left, right
        lateral = m.reshape(self.n, 3, 3)[:, list(RESPONSE_MARKERS), :2]
        num = np.where(ok[:, None], self._num + (lateral * net[:, None, :]).sum(axis=2), self._num)
        den = np.where(ok, self._den + (net * net).sum(axis=1), self._den)
        parts = [m, p]
        for lag in LAGS:
            parts += [m - self._markers[:, lag - 1], p - self._pressure[:, lag - 1]]
        parts += [num / den[:, None], np.log(den)[:, None]]
        feats = np.concatenate(parts, axis=1)
        # Advance the finite rows' history.
        self._markers[ok] = np.concatenate([m[ok][:, None], self._markers[ok][:, :-1]], axis=1)
        self._pressure[ok] = np.concatenate([p[ok][:, None], self._pressure[ok][:, :-1]], axis=1)
        self._num, self._den = num, den
        self._fresh &= ~ok
        return feats, ok

    def __call__(self, markers_mm: np.ndarray, pressure_kpa: np.ndarray, active: Any = None) -> np.ndarray:
        """The filtered markers (n, 3, 3) mm of this step's CNN markers (n, 3, 3) mm and
        measured pressures (n, 4) kPa. Rows with a non-finite input, and rows not `active`
        ((n,) bool; None: all), pass unchanged and leave their history as it was."""
        return self.step(markers_mm, pressure_kpa, active)[0]

    def step(self, markers_mm: np.ndarray, pressure_kpa: np.ndarray, active: Any = None) -> tuple[np.ndarray, np.ndarray | None]:
        """`__call__`'s filtered markers and, for a filter with the uncertainty head, each
        filtered marker's predicted RMS error (n, 3) mm (NaN on the rows passed unchanged);
        None without the head."""
        markers_mm = np.asarray(markers_mm, dtype=np.float64)
        if markers_mm.shape != (self.n, 3, 3) or np.shape(pressure_kpa) != (self.n, N_CHAMBERS):
            raise ValueError(f"expected markers ({self.n}, 3, 3) mm and pressures ({self.n}, {N_CHAMBERS}) kPa, "
                             f"got {markers_mm.shape} and {np.shape(pressure_kpa)}")
        feats, ok = self.features(markers_mm, pressure_kpa, active)
        x = (feats[ok] - self._mean) / self._std
        out = markers_mm.copy()
        out[ok] += _mlp(self._layers, x).reshape(-1, 3, 3) * MARKER_SCALE_MM
        if self._unc_layers is None:
            return out, None
        rms = np.full((self.n, 3), np.nan)
        rms[ok] = np.exp(0.5 * _mlp(self._unc_layers, x)) * MARKER_SCALE_MM
        return out, rms


def _mlp(layers: Sequence[tuple[np.ndarray, np.ndarray]], h: np.ndarray) -> np.ndarray:
    """Linear layers with ReLU between them, in numpy (float64)."""
    for i, (w, b) in enumerate(layers):
        h = h @ w.T + b
        if i < len(layers) - 1:
            h = np.maximum(h, 0.0)
    return h


class MarkerFilter:
    """A trained `FilterNet` and its metadata: which CNN (weights sha256, read mode) it corrects."""

    def __init__(self, net: FilterNet, metadata: dict[str, Any]) -> None:
        self.net = net.eval()
        self.metadata = metadata

    @property
    def base_sha256(self) -> str:
        return str(self.metadata["base_model_sha256"])

    @property
    def mirror_average(self) -> bool:
        return bool(self.metadata["mirror_average"])

    def check_base(self, model_path: str | os.PathLike[str], mirror_average: bool, who: str) -> None:
        """Refuse to correct a CNN other than the one this filter was trained on (its
        weights' sha256 and read mode, mirror-averaged or once), naming both."""
        sha = file_sha256(model_path)
        if sha != self.base_sha256 or bool(mirror_average) != self.mirror_average:
            raise FilterError(
                f"{who}: this marker filter corrects {self.metadata.get('base_model')!r} read "
                f"{'mirror-averaged' if self.mirror_average else 'once'} (weights sha256 {self.base_sha256[:12]}...), "
                f"not {str(model_path)!r} read {'mirror-averaged' if mirror_average else 'once'} (sha256 {sha[:12]}...): "
                "train a filter for that model (softfinger train-filter) or use its own"
            )

    def check_rate(self, control_dt_s: float, who: str) -> None:
        """Refuse an env stepped at another control period than the filter's episodes
        (its features are changes over one and two steps; metadata `control_dt_s`, s)."""
        want = self.metadata.get("control_dt_s")
        if want is not None and abs(float(control_dt_s) - float(want)) > 1e-9:
            raise FilterError(f"{who}: this marker filter was trained on episodes stepped every {float(want) * 1e3:g} ms "
                              f"(control_hz {1.0 / float(want):.4g}); this env steps every {float(control_dt_s) * 1e3:g} ms: "
                              "its step-to-step changes would mean something else; train a filter at this rate")

    @property
    def has_uncertainty(self) -> bool:
        """Whether the filter predicts its markers' error (`FilterStream.step`)."""
        return self.net.unc_mlp is not None

    def stream(self, n: int = 1) -> FilterStream:
        """A fresh history for `n` envs."""
        def weights(seq: nn.Sequential) -> list[tuple[np.ndarray, np.ndarray]]:
            return [(m.weight.detach().double().numpy(), m.bias.detach().double().numpy())
                    for m in seq if isinstance(m, nn.Linear)]

        return FilterStream(weights(self.net.mlp), self.net.feature_mean.double().numpy(),
                            self.net.feature_std.double().numpy(), n,
                            None if self.net.unc_mlp is None else weights(self.net.unc_mlp))

    def save(self, path: str | os.PathLike[str]) -> Path:
        """Write `path` (.pt state_dict) and its .json metadata, each atomically."""
        path = Path(path)
        state = self.net.state_dict()
        bad = [k for k, v in state.items() if not bool(torch.isfinite(v).all())]
        if bad:
            raise FilterError(f"refusing to save {path}: {bad} hold NaN or infinite values (training diverged)")
        buf = io.BytesIO()
        torch.save({k: v.detach().cpu().contiguous() for k, v in state.items()}, buf)
        # The metadata first: a .pt is only ever there with its .json (train-filter keys on the .pt).
        atomic_write_text(path.with_suffix(".json"), json.dumps(self.metadata, indent=2))
        atomic_write_bytes(path, buf.getvalue())
        return path

    @classmethod
    def load(cls, name_or_path: str | os.PathLike[str]) -> MarkerFilter:
        """A shipped filter (`SHIPPED_FILTERS`), a filter .pt, or a `train-filter` run folder."""
        path = resolve_filter(name_or_path)
        meta_path = path.with_suffix(".json")
        if not meta_path.exists():
            raise FilterError(f"filter metadata {meta_path} is missing (a filter is a .pt with its .json beside it)")
        meta = read_json(meta_path, FilterError)
        check_format(meta, meta_path, FILTER_FORMAT, FILTER_VERSION, FilterError)
        missing = [k for k in ("base_model_sha256", "mirror_average", "hidden") if k not in meta]
        if missing:
            raise FilterError(f"{meta_path} lacks {missing}")
        try:
            state = torch.load(path, map_location="cpu", weights_only=True)
            # The file says whether it has the uncertainty head (0.28.0); 0.27.0's have none.
            net = FilterNet(int(meta["hidden"]), uncertainty=any(str(k).startswith("unc_mlp.") for k in state))
            net.load_state_dict(state)
        except Exception as exc:
            raise FilterError(f"{path} is not a marker filter's state_dict for hidden={meta['hidden']}: {exc}") from exc
        return cls(net, meta)


def filter_label(name_or_path: str | os.PathLike[str]) -> str:
    """A filter as results and videos name it: a run's filter.pt by its folder, anything
    else by its file name (a shipped name as it is)."""
    p = Path(str(name_or_path))
    return p.parent.name if p.name == "filter.pt" else p.name


def same_filter(a: str | os.PathLike[str] | None, b: str | os.PathLike[str] | None) -> bool:
    """Whether two filter names or paths are the same filter file (None: no filter; a
    shipped name and its file, a path as str or Path, say the same). An unknown name is
    refused (`resolve_filter`'s FilterError, naming it)."""
    if a is None or b is None:
        return a is b
    return os.fspath(a) == os.fspath(b) or resolve_filter(a).resolve() == resolve_filter(b).resolve()


def resolve_filter(name_or_path: str | os.PathLike[str]) -> Path:
    """The .pt of a shipped filter name or of a path (a .pt, or a run folder holding filter.pt)."""
    return resolve_shipped(name_or_path, SHIPPED_FILTERS, WEIGHTS_DIR, "filter.pt", FilterError, "marker filter")


@dataclass
class Episode:
    """One episode as the filter learns from it: the CNN's markers, the measured
    pressures and the true markers at every step, in order."""

    cnn_markers_mm: np.ndarray  # (T, 3, 3)
    pressure_kpa: np.ndarray  # (T, 4)
    true_markers_mm: np.ndarray  # (T, 3, 3)


def sequence_features(seq: Episode) -> tuple[np.ndarray, np.ndarray]:
    """The features (T, N_FEATURES) the filter sees along one episode, and which steps
    take part (T,) (finite inputs): the same `FilterStream.features` that runs in the
    environments."""
    stream = FilterStream([], np.zeros(N_FEATURES), np.ones(N_FEATURES), 1)
    rows = [stream.features(m[None], p[None]) for m, p in zip(seq.cnn_markers_mm, seq.pressure_kpa)]
    return np.stack([f[0] for f, _ in rows]), np.array([bool(ok[0]) for _, ok in rows])


def _training_rows(sequences: Sequence[Episode]) -> tuple[np.ndarray, np.ndarray]:
    """Features (M, N_FEATURES) and the CNN's errors (M, 9) (units of l) of the steps a
    filter learns from: those whose CNN output and truth are finite."""
    feats = [sequence_features(s) for s in sequences]
    x, taking = np.concatenate([f for f, _ in feats]), np.concatenate([ok for _, ok in feats])
    y = np.concatenate([((s.true_markers_mm - s.cnn_markers_mm) / MARKER_SCALE_MM).reshape(-1, 9) for s in sequences])
    keep = taking & np.isfinite(y).all(axis=1)
    return x[keep], y[keep]


def fit_filter(sequences: Sequence[Episode], metadata: dict[str, Any], hidden: int = 128, epochs: int = 300,
               batch_size: int = 256, lr: float = 1e-3, weight_decay: float = 1e-5, seed: int = 0,
               progress: Any = None, uncertainty_epochs: int = 0) -> MarkerFilter:
    """Train a filter on episodes of one CNN (`metadata` must name it: `base_model`,
    `base_model_sha256`, `mirror_average`): squared error of the corrected markers (units
    of l), Adam. Rows whose CNN output is not finite are left out (the filter passes them
    unchanged). `uncertainty_epochs` > 0 then fits the uncertainty head on the same
    episodes (`fit_uncertainty`; the markers are those without it). The same seed and
    sequences give the same filter."""
    if not sequences:
        raise ValueError("fit_filter needs at least one episode")
    missing = [k for k in ("base_model", "base_model_sha256", "mirror_average") if k not in metadata]
    if missing:
        raise ValueError(f"fit_filter's metadata must name the CNN it corrects: missing {missing}")
    x, y = _training_rows(sequences)
    gen = torch.Generator().manual_seed(int(seed))
    torch.manual_seed(int(seed))
    net = FilterNet(hidden)
    with torch.no_grad():
        net.feature_mean.copy_(torch.from_numpy(x.mean(axis=0)))
        net.feature_std.copy_(torch.from_numpy(x.std(axis=0) + 1e-6))
    xt, yt = torch.from_numpy(x).float(), torch.from_numpy(y).float()
    opt = torch.optim.Adam(net.parameters(), lr=lr, weight_decay=weight_decay)
    for _ in range(int(epochs)):
        perm = torch.randperm(len(xt), generator=gen)
        for b in range(0, len(xt), batch_size):
            i = perm[b : b + batch_size]
            loss = ((net(xt[i]) - yt[i]) ** 2).sum(dim=1).mean()
            opt.zero_grad()
            loss.backward()
            opt.step()
        if progress is not None:
            progress(float(loss.detach()))
    meta = {"format": FILTER_FORMAT, "version": FILTER_VERSION, "hidden": hidden, "lags": list(LAGS),
            "stiffness_prior": STIFFNESS_PRIOR, "response_markers": list(RESPONSE_MARKERS), "n_features": N_FEATURES,
            "fit": {"frames": int(len(x)), "episodes": len(sequences), "epochs": int(epochs), "batch_size": batch_size,
                    "lr": lr, "weight_decay": weight_decay, "seed": int(seed)}, **metadata}
    filt = MarkerFilter(net.eval(), meta)
    if uncertainty_epochs:
        filt = fit_uncertainty(filt, sequences, uncertainty_epochs, batch_size, lr, weight_decay, seed)
    return filt


def fit_uncertainty(filt: MarkerFilter, sequences: Sequence[Episode], epochs: int = 30, batch_size: int = 256,
                    lr: float = 1e-3, weight_decay: float = 1e-5, seed: int = 0, progress: Any = None) -> MarkerFilter:
    """`filt` with an uncertainty head fitted on `sequences` (episodes of its CNN): each
    filtered marker's squared error under a predicted variance, Gaussian negative
    log-likelihood (log s2 + e2 / s2, minimised by s2 = E[e2 | features]), Adam; the
    markers' network is copied unchanged, so the markers are exactly `filt`'s. The same
    seed and sequences give the same head."""
    if not sequences:
        raise ValueError("fit_uncertainty needs at least one episode")
    if not (isinstance(epochs, int) and not isinstance(epochs, bool) and epochs > 0):
        raise ValueError(f"uncertainty epochs must be a positive integer, got {epochs!r}")
    x, y = _training_rows(sequences)
    xt = torch.from_numpy(x).float()
    net = FilterNet(filt.net.hidden, uncertainty=True)
    # The markers' network and feature scaling, as they are (the head is the only part missing).
    missing, unexpected = net.load_state_dict(filt.net.state_dict(), strict=False)
    if unexpected or any(not k.startswith("unc_mlp.") for k in missing):
        raise ValueError(f"fit_uncertainty: the filter's state does not fit FilterNet (missing {missing}, unexpected {unexpected})")
    with torch.no_grad():  # the filtered markers' errors (units of l); float32, as the net trains
        corr = np.asarray(net(xt).double().numpy())
    # A floor of (ERROR_FLOOR_MM)^2 under each squared error: an exact marker would drive
    # its predicted variance to 0 and its log to -inf.
    e2 = torch.from_numpy(((y - corr).reshape(-1, 3, 3) ** 2).sum(axis=2) + (ERROR_FLOOR_MM / MARKER_SCALE_MM) ** 2).float()
    gen = torch.Generator().manual_seed(int(seed) + 1)
    torch.manual_seed(int(seed) + 1)
    head = FilterNet(filt.net.hidden, uncertainty=True).unc_mlp
    assert head is not None
    net.unc_mlp = head
    opt = torch.optim.Adam(head.parameters(), lr=lr, weight_decay=weight_decay)
    for _ in range(int(epochs)):
        perm = torch.randperm(len(xt), generator=gen)
        for b in range(0, len(xt), batch_size):
            i = perm[b : b + batch_size]
            log_var = net.log_squared_error(xt[i])
            loss = (log_var + e2[i] / torch.exp(log_var).clamp_min(1e-12)).mean()
            opt.zero_grad()
            loss.backward()
            opt.step()
        if progress is not None:
            progress(float(loss.detach()))
    meta = {**filt.metadata, "uncertainty": {"frames": int(len(x)), "episodes": len(sequences), "epochs": int(epochs),
                                             "batch_size": batch_size, "lr": lr, "weight_decay": weight_decay,
                                             "seed": int(seed)}}
    return MarkerFilter(net.eval(), meta)


__all__ = ["FILTER_FORMAT", "FILTER_VERSION", "FilterError", "FilterNet", "FilterStream", "MarkerFilter", "N_FEATURES",
           "SHIPPED_FILTERS", "Episode", "file_sha256", "fit_filter", "fit_uncertainty", "resolve_filter", "same_filter", "sequence_features"]
