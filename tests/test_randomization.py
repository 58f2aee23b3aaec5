"""Per-episode domain randomisation: drawn from the episode's seed, applied to both the
controlled and the target finger, reported in info, off by default."""

from __future__ import annotations

import gymnasium as gym
import numpy as np
import pytest

import softfinger_env  # noqa: F401
from softfinger_env.sim.randomization import Randomization


def test_randomisation_is_off_by_default_and_follows_the_seed_when_on():
    plain = gym.make("SoftFingerReach-v0")
    _, info = plain.reset(seed=0)
    assert "randomization" not in info
    plain.close()
    env = gym.make("SoftFingerReach-v0", obs_mode="image", randomize=True)
    draws = [env.reset(seed=s)[1]["randomization"] for s in (0, 1, 0)]
    assert draws[0] == draws[2] and draws[0] != draws[1]
    d = draws[0]
    assert 0.0 <= d["tip_payload_g"] <= 50.0 and 0.7 <= d["stiffness_scale"] <= 1.3
    assert d["lighting"]["level"] == d["lighting_level"]
    u = env.unwrapped
    # Applied to the controlled finger and to the shadow that makes the target.
    assert u.sim.tip_payload_g == u.shadow.tip_payload_g == d["tip_payload_g"]
    assert u.sim.stiffness_scale == u.shadow.stiffness_scale == d["stiffness_scale"]
    assert u.sim.lighting.noise_std == pytest.approx(d["lighting"]["noise_std"])
    _, _, _, _, step_info = env.step(env.action_space.sample())
    assert step_info["randomization"] == d
    env.close()


def test_draws_cover_their_ranges_and_every_lighting_level():
    r = Randomization()
    rng = np.random.default_rng(0)
    draws = [r.draw(rng) for _ in range(400)]
    payload = np.array([d["tip_payload_g"] for d in draws])
    assert payload.min() < 3 and payload.max() > 47
    pushes = [d["push"] for d in draws if d["push"] is not None]
    assert 0.4 < len(pushes) / len(draws) < 0.6
    assert max(np.hypot(*p["force_n"]) for p in pushes) <= 0.05 + 1e-12
    assert {d["lighting_level"] for d in draws} == {"dark", "a_bit_dark", "common", "bright"}


def test_nominal_episodes_are_drawn_last_at_their_probability():
    rng = np.random.default_rng(1)
    mixed = Randomization(nominal_probability=0.3)
    draws = [mixed.draw(rng) for _ in range(600)]
    nominal = [d for d in draws if d["tip_payload_g"] == 0.0]
    assert 0.25 < len(nominal) / len(draws) < 0.35
    assert all(d["stiffness_scale"] == 1.0 and d["push"] is None for d in nominal)
    # The light is still drawn on a nominal finger.
    assert {d["lighting_level"] for d in nominal} == {"dark", "a_bit_dark", "common", "bright"}
    # Drawn after the rest: a seed's first draw is the plain one or that one made nominal.
    for seed in range(40):
        plain = Randomization().draw(np.random.default_rng(seed))
        d = Randomization(nominal_probability=0.5).draw(np.random.default_rng(seed))
        assert d == plain or d == {**plain, "tip_payload_g": 0.0, "stiffness_scale": 1.0, "push": None}
    # The default draws nothing more: seed 0's draw and the generator's next number are
    # those of 0.16.0 (the episode's target is drawn from the same generator after it).
    rng = np.random.default_rng(0)
    d = Randomization().draw(rng)
    assert (d["tip_payload_g"], d["stiffness_scale"], d["lighting_level"]) == (2.0486761968097342, 0.7099165813171174, "common")
    assert rng.random() == 0.8132702392002724
    always = Randomization(nominal_probability=1.0, push_probability=1.0).draw(np.random.default_rng(0))
    assert (always["tip_payload_g"], always["stiffness_scale"], always["push"]) == (0.0, 1.0, None)


def test_a_randomised_target_is_reached_by_its_own_pressures():
    env = gym.make("SoftFingerReach-v0", randomize={"push_probability": 0.0, "tip_payload_g": (5.0, 10.0)}, max_episode_steps=400)
    _, info = env.reset(seed=3)
    assert info["randomization"]["push"] is None
    action = (env.unwrapped.target.pressure_kpa / 50.0 - 1.0).astype(np.float32)
    for _ in range(360):
        _, _, _, _, info = env.step(action)
    assert info["marker_error_mm"] < 0.1, info["marker_error_mm"]
    env.close()


@pytest.mark.parametrize("bad, match", [
    ({"payload": (0, 1)}, "unknown keys"),
    ({"tip_payload_g": (10.0, 5.0)}, "tip_payload_g"),
    ({"push_probability": 2.0}, "push_probability"),
    ({"nominal_probability": 1.5}, "nominal_probability"),
    ({"nominal_probability": "0.3"}, "nominal_probability"),
    ({"lighting_levels": ("dim",)}, "lighting_levels"),
    ("yes", "randomize must be"),
])
def test_bad_randomisation_is_refused_with_the_value(bad, match):
    with pytest.raises(ValueError, match=match):
        gym.make("SoftFingerReach-v0", randomize=bad)


def test_a_drawn_push_is_the_one_applied_and_the_light_is_reported_in_full():
    env = gym.make("SoftFingerReach-v0", randomize={"push_probability": 1.0, "push_force_n": (0.04, 0.05)})
    _, info = env.reset(seed=4)
    drawn = info["randomization"]["push"]
    push = env.unwrapped.push
    assert push is not None and push.force_n == pytest.approx(drawn["force_n"]) and push.start_s == drawn["start_s"]
    assert set(info["randomization"]["lighting"]) == {"level", "led_scale", "ambient", "color_temperature_k", "noise_std"}
    light = env.unwrapped.sim.lighting
    assert info["randomization"]["lighting"]["led_scale"] == light.led_scale
    assert info["randomization"]["lighting"]["ambient"] == light.ambient
    assert info["randomization"]["lighting"]["color_temperature_k"] == light.color_temperature_k
    env.close()
