"""What ``match`` and ``upload`` accept as an image, turned into bytes to send.

A path (``str`` or ``os.PathLike``) is read as it is; ``bytes`` are sent as they are
(an encoded file); a numpy array (uint8 HxW gray, HxWx3 RGB, HxWx4 RGBA; other
dtypes are clipped to 0..255) is encoded as PNG with the standard library.
"""

from __future__ import annotations

import os
import struct
import zlib
from pathlib import Path

import numpy as np

__all__ = ["to_bytes", "png_bytes"]


def png_bytes(image: np.ndarray) -> bytes:
    """Lossless PNG of an image array (8-bit gray, RGB or RGBA)."""
    a = np.asarray(image)
    if a.ndim == 3 and a.shape[2] == 1:
        a = a[..., 0]
    if a.ndim not in (2, 3) or (a.ndim == 3 and a.shape[2] not in (3, 4)) or a.size == 0:
        raise ValueError(f"an image array must be HxW, HxWx3 or HxWx4, got shape {a.shape}")
    if a.dtype != np.uint8:
        a = np.clip(np.rint(a * 255.0 if a.dtype.kind == "f" and a.max() <= 1.0 else a), 0, 255)
        a = a.astype(np.uint8)
    h, w = a.shape[:2]
    colour = {2: 0, 3: 2, 4: 6}[a.ndim if a.ndim == 2 else a.shape[2] if a.shape[2] == 4 else 3]
    rows = np.ascontiguousarray(a).reshape(h, -1)
    raw = np.concatenate([np.zeros((h, 1), np.uint8), rows], axis=1).tobytes()

    def chunk(tag: bytes, data: bytes) -> bytes:
        return struct.pack(">I", len(data)) + tag + data + struct.pack(">I", zlib.crc32(tag + data))
    return (b"\x89PNG\r\n\x1a\n" + chunk(b"IHDR", struct.pack(">IIBBBBB", w, h, 8, colour, 0, 0, 0))
            + chunk(b"IDAT", zlib.compress(raw, 1)) + chunk(b"IEND", b""))


def to_bytes(image) -> tuple[str, bytes]:
    """(file name, encoded bytes) of a path, bytes or array."""
    if isinstance(image, (bytes, bytearray, memoryview)):
        return "image", bytes(image)
    if isinstance(image, np.ndarray):
        return "image.png", png_bytes(image)
    if isinstance(image, (str, os.PathLike)):
        path = Path(image)
        return path.name, path.read_bytes()
    raise TypeError(f"an image must be a path, bytes, a numpy array or an ImageRef, "
                    f"got {type(image).__name__}")
