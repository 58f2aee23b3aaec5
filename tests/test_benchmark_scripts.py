"""Benchmark scripts' own computations, checked on inputs whose answer is known."""

from __future__ import annotations

import importlib
from pathlib import Path

import numpy as np
import pytest

ROOT = Path(__file__).resolve().parents[1]


def test_loop_fit_splits_the_error_by_whether_the_tip_section_is_in_sight(monkeypatch):
    """benchmarks/loop_fit.py's split: frames whose CNN view shows >= 20 yellow pixels
    (the paper's colour rule) against the others, with each group's share of the error."""
    monkeypatch.syspath_prepend(str(ROOT / "benchmarks"))
    loop_fit = importlib.import_module("loop_fit")
    views = np.zeros((3, 115, 224, 3), np.uint8)
    views[...] = (150, 20, 20)  # red chamber wall everywhere
    views[0, 50:60, 100:110] = (220, 200, 20)  # 100 yellow pixels: in sight
    views[1, 50:54, 100:105] = (220, 200, 20)  # 20: just in sight
    views[2, 50:53, 100:106] = (220, 200, 20)  # 18: out of sight
    true = np.zeros((3, 3, 3))
    pred = true.copy()
    pred[0, :, 0] = 1.0  # 1 mm off at each marker
    pred[1, :, 0] = 1.0
    pred[2, :, 0] = 4.0  # 4 mm
    unc = np.array([[0.5, 0.5, 1.0], [0.5, 0.5, 3.0], [1.0, 2.0, 8.0]])
    out = loop_fit.by_tip_sight(pred, true, views, unc)
    seen, hidden = out["tip section in sight"], out["tip section out of sight"]
    assert (seen["frames"], hidden["frames"]) == (2, 1)
    assert seen["share_of_error"] == round(2 / 6, 3) and hidden["share_of_error"] == round(4 / 6, 3)
    assert seen["mean_mm"] == 1.0 and hidden["mean_mm"] == 4.0
    assert seen["predicted_error_per_marker_mm"] == [0.5, 0.5, 2.0] and hidden["predicted_error_per_marker_mm"] == [1.0, 2.0, 8.0]
    assert "predicted_error_per_marker_mm" not in loop_fit.by_tip_sight(pred, true, views)["tip section in sight"]


def test_loop_fit_mirrors_the_pressures_with_the_frame_for_a_model_that_reads_them(monkeypatch):
    """A mirrored frame is the mirrored finger, so a pressure-reading model must get the
    mirrored pressures with it: a model that reads only the pressures then gives the same
    pose for a frame and each of its mirror images, mapped back."""
    monkeypatch.syspath_prepend(str(ROOT / "benchmarks"))
    loop_fit = importlib.import_module("loop_fit")

    class ReadsOnlyPressures:
        reads_pressure, has_uncertainty = True, True

        def preprocess(self, images):
            return images

        def forward_full(self, x, pressure_kpa, mirror_average=False):
            up, down, left, right = np.asarray(pressure_kpa, dtype=np.float64).T
            markers = np.stack([right - left, down - up, np.full_like(up, 50.0)], axis=1)[:, None, :].repeat(3, 1)
            n = len(markers)
            return np.full((n, 4), 0.25), markers, np.ones((n, 3)), np.zeros(n)

    images = np.zeros((2, 115, 224, 3), np.uint8)
    pressure = np.array([[10.0, 0.0, 0.0, 60.0], [0.0, 30.0, 20.0, 0.0]])
    out = loop_fit.mirrored(ReadsOnlyPressures(), images, pressure)
    expected = np.array([[60.0, -10.0, 50.0], [-20.0, 30.0, 50.0]])[:, None, :].repeat(3, 1)
    for name in ("as is", "left-right", "up-down", "both", "mean of the four"):
        np.testing.assert_allclose(out[name], expected, err_msg=name)
    markers, unc = loop_fit._forward(ReadsOnlyPressures(), images, pressure)
    np.testing.assert_allclose(markers, expected)
    np.testing.assert_allclose(unc, np.ones((2, 3)))


def test_perception_levers_tip_prior_mirrors_poses_and_learns_a_known_shape(monkeypatch):
    """benchmarks/perception_levers.py: a mirrored pose has its x (left-right) or y
    (up-down) negated and the matching chambers swapped (up, down, left, right), and the
    tip prior fitted on straight fingers (tip = 100 mm along the line through the first
    two markers) predicts the tip of new ones from their first two markers."""
    monkeypatch.syspath_prepend(str(ROOT / "benchmarks"))
    levers = importlib.import_module("perception_levers")
    markers = np.array([[[1.0, 2.0, 40.0], [2.0, 4.0, 70.0], [3.0, 6.0, 99.0]]])
    pressure = np.array([[10.0, 20.0, 30.0, 40.0]])
    m, p = levers._mirror(markers, pressure, True, False)
    assert np.array_equal(m[0, :, 0], [-1.0, -2.0, -3.0]) and np.array_equal(m[0, :, 1:], markers[0, :, 1:])
    assert np.array_equal(p, [[10.0, 20.0, 40.0, 30.0]])
    m, p = levers._mirror(markers, pressure, False, True)
    assert np.array_equal(m[0, :, 1], [-2.0, -4.0, -6.0]) and np.array_equal(p, [[20.0, 10.0, 30.0, 40.0]])
    rng = np.random.default_rng(0)

    def straight(n):
        d = rng.normal(size=(n, 3)) * [0.3, 0.3, 0.0] + [0.0, 0.0, 1.0]
        d /= np.linalg.norm(d, axis=1, keepdims=True)
        return d[:, None, :] * np.array([40.0, 70.0, 100.0])[None, :, None], rng.uniform(0, 100, (n, 4))

    prior = levers.TipPrior(*straight(4000), use_pressure=False, steps=1500)
    test, p_test = straight(200)
    err = np.linalg.norm(prior(test[:, :2], p_test) - test[:, 2], axis=-1)
    assert err.mean() < 0.5, err.mean()  # against about 10 mm for the tip 30 mm past m2 along the axis
    assert np.linalg.norm(test[:, 1] + [0.0, 0.0, 30.0] - test[:, 2], axis=-1).mean() > 2 * err.mean()


