"""Environment values against independent expectations: observation scaling, the valve's
lag, the error and reward formulas, direction labels and reachability under disturbances.

Each test names the figure it checks and where the expected value comes from (the
paper, the model's documented constants, or a quantity computed here from the ground
truth), so that a one-line change to the environment's arithmetic fails one of them.
"""

from __future__ import annotations

import math
from pathlib import Path

import gymnasium as gym
import numpy as np
import pytest

import softfinger_env  # noqa: F401  (registers the ids)

# The paper's marker arc lengths (Fig. 2(d)) and finger length (Eq. 1 scale l), written
# here as literals rather than read from the package, so a drift in either is caught.
PAPER_MARKERS_AT_REST_MM = np.array([[0.0, 0.0, 40.0], [0.0, 0.0, 70.0], [0.0, 0.0, 100.0]])
FINGER_LENGTH_MM = 100.0
VALVE_TAU_S = 0.050  # model README: first-order valve, 50 ms
CONTROL_DT_S = 0.033  # 33 physics steps of 1 ms
P_MAX_KPA = 100.0


def _action_for(pressure_kpa) -> np.ndarray:
    """The documented linear map [0, P_max] kPa -> [-1, 1]."""
    return (np.asarray(pressure_kpa, dtype=np.float64) / P_MAX_KPA * 2.0 - 1.0).astype(np.float32)


def test_observation_at_rest_holds_the_papers_markers_over_the_finger_length():
    env = gym.make("SoftFingerReach-v0", obs_mode="state")
    obs, info = env.reset(seed=0)
    np.testing.assert_allclose(obs["markers"], (PAPER_MARKERS_AT_REST_MM / FINGER_LENGTH_MM).ravel(), atol=1e-6)
    np.testing.assert_allclose(info["markers_true_mm"], PAPER_MARKERS_AT_REST_MM, atol=1e-6)
    np.testing.assert_array_equal(obs["pressure"], np.zeros(4, np.float32))
    env.close()


@pytest.mark.parametrize("env_id", ["SoftFingerReach-v0", "SoftFingerTrack-v0"])
def test_observation_entries_equal_the_info_arrays_under_the_documented_scaling(env_id):
    env = gym.make(env_id, obs_mode="state")
    obs, info = env.reset(seed=3)
    sim = env.unwrapped.sim
    rng = np.random.default_rng(3)
    for _ in range(15):
        m = sim.markers_mm()
        # info's markers are the simulator's, relative to the base marker.
        np.testing.assert_allclose(info["markers_true_mm"], m[1:] - m[0], atol=1e-9)
        np.testing.assert_allclose(obs["markers"], info["markers_true_mm"].ravel() / FINGER_LENGTH_MM, rtol=1e-6, atol=1e-7)
        np.testing.assert_allclose(obs["target"], info["target_markers_mm"].ravel() / FINGER_LENGTH_MM, rtol=1e-6, atol=1e-7)
        np.testing.assert_allclose(obs["pressure"], info["pressure_kpa"] / P_MAX_KPA, rtol=1e-6, atol=1e-7)
        np.testing.assert_allclose(info["pressure_kpa"], sim.pressure_kpa(), atol=1e-12)
        obs, _, _, _, info = env.step(rng.uniform(-1, 1, 4).astype(np.float32))
    env.close()


def test_holding_a_targets_pressures_makes_the_observed_markers_meet_the_observed_target():
    # Both entries must carry the same scale for a policy to compare them.
    env = gym.make("SoftFingerReach-v0", obs_mode="state")
    env.reset(seed=4)
    action = _action_for(env.unwrapped.target.pressure_kpa)
    for _ in range(60):
        obs, *_ = env.step(action)
    assert np.abs(obs["target"]).max() > 0.2  # a real bend, not the rest pose
    np.testing.assert_allclose(obs["markers"], obs["target"], atol=5e-4)  # 0.05 mm
    env.close()


