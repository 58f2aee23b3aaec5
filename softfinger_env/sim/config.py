"""Typed configuration of the simulated finger: one object, defaults that reproduce the paper.

Every physical value carries its unit in its name and, beside it, where it comes
from: the paper (`../shared/seed/soft_robotic_finger_paper.txt`, cited as "paper §n"),
a material datasheet or textbook value, or the numerical reason it was chosen.
The model README (`softfinger_env/models/softfinger/README.md`) repeats the
derivations.

`FingerConfig.to_dict()` / `FingerConfig.from_dict()` round-trip through JSON, so
the config can be saved beside every artefact it produced.
"""

from __future__ import annotations

import dataclasses
import math
from dataclasses import dataclass, field
from typing import Any, Literal, Mapping

from perception.directions import DIRECTIONS

LightingLevel = Literal["dark", "a_bit_dark", "common", "bright"]
LIGHTING_LEVELS: tuple[str, ...] = ("dark", "a_bit_dark", "common", "bright")
BaseOrientation = Literal["down", "up", "horizontal"]
BASE_ORIENTATIONS: tuple[str, ...] = ("down", "up", "horizontal")

# Chamber order used everywhere (actions, pressures, actuators): the direction each
# chamber bends the tip towards, in the finger's base frame (see frames.py).
CHAMBERS: tuple[str, ...] = DIRECTIONS


def _positive(name: str, value: float) -> None:
    if not (isinstance(value, (int, float)) and math.isfinite(value) and value > 0):
        raise ValueError(f"{name} must be a finite number > 0, got {value!r}")


def _non_negative(name: str, value: float) -> None:
    if not (isinstance(value, (int, float)) and math.isfinite(value) and value >= 0):
        raise ValueError(f"{name} must be a finite number >= 0, got {value!r}")


def _range(name: str, value: tuple[float, float], lo: float = -math.inf) -> None:
    if len(value) != 2 or not all(math.isfinite(v) for v in value) or value[0] > value[1]:
        raise ValueError(f"{name} must be a (low, high) pair with low <= high, got {value!r}")
    if value[0] < lo:
        raise ValueError(f"{name} must not go below {lo}, got {value!r}")


@dataclass(frozen=True)
class GeometryConfig:
    """Shape of the finger. Lengths in millimetres, measured along the backbone from the base."""

    # paper §2: "4 cm for red region, 3 cm for blue region, and 3 cm for yellow region",
    # listed from the base (red) to the tip (yellow); the chamber is 10 cm long.
    region_lengths_mm: tuple[float, float, float] = (40.0, 30.0, 30.0)
    # The paper gives no diameter. 6 mm lumen / 10 mm outer radius is the size of a
    # human finger (paper §2: "referring to human's finger") and leaves a 4 mm wall for
    # the four pneumatic chambers.
    inner_radius_mm: float = 6.0
    outer_radius_mm: float = 10.0
    # Rigid segments of the discretised continuum; 20 x 5 mm puts the colour
    # boundaries (40, 70 mm) and every marker exactly on a joint.
    n_segments: int = 20
    # paper Fig. 3(b): the fixed reference dot at the base, then joints and fingertip.
    marker_arclengths_mm: tuple[float, float, float, float] = (0.0, 40.0, 70.0, 100.0)
    # Rendering resolution of the skinned tube: vertices around, rings per segment.
    skin_vertices_around: int = 32
    skin_rings_per_segment: int = 2

    def __post_init__(self) -> None:
        if len(self.region_lengths_mm) != 3:
            raise ValueError(
                f"region_lengths_mm must hold three lengths (red, blue, yellow), got {self.region_lengths_mm!r}"
            )
        for i, v in enumerate(self.region_lengths_mm):
            _positive(f"region_lengths_mm[{i}]", v)
        _positive("inner_radius_mm", self.inner_radius_mm)
        _positive("outer_radius_mm", self.outer_radius_mm)
        if self.outer_radius_mm <= self.inner_radius_mm:
            raise ValueError(
                f"outer_radius_mm ({self.outer_radius_mm}) must exceed inner_radius_mm ({self.inner_radius_mm})"
            )
        if not isinstance(self.n_segments, int) or self.n_segments < 20:
            raise ValueError(f"n_segments must be an integer >= 20, got {self.n_segments!r}")
        m = self.marker_arclengths_mm
        if len(m) != 4 or m[0] != 0.0 or any(b <= a for a, b in zip(m, m[1:])) or m[-1] > self.length_mm:
            raise ValueError(
                "marker_arclengths_mm must be four increasing arc lengths starting at 0 (the fixed "
                f"reference) and ending at most at the chamber length {self.length_mm} mm, got {m!r}"
            )
        if self.skin_vertices_around < 8:
            raise ValueError(f"skin_vertices_around must be >= 8, got {self.skin_vertices_around!r}")
        if self.skin_rings_per_segment < 1:
            raise ValueError(f"skin_rings_per_segment must be >= 1, got {self.skin_rings_per_segment!r}")

    @property
    def length_mm(self) -> float:
        """Length of the inner chamber (and of the bending backbone)."""
        return float(sum(self.region_lengths_mm))

    @property
    def segment_length_mm(self) -> float:
        return self.length_mm / self.n_segments


