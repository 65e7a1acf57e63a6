"""Reading images and the resize protocol.

Images travel through the library as numpy arrays: ``uint8``, ``H x W`` (gray)
or ``H x W x 3`` (RGB).  Coordinates are pixels, x right, y down.
"""

from __future__ import annotations

from pathlib import Path

import cv2
import numpy as np

from .errors import InputError

__all__ = ["read_image", "decode_image", "longer_side_scale", "to_gray", "to_rgb", "resize_longer", "check_image"]


def check_image(image: np.ndarray, field: str = "image") -> np.ndarray:
    """Validate an image array and return it as uint8 gray or RGB."""
    if not isinstance(image, np.ndarray):
        raise InputError(f"{field} must be a numpy array, got {type(image).__name__}", field=field)
    if image.ndim == 3 and image.shape[2] == 1:
        image = image[..., 0]
    if image.ndim == 3 and image.shape[2] == 4:
        image = image[..., :3]
    if image.ndim not in (2, 3) or (image.ndim == 3 and image.shape[2] != 3):
        raise InputError(f"{field} must be HxW or HxWx3, got shape {image.shape}", field=field)
    if image.shape[0] < 1 or image.shape[1] < 1:
        raise InputError(f"{field} is empty (shape {image.shape})", field=field)
    if image.dtype != np.uint8:
        if image.dtype == np.uint16:
            image = (image / 257.0).round().astype(np.uint8)
        elif np.issubdtype(image.dtype, np.floating) and image.size and image.max() <= 1.0:
            image = np.clip(image * 255.0 + 0.5, 0, 255).astype(np.uint8)
        else:
            image = np.clip(image, 0, 255).astype(np.uint8)
    return np.ascontiguousarray(image)


def read_image(path: str | Path, field: str = "image") -> np.ndarray:
    """Read an image file as uint8 RGB (colour) or gray, EXIF orientation applied."""
    path = Path(path)
    if not path.is_file():
        raise InputError(f"{field}: no such file: {path}", field=field)
    return decode_image(np.fromfile(str(path), dtype=np.uint8), field=field, name=str(path))


def decode_image(data: bytes | np.ndarray, field: str = "image", name: str = "") -> np.ndarray:
    """Decode encoded image bytes (JPEG, PNG, WebP, TIFF, PNM, ...).

    Gray stays gray, colour becomes RGB, 16-bit is scaled to 8-bit, and the EXIF
    orientation is applied (OpenCV does so for 8-bit colour and gray decodes).
    """
    buf = np.frombuffer(data, dtype=np.uint8) if isinstance(data, (bytes, bytearray)) else data
    what = f" {name}" if name else ""
    if buf.size == 0:
        raise InputError(f"{field}: the image{what} is empty (0 bytes)", field=field)
    probe = cv2.imdecode(buf, cv2.IMREAD_UNCHANGED)
    if probe is None or probe.size == 0:
        raise InputError(f"{field}: cannot decode the image{what}; "
                         "allowed: JPEG, PNG, WebP, TIFF, BMP, PNM", field=field)
    if probe.dtype != np.uint8:
        image = probe if probe.ndim == 2 else cv2.cvtColor(probe[..., :3], cv2.COLOR_BGR2RGB)
    elif probe.ndim == 2:
        image = cv2.imdecode(buf, cv2.IMREAD_GRAYSCALE)
    else:
        image = cv2.cvtColor(cv2.imdecode(buf, cv2.IMREAD_COLOR), cv2.COLOR_BGR2RGB)
    return check_image(image, field)


def to_gray(image: np.ndarray) -> np.ndarray:
    return image if image.ndim == 2 else cv2.cvtColor(image, cv2.COLOR_RGB2GRAY)


def to_rgb(image: np.ndarray) -> np.ndarray:
    return image if image.ndim == 3 else cv2.cvtColor(image, cv2.COLOR_GRAY2RGB)


def resize_longer(image: np.ndarray, size: int | None) -> tuple[np.ndarray, np.ndarray]:
    """Resize so that the longer side is ``size`` pixels.

    Returns the resized image and the per-axis scale ``(sx, sy)`` that maps pixel
    coordinates of the original to the resized image.  ``size`` None or equal to
    the longer side leaves the image as it is.
    """
    h, w = image.shape[:2]
    if size is None or size == max(h, w):
        return image, np.array([1.0, 1.0])
    scale = longer_side_scale(image.shape, size)
    nw, nh = int(round(w * scale[0])), int(round(h * scale[1]))
    interp = cv2.INTER_AREA if size < max(h, w) else cv2.INTER_LINEAR
    return cv2.resize(image, (nw, nh), interpolation=interp), scale


def longer_side_scale(shape, size: int) -> np.ndarray:
    """The per-axis scale ``(sx, sy)`` that brings an image of ``shape`` to longer side ``size``."""
    if size <= 0:
        raise InputError(f"size must be positive, got {size}", field="size")
    h, w = shape[:2]
    s = size / max(h, w)
    return np.array([max(1, int(round(w * s))) / w, max(1, int(round(h * s))) / h])
