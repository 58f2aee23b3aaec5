"""The closed-loop benchmark end to end on a tiny budget: tables, plots, resume."""

from __future__ import annotations

import json

import pytest

from agents.benchmark import ControllerSpec, run_benchmark, select_controllers
from agents.training import train_agent


@pytest.mark.slow
def test_the_benchmark_runs_end_to_end_and_resumes(tmp_path, monkeypatch):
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
    # Track cells measured with another look-ahead are not mixed with new ones.
    import agents.benchmark as bm

    monkeypatch.setattr(bm, "LOOKAHEAD_STEPS", bm.LOOKAHEAD_STEPS + 0.5)
    with pytest.raises(ValueError, match="another configuration"):
        run_benchmark(out, episodes=1, conditions=["nominal", "payload_20g"], controllers=controllers,
                      track_episodes=1, say=said.append)
    with pytest.raises(ValueError, match="unknown conditions"):
        run_benchmark(tmp_path / "b2", conditions=["windy"], controllers=controllers)


def test_track_cells_alone_give_the_track_table_and_plots(tmp_path):
    """No Reach conditions: only the Track cells, a Track table, no Reach tables or plot."""
    from agents.scripted import SteadyStateTable

    out = tmp_path / "track"
    SteadyStateTable.build(n=11).save(out / "table.npz")  # a coarse map is enough here and quicker to build
    results = run_benchmark(out, episodes=1, conditions=[], controllers=[ControllerSpec("open loop", "open_loop", {"obs_mode": "state"})],
                            track_episodes=1, say=lambda s: None)
    assert sorted(results) == ["track|open loop|circle", "track|open loop|sweep"]
    md = (out / "benchmark.md").read_text()
    assert md.startswith("# Benchmark: Track only") and "Reach" not in md
    rms = json.loads((out / "benchmark.json").read_text())["results"]["track|open loop|circle"]["tip_rms_mm"]
    assert f"| open loop | {rms:.2f} |" in md and 0 < rms < 2.0  # the look-ahead map follows the nominal circle
    assert not (out / "success.png").exists() and (out / "track_circle.png").stat().st_size > 1000


def test_select_controllers_keeps_the_benchmarks_order_and_refuses_unknown_names():
    specs = [ControllerSpec(n, "open_loop") for n in ("open loop", "closed loop (perceived)", "sac")]
    assert [s.name for s in select_controllers(specs, ["sac", "open loop"])] == ["open loop", "sac"]
    assert select_controllers(specs, None) == specs
    for bad in (["open-loop"], ["sac", "sacc"], []):
        with pytest.raises(ValueError, match=r"controllers must be among \['open loop', 'closed loop \(perceived\)', 'sac'\]"):
            select_controllers(specs, bad)


def test_benchmark_controllers_runs_only_the_named_rows(tmp_path, monkeypatch):
    """`softfinger benchmark --controllers A B` hands run_benchmark A and B alone, shipped names included."""
    import agents.benchmark as bm
    from agents.cli import main

    seen = {}

    def fake_run(out, controllers, **kw):
        seen["names"] = [c.name for c in controllers]
        (tmp_path / "b" / "benchmark.md").write_text("table")
        return {}

    monkeypatch.setattr(bm, "run_benchmark", fake_run)
    assert main(["benchmark", "--out", str(tmp_path / "b"), "--quick",
                 "--controllers", "sac-reach-randomized", "closed loop (perceived)"]) == 0
    assert seen["names"] == ["closed loop (perceived)", "sac-reach-randomized"]
