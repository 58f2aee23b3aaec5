"""The realistic endoscope camera: vignetting, auto-exposure, noise that grows with the
gain, white balance, compression -- and the ideal camera left as it was."""

from __future__ import annotations

import numpy as np
import pytest

from softfinger_env import FingerConfig, FingerSim
from softfinger_env.sim.config import LightingConfig, SensorConfig
from softfinger_env.sim.sensor import Sensor


def _sim(level: str, sensor: SensorConfig) -> FingerSim:
    return FingerSim(FingerConfig().replace(embedded_camera={"sensor": sensor}, lighting=LightingConfig(level=level)))


def test_vignetting_darkens_the_corners_to_the_stated_fraction():
    quiet = SensorConfig.realistic(full_well_e=1e12, read_noise_e=0.0, jpeg_quality=0, ae_target=0.5, awb_strength=0.0,
                                   wb_drift_std=0.0, gain_range=(1.0, 1.0))
    s = Sensor(quiet)
    out = s.apply(np.full((48, 64, 3), 200, np.uint8), 0.0).astype(float)
    assert out[24, 32].mean() == pytest.approx(200, abs=1.5)  # the centre keeps its value
    assert out[0, 0].mean() / out[24, 32].mean() == pytest.approx(quiet.corner_illumination, abs=0.02)


def test_auto_exposure_evens_out_the_light_and_the_noise_grows_with_its_gain():
    means, noise, gains = {}, {}, {}
    for level in ("dark", "common"):
        for sensor in (SensorConfig(), SensorConfig.realistic(jpeg_quality=0)):
            with _sim(level, sensor) as sim:
                sim.reset(seed=3)
                sim.advance(0.2)
                a, b = sim.render_embedded().astype(float), sim.render_embedded().astype(float)  # same instant
                means[(level, sensor.enabled)] = a.mean()
                noise[(level, sensor.enabled)] = (a - b).std() / np.sqrt(2)
                if sensor.enabled:
                    gains[level] = sim.sensor.gain
    assert means[("common", False)] > 4 * means[("dark", False)]  # the render: dark is dark
    assert means[("dark", True)] == pytest.approx(means[("common", True)], rel=0.25)  # auto-exposure brings it up
    assert gains["dark"] > 3 * gains["common"]
    assert noise[("dark", False)] == noise[("common", False)] == 0.0  # the ideal camera has none
    assert noise[("dark", True)] > 1.5 * noise[("common", True)] > 0


def test_the_same_seed_gives_the_same_frames_and_the_ideal_camera_is_the_render():
    frames = []
    for _ in range(2):
        with _sim("common", SensorConfig.realistic()) as sim:
            sim.reset(seed=7)
            sim.set_pressure_command([0, 0, 80, 0])
            sim.advance(0.3)
            frames.append(sim.render_embedded_cnn())
    np.testing.assert_array_equal(frames[0], frames[1])
    assert frames[0].shape == (115, 224, 3)
    with _sim("common", SensorConfig()) as sim:
        sim.reset(seed=7)
        assert sim.sensor is None
        np.testing.assert_array_equal(sim.render_embedded(), sim.renderer.render(
            sim.data, sim._cam["embedded"], sim._opt_embedded, 640, 480))


def test_white_balance_drifts_within_its_bounds_and_compression_changes_the_frame():
    cfg = SensorConfig.realistic()
    s = Sensor(cfg)
    s.reset(np.random.default_rng(0))
    img = np.random.default_rng(1).integers(0, 255, (48, 64, 3), dtype=np.uint8)
    for k in range(300):
        s.apply(img, k / 30)
    assert np.all(s.drift <= cfg.awb_max_gain) and np.all(s.drift >= 1 / cfg.awb_max_gain)
    assert np.abs(np.log(s.drift)).max() > 0.02  # it moved
    raw = Sensor(SensorConfig.realistic(jpeg_quality=0)).apply(img, 0.0)
    jpeg = Sensor(SensorConfig.realistic(jpeg_quality=30)).apply(img, 0.0)
    assert np.abs(raw.astype(int) - jpeg.astype(int)).mean() > 2


@pytest.mark.parametrize("field, value", [("corner_illumination", 0.0), ("jpeg_quality", 101), ("gain_range", (4.0, 1.0)),
                                          ("ae_target", 1.5), ("awb_max_gain", 0.5)])
def test_bad_sensor_values_name_the_field(field, value):
    with pytest.raises(ValueError, match=field):
        SensorConfig.realistic(**{field: value})


def test_the_sensor_round_trips_through_the_finger_config():
    cfg = FingerConfig().replace(embedded_camera={"sensor": SensorConfig.realistic(jpeg_quality=60)})
    assert FingerConfig.from_dict(cfg.to_dict()) == cfg


def test_every_level_collection_cycles_the_light_levels(tmp_path):
    from softfinger_env.datagen.collect import CollectConfig, simulate

    rows = [s.row for s in simulate(CollectConfig(n_samples=72, lighting="every_level", seed=0))]
    seen = [r["lighting"] for r in rows[::18]]  # 18 frames a sequence
    assert seen == ["every_level:dark", "every_level:a_bit_dark", "every_level:common", "every_level:bright"]


def test_adaptive_method_b_reads_a_noisy_dark_frame_closer_to_its_clean_regions():
    from perception.preprocess import MethodB

    with _sim("common", SensorConfig()) as sim:
        sim.reset(seed=0)
        sim.set_pressure_command([0, 60, 0, 0])
        sim.advance(0.6)
        clean = sim.render_embedded()
    truth = MethodB().regions(clean)
    rng = np.random.default_rng(0)
    dark = np.clip(clean * 0.05 + rng.normal(0, 2.0, clean.shape), 0, 255).astype(np.uint8)  # 20x dimmer, noisy
    plain = (MethodB().regions(dark) == truth).mean()
    adaptive = (MethodB(adaptive=True).regions(dark) == truth).mean()
    assert adaptive > 0.99 and adaptive > plain + 0.1, (plain, adaptive)  # the fixed floor drops dim pixels


def test_a_dataset_made_before_the_sensor_existed_still_counts_as_complete(tmp_path, capsys):
    import json

    from softfinger_env.datagen.collect import CollectConfig, collect

    cfg = CollectConfig(n_samples=6, seed=0)
    collect(tmp_path / "d", cfg, progress=False)
    info_path = tmp_path / "d" / "dataset.json"
    info = json.loads(info_path.read_text())
    del info["finger_config"]["embedded_camera"]["sensor"]  # as 0.4.0 wrote it
    info_path.write_text(json.dumps(info))
    collect(tmp_path / "d", cfg, progress=True)
    assert "already complete" in capsys.readouterr().out
    with pytest.raises(ValueError, match="another config"):  # a real difference is still one
        collect(tmp_path / "d", cfg, FingerConfig().replace(embedded_camera={"sensor": SensorConfig.realistic()}), progress=False)
