"""The `softfinger` command line: one entry point for the project's jobs.

    softfinger demo                                   # the main job: tracking video with the sensor in the loop
    softfinger contact-sheet --out out/contact_sheet
    softfinger collect --out data/default [--n-samples 2200] [--lighting common] [--seed 0]
    softfinger train-perception --data data/default --method B --out runs/default-B [--labels ground_truth]
    softfinger eval-perception --weights default-B [--n 600]
    softfinger eval-perception --rollouts --randomize --out runs/eval   # the states the environments visit
    softfinger export-onnx --weights default-B --out default-B.onnx
    softfinger import-recording --embedded emb.mp4 --outer outer.mp4 --calibration cal.json --out data/real
    softfinger reproduce-weights --out runs/reproduce-weights   # collect + train the shipped models
    softfinger train-agent --algo sac --env SoftFingerReach-v0 --out runs/sac [--obs-mode state] [--max-minutes 30]
    softfinger eval-agent --agent sac-reach-perception --condition randomized --episodes 100
    softfinger sweep --algo sac --grid 'gamma=[0.9, 0.99]' --seeds 0 1 --max-minutes 10 --out runs/sweep   # Ray Tune
    softfinger benchmark --out runs/benchmark [--quick]        # controllers x conditions, Markdown + plots
    softfinger report --quick --out runs/report                # the paper's experiments, figures + Markdown
"""

from __future__ import annotations

import argparse
import copy
import datetime
import json
import math
import platform
import sys
from pathlib import Path
from typing import Any, Sequence

# Where --out goes when it is not given: a new folder per run, never an existing one.
RUNS_DIR = Path("runs")


def _demo(args: argparse.Namespace) -> int:
    from agents.demo import DemoConfig, run_demo

    controller = {"sac": "sac-reach-perception"}.get(args.controller, args.controller)
    cfg = DemoConfig(controller=controller, weights=args.weights, segments=tuple(args.segments), seconds=args.seconds,
                     seed=args.seed, gif_seconds=0.0 if args.no_gif else 8.0, table=args.table,
                     perception_filter=args.filter)
    already = (Path(args.out) / "summary.json").is_file()
    result = run_demo(args.out, cfg, progress=not args.no_progress)
    if already:
        print(f"{args.out}: this demo is already complete; nothing to do")
    print((Path(args.out) / "summary.md").read_text())
    for key, path in result.files.items():
        print(f"{key:>13}: {path}")
    print(f"took {result.summary['wall_s']:.0f} s")
    return 0


def _report(args: argparse.Namespace) -> int:
    from agents.report import ReportConfig, run_report

    if args.workers is not None and args.workers < 1:
        raise ValueError(f"--workers must be >= 1, got {args.workers}")
    cfg = ReportConfig(quick=args.quick, n_train=args.n, epochs=args.epochs, seed=args.seed, backend=args.backend,
                       max_concurrent=args.workers)
    path = run_report(args.out, cfg, progress=not args.no_progress)
    print(path.read_text())
    return 0


def _contact_sheet(args: argparse.Namespace) -> int:
    from softfinger_env.datagen.contact_sheet import make_contact_sheet

    print(f"wrote {make_contact_sheet(args.out)}")
    return 0


def _collect(args: argparse.Namespace) -> int:
    from softfinger_env.datagen.collect import CollectConfig, collect

    from softfinger_env import FingerConfig
    from softfinger_env.sim.config import SensorConfig

    cfg = CollectConfig(n_samples=args.n_samples, test_fraction=args.test_fraction, seed=args.seed,
                        lighting=args.lighting, save_label_images=args.save_label_images, mode=args.mode,
                        stiffness_scale=None if args.stiffness is None else tuple(args.stiffness))
    sensor = SensorConfig.realistic() if args.camera == "realistic" else SensorConfig()
    print(f"dataset complete: {collect(args.out, cfg, FingerConfig().replace(embedded_camera={'sensor': sensor}))}")
    return 0


def _train(args: argparse.Namespace) -> int:
    from perception.model import LossWeights, NetConfig
    from perception.train import TrainConfig, train

    net = NetConfig(**{k: v for k, v in (("channels", args.channels), ("hidden", args.hidden)) if v is not None},
                    pressure_input=args.pressure_input)
    loss = LossWeights(lam=args.lam)
    cfg = TrainConfig(method=args.method, label_source=args.labels, epochs=args.epochs, batch_size=args.batch_size,
                      learning_rate=args.lr, seed=args.seed, uncertainty=args.uncertainty,
                      augment=args.augment, mirror=args.mirror, init_from=args.init_from,
                      distill_from=args.distill_from, bent_weight=args.bent_weight, prune=args.prune, net=net, loss=loss)
    print(f"weights: {train(args.data, args.out, cfg)}")  # one dataset, or several trained on as one
    return 0


def _filter_defaults(args: argparse.Namespace) -> None:
    if args.weights is None:
        from softfinger_env.envs.perceived import DEFAULT_PERCEPTION_MODEL

        args.weights = DEFAULT_PERCEPTION_MODEL


def _train_filter(args: argparse.Namespace) -> int:
    from agents.marker_filter import FilterConfig, train_filter

    cfg = FilterConfig(weights=args.weights, mirror_average=args.mirror_average, episodes_randomised=args.episodes_randomised,
                       episodes_nominal=args.episodes_nominal, hidden=args.hidden, epochs=args.epochs, seed=args.seed,
                       uncertainty_epochs=args.uncertainty_epochs)
    before = Path(args.out) / "filter.pt"
    before = before.read_bytes() if before.is_file() else None
    path = train_filter(args.out, cfg, progress=not getattr(args, "no_progress", False))
    if before is not None:
        print(f"{args.out}: this filter is already trained; nothing to do" if path.read_bytes() == before
              else f"{args.out}: the filter there now has its uncertainty head (its markers are as they were)")
    print(f"filter: {path}")
    return 0


