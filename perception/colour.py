"""Colour regions of the inner chamber by channel relation (paper §3.1 (1), §4.3).

"Method B does not care about the size of RGB values but concerns with the size
relationship between each channel. For example, red only satisfies that the values
of red channel are larger than the others, regardless of values size." So every
rule here compares channels with each other (ratios), never with absolute levels,
apart from a floor below which a pixel is too dark to say anything.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

BACKGROUND, RED, BLUE, YELLOW = 0, 1, 2, 3


def as_rgb_image(image: np.ndarray) -> np.ndarray:
    """`image` as an array, checked to be an RGB uint8 image (H, W, 3)."""
    arr = np.asarray(image)
    if arr.ndim != 3 or arr.shape[2] != 3 or arr.dtype != np.uint8:
        raise ValueError(f"expected an RGB uint8 image of shape (H, W, 3), got {arr.dtype} {arr.shape}")
    return arr


REGION_LABELS: dict[str, int] = {"red": RED, "blue": BLUE, "yellow": YELLOW}


@dataclass(frozen=True)
class ChannelRelation:
    """Thresholds of the channel-relation rules, as ratios between channels.

    - red: R is the largest and both G and B are below `ratio` x R;
    - blue: B is the largest and exceeds both R and G by the factor `dominance`;
    - yellow: R and G are within `ratio` of each other and B is below `ratio` x min(R, G).
    Pixels whose largest channel is below `floor` grey levels are left unlabelled.
    """

    ratio: float = 0.65
    dominance: float = 1.25
    floor: int = 6

    def __post_init__(self) -> None:
        if not (0 < self.ratio < 1):
            raise ValueError(f"ratio must be in (0, 1), got {self.ratio!r}")
        if self.dominance < 1:
            raise ValueError(f"dominance must be >= 1, got {self.dominance!r}")
        if not (0 <= self.floor <= 255):
            raise ValueError(f"floor must be in [0, 255], got {self.floor!r}")

    def classify(self, image_rgb: np.ndarray) -> np.ndarray:
        """(H, W) uint8 label map: 0 none, 1 red, 2 blue, 3 yellow."""
        img = as_rgb_image(image_rgb)
        rgb = img.astype(np.float32)
        r, g, b = rgb[..., 0], rgb[..., 1], rgb[..., 2]
        top = np.maximum(np.maximum(r, g), b)
        lit = top >= self.floor
        q = self.ratio
        red = lit & (r >= top) & (g < q * r) & (b < q * r)
        blue = lit & (b >= top) & (b > self.dominance * np.maximum(r, g))
        low_rg = np.minimum(r, g)
        yellow = lit & (low_rg >= q * np.maximum(r, g)) & (b < q * low_rg)
        labels = np.zeros(img.shape[:2], dtype=np.uint8)
        labels[red] = RED
        labels[blue] = BLUE
        labels[yellow] = YELLOW
        return labels


def region_fractions(labels: np.ndarray) -> dict[str, float]:
    """Share of pixels in each colour region."""
    total = labels.size
    return {name: float(np.count_nonzero(labels == k)) / total for name, k in REGION_LABELS.items()}
