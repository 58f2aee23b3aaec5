"""The contact-sheet example: every characteristic pose, one PNG."""

from __future__ import annotations

import json

import cv2

from softfinger_env.datagen.contact_sheet import characteristic_poses, make_contact_sheet


def test_contact_sheet_has_a_row_per_pose_and_records_the_bends(tmp_path):
    path = make_contact_sheet(tmp_path, tile_width=160)
    sheet = cv2.imread(str(path))
    poses = json.loads((tmp_path / "poses.json").read_text())["poses"]
    assert len(poses) == len(characteristic_poses(100.0)) == 10
    assert sheet.shape[0] == 10 * (120 + 22) and sheet.shape[1] == 4 * 160
    by_name = {p["pose"]: p for p in poses}
    assert by_name["rest"]["bend_angle_deg"] < 0.01
    for d in ("up", "down", "left", "right"):
        assert by_name[f"{d} full"]["direction"] == d
        assert by_name[f"{d} full"]["bend_angle_deg"] > by_name[f"{d} half"]["bend_angle_deg"] > 20