FRAME_ONLY_EVAL_WEIGHTS = ("loop-A", "default-A", "default-B")  # eval-perception's default without --rollouts


def _eval_defaults(args: argparse.Namespace) -> None:
    """--weights left out: with --rollouts the environments' default perception beside the
    paper-scale models; on fresh frames, which carry no chamber pressures for a model that
    reads them, loop-A (the frame-only loop model) beside them. Resolved before the command
    is recorded, so that command.json names them."""
    if args.weights is None:
        if args.rollouts:
            from softfinger_env.envs.perceived import DEFAULT_PERCEPTION_MODEL

            args.weights = [DEFAULT_PERCEPTION_MODEL, "default-A", "default-B"]
        else:
            args.weights = list(FRAME_ONLY_EVAL_WEIGHTS)


def _eval(args: argparse.Namespace) -> int:
    if args.mirror_average and not args.rollouts:
        raise ValueError("--mirror-average applies to --rollouts (the environments' frames)")
    import softfinger_env  # noqa: F401
    from agents.perception_eval import (evaluate, evaluate_rollouts, latency, plot_heatmap, rollout_frames, simulate_test_frames,
                                        uncertainty_on_unfamiliar_frames)
    from perception.files import atomic_write_json
    from perception.inference import BendingPerception

    out: dict[str, object] = {}
    if args.filter and not args.rollouts:
        raise ValueError("--filter applies to --rollouts (a filter over time needs whole episodes)")
    if args.rollouts:
        # The distribution controllers make: env rollouts, nominal or randomised. Each filter
        # over time reads the same episodes whole, every step from the reset frame on, as it
        # runs in the environments, in the same pass; its figures are on the same frames.
        from agents.marker_filter import EpisodeReader, filter_report
        from perception.temporal import MarkerFilter, filter_label

        filters = [(f, MarkerFilter.load(f)) for f in args.filter or []]
        # One reader per CNN and read mode: filters of the same CNN share its readings.
        by_base = {}
        for _, filt in filters:
            base = (filt.base_sha256, filt.mirror_average)
            if base not in by_base:
                by_base[base] = EpisodeReader(filt)  # refuses a filter and CNN that do not belong together
        readers = [by_base[(filt.base_sha256, filt.mirror_average)] for _, filt in filters]

        def read(e: dict) -> None:
            for r in by_base.values():
                r(e)

        frames = rollout_frames(args.episodes, args.seed, randomize=args.randomize, lighting=args.lighting, progress=True,
                                on_episode=read if by_base else None)
        # With --mirror-average each model is measured twice on the same frames: as it is
        # and reading each frame with its mirror images ("<model>, mirror-averaged").
        for w, mirror in [(w, m) for w in args.weights for m in ((False, True) if args.mirror_average else (False,))]:
            model = BendingPerception.load(w)
            key = f"{w}, mirror-averaged" if mirror else w
            out[key] = evaluate_rollouts(model, frames, mirror_average=mirror)
            if model.has_uncertainty:
                out[key]["uncertainty_on_unfamiliar_frames"] = uncertainty_on_unfamiliar_frames(
                    model, frames, seed=args.seed, mirror_average=mirror)
            out[key]["rollouts"] = {"episodes_per_policy": args.episodes, "seed": args.seed, "randomize": args.randomize,
                                    "lighting": args.lighting, "frames": int(len(frames.images)), "mirror_average": mirror}
            if args.out:
                png = (Path(args.out) / f"heatmap_{Path(str(w)).name}{'_mirror' if mirror else ''}_"
                       f"{'randomised' if args.randomize else 'nominal'}.png")
                plot_heatmap(out[key], png)
                out[key]["heatmap_png"] = str(png)
        for (f, filt), reader in zip(filters, readers):
            res = filter_report(filt, reader.episodes)
            read = "mirror-averaged" if filt.mirror_average else "read once"
            # A filter.pt is named by its folder; a name met twice gets its position added.
            label = filter_label(f)
            key = f"{filt.metadata['base_model']}, {read}, filtered by {label}"
            if key in out:
                label = f"{label}-{args.filter.index(f) + 1}"
                key = f"{filt.metadata['base_model']}, {read}, filtered by {label}"
            out[key] = {"method": reader.model.method, **res["filtered"], "cnn_alone": res["cnn"]["overall"],
                        "rollouts": {"episodes_per_policy": args.episodes, "seed": args.seed, "randomize": args.randomize,
                                     "frames": res["frames"], "mirror_average": filt.mirror_average,
                                     "base_model": filt.metadata["base_model"], "lighting": args.lighting, "filter": str(f)}}
            if args.out:
                png = Path(args.out) / f"heatmap_filter_{label}_{'randomised' if args.randomize else 'nominal'}.png"
                plot_heatmap(out[key], png)
                out[key]["heatmap_png"] = str(png)
    else:
        models = {w: BendingPerception.load(w) for w in args.weights}
        reading = [w for w, m in models.items() if m.reads_pressure]
        if reading:
            raise ValueError(f"{reading} read the chamber pressures beside the frame; evaluate them on environment "
                             f"rollouts, which record the pressures: eval-perception --rollouts --weights {' '.join(reading)}")
        frames = simulate_test_frames(args.n, args.seed, args.lighting)
        for w in args.weights:
            model = models[w]
            out[w] = evaluate(model, frames=frames, seed=args.seed, lighting=args.lighting)
            out[w]["latency"] = latency(model, frames[0])
        if args.out:
            from agents.perception_eval import plot_marker_errors

            png = plot_marker_errors(out, Path(args.out) / "marker_errors.png",
                                     f"{args.n} fresh frames, {args.lighting} light, seeds {args.seed}+")
            print(f"wrote {png}", file=sys.stderr)
    text = json.dumps(out, indent=2)
    print(text)
    if args.out:
        print(f"wrote {atomic_write_json(Path(args.out) / 'eval_perception.json', out)}", file=sys.stderr)
    return 0


