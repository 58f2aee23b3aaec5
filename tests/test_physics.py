"""Physics of the simulated finger: stability, chambers, valves, disturbances, determinism."""

from __future__ import annotations

import math

import numpy as np
import pytest

from softfinger_env import CHAMBERS, FingerConfig, FingerSim, PhysicsConfig
from softfinger_env.sim.frames import DIRECTION_VECTORS
from softfinger_env.sim.mjcf import MODEL_DIR, build_finger_xml, build_scene_xml

from .conftest import settle


@pytest.mark.parametrize("orientation", ["down", "up", "horizontal"])
def test_random_pressures_for_5_s_raise_no_warning_and_no_nan(orientation):
    sim = FingerSim(FingerConfig(base_orientation=orientation))
    sim.reset(seed=1)
    rng = np.random.default_rng(1)
    for _ in range(150):  # a new command every 33 ms for 5 s
        sim.set_pressure_command(rng.uniform(0, sim.max_pressure_kpa, 4))
        sim.step(33)
        assert np.all(np.isfinite(sim.data.qpos)) and np.all(np.isfinite(sim.data.qvel))
    assert sim.time_s == pytest.approx(4.95, abs=1e-9)
    assert sim.warnings() == {}
    assert not sim.has_diverged()


def test_random_pressures_with_payload_and_soft_material_stay_stable():
    sim = FingerSim()
    sim.reset(seed=2)
    sim.set_tip_payload(20.0)
    sim.set_stiffness_scale(0.5)
    rng = np.random.default_rng(2)
    for _ in range(150):
        sim.set_pressure_command(rng.choice([0.0, sim.max_pressure_kpa], 4))
        sim.step(33)
    assert sim.warnings() == {} and not sim.has_diverged()


@pytest.mark.parametrize("k", range(4))
def test_one_chamber_bends_the_tip_towards_its_own_side(sim, k):
    p = np.zeros(4)
    p[k] = 50.0
    settle(sim, p)
    displacement = sim.tip_position_mm() - np.array([0.0, 0.0, 100.0])
    lateral = displacement[:2] / np.linalg.norm(displacement[:2])
    assert lateral @ DIRECTION_VECTORS[k, :2] > 0.999, (CHAMBERS[k], lateral)
    assert sim.direction() == CHAMBERS[k]


def test_bend_angle_grows_monotonically_with_pressure(sim):
    angles = []
    for p in np.linspace(0, sim.max_pressure_kpa, 9):
        settle(sim, [0, 0, 0, p], seconds=2.0)
        angles.append(sim.bend_angle_rad())
    assert np.all(np.diff(angles) > 0), np.degrees(angles)


def test_one_chamber_at_maximum_bends_the_tip_108_degrees(sim):
    # README and model README: one chamber at P_max bends the tip 108 degrees (measured
    # 108.13); the four chambers are the same chamber turned by 90 degrees.
    angles = []
    for k in range(4):
        p = np.zeros(4)
        p[k] = sim.max_pressure_kpa
        settle(sim, p, seconds=2.0)
        angles.append(math.degrees(sim.bend_angle_rad()))
    assert angles[0] == pytest.approx(108.0, abs=0.5), angles
    np.testing.assert_allclose(angles, angles[0], atol=1e-6)


def test_markers_and_their_dots_sit_at_the_papers_arc_lengths():
    # Paper Fig. 2(d): the fixed reference at the base, then 40, 70 and 100 mm; written
    # here as literals so a drift of the model's sites or of its visible dots is caught.
    import mujoco

    s = FingerSim()
    s.reset(seed=0)
    np.testing.assert_allclose(s.markers_mm(), [[0, 0, 0], [0, 0, 40], [0, 0, 70], [0, 0, 100]], atol=1e-9)
    s.set_pressure_command([30, 0, 0, 70])
    s.advance(1.0)
    for k in range(4):
        site = s.data.site_xpos[mujoco.mj_name2id(s.model, mujoco.mjtObj.mjOBJ_SITE, f"marker{k}")]
        dot = s.data.geom_xpos[mujoco.mj_name2id(s.model, mujoco.mjtObj.mjOBJ_GEOM, f"dot{k}")]
        np.testing.assert_allclose(dot, site, atol=1e-12)
    s.close()


