"""Mirror averaging: each frame read as it is and as its three mirror images, the four
readings mapped back to the frame's own pose and averaged."""

from __future__ import annotations

import gymnasium as gym
import numpy as np
import pytest
import torch

import softfinger_env  # noqa: F401
from perception.inference import MIRRORS, BendingPerception, mirror_averaged
from softfinger_env.envs.perceived import DEFAULT_PERCEPTION_MODEL, Perceiver


def _dot_reader(x, pressure_kpa):
    """A stand-in CNN that reads a pose off the frame: marker x and y from where the one
    bright pixel sits (columns right of centre: +x; rows below: +y) plus a tenth of the
    net pressure (right - left, down - up), the direction from the dot's side, a
    frame-dependent uncertainty and novelty. A mirror image of a frame is then the
    mirrored pose, as for the real finger."""
    arr = x.numpy() if isinstance(x, torch.Tensor) else np.asarray(x)
    n, _, h, w = arr.shape
    flat = arr[:, 0].reshape(n, -1).argmax(axis=1)
    row, col = np.divmod(flat, w)
    dx, dy = col - (w - 1) / 2, row - (h - 1) / 2
    if pressure_kpa is not None:
        up, down, left, right = np.asarray(pressure_kpa, dtype=np.float64).T
        dx, dy = dx + 0.1 * (right - left), dy + 0.1 * (down - up)
    markers = np.stack([dx, dy, np.full(n, 50.0)], axis=1)[:, None, :] * np.array([1.0, 2.0, 3.0])[None, :, None]
    probs = np.zeros((n, 4), np.float32)
    probs[np.arange(n), np.where(np.abs(dx) >= np.abs(dy), np.where(dx > 0, 3, 2), np.where(dy > 0, 1, 0))] = 1.0
    unc = np.abs(markers[:, :, 0]) / 10.0  # the same for a frame and its mirror images
    return probs, markers.astype(np.float32), unc, np.hypot(dx, dy)


@pytest.mark.parametrize("as_tensor", [True, False])
def test_each_mirror_image_maps_back_to_the_frames_own_pose(as_tensor):
    x = np.zeros((3, 1, 9, 12), np.float32)
    x[0, 0, 1, 10] = 1.0  # up and right
    x[1, 0, 7, 2] = 1.0  # down and left
    x[2, 0, 4, 3] = 1.0  # left
    pressure = np.array([[10.0, 0.0, 0.0, 60.0], [0.0, 30.0, 20.0, 0.0], [0.0, 0.0, 5.0, 0.0]])
    as_is = _dot_reader(x, pressure)
    seen = []

    def forward(v, p):
        seen.append(len(v))
        return _dot_reader(v, p)

    got = mirror_averaged(forward, torch.from_numpy(x) if as_tensor else x, pressure)
    assert seen == [12]  # one batch: the frames first, then their three mirror images
    for a, b, name in zip(got, as_is, ("probabilities", "markers", "uncertainty", "novelty")):
        np.testing.assert_allclose(a, b, atol=1e-5, err_msg=name)
    # right; down (the dot's 3 rows down plus 3 kPa net, against 3.5 columns left plus 2); left
    assert got[0].argmax(axis=1).tolist() == [3, 1, 2]


def test_without_pressures_and_with_one_frames_pressures():
    x = np.zeros((1, 1, 5, 6), np.float32)
    x[0, 0, 0, 5] = 1.0
    np.testing.assert_allclose(mirror_averaged(_dot_reader, x)[1], _dot_reader(x, None)[1])
    p = np.array([0.0, 0.0, 0.0, 40.0])  # (4,) for one frame, as predict takes it
    np.testing.assert_allclose(mirror_averaged(_dot_reader, x, p)[1], _dot_reader(x, p[None])[1], atol=1e-5)


