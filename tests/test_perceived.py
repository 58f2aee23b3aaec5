"""The perceived observation: the CNN in the loop, in one environment and batched across
Gymnasium and Stable-Baselines3 vector environments."""

from __future__ import annotations

import gymnasium as gym
import numpy as np
import pytest

import softfinger_env  # noqa: F401
from perception.checkpoint import CheckpointError
from perception.inference import BendingPerception
from softfinger_env.envs.perceived import Perceiver, make_perceived_vec

ACTIONS = np.random.default_rng(0).uniform(-1, 1, (12, 4)).astype(np.float32)


def _single_rollout(env_id: str, seed: int, n: int, **kw):
    env = gym.make(env_id, obs_mode="perception", **kw)
    obs, info = env.reset(seed=seed)
    out = [(obs, info)]
    for a in ACTIONS[:n]:
        obs, _, _, _, info = env.step(a)
        out.append((obs, info))
    env.close()
    return out


@pytest.mark.parametrize("name", ["loop-A", "default-B"])
def test_perceived_markers_are_the_cnns_on_the_rendered_view_with_the_state_modes_scaling(name):
    env = gym.make("SoftFingerReach-v0", obs_mode="perception", perception_model=name)
    env.reset(seed=1)
    model = BendingPerception.load(name)
    for a in ACTIONS[:6]:
        obs, _, _, _, info = env.step(a)
        # The envs read each model as its metadata says (these two: once).
        pred = model.predict(env.unwrapped.sim.render_embedded_cnn(), mirror_average=model.mirror_average_default)
        np.testing.assert_allclose(obs["markers"], pred.markers_mm.ravel() / 100.0, atol=1e-6)
        np.testing.assert_allclose(obs["direction_probs"], pred.probabilities, atol=1e-6)
        np.testing.assert_allclose(info["markers_pred_mm"], pred.markers_mm, atol=1e-4)
        assert info["direction_pred"] == pred.direction
        err = np.linalg.norm(info["markers_pred_mm"] - info["markers_true_mm"], axis=1).mean()
        assert info["perception_error_mm"] == pytest.approx(err, abs=1e-9)
    # Same key, scale and frame as the state mode: at rest (well inside the model's
    # training distribution) the two observations agree to a fraction of a millimetre.
    p_obs, _ = env.reset(seed=2)
    state = gym.make("SoftFingerReach-v0", obs_mode="state")
    s_obs, _ = state.reset(seed=2)
    np.testing.assert_allclose(p_obs["markers"], s_obs["markers"], atol=0.005)  # 0.5 mm
    np.testing.assert_array_equal(p_obs["target"], s_obs["target"])
    assert set(obs) == {"target", "pressure", "markers", "direction_probs"} | ({"uncertainty"} if model.has_uncertainty else set())
    env.close()
    state.close()


def test_perception_mode_is_deterministic_and_a_bad_model_is_named():
    a, b = _single_rollout("SoftFingerTrack-v0", 3, 5), _single_rollout("SoftFingerTrack-v0", 3, 5)
    for (oa, ia), (ob, ib) in zip(a, b):
        for k in oa:
            np.testing.assert_array_equal(oa[k], ob[k])
        assert ia["perception_error_mm"] == ib["perception_error_mm"]
    with pytest.raises(CheckpointError, match="no-such-model"):
        gym.make("SoftFingerReach-v0", obs_mode="perception", perception_model="no-such-model")
    with pytest.raises(ValueError, match="perception_threads"):
        Perceiver("default-B", num_threads=-1)


def test_gymnasium_vector_env_runs_one_forward_per_step_and_matches_the_single_env(monkeypatch):
    seeds = [11, 12, 13]
    venv = make_perceived_vec("SoftFingerTrack-v0", num_envs=3, vectorization_mode="sync", trajectory="circle")
    sizes = []
    forward = Perceiver.read  # every path reads through it (`__call__` too)

    def counting(self, images, pressure_kpa=None):
        sizes.append(len(images))
        return forward(self, images, pressure_kpa)

    monkeypatch.setattr(Perceiver, "read", counting)
    assert venv.single_observation_space == gym.make("SoftFingerTrack-v0", obs_mode="perception").observation_space
    obs, info = venv.reset(seed=seeds)
    batched = [(obs, info)]
    for a in ACTIONS[:5]:
        obs, _, _, _, info = venv.step(np.stack([a] * 3))
        batched.append((obs, info))
    venv.close()
    monkeypatch.undo()
    assert sizes == [3] * 6  # one batched forward per reset and step
    for i, seed in enumerate(seeds):
        single = _single_rollout("SoftFingerTrack-v0", seed, 5, trajectory="circle")
        for (vo, vi), (so, si) in zip(batched, single):
            for k in so:
                np.testing.assert_allclose(vo[k][i], so[k], atol=1e-5, err_msg=k)
            assert vi["direction_pred"][i] == si["direction_pred"]
            assert vi["perception_error_mm"][i] == pytest.approx(si["perception_error_mm"], abs=1e-3)
            assert vi["_perception_error_mm"][i]


