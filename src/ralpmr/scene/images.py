"""Image encoding for scenes and figures: PNG bytes, and the type and size of PNG/JPEG bytes (no files).

Images are RGB ``uint8`` arrays everywhere in ralpmr; the BGR order OpenCV wants stays in here.
"""

from __future__ import annotations

import struct
from concurrent.futures import Executor

import numpy as np

__all__ = [
    "as_rgb_image",
    "encode_png",
    "encode_texture",
    "image_mime",
    "image_size_of",
]

_PNG_MAGIC = b"\x89PNG\r\n\x1a\n"
_JPEG_MAGIC = b"\xff\xd8\xff"


def as_rgb_image(img) -> np.ndarray:
    """*img* as a contiguous ``(H, W, 3)`` uint8 RGB array (grayscale is repeated, alpha dropped)."""
    a = np.asarray(img)
    if a.ndim == 2:
        a = np.repeat(a[:, :, None], 3, axis=2)
    if a.ndim != 3 or a.shape[2] not in (3, 4) or a.shape[0] < 2 or a.shape[1] < 2:
        raise ValueError(f"image must be (H, W, 3) RGB, got shape {a.shape}")
    a = a[:, :, :3]
    if a.dtype != np.uint8:
        a = np.clip(a, 0, 255).astype(np.uint8)
    return np.ascontiguousarray(a)


def _png_chunk(kind: bytes, data) -> bytes:
    import zlib

    return struct.pack(">I", len(data)) + kind + bytes(data) + struct.pack(">I", zlib.crc32(data, zlib.crc32(kind)))


def encode_png(rgb, compression: int = 1, pool: Executor | None = None) -> bytes:
    """PNG bytes of an RGB image: "Up" filter, ISA-L deflate at level *compression* 0-3 (``docs/scene.md``).

    With a *pool*, the top half of the rows is deflated there while this thread deflates the bottom half.
    """
    from isal import isal_zlib

    a = as_rgb_image(rgb)
    h, w, _ = a.shape
    flat = a.reshape(h, w * 3)
    rows = np.empty((h, w * 3 + 1), np.uint8)
    rows[:, 0] = 2  # the "Up" filter; the row above the first is zeros
    rows[0, 1:] = flat[0]
    np.subtract(flat[1:], flat[:-1], out=rows[1:, 1:])  # uint8 arithmetic wraps mod 256, as PNG's does
    header = struct.pack(">IIBBBBB", w, h, 8, 2, 0, 0, 0)  # 8-bit RGB, deflate, adaptive filters, no interlace
    if pool is None or h < 64:
        idat = isal_zlib.compress(rows, int(compression))
    else:
        top = pool.submit(_raw_deflate, rows[: h // 2], int(compression), False)
        bottom = _raw_deflate(rows[h // 2 :], int(compression), True)
        adler = struct.pack(">I", isal_zlib.adler32(rows))
        idat = b"\x78\x01" + top.result() + bottom + adler  # zlib header: deflate, 32 kB window, fastest
    return _PNG_MAGIC + _png_chunk(b"IHDR", header) + _png_chunk(b"IDAT", idat) + _png_chunk(b"IEND", b"")


def _raw_deflate(data: np.ndarray, level: int, last: bool) -> bytes:
    from isal import isal_zlib

    c = isal_zlib.compressobj(level, isal_zlib.DEFLATED, -15)
    return c.compress(data) + c.flush(isal_zlib.Z_FINISH if last else isal_zlib.Z_SYNC_FLUSH)


def image_mime(data: bytes) -> str:
    """``"image/png"`` or ``"image/jpeg"`` from the bytes' magic number (ValueError otherwise)."""
    if data[:8] == _PNG_MAGIC:
        return "image/png"
    if data[:3] == _JPEG_MAGIC:
        return "image/jpeg"
    raise ValueError("texture bytes are neither PNG nor JPEG")


def image_size_of(image) -> tuple[int, int] | None:
    """``(height, width)`` of an image array or of PNG/JPEG bytes (None if unreadable)."""
    if not isinstance(image, (bytes, bytearray, memoryview)):
        shape = np.asarray(image).shape
        return int(shape[0]), int(shape[1])
    data = bytes(image)
    if data[:8] == _PNG_MAGIC and len(data) >= 24:
        w, h = struct.unpack(">II", data[16:24])
        return int(h), int(w)
    if data[:3] != _JPEG_MAGIC:
        return None
    i = 2  # walk the JPEG segments to the start of frame
    while i + 9 < len(data) and data[i] == 0xFF:
        marker = data[i + 1]
        if marker in (0xD8, 0x01) or 0xD0 <= marker <= 0xD7:
            i += 2
            continue
        (length,) = struct.unpack(">H", data[i + 2 : i + 4])
        if 0xC0 <= marker <= 0xCF and marker not in (0xC4, 0xC8, 0xCC):  # start of frame
            h, w = struct.unpack(">HH", data[i + 5 : i + 9])
            return int(h), int(w)
        i += 2 + length
    return None


def encode_texture(image) -> tuple[bytes, str]:
    """Image bytes and MIME type for a texture: encoded bytes pass through untouched, an array becomes PNG."""
    if isinstance(image, (bytes, bytearray, memoryview)):
        data = bytes(image)
        return data, image_mime(data)
    return encode_png(image), "image/png"
