"""perception.labels: dot finding, Eq. 1, chain order and two-view fusion on synthetic images."""

from __future__ import annotations

import cv2
import numpy as np
import pytest

from perception.labels import (
    CalibrationError,
    DotDetector,
    LabelCalibration,
    MarkerExtractionError,
    OrthographicView,
    dots_in_view,
    extract_markers,
    fuse_orthogonal_views,
    normalise_to_reference,
    order_chain,
)


def _image_with_dots(centres, radius=8, size=(240, 320)):
    img = np.full((*size, 3), 90, np.uint8)
    for x, y in centres:
        cv2.circle(img, (int(x), int(y)), radius, (0, 220, 0), thickness=-1)
    return img


def test_dot_centroids_are_found_to_subpixel_accuracy():
    centres = [(40.0, 30.0), (100.0, 120.0), (250.0, 200.0)]
    pts, areas = DotDetector().find(_image_with_dots(centres))
    assert len(pts) == 3 and np.all(areas > 150)
    found = sorted(map(tuple, pts))
    for (fx, fy), (cx, cy) in zip(found, sorted(centres)):
        # cv2.circle centres pixels on integer coordinates; continuous centre is +0.5.
        assert abs(fx - (cx + 0.5)) < 0.05 and abs(fy - (cy + 0.5)) < 0.05


def test_binarisation_uses_channel_relations_not_levels():
    det = DotDetector()
    dim = np.zeros((10, 10, 3), np.uint8)
    dim[..., 1] = 60  # dark but clearly green
    bright_grey = np.full((10, 10, 3), 250, np.uint8)
    assert det.binarise(dim).all() and not det.binarise(bright_grey).any()


def test_eq1_normalises_to_the_reference_dot():
    pts = np.array([[10.0, 20.0], [30.0, 60.0]])
    np.testing.assert_allclose(normalise_to_reference(pts, [10.0, 20.0], [2.0, 4.0]), [[0, 0], [10, 10]])
    # One point, integer input, a scalar scale (the simulator's 1 mm): still Eq. 1.
    np.testing.assert_allclose(normalise_to_reference(np.array([7, 9]), np.array([1, 2]), 2), [3.0, 3.5])
    np.testing.assert_allclose(normalise_to_reference([[7, 9, 11]], [1, 2, 3], [2.0, 7.0, 4.0]), [[3.0, 1.0, 2.0]])
    for bad in (0.0, [1.0, 0.0], np.inf, [np.nan, 1.0]):
        with pytest.raises(ValueError, match="non-zero"):
            normalise_to_reference(pts, [0, 0], bad)


def test_chain_order_follows_the_finger_not_the_distance_from_the_base():
    # A finger curled back: base (0, 0), 40 mm at (15, 35), 70 mm at (40, 35) and the tip
    # at (45, 20), nearer the base (49 mm) than the 70 mm dot (53 mm); given shuffled.
    pts = np.array([[0, 0], [45, 20], [15, 35], [40, 35]], dtype=float)
    assert order_chain(pts, 0).tolist() == [0, 2, 3, 1]
    line = np.array([[0, 0], [0, 40], [0, 70], [0, 100]], dtype=float)[[2, 0, 3, 1]]
    assert order_chain(line, 1).tolist() == [1, 3, 0, 2]


def test_two_views_fuse_into_3d_and_handle_a_hidden_dot():
    truth = np.array([[0, 0, 0], [10, 0, 38], [30, 0, 62], [55, 0, 76.0]])  # a bend towards +x
    front = truth[:, [0, 2]]  # sees x, z: the bend in its plane
    side = np.array([[0, 0], [0, 38], [0, 62], [0, 76.0]])  # sees y, z
    np.testing.assert_allclose(fuse_orthogonal_views(side, ("y", "z"), front, ("x", "z")), truth)
    # The side view loses a dot behind another: z comes from the front view.
    np.testing.assert_allclose(fuse_orthogonal_views(side[:3], ("y", "z"), front, ("x", "z")), truth, atol=1e-9)
    with pytest.raises(MarkerExtractionError, match="one view must show all"):
        fuse_orthogonal_views(side[:3], ("y", "z"), front[:3], ("x", "z"))


