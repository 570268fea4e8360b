"""Image files in: one reader for endoscope frames and calibration views (PNG/JPEG/BMP/TIFF).

Errors name the file in one line (:class:`~ralpmr.errors.InputDataError`); the bytes are
read with ``np.fromfile`` + ``cv2.imdecode`` so non-ASCII paths work on every platform.
"""

from __future__ import annotations

import os
import zlib
from pathlib import Path
from typing import TYPE_CHECKING

import numpy as np

from ..errors import InputDataError

if TYPE_CHECKING:
    from .calibration import StereoCalibration


_PNG_SIGNATURE = b"\x89PNG\r\n\x1a\n"
_PNG_END = b"IEND\xaeB`\x82"  # the IEND chunk's type and CRC: the last 8 bytes of every complete PNG


def _read(path: str | os.PathLike) -> np.ndarray:
    """The bytes of the image file *path* (uint8); InputDataError naming it when there is none."""
    path = Path(path)
    if not path.is_file():
        raise InputDataError("image file not found", path=path)
    try:
        return np.fromfile(str(path), dtype=np.uint8)
    except OSError as exc:
        raise InputDataError(f"cannot read image ({exc.strerror})", path=path) from None


def _png_chunk_failing_crc(data: memoryview) -> str | None:
    """The type of the first chunk of the PNG *data* whose CRC does not match (garbled bytes), else None.

    About 1 ms for an endoscope frame (``zlib.crc32`` releases the GIL on large chunks).
    """
    offset = len(_PNG_SIGNATURE)
    while offset + 12 <= len(data):
        length = int.from_bytes(data[offset : offset + 4], "big")
        end = offset + 8 + length
        if end + 4 > len(data):
            return bytes(data[offset + 4 : offset + 8]).decode("latin-1")  # a length that runs past the file
        crc = int.from_bytes(data[end : end + 4], "big")
        if zlib.crc32(data[offset + 4 : end]) != crc:
            return bytes(data[offset + 4 : offset + 8]).decode("latin-1")
        offset = end + 4
    return None


def _decode(path: str | os.PathLike, flags: int, data: np.ndarray | None = None) -> np.ndarray:
    """The decoded image at *path* (or its bytes *data*; ``cv2.imdecode`` *flags*); InputDataError naming the file."""
    import cv2

    path = Path(path)
    if data is None:
        data = _read(path)
    if data[:8].tobytes() == _PNG_SIGNATURE:
        # Checked here because libpng would print its own line on stderr before failing.
        if _PNG_END not in data[-64:].tobytes():
            raise InputDataError("unreadable image (truncated PNG: the file ends before its IEND chunk)", path=path)
        damaged = _png_chunk_failing_crc(memoryview(data.data))  # no copy
        if damaged:
            raise InputDataError(f"unreadable image (corrupt PNG: its {damaged} chunk fails its CRC check)", path=path)
    img = cv2.imdecode(data, flags) if data.size else None
    if img is None:
        raise InputDataError("unreadable image (not a PNG/JPEG/BMP/TIFF file, or corrupt)", path=path)
    return img


def read_image_rgb_and_bytes(path: str | os.PathLike) -> tuple[np.ndarray, bytes]:
    """:func:`read_image_rgb` and the file's bytes, read once: the very frame that was decoded.

    A capture stores and embeds these bytes rather than reading the file again, so a frame
    grabber that replaces the file meanwhile cannot put another frame beside the reconstruction.
    """
    data = _read(path)
    return read_image_rgb(path, data=data), data.tobytes()


def read_image_rgb(path: str | os.PathLike, *, data: np.ndarray | None = None) -> np.ndarray:
    """An image file (or its bytes *data*, read from *path*) as RGB uint8 (H, W, 3); 16-bit images are scaled."""
    import cv2

    img = _decode(path, cv2.IMREAD_UNCHANGED, data)
    if img.dtype != np.uint8:
        img = cv2.convertScaleAbs(img, alpha=255.0 / max(1.0, float(img.max())))
    if img.ndim == 2:
        return cv2.cvtColor(img, cv2.COLOR_GRAY2RGB)
    if img.shape[2] == 4:
        return cv2.cvtColor(img, cv2.COLOR_BGRA2RGB)
    return cv2.cvtColor(img, cv2.COLOR_BGR2RGB)


def read_image_gray(path: str | os.PathLike) -> np.ndarray:
    """An image file as grey uint8 (H, W), converted by the decoder (as ``cv2.IMREAD_GRAYSCALE``)."""
    import cv2

    return _decode(path, cv2.IMREAD_GRAYSCALE)


def check_image_size(img: np.ndarray, calib: StereoCalibration, what) -> None:
    """InputDataError naming *what* (the file) when *img* is not the calibration's size."""
    h, w = img.shape[:2]
    cw, ch = calib.image_size
    if (w, h) != (cw, ch):
        raise InputDataError(f"image is {w}x{h} but the calibration is for {cw}x{ch} images", path=what)


def load_stereo_pair(
    left_path: str | os.PathLike, right_path: str | os.PathLike, calib: StereoCalibration
) -> tuple[np.ndarray, np.ndarray]:
    """Read a stereo capture as two RGB uint8 images and check their size against *calib*.

    Raises :class:`~ralpmr.errors.InputDataError` naming the file when an image is
    unreadable, and naming both sizes when it differs from the calibration.
    """
    left = read_image_rgb(left_path)
    right = read_image_rgb(right_path)
    check_image_size(left, calib, left_path)
    check_image_size(right, calib, right_path)
    return left, right