@dataclass(frozen=True)
class MaterialConfig:
    """Silicone of the finger body."""

    # Effective Young's modulus of the outer structure, which carries the bending
    # (paper §2: "the outer chamber has a certain hardness to support the soft finger").
    # 0.25 MPa: a shore 10A-20A platinum silicone (Smooth-On Dragon Skin 10/20 datasheets
    # give 100 % moduli of 0.15-0.34 MPa).
    youngs_modulus_mpa: float = 0.25
    # Cured platinum silicone, 1.07 g/cm^3 (Dragon Skin datasheets: specific gravity 1.07).
    density_kg_m3: float = 1070.0
    # Kelvin-Voigt time constant eta/E of the silicone's viscous loss: joint damping is
    # this times the joint stiffness. 20 ms gives the 4.9 Hz first bending mode a damping
    # ratio of about 0.3 (37 % overshoot on release, measured by
    # tests/test_physics.py), a lightly underdamped finger as pneumatic soft fingers are.
    viscous_time_constant_s: float = 0.02

    def __post_init__(self) -> None:
        _positive("youngs_modulus_mpa", self.youngs_modulus_mpa)
        _positive("density_kg_m3", self.density_kg_m3)
        _non_negative("viscous_time_constant_s", self.viscous_time_constant_s)


@dataclass(frozen=True)
class ChamberConfig:
    """The four pneumatic chambers (up, down, left, right) and their valves."""

    # Cross-section of one chamber: a 2 mm x 12 mm arc slot in the 4 mm wall.
    area_mm2: float = 24.0
    # Distance from the backbone (neutral axis) to the chamber's centroid: mid-wall.
    centroid_offset_mm: float = 8.0
    # Chosen so that one chamber alone at maximum bends the tip past 90 degrees against
    # gravity with the base pointing down (tested); typical of silicone fingers (50-200 kPa).
    max_pressure_kpa: float = 100.0
    # First-order valve + tubing fill time constant. Solenoid valves feeding a few
    # millilitres of chamber through 1-2 m of tubing settle in tens of milliseconds.
    valve_time_constant_s: float = 0.05

    def __post_init__(self) -> None:
        _positive("area_mm2", self.area_mm2)
        _positive("centroid_offset_mm", self.centroid_offset_mm)
        _positive("max_pressure_kpa", self.max_pressure_kpa)
        _positive("valve_time_constant_s", self.valve_time_constant_s)

    @property
    def moment_per_kpa_nm(self) -> float:
        """Bending moment of one chamber per kPa: pressure x area x centroid offset, in N*m/kPa."""
        return 1e3 * (self.area_mm2 * 1e-6) * (self.centroid_offset_mm * 1e-3)


