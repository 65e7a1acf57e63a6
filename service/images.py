"""Decoding uploaded images under the service's limits, and the store of uploaded images.

An image arrives as encoded bytes (JPEG, PNG, WebP, TIFF, BMP, PNM: whatever
:func:`a2pm.image_io.decode_image` reads; gray stays gray, colour becomes RGB,
EXIF orientation applied).  Its width and height are read from the header first
(Pillow, which parses headers without decoding pixels), so a decompression bomb
is refused (413) before any pixel is decoded; the decoded size is checked again.

Uploaded images are kept decoded, in memory, least recently used first out, up to
``image_store_bytes``; their id is the content hash of the decoded pixels
(:func:`a2pm.cache.content_key`), so the same picture uploaded twice has one id.
With ``A2PM_REDIS_URL`` (:class:`SharedImageStore`) they are also put in Redis, in the
cache's self-checking blob format with the cache's TTL, so that an image uploaded
through one process or node is matched by id on any other; a Redis that fails is
counted and skipped (the local copy still answers).
"""

from __future__ import annotations

import io
import threading
from collections import OrderedDict

import numpy as np

from a2pm.cache import CorruptEntry, RedisStore, content_key, decode_value, encode_value
from a2pm.errors import InputError
from a2pm.image_io import decode_image

from .errors import InvalidInput, PayloadTooLarge, UnsupportedMedia

__all__ = ["decode_upload", "header_size", "image_id", "ImageStore", "SharedImageStore",
           "image_store"]

ALLOWED = "JPEG, PNG, WebP, TIFF, BMP, PNM"


def header_size(data: bytes) -> tuple[int, int] | None:
    """(width, height) from the file header without decoding the pixels; None if unknown."""
    try:
        from PIL import Image
    except ImportError:  # Pillow is optional: the decoded size is checked anyway
        return None
    try:
        # the pixel limit is ours (below); Pillow's own bomb check must not raise first
        Image.MAX_IMAGE_PIXELS = None
        with Image.open(io.BytesIO(data)) as im:
            return int(im.width), int(im.height)
    except Exception:  # noqa: BLE001 - not a format Pillow knows: OpenCV decides
        return None


def decode_upload(data: bytes, field: str, max_pixels: int) -> np.ndarray:
    """Decode one uploaded file: uint8 HxW (gray) or HxWx3 (RGB).

    Raises 400 for empty bytes, 415 for bytes no decoder reads, 413 past ``max_pixels``.
    """
    if not data:
        raise InvalidInput(f"{field}: the file is empty (0 bytes)", field=field)
    size = header_size(data)
    if size is not None and size[0] * size[1] > max_pixels:
        raise PayloadTooLarge(f"{field}: {size[0]}x{size[1]} = {size[0] * size[1]} pixels is more "
                              f"than the limit of {max_pixels} pixels", field=field)
    try:
        image = decode_image(data, field=field)
    except InputError as exc:
        raise UnsupportedMedia(f"{field}: cannot decode the file as an image; allowed: {ALLOWED}",
                               field=field) from exc
    h, w = image.shape[:2]
    if h * w > max_pixels:
        raise PayloadTooLarge(f"{field}: {w}x{h} = {w * h} pixels is more than the limit of "
                              f"{max_pixels} pixels", field=field)
    return image


def image_id(image: np.ndarray) -> str:
    """The content id of decoded pixels (64 hex digits)."""
    return content_key(image, "service.image", None, "1")


class ImageStore:
    """Decoded uploaded images by id: an LRU bounded by bytes (thread-safe)."""

    def __init__(self, max_bytes: int):
        self.max_bytes = max_bytes
        self._items: OrderedDict[str, np.ndarray] = OrderedDict()
        self._bytes = 0
        self._lock = threading.Lock()

    def put(self, image: np.ndarray) -> str:
        key = image_id(image)
        with self._lock:
            if key in self._items:
                self._items.move_to_end(key)
                return key
            if image.nbytes > self.max_bytes:
                return key  # too large to keep: the id is still returned, a match must send it
            image.setflags(write=False)
            self._items[key] = image
            self._bytes += image.nbytes
            while self._bytes > self.max_bytes:
                _, old = self._items.popitem(last=False)
                self._bytes -= old.nbytes
        return key

    def get(self, key: str) -> np.ndarray | None:
        with self._lock:
            image = self._items.get(key)
            if image is not None:
                self._items.move_to_end(key)
            return image

    def __len__(self) -> int:
        return len(self._items)

    @property
    def nbytes(self) -> int:
        return self._bytes


class SharedImageStore(ImageStore):
    """The local LRU in front of Redis (``a2pm:image:<id>``); ``on_error()`` per failure."""

    def __init__(self, max_bytes: int, redis_url: str, ttl_s: float, timeout_s: float,
                 on_error=None):
        super().__init__(max_bytes)
        self.redis = RedisStore(redis_url, prefix="a2pm:image:", ttl_s=ttl_s, timeout_s=timeout_s,
                                on_error=on_error)

    def put(self, image: np.ndarray) -> str:
        key = super().put(image)
        if image.nbytes <= self.max_bytes:  # the local bound holds for Redis too
            self.redis.set(key, encode_value(image))
        return key

    def get(self, key: str) -> np.ndarray | None:
        image = super().get(key)
        if image is not None:
            return image
        blob = self.redis.get(key)
        if blob is None:
            return None
        try:
            image = decode_value(blob, trusted_modules=())
        except CorruptEntry:
            self.redis.delete(key)
            return None
        if not isinstance(image, np.ndarray) or image_id(image) != key:
            self.redis.delete(key)  # not what this id names: never answer it
            return None
        super().put(image.copy())
        return image


def image_store(settings, on_error=None) -> ImageStore:
    """The store the settings ask for: shared through Redis when ``redis_url`` is set."""
    if settings.redis_url:
        return SharedImageStore(settings.image_store_bytes, settings.redis_url,
                                settings.redis_ttl_s, settings.redis_timeout_s, on_error)
    return ImageStore(settings.image_store_bytes)