def test_orthographic_view_maps_pixels_to_millimetres():
    view = OrthographicView(320, 240, 0.5, ("-y", "+z"), (0.0, 50.0))
    np.testing.assert_allclose(view.to_mm([[160.0, 120.0], [170.0, 100.0]]), [[0.0, 50.0], [-5.0, 40.0]])
    img = _image_with_dots([(160, 20), (160, 120)])
    pts = dots_in_view(img, view, (0.0, 0.0))
    np.testing.assert_allclose(pts, [[-0.25, 0.25], [-0.25, 50.25]], atol=0.02)


def test_bad_images_are_rejected_with_their_shape():
    with pytest.raises(ValueError, match=r"\(H, W, 3\)"):
        DotDetector().find(np.zeros((10, 10), np.uint8))
    with pytest.raises(MarkerExtractionError, match="no marker dot"):
        dots_in_view(np.zeros((20, 20, 3), np.uint8), OrthographicView(20, 20, 1.0, ("+x", "+z"), (0, 0)), (0, 0))


def _two_view_calibration():
    return LabelCalibration.from_dict({
        "views": [
            {"name": "side", "x0_px": 0, "width_px": 320, "height_px": 240, "mm_per_px": 0.5,
             "axes": ["-y", "+z"], "centre_mm": [0.0, 50.0]},
            {"name": "front", "x0_px": 320, "width_px": 320, "height_px": 240, "mm_per_px": 0.5,
             "axes": ["+x", "+z"], "centre_mm": [0.0, 50.0]},
        ],
        "reference_mm": [0.0, 0.0],
    })


def _draw(view: OrthographicView, points_mm: np.ndarray) -> np.ndarray:
    """Dots at base-frame points, drawn where `view` sees them (inverse of to_mm)."""
    idx = {"x": 0, "y": 1, "z": 2}
    centres = []
    for p in points_mm:
        px = []
        for k, (axis, size, centre) in enumerate(zip(view.axes, (view.width_px, view.height_px), view.centre_mm)):
            sign = -1.0 if axis[0] == "-" else 1.0
            px.append(sign * (p[idx[axis[1]]] - centre) / view.mm_per_px + size / 2 - 0.5)
        centres.append(px)
    return _image_with_dots(centres, radius=6, size=(view.height_px, view.width_px))


def test_markers_come_from_one_outer_frame_through_its_calibration():
    # A bend towards +x and -y (right and up): each view sees one sideways coordinate.
    truth = np.array([[0, 0, 0], [6, -4, 38], [18, -10, 64], [34, -18, 84.0]])
    cal = _two_view_calibration()
    side, front = cal.views
    outer = np.concatenate([_draw(side, truth), _draw(front, truth)], axis=1)
    found = extract_markers(cal.split(outer), cal)
    # cv2.circle puts integer-centred pixels: within a pixel (0.5 mm) of the truth.
    np.testing.assert_allclose(found, truth - truth[0], atol=0.5)
    np.testing.assert_array_equal(found[0], 0.0)
    # Round trip of the JSON form; a view missing from the images is named.
    assert LabelCalibration.from_dict(cal.to_dict()) == cal
    with pytest.raises(MarkerExtractionError, match="front"):
        extract_markers({"side": cal.split(outer)["side"]}, cal)


def test_one_view_gives_the_planar_markers_of_its_plane():
    truth = np.array([[0, 0, 0], [0, -8, 39], [0, -20, 66], [0, -36, 86.0]])
    side = _two_view_calibration().views[0]
    cal = LabelCalibration((side,))
    found = extract_markers({"side": _draw(side, truth)}, cal)
    np.testing.assert_allclose(found, truth, atol=0.5)
    assert np.all(found[:, 0] == 0.0)  # the coordinate it cannot see


