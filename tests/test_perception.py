"""perception: preprocessing (methods A, B), curves, the CNN and Eq. 5, checkpoints, inference."""

from __future__ import annotations

import json
import math

import cv2
import numpy as np
import pytest
import torch

from perception.checkpoint import CheckpointError, load_weights, save_weights
from perception.curve import bezier_curve, interpolating_curve
from perception.inference import BendingPerception
from perception.model import BendingNet, LossWeights, NetConfig, multitask_loss
from perception.preprocess import CropScale, MethodA, MethodB

from .conftest import settle


def test_method_a_crops_scales_and_divides_by_255(sim):
    settle(sim, [0, 0, 0, 0])
    frame = sim.render_embedded()
    x = MethodA()(frame)
    assert x.shape == (3, 115, 224) and x.dtype == np.float32
    assert 0.0 <= x.min() and x.max() <= 1.0
    np.testing.assert_allclose(x * 255, CropScale()(frame).transpose(2, 0, 1), atol=1e-3)


def test_method_b_gives_closed_one_pixel_boundaries_of_the_colour_regions(sim):
    settle(sim, [0, 0, 0, 0])
    b = MethodB().boundary(sim.render_embedded())
    assert b.shape == (115, 224) and set(np.unique(b)) <= {0, 1}
    # At rest: two rings (red|blue, blue|yellow) around the centre, nothing else.
    n, labels = cv2.connectedComponents(b)
    assert n - 1 == 2, n - 1
    ys, xs = np.nonzero(b)
    assert abs(xs.mean() - 112) < 3 and abs(ys.mean() - 57) < 3


def test_method_b_is_the_same_from_the_full_frame_and_the_direct_cnn_view(sim):
    settle(sim, [30, 0, 0, 50])
    full = MethodB().boundary(sim.render_embedded())
    direct = MethodB().boundary(sim.render_embedded_cnn())
    # Equal up to resampling: boundaries within one pixel of each other.
    dil = cv2.dilate(direct, np.ones((3, 3), np.uint8))
    assert (full & (1 - dil)).sum() <= 0.05 * full.sum()


def test_method_b_ignores_brightness_but_method_a_does_not(sim):
    from softfinger_env import LightingConfig

    settle(sim, [0, 40, 0, 0])
    sim.set_lighting(LightingConfig(level="a_bit_dark"))
    dim = sim.render_embedded()
    sim.set_lighting(LightingConfig(level="bright"))
    bright = sim.render_embedded()
    sim.set_lighting(LightingConfig())
    b_dim, b_bright = MethodB().boundary(dim), MethodB().boundary(bright)
    assert (b_dim != b_bright).mean() < 0.003
    assert np.abs(MethodA()(dim) - MethodA()(bright)).mean() > 0.05


def test_bezier_is_eq6_and_the_interpolating_curve_hits_every_marker():
    p = np.array([[0, 0, 0], [0, 5, 40], [10, 20, 65], [30, 40, 85.0]])
    b = bezier_curve(p, 5)
    t = 0.25
    expected = (1 - t) ** 3 * p[0] + 3 * t * (1 - t) ** 2 * p[1] + 3 * t**2 * (1 - t) * p[2] + t**3 * p[3]
    np.testing.assert_allclose(b[1], expected)
    np.testing.assert_allclose(b[[0, -1]], p[[0, 3]])
    c = interpolating_curve(p, 400)
    for q in p:
        assert np.min(np.linalg.norm(c - q, axis=1)) < 0.3
    assert bezier_curve(np.stack([p, p]), 7).shape == (2, 7, 3)
    with pytest.raises(ValueError, match="four"):
        bezier_curve(p[:3])


def test_network_outputs_direction_logits_and_3d_markers():
    for c in (3, 1):
        net = BendingNet(NetConfig(in_channels=c))
        logits, markers = net(torch.zeros(2, c, 115, 224))
        assert logits.shape == (2, 4) and markers.shape == (2, 3, 3)


