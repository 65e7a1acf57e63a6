"""Odd and broken inputs for the service: the catalogue the fuzz tests and ``a2pm bench soak`` share.

Every function takes real, valid encoded image bytes (or a decoded image) and gives
bytes a client might send: cut short, with flipped bytes, with the wrong magic, with
a header that declares a huge size (PNG, JPEG, WebP, TIFF, GIF, BMP), or re-encoded
in the less common shapes a decoder must survive (multi-frame TIFF / GIF, CMYK JPEG,
16-bit PNG, gray + alpha, palette, EXIF orientations 1-8, thin and tiny images).
The service must answer each with 200 or a documented 4xx, never a 5xx.
"""

from __future__ import annotations

import io
import struct
import zlib

import cv2
import numpy as np

__all__ = ["truncated", "flipped", "wrong_magic", "declare_size", "reencoded", "REENCODINGS",
           "DECLARED_FORMATS", "thin_images", "bad_options", "catalogue", "expected_statuses"]

#: formats whose header :func:`declare_size` rewrites
DECLARED_FORMATS = ("png", "jpeg", "webp", "tiff", "gif", "bmp")


def truncated(blob: bytes, keep: float) -> bytes:
    """The first ``keep`` (0..1) of the bytes (at least one byte)."""
    return blob[:max(1, int(len(blob) * keep))]


def flipped(blob: bytes, positions, xor: int = 0xFF) -> bytes:
    """``blob`` with the bytes at ``positions`` (taken modulo its length) XOR-ed with ``xor``."""
    out = bytearray(blob)
    for p in positions:
        out[p % len(out)] ^= xor or 0xFF
    return bytes(out)


def wrong_magic(blob: bytes, magic: bytes) -> bytes:
    """The first bytes replaced by another format's signature."""
    return magic + blob[len(magic):]


# ---------------------------------------------------------------- declared sizes
def _png_size(blob: bytes, w: int, h: int) -> bytes:
    # IHDR is the first chunk: length (4) type (4) at offset 8, width and height at 16
    ihdr = blob[12:16] + struct.pack(">II", w, h) + blob[24:29]
    return blob[:16] + ihdr[4:] + struct.pack(">I", zlib.crc32(ihdr) & 0xFFFFFFFF) + blob[33:]


def _jpeg_size(blob: bytes, w: int, h: int) -> bytes:
    out = bytearray(blob)
    i = 2
    while i + 9 < len(out):
        if out[i] != 0xFF:
            break
        marker, length = out[i + 1], struct.unpack(">H", out[i + 2:i + 4])[0]
        if marker in (0xC0, 0xC1, 0xC2):  # SOF: precision (1), height (2), width (2)
            out[i + 5:i + 9] = struct.pack(">HH", min(h, 0xFFFF), min(w, 0xFFFF))
            return bytes(out)
        i += 2 + length
    return bytes(out)


def _webp_size(blob: bytes, w: int, h: int) -> bytes:
    out = bytearray(blob)
    if out[12:16] == b"VP8 ":  # lossy: 3-byte frame tag, start code 9d 01 2a, 14-bit sides
        out[26:30] = struct.pack("<HH", min(w, 0x3FFF), min(h, 0x3FFF))
    elif out[12:16] == b"VP8L":  # lossless: signature 0x2f, then 14-bit (w-1), (h-1)
        bits = (min(w, 0x4000) - 1) | ((min(h, 0x4000) - 1) << 14) | (out[24] >> 4 & 0x10) << 24
        out[21:25] = struct.pack("<I", bits)
    return bytes(out)


def _tiff_size(blob: bytes, w: int, h: int) -> bytes:
    out = bytearray(blob)
    order = "<" if out[:2] == b"II" else ">"
    ifd = struct.unpack(order + "I", out[4:8])[0]
    n = struct.unpack(order + "H", out[ifd:ifd + 2])[0]
    for k in range(n):
        e = ifd + 2 + 12 * k
        tag, typ = struct.unpack(order + "HH", out[e:e + 4])
        if tag in (256, 257):  # ImageWidth, ImageLength
            v = w if tag == 256 else h
            if typ == 3:  # SHORT
                out[e + 8:e + 12] = struct.pack(order + "HH", min(v, 0xFFFF), 0)
            else:
                out[e + 2:e + 12] = struct.pack(order + "HII", 4, 1, v)
    return bytes(out)


def _gif_size(blob: bytes, w: int, h: int) -> bytes:
    return blob[:6] + struct.pack("<HH", min(w, 0xFFFF), min(h, 0xFFFF)) + blob[10:]


def _bmp_size(blob: bytes, w: int, h: int) -> bytes:
    return blob[:18] + struct.pack("<ii", w, h) + blob[26:]


_PATCH = {"png": _png_size, "jpeg": _jpeg_size, "webp": _webp_size, "tiff": _tiff_size,
          "gif": _gif_size, "bmp": _bmp_size}


def _pil_bytes(image: np.ndarray, fmt: str, **kw) -> bytes:
    from PIL import Image
    buf = io.BytesIO()
    Image.fromarray(image).save(buf, format=fmt, **kw)
    return buf.getvalue()