@pytest.mark.slow
def test_async_gymnasium_workers_render_and_the_main_process_perceives():
    venv = make_perceived_vec("SoftFingerReach-v0", num_envs=2)  # async, forkserver workers
    obs, info = venv.reset(seed=[0, 1])
    obs, reward, *_ , info = venv.step(np.zeros((2, 4), np.float32))
    assert obs["markers"].shape == (2, 9) and obs["direction_probs"].shape == (2, 4) and reward.shape == (2,)
    assert np.all(info["perception_error_mm"] < 5.0)
    venv.close()
    with pytest.raises(ValueError, match="obs_mode"):
        make_perceived_vec("SoftFingerReach-v0", num_envs=1, obs_mode="state")


@pytest.mark.slow
def test_sb3_vec_env_matches_the_single_env_perceives_terminal_observations_and_trains():
    from stable_baselines3 import PPO
    from stable_baselines3.common.vec_env import DummyVecEnv

    from agents.vec_env import make_perceived_sb3_vec

    venv = make_perceived_sb3_vec("SoftFingerReach-v0", n_envs=2, seed=5, vec_env_cls=DummyVecEnv)
    obs = venv.reset()
    single = gym.make("SoftFingerReach-v0", obs_mode="perception")
    s_obs, _ = single.reset(seed=5)  # make_vec_env seeds env i with seed + i
    for k in s_obs:
        np.testing.assert_allclose(obs[k][0], s_obs[k], atol=1e-5, err_msg=k)
    steps = 0
    while True:
        obs, _, dones, infos = venv.step(np.zeros((2, 4), np.float32))
        s_obs, _, _, trunc, s_info = single.step(np.zeros(4, np.float32))
        steps += 1
        if dones[0]:
            break
        np.testing.assert_allclose(obs["markers"][0], s_obs["markers"], atol=1e-5)
        assert infos[0]["perception_error_mm"] == pytest.approx(s_info["perception_error_mm"], abs=1e-3)
    assert steps == 91 and trunc
    last = infos[0]["terminal_observation"]
    assert set(last) == {"target", "pressure", "markers", "direction_probs", "uncertainty"}  # loop-AP72k, the default, has the uncertainty head
    np.testing.assert_allclose(last["markers"], s_obs["markers"], atol=1e-5)
    assert infos[0]["perception_error_mm"] == pytest.approx(s_info["perception_error_mm"], abs=1e-3)
    venv.close()
    single.close()

    sub = make_perceived_sb3_vec("SoftFingerReach-v0", n_envs=2, seed=0)  # SubprocVecEnv, forkserver
    model = PPO("MultiInputPolicy", sub, n_steps=32, batch_size=32, n_epochs=1, seed=0, device="cpu")
    model.learn(64)
    action, _ = model.predict(sub.reset(), deterministic=True)
    assert action.shape == (2, 4)
    sub.close()


def test_rollout_evaluation_measures_the_states_controllers_visit(tmp_path):
    from agents.perception_eval import ROLLOUT_POLICIES, evaluate_rollouts, plot_heatmap, rollout_frames

    frames = rollout_frames(1, seed=7, randomize=True, frame_stride=6)
    n = len(frames.images)
    assert set(frames.policy) == set(ROLLOUT_POLICIES) and n == len(frames.markers_mm) == len(frames.net_command)
    assert np.abs(frames.net_command).max() <= 1.0 + 1e-9 and len(set(frames.lighting)) >= 2
    model = BendingPerception.load("default-B")
    result = evaluate_rollouts(model, frames)
    pred = model.predict(frames.images).markers_mm
    err = np.linalg.norm(pred - frames.markers_mm, axis=-1)
    assert result["overall"]["mean_mm"] == pytest.approx(err.mean(), rel=1e-5)
    assert result["overall"]["max_mm"] == pytest.approx(err.max(), rel=1e-5)
    assert sum(map(sum, result["heatmap"]["frames"])) == n
    assert sum(v["n"] for v in result["per_policy"].values()) == n
    plot_heatmap(result, tmp_path / "h.png")
    assert (tmp_path / "h.png").stat().st_size > 5000


def test_importing_softfinger_env_loads_no_torch_and_same_step_autoreset_is_refused():
    import subprocess
    import sys

    code = "import sys, softfinger_env, gymnasium as gym; gym.make('SoftFingerReach-v0', obs_mode='image'); print('torch' in sys.modules)"
    assert subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True).stdout.strip() == "False"
    with pytest.raises(ValueError, match="NEXT_STEP"):
        make_perceived_vec("SoftFingerReach-v0", num_envs=1, vectorization_mode="sync",
                           vector_kwargs={"autoreset_mode": gym.vector.AutoresetMode.SAME_STEP})


