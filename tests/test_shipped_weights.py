"""The shipped weights, on freshly simulated frames: they must not go stale when the model changes.

Retrain them with `softfinger reproduce-weights` (see README) if this fails after an
intended change to the simulated finger."""

from __future__ import annotations

import numpy as np
import pytest

from agents.perception_eval import evaluate, simulate_test_frames
from perception.inference import BendingPerception

# (direction accuracy >=, mean marker error <=, 95th percentile <=), mm.
# A meets the targets of the perception issue (99.5 %, 0.3 mm, 1 mm). B meets the
# accuracy and 95th-percentile targets but not the mean: 0.31 mm on 600 fresh frames
# (benchmarks/eval_perception.py); its bound here is that measurement with a margin,
# so that B going stale still fails.
TARGETS = {"default-A": (0.995, 0.3, 1.0), "default-B": (0.995, 0.36, 1.0)}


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


def test_method_b_holds_when_the_light_changes_and_method_a_does_not():
    # The paper's finding (§4.3, Fig. 10): B reads channel relations, A raw pixel values.
    frames = simulate_test_frames(80, seed=21_000, lighting="bright")
    a = evaluate(BendingPerception.load("default-A"), frames=frames)["marker_error_mean_mm"]
    b = evaluate(BendingPerception.load("default-B"), frames=frames)["marker_error_mean_mm"]
    assert b < 1.0 and a > 3 * b, (a, b)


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