def _export(args: argparse.Namespace) -> int:
    from perception.inference import BendingPerception

    print(f"wrote {BendingPerception.load(args.weights).export_onnx(args.out)}")
    return 0


def _import_recording(args: argparse.Namespace) -> int:
    from perception.recordings import import_recording, load_calibration

    root = import_recording(args.embedded, args.outer, load_calibration(args.calibration), args.out,
                            test_fraction=args.test_fraction, seed=args.seed)
    print(f"dataset complete: {root}")
    return 0


def _reproduce(args: argparse.Namespace) -> int:
    from agents.recipes import reproduce

    reproduce(args.out, args.models)
    return 0


def _key_values(pairs: Sequence[str] | None, what: str, parse: bool = True) -> dict[str, object]:
    """KEY=VALUE strings -> a dict, each value read as YAML (numbers, lists, true/false)
    unless `parse` is False (paths stay strings)."""
    import yaml

    out: dict[str, object] = {}
    for pair in pairs or []:
        key, sep, value = pair.partition("=")
        if not sep or not key:
            raise ValueError(f"{what} must be KEY=VALUE, got {pair!r}")
        try:
            out[key] = yaml.safe_load(value) if parse else value
        except yaml.YAMLError as exc:
            raise ValueError(f"{what} {pair!r}: the value is not YAML ({str(exc).splitlines()[0]})") from exc
    return out


def _train_agent(args: argparse.Namespace) -> int:
    from agents.training import train_agent

    if args.recipe is not None:
        from agents.recipes import AGENT_RECIPES

        recipe = copy.deepcopy(AGENT_RECIPES[args.recipe])  # recipes share nested dicts; train_agent gets its own
        train_agent(args.out, str(recipe.pop("algo")), str(recipe.pop("env_id")), progress_bar=not args.no_progress,
                    trust_code=args.trust_code, **recipe)
        return 0
    train_agent(args.out, args.algo, args.env, obs_mode=args.obs_mode, env_kwargs=_key_values(args.env_kwarg, "--env-kwarg"),
                n_timesteps=args.n_timesteps, n_envs=args.n_envs, seed=args.seed,
                overrides=_key_values(args.hyperparam, "--hyperparam"), conf_file=args.conf_file,
                eval_freq=args.eval_freq, eval_episodes=args.eval_episodes, checkpoint_freq=args.checkpoint_freq,
                max_wall_s=None if args.max_minutes is None else 60.0 * args.max_minutes,
                stop_at_steps=args.stop_at_steps, progress_bar=not args.no_progress, trust_code=args.trust_code)
    return 0


SCRIPTED = ("open-loop", "closed-loop")


def _eval_agent(args: argparse.Namespace) -> int:
    from agents.evaluation import CONDITIONS, held_out_seeds, run_episodes, summarize
    from perception.files import atomic_write_json

    if args.condition not in CONDITIONS:
        raise ValueError(f"--condition must be one of {list(CONDITIONS)}, got {args.condition!r}")
    if args.damping and args.agent != "closed-loop":
        raise ValueError(f"--damping is the closed loop's (--agent closed-loop), got --agent {args.agent}")
    if args.damping is not None:  # before the steady-state table is built (seconds), not after
        from agents.checks import non_negative

        non_negative("damping", args.damping)
    if args.uncertainty_floor_mm is not None and args.agent != "closed-loop":
        raise ValueError(f"--uncertainty-floor-mm is the closed loop's (--agent closed-loop), got --agent {args.agent}")
    if args.uncertainty_floor_mm is not None and not (math.isfinite(args.uncertainty_floor_mm)
                                                      and args.uncertainty_floor_mm >= 0):
        raise ValueError("--uncertainty-floor-mm must be a finite number >= 0 (0: equal marker weights), "
                         f"got {args.uncertainty_floor_mm!r}")
    if args.agent in SCRIPTED:
        from agents.benchmark import scripted_controller
        from agents.scripted import SteadyStateTable

        closed: dict[str, object] = {"damping": args.damping} if args.damping else {}
        if args.uncertainty_floor_mm is not None:
            closed["uncertainty_floor_mm"] = args.uncertainty_floor_mm or None
        policy = scripted_controller(args.agent.replace("-", "_"), SteadyStateTable.cached(args.table), args.env,
                                     **closed)
        kw: dict[str, object] = {"obs_mode": args.obs_mode or ("state" if args.agent == "open-loop" else "perception")}
        if args.uncertainty_floor_mm and kw["obs_mode"] != "perception":
            print(f"note: --uncertainty-floor-mm weighs the CNN's markers by their predicted error; "
                  f"obs_mode {kw['obs_mode']!r} has none, so the markers are weighed equally", file=sys.stderr)
    else:
        from agents.training import load_agent, trained_env_kwargs

        policy = load_agent(args.agent, trust_code=args.trust_code)
        kw = trained_env_kwargs(policy.softfinger)
        if policy.softfinger["env_id"] != args.env:
            print(f"note: {args.agent} was trained on {policy.softfinger['env_id']}, evaluated on {args.env}", file=sys.stderr)
    kw.update(CONDITIONS[args.condition])
    kw.update(_key_values(args.env_kwarg, "--env-kwarg"))
    wrapper = None if args.agent in SCRIPTED else policy.softfinger.get("env_wrapper")
    from tqdm.auto import tqdm

    seeds = tqdm(held_out_seeds(args.episodes, args.seed_from), unit="episode", desc=f"eval {args.agent}", leave=False)
    records = run_episodes(policy, args.env, kw, seeds=seeds, env_wrapper=wrapper)
    out = {"agent": args.agent, "env_id": args.env, "condition": args.condition, "env_kwargs": kw,
           "seeds": [args.seed_from, args.seed_from + args.episodes], **summarize(records)}
    if args.agent == "closed-loop":  # what the scripted loop ran with, so two runs can be told apart
        out["controller"] = {"damping": policy.damping, "uncertainty_floor_mm": policy.uncertainty_floor_mm,
                             "gain": policy.gain, "lookahead_steps": policy.lookahead_steps}
    print(json.dumps(out, indent=2, default=str))
    if args.out:
        from agents.evaluation import plot_final_errors

        png = plot_final_errors(records, Path(args.out) / "final_errors.png", f"{args.agent} on {args.env}, {args.condition}")
        print(f"wrote {atomic_write_json(Path(args.out) / 'eval_agent.json', json.loads(json.dumps(out, default=str)))} "
              f"and {png}", file=sys.stderr)
    return 0


