"""Pressure paths: the scripted trajectories' values against their documented shapes,
the net-command mapping, and the moving target that follows them."""

from __future__ import annotations

import math

import numpy as np
import pytest

import softfinger_env  # noqa: F401
from softfinger_env import FingerSim
from softfinger_env.envs.targets import MovingTarget, sample_reachable_pressure, steady_state
from softfinger_env.sim.paths import (
    CirclePath,
    LissajousPath,
    RampPath,
    RandomWalkPath,
    StepPath,
    SweepPath,
    cosine_ramp,
    net_to_chambers,
    rise_and_fall,
)

P_MAX = 100.0
UP, DOWN, LEFT, RIGHT = range(4)


def _net(p: np.ndarray) -> np.ndarray:
    """Net command (right - left, down - up) / P_max of chamber pressures."""
    return np.array([p[RIGHT] - p[LEFT], p[DOWN] - p[UP]]) / P_MAX


def test_net_command_splits_onto_one_chamber_per_axis_and_clips():
    np.testing.assert_allclose(net_to_chambers(np.array([0.5, -0.25]), P_MAX), [25.0, 0.0, 0.0, 50.0])
    np.testing.assert_allclose(net_to_chambers(np.array([-1.0, 1.0]), P_MAX), [0.0, 100.0, 100.0, 0.0])
    np.testing.assert_allclose(net_to_chambers(np.array([3.0, -2.0]), 80.0), [80.0, 0.0, 0.0, 80.0])
    np.testing.assert_allclose(net_to_chambers(np.zeros(2), P_MAX), 0.0)


def test_cosine_ramps_rise_and_fall_smoothly_and_clamp():
    assert [rise_and_fall(u) for u in (-1.0, 0.0, 0.5, 1.0, 1.5, 2.0, 3.0)] == pytest.approx([0, 0, 0.5, 1, 0.5, 0, 0], abs=1e-12)
    assert rise_and_fall(0.25) == pytest.approx(0.5 - 0.5 * math.cos(math.pi / 4), rel=1e-12)
    assert [cosine_ramp(u) for u in (-1.0, 0.0, 0.5, 1.0, 1.5, 5.0)] == pytest.approx([0, 0, 0.5, 1, 1, 1], abs=1e-12)
    # Zero slope at the ends: a tiny step moves the level by O(step^2).
    assert cosine_ramp(1e-4) < 1e-7 and 1 - cosine_ramp(1 - 1e-4) < 1e-7


def test_a_ramp_raises_its_chambers_together_and_lowers_them_back():
    path = RampPath((0, 3), 80.0, ramp_s=1.2)
    np.testing.assert_allclose(path(0.0), 0.0)
    np.testing.assert_allclose(path(1.2), [80.0, 0.0, 0.0, 80.0], atol=1e-12)
    np.testing.assert_allclose(path(0.6), [40.0, 0.0, 0.0, 40.0], atol=1e-12)
    np.testing.assert_allclose(path(1.8), [40.0, 0.0, 0.0, 40.0], atol=1e-12)
    np.testing.assert_allclose(path(2.4), 0.0, atol=1e-12)
    np.testing.assert_allclose(path(9.0), 0.0, atol=1e-12)


def test_lissajous_covers_the_square_with_its_drawn_sines():
    path = LissajousPath(np.random.default_rng(5), P_MAX)
    assert np.all((0.4 <= path.amp) & (path.amp <= 1.0)) and np.all((0.1 <= path.freq) & (path.freq <= 0.25))
    for t in (0.0, 1.3, 7.7):
        expected = path.amp * np.sin(2 * math.pi * path.freq * t + path.phase)
        np.testing.assert_allclose(_net(path(t)), expected, atol=1e-12)