def declare_size(image: np.ndarray, fmt: str, width: int, height: int) -> bytes:
    """``image`` encoded as ``fmt`` (one of :data:`DECLARED_FORMATS`), its header then
    rewritten to declare ``width`` x ``height`` (clipped to what the field can hold)."""
    blob = {"png": lambda: _pil_bytes(image, "PNG"), "jpeg": lambda: _pil_bytes(image, "JPEG"),
            "webp": lambda: _pil_bytes(image, "WEBP", quality=80),
            "tiff": lambda: _pil_bytes(image, "TIFF"), "gif": lambda: _pil_bytes(image, "GIF"),
            "bmp": lambda: _pil_bytes(image, "BMP")}[fmt]()
    return _PATCH[fmt](blob, width, height)


# ---------------------------------------------------------------- re-encodings
def _exif_jpeg(rgb: np.ndarray, orientation: int) -> bytes:
    from PIL import Image
    im = Image.fromarray(rgb)
    exif = im.getexif()
    exif[0x0112] = orientation
    buf = io.BytesIO()
    im.save(buf, format="JPEG", exif=exif.tobytes(), quality=90)
    return buf.getvalue()


def _frames(rgb: np.ndarray, fmt: str) -> bytes:
    from PIL import Image
    frames = [Image.fromarray(np.roll(rgb, 8 * k, axis=1)) for k in range(3)]
    if fmt == "GIF":
        frames = [f.convert("P") for f in frames]
    buf = io.BytesIO()
    frames[0].save(buf, format=fmt, save_all=True, append_images=frames[1:])
    return buf.getvalue()


def _cv(ext: str, image: np.ndarray) -> bytes:
    ok, buf = cv2.imencode(ext, image)
    if not ok:
        raise ValueError(f"OpenCV cannot encode {ext}")
    return buf.tobytes()


def _gray(rgb: np.ndarray) -> np.ndarray:
    return cv2.cvtColor(rgb, cv2.COLOR_RGB2GRAY)


REENCODINGS = {
    "png_rgb": lambda rgb: _cv(".png", rgb[..., ::-1]),
    "png_gray": lambda rgb: _cv(".png", _gray(rgb)),
    "png_rgba": lambda rgb: _cv(".png", np.dstack([rgb[..., ::-1], _gray(rgb)])),
    "png_gray_alpha": lambda rgb: _pil_bytes(np.dstack([_gray(rgb), _gray(rgb)]), "PNG"),
    "png_16bit": lambda rgb: _cv(".png", rgb[..., ::-1].astype(np.uint16) * 257),
    "png_16bit_gray": lambda rgb: _cv(".png", _gray(rgb).astype(np.uint16) * 257),
    "png_16bit_rgba": lambda rgb: _cv(".png", np.dstack([rgb[..., ::-1], _gray(rgb)]).astype(np.uint16) * 257),
    "png_palette": lambda rgb: _palette_png(rgb),
    "png_1bit": lambda rgb: _one_bit_png(rgb),
    "jpeg_rgb": lambda rgb: _cv(".jpg", rgb[..., ::-1]),
    "jpeg_gray": lambda rgb: _cv(".jpg", _gray(rgb)),
    "jpeg_cmyk": lambda rgb: _cmyk_jpeg(rgb),
    "jpeg_progressive": lambda rgb: _pil_bytes(rgb, "JPEG", progressive=True),
    "webp_lossy": lambda rgb: _cv(".webp", rgb[..., ::-1]),
    "webp_lossless": lambda rgb: _pil_bytes(rgb, "WEBP", lossless=True),
    "tiff_rgb": lambda rgb: _cv(".tiff", rgb[..., ::-1]),
    "tiff_16bit": lambda rgb: _cv(".tiff", rgb[..., ::-1].astype(np.uint16) * 257),
    "tiff_float": lambda rgb: _cv(".tiff", rgb[..., ::-1].astype(np.float32) / 255.0),
    "tiff_multiframe": lambda rgb: _frames(rgb, "TIFF"),
    "gif_multiframe": lambda rgb: _frames(rgb, "GIF"),
    "bmp": lambda rgb: _cv(".bmp", rgb[..., ::-1]),
    "pnm": lambda rgb: _cv(".ppm", rgb[..., ::-1]),
    "pgm_16bit": lambda rgb: _cv(".pgm", _gray(rgb).astype(np.uint16) * 257),
    **{f"jpeg_exif_{k}": (lambda rgb, k=k: _exif_jpeg(rgb, k)) for k in range(1, 9)},
}


def _palette_png(rgb: np.ndarray) -> bytes:
    from PIL import Image
    buf = io.BytesIO()
    Image.fromarray(rgb).convert("P", palette=Image.Palette.ADAPTIVE).save(buf, format="PNG")
    return buf.getvalue()


def _one_bit_png(rgb: np.ndarray) -> bytes:
    from PIL import Image
    buf = io.BytesIO()
    Image.fromarray(_gray(rgb)).convert("1").save(buf, format="PNG")
    return buf.getvalue()


