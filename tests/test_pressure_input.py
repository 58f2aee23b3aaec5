"""A CNN that reads the measured chamber pressures beside the frame (NetConfig.pressure_input,
the shipped `loop-AP`): it starts from a frame-only network exactly, the pressures change
its answer, every path that runs it passes them, and a missing or wrong pressure is refused."""

from __future__ import annotations

import json

import numpy as np
import pytest
import torch

from perception.inference import BendingPerception
from perception.model import PRESSURE_SCALE_KPA, BendingNet, NetConfig
from perception.runtime import OnnxCNN
from perception.directions import mirror_pressure
from perception.train import TrainConfig, _initial_weights, mirror_batch, train

from .test_datasets import small_dataset  # noqa: F401  (module fixture)


def _small(**kw) -> NetConfig:
    return NetConfig(channels=(8, 16, 16), hidden=32, **kw)


def test_the_fusion_layer_starts_as_the_frame_only_network_and_then_reads_the_pressures():
    torch.manual_seed(0)
    plain = BendingNet(_small(uncertainty=True)).eval()
    fused = BendingNet(_small(uncertainty=True, pressure_input=True)).eval()
    missing, unexpected = fused.load_state_dict(plain.state_dict(), strict=False)
    assert sorted(missing) == ["fusion.bias", "fusion.weight"] and not unexpected
    x, p = torch.rand(5, 3, 115, 224), torch.rand(5, 4)
    with torch.no_grad():
        for a, b in zip(plain.forward_all(x), fused.forward_all(x, p)):
            torch.testing.assert_close(a, b, rtol=0, atol=0)
        fused.fusion.weight[:, -4:].normal_(0, 1.0)  # once the pressures weigh, other pressures give other markers
        m1 = fused(x, p)[1]
        m2 = fused(x, 1.0 - p)[1]
    assert (m1 - m2).abs().max() > 1e-3
    with pytest.raises(ValueError, match=r"expected pressure of shape \(5, 4\), got None"):
        fused(x)
    with pytest.raises(ValueError, match=r"expected pressure of shape \(5, 4\), got \(5, 3\)"):
        fused(x, p[:, :3])
    with pytest.raises(ValueError, match="reads the frame alone"):
        plain(x, p)


def test_mirrored_pressures_swap_the_mirrored_chambers():
    p = np.array([[1.0, 2.0, 3.0, 4.0]] * 4)  # up, down, left, right
    h, v = np.array([False, True, False, True]), np.array([False, False, True, True])
    out = mirror_pressure(p, h, v)
    assert out.tolist() == [[1, 2, 3, 4], [1, 2, 4, 3], [2, 1, 3, 4], [2, 1, 4, 3]]
    np.testing.assert_array_equal(mirror_pressure(out, h, v), p)  # a mirror is its own inverse
    assert p[1].tolist() == [1, 2, 3, 4]  # the input is left as it was


def test_a_mirrored_frame_with_mirrored_pressures_is_the_mirrored_finger(sim):
    """The render check of mirror_batch, with the pressures: commanding the mirrored
    pressures renders the mirrored frame, so the mirror augmentation stays a real finger."""
    from .conftest import settle

    settle(sim, [10, 0, 60, 20])
    frame = sim.render_embedded_cnn().astype(np.float64)
    mirrored = mirror_pressure(np.array([[10.0, 0.0, 60.0, 20.0]]), [True], [False])[0]
    settle(sim, mirrored)
    flipped = sim.render_embedded_cnn().astype(np.float64)
    x, _, _ = mirror_batch(frame[None], np.zeros((1, 3, 3)), np.array([2]), [True], [False])
    assert np.abs(x[0] - flipped).mean() < 0.5