def test_measured_pressure_lags_a_step_command_by_the_valve_time_constant():
    env = gym.make("SoftFingerReach-v0", obs_mode="state")
    env.reset(seed=0)
    up_full = np.array([1.0, -1.0, -1.0, 0.0], np.float32)  # up at P_max, right at P_max / 2
    for k in range(1, 6):
        obs, _, _, _, info = env.step(up_full)
        lag = 1.0 - math.exp(-k * CONTROL_DT_S / VALVE_TAU_S)  # exact for a first-order valve
        np.testing.assert_allclose(obs["pressure"], [lag, 0.0, 0.0, 0.5 * lag], rtol=1e-4, atol=1e-7)
        np.testing.assert_allclose(info["pressure_kpa"], [P_MAX_KPA * lag, 0.0, 0.0, 50.0 * lag], rtol=1e-4)
    assert obs["pressure"][0] < 0.999  # still below the command after 5 steps (0.96)
    env.close()


def test_marker_tip_and_shape_errors_are_the_documented_distances():
    env = gym.make("SoftFingerTrack-v0", obs_mode="state", trajectory="circle")
    env.reset(seed=1)
    sim = env.unwrapped.sim
    seen_distinct = False
    rng = np.random.default_rng(1)
    for _ in range(30):
        _, _, _, _, info = env.step(rng.uniform(-1, 1, 4).astype(np.float32))
        true, target = info["markers_true_mm"], info["target_markers_mm"]
        per_marker = np.linalg.norm(true - target, axis=1)
        assert info["tip_error_mm"] == pytest.approx(per_marker[2], abs=1e-9)
        assert info["marker_error_mm"] == pytest.approx(per_marker.mean(), abs=1e-9)
        backbone = sim.backbone_mm(20)
        shape = np.linalg.norm(backbone - env.unwrapped.target.backbone_mm, axis=1).mean()
        assert info["shape_error_mm"] == pytest.approx(shape, abs=1e-9)
        seen_distinct |= abs(per_marker[2] - per_marker[0]) > 1.0 and abs(per_marker[2] - per_marker.mean()) > 0.5
    assert seen_distinct  # the rollout tells the tip apart from the other markers
    env.close()


def test_control_cost_is_the_squared_change_of_the_clipped_action_over_a_sequence():
    w = 0.25
    env = gym.make("SoftFingerTrack-v0", obs_mode="state", ctrl_cost_weight=w)
    env.reset(seed=0)
    actions = np.array([
        [-1.0, -1.0, -1.0, -1.0],  # the reset command (zero pressure): no change
        [0.5, -1.0, -1.0, -1.0],
        [0.5, -1.0, -1.0, -1.0],  # held: no change
        [0.5, 0.2, -0.4, -1.0],
        [-0.3, 0.2, 1.0, 0.6],
        [2.0, 0.2, 1.0, 0.6],  # clipped to 1.0 before the cost
    ], np.float32)
    prev = -np.ones(4)
    for a in actions:
        _, r, _, _, info = env.step(a)
        clipped = np.clip(a.astype(np.float64), -1, 1)
        expected = -w * float(np.sum((clipped - prev) ** 2))
        assert info["reward_ctrl"] == pytest.approx(expected, abs=1e-6), (a, prev)
        assert r == pytest.approx(-info["marker_error_mm"] / 10.0 + expected, abs=1e-6)
        prev = clipped
    env.close()


def test_control_cost_of_a_random_start_counts_from_the_start_pressures():
    env = gym.make("SoftFingerReach-v0", obs_mode="state", ctrl_cost_weight=1.0)
    _, info = env.reset(seed=5, options={"initial": "random"})
    start = info["pressure_kpa"]  # settled: measured = command
    assert start.max() > 10.0
    _, _, _, _, info = env.step(_action_for(start))
    assert info["reward_ctrl"] == pytest.approx(0.0, abs=1e-9)
    env.close()