def test_label_noise_bands_frames_by_the_net_command_and_counts_label_errors(monkeypatch):
    """benchmarks/label_noise.py on markers whose label errors are known: a frame at the
    edge of the pressure square with a 2 mm error at its tip, one with a swapped pair, one
    the label images could not label."""
    monkeypatch.syspath_prepend(str(ROOT / "benchmarks"))
    label_noise = importlib.import_module("label_noise")
    n = 5
    gt = np.arange(n * 9, dtype=float).reshape(n, 3, 3)
    lab = gt.copy()
    lab[1, 2, 0] += 2.0  # tip 2 mm off
    lab[2, [0, 2]] = gt[2, [2, 0]]  # first and tip markers swapped
    lab[3] = np.nan  # unlabelled
    p = np.zeros((n, 4))
    p[1] = (0.0, 0.0, 0.0, 100.0)  # right chamber full: net pressure (1, 0), the outer band
    p[2] = (60.0, 0.0, 0.0, 0.0)  # (0, -0.6)
    p[4] = (0.0, 90.0, 10.0, 0.0)  # (-0.1, 0.9): the outer band
    out = label_noise.label_error_stats(gt, lab, p / 100.0)  # kPa of a 100 kPa finger as shares
    swap = float(np.linalg.norm(gt[2, 2] - gt[2, 0]))
    assert out["frames"] == 5 and out["unlabelled_frames"] == 1 and out["all"]["frames"] == 4
    assert out["all"]["max_mm"] == [round(swap, 2), 0.0, round(swap, 2)]
    assert out["all"]["share_any_marker_above_1_mm"] == 0.5 and out["all"]["share_any_marker_above_5_mm"] == 0.25
    bands = out["by_net_pressure_max_abs"]
    assert [b["frames"] for b in bands.values()] == [1, 1, 0, 2] and bands["0.75-0.875"] == {"frames": 0}
    assert bands["0.875-1.0"]["mean_mm"] == [0.0, 0.0, 1.0] and bands["0.875-1.0"]["share_any_marker_above_1_mm"] == 0.5


def test_tip_visibility_splits_tip_errors_by_sight_and_swaps_in_in_sight_errors(monkeypatch):
    """benchmarks/tip_visibility.py's split of tip errors on known errors: three frames in
    sight at 1, 2 and 3 mm and two hidden at 10 and 20 mm; the hidden frames given in-sight
    errors leave the p95 inside the in-sight errors' range."""
    monkeypatch.syspath_prepend(str(ROOT / "benchmarks"))
    tv = importlib.import_module("tip_visibility")
    err = np.array([1.0, 10.0, 2.0, 20.0, 3.0])
    seen = np.array([True, False, True, False, True])
    out = tv.split_by_sight(err, seen)
    assert out["in_sight"] == {"frames": 3, "tip_mean_mm": 2.0, "tip_p95_mm": 2.9}
    assert out["hidden"] == {"frames": 2, "tip_mean_mm": 15.0, "tip_p95_mm": 19.5}
    assert out["all"]["frames"] == 5 and out["all"]["tip_p95_mm"] == 18.0 and out["share_hidden"] == 0.4
    assert 1.0 <= out["tip_p95_mm_if_hidden_read_as_in_sight"] <= 3.0
    assert out == tv.split_by_sight(err, seen)  # seeded
    assert tv.split_by_sight(err, np.ones(5, bool))["hidden"] == {"frames": 0}
    tips = np.array([[10.0, 0, 99], [0, 50, 80], [60, 0, 70], [40, 40, 70]])  # 10, 50, 60, 56.6 mm off the axis
    assert tv.bend_shares(tips) == {"0-40": 0.25, "40-55": 0.25, "55-65": 0.5, "65-70": 0.0, "70-100": 0.0}
    with pytest.raises(ValueError, match="no frames"):
        tv.bend_shares(np.zeros((0, 3)))


def test_label_noise_refuses_by_name_a_dataset_without_truth_pressures_or_max_pressure(monkeypatch):
    import types

    monkeypatch.syspath_prepend(str(ROOT / "benchmarks"))
    label_noise = importlib.import_module("label_noise")

    def fake(truth=True, pressures=True, max_kpa=True):
        chambers = {"max_pressure_kpa": 100.0} if max_kpa else {}
        return types.SimpleNamespace(markers_gt_mm=np.zeros((2, 3, 3)) if truth else np.full((2, 3, 3), np.nan),
                                     markers_label_mm=np.zeros((2, 3, 3)),
                                     pressure_kpa=np.zeros((2, 4)) if pressures else np.full((2, 4), np.nan),
                                     info={"finger_config": {"chambers": chambers}})

    monkeypatch.setattr(label_noise, "load_dataset", lambda f: fake())
    assert label_noise.label_noise(["sim"])["frames"] == 2  # a complete one is measured
    for missing in ({"truth": False}, {"pressures": False}, {"max_kpa": False}):
        monkeypatch.setattr(label_noise, "load_dataset", lambda f, m=missing: fake(**m))
        with pytest.raises(ValueError, match="recorded: label_noise.py needs a simulated collection"):
            label_noise.label_noise(["recorded"])