def test_bad_input_is_refused_naming_its_own_frame_and_shape():
    model = BendingPerception.load("loop-AP48k")
    x = torch.zeros((3, 3, 115, 224))
    p = np.zeros((3, 4))
    p[2, 1] = 500.0  # frame 2's down chamber, above the range trained on
    with pytest.raises(ValueError, match=r"500 kPa \(down chamber, frame 2\)"):
        model.forward_full(x, p, mirror_average=True)
    with pytest.raises(ValueError, match=r"shape \(3, 4\), got float64 \(3, 3\)"):
        model.forward_full(x, np.zeros((3, 3)), mirror_average=True)
    with pytest.raises(ValueError, match=r"pass pressure_kpa, shape \(3, 4\)"):  # the frames' count, not 12
        model.forward_full(x, None, mirror_average=True)
    with pytest.raises(ValueError, match=r"with non-finite values"):
        model.forward_full(x, np.full((3, 4), np.nan), mirror_average=True)
    with pytest.raises(ValueError, match=r"reads the frame alone"):
        BendingPerception.load("loop-A").forward_full(x, np.zeros((3, 3)), mirror_average=True)
    with pytest.raises(ValueError, match=r"\(N, C, H, W\) and pressures \(N, 4\) to mirror, got \(3, 115, 224\)"):
        mirror_averaged(lambda v, p: None, np.zeros((3, 115, 224), np.float32))  # a reader that checks nothing


def test_the_average_of_four_disagreeing_readings_is_their_mean():
    """Where the views disagree (a reader that is not mirror-symmetric) the result is the
    plain mean of the four mapped-back readings."""
    x = np.zeros((1, 1, 5, 6), np.float32)
    x[0, 0, 1, 4] = 1.0

    def biased(v, p):
        probs, markers, unc, nov = _dot_reader(v, p)
        return probs, markers + np.float32(1.0), unc, nov  # +1 mm on every axis in every view

    got = mirror_averaged(biased, x)[1]
    base = _dot_reader(x, None)[1]
    # x: +1 as is and up-down, -1 mapped back from the two left-right flips; the same for y.
    np.testing.assert_allclose(got - base, np.broadcast_to([0.0, 0.0, 1.0], base.shape), atol=1e-6)
    assert MIRRORS[0] == (False, False) and len(set(MIRRORS)) == 4


@pytest.fixture(scope="module")
def rollout():
    """CNN views and what was true of a random-step rollout of the default env."""
    env = gym.make("SoftFingerReach-v0", obs_mode="image")
    obs, info = env.reset(seed=11)
    views, pressures, truths = [], [], []
    for a in np.random.default_rng(11).uniform(-1, 1, (40, 4)).astype(np.float32):
        obs, _, _, _, info = env.step(a)
        views.append(obs["image"])
        pressures.append(info["pressure_kpa"])
        truths.append(info["markers_true_mm"])
    env.close()
    return np.stack(views), np.stack(pressures), np.stack(truths)


def test_both_backends_mirror_average_the_same_and_the_shipped_model_reads_closer(rollout):
    views, pressures, truths = rollout
    torch_p = Perceiver("loop-AP48k", num_threads=1, backend="torch", mirror_average=True)
    onnx_p = Perceiver("loop-AP48k", num_threads=1, backend="onnxruntime", mirror_average=True)
    m_t, probs_t, unc_t, ok_t = torch_p(views, pressures)
    m_o, probs_o, unc_o, ok_o = onnx_p(views, pressures)
    np.testing.assert_allclose(m_o, m_t, atol=2e-3)
    np.testing.assert_allclose(probs_o, probs_t, atol=1e-4)
    np.testing.assert_allclose(unc_o, unc_t, rtol=1e-3, atol=1e-3)
    assert ok_t.all() and ok_o.all()
    model = BendingPerception.load("loop-AP48k")
    plain = model.predict(views, pressure_kpa=pressures).markers_mm
    averaged = model.predict(views, pressure_kpa=pressures, mirror_average=True).markers_mm
    np.testing.assert_allclose(averaged, m_t, atol=1e-4)
    err = {name: float(np.linalg.norm(m - truths, axis=-1).mean()) for name, m in (("plain", plain), ("mirror", averaged))}
    # Measured on these 40 frames (seed 11): the average reads closer than the frame alone.
    assert err["mirror"] < 0.9 * err["plain"], err