@dataclass(frozen=True)
class SensorConfig:
    """What a real endoscope's sensor and its USB pipeline do to the rendered image
    (`softfinger_env/sim/sensor.py`). `enabled=False` (the default) is the ideal camera:
    the rendered image as it is, plus `LightingConfig.noise_std`. `SensorConfig.realistic()`
    is a typical small VGA endoscope module; the sources of its values are in the model
    README's "Realistic camera" section.

    In order: vignetting (relative illumination falling to `corner_illumination` at the
    corners, cos^4-like), auto-exposure (an analog gain within `gain_range` that brings
    the frame's mean to `ae_target`, moving `ae_speed` of the way each frame), shot and
    read noise (`full_well_e` electrons at saturation, `read_noise_e`; both amplified by
    the gain, so the noise grows in the dark), 8-bit quantisation, auto white balance (a
    grey-world estimate, `awb_strength` of it, gains bounded by `awb_max_gain`, moving
    `awb_speed` a frame) with a slow random drift (`wb_drift_std` a frame), and MJPEG
    compression at `jpeg_quality` (0: none), as USB endoscopes stream 640x480 at 30 fps."""

    enabled: bool = False
    # Relative illumination at the corner (fraction): "more than 60 %" for a ~110 degree
    # endoscope lens (PMC5823421).
    corner_illumination: float = 0.6
    # Mean of the frame the exposure aims at (fraction of full scale), and the fraction of
    # the way (in log gain) it moves each frame: settles in ~10 frames (assumed, UVC-like).
    ae_target: float = 0.40
    ae_speed: float = 0.3
    # Analog gain (x): 0-24 dB, the usual AGC range of small VGA camera chips (OV7910: +18 dB boost).
    gain_range: tuple[float, float] = (1.0, 16.0)
    # Electrons at saturation and read noise (e-): peak SNR 40 dB, below the 48 dB of a
    # 6 um-pixel VGA chip (OV7950 datasheet) as suits smaller endoscope pixels (assumed).
    full_well_e: float = 10_000.0
    read_noise_e: float = 10.0
    # Grey-world auto white balance: fraction applied, bound on each gain (x), fraction of
    # the way per frame; and its drift (log std per frame). Assumed typical values.
    awb_strength: float = 0.5
    awb_max_gain: float = 1.25
    awb_speed: float = 0.1
    wb_drift_std: float = 0.005
    # MJPEG quality (0-100; 0: none): USB endoscopes stream 640x480 at 30 fps as MJPEG.
    jpeg_quality: int = 75

    def __post_init__(self) -> None:
        if not (0.0 < self.corner_illumination <= 1.0):
            raise ValueError(f"corner_illumination must be in (0, 1], got {self.corner_illumination!r}")
        if not (0.0 < self.ae_target < 1.0):
            raise ValueError(f"ae_target must be in (0, 1), got {self.ae_target!r}")
        for name in ("ae_speed", "awb_speed", "awb_strength"):
            v = getattr(self, name)
            if not (0.0 <= v <= 1.0):
                raise ValueError(f"{name} must be in [0, 1], got {v!r}")
        _range("gain_range", self.gain_range, lo=1e-3)
        _positive("full_well_e", self.full_well_e)
        _non_negative("read_noise_e", self.read_noise_e)
        _non_negative("wb_drift_std", self.wb_drift_std)
        if not (self.awb_max_gain >= 1.0 and math.isfinite(self.awb_max_gain)):
            raise ValueError(f"awb_max_gain must be >= 1, got {self.awb_max_gain!r}")
        if not (isinstance(self.jpeg_quality, int) and 0 <= self.jpeg_quality <= 100):
            raise ValueError(f"jpeg_quality must be an integer in [0, 100] (0: no compression), got {self.jpeg_quality!r}")

    @classmethod
    def realistic(cls, **changes: Any) -> SensorConfig:
        """The typical endoscope module (every effect on), with optional changes."""
        return dataclasses.replace(cls(enabled=True), **changes)


@dataclass(frozen=True)
class EmbeddedCameraConfig:
    """The endoscope at the base, inside the chamber, looking along it (paper §2)."""

    # paper §2: "The camera's resolution is 640x480 and the frame rate is as high as 30 fps".
    width_px: int = 640
    height_px: int = 480
    frame_rate_hz: float = 30.0
    # Vertical field of view: 75 degrees is 104 degrees diagonal at 4:3, a wide-angle
    # endoscope lens (USB endoscopes of this resolution are sold with 60-120 degrees).
    # Narrower lenses lose the far, coloured part of the chamber behind the edge of the
    # image once the finger bends past ~60 degrees.
    fovy_deg: float = 75.0
    # Distance of the lens behind the first ring of the chamber (inside the sealing device).
    setback_mm: float = 0.0
    # paper §3.1 (4): the boundary image is cut out and scaled from 640x480 to 224x115.
    # The cut keeps the full width and the centred 329 rows (the CNN input's aspect),
    # then scales by 0.35.
    crop_px: tuple[int, int] = (640, 329)
    cnn_input_px: tuple[int, int] = (224, 115)
    # The endoscope's LED ring, modelled as a spot light at the lens.
    led_attenuation: tuple[float, float, float] = (1.0, 0.0, 40.0)
    led_cutoff_deg: float = 80.0
    # The sensor and its pipeline: ideal by default; SensorConfig.realistic() for a real endoscope's.
    sensor: SensorConfig = field(default_factory=SensorConfig)

    def __post_init__(self) -> None:
        for n in ("width_px", "height_px"):
            v = getattr(self, n)
            if not isinstance(v, int) or v < 8:
                raise ValueError(f"{n} must be an integer >= 8, got {v!r}")
        _positive("frame_rate_hz", self.frame_rate_hz)
        if not (0 < self.fovy_deg < 170):
            raise ValueError(f"fovy_deg must be in (0, 170), got {self.fovy_deg!r}")
        _non_negative("setback_mm", self.setback_mm)
        cw, ch = self.crop_px
        if not (0 < cw <= self.width_px and 0 < ch <= self.height_px):
            raise ValueError(
                f"crop_px {self.crop_px!r} must fit inside the {self.width_px}x{self.height_px} image"
            )

    @property
    def cnn_fovy_deg(self) -> float:
        """Vertical field of view of the cropped window: rendering at this fovy at the
        CNN input size gives the paper's crop-and-scale without rendering 640x480."""
        half = math.radians(self.fovy_deg) / 2
        return math.degrees(2 * math.atan(math.tan(half) * self.crop_px[1] / self.height_px))


