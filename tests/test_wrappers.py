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
    for bad in (0.0, -1.0, float("nan"), "5", True):
        with pytest.raises(ValueError, match="scale"):
            MarkerVelocity(gym.make("SoftFingerReach-v0", obs_mode="state"), scale=bad)
    with pytest.raises(ValueError, match="markers"):
        MarkerVelocity(gym.make("SoftFingerReach-v0", obs_mode="image"))
    assert MarkerVelocity(gym.make("SoftFingerReach-v0", obs_mode="state")).scale == 5.0
    assert wrapper_from_spec({"agents.wrappers.MarkerVelocity": {"scale": 2.0}})(gym.make("SoftFingerReach-v0", obs_mode="state")).scale == 2.0


def _closed_loop_pair(table, mode, gain, damping, **kw):
    from agents.scripted import ClosedLoopController
    from agents.wrappers import ResidualControl

    env = ResidualControl(gym.make("SoftFingerReach-v0", **kw), mode=mode, scale=0.3, gain=gain, damping=damping, table=table)
    return env, gym.make("SoftFingerReach-v0", **kw), ClosedLoopController(table, gain=gain, damping=damping)


def test_feedforward_residual_is_the_open_loop_at_zero_and_its_correction_moves_where_the_finger_settles():
    from agents.scripted import OpenLoopController, SteadyStateTable
    from agents.wrappers import ResidualControl

    table = SteadyStateTable.build(n=7)
    kw = {"obs_mode": "state", "tip_payload_g": 30.0}
    env = ResidualControl(gym.make("SoftFingerReach-v0", **kw), mode="feedforward", scale=0.5, table=table)
    ref, ctrl = gym.make("SoftFingerReach-v0", **kw), OpenLoopController(table)
    assert env.action_space.shape == (4,) and "base_action" in env.observation_space.spaces
    obs, _ = env.reset(seed=3)
    ref_obs, _ = ref.reset(seed=3)
    ctrl.reset(ref_obs)
    for _ in range(60):  # a = 0: the open loop's commands, step for step (no integral: it never looks)
        want = ctrl.act(ref_obs)
        np.testing.assert_allclose(obs["base_action"], want, atol=1e-6)
        obs, _, _, _, info = env.step(np.zeros(4, np.float32))
        ref_obs, _, _, _, ref_info = ref.step(want)
    np.testing.assert_allclose(obs["base_action"], ctrl.act(ref_obs), atol=1e-6)
    assert info["marker_error_mm"] == pytest.approx(ref_info["marker_error_mm"], abs=1e-9)
    assert info["marker_error_mm"] > 2.0  # the payload's sag, which the open loop leaves
    # A constant correction moves the settled finger (the "command" mode's integral would undo it).
    base = obs["base_action"].astype(np.float64)
    a = np.array([0.5, -0.5, 0.5, -0.5], np.float32)
    for _ in range(60):
        obs, _, _, _, moved = env.step(a)
    np.testing.assert_allclose(env.unwrapped._prev_action, np.clip(base + 0.5 * a, -1, 1), atol=1e-6)
    assert abs(moved["marker_error_mm"] - info["marker_error_mm"]) > 1.0
    env.close()
    with pytest.raises(ValueError, match="gain"):  # the closed loop's keywords are checked in this mode too
        ResidualControl(gym.make("SoftFingerReach-v0", obs_mode="state"), mode="feedforward", gain=-1.0, table=table)


