"""Sweeps of seeds x hyperparameters x conditions through Ray Tune (the optional extra
`pip install softfinger[cluster]`), on this machine's cores by default or on a Ray
cluster (`address="auto"` or "ray://host:10001").

    from agents.sweep import sweep, plot_sweep
    results = sweep("runs/sweep", algo="sac", grid={"gamma": [0.9, 0.99]}, seeds=[0, 1],
                    base={"obs_mode": "state", "max_wall_s": 600})
    plot_sweep(results, "runs/sweep/success_vs_time.png")

Every trial is an ordinary `agents.training.train_agent` run in `<out>/runs/<name>`
(named by its grid values and seed), so a trial resumes from its checkpoint and a
finished trial is not trained again when the sweep is started again; Ray only places
the trials on cores (one CPU and one torch thread each) and collects their held-out
evaluations (`tune.report` of every eval.csv row). Grid keys are hyperparameters of the
rl-zoo3 entry, `env_kwargs.<keyword>` for an environment keyword (a condition), or
`obs_mode`.
"""

from __future__ import annotations

import importlib
import itertools
import json
import os
from pathlib import Path
from typing import Any, Callable, Mapping, Sequence

import numpy as np

from perception.files import atomic_write_json

from .training import _read_eval_csv, config_diff, resolve_config


def _trial_name(point: Mapping[str, Any], seed: int) -> str:
    parts = [f"{k.split('.')[-1]}={v}" for k, v in point.items()] + [f"seed={seed}"]
    name = "_".join(parts)
    return "".join(c if c.isalnum() or c in "=._-" else "-" for c in name)


def grid_points(grid: Mapping[str, Sequence[Any]] | Sequence[Mapping[str, Any]]) -> list[dict[str, Any]]:
    """A dict of value lists -> every combination; a list of dicts -> those points."""
    if isinstance(grid, Mapping):
        for key, values in grid.items():
            if isinstance(values, (str, bytes)) or not isinstance(values, Sequence) or not values:
                raise ValueError(f"grid[{key!r}] must be a non-empty list of values, got {values!r}")
        keys = list(grid)
        return [dict(zip(keys, values)) for values in itertools.product(*(grid[k] for k in keys))]
    if not grid or not all(isinstance(p, Mapping) for p in grid):
        raise ValueError(f"grid must be a dict of value lists or a non-empty list of dicts, got {grid!r}")
    return [dict(p) for p in grid]


def trials(grid: Mapping[str, Sequence[Any]] | Sequence[Mapping[str, Any]], seeds: Sequence[int],
           base: Mapping[str, Any] | None = None, algo: str = "sac",
           env_id: str = "SoftFingerReach-v0") -> list[dict[str, Any]]:
    """The grid's points x seeds as `train_agent` keyword sets (checked by resolve_config
    before anything starts: a typo fails here, not in the 20th trial)."""
    if not seeds:
        raise ValueError("seeds must hold at least one seed")
    out = []
    for point in grid_points(grid):
        for seed in seeds:
            kw: dict[str, Any] = {k: v for k, v in dict(base or {}).items()}
            kw["overrides"] = dict(kw.get("overrides") or {})
            kw["env_kwargs"] = dict(kw.get("env_kwargs") or {})
            for k, v in point.items():
                if k.startswith("env_kwargs."):
                    kw["env_kwargs"][k.split(".", 1)[1]] = v
                elif k == "obs_mode":
                    kw["obs_mode"] = v
                else:
                    kw["overrides"][k] = v
            kw["seed"] = int(seed)
            # Ray runs each trial in its own working directory: paths must not be relative.
            if kw.get("conf_file"):
                kw["conf_file"] = str(Path(kw["conf_file"]).resolve())
            model = kw["env_kwargs"].get("perception_model")
            if model is not None and Path(str(model)).exists():
                kw["env_kwargs"]["perception_model"] = str(Path(str(model)).resolve())
            resolve_config(algo, env_id, **kw)
            out.append({"name": _trial_name(point, seed), "point": point, "seed": int(seed), "kwargs": kw})
    names = [t["name"] for t in out]
    dup = sorted({n for n in names if names.count(n) > 1})
    if dup:
        raise ValueError(f"trials would share run folders {dup}: repeated seeds or grid keys with the same last part")
    return out


def _ray_available() -> bool:
    try:
        import ray  # noqa: F401
        from ray import tune  # noqa: F401
    except ImportError:
        return False
    return True


def _ray_trainable(param: dict[str, Any]) -> None:
    """Ray's function trainable: the job's function on the job, with tune.report."""
    from ray import tune

    job = param["job"]
    _resolve(job["fn"])(job["job"], tune.report)


