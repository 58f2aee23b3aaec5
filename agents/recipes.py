"""How each shipped perception model is made: its dataset and its training, as data.

    softfinger reproduce-weights --out runs/reproduce-weights                  # every shipped model
    softfinger reproduce-weights --models default-B --out runs/reproduce-weights  # one

`reproduce(out, names)` collects each dataset once under `out` and trains each model
in its own folder there (both resume), never writing into the installed package.
"""

from __future__ import annotations

import os
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Callable, Sequence


@dataclass(frozen=True)
class Recipe:
    """A shipped model: the dataset folder (under `--out`) it is trained on, or several
    trained on as one (perception.dataset.concat_datasets), and how."""

    dataset: str | tuple[str, ...]
    # Keyword arguments of perception.train.TrainConfig; "net" and "loss" as dicts of
    # NetConfig's and LossWeights' keywords (plain data: the command line's start loads no torch).
    train: dict[str, Any]

    def train_config(self) -> Any:
        """The recipe's perception.train.TrainConfig."""
        from perception.model import LossWeights, NetConfig
        from perception.train import TrainConfig

        kw = dict(self.train)
        if "net" in kw:
            kw["net"] = NetConfig(**kw["net"])
        if "loss" in kw:
            kw["loss"] = LossWeights(**kw["loss"])
        return TrainConfig(**kw)

    @property
    def datasets(self) -> tuple[str, ...]:
        """The dataset folders, in the order they are trained on."""
        return (self.dataset,) if isinstance(self.dataset, str) else tuple(self.dataset)


# Datasets by folder name: keyword arguments of softfinger_env.datagen.collect.CollectConfig.
DATASETS: dict[str, dict[str, object]] = {
    # The paper's bending processes: 2,200 frames, 10 % held out (seed 0).
    "data_default": {},
    # What controllers make the finger do (`--mode loop`): steps, walks and reaches over the
    # whole command square under drawn payload, stiffness, pushes and light. 24,000 frames
    # (533 sequences): trained the same way on 8,000, the model's rollout error was 1.62 mm
    # (randomised) and 1.82 mm (nominal) against 1.20 and 1.19 mm (benchmarks/loop_dataset_size.py).
    "data_loop": {"mode": "loop", "n_samples": 24000},
    # Two more collections of the same kind on other seeds, 12,000 frames each (16 min each
    # here, the two side by side): with data_loop, the 48,000 frames loop-AP48k is trained on.
    "data_loop_s1": {"mode": "loop", "n_samples": 12000, "seed": 1},
    "data_loop_s2": {"mode": "loop", "n_samples": 12000, "seed": 2},
    # Two more on seeds 3 and 4 (13 min each here, side by side): the 72,000 frames of loop-AP72k.
    "data_loop_s3": {"mode": "loop", "n_samples": 12000, "seed": 3},
    "data_loop_s4": {"mode": "loop", "n_samples": 12000, "seed": 4},
    # Four more on seeds 5-8 (13-15 min each here, two side by side): the 48,000 frames
    # loop-AP120k-bent is fine-tuned on, alone (not pooled with loop-AP72k's 72,000).
    "data_loop_s5": {"mode": "loop", "n_samples": 12000, "seed": 5},
    "data_loop_s6": {"mode": "loop", "n_samples": 12000, "seed": 6},
    "data_loop_s7": {"mode": "loop", "n_samples": 12000, "seed": 7},
    "data_loop_s8": {"mode": "loop", "n_samples": 12000, "seed": 8},
    # The paper's bending processes with the light drawn around each level in turn, through
    # the realistic endoscope camera ("camera" picks the FingerConfig's sensor; the rest is
    # CollectConfig): the report's every-level training set at the paper's size.
    "data_every_level_realistic": {"n_samples": 2200, "seed": 1, "lighting": "every_level", "camera": "realistic"},
}