def test_equal_opposite_pressures_leave_the_finger_straight(sim):
    for p in ([60, 60, 0, 0], [0, 0, 100, 100], [30, 30, 30, 30]):
        settle(sim, p)
        assert math.degrees(sim.bend_angle_rad()) < 0.01
        np.testing.assert_allclose(sim.tip_position_mm(), [0, 0, 100], atol=1e-3)


def test_two_adjacent_chambers_bend_diagonally(sim):
    # Within 1 degree: two hinges in sequence (x then y) do not commute, which twists
    # the chain slightly (0.4 degrees at 40 + 40 kPa).
    settle(sim, [40, 0, 0, 40])  # up + right
    assert math.degrees(sim.bend_direction_rad()) == pytest.approx(-45.0, abs=1.0)
    settle(sim, [0, 40, 40, 0])  # down + left
    assert math.degrees(sim.bend_direction_rad()) == pytest.approx(135.0, abs=1.0)


def test_pressure_follows_the_command_with_the_valve_time_constant(sim):
    tau = sim.config.chambers.valve_time_constant_s
    sim.reset(seed=0)
    sim.set_pressure_command([80, 0, 0, 0])
    sim.advance(tau)
    assert sim.pressure_kpa()[0] == pytest.approx(80 * (1 - math.exp(-1)), rel=1e-3)
    sim.advance(4 * tau)
    assert sim.pressure_kpa()[0] == pytest.approx(80 * (1 - math.exp(-5)), rel=1e-3)
    np.testing.assert_array_equal(sim.pressure_kpa()[1:], 0.0)


def test_armature_changes_the_first_bending_mode_by_less_than_5_percent():
    def release_period(physics):
        s = FingerSim(FingerConfig(physics=physics))
        s.reset(seed=0)
        s.set_pressure_command([0, 0, 0, 30])
        s.advance(1.0)
        s.set_pressure_command([0, 0, 0, 0])
        s.data.act[:] = 0.0  # instant release
        x, t = [], []
        for _ in range(int(0.5 / physics.timestep_s)):
            s.step(1)
            x.append(s.tip_position_mm()[0])
            t.append(s.time_s)
        x, t = np.array(x), np.array(t)
        down = t[1:][(x[:-1] > 0) & (x[1:] <= 0)]
        up = t[1:][(x[:-1] < 0) & (x[1:] >= 0)]
        return 2 * (up[0] - down[0])

    fast = release_period(PhysicsConfig())
    exact = release_period(PhysicsConfig(timestep_s=5e-5, joint_armature_kg_m2=1e-8, integrator="implicitfast", implicit_damping=True))
    assert 0.15 < exact < 0.25  # ~5 Hz first mode
    assert abs(fast - exact) / exact < 0.05, (fast, exact)


def test_tip_payload_lowers_a_bent_finger(sim):
    settle(sim, [0, 0, 0, 60])
    free = sim.tip_position_mm()
    sim.set_tip_payload(10.0)
    sim.reset(seed=0)
    sim.set_pressure_command([0, 0, 0, 60])
    sim.advance(1.5)
    loaded = sim.tip_position_mm()
    sim.set_tip_payload(0.0)
    # The finger hangs down (base z = world -z), so gravity pulls the tip towards +z.
    assert loaded[2] > free[2] + 2.0 and loaded[0] < free[0] - 2.0


def test_softer_finger_bends_further_under_the_same_pressure(sim):
    settle(sim, [0, 0, 30, 0])
    stiff = sim.bend_angle_rad()
    sim.set_stiffness_scale(0.7)
    settle(sim, [0, 0, 30, 0])
    soft = sim.bend_angle_rad()
    sim.set_stiffness_scale(1.0)
    assert soft > stiff * 1.2