def test_loss_is_eq5_with_beta_and_lambda_and_skips_undefined_directions():
    # Worked by hand: uniform logits give a cross-entropy of ln 4 whatever the class;
    # sample 0 misses marker 1 by (1, 1, 0), marker 2 by (0, 0, 2) and marker 3 by
    # (0, 3, 0) (units of l), sample 1 is exact, so Eq. 4 per marker (batch mean of the
    # squared distance) is (1, 2, 4.5) and with beta = (3, 5, 10) the regression is
    # 3 + 10 + 45 = 58.
    logits = torch.zeros(2, 4)
    target = torch.linspace(-0.5, 0.8, 18).reshape(2, 3, 3)
    pred = target.clone()
    pred[0] += torch.tensor([[1.0, 1.0, 0.0], [0.0, 0.0, 2.0], [0.0, 3.0, 0.0]])
    d = torch.tensor([0, -1])  # sample 1 has no direction: no classification loss
    total, terms = multitask_loss(logits, pred, d, target, LossWeights(beta=(3.0, 5.0, 10.0), lam=0.5))
    assert terms["loss_regression"] == pytest.approx(58.0, rel=1e-6)
    assert [terms[f"loss_marker{i}"] for i in (1, 2, 3)] == pytest.approx([1.0, 2.0, 4.5], rel=1e-6)
    assert terms["loss_classification"] == pytest.approx(math.log(4), rel=1e-6)
    assert float(total) == pytest.approx(58.0 + 0.5 * math.log(4), rel=1e-6)
    assert terms["loss"] == pytest.approx(float(total), rel=1e-6)
    # A confident right answer costs (almost) nothing; the undefined sample's logits never count.
    logits = torch.tensor([[30.0, 0.0, 0.0, 0.0], [0.0, 0.0, 30.0, 0.0]])
    _, terms = multitask_loss(logits, target, d, target, LossWeights())
    assert terms["loss_classification"] < 1e-9 and terms["loss_regression"] == 0.0
    _, terms = multitask_loss(logits, target, torch.tensor([-1, -1]), target, LossWeights())
    assert terms["loss_classification"] == 0.0


def test_defaults_are_the_papers_and_the_readmes():
    from pathlib import Path

    from perception.train import TrainConfig

    w = LossWeights()
    # Markers are ordered base to tip here; the paper's beta = (10, 5, 3) numbers from the tip.
    assert w.beta == (3.0, 5.0, 10.0) and w.lam == 1.0
    a, b = TrainConfig(method="A"), TrainConfig(method="B")
    assert (a.epochs, b.epochs) == (100, 200)
    assert a.learning_rate == 0.003 and a.weight_decay == 0.01 and a.loss == w
    assert a.net.in_channels == 3 and b.net.in_channels == 1 and a.net.input_hw == (115, 224)
    readme = (Path(__file__).resolve().parents[1] / "README.md").read_text()
    assert "beta = 10, 5, 3 (tip first" in readme and "lambda = 1" in readme
    assert "learning rate 0.003, weight decay 0.01" in readme and "100 epochs for A, 200 for B" in readme


def _tiny_model(tmp_path, method="A"):
    torch.manual_seed(0)  # an untrained net, the same whatever ran before
    net = BendingNet(NetConfig(in_channels=3 if method == "A" else 1))
    meta = {"method": method, "input_channels": 3 if method == "A" else 1, "input_hw": [115, 224],
            "marker_scale_mm": 100.0, "class_names": ["up", "down", "left", "right"], "net_config": net.config.as_dict()}
    return save_weights(net, meta, tmp_path / f"m{method}.pt"), net


def test_checkpoints_load_with_weights_only_and_mismatches_are_named(tmp_path):
    path, net = _tiny_model(tmp_path)
    loaded, meta = load_weights(path)
    for k, v in net.state_dict().items():
        torch.testing.assert_close(loaded.state_dict()[k], v)
    meta_path = path.with_suffix(".json")
    bad = json.loads(meta_path.read_text())
    bad["net_config"]["hidden"] = 64
    meta_path.write_text(json.dumps(bad))
    with pytest.raises(CheckpointError, match="shape"):
        load_weights(path)
    bad["net_config"]["hidden"] = 128
    bad["method"] = "B"
    meta_path.write_text(json.dumps(bad))
    with pytest.raises(CheckpointError, match="channels"):
        load_weights(path)
    with pytest.raises(CheckpointError, match="missing"):
        load_weights(tmp_path / "nothing.pt")


def test_a_pickled_object_is_refused_as_a_checkpoint(tmp_path):
    path, _ = _tiny_model(tmp_path)

    class Evil:
        def __reduce__(self):
            return (print, ("this must not run",))

    torch.save({"x": Evil()}, path)
    with pytest.raises(CheckpointError, match="weights_only"):
        load_weights(path)