@pytest.mark.parametrize("chamber, name", [(0, "up"), (1, "down"), (2, "left"), (3, "right")])
def test_direction_true_names_each_pure_bend_and_is_none_at_rest(chamber, name):
    env = gym.make("SoftFingerReach-v0", obs_mode="state")
    _, info = env.reset(seed=0)
    assert info["direction_true"] == "none"
    # 3 kPa: a tip displacement of a few mm, inside the documented 0.5 mm threshold's
    # reach but below the 2 mm the CNN's labels use.
    p = np.zeros(4)
    p[chamber] = 3.0
    for _ in range(45):
        _, _, _, _, info = env.step(_action_for(p))
    lateral = float(np.hypot(*info["markers_true_mm"][2, :2]))
    assert 1.0 < lateral < 5.0, lateral
    assert info["direction_true"] == name
    p[chamber] = 0.5  # ~0.45 mm: below the threshold
    for _ in range(45):
        _, _, _, _, info = env.step(_action_for(p))
    assert float(np.hypot(*info["markers_true_mm"][2, :2])) < 0.5
    assert info["direction_true"] == "none"
    env.close()


def test_reach_targets_stay_reachable_with_payload_and_stiffness_set():
    kw = {"tip_payload_g": 20.0, "stiffness_scale": 0.8}
    nominal = gym.make("SoftFingerReach-v0", obs_mode="state")
    env = gym.make("SoftFingerReach-v0", obs_mode="state", max_episode_steps=400, **kw)
    for seed in (0, 1):
        nominal.reset(seed=seed)
        env.reset(seed=seed)
        target = env.unwrapped.target
        # Same seed, same pressures, but the loaded, softer finger bends elsewhere.
        np.testing.assert_array_equal(target.pressure_kpa, nominal.unwrapped.target.pressure_kpa)
        assert np.linalg.norm(target.markers_mm - nominal.unwrapped.target.markers_mm, axis=1).max() > 2.0
        # A payload adds a slow sideways mode (gravity cancels part of the stiffness):
        # the loaded finger needs ~10 s, not the 3 s episode, to come to rest.
        for _ in range(360):
            _, _, _, _, info = env.step(_action_for(target.pressure_kpa))
        assert info["marker_error_mm"] < 0.1 and info["is_success"], info["marker_error_mm"]
    env.close()
    nominal.close()


def test_success_is_the_mean_marker_error_against_the_threshold():
    env = gym.make("SoftFingerReach-v0", obs_mode="state", success_threshold_mm=3.0)
    env.reset(seed=2)
    rng = np.random.default_rng(2)
    outcomes = set()
    for _ in range(40):
        _, _, _, _, info = env.step(rng.uniform(-1, 1, 4).astype(np.float32))
        assert info["is_success"] == (info["marker_error_mm"] <= 3.0)
        outcomes.add(info["is_success"])
    action = _action_for(env.unwrapped.target.pressure_kpa)
    for _ in range(60):
        _, _, _, _, info = env.step(action)
    outcomes.add(info["is_success"])
    assert outcomes == {True, False}
    env.close()


def test_success_counts_the_mean_of_all_three_markers_not_the_tip_alone():
    # Half way to a target the tip is further off than the mean: put the threshold
    # between the two and replay the same episode.
    def approach(threshold_mm: float) -> dict:
        env = gym.make("SoftFingerReach-v0", obs_mode="state", success_threshold_mm=threshold_mm)
        env.reset(seed=0)
        action = _action_for(env.unwrapped.target.pressure_kpa)
        for _ in range(4):
            _, _, _, _, info = env.step(action)
        env.close()
        return info

    probe = approach(2.0)
    assert probe["tip_error_mm"] > probe["marker_error_mm"] + 0.5, probe
    threshold = 0.5 * (probe["tip_error_mm"] + probe["marker_error_mm"])
    info = approach(threshold)
    assert info["marker_error_mm"] <= threshold < info["tip_error_mm"]
    assert info["is_success"] is True


def _exact(frame: np.ndarray, rgba) -> np.ndarray:
    """Pixels of exactly a curve's colour (the core of its anti-aliased line), legend excluded."""
    from softfinger_env.envs.overlay import rgb255

    hit = np.all(frame == np.array(rgb255(rgba), np.uint8), axis=2)
    hit[:130, 440:] = False  # the legend's swatches
    return hit


