"""The demo: the video holds what the run measured, the numbers are the environment's,
and the outside view draws its curves where the finger is."""

from __future__ import annotations

import csv
import dataclasses
import json

import gymnasium as gym
import numpy as np
import pytest

import softfinger_env  # noqa: F401
from agents.demo import Composer, DemoConfig, draw_bars, make_controller, run_demo
from softfinger_env.envs.overlay import PERCEIVED_RGBA, TRUE_RGBA, rgb255


@pytest.fixture(scope="module")
def table_path(tmp_path_factory):
    from agents.scripted import SteadyStateTable

    path = tmp_path_factory.mktemp("table") / "table.npz"
    SteadyStateTable.build(n=9).save(path)
    return str(path)


@pytest.fixture(scope="module")
def demo(tmp_path_factory, table_path):
    out = tmp_path_factory.mktemp("demo") / "d"
    cfg = DemoConfig(seconds=0.5, gif_seconds=0.5, gif_fps=10, table=table_path)
    return run_demo(out, cfg, progress=False), cfg


def test_the_video_has_a_frame_per_step_and_the_gif_an_excerpt(demo):
    import imageio.v2 as imageio
    import imageio.v3 as iio

    result, cfg = demo
    reader = imageio.get_reader(result.files["video"])
    assert reader.get_meta_data()["size"] == (1280, 720) and reader.get_meta_data()["fps"] == cfg.fps
    assert reader.count_frames() == 30  # 2 segments x 15 steps (0.5 s at 30 Hz)
    first = reader.get_data(0)
    reader.close()
    gif = iio.imread(result.files["gif"])
    assert gif.shape[1:3] == (360, 640) and len(gif) == 6  # 0.25 s a segment at 10 of 30 fps, 2 segments
    # The still is a frame of the video, not a blank canvas: it shows the grid's greys and the chamber's red.
    still = iio.imread(result.files["frame"])[:, :, :3]
    assert still.shape == (720, 1280, 3) and np.abs(still.astype(int) - first.astype(int)).mean() < 60
    r, g, b = (still[..., k].astype(int) for k in range(3))
    reds = (r > 60) & (r > 2 * g) & (r > 2 * b)
    assert reds[:240, 640:960].mean() > 0.3  # the embedded camera sees the red base region


def test_the_numbers_are_the_environments_and_the_summary_is_their_statistics(demo, table_path):
    result, cfg = demo
    rows = list(csv.DictReader(result.files["steps"].open()))
    assert [r["segment"] for r in rows] == ["star"] * 15 + ["circle"] * 15
    # Replay the circle segment independently: same controller, seed, env.
    ctrl, _ = make_controller("closed-loop", table_path)
    env = gym.make("SoftFingerTrack-v0", trajectory="circle")
    obs, _ = env.reset(seed=cfg.seed + 1)
    state, start, errors = None, np.ones(1, bool), []
    for _ in range(15):
        a, state = ctrl.predict(obs, state=state, episode_start=start, deterministic=True)
        start = np.zeros(1, bool)
        obs, _, _, _, info = env.step(np.asarray(a, np.float32).reshape(4))
        errors.append(info["tip_error_mm"])
    env.close()
    np.testing.assert_allclose([float(r["tip_error_mm"]) for r in rows[15:]], errors, rtol=1e-9)
    seg = {s["segment"]: s for s in result.summary["segments"]}
    e = np.array(errors)
    assert seg["circle"]["tip_rms_mm"] == pytest.approx(np.sqrt((e**2).mean()))
    assert seg["circle"]["tip_mean_mm"] == pytest.approx(e.mean())
    assert seg["star"]["legs"][0]["leg"] == "up"  # the first 0.5 s of the star goes up
    md = result.files["summary_md"].read_text()
    assert f"| **circle** | 15 | {e.mean():.2f} | {np.sqrt((e**2).mean()):.2f} |" in md


def test_a_finished_demo_is_not_run_again_and_another_config_is_refused(demo):
    result, cfg = demo
    stamp = result.files["video"].stat().st_mtime_ns
    again = run_demo(result.out, cfg, progress=False)
    assert again.summary == json.loads((result.out / "summary.json").read_text())
    assert result.files["video"].stat().st_mtime_ns == stamp
    with pytest.raises(ValueError, match="another config"):
        run_demo(result.out, DemoConfig(seconds=0.5, seed=3, table=cfg.table), progress=False)


