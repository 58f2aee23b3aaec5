"""The closed-loop benchmark: controllers x conditions on fixed held-out seeds.

    softfinger benchmark --out runs/benchmark               # 100 episodes a cell
    softfinger benchmark --out runs/benchmark --quick       # a few episodes: does it all run?
    softfinger benchmark --out runs/b --controllers 'open loop' sac-reach-randomized   # these rows only

Controllers (`CONTROLLERS`): the open loop (the calibrated map, never looking), the
scripted closed loop on perceived markers, the same on true markers (a privileged
reference), and trained SB3 policies: every shipped one (`agents/policies/*.zip`:
`sac-reach-perception`, `sac-reach-randomized`, `sac-reach-net-command`,
`sac-reach-precision`, `sac-reach-half-nominal`) and any
`--agent NAME=PATH` (a run folder or model .zip of `softfinger train-agent`, evaluated
on the observation it was trained on). Conditions: `agents.evaluation.CONDITIONS`.

Reach (`SoftFingerReach-v0`): success rate (mean marker error <= 2 mm at the end),
mean / median final marker error, tip error, shape error. Track
(`SoftFingerTrack-v0`, circle and sweep): RMS tip error over the episode, and plots of
the tracked against the target tip path. Writes `benchmark.json`, `benchmark.md`
(the tables), `success.png` and `track_<trajectory>.png` into `--out`; the cells run
in `--workers` processes, each cell's result is kept (`cells/`), so an interrupted
benchmark resumes and a finished one says so.
"""

from __future__ import annotations

import concurrent.futures as cf
import json
import multiprocessing as mp
import os
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Callable, Mapping, Sequence

import numpy as np

from perception.files import atomic_write_json, atomic_write_text, save_figure

from .evaluation import BENCHMARK_SEEDS_FROM, CONDITIONS, run_episodes, summarize

TRACK_TRAJECTORIES = ("circle", "sweep")
# Look-ahead of the scripted controllers on moving targets, in control steps: the valve
# (50 ms) and the finger's settling put the tip 2-3 steps (0.07-0.1 s) behind its command.
# Chosen among 2, 2.25, 2.5, 2.75 and 3 on 10 circle and 10 sweep episodes, selection
# seeds 300,000+, for the open loop and the closed loop on true and on perceived markers
# (`python benchmarks/lookahead.py`, benchmarks/results/lookahead.json): 2.5 is the best of
# the five in five of the six (the perceived sweep: 0.89 mm RMS at 2.75, 0.91 at 2.5) and
# in their sum (3.81 mm; 4.11 at 2.75, 5.47 at 3). 0.9.0's 3, the best integer of 0-6 on
# true markers and 5 episodes, tracked the perceived circle at 0.98 mm where 2.5 gives 0.78.
LOOKAHEAD_STEPS = 2.5
# The closed loop on moving targets: Reach's default (gain 0.4, settling-gated) integrates
# the lag of a moving finger and tracks worse (true markers, circle / sweep RMS 1.01 / 1.34
# mm against 0.51 / 0.63 mm at gain 0.15 ungated, 5 episodes each, look-ahead 3), and the
# gate alone, which a moving target keeps shut, 1.22 / 1.49 mm (10 episodes).
TRACK_LOOP = {"gain": 0.15, "moving_mm": None}
# The damped closed loop's derivative gain (`ClosedLoopController.damping`): chosen on
# Reach seeds 0-99 under randomisation, true markers, among 0, 1, 1.25, 1.5, 2 and 2.5
# (63 / 91 / 96 / 96 / 92 / 85 % success), the largest that keeps the nominal finger and
# stiffness 0.7 at 100 % (1.5: 75 % at stiffness 0.7).
DAMPING = 1.25


@dataclass(frozen=True)
class ControllerSpec:
    """How to build a controller in a worker process, and what it observes."""

    name: str
    kind: str  # "open_loop", "closed_loop" or "sb3"
    env_kwargs: Mapping[str, Any] = field(default_factory=dict)
    path: str | None = None  # sb3: the agent (shipped name, run folder or .zip)
    env_wrapper: Any = None  # sb3: the wrapper it was trained through (rl-zoo3's env_wrapper)
    note: str = ""
    controller_kwargs: Mapping[str, Any] = field(default_factory=dict)  # scripted: e.g. damping