def _resolve(path: str) -> Callable[..., Any]:
    module, _, name = path.partition(":")
    return getattr(importlib.import_module(module), name)


def _local_job(fn: str, job: dict[str, Any]) -> None:
    import torch

    torch.set_num_threads(1)
    _resolve(fn)(job, lambda row: None)


def run_jobs(fn: str, jobs: Sequence[dict[str, Any]], *, root: str | os.PathLike[str], backend: str = "auto",
             max_concurrent: int | None = None, address: str | None = None) -> None:
    """Run independent jobs, each `fn(job, report)` (`fn` a "module:function" path; a job a
    JSON-able dict with a "name"; `report(metrics)` streams a trial's metrics to Ray Tune),
    one CPU and one torch thread each: through Ray Tune when it is installed or `address`
    names a cluster (`backend="ray"`), else in local processes (`backend="local"`); "auto"
    picks Ray when it is installed. Jobs write their own results (run folders), so a job
    that finished earlier is the caller's to skip. The agents' sweeps and the paper
    report's runs both go through here. Raises if any job failed, after the others ran."""
    if backend not in ("auto", "ray", "local"):
        raise ValueError(f"backend must be 'auto', 'ray' or 'local', got {backend!r}")
    if not jobs:
        return
    if backend == "ray" or (backend == "auto" and (address is not None or _ray_available())):
        if not _ray_available():
            raise RuntimeError("this runs through Ray Tune: pip install 'softfinger[cluster]' (or backend='local')")
        _run_ray(fn, jobs, Path(root), max_concurrent, address)
        return
    import concurrent.futures as cf
    import multiprocessing as mp

    workers = max(1, min(max_concurrent or os.cpu_count() or 1, len(jobs)))
    failed: list[tuple[str, BaseException]] = []
    pool = cf.ProcessPoolExecutor(max_workers=workers, mp_context=mp.get_context("forkserver"))
    try:
        futures = {pool.submit(_local_job, fn, dict(job)): job["name"] for job in jobs}
        for fut in cf.as_completed(futures):
            try:
                fut.result()
            except Exception as exc:  # keep the others running; report every failure at the end
                failed.append((futures[fut], exc))
    except BaseException:  # Ctrl-C: stop the queued jobs and the running ones, then let it through
        running = list((getattr(pool, "_processes", None) or {}).values())  # before shutdown forgets them
        pool.shutdown(wait=False, cancel_futures=True)
        for proc in running:
            proc.terminate()
        raise
    else:
        pool.shutdown(wait=True)
    if failed:
        raise RuntimeError(f"{len(failed)} job(s) failed: " + "; ".join(f"{n}: {e!r}" for n, e in failed))


def _run_ray(fn: str, jobs: Sequence[dict[str, Any]], root: Path, max_concurrent: int | None, address: str | None) -> None:
    import ray
    from ray import tune

    started = False
    if not ray.is_initialized():
        ray.init(address=address, num_cpus=None if address else (max_concurrent or os.cpu_count()),
                 include_dashboard=False, log_to_driver=True, configure_logging=False)
        started = True
    try:
        tuner = tune.Tuner(
            tune.with_resources(_ray_trainable, {"cpu": 1}),
            param_space={"job": tune.grid_search([{"fn": fn, "job": dict(j)} for j in jobs])},
            tune_config=tune.TuneConfig(max_concurrent_trials=max_concurrent,
                                        trial_name_creator=lambda t: t.config["job"]["job"]["name"],
                                        trial_dirname_creator=lambda t: t.config["job"]["job"]["name"]),
            run_config=tune.RunConfig(storage_path=str(root.resolve() / "ray"), name="tune", verbose=1),
        )
        errors = [r.error for r in tuner.fit() if r.error is not None]
        if errors:
            raise RuntimeError(f"{len(errors)} trial(s) failed; the first: {errors[0]}")
    finally:
        if started:
            ray.shutdown()


def _run_trial(config: dict[str, Any], report: Callable[[dict[str, float]], None]) -> None:
    """One sweep trial: an ordinary train_agent run, reporting each held-out evaluation."""
    from .training import train_agent

    train_agent(config["out"], config["algo"], config["env_id"], progress_bar=False, threads=1,
                say=lambda s: print(f"[{config['name']}] {s}", flush=True), on_eval=report,
                trust_code=bool(config.get("trust_code", False)), **config["kwargs"])
    rows = _read_eval_csv(Path(config["out"]) / "eval.csv")
    if rows:
        report({**rows[-1], "done": 1.0})