@pytest.mark.parametrize(
    "bad, match",
    [
        ({"views": []}, "one or two views"),
        ({"views": [{"name": "side"}]}, "lacks"),
        ({"views": [{"name": "a", "x0_px": 0, "width_px": 10, "height_px": 10, "mm_per_px": 1.0,
                     "axes": ["y", "+z"], "centre_mm": [0, 0]}]}, "axes"),
        ({"views": [{"name": "a", "x0_px": 0, "width_px": 0, "height_px": 10, "mm_per_px": 1.0,
                     "axes": ["+y", "+z"], "centre_mm": [0, 0]}]}, "positive"),
    ],
)
def test_malformed_calibrations_are_refused_with_what_is_wrong(bad, match):
    with pytest.raises(CalibrationError, match=match):
        LabelCalibration.from_dict(bad)


def test_an_outer_frame_too_small_for_its_views_is_refused():
    cal = _two_view_calibration()
    with pytest.raises(MarkerExtractionError, match="too small"):
        cal.split(np.zeros((240, 400, 3), np.uint8))


def test_chain_order_minimises_the_path_length_not_its_squares():
    # Found by search: here the shortest path (0-1-2-3, 80.0 mm) is not the path of
    # least squared lengths (0-2-1-3), so a chain that minimised the wrong measure fails.
    pts = np.array([[28.0, 49.0], [21.0, 42.0], [4.0, 44.0], [47.0, 13.0]])
    assert order_chain(pts, 0).tolist() == [0, 1, 2, 3]
    assert order_chain(np.arange(16, dtype=float).reshape(8, 2), 0).tolist() == list(range(8))
    with pytest.raises(ValueError, match="at most 8 dots, got 9"):
        order_chain(np.zeros((9, 2)), 0)


def test_fusion_takes_z_from_the_view_that_sees_the_bend_when_the_views_disagree():
    # A bend towards +x: the front view (x, z) sees it; the side view (y, z) sees a
    # straight line and, here, its z readings are off by 2 mm for one dot (beyond the
    # 1.5 mm the views may differ by), so they are matched by nearest z instead.
    truth = np.array([[0, 0, 0], [10, 0, 38], [30, 0, 62], [55, 0, 76.0]])
    front = truth[:, [0, 2]]
    side = np.array([[0, 0], [0.2, 38], [0.4, 64.0], [0.6, 76]])
    out = fuse_orthogonal_views(side, ("y", "z"), front, ("x", "z"))
    np.testing.assert_allclose(out[:, 2], truth[:, 2])  # z from the front view, not averaged
    np.testing.assert_allclose(out[:, 0], truth[:, 0])
    np.testing.assert_allclose(out[:, 1], side[:, 0])  # each dot takes its nearest-z partner's y
    # Exactly 1.5 mm apart is already a disagreement.
    side_edge = np.array([[0, 0], [0.2, 39.5], [0.4, 62.0], [0.6, 76]])
    np.testing.assert_allclose(fuse_orthogonal_views(side_edge, ("y", "z"), front, ("x", "z"))[:, 2], truth[:, 2])
    # Within 1.5 mm the views agree and z is their mean.
    side_close = np.array([[0, 0], [0.2, 39.0], [0.4, 62.0], [0.6, 76]])
    np.testing.assert_allclose(fuse_orthogonal_views(side_close, ("y", "z"), front, ("x", "z"))[1, 2], 38.5)


def test_fusion_matches_a_hidden_dot_to_its_nearest_partner_along_the_finger():
    # A diagonal bend seen complete in the side view; the front view lost a dot behind
    # another (the 70 and 100 mm dots share x here), so it has three.
    truth = np.array([[0, 0, 0], [5, -20, 36], [12, -40, 55], [12, -60, 62.0]])
    side = truth[:, [1, 2]]
    front = np.array([[0, 0], [5, 36], [12, 58.5]])
    out = fuse_orthogonal_views(side, ("y", "z"), front, ("x", "z"))
    np.testing.assert_allclose(out[:, 1:], truth[:, 1:])
    np.testing.assert_allclose(out[:, 0], [0, 5, 12, 12])