RECIPES: dict[str, Recipe] = {
    "default-A": Recipe("data_default", {"method": "A"}),  # 100 epochs (TrainConfig's default for A)
    "default-B": Recipe("data_default", {"method": "B"}),  # 200 epochs (TrainConfig's default for B)
    # The environments' default perception before 0.12.0: method A (the raw view keeps the shading that
    # the boundary image drops, and it needs no preprocessing at the CNN view's size), with
    # the light varied per training frame and the uncertainty head. 40 epochs (~47 min on
    # 2 cores): the same 860k samples seen as 120 epochs of the 8,000-frame dataset.
    "loop-A": Recipe("data_loop", {"method": "A", "epochs": 40, "uncertainty": True, "augment": True}),
    # loop-A's data and light with a deeper network (a sixth stride-2 convolution, wider
    # late layers: 1.44 M weights against 0.81 M, 1.45x the time per epoch) and Eq. 5's lambda
    # at 0.1 (the report: marker error 0.10 mm at 0.1 against 0.14 at 1 on paper frames).
    # 30 epochs, 51 min on 2 cores. Environment rollouts (eval-perception --rollouts,
    # 2,440 frames): 0.90 mm randomised against loop-A's 1.20, 1.09 mm nominal against 1.19.
    "loop-A2": Recipe("data_loop", {"method": "A", "epochs": 30, "uncertainty": True, "augment": True,
                                    "net": {"channels": [16, 32, 64, 128, 160, 256], "hidden": 384},
                                    "loss": {"lam": 0.1}}),
    # loop-A that also reads the measured chamber pressures (NetConfig.pressure_input): the
    # blue section hides the tip at large bends, and what the chambers push tells how the
    # hidden part bends. Fine-tuned from the shipped loop-A (its fusion layer starts by
    # ignoring the pressures), 15 epochs at a third of the paper's rate.
    "loop-AP": Recipe("data_loop", {"method": "A", "epochs": 15, "uncertainty": True, "augment": True,
                                    "learning_rate": 0.001, "init_from": "loop-A",
                                    "net": {"pressure_input": True}}),
    # loop-AP on twice the frames: data_loop and two more collections of the kind (loop-AP
    # read its training frames at 0.81 mm against 1.02-1.12 mm on others, and the error fell
    # with dataset size: benchmarks/held_out_split.py, loop_dataset_size.py). Fine-tuned
    # from the shipped loop-AP, 10 epochs of the 43,056 training frames (37 min here, after
    # 8 min of preprocessing on one thread). Rollouts (eval-perception --rollouts, 2,440 frames): 0.83 mm nominal
    # against loop-AP's 0.92, 0.89 mm randomised against 0.94. The default in 0.13.0-0.14.0.
    "loop-AP48k": Recipe(("data_loop", "data_loop_s1", "data_loop_s2"),
                         {"method": "A", "epochs": 10, "uncertainty": True, "augment": True,
                          "learning_rate": 0.001, "init_from": "loop-AP", "net": {"pressure_input": True}}),
    # loop-AP48k on half as many frames again: data_loop and four more collections (its
    # training loss fell on while the held-out loss flattened: more frames, not more
    # epochs). Fine-tuned from the shipped loop-AP48k, 8 epochs of the 64,543 training
    # frames (6 min an epoch here after 8 min of preprocessing; 62 min in all, the first
    # epoch sharing the 2 cores). Rollouts, mirror-averaged: 0.56 / 0.59 mm nominal /
    # randomised against loop-AP48k's 0.59 / 0.64. The environments' default since 0.15.0.
    "loop-AP72k": Recipe(("data_loop", "data_loop_s1", "data_loop_s2", "data_loop_s3", "data_loop_s4"),
                         {"method": "A", "epochs": 8, "uncertainty": True, "augment": True,
                          "learning_rate": 0.001, "init_from": "loop-AP48k", "net": {"pressure_input": True}}),
    # loop-AP72k fine-tuned on four more loop collections alone, the frames whose tip lies
    # at least 55 mm off the axis (where the camera loses sight of the tip section) drawn
    # twice as often (bent_weight 2): 8 epochs of the 43,019 training frames, 31 min here
    # after 5.5 min of preprocessing. Rollouts, mirror-averaged: 0.54 / 0.59 mm nominal /
    # randomised against loop-AP72k's 0.56 / 0.59 (tip p95 2.28 / 3.40 against 2.50 / 3.27
    # mm); the closed loop on the 20 % softer finger 94.0 % against 90.0 % over 200 seeds
    # (benchmarks/results/perception_0.23). The environments' default since 0.23.0.
    "loop-AP120k-bent": Recipe(("data_loop_s5", "data_loop_s6", "data_loop_s7", "data_loop_s8"),
                               {"method": "A", "epochs": 8, "uncertainty": True, "augment": True,
                                "learning_rate": 0.001, "init_from": "loop-AP72k", "bent_weight": 2.0,
                                "net": {"pressure_input": True}}),
    # loop-AP120k-bent narrowed to 8, 16, 32, 48, 96 filters against 16, 32, 64, 64, 96
    # (each convolution keeping its filters of the largest L1 norm,
    # perception.model.prune_channels), then its recipe again: 8 epochs of the same 43,019
    # training frames, 14.8 min here after 5 min of preprocessing. 38 % of the network's
    # multiply-adds; a frame read mirror-averaged in 0.65-0.91 of the default's CNN time
    # in one session, 0.01-0.02 mm more mean error (benchmarks/results/perception_0.25).
    "loop-AP120k-slim": Recipe(("data_loop_s5", "data_loop_s6", "data_loop_s7", "data_loop_s8"),
                               {"method": "A", "epochs": 8, "uncertainty": True, "augment": True,
                                "learning_rate": 0.001, "init_from": "loop-AP120k-bent", "prune": True,
                                "bent_weight": 2.0,
                                "net": {"pressure_input": True, "channels": [8, 16, 32, 48, 96]}}),
    # Holds in every light with a real endoscope's camera (benchmarks/every_level.py, 23 min
    # here: 0.18-0.27 mm mean and 100 % direction accuracy in each of the four levels).
    "every-level-A": Recipe("data_every_level_realistic", {"method": "A", "augment": True, "num_threads": 1}),
}