def test_the_environments_take_it_as_a_keyword_and_refuse_a_non_bool():
    """The perceived env reads what the Perceiver reads of the same rendered view (an
    image-mode env on the same seed renders it): mirror-averaged for the default model
    (loop-AP120k-bent) by default (its metadata), once with the keyword False."""
    action = np.array([0.5, -1.0, -1.0, 0.2], np.float32)
    seen = gym.make("SoftFingerReach-v0", obs_mode="image")
    seen.reset(seed=4)
    obs, _, _, _, truth = seen.step(action)
    seen.close()
    pressure = truth["pressure_kpa"][None]
    assert DEFAULT_PERCEPTION_MODEL == "loop-AP120k-bent"
    mirrored = Perceiver(DEFAULT_PERCEPTION_MODEL, 1, "torch", mirror_average=True)(obs["image"][None], pressure)[0][0]
    plain = Perceiver(DEFAULT_PERCEPTION_MODEL, 1, "torch", mirror_average=False)(obs["image"][None], pressure)[0][0]
    assert np.abs(mirrored - plain).max() > 0.01  # the two readings differ
    for kwargs, expected in (({}, mirrored), ({"perception_mirror_average": False}, plain),
                             ({"perception_mirror_average": True}, mirrored)):
        env = gym.make("SoftFingerReach-v0", perception_backend="torch", **kwargs)
        env.reset(seed=4)
        _, _, _, _, info = env.step(action)
        env.close()
        np.testing.assert_allclose(info["markers_pred_mm"], expected, atol=1e-4, err_msg=str(kwargs))
    with pytest.raises(ValueError, match=r"perception_mirror_average must be True, False or None .*got 'yes'"):
        gym.make("SoftFingerReach-v0", perception_mirror_average="yes")


def test_each_model_is_read_as_its_metadata_says_unless_told():
    from softfinger_env.envs.perceived import resolve_mirror_average

    assert BendingPerception.load("loop-AP48k").mirror_average_default is True
    assert BendingPerception.load("loop-AP72k").mirror_average_default is True
    assert BendingPerception.load("loop-AP120k-bent").mirror_average_default is True
    assert BendingPerception.load("loop-AP120k-slim").mirror_average_default is True
    assert BendingPerception.load("loop-A").mirror_average_default is False
    assert (Perceiver("loop-AP48k").mirror_average, Perceiver("loop-A").mirror_average) == (True, False)
    assert Perceiver("loop-A", mirror_average=True).mirror_average is True
    assert [resolve_mirror_average(m, None) for m in ("loop-AP120k-bent", "loop-AP72k", "loop-AP48k", "loop-AP", "loop-A",
                                                      "default-B")] == [True, True, True, False, False, False]
    assert resolve_mirror_average("loop-AP48k", False) is False


def test_runs_record_it_and_runs_of_earlier_versions_read_each_frame_once(tmp_path):
    from agents.training import resolve_agent, resolve_config, trained_env_kwargs, with_legacy_perception

    # A new run records the bool its perception resolves to.
    assert resolve_config("sac")["env_kwargs"]["perception_mirror_average"] is True
    assert resolve_config("sac", env_kwargs={"perception_model": "loop-A"})["env_kwargs"]["perception_mirror_average"] is False
    assert resolve_config("sac", env_kwargs={"perception_mirror_average": False})["env_kwargs"]["perception_mirror_average"] is False
    assert "perception_mirror_average" not in resolve_config("sac", obs_mode="state")["env_kwargs"]
    # Metadata older than the keyword: read once (and older than perception_model: loop-A).
    assert with_legacy_perception({"obs_mode": "perception", "perception_model": "loop-AP48k"}) == {
        "obs_mode": "perception", "perception_model": "loop-AP48k", "perception_mirror_average": False}
    assert with_legacy_perception({}) == {"perception_model": "loop-A", "perception_mirror_average": False}
    assert with_legacy_perception({"obs_mode": "state"}) == {"obs_mode": "state"}
    assert trained_env_kwargs({"env_kwargs": {"randomize": True}}) == {"perception_model": "loop-A", "perception_mirror_average": False}
    assert resolve_agent("sac-reach-perception")[1]["env_kwargs"]["perception_mirror_average"] is False
    # A finished run of an earlier version says it is finished; resuming one names the keyword to give.
    cfg = resolve_config("sac", n_timesteps=10)
    cfg["env_kwargs"].pop("perception_mirror_average")  # as 0.13.0 wrote run.json
    _an_earlier_run(tmp_path, cfg, r"made before these keys were recorded: to resume it, give its values "
                                   r"\(--env-kwarg perception_mirror_average=false\)",
                    {"n_timesteps": 20})  # a real difference is still refused