@pytest.mark.parametrize(
    "side_axes, front_axes, match",
    [(("y", "x"), ("x", "z"), "side view must give"), (("y", "z"), ("z", "z"), "front view must give"),
     (("y", "z"), ("y", "z"), "x and y between them")],
)
def test_fusion_refuses_views_that_do_not_share_z_or_miss_an_axis(side_axes, front_axes, match):
    pts = np.array([[0, 0], [0, 40], [0, 70], [0, 100.0]])
    with pytest.raises(ValueError, match=match):
        fuse_orthogonal_views(pts, side_axes, pts, front_axes)


def test_calibration_round_trips_with_its_reference_and_refuses_short_frames():
    d = _two_view_calibration().to_dict()
    d["reference_mm"] = [1.5, -2.0]
    cal = LabelCalibration.from_dict(d)
    assert cal.reference_mm == (1.5, -2.0) and LabelCalibration.from_dict(cal.to_dict()) == cal
    with pytest.raises(MarkerExtractionError, match="outer frame of 640x200 is too small"):
        cal.split(np.zeros((200, 640, 3), np.uint8))


def test_dot_detector_settings_take_their_whole_ranges_and_refuse_the_rest():
    for ch in (0, 1, 2):
        assert DotDetector(channel=ch).channel == ch
    for m in (0, 255):
        assert DotDetector(margin=m).margin == m
    with pytest.raises(ValueError, match=r"channel must be 0 \(R\), 1 \(G\) or 2 \(B\), got 3"):
        DotDetector(channel=3)
    for m in (-1, 256):
        with pytest.raises(ValueError, match=rf"margin must be in \[0, 255\], got {m}"):
            DotDetector(margin=m)


def test_binarisation_needs_the_channel_above_both_others_by_more_than_the_margin():
    det = DotDetector(margin=25)
    px = np.array([[
        [100, 126, 100],  # G above both by 26: a dot pixel
        [100, 125, 100],  # by exactly the margin: not
        [100, 200, 190],  # above R by 100 but above B by 10 only: not
        [190, 200, 100],  # above B but not R: not
        [250, 30, 0],  # G below R: not (no uint8 wrap-around)
        [0, 30, 250],  # G below B: not
    ]], np.uint8)
    assert det.binarise(px).tolist() == [[1, 0, 0, 0, 0, 0]]
    assert DotDetector(channel=0).binarise(np.array([[[126, 100, 100]]], np.uint8)).tolist() == [[1]]


def test_dots_are_components_within_the_area_limits_largest_first():
    det = DotDetector(min_area_px=9, max_area_px=25)
    img = np.full((40, 60, 3), 90, np.uint8)
    green = (0, 220, 0)
    img[2:5, 2:5] = green  # 9 px: at the lower limit, kept
    img[10:15, 10:15] = green  # 25 px: at the upper limit, kept
    img[20:22, 2:6] = green  # 8 px: too small
    img[30:36, 30:36] = green  # 36 px: too large
    for k in range(4):  # a diagonal line: one component with 8-connectivity (4 would split it)
        img[2 + k, 40 + k] = green
        img[2 + k, 41 + k] = green
        img[3 + k, 40 + k] = green
    pts, areas = det.find(img)
    assert areas.tolist() == [25, 12, 9] and areas.dtype == np.int64 and pts.dtype == np.float64
    np.testing.assert_allclose(pts[0], [12.5, 12.5])  # centroid of the 25 px square, pixel centres at +0.5


def test_the_reference_dot_is_the_one_nearest_the_given_reference_and_extra_dots_are_dropped():
    view = OrthographicView(320, 240, 0.5, ("+x", "+z"), (0.0, 50.0))
    # Five dots along z at x = 0 mm; the smallest (radius 4) is dropped as a fifth dot.
    centres = [(160, 20), (160, 80), (160, 140), (160, 200)]
    img = _image_with_dots(centres)
    cv2.circle(img, (40, 120), 4, (0, 220, 0), thickness=-1)
    pts = dots_in_view(img, view, (0.0, 32.0))  # rows 20, 80, 140, 200 are z = 0, 30, 60, 90 mm
    assert len(pts) == 4
    np.testing.assert_allclose(pts[0], [0.25, 30.25], atol=0.05)  # the dot nearest z = 32 mm comes first
    with pytest.raises(MarkerExtractionError, match="no marker dot found in the label image"):
        dots_in_view(np.zeros((20, 20, 3), np.uint8), view, (0.0, 0.0))


