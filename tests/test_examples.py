"""The examples run as their docstrings say, on a tiny budget, and report what they measured."""

from __future__ import annotations

import json
import re
import subprocess
import sys
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parent.parent


def run(script: str, *args: str) -> str:
    done = subprocess.run([sys.executable, str(ROOT / "examples" / script), *args], capture_output=True, text=True,
                          timeout=600, cwd=ROOT)
    assert done.returncode == 0, done.stderr[-3000:]
    return done.stdout


def test_every_example_has_a_test():
    tested = set(re.findall(r'run\("([a-z_]+\.py)"', Path(__file__).read_text()))
    assert {p.name for p in (ROOT / "examples").glob("*.py")} == tested


def test_scripted_tracking_demo_writes_the_video_of_the_run(tmp_path):
    import imageio.v2 as imageio

    out = run("scripted_tracking_demo.py", "--trajectory", "star", "--seconds", "1", "--out", str(tmp_path))
    m = re.search(r"star: (\d+) steps, tip error mean ([\d.]+) mm, RMS ([\d.]+) mm", out)
    assert m and int(m.group(1)) == 30
    assert 0 < float(m.group(2)) <= float(m.group(3)) < 20  # the mean never exceeds the RMS
    reader = imageio.get_reader(tmp_path / "tracking.mp4")
    assert reader.count_frames() == 30 and reader.get_meta_data()["size"] == (640, 480)


def test_perception_in_the_loop_compares_perceived_and_true_markers(tmp_path):
    out = run("perception_in_the_loop.py", "--episodes", "2", "--conditions", "nominal", "--out", str(tmp_path))
    res = json.loads((tmp_path / "perception_in_the_loop.json").read_text())["results"]["nominal"]
    assert res["perception"]["episodes"] == res["state"]["episodes"] == 2
    assert "perception_error_mean_mm" in res["perception"] and "perception_error_mean_mm" not in res["state"]
    assert 0 < res["perception"]["perception_error_mean_mm"] < 10
    assert f"{res['state']['marker_error_median_mm']:5.2f} mm" in out


def test_train_rl_controller_trains_resumes_as_finished_and_evaluates(tmp_path):
    args = ("--steps", "200", "--episodes", "1", "--out", str(tmp_path / "sac"))
    out = run("train_rl_controller.py", *args)
    assert (tmp_path / "sac" / "model.zip").is_file() and (tmp_path / "sac" / "eval.csv").is_file()
    rates = re.findall(r"(nominal|stiffness_-30%): (\d+)% success, median final marker error ([\d.]+) mm", out)
    assert [r[0] for r in rates] == ["nominal", "stiffness_-30%"]
    assert all(np.isfinite(float(r[2])) for r in rates)
    again = run("train_rl_controller.py", *args)
    assert "already finished" in again


def test_contact_sheet_shows_each_pose(tmp_path):
    from perception.files import read_png

    out = run("contact_sheet.py", "--out", str(tmp_path))
    assert str(tmp_path / "contact_sheet.png") in out
    sheet = read_png(tmp_path / "contact_sheet.png")
    poses = {p["pose"]: p for p in json.loads((tmp_path / "poses.json").read_text())["poses"]}
    assert sheet is not None and sheet.shape[0] > 400 and len(poses) >= 9
    # Each pose bends the way it is named: up is towards -y (the base frame), 108 degrees at full pressure.
    assert poses["rest"]["bend_angle_deg"] == 0.0 and poses["up full"]["direction"] == "up"
    assert poses["up full"]["markers_mm"][3][1] < -40 and 100 < poses["up full"]["bend_angle_deg"] < 115
