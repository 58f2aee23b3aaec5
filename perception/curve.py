"""Bending curves through the four markers (paper §3.3, Eq. 6).

`bezier_curve` is the paper's cubic Bezier with the markers as control points: it
starts at the reference dot and ends at the tip, and passes near, not through, the
two middle markers. `interpolating_curve` passes through all four (a cubic in
chord-length parameter), for users who want the markers on the curve.
"""

from __future__ import annotations

import numpy as np


def _check(points: np.ndarray, n_points: int) -> np.ndarray:
    p = np.asarray(points, dtype=np.float64)
    if p.shape[-2:] != (4, p.shape[-1]) or p.shape[-1] not in (2, 3):
        raise ValueError(f"expected four 2-D or 3-D points with shape (..., 4, 2|3), got {p.shape}")
    if not isinstance(n_points, (int, np.integer)) or n_points < 2:
        raise ValueError(f"n_points must be an integer >= 2, got {n_points!r}")
    return p


def bezier_curve(points: np.ndarray, n_points: int = 50) -> np.ndarray:
    """Paper Eq. 6: B(t) = (1-t)^3 p0 + 3t(1-t)^2 p1 + 3t^2(1-t) p2 + t^3 p3, t in [0, 1].

    `points` (..., 4, d): reference, 40 mm, 70 mm and tip markers. Returns (..., n_points, d).
    """
    p = _check(points, n_points)
    t = np.linspace(0.0, 1.0, n_points)
    basis = np.stack([(1 - t) ** 3, 3 * t * (1 - t) ** 2, 3 * t**2 * (1 - t), t**3], axis=1)  # (n, 4)
    return np.einsum("nk,...kd->...nd", basis, p)


def interpolating_curve(points: np.ndarray, n_points: int = 50) -> np.ndarray:
    """A cubic through all four points, parameterised by cumulative chord length.

    Returns (..., n_points, d) from the first point to the last.
    """
    p = _check(points, n_points)
    flat = p.reshape(-1, 4, p.shape[-1])
    out = np.empty((flat.shape[0], n_points, p.shape[-1]))
    for i, q in enumerate(flat):
        chord = np.linalg.norm(np.diff(q, axis=0), axis=1)
        if np.any(chord < 1e-12):
            # Coincident markers (a straight finger seen end-on): fall back to uniform spacing.
            chord = np.ones(3)
        u = np.concatenate([[0.0], np.cumsum(chord)])
        u /= u[-1]
        vander = np.vander(u, 4, increasing=True)  # (4, 4)
        coef = np.linalg.solve(vander, q)  # (4, d)
        s = np.linspace(0.0, 1.0, n_points)
        out[i] = np.vander(s, 4, increasing=True) @ coef
    return out.reshape(*p.shape[:-2], n_points, p.shape[-1])
