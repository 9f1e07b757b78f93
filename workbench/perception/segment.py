"""Rope mask from an RGB frame: colour or background-difference thresholding, then morphology.

Imports numpy and cv2 only. The paper segments with SAM, whose weights cannot be downloaded here;
an ordinary coloured rope in front of a plain (neutral) background is separated well by its
colour, and any rope by the difference to a frame of the empty scene.

* ``method="color"``: a pixel is rope if its HSV hue lies in ``hue_range`` (OpenCV hue, 0..180,
  ``lo > hi`` wraps through red) and saturation / value lie in their ranges. The default accepts
  any clearly saturated colour, i.e. "not the grey/white/black background, ring, board or gripper".
  HSV saturation alone calls dark greys coloured (S = chroma / V blows up as V -> 0), so the
  chroma ``max(R, G, B) - min(R, G, B)`` must also reach ``min_chroma``.
* ``method="background"``: a pixel is rope if its largest per-channel difference to the
  background frame (same camera, same pose, no rope) exceeds ``difference_threshold``.

Then an opening (removes speckle noise) and a closing (fills specular highlights and braid
shadows) with elliptic kernels of the given diameters.
"""

from __future__ import annotations

import dataclasses

import cv2
import numpy as np

METHODS = ("color", "background")


@dataclasses.dataclass(frozen=True)
class SegmentConfig:
    """How rope pixels are told from the rest; the defaults suit a coloured rope on a neutral scene."""

    method: str = "color"
    """"color" (HSV thresholds) or "background" (difference to an empty-scene frame)."""
    hue_range: tuple[int, int] = (0, 180)
    """OpenCV hue interval [0, 180]; lo > hi wraps through red (e.g. (170, 10))."""
    saturation_range: tuple[int, int] = (100, 255)
    """HSV saturation interval [0, 255]; the lower bound rejects grey and white."""
    min_chroma: int = 25
    """Least max(R, G, B) - min(R, G, B) [0, 255]; rejects dark greys with noisy hue."""
    value_range: tuple[int, int] = (35, 255)
    """HSV value interval [0, 255]; the lower bound rejects dark pixels whose hue is noise."""
    difference_threshold: int = 40
    """Background method: max per-channel |frame - background| [0, 255] above which a pixel is rope."""
    difference_blur_px: float = 0.0
    """Background method: Gaussian sigma [px] applied to the signed difference before the threshold;
    0 = none. Two frames' sensor noise adds up in a difference (sigma sqrt(2) that of one frame)
    while a rope a few pixels wide loses little of its contrast to a 1 px blur, so a blurred
    difference can take a threshold low enough for a rope barely lighter than the wall."""
    open_px: int = 3
    """Diameter of the opening kernel [px]; 0 or 1 disables it."""
    close_px: int = 5
    """Diameter of the closing kernel [px]; 0 or 1 disables it."""

    def __post_init__(self):
        if self.method not in METHODS:
            raise ValueError(f"segmentation method {self.method!r} is unknown; choose one of {METHODS}")
        for name, (lo, hi), top in (
            ("hue_range", self.hue_range, 180),
            ("saturation_range", self.saturation_range, 255),
            ("value_range", self.value_range, 255),
        ):
            if not (0 <= lo <= top and 0 <= hi <= top):
                raise ValueError(f"{name} = {(lo, hi)} must lie in [0, {top}]")
            if name != "hue_range" and lo > hi:
                raise ValueError(f"{name} = {(lo, hi)} is empty (lower bound above upper bound)")
        if not 0 <= self.min_chroma <= 255:
            raise ValueError(f"min_chroma = {self.min_chroma} must lie in [0, 255]")
        if not 0 < self.difference_threshold < 255:
            raise ValueError(f"difference_threshold = {self.difference_threshold} must lie in (0, 255)")
        if not 0.0 <= self.difference_blur_px <= 10.0:
            raise ValueError(f"difference_blur_px = {self.difference_blur_px} must lie in [0, 10] px")
        if self.open_px < 0 or self.close_px < 0:
            raise ValueError("open_px and close_px are kernel diameters [px] and must be >= 0")


def _morph(mask: np.ndarray, op: int, diameter: int) -> np.ndarray:
    if diameter <= 1:
        return mask
    kernel = cv2.getStructuringElement(cv2.MORPH_ELLIPSE, (diameter, diameter))
    return cv2.morphologyEx(mask, op, kernel)


def color_mask(image_bgr: np.ndarray, config: SegmentConfig) -> np.ndarray:
    """Raw HSV threshold mask (uint8 0/255) before morphology."""
    hsv = cv2.cvtColor(image_bgr, cv2.COLOR_BGR2HSV)
    (h0, h1), (s0, s1), (v0, v1) = config.hue_range, config.saturation_range, config.value_range
    if h0 <= h1:
        mask = cv2.inRange(hsv, (h0, s0, v0), (h1, s1, v1))
    else:
        mask = cv2.inRange(hsv, (h0, s0, v0), (180, s1, v1)) | cv2.inRange(hsv, (0, s0, v0), (h1, s1, v1))
    if config.min_chroma > 0:
        chroma = hsv[..., 1].astype(np.uint16) * hsv[..., 2]  # S V / 255 = max - min
        mask[chroma < 255 * config.min_chroma] = 0
    return mask


def difference_mask(image_bgr: np.ndarray, background_bgr: np.ndarray, config: SegmentConfig) -> np.ndarray:
    """Raw background-difference mask (uint8 0/255) before morphology."""
    if background_bgr is None:
        raise ValueError(
            "segmentation method 'background' needs a background frame of the empty scene "
            "(same camera pose); pass background_bgr or use method 'color'"
        )
    if background_bgr.shape != image_bgr.shape:
        raise ValueError(
            f"background frame is {background_bgr.shape[1]} x {background_bgr.shape[0]} px but the image is "
            f"{image_bgr.shape[1]} x {image_bgr.shape[0]} px; use a background taken with the same camera"
        )
    if config.difference_blur_px > 0.0:
        signed = cv2.GaussianBlur(
            image_bgr.astype(np.float32) - background_bgr.astype(np.float32), (0, 0), config.difference_blur_px
        )
        diff = np.abs(signed).max(axis=2)
        return ((diff > config.difference_threshold) * 255).astype(np.uint8)
    b, g, r = cv2.split(cv2.absdiff(image_bgr, background_bgr))
    diff = cv2.max(cv2.max(b, g), r)
    return cv2.threshold(diff, config.difference_threshold, 255, cv2.THRESH_BINARY)[1]


def segment_rope(
    image_bgr: np.ndarray, config: SegmentConfig = SegmentConfig(), background_bgr: np.ndarray | None = None
) -> np.ndarray:
    """Rope mask (H, W) uint8, 255 = rope, of a BGR uint8 frame (H, W, 3)."""
    image = np.asarray(image_bgr)
    if image.ndim != 3 or image.shape[2] != 3 or image.dtype != np.uint8:
        raise ValueError(f"expected a BGR uint8 image of shape (H, W, 3), got {image.dtype} {image.shape}")
    if config.method == "color":
        mask = color_mask(image, config)
    else:
        mask = difference_mask(image, background_bgr, config)
    mask = _morph(mask, cv2.MORPH_OPEN, config.open_px)
    return _morph(mask, cv2.MORPH_CLOSE, config.close_px)
