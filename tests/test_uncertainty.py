"""The confidence with each prediction: the uncertainty head learns how wrong the marker
head is without changing what the marker head learns, and its figures reach the
observation, the info and the rollout evaluation."""

from __future__ import annotations

import gymnasium as gym
import numpy as np
import pytest
import torch

import softfinger_env  # noqa: F401
from agents.perception_eval import UNCERTAIN_MM, uncertainty_vs_error
from perception.inference import BendingPerception
from perception.model import BendingNet, LossWeights, NetConfig, multitask_loss, uncertainty_loss
from softfinger_env.envs.perceived import MAX_UNCERTAINTY, Perceiver


def _train_steps(uncertainty: bool, steps: int = 4) -> BendingNet:
    torch.manual_seed(3)
    net = BendingNet(NetConfig(in_channels=1, channels=(4, 8), hidden=16, uncertainty=uncertainty))
    opt = torch.optim.AdamW(net.parameters(), lr=0.003)
    g = torch.Generator().manual_seed(5)
    for _ in range(steps):
        x = torch.rand(6, 1, 115, 224, generator=g)
        target = torch.rand(6, 3, 3, generator=g)
        direction = torch.randint(0, 4, (6,), generator=g)
        logits, markers, log_var = net.forward_all(x)
        loss, _ = multitask_loss(logits, markers, direction, target, LossWeights())
        if log_var is not None:
            loss = loss + uncertainty_loss(log_var, markers, target)
        opt.zero_grad()
        loss.backward()
        opt.step()
    return net


def test_the_uncertainty_head_leaves_the_paper_heads_training_unchanged():
    plain, with_head = _train_steps(False), _train_steps(True)
    x = torch.rand(3, 1, 115, 224, generator=torch.Generator().manual_seed(9))
    with torch.no_grad():
        for a, b in zip(plain(x), with_head(x)):
            torch.testing.assert_close(a, b, rtol=0, atol=0)
        assert plain.forward_all(x)[2] is None
        assert with_head.forward_all(x)[2].shape == (3, 3)
    # The head did learn: its weights moved away from their initial values.
    assert not torch.equal(with_head.uncertainty_head.bias, torch.full((3,), -9.2))


def test_the_uncertainty_loss_is_smallest_at_the_actual_squared_error():
    markers = torch.zeros(1, 3, 3)
    target = torch.tensor([[[0.03, 0.0, 0.04], [0.02, 0.0, 0.0], [0.0, 0.01, 0.0]]])  # e2 = 0.0025, 0.0004, 0.0001
    e2 = torch.tensor([0.0025, 0.0004, 0.0001])
    best = uncertainty_loss(torch.log(e2)[None], markers, target)
    for scale in (0.5, 2.0):
        assert uncertainty_loss(torch.log(e2 * scale)[None], markers, target) > best
    # Hand-worked: mean over markers of log s2 + e2 / s2.
    lv = torch.log(torch.tensor([[0.01, 0.01, 0.01]]))
    want = float(np.mean(np.log(0.01) + np.array([0.0025, 0.0004, 0.0001]) / 0.01))
    assert float(uncertainty_loss(lv, markers, target)) == pytest.approx(want, rel=1e-6)
    # Its gradient reaches the log-variance only, never the markers.
    m = torch.zeros(1, 3, 3, requires_grad=True)
    lv = lv.clone().requires_grad_(True)
    uncertainty_loss(lv, m, target).backward()
    assert m.grad is None and lv.grad is not None and float(lv.grad.abs().sum()) > 0


def test_paper_models_have_no_uncertainty_and_their_observation_no_entry():
    model = BendingPerception.load("default-B")
    assert not model.has_uncertainty
    frame = np.zeros((115, 224, 3), np.uint8)
    assert np.isnan(model.predict(frame).uncertainty_mm).all()
    env = gym.make("SoftFingerReach-v0", obs_mode="perception", perception_model="default-B")
    obs, info = env.reset(seed=0)
    assert "uncertainty" not in obs and "uncertainty" not in env.observation_space.spaces
    assert "perception_uncertainty_mm" not in info
    env.close()


