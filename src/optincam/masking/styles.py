"""What the hidden pixels show: the clean background, or the frame blurred, pixelated or
filled (issue 25, item 4).

Every style is applied to *every* pixel that is not revealed, not only to the boxes of the
people the detector found, so a person the detector missed is hidden as well (privacy
fails closed). ``blur`` and ``pixelate`` keep the scene's layout and lighting, at the cost
of showing a coarse image of everyone hidden: their strength is set, in fractions of the
image width, so that a person's head (about 1-3 % of the width in the paper's and PETS'
views) spans less than one blur kernel or one block.
"""

from __future__ import annotations

from dataclasses import dataclass

import cv2
import numpy as np

__all__ = ["DEFAULT_STYLE", "STYLES", "MaskStyle", "hidden_image"]

#: The styles :func:`hidden_image` knows.
STYLES = ("background", "blur", "pixelate", "fill")


@dataclass(frozen=True)
class MaskStyle:
    """How hidden pixels look.

    Attributes:
        style: One of :data:`STYLES` (default ``background``, the paper's).
        blur_frac: ``blur``: Gaussian sigma as a fraction of the image width (default
            0.02: 19 px at 960 px, the width of a head 5 m from the simulator's camera;
            the kernel spans six sigma, so a face is averaged with its surroundings).
        block_frac: ``pixelate``: block side as a fraction of the image width (default
            0.04: 38 px at 960 px, twice a head's width there).
        fill_bgr: ``fill``: the colour (default mid grey).
    """

    style: str = "background"
    blur_frac: float = 0.02
    block_frac: float = 0.04
    fill_bgr: tuple[int, int, int] = (128, 128, 128)

    def __post_init__(self) -> None:
        if self.style not in STYLES:
            raise ValueError(f"style {self.style!r}: expected one of {', '.join(STYLES)}")
        if not (self.blur_frac > 0 and self.block_frac > 0):
            raise ValueError("blur_frac and block_frac must be > 0")
        if len(self.fill_bgr) != 3 or not all(0 <= int(c) <= 255 for c in self.fill_bgr):
            raise ValueError(f"fill_bgr {self.fill_bgr}: expected three values in 0..255")

    @property
    def uses_background(self) -> bool:
        """True where the hidden pixels come from a background image."""
        return self.style == "background"


#: The paper's style: the clean background.
DEFAULT_STYLE = MaskStyle()


def hidden_image(frame_bgr: np.ndarray, background_bgr: np.ndarray | None,
                 style: MaskStyle) -> np.ndarray:
    """(H, W, 3) uint8: what the hidden pixels of this frame show.

    Args:
        frame_bgr: (H, W, 3) the frame.
        background_bgr: (H, W, 3) the background (needed by ``background`` only).
        style: The style.
    """
    H, W = frame_bgr.shape[:2]
    if style.style == "background":
        if background_bgr is None:
            raise ValueError("the background style needs a background image")
        return background_bgr
    if style.style == "fill":
        return np.broadcast_to(np.asarray(style.fill_bgr, np.uint8), frame_bgr.shape).copy()
    if style.style == "blur":
        # blur a quarter-size image (the same sigma in frame pixels), then upsample: the
        # result is as smooth and about 16 times cheaper than blurring at full size
        f = 4
        small = cv2.resize(frame_bgr, (max(W // f, 1), max(H // f, 1)),
                           interpolation=cv2.INTER_AREA)
        sigma = max(style.blur_frac * W / f, 0.5)
        small = cv2.GaussianBlur(small, (0, 0), sigma, borderType=cv2.BORDER_REPLICATE)
        return cv2.resize(small, (W, H), interpolation=cv2.INTER_LINEAR)
    b = max(int(round(style.block_frac * W)), 2)
    small = cv2.resize(frame_bgr, (max(-(-W // b), 1), max(-(-H // b), 1)),
                       interpolation=cv2.INTER_AREA)
    return cv2.resize(small, (W, H), interpolation=cv2.INTER_NEAREST)
