"""RelativePressure: the action moves the pressure commands, the observation says where they are."""

from __future__ import annotations

import gymnasium as gym
import numpy as np
import pytest
from gymnasium.utils.env_checker import check_env

import softfinger_env  # noqa: F401
from agents.evaluation import make_env, wrapper_from_spec
from agents.wrappers import RelativePressure


def test_actions_step_the_commands_and_the_observation_holds_them():
    env = RelativePressure(gym.make("SoftFingerReach-v0", obs_mode="state"), max_step=0.25)
    obs, _ = env.reset(seed=0)
    np.testing.assert_array_equal(obs["command"], -np.ones(4))  # the env starts at 0 kPa
    obs, *_ = env.step(np.array([1.0, 0.0, -1.0, 0.5], np.float32))
    np.testing.assert_allclose(obs["command"], [-0.75, -1.0, -1.0, -0.875])
    for _ in range(20):  # at P_max after 7 steps, then 13 steps (0.43 s) for the valve
        obs, *_, info = env.step(np.array([1.0, 0.0, 0.0, 0.0], np.float32))
    np.testing.assert_allclose(obs["command"], [1.0, -1.0, -1.0, -0.875])  # clipped at P_max
    # The env received the commands: chamber 0 at P_max (first-order valve: within 1 %).
    assert info["pressure_kpa"][0] == pytest.approx(env.unwrapped.max_kpa, rel=0.01)
    # A settled random start is where the commands start.
    obs, _ = env.reset(seed=1, options={"initial": "random"})
    np.testing.assert_allclose(obs["command"], env.unwrapped._prev_action, atol=1e-6)
    assert np.any(obs["command"] > -1.0)
    with pytest.raises(ValueError, match="max_step"):
        RelativePressure(gym.make("SoftFingerReach-v0", obs_mode="state"), max_step=0.0)
    env.close()


def test_the_wrapped_env_passes_gymnasiums_checker_and_builds_from_rl_zoo3s_spec():
    env = make_env("SoftFingerReach-v0", {"obs_mode": "state"}, {"agents.wrappers.RelativePressure": {"max_step": 0.05}})
    assert isinstance(env, RelativePressure) and env.max_step == 0.05
    import warnings

    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        check_env(env, skip_render_check=True)
    # The only note is that a wrapper is checked: no space, dtype or API warning.
    assert [str(w.message) for w in caught if "different from the unwrapped" not in str(w.message)] == []
    assert any("different from the unwrapped" in str(w.message) for w in caught)
    env.close()
    assert wrapper_from_spec(None) is None
    with pytest.raises(ValueError, match="cannot be imported"):
        wrapper_from_spec("agents.wrappers.Nope")


def test_marker_velocity_is_the_scaled_change_of_the_observed_markers_zero_at_reset():
    from agents.wrappers import MarkerVelocity

    env = MarkerVelocity(gym.make("SoftFingerReach-v0", obs_mode="state", tip_payload_g=30.0), scale=10.0)
    assert env.observation_space["markers_velocity"].shape == (9,)
    obs, _ = env.reset(seed=0)
    np.testing.assert_array_equal(obs["markers_velocity"], np.zeros(9))
    previous, seen = obs["markers"], []
    for _ in range(30):
        obs, *_ = env.step(np.array([1.0, -1.0, -1.0, -1.0], np.float32))
        want = np.clip(10.0 * (obs["markers"].astype(np.float64) - previous), -1, 1)
        np.testing.assert_allclose(obs["markers_velocity"], want, atol=1e-6)
        assert env.observation_space.contains(obs)
        seen.append(np.abs(obs["markers_velocity"]).max())
        previous = obs["markers"].astype(np.float64)
    assert max(seen) == 1.0 and min(seen[-5:]) > 0.0  # clipped in the step, the payload still swinging
    obs, _ = env.reset(seed=1)
    np.testing.assert_array_equal(obs["markers_velocity"], np.zeros(9))  # no change carried across episodes
    for bad in (0.0, -1.0, float("nan")):
        with pytest.raises(ValueError, match="scale"):
            MarkerVelocity(gym.make("SoftFingerReach-v0", obs_mode="state"), scale=bad)
    with pytest.raises(ValueError, match="markers"):
        MarkerVelocity(gym.make("SoftFingerReach-v0", obs_mode="image"))
    assert MarkerVelocity(gym.make("SoftFingerReach-v0", obs_mode="state")).scale == 5.0
    assert wrapper_from_spec({"agents.wrappers.MarkerVelocity": {"scale": 2.0}})(gym.make("SoftFingerReach-v0", obs_mode="state")).scale == 2.0