def test_residual_control_is_the_closed_loop_at_zero_in_every_episode_and_adds_the_scaled_correction():
    from agents.scripted import SteadyStateTable
    from agents.wrappers import ResidualControl

    table = SteadyStateTable.build(n=7)
    kw = {"obs_mode": "state", "tip_payload_g": 30.0}
    env, ref, ctrl = _closed_loop_pair(table, "command", gain=0.3, damping=0.8, **kw)  # not the defaults
    for seed in (3, 4):  # the second episode starts the controller afresh, as a new controller would
        obs, _ = env.reset(seed=seed)
        ref_obs, _ = ref.reset(seed=seed)
        ctrl.reset(ref_obs)
        for _ in range(40):  # a = 0: the controller's commands exactly, step for step
            want = ctrl.act(ref_obs)
            np.testing.assert_allclose(obs["base_action"], want, atol=1e-6)
            obs, _, _, _, info = env.step(np.zeros(4, np.float32))
            np.testing.assert_allclose(info["base_action"], want, atol=1e-6)
            ref_obs, _, _, _, ref_info = ref.step(want)
            np.testing.assert_allclose(obs["markers"], ref_obs["markers"], atol=1e-6)
            assert env.observation_space.contains(obs)
        assert info["marker_error_mm"] == pytest.approx(ref_info["marker_error_mm"], abs=1e-9)
    # A correction moves the command by scale * a (clipped to the action range).
    a = np.array([1.0, -1.0, 0.5, 0.0], np.float32)
    base = obs["base_action"].astype(np.float64)
    env.step(a)
    np.testing.assert_allclose(env.unwrapped._prev_action, np.clip(base + 0.3 * a, -1, 1), atol=1e-6)
    env.close()
    for bad in (0.0, -0.1, 2.5, float("nan"), "0.2"):
        with pytest.raises(ValueError, match="scale"):
            ResidualControl(gym.make("SoftFingerReach-v0", obs_mode="state"), scale=bad, table=table)
    with pytest.raises(ValueError, match="target_mm"):
        ResidualControl(gym.make("SoftFingerReach-v0", obs_mode="state"), mode="target", target_mm=0.0, table=table)
    with pytest.raises(ValueError, match="mode"):
        ResidualControl(gym.make("SoftFingerReach-v0", obs_mode="state"), mode="offset", table=table)
    with pytest.raises(ValueError, match="markers"):
        ResidualControl(gym.make("SoftFingerReach-v0", obs_mode="image"), table=table)
    with pytest.raises(ValueError, match="table"):
        ResidualControl(gym.make("SoftFingerReach-v0", obs_mode="state"), table=3)
    with pytest.raises(ValueError, match="RelativePressure"):  # a relative action would read the absolute command
        ResidualControl(RelativePressure(gym.make("SoftFingerReach-v0", obs_mode="state")), table=table)
    with pytest.raises(ValueError, match="uncertainty_floor_mm"):
        ResidualControl(gym.make("SoftFingerReach-v0", obs_mode="state"), table=table, uncertainty_floor_mm=0.0)
    # The controller's per-marker weighting passes through and is recorded for the spec.
    equal = ResidualControl(gym.make("SoftFingerReach-v0", obs_mode="state"), table=table, uncertainty_floor_mm=None)
    assert equal.controller.uncertainty_floor_mm is None and equal._saved_kwargs["uncertainty_floor_mm"] is None
    env = ResidualControl(gym.make("SoftFingerReach-v0", obs_mode="state"), table=table)
    assert env.controller.uncertainty_floor_mm == 0.25
    # A table object is recorded as JSON (env.spec.to_json() raised json's TypeError on it),
    # and the spec rebuilds the very table, not the default one.
    spec = gym.envs.registration.EnvSpec.from_json(env.spec.to_json())
    (rec,) = [w for w in spec.additional_wrappers if w.name == "ResidualControl"]
    again = SteadyStateTable.from_dict(rec.kwargs["table"])
    np.testing.assert_array_equal(again.markers, table.markers)
    np.testing.assert_array_equal(again.grid, table.grid)
    rebuilt = gym.make(spec)
    np.testing.assert_array_equal(rebuilt.controller.table.markers, table.markers)
    rebuilt.close()
    broken = table.to_dict()
    broken["markers"] = broken["markers"][:-1]
    with pytest.raises(ValueError, match="not a steady-state table"):
        SteadyStateTable.from_dict(broken)
    with pytest.raises(ValueError, match="max_kpa"):
        SteadyStateTable.from_dict({**table.to_dict(), "max_kpa": float("nan")})
    with pytest.raises(RuntimeError, match="reset"):
        env.step(np.zeros(4, np.float32))
    env.reset(seed=0)
    with pytest.raises(ValueError, match="4 finite"):
        env.step(np.full(4, np.nan))
    with pytest.raises(ValueError, match="4 finite"):
        env.step(np.zeros(3))


