"""Training options past the paper: mirrored frames, fine-tuning, the network's width
(TrainConfig.mirror, init_from, NetConfig)."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from perception.directions import DIRECTIONS
from perception.preprocess import CropScale
from perception.train import TrainConfig, mirror_batch, train

from .conftest import settle
from .test_datasets import small_dataset  # noqa: F401  (module fixture)


def _view(sim, pressure):
    settle(sim, pressure)
    return sim.render_embedded(), sim.markers_mm().copy(), DIRECTIONS.index(sim.direction())


@pytest.mark.parametrize("pressure", [[0, 0, 70, 0], [25, 0, 0, 80], [0, 60, 30, 0]])
def test_the_finger_is_mirror_symmetric_so_a_mirrored_frame_is_the_mirrored_pose(sim, pressure):
    up, down, left, right = pressure
    frame, markers, direction = _view(sim, pressure)
    h_frame, h_markers, h_dir = _view(sim, [up, down, right, left])  # left and right chambers swapped
    v_frame, v_markers, v_dir = _view(sim, [down, up, left, right])  # up and down swapped
    # The renders themselves: the swapped pressures give the flipped image (grey levels, 0-255).
    assert np.abs(frame[:, ::-1].astype(float) - h_frame).mean() < 0.1
    assert np.abs(frame[::-1].astype(float) - v_frame).mean() < 0.1
    assert np.abs(frame.astype(float) - h_frame).mean() > 3  # not trivially equal
    # mirror_batch on the CNN view gives the swapped pose's view, markers and direction.
    crop = CropScale()
    x = np.stack([crop(frame)] * 2)
    mx, mm, md = mirror_batch(x, np.stack([markers] * 2), np.array([direction] * 2), [True, False], [False, True])
    np.testing.assert_allclose(mm[0], h_markers, atol=1e-6)
    np.testing.assert_allclose(mm[1], v_markers, atol=1e-6)
    assert (md[0], md[1]) == (h_dir, v_dir)
    assert np.abs(mx[0].astype(float) - crop(h_frame)).mean() < 0.2
    # Up-down, the centred 329 of 480 rows sit one row off centre: within a grey level on average.
    assert np.abs(mx[1].astype(float) - crop(v_frame)).mean() < 1.0


def test_mirror_batch_flips_only_the_flagged_frames_of_both_methods_compact_forms():
    rng = np.random.default_rng(0)
    a = rng.integers(0, 255, (3, 4, 5, 3), dtype=np.uint8)  # method A: (N, H, W, 3)
    b = rng.integers(0, 2, (3, 4, 5), dtype=np.uint8)  # method B: (N, H, W)
    mk = rng.normal(size=(3, 3, 3))
    d = np.array([2, 0, -1])
    fh, fv = np.array([True, False, True]), np.array([False, True, True])
    for x in (a, b):
        mx, mm, md = mirror_batch(x, mk, d, fh, fv)
        assert np.array_equal(mx[0], x[0][:, ::-1]) and np.array_equal(mx[1], x[1][::-1])
        assert np.array_equal(mx[2], x[2][::-1, ::-1])
    np.testing.assert_array_equal(mm[:, :, 2], mk[:, :, 2])
    np.testing.assert_array_equal(mm[:, :, 0], mk[:, :, 0] * np.array([[-1], [1], [-1]]))
    np.testing.assert_array_equal(mm[:, :, 1], mk[:, :, 1] * np.array([[1], [-1], [-1]]))
    assert md.tolist() == [3, 1, -1]  # left -> right, up -> down, straight stays
    assert d.tolist() == [2, 0, -1] and not np.shares_memory(mx, a)  # the inputs are left as they were
    with pytest.raises(ValueError, match="one of each per frame"):
        mirror_batch(a, mk, d, [True], [False])


def test_training_with_mirrors_is_seeded_and_learns_other_weights(tmp_path, small_dataset):  # noqa: F811
    cfg = TrainConfig(method="B", epochs=1, batch_size=8, num_threads=1, mirror=True)
    one = torch.load(train(small_dataset, tmp_path / "one", cfg, progress=False), weights_only=True)
    two = torch.load(train(small_dataset, tmp_path / "two", cfg, progress=False), weights_only=True)
    plain = torch.load(train(small_dataset, tmp_path / "plain", TrainConfig(method="B", epochs=1, batch_size=8,
                                                                          num_threads=1), progress=False), weights_only=True)
    for k in one:
        torch.testing.assert_close(one[k], two[k])
    assert not torch.equal(one["marker_head.weight"], plain["marker_head.weight"])


def test_fine_tuning_starts_from_the_given_weights_and_refuses_another_network(tmp_path, small_dataset):  # noqa: F811
    import json

    base = train(small_dataset, tmp_path / "base", TrainConfig(method="B", epochs=1, batch_size=8, num_threads=1),
                 progress=False)
    # A step far too small to move anything: the fine-tuned weights are the ones it started from.
    cfg = TrainConfig(method="B", epochs=1, batch_size=8, num_threads=1, learning_rate=1e-12, weight_decay=0.0,
                      init_from=str(base))
    tuned = train(small_dataset, tmp_path / "tuned", cfg, progress=False)
    a, b = torch.load(base, weights_only=True), torch.load(tuned, weights_only=True)
    for k in a:
        if k not in ("feature_mean", "feature_precision", "novelty_scale", "marker_spread"):
            torch.testing.assert_close(a[k], b[k], atol=1e-6, rtol=0)
    fresh = torch.load(train(small_dataset, tmp_path / "fresh", TrainConfig(method="B", epochs=1, batch_size=8, num_threads=1,
                                                                          learning_rate=1e-12, weight_decay=0.0),
                             progress=False), weights_only=True)
    assert not torch.allclose(fresh["marker_head.weight"], b["marker_head.weight"], atol=1e-3)
    assert len(json.loads(tuned.with_suffix(".json").read_text())["init_from_sha256"]) == 64
    with pytest.raises(ValueError, match="method-B network"):
        train(small_dataset, tmp_path / "wrong", TrainConfig(method="A", epochs=1, init_from=str(base)), progress=False)
    with pytest.raises(ValueError, match="init_from must be"):
        TrainConfig(init_from="")


def test_a_network_of_another_width_trains_saves_and_loads(tmp_path, small_dataset):  # noqa: F811
    from perception.inference import BendingPerception
    from perception.model import NetConfig

    cfg = TrainConfig(method="B", epochs=1, batch_size=8, num_threads=1, net=NetConfig(channels=[8, 16, 16], hidden=32))
    model = BendingPerception.load(train(small_dataset, tmp_path / "narrow", cfg, progress=False))
    assert model.net.config.channels == (8, 16, 16) and model.net.config.hidden == 32
    assert model.net.marker_head.in_features == 32 and model.net.config.in_channels == 1
    frame = np.zeros((480, 640, 3), np.uint8)
    assert model.predict(frame).markers_mm.shape == (3, 3)
    for bad in ({"channels": ()}, {"channels": (16, -1)}, {"hidden": 0}):
        with pytest.raises(ValueError, match="channels must|hidden must"):
            NetConfig(**bad)


def test_pruning_keeps_the_filters_of_largest_norm_and_their_inputs_and_to_the_same_width_changes_nothing():
    from perception.model import BendingNet, NetConfig, prune_channels

    torch.manual_seed(0)
    net = BendingNet(NetConfig(channels=(6, 8, 10), hidden=16, uncertainty=True, pressure_input=True)).eval()
    x, p = torch.rand(3, 3, 115, 224), torch.rand(3, 4)
    with torch.no_grad():  # weights and buffers unlike their initial values, so that a copy shows
        net.fusion.weight.normal_(0, 0.1)
        net.fit_novelty(torch.rand(40, 16), torch.rand(40, 3, 3))
    same = prune_channels(net, (6, 8, 10)).eval()
    assert same.novelty_fitted
    for a, b in zip(net.forward_all(x, p), same.forward_all(x, p)):
        torch.testing.assert_close(a, b, atol=0, rtol=0)
    # Make filter 4 of the first layer and filters 1, 6 of the second the smallest.
    with torch.no_grad():
        net.trunk[0].weight[4] *= 1e-3
        net.trunk[2].weight[[1, 6]] *= 1e-3
    small = prune_channels(net, (5, 6, 10)).eval()
    assert small.config.channels == (5, 6, 10) and small.config.hidden == 16
    keep1, keep2 = [0, 1, 2, 3, 5], [0, 2, 3, 4, 5, 7]
    torch.testing.assert_close(small.trunk[0].weight, net.trunk[0].weight[keep1], atol=0, rtol=0)
    torch.testing.assert_close(small.trunk[2].weight, net.trunk[2].weight[keep2][:, keep1], atol=0, rtol=0)
    torch.testing.assert_close(small.trunk[2].bias, net.trunk[2].bias[keep2], atol=0, rtol=0)
    # The second layer's kept outputs are the original's, computed from the kept inputs alone
    # (the pruned first-layer filter's output, small but not zero, is what is left out).
    with torch.no_grad():
        h1 = net.trunk[1](net.trunk[0](x))
        h1[:, 4] = 0
        torch.testing.assert_close(small.trunk[:4](x), net.trunk[3](net.trunk[2](h1))[:, keep2], atol=1e-5, rtol=1e-5)
    # The layers after the trunk are copied; the novelty model, fitted to the wider
    # network's features, is left unfitted (NaN novelty) until training fits it again.
    for k in ("shared.1.bias", "fusion.weight", "marker_head.weight", "uncertainty_head.bias", "marker_spread"):
        torch.testing.assert_close(small.state_dict()[k], net.state_dict()[k], atol=0, rtol=0)
    assert not small.novelty_fitted and float(small.feature_precision.abs().sum()) == 0
    assert torch.isnan(small.novelty(small.features(x, p))).all()
    # Narrowing the last convolution takes the shared layer's columns of its kept filters.
    last = prune_channels(net, (6, 8, 7))
    keep3 = torch.sort(torch.topk(net.trunk[4].weight.abs().sum(dim=(1, 2, 3)), 7).indices).values
    spatial = net.shared[1].in_features // 10
    torch.testing.assert_close(last.shared[1].weight.view(16, 7, spatial), net.shared[1].weight.view(16, 10, spatial)[:, keep3],
                               atol=0, rtol=0)
    torch.testing.assert_close(last.trunk[4].weight, net.trunk[4].weight[keep3], atol=0, rtol=0)
    for bad in ((6, 8), (6, 9, 10), (0, 8, 10)):
        with pytest.raises(ValueError, match=r"expected 3 channel counts.*\(6, 8, 10\)"):
            prune_channels(net, bad)


def test_fine_tuning_with_prune_starts_from_the_pruned_network_and_needs_weights_to_prune(tmp_path, small_dataset):  # noqa: F811
    from perception.checkpoint import load_weights
    from perception.model import NetConfig, prune_channels

    base = train(small_dataset, tmp_path / "base", TrainConfig(method="B", epochs=1, batch_size=8, num_threads=1,
                                                             net=NetConfig(channels=[8, 16, 16], hidden=32)), progress=False)
    narrow = NetConfig(channels=[4, 16, 12], hidden=32)
    # A step far too small to move anything: the run's weights are the pruned network's.
    cfg = TrainConfig(method="B", epochs=1, batch_size=8, num_threads=1, learning_rate=1e-12, weight_decay=0.0,
                      init_from=str(base), prune=True, net=narrow)
    tuned, _ = load_weights(train(small_dataset, tmp_path / "tuned", cfg, progress=False))
    want = prune_channels(load_weights(base)[0], (4, 16, 12))
    assert tuned.config.channels == (4, 16, 12)
    for k, v in want.state_dict().items():
        if k not in ("feature_mean", "feature_precision", "novelty_scale", "marker_spread"):
            torch.testing.assert_close(tuned.state_dict()[k], v, atol=1e-6, rtol=0)
    with pytest.raises(ValueError, match="needs init_from"):
        TrainConfig(method="B", prune=True)
    with pytest.raises(ValueError, match=r"channels \[8, 16, 16\] are init_from .* own, so nothing would be pruned"):
        train(small_dataset, tmp_path / "same", TrainConfig(method="B", epochs=1, init_from=str(base), prune=True,
                                                          net=NetConfig(channels=[8, 16, 16], hidden=32)), progress=False)
    with pytest.raises(ValueError, match=r"prune: cannot narrow init_from .*\(8, 16, 16\)"):
        train(small_dataset, tmp_path / "wider", TrainConfig(method="B", epochs=1, init_from=str(base), prune=True,
                                                           net=NetConfig(channels=[8, 32, 16], hidden=32)), progress=False)
    # Without prune a narrower network is refused as before.
    with pytest.raises(ValueError, match="method-B network"):
        train(small_dataset, tmp_path / "refused", TrainConfig(method="B", epochs=1, init_from=str(base), net=narrow),
              progress=False)


def test_the_command_line_sets_the_network_and_lambda_and_refuses_a_negative_lambda(tmp_path, small_dataset, capsys):  # noqa: F811
    import json

    from agents.cli import main

    argv = ["train-perception", "--data", str(small_dataset), "--method", "B", "--epochs", "1", "--batch-size", "8",
            "--channels", "8", "16", "16", "--hidden", "32"]
    assert main([*argv, "--lam", "0.1", "--out", str(tmp_path / "run")]) == 0
    cfg = json.loads((tmp_path / "run" / "model.json").read_text())["train_config"]
    assert cfg["loss"]["lam"] == 0.1 and cfg["loss"]["beta"] == [3.0, 5.0, 10.0]
    assert cfg["net"]["channels"] == [8, 16, 16] and cfg["net"]["hidden"] == 32
    capsys.readouterr()
    assert main([*argv, "--lam", "-1", "--out", str(tmp_path / "bad")]) == 2
    err = capsys.readouterr().err
    assert "-1" in err and "lambda" in err and not (tmp_path / "bad" / "model.pt").exists()


def test_distilling_learns_the_teachers_mirror_averaged_markers_and_keeps_the_labels_elsewhere(tmp_path, small_dataset):  # noqa: F811
    import hashlib
    import json

    from perception.dataset import load_dataset
    from perception.inference import BendingPerception
    from perception.preprocess import preprocessor
    from perception.train import _file_sha256, _teacher, _teacher_markers, preprocess_all

    base = TrainConfig(method="B", epochs=1, batch_size=8, num_threads=1)
    teacher_pt = train(small_dataset, tmp_path / "teacher", base, progress=False)
    ds = load_dataset(small_dataset)
    method = preprocessor("B")
    x = preprocess_all(ds, method)
    labels = ds.markers("label_images") / 100.0
    idx = np.flatnonzero(ds.split == "train")
    teacher = _teacher(TrainConfig(method="B", distill_from=str(teacher_pt)), method)
    sha = hashlib.sha256(teacher_pt.read_bytes()).hexdigest()
    assert _file_sha256(str(teacher_pt.parent)) == sha  # a run folder names its model.pt
    got = _teacher_markers(teacher, "t", x, idx, labels, method, ds.pressure_kpa, progress=False)
    want = BendingPerception.load(teacher_pt).forward_full(torch.from_numpy(method.to_input(x[idx])), mirror_average=True)[1]
    np.testing.assert_allclose(got[idx] * 100.0, want, atol=1e-4)
    rest = np.setdiff1d(np.arange(len(ds)), idx)
    np.testing.assert_array_equal(got[rest], labels[rest])
    assert np.abs(got[idx] - labels[idx]).max() > 1e-3  # an untrained teacher is not the labels
    # Trained on its targets: seeded, other weights than the labels give, the teacher's sha256 recorded.
    cfg = TrainConfig(method="B", epochs=1, batch_size=8, num_threads=1, distill_from=str(teacher_pt), mirror=True)
    one = train(small_dataset, tmp_path / "one", cfg, progress=False)
    two = train(small_dataset, tmp_path / "two", cfg, progress=False)
    plain = train(small_dataset, tmp_path / "plain", TrainConfig(method="B", epochs=1, batch_size=8, num_threads=1,
                                                                mirror=True), progress=False)
    a, b, c = (torch.load(p, weights_only=True) for p in (one, two, plain))
    torch.testing.assert_close(a["marker_head.weight"], b["marker_head.weight"])
    assert not torch.allclose(a["marker_head.weight"], c["marker_head.weight"], atol=1e-4)
    assert json.loads(one.with_suffix(".json").read_text())["distill_from_sha256"] == sha
    with pytest.raises(ValueError, match=r"distill_from .* reads \(method, view, crop, adaptive colour, pressures\) = \('B'"):
        train(small_dataset, tmp_path / "wrong", TrainConfig(method="A", epochs=1, distill_from=str(teacher_pt)),
              progress=False)
    with pytest.raises(ValueError, match="distill_from must be"):
        TrainConfig(distill_from="")


def test_a_distilled_run_fits_its_targets_frame_by_frame_and_its_uncertainty_to_the_labels(tmp_path, small_dataset,  # noqa: F811
                                                                                           monkeypatch):
    """Targets that equal the labels train exactly the weights the labels train (so each
    frame gets its own target, mirrored with it); with other targets the marker loss
    sees them and the uncertainty loss still the labels."""
    import perception.train as pt

    monkeypatch.setattr(pt, "_file_sha256", lambda weights: "0" * 64)
    monkeypatch.setattr(pt, "_teacher", lambda cfg, method: object())
    offset = {"mm": 0.0}
    monkeypatch.setattr(pt, "_teacher_markers",
                        lambda teacher, name, x, idx, labels, method, p, progress: labels + offset["mm"] / 100.0)
    kw = dict(method="B", epochs=1, batch_size=8, num_threads=1, mirror=True, uncertainty=True)
    plain = torch.load(train(small_dataset, tmp_path / "plain", TrainConfig(**kw), progress=False), weights_only=True)
    same = torch.load(train(small_dataset, tmp_path / "same", TrainConfig(**kw, distill_from="t"), progress=False),
                      weights_only=True)
    for k in plain:
        torch.testing.assert_close(same[k], plain[k], rtol=0, atol=0)
    seen = {"marker": [], "uncertainty": []}
    loss, unc = pt.multitask_loss, pt.uncertainty_loss
    monkeypatch.setattr(pt, "multitask_loss", lambda lg, pred, d, target, w: seen["marker"].append(target) or loss(lg, pred, d, target, w))
    monkeypatch.setattr(pt, "uncertainty_loss", lambda lv, pred, target: seen["uncertainty"].append(target) or unc(lv, pred, target))
    offset["mm"] = 5.0  # every target 5 mm (0.05 l) along each axis from the labels
    train(small_dataset, tmp_path / "offset", TrainConfig(**kw, distill_from="t"), progress=False)
    pairs = list(zip(seen["marker"], seen["uncertainty"], strict=True))
    *steps, validation = pairs  # one epoch's training steps, then its validation
    assert len(steps) >= 2 and all(torch.allclose((m - u).abs(), torch.full_like(m, 0.05), atol=1e-6) for m, u in steps)
    torch.testing.assert_close(validation[0], validation[1])  # validation: against the ground truth


def test_bent_frames_are_drawn_bent_weight_times_as_often_and_a_weight_of_one_keeps_the_epochs():
    from perception.train import BENT_TIP_OFF_AXIS_MM, draw_probabilities

    mk = np.zeros((4, 3, 3))
    mk[:, 2] = [[10, 0, 99], [0, -60, 80], [45, 45, 70], [BENT_TIP_OFF_AXIS_MM - 0.1, 0, 80]]  # tips 10, 60, 63.6, 54.9 mm off
    np.testing.assert_allclose(draw_probabilities(mk, 3.0), [1 / 8, 3 / 8, 3 / 8, 1 / 8])
    np.testing.assert_allclose(draw_probabilities(mk, 0.5), [2 / 6, 1 / 6, 1 / 6, 2 / 6])
    assert draw_probabilities(mk, 1.0) is None
    for bad in (0.0, -2.0, float("nan"), float("inf"), "2"):
        with pytest.raises(ValueError, match="bent_weight must be a positive finite number"):
            TrainConfig(bent_weight=bad)


def test_a_bent_weight_changes_what_an_epoch_draws_seeded_and_is_recorded(tmp_path, small_dataset, monkeypatch):  # noqa: F811
    import json

    import perception.train as train_mod

    seen: list[np.ndarray] = []
    real = train_mod.mirror_markers

    def spy(markers, fh, fv):  # each batch's labels (in units of l) go through it with mirror=True
        seen.append(np.asarray(markers) * train_mod.MARKER_SCALE_MM)
        return real(markers, fh, fv)

    monkeypatch.setattr(train_mod, "mirror_markers", spy)
    ds = train_mod.load_dataset(small_dataset)
    off = np.linalg.norm(ds.markers_label_mm[:, 2, :2], axis=-1)
    train_bent = ((ds.split == "train") & (off >= train_mod.BENT_TIP_OFF_AXIS_MM)).sum()
    assert 0 < train_bent < (ds.split == "train").sum()  # the fixture has frames on both sides
    shares = {}
    for w in (1.0, 50.0):
        seen.clear()
        cfg = TrainConfig(method="B", epochs=3, batch_size=8, num_threads=1, mirror=True, bent_weight=w)
        path = train(small_dataset, tmp_path / f"w{w}", cfg, progress=False)
        drawn = np.concatenate(seen)
        shares[w] = float((np.linalg.norm(drawn[:, 2, :2], axis=-1) >= train_mod.BENT_TIP_OFF_AXIS_MM).mean())
        assert json.loads(path.with_suffix(".json").read_text())["train_config"]["bent_weight"] == w
    assert shares[1.0] == pytest.approx(train_bent / (ds.split == "train").sum())  # each frame once an epoch
    assert shares[50.0] > 0.8 > shares[1.0]
    again = torch.load(train(small_dataset, tmp_path / "again", TrainConfig(method="B", epochs=3, batch_size=8, num_threads=1,
                                                                           mirror=True, bent_weight=50.0), progress=False),
                       weights_only=True)
    first = torch.load(tmp_path / "w50.0" / "model.pt", weights_only=True)
    for k in first:
        torch.testing.assert_close(first[k], again[k])


def test_a_finished_run_whose_starting_or_teaching_weights_are_gone_says_finished(tmp_path, small_dataset, capsys):  # noqa: F811
    import shutil

    from perception.checkpoint import CheckpointError

    base = train(small_dataset, tmp_path / "base", TrainConfig(method="B", epochs=1, batch_size=8, num_threads=1), progress=False)
    for option in ("init_from", "distill_from"):
        source = tmp_path / f"source_{option}"
        shutil.copytree(base.parent, source)
        cfg = TrainConfig(method="B", epochs=1, batch_size=8, num_threads=1, **{option: str(source)})
        done = train(small_dataset, tmp_path / option, cfg, progress=False)
        shutil.rmtree(source)
        capsys.readouterr()
        assert train(small_dataset, tmp_path / option, cfg, progress=True) == done
        assert "already finished" in capsys.readouterr().out
        # Not finished (another epoch count is another run): the missing weights are named.
        longer = TrainConfig(method="B", epochs=2, batch_size=8, num_threads=1, **{option: str(source)})
        with pytest.raises(CheckpointError, match="no weights at"):
            train(small_dataset, tmp_path / option, longer, progress=False)
        with pytest.raises(CheckpointError, match="no weights at"):
            train(small_dataset, tmp_path / f"{option}_fresh", cfg, progress=False)