def test_rgb_array_frame_shows_target_and_true_curves_and_the_embedded_inset():
    from softfinger_env.envs.overlay import TARGET_RGBA, TRUE_RGBA

    env = gym.make("SoftFingerReach-v0", obs_mode="state", render_mode="rgb_array")
    assert env.unwrapped.render_mode == "rgb_array"
    env.reset(seed=4)
    frame = env.render()
    assert frame.shape == (480, 640, 3) and frame.dtype == np.uint8  # the default render_size
    # Inset: the CNN view at its own size, in the top-left corner, and only there.
    cnn = env.unwrapped.sim.render_embedded_cnn()
    np.testing.assert_array_equal(frame[:115, :224], cnn)
    assert not np.array_equal(frame[115:230, :224], cnn)
    small = gym.make("SoftFingerReach-v0", obs_mode="state", render_mode="rgb_array", render_size=(200, 100))
    small.reset(seed=4)
    np.testing.assert_array_equal(small.render()[:, :], np.asarray(cnn[:100, :200]))  # cropped to the frame
    small.close()
    # The bent target (orange) and the straight finger's true curve (blue) both show, apart.
    orange, blue = _exact(frame, TARGET_RGBA), _exact(frame, TRUE_RGBA)
    orange[:115, :224] = blue[:115, :224] = False  # not the inset
    assert orange.sum() > 100 and blue.sum() > 100, (orange.sum(), blue.sum())
    ys_o, xs_o = np.nonzero(orange)
    ys_c, xs_c = np.nonzero(blue)
    assert np.hypot(xs_o.mean() - xs_c.mean(), ys_o.mean() - ys_c.mean()) > 20
    # Reaching the target puts the (thicker) true curve over the target's.
    action = _action_for(env.unwrapped.target.pressure_kpa)
    for _ in range(60):
        env.step(action)
    reached = env.render()
    hidden = _exact(reached, TARGET_RGBA)
    hidden[:115, :224] = False
    assert hidden.sum() < 0.2 * orange.sum(), (hidden.sum(), orange.sum())
    env.close()
    plain = gym.make("SoftFingerReach-v0", obs_mode="state")
    plain.reset(seed=0)
    assert plain.render() is None
    plain.close()


def test_display_detection_reads_both_display_variables(monkeypatch):
    from softfinger_env.envs import base

    monkeypatch.delenv("DISPLAY", raising=False)
    monkeypatch.delenv("WAYLAND_DISPLAY", raising=False)
    assert base._has_display() is False
    monkeypatch.setenv("DISPLAY", ":0")
    assert base._has_display() is True
    monkeypatch.delenv("DISPLAY")
    monkeypatch.setenv("WAYLAND_DISPLAY", "wayland-0")
    assert base._has_display() is True
    monkeypatch.setenv("WAYLAND_DISPLAY", "")
    assert base._has_display() is False


def test_pickling_drops_an_open_viewer():
    import pickle

    env = gym.make("SoftFingerReach-v0", obs_mode="state")
    env.reset(seed=0)
    env.unwrapped._viewer = lambda: None  # stands in for a live viewer, which cannot be pickled
    clone = pickle.loads(pickle.dumps(env))
    assert clone.unwrapped._viewer is None
    env.unwrapped._viewer = None
    env.close()
    clone.close()


@pytest.mark.parametrize("mode, extra", [
    ("state", {"markers": ((9,), np.float32, -1.2, 1.2)}),
    ("image", {"image": ((115, 224, 3), np.uint8, 0, 255)}),
    ("boundary", {"boundary": ((115, 224, 1), np.uint8, 0, 255)}),
    ("perception", {"markers": ((9,), np.float32, -1.2, 1.2), "direction_probs": ((4,), np.float32, 0.0, 1.0),
                    "uncertainty": ((3,), np.float32, 0.0, 1.0)}),
])
def test_observation_spaces_are_the_documented_ones(mode, extra):
    env = gym.make("SoftFingerReach-v0", obs_mode=mode)
    spec = {"target": ((9,), np.float32, -1.2, 1.2), "pressure": ((4,), np.float32, 0.0, 1.0), **extra}
    space = env.observation_space
    assert set(space.spaces) == set(spec)
    for key, (shape, dtype, low, high) in spec.items():
        box = space[key]
        assert box.shape == shape and box.dtype == dtype, key
        assert np.all(box.low == low) and np.all(box.high == high), key
    a = env.action_space
    assert a.shape == (4,) and a.dtype == np.float32 and np.all(a.low == -1) and np.all(a.high == 1)
    env.close()