def test_the_loop_model_reports_its_predicted_error_in_observation_and_info():
    env = gym.make("SoftFingerReach-v0")  # the default: perceived through loop-AP120k-bent
    assert env.unwrapped.obs_mode == "perception"
    obs, info = env.reset(seed=4)
    model = BendingPerception.load("loop-AP120k-bent")
    assert model.has_uncertainty and model.reads_pressure
    for a in np.random.default_rng(1).uniform(-1, 1, (5, 4)).astype(np.float32):
        obs, _, _, _, info = env.step(a)
        pred = model.predict(env.unwrapped.sim.render_embedded_cnn(), pressure_kpa=info["pressure_kpa"],
                             mirror_average=True)  # as the envs read loop-AP120k-bent (its metadata)
        assert env.observation_space.contains(obs)
        np.testing.assert_allclose(info["perception_uncertainty_mm"], pred.uncertainty_mm, rtol=1e-5)
        np.testing.assert_allclose(obs["uncertainty"], np.minimum(pred.uncertainty_mm / 100.0, MAX_UNCERTAINTY), rtol=1e-5)
        assert np.all(pred.uncertainty_mm > 0)
    env.close()


def test_a_non_finite_prediction_reads_as_the_largest_uncertainty():
    p = Perceiver("loop-A")
    obs = p.observation(np.zeros((3, 3)), np.full(4, 0.25, np.float32), np.array([np.nan, 0.5, 1e6]))
    np.testing.assert_array_equal(obs["uncertainty"], np.array([MAX_UNCERTAINTY, 0.005, MAX_UNCERTAINTY], np.float32))


def test_the_uncertainty_rises_on_frames_unlike_the_training_data():
    env = gym.make("SoftFingerReach-v0", obs_mode="image")
    rng = np.random.default_rng(0)
    frames = []
    for seed in range(3):
        obs, _ = env.reset(seed=seed)
        for _ in range(20):
            obs, *_ = env.step(rng.uniform(-1, 1, 4).astype(np.float32))
        frames.append(obs["image"])
    env.close()
    frames = np.stack(frames)
    model = BendingPerception.load("loop-A")
    rendered = model.predict(frames)
    assert np.all(rendered.novelty < 1.0)  # frames the environments make are familiar
    unfamiliar = {
        "channels swapped": frames[..., ::-1].copy(),
        "uniform noise": rng.integers(0, 256, frames.shape, dtype=np.uint8),
        "all white": np.full_like(frames, 255),
    }
    for name, imgs in unfamiliar.items():
        out = model.predict(imgs)
        assert np.all(out.novelty > 1.0), name  # beyond 99 % of the training frames
        assert np.median(out.uncertainty_mm[:, 2]) > 10 * np.median(rendered.uncertainty_mm[:, 2]), name
    # Familiar frames keep the head's own figure: the novelty term adds nothing below 1.
    _, _, log_var = model.net.forward_all(model.preprocess(frames))
    np.testing.assert_allclose(rendered.uncertainty_mm, np.exp(0.5 * log_var.detach().numpy()) * 100.0, rtol=1e-5)


