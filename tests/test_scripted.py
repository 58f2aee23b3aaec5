"""Scripted controllers: the lookup table inverts the steady state; the integral term
closes the loop where the table's finger is not the one being controlled."""

from __future__ import annotations

import gymnasium as gym
import numpy as np
import pytest

import softfinger_env  # noqa: F401
from agents.scripted import OpenLoopController, ClosedLoopController, SteadyStateTable


@pytest.fixture(scope="module")
def table():
    return SteadyStateTable.build(n=7)  # coarse: 49 steady states, a few seconds


def test_the_table_holds_steady_states_and_inverts_them(table):
    np.testing.assert_allclose(table(np.zeros(2)), [0, 0, 0.4, 0, 0, 0.7, 0, 0, 1.0], atol=1e-6)
    u = np.array([table.grid[4], table.grid[2]])
    np.testing.assert_allclose(table(u), table.markers[2, 4], atol=1e-12)  # grid points are exact
    np.testing.assert_allclose(table.invert(table.markers[2, 4]), u, atol=1e-6)
    # Right (+x) bends the tip towards +x, down (+y) towards +y.
    j = table.jacobian(np.zeros(2))
    assert j[6, 0] > 0.1 and j[7, 1] > 0.1


def _final_errors(ctrl, seeds, **env_kwargs):
    """Reach's final mean marker error (mm) of `ctrl` on ground truth, one per seed."""
    env = gym.make("SoftFingerReach-v0", obs_mode="state", **env_kwargs)
    errs = []
    for seed in seeds:
        obs, _ = env.reset(seed=seed)
        ctrl.reset(obs)
        for _ in range(91):
            obs, _, _, _, info = env.step(ctrl.act(obs))
        errs.append(info["marker_error_mm"])
    env.close()
    return np.array(errs)


def test_integral_term_reaches_where_the_table_alone_misses_a_softer_finger(table):
    results = {name: _final_errors(ctrl, (0, 1, 2), stiffness_scale=0.8)
               for name, ctrl in (("lookup", OpenLoopController(table)), ("integral", ClosedLoopController(table)))}
    assert max(results["integral"]) < 0.1, results
    assert max(results["lookup"]) > 2.0, results  # a 20 % softer finger bends elsewhere
    for bad in (0.0, 1.5, float("nan"), "0.4", True):  # a string or bool: a ValueError naming it, not a TypeError
        with pytest.raises(ValueError, match="gain"):
            ClosedLoopController(table, gain=bad)


def test_damping_subtracts_the_command_of_the_markers_last_change_and_leaves_the_integral(table):
    from agents.scripted import _D, _U
    from softfinger_env.envs import pressure_to_action
    from softfinger_env.sim.paths import net_to_chambers

    target = table(np.array([0.3, -0.2]))
    seen = [table(np.zeros(2)), table(np.array([0.1, -0.05]))]
    plain, damped = ClosedLoopController(table), ClosedLoopController(table, damping=1.25)
    out = {}
    for name, c in (("plain", plain), ("damped", damped)):
        state, actions = None, []
        for m in seen:
            a, state = c.predict({"target": target, "markers": m}, state)
            actions.append(a)
        out[name] = (actions, state)
    # The first step has no previous markers: no damping; the integral is the same throughout.
    np.testing.assert_array_equal(out["plain"][0][0], out["damped"][0][0])
    np.testing.assert_array_equal(out["plain"][1], out["damped"][1])
    row = out["plain"][1][0]
    u = np.clip(row[_U] + row[_D], -1, 1)
    du = np.linalg.lstsq(table.jacobian(u), seen[1] - seen[0], rcond=None)[0]
    expected = pressure_to_action(net_to_chambers(np.clip(u - 1.25 * du, -1, 1), table.max_kpa), table.max_kpa)
    np.testing.assert_allclose(out["damped"][0][1], expected, atol=1e-6)
    assert np.abs(out["damped"][0][1] - out["plain"][0][1]).max() > 0.01
    for bad in (-0.1, float("nan"), float("inf"), "1.25", None):
        with pytest.raises(ValueError, match="damping"):
            ClosedLoopController(table, damping=bad)


def test_damping_stills_the_swing_of_a_tip_payload_that_the_integral_alone_leaves(table):
    final = {d: _final_errors(ClosedLoopController(table, damping=d), (0, 1, 2, 3), tip_payload_g=40.0) for d in (0.0, 1.25)}
    assert final[1.25].mean() < 0.5 * final[0.0].mean() and final[1.25].max() < 2.0, final