def dataset_configs(name: str) -> tuple[object, object]:
    """(CollectConfig, FingerConfig) of a recipe dataset."""
    from softfinger_env import FingerConfig
    from softfinger_env.datagen.collect import CollectConfig
    from softfinger_env.sim.config import SensorConfig

    spec = dict(DATASETS[name])
    camera = spec.pop("camera", "ideal")
    sensor = SensorConfig.realistic() if camera == "realistic" else SensorConfig()
    return CollectConfig(**spec), FingerConfig().replace(embedded_camera={"sensor": sensor})  # type: ignore[arg-type]


# Shipped agents (agents/policies/<name with _>.zip + .json): `softfinger train-agent --recipe NAME --out DIR`
# retrains one; keyword arguments of agents.training.train_agent.
AGENT_RECIPES: dict[str, dict[str, object]] = {
    # SAC on the perceived observation (loop-A), nominal finger, the sac.yml entry (gamma 0.9,
    # 256 x 256), 60,000 steps. Trained with domain randomisation instead, SAC had not
    # learnt to reach in 30 min (benchmarks/results/agent_choices.png): see the README.
    # Its perception is loop-A, the environments' default when it was trained.
    "sac-reach-perception": {"algo": "sac", "env_id": "SoftFingerReach-v0", "obs_mode": "perception",
                             "env_kwargs": {"randomize": False, "perception_model": "loop-A",
                                            "perception_mirror_average": False},  # as shipped (before 0.14.0's default)
                             "n_timesteps": 60_000, "seed": 0,
                             "eval_freq": 5000, "eval_episodes": 20},
    # SAC trained under randomised payload (0-50 g) and stiffness (0.7-1.3), 30 % of
    # episodes on the nominal finger (without them SAC failed the nominal finger: 43 %),
    # with the marker error's integral and the markers' velocity in its observation
    # (a memoryless policy as a PI controller), 128 x 128 units and batches of 128 (2.5x
    # faster gradient steps than the sac.yml entry's 256: 50,367 steps in 30 min here
    # against 35,447). Made with --n-timesteps 55000 --max-minutes 30, which stopped it at
    # 50,367 steps: stop_at_steps stops the recipe there, as the budget stopped the run
    # (the mechanism gives identical weights on a small run, tests/test_agents.py; this
    # 30-min recipe was not rerun). Measured on the benchmark's
    # 100 seeds: 88 % nominal (median 0.79 mm), 85 % on payload and stiffness
    # (benchmarks/results/agents_0.17/); issue 9's 95 % / 90 % are not met.
    "sac-reach-randomized": {"algo": "sac", "env_id": "SoftFingerReach-v0", "obs_mode": "perception",
                             "env_kwargs": {"randomize": {"push_probability": 0.0, "lighting_levels": None,
                                                          "nominal_probability": 0.3},
                                            "perception_model": "loop-AP72k", "perception_mirror_average": True},
                             "overrides": {"env_wrapper": ["agents.wrappers.ErrorIntegral", "agents.wrappers.MarkerVelocity"],
                                           "policy_kwargs": "dict(net_arch=[128, 128])", "batch_size": 128},
                             "n_timesteps": 55_000, "stop_at_steps": 50_367, "seed": 0,
                             "eval_freq": 5000, "eval_episodes": 20},
    # sac-reach-randomized's configuration with the action as the net command (x, y)
    # (agents.wrappers.NetCommand: one chamber per axis, as the targets are made; in the
    # simulated finger opposing chambers bend it exactly by their difference, so four
    # commands carry a null space the policy explored for nothing) and Adam's foreach
    # implementation (gradient steps 14.7 against 17.2-20.4 ms on one core here). Made with
    # --n-timesteps 100000 --max-minutes 30, which stopped it at 45,180 steps beside the
    # same run on seed 1. Measured on the benchmark's 100 seeds: 92 % nominal (median
    # 0.86 mm), 90 % on payload and stiffness (0.54 mm); seed 1: 96 % / 85 %
    # (benchmarks/results/agents_0.18/).
    "sac-reach-net-command": {"algo": "sac", "env_id": "SoftFingerReach-v0", "obs_mode": "perception",
                              "env_kwargs": {"randomize": {"push_probability": 0.0, "lighting_levels": None,
                                                           "nominal_probability": 0.3},
                                             "perception_model": "loop-AP72k", "perception_mirror_average": True},
                              "overrides": {"env_wrapper": ["agents.wrappers.NetCommand", "agents.wrappers.ErrorIntegral",
                                                            "agents.wrappers.MarkerVelocity"],
                                            "policy_kwargs": "dict(net_arch=[128, 128], optimizer_kwargs=dict(foreach=True))",
                                            "batch_size": 128},
                              "n_timesteps": 100_000, "stop_at_steps": 45_180, "seed": 0,
                              "eval_freq": 5000, "eval_episodes": 20},
}
# sac-reach-net-command's configuration with agents.wrappers.PrecisionReward (weight 2,
# scale 2 mm: 2 * exp(-error / 2 mm) added to the reward, steep near the target, where
# 7 of sac-reach-net-command's 8 nominal misses stopped 2.4-5.0 mm short). Made with
# --n-timesteps 100000 --max-minutes 30, which stopped it at 43,935 steps beside a
# second run. Measured on the benchmark's 100 seeds: 97 % nominal (median 0.61 mm),
# 97 % on payload and stiffness (0.44 mm); chosen among four such runs there, so also
# measured on 200 fresh seeds (from 300000, 400000, 500000): 93.5 % and 96.0 %
# (benchmarks/results/agents_0.19/); issue 9's 95 % nominal is not shown.
AGENT_RECIPES["sac-reach-precision"] = {
    **AGENT_RECIPES["sac-reach-net-command"],
    "overrides": {**AGENT_RECIPES["sac-reach-net-command"]["overrides"],  # type: ignore[dict-item]
                  "env_wrapper": ["agents.wrappers.NetCommand",
                                  {"agents.wrappers.PrecisionReward": {"weight": 2.0, "scale_mm": 2.0}},
                                  "agents.wrappers.ErrorIntegral", "agents.wrappers.MarkerVelocity"]},
    "stop_at_steps": 43_935,
}
# sac-reach-precision's configuration with half of the episodes on the nominal finger
# (randomize.nominal_probability 0.5, not 0.3): the precision-term runs' nominal misses
# (analysed for the weight-1 run) were the policy's precision at middle bends, not the
# sensor's. Made with --n-timesteps 100000 --max-minutes 30, which stopped it at 75,621
# steps beside a second run (this machine made 10,000 steps in about 215 s that day
# against 342-409 s for the earlier runs).
# Chosen on the benchmark's 100 seeds (100 % nominal, median 0.44 mm; 93 % on payload
# and stiffness) against a target_entropy -4 run (97 / 91 %), then measured on 400
# fresh seeds: 99.2 % nominal, 94.0 % on payload and stiffness (sac-reach-precision on
# the same: 94.5 / 97.0 %), benchmarks/results/agents_0.20/. Measured after the choice:
# the 30 % share trained to the same 75,621 steps is as good nominally (one seed each),
# so the extra steps, not the share, account for the gain as far as these runs tell.
AGENT_RECIPES["sac-reach-half-nominal"] = {
    **AGENT_RECIPES["sac-reach-precision"],
    "env_kwargs": {**AGENT_RECIPES["sac-reach-precision"]["env_kwargs"],  # type: ignore[dict-item]
                   "randomize": {**AGENT_RECIPES["sac-reach-precision"]["env_kwargs"]["randomize"],  # type: ignore[index]
                                 "nominal_probability": 0.5}},
    "stop_at_steps": 75_621,
}


def reproduce(out: str | os.PathLike[str], names: Sequence[str] | None = None,
              say: Callable[[str], None] = print) -> dict[str, Path]:
    """Collect and train the shipped models `names` (default: all) under `out`;
    returns name -> the run folder (load it with `BendingPerception.load(folder)`)."""
    from perception.train import train
    from softfinger_env.datagen.collect import collect

    names = list(RECIPES) if names is None else list(names)
    unknown = [n for n in names if n not in RECIPES]
    if unknown or not names:
        raise ValueError(f"models must be among {list(RECIPES)}, got {names!r}")
    root = Path(out)
    data: dict[str, Path] = {}
    runs: dict[str, Path] = {}
    for name in names:
        recipe = RECIPES[name]
        for ds_name in recipe.datasets:
            if ds_name not in data:
                collect_cfg, finger = dataset_configs(ds_name)
                data[ds_name] = collect(root / ds_name, collect_cfg, finger)  # type: ignore[arg-type]
        model = train([data[d] for d in recipe.datasets], root / name, recipe.train_config())
        runs[name] = model.parent
        say(f"{name}: {model}  (load with BendingPerception.load({str(model.parent)!r}))")
    return runs
