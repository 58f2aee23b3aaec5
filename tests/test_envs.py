"""Gymnasium environments: API conventions, determinism, rewards, targets, disturbances, rendering."""

from __future__ import annotations

import inspect
import pickle
import warnings

import gymnasium as gym
import numpy as np
import pytest

import softfinger_env  # noqa: F401  (registers the ids)
from softfinger_env.envs import SoftFingerReachEnv, SoftFingerTrackEnv

IDS = ("SoftFingerReach-v0", "SoftFingerTrack-v0")
MODES = ("state", "image", "boundary", "perception")


@pytest.mark.parametrize("env_id", IDS)
@pytest.mark.parametrize("mode", MODES)
def test_gymnasium_and_sb3_checkers_pass_without_warnings(env_id, mode):
    from gymnasium.utils.env_checker import check_env
    from stable_baselines3.common.env_checker import check_env as sb3_check_env

    env = gym.make(env_id, obs_mode=mode)
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        check_env(env.unwrapped)
        sb3_check_env(env.unwrapped)
    env.close()
    assert [str(w.message) for w in caught] == []


def _rollout(env_id, mode, seed, steps=12, **kw):
    env = gym.make(env_id, obs_mode=mode, **kw)
    obs, info = env.reset(seed=seed)
    rng = np.random.default_rng(seed)
    out = [(obs, 0.0, info)]
    for _ in range(steps):
        obs, r, term, trunc, info = env.step(rng.uniform(-1, 1, 4).astype(np.float32))
        out.append((obs, r, info))
    env.close()
    return out


def _assert_same(a, b):
    assert type(a) is type(b)
    if isinstance(a, dict):
        assert a.keys() == b.keys()
        for k in a:
            _assert_same(a[k], b[k])
    elif isinstance(a, (tuple, list)):
        assert len(a) == len(b)
        for x, y in zip(a, b):
            _assert_same(x, y)
    elif isinstance(a, np.ndarray):
        np.testing.assert_array_equal(a, b)
    else:
        assert a == b


@pytest.mark.parametrize("env_id", IDS)
@pytest.mark.parametrize("mode", ["state", "image"])
def test_same_seed_gives_identical_observations_rewards_and_infos(env_id, mode):
    kw = {"lighting": "random", "camera_noise_std": 2.0} if mode == "image" else {}
    a, b = _rollout(env_id, mode, 5, **kw), _rollout(env_id, mode, 5, **kw)
    for x, y in zip(a, b):
        _assert_same(x, y)
    c = _rollout(env_id, mode, 6, **kw)
    assert not np.array_equal(np.array([o["target"] for o, _, _ in a]), np.array([o["target"] for o, _, _ in c]))


def test_observations_do_not_share_memory_and_are_not_constant():
    env = gym.make("SoftFingerReach-v0", obs_mode="image")
    obs, _ = env.reset(seed=0)
    prev = obs
    changed = {k: False for k in obs}
    for _ in range(5):
        obs, *_ = env.step(np.array([1, -1, -1, -1], np.float32))
        for k in obs:
            assert not np.shares_memory(obs[k], prev[k]), k
            changed[k] |= not np.array_equal(obs[k], prev[k])
        prev = obs
    env.close()
    # The target holds still within a Reach episode; image and pressure must move.
    assert changed["image"] and changed["pressure"]


def test_targets_differ_between_episodes_and_initial_state_can_be_random():
    env = gym.make("SoftFingerReach-v0", obs_mode="state")  # the true markers show the random start
    targets = [env.reset(seed=s)[0]["target"] for s in range(4)]
    assert len({t.tobytes() for t in targets}) == 4
    obs, _ = env.reset(seed=0, options={"initial": "random"})
    assert np.abs(obs["markers"]).sum() > np.abs(env.reset(seed=0)[0]["markers"]).sum() + 0.01
    with pytest.raises(ValueError, match="initial"):
        env.reset(options={"initial": "bent"})
    env.close()


@pytest.mark.parametrize("env_id", IDS)
def test_reward_terms_add_up_to_the_reward(env_id):
    env = gym.make(env_id, ctrl_cost_weight=0.05)
    env.reset(seed=1)
    rng = np.random.default_rng(1)
    for _ in range(10):
        _, r, _, _, info = env.step(rng.uniform(-1, 1, 4).astype(np.float32))
        assert r == pytest.approx(info["reward_marker"] + info["reward_ctrl"], abs=1e-12)
        assert info["reward_marker"] == pytest.approx(-info["marker_error_mm"] / 10.0)
        assert info["reward_ctrl"] < 0
    env.close()