def default_controllers(agents: Mapping[str, str] | None = None) -> list[ControllerSpec]:
    """The benchmark's controllers: scripted ones, every shipped policy, and `agents` (name -> path)."""
    from softfinger_env.envs.perceived import DEFAULT_PERCEPTION_MIRROR_AVERAGE, DEFAULT_PERCEPTION_MODEL, resolve_mirror_average

    from .training import POLICIES_DIR, resolve_agent, trained_env_kwargs

    perceived = {"obs_mode": "perception", "perception_model": DEFAULT_PERCEPTION_MODEL,
                 "perception_mirror_average": resolve_mirror_average(DEFAULT_PERCEPTION_MODEL, DEFAULT_PERCEPTION_MIRROR_AVERAGE)}
    specs = [
        ControllerSpec("open loop", "open_loop", {"obs_mode": "state"}, note="calibrated map, never looks"),
        ControllerSpec("closed loop (perceived)", "closed_loop", dict(perceived),
                       note="map + integral on the CNN's markers (the default perception), each weighed by its predicted error"),
        ControllerSpec("closed loop (true markers)", "closed_loop", {"obs_mode": "state"},
                       note="privileged reference: the simulator's markers"),
        ControllerSpec("closed loop + damping (perceived)", "closed_loop", dict(perceived),
                       note=f"the same plus damping {DAMPING} (derivative on the CNN's markers)",
                       controller_kwargs={"damping": DAMPING}),
        ControllerSpec("closed loop + damping (true markers)", "closed_loop", {"obs_mode": "state"},
                       note=f"privileged reference plus damping {DAMPING}", controller_kwargs={"damping": DAMPING}),
    ]
    named = {p.stem.replace("_", "-"): str(p) for p in sorted(POLICIES_DIR.glob("*.zip"))}
    named.update(dict(agents or {}))
    for name, path in named.items():
        _, meta = resolve_agent(path)
        kw = trained_env_kwargs(meta)
        budget = (f"{meta['algo'].upper()}, {meta['timesteps']} steps, {meta['wall_s'] / 60:.0f} min"
                  if meta.get("wall_s") is not None else f"{meta['algo'].upper()}, an unfinished run's model")
        specs.append(ControllerSpec(name, "sb3", kw, path=path, env_wrapper=meta.get("env_wrapper"),
                                    note=f"{kw.get('obs_mode', 'perception')} obs; {budget}"))
    return specs


def select_controllers(specs: Sequence[ControllerSpec], names: Sequence[str] | None) -> list[ControllerSpec]:
    """The controllers of `specs` named in `names`, in `specs`' order (None: all of them).

    A name that is not among them is an error that lists the known names, so a typo never
    gives a silently smaller benchmark."""
    specs = list(specs)
    if names is None:
        return specs
    names = list(names)
    known = [s.name for s in specs]
    unknown = [n for n in names if n not in known]
    if unknown or not names:
        raise ValueError(f"controllers must be among {known}, got {names!r}")
    return [s for s in specs if s.name in names]


def scripted_controller(kind: str, table: Any, env_id: str, **closed_loop: Any) -> Any:
    """The benchmark's scripted controller of `kind` ("open_loop", "closed_loop") for a
    task: look-ahead and the Track loop settings on moving targets; `closed_loop`
    keywords (e.g. `damping=DAMPING`) go to the closed loop on top of them."""
    from .scripted import ClosedLoopController, OpenLoopController

    track = env_id.startswith("SoftFingerTrack")
    lookahead = LOOKAHEAD_STEPS if track else 0.0
    if kind == "open_loop":
        if closed_loop:
            raise ValueError(f"the open loop takes no closed-loop keywords, got {sorted(closed_loop)}")
        return OpenLoopController(table, lookahead_steps=lookahead)
    if kind == "closed_loop":
        return ClosedLoopController(table, lookahead_steps=lookahead, **{**(TRACK_LOOP if track else {}), **closed_loop})
    raise ValueError(f"scripted controller kind must be open_loop or closed_loop, got {kind!r}")


def _build(spec: ControllerSpec, table_path: str, env_id: str) -> Any:
    from .scripted import SteadyStateTable
    from .training import load_agent

    if spec.kind in ("open_loop", "closed_loop"):
        return scripted_controller(spec.kind, SteadyStateTable.load(table_path), env_id, **spec.controller_kwargs)
    if spec.kind == "sb3":
        return load_agent(spec.path)  # type: ignore[arg-type]
    raise ValueError(f"controller kind must be open_loop, closed_loop or sb3, got {spec.kind!r}")


def run_cell(job: dict[str, Any]) -> dict[str, Any]:
    """One controller x condition (x trajectory), {"summary": ...} (and with `record_paths`
    the first episode's tip paths): run in a worker process. `job` holds `spec` (a
    ControllerSpec's fields), `table` (its path), `env_id`, `condition_kwargs`, `episodes`
    and `seed_from`, optionally `task_kwargs` and `record_paths`."""
    import torch

    torch.set_num_threads(1)
    spec = ControllerSpec(**job["spec"])
    policy = _build(spec, job["table"], job["env_id"])
    kw = {**spec.env_kwargs, **job["condition_kwargs"], **job.get("task_kwargs", {})}
    records = run_episodes(policy, job["env_id"], kw, seeds=range(job["seed_from"], job["seed_from"] + job["episodes"]),
                           record_paths=job.get("record_paths", False), env_wrapper=spec.env_wrapper)
    out: dict[str, Any] = {"summary": summarize(records)}
    if job.get("record_paths"):
        out["tip_path_mm"] = records[0]["tip_path_mm"].tolist()
        out["target_tip_path_mm"] = records[0]["target_tip_path_mm"].tolist()
    return out