def test_inference_takes_one_frame_or_a_batch_in_either_size(tmp_path, sim):
    path, _ = _tiny_model(tmp_path, "B")
    model = BendingPerception.load(path)
    settle(sim, [0, 0, 40, 0])
    frame = sim.render_embedded()
    one = model.predict(frame)
    assert one.probabilities.shape == (4,) and one.markers_mm.shape == (3, 3) and one.curve_mm.shape == (50, 3)
    assert one.probabilities.sum() == pytest.approx(1.0, abs=1e-5)
    np.testing.assert_allclose(one.curve_mm[0], 0.0)
    many = model.predict(np.stack([frame, frame]))
    assert len(many.direction) == 2 and many.markers_mm.shape == (2, 3, 3)
    small = model.predict(sim.render_embedded_cnn())
    assert small.markers_mm.shape == (3, 3)
    with pytest.raises(ValueError, match="RGB uint8"):
        model.predict(frame.astype(np.float32))


def test_onnx_export_gives_torchs_outputs_in_onnx_runtime(tmp_path, sim):
    import onnx
    import onnxruntime

    path, _ = _tiny_model(tmp_path, "B")
    model = BendingPerception.load(path)
    out = model.export_onnx(tmp_path / "m.onnx")
    m = onnx.load(str(out))
    onnx.checker.check_model(m)
    assert [i.name for i in m.graph.input] == ["image"]
    frames = []
    for p in ([0, 0, 0, 0], [60, 0, 0, 0], [0, 0, 30, 70]):
        settle(sim, p)
        frames.append(sim.render_embedded())
    x = model.preprocess(np.stack(frames))
    with torch.inference_mode():
        logits, markers = model.net(x)
    session = onnxruntime.InferenceSession(str(out), providers=["CPUExecutionProvider"])
    ort_logits, ort_markers = session.run(["direction_logits", "markers"], {"image": x.numpy()})
    np.testing.assert_allclose(ort_logits, logits.numpy(), rtol=1e-4, atol=1e-5)
    np.testing.assert_allclose(ort_markers, markers.numpy(), rtol=1e-4, atol=1e-5)
    assert np.ptp(ort_markers, axis=0).max() > 0  # different frames, different outputs


def test_loss_weights_take_zero_but_refuse_negative_or_missing_weights():
    assert LossWeights(beta=(0.0, 0.5, 1.0), lam=0.0).beta == (0.0, 0.5, 1.0)  # zero switches a term off
    for beta, lam in (((1.0, 1.0), 1.0), ((1.0, -0.1, 1.0), 1.0), ((1.0, 1.0, 1.0), -1.0), ((1.0, 1.0, 1.0, 1.0), 1.0)):
        with pytest.raises(ValueError, match="three beta >= 0 and lambda >= 0"):
            LossWeights(beta=beta, lam=lam)


