"""Builds the finger's MJCF from a FingerConfig: the one place the model is written.

`build_finger_xml(config)` gives the robot-only model (finger, chambers, cameras,
the endoscope LED); `build_scene_xml(config)` is the scene that includes it and adds
the outside world (label-camera lights, an overview camera), as MuJoCo Menagerie's
model folders do. `python -m softfinger_env.datagen.model_files` regenerates the
shipped files in ``softfinger_env/models/softfinger/``.

Visibility groups (MuJoCo geom and skin groups), so that each camera draws only
what it could see:

- group 1: the coloured inner wall and the tip cap -- the embedded camera's view;
- group 2: the translucent outer wall and the mount -- the label cameras' view;
- group 3: the marker dots on the backbone -- the label cameras' view;
- group 5: the stage (floor and two back walls with a 10 mm grid) -- the overview
  camera's only; no sensor ever sees it.
"""

from __future__ import annotations

import math
import xml.etree.ElementTree as ET
from pathlib import Path

import mujoco
import numpy as np

from .config import CHAMBERS, FingerConfig
from .derived import derive
from .frames import base_quat, quat_to_mat

GROUP_INNER = 1
GROUP_OUTER = 2
GROUP_MARKERS = 3
GROUP_STAGE = 5

# Colours of the three regions, chosen so one channel relation names each
# (paper §2, §4.3): red R highest; blue B highest; yellow R and G high, B low.
REGION_NAMES: tuple[str, str, str] = ("red", "blue", "yellow")
REGION_RGBA: dict[str, tuple[float, float, float, float]] = {
    "red": (0.86, 0.10, 0.08, 1.0),
    "blue": (0.10, 0.22, 0.88, 1.0),
    "yellow": (0.92, 0.80, 0.08, 1.0),
}
DOT_RGBA = (0.0, 0.85, 0.0, 1.0)
OUTER_RGB = (0.92, 0.90, 0.86)

# The finger base hangs here in the world (m): high enough that a hanging finger clears the origin.
BASE_WORLD_POS_M = (0.0, 0.0, 0.2)
LABEL_CAMERA_DISTANCE_M = 0.3
# The two orthographic label views, in the order an outer frame holds them side by side:
# the base-frame axes (with sign) along image right and image down, and the camera's
# xyaxes (image right, image up) in the base frame that make it so.
LABEL_VIEWS: dict[str, tuple[tuple[str, str], tuple[int, ...]]] = {
    "side": (("-y", "+z"), (0, -1, 0, 0, 0, -1)),  # looks along -x at the y-z (up/down) plane
    "front": (("+x", "+z"), (1, 0, 0, 0, 0, -1)),  # looks along -y at the x-z (left/right) plane
}


def label_calibration(config: FingerConfig | None = None) -> dict[str, object]:
    """The label views' calibration as plain data (perception.labels.LabelCalibration's
    JSON form): an outer frame holding the views side by side, pixel -> base-frame mm."""
    lab = (config or FingerConfig()).label_camera
    views = []
    for i, (name, (axes, _)) in enumerate(LABEL_VIEWS.items()):
        views.append({"name": name, "x0_px": i * lab.width_px, "width_px": lab.width_px, "height_px": lab.height_px,
                      "mm_per_px": lab.mm_per_px, "axes": list(axes), "centre_mm": [0.0, lab.centre_arclength_mm]})
    return {"views": views, "reference_mm": [0.0, 0.0]}


def _fmt(values: object) -> str:
    arr = np.atleast_1d(np.asarray(values, dtype=np.float64)).ravel()
    return " ".join(f"{v:.6g}" for v in arr)


def _sub(parent: ET.Element, tag: str, **attrs: object) -> ET.Element:
    return ET.SubElement(parent, tag, {k: (v if isinstance(v, str) else _fmt(v)) for k, v in attrs.items()})