def test_reachable_pressures_cover_the_whole_command_square():
    rng = np.random.default_rng(0)
    nets = np.array([_net(sample_reachable_pressure(rng, P_MAX)) for _ in range(4000)])
    assert nets.min() >= -1.0 and nets.max() <= 1.0
    # Uniform on [-1, 1]^2: a quarter in each quadrant, mean 0, variance 1/3 per axis.
    np.testing.assert_allclose(nets.mean(axis=0), 0.0, atol=0.04)
    np.testing.assert_allclose(nets.var(axis=0), 1 / 3, atol=0.02)
    assert (np.abs(nets) > 0.95).any(axis=1).mean() > 0.08  # the edges are drawn, not only the middle


def test_sweep_goes_out_to_each_direction_in_turn_and_back():
    path = SweepPath(np.random.default_rng(1), P_MAX)
    assert 0.5 <= path.amplitude <= 1.0
    leg = 1.25  # out for 1.25 s, back for 1.25 s: 2.5 s a direction
    for k, chamber in enumerate((UP, DOWN, LEFT, RIGHT)):
        t0 = 2 * leg * k
        np.testing.assert_allclose(path(t0), 0.0, atol=1e-9)
        peak = np.zeros(4)
        peak[chamber] = path.amplitude * P_MAX
        np.testing.assert_allclose(path(t0 + leg), peak, atol=1e-9)
        # Cosine ramp: half way out at a quarter of the leg's period, symmetric back.
        np.testing.assert_allclose(path(t0 + leg / 2), peak / 2, atol=1e-9)
        np.testing.assert_allclose(path(t0 + 1.5 * leg), peak / 2, atol=1e-9)
        np.testing.assert_allclose(path(t0 + 0.25 * leg)[chamber], peak[chamber] * (0.5 - 0.5 * math.cos(math.pi / 4)), rtol=1e-9)
    np.testing.assert_allclose(path(10.0 + leg), path(leg), atol=1e-9)  # repeats every 10 s


def test_circle_turns_the_net_command_at_constant_amplitude_after_its_ramp():
    for seed in range(4):
        path = CirclePath(np.random.default_rng(seed), P_MAX)
        assert 0.3 <= path.amplitude <= 0.8 and path.sign in (-1.0, 1.0)
        np.testing.assert_allclose(path(0.0), 0.0, atol=1e-12)
        # Half way through the 1 s ramp: half the amplitude (cosine ramp).
        assert np.linalg.norm(_net(path(0.5))) == pytest.approx(0.5 * path.amplitude, rel=1e-9)
        angles = []
        for t in np.arange(1.0, 5.0, 0.25):
            net = _net(path(t))
            assert np.linalg.norm(net) == pytest.approx(path.amplitude, rel=1e-9)
            angles.append(math.atan2(net[1], net[0]))
        turn = np.diff(np.unwrap(angles))
        # 4 s a turn: 2 pi / 16 per 0.25 s, in the drawn sense.
        np.testing.assert_allclose(turn, path.sign * 2 * math.pi / 16, atol=1e-9)
        ang0 = path.phase0 + path.sign * 2 * math.pi * 1.0 / 4.0
        np.testing.assert_allclose(_net(path(1.0)), path.amplitude * np.array([math.cos(ang0), math.sin(ang0)]), atol=1e-9)
    assert {CirclePath(np.random.default_rng(s), P_MAX).sign for s in range(10)} == {-1.0, 1.0}