def _view_dict(**kw):
    return {"name": "a", "x0_px": 0, "width_px": 10, "height_px": 10, "mm_per_px": 1.0, "axes": ["+y", "+z"],
            "centre_mm": [0, 0], **kw}


def test_calibration_validation_names_each_problem():
    ok = LabelCalibration.from_dict({"views": [_view_dict(width_px=1, height_px=1, x0_px=0)]})
    assert ok.views[0].width_px == 1
    cases = [
        ({"views": [_view_dict(name=n) for n in "abc"]}, "one or two views"),
        ([_view_dict()], "'views' must list one or two views"),
        ({"views": "side"}, "'views' must list"),
        ({"views": [_view_dict(), _view_dict()]}, r"distinct names, got \['a', 'a'\]"),
        ({"views": [_view_dict(axes=["y", "+z"])]}, "axes must be two of"),
        ({"views": [_view_dict(axes=["+w", "+z"])]}, "axes must be two of"),
        ({"views": [_view_dict(axes=["+y"])]}, "malformed"),
        ({"views": [_view_dict(mm_per_px=0.0)]}, "positive"),
        ({"views": [_view_dict(height_px=0)]}, "positive"),
        ({"views": [_view_dict(x0_px=-1)]}, "positive"),
        ({"views": [{k: v for k, v in _view_dict().items() if k != "x0_px"}]}, "view 'a' lacks 'x0_px'"),
        ({"views": [{k: v for k, v in _view_dict().items() if k != "name"}]}, "view '\\?' lacks 'name'"),
    ]
    for bad, match in cases:
        with pytest.raises(CalibrationError, match=match):
            LabelCalibration.from_dict(bad)
    with pytest.raises(CalibrationError, match="one or two views, got 3"):
        LabelCalibration(tuple(OrthographicView(10, 10, 1.0, ("+y", "+z"), (0, 0), name=n) for n in "abc"))


def test_calibration_messages_name_the_view_and_every_missing_key_and_the_reference_defaults_to_the_origin():
    d = _view_dict()
    del d["width_px"], d["height_px"]
    with pytest.raises(CalibrationError, match=r"^view 'a' lacks 'width_px', 'height_px'$"):
        LabelCalibration.from_dict({"views": [d]})
    with pytest.raises(CalibrationError, match=r"^view 'a' has a malformed value: "):
        LabelCalibration.from_dict({"views": [_view_dict(width_px="wide")]})
    assert LabelCalibration.from_dict({"views": [_view_dict()]}).reference_mm == (0.0, 0.0)


def test_extract_markers_passes_its_reference_dot_count_and_detector_to_each_view():
    side = _two_view_calibration().views[0]  # sees (y, z); image axes (-y, +z), 0.5 mm/px
    truth = np.array([[0, 0, 0], [0, -8, 39], [0, -20, 66], [0, -36, 86.0]])
    img = _draw(side, truth)
    # The reference dot at the far end: the chain starts there, Eq. 1 makes it the origin.
    far = LabelCalibration((side,), reference_mm=(-36.0, 86.0))  # base-frame (y, z) of the tip dot
    np.testing.assert_allclose(extract_markers({"side": img}, far), truth[::-1] - truth[-1], atol=0.5)
    # Three dots asked for: the three largest of the four (all equal here: the first three found).
    assert extract_markers({"side": img}, LabelCalibration((side,)), n_dots=3).shape == (3, 3)
    # Red dots, found only by a detector of the red channel.
    red = img[..., [1, 0, 2]].copy()
    np.testing.assert_allclose(extract_markers({"side": red}, LabelCalibration((side,)), detector=DotDetector(channel=0)),
                               truth, atol=0.5)
    with pytest.raises(MarkerExtractionError, match="no marker dot"):
        extract_markers({"side": red}, LabelCalibration((side,)))