def test_bad_demo_configs_name_the_value():
    with pytest.raises(ValueError, match="zigzag"):
        DemoConfig(segments=("zigzag",))
    with pytest.raises(ValueError, match="seconds"):
        DemoConfig(seconds=-1.0)
    with pytest.raises(ValueError, match="no agent at 'nosuch'"):
        run_demo("/nonexistent/never-made", DemoConfig(controller="nosuch"), progress=False)


def test_the_bars_are_as_long_as_the_probabilities():
    panel = np.full((240, 320, 3), 248, np.uint8)
    draw_bars(panel, np.array([0.25, 0.5, 0.0, 1.0]), "left")
    colour = np.array(rgb255(PERCEIVED_RGBA))
    filled = (np.abs(panel.astype(int) - colour).sum(axis=2) < 10)
    step = (240 - 44 - 10) // 4
    lengths = [filled[44 + k * step + step // 2].sum() for k in range(4)]
    full = lengths[3]
    assert full > 150
    np.testing.assert_allclose(np.array(lengths) / full, [0.25, 0.5, 0.0, 1.0], atol=0.02)
    # the true direction ("left", third) is outlined in the true curve's colour
    outline = np.abs(panel.astype(int) - np.array(rgb255(TRUE_RGBA))).sum(axis=2) < 10
    assert outline[44 + 2 * step: 44 + 3 * step].any() and not outline[44: 44 + step].any()


def test_the_boundary_panel_is_method_b_of_the_frame():
    from perception.preprocess import MethodB

    env = gym.make("SoftFingerReach-v0", obs_mode="state")
    env.reset(seed=4)
    frame = env.unwrapped.render_embedded()
    env.close()
    comp = Composer("t", "loop-A", 1.0, [(0.0, "star")])
    np.testing.assert_array_equal(comp.boundary(frame)[..., 0] > 0, MethodB().boundary(frame) > 0)


def test_the_outside_view_draws_the_curves_over_the_finger_where_it_is():
    env = gym.make("SoftFingerTrack-v0", trajectory="circle", render_mode="rgb_array")
    env.reset(seed=0)
    for _ in range(45):
        env.step(np.array([1.0, -1.0, -1.0, 0.2], np.float32))  # bent up, a little right
    u = env.unwrapped
    plain = u.sim.render_overview(640, 480)
    # The projection puts the marker dots (green in the picture) where the camera sees them.
    px = np.round(u.sim.overview_pixels(u.sim.markers_mm(), 640, 480)).astype(int)
    green = [(lambda p: p[1] > p[0] + 40 and p[1] > p[2] + 40)(plain[r, c].astype(int)) for c, r in px]
    assert sum(green) >= 3, (px, [plain[r, c] for c, r in px])
    frame = env.render()
    assert frame.shape == (480, 640, 3)
    env.close()
    # The perceived (magenta) and true (blue) curves are drawn near the true tip.
    c, r = px[-1]
    win = frame[r - 12:r + 13, c - 12:c + 13].astype(int)
    for rgba in (PERCEIVED_RGBA, TRUE_RGBA):
        assert (np.abs(win - np.array(rgb255(rgba))).sum(axis=2) < 60).any(), rgba


def test_the_stage_is_seen_by_no_sensor_camera():
    from softfinger_env import FingerSim

    with FingerSim() as sim:
        sim.reset(seed=0)
        sim.set_pressure_command([0, 0, 100, 0])
        sim.advance(0.5)
        emb, labels = sim.render_embedded(), sim.render_labels()
        stage = [i for i in range(sim.model.ngeom) if sim.model.geom(i).name.startswith("stage_")]
        assert len(stage) == 3
        sim.model.geom_rgba[stage] = [1.0, 0.0, 1.0, 1.0]  # paint it: a sensor seeing it would change
        sim.model.geom_matid[stage] = -1
        np.testing.assert_array_equal(sim.render_embedded(), emb)
        for view, img in sim.render_labels().items():
            np.testing.assert_array_equal(img, labels[view])
        seen = sim.render_overview(320, 240).astype(int)  # the overview does see it: shaded magenta
        assert ((seen[..., 1] < 10) & (seen[..., 0] > 100) & (np.abs(seen[..., 0] - seen[..., 2]) < 5)).mean() > 0.5


def test_a_model_without_an_uncertainty_head_runs_the_demo(tmp_path, table_path):
    import math

    result = run_demo(tmp_path / "b", DemoConfig(weights="default-B", seconds=0.2, segments=("circle",), gif_seconds=0,
                                                 table=table_path), progress=False)
    rows = list(csv.DictReader(result.files["steps"].open()))
    assert len(rows) == 6 and all(math.isnan(float(r["sensor_tip_uncertainty_mm"])) for r in rows)
    assert all(0 <= float(r["sensor_tip_error_mm"]) < 50 for r in rows)


def test_a_policy_runs_in_the_env_it_was_trained_for_and_other_weights_are_refused(tmp_path):
    with pytest.raises(ValueError, match="trained on the perception model 'loop-A', not 'default-B'"):
        run_demo(tmp_path / "s", DemoConfig(controller="sac-reach-perception", weights="default-B", seconds=0.2),
                 progress=False)
    with pytest.raises(ValueError, match="repeat"):
        DemoConfig(segments=("circle", "circle"))


def test_without_weights_a_policy_runs_on_the_model_it_was_trained_on_and_a_scripted_loop_on_the_default(tmp_path):
    import json

    from softfinger_env.envs.perceived import DEFAULT_PERCEPTION_MODEL

    sac = run_demo(tmp_path / "s", DemoConfig(controller="sac-reach-perception", seconds=0.1, segments=("circle",),
                                              gif_seconds=0), progress=False)
    assert json.loads(sac.files["summary_json"].read_text())["perception"] == "loop-A" != DEFAULT_PERCEPTION_MODEL
    # Run again, it is complete: the resolved weights are the config it compares with.
    assert run_demo(tmp_path / "s", DemoConfig(controller="sac-reach-perception", seconds=0.1, segments=("circle",),
                                               gif_seconds=0), progress=False).summary == sac.summary


def test_a_finished_demo_under_an_earlier_default_model_is_reported_not_refused(demo, tmp_path, capsys):
    """A demo folder made by 0.14.0 or by 0.15.0-0.22.0 recorded its then-default model
    (loop-AP48k, loop-AP72k, read mirror-averaged); the README's command run again after
    an upgrade says what it holds instead of refusing it, while naming another model is
    still another config."""
    import shutil

    result, cfg = demo
    old = tmp_path / "d014"
    shutil.copytree(result.out, old)
    summary = json.loads((old / "summary.json").read_text())
    assert summary["config"]["weights"] == "loop-AP120k-bent" and summary["config"]["mirror_average"] is True
    for earlier in ("loop-AP72k", "loop-AP48k"):
        summary["config"]["weights"] = earlier
        (old / "summary.json").write_text(json.dumps(summary))
        again = run_demo(old, cfg, progress=False)
        assert again.summary["config"]["weights"] == earlier
        assert f"finished demo made with {earlier}, an earlier version's default perception" in capsys.readouterr().err
    with pytest.raises(ValueError, match="another config"):
        run_demo(old, dataclasses.replace(cfg, weights="loop-AP72k"), progress=False)
    summary["config"].update(weights="loop-A", mirror_average=False)  # never the default
    (old / "summary.json").write_text(json.dumps(summary))
    with pytest.raises(ValueError, match="another config"):
        run_demo(old, cfg, progress=False)


def test_a_policy_with_a_two_dimensional_action_runs_the_demo(tmp_path):
    """sac-reach-net-command acts through agents.wrappers.NetCommand: the demo steps the
    wrapped env with the policy's own action shape (it once reshaped every action to 4)."""
    import json

    res = run_demo(tmp_path / "n", DemoConfig(controller="sac-reach-net-command", seconds=0.2, segments=("circle",),
                                              gif_seconds=0), progress=False)
    with open(res.files["steps"]) as f:
        rows = list(csv.DictReader(f))
    assert len(rows) == 6 and json.loads(res.files["summary_json"].read_text())["perception"] == "loop-AP72k"
    errors = [float(r["tip_error_mm"]) for r in rows]
    assert all(np.isfinite(errors)) and max(errors) < 20.0, errors  # a circle starting near rest, held near it


def test_the_demo_runs_the_marker_filter_it_is_given(tmp_path, table_path):
    # The sensor column is the filtered reading: a replay in an env with that filter gives it.
    cfg = DemoConfig(seconds=0.3, segments=("circle",), gif_seconds=0, table=table_path,
                     perception_filter="filter-AP120k-bent-1320")
    result = run_demo(tmp_path / "f", cfg, progress=False)
    rows = list(csv.DictReader(result.files["steps"].open()))
    ctrl, _ = make_controller("closed-loop", table_path)
    got = {}
    for filt in ("filter-AP120k-bent-1320", None):
        env = gym.make("SoftFingerTrack-v0", trajectory="circle", perception_filter=filt)
        obs, _ = env.reset(seed=cfg.seed)
        state, start, errs = None, np.ones(1, bool), []
        for _ in rows:
            a, state = ctrl.predict(obs, state=state, episode_start=start, deterministic=True)
            start = np.zeros(1, bool)
            obs, _, _, _, info = env.step(np.asarray(a, np.float32).reshape(4))
            errs.append(np.linalg.norm(info["markers_pred_mm"][2] - info["markers_true_mm"][2]))
        env.close()
        got[filt] = np.array(errs)
    np.testing.assert_allclose([float(r["sensor_tip_error_mm"]) for r in rows], got["filter-AP120k-bent-1320"], rtol=1e-6)
    assert np.abs(got["filter-AP120k-bent-1320"] - got[None]).max() > 0.01  # the filter changes the reading
    assert result.summary["perception"] == "loop-AP120k-bent + filter filter-AP120k-bent-1320"
    # The video's perception label, too long for one line, takes two and stays inside the frame.
    import imageio.v3 as iio

    from agents.demo import PAPER

    band = iio.imread(result.files["frame"])[190:232, 640 + 320:, :3].astype(int)
    ink = np.abs(band - np.array(PAPER)).max(axis=2) > 40
    rows = ink.any(axis=1)
    assert rows[6:16].any() and rows[24:34].any() and not rows[16:20].all()  # two lines (at y 204 and 222)
    assert not ink[:, -4:].any()  # nothing runs into the frame's right edge
    # A demo finished before demos took a filter (no such key in its config) is still finished.
    no_filter = tmp_path / "old"
    old = run_demo(no_filter, dataclasses.replace(cfg, perception_filter=None), progress=False)
    summary = json.loads((no_filter / "summary.json").read_text())
    del summary["config"]["perception_filter"]
    (no_filter / "summary.json").write_text(json.dumps(summary))
    assert run_demo(no_filter, dataclasses.replace(cfg, perception_filter=None), progress=False).summary == summary
    assert old.summary["perception"] == "loop-AP120k-bent"
    with pytest.raises(ValueError, match="another config"):
        run_demo(no_filter, cfg, progress=False)
    with pytest.raises(ValueError, match="no marker filter at no-such-filter"):
        run_demo(tmp_path / "bad", dataclasses.replace(cfg, perception_filter="no-such-filter"), progress=False)
    assert not (tmp_path / "bad").exists()


def test_a_policy_trained_with_a_filter_runs_it_and_its_demos_before_0_27_count_as_finished(tmp_path, monkeypatch):
    # A policy whose metadata says it was trained with a filter (a shipped policy's zip
    # under such metadata): the demo runs that filter whatever else it is told, refuses
    # another, and a folder finished by 0.26.0 (no filter key; it ran the policy's own
    # through the env keywords) is finished, not "another config".
    import shutil

    import agents.demo as demo_mod
    from agents.training import POLICIES_DIR

    pol = tmp_path / "pol"
    pol.mkdir()
    shutil.copy(POLICIES_DIR / "sac_reach_perception.zip", pol / "model.zip")
    meta = json.loads((POLICIES_DIR / "sac_reach_perception.json").read_text())
    meta["env_kwargs"] = {"obs_mode": "perception", "perception_model": "loop-AP120k-bent",
                          "perception_mirror_average": True, "perception_filter": "filter-AP120k-bent"}
    (pol / "model.json").write_text(json.dumps(meta))

    class Made(Exception):
        pass

    def made(env_id, **kw):
        raise Made(kw.get("perception_filter"))

    monkeypatch.setattr(demo_mod.gym, "make", made)
    base = DemoConfig(controller=str(pol), seconds=0.1, segments=("circle",), gif_seconds=0)
    for cfg in (base, dataclasses.replace(base, weights="loop-AP120k-bent", mirror_average=True),
                dataclasses.replace(base, perception_filter="filter-AP120k-bent")):
        with pytest.raises(Made) as got:
            run_demo(tmp_path / "run", cfg, progress=False)
        assert str(got.value) == "filter-AP120k-bent", cfg
    with pytest.raises(ValueError, match="trained with perception_filter 'filter-AP120k-bent', not 'filter-AP120k-bent-1320'"):
        run_demo(tmp_path / "other", dataclasses.replace(base, perception_filter="filter-AP120k-bent-1320"), progress=False)
    old = tmp_path / "old"
    old.mkdir()
    config = {**base.to_dict(), "weights": "loop-AP120k-bent", "mirror_average": True}
    del config["perception_filter"]
    (old / "summary.json").write_text(json.dumps({"config": config, "files": {}, "wall_s": 1.0}))
    assert run_demo(old, base, progress=False).summary["config"] == config