def test_training_with_the_pressure_input_fine_tunes_a_frame_only_model_and_saves_what_it_reads(tmp_path, small_dataset):  # noqa: F811
    base = train(small_dataset, tmp_path / "base", TrainConfig(method="A", epochs=1, batch_size=8, num_threads=1,
                                                              net=_small(), uncertainty=True), progress=False)
    cfg = TrainConfig(method="A", epochs=1, batch_size=8, num_threads=1, net=_small(pressure_input=True), uncertainty=True,
                      init_from=str(base), mirror=True)
    net, _ = _initial_weights(cfg)
    start = BendingPerception.load(base)
    x, p = torch.rand(3, 3, 115, 224), torch.rand(3, 4)
    with torch.no_grad():
        torch.testing.assert_close(net.eval()(x, p)[1], start.net(x)[1], rtol=0, atol=0)
    tuned = train(small_dataset, tmp_path / "tuned", cfg, progress=False)
    meta = json.loads(tuned.with_suffix(".json").read_text())
    assert meta["pressure_input"] == {"chambers": ["up", "down", "left", "right"], "scale_kpa": PRESSURE_SCALE_KPA,
                                      "measured": True, "range_kpa": [0.0, 100.0]}
    model = BendingPerception.load(tuned)
    assert model.reads_pressure and not start.reads_pressure
    assert model.net.fusion is not None and float(model.net.fusion.weight[:, -4:].detach().abs().max()) > 0  # it learnt to read them
    frame = np.zeros((480, 640, 3), np.uint8)
    out = model.predict(frame, pressure_kpa=[0.0, 0.0, 50.0, 0.0])
    assert out.markers_mm.shape == (3, 3) and np.isfinite(out.markers_mm).all()
    with pytest.raises(ValueError, match="pass pressure_kpa"):
        model.predict(frame)
    with pytest.raises(ValueError, match=r"shape \(2, 4\), got float64 \(4,\)"):
        model.predict(np.stack([frame, frame]), pressure_kpa=[0.0, 0.0, 50.0, 0.0])
    with pytest.raises(ValueError, match="non-finite"):
        model.predict(frame, pressure_kpa=[0.0, np.nan, 50.0, 0.0])
    with pytest.raises(ValueError, match="pressure_kpa must be None"):
        start.predict(frame, pressure_kpa=[0.0, 0.0, 50.0, 0.0])
    # On ONNX Runtime: the same outputs, pressures as the second input.
    xs = model.preprocess(np.stack([frame, np.full_like(frame, 90)]))
    pk = np.array([[0.0, 0.0, 50.0, 0.0], [80.0, 0.0, 0.0, 30.0]])
    torch_out, onnx_out = model.forward_full(xs, pk), OnnxCNN(model, num_threads=1)(xs, pk)
    for a, b in zip(torch_out, onnx_out):
        np.testing.assert_allclose(b, a, rtol=1e-4, atol=1e-3)
    assert np.abs(model.forward_full(xs, pk[::-1])[1] - torch_out[1]).max() > 0  # the pressures matter there too
    with pytest.raises(ValueError, match="pass pressure_kpa"):
        OnnxCNN(model, num_threads=1)(xs)


def test_the_command_line_trains_a_pressure_reading_network(tmp_path, small_dataset):  # noqa: F811
    from agents.cli import main

    argv = ["train-perception", "--data", str(small_dataset), "--method", "A", "--epochs", "1", "--batch-size", "8",
            "--channels", "8", "16", "16", "--hidden", "32", "--pressure-input", "--out", str(tmp_path / "run")]
    assert main(argv) == 0
    assert BendingPerception.load(tmp_path / "run").reads_pressure


@pytest.fixture(scope="module")
def pressure_model(tmp_path_factory, small_dataset):  # noqa: F811
    """A small pressure-reading network whose pressure weights are large enough to matter."""
    from perception.checkpoint import load_weights, save_weights

    run = tmp_path_factory.mktemp("pressure-model")
    path = train(small_dataset, run / "trained", TrainConfig(method="A", epochs=1, batch_size=8, num_threads=1,
                                                             net=_small(pressure_input=True), uncertainty=True), progress=False)
    net, meta = load_weights(path)
    with torch.no_grad():
        net.fusion.weight[:, -4:].normal_(0, 2.0, generator=torch.Generator().manual_seed(0))
    return save_weights(net, meta, run / "model.pt")