def _documented_defaults(cls) -> dict[str, str]:
    """keyword -> default as the class docstring's Keywords table writes it."""
    import inspect

    rows = {}
    in_table = False
    for line in inspect.getdoc(cls).splitlines():
        if line.startswith("## Keywords"):
            in_table = True
        elif line.startswith("## "):
            in_table = False
        elif in_table and line.startswith("| `"):
            cells = [c.strip() for c in line.strip("|").split("|")]
            rows[cells[0].strip("`")] = cells[1].strip("`")
    return rows


@pytest.mark.parametrize("cls_name", ["SoftFingerEnv", "SoftFingerReachEnv", "SoftFingerTrackEnv"])
def test_every_keyword_default_is_the_documented_one(cls_name):
    import inspect

    cls = getattr(softfinger_env, cls_name)
    doc = _documented_defaults(softfinger_env.SoftFingerEnv)
    doc.update(_documented_defaults(cls) if cls is not softfinger_env.SoftFingerEnv else {})
    sig = {k: p.default for k, p in inspect.signature(cls.__init__).parameters.items()
           if k != "self" and p.kind in (p.POSITIONAL_OR_KEYWORD, p.KEYWORD_ONLY)}
    assert len(sig) >= (17 if cls is softfinger_env.SoftFingerEnv else 1) and set(sig) <= set(doc), set(sig) - set(doc)
    for name, default in sig.items():
        expected = "None" if doc[name] == "FingerConfig()" else doc[name]  # the table writes what None stands for
        shown = repr(default).replace("'", '"') if isinstance(default, str) else str(default)
        assert shown == expected, (name, default, doc[name])


def test_lighting_keywords_combine_with_a_config_as_documented():
    from softfinger_env.sim.config import LightingConfig, LightingRandomization

    own = LightingConfig(level="dark", color_temperature_k=5000.0, noise_std=5.0)
    keep = gym.make("SoftFingerReach-v0", lighting=own)  # camera_noise_std 0: the config's own noise stays
    assert keep.unwrapped.finger_config.lighting == own
    noisy = gym.make("SoftFingerReach-v0", lighting=own, camera_noise_std=2.0)
    assert noisy.unwrapped.finger_config.lighting == LightingConfig(level="dark", color_temperature_k=5000.0, noise_std=2.0)
    rand = LightingConfig(randomization=LightingRandomization(), color_temperature_k=4000.0)
    drawn = gym.make("SoftFingerReach-v0", lighting=rand, camera_noise_std=1.0)
    assert drawn.unwrapped.finger_config.lighting == LightingConfig(
        randomization=LightingRandomization(), color_temperature_k=4000.0, noise_std=1.0)
    random = gym.make("SoftFingerReach-v0", lighting="random", camera_noise_std=3.0)
    assert random.unwrapped.finger_config.lighting == LightingConfig(noise_std=3.0, randomization=LightingRandomization())
    for env in (keep, noisy, drawn, random):
        env.close()


def test_push_normalises_its_values_and_takes_a_zero_start():
    from softfinger_env import Push

    p = Push(force_n=[1, 2], start_s=0, duration_s=1)
    assert p.force_n == (1.0, 2.0) and type(p.start_s) is float and type(p.duration_s) is float
    assert p == Push.parse(([1, 2], 0, 1)) == Push.parse({"force_n": (1, 2), "start_s": 0, "duration_s": 1})
    with pytest.raises(ValueError, match=r"^push needs finite force and start_s >= 0, duration_s > 0, got Push"):
        Push(force_n=(1, 2), start_s=0.0, duration_s=0.0)
    with pytest.raises(ValueError, match=r"^push needs force_n=\(fx, fy\) in N and numbers start_s, duration_s in s, got Push"):
        Push(force_n=(1, "x"), start_s=0.0, duration_s=1.0)


