"""Lumped parameters of the discretised finger, derived from the physical config.

The finger is an Euler-Bernoulli rod cut into `n` rigid segments of length `l`
joined by two orthogonal hinges each. A hinge carries the bending rigidity of one
segment, ``k = E * I / l``; uniform curvature ``kappa`` then puts ``kappa * l`` on
every hinge, the same bending energy as the continuum. Damping follows a
Kelvin-Voigt material, ``c = tau * k``.
"""

from __future__ import annotations

import math
from dataclasses import asdict, dataclass

from .config import FingerConfig


@dataclass(frozen=True)
class DerivedParameters:
    segment_length_m: float
    cross_section_area_m2: float  # silicone only: annulus minus the four chambers
    second_moment_m4: float  # about a bending axis
    bending_rigidity_nm2: float  # E * I
    segment_mass_kg: float
    segment_inertia_kg_m2: tuple[float, float, float]  # about the segment's centre of mass (x, y, z)
    joint_stiffness_nm_per_rad: float
    joint_damping_nms_per_rad: float
    moment_per_kpa_nm: float
    total_mass_kg: float

    def as_dict(self) -> dict[str, object]:
        return asdict(self)


def derive(config: FingerConfig) -> DerivedParameters:
    g, mat, ch = config.geometry, config.material, config.chambers
    l = g.segment_length_mm * 1e-3
    ro, ri = g.outer_radius_mm * 1e-3, g.inner_radius_mm * 1e-3
    a_ch, e = ch.area_mm2 * 1e-6, ch.centroid_offset_mm * 1e-3
    area = math.pi * (ro**2 - ri**2) - 4 * a_ch
    if area <= 0:
        raise ValueError(
            f"the four chambers ({ch.area_mm2} mm^2 each) do not fit in the wall between "
            f"{g.inner_radius_mm} and {g.outer_radius_mm} mm"
        )
    if not (ri < e < ro):
        raise ValueError(
            f"chamber centroid_offset_mm ({ch.centroid_offset_mm}) must lie inside the wall "
            f"({g.inner_radius_mm}, {g.outer_radius_mm}) mm"
        )
    # Hollow circular section minus the two chambers that lie on the bending plane
    # (parallel axis term A*e^2 each); the two on the neutral axis remove little.
    second_moment = math.pi / 4 * (ro**4 - ri**4) - 2 * a_ch * e**2
    ei = mat.youngs_modulus_mpa * 1e6 * second_moment
    mass = mat.density_kg_m3 * area * l
    r2 = ro**2 + ri**2
    inertia_xx = mass * (3 * r2 + l**2) / 12
    inertia_zz = mass * r2 / 2
    k = ei / l
    return DerivedParameters(
        segment_length_m=l,
        cross_section_area_m2=area,
        second_moment_m4=second_moment,
        bending_rigidity_nm2=ei,
        segment_mass_kg=mass,
        segment_inertia_kg_m2=(inertia_xx, inertia_xx, inertia_zz),
        joint_stiffness_nm_per_rad=k,
        joint_damping_nms_per_rad=mat.viscous_time_constant_s * k,
        moment_per_kpa_nm=ch.moment_per_kpa_nm,
        total_mass_kg=mass * g.n_segments,
    )