def _ring_weights(s_mm: float, seg_mm: float, n_seg: int) -> list[tuple[int, float]]:
    """Bone weights for a skin ring at arc length s: a hat blend between neighbouring
    segments so the wall bends smoothly over each joint. Bone -1 is the base."""
    i = min(int(math.floor(s_mm / seg_mm + 1e-9)), n_seg - 1)
    t = s_mm / seg_mm - i
    if t < 0.5:
        pairs = [(i, 0.5 + t), (i - 1, 0.5 - t)]
    else:
        pairs = [(i, 1.5 - t), (i + 1, t - 0.5)]
    pairs = [(b, w) for b, w in pairs if w > 1e-9 and b < n_seg]
    total = sum(w for _, w in pairs)
    return [(b, w / total) for b, w in pairs]


def _tube_skin(
    parent: ET.Element,
    name: str,
    cfg: FingerConfig,
    s_start_mm: float,
    s_end_mm: float,
    radius_mm: float,
    inward: bool,
    group: int,
    material: str,
    rgba: tuple[float, float, float, float],
) -> None:
    """A skinned tube from s_start to s_end, bound to the segment bodies (MuJoCo <skin>).

    Skin vertices are given in world coordinates at the bind pose (qpos0), and every
    bone's bindpos/bindquat is its body's world pose there.
    """
    g = cfg.geometry
    seg = g.segment_length_mm
    n_around = g.skin_vertices_around
    ring_step = seg / g.skin_rings_per_segment
    n_rings = int(round((s_end_mm - s_start_mm) / ring_step)) + 1
    s_values = np.linspace(s_start_mm, s_end_mm, n_rings)
    theta = 2 * math.pi * np.arange(n_around) / n_around
    rot = quat_to_mat(base_quat(cfg.base_orientation))
    base_pos = np.asarray(BASE_WORLD_POS_M)

    verts = []
    bone_verts: dict[int, list[tuple[int, float]]] = {}
    for r, s in enumerate(s_values):
        local = np.stack(
            [radius_mm * np.cos(theta), radius_mm * np.sin(theta), np.full(n_around, s)], axis=1
        ) * 1e-3
        verts.append(local @ rot.T + base_pos)
        for bone, w in _ring_weights(float(s), seg, g.n_segments):
            bone_verts.setdefault(bone, []).extend((r * n_around + j, w) for j in range(n_around))
    faces = []
    for r in range(n_rings - 1):
        for j in range(n_around):
            a, b = r * n_around + j, r * n_around + (j + 1) % n_around
            c, d = a + n_around, b + n_around
            # Counter-clockwise seen from outside gives outward normals; reverse for the lumen.
            faces += [(a, c, b), (b, c, d)] if inward else [(a, b, c), (b, d, c)]

    skin = _sub(
        parent,
        "skin",
        name=name,
        material=material,
        rgba=rgba,
        group=str(group),
        vertex=np.concatenate(verts),
        face=np.asarray(faces, dtype=np.float64),
    )
    base_q = base_quat(cfg.base_orientation)
    for bone in sorted(bone_verts):
        pairs = bone_verts[bone]
        body = "base" if bone < 0 else f"seg{bone}"
        bind_pos = base_pos + rot @ np.array([0.0, 0.0, max(bone, 0) * seg * 1e-3])
        _sub(
            skin,
            "bone",
            body=body,
            bindpos=bind_pos,
            bindquat=base_q,
            vertid=np.array([v for v, _ in pairs], dtype=np.float64),
            vertweight=np.array([w for _, w in pairs]),
        )


FINGER_FILE = "finger.xml"


def build_finger_xml(config: FingerConfig | None = None) -> str:
    """The robot-only MJCF of the finger described by `config`."""
    return ET.tostring(_build_finger(config or FingerConfig()), encoding="unicode")


def build_scene_xml(config: FingerConfig | None = None) -> str:
    """The scene: `finger.xml` included, plus the outside world (the label views' lights
    and an overview camera). Compile it with `compile_scene`, or from the model folder."""
    return ET.tostring(_build_scene(config or FingerConfig()), encoding="unicode")