def test_misuse_messages_say_what_to_do():
    env = gym.make("SoftFingerReach-v0")
    with pytest.raises(RuntimeError, match=r"^call reset\(\) before step\(\)$"):
        env.unwrapped.step(np.zeros(4, np.float32))
    env.reset(seed=0)
    with pytest.raises(ValueError, match=r"^action must be an array of shape \(4,\) of finite real numbers"):
        env.unwrapped.step(np.zeros(4, np.complex64))
    env.close()
    with pytest.raises(RuntimeError, match=r"step\(\)"):
        env.unwrapped.step(np.zeros(4, np.float32))
    with pytest.warns(UserWarning, match="not in the possible render_modes"), \
            pytest.raises(ValueError, match=r"^render_mode must be one of \['rgb_array'(, 'human')?\] or None, got 'movie'$"):
        gym.make("SoftFingerReach-v0", render_mode="movie")  # Gymnasium warns, the env refuses
    with pytest.raises(ValueError, match=r"control_hz"):
        gym.make("SoftFingerReach-v0", control_hz=-1.0)


def test_a_closed_env_names_the_call_it_refuses():
    env = gym.make("SoftFingerReach-v0", render_mode="rgb_array")
    env.reset(seed=0)
    env.close()
    for call, fn in (("step", lambda: env.unwrapped.step(np.zeros(4, np.float32))),
                     ("render", env.unwrapped.render), ("render_embedded", env.unwrapped.render_embedded)):
        with pytest.raises(RuntimeError, match=rf"^{call}\(\) on a closed environment; make a new one$"):
            fn()


def _tip_path(push, steps=30):
    env = gym.make("SoftFingerReach-v0", push=push)
    env.reset(seed=0)
    a = np.array([1.0, -1.0, -1.0, -1.0], np.float32)
    out = [env.step(a)[4]["markers_true_mm"][-1] for _ in range(steps)]
    env.close()
    return np.array(out)


def test_a_push_acts_only_while_it_lasts_and_only_sideways():
    free = _tip_path(None)
    # No force: exactly no push (nothing is added while it is on, or along z).
    np.testing.assert_array_equal(_tip_path(((0.0, 0.0), 0.0, 10.0)), free)
    # A push from 0.5 s: the same path until then, another after it.
    pushed = _tip_path(((0.05, 0.0), 0.5, 10.0))
    first = int(np.ceil(0.5 / 0.033))  # the first step whose start is at or after 0.5 s
    np.testing.assert_array_equal(pushed[:first - 1], free[:first - 1])
    assert np.abs(pushed[first + 3:] - free[first + 3:]).max() > 1.0


def test_a_default_env_behaves_as_its_documented_defaults():
    # Read from what the env does, not from its signature (which a wrapper can hide).
    env = gym.make("SoftFingerReach-v0")
    u = env.unwrapped
    assert (u.ctrl_cost_weight, u.success_threshold_mm, u.tip_payload_g, u.stiffness_scale, u.reward_scale_mm) == (
        0.0, 2.0, 0.0, 1.0, 10.0)
    assert (u.obs_mode, u.render_mode, u.render_size, u.push, u.frame_skip, u.metadata["render_fps"]) == (
        "perception", None, (640, 480), None, 33, 30)
    assert Path(u._perceiver.path).name == "loop-AP120k-bent.pt" and u._perceiver.num_threads == 1
    env.reset(seed=0)
    _, _, _, _, info = env.step(np.ones(4, np.float32))
    assert info["reward_ctrl"] == 0.0 and not info["physics_diverged"]
    env.close()
    # A finger config given as a dict is that config, for the env and its reference finger.
    custom = gym.make("SoftFingerReach-v0", finger_config={"chambers": {"max_pressure_kpa": 80.0}}).unwrapped
    assert custom.finger_config.chambers.max_pressure_kpa == 80.0 == custom.shadow.config.chambers.max_pressure_kpa
    custom.close()