def test_every_reach_target_is_reachable_by_its_own_pressures():
    env = gym.make("SoftFingerReach-v0")
    for seed in range(3):
        env.reset(seed=seed)
        target = env.unwrapped.target
        action = (target.pressure_kpa / env.unwrapped.max_kpa * 2 - 1).astype(np.float32)
        for _ in range(60):
            _, _, _, _, info = env.step(action)
        assert info["is_success"] and info["marker_error_mm"] < 0.05, info["marker_error_mm"]
        assert info["shape_error_mm"] < 0.05
    env.close()


@pytest.mark.parametrize("trajectory", ["sweep", "star", "circle", "random_walk"])
def test_track_targets_move_and_replaying_their_pressures_tracks_them_exactly(trajectory):
    env = gym.make("SoftFingerTrack-v0", trajectory=trajectory)
    env.reset(seed=2)
    u = env.unwrapped
    path = u.path
    starts, errors = [], []
    for _ in range(90):
        p = path(u.sim.time_s)
        obs, _, _, _, info = env.step((p / u.max_kpa * 2 - 1).astype(np.float32))
        starts.append(obs["target"].copy())
        errors.append(info["marker_error_mm"])
    env.close()
    travel = np.abs(np.diff(np.array(starts), axis=0)).sum()
    assert travel > 0.3, trajectory  # the target moves
    assert max(errors) < 1e-6  # and the same pressures reach it: the shadow is the same finger


def test_unknown_trajectory_and_bad_keywords_are_rejected():
    with pytest.raises(ValueError, match="trajectory"):
        gym.make("SoftFingerTrack-v0", trajectory="zigzag")
    with pytest.raises(ValueError, match="obs_mode"):
        gym.make("SoftFingerReach-v0", obs_mode="depth")
    with pytest.raises(ValueError, match="lighting"):
        gym.make("SoftFingerReach-v0", lighting="dim")
    with pytest.raises(ValueError, match="push"):
        gym.make("SoftFingerReach-v0", push=(1.0,))


def test_bad_actions_are_rejected_with_their_shape_and_dtype():
    env = gym.make("SoftFingerReach-v0")
    env.reset(seed=0)
    bads = [np.zeros(3, np.float32), np.array([0, np.nan, 0, 0], np.float32), np.zeros((4, 1), np.float32),
            np.zeros((2, 2), np.float32), np.zeros(4, bool), np.zeros(4, complex), "up"]
    for bad in bads:
        with pytest.raises(ValueError, match=r"shape \(4,\) of finite real numbers.*clipped"):
            env.step(bad)
    _, _, _, _, info = env.step(np.array([3.0, -7.0, 0, 0]))  # out of range: clipped, as documented
    assert info["pressure_kpa"][0] > 0 and info["pressure_kpa"][1] == 0
    env.step(np.array([1, 0, 0, -1]))  # integers are numbers too
    env.close()


def test_settings_the_model_cannot_hold_are_refused_when_the_env_is_made():
    for kw, match in (({"stiffness_scale": 10.0}, "stiffness scale must be in"), ({"stiffness_scale": 1e-3}, "stiffness scale"),
                      ({"tip_payload_g": 1e5}, "tip payload must be in"), ({"control_hz": 2000.0}, "control_hz"),
                      ({"control_hz": 700.0}, "nearest rate"), ({"render_size": (2000, 100)}, "render_size"),
                      ({"render_size": "big"}, "render_size")):
        with pytest.raises(ValueError, match=match):
            gym.make("SoftFingerReach-v0", **kw)
    from softfinger_env import Push

    with pytest.raises(ValueError, match="duration_s > 0"):
        Push(force_n=(0.0, 0.1), start_s=0.0, duration_s=-1.0)
    with pytest.raises(ValueError, match="finite"):
        Push((np.inf, 0.0), 0.0, 1.0)


