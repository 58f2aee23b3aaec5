"""The closed-loop benchmark end to end on a tiny budget: tables, plots, resume."""

from __future__ import annotations

import json

import pytest

from agents.benchmark import ControllerSpec, run_benchmark
from agents.training import train_agent


@pytest.mark.slow
def test_the_benchmark_runs_end_to_end_and_resumes(tmp_path):
    agent = train_agent(tmp_path / "agent", "sac", obs_mode="state", n_timesteps=100, eval_freq=100, eval_episodes=1,
                        progress_bar=False, say=lambda s: None,
                        overrides={"learning_starts": 50, "batch_size": 16, "policy_kwargs": "dict(net_arch=[16])"})
    controllers = [ControllerSpec("open loop", "open_loop", {"obs_mode": "state"}),
                   ControllerSpec("closed loop (perceived)", "closed_loop", {"obs_mode": "perception"}),
                   ControllerSpec("tiny sac", "sb3", {"obs_mode": "state"}, path=str(agent.parent))]
    out = tmp_path / "bench"
    said: list[str] = []
    results = run_benchmark(out, episodes=1, conditions=["nominal", "payload_20g"], controllers=controllers,
                            track_episodes=1, workers=2, say=said.append)
    assert len(results) == 3 * (2 + 2)
    md = (out / "benchmark.md").read_text()
    for name in ("open loop", "closed loop (perceived)", "tiny sac"):
        assert f"| {name} |" in md
    data = json.loads((out / "benchmark.json").read_text())
    ol = data["results"]["reach|open loop|nominal"]
    # The nominal open loop is the calibrated map on its own finger: exact; a payload defeats it.
    assert ol["success_rate"] == 1.0 and ol["marker_error_median_mm"] < 0.2
    assert data["results"]["reach|open loop|payload_20g"]["marker_error_median_mm"] > 5.0
    assert "perception_error_mean_mm" in data["results"]["reach|closed loop (perceived)|nominal"]
    for png in ("success.png", "track_circle.png", "track_sweep.png"):
        assert (out / png).stat().st_size > 1000
    # Started again: nothing is rerun.
    said.clear()
    again = run_benchmark(out, episodes=1, conditions=["nominal", "payload_20g"], controllers=controllers,
                          track_episodes=1, say=said.append)
    assert "already measured" in said[0] and again.keys() == results.keys()
    with pytest.raises(ValueError, match="another configuration"):
        run_benchmark(out, episodes=2, conditions=["nominal"], controllers=controllers, track_episodes=1)
    with pytest.raises(ValueError, match="unknown conditions"):
        run_benchmark(tmp_path / "b2", conditions=["windy"], controllers=controllers)