def test_a_lateral_tip_force_pushes_the_tip_along_it(sim):
    sim.reset(seed=0)
    sim.apply_tip_force([0.0, 0.05, 0.0])
    sim.advance(1.5)
    y = sim.tip_position_mm()[1]
    sim.apply_tip_force([0.0, 0.0, 0.0])
    sim.advance(2.0)
    assert y > 5.0 and abs(sim.tip_position_mm()[1]) < 0.5


def test_markers_lie_on_the_backbone_at_their_arc_lengths(sim):
    settle(sim, [20, 0, 50, 0])
    np.testing.assert_allclose(sim.markers_mm(), sim.backbone_at_mm([0, 40, 70, 100]), atol=1e-9)
    bb = sim.backbone_mm(101)
    length = np.sum(np.linalg.norm(np.diff(bb, axis=0), axis=1))
    assert length == pytest.approx(100.0, abs=1e-6)  # rigid segments: the backbone keeps its length
    np.testing.assert_allclose(sim.markers_mm()[0], 0.0, atol=1e-9)
    np.testing.assert_allclose(sim.tip_position_mm(), sim.markers_mm()[3], atol=1e-9)


def test_same_seed_gives_the_same_trajectory_and_images():
    from softfinger_env import LightingConfig, LightingRandomization

    cfg = FingerConfig(lighting=LightingConfig(randomization=LightingRandomization()))

    def run(seed):
        s = FingerSim(cfg)
        s.reset(seed=seed)
        rng = np.random.default_rng(seed)
        traj = []
        for _ in range(20):
            s.set_pressure_command(rng.uniform(0, 100, 4))
            s.step(33)
            traj.append(s.data.qpos.copy())
        images = (s.render_embedded_cnn(), s.render_embedded(), s.render_label("side"))
        s.close()
        return np.array(traj), images

    (t1, i1), (t2, i2), (t3, i3) = run(7), run(7), run(8)
    np.testing.assert_array_equal(t1, t2)
    for a, b in zip(i1, i2):
        np.testing.assert_array_equal(a, b)
    assert not np.array_equal(t1, t3)
    assert not np.array_equal(i1[0], i3[0])


@pytest.mark.parametrize(
    "bad",
    [[1, 2, 3], [0, 0, 0, -5], [0, 0, 0, 1e6], [0, float("nan"), 0, 0]],
)
def test_bad_pressure_commands_are_rejected_with_the_value(sim, bad):
    with pytest.raises(ValueError, match="pressure command"):
        sim.set_pressure_command(bad)


def test_bad_config_values_are_rejected_with_the_value():
    from softfinger_env import ChamberConfig, GeometryConfig

    with pytest.raises(ValueError, match="n_segments"):
        GeometryConfig(n_segments=10)
    with pytest.raises(ValueError, match="max_pressure_kpa"):
        ChamberConfig(max_pressure_kpa=-1)
    with pytest.raises(ValueError, match="base_orientation"):
        FingerConfig(base_orientation="sideways")
    with pytest.raises(ValueError, match="unknown"):
        FingerConfig.from_dict({"geometry": {"n_segmentz": 20}})


def test_config_round_trips_through_a_dict():
    cfg = FingerConfig().replace(chambers={"max_pressure_kpa": 120.0}, base_orientation="up")
    assert FingerConfig.from_dict(cfg.to_dict()) == cfg


def test_shipped_model_files_match_the_generator():
    # Regenerate with: python -m softfinger_env.datagen.model_files
    assert (MODEL_DIR / "finger.xml").read_text() == build_finger_xml() + "\n"
    assert (MODEL_DIR / "scene.xml").read_text() == build_scene_xml() + "\n"


def test_shipped_scene_loads_in_plain_mujoco():
    import mujoco

    m = mujoco.MjModel.from_xml_path(str(MODEL_DIR / "scene.xml"))
    assert m.nu == 4 and m.nv == 40 and m.nskin == 4