def test_a_closed_env_refuses_to_step_reset_or_render():
    env = gym.make("SoftFingerReach-v0", render_mode="rgb_array")
    env.reset(seed=0)
    env.close()
    env.close()
    for call in (lambda: env.unwrapped.step(np.zeros(4, np.float32)), lambda: env.unwrapped.reset(seed=0),
                 env.unwrapped.render, env.unwrapped.render_embedded):
        with pytest.raises(RuntimeError, match="closed environment"):
            call()


def test_payload_stiffness_push_lighting_and_noise_change_what_happens():
    def final(**kw):
        env = gym.make("SoftFingerReach-v0", obs_mode="image", **kw)
        env.reset(seed=0)
        for _ in range(30):
            obs, _, _, _, info = env.step(np.array([-1, -1, -1, 0.0], np.float32))
        env.close()
        return obs, info

    base_obs, base = final()
    _, heavy = final(tip_payload_g=10.0)
    _, soft = final(stiffness_scale=0.7)
    _, pushed = final(push={"force_n": (0.0, 0.05), "start_s": 0.5, "duration_s": 5.0})
    dark_obs, _ = final(lighting="dark")
    noisy_obs, _ = final(camera_noise_std=5.0)
    assert heavy["markers_true_mm"][2, 2] > base["markers_true_mm"][2, 2] + 1.0
    assert soft["bend_angle_deg"] > base["bend_angle_deg"] + 3.0
    assert pushed["markers_true_mm"][2, 1] > base["markers_true_mm"][2, 1] + 3.0
    assert dark_obs["image"].mean() < base_obs["image"].mean() - 20
    assert np.abs(noisy_obs["image"].astype(int) - base_obs["image"]).mean() > 2


def test_info_holds_the_documented_keys():
    env = gym.make("SoftFingerReach-v0")  # the default: perceived, through loop-A
    _, info = env.reset(seed=0)
    _, _, _, _, info = env.step(env.action_space.sample())
    for key, shape in (("markers_pred_mm", (3, 3)), ("perception_uncertainty_mm", (3,))):
        assert info[key].shape == shape
    assert isinstance(info["perception_error_mm"], float) and isinstance(info["perception_plausible"], bool)
    assert info["direction_pred"] in ("up", "down", "left", "right")
    for key, shape in (("markers_true_mm", (3, 3)), ("target_markers_mm", (3, 3)), ("pressure_kpa", (4,))):
        assert info[key].shape == shape
    for key in ("tip_error_mm", "marker_error_mm", "shape_error_mm", "bend_angle_deg"):
        assert isinstance(info[key], float)
    assert info["direction_true"] in ("up", "down", "left", "right", "none")
    assert isinstance(info["is_success"], bool)
    env.close()


def test_truncation_comes_from_the_registered_time_limit():
    env = gym.make("SoftFingerReach-v0")
    env.reset(seed=0)
    steps, trunc = 0, False
    while not trunc:
        _, _, term, trunc, _ = env.step(env.action_space.sample())
        steps += 1
        assert not term
    assert steps == 91 and steps * env.unwrapped.control_dt_s == pytest.approx(3.0, abs=0.01)
    env.close()


def test_terminate_on_success_ends_the_episode():
    env = gym.make("SoftFingerReach-v0", terminate_on_success=True)
    env.reset(seed=0)
    action = (env.unwrapped.target.pressure_kpa / env.unwrapped.max_kpa * 2 - 1).astype(np.float32)
    for _ in range(91):
        _, _, term, trunc, info = env.step(action)
        if term:
            break
    assert term and info["is_success"]
    env.close()


def test_pickled_env_steps_on_and_close_twice_is_safe():
    env = gym.make("SoftFingerTrack-v0", obs_mode="image", trajectory="circle")
    env.reset(seed=0)
    env.step(env.action_space.sample())
    clone = pickle.loads(pickle.dumps(env))
    a = np.array([0.1, -1, 0.3, -1], np.float32)
    o1, r1, *_ = env.step(a)
    o2, r2, *_ = clone.step(a)
    np.testing.assert_array_equal(o1["image"], o2["image"])
    assert r1 == r2
    for e in (env, clone):
        e.close()
        e.close()