def test_the_uncertainty_weight_follows_the_predicted_tip_error(table):
    ctrl = ClosedLoopController(table, trust_mm=1.0)
    obs = {"target": table(np.array([0.3, -0.2])), "markers": table(np.zeros(2))}
    assert ctrl.weight(obs) == 1.0  # no uncertainty entry: a plain integral
    assert ctrl.weight({**obs, "uncertainty": np.array([0.5, 0.5, 0.01])}) == pytest.approx(0.5)  # tip 1 mm
    assert ctrl.weight({**obs, "uncertainty": np.array([0.0, 0.0, 0.03])}) == pytest.approx(0.1)  # tip 3 mm
    assert ClosedLoopController(table).weight({**obs, "uncertainty": np.array([0, 0, 0.03])}) == 1.0
    # One step moves the command by gain * w * J^+ error: a tenth as far at w = 0.1.
    full, damped = ClosedLoopController(table), ClosedLoopController(table, trust_mm=1.0)
    feedforward = table.invert(obs["target"])
    for c in (full, damped):
        c.reset()
        c.act({**obs, "uncertainty": np.array([0.0, 0.0, 0.03], np.float32)})
    np.testing.assert_allclose(damped.u - feedforward, 0.1 * (full.u - feedforward), rtol=1e-5, atol=1e-12)
    assert np.linalg.norm(full.u - feedforward) > 0.01
    for bad in (0.0, -1.0, float("nan"), "1"):
        with pytest.raises(ValueError, match="trust_mm"):
            ClosedLoopController(table, trust_mm=bad)


def test_per_marker_weights_solve_a_weighted_least_squares(table):
    """marker_weights and uncertainty_floor_mm weigh the rows of the feedback's least
    squares (the integral's and the damping term's): a tip reading the CNN says it
    reads far worse than the other markers barely moves the command."""
    u_true = np.array([0.3, -0.2])
    target = table(u_true)
    markers = table(np.zeros(2))
    markers_bad_tip = markers.copy()
    markers_bad_tip[6:] += 0.05  # the tip read 5 mm off in x, y and z
    obs = {"target": target, "markers": markers_bad_tip}
    ff = table.invert(target)
    j = table.jacobian(np.clip(ff, -1, 1))
    error = target - markers_bad_tip

    def step(ctrl, o):
        ctrl.reset()
        ctrl.act(o)
        return (ctrl.u - ff) / ctrl.gain

    # Markers 1 and 2 only: the least squares of their six rows, the tip ignored.
    only12 = ClosedLoopController(table, marker_weights=(1, 1, 0), uncertainty_floor_mm=None)
    np.testing.assert_allclose(step(only12, obs), np.linalg.lstsq(j[:6], error[:6], rcond=None)[0], rtol=1e-9)
    assert only12.row_weights(obs).tolist() == [1.0] * 6 + [0.0] * 3
    # Weighted by the predicted error: floor 0.25 mm, markers 1 and 2 read to 0.25 mm,
    # the tip to 5 mm -> weights 1/2, 1/2 and 0.0025 / (0.0625 + 25) = 0.0024938.
    unc = {**obs, "uncertainty": np.array([0.0025, 0.0025, 0.05])}
    weighted = ClosedLoopController(table)  # the default floor, 0.25 mm
    assert weighted.uncertainty_floor_mm == 0.25
    w = weighted.row_weights(unc)
    np.testing.assert_allclose(w, np.repeat([0.5, 0.5, 0.0625 / 25.0625], 3), rtol=1e-9)
    r = np.sqrt(w)
    np.testing.assert_allclose(step(weighted, unc), np.linalg.lstsq(j * r[:, None], error * r, rcond=None)[0], rtol=1e-9)
    # Its step is nearer the tip-free one than the plain loop's, which the bad tip pulls away.
    plain = ClosedLoopController(table, uncertainty_floor_mm=None)
    ref = step(only12, obs)
    assert np.linalg.norm(step(weighted, unc) - ref) < 0.1 * np.linalg.norm(step(plain, unc) - ref)
    # No uncertainty entry (true markers): marker_weights alone, here the plain loop.
    assert weighted.row_weights(obs).tolist() == [1.0] * 9
    np.testing.assert_allclose(step(weighted, obs), step(plain, obs), rtol=1e-12)
    # Only the ratios count: equal uncertainties give the unweighted step.
    same = {**obs, "uncertainty": np.full(3, 0.01)}
    np.testing.assert_allclose(step(weighted, same), step(plain, obs), rtol=1e-9)
    # A non-finite uncertainty moves nothing.
    for bad_unc in ([np.nan, 0.01, 0.01], [0.01, np.inf, 0.01]):
        assert np.allclose(step(weighted, {**obs, "uncertainty": np.array(bad_unc)}), 0.0)
    with pytest.raises(ValueError, match="one value per marker"):
        weighted.row_weights({**obs, "uncertainty": np.zeros(9)})
    # The damping term solves the same weighted least squares, on the markers' change.
    damped = ClosedLoopController(table, damping=1.25)
    damped.reset()
    first = {**unc, "markers": markers}
    damped.act(first)
    d_before = damped._state[0, 2:4].copy()
    a = damped.act(unc)  # the markers moved by the bad tip's 5 mm
    u_int = np.clip(ff + damped._state[0, 2:4], -1, 1)
    move = np.linalg.lstsq(table.jacobian(u_int) * r[:, None], (markers_bad_tip - markers) * r, rcond=None)[0]
    from agents.scripted import net_to_chambers, pressure_to_action
    want = pressure_to_action(net_to_chambers(np.clip(u_int - 1.25 * move, -1, 1), table.max_kpa), table.max_kpa)
    np.testing.assert_allclose(a, want, atol=1e-6)
    assert not np.allclose(d_before, damped._state[0, 2:4])
    for bad in ((1, 1), (0, 0, 0), (1, -1, 1), (1, float("inf"), 1), ("1", "1", "1"), (True, True, True), "abc", 3.0):
        with pytest.raises(ValueError, match="marker_weights"):
            ClosedLoopController(table, marker_weights=bad)
    for bad in (0.0, -0.5, float("nan"), float("inf"), "0.25", True):
        with pytest.raises(ValueError, match="uncertainty_floor_mm"):
            ClosedLoopController(table, uncertainty_floor_mm=bad)


