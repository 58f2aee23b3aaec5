"""The embedded and label cameras: what they see, lighting, references, marker extraction."""

from __future__ import annotations

import os
import subprocess
import sys
from pathlib import Path

import cv2
import numpy as np

from perception.labels import extract_markers
import pytest

from perception.colour import BLUE, RED, YELLOW, ChannelRelation, region_fractions
from softfinger_env import FingerConfig, FingerSim, LightingConfig, LightingRandomization

from .conftest import settle

DATA = Path(__file__).parent / "data"
REGENERATE = os.environ.get("SOFTFINGER_REGENERATE_REFERENCES") == "1"


def test_rest_image_shows_all_three_colours(sim):
    settle(sim, [0, 0, 0, 0])
    frac = region_fractions(ChannelRelation().classify(sim.render_embedded()))
    # At rest the near red wall fills the view; blue and yellow are the far rings.
    assert frac["red"] > 0.5 and frac["blue"] > 0.005 and frac["yellow"] > 0.002, frac


def test_rest_boundaries_are_closed_curves(sim):
    settle(sim, [0, 0, 0, 0])
    labels = ChannelRelation().classify(sim.render_embedded())
    for region in (BLUE, RED):
        mask = (labels == region).astype(np.uint8)
        contours, hierarchy = cv2.findContours(mask, cv2.RETR_CCOMP, cv2.CHAIN_APPROX_NONE)
        big = [i for i, c in enumerate(contours) if cv2.contourArea(c) > 50]
        outer = [i for i in big if hierarchy[0][i][3] == -1]
        holes = [i for i in big if hierarchy[0][i][3] != -1]
        # An annulus: one region with one hole, whose boundary is the next region's.
        assert len(outer) == 1 and len(holes) == 1, (region, len(outer), len(holes))
    yellow = (labels == YELLOW).astype(np.uint8)
    n, _ = cv2.connectedComponents(yellow)
    assert n - 1 == 1  # one yellow disc at the centre


def _blue_centroid(sim):
    labels = ChannelRelation().classify(sim.render_embedded())
    ys, xs = np.nonzero(labels == BLUE)
    return np.array([xs.mean(), ys.mean()]), len(xs)


def test_bending_moves_the_far_regions_with_direction_and_amount(sim):
    settle(sim, [0, 0, 0, 0])
    rest, _ = _blue_centroid(sim)
    image_dirs = {"up": (0, -1), "down": (0, 1), "left": (-1, 0), "right": (1, 0)}
    for k, (name, d) in enumerate(image_dirs.items()):
        shifts = []
        for p in (30.0, 60.0):
            cmd = np.zeros(4)
            cmd[k] = p
            settle(sim, cmd)
            c, _ = _blue_centroid(sim)
            shifts.append((c - rest) @ np.array(d))
        assert 5 < shifts[0] < shifts[1], (name, shifts)


def test_four_directions_give_four_different_images(sim):
    images = []
    for k in range(4):
        p = np.zeros(4)
        p[k] = 50.0
        settle(sim, p)
        images.append(sim.render_embedded_cnn().astype(np.float32))
    for i in range(4):
        for j in range(i + 1, 4):
            assert np.abs(images[i] - images[j]).mean() > 2.0, (i, j)


def test_cnn_view_equals_the_papers_crop_and_scale_of_the_full_image(sim):
    settle(sim, [40, 0, 0, 30])
    full = sim.render_embedded()
    cam = sim.config.embedded_camera
    cw, ch = cam.crop_px
    y0, x0 = (full.shape[0] - ch) // 2, (full.shape[1] - cw) // 2
    cropped = cv2.resize(full[y0 : y0 + ch, x0 : x0 + cw], cam.cnn_input_px, interpolation=cv2.INTER_AREA)
    direct = sim.render_embedded_cnn()
    assert direct.shape == (115, 224, 3)
    diff = np.abs(cropped.astype(np.float32) - direct.astype(np.float32))
    assert diff.mean() < 2.5, diff.mean()