def test_rgb_array_frames_and_the_raw_embedded_image():
    env = gym.make("SoftFingerReach-v0", obs_mode="boundary", render_mode="rgb_array", render_size=(320, 240))
    env.reset(seed=0)
    env.step(np.array([1, -1, -1, -1], np.float32))
    frame = env.render()
    assert frame.shape == (240, 320, 3) and frame.dtype == np.uint8 and frame.std() > 5
    raw = env.unwrapped.render_embedded()
    assert raw.shape == (480, 640, 3) and raw.dtype == np.uint8
    env.close()


def test_human_rendering_without_a_display_fails_clearly(monkeypatch):
    monkeypatch.delenv("DISPLAY", raising=False)
    monkeypatch.delenv("WAYLAND_DISPLAY", raising=False)
    with pytest.raises(RuntimeError, match="needs a display"):
        SoftFingerReachEnv(render_mode="human")
    # gym.make too: no pygame wrapper put in between, whose error would come only at render().
    for env_id in IDS:
        with pytest.raises(RuntimeError, match="needs a display"):
            gym.make(env_id, render_mode="human")
    # ... while the modes Gymnasium emulates still work through make.
    env = gym.make("SoftFingerReach-v0", render_mode="rgb_array_list")
    env.reset(seed=0)
    env.step(np.zeros(4, np.float32))
    frames = env.render()
    assert isinstance(frames, list) and len(frames) == 2 and frames[0].shape == (480, 640, 3)
    env.close()


@pytest.mark.slow
def test_vector_envs_run_several_copies():
    from stable_baselines3.common.env_util import make_vec_env
    from stable_baselines3.common.vec_env import SubprocVecEnv

    venv = gym.make_vec("SoftFingerReach-v0", num_envs=3, vectorization_mode="sync", obs_mode="image")
    obs, _ = venv.reset(seed=0)
    assert obs["image"].shape == (3, 115, 224, 3)
    obs, r, *_ = venv.step(venv.action_space.sample())
    assert r.shape == (3,)
    venv.close()
    # "module:id" makes a fresh worker process import (and so register) softfinger_env.
    sb3 = make_vec_env("softfinger_env:SoftFingerTrack-v0", n_envs=2, seed=0, vec_env_cls=SubprocVecEnv,
                       vec_env_kwargs={"start_method": "forkserver"}, env_kwargs={"obs_mode": "boundary"})
    obs = sb3.reset()
    obs, r, done, info = sb3.step(np.stack([sb3.action_space.sample()] * 2))
    assert obs["boundary"].shape == (2, 115, 224, 1) and r.shape == (2,)
    sb3.close()


@pytest.mark.parametrize("cls", [SoftFingerReachEnv, SoftFingerTrackEnv])
def test_docstrings_specify_every_section_and_keyword(cls):
    # The base class's docstring is the shared spec; the task's adds its target and keywords.
    shared, own = inspect.getdoc(softfinger_env.SoftFingerEnv), inspect.getdoc(cls)
    for heading in ("## Action space", "## Observation space", "## Reward", "## Episode end", "## Info", "## Keywords"):
        assert heading in shared, heading
    for heading in ("## Description", "## Version history"):
        assert heading in own, heading
    assert "SoftFingerEnv" in own  # and it says where the rest is
    for kw in set(inspect.signature(softfinger_env.SoftFingerEnv.__init__).parameters) - {"self"}:
        assert f"`{kw}`" in shared, kw
    for kw in set(inspect.signature(cls.__init__).parameters) - {"self", "kwargs"}:
        if kw not in inspect.signature(softfinger_env.SoftFingerEnv.__init__).parameters:
            assert f"`{kw}`" in own, kw


def test_render_fps_follows_the_control_rate():
    for hz, fps in ((30.0, 30), (10.0, 10), (50.0, 50)):
        env = gym.make("SoftFingerReach-v0", control_hz=hz)
        assert env.unwrapped.metadata["render_fps"] == fps
        assert env.metadata["render_fps"] == fps
        env.close()
    assert softfinger_env.SoftFingerEnv.metadata["render_fps"] == 30  # the class default is untouched


def test_action_and_pressure_map_onto_each_other():
    from softfinger_env.envs import action_to_pressure, pressure_to_action

    np.testing.assert_allclose(action_to_pressure(np.array([-1.0, 0.0, 0.5, 1.0]), 100.0), [0.0, 50.0, 75.0, 100.0])
    a = pressure_to_action(np.array([0.0, 50.0, 75.0, 100.0]), 100.0)
    assert a.dtype == np.float32
    np.testing.assert_allclose(a, [-1.0, 0.0, 0.5, 1.0])
    assert pressure_to_action(np.array([20.0, 0, 0, 0]), 80.0, dtype=np.float64).dtype == np.float64