@dataclass(frozen=True)
class LabelCameraConfig:
    """The outer camera that sees the marker dots (paper Fig. 2(a), Fig. 3(b)).

    Two orthographic (telecentric) views, one looking along the base x axis (the
    up-down bending plane) and one along the base y axis (the left-right plane), so
    3-D marker positions can be recovered: diagonal bends leave either plane.
    """

    width_px: int = 640
    height_px: int = 480
    # Vertical extent of the orthographic view: 120 mm over 480 px is 0.25 mm/px, and
    # the 160 mm width covers the tip at any reachable bend.
    extent_mm: float = 120.0
    # Backbone arc length at the image centre.
    centre_arclength_mm: float = 50.0
    # Marker dots are spheres on the backbone seen through the translucent outer
    # wall: a dot painted at one azimuth of the surface turns edge-on to any fixed
    # camera at 90 degree bends; a sphere's projection is a disc centred exactly on
    # its centre from every direction.
    dot_radius_mm: float = 2.5
    outer_wall_alpha: float = 0.3

    def __post_init__(self) -> None:
        for n in ("width_px", "height_px"):
            v = getattr(self, n)
            if not isinstance(v, int) or v < 8:
                raise ValueError(f"{n} must be an integer >= 8, got {v!r}")
        _positive("extent_mm", self.extent_mm)
        _positive("dot_radius_mm", self.dot_radius_mm)
        if not (0.0 <= self.outer_wall_alpha < 1.0):
            raise ValueError(f"outer_wall_alpha must be in [0, 1), got {self.outer_wall_alpha!r}")

    @property
    def mm_per_px(self) -> float:
        return self.extent_mm / self.height_px


@dataclass(frozen=True)
class LightingRandomization:
    """Per-episode ranges, drawn uniformly at `reset(seed=...)`."""

    led_scale: tuple[float, float] = (0.6, 1.4)
    ambient: tuple[float, float] = (0.0, 0.2)
    color_temperature_k: tuple[float, float] = (3500.0, 8000.0)
    noise_std: tuple[float, float] = (0.0, 6.0)

    def __post_init__(self) -> None:
        _range("led_scale", self.led_scale, 0.0)
        _range("ambient", self.ambient, 0.0)
        _range("color_temperature_k", self.color_temperature_k, 1000.0)
        _range("noise_std", self.noise_std, 0.0)


@dataclass(frozen=True)
class LightingConfig:
    """Light inside the chamber as the embedded camera sees it (paper Fig. 10-11)."""

    level: LightingLevel = "common"
    # Neutral daylight white; warmer (lower) tints the LED towards red.
    color_temperature_k: float = 6500.0
    # Standard deviation of additive Gaussian sensor noise, in 8-bit grey levels.
    noise_std: float = 0.0
    randomization: LightingRandomization | None = None

    def __post_init__(self) -> None:
        if self.level not in LIGHTING_LEVELS:
            raise ValueError(f"lighting level must be one of {LIGHTING_LEVELS}, got {self.level!r}")
        if not (1000.0 <= self.color_temperature_k <= 40000.0):
            raise ValueError(f"color_temperature_k must be in [1000, 40000], got {self.color_temperature_k!r}")
        _non_negative("noise_std", self.noise_std)