def compile_scene(config: FingerConfig | None = None) -> mujoco.MjModel:
    """The scene of `config` as a MuJoCo model, without writing any file."""
    assets = {FINGER_FILE: build_finger_xml(config).encode(), STAGE_TEXTURE_FILE: stage_grid_png()}
    return mujoco.MjModel.from_xml_string(build_scene_xml(config), assets=assets)


# The stage the overview camera shows: a floor beyond the tip and two walls behind the
# finger, 10 mm grid (darker every 50 mm), so bends read against a scale. For humans
# only (group 5, drawn by no sensor's camera, no contact, no mass). Distances in the
# base frame (mm): the straight finger ends at 100 mm plus the 2.5 mm cap; a full bend
# swings the tip ~75 mm sideways, so walls at 110 mm and the floor at 125 mm clear it.
STAGE_TEXTURE_FILE = "stage_grid.png"
STAGE_TILE_MM = 50.0  # one texture tile: five 10 mm cells
STAGE_WALL_MM = 110.0
STAGE_FLOOR_MM = 125.0
STAGE_TOP_MM = -90.0  # the walls rise this far behind the base (towards the mount)
STAGE_FRONT_MM = 300.0  # the floor and walls reach this far towards the camera


def stage_grid_png(px_per_mm: int = 5) -> bytes:
    """One tile of the stage's grid as PNG: light paper, a line every 10 mm, a bold one every 50 mm."""
    import cv2

    n = int(STAGE_TILE_MM * px_per_mm)
    tile = np.full((n, n, 3), 236, np.uint8)
    step = 10 * px_per_mm
    for k in range(step, n, step):
        tile[k - 1:k + 1, :] = tile[:, k - 1:k + 1] = 196
    for edge in (slice(0, 2), slice(n - 2, n)):
        tile[edge, :] = tile[:, edge] = 150
    ok, png = cv2.imencode(".png", tile)  # grey: the channel order does not matter
    if not ok:
        raise RuntimeError("OpenCV could not encode the stage texture as PNG")
    return png.tobytes()