@pytest.mark.parametrize("pressure, name", [([0, 0, 0, 0], "rest"), ([50, 0, 0, 30], "up_right")])
def test_embedded_image_matches_the_stored_reference(sim, pressure, name, tmp_path):
    """Regenerate with SOFTFINGER_REGENERATE_REFERENCES=1 pytest tests/test_cameras.py; look at
    tests/data/embedded_<name>.png, and on failure at the written diff image."""
    settle(sim, pressure)
    image = sim.render_embedded_cnn()
    path = DATA / f"embedded_{name}.png"
    if REGENERATE:
        cv2.imwrite(str(path), cv2.cvtColor(image, cv2.COLOR_RGB2BGR))
    reference = cv2.cvtColor(cv2.imread(str(path)), cv2.COLOR_BGR2RGB)
    diff = np.abs(image.astype(np.int16) - reference.astype(np.int16))
    if diff.mean() >= 1.0 or np.percentile(diff, 99) >= 24:
        out = tmp_path / f"embedded_{name}_diff.png"
        cv2.imwrite(str(out), np.concatenate([image, reference, (diff * 4).clip(0, 255).astype(np.uint8)], 1)[..., ::-1])
        pytest.fail(f"embedded image differs from {path}: mean {diff.mean():.2f}, p99 {np.percentile(diff, 99)}; see {out}")


def test_lighting_levels_order_the_brightness(sim):
    settle(sim, [0, 0, 0, 0])
    means = []
    for level in ("dark", "a_bit_dark", "common", "bright"):
        sim.set_lighting(LightingConfig(level=level))
        means.append(sim.render_embedded_cnn().mean())
    sim.set_lighting(LightingConfig())
    assert np.all(np.diff(means) > 5), means


def test_lighting_randomisation_and_noise_follow_the_seed():
    cfg = FingerConfig(lighting=LightingConfig(randomization=LightingRandomization()))
    with FingerSim(cfg) as a, FingerSim(cfg) as b:
        a.reset(seed=3)
        b.reset(seed=3)
        assert a.lighting == b.lighting
        np.testing.assert_array_equal(a.render_embedded_cnn(), b.render_embedded_cnn())
        b.reset(seed=4)
        assert a.lighting != b.lighting
        assert a.lighting.noise_std > 0 or b.lighting.noise_std > 0


def test_colour_temperature_tints_the_image(sim):
    settle(sim, [0, 0, 0, 0])
    sim.set_lighting(LightingConfig(color_temperature_k=3000))
    warm = sim.render_embedded_cnn().reshape(-1, 3).mean(0)
    sim.set_lighting(LightingConfig(color_temperature_k=9000))
    cool = sim.render_embedded_cnn().reshape(-1, 3).mean(0)
    sim.set_lighting(LightingConfig())
    assert warm[0] / max(warm[2], 1) > cool[0] / max(cool[2], 1)


def _poses():
    rng = np.random.default_rng(11)
    poses = [np.zeros(4)]
    for k in range(4):
        for p in (50.0, 100.0):
            v = np.zeros(4)
            v[k] = p
            poses.append(v)
    poses += [np.array([50, 0, 0, 50.0]), np.array([0, 50, 50, 0.0]), np.array([30, 0, 60, 0.0])]
    poses += [rng.uniform(0, 100, 4) for _ in range(6)]
    return poses


@pytest.mark.parametrize("pressure", _poses(), ids=lambda p: "-".join(f"{v:.0f}" for v in p))
def test_markers_found_in_the_label_images_match_the_ground_truth(sim, pressure):
    settle(sim, pressure)
    found = extract_markers(sim.render_labels(), sim.label_calibration())
    # Eq. 1: relative to the fixed reference dot, which is the base-frame origin.
    np.testing.assert_array_equal(found[0], 0.0)
    err = np.linalg.norm(found - sim.markers_mm(), axis=1)
    # Measured: 0.015 mm mean, 0.062 mm worst over 200 frames (benchmarks/bench_labels.py);
    # the bound leaves 60 % headroom and still fails on a 0.1 mm shift of any dot.
    assert err.max() < 0.1, err