def test_uncertainty_vs_error_ranks_and_counts_what_it_says():
    err = np.array([[0.1, 0.2, 0.5], [0.1, 0.2, 1.0], [0.1, 0.2, 3.0], [0.1, 0.2, 4.0], [0.1, 0.2, 0.2]])
    perfect = uncertainty_vs_error(err.copy(), err)
    assert perfect["rank_corr_tip"] == pytest.approx(1.0)
    assert perfect["frames_over_threshold"] == 2 and perfect["frames_warned"] == 2
    assert perfect["recall"] == 1.0 and perfect["precision"] == 1.0
    assert perfect["tip_mean_mm_when_not_warned"] == pytest.approx((0.5 + 1.0 + 0.2) / 3)
    assert perfect["actual_over_predicted_rms"] == pytest.approx([1.0, 1.0, 1.0])
    # twice the error predicted everywhere: half the size (the actual RMS over the predicted)
    assert uncertainty_vs_error(2 * err, err)["actual_over_predicted_rms"] == pytest.approx([0.5, 0.5, 0.5])
    backwards = err.copy()
    backwards[:, 2] = 5.0 - err[:, 2]  # 4.5, 4.0, 2.0, 1.0, 4.8: warns on the good frames
    wrong = uncertainty_vs_error(backwards, err)
    assert wrong["rank_corr_tip"] == pytest.approx(-1.0)
    assert wrong["frames_warned"] == 3 and wrong["recall"] == 0.0 and wrong["precision"] == 0.0
    assert UNCERTAIN_MM == 2.0


def test_onnx_export_of_the_loop_model_carries_the_uncertainty_head(tmp_path):
    import onnxruntime

    model = BendingPerception.load("loop-A")
    path = model.export_onnx(tmp_path / "loop-A.onnx")
    frames = np.random.default_rng(2).integers(0, 255, (3, 115, 224, 3), dtype=np.uint8)
    x = model.preprocess(frames)
    _, _, unc = model.forward_all(x)
    session = onnxruntime.InferenceSession(str(path), providers=["CPUExecutionProvider"])
    assert [o.name for o in session.get_outputs()] == ["direction_logits", "markers", "log_squared_error", "novelty",
                                                       "uncertainty"]
    _, _, _, novelty = model.forward_full(x)
    log_var, nov, combined = session.run(["log_squared_error", "novelty", "uncertainty"], {"image": x.numpy()})
    np.testing.assert_allclose(combined * 100.0, unc, rtol=1e-4)  # the uncertainty without the metadata
    np.testing.assert_allclose(nov, novelty, rtol=1e-4)
    head = np.exp(0.5 * log_var) * 100.0
    np.testing.assert_allclose(head + np.maximum(nov - 1, 0)[:, None] * model.net.marker_spread.numpy() * 100.0, unc, rtol=1e-4)


def test_novelty_is_the_mahalanobis_distance_in_units_of_the_training_p99():
    net = BendingNet(NetConfig(in_channels=1, channels=(4,), hidden=3, uncertainty=True))
    assert torch.isnan(net.novelty(torch.zeros(2, 3))).all()  # not fitted: unknown, not "familiar"
    g = torch.Generator().manual_seed(0)
    scale = torch.tensor([1.0, 2.0, 4.0])
    feats = torch.randn(20000, 3, generator=g) * scale + torch.tensor([5.0, 0.0, -1.0])
    markers = torch.zeros(20000, 3, 3)
    markers[:, 2, 0] = torch.randn(20000, generator=g) * 0.3  # the tip's x spreads by 0.3 l
    net.fit_novelty(feats, markers)
    nov = net.novelty(feats)
    assert float((nov <= 1).float().mean()) == pytest.approx(0.99, abs=0.002)
    # Mahalanobis, not Euclidean: one training p99 (3.37 sigma for a 3-D Gaussian) along any axis.
    p99 = float(net.novelty_scale)
    assert p99 == pytest.approx(3.37, rel=0.03)
    for axis in range(3):
        point = torch.tensor([5.0, 0.0, -1.0])
        point[axis] += p99 * scale[axis]
        assert float(net.novelty(point[None])[0]) == pytest.approx(1.0, rel=0.03)
    np.testing.assert_allclose(net.marker_spread.numpy(), [0.0, 0.0, 0.3], atol=0.005)
    with pytest.raises(ValueError, match="uncertainty head"):
        BendingNet(NetConfig(in_channels=1, channels=(4,), hidden=3)).fit_novelty(feats, markers)