def test_the_environment_and_both_vector_paths_pass_the_measured_pressures(pressure_model):
    import gymnasium as gym

    import softfinger_env  # noqa: F401
    from agents.vec_env import make_perceived_sb3_vec
    from softfinger_env.envs.perceived import make_perceived_vec

    model = BendingPerception.load(pressure_model)
    actions = np.random.default_rng(3).uniform(-1, 1, (6, 4)).astype(np.float32)
    env = gym.make("SoftFingerReach-v0", perception_model=str(pressure_model))
    img = gym.make("SoftFingerReach-v0", obs_mode="image")
    obs, info = env.reset(seed=5)
    img.reset(seed=5)
    single = []
    for a in actions:
        obs, _, _, _, info = env.step(a)
        view, *_ = img.step(a)
        expected = model.predict(view["image"], pressure_kpa=info["pressure_kpa"],
                                 mirror_average=model.mirror_average_default).markers_mm  # as the envs read it
        np.testing.assert_allclose(info["markers_pred_mm"], expected, atol=2e-3)  # ONNX Runtime against torch
        single.append(info["markers_pred_mm"])
    # The pressures are what the env measured: the same frame with other pressures reads otherwise.
    other = model.predict(view["image"], pressure_kpa=info["pressure_kpa"][::-1].copy(),
                          mirror_average=model.mirror_average_default).markers_mm
    assert np.abs(other - info["markers_pred_mm"]).max() > 1e-2
    env.close()
    img.close()
    for make in ("gymnasium", "sb3"):
        if make == "gymnasium":
            venv = make_perceived_vec("SoftFingerReach-v0", 2, vectorization_mode="sync", perception_model=str(pressure_model))
            venv.reset(seed=[5, 6])
            preds = [venv.step(np.stack([a, a]))[4]["markers_pred_mm"][0] for a in actions]
        else:
            from stable_baselines3.common.vec_env import DummyVecEnv

            venv = make_perceived_sb3_vec("SoftFingerReach-v0", 2, seed=5, vec_env_cls=DummyVecEnv,
                                          perception_model=str(pressure_model))
            venv.reset()
            preds = []
            for a in actions:
                venv.step_async(np.stack([a, a]))
                preds.append(venv.step_wait()[3][0]["markers_pred_mm"])
        venv.close()
        np.testing.assert_allclose(np.array(preds), np.array(single), atol=2e-3)


def test_the_backbone_extractor_feeds_a_pressure_reading_model_the_observed_pressures(pressure_model):
    import gymnasium as gym

    import softfinger_env  # noqa: F401
    from agents.features import PerceptionExtractor

    env = gym.make("SoftFingerReach-v0", obs_mode="image")
    obs, _ = env.reset(seed=2)
    obs, _, _, _, info = env.step(np.array([0.6, -1.0, 0.2, -1.0], np.float32))
    space = env.observation_space
    env.close()
    # SB3 hands the extractor channel-first images in [0, 1].
    space = gym.spaces.Dict({**space.spaces, "image": gym.spaces.Box(0.0, 1.0, (3, 115, 224), np.float32)})
    # The observation space does not say what obs["pressure"] is a fraction of: the extractor must be told.
    with pytest.raises(ValueError, match=r"does not carry: pass features_extractor_kwargs=\{'max_kpa'"):
        PerceptionExtractor(space, perception_model=str(pressure_model))
    for bad in (0.0, -100.0, float("nan"), True, "100"):
        with pytest.raises(ValueError, match=r"max_kpa must be the envs' maximum pressure"):
            PerceptionExtractor(space, perception_model=str(pressure_model), max_kpa=bad)
    ext = PerceptionExtractor(space, perception_model=str(pressure_model), max_kpa=100.0)
    batch = {k: torch.as_tensor(np.asarray(v, np.float32)[None]) for k, v in obs.items()}
    batch["image"] = torch.as_tensor(obs["image"].transpose(2, 0, 1)[None] / 255.0, dtype=torch.float32)
    with torch.no_grad():
        markers = ext(batch)[0, :9].numpy().reshape(3, 3) * 100.0
    expected = BendingPerception.load(pressure_model).predict(obs["image"], pressure_kpa=info["pressure_kpa"]).markers_mm
    np.testing.assert_allclose(markers, expected, atol=1e-3)
    with pytest.raises(ValueError, match="reads the chamber pressures"):
        PerceptionExtractor(gym.spaces.Dict({"image": space["image"]}), perception_model=str(pressure_model),
                            max_kpa=100.0)
    # A frame-only model needs no pressure scale.
    PerceptionExtractor(space, perception_model="loop-A")