def test_predict_is_sb3s_interface_batched_and_reset_by_episode_start(table):
    ctrl = ClosedLoopController(table, lookahead_steps=2.0)
    rng = np.random.default_rng(0)
    targets = [table(rng.uniform(-0.8, 0.8, 2)) for _ in range(3)]
    markers = [table(rng.uniform(-0.8, 0.8, 2)) for _ in range(3)]
    batch = {"target": np.stack(targets).astype(np.float32), "markers": np.stack(markers).astype(np.float32)}
    actions, state = ctrl.predict(batch)
    actions2, state2 = ctrl.predict(batch, state)
    assert actions.shape == (3, 4) and state.shape == (3, 22)
    for i in range(3):  # row i of the batch is what one env alone gets
        one = {k: v[i] for k, v in batch.items()}
        a, s = ctrl.predict(one)
        a2, _ = ctrl.predict(one, s)
        np.testing.assert_allclose(a, actions[i], atol=1e-6)
        np.testing.assert_allclose(a2, actions2[i], atol=1e-6)
    assert not np.allclose(actions2, actions)  # the integral moved
    # episode_start wipes a row's memory: its action is the first step's again.
    a3, _ = ctrl.predict(batch, state2, episode_start=np.array([True, False, False]))
    np.testing.assert_allclose(a3[0], actions[0], atol=1e-6)
    assert not np.allclose(a3[1], actions[0 + 1])
    # The open loop never reads the markers.
    ol = OpenLoopController(table)
    a_ol, _ = ol.predict(batch)
    a_ol2, _ = ol.predict({**batch, "markers": batch["markers"] + 0.1})
    np.testing.assert_array_equal(a_ol, a_ol2)
    for bad in (-1.0, float("inf"), "3"):
        with pytest.raises(ValueError, match="lookahead_steps"):
            OpenLoopController(table, lookahead_steps=bad)


def test_look_ahead_follows_a_moving_target_closer(table):
    from agents.evaluation import run_episodes, summarize

    rms = {}
    for k in (0.0, 3.0):
        s = summarize(run_episodes(ClosedLoopController(table, gain=0.15, moving_mm=None, lookahead_steps=k), "SoftFingerTrack-v0",
                                   {"obs_mode": "state", "trajectory": "circle"}, seeds=[0]))
        rms[k] = s["tip_rms_mm"]
    assert rms[3.0] < 0.5 * rms[0.0], rms


def test_the_settling_gate_keeps_a_fast_integral_stable_under_a_payload(table):
    ctrl = ClosedLoopController(table)
    assert ctrl.settle_weight(np.zeros(9), np.full(9, np.nan)) == 1.0  # no previous frame yet
    step = np.zeros(9)
    step[8] = 0.0066  # the tip moved 0.66 mm (units of 100 mm): the gate halves the step
    assert ctrl.settle_weight(step, np.zeros(9)) == pytest.approx(0.5)
    assert ClosedLoopController(table, moving_mm=None).settle_weight(step, np.zeros(9)) == 1.0
    errors = {}
    for name, c in (("gated", ctrl), ("ungated", ClosedLoopController(table, moving_mm=None))):
        env = gym.make("SoftFingerReach-v0", obs_mode="state", tip_payload_g=20.0)
        errs = []
        for seed in (0, 1, 2):
            obs, _ = env.reset(seed=seed)
            state = None
            for _ in range(91):
                action, state = c.predict(obs, state)
                obs, _, _, _, info = env.step(action)
            errs.append(info["marker_error_mm"])
        env.close()
        errors[name] = errs
    assert max(errors["gated"]) < 2.0, errors
    assert max(errors["ungated"]) > 5.0, errors  # the same gain without the gate overshoots
    for bad in (0.0, float("nan"), "0.66"):
        with pytest.raises(ValueError, match="moving_mm"):
            ClosedLoopController(table, moving_mm=bad)