def _sweep(args: argparse.Namespace) -> int:
    from agents.sweep import plot_sweep, sweep

    base: dict[str, object] = {"obs_mode": args.obs_mode, "n_timesteps": args.n_timesteps, "eval_freq": args.eval_freq,
                               "eval_episodes": args.eval_episodes,
                               "max_wall_s": None if args.max_minutes is None else 60.0 * args.max_minutes}
    grid = _key_values(args.grid, "--grid")
    results = sweep(args.out, args.algo, args.env, grid=grid, seeds=args.seeds,  # type: ignore[arg-type]
                    base={k: v for k, v in base.items() if v is not None}, max_concurrent=args.max_concurrent,
                    address=args.address, trust_code=args.trust_code)
    png = plot_sweep(results, Path(args.out) / "success_vs_time.png", f"{args.algo.upper()} on {args.env}")
    for r in results:
        f = r["final_eval"]
        print(f"{r['name']}: {f['success_rate']:.0%} success, median {f['marker_error_median_mm']:.2f} mm, "
              f"{r['timesteps']} steps in {r['wall_s'] / 60:.1f} min")
    print(f"wrote {png} and {Path(args.out) / 'sweep.json'}")
    return 0


def _benchmark(args: argparse.Namespace) -> int:
    from agents.benchmark import default_controllers, run_benchmark, select_controllers

    agents = _key_values(args.agent, "--agent", parse=False)
    controllers = select_controllers(default_controllers({k: str(v) for k, v in agents.items()}), args.controllers)
    if args.quick:
        episodes, conditions, track = 2, args.conditions or ["nominal", "payload_20g"], 1
    else:
        episodes, conditions, track = args.episodes, args.conditions, None
    run_benchmark(args.out, episodes=episodes, conditions=conditions, controllers=controllers, track_episodes=track,
                  workers=args.workers)
    print((Path(args.out) / "benchmark.md").read_text())
    return 0

EXAMPLES: dict[str, str] = {
    "demo": "softfinger demo --out runs/demo                  # closed loop on the perceived markers\n"
            "  softfinger demo --controller sac --out runs/demo-sac",
    "report": "softfinger report --quick --out runs/report-quick\n"
              "  softfinger report --out runs/report              # the paper's scale: hours here",
    "contact-sheet": "softfinger contact-sheet --out runs/contact-sheet",
    "collect": "softfinger collect --out data/default --n 2200 --seed 0\n"
               "  softfinger collect --out data/loop --mode loop --n 24000",
    "train-perception": "softfinger train-perception --data data/default --method B --out runs/default-B",
    "eval-perception": "softfinger eval-perception --weights loop-A default-B --n 600 --out runs/eval\n"
                       "  softfinger eval-perception --rollouts --randomize --weights loop-A --out runs/eval-rollouts",
    "train-filter": "softfinger train-filter --out runs/filter",
    "export-onnx": "softfinger export-onnx --weights default-B --out default-B.onnx",
    "import-recording": "softfinger import-recording --embedded emb.mp4 --outer outer.mp4 --calibration cal.json "
                        "--out data/real",
    "reproduce-weights": "softfinger reproduce-weights --models loop-A --out runs/reproduce-weights",
    "train-agent": "softfinger train-agent --algo sac --out runs/sac --max-minutes 30\n"
                   "  softfinger train-agent --recipe sac-reach-perception --out runs/sac-shipped",
    "eval-agent": "softfinger eval-agent --agent sac-reach-perception --condition randomized --n 100 --out runs/eval-sac",
    "sweep": "softfinger sweep --algo sac --grid 'gamma=[0.9, 0.99]' --seeds 0 1 --max-minutes 10 --out runs/sweep",
    "benchmark": "softfinger benchmark --quick --out runs/benchmark-quick\n"
                 "  softfinger benchmark --workers 2 --out runs/benchmark",
}


def _command(sub: Any, name: str, help: str) -> argparse.ArgumentParser:
    """A subcommand whose --help ends with an example."""
    return sub.add_parser(name, help=help, description=help[:1].upper() + help[1:] + ".",
                          epilog=f"example:\n  {EXAMPLES[name]}", formatter_class=argparse.RawDescriptionHelpFormatter)


def _out(p: argparse.ArgumentParser, what: str) -> None:
    p.add_argument("--out", default=None, help=f"{what} (default: a new folder runs/{p.prog.split()[-1]}-<date>-<time>)")