def test_random_walk_starts_at_rest_reflects_at_the_edges_and_interpolates_its_knots():
    path = RandomWalkPath(np.random.default_rng(2), P_MAX)
    np.testing.assert_allclose(path(0.0), 0.0)
    t = np.arange(0.0, 400.0, path.dt)
    nets = np.array([_net(path(float(s))) for s in t])
    assert nets.min() >= -1.0 and nets.max() <= 1.0
    knots = np.array(path.knots[: len(t)])
    np.testing.assert_allclose(nets, knots, atol=1e-9)  # at knot times the path is the knot
    steps = np.diff(knots, axis=0)
    inside = np.all(np.abs(knots[1:]) < 0.9, axis=1) & np.all(np.abs(knots[:-1]) < 0.9, axis=1)
    # Increments of speed * sqrt(dt) away from the edges (0.25 * sqrt(0.05) = 0.056).
    np.testing.assert_allclose(steps[inside].std(axis=0), 0.25 * math.sqrt(0.05), rtol=0.08)
    np.testing.assert_allclose(steps[inside].mean(axis=0), 0.0, atol=0.006)
    # Reflection, not clipping: the walk does not pile up on the boundary.
    assert (np.abs(knots) == 1.0).mean() < 0.001 and (np.abs(knots) > 0.9).any()
    mid = _net(path(1.5 * path.dt))
    np.testing.assert_allclose(mid, 0.5 * (knots[1] + knots[2]), atol=1e-9)
    again = RandomWalkPath(np.random.default_rng(2), P_MAX)
    np.testing.assert_array_equal(again(7.3), path(7.3))
    assert not np.array_equal(RandomWalkPath(np.random.default_rng(3), P_MAX)(7.3), path(7.3))


def test_a_moving_target_that_starts_bent_starts_settled_there():
    shadow = FingerSim()
    start = np.array([0.0, 0.0, 0.0, 60.0])
    moving = MovingTarget(shadow, lambda t: start)
    reference = steady_state(FingerSim(), start)
    np.testing.assert_allclose(moving.current.markers_mm, reference.markers_mm, atol=0.05)
    assert moving.current.markers_mm[2, 0] > 20.0  # bent right, not at rest
    assert shadow.time_s == 0.0
    before = moving.current.markers_mm.copy()
    after = moving.advance(33).markers_mm
    np.testing.assert_allclose(after, before, atol=0.01)  # holding the same command: it stays
    shadow.close()


def test_step_commands_hold_each_value_and_reach_the_corners_and_opposing_pairs():
    path = StepPath(np.random.default_rng(4), P_MAX)
    holds = np.diff(np.r_[0.0, path.switch_s])
    assert holds.min() >= 0.15 - 1e-12 and holds.max() <= 0.6 + 1e-12
    t0, t1 = path.switch_s[2], path.switch_s[3]
    np.testing.assert_array_equal(path(t0 + 1e-6), path(t1 - 1e-6))  # constant within a hold
    assert not np.array_equal(path(t0 - 1e-6), path(t0 + 1e-6))  # and a step at the switch
    cmds = path.commands
    assert cmds.min() >= 0.0 and cmds.max() <= P_MAX
    nets = np.array([_net(c) for c in cmds])
    assert (np.abs(nets).max(axis=1) == 1.0).mean() > 0.2  # full-pressure edges and corners
    assert ((cmds[:, UP] > 20) & (cmds[:, DOWN] > 20)).any()  # opposing chambers together


def test_drawn_path_parameters_cover_their_documented_ranges():
    rngs = [np.random.default_rng(s) for s in range(300)]
    circles = [CirclePath(r, P_MAX) for r in rngs[:150]]
    amps = np.array([c.amplitude for c in circles])
    phases = np.array([c.phase0 for c in circles])
    assert 0.3 <= amps.min() < 0.35 and 0.75 < amps.max() <= 0.8
    assert phases.min() < 0.3 and phases.max() > 2 * math.pi - 0.3 and phases.max() < 2 * math.pi
    lis = [LissajousPath(r, P_MAX) for r in rngs[150:]]
    for p in lis:
        assert p.amp.shape == p.freq.shape == p.phase.shape == (2,)
    assert any(abs(p.amp[0] - p.amp[1]) > 0.1 for p in lis) and any(abs(p.freq[0] - p.freq[1]) > 0.05 for p in lis)
    ph = np.concatenate([p.phase for p in lis])
    assert ph.min() < 0.2 and 2 * math.pi - 0.2 < ph.max() < 2 * math.pi
    sweeps = np.array([SweepPath(np.random.default_rng(s), P_MAX).amplitude for s in range(100)])
    assert 0.5 <= sweeps.min() < 0.55 and 0.95 < sweeps.max() <= 1.0