def sweep(out: str | os.PathLike[str], algo: str = "sac", env_id: str = "SoftFingerReach-v0", *,
          grid: Mapping[str, Sequence[Any]] | Sequence[Mapping[str, Any]], seeds: Sequence[int] = (0,), base: Mapping[str, Any] | None = None,
          max_concurrent: int | None = None, address: str | None = None, trust_code: bool = False) -> list[dict[str, Any]]:
    """Run every trial (skipping finished ones, resuming interrupted ones); returns per
    trial its name, grid point, seed, eval rows and final evaluation, also written to
    `<out>/sweep.json`. `trust_code`: resume trials as `train_agent(..., trust_code=True)`
    does (a sweep of your own interrupted under 0.15.0, whose buffers SB3 pickled)."""
    if not _ray_available():  # the optional extra
        raise RuntimeError("sweeps need Ray Tune: pip install 'softfinger[cluster]'")
    root = Path(out).resolve()
    todo = trials(grid, seeds, base, algo, env_id)
    configs = [{"out": str(root / "runs" / t["name"]), "algo": algo, "env_id": env_id, "trust_code": bool(trust_code), **t}
               for t in todo]
    for c in configs:  # a finished trial counts only if it is this sweep's trial
        run_json = Path(c["out"]) / "run.json"
        if run_json.is_file():
            diff = config_diff(json.loads(run_json.read_text()), resolve_config(algo, env_id, **c["kwargs"]))
            if diff:
                raise ValueError(f"{c['out']} holds another run (was vs now: {diff}); choose another --out")
    pending = [c for c in configs if not (Path(c["out"]) / "model.json").is_file()]
    run_jobs("agents.sweep:_run_trial", pending, root=root, backend="ray", max_concurrent=max_concurrent, address=address)
    results = []
    for c in configs:
        meta = json.loads((Path(c["out"]) / "model.json").read_text())
        results.append({"name": c["name"], "point": c["point"], "seed": c["seed"], "out": c["out"],
                        "evals": _read_eval_csv(Path(c["out"]) / "eval.csv"), "final_eval": meta["final_eval"],
                        "wall_s": meta["wall_s"], "timesteps": meta["timesteps"]})
    atomic_write_json(root / "sweep.json", results)
    return results


def run_results(folders: Sequence[str | os.PathLike[str]]) -> list[dict[str, Any]]:
    """`sweep`'s result records for finished train_agent run folders (to plot runs made by hand)."""
    out = []
    for f in folders:
        f = Path(f)
        evals = _read_eval_csv(f / "eval.csv")
        if (f / "model.json").is_file():
            meta = json.loads((f / "model.json").read_text())
            final, wall, steps = meta["final_eval"], meta["wall_s"], meta["timesteps"]
        elif evals:  # stopped before the end: its evaluations so far
            final, wall, steps = None, evals[-1]["wall_s"], int(evals[-1]["timesteps"])
        else:
            raise ValueError(f"{f} holds no evaluations (eval.csv) of a train_agent run")
        out.append({"name": f.name, "point": {}, "out": str(f), "evals": evals, "final_eval": final, "wall_s": wall,
                    "timesteps": steps})
    return out


def plot_sweep(results: Sequence[Mapping[str, Any]], path: str | os.PathLike[str], title: str = "") -> Path:
    """Held-out success rate and median final marker error against training wall-clock
    time, one line per trial."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    from perception.files import save_figure

    fig, (ax, bx) = plt.subplots(1, 2, figsize=(12, 4.5))
    colours = plt.cm.tab20(np.linspace(0, 1, 20))
    for i, r in enumerate(results):
        t = [e["wall_s"] / 60 for e in r["evals"]]
        style = {"marker": ".", "label": r["name"], "color": colours[(2 * i) % 20 + (2 * i) // 20 % 2],
                 "ls": "-" if i < 10 else "--"}
        ax.plot(t, [100 * e["success_rate"] for e in r["evals"]], **style)
        bx.plot(t, [e["marker_error_median_mm"] for e in r["evals"]], **style)
    ax.set_ylabel("held-out success (%)")
    ax.set_ylim(-2, 102)
    bx.set_ylabel("median final marker error (mm)")
    bx.set_yscale("log")
    bx.axhline(2.0, color="grey", lw=0.8, ls="--")
    for a in (ax, bx):
        a.set_xlabel("training wall-clock time (min)")
        a.grid(alpha=0.3)
    bx.legend(fontsize=7)
    fig.suptitle(title or "held-out evaluations against wall-clock time")
    return save_figure(fig, path)