def test_residual_control_on_the_target_moves_where_the_loop_settles(tmp_path):
    from agents.scripted import SteadyStateTable

    table = SteadyStateTable.build(n=7)
    env, ref, ctrl = _closed_loop_pair(table, "target", gain=0.4, damping=1.25, obs_mode="state")
    assert env.action_space.shape == (9,) and "base_action" not in env.observation_space.spaces
    obs, _ = env.reset(seed=5)
    ref_obs, _ = ref.reset(seed=5)
    ctrl.reset(ref_obs)
    for _ in range(30):  # a = 0: the controller exactly
        want = ctrl.act(ref_obs)
        obs, _, _, _, info = env.step(np.zeros(9, np.float32))
        np.testing.assert_allclose(info["base_action"], want, atol=1e-6)
        ref_obs, *_ = ref.step(want)
        np.testing.assert_allclose(obs["markers"], ref_obs["markers"], atol=1e-6)
    # Aiming every marker 5 mm * 0.6 = 3 mm towards +x settles the finger off the target
    # towards +x, where the integral of the command mode would have removed any offset.
    a = np.tile([0.6, 0.0, 0.0], 3).astype(np.float32)
    for _ in range(60):
        obs, _, _, _, info = env.step(a)
    offset_mm = (obs["markers"] - obs["target"]).reshape(3, 3) * 100.0
    assert offset_mm[2, 0] > 1.0 and info["marker_error_mm"] > 1.0, offset_mm
    with pytest.raises(ValueError, match="9 finite"):
        env.step(np.zeros(4, np.float32))
    # rl-zoo3's spec with keywords builds it, the table from a shared cache file.
    path = tmp_path / "table.npz"
    table.save(path)
    spec = {"agents.wrappers.ResidualControl": {"mode": "target", "target_mm": 2.0, "table": str(path)}}
    wrapped = wrapper_from_spec(spec)(gym.make("SoftFingerReach-v0", obs_mode="state"))
    assert wrapped.mode == "target" and wrapped.target_mm == 2.0
    np.testing.assert_array_equal(wrapped.controller.table.markers, table.markers)
    # Evaluation steps a policy through it with the wrapper's 9 actions, not the env's 4.
    from agents.evaluation import run_episodes

    class Zero:
        def predict(self, obs, state=None, episode_start=None, deterministic=True):
            return np.zeros(9, np.float32), state

    (rec,) = run_episodes(Zero(), "SoftFingerReach-v0", {"obs_mode": "state"}, seeds=[0], env_wrapper=spec)
    assert rec["marker_error_mm"] < 0.5  # the controller alone reaches a nominal target


def test_residual_control_charges_its_correction_only_where_asked():
    from agents.scripted import SteadyStateTable
    from agents.wrappers import ResidualControl

    table = SteadyStateTable.build(n=7)
    free = ResidualControl(gym.make("SoftFingerReach-v0", obs_mode="state"), mode="target", table=table)
    charged = ResidualControl(gym.make("SoftFingerReach-v0", obs_mode="state"), mode="target", table=table,
                              action_cost=0.3)
    assert free.action_cost == 0.0 and charged._saved_kwargs["action_cost"] == 0.3
    free.reset(seed=2)
    charged.reset(seed=2)
    rng = np.random.default_rng(0)
    for _ in range(10):
        a = rng.uniform(-1.2, 1.2, 9).astype(np.float32)  # beyond the range: clipped, and charged as clipped
        _, r_free, _, _, i_free = free.step(a)
        _, r_charged, _, _, i_charged = charged.step(a)
        cost = -0.3 * float(np.mean(np.clip(a.astype(np.float64), -1, 1) ** 2))
        assert i_free["reward_residual"] == 0.0 and i_charged["reward_residual"] == pytest.approx(cost, rel=1e-12)
        # The same command and motion: the rewards differ by the charge alone.
        assert r_charged == pytest.approx(r_free + cost, abs=1e-12)
        assert i_charged["marker_error_mm"] == i_free["marker_error_mm"]
    for bad in (-0.1, float("nan"), "1"):
        with pytest.raises(ValueError, match="action_cost"):
            ResidualControl(gym.make("SoftFingerReach-v0", obs_mode="state"), table=table, action_cost=bad)