def run_benchmark(out: str | os.PathLike[str], episodes: int = 100, conditions: Sequence[str] | None = None,
                  controllers: Sequence[ControllerSpec] | None = None, track_episodes: int | None = None,
                  workers: int = 1, say: Callable[[str], None] = print) -> dict[str, Any]:
    """Run every cell not already in `<out>/cells`, then write the tables and plots."""
    from .scripted import SteadyStateTable

    if episodes < 1:
        raise ValueError(f"episodes must be >= 1, got {episodes!r}")
    if workers < 1:
        raise ValueError(f"workers must be >= 1, got {workers!r}")
    conditions = list(CONDITIONS) if conditions is None else list(conditions)
    unknown = [c for c in conditions if c not in CONDITIONS]
    if unknown:
        raise ValueError(f"unknown conditions {unknown}; choose from {list(CONDITIONS)}")
    controllers = default_controllers() if controllers is None else list(controllers)
    track_episodes = max(1, episodes // 10) if track_episodes is None else track_episodes
    root = Path(out)
    table_path = root / "table.npz"
    SteadyStateTable.cached(table_path)
    jobs: list[dict[str, Any]] = []
    for spec in controllers:
        base = {"spec": spec.__dict__ | {"env_kwargs": dict(spec.env_kwargs)}, "table": str(table_path)}
        for cond in conditions:
            jobs.append({**base, "key": f"reach|{spec.name}|{cond}", "env_id": "SoftFingerReach-v0",
                         "condition_kwargs": CONDITIONS[cond], "episodes": episodes, "seed_from": BENCHMARK_SEEDS_FROM})
        for traj in TRACK_TRAJECTORIES:
            jobs.append({**base, "key": f"track|{spec.name}|{traj}", "env_id": "SoftFingerTrack-v0",
                         "condition_kwargs": {}, "task_kwargs": {"trajectory": traj}, "episodes": track_episodes,
                         "seed_from": BENCHMARK_SEEDS_FROM, "record_paths": True})
    cells_dir = root / "cells"
    # The scripted controllers' Track settings too: cells measured with another look-ahead
    # must not be mixed with new ones.
    config = {"episodes": episodes, "track_episodes": track_episodes, "conditions": conditions,
              "controllers": [s.__dict__ | {"env_kwargs": dict(s.env_kwargs)} for s in controllers],
              "track_settings": {"lookahead_steps": LOOKAHEAD_STEPS, **TRACK_LOOP}}
    cfg_path = root / "benchmark_config.json"
    if cfg_path.is_file() and json.loads(cfg_path.read_text()) != json.loads(json.dumps(config)):
        raise ValueError(f"{root} holds a benchmark with another configuration ({cfg_path}); choose another --out")
    atomic_write_json(cfg_path, config)
    results: dict[str, Any] = {}
    todo = []
    for job in jobs:
        f = cells_dir / (_slug(job["key"]) + ".json")
        if f.is_file():
            results[job["key"]] = json.loads(f.read_text())
        else:
            todo.append(job)
    if not todo:
        say(f"{root}: every cell already measured; writing the tables again")
    ctx = mp.get_context("forkserver")
    failed: list[tuple[str, BaseException]] = []
    with cf.ProcessPoolExecutor(max_workers=workers, mp_context=ctx) as pool:
        futures = {pool.submit(run_cell, job): job for job in todo}
        for i, fut in enumerate(cf.as_completed(futures), 1):
            job = futures[fut]
            try:
                res = fut.result()
            except Exception as exc:  # keep the other cells; report every failure at the end
                failed.append((job["key"], exc))
                say(f"[{i}/{len(todo)}] {job['key']}: FAILED: {exc}")
                continue
            atomic_write_json(cells_dir / (_slug(job["key"]) + ".json"), res)
            results[job["key"]] = res
            s = res["summary"]
            say(f"[{i}/{len(todo)}] {job['key']}: success {s['success_rate']:.0%}, "
                f"median {s['marker_error_median_mm']:.2f} mm, tip RMS {s['tip_rms_mm']:.2f} mm")
    if failed:
        raise RuntimeError(f"{len(failed)} benchmark cell(s) failed (the others are kept in {cells_dir}; rerun to "
                           f"retry): " + "; ".join(f"{k}: {e!r}" for k, e in failed))
    report = _tables(results, controllers, conditions, config)
    atomic_write_json(root / "benchmark.json", {"config": config, "results": {k: v["summary"] for k, v in results.items()}})
    atomic_write_text(root / "benchmark.md", report)
    if conditions:
        _plot_success(results, controllers, conditions, root / "success.png")
    for traj in TRACK_TRAJECTORIES:
        _plot_track(results, controllers, traj, root / f"track_{traj}.png")
    say(f"wrote {root / 'benchmark.md'}")
    return results


def _slug(key: str) -> str:
    return "".join(c if c.isalnum() or c in "-_" else "_" for c in key)


def _table(controllers: Sequence[ControllerSpec], columns: Sequence[str],
           cell: Callable[[str, str], str]) -> list[str]:
    """A Markdown table: a row per controller, `cell(controller name, column)` in each column."""
    return (["| controller | " + " | ".join(columns) + " |", "|---|" + "---|" * len(columns)]
            + [f"| {spec.name} | " + " | ".join(cell(spec.name, c) for c in columns) + " |" for spec in controllers])


def _tables(results: Mapping[str, Any], controllers: Sequence[ControllerSpec], conditions: Sequence[str],
            config: Mapping[str, Any]) -> str:
    def reach(name: str, cond: str) -> dict[str, Any]:
        return results[f"reach|{name}|{cond}"]["summary"]

    if conditions:
        lines = ["# Benchmark: Reach success (mean marker error <= 2 mm at the end) / median final marker error", "",
                 f"{config['episodes']} episodes a cell, held-out seeds {BENCHMARK_SEEDS_FROM}+.", ""]
        lines += _table(controllers, conditions, lambda n, c: f"{100 * reach(n, c)['success_rate']:.0f} % / "
                                                              f"{reach(n, c)['marker_error_median_mm']:.2f} mm")
        lines += ["", "## Reach: mean final marker / tip / shape error (mm)", ""]
        lines += _table(controllers, conditions, lambda n, c: " / ".join(
            f"{reach(n, c)[k]:.2f}" for k in ("marker_error_mean_mm", "tip_error_mean_mm", "shape_error_mean_mm")))
        lines += [""]
    else:  # Track cells only
        lines = [f"# Benchmark: Track only, held-out seeds {BENCHMARK_SEEDS_FROM}+", ""]
    lines += [f"## Track: RMS tip error over the episode (mm), {config['track_episodes']} episodes each", ""]
    lines += _table(controllers, TRACK_TRAJECTORIES,
                    lambda n, t: f"{results[f'track|{n}|{t}']['summary']['tip_rms_mm']:.2f}")
    lines += ["", "## Controllers", ""] + [f"- **{s.name}**: {s.note}" for s in controllers]
    return "\n".join(lines) + "\n"


def _save(fig: Any, path: Path) -> None:
    save_figure(fig, path)


def _plot_success(results: Mapping[str, Any], controllers: Sequence[ControllerSpec], conditions: Sequence[str],
                  path: Path) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=(max(6, 1.3 * len(conditions)), 4))
    w = 0.8 / len(controllers)
    x = np.arange(len(conditions))
    for i, spec in enumerate(controllers):
        ys = [100 * results[f"reach|{spec.name}|{c}"]["summary"]["success_rate"] for c in conditions]
        ax.bar(x + (i - (len(controllers) - 1) / 2) * w, ys, w, label=spec.name)
    ax.set_xticks(x, conditions, rotation=20)
    ax.set_ylabel("Reach success (%)")
    ax.set_ylim(0, 105)
    ax.legend(fontsize=7)
    _save(fig, path)


def _plot_track(results: Mapping[str, Any], controllers: Sequence[ControllerSpec], traj: str, path: Path) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    n = len(controllers)
    fig, axes = plt.subplots(1, n, figsize=(3.2 * n, 3.4), squeeze=False)
    for ax, spec in zip(axes[0], controllers):
        cell = results[f"track|{spec.name}|{traj}"]
        tgt, got = np.asarray(cell["target_tip_path_mm"]), np.asarray(cell["tip_path_mm"])
        ax.plot(tgt[:, 0], tgt[:, 1], color="tab:orange", label="target")
        ax.plot(got[:, 0], got[:, 1], color="tab:blue", lw=1, label="tracked")
        ax.set_title(f"{spec.name}\nRMS {cell['summary']['tip_rms_mm']:.2f} mm", fontsize=8)
        ax.set_aspect("equal")
        ax.set_xlabel("tip x (mm)")
    axes[0][0].set_ylabel("tip y (mm)")
    axes[0][0].legend(fontsize=7)
    _save(fig, path)
