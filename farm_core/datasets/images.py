"""The image preprocessing that training data and deployment share: a centre zoom of the wrist frame and
the area resize to the policy's square size.

The dataset builder and the observation adapters of evaluation and deployment call these same functions,
so that a policy sees at deployment exactly the pixels it was trained on.
"""

from __future__ import annotations

import cv2
import numpy as np
import numpy.typing as npt

from farm_core.errors import ConfigurationError

ImageU8 = npt.NDArray[np.uint8]

#: the largest centre zoom of the wrist frame (beyond it the fingers leave the view)
MAX_CAMERA_ZOOM = 4.0


def check_camera_zoom(zoom: float) -> float:
    """``zoom`` as a float in [1, MAX_CAMERA_ZOOM]; ConfigurationError otherwise."""
    z = float(zoom)
    if not 1.0 <= z <= MAX_CAMERA_ZOOM:
        raise ConfigurationError(f"camera_zoom must be in [1, {MAX_CAMERA_ZOOM:g}], got {zoom}")
    return z


def zoom_centre(image: ImageU8, zoom: float) -> ImageU8:
    """The central ``1/zoom`` of an HxWxC image's width and height (the same aspect ratio; a view, no copy).

    ``zoom`` 1 returns the image itself. The crop is ``round(W / zoom)`` x ``round(H / zoom)`` pixels, centred
    with the builder's rounding, so a frame of a given size always gives the same pixels.
    """
    if zoom == 1.0:
        return image
    h, w = image.shape[:2]
    ch, cw = max(1, round(h / zoom)), max(1, round(w / zoom))
    top, left = (h - ch) // 2, (w - cw) // 2
    return image[top : top + ch, left : left + cw]


def resize_area(image: ImageU8, size: int) -> ImageU8:
    """HxWx3 -> size x size x 3 with ``INTER_AREA`` (unchanged when already that size)."""
    if image.shape[0] == size and image.shape[1] == size:
        return image
    return np.asarray(cv2.resize(image, (size, size), interpolation=cv2.INTER_AREA), dtype=np.uint8)


def wrist_image(frame: ImageU8, size: int, zoom: float = 1.0) -> ImageU8:
    """The policy's wrist image of a camera frame: its centre zoomed by ``zoom``, area-resized to ``size``."""
    return resize_area(np.ascontiguousarray(zoom_centre(frame, zoom)), size)