def test_train_agent_gives_the_backbone_extractor_the_training_envs_pressure_scale(pressure_model):
    from stable_baselines3.common.env_util import make_vec_env

    import softfinger_env  # noqa: F401
    from agents.features import PerceptionExtractor
    from agents.training import _bind_extractor_max_kpa
    from softfinger_env import FingerConfig

    finger = FingerConfig().replace(chambers={"max_pressure_kpa": 80.0})
    env = make_vec_env("softfinger_env:SoftFingerReach-v0", n_envs=2,
                       env_kwargs={"obs_mode": "image", "finger_config": finger})
    try:
        kw = {"policy_kwargs": {"features_extractor_class": PerceptionExtractor,
                                "features_extractor_kwargs": {"perception_model": str(pressure_model)}}}
        _bind_extractor_max_kpa(kw, env)
        # The mirror setting is recorded as resolved (this test model's metadata: read once), so
        # the saved policy reads its images as it trained whatever a later default says.
        assert kw["policy_kwargs"]["features_extractor_kwargs"] == {"perception_model": str(pressure_model),
                                                                    "max_kpa": 80.0, "mirror_average": False}
        kw["policy_kwargs"]["features_extractor_kwargs"]["max_kpa"] = 100.0
        with pytest.raises(ValueError, match=r"max_kpa is 100.0 kPa, but the training envs' maximum pressure is 80 kPa"):
            _bind_extractor_max_kpa(kw, env)
        shipped = {"policy_kwargs": {"features_extractor_class": PerceptionExtractor,
                                     "features_extractor_kwargs": {"perception_model": "loop-AP72k", "max_kpa": 80.0}}}
        _bind_extractor_max_kpa(shipped, env)
        assert shipped["policy_kwargs"]["features_extractor_kwargs"]["mirror_average"] is True  # its metadata's
        other = {"policy_kwargs": {"net_arch": [8]}}
        _bind_extractor_max_kpa(other, env)  # another extractor: untouched
        assert other == {"policy_kwargs": {"net_arch": [8]}}
    finally:
        env.close()


def test_pressures_outside_the_trained_range_are_refused_where_they_enter(pressure_model):
    import gymnasium as gym

    import softfinger_env  # noqa: F401
    from softfinger_env import FingerConfig
    from softfinger_env.envs.perceived import make_perceived_vec

    from agents.features import PerceptionExtractor

    model = BendingPerception.load(pressure_model)
    # Trained on frames of the 0-100 kPa finger (its dataset.json), whatever its frames reached.
    assert model.metadata["pressure_input"]["range_kpa"] == [0.0, 100.0]
    assert model.pressure_range_kpa == (0.0, PRESSURE_SCALE_KPA)
    frame = np.zeros((115, 224, 3), np.uint8)
    # Within the range and its 2 % slack: read. Beyond: refused, naming the value and the chamber.
    model.predict(frame, pressure_kpa=np.array([0.0, 101.9, 50.0, -1.9]))
    with pytest.raises(ValueError, match=r"holds 150 kPa \(left chamber, frame 0\), outside the 0-100 kPa"):
        model.predict(frame, pressure_kpa=np.array([0.0, 0.0, 150.0, 0.0]))
    with pytest.raises(ValueError, match=r"holds -5 kPa \(up chamber, frame 1\)"):
        model.predict(np.stack([frame, frame]), pressure_kpa=np.array([[0.0] * 4, [-5.0, 0, 0, 0]]))
    # The ONNX Runtime path shares the check.
    with pytest.raises(ValueError, match="outside the 0-100 kPa"):
        OnnxCNN(model)(model.preprocess(frame[None]), np.array([[0.0, 0.0, 0.0, 0.5]]) * 1000)
    # A finger that can push beyond the model's range is refused when the env is made.
    finger = FingerConfig().replace(chambers={"max_pressure_kpa": 120.0})
    with pytest.raises(ValueError, match=r"maximum pressure is 120 kPa, but the perception model .* trained on 0-100 kPa"):
        gym.make("SoftFingerReach-v0", perception_model=str(pressure_model), finger_config=finger)
    with pytest.raises(ValueError, match=r"PerceivedVectorEnv: the finger's maximum pressure is 120 kPa"):
        make_perceived_vec("SoftFingerReach-v0", 2, vectorization_mode="sync", perception_model=str(pressure_model),
                           finger_config=finger)
    space = gym.spaces.Dict({"image": gym.spaces.Box(0.0, 1.0, (3, 115, 224), np.float32),
                             "pressure": gym.spaces.Box(0.0, 1.0, (4,), np.float32)})
    with pytest.raises(ValueError, match=r"PerceptionExtractor: the finger's maximum pressure is 150 kPa"):
        PerceptionExtractor(space, perception_model=str(pressure_model), max_kpa=150.0)
    # A frame-only model has no pressure range, and the finger's range does not concern it.
    gym.make("SoftFingerReach-v0", perception_model="loop-A", finger_config=finger).close()