def test_circle_ramps_in_over_its_own_ramp_time():
    path = CirclePath(np.random.default_rng(0), P_MAX, ramp_s=2.0)
    assert np.linalg.norm(_net(path(1.0))) == pytest.approx(0.5 * path.amplitude, rel=1e-9)
    assert np.linalg.norm(_net(path(2.0))) == pytest.approx(path.amplitude, rel=1e-9)


def test_a_fast_random_walk_still_reflects_inside_the_square_on_both_axes_independently():
    walks = [RandomWalkPath(np.random.default_rng(s), P_MAX, speed=3.0) for s in range(3)]
    for w in walks:
        knots = np.array([w._knot(i) for i in range(4000)])
        assert knots.min() >= -1.0 and knots.max() <= 1.0
        assert (knots < -0.95).any(axis=0).all() and (knots > 0.95).any(axis=0).all()  # both edges, both axes
        steps = np.diff(knots, axis=0)
        assert abs(np.corrcoef(steps[:, 0], steps[:, 1])[0, 1]) < 0.1  # x and y walk independently
        assert (np.abs(knots) == 1.0).mean() < 0.01  # reflected, not clipped onto the edge
    # A very fast walk overshoots past the far edge too: clipped into the square.
    wild = RandomWalkPath(np.random.default_rng(9), P_MAX, speed=40.0)
    knots = np.array([wild._knot(i) for i in range(500)])
    assert knots.min() >= -1.0 and knots.max() <= 1.0
    # Every episode seed gets its own walk.
    firsts = {tuple(np.round(RandomWalkPath(np.random.default_rng(s), P_MAX)._knot(3), 12)) for s in range(300)}
    assert len(firsts) == 300


def test_a_moving_target_settles_even_a_small_first_command():
    shadow = FingerSim()
    start = np.array([0.0, 0.0, 0.0, 0.8])  # 0.8 kPa: a tip shift of under a millimetre
    moving = MovingTarget(shadow, lambda t: start)
    rest = MovingTarget(FingerSim(), lambda t: np.zeros(4)).current.markers_mm
    assert np.abs(moving.current.markers_mm - rest).max() > 0.2
    shadow.close()


def test_step_commands_switch_at_their_times_cover_the_square_and_hold_the_last_one():
    path = StepPath(np.random.default_rng(8), P_MAX, duration_s=20.0)
    assert path.switch_s[-1] >= 20.0 and np.all(np.diff(path.switch_s) > 0)
    np.testing.assert_array_equal(path(0.0), path.commands[0])
    np.testing.assert_array_equal(path(path.switch_s[0]), path.commands[1])  # the new command from its switch on
    np.testing.assert_array_equal(path(1e4), path.commands[-1])
    many = [StepPath(np.random.default_rng(s), P_MAX, duration_s=30.0) for s in range(20)]
    cmds = np.concatenate([m.commands for m in many])
    nets = np.array([_net(c) for c in cmds])
    corner = (np.abs(nets) == 1.0).any(axis=1) & np.all(np.isin(nets, (-1.0, 0.0, 1.0)), axis=1)
    assert 0.25 < corner.mean() < 0.35
    assert np.all(np.abs(nets[corner]).max(axis=1) == 1.0)  # never the zero command
    for axis in (0, 1):  # both signs, about as often
        plus, minus = (nets[corner, axis] == 1.0).mean(), (nets[corner, axis] == -1.0).mean()
        assert abs(plus - minus) < 0.1 and plus > 0.2
    assert cmds[~corner].min() < 1.0 and cmds[~corner].max() > 99.0


def test_step_commands_switch_until_the_default_60_s_and_then_hold():
    for seed in range(5):
        path = StepPath(np.random.default_rng(seed), P_MAX)
        assert path.switch_s[-2] < 60.0 <= path.switch_s[-1]
        np.testing.assert_array_equal(path(path.switch_s[-1] + 5.0), path.commands[-1])