@pytest.mark.parametrize("a, gain, damping", [((0.0, 0.0), 0.4, 1.25), ((1.0, -1.0), 0.8, 0.0), ((-1.0, 0.5), 0.2, 1.875)])
def test_residual_control_on_the_gains_is_the_controller_with_those_gains(a, gain, damping):
    from agents.scripted import ClosedLoopController, SteadyStateTable
    from agents.wrappers import ResidualControl

    table = SteadyStateTable.build(n=7)
    kw = {"obs_mode": "state", "tip_payload_g": 20.0}  # a swinging finger, where the damping matters
    env = ResidualControl(gym.make("SoftFingerReach-v0", **kw), mode="gains", table=table)
    assert env.action_space.shape == (2,) and "base_action" not in env.observation_space.spaces
    ref = gym.make("SoftFingerReach-v0", **kw)
    ctrl = ClosedLoopController(table, gain=gain, damping=damping)
    obs, _ = env.reset(seed=3)
    ref_obs, _ = ref.reset(seed=3)
    ctrl.reset(ref_obs)
    for _ in range(40):
        obs, _, _, _, info = env.step(np.array(a, np.float32))
        ref_obs, *_ = ref.step(ctrl.act(ref_obs))
        np.testing.assert_allclose(obs["markers"], ref_obs["markers"], atol=1e-9)
    assert (info["gain"], info["damping"]) == pytest.approx((gain, damping))
    # The gain stays within the controller's (0, 1]: twice 0.7 is 1.
    fast = ResidualControl(gym.make("SoftFingerReach-v0", **kw), mode="gains", table=table, gain=0.7)
    fast.reset(seed=0)
    assert fast.step(np.array([1.0, 0.0], np.float32))[4]["gain"] == 1.0
    with pytest.raises(ValueError, match="2 finite"):
        env.step(np.zeros(9, np.float32))


def test_the_error_integral_sums_the_clipped_marker_error_and_starts_afresh_each_episode():
    from agents.wrappers import ErrorIntegral

    env = ErrorIntegral(gym.make("SoftFingerReach-v0", obs_mode="state"), gain=0.5, clip_mm=3.0)
    assert env.observation_space["error_integral"].shape == (9,)
    for seed in (1, 2):
        obs, _ = env.reset(seed=seed)
        want = np.zeros(9)
        for t in range(25):
            error = (obs["target"].astype(np.float64) - obs["markers"]) * 100.0  # mm
            want = np.clip(want + 0.5 * np.clip(error, -3.0, 3.0) / 100.0, -1.0, 1.0)
            np.testing.assert_allclose(obs["error_integral"], want, atol=1e-6)
            assert env.observation_space.contains(obs)
            obs, *_ = env.step(np.array([0.3, -1.0, -1.0, -1.0], np.float32) if t < 12 else np.zeros(4, np.float32))
    with pytest.raises(ValueError, match="gain"):
        ErrorIntegral(gym.make("SoftFingerReach-v0", obs_mode="state"), gain=0.0)
    with pytest.raises(ValueError, match="'markers' and 'target'"):
        ErrorIntegral(gym.make("SoftFingerReach-v0", obs_mode="image"))