def test_frames_of_another_size_are_refused_unless_resized_and_implausible_outputs_are_flagged(sim):
    model = BendingPerception.load("default-A")
    settle(sim, [60, 0, 0, 0])
    frame = sim.render_embedded()
    good = model.predict(frame)
    assert good.plausible is True
    with pytest.raises(ValueError, match="1280x720.*resize"):
        model.predict(np.zeros((720, 1280, 3), np.uint8))
    big = cv2.resize(frame, (1280, 960), interpolation=cv2.INTER_LINEAR)
    np.testing.assert_allclose(model.predict(big, resize=True).markers_mm, good.markers_mm, atol=1.0)
    with pytest.raises(ValueError, match="empty batch"):
        model.predict(np.zeros((0, 480, 640, 3), np.uint8))
    # A BGR frame or noise is read as a tip far beyond the finger's length: flagged.
    noise = np.random.default_rng(0).integers(0, 256, (480, 640, 3), dtype=np.uint8)
    flags = model.predict(np.stack([frame, frame[..., ::-1].copy(), noise])).plausible
    assert flags.tolist() == [True, False, False]
    from perception.inference import plausible

    assert plausible(np.full((1, 3, 3), np.nan), np.full((1, 4), 0.25)).tolist() == [False]
    assert plausible(np.array([[[0, 0, 40.0], [0, 0, 70.0], [0, 0, 100.0]]]), np.full((1, 4), 0.25)).tolist() == [True]
    assert plausible(np.array([[[0, 0, 46.0], [0, 0, 70.0], [0, 0, 100.0]]]), np.full((1, 4), 0.25)).tolist() == [False]
    # A frame the model cannot read: features unlike its training frames' (novelty above
    # the limit; NaN, a model without the head, is not judged), or a blank frame.
    from perception.inference import NOVELTY_LIMIT

    straight = np.tile(np.array([[[0, 0, 40.0], [0, 0, 70.0], [0, 0, 100.0]]]), (3, 1, 1))
    nov = np.array([NOVELTY_LIMIT, NOVELTY_LIMIT + 0.01, np.nan])
    assert plausible(straight, np.full((3, 4), 0.25), nov).tolist() == [True, False, True]
    views = np.zeros((3, 115, 224, 3), np.uint8)
    views[1] = 255
    views[2] = (np.arange(224) // 20).astype(np.uint8)[None, :, None]  # a dim staircase: structure, however faint
    assert plausible(straight, np.full((3, 4), 0.25), images=views).tolist() == [False, False, True]
    loop = BendingPerception.load("loop-A")
    flags = loop.predict(np.stack([frame, frame[..., ::-1].copy(), np.zeros_like(frame), noise])).plausible
    assert flags.tolist() == [True, False, False, False]  # BGR and noise by novelty, black as blank
    assert model.predict(np.zeros_like(frame)).plausible is False  # blank for a model without the head too


def test_method_b_boundaries_of_the_reference_frames_are_the_stored_ones():
    # tests/data/boundary_reference.npz holds MethodB().boundary of the two stored
    # embedded reference frames; regenerate it with them (see test_cameras) after an
    # intended change to method B, and look at the boundaries first.
    from pathlib import Path

    data = Path(__file__).resolve().parent / "data"
    ref = np.load(data / "boundary_reference.npz")
    for name in ("embedded_rest", "embedded_up_right"):
        img = cv2.cvtColor(cv2.imread(str(data / f"{name}.png")), cv2.COLOR_BGR2RGB)
        b = MethodB().boundary(img)
        np.testing.assert_array_equal(np.unpackbits(ref[name])[: b.size].reshape(b.shape), b, err_msg=name)


def test_preprocessor_builds_each_method_with_the_given_crop():
    from perception.preprocess import preprocessor

    crop = CropScale(crop_px=(600, 308))
    for m, cls in (("A", MethodA), ("B", MethodB)):
        p = preprocessor(m, crop)
        assert isinstance(p, cls) and p.crop == crop and p.name == m
        assert preprocessor(m).crop == CropScale()
    with pytest.raises(ValueError, match="method must be 'A' or 'B', got 'a'"):
        preprocessor("a")


def test_crop_scale_takes_the_centred_crop_and_averages_pixel_blocks():
    rng = np.random.default_rng(0)
    # Exactly 2x: each output pixel is the mean of a 2x2 block of the centred crop.
    crop = CropScale(crop_px=(8, 6), output_px=(4, 3), full_px=(12, 10))
    frame = rng.integers(0, 256, (10, 12, 3), dtype=np.uint8)
    centred = frame[2:8, 2:10].astype(np.float64)
    blocks = centred.reshape(3, 2, 4, 2, 3).mean(axis=(1, 3))
    np.testing.assert_allclose(crop(frame), blocks, atol=0.51)  # rounded to uint8
    # A frame of the output width but another height is not the CNN view.
    with pytest.raises(ValueError, match=r"^image of 4x10: expected a full 12x10 endoscope frame or the 4x3 CNN view; "
                                         r"resize other frames to 12x10 first"):
        crop(frame[:, :4])


def test_training_augmentation_varies_light_per_frame_within_its_ranges_and_by_seed():
    from perception.train import Augmentation, TrainConfig

    aug = Augmentation(channel_gain=(0.5, 1.5), offset=(0.0, 0.0), noise_std=(0.0, 0.0))
    x = np.full((64, 3, 4, 5), 0.4, np.float32)
    y = aug(x, np.random.default_rng(1))
    gains = y[:, :, 0, 0] / 0.4
    assert gains.min() >= 0.5 - 1e-6 and gains.max() <= 1.5 + 1e-6 and gains.std() > 0.2
    assert np.all(y == y[:, :, :1, :1])  # one gain per frame and channel, the same over the image
    np.testing.assert_array_equal(y, aug(x, np.random.default_rng(1)))  # the seed decides
    assert not np.array_equal(y, aug(x, np.random.default_rng(2)))
    noisy = Augmentation(channel_gain=(1.0, 1.0), offset=(0.1, 0.1), noise_std=(0.05, 0.05))(np.full((2, 3, 60, 60), 0.95, np.float32), np.random.default_rng(0))
    assert noisy.max() == 1.0 and noisy.min() >= 0.0  # clipped to the input's range
    low = Augmentation(channel_gain=(1.0, 1.0), offset=(0.1, 0.1), noise_std=(0.05, 0.05))(np.full((2, 3, 60, 60), 0.3, np.float32), np.random.default_rng(0))
    assert low.mean() == pytest.approx(0.4, abs=0.005) and low.std() == pytest.approx(0.05, rel=0.05)
    with pytest.raises(ValueError, match="method A only"):
        TrainConfig(method="B", augment=True)