def _build_scene(cfg: FingerConfig) -> ET.Element:
    lab = cfg.label_camera
    root = ET.Element("mujoco", model="softfinger scene")
    _sub(root, "include", file=FINGER_FILE)
    asset = _sub(root, "asset")
    _sub(asset, "texture", name="stage_grid", type="2d", file=STAGE_TEXTURE_FILE)
    # texuniform: texrepeat counts tiles per metre, so a tile is STAGE_TILE_MM on every plane.
    reps = 1000.0 / STAGE_TILE_MM
    _sub(asset, "material", name="stage_grid", texture="stage_grid", texuniform="true", texrepeat=(reps, reps),
         specular=0.0, shininess=0.0, reflectance=0.0)
    world = _sub(root, "worldbody")
    base_w = np.asarray(BASE_WORLD_POS_M)
    rot = quat_to_mat(base_quat(cfg.base_orientation))

    def world_of(p_base_mm: tuple[float, float, float]) -> np.ndarray:
        return base_w + rot @ (np.asarray(p_base_mm, dtype=float) * 1e-3)

    c, d = lab.centre_arclength_mm * 1e-3, LABEL_CAMERA_DISTANCE_M
    # Outside light for the label cameras (the LED inside is off for them and vice versa),
    # shining along each view's line of sight; directions and positions are the base
    # frame's, turned into the world.
    for name, pos_b, dir_b, ambient in (("side", (d, 0.0, c), (-1.0, 0.0, 0.0), (0.35, 0.35, 0.35)),
                                        ("front", (0.0, d, c), (0.0, -1.0, 0.0), (0.0, 0.0, 0.0))):
        _sub(world, "light", name=f"label_light_{name}", type="directional", pos=base_w + rot @ np.array(pos_b),
             dir=rot @ np.array(dir_b), castshadow="false", diffuse=(0.6, 0.6, 0.6), ambient=ambient,
             specular=(0, 0, 0))

    # The stage: planes face the finger (local z = their normal, towards it); xyaxes keep
    # the grid's lines along the base frame's axes.
    w, f, top = STAGE_WALL_MM, STAGE_FLOOR_MM, STAGE_TOP_MM
    ex, ey, ez = rot[:, 0], rot[:, 1], rot[:, 2]
    half_z, mid_z = (f - top) / 2, (f + top) / 2
    # Laterally from the walls to STAGE_FRONT_MM on the camera's side, past the frame's edges.
    half_l, mid_l = (STAGE_FRONT_MM + w) / 2, (STAGE_FRONT_MM - w) / 2
    for name, centre_mm, xaxis, yaxis, size_mm in (
        ("stage_floor", (mid_l, mid_l, f), ex, -ey, (half_l, half_l)),
        ("stage_wall_x", (-w, mid_l, mid_z), ey, ez, (half_l, half_z)),
        ("stage_wall_y", (mid_l, -w, mid_z), ez, ex, (half_z, half_l)),
    ):
        _sub(world, "geom", name=name, type="plane", pos=world_of(centre_mm), xyaxes=(*xaxis, *yaxis),
             size=(size_mm[0] * 1e-3, size_mm[1] * 1e-3, 0.01), material="stage_grid", group=str(GROUP_STAGE),
             contype="0", conaffinity="0")

    # Overview: a three-quarter view from between the right and down bending planes,
    # 25 degrees above the lateral plane (towards the base), aimed at the middle of the
    # workspace, so that a bend in any of the four directions and the diagonals reads
    # as a distinct shape; the workspace (~150 mm tall) fills a 640x480 frame.
    centre = world_of((0.0, 0.0, 40.0))
    elev, azim, dist = math.radians(25.0), math.radians(45.0), 0.42
    eye = centre + rot @ (dist * np.array([math.cos(elev) * math.cos(azim), math.cos(elev) * math.sin(azim),
                                           -math.sin(elev)]))
    fwd = (centre - eye) / np.linalg.norm(centre - eye)
    up = -ez  # the base's side is up in the picture: the finger hangs from the top
    right = np.cross(fwd, up)
    right /= np.linalg.norm(right)
    _sub(world, "camera", name="overview", pos=eye, xyaxes=(*right, *np.cross(right, fwd)), fovy=26)
    # The overview's own lights (off for every sensor camera; FingerSim turns them on
    # only for the overview): a key light from above the camera and a dimmer fill.
    for name, from_b, diffuse, ambient in (("stage_key", (1.0, 0.3, -1.2), 0.75, 0.25),
                                           ("stage_fill", (-0.2, 1.0, -0.4), 0.3, 0.0)):
        dir_w = -(rot @ np.asarray(from_b))
        _sub(world, "light", name=name, type="directional", pos=world_of((0.0, 0.0, -100.0)),
             dir=dir_w / np.linalg.norm(dir_w), castshadow="false", diffuse=(diffuse,) * 3,
             ambient=(ambient,) * 3, specular=(0.15, 0.15, 0.15), active="false")
    ET.indent(root, space="  ")
    return root


