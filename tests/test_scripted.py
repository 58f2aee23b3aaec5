"""Scripted controllers: the lookup table inverts the steady state; the integral term
closes the loop where the table's finger is not the one being controlled."""

from __future__ import annotations

import gymnasium as gym
import numpy as np
import pytest

import softfinger_env  # noqa: F401
from agents.scripted import LookupController, LookupIntegralController, SteadyStateTable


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


def test_integral_term_reaches_where_the_table_alone_misses_a_softer_finger(table):
    results = {}
    for name, ctrl in (("lookup", LookupController(table)), ("integral", LookupIntegralController(table))):
        env = gym.make("SoftFingerReach-v0", obs_mode="state", stiffness_scale=0.8)
        errs = []
        for seed in (0, 1, 2):
            obs, _ = env.reset(seed=seed)
            ctrl.reset(obs)
            for _ in range(91):
                obs, _, _, _, info = env.step(ctrl.act(obs))
            errs.append(info["marker_error_mm"])
        env.close()
        results[name] = errs
    assert max(results["integral"]) < 0.1, results
    assert max(results["lookup"]) > 2.0, results  # a 20 % softer finger bends elsewhere
    with pytest.raises(ValueError, match="gain"):
        LookupIntegralController(table, gain=0.0)


def test_the_uncertainty_weight_follows_the_predicted_tip_error(table):
    ctrl = LookupIntegralController(table, trust_mm=1.0)
    obs = {"target": table(np.array([0.3, -0.2])), "markers": table(np.zeros(2))}
    assert ctrl.weight(obs) == 1.0  # no uncertainty entry: a plain integral
    assert ctrl.weight({**obs, "uncertainty": np.array([0.5, 0.5, 0.01])}) == pytest.approx(0.5)  # tip 1 mm
    assert ctrl.weight({**obs, "uncertainty": np.array([0.0, 0.0, 0.03])}) == pytest.approx(0.1)  # tip 3 mm
    assert LookupIntegralController(table).weight({**obs, "uncertainty": np.array([0, 0, 0.03])}) == 1.0
    # One step moves the command by gain * w * J^+ error: a tenth as far at w = 0.1.
    full, damped = LookupIntegralController(table), LookupIntegralController(table, trust_mm=1.0)
    for c in (full, damped):
        c.reset({"target": table(np.zeros(2))})
        c.act({**obs, "uncertainty": np.array([0.0, 0.0, 0.03], np.float32)})
    np.testing.assert_allclose(damped.u, 0.1 * full.u, rtol=1e-5, atol=1e-12)
    assert np.linalg.norm(full.u) > 0.01
    for bad in (0.0, -1.0, float("nan")):
        with pytest.raises(ValueError, match="trust_mm"):
            LookupIntegralController(table, trust_mm=bad)