def test_net_command_splits_the_bend_onto_one_chamber_per_axis_and_reaches_the_target():
    from agents.wrappers import NetCommand

    env = NetCommand(gym.make("SoftFingerReach-v0", obs_mode="state"))
    assert env.action_space.shape == (2,)
    # x = (right - left) / P_max, y = (down - up) / P_max; -1 = 0 kPa, +1 = P_max.
    np.testing.assert_allclose(env.action(np.array([0.5, -0.25])), [-0.5, -1.0, -1.0, 0.0])
    np.testing.assert_allclose(env.action(np.array([-2.0, 0.75])), [-1.0, 0.5, 1.0, -1.0])  # clipped at -1
    _, info = env.reset(seed=3)
    p = env.unwrapped.target.pressure_kpa / env.unwrapped.max_kpa  # the target's own pressures (one chamber per axis)
    net = np.array([p[3] - p[2], p[1] - p[0]])
    assert np.abs(net).max() > 0.3  # a real bend
    for _ in range(90):
        _, _, _, _, info = env.step(net.astype(np.float32))
    # Holding the target's net command is the open loop on its own finger: exact.
    assert info["marker_error_mm"] < 0.2 and info["is_success"]
    np.testing.assert_allclose(info["pressure_kpa"], env.unwrapped.target.pressure_kpa, atol=0.5)
    with pytest.raises(ValueError, match="net command of 2 finite numbers"):
        env.step(np.array([0.1, np.nan], np.float32))
    with pytest.raises(ValueError, match="needs the environments' four chamber commands"):
        NetCommand(env)  # already two-dimensional
    import warnings

    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        check_env(make_env("SoftFingerReach-v0", {"obs_mode": "state"}, "agents.wrappers.NetCommand"), skip_render_check=True)
    assert [str(w.message) for w in caught if "different from the unwrapped" not in str(w.message)] == []
    env.close()


def test_precision_reward_adds_the_exponential_of_the_true_marker_error_and_nothing_else():
    from agents.wrappers import PrecisionReward

    inner = gym.make("SoftFingerReach-v0", obs_mode="state")
    env = PrecisionReward(gym.make("SoftFingerReach-v0", obs_mode="state"), weight=0.5, scale_mm=2.0)
    obs_a, _ = inner.reset(seed=4)
    obs_b, _ = env.reset(seed=4)
    np.testing.assert_array_equal(obs_a["markers"], obs_b["markers"])
    action = 2.0 * inner.unwrapped.target.pressure_kpa / inner.unwrapped.max_kpa - 1.0  # the target's own command
    bonuses = []
    for _ in range(90):
        obs_a, r_a, *_, info_a = inner.step(action.astype(np.float32))
        obs_b, r_b, *_, info_b = env.step(action.astype(np.float32))
        np.testing.assert_array_equal(obs_a["markers"], obs_b["markers"])  # the reward only, not the dynamics
        assert info_b["reward_precision"] == pytest.approx(0.5 * np.exp(-info_a["marker_error_mm"] / 2.0), rel=1e-12)
        assert r_b == pytest.approx(r_a + info_b["reward_precision"], rel=1e-12)
        bonuses.append(info_b["reward_precision"])
    # Far at the start (nearly nothing), on the target at the end (nearly the whole weight).
    assert bonuses[0] < 0.01 and bonuses[-1] > 0.45 and info_b["is_success"]
    for kwargs, match in (({"scale_mm": 0.0}, "scale_mm must be in"), ({"weight": float("nan")}, "weight must be in")):
        with pytest.raises(ValueError, match=match):
            PrecisionReward(inner, **kwargs)
    spec = make_env("SoftFingerReach-v0", {"obs_mode": "state"},
                    [{"agents.wrappers.PrecisionReward": {"scale_mm": 1.0}}]).spec
    assert spec.additional_wrappers[-1].kwargs == {"weight": 1.0, "scale_mm": 1.0}
    inner.close()
    env.close()