def test_marker_extraction_is_relative_to_the_reference_dot_whatever_the_calibration_offset(sim):
    # Eq. 1 on the production path: a calibration whose origin is off by (5, -7) mm in
    # every view moves every dot alike, and the markers relative to the reference do not move.
    settle(sim, [0, 40, 0, 70])
    images, cal = sim.render_labels(), sim.label_calibration()
    shifted = {**cal, "views": [{**v, "centre_mm": [v["centre_mm"][0] + 5.0, v["centre_mm"][1] - 7.0]} for v in cal["views"]],
               "reference_mm": [5.0, -7.0]}
    np.testing.assert_allclose(extract_markers(images, shifted), extract_markers(images, cal), atol=1e-9)
    assert np.abs(extract_markers(images, cal)[1:]).max() > 10.0


def test_renders_any_size_and_rejects_sizes_beyond_the_buffer(sim):
    assert sim.render_embedded(320, 240).shape == (240, 320, 3)
    assert sim.render_embedded(17, 9).shape == (9, 17, 3)
    with pytest.raises(ValueError, match="off-screen buffer"):
        sim.render_embedded(4000, 10)
    with pytest.raises(ValueError, match="label view"):
        sim.render_label("top")


def test_close_twice_is_safe_and_rendering_recreates_the_context():
    s = FingerSim()
    s.render_embedded_cnn()
    s.close()
    s.close()
    assert s.render_embedded_cnn().shape == (115, 224, 3)
    s.close()


def test_missing_gl_gives_a_message_naming_the_packages(monkeypatch):
    import mujoco

    def broken(*args, **kwargs):
        raise OSError("libEGL.so.1: cannot open shared object file")

    monkeypatch.setattr(mujoco, "GLContext", broken)
    monkeypatch.setenv("MUJOCO_GL", "egl")
    s = FingerSim()
    with pytest.raises(RuntimeError, match="apt-get install libegl1"):
        s.render_embedded()


@pytest.mark.slow
def test_headless_default_selects_egl_without_a_display():
    env = {k: v for k, v in os.environ.items() if k not in ("MUJOCO_GL", "DISPLAY", "WAYLAND_DISPLAY", "PYOPENGL_PLATFORM")}
    code = "import softfinger_env, os; print(os.environ['MUJOCO_GL'])"
    out = subprocess.run([sys.executable, "-c", code], env=env, capture_output=True, text=True, check=True)
    assert out.stdout.strip() == "egl"


@pytest.mark.slow
def test_rendering_works_when_mujoco_was_imported_before_softfinger_env():
    env = {k: v for k, v in os.environ.items() if k not in ("MUJOCO_GL", "DISPLAY", "WAYLAND_DISPLAY", "PYOPENGL_PLATFORM")}
    code = "import mujoco, softfinger_env; s = softfinger_env.FingerSim(); print(s.render_embedded_cnn().mean() > 10)"
    out = subprocess.run([sys.executable, "-c", code], env=env, capture_output=True, text=True, check=True)
    assert out.stdout.strip().endswith("True")


@pytest.mark.slow
def test_forking_after_rendering_works_or_fails_fast_with_what_to_do():
    import subprocess
    import sys

    code = (
        "import softfinger_env, gymnasium as gym, numpy as np\n"
        "e = gym.make('SoftFingerReach-v0', obs_mode='image'); e.reset(seed=0)\n"
        "v = gym.make_vec('SoftFingerReach-v0', num_envs=2, vectorization_mode='async', obs_mode='image')\n"
        "try:\n    v.reset(seed=0); print('ok')\nexcept RuntimeError as ex:\n    print('error:', ex)\n"
        "v.close(terminate=True)\n"
    )
    base = {k: v for k, v in os.environ.items() if k != "LP_NUM_THREADS"}
    # MUJOCO_GL chosen by hand used to leave llvmpipe's threads on, and a forked worker hung.
    out = subprocess.run([sys.executable, "-c", code], env={**base, "MUJOCO_GL": "egl"}, capture_output=True,
                         text=True, timeout=120)
    assert out.stdout.strip().endswith("ok"), out.stderr[-2000:]
    # With the threads on by the user's choice, the worker says what to do instead of hanging.
    out = subprocess.run([sys.executable, "-c", code], env={**base, "MUJOCO_GL": "egl", "LP_NUM_THREADS": "2"},
                         capture_output=True, text=True, timeout=120)
    assert "forkserver" in out.stdout, out.stdout + out.stderr[-2000:]