def _build_finger(cfg: FingerConfig) -> ET.Element:
    p = derive(cfg)
    g, ch, cam, lab, phys = cfg.geometry, cfg.chambers, cfg.embedded_camera, cfg.label_camera, cfg.physics
    mm = 1e-3
    seg_m = g.segment_length_mm * mm
    n = g.n_segments

    root = ET.Element("mujoco", model="softfinger")
    _sub(root, "compiler", angle="radian", autolimits="true")
    option = _sub(
        root,
        "option",
        timestep=phys.timestep_s,
        integrator=phys.integrator,
        gravity=(0.0, 0.0, -9.81 if phys.gravity else 0.0),
    )
    # Nothing touches the finger; the two cameras and the chambers need no contact.
    _sub(option, "flag", contact="disable", eulerdamp="enable" if phys.implicit_damping else "disable")
    _sub(root, "statistic", extent=0.2, center=BASE_WORLD_POS_M)

    visual = _sub(root, "visual")
    _sub(
        visual,
        "global",
        offwidth=str(max(cam.width_px, lab.width_px, 640)),
        offheight=str(max(cam.height_px, lab.height_px, 480)),
    )
    # No shadow map and no multisampling: ~20x faster frames on a software renderer.
    _sub(visual, "quality", shadowsize="0", offsamples="0")
    _sub(visual, "headlight", active="0", ambient=(0, 0, 0), diffuse=(0, 0, 0), specular=(0, 0, 0))
    # znear = 0.005 x extent = 1 mm: the lumen wall starts 14 mm in front of the lens.
    _sub(visual, "map", znear=0.005, zfar=20.0)
    _sub(visual, "rgba", haze=(0, 0, 0, 1))

    default = _sub(root, "default")
    _sub(
        default,
        "joint",
        type="hinge",
        stiffness=p.joint_stiffness_nm_per_rad,
        damping=p.joint_damping_nms_per_rad,
        armature=phys.joint_armature_kg_m2,
    )
    _sub(default, "geom", contype="0", conaffinity="0", density="0")
    _sub(default, "site", group="4")

    asset = _sub(root, "asset")
    for name in REGION_NAMES:
        # Matte silicone: weak, broad highlights so colours keep their channel order.
        _sub(asset, "material", name=f"wall_{name}", rgba=REGION_RGBA[name], specular=0.15, shininess=0.1)
    _sub(asset, "material", name="outer", rgba=(*OUTER_RGB, lab.outer_wall_alpha), specular=0.1, shininess=0.1)
    _sub(asset, "material", name="dot", rgba=DOT_RGBA, specular=0.0, shininess=0.0)
    _sub(asset, "material", name="mount", rgba=(0.25, 0.25, 0.27, 1.0), specular=0.2)

    world = _sub(root, "worldbody")
    base = _sub(world, "body", name="base", pos=BASE_WORLD_POS_M, quat=base_quat(cfg.base_orientation))

    # Embedded camera: lens on the axis, looking along +z; image right = +x, image down = +y.
    cam_pos = (0.0, 0.0, -cam.setback_mm * mm)
    _sub(base, "camera", name="embedded", pos=cam_pos, xyaxes=(1, 0, 0, 0, -1, 0), fovy=cam.fovy_deg)
    _sub(base, "camera", name="embedded_cnn", pos=cam_pos, xyaxes=(1, 0, 0, 0, -1, 0), fovy=cam.cnn_fovy_deg)
    _sub(
        base,
        "light",
        name="led",
        type="spot",
        pos=(0.0, 0.0, cam_pos[2] + 0.5 * mm),
        dir=(0, 0, 1),
        castshadow="false",
        diffuse=(0.7, 0.7, 0.7),
        ambient=(0.0, 0.0, 0.0),
        specular=(0.1, 0.1, 0.1),
        attenuation=cam.led_attenuation,
        cutoff=cam.led_cutoff_deg,
        exponent=1,
    )

    # Label cameras: orthographic; fovy is the vertical extent in metres.
    c = lab.centre_arclength_mm * mm
    d = LABEL_CAMERA_DISTANCE_M
    # Each looks at the finger from distance d along the axis its image does not show.
    label_pos = {"side": (d, 0.0, c), "front": (0.0, d, c)}
    for name, (_, xyaxes) in LABEL_VIEWS.items():
        _sub(base, "camera", name=f"label_{name}", projection="orthographic", fovy=lab.extent_mm * mm,
             pos=label_pos[name], xyaxes=xyaxes)

    # The clamp that holds the base, behind the reference dot (never in front of it).
    _sub(base, "geom", name="mount", type="cylinder", size=(g.outer_radius_mm * 1.3 * mm, 8 * mm),
         pos=(0, 0, -(lab.dot_radius_mm + 9) * mm), material="mount", group=str(GROUP_OUTER))
    _sub(base, "site", name="marker0", pos=(0, 0, 0))

    marker_s = {float(s): k for k, s in enumerate(g.marker_arclengths_mm)}
    dot_r = lab.dot_radius_mm * mm

    def add_dot(body: ET.Element, k: int, z_m: float) -> None:
        _sub(body, "geom", name=f"dot{k}", type="sphere", size=dot_r, pos=(0, 0, z_m),
             material="dot", group=str(GROUP_MARKERS))

    add_dot(base, 0, 0.0)
    ixx, iyy, izz = p.segment_inertia_kg_m2
    parent = base
    for i in range(n):
        body = _sub(parent, "body", name=f"seg{i}", pos=(0, 0, 0 if i == 0 else seg_m))
        _sub(body, "joint", name=f"bend{i}_x", axis=(1, 0, 0))
        _sub(body, "joint", name=f"bend{i}_y", axis=(0, 1, 0))
        _sub(body, "inertial", pos=(0, 0, seg_m / 2), mass=p.segment_mass_kg, diaginertia=(ixx, iyy, izz))
        for s, k in marker_s.items():
            if k > 0 and abs(s - (i + 1) * g.segment_length_mm) < 1e-6:
                _sub(body, "site", name=f"marker{k}", pos=(0, 0, seg_m))
                add_dot(body, k, seg_m)
            elif k > 0 and i * g.segment_length_mm < s < (i + 1) * g.segment_length_mm:
                z = (s - i * g.segment_length_mm) * mm
                _sub(body, "site", name=f"marker{k}", pos=(0, 0, z))
                add_dot(body, k, z)
        parent = body
    tip = parent
    _sub(tip, "site", name="tip", pos=(0, 0, seg_m))
    # Closed end of the lumen (yellow) and of the outer structure.
    wall_mm = g.outer_radius_mm - g.inner_radius_mm
    _sub(tip, "geom", name="tip_cap", type="cylinder", size=(g.inner_radius_mm * mm, 0.5 * mm),
         pos=(0, 0, seg_m + 0.5 * mm), material="wall_yellow", group=str(GROUP_INNER))
    _sub(tip, "geom", name="outer_cap", type="cylinder", size=(g.outer_radius_mm * mm, wall_mm / 2 * mm),
         pos=(0, 0, seg_m + wall_mm / 2 * mm), material="outer", group=str(GROUP_OUTER))

    tendon = _sub(root, "tendon")
    # Sum of hinge angles = total bend in each plane. "x": towards +x (right), a
    # rotation about +y; "y": towards +y (down), a rotation about -x.
    tx = _sub(tendon, "fixed", name="bend_x")
    ty = _sub(tendon, "fixed", name="bend_y")
    for i in range(n):
        _sub(tx, "joint", joint=f"bend{i}_y", coef=1.0)
        _sub(ty, "joint", joint=f"bend{i}_x", coef=-1.0)

    actuator = _sub(root, "actuator")
    # act = chamber pressure (kPa), following the command through the valve's first-order
    # lag (filterexact: exact discretisation); force = moment p*A*e on every hinge.
    signs = {"up": ("bend_y", -1), "down": ("bend_y", 1), "left": ("bend_x", -1), "right": ("bend_x", 1)}
    for name in CHAMBERS:
        tend, sign = signs[name]
        _sub(actuator, "general", name=f"chamber_{name}", tendon=tend, gear=(sign,),
             dyntype="filterexact", dynprm=(ch.valve_time_constant_s,),
             gaintype="fixed", gainprm=(p.moment_per_kpa_nm,), biastype="none",
             ctrlrange=(0.0, ch.max_pressure_kpa), ctrllimited="true")

    deformable = _sub(root, "deformable")
    s0 = 0.0
    for name, length in zip(REGION_NAMES, g.region_lengths_mm):
        _tube_skin(deformable, f"inner_{name}", cfg, s0, s0 + length, g.inner_radius_mm, inward=True,
                   group=GROUP_INNER, material=f"wall_{name}", rgba=REGION_RGBA[name])
        s0 += length
    _tube_skin(deformable, "outer", cfg, 0.0, g.length_mm, g.outer_radius_mm, inward=False,
               group=GROUP_OUTER, material="outer", rgba=(*OUTER_RGB, lab.outer_wall_alpha))

    ET.indent(root, space="  ")
    return root


MODEL_DIR = Path(__file__).resolve().parent.parent / "models" / "softfinger"