def _an_earlier_run(tmp_path, cfg, resume_hint, other):
    """A run folder of `cfg` as an earlier version wrote it: resuming it under today's
    defaults names `resume_hint`; once finished, it says so; `other` keywords make
    another run, refused."""
    import json

    from agents.training import train_agent

    (tmp_path / "run.json").write_text(json.dumps(cfg))
    with pytest.raises(ValueError, match=resume_hint):
        train_agent(tmp_path, "sac", n_timesteps=10, progress_bar=False, say=lambda line: None)
    (tmp_path / "model.zip").write_bytes(b"")
    (tmp_path / "model.json").write_text(json.dumps({"final_eval": {"success_rate": 0.5, "marker_error_median_mm": 1.0}}))
    said = []
    train_agent(tmp_path, "sac", n_timesteps=10, progress_bar=False, say=said.append)
    assert "already finished" in said[0]
    with pytest.raises(ValueError, match="choose another --out"):
        train_agent(tmp_path, "sac", **{"n_timesteps": 10, **other}, progress_bar=False, say=said.append)


def test_a_run_made_under_the_earlier_default_model_is_finished_or_names_how_to_resume(tmp_path):
    """0.14.0 recorded perception_model="loop-AP48k" (then the default); under 0.15.0's
    default the same command finds a finished run finished and names the keyword that
    resumes an unfinished one, instead of calling it another run."""
    from agents.training import resolve_config

    cfg = resolve_config("sac", n_timesteps=10, env_kwargs={"perception_model": "loop-AP48k"})
    assert cfg["env_kwargs"]["perception_mirror_average"] is True
    _an_earlier_run(tmp_path, cfg, r"made under earlier defaults: to resume it, give its values "
                                   r"\(--env-kwarg perception_model=\"loop-AP48k\"\)",
                    {"env_kwargs": {"perception_model": "loop-A"}})  # a model asked for by name is another run


@pytest.mark.parametrize("recorded, now", [
    (("loop-AP48k", True), {"perception_model": "loop-AP72k"}),  # the new model asked for by name
    (("loop-AP48k", True), {"perception_mirror_average": False}),  # another reading asked for
    (("loop-A", False), {"perception_model": "loop-A", "perception_mirror_average": True}),
    (("loop-AP48k", False), {"perception_model": "loop-AP48k"}),  # read once on purpose then
    (("loop-A", False), {}),  # a model that was never the default
])
def test_a_finished_run_is_another_run_when_it_differs_by_more_than_the_default(tmp_path, recorded, now):
    import json

    from agents.training import resolve_config, train_agent

    model, mirror = recorded
    cfg = resolve_config("sac", n_timesteps=10, env_kwargs={"perception_model": model,
                                                             "perception_mirror_average": mirror})
    (tmp_path / "run.json").write_text(json.dumps(cfg))
    (tmp_path / "model.zip").write_bytes(b"")
    (tmp_path / "model.json").write_text(json.dumps({"final_eval": {"success_rate": 0.5, "marker_error_median_mm": 1.0}}))
    with pytest.raises(ValueError, match="choose another --out"):
        train_agent(tmp_path, "sac", n_timesteps=10, env_kwargs=now, progress_bar=False, say=lambda line: None)