@pytest.mark.slow
def test_a_dead_worker_is_named_and_closing_does_not_hang():
    import os
    import signal
    import time

    venv = make_perceived_vec("SoftFingerReach-v0", num_envs=2)
    venv.reset(seed=0)
    worker = venv.env.unwrapped.processes[1]
    os.kill(worker.pid, signal.SIGKILL)
    worker.join(timeout=30)  # dead before the step (a fixed sleep raced a loaded machine)
    with pytest.raises(RuntimeError, match=r"worker 1 \(exit code -9, killed by signal 9\)"):
        venv.step(np.zeros((2, 4), np.float32))
    t0 = time.perf_counter()
    venv.close()
    assert time.perf_counter() - t0 < 30


def test_a_non_finite_cnn_output_stays_inside_the_observation_space_and_is_flagged():
    p = Perceiver("loop-A")
    markers = np.array([[np.nan, 0.0, 40.0], [0.0, np.inf, 70.0], [0.0, 0.0, -np.inf]])
    probs = np.array([np.nan, 0.5, 0.5, 0.0], np.float32)
    obs = p.observation(markers, probs, np.array([np.nan, 1.0, 1.0]))
    space = gym.make("SoftFingerReach-v0").observation_space
    for key, value in obs.items():
        assert space[key].contains(value), key
    np.testing.assert_array_equal(obs["markers"], np.array([0, 0, 0.4, 0, 1.2, 0.7, 0, 0, -1.2], np.float32))
    info = Perceiver.info(markers, probs, np.zeros((3, 3)), np.array([np.nan, 1.0, 1.0]))
    assert info["perception_plausible"] is False and np.isnan(info["markers_pred_mm"][0, 0])


def test_a_frame_the_cnn_cannot_read_is_flagged_in_info_on_every_path(monkeypatch):
    """A dead camera (a black view) gives markers that fit the finger, so only the frame
    itself can flag it: single env, Gymnasium vector env and SB3 VecEnv all say so."""
    from agents.vec_env import make_perceived_sb3_vec
    from softfinger_env.envs.perceived import make_perceived_vec
    from softfinger_env.sim.finger import FingerSim

    p = Perceiver("loop-A")
    view = gym.make("SoftFingerReach-v0", obs_mode="image")
    obs, _ = view.reset(seed=0)
    view.close()
    ok = p(np.stack([obs["image"], np.zeros_like(obs["image"])]))[3]
    assert ok.tolist() == [True, False]
    monkeypatch.setattr(FingerSim, "render_embedded_cnn", lambda self: np.zeros((115, 224, 3), np.uint8))
    env = gym.make("SoftFingerReach-v0")
    env.reset(seed=0)
    _, _, _, _, info = env.step(np.zeros(4, np.float32))
    assert info["perception_plausible"] is False
    env.close()
    venv = make_perceived_vec("SoftFingerReach-v0", num_envs=2, vectorization_mode="sync")
    venv.reset(seed=0)
    _, _, _, _, info = venv.step(np.zeros((2, 4), np.float32))
    assert info["perception_plausible"].tolist() == [False, False]
    venv.close()
    from stable_baselines3.common.vec_env import DummyVecEnv

    sb3 = make_perceived_sb3_vec("SoftFingerReach-v0", n_envs=2, vec_env_cls=DummyVecEnv)
    sb3.reset()
    sb3.step_async(np.zeros((2, 4), np.float32))
    _, _, _, infos = sb3.step_wait()
    assert [i["perception_plausible"] for i in infos] == [False, False]
    sb3.close()


def test_latency_times_preprocessing_and_the_cnn_apart_and_together():
    import time

    from agents.perception_eval import latency

    class Slow:  # preprocessing takes 2 ms a frame, the CNN 4 ms
        def preprocess(self, frames):
            time.sleep(0.002)
            return frames

        def forward(self, x):
            time.sleep(0.004)

    out = latency(Slow(), np.zeros((3, 4, 4, 3), np.uint8), repeats=7, batched=False)
    assert out["frames"] == 7 and "batched_frames_per_s" not in out
    assert 2.0 <= out["preprocess_median_ms"] < out["cnn_median_ms"] and out["cnn_median_ms"] >= 4.0
    assert out["total_median_ms"] >= 6.0 and out["one_thread_ms_per_frame_median"] == out["total_median_ms"]
    assert out["preprocess_p5_ms"] <= out["preprocess_median_ms"] <= out["preprocess_p95_ms"]
    assert latency(Slow(), np.zeros((3, 4, 4, 3), np.uint8), repeats=None, batch_size=2)["frames"] == 3
    with pytest.raises(ValueError, match="at least one frame"):
        latency(Slow(), np.zeros((0, 4, 4, 3), np.uint8))
