"""Image preprocessing of the paper (§3.1, §3.2, Fig. 2(e)-(i)): methods A and B.

- **Method A**: crop and scale the 640x480 endoscope image to 224x115, divide by 255
  (3 channels).
- **Method B**: colour regions by channel relation, 3x3 dilation and erosion twice,
  OpenCV edge detection, 224x115 boundary image: boundary pixels 1, the rest 0
  (1 channel).

Method B here crops and scales *first* and finds regions and boundaries at 224x115:
a one-pixel boundary drawn at 640x480 falls apart into dots when shrunk by 0.35,
while labelling at the final size keeps every boundary a closed one-pixel curve (as
the paper's Fig. 4(c) shows them). It also makes method B of a frame rendered
directly at 224x115 identical to method B of the 640x480 frame, up to resampling.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import cv2
import numpy as np

from .colour import BLUE, RED, YELLOW, ChannelRelation, as_rgb_image

CNN_INPUT_SIZE: tuple[int, int] = (224, 115)  # (width, height), paper §3.1 (4)
FULL_SIZE: tuple[int, int] = (640, 480)
# Full width and the centred 329 rows: the CNN input's aspect (224/115) at scale 0.35.
DEFAULT_CROP: tuple[int, int] = (640, 329)


@dataclass(frozen=True)
class CropScale:
    """The centred crop of a full frame and its scaling to the CNN input size.

    Takes a full frame of exactly `full_px` (the endoscope's 640x480) or a frame that is
    already the CNN view (`output_px`); any other size is refused rather than cropped
    silently somewhere else (resize it to `full_px` on purpose first)."""

    crop_px: tuple[int, int] = DEFAULT_CROP
    output_px: tuple[int, int] = CNN_INPUT_SIZE
    full_px: tuple[int, int] = FULL_SIZE

    def __call__(self, image_rgb: np.ndarray) -> np.ndarray:
        img = as_rgb_image(image_rgb)
        ow, oh = self.output_px
        if img.shape[1] == ow and img.shape[0] == oh:
            return img  # already the CNN view
        cw, ch = self.crop_px
        h, w = img.shape[:2]
        if (w, h) != tuple(self.full_px):
            raise ValueError(
                f"image of {w}x{h}: expected a full {self.full_px[0]}x{self.full_px[1]} endoscope frame or the "
                f"{ow}x{oh} CNN view; resize other frames to {self.full_px[0]}x{self.full_px[1]} first "
                f"(BendingPerception.predict(..., resize=True) does)"
            )
        y0, x0 = (h - ch) // 2, (w - cw) // 2
        return cv2.resize(img[y0 : y0 + ch, x0 : x0 + cw], (ow, oh), interpolation=cv2.INTER_AREA)


@dataclass(frozen=True)
class MethodA:
    """Paper method A: the cropped, scaled image divided by 255; (3, 115, 224) float32.

    Each method owns its rule in two steps, so that datasets can be preprocessed once
    and stored compactly: `compact` (a frame -> the uint8 array the method keeps) and
    `to_input` (a batch of those -> the CNN's float32 input, (N, C, H, W)).
    """

    crop: CropScale = field(default_factory=CropScale)
    name: str = field(default="A", init=False)
    channels: int = field(default=3, init=False)
    normalisation: str = field(default="x / 255, RGB", init=False)

    def compact(self, image_rgb: np.ndarray) -> np.ndarray:
        """The cropped, scaled frame (115, 224, 3) uint8."""
        return self.crop(image_rgb)

    def to_input(self, batch: np.ndarray) -> np.ndarray:
        """(N, 115, 224, 3) uint8 -> (N, 3, 115, 224) float32 in [0, 1]."""
        return np.ascontiguousarray(np.asarray(batch).transpose(0, 3, 1, 2), dtype=np.float32) / np.float32(255.0)

    def __call__(self, image_rgb: np.ndarray) -> np.ndarray:
        return self.to_input(self.compact(image_rgb)[None])[0]


@dataclass(frozen=True)
class MethodB:
    """Paper method B: the boundary image of the colour regions; (1, 115, 224) float32 in {0, 1}.

    `adaptive=True` (past the paper, for every light): before the channel relations are
    read, the cropped frame is smoothed (a 5x5 Gaussian, against sensor noise and JPEG
    blocks, which make ratios of small values meaningless in the dark), and pixels darker
    than a fifth of the frame's 99th-percentile brightest channel are left unlabelled (the
    floor follows the frame's brightness instead of staying at 6 grey levels)."""

    crop: CropScale = field(default_factory=CropScale)
    relation: ChannelRelation = field(default_factory=ChannelRelation)
    morphology_iterations: int = 2  # paper: 3x3 dilation and erosion, twice
    adaptive: bool = False
    name: str = field(default="B", init=False)
    channels: int = field(default=1, init=False)
    normalisation: str = field(default="boundary pixels 1, others 0", init=False)

    def regions(self, image_rgb: np.ndarray) -> np.ndarray:
        """Label map (115, 224) uint8 of the cropped image after denoising each colour region."""
        img = self.crop(image_rgb)
        if self.adaptive:
            img = cv2.GaussianBlur(img, (5, 5), 0)
            # The ratio rules do not change with scale, so no gain is applied (it would clip the
            # brightest pixels and change their ratios); only the floor follows the frame.
            top = float(np.percentile(img.max(axis=2), 99))
            floor = int(min(255, max(1, round(0.2 * top))))
            labels = ChannelRelation(self.relation.ratio, self.relation.dominance, floor).classify(img)
        else:
            labels = self.relation.classify(img)
        kernel = np.ones((3, 3), np.uint8)
        clean = np.zeros_like(labels)
        for region in (RED, BLUE, YELLOW):
            mask = (labels == region).astype(np.uint8)
            mask = cv2.dilate(mask, kernel, iterations=self.morphology_iterations)
            mask = cv2.erode(mask, kernel, iterations=self.morphology_iterations)
            clean[mask.astype(bool)] = region
        return clean

    def boundary(self, image_rgb: np.ndarray) -> np.ndarray:
        """Boundary image (115, 224) uint8: 1 on the edges between regions, 0 elsewhere."""
        labels = self.regions(image_rgb)
        # Distinct grey levels per region make every change of region a strong edge; a
        # 3x3 blur gives Canny's non-maximum suppression a single ridge across each
        # one-pixel step, which keeps the boundaries closed (without it small rings break).
        levels = cv2.GaussianBlur(labels * np.uint8(80), (3, 3), 0)
        edges = cv2.Canny(levels, 40, 80, L2gradient=True)
        return (edges > 0).astype(np.uint8)

    def compact(self, image_rgb: np.ndarray) -> np.ndarray:
        """The boundary image (115, 224) uint8 in {0, 1}."""
        return self.boundary(image_rgb)

    def to_input(self, batch: np.ndarray) -> np.ndarray:
        """(N, 115, 224) uint8 in {0, 1} -> (N, 1, 115, 224) float32."""
        return np.asarray(batch, dtype=np.float32)[:, None]

    def __call__(self, image_rgb: np.ndarray) -> np.ndarray:
        return self.to_input(self.compact(image_rgb)[None])[0]


Method = MethodA | MethodB


def preprocessor(method: str, crop: CropScale | None = None, adaptive: bool = False) -> Method:
    """The preprocessing of method "A" or "B", with the paper's crop unless `crop` is given
    (`adaptive`: method B's colour step that follows the frame's brightness)."""
    crop = crop or CropScale()
    if adaptive and method != "B":
        raise ValueError(f"adaptive colour regions are a method-B step, got method {method!r}")
    if method == "A":
        return MethodA(crop=crop)
    if method == "B":
        return MethodB(crop=crop, adaptive=adaptive)
    raise ValueError(f"method must be 'A' or 'B', got {method!r}")