def _cmyk_jpeg(rgb: np.ndarray) -> bytes:
    from PIL import Image
    buf = io.BytesIO()
    Image.fromarray(rgb).convert("CMYK").save(buf, format="JPEG", quality=90)
    return buf.getvalue()


def reencoded(rgb: np.ndarray, kind: str) -> bytes:
    """``rgb`` (uint8 HxWx3) encoded as :data:`REENCODINGS` ``[kind]``."""
    return REENCODINGS[kind](rgb)


def thin_images(rgb: np.ndarray) -> dict[str, bytes]:
    """Thin, tiny and long images cut from ``rgb`` (resized where it is too small), as PNG:
    each is a valid image the service must match (possibly with no matches)."""
    big = cv2.resize(rgb, (4000, 4000), interpolation=cv2.INTER_LINEAR)
    shapes = {"4000x8": (8, 4000), "8x4000": (4000, 8), "1x640": (640, 1), "640x1": (1, 640),
              "2x2": (2, 2), "1x1": (1, 1), "31x4000": (4000, 31), "4000x31": (31, 4000),
              "4000x3": (3, 4000), "4000x100": (100, 4000)}
    return {name: _cv(".png", big[:h, :w, ::-1].copy()) for name, (h, w) in shapes.items()}


def bad_options() -> dict[str, str]:
    """``options`` texts that must be refused with 422 naming ``options`` or one of its keys."""
    eye = [[1, 0, 0], [0, 1, 0], [0, 0, 1]]
    return {
        "deep_nesting": "[" * 100_000 + "]" * 100_000,
        "deep_object": '{"a":' * 5000 + "1" + "}" * 5000,
        "huge_integer": '{"size": ' + "9" * 5000 + "}",
        "huge_text": '{"area": "' + "x" * 200_000 + '"}',
        "not_json": "{area: dmesa",
        "not_an_object": "[1, 2, 3]",
        "nan_size": '{"size": NaN}',
        "infinite_timeout": '{"timeout_s": Infinity}',
        "unknown_key": '{"colour": "blue"}',
        "bad_area": '{"area": "magic"}',
        "K_not_3x3": '{"K0": [[1, 0], [0, 1]], "K1": ' + str(eye) + "}",
        "K_singular": '{"K0": ' + str(eye) + ', "K1": [[0,0,0],[0,0,0],[0,0,0]]}',
        "K_nan": '{"K0": [[NaN,0,0],[0,1,0],[0,0,1]], "K1": ' + str(eye) + "}",
        "size_zero": '{"size": 0}',
        "size_bool": '{"size": true}',
        "lone_surrogate": '{"area": "\\ud800"}',
        "lone_surrogate_key": '{"\\udfff": 1}',
    }


def expected_statuses(name: str) -> set[int]:
    """The answers a file of :func:`catalogue` may get: valid images (re-encodings, thin ones)
    200, declared-huge ones 413, broken ones 415 (or 200 when the decoder still reads them)."""
    if name.startswith(("reencoded_", "thin_")):
        return {200}
    if name.startswith("declared_"):
        return {413}
    if name.startswith(("truncated_", "flipped_")):
        return {200, 415}
    return {415}


def catalogue(rgb: np.ndarray, seed: int = 0) -> dict[str, bytes]:
    """One of each kind of odd image file, made from ``rgb``: every re-encoding, every
    declared-huge header, a few truncations, flipped bytes and wrong magic numbers."""
    rng = np.random.default_rng(seed)
    small = cv2.resize(rgb, (160, 120), interpolation=cv2.INTER_AREA)
    out = {f"reencoded_{k}": reencoded(small, k) for k in REENCODINGS}
    out.update({f"declared_{fmt}": declare_size(small, fmt, 70_000, 70_000)
                for fmt in DECLARED_FORMATS})
    out.update({f"thin_{k}": v for k, v in thin_images(rgb).items()})
    png, jpg = _cv(".png", small[..., ::-1]), _cv(".jpg", small[..., ::-1])
    for keep in (0.02, 0.5, 0.95):
        out[f"truncated_png_{keep}"] = truncated(png, keep)
        out[f"truncated_jpeg_{keep}"] = truncated(jpg, keep)
    for k in range(3):
        pos = rng.integers(0, len(png), 8).tolist()
        out[f"flipped_png_{k}"] = flipped(png, pos)
        out[f"flipped_jpeg_{k}"] = flipped(jpg, rng.integers(0, len(jpg), 8).tolist())
    out["wrong_magic_png_as_jpeg"] = wrong_magic(png, b"\xff\xd8\xff\xe0")
    out["wrong_magic_jpeg_as_png"] = wrong_magic(jpg, b"\x89PNG\r\n\x1a\n")
    out["wrong_magic_tiff"] = wrong_magic(png, b"II*\x00")
    out["random_bytes"] = rng.integers(0, 256, 4096, dtype=np.uint8).tobytes()
    out["one_byte"] = b"\x00"
    return out