def test_a_policy_saved_before_the_extractor_needed_max_kpa_loads_with_the_scale_it_assumed(pressure_model, tmp_path):
    """Before 0.14.0 PerceptionExtractor assumed 100 kPa when not told; a policy saved then
    has no max_kpa in its extractor keywords, and load_agent gives it that scale back."""
    import json
    import zipfile

    import gymnasium as gym
    from stable_baselines3 import SAC
    from stable_baselines3.common.save_util import data_to_json, json_to_data

    import softfinger_env  # noqa: F401
    from agents.features import PerceptionExtractor
    from agents.training import load_agent

    env = gym.make("SoftFingerReach-v0", obs_mode="image")
    model = SAC("MultiInputPolicy", env, buffer_size=10, learning_starts=10, batch_size=4, seed=0, device="cpu",
                policy_kwargs={"features_extractor_class": PerceptionExtractor,
                               "features_extractor_kwargs": {"perception_model": str(pressure_model), "max_kpa": 80.0}})
    env.close()
    path = tmp_path / "model.zip"
    model.save(path)
    with zipfile.ZipFile(path) as z:
        entries = {n: z.read(n) for n in z.namelist()}
    data = json_to_data(entries["data"].decode())
    del data["policy_kwargs"]["features_extractor_kwargs"]["max_kpa"]  # as 0.13.0 saved it
    entries["data"] = data_to_json(data).encode()
    with zipfile.ZipFile(path, "w") as z:
        for name, blob in entries.items():
            z.writestr(name, blob)
    (tmp_path / "model.json").write_text(json.dumps({"algo": "sac", "env_id": "SoftFingerReach-v0",
                                                     "env_kwargs": {"obs_mode": "image"}}))
    with pytest.raises(ValueError, match="does not carry"):
        SAC.load(path, device="cpu")
    loaded = load_agent(tmp_path)
    assert loaded.actor.features_extractor.pressure_gain == pytest.approx(100.0 / PRESSURE_SCALE_KPA)
    # One saved with max_kpa keeps its own.
    (tmp_path / "own").mkdir()
    model.save(tmp_path / "own" / "model.zip")
    (tmp_path / "own" / "model.json").write_text((tmp_path / "model.json").read_text())
    assert load_agent(tmp_path / "own").actor.features_extractor.pressure_gain == pytest.approx(80.0 / PRESSURE_SCALE_KPA)


def test_a_backbone_policy_saved_before_the_mirror_option_keeps_reading_each_image_once():
    from agents.features import PerceptionExtractor
    from agents.training import LEGACY_EXTRACTOR_MAX_KPA, _legacy_policy_kwargs

    def saved(**extractor):
        return {"net_arch": [8], "features_extractor_class": PerceptionExtractor, "features_extractor_kwargs": extractor}

    # 0.14.0-0.15.0: max_kpa recorded, mirror_average not: read once, as it trained.
    got = _legacy_policy_kwargs(saved(perception_model="loop-AP72k", max_kpa=90.0))
    assert got == {"policy_kwargs": saved(perception_model="loop-AP72k", max_kpa=90.0, mirror_average=False)}
    # Before 0.14.0 neither: the scale it assumed, and read once.
    got = _legacy_policy_kwargs(saved(perception_model="loop-A"))
    assert got["policy_kwargs"]["features_extractor_kwargs"] == {"perception_model": "loop-A", "max_kpa":
                                                                 LEGACY_EXTRACTOR_MAX_KPA, "mirror_average": False}
    # Saved by 0.16.0 with both: as saved.
    assert _legacy_policy_kwargs(saved(perception_model="loop-AP72k", max_kpa=90.0, mirror_average=True)) is None
    assert _legacy_policy_kwargs({"net_arch": [8]}) is None and _legacy_policy_kwargs(None) is None
