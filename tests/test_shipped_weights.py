"""The shipped weights, on freshly simulated frames: they must not go stale when the model changes.

Retrain them with `softfinger reproduce-weights` (see README) if this fails after an
intended change to the simulated finger."""

from __future__ import annotations

import numpy as np
import pytest

from agents.perception_eval import evaluate, simulate_test_frames
from perception.inference import BendingPerception

pytestmark = pytest.mark.slow  # simulates hundreds of frames; excluded from mutation runs

# (direction accuracy >=, mean marker error <=, 95th percentile <=), mm, on the 300
# frames below. Measured on them: A 100 %, 0.157 / 0.407 mm; B 100 %, 0.328 / 0.991 mm.
# Bounds are those figures plus about 25 % (a fresh frame set moves the mean by ~10 %:
# 0.18 / 0.31 mm on benchmarks/eval_perception.py's 600 frames), so a model that goes
# stale fails while a re-render on another CPU does not.
TARGETS = {"default-A": (0.995, 0.20, 0.52), "default-B": (0.995, 0.41, 1.25)}
# Mean marker error bounds (mm) of each method on 80 frames per level, trained in
# common light. Measured: B 0.356 / 0.218 / 0.222 mm; A 33.5 / 7.9 / 21.5 mm.
LIGHTING_B_MAX_MM = {"dark": 0.45, "a_bit_dark": 0.28, "bright": 0.28}
LIGHTING_A_MIN_MM = {"dark": 20.0, "a_bit_dark": 5.0, "bright": 12.0}


@pytest.fixture(scope="module")
def fresh_frames():
    # New seeds: the shipped weights were trained on seed 0.
    return simulate_test_frames(300, seed=20_000, lighting="common")


@pytest.mark.parametrize("name", sorted(TARGETS))
def test_shipped_weights_meet_their_accuracy_on_fresh_frames(name, fresh_frames):
    acc, mean_mm, p95_mm = TARGETS[name]
    result = evaluate(BendingPerception.load(name), frames=fresh_frames)
    assert result["n_with_direction"] > 150
    assert result["direction_accuracy"] >= acc, result
    assert result["marker_error_mean_mm"] <= mean_mm, result
    assert result["marker_error_p95_mm"] <= p95_mm, result


@pytest.mark.parametrize("level", sorted(LIGHTING_B_MAX_MM))
def test_method_b_holds_when_the_light_changes_and_method_a_does_not(level):
    # The paper's finding (§4.3, Fig. 10): B reads channel relations, A raw pixel values.
    frames = simulate_test_frames(80, seed=21_000, lighting=level)
    a = evaluate(BendingPerception.load("default-A"), frames=frames)
    b = evaluate(BendingPerception.load("default-B"), frames=frames)
    assert b["marker_error_mean_mm"] <= LIGHTING_B_MAX_MM[level], b
    assert b["direction_accuracy"] >= 0.995, b
    assert a["marker_error_mean_mm"] >= LIGHTING_A_MIN_MM[level], a


def test_shipped_weights_carry_their_provenance():
    for name in ("default-A", "default-B"):
        meta = BendingPerception.load(name).metadata
        assert meta["dataset_collect_config"]["n_samples"] == 2200 and meta["dataset_sha256"]
        assert meta["train_config"]["learning_rate"] == 0.003 and meta["train_config"]["method"] == name[-1]


def test_shipped_predictions_follow_the_frame_convention(fresh_frames):
    images, directions, markers = fresh_frames
    out = BendingPerception.load("default-B").predict(images[:40])
    tip_err = np.linalg.norm(out.markers_mm[:, 2] - markers[:40, 2], axis=1)
    assert np.median(tip_err) < 1.0


@pytest.mark.parametrize("level", ["dark", "bright"])
def test_every_level_a_holds_in_the_light_extremes_with_the_realistic_camera(level):
    # benchmarks/every_level.py measured 0.27 mm (dark) and 0.18 mm (bright) on 220 fresh
    # frames per level; 60 other fresh frames here, bound at about twice that.
    from agents.report import _finger, metrics
    from softfinger_env.datagen.collect import CollectConfig, simulate

    samples = list(simulate(CollectConfig(n_samples=60, seed=30_000, lighting=level, test_fraction=0.0), _finger("realistic")))
    model = BendingPerception.load("every-level-A")
    probs, markers = model.forward(model.preprocess(np.stack([s.image for s in samples])))
    truth = np.array([[[s.row[f"gt_m{k}{a}"] for a in "xyz"] for k in (1, 2, 3)] for s in samples])
    m = metrics({"probs": probs, "markers": markers, "true": truth,
                 "direction": np.array([s.row["direction_index"] for s in samples])})
    assert m["marker_error_mean_mm"] <= 0.55, m["marker_error_mean_mm"]
    assert m["direction_accuracy"] >= 0.97, m["direction_accuracy"]
    # The paper-scale model trained in common light on the ideal camera does not hold there:
    baseline = BendingPerception.load("default-A")
    _, base_markers = baseline.forward(baseline.preprocess(np.stack([s.image for s in samples])))
    assert np.linalg.norm(base_markers - truth, axis=-1).mean() > 2 * m["marker_error_mean_mm"]


# Mean marker error bounds (mm) of the loop models on 244 frames of randomised environment
# rollouts (2 episodes of each rollout policy, seed 30000, every 4th step). Measured:
# loop-A 1.14 mm, loop-A2 1.04 mm, loop-AP 0.79 mm, loop-AP48k 0.72 mm, loop-AP72k 0.70 mm
# (read once); bounds about 25 % above, as for the paper models, except where a model must
# stay better than the one it replaced as the default: loop-AP's is below loop-A's
# measured 1.14, loop-AP48k's below loop-AP's 0.79 (8 % above its own: the frames and the
# forward are deterministic), loop-AP72k's below loop-AP48k's 0.72. loop-AP120k-bent
# (0.76 mm) replaced loop-AP72k for the nominal rollouts and the closed loop on the softer
# finger (README), not for these frames, where it reads worse once: its bound is 5 % above
# its own. loop-AP120k-slim (0.748 mm) is an opt-in model of 38 % of the network's
# multiply-adds (README): its bound is 5 % above its own.
LOOP_TARGETS_MM = {"loop-A": 1.45, "loop-A2": 1.30, "loop-AP": 1.00, "loop-AP48k": 0.78, "loop-AP72k": 0.715,
                   "loop-AP120k-bent": 0.80, "loop-AP120k-slim": 0.785}


@pytest.fixture(scope="module")
def randomised_rollouts():
    from agents.perception_eval import rollout_frames

    return rollout_frames(2, seed=30_000, randomize=True, frame_stride=4)


@pytest.mark.parametrize("name", sorted(LOOP_TARGETS_MM))
def test_the_loop_models_meet_their_error_on_the_environments_randomised_rollouts(name, randomised_rollouts):
    from agents.perception_eval import evaluate_rollouts

    overall = evaluate_rollouts(BendingPerception.load(name), randomised_rollouts)["overall"]
    assert overall["n"] == 244 and overall["mean_mm"] <= LOOP_TARGETS_MM[name], overall