def default_out(command: str, runs: Path | None = None) -> Path:
    """A new folder under runs/ for a command's output: runs/<command>-<date>-<time>, with a
    suffix if that exists already; never an existing folder."""
    runs = RUNS_DIR if runs is None else runs
    stamp = datetime.datetime.now().strftime("%Y%m%d-%H%M%S")
    path, k = runs / f"{command}-{stamp}", 1
    while path.exists():
        path, k = runs / f"{command}-{stamp}-{k}", k + 1
    return path


def _versions() -> dict[str, str]:
    from importlib import metadata

    import softfinger_env

    out = {"python": platform.python_version(), "softfinger": softfinger_env.__version__}
    for dist in ("mujoco", "gymnasium", "torch", "stable-baselines3", "numpy", "opencv-python-headless"):
        try:
            out[dist] = metadata.version(dist)
        except metadata.PackageNotFoundError:
            pass
    return out


def record_command(args: argparse.Namespace, argv: Sequence[str]) -> Path | None:
    """Write the run's full configuration (every option, defaults included, the command
    line and the versions) beside its output: `<out>/command.json`, or `<file>.command.json`
    for a command whose --out is a file. A resumed run appends its entry."""
    from perception.files import atomic_write_json

    out = getattr(args, "out", None)
    if out is None:
        return None
    out = Path(out)
    path = out.with_name(out.name + ".command.json") if args.command == "export-onnx" else out / "command.json"
    entry = {"command": args.command, "argv": list(argv),
             "options": {k: v for k, v in vars(args).items() if k not in ("func", "resolve", "command")},
             "started": datetime.datetime.now().isoformat(timespec="seconds"), "versions": _versions()}
    try:
        runs = list(json.loads(path.read_text()).get("runs", [])) if path.is_file() else []
    except (ValueError, AttributeError):  # not ours, or cut short: keep it aside and start a new log
        path.replace(path.with_name(path.name + ".unreadable"))
        runs = []
    return atomic_write_json(path, {"runs": [*runs, json.loads(json.dumps(entry, default=str))]})


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(prog="softfinger", description="The vision-sensed soft finger: simulate, perceive, control.")
    parser.add_argument("--debug", action="store_true", help="show the full traceback of an error")
    sub = parser.add_subparsers(dest="command", required=True, metavar="COMMAND")

    p = _command(sub, "demo", help="the main job: target-curve tracking with the sensor in the loop, as MP4 + GIF")
    _out(p, "folder for demo.mp4, demo.gif, frame.png, steps.csv and summary.md/json")
    p.add_argument("--controller", default="closed-loop",
                   help="closed-loop (default), open-loop, sac (the shipped sac-reach-perception), or an SB3 run "
                        "folder / .zip")
    p.add_argument("--weights", default=None,
                   help="the perception model in the loop (default: the environments' loop-AP120k-bent; for a trained policy, "
                        "the model it was trained on)")
    p.add_argument("--filter", default=None, metavar="FILTER",
                   help="a marker filter over time on the CNN's readings (a shipped name: filter-AP120k-bent-1320 or "
                        "filter-AP120k-bent, a filter.pt or train-filter folder; default: none, or for a trained policy the one it was trained with)")
    p.add_argument("--segments", nargs="+", default=["star", "circle"],
                   help="Track trajectories, one episode each (default: star circle)")
    p.add_argument("--seconds", type=float, default=None, help="length of each segment (default: the episode's 10 s)")
    p.add_argument("--seed", type=int, default=0, help="the first segment's episode seed (default: %(default)s)")
    p.add_argument("--table", default=None,
                   help="scripted controllers: steady-state table cache (.npz, built if missing; default: in --out)")
    p.add_argument("--no-gif", action="store_true", help="only the MP4")
    p.add_argument("--no-progress", action="store_true", help="no progress bar")
    p.set_defaults(func=_demo)

    p = _command(sub, "report", help="the paper's experiments (Figs. 4-11, latency) as PNG figures and a Markdown "
                                     "report beside the paper's numbers (resumes)")
    _out(p, "folder for report.md, report.json, the figures, datasets and runs (the same --out resumes)")
    p.add_argument("--quick", action="store_true", help="400 samples, 40 epochs, three lambdas: under 10 min here")
    p.add_argument("--n", type=int, default=None, help="training samples (default: 2200, the paper's; --quick: 400)")
    p.add_argument("--epochs", type=int, default=None, help="epochs of every model (default: 100 for A, 200 for B; --quick: 40)")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--backend", choices=["auto", "local", "ray"], default="auto",
                   help="where the runs go: Ray Tune when installed (auto), or local processes")
    p.add_argument("--workers", type=int, default=None, help="runs at once (default: one per core)")
    p.add_argument("--no-progress", action="store_true")
    p.set_defaults(func=_report)

    p = _command(sub, "contact-sheet", help="embedded and label views of characteristic bends, as one PNG")
    _out(p, "folder for contact_sheet.png")
    p.set_defaults(func=_contact_sheet)

    p = _command(sub, "collect", help="record a perception dataset from the simulated finger (resumes if interrupted)")
    _out(p, "dataset folder (run again with the same --out to resume)")
    p.add_argument("--n", "--n-samples", dest="n_samples", type=int, default=2200, help="frames (default: %(default)s)")
    p.add_argument("--test-fraction", type=float, default=0.1)
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--lighting", default="common", choices=["dark", "a_bit_dark", "common", "bright", "random", "every_level"],
                   help="a level; random: drawn around common per sequence; every_level: drawn around each level in turn")
    p.add_argument("--camera", choices=["ideal", "realistic"], default="ideal",
                   help="the embedded camera: ideal (the render) or realistic (vignetting, auto-exposure, noise, "
                        "white balance, MJPEG; softfinger_env.sim.config.SensorConfig)")
    p.add_argument("--save-label-images", action="store_true", help="also store the outer label views")
    p.add_argument("--mode", choices=["paper", "loop"], default="paper",
                   help="paper: the paper's bending processes; loop: what controllers make the finger do, with "
                        "steps, walks, disturbances and every lighting level (default: %(default)s)")
    p.add_argument("--stiffness", type=float, nargs=2, metavar=("LO", "HI"), default=None,
                   help="loop mode: draw each sequence's stiffness scale from LO-HI instead of 0.7-1.3 "
                        "(0.7 0.9: the deep bends of softer fingers)")
    p.set_defaults(func=_collect)

    p = _command(sub, "train-perception", help="train the multi-task CNN on a dataset (resumes from the run folder)")
    p.add_argument("--data", required=True, nargs="+", metavar="DATA",
                   help="a dataset folder, or several trained on as one (each keeps its own train/test split)")
    _out(p, "run folder: log.csv, loss_curves.png, last.pt, model.pt + model.json (the same --out resumes)")
    p.add_argument("--method", choices=["A", "B"], default="B")
    p.add_argument("--labels", choices=["label_images", "ground_truth"], default="label_images",
                   help="train on markers found in the label images (the paper's way) or on the simulator's ground truth")
    p.add_argument("--epochs", type=int, default=None, help="default: 100 for A, 200 for B")
    p.add_argument("--batch-size", type=int, default=32)
    p.add_argument("--lr", type=float, default=0.003)
    p.add_argument("--lam", type=float, default=1.0,
                   help="Eq. 5's lambda, the weight of the direction loss beside the markers' (default: the paper's 1)")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--uncertainty", action="store_true",
                   help="also learn a predicted error with each prediction (a head that leaves Eq. 5's training unchanged)")
    p.add_argument("--augment", action="store_true",
                   help="method A: vary each training frame's light (channel gains, ambient offset, sensor noise)")
    p.add_argument("--mirror", action="store_true",
                   help="mirror each training frame left-right and up-down at random, with its markers and direction "
                        "(the finger is symmetric about both planes)")
    p.add_argument("--channels", type=int, nargs="+", default=None, metavar="C",
                   help="the network's convolutions, one stride-2 layer each (default: 16 32 64 64 96)")
    p.add_argument("--hidden", type=int, default=None, help="the shared layer's width (default: 256)")
    p.add_argument("--pressure-input", action="store_true",
                   help="the CNN also reads the measured chamber pressures (as loop-AP; with --init-from a frame-only "
                        "model, its fusion layer starts by ignoring them)")
    p.add_argument("--init-from", default=None, metavar="WEIGHTS",
                   help="fine-tune: start from these weights (a shipped name, a model.pt or a run folder) of the same network")
    p.add_argument("--prune", action="store_true",
                   help="with --init-from a wider network: start from it narrowed to --channels, each convolution "
                        "keeping its filters of the largest L1 norm (a cheaper CNN fine-tuned from a trained one)")
    p.add_argument("--distill-from", default=None, metavar="WEIGHTS",
                   help="the marker head learns these weights' mirror-averaged reading of each training frame instead of "
                        "the labels (one reading that learns what four give; the labels still train the direction and "
                        "uncertainty heads); the model must read the same input")
    p.add_argument("--bent-weight", type=float, default=1.0, metavar="W",
                   help="draw the frames whose labelled tip lies >= 55 mm off the axis (where the camera loses sight of "
                        "the tip section) W times as often as the others, with replacement (default: 1, every frame once an epoch)")
    p.set_defaults(func=_train)

    p = _command(sub, "eval-perception", help="accuracy and latency on freshly simulated frames (JSON, PNG)")
    p.add_argument("--weights", nargs="+", default=None,
                   help="shipped names, model.pt files or run folders (default: with --rollouts the environments' "
                        "default perception, default-A and default-B; without, loop-A, default-A and default-B)")
    p.add_argument("--n", type=int, default=600)
    p.add_argument("--seed", type=int, default=10_000)
    p.add_argument("--lighting", default="common", choices=["dark", "a_bit_dark", "common", "bright", "random"])
    p.add_argument("--rollouts", action="store_true",
                   help="evaluate on environment rollouts (random steps, random walks, feedforward reaches) instead of "
                        "the collection's bending processes; adds a heat map of tip error over the command square")
    p.add_argument("--episodes", type=int, default=10, help="--rollouts: episodes per rollout policy (default: %(default)s)")
    p.add_argument("--randomize", action="store_true", help="--rollouts: per-episode payload, stiffness, pushes and light")
    p.add_argument("--mirror-average", action="store_true",
                   help="--rollouts: also measure each model reading every frame with its three mirror images, "
                        "averaged (the envs' perception_mirror_average=True)")
    p.add_argument("--filter", nargs="+", default=None, metavar="FILTER",
                   help="--rollouts: also measure each marker filter (a shipped name, filter.pt or train-filter folder) "
                        "on its own CNN, run over every step of the same episodes")
    _out(p, "folder for eval_perception.json (and heat maps with --rollouts)")
    p.set_defaults(func=_eval, resolve=_eval_defaults)

    p = _command(sub, "train-filter", help="train the marker filter over time on a CNN's readings of rollouts (resumes)")
    p.add_argument("--weights", default=None,
                   help="the CNN the filter corrects: a shipped name, model.pt or run folder (default: the environments' "
                        "loop-AP120k-bent)")
    p.add_argument("--mirror-average", action=argparse.BooleanOptionalAction, default=None,
                   help="read each frame with its three mirror images, or once (default: as the model's metadata says, "
                        "as the environments read it)")
    p.add_argument("--episodes-randomised", type=int, default=360, metavar="N",
                   help="randomised episodes per rollout policy (default: %(default)s)")
    p.add_argument("--episodes-nominal", type=int, default=80, metavar="N",
                   help="nominal episodes per rollout policy (default: %(default)s)")
    p.add_argument("--hidden", type=int, default=128, help="units in each of the filter's two hidden layers (default: %(default)s)")
    p.add_argument("--epochs", type=int, default=100, help="(default: %(default)s)")
    p.add_argument("--seed", type=int, default=0, help="the fit's seed (the episodes' seeds are fixed; default: %(default)s)")
    p.add_argument("--uncertainty-epochs", type=int, default=30, metavar="N",
                   help="epochs of the uncertainty head, fitted after the markers' network (0: none, the observation keeps "
                        "the CNN's own; a folder with a filter and no head gets one; default: %(default)s)")
    _out(p, "run folder: episodes/ (the CNN's readings, one .npz an episode), filter.pt + filter.json (the same --out resumes)")
    p.set_defaults(func=_train_filter, resolve=_filter_defaults)

    p = _command(sub, "export-onnx", help="export a perception CNN to ONNX")
    p.add_argument("--weights", default="default-B", help="a shipped name, a model.pt or a run folder (default: %(default)s)")
    p.add_argument("--out", default=None, help="the .onnx file (default: <weights>.onnx in a new folder under runs/)")
    p.set_defaults(func=_export)

    p = _command(sub, "import-recording", help="turn two videos or frame folders (embedded, outer camera) into a dataset")
    p.add_argument("--embedded", required=True, help="video file or folder of frames from the embedded camera")
    p.add_argument("--outer", required=True, help="video file or folder of frames from the outer (label) camera")
    p.add_argument("--calibration", required=True, help="JSON: the outer camera's views (see perception/recordings.py)")
    _out(p, "dataset folder")
    p.add_argument("--test-fraction", type=float, default=0.1)
    p.add_argument("--seed", type=int, default=0)
    p.set_defaults(func=_import_recording)

    from agents.recipes import RECIPES

    p = _command(sub, "reproduce-weights", help="collect the datasets and train the shipped perception models (resumes)")
    _out(p, "folder for the datasets and the runs (the same --out resumes); nothing is written into the installed package")
    p.add_argument("--models", nargs="+", choices=list(RECIPES), default=list(RECIPES),
                   help="which shipped models to make (default: all; recipes in agents/recipes.py)")
    p.set_defaults(func=_reproduce)

    from agents.training import ALGOS, OBS_MODES

    envs = ["SoftFingerReach-v0", "SoftFingerTrack-v0"]
    p = _command(sub, "train-agent", help="train an SB3 agent (SAC, TD3, PPO) with the shipped rl-zoo3 hyperparameters (resumes)")
    _out(p, "run folder (see agents/training.py; the same --out resumes)")
    from agents.recipes import AGENT_RECIPES

    p.add_argument("--recipe", choices=list(AGENT_RECIPES), default=None,
                   help="retrain a shipped agent exactly as it was made (agents/recipes.py); other options are ignored")
    p.add_argument("--algo", choices=ALGOS, default="sac")
    p.add_argument("--env", choices=envs, default="SoftFingerReach-v0")
    p.add_argument("--obs-mode", choices=OBS_MODES, default=None, help="default: the YAML entry's env_kwargs (perception)")
    p.add_argument("--n-timesteps", type=int, default=None, help="default: the YAML entry's")
    p.add_argument("--n-envs", type=int, default=None, help="default: the YAML entry's (perceived: one batched CNN for all)")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--conf-file", default=None, help="an rl-zoo3 YAML instead of the shipped one")
    p.add_argument("--hyperparam", nargs="*", metavar="KEY=VALUE", help="override the YAML entry (values read as YAML)")
    p.add_argument("--env-kwarg", nargs="*", metavar="KEY=VALUE", help="environment keyword (values read as YAML)")
    p.add_argument("--eval-freq", type=int, default=5000, help="held-out evaluation every this many steps")
    p.add_argument("--eval-episodes", type=int, default=20)
    p.add_argument("--checkpoint-freq", type=int, default=10_000)
    p.add_argument("--max-minutes", type=float, default=None, help="stop after this much training time (wall-clock, evaluations excluded)")
    p.add_argument("--stop-at-steps", type=int, default=None,
                   help="stop at this many steps as --max-minutes stops: a run the budget stopped at N steps is "
                        "retrained exactly with --stop-at-steps N (and its --n-timesteps)")
    p.add_argument("--no-progress", action="store_true", help="no progress bar")
    p.add_argument("--trust-code", action="store_true",
                   help="resume a checkpoint as SB3 does, unpickling it (and a replay buffer pickled before 0.16.0); "
                        "only for a run folder that is your own (default: read without running anything)")
    p.set_defaults(func=_train_agent)

    p = _command(sub, "eval-agent", help="a trained or scripted controller on held-out seeds under a condition (JSON)")
    p.add_argument("--agent", required=True,
                   help="a shipped policy (sac-reach-perception, sac-reach-randomized, sac-reach-net-command, sac-reach-precision, sac-reach-half-nominal), a train-agent run folder or .zip, or open-loop / closed-loop")
    p.add_argument("--trust-code", action="store_true",
                   help="load a model file that holds pickled code (a lambda schedule) as SB3 does; only for a file "
                        "you trust (default: refused, since loading it would run that code)")
    p.add_argument("--env", choices=envs, default="SoftFingerReach-v0")
    p.add_argument("--condition", default="nominal", help="one of agents.evaluation.CONDITIONS (default: %(default)s)")
    p.add_argument("--n", "--episodes", dest="episodes", type=int, default=100, help="episodes (default: %(default)s)")
    p.add_argument("--seed", "--seed-from", dest="seed_from", type=int, default=100_000,
                   help="first held-out seed (default: %(default)s)")
    p.add_argument("--obs-mode", choices=OBS_MODES, default=None, help="scripted controllers: what they observe")
    p.add_argument("--env-kwarg", nargs="*", metavar="KEY=VALUE", help="extra environment keyword (values read as YAML)")
    p.add_argument("--table", default=None, help="scripted: steady-state table cache (.npz, built if missing)")
    p.add_argument("--damping", type=float, default=0.0,
                   help="closed-loop: derivative gain against the markers' motion (0: off; the benchmark's 1.25 "
                        "stills a tip payload's swing)")
    p.add_argument("--uncertainty-floor-mm", type=float, default=None,
                   help="closed-loop: weigh each marker by floor^2 / (floor^2 + its predicted error^2) "
                        "(default: the controller's 0.25 mm; 0: equal weights)")
    _out(p, "folder for eval_agent.json and final_errors.png")
    p.set_defaults(func=_eval_agent)

    p = _command(sub, "sweep", help="seeds x hyperparameters x conditions through Ray Tune (pip install softfinger[cluster])")
    _out(p, "sweep folder: one train-agent run per trial (the same --out resumes)")
    p.add_argument("--algo", choices=ALGOS, default="sac")
    p.add_argument("--env", choices=envs, default="SoftFingerReach-v0")
    p.add_argument("--grid", nargs="+", required=True, metavar="KEY=[V1, V2]",
                   help="a YAML list per key: a hyperparameter, env_kwargs.<keyword> or obs_mode")
    p.add_argument("--seeds", type=int, nargs="+", default=[0])
    p.add_argument("--obs-mode", choices=OBS_MODES, default=None)
    p.add_argument("--n-timesteps", type=int, default=None)
    p.add_argument("--max-minutes", type=float, default=None, help="training-time budget of each trial (wall-clock, evaluations excluded)")
    p.add_argument("--eval-freq", type=int, default=5000)
    p.add_argument("--eval-episodes", type=int, default=20)
    p.add_argument("--max-concurrent", type=int, default=None, help="default: one trial per core")
    p.add_argument("--address", default=None, help="a Ray cluster (default: start one on this machine)")
    p.add_argument("--trust-code", action="store_true",
                   help="resume trials as train-agent --trust-code does (a sweep of your own from before 0.16.0)")
    p.set_defaults(func=_sweep)

    from agents.evaluation import CONDITIONS

    p = _command(sub, "benchmark", help="controllers x conditions on held-out seeds: Markdown table and plots (resumes)")
    _out(p, "folder for benchmark.md/json and plots (the same --out resumes)")
    p.add_argument("--quick", action="store_true", help="2 episodes a cell, two conditions: checks that it all runs")
    p.add_argument("--n", "--episodes", dest="episodes", type=int, default=100, help="Reach episodes a cell (Track: a tenth)")
    p.add_argument("--conditions", nargs="+", choices=list(CONDITIONS), default=None, help="default: all")
    p.add_argument("--agent", nargs="*", metavar="NAME=PATH", help="also benchmark these trained agents")
    p.add_argument("--controllers", nargs="+", metavar="NAME", default=None,
                   help="only these controllers, by their row names (e.g. 'closed loop (perceived)', "
                        "sac-reach-randomized, an --agent NAME; default: all)")
    p.add_argument("--workers", type=int, default=1, help="cells run in this many processes")
    p.set_defaults(func=_benchmark)
    return parser