@pytest.mark.parametrize("mode", ["state", "image"])
def test_diverging_physics_ends_the_episode_without_nan_and_reset_recovers(mode, tmp_path, monkeypatch):
    from softfinger_env import Push

    monkeypatch.chdir(tmp_path)  # MuJoCo writes its warning to MUJOCO_LOG.TXT in the working directory

    env = gym.make("SoftFingerReach-v0", obs_mode=mode, push=Push(force_n=(1e7, 0.0), start_s=0.1, duration_s=1.0))
    env.reset(seed=0)
    for _ in range(30):
        obs, reward, terminated, truncated, info = env.step(np.zeros(4, np.float32))
        if terminated:
            break
    assert terminated and info["physics_diverged"]
    assert all(np.all(np.isfinite(v)) for v in obs.values()) and np.isfinite(reward)
    assert all(np.all(np.isfinite(v)) for v in info.values() if isinstance(v, (float, np.ndarray)))
    with pytest.raises(RuntimeError, match="call reset"):
        env.step(np.zeros(4, np.float32))
    env.unwrapped.push = None
    obs, info = env.reset(seed=1)
    obs, _, terminated, _, info = env.step(np.zeros(4, np.float32))
    assert not terminated and not info["physics_diverged"] and all(np.all(np.isfinite(v)) for v in obs.values())
    env.close()


def test_star_goes_out_to_the_four_directions_then_the_diagonals():
    from softfinger_env.sim.paths import StarPath

    path = StarPath(np.random.default_rng(0), 100.0)
    peaks = [path((2 * k + 1) * path.leg_s) for k in range(8)]  # the top of each leg
    a = path.amplitude
    # up, right, down, left: one chamber at the amplitude; then two adjacent ones at a / sqrt(2)
    np.testing.assert_allclose(peaks[0], [100 * a, 0, 0, 0], atol=1e-9)
    np.testing.assert_allclose(peaks[1], [0, 0, 0, 100 * a], atol=1e-9)
    np.testing.assert_allclose(peaks[2], [0, 100 * a, 0, 0], atol=1e-9)
    np.testing.assert_allclose(peaks[3], [0, 0, 100 * a, 0], atol=1e-9)
    d = 100 * a / np.sqrt(2)
    np.testing.assert_allclose(peaks[4], [d, 0, 0, d], atol=1e-9)  # up-right
    np.testing.assert_allclose(peaks[6], [0, d, d, 0], atol=1e-9)  # down-left
    assert [path.leg((2 * k + 1) * path.leg_s) for k in (0, 5)] == ["up", "down-right"]
    np.testing.assert_allclose(path(2 * path.leg_s * 3), 0.0, atol=1e-9)  # back at rest between legs
    assert 0.6 <= a <= 1.0


def test_an_env_that_rendered_steps_on_from_another_thread():
    """EGL lets a context be current in one thread at a time: an env stepped in a second
    thread after it had rendered in the first got EGL_BAD_ACCESS. Now each draw releases
    it, and the frames are those of a single-threaded run."""
    import threading

    def run(env, steps):
        return [env.step(np.full(4, 0.5, np.float32))[0]["image"] for _ in range(steps)]

    ref = gym.make("SoftFingerReach-v0", obs_mode="image")
    ref.reset(seed=3)
    want = run(ref, 4)
    ref.close()
    env = gym.make("SoftFingerReach-v0", obs_mode="image")
    env.reset(seed=3)
    got = run(env, 2)  # rendered in this thread
    out: dict = {}

    def worker():
        try:
            out["frames"] = run(env, 2)
        except Exception as exc:  # the assertion below shows it
            out["error"] = exc

    t = threading.Thread(target=worker)
    t.start()
    t.join(timeout=60)
    assert "error" not in out, out.get("error")
    for a, b in zip(want, got + out["frames"]):
        np.testing.assert_array_equal(a, b)
    env.step(np.zeros(4, np.float32))  # and back in this thread
    env.close()