@dataclass(frozen=True)
class PhysicsConfig:
    """Integrator settings."""

    # 1 ms: the joint armature below bounds the stiffest mode at ~140 rad/s, so
    # semi-implicit Euler is stable with a wide margin; 33 steps per 30 Hz frame.
    timestep_s: float = 0.001
    # Semi-implicit Euler with *explicit* joint damping (MuJoCo's eulerdamp off): the
    # armature keeps damping/inertia at 376 1/s, stable for steps up to 2/376 = 5 ms.
    # Against a 0.1 ms reference over 30 s of random pressures the tip stays within
    # 1.0 mm (implicitfast: 1.9 mm, its implicit damping adds numerical dissipation),
    # at 1.7x the speed (benchmarks/bench_integrators.py).
    integrator: Literal["implicitfast", "implicit", "Euler", "RK4"] = "Euler"
    implicit_damping: bool = False
    # Rotor-like inertia added to each hinge, kg*m^2. Numerical: a 5 mm silicone
    # segment has 2.4e-8 kg*m^2 about its joint, which would need a ~0.05 ms step.
    # 1e-5 lengthens the first bending mode's period by 3 % (0.206 s against 0.200 s
    # without it, checked by tests/test_physics.py) and allows a 1 ms step.
    joint_armature_kg_m2: float = 1e-5
    gravity: bool = True

    def __post_init__(self) -> None:
        _positive("timestep_s", self.timestep_s)
        _non_negative("joint_armature_kg_m2", self.joint_armature_kg_m2)
        if self.integrator not in ("implicitfast", "implicit", "Euler", "RK4"):
            raise ValueError(f"integrator must be implicitfast, implicit, Euler or RK4, got {self.integrator!r}")


@dataclass(frozen=True)
class FingerConfig:
    """Everything that defines one simulated finger. Defaults reproduce the paper."""

    geometry: GeometryConfig = field(default_factory=GeometryConfig)
    material: MaterialConfig = field(default_factory=MaterialConfig)
    chambers: ChamberConfig = field(default_factory=ChamberConfig)
    embedded_camera: EmbeddedCameraConfig = field(default_factory=EmbeddedCameraConfig)
    label_camera: LabelCameraConfig = field(default_factory=LabelCameraConfig)
    lighting: LightingConfig = field(default_factory=LightingConfig)
    physics: PhysicsConfig = field(default_factory=PhysicsConfig)
    # "down": base up, tip pointing at the floor, as on a gripper (the default).
    base_orientation: BaseOrientation = "down"

    def __post_init__(self) -> None:
        if self.base_orientation not in BASE_ORIENTATIONS:
            raise ValueError(
                f"base_orientation must be one of {BASE_ORIENTATIONS}, got {self.base_orientation!r}"
            )

    def replace(self, **changes: Any) -> FingerConfig:
        """A copy with some fields changed; nested configs may be given as dicts of changes."""
        resolved: dict[str, Any] = {}
        for key, value in changes.items():
            current = getattr(self, key)
            if dataclasses.is_dataclass(current) and isinstance(value, Mapping):
                value = dataclasses.replace(current, **value)
            resolved[key] = value
        return dataclasses.replace(self, **resolved)

    def to_dict(self) -> dict[str, Any]:
        return dataclasses.asdict(self)

    @classmethod
    def from_dict(cls, data: Mapping[str, Any]) -> FingerConfig:
        return _from_dict(cls, data)


def _from_dict(cls: Any, data: Mapping[str, Any]) -> Any:
    if not isinstance(data, Mapping):
        raise TypeError(f"expected a mapping for {cls.__name__}, got {type(data).__name__}")
    known = {f.name: f for f in dataclasses.fields(cls)}
    unknown = set(data) - set(known)
    if unknown:
        raise ValueError(f"unknown {cls.__name__} fields {sorted(unknown)}; expected some of {sorted(known)}")
    kwargs: dict[str, Any] = {}
    nested = {
        "geometry": GeometryConfig,
        "material": MaterialConfig,
        "chambers": ChamberConfig,
        "embedded_camera": EmbeddedCameraConfig,
        "label_camera": LabelCameraConfig,
        "lighting": LightingConfig,
        "physics": PhysicsConfig,
        "randomization": LightingRandomization,
        "sensor": SensorConfig,
    }
    for key, value in data.items():
        if key in nested and value is not None:
            kwargs[key] = _from_dict(nested[key], value)
        elif isinstance(value, list):
            kwargs[key] = tuple(value)
        else:
            kwargs[key] = value
    return cls(**kwargs)