@pytest.mark.parametrize("name", ["control_hz", "reward_scale_mm", "success_threshold_mm", "stiffness_scale"])
def test_positive_keywords_name_themselves_when_refused(name):
    for bad in (0.0, -1.0, float("nan"), "1"):
        with pytest.raises(ValueError, match=rf"^{name} must be a finite number > 0, got {bad!r}$".replace("(", r"\(").replace(")", r"\)")):
            gym.make("SoftFingerReach-v0", **{name: bad})
    for name2 in ("ctrl_cost_weight", "tip_payload_g"):
        with pytest.raises(ValueError, match=rf"^{name2} must be finite and >= 0, got -1.0$"):
            gym.make("SoftFingerReach-v0", **{name2: -1.0})


def test_control_rates_frame_rates_and_frame_sizes_at_their_limits():
    fast = gym.make("SoftFingerReach-v0", control_hz=1000.0).unwrapped  # one physics step a control step
    assert (fast.frame_skip, fast.metadata["render_fps"]) == (1, 1000)
    slow = gym.make("SoftFingerReach-v0", control_hz=0.6).unwrapped  # below 1 frame/s: render_fps floors at 1
    assert slow.metadata["render_fps"] == 1
    with pytest.raises(ValueError, match=r"^control_hz=700.0 is not a whole number of 1 ms physics steps \(within 5 %\); "
                                         r"the nearest rate is 1000 Hz, the highest 1000 Hz$"):
        gym.make("SoftFingerReach-v0", control_hz=700.0)
    tiny = gym.make("SoftFingerReach-v0", render_mode="rgb_array", render_size=(1, 1))
    tiny.reset(seed=0)
    assert tiny.render().shape == (1, 1, 3)
    for env in (fast, slow, tiny):
        env.close()


def test_the_perception_mode_runs_its_cnn_on_one_thread_by_default_and_restores_torchs_setting():
    import torch

    from softfinger_env.envs.perceived import _onnx

    outer = torch.get_num_threads()
    torch.set_num_threads(2)  # a setting other than the CNN's one thread, whatever the test process has
    try:
        before = torch.get_num_threads()
        # The default backend: an ONNX Runtime session of one intra-op thread; torch's
        # process-wide setting is not touched.
        _onnx.cache_clear()
        env = gym.make("SoftFingerReach-v0", obs_mode="perception").unwrapped
        assert env._perceiver.num_threads == 1 and env._perceiver.backend == "onnxruntime"

        env.reset(seed=0)
        assert _onnx.cache_info().currsize == 1  # the env built its session: one model, one thread count

        def no_torch(x):
            raise AssertionError("the default backend ran torch's forward")

        env._perceiver.model.net.features = no_torch  # (exporting traced it once, above)
        try:
            env.step(np.zeros(4, np.float32))
        finally:
            del env._perceiver.model.net.features
        session = _onnx(env._perceiver.path, 1).session
        assert session.get_session_options().intra_op_num_threads == 1
        assert torch.get_num_threads() == before
        env.close()
        # The torch backend sets one thread for each forward and restores the setting.
        env = gym.make("SoftFingerReach-v0", obs_mode="perception", perception_backend="torch").unwrapped
        seen = []
        forward = env._perceiver.model.net.features

        def spy(x, pressure=None):
            seen.append(torch.get_num_threads())
            return forward(x, pressure)

        env._perceiver.model.net.features = spy
        try:
            env.reset(seed=0)
        finally:
            del env._perceiver.model.net.features
        # One forward on one thread: the frame and its three mirror images in one batch
        # (the default perception_mirror_average).
        assert seen == [1] and torch.get_num_threads() == before
        env.close()
        two = gym.make("SoftFingerReach-v0", obs_mode="perception", perception_threads=2).unwrapped
        assert two._perceiver.num_threads == 2
        two.reset(seed=0)
        assert _onnx.cache_info().currsize == 2
        assert _onnx(two._perceiver.path, 2).session.get_session_options().intra_op_num_threads == 2
        two.close()
    finally:
        torch.set_num_threads(outer)
    keep = gym.make("SoftFingerReach-v0", obs_mode="perception", perception_threads=0).unwrapped
    assert keep._perceiver.num_threads == 0
    keep.close()