def main(argv: Sequence[str] | None = None) -> int:
    """Run a command. A user error (missing folder, bad dataset, unknown model, a value
    out of range) is one line on stderr and exit status 2; `--debug` shows the traceback.
    Without --out, a command writes to a new folder under runs/ (and says which)."""
    argv = list(sys.argv[1:] if argv is None else argv)
    parser = build_parser()
    args = parser.parse_args(argv)
    created: Path | None = None
    if hasattr(args, "out") and args.out is None:
        folder = default_out(args.command)
        args.out = str(folder / f"{Path(str(args.weights)).name}.onnx") if args.command == "export-onnx" else str(folder)
        defaulted = True
    else:
        defaulted = False
    try:
        if getattr(args, "resolve", None) is not None:
            args.resolve(args)  # defaults known only at run time (a command's set_defaults(resolve=...))
        out = Path(args.out) if getattr(args, "out", None) else None
        if out is not None:
            folder = out.parent if args.command == "export-onnx" else out
            if not folder.exists():
                created = folder
            folder.mkdir(parents=True, exist_ok=True)
            record_command(args, argv)
        status = int(args.func(args))
        if defaulted:
            print(f"softfinger {args.command}: output in {args.out}", file=sys.stderr)
        return status
    except KeyboardInterrupt:
        where = f" --out {args.out}" if getattr(args, "out", None) else ""
        print(f"softfinger {args.command}: interrupted; run the same command{where} again to resume", file=sys.stderr)
        return 130
    except (ValueError, RuntimeError, OSError, KeyError) as exc:
        _forget(created)
        if args.debug:
            raise
        print(f"softfinger {args.command}: error: {exc}", file=sys.stderr)
        return 2


def _forget(created: Path | None) -> None:
    """After a user error, remove the folder this command made if it holds nothing but its command.json."""
    if created is not None and created.is_dir() and {p.name for p in created.iterdir()} <= {"command.json"}:
        for p in created.iterdir():
            p.unlink()
        created.rmdir()


if __name__ == "__main__":
    sys.exit(main())
